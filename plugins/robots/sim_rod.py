"""Robot plugin ``sim_rod``: a quasi-static simulated object held by simulated grippers.

At every step the equilibrium of the *true* object under the current gripper poses is solved
(warm-started clamped–clamped shooting). The true object differs from the controller's model by
configurable stiffness factors, and optionally by heterogeneity along s, anisotropy and rest curvature.
Grippers integrate the commanded twists (world frame) under speed and acceleration limits. Optional
slippage moves the object's grasped end relative to a gripper, growing linearly to its amplitude.

The :class:`SimulatedObject` is exposed as ``robot.world`` so the ``sim`` perception reads the same
object (shared explicitly through the PluginContext, no globals).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dloctl.contracts import PluginContext, Pose
from dloctl.errors import ConfigError, ConvergenceError, HardwareError
from dloctl.rod import RodModel, RodShape, solve_clamped_clamped
from dloctl.rod.so3 import exp_so3, log_so3
from dloctl.validation import spec

__all__ = ["SimRodRobot", "SimulatedObject", "SimRodConfig"]


@dataclass
class SimRodConfig:
    """Parameters of the simulated object and grippers.

    Stiffness factors multiply the controller's model to give the true object (2.0 = the true object is
    twice as stiff as the model believes).
    """

    bending_factor: float = spec(2.0, gt=0, le=1000.0)
    torsion_factor: float = spec(2.0, gt=0, le=1000.0)
    axial_factor: float = spec(1.0, gt=0, le=1000.0)
    shear_factor: float = spec(1.0, gt=0, le=1000.0)
    anisotropy: float = spec(1.0, gt=0, le=1000.0)  # true EIy / EIx on top of the factors
    rest_curvature: list[float] = spec([0.0, 0.0, 0.0], ge=-1000.0, le=1000.0, length=3, unit="1/m")  # true u* [1/m], local
    profile_breaks: list[float] = spec([], ge=0, le=1.0, ordered=True, max_length=101)  # fractions of L, e.g. [0, 0.3, 1]
    profile_factors: list[float] = spec([], gt=0, le=1000.0, max_length=100)  # stiffness factor per piece
    max_speed_m_s: float = spec(0.25, gt=0, le=10.0, unit="m/s")
    max_angular_speed_rad_s: float = spec(1.5, gt=0, le=100.0, unit="rad/s")
    max_accel_m_s2: float = spec(2.0, gt=0, le=1000.0, unit="m/s^2")
    max_angular_accel_rad_s2: float = spec(12.0, gt=0, le=10000.0, unit="rad/s^2")
    slip_along_m: float = spec(0.0, ge=-1.0, le=1.0, unit="m")  # final slip of the s = L end along its axis [m] (paper: 0.01-0.02)
    slip_about_rad: float = spec(0.0, ge=-2 * math.pi, le=2 * math.pi, unit="rad")  # final slip about the axis [rad] (paper: up to pi/2)
    slip_duration_s: float = spec(5.0, gt=0, le=1e4, unit="s")


def true_model(model: RodModel, cfg: SimRodConfig) -> RodModel:
    """The simulated object's true parameters derived from the controller's model."""
    try:
        true = model.scaled(
            bending=(cfg.bending_factor, cfg.bending_factor * cfg.anisotropy),
            torsion=cfg.torsion_factor,
            axial=cfg.axial_factor,
            shear=cfg.shear_factor,
        )
        if cfg.profile_factors:
            true = true.with_profile((np.asarray(cfg.profile_breaks) * model.length).tolist(), cfg.profile_factors)
        if any(cfg.rest_curvature):
            true = true.with_options(rest_curvature=np.asarray(cfg.rest_curvature, dtype=float))
    except ValueError as err:
        raise ConfigError(f"robot sim_rod: {err}") from None
    return true


class SimulatedObject:
    """The true object between its grasped ends (world frame, SI).

    ``arms`` = 2: ends s = 0 and s = L follow grippers 0 and 1; ``arms`` = 1: s = 0 is clamped at
    ``base_pose`` and gripper 0 holds s = L.
    """

    def __init__(self, model: RodModel, marker_s: np.ndarray, arms: int, base_pose: Pose | None) -> None:
        self.model = model
        self.marker_s = np.asarray(marker_s, dtype=float)
        self.arms = arms
        self.base_pose = base_pose
        self.shape: RodShape | None = None
        self.solves = 0
        self.snaps = 0  # snap-throughs: jumps to another branch that substeps could not avoid
        self._ends: tuple[Pose, Pose] | None = None

    def end_poses(self, grippers: list[Pose]) -> tuple[Pose, Pose]:
        if self.arms == 2:
            return grippers[0], grippers[1]
        assert self.base_pose is not None
        return self.base_pose, grippers[0]

    def equilibrium(self, start: Pose, end: Pose, guess: RodShape | None = None) -> RodShape:
        """The true object's stable equilibrium between two end poses (continuation when no guess)."""
        self.solves += 1
        return solve_clamped_clamped(
            self.model, (start.p, start.R), (end.p, end.R), guess=None if guess is None else guess.gamma0,
            check_stability=guess is None,
        )

    def settle(self, start: Pose, end: Pose) -> RodShape:
        """Move the ends and let the object settle, following its current equilibrium branch.

        The move is warm-started from the current shape; if the solve fails or the shape jumps by far
        more than the ends moved, the move is split into substeps (a shooting iterate can land on
        another branch when the step is large). A jump that persists at the finest substep is a real
        snap-through (a fold of the equilibrium branch) and is accepted and counted in ``snaps``; a
        failure there falls back to a fresh physical-path solve.
        """
        if self.shape is None or self._ends is None:
            shape = self.equilibrium(start, end, None)
        else:
            shape = self._follow(self._ends[0], self._ends[1], start, end, depth=0)
        self.shape = shape
        self._ends = (start, end)
        return shape

    def _follow(self, a0: Pose, a1: Pose, b0: Pose, b1: Pose, depth: int) -> RodShape:
        assert self.shape is not None
        moved = max(float(np.linalg.norm(b0.p - a0.p)), float(np.linalg.norm(b1.p - a1.p)))
        moved_rot = max(float(np.linalg.norm(log_so3(b0.R @ a0.R.T))), float(np.linalg.norm(log_so3(b1.R @ a1.R.T))))
        bound = 5.0 * (moved + moved_rot * self.model.length) + 0.002 * self.model.length
        try:
            shape = self.equilibrium(b0, b1, self.shape)
            ok = float(np.abs(shape.p - self.shape.p).max()) <= bound
        except ConvergenceError:
            shape, ok = None, False
        if ok:
            return shape  # type: ignore[return-value]  # ok implies a shape
        if depth < 4:
            mid0 = Pose(0.5 * (a0.p + b0.p), exp_so3(0.5 * log_so3(b0.R @ a0.R.T)) @ a0.R)
            mid1 = Pose(0.5 * (a1.p + b1.p), exp_so3(0.5 * log_so3(b1.R @ a1.R.T)) @ a1.R)
            self.shape = self._follow(a0, a1, mid0, mid1, depth + 1)
            return self._follow(mid0, mid1, b0, b1, depth + 1)
        self.snaps += 1
        if shape is not None:
            return shape
        return self.equilibrium(b0, b1, None)

    def markers(self) -> np.ndarray:
        """True marker positions (n_c, 3) [m]."""
        if self.shape is None:
            raise HardwareError("the simulated object has not been placed yet")
        return np.array([self.shape.at(s).p for s in self.marker_s])


