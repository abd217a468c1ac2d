"""The force_torque estimator and sim_rod's wrench sensors: sign convention, transport, gripper weight,
bias taring, filter delay, reproduction of the object with an exact model, config validation.

Reference of the physics tests: the statics of the whole object (Newton-Euler: the forces the two
grippers exert on it and its weight sum to zero, and so do their moments about any point), which holds
whatever sign convention the code uses for n(s) and m(s); and the markers of sim_rod's true object.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from dloctl_plugins.estimators.force_torque import (
    ForceTorqueConfig,
    ForceTorqueEstimator,
    LowPass,
    WrenchGeometry,
    rod_end_wrench,
    tare_bias,
)
from dloctl_plugins.robots.sim_rod import SimRodConfig, SimRodRobot

from dloctl import conformance
from dloctl.contracts import EstimatorInput, Frame, PluginContext, Pose
from dloctl.errors import ConfigError
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import exp_so3
from dloctl.validation import check_dataclass

G = np.array([0.0, 0.0, -9.81])


def _scene(arms: int = 2, seed: int = 0) -> tuple[PluginContext, list[Pose]]:
    ctx, poses = conformance.scene_context(arms=arms, seed=seed)
    # a less symmetric scene than the standard one: the far end turned and lifted
    last = poses[-1]
    poses[-1] = Pose(last.p + np.array([0.0, 0.05, 0.04]), exp_so3(np.array([0.2, -0.3, 0.1])) @ last.R)
    return ctx, poses


def _robot(ctx: PluginContext, poses: list[Pose], **params: object) -> SimRodRobot:
    cfg = SimRodConfig(**{"bending_factor": 1.0, "torsion_factor": 1.0, **params})  # type: ignore[arg-type]
    robot = SimRodRobot(cfg, ctx)
    robot.place(poses)
    return robot


def _input(robot: SimRodRobot, wrenches: np.ndarray | None, previous: object = None) -> EstimatorInput:
    markers = robot.world.markers()
    return EstimatorInput(Frame(0.0, markers, 0), np.zeros(markers.size), robot.grippers(), previous=previous,  # type: ignore[arg-type]
                          wrenches=wrenches)


def test_true_end_wrenches_balance_the_object_and_have_the_documented_sign() -> None:
    ctx, poses = _scene()
    robot = _robot(ctx, poses)
    shape = robot.world.shape
    w = robot.true_wrenches()
    assert w is not None and shape is not None
    # weight of the object, integrated on its own shape by the trapezoid rule (independent of n, m)
    rho = float(robot.world.model.linear_density[0])
    s, p = shape.s, shape.p
    ds = np.diff(s)
    weight = rho * G * (s[-1] - s[0])
    weight_moment = np.cross(0.5 * (p[1:] + p[:-1]), rho * G).T @ ds
    # the grippers exert -w_i on the object, at their poses' origins
    p_g = [g.p for g in robot.grippers()]
    force = -w[0, :3] - w[1, :3] + weight
    moment = sum(-w[i, 3:] - np.cross(p_g[i], w[i, :3]) for i in range(2)) + weight_moment
    # tolerance: the trapezoid's error on the weight's moment, ~ weight x h^2 curvature ~ 1e-6 N m here
    assert np.abs(force).max() < 1e-9 * np.linalg.norm(weight)
    assert np.abs(moment).max() < 1e-6
    # and the convention itself: the object exerts (n(0), m(0)) on the s = 0 gripper, -(n(L), m(L)) on the other
    assert np.array_equal(w[0], np.concatenate([shape.n[0], shape.m[0]]))
    assert np.array_equal(w[1], -np.concatenate([shape.n[-1], shape.m[-1]]))
    ideal = robot.wrenches()
    assert ideal is not None and np.array_equal(ideal, w)  # the ideal sensor is the truth, as before the sensor options


@pytest.mark.parametrize("arms", [2, 1])
def test_direct_estimate_with_exact_model_reproduces_the_markers(arms: int) -> None:
    ctx, poses = _scene(arms)
    robot = _robot(ctx, poses)
    est = ForceTorqueEstimator(ForceTorqueConfig(mode="direct", adapt_stiffness=False, filter_time_constant_s=0.0), ctx)  # type: ignore[arg-type]
    g = est.initialize(_input(robot, robot.wrenches()))
    pts, pe, _ = positions_at(ctx.model, g, plan_points(ctx.model, ctx.marker_s))
    markers = robot.world.markers()
    # arms = 2: exact up to the integrator's round-off; arms = 1: n0, m0 from the s = L wrench and the
    # rod's balance, whose weight-moment quadrature (midpoint over 100 steps) errs by ~h^2
    assert np.abs(pts - markers).max() < 1e-6
    shape = robot.world.shape
    assert shape is not None
    assert np.abs(pe - shape.p[-1]).max() < 1e-6
    again = est.update(_input(robot, robot.wrenches(), previous=g))
    assert np.abs(positions_at(ctx.model, again, plan_points(ctx.model, ctx.marker_s))[0] - markers).max() < 1e-6


def test_fused_estimate_finds_the_stiffness_from_the_wrench() -> None:
    ctx, poses = _scene()
    robot = _robot(ctx, poses, bending_factor=2.0, torsion_factor=2.0)
    est = ForceTorqueEstimator(ForceTorqueConfig(), ctx)
    g = est.initialize(_input(robot, robot.wrenches()))
    assert est.stiffness_scale == pytest.approx(2.0, rel=2e-3)  # the golden section's bracket, 2e-4 in log α, and the BVP tolerance
    pts = positions_at(est.model, g, plan_points(est.model, ctx.marker_s))[0]
    assert np.abs(pts - robot.world.markers()).max() < 1e-4


def test_sensor_readings_are_transported_and_the_gripper_weight_removed() -> None:
    ctx, poses = _scene()
    com, mass = [0.01, -0.02, -0.06], 0.8
    bias = [0.3, -0.2, 0.1, 0.01, 0.02, -0.03]
    for kind, frame in (("ft_sensor", "sensor"), ("franka_estimate", "world")):
        robot = _robot(ctx, poses, wrench_sensor=kind, gripper_mass_kg=mass, gripper_com_m=com, wrench_bias=bias)
        reading = robot.wrenches()
        truth = robot.true_wrenches()
        assert reading is not None and truth is not None
        cfg = ForceTorqueConfig(gripper_mass_kg=mass, gripper_com_m=com, bias_force_n=bias[:3], bias_moment_nm=bias[3:], bias_frame=frame)  # type: ignore[arg-type]
        geo = WrenchGeometry.from_config(cfg, G)
        for i, g in enumerate(robot.grippers()):
            assert np.allclose(rod_end_wrench(reading[i], g, geo), truth[i], rtol=0, atol=1e-12)
        # the weight matters: uncompensated, the force is off by exactly m g
        plain = WrenchGeometry.from_config(dataclasses.replace(cfg, gripper_mass_kg=0.0), G)
        assert np.allclose(rod_end_wrench(reading[0], robot.grippers()[0], plain)[:3] - truth[0, :3], mass * G, atol=1e-12)


def test_a_raw_sensor_frame_reading_about_an_offset_origin() -> None:
    # a sensor 4 cm behind the rod end along -z, turned 90 deg about z, reading in its own frame
    offset, rotvec = np.array([0.0, 0.0, -0.04]), np.array([0.0, 0.0, np.pi / 2])
    grip = Pose(np.array([0.1, 0.2, 0.3]), exp_so3(np.array([0.3, -0.5, 0.7])))
    f_obj, m_obj = np.array([0.4, -1.1, 2.0]), np.array([0.02, 0.05, -0.01])  # on the gripper, about the rod end
    Rs = grip.R @ exp_so3(rotvec)
    r = grip.R @ offset  # sensor origin from the rod end
    # moment about the sensor origin of a wrench given about the rod end: m_S = m + (p0 - p_S) x f
    raw = np.concatenate([Rs.T @ f_obj, Rs.T @ (m_obj + np.cross(-r, f_obj))])
    cfg = ForceTorqueConfig(wrench_frame="sensor", sensor_offset_m=offset.tolist(), sensor_rotvec_rad=rotvec.tolist())  # type: ignore[arg-type]
    out = rod_end_wrench(raw, grip, WrenchGeometry.from_config(cfg, G))
    assert np.allclose(out, np.concatenate([f_obj, m_obj]), atol=1e-14)


def test_taring_recovers_the_bias_from_an_empty_gripper_reading() -> None:
    grip = Pose(np.array([0.0, 0.1, 0.5]), exp_so3(np.array([1.0, 0.2, -0.4])))
    bias = np.array([0.5, -0.1, 0.2, 0.003, -0.004, 0.01])
    cfg = ForceTorqueConfig(wrench_frame="sensor", gripper_mass_kg=1.2, gripper_com_m=[0.0, 0.01, -0.07], sensor_offset_m=[0.0, 0.0, -0.1])  # type: ignore[arg-type]
    geo = WrenchGeometry.from_config(cfg, G)
    # what the sensor reads with nothing grasped: the gripper's weight about the sensor origin, plus the bias
    Rs = grip.R
    c_rel = grip.R @ (np.asarray(cfg.gripper_com_m) - np.asarray(cfg.sensor_offset_m))
    W = 1.2 * G
    reading = np.concatenate([Rs.T @ W, Rs.T @ np.cross(c_rel, W)]) + bias
    assert np.allclose(tare_bias(reading, grip, geo), bias, atol=1e-14)
    tared = WrenchGeometry.from_config(dataclasses.replace(cfg, bias_force_n=bias[:3].tolist(), bias_moment_nm=bias[3:].tolist()), G)
    assert np.allclose(rod_end_wrench(reading, grip, tared), 0.0, atol=1e-14)  # empty gripper, tared: nothing left


def test_low_pass_lags_a_ramp_by_its_time_constant_and_shrinks_noise() -> None:
    tau, dt = 0.1, 0.01
    lp = LowPass(tau)
    y = None
    for k in range(400):
        y = lp(np.array([k * dt]), dt)
    assert y is not None
    assert (399 * dt - y[0]) == pytest.approx(tau, abs=1e-9)  # steady lag behind a ramp = τ
    rng = np.random.default_rng(0)
    lp2 = LowPass(tau)
    out = np.array([lp2(rng.normal(size=1), dt)[0] for _ in range(10_000)])[200:]
    a = dt / (tau + dt)
    # white noise: variance ratio a / (2 - a); ~10000 / (2 τ / dt) = 500 independent samples -> ~3 % on the std
    assert out.std() == pytest.approx(np.sqrt(a / (2 - a)), rel=0.12)


def test_sensor_noise_rate_and_untouched_random_streams() -> None:
    ctx, poses = _scene()
    state = ctx.rng.bit_generator.state
    robot = _robot(ctx, poses, wrench_sensor="ft_sensor", wrench_noise_force_n=0.05, wrench_noise_moment_nm=0.002, wrench_rate_hz=25.0)
    assert ctx.rng.bit_generator.state == state  # the noise has a stream of its own: no other draw changes
    truth = robot.true_wrenches()
    readings = []
    for _ in range(400):
        robot.command(np.zeros((2, 6)), 0.01)
        readings.append(robot.wrenches())
    r = np.array(readings)
    changes = int(np.sum(np.any(np.diff(r[:, 0], axis=0) != 0, axis=1)))
    assert changes == 100  # t = 0.01 ... 4.00 s at 25 Hz: samples 0 ... 100, each held for 4 steps
    err = r[3::4] - truth  # the first step of each sample from t = 0.04 s: 100 independent samples
    # 100 samples x 6 axes per kind: the std estimate is within ~10 % of σ
    assert err[..., :3].std() == pytest.approx(0.05, rel=0.15)
    assert err[..., 3:].std() == pytest.approx(0.002, rel=0.15)


def test_missing_wrench_falls_back_to_shooting_and_counts() -> None:
    ctx, poses = _scene()
    robot = _robot(ctx, poses)
    est = ForceTorqueEstimator(ForceTorqueConfig(mode="direct"), ctx)  # type: ignore[arg-type]
    g = est.initialize(_input(robot, None))
    assert est.missing_wrenches == 1
    pts = positions_at(ctx.model, g, plan_points(ctx.model, ctx.marker_s))[0]
    assert np.abs(pts - robot.world.markers()).max() < 1e-4  # the shooting start on the exact model
    nxt = est.update(_input(robot, np.full((2, 6), np.nan), previous=g))
    assert est.missing_wrenches == 2 and np.array_equal(nxt.n0, g.n0)


def test_config_validation() -> None:
    ctx, _ = _scene()
    with pytest.raises(ConfigError, match=r"stiffness_range must be \[lo, hi\]"):
        ForceTorqueEstimator(ForceTorqueConfig(stiffness_range=[2.0, 4.0]), ctx)
    with pytest.raises(ConfigError, match="filter_time_constant_s"):
        check_dataclass(ForceTorqueConfig(filter_time_constant_s=-1.0), "estimator.params")
    with pytest.raises(ConfigError, match="gripper_com_m"):
        check_dataclass(ForceTorqueConfig(gripper_com_m=[0.0, 0.0]), "estimator.params")
    with pytest.raises(ConfigError, match=r"robot.params.wrench_noise_force_n=0.05 needs a sensor model"):
        SimRodRobot(SimRodConfig(wrench_noise_force_n=0.05), ctx)
    with pytest.raises(ConfigError, match=r"robot.params.wrench_bias=.* needs a sensor model"):
        SimRodRobot(SimRodConfig(wrench_bias=[0, 0, 1.0, 0, 0, 0]), ctx)


@pytest.mark.parametrize("arms", [2, 1])
def test_conformance(arms: int) -> None:
    assert conformance.check_plugin("estimator", "force_torque", arms=arms) == []

