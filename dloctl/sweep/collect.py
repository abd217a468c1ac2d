"""Read a sweep back from its run directories alone (no battery file, no launcher state).

A trial directory is any subdirectory holding ``summary.json``, ``setup.json`` or Hydra's ``.hydra``;
without a summary it is reported ``incomplete``. ``sweep.json``, when present, only names the sweep
and carries the repeatability reference's target shape (a trial given ``task.target=points`` has no
target shape of its own).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from dloctl.loop.records import read_trace

__all__ = ["TrialRun", "SweepRuns", "load_sweep", "find_trial_dirs", "TRACE_COLUMNS"]

# the trace columns the report uses (a trace row also holds poses, Γ0 and markers: not loaded)
TRACE_COLUMNS = ("iteration", "time_s", "mean_error_mm", "max_error_mm", "cosine", "updated", "held")


@dataclass
class TrialRun:
    name: str
    path: Path
    summary: dict[str, Any] | None
    setup: dict[str, Any] | None
    shapes: dict[str, Any] | None
    trace: pd.DataFrame

    @property
    def seed(self) -> int | None:
        for src in (self.summary, self.setup):
            if src and src.get("seed") is not None:
                return int(src["seed"])
        m = re.search(r"_s(\d+)$", self.name)
        return int(m.group(1)) if m else None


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
                if src and src.get("object"):
                    return str(src["object"])
        return str(self.meta.get("object", ""))


def _json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _trace(path: Path) -> pd.DataFrame:
    rows = read_trace(str(path)) if path.is_file() else []
    keys = rows[0].keys() if rows else []
    cols = [c for c in keys if c in TRACE_COLUMNS or (c.startswith("t_") and c.endswith("_ms"))]
    df = pd.DataFrame([{c: r.get(c) for c in cols} for r in rows], columns=cols)
    for c in cols:
        if c not in ("updated", "held"):
            df[c] = pd.to_numeric(df[c], errors="coerce")  # NaN is written as null
    return df


def find_trial_dirs(sweep_dir: Path) -> list[Path]:
    out = []
    for d in sorted(Path(sweep_dir).iterdir()):
        if d.is_dir() and any((d / f).exists() for f in ("summary.json", "setup.json", ".hydra")):
            out.append(d)
    return out


def load_trial(path: Path) -> TrialRun:
    return TrialRun(path.name, path, _json(path / "summary.json"), _json(path / "setup.json"),
                    _json(path / "shapes.json"), _trace(path / "trace.jsonl"))


def load_sweep(sweep_dir: str | Path) -> SweepRuns:
    """Every trial of ``sweep_dir``, ordered by seed. A single run directory is a sweep of one."""
    path = Path(sweep_dir)
    if not path.is_dir():
        from dloctl.errors import ConfigError

        raise ConfigError(f"{str(path)!r} is not a directory")
    dirs = [path] if (path / "summary.json").exists() else find_trial_dirs(path)
    trials = [load_trial(d) for d in dirs]
    trials.sort(key=lambda t: (t.seed is None, t.seed if t.seed is not None else 0, t.name))
    return SweepRuns(path, path.name, _json(path / "sweep.json") or {}, trials)
