"""The compiled RKMK4 IVP of the static Cosserat rod against an independent scipy reference, closed-form
kinematics and SO(3) invariants.

The reference integrates paper eq. (1) as 18 plain ODEs with DOP853 at rtol 1e-12, built from the
model's public fields (not from the kernels' packed grid), so it also checks the packing.
"""

from __future__ import annotations

import numpy as np
import pytest
from rod_cases import bent_twisted_case
from scipy.integrate import solve_ivp

from dloctl.errors import ParameterError
from dloctl.rod import Gamma0, RodModel, integrate
from dloctl.rod.so3 import exp_so3, hat, log_so3

REF_RTOL = 1e-12  # reference accuracy, ~1e-12 L: far below the RK4 errors measured (>= 1e-11 L)


def reference_ivp(model: RodModel, gamma0: Gamma0, s_eval: np.ndarray) -> np.ndarray:
    """(k, 18) states [p, R (row-major), n, m] at arclengths ``s_eval`` by DOP853, piece by piece (a
    new solve at every break, so the stiffness jumps do not cost the reference its order)."""
    y = np.concatenate([gamma0.p0, gamma0.R0.ravel(), gamma0.n0, gamma0.m0])
    out = np.empty((s_eval.size, 18))
    for i in range(model.breaks.size - 1):
        a, b = model.breaks[i], model.breaks[i + 1]
        kse_inv = 1.0 / model.shear_stiffness[i]
        kbt_inv = 1.0 / model.bending_stiffness[i]
        v_star, u_star = model.rest_strain[i], model.rest_curvature[i]
        f = model.linear_density[i] * model.gravity
        l = model.distributed_moment

        def rhs(_s, z, kse_inv=kse_inv, kbt_inv=kbt_inv, v_star=v_star, u_star=u_star, f=f, l=l):
            R = z[3:12].reshape(3, 3)
            n, m = z[12:15], z[15:18]
            v = kse_inv * (R.T @ n) + v_star
            u = kbt_inv * (R.T @ m) + u_star
            dp = R @ v
            return np.concatenate([dp, (R @ hat(u)).ravel(), -f, -np.cross(dp, n) - l])

        inside = (s_eval >= a) & (s_eval <= b)
        sol = solve_ivp(rhs, (a, b), y, method="DOP853", rtol=REF_RTOL, atol=1e-14, dense_output=True)
        assert sol.success
        if np.any(inside):
            out[inside] = sol.sol(s_eval[inside]).T
        y = sol.y[:, -1]
    return out


def state_error(shape, ref: np.ndarray, length: float) -> float:
    """Max over nodes of the position error / L and the rotation error [rad]."""
    dp = np.abs(shape.p - ref[:, 0:3]).max() / length
    dR = np.abs(shape.R.reshape(-1, 9) - ref[:, 3:12]).max()
    return float(max(dp, dR))


def test_bent_twisted_case_is_strongly_nonlinear() -> None:
    model, gamma0 = bent_twisted_case()
    shape = integrate(model, gamma0)
    total_rotation = np.linalg.norm(log_so3(shape.R[0].T @ shape.R[-1]))
    # guard the test case itself: "a few rad", out of plane, stretched
    assert 2.0 < total_rotation < 3.2
    assert np.ptp(shape.p @ np.cross(shape.R[0][:, 2], shape.R[-1][:, 2])) > 0.01


def test_rkmk4_converges_with_order_four_to_reference() -> None:
    model, gamma0 = bent_twisted_case()
    L = model.length
    segments = np.array([12, 25, 50, 100, 200])
    errors = []
    for n in segments:
        m = model.with_options(n_segments=int(n))
        ref = reference_ivp(m, gamma0, m.grid.s)
        errors.append(state_error(integrate(m, gamma0), ref, L))
    errors_arr = np.array(errors)
    slope = -np.polyfit(np.log(segments), np.log(errors_arr), 1)[0]
    # RK4 on the Lie group (RKMK with dexp^-1 to the double commutator) has global error C h^4; the
    # least-squares slope over a 16x range of h sits within ~0.1 of 4 once h is in the asymptotic
    # range, and [3.5, 4.5] refuses order 3 or 5 (e.g. a wrong dexp^-1 truncation gives 3)
    assert 3.5 <= slope <= 4.5, (slope, errors_arr)
    # every halving of h must gain at least 2^3.5: no pre-asymptotic plateau hiding behind the fit
    assert np.all(errors_arr[:-1] / errors_arr[1:] > 2**3.5)
    # the accuracy the controller relies on at the default 100 segments: positions to 1e-8 L and
    # rotations to 1e-8 rad (measured 1.8e-9 L and 4.4e-9 rad)
    assert errors_arr[3] <= 1e-8


