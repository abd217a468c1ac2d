"""What the TUI says honestly of a trial (issue 28, "The TUI"): overruns and period jitter when they occur,
pauses shaded and apart from held cycles, the footer after the end, the timeout's countdown, the live
cosine, the adaptive Jacobian's status, the help's words, the shape plot's colours and the true rod.

Each goes through the real Textual app (the live ``TrialApp`` fed by a gated replay of the recorded run,
or the monitor reading a run directory); the expected numbers are computed here from the rows fed.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
from rich.text import Text
from test_tui_support import DATA, SIZE, ReplayTrial, build_trial, press, recorded, run, text_of, until

from dloctl.tui import app as tui_app
from dloctl.tui.app import TrialApp
from dloctl.tui.monitor import MonitorApp
from dloctl.tui.plots import MODEL_STYLE, PAUSE_SHADE, TRUE_STYLE
from dloctl.tui.text import point_style

FROZEN_S = 1_800_000_000.0  # the monitors' frozen wall clock [s since the epoch]


def _style_of(text: Text, needle: str) -> str:
    """The style of the span covering the first occurrence of ``needle`` in ``text``."""
    at = text.plain.index(needle)
    styles = [str(sp.style) for sp in text.spans if sp.start <= at < sp.end]
    return styles[-1] if styles else ""


def _status(app: Any) -> Text:
    content = app.query_one("#status").content
    assert isinstance(content, Text)
    return content


def _cells(text: Text) -> list[tuple[int, int, str, str]]:
    """(row, column, character, style) of every styled cell of a plot's rendering."""
    out = []
    for r, line in enumerate(text.split("\n")):
        for sp in line.spans:
            for c in range(sp.start, sp.end):
                out.append((r, c, line.plain[c], str(sp.style)))
    return out


# ---------------------------------------------------------------------------------------------------------
# overruns and period jitter

def test_overruns_and_period_jitter_are_flagged_when_they_occur() -> None:
    """clock=realtime rows: regular 10 ms periods, then 5 overruns of 25 ms (iterations 32-40), then
    regular again. Before them nothing is flagged; while they are in the window the status line says
    OVERRUNS in bold red with the jitter; 50 regular cycles later the count stays, in yellow."""
    trial = ReplayTrial(gated=True)
    trial.setup["clock"] = "realtime"
    overrun_at = {32, 34, 36, 38, 40}
    periods = []
    for i, row in enumerate(trial.rows):
        row["overrun"] = i in overrun_at
        row["period_s"] = 0.025 if i in overrun_at else 0.01 + (1e-4 if i % 2 else -1e-4)  # ±0.1 ms of scheduling
        periods.append(row["period_s"])

    async def scenario() -> None:
        app = TrialApp(trial, refresh_period_s=0.02)
        async with app.run_test(size=SIZE) as pilot:
            trial.release(30)
            await until(pilot, lambda: "it 30 " in text_of(app, "#status"), what="30 iterations")
            status, timing = text_of(app, "#status"), text_of(app, "#timing")
            assert "OVERRUNS" not in status and "jitter" not in status
            assert "overruns 0 of 29 (0.0 %)" in timing  # cycle 0 (set-up, t = 0 search) is not a period
            assert f"period {np.mean(periods[1:30]) * 1e3:.2f} ± {np.std(periods[1:30]) * 1e3:.2f} ms" in timing

            trial.release(20)
            await until(pilot, lambda: "it 50 " in text_of(app, "#status"), what="50 iterations")
            status = _status(app)
            window = np.array(periods[1:50]) * 1e3
            assert "OVERRUNS 5 of 49 cycles" in status.plain
            assert _style_of(status, "OVERRUNS") == "bold red"  # they occur now: within the last 50 cycles
            assert f"period jitter ±{window.std():.2f} ms (max {np.abs(window - 10).max():.1f} ms off 10 ms)" in status.plain
            assert "overruns 5 of 49 (10.2 %)" in text_of(app, "#timing")

            trial.release(len(trial.rows) - 50)
            await until(pilot, lambda: app.view.finished, what="the end of the replay")
            status = _status(app)
            assert f"OVERRUNS 5 of {len(trial.rows) - 1} cycles" in status.plain
            assert _style_of(status, "OVERRUNS") == "yellow"  # none in the last 50 cycles: it has occurred
            assert "jitter" not in status.plain  # the window's spread is back to ±0.1 ms

    run(scenario())


