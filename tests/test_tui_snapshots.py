"""Snapshots of the main screens (pytest-textual-snapshot; `pytest --snapshot-update` accepts changes).

Stable by construction: every screen is fed from the recorded run (no live timing), the monitors' wall
clock is frozen (injected ``clock``; file times set with ``os.utime``), paths are relative to a fixed
working directory, and no screen has a blinking cursor (no Input/TextArea; DataTable's cursor is steady).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from test_tui_monitor import _battery
from test_tui_support import DATA, SIZE, ReplayTrial, compose_config, until

from dloctl.tui.app import TrialApp
from dloctl.tui.battery import BatteryApp
from dloctl.tui.monitor import MonitorApp

FROZEN_S = 1_800_000_000.0  # the frozen wall clock [s since the epoch]


def test_snapshot_monitor_finished_run(snap_compare, monkeypatch) -> None:
    monkeypatch.chdir(DATA.parent)
    assert snap_compare(MonitorApp(Path(DATA.name), clock=lambda: FROZEN_S), terminal_size=SIZE)


def test_snapshot_battery(snap_compare, monkeypatch, tmp_path: Path) -> None:
    sweep = _battery(tmp_path)
    for p in sweep.rglob("*"):
        os.utime(p, (FROZEN_S - 5, FROZEN_S - 5))
    monkeypatch.chdir(tmp_path)
    app = BatteryApp(Path("sweep"), clock=lambda: FROZEN_S)
    # the running trial selected: its curves so far, and how long ago its trace was last written
    assert snap_compare(app, terminal_size=SIZE, press=["down"])


def test_snapshot_live_converged(snap_compare) -> None:
    trial = ReplayTrial()
    app = TrialApp(trial)

    async def finished(pilot) -> None:
        await until(pilot, lambda: app.view.finished, what="the end of the replay")

    assert snap_compare(app, terminal_size=SIZE, run_before=finished)


def test_snapshot_live_paused(snap_compare) -> None:
    trial = ReplayTrial(gated=True)
    app = TrialApp(trial)

    async def paused(pilot) -> None:
        trial.release(30)
        await until(pilot, lambda: app.view.iterations == 30, what="30 iterations")
        trial.control.toggle_pause()  # what space does (the key itself is tested in test_tui_live.py)
        trial.control.change_gain(+1)
        trial.release(12)
        await until(pilot, lambda: app.view.iterations == 42, what="12 held cycles")
        await until(pilot, lambda: "it 42 " in app.query_one("#status").content.plain, what="the panels to show it 42")

    assert snap_compare(app, terminal_size=SIZE, run_before=paused)


def test_snapshot_help(snap_compare) -> None:
    trial = ReplayTrial()
    app = TrialApp(trial)

    async def finished(pilot) -> None:
        await until(pilot, lambda: app.view.finished, what="the end of the replay")

    assert snap_compare(app, terminal_size=SIZE, run_before=finished, press=["question_mark"])


# ---------------------------------------------------------------------------------------------------------
# the terminal sizes of issue 18, and the model's rod

SIZES = [(160, 48), (100, 30), (60, 15)]


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_snapshot_monitor_at_terminal_sizes(snap_compare, monkeypatch, size: tuple[int, int]) -> None:
    """160x48 and 100x30: every panel (compact side panels at 100x30); 60x15: the text panels, scrolling,
    and a line saying what the plots need."""
    monkeypatch.chdir(DATA.parent)
    assert snap_compare(MonitorApp(Path(DATA.name), clock=lambda: FROZEN_S), terminal_size=size)


def test_snapshot_live_help_on_a_small_terminal(snap_compare) -> None:
    app = TrialApp(ReplayTrial())

    async def finished(pilot) -> None:
        await until(pilot, lambda: app.view.finished, what="the end of the replay")
        # the final status line wraps to two rows at 60 columns: wait for the relayout that gives it them
        await until(pilot, lambda: app.query_one("#status").size.height == 2 and "CONVERGED" in
                    app.query_one("#status").content.plain, what="the status line's two rows")

    assert snap_compare(app, terminal_size=(60, 15), run_before=finished, press=["question_mark"])


def _with_model_rod(dest: Path) -> Path:
    """The recorded run, each trace row carrying ``model_shape``: the configured rubber band's rod
    integrated from the row's Γ̂0 (21 nodes), what the records carry once the runner writes it."""
    import numpy as np

    from dloctl.config import build_model
    from dloctl.loop.runner import shape_points
    from dloctl.rod import Gamma0, integrate
    from dloctl.rod.so3 import exp_so3

    model = build_model(compose_config(dest).object)
    run = dest / DATA.name
    run.mkdir(parents=True)
    for name in ("setup.json", "summary.json"):
        shutil.copy(DATA / name, run / name)
    lines = []
    for line in (DATA / "trace.jsonl").read_text(encoding="utf-8").splitlines():
        row = json.loads(line)
        g = np.array(row["gamma_hat"], dtype=float)
        if g.size == 12:
            row["model_shape"] = shape_points(integrate(model, Gamma0(g[:3], exp_so3(g[3:6]), g[6:9], g[9:12])), 21)
        lines.append(json.dumps(row))
    (run / "trace.jsonl").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return run


