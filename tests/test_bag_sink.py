"""The bag recorder as a sink of the loop: a full queue is counted and never blocks, a failing writer is
reported to the loop, the ``record`` setting, and a run SIGKILLed mid-recording leaves a bag that opens."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from test_tui_support import recorded

from dloctl.bag import sink as sink_module
from dloctl.bag.reader import BagReadError, load_rows, scan_mcap
from dloctl.bag.sink import BagSink, sink_for_run
from dloctl.bag.writer import BagWriteError
from dloctl.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _rows() -> tuple[dict[str, Any], list[dict[str, Any]], dict[str, Any]]:
    setup, rows, summary = recorded()
    return setup, [{**r, "iteration": i} for i, r in enumerate(rows)], summary


def test_a_full_queue_drops_and_counts_records_and_never_blocks(tmp_path: Path) -> None:
    setup, rows, summary = _rows()
    sink = BagSink(tmp_path / "bag", "mcap", "seed: 0\n", queue_size=3)
    entered, release = threading.Event(), threading.Event()
    real = sink.writer.write_all

    def slow_write(messages: Any, ns: int) -> None:
        if not entered.is_set():
            entered.set()
            release.wait()  # the writer thread is stuck on the start messages (a slow disk)
        real(messages, ns)

    sink.writer.write_all = slow_write  # type: ignore[method-assign]
    sink.on_start(setup)
    assert entered.wait(60)
    for row in rows[:20]:
        sink.on_iteration(row)  # returns at once: the queue holds 3, the other 17 are dropped
    assert sink.dropped == 17
    release.set()
    sink.on_end(summary)
    rec = load_rows(tmp_path / "bag")
    assert rec.rows == rows[:3]  # everything queued was written before the bag closed
    assert rec.summary is not None and rec.summary["bag_records_dropped"] == 17 and rec.summary["status"] == summary["status"]


def test_a_failing_writer_is_reported_to_the_loop(tmp_path: Path) -> None:
    setup, rows, summary = _rows()
    sink = BagSink(tmp_path / "bag", "mcap")
    sink.on_start(setup)

    def broken(messages: Any, ns: int) -> None:
        raise OSError(28, "No space left on device")

    sink.writer.write_all = broken  # type: ignore[method-assign]
    sink.on_iteration(rows[0])
    with pytest.raises(BagWriteError, match=r"bag .*bag: .*No space left on device"):
        sink.on_end(summary)  # drained first, then the writer's error is raised (the loop detaches the sink)
    with pytest.raises(BagWriteError, match="No space left"):
        sink.on_iteration(rows[1])
    sink.close()  # idempotent


def test_the_record_setting(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from dloctl.config import compose_config

    auto = sink_for_run("auto", "realtime", tmp_path, "")
    assert isinstance(auto, BagSink) and auto.writer.storage == "mcap" and auto.path == tmp_path / "rosbag"
    assert sink_for_run("auto", "sim", tmp_path, "") is None
    assert sink_for_run("none", "realtime", tmp_path, "") is None
    one = sink_for_run("rosbag1", "sim", tmp_path, "")
    assert one is not None and one.path == tmp_path / "rosbag.bag"
    monkeypatch.setattr(sink_module, "_in_sweep", lambda: True)
    assert sink_for_run("auto", "realtime", tmp_path, "") is None  # batteries record only when asked
    assert isinstance(sink_for_run("sqlite3", "realtime", tmp_path, ""), BagSink)
    assert compose_config(["record=sqlite3"])[1].record == "sqlite3"
    with pytest.raises(ConfigError, match="record"):
        compose_config(["record=zip"])


@pytest.mark.slow
def test_a_run_killed_mid_recording_leaves_a_bag_that_opens(tmp_path: Path) -> None:
    """SIGKILL of the loop's process: its writer process closes the bag (a writer killed too leaves an
    MCAP whose complete chunks are read and recovered: tests/test_bag_errors.py)."""
    from mcap.reader import make_reader

    from dloctl.commands.bag import replay_main

    run = tmp_path / "run"
    env = {**os.environ, "NUMBA_CACHE_DIR": os.environ.get("NUMBA_CACHE_DIR", "/tmp/numba-cache")}
    proc = subprocess.Popen([sys.executable, "-m", "dloctl.cli", "run", "record=mcap", "clock=realtime", "ui=none",
                             "task.timeout_s=120", f"hydra.run.dir={run}"], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 240  # start-up (imports, t = 0 search) on a loaded machine; not a speed goal
        flushed = 0
        while flushed < 60:
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            assert time.monotonic() < deadline, "the run never flushed 60 cycles to its bag"
            time.sleep(0.2)
            found = sorted((run / "rosbag").glob("*.mcap"))
            if found:
                try:
                    scan = scan_mcap(found[0])
                except BagReadError:  # the file just created, its header not written yet
                    continue
                flushed = sum(1 for cid, _, _ in scan.messages if scan.channels[cid][0] == "/dloctl/record")
        proc.send_signal(signal.SIGKILL)
        proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(60)
    bag = run / "rosbag"
    assert not (run / "summary.json").exists()  # the loop's process died without a word
    # the writer process sees the end of its input and closes the bag: complete, metadata.yaml and all
    while not (bag / "metadata.yaml").exists():
        assert time.monotonic() < deadline, "the bag writer did not close the bag after its loop died"
        time.sleep(0.2)
    from rosbags.highlevel import AnyReader

    from dloctl.bag.types import typestore

    with AnyReader([bag], default_typestore=typestore()) as reader:
        n_rosbags = sum(1 for _ in reader.messages())
    with open(next(bag.glob("*.mcap")), "rb") as fh:
        n_mcap = sum(1 for _ in make_reader(fh).iter_messages())
    assert n_rosbags == n_mcap > 0
    rec = load_rows(bag)
    trace = [json.loads(line) for line in (run / "trace.jsonl").read_text().splitlines() if line.endswith("}")]
    assert len(rec.rows) >= 60 and rec.rows == trace[: len(rec.rows)] and rec.summary is None
    fixed = bag
    # the killed recording replays; gripper rotations rebuilt from rotation vectors differ from the
    # recorded matrices by round-off (1e-16), which the law carries to ~1e-12 m/s (measured): 1e-9 bounds it
    assert replay_main([str(fixed), f"hydra.run.dir={tmp_path / 'replay'}", "ui=none"]) == 0
    total = json.loads((tmp_path / "replay" / "replay.json").read_text())
    assert total["cycles_replayed"] == len(rec.rows) and total["command_diff_max"] < 1e-9


def test_the_writer_process_records_what_the_loop_hands_over(tmp_path: Path) -> None:
    from dloctl.loop.records import from_row, to_row

    setup, rows, summary = _rows()
    records = [from_row(r) for r in rows]
    sink = BagSink(tmp_path / "bag", "mcap", "seed: 5\n", process=True)
    sink.on_start(setup)
    for rec in records:
        sink.on_iteration(rec)
    sink.on_end(summary)
    got = load_rows(tmp_path / "bag")
    assert got.rows == [json.loads(json.dumps(to_row(r))) for r in records] and got.config_yaml == "seed: 5\n"
    assert got.summary == {**summary, "bag_records_dropped": 0}
    again = BagSink(tmp_path / "bag", "mcap", process=True)
    with pytest.raises(BagWriteError, match="exists already"):
        again.on_start(setup)
