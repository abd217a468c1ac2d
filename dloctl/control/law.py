"""The control law (paper eqs. 2 and 3), pure functions.

Γ0,k+1 = Γ̂0,k + K J^† ε with the damped pseudo-inverse of the column-scaled Jacobian; then each
grasped end is driven by v_t = -K_t e_t, v_a = -K_a e_a with e_t = p - p* and e_a = log(R R*^T)
(world-frame rotation error), saturated at the speed limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numba import njit

from dloctl.contracts import JacobianResult, Pose
from dloctl.control.linalg import damped_pinv, damped_pinv_into, singular_values_into
from dloctl.rod.so3 import log_into

__all__ = ["LawStep", "shape_step", "pose_twist", "saturate", "null_space_step", "end_rows", "end_map_inverse", "NULL_RANK_TOL"]


@dataclass
class LawStep:
    """Result of eq. (2).

    Attributes:
        step: (12,) ΔΓ0 = K J^† ε in physical units (p [m], θ [rad], n [N], m [N m]).
        gain_pinv: (12, 3 n_c) K J^† in physical units (masked rows zero), reused by the vision estimator.
        sigmas: singular values of the scaled force/moment block (stability monitor).
    """

    step: np.ndarray
    gain_pinv: np.ndarray
    sigmas: np.ndarray

    @property
    def sigma_min(self) -> float:
        return float(self.sigmas.min()) if self.sigmas.size else float("nan")


@njit(cache=True)
def _scaled_step(J, scale, mask, gain, damping, gain_pinv, sig):
    """Compiled eq. (2): ``gain_pinv`` (12, m) <- K diag(scale) A^† / L with A = J diag(scale) / L on the
    free columns, ``sig`` <- singular values of A's force/moment columns. Returns (pinv done, n sigmas);
    the pseudo-inverse is left to the SVD when :func:`damped_pinv_into` declines."""
    m = J.shape[0]
    L = scale[0]
    cols = np.empty(12, dtype=np.int64)
    k = 0
    for c in range(12):
        if mask[c]:
            cols[k] = c
            k += 1
    A = np.empty((m, k))
    w0 = k  # the first of A's force/moment columns (cols is increasing)
    for j in range(k):
        f = scale[cols[j]] / L
        if cols[j] >= 6 and w0 == k:
            w0 = j
        for i in range(m):
            A[i, j] = J[i, cols[j]] * f
    nw = k - w0
    singular_values_into(A[:, w0:].copy(), sig[:nw])
    gain_pinv[:, :] = 0.0
    P = np.empty((k, m))
    if not damped_pinv_into(A, damping, P):
        return False, nw
    for j in range(k):
        f = gain * scale[cols[j]] / L
        for i in range(m):
            gain_pinv[cols[j], i] = f * P[j, i]
    return True, nw


def shape_step(jac: JacobianResult, error: np.ndarray, gain: float, damping: float) -> LawStep:
    """ΔΓ0 = K J^† ε; ``error`` (3 n_c,) = p_obj - p_c [m]. Works on J scaled by columns (and by 1/L on
    rows) so the damping ε_d is dimensionless and one gain serves every object."""
    gain_pinv = np.empty((12, jac.J.shape[0]))
    sig = np.empty(6)
    done, nw = _scaled_step(jac.J, jac.scale, jac.mask, float(gain), float(damping), gain_pinv, sig)
    if not done:  # no damping, or too little for the Cholesky form: the SVD (see dloctl.control.linalg)
        L = jac.scale[0]
        cols = np.flatnonzero(jac.mask)
        pinv_s, _ = damped_pinv(jac.J[:, cols] * (jac.scale[cols] / L), damping)
        gain_pinv[cols] = gain * (jac.scale[cols, None] * pinv_s) / L
    return LawStep(gain_pinv @ error, gain_pinv, sig[:nw])


def saturate(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= limit or n == 0.0 else v * (limit / n)


@njit(cache=True)
def _pose_twist(p, R, pt, Rt, k_t, k_a, v_max, w_max, out):
    M = np.empty((3, 3))  # R R*^T
    for i in range(3):
        for j in range(3):
            M[i, j] = R[i, 0] * Rt[j, 0] + R[i, 1] * Rt[j, 1] + R[i, 2] * Rt[j, 2]
    e = np.empty(3)
    log_into(M, e)
    for i in range(3):
        out[i] = -k_t * (p[i] - pt[i])
        out[3 + i] = -k_a * e[i]
    _saturate_into(out, 0, v_max)
    _saturate_into(out, 3, w_max)


@njit(cache=True, inline="always")
def _saturate_into(out, b, limit):
    """saturate() on out[b:b+3] in place."""
    n = math.sqrt(out[b] * out[b] + out[b + 1] * out[b + 1] + out[b + 2] * out[b + 2])
    if n > limit and n != 0.0:
        f = limit / n
        for i in range(b, b + 3):
            out[i] *= f


def _arr(x: np.ndarray) -> np.ndarray:
    return x if isinstance(x, np.ndarray) and x.dtype == np.float64 else np.asarray(x, dtype=float)


def pose_twist(current: Pose, target: Pose, k_t: float, k_a: float, v_max: float, w_max: float) -> np.ndarray:
    """(6,) twist (v, ω) driving ``current`` to ``target``, eq. (3), saturated."""
    out = np.empty(6)
    _pose_twist(_arr(current.p), _arr(current.R), _arr(target.p), _arr(target.R), float(k_t), float(k_a),
                float(v_max), float(w_max), out)
    return out


NULL_RANK_TOL = 1e-2  # singular values of the scaled J below this share of the largest count as free (see README)
FOLD_CONDITION = 1e12  # a scaled G more ill-conditioned than this is taken as singular (at a fold)


_S0_ROWS = np.eye(6, 12)  # the s = 0 end's rows of G: the identity on p0, θ0 (read only)
_S0_ROWS.setflags(write=False)


def end_rows(J_end: np.ndarray, arms: int) -> np.ndarray:
    """G (6 arms, 12) = ∂u/∂Γ0 in physical units: the identity on p0, θ0 for the s = 0 end (two arms),
    ``J_end`` for the s = L end."""
    return np.concatenate((_S0_ROWS, J_end)) if arms == 2 else np.array(J_end, dtype=float)


@lru_cache(maxsize=64)
def _row_scales(L: float, arms: int) -> np.ndarray:
    """G's row scales per grasped end (L for positions, 1 rad for rotations), read only and kept per
    (L, arms): one trial asks for the same every cycle."""
    r = np.tile([L, L, L, 1.0, 1.0, 1.0], arms)
    r.setflags(write=False)
    return r


def end_map_inverse(jac: JacobianResult, arms: int) -> np.ndarray | None:
    """(k, 6 arms): the inverse of G = ∂u/∂Γ0 on the Jacobian's k free columns, u the grasped ends' poses
    (p [m], world-frame rotation vector [rad]; s = 0 first with two arms): identity on p0, θ0 for the
    s = 0 end, ``J_end`` for the s = L end. A pseudo-inverse when G is not square (fixed components); None
    without ``J_end``, or when G, made dimensionless (rows by L and 1 rad, columns by ``jac.scale``), is
    singular to ``FOLD_CONDITION`` (at a fold, the base wrench no longer sets the tip pose)."""
    if jac.J_end is None:
        return None
    cols = np.flatnonzero(jac.mask)
    rows = end_rows(jac.J_end, arms)[:, cols]
    L = float(jac.scale[0])
    r = _row_scales(L, arms)
    c = jac.scale[cols]
    Gs = rows * (c / r[:, None])
    if Gs.shape[0] != Gs.shape[1]:
        return (np.linalg.pinv(Gs) * c[:, None]) / r
    try:
        inv = np.linalg.inv(Gs)
    except np.linalg.LinAlgError:
        return None
    # |Gs⁻¹|_F |Gs|_F bounds the condition number from above (two SVDs would cost more than the rest)
    if not np.isfinite(inv).all() or float(np.linalg.norm(inv) * np.linalg.norm(Gs)) > FOLD_CONDITION:
        return None
    return (inv * c[:, None]) / r


def null_space_step(jac: JacobianResult, arms: int, end_errors: np.ndarray, gain: float, rank_tol: float = NULL_RANK_TOL) -> np.ndarray:
    """ΔΓ0 (12,) that moves the grasped ends towards their target poses inside the null space of the
    markers' Jacobian (to first order the control points do not move): ``gain`` × N G⁻¹ e_u, with e_u
    (6 arms,) the ends' pose errors (p* − p [m], log(R* Rᵀ) [rad], world frame; s = 0 first with two
    arms), G = ∂u/∂Γ0 on the free columns (identity for s = 0's p0, θ0; J_end for s = L), and N the
    projector on the null space of the column-scaled J (singular values below ``rank_tol`` σ_max count
    as null: 1e-6 freed nothing on the biarm35 scenes, 1e-3 and 1e-2 the same directions). Zero when
    the markers leave no freedom (as many independent rows as free columns), when J_end is missing or G
    is singular (:func:`end_map_inverse`)."""
    out = np.zeros(12)
    Ginv = end_map_inverse(jac, arms)
    if Ginv is None:
        return out
    cols = np.flatnonzero(jac.mask)
    S = jac.scale[cols]
    A = jac.J[:, cols] * (S / jac.scale[0])
    _, s, Vt = np.linalg.svd(A, full_matrices=True)
    rank = int(np.sum(s > rank_tol * (s[0] if s.size else 1.0)))
    null = Vt[rank:]  # (k - rank, k) orthonormal basis of the null space (scaled columns)
    if null.shape[0] == 0:
        return out
    x = (Ginv @ end_errors) / S  # the Γ0 change that would bring the ends there, scaled
    out[cols] = gain * S * (null.T @ (null @ x))
    return out
