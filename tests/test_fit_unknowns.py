"""The fit estimator's model unknowns beyond the stiffness scale (docs/robustness.md): a stiffness
profile, the anisotropy, a uniform rest curvature and the slip of the s = L end in its gripper.

Each test builds the true object with one error of known size (the reference value, by construction),
moves the s = L gripper slowly as a trial does, feeds the exact markers of the true equilibrium and
checks that the estimate approaches the truth, and that the model's markers then fit. The rod is
test_estimators' 0.5 m rubber band with three markers.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from dloctl import registry
from dloctl.contracts import DescribingEstimator, EstimatorInput, Frame, PluginContext, Pose
from dloctl.errors import ConfigError
from dloctl.loop.task import tangent_frame
from dloctl.rod import RodModel, solve_clamped_clamped
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import exp_so3

MARKERS = np.array([0.125, 0.25, 0.375])
H = tangent_frame(np.array([1.0, 0.0, 0.0]))
START = Pose(np.zeros(3), H)
END = Pose(np.array([0.4, 0.0, 0.02]), exp_so3(np.array([0.0, 0.2, 0.1])) @ H)


def model() -> RodModel:
    return RodModel.rectangular(0.5, 0.01, 0.01, 3.2e6, 0.5, 1100.0, n_segments=50)


def track(true: RodModel, params: dict, cycles: int = 150, slip: tuple[float, float] = (0.0, 0.0), last: dict | None = None,  # type: ignore[no-untyped-def]
          carry: bool = False):
    """Run the estimator over ``cycles`` cycles of a slow 3D motion of the s = L gripper; the true rod's
    s = L end sits ``slip`` = (along [m], about [rad]) its gripper's z axis. Returns (estimator, misfit);
    ``last`` (a dict) receives the last cycle's estimate, grippers and the Jacobian plugin. ``carry``:
    each Jacobian carries the directions the estimator asks for, as the loop's shape step does."""
    base = model()
    plan = plan_points(base, MARKERS)
    ctx = PluginContext(model=base, marker_s=MARKERS, arms=2, rng=np.random.default_rng(0))
    jac = registry.build("jacobian", "analytic", {}, ctx)
    est = registry.build("estimator", "fit", params, ctx)
    truth = gam = None
    misfit = math.nan
    for k in range(cycles):
        t = k / cycles
        g = Pose(END.p + np.array([-0.03 * t, 0.04 * math.sin(3 * t), 0.03 * t]), exp_so3(np.array([0.3 * t, -0.2 * t, 0.4 * t])) @ END.R)
        rod_end = Pose(g.p + slip[0] * g.R[:, 2], g.R @ exp_so3(np.array([0.0, 0.0, slip[1]])))
        truth = solve_clamped_clamped(true, (START.p, START.R), (rod_end.p, rod_end.R), guess=None if truth is None else truth.gamma0)
        pts, _, _ = positions_at(true, truth.gamma0, plan_points(true, MARKERS))
        frame = Frame(0.01 * k, pts, k + 1)
        if gam is None:
            gam = est.initialize(EstimatorInput(frame, np.zeros(9), [START, g]))
        else:
            dirs = est.parameter_directions(est.model, gam) if carry else None
            J = jac.compute(est.model, gam, plan) if dirs is None else jac.compute_with(est.model, gam, plan, dirs)
            gam = est.update(EstimatorInput(frame, np.zeros(9), [START, g], previous=gam, jacobian=J))
        model_pts, _, _ = positions_at(est.model, gam, plan)
        misfit = float(np.sqrt(np.mean(np.sum((model_pts - pts) ** 2, axis=1))))
    if last is not None:
        last.update(gamma=gam, grippers=[START, g], jacobian=jac, plan=plan)
    return est, misfit


def test_a_stiffness_profile_is_learnt_where_one_scale_cannot_fit() -> None:
    """True: 2 x [0.5, 1, 2] on the thirds (the estimator's own pieces). One scale leaves a misfit the
    three-piece profile removes, and the profile's pieces come out in the true order and near 1 : 2 : 4."""
    true = model().scaled(bending=2.0, torsion=2.0).with_profile([0.0, 0.5 / 3, 1.0 / 3, 0.5], [0.5, 1.0, 2.0])
    one, misfit_one = track(true, {"stiffness_pieces": 1})
    three, misfit_three = track(true, {})  # the default: three pieces
    prof = three.stiffness_profile
    assert prof[0] < prof[1] < prof[2]
    assert prof[1] / prof[0] == pytest.approx(2.0, rel=0.3) and prof[2] / prof[1] == pytest.approx(2.0, rel=0.3)
    assert misfit_three < 0.3 * misfit_one
    assert len(one.stiffness_profile) == 1


