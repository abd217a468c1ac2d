"""The paper's classes of a trial's outcome, from its final mean marker error (section V-A)."""

from __future__ import annotations

import math

from dloctl.loop.records import TrialSummary

__all__ = ["CONVERGED_MM", "FAILED_MM", "OUTCOMES", "UNFINISHED_STATUSES", "outcome", "outcome_of"]

CONVERGED_MM = 1.0  # "converge with a final error larger than 1 mm" is the paper's first count
FAILED_MM = 3.0  # "we considered a test failed when the final error was larger than 3 mm"
OUTCOMES = ("converged", "above_1mm", "failed", "error", "incomplete", "corrupt")
UNFINISHED_STATUSES = ("interrupted",)  # a summary, but the trial did not end: it runs again on resume


def outcome(status: str | None, final_mean_error_mm: float | None, crashed: bool = False) -> str:
    """``converged`` (final mean error < 1 mm), ``above_1mm`` (1-3 mm), ``failed`` (> 3 mm), ``error``
    (``crashed``, or no final error), ``incomplete`` (``status`` None: not run, running or killed; or
    ``interrupted``: stopped by SIGINT/SIGTERM before it ended). A trial whose files do not check is
    ``corrupt`` (decided by the reader, :mod:`dloctl.sweep.validate`, never from a summary).

    A trial the loop stopped on a known failure (status ``error`` without a traceback after some
    cycles, e.g. the estimator found no equilibrium) is classed by its final error, as the paper
    counts its failures ("a poor estimation of Γ0 ... or an unattainable objective shape").
    """
    if status is None or status in UNFINISHED_STATUSES:
        return "incomplete"
    e = math.nan if final_mean_error_mm is None else float(final_mean_error_mm)
    if crashed or not math.isfinite(e):
        return "error"
    if e < CONVERGED_MM:
        return "converged"
    return "above_1mm" if e <= FAILED_MM else "failed"


def outcome_of(summary: TrialSummary | None) -> str:
    """:func:`outcome` of a trial's summary (None: no summary). A crash is an ``error`` summary with a
    traceback (a bug) or one written before any cycle ran (set-up failed)."""
    if summary is None:
        return "incomplete"
    crashed = summary.status == "error" and (bool(summary.traceback) or not summary.iterations)
    return outcome(summary.status, summary.final_mean_error_mm, crashed)
