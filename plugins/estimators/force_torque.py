"""Estimator plugin ``force_torque``: Γ̂0 from the wrench measured at the s = 0 gripper (paper section III-B).

Sign convention (docs/force_torque.md, docs/physics.md). n(s), m(s) are the force and moment the part
of the rod beyond s exerts on the part before it (world frame, m about p(s)). The gripper at s = 0 is
"before" the whole rod, so the object exerts (n(0), m(0)) on it, and the gripper exerts −(n(0), m(0))
on the rod. ``Robot.wrenches()`` reports the wrench the object exerts on each gripper; hence

    n0 = f_object,  m0 = m_object about p0,

with no sign flip. A robot's reading also holds what hangs between its sensor and the rod and the
sensor's offset; per cycle the estimator turns the reading (f_r, m_r) of arm 0 into (n0, m0):

1. components to the world frame (``wrench_frame=sensor``: R_S f_r, R_S m_r with R_S = R_g R_off, the
   sensor frame ``sensor_rotvec_rad`` in the gripper/rod-end frame R_g);
2. minus the bias b (``bias_force_n``, ``bias_moment_nm``, in the sensor frame or the world frame,
   ``bias_frame``), the reading with nothing grasped minus the gripper's weight wrench at that pose
   (taring, :func:`tare_bias`);
3. minus the gripper's weight W = m_g g (``gripper_mass_kg``) acting at its centre of mass c = p_g +
   R_g ``gripper_com_m``: f −= W, m −= (c − p_S) × W;
4. the moment moved from the sensor origin p_S = p_g + R_g ``sensor_offset_m`` to the rod end p0 = p_g:
   m0 = m + (p_S − p0) × f;
5. a first-order low-pass y_k = y_{k-1} + a (x_k − y_{k-1}), a = Δt / (τ + Δt) with τ =
   ``filter_time_constant_s`` and Δt the time between frames: its lag behind a ramp is exactly τ, the
   group delay at low frequency is τ, and white noise shrinks by sqrt(a / (2 − a)).

p0, R0 are the s = 0 gripper's pose (the core's gripper pose is the rod-end pose).

Modes. ``direct`` is the paper's: Γ̂0 = (p0, R0, n0, m0) as measured. Integrating the model from it
reproduces the object only if the model's stiffness is the object's (the simulated object is 2× the
model's), and the IVP from s = 0 amplifies wrench errors (a force error δn bends a rod held at s = 0 by
~δn L³ / 3EI at s = L: 0.05 N gives 7–40 cm on the configured objects). ``fused`` (default) treats the
wrench as one more measurement: each cycle a Gauss–Newton step on the stacked residual

    [ markers − p_c(Γ̂0) ; w_pose (ends measured − model) ; w_f (n0 measured − n̂0) ; w_m (m0 measured − m̂0) ]

(the previous cycle's Jacobian, as the ``fit`` estimator does), so the markers fix the shape and the
wrench the internal forces. With ``adapt_stiffness`` the stiffness scale α of (EIx, EIy, GJ) is a 13th
unknown (log α, its column the change of markers, ends and wrench when α and (n0, m0) grow together,
and a prior on its change per cycle): a measured wrench makes α observable (m = EI κ) even where the
shape barely feels the weight. At t = 0 α is searched as ``fit`` does (continuation of the shooting
start's branch through the range, fresh candidates at ``stiffness_grid`` stiffnesses when that branch
fits the markers worse than ``stiffness_refit_m``), scored on markers + wrench. ``direct`` with ``adapt_stiffness`` fits α alone to the markers and far
end (1-D, golden section at t = 0, a Gauss–Newton step per cycle).

Without a wrench (``data.wrenches`` None) the t = 0 estimate is the ``shooting`` one
and later cycles keep the previous n0, m0 (``missing_wrenches`` counts them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from dloctl.contracts import EstimatorInput, JacobianResult, PluginContext, Pose
from dloctl.estimation import (
    LOG_STEP,
    SWEEP_STEP,
    AdaptingStart,
    BranchPoint,
    StiffnessConfig,
    Unknowns,
    damped_step,
    golden_section,
    log_range,
    pose_residuals,
)
from dloctl.rod import Gamma0, integrate
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import exp_so3, log_so3
from dloctl.validation import spec

__all__ = [
    "ForceTorqueEstimator", "ForceTorqueConfig", "FTMode", "WrenchFrame", "LowPass", "WrenchGeometry",
    "rod_end_wrench", "tare_bias",
]

class FTMode(StrEnum):
    direct = "direct"  # paper III-B: n0, m0 as measured
    fused = "fused"  # Gauss-Newton on markers, ends and the wrench


class WrenchFrame(StrEnum):
    world = "world"  # components in the world frame (the Robot contract)
    sensor = "sensor"  # components in the sensor's own frame (a raw F/T sensor)


@dataclass
class ForceTorqueConfig(StiffnessConfig):
    # the stiffness settings (initial_candidates, adapt_stiffness, stiffness_*, model_refresh): StiffnessConfig
    mode: FTMode = FTMode.fused
    filter_time_constant_s: float = spec(0.1, ge=0, le=100.0, unit="s")  # τ of the first-order low-pass (0: none)
    wrench_frame: WrenchFrame = WrenchFrame.world
    bias_frame: WrenchFrame = WrenchFrame.sensor  # the frame bias_* are given in (F/T sensor: sensor; Franka estimate: world)
    bias_force_n: list[float] = spec([0.0, 0.0, 0.0], ge=-1000.0, le=1000.0, length=3, unit="N")  # tared offset
    bias_moment_nm: list[float] = spec([0.0, 0.0, 0.0], ge=-1000.0, le=1000.0, length=3, unit="N m")
    sensor_offset_m: list[float] = spec([0.0, 0.0, 0.0], ge=-1.0, le=1.0, length=3, unit="m")  # sensor origin in the rod-end frame
    sensor_rotvec_rad: list[float] = spec([0.0, 0.0, 0.0], ge=-math.pi, le=math.pi, length=3, unit="rad")  # sensor frame in the rod-end frame
    gripper_mass_kg: float = spec(0.0, ge=0, le=100.0, unit="kg")  # between the sensor and the rod
    gripper_com_m: list[float] = spec([0.0, 0.0, 0.0], ge=-1.0, le=1.0, length=3, unit="m")  # its centre of mass, rod-end frame
    # fused: residual [m] one N (N m) of wrench difference costs. Chosen on seeds 0-34 (docs/force_torque.md)
    force_weight_m_per_n: float = spec(0.01, ge=0, le=1e3, unit="m/N")
    moment_weight_m_per_nm: float = spec(0.1, ge=0, le=1e4, unit="m/(N m)")
    pose_weight: float = spec(0.1, ge=0, le=1e6)  # grasped-end pose rows against the markers' (rotations by L)
    damping: float = spec(1e-8, ge=0, le=1e3)  # Levenberg damping on the scaled columns (relative)


# ---------------------------------------------------------------------- wrench processing (pure)
@dataclass(frozen=True)
class WrenchGeometry:
    """Where the sensor and the gripper's mass sit relative to the rod end (rod-end frame, SI)."""

    sensor_offset: np.ndarray  # (3,) sensor origin [m]
    sensor_rotation: np.ndarray  # (3, 3) sensor frame -> rod-end frame
    gripper_weight: np.ndarray  # (3,) m_g g, world [N]
    gripper_com: np.ndarray  # (3,) [m]
    bias: np.ndarray  # (6,) force [N], moment [N m]
    bias_in_sensor_frame: bool
    reading_in_sensor_frame: bool

    @classmethod
    def from_config(cls, cfg: ForceTorqueConfig, gravity: np.ndarray) -> WrenchGeometry:
        return cls(
            np.asarray(cfg.sensor_offset_m, float), exp_so3(np.asarray(cfg.sensor_rotvec_rad, float)),
            float(cfg.gripper_mass_kg) * np.asarray(gravity, float), np.asarray(cfg.gripper_com_m, float),
            np.concatenate([np.asarray(cfg.bias_force_n, float), np.asarray(cfg.bias_moment_nm, float)]),
            WrenchFrame(cfg.bias_frame) is WrenchFrame.sensor, WrenchFrame(cfg.wrench_frame) is WrenchFrame.sensor,
        )


