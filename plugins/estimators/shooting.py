"""Estimator plugin ``shooting``: Γ̂0 from the measured end poses by a clamped–clamped solve on the model.

The t = 0 estimate is the best-fitting equilibrium among candidates (:class:`dloctl.estimation.CandidateSearch`,
the paper's t = 0 estimate; several equilibria can exist between the same end poses, docs/physics.md).
``update`` re-solves warm-started from the previous estimate each cycle.
"""

from __future__ import annotations

from dataclasses import dataclass

from dloctl.contracts import EstimatorInput, PluginContext
from dloctl.estimation import DEFAULT_SEED_SCALE, CandidateSearch, SearchHook, warm_equilibrium
from dloctl.rod import Gamma0, RodModel
from dloctl.validation import spec

__all__ = ["ShootingEstimator", "ShootingConfig"]


@dataclass
class ShootingConfig:
    candidates: int = spec(8, ge=0, le=1000)  # seeded random starts on top of the physical path, zero and mirrored seeds
    seed_scale: float = spec(DEFAULT_SEED_SCALE, gt=0, le=1000.0)  # random seeds: wrench components ~ N(0, seed_scale) in units EI/L^2, EI/L


class ShootingEstimator(SearchHook):
    Config = ShootingConfig

    def __init__(self, config: ShootingConfig, context: PluginContext) -> None:
        self.config = config
        self.context = context
        self.last_misfit_m = float("nan")
        self.candidates = 0
        self._initial = CandidateSearch(context, config.candidates, config.seed_scale)

    def initialize(self, data: EstimatorInput, model: RodModel | None = None) -> Gamma0:
        gamma0 = self._initial.initialize(data, model)
        self.last_misfit_m, self.candidates = self._initial.last_misfit_m, self._initial.found
        return gamma0

    def update(self, data: EstimatorInput) -> Gamma0:
        gamma0 = warm_equilibrium(self.context, data)
        return gamma0 if gamma0 is not None else self.initialize(data)


