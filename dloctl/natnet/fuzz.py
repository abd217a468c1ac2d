"""Packet mutation for fuzzing the NatNet decoder (used by tests/test_natnet_fuzz.py and
benchmarks/bench_natnet.py --fuzz). Seeded, no global state."""

from __future__ import annotations

import struct

import numpy as np

from dloctl.natnet.frames import AnalogData, Asset, FrameOfData, LabeledMarkers, MarkerSet, RigidBodies, Skeleton
from dloctl.natnet.modeldef import (
    AssetDescription,
    AssetMarkerDescription,
    CameraDescription,
    DeviceDescription,
    MarkerSetDescription,
    ModelDef,
    RigidBodyDescription,
    RigidBodyMarker,
    SkeletonDescription,
)
from dloctl.natnet.protocol import Connect, EchoRequest, EchoResponse, Request, Response, ServerInfo, encode
from dloctl.natnet.wire import SUPPORTED_VERSIONS

__all__ = ["mutate", "seeds", "INTERESTING"]

INTERESTING = (0, 1, -1, 2, 3, 255, 256, 65535, 65536, 2**31 - 1, -(2**31), 2**24, 12, 26, 38)


def seeds() -> list[bytes]:
    """Valid packets of every message with content, in every supported version."""
    rng = np.random.default_rng(0)
    def f4(*shape: int) -> np.ndarray:
        return np.asarray(rng.normal(size=shape), dtype="<f4")

    rb = RigidBodyDescription("rb", 1, -1, (0.0, 0.0, 0.0), (RigidBodyMarker((0.0, 0.0, 0.0), 1, "m1"),))
    model = ModelDef((MarkerSetDescription("cable", ("a", "b")), rb, SkeletonDescription("sk", 2, (rb,)),
                      DeviceDescription(3, "d", "s", 1, 1, ("c",)), CameraDescription("cam", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)),
                      AssetDescription("as", 1, 4, (rb,), (AssetMarkerDescription("m", 1, (0.0, 0.0, 0.0), 0.5, 1),))))
    frame = FrameOfData(
        7, (MarkerSet("cable", f4(3, 3)),), f4(2, 3), RigidBodies.build([1, 2], f4(2, 3)), (Skeleton(3, RigidBodies.build([1], f4(1, 3))),),
        (Asset(4, RigidBodies.build([5], f4(1, 3)), LabeledMarkers.build([1], f4(1, 3))),),
        LabeledMarkers.build([1, 2, 50000], f4(3, 3)), (AnalogData(1, (f4(3),)),), (AnalogData(2, (f4(1), f4(2))),),
        1, 2, 3.5, 4, 5, 6, 7, 8, 1)
    out: list[bytes] = []
    for v in SUPPORTED_VERSIONS:
        out += [encode(frame, v), encode(FrameOfData(1), v), encode(model, v)]
    out += [encode(m) for m in (Connect("c", (1, 2, 3, 4), (4, 1, 0, 0), True, (4, 1, 0, 0)), EchoRequest(5), EchoResponse(5, 6),
                                ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 10**7, 1511, True, "239.255.42.99"),
                                Request("Bitstream,4.1"), Response(code=0), Response(text="ok"))]
    return out


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """One to four random edits of ``data``: bit flips, random bytes, an aligned int32 set to an
    interesting value (counts, sizes), truncation, insertion, deletion, duplication; then, most of
    the time, the header's payload size made consistent again (so the payload itself is exercised)."""
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 5))):
        op = int(rng.integers(7))
        n = len(b)
        if op == 0 and n:
            i = int(rng.integers(n))
            b[i] ^= 1 << int(rng.integers(8))
        elif op == 1 and n:
            i = int(rng.integers(n))
            b[i] = int(rng.integers(256))
        elif op == 2 and n >= 8:
            i = 4 + 4 * int(rng.integers(max(1, (n - 8) // 4)))
            b[i:i + 4] = struct.pack("<i", INTERESTING[int(rng.integers(len(INTERESTING)))])
        elif op == 3 and n:
            del b[int(rng.integers(n + 1)):]
        elif op == 4:
            i = int(rng.integers(n + 1))
            b[i:i] = rng.integers(0, 256, size=int(rng.integers(1, 17)), dtype=np.uint8).tobytes()
        elif op == 5 and n:
            i = int(rng.integers(n))
            del b[i:i + int(rng.integers(1, 17))]
        elif op == 6 and n:
            i = int(rng.integers(n))
            j = min(n, i + int(rng.integers(1, 33)))
            b[j:j] = b[i:j]
    if len(b) >= 4 and rng.random() < 0.8:
        b[2:4] = struct.pack("<H", min(len(b) - 4, 0xFFFF))
    return bytes(b)
