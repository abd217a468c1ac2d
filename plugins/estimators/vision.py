"""Estimator plugin ``vision``: paper eq. (4), Γ̂0,k = Γ̂0,k-1 + K J^†_{k-1} ε_k.

The step K J^†_{k-1} ε_k reuses the previous cycle's Jacobian and the current marker error. With
``pose_from_robot`` the estimate's p0, R0 are replaced by the measured pose of the s = 0 end (the
gripper, or the clamp), which the paper notes is known from the robot. The t = 0 estimate comes from the
``shooting`` estimator (the paper's protocol).
"""

from __future__ import annotations

from dataclasses import dataclass

from dloctl.contracts import EstimatorInput, PluginContext
from dloctl.estimation import ShootingStart
from dloctl.rod import Gamma0
from dloctl.validation import spec

__all__ = ["VisionEstimator", "VisionConfig"]


@dataclass
class VisionConfig:
    pose_from_robot: bool = True
    initial_candidates: int = spec(8, ge=0, le=1000)


class VisionEstimator(ShootingStart):
    Config = VisionConfig

    def __init__(self, config: VisionConfig, context: PluginContext) -> None:
        super().__init__(context, config.initial_candidates)
        self.config = config

    def update(self, data: EstimatorInput) -> Gamma0:
        prev = data.previous
        if prev is None:
            return self.initialize(data)
        est = prev if data.step is None else prev.perturbed(data.step)
        if self.config.pose_from_robot:
            start, _ = self.ends(data)
            est = Gamma0(start.p, start.R, est.n0, est.m0)
        return est
