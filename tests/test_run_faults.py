"""Faults end cleanly and lose nothing: atomic run files, a trace without torn lines, one owner per run
dir, unusable run dirs refused in one line, SIGINT/SIGTERM ending a run as ``interrupted`` (exit 130)."""

from __future__ import annotations

import errno
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dloctl import signals
from dloctl.errors import ConfigError, DloctlError
from dloctl.loop import rundir
from dloctl.loop.records import IterationRecord, TrialSummary, read_trace
from dloctl.loop.rundir import (
    LOCK_NAME,
    OWNER_ENV,
    LockInfo,
    RunDirBusy,
    RunDirLock,
    RunWriteError,
    atomic_write_json,
    atomic_write_text,
    check_creatable,
    check_free,
    check_writable,
    owner,
    process_start_ticks,
)
from dloctl.loop.sinks import RunWriter

DLOCTL = [sys.executable, "-m", "dloctl.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "NUMBA_CACHE_DIR": os.environ.get("NUMBA_CACHE_DIR", "/tmp/numba-cache")}


def record(k: int) -> IterationRecord:
    """A small iteration record (two markers, one arm)."""
    pose = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    return IterationRecord(iteration=k, time_s=0.01 * k, wall_s=0.001 * k, errors_mm=[1.0, 2.0], mean_error_mm=1.5,
                           max_error_mm=2.0, gamma_hat=[0.0] * 12, gamma_next=[0.0] * 12, grippers=[pose], targets=[pose],
                           commands=[pose], sigma_min=0.1, cosine=math.nan, gain=0.05)


def summary(status: str = "converged") -> TrialSummary:
    return TrialSummary(status, "", 3, 0.5, 0.9, 100.0, 1.0, 3.0, 0.1)


# ------------------------------------------------------------------------------------------ atomic writes


def test_atomic_write_replaces_whole_file_with_normal_mode_and_no_temp(tmp_path):
    target = tmp_path / "summary.json"
    atomic_write_json(target, {"a": 1})
    atomic_write_text(target, '{"a": 2}')
    assert json.loads(target.read_text()) == {"a": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]
    umask = os.umask(0o022)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0o600


def test_atomic_write_failure_keeps_old_file_and_raises_one_line(tmp_path, monkeypatch):
    target = tmp_path / "summary.json"
    target.write_text('{"old": true}')

    def no_space(src, dst):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(rundir.os, "replace", no_space)
    with pytest.raises(RunWriteError, match=r"^cannot write .*summary\.json: No space left on device$"):
        atomic_write_text(target, '{"new": true}')
    assert json.loads(target.read_text()) == {"old": True}
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]  # the temp file is gone


def test_run_writer_summary_setup_and_extra_are_atomic(tmp_path, monkeypatch):
    w = RunWriter(tmp_path)
    w.on_start({"object": "x"})
    w.write_extra("shapes.json", {"final": [1.0, math.nan]})
    w.on_end(summary())
    assert json.loads((tmp_path / "shapes.json").read_text()) == {"final": [1.0, None]}
    assert json.loads((tmp_path / "summary.json").read_text())["status"] == "converged"
    replaced = []
    real_replace = os.replace
    monkeypatch.setattr(rundir.os, "replace", lambda a, b: (replaced.append(Path(b).name), real_replace(a, b)))
    w2 = RunWriter(tmp_path)
    w2.on_start({"object": "y"})
    w2.write_extra("shapes.json", {})
    w2.on_end(summary("not_converged"))
    assert replaced == ["setup.json", "shapes.json", "summary.json"]
    with pytest.raises(ValueError, match="write_extra: name must be a file name"):
        w2.write_extra("../escape.json", {})


def test_new_run_in_reused_dir_starts_a_fresh_trace_and_drops_the_old_summary(tmp_path):
    w = RunWriter(tmp_path)
    w.on_start({})
    for k in range(3):
        w.on_iteration(record(k))
    w.on_end(summary())
    w2 = RunWriter(tmp_path)
    w2.on_start({})
    assert not (tmp_path / "summary.json").exists()
    w2.on_iteration(record(0))
    assert [r["iteration"] for r in read_trace(str(tmp_path / "trace.jsonl"))] == [0]


