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
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dloctl.loop.records import SCHEMA_VERSION, TrialSummary, upgrade_summary

__all__ = [
    "STATUSES",
    "REQUIRED_SUMMARY_KEYS",
    "TrialCheck",
    "summary_problems",
    "read_summary",
    "read_setup",
    "read_trace_checked",
    "check_trial_dir",
]

STATUSES = ("converged", "not_converged", "safety_stop", "error", "interrupted")
# the fields every TrialSummary writes (its fields without a default)
REQUIRED_SUMMARY_KEYS = ("status", "reason", "iterations", "final_mean_error_mm", "final_max_error_mm",
                         "initial_mean_error_mm", "time_to_1mm_s", "duration_s", "wall_s")
_NUMBERS = ("final_mean_error_mm", "final_max_error_mm", "initial_mean_error_mm", "time_to_1mm_s", "duration_s",
            "wall_s", "mean_cosine", "stiffness_scale", "loop_rate_hz", "compute_rate_hz", "cycle_rate_hz",
            "wall_rate_hz")  # a number, or null for NaN / not measured
_COUNTS = ("iterations", "held_cycles", "fold_guard_cycles", "fold_barrier_cycles", "seed")  # integers >= 0
_TEXTS = ("status", "reason", "object", "task", "traceback")


@dataclass
class TrialCheck:
    """What :func:`check_trial_dir` found: the summary (None: missing or corrupt), the trace rows read
    (complete lines only), and the problems that make the trial corrupt (empty: not corrupt)."""

    summary: dict[str, Any] | None
    rows: list[dict[str, Any]] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    summary_exists: bool = False

    @property
    def corrupt(self) -> bool:
        return bool(self.problems)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and not (isinstance(v, float) and math.isinf(v))


def summary_problems(data: Any) -> list[str]:
    """Why ``data`` (a parsed summary.json) is not a valid summary; empty when it is."""
    if not isinstance(data, dict):
        return [f"summary.json holds a JSON {type(data).__name__}, not an object"]
    out = [f"summary.json misses {key!r}" for key in REQUIRED_SUMMARY_KEYS if key not in data]
    for key in _TEXTS:
        if key in data and not isinstance(data[key], str):
            out.append(f"summary.json: {key!r} is {data[key]!r}, not text")
    if isinstance(data.get("status"), str) and data["status"] not in STATUSES:
        out.append(f"summary.json: status {data['status']!r} is not one of {', '.join(STATUSES)}")
    for key in _COUNTS:
        if key in data and not (_is_int(data[key]) and data[key] >= 0):
            out.append(f"summary.json: {key!r} is {data[key]!r}, not an integer >= 0")
    for key in _NUMBERS:
        if key in data and data[key] is not None and not _is_number(data[key]):
            out.append(f"summary.json: {key!r} is {data[key]!r}, not a number or null")
    if "snaps" in data and data["snaps"] is not None and not (_is_int(data["snaps"]) and data["snaps"] >= 0):
        out.append(f"summary.json: 'snaps' is {data['snaps']!r}, not an integer >= 0 or null")
    return out


def read_summary(path: Path) -> tuple[dict[str, Any] | None, list[str], bool]:
    """(the summary, its problems, whether the file exists). The summary is None when the file is
    missing, unreadable or has any problem."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        return None, [], False
    except (OSError, UnicodeDecodeError) as err:
        return None, [f"summary.json cannot be read ({type(err).__name__}: {err})"], True
    try:
        data = json.loads(text)
    except ValueError as err:
        return None, [f"summary.json is not valid JSON ({err})"], True
    problems = summary_problems(data)
    if not problems:
        try:  # the typed reader has the last word (schema version, required fields)
            TrialSummary.from_dict(data)
        except (TypeError, ValueError) as err:
            problems = [f"summary.json: {err}"]
    return (None if problems else upgrade_summary(data)), problems, True


def read_setup(path: Path) -> dict[str, Any] | None:
    """setup.json as a mapping: None while it is missing or half written, or when it was written by a
    newer dloctl (``schema_version`` above :data:`~dloctl.loop.records.SCHEMA_VERSION`). Keys are as
    :class:`~dloctl.loop.records.RunSetup` names them; a consumer that needs the typed form calls
    ``RunSetup.from_dict`` (older files lack some keys, which it fills with their defaults)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if not isinstance(data, dict):
        return None
    version = data.get("schema_version", 0)
    return data if isinstance(version, int) and version <= SCHEMA_VERSION else None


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
