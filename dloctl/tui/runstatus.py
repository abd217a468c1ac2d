"""What the monitor and the battery view say of a run that has not finished: waiting, quiet, died (its
owning process is gone without a summary); and the keys they share. Shared by dloctl.tui.monitor and
dloctl.tui.battery (which imports no other app's module)."""

from __future__ import annotations

import os
from pathlib import Path

from dloctl.tui.follow import TraceFollower
from dloctl.tui.text import PANELS_HELP
from dloctl.tui.view import TrialView

__all__ = ["DIED", "MONITOR_HELP", "QUIET_S", "KILLED_S", "display_path", "died_detail", "run_status"]

QUIET_S = 2.0  # a live trace written less recently than this gets its age on the status line
KILLED_S = 30.0  # ... and past this, a warning that the writer may be gone
DIED = "died"  # the state of a run whose owning process is gone without a summary

MONITOR_HELP = """\
 q       quit
 ?       this help
 up/down select a trial (battery view)

The monitor only reads the run's files. To pause, stop or change the gain,
use the terminal running the trial (dloctl run ... ui=tui).

""" + PANELS_HELP


def display_path(path: Path) -> str:
    try:
        return os.path.relpath(path)
    except ValueError:  # another drive (Windows)
        return str(path)


def died_detail(pid: int) -> str:
    return (f"its process (pid {pid}) ended without writing summary.json: killed (SIGKILL, out of memory) "
            "or crashed; the trace keeps every completed iteration")


def run_status(view: TrialView, follower: TraceFollower, now_s: float) -> tuple[str | None, str | None]:
    """Status-line override for a followed run: not started yet, died (its lock's process is gone and
    there is no summary), or quiet for a while. A finished run (``interrupted`` included) shows its
    summary's status."""
    if view.finished:
        return None, None
    owner = follower.owner()
    if owner is not None and not owner.alive:
        return DIED, died_detail(owner.pid)
    if follower.setup is None and follower.rows_read == 0:
        return "waiting", "for the run to start (no setup.json or trace.jsonl yet)"
    if follower.trace_mtime is None:
        return None, None
    age = now_s - follower.trace_mtime
    if age > KILLED_S:
        return None, f"no new iteration for {age:.0f} s and no summary.json: the run may have been killed"
    if age > QUIET_S:
        return None, f"last iteration written {age:.0f} s ago"
    return None, None