def rod_end_wrench(reading: np.ndarray, gripper: Pose, geo: WrenchGeometry) -> np.ndarray:
    """(n0, m0) (6,) [N, N m], world frame, m0 about the rod end p_g, from one sensor reading (6,)
    (steps 1-4 of the module doc)."""
    Rs = gripper.R @ geo.sensor_rotation
    f, m = np.array(reading[:3], float), np.array(reading[3:6], float)
    if geo.reading_in_sensor_frame:
        f, m = Rs @ f, Rs @ m
    if geo.bias_in_sensor_frame:
        f, m = f - Rs @ geo.bias[:3], m - Rs @ geo.bias[3:]
    else:
        f, m = f - geo.bias[:3], m - geo.bias[3:]
    ps = gripper.R @ geo.sensor_offset  # sensor origin relative to the rod end, world
    c = gripper.R @ geo.gripper_com
    f = f - geo.gripper_weight
    m = m - np.cross(c - ps, geo.gripper_weight)
    return np.concatenate([f, m + np.cross(ps, f)])


def tare_bias(reading: np.ndarray, gripper: Pose, geo: WrenchGeometry) -> np.ndarray:
    """The bias (6,) to configure, from a reading taken with nothing grasped at pose ``gripper``: the
    reading minus the gripper's weight wrench, in the frame ``geo.bias_in_sensor_frame`` names."""
    zero = WrenchGeometry(geo.sensor_offset, geo.sensor_rotation, geo.gripper_weight, geo.gripper_com,
                          np.zeros(6), geo.bias_in_sensor_frame, geo.reading_in_sensor_frame)
    residual = rod_end_wrench(reading, gripper, zero)  # what is left is the bias, moved to the rod end
    ps = gripper.R @ geo.sensor_offset
    f, m = residual[:3], residual[3:] - np.cross(ps, residual[:3])  # back to the sensor origin
    if geo.bias_in_sensor_frame:
        Rs = gripper.R @ geo.sensor_rotation
        f, m = Rs.T @ f, Rs.T @ m
    return np.concatenate([f, m])


