"""Exact sensitivities of the discrete Cosserat IVP: forward-mode differentiation of the RKMK4 step.

This is the *discrete* variational equation: every stage of :mod:`dloctl.rod.kernels`' RKMK4 step is
linearised exactly, so the result is the derivative of the numbers the IVP kernel actually returns
(it matches central finite differences of that kernel to their truncation error, ~1e-9 relative), not
of the continuous ODE (which would differ by the integrator's O(h^4) error).

Tangent coordinates of the state at any s, per direction: δp (3) [m], δθ (3) [rad] with
δR = hat(δθ) R (world-frame rotation increment, the same convention as Γ0's θ), δn (3) [N], δm (3)
[N m]. Through one step (stage i at rotation R_i = R exp(hat(o_i)), o_1 = 0):

- rhs at a stage, with a = δn - δθ_i × n_i and b = δm_i - δθ_i × m_i:
  δv = Kse^-1 R_i^T a,  δd = δθ_i × d_i + R_i δv  (d = p'),  δu = Kbt^-1 R_i^T b,
  δq = -(δd × n_i + d_i × δn)  (q = m');
- δθ_i = δθ + R_i J_r(o_i) δo_i, J_r the right Jacobian of exp: exp(o + δ) = exp(o) exp(J_r(o) δ);
- δK_i = h (δu + δw / 2 + (δo × w + o × δw) / 12), w = o × u, δw = δo × u + o × δu  (dexp^-1);
- δn is constant (n' = -f does not depend on the state) and p never feeds back, so ∂p/∂p0 = I.

Per step the stage quantities are computed once and the tangent loop runs over the directions.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# The forward pass must be the IVP kernel's to the last bit (so points and end pose equal
# kernels.integrate_points'); these helpers are shared rather than copied. tests check bit-equality.
from dloctl.control.linalg import singular_values_into, smallest_singular_pair
from dloctl.rod.kernels import _dexpinv, _mul, _rhs

__all__ = ["variational_jacobian", "end_margin", "end_block_margins", "end_jacobian", "fold_gradient", "parameter_sensitivities",
           "jacobian_and_sensitivities"]


@njit(cache=True, inline="always")
def _exp_jr(w0, w1, w2):
    """exp(hat(w)) (row-major 9-tuple, arithmetic identical to kernels._exp) and J_r(w) (9-tuple)."""
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    if th2 < 1e-12:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    # J_r = I - b hat(w) + c hat(w)^2 with c = (th - sin th) / th^3 = (1 - a) / th^2; its series below
    # th = 0.01 (truncation th^6 / 362880 < 3e-18) avoids the 0/0 of (1 - a) / th^2.
    c = 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0 if th2 < 1e-4 else (1.0 - a) / th2
    E = (
        1.0 - b * (w1 * w1 + w2 * w2), -a * w2 + b * w0 * w1, a * w1 + b * w0 * w2,
        a * w2 + b * w0 * w1, 1.0 - b * (w0 * w0 + w2 * w2), -a * w0 + b * w1 * w2,
        -a * w1 + b * w0 * w2, a * w0 + b * w1 * w2, 1.0 - b * (w0 * w0 + w1 * w1),
    )
    # hat(w)^2 = w w^T - th2 I
    Jr = (
        1.0 + c * (w0 * w0 - th2), b * w2 + c * w0 * w1, -b * w1 + c * w0 * w2,
        -b * w2 + c * w1 * w0, 1.0 + c * (w1 * w1 - th2), b * w0 + c * w1 * w2,
        b * w1 + c * w2 * w0, -b * w0 + c * w2 * w1, 1.0 + c * (w2 * w2 - th2),
    )
    return E, Jr


# Stage constants of one step, written by the forward pass and read by the tangent loop (one flat
# array, so the loop over directions sees few distinct memory objects and LLVM vectorises it):
# per stage s = 0..3 at 18 s: R_s (9), n_s (3), m_s (3), d_s = p' (3); R_i J_r(o_i) for stages 2, 3, 4
# and the final update at _A; (o, u, w = o × u) of the dexp^-1 of stages 2, 3, 4 at _O; Kse^-1, Kbt^-1,
# h, h/2, h/6 at _K; the forced tangent's rotated stage wrenches at _X.
_A = 72
_O = 108
_K = 135
_X = 144  # the forced tangent's R_i^T n_i, R_i^T m_i per stage (24)
N_CONST = 168
ND = 12  # row stride of the tangent arrays: at most 12 directions (the Jacobian's 9: θ0, n0, m0), padded to 12 lanes
_SIXTH = 1.0 / 6.0
_NO_FORCING = np.zeros(1)  # the forcing argument of the unforced tangent (never read)
_NO_DIRECTIONS = np.zeros(12, dtype=np.bool_)  # a mask freeing no Γ0 direction (parameter_sensitivities' fused pass)
# no further points for jacobian_and_sensitivities' positions-only set (arguments from Python; a
# compiled caller makes its own: numba reads module arrays as read-only constants)
NO_POINTS_IDX = np.zeros(0, dtype=np.int64)
NO_POINTS_OFF = np.zeros(0)
_TWELFTH = 1.0 / 12.0


@njit(cache=True, inline="always")
def _put9(C, i, X):
    for q in range(9):
        C[i + q] = X[q]


@njit(cache=True, inline="always")
def _put3(C, i, x0, x1, x2):
    C[i] = x0
    C[i + 1] = x1
    C[i + 2] = x2


@njit(cache=True, inline="always")
def _rhs_t(C, s, t0, t1, t2, dn0, dn1, dn2, dm0, dm1, dm2, forced, F, j):
    """Tangent of kernels._rhs at stage ``s``: (δd, δu, δq) for (δθ = t, δn, δm); with ``forced`` (a
    constant at each call site, so the branch compiles away) also for the change F[q ND + j], q = 0..8, of the
    step's properties: δ(Kse^-1) (3), δ(Kbt^-1) (3), δu* (3), which add δKse^-1 ∘ (R_i^T n_i) to δv and
    δKbt^-1 ∘ (R_i^T m_i) + δu* to δu."""
    b = 18 * s
    n0, n1, n2 = C[b + 9], C[b + 10], C[b + 11]
    m0, m1, m2 = C[b + 12], C[b + 13], C[b + 14]
    d0, d1, d2 = C[b + 15], C[b + 16], C[b + 17]
    a0 = dn0 - (t1 * n2 - t2 * n1)
    a1 = dn1 - (t2 * n0 - t0 * n2)
    a2 = dn2 - (t0 * n1 - t1 * n0)
    v0 = C[_K] * (C[b] * a0 + C[b + 3] * a1 + C[b + 6] * a2)
    v1 = C[_K + 1] * (C[b + 1] * a0 + C[b + 4] * a1 + C[b + 7] * a2)
    v2 = C[_K + 2] * (C[b + 2] * a0 + C[b + 5] * a1 + C[b + 8] * a2)
    e0 = dm0 - (t1 * m2 - t2 * m1)
    e1 = dm1 - (t2 * m0 - t0 * m2)
    e2 = dm2 - (t0 * m1 - t1 * m0)
    u0 = C[_K + 3] * (C[b] * e0 + C[b + 3] * e1 + C[b + 6] * e2)
    u1 = C[_K + 4] * (C[b + 1] * e0 + C[b + 4] * e1 + C[b + 7] * e2)
    u2 = C[_K + 5] * (C[b + 2] * e0 + C[b + 5] * e1 + C[b + 8] * e2)
    if forced:  # R_i^T n_i, R_i^T m_i of the stage at _X (written by _tangent_forced); F (9 ND,)
        x = _X + 6 * s
        v0 += F[0 * ND + j] * C[x]
        v1 += F[1 * ND + j] * C[x + 1]
        v2 += F[2 * ND + j] * C[x + 2]
        u0 += F[3 * ND + j] * C[x + 3] + F[6 * ND + j]
        u1 += F[4 * ND + j] * C[x + 4] + F[7 * ND + j]
        u2 += F[5 * ND + j] * C[x + 5] + F[8 * ND + j]
    x0 = (t1 * d2 - t2 * d1) + (C[b] * v0 + C[b + 1] * v1 + C[b + 2] * v2)
    x1 = (t2 * d0 - t0 * d2) + (C[b + 3] * v0 + C[b + 4] * v1 + C[b + 5] * v2)
    x2 = (t0 * d1 - t1 * d0) + (C[b + 6] * v0 + C[b + 7] * v1 + C[b + 8] * v2)
    q0 = -((x1 * n2 - x2 * n1) + (d1 * dn2 - d2 * dn1))
    q1 = -((x2 * n0 - x0 * n2) + (d2 * dn0 - d0 * dn2))
    q2 = -((x0 * n1 - x1 * n0) + (d0 * dn1 - d1 * dn0))
    return x0, x1, x2, u0, u1, u2, q0, q1, q2


@njit(cache=True, inline="always")
def _dexpinv_t(C, i, do0, do1, do2, du0, du1, du2):
    """Tangent of kernels._dexpinv number ``i``: δ[h (u + w/2 + o × w / 12)] with w = o × u."""
    b = _O + 9 * i
    o0, o1, o2 = C[b], C[b + 1], C[b + 2]
    u0, u1, u2 = C[b + 3], C[b + 4], C[b + 5]
    w0, w1, w2 = C[b + 6], C[b + 7], C[b + 8]
    h = C[_K + 6]
    dw0 = (do1 * u2 - do2 * u1) + (o1 * du2 - o2 * du1)
    dw1 = (do2 * u0 - do0 * u2) + (o2 * du0 - o0 * du2)
    dw2 = (do0 * u1 - do1 * u0) + (o0 * du1 - o1 * du0)
    x0 = (do1 * w2 - do2 * w1) + (o1 * dw2 - o2 * dw1)
    x1 = (do2 * w0 - do0 * w2) + (o2 * dw0 - o0 * dw2)
    x2 = (do0 * w1 - do1 * w0) + (o0 * dw1 - o1 * dw0)
    return (
        h * (du0 + 0.5 * dw0 + _TWELFTH * x0),
        h * (du1 + 0.5 * dw1 + _TWELFTH * x1),
        h * (du2 + 0.5 * dw2 + _TWELFTH * x2),
    )


@njit(cache=True, inline="always")
def _mv(C, b, x0, x1, x2):
    return (
        C[b] * x0 + C[b + 1] * x1 + C[b + 2] * x2,
        C[b + 3] * x0 + C[b + 4] * x1 + C[b + 5] * x2,
        C[b + 6] * x0 + C[b + 7] * x1 + C[b + 8] * x2,
    )


# ``contract`` lets LLVM fuse multiply-adds in the tangent only (the forward pass stays bit-identical
# to the IVP kernel); the derivative changes by round-off, far below the 1e-9 it is checked to.
@njit(cache=True, fastmath={"contract"})
def _tangent(C, Tin, Tout, nd):
    """Push ``nd`` tangent directions through one step: Tin, Tout flat (12 ND,), entry [r ND + j] is
    row r (δp, δθ, δn, δm) of direction j."""
    for j in range(nd):
        _tangent_dir(C, Tin, Tout, j, False, _NO_FORCING)


@njit(cache=True, fastmath={"contract"})
def _tangent_forced(C, Tin, Tout, nd, F):
    """:func:`_tangent` with each direction j also a change F[q ND + j] (q = 0..8) of the step's properties
    (see :func:`_rhs_t`): the forward sensitivity to a model parameter. First the stages' R_i^T n_i,
    R_i^T m_i, which every direction reads."""
    for s in range(4):
        b = 18 * s
        x = _X + 6 * s
        for q in range(3):
            C[x + q] = C[b + q] * C[b + 9] + C[b + 3 + q] * C[b + 10] + C[b + 6 + q] * C[b + 11]
            C[x + 3 + q] = C[b + q] * C[b + 12] + C[b + 3 + q] * C[b + 13] + C[b + 6 + q] * C[b + 14]
    for j in range(nd):
        _tangent_dir(C, Tin, Tout, j, True, F)


@njit(cache=True, inline="always", fastmath={"contract"})
def _tangent_dir(C, Tin, Tout, j, forced, F):
    """Direction ``j`` of :func:`_tangent` (``forced``, ``F``: :func:`_rhs_t`)."""
    h = C[_K + 6]
    c = C[_K + 7]
    s6 = C[_K + 8]
    dp0, dp1, dp2 = Tin[j], Tin[ND + j], Tin[2 * ND + j]
    th0, th1, th2 = Tin[3 * ND + j], Tin[4 * ND + j], Tin[5 * ND + j]
    dn0, dn1, dn2 = Tin[6 * ND + j], Tin[7 * ND + j], Tin[8 * ND + j]
    dm0, dm1, dm2 = Tin[9 * ND + j], Tin[10 * ND + j], Tin[11 * ND + j]
    # stage 1 (o = 0)
    da0, da1, da2, du0, du1, du2, db0, db1, db2 = _rhs_t(C, 0, th0, th1, th2, dn0, dn1, dn2, dm0, dm1, dm2, forced, F, j)
    dK10, dK11, dK12 = h * du0, h * du1, h * du2
    do0, do1, do2 = 0.5 * dK10, 0.5 * dK11, 0.5 * dK12
    # stage 2
    x0, x1, x2 = _mv(C, _A, do0, do1, do2)
    dd0, dd1, dd2, du0, du1, du2, de0, de1, de2 = _rhs_t(
        C, 1, th0 + x0, th1 + x1, th2 + x2, dn0, dn1, dn2, dm0 + c * db0, dm1 + c * db1, dm2 + c * db2, forced, F, j
    )
    dK20, dK21, dK22 = _dexpinv_t(C, 0, do0, do1, do2, du0, du1, du2)
    do0, do1, do2 = 0.5 * dK20, 0.5 * dK21, 0.5 * dK22
    # stage 3
    x0, x1, x2 = _mv(C, _A + 9, do0, do1, do2)
    dg0, dg1, dg2, du0, du1, du2, dq0, dq1, dq2 = _rhs_t(
        C, 2, th0 + x0, th1 + x1, th2 + x2, dn0, dn1, dn2, dm0 + c * de0, dm1 + c * de1, dm2 + c * de2, forced, F, j
    )
    dK30, dK31, dK32 = _dexpinv_t(C, 1, do0, do1, do2, du0, du1, du2)
    # stage 4 (o = K3)
    x0, x1, x2 = _mv(C, _A + 18, dK30, dK31, dK32)
    dr0, dr1, dr2, du0, du1, du2, dt0, dt1, dt2 = _rhs_t(
        C, 3, th0 + x0, th1 + x1, th2 + x2, dn0, dn1, dn2, dm0 + h * dq0, dm1 + h * dq1, dm2 + h * dq2, forced, F, j
    )
    dK40, dK41, dK42 = _dexpinv_t(C, 2, dK30, dK31, dK32, du0, du1, du2)
    x0, x1, x2 = _mv(
        C,
        _A + 27,
        _SIXTH * (dK10 + 2.0 * dK20 + 2.0 * dK30 + dK40),
        _SIXTH * (dK11 + 2.0 * dK21 + 2.0 * dK31 + dK41),
        _SIXTH * (dK12 + 2.0 * dK22 + 2.0 * dK32 + dK42),
    )
    Tout[j] = dp0 + s6 * (da0 + 2.0 * dd0 + 2.0 * dg0 + dr0)
    Tout[ND + j] = dp1 + s6 * (da1 + 2.0 * dd1 + 2.0 * dg1 + dr1)
    Tout[2 * ND + j] = dp2 + s6 * (da2 + 2.0 * dd2 + 2.0 * dg2 + dr2)
    Tout[3 * ND + j] = th0 + x0
    Tout[4 * ND + j] = th1 + x1
    Tout[5 * ND + j] = th2 + x2
    Tout[6 * ND + j] = dn0
    Tout[7 * ND + j] = dn1
    Tout[8 * ND + j] = dn2
    Tout[9 * ND + j] = dm0 + s6 * (db0 + 2.0 * de0 + 2.0 * dq0 + dt0)
    Tout[10 * ND + j] = dm1 + s6 * (db1 + 2.0 * de1 + 2.0 * dq1 + dt1)
    Tout[11 * ND + j] = dm2 + s6 * (db2 + 2.0 * de2 + 2.0 * dq2 + dt2)


@njit(cache=True, inline="always")
def _stage(C, s, R, n0, n1, n2, m0, m1, m2, par, k):
    """kernels._rhs at stage ``s``, recording the stage's R, n, m and p' in C."""
    x = _rhs(R, n0, n1, n2, m0, m1, m2, par, k)
    b = 18 * s
    _put9(C, b, R)
    _put3(C, b + 9, n0, n1, n2)
    _put3(C, b + 12, m0, m1, m2)
    _put3(C, b + 15, x[0], x[1], x[2])
    return x


@njit(cache=True, inline="always")
def _dexpinv_c(C, i, o0, o1, o2, u0, u1, u2, h):
    """kernels._dexpinv number ``i``, recording (o, u, o × u) in C."""
    b = _O + 9 * i
    _put3(C, b, o0, o1, o2)
    _put3(C, b + 3, u0, u1, u2)
    _put3(C, b + 6, o1 * u2 - o2 * u1, o2 * u0 - o0 * u2, o0 * u1 - o1 * u0)
    return _dexpinv(o0, o1, o2, u0, u1, u2, h)


@njit(cache=True)
def _step_t(par, k, h, p0, p1, p2, R, n0, n1, n2, m0, m1, m2, C, Tin, Tout, nd):
    """One RKMK4 step (the arithmetic of kernels._step) and its tangent (Tin -> Tout, see _tangent).
    Returns the new state (p0, p1, p2, R, n0, n1, n2, m0, m1, m2)."""
    x = _step_c(par, k, h, p0, p1, p2, R, n0, n1, n2, m0, m1, m2, C)
    _tangent(C, Tin, Tout, nd)
    return x


@njit(cache=True)
def _step_forced(par, k, h, p0, p1, p2, R, n0, n1, n2, m0, m1, m2, C, Tin, Tout, nd, F):
    """:func:`_step_t` with the property changes ``F`` (9 ND,) of this step (:func:`_tangent_forced`)."""
    x = _step_c(par, k, h, p0, p1, p2, R, n0, n1, n2, m0, m1, m2, C)
    _tangent_forced(C, Tin, Tout, nd, F)
    return x


@njit(cache=True, inline="always")
def _step_c(par, k, h, p0, p1, p2, R, n0, n1, n2, m0, m1, m2, C):
    """One RKMK4 step (the arithmetic of kernels._step), its stage constants recorded in C. Returns the
    new state (p0, p1, p2, R, n0, n1, n2, m0, m1, m2)."""
    f0 = par[k, 12]
    f1 = par[k, 13]
    f2 = par[k, 14]
    c = 0.5 * h
    for q in range(6):
        C[_K + q] = par[k, q]
    C[_K + 6] = h
    C[_K + 7] = c
    s6 = h / 6.0
    C[_K + 8] = s6
    a0, a1, a2, u0, u1, u2, b0, b1, b2 = _stage(C, 0, R, n0, n1, n2, m0, m1, m2, par, k)
    K10, K11, K12 = h * u0, h * u1, h * u2
    o0, o1, o2 = 0.5 * K10, 0.5 * K11, 0.5 * K12
    E, Jr = _exp_jr(o0, o1, o2)
    Rs = _mul(R, E)
    _put9(C, _A, _mul(Rs, Jr))
    N0, N1, N2 = n0 - c * f0, n1 - c * f1, n2 - c * f2
    d0, d1, d2, u0, u1, u2, e0, e1, e2 = _stage(C, 1, Rs, N0, N1, N2, m0 + c * b0, m1 + c * b1, m2 + c * b2, par, k)
    K20, K21, K22 = _dexpinv_c(C, 0, o0, o1, o2, u0, u1, u2, h)
    o0, o1, o2 = 0.5 * K20, 0.5 * K21, 0.5 * K22
    E, Jr = _exp_jr(o0, o1, o2)
    Rs = _mul(R, E)
    _put9(C, _A + 9, _mul(Rs, Jr))
    g0, g1, g2, u0, u1, u2, q0, q1, q2 = _stage(C, 2, Rs, N0, N1, N2, m0 + c * e0, m1 + c * e1, m2 + c * e2, par, k)
    K30, K31, K32 = _dexpinv_c(C, 1, o0, o1, o2, u0, u1, u2, h)
    o0, o1, o2 = K30, K31, K32
    E, Jr = _exp_jr(o0, o1, o2)
    Rs = _mul(R, E)
    _put9(C, _A + 18, _mul(Rs, Jr))
    P0, P1, P2 = n0 - h * f0, n1 - h * f1, n2 - h * f2
    r0, r1, r2, u0, u1, u2, t0, t1, t2 = _stage(C, 3, Rs, P0, P1, P2, m0 + h * q0, m1 + h * q1, m2 + h * q2, par, k)
    K40, K41, K42 = _dexpinv_c(C, 2, o0, o1, o2, u0, u1, u2, h)
    E, Jr = _exp_jr(
        (K10 + 2.0 * K20 + 2.0 * K30 + K40) / 6.0,
        (K11 + 2.0 * K21 + 2.0 * K31 + K41) / 6.0,
        (K12 + 2.0 * K22 + 2.0 * K32 + K42) / 6.0,
    )
    Rn = _mul(R, E)
    _put9(C, _A + 27, _mul(Rn, Jr))
    return (
        p0 + s6 * (a0 + 2.0 * d0 + 2.0 * g0 + r0),
        p1 + s6 * (a1 + 2.0 * d1 + 2.0 * g1 + r1),
        p2 + s6 * (a2 + 2.0 * d2 + 2.0 * g2 + r2),
        Rn,
        P0,
        P1,
        P2,
        m0 + s6 * (b0 + 2.0 * e0 + 2.0 * q0 + t0),
        m1 + s6 * (b1 + 2.0 * e1 + 2.0 * q1 + t1),
        m2 + s6 * (b2 + 2.0 * e2 + 2.0 * q2 + t2),
    )


@njit(cache=True, inline="always")
def _initial_state(p0, R0, n0, m0):
    """Γ0 as the scalar state the steps carry: (p0 (3), R0 row-major (9-tuple), n0 (3), m0 (3))."""
    R = (R0[0, 0], R0[0, 1], R0[0, 2], R0[1, 0], R0[1, 1], R0[1, 2], R0[2, 0], R0[2, 1], R0[2, 2])
    return p0[0], p0[1], p0[2], R, n0[0], n0[1], n0[2], m0[0], m0[1], m0[2]


@njit(cache=True, inline="always")
def _store_end(a0, a1, a2, R, pe, Re):
    """The s = L pose of the carried state into ``pe`` (3,), ``Re`` (3, 3)."""
    pe[0], pe[1], pe[2] = a0, a1, a2
    for i in range(3):
        for q in range(3):
            Re[i, q] = R[3 * i + q]


@njit(cache=True)
def _point_rows(J, a, T, cols, nd, mask):
    """Rows 3a..3a+2 of J from the δp rows of the tangent T; p0 columns are the identity."""
    for b in range(3):
        for c in range(3):
            J[3 * a + b, c] = 1.0 if (b == c and mask[c]) else 0.0
        for j in range(nd):
            J[3 * a + b, cols[j]] = T[b * ND + j]


@njit(cache=True)
def variational_jacobian(p0, R0, n0, m0, h, par, pt_idx, pt_off, mask, J, Je, pts, pe, Re):
    """Integrate the IVP and its exact sensitivities in one pass.

    Inputs as kernels.integrate_points (``pt_idx``/``pt_off`` (k,) sorted control points), ``mask``
    (12,) bool of the Γ0 components (p0, θ0, n0, m0) that may move. Fills J (3k, 12) with ∂p_c/∂Γ0,
    Je (6, 12) with ∂(p(L), θ(L))/∂Γ0 (θ(L) a world-frame rotation increment), masked columns zero;
    pts (k, 3) the control points and (pe (3,), Re (3, 3)) the s = L pose at Γ0.
    """
    cols = np.empty(9, dtype=np.int64)
    nd = 0
    for c in range(3, 12):
        if mask[c]:
            cols[nd] = c
            nd += 1
    # lanes padded to a multiple of 4 (zero directions) so the vectorised loop has no scalar remainder
    lanes = min(ND, (nd + 3) // 4 * 4)
    T = np.zeros(12 * ND)
    T2 = np.zeros(12 * ND)
    Tp = np.zeros(12 * ND)
    C = np.empty(N_CONST)
    for j in range(nd):
        T[cols[j] * ND + j] = 1.0
    J[:, :] = 0.0
    Je[:, :] = 0.0
    a0, a1, a2, R, b0, b1, b2, c0, c1, c2 = _initial_state(p0, R0, n0, m0)
    jp = 0
    npts = pt_idx.shape[0]
    for k in range(h.shape[0]):
        while jp < npts and pt_idx[jp] == k:
            if pt_off[jp] == 0.0:
                pts[jp, 0], pts[jp, 1], pts[jp, 2] = a0, a1, a2
                _point_rows(J, jp, T, cols, nd, mask)
            else:
                x = _step_t(par, k, pt_off[jp], a0, a1, a2, R, b0, b1, b2, c0, c1, c2, C, T, Tp, lanes)
                pts[jp, 0], pts[jp, 1], pts[jp, 2] = x[0], x[1], x[2]
                _point_rows(J, jp, Tp, cols, nd, mask)
            jp += 1
        a0, a1, a2, R, b0, b1, b2, c0, c1, c2 = _step_t(
            par, k, h[k], a0, a1, a2, R, b0, b1, b2, c0, c1, c2, C, T, T2, lanes
        )
        T, T2 = T2, T
    while jp < npts:
        pts[jp, 0], pts[jp, 1], pts[jp, 2] = a0, a1, a2
        _point_rows(J, jp, T, cols, nd, mask)
        jp += 1
    _store_end(a0, a1, a2, R, pe, Re)
    for c in range(3):
        if mask[c]:
            Je[c, c] = 1.0
    for j in range(nd):
        for r in range(6):
            Je[r, cols[j]] = T[r * ND + j]


@njit(cache=True, inline="always")
def _margin_block(Je, scale, length):
    """The fold margin's matrix: J_end's (n0, m0) block with the columns × ``scale``[6:] and the position
    rows / ``length`` [m] (dimensionless: docs/physics.md, "Fold guard")."""
    Y = np.empty((6, 6))
    for r in range(6):
        for c in range(6):
            Y[r, c] = Je[r, 6 + c] * scale[6 + c]
    for r in range(3):
        for c in range(6):
            Y[r, c] /= length
    return Y


@njit(cache=True)
def end_margin(Je, scale, length):
    """The fold margin h of J_end (6, 12): σ_min of :func:`_margin_block`."""
    Y = _margin_block(Je, scale, length)
    sig = np.empty(6)
    singular_values_into(Y, sig)
    return sig[5]


@njit(cache=True)
def end_block_margins(p0, R0s, n0s, m0s, h, par, mask, scale, length, out):
    """:func:`end_margin` of J_end at each of k initial values (p0 shared; ``R0s`` (k, 3, 3), ``n0s``/``m0s``
    (k, 3)) into ``out`` (k,), J_end from :func:`variational_jacobian` without control points over the
    columns ``mask`` (12,) bool allows. The columns it computes are the whole Jacobian's to the last bit:
    the control points are side steps off the grid's integration and each direction's tangent is its own
    arithmetic (tests/test_cycle_cost.py)."""
    no_idx = np.empty(0, dtype=np.int64)
    no_off = np.empty(0)
    no_rows = np.empty((0, 12))
    no_pts = np.empty((0, 3))
    Je = np.empty((6, 12))
    pe = np.empty(3)
    Re = np.empty((3, 3))
    for i in range(R0s.shape[0]):
        variational_jacobian(p0, R0s[i], n0s[i], m0s[i], h, par, no_idx, no_off, mask, no_rows, Je, no_pts, pe, Re)
        out[i] = end_margin(Je, scale, length)


@njit(cache=True)
def end_jacobian(p0, R0, n0, m0, h, par, mask, Je):
    """J_end (6, 12) of :func:`variational_jacobian` at one initial value, without control points, into
    ``Je``: the whole Jacobian's J_end to the last bit (the control points are side steps off the grid's
    integration). The fold guard's second pass (dloctl.control.fold, "Gradient")."""
    pe = np.empty(3)
    Re = np.empty((3, 3))
    variational_jacobian(p0, R0, n0, m0, h, par, np.empty(0, dtype=np.int64), np.empty(0), mask, np.empty((0, 12)), Je,
                         np.empty((0, 3)), pe, Re)


