"""Estimator plugin ``shooting``: Γ̂0 from the measured end poses by a clamped–clamped solve on the model.

The t = 0 estimate is the best-fitting equilibrium among candidates (:class:`dloctl.estimation.CandidateSearch`,
the paper's t = 0 estimate; several equilibria can exist between the same end poses, docs/physics.md).
``update`` re-solves warm-started from the previous estimate each cycle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from dloctl.contracts import EstimatorInput, PluginContext
from dloctl.estimation import DEFAULT_SEED_SCALE, CandidateSearch, warm_equilibrium
from dloctl.rod import Gamma0, RodModel
from dloctl.validation import spec

__all__ = ["ShootingEstimator", "ShootingConfig"]


@dataclass
class ShootingConfig:
    candidates: int = spec(8, ge=0, le=1000)  # seeded random starts on top of the physical path, zero and mirrored seeds
    seed_scale: float = spec(DEFAULT_SEED_SCALE, gt=0, le=1000.0)  # random seeds: wrench components ~ N(0, seed_scale) in units EI/L^2, EI/L


class ShootingEstimator:
    Config = ShootingConfig

    def __init__(self, config: ShootingConfig, context: PluginContext) -> None:
        self.config = config
        self.context = context
        self.last_misfit_m = float("nan")
        self.candidates = 0
        self._search = CandidateSearch(context, config.candidates, config.seed_scale)

    @property
    def on_restart(self) -> Callable[[], None] | None:
        """The loop's hook before each candidate search (``contracts.RestartingEstimator``)."""
        return self._search.before_search

    @on_restart.setter
    def on_restart(self, hook: Callable[[], None] | None) -> None:
        self._search.before_search = hook

    def initialize(self, data: EstimatorInput, model: RodModel | None = None) -> Gamma0:
        gamma0 = self._search.initialize(data, model)
        self.last_misfit_m, self.candidates = self._search.last_misfit_m, self._search.found
        return gamma0

    def update(self, data: EstimatorInput) -> Gamma0:
        gamma0 = warm_equilibrium(self.context, data)
        return gamma0 if gamma0 is not None else self.initialize(data)


