"""Read a sweep back from its run directories alone (no battery file, no launcher state).

A trial directory is any subdirectory holding ``summary.json``, ``setup.json`` or Hydra's ``.hydra``
(not a hidden one, and not a ``<trial>.partial-<n>`` directory a resume moved aside); without a summary
it is reported ``incomplete``. What is read is checked (:mod:`dloctl.sweep.validate`): a trial whose
summary or trace is corrupt keeps its problems in :attr:`TrialRun.problems`, and neither its summary
nor its trace nor its shapes are used. ``sweep.json``, when present, only names the sweep
and carries the repeatability reference's target shape (a trial given ``task.target=points`` has no
target shape of its own).
"""

from __future__ import annotations

import json
import re
from collections.abc import Collection
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from dloctl.loop.records import RunSetup, TrialSummary
from dloctl.loop.runfiles import check_trial_dir, read_setup

__all__ = ["TrialRun", "SweepRuns", "load_sweep", "load_trial", "find_trial_dirs", "is_partial_dir", "TRACE_COLUMNS",
           "trace_frame"]

# the trace columns the report uses (a trace row also holds poses, Γ0 and markers: not loaded)
TRACE_COLUMNS = ("iteration", "time_s", "mean_error_mm", "max_error_mm", "cosine", "updated", "held", "hold_reason",
                 "period_s", "overrun", "frame_latency_ms", "command_latency_ms", "frame_seq")
# a real robot's status (``robot_status``) per cycle, flattened: the arms' command skew and their lowest
# control success rate (libfranka's), when the robot reports them
STATUS_COLUMNS = {"command_skew_ms": "command_skew_ms", "success_rate": "success_rate_min"}
# an observing Jacobian's status (``jacobian_status``) per cycle, flattened (jacobian=adaptive)
JACOBIAN_COLUMNS = {"weight": "jacobian_weight", "trust": "jacobian_trust", "model_error": "model_prediction_error",
                    "corrected_error": "corrected_prediction_error"}


@dataclass
class TrialRun:
    """One trial directory as read back: its typed summary and setup (None: missing, or not checking),
    ``shapes.json``'s mapping (positions [m], world frame) and the trace's report columns
    (:func:`trace_frame`)."""

    name: str
    path: Path
    summary: TrialSummary | None
    setup: RunSetup | None
    shapes: dict[str, Any] | None
    trace: pd.DataFrame
    problems: list[str] = field(default_factory=list)  # why the trial is corrupt (empty: it is not)

    @property
    def corrupt(self) -> bool:
        return bool(self.problems)

    @property
    def seed(self) -> int | None:
        """The trial's seed: setup.json's (a key every setup has), else the directory's ``_s<seed>``, else the
        summary's (a field with a default: a summary written without it reads as seed 0)."""
        if self.setup is not None:
            return self.setup.seed
        m = re.search(r"_s(\d+)$", self.name)
        if m:
            return int(m.group(1))
        return None if self.summary is None else self.summary.seed


@dataclass
class SweepRuns:
    path: Path
    name: str
    meta: dict[str, Any]
    trials: list[TrialRun] = field(default_factory=list)

    @property
    def object(self) -> str:
        for t in self.trials:
            for src in (t.summary, t.setup):
                if src is not None and src.object:
                    return src.object
        return str(self.meta.get("object", ""))


def _json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _status_value(status: Any, key: str) -> float | None:
    v = status.get(key) if isinstance(status, dict) else None
    if isinstance(v, list):
        vals = [float(x) for x in v if isinstance(x, int | float)]
        return min(vals) if vals else None
    return float(v) if isinstance(v, int | float) else None