def test_forces_and_moments_match_reference_at_100_segments() -> None:
    model, gamma0 = bent_twisted_case()
    shape = integrate(model, gamma0)
    ref = reference_ivp(model, gamma0, model.grid.s)
    force_scale = model.characteristic_bending / model.length**2
    # n' = -f is constant per step, so n is integrated exactly (round-off only)
    np.testing.assert_allclose(shape.n, ref[:, 12:15], rtol=0, atol=1e-12 * force_scale)
    # m carries the same C h^4 error as p (1e-8 relative to the moment scale EI/L)
    np.testing.assert_allclose(shape.m, ref[:, 15:18], rtol=0, atol=1e-8 * model.characteristic_bending / model.length)


def test_heterogeneous_rod_keeps_order_four_because_nodes_sit_on_breaks() -> None:
    base, gamma0 = bent_twisted_case()
    # breaks at irrational-ish fractions of L, so a uniform grid would not hit them
    model = base.with_profile([0.0, 0.137, 0.381, 0.6], [1.0, 3.0, 0.4])
    for b in model.breaks:
        assert np.min(np.abs(model.grid.s - b)) == 0.0
    errors = []
    segments = np.array([25, 50, 100, 200])
    for n in segments:
        m = model.with_options(n_segments=int(n))
        assert m.grid.n == n
        errors.append(state_error(integrate(m, gamma0), reference_ivp(m, gamma0, m.grid.s), m.length))
    slope = -np.polyfit(np.log(segments), np.log(errors), 1)[0]
    # a grid that straddled a stiffness jump would fall to first order; same bounds as above
    assert 3.5 <= slope <= 4.5, (slope, errors)


def test_concatenated_pieces_equal_with_profile() -> None:
    base, gamma0 = bent_twisted_case()
    profile = base.with_profile([0.0, 0.2, 0.6], [2.0, 1.0])
    first = RodModel.from_stiffness(
        0.2,
        bending_stiffness=(0.04, 0.07),
        torsional_stiffness=0.03,
        axial_stiffness=400.0,
        shear_stiffness=2 * 200.0 / 3,
        linear_density=0.05,
        rest_curvature=(0.8, -0.5, 1.2),
    )
    second = RodModel.from_stiffness(
        0.4,
        bending_stiffness=(0.02, 0.035),
        torsional_stiffness=0.015,
        axial_stiffness=200.0,
        linear_density=0.05,
        rest_curvature=(0.8, -0.5, 1.2),
    )
    joined = RodModel.concatenate([first, second], n_segments=100)
    # breaks are summed piece lengths (0.2 + 0.4 rounds to 0.6000000000000001): round-off only
    np.testing.assert_allclose(joined.breaks, profile.breaks, rtol=0, atol=1e-15)
    np.testing.assert_allclose(joined.grid.s, profile.grid.s, rtol=0, atol=1e-15)
    a, b = integrate(joined, gamma0), integrate(profile, gamma0)
    # same numbers in a different order of construction: round-off only
    np.testing.assert_allclose(a.p, b.p, rtol=0, atol=1e-14)


def test_directors_stay_orthonormal_at_every_node() -> None:
    model, gamma0 = bent_twisted_case()
    shape = integrate(model, gamma0)
    RtR = np.einsum("nji,njk->nik", shape.R, shape.R)
    # R is advanced by products of exact exponentials: only round-off (~N eps) drifts from SO(3)
    assert np.abs(RtR - np.eye(3)).max() < 1e-9
    assert np.abs(np.linalg.det(shape.R) - 1.0).max() < 1e-9


def test_directors_stay_orthonormal_after_many_large_curvature_steps() -> None:
    # 20 000 steps through ~400 rad of rotation (curvature 200 1/m, 0.1 rad per step)
    model = RodModel.from_stiffness(
        2.0,
        bending_stiffness=(1e-3, 3e-3),
        torsional_stiffness=5e-4,
        axial_stiffness=50.0,
        rest_curvature=(120.0, -90.0, 130.0),
        gravity=(0.0, 0.0, 0.0),
        n_segments=20_000,
    )
    gamma0 = Gamma0(np.zeros(3), exp_so3(np.array([0.4, 1.1, -0.3])), np.array([0.01, 0.02, -0.01]), np.zeros(3))
    shape = integrate(model, gamma0)
    RtR = np.einsum("nji,njk->nik", shape.R, shape.R)
    # round-off random walk: ~sqrt(20 000) x 1e-16 = 1e-14, far inside 1e-9
    assert np.abs(RtR - np.eye(3)).max() < 1e-9
    assert np.abs(np.linalg.det(shape.R) - 1.0).max() < 1e-9