@njit(cache=True)
def fold_gradient(p0, R0, n0, m0, h, par, mask, Je, scale, length, rel_step, out):
    """∂h/∂z (12,) of the fold margin h (:func:`end_margin`) over the scaled coordinates z = Γ0 / ``scale``
    into ``out`` (zero on columns ``mask`` fixes), from ``Je``, :func:`variational_jacobian`'s J_end at Γ0,
    and one more end pass at Γ0 + ``rel_step`` w (dloctl.control.fold, "Gradient"): with (u, v) the
    singular vectors of σ_min of the scaled block and w = D_i v, ∂h/∂x_k = uᵀ D_o ∂_w J_end[:, k], ∂_w by
    the forward difference."""
    Y = _margin_block(Je, scale, length)
    u = np.empty(6)
    v = np.empty(6)
    smallest_singular_pair(Y, u, v)
    w = np.empty(6)
    for c in range(6):
        w[c] = scale[6 + c] * v[c]
    n1 = np.empty(3)
    m1 = np.empty(3)
    for i in range(3):
        n1[i] = n0[i] + rel_step * w[i]
        m1[i] = m0[i] + rel_step * w[3 + i]
    Jm = np.empty((6, 12))
    end_jacobian(p0, R0, n1, m1, h, par, mask, Jm)
    for k in range(12):
        if not mask[k]:
            out[k] = 0.0
            continue
        acc = 0.0
        for r in range(6):
            acc += (u[r] / length if r < 3 else u[r]) * ((Jm[r, k] - Je[r, k]) / rel_step)
        out[k] = acc * scale[k]