class SimRodRobot:
    """Simulated grippers driving a :class:`SimulatedObject`."""

    Config = SimRodConfig

    def __init__(self, config: SimRodConfig, context: PluginContext) -> None:
        self.config = config
        for name in ("max_speed_m_s", "max_angular_speed_rad_s", "max_accel_m_s2", "max_angular_accel_rad_s2"):
            if getattr(config, name) <= 0:
                raise ConfigError(f"robot sim_rod: {name} must be > 0, got {getattr(config, name)!r}")
        self.world = SimulatedObject(
            true_model(context.model, config), context.marker_s, context.arms, context.base_pose
        )
        self.arms = context.arms
        self._poses: list[Pose] = []
        self._twist = np.zeros((self.arms, 6))
        self.time_s = 0.0
        self.stopped = False
        if context.initial_poses is not None:
            self.place(context.initial_poses)

    # ------------------------------------------------------------------ simulation only
    def place(self, poses: list[Pose]) -> None:
        """Put the grippers at ``poses`` (one per arm) and settle the object there from scratch."""
        if len(poses) != self.arms:
            raise ConfigError(f"robot sim_rod: {len(poses)} initial poses for {self.arms} arms")
        self._poses = [Pose(np.array(p.p, float), np.array(p.R, float)) for p in poses]
        self._twist[:] = 0.0
        self.world.shape = None
        self.world._ends = None
        start, end = self.world.end_poses(self._object_ends())
        self.world.settle(start, end)

    def _slip(self) -> tuple[float, float]:
        c = self.config
        if c.slip_along_m == 0.0 and c.slip_about_rad == 0.0:
            return 0.0, 0.0
        frac = min(1.0, self.time_s / max(c.slip_duration_s, 1e-9))
        return c.slip_along_m * frac, c.slip_about_rad * frac

    def _object_ends(self) -> list[Pose]:
        """Object end poses: the gripper poses, the s = L one shifted by the current slip."""
        along, about = self._slip()
        poses = list(self._poses)
        if along or about:
            g = poses[-1]
            poses[-1] = Pose(g.p + g.R[:, 2] * along, g.R @ exp_so3(np.array([0.0, 0.0, about])))
        return poses

    # ------------------------------------------------------------------ Robot protocol
    def grippers(self) -> list[Pose]:
        return [Pose(p.p.copy(), p.R.copy()) for p in self._poses]

    def command(self, twists: np.ndarray, dt_s: float) -> None:
        c = self.config
        tw = np.asarray(twists, dtype=float).reshape(self.arms, 6)
        if self.stopped:
            tw = np.zeros_like(tw)
        new = np.empty_like(tw)
        for i in range(self.arms):
            for sl, vmax, amax in ((slice(0, 3), c.max_speed_m_s, c.max_accel_m_s2),
                                   (slice(3, 6), c.max_angular_speed_rad_s, c.max_angular_accel_rad_s2)):
                want = tw[i, sl]
                speed = np.linalg.norm(want)
                if speed > vmax:
                    want = want * (vmax / speed)
                dv = want - self._twist[i, sl]
                dnorm = np.linalg.norm(dv)
                if dnorm > amax * dt_s:
                    dv = dv * (amax * dt_s / dnorm)
                new[i, sl] = self._twist[i, sl] + dv
        self._twist = new
        self._poses = [
            Pose(p.p + new[i, :3] * dt_s, exp_so3(new[i, 3:] * dt_s) @ p.R) for i, p in enumerate(self._poses)
        ]
        self.time_s += dt_s
        start, end = self.world.end_poses(self._object_ends())
        try:
            self.world.settle(start, end)
        except ConvergenceError as err:
            raise HardwareError(f"simulated object has no equilibrium at the commanded poses: {err}") from None

    def hold(self) -> None:
        self._twist[:] = 0.0

    def stop(self) -> None:
        self._twist[:] = 0.0
        self.stopped = True

    def velocities(self) -> np.ndarray:
        """Current gripper twists (n_arms, 6) after limits."""
        return self._twist.copy()

    def wrenches(self) -> np.ndarray | None:
        """Force and moment the object exerts on each gripper (world frame): (n0, m0) at s = 0 and
        (-n(L), -m(L)) at s = L, n and m being the internal force and moment of the rod."""
        shape = self.world.shape
        if shape is None:
            return None
        w0 = np.concatenate([shape.n[0], shape.m[0]])
        wl = -np.concatenate([shape.n[-1], shape.m[-1]])
        return np.vstack([w0, wl]) if self.arms == 2 else wl[None, :]

    def open(self) -> None:
        """Nothing to connect: the simulation is built with the plugin."""

    def close(self) -> None:
        self.stop()
