"""What the viewer shows of one cycle: Foxglove messages built from an :class:`IterationRecord`.

Pure functions (no server, no clock): :func:`scene_update` (``foxglove.SceneUpdate``: the measured
markers, the model's control points at Γ̂0, the target points, the model's rod at Γ̂0, the true rod in
simulation, the goal shape, and a line from each marker to its target), :func:`frame_transforms`
(``foxglove.FrameTransforms``: each gripper and its target pose under ``world``) and :func:`numbers`
(the JSON messages of the plottable channels). Positions are in metres in the world frame, exactly the
trace's floats (the protobuf fields are doubles); every entity carries the cycle's iteration in its
metadata (``iteration``) so a client can match a message with its trace row.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from foxglove.messages import (
    Color,
    FrameTransform,
    FrameTransforms,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from dloctl.loop.records import RunSetup

__all__ = [
    "WORLD", "ENTITY_IDS", "json_number", "scene_update", "frame_transforms", "numbers", "rotvec_quaternion", "gripper_frame", "target_frame",
]

WORLD = "world"
# entity id -> (colour r, g, b, a), as the TUI colours them where it has them
ENTITY_IDS = {
    "markers": (0.20, 0.55, 1.00, 1.0),  # measured markers: blue spheres
    "model_points": (1.00, 0.60, 0.10, 1.0),  # the model's control points at Γ̂0: orange spheres
    "target_points": (0.20, 0.85, 0.30, 1.0),  # target points: green spheres
    "model_rod": (1.00, 0.60, 0.10, 1.0),  # the model's rod at Γ̂0: orange line
    "true_rod": (0.75, 0.75, 0.75, 1.0),  # simulation: the true rod, grey line
    "goal_shape": (0.20, 0.85, 0.30, 0.5),  # the goal shape (setup's target_shape), translucent green line
    "errors": (1.00, 0.25, 0.25, 1.0),  # marker -> target, red segments
}
MARKER_DIAMETER_M = 0.008
POINT_DIAMETER_M = 0.006
LINE_THICKNESS_PX = 3.0


def gripper_frame(i: int) -> str:
    return f"gripper_{i}"


def target_frame(i: int) -> str:
    return f"gripper_{i}_target"


def _stamp(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _color(rgba: tuple[float, float, float, float]) -> Color:
    r, g, b, a = rgba
    return Color(r=r, g=g, b=b, a=a)


def _finite_points(points: Sequence[Sequence[float]]) -> list[Sequence[float]]:
    """The points whose three coordinates are finite (a marker not seen this cycle is NaN: not drawn)."""
    return [p for p in points if len(p) == 3 and all(math.isfinite(v) for v in p)]


def _spheres(points: Sequence[Sequence[float]], diameter: float, rgba: tuple[float, float, float, float]) -> list[SpherePrimitive]:
    size, color, orientation = Vector3(x=diameter, y=diameter, z=diameter), _color(rgba), Quaternion(w=1.0)
    return [SpherePrimitive(pose=Pose(position=Vector3(x=p[0], y=p[1], z=p[2]), orientation=orientation), size=size, color=color)
            for p in _finite_points(points)]


def _line(points: Sequence[Sequence[float]], rgba: tuple[float, float, float, float],
          kind: LinePrimitiveLineType = LinePrimitiveLineType.LineStrip) -> LinePrimitive:
    return LinePrimitive(type=kind, pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)), thickness=LINE_THICKNESS_PX,
                         scale_invariant=True, points=[Point3(x=p[0], y=p[1], z=p[2]) for p in points], color=_color(rgba))


def scene_update(rec: Any, target: Sequence[Sequence[float]], goal_shape: Sequence[Sequence[float]] | None, stamp_ns: int) -> SceneUpdate:
    """The scene of cycle ``rec``: one entity per :data:`ENTITY_IDS` key that has something to show
    (each replaces the previous cycle's of the same id; lifetime 0: it stays until replaced).
    ``target``: (n_c, 3) target points [m]; ``goal_shape``: the goal shape's nodes [m] or None."""
    stamp = _stamp(stamp_ns)
    meta = [KeyValuePair(key="iteration", value=str(rec.iteration))]

    def entity(eid: str, **primitives: Any) -> SceneEntity:
        return SceneEntity(timestamp=stamp, frame_id=WORLD, id=eid, metadata=meta, **primitives)

    c = ENTITY_IDS
    out = [
        entity("markers", spheres=_spheres(rec.markers, MARKER_DIAMETER_M, c["markers"])),
        entity("model_points", spheres=_spheres(rec.model_points, POINT_DIAMETER_M, c["model_points"])),
        entity("target_points", spheres=_spheres(target, MARKER_DIAMETER_M, c["target_points"])),
    ]
    if rec.model_shape:
        out.append(entity("model_rod", lines=[_line(rec.model_shape, c["model_rod"])]))
    if rec.true_shape:
        out.append(entity("true_rod", lines=[_line(rec.true_shape, c["true_rod"])]))
    if goal_shape:
        out.append(entity("goal_shape", lines=[_line(goal_shape, c["goal_shape"])]))
    pairs = [(m, t) for m, t in zip(rec.markers, target, strict=False) if len(_finite_points([m, t])) == 2]
    if pairs:
        out.append(entity("errors", lines=[_line([p for pair in pairs for p in pair], c["errors"], LinePrimitiveLineType.LineList)]))
    return SceneUpdate(entities=out)


def rotvec_quaternion(rv: Sequence[float]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of the rotation vector ``rv`` [rad] (axis x angle), w >= 0."""
    x, y, z = float(rv[0]), float(rv[1]), float(rv[2])
    angle = math.sqrt(x * x + y * y + z * z)
    if angle < 1e-12:
        return (0.5 * x, 0.5 * y, 0.5 * z, 1.0)  # first order; normalised below
    s = math.sin(0.5 * angle) / angle
    q = (x * s, y * s, z * s, math.cos(0.5 * angle))
    n = math.sqrt(sum(v * v for v in q))
    return tuple(v / n for v in q)  # type: ignore[return-value]


def _transform(pose: Sequence[float], child: str, stamp: Timestamp) -> FrameTransform:
    qx, qy, qz, qw = rotvec_quaternion(pose[3:6])
    return FrameTransform(timestamp=stamp, parent_frame_id=WORLD, child_frame_id=child,
                          translation=Vector3(x=pose[0], y=pose[1], z=pose[2]), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def frame_transforms(rec: Any, stamp_ns: int) -> FrameTransforms:
    """Each gripper's pose (``gripper_i``) and its target pose (``gripper_i_target``) in ``world``."""
    stamp = _stamp(stamp_ns)
    out = [_transform(g, gripper_frame(i), stamp) for i, g in enumerate(rec.grippers) if len(g) == 6]
    out += [_transform(t, target_frame(i), stamp) for i, t in enumerate(rec.targets) if len(t) == 6]
    return FrameTransforms(transforms=out)


def json_number(v: Any) -> float | None:
    """A JSON number, or null for NaN/inf (a gap in a plot)."""
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def numbers(rec: Any, setup: RunSetup | None) -> dict[str, dict[str, Any]]:
    """The plottable channels' messages of cycle ``rec`` (topic suffix -> JSON object): the errors
    [mm], the stability monitor and the supervisor (what the TUI shows), and the adaptive Jacobian's
    status (its prediction errors; ``{}`` for a Jacobian that does not report one). The tolerance [mm]
    and σ_min threshold come from the trial's ``setup`` (``null`` while it is not known yet)."""
    tolerance_mm, threshold = (setup.tolerance_mm, setup.sigma_threshold) if setup is not None else (None, None)
    head = {"iteration": int(rec.iteration), "time_s": json_number(rec.time_s)}
    jac = {k: (json_number(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v)
           for k, v in dict(rec.jacobian_status).items() if isinstance(v, (int, float, bool, str))}
    return {
        "errors": {**head, "mean_mm": json_number(rec.mean_error_mm), "max_mm": json_number(rec.max_error_mm),
                   "tolerance_mm": json_number(tolerance_mm), "errors_mm": [json_number(e) for e in rec.errors_mm]},
        "stability": {**head, "sigma_min": json_number(rec.sigma_min), "sigma_threshold": json_number(threshold),
                      "fold_margin": json_number(rec.fold_margin), "fold_guarded": bool(rec.fold_guarded), "fold_barrier": bool(rec.fold_barrier),
                      "cosine": json_number(rec.cosine), "speed_scale": json_number(rec.speed_scale), "gain": json_number(rec.gain),
                      "held": bool(rec.held), "hold_reason": str(rec.hold_reason), "supervisor": str(rec.supervisor), "event": str(rec.event)},
        "jacobian": {**head, **jac},
    }
