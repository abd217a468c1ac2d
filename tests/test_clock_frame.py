"""``clock=frame``: a cycle starts when the perception's next frame arrives (dloctl.loop.progress).

The clock alone on a fake wall clock (never sooner than dt_s after the previous start, at the latest at
the deadline, overruns counted); the refusal of a perception that does not signal its frames before
anything connects; a trial paced on a fake perception's frames; and the real path on loopback: the
Motive emulator streaming over NatNet to the ``optitrack`` plugin's receiver thread, cycles paced by
:meth:`OptiTrackPerception.wait_frame` — each cycle reads a new frame, a frame waits far less than a frame
period for its cycle, and when the stream stops the cycles go on at the deadline on the old frame, which
goes stale (NaN once ``stale_timeout_s`` has passed: the loop holds, then the supervisor's stale stop).

Real time: the loopback test runs ~1.5 s (with a control paced on its own clock)."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from test_hardware_setup import LOG, POINTS, Bot, Cam, _cfg
from test_natnet_client import wait_for
from test_optitrack_perception import build, cable

from dloctl import registry
from dloctl.contracts import Frame, FrameWaiting
from dloctl.errors import ConfigError
from dloctl.loop.progress import DEADLINE_PERIODS, LoopClock
from dloctl.loop.runner import build_trial
from dloctl.natnet.server import MotiveEmulator
from dloctl.warmup import warm_up

pytestmark = pytest.mark.xdist_group("realtime")  # the loopback test is real time: one worker


class FakeWall:
    """A wall clock [s] that sleeping and waiting for a frame advance; frames arrive at ``arrivals``."""

    def __init__(self, arrivals: list[float]) -> None:
        self.t = 0.0
        self.arrivals = sorted(arrivals)
        self.consumed = 0.0  # arrival time of the newest frame read so far (-inf: none)

    def sleep(self, d: float) -> None:
        self.t += max(0.0, d)

    def wait_frame(self, timeout_s: float) -> bool:
        new = [a for a in self.arrivals if a > self.consumed]
        if new and new[0] <= self.t:
            self.consumed = new[0]
            return True
        if new and new[0] <= self.t + max(0.0, timeout_s):
            self.t = self.consumed = new[0]
            return True
        self.t += max(0.0, timeout_s)
        return False


def _clock(wall: FakeWall, dt: float = 0.01) -> LoopClock:
    return LoopClock(False, dt, 0.0, wall=lambda: wall.t, sleep=wall.sleep, frame_wait=wall.wait_frame)


def test_frame_clock_starts_on_frames_never_sooner_than_dt_and_at_the_latest_at_the_deadline() -> None:
    # frames at 0.012 (after dt: start there), 0.015 (before the earliest start 0.022: start at 0.022),
    # then none until 0.2: the deadline 2 dt after 0.022 starts a cycle at 0.042 on the old frame
    wall = FakeWall([0.012, 0.015, 0.2])
    clock = _clock(wall)
    assert clock.kind == "frame" and clock.paced
    assert clock.wait() == 0.0  # cycle 0 (set-up tail): reported apart
    wall.t += 0.001  # cycle 1 computes 1 ms
    assert clock.wait() == pytest.approx(0.012) and not clock.last_deadline  # started on the frame at 0.012
    wall.t += 0.001
    assert clock.wait() == pytest.approx(0.01) and wall.t == pytest.approx(0.022)  # not sooner than dt_s
    wall.t += 0.001
    assert clock.wait() == pytest.approx(DEADLINE_PERIODS * 0.01)  # no frame: the deadline
    assert clock.last_deadline and clock.deadline_misses == 1 and clock.overruns == 0
    wall.t += 0.015  # a cycle longer than dt_s: an overrun, no sleep
    clock.wait()
    assert clock.overruns == 1 and clock.last_overrun
    assert wall.t == pytest.approx(0.042 + 0.02)  # it still waited for a frame until its deadline


def test_frame_clock_jitter_is_measured_from_the_median_period() -> None:
    wall = FakeWall([0.0085 * k for k in range(1, 12)] + [0.0085 * 12 + 0.002])
    clock = _clock(wall, dt=0.008)
    clock.wait()
    for _ in range(12):
        clock.wait()
    std, dev = clock.jitter_ms()
    assert np.median(clock.periods) == pytest.approx(0.0085)
    assert dev == pytest.approx(2.0)  # the late frame, not the 0.5 ms between dt_s and the stream's period
    assert std > 0


def _fakes(monkeypatch: pytest.MonkeyPatch, cam: type) -> None:
    """The robot ``bot`` and the perception ``cam`` are test_hardware_setup's fakes (``cam``: given)."""
    real = registry.load_class
    monkeypatch.setattr(registry, "load_class", lambda group, name: {"bot": Bot, "cam": cam}.get(name) or real(group, name))
    LOG.clear()


