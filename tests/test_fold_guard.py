"""The fold guard (dloctl.control.fold): its margin is the conjugate-point matrix at s = L, and its
corrected step satisfies the barrier condition while moving the markers' prediction as little as it can."""

from __future__ import annotations

import numpy as np
import pytest

from dloctl import registry
from dloctl.config import ControllerConfig
from dloctl.contracts import PluginContext, Pose
from dloctl.control.analytic import AnalyticConfig, AnalyticJacobian
from dloctl.control.fold import FoldGuard, fold_margin
from dloctl.loop.task import tangent_frame
from dloctl.rod import RodModel, solve_clamped_clamped
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.shooting import conjugate_point_determinants
from dloctl.rod.so3 import exp_so3, log_so3

EXACT = AnalyticJacobian(AnalyticConfig())  # the guard differentiates the loop's Jacobian; exact here

MARKERS = np.array([0.125, 0.25, 0.375])
H = tangent_frame(np.array([1.0, 0.0, 0.0]))


@pytest.fixture(scope="module")
def case():
    model = RodModel.rectangular(0.5, 0.01, 0.01, 6.4e6, 0.5, 1100.0, n_segments=50)
    ctx = PluginContext(model=model, marker_s=MARKERS, arms=2, rng=np.random.default_rng(0))
    start = Pose(np.zeros(3), H)
    end = Pose(np.array([0.38, 0.03, 0.02]), exp_so3(np.array([0.1, 0.5, 0.2])) @ H)
    shape = solve_clamped_clamped(model, (start.p, start.R), (end.p, end.R))
    assert shape.stable
    plan = plan_points(model, MARKERS)
    jac = registry.build("jacobian", "analytic", {}, ctx).compute(model, shape.gamma0, plan)
    return model, shape, plan, jac


