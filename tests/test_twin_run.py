"""The hardware code path end to end, as a user runs it: ``dloctl run perception=optitrack robot=franka
task.target=file clock=realtime`` in a subprocess against ``dloctl twin`` (franky-sim arms on libfranka's
protocol, the true cable, Motive over NatNet), commanded at 100 Hz.

franky-sim runs at ~6-20 % of real time here (robot time / wall time; measured in each run's trace as
``robot_status.robot_time_s`` against ``wall_s``), so the arms move at that fraction of the commanded
speed in wall time: the trials take tens of seconds of wall time and are marked slow. The loop's stall
timer counts wall time, so it is lengthened in proportion (``task.stall_s``).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dloctl.twin.process import TwinProcess, running_twin

# the twin (franky-sim arms at 1 kHz + the cable + Motive in one process): marker twin (-m twin runs them alone)
pytestmark = [pytest.mark.twin, pytest.mark.xdist_group("realtime")]

pytest.importorskip("franky")
pytest.importorskip("franky_sim")

# wall-clock limits of the loop lengthened for arms at ~10 % speed: 5000 iterations are 50 s at 100 Hz; the
# supervisor's stale-frame stop at 1 s (default 0.5 s): the twin's Motive thread shares two loaded cores with
# franky-sim's 1 kHz loops in one process (a gap of 0.55 s was seen once at a load average of 7)
RUN_LIMITS = ["task.timeout_s=300", "task.stall_s=60", "task.max_iterations=30000", "ui=none", "record=none",
              "controller.safety.stale_timeout_s=1.0"]


def run_against(twin: TwinProcess, run_dir: Path, *extra: str, wait: bool = True) -> subprocess.Popen[str]:
    """``dloctl run`` against the twin, its output in ``<run_dir>.out`` (a file, not a pipe: a pipe nobody
    reads fills at 64 KB and blocks the run's next log line, the loop with it)."""
    cmd = [sys.executable, "-m", "dloctl.cli", "run", *twin.info["overrides"], *RUN_LIMITS, f"hydra.run.dir={run_dir}", *extra]
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with output_of(run_dir).open("w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, text=True)
    if wait:
        proc.wait(timeout=600)
    return proc


def output_of(run_dir: Path) -> Path:
    return run_dir.with_name(run_dir.name + ".out")


def run_and_send(twin: TwinProcess, run_dir: Path, line: str, timeout_s: float) -> subprocess.Popen[str]:
    """Run against the twin, send it ``line`` once the trial has written 100 cycles, wait for the end."""
    proc = run_against(twin, run_dir, wait=False)
    trace_file = run_dir / "trace.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not trace_file.exists() or trace_file.read_text().count("\n") < 100):
        time.sleep(0.2)
    twin.send(line)
    proc.wait(timeout=timeout_s)
    return proc


def summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def trace(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "trace.jsonl").read_text().splitlines()]


def robot_speed_ratio(rows: list[dict]) -> float:
    """Robot time / wall time over the trial (franky-sim's pace)."""
    t = [(r["wall_s"], r["robot_status"]["robot_time_s"][0]) for r in rows if r.get("robot_status")]
    return (t[-1][1] - t[0][1]) / (t[-1][0] - t[0][0])


@pytest.mark.slow
def test_single_arm_converges_below_1_mm_on_the_hardware_path(tmp_path: Path) -> None:
    with running_twin(["object=steel_cable", "task=single_arm", "seed=1"], tmp_path / "twin") as twin:
        proc = run_against(twin, tmp_path / "run")
    out = output_of(tmp_path / "run").read_text()
    s = summary(tmp_path / "run")
    assert proc.returncode == 0 and s["status"] == "converged", (s["reason"], out[-2000:])
    assert s["final_mean_error_mm"] < 1.0 and s["initial_mean_error_mm"] > 20.0 and s["clock"] == "realtime"
    rows = trace(tmp_path / "run")
    # the wrench libfranka reports (O_F_ext_hat_K, injected by the twin) reaches the trace, in the world
    assert all(r["wrenches"] is not None for r in rows[-10:])
    # the mocap path: every frame's markers were ordered (no NaN row once the loop ran)
    assert all(all(v is not None for v in m) for r in rows[-10:] for m in r["markers"])
    print(f"robot time / wall time {robot_speed_ratio(rows):.3f}, wall {s['wall_s']:.1f} s, {s['iterations']} iterations")


@pytest.mark.slow
def test_biarm_converges_below_1_mm_on_the_hardware_path(tmp_path: Path) -> None:
    # seed 6: a target whose approach crosses no fold (in simulation that trial never needs the fold guard);
    # seed 3's does (docs/twin.md, "Seed 3: a target beyond a fold"): it converges when franky-sim keeps up, it
    # snapped through when franky-sim ran at 6 % of real time
    # success_rate_stop 0.5 here (0.8 by default, tested in test_franka_sim): the emulated arms share this
    # non-real-time 2-core host, and libfranka measured 0.78 once in a fresh-clone suite's twin phase (the
    # plugin then stopped both arms, correctly); the trial is about converging on the hardware path
    with running_twin(["object=steel_cable", "task=biarm", "seed=6"], tmp_path / "twin") as twin:
        proc = run_against(twin, tmp_path / "run", "robot.params.success_rate_stop=0.5")
    s = summary(tmp_path / "run")
    assert proc.returncode == 0 and s["status"] == "converged", (s["reason"], [line for line in twin.lines if "FR3 joint limit" in line])
    assert s["final_mean_error_mm"] < 1.0 and s["initial_mean_error_mm"] > 20.0
    rows = trace(tmp_path / "run")
    assert all(len(r["wrenches"]) == 2 for r in rows[-10:])
    print(f"robot time / wall time {robot_speed_ratio(rows):.3f}, wall {s['wall_s']:.1f} s, {s['iterations']} iterations")


@pytest.mark.slow
def test_a_reflex_on_one_arm_mid_trial_stops_both_safely_naming_the_arm(tmp_path: Path) -> None:
    with running_twin(["object=steel_cable", "task=single_arm", "seed=1"], tmp_path / "twin") as twin:
        # the arm reports a reflex on the wire, as a robot does
        proc = run_and_send(twin, tmp_path / "run", "reflex 0 cartesian_reflex", timeout_s=120)
    s = summary(tmp_path / "run")
    assert proc.returncode == 3 and s["status"] == "safety_stop", s
    assert "arm 0" in s["reason"] and "reflex: cartesian_reflex" in s["reason"] and "dloctl recover" in s["reason"]


@pytest.mark.slow
def test_a_mocap_stream_that_stops_mid_trial_stops_the_arms(tmp_path: Path) -> None:
    with running_twin(["object=steel_cable", "task=single_arm", "seed=1"], tmp_path / "twin") as twin:
        proc = run_and_send(twin, tmp_path / "run", "mocap stop", timeout_s=120)
    s = summary(tmp_path / "run")
    assert proc.returncode == 3 and s["status"] == "safety_stop", s
    assert "perception" in s["reason"] or "frame" in s["reason"], s["reason"]


@pytest.mark.slow
def test_a_latency_spike_mid_trial_holds_the_arms_and_the_trial_rides_through(tmp_path: Path) -> None:
    # 0.35 s without a frame: past the perception's stale_timeout_s (0.25 s, the markers read as missing: the
    # loop holds), short of the supervisor's (1 s here, RUN_LIMITS: a safety stop)
    with running_twin(["object=steel_cable", "task=single_arm", "seed=1"], tmp_path / "twin") as twin:
        proc = run_and_send(twin, tmp_path / "run", "mocap delay 0.35", timeout_s=600)
    s = summary(tmp_path / "run")
    assert proc.returncode == 0 and s["status"] == "converged" and s["final_mean_error_mm"] < 1.0, s
    rows = trace(tmp_path / "run")
    held = [r for r in rows if r["held"] and r["hold_reason"] == "markers missing or NaN"]
    # the loop held on the stale stream (past the perception's 0.25 s, short of the supervisor's 1 s), then
    # went on (the late frame itself is the newest for one mocap period only: a cycle need not read it)
    assert held and 0.25 < max(r["frame_age_s"] for r in held) < 1.0