def test_a_simulated_clock_shows_no_period_line() -> None:
    """clock=sim: every period is dt_s, so the timing panel has no period or overrun line to show."""
    trial = ReplayTrial()
    for row in trial.rows:
        row["period_s"] = 0.01

    async def scenario() -> None:
        app = TrialApp(trial)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.finished, what="the end of the replay")
            assert "period" not in text_of(app, "#timing") and "overruns" not in text_of(app, "#timing")
            assert "OVERRUNS" not in text_of(app, "#status")

    run(scenario())


# ---------------------------------------------------------------------------------------------------------
# pauses

def _shaded_columns(app: Any) -> set[int]:
    plot = app.query_one("#error-plot").render()
    return {c for _, c, _, style in _cells(plot) if style.endswith(f"on {PAUSE_SHADE}")}


def test_a_pause_is_shaded_in_the_error_plot_and_not_counted_as_held() -> None:
    """Live, simulated: 12 paused cycles (simulated time stands still) are one shaded column of the error
    plot, named in its legend, counted as paused and not as held; a hold for missing markers is held."""
    trial = ReplayTrial(gated=True)
    trial.rows[45].update(held=True, hold_reason="markers missing or NaN")

    async def scenario() -> None:
        app = TrialApp(trial, refresh_period_s=0.02)
        async with app.run_test(size=SIZE) as pilot:
            trial.release(30)
            await until(pilot, lambda: "it 30 " in text_of(app, "#status"), what="30 iterations")
            assert not _shaded_columns(app) and "paused" not in text_of(app, "#error-plot")
            trial.control.toggle_pause()
            trial.release(12)
            await until(pilot, lambda: "it 42 " in text_of(app, "#status"), what="12 paused cycles")
            trial.control.toggle_pause()
            trial.release(20)
            await until(pilot, lambda: "it 62 " in text_of(app, "#status"), what="20 more cycles")
            status = text_of(app, "#status")
            assert "paused 12 cycles" in status and "held cycles 1" in status  # the missing markers only
            cols = _shaded_columns(app)
            assert len(cols) == 1  # no simulated time passed: one cell column, so it is still seen
            plot = text_of(app, "#error-plot")
            assert "█ paused" in plot
            # the column is the pause's time on the plot's axis: t of the cycle after the 30th
            (col,) = cols
            lines = plot.splitlines()
            t = app.view.time_s.values
            width = len(lines[0]) - 8  # the canvas, right of the 8-cell gutter
            expected = round((trial.rows[30]["time_s"] - t[0]) / (t[-1] - t[0]) * (2 * width - 1)) // 2
            assert col == 8 + expected

    run(scenario())


