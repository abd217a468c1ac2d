"""Finite-difference deformation Jacobian J_d = ∂p_c/∂Γ0 (paper section IV-A), compiled.

Γ0 is perturbed component by component — p0 (3) [m], a world-frame rotation vector on R0 (3) [rad],
n0 (3) [N], m0 (3) [N m] — and the IVP re-integrated; all perturbed IVPs run in one compiled call.
The p0 columns need no IVP: p never enters the right-hand side (f and l are world-frame loads), so
moving p0 translates the whole rod and ∂p(s)/∂p0 = I, ∂θ(s)/∂p0 = 0 exactly, also for the discrete
integrator (3 of the 13 forward / 25 central IVPs saved).
Perturbation sizes are a relative step times the characteristic scales (L, 1 rad, EI/L^2, EI/L), so the
same step suits a rubber band and a steel cable.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from dloctl.rod import kernels
from dloctl.rod.so3 import exp_into

__all__ = ["fd_jacobian", "characteristic_scales"]


def characteristic_scales(length: float, bending_stiffness: float) -> np.ndarray:
    """(12,) column scales of J_d: L [m] (p0), 1 [rad] (θ0), EI/L^2 [N] (n0), EI/L [N m] (m0)."""
    L = float(length)
    ei = float(bending_stiffness)
    return np.array([L] * 3 + [1.0] * 3 + [ei / L**2] * 3 + [ei / L] * 3)


@njit(cache=True)
def _perturbed(p0, R0, n0, m0, j, d, pp, Rp, np_, mp):
    E = np.empty((3, 3))
    for i in range(3):
        pp[i] = p0[i]
        np_[i] = n0[i]
        mp[i] = m0[i]
        for k in range(3):
            Rp[i, k] = R0[i, k]
    if j < 3:
        pp[j] += d
    elif j < 6:
        w = np.zeros(3)
        w[j - 3] = d
        exp_into(w[0], w[1], w[2], E)
        for i in range(3):
            for k in range(3):
                Rp[i, k] = E[i, 0] * R0[0, k] + E[i, 1] * R0[1, k] + E[i, 2] * R0[2, k]
    elif j < 9:
        np_[j - 6] += d
    else:
        mp[j - 9] += d


@njit(cache=True)
def _end_column(pa, Ra, pb, Rb, d, Je, j):
    # position difference and the small-angle vee of Ra Rb^T (world-frame increment), over d
    for i in range(3):
        Je[i, j] = (pa[i] - pb[i]) / d
    m = np.empty((3, 3))
    for i in range(3):
        for q in range(3):
            m[i, q] = Ra[i, 0] * Rb[q, 0] + Ra[i, 1] * Rb[q, 1] + Ra[i, 2] * Rb[q, 2]
    Je[3, j] = 0.5 * (m[2, 1] - m[1, 2]) / d
    Je[4, j] = 0.5 * (m[0, 2] - m[2, 0]) / d
    Je[5, j] = 0.5 * (m[1, 0] - m[0, 1]) / d


@njit(cache=True)
def fd_jacobian(p0, R0, n0, m0, h, par, pt_idx, pt_off, steps, mask, central, J, Je, pts, pe, Re):
    """Fill J (3k, 12) with ∂p_c/∂Γ0 (zero columns where ``mask`` is False), Je (6, 12) with the
    derivative of the s = L pose (position, then world-frame rotation vector), pts (k, 3) and the end
    pose (pe, Re) at Γ0. ``steps`` (12,) are the perturbation sizes; ``central`` selects central
    differences (2 IVPs per column) over forward ones (1 per column plus the base)."""
    k = pt_idx.shape[0]
    kernels.integrate_points(p0, R0, n0, m0, h, par, pt_idx, pt_off, pts, pe, Re)
    plus = np.empty((k, 3))
    minus = np.empty((k, 3))
    pp = np.empty(3)
    np_ = np.empty(3)
    mp = np.empty(3)
    Rp = np.empty((3, 3))
    pe2 = np.empty(3)
    Re2 = np.empty((3, 3))
    pe3 = np.empty(3)
    Re3 = np.empty((3, 3))
    for j in range(12):
        if not mask[j]:
            for r in range(3 * k):
                J[r, j] = 0.0
            for r in range(6):
                Je[r, j] = 0.0
            continue
        if j < 3:  # a translation of the whole rod (module docstring)
            for r in range(3 * k):
                J[r, j] = 1.0 if r % 3 == j else 0.0
            for r in range(6):
                Je[r, j] = 1.0 if r == j else 0.0
            continue
        d = steps[j]
        _perturbed(p0, R0, n0, m0, j, d, pp, Rp, np_, mp)
        kernels.integrate_points(pp, Rp, np_, mp, h, par, pt_idx, pt_off, plus, pe2, Re2)
        if central:
            _perturbed(p0, R0, n0, m0, j, -d, pp, Rp, np_, mp)
            kernels.integrate_points(pp, Rp, np_, mp, h, par, pt_idx, pt_off, minus, pe3, Re3)
            for a in range(k):
                for b in range(3):
                    J[3 * a + b, j] = (plus[a, b] - minus[a, b]) / (2.0 * d)
            _end_column(pe2, Re2, pe3, Re3, 2.0 * d, Je, j)
        else:
            for a in range(k):
                for b in range(3):
                    J[3 * a + b, j] = (plus[a, b] - pts[a, b]) / d
            _end_column(pe2, Re2, pe, Re, d, Je, j)
