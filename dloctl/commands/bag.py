"""``dloctl export`` (a run directory's trace as a ROS bag) and ``dloctl replay`` (the loop re-run
open-loop on a recording).

``dloctl replay BAG_OR_RUN [group=name ...] [key=value ...]`` takes the recording's resolved config,
applies the overrides (``estimator=kinematic``, ``jacobian=fd``, ``controller.gain=0.1``,
``estimator.params.pose_weight=3``, ``hydra.run.dir=DIR``), and runs the loop with ``perception=replay``
and ``robot=replay`` on it under ``clock=sim``: at every recorded cycle the recorded markers and gripper
poses go in, the estimator, Jacobian, law and supervisor run, and nothing is sent anywhere. It ends
after the recording's last cycle (``task.max_iterations`` = the recorded cycles; the timeout and the
stall stop are set out of reach, so they end nothing the recording did not). The run directory is a
normal one (config.yaml, setup.json, trace.jsonl, summary.json: the report, the monitor and pandas read
it) plus ``replay.jsonl`` (per cycle: the recorded and the replayed twists, their difference, the
largest differences of Γ̂0 and Γ0,k+1, and the cosine of predicted vs measured marker motion, replayed
and recorded) and ``replay.json`` (totals). With the recording's own config the replayed Γ̂0, Γ0,k+1
and twists equal the recorded ones exactly when the recorded gripper rotations are exact (see
docs/bags.md).
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

from dloctl.errors import ConfigError, DloctlError

if TYPE_CHECKING:
    from dloctl.loop.records import IterationRecord

__all__ = ["export_main", "replay_main", "compare", "EXPORT_USAGE", "REPLAY_USAGE"]

EXIT_OK, EXIT_INTERNAL, EXIT_USAGE = 0, 1, 2
_T = TypeVar("_T")

EXPORT_USAGE = """usage: dloctl export RUN_DIR [--storage mcap|sqlite3|rosbag1] [--out PATH]

Writes the run's trace as a ROS bag: RUN_DIR/rosbag (rosbag2 directory; MCAP by default) or
RUN_DIR/rosbag.bag (ROS 1). An existing bag is never overwritten. A killed recording's MCAP (no
metadata.yaml) is re-written complete with --recover BAG [--out PATH]."""

REPLAY_USAGE = """usage: dloctl replay BAG_OR_RUN [group=name ...] [key=value ...]

