"""Fast unit tests of the Franka plugin's own logic: configuration checks, frame math, the fault path's
bookkeeping and the recover command's confirmation. A small fake of franky's API stands in for the SDK
here only; the evidence that the plugin drives real libfranka is tests/test_franka_sim.py."""

from __future__ import annotations

import io
import math
import sys
import types
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from dloctl_plugins.robots import franka
from dloctl_plugins.robots.franka_cli import recover_main

from dloctl import registry
from dloctl.conformance import scene_context
from dloctl.errors import ConfigError, HardwareError
from dloctl.rod.so3 import exp_so3

TWO = [{"host": "10.0.0.2", "holds": "s0"}, {"host": "10.0.0.3", "holds": "sL", "base_pose": [0.8, 0, 0, 0, 0, math.pi]}]


def build(params: dict[str, Any], arms: int = 2) -> Any:
    return registry.build("robot", "franka", params, scene_context(arms)[0])


def test_a_joint_at_the_end_of_its_range_is_warned_once_per_approach_and_named_in_the_status() -> None:
    """The range-end bound slows an arm whose joint nears its position limit: one warning per approach
    (not one per cycle), ``status()["range_end"]`` naming the arm and joint while it lasts (a stalled
    trial's reason quotes it), cleared once the joint is back away from the end."""
    r = build({"arms": TWO})
    arm = r._arms[1]
    near = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 2.53, franka.FR3_Q_MAX[6] - 0.012])
    assert r.status()["range_end"] == []
    for _ in range(3):
        r._warn_range_end(arm, near, 0.3)
    assert len(r.warnings) == 1 and "joint 7 is 12 mrad from the end of its range" in r.warnings[0] and "x0.30" in r.warnings[0]
    assert r.status()["range_end"] == ["robot franka: arm 1 (10.0.0.3, holds sL): joint 7 at the end of its range"]
    r._warn_range_end(arm, near, 0.9)  # near the end but hardly slowed: nothing new
    assert len(r.warnings) == 1
    r._warn_range_end(arm, np.array([0.0, 0.0, 0.0, -1.5, 0.0, 2.53, 0.0]), 1.0)  # back mid-range
    assert r.status()["range_end"] == [] and len(r.warnings) == 1
    r._warn_range_end(arm, near, 0.3)  # a new approach: warned again
    assert len(r.warnings) == 2


