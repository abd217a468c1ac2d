"""Bounds-checked reading and writing of NatNet's little-endian wire types, and the one error type.

Every read checks the bytes it needs against the end of its (sub-)buffer before touching them, and
every count is checked against the bytes left times the smallest possible size of one item before
anything is allocated, so a malformed packet can neither read past its buffer nor make the decoder
allocate more than the packet's own size justifies. Each failure is a :class:`NatNetError` naming
the field and the offset.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any

import numpy as np

from dloctl.errors import DloctlError

__all__ = ["NatNetError", "Reader", "Writer", "Version", "parse_version", "SUPPORTED_VERSIONS", "MAX_PAYLOAD"]

Version = tuple[int, int]
"""A NatNet bitstream version (major, minor)."""

SUPPORTED_VERSIONS: tuple[Version, ...] = ((3, 0), (3, 1), (4, 0), (4, 1), (4, 2))

MAX_PAYLOAD = 0xFFFF  # the header's payload size is a uint16

_I16 = struct.Struct("<h")
_U16 = struct.Struct("<H")
_I32 = struct.Struct("<i")
_II = struct.Struct("<ii")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
_V3 = struct.Struct("<3f")
_V4 = struct.Struct("<4f")


class NatNetError(DloctlError, ValueError):
    """A NatNet packet that cannot be decoded (truncated, impossible count, unknown message, wrong
    version) or a message that cannot be encoded. The only exception the codec raises."""


def parse_version(text: str | Sequence[int]) -> Version:
    """``"4.1"``, ``"4.1.0.0"`` or ``(4, 1, ...)`` → (4, 1); NatNetError if it is not a supported version."""
    try:
        parts = [int(p) for p in text.split(".")] if isinstance(text, str) else [int(p) for p in text]
    except (TypeError, ValueError):
        raise NatNetError(f"NatNet version {text!r} is not of the form MAJOR.MINOR; supported: {_supported()}") from None
    if len(parts) < 2:
        parts += [0] * (2 - len(parts))
    v = (parts[0], parts[1])
    if v not in SUPPORTED_VERSIONS:
        raise NatNetError(f"NatNet version {'.'.join(map(str, parts))} is not supported; supported: {_supported()}")
    return v


def _supported() -> str:
    return ", ".join(f"{a}.{b}" for a, b in SUPPORTED_VERSIONS)


class Reader:
    """A cursor over ``buf[pos:end]`` (``buf`` is immutable ``bytes``)."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf: bytes, pos: int = 0, end: int | None = None) -> None:
        self.buf = buf
        self.pos = pos
        self.end = len(buf) if end is None else end

    @property
    def left(self) -> int:
        return self.end - self.pos

    def need(self, n: int, what: str) -> None:
        if n < 0 or self.pos + n > self.end:
            raise NatNetError(f"truncated packet: {what} needs {n} bytes at offset {self.pos}, {self.end - self.pos} left")

    def _take(self, st: struct.Struct, what: str) -> tuple[Any, ...]:
        p = self.pos
        if p + st.size > self.end:
            raise NatNetError(f"truncated packet: {what} needs {st.size} bytes at offset {p}, {self.end - p} left")
        self.pos = p + st.size
        return st.unpack_from(self.buf, p)

    def i16(self, what: str) -> int:
        return int(self._take(_I16, what)[0])

    def u16(self, what: str) -> int:
        return int(self._take(_U16, what)[0])

    def i32(self, what: str) -> int:
        return int(self._take(_I32, what)[0])

    def u32(self, what: str) -> int:
        return int(self._take(_U32, what)[0])

    def u64(self, what: str) -> int:
        return int(self._take(_U64, what)[0])

    def f32(self, what: str) -> float:
        return float(self._take(_F32, what)[0])

    def f64(self, what: str) -> float:
        return float(self._take(_F64, what)[0])

    def vec3(self, what: str) -> tuple[float, float, float]:
        x, y, z = self._take(_V3, what)
        return (x, y, z)

    def vec4(self, what: str) -> tuple[float, float, float, float]:
        x, y, z, w = self._take(_V4, what)
        return (x, y, z, w)

    def u8x4(self, what: str) -> tuple[int, int, int, int]:
        self.need(4, what)
        p = self.pos
        self.pos += 4
        return (self.buf[p], self.buf[p + 1], self.buf[p + 2], self.buf[p + 3])

    def raw(self, n: int, what: str) -> bytes:
        self.need(n, what)
        p = self.pos
        self.pos += n
        return self.buf[p:p + n]

    def cstring(self, what: str) -> str:
        """A NUL-terminated string (UTF-8; undecodable bytes are replaced, never an exception)."""
        p = self.pos
        nul = self.buf.find(b"\0", p, self.end)
        if nul < 0:
            raise NatNetError(f"truncated packet: {what} (a NUL-terminated string at offset {p}) has no terminator")
        self.pos = nul + 1
        return self.buf[p:nul].decode("utf-8", "replace")

    def fixed_string(self, n: int, what: str) -> str:
        """A string in a fixed field of ``n`` bytes, ending at its first NUL (the rest may be garbage:
        Motive 2.1 leaves stale memory behind the name in SERVERINFO)."""
        raw = self.raw(n, what)
        nul = raw.find(b"\0")
        return (raw if nul < 0 else raw[:nul]).decode("utf-8", "replace")

    def count(self, what: str, min_item_bytes: int) -> int:
        """An int32 item count, refused if negative or if that many items of at least
        ``min_item_bytes`` each cannot fit in the bytes left."""
        n = self.i32(what + " count")
        if n < 0 or n * min_item_bytes > self.end - self.pos:
            raise NatNetError(f"impossible {what} count {n} at offset {self.pos - 4}: "
                              f"{self.end - self.pos} bytes left, each item needs at least {min_item_bytes}")
        return n

    def sized(self, what: str) -> Reader:
        """NatNet 4.1+: an int32 byte size, then that many bytes; returns a reader over them and
        moves this one past them (unknown trailing data inside is skipped by size)."""
        size = self.i32(what + " byte size")
        if size < 0 or size > self.end - self.pos:
            raise NatNetError(f"impossible {what} byte size {size} at offset {self.pos - 4}: {self.end - self.pos} bytes left")
        sub = Reader(self.buf, self.pos, self.pos + size)
        self.pos += size
        return sub

    def open_list(self, what: str, min_item_bytes: int, sized: bool) -> tuple[int, int]:
        """A list header: the int32 count and, when ``sized`` (4.1+), the int32 byte size; returns
        (count, token for :meth:`close_list`). Inside a sized list reads stop at its end; closing it
        skips whatever the list holds beyond what was read (data of a newer version)."""
        buf, p, end = self.buf, self.pos, self.end
        if sized:
            if p + 8 > end:
                raise NatNetError(f"truncated packet: {what} count and byte size need 8 bytes at offset {p}, {end - p} left")
            n, size = _II.unpack_from(buf, p)
            p += 8
            if size < 0 or size > end - p:
                raise NatNetError(f"impossible {what} byte size {size} at offset {p - 4}: {end - p} bytes left")
            if n < 0 or n * min_item_bytes > size:
                raise NatNetError(f"impossible {what} count {n} at offset {p - 8}: the list has {size} bytes, each item needs at least {min_item_bytes}")
            self.pos, self.end = p, p + size
            return n, end
        if p + 4 > end:
            raise NatNetError(f"truncated packet: {what} count needs 4 bytes at offset {p}, {end - p} left")
        n = _I32.unpack_from(buf, p)[0]
        p += 4
        if n < 0 or n * min_item_bytes > end - p:
            raise NatNetError(f"impossible {what} count {n} at offset {p - 4}: {end - p} bytes left, each item needs at least {min_item_bytes}")
        self.pos = p
        return n, -1

    def fixed_list(self, what: str, dtype: np.dtype[Any], sized: bool) -> np.ndarray:
        """A list of fixed-size records (count, [byte size], records): one bounds check and one
        read-only view of the packet; bytes inside a 4.1+ list beyond its records are skipped."""
        buf, p, end = self.buf, self.pos, self.end
        item = dtype.itemsize
        if sized:
            if p + 8 > end:
                raise NatNetError(f"truncated packet: {what} count and byte size need 8 bytes at offset {p}, {end - p} left")
            n, size = _II.unpack_from(buf, p)
            p += 8
            if size < 0 or size > end - p:
                raise NatNetError(f"impossible {what} byte size {size} at offset {p - 4}: {end - p} bytes left")
            if n < 0 or n * item > size:
                raise NatNetError(f"impossible {what} count {n} at offset {p - 8}: the list has {size} bytes, each item needs {item}")
            self.pos = p + size
        else:
            if p + 4 > end:
                raise NatNetError(f"truncated packet: {what} count needs 4 bytes at offset {p}, {end - p} left")
            n = _I32.unpack_from(buf, p)[0]
            p += 4
            if n < 0 or n * item > end - p:
                raise NatNetError(f"impossible {what} count {n} at offset {p - 4}: {end - p} bytes left, each item needs {item}")
            self.pos = p + n * item
        return np.frombuffer(buf, dtype, n, p)

    def close_list(self, token: int) -> None:
        if token >= 0:
            self.pos, self.end = self.end, token

    def array(self, dtype: np.dtype[Any], n: int, what: str) -> np.ndarray:
        """``n`` records of ``dtype`` (read-only, shares the packet's bytes)."""
        nbytes = n * dtype.itemsize
        self.need(nbytes, what)
        arr = np.frombuffer(self.buf, dtype=dtype, count=n, offset=self.pos)
        self.pos += nbytes
        return arr