# ------------------------------------------------------------------------------------------ torn trace lines


class PartialThenFull:
    """A trace file object that accepts ``budget`` bytes and then fails like a full disk."""

    def __init__(self, real, budget: int) -> None:
        self.real, self.budget = real, budget

    def write(self, data) -> int:
        if self.budget <= 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        n = self.real.write(bytes(data[: self.budget]))
        self.budget -= n
        return n

    def close(self) -> None:
        self.real.close()


def test_failed_trace_write_is_cut_back_to_the_last_complete_line(tmp_path):
    w = RunWriter(tmp_path)
    w.on_start({})
    for k in range(5):
        w.on_iteration(record(k))
    good = (tmp_path / "trace.jsonl").read_bytes()
    line = len(good) // 5
    w._trace = PartialThenFull(w._trace, budget=line // 2)  # half of iteration 5's line, then ENOSPC
    with pytest.raises(RunWriteError) as info:
        w.on_iteration(record(5))
    msg = str(info.value)
    assert "\n" not in msg and str(tmp_path / "trace.jsonl") in msg and "No space left on device" in msg
    assert "5 complete lines" in msg
    assert (tmp_path / "trace.jsonl").read_bytes() == good  # the torn half line is gone
    assert [r["iteration"] for r in read_trace(str(tmp_path / "trace.jsonl"))] == list(range(5))
    w.on_iteration(record(6))  # the trace is closed: nothing more is appended after the failure
    assert (tmp_path / "trace.jsonl").read_bytes() == good
    assert isinstance(info.value, DloctlError)


def test_real_enospc_on_the_trace_raises_run_write_error(tmp_path):
    assert Path("/dev/full").exists()  # Linux's always-full device: writes fail with ENOSPC
    (tmp_path / "trace.jsonl").symlink_to("/dev/full")
    w = RunWriter(tmp_path)
    w.on_start({})
    with pytest.raises(RunWriteError, match=r"cannot append to .*trace\.jsonl: No space left on device; the trace keeps its 0 complete lines"):
        w.on_iteration(record(0))


# ------------------------------------------------------------------------------------------ run dir lock


def _holder(run_dir: Path, *, child: bool = False) -> subprocess.Popen[str]:
    """A process that takes the lock (and optionally starts a detached child), says so, then waits."""
    code = (
        "import subprocess, sys, time\n"
        "from dloctl.loop.rundir import RunDirLock\n"
        f"RunDirLock({str(run_dir)!r}).acquire()\n"
        + ("c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)'], start_new_session=True)\n"
           "print(c.pid, flush=True)\n" if child else "print(0, flush=True)\n")
        + "sys.stdin.read()\n"
    )
    return subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def test_lock_live_owner_refused_dead_owner_taken_over(tmp_path):
    assert owner(tmp_path) is None
    proc = _holder(tmp_path)
    try:
        proc.stdout.readline()
        info = owner(tmp_path)
        assert info is not None and info.pid == proc.pid and info.is_alive()
        assert info.start_ticks == process_start_ticks(proc.pid)
        with pytest.raises(RunDirBusy, match=rf"run dir {tmp_path} is in use by pid {proc.pid} "):
            RunDirLock(tmp_path).acquire()
        with pytest.raises(RunDirBusy):
            check_free(tmp_path)
    finally:
        proc.kill()
        proc.wait()
    assert not owner(tmp_path).is_alive()  # killed: the lock file is left behind, its owner is dead
    with RunDirLock(tmp_path) as lock:
        assert owner(tmp_path).pid == os.getpid() and os.environ[OWNER_ENV] == lock.info.token
        with pytest.raises(RunDirBusy, match="already in use by this process"):
            RunDirLock(tmp_path).acquire()
    assert not (tmp_path / LOCK_NAME).exists() and OWNER_ENV not in os.environ


def test_lock_waits_for_the_dead_owners_children(tmp_path):
    proc = _holder(tmp_path, child=True)
    child = int(proc.stdout.readline())
    try:
        proc.kill()
        proc.wait()
        # the child is in its own session (not the owner's group) and re-parented: found by OWNER_ENV
        with pytest.raises(RunDirBusy, match=rf"owner pid {proc.pid} has died but its processes {child} are still running"):
            RunDirLock(tmp_path).acquire()
    finally:
        os.kill(child, signal.SIGKILL)
    deadline = time.time() + 30
    while rundir._alive(child, None) and time.time() < deadline:  # reaped by init once killed
        time.sleep(0.05)
    with RunDirLock(tmp_path):
        assert owner(tmp_path).pid == os.getpid()


def test_lock_of_a_reused_pid_is_stale(tmp_path):
    parent = os.getppid()  # alive, but not the process that wrote this lock: its start time differs
    ticks = process_start_ticks(parent)
    stale = LockInfo(parent, (ticks or 0) + 12345, rundir._boot_id(), -1, LockInfo.mine().hostname, 0.0)
    (tmp_path / LOCK_NAME).write_text(json.dumps(stale.__dict__))
    assert owner(tmp_path).pid == parent and not owner(tmp_path).is_alive()
    with RunDirLock(tmp_path):
        assert owner(tmp_path).pid == os.getpid()


def test_release_leaves_someone_elses_lock_alone(tmp_path):
    lock = RunDirLock(tmp_path).acquire()
    other = LockInfo(os.getppid(), process_start_ticks(os.getppid()), rundir._boot_id(), -1, LockInfo.mine().hostname, 0.0)
    (tmp_path / LOCK_NAME).write_text(json.dumps(other.__dict__))
    lock.release()
    assert owner(tmp_path).pid == os.getppid()


# ------------------------------------------------------------------------------------------ writability


def _privileged(tmp_path: Path) -> bool:
    """True where permission bits do not stop writes (root, CAP_DAC_OVERRIDE): chmod cannot make a dir unwritable."""
    probe = tmp_path / "probe"
    probe.mkdir()
    probe.chmod(0o500)
    try:
        (probe / "x").write_text("")
        return True
    except PermissionError:
        return False
    finally:
        probe.chmod(0o700)


def unwritable_dir(tmp_path: Path) -> Path:
    """A run dir that cannot be written: a chmod 500 dir, or as root a path under /proc (no file can be created there)."""
    if _privileged(tmp_path):
        return Path("/proc/dloctl-test-unwritable/runs")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    return locked / "runs"


def test_check_writable_refuses_file_unwritable_and_long_names(tmp_path):
    (tmp_path / "runs").write_text("")
    with pytest.raises(ConfigError, match=rf"^run dir {tmp_path}/runs/a: {tmp_path}/runs is a file, not a directory$"):
        check_writable(tmp_path / "runs" / "a")
    with pytest.raises(ConfigError, match=r"^run dir .* (is not writable|cannot be created there)"):
        check_writable(unwritable_dir(tmp_path))
    with pytest.raises(ConfigError, match=r"^run dir: the path component a{32}\.\.\. is 300 bytes long; the filesystem allows 255"):
        check_writable(tmp_path / ("a" * 300) / "b")
    with pytest.raises(ConfigError, match="is 300 bytes long"):
        check_creatable(tmp_path / ("a" * 300))
    fine = check_writable(tmp_path / "new" / "runs")
    assert fine.is_dir() and list(fine.iterdir()) == []  # the probe file is gone
    assert check_creatable(tmp_path / "later" / "leaf") == tmp_path / "later" / "leaf"
    assert (tmp_path / "later").is_dir() and not (tmp_path / "later" / "leaf").exists()


# ------------------------------------------------------------------------------------------ the CLI


def one_line_exit_2(res: subprocess.CompletedProcess[str]) -> str:
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, (res.returncode, res.stderr[-3000:])
    assert len(lines) == 1 and lines[0].startswith("dloctl: error: "), res.stderr
    assert "Traceback" not in res.stderr
    return lines[0]


def cli(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*DLOCTL, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=ENV)


@pytest.mark.parametrize("case", ["file_named_runs", "run_dir_under_a_file", "unwritable", "long_run_dir", "long_object_name"])
def test_unusable_run_dir_is_one_line_exit_2(tmp_path, case):
    args = ["ui=none", "task.timeout_s=1"]
    if case == "file_named_runs":
        (tmp_path / "runs").write_text("")
        needle = "runs is a file, not a directory"
    elif case == "run_dir_under_a_file":
        (tmp_path / "f").write_text("")
        args.append(f"hydra.run.dir={tmp_path}/f/run")
        needle = "is a file, not a directory"
    elif case == "unwritable":
        args.append(f"hydra.run.dir={unwritable_dir(tmp_path)}/run")
        needle = "run dir "
    elif case == "long_run_dir":
        args.append(f"hydra.run.dir={tmp_path}/{'d' * 300}")
        needle = "is 300 bytes long"
    else:
        args.append(f"object.name={'o' * 300}")
        needle = "object.name"
    line = one_line_exit_2(cli("run", *args, cwd=tmp_path))
    assert needle in line, line
    assert not any(p.name == "trace.jsonl" for p in tmp_path.rglob("*"))


def _start_run(cwd: Path, run_dir: Path) -> subprocess.Popen[str]:
    # cannot end by itself (slow gain, a tolerance out of reach, a day of loop time): the signal always lands mid-run
    return subprocess.Popen(
        [*DLOCTL, "run", "object=rubber_band", "seed=2", "ui=none", "task.timeout_s=86400", "task.stall_s=86400",
         "task.tolerance_mm=1e-9", "controller.gain=0.01", f"hydra.run.dir={run_dir}"],
        cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )


def _wait_for_lines(proc: subprocess.Popen[str], trace: Path, n: int) -> None:
    deadline = time.time() + 240  # the first trial of a cold numba cache compiles for ~30-50 s
    while time.time() < deadline:
        if trace.exists() and trace.read_bytes().count(b"\n") >= n:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    raise AssertionError(f"no {n} trace lines in {trace}")


def _assert_interrupted(proc: subprocess.Popen[str], run_dir: Path, signame: str) -> None:
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, (proc.returncode, err[-3000:])
    assert "Traceback" not in err, err
    assert f"interrupted by {signame}" in err
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["status"] == "interrupted" and signame in s["reason"], s
    raw = (run_dir / "trace.jsonl").read_bytes()
    assert raw.endswith(b"\n")
    rows = [json.loads(line) for line in raw.splitlines()]  # every line complete
    assert [r["iteration"] for r in rows] == list(range(len(rows)))
    assert s["iterations"] == len(rows)
    assert not (run_dir / LOCK_NAME).exists()  # released on the way out


@pytest.mark.slow
def test_sigterm_interrupts_and_a_second_run_on_the_same_dir_is_refused(tmp_path):
    run_dir = tmp_path / "runs" / "one"
    proc = _start_run(tmp_path, run_dir)
    try:
        _wait_for_lines(proc, run_dir / "trace.jsonl", 20)
        line = one_line_exit_2(cli("run", "ui=none", "task.timeout_s=1", f"hydra.run.dir={run_dir}", cwd=tmp_path))
        assert f"is in use by pid {proc.pid}" in line, line
        proc.send_signal(signal.SIGTERM)
        _assert_interrupted(proc, run_dir, "SIGTERM")
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.slow
def test_sigint_interrupts_with_status_and_complete_trace(tmp_path):
    run_dir = tmp_path / "runs" / "two"
    proc = _start_run(tmp_path, run_dir)
    try:
        _wait_for_lines(proc, run_dir / "trace.jsonl", 20)
        proc.send_signal(signal.SIGINT)
        _assert_interrupted(proc, run_dir, "SIGINT")
    finally:
        if proc.poll() is None:
            proc.kill()


@pytest.mark.slow
def test_sigterm_on_the_tui_ends_the_run_interrupted(tmp_path):
    """ui=tui on a pseudo-terminal: SIGTERM (taken by the app's event loop) ends the trial ``interrupted``,
    the app closes, exit 130, the terminal restored."""
    import pty
    import select

    run_dir = tmp_path / "runs" / "tui"
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [*DLOCTL, "run", "object=rubber_band", "seed=2", "ui=tui", "task.timeout_s=86400", "task.stall_s=86400",
         "task.tolerance_mm=1e-9", "controller.gain=0.01", f"hydra.run.dir={run_dir}"],
        cwd=tmp_path, stdin=slave, stdout=slave, stderr=slave, env={**ENV, "TERM": "xterm-256color"}, start_new_session=True,
    )
    os.close(slave)
    screen = bytearray()

    def drain(seconds: float) -> None:  # keep reading so the app never blocks on a full terminal buffer
        end = time.time() + seconds
        while time.time() < end:
            if select.select([master], [], [], 0.05)[0]:
                try:
                    screen.extend(os.read(master, 65536))
                except OSError:
                    return

    try:
        deadline = time.time() + 240
        trace = run_dir / "trace.jsonl"
        while not (trace.exists() and trace.read_bytes().count(b"\n") >= 20):
            assert proc.poll() is None and time.time() < deadline, bytes(screen[-3000:])
            drain(0.2)
        proc.send_signal(signal.SIGTERM)
        deadline = time.time() + 120
        while proc.poll() is None and time.time() < deadline:
            drain(0.2)
        drain(0.2)
        assert proc.returncode == 130, (proc.returncode, bytes(screen[-3000:]))
        s = json.loads((run_dir / "summary.json").read_text())
        assert s["status"] == "interrupted" and "SIGTERM" in s["reason"], s
        assert b"\x1b[?1049l" in screen  # the app left the alternate screen: the terminal is restored
        rows = [json.loads(line) for line in (run_dir / "trace.jsonl").read_bytes().splitlines()]
        assert [r["iteration"] for r in rows] == list(range(len(rows)))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.close(master)


