"""The perception path over real UDP: ``dloctl run robot=sim_rod perception=optitrack clock=realtime`` with the
simulated robot streaming its object's markers (and a rigid body per gripper) through the Motive emulator
(``robot.params.mocap.serve=true``) and the optitrack plugin's own NatNet client and marker tracker reading
them back, run as a user types it. Clean, and with the stream's faults on (occlusion bursts, ghost markers,
id reshuffles, dropped frames, jitter): both must converge below 1 mm.

Real time: each trial takes ~10-30 s of wall time, so this file holds two."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

# real-time trials and franky-sim servers: one at a time, on one xdist worker (--dist loadgroup)
pytestmark = pytest.mark.xdist_group("realtime")

DLOCTL = [sys.executable, "-m", "dloctl.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "NUMBA_CACHE_DIR": os.environ.get("NUMBA_CACHE_DIR", "/tmp/numba-cache")}


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run_over_udp(tmp_path: Path, name: str, *extra: str) -> tuple[subprocess.CompletedProcess[str], dict, list[dict]]:
    port = free_udp_port()
    run_dir = tmp_path / name
    args = [*DLOCTL, "run", "object=steel_cable", "seed=2", "robot=sim_rod", "perception=optitrack", "clock=realtime", "ui=none",
            "robot.params.mocap.serve=true", f"robot.params.mocap.command_port={port}", f"perception.params.command_port={port}",
            "task.timeout_s=90", "task.stall_s=30", *extra, f"hydra.run.dir={run_dir}"]
    res = subprocess.run(args, cwd=tmp_path, env=ENV, capture_output=True, text=True, timeout=400)
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
    rows = [json.loads(line) for line in (run_dir / "trace.jsonl").read_text().splitlines()] if (run_dir / "trace.jsonl").exists() else []
    return res, summary, rows


@pytest.mark.slow
def test_a_trial_over_natnet_converges_below_1mm(tmp_path: Path) -> None:
    res, s, rows = run_over_udp(tmp_path, "clean")
    assert res.returncode == 0, (res.returncode, res.stderr[-3000:], {k: s.get(k) for k in ("status", "reason", "final_mean_error_mm", "iterations")})
    assert s["status"] == "converged" and s["final_mean_error_mm"] < 1.0 and s["clock"] == "realtime", s
    # every frame went through the NatNet client: its latency (Motive's stamps) is in the trace
    lat = [r["frame_latency_ms"] for r in rows if r["frame_latency_ms"] is not None]
    assert len(lat) > 0.9 * len(rows) and all(0.0 < v < 100.0 for v in lat), lat[:10]
    # each cycle names Motive's frame it read, and the frame's exposure -> the command sent is at least its
    # exposure -> receipt (the frame waits for the cycle, then the cycle computes)
    cycles = [r for r in rows[1:] if r["command_latency_ms"] is not None and r["frame_latency_ms"] is not None]
    assert len(cycles) > 0.9 * len(rows)
    assert all(r["command_latency_ms"] >= r["frame_latency_ms"] and r["frame_number"] >= 0 for r in cycles)
    numbers = [r["frame_number"] for r in cycles]
    assert numbers == sorted(numbers) and numbers[-1] > numbers[0]
    sent = [r["command_sent_s"] for r in cycles]
    assert all(b > a for a, b in zip(sent, sent[1:], strict=False))


@pytest.mark.slow
def test_a_trial_over_a_faulty_stream_still_converges(tmp_path: Path) -> None:
    res, s, rows = run_over_udp(tmp_path, "faulty", "robot.params.mocap.occlusion_rate_hz=2", "robot.params.mocap.ghosts=2",
                                "robot.params.mocap.reshuffle_rate_hz=1", "robot.params.mocap.drop_probability=0.05",
                                "robot.params.mocap.jitter_s=0.001")
    assert res.returncode == 0, (res.returncode, res.stderr[-3000:], {k: s.get(k) for k in ("status", "reason", "final_mean_error_mm", "iterations")})
    assert s["status"] == "converged" and s["final_mean_error_mm"] < 1.0, s
    # the faults really happened: frames dropped, cycles held on an occluded control point
    assert sum(r["frames_dropped"] for r in rows) > 0
    assert any(r["held"] and r["hold_reason"] == "markers missing or NaN" for r in rows)
