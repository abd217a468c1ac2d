"""The loop's clock and the measurements made on it: progress (convergence, stall, the fold guard's
release, time to 1 mm) and the cosine-similarity window (paper Table II).

Two clocks (``clock=`` in the run config):

- ``sim``: simulated time advances by ``dt_s`` at the end of every cycle that was not paused; the loop
  runs as fast as it computes (batteries, tests) — but paused cycles, in which simulated time stands
  still, are paced at ``dt_s`` on the wall clock (no rows written at machine speed while paused).
  Needs a simulating robot.
- ``realtime``: the loop is paced at ``dt_s`` on the monotonic clock (``time.perf_counter``): each
  cycle starts at t0 + k dt_s. A cycle that ends after its successor's start is an *overrun*: it is
  counted and recorded, and the schedule restarts from that moment (no burst of catch-up cycles, which
  would command the arms faster than the period the supervisor assumes). Every cycle's measured period
  goes into the trace (``period_s``) and the summary (overruns, period jitter). A simulating robot runs
  under it too, advanced by the measured period: hardware-in-the-loop runs.

- ``frame``: a cycle starts when the perception's next frame has arrived
  (:class:`dloctl.contracts.FrameWaiting`), so a frame does not wait for the loop's own schedule. Never
  sooner than ``dt_s`` after the previous cycle's start (the supervisor limits every command for one
  period ``dt_s``: cycles closer together would accelerate the arms faster than it allows), and at the
  latest ``DEADLINE_PERIODS * dt_s`` after it: no frame by then and the cycle runs on the old one (its
  age grows: the supervisor's staleness rules apply), counted in ``deadline_misses``. A cycle that ends
  more than ``dt_s`` after its start is an overrun. Periods, overruns and jitter are recorded as under
  ``realtime``; the jitter is measured from the median period (the frame stream's), not from ``dt_s``.

``auto`` (the default) is ``sim`` with a simulating robot and ``realtime`` otherwise.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np

from dloctl.contracts import Pose

__all__ = ["LoopClock", "ProgressMonitor", "CosineWindow", "DEADLINE_PERIODS", "ends_distance_mm"]

DEADLINE_PERIODS = 2.0  # clock=frame: a cycle starts at the latest this many dt_s after the previous one


class LoopClock:
    """The loop's time [s] and its *active* time (the loop's time minus the paused cycles').

    Simulated (``simulated=True``): ``now`` advances by ``dt_s`` at the end of every cycle that was not
    paused, so a pause freezes it (and with it whatever is measured on it). Otherwise ``now`` is the wall
    time since ``t_wall0`` on ``wall`` (monotonic, ``time.perf_counter`` by default) and the time paused
    cycles took is accumulated in ``paused_s``. ``active`` is what the progress timers read.
    ``frame_wait`` (a :meth:`FrameWaiting.wait_frame <dloctl.contracts.FrameWaiting.wait_frame>`): the
    clock is ``frame``, paced on the perception's frames (see the module docstring); ``paced`` is then
    implied.
    """

    def __init__(self, simulated: bool, dt_s: float, t_wall0: float, wall: Callable[[], float] = time.perf_counter,
                 paced: bool = False, sleep: Callable[[float], None] = time.sleep,
                 frame_wait: Callable[[float], bool] | None = None) -> None:
        self.simulated = simulated
        self.frame_wait = None if simulated else frame_wait
        self.paced = (paced or self.frame_wait is not None) and not simulated
        self.deadline_s = DEADLINE_PERIODS * dt_s  # frame: the longest a cycle waits for a frame, from the previous start [s]
        self.deadline_misses = 0  # frame: cycles that started at the deadline, without a new frame
        self.last_deadline = False  # frame: the cycle that just started had no new frame by the deadline
        self.dt_s = dt_s
        self.t_wall0 = t_wall0
        self.wall = wall
        self.sleep = sleep
        self.now = 0.0
        self.paused_s = 0.0  # wall time spent in paused cycles (always 0 in simulation)
        self.active_cycles = 0  # cycles that were not paused
        self.overruns = 0  # paced: cycles that ended after their successor's scheduled start
        self.periods: list[float] = []  # measured period of every cycle after the first [s] (wall clocks only)
        self.last_overrun = False
        self._next = t_wall0 + dt_s  # paced: scheduled start of the next cycle (wall clock)
        self._cycle_start = t_wall0
        self.first_cycle_s: float | None = None  # wall time of cycle 0 (set-up tail + t = 0 estimate) [s]
        self._pause_next: float | None = None  # simulated, paused: wall time the next paused cycle may start [s]

    @property
    def kind(self) -> str:
        if self.simulated:
            return "sim"
        return "frame" if self.frame_wait is not None else "realtime" if self.paced else "wall"

    def wait(self, paused: bool = False) -> float:
        """Paced: sleep until the next cycle's scheduled start (an overrun does not sleep and restarts the
        schedule); frame: until the next frame, between ``dt_s`` and the deadline after this cycle's start
        (:meth:`_await_frame`). Returns this cycle's measured period [s]. Unpaced clocks return at once —
        except a simulated clock during a pause (``paused``: this cycle held for one), which paces the
        paused cycles at ``dt_s`` on the wall clock (see :meth:`_pace_pause`)."""
        if self.simulated:  # every period is dt_s: nothing to record
            if paused:
                self._pace_pause()
            else:
                self._pause_next = None
            return self.dt_s
        now = self.wall()
        self.last_overrun = False
        if self.first_cycle_s is None:
            # cycle 0 holds the set-up's tail and the estimator's t = 0 search: the schedule starts at its
            # end, and it is reported apart (first_cycle_s), not as an overrun nor in the periods' spread
            self.first_cycle_s = now - self._cycle_start
            self._next = now + self.dt_s
            self._cycle_start = now
            return self.first_cycle_s
        if self.frame_wait is not None:
            now = self._await_frame(now)
        elif self.paced:
            if now > self._next:
                self.overruns += 1
                self.last_overrun = True
                self._next = now
            else:
                self.sleep(self._next - now)
                now = self.wall()
            self._next += self.dt_s
        period = now - self._cycle_start
        self._cycle_start = now
        self.periods.append(period)
        return period

    def _await_frame(self, now: float) -> float:
        """clock=frame: ``now`` is this cycle's end (wall [s]). Not before ``dt_s`` after its start (a
        cycle that ended later is an overrun: no sleep), then the next frame, waited for until the deadline
        (``deadline_s`` after its start; none by then: ``deadline_misses``). Returns the next cycle's
        start (wall [s])."""
        assert self.frame_wait is not None
        self.last_deadline = False
        if now > self._next:
            self.overruns += 1
            self.last_overrun = True
        elif now < self._next:
            self.sleep(self._next - now)
        if not self.frame_wait(self._cycle_start + self.deadline_s - self.wall()):
            self.deadline_misses += 1
            self.last_deadline = True
        now = self.wall()
        self._next = now + self.dt_s  # the schedule follows the frames: each start is a frame's arrival
        return now

    def _pace_pause(self) -> None:
        """Simulated time stands still in a pause, so nothing would pace its cycles: paused cycles are
        kept ``dt_s`` apart on the wall clock (the first at once; one that took longer restarts the
        schedule, no catch-up burst), so a pause writes rows at the control rate, not at machine speed."""
        now = self.wall()
        if self._pause_next is None or now >= self._pause_next:
            self._pause_next = now + self.dt_s
            return
        self.sleep(self._pause_next - now)
        self._pause_next += self.dt_s

    def jitter_ms(self) -> tuple[float, float]:
        """(standard deviation, largest deviation from dt_s) of the measured periods [ms]; NaN without
        cycles. Under clock=frame the deviation is from the median period (the frame stream's: dt_s is
        only the shortest period allowed)."""
        if not self.periods:
            return math.nan, math.nan
        p = np.asarray(self.periods)
        ref = float(np.median(p)) if self.frame_wait is not None else self.dt_s
        return float(np.std(p) * 1e3), float(np.max(np.abs(p - ref)) * 1e3)

    @property
    def active(self) -> float:
        """Loop time not spent paused [s] (equal to ``now`` in simulation)."""
        return self.now - self.paused_s

    def tick(self, paused: bool) -> None:
        """End of a cycle; ``paused``: the loop held for a pause during it."""
        self.active_cycles += not paused
        if self.simulated:
            if not paused:
                self.now = self.now + self.dt_s
            return
        now = self.wall() - self.t_wall0
        if paused:
            self.paused_s += now - self.now
        self.now = now

    @property
    def cycle_rate_hz(self) -> float:
        """Unpaused cycles per second of active time [Hz] (1 / dt_s in simulation); on wall clocks
        without cycle 0 (see :meth:`wait`)."""
        if self.simulated:
            return self.active_cycles / self.active if self.active > 0 else math.nan
        first = self.first_cycle_s or 0.0
        n, t = self.active_cycles - (self.first_cycle_s is not None), self.active - first
        return n / t if n > 0 and t > 0 else math.nan


def ends_distance_mm(grippers: Sequence[Pose], target_poses: Sequence[Pose]) -> float:
    """The larger of the grippers' position distances [mm] to the target's end poses (world frame)."""
    return max(float(np.linalg.norm(g.p - t.p)) for g, t in zip(grippers, target_poses, strict=True)) * 1e3


class ProgressMonitor:
    """Convergence, time to 1 mm, stall and the fold guard's release, measured on active time [s].

    Fed once per cycle with a complete, unheld measurement; :meth:`observe` says what the loop must do.
    With ``end_tolerance_mm`` (the null-space step bringing the ends to known target poses, see
    :meth:`observe`), convergence also waits for the ends: the markers below ``tolerance_mm`` for
    ``window`` iterations *and* the grippers' positions within ``end_tolerance_mm`` of the target's end
    poses, or their distance stalled (not ``stall_ratio`` lower for ``stall_s``, on a clock that starts
    when the markers first converge and then runs every cycle whatever the markers do) while the markers
    are there.
    """

    CONVERGED, STALLED, RELEASE = "converged", "stalled", "release"

    def __init__(self, tolerance_mm: float, window: int, stall_s: float, stall_ratio: float, fold_release_s: float,
                 end_tolerance_mm: float = math.nan) -> None:
        self.tolerance_mm, self.window = tolerance_mm, window
        self.stall_s, self.stall_ratio, self.fold_release_s = stall_s, stall_ratio, fold_release_s
        self.end_tolerance_mm = end_tolerance_mm
        self.below = 0
        self.time_to_1mm: float | None = None
        self.best, self.best_t = math.inf, 0.0
        self.ends_mm = math.nan  # the last observed distance of the ends [mm] (NaN: not judged)
        self.ends_best, self.ends_best_t = math.inf, -math.inf  # -inf: the markers have not converged yet
        self.ends_stalled = False  # converged with the ends' error stalled above end_tolerance_mm

    @property
    def waiting_for_ends(self) -> bool:
        """The ends are judged, the markers have converged (below tolerance for the window) and the loop
        waits for the ends (False without an end tolerance: the markers' convergence ends the trial)."""
        return self.below >= self.window and not math.isnan(self.end_tolerance_mm)

    def observe(self, mean_mm: float, t: float, barrier: bool, ends_mm: float = math.nan) -> str:
        """``mean_mm`` measured at active time ``t``; ``barrier``: a fold guard is on and its barrier bent
        this cycle's step; ``ends_mm``: the larger of the grippers' distances to the target's end poses
        [mm] (NaN: not judged — no end tolerance, or no target poses). Returns CONVERGED, STALLED, RELEASE
        (release the guard: the stall clock has restarted) or ''."""
        if mean_mm < 1.0 and self.time_to_1mm is None:
            self.time_to_1mm = t
        self.below = self.below + 1 if mean_mm < self.tolerance_mm else 0
        self.ends_mm = ends_mm
        started = self.ends_best_t > -math.inf  # the ends' clock starts when the markers first converge
        if (self.below >= self.window and not started) or (started and ends_mm < self.ends_best * (1.0 - self.stall_ratio)):
            self.ends_best, self.ends_best_t = ends_mm, t  # (NaN, not judged: compares False, never closer)
        if self.below >= self.window:
            if not ends_mm >= self.end_tolerance_mm:  # within it, or not judged (NaN)
                return self.CONVERGED
            if t - self.ends_best_t > self.stall_s:
                self.ends_stalled = True
                return self.CONVERGED
            self.best_t = t  # the markers are there: their stall clock waits for the ends
            return ""
        if mean_mm < self.best * (1.0 - self.stall_ratio):
            self.best, self.best_t = mean_mm, t
        elif barrier and 0 < self.fold_release_s < t - self.best_t:
            # the barrier has held the error still: release the guard (and revert to the paper's
            # integrated targets) — a deadlock never converges, a snap-through may land on the
            # target's branch. The stall clock restarts for the released loop.
            self.best_t = t
            return self.RELEASE
        elif t - self.best_t > self.stall_s:
            return self.STALLED
        return ""


class CosineWindow:
    """Cosine similarity (paper Table II) of the predicted and measured control-point motion summed over
    the last ``window`` cycles; NaN below ``min_motion_mm`` of measured motion."""

    def __init__(self, window: int, min_motion_mm: float) -> None:
        self.window, self.min_motion_mm = window, min_motion_mm
        self.pred: deque[np.ndarray] = deque(maxlen=window)
        self.meas: deque[np.ndarray] = deque(maxlen=window)
        self.values: list[float] = []

    def predict(self, motion: np.ndarray) -> None:
        self.pred.append(motion)

    def measure(self, motion: np.ndarray) -> float:
        self.meas.append(motion)
        if len(self.meas) == len(self.pred) == self.window:
            # prediction made at cycle j shows up in the measurement of cycle j+1: align by one
            pred = np.sum(list(self.pred), axis=0).reshape(-1)
            meas = np.sum(list(self.meas), axis=0).reshape(-1)
            if np.linalg.norm(meas) * 1e3 >= self.min_motion_mm and np.linalg.norm(pred) > 0:
                cosine = float(pred @ meas / (np.linalg.norm(pred) * np.linalg.norm(meas)))
                self.values.append(cosine)
                return cosine
        return math.nan


class DivergenceGuard:
    """Notices a trial moving away from its target and reacts before the error runs away.

    Fed once per cycle with a complete, unheld measurement (mean error [mm], active time [s] and the
    windowed cosine of predicted vs measured control-point motion, NaN where undefined). Divergence:
    the mean error above ``best + margin_mm + margin_ratio * best`` (best: the trial's smallest mean
    error so far), or the cosine below ``cosine_below`` for ``cosine_cycles`` measured cycles in a row
    with the error above its best by more than 1 mm. Reactions escalate, one level at a time:

    1. ``slow``: the gain is multiplied by ``slow_factor`` and Γ̂0 is re-estimated from scratch (the
       estimator's ``initialize`` on the current frame: a drifted adaptation is dropped);
    2. ``hold``: the arms hold for ``hold_s`` (a dynamic object settles), then Γ̂0 is re-estimated again
       and the loop goes on at ``slow_factor**2`` of the gain;
    3. ``stop``: the trial ends ``safety_stop`` with the errors in the reason.

    A level escalates when, ``recover_s`` after it began, the error has not fallen by 10 % of its excess
    over the best (at least 1 mm) below the error it began at, or at once when the error has grown by
    ``margin_mm`` beyond it. Back under the divergence line the guard stands down (level 0, full gain).
    A trial thus never ends more than about ``3 margin_mm`` (plus ``margin_ratio * best``) above its best
    error while the guard is on. Measured on the converging batteries (seeds 0–69, three objects): the
    mean error never rose more than 2.2 mm above its running best outside snap-throughs, so the default
    line (3 mm + 10 %) leaves converging trials alone.
    """

    SLOW, HOLD, STOP = "slow", "hold", "stop"

    def __init__(self, margin_mm: float, margin_ratio: float, cosine_below: float, cosine_cycles: int,
                 recover_s: float, slow_factor: float, hold_s: float) -> None:
        self.margin_mm, self.margin_ratio = margin_mm, margin_ratio
        self.cosine_below, self.cosine_cycles = cosine_below, cosine_cycles
        self.recover_s, self.slow_factor, self.hold_s = recover_s, slow_factor, hold_s
        self.best = math.inf
        self.level = 0
        self.ref_mm, self.ref_t = math.nan, 0.0
        self.negative = 0
        self.events = 0  # reactions so far (each escalation counts)

    @property
    def gain_factor(self) -> float:
        """Multiplier on the loop's gain at the current level."""
        return self.slow_factor ** min(self.level, 2)

    def line_mm(self) -> float:
        """The mean error above which the trial counts as diverging [mm]."""
        return self.best + self.margin_mm + self.margin_ratio * self.best

    def observe(self, mean_mm: float, t: float, cosine: float) -> str:
        """Returns '' (nothing to do), SLOW, HOLD or STOP (the reaction to take now), or 'recovered'."""
        if math.isfinite(cosine):
            self.negative = self.negative + 1 if cosine < self.cosine_below else 0
        if self.level == 0:
            self.best = min(self.best, mean_mm)
            opposed = self.negative >= self.cosine_cycles and mean_mm > self.best + 1.0
            if mean_mm > self.line_mm() or opposed:
                return self._escalate(mean_mm, t)
            return ""
        if mean_mm <= self.line_mm() and self.negative < self.cosine_cycles:
            self.level, self.negative = 0, 0
            self.best = min(self.best, mean_mm)
            return "recovered"
        needed = max(1.0, 0.1 * (self.ref_mm - self.best))
        if mean_mm > self.ref_mm + self.margin_mm or (t - self.ref_t > self.recover_s and mean_mm > self.ref_mm - needed):
            return self._escalate(mean_mm, t)
        if mean_mm < self.ref_mm - needed:  # improving: the level has time again, from here
            self.ref_mm, self.ref_t = mean_mm, t
        return ""

    def _escalate(self, mean_mm: float, t: float) -> str:
        self.level += 1
        self.events += 1
        self.ref_mm, self.ref_t = mean_mm, t
        self.negative = 0
        return (self.SLOW, self.HOLD, self.STOP)[min(self.level, 3) - 1]

    def describe(self, mean_mm: float) -> str:
        """What the trial is doing wrong, for events and the stop reason."""
        return f"mean error {mean_mm:.2f} mm, best {self.best:.2f} mm (divergence line {self.line_mm():.2f} mm)"