@pytest.mark.parametrize(("params", "arms", "match"), [
    ({"arms": TWO[:1]}, 2, r"^robot\.params\.arms: task with 2 arms needs two arms"),
    ({"arms": TWO}, 1, r"^robot\.params\.arms: task with 1 arm .*exactly one arm with holds=sL"),
    ({"arms": [TWO[0], {**TWO[1], "holds": "s0"}]}, 2, r"one with holds=s0 and one with holds=sL"),
    ({"arms": [TWO[0], {**TWO[1], "host": "10.0.0.2"}]}, 2, r"each arm needs its own host"),
    ({"arms": [TWO[0], {**TWO[1], "base_pose": [0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 2]}]}, 2,
     r"^robot\.params\.arms\[1\]\.base_pose: the 3x3 matrix is not a proper rotation"),
    ({"arms": [TWO[0], {**TWO[1], "base_pose": [0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, -1]}]}, 2, r"not a proper rotation"),  # a reflection
    ({"arms": [TWO[0], {**TWO[1], "base_pose": [0, 0, 0, 0, 0, 0, 0]}]}, 2, r"arms\[1\]\.base_pose must be \[x, y, z, rx, ry, rz\]"),
    ({"arms": [TWO[0], {**TWO[1], "grasp_offset": [0, 0, 0.9, 0, 0, 0]}]}, 2, r"arms\[1\]\.grasp_offset: the rod end is 0\.900 m"),
    ({"arms": [TWO[0], {**TWO[1], "relative_dynamics_factor": 1.5}]}, 2, r"^robot\.params\.arms\[1\]\.relative_dynamics_factor must be"),
    ({"arms": [TWO[0], {**TWO[1], "host": "bad host!"}]}, 2, r"^robot\.params\.arms\[1\]\.host must be the arm's FCI address"),
    ({"max_speed_m_s": 2.0}, 2, r"^robot\.params\.max_speed_m_s must be a number in \(0, 1\.7\]"),  # above the FR3's
    ({"success_rate_warn": 0.5, "success_rate_stop": 0.9}, 2, r"success_rate_stop \(0\.9\) must be <= success_rate_warn"),
    ({"wrench_sign": 0.5}, 2, r"wrench_sign must be -1 or 1"),
])
def test_bad_configuration_is_one_line_naming_the_key(params: dict[str, Any], arms: int, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as err:
        build(params, arms)
    assert "\n" not in str(err.value)


def test_construction_imports_no_sdk_and_orders_grippers_s0_first() -> None:
    sys.modules.pop("franky", None)
    r = build({"arms": list(reversed(TWO))})
    assert "franky" not in sys.modules
    assert [a.cfg.holds for a in r._arms] == [franka.End.s0, franka.End.sL]
    assert r.duration_ms == 12 and r.watchdog_s == pytest.approx(0.012)  # 1.2 periods of 10 ms
    single = build({"arms": [{"host": "10.0.0.3", "holds": "sL"}]}, arms=1)
    assert len(single._arms) == 1


def test_the_watchdog_holds_through_the_longest_gap_the_loops_clock_schedules() -> None:
    """With clock=frame a cycle may wait for a frame up to its deadline (2 dt_s): the hold counts in that
    gap, so a loop on a 60 Hz Motive stream (16.7 ms between frames) does not brake its arms every cycle."""
    from dloctl.config import RunConfig
    from dloctl.loop.progress import DEADLINE_PERIODS
    from dloctl.loop.setup import trial_context

    for clock, gap in (("realtime", 0.01), ("frame", DEADLINE_PERIODS * 0.01)):
        ctx = trial_context(RunConfig(clock=clock))
        assert ctx.command_gap_s == pytest.approx(gap)
        r = registry.build("robot", "franka", {"arms": TWO}, ctx)
        assert r.duration_ms == {"realtime": 12, "frame": 24}[clock]
    for periods, dt, ms in ((1.1, 0.01, 11), (1.5, 0.006, 9), (1.2, 0.01, 12)):  # whole milliseconds up to rounding stay whole
        ctx = trial_context(RunConfig())
        ctx.dt_s = ctx.command_gap_s = dt
        assert registry.build("robot", "franka", {"arms": TWO, "watchdog_periods": periods}, ctx).duration_ms == ms


def test_the_world_twist_of_the_rod_end_becomes_the_ee_twist_in_the_base_frame() -> None:
    R = exp_so3(np.array([0.0, 0.0, math.pi / 2]))  # base rotated 90 deg about z
    p_ee, p_g = np.array([0.5, 0.0, 0.4]), np.array([0.5, 0.0, 0.35])  # rod end 5 cm below the EE
    tw = np.array([0.0, 0.01, 0.0, 0.0, 0.0, 0.0])
    assert franka.world_to_ee_twist(tw, R, p_ee, p_g) == pytest.approx([0.01, 0.0, 0.0, 0.0, 0.0, 0.0])  # world +y is base +x
    spin = np.array([0.0, 0.0, 0.0, 0.2, 0.0, 0.0])  # about world x = base -y at the rod end
    out = franka.world_to_ee_twist(spin, R, p_ee, p_g)
    w_o = np.array([0.0, -0.2, 0.0])
    assert out[3:] == pytest.approx(w_o)
    assert out[:3] == pytest.approx(np.cross(w_o, p_ee - p_g))  # the EE swings around the rod end
    # consistency: the EE velocity implied at the rod end is zero
    assert out[:3] + np.cross(out[3:], p_g - p_ee) == pytest.approx(np.zeros(3))


def test_gripper_pose_and_wrench_follow_the_frame_chain() -> None:
    W_T_O = franka.pose_matrix([1.0, 0.0, 0.0, 0.0, 0.0, math.pi], "base")
    O_T_EE = franka.pose_matrix([0.5, 0.1, 0.4, math.pi, 0.0, 0.0], "ee")
    F_T_EE = franka.pose_matrix(franka.HAND_TCP, "tcp")
    G = franka.gripper_pose(W_T_O, O_T_EE, F_T_EE, F_T_EE)  # grasp at the TCP: G is the EE
    assert pytest.approx(W_T_O @ O_T_EE) == G
    # a pure force f on the robot at K = G: the object's wrench on the gripper is -f (default sign), no moment
    f_ext = np.array([0.0, 0.0, 2.0, 0.0, 0.0, 0.0])
    w = franka.gripper_wrench(f_ext, -1.0, W_T_O[:3, :3], np.zeros(3), np.zeros(3))
    assert w == pytest.approx([0.0, 0.0, -2.0, 0.0, 0.0, 0.0])
    # K 0.1 m above G along base z with a force along base x: moment at G = (p_K - p_G) x f
    w = franka.gripper_wrench(np.array([1.0, 0, 0, 0, 0, 0]), 1.0, np.eye(3), np.array([0, 0, 0.1]), np.zeros(3))
    assert w == pytest.approx([1.0, 0, 0, 0, 0.1, 0])


# ---------------------------------------------------------------------------------------------- fake franky
class _Limit:
    def __init__(self, mx: float) -> None:
        self.max, self.value = mx, mx

    def set(self, v: float) -> None:
        self.value = v

    def get(self) -> float:
        return self.value


class _Affine:
    def __init__(self, m: np.ndarray) -> None:
        self.matrix = m


class _Fake(types.ModuleType):
    """The few names of franky the plugin uses; robots log their calls in ``calls``."""

    def __init__(self, rotation_max: float = 2.5) -> None:
        super().__init__("franky")
        fake = self
        self.calls: list[tuple[str, str]] = []
        self.motions: dict[str, Any] = {}  # the last motion each host was sent
        self.fail_move: set[str] = set()
        self.fail_message = 'libfranka: Move command aborted: motion aborted by reflex! ["joint_reflex"]'

        class Exception_(Exception):  # noqa: N801  # franky.Exception
            pass

        class ControlException(Exception_):
            pass

        class NetworkException(Exception_):
            pass

        class Duration:
            def __init__(self, ms: int) -> None:
                self.ms = ms

            def to_sec(self) -> float:
                return self.ms / 1000

        class State:
            O_T_EE = _Affine(franka.pose_matrix([0.5, 0, 0.5, math.pi, 0, 0], "x"))
            F_T_EE = _Affine(franka.pose_matrix(franka.HAND_TCP, "x"))
            EE_T_K = _Affine(np.eye(4))
            O_F_ext_hat_K = [0.0] * 6
            control_command_success_rate = 1.0
            q = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]
            q_d = list(q)  # the commanded joints (libfranka RobotState.q_d): at rest, the measured ones
            time = Duration(5)
            robot_mode = "RobotMode.Idle"
            current_errors = last_motion_errors = object()

        class Robot:
            is_in_control = False

            def __init__(self, host: str, realtime_config: Any = None) -> None:
                self.host = host
                self.state = State()
                for n, mx in (("translation_velocity_limit", 1.7), ("rotation_velocity_limit", rotation_max),
                              ("translation_acceleration_limit", 13.0), ("rotation_acceleration_limit", 25.0),
                              ("translation_jerk_limit", 6500.0), ("rotation_jerk_limit", 12500.0)):
                    setattr(self, n, _Limit(mx))
                # a well-conditioned Jacobian (the kinematics are franky-sim's business: tests/test_fr3_limits.py)
                self.model = types.SimpleNamespace(zero_jacobian=lambda *a: np.hstack([np.eye(6), np.ones((6, 1))]))

            def set_collision_behavior(self, *a: Any) -> None:
                pass

            def move(self, motion: Any, asynchronous: bool = False) -> None:
                fake.calls.append(("move", self.host))
                fake.motions[self.host] = motion
                if self.host in fake.fail_move:
                    raise ControlException(fake.fail_message)

            def stop(self) -> None:
                fake.calls.append(("stop", self.host))

            def join_motion(self, timeout: float | None = None) -> bool:
                return True

        self.Exception, self.ControlException, self.NetworkException = Exception_, ControlException, NetworkException
        self.IncompatibleVersionException = self.RealtimeException = type("Other", (Exception_,), {})
        self.Robot, self.Duration = Robot, Duration
        self.RealtimeConfig = types.SimpleNamespace(Enforce=0, Ignore=1)
        self.Twist = lambda lin, ang: (tuple(lin), tuple(ang))
        self.CartesianVelocityMotion = lambda twist, duration: (twist, duration.ms)
        self.CartesianVelocityWaypoint = lambda twist, **kw: (twist, kw)
        self.CartesianVelocityWaypointMotion = lambda waypoints: tuple(waypoints)
        self.RelativeDynamicsFactor = lambda *f: tuple(f)
        self.Frame = types.SimpleNamespace(EndEffector="EndEffector")


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch) -> _Fake:
    module = _Fake()
    monkeypatch.setitem(sys.modules, "franky", module)
    return module


