"""Inverse kinematics of a franky-sim FR3, to place the simulated arms before their servers start.

The twin puts each arm where the task's initial shape needs its rod end (the arms never have to
carry the cable across the workspace first). Damped least squares on the TCP pose (O_T_EE, base frame
O) with franky-sim's own kinematics (pinocchio: ``robot.kinematics(q)`` and the LOCAL_WORLD_ALIGNED
Jacobian from ``robot.d_kinematics(q, e_j)``), inside the FR3's joint limits.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dloctl.errors import ConfigError
from dloctl.rod.so3 import log_so3

__all__ = ["FR3_Q_MIN", "FR3_Q_MAX", "solve_ik", "fk"]

# FR3 joint limits [rad] (Franka's FR3 datasheet), shrunk by 0.05 rad so the start is not on a limit
FR3_Q_MIN = np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]) + 0.05
FR3_Q_MAX = np.array([2.7437, 1.7837, 2.9007, -0.1518, 2.8065, 4.5169, 3.0159]) - 0.05
# a start with the hand horizontal and forward, the elbow up: the seed that reaches the twin's poses
Q_HORIZONTAL = np.array([0.0, -0.2, 0.0, -2.2, 0.0, 2.0, 0.785])


def fk(robot: Any, q: np.ndarray) -> np.ndarray:
    """O_T_EE (4x4) of joint positions q."""
    return np.asarray(robot.kinematics(np.asarray(q, dtype=float)).homogeneous, dtype=float)


def solve_ik(robot: Any, target: np.ndarray, seeds: list[np.ndarray] | None = None, tol_m: float = 1e-6,
             iterations: int = 300) -> np.ndarray:
    """Joint positions (7,) whose TCP pose is ``target`` (O_T_EE, 4x4) within ``tol_m`` and 10 x tol_m
    rad. Raises ConfigError if no seed converges (the pose is out of the arm's reach)."""
    best_err = np.inf
    for seed in seeds or [Q_HORIZONTAL, np.array([0.0, 0.0, 0.0, -1.57, 0.0, 1.57, 0.785])]:
        q = np.clip(np.asarray(seed, dtype=float).copy(), FR3_Q_MIN, FR3_Q_MAX)
        for _ in range(iterations):
            T = fk(robot, q)
            e = np.r_[target[:3, 3] - T[:3, 3], log_so3(target[:3, :3] @ T[:3, :3].T)]
            if np.linalg.norm(e[:3]) < tol_m and np.linalg.norm(e[3:]) < 10 * tol_m:
                return q
            J = np.column_stack([robot.d_kinematics(q, np.eye(7)[j]) for j in range(7)])
            lam = 1e-4 + 0.1 * float(e @ e)
            dq = J.T @ np.linalg.solve(J @ J.T + lam * np.eye(6), e)
            step = float(np.abs(dq).max())
            if step > 0.2:
                dq *= 0.2 / step
            q = np.clip(q + dq, FR3_Q_MIN, FR3_Q_MAX)
        err = float(np.linalg.norm(e))
        if err < best_err:
            best_err = err
    raise ConfigError(f"twin: an arm cannot reach its rod end (pose error {best_err:.3g} after IK from every seed); the task's "
                      "workspace is outside the cell's layout")
