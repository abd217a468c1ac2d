"""Damped pseudo-inverse and the stability monitor's singular values (paper section IV-D).

The matrices are small (3 n_c x 12 at most), where LAPACK's SVD costs ~20 us of fixed overhead; the
per-cycle path (:func:`damped_pinv_into`, :func:`singular_values_into`) is compiled instead:

- with damping ε_d > 0, A^† = (A^T A + ε_d² I)^-1 A^T (or A^T (A A^T + ε_d² I)^-1 when A is wide),
  identical to the SVD form V diag(σ / (σ² + ε_d²)) U^T, by Cholesky. Its relative error is about
  n eps cond(A^T A + ε_d² I) <= n eps (1 + ||A||_F² / ε_d²); the kernel refuses (returns False) when that
  bound exceeds 1e8 — error ~1e-7, the size of a forward-difference Jacobian's own error — and the caller
  falls back to the SVD, as it does for ε_d = 0 (Moore–Penrose needs the rank decision of the SVD);
- singular values by one-sided (Hestenes) Jacobi, which gets every σ to a few eps relative to itself
  (Demmel & Veselić 1992), at least as accurate as LAPACK's bidiagonal QR for the small ones.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "damped_pinv", "force_moment_sigmas", "damped_pinv_into", "singular_values_into", "smallest_singular_pair", "normal_solve_into",
    "CHOLESKY_COND_LIMIT",
]

CHOLESKY_COND_LIMIT = 1e8  # bound on cond(A^T A + ε_d² I) up to which the Cholesky form is used
_JACOBI_SWEEPS = 60  # one-sided Jacobi converges quadratically; 6-10 sweeps for n <= 12 in practice


def damped_pinv(A: np.ndarray, damping: float) -> tuple[np.ndarray, np.ndarray]:
    """Damped pseudo-inverse A^† = V diag(σ / (σ² + ε_d²)) U^T of ``A`` (m, k), and its singular values,
    by SVD. With ε_d = 0 this is the Moore–Penrose inverse (singular values below 1e-12 σ_max are dropped).
    """
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    keep = s > 1e-12 * (s[0] if s.size else 1.0)
    undamped = np.where(keep, 1.0 / np.where(s > 0, s, 1.0), 0.0)
    w = s / (s * s + damping * damping) if damping > 0.0 else undamped
    return (Vt.T * w) @ U.T, s


def force_moment_sigmas(J_scaled: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Singular values (descending) of the force/moment block J_d(:, 6:12) (scaled columns, masked ones
    dropped): the paper's effective rigidity. Dimensionless: control-point motion / L per
    characteristic load."""
    cols = [c for c in range(6, 12) if mask[c]]
    if not cols:
        return np.zeros(0)
    B = np.ascontiguousarray(J_scaled[:, cols], dtype=float)
    out = np.empty(len(cols))
    singular_values_into(B, out)
    return out


@njit(cache=True)
def _jacobi_sweeps(B: np.ndarray, V: np.ndarray) -> None:
    """One-sided (Hestenes) Jacobi on ``B`` (m, n) in place until its columns are mutually orthogonal (B
    becomes B V); the rotations also applied to ``V`` (n, n) when it is not empty ((0, 0): none kept)."""
    m, n = B.shape
    keep = V.shape[0] > 0
    tol = m * 2.220446049250313e-16
    for _ in range(_JACOBI_SWEEPS):
        rotated = False
        for i in range(n - 1):
            for j in range(i + 1, n):
                a = 0.0
                b = 0.0
                c = 0.0
                for r in range(m):
                    a += B[r, i] * B[r, i]
                    b += B[r, j] * B[r, j]
                    c += B[r, i] * B[r, j]
                if not abs(c) > tol * math.sqrt(a * b):  # (also NaN: nothing to rotate by)
                    continue
                rotated = True
                zeta = (b - a) / (2.0 * c)
                t = (1.0 if zeta >= 0.0 else -1.0) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                cs = 1.0 / math.sqrt(1.0 + t * t)
                sn = cs * t
                for r in range(m):
                    x = B[r, i]
                    y = B[r, j]
                    B[r, i] = cs * x - sn * y
                    B[r, j] = sn * x + cs * y
                if keep:
                    for r in range(n):
                        x = V[r, i]
                        y = V[r, j]
                        V[r, i] = cs * x - sn * y
                        V[r, j] = sn * x + cs * y
        if not rotated:
            break


@njit(cache=True, inline="always")
def _column_norm(B: np.ndarray, j: int) -> float:
    s = 0.0
    for r in range(B.shape[0]):
        s += B[r, j] * B[r, j]
    return math.sqrt(s)


@njit(cache=True)
def singular_values_into(B: np.ndarray, out: np.ndarray) -> None:
    """Singular values of ``B`` (m, n), descending, into ``out`` (n,) (one-sided Jacobi; B is overwritten
    by B V, its columns ending mutually orthogonal)."""
    _jacobi_sweeps(B, np.empty((0, 0)))
    for j in range(B.shape[1]):
        out[j] = _column_norm(B, j)
    out[:] = np.sort(out)[::-1]


