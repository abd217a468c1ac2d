"""Damped pseudo-inverse and the stability monitor's singular values (paper section IV-D)."""

from __future__ import annotations

import numpy as np

__all__ = ["damped_pinv", "force_moment_sigmas"]


def damped_pinv(A: np.ndarray, damping: float) -> tuple[np.ndarray, np.ndarray]:
    """Damped pseudo-inverse A^† = V diag(σ / (σ² + ε_d²)) U^T of ``A`` (m, k), and its singular values.

    With ε_d = 0 this is the Moore–Penrose inverse (singular values below 1e-12 σ_max are dropped).
    """
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    if damping > 0.0:
        w = s / (s * s + damping * damping)
    else:
        w = np.where(s > 1e-12 * (s[0] if s.size else 1.0), 1.0 / np.where(s > 0, s, 1.0), 0.0)
    return (Vt.T * w) @ U.T, s


def force_moment_sigmas(J_scaled: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Singular values of the force/moment block J_d(:, 6:12) (scaled columns, masked ones dropped):
    the paper's effective rigidity. Dimensionless: control-point motion / L per characteristic load."""
    cols = [c for c in range(6, 12) if mask[c]]
    if not cols:
        return np.zeros(0)
    return np.linalg.svd(J_scaled[:, cols], compute_uv=False)
