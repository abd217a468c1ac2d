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
- every cycle θ joins the Gauss–Newton step, its column the finite difference of markers and end pose
  when α and the internal wrench (n0, m0) grow together by ``e^h`` (that pair leaves the shape unchanged
  without gravity, so the column measures only what the data can tell), held back by a prior row of
  weight ``stiffness_prior_m`` on the change from the previous cycle.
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
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from dloctl.contracts import EstimatorInput, JacobianResult, PluginContext, Pose
from dloctl.control.linalg import normal_solve_into
from dloctl.errors import ConfigError, ConvergenceError, DloctlError
from dloctl.estimation import DEFAULT_SEED_SCALE, ShootingStart, best_equilibrium, marker_misfit
from dloctl.rod import Gamma0, RodModel, solve_clamped_clamped
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import exp_so3, log_so3
from dloctl.validation import spec

__all__ = ["FitEstimator", "FitConfig"]

_H = 0.05  # log-scale step of the stiffness column's finite difference
_SWEEP_STEP = 0.1  # θ step of the t = 0 continuation along a branch
_REFINE_ITERATIONS = 14  # golden-section steps (the bracket shrinks to 0.2 * 0.618^14 ~ 2e-4)


@dataclass
class FitConfig:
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
    initial_candidates: int = spec(8, ge=0, le=1000)
    reinit_misfit_m: float = spec(0.01, gt=0, le=10.0, unit="m")  # RMS marker misfit beyond which the estimate restarts from shooting
    reinit_every: int = spec(100, ge=1, le=10_000_000)  # ... at most once per this many cycles (a restart costs ~10 BVP solves),
    # doubling after every restart that found no better fit
    adapt_stiffness: bool = True  # estimate the bending/torsion stiffness scale online (see module doc)
    stiffness_range: list[float] = spec([0.25, 4.0], gt=0, le=1000.0, length=2, ordered=True, why="bounds [lo, hi] of α, lo <= 1 <= hi")
    stiffness_prior_m: float = spec(0.02, gt=0, le=10.0, unit="m")  # residual [m] that one e-fold change of α per cycle costs
    stiffness_refit_m: float = spec(0.002, gt=0, le=10.0, unit="m")  # t = 0: worse RMS fit than this along the start's branch -> new candidates
    stiffness_grid: int = spec(4, ge=1, le=100)  # ... at this many stiffnesses, log-spaced inside the range
    model_refresh: float = spec(0.002, gt=0, le=1.0)  # rebuild the model when log α moved by more than this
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


