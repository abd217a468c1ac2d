"""What the twin knows and dloctl must measure: the cell's frames (4x4 transforms, R maps local to the
frame on the left, metres).

- W: dloctl's world, z up (gravity (0, 0, -g)); the cable's task lives there (``task.workspace``).
- M: Motive's frame, y up (its ground plane). W_T_M = (R_z(yaw) Y_UP_TO_Z_UP, t): the world is *defined*
  by the mocap (perception.params.rotation / translation_m), so W_T_M is printed, not hidden.
- O_i: arm i's base. The twin has a *nominal* W_T_O_i (what a tape measure gives, printed) and the
  *true* one, off by a few centimetres and degrees (hidden: ``dloctl calibrate`` measures it).
- F_i: arm i's flange; EE: libfranka's end effector, F_T_EE = the Franka Hand's TCP (franky-sim's).
- G_i: the rod end arm i holds, F_T_G = the hand's TCP (the gripper's geometry: known, the franka
  plugin's default ``grasp_offset``).
- B_i: the rigid body of markers on arm i's gripper, F_T_B_i hidden (calibrated); its markers are
  fixed points in B.

The arms stand on either side of the cable so that each can hold its end with the hand horizontal and
its tangent along the task's +x: arm s0's base behind-right of s = 0, arm sL's behind-left of s = L,
each turned by 45 deg towards its end. Their MuJoCo scene positions are unrelated (franky-sim reports
each arm in its own base frame; the scene only keeps the arms apart).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dloctl.natnet.server import Y_UP_TO_Z_UP
from dloctl.rod.so3 import exp_so3, log_so3
from dloctl.twin.handeye import inverse, transform

__all__ = ["ArmTruth", "CellTruth", "make_truth", "HAND_TCP_T", "pose6", "from_pose6", "random_rotation"]

HAND_TCP_T = transform(exp_so3(np.array([0.0, 0.0, -math.pi / 4])), np.array([0.0, 0.0, 0.1034]))
"""F_T_EE of the Franka Hand (and of franky-sim): 0.1034 m along the flange's z, -45 deg about it."""

REACH_M = 0.45  # horizontal offset of each end from its arm's base, along and across the cable [m]
BASE_BELOW_M = 0.25  # the bases stand this far below the cable's plane [m]
BASE_ERROR_M = 0.02  # the true bases are off the nominal ones by up to this per axis [m]
BASE_ERROR_RAD = 0.035  # and turned by up to this (2 deg) [rad]


def pose6(T: np.ndarray) -> list[float]:
    """[x, y, z, rx, ry, rz] (m, rotation vector) of a transform."""
    return [float(v) for v in np.r_[T[:3, 3], log_so3(T[:3, :3])]]


def from_pose6(v: Any) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    return transform(exp_so3(a[3:]), a[:3])


def random_rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return exp_so3(axis / np.linalg.norm(axis) * rng.uniform(0.0, max_angle))


@dataclass
class ArmTruth:
    """One arm of the cell."""

    holds: str  # "s0" or "sL"
    W_T_O: np.ndarray  # the true base pose (hidden)
    W_T_O_nominal: np.ndarray  # what the user is told
    F_T_B: np.ndarray  # the rigid body on the flange (hidden)
    body_markers: np.ndarray  # (k, 3) marker positions in B [m]
    F_T_G: np.ndarray = field(default_factory=lambda: HAND_TCP_T.copy())

    def to_dict(self) -> dict[str, Any]:
        return {"holds": self.holds, "W_T_O": pose6(self.W_T_O), "W_T_O_nominal": pose6(self.W_T_O_nominal),
                "F_T_B": pose6(self.F_T_B), "F_T_G": pose6(self.F_T_G), "body_markers": self.body_markers.tolist()}


@dataclass
class CellTruth:
    """The frames of the twin (module doc)."""

    W_T_M: np.ndarray
    arms: list[ArmTruth]

    def to_dict(self) -> dict[str, Any]:
        return {"W_T_M": pose6(self.W_T_M), "W_T_M_rotation": self.W_T_M[:3, :3].ravel().tolist(),
                "W_T_M_translation": self.W_T_M[:3, 3].tolist(), "arms": [a.to_dict() for a in self.arms]}

    def dumps(self) -> str:
        return json.dumps(self.to_dict(), indent=1)


def _nominal_base(end: np.ndarray, side: float) -> np.ndarray:
    """A base REACH_M behind and REACH_M to the side (``side`` = -1: right, +1: left) of ``end``, below
    it, turned to face it."""
    yaw = -side * math.pi / 4
    p = end + np.array([-REACH_M, side * REACH_M, -BASE_BELOW_M])
    return transform(exp_so3(np.array([0.0, 0.0, yaw])), p)


def make_truth(rng: np.random.Generator, arms: int, s0: np.ndarray, sL: np.ndarray) -> CellTruth:
    """The cell for one or two arms holding ends near ``s0`` / ``sL`` (world, [m]); one arm holds sL."""
    yaw_m = rng.uniform(-math.pi, math.pi)
    W_T_M = transform(exp_so3(np.array([0.0, 0.0, yaw_m])) @ Y_UP_TO_Z_UP, np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), -0.8]))
    ends = [("s0", s0, -1.0), ("sL", sL, 1.0)] if arms == 2 else [("sL", sL, 1.0)]
    out = []
    for holds, end, side in ends:
        nominal = _nominal_base(end, side)
        err = transform(random_rotation(rng, BASE_ERROR_RAD), rng.uniform(-BASE_ERROR_M, BASE_ERROR_M, 3))
        # a rigid body of 4 markers on a plate clamped to the flange, 4-8 cm off its axis, turned anyhow
        off = rng.normal(size=2)
        off *= rng.uniform(0.04, 0.08) / np.linalg.norm(off)
        F_T_B = transform(random_rotation(rng, math.pi), np.array([off[0], off[1], rng.uniform(0.0, 0.04)]))
        markers = np.array([[0.0, 0.0, 0.0], [0.045, 0.0, 0.0], [0.0, 0.03, 0.0], [0.02, -0.015, 0.025]])  # asymmetric, as Motive needs
        markers -= markers.mean(axis=0)
        out.append(ArmTruth(holds, nominal @ err, nominal, F_T_B, markers))
    return CellTruth(W_T_M, out)


def ee_target(arm: ArmTruth, W_T_G: np.ndarray) -> np.ndarray:
    """O_T_EE that puts the rod end at W_T_G: inv(W_T_O) W_T_G inv(F_T_G) F_T_EE."""
    return inverse(arm.W_T_O) @ W_T_G @ inverse(arm.F_T_G) @ HAND_TCP_T
