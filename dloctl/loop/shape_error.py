"""The whole shape's error, not only the markers': final vs target rod, where the target shape is known.

In simulation the target is an equilibrium of the true object (an attainable target), so its whole
shape is known; the markers reaching their targets does not mean the rest of the rod did (3 markers
leave 3 of the 12 gripper coordinates free). Nodes are compared at the same relative arclength
(``n`` evenly spaced grid nodes of each shape), world frame; end angles are the rotation angle of
R_final R_targetᵀ at s = 0 and s = L (R maps the rod's local frame to the world, tangent local z).

A shape is either a Cosserat :class:`~dloctl.rod.ivp.RodShape` (``R`` (N+1, 3, 3) at every node) or
one that carries only its end poses, ``start`` and ``end`` (``p``, ``R``), as der_rod's ``DerShape``
does (its rows are the clamp points and the interior nodes, evenly spaced in between).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np

from dloctl.rod.so3 import log_so3
from dloctl.targets import SHAPE_ROWS

__all__ = ["whole_shape_error", "pose_errors", "end_rotations", "node_rows", "SHAPE_ERROR_NODES"]

SHAPE_ERROR_NODES = SHAPE_ROWS  # the nodes a whole shape is written with (shapes.json, a target file) and compared at


@lru_cache(maxsize=32)
@lru_cache(maxsize=64)
def node_rows(rows: int, n: int) -> np.ndarray:
    """Indices (n,) of ``n`` evenly spaced rows of ``rows`` (first and last included), read-only: the
    same relative arclength on two grids of different sizes (a shape's p has one row per node). Kept per
    (rows, n): every cycle's record asks for the same ones."""
    idx = np.linspace(0, rows - 1, n).round().astype(int)
    idx.flags.writeable = False
    return idx


def _nodes(shape: Any, n: int) -> np.ndarray:
    return node_rows(int(shape.p.shape[0]), n)


def end_rotations(shape: Any) -> tuple[np.ndarray, np.ndarray]:
    """The (3, 3) local-to-world rotations of a shape's s = 0 and s = L ends: its ``R`` rows when it
    has them (a Cosserat shape), else its ``start`` and ``end`` poses' ``R`` (a discrete rod's clamps)."""
    R = getattr(shape, "R", None)
    if R is not None:
        return R[0], R[-1]
    return shape.start.R, shape.end.R


def pose_errors(a: Any, b: Any) -> tuple[float, float]:
    """(position error [mm], rotation angle [deg]) of pose ``a`` against pose ``b`` (``p`` [m], ``R``; one
    frame): |p_a − p_b| and the angle of R_a R_bᵀ."""
    return float(np.linalg.norm(np.asarray(a.p) - np.asarray(b.p))) * 1e3, _angle_deg(np.asarray(a.R), np.asarray(b.R))


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """The rotation angle [deg] of Ra Rbᵀ."""
    return math.degrees(float(np.linalg.norm(log_so3(Ra @ Rb.T))))


def whole_shape_error(final: Any, target: Any, n: int = SHAPE_ERROR_NODES) -> dict[str, Any]:
    """Node-wise mean and max distance [mm] between two rod shapes (``p`` (N+1, 3); end rotations as
    :func:`end_rotations` reads them), each end's position error [mm] and rotation angle [deg]
    (s = 0, s = L)."""
    i, j = _nodes(final, n), _nodes(target, n)
    d = np.linalg.norm(final.p[i] - target.p[j], axis=1) * 1e3
    ends_p = [float(np.linalg.norm(final.p[a] - target.p[b]) * 1e3) for a, b in ((0, 0), (-1, -1))]
    ends_r = [_angle_deg(Rf, Rt) for Rf, Rt in zip(end_rotations(final), end_rotations(target), strict=True)]
    return {"shape_error_mean_mm": float(d.mean()), "shape_error_max_mm": float(d.max()),
            "end_position_error_mm": ends_p, "end_angle_error_deg": ends_r}
