"""The ``oracle`` Jacobian (simulation only): eq. (2) on the simulated object's own map
(dloctl/control/oracle.py, docs/robustness.md "The true object's own map")."""

from __future__ import annotations

import json

import numpy as np
import pytest
from loop_helpers import run_config, run_trial

from dloctl.contracts import PluginContext
from dloctl.control.adaptive import gripper_map
from dloctl.control.analytic import AnalyticConfig, AnalyticJacobian
from dloctl.control.oracle import OracleConfig, OracleJacobian
from dloctl.errors import ConfigError, ConvergenceError
from dloctl.rod.ivp import plan_points

MARKERS = np.linspace(0.1, 0.4, 4)  # the stand-in worlds' markers and the context's control points
HETEROGENEOUS = ("object=steel_cable", "robot.params.profile_breaks=[0,0.25,0.6,1]", "robot.params.profile_factors=[0.5,2.0,1.0]")


def test_the_objects_map_is_the_models_when_the_object_is_the_model() -> None:
    """Reference: the analytic Jacobian (the rod's variational equations, dloctl/control/variational.py)
    of the configured model at the simulated object's own Γ0, mapped to the ends' motion through the
    inverse of its end map (J_d G^-1). With the object equal to the model (no stiffness factor, no
    other error) the object's map measured by central differences of its boundary-value solutions
    (another code path: the shooting solver, dloctl/rod/shooting.py) must agree to the differences' error."""
    from dloctl.loop.runner import build_trial

    cfg = run_config("object=steel_cable", "task=biarm", "seed=3", "robot.params.bending_factor=1.0",
                     "robot.params.torsion_factor=1.0", "jacobian=oracle")
    trial = build_trial(cfg, [])
    world = trial.world
    shape = world.placed()
    markers, solves, ends = world.markers().copy(), world.solves, world._ends
    J_true = world.marker_map()
    model = trial.model
    res = AnalyticJacobian(AnalyticConfig(), None).compute(model, shape.gamma0, plan_points(model, world.marker_s))
    J_model = gripper_map(res.J, res, 2)
    assert J_model is not None and J_true.shape == J_model.shape == (3 * world.marker_s.size, 12)
    rel = np.linalg.norm(J_true - J_model) / np.linalg.norm(J_model)
    assert rel < 1e-4, rel  # measured 1.2e-5: the differences' truncation and the solver's tolerance
    # measuring the map leaves the object where it was, uncounted
    assert world.shape is shape and world._ends is ends and world.solves == solves
    np.testing.assert_array_equal(world.markers(), markers)


def test_with_one_arm_the_map_is_of_the_s_L_end_alone() -> None:
    """As above with s = 0 clamped (task=single_arm): the map has the s = L end's 6 columns, the model's
    J_end alone for G (the same reference)."""
    from dloctl.loop.runner import build_trial

    cfg = run_config("object=sheathed_cable", "task=single_arm", "seed=2", "robot.params.bending_factor=1.0",
                     "robot.params.torsion_factor=1.0", "jacobian=oracle")
    trial = build_trial(cfg, [])
    world = trial.world
    J_true = world.marker_map()
    model = trial.model
    res = AnalyticJacobian(AnalyticConfig(fixed=["p0", "R0"]), None).compute(model, world.placed().gamma0, plan_points(model, world.marker_s))
    J_model = gripper_map(res.J, res, 1)
    assert J_model is not None and J_true.shape == J_model.shape == (3 * world.marker_s.size, 6)
    assert np.linalg.norm(J_true - J_model) / np.linalg.norm(J_model) < 1e-4


@pytest.mark.slow
def test_a_heterogeneous_cable_runs_away_with_the_models_jacobian_and_converges_on_its_own_map(tmp_path) -> None:
    """The robustness battery's heterogeneous steel cable (pieces x[0.5, 2, 1] on top of the x2
    stiffness), seed 1594, measured (docs/robustness.md): with the model's Jacobian the error runs away
    from its best (86.5 mm at 6.4 s; 170 mm when the 30 s timeout ends it); with the object's own map
    it converges (0.89 mm). The model's trial (controller.response off: eq. (2) on the model's map alone)
    is cut at 12 s, by when it has climbed past 120 mm."""
    _, model = run_trial(tmp_path / "model", *HETEROGENEOUS, "task=biarm", "seed=1594", "task.timeout_s=12",
                         "controller.response.enabled=false")
    rows = [json.loads(line) for line in (tmp_path / "model" / "trace.jsonl").read_text().splitlines()]
    best = min(r["mean_error_mm"] for r in rows)
    assert model.status == "not_converged" and model.final_mean_error_mm > best + 10.0, (model.final_mean_error_mm, best)
    _, oracle = run_trial(tmp_path / "oracle", *HETEROGENEOUS, "task=biarm", "seed=1594", "jacobian=oracle")
    assert oracle.status == "converged" and oracle.final_mean_error_mm < 1.0, oracle


class _CountingWorld:
    """A stand-in world with a fixed map (the plugin's own bookkeeping, not a simulation)."""

    marker_s = MARKERS

    def __init__(self) -> None:
        self.calls = 0

    def marker_map(self, step_m: float, step_rad: float) -> np.ndarray:
        self.calls += 1
        return np.full((12, 12), float(self.calls))


def _context(world: object) -> PluginContext:
    from dloctl.config import ObjectConfig, build_model

    return PluginContext(model=build_model(ObjectConfig()), marker_s=MARKERS, arms=2,
                         rng=np.random.default_rng(0), world=world)


