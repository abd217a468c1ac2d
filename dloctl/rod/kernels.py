"""Compiled kernels of the static Cosserat IVP (paper eq. 1), Munthe-Kaas RK4 on SO(3) x R^9.

State at arclength s: p (3,) world position [m], R (3, 3) local-to-world rotation, n (3,) internal force
[N] and m (3,) internal moment [N m], both in the world frame. With v = Kse^-1 R^T n + v* and
u = Kbt^-1 R^T m + u* (local frame):  p' = R v,  R' = R hat(u),  n' = -f,  m' = -p' x n - l.

R is advanced as R0 exp(hat(Omega)) with Omega from the RKMK4 stages (dexp^-1 truncated after the
double commutator, enough for order 4), so it stays a rotation to round-off; p, n, m use the classical
RK4 weights on the same stages.

Every kernel takes ``h`` (N,) step lengths and ``par`` (N, 18), the packed per-step properties of
:attr:`dloctl.rod.model.RodGrid.packed`: [Kse^-1 (3), Kbt^-1 (3), v* (3), u* (3), f (3), l (3)].
The step works on scalars and tuples only: no array views or allocations in the inner loop (views
cost ~10 ns each and made the first version 60 % slower).
"""

from __future__ import annotations

import math

from numba import njit

__all__ = ["integrate_nodes", "integrate_end", "integrate_points", "step_arrays"]


@njit(cache=True, inline="always")
def _exp(w0, w1, w2):
    th2 = w0 * w0 + w1 * w1 + w2 * w2
    if th2 < 1e-12:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        th = math.sqrt(th2)
        a = math.sin(th) / th
        b = (1.0 - math.cos(th)) / th2
    return (
        1.0 - b * (w1 * w1 + w2 * w2), -a * w2 + b * w0 * w1, a * w1 + b * w0 * w2,
        a * w2 + b * w0 * w1, 1.0 - b * (w0 * w0 + w2 * w2), -a * w0 + b * w1 * w2,
        -a * w1 + b * w0 * w2, a * w0 + b * w1 * w2, 1.0 - b * (w0 * w0 + w1 * w1),
    )


@njit(cache=True, inline="always")
def _mul(A, B):
    return (
        A[0] * B[0] + A[1] * B[3] + A[2] * B[6], A[0] * B[1] + A[1] * B[4] + A[2] * B[7],
        A[0] * B[2] + A[1] * B[5] + A[2] * B[8],
        A[3] * B[0] + A[4] * B[3] + A[5] * B[6], A[3] * B[1] + A[4] * B[4] + A[5] * B[7],
        A[3] * B[2] + A[4] * B[5] + A[5] * B[8],
        A[6] * B[0] + A[7] * B[3] + A[8] * B[6], A[6] * B[1] + A[7] * B[4] + A[8] * B[7],
        A[6] * B[2] + A[7] * B[5] + A[8] * B[8],
    )


@njit(cache=True, inline="always")
def _rhs(R, n0, n1, n2, m0, m1, m2, par, k):
    """(p', u, m') for rotation R (row-major 9-tuple); n' = -f is constant within a step."""
    tn0 = R[0] * n0 + R[3] * n1 + R[6] * n2
    tn1 = R[1] * n0 + R[4] * n1 + R[7] * n2
    tn2 = R[2] * n0 + R[5] * n1 + R[8] * n2
    tm0 = R[0] * m0 + R[3] * m1 + R[6] * m2
    tm1 = R[1] * m0 + R[4] * m1 + R[7] * m2
    tm2 = R[2] * m0 + R[5] * m1 + R[8] * m2
    v0 = par[k, 0] * tn0 + par[k, 6]
    v1 = par[k, 1] * tn1 + par[k, 7]
    v2 = par[k, 2] * tn2 + par[k, 8]
    u0 = par[k, 3] * tm0 + par[k, 9]
    u1 = par[k, 4] * tm1 + par[k, 10]
    u2 = par[k, 5] * tm2 + par[k, 11]
    d0 = R[0] * v0 + R[1] * v1 + R[2] * v2
    d1 = R[3] * v0 + R[4] * v1 + R[5] * v2
    d2 = R[6] * v0 + R[7] * v1 + R[8] * v2
    q0 = -(d1 * n2 - d2 * n1) - par[k, 15]
    q1 = -(d2 * n0 - d0 * n2) - par[k, 16]
    q2 = -(d0 * n1 - d1 * n0) - par[k, 17]
    return d0, d1, d2, u0, u1, u2, q0, q1, q2


