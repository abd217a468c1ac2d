"""franky-sim servers for the Franka plugin's tests: the robot side of the libfranka protocol on loopback.

:func:`start_sim` starts ``python tests/franky_sim_support.py`` in a subprocess (its own GIL: the
server's 1 kHz loop must not share the interpreter with the client under test). That process builds one
MuJoCo scene with ``n_arms`` FR3 arms placed apart (``MujocoSimulator.add_robot(position=...)``; by
default franky-sim puts every arm at the origin and they collide), binds one franky-sim
``FrankaRobotServer`` per arm on a random free loopback address (libfranka's command port is the fixed
1337, so parallel test workers need distinct addresses, not ports) and prints ``READY host0 host1 ...``.

Each arm's state as the client sees it is in that arm's own base frame (O = the arm's base): the
arm's ``position`` in the scene only keeps the arms from colliding.

Control lines on the process's stdin (the server has no API for faults, so the process adds them on
the wire exactly as a robot reports them; the client side is the unmodified libfranka):

- ``reflex I NAME``: arm I reports a reflex: the ``NAME`` flag (a libfranka error name) set in the
  state's ``errors`` and ``reflex_reason`` (libfranka's ``current_errors`` / ``last_motion_errors``),
  robot mode ``kReflex``, and the running Move command answered ``kReflexAborted``; the arm holds its
  joints. The flags stay until the client's ``automatic_error_recovery`` command clears them.
- ``rate I X``: arm I reports ``control_command_success_rate`` = X (instead of the FR3's own, below);
  ``rate I off`` gives it back its own.
- ``limits I``: answers ``OK {json}``: arm I's joint-limit violations and peak shares (see ``SimServer.limits``).

Beyond franky-sim, every arm behaves as an FR3 does on its side (``dloctl.twin.fr3.RobotSide``): its
``control_command_success_rate`` is the share of the last 100 ticks in which a command arrived (0.0 at
rest and in a motion's first state), and a motion whose commanded joint trajectory leaves the FR3's
position, velocity, acceleration or jerk limits is aborted with the reflex a real arm reports (e.g.
``cartesian_motion_generator_joint_acceleration_discontinuity``), exactly as ``reflex I NAME`` does.
``start_sim(..., enforce_limits=False)`` only measures.
- ``version N``: every server answers ``Connect`` with ``kIncompatibleLibraryVersion`` and server
  version N (a robot whose system version this libfranka does not speak).
- ``vanish``: the whole server disappears at once (``os._exit``: sockets closed by the kernel, no
  goodbye) — a robot that loses power or network mid-motion.
- ``quit``: clean shutdown.

franky-sim 1.0.4 itself produces no control errors, reports a success rate of 1.0 always, and does not model
collision thresholds (it acknowledges ``set_collision_behavior``); these lines are the closest real
thing: the same bytes a robot sends.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dloctl.twin.arms import ERROR_NAMES  # libfranka's franka::Errors in wire order: one list for these tests and the twin
from dloctl.twin.fr3 import RobotSide

__all__ = ["SimServer", "start_sim", "free_loopback_hosts", "ERROR_NAMES", "ARM_SPACING_M", "StopMeasurement", "measure_stop"]

ARM_SPACING_M = 1.2  # the simulated arms' bases along the scene's y axis (an FR3 reaches 0.855 m)
FRANKA_PORTS = (1337, 1338)  # libfranka's robot and gripper command ports (fixed by the protocol)


def _port_free(host: str, port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        s.bind((host, port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def free_loopback_hosts(n: int, rng: random.Random | None = None) -> list[str]:
    """``n`` distinct random 127.x.y.z addresses whose Franka ports are free now (chosen at run time, so
    parallel workers do not collide; 127.0.0.1 is avoided, a developer's own franky-sim may hold it)."""
    rng = rng or random.Random()
    hosts: list[str] = []
    while len(hosts) < n:
        host = f"127.{rng.randint(1, 254)}.{rng.randint(0, 255)}.{rng.randint(1, 254)}"
        if host not in hosts and all(_port_free(host, p) for p in FRANKA_PORTS):
            hosts.append(host)
    return hosts


@dataclass
class SimServer:
    """A running franky-sim process (see the module docstring); ``hosts[i]`` is arm i's address."""

    proc: subprocess.Popen[str]
    hosts: list[str]
    log: list[str] = field(default_factory=list)

    def send(self, line: str) -> str:
        """One control line (``reflex I NAME``, ``rate I X`` / ``rate I off``, ``version N``, ``limits I``, ``vanish``,
        ``quit``); returns the server's answer (``OK`` and, for ``limits``, its JSON)."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        if line != "vanish" and line != "quit":
            return self._expect("OK")
        return ""

    def limits(self, i: int) -> dict[str, Any]:
        """Arm i's FR3 limit check so far: ``violations`` [[tick, reflex, joint index, value, limit], ...]
        and ``peak`` (the largest share of the velocity, acceleration and jerk limits commanded)."""
        return json.loads(self.send(f"limits {i}")[3:])  # type: ignore[no-any-return]

    def _expect(self, word: str, timeout_s: float = 60.0) -> str:
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"franky-sim exited (code {self.proc.poll()}): {' | '.join(self.log[-10:])}")
            self.log.append(line.rstrip())
            if line.startswith(word):
                return line.strip()
        raise RuntimeError(f"franky-sim: no {word!r} within {timeout_s} s")

    def vanish(self) -> None:
        """The server disappears without a goodbye."""
        self.send("vanish")
        self.proc.wait(timeout=30)

    def close(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(OSError, ValueError):
                self.send("quit")
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)


def start_sim(n_arms: int, timeout_s: float = 120.0, enforce_limits: bool = True) -> SimServer:
    """Start a franky-sim process with ``n_arms`` arms on free loopback addresses; returns once the
    servers listen. ``enforce_limits=False``: the FR3's joint limits are measured (``limits``), not enforced."""
    hosts = free_loopback_hosts(n_arms)
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "disable")  # headless
    argv = [sys.executable, os.path.abspath(__file__), *hosts, *([] if enforce_limits else ["--no-limits"])]
    proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, bufsize=1, env=env)
    server = SimServer(proc, hosts)
    try:
        ready = server._expect("READY", timeout_s)
    except BaseException:
        server.close()
        raise
    server.hosts = ready.split()[1:]
    return server


