"""ATI Net F/T (and Ethernet Axia) Raw Data Transfer over UDP: codec, client and an emulator for tests.

Protocol (ATI's Net F/T and Ethernet Axia manuals, "UDP Interface Using RDT"; all fields big-endian,
packed, default UDP port 49152):

- request (8 bytes) ``Uint16 command_header = 0x1234; Uint16 command; Uint32 sample_count`` —
  ``sample_count`` records to send, 0 = until a stop command; commands in :class:`RdtCommand`;
- response: one or more records of 36 bytes ``Uint32 rdt_sequence; Uint32 ft_sequence; Uint32 status;
  Int32 Fx, Fy, Fz, Tx, Ty, Tz`` (several per datagram in buffered mode). ``rdt_sequence`` counts the
  records of one stream from 1 (a gap means records were lost in transit), ``ft_sequence`` the
  sensor's internal samples since power-up; both wrap at 2³². Forces and torques are counts: divide by
  the sensor's counts per force / counts per torque (its calibration, ``cfgcpf``/``cfgcpt`` on the
  sensor's web page, e.g. 1 000 000 counts per N and per N m); status 0 means healthy.

The reading is the sensor's: components in the sensor's own frame, moments about its origin, the
force the tool side exerts on it (see ``docs/force_torque.md`` for what the ``force_torque``
estimator does with it). :func:`encode_request` / :func:`decode_records` are pure (bytes ⇄ typed
messages, one typed error :class:`NetFTProtocolError`); :class:`NetFTClient` owns the socket;
:class:`NetFTEmulator` is the sensor's side on loopback for tests.
"""

from __future__ import annotations

import contextlib
import math
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from dloctl.errors import HardwareError

__all__ = [
    "RDT_PORT", "RDT_HEADER", "RECORD_SIZE", "REQUEST_SIZE", "RdtCommand", "RdtRecord", "NetFTProtocolError",
    "encode_request", "decode_request", "encode_records", "decode_records", "NetFTSample", "NetFTClient", "NetFTEmulator",
]

RDT_PORT = 49152
RDT_HEADER = 0x1234
_REQUEST = struct.Struct(">HHI")
_RECORD = struct.Struct(">III6i")
REQUEST_SIZE = _REQUEST.size  # 8
RECORD_SIZE = _RECORD.size  # 36
_WRAP = 2**32
_INT32 = (-(2**31), 2**31 - 1)


class RdtCommand(IntEnum):
    STOP = 0x0000
    START_REALTIME = 0x0002  # high-speed real-time streaming, one record per datagram
    START_BUFFERED = 0x0003  # several records per datagram (the sensor's RDT buffer size)
    RESET_LATCH = 0x0041  # reset the threshold latch
    SET_BIAS = 0x0042  # software bias: the current load becomes zero


class NetFTProtocolError(HardwareError):
    """A datagram that is not a valid RDT request or record block (names its size and what was wrong)."""


@dataclass(frozen=True)
class RdtRecord:
    """One RDT record: sequence numbers, status code and the six raw counts (Fx, Fy, Fz, Tx, Ty, Tz)."""

    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, int, int, int, int, int]

    def wrench(self, counts_per_force: float, counts_per_torque: float) -> np.ndarray:
        """(6,) force [N] and torque [N m], sensor frame."""
        c = np.asarray(self.counts, dtype=float)
        return np.concatenate([c[:3] / counts_per_force, c[3:] / counts_per_torque])


def encode_request(command: int, sample_count: int = 0) -> bytes:
    """The 8-byte request; raises ValueError for a command or count outside 16 / 32 bits."""
    if not 0 <= int(command) < 2**16 or not 0 <= int(sample_count) < _WRAP:
        raise ValueError(f"RDT request: command {command!r} must fit 16 bits and sample_count {sample_count!r} 32 bits")
    return _REQUEST.pack(RDT_HEADER, int(command), int(sample_count))


def decode_request(data: bytes) -> tuple[int, int]:
    """(command, sample_count) of a request. Raises NetFTProtocolError (size, header)."""
    if len(data) != REQUEST_SIZE:
        raise NetFTProtocolError(f"Net F/T: request of {len(data)} bytes, expected {REQUEST_SIZE}")
    header, command, count = _REQUEST.unpack(data)
    if header != RDT_HEADER:
        raise NetFTProtocolError(f"Net F/T: request header 0x{header:04x}, expected 0x{RDT_HEADER:04x}")
    return command, count


