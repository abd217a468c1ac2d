"""The twin's Motive: the cable's markers (as :class:`~dloctl.natnet.server.MotiveEmulator` sends them)
plus one tracked rigid body per gripper, each with its pose (position, quaternion x y z w) and its
labeled markers (model id = the body's id), in Motive's frame M, as Motive streams a rigid body.

Quaternions: q = (x, y, z, w) of R = M_R_B, w >= 0 (:func:`quaternion`, :func:`rotation`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from dloctl.natnet.frames import LabeledMarkers, RigidBodies
from dloctl.natnet.modeldef import ModelDef, RigidBodyDescription, RigidBodyMarker
from dloctl.natnet.protocol import FrameOfData
from dloctl.natnet.server import MotiveEmulator

__all__ = ["TwinMotive", "Body", "quaternion", "rotation", "BODY_ID_BASE"]

BODY_ID_BASE = 1  # rigid body i (grippers in the robot config's order) has Motive id BODY_ID_BASE + i
_MODEL_SOLVED = 0x0C  # labeled-marker params: model solved, has model


def quaternion(R: np.ndarray) -> np.ndarray:
    """(x, y, z, w) of a rotation matrix, w >= 0."""
    t = float(np.trace(R))
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
        q = np.zeros(4)
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
        q[3] = (R[k, j] - R[j, k]) / s
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def rotation(q: np.ndarray) -> np.ndarray:
    """The rotation matrix of a quaternion (x, y, z, w) (normalised first)."""
    x, y, z, w = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@dataclasses.dataclass
class Body:
    """A rigid body: its name, its markers in its own frame B (k, 3) [m] and ``pose()`` -> W_T_B (4x4)."""

    name: str
    markers: np.ndarray
    pose: Callable[[], np.ndarray]


class TwinMotive(MotiveEmulator):
    """:class:`MotiveEmulator` with rigid bodies (module doc). ``bodies`` are streamed in order with ids
    ``BODY_ID_BASE + i``; ``hidden`` (a set of body indices) stops streaming those (an occluded body)."""

    def __init__(self, source: Callable[[], np.ndarray], bodies: list[Body], **kwargs: Any) -> None:
        super().__init__(source, **kwargs)
        self.bodies = list(bodies)
        self.hidden: set[int] = set()

    def model_def(self) -> ModelDef:
        base = super().model_def()
        descs = [RigidBodyDescription(b.name, BODY_ID_BASE + i, -1, (0.0, 0.0, 0.0),
                                      tuple(RigidBodyMarker((float(p[0]), float(p[1]), float(p[2])), k + 1, f"{b.name}_{k + 1}")
                                            for k, p in enumerate(b.markers)))
                 for i, b in enumerate(self.bodies)]
        return ModelDef(tuple(base.descriptions) + tuple(descs))

    def _body_frames(self) -> tuple[RigidBodies, np.ndarray, np.ndarray]:
        """The bodies' records and their markers' (ids, positions) in M, now."""
        ids, pos, quat, mids, mpos = [], [], [], [], []
        for i, b in enumerate(self.bodies):
            if i in self.hidden:
                continue
            W_T_B = b.pose()
            R_MB = self.R.T @ W_T_B[:3, :3]
            p_MB = self.R.T @ (W_T_B[:3, 3] - self.t)
            ids.append(BODY_ID_BASE + i)
            pos.append(p_MB)
            quat.append(quaternion(R_MB))
            for k, m in enumerate(b.markers):
                mids.append(((BODY_ID_BASE + i) << 16) + k + 1)
                mpos.append(p_MB + R_MB @ m)
        bodies = RigidBodies.build(ids, np.reshape(pos, (-1, 3)), np.reshape(quat, (-1, 4)), np.full(len(ids), 1e-4))
        return bodies, np.asarray(mids, dtype=np.int64), np.reshape(mpos, (-1, 3))

    def _send(self, frame: FrameOfData, number: int, world: np.ndarray) -> None:
        # MotiveEmulator builds the cable's part of the frame; the bodies are added here, just before it
        # goes out (the emulator has one optional foreign body, without orientation)
        if self.bodies:
            bodies, mids, mpos = self._body_frames()
            lm = frame.labeled_markers
            k = len(mids)
            labeled = LabeledMarkers.build(np.concatenate([lm.ids.astype(np.int64), mids]), np.vstack([lm.positions, mpos]),
                                           np.concatenate([lm.sizes, np.full(k, 0.014)]),
                                           np.concatenate([lm.records["params"], np.full(k, _MODEL_SOLVED)]),
                                           np.concatenate([lm.records["residual"], np.full(k, 2e-4)]))
            frame = dataclasses.replace(frame, rigid_bodies=bodies, labeled_markers=labeled)
        super()._send(frame, number, world)