@contextlib.contextmanager
def running_sim(n_arms: int) -> Iterator[SimServer]:
    server = start_sim(n_arms)
    try:
        yield server
    finally:
        server.close()


# ---------------------------------------------------------------------------------------- stopping
# arm 0's EE position in its base frame in franky-sim 1.0.4's start pose (q = 0, 0, 0, -pi/2, 0, pi/2,
# pi/4), read over the wire (float32) from a fresh server; tests/test_franka_sim.py checks it
START_EE_POSITION_M = (0.55443, 0.0, 0.52137)
REST_TOL_M = 1e-4  # "at rest": within 0.1 mm of where the arm ends (franky-sim's joint damper settles slowly below that)
ZERO_SPEED_M_S = 1e-5  # the commanded velocity is "zero" below 10 um/s (float32 on the wire; franky-sim echoes its measured velocity once idle)


@dataclass
class StopMeasurement:
    """How one arm stopped, in robot time from the state read just before its last command: when the
    commanded EE velocity (the robot's echo O_dP_EE_c) reached zero, when the EE came within REST_TOL_M of
    where it rests [s], and how far the EE travelled meanwhile [m]; ``speed_m_s``: the commanded speed then."""

    speed_m_s: float
    commanded_zero_s: float
    rest_s: float
    distance_m: float


def arm_params(hosts: list[str], factor: float = 1.0, **extra: Any) -> dict[str, Any]:
    """The franka plugin's params for two arms as the simulated scene has them (arm 1's base ARM_SPACING_M
    along world y), both at ``relative_dynamics_factor`` ``factor``; ``extra``: further plugin params."""
    arms = [{"host": hosts[0], "holds": "s0", "base_pose": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "relative_dynamics_factor": factor},
            {"host": hosts[1], "holds": "sL", "base_pose": [0.0, ARM_SPACING_M, 0.0, 0.0, 0.0, 0.0], "relative_dynamics_factor": factor}]
    return {"realtime": "ignore", "arms": arms, **extra}


def ee_state(robot: Any, i: int) -> tuple[float, Any, float]:
    """Arm i's (robot time [s], EE position in its base frame [m], commanded EE speed |O_dP_EE_c| [m/s])."""
    s = robot.raw_state(i)
    return float(s.time.to_sec()), np.asarray(s.O_T_EE.matrix, dtype=float)[:3, 3], float(np.linalg.norm(s.O_dP_EE_c.linear))


