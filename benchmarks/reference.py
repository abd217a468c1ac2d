"""The plain-scipy reference the loop benchmarks are measured against.

The same static Cosserat IVP (paper eq. 1: p' = R v, R' = R hat(u), n' = -f, m' = -p' x n - l with the
linear constitutive law) integrated by ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-10, atol 1e-12:
the independent reference of docs/physics.md), piece by piece so each call sees constant properties; on top
of it a forward-difference deformation Jacobian and a Levenberg–Marquardt shooting solve
(``scipy.optimize.least_squares``). This is what a careful first implementation in plain scipy looks
like — cross products written out, no ``np.cross`` overhead — not a straw man.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import least_squares

from dloctl.contracts import JacobianResult, Pose
from dloctl.control.fd import characteristic_scales
from dloctl.rod import Gamma0, RodModel
from dloctl.rod.ivp import PointPlan
from dloctl.rod.so3 import log_so3

__all__ = ["ScipyRod", "ScipyFDJacobian", "scipy_positions_at", "scipy_clamped_clamped"]

RTOL = 1e-10
ATOL = 1e-12
FD_REL_STEP = 1e-5  # forward differences on an IVP accurate to ~1e-10: the optimal step is ~sqrt(1e-10)


def _rhs(s: float, y: np.ndarray, kse: np.ndarray, kbt: np.ndarray, vs: np.ndarray, us: np.ndarray,
         f: np.ndarray, l: np.ndarray) -> np.ndarray:
    R = y[3:12].reshape(3, 3)
    n = y[12:15]
    m = y[15:18]
    v = kse * (R.T @ n) + vs
    u = kbt * (R.T @ m) + us
    d = R @ v
    out = np.empty(18)
    out[0:3] = d
    # R hat(u), column by column: R hat(u) e_j = R (u x e_j)
    r0, r1, r2 = R[:, 0], R[:, 1], R[:, 2]
    out[3:12] = np.column_stack([u[2] * r1 - u[1] * r2, u[0] * r2 - u[2] * r0, u[1] * r0 - u[0] * r1]).reshape(-1)
    out[12:15] = -f
    out[15] = -(d[1] * n[2] - d[2] * n[1]) - l[0]
    out[16] = -(d[2] * n[0] - d[0] * n[2]) - l[1]
    out[17] = -(d[0] * n[1] - d[1] * n[0]) - l[2]
    return out


class ScipyRod:
    """A model's IVP by solve_ivp, piece by piece."""

    def __init__(self, model: RodModel) -> None:
        self.model = model
        self.pieces = []
        for i in range(model.breaks.size - 1):
            self.pieces.append((
                float(model.breaks[i]), float(model.breaks[i + 1]),
                (1.0 / model.shear_stiffness[i], 1.0 / model.bending_stiffness[i], model.rest_strain[i],
                 model.rest_curvature[i], model.linear_density[i] * model.gravity, model.distributed_moment),
            ))

    def solve(self, g: Gamma0, s_sorted: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions (k, 3) at the sorted arclengths ``s_sorted`` and the s = L pose."""
        y = np.concatenate([g.p0, g.R0.reshape(-1), g.n0, g.m0])
        pts = np.empty((s_sorted.size, 3))
        j0 = 0
        for a, b, args in self.pieces:
            j1 = int(np.searchsorted(s_sorted, b, side="right"))  # the points on [a, b] not yet taken
            t_eval = np.unique(np.append(s_sorted[j0:j1], b))
            sol = solve_ivp(_rhs, (a, b), y, method="DOP853", rtol=RTOL, atol=ATOL, t_eval=t_eval, args=args)
            for j in range(j0, j1):
                pts[j] = sol.y[0:3, np.searchsorted(sol.t, s_sorted[j])]
            j0 = j1
            y = sol.y[:, -1]
        return pts, y[0:3].copy(), y[3:12].reshape(3, 3).copy()


_RODS: dict[int, ScipyRod] = {}


def _rod(model: RodModel) -> ScipyRod:
    rod = _RODS.get(id(model))
    if rod is None or rod.model is not model:
        rod = _RODS[id(model)] = ScipyRod(model)
    return rod


def scipy_positions_at(model: RodModel, g: Gamma0, plan: PointPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop-in for :func:`dloctl.rod.ivp.positions_at` on the scipy IVP."""
    s_sorted = model.grid.s[plan.idx] + plan.off
    out, pe, Re = _rod(model).solve(g, s_sorted)
    pts = np.empty_like(out)
    pts[plan.order] = out
    return pts, pe, Re


class ScipyFDJacobian:
    """Forward differences on Γ0 over the scipy IVP (1 + free columns IVPs), the ``fd`` plugin's contract."""

    def __init__(self, mask: np.ndarray) -> None:
        self.mask = np.asarray(mask, dtype=bool)

    def compute(self, model: RodModel, g: Gamma0, plan: PointPlan) -> JacobianResult:
        scale = characteristic_scales(model.length, model.characteristic_bending)
        pts, pe, Re = scipy_positions_at(model, g, plan)
        k = pts.shape[0]
        J, Je = np.zeros((3 * k, 12)), np.zeros((6, 12))
        for c in np.flatnonzero(self.mask):
            d = np.zeros(12)
            d[c] = scale[c] * FD_REL_STEP
            p2, e2, R2 = scipy_positions_at(model, g.perturbed(d), plan)
            J[:, c] = (p2 - pts).reshape(-1) / d[c]
            Je[:3, c] = (e2 - pe) / d[c]
            Je[3:, c] = log_so3(R2 @ Re.T) / d[c]
        return JacobianResult(J, scale, self.mask.copy(), pts, Pose(pe, Re), Je)


def scipy_clamped_clamped(model: RodModel, start: Pose, end: Pose, guess: Gamma0) -> Gamma0:
    """Clamped–clamped equilibrium by LM shooting on (n0, m0) (scaled by EI/L^2, EI/L) from ``guess``."""
    L, ei = model.length, model.characteristic_bending
    sc = np.array([ei / L**2] * 3 + [ei / L] * 3)
    rod = _rod(model)
    none = np.zeros(0)

    def residual(x: np.ndarray) -> np.ndarray:
        _, pe, Re = rod.solve(Gamma0(start.p, start.R, x[:3] * sc[:3], x[3:] * sc[3:]), none)
        return np.concatenate([(pe - end.p) / L, log_so3(end.R.T @ Re)])

    x0 = np.concatenate([guess.n0, guess.m0]) / sc
    sol = least_squares(residual, x0, method="lm", xtol=1e-12, ftol=1e-12, gtol=1e-12)
    return Gamma0(start.p, start.R, sol.x[:3] * sc[:3], sol.x[3:] * sc[3:])

