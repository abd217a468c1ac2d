"""Robot-world / hand-eye calibration: solve A_i X = Y B_i for X and Y (pure: arrays in, arrays out).

Per arm and pose i (4x4 homogeneous transforms, R maps local to the frame on the left, metres):

- A_i = O_T_F: the flange F in the arm's base O, read from the robot;
- B_i = M_T_B: the gripper's rigid body B in the mocap frame M, read from Motive;
- X = F_T_B: where the rigid body sits on the flange (unknown);
- Y = O_T_M: the mocap frame in the arm's base (unknown).

Both chains reach the same rigid body: O_T_F F_T_B = O_T_M M_T_B, i.e. A_i X = Y B_i.

Method: the rotation part R_Ai R_X = R_Y R_Bi is linear in (vec R_X, vec R_Y) (column-major vec:
(I kron R_Ai) vec R_X - (R_Bi^T kron I) vec R_Y = 0); its least-squares null vector, scaled and projected
on SO(3), starts the translations' linear least squares R_Ai t_X - t_Y = R_Y t_Bi - t_Ai. Gauss-Newton
(scipy's Levenberg-Marquardt) then minimises, over both transforms, the per-pose residuals of
E_i = (A_i X)^-1 (Y B_i): the translation of E_i [m] and its rotation angle [rad] times ``length_scale_m``.

Identifiability (Zhuang, Roth, Sudhakar 1994): the flange must rotate about at least two non-parallel
axes; with rotations about one axis only, X's translation along that axis and Y's are not determined.
:func:`solve_ax_yb` refuses such pose sets (and too few poses) with one line before solving.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from dloctl.errors import ConfigError
from dloctl.rod.so3 import exp_so3, log_so3

__all__ = ["HandEyeResult", "solve_ax_yb", "residuals", "check_poses", "project_so3", "inverse", "transform"]


@dataclass(frozen=True)
class HandEyeResult:
    """X = F_T_B and Y = O_T_M (4x4) and the per-pose residuals of E_i = (A_i X)^-1 Y B_i:
    ``translation_m`` (n,) |t(E_i)| [m] and ``rotation_rad`` (n,) the angle of R(E_i) [rad]."""

    X: np.ndarray
    Y: np.ndarray
    translation_m: np.ndarray
    rotation_rad: np.ndarray
    rotation_spread_rad: np.ndarray  # singular values of the flange's relative rotation vectors [rad]


def transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 from a rotation (3, 3) and a translation (3,)."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform."""
    R = T[:3, :3]
    return transform(R.T, -R.T @ T[:3, 3])