def test_the_anisotropy_is_learnt() -> None:
    true = model().scaled(bending=(2.0, 3.0), torsion=2.0)  # EIy / EIx = 1.5
    est, misfit = track(true, {"adapt_anisotropy": True})
    assert isinstance(est, DescribingEstimator)
    assert est.model_unknowns()["anisotropy"] == pytest.approx(1.5, rel=0.15) and misfit < 2e-4


def test_a_rest_curvature_moves_only_as_far_as_the_markers_demand() -> None:
    """A uniform rest curvature is nearly unobservable between two clamped ends: a straight model with
    another end wrench fits this rod's markers to 0.23 mm (m_model = m_true + R K u* would need
    (R K u*)' = 0). The unknown must then stay near neutral and not spoil the fit (measured: ~0.1 1/m)."""
    true = model().scaled(bending=2.0, torsion=2.0).with_options(rest_curvature=np.array([2.0, 0.0, 0.0]))
    est, misfit = track(true, {"adapt_rest_curvature": True})
    _, misfit_plain = track(true, {})
    u = est.model_unknowns()["rest_curvature"]
    assert np.abs(u).max() < 0.3 and misfit <= misfit_plain * 1.05


def test_a_slip_is_learnt_and_reported_once() -> None:
    true = model().scaled(bending=2.0, torsion=2.0)
    est, misfit = track(true, {}, slip=(0.012, 0.6))  # on by default
    u = est.model_unknowns()
    # along the axis: found; about it: a nearly straight soft band shows no twist at its centreline
    # markers, so the estimate stays small (a bent steel cable shows it: docs/robustness.md)
    assert u["slip_along_m"] == pytest.approx(0.012, abs=0.002) and 0 <= u["slip_about_rad"] < 0.6
    events = est.take_events()
    assert events.startswith("slip: the s = L end sits +") and "compensated" in events
    assert est.take_events() == ""  # reported once
    plain, misfit_plain = track(true, {"adapt_slip": False}, slip=(0.012, 0.6))
    assert misfit < misfit_plain  # without the unknowns the model cannot put its end there


def test_without_errors_the_unknowns_stay_at_their_neutral_values() -> None:
    true = model().scaled(bending=2.0, torsion=2.0)
    est, misfit = track(true, {"stiffness_pieces": 3, "adapt_anisotropy": True, "adapt_rest_curvature": True, "adapt_slip": True})
    u = est.model_unknowns()
    prof = np.array(u["stiffness_profile"])
    assert prof.max() / prof.min() < 1.15 and u["anisotropy"] == pytest.approx(1.0, abs=0.1)
    assert np.abs(u["rest_curvature"]).max() < 0.3 and abs(u["slip_along_m"]) < 0.002 and abs(u["slip_about_rad"]) < 0.1
    assert misfit < 1e-4 and est.take_events() == ""


def test_bad_unknown_settings_are_refused() -> None:
    ctx = PluginContext(model=model(), marker_s=MARKERS, arms=2, rng=np.random.default_rng(0))
    with pytest.raises(ConfigError, match="profile_range"):
        registry.build("estimator", "fit", {"profile_range": [2.0, 3.0]}, ctx)
    with pytest.raises(ConfigError, match="stiffness_pieces"):
        registry.build("estimator", "fit", {"stiffness_pieces": 0}, ctx)
    hetero = PluginContext(model=model().with_profile([0.0, 0.25, 0.5], [1.0, 2.0]), marker_s=MARKERS, arms=2, rng=np.random.default_rng(0))
    with pytest.raises(ConfigError, match="homogeneous object model"):
        registry.build("estimator", "fit", {"stiffness_pieces": 3}, hetero)