def test_snapshot_monitor_draws_the_model_rod(snap_compare, monkeypatch, tmp_path: Path) -> None:
    run = _with_model_rod(tmp_path)
    for p in run.iterdir():
        os.utime(p, (FROZEN_S - 5, FROZEN_S - 5))
    monkeypatch.chdir(tmp_path)
    assert snap_compare(MonitorApp(Path(run.name), clock=lambda: FROZEN_S), terminal_size=(160, 48))


# ---------------------------------------------------------------------------------------------------------
# issue 28: what a real-time run flags, a pause in the curves, the adaptive Jacobian, the true rod

def test_snapshot_live_realtime_overruns_pause_and_jacobian(snap_compare) -> None:
    """clock=realtime rows with 6 overruns (25 ms periods) among 10 ms ones, a 10-cycle pause after
    cycle 20 (one shaded column: the replay freezes time while paused), the adaptive Jacobian probing,
    the countdown of a 30 s timeout: 60 cycles in, the overruns still within the window."""
    from types import SimpleNamespace

    trial = ReplayTrial(gated=True)
    trial.setup["clock"] = "realtime"
    trial.cfg = SimpleNamespace(task=SimpleNamespace(timeout_s=30.0))  # type: ignore[attr-defined]
    for i, row in enumerate(trial.rows):
        row["overrun"] = i in (30, 31, 33, 36, 40, 45)
        row["period_s"] = 0.025 if row["overrun"] else 0.01
        row["jacobian_status"] = {"model_error": 0.31, "corrected_error": 0.12, "weight": 0.6, "trust": 0.55,
                                  "probing": True, "updates": i, "resets": 1}
    app = TrialApp(trial)

    async def running(pilot) -> None:
        trial.release(20)
        await until(pilot, lambda: app.view.iterations == 20, what="20 iterations")
        trial.control.toggle_pause()
        trial.release(10)
        await until(pilot, lambda: app.view.iterations == 30, what="10 paused cycles")
        trial.control.toggle_pause()
        trial.release(30)
        await until(pilot, lambda: "it 60 " in app.query_one("#status").content.plain, what="the panels to show it 60")

    assert snap_compare(app, terminal_size=SIZE, run_before=running)


def test_snapshot_monitor_true_rod_over_the_model(snap_compare, monkeypatch, tmp_path: Path) -> None:
    """Each row's true rod is its model rod (an exact model): both colours stay visible along it."""
    run = _with_model_rod(tmp_path)
    lines = [json.loads(line) for line in (run / "trace.jsonl").read_text(encoding="utf-8").splitlines()]
    (run / "trace.jsonl").write_text("".join(json.dumps({**r, "true_shape": r.get("model_shape", [])}) + "\n"
                                             for r in lines), encoding="utf-8")
    for p in run.iterdir():
        os.utime(p, (FROZEN_S - 5, FROZEN_S - 5))
    monkeypatch.chdir(tmp_path)
    assert snap_compare(MonitorApp(Path(run.name), clock=lambda: FROZEN_S), terminal_size=(160, 48))
