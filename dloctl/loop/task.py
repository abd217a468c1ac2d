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
from dloctl.rod.so3 import exp_so3, log_so3

__all__ = ["pose_from_list", "random_poses", "attainable_shape", "tangent_frame", "carry", "target_poses"]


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


def target_poses(rng: np.random.Generator, ws: WorkspaceConfig, length: float, initial: list[Pose], base: Pose | None) -> list[Pose] | None:
    """Random target poses near ``initial`` (see WorkspaceConfig), None if the grippers would end
    farther apart than ``max_separation`` x L."""
    lo, hi = ws.target_translation_m
    out = []
    for p in initial:
        d = rng.normal(size=3)
        d *= rng.uniform(lo, hi) / np.linalg.norm(d)
        out.append(Pose(p.p + d, exp_so3(_random_rotvec(rng, ws.target_rotation_rad)) @ p.R))
    a = out[0].p if len(out) == 2 else (base.p if base is not None else out[0].p)
    if float(np.linalg.norm(out[-1].p - a)) > ws.max_separation * length:
        return None
    return out


def attainable_shape(world, rng: np.random.Generator, task: TaskConfig, length: float, base: Pose | None, tries: int = 25):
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


def carry(world, poses_from: list[Pose], shape, poses_to: list[Pose], step_m: float = 0.01, step_rad: float = 0.05):
    """The equilibrium reached by moving the grippers from ``poses_from`` (object in ``shape``) to
    ``poses_to`` along straight lines and geodesics, warm-starting each small step — the shape the real
    object would take, on the same branch. Returns None when the path snaps (a warm start fails, or the
    shape jumps by much more than the grippers moved)."""
    dp = max(float(np.linalg.norm(b.p - a.p)) for a, b in zip(poses_from, poses_to, strict=False))
    dr = max(float(np.linalg.norm(log_so3(b.R @ a.R.T))) for a, b in zip(poses_from, poses_to, strict=False))
    n = max(1, int(math.ceil(max(dp / step_m, dr / step_rad))))
    current = shape
    for i in range(1, n + 1):
        t = i / n
        poses = [
            Pose(a.p + t * (b.p - a.p), exp_so3(t * log_so3(b.R @ a.R.T)) @ a.R) for a, b in zip(poses_from, poses_to, strict=False)
        ]
        start, end = world.end_poses(poses)
        try:
            nxt = world.equilibrium(start, end, current)
        except ConvergenceError:
            return None
        jump = float(np.abs(nxt.p - current.p).max())
        if jump > 5.0 * max(step_m, step_rad * world.model.length) + 0.01:
            return None
        current = nxt
    return current


def initial_error_mm(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(a - b, axis=1)) * 1e3) if a.size else math.nan
