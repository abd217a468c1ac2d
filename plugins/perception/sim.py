"""Perception plugin ``sim``: markers read off the simulated object (``robot.world``).

Gaussian noise (default σ = 0.2 mm per axis, the paper's OptiTrack-class accuracy), optional dropout
(a marker missing from a frame is a NaN row), latency (frames arrive ``latency_s`` after they were
observed) and a frame rate (between frames the previous frame is returned with the same ``seq``).

Under ``clock=frame`` (a wall clock) :meth:`wait_frame` sleeps until the next frame is due on the loop's
clock, estimated from the last read (the loop's time then, advancing with the wall clock since), and
captures it there (:class:`dloctl.contracts.FrameWaiting`).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from dloctl.contracts import Frame, PluginContext
from dloctl.errors import ConfigError, PluginError
from dloctl.validation import spec

__all__ = ["SimPerception", "SimPerceptionConfig"]


@dataclass
class SimPerceptionConfig:
    noise_std_m: float = spec(0.0002, ge=0, le=0.05, unit="m", why="marker noise standard deviation")
    dropout_probability: float = spec(0.0, ge=0, lt=1.0)
    latency_s: float = spec(0.0, ge=0, le=10.0, unit="s")
    rate_hz: float = spec(0.0, ge=0, le=1e6, unit="Hz", why="0: a new frame every read")  # 0: a new frame every read
    # >= 0: stop delivering frames after this time (tests stale-data safety)
    freeze_after_s: float = spec(-1.0, ge=-1.0, le=1e6, unit="s", why="negative: never")


class SimPerception:
    Config = SimPerceptionConfig

    def __init__(self, config: SimPerceptionConfig, context: PluginContext) -> None:
        if context.world is None or not hasattr(context.world, "markers"):
            raise PluginError(
                "perception 'sim' needs a robot that simulates the object (robot=sim_rod); "
                "on hardware choose a real perception plugin"
            )
        if config.noise_std_m < 0 or not (0.0 <= config.dropout_probability < 1.0):
            raise ConfigError(
                "perception sim: noise_std_m must be >= 0 and dropout_probability in [0, 1), got "
                f"{config.noise_std_m!r}, {config.dropout_probability!r}"
            )
        if config.latency_s < 0 or config.rate_hz < 0:
            raise ConfigError(f"perception sim: latency_s and rate_hz must be >= 0, got {config.latency_s!r}, {config.rate_hz!r}")
        self.config = config
        self.world = context.world
        self.rng = context.rng
        self._queue: deque[tuple[float, np.ndarray]] = deque()
        self._last: Frame | None = None
        self._seq = 0
        self._last_capture = -np.inf
        self._read_at: tuple[float, float] | None = None  # (loop time [s], perf_counter [s]) of the last read

    def _capture(self, now_s: float) -> None:
        c = self.config
        if c.freeze_after_s >= 0 and now_s > c.freeze_after_s:
            return
        if c.rate_hz > 0 and now_s - self._last_capture < 1.0 / c.rate_hz - 1e-12:
            return
        self._last_capture = now_s
        pts = self.world.markers() + self.rng.normal(0.0, c.noise_std_m, size=(len(self.world.marker_s), 3))
        if c.dropout_probability > 0:
            lost = self.rng.random(pts.shape[0]) < c.dropout_probability
            pts[lost] = np.nan
        self._queue.append((now_s, pts))

    def _due(self, now_s: float) -> float:
        """Loop time [s] at which a frame can next be delivered: the oldest queued one's arrival, else the
        next capture (inf once frozen)."""
        c = self.config
        if self._queue:
            return self._queue[0][0] + c.latency_s
        if c.freeze_after_s >= 0 and now_s > c.freeze_after_s:
            return math.inf
        return self._last_capture + 1.0 / c.rate_hz if c.rate_hz > 0 else now_s

    def wait_frame(self, timeout_s: float) -> bool:
        """Sleep until a frame newer than the last read's can be delivered (True), or ``timeout_s`` [s] of
        wall time (False). The loop's time is the last read's plus the wall time since (a wall clock)."""
        end = time.perf_counter() + max(0.0, float(timeout_s))
        while self._read_at is not None:
            now_s = self._read_at[0] + time.perf_counter() - self._read_at[1]
            self._capture(now_s)
            if self._queue and self._queue[0][0] + self.config.latency_s <= now_s + 1e-12:
                return True
            left = end - time.perf_counter()
            if left <= 0:
                return False
            time.sleep(min(left, max(self._due(now_s) - now_s, 1e-4)))
        return True  # nothing read yet: the first read has a frame to give

    def read(self, now_s: float) -> Frame:
        self._read_at = (now_s, time.perf_counter())
        self._capture(now_s)
        newest = None
        while self._queue and self._queue[0][0] + self.config.latency_s <= now_s + 1e-12:
            newest = self._queue.popleft()
        if newest is not None:
            self._seq += 1
            self._last = Frame(newest[0], newest[1], self._seq)
        if self._last is None:
            return Frame(now_s, np.full((len(self.world.marker_s), 3), np.nan), 0)
        return self._last

    def open(self) -> None:
        """Nothing to connect: the simulated object lives in the robot plugin."""

    def close(self) -> None:
        self._queue.clear()
