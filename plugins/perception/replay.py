"""Perception plugin ``replay``: marker frames read back from a recording.

Sources (``source``, ``format``): a dloctl bag or run directory (``dloctl`` / ``run``: the markers the
loop measured, cycle by cycle), a mocap4ros2 bag (``mocap4r2``: ``mocap4r2_msgs/msg/Markers`` on
``topic``, default ``/markers``; ``marker_ids`` maps each of our markers, in arclength order, to a
``marker_index``), or per-marker ``geometry_msgs/msg/PointStamped`` / ``PoseStamped`` topics as
mocap_optitrack and vrpn clients publish (``points``: ``topic_map``, one topic per marker). Positions are
scaled by ``scale`` and moved by ``world_pose`` (x y z [m], rotation vector [rad]: the recording's frame
in the loop's world frame).

Time base (``time_base``), always on the loop's clock: ``cycle`` (default for dloctl recordings) serves
recorded cycle k at the loop's k-th cycle — the loop's time advancing is what moves to the next
frame, under ``clock=sim`` and ``clock=realtime`` alike, so a recording replays cycle for cycle; a
frame's stamp is the loop's time minus its recorded age. ``stamp`` (default for other bags) serves the
newest frame recorded at or before ``now_s + start_s`` since the first frame, stamped with its
recorded time. At the end of the data :meth:`read` raises :class:`dloctl.bag.reader.EndOfRecording`
(a HardwareError: the loop stops the arms and ends the trial, reason "end of recording"), never a
stale frame. Without ``source`` the frames are the simulated world's markers without noise (with
``robot=replay`` those are the recording's own), so the plugin is usable and checkable on its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path

import numpy as np

from dloctl.bag.reader import EndOfRecording, MarkerFrames, marker_frames
from dloctl.contracts import Frame, PluginContext
from dloctl.errors import ConfigError
from dloctl.rod.so3 import exp_so3
from dloctl.validation import spec

__all__ = ["ReplayPerception", "ReplayPerceptionConfig", "ReplayFormat", "TimeBase"]


class ReplayFormat(StrEnum):
    auto = "auto"
    dloctl = "dloctl"
    run = "run"
    mocap4r2 = "mocap4r2"
    points = "points"


class TimeBase(StrEnum):
    auto = "auto"  # cycle for dloctl recordings, stamp for other bags
    cycle = "cycle"
    stamp = "stamp"


@dataclass
class ReplayPerceptionConfig:
    source: str = ""  # a bag (rosbag2 directory, .mcap, .bag) or a run directory; "" = the simulated world's markers
    format: ReplayFormat = ReplayFormat.auto
    topic: str = ""  # mocap4r2: the Markers topic ("" = /markers)
    topic_map: list[str] = field(default_factory=list)  # points: one PointStamped/PoseStamped topic per marker
    # whole numbers; a list of floats because the registry's message for a bad element of a list[int]
    # names 'marker_ids[0]', not the key
    marker_ids: list[float] = spec([], ge=0, le=2**31 - 1, max_length=100, why="mocap4r2: marker_index (an integer) per marker, in arclength order")
    scale: float = spec(1.0, gt=0, le=1e3, why="recorded unit to m (0.001 for mm)")
    world_pose: list[float] = spec([0.0, 0.0, 0.0, 0.0, 0.0, 0.0], ge=-10.0, le=10.0, length=6,
                                   why="the recording's frame in the world: x y z [m], rotation vector [rad]")
    time_base: TimeBase = TimeBase.auto
    start_s: float = spec(0.0, ge=0, le=86400.0, unit="s", why="time base stamp: skip the recording's first seconds")
    # the markers the recorded trial read before its loop (its setup's initial_markers, x y z per marker [m],
    # world frame), served by the first read only: `dloctl replay` sets them for a recording whose t = 0
    # search ran before the loop (setup t0_before_loop), so the replayed search sees the same frame
    pre_loop_markers: list[float] = spec([], ge=-1e3, le=1e3, max_length=3000, why="x y z per marker [m], the frame before the loop")


class ReplayPerception:
    Config = ReplayPerceptionConfig

    def __init__(self, config: ReplayPerceptionConfig, context: PluginContext) -> None:
        if not config.source and context.world is None:
            raise ConfigError("perception=replay needs perception.params.source (a bag or a run directory)")
        if any(float(i) != int(i) for i in config.marker_ids):
            raise ConfigError(f"perception.params.marker_ids must be whole numbers (mocap marker_index values), got {list(config.marker_ids)!r}")
        self.config = config
        self.world = context.world
        self.n = len(context.marker_s)
        self.frames: MarkerFrames | None = None
        self.cycle = True
        self._idx = -1
        self._last_now = -np.inf
        self._period = 0.0
        pre = np.asarray(config.pre_loop_markers, dtype=float)
        if pre.size and pre.size != 3 * self.n:
            raise ConfigError(f"perception.params.pre_loop_markers has {pre.size} numbers; x y z for each of the {self.n} markers would be {3 * self.n}")
        self._pre_loop: np.ndarray | None = pre.reshape(self.n, 3) if pre.size else None

    def open(self) -> None:
        """Read the recording (raises BagReadError, a ConfigError, naming the file or topic)."""
        c = self.config
        if not c.source:
            return
        frames = marker_frames(Path(c.source), self.n, str(c.format), c.topic, list(c.topic_map), [int(i) for i in c.marker_ids], c.scale)
        w = np.asarray(c.world_pose, dtype=float)
        if np.any(w):
            frames.markers = frames.markers @ exp_so3(w[3:]).T + w[:3]
        self.frames = frames
        ours = frames.seq is not None
        self.cycle = c.time_base == TimeBase.cycle or (c.time_base == TimeBase.auto and ours)
        dt = np.diff(frames.times_s)
        self._period = float(np.median(dt)) if dt.size else 0.0

    def read(self, now_s: float) -> Frame:
        if self._pre_loop is not None:  # the recorded trial's frame before its loop, once
            pre, self._pre_loop = self._pre_loop, None
            return Frame(now_s, pre, 0)
        f = self.frames
        if f is None:  # no source: the world's markers, noise-free
            return Frame(now_s, np.asarray(self.world.markers(), dtype=float).copy(), int(round(now_s * 1e6)) + 1)
        if self.cycle:
            if now_s > self._last_now:
                self._idx += 1
                self._last_now = now_s
            k = self._idx
            if k >= len(f.markers):
                raise EndOfRecording(f"end of recording {self.config.source}: its {len(f.markers)} cycles have been replayed")
            seq = int(f.seq[k]) if f.seq is not None else k + 1
            age = float(f.age_s[k]) if f.age_s is not None else 0.0
            return Frame(now_s - age, f.markers[k].copy(), seq)
        t = now_s + self.config.start_s
        if t > f.times_s[-1] + self._period + 1e-9:
            raise EndOfRecording(f"end of recording {self.config.source} at {f.times_s[-1]:.3f} s")
        k = int(np.searchsorted(f.times_s, t + 1e-9, side="right")) - 1
        if k < 0:
            return Frame(now_s, np.full((self.n, 3), np.nan), 0)
        return Frame(float(f.times_s[k]) - self.config.start_s, f.markers[k].copy(), k + 1)

    def close(self) -> None:
        self.frames = None