def test_margin_is_the_scaled_end_pose_block_and_tracks_the_conjugate_point_test(case):
    model, shape, plan, jac = case
    L = model.length
    g = shape.gamma0
    # independent reference: central differences of the s = L pose over (n0, m0) through the IVP
    Y = np.empty((6, 6))
    for i in range(6):
        d = np.zeros(12)
        d[6 + i] = 1e-6 * jac.scale[6 + i]
        _, pp, Rp = positions_at(model, g.perturbed(d), plan)
        _, pm, Rm = positions_at(model, g.perturbed(-d), plan)
        Y[:3, i] = (pp - pm) / (2e-6 * L)
        Y[3:, i] = log_so3(Rp @ Rm.T) / 2e-6
    ref = np.linalg.svd(Y, compute_uv=False)[-1]
    assert fold_margin(jac, L) == pytest.approx(ref, rel=1e-5)
    # a stable equilibrium: det Y(s) keeps its sign over (0, L] (the conjugate-point test), and the margin
    # is bounded away from 0
    dets = conjugate_point_determinants(shape)
    # (det Y(s) starts at 0 for s -> 0; the first 2 % are skipped as in dloctl.rod.shooting.is_stable)
    assert np.all(np.sign(dets[len(dets) // 50 :]) == np.sign(dets[-1]))
    assert fold_margin(jac, L) > ControllerConfig().fold_floor  # outside the guard's floor


def gradients(model: RodModel, end: np.ndarray, turn: np.ndarray, markers: np.ndarray, fixed: list[str]):
    """At the clamped-clamped equilibrium from the origin to (end, exp(turn)) (tangent frame H): the guard's
    one-pass gradient, its forward differences of h, and the independent reference — central differences
    of h itself, each a fresh whole Jacobian at Γ0 ± 1e-4 (scaled) along a free column (truncation ~1e-8
    relative) — and the free columns."""
    shape = solve_clamped_clamped(model, (np.zeros(3), H), (np.asarray(end, dtype=float), exp_so3(np.asarray(turn, dtype=float)) @ H))
    plan = plan_points(model, markers)
    exact = AnalyticJacobian(AnalyticConfig(fixed=fixed))
    jac = exact.compute(model, shape.gamma0, plan)
    guard = FoldGuard(zone=1.0, floor=0.0, rate=0.5, mask=exact.mask, jacobian=exact)
    ref = np.zeros(12)
    for k in np.flatnonzero(exact.mask):
        d = np.zeros(12)
        d[k] = 1e-4 * jac.scale[k]
        hp = fold_margin(exact.compute(model, shape.gamma0.perturbed(d), plan), model.length)
        hm = fold_margin(exact.compute(model, shape.gamma0.perturbed(-d), plan), model.length)
        ref[k] = (hp - hm) / 2e-4
    one = guard.gradient(model, shape.gamma0, plan, jac.scale, J_end=jac.J_end)
    return one, guard.gradient(model, shape.gamma0, plan, jac.scale), ref, exact.mask


@pytest.mark.parametrize("fixed", [[], ["R0.x", "p0.z"], ["p0", "R0"]])  # (a hole in n0, m0 makes h 0)
@pytest.mark.parametrize(("end", "turn"), [((0.38, 0.03, 0.02), (0.1, 0.5, 0.2)), ((0.3, 0.1, -0.05), (0.6, -0.4, 1.0)),
                                           ((0.45, 0.0, 0.0), (0.0, 0.0, 0.0))])
def test_one_pass_gradient_is_the_margins_derivative(case, fixed, end, turn):
    """The guard's gradient from J_end and one end pass (fold.py, "Gradient": the singular vectors and the
    mixed partials; the bracket of the world-frame rotation increments drops out) against central
    differences of h (:func:`gradients`): within 2e-5 of its largest entry — at least as well as the
    forward differences of h it replaces (measured 2e-7 to 1e-5 against 2e-6 to 1.5e-5) — on three bent
    strips, one of them straight-ended, with p0 and R0 free or fixed."""
    ours, forward, ref, mask = gradients(case[0], end, turn, MARKERS, fixed)
    assert np.abs(ref).max() > 1e-4  # h really varies here
    assert np.abs(ours - ref).max() < 2e-5 * np.abs(ref).max()
    assert not np.any(ours[~mask])
    assert np.abs(ours - ref).max() <= 1.5 * np.abs(forward - ref).max()  # no worse than what it replaces


def test_one_pass_gradient_on_a_buckled_steel_cable():
    """The steel cable's model (conf/object/steel_cable.yaml) compressed from 0.8 m to 0.6 m between aligned
    grippers: forward differences of h are off by ~3e-4 of the largest entry there (measured 3.3e-4), the
    one pass by ~3e-6, against central differences of h (:func:`gradients`)."""
    model = RodModel.circular(0.8, 0.002, 5e9, 0.303, 6240.0)
    one, forward, ref, _ = gradients(model, [0.6, 0.0, 0.0], [0.0, 0.0, 0.0], np.array([0.16, 0.32, 0.48, 0.64]), [])
    assert np.abs(one - ref).max() < 2e-5 * np.abs(ref).max()
    assert np.abs(forward - ref).max() > 10 * np.abs(one - ref).max()


def test_a_non_finite_pass_falls_back_to_differences_of_h(case, monkeypatch):
    """If the one pass gives a non-finite gradient (the pass at Γ0 + ε w left the finite range), the guard
    takes forward differences of h instead: never a NaN step from the gradient."""
    model, shape, plan, jac = case
    exact = AnalyticJacobian(AnalyticConfig())
    guard = FoldGuard(zone=1.0, floor=0.0, rate=0.5, mask=exact.mask, jacobian=exact)
    monkeypatch.setattr(exact, "fold_gradient", lambda *a, **k: np.full(12, np.nan))
    got = guard.gradient(model, shape.gamma0, plan, jac.scale, J_end=jac.J_end)
    assert np.array_equal(got, guard.gradient(model, shape.gamma0, plan, jac.scale)) and np.all(np.isfinite(got))
    out = guard.apply(-1e-3 * got / np.linalg.norm(got) * jac.scale, jac, model, shape.gamma0, plan)
    assert np.all(np.isfinite(out.step))


def test_no_end_pass_for_an_ascent_without_a_null_space(case, monkeypatch):
    """In the ascent's zone but above the barrier's, with as many marker rows as free coordinates (four
    markers, two arms: the steel and sheathed cables' default) there is no null space to climb in: the
    guard computes no gradient and returns the step unchanged."""
    model, shape, _, _ = case
    plan = plan_points(model, np.array([0.1, 0.2, 0.3, 0.4]))
    exact = AnalyticJacobian(AnalyticConfig())
    jac = exact.compute(model, shape.gamma0, plan)
    h = fold_margin(jac, model.length)
    calls = []
    real = exact.fold_gradient
    monkeypatch.setattr(exact, "fold_gradient", lambda *a, **k: calls.append(1) or real(*a, **k))
    guard = FoldGuard(zone=0.5 * h, floor=0.0, rate=0.5, mask=exact.mask, jacobian=exact, ascent_zone=2 * h, ascent_rate=0.5)
    step = 1e-3 * np.linspace(-1, 1, 12) * jac.scale
    out = guard.apply(step, jac, model, shape.gamma0, plan)
    assert not out.active and np.array_equal(out.step, step) and not calls
    # with three markers (9 rows) the same zones do take the pass and ascend
    plan3 = plan_points(model, MARKERS)
    jac3 = exact.compute(model, shape.gamma0, plan3)
    out3 = guard.apply(step, jac3, model, shape.gamma0, plan3)
    assert calls == [1] and out3.active


def test_guard_is_idle_outside_its_zone(case):
    model, shape, plan, jac = case
    guard = FoldGuard(zone=1e-6, floor=0.0, rate=0.2, mask=jac.mask, jacobian=EXACT)
    step = np.linspace(-1, 1, 12) * 1e-3 * jac.scale
    out = guard.apply(step, jac, model, shape.gamma0, plan)
    assert not out.active and out.step is step and guard.activations == 0


def test_guard_step_meets_the_barrier_and_bends_the_markers_least(case):
    model, shape, plan, jac = case
    h = fold_margin(jac, model.length)
    floor = 0.9 * h  # a zone and floor around the current margin make the barrier bind
    guard = FoldGuard(zone=2 * h, floor=floor, rate=0.2, mask=jac.mask, jacobian=EXACT)
    grad = guard.gradient(model, shape.gamma0, plan, jac.scale)
    # a nominal step straight down the margin's gradient (towards the fold)
    step = -0.05 * grad / np.linalg.norm(grad) * jac.scale
    out = guard.apply(step, jac, model, shape.gamma0, plan)
    assert out.active and guard.activations == 1
    dz = out.step / jac.scale
    assert grad @ dz >= -0.2 * (h - floor) - 1e-12  # the discrete barrier condition
    # the margin one step later, by integration, stays above the floor (the condition is first order)
    moved = registry.build("jacobian", "analytic", {}, PluginContext(model, MARKERS, 2, np.random.default_rng(0)))
    assert fold_margin(moved.compute(model, shape.gamma0.perturbed(out.step), plan), model.length) > floor
    # least change of the markers' predicted motion: no other correction meeting the same condition
    # along ∇h moves them less
    Js = jac.J * jac.scale
    ours = np.linalg.norm(Js @ (dz - step / jac.scale))
    need = -0.2 * (h - floor) - grad @ (step / jac.scale)
    naive = np.linalg.norm(Js @ (need / (grad @ grad) * grad))
    assert ours < naive


def test_ascent_climbs_the_margin_in_the_null_space_of_the_markers(case):
    model, shape, plan, jac = case
    h = fold_margin(jac, model.length)
    rate, zone = 0.2, h + 1e-4  # just below the ascent zone (a small, first-order ascent); no barrier
    guard = FoldGuard(zone=0.0, floor=0.0, rate=0.2, mask=jac.mask, jacobian=EXACT, ascent_zone=zone, ascent_rate=rate, ascent_cap=100.0)
    grad = guard.gradient(model, shape.gamma0, plan, jac.scale)
    step = -1e-3 * grad / np.linalg.norm(grad) * jac.scale  # a nominal step towards the fold
    out = guard.apply(step, jac, model, shape.gamma0, plan)
    assert out.active and not out.barrier and guard.activations == 0
    change = out.step / jac.scale - step / jac.scale
    Js = jac.J * jac.scale
    # the added component moves no marker to first order
    assert np.linalg.norm(Js @ change) < 1e-8 * np.linalg.norm(Js, 2) * np.linalg.norm(change)
    assert np.linalg.norm(change) > 0
    # independent reference: the margin's derivative along the final step by central differences of
    # h itself (fresh Jacobians): the margin now rises by rate x (zone - h) per step (first order)
    ana = registry.build("jacobian", "analytic", {}, PluginContext(model, MARKERS, 2, np.random.default_rng(0)))
    eps = 1e-3
    hp = fold_margin(ana.compute(model, shape.gamma0.perturbed(eps * out.step), plan), model.length)
    hm = fold_margin(ana.compute(model, shape.gamma0.perturbed(-eps * out.step), plan), model.length)
    assert (hp - hm) / (2 * eps) == pytest.approx(rate * (zone - h), rel=0.02)
    # the nominal step alone lowered it: the ascent really changed the outcome
    hp = fold_margin(ana.compute(model, shape.gamma0.perturbed(eps * step), plan), model.length)
    assert hp < h


def test_ascent_never_outgrows_the_nominal_step(case):
    model, shape, plan, jac = case
    h = fold_margin(jac, model.length)
    guard = FoldGuard(zone=0.0, floor=0.0, rate=0.2, mask=jac.mask, jacobian=EXACT, ascent_zone=2 * h, ascent_rate=0.2, ascent_cap=0.1)
    grad = guard.gradient(model, shape.gamma0, plan, jac.scale)
    dz = -1e-3 * grad / np.linalg.norm(grad)
    out = guard.apply(dz * jac.scale, jac, model, shape.gamma0, plan)
    assert np.linalg.norm(out.step / jac.scale - dz) == pytest.approx(0.1 * np.linalg.norm(dz), rel=1e-9)
    # a zero step (at the target) gets no ascent at all
    zero = guard.apply(np.zeros(12), jac, model, shape.gamma0, plan)
    assert not zero.active and not np.any(zero.step)


@pytest.mark.parametrize("fixed", [slice(0, 6), slice(0, 3)])
def test_no_ascent_without_redundancy(case, fixed):
    # one arm (p0, R0 fixed: 6 free columns) or p0 fixed (9): no more free coordinates than marker
    # rows, so no null space to climb in; the step is returned unchanged
    model, shape, plan, jac = case
    h = fold_margin(jac, model.length)
    mask = np.ones(12, dtype=bool)
    mask[fixed] = False
    guard = FoldGuard(zone=0.0, floor=0.0, rate=0.2, mask=mask, jacobian=EXACT, ascent_zone=2 * h, ascent_rate=0.2)
    step = np.where(mask, np.linspace(-1, 1, 12), 0.0) * 1e-3 * jac.scale
    out = guard.apply(step, jac, model, shape.gamma0, plan)
    assert not out.active and np.array_equal(out.step, step)


def test_guard_around_the_adaptive_jacobian_takes_its_model_jacobians_end_pass(case, monkeypatch):
    """``jacobian=adaptive`` corrects the marker rows only and hands on its model Jacobian's J_end: the guard
    takes the exact one-pass gradient from that Jacobian (no whole Jacobian per direction through the
    wrapper) and corrects a step exactly as the guard of the plain analytic Jacobian does."""
    from dloctl.control.adaptive import AdaptiveConfig, AdaptiveJacobian

    model, shape, plan, jac = case
    ctx = PluginContext(model=model, marker_s=MARKERS, arms=2, rng=np.random.default_rng(0))
    adaptive = AdaptiveJacobian(AdaptiveConfig(), ctx)
    assert adaptive.end_block_source is adaptive.inner
    ajac = adaptive.compute(model, shape.gamma0, plan)
    np.testing.assert_array_equal(ajac.J_end, jac.J_end)
    h = fold_margin(jac, model.length)
    plain = FoldGuard(zone=2 * h, floor=0.9 * h, rate=0.2, mask=jac.mask, jacobian=EXACT)
    wrapped = FoldGuard(zone=2 * h, floor=0.9 * h, rate=0.2, mask=jac.mask, jacobian=adaptive)
    grad = plain.gradient(model, shape.gamma0, plan, jac.scale)
    step = -0.05 * grad / np.linalg.norm(grad) * jac.scale  # towards the fold: the barrier binds
    whole: list[int] = []
    compute = adaptive.compute
    monkeypatch.setattr(adaptive, "compute", lambda *a, **k: whole.append(1) or compute(*a, **k))
    passes: list[int] = []
    one_pass = adaptive.inner.fold_gradient
    monkeypatch.setattr(adaptive.inner, "fold_gradient", lambda *a, **k: passes.append(1) or one_pass(*a, **k))
    out = wrapped.apply(step, ajac, model, shape.gamma0, plan)
    ref = plain.apply(step, jac, model, shape.gamma0, plan)
    assert out.active and out.barrier and ref.active
    assert passes == [1] and not whole  # one end pass for the guarded step, no whole Jacobian
    np.testing.assert_array_equal(out.step, ref.step)