def test_a_fault_on_one_arm_stops_both_and_the_plugin_refuses_until_recovered(fake: _Fake) -> None:
    r = build({"arms": TWO})
    r.open()
    fake.fail_move.add("10.0.0.3")
    with pytest.raises(HardwareError, match=r"^robot franka: arm 1 \(10\.0\.0\.3, holds sL\): reflex: joint_reflex; both arms stopped"):
        r.command(np.zeros((2, 6)), 0.01)
    assert ("stop", "10.0.0.2") in fake.calls and ("stop", "10.0.0.3") in fake.calls
    n = len(fake.calls)
    with pytest.raises(HardwareError, match="joint_reflex"):
        r.command(np.zeros((2, 6)), 0.01)
    assert len(fake.calls) == n  # nothing sent while faulted
    r.stop()
    r.stop()  # idempotent after a fault


def test_a_planner_failure_says_what_its_code_means_and_from_which_commanded_motion(fake: _Fake) -> None:
    """franky's "Motion planner failed with error code -110" (seen now and then in calibration pose moves
    on the twin): the fault names ruckig's meaning (ruckig/result.hpp: -110 ErrorExecutionTimeCalculation),
    its known cause (docs/franka.md, Planner errors), the robot's commanded motion at the last read (after
    the failed motion ended: franky raises it at the next move()) and the last command's twist and factors."""
    r = build({"arms": TWO})
    r.open()
    state = r._arms[1].robot.state
    state.O_dP_EE_c = types.SimpleNamespace(linear=[0.01, 0.0, 0.0], angular=[0.0, 0.0, 0.2])
    state.O_ddP_EE_c = types.SimpleNamespace(linear=[0.5, 0.0, 0.0], angular=[0.0, 0.0, -3.0])
    tw = np.zeros((2, 6))
    tw[1, 0] = 0.02
    r.command(tw, 0.01)  # a command goes out: its twist and factors are what the planner started from
    fake.fail_move.add("10.0.0.3")
    fake.fail_message = "Motion planner failed with error code -110"
    with pytest.raises(HardwareError, match=r"arm 1 .*error code -110 \(planner error -110: no time-optimal profile found for a component, "
                       r"step 1 \(ruckig ErrorExecutionTimeCalculation\); franky re-planned from its own trajectory's state on the final "
                       r"braking parabola, which ruckig 0\.17\.3 cannot plan from \(.*Planner errors\); robot's commanded velocity "
                       r"\[0\.01, 0\.0, 0\.0, 0\.0, 0\.0, 0\.2\], acceleration \[0\.5, 0\.0, 0\.0, 0\.0, 0\.0, -3\.0\] \(read after the failed "
                       r"motion ended\); last command: twist \[.*\], scale/acceleration/jerk factors"):
        r.command(tw, 0.01)
    assert franka.planner_detail("libfranka: reflex", state, (1.0, 1.0, 1.0), np.zeros(6)) == ""  # other faults: unchanged
    assert "unknown code" in franka.planner_detail("Motion planner failed with error code -7", None, (1.0, 1.0, 1.0), np.zeros(6))
    assert "braking parabola" not in franka.planner_detail("Motion planner failed with error code -111", None, (1.0, 1.0, 1.0), np.zeros(6))


