"""The live viewer, a sink of the loop: a Foxglove WebSocket server fed by a publisher thread.

The loop's thread only decides whether a cycle is due for display (at most ``rate_hz`` per wall second)
and, if it is, appends a reference to its record to a short deque (no lock, no wake-up: the publisher
polls it every few milliseconds, as the bag's writer thread does; a ``queue.Queue`` put that wakes a
waiting thread cost the loop's thread up to milliseconds here, through the GIL hand-over). A full deque
(the publisher still busy with earlier cycles) drops the cycle and counts it. Building and encoding the
messages and handing them to the server happen in the publisher thread (~0.1 ms of the interpreter per
streamed cycle, which the loop's thread shares through the GIL); the server (foxglove-sdk, Rust) sends
them from its own threads and keeps a bounded backlog per client, dropping a slow client's oldest
messages, so a client that connects, disconnects or stalls never blocks the loop.

View only: the server advertises no capability (no parameters, services, client publishing, connection
graph or playback control) and has no listener that could act on a client's message; what a client
sends is answered by the SDK with an error status and goes no further.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import sys
import threading
import time
from importlib import resources
from pathlib import Path
from typing import Any

import orjson

from dloctl.errors import ConfigError
from dloctl.loop.records import IterationRecord, RunSetup, TrialSummary, _clean
from dloctl.loop.rundir import atomic_write_json

__all__ = ["FoxgloveSink", "sink_for_run", "TOPICS", "layout_path", "SUBPROTOCOL"]

TOPIC_PREFIX = "/dloctl"
TOPICS = {
    "scene": "/dloctl/scene",  # foxglove.SceneUpdate (protobuf)
    "tf": "/dloctl/tf",  # foxglove.FrameTransforms (protobuf)
    "errors": "/dloctl/errors",  # JSON
    "stability": "/dloctl/stability",  # JSON
    "jacobian": "/dloctl/jacobian",  # JSON
    "stream": "/dloctl/stream",  # JSON: this sink's own counters, one message per streamed cycle
}
SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30's server speaks (foxglove.websocket.v1 under its new name)
_END = object()
_QUEUE_S = 0.5  # the publisher's backlog, in seconds of display at rate_hz (at least 4 cycles): a stall of
# the publisher thread (the GIL taken by the loop's thread on a loaded machine) up to this long loses nothing
_POLL_S = 0.005  # how often the idle publisher looks at the deque [s] (at most this much added delay)
_COST_BINS_US = 1000  # histogram of the loop thread's cost per call, 1 µs bins, plus one overflow bin

_NUMBER = {"type": ["number", "null"]}
_COUNTS = {"iteration": {"type": "integer"}, "time_s": _NUMBER}
SCHEMAS: dict[str, dict[str, Any]] = {
    "errors": {"title": "dloctl.Errors", "description": "control-point errors [mm] of one cycle", "type": "object", "properties": {
        **_COUNTS, "mean_mm": _NUMBER, "max_mm": _NUMBER, "tolerance_mm": _NUMBER, "errors_mm": {"type": "array", "items": _NUMBER}}},
    "stability": {"title": "dloctl.Stability", "description": "stability monitor and supervisor of one cycle", "type": "object",
                  "properties": {**_COUNTS, "sigma_min": _NUMBER, "sigma_threshold": _NUMBER, "fold_margin": _NUMBER,
                                 "fold_guarded": {"type": "boolean"}, "fold_barrier": {"type": "boolean"}, "cosine": _NUMBER,
                                 "speed_scale": _NUMBER, "gain": _NUMBER, "held": {"type": "boolean"}, "hold_reason": {"type": "string"},
                                 "supervisor": {"type": "string"}, "event": {"type": "string"}}},
    "jacobian": {"title": "dloctl.JacobianStatus", "description": "an observing Jacobian's status (the adaptive one's prediction errors)",
                 "type": "object", "properties": {**_COUNTS, "model_error": _NUMBER, "corrected_error": _NUMBER, "weight": _NUMBER,
                                                  "trust": _NUMBER, "probing": {"type": "boolean"}, "updates": _NUMBER, "resets": _NUMBER}},
    "stream": {"title": "dloctl.Stream", "description": "the viewer's own counters", "type": "object", "properties": {
        **_COUNTS, "seq": {"type": "integer"}, "cycles": {"type": "integer"}, "skipped": {"type": "integer"},
        "dropped": {"type": "integer"}, "handoff_unix_ns": {"type": "integer"}, "publish_delay_ms": _NUMBER}},
}


def layout_path() -> Path:
    """The Foxglove layout shipped with dloctl (3D panel and plots of these channels)."""
    return Path(str(resources.files("dloctl.viz").joinpath("dloctl_layout.json")))


class FoxgloveSink:
    """Streams the run to Foxglove while it runs (``viz=foxglove``). The server starts when this is
    built (a port in use is a :class:`ConfigError` then, before anything moves) and stops at
    :meth:`on_end` or :meth:`close` (idempotent; whichever comes first), which also write
    ``run_dir/viz.json`` with the counts: ``cycles`` seen, ``streamed``, ``skipped`` (not due at the
    display rate), ``dropped`` (due, but the publisher was still busy), ``failed`` (building or
    sending raised), and the loop thread's cost per call. ``cycles == streamed + skipped + dropped +
    failed`` once closed."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, rate_hz: float = 30.0, run_dir: Path | None = None,
                 queue_size: int | None = None, name: str = "dloctl") -> None:
        import foxglove
        from foxglove.channels import FrameTransformsChannel, SceneUpdateChannel

        self.host, self.rate_hz, self.run_dir = host, float(rate_hz), run_dir
        self.period_ns = max(1, int(round(1e9 / self.rate_hz)))
        self.cycles = self.skipped = self.dropped = 0  # written by the loop's thread only
        self.streamed = self.failed = 0  # written by the publisher thread only
        self.first_error = ""
        self.setup: RunSetup | None = None  # the trial's, once the publisher has taken it from the queue
        self._due = 0
        self._cost_hist = [0] * (_COST_BINS_US + 1)
        self._cost_total_ns = self._cost_max_ns = 0
        self._publish_total_ns = self._publish_max_ns = 0
        self._queue: collections.deque[Any] = collections.deque()
        self._queue_size = int(queue_size) if queue_size is not None else max(4, int(_QUEUE_S * self.rate_hz))
        self._poll_s = min(_POLL_S, 0.25 / self.rate_hz)
        self._closed = self._end_queued = False
        self._ended_status = ""
        self._printed = False
        self._started = False
        self._offset_ns = time.time_ns() - time.perf_counter_ns()  # perf_counter_ns -> Unix time [ns]
        logging.getLogger("foxglove").setLevel(logging.WARNING)  # not a line per client connecting in the run's log
        self._context = foxglove.Context()  # not the SDK's global context: nothing else logs to this server
        try:
            self.server = foxglove.start_server(name=name, host=host, port=int(port), capabilities=[], supported_encodings=[],
                                                services=[], context=self._context)
        except Exception as err:  # noqa: BLE001  # the SDK raises RuntimeError (or OSError) naming the cause
            raise ConfigError(f"viz: cannot listen on {host}:{port}: {' '.join(str(err).split())} "
                              "(choose another viz.port, 0 picks a free one, or another viz.host)") from None
        self.port = int(self.server.port)
        self.scene = SceneUpdateChannel(TOPICS["scene"], context=self._context)
        self.tf = FrameTransformsChannel(TOPICS["tf"], context=self._context)
        self.json = {key: foxglove.Channel(TOPICS[key], schema=SCHEMAS[key], message_encoding="json", context=self._context)
                     for key in ("errors", "stability", "jacobian", "stream")}
        self._thread = threading.Thread(target=self._publish_loop, name="dloctl-viz", daemon=True)
        self._thread.start()

    @property
    def viewer_address(self) -> str:
        """``ws://host:port``: what to open in Foxglove (Open connection > Foxglove WebSocket)."""
        host = f"[{self.host}]" if ":" in self.host and not self.host.startswith("[") else self.host
        return f"ws://{host}:{self.port}"

    # ---------------------------------------------------------------- the loop's side
    def on_start(self, setup: RunSetup) -> None:
        """The trial's setup: queued for the publisher (the target and goal shape of every scene)."""
        self._started = True
        self._queue.append(("start", setup))

    def on_iteration(self, record: IterationRecord) -> None:
        t = time.perf_counter_ns()
        self.cycles += 1
        if t < self._due:
            self.skipped += 1
        else:
            self._due = self._due + self.period_ns if self._due + self.period_ns > t else t + self.period_ns
            if len(self._queue) < self._queue_size:
                self._queue.append((t, record))  # the record is the loop's fresh object: not changed after this
            else:
                self.dropped += 1
        cost = time.perf_counter_ns() - t
        self._cost_total_ns += cost
        self._cost_max_ns = max(self._cost_max_ns, cost)
        self._cost_hist[min(cost // 1000, _COST_BINS_US)] += 1

    def on_end(self, summary: TrialSummary) -> None:
        self._ended_status = summary.status
        self._stop()

    def close(self) -> None:
        """Stop the server (if :meth:`on_end` has not) and print the counts once; never raises."""
        with contextlib.suppress(Exception):
            self._stop()
        if self._started and not self._printed:
            self._printed = True
            print(self.summary_line(), file=sys.stdout, flush=True)

    # ---------------------------------------------------------------- counts
    def cost_us(self) -> dict[str, float]:
        """The loop thread's time in :meth:`on_iteration` per call [µs]: mean, median, p99, max."""
        n = sum(self._cost_hist)
        if n == 0:
            return {"calls": 0, "mean": math.nan, "p50": math.nan, "p99": math.nan, "max": math.nan}

        def quantile(q: float) -> float:
            need, acc = q * n, 0
            for i, c in enumerate(self._cost_hist):
                acc += c
                if acc >= need:
                    return float(i + 1)  # the bin's upper edge: an upper bound
            return math.inf
        return {"calls": n, "mean": self._cost_total_ns / n / 1e3, "p50": quantile(0.5), "p99": quantile(0.99),
                "max": self._cost_max_ns / 1e3}

    def counts(self) -> dict[str, Any]:
        """viz.json's content."""
        n = self.streamed + self.failed
        return {
            "viewer": self.viewer_address, "host": self.host, "port": self.port, "rate_hz": self.rate_hz, "subprotocol": SUBPROTOCOL,
            "topics": dict(TOPICS), "layout": str(layout_path()),
            "cycles": self.cycles, "streamed": self.streamed, "skipped": self.skipped, "dropped": self.dropped, "failed": self.failed,
            "first_error": self.first_error,
            "note": "skipped: not due at the display rate (rate_hz); dropped: due but the publisher was still busy with earlier "
                    "cycles; a slow client's messages are dropped by the server's per-client backlog, not counted here "
                    "(/dloctl/stream's seq shows the gaps)",
            "loop_cost_us": self.cost_us(),
            "publish_ms": {"mean": self._publish_total_ns / n / 1e6 if n else math.nan, "max": self._publish_max_ns / 1e6},
        }

    def summary_line(self) -> str:
        lost = f"{self.dropped} dropped (the publisher fell behind)" if self.dropped else "none dropped"
        failed = f", {self.failed} failed ({self.first_error})" if self.failed else ""
        return (f"dloctl: viewer {self.viewer_address}: streamed {self.streamed} of {self.cycles} cycles at up to {self.rate_hz:g} Hz "
                f"({self.skipped} skipped by the display rate, {lost}{failed}); loop cost {self.cost_us()['mean']:.1f} µs per cycle"
                + (f" -> {self.run_dir / 'viz.json'}" if self.run_dir is not None else ""))

    # ---------------------------------------------------------------- the publisher thread
    def _stop(self) -> None:
        """Publish what is queued, stop the server, write viz.json. Each step once: an interrupt in the
        middle (a second Ctrl-C) leaves the rest to the next call (services calls :meth:`close`)."""
        if self._closed:
            return
        if not self._end_queued:
            self._queue.append(_END)  # after what was queued: that is published first
            self._end_queued = True
        self._thread.join(timeout=10.0)
        with contextlib.suppress(Exception):
            if self._ended_status:
                import foxglove

                self.server.publish_status(f"dloctl: the trial ended: {self._ended_status}", foxglove.StatusLevel.Info, id="dloctl-end")
        # give a connected client the last cycles before the connection closes (the server sends from its own threads)
        time.sleep(0.1 if self.streamed else 0.0)
        self.server.stop()
        self._closed = True
        if self.run_dir is not None and self._started:
            with contextlib.suppress(Exception):
                atomic_write_json(Path(self.run_dir) / "viz.json", _clean(self.counts()))

    def _publish_loop(self) -> None:
        while True:
            try:
                item = self._queue.popleft()
            except IndexError:
                time.sleep(self._poll_s)
                continue
            if item is _END:
                return
            if isinstance(item, tuple) and len(item) == 2 and item[0] == "start":
                self.setup = item[1]
                continue
            t_ns, rec = item
            t0 = time.perf_counter_ns()
            try:
                self._publish(rec, t_ns)
                self.streamed += 1
            except Exception as err:  # noqa: BLE001  # counted and named at the end; the run goes on
                self.failed += 1
                self.first_error = self.first_error or f"{type(err).__name__}: {err}"
            dt = time.perf_counter_ns() - t0
            self._publish_total_ns += dt
            self._publish_max_ns = max(self._publish_max_ns, dt)

    def _publish(self, rec: Any, t_ns: int) -> None:
        from dloctl.viz.scene import frame_transforms, json_number, numbers, scene_update

        stamp = t_ns + self._offset_ns  # the cycle's hand-over on the Unix clock: every channel's log time
        target = self.setup.target if self.setup is not None else []
        goal_shape = self.setup.target_shape if self.setup is not None else None
        if self.scene.has_sinks():
            self.scene.log(scene_update(rec, target, goal_shape, stamp), log_time=stamp)
            time.sleep(0)  # let the loop's thread have the GIL between messages
        if self.tf.has_sinks():
            self.tf.log(frame_transforms(rec, stamp), log_time=stamp)
        for key, msg in numbers(rec, self.setup).items():
            channel = self.json[key]
            if channel.has_sinks():
                channel.log(orjson.dumps(msg), log_time=stamp)
        stream = self.json["stream"]
        if stream.has_sinks():
            msg = {"iteration": int(rec.iteration), "time_s": json_number(rec.time_s), "seq": self.streamed + self.failed + 1,
                   "cycles": self.cycles, "skipped": self.skipped, "dropped": self.dropped, "handoff_unix_ns": stamp,
                   "publish_delay_ms": (time.perf_counter_ns() - t_ns) / 1e6}
            stream.log(orjson.dumps(msg), log_time=stamp)


def sink_for_run(viz: Any, run_dir: Path) -> FoxgloveSink | None:
    """The viewer a run's ``viz`` section asks for (``kind`` none: None). Starts the server and prints
    where to connect. Raises ConfigError if it cannot listen."""
    if str(viz.kind) != "foxglove":
        return None
    sink = FoxgloveSink(str(viz.host), int(viz.port), float(viz.rate_hz), run_dir)
    print(f"dloctl: viewer {sink.viewer_address} (Foxglove: Open connection > Foxglove WebSocket; layout {layout_path()}; "
          f"docs/foxglove.md)", flush=True)
    return sink
