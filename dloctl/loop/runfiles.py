"""The checked readers of a run directory (every consumer reads runs through them: the report, the
sweep's resume and progress, the monitor): never a traceback. The files' types are
:mod:`dloctl.loop.records` (``RunSetup``, ``IterationRecord``, ``TrialSummary``).

A trial is *corrupt* when its files contradict what the run writer guarantees:

- ``summary.json`` is not a JSON object, misses one of the keys every summary has, or holds a value of
  the wrong type (a status that is not one of :data:`STATUSES`, a count that is not a non-negative
  integer, an error that is not a number or null);
- ``trace.jsonl`` has a line in the middle that is not a JSON object, or its iterations are not
  0, 1, 2, ... (an iteration repeats or one is missing: two writers, or lost lines);
- ``trace.jsonl`` ends in a torn line (no newline, or not JSON) while ``summary.json`` exists: the writer
  closes the trace before it writes the summary, so a finished trial never has one. Without a summary a
  torn last line is what a running or killed trial leaves: that trial is incomplete, not corrupt.

Each problem is one short sentence naming the file and what is wrong with it.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dloctl.loop.records import (
    STATUSES,
    IterationRecord,
    RunSetup,
    TrialSummary,
    derive_summary_rates,
    from_row,
    schema_problems,
    upgrade_summary,
)

__all__ = [
    "STATUSES",
    "TrialCheck",
    "summary_problems",
    "read_summary",
    "read_setup",
    "read_trace_checked",
    "check_trial_dir",
    "trace_records",
]



@dataclass
class TrialCheck:
    """What :func:`check_trial_dir` found: the summary (None: missing or corrupt), the trace rows read
    (complete lines only, as on disk: the report's frames are built from them,
    :func:`dloctl.sweep.collect.trace_frame`; :func:`trace_records` types them), and the problems that
    make the trial corrupt (empty: not corrupt)."""

    summary: TrialSummary | None
    rows: list[dict[str, Any]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    summary_exists: bool = False

    @property
    def corrupt(self) -> bool:
        return bool(self.problems)


def summary_problems(data: Any) -> list[str]:
    """Why ``data`` (a parsed summary.json, older key names allowed) is not a valid summary; empty when
    it is. One line per key, naming it and what would be valid: the schema is :class:`TrialSummary`'s
    fields (:func:`dloctl.loop.records.schema_problems`) and its status one of :data:`STATUSES`."""
    if not isinstance(data, dict):
        return [f"summary.json holds a JSON {type(data).__name__}, not an object"]
    data = upgrade_summary(data)
    out = schema_problems(TrialSummary, data, "summary.json")
    if isinstance(data.get("status"), str) and data["status"] not in STATUSES:
        out.append(f"summary.json: status {data['status']!r} is not one of {', '.join(STATUSES)}")
    return out


def _json_of(path: Path, name: str) -> tuple[Any, list[str], bool]:
    """(the parsed file, why it could not be read, whether it exists)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        return None, [], False
    except (OSError, UnicodeDecodeError) as err:
        return None, [f"{name} cannot be read ({type(err).__name__}: {err})"], True
    try:
        return json.loads(text), [], True
    except ValueError as err:
        return None, [f"{name} is not valid JSON ({err})"], True


def read_summary(path: Path) -> tuple[TrialSummary | None, list[str], bool]:
    """(the summary, its problems, whether the file exists). The summary is None when the file is
    missing, unreadable or has any problem (:func:`summary_problems`, or a newer schema version). An
    older file reads: its key names are mapped (``upgrade_summary``) and the rates it lacks derived
    (:func:`~dloctl.loop.records.derive_summary_rates`)."""
    data, problems, exists = _json_of(path, "summary.json")
    if problems or not exists:
        return None, problems, exists
    problems = summary_problems(data)
    if problems:
        return None, problems, True
    try:  # the schema version (the keys and types are checked above)
        return TrialSummary.from_dict(derive_summary_rates(data)), [], True
    except (TypeError, ValueError) as err:
        return None, [f"summary.json: {err}"], True


