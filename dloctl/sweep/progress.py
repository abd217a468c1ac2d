"""Progress of a running sweep, read from its directory: ``summary.json`` files appear as trials end.

The launcher may run trials anywhere (local processes, SLURM nodes) as long as they write into the
sweep directory, so the parent process only watches files; it never talks to the workers.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from dloctl.sweep.outcome import outcome_of

__all__ = ["Counts", "SweepWatcher", "ProgressBar", "format_duration"]


@dataclass
class Counts:
    total: int
    done: int = 0
    running: int = 0
    converged: int = 0
    above_1mm: int = 0
    failed: int = 0
    error: int = 0


class SweepWatcher:
    """Counts the trials ``names`` of ``sweep_dir`` by state; finished trials are read once."""

    def __init__(self, sweep_dir: Path, names: list[str]) -> None:
        self.sweep_dir = Path(sweep_dir)
        self.names = list(names)
        self._final: dict[str, str] = {}

    def poll(self) -> Counts:
        counts = Counts(total=len(self.names))
        for name in self.names:
            d = self.sweep_dir / name
            if name not in self._final:
                kind = self._read(d)
                if kind is None:
                    if (d / "setup.json").exists() or (d / ".hydra").exists():
                        counts.running += 1
                    continue
                self._final[name] = kind
            counts.done += 1
            kind = self._final[name]
            if kind in ("converged", "above_1mm", "failed", "error"):
                setattr(counts, kind, getattr(counts, kind) + 1)
        return counts

    @staticmethod
    def _read(trial_dir: Path) -> str | None:
        """The trial's outcome once it has a final summary, else None (an ``interrupted`` summary is
        not final: that trial runs again on resume)."""
        from dloctl.loop.runfiles import read_summary

        summary, _, _ = read_summary(trial_dir / "summary.json")
        if summary is None:
            return None
        kind = outcome_of(summary)
        return None if kind == "incomplete" else kind


def format_duration(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class ProgressBar:
    """One line: bar, done/total, running, outcomes, elapsed and ETA. On a terminal it is redrawn in
    place; otherwise a line is printed whenever a trial finishes."""

    def __init__(self, total: int, already_done: int = 0, stream: TextIO | None = None,
                 tty: bool | None = None, width: int = 24) -> None:
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.total = total
        self.already_done = already_done
        self.width = width
        self.t0 = time.monotonic()
        self._last_done = -1

    def render(self, c: Counts, elapsed_s: float) -> str:
        frac = c.done / c.total if c.total else 1.0
        filled = int(round(frac * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        new = c.done - self.already_done
        remaining = c.total - c.done
        if remaining == 0:
            eta = "done"
        elif new > 0:
            eta = "ETA " + format_duration(elapsed_s / new * remaining)
        else:
            eta = "ETA --"
        return (f"[{bar}] {c.done}/{c.total} done, {c.running} running | converged {c.converged}, "
                f">1 mm {c.above_1mm}, failed {c.failed}, error {c.error} | {format_duration(elapsed_s)} {eta}")

    def update(self, c: Counts) -> None:
        line = self.render(c, time.monotonic() - self.t0)
        if self.tty:
            self.stream.write("\r\x1b[2K" + line)
            self.stream.flush()
        elif c.done != self._last_done:
            self.stream.write(line + "\n")
            self.stream.flush()
        self._last_done = c.done

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