def test_a_twist_waypoint_is_never_replanned_by_franky_from_its_final_braking_phase(fake: _Fake) -> None:
    """docs/franka.md "Planner errors": franky re-plans a motion from its own trajectory after its first
    1 ms tick, and ruckig 0.17.3 cannot plan from a state on the final braking parabola. The twist waypoint
    lasts at least that tick, the longest final braking phase (a component's acceleration limit over its
    jerk limit: ruckig's second-order ramp) and one tick more; its jerk limit is never the brake's."""
    r = build({"arms": TWO})
    r.open()
    tw = np.zeros((2, 6))
    tw[0, 3], tw[1, 0] = 0.05, 0.01
    r.command(tw, 0.01)
    for arm in r._arms:
        go, brake = fake.motions[arm.cfg.host]
        _, acc, jerk = go[1]["relative_dynamics_factor"]
        braking_ms = 1000.0 * max(acc * a / (jerk * j) for a, j in zip(arm.accel, arm.jerk, strict=True))
        assert 2.0 + braking_ms <= go[1]["minimum_time"].ms < 3.0 + braking_ms
        assert brake[1]["relative_dynamics_factor"][2] != jerk and "minimum_time" not in brake[1]  # the brake: as fast as before
    # the calibration's typical limits (17 rad/s^2 and 6800 rad/s^3 set in the robot, factors 0.0706 and 0.136):
    # the rotation brakes within 1.3 ms, so a waypoint lasts at least 4 ms
    assert franka.shortest_motion_ms(np.array([4.5] * 3 + [17.0] * 3), np.array([3600.0] * 3 + [6800.0] * 3), 0.0706, 0.1363) == 4
    assert franka.planner_safe_jerk(0.2, 0.2) == pytest.approx(0.2, rel=2e-6) and franka.planner_safe_jerk(0.2, 0.2) < 0.2
    assert franka.planner_safe_jerk(0.1, 0.2) == 0.1 and franka.planner_safe_jerk(0.3, 0.2) == 0.3  # never raised