@njit(cache=True)
def parameter_sensitivities(p0, R0, n0, m0, h, par, piece, D, T0, pt_idx, pt_off, Jp, Jpe, pts, pe, Re):
    """The IVP from Γ0 and its exact sensitivities to nd ≤ 12 model parameters φ in one pass (forward
    mode through the same RKMK4 arithmetic as :func:`variational_jacobian`).

    ``D`` (nd, n_pieces, 9): ∂(Kse^-1 (3), Kbt^-1 (3), u* (3))/∂φ_j on each piece (local frame; the
    step's properties are its piece's, ``piece`` (N,) the step's piece index); ``T0`` (12, nd): each
    direction's initial tangent (δp0, δθ0, δn0, δm0), e.g. the wrench that grows with a stiffness.
    Control points as :func:`variational_jacobian`. Fills Jp (3k, nd) with ∂p_c/∂φ, Jpe (6, nd) with
    ∂(p(L), θ(L))/∂φ (θ(L) a world-frame rotation increment), pts (k, 3) and (pe, Re) the control points
    and s = L pose at Γ0 (the IVP kernel's numbers to the last bit)."""
    nd = D.shape[0]
    if nd > ND or T0.shape[1] != nd or Jp.shape[1] != nd or Jpe.shape[1] != nd:
        raise ValueError("parameter_sensitivities: at most 12 directions, and D, T0, Jp, Jpe for the same ones")
    # the fused pass with no Γ0 direction: its parameter tangents are this kernel's arithmetic (the same
    # _step_c and _tangent_forced per step), the Jacobian's part is empty
    k = pt_idx.shape[0]
    jacobian_and_sensitivities(p0, R0, n0, m0, h, par, pt_idx, pt_off, _NO_DIRECTIONS, np.empty((3 * k, 12)), np.empty((6, 12)),
                               pts, pe, Re, piece, D, T0, Jp, Jpe, np.empty(0, dtype=np.int64), np.empty(0), np.empty((0, 3)))


