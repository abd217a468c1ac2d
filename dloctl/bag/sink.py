"""The bag recorder, a sink of the loop: a bounded queue, a writer process (or thread).

The loop's thread only puts each record into the queue; converting and writing happen in a writer
process (``python -m dloctl.bag.proc``) fed by a thread that pickles batches to its stdin, or in a
thread (:mod:`dloctl.bag.writer`). Bag time is the wall clock at the start plus the loop's ``time_s``.
"""

from __future__ import annotations

import contextlib
import math
import pickle
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

from dloctl.bag.topics import cycle_messages, end_messages, setup_target, stamp_ns, start_messages
from dloctl.bag.writer import BagWriteError, BagWriter
from dloctl.loop.records import RunSetup, _clean

__all__ = ["BagSink", "Recorder", "sink_for_run"]

_END = object()
_BATCH = 64  # records per pickle sent to the writer process
_POLL_S = 0.01  # how often an idle writer thread looks at the queue [s]


class Recorder:
    """Turns the sink's items into bag messages and writes them (in the writer thread or process):
    ``("start", setup)``, each record (an IterationRecord or its row), ``("end", summary or None)``.
    Flushes every ``flush_period_s`` of wall time (:meth:`BagWriter.flush`)."""

    def __init__(self, path: Path, storage: str, config_yaml: str, epoch_ns: int, shapes_period_s: float, flush_period_s: float) -> None:
        self.writer = BagWriter(path, storage)
        self.config_yaml, self.epoch_ns = config_yaml, epoch_ns
        self.shapes_period_s, self.flush_period_s = shapes_period_s, flush_period_s
        self.target: list[list[float]] = []
        self._next_shapes = -math.inf
        self._last_ns = epoch_ns
        self._last_flush = time.monotonic()

    def open(self) -> Recorder:
        self.writer.open()
        return self

    def handle(self, item: Any) -> None:
        if isinstance(item, tuple) and item[0] == "start":
            self.target = setup_target(item[1])
            self.writer.write_all(start_messages(self.config_yaml, item[1], self.epoch_ns), self.epoch_ns)
        elif isinstance(item, tuple) and item[0] == "end":
            if item[1] is not None:
                self.writer.write_all(end_messages(item[1]), self._last_ns)
        else:
            t_raw = item.get("time_s") if isinstance(item, dict) else item.time_s
            t = float(t_raw) if t_raw is not None and math.isfinite(t_raw) else 0.0
            shapes = t >= self._next_shapes
            if shapes:
                self._next_shapes = t + self.shapes_period_s
            ns = self._last_ns = stamp_ns(self.epoch_ns, t)
            self.writer.write_all(cycle_messages(item, ns, self.target, shapes), ns)
        now = time.monotonic()
        if now - self._last_flush >= self.flush_period_s:
            self.writer.flush()
            self._last_flush = now

    def close(self, dropped: int = 0) -> None:
        self.writer.custom["dloctl.bag_records_dropped"] = str(dropped)
        self.writer.close()


