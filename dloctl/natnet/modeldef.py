"""MODELDEF (message 5): model definitions per NatNet version.

Layout: dataset count i32, then per dataset: type i32, [4.1+: byte size i32], the description::

    0 marker set    name NUL, count, count × name NUL
    1 rigid body    name NUL, id i32, parent id i32, offset 3 f32, [4.2+: orientation 4 f32 x y z w],
                    marker count, count × position 3 f32, count × active label i32, [4.0+: count × name NUL]
    2 skeleton      name NUL, id i32, count, count × rigid body description
    3 force plate   id i32, serial NUL, width f32, length f32, origin 3 f32, calibration 12×12 f32,
                    corners 4×3 f32, plate type i32, channel data type i32, count, count × channel name NUL
    4 device        id i32, name NUL, serial NUL, device type i32, channel data type i32, count, count × name NUL
    5 camera        name NUL, position 3 f32, orientation 4 f32
    6 asset         name NUL, asset type i32, id i32, count × rigid body description,
                    count × (name NUL, id i32, position 3 f32, size f32, params i16)

From 4.1 a dataset of an unknown type is kept as :class:`UnknownDescription` (skipped by its size);
before 4.1 it cannot be skipped and is a NatNetError. Positions [m] are in the mocap frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dloctl.natnet.wire import NatNetError, Reader, Version, Writer

__all__ = [
    "MarkerSetDescription", "RigidBodyMarker", "RigidBodyDescription", "SkeletonDescription", "ForcePlateDescription",
    "DeviceDescription", "CameraDescription", "AssetMarkerDescription", "AssetDescription", "UnknownDescription",
    "Description", "ModelDef", "decode_modeldef", "encode_modeldef",
]

_F4 = np.dtype("<f4")
Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


@dataclass(frozen=True)
class MarkerSetDescription:
    name: str
    marker_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class RigidBodyMarker:
    position: Vec3
    active_label: int = 0
    name: str = ""  # on the wire from 4.0


@dataclass(frozen=True)
class RigidBodyDescription:
    name: str
    id: int
    parent_id: int = -1
    offset: Vec3 = (0.0, 0.0, 0.0)
    markers: tuple[RigidBodyMarker, ...] = ()
    orientation: Quat = (0.0, 0.0, 0.0, 1.0)  # on the wire from 4.2


@dataclass(frozen=True)
class SkeletonDescription:
    name: str
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...] = ()


@dataclass(frozen=True)
class ForcePlateDescription:
    id: int
    serial: str
    width: float
    length: float
    origin: Vec3
    calibration: tuple[float, ...]  # 144 values, row-major 12 × 12
    corners: tuple[float, ...]  # 12 values, 4 corners × (x, y, z)
    plate_type: int = 0
    channel_data_type: int = 0
    channel_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class DeviceDescription:
    id: int
    name: str
    serial: str
    device_type: int = 0
    channel_data_type: int = 0
    channel_names: tuple[str, ...] = ()


@dataclass(frozen=True)
class CameraDescription:
    name: str
    position: Vec3
    orientation: Quat


@dataclass(frozen=True)
class AssetMarkerDescription:
    name: str
    id: int
    position: Vec3
    size: float
    params: int = 0


@dataclass(frozen=True)
class AssetDescription:
    name: str
    asset_type: int
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...] = ()
    markers: tuple[AssetMarkerDescription, ...] = ()


@dataclass(frozen=True)
class UnknownDescription:
    """A 4.1+ dataset of a type this codec does not know, kept as its raw bytes."""

    type: int
    data: bytes


Description = (MarkerSetDescription | RigidBodyDescription | SkeletonDescription | ForcePlateDescription | DeviceDescription
               | CameraDescription | AssetDescription | UnknownDescription)

_TYPE = {MarkerSetDescription: 0, RigidBodyDescription: 1, SkeletonDescription: 2, ForcePlateDescription: 3,
         DeviceDescription: 4, CameraDescription: 5, AssetDescription: 6}


@dataclass(frozen=True)
class ModelDef:
    descriptions: tuple[Description, ...] = ()

    def marker_set(self, name: str) -> MarkerSetDescription | None:
        return next((d for d in self.descriptions if isinstance(d, MarkerSetDescription) and d.name == name), None)

    @property
    def marker_set_names(self) -> list[str]:
        return [d.name for d in self.descriptions if isinstance(d, MarkerSetDescription)]

    @property
    def rigid_bodies(self) -> tuple[RigidBodyDescription, ...]:
        return tuple(d for d in self.descriptions if isinstance(d, RigidBodyDescription))


# --- decoding -------------------------------------------------------------------------------------------

def _names(r: Reader, what: str) -> tuple[str, ...]:
    n = r.count(what, 1)
    return tuple(r.cstring(what) for _ in range(n))


def _rigid_body(r: Reader, v: Version) -> RigidBodyDescription:
    name = r.cstring("rigid body name")
    ident = r.i32("rigid body id")
    parent = r.i32("rigid body parent id")
    offset = r.vec3("rigid body offset")
    orientation = r.vec4("rigid body orientation") if v >= (4, 2) else (0.0, 0.0, 0.0, 1.0)
    n = r.count("rigid body marker", 16)
    positions = [r.vec3("rigid body marker position") for _ in range(n)]
    labels = [r.i32("rigid body marker label") for _ in range(n)]
    names = [r.cstring("rigid body marker name") for _ in range(n)] if v >= (4, 0) else [""] * n
    markers = tuple(RigidBodyMarker(p, lab, nm) for p, lab, nm in zip(positions, labels, names, strict=True))
    return RigidBodyDescription(name, ident, parent, offset, markers, orientation)


def _rigid_bodies(r: Reader, v: Version, what: str) -> tuple[RigidBodyDescription, ...]:
    n = r.count(what, 25 if v < (4, 2) else 41)  # smallest: empty name, no markers
    return tuple(_rigid_body(r, v) for _ in range(n))


def _description(kind: int, r: Reader, v: Version) -> Description:
    if kind == 0:
        return MarkerSetDescription(r.cstring("marker set name"), _names(r, "marker set marker name"))
    if kind == 1:
        return _rigid_body(r, v)
    if kind == 2:
        name = r.cstring("skeleton name")
        return SkeletonDescription(name, r.i32("skeleton id"), _rigid_bodies(r, v, "skeleton rigid body"))
    if kind == 3:
        ident = r.i32("force plate id")
        serial = r.cstring("force plate serial")
        width, length = r.f32("force plate width"), r.f32("force plate length")
        origin = r.vec3("force plate origin")
        cal = tuple(float(x) for x in r.array(_F4, 144, "force plate calibration"))
        corners = tuple(float(x) for x in r.array(_F4, 12, "force plate corners"))
        ptype, ctype = r.i32("force plate type"), r.i32("force plate channel data type")
        return ForcePlateDescription(ident, serial, width, length, origin, cal, corners, ptype, ctype, _names(r, "force plate channel name"))
    if kind == 4:
        ident = r.i32("device id")
        name, serial = r.cstring("device name"), r.cstring("device serial")
        dtype_, ctype = r.i32("device type"), r.i32("device channel data type")
        return DeviceDescription(ident, name, serial, dtype_, ctype, _names(r, "device channel name"))
    if kind == 5:
        return CameraDescription(r.cstring("camera name"), r.vec3("camera position"), r.vec4("camera orientation"))
    if kind == 6:
        name = r.cstring("asset name")
        atype, ident = r.i32("asset type"), r.i32("asset id")
        rbs = _rigid_bodies(r, v, "asset rigid body")
        n = r.count("asset marker", 23)
        markers = []
        for _ in range(n):
            mname = r.cstring("asset marker name")
            markers.append(AssetMarkerDescription(mname, r.i32("asset marker id"), r.vec3("asset marker position"),
                                                  r.f32("asset marker size"), r.i16("asset marker params")))
        return AssetDescription(name, atype, ident, rbs, tuple(markers))
    raise NatNetError(f"MODELDEF dataset type {kind} is unknown (known: 0-6) and NatNet {v[0]}.{v[1]} cannot skip it")


def decode_modeldef(payload: bytes, version: Version) -> ModelDef:
    """Decode a MODELDEF payload of bitstream ``version``. Raises NatNetError."""
    r = Reader(payload)
    n = r.count("model dataset", 8)
    out: list[Description] = []
    for _ in range(n):
        kind = r.i32("dataset type")
        if version >= (4, 1):
            s = r.sized("dataset")
            if not 0 <= kind <= 6:
                out.append(UnknownDescription(kind, s.raw(s.left, "dataset")))
                continue
            out.append(_description(kind, s, version))
        else:
            out.append(_description(kind, r, version))
    return ModelDef(tuple(out))


# --- encoding -------------------------------------------------------------------------------------------

def _put_names(w: Writer, names: tuple[str, ...]) -> None:
    w.i32(len(names))
    for n in names:
        w.cstring(n)


def _put_rigid_body(w: Writer, d: RigidBodyDescription, v: Version) -> None:
    w.cstring(d.name)
    w.i32(d.id)
    w.i32(d.parent_id)
    w.floats(d.offset, 3, "rigid body offset")
    if v >= (4, 2):
        w.floats(d.orientation, 4, "rigid body orientation")
    w.i32(len(d.markers))
    for m in d.markers:
        w.floats(m.position, 3, "rigid body marker position")
    for m in d.markers:
        w.i32(m.active_label)
    if v >= (4, 0):
        for m in d.markers:
            w.cstring(m.name)


def _put_description(w: Writer, d: Description, v: Version) -> None:
    if isinstance(d, MarkerSetDescription):
        w.cstring(d.name)
        _put_names(w, d.marker_names)
    elif isinstance(d, RigidBodyDescription):
        _put_rigid_body(w, d, v)
    elif isinstance(d, SkeletonDescription):
        w.cstring(d.name)
        w.i32(d.id)
        w.i32(len(d.rigid_bodies))
        for rb in d.rigid_bodies:
            _put_rigid_body(w, rb, v)
    elif isinstance(d, ForcePlateDescription):
        w.i32(d.id)
        w.cstring(d.serial)
        w.f32(d.width)
        w.f32(d.length)
        w.floats(d.origin, 3, "force plate origin")
        w.floats(d.calibration, 144, "force plate calibration")
        w.floats(d.corners, 12, "force plate corners")
        w.i32(d.plate_type)
        w.i32(d.channel_data_type)
        _put_names(w, d.channel_names)
    elif isinstance(d, DeviceDescription):
        w.i32(d.id)
        w.cstring(d.name)
        w.cstring(d.serial)
        w.i32(d.device_type)
        w.i32(d.channel_data_type)
        _put_names(w, d.channel_names)
    elif isinstance(d, CameraDescription):
        w.cstring(d.name)
        w.floats(d.position, 3, "camera position")
        w.floats(d.orientation, 4, "camera orientation")
    elif isinstance(d, AssetDescription):
        w.cstring(d.name)
        w.i32(d.asset_type)
        w.i32(d.id)
        w.i32(len(d.rigid_bodies))
        for rb in d.rigid_bodies:
            _put_rigid_body(w, rb, v)
        w.i32(len(d.markers))
        for m in d.markers:
            w.cstring(m.name)
            w.i32(m.id)
            w.floats(m.position, 3, "asset marker position")
            w.f32(m.size)
            w.i16(m.params)
    elif isinstance(d, UnknownDescription):
        w.raw(d.data)
    else:
        raise NatNetError(f"cannot encode a model description of type {type(d).__name__}")


def encode_modeldef(model: ModelDef, version: Version) -> bytes:
    """The MODELDEF payload of ``model`` for bitstream ``version``. Raises NatNetError."""
    w = Writer()
    w.i32(len(model.descriptions))
    for d in model.descriptions:
        if isinstance(d, UnknownDescription):
            if version < (4, 1):
                raise NatNetError(f"cannot encode an unknown dataset (type {d.type}) before NatNet 4.1: it cannot be skipped")
            kind = d.type
        else:
            kind = _TYPE.get(type(d), -1)
        w.i32(kind)
        body = Writer()
        _put_description(body, d, version)
        if version >= (4, 1):
            w.sized(body)
        else:
            w.parts.extend(body.parts)
    return w.getvalue()