class LowPass:
    """First-order low-pass y += a (x − y), a = Δt / (τ + Δt) (backward Euler of τ y' = x − y); starts
    at the first sample. Its lag behind a ramp is τ (exactly, in steady state, for any Δt)."""

    def __init__(self, tau_s: float) -> None:
        self.tau_s = float(tau_s)
        self.y: np.ndarray | None = None

    def __call__(self, x: np.ndarray, dt_s: float) -> np.ndarray:
        if self.y is None or self.tau_s == 0.0:
            self.y = np.array(x, float)
        else:
            a = dt_s / (self.tau_s + dt_s)
            self.y = self.y + a * (np.asarray(x, float) - self.y)
        return self.y.copy()


# ---------------------------------------------------------------------- the estimator
class ForceTorqueEstimator(AdaptingStart):
    Config = ForceTorqueConfig

    def __init__(self, config: ForceTorqueConfig, context: PluginContext) -> None:
        bounds = log_range("stiffness_range", config.stiffness_range)
        super().__init__(context, config.initial_candidates, Unknowns(()), bounds, config.model_refresh,
                         config.stiffness_refit_m, config.stiffness_grid, config.columns)
        self.config = config
        self.mode = FTMode(config.mode)
        self.geometry = WrenchGeometry.from_config(config, context.model.gravity)
        self.filter = LowPass(config.filter_time_constant_s)
        self._plan = plan_points(context.model, context.marker_s)
        self._adapt = bool(config.adapt_stiffness)
        self.missing_wrenches = 0
        self.last_wrench: np.ndarray | None = None  # filtered (n0, m0) of the last cycle
        self._last_stamp: float | None = None
        L = context.model.length
        w = config.pose_weight
        self._pose_w = np.array([w] * 3 + [w * L] * 3)
        self._wrench_w = np.array([config.force_weight_m_per_n] * 3 + [config.moment_weight_m_per_nm] * 3)

    def measured(self, data: EstimatorInput, shape_of: Gamma0 | None = None) -> np.ndarray | None:
        """(n0, m0) (6,) from this cycle's reading of arm 0 (filtered), or None without one.

        With one arm the sensed end is s = L: (n(L), m(L)) = −(f, m) and the balance of the whole rod
        gives n0 = n(L) + ∫f ds, m0 = m(L) + p(L) × n(L) − p0 × n0 + ∫ (p × f + l) ds, the last integral
        (the weight's moment, i.e. the rod's centre of mass) on the model's shape at ``shape_of``."""
        w = data.wrenches
        if w is None or np.size(w) < 6 or not np.all(np.isfinite(np.asarray(w, float).reshape(-1)[:6])):
            self.missing_wrenches += 1
            return None
        reading = np.asarray(w, float).reshape(-1, 6)[0]
        stamp = data.frame.stamp_s
        dt = self.context.dt_s
        if self._last_stamp is not None and math.isfinite(stamp) and stamp > self._last_stamp:
            dt = stamp - self._last_stamp
        self._last_stamp = stamp if math.isfinite(stamp) else None
        sensed = data.grippers[0]
        w = self.filter(rod_end_wrench(reading, sensed, self.geometry), dt)
        if self.context.arms == 1:
            start, end = self.ends(data)
            n_l, m_l = -w[:3], -w[3:]
            grid = self.model.grid
            n0 = n_l + grid.h @ grid.f
            gravity_moment = np.zeros(3)
            if shape_of is not None:
                p = integrate(self.model, shape_of).p
                mid = 0.5 * (p[1:] + p[:-1])
                gravity_moment = (np.cross(mid, grid.f) + grid.l).T @ grid.h
            w = np.concatenate([n0, m_l + np.cross(end.p, n_l) - np.cross(start.p, n0) + gravity_moment])
        self.last_wrench = w
        return w

    # ------------------------------------------------------------------ t = 0
    def initialize(self, data: EstimatorInput) -> Gamma0:
        self.filter.y, self._last_stamp = None, None
        start, end = self.ends(data)
        markers = data.frame.markers
        shooting = self._initial.initialize(data, self.model) if self.context.arms == 1 or self.mode is FTMode.fused else None
        wrench = self.measured(data, shooting)
        if wrench is None:
            return shooting if shooting is not None else self._initial.initialize(data, self.model)
        if self.mode is FTMode.direct:
            gamma = Gamma0(start.p, start.R, wrench[:3], wrench[3:])
            if self._adapt:
                self._direct_calibrate(gamma, end, markers)
            return gamma
        assert shooting is not None
        return self._fused_calibrate(shooting, (start, end), markers, wrench) if self._adapt else shooting

    def _direct_misfit(self, theta: float, gamma: Gamma0, end: Pose, markers: np.ndarray) -> float:
        """Squared residual [m²] of markers and far end of the model at stiffness θ integrated from ``gamma``."""
        pts, pe, Re = positions_at(self.adapted.at(theta), gamma, self._plan)
        ok = np.all(np.isfinite(markers), axis=1)
        r = float(np.sum((pts[ok] - markers[ok]) ** 2))
        w = self._pose_w
        return r + float(np.sum((w[:3] * (end.p - pe)) ** 2) + np.sum((w[3:] * log_so3(end.R @ Re.T)) ** 2))

    def _direct_calibrate(self, gamma: Gamma0, end: Pose, markers: np.ndarray) -> None:
        """θ on a grid of the range, then golden section around the best (IVPs only)."""
        lo, hi = self.search.bounds
        grid = np.arange(lo, hi + 1e-12, SWEEP_STEP)
        costs = [self._direct_misfit(t, gamma, end, markers) for t in grid]
        k = int(np.argmin(costs))
        a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
        fc, fd = golden_section(lambda t: (self._direct_misfit(t, gamma, end, markers), t), a, b)
        self.set_stiffness(fc[1] if fc[0] < fd[0] else fd[1], force=True)

    def _fused_cost(self, point: BranchPoint, markers: np.ndarray, wrench: np.ndarray) -> float:
        """Squared residual [m²] of the markers and the wrench rows of an equilibrium."""
        n_mk = int(np.all(np.isfinite(markers), axis=1).sum())
        g = point.gamma0
        dw = self._wrench_w * (wrench - np.concatenate([g.n0, g.m0]))
        return point.misfit**2 * n_mk + float(dw @ dw)

    def _fused_calibrate(self, gamma: Gamma0, ends: tuple[Pose, Pose], markers: np.ndarray, wrench: np.ndarray) -> Gamma0:
        """α at t = 0, as the ``fit`` estimator finds it (:class:`StiffnessSearch`), scored on markers +
        wrench; the golden section's result is kept only if it scores no worse than the best branch point."""
        points = self.search.candidates(0.0, gamma, ends, markers)
        cost, best = min(((self._fused_cost(p, markers, wrench), p) for p in points), key=lambda item: item[0])
        fc, fd = self.search.refine(best, ends, markers, lambda p: self._fused_cost(p, markers, wrench))
        refined_cost, refined = fc if fc[0] < fd[0] else fd
        if refined is None or refined_cost > cost:
            refined = best
        self.set_stiffness(refined.theta, force=True)
        return refined.gamma0

    # ------------------------------------------------------------------ cycles
    def update(self, data: EstimatorInput) -> Gamma0:
        prev = data.previous
        if prev is None:
            return self.initialize(data)
        wrench = self.measured(data, prev)
        start, end = self.ends(data)
        if self.mode is FTMode.direct:
            n0, m0 = (prev.n0, prev.m0) if wrench is None else (wrench[:3], wrench[3:])
            gamma = Gamma0(start.p, start.R, n0, m0)
            if self._adapt and wrench is not None:
                self._direct_step(gamma, end, data.frame.markers)
            return gamma
        jac = self.previous_jacobian(data)
        if jac is None:
            return Gamma0(start.p, start.R, prev.n0, prev.m0)
        return self._fused_step(data, prev, jac, start, end, wrench)

    def _direct_step(self, gamma: Gamma0, end: Pose, markers: np.ndarray) -> None:
        """One Gauss-Newton step of θ on the markers and far end (finite-difference derivative), with the prior."""
        theta = self.adapted.log_stiffness
        ok = np.all(np.isfinite(markers), axis=1)
        w = self._pose_w

        def resid(t: float) -> np.ndarray:
            pts, pe, Re = positions_at(self.adapted.at(t), gamma, self._plan)
            return np.concatenate([(markers[ok] - pts[ok]).reshape(-1), w[:3] * (end.p - pe), w[3:] * log_so3(end.R @ Re.T)])

        r0 = resid(theta)
        d = (resid(theta + LOG_STEP) - r0) / LOG_STEP  # ∂r/∂θ
        prior = self.config.stiffness_prior_m
        step = -float(d @ r0) / (float(d @ d) + prior**2)
        lo, hi = self.search.bounds
        self.set_stiffness(min(max(theta + step, lo), hi))

    def _fused_step(self, data: EstimatorInput, prev: Gamma0, jac: JacobianResult, start: Pose, end: Pose,
                    wrench: np.ndarray | None) -> Gamma0:
        """One Gauss-Newton step on markers, ends, wrench (and θ) from the previous cycle's Jacobian."""
        assert jac.J_end is not None  # previous_jacobian returns only Jacobians with their s = L block
        cols = np.flatnonzero(jac.mask)
        adapt = self._adapt
        nj = cols.size
        ncol = nj + adapt
        k3 = jac.J.shape[0]
        use_w = wrench is not None
        rows = k3 + 12 + (6 if use_w else 0) + adapt
        A = np.zeros((rows, ncol))
        r = np.zeros(rows)
        pw, ww = self._pose_w, self._wrench_w
        A[:k3, :nj] = jac.J[:, cols]
        eye = np.eye(12)
        A[k3:k3 + 6, :nj] = pw[:, None] * eye[:6, cols]
        A[k3 + 6:k3 + 12, :nj] = pw[:, None] * jac.J_end[:, cols]
        at = (jac.points, jac.end_pose.p, jac.end_pose.R)
        r[:k3] = (data.frame.markers - jac.points).reshape(-1)
        pose_residuals(r, k3, pw, (start, end), prev, (jac.end_pose.p, jac.end_pose.R))
        nm = np.concatenate([prev.n0, prev.m0])
        if use_w:
            assert wrench is not None
            A[k3 + 12:k3 + 18, :nj] = ww[:, None] * eye[6:, cols]
            r[k3 + 12:k3 + 18] = ww * (wrench - nm)
        if adapt:
            A[:k3, -1], A[k3 + 6:k3 + 9, -1], A[k3 + 9:k3 + 12, -1] = self.adapted.stiffness_column(prev, self._plan, at, pw)
            if use_w:  # the wrench grows with α (n0, m0 scaled together): its derivative, or its finite difference
                A[k3 + 12:k3 + 18, -1] = ww * nm if self.adapted.exact else ww * nm * (math.exp(LOG_STEP) - 1.0) / LOG_STEP
            A[-1, -1] = self.config.stiffness_prior_m
            r[-1] = self.config.stiffness_prior_m * (self.adapted.log_stiffness - self.adapted.model_theta)
        sc = np.ones(ncol)
        sc[:nj] = jac.scale[cols]
        A *= sc
        dx = np.empty(ncol)
        if not damped_step(A, r, self.config.damping, dx):
            return prev  # no finite step (a run-away state): the estimate stays
        delta = np.zeros(12)
        delta[cols] = dx[:nj] * sc[:nj]
        est = prev.perturbed(delta)
        if adapt:
            lo, hi = self.search.bounds
            factor = self.set_stiffness(min(max(self.adapted.model_theta + float(dx[-1]), lo), hi))
            if factor != 1.0:  # the model's stiffness moved: the wrench moves with it (same shape without gravity)
                est = Gamma0(est.p0, est.R0, est.n0 * factor, est.m0 * factor)
        return est
