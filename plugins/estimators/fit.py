"""Estimator plugin ``fit``: Γ̂0 fitted to the measured shape (markers) and the measured grippers.

Each cycle, Gauss–Newton steps on the stacked residual
    [ p_mes - p_c(Γ̂0) ;  w_pose · (grasped-end poses measured - model) ]
using the previous cycle's deformation Jacobian (J for the markers, J_end and the identity for the
ends), so the model state follows the object's *shape* even when the model's stiffness is wrong (the
model's ends then differ slightly from the real ones; the loop commands end-pose *increments*, so that
difference does not move the arms). Rotations weigh by L (a rotation error of 1 rad ~ L metres).
The t = 0 estimate is the ``shooting`` one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from dloctl_plugins.estimators.shooting import ShootingStart

from dloctl.contracts import EstimatorInput, JacobianResult, PluginContext
from dloctl.errors import PluginError
from dloctl.rod import Gamma0
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import log_so3

__all__ = ["FitEstimator", "FitConfig"]


@dataclass
class FitConfig:
    pose_weight: float = 0.1  # weight of the grasped-end pose residuals relative to the markers
    max_steps: int = 1  # Gauss-Newton steps per cycle (the state moves little between cycles)
    damping: float = 1e-3  # Levenberg damping on the scaled columns
    initial_candidates: int = 8
    reinit_misfit_m: float = 0.01  # RMS marker misfit beyond which the estimate restarts from shooting
    reinit_every: int = 100  # ... at most once per this many cycles (a restart costs ~10 BVP solves)


class FitEstimator(ShootingStart):
    Config = FitConfig

    def __init__(self, config: FitConfig, context: PluginContext) -> None:
        if config.max_steps < 1 or config.pose_weight < 0:
            raise PluginError(f"estimator fit: need max_steps >= 1 and pose_weight >= 0, got {config!r}")
        super().__init__(context, config.initial_candidates)
        self.config = config
        self._plan = plan_points(self.model, context.marker_s)
        self.last_misfit_m = float("nan")
        self.reinits = 0
        self._since_reinit = 0
        L = self.model.length
        w = config.pose_weight
        self._weights = np.array([w] * 3 + [w * L] * 3)  # rotations weigh by L
        self._pose_rows = np.zeros((6, 12))
        self._pose_rows[:, :6] = np.diag(self._weights)
        self._rows = 3 * len(context.marker_s) + 12
        self._cols_cache: tuple[bytes, np.ndarray] | None = None

    def _cols(self, jac: JacobianResult) -> np.ndarray:
        key = jac.mask.tobytes()
        if self._cols_cache is None or self._cols_cache[0] != key:
            self._cols_cache = (key, np.flatnonzero(jac.mask))
        return self._cols_cache[1]

    def update(self, data: EstimatorInput) -> Gamma0:
        jac = self.previous_jacobian(data)
        if jac is None or data.previous is None:
            return self.initialize(data)
        prev = data.previous
        markers = data.frame.markers
        start, end = self.ends(data)
        cols = self._cols(jac)
        sc = jac.scale[cols]
        A = np.empty((self._rows, cols.size))
        k3 = jac.J.shape[0]
        A[:k3] = jac.J[:, cols]
        A[k3 : k3 + 6] = self._pose_rows[:, cols]
        A[k3 + 6 :] = self._weights[:, None] * jac.J_end[:, cols]
        A *= sc
        AtA = A.T @ A
        AtA[np.diag_indices_from(AtA)] += self.config.damping * (np.trace(AtA) / AtA.shape[0])
        est = prev
        pts, pe, Re = jac.points, jac.end_pose.p, jac.end_pose.R
        r = np.empty(self._rows)
        w = self._weights
        for step in range(self.config.max_steps):
            if step > 0:
                pts, pe, Re = positions_at(self.model, est, self._plan)
            r[:k3] = (markers - pts).reshape(-1)
            r[k3 : k3 + 3] = w[:3] * (start.p - est.p0)
            r[k3 + 3 : k3 + 6] = w[3:] * log_so3(start.R @ est.R0.T)
            r[k3 + 6 : k3 + 9] = w[:3] * (end.p - pe)
            r[k3 + 9 :] = w[3:] * log_so3(end.R @ Re.T)
            dx_s = np.linalg.solve(AtA, A.T @ r)
            delta = np.zeros(12)
            delta[cols] = dx_s * sc
            est = est.perturbed(delta)
        # misfit of the markers after the last step, from the linearisation (no extra IVP)
        r_lin = r[:k3] - A[:k3] @ dx_s
        self.last_misfit_m = float(np.sqrt(np.mean(np.sum(r_lin.reshape(-1, 3) ** 2, axis=1))))
        self._since_reinit += 1
        if self.last_misfit_m > self.config.reinit_misfit_m and self._since_reinit >= self.config.reinit_every:
            # the object moved away from the model's branch (a snap-through, a slip): start afresh,
            # keeping the restart only if it fits the markers better
            self._since_reinit = 0
            fresh = self._initial.initialize(data)
            if self._initial.last_misfit_m < self.last_misfit_m:
                self.reinits += 1
                self.last_misfit_m = self._initial.last_misfit_m
                return fresh
        return est