def test_shape_at_arbitrary_arclength_matches_finer_grid() -> None:
    model, gamma0 = bent_twisted_case()
    coarse = integrate(model, gamma0)
    fine_model = model.with_options(n_segments=1000)
    fine = integrate(fine_model, gamma0)
    rng = np.random.default_rng(7)
    for s in np.concatenate([rng.uniform(0.0, model.length, 12), [0.0, model.length, model.grid.s[37]]]):
        a, b = coarse.at(s), fine.at(s)
        # both within the 100-segment RK4 error (1e-8 L, see the order test) of the exact state; a
        # partial step from the node before s has the same order as a full one
        assert np.abs(a.p - b.p).max() <= 1e-8 * model.length
        assert np.abs(a.R - b.R).max() <= 1e-8
        assert np.abs(a.m - b.m).max() <= 1e-8 * model.characteristic_bending / model.length
        np.testing.assert_allclose(a.n, b.n, rtol=0, atol=1e-12)  # n is linear in s on each step: exact


def test_shape_at_node_returns_the_node() -> None:
    model, gamma0 = bent_twisted_case()
    shape = integrate(model, gamma0)
    k = 42
    state = shape.at(model.grid.s[k])
    np.testing.assert_array_equal(state.p, shape.p[k])
    np.testing.assert_array_equal(state.R, shape.R[k])


def test_shape_at_refuses_arclength_outside_rod() -> None:
    model, gamma0 = bent_twisted_case()
    shape = integrate(model, gamma0)
    with pytest.raises(ParameterError, match=r"arclength s must be in \[0, 0.6\], got 0.7"):
        shape.at(0.7)


def test_straight_unloaded_rod_is_exact() -> None:
    model = RodModel.circular(0.5, 2e-3, 1e6, 0.5, 0.0, gravity=(0.0, 0.0, 0.0))
    R0 = exp_so3(np.array([0.2, -0.7, 1.0]))
    shape = integrate(model, Gamma0(np.array([1.0, 2.0, 3.0]), R0))
    expected = np.array([1.0, 2.0, 3.0]) + np.outer(model.grid.s, R0[:, 2])
    # round-off only: 100 steps summed at |p| ~ 3 m, 100 x 3 x 2.2e-16 = 7e-14
    np.testing.assert_allclose(shape.p, expected, rtol=0, atol=1e-13)


def test_uniform_rest_curvature_gives_exact_helix() -> None:
    # n = m = 0, no loads: u = u* constant, so R(s) = R0 exp(s hat(u*)) exactly (RKMK is exact for a
    # constant generator) and p(s) is the helix through p0 (RK4 quadrature error only).
    u_star = np.array([3.0, 0.0, 4.0])  # curvature 3 1/m, twist 4 1/m
    model = RodModel.from_stiffness(
        1.0,
        bending_stiffness=0.01,
        torsional_stiffness=0.01,
        axial_stiffness=100.0,
        rest_curvature=tuple(u_star),
        gravity=(0.0, 0.0, 0.0),
    )
    R0 = exp_so3(np.array([0.1, 0.2, 0.3]))
    shape = integrate(model, Gamma0(np.zeros(3), R0))
    for k, s in enumerate(model.grid.s):
        # 100 exponentials of 0.05 rad composed: round-off only
        np.testing.assert_allclose(shape.R[k], R0 @ exp_so3(s * u_star), rtol=0, atol=1e-13)
    # p(s) = R0 ∫ exp(t hat(u)) e3 dt in closed form (Rodrigues integrated): w = |u|, a = u / w
    w = np.linalg.norm(u_star)
    a = u_star / w
    h = model.grid.h[0]
    e3 = np.array([0.0, 0.0, 1.0])
    for k, s in enumerate(model.grid.s):
        integral = (
            s * np.dot(a, e3) * a
            + np.sin(w * s) / w * (e3 - np.dot(a, e3) * a)
            + (1 - np.cos(w * s)) / w * np.cross(a, e3)
        )
        # with R exact, RK4 on p' = R e3 is Simpson's rule: error <= s h^4 max|d^4 p'/ds^4| / 2880,
        # and |d^4 p'/ds^4| <= w^4
        np.testing.assert_allclose(shape.p[k], R0 @ integral, rtol=0, atol=1e-15 + s * (w * h) ** 4 / 2880)


