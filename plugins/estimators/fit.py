"""Estimator plugin ``fit``: Γ̂0 fitted to the measured shape (markers) and the measured grippers.

Each cycle, Gauss–Newton steps on the stacked residual
    [ p_mes - p_c(Γ̂0) ;  w_pose · (grasped-end poses measured - model) ]
using the previous cycle's deformation Jacobian (J for the markers, J_end and the identity for the
ends), so the model state follows the object's *shape* even when the model's stiffness is wrong (the
model's ends then differ slightly from the real ones; the loop commands end-pose *increments*, so that
difference does not move the arms). Rotations weigh by L (a rotation error of 1 rad ~ L metres).
The t = 0 estimate is the ``shooting`` one.

Stiffness adaptation (``adapt_stiffness``, on by default). The model's bending and torsional stiffness
come from a handbook modulus and are easily off by ×2; the paper pre-estimates them offline. Under
gravity the shape between two given end poses depends on the weight-to-stiffness ratio, so the markers
measure one scale α of (EIx, EIy, GJ). The estimator carries θ = log α as a 13th unknown:
- at t = 0 a 1-D search over α (continuation of the clamped–clamped equilibrium through the range, so
  the branch is kept) picks the α whose equilibrium between the measured grippers fits the markers best;
- every cycle θ joins the Gauss–Newton step, its column the derivative of markers and end pose when α
  and the internal wrench (n0, m0) grow together (that pair leaves the shape unchanged without gravity,
  so the column measures only what the data can tell), held back by a prior row of weight
  ``stiffness_prior_m`` on the change from the previous cycle. ``columns=exact`` (the default)
  integrates it, and the model unknowns' columns, as forward sensitivities in one compiled pass;
  ``columns=fd`` takes finite differences (step e^0.05) of rebuilt models (docs/estimation.md).
The loop integrates and differentiates with :attr:`model` (the adapted copy), so the deformation
Jacobian and the arms' targets use the estimated stiffness. Where the data do not constrain α (a stiff
rod whose shape barely feels its weight) the shape does not depend on it either, and the prior keeps it.

Further unknowns φ (docs/robustness.md), each a column at fixed Γ0 with a random-walk prior row and
bounds: a stiffness profile e^δ_j on ``stiffness_pieces`` equal pieces (Σ δ = 0, the uniform part is
θ's; the pieces break on grid nodes so the control-point plan stays valid), the anisotropy η
(``adapt_anisotropy``), a uniform rest curvature (``adapt_rest_curvature``) and the slip of the s = L
end along and about its gripper's axis (``adapt_slip``, which moves the measured end pose, not the
model, and is reported once as an event). Unknowns the markers do not constrain drift under the
random-walk prior and spoil the Jacobian, which is why only the profile and the slip are on by default.

Each further unknown is one :class:`dloctl.estimation.Unknown` specification in :func:`fit_unknowns`
(bounds, neutral value, priors, how it changes the model or the measured end; docs/estimation.md), packed
by name into :class:`dloctl.estimation.Unknowns`; the stiffness search, the adapted model and the
Gauss–Newton pieces are the core's (:mod:`dloctl.estimation.stiffness`), shared with ``force_torque``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from dloctl.contracts import EstimatorInput, JacobianResult, ParameterDirections, PluginContext, Pose
from dloctl.errors import ConfigError, DloctlError
from dloctl.estimation import (
    LOG_STEP,
    AdaptingStart,
    EndShift,
    ModelParameters,
    StiffnessConfig,
    Unknown,
    Unknowns,
    damped_step,
    log_range,
    model_column,
    pose_residuals,
)
from dloctl.rod import Gamma0, RodModel
from dloctl.rod.ivp import PlanCache, positions_at
from dloctl.validation import spec

__all__ = ["FitEstimator", "FitConfig", "fit_unknowns"]


@dataclass
class FitConfig(StiffnessConfig):
    # the stiffness settings (initial_candidates, adapt_stiffness, stiffness_*, model_refresh): StiffnessConfig
    # weight of the grasped-end pose residuals relative to the markers' (rotations scaled by L).
    # Measured (README, Design decisions): 0.1 and 3 give the same biarm35 outcomes on seeds 0-34;
    # on seeds 35-69 3 loses a rubber-band trial that starts next to a fold (seed 53: the estimate's
    # stiffness runs to 0.39 and the object snaps 4 times) which 0.1 converges, and 3 costs ~13 % more
    # time per trial (the scaled model is refreshed more often). 3 tracks a wrong stiffness faster when
    # the t = 0 search was skipped (tests/test_estimators.py), which the t = 0 search makes rare.
    pose_weight: float = spec(0.1, ge=0, le=1e6)
    max_steps: int = spec(1, ge=1, le=100)  # Gauss-Newton steps per cycle (the state moves little between cycles)
    # Levenberg damping on the scaled columns, relative to the mean curvature. Small: each cycle's
    # damping shrinks the step in weakly observed directions, and during sustained motion that lag
    # accumulates into a bias (measured: 1e-3 let the stiffness estimate drift from 2.0 to 1.57
    # and the estimated fold margin part from the true one; 1e-8 tracks both)
    damping: float = spec(1e-8, ge=0, le=1e3)
    reinit_misfit_m: float = spec(0.01, gt=0, le=10.0, unit="m")  # RMS marker misfit beyond which the estimate restarts from shooting
    reinit_every: int = spec(100, ge=1, le=10_000_000)  # ... at most once per this many cycles (a restart costs ~10 BVP solves),
    # doubling after every restart that found no better fit
    # stiffness profile (module doc): this many equal pieces along s, each with its own factor exp(δ_j)
    # on top of α (Σ δ_j = 0); 1: one scale for the whole object. Measured (steel cable, seeds 100-134, a
    # true profile 2 x [0.5, 1, 2] on the thirds): 3 pieces take it from 19/35 below 1 mm (14 failed) to
    # 32/35 (3 failed) and keep the uniform x2 case at 35/35; the robustness battery's profile breaks
    # elsewhere (0.25 L, 0.6 L): README, "Robustness to model errors"
    stiffness_pieces: int = spec(3, ge=1, le=8)
    profile_prior_m: float = spec(0.02, gt=0, le=10.0, unit="m")  # residual [m] that one e-fold change of a δ_j per cycle costs
    profile_range: list[float] = spec([0.25, 4.0], gt=0, le=1000.0, length=2, ordered=True, why="bounds [lo, hi] of each piece's exp(δ_j), lo <= 1 <= hi")
    # anisotropy: EIx e^(-η/2), EIy e^(η/2) with η a further unknown, |η| <= log(anisotropy_max)
    adapt_anisotropy: bool = False
    anisotropy_max: float = spec(2.0, ge=1.0, le=100.0, why="largest EIy/EIx (and EIx/EIy) the estimate may reach")
    # a uniform rest curvature u* (local frame, 3 unknowns [1/m]), |u*_i| <= rest_curvature_max
    adapt_rest_curvature: bool = False
    rest_curvature_max: float = spec(5.0, gt=0, le=1000.0, unit="1/m")
    rest_curvature_prior_m: float = spec(0.02, gt=0, le=10.0, unit="m")  # residual [m] that a per-cycle change of 1 1/m costs
    # slip of the s = L end in its gripper (module doc, "Slip"): along and about the gripper's z axis,
    # two unknowns of the measured end pose; reported as an event once beyond slip_report_m / _rad
    # Measured (steel cable, battery=robustness seeds 100-134): reported in 35/35 trials of the slip case
    # (estimates ~15 mm along, true 15 mm; up to pi/2 about), never in the baseline case (largest
    # estimate there 0.4 mm), which stays 35/35; hence on by default
    adapt_slip: bool = True
    slip_max_m: float = spec(0.05, gt=0, le=1.0, unit="m")
    slip_max_rad: float = spec(math.pi, gt=0, le=2 * math.pi, unit="rad")
    slip_prior: float = spec(0.1, gt=0, le=1e6, why="residual [m] per metre (rotations: per L rad) of per-cycle slip change")
    slip_report_m: float = spec(0.005, gt=0, le=1.0, unit="m")
    slip_report_rad: float = spec(0.2, gt=0, le=2 * math.pi, unit="rad")
    # priors anchored at the neutral values (docs/robustness.md, "Anchored unknowns"): a row of weight
    # anchor x (the unknown's per-cycle prior) on its distance from neutral, so an unknown the markers do
    # not constrain relaxes back (about anchor^2 of the way per cycle) instead of drifting. ``anchor``
    # acts on the model unknowns (profile, anisotropy, rest curvature), ``slip_anchor`` on the slip.
    anchor: float = spec(0.0, ge=0, le=100.0)
    slip_anchor: float = spec(0.0, ge=0, le=100.0)
    # θ's and the model unknowns' columns (StiffnessConfig.columns): exact by default here. Measured
    # (docs/estimation.md, "Exact columns"): the estimator's cycle ~35 % shorter, no model rebuilt per
    # column; biarm35 (seeds 0-34, three objects) the same outcomes and cosines as with fd
    columns: str = spec("exact", pattern="fd|exact", why="fd (finite differences of rebuilt models) or exact (forward sensitivities)")


def _piece_breaks(model: RodModel, pieces: int) -> list[float]:
    """Breaks [m] of ``pieces`` equal pieces on nodes of the model's integration grid, so the piecewise
    model keeps exactly that grid and the control-point plan made for the configured model stays valid."""
    n_seg = int(model.n_segments)
    breaks = np.round(np.linspace(0.0, n_seg, pieces + 1)) * (model.length / n_seg)
    breaks[-1] = model.length
    return list(breaks.tolist())


def fit_unknowns(config: FitConfig, model: RodModel) -> tuple[Unknown, ...]:
    """The fit's unknowns beyond θ, in the order they pack (none without ``adapt_stiffness``). Where each
    bound and prior comes from: docs/estimation.md. Adding an unknown is one more entry here."""
    if not config.adapt_stiffness:
        return ()
    specs: list[Unknown] = []
    if config.stiffness_pieces > 1:  # δ_j: piece j's stiffness e^δ_j on top of α, Σ δ = 0 (the uniform part is θ's)
        breaks = _piece_breaks(model, int(config.stiffness_pieces))
        lo, hi = log_range("profile_range", config.profile_range)
        specs.append(Unknown(
            "stiffness_pieces", lo, hi, config.profile_prior_m, size=int(config.stiffness_pieces), step=LOG_STEP,
            sum_weight=10.0 * config.profile_prior_m, anchor_m=config.anchor * config.profile_prior_m,
            apply=lambda p, v: dataclasses.replace(p, profile=(breaks, np.exp(v).tolist())), sensitivity=_profile_sensitivity,
        ))
    if config.adapt_anisotropy:  # η: EIx e^(-η/2), EIy e^(η/2)
        a = math.log(config.anisotropy_max)
        specs.append(Unknown("anisotropy", -a, a, config.profile_prior_m, step=LOG_STEP, apply=_anisotropic, sensitivity=_anisotropy_sensitivity,
                             anchor_m=config.anchor * config.profile_prior_m,
                             describe=lambda v: math.exp(float(v[0]))))
    if config.adapt_rest_curvature:  # u*: a uniform rest curvature [1/m], local frame
        u_max = config.rest_curvature_max
        specs.append(Unknown("rest_curvature", -u_max, u_max, config.rest_curvature_prior_m, size=3, step=0.05,
                             anchor_m=config.anchor * config.rest_curvature_prior_m,
                             apply=lambda p, v: dataclasses.replace(p, rest_curvature=v.copy()), describe=lambda v: v.tolist(),
                             sensitivity=_rest_curvature_sensitivity))
    if config.adapt_slip:  # the s = L end along [m] and about [rad] its gripper's z axis (moves the measured end)
        specs.append(Unknown("slip_along_m", -config.slip_max_m, config.slip_max_m, config.slip_prior, step=1.0,
                             anchor_m=config.slip_anchor * config.slip_prior,
                             end=EndShift("along"), describe=lambda v: float(v[0])))
        specs.append(Unknown("slip_about_rad", -config.slip_max_rad, config.slip_max_rad, config.slip_prior * model.length,
                             anchor_m=config.slip_anchor * config.slip_prior * model.length, step=1.0, end=EndShift("about"), describe=lambda v: float(v[0])))
    return tuple(specs)


# The unknowns' sensitivities (Unknown.sensitivity): d(Kse^-1, Kbt^-1, u*)/dφ per piece of the model in
# use, (size, n_pieces, 9). A factor e^φ on a stiffness K makes K^-1 e^-φ: derivative -K^-1.
def _profile_sensitivity(model: RodModel, values: np.ndarray) -> np.ndarray:
    """δ_j multiplies every stiffness of piece j (the model's pieces are the profile's)."""
    p = values.size
    if model.breaks.size - 1 != p:
        raise ValueError(f"the profile's sensitivity needs the model in use on its {p} pieces, got {model.breaks.size - 1}")
    out = np.zeros((p, p, 9))
    j = np.arange(p)
    out[j, j, 0:3] = -1.0 / model.shear_stiffness  # row j of each: piece j's (the same divisions, in one call)
    out[j, j, 3:6] = -1.0 / model.bending_stiffness
    return out


def _anisotropy_sensitivity(model: RodModel, values: np.ndarray) -> np.ndarray:
    """η: EIx e^(-η/2), EIy e^(η/2) on every piece."""
    out = np.zeros((1, model.breaks.size - 1, 9))
    out[0, :, 3] = 0.5 / model.bending_stiffness[:, 0]
    out[0, :, 4] = -0.5 / model.bending_stiffness[:, 1]
    return out


def _rest_curvature_sensitivity(model: RodModel, values: np.ndarray) -> np.ndarray:
    """u*_i adds to the rest curvature's component i on every piece."""
    out = np.zeros((3, model.breaks.size - 1, 9))
    for i in range(3):
        out[i, :, 6 + i] = 1.0
    return out