Runs the loop open-loop on a recording (a dloctl bag or run directory): the recorded markers and
gripper poses in, estimator, Jacobian and law at every recorded cycle, nothing sent. Overrides change
the recording's own config (estimator=kinematic jacobian=fd controller.gain=0.1 hydra.run.dir=DIR).
Writes a run directory with replay.jsonl (recorded vs replayed twists, Γ̂0, Γ0,k+1, cosine).
A recording cut short (a killed writer's MCAP) is replayed to its cut, which is said at the end.
Exit 0: every recorded cycle replayed; 3: the replay ended early; 2: usage or config error."""

PLUGIN_GROUPS = ("perception", "estimator", "jacobian", "robot")
FORCED = ("perception", "robot", "clock", "task.initial", "task.target", "task.target_points", "task.max_iterations", "task.t0_search",
          "controller.restart_hold")


def _fail(message: str, code: int = EXIT_USAGE) -> int:
    print(f"dloctl: error: {message}", file=sys.stderr)
    return code


# ---------------------------------------------------------------------------------------------- export
def export_main(args: list[str]) -> int:
    """``dloctl export RUN_DIR [--storage S] [--out PATH]`` / ``dloctl export --recover BAG [--out PATH]``."""
    if not args or any(a in ("-h", "--help") for a in args):
        print(EXPORT_USAGE)
        return EXIT_OK if args else EXIT_USAGE
    storage, out, recover_bag, rest = "mcap", None, False, []
    it = iter(args)
    for a in it:
        if a in ("--storage", "--out"):
            value = next(it, None)
            if value is None:
                return _fail(f"{a} needs a value")
            if a == "--storage":
                storage = value
            else:
                out = Path(value)
        elif a.startswith("--storage="):
            storage = a.split("=", 1)[1]
        elif a.startswith("--out="):
            out = Path(a.split("=", 1)[1])
        elif a == "--recover":
            recover_bag = True
        elif a.startswith("-"):
            return _fail(f"unknown option {a!r}; see dloctl export --help")
        else:
            rest.append(a)
    if len(rest) != 1:
        return _fail(f"export takes one RUN_DIR, got {len(rest)}: {' '.join(rest) or '(none)'}")
    from dloctl.bag.reader import load_rows, recover
    from dloctl.bag.writer import STORAGES, bag_path, write_recording

    try:
        if recover_bag:
            path = recover(Path(rest[0]), out)
            print(f"dloctl: recovered {rest[0]} as {path}")
            return EXIT_OK
        if storage not in STORAGES:
            return _fail(f"--storage must be one of {', '.join(STORAGES)}, got {storage!r}")
        run_dir = Path(rest[0])
        if not (run_dir / "trace.jsonl").is_file():
            return _fail(f"{run_dir} is not a run directory (no trace.jsonl)")
        from dloctl.loop.runfiles import check_trial_dir

        check = check_trial_dir(run_dir)
        if check.problems:
            return _fail(f"{run_dir}: {check.problems[0]}")
        rec = load_rows(run_dir)
        target = out if out is not None else bag_path(run_dir, storage)
        if storage == "rosbag1" and target.suffix != ".bag":
            return _fail(f"--out {target}: a ROS 1 bag's name must end in .bag")
        if target.exists():
            return _fail(f"{target} exists already; remove it or give --out PATH")
        n = write_recording(target, storage, rec.config_yaml, rec.setup, rec.rows, rec.summary, rec.epoch_ns)
    except DloctlError as err:
        return _fail(str(err))
    except OSError as err:
        return _fail(f"{err.filename or 'the bag'}: {err.strerror or err}")
    print(f"dloctl: wrote {target} ({storage}): {len(rec.rows)} cycles, {n} messages")
    return EXIT_OK


# ---------------------------------------------------------------------------------------------- replay
def _group_node(group: str, name: str) -> dict[str, Any]:
    """conf/<group>/<name>.yaml as a mapping (a plugin without a YAML: ``{name, params: {}}``)."""
    from omegaconf import OmegaConf

    from dloctl.services import conf_dir, group_options

    if name in group_options(group):
        node = OmegaConf.to_container(OmegaConf.load(conf_dir() / group / f"{name}.yaml"))
        assert isinstance(node, dict)
        node.pop("defaults", None)
        return {str(k): v for k, v in node.items()}
    if group in PLUGIN_GROUPS:
        from dloctl.registry import available

        if name in available(group):
            return {"name": name, "params": {}}
    raise ConfigError(f"unknown {group} {name!r}; valid: {', '.join(group_options(group))}")


def replay_config(rec: Any, overrides: list[str]) -> tuple[Any, Any, Path | None]:
    """(DictConfig, RunConfig, run dir or None) of a replay of ``rec`` with ``overrides``. Raises ConfigError."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from dloctl.config import DAY_S, RunConfig, register_schemas, validate_run
    from dloctl.loop.records import RunSetup

    if not rec.config_yaml.strip():
        raise ConfigError(f"{rec.path}: the recording carries no config (/dloctl/config or config.yaml); it cannot be replayed")
    if not rec.rows:
        raise ConfigError(f"{rec.path}: the recording has no cycles")
    register_schemas()
    run_dir: Path | None = None
    try:
        base = OmegaConf.create(rec.config_yaml)
        base.pop("run_dir", None)
        base.pop("hydra", None)
        base.ui = "console"
        base.record = "none"
        for item in overrides:
            key, eq, value = item.partition("=")
            key = key.lstrip("+~")
            if not eq:
                raise ConfigError(f"argument {item!r} is not key=value")
            if key == "hydra.run.dir":
                run_dir = Path(value)
                continue
            if key == "controller.restart_hold":
                raise ConfigError("controller.restart_hold is set by the replay from the recording's setup.json (the arms held before "
                                  "the estimator's searches in the same cycles, so the twists replay exactly); leave it out")
            if key.split(".")[0] in ("perception", "robot") or key in FORCED:
                raise ConfigError(f"{key} is set by the replay (perception=replay, robot=replay, clock=sim, the recorded task); "
                                  "change the estimator, jacobian, controller or object instead")
            if key in PLUGIN_GROUPS or key in ("controller", "object", "task"):
                base[key] = _group_node(key, value)
            else:
                base = OmegaConf.merge(base, OmegaConf.from_dotlist([f"{key}={value}"]))
        src = str(Path(rec.path).resolve())
        setup = RunSetup.from_dict(rec.setup)
        # a recording whose t = 0 search ran before its loop: the replay searches on that same frame
        pre = [float(v) for m in setup.initial_markers for v in m] if setup.t0_before_loop else []
        base.perception = {"name": "replay", "params": {"source": src, "time_base": "cycle", "pre_loop_markers": pre}}
        base.robot = {"name": "replay", "params": {"source": src}}
        base.clock = "sim"
        base.task.initial = "current"
        base.task.target = "points"
        base.task.target_points = setup.target
        base.task.t0_search = "before_loop" if setup.t0_before_loop else "in_loop"
        base.controller.restart_hold = "always" if setup.restart_hold else "never"  # the recording's holds, in the same cycles
        base.task.max_iterations = len(rec.rows)
        base.task.timeout_s = DAY_S
        base.task.stall_s = DAY_S
        cfg = OmegaConf.merge(OmegaConf.structured(RunConfig), base)
        rc = OmegaConf.to_object(cfg)
    except (OmegaConfBaseException, ValueError, KeyError) as err:
        if isinstance(err, ConfigError):
            raise
        raise ConfigError(" ".join(str(err).split()).split(" full_key")[0]) from None
    assert isinstance(rc, RunConfig)
    validate_run(rc)
    return cfg, rc, run_dir


def _max_diff(a: list[Any] | None, b: list[Any] | None) -> float:
    """Largest |a - b| of two equally shaped nested lists (inf if the shapes differ; NaN = NaN)."""
    import numpy as np

    x = np.asarray(a if a else [], dtype=float)
    y = np.asarray(b if b else [], dtype=float)
    if x.shape != y.shape:
        return math.inf
    if x.size == 0:
        return 0.0
    return float(np.max(_abs_diff(x, y)))


def _abs_diff(x: Any, y: Any) -> Any:
    """|x - y| elementwise for arrays of one shape, NaN = NaN giving 0 and any other NaN inf."""
    import numpy as np

    with np.errstate(invalid="ignore"):  # inf - inf is NaN, made inf below
        d = np.abs(x - y)
    d[np.isnan(x) & np.isnan(y)] = 0.0
    return np.where(np.isnan(d), np.inf, d)


# The record fields a replay compares, read by attribute (a renamed field is a type error here)
_COMPARED: dict[str, Callable[[IterationRecord], list[Any]]] = {
    "gamma_hat": lambda r: r.gamma_hat, "gamma_next": lambda r: r.gamma_next, "commands": lambda r: r.commands}


def _stacked(rows: list[IterationRecord], key: str) -> Any:
    """``rows``' ``key`` values as one array (n_rows, ...), or None when they do not stack (ragged)."""
    import numpy as np

    value = _COMPARED[key]
    try:
        return np.array([value(r) or [] for r in rows], dtype=float)
    except (ValueError, TypeError):
        return None


def _column_diffs(recorded: list[IterationRecord], replayed: list[IterationRecord], key: str) -> tuple[list[float], Any]:
    """(per cycle: :func:`_max_diff` of ``key``, replayed - recorded as one array or None), in one array
    operation over all cycles when every cycle's values have one shape (the usual case: per-row numpy
    costs ~20 us a row), else cycle by cycle."""
    n = min(len(recorded), len(replayed))
    x, y = _stacked(recorded[:n], key), _stacked(replayed[:n], key)
    value = _COMPARED[key]
    if x is None or y is None or x.shape != y.shape:
        return [_max_diff(value(a), value(b)) for a, b in zip(recorded, replayed, strict=False)], None
    if x.size == 0:
        return [0.0] * n, y - x
    import numpy as np

    d = _abs_diff(x, y).reshape(n, -1)
    with np.errstate(invalid="ignore"):
        return d.max(axis=1).tolist(), y - x


def _command_diff(rec: list[Any] | None, rep: list[Any] | None) -> list[Any]:
    """replayed - recorded twists (nested lists), or [] if the shapes differ."""
    import numpy as np

    c_rec = np.asarray(rec or [], dtype=float)
    c_rep = np.asarray(rep or [], dtype=float)
    return (c_rep - c_rec).tolist() if c_rec.shape == c_rep.shape else []


def compare(recorded: list[IterationRecord], replayed: list[IterationRecord]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Per cycle and in total: recorded vs replayed twists (``command_diff``: replayed - recorded, per arm
    v [m/s], ω [rad/s]), Γ̂0, Γ0,k+1, and the cosine of predicted vs measured marker motion (NaN: undefined;
    written as null)."""
    import numpy as np

    diff_max = {k: _column_diffs(recorded, replayed, k) for k in _COMPARED}
    commands = diff_max["commands"][1]
    command_diffs = commands.tolist() if commands is not None else [
        _command_diff(a.commands, b.commands) for a, b in zip(recorded, replayed, strict=False)]
    out: list[dict[str, Any]] = []
    for i, (rec, rep) in enumerate(zip(recorded, replayed, strict=False)):
        exact = all((value(rec) or []) == (value(rep) or []) for value in _COMPARED.values())
        out.append({
            "iteration": rep.iteration, "commands_recorded": rec.commands, "commands_replayed": rep.commands,
            "command_diff": command_diffs[i], "command_diff_max": diff_max["commands"][0][i],
            "gamma_hat_diff_max": diff_max["gamma_hat"][0][i], "gamma_next_diff_max": diff_max["gamma_next"][0][i],
            "identical": exact, "cosine": rep.cosine, "cosine_recorded": rec.cosine,
        })

    def mx(key: str) -> float:
        vals = [r[key] for r in out]
        return max(vals) if vals else math.nan

    def mean(key: str) -> float | None:
        vals = [r[key] for r in out if r[key] is not None and math.isfinite(r[key])]
        return float(np.mean(vals)) if vals else None

    total = {
        "cycles_recorded": len(recorded), "cycles_replayed": len(replayed), "identical_cycles": sum(r["identical"] for r in out),
        "command_diff_max": mx("command_diff_max"), "gamma_hat_diff_max": mx("gamma_hat_diff_max"),
        "gamma_next_diff_max": mx("gamma_next_diff_max"), "mean_cosine": mean("cosine"), "mean_cosine_recorded": mean("cosine_recorded"),
    }
    return out, total


class ReplayedRecords:
    """A sink keeping what the comparison reads of the replayed trial's records (after the run writer,
    which wrote each whole to trace.jsonl), so the comparison need not read the trace back (~0.5 s for a
    minute at 100 Hz). Only those fields are kept: the whole records of a long replay would hold tens of
    thousands of lists that Python's cyclic collector walks again and again while the loop runs.
    :meth:`as_read` gives them as :func:`~dloctl.loop.runfiles.trace_records` of that file would: the
    compared fields' non-finite numbers as the JSON null that reads back as None (:func:`_finite_json`;
    floats round-trip exactly)."""

    def __init__(self) -> None:
        self.kept: list[dict[str, Any]] = []

    def on_start(self, setup: Any) -> None:
        pass

    def on_iteration(self, record: IterationRecord) -> None:
        self.kept.append({"iteration": record.iteration, "cosine": record.cosine,
                          **{k: value(record) for k, value in _COMPARED.items()}})

    def on_end(self, summary: Any) -> None:
        pass

    def as_read(self) -> list[IterationRecord]:
        from dloctl.loop.records import from_row

        return [from_row({**row, **{k: _finite_json(row[k]) for k in _COMPARED}}, partial=True) for row in self.kept]


def _finite_json(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite_json(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite_json(v) for v in obj]
    return obj


def _without_collector(load: Callable[[], _T]) -> _T:
    """``load()`` with Python's cyclic collector paused, then everything that exists frozen out of its
    reach (``gc.freeze``) unless a caller froze already (then its freeze is left as it is): a recording's parsed rows are a large graph of
    dicts and lists, kept for the comparison, that the collector would otherwise walk again and again
    while they are read and while the replayed loop runs (measured: ~1.5 s of a minute's replay).
    Whatever cyclic garbage exists then stays until :func:`replay_main` unfreezes at its end."""
    import gc

    was = gc.isenabled()
    gc.disable()
    try:
        return load()
    finally:
        if was:
            gc.enable()
        if gc.get_freeze_count() == 0:
            gc.freeze()


def replay_main(args: list[str]) -> int:
    """``dloctl replay BAG_OR_RUN [overrides]``; returns the exit code. What the recording's reading froze
    out of the collector's reach (:func:`_without_collector`) is handed back to it at the end, so an
    in-process caller (a test, a notebook) does not keep it for good; a freeze of the caller's own is
    left alone."""
    import gc

    ours = gc.get_freeze_count() == 0  # then whatever is frozen at the end was frozen here
    try:
        return _replay(args)
    finally:
        if ours:
            gc.unfreeze()


def _replay(args: list[str]) -> int:
    if not args or any(a in ("-h", "--help") for a in args):
        print(REPLAY_USAGE)
        return EXIT_OK if args else EXIT_USAGE
    flags = [a for a in args[1:] if a.startswith("-")]
    if flags or args[0].startswith("-"):
        return _fail(f"dloctl replay takes BAG_OR_RUN and key=value arguments only, not {(flags or args)[0]!r}")
    from dloctl.bag.reader import load_rows
    from dloctl.loop.rundir import RunDirLock, check_creatable, check_free
    from dloctl.services import EXIT_INTERRUPTED, _run_locked
    from dloctl.signals import signals_as_interrupt

    try:
        rec = _without_collector(lambda: load_rows(Path(args[0])))
        cfg, rc, run_dir = replay_config(rec, args[1:])
        if run_dir is None:
            stamp = datetime.now().strftime("%Y-%m-%d/%H-%M-%S-%f")
            run_dir = Path("runs") / f"{stamp}_replay_{rc.object.name}_{rc.task.name}_s{rc.seed}"
        check_creatable(run_dir)
        if run_dir.is_dir():
            check_free(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
    except DloctlError as err:
        return _fail(str(err))
    with signals_as_interrupt():
        try:
            lock = RunDirLock(run_dir).acquire()
        except DloctlError as err:
            return _fail(str(err))
        except KeyboardInterrupt:
            return _fail("interrupted", EXIT_INTERRUPTED)
        kept = ReplayedRecords()
        try:
            code = _run_locked(cfg, run_dir, [kept])
        finally:
            lock.release()
    from dloctl.loop.records import from_row

    replayed = kept.as_read()
    recorded = [from_row(row, partial=True) for row in rec.rows]  # a bag of an earlier version may lack keys
    per_cycle, total = compare(recorded, replayed)
    import orjson

    with open(run_dir / "replay.jsonl", "wb") as fh:  # orjson writes NaN and inf as null, as _finite_json does
        fh.writelines(orjson.dumps(row, option=orjson.OPT_APPEND_NEWLINE) for row in per_cycle)
    total["source"] = str(rec.path)
    if rec.truncated:  # a recording cut short (a killed writer): the replay could only go as far as the cut
        last = recorded[-1]
        total["truncated"] = rec.truncated
        total["cut_after_iteration"] = last.iteration
        at = f" (t = {last.time_s:.3f} s)" if math.isfinite(last.time_s) else ""
        print(f"dloctl: {rec.truncated}: the replay ended at the cut, after recorded cycle {last.iteration}{at}")
    (run_dir / "replay.json").write_text(json.dumps(_finite_json(total), indent=2), encoding="utf-8")
    print(f"dloctl: replayed {total['cycles_replayed']} of {total['cycles_recorded']} recorded cycles -> {run_dir}: "
          f"{total['identical_cycles']} identical (Γ̂0, Γ0,k+1, twists); largest differences: twist {total['command_diff_max']:.3g}, "
          f"Γ̂0 {total['gamma_hat_diff_max']:.3g}, Γ0,k+1 {total['gamma_next_diff_max']:.3g}; mean cosine "
          f"{total['mean_cosine'] if total['mean_cosine'] is not None else float('nan'):.3f} "
          f"(recorded {total['mean_cosine_recorded'] if total['mean_cosine_recorded'] is not None else float('nan'):.3f})")
    if code in (EXIT_USAGE, EXIT_INTERRUPTED, EXIT_INTERNAL):
        return code
    return EXIT_OK if total["cycles_replayed"] == total["cycles_recorded"] else 3
