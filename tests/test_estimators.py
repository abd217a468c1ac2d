"""What each estimator computes, beyond the conformance test: eq. (4) exactly, the kinematic estimate's
far end on the measured gripper, the fit estimate's marker misfit going down."""

from __future__ import annotations

import numpy as np
import pytest

from dloctl import registry
from dloctl.contracts import EstimatorInput, Frame, PluginContext, Pose
from dloctl.errors import ConfigError
from dloctl.loop.task import tangent_frame
from dloctl.rod import Gamma0, RodModel, solve_clamped_clamped
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import exp_so3, log_so3

MARKERS = np.array([0.125, 0.25, 0.375])
H = tangent_frame(np.array([1.0, 0.0, 0.0]))


@pytest.fixture(scope="module")
def setup():
    model = RodModel.rectangular(0.5, 0.01, 0.01, 3.2e6, 0.5, 1100.0, n_segments=50)
    grippers = [Pose(np.zeros(3), H), Pose(np.array([0.4, 0.0, 0.02]), exp_so3(np.array([0.0, 0.2, 0.1])) @ H)]
    ctx = PluginContext(model=model, marker_s=MARKERS, arms=2, rng=np.random.default_rng(0))
    shape = solve_clamped_clamped(model, (grippers[0].p, grippers[0].R), (grippers[1].p, grippers[1].R))
    plan = plan_points(model, MARKERS)
    jac = registry.build("jacobian", "analytic", {}, ctx)
    return model, grippers, ctx, shape.gamma0, plan, jac


def test_vision_is_eq4_with_the_pose_from_the_robot(setup):
    model, grippers, ctx, g0, plan, _ = setup
    est = registry.build("estimator", "vision", {}, ctx)
    step = np.array([1e-3, -2e-3, 0.5e-3, 0.01, -0.02, 0.03, 0.01, 0.02, -0.03, 1e-3, 2e-3, -1e-3])
    moved = [Pose(grippers[0].p + 0.001, exp_so3(np.array([0.0, 0.0, 0.01])) @ grippers[0].R), grippers[1]]
    data = EstimatorInput(Frame(0.0, np.zeros((3, 3)), 1), np.zeros(9), moved, previous=g0, step=step)
    out = est.update(data)
    expected = g0.perturbed(step)  # Γ̂0,k = Γ̂0,k-1 + K J^†_{k-1} ε_k (the loop passes that step)
    assert np.array_equal(out.n0, expected.n0) and np.array_equal(out.m0, expected.m0)
    # ... with p0, R0 replaced by the measured s = 0 gripper (pose_from_robot, the default)
    assert np.array_equal(out.p0, moved[0].p) and np.allclose(out.R0, moved[0].R, atol=1e-15)
    raw = registry.build("estimator", "vision", {"pose_from_robot": False}, ctx).update(data)
    assert np.allclose(raw.p0, expected.p0) and np.allclose(raw.R0, expected.R0)


def test_kinematic_puts_the_model_far_end_on_the_measured_gripper(setup):
    model, grippers, ctx, g0, plan, jac = setup
    est = registry.build("estimator", "kinematic", {}, ctx)
    # the far gripper moved 5 mm and 0.02 rad since the previous estimate
    far = Pose(grippers[1].p + np.array([0.005, -0.002, 0.003]), exp_so3(np.array([0.02, 0.0, -0.01])) @ grippers[1].R)
    data = EstimatorInput(Frame(0.0, np.zeros((3, 3)), 1), np.zeros(9), [grippers[0], far], previous=g0,
                          jacobian=jac.compute(model, g0, plan))
    out = est.update(data)
    _, pe, Re = positions_at(model, out, plan_points(model, np.array([model.length])))
    # chord steps (the previous cycle's Jacobian, not re-evaluated) converge linearly; each shrinks the
    # residual at least 10x here, so 5 mm leaves at most 5 µm after the 3 default steps
    assert np.linalg.norm(pe - far.p) < 5e-6
    assert np.linalg.norm(log_so3(Re @ far.R.T)) < 5e-6 / model.length
    assert np.array_equal(out.p0, grippers[0].p)