def trace_frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    """The report's frame of trace rows (the on-disk mappings, :func:`dloctl.loop.records.to_row`): one
    row per iteration, the columns :data:`TRACE_COLUMNS`, the per-phase timings ``t_<phase>_ms`` [ms] and
    the robot's and the Jacobian's status flattened (:data:`STATUS_COLUMNS`, :data:`JACOBIAN_COLUMNS`);
    ``null`` is NaN. The one place that names trace columns for the report."""
    keys = rows[0].keys() if rows else []
    cols = [c for c in keys if c in TRACE_COLUMNS or (c.startswith("t_") and c.endswith("_ms"))]
    df = pd.DataFrame([{c: r.get(c) for c in cols} for r in rows], columns=cols)
    for c in cols:
        if c not in ("updated", "held", "overrun", "hold_reason"):
            df[c] = pd.to_numeric(df[c], errors="coerce")  # NaN is written as null
    for field_name, columns in (("robot_status", STATUS_COLUMNS), ("jacobian_status", JACOBIAN_COLUMNS)):
        if rows and isinstance(rows[0].get(field_name), dict) and rows[0][field_name]:
            for key, col in columns.items():
                vals = [_status_value(r.get(field_name), key) for r in rows]
                if any(v is not None for v in vals):
                    df[col] = pd.to_numeric(pd.Series(vals, dtype=object), errors="coerce")
    return df


_PARTIAL = re.compile(r"\.partial-\d+$")


def is_partial_dir(path: Path) -> bool:
    """A trial directory a resume moved aside (``<trial>.partial-<n>``): kept, never reported."""
    return bool(_PARTIAL.search(Path(path).name))


def find_trial_dirs(sweep_dir: Path) -> list[Path]:
    out = []
    for d in sorted(Path(sweep_dir).iterdir()):
        if d.name.startswith(".") or is_partial_dir(d):
            continue
        if d.is_dir() and any((d / f).exists() for f in ("summary.json", "setup.json", ".hydra")):
            out.append(d)
    return out


def load_trial(path: Path) -> TrialRun:
    """One trial directory, checked: a corrupt trial has ``problems`` and no summary, trace or shapes."""
    check = check_trial_dir(path)
    setup = read_setup(path / "setup.json")
    if check.corrupt:
        return TrialRun(path.name, path, None, setup, None, trace_frame([]), check.problems)
    return TrialRun(path.name, path, check.summary, setup, _json(path / "shapes.json"), trace_frame(check.rows))


RUN_FILES = ("summary.json", "setup.json", "trace.jsonl")


def _is_run_dir(path: Path) -> bool:
    return any((path / f).is_file() for f in RUN_FILES)


def _sweeps_below(path: Path, depth: int = 2, limit: int = 3) -> list[Path]:
    """Up to ``limit`` directories at most ``depth`` levels below ``path`` that hold run directories."""
    found: list[Path] = []
    level = [path]
    for _ in range(depth):
        nxt = []
        for d in level:
            try:
                subdirs = sorted(p for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))
            except OSError:
                continue
            for sub in subdirs:
                if (sub / "sweep.json").is_file() or find_trial_dirs(sub):
                    found.append(sub)
                    if len(found) >= limit:
                        return found
                else:
                    nxt.append(sub)
        level = nxt
    return found


def _no_runs(path: Path) -> str:
    below = _sweeps_below(path)
    if below:
        names = ", ".join(str(p) for p in below)
        return (f"{str(path)!r} holds no run directories itself; give a sweep or run directory below it, e.g. {names}")
    return (f"{str(path)!r} holds no runs (no subdirectory with summary.json, setup.json or .hydra); "
            "give a sweep directory (runs/sweeps/<sweep>) or a run directory")


def load_sweep(sweep_dir: str | Path, seeds: Collection[int] | None = None) -> SweepRuns:
    """Every trial of ``sweep_dir`` (only those of ``seeds`` when given: a sweep directory keeps every
    seed range run into it), ordered by seed. A single run directory is a sweep of one. Raises
    ConfigError when ``sweep_dir`` is not a directory or holds no runs (``runs/`` itself), or none of
    ``seeds``."""
    from dloctl.errors import ConfigError

    path = Path(sweep_dir)
    if not path.is_dir():
        raise ConfigError(f"{str(path)!r} is not a directory")
    dirs = [path] if _is_run_dir(path) else find_trial_dirs(path)
    if not dirs:
        raise ConfigError(_no_runs(path))
    trials = [load_trial(d) for d in dirs]
    if seeds is not None:
        wanted = set(seeds)
        trials = [t for t in trials if t.seed in wanted]
        if not trials:
            from dloctl.sweep.paper import seed_ranges

            raise ConfigError(f"{str(path)!r} holds no trial of seeds {seed_ranges(sorted(wanted))}")
    trials.sort(key=lambda t: (t.seed is None, t.seed if t.seed is not None else 0, t.name))
    return SweepRuns(path, path.name, _json(path / "sweep.json") or {}, trials)
