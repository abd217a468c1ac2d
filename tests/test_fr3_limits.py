"""The FR3's joint limits, end to end: the plugin's commands (franky / libfranka, unmodified) against the
emulated FR3 (tests/franky_sim_support.py, dloctl.twin.fr3), which aborts a motion with the reflex a real
arm reports when the commanded joint trajectory leaves the FR3's position, velocity, acceleration or jerk
limits. The emulator's reflex is the evidence; no fake of franky here."""

from __future__ import annotations

import numpy as np
import pytest
from dloctl_plugins.robots import franka
from franky_sim_support import SimServer, arm_params
from test_franka_sim import drive, drive_for, settle

from dloctl import registry
from dloctl.conformance import scene_context
from dloctl.errors import ConfigError, HardwareError
from dloctl.rod.so3 import log_so3
from dloctl.twin import fr3

pytestmark = pytest.mark.xdist_group("realtime")
pytest.importorskip("franky")
pytest.importorskip("franky_sim")


def build(sim: SimServer, factor: float, **extra: object) -> object:
    return registry.build("robot", "franka", arm_params(sim.hosts, factor, **extra), scene_context(2)[0])


@pytest.mark.parametrize("factor", [0.2, 1.0])
def test_a_fast_rotation_and_its_stop_stay_within_the_fr3_joint_limits(sim: SimServer, factor: float) -> None:
    """0.6 rad/s about the EE's z and x and back to rest, with the largest angular acceleration the config
    allows below the FR3's Cartesian 17 rad/s^2. Before the joint-limit factors, franky ramped at
    16 rad/s^2 x the dynamics factor with the Panda's 12500 rad/s^3 jerk: at factor 1 the emulated FR3 aborted
    with cartesian_motion_generator_joint_acceleration_discontinuity (measured: joint 7 at a jerk of 5052
    rad/s^3 against 5000, at the start of the rotation)."""
    before = [len(sim.limits(i)["violations"]) for i in range(2)]
    r = build(sim, factor, max_angular_accel_rad_s2=16.0)
    r.open()  # type: ignore[attr-defined]
    try:
        start = r.grippers()  # type: ignore[attr-defined]
        tw = np.zeros((2, 6))
        tw[0, 5], tw[1, 3] = 0.6, 0.6
        drive_for(r, tw, 0.3)  # 0.3 s of robot time: the ramp to full speed (0.19 s at factor 0.2), then on at speed
        end = settle(r)  # the watchdog's brake ends the motion
        assert r.fault is None, r.fault  # type: ignore[attr-defined]
        for i in range(2):
            report = sim.limits(i)
            assert len(report["violations"]) == before[i], report
            assert float(np.linalg.norm(log_so3(end[i].R @ start[i].R.T))) > 0.01  # it did turn
    finally:
        if r.fault is not None:  # type: ignore[attr-defined]
            r.recover()  # type: ignore[attr-defined]
        r.close()  # type: ignore[attr-defined]


def test_the_joint_limit_factors_bound_the_joint_motion_an_ee_twist_implies() -> None:
    """joint_safe_dynamics against a closed form: a diagonal Jacobian (joint 3 not used) maps each twist
    component to one joint, so the bounds are the limits divided by the map's gain."""
    J = np.zeros((6, 7))
    for k, j in enumerate([0, 1, 3, 4, 5, 6]):
        J[k, j] = 0.5  # 1 m/s (or rad/s) of EE motion needs 2 rad/s of one joint
    q = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 2.53, 0.0])  # mid-range: the velocity caps hold
    accel, jerk = np.full(6, 10.0), np.full(6, 5000.0)
    scale, f_acc, f_jerk = franka.joint_safe_dynamics(J, J, np.array([0.0, 0.0, 0.0, 0.0, 3.0, 0.0]), q, accel, jerk, 0.8)
    assert scale == pytest.approx(0.8 * 4.18 / 6.0)  # joint 6 (index 5): 2 x 3 rad/s against its 4.18 rad/s cap
    assert f_acc == pytest.approx(0.8 * 10.0 / 20.0) and f_jerk == pytest.approx(0.8 * 5000.0 / 10000.0)
    assert franka.fr3_joint_speed_limits(np.array(fr3.FR3.q_max))[0] == 0.0  # at the end of its range a joint may not move on