def test_limits_above_the_connected_robots_are_refused_at_open(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "franky", _Fake(rotation_max=0.5))  # e.g. another model's lower limit
    r = build({"arms": TWO})
    with pytest.raises(HardwareError, match=r"^robot franka: arm 0 .*rotation_velocity_limit 0\.6 is above the robot's 0\.5"):
        r.open()


def test_without_franky_open_says_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "franky", None)
    with pytest.raises(HardwareError, match=r"^robot franka needs franky: pip install 'dloctl\[franka\]'"):
        build({"arms": TWO}).open()


def test_recover_asks_for_the_typed_word_and_does_nothing_without_it(fake: _Fake) -> None:
    out = io.StringIO()
    args = ["robot.params.arms=[{host: 10.0.0.2, holds: s0}, {host: 10.0.0.3, holds: sL}]"]
    assert recover_main(args, stdin=io.StringIO("yes\n"), stdout=out) == 2
    assert "type 'recover'" in out.getvalue() and "not confirmed; nothing done" in out.getvalue()
    assert fake.calls == []
    with pytest.raises(ConfigError, match=r"only robot\.params\.KEY=VALUE overrides"):
        recover_main(["task.arms=1"], stdin=io.StringIO(""), stdout=io.StringIO())


def test_the_robot_side_limits_are_the_supervisors_where_those_are_lower(fake: _Fake) -> None:
    """A plugin may only tighten a limit: the trial's supervisor limits (PluginContext.safety) win where they
    are lower than robot.params', and robot.params' win where the supervisor's are higher."""
    from dloctl.config import SafetyConfig

    ctx = scene_context(2)[0]
    ctx.safety = SafetyConfig(max_speed_m_s=0.05, max_angular_speed_rad_s=0.9)
    r = registry.build("robot", "franka", {"arms": TWO}, ctx)
    assert r.limits["max_speed_m_s"] == 0.05 and r.limits["max_angular_speed_rad_s"] == 0.6  # the plugin's 0.6 < 0.9
    r.open()
    arm = r._arms[0]
    lever = float(np.linalg.norm(arm.F_T_G[:3, 3] - franka.pose_matrix(franka.HAND_TCP, "x")[:3, 3]))
    assert arm.robot.translation_velocity_limit.value == pytest.approx(0.05 + 0.6 * lever)
    assert arm.robot.rotation_velocity_limit.value == pytest.approx(0.6)