def measure_stop(robot: Any, twists: Any, how: str, arm: int = 0, timeout_s: float = 60.0, dt_s: float = 0.01) -> StopMeasurement:
    """Drive ``twists`` (n_arms, 6) in the loop's pattern until arm ``arm``'s commanded EE velocity has
    reached the twist's speed, then stop commanding: ``how`` = "watchdog" (nothing more is sent: the
    loop died) or "stop" (``robot.stop()``, in another thread, as the loop's clean-up may call it). Samples
    the arm's state until it stays within 1 um for 0.1 s of robot time. Raises AssertionError if it does
    not come to rest within ``timeout_s`` (wall)."""
    speed = float(np.linalg.norm(np.asarray(twists)[arm, :3]))
    deadline = time.monotonic() + timeout_s
    while True:
        t0 = time.perf_counter()
        robot.grippers()
        if abs(ee_state(robot, arm)[2] - speed) < 1e-4 * max(speed, 1e-3) or time.monotonic() > deadline:
            break
        robot.command(twists, dt_s)
        time.sleep(max(0.0, dt_s - (time.perf_counter() - t0)))
    robot.command(twists, dt_s)  # the last command, at full speed
    t_last, p_last, _ = ee_state(robot, arm)  # read just before it went out
    stopper = threading.Thread(target=robot.stop) if how == "stop" else None
    if stopper is not None:
        stopper.start()
    samples = [(t_last, p_last, speed)]
    while time.monotonic() < deadline:
        time.sleep(0.002)
        t, p, c = ee_state(robot, arm)
        if t != samples[-1][0]:
            samples.append((t, p, c))
        quiet = [x for x in samples if x[0] >= t - 0.1]
        if t - samples[0][0] > 0.2 and quiet[0][0] <= t - 0.1 + 0.005 and max(float(np.linalg.norm(x[1] - p)) for x in quiet) < 1e-6:
            break
    else:
        raise AssertionError(f"arm {arm} did not come to rest within {timeout_s} s")
    if stopper is not None:
        stopper.join(timeout_s)
    p_end = samples[-1][1]
    zero = next((x[0] for x in samples if x[2] < ZERO_SPEED_M_S), np.nan)
    moving = [x[0] for x in samples if float(np.linalg.norm(x[1] - p_end)) >= REST_TOL_M]
    rest = next((x[0] for x in samples if x[0] > (moving[-1] if moving else -np.inf)), samples[0][0])
    return StopMeasurement(speed, zero - t_last, rest - t_last, float(np.linalg.norm(p_end - p_last)))


def return_to(robot: Any, p_goal: Any, arm: int = 0, tol_m: float = 2e-4, speed_m_s: float = 0.05, dt_s: float = 0.01,
              timeout_s: float = 60.0) -> None:
    """Drive arm ``arm``'s EE back to ``p_goal`` (its base frame, as :func:`ee_state` reads it) with
    translational twists (a proportional step, at most ``speed_m_s``), until within ``tol_m``; then let the
    watchdog bring it to rest. Benchmarks use it so that every measurement starts from the same pose (the
    brake is joint-limited, so its distance depends on the pose). The arm's base frame must be the world's
    (no ``base_pose``), as for arm 0 in the benchmarks."""
    deadline = time.monotonic() + timeout_s
    n_arms = len(robot.grippers())
    while time.monotonic() < deadline:
        t0 = time.perf_counter()
        robot.grippers()
        _, p, _ = ee_state(robot, arm)
        err = np.asarray(p_goal, dtype=float) - p
        if float(np.linalg.norm(err)) < tol_m:
            break
        v = err * 5.0
        n = float(np.linalg.norm(v))
        tw = np.zeros((n_arms, 6))
        tw[arm, :3] = v * min(1.0, speed_m_s / n) if n > 0 else v
        robot.command(tw, dt_s)
        time.sleep(max(0.0, dt_s - (time.perf_counter() - t0)))
    else:
        raise AssertionError(f"arm {arm} did not return to {p_goal} within {timeout_s} s")
    time.sleep(0.5)


