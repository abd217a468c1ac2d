"""`dloctl monitor BAG`: a recorded run shown by the monitor through the run directory it records."""

from __future__ import annotations

import shutil
from pathlib import Path

from test_tui_support import SIZE, recorded, run, text_of, until

from dloctl.bag.writer import write_recording
from dloctl.tui.monitor import MonitorApp, _bag_as_run_dir


def test_the_monitor_shows_a_recorded_bag(tmp_path: Path) -> None:
    setup, rows, summary = recorded()
    rows = [{**r, "iteration": i} for i, r in enumerate(rows)]
    write_recording(tmp_path / "rosbag", "mcap", "seed: 0\n", setup, rows, summary, 1_700_000_000_000_000_000)
    view = _bag_as_run_dir(tmp_path / "rosbag")
    assert view.name == "rosbag" and (view / "trace.jsonl").read_text().count("\n") == len(rows)

    async def scenario() -> None:
        app = MonitorApp(view)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.finished, what="the summary")
            assert app.view.iterations == len(rows)
            assert summary["status"].upper().replace("_", " ") in text_of(app, "#status").upper().replace("_", " ")

    try:
        run(scenario())
    finally:
        shutil.rmtree(view.parent)
