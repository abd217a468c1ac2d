"""The control cycle's shortcuts give the same numbers as the work they replace, to the last bit.

Each shortcut of issue 24 (fewer IVPs per cycle) is checked against the code path it stands in for, on
the same inputs, with ``np.array_equal`` / ``==``: no tolerance, since the loop's trials must stay
bit-identical (the golden check of a refactor compares every trace row)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from dloctl.contracts import JacobianResult
from dloctl.control.analytic import AnalyticConfig, AnalyticJacobian
from dloctl.control.fold import FoldGuard, end_block_margin, fold_margin
from dloctl.control.linalg import singular_values_into, smallest_singular_pair
from dloctl.control.variational import end_jacobian
from dloctl.loop.task import tangent_frame
from dloctl.rod import Gamma0, RodModel, solve_clamped_clamped
from dloctl.rod.ivp import PointPlan, plan_points
from dloctl.rod.so3 import exp_so3

H = tangent_frame(np.array([1.0, 0.0, 0.0]))
MARKERS = np.array([0.125, 0.25, 0.375])


class WrappedAnalytic:
    """The analytic Jacobian behind another type: the fold guard then takes its general path (whole
    Jacobians at the plan), the reference for its exact shortcut."""

    def __init__(self, inner: AnalyticJacobian) -> None:
        self.inner, self.mask = inner, inner.mask

    def compute(self, model: RodModel, gamma0: Gamma0, plan: PointPlan) -> JacobianResult:
        return self.inner.compute(model, gamma0, plan)


@pytest.fixture(scope="module")
def near_fold() -> tuple[RodModel, Gamma0, PointPlan]:
    """A soft strip bent between two grasped ends (h ~ 0.1), three markers: the ascent has a null space."""
    model = RodModel.rectangular(0.5, 0.01, 0.01, 6.4e6, 0.5, 1100.0, n_segments=50)
    end = (np.array([0.38, 0.03, 0.02]), exp_so3(np.array([0.1, 0.5, 0.2])) @ H)
    shape = solve_clamped_clamped(model, (np.zeros(3), H), end)
    return model, shape.gamma0, plan_points(model, MARKERS)


def random_gammas(n: int, seed: int) -> list[Gamma0]:
    rng = np.random.default_rng(seed)
    return [Gamma0(0.1 * rng.normal(size=3), exp_so3(rng.normal(size=3)), 0.5 * rng.normal(size=3), 0.05 * rng.normal(size=3))
            for _ in range(n)]


@pytest.mark.parametrize("fixed", [[], ["n0.y", "m0.z"], ["p0", "R0"]])
def test_batched_end_margins_equal_the_whole_jacobians(fixed: list[str]) -> None:
    """AnalyticJacobian.end_margins (one compiled pass over k initial values, J_end's (n0, m0) columns
    alone, no control points) gives fold_margin of the whole Jacobian at each, to the last bit (control
    points are side steps; each direction's tangent is its own arithmetic), for 8 points and for masks
    with holes; and the compiled margin is the numpy formula it replaced (scaled block, one-sided Jacobi)."""
    model = RodModel.circular(0.8, 0.002, 5e9, 0.303, 6240.0)
    plan = plan_points(model, np.array([0.1, 0.2, 0.33, 0.4, 0.5, 0.55, 0.6, 0.7]))
    jac = AnalyticJacobian(AnalyticConfig(fixed=fixed))
    gammas = random_gammas(40, seed=1)
    full = [jac.compute(model, g, plan) for g in gammas]
    batched = jac.end_margins(model, gammas[0].p0, np.array([g.R0 for g in gammas]), np.array([g.n0 for g in gammas]),
                              np.array([g.m0 for g in gammas]))
    # p0 shared: h does not depend on p0 (test_margin_does_not_depend_on_p0)
    assert np.array_equal(batched, [fold_margin(f, model.length) for f in full])
    for f in full:
        assert f.J_end is not None
        Y = f.J_end[:, 6:] * f.scale[6:]
        Y[:3] /= model.length
        sig = np.empty(6)
        singular_values_into(Y, sig)
        assert end_block_margin(f.J_end, f.scale, model.length) == sig[-1]


@pytest.mark.parametrize("fixed", [[], ["R0.x", "n0.y"], ["p0", "R0"]])
def test_the_guards_end_pass_is_the_whole_jacobians_end_block(fixed: list[str]) -> None:
    """variational.end_jacobian (the fold guard's second pass, no control points) gives compute's J_end to
    the last bit, for masks with holes."""
    model = RodModel.circular(0.8, 0.002, 5e9, 0.303, 6240.0)
    jac = AnalyticJacobian(AnalyticConfig(fixed=fixed))
    plan = plan_points(model, np.array([0.16, 0.32, 0.48, 0.64, 0.1, 0.7, 0.8, 0.0]))
    g = model.grid
    for gamma in random_gammas(6, seed=5):
        Je = np.empty((6, 12))
        end_jacobian(gamma.p0, gamma.R0, gamma.n0, gamma.m0, g.h, g.packed, jac.mask, Je)
        assert np.array_equal(Je, jac.compute(model, gamma, plan).J_end)


def test_smallest_singular_pair_is_lapacks() -> None:
    """linalg.smallest_singular_pair (compiled one-sided Jacobi accumulating V) against numpy's SVD: σ_min
    to a few eps, and its vectors up to a common sign, with A v = σ u; u = 0 for a singular matrix."""
    rng = np.random.default_rng(7)
    for shape in [(6, 6), (9, 6), (12, 12)]:
        for _ in range(20):
            A = rng.normal(size=shape) * np.logspace(0, -6, shape[1])  # graded columns: a small σ_min
            u, v = np.empty(shape[0]), np.empty(shape[1])
            sig = smallest_singular_pair(A, u, v)
            U, S, Vt = np.linalg.svd(A, full_matrices=False)
            assert sig == pytest.approx(S[-1], rel=1e-9)
            sign = np.sign(v @ Vt[-1])
            assert np.allclose(sign * v, Vt[-1], atol=1e-8) and np.allclose(sign * u, U[:, -1], atol=1e-8)
            assert np.allclose(A @ v, sig * u, atol=1e-12 * np.abs(A).max())
    Z = np.zeros((6, 6))
    Z[:, :5] = rng.normal(size=(6, 5))
    u, v = np.empty(6), np.empty(6)
    assert smallest_singular_pair(Z, u, v) == 0.0 and not u.any() and abs(v[5]) == pytest.approx(1.0)
    for bad in (np.nan, np.inf):  # a non-finite matrix: NaN, not a finite wrong answer
        Z[2, 3] = bad
        assert math.isnan(smallest_singular_pair(Z, u, v)) and np.isnan(u).all() and np.isnan(v).all()


def test_margin_does_not_depend_on_p0() -> None:
    """The exact guard skips the p0 directions: h at p0 + d is h at p0 to the last bit (p feeds nothing back)."""
    model = RodModel.circular(0.8, 0.002, 5e9, 0.303, 6240.0)
    plan = plan_points(model, np.array([0.2, 0.4]))
    jac = AnalyticJacobian(AnalyticConfig())
    for i, g in enumerate(random_gammas(20, seed=2)):
        d = np.zeros(12)
        d[i % 3] = 10.0 ** (-3 - i % 4)
        assert fold_margin(jac.compute(model, g.perturbed(d), plan), model.length) == fold_margin(jac.compute(model, g, plan), model.length)


def guards(zone: float, ascent_zone: float, fixed: list[str] | None = None) -> tuple[FoldGuard, FoldGuard]:
    exact = AnalyticJacobian(AnalyticConfig(fixed=fixed or []))
    make: Any = lambda j: FoldGuard(zone, 0.0, 0.5, exact.mask, j, damping=1e-3, ascent_zone=ascent_zone,  # noqa: E731
                                    ascent_rate=0.5, ascent_cap=1.0)
    return make(exact), make(WrappedAnalytic(exact))


@pytest.mark.parametrize("fixed", [[], ["R0.x"], ["R0.z"], ["p0.z"]])  # (a hole in n0, m0 makes h 0: nothing to guard)
@pytest.mark.parametrize(("zone", "ascent_zone"), [(10.0, 10.0), (0.0, 10.0), (10.0, 0.0)])
def test_exact_guard_against_the_general_guard(near_fold: tuple[RodModel, Gamma0, PointPlan], zone: float, ascent_zone: float,
                                               fixed: list[str]) -> None:
    """Barrier (full gradient), ascent alone and barrier alone, with masks with holes. The exact guard's
    differences of h (one compiled pass over the perturbed end blocks, the margin at Γ0 from the loop's
    Jacobian) are the general path's bit for bit; its gradient from one end pass (fold.py, "Gradient"),
    which apply() uses, agrees with them to the differences' own truncation error (~1e-5 relative), and
    so do the corrected steps, with the same margin and verdicts."""
    model, gamma, plan = near_fold
    fast, slow = guards(zone, ascent_zone, fixed)
    jac = AnalyticJacobian(AnalyticConfig(fixed=fixed)).compute(model, gamma, plan)
    grad = slow.gradient(model, gamma, plan, jac.scale)
    assert np.array_equal(fast.gradient(model, gamma, plan, jac.scale), grad)
    h = fold_margin(jac, model.length)
    assert np.array_equal(fast.gradient(model, gamma, plan, jac.scale, h), grad)  # the margin at Γ0 from the loop's Jacobian
    one_pass = fast.gradient(model, gamma, plan, jac.scale, h, jac.J_end)
    assert not np.array_equal(one_pass, grad)  # really the other method
    assert np.abs(one_pass - grad).max() < 1e-4 * np.abs(grad).max()
    assert np.array_equal(one_pass == 0.0, grad == 0.0)  # the same fixed (and p0) columns
    rng = np.random.default_rng(3)
    acted = []
    for i in range(6):  # random steps, and steps down the margin's gradient (which the barrier must bend)
        # a step down the gradient by twice the margin: the barrier's condition needs it bent
        step = (1e-3 * rng.normal(size=12) if i % 2 else -2.0 * h / float(grad @ grad) * grad) * jac.scale
        a, b = fast.apply(step, jac, model, gamma, plan), slow.apply(step, jac, model, gamma, plan)
        # the correction is linear in the gradient, which differs by ~1e-5 relative: measured 2.4e-5 of the
        # step's largest entry at most over these 72 steps
        assert np.abs(a.step / jac.scale - b.step / jac.scale).max() < 1e-4 * np.abs(b.step / jac.scale).max()
        assert (a.margin, a.active, a.barrier) == (b.margin, b.active, b.barrier)
        acted.append(a.active)
    assert any(acted)  # the zones contain h: the guard really acted


def reference_profile(model: RodModel, breaks: list[float], factors: list[float]) -> dict[str, np.ndarray]:
    """What RodModel.with_profile built before its checks and products went to Python floats and
    broadcasting: each array np.repeat-ed over the pieces, stiffness times the piece's factor."""
    p, fac = len(factors), np.asarray(factors)[:, None]
    return {"breaks": np.asarray(breaks), "shear_stiffness": np.repeat(model.shear_stiffness, p, axis=0) * fac,
            "bending_stiffness": np.repeat(model.bending_stiffness, p, axis=0) * fac,
            "linear_density": np.repeat(model.linear_density, p), "rest_strain": np.repeat(model.rest_strain, p, axis=0),
            "rest_curvature": np.repeat(model.rest_curvature, p, axis=0)}


def test_scaled_and_profiled_models_hold_the_same_numbers() -> None:
    """The estimator's per-cycle model copies (scaled by a tuple of factors, then profiled) carry the
    numbers the numpy formulation gave, and so the same integration grid, bit for bit."""
    base = RodModel.circular(0.8, 0.002, 5e9, 0.303, 6240.0)
    rng = np.random.default_rng(4)
    for _ in range(20):
        a, e = float(np.exp(rng.normal())), float(np.exp(0.3 * rng.normal()))
        scaled = base.scaled(bending=(a / e, a * e), torsion=a)
        assert np.array_equal(scaled.bending_stiffness, base.bending_stiffness * np.array([a / e, a * e, a]))
        assert np.array_equal(scaled.shear_stiffness, base.shear_stiffness * np.ones(3))
        breaks, factors = [0.0, 0.264, 0.536, 0.8], np.exp(rng.normal(size=3)).tolist()
        profiled = scaled.with_profile(breaks, factors)
        for name, want in reference_profile(scaled, breaks, factors).items():
            got = getattr(profiled, name)
            assert got.shape == want.shape and np.array_equal(got, want), name
        rebuilt = RodModel(**{n: getattr(profiled, n) for n in ("length", "breaks", "shear_stiffness", "bending_stiffness",
                                                                 "linear_density", "rest_strain", "rest_curvature", "gravity",
                                                                 "distributed_moment", "n_segments")})
        assert np.array_equal(profiled.grid.packed, rebuilt.grid.packed)


def test_a_model_profiled_in_one_go_is_the_scaled_then_profiled_model() -> None:
    """RodModel.profiled (the estimators' per-cycle model: one call, the pieces' unchanged arrays made once
    per set of breaks) holds the numbers of scaled(...).with_profile(...) and with_options(rest_curvature=
    ...) on top, and so the same grid, bit for bit; it refuses what they refuse."""
    from dloctl.errors import ParameterError

    base = RodModel.circular(0.8, 0.002, 5e9, 0.303, 6240.0).with_options(rest_curvature=[0.1, -0.2, 0.05])
    rng = np.random.default_rng(7)
    for k in range(20):
        a, e = float(np.exp(rng.normal())), float(np.exp(0.3 * rng.normal()))
        # three and four pieces (the compiled path also gives the characteristic bending), nine (numpy's sum)
        breaks = [0.0, 0.264, 0.536, 0.8] if k % 2 else [0.0, 0.2, 0.4, 0.6, 0.8] if k % 4 else np.linspace(0.0, 0.8, 10).tolist()
        factors = np.exp(rng.normal(size=len(breaks) - 1)).tolist()
        u = None if k % 3 == 0 else rng.normal(size=3)
        want = base.scaled(bending=(a / e, a * e), torsion=a).with_profile(breaks, factors)
        if u is not None:
            want = want.with_options(rest_curvature=want.rest_curvature + u)
        got = base.profiled(breaks, factors, bending=(a / e, a * e), torsion=a, rest_curvature=u)
        for name in ("breaks", "shear_stiffness", "bending_stiffness", "linear_density", "rest_strain", "rest_curvature"):
            assert np.array_equal(getattr(got, name), getattr(want, name)), name
        assert np.array_equal(got.grid.packed, want.grid.packed) and got.characteristic_bending == want.characteristic_bending
    for kw, match in (({"bending": (0.0, 1.0)}, "bending_x"), ({"torsion": float("nan")}, "torsion"),
                      ({"factors": [1.0, -1.0, 1.0]}, "positive numbers"), ({"breaks": [0.0, 0.5, 0.4, 0.8]}, "breaks must increase"),
                      ({"rest_curvature": np.array([np.inf, 0.0, 0.0])}, "rest_curvature must be finite"),
                      ({"factors": [1.0, float("nan"), 1.0]}, "profile factors must be finite"),
                      ({"factors": [1.0, 1e305, 1.0]}, "shear_stiffness must be finite"),  # EA x 1e305 overflows
                      ({"factors": [1.0, 1e10, 1.0], "bending": (1e305, 1.0)}, "bending_stiffness must be finite")):
        args = {"breaks": [0.0, 0.3, 0.5, 0.8], "factors": [1.0, 2.0, 1.0], **kw}
        with pytest.raises(ParameterError, match=match):
            base.profiled(**args)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="homogeneous"):
        base.profiled([0.0, 0.4, 0.8], [1.0, 1.0]).profiled([0.0, 0.4, 0.8], [1.0, 1.0])
    # breaks given as a list of 0-d arrays, or nested: validated as before (the cache's key is a list of floats)
    got = base.profiled([np.array(0.0), np.array(0.4), np.array(0.8)], [1.0, 2.0])
    assert np.array_equal(got.grid.packed, base.profiled([0.0, 0.4, 0.8], [1.0, 2.0]).grid.packed)
    with pytest.raises(ParameterError, match="breaks must increase"):
        base.profiled([[0.0, 0.4, 0.8]], [1.0, 2.0])  # type: ignore[list-item]


def test_the_characteristic_bending_is_numpys_sum() -> None:
    """The mean bending stiffness on Python floats below 8 pieces is the numpy sum it replaced, bit for bit
    (random pieces, 1 to 11 of them)."""
    rng = np.random.default_rng(3)
    for _ in range(300):
        p = int(rng.integers(1, 12))
        L = float(rng.uniform(0.1, 3.0))
        breaks = np.concatenate([[0.0], np.sort(rng.uniform(0.0, L, p - 1)), [L]])
        m = RodModel(L, breaks, np.ones((p, 3)), rng.uniform(1e-3, 100.0, (p, 3)), np.ones(p), np.zeros((p, 3)), np.zeros((p, 3)))
        w = np.diff(m.breaks) / m.length
        assert m.characteristic_bending == float(np.sum(w * 0.5 * (m.bending_stiffness[:, 0] + m.bending_stiffness[:, 1])))


@pytest.mark.parametrize(("breaks", "factors", "match"), [
    ([0.0, 0.4, 0.4, 0.8], [1.0, 1.0, 1.0], "breaks must increase"),
    ([0.0, 0.4, 0.7], [1.0, 1.0], "breaks must increase strictly from 0 to length"),
    ([0.1, 0.4, 0.8], [1.0, 1.0], "breaks must increase"),
    ([0.0, 0.4, 0.8], [1.0, 0.0], "positive numbers"),
    ([0.0, 0.4, 0.8], [1.0], "2 positive numbers"),
    ([0.0, 0.4, 0.8], [1.0, float("nan")], "must be finite"),
])
def test_profile_checks_still_refuse(breaks: list[float], factors: list[float], match: str) -> None:
    """The Python-float checks of with_profile refuse what the numpy ones did, with the same messages."""
    from dloctl.errors import ParameterError

    with pytest.raises(ParameterError, match=match):
        RodModel.circular(0.8, 0.002, 5e9, 0.303, 6240.0).with_profile(breaks, factors)


def reference_prior_rows(u: Any, A: np.ndarray, row: int, col: int) -> None:
    """Unknowns.fill_prior_rows as it was written before its index arrays were built once."""
    n = u.size
    A[row + np.arange(n), col + np.arange(n)] = u.prior
    row += n
    for s in u.anchored:
        sl = u.slices[s.name]
        A[row + np.arange(s.size), col + np.arange(sl.start, sl.stop)] = s.anchor_m
        row += s.size
    for s in u.summed:
        sl = u.slices[s.name]
        A[row, col + sl.start : col + sl.stop] = s.sum_weight
        row += 1


@pytest.mark.parametrize("options", [
    {},
    {"anchor": 0.5, "slip_anchor": 0.3, "adapt_anisotropy": True, "adapt_rest_curvature": True},
    {"stiffness_pieces": 1, "adapt_slip": False},
])
def test_prior_rows_are_the_same(options: dict[str, Any]) -> None:
    """The fit's prior rows (random walk, anchors, the profile's sum) land on the same entries with the
    same weights as the per-cycle loops they replace, for the default unknowns and with every unknown on."""
    from dloctl_plugins.estimators.fit import FitConfig, fit_unknowns

    from dloctl.estimation import Unknowns

    model = RodModel.circular(0.8, 0.002, 5e9, 0.303, 6240.0)
    u = Unknowns(fit_unknowns(FitConfig(**options), model))
    rows = 25 + u.extra_rows
    got, want = np.zeros((rows, 14 + u.size)), np.zeros((rows, 14 + u.size))
    u.fill_prior_rows(got, 25, 13)
    reference_prior_rows(u, want, 25, 13)
    assert np.array_equal(got, want)
    assert np.count_nonzero(got) >= u.size  # at least the random-walk rows were written


def reference_packed(model: RodModel) -> np.ndarray:
    """RodModel.grid's packed rows as numpy built them before the compiled packer."""
    rows = np.empty((model.breaks.size - 1, 18))
    rows[:, 0:3] = 1.0 / model.shear_stiffness
    rows[:, 3:6] = 1.0 / model.bending_stiffness
    rows[:, 6:9] = model.rest_strain
    rows[:, 9:12] = model.rest_curvature
    rows[:, 12:15] = model.linear_density[:, None] * model.gravity[None, :]
    rows[:, 15:18] = model.distributed_moment
    return np.asarray(rows[model.layout.piece])


def test_compiled_grid_packing_is_numpys() -> None:
    """The compiled packer writes numpy's numbers: homogeneous, profiled, scaled, concatenated (three
    pieces of different properties, a rest curvature and a distributed moment) and, through the numpy
    fallback, a model whose arrays are not C-contiguous float64."""
    base = RodModel.circular(0.8, 0.002, 5e9, 0.303, 6240.0)
    other = RodModel.rectangular(0.5, 0.01, 0.01, 6.4e6, 0.5, 1100.0, n_segments=50).with_options(
        rest_curvature=[1.0, -0.5, 0.25])
    pieces = RodModel.concatenate([base, other, base.scaled(bending=0.5)], n_segments=77)
    fortran = np.asfortranarray(pieces.shear_stiffness)
    assert not fortran.flags.c_contiguous  # (3, 3) in Fortran order: the numpy path
    models = [base, base.scaled(bending=(1.3, 0.7), torsion=2.0).with_profile([0.0, 0.264, 0.536, 0.8], [1.0, 1.7, 0.3]),
              pieces, base.with_options(gravity=[0.3, -9.0, 1.0]),
              RodModel(**{**{n: getattr(pieces, n) for n in ("length", "breaks", "bending_stiffness", "linear_density", "rest_strain",
                                                             "rest_curvature", "gravity", "distributed_moment", "n_segments")},
                          "shear_stiffness": fortran})]
    for m in models:
        assert np.array_equal(m.grid.packed, reference_packed(m))
        assert m.grid.packed.shape == (m.layout.h.shape[0], 18)
