"""The stiffness scale α = e^θ of (EIx, EIy, GJ) that the ``fit`` and ``force_torque`` estimators
carry, and what they share to estimate it and the further unknowns (docs/estimation.md):

- :class:`AdaptedModel`: the configured model with θ and the unknowns applied, rebuilt only when the
  estimate moved past ``refresh``, and the columns of θ and the model unknowns: forward sensitivities
  (``columns=exact``) or finite differences of rebuilt models (``columns=fd``);
- :class:`AdaptingStart`: the base of the estimators that adapt their model (both built-ins);
- :class:`StiffnessSearch`: θ at t = 0 — continuation of an equilibrium's branch through the range
  (steps of :data:`SWEEP_STEP` in θ, the wrench scaled with α as the warm start: the same shape without
  gravity), fresh candidates at a grid of stiffnesses when that branch fits badly, and
  :func:`golden_section` between the best point's neighbours;
- the per-cycle Gauss–Newton pieces: a model's column (:func:`model_column`), the grasped ends' rows
  (:func:`pose_residuals`) and the damped solve (:func:`damped_step`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from dloctl.contracts import ParameterColumns, ParameterDirections, PluginContext, Pose
from dloctl.control.linalg import normal_solve_into
from dloctl.control.variational import parameter_sensitivities
from dloctl.errors import ConfigError, ConvergenceError, DloctlError
from dloctl.estimation.start import DEFAULT_SEED_SCALE, CandidateSearch, ShootingStart, best_equilibrium, marker_misfit
from dloctl.estimation.unknowns import ModelParameters, Unknowns
from dloctl.rod import Gamma0, RodModel, solve_clamped_clamped
from dloctl.rod.ivp import PointPlan, in_plan_order, plan_points, positions_at, same_plan
from dloctl.rod.so3 import log_so3
from dloctl.validation import spec

__all__ = [
    "LOG_STEP", "SWEEP_STEP", "REFINE_ITERATIONS", "StiffnessConfig", "log_range", "AdaptedModel", "AdaptingStart", "BranchPoint", "StiffnessSearch",
    "golden_section", "model_column", "pose_residuals", "damped_step",
]

LOG_STEP = 0.05  # θ step of the stiffness column's finite difference
SENSITIVITY_LANES = 12  # directions per pass of variational.parameter_sensitivities
SWEEP_STEP = 0.1  # θ step of the t = 0 continuation along a branch
REFINE_ITERATIONS = 14  # golden-section steps (the bracket shrinks to 0.2 * 0.618^14 ~ 2e-4 in θ)

T = TypeVar("T")


@dataclass
class StiffnessConfig:
    """The stiffness settings of an adapting estimator (``estimator.params.*``; the base of ``fit``'s and
    ``force_torque``'s configs, which add their own fields after these)."""

    initial_candidates: int = spec(8, ge=0, le=1000)  # t = 0: seeded random candidate equilibria on top of the physical path
    adapt_stiffness: bool = True  # estimate the bending/torsion stiffness scale α online
    stiffness_range: list[float] = spec([0.25, 4.0], gt=0, le=1000.0, length=2, ordered=True, why="bounds [lo, hi] of α, lo <= 1 <= hi")
    stiffness_prior_m: float = spec(0.02, gt=0, le=10.0, unit="m")  # residual [m] that one e-fold change of α per cycle costs
    stiffness_refit_m: float = spec(0.002, gt=0, le=10.0, unit="m")  # t = 0: worse RMS marker fit than this along the start's branch -> new candidates
    stiffness_grid: int = spec(4, ge=1, le=100)  # ... at this many stiffnesses, log-spaced inside the range
    model_refresh: float = spec(0.002, gt=0, le=1.0)  # rebuild the model when log α moved by more than this
    # the columns of θ and the model unknowns: "fd", finite differences of rebuilt models (a model per
    # column, each integrated); "exact", their forward sensitivities in one compiled pass over the model
    # in use (dloctl.control.variational.parameter_sensitivities; docs/estimation.md, "Exact columns")
    columns: str = spec("fd", pattern="fd|exact", why="fd (finite differences of rebuilt models) or exact (forward sensitivities)")


def log_range(key: str, values: list[float]) -> tuple[float, float]:
    """(log lo, log hi) of a factor's range ``values`` = [lo, hi] with 0 < lo <= 1 <= hi (finite);
    ConfigError naming ``estimator.params.<key>`` otherwise."""
    lo_hi = list(values)
    if len(lo_hi) != 2 or not 0 < lo_hi[0] <= 1.0 <= lo_hi[1] or not math.isfinite(lo_hi[1]):
        raise ConfigError(f"estimator.params.{key} must be [lo, hi] with 0 < lo <= 1 <= hi, got {lo_hi!r}")
    return math.log(lo_hi[0]), math.log(lo_hi[1])


class AdaptedModel:
    """The configured model ``base`` with the estimate applied: its stiffness scaled by α = e^θ
    (``log_stiffness``) and the model unknowns of ``unknowns``. ``model`` is built at (``model_theta``,
    ``unknowns.model_values``) and rebuilt when θ moved by more than ``refresh`` or a model unknown by
    more than ``refresh`` / :data:`LOG_STEP` of its step. With ``exact``, θ's column and those of the
    model components whose spec has a sensitivity (``exact_index``) are forward sensitivities of
    ``model`` (:meth:`exact_columns`); the others (``fd_index``; every model component without
    ``exact``) are finite differences of ``column_models``, ``model`` with each grown by its step, and
    without ``exact`` θ's of ``model_h``, ``model`` at θ + :data:`LOG_STEP`."""

    def __init__(self, base: RodModel, unknowns: Unknowns, refresh: float, exact: bool = False) -> None:
        self.base, self.unknowns, self.refresh, self.exact = base, unknowns, float(refresh), exact
        has = {i for s in unknowns.specs if s.sensitivity is not None for i in range(unknowns.size)[unknowns.slices[s.name]]}
        self.exact_index = np.array([i for i in unknowns.model_index if exact and i in has], dtype=int)
        self.fd_index = np.array([i for i in unknowns.model_index if i not in set(self.exact_index.tolist())], dtype=int)
        self.log_stiffness = 0.0  # θ = log α, α multiplies the configured (EIx, EIy, GJ)
        self.model_theta = 0.0  # θ of the model in use
        # with exact columns ``model`` has the unknowns' structure from the start (the profile's pieces:
        # the sensitivities are per piece); at neutral values it is the configured rod. The estimator
        # integrates with it from the t = 0 search on (which sets it with force=True)
        self.model = self.at(0.0) if exact else base
        self.model_h = base if exact else self.at(LOG_STEP)
        self.column_models = self._column_models()
        self._asked: tuple[ParameterDirections, Gamma0, RodModel] | None = None  # what ask() last gave, at which Γ0, on which model
        self.supplied_columns = 0  # exact columns taken from a Jacobian's pass (exact_columns' supplied)
        self._forcing: tuple[RodModel, np.ndarray] | None = None  # directions()' forcing and the model it is for
        self._equal_plans: tuple[PointPlan, PointPlan] | None = None  # the last two plans found equal (_same_plans)

    @property
    def stiffness_scale(self) -> float:
        """The estimate α of the true/configured bending-torsion stiffness ratio."""
        return math.exp(self.log_stiffness)

    def at(
        self, theta: float, vector: np.ndarray | None = None, scaled: dict[tuple[float, float, float], RodModel] | None = None
    ) -> RodModel:
        """The model at stiffness θ and unknowns ``vector`` (default: the model's values); ``scaled``:
        see :meth:`ModelParameters.build`."""
        a = math.exp(theta)
        return self.unknowns.parameters(ModelParameters((a, a), a), vector).build(self.base, scaled)

    def _column_models(self, scaled: dict[tuple[float, float, float], RodModel] | None = None) -> list[RodModel]:
        """The finite-difference columns' models, one per component of ``fd_index``."""
        return [self.at(self.model_theta, v, scaled) for v in self.unknowns.column_vectors(self.fd_index)]

    def set(self, theta: float, force: bool = False, values: np.ndarray | None = None) -> float:
        """Set the estimate θ (and the unknowns' ``values``); rebuild the models when either moved past
        ``refresh`` (or ``force``). Returns the factor by which the model's uniform stiffness changed
        (1.0 if kept): the wrench (n0, m0) moves with it to keep the shape."""
        self.log_stiffness = theta
        u = self.unknowns
        if values is not None:
            u.values = np.asarray(values, dtype=float)
        moved = u.moved() * LOG_STEP > self.refresh
        if not force and not moved and abs(theta - self.model_theta) <= self.refresh:
            return 1.0
        factor = math.exp(theta - self.model_theta)
        self.model_theta = theta
        u.model_values = u.values.copy()
        scaled: dict[tuple[float, float, float], RodModel] = {}  # without a profile, the columns' models share the scaled copy
        self.model = self.at(theta, scaled=scaled)
        if not self.exact:
            self.model_h = self.at(theta + LOG_STEP, scaled=scaled)
        self.column_models = self._column_models(scaled)
        return factor

    def stiffness_column(
        self, prev: Gamma0, plan: PointPlan, at: tuple[np.ndarray, np.ndarray, np.ndarray], weights: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """θ's column at the model's θ: α and (n0, m0) of ``prev`` grown together by e^h (the pair that
        leaves the shape unchanged without gravity, so it measures only what the data can tell)."""
        if self.exact:
            pts, pos, rot = self.exact_columns(prev, plan, weights, theta=True, components=False)
            return pts[:, 0], pos[:, 0], rot[:, 0]
        f = math.exp(LOG_STEP)
        return model_column(self.model_h, Gamma0(prev.p0, prev.R0, prev.n0 * f, prev.m0 * f), plan, at, weights, LOG_STEP)

    def directions(self, prev: Gamma0, theta: bool = True, components: bool = True) -> ParameterDirections:
        """The exact columns' directions at ``prev`` on the model in use: θ first (with ``theta``: α and
        (n0, m0) grown together, as :meth:`stiffness_column`), then each component of ``exact_index``
        (with ``components``)."""
        model = self.model
        u = self.unknowns
        cached = self._forcing if theta and components else None
        if cached is not None and cached[0] is model:  # the forcing depends on the model alone (its values); never modified
            D = cached[1]
        else:
            specs = [s for s in u.specs if s.apply is not None and s.sensitivity is not None] if components else []
            D = np.zeros((int(theta) + sum(s.size for s in specs), model.breaks.size - 1, 9))
            if theta:  # Kbt^-1 x e^-θ
                D[0, :, 3:6] = -1.0 / model.bending_stiffness
            j = int(theta)
            for s in specs:
                assert s.sensitivity is not None  # filtered above
                D[j : j + s.size] = s.sensitivity(model, u.get(s.name, u.model_values))
                j += s.size
            if theta and components:
                self._forcing = (model, D)
        T0 = np.zeros((12, D.shape[0]))
        if theta:  # ... and the wrench x e^θ
            T0[6:9, 0], T0[9:12, 0] = prev.n0, prev.m0
        return ParameterDirections(D, T0)

    def ask(self, model: RodModel, prev: Gamma0) -> ParameterDirections | None:
        """The directions of :meth:`exact_columns` (θ and every exact component) at ``prev`` for a
        Jacobian's pass on ``model`` (:class:`~dloctl.contracts.SensitivityEstimator`), remembered so that
        :meth:`exact_columns` knows them again; None when there is nothing to ask (finite-difference
        columns, ``model`` not the one in use, more directions than one pass carries)."""
        self._asked = None
        if not self.exact or model is not self.model or 1 + self.exact_index.size > SENSITIVITY_LANES:
            return None
        dirs = self.directions(prev)
        self._asked = (dirs, prev, model)
        return dirs

    def _same_plans(self, a: PointPlan, b: PointPlan) -> bool:
        """:func:`same_plan`, remembering the last pair found equal (the loop's plan and the estimator's
        own: the same two objects every cycle; a plan is never modified)."""
        hit = self._equal_plans
        if hit is not None and hit[0] is a and hit[1] is b:
            return True
        if same_plan(a, b):
            self._equal_plans = (a, b)
            return True
        return False

    def exact_columns(
        self, prev: Gamma0, plan: PointPlan, weights: np.ndarray, theta: bool = True, components: bool = True,
        supplied: ParameterColumns | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The exact columns at ``prev`` on the model in use, one per direction of :meth:`directions`.
        Returns (markers (3 n_c, nd) in the plan's order, s = L position rows (3, nd), s = L rotation rows
        (3, nd)), the end rows weighted by ``weights`` (6,), world frame: the derivatives the
        finite-difference columns approximate. ``supplied``: a Jacobian's pass's columns (the loop's
        Jacobian at ``prev``), taken when they are for the directions :meth:`ask` gave at this ``prev`` on
        this model (the same numbers to the last bit), else integrated here."""
        asked = self._asked
        if (supplied is not None and asked is not None and theta and components and supplied.directions is asked[0]
                and prev is asked[1] and self.model is asked[2] and supplied.plan is not None and self._same_plans(supplied.plan, plan)):
            self.supplied_columns += 1
            return supplied.J, *_weighted_end_rows(supplied.J_end, weights)
        model = self.model
        g = model.grid
        dirs = self.directions(prev, theta, components)
        D, T0 = dirs.forcing, dirs.initial
        nd = D.shape[0]
        k = plan.idx.shape[0]
        Jp, Je = np.empty((3 * k, nd)), np.empty((6, nd))
        pts, pe, Re = np.empty((k, 3)), np.empty(3), np.empty((3, 3))
        for a in range(0, nd, SENSITIVITY_LANES):  # a pass carries at most 12 directions (13 with 8 pieces + all)
            b = min(nd, a + SENSITIVITY_LANES)
            Jpc, Jec = np.empty((3 * k, b - a)), np.empty((6, b - a))
            parameter_sensitivities(prev.p0, prev.R0, prev.n0, prev.m0, g.h, g.packed, g.layout.piece,
                                    np.ascontiguousarray(D[a:b]), np.ascontiguousarray(T0[:, a:b]), plan.idx, plan.off,
                                    Jpc, Jec, pts, pe, Re)
            Jp[:, a:b], Je[:, a:b] = Jpc, Jec
        return in_plan_order(Jp, plan.order), *_weighted_end_rows(Je, weights)  # the kernel works in arclength order


def _weighted_end_rows(J_end: np.ndarray, weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(s = L position rows (3, nd), rotation rows (3, nd)) of ``J_end`` (6, nd) weighted by ``weights`` (6,)."""
    return weights[:3, None] * J_end[:3], weights[3:, None] * J_end[3:]


def model_column(
    model: RodModel, gamma0: Gamma0, plan: PointPlan, at: tuple[np.ndarray, np.ndarray, np.ndarray],
    weights: np.ndarray, h: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Finite-difference column of a changed ``model`` integrated from ``gamma0``, against ``at`` =
    (control points (n_c, 3) [m], s = L position (3,) [m], s = L rotation (3, 3)), world frame: (markers
    (3 n_c,), s = L position rows (3,), s = L rotation rows (3,)), the end rows weighted by ``weights``
    (6,) (rotations as rotation vectors [rad] times their weight), all divided by the step ``h``."""
    pts, pe, Re = at
    p, p_end, R_end = positions_at(model, gamma0, plan)
    return ((p - pts) / h).reshape(-1), weights[:3] * (p_end - pe) / h, weights[3:] * log_so3(R_end @ Re.T) / h


def pose_residuals(
    r: np.ndarray, row: int, weights: np.ndarray, measured: tuple[Pose, Pose], gamma0: Gamma0, end: tuple[np.ndarray, np.ndarray]
) -> None:
    """The grasped ends' 12 residual rows from ``row``: ``weights`` (6,) x (s = 0 pose measured − the
    estimate's (p0, R0); s = L pose measured − the model's ``end`` = (p (3,), R (3, 3))), rotations as
    rotation vectors, world frame."""
    start, stop = measured
    r[row : row + 3] = weights[:3] * (start.p - gamma0.p0)
    r[row + 3 : row + 6] = weights[3:] * log_so3(start.R @ gamma0.R0.T)
    r[row + 6 : row + 9] = weights[:3] * (stop.p - end[0])
    r[row + 9 : row + 12] = weights[3:] * log_so3(stop.R @ end[1].T)


def damped_step(A: np.ndarray, r: np.ndarray, damping: float, out: np.ndarray) -> bool:
    """``out`` <- the Levenberg step (A^T A + δ I)^-1 A^T r, δ = ``damping`` x mean diagonal: the
    compiled Cholesky, LU when the damped Gram matrix is not numerically positive definite. Returns
    False, with ``out`` zero (no step), when the step is not finite: a Gram matrix that overflows or is
    singular, as at the forces of a trial that has run away (hundreds of N on a steel cable)."""
    if not normal_solve_into(A, r, damping, out):
        n = A.shape[1]
        with np.errstate(over="ignore", invalid="ignore"):
            AtA = A.T @ A
            AtA.flat[:: n + 1] += damping * (np.trace(AtA) / n)
            try:
                out[:] = np.linalg.solve(AtA, A.T @ r)
            except np.linalg.LinAlgError:
                out[:] = np.nan
    if np.all(np.isfinite(out)):
        return True
    out[:] = 0.0
    return False


def golden_section(
    f: Callable[[float], tuple[float, T]], a: float, b: float, iterations: int = REFINE_ITERATIONS
) -> tuple[tuple[float, T], tuple[float, T]]:
    """Golden-section search of the cost ``f(x)[0]`` on [a, b]: the last two evaluations (f(c), f(d)),
    c < d, each (cost, what ``f`` found there)."""
    invphi = (math.sqrt(5.0) - 1.0) / 2.0
    c, d = b - invphi * (b - a), a + invphi * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(iterations):
        if fc[0] < fd[0]:
            b, d, fd = d, c, fc
            c = b - invphi * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + invphi * (b - a)
            fd = f(d)
    return fc, fd


@dataclass(frozen=True)
class BranchPoint:
    """An equilibrium between the measured ends at stiffness θ: its Γ0, its model, and its RMS marker misfit [m]."""

    theta: float
    gamma0: Gamma0
    model: RodModel
    misfit: float


class StiffnessSearch:
    """θ at t = 0 on the branches of the model's equilibria between the measured ends (module doc):
    within ``bounds`` (log α), a branch whose best RMS marker fit is worse than ``refit_m`` [m] calls for
    ``grid`` fresh candidate searches (``initial``'s settings and random stream) spread over the range."""

    def __init__(
        self, context: PluginContext, adapted: AdaptedModel, bounds: tuple[float, float], refit_m: float, grid: int,
        initial: CandidateSearch,
    ) -> None:
        self.context, self.adapted, self.bounds = context, adapted, bounds
        self.refit_m, self.grid, self.initial = float(refit_m), int(grid), initial
        self.plan = plan_points(context.model, context.marker_s)

    def point(self, theta: float, gamma0: Gamma0, markers: np.ndarray, model: RodModel | None = None) -> BranchPoint:
        """``gamma0`` as a point at θ, its misfit to ``markers`` (n_c, 3) [m] measured."""
        model = model or self.adapted.at(theta)
        return BranchPoint(theta, gamma0, model, marker_misfit(model, gamma0, self.plan, markers))

    def solve_at(self, theta: float, near: BranchPoint, ends: tuple[Pose, Pose], markers: np.ndarray) -> BranchPoint | None:
        """The equilibrium at θ between ``ends``, warm-started from ``near`` with its wrench scaled to θ;
        None past a fold of the branch."""
        f = math.exp(theta - near.theta)
        g = near.gamma0
        model = self.adapted.at(theta)
        start, end = ends
        try:
            shape = solve_clamped_clamped(
                model, (start.p, start.R), (end.p, end.R),
                guess=np.concatenate([g.n0 * f, g.m0 * f]), check_stability=False, max_iterations=15, fallback=False,
            )
        except ConvergenceError:
            return None
        return self.point(theta, shape.gamma0, markers, model)

    def branch(self, origin: BranchPoint, ends: tuple[Pose, Pose], markers: np.ndarray) -> list[BranchPoint]:
        """``origin`` and the points of its branch up and down the range, each until the branch folds."""
        lo, hi = self.bounds
        found = [origin]
        for direction in (1.0, -1.0):
            near = origin
            while lo - 1e-12 <= near.theta + direction * SWEEP_STEP <= hi + 1e-12:
                nxt = self.solve_at(near.theta + direction * SWEEP_STEP, near, ends, markers)
                if nxt is None:
                    break  # the branch ends (a fold) before the range does
                near = nxt
                found.append(nxt)
        return found

    def candidates(self, theta0: float, gamma0: Gamma0, ends: tuple[Pose, Pose], markers: np.ndarray) -> list[BranchPoint]:
        """The branch through (θ0, ``gamma0``); if none of it fits within ``refit_m`` (the start sat on a
        branch the object is not on), also the branches of the best-fitting candidate equilibrium at
        each of ``grid`` stiffnesses spread over the range (swept even when worse at its own stiffness:
        off it, it may fit far better)."""
        found = self.branch(self.point(theta0, gamma0, markers), ends, markers)
        if min(p.misfit for p in found) > self.refit_m:
            lo, hi = self.bounds
            start, end = ends
            for i in range(self.grid):
                theta = lo + (i + 0.5) * (hi - lo) / self.grid
                model = self.adapted.at(theta)
                try:
                    shape, _, _ = best_equilibrium(
                        self.context, start, end, markers, self.initial.candidates, DEFAULT_SEED_SCALE, model, self.initial.rng,
                    )
                except DloctlError:
                    continue
                found += self.branch(self.point(theta, shape.gamma0, markers, model), ends, markers)
        return found

    def refine(
        self, best: BranchPoint, ends: tuple[Pose, Pose], markers: np.ndarray, cost: Callable[[BranchPoint], float]
    ) -> tuple[tuple[float, BranchPoint | None], tuple[float, BranchPoint | None]]:
        """Golden section of ``cost`` over θ within one sweep step of ``best`` (solves warm-started from
        it; a failed solve costs inf): the last two evaluations, see :func:`golden_section`."""
        lo, hi = self.bounds

        def f(theta: float) -> tuple[float, BranchPoint | None]:
            p = self.solve_at(theta, best, ends, markers)
            return (math.inf, None) if p is None else (cost(p), p)

        return golden_section(f, max(best.theta - SWEEP_STEP, lo), min(best.theta + SWEEP_STEP, hi))


class AdaptingStart(ShootingStart):
    """Base of the estimators that adapt their model (an ``AdaptingEstimator``): the shooting start,
    :attr:`adapted` (θ and ``unknowns`` on the configured model, rebuilt past ``refresh``) and
    :attr:`search` (θ at t = 0 within ``bounds``, log α). :attr:`model`, what the loop integrates and
    differentiates, is the adapted model in use."""

    def __init__(
        self, context: PluginContext, initial_candidates: int, unknowns: Unknowns, bounds: tuple[float, float],
        refresh: float, refit_m: float, grid: int, columns: str = "fd",
    ) -> None:
        super().__init__(context, initial_candidates)
        self.adapted = AdaptedModel(context.model, unknowns, refresh, exact=columns == "exact")
        self.search = StiffnessSearch(context, self.adapted, bounds, refit_m, grid, self._initial)

    @property
    def stiffness_scale(self) -> float:
        """The estimate α of the object's (EIx, EIy, GJ) over the configured model's."""
        return self.adapted.stiffness_scale

    @property
    def base_model(self) -> RodModel:
        """The configured model the estimate adapts (settable: a benchmark gives it the object's exact
        stiffness; the models in use are rebuilt from it at the next refresh)."""
        return self.adapted.base

    @base_model.setter
    def base_model(self, model: RodModel) -> None:
        self.adapted.base = model

    def set_stiffness(self, theta: float, force: bool = False, values: np.ndarray | None = None) -> float:
        """:meth:`AdaptedModel.set` (θ and the unknowns' ``values``), :attr:`model` following it. Returns
        the factor by which the model's uniform stiffness changed (1.0 if kept)."""
        factor = self.adapted.set(theta, force, values)
        self.model = self.adapted.model
        return factor