def encode_records(records: list[RdtRecord]) -> bytes:
    """One datagram of records; raises ValueError for a field out of range."""
    out = bytearray()
    for r in records:
        if not all(0 <= v < _WRAP for v in (r.rdt_sequence, r.ft_sequence, r.status)) or len(r.counts) != 6 \
                or not all(_INT32[0] <= c <= _INT32[1] for c in r.counts):
            raise ValueError(f"RDT record out of range: {r!r}")
        out += _RECORD.pack(r.rdt_sequence, r.ft_sequence, r.status, *r.counts)
    return bytes(out)


def decode_records(data: bytes) -> list[RdtRecord]:
    """The records of one response datagram. Raises NetFTProtocolError for an empty datagram or one
    whose size is not a multiple of 36 bytes."""
    if len(data) == 0 or len(data) % RECORD_SIZE:
        raise NetFTProtocolError(
            f"Net F/T: datagram of {len(data)} bytes is not a whole number of {RECORD_SIZE}-byte RDT records")
    return [RdtRecord(f[0], f[1], f[2], (f[3], f[4], f[5], f[6], f[7], f[8])) for f in _RECORD.iter_unpack(data)]


@dataclass(frozen=True)
class NetFTSample:
    """The newest reading: ``wrench`` (6,) [N, N m] in the sensor frame, the record's sequence numbers
    and status, and ``received_s`` (time.monotonic() when it arrived)."""

    wrench: np.ndarray
    rdt_sequence: int
    ft_sequence: int
    status: int
    received_s: float


class NetFTClient:
    """Streams RDT records from one sensor. Built without I/O; :meth:`open` binds a UDP socket (the
    sensor answers to the address and port the request came from) and starts real-time streaming.

    :meth:`read` never blocks longer than ``timeout_s`` (only while no record has arrived yet): it
    drains the datagrams that arrived and returns the newest record. ``lost`` counts records missing
    from the rdt_sequence (gaps, wrap-around at 2³² handled), ``malformed`` the datagrams refused."""

    def __init__(self, host: str, port: int = RDT_PORT, counts_per_force: float = 1_000_000.0,
                 counts_per_torque: float = 1_000_000.0, timeout_s: float = 0.5) -> None:
        for name, v in (("counts_per_force", counts_per_force), ("counts_per_torque", counts_per_torque), ("timeout_s", timeout_s)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"Net F/T {host}: {name} must be a finite number > 0, got {v!r}")
        if not 0 < int(port) < 65536:
            raise ValueError(f"Net F/T {host}: port must be in 1..65535, got {port!r}")
        self.host, self.port = str(host), int(port)
        self.counts_per_force, self.counts_per_torque = float(counts_per_force), float(counts_per_torque)
        self.timeout_s = float(timeout_s)
        self.lost = 0
        self.malformed = 0
        self.received = 0
        self._sock: socket.socket | None = None
        self._last_seq: int | None = None
        self._newest: NetFTSample | None = None

    def open(self) -> None:
        """Bind, connect to the sensor and request endless real-time streaming. Raises HardwareError."""
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.connect((self.host, self.port))
            sock.send(encode_request(RdtCommand.START_REALTIME, 0))
        except OSError as err:
            raise HardwareError(f"Net F/T {self.host}:{self.port}: cannot start streaming ({err})") from None
        self._sock, self._last_seq, self._newest = sock, None, None

    def command(self, command: RdtCommand, sample_count: int = 0) -> None:
        """Send one request (stop, bias, ...). Raises HardwareError when not open or on a socket error."""
        if self._sock is None:
            raise HardwareError(f"Net F/T {self.host}:{self.port}: not open")
        try:
            self._sock.send(encode_request(command, sample_count))
        except OSError as err:
            raise HardwareError(f"Net F/T {self.host}:{self.port}: {err}") from None

    def _take(self, data: bytes) -> None:
        records = decode_records(data)  # NetFTProtocolError for a malformed datagram
        now = time.monotonic()
        for r in records:
            if self._last_seq is not None:
                gap = (r.rdt_sequence - self._last_seq - 1) % _WRAP
                if gap < _WRAP // 2:  # a late or repeated record is not a loss
                    self.lost += gap
            self._last_seq = r.rdt_sequence
        r = records[-1]
        self.received += len(records)
        self._newest = NetFTSample(r.wrench(self.counts_per_force, self.counts_per_torque), r.rdt_sequence,
                                   r.ft_sequence, r.status, now)

    def read(self) -> NetFTSample:
        """The newest record (draining what has arrived). Raises NetFTProtocolError for a malformed
        datagram (counted in ``malformed``; the next read goes on), HardwareError when nothing arrives
        within ``timeout_s`` before the first record, or when not open."""
        sock = self._sock
        if sock is None:
            raise HardwareError(f"Net F/T {self.host}:{self.port}: not open")
        deadline = time.monotonic() + self.timeout_s
        bad: NetFTProtocolError | None = None
        while True:
            if self._newest is None:  # wait for the first record, at most until the deadline
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                sock.settimeout(remaining)
            else:
                sock.setblocking(False)
            try:
                data = sock.recv(65536)
            except (BlockingIOError, TimeoutError):
                break
            except OSError as err:  # e.g. ICMP port unreachable: nobody listens there
                raise HardwareError(f"Net F/T {self.host}:{self.port}: {err}") from None
            try:
                self._take(data)
            except NetFTProtocolError as err:
                self.malformed += 1
                bad = bad or err
        if bad is not None:
            raise bad
        if self._newest is None:
            raise HardwareError(f"Net F/T {self.host}:{self.port}: no record within {self.timeout_s:g} s (sensor off, wrong host or port?)")
        return self._newest

    def close(self) -> None:
        """Stop streaming and release the socket (idempotent, never raises)."""
        sock, self._sock = self._sock, None
        if sock is None:
            return
        with contextlib.suppress(OSError):
            sock.send(encode_request(RdtCommand.STOP, 0))
        sock.close()


