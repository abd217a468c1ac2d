"""Run directories on disk, followed while another process writes them; no Textual here.

A run directory holds ``setup.json`` (written at start), ``trace.jsonl`` (one JSON line per iteration,
appended and flushed), ``summary.json`` (written atomically at the end) and, while a process owns it,
``.lock`` (:mod:`dloctl.loop.rundir`: removed after the summary is written, so a lock whose process is
gone and no summary means that process died). A battery is a directory whose subdirectories are run
directories (a Hydra sweep directory); ``<trial>.partial-<n>`` directories (unfinished runs a resume
moved aside) are not among its trials.
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dloctl.loop.records import IterationRecord, RunSetup, TrialSummary, from_row
from dloctl.loop.runfiles import read_setup, read_summary

__all__ = ["TraceFollower", "OwnerState", "is_run_dir", "is_battery", "battery_trials", "newest_run", "config_timeout_s"]

RUN_FILES = ("trace.jsonl", "summary.json")


def is_run_dir(path: Path) -> bool:
    return path.is_dir() and any((path / f).is_file() for f in (*RUN_FILES, "setup.json"))


_PARTIAL = re.compile(r"\.partial-\d+$")


@dataclass(frozen=True)
class OwnerState:
    """Who owns a run directory: ``pid`` and whether that process is alive (a lock from another host
    counts as alive: it cannot be checked from here)."""

    pid: int
    alive: bool


def _natural(path: Path) -> list[Any]:
    """trial_2 before trial_10."""
    return [int(p) if p.isdigit() else p for p in re.split(r"(\d+)", path.name)]


def battery_trials(path: Path) -> list[Path]:
    """The run directories directly under ``path``, in natural order of their names."""
    if not path.is_dir():
        return []
    subdirs = [p for p in path.iterdir()
               if p.is_dir() and not p.name.startswith(".") and not _PARTIAL.search(p.name) and is_run_dir(p)]
    return sorted(subdirs, key=_natural)


def is_battery(path: Path) -> bool:
    """A directory of run directories, or a Hydra sweep directory whose first trial has not started."""
    return path.is_dir() and not is_run_dir(path) and (bool(battery_trials(path)) or (path / "multirun.yaml").is_file())


def newest_run(root: Path) -> Path | None:
    """The directory under ``root`` (searched recursively) holding the most recently written
    ``trace.jsonl`` or ``summary.json``; None when there is none."""
    best: tuple[float, Path] | None = None
    if not root.is_dir():
        return None
    for dirpath, _dirs, files in os.walk(root):
        for name in RUN_FILES:
            if name in files:
                try:
                    mtime = os.stat(os.path.join(dirpath, name)).st_mtime
                except OSError:  # removed while we looked
                    continue
                if best is None or mtime > best[0]:
                    best = (mtime, Path(dirpath))
    return None if best is None else best[1]


def config_timeout_s(run_dir: Path) -> float:
    """``task.timeout_s`` [s] of the run's resolved ``config.yaml`` (written by ``dloctl run``); NaN when
    there is none, or it cannot be read (a run written by a test, a corrupt file)."""
    import yaml

    try:
        cfg = yaml.safe_load((Path(run_dir) / "config.yaml").read_text(encoding="utf-8"))
        return float(cfg["task"]["timeout_s"])
    except (OSError, ValueError, TypeError, KeyError, yaml.YAMLError):
        return math.nan


class TraceFollower:
    """Incremental reader of one run directory.

    Each :meth:`poll` reads only the bytes appended to ``trace.jsonl`` since the last one; a line not yet
    terminated by a newline (being written, or torn by a killed run) waits for the next poll. What it
    reads is typed: the setup a :class:`RunSetup`, the rows :class:`IterationRecord` (a row lacking keys
    reads with them unknown: :func:`~dloctl.loop.records.from_row`'s ``partial``), the summary a
    :class:`TrialSummary`.
    """

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.setup: RunSetup | None = None
        self.summary: TrialSummary | None = None
        self.summary_problems: list[str] = []  # why an existing summary.json was not taken (corrupt)
        self.rows_read = 0
        self.last_row: IterationRecord | None = None
        self.trace_mtime: float | None = None  # wall-clock time of the last write to the trace [s]
        self.timeout_s = math.nan  # task.timeout_s of the run's config.yaml [s], read with the setup
        self._offset = 0
        self._partial = b""

    def poll(self, parse: bool = True) -> list[IterationRecord]:
        """New trace rows since the last poll (``parse=False``: only the last one is parsed, into
        ``last_row``, and none are returned; cheap for a table of many trials)."""
        if self.setup is None:
            self.setup = read_setup(self.run_dir / "setup.json")
            if self.setup is not None:
                self.timeout_s = config_timeout_s(self.run_dir)
        rows = self._read_trace(parse)
        if self.summary is None and self.refresh_summary() is not None:
            rows += self._read_trace(parse)  # the writer closed the trace before the summary: read its tail
        return rows

    def owner(self) -> OwnerState | None:
        """The run directory's lock owner now (None: no lock, e.g. a run from before locks, or ended)."""
        from dloctl.loop.rundir import owner

        info = owner(self.run_dir)
        return None if info is None else OwnerState(info.pid, info.is_alive())

    def refresh_summary(self) -> TrialSummary | None:
        """Load ``summary.json`` if it has appeared (it is written atomically, at the very end)."""
        if self.summary is None:
            self.summary, self.summary_problems, _ = read_summary(self.run_dir / "summary.json")
        return self.summary

    def _read_trace(self, parse: bool) -> list[IterationRecord]:
        path = self.run_dir / "trace.jsonl"
        try:
            st = path.stat()
            if st.st_size < self._offset:  # rewritten from scratch: start over
                self._offset, self._partial = 0, b""
            if st.st_size == self._offset:
                return []
            with open(path, "rb") as fh:
                fh.seek(self._offset)
                data = fh.read()
            self.trace_mtime = st.st_mtime
        except OSError:
            return []
        self._offset += len(data)
        data = self._partial + data
        cut = data.rfind(b"\n") + 1
        self._partial = data[cut:]
        lines = [ln for ln in data[:cut].split(b"\n") if ln.strip()]
        self.rows_read += len(lines)
        todo = lines if parse else lines[-1:]
        rows = []
        for ln in todo:
            try:
                row = json.loads(ln)
                if isinstance(row, dict):
                    rows.append(from_row(row, partial=True))
            except (ValueError, TypeError):  # a corrupt line: skip it, keep following
                continue
        if rows:
            self.last_row = rows[-1]
        return rows if parse else []