@pytest.mark.slow
def test_disk_full_mid_run_is_a_clean_error_summary(tmp_path):
    """The trace on a full disk (a symlink to /dev/full): one line, exit 3, summary.json says error and why."""
    run_dir = tmp_path / "runs" / "full"
    run_dir.mkdir(parents=True)
    (run_dir / "trace.jsonl").symlink_to("/dev/full")
    res = cli("run", "ui=none", "task.timeout_s=5", f"hydra.run.dir={run_dir}", cwd=tmp_path, timeout=300)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 3, (res.returncode, res.stderr[-3000:])
    assert len(lines) == 1 and "No space left on device" in lines[0] and "Traceback" not in res.stderr, res.stderr
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["status"] == "error" and "trace.jsonl: No space left on device" in s["reason"], s
    assert not (run_dir / LOCK_NAME).exists()


# ------------------------------------------------------------------------------------------ signals


def test_sigterm_becomes_keyboard_interrupt_and_handlers_are_restored():
    import threading

    assert threading.current_thread() is threading.main_thread()  # pytest (and xdist's workers) run tests there
    before = signal.getsignal(signal.SIGTERM)
    with signals.signals_as_interrupt():
        assert signals.last_signal() is None
        with pytest.raises(KeyboardInterrupt, match="interrupted by SIGTERM"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler runs at the next bytecode; never reached
        assert signals.last_signal() == "SIGTERM" and signals.interrupt_reason() == "interrupted by SIGTERM"
        os.kill(os.getpid(), signal.SIGINT)  # a second signal while the first is handled: a note only
    assert signal.getsignal(signal.SIGTERM) is before


def test_interrupt_during_setup_writes_an_interrupted_summary(tmp_path, monkeypatch):
    from dloctl import services as cli  # run_job's body lives in the application services
    from dloctl.config import compose_config
    from dloctl.loop import runner

    cfg, _ = compose_config(["ui=none", "object=rubber_band", "seed=4"])
    monkeypatch.setattr(signals, "_signal_count", 0)
    monkeypatch.setattr(signals, "_last_signal", None)

    def signal_while_building(rc, sinks):
        signals._handler(signal.SIGTERM, None)  # what a SIGTERM does in the main thread

    monkeypatch.setattr(runner, "build_trial", signal_while_building)
    assert cli._run_locked(cfg, tmp_path) == cli.EXIT_INTERRUPTED
    s = json.loads((tmp_path / "summary.json").read_text())
    assert (s["status"], s["reason"], s["iterations"], s["object"], s["seed"]) == ("interrupted", "interrupted by SIGTERM", 0, "rubber_band", 4)
    assert "seed: 4" in (tmp_path / "config.yaml").read_text()
