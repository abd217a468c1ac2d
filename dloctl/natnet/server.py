"""A Motive emulator: a NatNet server streaming the markers of a simulated or recorded object.

:class:`MotiveEmulator` answers the command channel like Motive (CONNECT → SERVERINFO, REQUEST_MODELDEF →
MODELDEF, ECHOREQUEST → ECHORESPONSE, KEEPALIVE, ``Bitstream``, ``FrameRate``, ``UnitsToMillimeters``,
``AnalogSamplesPerMocapFrame`` and ``CurrentMode`` requests, DISCONNECT) and streams
FRAMEOFDATA at ``rate_hz`` to every unicast client (in the bitstream version it asked for; a client
that sends nothing for ``client_timeout_s`` is dropped, as Motive does) and, if ``multicast_group`` is
set, to that group in the server's own version.

Each frame it calls ``source()`` for the true marker positions (n, 3) [m] in the WORLD frame, maps
them to Motive's frame by the inverse of ``mocap_to_world`` (p_world = R p_mocap + t; the default R
maps Motive's y-up to a z-up world) and sends them as Motive sends markers on a cable: unlabeled
markers (labeled-marker entries with model id 0 and the unlabeled bit, ids from 50000, plus the legacy
unlabeled list) and a marker set ``marker_set`` holding the true markers in order (NaN rows for
occluded ones). ``foreign()`` optionally adds a rigid body (id 1, "gripper") whose markers are
labeled with model id 1. :class:`Faults` adds occlusion bursts, ghost markers, id reshuffles, dropped
frames (numbers skipped) and latency jitter. Stamps are ticks of a clock of ``clock_frequency_hz``
derived from ``time.perf_counter_ns`` (so a client on the same machine can check its latency).
"""

from __future__ import annotations

import contextlib
import math
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from dloctl.errors import ConfigError, HardwareError
from dloctl.natnet.frames import MARKER_PC_SOLVED, MARKER_UNLABELED
from dloctl.natnet.modeldef import MarkerSetDescription, RigidBodyDescription, RigidBodyMarker
from dloctl.natnet.protocol import (
    Connect,
    Disconnect,
    EchoRequest,
    EchoResponse,
    FrameOfData,
    KeepAlive,
    LabeledMarkers,
    MarkerSet,
    ModelDef,
    NatNetError,
    Request,
    RequestModelDef,
    Response,
    RigidBodies,
    ServerInfo,
    UnrecognizedRequest,
    Version,
    decode,
    encode,
)
from dloctl.natnet.wire import SUPPORTED_VERSIONS

__all__ = ["Faults", "MotiveEmulator", "Y_UP_TO_Z_UP", "MarkerSample", "replay_source", "synthetic_source"]

Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""Rotation mapping Motive's y-up axes to a z-up world: world (x, y, z) = (x_m, -z_m, y_m)."""

_FIRST_UNLABELED_ID = 50000
# A NatNet marker id is (model id << 16) | marker id, model 0 for unlabeled markers: an unlabeled marker's
# id must stay within 16 bits, else a client reads it as a marker of model 1, an asset's (a stream with
# ghosts at 240 Hz uses up the ids from 50000 in about 30 s). New ids count up and wrap within the range.
_LAST_UNLABELED_ID = 0xFFFF
_FOREIGN_BODY_ID = 1


