"""The object's own map from the loop's measured motion (``controller.response``; on by default).

Every cycle the loop reads where the grippers are and where the markers are. Over a sliding window of
those readings this module fits the map J_u from the grippers' motion to the markers' motion of the
object itself, whatever its structure, and the shape step takes eq. (2) with J = J_u G (G = ∂u/∂Γ0 the
model's end map: the chain rule, as the servo and ``jacobian=oracle`` do), so the law's scaling, fold
guard and trust region apply unchanged.

The fit (scaled coordinates: u positions / L, rotations / 1 rad; markers / L) is a ridge regression
towards the model's own map J_p = J_d G⁻¹ at the current estimate::

    J_u = argmin ‖Y − U Jᵀ‖² + λ ‖J − J_p‖²,   λ = σ² / τ²

with U, Y the window's gripper coordinates and markers, both centred (an intercept), σ the markers'
noise (``noise_m``) and τ² the model's map error the window itself shows: the part of the squared
residual of J_p on the window beyond the noise, per unit of excitation,
τ² = max(‖Y − U J_pᵀ‖² − (W − 1) n_y σ², 0) / (n_y ‖U‖²) (at least ``tau_min``², at most 10²). Where the model
predicts the window's motion to within the noise, λ is large and J_u is the model's map; where it does
not, the data decide along every direction the window excites, and the model's map keeps the others —
the issue's "weighted by how well each has predicted the recent motion", as the posterior mean of a
Gaussian prior centred on the model with the variance the residual shows.

The gate: where the model is right, any map learned from noisy, secant data is a little off it, and
eq. (2) is sensitive to that (the scaled J's singular values span 10⁴: a 2 % error swamps its weak
directions) — measured, stepping with the learned map on the default batteries (no structural error)
slowed the rubber band's median time to 1 mm by 21 %. So the learned map enters with the weight
w = clip((τ − ``gate``) / ``gate``, 0, 1): below ``gate`` the shape step uses the model's own Jacobian
unchanged (on the default batteries τ sits at its floor in over 90 % of the cycles), above 2 ``gate``
the learned map alone, J_p + w (J_u − J_p) between.

The window keeps the last ``window`` readings, dropping the oldest once it lies more than ``window_m``
from the current gripper pose (scaled norm × L): a secant over a long path is not a local map; at
least ``min_samples`` are kept. Rotations enter as the sum of each cycle's world-frame rotation
increment log(R_k R_{k−1}ᵀ) (one logarithm per arm and cycle; to second order the rotation vector).

Excitation (off by default: ``dither_ratio`` 0): the law moves the grippers along the one direction it
steps in, which tells nothing about the others; the ridge keeps the model's map there. Measured, the
law's own motion was enough (docs/robustness.md); optionally a dither is added to the targets: each gripper coordinate moves between random levels ±a
(a = clip(``dither_ratio`` × mean error, ``dither_min_m``, ``dither_max_m``) along the world axes,
``dither_rad_per_m`` × a about them), each move a smoothstep (no jump in the commanded velocity) slow
enough that it uses at most ``dither_share`` of the supervisor's acceleration limits through eq. (3):
the supervisor scales every arm's twist by one common factor when one of them asks for more, so a
dither that did would throttle the law's own motion. It is an offset of the targets (the increment from
last cycle's offset is added), bounded, and it passes the supervisor like every command: nothing it
adds can exceed a safety limit. Its sequence comes from ``seed`` (a trial is reproducible bit for bit).

Cost per cycle: the window enters through its running moments (Σ z and Σ z zᵀ of the readings
z = [u, y] about a reference reading, each reading added once and subtracted once when it leaves,
rebuilt from the buffer every ``window`` readings to bound round-off), so a cycle costs one logarithm
per arm, two outer-product updates and a few 12 × 12 products whatever W, the ridge solve only where
the learned map has weight; no model integration. ``benchmarks/bench_response.py`` times it in IVPs of
the same run (README, "Performance").

Frames and units: world frame, SI; u stacks per arm (s = 0 first with two arms) the gripper position
[m] and the accumulated world-frame rotation [rad]; markers [m].
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from dloctl.contracts import Pose
from dloctl.control.servo import moved
from dloctl.rod.so3 import log_so3

if TYPE_CHECKING:
    from dloctl.config import ResponseConfig  # config and control are sibling layers: the type only

__all__ = ["ResponseMap"]

TAU_MAX = 10.0  # the largest model-map error assumed (scaled, per entry; the maps' entries are of order 1)


class ResponseMap:
    """The windowed map of the module docstring for one trial with ``arms`` arms and ``n_markers``
    markers on an object of length ``length`` [m]. The shape step calls :meth:`observe` and
    :meth:`fit` each updating cycle, and :meth:`dithered` on its targets."""

    def __init__(self, config: ResponseConfig, arms: int, n_markers: int, length: float, *, dt_s: float = 0.01,
                 gains: tuple[float, float] = (20.0, 20.0), accel_limits: tuple[float, float] = (1.0, 6.0)) -> None:
        self.c = config
        self._dt = float(dt_s)
        self._k_t, self._k_r = (float(g) for g in gains)  # eq. (3)'s K_t, K_a [1/s]
        self._a_max, self._alpha_max = (float(a) for a in accel_limits)  # the supervisor's [m/s^2, rad/s^2]
        self.arms, self.n_y, self.length = arms, 3 * n_markers, float(length)
        self.n_u = 6 * arms
        self.su = np.tile(np.array([self.length] * 3 + [1.0] * 3), arms)  # u's scales [m, rad]
        cap = int(config.window)
        self._Z = np.empty((cap, self.n_u + self.n_y))  # the window's ring buffer: a reading z = [u, y] per row
        self._U = self._Z[:, :self.n_u]  # its gripper coordinates (a view)
        self._first, self._n = 0, 0
        # the window's running moments about a reference reading z_ref [physical units]: Σ dz and Σ dz dzᵀ
        # (dz = z − z_ref; its blocks Σ du duᵀ, Σ du dyᵀ, Σ dy dyᵀ), rebuilt from the buffer every ``window`` readings
        self._ref = np.zeros(self.n_u + self.n_y)
        self._s = np.zeros(self.n_u + self.n_y)
        self._ss = np.zeros((self.n_u + self.n_y,) * 2)
        self._since_rebuild = 0
        inv_u = 1.0 / self.su
        self._eye = np.eye(self.n_u)
        self._scale_uu, self._scale_uy = inv_u[:, None] * inv_u, inv_u[:, None] / self.length  # the moments' scales
        self._u = np.zeros(self.n_u)
        self._prev: list[Pose] | None = None
        self._seq: int | None = None  # the last frame observed
        self._prior: np.ndarray | None = None  # the last model map (scaled), kept where G is singular
        self.weight = 0.0  # of the learned map against the model's (0: the model's Jacobian is used)
        self.tau = math.nan  # the model map's error the window shows (scaled, per entry)
        self.dither_m = 0.0  # this cycle's dither amplitude [m]
        self._rng = np.random.default_rng(config.seed)
        self._offset = np.zeros(self.n_u)  # the dither's offset of the targets now (u layout)
        self._from, self._to = np.zeros(self.n_u), np.zeros(self.n_u)  # the transition under way
        self._steps, self._step = 0, 0
        self._rot = np.tile(np.array([1.0] * 3 + [config.dither_rad_per_m] * 3), arms)

    @property
    def samples(self) -> int:
        return self._n

    def observe(self, grippers: list[Pose], markers: np.ndarray, seq: int | None = None) -> None:
        """One complete reading: the measured gripper poses and markers [m] (world frame). ``seq``: the
        frame's number; a frame seen before (the camera slower than the loop, a late frame) is not a new
        reading — paired with grippers that moved on it would read as the object not following."""
        if seq is not None and seq == self._seq:
            return
        self._seq = seq
        u = self._u.copy()
        for i, g in enumerate(grippers):
            u[6 * i:6 * i + 3] = g.p
            if self._prev is not None:
                u[6 * i + 3:6 * i + 6] += log_so3(g.R @ self._prev[i].R.T)
        self._u, self._prev = u, list(grippers)
        cap = self._Z.shape[0]
        if self._n == cap:
            self._drop_oldest()
        z = self._Z[(self._first + self._n) % cap]
        z[:self.n_u], z[self.n_u:] = u, np.asarray(markers, dtype=float).reshape(-1)
        if self._n == 0:
            self._ref = z.copy()
        self._n += 1
        dz = z - self._ref
        self._s += dz
        self._ss += dz[:, None] * dz
        reach = self.c.window_m / self.length
        while self._n > self.c.min_samples:  # drop what lies too far from here to share one linear map
            d = (self._U[self._first] - u) / self.su
            if float(d @ d) <= reach * reach:
                break
            self._drop_oldest()
        self._since_rebuild += 1
        if self._since_rebuild >= cap:  # bound the running sums' round-off: rebuild about the newest reading
            self._rebuild()

    def _drop_oldest(self) -> None:
        dz = self._Z[self._first] - self._ref
        self._s -= dz
        self._ss -= dz[:, None] * dz
        self._first = (self._first + 1) % self._Z.shape[0]
        self._n -= 1

    def _rebuild(self) -> None:
        idx = (self._first + np.arange(self._n)) % self._Z.shape[0]
        self._ref = self._Z[idx[-1]].copy()
        dZ = self._Z[idx] - self._ref
        self._s, self._ss = dZ.sum(axis=0), dZ.T @ dZ
        self._since_rebuild = 0

    def fit(self, J_model: np.ndarray | None) -> np.ndarray | None:
        """J_u (3 n_c, 6 arms) [physical units] from the window and the model's map ``J_model`` (same
        layout; None at a fold: the last one is kept); None before ``min_samples`` readings or without
        any model map yet, and while the weight is 0 (τ below ``gate``): the law then steps with the
        model's own Jacobian, unchanged."""
        if J_model is not None:
            self._prior = J_model * (self.su / self.length)
        if self._n < self.c.min_samples or self._prior is None:
            return None
        # the window's centred moments from the running sums, scaled (u / su, markers / L)
        n, k = float(self._n), self.n_u
        mz = self._s / n
        C = self._ss - n * (mz[:, None] * mz)  # Σ (z − z̄)(z − z̄)ᵀ
        UU = C[:k, :k] * self._scale_uu
        UY = C[:k, k:] * self._scale_uy
        YY = float(C[k:, k:].trace()) / self.length ** 2
        Jp = self._prior
        sig2 = (self.c.noise_m / self.length) ** 2
        trUU = float(UU.trace())
        if self.c.noise_estimate and self._n - 1 > self.n_u and trUU > 0.0:
            # the readings' own scatter about their best linear map (noise, latency, a curved path): the
            # model's residual counts only beyond that (an F test of the learned map against the model's)
            # (a ridge of 1e-12 of the excitation's trace: solvable when the window excites fewer than all
            # 6 x arms directions, negligible against any direction it does excite)
            J_ls = np.linalg.solve(UU + 1e-12 * trUU * self._eye, UY).T
            sig2 = max(sig2, _residual(YY, UU, UY, J_ls) / (self.n_y * (self._n - 1 - self.n_u)))
        excess = _residual(YY, UU, UY, Jp) - (self._n - 1) * self.n_y * sig2
        excitation = trUU * self.n_y
        tau2 = max(excess, 0.0) / excitation if excitation > 0.0 else 0.0
        tau2 = min(max(tau2, self.c.tau_min ** 2), TAU_MAX ** 2)  # a window barely moved cannot void the prior
        self.tau = math.sqrt(tau2)
        g = self.c.gate
        self.weight = 1.0 if g <= 0.0 else min(1.0, max(0.0, (self.tau - g) / g))
        if self.weight == 0.0:  # the model predicts the window well enough: its own Jacobian, unchanged
            return None
        lam = sig2 / tau2
        J_s = np.linalg.solve(UU + lam * self._eye, UY + lam * Jp.T).T
        return (Jp + self.weight * (J_s - Jp)) * (self.length / self.su)

    def dithered(self, targets: list[Pose], mean_mm: float) -> list[Pose]:
        """``targets`` with this cycle's dither (the change of its offset since the last cycle)."""
        c = self.c
        if c.dither_ratio <= 0.0:  # no dither (the default)
            return targets
        if self._step >= self._steps:  # a transition done: the next level, sized to the error now
            a = c.dither_min_m
            if math.isfinite(mean_mm):
                a = min(c.dither_max_m, max(c.dither_min_m, c.dither_ratio * mean_mm * 1e-3))
            self.dither_m = a
            self._from = self._offset
            self._to = a * self._rot * self._rng.choice(np.array([-1.0, 1.0]), size=self.n_u)
            self._steps, self._step = self._transition_cycles(self._to - self._from), 0
        self._step += 1
        x = self._step / self._steps
        offset = self._from + (self._to - self._from) * (x * x * (3.0 - 2.0 * x))  # smoothstep: no velocity jump
        inc = offset - self._offset
        self._offset = offset
        return moved(targets, inc)

    def _transition_cycles(self, change: np.ndarray) -> int:
        """Cycles for a smoothstep move of the targets by ``change`` (u layout) within ``dither_share`` of
        the supervisor's acceleration limits. Eq. (3) tracks a target moving at speed w with a commanded
        velocity that changes by at most K dt w per cycle; the smoothstep's peak speed is 1.5 |Δ| / T, so
        T ≥ 1.5 |Δ| K / (share · a_max) per arm, for translations and rotations alike."""
        share = self.c.dither_share
        T = 0.0
        for i in range(self.arms):
            d = change[6 * i:6 * i + 6]
            T = max(T, 1.5 * float(np.linalg.norm(d[:3])) * self._k_t / (share * self._a_max),
                    1.5 * float(np.linalg.norm(d[3:])) * self._k_r / (share * self._alpha_max))
        return max(2, math.ceil(T / self._dt))

    def status(self) -> dict[str, Any]:
        """The trace's ``response``: readings in the window, the model map's error it shows (τ, scaled
        per entry: 0.01 = the floor, the model predicts to within the noise), and the dither [mm]."""
        return {"samples": self._n, "tau": self.tau, "weight": self.weight, "dither_mm": self.dither_m * 1e3}


def _residual(YY: float, UU: np.ndarray, UY: np.ndarray, J: np.ndarray) -> float:
    """‖Y − U Jᵀ‖² of the (centred, scaled) window from its moments: ‖Y‖² − 2 tr(J UᵀY) + tr(J UᵀU Jᵀ)
    (at least 0: round-off)."""
    return max(YY - 2.0 * float((J * UY.T).sum()) + float(((J @ UU) * J).sum()), 0.0)
