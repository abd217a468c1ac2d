"""What a real FR3 does on its side of libfranka's protocol that franky-sim 1.0.4 does not: the
success rate of the commands it receives, and the joint limits it enforces on a running motion.

franky-sim reports ``control_command_success_rate`` 1.0 in every state and accepts any command. A real
FR3 reports the share of the last 100 control ticks in which a command arrived (0.0 while no motion runs,
so 0.0 in the first state of every motion, rising by 0.01 per tick), and aborts a motion whose commanded
joint trajectory leaves its limits, with a reflex named by the interface and the derivative
(libfranka's ``franka::Errors``). :class:`RobotSide` adds both to one franky-sim ``FrankaRobotServer``;
the twin (:mod:`dloctl.twin.arms`) and the plugin's tests (``tests/franky_sim_support.py``) install it
on every arm, so the client — franky / libfranka, the ``franka`` plugin — is tested against the robot's
behaviour, not franky-sim's.

The limits (:data:`FR3`) are Franka's for the FR3, from libfranka's ``include/franka/rate_limiting.h``
(2023, "Franka Robotics GmbH"; the FR3 values: jerk 5000 rad/s³ and acceleration 10 rad/s² on every
joint, the position-dependent velocity limits of ``computeUpperLimitsJointVelocity``) and the FR3's
joint position range (Franka's "Limits for Franka Research 3" table, docs/franka.md). They are this
module's own copy on purpose: the robot's limits are not the plugin's, and a test compares the two.

How the commanded joint trajectory is judged: franky-sim resolves a Cartesian velocity command to joint
velocities dq_c (its damped pseudo-inverse) every tick; the robot's check differentiates dq_c over the
1 ms tick (acceleration, jerk) and integrates it (position). A tick without a new command is
extrapolated at constant acceleration, as the FCI does for a lost packet (libfranka's rate_limiting.h,
``kTolNumberPacketsLost``: "When a packet is lost, FCI assumes a constant acceleration model. For FR3
there are no expected package loses. Therefore this number is set to 0."), so a late client is not
mistaken for a discontinuity. Which acceleration is this emulator's choice (the header does not say): the
client's own, between its last two received commands; a loaded host loses packets a real-time one would not.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["FR3", "Fr3Limits", "RobotSide", "SUCCESS_WINDOW_TICKS", "velocity_limits"]

SUCCESS_WINDOW_TICKS = 100  # libfranka RobotState::control_command_success_rate: "last 100 control commands"
LATE_TICKS = 3  # a command this many ticks late still counts in the emulated success rate (host scheduling)
TICK_S = 0.001


@dataclass(frozen=True)
class Fr3Limits:
    """The FR3's joint limits (7 joints): position [rad], the velocity caps [rad/s] (the position-
    dependent limits never exceed them), acceleration [rad/s^2], jerk [rad/s^3]."""

    q_min: tuple[float, ...] = (-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159)
    q_max: tuple[float, ...] = (2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159)
    dq_max: tuple[float, ...] = (2.62, 2.62, 2.62, 2.62, 5.26, 4.18, 5.26)
    ddq_max: tuple[float, ...] = (10.0,) * 7
    dddq_max: tuple[float, ...] = (5000.0,) * 7


FR3 = Fr3Limits()

# libfranka's computeUpperLimitsJointVelocity / computeLowerLimitsJointVelocity (FR3): per joint,
# dq_max(q) = min(cap, max(0, -offset + sqrt(gain (q_end - q)))) towards each end of the range
_VEL_GAIN = np.array([12.0, 5.17, 7.0, 8.0, 34.0, 11.0, 34.0])
_VEL_OFFSET = np.array([0.30, 0.20, 0.20, 0.30, 0.35, 0.35, 0.35])
_VEL_UPPER_END = np.array([2.75010, 1.79180, 2.90650, -0.1458, 2.81010, 4.52050, 3.01960])
_VEL_LOWER_END = np.array([-2.750100, -1.791800, -2.906500, -3.048100, -2.810100, 0.54092, -3.019600])


HISTORY_TICKS = 30  # judged ticks kept to explain a violation
GAP_SETTLE_TICKS = 3  # received ticks after a lost packet judged on the client's own acceleration, jerks not judged


def velocity_limits(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) joint velocity limits [rad/s] at joint positions q (7,): zero towards a joint's
    end of range, so the joint can still brake before it (libfranka, FR3)."""
    cap = np.asarray(FR3.dq_max)
    upper = np.minimum(cap, np.maximum(0.0, -_VEL_OFFSET + np.sqrt(np.maximum(0.0, _VEL_GAIN * (_VEL_UPPER_END - q)))))
    lower = np.maximum(-cap, np.minimum(0.0, _VEL_OFFSET - np.sqrt(np.maximum(0.0, _VEL_GAIN * (q - _VEL_LOWER_END)))))
    return lower, upper


