"""``dloctl mocap serve`` (the Motive emulator) and ``dloctl capture-target`` (teach a target shape).

Both return the process exit code; a bad option or value is one line (ConfigError, exit 2 from
:func:`dloctl.cli.main`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from dloctl.errors import ConfigError, HardwareError
from dloctl.signals import sigterm_as_interrupt

__all__ = ["mocap_main", "capture_target_main", "capture_points"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, not argparse's usage block
        raise ConfigError(f"{self.prog}: {message} (see {self.prog} --help)")


def _serve_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="dloctl mocap serve", description="A NatNet server (Motive emulator) streaming the markers of an object.")
    p.add_argument("--version", default="4.1", help="NatNet bitstream version: 3.0, 3.1, 4.0, 4.1, 4.2 (default 4.1)")
    p.add_argument("--rate", type=float, default=240.0, help="frame rate [Hz], 120-360 like Motive (1-1000 accepted; default 240)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind, and the multicast interface (default 127.0.0.1)")
    p.add_argument("--command-port", type=int, default=1510, help="command port (default 1510; 0: any free port)")
    p.add_argument("--data-port", type=int, default=1511, help="multicast data port (default 1511; 0: any free port)")
    p.add_argument("--multicast", metavar="GROUP", default=None, help="stream to this multicast group (e.g. 239.255.42.99); default unicast")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--run", metavar="RUN_DIR", help="replay the measured markers of a recorded run (trace.jsonl), looping")
    src.add_argument("--object", metavar="NAME", help="a moving synthetic shape at this object's marker arclengths (conf/object; default: the default object)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (default 0: until Ctrl-C)")
    f = p.add_argument_group("faults")
    f.add_argument("--occlusion-rate", type=float, default=0.0, help="occlusion bursts per second")
    f.add_argument("--occlusion-frames", type=int, default=12, help="frames per occlusion burst")
    f.add_argument("--ghosts", type=int, default=0, help="ghost markers per frame")
    f.add_argument("--ghost-spread", type=float, default=0.05, help="ghosts within this distance of a true marker [m]")
    f.add_argument("--reshuffle-rate", type=float, default=0.0, help="id reshuffles per second")
    f.add_argument("--drop", type=float, default=0.0, help="probability of dropping a frame")
    f.add_argument("--latency", type=float, default=0.002, help="camera exposure to transmit [s]")
    f.add_argument("--jitter", type=float, default=0.0, help="extra random send delay, uniform in [0, J] [s]")
    f.add_argument("--seed", type=int, default=0, help="seed of the faults")
    return p


def _object_source(name: str | None) -> tuple[Any, str]:
    from dloctl.config import compose_config, validate_task
    from dloctl.natnet.server import synthetic_source

    _, rc = compose_config([f"object={name}"] if name else [])
    marker_s = validate_task(rc.object, rc.task)
    return synthetic_source(marker_s, rc.object.length), f"object {rc.object.name} ({len(marker_s)} markers, synthetic sway)"


def run_source(run: str | Path, loop: bool = True) -> Callable[[], np.ndarray]:
    """The measured markers of recorded run ``run`` (its trace.jsonl through the run directory's checked
    reader, typed records) replayed at their ``time_s`` in real time, interpolated, looping
    (:func:`dloctl.natnet.server.replay_source`). A row without ``time_s`` is at its index [s]. Raises
    ConfigError naming the file."""
    import dataclasses

    from dloctl.loop.records import from_row
    from dloctl.loop.runfiles import read_trace_checked
    from dloctl.natnet.server import replay_source

    path = Path(run) / "trace.jsonl"
    what = f"mocap --run {str(run)!r}: {path.name}"
    if not path.is_file():
        raise ConfigError(f"mocap --run {str(run)!r}: cannot read {path.name}: no such file")
    rows, problems = read_trace_checked(path, finished=False)
    if problems:
        raise ConfigError(f"{what} is not a dloctl trace: {problems[0]}")
    try:
        records = [from_row(row, partial=True) for row in rows]
    except (ValueError, TypeError, AttributeError) as err:
        raise ConfigError(f"{what} is not a dloctl trace: {err}") from None
    timed = [r if math.isfinite(r.time_s) else dataclasses.replace(r, time_s=float(k)) for k, r in enumerate(records)]
    return replay_source(timed, what, loop)


def mocap_main(args: list[str]) -> int:
    """``dloctl mocap serve [options]``: run the emulator until Ctrl-C (or ``--duration``)."""
    from dloctl.natnet.protocol import NatNetError, parse_version
    from dloctl.natnet.server import Faults, MotiveEmulator

    if not args or args[0] in ("-h", "--help"):
        print("usage: dloctl mocap serve [options]   (dloctl mocap serve --help)")
        return 0 if args else 2
    if args[0] != "serve":
        raise ConfigError(f"dloctl mocap: unknown subcommand {args[0]!r}; valid: serve")
    ns = _serve_parser().parse_args(args[1:])
    try:
        version = parse_version(ns.version)
    except NatNetError as err:
        raise ConfigError(f"dloctl mocap serve --version: {err}") from None
    for key, value, lo in (("--command-port", ns.command_port, 0), ("--data-port", ns.data_port, 0)):
        if not lo <= value <= 65535:
            raise ConfigError(f"dloctl mocap serve {key} must be in [{lo}, 65535], got {value}")
    if not (math.isfinite(ns.duration) and ns.duration >= 0):
        raise ConfigError(f"dloctl mocap serve --duration must be >= 0 s, got {ns.duration}")
    faults = Faults(ns.occlusion_rate, ns.occlusion_frames, ns.ghosts, ns.ghost_spread, ns.reshuffle_rate, ns.drop, ns.latency,
                    ns.jitter, ns.seed)
    if ns.run:
        source, what = run_source(ns.run), f"run {ns.run}"
    else:
        source, what = _object_source(ns.object)
    emu = MotiveEmulator(source, version, ns.rate, ns.host, ns.command_port, ns.data_port, ns.multicast, faults=faults)
    emu.start()
    how = f"multicast {ns.multicast}:{emu.data_port}" if ns.multicast else "unicast"
    with sigterm_as_interrupt():  # SIGTERM stops the server like Ctrl-C (installed before the line says it runs)
        try:  # the line inside: a signal sent as soon as it is read may land before the next statement
            print(f"Motive emulator: NatNet {version[0]}.{version[1]} on {ns.host}:{emu.command_port}, {ns.rate:g} Hz, {how}, "
                  f"{what}; Ctrl-C stops", flush=True)
            end = time.perf_counter() + ns.duration if ns.duration > 0 else math.inf
            while time.perf_counter() < end:
                time.sleep(min(0.2, max(0.0, end - time.perf_counter())))
        except KeyboardInterrupt:
            pass
        finally:
            emu.stop()
        print(f"sent {emu.frames_sent} frames ({emu.frames_dropped} dropped on purpose)", flush=True)
    return 0


# --- capture-target -------------------------------------------------------------------------------------

def capture_points(perception: Any, n: int, duration_s: float = 1.0, poll_s: float = 0.002) -> tuple[np.ndarray, np.ndarray, int]:
    """Average the control points of an opened perception over ``duration_s``: (mean (n, 3) [m],
    spread (n,) [m] = RMS distance of the samples from their mean, frames used). Each new frame (a
    new ``seq``) counts once; a control point must be seen in at least half of them. Raises HardwareError."""
    samples: list[np.ndarray] = []
    last_seq = -1
    t0 = time.perf_counter()
    while (now := time.perf_counter()) - t0 < duration_s:
        frame = perception.read(now - t0)
        if frame.seq != last_seq and frame.seq > 0:
            last_seq = frame.seq
            samples.append(np.asarray(frame.markers, dtype=float).reshape(n, 3))
        time.sleep(poll_s)
    if not samples:
        raise HardwareError(f"capture-target: no frame within {duration_s:g} s")
    stack = np.stack(samples)
    seen = np.isfinite(stack).all(axis=2)
    count = seen.sum(axis=0)
    if np.any(count * 2 < len(samples)):
        bad = [int(i) for i in np.flatnonzero(count * 2 < len(samples))]
        raise HardwareError(f"capture-target: control points {bad} were seen in fewer than half of the {len(samples)} frames; "
                            "nothing written")
    mean = np.nanmean(stack, axis=0)
    spread = np.sqrt(np.nanmean(np.sum((stack - mean) ** 2, axis=2), axis=0))
    return mean, spread, len(samples)


def capture_target_main(args: list[str]) -> int:
    """``dloctl capture-target OUT.yaml [key=value ...]``: average the current control points over
    ~1 s through the perception (``perception=optitrack`` unless another is chosen) and write a
    ``dloctl.target/1`` file (JSON, which YAML reads too) with each point's spread."""
    from dloctl import registry
    from dloctl.config import build_model, compose_config, validate_task
    from dloctl.contracts import PluginContext, Pose
    from dloctl.rod.so3 import exp_so3
    from dloctl.services import rewrite_overrides
    from dloctl.targets import target_document

    if not args or args[0] in ("-h", "--help"):
        print("usage: dloctl capture-target OUT.json [object=NAME] [perception.params.key=value ...] [robot=NAME robot.params.key=value ...] [--duration S]\n"
              "  with robot=NAME the grippers' poses are read once (nothing moves) and written with the markers")
        return 0 if args else 2
    out, rest = Path(args[0]), list(args[1:])
    duration = 1.0
    if "--duration" in rest:
        i = rest.index("--duration")
        try:
            duration = float(rest[i + 1])
        except (IndexError, ValueError):
            raise ConfigError("capture-target --duration needs a number of seconds") from None
        if not (math.isfinite(duration) and 0.05 <= duration <= 600):
            raise ConfigError(f"capture-target --duration must be in [0.05, 600] s, got {duration}")
        del rest[i:i + 2]
    bad = [a for a in rest if "=" not in a or a.startswith("-")]
    if bad:
        raise ConfigError(f"capture-target takes key=value overrides, got {bad[0]!r}")
    if not any(a.startswith("perception=") for a in rest):
        rest.insert(0, "perception=optitrack")
    if not out.parent.exists():
        raise ConfigError(f"capture-target: the directory of {str(out)!r} does not exist")
    _, rc = compose_config(rewrite_overrides(rest))
    marker_s = validate_task(rc.object, rc.task)
    base = None
    if rc.task.arms == 1 and len(rc.task.base_pose) == 6:
        v = np.asarray(rc.task.base_pose, dtype=float)
        base = Pose(v[:3], exp_so3(v[3:]))
    ctx = PluginContext(model=build_model(rc.object), marker_s=marker_s, arms=rc.task.arms, rng=np.random.default_rng(0), base_pose=base)
    perception = registry.build("perception", rc.perception.name, rc.perception.params, ctx)
    perception.open()
    try:
        mean, spread, frames = capture_points(perception, len(marker_s), duration)
    finally:
        perception.close()
    grippers = _gripper_poses(rc, ctx) if any(a.startswith("robot=") for a in rest) else None
    doc = target_document(rc.object.name, marker_s.tolist(), mean, grippers=grippers)
    doc["spread_m"] = spread.tolist()
    doc["frames"] = frames
    doc["captured_with"] = rc.perception.name if grippers is None else f"{rc.perception.name}, robot {rc.robot.name}"
    _write_atomic(out, json.dumps(doc, indent=1) + "\n")
    ends = (f", and the {len(grippers)} grippers' poses from robot={rc.robot.name}" if grippers is not None
            else " (markers only: give robot=NAME and its arms to record the grippers' poses too)")
    print(f"wrote {out}: {len(marker_s)} points from {frames} frames, spread max {spread.max() * 1e3:.3f} mm{ends}", file=sys.stdout)
    return 0


def _gripper_poses(rc: Any, ctx: Any) -> list[Any]:
    """The grippers' poses (world frame, s = 0 first) read once from the configured robot, built as the
    runner builds it and closed again; nothing is commanded. Raises HardwareError/ConfigError as the robot
    does (one line) and ConfigError when it reports another number of grippers than the task's arms."""
    from dloctl import registry

    robot = registry.build("robot", rc.robot.name, rc.robot.params, ctx)
    robot.open()
    try:
        poses = list(robot.grippers())
    finally:
        robot.close()
    if len(poses) != rc.task.arms:
        raise ConfigError(f"capture-target: robot={rc.robot.name} reports {len(poses)} grippers; task has {rc.task.arms} arms")
    return poses


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise ConfigError(f"capture-target: cannot write {str(path)!r}: {err.strerror or err}") from None