def read_setup(path: Path) -> RunSetup | None:
    """setup.json, typed: None while it is missing or half written, when it does not check (a key of
    :class:`~dloctl.loop.records.RunSetup` missing or of the wrong type) or was written by a newer
    dloctl (``schema_version`` above :data:`~dloctl.loop.records.SCHEMA_VERSION`). An older file reads,
    the keys it lacks at their defaults."""
    data, problems, exists = _json_of(path, "setup.json")
    if problems or not exists or not isinstance(data, dict) or schema_problems(RunSetup, data, "setup.json"):
        return None
    try:
        return RunSetup.from_dict(data)
    except (TypeError, ValueError):
        return None


def trace_records(rows: list[dict[str, Any]]) -> list[IterationRecord]:
    """The typed records of trace rows (:func:`~dloctl.loop.records.from_row`); raises ``ValueError``
    naming the first missing key."""
    return [from_row(row) for row in rows]


_ITERATION_PREFIX = re.compile(rb'^\{"iteration": (\d+), ')  # how the run writer's rows begin


def _row_of(line: bytes, parse: bool) -> dict[str, Any] | None:
    """The row on ``line`` (None: not a JSON object). Without ``parse``, a line that begins as the run
    writer's rows do is taken on its prefix (only its iteration), so a resume checks a trace quickly."""
    if not parse:
        m = _ITERATION_PREFIX.match(line)
        if m and line.rstrip().endswith(b"}"):
            return {"iteration": int(m.group(1))}
    try:
        row = json.loads(line)
    except ValueError:
        return None
    return row if isinstance(row, dict) else None


def read_trace_checked(path: Path, finished: bool, parse: bool = True) -> tuple[list[dict[str, Any]], list[str]]:
    """(the trace's complete rows, its problems). ``finished``: the trial has a summary, so a torn last
    line is a problem (see the module docstring). A missing trace has no rows and no problem. Without
    ``parse`` the rows hold only their iteration (see :func:`_row_of`)."""
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        return [], []
    except OSError as err:
        return [], [f"trace.jsonl cannot be read ({type(err).__name__}: {err})"]
    lines = data.split(b"\n")
    tail = lines.pop()  # b"" when the file ends with a newline, else the torn last line
    rows: list[dict[str, Any]] = []
    problems: list[str] = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        row = _row_of(line, parse)
        if row is None:
            problems.append(f"trace.jsonl line {number} is not a JSON object")
            return rows, problems
        rows.append(row)
    if tail.strip() and finished:
        problems.append(f"trace.jsonl ends in a truncated line (line {len(rows) + 1}) although summary.json exists")
    problems += _iteration_problems(rows)
    return rows, problems


def _iteration_problems(rows: list[dict[str, Any]]) -> list[str]:
    """The iterations must be 0, 1, 2, ...: one problem for the first place where they are not."""
    for expected, row in enumerate(rows):
        it = row.get("iteration")
        if not isinstance(it, int) or isinstance(it, bool):
            return [f"trace.jsonl line {expected + 1}: 'iteration' is {it!r}, not an integer"]
        if it != expected:
            what = "repeats" if it < expected else "skips"
            return [f"trace.jsonl is not contiguous: it {what} at line {expected + 1} "
                    f"(iteration {it} where {expected} was due)"]
    return []


def check_trial_dir(trial_dir: Path, trace: bool = True, parse: bool = True) -> TrialCheck:
    """Read and check ``trial_dir``'s summary.json and (``trace``) trace.jsonl (``parse``: every row
    parsed whole, as the report needs them; else only checked, see :func:`read_trace_checked`)."""
    summary, problems, exists = read_summary(Path(trial_dir) / "summary.json")
    rows: list[dict[str, Any]] = []
    if trace:
        rows, trace_problems = read_trace_checked(Path(trial_dir) / "trace.jsonl", finished=exists, parse=parse)
        problems = problems + trace_problems
    return TrialCheck(summary, rows, problems, exists)