def test_an_arm_lagging_its_command_is_bounded_at_the_commanded_joints() -> None:
    """The FCI judges its limits on the commanded joint trajectory (libfranka ``q_d``): an arm held back
    by a load lags it (on the twin, 4108: joint 6 commanded ~1 rad ahead of the measured one, into the
    speed-limit curve near its lower end 0.541 rad). ``limiting_joints`` takes, per joint, the one nearer
    its end, so the bound of that joint is the commanded trajectory's; the measured joints alone leave it
    at its 4.18 rad/s cap (the test's other half) — the reflex the twin raised."""
    J = np.zeros((6, 7))
    for k, j in enumerate([0, 1, 3, 4, 5, 6]):
        J[k, j] = 0.5
    q = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 1.56, 0.0])  # joint 6 mid-range where it is
    q_d = q.copy()
    q_d[5] = 0.56  # ... and 19 mrad from its curve's end where it is commanded
    twist = np.array([0.0, 0.0, 0.0, 0.0, -0.1, 0.0])  # joint 6 at -0.2 rad/s, towards that end
    accel, jerk = np.full(6, 10.0), np.full(6, 5000.0)
    at = franka.limiting_joints(q, q_d)
    assert at[5] == 0.56 and np.array_equal(np.delete(at, 5), np.delete(q, 5))
    measured, _, _ = franka.joint_safe_dynamics(J, J, twist, q, accel, jerk, 0.8, 0.012)
    commanded, _, _ = franka.joint_safe_dynamics(J, J, twist, at, accel, jerk, 0.8, 0.012)
    assert measured == 1.0
    bound = franka.fr3_joint_speed_bounds(at, 0.012, 0.8)[5]
    speed = abs(np.linalg.pinv(J) @ twist)[5]  # joint 6's speed for the unscaled twist [rad/s]
    assert commanded * speed <= bound + 1e-12 and bound < 0.8 * franka.fr3_joint_speed_limits(at)[5] < speed
    assert np.array_equal(franka.limiting_joints(q, np.full(7, np.nan)), q)  # no commanded joints: the measured ones


def test_near_the_end_of_a_joints_range_the_speed_holds_until_the_next_command_and_can_stop() -> None:
    """Joint 7 (the flange's turn) near the upper end of its range, turned by the EE twist about z through a
    diagonal Jacobian: the scaled speed (a) is within the margin of the FR3's limit at the position the
    watchdog's hold takes it to (closed form of fr3_joint_speed_bounds, checked here by evaluating the
    limit there), (b) ramped to rest at the motion's acceleration after that hold, the joint travels
    at most half its distance to its position limit less the keep-out, and (c) stays within the margin
    of its limit all along that ramp, checked at 101 points (measured on the emulated FR3 before this bound: a velocity
    reflex at 9.5 mrad from the end, the joint decelerating slower than its limit fell). Mid-range the
    bounds change nothing (the closed form of the test above)."""
    J = np.zeros((6, 7))
    for k, j in enumerate([0, 1, 3, 4, 5, 6]):
        J[k, j] = 1.0
    accel, jerk = np.full(6, 6.0), np.full(6, 5000.0)
    twist = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.6])  # 0.6 rad/s of joint 7
    hold, ramp, margin = 0.012, 0.2, 0.8
    for gap in (0.2, 0.05, 0.02, 0.0095, 0.002, 0.0):
        q = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 2.53, franka.FR3_Q_MAX[6] - franka._Q_KEEP_OUT - gap])
        plain, _, _ = franka.joint_safe_dynamics(J, J, twist, q, accel, jerk, margin)
        scale, _, _ = franka.joint_safe_dynamics(J, J, twist, q, accel, jerk, margin, hold, ramp)
        v = 0.6 * scale
        assert 0.0 <= scale <= plain
        later = q.copy()
        later[6] += v * hold
        assert v <= margin * franka.fr3_joint_speed_limits(later)[6] + 1e-12  # (a)
        a = 0.6 / (0.6 / (accel[5] * ramp))  # the ramp's deceleration of joint 7: its speed over the ramp's time at scale 1
        stop = v * hold + v * v / (2.0 * a)  # (b): held, then ramped down
        assert stop <= gap / 2.0 + 1e-12  # ... so it stops short of the position limit, by _Q_KEEP_OUT at least
        for f in np.linspace(0.0, 1.0, 101):  # (c): within the margin of the falling speed limit all along the ramp
            at = q.copy()
            at[6] += v * hold + f * v * v / (2.0 * a)
            assert v * np.sqrt(1.0 - f) <= margin * franka.fr3_joint_speed_limits(at)[6] + 1e-6
    mid = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 2.53, 0.0])
    assert franka.joint_safe_dynamics(J, J, twist, mid, accel, jerk, margin, hold, ramp)[0] == 1.0
    np.testing.assert_allclose(franka.fr3_joint_speed_bounds(mid, 0.0, margin), margin * franka.fr3_joint_speed_limits(mid))


