"""Faults of batteries and reports: corrupt run files, resumes that never append, dead workers, bad seeds,
children that die with the sweep.

Most tests build run directories with the real RunWriter (no trial runs); the last two run a tiny
battery through the real CLI and kill processes in it.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import pandas as pd
import pytest
from test_sweep_report import write_trial

from dloctl.cli import main as dloctl_main
from dloctl.errors import ConfigError
from dloctl.loop.rundir import LockInfo, process_start_ticks
from dloctl.sweep.plan import TrialSpec, trial_status
from dloctl.sweep.validate import check_trial_dir

DLOCTL = shutil.which("dloctl", path=str(Path(sys.executable).parent)) or "dloctl"  # the installed entry point


def dloctl(cwd: Path, *args: str, env: dict[str, str] | None = None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([DLOCTL, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout,
                          env=None if env is None else {**os.environ, **env})


def dead_lock(trial_dir: Path) -> None:
    """A ``.lock`` whose process is gone (pid 2**22 + 1 is above Linux's pid_max)."""
    info = replace(LockInfo.mine(), pid=2**22 + 1, pgid=2**22 + 1)
    (trial_dir / ".lock").write_text(json.dumps(asdict(info)), encoding="utf-8")


def trace_lines(trial_dir: Path) -> list[bytes]:
    return (trial_dir / "trace.jsonl").read_bytes().splitlines(keepends=True)


# ---------------------------------------------------------------------------------------------- report


def _summary(trial_dir: Path) -> dict:
    return json.loads((trial_dir / "summary.json").read_text())


def _set_summary(trial_dir: Path, data: object) -> None:
    (trial_dir / "summary.json").write_text(json.dumps(data))


def _corrupt(trial_dir: Path, kind: str) -> None:
    s, lines = _summary(trial_dir), trace_lines(trial_dir)
    if kind == "summary not JSON":
        (trial_dir / "summary.json").write_text('{"status": "converged", "reason": ')
    elif kind == "summary a list":
        _set_summary(trial_dir, [s])
    elif kind == "summary wrong type":
        _set_summary(trial_dir, {**s, "iterations": "many"})
    elif kind == "summary NaN error as text":
        _set_summary(trial_dir, {**s, "final_mean_error_mm": "0.3"})
    elif kind == "summary missing key":
        _set_summary(trial_dir, {k: v for k, v in s.items() if k != "final_mean_error_mm"})
    elif kind == "summary unknown status":
        _set_summary(trial_dir, {**s, "status": "great"})
    elif kind == "trace truncated":
        (trial_dir / "trace.jsonl").write_bytes(b"".join(lines[:-1]) + lines[-1][:40])
    elif kind == "trace repeats":  # a second writer appended the same trial again (the trial_s17 case)
        (trial_dir / "trace.jsonl").write_bytes(b"".join(lines + lines))
    elif kind == "trace skips":
        (trial_dir / "trace.jsonl").write_bytes(b"".join(lines[:10] + lines[11:]))
    elif kind == "trace garbage line":
        (trial_dir / "trace.jsonl").write_bytes(b"".join(lines[:10] + [b"}{ not json\n"] + lines[10:]))
    else:
        raise AssertionError(kind)


CORRUPTIONS = {
    "summary not JSON": "summary.json is not valid JSON",
    "summary a list": "summary.json holds a JSON list, not an object",
    "summary wrong type": "'iterations' is 'many', not an integer >= 0",
    "summary NaN error as text": "'final_mean_error_mm' is '0.3', not a number or null",
    "summary missing key": "summary.json misses 'final_mean_error_mm'",
    "summary unknown status": "status 'great' is not one of",
    "trace truncated": "trace.jsonl ends in a truncated line (line 50) although summary.json exists",
    "trace repeats": "not contiguous: it repeats at line 51 (iteration 0 where 50 was due)",
    "trace skips": "not contiguous: it skips at line 11 (iteration 11 where 10 was due)",
    "trace garbage line": "trace.jsonl line 11 is not a JSON object",
}


@pytest.fixture
def two_trials(tmp_path: Path) -> Path:
    d = tmp_path / "sweep"
    write_trial(d / "trial_s0", 0, rate=8.0, e0=50.0, status="converged", cosine=0.99)
    write_trial(d / "trial_s1", 1, rate=8.0, e0=50.0, status="converged", cosine=0.97)
    return d


@pytest.mark.parametrize("kind", list(CORRUPTIONS))
def test_report_marks_a_corrupt_trial_with_one_warning(two_trials: Path, kind: str, capsys: pytest.CaptureFixture[str]) -> None:
    _corrupt(two_trials / "trial_s1", kind)
    assert dloctl_main(["report", str(two_trials)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trial_s1: corrupt" in err[0] and CORRUPTIONS[kind] in err[0], err
    df = pd.read_csv(two_trials / "report" / "trials.csv").set_index("trial")
    assert df.loc["trial_s1", "outcome"] == "corrupt" and df.loc["trial_s0", "outcome"] == "converged"
    assert math.isnan(df.loc["trial_s1", "final_mean_error_mm"])  # no number is taken from it
    assert df.loc["trial_s1", "seed"] == 1  # from setup.json or the name, whatever the summary says
    md = (two_trials / "report" / "report.md").read_text()
    assert "| corrupt (summary or trace does not check) | 1 |" in md and "## Corrupt trials" in md
    assert "cosine similarity, mean | 0.9900 |" in md  # the corrupt trial's 0.97 is not averaged in


def test_a_torn_last_line_without_summary_is_incomplete_not_corrupt(two_trials: Path) -> None:
    trial = two_trials / "trial_s1"
    lines = trace_lines(trial)
    (trial / "trace.jsonl").write_bytes(b"".join(lines[:-1]) + lines[-1][:40])  # killed mid-write
    (trial / "summary.json").unlink()
    check = check_trial_dir(trial)
    assert not check.corrupt and len(check.rows) == len(lines) - 1
    from dloctl.sweep.report import build_report

    result = build_report(two_trials)
    assert result.warnings == [] and list(result.trials["outcome"]) == ["converged", "incomplete"]


def test_report_of_a_directory_without_runs_is_one_line_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "empty").mkdir()
    assert dloctl_main(["report", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "holds no runs" in err


def test_report_on_runs_itself_is_one_line_exit_2_naming_a_sweep(tmp_path: Path) -> None:
    runs = tmp_path / "runs"
    write_trial(runs / "sweeps" / "tiny_rubber_band" / "trial_s0", 0, 8.0, 50.0, "converged", 0.99)
    write_trial(runs / "2026-01-01" / "12-00-00_rubber_band_biarm_s0", 0, 8.0, 50.0, "converged", 0.99)
    proc = dloctl(tmp_path, "report", "runs")
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "'runs' holds no run directories itself" in proc.stderr and "runs/sweeps/tiny_rubber_band" in proc.stderr
    assert not (runs / "report").exists()


def test_old_summaries_rate_is_read_as_compute_rate_and_the_three_rates_are_named(tmp_path: Path) -> None:
    from dloctl.sweep.report import build_report, compare

    d = tmp_path / "old"
    write_trial(d / "trial_s0", 0, 8.0, 50.0, "converged", 0.99, n=50, dt=0.01)
    old = {k: v for k, v in _summary(d / "trial_s0").items() if not k.endswith("_rate_hz")}
    _set_summary(d / "trial_s0", {**old, "loop_rate_hz": 321.0})  # as written before the rename
    row = build_report(d).trials.iloc[0]
    assert row["compute_rate_hz"] == 321.0
    assert row["cycle_rate_hz"] == pytest.approx(50 / 0.5)  # iterations / duration_s (the loop clock)
    assert row["wall_rate_hz"] == pytest.approx(50 / 0.5)  # iterations / wall_s
    new = tmp_path / "new"
    write_trial(new / "trial_s0", 0, 8.0, 50.0, "converged", 0.99)
    _set_summary(new / "trial_s0", {**_summary(new / "trial_s0"), "cycle_rate_hz": 100.0, "wall_rate_hz": 80.0})
    table, _, doc = compare([d, new])
    assert {"compute_rate_hz_median", "cycle_rate_hz_median", "wall_rate_hz_median"} <= set(table.columns)
    assert not any("loop" in c for c in table.columns)
    assert list(table["compute_rate_hz_median"]) == [321.0, 250.0] and list(table["wall_rate_hz_median"]) == [100.0, 80.0]
    assert "compute_rate_hz is 1000 / the median compute time" in doc.markdown(tmp_path)


# ---------------------------------------------------------------------------------------------- resume


@pytest.fixture(scope="module")
def base_config():
    from dloctl.sweep.preflight import compose_base

    return compose_base(["object=rubber_band", "ui=none"])


def _finished(trial_dir: Path, seed: int) -> None:
    write_trial(trial_dir, seed, 8.0, 50.0, "converged", 0.99)


def test_resume_moves_unfinished_and_corrupt_trials_aside_and_keeps_finished_ones(tmp_path: Path, base_config,
                                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    from dloctl.sweep.cli import _prepare_trials

    sweep = tmp_path / "sweep"
    specs = [TrialSpec(s) for s in range(4)]
    _prepare_trials(sweep, base_config, "rubber_band", specs, retry_errors=False)  # writes the trial configs
    _finished(sweep / "trial_s0", 0)
    _finished(sweep / "trial_s1", 1)  # killed mid-run: partial trace, the dead writer's lock, no summary
    (sweep / "trial_s1" / "summary.json").unlink()
    dead_lock(sweep / "trial_s1")
    _finished(sweep / "trial_s2", 2)  # finished, but its trace was appended twice: corrupt
    _corrupt(sweep / "trial_s2", "trace repeats")
    before = {n: trace_lines(sweep / n) for n in ("trial_s1", "trial_s2")}
    capsys.readouterr()
    launch = _prepare_trials(sweep, base_config, "rubber_band", specs, retry_errors=False)
    assert [s.name for s in launch] == ["trial_s1", "trial_s2", "trial_s3"]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trial_s2: corrupt, runs again" in err[0] and "not contiguous" in err[0]
    assert trial_status(sweep / "trial_s0") == "converged"  # untouched
    for name in ("trial_s1", "trial_s2"):
        assert not (sweep / name).exists()  # the trial starts in an empty directory: nothing to append to
        assert trace_lines(sweep / f"{name}.partial-1") == before[name]  # what it wrote is kept
    (sweep / "trial_s1").mkdir()
    (sweep / "trial_s1" / "setup.json").write_text("{}")
    _prepare_trials(sweep, base_config, "rubber_band", specs, retry_errors=False)
    assert (sweep / "trial_s1.partial-2" / "setup.json").exists()  # the next free number


def test_resume_refuses_a_trial_a_live_process_writes(tmp_path: Path, base_config) -> None:
    from dloctl.sweep.cli import _prepare_trials

    sweep = tmp_path / "sweep"
    specs = [TrialSpec(0), TrialSpec(1)]
    _finished(sweep / "trial_s0", 0)
    (sweep / "trial_s0" / "summary.json").unlink()
    _finished(sweep / "trial_s1", 1)
    (sweep / "trial_s1" / "summary.json").unlink()
    writer = subprocess.Popen(["sleep", "120"])  # a live process owns trial_s1 (an orphaned worker, say)
    try:
        info = replace(LockInfo.mine(), pid=writer.pid, start_ticks=process_start_ticks(writer.pid), pgid=writer.pid)
        (sweep / "trial_s1" / ".lock").write_text(json.dumps(asdict(info)))
        before = trace_lines(sweep / "trial_s1")
        with pytest.raises(ConfigError, match=rf"cannot resume .*trial_s1 is in use by pid {writer.pid}") as err:
            _prepare_trials(sweep, base_config, "rubber_band", specs, retry_errors=False)
    finally:
        writer.kill()
        writer.wait()
    assert "\n" not in str(err.value)
    assert trace_lines(sweep / "trial_s1") == before and (sweep / "trial_s0").is_dir()  # nothing moved
    assert not list(sweep.glob("*.partial-*"))


# ---------------------------------------------------------------------------------------------- dead workers


def test_a_dead_worker_costs_its_own_trial_only(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The rounds, with a fake multirun: trials 0 and 1 run together and the worker running 1 is killed
    (joblib's loky then kills the one running 0: both are left unfinished, 2 never starts); each runs
    again alone, 1 dies again; 2 runs after them."""
    from dloctl.sweep import supervise

    sweep = tmp_path / "sweep"
    sweep.mkdir()
    rounds: list[list[str]] = []

    def start(name: str) -> Path:
        d = sweep / name
        (d / ".hydra").mkdir(parents=True)
        dead_lock(d)
        (d / "trace.jsonl").write_text(json.dumps({"iteration": 0}) + "\n" + '{"iteration": 1, "ti')
        return d

    def finish(name: str) -> None:
        seed = int(name.removeprefix("trial_s"))
        _finished(sweep / name, seed)

    def fake_multirun(sweep_dir: Path, args: list[str], on_poll=None, extra_env=None) -> int:
        from dloctl.sweep.launch import PREFLIGHTED_ENV

        assert extra_env == {PREFLIGHTED_ENV: "1"}  # the trials were preflighted: the multirun may skip Hydra's check
        names = args[0].split(",")
        rounds.append(names)
        for name in names:
            assert not (sweep / name).exists()  # room was made: nothing is appended to an earlier run
        if names == ["trial_s0", "trial_s1", "trial_s2"]:
            start("trial_s0"), start("trial_s1")
            return 1  # TerminatedWorkerError
        if names == ["trial_s1"]:
            start("trial_s1")
            return -signal.SIGKILL  # alone, it kills the process running it again
        for name in names:
            finish(name)
        return 0

    monkeypatch.setattr(supervise, "run_multirun", fake_multirun)
    specs = [TrialSpec(s) for s in range(3)]
    code = supervise.run_trials(sweep, specs, lambda batch: [",".join(s.name for s in batch)], "rubber_band", quiet=True)
    assert code == 0
    assert rounds == [["trial_s0", "trial_s1", "trial_s2"], ["trial_s0"], ["trial_s1"], ["trial_s2"]]
    assert trial_status(sweep / "trial_s0") == trial_status(sweep / "trial_s2") == "converged"
    s1 = _summary(sweep / "trial_s1")
    assert s1["status"] == "error" and s1["seed"] == 1
    assert s1["reason"].startswith("worker died: ") and "killed by SIGKILL" in s1["reason"] and "trial_s1.partial-2" in s1["reason"]
    assert sorted(p.name for p in sweep.glob("*.partial-*")) == ["trial_s0.partial-1", "trial_s1.partial-1", "trial_s1.partial-2"]
    from dloctl.sweep.report import build_report

    df = build_report(sweep).trials.set_index("seed")
    assert df.loc[1, "outcome"] == "error" and list(df["outcome"]).count("error") == 1


def test_a_launcher_failure_without_a_dead_worker_stops_the_rounds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from dloctl.sweep import supervise

    calls = []
    monkeypatch.setattr(supervise, "run_multirun", lambda *a, **k: calls.append(1) or 1)
    (tmp_path / "sweep.log").write_text("hydra.errors.ConfigCompositionException: boom\n")
    assert supervise.run_trials(tmp_path, [TrialSpec(0), TrialSpec(1)], lambda b: [], "x", quiet=True) == 3
    assert calls == [1] and "ConfigCompositionException: boom" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------- seeds


@pytest.mark.parametrize(
    ("seeds", "message"),
    [
        ("0-100000000", "100000001 trials, more than a battery's maximum of 10000"),
        ("5-1", "range 5-1 is empty (FIRST must be <= LAST)"),
        ("a", "'a' is not a seed or a range"),
        ("-1", "seed -1 is negative"),
    ],
)
def test_sweep_refuses_bad_seeds_in_one_line_before_anything(tmp_path: Path, seeds: str, message: str) -> None:
    proc = dloctl(tmp_path, "sweep", "battery=biarm35", "object=rubber_band", "--dry-run", f"seeds={seeds}", timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == "" and len(proc.stderr.strip().splitlines()) == 1
    assert f"seeds='{seeds}': " in proc.stderr and message in proc.stderr
    assert not (tmp_path / "runs").exists()


# ---------------------------------------------------------------------------------------------- processes


def test_children_die_with_a_sigkilled_parent(tmp_path: Path) -> None:
    """The lifeline alone: a process started with DLOCTL_SWEEP_PARENT gets SIGTERM when that parent is
    SIGKILLed (Linux's parent-death signal)."""
    if not sys.platform.startswith("linux"):
        pytest.skip("the parent-death signal is Linux's")
    pidfile = tmp_path / "child.pid"
    child = ("import os, sys, time; from dloctl.lifeline import die_with_parent; die_with_parent(); "
             f"open({str(pidfile)!r}, 'w').write(str(os.getpid())); time.sleep(120)")
    parent = ("import os, subprocess, sys, time; "
              f"subprocess.Popen([sys.executable, '-c', {child!r}], env=dict(os.environ, DLOCTL_SWEEP_PARENT=str(os.getpid()))); "
              "time.sleep(120)")
    p = subprocess.Popen([sys.executable, "-c", parent])
    deadline = time.monotonic() + 60
    while not pidfile.exists() or not pidfile.read_text():
        assert time.monotonic() < deadline and p.poll() is None
        time.sleep(0.05)
    pid = int(pidfile.read_text())
    p.kill()
    p.wait()
    deadline = time.monotonic() + 30
    while _alive(pid):
        assert time.monotonic() < deadline, f"child {pid} outlived its SIGKILLed parent"
        time.sleep(0.05)


def test_a_stop_is_bounded_even_if_the_multirun_ignores_its_sigterm(monkeypatch: pytest.MonkeyPatch) -> None:
    """The parent's stop of a multirun that cannot run its SIGTERM handler (here: it ignores SIGTERM)
    SIGKILLs its group after STOP_WAIT_S instead of waiting for ever."""
    from dloctl.sweep import launch

    monkeypatch.setattr(launch, "STOP_WAIT_S", 0.5)
    child = subprocess.Popen([sys.executable, "-c", "import signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                              "print('ready', flush=True); time.sleep(120)"], stdout=subprocess.PIPE, start_new_session=True)
    assert child.stdout is not None and child.stdout.readline().strip() == b"ready"
    t0 = time.monotonic()
    launch._stop(child)
    assert child.returncode == -signal.SIGKILL and time.monotonic() - t0 < 30


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _processes_in(cwd: Path) -> list[int]:
    """Processes whose working directory is ``cwd``: the sweep, its multirun and the launcher's workers."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and Path(os.readlink(proc / "cwd")) == cwd:
                pids.append(int(proc.name))
        except OSError:  # ended while we looked, or not ours to inspect
            continue
    return pids


def _battery(timeout_s: float) -> str:
    return (f"overrides: [task=biarm, ui=none, task.stall_s=600]\nobjects: [rubber_band]\nseeds: [0, 1]\n"
            f"trial_settings:\n  - seed: 0\n    values: {{task.timeout_s: {timeout_s}}}\n"
            f"  - seed: 1\n    values: {{task.timeout_s: {timeout_s}}}\n")


@pytest.fixture(scope="module")
def killed_then_resumed(tmp_path_factory: pytest.TempPathFactory):
    """A sweep of two long trials SIGKILLed once both trials write their traces; then the same command
    re-run with short trials and the test hook that SIGKILLs the worker running seed 1."""
    cwd = tmp_path_factory.mktemp("faults")
    sweep = cwd / "runs" / "sweeps" / "two_rubber_band"
    (cwd / "two.yaml").write_text(_battery(600.0))
    parent = subprocess.Popen([DLOCTL, "sweep", "battery=two.yaml", "-j", "2", "--no-report", "-q"], cwd=cwd,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while len([p for p in sweep.glob("trial_s*/trace.jsonl") if p.stat().st_size]) < 2:
        assert time.monotonic() < deadline and parent.poll() is None
        time.sleep(0.1)
    running = len(_processes_in(cwd))
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 60
    while left := _processes_in(cwd):
        if time.monotonic() > deadline:
            for pid in left:  # do not leave them to the rest of the suite; the test then fails
                os.kill(pid, signal.SIGKILL)
            break
        time.sleep(0.1)
    first = {t: trace_lines(sweep / t) for t in ("trial_s0", "trial_s1")}
    first_status = {t: trial_status(sweep / t) for t in first}
    (cwd / "two.yaml").write_text(_battery(0.5))
    resumed = dloctl(cwd, "sweep", "battery=two.yaml", "-j", "2", env={"DLOCTL_TEST_SIGKILL_SEED": "1"})
    return {"cwd": cwd, "sweep": sweep, "running": running, "left": left, "first": first, "first_status": first_status,
            "resumed": resumed}


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="looks for leftover processes in /proc")
def test_a_sigkilled_sweep_leaves_no_process_and_the_rerun_never_appends(killed_then_resumed) -> None:
    r = killed_then_resumed
    assert r["running"] >= 4  # dloctl sweep, the multirun, 2 joblib workers
    assert r["left"] == [], "processes of the SIGKILLed sweep were still running after 60 s"
    assert r["resumed"].returncode == 0, r["resumed"].stderr
    sweep = r["sweep"]
    for t, lines in r["first"].items():
        if r["first_status"][t] is None:  # cut short (interrupted or no summary): moved aside, run again
            assert trace_lines(sweep / f"{t}.partial-1") == lines
    for d in [*sweep.glob("trial_s*")]:
        check = check_trial_dir(d)
        assert not check.problems, (d.name, check.problems)  # no trace holds any iteration twice
    assert len(r["first"]["trial_s0"]) > 0 and not (sweep / ".lock").exists()


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="looks for leftover processes in /proc")
def test_a_worker_killed_by_sigkill_costs_one_trial_not_the_battery(killed_then_resumed) -> None:
    r = killed_then_resumed
    sweep, proc = r["sweep"], r["resumed"]
    assert proc.returncode == 0, proc.stderr
    s0, s1 = _summary(sweep / "trial_s0"), _summary(sweep / "trial_s1")
    assert s0["status"] != "error" and s0["iterations"] > 0
    assert s1["status"] == "error" and s1["reason"].startswith("worker died: ") and "SIGKILL" in s1["reason"]
    assert "trial_s1: worker died" in proc.stderr and "recorded as error, the battery goes on" in proc.stderr
    df = pd.read_csv(sweep / "report" / "trials.csv").set_index("seed")
    assert df.loc[1, "outcome"] == "error" and df.loc[0, "outcome"] != "error"
    assert not _processes_in(r["cwd"])


def test_a_smaller_seed_set_into_an_existing_sweep_reports_only_its_own_seeds(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                              capsys: pytest.CaptureFixture[str]) -> None:
    """seeds=0-3 then seeds=0-1 into the same directory: the second command's report (and its headline)
    counts its 2 trials, not the 4 the directory holds; sweep.json still lists all 4; dloctl report of
    the directory reports all 4. The multirun is faked: it finishes each trial it is given."""
    from dloctl.sweep import cli as sweep_cli
    from dloctl.sweep import supervise

    def fake_multirun(sweep_dir: Path, args: list[str], on_poll=None, extra_env=None) -> int:
        trials = next(a for a in args if a.startswith("+trial=")).partition("=")[2].split(",")
        for name in trials:
            _finished(sweep_dir / name, int(name.removeprefix("trial_s")))
        return 0

    monkeypatch.setattr(supervise, "run_multirun", fake_multirun)
    out = tmp_path / "sweep"
    assert sweep_cli.main(["battery=biarm35", "object=rubber_band", "seeds=0-3", "-q", "--out", str(out)]) == 0
    assert "sweep: 4 trials: 4 below 1 mm" in capsys.readouterr().out
    assert sweep_cli.main(["battery=biarm35", "object=rubber_band", "seeds=0-1", "-q", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "sweep: 2 trials: 2 below 1 mm" in printed and "4 trials" not in printed
    assert json.loads((out / "sweep.json").read_text())["seeds"] == [0, 1, 2, 3]
    assert dloctl_main(["report", str(out)]) == 0 and "sweep: 4 trials: 4 below 1 mm" in capsys.readouterr().out
