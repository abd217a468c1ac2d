"""The t = 0 building blocks shared by estimators: the measured end poses,
the marker misfit of a Γ0, the best-fitting equilibrium among candidates, and the t = 0 start that
every built-in estimator uses (the paper's protocol).

Several equilibria can exist between the same end poses (docs/physics.md), so candidates are collected
— the physical-path solution, and solves seeded from zero, from mirrored moments and from seeded random
wrenches — and the one whose control points best fit the measured markers is kept.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from dloctl.contracts import EstimatorInput, JacobianResult, PluginContext, Pose
from dloctl.errors import ConvergenceError, DloctlError
from dloctl.rod import Gamma0, RodModel, RodShape, solve_clamped_clamped
from dloctl.rod.ivp import PointPlan, plan_points, positions_at

DEFAULT_SEED_SCALE = 3.0  # random candidate seeds: wrench components ~ N(0, this) in units EI/L^2, EI/L

__all__ = ["DEFAULT_SEED_SCALE", "warm_equilibrium", "end_poses", "marker_misfit", "best_equilibrium", "CandidateSearch", "SearchHook", "ShootingStart"]


def end_poses(data_grippers: list[Pose], arms: int, base_pose: Pose | None) -> tuple[Pose, Pose]:
    """(s = 0 pose, s = L pose) from the grippers (two arms) or the clamp and the arm (one arm)."""
    if arms == 2:
        return data_grippers[0], data_grippers[1]
    assert base_pose is not None
    return base_pose, data_grippers[0]


def marker_misfit(model: RodModel, gamma0: Gamma0, plan: PointPlan, markers: np.ndarray) -> float:
    """RMS distance [m] between the model's control points at ``gamma0`` and the finite ``markers``."""
    ok = np.all(np.isfinite(markers), axis=1)
    if not ok.any():
        return 0.0
    pts, _, _ = positions_at(model, gamma0, plan)
    return float(np.sqrt(np.mean(np.sum((pts[ok] - markers[ok]) ** 2, axis=1))))


def best_equilibrium(
    context: PluginContext, start: Pose, end: Pose, markers: np.ndarray, n_random: int, seed_scale: float,
    model: RodModel | None = None, rng: np.random.Generator | None = None,
) -> tuple[RodShape, float, int]:
    """The equilibrium of ``model`` (default: the context's) between ``start`` and ``end`` that best
    fits ``markers`` (n_c, 3); random seeds drawn from ``rng`` (default: the context's).

    Returns (shape, RMS marker misfit [m], number of distinct candidates)."""
    model = model or context.model
    L = model.length
    ei = model.characteristic_bending
    scale = np.array([ei / L**2] * 3 + [ei / L] * 3)
    plan = plan_points(model, context.marker_s)
    found: list[tuple[float, RodShape]] = []
    guesses: list[np.ndarray | None] = [None, np.zeros(6)]
    rng = np.random.default_rng((rng or context.rng).integers(2**32))
    guesses += [rng.normal(0.0, seed_scale, 6) * scale for _ in range(n_random)]
    for guess in guesses:
        try:
            # a seed that fails is dropped: its fallback would be the physical path, already tried
            shape = solve_clamped_clamped(
                model, (start.p, start.R), (end.p, end.R), guess=guess, check_stability=False, fallback=guess is None
            )
        except ConvergenceError:
            continue
        misfit = marker_misfit(model, shape.gamma0, plan, markers)
        if all(np.abs(s.p - shape.p).max() > 1e-6 * L for _, s in found):
            found.append((misfit, shape))
        if guess is None and len(found) == 1:
            # mirrored moment seed of the physical solution: the other buckling branch
            g = shape.gamma0
            guesses.append(np.concatenate([g.n0, -g.m0]))
    if not found:
        raise DloctlError("shooting estimator: no model equilibrium between the measured end poses")
    misfit, shape = min(found, key=lambda item: item[0])
    return shape, misfit, len(found)