def project_so3(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to M in the Frobenius norm (SVD; det +1)."""
    U, _, Vt = np.linalg.svd(M)
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)) or 1.0)])
    return U @ D @ Vt


def _stack(A: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(A, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or not np.all(np.isfinite(T)):
        raise ConfigError(f"calibration: {name} must be finite (n, 4, 4) transforms, got shape {T.shape}")
    R = T[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(initial=0.0)
    if err > 1e-6 or np.any(np.abs(np.linalg.det(R) - 1.0) > 1e-6):
        raise ConfigError(f"calibration: {name} holds a rotation that is not proper (|R^T R - I| = {err:.2g}); the poses are corrupt")
    return T


def check_poses(A: np.ndarray, B: np.ndarray, min_poses: int = 4, min_rotation_rad: float = math.radians(5.0)) -> np.ndarray:
    """Refuse pose sets that cannot determine X and Y (ConfigError, one line); returns the singular
    values (3,) [rad] of the flange's rotation vectors relative to its mean-ish first pose, i.e. how
    far the poses turn about their three principal axes."""
    A, B = _stack(A, "the flange poses"), _stack(B, "the rigid-body poses")
    if len(A) != len(B):
        raise ConfigError(f"calibration: {len(A)} flange poses but {len(B)} rigid-body poses; one of each per pose")
    if len(A) < min_poses:
        raise ConfigError(f"calibration: {len(A)} poses; at least {min_poses} are needed (3 is the minimum for AX = YB, more average the noise)")
    rel = np.array([log_so3(A[i, :3, :3] @ A[0, :3, :3].T) for i in range(1, len(A))])
    spread = np.linalg.svd(rel, compute_uv=False) / math.sqrt(max(1, len(rel)))
    spread = np.pad(spread, (0, 3 - len(spread)))
    if spread[1] < min_rotation_rad:
        raise ConfigError(f"calibration: degenerate motion: the flange turns about one axis only (second principal rotation "
                          f"{math.degrees(spread[1]):.2f} deg < {math.degrees(min_rotation_rad):.1f} deg); add poses turned about another axis")
    return spread


def _linear(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    I3 = np.eye(3)
    rows = [np.hstack([np.kron(I3, a[:3, :3]), -np.kron(b[:3, :3].T, I3)]) for a, b in zip(A, B, strict=True)]
    _, _, Vt = np.linalg.svd(np.vstack(rows))
    v = Vt[-1]
    Rx, Ry = v[:9].reshape(3, 3, order="F"), v[9:].reshape(3, 3, order="F")
    d = np.linalg.det(Rx)
    scale = math.copysign(abs(d) ** (1.0 / 3.0), d)  # vec(R_X) is the null vector times 1/scale
    Rx, Ry = project_so3(Rx / scale), project_so3(Ry / scale)
    M = np.vstack([np.hstack([a[:3, :3], -I3]) for a in A])
    rhs = np.concatenate([Ry @ b[:3, 3] - a[:3, 3] for a, b in zip(A, B, strict=True)])
    t = np.linalg.lstsq(M, rhs, rcond=None)[0]
    return transform(Rx, t[:3]), transform(Ry, t[3:])


def residuals(A: np.ndarray, B: np.ndarray, X: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pose: (|t(E_i)| [m], angle of R(E_i) [rad]) with E_i = (A_i X)^-1 Y B_i."""
    tr, rot = [], []
    for a, b in zip(A, B, strict=True):
        E = inverse(a @ X) @ Y @ b
        tr.append(float(np.linalg.norm(E[:3, 3])))
        rot.append(float(np.linalg.norm(log_so3(E[:3, :3]))))
    return np.array(tr), np.array(rot)


def _perturbed(T: np.ndarray, d: np.ndarray) -> np.ndarray:
    return transform(exp_so3(d[3:]) @ T[:3, :3], T[:3, 3] + d[:3])


def solve_ax_yb(A: np.ndarray, B: np.ndarray, length_scale_m: float = 0.1, min_poses: int = 4,
                min_rotation_rad: float = math.radians(5.0)) -> HandEyeResult:
    """X = F_T_B and Y = O_T_M from n pose pairs A = O_T_F (n, 4, 4) and B = M_T_B (n, 4, 4) (module doc).
    ``length_scale_m`` weighs rotation residuals against translations (1 rad counts as that many metres:
    a rigid body ~0.1 m across). Raises ConfigError for too few poses or degenerate motion."""
    spread = check_poses(A, B, min_poses, min_rotation_rad)
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    X0, Y0 = _linear(A, B)

    def fun(z: np.ndarray) -> np.ndarray:
        X, Y = _perturbed(X0, z[:6]), _perturbed(Y0, z[6:])
        out = np.empty((len(A), 6))
        for i, (a, b) in enumerate(zip(A, B, strict=True)):
            L, Rr = a @ X, Y @ b
            out[i, :3] = Rr[:3, 3] - L[:3, 3]
            out[i, 3:] = length_scale_m * log_so3(Rr[:3, :3] @ L[:3, :3].T)
        return out.ravel()

    sol = least_squares(fun, np.zeros(12), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    X, Y = _perturbed(X0, sol.x[:6]), _perturbed(Y0, sol.x[6:])
    X[:3, :3], Y[:3, :3] = project_so3(X[:3, :3]), project_so3(Y[:3, :3])
    tr, rot = residuals(A, B, X, Y)
    return HandEyeResult(X, Y, tr, rot, spread)