def test_fit_follows_the_measured_markers(setup):
    model, grippers, ctx, g0, plan, jac = setup
    # the Γ0 fit alone (the stiffness estimate is tested below), with the weights this test was made for
    est = registry.build("estimator", "fit", {"pose_weight": 0.1, "damping": 1e-3, "adapt_stiffness": False}, ctx)
    pts0, _, _ = positions_at(model, g0, plan)
    # markers of a slightly different shape (another Γ0 between nearly the same ends)
    other = Gamma0(g0.p0, g0.R0, g0.n0 * 1.05, g0.m0 + np.array([0.0, 2e-4, 0.0]))
    target, _, _ = positions_at(model, other, plan)
    gam = g0
    misfits = []
    for _ in range(4):
        data = EstimatorInput(Frame(0.0, target, 1), np.zeros(9), grippers, previous=gam,
                              jacobian=jac.compute(model, gam, plan))
        gam = est.update(data)
        pts, _, _ = positions_at(model, gam, plan)
        misfits.append(float(np.sqrt(np.mean(np.sum((pts - target) ** 2, axis=1)))))
    initial = float(np.sqrt(np.mean(np.sum((pts0 - target) ** 2, axis=1))))
    assert initial > 1e-3  # the shapes really differ by millimetres
    # pose_weight 0.1 weighs the grasped-end poses too and the other shape's far end is
    # not at the gripper, so the fit settles on a compromise: monotone, and well below the start
    assert all(b <= a * 1.0001 for a, b in zip(misfits, misfits[1:], strict=False))
    assert misfits[-1] < 0.3 * initial
    # markers only (9 equations, 12 unknowns): the fit reaches them
    pure = registry.build("estimator", "fit", {"pose_weight": 0.0, "damping": 1e-3, "adapt_stiffness": False}, ctx)
    gam = g0
    for _ in range(4):
        data = EstimatorInput(Frame(0.0, target, 1), np.zeros(9), grippers, previous=gam,
                              jacobian=jac.compute(model, gam, plan))
        gam = pure.update(data)
    pts, _, _ = positions_at(model, gam, plan)
    pure_misfit = float(np.sqrt(np.mean(np.sum((pts - target) ** 2, axis=1))))
    # without the pose rows nothing holds the fit back but the Levenberg damping (1e-3 x mean curvature,
    # which slows the weakly observed directions): it gets closer than the weighted fit
    assert pure_misfit < misfits[-1] and pure_misfit < 0.2 * initial


def _frame_of(model, gamma, plan, rng=None, noise=0.0):
    pts, _, _ = positions_at(model, gamma, plan)
    if rng is not None:
        pts = pts + rng.normal(0.0, noise, pts.shape)
    return Frame(0.0, pts, 1)


@pytest.mark.parametrize("factor", [2.0, 0.6])
def test_fit_measures_the_stiffness_scale_at_t0(setup, factor):
    """Markers of a rod ``factor`` times stiffer in bending and torsion than the model (the reference is
    that factor, by construction): the t = 0 search finds it; with 0.2 mm noise to a few per cent."""
    model, grippers, ctx, _, plan, _ = setup
    true = model.scaled(bending=factor, torsion=factor)
    shape = solve_clamped_clamped(true, (grippers[0].p, grippers[0].R), (grippers[1].p, grippers[1].R))
    est = registry.build("estimator", "fit", {}, ctx)
    gam = est.initialize(EstimatorInput(_frame_of(true, shape.gamma0, plan), np.zeros(9), grippers))
    assert est.stiffness_scale == pytest.approx(factor, rel=2e-3)
    assert est.model.bending_stiffness[0, 0] == pytest.approx(factor * model.bending_stiffness[0, 0], rel=2e-3)
    assert est.last_misfit_m < 2e-5  # the adapted model reproduces the markers
    assert np.allclose(gam.n0, shape.gamma0.n0, rtol=0.02, atol=1e-4 * np.abs(shape.gamma0.n0).max())
    noisy = registry.build("estimator", "fit", {}, ctx)
    noisy.initialize(EstimatorInput(_frame_of(true, shape.gamma0, plan, np.random.default_rng(1), 2e-4), np.zeros(9), grippers))
    assert noisy.stiffness_scale == pytest.approx(factor, rel=0.05)
    # off: the configured model is kept
    off = registry.build("estimator", "fit", {"adapt_stiffness": False}, ctx)
    off.initialize(EstimatorInput(_frame_of(true, shape.gamma0, plan), np.zeros(9), grippers))
    assert off.model is model and off.stiffness_scale == 1.0


