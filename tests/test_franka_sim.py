"""The Franka plugin against the robot's real network protocol: franky (with its bundled libfranka
0.21.2) connects to franky-sim servers on loopback (tests/franky_sim_support.py), MuJoCo physics of
the FR3. No fake of franky here: this file is the evidence that ``robot=franka`` works.

Time: franky-sim steps its physics in Python and on a loaded machine runs slower than real time
(~220 of its 1 ms ticks per wall second with two arms on this 2-core machine). libfranka's time — and
so a motion's duration, the watchdog — is the robot's: one tick per state packet. Distances are
therefore compared with the commanded velocity times the *robot* time that passed (``status()``'s
``robot_time_s``, the state's ``time``), never with wall time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import numpy as np
import pytest
from franky_sim_support import ARM_SPACING_M, SimServer, arm_params, free_loopback_hosts, start_sim

from dloctl import conformance, registry
from dloctl.conformance import scene_context
from dloctl.errors import HardwareError
from dloctl.rod.so3 import log_so3

# real-time trials and franky-sim servers: one at a time, on one xdist worker (--dist loadgroup)
pytestmark = pytest.mark.xdist_group("realtime")

pytest.importorskip("franky")  # in the dev extra; the import-time guard keeps a bare install collectable
pytest.importorskip("franky_sim")

REFLEX = "cartesian_motion_generator_velocity_discontinuity"


def build(hosts: list[str], **extra: object) -> object:
    ctx, _ = scene_context(2)
    return registry.build("robot", "franka", arm_params(hosts, **extra), ctx)


@pytest.fixture
def robot(sim: SimServer) -> Iterator[object]:
    r = build(sim.hosts)
    r.open()  # type: ignore[attr-defined]
    try:
        yield r
    finally:
        if r.fault is not None:  # type: ignore[attr-defined]  # leave the shared server clean
            r.recover()  # type: ignore[attr-defined]
        r.close()  # type: ignore[attr-defined]


def drive(robot: object, twists: np.ndarray, cycles: int, dt_s: float = 0.01) -> None:
    """The loop's pattern: read the grippers, command, sleep the rest of the period."""
    for _ in range(cycles):
        t0 = time.perf_counter()
        robot.grippers()  # type: ignore[attr-defined]
        robot.command(twists, dt_s)  # type: ignore[attr-defined]
        time.sleep(max(0.0, dt_s - (time.perf_counter() - t0)))


def settle(robot: object, quiet_s: float = 0.05, timeout_s: float = 20.0) -> list[object]:
    """Read the grippers until they stay still for ``quiet_s`` of robot time (< 1 um); returns them."""
    deadline = time.monotonic() + timeout_s
    last = robot.grippers()  # type: ignore[attr-defined]
    t_last = robot.status()["robot_time_s"][0]  # type: ignore[attr-defined]
    while time.monotonic() < deadline:
        time.sleep(0.05)
        now = robot.grippers()  # type: ignore[attr-defined]
        t_now = robot.status()["robot_time_s"][0]  # type: ignore[attr-defined]
        if max(float(np.linalg.norm(a.p - b.p)) for a, b in zip(now, last, strict=True)) < 1e-6:
            if t_now - t_last >= quiet_s:
                return now
        else:
            last, t_last = now, t_now
    raise AssertionError("the arms did not come to rest")


def test_connect_and_read_state(robot: object) -> None:
    g = robot.grippers()  # type: ignore[attr-defined]
    assert len(g) == 2
    # both simulated arms start in the same joint configuration in their own base frames
    assert np.allclose(g[1].p - g[0].p, [0.0, ARM_SPACING_M, 0.0], atol=1e-4)
    from franky_sim_support import START_EE_POSITION_M, ee_state

    assert np.allclose(ee_state(robot, 0)[1], START_EE_POSITION_M, atol=1e-4)  # the benchmarks' and brake test's start
    for pose in g:
        assert np.allclose(pose.R.T @ pose.R, np.eye(3), atol=1e-6) and np.linalg.det(pose.R) == pytest.approx(1.0, abs=1e-6)
        assert pose.R[:, 2] @ np.array([0.0, 0.0, -1.0]) > 0.999  # franky-sim's start pose: the hand points down
        assert 0.3 < pose.p[2] < 0.7  # the TCP 0.52 m above the base, in front of it
    w = robot.wrenches()  # type: ignore[attr-defined]
    assert w is not None and w.shape == (2, 6) and np.all(np.isfinite(w))
    s = robot.status()  # type: ignore[attr-defined]
    # no motion runs: an FR3 (and the emulator, dloctl.twin.fr3) reports a success rate of 0.0
    assert s["success_rate"] == [0.0, 0.0] and s["fault"] is None and all(t > 0 for t in s["robot_time_s"])