def test_clock_frame_is_refused_for_a_perception_that_does_not_signal_frames(monkeypatch: pytest.MonkeyPatch) -> None:
    _fakes(monkeypatch, Cam)
    assert not isinstance(Cam.__new__(Cam), FrameWaiting)
    rc = _cfg("task.target=points", POINTS, "clock=frame")
    with pytest.raises(ConfigError, match=r"clock=frame needs a perception that signals its frames.*perception=cam.*clock=realtime"):
        build_trial(rc, [])
    assert LOG == []  # never opened, never commanded


@dataclass
class TickCamConfig:
    period_s: float = 0.012  # a frame every 12 ms, on a thread (dt_s 10 ms: the frames pace the loop)


class TickCam(Cam):
    """Cam whose frames come from a thread every ``period_s``; a :class:`FrameWaiting`."""

    Config = TickCamConfig

    def __init__(self, config: TickCamConfig, context: Any) -> None:
        super().__init__(config, context)
        self.period_s = config.period_s
        self.cond = threading.Condition()
        self.read_seq = 0
        self.stop_event = threading.Event()
        self.thread = threading.Thread(target=self._tick, daemon=True)

    def _tick(self) -> None:
        while not self.stop_event.wait(self.period_s):
            with self.cond:
                self.seq += 1
                self.cond.notify_all()

    def open(self) -> None:
        super().open()
        self.thread.start()

    def read(self, now_s: float) -> Frame:
        with self.cond:
            self.read_seq = self.seq
            return Frame(now_s, np.tile(np.array([0.1, 0.0, 0.0]), (self.n_c, 1)), self.seq)

    def wait_frame(self, timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.seq != self.read_seq, timeout=max(0.0, timeout_s))

    def close(self) -> None:
        self.stop_event.set()


def test_a_trial_under_clock_frame_runs_a_cycle_per_frame(monkeypatch: pytest.MonkeyPatch) -> None:
    _fakes(monkeypatch, TickCam)
    rc = _cfg("task.target=points", POINTS, "task.max_iterations=25", "clock=frame")
    rows: list[Any] = []

    class Rows:
        def on_start(self, info: dict[str, Any]) -> None: ...
        def on_iteration(self, rec: Any) -> None:
            rows.append(rec)
        def on_end(self, summary: Any) -> None: ...

    # as `dloctl run` does before a real-time trial opens its devices (dloctl.services): on a fresh clone the
    # numba kernels compile here, not in cycle 0, where the frames would go stale meanwhile
    warm_up(rc, say=lambda line: None)
    trial = build_trial(rc, [Rows()])  # type: ignore[list-item]
    summary = trial.run()
    assert summary.clock == "frame", summary
    assert len(rows) == 25, (summary.status, summary.reason)
    periods = [r.period_s for r in rows[1:-1]]
    dt = rc.controller.dt_s
    # never sooner than dt_s; a cycle that did not overrun started on a frame (~12 ms here) or at its
    # deadline (2 dt_s); on a loaded machine the frames' thread and the cycles both run late, so the
    # periods are bounded by the clock's contract, not by the nominal 12 ms
    assert min(periods) >= dt - 1e-4, periods
    on_time = [r.period_s for r in rows[1:-1] if not r.overrun]
    assert on_time and max(on_time) <= 2 * dt + 5e-3, periods
    assert np.median(periods) > dt + 1e-3, periods  # paced by the 12 ms frames, not by dt_s's 10 ms
    seqs = [r.frame_seq for r in rows[1:]]
    assert len(set(seqs)) >= 0.75 * len(seqs), seqs  # most cycles on a new frame (a loaded machine may skip some)
    assert {dt for e, dt in LOG if e == "command"} == {rc.controller.dt_s}  # the supervisor's period, unchanged