@njit(cache=True, inline="always")
def _dexpinv(o0, o1, o2, u0, u1, u2, h):
    # h * (u + 1/2 om x u + 1/12 om x (om x u)): right-trivialised dexp^-1_{-om}
    c0 = o1 * u2 - o2 * u1
    c1 = o2 * u0 - o0 * u2
    c2 = o0 * u1 - o1 * u0
    e0 = o1 * c2 - o2 * c1
    e1 = o2 * c0 - o0 * c2
    e2 = o0 * c1 - o1 * c0
    return h * (u0 + 0.5 * c0 + e0 / 12.0), h * (u1 + 0.5 * c1 + e1 / 12.0), h * (u2 + 0.5 * c2 + e2 / 12.0)


@njit(cache=True, inline="always")
def _step(par, k, h, p0, p1, p2, R, n0, n1, n2, m0, m1, m2):
    """One RKMK4 step of length h from the state; returns (p0, p1, p2, R, n0, n1, n2, m0, m1, m2)."""
    f0 = par[k, 12]
    f1 = par[k, 13]
    f2 = par[k, 14]
    # n' = -f is constant on the step, so n at the stages is exact: n(c h) = n - c h f.
    a0, a1, a2, u0, u1, u2, b0, b1, b2 = _rhs(R, n0, n1, n2, m0, m1, m2, par, k)
    K10, K11, K12 = h * u0, h * u1, h * u2
    c = 0.5 * h
    o0, o1, o2 = 0.5 * K10, 0.5 * K11, 0.5 * K12
    Rs = _mul(R, _exp(o0, o1, o2))
    d0, d1, d2, u0, u1, u2, e0, e1, e2 = _rhs(
        Rs, n0 - c * f0, n1 - c * f1, n2 - c * f2, m0 + c * b0, m1 + c * b1, m2 + c * b2, par, k
    )
    K20, K21, K22 = _dexpinv(o0, o1, o2, u0, u1, u2, h)
    o0, o1, o2 = 0.5 * K20, 0.5 * K21, 0.5 * K22
    Rs = _mul(R, _exp(o0, o1, o2))
    g0, g1, g2, u0, u1, u2, q0, q1, q2 = _rhs(
        Rs, n0 - c * f0, n1 - c * f1, n2 - c * f2, m0 + c * e0, m1 + c * e1, m2 + c * e2, par, k
    )
    K30, K31, K32 = _dexpinv(o0, o1, o2, u0, u1, u2, h)
    o0, o1, o2 = K30, K31, K32
    Rs = _mul(R, _exp(o0, o1, o2))
    r0, r1, r2, u0, u1, u2, t0, t1, t2 = _rhs(
        Rs, n0 - h * f0, n1 - h * f1, n2 - h * f2, m0 + h * q0, m1 + h * q1, m2 + h * q2, par, k
    )
    K40, K41, K42 = _dexpinv(o0, o1, o2, u0, u1, u2, h)
    s6 = h / 6.0
    Rn = _mul(
        R,
        _exp(
            (K10 + 2.0 * K20 + 2.0 * K30 + K40) / 6.0,
            (K11 + 2.0 * K21 + 2.0 * K31 + K41) / 6.0,
            (K12 + 2.0 * K22 + 2.0 * K32 + K42) / 6.0,
        ),
    )
    return (
        p0 + s6 * (a0 + 2.0 * d0 + 2.0 * g0 + r0),
        p1 + s6 * (a1 + 2.0 * d1 + 2.0 * g1 + r1),
        p2 + s6 * (a2 + 2.0 * d2 + 2.0 * g2 + r2),
        Rn,
        n0 - h * f0,
        n1 - h * f1,
        n2 - h * f2,
        m0 + s6 * (b0 + 2.0 * e0 + 2.0 * q0 + t0),
        m1 + s6 * (b1 + 2.0 * e1 + 2.0 * q1 + t1),
        m2 + s6 * (b2 + 2.0 * e2 + 2.0 * q2 + t2),
    )


@njit(cache=True, inline="always")
def _tup9(R):
    return (R[0, 0], R[0, 1], R[0, 2], R[1, 0], R[1, 1], R[1, 2], R[2, 0], R[2, 1], R[2, 2])


