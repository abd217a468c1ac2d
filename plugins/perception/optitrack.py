"""Perception plugin ``optitrack``: markers on the cable from OptiTrack Motive over NatNet.

A receiver thread (:class:`dloctl.natnet.client.NatNetClient`) decodes every FRAMEOFDATA, picks the
candidate markers (``markers``: ``unlabeled`` — Motive's unlabeled point-cloud markers, model id 0,
gripper rigid-body markers excluded; ``labeled`` — every labeled marker not belonging to a rigid body
of the model definitions; ``marker_set`` — the named marker set, already in order), maps them from
Motive's frame to the world frame (p_world = R p_mocap + t, ``rotation`` row-major and
``translation_m``; the default R maps Motive's y-up to the world's z-up: world (x, y, z) =
(x_m, -z_m, y_m)) and, except for ``marker_set``, assigns them to the control points with
:class:`dloctl.tracking.MarkerTracker` (ghosts and foreign markers rejected, an id change never swaps
control points). :meth:`read` never blocks: it returns the newest result, NaN rows for control points
not seen, ``seq`` unchanged while no new frame has arrived (the supervisor's stale stop then fires after
``controller.safety.stale_timeout_s``), all rows NaN once no frame has come for ``stale_timeout_s``.

Latency: camera mid-exposure (Motive's stamp, mapped to our clock by NatNet echoes) to the moment the
control points were available; each frame's ``stamp_s`` is its exposure time on the loop's clock, so
the loop's frame age includes it, and :class:`OptiTrackFrame` carries it as ``latency_s``.

New frames are signalled (:class:`dloctl.contracts.FrameWaiting`): :meth:`wait_frame` blocks until the
receiver thread has stored a frame newer than the last :meth:`read`'s, the loop's cue under
``clock=frame``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import threading
import time
import typing
from collections import deque
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from dloctl.contracts import Frame, PluginContext
from dloctl.errors import ConfigError, DloctlError, HardwareError
from dloctl.tracking import MarkerTracker, TrackerConfig
from dloctl.validation import spec

if typing.TYPE_CHECKING:
    from dloctl.natnet.client import NatNetClient

__all__ = ["OptiTrackPerception", "OptiTrackConfig", "OptiTrackFrame", "MarkerSource", "Transport"]

_OCTET = r"(25[0-5]|2[0-4][0-9]|1[0-9][0-9]|[1-9]?[0-9])"
IPV4 = rf"{_OCTET}(\.{_OCTET}){{3}}"
Y_UP_TO_Z_UP = [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0]
_ROTATION_TOLERANCE = 1e-6  # |R Rᵀ - I| and |det R - 1|: a rotation typed with 7+ significant digits passes


class MarkerSource(StrEnum):
    unlabeled = "unlabeled"
    labeled = "labeled"
    marker_set = "marker_set"


class Transport(StrEnum):
    auto = "auto"  # what SERVERINFO says
    multicast = "multicast"
    unicast = "unicast"


TRACKER_PREFIX = "tracker_"
# The tracker's parameters, flat (``tracker_max_jump_m`` ...), generated from dloctl.tracking.TrackerConfig
# so its defaults and declared ranges stay in one place; forwarded to the tracker by tracker_config().
_TrackerFields = dataclasses.make_dataclass(
    "_TrackerFields",
    [(TRACKER_PREFIX + f.name, typing.get_type_hints(TrackerConfig)[f.name], dataclasses.field(default=f.default, metadata=f.metadata))
     for f in dataclasses.fields(TrackerConfig)])
_TrackerFields.__module__ = __name__


@dataclass
class OptiTrackConfig(_TrackerFields):  # type: ignore[misc,valid-type]  # a generated base: the tracker's fields
    server_address: str = spec("127.0.0.1", pattern=IPV4, why="the Motive computer's IPv4 address")
    local_interface: str = spec("127.0.0.1", pattern=IPV4, why="this computer's IPv4 address on the mocap network (joins multicast there)")
    command_port: int = spec(1510, ge=1, le=65535, why="Motive's command port")
    data_port: int = spec(0, ge=0, le=65535, why="multicast data port; 0: the one SERVERINFO announces (Motive: 1511)")
    transport: Transport = Transport.auto
    multicast_group: str = spec("", pattern=rf"|{IPV4}", why="an IPv4 multicast group, or empty for SERVERINFO's (Motive: 239.255.42.99)")
    natnet_version: str = spec("auto", pattern=r"auto|3\.0|3\.1|4\.0|4\.1|4\.2", why="auto (the server's), 3.0, 3.1, 4.0, 4.1 or 4.2")
    markers: MarkerSource = MarkerSource.unlabeled
    marker_set: str = spec("", pattern=r"[^\x00]{0,255}", why="the Motive marker set name (markers=marker_set)")
    rotation: list[float] = spec(list(Y_UP_TO_Z_UP), length=9, ge=-1.0, le=1.0,
                                 why="mocap-to-world rotation R, row-major; p_world = R p_mocap + t; a proper rotation")
    translation_m: list[float] = spec([0.0, 0.0, 0.0], length=3, ge=-100.0, le=100.0, unit="m", why="t: the mocap origin in the world frame")
    calibration_file: str = ""  # a `dloctl calibrate` OUT.yaml: its world_T_mocap replaces rotation and translation_m
    start_point: list[float] = spec([], max_length=3, ge=-100.0, le=100.0, unit="m",
                                    why="world position of the s = 0 end; empty: the clamped base or the first gripper's initial pose")
    stale_timeout_s: float = spec(0.25, gt=0, le=60.0, unit="s", why="no frame for this long: every control point NaN")
    timeout_s: float = spec(1.0, gt=0, le=30.0, unit="s", why="wait for each handshake answer (3 tries)")
    acquire_timeout_s: float = spec(3.0, gt=0, le=600.0, unit="s", why="open() waits this long for the markers to be ordered")

    def tracker_config(self) -> TrackerConfig:
        """The ``tracker_*`` fields as a :class:`~dloctl.tracking.TrackerConfig`."""
        return TrackerConfig(**{f.name: getattr(self, TRACKER_PREFIX + f.name) for f in dataclasses.fields(TrackerConfig)})


@dataclass(frozen=True)
class OptiTrackFrame(Frame):
    """A :class:`~dloctl.contracts.Frame` with the frame's latency [s] (camera mid-exposure to control
    points available; NaN if unknown), Motive's frame number (``frame_number``) and the inputs the
    tracker rejected."""

    latency_s: float = math.nan
    rejected: int = 0


def mocap_to_world(config: OptiTrackConfig, key: str = "perception.params") -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of the config (or of its ``calibration_file``'s ``world_T_mocap``), R checked to be a proper
    rotation. Raises ConfigError."""
    rotation, translation = list(config.rotation), list(config.translation_m)
    if config.calibration_file:
        from dloctl.calibration import read_calibration

        doc = read_calibration(config.calibration_file)
        w = doc.get("world_T_mocap")
        if not isinstance(w, dict) or not isinstance(w.get("rotation"), list) or not isinstance(w.get("translation_m"), list):
            raise ConfigError(f"{key}.calibration_file {config.calibration_file!r} has no world_T_mocap rotation and translation_m")
        rotation, translation = list(w["rotation"]), list(w["translation_m"])
        key = f"{key}.calibration_file's world_T_mocap"
    R = np.asarray(rotation, dtype=float)
    if R.shape != (9,) or not np.all(np.isfinite(R)):
        raise ConfigError(f"{key}.rotation must be 9 finite numbers (a 3x3 rotation, row-major), got {rotation!r}")
    R = R.reshape(3, 3)
    orth = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if orth > _ROTATION_TOLERANCE or abs(det - 1.0) > _ROTATION_TOLERANCE:
        what = "a reflection (det -1)" if det < 0 else f"not orthonormal (|R Rᵀ - I| = {orth:.2g})"
        raise ConfigError(f"{key}.rotation {rotation!r} is {what}; it must be a proper rotation (orthonormal, det +1), "
                          f"e.g. {Y_UP_TO_Z_UP} for Motive's y-up to a z-up world")
    t = np.asarray(translation, dtype=float)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ConfigError(f"{key}.translation_m must be 3 finite numbers, got {translation!r}")
    return R, t