def test_gamma0_perturbed_and_minus_are_inverse() -> None:
    rng = np.random.default_rng(3)
    base = Gamma0(rng.normal(size=3), exp_so3(rng.normal(size=3)), rng.normal(size=3), rng.normal(size=3))
    delta = rng.normal(scale=0.3, size=12)
    moved = base.perturbed(delta)
    np.testing.assert_allclose(moved.minus(base), delta, rtol=0, atol=1e-12)  # log(exp) round-off


def test_gamma0_reprojects_nearly_orthonormal_rotation() -> None:
    R = exp_so3(np.array([0.3, 0.2, -0.1])) + 1e-8
    g = Gamma0(np.zeros(3), R)
    assert np.abs(g.R0.T @ g.R0 - np.eye(3)).max() < 1e-15


# --------------------------------------------------------------------------------------- bad input
def test_gamma0_refuses_reflection() -> None:
    with pytest.raises(ParameterError, match=r"R0 is not a rotation \(\|R\^T R - I\| = 0, det = -1\)"):
        Gamma0(np.zeros(3), np.diag([1.0, 1.0, -1.0]))


def test_gamma0_refuses_non_orthogonal_matrix() -> None:
    # 1e-6 is where refusal starts: beyond round-off of any rotation a caller could have composed
    with pytest.raises(ParameterError, match=r"R0 is not a rotation \(\|R\^T R - I\| = 2e-05"):
        Gamma0(np.zeros(3), np.diag([1.0, 1.0, 1.00001]))


def test_gamma0_refuses_nan_rotation() -> None:
    with pytest.raises(ParameterError, match=r"R0 must be finite, got \[\[ *1. +0. +0.\]"):
        Gamma0(np.zeros(3), np.array([[1.0, 0.0, 0.0], [0.0, np.nan, 0.0], [0.0, 0.0, 1.0]]))


def test_gamma0_refuses_nan_position() -> None:
    with pytest.raises(ParameterError, match=r"p0 must be finite, got \[ *0. +nan +0.\]"):
        Gamma0(np.array([0.0, np.nan, 0.0]), np.eye(3))


def test_gamma0_refuses_infinite_force() -> None:
    with pytest.raises(ParameterError, match=r"n0 must be finite, got \[ *inf +0. +0.\]"):
        Gamma0(np.zeros(3), np.eye(3), n0=np.array([np.inf, 0.0, 0.0]))


def test_gamma0_refuses_nan_moment() -> None:
    with pytest.raises(ParameterError, match=r"m0 must be finite, got \[ *0. +0. +nan\]"):
        Gamma0(np.zeros(3), np.eye(3), m0=np.array([0.0, 0.0, np.nan]))


def test_gamma0_refuses_wrong_shape() -> None:
    with pytest.raises(ParameterError, match=r"p0 must be a 3-vector, got shape \(2,\)"):
        Gamma0(np.zeros(2), np.eye(3))


def test_integrate_refuses_anything_but_gamma0() -> None:
    model, gamma0 = bent_twisted_case()
    with pytest.raises(ParameterError, match="gamma0 must be a Gamma0, got tuple"):
        integrate(model, (gamma0.p0, gamma0.R0))  # type: ignore[arg-type]


def test_a_wrench_scaled_estimate_is_the_one_the_constructor_makes() -> None:
    """Gamma0.wrench_scaled (the estimators' per-cycle stiffness step: the wrench moves with the stiffness)
    holds the numbers Gamma0(p0, R0, n0 f, m0 f) holds, also for an R0 the constructor re-projected, and
    refuses a wrench that is not finite as the constructor does."""
    rng = np.random.default_rng(5)
    for i in range(200):
        R = exp_so3(rng.normal(size=3))
        if i % 2:
            R = R + 1e-9 * rng.normal(size=(3, 3))  # off SO(3) by more than round-off: projected on construction
        g = Gamma0(rng.normal(size=3), R, rng.normal(size=3), rng.normal(size=3))
        f = float(np.exp(rng.normal()))
        a, b = g.wrench_scaled(f), Gamma0(g.p0, g.R0, g.n0 * f, g.m0 * f)
        for name in ("p0", "R0", "n0", "m0"):
            assert np.array_equal(getattr(a, name), getattr(b, name)), name
    with pytest.raises(ParameterError, match="n0"), np.errstate(invalid="ignore"):  # inf - inf in the finite check's sum
        g.wrench_scaled(float("inf"))
