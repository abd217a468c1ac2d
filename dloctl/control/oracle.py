"""Jacobian plugin ``oracle`` (simulation only): eq. (2) on the true object's own map.

A research instrument, not a controller for a cell: it tells how far the loop gets when the map from the
grippers' motion to the markers' motion is exactly the object's, whatever the model's structure, so
that a Jacobian or estimator can be judged against what a perfect one would do (docs/robustness.md,
"The true object's own map").

Each shape step the analytic Jacobian of the model at Γ̂0 is computed as usual (``inner``: its J_end,
the control points, the fold margin and the trace's rod are the model's), and its marker rows are
replaced by J = J_true G: J_true (3 n_c, 6 arms) the simulated object's derivative of its markers with
respect to its grasped ends' poses (:meth:`dloctl.simrobot.BranchFollowingWorld.marker_map`: central
differences of warm-started equilibria, the object itself not moved), G = ∂u/∂Γ0 the model's end map
(identity on p0, θ0 for s = 0 with two arms, J_end for s = L; :func:`dloctl.control.law.end_rows`). The
chain rule needs no inverse of G, so it holds next to the model's folds. The map is of the object's
*ends*; the loop moves the grippers, which differ from the ends by a grasp offset or a slip
(``robot.params.grasp_offset_*``, ``slip_*``): the same map up to that lever (millimetres against the
object's length).

Where a moved end meets no equilibrium next to the object's (at a fold of the object) the last map is
kept (``failures``), and before any the step is the model's own; a moved solve is not checked for a jump
to another branch. ``every`` = N holds the measured map for N calls (shape steps, and the estimate the
loop prepares before a real-time trial's first cycle): a map measured now and then, as a probing
controller would; ``step_m`` / ``step_rad`` size the differences (default 0.1 mm / 1 mrad; e.g. 4 mm / 5 mrad: what probes of that
size would see of the object's nonlinearity, without their noise, their time or their risk).

Frames and units: world frame, SI; rotations as world-frame rotation vectors [rad].
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from dloctl.contracts import JacobianResult, ParameterDirections, PluginContext
from dloctl.control.analytic import AnalyticConfig, AnalyticJacobian
from dloctl.control.law import end_rows
from dloctl.errors import ConfigError, ConvergenceError
from dloctl.rod import Gamma0, RodModel
from dloctl.rod.ivp import PointPlan
from dloctl.validation import spec

__all__ = ["OracleConfig", "OracleJacobian"]


@dataclass
class OracleConfig:
    """``every``: shape steps the measured map is held for; ``step_m``/``step_rad``: the central
    differences' steps; ``fixed``: as for ``analytic``."""

    every: int = spec(1, ge=1, le=1_000_000, why="shape steps between two measurements of the object's map")
    step_m: float = spec(1e-4, gt=0, le=0.05, unit="m", why="central-difference step of an end's position")
    step_rad: float = spec(1e-3, gt=0, le=0.5, unit="rad", why="central-difference step of an end's orientation")
    fixed: list[str] = field(default_factory=list)


class OracleJacobian:
    """The model's analytic Jacobian with its marker rows taken from the simulated object's own map."""

    Config = OracleConfig

    def __init__(self, config: OracleConfig, context: PluginContext | None = None) -> None:
        world = None if context is None else context.world
        if world is None or not callable(getattr(world, "marker_map", None)):
            raise ConfigError("jacobian=oracle differentiates the simulated object itself: it needs robot=sim_rod or "
                              "robot=der_rod (on a cell use jacobian=analytic or jacobian=adaptive)")
        assert context is not None  # world came from it
        if len(world.marker_s) != len(context.marker_s):
            raise ConfigError(f"jacobian=oracle: the object has {len(world.marker_s)} markers, the loop {len(context.marker_s)} control "
                              "points (it needs one control point per marker)")
        self.config = config
        self.inner = AnalyticJacobian(AnalyticConfig(fixed=list(config.fixed)), context)
        self.mask = self.inner.mask.copy()
        self.world: Any = world
        self.arms = context.arms
        self.measurements = 0
        self.failures = 0  # measurements that met no equilibrium (the last map kept)
        self._steps = 0
        self._map: np.ndarray | None = None

    @property
    def end_block_source(self) -> Any:
        """The Jacobian whose ``J_end`` this one hands on unchanged (the fold guard's gradient)."""
        return self.inner

    def compute(self, model: RodModel, gamma0: Gamma0, plan: PointPlan) -> JacobianResult:
        return self._true(self.inner.compute(model, gamma0, plan))

    def compute_with(self, model: RodModel, gamma0: Gamma0, plan: PointPlan, directions: ParameterDirections,
                     shape: PointPlan | None = None) -> JacobianResult:
        """:meth:`compute` with the inner pass's parameter sensitivities and ``shape``'s points (the
        model's, for the estimator and the trace)."""
        return self._true(self.inner.compute_with(model, gamma0, plan, directions, shape=shape))

    def object_map(self) -> np.ndarray | None:
        """J_true (3 n_c, 6 arms) as the last shape step used it, measured anew every ``every`` steps; where
        a moved end has no equilibrium next to the object's (ConvergenceError: at a fold of the object) the
        last map is kept (counted in ``failures``), None before any."""
        if self._map is None or self._steps % self.config.every == 0:
            try:
                self._map = np.asarray(self.world.marker_map(self.config.step_m, self.config.step_rad), dtype=float)
                self.measurements += 1
            except ConvergenceError:
                self.failures += 1
        self._steps += 1
        return self._map

    def _true(self, res: JacobianResult) -> JacobianResult:
        if res.J_end is None:
            return res
        J_true = self.object_map()
        if J_true is None:  # nothing measured yet: the model's own map this step
            return res
        J = J_true @ end_rows(res.J_end, self.arms)
        return replace(res, J=np.where(self.mask, J, 0.0), J_model=res.J)