class NetFTEmulator:
    """The sensor's side of RDT on loopback, for tests: answers requests on ``(host, port)`` (port 0:
    a free one, see :attr:`address`), streams ``wrench_fn()`` (6,) [N, N m] as counts at ``rate_hz``
    to whoever asked. ``skip`` holds rdt_sequence numbers never sent (simulated losses); ``send_raw``
    injects a datagram; SET_BIAS makes the current wrench the zero. Runs a daemon thread; :meth:`close`
    stops it."""

    def __init__(self, wrench_fn: Callable[[], np.ndarray], host: str = "127.0.0.1", port: int = 0,
                 counts_per_force: float = 1_000_000.0, counts_per_torque: float = 1_000_000.0,
                 rate_hz: float = 1000.0, status: int = 0, skip: frozenset[int] = frozenset()) -> None:
        self.wrench_fn = wrench_fn
        self.cpf, self.cpt = float(counts_per_force), float(counts_per_torque)
        self.period_s = 1.0 / float(rate_hz)
        self.status = int(status)
        self.skip = set(skip)
        self.bias = np.zeros(6)
        self.requests: list[tuple[int, int]] = []
        self.ft_sequence = 0
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self._sock.settimeout(0.005)
        self.address: tuple[str, int] = self._sock.getsockname()
        self._peer: tuple[str, int] | None = None
        self._remaining = 0  # records left in the current stream (-1: endless)
        self._rdt = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="netft-emulator", daemon=True)
        self._thread.start()

    def counts(self, wrench: np.ndarray) -> tuple[int, int, int, int, int, int]:
        w = np.asarray(wrench, float) - self.bias
        c = np.concatenate([w[:3] * self.cpf, w[3:] * self.cpt])
        return tuple(int(v) for v in np.clip(np.rint(c), *_INT32))  # type: ignore[return-value]

    def send_raw(self, data: bytes) -> None:
        """Send ``data`` as one datagram to the client that last asked for records."""
        if self._peer is not None:
            self._sock.sendto(data, self._peer)

    def _serve(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                data, peer = self._sock.recvfrom(64)
                self._handle(data, peer)
            except TimeoutError:
                pass
            except (NetFTProtocolError, OSError):
                continue  # a real sensor ignores what it cannot parse
            now = time.monotonic()
            while self._remaining != 0 and self._peer is not None and now >= next_t:
                self._rdt = (self._rdt + 1) % _WRAP
                self.ft_sequence = (self.ft_sequence + 1) % _WRAP
                if self._rdt not in self.skip:
                    rec = RdtRecord(self._rdt, self.ft_sequence, self.status, self.counts(self.wrench_fn()))
                    with contextlib.suppress(OSError):
                        self._sock.sendto(encode_records([rec]), self._peer)
                if self._remaining > 0:
                    self._remaining -= 1
                next_t = max(next_t + self.period_s, now - self.period_s)
            if self._remaining == 0:
                next_t = now

    def _handle(self, data: bytes, peer: tuple[str, int]) -> None:
        command, count = decode_request(data)
        self.requests.append((command, count))
        if command in (RdtCommand.START_REALTIME, RdtCommand.START_BUFFERED):
            self._peer, self._remaining, self._rdt = peer, (count if count else -1), 0
        elif command == RdtCommand.STOP:
            self._remaining = 0
        elif command == RdtCommand.SET_BIAS:
            self.bias = np.asarray(self.wrench_fn(), float).copy()

    def close(self) -> None:
        """Stop the server thread and release its socket (idempotent)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._sock.close()
