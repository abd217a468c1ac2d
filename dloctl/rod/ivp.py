"""Initial values, rod shapes and the IVP front end (paper eq. 1 integrated from s = 0 to L)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from dloctl.errors import ParameterError
from dloctl.rod import kernels
from dloctl.rod.model import RodModel, check_finite
from dloctl.rod.so3 import exp_so3, log_so3

__all__ = ["Gamma0", "RodShape", "RodState", "integrate", "positions_at", "as_rotation", "PlanCache"]

ROTATION_TOL = 1e-6  # how far from SO(3) an input R may be before it is refused (then re-projected)


@njit(cache=True)
def _rotation_check(R):
    """(max |R^T R - I|, det R, all finite) of a 3x3 matrix, compiled (the numpy version cost ~25 µs
    per Gamma0 and three Gamma0 are built per control cycle)."""
    fin = True
    for i in range(3):
        for j in range(3):
            if not np.isfinite(R[i, j]):
                fin = False
    ortho = 0.0
    for i in range(3):
        for j in range(3):
            v = R[0, i] * R[0, j] + R[1, i] * R[1, j] + R[2, i] * R[2, j] - (1.0 if i == j else 0.0)
            ortho = max(ortho, abs(v))
    det = (R[0, 0] * (R[1, 1] * R[2, 2] - R[1, 2] * R[2, 1]) - R[0, 1] * (R[1, 0] * R[2, 2] - R[1, 2] * R[2, 0])
           + R[0, 2] * (R[1, 0] * R[2, 1] - R[1, 1] * R[2, 0]))
    return ortho, det, fin


ROUND_OFF_TOL = 1e-12  # below this, |R^T R - I| is round-off of a composed rotation: kept as is


def as_rotation(name: str, R: object) -> np.ndarray:
    """``R`` as a (3, 3) rotation; refuse (ParameterError naming ``name``) anything not within 1e-6 of
    SO(3); re-project matrices farther than round-off from SO(3) (SVD) so errors do not accumulate."""
    arr = np.ascontiguousarray(R, dtype=float)
    if arr.shape != (3, 3):
        check_finite(name, arr)
        raise ParameterError(f"{name} must be a 3x3 rotation matrix, got shape {arr.shape}")
    ortho, det, fin = _rotation_check(arr)
    if not fin:
        check_finite(name, arr)  # raises with the standard message
    if ortho > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        raise ParameterError(
            f"{name} is not a rotation (|R^T R - I| = {ortho:.3g}, det = {det:.6g}); a proper rotation "
            "matrix is needed"
        )
    if ortho <= ROUND_OFF_TOL:
        return arr
    u, _, vt = np.linalg.svd(arr)
    return np.ascontiguousarray(u @ vt)


def _vec3(name: str, v: object) -> np.ndarray:
    arr = np.ascontiguousarray(v, dtype=float)
    if arr.shape != (3,):
        check_finite(name, arr)
        raise ParameterError(f"{name} must be a 3-vector, got shape {arr.shape}")
    if not (math.isfinite(arr[0]) and math.isfinite(arr[1]) and math.isfinite(arr[2])):
        check_finite(name, arr)
    return arr


@dataclass(frozen=True, eq=False)
class Gamma0:
    """Initial values at s = 0: p0 (3,) [m], R0 (3, 3) local-to-world, n0 (3,) [N], m0 (3,) [N m] (world).

    As a 12-vector (the controller's coordinates) Γ0 is (p0, θ, n0, m0) around a reference, with the
    rotation perturbed in the world frame: R0' = exp(hat(θ)) R0.
    """

    p0: np.ndarray
    R0: np.ndarray
    n0: np.ndarray = field(default_factory=lambda: np.zeros(3))
    m0: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        object.__setattr__(self, "p0", _vec3("p0", self.p0))
        object.__setattr__(self, "R0", as_rotation("R0", self.R0))
        object.__setattr__(self, "n0", _vec3("n0", self.n0))
        object.__setattr__(self, "m0", _vec3("m0", self.m0))

    def perturbed(self, delta: np.ndarray) -> Gamma0:
        """Γ0 moved by a 12-vector ``delta`` = (dp, dθ, dn, dm)."""
        d = np.asarray(delta, dtype=float)
        return Gamma0(self.p0 + d[0:3], exp_so3(d[3:6]) @ self.R0, self.n0 + d[6:9], self.m0 + d[9:12])

    def wrench_scaled(self, factor: float) -> Gamma0:
        """``Gamma0(p0, R0, n0 * factor, m0 * factor)``, the same numbers, without checking p0 and R0 again
        (they were checked when this Γ0 was made, and a checked R0 passes unchanged); the new wrench is
        checked as the constructor checks it."""
        new = object.__new__(Gamma0)
        object.__setattr__(new, "p0", self.p0)
        object.__setattr__(new, "R0", self.R0)
        object.__setattr__(new, "n0", _vec3("n0", self.n0 * factor))
        object.__setattr__(new, "m0", _vec3("m0", self.m0 * factor))
        return new

    def minus(self, other: Gamma0) -> np.ndarray:
        """The 12-vector ``delta`` with ``other.perturbed(delta) == self``."""
        return np.concatenate(
            [self.p0 - other.p0, log_so3(self.R0 @ other.R0.T), self.n0 - other.n0, self.m0 - other.m0]
        )

    def as_dict(self) -> dict[str, list[float]]:
        """JSON-friendly form (R0 row-major)."""
        return {
            "p0": self.p0.tolist(),
            "R0": self.R0.reshape(-1).tolist(),
            "n0": self.n0.tolist(),
            "m0": self.m0.tolist(),
        }


class RodState(NamedTuple):
    """State at one arclength: p (3,) [m], R (3, 3), n (3,) [N], m (3,) [N m] (world frame)."""

    p: np.ndarray
    R: np.ndarray
    n: np.ndarray
    m: np.ndarray


@dataclass(frozen=True, eq=False)
class RodShape:
    """A rod's full state on its grid: s (N+1,), p (N+1, 3), R (N+1, 3, 3), n (N+1, 3), m (N+1, 3).

    For a boundary-value solution, ``residual`` is the scaled boundary residual, ``iterations`` the
    Newton/LM iterations spent, and ``stable`` the conjugate-point verdict (None when not checked).
    """

    model: RodModel
    gamma0: Gamma0
    s: np.ndarray
    p: np.ndarray
    R: np.ndarray
    n: np.ndarray
    m: np.ndarray
    residual: float = 0.0
    iterations: int = 0
    stable: bool | None = None

    def at(self, s: float) -> RodState:
        """State at arclength ``s`` in [0, L]: one partial RKMK4 step from the node before it (same order
        as the grid)."""
        s = float(s)
        L = self.model.length
        if not (0.0 <= s <= L * (1 + 1e-12)):
            raise ParameterError(f"arclength s must be in [0, {L}], got {s!r}")
        g = self.model.grid
        idx, off = g.locate(np.array([min(s, L)]))
        k, hk = int(idx[0]), float(off[0])
        if hk == 0.0:
            return RodState(self.p[k].copy(), self.R[k].copy(), self.n[k].copy(), self.m[k].copy())
        po, no, mo, Ro = np.empty(3), np.empty(3), np.empty(3), np.empty((3, 3))
        kernels.step_arrays(self.p[k], self.R[k], self.n[k], self.m[k], hk, g.packed, k, po, Ro, no, mo)
        return RodState(po, Ro, no, mo)

    @property
    def end(self) -> RodState:
        return RodState(self.p[-1], self.R[-1], self.n[-1], self.m[-1])


def integrate(model: RodModel, gamma0: Gamma0) -> RodShape:
    """Integrate paper eq. (1) from Γ0 over the model's grid and return the full shape."""
    if not isinstance(gamma0, Gamma0):
        raise ParameterError(f"gamma0 must be a Gamma0, got {type(gamma0).__name__}")
    g = model.grid
    N = g.n
    P, NN, MM = np.empty((N + 1, 3)), np.empty((N + 1, 3)), np.empty((N + 1, 3))
    RR = np.empty((N + 1, 3, 3))
    kernels.integrate_nodes(
gamma0.p0, gamma0.R0, gamma0.n0, gamma0.m0, g.h, g.packed, P, RR, NN, MM)
    return RodShape(model, gamma0, g.s, P, RR, NN, MM)


class PointPlan(NamedTuple):
    """Precomputed locations of control points on a grid (for :func:`positions_at`)."""

    order: np.ndarray
    idx: np.ndarray
    off: np.ndarray


def same_plan(a: PointPlan, b: PointPlan) -> bool:
    """The same points located on the same steps: the same plan, or one with equal arrays."""
    return a is b or (np.array_equal(a.order, b.order) and np.array_equal(a.idx, b.idx) and np.array_equal(a.off, b.off))


def in_plan_order(rows: np.ndarray, order: np.ndarray) -> np.ndarray:
    """``rows`` (k blocks of rows, C-contiguous: (k, 3) points or (3 k, n) Jacobian rows) computed in
    arclength order, returned in the plan's ``order`` (block i of the result is sorted block j where
    order[j] = i); a copy, no arithmetic."""
    k = order.shape[0]
    out = np.empty_like(rows)
    out.reshape(k, -1)[order] = rows.reshape(k, -1)
    return out


def plan_points(model: RodModel, s: np.ndarray) -> PointPlan:
    """Sort and locate arclengths ``s`` (k,) on the model's grid, refusing values outside [0, L]."""
    s = check_finite("arclengths", s).reshape(-1)
    L = model.length
    bad = (s < 0) | (s > L)
    if np.any(bad):
        raise ParameterError(f"arclength {s[bad][0]!r} is outside [0, {L}]")
    order = np.argsort(s, kind="stable")
    idx, off = model.grid.locate(s[order])
    return PointPlan(order, idx, off)


class PlanCache:
    """The plans of arclengths ``s`` [m] on the grids of models derived from ``model`` (a scaled or profiled
    copy, rebuilt on most cycles by an estimator), kept per grid layout (at most ``size``): ``model``'s own
    plan where a layout has the same nodes (the usual case), otherwise planned anew once per layout — a
    plan locates arclengths on one grid, and on another with nodes even one ulp apart its offsets differ in
    the last bit (the loop and the estimator must hold the same plan to share one pass's columns)."""

    def __init__(self, model: RodModel, s: np.ndarray, size: int = 16, plan: PointPlan | None = None) -> None:
        self.s = np.array(s, dtype=float).reshape(-1)
        self.base_s = model.grid.s
        self.plan = plan_points(model, self.s) if plan is None else plan  # ``plan``: that plan, already made
        self.size = size
        self._plans: dict[int, tuple[Any, PointPlan]] = {}

    def for_model(self, model: RodModel) -> PointPlan:
        """The plan of the arclengths on ``model``'s grid."""
        layout = model.grid.layout
        hit = self._plans.get(id(layout))
        if hit is not None and hit[0] is layout:
            return hit[1]
        s0 = self.base_s
        same = layout.s is s0 or (layout.s.shape == s0.shape and np.array_equal(layout.s, s0))
        plan = self.plan if same else plan_points(model, self.s)
        if len(self._plans) >= self.size:
            self._plans.clear()
        self._plans[id(layout)] = (layout, plan)
        return plan


def positions_at(model: RodModel, gamma0: Gamma0, plan: PointPlan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (k, 3) at the planned arclengths, plus the end pose (pL (3,), RL (3, 3))."""
    g = model.grid
    out = np.empty((plan.idx.shape[0], 3))
    pe, Re = np.empty(3), np.empty((3, 3))
    kernels.integrate_points(
gamma0.p0, gamma0.R0, gamma0.n0, gamma0.m0, g.h, g.packed, plan.idx, plan.off, out, pe, Re)
    pts = np.empty_like(out)
    pts[plan.order] = out
    return pts, pe, Re