def test_fit_tracks_the_stiffness_while_the_grippers_move(setup):
    """Cycles after a wrong start (α = 1, truth 2) pull the estimate to the truth as the ends move, with
    the grippers weighed as near-constraints (pose_weight 3; the default 0.1 gets there more slowly:
    1.37 after these 60 cycles)."""
    model, grippers, ctx, _, plan, jac = setup
    true = model.scaled(bending=2.0, torsion=2.0)
    # the stiffness alone (with the default slip unknowns on, the end may also slide: 1.95 after these 60 cycles)
    est = registry.build("estimator", "fit", {"stiffness_prior_m": 0.05, "pose_weight": 3.0, "adapt_slip": False}, ctx)
    start = solve_clamped_clamped(model, (grippers[0].p, grippers[0].R), (grippers[1].p, grippers[1].R))
    gam, truth = start.gamma0, None
    for k in range(60):
        end = Pose(grippers[1].p + np.array([0.0, 0.0005 * k, 0.0]), grippers[1].R)
        ends = [grippers[0], end]
        truth = solve_clamped_clamped(true, (ends[0].p, ends[0].R), (end.p, end.R), guess=None if truth is None else truth.gamma0)
        data = EstimatorInput(_frame_of(true, truth.gamma0, plan), np.zeros(9), ends, previous=gam,
                              jacobian=jac.compute(est.model, gam, plan))
        gam = est.update(data)
    assert est.stiffness_scale == pytest.approx(2.0, rel=0.01)


@pytest.mark.parametrize("bad", [[2.0, 1.0], [2.0, 3.0], [0.5]])
def test_fit_rejects_a_bad_stiffness_range(setup, bad):
    # a parameter error is a ConfigError (exit 2), not a PluginError (a broken plugin)
    ctx = setup[2]
    with pytest.raises(ConfigError, match=r"estimator\.params\.stiffness_range"):
        registry.build("estimator", "fit", {"stiffness_range": bad}, ctx)


def test_fit_lapack_fallback_gives_the_compiled_step(setup, monkeypatch):
    # the compiled Cholesky solve may decline (damped Gram matrix not positive definite): the LU
    # fallback must then take the very same Gauss-Newton step
    import dloctl.estimation.stiffness as gauss_newton

    model, grippers, ctx, g0, plan, jac = setup
    other = Gamma0(g0.p0, g0.R0, g0.n0 * 1.05, g0.m0 + np.array([0.0, 2e-4, 0.0]))
    target, _, _ = positions_at(model, other, plan)
    data = EstimatorInput(Frame(0.0, target, 1), np.zeros(9), grippers, previous=g0,
                          jacobian=jac.compute(model, g0, plan))
    params = {"max_steps": 3}
    compiled = registry.build("estimator", "fit", params, ctx)
    fast = compiled.update(data)
    monkeypatch.setattr(gauss_newton, "normal_solve_into", lambda A, r, d, out: False)
    lapack = registry.build("estimator", "fit", params, ctx)
    slow = lapack.update(data)
    # Cholesky and LU differ only by rounding: ~cond x eps, cond <= 1 / damping = 1e8 here
    for a, b in ((fast.n0, slow.n0), (fast.m0, slow.m0), (fast.p0, slow.p0), (fast.R0, slow.R0)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-14)
    assert compiled.stiffness_scale == pytest.approx(lapack.stiffness_scale, rel=1e-9)
    assert compiled.last_misfit_m == pytest.approx(lapack.last_misfit_m, rel=1e-7)
    assert not np.allclose(fast.n0, g0.n0, rtol=1e-6)  # a real step was taken


def test_a_gauss_newton_step_that_is_not_finite_is_no_step(setup, monkeypatch):
    """A run-away trial (robustness battery, heterogeneous seed 102 with controller.damping=1e-2: forces of
    300 N on the steel cable) overflowed the Gram matrix: the NaN step reached Gamma0 and the trial ended
    as an error (ParameterError: p0 must be finite). A step that is not finite is now no step: fit and
    force_torque keep the estimate they had."""
    import dloctl.estimation.stiffness as gauss_newton

    out = np.empty(3)
    assert not gauss_newton.damped_step(np.full((6, 3), 1e200), np.ones(6), 1e-3, out) and np.all(out == 0.0)
    assert gauss_newton.damped_step(np.eye(3), np.array([1.0, 2.0, 3.0]), 0.0, out) and np.allclose(out, [1.0, 2.0, 3.0])
    model, grippers, ctx, g0, plan, jac = setup
    other = Gamma0(g0.p0, g0.R0, g0.n0 * 1.05, g0.m0 + np.array([0.0, 2e-4, 0.0]))
    target, _, _ = positions_at(model, other, plan)
    data = EstimatorInput(Frame(0.0, target, 1), np.zeros(9), grippers, previous=g0, jacobian=jac.compute(model, g0, plan))

    def overflowed(A, r, d, out):
        out[:] = np.nan
        return True

    monkeypatch.setattr(gauss_newton, "normal_solve_into", overflowed)
    est = registry.build("estimator", "fit", {"max_steps": 3}, ctx).update(data)
    assert np.array_equal(est.n0, g0.n0) and np.array_equal(est.p0, g0.p0) and np.array_equal(est.R0, g0.R0)
