"""The topics of a dloctl bag and the messages one control cycle becomes.

Frames: everything is in ``world`` (the loop's world frame); ``/tf`` carries world -> ``gripper_<i>``.
Gripper ``i`` is the i-th entry of the record's lists: with two arms 0 holds s = 0 and 1 holds s = L,
with one arm 0 holds s = L. Stamps: bag time = the recording's epoch (wall clock at its start) + the
loop's ``time_s``, in ns; the header stamps are the same instant.

=========================  ===================================  ==========================================
topic                      type                                 what
=========================  ===================================  ==========================================
``/dloctl/config``         ``std_msgs/msg/String``              resolved run config (YAML), once at start
``/dloctl/setup``          ``std_msgs/msg/String``              ``setup.json`` (JSON), once at start
``/dloctl/target``         ``geometry_msgs/msg/PoseArray``      target marker positions, once at start
``/dloctl/summary``        ``std_msgs/msg/String``              ``summary.json`` (JSON), once at the end
``/dloctl/record``         ``dloctl_msgs/msg/Record``           the whole IterationRecord (lossless)
``/tf``                    ``tf2_msgs/msg/TFMessage``           world -> gripper_i
``/dloctl/gripper_i/pose``   ``geometry_msgs/msg/PoseStamped``  measured gripper pose
``/dloctl/gripper_i/target`` ``geometry_msgs/msg/PoseStamped``  the law's target pose
``/dloctl/gripper_i/twist_cmd`` ``geometry_msgs/msg/TwistStamped``  commanded twist (after the supervisor)
``/dloctl/gripper_i/wrench`` ``geometry_msgs/msg/WrenchStamped``  measured wrench (if the robot measures)
``/dloctl/markers``        ``geometry_msgs/msg/PoseArray``      measured markers (NaN: not seen)
``/dloctl/shapes``         ``visualization_msgs/msg/MarkerArray``  measured / model / target polylines
``/dloctl/gamma_hat``      ``dloctl_msgs/msg/Gamma0``           Γ̂0,k
``/dloctl/gamma_next``     ``dloctl_msgs/msg/Gamma0``           Γ0,k+1
``/dloctl/errors``         ``dloctl_msgs/msg/Errors``           per-marker errors [mm]
``/dloctl/stability``      ``dloctl_msgs/msg/Stability``        σ_min, fold margin, cosine, gain, supervisor
``/dloctl/timing``         ``dloctl_msgs/msg/Timing``           time per phase [ms], period [s]
``/dloctl/events``         ``dloctl_msgs/msg/Event``            loop events (only cycles that have one)
=========================  ===================================  ==========================================
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import orjson

from dloctl.bag.cdr import Cdr, Prefixes
from dloctl.bag.types import msgtype, typestore
from dloctl.jsonio import json_default

__all__ = [
    "WORLD", "T_CONFIG", "T_SETUP", "T_TARGET", "T_SUMMARY", "T_RECORD", "T_TF", "T_MARKERS", "T_SHAPES",
    "T_GAMMA_HAT", "T_GAMMA_NEXT", "T_ERRORS", "T_STABILITY", "T_TIMING", "T_EVENTS", "gripper_topic",
    "stamp_ns", "setup_target", "start_messages", "cycle_messages", "end_messages", "rotvec_to_quaternion", "Message", "record_json",
]

WORLD = "world"
T_CONFIG, T_SETUP, T_TARGET, T_SUMMARY = "/dloctl/config", "/dloctl/setup", "/dloctl/target", "/dloctl/summary"
T_RECORD, T_TF, T_MARKERS, T_SHAPES = "/dloctl/record", "/tf", "/dloctl/markers", "/dloctl/shapes"
T_GAMMA_HAT, T_GAMMA_NEXT, T_ERRORS = "/dloctl/gamma_hat", "/dloctl/gamma_next", "/dloctl/errors"
T_STABILITY, T_TIMING, T_EVENTS = "/dloctl/stability", "/dloctl/timing", "/dloctl/events"

Message = tuple[str, str, Any]  # (topic, ROS 2 type name, message object)

_STRING, _POSE_ARRAY = "std_msgs/msg/String", "geometry_msgs/msg/PoseArray"


def gripper_topic(i: int, what: str) -> str:
    """``/dloctl/gripper_<i>/<what>`` (what: pose, target, twist_cmd, wrench)."""
    return f"/dloctl/gripper_{i}/{what}"


def stamp_ns(epoch_ns: int, time_s: float) -> int:
    """Bag time [ns] of loop time ``time_s`` [s] in a recording that started at ``epoch_ns``."""
    return int(epoch_ns) + (round(time_s * 1e9) if math.isfinite(time_s) else 0)


def rotvec_to_quaternion(r: Sequence[float]) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation vector [rad]."""
    rx, ry, rz = (float(v) for v in r)
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        return 0.5 * rx, 0.5 * ry, 0.5 * rz, 1.0  # first order: sin(a/2)/a -> 1/2
    s = math.sin(0.5 * angle) / angle
    return rx * s, ry * s, rz * s, math.cos(0.5 * angle)