@dataclass
class Faults:
    """What goes wrong on a real stream (all off by default). Rates are per second of streaming."""

    occlusion_rate_hz: float = 0.0  # occlusion bursts started per second (each hides one true marker)
    occlusion_frames: int = 12  # length of a burst [frames]
    ghosts: int = 0  # ghost markers added to each frame
    ghost_spread_m: float = 0.05  # ghosts lie within this distance of a random true marker [m]
    reshuffle_rate_hz: float = 0.0  # id reshuffles per second (every marker gets a new id)
    drop_probability: float = 0.0  # a frame is not sent (its number is skipped)
    latency_s: float = 0.002  # camera mid-exposure to transmit [s]
    jitter_s: float = 0.0  # extra random delay before each send, uniform in [0, jitter_s] [s]
    seed: int = 0

    def check(self) -> None:
        for name in ("occlusion_rate_hz", "ghost_spread_m", "reshuffle_rate_hz", "latency_s", "jitter_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"mocap faults: {name} must be a finite number >= 0, got {v!r}")
        if not 0 <= self.drop_probability < 1:
            raise ConfigError(f"mocap faults: drop_probability must be in [0, 1), got {self.drop_probability!r}")
        if self.occlusion_frames < 1 or self.ghosts < 0 or self.ghosts > 1000:
            raise ConfigError(f"mocap faults: occlusion_frames must be >= 1 and ghosts in [0, 1000], got "
                              f"{self.occlusion_frames!r}, {self.ghosts!r}")


@dataclass
class _Client:
    version: Version
    last_seen_s: float


@dataclass
class _Markers:
    """The emulator's per-marker state: Motive ids and occlusion countdowns."""

    ids: np.ndarray
    occluded: np.ndarray
    next_id: int = _FIRST_UNLABELED_ID
    reshuffles: int = 0

    def take(self, k: int) -> np.ndarray:
        """``k`` new unlabeled-marker ids, counting up from ``next_id`` and wrapping within
        [_FIRST_UNLABELED_ID, _LAST_UNLABELED_ID], none held by a marker now."""
        out: list[int] = []
        busy = set(self.ids.tolist())
        while len(out) < k:
            i = self.next_id
            self.next_id = _FIRST_UNLABELED_ID if i >= _LAST_UNLABELED_ID else i + 1
            if i not in busy:
                out.append(i)
                busy.add(i)
        return np.array(out, dtype=np.int64)


@dataclass
class SendRecord:
    frame_number: int
    sent_s: float  # perf_counter [s] just before sendto
    world: np.ndarray  # (n, 3) the true markers of that frame [m], world frame


class MotiveEmulator:
    """A NatNet server in this process (threads), for tests, benchmarks and hardware-in-the-loop runs.

    Args:
        source: () -> (n, 3) true marker positions [m], WORLD frame (NaN rows: not visible).
        version: the server's NatNet version (multicast streams it; unicast clients may ask for another).
        rate_hz: frame rate [Hz] (Motive: 120–360 typical; 1–1000 accepted).
        host: the address to bind (and the multicast interface); command_port: 0 = any free port.
        data_port: the multicast data port (0 = any free one) and what SERVERINFO announces.
        multicast_group: stream there too (None: unicast only).
        mocap_to_world: (R (3, 3), t (3,)) with p_world = R p_mocap + t; default (Y_UP_TO_Z_UP, 0).
        faults: :class:`Faults`; foreign: () -> (m, 3) world positions of a gripper rigid body's markers.
        marker_set: the name of the marker set holding the true markers in order.
        record_sends: keep (frame number, send time) of every frame sent (benchmarks).
        analog_samples_per_frame: the answer to ``AnalogSamplesPerMocapFrame`` (no analog devices: 0).
    """

    def __init__(self, source: Callable[[], np.ndarray], version: Version = (4, 1), rate_hz: float = 240.0,
                 host: str = "127.0.0.1", command_port: int = 0, data_port: int = 0, multicast_group: str | None = None,
                 mocap_to_world: tuple[np.ndarray, np.ndarray] | None = None, faults: Faults | None = None,
                 foreign: Callable[[], np.ndarray] | None = None, marker_set: str = "cable", app_name: str = "Motive",
                 clock_frequency_hz: int = 10_000_000, client_timeout_s: float = 5.0, record_sends: bool = False,
                 analog_samples_per_frame: int = 0) -> None:
        v = (int(version[0]), int(version[1]))
        if v not in SUPPORTED_VERSIONS:
            raise ConfigError(f"mocap: version {v[0]}.{v[1]} is not supported; valid: {', '.join(f'{a}.{b}' for a, b in SUPPORTED_VERSIONS)}")
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 1000.0):
            raise ConfigError(f"mocap: rate must be in [1, 1000] Hz, got {rate_hz!r}")
        self.source = source
        self.version = v
        self.rate_hz = float(rate_hz)
        self.host = host
        self._command_port = int(command_port)
        self._data_port = int(data_port)
        self.multicast_group = multicast_group
        R, t = mocap_to_world if mocap_to_world is not None else (Y_UP_TO_Z_UP, np.zeros(3))
        self.R = np.asarray(R, dtype=float).reshape(3, 3)
        self.t = np.asarray(t, dtype=float).reshape(3)
        self.faults = faults or Faults()
        self.faults.check()
        self.foreign = foreign
        self.marker_set = marker_set
        self.app_name = app_name
        self.clock_frequency_hz = int(clock_frequency_hz)
        self.client_timeout_s = float(client_timeout_s)
        self.analog_samples_per_frame = int(analog_samples_per_frame)
        self.sends: deque[SendRecord] | None = deque(maxlen=1_000_000) if record_sends else None
        self.frames_sent = 0
        self.frames_dropped = 0
        self.dropped_numbers: deque[int] = deque(maxlen=100_000)  # frame numbers skipped on purpose
        self.paused = threading.Event()  # set: stop streaming (tests of a lost stream); commands still answered
        self._rng = np.random.default_rng(self.faults.seed)
        self._clients: dict[tuple[str, int], _Client] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._cmd: socket.socket | None = None
        self._data: socket.socket | None = None
        self._state: _Markers | None = None
        # a latency spike on demand: the next frame is held this long after its exposure stamp, then sent
        # (the frames after it keep their schedule); set from another thread, taken by the stream thread
        self.delay_next_s = 0.0
        self._frame_number = 1000
        self._t0 = 0.0

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self) -> MotiveEmulator:
        """Bind the sockets and start the command and streaming threads. Raises HardwareError."""
        try:
            self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self._cmd.bind((self.host, self._command_port))
            self._command_port = self._cmd.getsockname()[1]
            if self.multicast_group is not None:
                self._data = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(self.host))
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
                self._data.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 1)
                if self._data_port == 0:
                    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    probe.bind((self.host, 0))
                    self._data_port = probe.getsockname()[1]
                    probe.close()
        except OSError as err:
            self.stop()
            raise HardwareError(f"mocap: cannot bind {self.host}:{self._command_port}: {err.strerror or err}") from None
        if self._data_port == 0:
            self._data_port = 1511
        self._stop.clear()
        self._t0 = time.perf_counter()
        for target, name in ((self._command_loop, "motive-commands"), (self._stream_loop, "motive-stream")):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        return self

    def stop(self) -> None:
        """Stop the threads and close the sockets (idempotent)."""
        self._stop.set()
        for th in self._threads:
            if th is not threading.current_thread():
                th.join(timeout=2.0)
        self._threads = []
        for s in (self._cmd, self._data):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        self._cmd = self._data = None

    def __enter__(self) -> MotiveEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def address(self) -> tuple[str, int]:
        """(host, command port)."""
        return self.host, self._command_port

    @property
    def command_port(self) -> int:
        return self._command_port

    @property
    def data_port(self) -> int:
        return self._data_port

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._clients)

    def ticks(self) -> int:
        """Now on the emulated high-resolution clock [ticks]."""
        return time.perf_counter_ns() * self.clock_frequency_hz // 1_000_000_000

    # -- command channel ---------------------------------------------------------------------------
    def server_info(self) -> ServerInfo:
        return ServerInfo(self.app_name, (3, 1, 0, 0) if self.version >= (4, 0) else (2, 1, 0, 0),
                          (self.version[0], self.version[1], 0, 0), self.clock_frequency_hz, self._data_port,
                          self.multicast_group is not None, self.multicast_group or "255.255.255.255")

    def model_def(self) -> ModelDef:
        n = self._n_markers()
        descs: list = [MarkerSetDescription(self.marker_set, tuple(f"{self.marker_set}_{i + 1}" for i in range(n))),
                       MarkerSetDescription("all", tuple(f"{self.marker_set}_{i + 1}" for i in range(n)))]
        if self.foreign is not None:
            pts = self._to_mocap(np.asarray(self.foreign(), dtype=float).reshape(-1, 3))
            c = np.nanmean(pts, axis=0) if len(pts) else np.zeros(3)
            markers = tuple(RigidBodyMarker((float(p[0] - c[0]), float(p[1] - c[1]), float(p[2] - c[2])), i + 1, f"gripper_{i + 1}")
                            for i, p in enumerate(pts))
            descs.append(RigidBodyDescription("gripper", _FOREIGN_BODY_ID, -1, (0.0, 0.0, 0.0), markers))
        return ModelDef(tuple(descs))

    def _n_markers(self) -> int:
        st = self._state  # the streamed count; the source is asked only before the first frame
        return len(st.ids) if st is not None else int(np.asarray(self.source(), dtype=float).reshape(-1, 3).shape[0])

    def _command_loop(self) -> None:
        while not self._stop.is_set():
            s = self._cmd
            if s is None:
                return
            try:
                ready, _, _ = select.select([s], [], [], 0.05)
                if not ready:
                    continue
                data, addr = s.recvfrom(65536)
            except (OSError, ValueError):
                continue
            try:
                msg = decode(data, self.version)
            except NatNetError:
                continue  # Motive ignores garbage too
            reply = self._answer(msg, addr)
            if reply is not None:
                with contextlib.suppress(OSError, NatNetError):
                    s.sendto(reply, addr)

    def _answer(self, msg: object, addr: tuple[str, int]) -> bytes | None:
        now = time.perf_counter()
        if isinstance(msg, Connect):
            v = msg.requested_version
            v = v if v is not None and v in SUPPORTED_VERSIONS and v[0] == self.version[0] else self.version
            with self._lock:
                self._clients[addr] = _Client(v, now)
            return encode(self.server_info())
        with self._lock:
            client = self._clients.get(addr)
            if client is not None:
                client.last_seen_s = now
        if isinstance(msg, KeepAlive):
            return None
        if isinstance(msg, Disconnect):
            with self._lock:
                self._clients.pop(addr, None)
            return None
        if isinstance(msg, RequestModelDef):
            return encode(self.model_def(), client.version if client else self.version)
        if isinstance(msg, EchoRequest):
            return encode(EchoResponse(msg.client_stamp, self.ticks()))
        if isinstance(msg, Request):
            return encode(self._request(msg.command, client))
        return encode(UnrecognizedRequest())

    def _request(self, command: str, client: _Client | None) -> Response:
        parts = command.strip().split(",")
        if parts[0] == "Bitstream":
            if len(parts) == 1:
                v = client.version if client else self.version
                return Response(text=f"Bitstream,{v[0]}.{v[1]}.0.0")
            try:
                nums = [int(x) for x in parts[1].split(".")]
                want = (nums[0], nums[1] if len(nums) > 1 else 0)
            except (ValueError, IndexError):
                return Response(code=1)
            if client is None or want not in SUPPORTED_VERSIONS or want[0] < 4:
                return Response(code=1)
            client.version = want
            return Response(code=0)
        if parts[0] == "FrameRate":
            return Response.of_float(self.rate_hz)  # a float32 in the 4 bytes, as Motive answers it
        if parts[0] == "UnitsToMillimeters":
            return Response.of_float(1000.0)  # positions in metres
        if parts[0] == "AnalogSamplesPerMocapFrame":
            return Response(code=self.analog_samples_per_frame)
        if parts[0] == "CurrentMode":
            return Response(code=0)  # live
        return Response(code=0) if parts[0] in ("TimelinePlay", "TimelineStop", "LiveMode") else Response(text="Unrecognized")

    # -- streaming ---------------------------------------------------------------------------------
    def _to_mocap(self, world: np.ndarray) -> np.ndarray:
        return (world - self.t) @ self.R  # R^T (p - t), row by row

    def _stream_loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.perf_counter()
        while not self._stop.is_set():
            now = time.perf_counter()
            if now < next_t:
                # sleep, never spin: a spinning thread would hold the GIL from a client in this process
                time.sleep(next_t - now)
            scheduled = next_t
            next_t += period
            if time.perf_counter() - next_t > period:  # fell far behind (a stall): restart the schedule
                next_t = time.perf_counter() + period
            if self.paused.is_set():
                continue
            try:
                self._one_frame(scheduled)
            except Exception:  # noqa: BLE001  # a failing source must not kill the server; it skips the frame
                self.frames_dropped += 1

    def _one_frame(self, scheduled_s: float) -> None:
        f = self.faults
        world = np.asarray(self.source(), dtype=float).reshape(-1, 3)
        n = world.shape[0]
        st = self._state
        if st is None or len(st.ids) != n:
            st = self._state = _Markers(np.arange(_FIRST_UNLABELED_ID, _FIRST_UNLABELED_ID + n), np.zeros(n, dtype=int),
                                        _FIRST_UNLABELED_ID + n)
        rng, dt = self._rng, 1.0 / self.rate_hz
        if f.reshuffle_rate_hz > 0 and rng.random() < f.reshuffle_rate_hz * dt:
            st.ids = st.take(n)[rng.permutation(n)]
            st.reshuffles += 1
        if f.occlusion_rate_hz > 0 and n and rng.random() < f.occlusion_rate_hz * dt:
            i = int(rng.integers(n))
            if st.occluded[i] == 0:
                st.occluded[i] = f.occlusion_frames
                st.ids[i] = st.take(1)[0]  # Motive gives a reappearing marker a new id
        visible = (st.occluded == 0) & np.isfinite(world).all(axis=1)
        st.occluded = np.maximum(st.occluded - 1, 0)
        mocap = self._to_mocap(world)
        number = self._frame_number
        self._frame_number += 1
        if f.drop_probability > 0 and rng.random() < f.drop_probability:
            self.frames_dropped += 1
            self.dropped_numbers.append(number)
            return
        pts, ids = mocap[visible], st.ids[visible]
        if f.ghosts:
            base = mocap[visible] if visible.any() else np.zeros((1, 3))
            k = f.ghosts
            offs = rng.normal(size=(k, 3))
            offs *= (f.ghost_spread_m * rng.random(k) ** (1 / 3) / np.linalg.norm(offs, axis=1).clip(1e-12))[:, None]
            pts = np.vstack([pts, base[rng.integers(len(base), size=k)] + offs])
            ids = np.concatenate([ids, st.take(k)])
        order = np.argsort(ids, kind="stable")
        pts, ids = pts[order], ids[order]
        labeled_ids, labeled_pts = ids.astype(np.int64), pts
        params = np.full(len(ids), MARKER_UNLABELED | MARKER_PC_SOLVED)
        bodies = RigidBodies()
        if self.foreign is not None:
            fp = self._to_mocap(np.asarray(self.foreign(), dtype=float).reshape(-1, 3))
            if len(fp):
                bodies = RigidBodies.build([_FOREIGN_BODY_ID], fp.mean(axis=0, keepdims=True))
                labeled_ids = np.concatenate([labeled_ids, (_FOREIGN_BODY_ID << 16) + 1 + np.arange(len(fp))])
                labeled_pts = np.vstack([labeled_pts, fp])
                params = np.concatenate([params, np.full(len(fp), 0x0C)])  # model solved, has model
        ms = mocap.copy()
        ms[~visible] = np.nan
        k = len(labeled_ids)
        labeled = LabeledMarkers.build(labeled_ids, labeled_pts, np.full(k, 0.014), params, np.full(k, 2e-4))
        mid = self.ticks() - int(f.latency_s * self.clock_frequency_hz)
        elapsed = scheduled_s - self._t0
        if f.jitter_s > 0:
            delay = float(rng.uniform(0.0, min(f.jitter_s, 0.5 / self.rate_hz)))
            time.sleep(delay)
        spike, self.delay_next_s = self.delay_next_s, 0.0
        if spike > 0:
            time.sleep(spike)
        wall = time.time()
        frame = FrameOfData(
            number, (MarkerSet(self.marker_set, ms.astype("<f4")), MarkerSet("all", ms.astype("<f4"))), pts.astype("<f4"), bodies,
            (), (), labeled, (), (), 0, 0, elapsed, mid, mid + int(0.5 * f.latency_s * self.clock_frequency_hz), self.ticks(),
            int(wall), int((wall % 1.0) * 2**32), 0)
        self._send(frame, number, world)

    def truth(self, frame_number: int) -> np.ndarray | None:
        """The true world markers of a frame that was sent (``record_sends`` only), or None."""
        if self.sends is not None:
            for rec in reversed(self.sends):
                if rec.frame_number == frame_number:
                    return rec.world
        return None

    def _send(self, frame: FrameOfData, number: int, world: np.ndarray) -> None:
        packets: dict[Version, bytes] = {}

        def packet(v: Version) -> bytes:
            if v not in packets:
                packets[v] = encode(frame, v)
            return packets[v]

        now = time.perf_counter()
        with self._lock:
            for addr, c in list(self._clients.items()):
                if now - c.last_seen_s > self.client_timeout_s:
                    del self._clients[addr]
            # a multicast server streams to the group only, as Motive does (no unicast copies)
            targets = [] if self.multicast_group is not None else [(addr, c.version) for addr, c in self._clients.items()]
        if self.sends is not None:
            self.sends.append(SendRecord(number, time.perf_counter(), world.copy()))
        cmd = self._cmd
        for addr, v in targets:
            if cmd is not None:
                with contextlib.suppress(OSError):
                    cmd.sendto(packet(v), addr)
        if self._data is not None and self.multicast_group is not None:
            with contextlib.suppress(OSError):
                self._data.sendto(packet(self.version), (self.multicast_group, self._data_port))
        self.frames_sent += 1


