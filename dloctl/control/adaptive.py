"""Jacobian plugin ``adaptive``: a model Jacobian corrected online by the object's measured response.

The model's deformation Jacobian J_d = ∂p_c/∂Γ0 is exact for the model, and wrong in structure for a
real cable (a stiffness profile, anisotropy, a set curvature, markers off their arclengths...). The loop
measures, every cycle, how the markers moved for how the grippers moved. This plugin learns the
difference between that measured response and the model's prediction, on the map from the grasped ends'
motion to the markers' motion, and hands the loop the model's Jacobian plus that correction.

Coordinates (world frame, SI, scaled to be dimensionless):

* u: the grasped ends' poses stacked — for each arm p [m] / L and the world-frame rotation vector of
  its orientation change [rad] / 1 rad (index 0 holds s = 0 with two arms; one arm holds s = L);
* y: the markers' positions [m] / L, stacked (3 n_c);
* the model's map from u to y is J_u = J_d G⁺, where G = ∂u/∂Γ0 on the Jacobian's free columns: the
  identity on p0, θ0 for the s = 0 end and ``J_end`` for the s = L end (square and invertible away
  from a fold: the base wrench ↦ tip pose map is the rod's compliance).

Learning: a recursive least-squares estimate J_L of the true map with exponential forgetting (its prior
the model's map when learning starts), updated
each time the markers have moved at least ``min_motion_m`` since the last update, so that
the marker noise is small against the motion it explains. Before each update both Jacobians predict
the motion just measured; exponentially weighted squared prediction errors E_model, E_corr give the
weight w = max(0, 1 − E_corr / E_model) of the correction (0 before any update). The loop steps with

    J = J_d + w L (J_L − J_u) diag(1/s_u) G        (3 n_c, 12) in the model's units,

so the law, the fold guard, the trust region and the cosine monitor all use the corrected map. When
neither predicts (best relative prediction error above ``trust_error``), or right after a sudden change
(a prediction error ``outlier_ratio`` times the recent level: a snap-through, a slip), the step is
scaled by ``trust`` < 1 — small probing steps whose motion the next updates learn from — and the
correction is reset after an outlier. Cost: a few (3 n_c × 12) and (12 × 12) products per update.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any

import numpy as np

from dloctl.contracts import JacobianResult, ParameterDirections, PluginContext, Pose, SensitivityJacobian
from dloctl.control.analytic import AnalyticConfig, AnalyticJacobian
from dloctl.control.jacobians import FDConfig, FDJacobian, FDMaskedConfig, FDMaskedJacobian
from dloctl.control.law import end_map_inverse, end_rows
from dloctl.rod import Gamma0, RodModel
from dloctl.rod.ivp import PointPlan
from dloctl.rod.so3 import log_so3
from dloctl.validation import spec

__all__ = ["AdaptiveJacobian", "AdaptiveConfig", "ResponseModel", "gripper_map"]


class Learn(StrEnum):
    map = "map"  # J_L itself, its prior the model's map when learning starts
    correction = "correction"  # Δ = J_true − J_u on top of the model's current map


class Inner(StrEnum):
    analytic = "analytic"
    fd = "fd"
    fd_masked = "fd_masked"


@dataclass
class AdaptiveConfig:
    """``model``: the model Jacobian that is corrected. ``forgetting``: RLS forgetting factor per update
    (an update every ``min_motion_m`` of motion). ``prior``: the initial (and largest) variance of the
    correction per scaled coordinate. ``min_motion_m``: the markers' motion (norm over all, predicted or
    predicted by either map or measured) between updates, so that their noise is small against it; ``max_motion_m``: the grippers'
    (scaled: m, and rad × L) above which the step was too far for one linear map (re-anchor, no update).
    ``trust_error``: the relative prediction error above which the step is scaled down (``trust_min``
    at twice it). ``outlier_ratio``: a prediction error this many times the recent level is a sudden
    change. ``max_correction``: |J_L − J_u| (Frobenius) at most this times |J_u|.
    ``fixed``: as for ``analytic``/``fd``."""

    model: Inner = Inner.analytic
    learn: Learn = Learn.correction
    forgetting: float = spec(0.9, gt=0, le=1)
    prior: float = spec(1.0, gt=0, le=1e6)
    min_motion_m: float = spec(0.004, gt=0, le=0.1)
    max_motion_m: float = spec(0.2, gt=0, le=1)
    smoothing: float = spec(0.3, gt=0, le=1, why="weight of the newest update in the error averages")
    trust_error: float = spec(0.6, gt=0, le=10)
    trust_min: float = spec(0.3, gt=0, le=1)
    outlier_ratio: float = spec(8.0, gt=1, le=1e6)
    max_correction: float = spec(2.0, gt=0, le=100)
    fixed: list[str] = field(default_factory=list)


def gripper_map(J: np.ndarray, jac: JacobianResult, arms: int) -> np.ndarray | None:
    """J_u (3 n_c, 6 arms): the map from the grasped ends' physical motion to the markers' of the
    Jacobian ``J`` (its free columns) through G⁻¹ (:func:`dloctl.control.law.end_map_inverse`); None when
    J_end is missing or G is singular (at a fold)."""
    Ginv = end_map_inverse(jac, arms)
    return None if Ginv is None else J[:, np.flatnonzero(jac.mask)] @ Ginv


@dataclass(frozen=True)
class _Anchor:
    p: np.ndarray  # the ends' positions / L (3 arms)
    y: np.ndarray  # the markers / L (3 n_c)
    J_u: np.ndarray  # the model's scaled map there
    R: list[np.ndarray]  # the ends' orientations


class ResponseModel:
    """Recursive least squares with forgetting on the learned map J_L in y = J_L u (scaled coordinates),
    its prior the model's map J_u when learning starts (and after a reset), and the prediction-error
    bookkeeping that weighs it against the model's current map. Learning J_L itself (not J_true − J_u)
    keeps it valid while the model's map moves under it (an estimator that re-fits its stiffness). Pure
    numerics (no rod model): unit-tested on linear plants."""

    def __init__(self, n_y: int, n_u: int, cfg: AdaptiveConfig) -> None:
        self.cfg = cfg
        self.n_y, self.n_u = n_y, n_u
        self.reset()
        self.updates = 0
        self.outliers = 0

    def reset(self) -> None:
        self.learned: np.ndarray | None = None  # J_L (n_y, n_u); None until the first motion
        self.P = np.eye(self.n_u) * self.cfg.prior
        self.e_model = self.e_corr = self.e_y = math.nan

    def correction(self, J_u: np.ndarray) -> np.ndarray:
        """What the learned map adds to the model's map ``J_u`` (zero before any motion): J_L − J_u, or
        Δ itself with ``learn=correction``."""
        if self.learned is None:
            return np.zeros_like(J_u)
        return self.learned if self.cfg.learn == Learn.correction else self.learned - J_u

    def predict(self, J_u: np.ndarray, x: np.ndarray) -> np.ndarray:
        return J_u @ x + self.correction(J_u) @ x

    @property
    def weight(self) -> float:
        """The share of the model's recent prediction error that the learned map removed (0 when it
        predicted no better than the model, 1 when it predicted exactly)."""
        if not (math.isfinite(self.e_model) and math.isfinite(self.e_corr)) or self.e_model <= 0:
            return 0.0
        return float(min(1.0, max(0.0, 1.0 - self.e_corr / self.e_model)))

    def relative_errors(self) -> tuple[float, float]:
        """sqrt(E_model / E_y), sqrt(E_corr / E_y): the recent prediction errors relative to the motion."""
        if not (math.isfinite(self.e_y) and self.e_y > 0):
            return math.nan, math.nan
        return math.sqrt(self.e_model / self.e_y), math.sqrt(self.e_corr / self.e_y)

    def observe(self, J_u: np.ndarray, x: np.ndarray, y: np.ndarray) -> bool:
        """One measured motion: x (n_u,) the ends' scaled motion, y (n_y,) the markers', ``J_u`` the
        model's map over it. Returns False for an outlier (a sudden change: the learned map was reset
        and the motion not learned)."""
        c = self.cfg
        if self.learned is None:
            self.learned = np.zeros_like(J_u) if c.learn == Learn.correction else J_u.copy()
        pred_m = J_u @ x
        pred_c = self.predict(J_u, x)
        em, ec, ey = float(np.sum((y - pred_m) ** 2)), float(np.sum((y - pred_c) ** 2)), float(np.sum(y * y))
        nx = float(np.linalg.norm(x))
        if not (math.isfinite(em) and math.isfinite(ec) and math.isfinite(ey)) or nx <= 0:
            return True
        # relative to the motion: a larger motion predicted as well is no change; a prediction within
        # 10 % of the motion is never an outlier
        recent = min(self.e_model, self.e_corr) / self.e_y if math.isfinite(self.e_model) and self.e_y > 0 else math.nan
        if math.isfinite(recent) and ey > 0 and min(em, ec) / ey > c.outlier_ratio * max(recent, 0.01):
            self.outliers += 1
            self.reset()
            return False
        a = c.smoothing
        if math.isfinite(self.e_model):
            self.e_model = (1 - a) * self.e_model + a * em
            self.e_corr = (1 - a) * self.e_corr + a * ec
            self.e_y = (1 - a) * self.e_y + a * ey
        else:
            self.e_model, self.e_corr, self.e_y = em, ec, ey
        # RLS on the normalised motion (x / |x|: each update carries unit excitation, so ``prior`` is a
        # variance relative to one): J_L += r kᵀ, k = P x / (λ + xᵀ P x); P = (P - k xᵀ P) / λ, its
        # eigenvalues capped at the prior (no wind-up in directions the motion does not excite)
        x = x / nx
        lam = c.forgetting
        Px = self.P @ x
        k = Px / (lam + float(x @ Px))
        self.learned += np.outer((y - pred_c) / nx, k)
        P = (self.P - np.outer(k, Px)) / lam
        P = 0.5 * (P + P.T)
        w, V = np.linalg.eigh(P)
        if w.max() > c.prior or w.min() < 0:
            P = (V * np.clip(w, 0.0, c.prior)) @ V.T
        self.P = P
        d = self.correction(J_u)
        cap = c.max_correction * max(float(np.linalg.norm(J_u)), 1e-12)
        norm = float(np.linalg.norm(d))
        if norm > cap:
            self.learned = self.learned - d * (1.0 - cap / norm)
        self.updates += 1
        return True


class AdaptiveJacobian:
    """The model Jacobian (``model``) plus a correction learned from the measured response. The loop
    calls :meth:`observe` once per cycle with a complete frame (before the cycle's shape step) and
    records :meth:`status` in the trace's ``jacobian_status``."""

    Config = AdaptiveConfig

    def __init__(self, config: AdaptiveConfig, context: PluginContext | None = None) -> None:
        self.config = config
        fixed = list(config.fixed)
        inner: Any
        if config.model == Inner.analytic:
            inner = AnalyticJacobian(AnalyticConfig(fixed=fixed), context)
        elif config.model == Inner.fd:
            inner = FDJacobian(FDConfig(fixed=fixed), context)
        else:
            inner = FDMaskedJacobian(FDMaskedConfig(fixed=fixed or ["p0", "R0"]), context)
        self.inner = inner
        self.mask = np.asarray(inner.mask, dtype=bool).copy()
        self.arms = context.arms if context is not None else 2
        self.length = float(context.model.length) if context is not None else 1.0
        n_c = len(context.marker_s) if context is not None else 0
        self.su = np.tile(np.array([self.length] * 3 + [1.0] * 3), self.arms)  # u's scales [m, rad]
        self.rm = ResponseModel(3 * n_c, 6 * self.arms, config) if n_c else None
        self._anchor: _Anchor | None = None  # the ends, markers and scaled J_u at the last update
        self._trust = 1.0
        self._last_event = ""

    @property
    def end_block_source(self) -> Any:
        """The Jacobian whose ``J_end`` this one hands on unchanged (the correction acts on the marker
        rows only): the fold guard takes its margin's gradient from it."""
        return self.inner

    # ------------------------------------------------------------------ the Jacobian
    def compute(self, model: RodModel, gamma0: Gamma0, plan: PointPlan) -> JacobianResult:
        return self._corrected(self.inner.compute(model, gamma0, plan))

    def compute_with(self, model: RodModel, gamma0: Gamma0, plan: PointPlan, directions: ParameterDirections,
                     shape: PointPlan | None = None) -> JacobianResult:
        """:meth:`compute` with the model's parameter sensitivities (and ``shape``'s points) from the inner
        Jacobian's pass (an inner Jacobian that cannot carry them leaves ``parameters`` and ``shape_points``
        None: the estimator computes its own columns, the loop its own shape)."""
        inner = self.inner
        if isinstance(inner, SensitivityJacobian):
            return self._corrected(inner.compute_with(model, gamma0, plan, directions, shape=shape))
        return self._corrected(inner.compute(model, gamma0, plan))

    def _corrected(self, res: JacobianResult) -> JacobianResult:
        """The inner Jacobian's result with the learned correction and the trust factor."""
        rm = self.rm
        if rm is None or rm.n_y != res.J.shape[0] or res.J_end is None:
            return res
        w = rm.weight
        if w > 0 and rm.learned is not None and (J_u := gripper_map(res.J, res, self.arms)) is not None:
            J_u_s = J_u * (self.su / self.length)
            corr = self.length * (rm.correction(J_u_s) / self.su) @ end_rows(res.J_end, self.arms)
            return replace(res, J=res.J + w * np.where(self.mask, corr, 0.0), J_model=res.J, trust=self._trust)
        return replace(res, trust=self._trust)

    # ------------------------------------------------------------------ learning
    def observe(self, grippers: list[Pose], markers: np.ndarray, jac: JacobianResult | None) -> None:
        """One cycle's measured gripper poses and markers (complete frame), and the Jacobian the loop
        stepped with last (its model part ``J_model`` is what is corrected)."""
        rm = self.rm
        if rm is None or jac is None:
            return
        c = self.config
        y = np.asarray(markers, dtype=float).reshape(-1) / self.length
        p = np.concatenate([g.p for g in grippers]) / self.length
        Rs = [np.asarray(g.R, dtype=float) for g in grippers]
        if len(grippers) != self.arms or y.shape[0] != rm.n_y:
            self._anchor = None
            return
        a = self._anchor
        if a is None:
            J_u_s = self._scaled_map(jac)
            self._anchor = None if J_u_s is None else _Anchor(p, y, J_u_s, Rs)
            return
        x = np.empty(6 * self.arms)
        for i in range(self.arms):
            x[6 * i:6 * i + 3] = p[3 * i:3 * i + 3] - a.p[3 * i:3 * i + 3]
            x[6 * i + 3:6 * i + 6] = log_so3(Rs[i] @ a.R[i].T)
        # enough motion that the markers' noise is small against it: the larger of the predicted and the
        # measured marker motion [m]; too much gripper motion for one linear step: re-anchor only
        dy = y - a.y
        pred_m = a.J_u @ x
        pred_c = rm.predict(a.J_u, x)  # the learned map may predict a motion the model does not (and none come)
        moved = max(float(np.linalg.norm(pred_m)), float(np.linalg.norm(pred_c)), float(np.linalg.norm(dy))) * self.length
        if moved < c.min_motion_m:
            return
        J_u_s = self._scaled_map(jac)  # the model's map here (computed only when a motion is learned from)
        if J_u_s is None:
            self._anchor = None
            return
        self._anchor = _Anchor(p, y, J_u_s, Rs)
        if float(np.linalg.norm(x)) * self.length > c.max_motion_m:
            return
        ok = rm.observe(0.5 * (a.J_u + J_u_s), x, dy)
        self._last_event = "" if ok else "adaptive Jacobian: sudden change in the response, correction reset, probing"
        self._update_trust(ok)

    def _scaled_map(self, jac: JacobianResult) -> np.ndarray | None:
        """The model's map from the ends' motion to the markers' in scaled coordinates (columns × s_u,
        rows / L), from the Jacobian's model part; None at a fold."""
        J_u = gripper_map(jac.model_J, jac, self.arms)
        return None if J_u is None else J_u * (self.su / self.length)

    def _update_trust(self, ok: bool) -> None:
        c = self.config
        rm = self.rm
        assert rm is not None
        em, ec = rm.relative_errors()
        best = min(em, ec) if math.isfinite(em) else math.nan
        if not ok:
            self._trust = c.trust_min
        elif math.isfinite(best) and best > c.trust_error:
            frac = min(1.0, (best - c.trust_error) / c.trust_error)
            self._trust = 1.0 - frac * (1.0 - c.trust_min)
        else:
            self._trust = 1.0

    def take_events(self) -> str:
        ev, self._last_event = self._last_event, ""
        return ev

    def status(self) -> dict[str, Any]:
        """The trace's ``jacobian_status``: relative prediction errors of the model and corrected maps
        (exponentially averaged over updates), the correction's weight, the step's trust factor, whether
        it is probing, and the counts of updates and sudden changes."""
        rm = self.rm
        if rm is None:
            return {}
        em, ec = rm.relative_errors()
        return {"model_error": em, "corrected_error": ec, "weight": rm.weight, "trust": self._trust,
                "probing": self._trust < 1.0, "updates": rm.updates, "resets": rm.outliers}
