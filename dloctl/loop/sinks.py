"""Sinks of the loop: the run directory writer and the console progress printer.

The loop calls ``on_start(info)``, ``on_iteration(record)`` and ``on_end(summary)`` and never waits on a
sink for more than a write; slow displays drop frames, never cycles.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any, Protocol, TextIO

from dloctl.loop.records import IterationRecord, TrialSummary, _clean, to_row

__all__ = ["Sink", "RunWriter", "ConsoleSink"]


class Sink(Protocol):
    def on_start(self, info: dict[str, Any]) -> None: ...

    def on_iteration(self, record: IterationRecord) -> None: ...

    def on_end(self, summary: TrialSummary) -> None: ...


class RunWriter:
    """Writes ``setup.json`` at start, appends ``trace.jsonl`` (flushed per line), ``summary.json``."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._trace: TextIO | None = None

    def on_start(self, info: dict[str, Any]) -> None:
        (self.run_dir / "setup.json").write_text(json.dumps(_clean(info), indent=1), encoding="utf-8")
        self._trace = open(self.run_dir / "trace.jsonl", "a", encoding="utf-8")  # noqa: SIM115  # closed in on_end

    def on_iteration(self, record: IterationRecord) -> None:
        if self._trace is not None:
            self._trace.write(json.dumps(to_row(record)) + "\n")
            self._trace.flush()

    def write_extra(self, name: str, data: dict[str, Any]) -> None:
        (self.run_dir / name).write_text(json.dumps(_clean(data), indent=1), encoding="utf-8")

    def on_end(self, summary: TrialSummary) -> None:
        if self._trace is not None:
            self._trace.close()
            self._trace = None
        tmp = self.run_dir / "summary.json.tmp"
        tmp.write_text(summary.to_json(), encoding="utf-8")
        tmp.replace(self.run_dir / "summary.json")


class ConsoleSink:
    """One progress line at most every ``period_s`` of wall time, and the summary at the end."""

    def __init__(self, stream: TextIO | None = None, period_s: float = 0.25) -> None:
        self.stream = stream or sys.stdout
        self.period_s = period_s
        self._last = -1e9

    def on_start(self, info: dict[str, Any]) -> None:
        print(
            f"dloctl: {info.get('object')} / {info.get('task')} seed {info.get('seed')}: "
            f"{info.get('n_markers')} markers, initial mean error {info.get('initial_mean_error_mm', float('nan')):.1f} mm"
            f" -> run dir {info.get('run_dir', '-')}",
            file=self.stream,
            flush=True,
        )

    def on_iteration(self, record: IterationRecord) -> None:
        now = time.perf_counter()
        if now - self._last < self.period_s:
            return
        self._last = now
        # the controller's rate: the cycle without the robot step (in simulation that step is the plant)
        cyc = record.timing_ms.get("cycle", float("nan")) - record.timing_ms.get("robot", 0.0)
        rate = 1e3 / cyc if cyc and cyc == cyc and cyc > 0 else float("nan")
        print(
            f"  it {record.iteration:5d}  t {record.time_s:6.2f} s  mean {record.mean_error_mm:8.3f} mm  "
            f"max {record.max_error_mm:8.3f} mm  loop {rate:7.0f} Hz  sigma_min {record.sigma_min:.3g}"
            + ("  HOLD " + record.hold_reason if record.held else ""),
            file=self.stream,
            flush=True,
        )

    def on_end(self, summary: TrialSummary) -> None:
        t1 = f"{summary.time_to_1mm_s:.2f} s" if summary.time_to_1mm_s is not None else "never"
        print(
            f"dloctl: {summary.status} after {summary.iterations} iterations ({summary.duration_s:.2f} s simulated, "
            f"{summary.wall_s:.2f} s wall): final mean {summary.final_mean_error_mm:.3f} mm, max "
            f"{summary.final_max_error_mm:.3f} mm, first below 1 mm at {t1}, loop {summary.loop_rate_hz:.0f} Hz"
            f"{' - ' + summary.reason if summary.reason else ''}",
            file=self.stream,
            flush=True,
        )
