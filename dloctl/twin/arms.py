"""The twin's Franka arms: franky-sim's FR3 servers (MuJoCo physics, the robot side of libfranka's
protocol) in this process, one loopback address per arm, with the cable's wrench and faults on the wire.

franky-sim has no API for either, so both go where a real robot puts them: into the state packet each
arm sends every tick (``O_F_ext_hat_K``, the error flags, robot mode Reflex, the success rate) and the
Move command's answer (``kReflexAborted``). Each arm also behaves as an FR3 where franky-sim does not
(:mod:`dloctl.twin.fr3`): its success rate is the share of the last 100 ticks with a command (0.0 at a
motion's start), and a commanded joint trajectory outside the FR3's limits is a reflex on the wire. The client (franky/libfranka, the ``franka`` plugin) is
unmodified. franky-sim 1.0.4's ``FrankaRobotServer._get_state_bytes`` and ``robot_state`` are the
hooks used (private in franky-sim; pinned by the ``franka`` extra).

Time: every tick is 1 ms of robot time; :attr:`SimArms.ticks` counts them. ``on_tick(arms)`` runs in
the server's loop thread before each physics step (the cable's quasi-static step hangs there).
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from dloctl.errors import HardwareError
from dloctl.twin.fr3 import RobotSide

__all__ = ["SimArms", "ERROR_NAMES", "SCENE_SPACING_M"]

SCENE_SPACING_M = 1.5  # the arms' bases in the MuJoCo scene, along its y axis: far apart, they never touch

# libfranka's franka::Errors in wire order, for the reflex fault: the robot's error array is indexed by
# research_interface::robot::Error (libfranka's include/research_interface/robot/error.h), which is not
# errors.h's declaration order from index 23 on (an earlier copy here followed errors.h: libfranka 0.21.2
# then read the joint-limit reflexes as other names, e.g. index 26 as power_limit_violation). The last four
# are libfranka 0.21's additions after the enum's 37; their order is not checked against a robot.
ERROR_NAMES = (
    "joint_position_limits_violation", "cartesian_position_limits_violation", "self_collision_avoidance_violation",
    "joint_velocity_violation", "cartesian_velocity_violation", "force_control_safety_violation", "joint_reflex",
    "cartesian_reflex", "max_goal_pose_deviation_violation", "max_path_pose_deviation_violation",
    "cartesian_velocity_profile_safety_violation", "joint_position_motion_generator_start_pose_invalid",
    "joint_motion_generator_position_limits_violation", "joint_motion_generator_velocity_limits_violation",
    "joint_motion_generator_velocity_discontinuity", "joint_motion_generator_acceleration_discontinuity",
    "cartesian_position_motion_generator_start_pose_invalid", "cartesian_motion_generator_elbow_limit_violation",
    "cartesian_motion_generator_velocity_limits_violation", "cartesian_motion_generator_velocity_discontinuity",
    "cartesian_motion_generator_acceleration_discontinuity", "cartesian_motion_generator_elbow_sign_inconsistent",
    "cartesian_motion_generator_start_elbow_invalid", "force_controller_desired_force_tolerance_violation",
    "start_elbow_sign_inconsistent", "communication_constraints_violation", "power_limit_violation",
    "cartesian_motion_generator_joint_position_limits_violation", "cartesian_motion_generator_joint_velocity_limits_violation",
    "cartesian_motion_generator_joint_velocity_discontinuity", "cartesian_motion_generator_joint_acceleration_discontinuity",
    "cartesian_position_motion_generator_invalid_frame", "controller_torque_discontinuity",
    "joint_p2p_insufficient_torque_for_planning", "tau_j_range_violation", "instability_detected",
    "joint_move_in_wrong_direction", "cartesian_spline_motion_generator_violation",
    "joint_via_motion_generator_planning_joint_limit_violation", "base_acceleration_initialization_timeout",
    "base_acceleration_invalid_reading",
)


class SimArms:
    """franky-sim arms on ``hosts`` starting at joint positions ``initial_q`` (one (7,) per arm).

    ``on_tick(self)`` is called in the server's thread before every physics step. :meth:`ee_pose`
    gives arm i's O_T_EE now (call it from ``on_tick`` or hold :attr:`lock`). :meth:`set_wrench` sets
    the O_F_ext_hat_K arm i reports (force [N], moment [N m] at K, base frame)."""

    def __init__(self, hosts: list[str], initial_q: list[np.ndarray], on_tick: Callable[[SimArms], None] | None = None) -> None:
        self.hosts = list(hosts)
        self.initial_q = [np.asarray(q, dtype=float) for q in initial_q]
        self.on_tick = on_tick
        self.ticks = 0
        self.lock = threading.Lock()  # held by the server thread through a tick
        self.tick_error: str | None = None
        self._wrench_wire: list[tuple[float, ...]] = [(0.0,) * 6 for _ in hosts]
        self._faults: list[dict[str, Any]] = [{} for _ in hosts]
        self._pending: list[tuple[Callable[[], None], threading.Event]] = []
        self._sim: Any = None
        self._server: Any = None
        self.robots: list[Any] = []
        self.sides: list[RobotSide] = []  # each arm's FR3 behaviour: success rate, joint-limit reflexes (dloctl.twin.fr3)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> SimArms:
        """Build the MuJoCo scene, bind one server per arm, start the 1 kHz loop. Raises HardwareError
        (franky-sim missing, an address taken)."""
        try:
            from franky_sim import SimulationServer
            from franky_sim.mujoco_simulator import MujocoSimulator
        except ImportError:
            raise HardwareError("dloctl twin needs franky-sim: pip install 'dloctl[dev]' (franky-sim 1.0.4)") from None
        sim = MujocoSimulator(enable_visualization=False)
        sim.init()
        for i, q in enumerate(self.initial_q):
            self.robots.append(sim.add_robot(initial_q=tuple(float(v) for v in q), position=(0.0, SCENE_SPACING_M * i, 0.0)))
        for robot in self.robots:
            self._track_velocity(robot)
        server = SimulationServer(sim, hostname_candidates=self.hosts)
        try:
            server.init()
        except OSError as err:
            raise HardwareError(f"twin: cannot bind the arms' addresses {self.hosts}: {err.strerror or err}") from None
        self._sim, self._server = sim, server
        self.hosts = [rs.hostname for rs in server.robot_servers]
        for i, rs in enumerate(server.robot_servers):
            self.sides.append(RobotSide(rs, functools.partial(self._limit_reflex, i)))
            self._patch_state(i, rs)
        sim.register_pre_step_callback(self._tick)
        server.run_async()
        return self

    def stop(self) -> None:
        """Stop the loop and release the sockets (idempotent)."""
        server, self._server = self._server, None
        if server is not None:
            server.cleanup()

    # ------------------------------------------------------------------ the server thread
    def _tick(self, _sim: object) -> None:
        with self.lock:
            todo, self._pending = self._pending, []
            for action, done in todo:
                action()
                done.set()
            for side in self.sides:
                side.tick()
            self.ticks += 1
            if self.on_tick is not None and self.tick_error is None:
                try:
                    self.on_tick(self)
                except Exception as err:  # noqa: BLE001  # keep the arms alive; the twin reports the error
                    self.tick_error = f"{type(err).__name__}: {err}"

    def _patch_state(self, i: int, rs: Any) -> None:
        from franky_sim import franka_robot_protocol as proto

        def state_bytes() -> bytes:
            state = rs.robot_state  # a fresh (frozen) snapshot per call: set its fields in place, replace() costs 8 % of a tick
            changes: dict[str, Any] = {"O_F_ext_hat_K": self._wrench_wire[i], "control_command_success_rate": self.sides[i].success_rate,
                                       **self.sides[i].idle_command(), **self.sides[i].commanded_joints()}
            fault = self._faults[i]
            if "errors" in fault:
                changes.update(errors=fault["errors"], reflex_reason=fault["errors"], robot_mode=proto.RobotMode.kReflex)
            if "rate" in fault:
                changes["control_command_success_rate"] = fault["rate"]
            for k, v in changes.items():
                object.__setattr__(state, k, v)
            return state.pack_state()

        rs._get_state_bytes = state_bytes

        original = proto.AutomaticErrorRecoveryCommand.handle
        arms = self

        def recovery(self_cmd: Any, srv: Any) -> None:
            for j, r in enumerate(arms._server.robot_servers if arms._server else []):
                if r is srv or getattr(r, "hostname", None) == getattr(srv, "hostname", object()):
                    arms._faults[j].pop("errors", None)
            return original(self_cmd, srv)

        if not getattr(proto.AutomaticErrorRecoveryCommand.handle, "_dloctl_twin", False):
            recovery._dloctl_twin = True  # type: ignore[attr-defined]
            proto.AutomaticErrorRecoveryCommand.handle = recovery

    def _track_velocity(self, robot: Any) -> None:
        """Joint velocity control that also tracks the integrated velocity command.

        franky-sim 1.0.4's velocity mode is a pure damper on the velocity error (kv (dq_d - dq) + Coriolis,
        gravity compensated from the URDF while MuJoCo's links weigh a little differently): nothing pulls
        the joints back to where the commanded velocities lead, so the arm drifts — measured on a bi-arm
        trial: a rod end turning by 20 mrad against a 5 mrad command over 1.5 s of robot time, which held
        the trial at a 2 mm plateau. A real FR3 tracks the integrated command with its joint impedance.
        Here the reference q_ref integrates dq_d from the pose where the velocity mode started, and a
        stiffness of half franky-sim's position gains pulls q to it."""
        import pinocchio as pin

        model, data = robot._BaseRobot__model, robot._BaseRobot__data  # franky-sim's pinocchio model (name-mangled)
        ref: dict[str, Any] = {"q": None, "tick": -2}
        kp = 0.5 * np.asarray(robot.kp, dtype=float)

        def control(target_dq: np.ndarray) -> None:
            state = robot._get_state()
            q, dq = np.array(state.q), np.array(state.dq)
            if ref["q"] is None or ref["tick"] != self.ticks - 1 and ref["tick"] != self.ticks:
                ref["q"] = q.copy()  # a new velocity motion: start from where the arm is
            ref["q"] = ref["q"] + np.asarray(target_dq, dtype=float) * 0.001
            ref["tick"] = self.ticks
            pin.computeAllTerms(model, data, q, dq)
            tau = robot.kv * (np.asarray(target_dq) - dq) + kp * (ref["q"] - q) + (data.nle - data.g)
            robot.torque_control(tau)

        robot._joint_velocity_control = control

    # ------------------------------------------------------------------ state
    def ee_pose(self, i: int) -> np.ndarray:
        """Arm i's O_T_EE (4x4) from its joint positions now."""
        robot = self.robots[i]
        q = np.asarray(robot.inner_state.q, dtype=float)
        return np.asarray(robot.kinematics(q).homogeneous, dtype=float)

    def set_wrench(self, i: int, wrench: np.ndarray) -> None:
        self._wrench_wire[i] = tuple(float(v) for v in np.asarray(wrench, dtype=float).reshape(6))

    # ------------------------------------------------------------------ faults (applied between two ticks)
    def _between_ticks(self, action: Callable[[], None]) -> None:
        done = threading.Event()
        with self.lock:
            self._pending.append((action, done))
        done.wait(10.0)

    def reflex(self, i: int, name: str) -> None:
        """Arm i reports the reflex ``name`` (a libfranka error name) and aborts its running motion."""
        if name not in ERROR_NAMES:
            raise HardwareError(f"twin: {name!r} is not a libfranka error name; e.g. {ERROR_NAMES[19]}")
        self._between_ticks(lambda: self._reflex_now(i, name))

    def _limit_reflex(self, i: int, name: str) -> None:
        """In the server's thread: arm i's commanded trajectory left an FR3 joint limit (dloctl.twin.fr3):
        say which and how on stdout, then raise the reflex."""
        side = self.sides[i]
        t, _, k, value, limit = side.violations[-1]
        print(f"twin: arm {i} FR3 joint limit: {name} at tick {t} (joint {k + 1}: {value:.4g} vs {limit:.4g}); {side.context}", flush=True)
        self._reflex_now(i, name)

    def _reflex_now(self, i: int, name: str) -> None:
        """In the server's thread: arm i reports the reflex ``name`` and aborts its running motion."""
        from franky_sim import franka_robot_protocol as proto

        rs = self._server.robot_servers[i]
        self._faults[i]["errors"] = tuple(n == name for n in ERROR_NAMES)
        motion = rs.current_motion_id
        rs.stop_motion(send_preemption_signal=False)
        if motion:
            proto.BaseCommand.send_response(rs._tcp_socket, proto.RobotCommand.kMove, motion, proto.MoveStatus.kReflexAborted)
            rs.reset_current_motion_id()

    def success_rate(self, i: int, value: float) -> None:
        """Arm i reports ``control_command_success_rate`` = value (instead of its own, :mod:`dloctl.twin.fr3`)."""
        self._between_ticks(lambda: self._faults[i].__setitem__("rate", float(value)))
