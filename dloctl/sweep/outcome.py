"""The paper's classes of a trial's outcome, from its final mean marker error (section V-A)."""

from __future__ import annotations

import math

__all__ = ["CONVERGED_MM", "FAILED_MM", "OUTCOMES", "outcome"]

CONVERGED_MM = 1.0  # "converge with a final error larger than 1 mm" is the paper's first count
FAILED_MM = 3.0  # "we considered a test failed when the final error was larger than 3 mm"
OUTCOMES = ("converged", "above_1mm", "failed", "error", "incomplete")


def outcome(status: str | None, final_mean_error_mm: float | None) -> str:
    """``converged`` (< 1 mm), ``above_1mm`` (1-3 mm), ``failed`` (> 3 mm), ``error`` (crashed, or no
    final error), ``incomplete`` (no summary: not run, running or killed)."""
    if status is None:
        return "incomplete"
    e = math.nan if final_mean_error_mm is None else float(final_mean_error_mm)
    if status == "error" or not math.isfinite(e):
        return "error"
    if e < CONVERGED_MM:
        return "converged"
    return "above_1mm" if e <= FAILED_MM else "failed"
