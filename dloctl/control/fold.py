"""Fold guard: keep eq. (2)'s step away from folds of the equilibrium branch.

A rod held at both ends loses stability where its end-pose map Γ0 ↦ (p(L), R(L)) folds: the 6×6
block Y = ∂(p(L), θ(L))/∂(n0, m0) — the conjugate-point test's matrix at s = L (PHYSICS_NOTES; Till &
Rucker 2017) — becomes singular there, and a real object pushed across snaps to another branch, usually
one the target is not on. The margin is h = σ_min of Y scaled to dimensionless units (positions / L,
forces EI/L², moments EI/L); it is free, since the Jacobian already carries Y in ``J_end``.

When h falls below ``zone``, the guard differentiates h along every free Γ0 direction (central
differences, two analytic Jacobians each: 24 for a bi-arm rod, ~1.5 ms in all) and imposes the discrete control-barrier condition
    ∇h · Δz ≥ -rate · (h - floor)          (Δz: the step in scaled coordinates)
by the change of the step that changes the markers' predicted motion least: the solution of
    min ‖J (Δz - Δz_nom)‖² + λ‖Δz - Δz_nom‖²   s.t. the condition,
i.e. Δz = Δz_nom + μ (JᵀJ + λI)⁻¹ ∇h. It uses the null space of the marker Jacobian where that moves
the margin, and otherwise bends the markers' motion as little as it can, so the step goes around the
fold rather than stopping at it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dloctl.contracts import JacobianResult
from dloctl.control.analytic import AnalyticConfig, AnalyticJacobian
from dloctl.rod import Gamma0, RodModel
from dloctl.rod.ivp import PointPlan

__all__ = ["fold_margin", "FoldGuard", "GuardResult"]


def fold_margin(jac: JacobianResult, length: float) -> float:
    """h = σ_min of the scaled (n0, m0) block of ``jac.J_end`` (NaN without J_end)."""
    if jac.J_end is None:
        return float("nan")
    Y = jac.J_end[:, 6:] * jac.scale[6:]
    Y[:3] /= length
    return float(np.linalg.svd(Y, compute_uv=False)[-1])


@dataclass
class GuardResult:
    step: np.ndarray  # (12,) the (possibly) corrected step, physical units
    margin: float  # h at Γ̂0
    active: bool  # the barrier changed the step


class FoldGuard:
    """See the module docstring. ``zone`` and ``floor`` are margins h; ``rate`` per cycle in (0, 1]."""

    def __init__(
        self, zone: float, floor: float, rate: float, mask: np.ndarray, rel_step: float = 1e-5, damping: float = 1e-3
    ) -> None:
        self.zone, self.floor, self.rate = float(zone), float(floor), float(rate)
        self.damping = damping
        self.mask = mask.copy()
        self.rel_step = rel_step
        self._jac = AnalyticJacobian(AnalyticConfig())
        self.activations = 0

    def gradient(self, model: RodModel, gamma: Gamma0, plan: PointPlan, scale: np.ndarray) -> np.ndarray:
        """(12,) ∂h/∂z over the free scaled coordinates z = Γ0 / scale (zeros on fixed columns)."""
        L = model.length
        grad = np.zeros(12)
        for i in np.flatnonzero(self.mask):
            d = np.zeros(12)
            d[i] = self.rel_step * scale[i]
            hp = fold_margin(self._jac.compute(model, gamma.perturbed(d), plan), L)
            hm = fold_margin(self._jac.compute(model, gamma.perturbed(-d), plan), L)
            grad[i] = (hp - hm) / (2.0 * self.rel_step)
        return grad

    def apply(self, step: np.ndarray, jac: JacobianResult, model: RodModel, gamma: Gamma0, plan: PointPlan) -> GuardResult:
        h = fold_margin(jac, model.length)
        if not np.isfinite(h) or h >= self.zone:
            return GuardResult(step, h, False)
        scale = jac.scale
        g = self.gradient(model, gamma, plan, scale)
        dz = step / scale
        need = -self.rate * (h - self.floor) - float(g @ dz)
        if need <= 0.0 or not np.any(g):
            return GuardResult(step, h, False)
        cols = np.flatnonzero(self.mask)
        Js = jac.J[:, cols] * scale[cols]
        M = Js.T @ Js
        M[np.diag_indices_from(M)] += self.damping * np.trace(M) / M.shape[0]
        direction = np.zeros(12)
        direction[cols] = np.linalg.solve(M, g[cols])
        dz = dz + need / float(g @ direction) * direction
        self.activations += 1
        return GuardResult(dz * scale, h, True)
