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

from dloctl.contracts import EstimatorInput, JacobianResult, PluginContext
from dloctl.errors import PluginError
from dloctl.rod import Gamma0
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import log_so3
from dloctl_plugins.estimators.shooting import ShootingConfig, ShootingEstimator, end_poses

__all__ = ["FitEstimator", "FitConfig"]


@dataclass
class FitConfig:
    pose_weight: float = 0.1  # weight of the grasped-end pose residuals relative to the markers
    max_steps: int = 2
    damping: float = 1e-3  # Levenberg damping on the scaled columns
    initial_candidates: int = 8
    reinit_misfit_m: float = 0.01  # RMS marker misfit beyond which the estimate restarts from shooting
    reinit_every: int = 100  # ... at most once per this many cycles (a restart costs ~10 BVP solves)


class FitEstimator:
    Config = FitConfig

    def __init__(self, config: FitConfig, context: PluginContext) -> None:
        if config.max_steps < 1 or config.pose_weight < 0:
            raise PluginError(f"estimator fit: need max_steps >= 1 and pose_weight >= 0, got {config!r}")
        self.config = config
        self.context = context
        self.model = context.model
        self._initial = ShootingEstimator(ShootingConfig(candidates=config.initial_candidates), context)
        self._plan = plan_points(self.model, context.marker_s)
        self.last_misfit_m = float("nan")
        self.reinits = 0
        self._since_reinit = 0

    def initialize(self, data: EstimatorInput) -> Gamma0:
        return self._initial.initialize(data)

    def update(self, data: EstimatorInput) -> Gamma0:
        prev = data.previous
        jac: JacobianResult | None = data.extra.get("jacobian")
        if prev is None or jac is None or jac.J_end is None:
            return self.initialize(data)
        markers = data.frame.markers
        start, end = end_poses(data.grippers, self.context.arms, self.context.base_pose)
        L = self.model.length
        w = self.config.pose_weight
        cols = np.flatnonzero(jac.mask)
        sc = jac.scale[cols]
        rows_pose = np.zeros((6, 12))
        rows_pose[:, :6] = np.eye(6)
        weights = np.array([w] * 3 + [w * L] * 3)
        A = np.vstack([jac.J, weights[:, None] * rows_pose, weights[:, None] * jac.J_end])[:, cols] * sc
        est = prev
        pts, pe, Re = jac.points, jac.end_pose.p, jac.end_pose.R
        for _ in range(self.config.max_steps):
            r = np.concatenate([
                (markers - pts).reshape(-1),
                weights * np.concatenate([start.p - est.p0, log_so3(start.R @ est.R0.T)]),
                weights * np.concatenate([end.p - pe, log_so3(end.R @ Re.T)]),
            ])
            AtA = A.T @ A
            AtA[np.diag_indices_from(AtA)] += self.config.damping * (np.trace(AtA) / AtA.shape[0])
            dx = np.linalg.solve(AtA, A.T @ r) * sc
            delta = np.zeros(12)
            delta[cols] = dx
            est = est.perturbed(delta)
            pts, pe, Re = positions_at(self.model, est, self._plan)
        self.last_misfit_m = float(np.sqrt(np.mean(np.sum((markers - pts) ** 2, axis=1))))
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
