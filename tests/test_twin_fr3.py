"""dloctl.twin.fr3.RobotSide's judgement of a commanded joint trajectory, tick by tick, on a stand-in for
the one franky-sim server it wraps (its two hooks and the fields it reads). The end-to-end evidence —
franky / libfranka against the emulated FR3 — is tests/test_fr3_limits.py; this pins the emulator's own
rules where a loaded host makes them matter: lost packets."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from dloctl.twin import fr3

MID_Q = np.array([0.0, 0.0, 0.0, -1.5, 0.0, 2.5, 0.0])  # mid-range: the velocity caps are the limits


def _server() -> SimpleNamespace:
    robot = SimpleNamespace(inner_state=SimpleNamespace(q=MID_Q.copy()), joint_velocity_control=lambda dq, has_new_command=True: None)
    # franky-sim's private ControlMode of the motion, read by its mangled name
    return SimpleNamespace(robot=robot, current_motion_id=1, _handle_udp_command=lambda data: None,
                           _FrankaRobotServer__control_mode=SimpleNamespace(value="cartesian_velocity"))


def ramp(v_end: float, ticks: int) -> np.ndarray:
    """Joint velocities [rad/s] per tick: from rest to ``v_end`` at 8 rad/s^2 (the limit is 10), the
    acceleration itself ramped in 4 ticks (jerk 2000 rad/s^3, the limit 5000), then held."""
    up = [2.0, 4.0, 6.0]
    n_full = int(round((v_end / fr3.TICK_S - 2 * sum(up)) / 8.0))
    a = np.array([*up, *[8.0] * n_full, *up[::-1]])
    v = np.cumsum(a) * fr3.TICK_S
    return np.concatenate([v, np.full(max(0, ticks - len(v)), v[-1])])


def _replay(v: np.ndarray, lost: frozenset[int] | set[int] = frozenset(), before: int = 0) -> tuple[fr3.RobotSide, list[str]]:
    """Joint 5's commanded velocities ``v`` [rad/s], one per tick, through a RobotSide, up to its first
    reflex; the client's command does not arrive on the ``lost`` ticks (the server then re-applies its last
    target, as franky-sim does), and ``before`` ticks without a command come first (franky-sim ticks a
    motion before its first command arrives). Returns the side and the reflexes it raised."""
    rs = _server()
    reflexes: list[str] = []
    side = fr3.RobotSide(rs, reflexes.append)
    for _ in range(before):
        rs.robot.joint_velocity_control(np.zeros(7), has_new_command=False)
        side.tick()
    target = np.zeros(7)
    for t, vt in enumerate(v):
        if t not in lost:
            target = np.zeros(7)
            target[4] = vt
            rs._handle_udp_command(b"")
            rs.robot.joint_velocity_control(target)
        else:
            rs.robot.joint_velocity_control(target, has_new_command=False)
        side.tick()
        if reflexes:
            break
    return side, reflexes


def test_a_smooth_trajectory_with_every_packet_is_within_the_limits() -> None:
    side, reflexes = _replay(ramp(1.6, 400))  # to 1.6 rad/s in 0.2 s (its cap 5.26), then held
    assert reflexes == [] and side.violations == []
    assert 0.79 < side.peak["acceleration"] < 0.81  # 8 of 10 rad/s^2: the check did see the ramp


def test_lost_packets_around_the_ramps_end_are_extrapolated_with_the_clients_acceleration() -> None:
    """Five lost ticks across the end of the ramp (the client's acceleration drops from 8 to 0 unseen), then
    runs of five lost ticks with one received between them, as a loaded host loses them. Before: the robot
    side extrapolated with the jump from an extrapolated tick back to the client's command (-40 rad/s^2,
    then +200, -1000, ...) and raised cartesian_motion_generator_joint_velocity_limits_violation on a
    trajectory that never left 1.6 rad/s — the seed-6 bi-arm twin trial's reflex in full-suite runs
    (joint 5 at -6.47 rad/s against 5.26, its command +1.75 a tick before)."""
    lost = set(range(198, 203))
    for start in range(204, 260, 6):
        lost |= set(range(start, start + 5))
    side, reflexes = _replay(ramp(1.6, 400), lost)
    assert reflexes == [] and side.violations == [], side.describe()
    assert side.peak["velocity"] < 1.7 / 5.26  # the extrapolation stayed near the client's 1.6 rad/s


def test_a_command_beyond_the_velocity_limit_is_still_a_reflex() -> None:
    """The judgement still bites: the same ramp to 6 rad/s passes joint 5's 5.26 rad/s."""
    side, reflexes = _replay(ramp(6.0, 800))
    assert reflexes == ["cartesian_motion_generator_joint_velocity_limits_violation"]
    tick, name, k, value, limit = side.violations[0]
    assert k == 4 and value > 5.26 >= limit and "joint 5" in side.context


def _step_after(lost: set[int], step_at: int) -> list[str]:
    """The reflexes for the 1.6 rad/s ramp with a step of +0.5 rad/s (500 rad/s^2 in one tick) in the
    client's own commands from tick ``step_at`` on."""
    return _replay(ramp(1.6, 400) + np.where(np.arange(400) >= step_at, 0.5, 0.0), lost)[1]


def test_a_step_in_the_clients_commands_right_after_a_lost_packet_is_still_a_discontinuity() -> None:
    """A real FR3 refuses a client whose commands jump, lost packets or not: right after a gap the client's
    own received-to-received acceleration is judged (before, nothing was for three ticks; the review's
    case: +0.5 rad/s one tick after a lost packet passed)."""
    assert _step_after(set(), 100) == ["cartesian_motion_generator_joint_velocity_discontinuity"]
    assert _step_after({99}, 100) == ["cartesian_motion_generator_joint_velocity_discontinuity"]
    assert _step_after({99, 101, 102, 103, 104, 105}, 100) == ["cartesian_motion_generator_joint_velocity_discontinuity"]


def test_the_first_command_of_a_motion_is_judged_from_rest() -> None:
    """franky-sim ticks a motion before its first command arrives: those ticks are not lost packets (the arm
    is at rest), so the first commands are judged like the others — a jump to 0.05 rad/s (50 rad/s^2) is
    refused, the smooth ramp is not."""
    assert _replay(ramp(1.6, 400), before=5)[1] == []
    reflexes = _replay(np.array([0.05]), before=5)[1]
    assert reflexes and reflexes[0].startswith("cartesian_motion_generator_joint_")