def _write_run(run_dir: Path, rows: list[dict[str, Any]], setup: dict[str, Any], timeout_s: float | None) -> None:
    run_dir.mkdir(parents=True)
    (run_dir / "setup.json").write_text(json.dumps(setup), encoding="utf-8")
    (run_dir / "trace.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows), encoding="utf-8")
    if timeout_s is not None:  # what dloctl run writes: the resolved config
        (run_dir / "config.yaml").write_text(f"seed: 1\ntask:\n  name: biarm\n  timeout_s: {timeout_s}\n", encoding="utf-8")


def test_a_wall_clock_pause_is_shaded_over_its_duration_and_the_countdown_counts_active_time(tmp_path: Path) -> None:
    """The monitor following a clock=realtime run: 60 cycles of 10 ms, 20 of them (20-39) paused. The
    pause is shaded over its 0.2 s; the countdown is task.timeout_s (config.yaml) less the active
    time, t - 0.2 s, as dloctl.loop.progress.LoopClock.active counts it."""
    setup, rows, _ = recorded()
    fed = []
    for k, row in enumerate(rows[:60]):
        paused = 20 <= k < 40
        fed.append({**row, "iteration": k, "time_s": 0.01 * k, "wall_s": 0.01 * k, "held": paused,
                    "hold_reason": "paused" if paused else "", "period_s": 0.01, "overrun": False})
    _write_run(tmp_path / "run", fed, {**setup, "clock": "realtime"}, timeout_s=30.0)

    async def scenario() -> None:
        app = MonitorApp(tmp_path / "run", clock=lambda: FROZEN_S)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.iterations == 60, what="the 60 rows")
            await pilot.pause()
            status = text_of(app, "#status")
            assert f"timeout in {30.0 - (0.59 - 0.2):.1f} s" in status  # 29.6 s
            assert "paused 20 cycles" in status and "held cycles" not in status
            cols = sorted(_shaded_columns(app))
            width = len(text_of(app, "#error-plot").splitlines()[0]) - 8
            # [0.2, 0.4] s of [0, 0.59] s on the canvas's 2 x width pixel columns, two to a cell
            first, last = (round(t / 0.59 * (2 * width - 1)) // 2 + 8 for t in (0.2, 0.4))
            assert cols == list(range(first, last + 1)) and len(cols) > 1

    run(scenario())


# ---------------------------------------------------------------------------------------------------------
# the end, the countdown, the cosine, the Jacobian

def _footer_descriptions(app: Any) -> list[str]:
    return [key.description for key in app.query("FooterKey")]  # the footer's keys (Textual's FooterKey widgets)


def test_after_the_end_the_footer_stops_offering_the_steering_keys() -> None:
    trial = ReplayTrial(gated=True)
    notices: list[str] = []

    async def scenario() -> None:
        app = TrialApp(trial, refresh_period_s=0.02)
        app.notify = lambda message, **_: notices.append(str(message))  # type: ignore[method-assign]
        async with app.run_test(size=SIZE) as pilot:
            trial.release(5)
            await until(pilot, lambda: "it 5 " in text_of(app, "#status"), what="5 iterations")
            running = _footer_descriptions(app)
            assert {"pause/resume", "safe stop", "K+", "K-", "quit", "keys"} <= set(running)
            trial.control.request_stop()
            trial.release(1)
            await until(pilot, lambda: app.view.finished, what="the end")
            # the footer is recomposed at the end: empty for a moment, which is not yet "changed"
            await until(pilot, lambda: "pause/resume" not in (keys := _footer_descriptions(app)) and bool(keys),
                        what="the footer to change")
            assert set(_footer_descriptions(app)) == {"quit", "keys"}
            for key in ("space", "s", "plus", "minus"):  # pressed anyway, they say the trial has ended
                press(app, key)
            await until(pilot, lambda: len(notices) >= 4, what="four notices")
            assert notices == [tui_app.ENDED_NOTICE] * 4 and not trial.control.paused

    run(scenario())


def test_the_status_line_counts_the_timeout_down_in_active_time() -> None:
    """Live, simulated: the countdown is task.timeout_s (the trial's config) less the loop's time; a
    pause freezes simulated time and with it the countdown; the final status has none."""
    trial = ReplayTrial(gated=True)
    trial.cfg = SimpleNamespace(task=SimpleNamespace(timeout_s=30.0))  # type: ignore[attr-defined]

    async def scenario() -> None:
        app = TrialApp(trial, refresh_period_s=0.02)
        async with app.run_test(size=SIZE) as pilot:
            trial.release(30)
            await until(pilot, lambda: "it 30 " in text_of(app, "#status"), what="30 iterations")
            left = 30.0 - trial.rows[29]["time_s"]
            assert f"timeout in {left:.1f} s" in text_of(app, "#status")
            trial.control.toggle_pause()
            trial.release(10)
            await until(pilot, lambda: "it 40 " in text_of(app, "#status"), what="10 paused cycles")
            assert f"timeout in {30.0 - trial.rows[30]['time_s']:.1f} s" in text_of(app, "#status")
            trial.control.toggle_pause()
            trial.release(len(trial.rows))
            await until(pilot, lambda: app.view.finished, what="the end of the replay")
            assert "timeout in" not in text_of(app, "#status")

    run(scenario())


def test_the_stability_panel_shows_the_live_cosine() -> None:
    """The latest record's cosine; once the window has too little motion (NaN) a dash, with the last
    defined value and its iteration (the recorded run: defined from iteration 12 to 159)."""
    trial = ReplayTrial(gated=True)
    rows = trial.rows
    first = next(i for i, r in enumerate(rows) if r["cosine"] is not None)
    last = max(i for i, r in enumerate(rows) if r["cosine"] is not None)

    async def scenario() -> None:
        app = TrialApp(trial, refresh_period_s=0.02)
        async with app.run_test(size=SIZE) as pilot:
            trial.release(first)
            await until(pilot, lambda: f"it {first} " in text_of(app, "#status"), what="the cycles before a cosine")
            assert "cosine     -" in text_of(app, "#stability") and "(last" not in text_of(app, "#stability")
            trial.release(1)
            await until(pilot, lambda: f"it {first + 1} " in text_of(app, "#status"), what="the first cosine")
            assert f"cosine     {rows[first]['cosine']:.3f}" in text_of(app, "#stability")
            trial.release(last + 2 - first - 1)
            await until(pilot, lambda: f"it {last + 2} " in text_of(app, "#status"), what="past the last cosine")
            assert f"cosine     -  (last {rows[last]['cosine']:.3f} at it {last})" in text_of(app, "#stability")
            trial.control.request_stop()
            trial.release(1)
            await until(pilot, lambda: app.view.finished, what="the end")

    run(scenario())


def test_the_adaptive_jacobians_status_is_shown_when_present() -> None:
    trial = ReplayTrial(gated=True)
    for i, row in enumerate(trial.rows):
        row["jacobian_status"] = {} if i < 10 else {"model_error": 0.3, "corrected_error": 0.1, "weight": 0.25,
                                                    "trust": 0.5 if i < 20 else 1.0, "probing": i < 20}

    async def scenario() -> None:
        app = TrialApp(trial, refresh_period_s=0.02)
        async with app.run_test(size=SIZE) as pilot:
            trial.release(5)
            await until(pilot, lambda: "it 5 " in text_of(app, "#status"), what="5 iterations")
            assert "Jacobian" not in text_of(app, "#stability")  # the model Jacobian: nothing to say
            trial.release(10)
            await until(pilot, lambda: "it 15 " in text_of(app, "#status"), what="15 iterations")
            assert "Jacobian   w 0.25  trust 0.50  PROBING" in text_of(app, "#stability")
            trial.release(10)
            await until(pilot, lambda: "it 25 " in text_of(app, "#status"), what="25 iterations")
            line = next(ln for ln in text_of(app, "#stability").splitlines() if ln.startswith("Jacobian"))
            assert line == "Jacobian   w 0.25  trust 1.00"
            trial.control.request_stop()
            trial.release(1)
            await until(pilot, lambda: app.view.finished, what="the end")

    run(scenario())


def test_the_response_maps_status_is_shown_when_present() -> None:
    """controller.response's trace column (window, τ, weight): a line when present, LEARNED while the
    learned map has weight; nothing for a recording without it."""
    trial = ReplayTrial(gated=True)
    for i, row in enumerate(trial.rows):
        row["jacobian_status"] = {}
        row["response"] = {} if i < 10 else {"samples": i, "tau": 0.01 if i < 20 else 0.05, "weight": 0.0 if i < 20 else 0.67,
                                             "dither_mm": 0.0}

    async def scenario() -> None:
        app = TrialApp(trial, refresh_period_s=0.02)
        async with app.run_test(size=SIZE) as pilot:
            trial.release(5)
            await until(pilot, lambda: "it 5 " in text_of(app, "#status"), what="5 iterations")
            assert "map " not in text_of(app, "#stability")
            trial.release(10)
            await until(pilot, lambda: "it 15 " in text_of(app, "#status"), what="15 iterations")
            assert "map        τ 0.010  w 0.00  n 14" in text_of(app, "#stability").splitlines()
            trial.release(10)
            await until(pilot, lambda: "it 25 " in text_of(app, "#status"), what="25 iterations")
            assert "map        τ 0.050  w 0.67  n 24  LEARNED" in text_of(app, "#stability").splitlines()
            trial.control.request_stop()
            trial.release(1)
            await until(pilot, lambda: app.view.finished, what="the end")

    run(scenario())


def test_a_real_adaptive_trial_shows_its_jacobians_status_and_countdown(tmp_path: Path) -> None:
    """A real simulated trial with jacobian=adaptive (built as `dloctl run` builds it): the countdown is
    its task.timeout_s less its loop time; after a safe stop the panel's line is the last record's
    jacobian_status."""
    import re

    from test_tui_support import ENDLESS, trace_rows

    trial = build_trial(tmp_path, "jacobian=adaptive", *ENDLESS)  # task.timeout_s=86400

    async def scenario() -> None:
        app = TrialApp(trial)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.iterations > 20 and "RUNNING" in text_of(app, "#status"),
                        what="20 iterations")
            left = re.search(r"timeout in (\d+\.\d) s", text_of(app, "#status"))
            assert left is not None and 86400 - 60 < float(left.group(1)) < 86400  # a few simulated seconds in
            press(app, "s")
            await until(pilot, lambda: app.view.finished, what="the safe stop")
            last = trace_rows(tmp_path)[-1]["jacobian_status"]
            expected = f"Jacobian   w {last['weight']:.2f}  trust {last['trust']:.2f}" + ("  PROBING" if last["probing"] else "")
            assert expected in text_of(app, "#stability").splitlines()

    run(scenario())