def test_a_net_ft_sensor_gives_the_wrench_at_the_rod_end_in_the_world(fake: _Fake) -> None:
    """An arm with ``netft_host``: its wrench comes over RDT/UDP from the sensor (here the Net F/T
    emulator on loopback), rotated from the sensor frame into the world and its moment carried from the
    sensor's origin to the rod end: m_G = m_S + (p_S - p_G) x f (reference: rigid-body statics)."""
    from dloctl.netft import NetFTEmulator

    w_sensor = np.array([1.0, -2.0, 3.0, 0.1, 0.2, -0.3])
    emu = NetFTEmulator(lambda: w_sensor)
    try:
        arms = [{**TWO[0], "netft_host": emu.address[0], "netft_port": emu.address[1], "sensor_pose": [0, 0, 0.02, 0, 0, 0.5]}, TWO[1]]
        r = build({"arms": arms})
        r.open()
        arm = r._arms[0]
        assert arm.netft is not None and r._arms[1].netft is None
        O_T_S = arm.O_T_EE @ arm.EE_T_S
        # the sensor frame is the flange's, 2 cm along its z and turned 0.5 rad about it
        F_T_S = franka.pose_matrix([0, 0, 0.02, 0, 0, 0.5], "s")
        O_T_F = arm.O_T_EE @ np.linalg.inv(franka.pose_matrix(franka.HAND_TCP, "tcp"))
        assert np.allclose(O_T_S, O_T_F @ F_T_S, atol=1e-12)
        W_T_S = arm.W_T_O @ O_T_S
        W_T_G = arm.W_T_O @ arm.O_T_EE @ arm.EE_T_G
        f = W_T_S[:3, :3] @ w_sensor[:3]
        m = W_T_S[:3, :3] @ w_sensor[3:] + np.cross(W_T_S[:3, 3] - W_T_G[:3, 3], f)
        got = r.wrenches()
        assert got.shape == (2, 6) and np.allclose(got[0], np.concatenate([f, m]), atol=1e-5)  # counts: 1e-6 N resolution
        r.close()
        assert arm.netft is None
    finally:
        emu.close()


def test_an_unreachable_net_ft_sensor_is_one_line_naming_the_arm(fake: _Fake) -> None:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:  # a port nobody answers on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = build({"arms": [{**TWO[0], "netft_host": "127.0.0.1", "netft_port": port}, TWO[1]]})
    with pytest.raises(HardwareError, match=r"^robot franka: arm 0 \(10\.0\.0\.2, holds s0\): Net F/T 127\.0\.0\.1:\d+: ") as err:
        r.open()
    assert "\n" not in str(err.value)