class Writer:
    """Accumulates the little-endian bytes of one payload."""

    __slots__ = ("parts",)

    def __init__(self) -> None:
        self.parts: list[bytes] = []

    def i16(self, v: int) -> None:
        self.parts.append(_pack(_I16, int(v), "int16"))

    def u16(self, v: int) -> None:
        self.parts.append(_pack(_U16, int(v), "uint16"))

    def i32(self, v: int) -> None:
        self.parts.append(_pack(_I32, int(v), "int32"))

    def u32(self, v: int) -> None:
        self.parts.append(_pack(_U32, int(v), "uint32"))

    def u64(self, v: int) -> None:
        self.parts.append(_pack(_U64, int(v), "uint64"))

    def f32(self, v: float) -> None:
        self.parts.append(_F32.pack(float(v)))

    def f64(self, v: float) -> None:
        self.parts.append(_F64.pack(float(v)))

    def floats(self, values: Sequence[float] | np.ndarray, n: int, what: str) -> None:
        a = np.asarray(values, dtype="<f4").reshape(-1)
        if a.size != n:
            raise NatNetError(f"cannot encode {what}: needs {n} numbers, got {a.size}")
        self.parts.append(a.tobytes())

    def u8x4(self, v: Sequence[int]) -> None:
        vals = list(v)
        if len(vals) != 4 or any(not 0 <= int(x) <= 255 for x in vals):
            raise NatNetError(f"cannot encode version {v!r}: needs 4 numbers in [0, 255]")
        self.parts.append(bytes(int(x) for x in vals))

    def cstring(self, s: str) -> None:
        b = s.encode("utf-8")
        if b"\0" in b:
            raise NatNetError(f"cannot encode string {s!r}: it contains a NUL")
        self.parts.append(b + b"\0")

    def fixed_string(self, s: str, n: int) -> None:
        b = s.encode("utf-8")
        if len(b) >= n or b"\0" in b:
            raise NatNetError(f"cannot encode string {s!r}: at most {n - 1} bytes without NUL")
        self.parts.append(b.ljust(n, b"\0"))

    def raw(self, b: bytes) -> None:
        self.parts.append(bytes(b))

    def getvalue(self) -> bytes:
        return b"".join(self.parts)

    def sized(self, body: Writer) -> None:
        """NatNet 4.1+: the byte size of ``body``, then ``body``."""
        data = body.getvalue()
        self.i32(len(data))
        self.parts.append(data)


def _pack(st: struct.Struct, v: int, what: str) -> bytes:
    try:
        return st.pack(v)
    except struct.error:
        raise NatNetError(f"cannot encode {v} as {what}: out of range") from None