class FitEstimator(ShootingStart):
    Config = FitConfig

    def __init__(self, config: FitConfig, context: PluginContext) -> None:
        if config.max_steps < 1 or config.pose_weight < 0:
            raise ConfigError(f"estimator fit: need max_steps >= 1 and pose_weight >= 0, got {config!r}")
        lo_hi = list(config.stiffness_range)
        if len(lo_hi) != 2 or not 0 < lo_hi[0] <= 1.0 <= lo_hi[1] or not math.isfinite(lo_hi[1]):
            raise ConfigError(f"estimator.params.stiffness_range must be [lo, hi] with 0 < lo <= 1 <= hi, got {lo_hi!r}")
        if config.stiffness_prior_m <= 0 or config.stiffness_grid < 1:
            raise ConfigError(
                f"estimator fit: need stiffness_prior_m > 0 and stiffness_grid >= 1, got "
                f"{config.stiffness_prior_m!r}, {config.stiffness_grid!r}"
            )
        super().__init__(context, config.initial_candidates)
        self.config = config
        self.base_model = context.model
        self._plan = plan_points(context.model, context.marker_s)
        self.last_misfit_m = float("nan")
        self.reinits = 0
        self._since_reinit = 0
        self._reinit_wait = config.reinit_every  # doubles after each restart that did not fit better
        L = context.model.length
        w = config.pose_weight
        self._weights = np.array([w] * 3 + [w * L] * 3)  # rotations weigh by L
        self._adapt = bool(config.adapt_stiffness)
        self._theta_bounds = (math.log(lo_hi[0]), math.log(lo_hi[1]))
        pr = list(config.profile_range)
        if len(pr) != 2 or not 0 < pr[0] <= 1.0 <= pr[1] or not math.isfinite(pr[1]):
            raise ConfigError(f"estimator.params.profile_range must be [lo, hi] with 0 < lo <= 1 <= hi, got {pr!r}")
        self._pieces = int(config.stiffness_pieces) if self._adapt else 1
        if self._pieces > 1 and context.model.breaks.size != 2:
            raise ConfigError("estimator.params.stiffness_pieces > 1 needs a homogeneous object model (one piece)")
        # piece boundaries on nodes of the model's integration grid, so the piecewise model keeps exactly
        # that grid and the control-point plan made for the configured model stays valid for it
        n_seg = int(context.model.n_segments)
        self._breaks = np.round(np.linspace(0.0, n_seg, self._pieces + 1)) * (context.model.length / n_seg)
        self._breaks[-1] = context.model.length
        self.log_stiffness = 0.0  # θ = log α, α multiplies the configured (EIx, EIy, GJ)
        self._model_theta = 0.0  # θ of the model in use
        # φ: the further model unknowns, each with bounds, a finite-difference step and a prior weight:
        # δ_1..δ_P (profile, P > 1, Σ δ = 0), η (anisotropy), u*_x, u*_y, u*_z (rest curvature)
        lo: list[float] = []
        hi: list[float] = []
        step: list[float] = []
        prior: list[float] = []
        self._np = self._pieces if self._pieces > 1 else 0  # profile unknowns (the first of φ)
        lo += [math.log(pr[0])] * self._np
        hi += [math.log(pr[1])] * self._np
        step += [_H] * self._np
        prior += [config.profile_prior_m] * self._np
        self._eta = len(lo) if self._adapt and config.adapt_anisotropy else -1  # index of η in φ
        if self._eta >= 0:
            a = math.log(config.anisotropy_max)
            lo, hi, step, prior = lo + [-a], hi + [a], step + [_H], prior + [config.profile_prior_m]
        self._ustar = len(lo) if self._adapt and config.adapt_rest_curvature else -1  # index of u*_x in φ
        if self._ustar >= 0:
            lo += [-config.rest_curvature_max] * 3
            hi += [config.rest_curvature_max] * 3
            step += [0.05] * 3
            prior += [config.rest_curvature_prior_m] * 3
        self._nmodel = len(lo)  # φ entries that change the model (the rest change the measured end pose)
        self._slip = len(lo) if self._adapt and config.adapt_slip else -1  # index of the slip along z in φ
        if self._slip >= 0:
            lo += [-config.slip_max_m, -config.slip_max_rad]
            hi += [config.slip_max_m, config.slip_max_rad]
            step += [1.0, 1.0]  # (analytic columns)
            prior += [config.slip_prior, config.slip_prior * context.model.length]
        self._slip_reported = False
        self._events: list[str] = []
        self._phi_lo, self._phi_hi = np.array(lo, dtype=float), np.array(hi, dtype=float)
        self._phi_h, self._phi_prior = np.array(step, dtype=float), np.array(prior, dtype=float)
        self._nphi = len(lo)
        self.phi = np.zeros(self._nphi)  # the estimate of φ
        self._model_phi = np.zeros(self._nphi)  # φ of the model in use
        self._model_h = self._scaled(_H) if self._adapt else None
        self._models_phi = self._phi_models()
        n = 12 + (1 if self._adapt else 0) + self._nphi
        self._pose_rows = np.zeros((6, n))
        self._pose_rows[:, :6] = np.diag(self._weights)
        self._rows = 3 * len(context.marker_s) + 12 + (1 if self._adapt else 0) + self._nphi + (1 if self._np else 0)
        self._cols_cache: tuple[bytes, np.ndarray] | None = None

    @property
    def stiffness_scale(self) -> float:
        """The current estimate α of the true/configured bending-torsion stiffness ratio."""
        return math.exp(self.log_stiffness)

    @property
    def stiffness_profile(self) -> list[float]:
        """The estimated stiffness factor of each piece (α e^δ_j), in order along s ([α] without a profile)."""
        return (self.stiffness_scale * np.exp(self.phi[: self._np] if self._np else np.zeros(1))).tolist()

    def model_unknowns(self) -> dict[str, Any]:
        """The estimated model parameters: stiffness scale, profile, anisotropy EIy/EIx, rest curvature [1/m]."""
        out: dict[str, Any] = {"stiffness_scale": self.stiffness_scale, "stiffness_profile": self.stiffness_profile}
        if self._eta >= 0:
            out["anisotropy"] = math.exp(float(self.phi[self._eta]))
        if self._ustar >= 0:
            out["rest_curvature"] = self.phi[self._ustar : self._ustar + 3].tolist()
        if self._slip >= 0:
            out["slip_along_m"], out["slip_about_rad"] = float(self.phi[self._slip]), float(self.phi[self._slip + 1])
        return out

    def take_events(self) -> str:
        """What the estimator noticed since the last call (e.g. a slip), for the loop's event column."""
        text, self._events = "; ".join(self._events), []
        return text

    def _scaled(self, theta: float, phi: np.ndarray | None = None) -> RodModel:
        a = math.exp(theta)
        f = self._model_phi if phi is None else phi
        if self._eta >= 0:
            e = math.exp(0.5 * float(f[self._eta]))
            model = self.base_model.scaled(bending=(a / e, a * e), torsion=a)
        else:
            model = self.base_model.scaled(bending=a, torsion=a)
        if self._np:
            model = model.with_profile(self._breaks.tolist(), np.exp(f[: self._np]).tolist())
        if self._ustar >= 0:  # on top of each piece's configured rest curvature
            model = model.with_options(rest_curvature=model.rest_curvature + f[self._ustar : self._ustar + 3])
        return model

    def _phi_models(self) -> list[RodModel]:
        """The models of the φ columns: φ_i grown by its step at the model's (θ, φ)."""
        out = []
        for i in range(self._nmodel):
            f = self._model_phi.copy()
            f[i] += self._phi_h[i]
            out.append(self._scaled(self._model_theta, f))
        return out

    def _set_model(self, theta: float, force: bool = False, phi: np.ndarray | None = None) -> float:
        """Set the estimate θ (and φ); rebuild the model when either moved more than ``model_refresh``
        (φ: relative to its step) from the model in use. Returns the factor by which the model's
        uniform stiffness changed (1.0 if kept)."""
        self.log_stiffness = theta
        if phi is not None:
            self.phi = np.asarray(phi, dtype=float)
        n = self._nmodel
        moved = bool(n) and float(np.abs((self.phi[:n] - self._model_phi[:n]) / self._phi_h[:n]).max()) * _H > self.config.model_refresh
        if not force and not moved and abs(theta - self._model_theta) <= self.config.model_refresh:
            return 1.0
        factor = math.exp(theta - self._model_theta)
        self._model_theta = theta
        self._model_phi = self.phi.copy()
        self.model = self._scaled(theta)
        self._model_h = self._scaled(theta + _H)
        self._models_phi = self._phi_models()
        return factor

    def _cols(self, jac: JacobianResult) -> np.ndarray:
        key = jac.mask.tobytes()
        if self._cols_cache is None or self._cols_cache[0] != key:
            cols = np.flatnonzero(jac.mask)
            extra = ([12] if self._adapt else []) + list(range(13, 13 + self._nphi))
            self._cols_cache = (key, np.append(cols, extra).astype(int))
        return self._cols_cache[1]

    # ------------------------------------------------------------------ t = 0
    def initialize(self, data: EstimatorInput) -> Gamma0:
        gamma = self._initial.initialize(data, self.model)
        if not self._adapt:
            return gamma
        return self._calibrate(data, gamma)

    def _fit_at(
        self, theta: float, start: Pose, end: Pose, near: tuple[float, Gamma0], markers: np.ndarray
    ) -> tuple[float, float, Gamma0] | None:
        """(misfit, θ, Γ0): the equilibrium at stiffness θ between the measured ends, warm-started from
        ``near`` = (θ', Γ0) with its wrench scaled to θ (same shape without gravity), and its RMS marker
        misfit; None past a fold of the branch."""
        f = math.exp(theta - near[0])
        g = near[1]
        model = self._scaled(theta)
        try:
            shape = solve_clamped_clamped(
                model, (start.p, start.R), (end.p, end.R),
                guess=np.concatenate([g.n0 * f, g.m0 * f]), check_stability=False, max_iterations=15, fallback=False,
            )
        except ConvergenceError:
            return None
        return marker_misfit(model, shape.gamma0, self._plan, markers), theta, shape.gamma0

    def _calibrate(self, data: EstimatorInput, gamma: Gamma0) -> Gamma0:
        """α at t = 0: the stiffness whose equilibrium between the measured grippers fits the markers best.

        1. follow the shooting start's branch through the range by continuation in θ (steps of 0.1);
        2. if no point of it fits within ``stiffness_refit_m`` (the start sat on a branch the true object
           is not on), take the best-fitting candidate equilibrium at each of ``stiffness_grid``
           stiffnesses spread over the range and follow each of their branches the same way;
        3. refine the best θ by golden-section search between its neighbours on the branch."""
        start, end = self.ends(data)
        markers = data.frame.markers
        theta0 = self.log_stiffness
        best = self._sweep(theta0, gamma, start, end, markers)
        if best[0] > self.config.stiffness_refit_m:
            lo, hi = self._theta_bounds
            n = self.config.stiffness_grid
            for i in range(n):
                theta = lo + (i + 0.5) * (hi - lo) / n
                try:
                    shape, _, _ = best_equilibrium(
                        self.context, start, end, markers, self.config.initial_candidates,
                        DEFAULT_SEED_SCALE, self._scaled(theta), self._initial.rng,
                    )
                except DloctlError:
                    continue
                # sweep even a worse candidate: off its own stiffness it may fit far better
                best = min(best, self._sweep(theta, shape.gamma0, start, end, markers), key=lambda item: item[0])
        misfit, theta, g = self._refine(best, start, end, markers)
        self.last_misfit_m = misfit
        self._set_model(theta, force=True)
        return g

    def _sweep(
        self, theta0: float, gamma: Gamma0, start: Pose, end: Pose, markers: np.ndarray
    ) -> tuple[float, float, Gamma0]:
        """(misfit, θ, Γ0) of the best fit along the branch through (θ0, gamma) over the range."""
        lo, hi = self._theta_bounds
        best = (marker_misfit(self._scaled(theta0), gamma, self._plan, markers), theta0, gamma)
        for direction in (1.0, -1.0):
            near = (theta0, gamma)
            while lo - 1e-12 <= near[0] + direction * _SWEEP_STEP <= hi + 1e-12:
                found = self._fit_at(near[0] + direction * _SWEEP_STEP, start, end, near, markers)
                if found is None:
                    break  # the branch ends (a fold) before the range does
                near = (found[1], found[2])
                best = min(best, found, key=lambda item: item[0])
        return best

    def _refine(
        self, best: tuple[float, float, Gamma0], start: Pose, end: Pose, markers: np.ndarray
    ) -> tuple[float, float, Gamma0]:
        """Golden-section search of the misfit over θ ± one sweep step, warm-started from ``best``."""
        lo, hi = self._theta_bounds
        a, b = max(best[1] - _SWEEP_STEP, lo), min(best[1] + _SWEEP_STEP, hi)
        near = (best[1], best[2])
        invphi = (math.sqrt(5.0) - 1.0) / 2.0

        def f(theta: float) -> tuple[float, float, Gamma0]:
            return self._fit_at(theta, start, end, near, markers) or (math.inf, theta, near[1])

        c, d = b - invphi * (b - a), a + invphi * (b - a)
        fc, fd = f(c), f(d)
        for _ in range(_REFINE_ITERATIONS):
            if fc[0] < fd[0]:
                b, d, fd = d, c, fc
                c = b - invphi * (b - a)
                fc = f(c)
            else:
                a, c, fc = c, d, fd
                d = a + invphi * (b - a)
                fd = f(d)
        return min(best, fc, fd, key=lambda item: item[0])

    # ------------------------------------------------------------------ cycles
    def _phi_residuals(self, r: np.ndarray, k3: int, phi0: np.ndarray) -> None:
        """φ's prior rows (pulling to the last estimate) and the profile's Σ δ = 0 row, linearised at ``phi0``."""
        n = self._nphi
        if n:
            r[k3 + 13 : k3 + 13 + n] = self._phi_prior * (self.phi - phi0)
        if self._np:
            r[-1] = -10.0 * self.config.profile_prior_m * float(phi0[: self._np].sum())

    def _slipped(self, data: EstimatorInput) -> EstimatorInput:
        """``data`` with the s = L gripper moved to where the slip estimate puts the rod end (the last
        gripper holds s = L with one arm or two), so a restart solves between the ends the fit uses."""
        if self._slip < 0 or not data.grippers:
            return data
        if not self._model_phi[self._slip : self._slip + 2].any():
            return data
        return dataclasses.replace(data, grippers=[*data.grippers[:-1], self._slip_end(data.grippers[-1])])

    def _slip_end(self, g: Pose) -> Pose:
        """Where the slip estimate puts the rod end held by the gripper at ``g``: moved along, then turned
        about the gripper's z axis."""
        along, about = float(self._model_phi[self._slip]), float(self._model_phi[self._slip + 1])
        return Pose(g.p + along * g.R[:, 2], g.R @ exp_so3(np.array([0.0, 0.0, about])))

    def _check_slip(self, phi: np.ndarray) -> None:
        along, about = float(phi[self._slip]), float(phi[self._slip + 1])
        if not self._slip_reported and (abs(along) > self.config.slip_report_m or abs(about) > self.config.slip_report_rad):
            self._slip_reported = True
            self._events.append(f"slip: the s = L end sits {along * 1e3:+.1f} mm along and {math.degrees(about):+.0f} deg about its "
                                "gripper's axis (estimated; compensated)")

    def update(self, data: EstimatorInput) -> Gamma0:
        jac = self.previous_jacobian(data)
        if jac is None or data.previous is None:
            return self.initialize(data)
        prev = data.previous
        markers = data.frame.markers
        start, end = self.ends(data)
        cols = self._cols(jac)
        adapt = self._adapt
        npf = self._nphi
        ncol = cols.size
        nj = ncol - adapt - npf
        sc = np.ones(ncol)
        sc[:nj] = jac.scale[cols[:nj]]
        k3 = jac.J.shape[0]
        pts, pe, Re = jac.points, jac.end_pose.p, jac.end_pose.R
        A = np.zeros((self._rows, ncol))
        A[:k3, :nj] = jac.J[:, cols[:nj]]
        A[k3 : k3 + 6] = self._pose_rows[:, cols]
        assert jac.J_end is not None  # previous_jacobian returns only Jacobians with their s = L block
        A[k3 + 6 : k3 + 12, :nj] = self._weights[:, None] * jac.J_end[:, cols[:nj]]
        if adapt:
            # θ column at the model's θ: α and (n0, m0) scaled together by e^h (model at θ + h cached)
            assert self._model_h is not None
            f = math.exp(_H)
            ph, peh, Reh = positions_at(self._model_h, Gamma0(prev.p0, prev.R0, prev.n0 * f, prev.m0 * f), self._plan)
            A[:k3, nj] = ((ph - pts) / _H).reshape(-1)
            A[k3 + 6 : k3 + 9, nj] = self._weights[:3] * (peh - pe) / _H
            A[k3 + 9 : k3 + 12, nj] = self._weights[3:] * log_so3(Reh @ Re.T) / _H
            A[k3 + 12, nj] = self.config.stiffness_prior_m
        if npf:
            # φ columns at fixed Γ0 (a piece's stiffness, the anisotropy, the rest curvature change where
            # and how the rod bends), their per-cycle prior rows, and with a profile one row holding
            # Σ δ_j at 0 (the uniform part is θ's)
            for j, model_j in enumerate(self._models_phi):
                c, h = nj + 1 + j, self._phi_h[j]
                pj, pej, Rej = positions_at(model_j, prev, self._plan)
                A[:k3, c] = ((pj - pts) / h).reshape(-1)
                A[k3 + 6 : k3 + 9, c] = self._weights[:3] * (pej - pe) / h
                A[k3 + 9 : k3 + 12, c] = self._weights[3:] * log_so3(Rej @ Re.T) / h
                A[k3 + 13 + j, c] = self._phi_prior[j]
            if self._slip >= 0:  # the measured s = L pose moved along / turned about its z axis
                c, z = nj + 1 + self._slip, end.R[:, 2]
                A[k3 + 6 : k3 + 9, c] = -self._weights[:3] * z
                A[k3 + 9 : k3 + 12, c + 1] = -self._weights[3:] * z
                A[k3 + 13 + self._slip, c] = self._phi_prior[self._slip]
                A[k3 + 14 + self._slip, c + 1] = self._phi_prior[self._slip + 1]
            if self._np:
                A[-1, nj + 1 : nj + 1 + self._np] = 10.0 * self.config.profile_prior_m
        A *= sc
        dx_s = np.empty(ncol)
        est = prev
        r = np.zeros(self._rows)
        w = self._weights
        theta = self._model_theta  # the linearisation point of θ; the prior pulls to the last estimate
        phi0 = self._model_phi.copy()  # ... and of φ
        if adapt:
            r[k3 + 12] = self.config.stiffness_prior_m * (self.log_stiffness - theta)
        self._phi_residuals(r, k3, phi0)
        end_measured = end
        for step in range(self.config.max_steps):
            if step > 0:
                pts, pe, Re = positions_at(self.model, est, self._plan)
            if self._slip >= 0:  # the rod end where the slip estimate puts it in its gripper
                end = self._slip_end(end_measured)
            r[:k3] = (markers - pts).reshape(-1)
            r[k3 : k3 + 3] = w[:3] * (start.p - est.p0)
            r[k3 + 3 : k3 + 6] = w[3:] * log_so3(start.R @ est.R0.T)
            r[k3 + 6 : k3 + 9] = w[:3] * (end.p - pe)
            r[k3 + 9 : k3 + 12] = w[3:] * log_so3(end.R @ Re.T)
            if not normal_solve_into(A, r, self.config.damping, dx_s):  # compiled Cholesky; LU if not SPD
                AtA = A.T @ A
                AtA.flat[:: ncol + 1] += self.config.damping * (np.trace(AtA) / ncol)
                dx_s[:] = np.linalg.solve(AtA, A.T @ r)
            delta = np.zeros(12)
            delta[cols[:nj]] = dx_s[:nj] * sc[:nj]
            est = est.perturbed(delta)
            if adapt:
                lo, hi = self._theta_bounds
                phi = np.clip(phi0 + dx_s[nj + 1 :], self._phi_lo, self._phi_hi) if npf else None
                if phi is not None and self._slip >= 0:
                    self._model_phi[self._slip :] = phi[self._slip :]  # not a model parameter: in use at once
                    self._check_slip(phi)
                f = self._set_model(min(max(theta + float(dx_s[nj]), lo), hi), phi=phi)
                if f != 1.0:  # the model's stiffness moved: the wrench moves with it (same shape)
                    est = Gamma0(est.p0, est.R0, est.n0 * f, est.m0 * f)
                theta = self._model_theta
                if step + 1 < self.config.max_steps:
                    r[k3 + 12] = self.config.stiffness_prior_m * (self.log_stiffness - theta)
                    phi0 = self._model_phi.copy()
                    self._phi_residuals(r, k3, phi0)
        # misfit of the markers after the last step, from the linearisation (no extra IVP)
        r_lin = r[:k3] - A[:k3] @ dx_s
        self.last_misfit_m = math.sqrt(float(r_lin @ r_lin) / (k3 // 3))  # RMS over the markers
        self._since_reinit += 1
        if self.last_misfit_m > self.config.reinit_misfit_m and self._since_reinit >= self._reinit_wait:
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
            else:
                self._reinit_wait = self.config.reinit_every
                self.reinits += 1
                self.last_misfit_m = self._initial.last_misfit_m
                return fresh
        return est
