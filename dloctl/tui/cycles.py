"""What the records say of the loop's clock, for the TUI; no Textual here.

:class:`PeriodWatch`: overruns (``clock=realtime``: a cycle that ended after its successor's scheduled
start, trace ``overrun``) and the spread of the measured periods (trace ``period_s``).
:class:`PauseLog`: the pauses (held cycles whose ``hold_reason`` is ``paused``) as intervals of loop time
[s], and the *active* time (loop time not paused), which ``task.timeout_s`` counts
(:class:`dloctl.loop.progress.LoopClock`), hence the timeout's countdown.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

__all__ = ["PeriodWatch", "PauseLog", "PAUSED", "JITTER_FLAG_FRACTION"]

PAUSED = "paused"  # the hold_reason of a cycle the operator paused (dloctl.loop.runner)
# The period jitter is flagged when the standard deviation of the measured periods exceeds this fraction
# of dt_s: the arms execute each cycle's twist for the measured period, while the supervisor bounds the
# motion of one cycle as speed x dt_s, so a 10 % spread is a 10 % spread of the per-cycle motion about the
# one it checked. Display only: the supervisor's limits are untouched.
JITTER_FLAG_FRACTION = 0.1


class PeriodWatch:
    """Overruns and measured periods of the cycles after the first (cycle 0's period is the set-up's
    tail and the t = 0 estimate, reported apart by the loop as ``first_cycle_s``). Periods [s] as in the
    trace; the spread is over the last ``window`` cycles, the overrun count over the whole trial."""

    def __init__(self, window: int) -> None:
        self.cycles = 0  # cycles after the first with a measured period
        self.overruns = 0  # cycles that overran (the whole trial)
        self._periods: deque[float] = deque(maxlen=window)
        self._recent: deque[bool] = deque(maxlen=window)  # overrun flags of the last ``window`` cycles

    def add(self, iteration: int, period_s: float, overrun: bool) -> None:
        """One record's ``iteration``, ``period_s`` [s] (NaN: not measured) and ``overrun``."""
        if iteration <= 0 or not math.isfinite(period_s):
            return
        self.cycles += 1
        self.overruns += bool(overrun)
        self._periods.append(period_s)
        self._recent.append(bool(overrun))

    @property
    def recent_overruns(self) -> int:
        """Overruns among the last ``window`` cycles (0: none lately)."""
        return sum(self._recent)

    def spread_ms(self, dt_s: float) -> tuple[float, float, float]:
        """(mean, standard deviation, largest |period - dt_s|) of the window's periods [ms]; NaN without."""
        if not self._periods:
            return math.nan, math.nan, math.nan
        p = np.asarray(self._periods) * 1e3
        dev = float(np.max(np.abs(p - dt_s * 1e3))) if math.isfinite(dt_s) else math.nan
        return float(p.mean()), float(p.std()), dev

    def jitter_flagged(self, dt_s: float) -> bool:
        """The window's spread exceeds :data:`JITTER_FLAG_FRACTION` of ``dt_s`` [s]."""
        std = self.spread_ms(dt_s)[1]
        return math.isfinite(std) and math.isfinite(dt_s) and dt_s > 0 and std > JITTER_FLAG_FRACTION * dt_s * 1e3


class PauseLog:
    """The pauses of a trial in loop time [s] and the active time they leave.

    A record's ``time_s`` is the loop's clock at its cycle's start; a paused cycle lasts until the next
    record's ``time_s`` (in simulation that is no time at all: a pause freezes the simulated clock).
    """

    def __init__(self) -> None:
        self.cycles = 0  # paused cycles
        self.intervals: list[list[float]] = []  # [start, end] [s] of each pause, the last one open while paused
        self.paused_s = 0.0  # loop time spent paused [s]
        self._last_t = math.nan
        self._last_paused = False

    def add(self, time_s: float, paused: bool) -> None:
        """A record at loop time ``time_s`` [s]; ``paused``: its cycle held for a pause."""
        if self._last_paused and math.isfinite(time_s) and math.isfinite(self._last_t):
            self.paused_s += max(time_s - self._last_t, 0.0)
            self.intervals[-1][1] = time_s
        if paused:
            self.cycles += 1
            if not self._last_paused:
                self.intervals.append([time_s, time_s])
        self._last_t, self._last_paused = time_s, paused

    def active_s(self, time_s: float) -> float:
        """Loop time at ``time_s`` [s] less the time paused before it [s]."""
        return time_s - self.paused_s