@njit(cache=True)
def smallest_singular_pair(A: np.ndarray, u: np.ndarray, v: np.ndarray) -> float:
    """σ_min of ``A`` (m, n), m >= n, and its singular vectors into ``u`` (m,) and ``v`` (n,), A v = σ u (the
    one-sided Jacobi of :func:`singular_values_into`, on a copy, accumulating V; u = 0 when σ = 0). A
    non-finite ``A`` gives NaN."""
    m, n = A.shape
    B = A.copy()
    V = np.eye(n)
    _jacobi_sweeps(B, V)
    best, sig = 0, math.inf
    for j in range(n):
        s = _column_norm(B, j)
        if not math.isfinite(s):
            u[:] = math.nan
            v[:] = math.nan
            return math.nan
        if s < sig:
            best, sig = j, s
    for r in range(n):
        v[r] = V[r, best]
    for r in range(m):
        u[r] = B[r, best] / sig if sig > 0.0 else 0.0
    return sig


@njit(cache=True)
def _cholesky(G: np.ndarray) -> bool:
    """In-place lower Cholesky factor of the SPD ``G`` (n, n); False if a pivot is not positive."""
    n = G.shape[0]
    for j in range(n):
        d = G[j, j]
        for q in range(j):
            d -= G[j, q] * G[j, q]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        G[j, j] = d
        for i in range(j + 1, n):
            s = G[i, j]
            for q in range(j):
                s -= G[i, q] * G[j, q]
            G[i, j] = s / d
    return True


@njit(cache=True)
def _cholesky_solve(Lc: np.ndarray, X: np.ndarray) -> None:
    """X <- (Lc Lc^T)^-1 X for X (n, r), Lc lower triangular (n, n)."""
    n, r = X.shape
    for c in range(r):
        for i in range(n):
            s = X[i, c]
            for q in range(i):
                s -= Lc[i, q] * X[q, c]
            X[i, c] = s / Lc[i, i]
        for i in range(n - 1, -1, -1):
            s = X[i, c]
            for q in range(i + 1, n):
                s -= Lc[q, i] * X[q, c]
            X[i, c] = s / Lc[i, i]


@njit(cache=True)
def _gram_lower(A: np.ndarray, G: np.ndarray) -> None:
    """The lower triangle (diagonal included) of G (k, k) <- A^T A for A (m, k)."""
    m, k = A.shape
    for i in range(k):
        for j in range(i + 1):
            s = 0.0
            for r in range(m):
                s += A[r, i] * A[r, j]
            G[i, j] = s


@njit(cache=True)
def damped_pinv_into(A: np.ndarray, damping: float, out: np.ndarray) -> bool:
    """``out`` (k, m) <- (A^T A + ε_d² I)^-1 A^T for ``A`` (m, k), ε_d = ``damping`` > 0, by Cholesky on
    the smaller Gram matrix. Returns False, leaving ``out`` undefined, when ε_d <= 0 or the condition
    bound 1 + ||A||_F² / ε_d² exceeds CHOLESKY_COND_LIMIT (use :func:`damped_pinv` then)."""
    m, k = A.shape
    e2 = damping * damping
    frob2 = 0.0
    for i in range(m):
        for j in range(k):
            frob2 += A[i, j] * A[i, j]
    if not damping > 0.0 or 1.0 + frob2 / e2 > CHOLESKY_COND_LIMIT:
        return False
    if k <= m:
        G = np.empty((k, k))
        _gram_lower(A, G)
        for i in range(k):
            G[i, i] += e2
        if not _cholesky(G):
            return False
        for i in range(k):
            for j in range(m):
                out[i, j] = A[j, i]
        _cholesky_solve(G, out)
    else:
        H = np.empty((m, m))
        _gram_lower(A.T, H)  # A A^T: the same sums in the same order
        for i in range(m):
            H[i, i] += e2
        if not _cholesky(H):
            return False
        Y = np.empty((m, k))  # (A A^T + ε²I)^-1 A, then out = Y^T (the Gram matrix is symmetric)
        for i in range(m):
            for j in range(k):
                Y[i, j] = A[i, j]
        _cholesky_solve(H, Y)
        for i in range(k):
            for j in range(m):
                out[i, j] = Y[j, i]
    return True


@njit(cache=True)
def normal_solve_into(A: np.ndarray, r: np.ndarray, rel_damping: float, out: np.ndarray) -> bool:
    """``out`` (k,) <- (A^T A + δ I)^-1 A^T r for ``A`` (m, k), δ = ``rel_damping`` x mean diagonal of
    A^T A (a Levenberg–Marquardt step on the scaled columns), by Cholesky. False (``out`` undefined)
    when the damped Gram matrix is not numerically positive definite: solve it with LU then."""
    m, k = A.shape
    G = np.empty((k, k))
    _gram_lower(A, G)
    trace = 0.0
    for i in range(k):
        trace += G[i, i]
    d = rel_damping * trace / k
    for i in range(k):
        G[i, i] += d
    if not _cholesky(G):
        return False
    X = np.empty((k, 1))
    for i in range(k):
        s = 0.0
        for q in range(m):
            s += A[q, i] * r[q]
        X[i, 0] = s
    _cholesky_solve(G, X)
    for i in range(k):
        out[i] = X[i, 0]
    return True