def test_a_calibration_file_gives_each_arm_its_base_pose(tmp_path: Any) -> None:
    """`dloctl calibrate`'s OUT.yaml (the document calibration_document writes) is read by host: the
    arms' base poses W_T_O become the file's, whatever arms[i].base_pose says; a missing arm or one
    calibrated holding the other end is refused naming the file and the host."""
    import yaml

    from dloctl.twin.calibrate import calibration_document
    from dloctl.twin.handeye import HandEyeResult

    R = exp_so3(np.array([0.0, 0.0, 0.3]))
    W_T_M = np.eye(4)
    results = []
    for k in range(2):
        Y = np.eye(4)
        Y[:3, :3], Y[:3, 3] = R.T, [-(0.1 + k), 0.2, 0.0]  # base_T_mocap: its inverse is the base pose
        results.append(HandEyeResult(np.eye(4), Y, np.zeros(5), np.zeros(5), 1.0))
    arms = [{"host": TWO[0]["host"], "holds": "s0"}, {"host": TWO[1]["host"], "holds": "sL"}]
    doc = calibration_document(arms, results, [1, 2], W_T_M)
    path = tmp_path / "cal.yaml"
    path.write_text(yaml.safe_dump(doc))
    robot = build({"arms": TWO, "calibration_file": str(path)})
    for k, arm in enumerate(robot._arms):
        expected = np.linalg.inv(results[k].Y)
        np.testing.assert_allclose(arm.W_T_O, expected, atol=1e-12)
    assert robot.calibration["schema"] == "dloctl.calibration/1"
    wrong = dict(doc, arms=[doc["arms"][0]])
    path.write_text(yaml.safe_dump(wrong))
    with pytest.raises(ConfigError, match=rf"calibration_file .* has no arm '{TWO[1]['host']}'"):
        build({"arms": TWO, "calibration_file": str(path)})
    swapped = dict(doc, arms=[dict(doc["arms"][0], holds="sL"), doc["arms"][1]])
    path.write_text(yaml.safe_dump(swapped))
    with pytest.raises(ConfigError, match="was calibrated holding sL"):
        build({"arms": TWO, "calibration_file": str(path)})
    path.write_text("schema: other\n")
    with pytest.raises(ConfigError, match="is not a dloctl.calibration/1 file"):
        build({"arms": TWO, "calibration_file": str(path)})
    for bad in ([0.1, 0.2], 1.5, [0.0] * 5 + [float("nan")], [0.0] * 5 + [99.0]):
        path.write_text(yaml.safe_dump(dict(doc, arms=[dict(doc["arms"][0], base_pose=bad), doc["arms"][1]])))
        with pytest.raises(ConfigError, match=rf"arm {TWO[0]['host']}'s base_pose must be 6 or 12 finite numbers"):
            build({"arms": TWO, "calibration_file": str(path)})
    path.write_text(yaml.safe_dump(dict(doc, arms=5)))
    with pytest.raises(ConfigError, match="'arms' must be a list"):
        build({"arms": TWO, "calibration_file": str(path)})


def moving_arms(fake: _Fake) -> tuple[Any, Callable[[int, float], None]]:
    """Two opened arms in a motion (robot mode Move), and ``at(ms, rate)``: both report robot time ``ms``
    and control_command_success_rate ``rate``, read by the plugin (:meth:`grippers`)."""
    r = build({"arms": TWO})
    r.open()
    states = [a.robot.state for a in r._arms]
    for s in states:
        s.robot_mode = "RobotMode.Move"

    def at(ms: int, rate: float) -> None:
        for s in states:
            s.time, s.control_command_success_rate = fake.Duration(ms), rate
        r.grippers()
    return r, at