def test_a_restart_solves_between_the_ends_the_slip_estimate_gives() -> None:
    """The misfit restart and the fit must agree on where the s = L end is: the restart's input has the
    last gripper moved by the slip estimate (along, then about its z axis), the others unchanged."""
    ctx = PluginContext(model=model(), marker_s=MARKERS, arms=2, rng=np.random.default_rng(0))
    est = registry.build("estimator", "fit", {}, ctx)
    data = EstimatorInput(Frame(0.0, np.zeros((3, 3)), 1), np.zeros(9), [START, END])
    assert est._slipped(data) is data  # no slip estimated yet
    est.unknowns.get("slip_along_m", est.unknowns.model_values)[:] = 0.01
    est.unknowns.get("slip_about_rad", est.unknowns.model_values)[:] = 0.5
    moved = est._slipped(data)
    assert moved.grippers[0] is START
    np.testing.assert_allclose(moved.grippers[1].p, END.p + 0.01 * END.R[:, 2])
    np.testing.assert_allclose(moved.grippers[1].R, END.R @ exp_so3(np.array([0.0, 0.0, 0.5])))


def test_anchored_unknowns_relax_where_the_markers_do_not_pin_them_and_are_learnt_where_they_do() -> None:
    """``anchor`` (docs/robustness.md, "Anchored unknowns"): the nearly unobservable uniform rest
    curvature of the test above stays nearer neutral with the anchor than without, while the profile,
    which the markers do see, is still learnt as in the first test (pieces near 1 : 2 : 4)."""
    true = model().scaled(bending=2.0, torsion=2.0).with_options(rest_curvature=np.array([2.0, 0.0, 0.0]))
    free, _ = track(true, {"adapt_rest_curvature": True})
    anchored, misfit = track(true, {"adapt_rest_curvature": True, "anchor": 0.3})
    u_free = np.abs(free.model_unknowns()["rest_curvature"]).max()
    u_anchored = np.abs(anchored.model_unknowns()["rest_curvature"]).max()
    assert u_anchored < 0.8 * u_free and misfit < 5e-4
    profiled = model().scaled(bending=2.0, torsion=2.0).with_profile([0.0, 0.5 / 3, 1.0 / 3, 0.5], [0.5, 1.0, 2.0])
    est, _ = track(profiled, {"anchor": 0.3})
    prof = est.stiffness_profile
    assert prof[1] / prof[0] == pytest.approx(2.0, rel=0.3) and prof[2] / prof[1] == pytest.approx(2.0, rel=0.3)


def test_the_anchor_settings_reach_the_unknowns() -> None:
    from dloctl_plugins.estimators.fit import FitConfig, fit_unknowns

    specs = {s.name: s for s in fit_unknowns(FitConfig(anchor=0.1, slip_anchor=0.2), model())}
    assert specs["stiffness_pieces"].anchor_m == pytest.approx(0.1 * FitConfig().profile_prior_m)
    assert specs["slip_about_rad"].anchor_m == pytest.approx(0.2 * FitConfig().slip_prior * model().length)
    assert all(s.anchor_m == 0 for s in fit_unknowns(FitConfig(), model()))  # off by default


# --- exact columns (estimator.params.columns=exact): forward sensitivities instead of rebuilt models ---


def _central(f, h: float = 1e-6) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Central finite difference of the columns' rows (markers, s = L position, s = L rotation vector)."""
    from dloctl.rod.so3 import log_so3

    a, b = f(h), f(-h)
    return np.concatenate([((a[0] - b[0]) / (2 * h)).reshape(-1), (a[1] - b[1]) / (2 * h), log_so3(a[2] @ b[2].T) / (2 * h)])