def warm_equilibrium(context: PluginContext, data: EstimatorInput, model: RodModel | None = None) -> Gamma0 | None:
    """Γ0 of the model's equilibrium between the measured end poses, warm-started from
    ``data.previous`` (no stability test: a warm start stays on its branch); None if it fails."""
    start, end = end_poses(data.grippers, context.arms, context.base_pose)
    try:
        shape = solve_clamped_clamped(model or context.model, (start.p, start.R), (end.p, end.R), guess=data.previous,
                                      check_stability=False)
    except ConvergenceError:
        return None
    return shape.gamma0


class CandidateSearch:
    """Γ̂0 at t = 0: the equilibrium of the model between the measured end poses that best fits the
    markers, among ``candidates`` seeded random starts on top of the physical path, zero and mirrored
    seeds (random wrench components ~ N(0, seed_scale) in units EI/L^2, EI/L). Draws from a stream of
    its own: how many searches run (a model choice) must not change what other plugins draw."""

    def __init__(self, context: PluginContext, candidates: int, seed_scale: float = DEFAULT_SEED_SCALE) -> None:
        self.context = context
        self.candidates, self.seed_scale = int(candidates), float(seed_scale)
        self.last_misfit_m = float("nan")
        self.found = 0
        self.rng = context.rng.spawn(1)[0]
        self.before_search: Callable[[], None] | None = None  # called before each search (the loop's restart hold)

    def initialize(self, data: EstimatorInput, model: RodModel | None = None) -> Gamma0:
        if self.before_search is not None:
            self.before_search()
        start, end = end_poses(data.grippers, self.context.arms, self.context.base_pose)
        shape, self.last_misfit_m, self.found = best_equilibrium(
            self.context, start, end, data.frame.markers, self.candidates, self.seed_scale, model, self.rng,
        )
        return shape.gamma0


class SearchHook:
    """``on_restart`` (:class:`~dloctl.contracts.RestartingEstimator`) for an estimator whose fresh searches
    are its :class:`CandidateSearch` ``_initial``'s: the loop's hook runs before every one of them — the
    t = 0 one, a restart, a re-estimation after a reset."""

    _initial: CandidateSearch

    @property
    def on_restart(self) -> Callable[[], None] | None:
        return self._initial.before_search

    @on_restart.setter
    def on_restart(self, hook: Callable[[], None] | None) -> None:
        self._initial.before_search = hook


class ShootingStart(SearchHook):
    """Base of the estimators whose t = 0 estimate is the shooting one (the paper's protocol) and whose
    cycles refine the previous estimate with the previous cycle's Jacobian."""

    def __init__(self, context: PluginContext, initial_candidates: int) -> None:
        self.context = context
        self.model: RodModel = context.model
        self._initial = CandidateSearch(context, initial_candidates)

    def initialize(self, data: EstimatorInput) -> Gamma0:
        return self._initial.initialize(data)

    def resolve(self, data: EstimatorInput) -> Gamma0:
        """A fresh shooting estimate: warm-started from the previous one, the t = 0 search if that fails."""
        gamma0 = warm_equilibrium(self.context, data)
        return gamma0 if gamma0 is not None else self._initial.initialize(data)

    def ends(self, data: EstimatorInput) -> tuple[Pose, Pose]:
        """(s = 0 pose, s = L pose) as measured this cycle."""
        return end_poses(data.grippers, self.context.arms, self.context.base_pose)

    @staticmethod
    def previous_jacobian(data: EstimatorInput) -> JacobianResult | None:
        """The previous cycle's Jacobian (with its s = L block), or None when there is nothing to refine.
        Its J is the model's own: where the loop stepped with another map (``J_model`` set: a learned
        correction, the simulated object's own map), the estimator linearises the model, not that map."""
        jac = data.jacobian
        if data.previous is None or jac is None or jac.J_end is None:
            return None
        if jac.J_model is not None:
            return dataclasses.replace(jac, J=jac.model_J, J_model=None)
        return jac