class _Types:
    """The typestore's message classes, looked up once."""

    def __init__(self) -> None:
        t = typestore().types
        self.Time, self.Header, self.String = t["builtin_interfaces/msg/Time"], t["std_msgs/msg/Header"], t["std_msgs/msg/String"]
        self.Duration, self.Color = t["builtin_interfaces/msg/Duration"], t["std_msgs/msg/ColorRGBA"]
        self.Point, self.Quaternion, self.Vector3 = t["geometry_msgs/msg/Point"], t["geometry_msgs/msg/Quaternion"], t["geometry_msgs/msg/Vector3"]
        self.Pose, self.PoseStamped, self.PoseArray = t["geometry_msgs/msg/Pose"], t["geometry_msgs/msg/PoseStamped"], t[_POSE_ARRAY]
        self.Twist, self.TwistStamped = t["geometry_msgs/msg/Twist"], t["geometry_msgs/msg/TwistStamped"]
        self.Wrench, self.WrenchStamped = t["geometry_msgs/msg/Wrench"], t["geometry_msgs/msg/WrenchStamped"]
        self.Transform, self.TransformStamped, self.TFMessage = (
            t["geometry_msgs/msg/Transform"], t["geometry_msgs/msg/TransformStamped"], t["tf2_msgs/msg/TFMessage"])
        self.Marker, self.MarkerArray = t["visualization_msgs/msg/Marker"], t["visualization_msgs/msg/MarkerArray"]
        self.CompressedImage, self.MeshFile = t["sensor_msgs/msg/CompressedImage"], t["visualization_msgs/msg/MeshFile"]
        self.identity = self.Quaternion(0.0, 0.0, 0.0, 1.0)

    def header(self, ns: int) -> Any:
        return self.Header(self.Time(ns // 1_000_000_000, ns % 1_000_000_000), WORLD)

    def pose(self, v: Sequence[float]) -> Any:
        return self.Pose(self.Point(float(v[0]), float(v[1]), float(v[2])), self.Quaternion(*rotvec_to_quaternion(v[3:6])))

    def point_poses(self, points: Sequence[Sequence[float]]) -> list[Any]:
        return [self.Pose(self.Point(float(p[0]), float(p[1]), float(p[2])), self.identity) for p in points]

    def polyline(self, header: Any, ns: str, points: Sequence[Sequence[float]], rgb: tuple[float, float, float]) -> Any:
        """A LINE_STRIP marker through ``points`` [m] (rows with NaN left out), 4 mm wide."""
        pts = [self.Point(float(p[0]), float(p[1]), float(p[2])) for p in points if all(math.isfinite(c) for c in p)]
        return self.Marker(
            header=header, ns=ns, id=0, type=4, action=0, pose=self.Pose(self.Point(0.0, 0.0, 0.0), self.identity),
            scale=self.Vector3(0.004, 0.0, 0.0), color=self.Color(*rgb, 1.0), lifetime=self.Duration(0, 0), frame_locked=False,
            points=pts, colors=[], texture_resource="", texture=self.CompressedImage(self.header(0), "", np.zeros(0, np.uint8)),
            uv_coordinates=[], text="", mesh_resource="", mesh_file=self.MeshFile("", np.zeros(0, np.uint8)),
            mesh_use_embedded_materials=False,
        )


_T: _Types | None = None


def _types() -> _Types:
    global _T
    if _T is None:
        _T = _Types()
    return _T


def _f(v: Any) -> float:
    return math.nan if v is None else float(v)


def setup_target(setup: Mapping[str, Any]) -> list[list[float]]:
    """The target marker positions (n_c, 3) [m], world frame, of setup.json's mapping (``RunSetup.target``;
    [] when it has none). The bag's modules read setup.json as its mapping, not as the loop's
    ``RunSetup``: plugins reach them through :mod:`dloctl.bag.reader` and may not import the loop
    (import contract), and ``/dloctl/setup`` is the file as written. This is the one place they read a
    key of it."""
    target = setup.get("target")
    return list(target) if target else []


def start_messages(config_yaml: str, setup: Mapping[str, Any], epoch_ns: int) -> list[Message]:
    """The messages of a recording's start: config, setup (setup.json's mapping, see
    :func:`setup_target`) and target (stamped ``epoch_ns``)."""
    T = _types()
    header = T.header(epoch_ns)
    out: list[Message] = [(T_CONFIG, _STRING, T.String(config_yaml)), (T_SETUP, _STRING, T.String(json.dumps(setup)))]
    target = setup_target(setup)
    out.append((T_TARGET, _POSE_ARRAY, T.PoseArray(header, T.point_poses(target))))
    return out


def end_messages(summary: dict[str, Any]) -> list[Message]:
    """The message of a recording's end: the summary."""
    return [(T_SUMMARY, _STRING, _types().String(json.dumps(summary)))]


def record_json(rec: Any) -> str:
    """The JSON of a record: an IterationRecord's fields as they are, or an on-disk row as it is;
    non-finite numbers as ``null``, floats in their shortest round-trip form (bit-identical when read
    back). The reader adds the flattened columns (:func:`dloctl.bag.reader.normalize_row`)."""
    return orjson.dumps(rec if isinstance(rec, dict) else vars(rec), default=json_default,
                        option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS).decode("utf-8")


_D6, _D7, _D12, _U32 = struct.Struct("<6d"), struct.Struct("<7d"), struct.Struct("<12d"), struct.Struct("<I")


def _pose_cdr(h: Prefixes, v: Sequence[Any]) -> bytes:
    return h.h8 + _D7.pack(_f(v[0]), _f(v[1]), _f(v[2]), *rotvec_to_quaternion([_f(c) for c in v[3:6]]))


def _points_cdr(h: Prefixes, points: Sequence[Sequence[Any]]) -> bytes:
    # h4 + count ends 8-aligned (the header's 18 bytes + 2 + 4 = 24), so the poses follow unpadded
    return h.h4 + _U32.pack(len(points)) + b"".join(_D7.pack(_f(p[0]), _f(p[1]), _f(p[2]), 0.0, 0.0, 0.0, 1.0) for p in points)


def cycle_messages(rec: Any, ns: int, target: Sequence[Sequence[float]], shapes: bool = True) -> list[Message]:
    """The messages of one control cycle at bag time ``ns``, from its IterationRecord or its on-disk row
    (:func:`dloctl.loop.records.to_row`); ``shapes``: also the MarkerArray (decimated by the writer).
    Payloads are CDR bytes (:mod:`dloctl.bag.cdr`), the MarkerArray a message object."""
    get: Any = rec.get if isinstance(rec, dict) else (lambda key, default=None: getattr(rec, key, default))
    k = int(get("iteration"))
    h = Prefixes(ns, WORLD)
    out: list[Message] = [(T_RECORD, msgtype("Record"), bytes(Cdr(h.h4).u32(k).u32(int(get("schema_version", 1) or 1))
                                                              .string(record_json(rec))))]
    grippers = get("grippers") or []
    tf = Cdr().u32(len(grippers))
    for i, g in enumerate(grippers):
        out.append((gripper_topic(i, "pose"), "geometry_msgs/msg/PoseStamped", _pose_cdr(h, g)))
        tf.header(ns, WORLD).string(f"gripper_{i}").f64(_f(g[0]), _f(g[1]), _f(g[2]), *rotvec_to_quaternion([_f(c) for c in g[3:6]]))
    out.append((T_TF, "tf2_msgs/msg/TFMessage", bytes(tf)))
    for i, t in enumerate(get("targets") or []):
        out.append((gripper_topic(i, "target"), "geometry_msgs/msg/PoseStamped", _pose_cdr(h, t)))
    for i, c in enumerate(get("commands") or []):
        out.append((gripper_topic(i, "twist_cmd"), "geometry_msgs/msg/TwistStamped", h.h8 + _D6.pack(*[_f(v) for v in c[:6]])))
    for i, w in enumerate(get("wrenches") or []):
        out.append((gripper_topic(i, "wrench"), "geometry_msgs/msg/WrenchStamped", h.h8 + _D6.pack(*[_f(v) for v in w[:6]])))
    markers = get("markers") or []
    out.append((T_MARKERS, _POSE_ARRAY, _points_cdr(h, markers)))
    if shapes:
        T = _types()
        hdr = T.header(ns)
        pts = [[_f(c) for c in p] for p in markers]
        model = [[_f(c) for c in p] for p in get("model_points") or []]
        arr = [T.polyline(hdr, "measured", pts, (0.1, 0.6, 1.0)), T.polyline(hdr, "model", model, (1.0, 0.6, 0.1)),
               T.polyline(hdr, "target", target, (0.2, 0.9, 0.3))]
        out.append((T_SHAPES, "visualization_msgs/msg/MarkerArray", T.MarkerArray(arr)))
    for topic, key in ((T_GAMMA_HAT, "gamma_hat"), (T_GAMMA_NEXT, "gamma_next")):
        g = get(key) or []
        if len(g) == 12:
            out.append((topic, msgtype("Gamma0"), h.h4 + _U32.pack(k) + _D12.pack(*[_f(v) for v in g])))
    out.append((T_ERRORS, msgtype("Errors"), bytes(Cdr(h.h4).u32(k).f64_seq([_f(v) for v in get("errors_mm") or []])
                                                   .f64(_f(get("mean_error_mm")), _f(get("max_error_mm"))))))
    out.append((T_STABILITY, msgtype("Stability"), bytes(
        Cdr(h.h4).u32(k).f64(_f(get("sigma_min")), _f(get("fold_margin"))).boolean(bool(get("fold_guarded")))
        .boolean(bool(get("fold_barrier"))).f64(_f(get("cosine")), _f(get("gain")), _f(get("stiffness_scale")), _f(get("speed_scale", 1.0)))
        .string(str(get("supervisor", "") or "")).boolean(bool(get("held"))).string(str(get("hold_reason", "") or "")))))
    timing = get("timing_ms") or {}
    out.append((T_TIMING, msgtype("Timing"), bytes(Cdr(h.h4).u32(k).strings(list(timing)).f64_seq([_f(v) for v in timing.values()])
                                                   .f64(_f(get("period_s"))).boolean(bool(get("overrun"))))))
    event = get("event")
    if event:
        out.append((T_EVENTS, msgtype("Event"), bytes(Cdr(h.h4).u32(k).string(str(event)))))
    return out
