"""Hardware-in-the-loop batteries (``twin: true``, ``battery=hil``): their checks, the report's real-time
table on trials written as the loop writes them, and (marker ``twin``) the battery run as a user
types it against the digital twin."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from loop_helpers import processes_in

from dloctl.errors import ConfigError
from dloctl.loop.records import IterationRecord, TrialSummary
from dloctl.loop.sinks import RunWriter
from dloctl.sweep import twin_trials
from dloctl.sweep.battery import load_battery
from dloctl.sweep.collect import load_sweep
from dloctl.sweep.metrics import realtime_table


def _battery(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "b.yaml"
    path.write_text(text)
    return path


def test_the_hil_battery_runs_its_trials_against_twins() -> None:
    b = load_battery("hil")
    assert b.twin and b.kind == "seeds" and len(b.seed_list()) >= 3
    assert "task=biarm" in b.overrides and "--record-sends" in b.twin_args


@pytest.mark.parametrize(("text", "message"), [
    ("kind: repeatability\ntwin: true\nseeds: [0, 1]\n", "twin: true needs kind: seeds"),
    ("twin: true\ntwin_args: [seed=4]\nseeds: [0]\n", "the sweep sets the twin's object, task, seed and --out"),
    ("twin: true\ntwin_args: [--out]\nseeds: [0]\n", "the sweep sets the twin's object, task, seed and --out"),
])
def test_a_twin_battery_that_cannot_work_is_refused_in_one_line(tmp_path: Path, text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_battery(str(_battery(tmp_path, text)))


def test_without_franky_a_twin_battery_is_one_line_naming_what_to_install(monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "franky_sim" else real(name, *a))
    with pytest.raises(ConfigError, match=r"needs franky_sim: pip install .*franky-sim==1\.0\.4"):
        twin_trials.require_twin()


def _realtime_trial(run_dir: Path, seed: int, periods: list[float], overrun_at: int | None, skew_ms: float,
                    clock: str = "realtime", repeat: int = 1) -> None:
    """A trial written by the run writer as a real-time run writes it: measured periods, latencies, the
    Franka status (success rates, command skew)."""
    w = RunWriter(run_dir)
    w.on_start({"object": "steel_cable", "task": "biarm", "seed": seed, "dt_s": 0.01})
    for k, period in enumerate(periods):
        w.on_iteration(IterationRecord(
            iteration=k, time_s=k * 0.01, wall_s=k * 0.01, errors_mm=[1.0], mean_error_mm=1.0, max_error_mm=1.0,
            gamma_hat=[], gamma_next=[], grippers=[], targets=[], commands=[], sigma_min=1.0, cosine=0.9, gain=0.1,
            period_s=period, overrun=k == overrun_at, frame_latency_ms=2.0 + 0.01 * k, command_latency_ms=5.0 + 0.01 * k,
            frame_number=100 + 2 * (k // repeat), frame_seq=k // repeat, command_sent_s=1000.0 + 0.01 * k,
            robot_status={"success_rate": [1.0, 0.97 if k == 3 else 1.0], "robot_time_s": [k * 0.01] * 2, "fault": None,
                          "warnings": [], "command_skew_ms": skew_ms},
        ))
    w.on_end(TrialSummary("converged", "", len(periods), 0.9, 1.0, 50.0, None, 1.0, 1.0, "steel_cable", "biarm", seed,
                          clock=clock))


def test_the_real_time_table_has_each_trials_jitter_overruns_latencies_skew_and_success_rate(tmp_path: Path) -> None:
    d = tmp_path / "sweep"
    # trial 0: period 10 ms +- 0.5 ms, one overrun; cycle 0 (the set-up's tail, 0.5 s) is not counted
    periods0 = [0.5] + [0.01 + (0.0005 if k % 2 else -0.0005) for k in range(1, 101)]
    _realtime_trial(d / "trial_s0", 0, periods0, overrun_at=40, skew_ms=0.03)
    # trial 1: every frame read by two cycles: its latency counts once, in the first (even cycles)
    _realtime_trial(d / "trial_s1", 1, [0.3] + [0.01] * 100, overrun_at=None, skew_ms=0.05, repeat=2)
    _realtime_trial(d / "trial_s2", 2, [0.01] * 20, overrun_at=None, skew_ms=0.0, clock="sim")  # not a real-time run
    table = realtime_table(load_sweep(d))
    assert list(table.index) == ["trial_s0", "trial_s1", "all"]
    t0, t1, all_ = table.loc["trial_s0"], table.loc["trial_s1"], table.loc["all"]
    assert math.isclose(t0["period_jitter_p99_ms"], 0.5, rel_tol=1e-6) and math.isclose(t1["period_jitter_p99_ms"], 0.0, abs_tol=1e-9)
    assert t0["overruns"] == 1 and t1["overruns"] == 0 and all_["overruns"] == 1
    assert math.isclose(t0["mocap_latency_p50_ms"], float(np.percentile(2.0 + 0.01 * np.arange(101), 50)))
    assert math.isclose(t0["command_latency_p99_ms"], float(np.percentile(5.0 + 0.01 * np.arange(101), 99)))
    assert math.isclose(t1["command_latency_p50_ms"], float(np.percentile(5.0 + 0.01 * np.arange(0, 101, 2), 50)))
    assert math.isclose(t0["command_skew_p99_ms"], 0.03) and math.isclose(all_["command_skew_p99_ms"], 0.05)
    assert t0["success_rate_min"] == 0.97 and all_["status"] == "2/2 below 1 mm" and all_["cycles"] == 202


def test_a_sweep_without_real_time_trials_has_no_real_time_table(tmp_path: Path) -> None:
    d = tmp_path / "sweep"
    _realtime_trial(d / "trial_s0", 0, [0.01] * 10, overrun_at=None, skew_ms=0.0, clock="sim")
    assert realtime_table(load_sweep(d)).empty


@pytest.mark.twin
@pytest.mark.xdist_group("realtime")
@pytest.mark.slow
def test_battery_hil_runs_a_trial_on_the_hardware_path_against_its_twin(tmp_path: Path) -> None:
    pytest.importorskip("franky")
    pytest.importorskip("franky_sim")
    res = subprocess.run([sys.executable, "-m", "dloctl.cli", "sweep", "battery=hil", "seeds=6"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    sweep = tmp_path / "runs" / "sweeps" / "hil_steel_cable"
    summary = json.loads((sweep / "trial_s6" / "summary.json").read_text())
    assert summary["status"] == "converged" and summary["clock"] == "realtime" and summary["final_mean_error_mm"] < 1.0
    config = (sweep / "trial_s6" / "config.yaml").read_text()
    assert "name: franka" in config and "name: optitrack" in config
    # the twin's own Motive send stamps, joined on the frame number with the cycles' command stamps
    sends = dict(np.loadtxt(sweep / "twins" / "trial_s6" / "mocap_sends.csv", delimiter=",", skiprows=1, ndmin=2))
    rows = [json.loads(line) for line in (sweep / "trial_s6" / "trace.jsonl").read_text().splitlines()]
    lat = [r["command_sent_s"] - sends[r["frame_number"]] for r in rows[1:] if r["frame_number"] in sends]
    # positive (the command follows the frame's send), never older than the supervisor's stale-frame stop (0.5 s:
    # a cycle reading an older frame stops the arms; 0.1 s more for that cycle's own work: the first cycles after
    # the t = 0 estimate can read a frame the receiver took late), and ~ a mocap period + a cycle typically
    assert len(lat) > 0.9 * (len(rows) - 1) and all(0.0 < v < 0.6 for v in lat) and float(np.median(lat)) < 0.02
    report = (sweep / "report" / "report.md").read_text()
    assert "## Real time" in report and "command_latency_p99_ms" in report


@pytest.mark.xdist_group("realtime")
def test_a_twin_that_does_not_start_gives_its_trial_an_error_naming_why_and_the_battery_goes_on(tmp_path: Path) -> None:
    pytest.importorskip("franky")
    pytest.importorskip("franky_sim")
    (tmp_path / "bad.yaml").write_text("twin: true\ntwin_args: [--mocap-rate, '5000']\noverrides: [task=biarm]\n"
                                       "objects: [steel_cable]\nseeds: [0, 1]\n")
    res = subprocess.run([sys.executable, "-m", "dloctl.cli", "sweep", "battery=bad.yaml", "--no-report"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    for seed in (0, 1):
        s = json.loads((tmp_path / "runs" / "sweeps" / "bad_steel_cable" / f"trial_s{seed}" / "summary.json").read_text())
        assert s["status"] == "error" and s["clock"] == "realtime" and "--mocap-rate must be in [1, 1000]" in s["reason"], s
    assert "--retry-errors" in res.stderr and not processes_in(tmp_path)


@pytest.mark.twin
@pytest.mark.xdist_group("realtime")
@pytest.mark.skipif(not Path("/proc").is_dir(), reason="looks for leftover processes in /proc")
def test_a_sigterm_while_a_twin_battery_runs_stops_the_sweep_and_its_twin(tmp_path: Path) -> None:
    import signal
    import time

    pytest.importorskip("franky_sim")
    # output to files, not pipes: nobody reads them until the end, and a full pipe would block the sweep
    out, errf = (tmp_path / "sweep.out").open("w+"), (tmp_path / "sweep.err").open("w+")
    sweep = subprocess.Popen([sys.executable, "-m", "dloctl.cli", "sweep", "battery=hil", "seeds=6", "--no-report",
                              "task.tolerance_mm=1e-9"], cwd=tmp_path, stdout=out, stderr=errf, text=True)
    deadline = time.monotonic() + 300
    # the sweep's directory is named for the battery, the object and the command line's overrides
    while not any(t.stat().st_size > 0 for t in (tmp_path / "runs" / "sweeps").glob("hil_steel_cable*/trial_s6/trace.jsonl")):
        if sweep.poll() is not None or time.monotonic() > deadline:
            sweep.kill()
            sweep.wait(30)
            pytest.fail(f"no trace within 300 s: {(tmp_path / 'sweep.out').read_text()[-2000:]} {(tmp_path / 'sweep.err').read_text()[-2000:]}")
        time.sleep(0.2)
    sweep.send_signal(signal.SIGTERM)
    sweep.wait(timeout=120)
    out.close()
    errf.close()
    err = (tmp_path / "sweep.err").read_text()
    assert sweep.returncode == 130 and "interrupted by SIGTERM" in err, err[-2000:]
    deadline = time.monotonic() + 30
    while processes_in(tmp_path):  # the multirun, its worker and the twin are gone
        assert time.monotonic() < deadline, processes_in(tmp_path)
        time.sleep(0.2)
    assert list((tmp_path / "runs" / "sweeps").glob("hil_steel_cable*/twins/trial_s6/twin.log"))
