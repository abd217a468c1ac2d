"""The stop monitor: when a trial ends, and how the loop reacts to what its monitors observed.

Every decision is a pure function of what it is given (the task's limits, the operator's requests,
the divergence guard's and the progress monitor's verdicts): the runner applies the returned
:class:`Decision` (start a retreat, re-estimate, hold, release the fold guard, or end the trial).

- limits: ``task.max_iterations`` (counted over unpaused cycles: a pause uses up neither it nor the
  timeout) and ``task.timeout_s`` of active time; both may first return the arms to the poses of the
  best error (``task.return_to_best``);
- safety: the supervisor's stop (or a robot fault, or a non-finite step) ends the trial ``safety_stop``;
- requests: an interrupt (LoopControl, or a signal whose ``KeyboardInterrupt`` something swallowed)
  and a safe stop (the operator, a display);
- divergence (``controller.divergence``): slow down / hold / stop, or retreat along the path since the
  best error;
- progress: converged (mean below the tolerance for ``task.window`` iterations), stalled, the fold
  guard's release.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dloctl.config import ControllerConfig, TaskConfig
from dloctl.loop.control import LoopControl
from dloctl.loop.progress import DivergenceGuard, ProgressMonitor
from dloctl.loop.records import STATUS_CONVERGED, STATUS_INTERRUPTED, STATUS_NOT_CONVERGED, STATUS_SAFETY_STOP
from dloctl.signals import interrupt_reason, signal_count

__all__ = ["End", "Decision", "StopMonitor"]


@dataclass(frozen=True)
class End:
    """The trial ends: its status (``dloctl.loop.records.STATUS_*``) and the reason for the summary."""

    status: str
    reason: str


@dataclass(frozen=True)
class Decision:
    """What the loop does after a monitor's verdict. ``end``: end with it — unless ``may_return`` and a
    return to the best poses starts first (then the trial ends with it once back); ``retreat``: retreat
    to the best poses; ``reestimate``: drop Γ̂0 (the next cycle re-initialises the estimator);
    ``hold_s``: hold the arms this long [s] of active time (None: no hold); ``release_guard``: release the fold guard
    for the rest of the trial; ``event``: the text for the next record."""

    end: End | None = None
    may_return: bool = False
    retreat: bool = False
    reestimate: bool = False
    hold_s: float | None = None
    release_guard: bool = False
    event: str = ""


NOTHING = Decision()


class StopMonitor:
    """Decides when a trial ends (see the module docstring). ``signals_at_start``: the process's signal
    count when the trial started (:func:`dloctl.signals.signal_count`)."""

    def __init__(self, task: TaskConfig, controller: ControllerConfig, control: LoopControl, signals_at_start: int) -> None:
        self.task = task
        self.controller = controller
        self.control = control
        self.signals_at_start = signals_at_start

    def limit(self, active_cycles: int, active_s: float, mean_mm: float, waiting_for_ends: bool = False,
              ends_mm: float = math.nan) -> Decision:
        """The iteration limit (over ``active_cycles``, unpaused) or the timeout (``active_s`` [s]).
        ``waiting_for_ends``: the markers have converged and the loop waits for the ends (``ends_mm`` from
        the target's end poses): a limit then ends the trial converged, saying where the ends were."""
        task = self.task
        if active_cycles >= task.max_iterations:
            reason = f"iteration limit {task.max_iterations} reached"
        elif active_s > task.timeout_s:
            reason = f"timeout: {task.timeout_s:.1f} s elapsed with mean error {mean_mm:.3f} mm"
        else:
            return NOTHING
        if waiting_for_ends:
            return Decision(End(STATUS_CONVERGED, f"{self._markers_converged()}; the ends {ends_mm:.2f} mm from the target's end poses "
                                                  f"at the {reason}"))
        return Decision(End(STATUS_NOT_CONVERGED, reason), may_return=True)

    def _markers_converged(self) -> str:
        return f"mean error below {self.task.tolerance_mm} mm for {self.task.window} iterations"

    def requested(self) -> End | None:
        """An interrupt or a safe stop requested since the trial started, else None."""
        if self.control.interrupt_reason:
            return End(STATUS_INTERRUPTED, self.control.interrupt_reason)
        if signal_count() > self.signals_at_start:  # a signal whose KeyboardInterrupt something swallowed
            return End(STATUS_INTERRUPTED, interrupt_reason())
        if self.control.stop_reason:
            return End(STATUS_SAFETY_STOP, self.control.stop_reason)
        return None

    @staticmethod
    def safety(stop_reason: str) -> End | None:
        """The supervisor (or a robot fault, or a non-finite step) stopped the arms this cycle: the trial
        ends ``safety_stop`` with that reason; None when ``stop_reason`` is empty."""
        return End(STATUS_SAFETY_STOP, stop_reason) if stop_reason else None

    def divergence(self, reaction: str, dv: DivergenceGuard, mean_mm: float) -> Decision:
        """The divergence guard's ``reaction`` to the mean error ``mean_mm`` [mm]."""
        reacting = reaction in (DivergenceGuard.SLOW, DivergenceGuard.HOLD, DivergenceGuard.STOP)
        if self.controller.divergence.retreat and reacting:
            return Decision(retreat=True)
        if reaction == DivergenceGuard.STOP:
            return Decision(End(STATUS_SAFETY_STOP, f"diverging: {dv.describe(mean_mm)}; slowing down, holding and "
                                                    "re-estimating did not help: the arms were stopped"))
        if reacting:
            hold = reaction == DivergenceGuard.HOLD
            return Decision(reestimate=True, hold_s=dv.hold_s if hold else None, event=(
                f"divergence guard ({reaction}): {dv.describe(mean_mm)}; gain x{dv.gain_factor:g}"
                + (f", holding {dv.hold_s:g} s" if hold else "") + ", re-estimating"))
        if reaction == "recovered":
            return Decision(event=f"divergence guard stood down: {dv.describe(mean_mm)}")
        return NOTHING

    def progress(self, verdict: str, mean_mm: float, ends_mm: float = math.nan, ends_stalled: bool = False,
                 limited: tuple[str, ...] = ()) -> Decision:
        """The progress monitor's ``verdict`` at mean error ``mean_mm`` [mm]; ``ends_mm`` the grippers'
        distance to the target's end poses (NaN: not judged), ``ends_stalled`` whether it stalled;
        ``limited``: what holds the arms back now (a robot's ``range_end``), named in a stall's reason."""
        task = self.task
        if verdict == ProgressMonitor.CONVERGED:
            why = self._markers_converged()
            if ends_stalled:
                why += (f"; the ends {ends_mm:.2f} mm from the target's end poses (above {task.end_tolerance_mm:g} mm), "
                        f"not {task.stall_ratio:.0%} closer for {task.stall_s:g} s")
            elif not math.isnan(ends_mm):
                why += f" and the ends within {task.end_tolerance_mm:g} mm of the target's end poses ({ends_mm:.2f} mm)"
            return Decision(End(STATUS_CONVERGED, why))
        if verdict == ProgressMonitor.RELEASE:
            # released for the rest of the trial, and back to the paper's integrated targets
            return Decision(release_guard=True,
                            event=f"fold guard released after {self.controller.fold_release_s:.1f} s without progress")
        if verdict == ProgressMonitor.STALLED:
            why = "; ".join(("the target may be unattainable", *limited))
            return Decision(End(STATUS_NOT_CONVERGED, (
                f"stalled: mean error {mean_mm:.2f} mm has not improved by {task.stall_ratio:.0%} for "
                f"{task.stall_s:.1f} s ({why})")), may_return=True)
        return NOTHING

    def retreat_over(self, back: bool, end_reason: str, best_mm: float, mean_mm: float) -> End:
        """A retreat that was to end the trial is over: ``back`` at the best poses or out of time."""
        where = "back at" if back else "returning to (out of time)"
        return End(STATUS_NOT_CONVERGED, (end_reason + f"; the arms are {where} the poses of the best error "
                                          f"{best_mm:.2f} mm (now {mean_mm:.2f} mm)"))