# ---------------------------------------------------------------------------------------- the server process
def _serve(hosts: list[str], enforce_limits: bool = True) -> None:  # pragma: no cover - runs in the subprocess
    import struct

    from franky_sim import SimulationServer, franka_server
    from franky_sim import franka_robot_protocol as proto
    from franky_sim.mujoco_simulator import MujocoSimulator

    faults: dict[int, dict[str, object]] = {}  # arm -> {"errors": tuple, "rate": float}
    lock = threading.Lock()

    with MujocoSimulator(enable_visualization=False) as sim:
        for i in range(len(hosts)):
            sim.add_robot(position=(0.0, ARM_SPACING_M * i, 0.0))
        with SimulationServer(sim, hostname_candidates=hosts) as server:
            by_host = {rs.hostname: i for i, rs in enumerate(server.robot_servers)}
            sides: list[RobotSide] = []
            for i, rs in enumerate(server.robot_servers):
                # the FR3's own behaviour on its side of the wire: the success rate (0.0 at a motion's start)
                # and the joint limits (a reflex, as below, when a commanded trajectory leaves them)
                sides.append(RobotSide(rs, lambda name, i=i: reflex(i, name), enforce_limits=enforce_limits))

                def state_bytes(i: int = i, rs: object = rs) -> bytes:
                    with lock:
                        fault = dict(faults.get(i, {}))
                    state = rs.robot_state  # type: ignore[attr-defined]  # a fresh snapshot per call: set its fields in place
                    changes: dict[str, object] = {"control_command_success_rate": sides[i].success_rate, **sides[i].idle_command()}
                    if "errors" in fault:
                        changes.update(errors=fault["errors"], reflex_reason=fault["errors"], robot_mode=proto.RobotMode.kReflex)
                    if "rate" in fault:
                        changes["control_command_success_rate"] = fault["rate"]
                    for k, v in changes.items():
                        object.__setattr__(state, k, v)
                    return state.pack_state()  # type: ignore[no-any-return]

                rs._get_state_bytes = state_bytes  # type: ignore[method-assign]

            def recovery(self: proto.AutomaticErrorRecoveryCommand, srv: object) -> None:
                i = by_host.get(srv.hostname)  # type: ignore[attr-defined]
                with lock:
                    if i is not None and i in faults:
                        faults[i].pop("errors", None)
                self.reply(proto.AutomaticErrorRecoveryStatus.kSuccess)

            proto.AutomaticErrorRecoveryCommand.handle = recovery  # type: ignore[method-assign]
            pending: list[tuple[object, threading.Event]] = []

            def run_pending(_sim: object) -> None:  # in the server's loop thread, between two ticks
                with lock:
                    todo = list(pending)
                    pending.clear()
                for action, done in todo:
                    action()  # type: ignore[operator]
                    done.set()
                for side in sides:
                    side.tick()

            sim.register_pre_step_callback(run_pending)

            def reflex(i: int, name: str) -> None:
                rs = server.robot_servers[i]
                with lock:
                    faults.setdefault(i, {})["errors"] = tuple(n == name for n in ERROR_NAMES)
                motion = rs.current_motion_id
                rs.stop_motion(send_preemption_signal=False)  # the robot holds its joints
                if motion:
                    proto.BaseCommand.send_response(rs._tcp_socket, proto.RobotCommand.kMove, motion, proto.MoveStatus.kReflexAborted)
                    rs.reset_current_motion_id()

            def rate(i: int, value: str) -> None:
                with lock:
                    if value == "off":
                        faults.get(i, {}).pop("rate", None)
                    else:
                        faults.setdefault(i, {})["rate"] = float(value)

            refuse_version: list[int] = []

            def version(n: int) -> None:
                refuse_version[:] = [n]

            original_connect = franka_server.ConnectCommand.handle

            def connect(self: franka_server.ConnectCommand, srv: object, command_type_struct: str = "I") -> None:
                if not refuse_version:
                    return original_connect(self, srv, command_type_struct=command_type_struct)  # type: ignore[arg-type]
                # a robot whose server version is not the client's: Connect answered kIncompatibleLibraryVersion
                header = franka_server.MessageHeader(self.command_type, self.command_id, 8).to_bytes(command_type_struct=command_type_struct)
                status = franka_server.ConnectStatus.kIncompatibleLibraryVersion.value
                self.client_socket.sendall(header + struct.pack("<BH5x", status, refuse_version[0]))
                return None

            franka_server.ConnectCommand.handle = connect  # type: ignore[method-assign]

            server.run_async()
            print("READY " + " ".join(rs.hostname for rs in server.robot_servers), flush=True)
            for line in sys.stdin:
                words = line.split()
                if not words:
                    continue
                if words[0] == "vanish":
                    os._exit(0)
                if words[0] == "quit":
                    break
                w = list(words)
                reply: list[str] = []
                actions = {"reflex": lambda w=w: reflex(int(w[1]), w[2]), "rate": lambda w=w: rate(int(w[1]), w[2]),
                           "version": lambda w=w: version(int(w[1])),
                           "limits": lambda w=w, reply=reply: reply.append(json.dumps({"violations": sides[int(w[1])].violations,
                                                                                       "peak": sides[int(w[1])].peak}))}
                done = threading.Event()
                with lock:
                    pending.append((actions[words[0]], done))
                done.wait(10.0)
                print(" ".join(["OK", *reply]), flush=True)
            server.running = False


if __name__ == "__main__":  # pragma: no cover
    _serve([a for a in sys.argv[1:] if a != "--no-limits"], enforce_limits="--no-limits" not in sys.argv)

