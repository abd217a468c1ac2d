"""`dloctl monitor`: following a run another thread is writing, batteries, picking the newest run, errors."""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from pathlib import Path

import pytest
from test_tui_support import DATA, SIZE, recorded, run, text_of, until

from dloctl.cli import main as dloctl_main
from dloctl.tui.battery import BatteryApp
from dloctl.tui.follow import TraceFollower, battery_trials, is_battery, is_run_dir, newest_run
from dloctl.tui.monitor import KILLED_S, MonitorApp


def _lines(rows: list[dict]) -> list[bytes]:
    return [(json.dumps(r) + "\n").encode() for r in rows]


class Writer(threading.Thread):
    """Writes a run directory the way RunWriter does: setup.json, then trace lines appended and flushed
    one by one (each line in two writes, so the reader sees torn lines), then summary.json atomically."""

    def __init__(self, run_dir: Path, period_s: float = 0.005) -> None:
        super().__init__(daemon=True)
        self.run_dir, self.period_s = run_dir, period_s
        self.setup, self.rows, self.summary = recorded()
        self.written = 0

    def run(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "setup.json").write_text(json.dumps(self.setup), encoding="utf-8")
        with open(self.run_dir / "trace.jsonl", "ab") as fh:
            for line in _lines(self.rows):
                fh.write(line[: len(line) // 2])
                fh.flush()
                time.sleep(self.period_s)
                self.written += 1  # counted before it completes: a reader can never be ahead of it
                fh.write(line[len(line) // 2 :])
                fh.flush()
                time.sleep(self.period_s)
        tmp = self.run_dir / "summary.json.tmp"
        tmp.write_text(json.dumps(self.summary), encoding="utf-8")
        tmp.replace(self.run_dir / "summary.json")


def test_monitor_follows_a_run_being_written(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    writer = Writer(run_dir)
    seen: list[int] = []

    async def scenario() -> None:
        app = MonitorApp(run_dir, poll_period_s=0.02)
        async with app.run_test(size=SIZE) as pilot:
            assert "WAITING" in text_of(app, "#status")  # nothing on disk yet
            writer.start()
            while writer.is_alive():
                if app.view.iterations and (not seen or seen[-1] != app.view.iterations):
                    seen.append(app.view.iterations)
                    assert "RUNNING" in text_of(app, "#status")
                    # what is shown is what has been written: the last complete line, never a torn one
                    assert app.follower.rows_read <= writer.written
                await pilot.pause(0.01)
            await until(pilot, lambda: app.view.finished, what="the summary")
            last = writer.rows[-1]
            status = text_of(app, "#status")
            assert "CONVERGED" in status and f"it {last['iteration'] + 1}" in status
            assert f"{last['errors_mm'][0]:.3f} mm" in text_of(app, "#errors")

    run(scenario())
    assert len(seen) >= 5 and seen == sorted(seen)  # new iterations showed up as they arrived
    assert seen[0] < writer.rows[-1]["iteration"] + 1


def test_follower_reads_only_complete_lines(tmp_path: Path) -> None:
    _, rows, _ = recorded()
    trace = tmp_path / "trace.jsonl"
    a, b = _lines(rows[:2])
    trace.write_bytes(a + b[:10])
    f = TraceFollower(tmp_path)
    assert [r.iteration for r in f.poll()] == [rows[0]["iteration"]]
    with open(trace, "ab") as fh:
        fh.write(b[10:])
    assert [r.iteration for r in f.poll()] == [rows[1]["iteration"]]
    assert f.poll() == [] and f.rows_read == 2 and f.summary is None and f.setup is None


def test_monitor_warns_when_a_run_stops_writing_without_a_summary(tmp_path: Path) -> None:
    setup, rows, _ = recorded()
    (tmp_path / "setup.json").write_text(json.dumps(setup), encoding="utf-8")
    (tmp_path / "trace.jsonl").write_bytes(b"".join(_lines(rows[:30])))
    frozen = (tmp_path / "trace.jsonl").stat().st_mtime + KILLED_S + 10

    async def scenario() -> None:
        app = MonitorApp(tmp_path, clock=lambda: frozen)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.pause()
            status = text_of(app, "#status")
            assert "RUNNING" in status and "no new iteration for 40 s" in status and "killed" in status

    run(scenario())


def _dead_lock(run_dir: Path) -> int:
    """A ``.lock`` naming a process that is gone (pid 2**22 + 1 is above Linux's pid_max); returns the pid."""
    from dataclasses import asdict, replace

    from dloctl.loop.rundir import LockInfo

    info = replace(LockInfo.mine(), pid=2**22 + 1, pgid=2**22 + 1)
    (run_dir / ".lock").write_text(json.dumps(asdict(info)), encoding="utf-8")
    return info.pid


def test_monitor_shows_an_interrupted_run_as_interrupted(tmp_path: Path) -> None:
    setup, rows, summary = recorded()
    (tmp_path / "setup.json").write_text(json.dumps(setup), encoding="utf-8")
    (tmp_path / "trace.jsonl").write_bytes(b"".join(_lines(rows[:30])))
    interrupted = {**summary, "status": "interrupted", "reason": "interrupted by SIGTERM", "iterations": 30}
    (tmp_path / "summary.json").write_text(json.dumps(interrupted), encoding="utf-8")

    async def scenario() -> None:
        app = MonitorApp(tmp_path)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.finished, what="the summary")
            status = text_of(app, "#status")
            assert "INTERRUPTED" in status and "interrupted by SIGTERM" in status and "RUNNING" not in status

    run(scenario())


def test_monitor_shows_a_run_whose_process_died_as_died(tmp_path: Path) -> None:
    setup, rows, _ = recorded()
    (tmp_path / "setup.json").write_text(json.dumps(setup), encoding="utf-8")
    (tmp_path / "trace.jsonl").write_bytes(b"".join(_lines(rows[:30])))
    pid = _dead_lock(tmp_path)
    now = (tmp_path / "trace.jsonl").stat().st_mtime  # just written: the age alone would say running

    async def scenario() -> None:
        app = MonitorApp(tmp_path, clock=lambda: now)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.pause()
            status = text_of(app, "#status")
            assert "DIED" in status and f"pid {pid}" in status and "RUNNING" not in status
            # the same directory owned by a live process (this one) is running
            from dataclasses import asdict

            from dloctl.loop.rundir import LockInfo

            (tmp_path / ".lock").write_text(json.dumps(asdict(LockInfo.mine())), encoding="utf-8")
            with open(tmp_path / "trace.jsonl", "ab") as fh:
                fh.write(b"".join(_lines(rows[30:31])))
            await until(pilot, lambda: "RUNNING" in text_of(app, "#status"), what="the live owner")

    run(scenario())


def _battery(root: Path) -> Path:
    """A sweep: trial_0 finished, trial_1 half written, trial_10 just started (natural order: 0, 1, 10)."""
    sweep = root / "sweep"
    setup, rows, summary = recorded()
    shutil.copytree(DATA, sweep / "trial_0_s0")
    (sweep / "trial_1_s1").mkdir()
    (sweep / "trial_1_s1" / "setup.json").write_text(json.dumps(setup), encoding="utf-8")
    (sweep / "trial_1_s1" / "trace.jsonl").write_bytes(b"".join(_lines(rows[:40])))
    (sweep / "trial_10_s10").mkdir()
    (sweep / "trial_10_s10" / "setup.json").write_text(json.dumps(setup), encoding="utf-8")
    (sweep / ".hydra").mkdir()  # Hydra's own folder is not a trial
    (sweep / "multirun.yaml").write_text("{}", encoding="utf-8")
    return sweep


def test_battery_table_updates_as_trials_finish(tmp_path: Path) -> None:
    sweep = _battery(tmp_path)
    _, rows, summary = recorded()

    async def scenario() -> None:
        app = BatteryApp(sweep, poll_period_s=0.05)
        async with app.run_test(size=SIZE) as pilot:
            # the table is mounted and filled on the first poll; on a loaded machine that takes a while
            await until(pilot, lambda: len(app.query("DataTable")) == 1 and app.query_one("DataTable").row_count == 3,
                        what="the battery table")
            table = app.query_one("DataTable")
            names = [str(k.value) for k in table.rows]
            assert names == ["trial_0_s0", "trial_1_s1", "trial_10_s10"]

            def row(name: str) -> list[str]:
                return [str(c) for c in table.get_row(name)]

            assert row("trial_0_s0")[:5] == ["trial_0_s0", "converged", f"{summary['final_mean_error_mm']:.3f}",
                                             f"{summary['final_max_error_mm']:.3f}", "281"]
            assert row("trial_1_s1")[1:5] == ["running", f"{rows[39]['mean_error_mm']:.3f}",
                                              f"{rows[39]['max_error_mm']:.3f}", str(rows[39]["iteration"] + 1)]
            assert row("trial_10_s10")[1] == "waiting"
            title = text_of(app, "#title")
            assert "3 trials, 1 finished (1 converged), 1 running" in title
            assert "converged" in text_of(app, "#sel-status").lower()  # the first trial is selected

            await pilot.press("down")  # select trial_1: its curves, still being written
            await until(pilot, lambda: app.selected == "trial_1_s1", what="the selection")
            assert "RUNNING" in text_of(app, "#sel-status")
            assert f"{rows[39]['errors_mm'][0]:.3f} mm" in text_of(app, "#sel-errors")

            with open(sweep / "trial_1_s1" / "trace.jsonl", "ab") as fh:
                fh.write(b"".join(_lines(rows[40:])))
            (sweep / "trial_1_s1" / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
            await until(pilot, lambda: row("trial_1_s1")[1] == "converged", what="trial_1 to finish")
            await until(pilot, lambda: "CONVERGED" in text_of(app, "#sel-status"), what="the selected curves")
            assert f"{rows[-1]['errors_mm'][0]:.3f} mm" in text_of(app, "#sel-errors")
            assert "3 trials, 2 finished (2 converged), 0 running" in text_of(app, "#title")

    run(scenario())


def test_run_and_battery_detection(tmp_path: Path) -> None:
    sweep = _battery(tmp_path)
    shutil.copytree(sweep / "trial_1_s1", sweep / "trial_1_s1.partial-1")  # moved aside by a resume: not a trial
    assert is_battery(sweep) and not is_run_dir(sweep)
    assert is_run_dir(sweep / "trial_0_s0") and not is_battery(sweep / "trial_0_s0")
    assert [p.name for p in battery_trials(sweep)] == ["trial_0_s0", "trial_1_s1", "trial_10_s10"]


def test_battery_rows_of_died_and_interrupted_trials(tmp_path: Path) -> None:
    from dloctl.tui.battery import trial_row

    sweep = _battery(tmp_path)
    _, _, summary = recorded()
    pid = _dead_lock(sweep / "trial_1_s1")
    follower = TraceFollower(sweep / "trial_1_s1")
    follower.poll(parse=False)
    row = trial_row(follower)
    assert row[1] == "died" and f"pid {pid}" in row[5]
    (sweep / "trial_10_s10" / "summary.json").write_text(
        json.dumps({**summary, "status": "interrupted", "reason": "interrupted by SIGINT"}), encoding="utf-8")
    follower = TraceFollower(sweep / "trial_10_s10")
    follower.poll(parse=False)
    assert trial_row(follower)[1] == "interrupted" and trial_row(follower)[5] == "interrupted by SIGINT"


def test_newest_run_is_the_most_recently_written(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    old, new = runs / "2026-01-01" / "a", runs / "sweeps" / "s" / "trial_3"
    for d in (old, new):
        d.mkdir(parents=True)
    (old / "summary.json").write_text("{}", encoding="utf-8")
    (new / "trace.jsonl").write_text("", encoding="utf-8")
    (runs / "2026-01-01" / "empty").mkdir()
    now = time.time()
    os.utime(old / "summary.json", (now - 100, now - 100))
    os.utime(new / "trace.jsonl", (now, now))
    assert newest_run(runs) == new
    assert newest_run(tmp_path / "nothing") is None


def test_monitor_without_runs_is_a_one_line_error(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(tmp_path)
    assert dloctl_main(["monitor"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("dloctl: error: no runs under runs/")
    (tmp_path / "runs" / "empty").mkdir(parents=True)
    assert dloctl_main(["monitor"]) == 2  # a runs/ folder holding no run is the same


@pytest.mark.parametrize(("args", "message"), [
    (["nowhere"], "no such run directory: nowhere"),
    (["."], "is neither a run directory"),
    (["a", "b"], "monitor takes one RUN_DIR"),
])
def test_monitor_bad_arguments(tmp_path: Path, monkeypatch, capsys, args: list[str], message: str) -> None:
    monkeypatch.chdir(tmp_path)
    assert dloctl_main(["monitor", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def test_monitor_without_a_terminal_is_refused_in_one_line(tmp_path: Path) -> None:
    """`dloctl monitor RUN` with stdout a pipe (as a script or CI would run it): one line, exit 2, instead of
    a TUI drawn into the pipe that never ends."""
    import os
    import shutil
    import subprocess
    import sys

    run = tmp_path / "run"
    shutil.copytree(Path(__file__).parent / "data" / "tui_run", run)
    res = subprocess.run([sys.executable, "-m", "dloctl.cli", "monitor", str(run)], capture_output=True, text=True, timeout=120,
                         stdin=subprocess.DEVNULL, cwd=tmp_path, env=dict(os.environ))
    assert res.returncode == 2, res.stdout[-500:] + res.stderr[-500:]
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "monitor needs a terminal" in lines[0]