@pytest.mark.parametrize("pieces", [3, 8])
def test_the_exact_columns_are_the_derivatives_the_finite_difference_columns_approximate(pieces: int) -> None:
    """Reference: central finite differences (step 1e-6) of the estimator's own models — built by
    AdaptedModel.at at θ ± h, the unknowns ± h — integrated by the IVP kernel; the exact columns are the
    discrete IVP's derivatives, so they agree to the differences' truncation (measured ~1e-9). Every kind
    of model unknown (the profile's pieces, the anisotropy, the rest curvature) and θ with its wrench, at
    control points off the grid's nodes and out of arclength order, on a bent, loaded rod; with 8 pieces
    13 directions, more than one compiled pass carries (12): two passes."""
    from dloctl_plugins.estimators.fit import FitConfig, fit_unknowns

    from dloctl.estimation.stiffness import AdaptedModel
    from dloctl.estimation.unknowns import Unknowns
    from dloctl.rod import Gamma0

    base = model()
    config = FitConfig(adapt_anisotropy=True, adapt_rest_curvature=True, stiffness_pieces=pieces)
    profile = np.linspace(0.3, -0.4, pieces)  # then η, u* (3), the slip's two
    values = np.concatenate([profile, [0.2, 0.5, -0.3, 0.2, 0.0, 0.0]])
    fd, exact = (AdaptedModel(base, Unknowns(fit_unknowns(config, base)), 0.002, exact=e) for e in (False, True))
    for a in (fd, exact):
        a.set(0.4, force=True, values=values.copy())
    assert exact.model.bending_stiffness.tolist() == fd.model.bending_stiffness.tolist()
    gamma = Gamma0(np.zeros(3), exp_so3(np.array([0.3, -0.2, 0.1])), np.array([0.3, -0.1, 0.2]), np.array([0.01, 0.02, -0.005]))
    plan = plan_points(base, np.array([0.41, 0.13, 0.3371]))  # unsorted, between nodes
    weights = np.array([0.1, 0.1, 0.1, 0.05, 0.05, 0.05])
    pts, pos, rot = exact.exact_columns(gamma, plan, weights)
    got = np.vstack([pts, pos / weights[:3, None], rot / weights[3:, None]])
    u = exact.unknowns
    assert got.shape == (9 + 6, 1 + u.model_index.size) and got.shape[1] == pieces + 5

    def rows(theta: float, vec: np.ndarray, scale: float = 1.0):  # type: ignore[no-untyped-def]
        g = Gamma0(gamma.p0, gamma.R0, gamma.n0 * scale, gamma.m0 * scale)
        return positions_at(fd.at(theta, vec), g, plan)

    refs = [_central(lambda h: rows(0.4 + h, values, math.exp(h)))]
    for i in u.model_index:
        refs.append(_central(lambda h, i=i: rows(0.4, values + h * np.eye(values.size)[i])))
    for j, ref in enumerate(refs):
        assert np.abs(got[:, j] - ref).max() <= 1e-6 * np.abs(ref).max(), j
    # the θ column of stiffness_column (what force_torque uses) is the same derivative
    np.testing.assert_array_equal(exact.stiffness_column(gamma, plan, (None, None, None), weights)[0], pts[:, 0])  # type: ignore[arg-type]


@pytest.mark.parametrize("params", [{}, {"adapt_anisotropy": True, "stiffness_pieces": 1}])
def test_the_unknowns_are_learnt_with_exact_columns_too(params: dict) -> None:
    """The profile and anisotropy tests above with columns=exact: the same truths, learnt as well."""
    if params:
        est, misfit = track(model().scaled(bending=(2.0, 3.0), torsion=2.0), {**params, "columns": "exact"})
        assert est.model_unknowns()["anisotropy"] == pytest.approx(1.5, rel=0.15) and misfit < 2e-4
        return
    true = model().scaled(bending=2.0, torsion=2.0).with_profile([0.0, 0.5 / 3, 1.0 / 3, 0.5], [0.5, 1.0, 2.0])
    est, misfit = track(true, {"columns": "exact"})
    prof = est.stiffness_profile
    assert prof[1] / prof[0] == pytest.approx(2.0, rel=0.3) and prof[2] / prof[1] == pytest.approx(2.0, rel=0.3)
    _, misfit_fd = track(true, {})
    assert misfit < 2 * misfit_fd + 2e-5


