"""A small battery end to end through the real CLI (``dloctl sweep`` as a subprocess).

Three rubber-band trials with a short timeout; seed 1 is made to crash (the sweep job's test hook
``DLOCTL_TEST_RAISE_SEED`` raises RuntimeError in its worker: every config value that used to crash a
trial is now refused before it runs). The trials' outcomes depend
on the controller, so the checks compare the report with the trial summaries, never with fixed errors.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest
from loop_helpers import processes_in

from dloctl.loop.records import read_trace
from dloctl.sweep.plan import trial_status

BATTERY = """\
description: end-to-end test battery
overrides: [task=biarm, ui=none, task.timeout_s=1.5]
objects: [rubber_band]
seeds: [0, 1, 2]
"""


DLOCTL = shutil.which("dloctl", path=str(Path(sys.executable).parent)) or "dloctl"  # the installed entry point


def dloctl(cwd: Path, *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([DLOCTL, *args], cwd=cwd, capture_output=True, text=True, timeout=300,
                          env=None if env is None else {**os.environ, **env})


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, subprocess.CompletedProcess[str]]:
    """(working dir, sweep dir, the first sweep's completed process)."""
    cwd = tmp_path_factory.mktemp("e2e")
    (cwd / "tiny.yaml").write_text(BATTERY)
    proc = dloctl(cwd, "sweep", "battery=tiny.yaml", "-j", "2", env={"DLOCTL_TEST_RAISE_SEED": "1"})
    return cwd, cwd / "runs" / "sweeps" / "tiny_rubber_band", proc


def summaries(sweep_dir: Path) -> dict[int, dict]:
    return {s: json.loads((sweep_dir / f"trial_s{s}" / "summary.json").read_text()) for s in (0, 1, 2)}


def test_battery_runs_every_trial_and_a_crash_is_an_error(swept) -> None:
    _, sweep_dir, proc = swept
    assert proc.returncode == 0, proc.stderr
    s = summaries(sweep_dir)
    assert s[1]["status"] == "error" and "RuntimeError: DLOCTL_TEST_RAISE_SEED hook" in s[1]["reason"]
    assert "Traceback" in s[1]["traceback"] and "_test_hooks" in s[1]["traceback"]
    for seed in (0, 2):
        assert s[seed]["status"] != "error" and s[seed]["seed"] == seed and s[seed]["iterations"] > 0
        assert (sweep_dir / f"trial_s{seed}" / "trace.jsonl").stat().st_size > 0
    assert "3 trials (0 finished, 3 to run)" in proc.stdout


def test_report_numbers_are_the_trial_summaries(swept) -> None:
    _, sweep_dir, proc = swept
    df = pd.read_csv(sweep_dir / "report" / "trials.csv").set_index("seed")
    s = summaries(sweep_dir)
    for seed in (0, 2):
        for col in ("final_mean_error_mm", "final_max_error_mm", "initial_mean_error_mm", "mean_cosine", "snaps",
                    "fold_guard_cycles", "fold_barrier_cycles", "stiffness_scale"):
            report_col = "initial_error_mm" if col == "initial_mean_error_mm" else col
            want = float("nan") if s[seed][col] is None else s[seed][col]  # NaN is written as null
            assert df.loc[seed, report_col] == pytest.approx(want, rel=1e-15, nan_ok=True)
        assert df.loc[seed, "iterations"] == s[seed]["iterations"]
        assert isinstance(s[seed]["snaps"], int)  # simulated: the count is known (0 or more)
    assert df.loc[1, "outcome"] == "error"
    md = (sweep_dir / "report" / "report.md").read_text()
    n_ok = sum(1 for seed in (0, 2) if s[seed]["final_mean_error_mm"] < 1.0)
    assert f"{n_ok} ended below 1 mm" in md and "1 trials crashed (error" in md
    snapped = sum(1 for seed in (0, 2) if s[seed]["snaps"] > 0)
    assert f"| trials with a snap-through (simulation) | {snapped} |" in md
    assert "report.html" in proc.stdout


def test_rerun_resumes_and_a_killed_trial_reruns_bit_for_bit(swept) -> None:
    cwd, sweep_dir, _ = swept
    mtimes = {s: (sweep_dir / f"trial_s{s}" / "summary.json").stat().st_mtime_ns for s in (0, 1, 2)}
    again = dloctl(cwd, "sweep", "battery=tiny.yaml", "--no-report")
    assert again.returncode == 0, again.stderr
    assert "3 trials (3 finished, 0 to run)" in again.stdout
    assert {s: (sweep_dir / f"trial_s{s}" / "summary.json").stat().st_mtime_ns for s in (0, 1, 2)} == mtimes
    # a trial killed mid-run leaves no summary: the next run runs it again from scratch
    before = read_trace(str(sweep_dir / "trial_s2" / "trace.jsonl"))
    (sweep_dir / "trial_s2" / "summary.json").unlink()
    third = dloctl(cwd, "sweep", "battery=tiny.yaml", "--no-report")
    assert third.returncode == 0, third.stderr
    assert "3 trials (2 finished, 1 to run)" in third.stdout
    after = read_trace(str(sweep_dir / "trial_s2" / "trace.jsonl"))
    assert len(after) == len(before)
    assert [r["errors_mm"] for r in after] == [r["errors_mm"] for r in before]  # same seed, same trial
    assert [r["gamma_hat"] for r in after] == [r["gamma_hat"] for r in before]
    assert (sweep_dir / "trial_s0" / "summary.json").stat().st_mtime_ns == mtimes[0]
    assert read_trace(str(sweep_dir / "trial_s2.partial-1" / "trace.jsonl")) == before  # kept, never appended to


def test_report_builds_from_a_copy_of_the_run_directories(swept, tmp_path: Path) -> None:
    cwd, sweep_dir, _ = swept
    copy = tmp_path / "elsewhere" / "copied"
    shutil.copytree(sweep_dir, copy, ignore=shutil.ignore_patterns("report", "sweep.json", "battery_conf"))
    proc = dloctl(tmp_path, "report", str(copy))
    assert proc.returncode == 0, proc.stderr
    assert dloctl(tmp_path, "report", str(sweep_dir)).returncode == 0  # the resume test re-ran a trial since
    mine = pd.read_csv(copy / "report" / "trials.csv").drop(columns=["sweep"])
    theirs = pd.read_csv(sweep_dir / "report" / "trials.csv").drop(columns=["sweep"])
    pd.testing.assert_frame_equal(mine, theirs)
    both = dloctl(tmp_path, "report", str(sweep_dir), str(copy))
    assert both.returncode == 0, both.stderr
    assert "| tiny_rubber_band |" in both.stdout and "| copied |" in both.stdout


def test_submitit_local_launcher_runs_the_same_trials(swept, tmp_path: Path) -> None:
    cwd, sweep_dir, _ = swept
    out = tmp_path / "sub"
    proc = dloctl(cwd, "sweep", "battery=tiny.yaml", "seeds=0", "--out", str(out), "--no-report",
                  "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=5")
    assert proc.returncode == 0, proc.stderr + proc.stdout
    assert "with submitit_local" in proc.stdout
    a = read_trace(str(out / "trial_s0" / "trace.jsonl"))
    b = read_trace(str(sweep_dir / "trial_s0" / "trace.jsonl"))
    assert [r["errors_mm"] for r in a] == [r["errors_mm"] for r in b]


def test_sweep_user_errors_are_one_line_exit_2(tmp_path: Path) -> None:
    proc = dloctl(tmp_path, "sweep", "battery=biarm35", "object=nope")
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "unknown object 'nope'" in proc.stderr
    proc = dloctl(tmp_path, "sweep", "battery=biarm35", "object=rubber_band", "hydra/launcher=nope")
    assert proc.returncode == 2 and "hydra/launcher 'nope' is not installed" in proc.stderr


def _describe(pids: list[int]) -> list[str]:
    """pid, state, kernel wait channel and command line of each process (for a failure message)."""
    out = []
    for pid in pids:
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
            wchan = Path(f"/proc/{pid}/wchan").read_text()
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2:].split()
        out.append(f"  {pid} ppid {fields[1]} pgrp {fields[2]} state {fields[0]} wchan {wchan} {cmd[:200]}")
    return out


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="looks for leftover processes in /proc")
def test_sigterm_stops_the_whole_multirun_and_the_trial_stays_unfinished(tmp_path: Path) -> None:
    import signal
    import time

    # trials that cannot end by themselves: no tolerance reached, no iteration cap, a day of loop time (with
    # 600 s a trial near its target, whose cycles are cheap, once timed out before the signal came)
    # clock=realtime: paced at 100 Hz, so the two trials neither burn both cores nor write a trace of GB
    # while the test waits (unpaced, they wrote ~4 MB/s each and starved the other tests of a loaded CI)
    (tmp_path / "long.yaml").write_text("overrides: [ui=none, clock=realtime, record=none, task.timeout_s=86400, task.stall_s=86400,"
                                        " task.tolerance_mm=1e-9, task.max_iterations=100000000]\n"
                                        "objects: [rubber_band]\nseeds: [0, 1]\n")  # 2 trials: joblib's loky workers
    parent = subprocess.Popen([DLOCTL, "sweep", "battery=long.yaml", "--no-report"], cwd=tmp_path,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    sweep_dir = tmp_path / "runs" / "sweeps" / "long_rubber_band"
    deadline = time.monotonic() + 400  # a fresh clone's workers first compile the numba kernels (~1 min each, 2 cores)
    while not list(sweep_dir.glob("trial_s*/trace.jsonl")):
        if parent.poll() is not None:
            pytest.fail(f"the sweep ended before any trial started: {parent.communicate()}")
        if time.monotonic() > deadline:
            os.killpg(parent.pid, signal.SIGKILL)  # its trials cannot end by themselves: never wait on them
            pytest.fail("no trial wrote a trace within 400 s")
        time.sleep(0.2)
    assert len(processes_in(tmp_path)) >= 4  # dloctl sweep, the multirun, 2 loky workers
    parent.send_signal(signal.SIGTERM)
    try:  # the sweep bounds its stop (the multirun's group is SIGKILLed 15 s after its SIGTERM)
        _, err = parent.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        seen = _describe(processes_in(tmp_path))
        os.killpg(parent.pid, signal.SIGKILL)
        log = (sweep_dir / "sweep.log").read_text(errors="replace").splitlines()[-30:]
        pytest.fail("the sweep did not end within 120 s of its SIGTERM; processes:\n" + "\n".join(seen)
                    + "\nsweep.log:\n" + "\n".join(log))
    from dloctl.cli import EXIT_INTERRUPTED

    assert parent.returncode == EXIT_INTERRUPTED and "interrupted by SIGTERM" in err, err
    deadline = time.monotonic() + 30
    while processes_in(tmp_path):  # the launcher's workers go with the multirun
        assert time.monotonic() < deadline, _describe(processes_in(tmp_path))
        time.sleep(0.2)
    assert not (sweep_dir / ".lock").exists()
    # incomplete (no summary, or one that says interrupted): the next run reruns them
    assert [trial_status(d) for d in sweep_dir.glob("trial_s*")] == [None, None]