def test_a_motion_that_ended_and_restarted_between_two_reads_is_not_a_low_success_rate(fake: _Fake) -> None:
    """A move issued while the last motion was ending (franky's is_in_control still true) starts a new
    motion on the robot once that one ends: its success rate restarts at 0.0 (libfranka: the share of the
    last 100 commands) although the plugin read no state without a motion. Seen against the emulated FR3 in
    1 of 40 calibrate-like pose moves (twice: "control_command_success_rate 0.000 below 0.8", "0.010"):
    the rate fell from ~1.0 to 0.0 within 10 ms, faster than one motion's window can (0.01 per 1 ms tick)."""
    r, at = moving_arms(fake)
    at(10, 0.0)
    r.command(np.zeros((2, 6)), 0.01)
    at(20, 0.1)
    at(150, 1.0)
    for a in r._arms:
        a.robot.is_in_control = True  # the next move finds the motion still running ...
    r.command(np.zeros((2, 6)), 0.01)  # a motion past its 100-tick window, every command received
    at(160, 0.0)  # 10 ms later: a new motion's first state (0.0), not 100 lost commands
    at(170, 0.09)
    assert r.fault is None and r.status()["warnings"] == []
    with pytest.raises(HardwareError, match=r"control_command_success_rate 0\.500 below 0\.8"):
        at(300, 0.5)  # the new motion past its window, half its commands lost: a fault, as before


def test_a_low_success_rate_warns_once_per_fall_not_once_per_cycle(fake: _Fake) -> None:
    """One line when an arm's rate falls below success_rate_warn (0.95), another each time it falls 0.05
    below the highest rate since (a partial recovery to 0.96, then 0.90), a new first line once it has
    recovered to 0.97; nothing for the cycles between. Per arm: 3 lines for these 7 states."""
    r, at = moving_arms(fake)
    at(10, 1.0)
    r.command(np.zeros((2, 6)), 0.01)  # a new motion loop: its window is full 100 ms after its first state (150 ms)
    seen = []
    for ms, rate in ((150, 1.0), (260, 0.94), (300, 0.93), (350, 0.96), (400, 0.90), (405, 0.90), (450, 0.98), (500, 0.94)):
        at(ms, rate)
        seen.append(len(r.status()["warnings"]))
    assert seen == [0, 2, 2, 2, 4, 4, 4, 6], seen
    assert [w.split("rate ")[1].split()[0] for w in r.status()["warnings"][::2]] == ["0.940", "0.900", "0.940"]
    assert r.fault is None


def test_the_brake_uses_the_headroom_up_to_the_fr3s_acceleration_and_only_the_moving_components() -> None:
    """brake_headroom: both configured acceleration limits raised by one factor to the nearer FR3 limit
    (9 m/s^2, 17 rad/s^2); brake_dynamics: a component at rest adds nothing to the joints' acceleration."""
    ceiling = {"translation_acceleration_limit": 9.0, "rotation_acceleration_limit": 17.0}
    assert franka.brake_headroom({"translation_acceleration_limit": 1.0, "rotation_acceleration_limit": 6.0}, ceiling) == pytest.approx(17.0 / 6.0)
    assert franka.brake_headroom({"translation_acceleration_limit": 9.0, "rotation_acceleration_limit": 17.0}, ceiling) == 1.0
    J = np.zeros((6, 7))
    for k, j in enumerate([0, 1, 3, 4, 5, 6]):
        J[k, j] = 0.5
    q = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 2.53, 0.0])
    accel, jerk = np.array([9.0] * 3 + [17.0] * 3), np.array([3600.0] * 3 + [6800.0] * 3)
    ee = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.0])
    f_acc, _ = franka.brake_dynamics(J, J, ee, np.zeros(6), q, accel, jerk, 0.8)
    assert f_acc == pytest.approx(0.8 * 10.0 / (2.0 * 9.0))  # joint 1 only: 2 rad/s^2 per m/s^2 of x
    both, _ = franka.brake_dynamics(J, J, ee, np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.1]), q, accel, jerk, 0.8)
    assert both == pytest.approx(0.8 * 10.0 / (2.0 * 17.0))  # still ramping from a rotation: its limit counts too
    assert franka.brake_dynamics(J, J, np.zeros(6), np.zeros(6), q, accel, jerk, 0.8) == (1.0, 1.0)
