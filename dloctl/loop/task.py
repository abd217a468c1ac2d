"""Trial set-up: seeded random gripper poses, attainable targets and initial shapes.

A random *attainable* target is the true object's stable equilibrium under random gripper poses in the
task's workspace, so a perfect controller can reach it exactly; it needs a simulating robot
(``robot.world``). On hardware, give ``task.target=points``.
"""

from __future__ import annotations

import math

import numpy as np

from dloctl.config import TaskConfig, WorkspaceConfig
from dloctl.contracts import Pose
from dloctl.errors import ConfigError, ConvergenceError
from dloctl.rod.so3 import exp_so3

__all__ = ["pose_from_list", "random_poses", "attainable_shape", "tangent_frame"]


def pose_from_list(values: list[float], what: str) -> Pose:
    """Pose from [x, y, z, rx, ry, rz] (position [m], rotation vector [rad])."""
    v = np.asarray(values, dtype=float)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise ConfigError(f"{what} must be [x, y, z, rx, ry, rz], got {values!r}")
    return Pose(v[:3].copy(), exp_so3(v[3:]))


def tangent_frame(direction: np.ndarray) -> np.ndarray:
    """A rotation whose local z is ``direction`` (unit), local y as close to world +y as possible."""
    z = direction / np.linalg.norm(direction)
    y_ref = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([0.0, 0.0, 1.0])
    x = np.cross(y_ref, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.column_stack([x, y, z])


def _random_rotvec(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return axis * rng.uniform(0.0, max_angle)


def random_poses(rng: np.random.Generator, ws: WorkspaceConfig, length: float, arms: int, base: Pose | None) -> list[Pose]:
    """Random gripper poses: [s = 0, s = L] for two arms, [s = L] for one (relative to ``base``)."""
    lo, hi = ws.separation
    if not (0.0 < lo <= hi < 1.0):
        raise ConfigError(f"task.workspace.separation must satisfy 0 < min <= max < 1, got {ws.separation!r}")
    yaw = rng.uniform(-ws.direction_spread_rad, ws.direction_spread_rad)
    pitch = rng.uniform(-ws.direction_spread_rad, ws.direction_spread_rad) * 0.5
    if arms == 2:
        p0 = np.asarray(ws.base_position, dtype=float) + rng.uniform(-1, 1, 3) * ws.base_jitter_m
        axis = np.array([1.0, 0.0, 0.0])
    else:
        assert base is not None
        p0 = base.p
        axis = base.R[:, 2]
    d = exp_so3(np.array([0.0, 0.0, yaw])) @ exp_so3(np.array([0.0, pitch, 0.0])) @ axis
    sep = rng.uniform(lo, hi) * length
    R_nom = tangent_frame(d)
    pL = p0 + sep * d
    RL = exp_so3(_random_rotvec(rng, ws.tilt_rad)) @ R_nom
    if arms == 1:
        return [Pose(pL, RL)]
    R0 = exp_so3(_random_rotvec(rng, ws.tilt_rad)) @ R_nom
    return [Pose(p0, R0), Pose(pL, RL)]


def attainable_shape(world, rng: np.random.Generator, task: TaskConfig, length: float, base: Pose | None, tries: int = 25):  # type: ignore[no-untyped-def]
    """(poses, shape): random poses where the true object has a stable equilibrium."""
    last = None
    for _ in range(tries):
        poses = random_poses(rng, task.workspace, length, task.arms, base)
        start, end = world.end_poses(poses)
        try:
            shape = world.equilibrium(start, end)
        except ConvergenceError as err:
            last = err
            continue
        if shape.stable is False:
            continue
        return poses, shape
    raise ConfigError(
        f"no stable equilibrium found for {tries} random poses in task.workspace ({last}); widen or move it"
    )


def initial_error_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(a - b, axis=1)) * 1e3) if a.size else math.nan
