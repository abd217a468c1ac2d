"""The loop's sinks: every record to each of them, and the end-of-run writes that must survive faults.

A run writer (:class:`dloctl.loop.sinks.RunWriter`) is the record of the trial: a failed write raises
:class:`WriteFailed` and ends it (nothing may be lost silently). A display (TUI, terminal, bag,
visualiser) that raises is detached with one line on stderr and the loop goes on: a broken display must
not stop the arms. At the end, a ``KeyboardInterrupt`` restarts the step it hit (writing summary.json)
up to ``CLEANUP_ATTEMPTS`` times in all.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from dloctl.errors import DloctlError
from dloctl.loop.records import STATUS_ERROR, TrialSummary
from dloctl.loop.sinks import RunWriter, Sink

__all__ = ["CLEANUP_ATTEMPTS", "WriteFailed", "write_failure", "retry_interrupted", "Fanout"]

# Clean-up steps (stop the arms, write summary.json) an interrupt hits are restarted up to this many times
# in all: a Ctrl-C pressed again while the first one is being handled must not lose the summary.
CLEANUP_ATTEMPTS = 3


class WriteFailed(Exception):
    """The run writer could not write (``RunWriteError`` or another ``OSError``): the run directory is
    incomplete. Carries the original error; raised by :meth:`Fanout.emit` only."""

    def __init__(self, err: BaseException) -> None:
        super().__init__(str(err))
        self.err = err


def write_failure(err: BaseException) -> str:
    """One line naming the file and the OS error (``RunWriteError`` already says both)."""
    if isinstance(err, DloctlError):
        return str(err)
    if isinstance(err, OSError):
        where = err.filename if err.filename is not None else "the run directory"
        return f"cannot write {where}: {err.strerror or err}"
    return f"{type(err).__name__}: {err}"


def retry_interrupted(step: Callable[[], None], attempts: int = CLEANUP_ATTEMPTS) -> bool:
    """Run ``step``; a ``KeyboardInterrupt`` restarts it, at most ``attempts`` runs in all. True if a run
    completed."""
    for _ in range(attempts):
        try:
            step()
            return True
        except KeyboardInterrupt:
            continue
    return False


def _detach(sinks: list[Sink], sink: Any, err: BaseException) -> None:
    print(f"dloctl: warning: display {type(sink).__name__} failed ({err}); detached", file=sys.stderr)
    sinks.remove(sink)


class Fanout:
    """Calls the sinks of ``sinks`` — the list itself, so a sink added to it later is served too."""

    def __init__(self, sinks: list[Sink]) -> None:
        self.sinks = sinks

    def emit(self, method: str, arg: Any) -> None:
        """Call ``method`` on every sink. A run writer's failed write (``RunWriteError`` or another
        ``OSError``) raises :class:`WriteFailed`; a display that raises is detached."""
        for sink in list(self.sinks):
            if isinstance(sink, RunWriter):
                try:
                    getattr(sink, method)(arg)
                except OSError as err:  # RunWriteError is one too
                    raise WriteFailed(err) from err
                continue
            try:
                getattr(sink, method)(arg)
            except Exception as err:  # noqa: BLE001  # a broken display must not stop the arms
                _detach(self.sinks, sink, err)

    def write_files(self, summary: TrialSummary, files: list[tuple[str, Any]]) -> TrialSummary:
        """Write ``files`` ((name, JSON document), in order) to each run writer; a failed write turns the
        outcome into ``error`` naming the file and the OS error. An interrupt skips them (shapes.json is
        the one file an impatient operator may lose)."""
        try:
            for w in self._writers():
                for name, doc in files:
                    w.write_extra(name, doc)
        except OSError as err:
            summary = replace(summary, status=STATUS_ERROR, reason=(
                f"run directory write failed: {write_failure(err)} (the trial had ended {summary.status}"
                + (f": {summary.reason})" if summary.reason else ")")))
        except KeyboardInterrupt:
            pass
        return summary

    def end(self, summary: TrialSummary) -> TrialSummary:
        """summary.json through each run writer (retried if an interrupt hits it; a failed write turns
        the outcome into ``error``, one line on stderr), then the displays; returns the summary as written."""
        for w in self._writers():
            def write(w: RunWriter = w) -> None:
                nonlocal summary
                try:
                    w.on_end(summary)
                except OSError as err:
                    print(f"dloctl: error: summary not written: {write_failure(err)}", file=sys.stderr)
                    if summary.status != STATUS_ERROR:
                        summary = replace(summary, status=STATUS_ERROR,
                                          reason=f"run directory write failed: {write_failure(err)} (the trial had ended {summary.status})")
            if not retry_interrupted(write):
                print("dloctl: error: summary not written: interrupted again while writing it", file=sys.stderr)
        for s in list(self.sinks):
            if isinstance(s, RunWriter):
                continue
            try:
                s.on_end(summary)
            except Exception as err:  # noqa: BLE001  # a broken display must not hide the outcome
                _detach(self.sinks, s, err)
        return summary

    def _writers(self) -> list[RunWriter]:
        return [s for s in self.sinks if isinstance(s, RunWriter)]