# --- sources --------------------------------------------------------------------------------------------

class MarkerSample(Protocol):
    """What a replay reads of one recorded cycle: an :class:`~dloctl.loop.records.IterationRecord` has it
    (``dloctl mocap serve --run`` reads a run's trace through ``dloctl.loop.runfiles``:
    ``dloctl.commands.mocap.run_source``). A Protocol, not the record's class: natnet sits below the loop
    in the import layers (``.importlinter``), yet a renamed field is still a type error here."""

    time_s: float  # the loop's time of the cycle [s]
    markers: list[list[float]]  # measured (n_c, 3) [m], world frame; [] when the cycle has none


def replay_source(samples: Sequence[MarkerSample], what: str, loop: bool = True) -> Callable[[], np.ndarray]:
    """Replays ``samples``' markers at their ``time_s`` in real time from the first call, linearly
    interpolated, looping (``loop``) or holding the last frame. ``what`` names the source in errors.
    Raises ConfigError when no sample has markers or they change shape."""
    times: list[float] = []
    frames: list[np.ndarray] = []
    try:
        for rec in samples:
            if rec.markers:
                times.append(float(rec.time_s))
                frames.append(np.asarray(rec.markers, dtype=float).reshape(-1, 3))
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{what} is not a dloctl trace: {err}") from None
    if not frames or any(f.shape != frames[0].shape for f in frames):
        raise ConfigError(f"{what} has no markers of a consistent shape")
    return _interpolating(np.asarray(times) - times[0], np.stack(frames), loop)