def test_every_holds_the_measured_map_between_measurements() -> None:
    world = _CountingWorld()
    oracle = OracleJacobian(OracleConfig(every=3), _context(world))
    seen = [float(oracle.object_map()[0, 0]) for _ in range(7)]
    assert seen == [1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 3.0]
    assert oracle.measurements == world.calls == 3


class _FailingWorld(_CountingWorld):
    """Its second measurement meets no equilibrium."""

    def marker_map(self, step_m: float, step_rad: float) -> np.ndarray:
        if self.calls == 1:
            self.calls += 1
            raise ConvergenceError("no equilibrium next to this one", 1.0, 30)
        return super().marker_map(step_m, step_rad)


def test_a_measurement_that_meets_no_equilibrium_keeps_the_last_map() -> None:
    world = _FailingWorld()
    oracle = OracleJacobian(OracleConfig(every=1), _context(world))
    assert float(oracle.object_map()[0, 0]) == 1.0
    assert float(oracle.object_map()[0, 0]) == 1.0  # the failed measurement: the last map kept
    assert float(oracle.object_map()[0, 0]) == 3.0
    assert oracle.failures == 1 and oracle.measurements == 2


def test_a_world_with_other_markers_than_the_loops_control_points_is_refused() -> None:
    world = _CountingWorld()
    world.marker_s = MARKERS[:3]
    with pytest.raises(ConfigError, match="3 markers, the loop 4 control points"):
        OracleJacobian(OracleConfig(), _context(world))


@pytest.mark.parametrize("context", [None, "no world"])
def test_without_a_simulated_object_it_is_refused_in_one_line(context) -> None:
    ctx = None if context is None else _context(None)
    with pytest.raises(ConfigError, match="jacobian=oracle .* robot=sim_rod or robot=der_rod"):
        OracleJacobian(OracleConfig(), ctx)


def test_the_stability_monitor_reads_the_models_rigidity_not_the_objects_map() -> None:
    """A Jacobian whose J is another map than the model's (the oracle's J_true G: near a fold of the model
    G is nearly singular and so is J) hands the model's own J as ``J_model``: the stability monitor
    (sigma_min) reads that one, the number eq. (2) reports on the model's Jacobian (the oracle's first
    held-out anisotropy trials stopped on 'sigma_min 1.78e-07' read from J_true G)."""
    from dloctl.contracts import JacobianResult, Pose
    from dloctl.control.law import shape_step
    from dloctl.loop.step import ShapeStep

    rng = np.random.default_rng(11)
    J_model = rng.normal(size=(12, 12))
    J_other = J_model.copy()
    J_other[:, 6:] *= 1e-9  # the force/moment columns nearly singular
    scale = np.abs(rng.normal(size=12)) + 0.5
    jac = JacobianResult(J=J_other, points=np.zeros((4, 3)), scale=scale, mask=np.ones(12, bool),
                         end_pose=Pose(np.zeros(3), np.eye(3)), J_model=J_model)
    model_only = JacobianResult(J=J_model, points=np.zeros((4, 3)), scale=scale, mask=np.ones(12, bool),
                                end_pose=Pose(np.zeros(3), np.eye(3)))
    expected = shape_step(model_only, np.zeros(12), 0.05, 1e-3).sigma_min
    assert ShapeStep._model_sigma(jac) == pytest.approx(expected, rel=1e-12)
    assert shape_step(jac, np.zeros(12), 0.05, 1e-3).sigma_min < 1e-6 * expected  # what it read before


def test_the_estimator_linearises_the_model_not_the_map_the_loop_stepped_with() -> None:
    """``fit``/``force_torque`` refine Γ̂0 with the previous cycle's Jacobian: the model's own J
    (``J_model``) when the loop stepped with another map — the oracle's J_true G is not the derivative of
    the model's control points, and Gauss–Newton on it threw the oracle's anisotropy trials' estimate
    across the model's folds (fold margins read 1e8-1e13)."""
    from dloctl.contracts import EstimatorInput, Frame, JacobianResult, Pose
    from dloctl.estimation.start import ShootingStart
    from dloctl.rod import Gamma0

    rng = np.random.default_rng(12)
    J_model, J_other = rng.normal(size=(12, 12)), rng.normal(size=(12, 12))
    end = Pose(np.zeros(3), np.eye(3))
    jac = JacobianResult(J=J_other, points=np.zeros((4, 3)), scale=np.ones(12), mask=np.ones(12, bool), end_pose=end,
                         J_end=np.eye(6, 12), J_model=J_model)
    g = Gamma0(np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3))
    frame = Frame(stamp_s=0.0, markers=np.zeros((4, 3)), seq=0)
    data = EstimatorInput(frame, np.zeros(12), [end, end], g, g, None, jacobian=jac)
    used = ShootingStart.previous_jacobian(data)
    assert used is not None and np.array_equal(used.J, J_model) and used.J_model is None
    assert np.array_equal(used.J_end, jac.J_end)
    plain = JacobianResult(J=J_model, points=np.zeros((4, 3)), scale=np.ones(12), mask=np.ones(12, bool), end_pose=end,
                           J_end=np.eye(6, 12))
    assert ShootingStart.previous_jacobian(EstimatorInput(frame, np.zeros(12), [end, end], g, g, None, jacobian=plain)) is plain