@njit(cache=True)
def step_arrays(p, R, n, m, h, par, k, po, Ro, no, mo):
    """One step of length h with the properties of grid step k, array in, array out."""
    x = _step(par, k, h, p[0], p[1], p[2], _tup9(R), n[0], n[1], n[2], m[0], m[1], m[2])
    po[0], po[1], po[2] = x[0], x[1], x[2]
    Rn = x[3]
    for i in range(3):
        for j in range(3):
            Ro[i, j] = Rn[3 * i + j]
    no[0], no[1], no[2] = x[4], x[5], x[6]
    mo[0], mo[1], mo[2] = x[7], x[8], x[9]


@njit(cache=True)
def integrate_nodes(p0, R0, n0, m0, h, par, P, RR, NN, MM):
    """Integrate over the whole grid, writing every node: P, NN, MM (N+1, 3), RR (N+1, 3, 3)."""
    a0, a1, a2 = p0[0], p0[1], p0[2]
    R = _tup9(R0)
    b0, b1, b2 = n0[0], n0[1], n0[2]
    c0, c1, c2 = m0[0], m0[1], m0[2]
    for k in range(h.shape[0] + 1):
        P[k, 0], P[k, 1], P[k, 2] = a0, a1, a2
        NN[k, 0], NN[k, 1], NN[k, 2] = b0, b1, b2
        MM[k, 0], MM[k, 1], MM[k, 2] = c0, c1, c2
        for i in range(3):
            for j in range(3):
                RR[k, i, j] = R[3 * i + j]
        if k < h.shape[0]:
            a0, a1, a2, R, b0, b1, b2, c0, c1, c2 = _step(par, k, h[k], a0, a1, a2, R, b0, b1, b2, c0, c1, c2)


@njit(cache=True)
def integrate_end(p0, R0, n0, m0, h, par, pe, Re, ne, me):
    """Integrate over the whole grid keeping only the end state (pe, Re, ne, me)."""
    a0, a1, a2 = p0[0], p0[1], p0[2]
    R = _tup9(R0)
    b0, b1, b2 = n0[0], n0[1], n0[2]
    c0, c1, c2 = m0[0], m0[1], m0[2]
    for k in range(h.shape[0]):
        a0, a1, a2, R, b0, b1, b2, c0, c1, c2 = _step(par, k, h[k], a0, a1, a2, R, b0, b1, b2, c0, c1, c2)
    pe[0], pe[1], pe[2] = a0, a1, a2
    ne[0], ne[1], ne[2] = b0, b1, b2
    me[0], me[1], me[2] = c0, c1, c2
    for i in range(3):
        for j in range(3):
            Re[i, j] = R[3 * i + j]


@njit(cache=True)
def integrate_points(p0, R0, n0, m0, h, par, pt_idx, pt_off, out_pts, pe, Re):
    """Integrate once; positions at arbitrary arclengths and the end pose.

    ``pt_idx`` (k,) step index and ``pt_off`` (k,) offset [m] into that step of each point (sorted by
    arclength); ``out_pts`` (k, 3) receives the positions; ``pe`` (3,), ``Re`` (3, 3) the end pose.
    A point inside a step is reached by one partial RKMK4 step from the node before it.
    """
    a0, a1, a2 = p0[0], p0[1], p0[2]
    R = _tup9(R0)
    b0, b1, b2 = n0[0], n0[1], n0[2]
    c0, c1, c2 = m0[0], m0[1], m0[2]
    j = 0
    npts = pt_idx.shape[0]
    for k in range(h.shape[0]):
        while j < npts and pt_idx[j] == k:
            if pt_off[j] == 0.0:
                out_pts[j, 0], out_pts[j, 1], out_pts[j, 2] = a0, a1, a2
            else:
                x = _step(par, k, pt_off[j], a0, a1, a2, R, b0, b1, b2, c0, c1, c2)
                out_pts[j, 0], out_pts[j, 1], out_pts[j, 2] = x[0], x[1], x[2]
            j += 1
        a0, a1, a2, R, b0, b1, b2, c0, c1, c2 = _step(par, k, h[k], a0, a1, a2, R, b0, b1, b2, c0, c1, c2)
    while j < npts:
        out_pts[j, 0], out_pts[j, 1], out_pts[j, 2] = a0, a1, a2
        j += 1
    pe[0], pe[1], pe[2] = a0, a1, a2
    for i in range(3):
        for jj in range(3):
            Re[i, jj] = R[3 * i + jj]
