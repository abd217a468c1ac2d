"""Snapshots of the main screens (pytest-textual-snapshot; `pytest --snapshot-update` accepts changes).

Stable by construction: every screen is fed from the recorded run (no live timing), the monitors' wall
clock is frozen (injected ``clock``; file times set with ``os.utime``), paths are relative to a fixed
working directory, and no screen has a blinking cursor (no Input/TextArea; DataTable's cursor is steady).
"""

from __future__ import annotations

import os
from pathlib import Path

from test_tui_monitor import _battery
from test_tui_support import DATA, SIZE, ReplayTrial, until

from dloctl.tui.app import TrialApp
from dloctl.tui.battery import BatteryApp
from dloctl.tui.dashboard import TrialDashboard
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
        await until(pilot, lambda: not app.query_one(TrialDashboard).plots_pending, what="the plots to catch up")

    assert snap_compare(app, terminal_size=SIZE, run_before=paused)


def test_snapshot_help(snap_compare) -> None:
    trial = ReplayTrial()
    app = TrialApp(trial)

    async def finished(pilot) -> None:
        await until(pilot, lambda: app.view.finished, what="the end of the replay")

    assert snap_compare(app, terminal_size=SIZE, run_before=finished, press=["question_mark"])