# the reflex per violated quantity, for a motion commanded through the Cartesian interfaces (libfranka's
# names: a velocity discontinuity is an acceleration above the limit, an acceleration discontinuity a jerk)
REFLEX_CARTESIAN = {"position": "cartesian_motion_generator_joint_position_limits_violation",
                    "velocity": "cartesian_motion_generator_joint_velocity_limits_violation",
                    "acceleration": "cartesian_motion_generator_joint_velocity_discontinuity",
                    "jerk": "cartesian_motion_generator_joint_acceleration_discontinuity"}
REFLEX_JOINT = {"position": "joint_motion_generator_position_limits_violation",
                "velocity": "joint_motion_generator_velocity_limits_violation",
                "acceleration": "joint_motion_generator_velocity_discontinuity",
                "jerk": "joint_motion_generator_acceleration_discontinuity"}


class RobotSide:
    """The FR3's success rate and joint-limit reflexes on one franky-sim server ``rs`` (its robot
    ``rs.robot``). :meth:`tick` runs once per 1 ms tick in the server's thread, after the tick's commands
    were processed (a franky-sim pre-step callback). ``on_reflex(name)`` is called once, in that thread,
    when the commanded trajectory leaves a limit; it must put the reflex on the wire and abort the motion.
    :attr:`violations` records each as (tick, reflex name, joint index, value, limit)."""

    def __init__(self, rs: Any, on_reflex: Callable[[str], None], enforce_limits: bool = True) -> None:
        self.rs = rs
        self.on_reflex = on_reflex
        self.enforce_limits = enforce_limits
        self.success_rate = 0.0
        self.violations: list[tuple[int, str, int, float, float]] = []
        self.peak = {"velocity": 0.0, "acceleration": 0.0, "jerk": 0.0}  # largest share of a limit seen (diagnostics)
        self._received = False
        self._window: deque[bool] = deque(maxlen=SUCCESS_WINDOW_TICKS)
        self._window_started, self._since = False, 0
        self._motion = 0
        self._dq_c: np.ndarray | None = None  # the joint velocities the robot was commanded this tick
        self._ticks = 0
        # the last HISTORY_TICKS judged ticks (tick, received, dq_c, lower, upper): what led to a violation
        self._history: deque[tuple[int, bool, np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=HISTORY_TICKS)
        self.context = ""  # the history of the joint behind the latest violation (:meth:`explain`)
        self._reset_trajectory()
        original_udp = rs._handle_udp_command
        robot = rs.robot
        original_velocity = robot.joint_velocity_control

        def udp(data: bytes) -> None:
            self._received = True
            original_udp(data)

        def velocity(target_dq: Any, has_new_command: bool = True) -> None:
            self._dq_c = np.array(target_dq, dtype=float)
            original_velocity(target_dq, has_new_command=has_new_command)

        rs._handle_udp_command = udp
        robot.joint_velocity_control = velocity

    def _reset_trajectory(self) -> None:
        self._gap = 0
        self._v: np.ndarray | None = None
        self._a = np.zeros(7)
        self._q = np.zeros(7)
        # the client's own trajectory: its last received command, the tick it came, and the acceleration
        # between its last two received commands (what a lost packet is extrapolated with)
        self._v_rx = np.zeros(7)
        self._rx_tick = 0
        self._a_rx = np.zeros(7)
        self._any_rx = False  # a command of this motion has arrived (before the first, the arm is at rest)

    def tick(self) -> None:
        """Advance one tick: the success-rate window, then the limit check of this tick's command."""
        self._ticks += 1
        motion = int(self.rs.current_motion_id)
        if motion != self._motion:  # a new motion (or none): the FCI's window and trajectory start afresh
            self._motion = motion
            self._window.clear()
            self._window_started, self._since = False, 0
            self._reset_trajectory()
        received, self._received = self._received, False
        dq_c, self._dq_c = self._dq_c, None
        if not motion:
            self.success_rate = 0.0
            return
        # a command up to LATE_TICKS ticks late counts as received: this emulator and the client share a
        # loaded, non-real-time host, whose scheduling (not the client's) leaves ticks without a command
        self._since = 0 if received else self._since + 1
        self._window.append(received or (self._window_started and self._since <= LATE_TICKS))
        self._window_started = self._window_started or received
        self.success_rate = sum(self._window) / SUCCESS_WINDOW_TICKS
        if dq_c is not None:
            self._check(dq_c, received)

    def _check(self, dq_c: np.ndarray, received: bool) -> None:
        mode = getattr(self.rs, "_FrankaRobotServer__control_mode", None)  # franky-sim's (private) ControlMode of the motion
        names = REFLEX_CARTESIAN if str(getattr(mode, "value", "")).startswith("cartesian") else REFLEX_JOINT
        if self._v is None:  # the motion's first tick: it starts from rest where the arm is
            self._q = np.asarray(self.rs.robot.inner_state.q, dtype=float).copy()
            v_prev, a_prev = np.zeros(7), np.zeros(7)
        else:
            v_prev, a_prev = self._v, self._a
        if not received and not self._any_rx:
            # before the motion's first command (franky-sim ticks the motion meanwhile) the arm is at rest:
            # no gap, so the first command is judged from rest like every other
            dq_c, self._rx_tick = np.zeros(7), self._ticks
        elif not received:
            # a lost packet, extrapolated at constant acceleration (the FCI's model, libfranka
            # rate_limiting.h); the acceleration is this emulator's choice: the client's own, between its
            # last two received commands (the difference between an extrapolated tick and the command after
            # it, extrapolated over a second gap, ran away: 0.3 rad/s a tick, a false velocity reflex)
            dq_c = v_prev + self._a_rx * TICK_S
            self._gap = GAP_SETTLE_TICKS
        else:
            self._a_rx = (dq_c - self._v_rx) / ((self._ticks - self._rx_tick) * TICK_S)
            self._v_rx, self._rx_tick, self._any_rx = dq_c, self._ticks, True
        a = (dq_c - v_prev) / TICK_S
        j = (a - a_prev) / TICK_S
        skip = self._gap > 0
        if received and self._gap:
            self._gap -= 1
            # the client's own acceleration is judged in the settle window too: its received commands
            # differenced over the ticks between them (a step right after a gap is a discontinuity)
            a = self._a_rx
        # Across a lost packet the host's own scheduling (this emulator runs on a loaded, non-real-time
        # machine: a tick without a command, then the client's next one) reads as a discontinuity a
        # real-time client never sends: for GAP_SETTLE_TICKS received ticks after one, the acceleration
        # judged is the client's own (received to received) and jerks are not judged (positions and
        # velocities always are); the differences go on meanwhile, so the check resumes on a consistent
        # trajectory.
        q = self._q + dq_c * TICK_S
        lower, upper = velocity_limits(q)
        tests = (("position", np.maximum(np.asarray(FR3.q_min) - q, q - np.asarray(FR3.q_max)), q),
                 ("velocity", np.maximum(dq_c - upper, lower - dq_c), dq_c),
                 ("acceleration", np.abs(a) - np.asarray(FR3.ddq_max) - (np.inf if skip and not received else 0.0), a),
                 ("jerk", np.abs(j) - np.asarray(FR3.dddq_max) - (np.inf if skip else 0.0), j))
        self.peak["velocity"] = max(self.peak["velocity"], float(np.max(np.abs(dq_c) / np.maximum(np.maximum(upper, -lower), 1e-9))))
        if not skip:
            self.peak["acceleration"] = max(self.peak["acceleration"], float(np.max(np.abs(a) / np.asarray(FR3.ddq_max))))
            self.peak["jerk"] = max(self.peak["jerk"], float(np.max(np.abs(j) / np.asarray(FR3.dddq_max))))
        self._v, self._a, self._q = dq_c, a, q
        self._history.append((self._ticks, received, dq_c, lower, upper))
        for kind, excess, value in tests:
            bad = np.flatnonzero(excess > 0.0)
            if bad.size:
                k = int(bad[np.argmax(excess[bad])])
                limit = {"position": FR3.q_max[k] if value[k] > 0 else FR3.q_min[k], "velocity": upper[k] if value[k] > 0 else lower[k],
                         "acceleration": FR3.ddq_max[k], "jerk": FR3.dddq_max[k]}[kind]
                self.violations.append((self._ticks, names[kind], k, float(value[k]), float(limit)))
                self.context = self.explain(k)
                if self.enforce_limits:
                    self._reset_trajectory()
                    self.on_reflex(names[kind])
                return

    def idle_command(self) -> dict[str, tuple[float, ...]]:
        """The state fields that hold the *commanded* motion, as an FR3 reports them while no motion runs:
        the last command's, i.e. zero once a motion has ended at rest (libfranka RobotState ``O_dP_EE_c``,
        ``O_ddP_EE_c``, ``delbow_c``, ``ddelbow_c``: "last commanded"). franky-sim 1.0.4 reports there,
        between motions, the desired velocity its joint controller holds and that velocity's
        finite-difference derivative, and for the elbow the finite-difference derivative of joint 3's
        measured velocity (as its velocity) and that velocity (as its acceleration): a creeping arm's noise,
        from which franky starts the next motion's planner (franky ``CartesianVelocityWaypointMotion``
        takes a motion's initial velocity and acceleration, elbow included, from these fields when no
        motion runs), and which made it fail now and then (ruckig -110/-111) on a calibration pose move. Zero also in a motion's
        states before its first command arrived (franky reads the first of those); empty from then on."""
        if int(self.rs.current_motion_id) and self._window_started:
            return {}
        return {"O_dP_EE_c": (0.0,) * 6, "O_ddP_EE_c": (0.0,) * 6, "delbow_c": (0.0, 0.0), "ddelbow_c": (0.0, 0.0)}

    def commanded_joints(self) -> dict[str, tuple[float, ...]]:
        """``q_d`` as an FR3 reports it in a motion: the commanded joint trajectory this emulator judges the
        limits on (the commanded velocities integrated since the motion's first tick), not franky-sim's
        (which reports the measured joints there, so a client could not see an arm lagging its command).
        Empty outside a motion's judged ticks (franky-sim's own then)."""
        if self._v is None:
            return {}
        return {"q_d": tuple(float(v) for v in self._q)}

    def explain(self, k: int) -> str:
        """Joint k (0-6) over the last judged ticks: per tick whether a command arrived (R) or the FCI
        extrapolated (x), and the commanded velocity against its limits [rad/s]."""
        rows = list(self._history)
        flags = "".join("R" if r else "x" for _, r, _, _, _ in rows)
        dq = " ".join(f"{d[k]:+.3f}" for _, _, d, _, _ in rows[-10:])
        _, _, _, lo, up = rows[-1]
        return f"joint {k + 1}, ticks {rows[0][0]}-{rows[-1][0]}: {flags}; dq_c of the last 10 {dq} (limits {lo[k]:+.3f} / {up[k]:+.3f})"

    def describe(self) -> str:
        """The violations so far, one per line (joint numbers 1-7, as Franka counts them)."""
        return "; ".join(f"tick {t}: {n} (joint {k + 1}: {v:.4g} vs {lim:.4g})" for t, n, k, v, lim in self.violations) or "none"
