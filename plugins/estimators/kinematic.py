"""Estimator plugin ``kinematic``: Γ̂0 kept on the model's equilibrium at the measured gripper poses.

Each cycle, p0 and R0 are taken from the s = 0 end (gripper or clamp) and n0, m0 are corrected by
chord-Newton steps (the Jacobian is not re-evaluated within a cycle) so that the model's s = L pose matches the measured far gripper, using the s = L
block of the previous cycle's deformation Jacobian (``JacobianResult.J_end``) — a warm-started shooting
step that costs one or two IVPs instead of a full solve. Unlike eq. (4) (``vision``), the estimate
cannot wind up while the arms lag behind their targets. The t = 0 estimate is the ``shooting`` one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dloctl.contracts import EstimatorInput, PluginContext
from dloctl.errors import ConfigError
from dloctl.estimation import ShootingStart
from dloctl.rod import Gamma0
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import log_so3
from dloctl.validation import spec

__all__ = ["KinematicEstimator", "KinematicConfig"]


@dataclass
class KinematicConfig:
    max_steps: int = spec(3, ge=1, le=100)  # Gauss-Newton steps per cycle
    tolerance_m: float = spec(1e-6, gt=0, le=1.0, unit="m")  # far-end position residual that ends the steps [m]
    initial_candidates: int = spec(8, ge=0, le=1000)
    resolve_above_m: float = spec(0.01, gt=0, le=10.0, unit="m")  # residual after the steps beyond which a full shooting solve runs


class KinematicEstimator(ShootingStart):
    Config = KinematicConfig

    def __init__(self, config: KinematicConfig, context: PluginContext) -> None:
        if config.max_steps < 1:
            raise ConfigError(f"estimator kinematic: max_steps must be >= 1, got {config.max_steps!r}")
        super().__init__(context, config.initial_candidates)
        self.config = config
        self._plan = plan_points(self.model, np.array([self.model.length]))
        self.last_residual_m = float("nan")

    def update(self, data: EstimatorInput) -> Gamma0:
        jac = self.previous_jacobian(data)
        if jac is None or data.previous is None:
            return self.initialize(data)
        prev = data.previous
        start, end = self.ends(data)
        L = self.model.length
        d_start = np.concatenate([start.p - prev.p0, log_so3(start.R @ prev.R0.T)])
        assert jac.J_end is not None  # previous_jacobian returns only Jacobians with their s = L block
        A = jac.J_end[:, 6:12]
        B = jac.J_end[:, 0:6]
        est = prev
        pe, Re = jac.end_pose.p, jac.end_pose.R
        first = True
        for _ in range(self.config.max_steps):
            r_end = np.concatenate([end.p - pe, log_so3(end.R @ Re.T)])
            rhs = r_end - (B @ d_start if first else 0.0)
            # columns scaled by the characteristic force/moment so lstsq sees an O(1) problem
            scale = jac.scale[6:12]
            dnm = np.linalg.lstsq(A * scale, rhs, rcond=1e-10)[0] * scale
            est = Gamma0(start.p, start.R, est.n0 + dnm[:3], est.m0 + dnm[3:])
            first = False
            _, pe, Re = positions_at(self.model, est, self._plan)
            self.last_residual_m = float(np.linalg.norm(end.p - pe) + L * np.linalg.norm(log_so3(end.R @ Re.T)))
            if self.last_residual_m < self.config.tolerance_m:
                break
        if self.last_residual_m > self.config.resolve_above_m:
            return self.resolve(data)
        return est