# ---------------------------------------------------------------------------------------------------------
# the help, the shape plot

def test_the_help_explains_barrier_and_the_other_panel_words() -> None:
    async def live() -> None:
        app = TrialApp(ReplayTrial())
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.finished, what="the end of the replay")
            await pilot.press("question_mark")
            text = text_of(app.screen, "#help-text")
            assert "BARRIER" in text and "fold_barrier" in text and "barrier" in text.split("BARRIER", 1)[1]
            for word in ("ascent", "cosine", "PROBING", "overrun", "timeout in", "paused"):
                assert word in text

    async def monitor() -> None:
        app = MonitorApp(DATA, clock=lambda: FROZEN_S)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.pause()
            await pilot.press("question_mark")
            assert "BARRIER" in text_of(app.screen, "#help-text")

    run(live())
    run(monitor())


def test_the_shape_plots_markers_have_their_error_curves_colours() -> None:
    async def scenario() -> None:
        app = MonitorApp(DATA, clock=lambda: FROZEN_S)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.pause()
            error_legend = app.query_one("#error-plot").render()
            for i in range(3):
                assert _style_of(error_legend, f"─ p{i}") == point_style(i)
            for shape in ("#shape-xz", "#shape-xy"):
                cells = _cells(app.query_one(shape).render())
                drawn = [style for _, _, ch, style in cells if ch == "●"]
                # the three markers in the plot and the legend's three glyphs: one colour per point
                assert sorted(set(drawn)) == sorted(point_style(i) for i in range(3))
                assert "●●● markers" in text_of(app, shape)

    run(scenario())


