"""The checked readers of a run directory's files, for the sweep (they live in the core,
:mod:`dloctl.loop.runfiles`, so the monitor reads runs through the same code)."""

from dloctl.loop.runfiles import (
    STATUSES,
    TrialCheck,
    check_trial_dir,
    read_summary,
    read_trace_checked,
    summary_problems,
)

__all__ = ["STATUSES", "TrialCheck", "summary_problems", "read_summary", "read_trace_checked", "check_trial_dir"]
