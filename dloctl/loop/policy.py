"""The hold and settle policy: what the arms do this cycle.

- hold (no shape step, the supervisor's hold twists): while paused, without a complete frame (a marker
  missing or NaN), while the divergence guard holds before re-estimating, or when the marker error is
  not finite;
- retreat: driving back along the path to the poses of the best error (no shape step);
- update (Algorithm 1's shape step): when the arms have settled at their last targets (within
  ``controller.settle_translation_m`` [m] and ``settle_rotation_rad`` [rad], or after
  ``settle_max_cycles`` cycles tracking them; always when no settle gate is configured) or when there
  is no estimate yet;
- track: otherwise, the arms keep tracking the previous targets.
"""

from __future__ import annotations

import numpy as np

from dloctl.config import ControllerConfig
from dloctl.contracts import Pose
from dloctl.rod.so3 import log_so3

__all__ = ["HOLD", "RETREAT", "UPDATE", "TRACK", "HoldPolicy"]

HOLD, RETREAT, UPDATE, TRACK = "hold", "retreat", "update", "track"

PAUSED = "paused"
NO_FRAME = "markers missing or NaN"
GUARD_HOLD = "divergence guard: holding before re-estimating"
NON_FINITE_ERROR = "non-finite marker error"


class HoldPolicy:
    """Hold, retreat, update or track (module docstring); the settle gate from ``controller``."""

    def __init__(self, controller: ControllerConfig) -> None:
        self.tol_m = controller.settle_translation_m
        self.tol_rad = controller.settle_rotation_rad
        self.max_cycles = controller.settle_max_cycles
        self.gate = self.tol_m > 0 or self.tol_rad > 0

    @staticmethod
    def hold_reason(paused: bool, complete: bool, active_s: float, hold_until_s: float) -> str:
        """Why the arms hold before the error is looked at ("" : they do not): a pause, an incomplete
        frame, the divergence guard's hold (until active time ``hold_until_s`` [s])."""
        reason = PAUSED if paused else "" if complete else NO_FRAME
        if not reason and active_s < hold_until_s:
            reason = GUARD_HOLD
        return reason

    @staticmethod
    def error_hold(reason: str, errors_finite: bool) -> str:
        """``reason``, or a hold for a complete frame whose marker errors are not all finite
        (``errors_finite`` False: finite markers, overflowing error; never command from it)."""
        return reason or ("" if errors_finite else NON_FINITE_ERROR)

    def settled(self, grippers: list[Pose], targets: list[Pose], since_update: int) -> bool:
        """The arms are at their last targets (or there is no gate, no target yet, or they tracked them
        for ``settle_max_cycles`` cycles)."""
        at = not self.gate or not targets or all(
            np.linalg.norm(g.p - t.p) <= self.tol_m and np.linalg.norm(log_so3(g.R @ t.R.T)) <= self.tol_rad
            for g, t in zip(grippers, targets, strict=False)
        )
        return at or since_update >= self.max_cycles

    def mode(self, hold_reason: str, retreating: bool, grippers: list[Pose], targets: list[Pose], since_update: int,
             has_estimate: bool) -> str:
        """HOLD, RETREAT, UPDATE or TRACK for this cycle."""
        if hold_reason:
            return HOLD
        if retreating:
            return RETREAT
        if self.settled(grippers, targets, since_update) or not has_estimate:
            return UPDATE
        return TRACK