class BagSink:
    """A sink of the loop that records the run as a bag while it runs.

    The loop's thread only puts each record into a bounded queue (``put_nowait``): a full queue drops the
    record and counts it (:attr:`dropped`, also in the bag's ``/dloctl/summary`` as
    ``bag_records_dropped``); the loop never waits. With ``process=True`` (what a run uses) a feeder
    thread pickles the records in batches to a writer process (``python -m dloctl.bag.proc``, its own
    session), which converts and writes them: the loop's process does almost no work for the bag and
    shares no lock with it, and a loop process that dies (even by SIGKILL) leaves the writer to finish
    and close the bag. With ``process=False`` a thread of this process writes (tests, benchmarks).
    :meth:`on_end` (or :meth:`close`, idempotent) drains the queue and closes the bag, so everything
    queued before a fault is written. A failed write raises on the next call (the loop then detaches this
    sink with a warning; the run goes on).
    """

    def __init__(self, path: Path, storage: str = "mcap", config_yaml: str = "", queue_size: int = 10000,
                 shapes_period_s: float = 1 / 30, flush_period_s: float = 0.5, process: bool = False) -> None:
        self.path = Path(path)
        self.storage = storage
        self.config_yaml = config_yaml
        self.queue: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self.shapes_period_s, self.flush_period_s = shapes_period_s, flush_period_s
        self.process = process
        self.dropped = 0
        self.epoch_ns = 0
        self.recorder = Recorder(self.path, storage, config_yaml, 0, shapes_period_s, flush_period_s)
        self.writer = self.recorder.writer  # the thread mode's writer
        self._child: subprocess.Popen[bytes] | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._closed = False

    # ---------------------------------------------------------------- the loop's side
    def on_start(self, setup: RunSetup | Mapping[str, Any]) -> None:
        """Start recording: the writer (process or thread) opens the bag and writes the start messages.

        Decision (issue 25): the loop hands a ``RunSetup``; the bag records its on-disk form
        (``to_dict()``, setup.json's mapping), which is what the writer process is sent and what
        :mod:`dloctl.bag.topics` / :mod:`dloctl.bag.writer` take. Those two stay on mappings: the
        replay plugins import :mod:`dloctl.bag.reader`, which reaches the writer, and plugins may not
        import the loop (``lint-imports``); and ``/dloctl/setup`` is setup.json as written. So a
        setup.json mapping as read (a run exported, a test) is taken as it is: nothing here reads a field
        of it but the target (:func:`~dloctl.bag.topics.setup_target`). Raises BagWriteError."""
        doc = setup.to_dict() if isinstance(setup, RunSetup) else dict(setup)
        self.epoch_ns = self.recorder.epoch_ns = self.recorder._last_ns = time.time_ns()
        if self.process:
            if self.path.exists():
                raise BagWriteError(f"cannot create the bag {self.path}: it exists already, not overwriting")
            self._child = subprocess.Popen([sys.executable, "-m", "dloctl.bag.proc"], stdin=subprocess.PIPE,
                                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
            target = self._feed
        else:
            self.recorder.open()
            target = self._work
        self._thread = threading.Thread(target=target, name="dloctl-bag", daemon=True)
        self._thread.start()
        self.queue.put(("start", doc))

    def on_iteration(self, record: Any) -> None:
        if self._error is not None:
            raise BagWriteError(f"bag {self.path}: {self._error}")
        try:
            self.queue.put_nowait(record)
        except queue.Full:
            self.dropped += 1

    def on_end(self, summary: Any) -> None:
        data = summary if isinstance(summary, dict) else _clean(asdict(summary))
        self.close({**data, "bag_records_dropped": self.dropped})
        if self._error is not None:
            raise BagWriteError(f"bag {self.path}: {self._error}")

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Drain the queue, write ``summary`` (if given) and close the bag; idempotent, never raises."""
        if self._closed:
            return
        self._closed = True
        if self._thread is not None:
            with contextlib.suppress(Exception):
                self.queue.put(("end", summary))  # blocks until there is room: nothing queued is lost
                self.queue.put(_END)
            self._thread.join()
        if self._child is not None:
            err = b""
            with contextlib.suppress(Exception):  # (the feeder closed stdin: communicate() would flush it)
                err = self._child.stderr.read() if self._child.stderr is not None else b""
            self._child.wait()
            if self._child.returncode != 0 and self._error is None:
                text = err.decode("utf-8", "replace").strip().splitlines()
                self._error = BagWriteError(text[-1] if text else f"the bag writer exited with {self._child.returncode}")
        elif self._thread is not None:
            try:
                self.recorder.close(self.dropped)
            except BagWriteError as err:
                self._error = self._error or err
        if self.dropped:
            print(f"dloctl: warning: the bag {self.path} dropped {self.dropped} records (its queue was full)", file=sys.stderr)

    # ---------------------------------------------------------------- the writer thread (process=False)
    def _take(self) -> Any:
        """The next item, polling every ``_POLL_S``: a worker blocked in ``Queue.get`` would be woken (a
        thread switch) by every put of the loop's thread; polled, a put only appends."""
        while True:
            try:
                return self.queue.get_nowait()
            except queue.Empty:
                time.sleep(_POLL_S)

    def _work(self) -> None:
        while True:
            item = self._take()
            if item is _END:
                return
            if self._error is not None:
                continue  # keep draining so the loop's puts never block
            try:
                self.recorder.handle(item)
                time.sleep(0)  # hand the GIL to the loop's thread between cycles (it waits up to 5 ms otherwise)
            except Exception as err:  # noqa: BLE001  # reported to the loop's thread on its next call
                self._error = err

    # ---------------------------------------------------------------- the feeder thread (process=True)
    def _feed(self) -> None:
        child = self._child
        assert child is not None and child.stdin is not None
        pipe = child.stdin
        opening = ("open", str(self.path), self.storage, self.config_yaml, self.epoch_ns, self.shapes_period_s, self.flush_period_s)
        batch: list[Any] = [opening]
        done = False
        while not done:
            item = self._take()
            while True:
                if item is _END:
                    done = True
                    break
                batch.append(item if not isinstance(item, tuple) or item[0] != "end" else ("end", item[1], self.dropped))
                if len(batch) >= _BATCH:
                    break
                try:
                    item = self.queue.get_nowait()
                except queue.Empty:
                    break
            if self._error is None and batch:
                try:
                    data = pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL)
                    pipe.write(len(data).to_bytes(8, "little") + data)
                    pipe.flush()
                except (OSError, pickle.PicklingError) as err:
                    self._error = BagWriteError(f"the bag writer process is gone ({err})")
            batch = []
        with contextlib.suppress(OSError):
            pipe.close()  # end of data: the writer closes the bag


def _in_sweep() -> bool:
    """True inside a Hydra multirun job (a battery or sweep)."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode
    except ImportError:  # pragma: no cover - hydra is a dependency
        return False
    return bool(HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN)


def sink_for_run(record: str, clock_kind: str, run_dir: Path, config_yaml: str) -> BagSink | None:
    """The bag sink a run's ``record`` setting asks for (``auto``: ``mcap`` under ``clock=realtime``
    outside sweeps, else none), writing ``run_dir/rosbag`` (``rosbag.bag`` for rosbag1); None for none."""
    from dloctl.bag.writer import bag_path

    kind = str(record)
    if kind == "auto":
        kind = "mcap" if clock_kind in ("realtime", "frame") and not _in_sweep() else "none"
    if kind == "none":
        return None
    return BagSink(bag_path(run_dir, kind), kind, config_yaml, process=True)