def test_an_unknown_without_a_sensitivity_keeps_its_finite_difference_column() -> None:
    """Adding an unknown stays one spec: without a sensitivity its column is the finite difference of its
    own column model in either mode, while θ and the profile get exact columns."""
    import dataclasses

    from dloctl_plugins.estimators.fit import FitConfig, fit_unknowns

    from dloctl.estimation import EndShift, Unknown
    from dloctl.estimation.stiffness import AdaptedModel
    from dloctl.estimation.unknowns import Unknowns

    base = model()
    torsion = Unknown("torsion", -1.0, 1.0, 0.02, step=0.05, apply=lambda p, v: dataclasses.replace(p, torsion=p.torsion * math.exp(float(v[0]))))
    specs = (*fit_unknowns(FitConfig(adapt_slip=False), base), torsion)
    exact, fd = AdaptedModel(base, Unknowns(specs), 0.002, exact=True), AdaptedModel(base, Unknowns(specs), 0.002)
    assert exact.exact_index.tolist() == [0, 1, 2] and exact.fd_index.tolist() == [3] and fd.fd_index.tolist() == [0, 1, 2, 3]
    values = np.array([0.2, -0.1, -0.1, 0.3])
    for a in (exact, fd):
        a.set(0.3, force=True, values=values.copy())
    assert len(exact.column_models) == 1
    np.testing.assert_array_equal(exact.column_models[0].bending_stiffness, fd.column_models[3].bending_stiffness)
    with pytest.raises(ValueError, match="sensitivity is a model unknown's"):
        Unknown("slip", -1.0, 1.0, 0.02, end=EndShift("along"), sensitivity=lambda m, v: v)
    ctx = PluginContext(model=model(), marker_s=MARKERS, arms=2, rng=np.random.default_rng(0))
    with pytest.raises(ConfigError, match="columns"):
        registry.build("estimator", "fit", {"columns": "analytic"}, ctx)


def test_the_exact_columns_take_the_finite_difference_columns_places_in_the_gauss_newton_system() -> None:
    """The fit's Gauss–Newton matrix from the same state with both column kinds: every column but θ's and
    the profile's identical (Γ0's, the slip's, the prior rows), those two within the finite
    differences' truncation of the exact ones (a 5 % step: measured 1–10 %)."""
    import copy

    from dloctl.estimation.stiffness import AdaptedModel
    from dloctl.estimation.unknowns import Unknowns

    true = model().scaled(bending=2.0, torsion=2.0).with_profile([0.0, 0.5 / 3, 1.0 / 3, 0.5], [0.5, 1.0, 2.0])
    last: dict = {}
    fd, _ = track(true, {"columns": "fd"}, cycles=40, last=last)
    ex = copy.deepcopy(fd)
    a = fd.adapted
    ex.adapted = AdaptedModel(a.base, Unknowns(a.unknowns.specs), a.refresh, exact=True)
    ex.unknowns = ex.adapted.unknowns
    ex.unknowns.values = a.unknowns.values.copy()
    ex.adapted.log_stiffness = a.log_stiffness
    ex.adapted.set(a.model_theta, force=True, values=a.unknowns.model_values.copy())
    ex.unknowns.values = a.unknowns.values.copy()
    assert ex.adapted.exact and not a.exact and ex.adapted.model_theta == a.model_theta
    gam = last["gamma"]
    jac = last["jacobian"].compute(fd.model, gam, last["plan"])
    cols = fd._cols(jac)
    nj = cols.size - 1 - fd.unknowns.size
    A_fd, sc_fd = fd._system(jac, gam, cols, nj, last["grippers"][1])
    A_ex, sc_ex = ex._system(jac, gam, cols, nj, last["grippers"][1])
    np.testing.assert_array_equal(sc_fd, sc_ex)
    moved = [nj] + [nj + 1 + int(i) for i in fd.unknowns.model_index]  # θ, then the three pieces
    assert len(moved) == 4
    same = [c for c in range(A_fd.shape[1]) if c not in moved]
    np.testing.assert_array_equal(A_fd[:, same], A_ex[:, same])
    k3 = jac.J.shape[0]
    for c in moved:
        ref, got = A_ex[: k3 + 12, c], A_fd[: k3 + 12, c]
        assert np.abs(got - ref).max() <= 0.2 * np.abs(ref).max(), c
        assert np.abs(got - ref).max() > 0.0  # a finite difference, not the derivative itself


