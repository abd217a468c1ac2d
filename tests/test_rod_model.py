"""RodModel: section formulas, heterogeneous pieces, the integration grid and input validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dloctl.errors import ParameterError
from dloctl.rod import RodModel


def rubber_band(n_segments: int = 100) -> RodModel:
    return RodModel.circular(0.5, 5e-3, 3.2e6, 0.5, 1100.0, n_segments=n_segments)


# -------------------------------------------------------------------------------------- sections
def test_circular_section_stiffness() -> None:
    r, E, nu, rho = 5e-3, 3.2e6, 0.5, 1100.0
    model = rubber_band()
    G = E / (2 * (1 + nu))
    A, inertia = math.pi * r**2, math.pi * r**4 / 4
    # same closed forms evaluated in a different order: round-off only
    np.testing.assert_allclose(model.bending_stiffness[0], [E * inertia, E * inertia, G * 2 * inertia], rtol=1e-14)
    np.testing.assert_allclose(model.shear_stiffness[0], [G * A, G * A, E * A], rtol=1e-14)
    np.testing.assert_allclose(model.linear_density, [rho * A], rtol=1e-14)
    np.testing.assert_allclose(model.weight, [0.0, 0.0, -9.81 * rho * A * 0.5], rtol=1e-14)
    assert model.characteristic_bending == pytest.approx(E * inertia, rel=1e-14)


def test_circular_section_accepts_shear_modulus_instead_of_poisson_ratio() -> None:
    model = RodModel.circular(0.5, 5e-3, 3.2e6, shear_modulus=1.0e6)
    A = math.pi * 25e-6
    assert model.shear_stiffness[0, 0] == pytest.approx(1.0e6 * A, rel=1e-14)
    assert model.bending_stiffness[0, 2] == pytest.approx(1.0e6 * A * 25e-6 / 2, rel=1e-14)  # G J, J = pi r^4 / 2


@pytest.mark.parametrize(
    ("aspect", "k1"),
    # Timoshenko & Goodier, Theory of Elasticity, torsion of rectangular bars: J = k1 a b^3 (a >= b)
    [(1.0, 0.141), (2.0, 0.229), (10.0, 0.312)],
)
def test_rectangular_torsion_constant_matches_table(aspect: float, k1: float) -> None:
    b = 2e-3
    model = RodModel.rectangular(0.5, aspect * b, b, 1e6, shear_modulus=1.0)
    J = model.bending_stiffness[0, 2]  # G = 1
    # the table has 3 digits and Roark's fit is within 0.2 % of the exact series
    assert J / (aspect * b * b**3) == pytest.approx(k1, rel=3e-3)


def test_rectangular_section_bending_axes() -> None:
    w, h, E = 0.012, 0.004, 2e8
    model = RodModel.rectangular(0.5, w, h, E, 0.45, 1000.0)
    # x along the width: bending about x uses h^3, about y uses w^3
    np.testing.assert_allclose(model.bending_stiffness[0, :2], [E * w * h**3 / 12, E * h * w**3 / 12], rtol=1e-14)
    np.testing.assert_allclose(model.linear_density, [1000.0 * w * h], rtol=1e-14)


def test_from_stiffness_defaults_to_incompressible_shear() -> None:
    model = RodModel.from_stiffness(1.0, bending_stiffness=(0.1, 0.2), torsional_stiffness=0.05, axial_stiffness=300.0)
    np.testing.assert_array_equal(model.shear_stiffness[0], [100.0, 100.0, 300.0])  # GA = EA / 3 (nu = 0.5)
    np.testing.assert_array_equal(model.bending_stiffness[0], [0.1, 0.2, 0.05])


def test_scaled_multiplies_the_named_stiffness_only() -> None:
    model = rubber_band()
    scaled = model.scaled(bending=(2.0, 3.0), torsion=4.0, axial=5.0, shear=6.0)
    np.testing.assert_allclose(scaled.bending_stiffness / model.bending_stiffness, [[2.0, 3.0, 4.0]], rtol=1e-15)
    np.testing.assert_allclose(scaled.shear_stiffness / model.shear_stiffness, [[6.0, 6.0, 5.0]], rtol=1e-15)
    np.testing.assert_array_equal(scaled.linear_density, model.linear_density)


# ------------------------------------------------------------------------------ pieces and the grid
def test_with_profile_scales_each_piece() -> None:
    model = rubber_band().with_profile([0.0, 0.1, 0.4, 0.5], [1.0, 3.0, 0.5])
    assert model.breaks.tolist() == [0.0, 0.1, 0.4, 0.5]
    ei = model.bending_stiffness[:, 0] / model.bending_stiffness[0, 0]
    np.testing.assert_allclose(ei, [1.0, 3.0, 0.5], rtol=1e-15)
    # mean EI weighted by piece length
    assert model.characteristic_bending == pytest.approx(
        model.bending_stiffness[0, 0] * (0.1 * 1.0 + 0.3 * 3.0 + 0.1 * 0.5) / 0.5, rel=1e-14
    )


def test_concatenate_stacks_pieces_end_to_end() -> None:
    a = RodModel.circular(0.2, 3e-3, 1e6, 0.5, 1000.0, gravity=(0.0, -9.81, 0.0))
    b = RodModel.circular(0.3, 5e-3, 2e6, 0.4, 1200.0)
    joined = RodModel.concatenate([a, b], n_segments=60)
    np.testing.assert_allclose(joined.breaks, [0.0, 0.2, 0.5], rtol=0, atol=1e-16)
    np.testing.assert_array_equal(joined.bending_stiffness, np.vstack([a.bending_stiffness, b.bending_stiffness]))
    np.testing.assert_array_equal(joined.gravity, a.gravity)  # documented: taken from the first piece
    mass = a.linear_density[0] * 0.2 + b.linear_density[0] * 0.3
    np.testing.assert_allclose(joined.weight, mass * a.gravity, rtol=1e-14)


def test_grid_has_exactly_n_segments_and_a_node_on_every_break() -> None:
    model = rubber_band(n_segments=97).with_profile([0.0, 0.003, 0.3, 0.31, 0.5], [1.0, 2.0, 3.0, 4.0])
    g = model.grid
    assert g.n == 97
    assert g.s[0] == 0.0 and g.s[-1] == model.length
    np.testing.assert_allclose(g.h.sum(), model.length, rtol=1e-15)
    for b in model.breaks:
        assert np.min(np.abs(g.s - b)) == 0.0
    # constant properties within each step: the piece the step's midpoint lies in
    mid = 0.5 * (g.s[:-1] + g.s[1:])
    piece = np.searchsorted(model.breaks, mid) - 1
    np.testing.assert_array_equal(g.kbt_inv, 1.0 / model.bending_stiffness[piece])
    # steps are spread by length: within a factor 2 of the average L / n, except a piece shorter than
    # that, which gets one step of its own length
    average = model.length / g.n
    short = np.diff(model.breaks)[piece] < average
    assert np.all((g.h[~short] > 0.5 * average) & (g.h[~short] < 2 * average))
    np.testing.assert_allclose(g.h[short], np.diff(model.breaks)[piece[short]], rtol=1e-12)


def test_grid_gives_every_piece_at_least_one_step() -> None:
    model = rubber_band(n_segments=2).with_profile([0.0, 0.1, 0.2, 0.5], [1.0, 2.0, 1.0])
    assert model.grid.n == 3  # more pieces than segments asked for: one step per piece
    np.testing.assert_allclose(model.grid.s, [0.0, 0.1, 0.2, 0.5], rtol=0, atol=1e-16)


def test_grid_packs_gravity_per_piece() -> None:
    model = rubber_band().with_profile([0.0, 0.25, 0.5], [1.0, 2.0])
    np.testing.assert_allclose(
        model.grid.f, np.repeat(model.linear_density[:1, None] * model.gravity[None], 100, 0), rtol=1e-15
    )


def _grid_from_scratch(model: RodModel) -> np.ndarray:
    """The per-step properties [Kse^-1, Kbt^-1, v*, u*, f, l] of each grid step, read from the piece its
    midpoint lies in (the definition of the grid's constant-per-step properties), (N, 18)."""
    g = model.grid
    piece = np.searchsorted(model.breaks, 0.5 * (g.s[:-1] + g.s[1:])) - 1
    f = model.linear_density[piece, None] * model.gravity[None, :]
    l_ = np.repeat(model.distributed_moment[None, :], piece.size, axis=0)
    return np.hstack([1.0 / model.shear_stiffness[piece], 1.0 / model.bending_stiffness[piece],
                      model.rest_strain[piece], model.rest_curvature[piece], f, l_])


def test_copies_of_one_arclength_structure_share_one_layout_and_keep_their_own_properties() -> None:
    """A scaled, re-curved or re-weighted copy, and a second profile with the same breaks, share the
    layout (s, h, piece index) object; each grid's properties are its own model's, bit for bit."""
    base = rubber_band()
    breaks, factors = [0.0, 0.1, 0.35, 0.5], [1.0, 2.0, 0.5]
    profiled = base.with_profile(breaks, factors)
    copies = [base.scaled(bending=(1.5, 0.7), torsion=2.0), base.with_options(rest_curvature=[1.0, 0.0, 0.0]),
              base.with_options(gravity=[0.0, 9.81, 0.0])]
    for m in copies:
        assert m.grid.layout is base.grid.layout and m.grid.s is base.grid.s
    again = base.scaled(bending=1.2).with_profile(breaks, [0.5, 1.0, 2.0])
    assert again.grid.layout is profiled.grid.layout and profiled.grid.layout is not base.grid.layout
    assert base.with_options(n_segments=50).grid.n == 50  # another structure, another layout
    for m in (base, profiled, again, *copies, again.with_options(rest_curvature=[0.0, 2.0, 0.1])):
        np.testing.assert_array_equal(m.grid.packed, _grid_from_scratch(m))
        for k, block in enumerate(("kse_inv", "kbt_inv", "v_star", "u_star", "f", "l")):
            arr = getattr(m.grid, block)
            assert arr.flags.c_contiguous
            np.testing.assert_array_equal(arr, m.grid.packed[:, 3 * k:3 * k + 3])


def test_with_options_checks_a_new_rest_curvature_and_gravity_as_construction_does() -> None:
    base = rubber_band()
    with pytest.raises(ParameterError, match="rest_curvature must be finite, got"):
        base.with_options(rest_curvature=[np.nan, 0.0, 0.0])
    with pytest.raises(ParameterError, match="gravity must be finite, got"):
        base.with_options(gravity=[0.0, 0.0, np.inf])
    with pytest.raises(ParameterError, match=r"gravity must be a 3-vector, got array\(\[0., 0.\]\)"):
        base.with_options(gravity=[0.0, 0.0])
    m = base.with_options(rest_curvature=[2.0, 0.0, 0.0], gravity=[0.0, 0.0, -1.0])
    np.testing.assert_array_equal(m.rest_curvature, [[2.0, 0.0, 0.0]])
    np.testing.assert_array_equal(m.weight, base.weight / 9.81)


def test_finite_checks_do_not_mistake_an_overflowing_sum_for_a_non_finite_entry() -> None:
    """The finite test sums the entries; 1e308 + 1e308 overflows though both are finite (the exact
    elementwise test decides then), while a product that overflows is refused."""
    from dloctl.rod.model import check_finite

    with np.errstate(over="ignore"):  # the sum's overflow is the case under test
        np.testing.assert_array_equal(check_finite("x", [1e308, 1e308]), [1e308, 1e308])
        with pytest.raises(ParameterError, match="x must be finite"):
            check_finite("x", [1e308, np.nan])
        stiff = RodModel.from_stiffness(1.0, bending_stiffness=10.0, torsional_stiffness=10.0, axial_stiffness=1e6)
        with pytest.raises(ParameterError, match="bending_stiffness must be finite"):
            stiff.scaled(bending=1e308)  # EI = 1e309: inf


def test_with_options_revalidates() -> None:
    with pytest.raises(ParameterError, match="n_segments must be a positive integer, got 0"):
        rubber_band().with_options(n_segments=0)


# --------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("length", [0.0, -0.5])
def test_refuses_non_positive_length(length: float) -> None:
    with pytest.raises(ParameterError, match=rf"length must be a positive finite number, got {length}"):
        RodModel.circular(length, 5e-3, 3.2e6, 0.5)


def test_refuses_nan_length() -> None:
    with pytest.raises(ParameterError, match="length must be a positive finite number, got nan"):
        RodModel.from_stiffness(float("nan"), bending_stiffness=1.0, torsional_stiffness=1.0, axial_stiffness=1.0)


def test_refuses_non_positive_radius() -> None:
    with pytest.raises(ParameterError, match="radius must be a positive finite number, got -0.001"):
        RodModel.circular(0.5, -1e-3, 3.2e6, 0.5)


def test_refuses_infinite_radius() -> None:
    with pytest.raises(ParameterError, match="radius must be a positive finite number, got inf"):
        RodModel.circular(0.5, math.inf, 3.2e6, 0.5)


def test_refuses_non_positive_youngs_modulus() -> None:
    with pytest.raises(ParameterError, match="youngs_modulus must be a positive finite number, got 0.0"):
        RodModel.circular(0.5, 5e-3, 0.0, 0.5)


def test_refuses_non_positive_bending_stiffness() -> None:
    with pytest.raises(
        ParameterError, match=r"bending_stiffness\[1\] \(EIy\) must be a positive finite number, got -0.2"
    ):
        RodModel.from_stiffness(0.5, bending_stiffness=(0.1, -0.2), torsional_stiffness=1.0, axial_stiffness=1.0)


def test_refuses_nan_torsional_stiffness() -> None:
    with pytest.raises(ParameterError, match="torsional_stiffness must be a positive finite number, got nan"):
        RodModel.from_stiffness(0.5, bending_stiffness=0.1, torsional_stiffness=float("nan"), axial_stiffness=1.0)


def test_refuses_non_positive_axial_stiffness() -> None:
    with pytest.raises(ParameterError, match="axial_stiffness must be a positive finite number, got 0.0"):
        RodModel.from_stiffness(0.5, bending_stiffness=0.1, torsional_stiffness=1.0, axial_stiffness=0.0)


@pytest.mark.parametrize("n_segments", [0, -3, 2.5, float("nan")])
def test_refuses_bad_n_segments(n_segments: float) -> None:
    with pytest.raises(ParameterError, match=rf"n_segments must be a positive integer, got {n_segments}"):
        RodModel.circular(0.5, 5e-3, 3.2e6, 0.5, n_segments=n_segments)


@pytest.mark.parametrize("nu", [0.6, -1.0, -1.5, float("nan")])
def test_refuses_poisson_ratio_outside_range(nu: float) -> None:
    with pytest.raises(ParameterError, match=rf"poisson_ratio must be in \(-1, 0.5\], got {nu}"):
        RodModel.circular(0.5, 5e-3, 3.2e6, nu)


def test_accepts_poisson_ratio_at_the_incompressible_limit() -> None:
    model = RodModel.circular(0.5, 5e-3, 3.2e6, 0.5)
    assert model.shear_stiffness[0, 0] == pytest.approx(model.shear_stiffness[0, 2] / 3, rel=1e-15)


def test_refuses_both_poisson_ratio_and_shear_modulus() -> None:
    with pytest.raises(ParameterError, match="give either poisson_ratio or shear_modulus, not both"):
        RodModel.circular(0.5, 5e-3, 3.2e6, 0.5, shear_modulus=1e6)


def test_refuses_neither_poisson_ratio_nor_shear_modulus() -> None:
    with pytest.raises(ParameterError, match="poisson_ratio or shear_modulus is required"):
        RodModel.circular(0.5, 5e-3, 3.2e6)


def test_refuses_negative_density() -> None:
    with pytest.raises(ParameterError, match="density must be >= 0, got -1"):
        RodModel.circular(0.5, 5e-3, 3.2e6, 0.5, -1.0)


def test_refuses_nan_density() -> None:
    with pytest.raises(ParameterError, match="density must be finite, got nan"):
        RodModel.rectangular(0.5, 0.01, 0.003, 3.2e6, 0.5, float("nan"))


def test_refuses_nan_gravity() -> None:
    with pytest.raises(ParameterError, match=r"gravity must be finite, got \[ *0. +0. +nan\]"):
        RodModel.circular(0.5, 5e-3, 3.2e6, 0.5, gravity=(0.0, 0.0, float("nan")))


def test_refuses_infinite_rest_curvature() -> None:
    with pytest.raises(ParameterError, match=r"rest_curvature must be finite, got \[ *0. +inf +0.\]"):
        RodModel.circular(0.5, 5e-3, 3.2e6, 0.5, rest_curvature=(0.0, math.inf, 0.0))


def test_refuses_breaks_that_do_not_increase() -> None:
    with pytest.raises(
        ParameterError, match=r"breaks must increase strictly from 0 to length=0.5, got \[0.  +0.3 +0.2 +0.5\]"
    ):
        rubber_band().with_profile([0.0, 0.3, 0.2, 0.5], [1.0, 1.0, 1.0])


def test_refuses_non_positive_profile_factor() -> None:
    with pytest.raises(ParameterError, match=r"profile factors must be 2 positive numbers, got \[ *1. +-2.\]"):
        rubber_band().with_profile([0.0, 0.2, 0.5], [1.0, -2.0])


def test_refuses_zero_stiffness_factor() -> None:
    with pytest.raises(ParameterError, match="stiffness factor torsion must be a positive finite number, got 0.0"):
        rubber_band().scaled(torsion=0.0)


def test_refuses_concatenating_nothing() -> None:
    with pytest.raises(ParameterError, match="concatenate needs at least one piece, got none"):
        RodModel.concatenate([])


def test_parameter_error_is_a_value_error() -> None:
    with pytest.raises(ValueError):
        RodModel.circular(0.0, 5e-3, 3.2e6, 0.5)


# -------------------------------------------------------------------------------------- SO(3) log near pi
def _axes(n: int, seed: int) -> np.ndarray:
    a = np.random.default_rng(seed).normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


# ulp(pi) = 4.4e-16: an angle near pi cannot be closer than that; the axis's normalisation and exp's own
# round-off add a few more. 4 ulp(pi) bounds what the near-pi branch reaches on 2000 axes per angle.
_NEAR_PI_TOL = 4 * math.ulp(math.pi)


@pytest.mark.parametrize("below_pi", [0.49, 0.3, 0.04, 1e-3, 1e-4, 1e-6, 1e-9])
def test_log_so3_is_accurate_near_pi(below_pi: float) -> None:
    """A rotation of pi - 0.04 rad: log_so3 was 8.6e-13 off (acos near -1, then sin of that angle), 3e-8
    within 1e-4 of pi; now exp(log R) is R and log R the rotation vector to a few ulp."""
    from dloctl.rod.so3 import exp_so3, log_so3

    worst_rotvec = worst_matrix = 0.0
    for a in _axes(2000, 7):
        w = (math.pi - below_pi) * a
        R = exp_so3(w)
        v = log_so3(R)
        worst_rotvec = max(worst_rotvec, float(np.abs(v - w).max()))
        worst_matrix = max(worst_matrix, float(np.abs(exp_so3(v) - R).max()))
        assert np.linalg.norm(v) <= math.pi
    assert worst_rotvec <= _NEAR_PI_TOL and worst_matrix <= _NEAR_PI_TOL, (worst_rotvec, worst_matrix)


def test_log_so3_of_a_half_turn_is_pi_about_its_axis() -> None:
    from dloctl.rod.so3 import log_so3

    for axis in np.eye(3):
        R = 2.0 * np.outer(axis, axis) - np.eye(3)  # exactly a half turn (entries 0, 1, -1)
        v = log_so3(R)
        assert abs(np.linalg.norm(v) - math.pi) <= math.ulp(math.pi) and abs(abs(float(v @ axis)) - math.pi) <= math.ulp(math.pi)


def test_log_so3_below_the_near_pi_branch_is_the_generic_formula_bit_for_bit() -> None:
    """Angles below pi - 0.5 keep th / (2 sin th) vee(R - R^T) exactly (the control loop's results depend
    on it): compared bit for bit with that formula evaluated in Python."""
    from dloctl.rod.so3 import exp_so3, log_so3

    rng = np.random.default_rng(11)
    for a, th in zip(_axes(3000, 3), rng.uniform(1e-6, math.pi - 0.5, 3000), strict=True):
        R = exp_so3(th * a)
        c = min(1.0, max(-1.0, 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)))
        t = math.acos(c)
        f = t / (2.0 * math.sin(t))
        want = [f * (R[2, 1] - R[1, 2]), f * (R[0, 2] - R[2, 0]), f * (R[1, 0] - R[0, 1])]
        assert log_so3(R).tolist() == want