@pytest.mark.slow
def test_velocity_motions_move_each_end_effector_by_the_commanded_amount(robot: object) -> None:
    v = np.array([[0.03, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, -0.02, 0.015, 0.0, 0.0, 0.0]])
    start = robot.grippers()  # type: ignore[attr-defined]
    # on the wire: once franky's ramp is over, the twist libfranka sends is the commanded one (the robot
    # echoes it as O_dP_EE_c; the rod end is the hand's TCP by default, so no lever arm; bases unrotated)
    sent = [np.zeros(6), np.zeros(6)]
    for _ in range(300):
        drive(robot, v, 1)
        sent = [np.r_[robot.raw_state(i).O_dP_EE_c.linear, robot.raw_state(i).O_dP_EE_c.angular] for i in range(2)]  # type: ignore[attr-defined]
        if all(np.allclose(sent[i], v[i], atol=1e-6) for i in range(2)):
            break
    steady = robot.grippers()  # type: ignore[attr-defined]  # both arms at the commanded twist from here on
    t_steady = np.array(robot.status()["robot_time_s"])  # type: ignore[attr-defined]
    drive(robot, v, 30)
    last = robot.grippers()  # type: ignore[attr-defined]
    t_last = np.array(robot.status()["robot_time_s"])  # type: ignore[attr-defined]
    end = settle(robot)
    for i in range(2):
        assert np.allclose(sent[i], v[i], atol=1e-6), (sent[i], v[i])  # float32 on the wire
        moved = end[i].p - start[i].p
        speed = float(np.linalg.norm(v[i, :3]))
        # direction: within 10 deg of the commanded one. franky-sim resolves the twist to joint velocities
        # with a damped pseudo-inverse under a PD joint controller fighting gravity: it tracks z ~15 %
        # short or long (measured: -1.01 / +0.88 mm for -1.14 / +0.86 mm commanded, 7 deg)
        assert float(moved @ v[i, :3]) / (np.linalg.norm(moved) * speed) > math.cos(math.radians(10.0)), moved
        # amount: v x the robot time between two reads at the commanded twist (the ramps are outside it: the
        # start's at the smooth factor, the brake's faster, docs/franka.md "Stopping"); 15 % + 0.2 mm covers
        # franky-sim's tracking (above) and one state packet of timing either side
        expected = speed * (t_last[i] - t_steady[i])
        went = float(np.linalg.norm(last[i].p - steady[i].p))
        assert abs(went - expected) < 0.15 * expected + 2e-4, (went, expected)
        assert float(np.linalg.norm(end[i].p - last[i].p)) > speed * robot.watchdog_s  # type: ignore[attr-defined]  # then on for the hold, and the brake
        assert np.linalg.norm(log_so3(end[i].R @ start[i].R.T)) < 0.01  # no rotation commanded


@pytest.mark.slow
def test_a_rotation_about_the_rod_end_keeps_the_rod_end_in_place(sim: SimServer) -> None:
    # the rod end 5 cm beyond the hand's TCP: the EE must move on a circle for the rod end to stay put
    offset = [0.0, 0.0, 0.1534, 0.0, 0.0, -math.pi / 4]
    params = arm_params(sim.hosts)
    params["arms"][0]["grasp_offset"] = offset  # type: ignore[index]
    r = registry.build("robot", "franka", params, scene_context(2)[0])
    r.open()  # type: ignore[attr-defined]
    try:
        start = r.grippers()  # type: ignore[attr-defined]
        tw = np.zeros((2, 6))
        tw[0, 5] = 0.5  # 0.5 rad/s about world z at the rod end
        drive_for(r, tw, 0.15)  # robot time: past the ramp (6 rad/s^2: 0.08 s), whatever the machine's load
        end = settle(r)
        turned = float(np.linalg.norm(log_so3(end[0].R @ start[0].R.T)))
        assert turned > 0.01  # it did turn (by ~0.5 rad/s x the robot time)
        # the lever arm is 0.05 m: without the v_EE = w x (p_EE - p_G) term the rod end would move
        # 0.05 x turned (> 0.5 mm); with it, it stays within 0.1 of that
        assert np.linalg.norm(end[0].p - start[0].p) < 0.1 * 0.05 * turned + 5e-5
        assert np.linalg.norm(end[1].p - start[1].p) < 5e-5  # the other arm was commanded zero
    finally:
        r.close()  # type: ignore[attr-defined]