@pytest.mark.parametrize(("fixed", "arclengths"), [
    ([], [0.41, 0.13, 0.3371]),  # unsorted, between nodes
    (["p0", "R0"], [0.1, 0.25, 0.4]),  # on the grid's nodes (steps of 0.01 m), a one-arm mask
    (["R0.z", "m0"], [0.4, 0.1, 0.255, 0.33]),  # a mask with holes, mixed
])
def test_the_jacobians_pass_carries_the_exact_columns_to_the_last_bit(fixed: list[str], arclengths: list[float]) -> None:
    """The analytic Jacobian's pass with the fit's directions (θ, three profile pieces, η, u*: 8) gives
    the Jacobian, points and end pose of its plain pass and the exact columns of the estimator's own pass,
    bit for bit (masks with fixed columns, points on and between nodes); the estimator takes them only for
    the directions it asked for at that Γ0, on that model and at its own points; it asks for nothing it
    could not take (a model not in use, finite-difference columns, more directions than one pass
    carries); directions of the wrong shape are refused before the kernel reads them."""
    from dloctl_plugins.estimators.fit import FitConfig, fit_unknowns

    from dloctl.contracts import ParameterDirections, SensitivityEstimator, SensitivityJacobian
    from dloctl.estimation.stiffness import AdaptedModel
    from dloctl.estimation.unknowns import Unknowns
    from dloctl.rod import Gamma0

    base = model()
    config = FitConfig(adapt_anisotropy=True, adapt_rest_curvature=True)
    values = np.array([0.3, -0.1, -0.2, 0.2, 0.5, -0.3, 0.2, 0.0, 0.0])
    ad = AdaptedModel(base, Unknowns(fit_unknowns(config, base)), 0.002, exact=True)
    ad.set(0.4, force=True, values=values.copy())
    gamma = Gamma0(np.zeros(3), exp_so3(np.array([0.3, -0.2, 0.1])), np.array([0.3, -0.1, 0.2]), np.array([0.01, 0.02, -0.005]))
    plan = plan_points(base, np.array(arclengths))
    weights = np.array([0.1, 0.1, 0.1, 0.05, 0.05, 0.05])
    ctx = PluginContext(model=base, marker_s=MARKERS, arms=2, rng=np.random.default_rng(0))
    jac = registry.build("jacobian", "analytic", {"fixed": fixed}, ctx)
    assert isinstance(jac, SensitivityJacobian) and isinstance(registry.build("estimator", "fit", {}, ctx), SensitivityEstimator)
    assert ad.ask(ad.at(0.4), gamma) is None  # the same numbers, another model: not the one in use
    dirs = ad.ask(ad.model, gamma)
    assert dirs is not None and dirs.forcing.shape[0] == 8
    carried, plain = jac.compute_with(ad.model, gamma, plan, dirs), jac.compute(ad.model, gamma, plan)
    for name in ("J", "J_end", "points", "scale", "mask"):
        np.testing.assert_array_equal(getattr(carried, name), getattr(plain, name), err_msg=name)
    np.testing.assert_array_equal(carried.end_pose.R, plain.end_pose.R)
    assert carried.shape_points is None and plain.shape_points is None  # none asked for
    # a second set of points in the same pass (the trace's whole rod): positions_at's, bit for bit, on and
    # between nodes, unsorted, s = 0 and s = L included; nothing else of the pass changes
    shape = plan_points(ad.model, np.array([0.5, 0.0, 0.2, 0.137, 0.25, 0.4999, 0.3371]))
    drawn = jac.compute_with(ad.model, gamma, plan, dirs, shape)
    assert drawn.shape_points is not None
    np.testing.assert_array_equal(drawn.shape_points, positions_at(ad.model, gamma, shape)[0])
    for name in ("J", "J_end", "points"):
        np.testing.assert_array_equal(getattr(drawn, name), getattr(carried, name), err_msg=name)
    np.testing.assert_array_equal(drawn.parameters.J, carried.parameters.J)  # type: ignore[union-attr]
    adaptive = registry.build("jacobian", "adaptive", {"fixed": fixed}, ctx).compute_with(ad.model, gamma, plan, dirs, shape)  # forwards to its model's pass
    assert adaptive.parameters is not None and adaptive.parameters.directions is dirs
    np.testing.assert_array_equal(adaptive.parameters.J, carried.parameters.J)  # type: ignore[union-attr]
    np.testing.assert_array_equal(adaptive.shape_points, drawn.shape_points)  # type: ignore[arg-type]
    finer = plan_points(RodModel.from_stiffness(0.5, bending_stiffness=(1.0, 1.0), torsional_stiffness=1.0, axial_stiffness=1e3,
                                                n_segments=4 * ad.model.grid.h.shape[0]), np.array([0.49]))
    with pytest.raises(ValueError, match="beyond this model's"):  # a plan of another grid is refused, not read past the end
        jac.compute_with(ad.model, gamma, plan, dirs, finer)
    own = ad.exact_columns(gamma, plan, weights)
    assert carried.parameters is not None and ad.supplied_columns == 0
    taken = ad.exact_columns(gamma, plan, weights, supplied=carried.parameters)
    assert ad.supplied_columns == 1
    for a, b in zip(own, taken, strict=True):
        np.testing.assert_array_equal(a, b)
    other = Gamma0(gamma.p0, gamma.R0, gamma.n0.copy(), gamma.m0)  # equal numbers, another estimate
    ad.exact_columns(other, plan, weights, supplied=carried.parameters)
    ad.exact_columns(gamma, plan_points(base, np.array(arclengths) + 0.003), weights, supplied=carried.parameters)  # other points
    assert ad.supplied_columns == 1
    ad.exact_columns(gamma, plan_points(base, np.array(arclengths)), weights, supplied=carried.parameters)  # an equal plan
    assert ad.supplied_columns == 2
    with pytest.raises(ValueError, match="forcing must be"):
        jac.compute_with(ad.model, gamma, plan, ParameterDirections(dirs.forcing[:, :2], dirs.initial))
    with pytest.raises(ValueError, match="forcing must be"):
        jac.compute_with(ad.model, gamma, plan, ParameterDirections(dirs.forcing, dirs.initial[:6]))
    ad.set(0.5, force=True, values=values.copy())  # a refreshed model
    ad.exact_columns(gamma, plan, weights, supplied=carried.parameters)
    assert ad.supplied_columns == 2
    fd = AdaptedModel(base, Unknowns(fit_unknowns(config, base)), 0.002)
    many = AdaptedModel(base, Unknowns(fit_unknowns(FitConfig(adapt_anisotropy=True, adapt_rest_curvature=True, stiffness_pieces=8), base)), 0.002, exact=True)
    assert fd.ask(fd.model, gamma) is None and many.ask(many.model, gamma) is None  # 13 directions


