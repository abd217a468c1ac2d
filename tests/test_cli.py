"""The CLI as a user types it: subprocesses, exit codes, one-line errors, run directories."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

DLOCTL = [sys.executable, "-m", "dloctl.cli"]


def dloctl(*args: str, cwd: Path, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*DLOCTL, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def _only_run_dir(cwd: Path) -> Path:
    dirs = [p.parent for p in (cwd / "runs").rglob("summary.json")]
    assert len(dirs) == 1, dirs
    return dirs[0]


@pytest.mark.slow
def test_run_converges_exit_0_and_writes_run_dir(tmp_path):
    res = dloctl("run", "object=steel_cable", "task=biarm", "seed=1", cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "converged" in res.stdout and "mean" in res.stdout and "Hz" in res.stdout
    run = _only_run_dir(tmp_path)
    assert run.parent.parent == tmp_path / "runs"
    for name in ("config.yaml", "trace.jsonl", "summary.json", "setup.json", ".hydra/config.yaml"):
        assert (run / name).exists(), name
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "converged" and summary["final_mean_error_mm"] < 1.0
    trace = pd.read_json(run / "trace.jsonl", lines=True)
    assert len(trace) == summary["iterations"]
    assert "seed: 1" in (run / "config.yaml").read_text()


def test_not_converged_exit_3(tmp_path):
    res = dloctl("run", "object=rubber_band", "seed=3", "task.timeout_s=0.2", "ui=none", cwd=tmp_path)
    assert res.returncode == 3, res.stderr[-2000:]
    summary = json.loads((_only_run_dir(tmp_path) / "summary.json").read_text())
    assert summary["status"] == "not_converged" and summary["reason"].startswith("timeout")


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["object=foo"], "unknown object 'foo'; valid: rubber_band, sheathed_cable, steel_cable"),
        (["task=nope"], "unknown task 'nope'; valid: biarm, single_arm"),
        (["robot=nope"], "unknown robot 'nope'; valid: der_rod, franka, replay, sim_rod"),
        (["controller.gainn=3"], "controller.gainn"),
        (["controller.gain=abc"], "controller.gain"),
        (["robot.params.bending_factr=2"], "robot plugin 'sim_rod': bad parameter 'bending_factr'"),
        (["object.markers=[0.1,0.7]"], "object.markers: arclength 0.7 is outside [0, 0.5]"),
        (["task.target=points", "task.target_points=[[0,0,0],[0.5,0,0],[0.6,0,0]]"],
         "task.target_points[0] and [1] are 0.5000 m apart but their markers only 0.1250 m apart"),
        (["task.target=points", "task.target_points=[[0,0,0],[0.1,0,0]]"],
         "task.target_points has 2 points but the object has 3 markers"),
        (["object.length=-1"], "object.length"),  # the validation layer's wording: key, valid range, value
    ],
)
def test_usage_errors_exit_2_with_one_line(tmp_path, args, needle):
    res = dloctl("run", "object=rubber_band", *args, "ui=none", cwd=tmp_path, timeout=120)
    assert res.returncode == 2, (res.stdout, res.stderr)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("dloctl: error: ")
    assert needle in lines[0]
    assert "Traceback" not in res.stderr


def test_unknown_command_and_help(tmp_path):
    res = dloctl("fly", cwd=tmp_path)
    assert res.returncode == 2 and "unknown command 'fly'" in res.stderr
    res = dloctl("--help", cwd=tmp_path)
    assert res.returncode == 0 and "dloctl run object=steel_cable task=biarm" in res.stdout
    assert "--version" in res.stdout and "dloctl run --help" in res.stdout


def test_plugins_lists_every_group_with_distribution(tmp_path):
    res = dloctl("plugins", cwd=tmp_path)
    assert res.returncode == 0
    for group, name in (("perception", "sim"), ("estimator", "fit"), ("jacobian", "fd_masked"), ("robot", "sim_rod")):
        assert f"dloctl.{group}" in res.stdout
        line = next(ln for ln in res.stdout.splitlines() if ln.strip().startswith(name + " "))
        assert "[dloctl " in line


def test_killed_run_keeps_completed_iterations(tmp_path):
    proc = subprocess.Popen(
        [*DLOCTL, "run", "object=rubber_band", "seed=2", "ui=none", "task.timeout_s=60", "task.stall_s=60",
         "controller.gain=0.01"],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    deadline = time.time() + 120
    trace = None
    while time.time() < deadline:
        found = list((tmp_path / "runs").rglob("trace.jsonl")) if (tmp_path / "runs").exists() else []
        if found and found[0].read_text().count("\n") >= 30:
            trace = found[0]
            break
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        time.sleep(0.2)
    assert trace is not None
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    rows = pd.read_json(trace, lines=True)  # every line written is a complete JSON object
    assert len(rows) >= 30
    assert rows["iteration"].tolist() == list(range(len(rows)))
    assert not (trace.parent / "summary.json").exists()
