"""The ``der_rod`` robot: a discrete elastic rod solved by energy minimisation, independent of dloctl's
Cosserat solver. Each test says where its reference comes from; tolerances are measured (docs/der_rod.md)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from dloctl_plugins.robots.der_rod import DerRod, DerRodConfig, DerRodRobot, DerWorld, solve
from loop_helpers import run_trial

from dloctl.contracts import PluginContext, Pose, SimulatedWorld, SimulatingRobot
from dloctl.errors import ConvergenceError
from dloctl.rod import RodModel, solve_clamped_clamped
from dloctl.rod.so3 import exp_so3
from dloctl.simrobot import GripperLimits, TrueObjectConfig

# local z (the rest tangent) along world +x, local y along world +y
ALONG_X = np.column_stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])


def rubber_band() -> RodModel:
    """conf/object/rubber_band.yaml with sim_rod's default true stiffness (x2 in bending and torsion)."""
    return RodModel.rectangular(0.5, 0.01, 0.01, 3.2e6, 0.5, 1100.0).scaled(bending=2.0, torsion=2.0)


def test_gradient_is_the_derivative_of_the_energy() -> None:
    """Reference: central differences of the energy itself, on a random bent and twisted rod with
    anisotropy, rest curvature and anchors that are not the current tangents (the general case)."""
    model = rubber_band().scaled(bending=(1.0, 1.4)).with_options(rest_curvature=[0.3, -0.2, 0.5])
    rod = DerRod(model, 12)
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.normal(size=(rod.N + 1, 3)) * 0.01 + [0.04, 0.0, 0.0], axis=0)
    t = x[1:] - x[:-1]
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    t0 = t + 0.1 * rng.normal(size=t.shape)
    t0 /= np.linalg.norm(t0, axis=1, keepdims=True)
    a = np.cross(t0, rng.normal(size=3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    q = rod.join(x, 0.3 * rng.normal(size=rod.N))
    _, g = rod.energy(q, a, t0)
    assert g is not None
    fd = np.empty_like(q)
    for k in range(q.size):
        h = 1e-6 * rod.q_scale[k]
        up, down = q.copy(), q.copy()
        up[k] += h
        down[k] -= h
        fd[k] = (rod.energy(up, a, t0, grad=False)[0] - rod.energy(down, a, t0, grad=False)[0]) / (2 * h)
    # central differences of E: truncation ~ h^2 (1e-12 l^2), rounding ~ 1e-16 E / h: ~1e-10 relative measured
    assert np.abs(g - fd).max() <= 1e-7 * np.abs(g).max()


def test_cantilever_small_deflection_matches_euler_bernoulli() -> None:
    """Reference: Euler-Bernoulli, tip deflection w L^4 / (8 EI) of a cantilever under its own weight.
    A steel rod (r = 2 mm, E = 200 GPa, L = 0.3 m) sags 0.39 mm = 1.3e-3 L, so the geometric
    nonlinearity is ~1e-6 relative; the discretisation error is second order, measured 5.5e-3, 1.3e-3,
    3.2e-4, 8.0e-5 relative at 10, 20, 40, 80 edges."""
    L = 0.3
    model = RodModel.circular(L, 0.002, 200e9, 0.3, 7800.0)
    EI, w = model.bending_stiffness[0, 0], model.linear_density[0] * 9.81
    expected = w * L**4 / (8 * EI)
    errors = []
    for n in (20, 40):
        shape = solve(DerRod(model, n, free_end=True), Pose(np.zeros(3), ALONG_X), Pose(np.array([L, 0.0, 0.0]), ALONG_X))
        assert shape.stable
        errors.append(abs(-shape.p[-1, 2] - expected) / expected)
        np.testing.assert_allclose(shape.wrenches[0, :3], [0.0, 0.0, -w * L], atol=1e-9)  # the clamp carries the weight
    assert errors[1] < 1e-3
    assert errors[1] < 0.3 * errors[0]  # second order: x 1/4 per halving


def _scene() -> tuple[Pose, Pose]:
    """Both ends clamped 0.4 m apart, the far one tilted: a rubber band sagging and twisted in 3D."""
    return Pose(np.zeros(3), ALONG_X), Pose(np.array([0.4, 0.05, 0.02]), exp_so3(np.array([0.2, 0.3, 0.1])) @ ALONG_X)


def test_clamped_clamped_matches_the_cosserat_solver() -> None:
    """Reference: dloctl's Cosserat solver (``solve_clamped_clamped``, RK4 on 400 segments). The
    discrete rod is unshearable (Kirchhoff), so its continuum limit is the Cosserat rod with a stiff
    shear (GA x 1e4): measured max distance 2.91, 0.73, 0.18, 0.045 mm at 20, 40, 80, 160 edges
    (second order). Against the rubber band's real shear stiffness (GA = EA / 3), the plant that
    ``sim_rod`` simulates, the difference is 1.59 mm at the default 40 edges (0.96 mm at 160: the
    shear strain n / GA ~ 0.8 % of a rubber band): a small, realistic model difference."""
    model = rubber_band()
    start, end = _scene()
    unshearable = solve_clamped_clamped(model.scaled(shear=1e4).with_options(n_segments=400), (start.p, start.R), (end.p, end.R))
    shearable = solve_clamped_clamped(model, (start.p, start.R), (end.p, end.R))
    assert unshearable.stable and shearable.stable
    dist = {}
    for n in (40, 80):
        shape = solve(DerRod(model, n), start, end)
        assert shape.stable
        dist[n] = float(np.linalg.norm(shape.points(unshearable.s) - unshearable.p, axis=1).max())
        if n == 40:
            to_sim_rod = float(np.linalg.norm(shape.points(shearable.s) - shearable.p, axis=1).max())
            # the object exerts on the s = 0 clamp what the Cosserat rod's n(0), m(0) are: measured 0.5 % of |n0|
            assert np.linalg.norm(shape.wrenches[0, :3] - unshearable.n[0]) < 0.01 * np.linalg.norm(unshearable.n[0])
            assert np.linalg.norm(shape.wrenches[0, 3:] - unshearable.m[0]) < 0.02 * np.linalg.norm(unshearable.m[0])
            assert np.linalg.norm(shape.wrenches[1, :3] + unshearable.n[-1]) < 0.01 * np.linalg.norm(unshearable.n[-1])
    assert dist[40] < 1e-3
    assert dist[80] < 0.3 * dist[40]
    assert 0.5e-3 < to_sim_rod < 3e-3


def test_twist_is_uniform_and_the_torque_is_gj_theta_over_l() -> None:
    """Reference: a straight weightless rod whose s = L end is turned by θ about its axis has the
    uniform twist θ / L and the torque GJ θ / L (exact for the discrete rod too: the twist energy is
    GJ / 2l Σ τ_i² under Σ τ_i = θ). Sign (contracts.Robot.wrenches): the object exerts +GJ θ/L t on the
    s = 0 gripper and -GJ θ/L t on the s = L one, t the tangent."""
    model = RodModel.circular(0.5, 0.005, 3.2e6, 0.5, 0.0)
    GJ, theta, L = model.bending_stiffness[0, 2], 0.8, 0.5
    rod = DerRod(model, 40)
    shape = solve(rod, Pose(np.zeros(3), ALONG_X), Pose(np.array([L, 0.0, 0.0]), ALONG_X @ exp_so3(np.array([0.0, 0.0, theta]))))
    assert shape.stable
    np.testing.assert_allclose(shape.p[:, 1:], 0.0, atol=1e-12)  # stays straight
    turned = np.arctan2(np.einsum("ij,ij->i", np.cross(np.broadcast_to(ALONG_X[:, 0], shape.d1.shape), shape.d1), shape.t), shape.d1 @ ALONG_X[:, 0])
    np.testing.assert_allclose(turned, theta * np.arange(rod.N) / (rod.N - 1), atol=1e-9)  # edge j at s = j l
    torque = GJ * theta / L
    np.testing.assert_allclose(shape.wrenches[0], [0, 0, 0, torque, 0, 0], atol=1e-9 * torque)
    np.testing.assert_allclose(shape.wrenches[1], [0, 0, 0, -torque, 0, 0], atol=1e-9 * torque)


def _context(arms: int) -> PluginContext:
    from dloctl.conformance import scene_context

    return scene_context(arms)[0]


def test_the_robot_simulates_its_world_and_follows_the_commands() -> None:
    """The plugin's own contract (the runner's checks): a SimulatingRobot whose world is a
    SimulatedWorld; markers are the centreline at marker_s; a command moves the gripper by v dt and
    the object re-settles, warm-started, on the same branch (no snap)."""
    from dloctl.conformance import scene_context

    ctx, poses = scene_context(2)
    robot = DerRodRobot(DerRodConfig(), ctx)
    assert isinstance(robot, SimulatingRobot) and isinstance(robot.world, SimulatedWorld) and isinstance(robot.world, DerWorld)
    robot.place(poses)
    shape = robot.world.shape
    assert shape is not None and shape.stable
    np.testing.assert_allclose(robot.world.markers(), shape.points(ctx.marker_s))
    np.testing.assert_allclose(shape.at(0.0).p, poses[0].p, atol=1e-12)  # s = 0 is the gripper point
    np.testing.assert_allclose(shape.at(ctx.model.length).R, poses[1].R, atol=1e-9)  # the end frame is the gripper's
    twist = np.zeros((2, 6))
    twist[1, 2] = 0.05
    for _ in range(20):
        robot.command(twist, 0.01)
    assert robot.grippers()[1].p[2] > poses[1].p[2] + 0.005  # accelerating at 2 m/s^2 up to 0.05 m/s
    assert robot.world.snaps == 0 and robot.world.shape is not None and robot.world.shape.stable
    w = robot.wrenches()
    assert w is not None and w.shape == (2, 6)
    # the grippers carry the object's weight between them (to the solver's tolerance, ~1e-10 |W| measured)
    weight = robot.world.model.weight
    np.testing.assert_allclose(w[0, :3] + w[1, :3], weight, atol=1e-8 * float(np.linalg.norm(weight)))


def test_one_arm_clamps_s0_at_the_base_pose() -> None:
    ctx = _context(1)
    robot = DerRodRobot(DerRodConfig(), ctx)
    from dloctl.conformance import scene_context

    robot.place(scene_context(1)[1])
    assert ctx.base_pose is not None and robot.world.shape is not None
    np.testing.assert_allclose(robot.world.shape.p[0], ctx.base_pose.p, atol=1e-12)
    w = robot.wrenches()
    assert w is not None and w.shape == (1, 6)


def test_the_true_object_and_the_grippers_are_declared_once_for_both_simulated_robots() -> None:
    """The shared ``robot.params`` keys come from dloctl.simrobot's dataclasses: der_rod's and sim_rod's
    schemas hold the very same declarations (default and valid range), so they cannot drift apart."""
    from dloctl_plugins.robots.sim_rod import SimRodConfig

    core = {f.name: f for cls in (TrueObjectConfig, GripperLimits) for f in dataclasses.fields(cls)}
    assert len(core) == 11
    for schema in (DerRodConfig, SimRodConfig):
        assert issubclass(schema, TrueObjectConfig) and issubclass(schema, GripperLimits)
        mine = {f.name: f for f in dataclasses.fields(schema)}
        for name, f in core.items():
            assert mine[name] is f, (schema.__name__, name)  # the core's field itself: its default and range
    assert "shear_factor" in {f.name for f in dataclasses.fields(SimRodConfig)} - set(core)  # sim_rod's own: GA
    assert "shear_factor" not in {f.name for f in dataclasses.fields(DerRodConfig)}  # a Kirchhoff rod


def test_a_failed_warm_start_is_halved_and_lands_where_a_solve_from_scratch_does(monkeypatch: pytest.MonkeyPatch) -> None:
    """DerWorld follows its branch with dloctl.simrobot's halving: warm starts that move the s = L clamp
    by more than 6 mm are made to fail, so a 20 mm move is solved in quarters (the whole move and both
    halves fail: 1 + 2 (1 + 2) solves, no snap). Reference: the minimiser from scratch at the final
    clamps (the same sagging branch); both stop at a scaled Newton step below 1e-7, i.e. 1e-7 l = 5e-9 m
    at l = 0.05 m, the tolerance here (Newton's last step is quadratic: 1.8e-12 m measured)."""
    from dloctl.conformance import scene_context

    ctx, (start, end) = scene_context(2)
    world = DerWorld(ctx.model.scaled(bending=2.0, torsion=2.0), ctx.marker_s, 2, None, n_intervals=16)
    world.settle(start, end)
    real = DerWorld._solve

    def picky(self: DerWorld, a: Pose, b: Pose, guess: object) -> object:
        if guess is not None and float(np.linalg.norm(b.p - guess.end.p)) > 0.006:  # type: ignore[attr-defined]
            raise ConvergenceError("forced", 1.0, 0)
        return real(self, a, b, guess)  # type: ignore[arg-type]

    monkeypatch.setattr(DerWorld, "_solve", picky)
    world.solves = 0
    moved = Pose(end.p + np.array([0.0, 0.0, 0.02]), end.R)
    shape = world.settle(start, moved)
    assert (world.solves, world.snaps) == (7, 0) and shape.stable
    direct = solve(world.rod, start, moved)
    np.testing.assert_allclose(shape.p, direct.p, rtol=0, atol=1e-7 * world.rod.l)


@pytest.mark.slow
@pytest.mark.parametrize(("task", "obj"), [("biarm", "rubber_band"), ("single_arm", "rubber_band")])
def test_closed_loop_trial_on_the_discrete_rod_converges(tmp_path: Path, task: str, obj: str) -> None:
    """The controller (which predicts with dloctl.rod) on a plant it does not share a solver with,
    through the real runner with the sim perception reading ``robot.world``: seed 0 converges below
    1 mm (biarm: 0.86 mm after 783 iterations, measured)."""
    trial, summary = run_trial(tmp_path, "robot=der_rod", "perception=sim", f"task={task}", f"object={obj}", "seed=0")
    assert isinstance(trial.world, DerWorld)
    assert summary.status == "converged", (summary.status, summary.reason, summary.final_mean_error_mm)
    assert summary.final_mean_error_mm < 1.0