@pytest.mark.slow
def test_the_watchdog_stops_an_arm_when_commands_stop(robot: object) -> None:
    v = np.array([[0.02, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    drive(robot, v, 15)
    t_last = robot.status()["robot_time_s"][0]  # type: ignore[attr-defined]
    p_last = robot.grippers()[0].p  # type: ignore[attr-defined]
    end = settle(robot)  # nothing sent any more: the arm must come to rest by itself
    t_rest = robot.status()["robot_time_s"][0]  # type: ignore[attr-defined]
    # it went on for at most the hold (watchdog_s) plus the braking ramp, not further
    assert np.linalg.norm(end[0].p - p_last) < 0.02 * (robot.watchdog_s + 0.05)  # type: ignore[attr-defined]
    assert t_rest - t_last < 2.0  # and it did rest (settle() requires it; bound the robot time it took)


@pytest.mark.slow
def test_stop_is_a_safe_stop_and_idempotent(robot: object) -> None:
    v = np.array([[0.02, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.02, 0.0, 0.0, 0.0, 0.0]])
    drive(robot, v, 10)
    robot.stop()  # type: ignore[attr-defined]
    robot.stop()  # type: ignore[attr-defined]
    rest = settle(robot)
    drive(robot, v, 10)  # after a stop, commands move nothing
    after = settle(robot)
    assert all(np.linalg.norm(a.p - b.p) < 1e-6 for a, b in zip(rest, after, strict=True))
    assert robot.fault is None  # type: ignore[attr-defined]  # a stop is not a fault


@pytest.mark.slow
def test_a_reflex_on_one_arm_stops_both_and_names_the_error_until_recovered(sim: SimServer, robot: object) -> None:
    v = np.array([[0.02, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.02, 0.0, 0.0, 0.0, 0.0]])
    drive(robot, v, 5)
    sim.send(f"reflex 1 {REFLEX}")  # arm 1 reports a reflex on the wire, as a robot does
    with pytest.raises(HardwareError, match=rf"^robot franka: arm 1 \(.*holds sL\): reflex: {REFLEX}; both arms stopped") as err:
        drive(robot, v, 200)
    assert "\n" not in str(err.value)
    rest = settle(robot)  # arm 0 was stopped too (grippers() still reads after a fault)
    with pytest.raises(HardwareError, match=REFLEX):  # never restarted by itself
        robot.command(v, 0.01)  # type: ignore[attr-defined]
    assert settle(robot)[0].p == pytest.approx(rest[0].p, abs=1e-6)
    assert not robot.raw_state(0).robot_mode.name.endswith("Move")  # type: ignore[attr-defined]  # arm 0 is not in a motion
    lines = robot.recover()  # type: ignore[attr-defined]  # the operator's explicit recovery
    assert lines[1].startswith("arm 1") and "recovered from " + REFLEX in lines[1], lines
    assert robot.fault is None, lines  # type: ignore[attr-defined]
    start = robot.grippers()  # type: ignore[attr-defined]
    drive(robot, v, 10)  # moves again after recovery
    assert np.linalg.norm(settle(robot)[1].p - start[1].p) > 1e-4


def drive_for(robot: object, twists: np.ndarray, robot_s: float, timeout_s: float = 30.0) -> list[tuple[float, float, str]]:
    """drive() until ``robot_s`` of arm 0's robot time has passed; returns (robot time, success rate, robot
    mode) of arm 0 as read in each cycle (before its command)."""
    seen = []
    t0 = robot.status()["robot_time_s"][0]  # type: ignore[attr-defined]
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        drive(robot, twists, 1)
        t = robot.status()["robot_time_s"][0]  # type: ignore[attr-defined]
        seen.append((t, robot.status()["success_rate"][0], robot.raw_state(0).robot_mode.name))  # type: ignore[attr-defined]
        if t - t0 >= robot_s:
            return seen
    raise AssertionError(f"robot time did not advance {robot_s} s within {timeout_s} s")


def test_hold_until_rest_ends_both_motions_and_the_next_command_starts_a_motion_of_its_own(robot: object) -> None:
    """contracts.RestingRobot: the loop's hold before an estimator's fresh search. Both arms' motions end
    (robot mode Idle, franky no longer in control) before it returns, so the long search that follows has
    no motion running on the last command; the next command starts a new motion, whose success-rate
    window starts afresh (no stop for its ramp from 0.0, read in the cycle after a 0.3 s gap)."""
    v = np.zeros((2, 6))
    v[0, 0] = 0.01
    v[1, 5] = 0.05
    drive(robot, v, 30)
    assert all(robot.raw_state(i).robot_mode.name == "Move" for i in range(2))  # type: ignore[attr-defined]
    assert robot.hold_until_rest(1.0) is True  # type: ignore[attr-defined]
    assert [robot.raw_state(i).robot_mode.name for i in range(2)] == ["Idle", "Idle"]  # type: ignore[attr-defined]
    assert not any(a.robot.is_in_control for a in robot._arms)  # type: ignore[attr-defined]
    at_rest = robot.grippers()  # type: ignore[attr-defined]
    time.sleep(0.3)  # the search: nothing sent, nothing moves
    assert max(float(np.linalg.norm(a.p - b.p)) for a, b in zip(at_rest, robot.grippers(), strict=True)) < 1e-6  # type: ignore[attr-defined]
    seen = drive_for(robot, v * 0.1, 0.25)
    assert robot.fault is None, robot.status()  # type: ignore[attr-defined]
    moving = [r for _, r, mode in seen if mode == "Move"]
    assert min(moving) < 0.8 and max(moving) >= 0.95, moving  # a new window, from 0.0 up: judged only once full


def test_a_motion_start_is_not_a_low_success_rate(robot: object) -> None:
    """In a motion's first states an FR3 reports control_command_success_rate from 0.0 up (the share of the
    last 100 commands, none before the motion): the plugin judges it only once the motion has run 100 ticks.
    Before that fix every start from rest stopped both arms here (0.01-0.02 below 0.8)."""
    v = np.zeros((2, 6))
    v[:, 0] = 0.01
    for start in range(3):  # three starts from rest
        seen = drive_for(robot, v, 0.25)
        # no stop, and no warning from the start-up ramp (its rates are below 0.8): a warning that does come
        # names a full window's rate, which a machine busy with parallel tests can take below 0.95 (libfranka
        # measures the commands that really arrived in time)
        warnings = robot.status()["warnings"]  # type: ignore[attr-defined]
        assert robot.fault is None, (start, robot.status())  # type: ignore[attr-defined]
        rates = [float(w.split("control_command_success_rate ")[1].split()[0]) for w in warnings]
        assert all(r >= 0.8 for r in rates), (start, warnings)
        moving = [(t, r) for t, r, mode in seen if mode == "Move"]
        t_first = moving[0][0]
        # the start-up ramp was on the wire (the test could fail), then the full window, near 1.0
        assert min(r for _, r in moving) < 0.8, moving[:5]
        late = [r for t, r in moving if t - t_first >= 0.1 + 0.01]
        assert late and min(late) >= 0.8, moving
        settle(robot)  # commands stop: the watchdog ends the motion and the arm rests (the next one starts anew)
        s = robot.raw_state(0)  # type: ignore[attr-defined]
        assert s.robot_mode.name == "Idle"
        # at rest the commanded motion is the last command's, zero, as an FR3 reports it (dloctl.twin.fr3
        # RobotSide.idle_command): franky starts the next motion's planner from these fields
        commanded = [s.O_dP_EE_c.linear, s.O_dP_EE_c.angular, s.O_ddP_EE_c.linear, s.O_ddP_EE_c.angular, s.delbow_c, s.ddelbow_c]
        assert all(np.all(np.asarray(v, dtype=float) == 0.0) for v in commanded), commanded


@pytest.mark.slow
def test_a_success_rate_below_the_thresholds_warns_then_stops(sim: SimServer, robot: object) -> None:
    v = np.zeros((2, 6))
    v[:, 0] = 0.01
    # arm 1 reports 1.0 throughout: the test is about arm 0's injected rate, and arm 1's own (the share of the
    # last 100 ticks its commands arrived in) can fall below 0.8 on a machine busy with parallel tests
    sim.send("rate 0 1.0")  # arm 0 too until the injected fall: its own rate may dip below 0.95 on a busy host
    sim.send("rate 1 1.0")
    try:
        drive_for(robot, v, 0.12)  # past the robot's 100-tick window (before it, the rate is not judged)
        # the injected rate jumps (a real one falls by at most 0.01 a tick): the plugin takes a fall that fast for
        # a new motion's window (FrankaRobot._read) and judges it once that window is full again
        sim.send("rate 0 0.9")
        sim.send("rate 1 0.93")
        drive_for(robot, v, 0.25)
        warned = robot.status()["warnings"]  # type: ignore[attr-defined]
        assert any("arm 0" in w and "0.900" in w for w in warned) and any("arm 1" in w and "0.930" in w for w in warned), warned
        # one line per arm for a rate that stays low, not one per cycle (two arms' lines alternating passed the
        # old check against the last line: ~25 lines here, and a trial on a loaded host logged two a cycle
        # until a pipe nobody read filled and blocked its loop)
        assert len(warned) == 2, warned
        assert robot.fault is None  # type: ignore[attr-defined]
        sim.send("rate 0 0.5")
        with pytest.raises(HardwareError, match=r"arm 0 .*control_command_success_rate 0\.500 below 0\.8"):
            drive_for(robot, v, 0.3)
    finally:
        sim.send("rate 0 off")
        sim.send("rate 1 off")


@pytest.mark.slow
def test_a_server_that_disappears_mid_motion_is_a_hardware_error_naming_the_arm() -> None:
    server = start_sim(2)
    try:
        r = build(server.hosts)
        r.open()  # type: ignore[attr-defined]
        v = np.zeros((2, 6))
        v[:, 0] = 0.02
        drive(r, v, 5)
        server.vanish()
        with pytest.raises(HardwareError, match=r"^robot franka: arm [01] \(127\.[0-9.]+, holds s[0L]\): .*both arms stopped") as err:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                drive(r, v, 1)
        assert "\n" not in str(err.value)
        r.stop()  # type: ignore[attr-defined]  # still safe to call
        r.close()  # type: ignore[attr-defined]
    finally:
        server.close()


def test_a_wrong_host_is_one_line_naming_the_arm() -> None:
    hosts = free_loopback_hosts(2)  # nothing listens there
    r = build(hosts)
    with pytest.raises(HardwareError, match=rf"^robot franka: arm 0 \({hosts[0]}, holds s0\): cannot connect .*no other client is connected$"):
        r.open()  # type: ignore[attr-defined]


@pytest.mark.slow
def test_a_version_mismatch_is_one_line_before_anything_moves() -> None:
    server = start_sim(2)
    try:
        server.send("version 9")
        r = build(server.hosts)
        with pytest.raises(HardwareError, match=r"^robot franka: arm 0 .*version does not match.*docs/franka\.md\)$"):
            r.open()  # type: ignore[attr-defined]
    finally:
        server.close()


def test_the_plugin_is_conformant_against_the_real_protocol(sim: SimServer) -> None:
    assert conformance.check_plugin("robot", "franka", params=arm_params(sim.hosts), arms=2, open_device=True) == []


@pytest.mark.slow
def test_a_closed_loop_at_100_hz_brings_both_rod_ends_to_their_targets(robot: object) -> None:
    """Eq. (3)'s proportional law on the plugin alone, paced at 100 Hz until 0.4 s of the robot's time
    has passed (~2 s of wall time with franky-sim at ~20 % of real time)."""
    start = robot.grippers()  # type: ignore[attr-defined]
    targets = [start[0].p + [0.004, 0.0, -0.003], start[1].p + [0.0, -0.005, 0.002]]
    gain, vmax, dt = 20.0, 0.05, 0.01
    errors = []
    t0_robot = robot.status()["robot_time_s"][0]  # type: ignore[attr-defined]
    deadline = time.monotonic() + 20.0
    while robot.status()["robot_time_s"][0] - t0_robot < 0.4 and time.monotonic() < deadline:  # type: ignore[attr-defined]
        t0 = time.perf_counter()
        g = robot.grippers()  # type: ignore[attr-defined]
        e = np.array([t - p.p for t, p in zip(targets, g, strict=True)])
        errors.append(float(np.linalg.norm(e, axis=1).max()))
        v = gain * e
        v *= np.minimum(1.0, vmax / np.maximum(np.linalg.norm(v, axis=1), 1e-12))[:, None]
        robot.command(np.hstack([v, np.zeros((2, 3))]), dt)  # type: ignore[attr-defined]
        time.sleep(max(0.0, dt - (time.perf_counter() - t0)))
    robot.stop()  # type: ignore[attr-defined]
    # 5.4 mm to go at first; the law's time constant is 1/gain = 0.05 s of robot time, the speed limit
    # covers 5 mm in 0.1 s: after 0.4 s the error is far below 0.5 mm (plus franky-sim's tracking)
    assert errors[0] > 4e-3 and errors[-1] < 5e-4, errors[::10]