def test_the_true_rod_is_visible_where_it_coincides_with_the_models(tmp_path: Path) -> None:
    """Rows whose model rod and true rod are the same line (an exact model at the end of a trial): both
    colours are drawn along it, alternating cell columns, and both are named."""
    setup, rows, _ = recorded()
    g0, g1 = np.array(rows[-1]["grippers"][0][:3]), np.array(rows[-1]["grippers"][1][:3])
    rod = [list(g0 + (g1 - g0) * k / 20) for k in range(21)]
    fed = [{**row, "model_shape": rod, "true_shape": rod} for row in rows[-5:]]
    _write_run(tmp_path / "run", fed, setup, timeout_s=None)

    async def scenario() -> None:
        app = MonitorApp(tmp_path / "run", clock=lambda: FROZEN_S)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.true_shape is not None, what="the rows")
            await pilot.pause()
            plot = app.query_one("#shape-xz").render()
            body = [c for c in _cells(plot) if "⠀" < c[2] <= "⣿"]  # the canvas's braille cells (not the legend)
            true_cells = [c for c in body if c[3] == TRUE_STYLE]
            model_cells = [c for c in body if c[3] == MODEL_STYLE]
            assert true_cells and model_cells
            assert abs(len(true_cells) - len(model_cells)) <= 0.5 * max(len(true_cells), len(model_cells))
            assert {c % 2 for _, c, _, _ in true_cells} == {0} and {c % 2 for _, c, _, _ in model_cells} == {1}
            text = text_of(app, "#shape-xz")
            assert "─ true rod" in text and "─ model" in text

    run(scenario())


def test_a_real_realtime_trial_shows_every_overrun_its_trace_records(tmp_path: Path) -> None:
    """A real simulated trial paced on the wall clock (clock=realtime, the simulated robot advanced by
    the measured period): however many cycles overran on this (loaded) machine, the final screen counts
    exactly the trace's overrun rows among its cycles after the first, and flags them iff there are any."""
    from test_tui_support import trace_rows

    trial = build_trial(tmp_path, "clock=realtime", "task.timeout_s=4")  # cycle 0 alone takes ~2 s here

    async def scenario() -> None:
        app = TrialApp(trial)
        async with app.run_test(size=SIZE) as pilot:
            await until(pilot, lambda: app.view.finished, timeout_s=60, what="the timeout")
            rows = trace_rows(tmp_path)
            cycles = sum(1 for r in rows[1:] if r["period_s"] is not None)
            overruns = sum(1 for r in rows[1:] if r["overrun"])
            print(f"clock=realtime: {overruns} overruns in {cycles} cycles on this machine")
            assert cycles == len(rows) - 1 > 0
            assert f"overruns {overruns} of {cycles} (" in text_of(app, "#timing")
            assert (f"OVERRUNS {overruns} of {cycles} cycles" in text_of(app, "#status")) is (overruns > 0)

    run(scenario())
