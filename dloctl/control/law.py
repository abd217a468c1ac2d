"""The control law (paper eqs. 2 and 3), pure functions.

Γ0,k+1 = Γ̂0,k + K J^† ε with the damped pseudo-inverse of the column-scaled Jacobian; then each
grasped end is driven by v_t = -K_t e_t, v_a = -K_a e_a with e_t = p - p* and e_a = log(R R*^T)
(world-frame rotation error), saturated at the speed limits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dloctl.contracts import JacobianResult, Pose
from dloctl.control.linalg import damped_pinv, force_moment_sigmas
from dloctl.rod.so3 import log_so3

__all__ = ["LawStep", "shape_step", "pose_twist", "saturate"]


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


def shape_step(jac: JacobianResult, error: np.ndarray, gain: float, damping: float) -> LawStep:
    """ΔΓ0 = K J^† ε; ``error`` (3 n_c,) = p_obj - p_c [m]. Works on J scaled by columns (and by 1/L on
    rows) so the damping ε_d is dimensionless and one gain serves every object."""
    L = jac.scale[0]
    cols = np.flatnonzero(jac.mask)
    Js = jac.J[:, cols] * (jac.scale[cols] / L)
    pinv_s, _ = damped_pinv(Js, damping)
    gain_pinv = np.zeros((12, jac.J.shape[0]))
    gain_pinv[cols] = gain * (jac.scale[cols, None] * pinv_s) / L
    sig = force_moment_sigmas(jac.J * (jac.scale / L), jac.mask)
    return LawStep(gain_pinv @ error, gain_pinv, sig)


def saturate(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= limit or n == 0.0 else v * (limit / n)


def pose_twist(current: Pose, target: Pose, k_t: float, k_a: float, v_max: float, w_max: float) -> np.ndarray:
    """(6,) twist (v, ω) driving ``current`` to ``target``, eq. (3), saturated."""
    e_t = current.p - target.p
    e_a = log_so3(current.R @ target.R.T)
    return np.concatenate([saturate(-k_t * e_t, v_max), saturate(-k_a * e_a, w_max)])
