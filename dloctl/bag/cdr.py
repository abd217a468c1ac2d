"""A small CDR (ROS 2, little-endian XCDR1) encoder for the messages a bag gets every cycle.

rosbags' generic serializer builds a message object per message and walks it; the recorder's writer
thread writes ~20 messages per cycle, so the hot ones are encoded here straight from numbers with
``struct`` (byte for byte what ``Typestore.serialize_cdr`` writes: ``tests/test_bag_roundtrip.py``
compares them). Alignment is relative to the end of the 4-byte encapsulation header; strings are
length (uint32, with the NUL) + UTF-8 + NUL; fixed arrays have no length, sequences a uint32 count.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence

__all__ = ["Cdr", "Prefixes", "prefixes"]

_HEAD = b"\x00\x01\x00\x00"  # CDR_LE encapsulation


class Cdr:
    """One message being encoded; ``bytes()`` of it is the serialized message."""

    __slots__ = ("buf",)

    def __init__(self, prefix: bytes = _HEAD) -> None:
        self.buf = bytearray(prefix)

    def _align(self, n: int) -> None:
        pad = (-(len(self.buf) - 4)) % n
        if pad:
            self.buf += b"\x00" * pad

    def u32(self, v: int) -> Cdr:
        self._align(4)
        self.buf += struct.pack("<I", v)
        return self

    def i32(self, v: int) -> Cdr:
        self._align(4)
        self.buf += struct.pack("<i", v)
        return self

    def boolean(self, v: bool) -> Cdr:
        self.buf.append(1 if v else 0)
        return self

    def string(self, s: str) -> Cdr:
        data = s.encode("utf-8")
        self.u32(len(data) + 1)
        self.buf += data
        self.buf.append(0)
        return self

    def strings(self, items: Sequence[str]) -> Cdr:
        self.u32(len(items))
        for s in items:
            self.string(s)
        return self

    def f64(self, *values: float) -> Cdr:
        self._align(8)
        self.buf += struct.pack(f"<{len(values)}d", *values)
        return self

    def f64_seq(self, values: Sequence[float]) -> Cdr:
        self.u32(len(values))
        if values:
            self.f64(*values)
        return self

    def header(self, ns: int, frame_id: str) -> Cdr:
        """std_msgs/Header: builtin_interfaces/Time (int32 sec, uint32 nanosec) and frame_id."""
        return self.i32(ns // 1_000_000_000).u32(ns % 1_000_000_000).string(frame_id)

    def __bytes__(self) -> bytes:
        return bytes(self.buf)


def finite_or_nan(v: object) -> float:
    """``None`` (NaN on disk) as NaN, anything else as a float."""
    return math.nan if v is None else float(v)  # type: ignore[arg-type]


class Prefixes:
    """The encapsulation header and a ``std_msgs/Header`` (stamp, frame_id) already encoded, padded so
    the next field is aligned to 4 (``h4``) or 8 (``h8``): built once per cycle, shared by its messages."""

    __slots__ = ("h4", "h8")

    def __init__(self, ns: int, frame_id: str) -> None:
        base = bytes(Cdr().header(ns, frame_id))
        body = len(base) - 4
        self.h4 = base + b"\x00" * ((-body) % 4)
        self.h8 = base + b"\x00" * ((-body) % 8)


def prefixes(ns: int, frame_id: str) -> Prefixes:
    return Prefixes(ns, frame_id)