def _interpolating(t: np.ndarray, data: np.ndarray, loop: bool) -> Callable[[], np.ndarray]:
    """The source of frames ``data`` (k, n_c, 3) [m] at times ``t`` (k,) [s] from 0, in real time from
    its first call, linearly interpolated; past the end it loops (``loop``) or holds the last frame."""
    span = float(t[-1]) if len(t) > 1 and t[-1] > 0 else 0.0
    start: list[float] = []

    def source() -> np.ndarray:
        if not start:
            start.append(time.perf_counter())
        if span == 0.0:
            return data[-1].copy()
        el = time.perf_counter() - start[0]
        el = el % span if loop else min(el, span)
        i = int(np.searchsorted(t, el, side="right")) - 1
        i = min(max(i, 0), len(t) - 2)
        w = (el - t[i]) / (t[i + 1] - t[i]) if t[i + 1] > t[i] else 0.0
        return (1 - w) * data[i] + w * data[i + 1]

    return source


def synthetic_source(marker_s: np.ndarray, length_m: float, sway_m: float = 0.02, period_s: float = 4.0,
                     height_m: float = 0.3) -> Callable[[], np.ndarray]:
    """A moving cable-like curve (not physics): markers at arclengths ``marker_s`` along a sagging arc
    from (0, 0, height) to (0.8 L, 0, height), swaying sideways by ``sway_m`` with ``period_s`` [world, m]."""
    s = np.asarray(marker_s, dtype=float) / float(length_m)
    t0 = time.perf_counter()

    def source() -> np.ndarray:
        ph = 2 * math.pi * (time.perf_counter() - t0) / period_s
        x = 0.8 * length_m * s
        y = sway_m * math.sin(ph) * np.sin(math.pi * s)
        z = height_m - 0.25 * length_m * np.sin(math.pi * s)
        return np.column_stack([x, y, z])

    return source


