"""Sinks of the loop: the run directory writer and the console progress printer.

The loop calls ``on_start(setup)`` (a :class:`~dloctl.loop.records.RunSetup`), ``on_iteration(record)``
(an :class:`~dloctl.loop.records.IterationRecord`) and ``on_end(summary)`` (a
:class:`~dloctl.loop.records.TrialSummary`), all typed, so a sink that reads a renamed field is a type
error; it never waits on a sink for more than a write; slow displays drop frames, never cycles.
"""

from __future__ import annotations

import contextlib
import errno
import os
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any, BinaryIO, Protocol, TextIO

from dloctl.loop.records import IterationRecord, RunSetup, TrialSummary, _clean, row_json
from dloctl.loop.rundir import RunWriteError, atomic_write_json, atomic_write_text

__all__ = ["Sink", "RunWriter", "ConsoleSink"]


class Sink(Protocol):
    """What the loop feeds: the trial's setup once, every cycle's record, the summary once."""

    def on_start(self, setup: RunSetup) -> None: ...

    def on_iteration(self, record: IterationRecord) -> None: ...

    def on_end(self, summary: TrialSummary) -> None: ...


class RunWriter:
    """The run directory's files: ``setup.json`` at start, ``trace.jsonl`` per iteration, ``summary.json``.

    ``setup.json``, ``summary.json`` and ``write_extra``'s files are replaced atomically (a reader sees
    the whole old file or the whole new one). ``trace.jsonl`` starts empty (a new run in a reused
    directory does not append to the old trace; a stale ``summary.json`` is removed at start) and gets
    one complete line per iteration, written unbuffered so a killed run keeps every completed iteration.
    A failed write (disk full, I/O error) cuts the trace back to its last complete line, closes it and
    raises ``RunWriteError`` naming the file and the OS error; later iterations are not written.
    """

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.trace_path = self.run_dir / "trace.jsonl"
        self._trace: BinaryIO | None = None
        self._good_bytes = 0  # length of the trace's complete lines
        self._lines = 0
        self.last_summary: TrialSummary | None = None  # what on_end last wrote

    @property
    def lines_written(self) -> int:
        """Complete lines (iterations) in this run's trace so far."""
        return self._lines

    def on_start(self, setup: RunSetup | Mapping[str, Any]) -> None:
        """Write ``setup.json`` (``setup.to_dict()``), remove a stale summary, open an empty trace.
        The writer reads no field of the setup, so it also takes setup.json's mapping as it is (a tool
        or test that writes a run directory by hand); the loop passes a ``RunSetup``. Raises
        RunWriteError."""
        doc = setup.to_dict() if isinstance(setup, RunSetup) else _clean(dict(setup))
        atomic_write_json(self.run_dir / "setup.json", doc)
        with contextlib.suppress(FileNotFoundError):
            (self.run_dir / "summary.json").unlink()
        try:
            self._trace = open(self.trace_path, "wb", buffering=0)  # noqa: SIM115  # closed in on_end or on a failed write
        except OSError as err:
            raise RunWriteError(f"cannot create {self.trace_path}: {err.strerror or err}") from None
        self._good_bytes = self._lines = 0

    def on_iteration(self, record: IterationRecord) -> None:
        if self._trace is None:
            return
        line = row_json(record)
        data = memoryview(line)
        try:
            while data:
                n = self._trace.write(data)
                if not n:  # a raw write that writes nothing and raises nothing: treat as a full disk
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                data = data[n:]
        except OSError as err:
            self._cut_trace()
            raise RunWriteError(
                f"cannot append to {self.trace_path}: {err.strerror or err}; the trace keeps its {self._lines} complete lines"
            ) from None
        self._good_bytes += len(line)
        self._lines += 1

    def _cut_trace(self) -> None:
        """Close the trace and truncate it to its last complete line (best effort: the disk may be gone)."""
        trace, self._trace = self._trace, None
        if trace is not None:
            with contextlib.suppress(OSError):
                trace.close()
        with contextlib.suppress(OSError):
            os.truncate(self.trace_path, self._good_bytes)

    def write_extra(self, name: str, data: dict[str, Any]) -> None:
        """Write ``run_dir/name`` (a plain file name) as JSON, atomically. Raises RunWriteError."""
        if Path(name).name != name or name in ("", ".", ".."):
            raise ValueError(f"write_extra: name must be a file name inside the run dir, got {name!r}")
        atomic_write_json(self.run_dir / name, _clean(data))

    def on_end(self, summary: TrialSummary) -> None:
        """Close the trace and write ``summary.json`` atomically. Raises RunWriteError."""
        if self._trace is not None:
            trace, self._trace = self._trace, None
            with contextlib.suppress(OSError):
                trace.close()
        atomic_write_text(self.run_dir / "summary.json", summary.to_json())
        self.last_summary = summary


class ConsoleSink:
    """One progress line at most every ``period_s`` of wall time, and the summary at the end."""

    def __init__(self, stream: TextIO | None = None, period_s: float = 0.25) -> None:
        self.stream = stream or sys.stdout
        self.period_s = period_s
        self._last = -1e9

    def on_start(self, setup: RunSetup) -> None:
        print(
            f"dloctl: {setup.object} / {setup.task} seed {setup.seed}: "
            f"{setup.n_markers} markers, initial mean error {setup.initial_mean_error_mm:.1f} mm"
            f" -> run dir {setup.run_dir}",
            file=self.stream,
            flush=True,
        )

    def on_iteration(self, record: IterationRecord) -> None:
        now = time.perf_counter()
        if now - self._last < self.period_s:
            return
        self._last = now
        # compute rate: 1 / the cycle's time without the robot step (in simulation that step is the plant)
        cyc = record.timing_ms.get("cycle", float("nan")) - record.timing_ms.get("robot", 0.0)
        rate = 1e3 / cyc if cyc and cyc == cyc and cyc > 0 else float("nan")
        print(
            f"  it {record.iteration:5d}  t {record.time_s:6.2f} s  mean {record.mean_error_mm:8.3f} mm  "
            f"max {record.max_error_mm:8.3f} mm  compute {rate:7.0f} Hz  sigma_min {record.sigma_min:.3g}"
            + ("  HOLD " + record.hold_reason if record.held else ""),
            file=self.stream,
            flush=True,
        )

    def on_end(self, summary: TrialSummary) -> None:
        t1 = f"first below 1 mm at {summary.time_to_1mm_s:.2f} s" if summary.time_to_1mm_s is not None else "never below 1 mm"
        print(
            f"dloctl: {summary.status} after {summary.iterations} iterations ({summary.duration_s:.2f} s on the loop clock, "
            f"{summary.wall_s:.2f} s wall): final mean {summary.final_mean_error_mm:.3f} mm, max "
            f"{summary.final_max_error_mm:.3f} mm, {t1}, compute {summary.compute_rate_hz:.0f} Hz, "
            f"{summary.cycle_rate_hz:.0f} cycles/s on the {summary.clock} clock"
            + (f" ({summary.overruns} overruns, period jitter {summary.period_jitter_ms:.2f} ms)" if summary.clock == "realtime" else "")
            + (f" - {summary.reason}" if summary.reason else ""),
            file=self.stream,
            flush=True,
        )