def _anisotropic(params: ModelParameters, value: np.ndarray) -> ModelParameters:
    """The anisotropy η: EIx / e^(η/2), EIy e^(η/2), GJ unchanged."""
    e = math.exp(0.5 * float(value[0]))
    return dataclasses.replace(params, bending=(params.bending[0] / e, params.bending[1] * e))


class FitEstimator(AdaptingStart):
    Config = FitConfig

    def __init__(self, config: FitConfig, context: PluginContext) -> None:
        if config.max_steps < 1 or config.pose_weight < 0:
            raise ConfigError(f"estimator fit: need max_steps >= 1 and pose_weight >= 0, got {config!r}")
        bounds = log_range("stiffness_range", config.stiffness_range)
        if config.stiffness_prior_m <= 0 or config.stiffness_grid < 1:
            raise ConfigError(
                f"estimator fit: need stiffness_prior_m > 0 and stiffness_grid >= 1, got "
                f"{config.stiffness_prior_m!r}, {config.stiffness_grid!r}"
            )
        log_range("profile_range", config.profile_range)  # refused even when no profile is fitted
        if config.adapt_stiffness and config.stiffness_pieces > 1 and context.model.breaks.size != 2:
            raise ConfigError("estimator.params.stiffness_pieces > 1 needs a homogeneous object model (one piece)")
        super().__init__(context, config.initial_candidates, Unknowns(fit_unknowns(config, context.model)), bounds,
                         config.model_refresh, config.stiffness_refit_m, config.stiffness_grid, config.columns)
        self.unknowns = self.adapted.unknowns
        self.config = config
        self._plans = PlanCache(context.model, context.marker_s)  # the markers on the grid of the model in use
        self.last_misfit_m = float("nan")
        self.reinits = 0
        self._since_reinit = 0
        self._reinit_wait = config.reinit_every  # doubles after each restart that did not fit better
        L = context.model.length
        w = config.pose_weight
        self._weights = np.array([w] * 3 + [w * L] * 3)  # rotations weigh by L
        self._adapt = bool(config.adapt_stiffness)
        self._slip_reported = False
        self._events: list[str] = []
        n = 12 + (1 if self._adapt else 0) + self.unknowns.size
        self._pose_rows = np.zeros((6, n))
        self._pose_rows[:, :6] = np.diag(self._weights)
        self._rows = 3 * len(context.marker_s) + 12 + (1 if self._adapt else 0) + self.unknowns.extra_rows
        self._cols_cache: tuple[bytes, np.ndarray] | None = None
        self._exact_cache: tuple[int, Any, np.ndarray | slice] | None = None  # (nj, the adapted model it is for, columns)

    @property
    def _plan(self) -> Any:
        """The markers' plan on the model in use's grid: the loop's Jacobian locates them the same way (a
        profiled model's grid nodes can lie an ulp from the configured one's), so the exact columns its
        pass carries are the ones this estimator would integrate."""
        return self._plans.for_model(self.model)

    @property
    def stiffness_profile(self) -> list[float]:
        """The estimated stiffness factor of each piece (α e^δ_j), in order along s ([α] without a profile)."""
        u = self.unknowns
        pieces = u.get("stiffness_pieces") if "stiffness_pieces" in u.slices else np.zeros(1)
        return (self.stiffness_scale * np.exp(pieces)).tolist()

    def model_unknowns(self) -> dict[str, Any]:
        """The estimated model parameters: stiffness scale, profile, anisotropy EIy/EIx, rest curvature
        [1/m], slip along [m] and about [rad] the s = L gripper's axis."""
        return {"stiffness_scale": self.stiffness_scale, "stiffness_profile": self.stiffness_profile, **self.unknowns.describe()}

    def take_events(self) -> str:
        """What the estimator noticed since the last call (e.g. a slip), for the loop's event column."""
        text, self._events = "; ".join(self._events), []
        return text

    def _exact_cols(self, nj: int) -> np.ndarray | slice:
        """The Gauss–Newton columns of the exact directions (θ, then ``exact_index``) after ``nj`` Γ0 columns:
        a slice when they are consecutive (the default: θ and the profile), which numpy assigns faster."""
        hit = self._exact_cache
        if hit is None or hit[0] != nj or hit[1] is not self.adapted:
            c = nj + np.concatenate([[0], 1 + self.adapted.exact_index]).astype(int)
            cols: np.ndarray | slice = slice(int(c[0]), int(c[-1]) + 1) if np.array_equal(c, np.arange(c[0], c[0] + c.size)) else c
            hit = self._exact_cache = (nj, self.adapted, cols)
        return hit[2]

    def _cols(self, jac: JacobianResult) -> np.ndarray:
        """The Gauss–Newton system's columns for ``jac``'s mask: its free Γ0 columns, θ, the unknowns."""
        key = jac.mask.tobytes()
        if self._cols_cache is None or self._cols_cache[0] != key:
            cols = np.flatnonzero(jac.mask)
            extra = ([12] if self._adapt else []) + list(range(13, 13 + self.unknowns.size))
            self._cols_cache = (key, np.append(cols, extra).astype(int))
        return self._cols_cache[1]

    def parameter_directions(self, model: RodModel, gamma0: Gamma0) -> ParameterDirections | None:
        """The exact columns' directions at the estimate just made (:class:`~dloctl.contracts.SensitivityEstimator`):
        the loop's Jacobian integrates them in its own pass and the next update reads them from it
        (``columns=exact`` only; otherwise None)."""
        return self.adapted.ask(model, gamma0) if self._adapt else None

    # ------------------------------------------------------------------ t = 0
    def initialize(self, data: EstimatorInput) -> Gamma0:
        gamma = self._initial.initialize(data, self.model)
        if not self._adapt:
            return gamma
        return self._calibrate(data, gamma)

    def _calibrate(self, data: EstimatorInput, gamma: Gamma0) -> Gamma0:
        """α at t = 0: the stiffness whose equilibrium between the measured grippers fits the markers best
        (:class:`StiffnessSearch`: the shooting start's branch, fresh candidates if it fits worse than
        ``stiffness_refit_m``, golden section around the best point)."""
        ends, markers = self.ends(data), data.frame.markers
        points = self.search.candidates(self.adapted.log_stiffness, gamma, ends, markers)
        best = min(points, key=lambda p: p.misfit)
        fc, fd = self.search.refine(best, ends, markers, lambda p: p.misfit)
        misfit, point = min((best.misfit, best), fc, fd, key=lambda item: item[0])
        assert point is not None  # a failed solve costs inf, never less than a found point's misfit
        self.last_misfit_m = misfit
        self.set_stiffness(point.theta, force=True)
        return point.gamma0

    # ------------------------------------------------------------------ cycles
    def _slipped(self, data: EstimatorInput) -> EstimatorInput:
        """``data`` with the s = L gripper moved to where the end-pose unknowns put the rod end (the last
        gripper holds s = L with one arm or two), so a restart solves between the ends the fit uses."""
        u = self.unknowns
        if not u.end_index.size or not data.grippers or not u.model_values[u.end_index].any():
            return data
        return dataclasses.replace(data, grippers=[*data.grippers[:-1], u.end_pose(data.grippers[-1])])

    def _check_slip(self, phi: np.ndarray) -> None:
        """Report the slip once, when its estimate ``phi`` passes ``slip_report_m`` or ``slip_report_rad``."""
        if self._slip_reported or "slip_along_m" not in self.unknowns.slices:
            return
        along, about = float(self.unknowns.get("slip_along_m", phi)[0]), float(self.unknowns.get("slip_about_rad", phi)[0])
        if abs(along) > self.config.slip_report_m or abs(about) > self.config.slip_report_rad:
            self._slip_reported = True
            self._events.append(f"slip: the s = L end sits {along * 1e3:+.1f} mm along and {math.degrees(about):+.0f} deg about its "
                                "gripper's axis (estimated; compensated)")

    def update(self, data: EstimatorInput) -> Gamma0:
        jac = self.previous_jacobian(data)
        if jac is None or data.previous is None:
            return self.initialize(data)
        ends = self.ends(data)
        cols = self._cols(jac)
        nj = cols.size - self._adapt - self.unknowns.size
        A, sc = self._system(jac, data.previous, cols, nj, ends[1])
        est = self._steps(data.frame.markers, data.previous, jac, A, sc, cols, nj, ends)
        return self._restart_if_lost(data, est)

    def _system(self, jac: JacobianResult, prev: Gamma0, cols: np.ndarray, nj: int, end: Pose) -> tuple[np.ndarray, np.ndarray]:
        """The scaled Gauss–Newton matrix and the column scales: markers, grasped ends, θ's prior row and
        the unknowns' prior rows over Γ0's free columns, θ and the unknowns (module doc)."""
        ncol = cols.size
        u = self.unknowns
        free: slice | np.ndarray = slice(None) if nj == 12 else cols[:nj]  # Γ0's free columns (all 12 with two arms): a view, not a copy
        sc = np.ones(ncol)
        sc[:nj] = jac.scale[free]
        k3 = jac.J.shape[0]
        at = (jac.points, jac.end_pose.p, jac.end_pose.R)
        A = np.zeros((self._rows, ncol))
        A[:k3, :nj] = jac.J[:, free]
        A[k3 : k3 + 6] = self._pose_rows[:, cols]
        assert jac.J_end is not None  # previous_jacobian returns only Jacobians with their s = L block
        A[k3 + 6 : k3 + 12, :nj] = self._weights[:, None] * jac.J_end[:, free]
        ad = self.adapted
        if ad.exact and self._adapt:  # θ and the model unknowns with a sensitivity in one pass (module doc)
            c = self._exact_cols(nj)
            A[:k3, c], A[k3 + 6 : k3 + 9, c], A[k3 + 9 : k3 + 12, c] = ad.exact_columns(prev, self._plan, self._weights, supplied=jac.parameters)
        elif self._adapt:  # θ column at the model's θ (model at θ + h cached)
            A[:k3, nj], A[k3 + 6 : k3 + 9, nj], A[k3 + 9 : k3 + 12, nj] = self.adapted.stiffness_column(prev, self._plan, at, self._weights)
        if self._adapt:
            A[k3 + 12, nj] = self.config.stiffness_prior_m
        if u.size:
            # model unknowns: columns at fixed Γ0 (where and how the rod bends); end-pose unknowns:
            # analytic columns of the measured s = L pose; then their prior rows
            for i, model_i in zip(ad.fd_index, ad.column_models, strict=True):  # the finite-difference ones
                c = nj + 1 + i
                A[:k3, c], A[k3 + 6 : k3 + 9, c], A[k3 + 9 : k3 + 12, c] = model_column(
                    model_i, prev, self._plan, at, self._weights, u.step[i])
            for i, pos, rot in u.end_columns(end, self._weights):
                if pos is not None:
                    A[k3 + 6 : k3 + 9, nj + 1 + i] = pos
                if rot is not None:
                    A[k3 + 9 : k3 + 12, nj + 1 + i] = rot
            u.fill_prior_rows(A, k3 + 13, nj + 1)
        A *= sc
        return A, sc

    def _steps(
        self, markers: np.ndarray, prev: Gamma0, jac: JacobianResult, A: np.ndarray, sc: np.ndarray, cols: np.ndarray,
        nj: int, ends: tuple[Pose, Pose],
    ) -> Gamma0:
        """``max_steps`` Gauss–Newton steps from ``prev``; sets ``last_misfit_m`` from the linearisation."""
        u = self.unknowns
        k3 = jac.J.shape[0]
        pts, pe, Re = jac.points, jac.end_pose.p, jac.end_pose.R
        dx_s = np.empty(cols.size)
        est = prev
        r = np.zeros(self._rows)
        theta = self.adapted.model_theta  # the linearisation point of θ; the prior pulls to the last estimate
        phi0 = u.model_values.copy()  # ... and of the unknowns
        if self._adapt:
            r[k3 + 12] = self.config.stiffness_prior_m * (self.adapted.log_stiffness - theta)
        u.prior_residuals(r, k3 + 13, phi0)
        start, end = ends
        for step in range(self.config.max_steps):
            if step > 0:
                pts, pe, Re = positions_at(self.model, est, self._plan)
            if u.end_index.size:  # the rod end where the end-pose unknowns put it in its gripper
                end = u.end_pose(ends[1])
            r[:k3] = (markers - pts).reshape(-1)
            pose_residuals(r, k3, self._weights, (start, end), est, (pe, Re))
            if not damped_step(A, r, self.config.damping, dx_s):
                break  # no finite step from here (a run-away state): keep the estimate so far
            delta = np.zeros(12)
            delta[cols[:nj]] = dx_s[:nj] * sc[:nj]
            est = est.perturbed(delta)
            if self._adapt:
                est, theta, phi0 = self._adapt_step(est, theta, phi0, dx_s[nj:], r, k3, step + 1 < self.config.max_steps)
        # misfit of the markers after the last step, from the linearisation (no extra IVP)
        r_lin = r[:k3] - A[:k3] @ dx_s
        self.last_misfit_m = math.sqrt(float(r_lin @ r_lin) / (k3 // 3))  # RMS over the markers
        return est

    def _adapt_step(
        self, est: Gamma0, theta: float, phi0: np.ndarray, dx: np.ndarray, r: np.ndarray, k3: int, more: bool
    ) -> tuple[Gamma0, float, np.ndarray]:
        """Apply the step ``dx`` = (Δθ, Δunknowns) within bounds; with ``more`` steps to come, the prior
        residuals at the new linearisation point. Returns (Γ0, θ, unknowns) of the model in use."""
        u = self.unknowns
        lo, hi = self.search.bounds
        phi = u.stepped(phi0, dx[1:]) if u.size else None
        if phi is not None and u.end_index.size:
            u.model_values[u.end_index] = phi[u.end_index]  # not model parameters: in use at once
            self._check_slip(phi)
        f = self.set_stiffness(min(max(theta + float(dx[0]), lo), hi), values=phi)
        if f != 1.0:  # the model's stiffness moved: the wrench moves with it (same shape)
            est = est.wrench_scaled(f)
        theta = self.adapted.model_theta
        if more:
            r[k3 + 12] = self.config.stiffness_prior_m * (self.adapted.log_stiffness - theta)
            phi0 = u.model_values.copy()
            u.prior_residuals(r, k3 + 13, phi0)
        return est, theta, phi0

    def _restart_if_lost(self, data: EstimatorInput, est: Gamma0) -> Gamma0:
        """A fresh shooting estimate when the markers' misfit passed ``reinit_misfit_m`` (at most every
        ``reinit_every`` cycles, doubling after a restart that fitted no better); else ``est``."""
        self._since_reinit += 1
        if self.last_misfit_m <= self.config.reinit_misfit_m or self._since_reinit < self._reinit_wait:
            return est
        # the object moved away from the model's branch (a snap-through, a slip): start afresh,
        # keeping the restart only if it fits the markers better
        self._since_reinit = 0
        try:
            fresh = self._initial.initialize(self._slipped(data), self.model)
        except DloctlError:  # no equilibrium of the model between the measured grippers: keep following
            self._reinit_wait *= 2
            return est
        if self._initial.last_misfit_m >= self.last_misfit_m:
            # no better equilibrium: back off (on a floppy model a restart costs up to seconds)
            self._reinit_wait *= 2
            return est
        self._reinit_wait = self.config.reinit_every
        self.reinits += 1
        self.last_misfit_m = self._initial.last_misfit_m
        return fresh
