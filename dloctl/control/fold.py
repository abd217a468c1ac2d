"""Fold guard: keep eq. (2)'s step away from folds of the equilibrium branch.

A rod held at both ends loses stability where its end-pose map Γ0 ↦ (p(L), R(L)) folds: the 6×6
block Y = ∂(p(L), θ(L))/∂(n0, m0) — the conjugate-point test's matrix at s = L (docs/physics.md; Till &
Rucker 2017) — becomes singular there, and a real object pushed across snaps to another branch, usually
one the target is not on. The margin is h = σ_min of Y scaled to dimensionless units (positions / L,
forces EI/L², moments EI/L); it is free, since the Jacobian already carries Y in ``J_end``.

When h falls below ``zone``, the guard differentiates h along every free Γ0 direction (below, "Gradient")
and imposes the discrete control-barrier condition
    ∇h · Δz ≥ -rate · (h - floor)          (Δz: the step in scaled coordinates)
by the change of the step that changes the markers' predicted motion least: the solution of
    min ‖J (Δz - Δz_nom)‖² + λ‖Δz - Δz_nom‖²   s.t. the condition,
i.e. Δz = Δz_nom + μ (JᵀJ + λI)⁻¹ ∇h. It uses the null space of the marker Jacobian where that moves
the margin, and otherwise bends the markers' motion as little as it can.

The barrier acts late, when the margin is nearly gone, and a local correction can then often only stop
the step (a deadlock the loop resolves by releasing the guard, and the object snaps). Earlier, below
``ascent_zone``, the guard uses the redundancy of the task instead: two arms give 12 Γ0 coordinates for
9 marker coordinates, so the marker Jacobian has a null space N (3 dimensions) in which a step moves no
marker to first order. The guard adds the component along N Nᵀ∇h that makes the margin change by at
least ``ascent_rate`` (ascent_zone - h) per cycle (rate 0: the margin does not fall), no larger than
``ascent_cap`` times the nominal step (by default as large as the step at most, and it vanishes with
the step at the target). It needs the derivatives of h along N and along the nominal step. Without
redundancy (one arm and three markers: 6 free coordinates for 9 marker rows) there is no null space and
no ascent.
Measured on the rubber-band battery (biarm35, 2x stiffness error): 31 -> 35 of 35 converged; the four
trials the barrier alone let snap now converge without a snap.

Gradient. With the exact (analytic) Jacobian the whole gradient costs one more end-pose pass. h = uᵀ Y_s v
with (u, v) the singular vectors of the scaled block Y_s = D_o Y D_i (D_i the (n0, m0) column scales,
D_o = diag(1/L, 1/L, 1/L, 1, 1, 1)), so for a simple σ_min ∂h/∂x_k = uᵀ D_o ∂_k E_w, where E_w = Y w is the
end pose's derivative along the wrench direction w = D_i v. The mixed partials of the end position
commute on the chart Γ0.perturbed (R0 → exp(δθ) R0, p0, n0, m0 additive: the same chart at every base
point), ∂_k P_w = ∂_w P_k; the rotation rows are world-frame increments ω_a = (∂_a R(L) R(L)ᵀ)^∨, for
which ∂_k ω_w = ∂_w ω_k + ω_k × ω_w (from ∂_a Rᵀ = -Rᵀ [ω_a]×: the bracket of the two increments). The
bracket drops out of h's derivative: D_o is the identity on the rotation rows and Y_s v = σ u, so
ω_w = σ u_rot and u_rotᵀ (ω_k × ω_w) = 0. Hence ∂h/∂x_k = uᵀ D_o ∂_w J_end[:, k], one forward difference
of J_end along w (step ``rel_step`` in scaled units, as the margins' differences below): J_end at Γ0 is
the loop's own, so the gradient needs J_end at Γ0 + ε w alone (:meth:`AnalyticJacobian.fold_gradient`,
compiled), against one end block per free direction (9 for a bi-arm rod) for forward differences of h.
Both are first-order accurate in ε; measured against central differences of h the one pass is within
2e-7 to 1e-5 of the gradient's largest entry and never worse than the forward differences (up to 3e-4
on a nearly straight cable), away from a double σ_min (tests/test_fold_guard.py). A non-finite result
falls back to the differences. Other Jacobians (``fd``, a wrapper) take forward differences of h from
their own J_end.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dloctl.contracts import Jacobian, JacobianResult
from dloctl.control.analytic import AnalyticJacobian
from dloctl.control.variational import end_margin
from dloctl.rod import Gamma0, RodModel
from dloctl.rod.ivp import PointPlan

__all__ = ["fold_margin", "end_block_margin", "FoldGuard", "GuardResult"]


def fold_margin(jac: JacobianResult, length: float) -> float:
    """h = σ_min of the scaled (n0, m0) block of ``jac.J_end`` (NaN without J_end)."""
    if jac.J_end is None:
        return float("nan")
    return end_block_margin(jac.J_end, jac.scale, length)


def end_block_margin(J_end: np.ndarray, scale: np.ndarray, length: float) -> float:
    """h of :func:`fold_margin` from ``J_end`` (6, 12) and the column scales ``scale`` (12,); ``length`` [m]."""
    # compiled (variational.end_margin, which the guard's batch uses too); its SVD is a one-sided Jacobi:
    # LAPACK's costs ~8 us of overhead here
    return float(end_margin(np.ascontiguousarray(J_end, dtype=float), np.ascontiguousarray(scale, dtype=float), float(length)))




@dataclass
class GuardResult:
    step: np.ndarray  # (12,) the (possibly) corrected step, physical units
    margin: float  # h at Γ̂0
    active: bool  # the guard changed the step (barrier or null-space ascent)
    barrier: bool = False  # ... the barrier did (the step was bent against the markers' motion)


class FoldGuard:
    """See the module docstring. ``zone``, ``floor`` and ``ascent_zone`` are margins h; ``rate`` per
    cycle in (0, 1], ``ascent_rate`` in [0, 1]; ``ascent_cap`` a factor of the nominal step's norm.
    ``jacobian``: the Jacobian the loop uses (``jacobian=``); with ``analytic`` (or ``adaptive`` around it,
    which hands on its ``J_end``: ``end_block_source``) the margin's gradient is one more end pass (module
    doc, "Gradient"), otherwise forward differences of h from its ``J_end``
    (with ``fd`` differences of finite differences, ~1e-3 relative noise at the default steps)."""

    def __init__(
        self, zone: float, floor: float, rate: float, mask: np.ndarray, jacobian: Jacobian, rel_step: float = 1e-5,
        damping: float = 1e-3, ascent_zone: float = 0.0, ascent_rate: float = 0.0, ascent_cap: float = 1.0,
    ) -> None:
        self.zone, self.floor, self.rate = float(zone), float(floor), float(rate)
        self.ascent_zone, self.ascent_rate, self.ascent_cap = float(ascent_zone), float(ascent_rate), float(ascent_cap)
        self.damping = damping
        self.mask = mask.copy()
        self._cols = np.flatnonzero(self.mask)  # the free columns (the mask is fixed)
        self.rel_step = rel_step
        self._jac = jacobian  # the loop's own Jacobian plugin (it must provide J_end): the margin's derivatives
        # the exact (analytic) Jacobian's h needs only its (n0, m0) columns of J_end, without control points:
        # the same numbers for a third of the work (tests/test_cycle_cost.py checks them bit for bit)
        # a wrapper that hands on its model Jacobian's J_end unchanged (``end_block_source``: the adaptive
        # Jacobian, which corrects only the marker rows) has that Jacobian's margin and gradient
        source = getattr(jacobian, "end_block_source", jacobian)
        self._exact = source if type(source) is AnalyticJacobian else None
        if self._exact is not None:  # its kernel compiled (or loaded) now: dloctl.warmup builds the guard before the devices open
            self._exact.warm_end_margins()
        self.activations = 0

    def gradient(self, model: RodModel, gamma: Gamma0, plan: PointPlan, scale: np.ndarray, h0: float | None = None,
                 J_end: np.ndarray | None = None) -> np.ndarray:
        """(12,) ∂h/∂z over the free scaled coordinates z = Γ0 / scale (zeros on fixed columns). With the exact
        Jacobian and ``J_end``, the exact Jacobian's J_end at ``gamma``: from one more end pass (module doc,
        "Gradient"); otherwise forward differences of h along each free direction (:meth:`directional`,
        ``h0`` its)."""
        if J_end is not None and self._exact is not None:  # one compiled end pass (variational.fold_gradient)
            grad = self._exact.fold_gradient(model, gamma, J_end, scale, self.rel_step)
            if np.all(np.isfinite(grad)):
                grad[~self.mask] = 0.0
                return grad
            # the pass at Γ0 + ε w left the finite range: differences of h instead (module doc)
        grad = np.zeros(12)
        cols = self._cols
        grad[cols] = self.directional(model, gamma, plan, scale, np.eye(12)[:, cols], h0)
        return grad

    def directional(self, model: RodModel, gamma: Gamma0, plan: PointPlan, scale: np.ndarray, dirs: np.ndarray,
                    h0: float | None = None) -> np.ndarray:
        """(k,) derivatives of h along the k columns of ``dirs`` (12, k), unit vectors in scaled
        coordinates: forward differences of h from the guard's own exact (analytic) Jacobians, k + 1 in
        all (k with ``h0``, the margin at ``gamma`` of the loop's own analytic Jacobian there: the same
        number the exact margins' pass gives). The truncation error is ~ rel_step x h'' (1e-5 relative),
        the rounding error ~1e-10: the analytic Jacobian is exact to rounding, so central differences would
        buy nothing but cost."""
        if self._exact is not None:
            return self._exact_directional(model, gamma, scale, dirs, h0)

        def margin(g: Gamma0) -> float:
            return fold_margin(self._jac.compute(model, g, plan), model.length)

        h0 = margin(gamma)
        out = np.empty(dirs.shape[1])
        for i in range(dirs.shape[1]):
            out[i] = (margin(gamma.perturbed(self.rel_step * dirs[:, i] * scale)) - h0) / self.rel_step
        return out

    def _exact_directional(self, model: RodModel, gamma: Gamma0, scale: np.ndarray, dirs: np.ndarray, h0: float | None = None) -> np.ndarray:
        """:meth:`directional` with the exact Jacobian: the margins at Γ0 and at each perturbed Γ0 in one
        compiled pass (``AnalyticJacobian.end_margins``), the same numbers as a whole Jacobian each. The
        perturbed values are ``Gamma0.perturbed``'s: computed by it where a direction turns R0, else its
        arithmetic on n0 and m0 (R0 exp(0) = R0). p0 is shared: h does not depend on p0 (p feeds nothing
        back: the analytic J_end's (n0, m0) block is the same to the last bit), so a p0-only direction's
        difference is h0 - h0 (0, or NaN as the quotient of a NaN margin is). With ``h0`` the pass skips Γ0
        itself."""
        exact = self._exact
        assert exact is not None
        D = self.rel_step * dirs.T * scale  # (k, 12): row i is directional()'s d of column i
        turns = D[:, 3:6].any(axis=1)
        moves = turns | D[:, 6:].any(axis=1)  # a p0-only direction: h0 - h0, as below
        rows = np.flatnonzero(moves)
        first = 0 if h0 is not None else 1  # the pass's index of the first perturbed Γ0
        R0s = np.empty((rows.size + first, 3, 3))
        n0s, m0s = np.empty((rows.size + first, 3)), np.empty((rows.size + first, 3))
        if h0 is None:
            R0s[0], n0s[0], m0s[0] = gamma.R0, gamma.n0, gamma.m0
        for j, i in enumerate(rows, start=first):
            if turns[i]:
                g = gamma.perturbed(D[i])
                R0s[j], n0s[j], m0s[j] = g.R0, g.n0, g.m0
            else:
                R0s[j], n0s[j], m0s[j] = gamma.R0, gamma.n0 + D[i, 6:9], gamma.m0 + D[i, 9:12]
        h = exact.end_margins(model, gamma.p0, R0s, n0s, m0s)
        base = h[0] if h0 is None else h0
        out = np.full(dirs.shape[1], (base - base) / self.rel_step)
        out[rows] = (h[first:] - base) / self.rel_step
        return out

    def apply(self, step: np.ndarray, jac: JacobianResult, model: RodModel, gamma: Gamma0, plan: PointPlan) -> GuardResult:
        h = fold_margin(jac, model.length)
        if not np.isfinite(h) or h >= max(self.zone, self.ascent_zone):
            return GuardResult(step, h, False)
        scale = jac.scale
        dz = step / scale
        cols = self._cols
        # the scaled marker block: for the barrier's solve, and for the ascent's null space, which needs
        # more free columns than marker rows (none with four markers and two arms: no block to make)
        Js = jac.J[:, cols] * scale[cols] if h < self.zone or cols.size > jac.J.shape[0] else None
        # inside the barrier's zone the full gradient is needed anyway; the ascent alone needs only the
        # derivatives along the null space and the nominal step (by differences of h: other Jacobians, and
        # the exact one's fallback, whose margins' pass at Γ̂0 would give h again to the last bit: skipped)
        h0 = h if self._exact is not None else None
        Je = jac.J_end if self._exact is not None else None  # the exact Jacobian's: the gradient in one end pass
        g = self.gradient(model, gamma, plan, scale, h0, Je) if h < self.zone else None
        active = h < self.ascent_zone and self._ascend(dz, h, Js, cols, g, model, gamma, plan, scale, h0, Je)
        if g is None:
            return GuardResult(dz * scale, h, active)
        need = -self.rate * (h - self.floor) - float(g @ dz)
        if need <= 0.0 or not np.any(g):
            return GuardResult(dz * scale, h, active)
        assert Js is not None  # made whenever h < zone, as g is
        M = Js.T @ Js
        M.flat[:: M.shape[0] + 1] += self.damping * np.trace(M) / M.shape[0]
        direction = np.zeros(12)
        direction[cols] = np.linalg.solve(M, g[cols])
        dz = dz + need / float(g @ direction) * direction
        self.activations += 1
        return GuardResult(dz * scale, h, True, True)

    def _ascend(
        self, dz: np.ndarray, h: float, Js: np.ndarray | None, cols: np.ndarray, g: np.ndarray | None,
        model: RodModel, gamma: Gamma0, plan: PointPlan, scale: np.ndarray, h0: float | None = None,
        J_end: np.ndarray | None = None,
    ) -> bool:
        """Add the null-space ascent to ``dz`` (scaled, in place); True if it did. ``h0``: :meth:`directional`'s;
        ``J_end``: the exact Jacobian's, whose whole gradient (one end pass) it takes when ``g`` is None."""
        nd = float(np.linalg.norm(dz))
        if nd == 0.0 or Js is None or Js.shape[1] <= Js.shape[0]:
            return False  # nothing to do at rest; no redundancy (e.g. one arm, three markers)
        _, sv, Vt = np.linalg.svd(Js)
        rank = int(np.sum(sv > 1e-9 * sv[0]))  # Js is column-scaled (dimensionless): a relative rank cut
        N = np.zeros((12, len(cols) - rank))
        N[cols] = Vt[rank:].T
        if g is None and J_end is not None:
            g = self.gradient(model, gamma, plan, scale, h0, J_end)
        if g is None:
            dh = self.directional(model, gamma, plan, scale, np.column_stack([N, dz / nd]), h0)
            dh_null, dh_step = dh[:-1], dh[-1] * nd
        else:
            dh_null, dh_step = N.T @ g, float(g @ dz)
        gn = N @ dh_null
        norm = float(np.linalg.norm(gn))
        need = self.ascent_rate * (self.ascent_zone - h) - dh_step
        # a null direction along which h does not change beyond its derivatives' own error (forward
        # differences, ~ rel_step x h; 10x that for a margin) is no way up
        if need <= 0.0 or norm <= 10.0 * self.rel_step * h:
            return False
        dz += min(need / norm, self.ascent_cap * nd) / norm * gn
        return True