@njit(cache=True)
def _param_rows(J, a, T, nd):
    """Rows 3a..3a+2 of J (3k, nd) from the δp rows of the tangent T."""
    for b in range(3):
        for j in range(nd):
            J[3 * a + b, j] = T[b * ND + j]


@njit(cache=True)
def jacobian_and_sensitivities(p0, R0, n0, m0, h, par, pt_idx, pt_off, mask, J, Je, pts, pe, Re, piece, D, T0, Jp, Jpe,
                               sh_idx, sh_off, sh_pts):
    """:func:`variational_jacobian` and :func:`parameter_sensitivities` at the same Γ0 and model in one
    pass: the forward integration once, each step's two tangents (Γ0's directions, then the model
    parameters' with their forcing) from the same stage constants. Every output is the two kernels'
    to the last bit (the forward pass is the IVP kernel's, and each direction's tangent its own
    arithmetic in the same compiled functions; tests/test_fit_unknowns.py checks it). Arguments: those of
    the two kernels (``pts``, ``pe``, ``Re`` written once), and a second set of points
    (``sh_idx``, ``sh_off`` (k2,), sorted, every step index below the grid's number of steps, as
    ``RodGrid.locate`` gives them: s = L is a full partial step from the last node) whose positions alone
    go to ``sh_pts`` (k2, 3) (the model's shape for the trace; the IVP kernel's numbers to the last bit;
    k2 = 0: none)."""
    nd = 0
    cols = np.empty(9, dtype=np.int64)
    for c in range(3, 12):
        if mask[c]:
            cols[nd] = c
            nd += 1
    npar = D.shape[0]
    if npar > ND or T0.shape[1] != npar or Jp.shape[1] != npar or Jpe.shape[1] != npar:
        raise ValueError("jacobian_and_sensitivities: at most 12 parameter directions, and D, T0, Jp, Jpe for the same ones")
    lanes = min(ND, (nd + 3) // 4 * 4)
    plane = min(ND, (npar + 3) // 4 * 4)
    T = np.zeros(12 * ND)
    T2 = np.zeros(12 * ND)
    Tp = np.zeros(12 * ND)
    P = np.zeros(12 * ND)
    P2 = np.zeros(12 * ND)
    Pp = np.zeros(12 * ND)
    C = np.empty(N_CONST)
    F = np.zeros(9 * ND)
    for j in range(nd):
        T[cols[j] * ND + j] = 1.0
    for j in range(npar):
        for r in range(12):
            P[r * ND + j] = T0[r, j]
    J[:, :] = 0.0
    Je[:, :] = 0.0
    a0, a1, a2, R, b0, b1, b2, c0, c1, c2 = _initial_state(p0, R0, n0, m0)
    jp = 0
    npts = pt_idx.shape[0]
    js = 0
    nsh = sh_idx.shape[0]
    last = -1
    for k in range(h.shape[0]):
        if piece[k] != last:
            last = piece[k]
            for j in range(npar):
                for q in range(9):
                    F[q * ND + j] = D[j, last, q]
        while jp < npts and pt_idx[jp] == k:
            if pt_off[jp] == 0.0:
                pts[jp, 0], pts[jp, 1], pts[jp, 2] = a0, a1, a2
                _point_rows(J, jp, T, cols, nd, mask)
                _param_rows(Jp, jp, P, npar)
            else:
                x = _step_c(par, k, pt_off[jp], a0, a1, a2, R, b0, b1, b2, c0, c1, c2, C)
                _tangent(C, T, Tp, lanes)
                _tangent_forced(C, P, Pp, plane, F)
                pts[jp, 0], pts[jp, 1], pts[jp, 2] = x[0], x[1], x[2]
                _point_rows(J, jp, Tp, cols, nd, mask)
                _param_rows(Jp, jp, Pp, npar)
            jp += 1
        while js < nsh and sh_idx[js] == k:  # positions only; C is the full step's again below
            if sh_off[js] == 0.0:
                sh_pts[js, 0], sh_pts[js, 1], sh_pts[js, 2] = a0, a1, a2
            else:
                x = _step_c(par, k, sh_off[js], a0, a1, a2, R, b0, b1, b2, c0, c1, c2, C)
                sh_pts[js, 0], sh_pts[js, 1], sh_pts[js, 2] = x[0], x[1], x[2]
            js += 1
        a0, a1, a2, R, b0, b1, b2, c0, c1, c2 = _step_c(par, k, h[k], a0, a1, a2, R, b0, b1, b2, c0, c1, c2, C)
        _tangent(C, T, T2, lanes)
        _tangent_forced(C, P, P2, plane, F)
        T, T2 = T2, T
        P, P2 = P2, P
    while jp < npts:
        pts[jp, 0], pts[jp, 1], pts[jp, 2] = a0, a1, a2
        _point_rows(J, jp, T, cols, nd, mask)
        _param_rows(Jp, jp, P, npar)
        jp += 1
    _store_end(a0, a1, a2, R, pe, Re)
    for c in range(3):
        if mask[c]:
            Je[c, c] = 1.0
    for j in range(nd):
        for r in range(6):
            Je[r, cols[j]] = T[r * ND + j]
    for j in range(npar):
        for r in range(6):
            Jpe[r, j] = P[r * ND + j]