def test_an_estimate_with_the_carried_columns_is_the_estimate_without_them() -> None:
    """150 cycles of the profile case with each Jacobian carrying the estimator's directions: every
    update after the first took its exact columns from the Jacobian (none integrated its own), and the
    estimate, the model and the unknowns are those of the run without carrying, bit for bit."""
    true = model().scaled(bending=2.0, torsion=2.0).with_profile([0.0, 0.5 / 3, 1.0 / 3, 0.5], [0.5, 1.0, 2.0])
    runs = []
    for carry in (False, True):
        last: dict = {}
        est, misfit = track(true, {}, last=last, carry=carry)
        runs.append((est, misfit, last["gamma"]))
    (plain, m0, g0), (carried, m1, g1) = runs
    assert plain.adapted.supplied_columns == 0 and carried.adapted.supplied_columns == 149 - carried.reinits
    assert m0 == m1 and plain.model_unknowns() == carried.model_unknowns()
    for a, b in ((g0.p0, g1.p0), (g0.R0, g1.R0), (g0.n0, g1.n0), (g0.m0, g1.m0)):
        np.testing.assert_array_equal(a, b)


def test_markers_whose_plan_moves_by_an_ulp_on_the_profiled_grid_still_share_the_jacobians_pass(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """Eight markers on the steel cable: the three-piece model the estimator builds has grid nodes an ulp
    from the configured model's, and the plan of marker 8 on it differs from the configured plan in the
    last bit (checked first). The estimator plans the markers on the grid of the model in use, as the
    loop does, so every update after the first takes its exact columns from the loop's Jacobian pass
    instead of integrating its own (which cost ~40 % of such a cycle)."""
    from loop_helpers import run_trial

    s = [0.8 * (i + 1) / 9 for i in range(8)]  # [m] (benchmarks/bench_loop.py's 8-point scene)
    trial, summary = run_trial(tmp_path, "object=steel_cable", "seed=2", "task.max_iterations=40", "record=none",
                               f"object.markers=[{','.join(repr(x) for x in s)}]")
    est = trial.plugins.estimator
    configured, in_use = plan_points(est.adapted.base, trial.marker_s), plan_points(est.model, trial.marker_s)
    assert not np.array_equal(configured.off, in_use.off)  # the case this test is about
    assert summary.iterations == 40
    assert est.adapted.supplied_columns == 39 - est.reinits
    assert np.array_equal(est._plan.off, in_use.off) and np.array_equal(est._plan.idx, in_use.idx)