def _cycles(p: Any, clock: LoopClock, n: int) -> tuple[list[int], list[float], list[bool]]:
    """``n`` cycles of 1 ms of work on ``clock`` reading ``p``: each cycle's frame seq, how long its frame
    had been stored when the cycle read it [s], and whether the cycle after it started on a frame."""
    clock.wait()  # cycle 0
    seqs, waits, on_time = [], [], []
    for _ in range(n):
        t_start = time.perf_counter()
        f = p.read(0.0)
        latest = p._latest
        assert latest is not None
        waits.append(t_start - (latest.received_s + p.processing_s[-1]))
        seqs.append(f.seq)
        time.sleep(0.001)  # the cycle's work
        clock.wait()
        on_time.append(not clock.last_deadline)
    return seqs, waits, on_time


@pytest.mark.slow
def test_optitrack_paces_cycles_on_frames_and_the_deadline_when_the_stream_stops() -> None:
    rate_hz = 120.0
    frame_period = 1.0 / rate_hz
    # at most the frame period (docs/clock.md); 0.7: frames the emulator sends in a burst to catch up (its
    # thread is late on a loaded machine) wait little for dt_s, and the deadline (1.4 periods) is past jitter
    dt = 0.7 * frame_period
    with MotiveEmulator(lambda: cable(), rate_hz=rate_hz) as emu:
        p = build(emu, stale_timeout_s=0.1)
        p.open()
        try:
            assert isinstance(p, FrameWaiting)
            clock = LoopClock(False, dt, time.perf_counter(), frame_wait=p.wait_frame)
            seqs, waits, on_time = _cycles(p, clock, 60)  # 0.5 s of frames
            # every cycle that started on a frame read a new one; on a loaded machine (the emulator's thread
            # is this process's too) a frame may come after the deadline: that cycle re-reads the old one
            fresh = [b != a for a, b, ok in zip(seqs, seqs[1:], on_time, strict=False) if ok]
            assert all(fresh) and clock.deadline_misses <= 6, (seqs, on_time)
            framed = [w for w, ok in zip(waits[1:], on_time, strict=False) if ok]
            # a wake-up, not a wait for the next cycle: below the frame period (p90: on 2 loaded cores
            # the emulator's thread is sometimes late and its next frame early, then it waits for dt_s)
            assert float(np.median(framed)) < 0.25 * frame_period and float(np.percentile(framed, 90)) < frame_period, framed
            emu.paused.set()  # the stream stops
            while p.wait_frame(0.05):  # a frame already on its way: read, until none comes for 50 ms
                p.read(0.0)
            misses = clock.deadline_misses
            last = p.read(0.0)
            t0 = time.perf_counter()
            for _ in range(10):
                clock.wait()
                f = p.read(0.0)
            elapsed = time.perf_counter() - t0
            assert clock.deadline_misses - misses >= 9  # the cycles ran at the deadline...
            assert elapsed >= 9 * DEADLINE_PERIODS * dt - 0.002, elapsed
            assert f.seq == last.seq  # ...on the old frame, now stale: NaN after stale_timeout_s (0.1 s < 10 deadlines)
            assert not f.complete and 10 * DEADLINE_PERIODS * dt > 0.1
            emu.paused.clear()
            wait_for(lambda: p.wait_frame(0.1))  # frames again: the next cycle starts on one
            assert p.read(0.0).seq > last.seq
        finally:
            p.close()


class _World:
    """A fixed simulated object: what the ``sim`` perception reads."""

    marker_s = np.array([0.1, 0.2])

    def markers(self) -> np.ndarray:
        return np.zeros((2, 3))


def test_sim_perception_waits_for_its_next_frame_on_the_wall_clock() -> None:
    from dloctl_plugins.perception.sim import SimPerception, SimPerceptionConfig

    from dloctl.contracts import PluginContext

    ctx = PluginContext(model=None, marker_s=_World.marker_s, arms=2, rng=np.random.default_rng(0), world=_World())  # type: ignore[arg-type]
    cam = SimPerception(SimPerceptionConfig(rate_hz=50.0, freeze_after_s=0.1), ctx)
    assert isinstance(cam, FrameWaiting)
    t0 = time.perf_counter()
    first = cam.read(0.0)
    assert not cam.wait_frame(0.0)  # the next frame is due 20 ms later (50 Hz)
    assert cam.wait_frame(1.0)
    waited = time.perf_counter() - t0
    assert waited >= 0.02 - 1e-3  # not before it was due (its loop time: the last read's + the wall time since)
    assert cam.read(waited).seq == first.seq + 1
    last = cam.read(0.15)  # past freeze_after_s: no frame will come
    assert not cam.wait_frame(0.05) and cam.read(0.2).seq == last.seq