@dataclass
class _Latest:
    markers: np.ndarray
    seq: int
    received_s: float  # perf_counter [s] of the datagram's receipt
    exposure_s: float  # perf_counter [s] of the camera mid-exposure (NaN if unknown)
    latency_s: float  # mid-exposure to control points available [s] (NaN if unknown)
    frame_number: int
    rejected: int


class OptiTrackPerception:
    """See the module docstring. Built without I/O; :meth:`open` connects."""

    Config = OptiTrackConfig

    def __init__(self, config: OptiTrackConfig, context: PluginContext) -> None:
        self.config = config
        self.context = context
        self.R, self.t = mocap_to_world(config)
        self._RT = np.ascontiguousarray(self.R.T)
        if config.markers == MarkerSource.marker_set and not config.marker_set:
            raise ConfigError("perception.params.marker_set is empty; markers=marker_set needs the name of a Motive marker set")
        if len(config.start_point) not in (0, 3):
            raise ConfigError(f"perception.params.start_point must be empty or [x, y, z] [m], got {config.start_point!r}")
        self.marker_s = np.asarray(context.marker_s, dtype=float)
        self.n = len(self.marker_s)
        self.tracker = MarkerTracker(self.marker_s, config.tracker_config(), config_key="perception.params.tracker")
        self._client: NatNetClient | None = None
        self._lock = threading.Lock()
        self._fresh = threading.Condition(self._lock)  # notified when a frame is stored (wait_frame)
        self._latest: _Latest | None = None
        self._seq = 0
        self._read_seq = 0  # seq of the frame the last read() returned (wait_frame waits for a newer one)
        self._dropped_reported = 0
        self._last_number = -1
        self._rigid_ids: set[int] = set()
        self.processing_s: deque[float] = deque(maxlen=100_000)  # datagram received -> control points stored [s]
        self.frames_seen = 0
        self._last_reason = ""
        self._foreign_closed = 0

    # -- lifecycle ---------------------------------------------------------------------------------
    def open(self) -> None:
        """Connect (CONNECT/SERVERINFO, the bitstream version, model definitions), then wait up to
        ``acquire_timeout_s`` for the control points to be ordered. Raises HardwareError (unreachable
        server, wrong version, no multicast route, no frames, markers that cannot be ordered) or
        ConfigError (an unknown marker set, one with another number of markers)."""
        from dloctl.natnet.client import NatNetClient
        from dloctl.natnet.protocol import NatNetError, parse_version

        c = self.config
        self._set_start()
        try:
            version = None if c.natnet_version == "auto" else parse_version(c.natnet_version)
        except NatNetError as err:
            raise ConfigError(f"perception.params.natnet_version: {err}") from None
        multicast = None if c.transport == Transport.auto else c.transport == Transport.multicast
        client = NatNetClient(c.server_address, c.command_port, c.local_interface, multicast, c.multicast_group or None, c.data_port,
                              version, c.timeout_s, on_frame=self._on_frame)
        self._client = client
        try:
            client.connect()
            self._check_model()
            self._wait_acquired()
        except BaseException:
            self.close()
            raise

    def _set_start(self) -> None:
        """The tracker's hints for ordering the markers: the s = 0 end (``start_point``, else the clamp,
        else the first gripper) and, when the robot's grippers are known, the s = L end (the second
        gripper, or the one arm's) with the model's length: a chain of markers must reach both ends, so a
        ghost beside the cable cannot stand in for the far markers. The far end is a hint for the first
        acquisition only (it is cleared once the ordering is acquired)."""
        ctx = self.context
        start = None
        if self.config.start_point:
            start = np.asarray(self.config.start_point, dtype=float)
        elif ctx.base_pose is not None:
            start = np.asarray(ctx.base_pose.p, dtype=float)
        elif ctx.initial_poses and ctx.arms == 2:
            start = np.asarray(ctx.initial_poses[0].p, dtype=float)
        self.tracker.start_point = start
        holds_end = ctx.initial_poses[-1] if ctx.initial_poses and len(ctx.initial_poses) == ctx.arms else None
        if holds_end is not None and ctx.model is not None and ctx.model.length >= float(self.marker_s[-1]):
            self.tracker.set_end(np.asarray(holds_end.p, dtype=float), float(ctx.model.length))

    def _check_model(self) -> None:
        c, client = self.config, self._client
        assert client is not None and client.model is not None
        self._rigid_ids = {rb.id for rb in client.model.rigid_bodies}
        if c.markers != MarkerSource.marker_set:
            return
        ms = client.model.marker_set(c.marker_set)
        if ms is None:
            names = client.model.marker_set_names
            raise ConfigError(f"perception.params.marker_set {c.marker_set!r} is not a marker set of the server; it has: "
                              f"{', '.join(names) or 'none'}")
        if len(ms.marker_names) != self.n:
            raise ConfigError(f"perception.params.marker_set {c.marker_set!r} has {len(ms.marker_names)} markers but the object has "
                              f"{self.n} control points (object.markers)")

    def _wait_acquired(self) -> None:
        c = self.config
        deadline = time.perf_counter() + c.acquire_timeout_s
        while time.perf_counter() < deadline:
            with self._lock:
                latest = self._latest
            if latest is not None and (c.markers == MarkerSource.marker_set or self.tracker.acquired):
                return
            time.sleep(0.005)
        client = self._client
        assert client is not None
        st = client.stats()
        if st.frames == 0:
            extra = f"; {st.decode_errors} undecodable ({st.last_error})" if st.decode_errors else ""
            if st.foreign_datagrams:
                extra += (f"; {st.foreign_datagrams} datagrams from other addresses dropped (the last from {st.last_foreign_source}): "
                          "frames count only from server_address")
            how = f"multicast {c.multicast_group or 'group'} on local_interface {c.local_interface}" if client.multicast else "unicast"
            raise HardwareError(f"perception optitrack: no frame from {c.server_address} within acquire_timeout_s = {c.acquire_timeout_s:g} s "
                                f"({how}{extra}; is Motive streaming, is there a route?)")
        raise HardwareError(f"perception optitrack: the {self.n} control points could not be ordered from the markers within "
                            f"acquire_timeout_s = {c.acquire_timeout_s:g} s ({self._last_reason or 'no candidate markers'}; "
                            f"markers={c.markers.value}, tracker gaps from object.markers)")

    @property
    def foreign_datagrams(self) -> int:
        """Datagrams the NatNet client dropped because they did not come from ``server_address`` (since
        open; kept after close)."""
        client = self._client
        return client.foreign_datagrams if client is not None else self._foreign_closed

    def close(self) -> None:
        """Disconnect (idempotent, never raises)."""
        client, self._client = self._client, None
        if client is not None:
            self._foreign_closed = client.foreign_datagrams
            with contextlib.suppress(Exception):  # close never raises (contract)
                client.close()

    # -- receiver thread ---------------------------------------------------------------------------
    def _candidates(self, frame: object) -> tuple[np.ndarray, np.ndarray | None]:
        """(points (k, 3) world, exclude (m, 3) world or None) of one FrameOfData. Few numpy calls:
        this runs for every frame on the receiver thread. Motive's ids are not passed to the tracker
        (it reports them, never uses them to assign, and they cost it a third of its time)."""
        rec = frame.labeled_markers.records  # type: ignore[attr-defined]
        pos = rec["pos"]
        foreign: np.ndarray | None = None
        if self.config.markers == MarkerSource.unlabeled:
            if len(rec) == 0:  # a server without labeled markers: its legacy unlabeled list
                pos = frame.unlabeled  # type: ignore[attr-defined]
            else:
                other = rec["id"] >= 65536  # model id != 0: markers of rigid bodies, skeletons, assets
                if other.any():
                    pos, foreign = pos[~other], pos[other]
        elif self._rigid_ids:
            rigid = np.isin(rec["id"] >> 16, list(self._rigid_ids))
            if rigid.any():
                pos, foreign = pos[~rigid], pos[rigid]
        world = pos.astype(np.float64) @ self._RT + self.t
        return world, (foreign.astype(np.float64) @ self._RT + self.t if foreign is not None else None)

    def _on_frame(self, rec: object) -> None:
        frame = rec.frame  # type: ignore[attr-defined]
        try:
            if self.config.markers == MarkerSource.marker_set:
                ms = frame.marker_set(self.config.marker_set)
                if ms is None or len(ms.positions) != self.n:
                    return
                markers = np.asarray(ms.positions, dtype=float) @ self.R.T + self.t
                markers[~np.isfinite(markers).all(axis=1)] = np.nan
                rejected = 0
            else:
                pts, exclude = self._candidates(frame)
                gap = frame.frame_number - self._last_number if self._last_number >= 0 else 1
                res = self.tracker.update(pts, None, exclude, frames=gap if 1 <= gap <= 1000 else 1)
                if res.new_acquisition and self.tracker.end_point is not None:
                    # the far end was where the arm held it when the perception opened: after a total loss
                    # later (the arms moved), ordering from s = 0 alone again, as without the hint
                    self.tracker.set_end(None, None)
                markers, rejected = res.points, res.rejected
                if not res.acquired:
                    self._last_reason = res.reason
            self._last_number = frame.frame_number
        except DloctlError as err:  # a frame the tracker refuses (shape): skip it, keep the reason
            self._last_reason = str(err)
            return
        done = time.perf_counter()
        latency = rec.latency_s + (done - rec.received_s)  # type: ignore[attr-defined]
        with self._lock:
            self._seq += 1
            self._latest = _Latest(markers, self._seq, rec.received_s, rec.received_s - rec.latency_s,  # type: ignore[attr-defined]
                                   latency, frame.frame_number, rejected)
            self._fresh.notify_all()
        self.frames_seen += 1
        self.processing_s.append(done - rec.received_s)  # type: ignore[attr-defined]

    # -- loop side ---------------------------------------------------------------------------------
    def wait_frame(self, timeout_s: float) -> bool:
        """Block until the receiver thread has stored a frame newer than the last :meth:`read`'s (True), or
        for at most ``timeout_s`` [s] of wall time (False; 0 or less: no wait). Never raises."""
        with self._fresh:
            return self._fresh.wait_for(self._unread, timeout=max(0.0, float(timeout_s)))

    def _unread(self) -> bool:
        """A frame newer than the last read's is stored (called with the lock held)."""
        return self._latest is not None and self._latest.seq != self._read_seq

    def read(self, now_s: float) -> Frame:
        """The newest control points (never blocks). ``stamp_s`` = ``now_s`` minus the frame's age
        (receipt to now, plus its latency when known)."""
        with self._lock:
            latest = self._latest
            if latest is not None:
                self._read_seq = latest.seq
        client = self._client
        dropped = 0
        if client is not None:
            total = client.stats().dropped
            dropped, self._dropped_reported = max(0, total - self._dropped_reported), total
        if latest is None:
            return OptiTrackFrame(float(now_s), np.full((self.n, 3), np.nan), 0, dropped)
        now_perf = time.perf_counter()
        since = now_perf - latest.received_s
        observed = latest.exposure_s if math.isfinite(latest.exposure_s) else latest.received_s
        markers = latest.markers
        if since > self.config.stale_timeout_s:
            markers = np.full((self.n, 3), np.nan)
        return OptiTrackFrame(float(now_s) - (now_perf - observed), markers.copy(), latest.seq, dropped,
                              latest.latency_s, latest.frame_number, latest.rejected)
