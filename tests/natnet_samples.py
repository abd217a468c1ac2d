"""Sample NatNet messages for the codec tests (every field populated, values exact in float32)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from dloctl.natnet.frames import AnalogData, Asset, FrameOfData, LabeledMarkers, MarkerSet, RigidBodies, Skeleton
from dloctl.natnet.modeldef import (
    AssetDescription,
    AssetMarkerDescription,
    CameraDescription,
    DeviceDescription,
    ForcePlateDescription,
    MarkerSetDescription,
    ModelDef,
    RigidBodyDescription,
    RigidBodyMarker,
)
from dloctl.natnet.wire import SUPPORTED_VERSIONS, Version

DATA = Path(__file__).resolve().parent / "data" / "natnet-motive2.1"
VERSIONS = SUPPORTED_VERSIONS


def packet(name: str) -> bytes:
    return (DATA / f"{name}_v3.bin").read_bytes()


def _f32(*values: float) -> tuple[float, ...]:
    return tuple(float(np.float32(v)) for v in values)


def sample_frame(seed: int = 0, labeled: int = 4, bodies: int = 2) -> FrameOfData:
    rng = np.random.default_rng(seed)
    def f4(*shape: int) -> np.ndarray:
        return np.asarray(rng.normal(size=shape), dtype="<f4")

    lm = LabeledMarkers.build((2 << 16) + np.arange(1, labeled + 1), f4(labeled, 3), np.abs(f4(labeled)), np.full(labeled, 10),
                              np.abs(f4(labeled)))
    rbs = RigidBodies.build(np.arange(1, bodies + 1), f4(bodies, 3), f4(bodies, 4), np.abs(f4(bodies)), np.ones(bodies))
    return FrameOfData(
        frame_number=123456 + seed,
        marker_sets=(MarkerSet("cable", f4(3, 3)), MarkerSet("all", f4(5, 3)), MarkerSet("empty", np.zeros((0, 3), "<f4"))),
        unlabeled=f4(2, 3),
        rigid_bodies=rbs,
        skeletons=(Skeleton(7, RigidBodies.build([1, 2, 3], f4(3, 3))),),
        assets=(Asset(9, RigidBodies.build([4], f4(1, 3)), LabeledMarkers.build([(9 << 16) + 1], f4(1, 3))),),
        labeled_markers=lm,
        force_plates=(AnalogData(1, (f4(4), f4(4), f4(0))),),
        devices=(AnalogData(2, (f4(2),)), AnalogData(3, ())),
        timecode=0x12345678, timecode_sub=7, timestamp=1356.1166666666667, stamp_camera_mid_exposure=1416497730518,
        stamp_data_received=1416497745808, stamp_transmit=1416497748722, precision_timestamp_sec=1700000000,
        precision_timestamp_frac_sec=2**31 + 5, params=3)


def frame_for_version(frame: FrameOfData, version: Version) -> FrameOfData:
    """What ``frame`` decodes to after a trip through ``version`` (older versions drop 4.1 fields)."""
    if version >= (4, 1):
        return frame
    return replace(frame, assets=(), precision_timestamp_sec=0, precision_timestamp_frac_sec=0)


def sample_modeldef() -> ModelDef:
    rb = RigidBodyDescription("gripper", 1, -1, _f32(0.1, 0.2, 0.3),  # type: ignore[arg-type]
                              (RigidBodyMarker(_f32(0.01, 0.0, 0.02), 11, "g1"), RigidBodyMarker(_f32(-0.01, 0.0, 0.5), 12, "g2")),  # type: ignore[arg-type]
                              _f32(0.0, 0.7071068, 0.0, 0.7071068))  # type: ignore[arg-type]
    return ModelDef((
        MarkerSetDescription("cable", ("c1", "c2", "c3")),
        rb,
        ForcePlateDescription(3, "FP-001", 0.5, 0.25, _f32(0.1, 0.0, 0.2), _f32(*np.arange(144) / 7), _f32(*np.arange(12) / 3),  # type: ignore[arg-type]
                              2, 1, ("Fx", "Fy", "Fz")),
        DeviceDescription(4, "nidaq", "SN42", 1, 2, ("ai0", "ai1")),
        CameraDescription("cam1", _f32(1.0, 2.0, 3.0), _f32(0.0, 0.0, 0.0, 1.0)),  # type: ignore[arg-type]
        AssetDescription("trained", 1, 5, (replace(rb, id=6),), (AssetMarkerDescription("m1", 1, _f32(0.1, 0.2, 0.3), 0.015625, 2),)),  # type: ignore[arg-type]
    ))


def modeldef_for_version(model: ModelDef, version: Version) -> ModelDef:
    """What ``model`` decodes to after ``version``: rigid-body marker names from 4.0, orientation from 4.2."""

    def rb(d: RigidBodyDescription) -> RigidBodyDescription:
        markers = d.markers if version >= (4, 0) else tuple(replace(m, name="") for m in d.markers)
        return replace(d, markers=markers, orientation=d.orientation if version >= (4, 2) else (0.0, 0.0, 0.0, 1.0))

    out = []
    for d in model.descriptions:
        if isinstance(d, RigidBodyDescription):
            d = rb(d)
        elif isinstance(d, AssetDescription):
            d = replace(d, rigid_bodies=tuple(rb(x) for x in d.rigid_bodies))
        out.append(d)
    return ModelDef(tuple(out))
