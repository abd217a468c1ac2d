"""The record builder: one cycle's :class:`IterationRecord` from its read, its update and write, and
what the loop carries (the trace's layout is :class:`IterationRecord`'s: world frame, [m], [mm], [s]).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from dloctl.contracts import EquilibriumShape, Pose
from dloctl.loop.records import IterationRecord
from dloctl.loop.shape_error import SHAPE_ERROR_NODES, node_rows
from dloctl.loop.state import Acted, LoopState, Sensed
from dloctl.loop.task import SHAPE_NODES
from dloctl.rod import Gamma0
from dloctl.rod.so3 import log_so3

__all__ = ["pose_list", "gamma_list", "shape_points", "build_record", "target_nodes"]


def pose_list(p: Pose) -> list[float]:
    """[x, y, z, rx, ry, rz]: position [m] and rotation vector [rad]."""
    return [*p.p.tolist(), *log_so3(p.R).tolist()]


def gamma_list(g: Gamma0) -> list[float]:
    """Γ0 as p0 (3) [m], rotation vector of R0 (3) [rad], n0 (3) [N], m0 (3) [N m]."""
    return [*g.p0.tolist(), *log_so3(g.R0).tolist(), *g.n0.tolist(), *g.m0.tolist()]


def shape_points(shape: EquilibriumShape, n: int = SHAPE_ERROR_NODES) -> list[list[float]]:
    """``n`` evenly spaced node positions of a rod shape (for setup.json / shapes.json and plots) [m]."""
    return shape.p[node_rows(int(shape.p.shape[0]), n)].tolist()


def target_nodes(target_shape: Any) -> np.ndarray | None:
    """The target shape's ``SHAPE_NODES`` nodes (the rows a record's true shape has) [m], or None when the
    target shape is not known (a target given by points, or a file without its shape on hardware)."""
    return None if target_shape is None else np.asarray(target_shape.p[node_rows(int(target_shape.p.shape[0]), SHAPE_NODES)], dtype=float)


def build_record(st: LoopState, seen: Sensed, done: Acted, *, wall_s: float, simulated: bool, world_shape: EquilibriumShape | None,
                 stiffness_scale: float, jacobian_status: dict[str, Any], target: np.ndarray | None = None) -> IterationRecord:
    """The record of cycle ``st.k``. ``wall_s``: wall time since the run started [s]; ``simulated``: the
    loop's clock is simulated (no wall-clock command stamp); ``world_shape``: the simulated object's
    shape after the command (None on hardware); ``target``: :func:`target_nodes` of the target shape
    (None: unknown), for the cycle's whole-shape error."""
    held = bool(seen.hold_reason)
    frame, step = seen.frame, done.step
    true_nodes = None if world_shape is None else world_shape.p[node_rows(int(world_shape.p.shape[0]), SHAPE_NODES)]
    if true_nodes is not None and target is not None:
        d = true_nodes - target  # np.linalg.norm(d, axis=1)'s arithmetic (sqrt of the row sums of d * d), without its overhead
        shape_max = float(np.sqrt((d * d).sum(axis=1)).max()) * 1e3
    else:
        shape_max = math.nan
    return IterationRecord(
        iteration=st.k, time_s=seen.now, wall_s=wall_s, errors_mm=seen.errors.tolist(),
        mean_error_mm=st.mean, max_error_mm=st.maxe,
        gamma_hat=gamma_list(st.gamma_hat) if st.gamma_hat is not None else [],
        gamma_next=gamma_list(st.gamma_next) if st.gamma_next is not None and not held else [],
        grippers=[pose_list(g) for g in seen.grippers], targets=[pose_list(t) for t in st.targets_out],
        gripper_rotations=[np.asarray(g.R, dtype=float).reshape(-1).tolist() for g in seen.grippers],
        model_shape=[] if step.model_shape is None else np.round(step.model_shape, 7).tolist(),
        true_shape=np.round(true_nodes, 7).tolist() if true_nodes is not None else [], shape_error_max_mm=shape_max,
        commands=np.asarray(done.twists).tolist(), sigma_min=done.sigma_min, cosine=done.cosine, gain=seen.gain,
        held=held, hold_reason=seen.hold_reason, frames_dropped=frame.dropped, timing_ms=done.timing,
        markers=frame.markers.tolist(), model_points=np.asarray(step.model_pts).tolist(), event=done.event,
        frame_latency_ms=float(frame.latency_s) * 1e3, command_latency_ms=done.command_latency_ms,
        frame_number=int(frame.frame_number),
        command_sent_s=done.t_sent if done.t_sent is not None and not simulated else math.nan,
        updated=done.updated, frame_seq=frame.seq, frame_age_s=seen.stale, supervisor=done.sup_notes,
        speed_scale=done.speed_scale, fold_margin=step.fold_h, fold_guarded=step.fold_active,
        fold_barrier=step.fold_barrier, stiffness_scale=stiffness_scale, wrenches=done.wrenches,
        robot_status=done.robot_status, jacobian_status=jacobian_status, servo=step.servo,
        response=step.response,
    )