def test_the_plugins_fr3_limits_are_the_emulated_robots() -> None:
    """Two copies on purpose (the robot's limits are not the plugin's); they must agree."""
    assert np.allclose(franka.FR3_Q_MIN, fr3.FR3.q_min) and np.allclose(franka.FR3_Q_MAX, fr3.FR3.q_max)
    assert np.allclose(franka.FR3_DQ_MAX, fr3.FR3.dq_max) and np.allclose(franka.FR3_DDQ_MAX, fr3.FR3.ddq_max)
    assert np.allclose(franka.FR3_DDDQ_MAX, fr3.FR3.dddq_max)
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(fr3.FR3.q_min, fr3.FR3.q_max)
        lower, upper = fr3.velocity_limits(q)
        assert np.allclose(franka.fr3_joint_speed_limits(q), np.minimum(upper, -lower))


@pytest.mark.parametrize(("params", "match"), [
    ({"max_angular_accel_rad_s2": 20.0}, r"^robot\.params\.max_angular_accel_rad_s2 must be a number in \(0, 17"),
    ({"max_accel_m_s2": 10.0}, r"^robot\.params\.max_accel_m_s2 must be a number in \(0, 9"),
    ({"joint_limit_margin": 1.0}, r"^robot\.params\.joint_limit_margin must be a number in \(0, 0\.9"),
])
def test_settings_the_fr3_cannot_keep_are_refused_at_load(params: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match) as err:
        registry.build("robot", "franka", {"arms": [{"host": "10.0.0.2", "holds": "s0"}, {"host": "10.0.0.3", "holds": "sL"}], **params},
                       scene_context(2)[0])
    assert "\n" not in str(err.value)




def test_a_reflex_past_the_wire_orders_index_23_reaches_libfranka_by_its_name(sim: SimServer) -> None:
    """The emulator's error array is in the robot's wire order: libfranka 0.21.2 reads index 30 back as
    cartesian_motion_generator_joint_acceleration_discontinuity (the old order made it power_limit_violation)."""
    r = build(sim, 0.2)
    r.open()  # type: ignore[attr-defined]
    try:
        drive(r, np.zeros((2, 6)), 3)
        sim.send("reflex 0 cartesian_motion_generator_joint_acceleration_discontinuity")
        with pytest.raises(HardwareError, match=r"arm 0 .*reflex: cartesian_motion_generator_joint_acceleration_discontinuity; both arms"):
            drive(r, np.zeros((2, 6)), 100)
    finally:
        r.recover()  # type: ignore[attr-defined]
        r.close()  # type: ignore[attr-defined]



@pytest.mark.parametrize("factor", [0.2, 1.0])
@pytest.mark.parametrize("how", ["stop", "watchdog"])
def test_the_arm_brakes_at_the_fr3s_deceleration_when_commands_stop(sim: SimServer, factor: float, how: str) -> None:
    """From 0.1 m/s (the default max_speed_m_s) the arm brakes at the deceleration its joints allow, up to the
    FR3's Cartesian limit, not at the smooth motions' share, within the emulated FR3's joint limits.
    Measured (benchmarks/bench_franka_stop.py, from franky-sim's start pose): stop() at rest after 50-63 ms,
    2.8-3.5 mm; the watchdog (the last motion's 12 ms hold, then the brake) 61-75 ms, 4.0-4.6 mm. Before (the
    configured 1 m/s^2 at the smooth factor, a 30 ms hold): stop() 81-85 ms, 5.1-5.2 mm; the watchdog
    223-224 ms, 13.5-13.6 mm; with the FR3's deceleration and the 30 ms hold the watchdog 80-93 ms,
    5.8-6.4 mm. Bound, both ways: the aim (at rest within 0.1 s, <= 5 mm; docs/franka.md "Stopping")."""
    from franky_sim_support import START_EE_POSITION_M, measure_stop, return_to

    before = len(sim.limits(0)["violations"])
    r = build(sim, factor)
    r.open()  # type: ignore[attr-defined]
    try:
        return_to(r, START_EE_POSITION_M)  # where the figures were measured: the brake's reach depends on the pose
        tw = np.zeros((2, 6))
        tw[0, 0] = 0.1 if how == "stop" else -0.1  # one way, then back: the arm stays where it started
        m = measure_stop(r, tw, how)
        hold = 0.0 if how == "stop" else r.watchdog_s  # type: ignore[attr-defined]
        assert r.fault is None, r.fault  # type: ignore[attr-defined]  # no reflex: the brake keeps the joints' limits
        assert len(sim.limits(0)["violations"]) == before, sim.limits(0)
        assert m.rest_s <= 0.1 and m.distance_m <= 5e-3, m
        assert m.distance_m > 0.1 * hold  # it did run at speed until commands stopped (the test could fail)
    finally:
        if r.fault is not None:  # type: ignore[attr-defined]
            r.recover()  # type: ignore[attr-defined]
        r.close()  # type: ignore[attr-defined]
