"""What the panels show, driven by the recorded run (tests/data/tui_run) at a fixed terminal size."""

from __future__ import annotations

import math

import numpy as np
import pytest
from loop_helpers import full_setup
from test_tui_support import DATA, SIZE, ReplayTrial, press, recorded, run, text_of, until

from dloctl.loop.records import RunSetup
from dloctl.tui.app import TrialApp
from dloctl.tui.braille import BrailleCanvas
from dloctl.tui.monitor import MonitorApp
from dloctl.tui.plots import column_envelope, log_range
from dloctl.tui.view import TrialView


def test_monitor_shows_the_recorded_run_whole() -> None:
    setup, rows, summary = recorded()
    last = rows[-1]

    async def scenario() -> None:
        app = MonitorApp(DATA)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.pause()
            errors = text_of(app, "#errors")
            for i, e in enumerate(last["errors_mm"]):
                assert f"p{i}" in errors and f"{e:.3f} mm" in errors
            assert f"mean{last['mean_error_mm']:9.3f} mm" in errors
            assert f"max{last['max_error_mm']:9.3f} mm" in errors
            assert f"initial {setup['initial_mean_error_mm']:.1f} mm" in errors
            assert "K 0.1  [0.01, 0.5]" in errors
            status = text_of(app, "#status")
            assert "CONVERGED" in status and summary["reason"] in status
            assert f"it {last['iteration'] + 1}" in status  # 281 iterations although the file keeps 95 rows
            stability = text_of(app, "#stability")
            assert f"σ_min      {last['sigma_min']:.3e}" in stability and "threshold  1.000e-06" in stability
            assert "OK" in stability
            grippers = text_of(app, "#grippers")
            assert grippers.count("arm ") == 2
            p0 = np.array(last["grippers"][0][:3]) * 1e3
            assert "p (" + ", ".join(f"{v:6.1f}" for v in p0) + ") mm" in grippers
            v0 = np.linalg.norm(last["commands"][0][:3]) * 1e3
            assert f"|v| {v0:6.1f} mm/s" in grippers and " / 100 mm/s\n" in grippers  # limit: 0.1 m/s, with its unit
            assert " / 0.60 rad/s" in grippers  # the angular limit, 0.6 rad/s
            timing = text_of(app, "#timing")
            for phase in ("perception", "estimation", "jacobian", "law", "robot", "cycle"):
                assert phase in timing
            # two rates, each named: wall = iterations (not rows: the trace is trimmed) per wall second over
            # the last 50 rows; compute = 1000 / median (cycle - robot) [ms] of their updating cycles
            window = rows[-51:]
            rate = (window[-1]["iteration"] - window[0]["iteration"]) / (window[-1]["wall_s"] - window[0]["wall_s"])
            compute_ms = [r["timing_ms"]["cycle"] - r["timing_ms"]["robot"] for r in rows[-50:] if r["updated"]]
            compute = 1e3 / float(np.median(compute_ms))
            assert f"wall {rate:.0f} cyc/s" in timing
            assert f"compute {compute / 1e3:.3g} kHz" in timing if compute >= 1e3 else f"compute {compute:.0f} Hz" in timing
            assert "loop" not in timing and "Hz" not in timing.split("compute")[0]
            plot = text_of(app, "#error-plot")
            assert "tol 1 mm" in plot and "2.80 s" in plot and "─ mean" in plot
            assert any("⠀" < ch <= "⣿" for ch in plot)  # braille dots were drawn
            xz, xy = text_of(app, "#shape-xz"), text_of(app, "#shape-xy")
            assert "x -22..308 mm" in xz and "z -161..15 mm" in xz and "y -135..-6 mm" in xy  # ranges, with units
            # this trace predates the model's rod in the records: its control points are drawn, and named
            assert "+ model pts" in xz and "● markers" in xz and "┄ goal" in xz  # short names: a 41-cell plot
            assert "model rod" not in xz and "true rod" not in xz  # nothing is named that is not drawn

    run(scenario())


def test_live_panels_follow_the_loop_step_by_step() -> None:
    """The live app, fed by a gated replay: panels after 10 cycles, after a pause, a gain change, a stop."""
    trial = ReplayTrial(gated=True)
    rows = trial.rows

    async def scenario() -> None:
        app = TrialApp(trial, refresh_period_s=0.02)
        async with app.run_test(size=SIZE) as pilot:
            assert "WAITING" in text_of(app, "#status")
            trial.release(10)
            await until(pilot, lambda: app.view.iterations == 10, what="10 iterations")
            status = text_of(app, "#status")
            assert "RUNNING" in status and "it 10 " in status
            assert f"{rows[9]['mean_error_mm']:9.3f} mm" in text_of(app, "#errors")

            press(app, "space")
            await until(pilot, lambda: trial.control.paused, what="the pause request")
            trial.release(5)
            await until(pilot, lambda: app.view.iterations == 15, what="5 held cycles")
            status = text_of(app, "#status")
            # a pause is not a held cycle (issue 28): its cycles are counted as paused
            assert "PAUSED" in status and "arms holding" in status and "paused 5 cycles" in status
            assert "held cycles" not in status
            assert "last event: it 10: paused" in status
            assert "(paused)" in text_of(app, "#stability")
            assert "|v|    0.0 mm/s" in text_of(app, "#grippers")

            press(app, "plus")
            await until(pilot, lambda: trial.control.gain > 0.1, what="the gain request")
            press(app, "space")
            await until(pilot, lambda: not trial.control.paused, what="the resume request")
            trial.release(1)
            await until(pilot, lambda: app.view.iterations == 16, what="one more cycle")
            status = text_of(app, "#status")
            assert "RUNNING" in status and "gain 0.1 -> 0.11; resumed" in status
            assert "K 0.11  [0.01, 0.5]" in text_of(app, "#errors")

            press(app, "s")
            await until(pilot, lambda: bool(trial.control.stop_reason), what="the stop request")
            assert "STOPPING" in text_of(app, "#status")
            trial.release(1)
            await until(pilot, lambda: app.view.finished, what="the end of the trial")
            status = text_of(app, "#status")
            assert "SAFETY STOP" in status and "safe stop requested by the operator" in status
            assert app.result is not None and app.result.status == "safety_stop"

    run(scenario())


def test_help_screen_lists_the_keys_and_closes_on_a_key() -> None:
    async def scenario() -> None:
        app = MonitorApp(DATA)
        async with app.run_test(size=SIZE) as pilot:
            await pilot.press("question_mark")
            assert "quit" in text_of(app.screen, "#help-text")
            await pilot.press("x")
            assert not app.screen.query("#help-text")

    run(scenario())


def test_view_reads_records_and_rows_alike() -> None:
    """A trace row (NaN as null, extra scalar columns) and an IterationRecord fold the same way."""
    from dloctl.loop.records import IterationRecord, to_row

    setup, rows, _ = recorded()
    names = set(IterationRecord.__dataclass_fields__)
    rec = IterationRecord(**{k: (math.nan if v is None else v) for k, v in rows[0].items() if k in names})
    a, b = TrialView(RunSetup.from_dict(setup)), TrialView(RunSetup.from_dict(setup))
    a.add(rec)
    b.add(to_row(rec) | {"cosine": None})
    assert a.current_errors_mm() == b.current_errors_mm() and a.iterations == b.iterations == 1
    assert a.last_good(a.sigma_min) == b.last_good(b.sigma_min) == rows[0]["sigma_min"]
    assert a.record is not None and b.record is not None and a.record.markers == b.record.markers


def test_stale_frames_and_missing_markers_show_on_the_status_line() -> None:
    setup, rows, _ = recorded()
    view = TrialView(RunSetup.from_dict(setup))
    for k, row in enumerate(rows[:20]):
        # the same frame (same markers) for 20 cycles: perception has stopped delivering
        view.add({**row, "time_s": 0.01 * k, "markers": rows[0]["markers"], "frames_dropped": 1})
    assert any(f.startswith("perception stale 0.19 s") for f in view.flags())
    assert "frames dropped 20" in view.flags()
    nan_row = {**rows[20], "held": True, "hold_reason": "markers missing or NaN", "errors_mm": [None] * 3}
    view.add(nan_row)
    assert view.status() == ("holding", "markers missing or NaN")
    assert math.isnan(view.current_errors_mm()[0])
    assert view.last_good(view.mean_mm) == rows[19]["mean_error_mm"]  # the panel keeps the last measured mean


def test_column_envelope_keeps_every_sample_pixel() -> None:
    rng = np.random.default_rng(0)
    x = np.sort(rng.uniform(0, 19, 500))
    y = rng.uniform(0, 30, 500)
    xs, ys = column_envelope(x, y)
    assert xs.size <= 4 * 20  # at most four points per pixel column, whatever the number of samples
    for c in np.unique(np.round(x)):
        col = y[np.round(x) == c]
        got = ys[xs == c]
        assert got.min() == col.min() and got.max() == col.max()


def test_log_range_spans_whole_decades_around_data_and_tolerance() -> None:
    assert log_range([np.array([0.3, 97.0])], 1.0) == (0.1, 100.0)
    assert log_range([np.array([np.nan])], 1.0) == (0.1, 10.0)


def test_braille_canvas_sets_the_right_dots() -> None:
    c = BrailleCanvas(2, 1)
    c.points(np.array([0, 3]), np.array([3, 0]), "red")  # top-left dot, bottom-right dot of the 2nd cell
    rows = c.rows()
    assert rows[0].plain == chr(0x2801) + chr(0x2880)


def test_stability_panel_shows_the_fold_margin_and_what_the_guard_did() -> None:
    from dloctl.tui.text import stability_text

    view = TrialView(full_setup(sigma_threshold=1e-6))
    base = {"iteration": 0, "time_s": 0.0, "errors_mm": [5.0], "mean_error_mm": 5.0, "max_error_mm": 5.0,
            "sigma_min": 1e-3}
    view.add(base)  # a trace from before the fold guard: no margin, no guard state
    assert "fold h     -" in stability_text(view).plain
    for h, guarded, barrier, word in ((0.0123, False, False, "free"), (0.0081, True, False, "ascent"),
                                      (0.0019, True, True, "BARRIER")):
        view.add({**base, "fold_margin": h, "fold_guarded": guarded, "fold_barrier": barrier})
        text = stability_text(view).plain
        assert f"fold h     {h:.4f}  {word}" in text
    # a held cycle records no margin and no guard state: the panel keeps the last step's
    view.add({**base, "held": True, "sigma_min": None})
    assert "fold h     0.0019  BARRIER" in stability_text(view).plain


def test_rates_are_named_for_what_they_measure_and_old_summaries_still_read() -> None:
    """``wall`` (iterations per wall second) and ``compute`` (1000 / median compute time of a shape step)
    are two numbers with two names; a summary.json that still says loop_rate_hz reads as compute_rate_hz."""
    from dloctl.loop.records import TrialSummary
    from dloctl.tui.text import fmt_rate, timing_text

    view = TrialView()
    for k in range(11):  # 10 ms apart in wall time; compute 0.4 ms on updating cycles, 5 ms on the others
        updated = k % 2 == 0
        view.add({"iteration": k, "time_s": 0.01 * k, "wall_s": 0.01 * k, "errors_mm": [1.0], "mean_error_mm": 1.0,
                  "updated": updated, "timing_ms": {"robot": 1.0, "cycle": 1.4 if updated else 6.0}})
    assert view.wall_rate_hz() == pytest.approx(100.0)
    assert view.compute_rate_hz() == pytest.approx(1e3 / 0.4)  # the tracking cycles are not shape steps
    text = timing_text(view).plain
    assert text.startswith("wall 100 cyc/s  compute 2.5 kHz")
    assert (fmt_rate(936.4), fmt_rate(2294.0), fmt_rate(float("nan"))) == ("936 Hz", "2.29 kHz", "- Hz")

    _, _, old = recorded()
    assert "loop_rate_hz" in old and "compute_rate_hz" not in old
    summary = TrialSummary.from_dict(old)
    assert summary.compute_rate_hz == old["loop_rate_hz"] and summary.loop_rate_hz == old["loop_rate_hz"]
    assert math.isnan(summary.cycle_rate_hz) and summary.status == old["status"]
    view.end(summary)
    assert view.summary is summary and view.status() == (old["status"].replace("_", " "), old["reason"])


# ---------------------------------------------------------------------------------------------------------
# shapes, curves, small terminals (issue 18)

def _line(n: int, x0: float, x1: float, z: float) -> list[list[float]]:
    return [[x0 + (x1 - x0) * k / (n - 1), 0.0, z] for k in range(n)]


def test_shape_plot_draws_the_model_and_true_rods_and_names_each() -> None:
    """A record carrying the model's rod at Γ̂0 and the true rod: both are drawn (as lines of their own
    colour) and named; the model's control points are then not drawn separately."""
    from dloctl.tui.plots import MODEL_STYLE, TRUE_STYLE, ShapePlot

    view = TrialView(full_setup(target=[[0.1, 0.0, 0.0]], target_shape=_line(11, 0.0, 0.3, 0.0)))
    view.add({"iteration": 0, "time_s": 0.0, "errors_mm": [5.0], "mean_error_mm": 5.0, "markers": [[0.1, 0.0, -0.05]],
              "model_points": [[0.1, 0.0, -0.05]], "grippers": [[0.0, 0.0, -0.05, 0, 0, 0], [0.3, 0.0, -0.05, 0, 0, 0]],
              "model_shape": _line(21, 0.0, 0.3, -0.05), "true_shape": _line(21, 0.0, 0.3, -0.1)})
    plot = ShapePlot("xz")
    plot.show(view)
    lines = plot.draw_lines(60, 20)
    text = "\n".join(line.plain for line in lines)
    assert "─ model rod at Γ̂0" in text and "─ true rod (sim)" in text and "+ model points" not in text
    styles = {str(sp.style) for line in lines for sp in line.spans}
    assert MODEL_STYLE in styles and TRUE_STYLE in styles
    assert "x 0..300 mm" in text and "z -100..0 mm" in text
    # a trace without them: the control points, named as such
    view.model_shape = view.true_shape = None
    plot.show(view)
    text = "\n".join(line.plain for line in plot.draw_lines(60, 20))
    assert "+ model points" in text and "model rod" not in text and "true rod" not in text


def test_error_plot_max_leaves_the_worst_points_curve_visible() -> None:
    """max is p1's curve exactly; drawn as sparse dots, p1's own colour still shows along it."""
    from dloctl.tui.plots import ErrorPlot
    from dloctl.tui.text import MAX_STYLE, MEAN_STYLE, point_style

    view = TrialView(full_setup(tolerance_mm=1.0))
    for k in range(200):
        e = [10.0 * math.exp(-k / 50), 80.0 * math.exp(-k / 50)]
        view.add({"iteration": k, "time_s": 0.01 * k, "errors_mm": e, "mean_error_mm": sum(e) / 2, "max_error_mm": e[1]})
    plot = ErrorPlot()
    plot.view = view
    lines = plot.draw_lines(80, 20)
    cells: dict[str, int] = {}
    for line in lines[:-2]:
        for sp in line.spans:
            cells[str(sp.style)] = cells.get(str(sp.style), 0) + sp.end - sp.start
    assert cells.get(point_style(1), 0) > cells.get(MAX_STYLE, 0) > 0  # mostly p1, dotted with max
    assert cells.get(MEAN_STYLE, 0) > 0 and cells.get(point_style(0), 0) > 0
    legend = lines[-1].plain
    assert all(name in legend for name in ("p0", "p1", "mean", "max", "tol 1 mm"))


def test_plots_say_when_they_are_too_small() -> None:
    from dloctl.tui.plots import ErrorPlot, ShapePlot

    _, rows, _ = recorded()
    view = TrialView(RunSetup.from_dict(recorded()[0]))
    for row in rows:
        view.add(row)
    plot = ErrorPlot()
    plot.view = view
    assert "needs" in plot.draw_lines(12, 4)[0].plain and "has 12x4" in plot.draw_lines(12, 4)[0].plain
    shapes = ShapePlot("xz")
    shapes.show(view)
    assert "needs" in shapes.draw_lines(10, 3)[0].plain
    # a legend too wide for one line wraps instead of being cut
    lines = plot.draw_lines(30, 12)
    text = " ".join(line.plain for line in lines)
    assert all(name in text for name in ("p0", "p2", "mean", "max", "tol 1 mm")) and max(line.cell_len for line in lines) <= 30


@pytest.mark.parametrize(("size", "narrow", "compact"), [((160, 48), False, False), ((100, 30), False, True), ((60, 15), True, True)])
def test_small_terminals_get_a_compact_layout_and_say_what_is_missing(size: tuple[int, int], narrow: bool, compact: bool) -> None:
    """Below the plots' size they are replaced by a line saying what they need; a short terminal gets
    the compact text panels; the side panels are never cut (they fit, or their column scrolls)."""
    from dloctl.tui.dashboard import TrialDashboard

    async def scenario() -> None:
        app = MonitorApp(DATA)
        async with app.run_test(size=size) as pilot:
            await pilot.pause()
            dash = app.query_one(TrialDashboard)
            assert dash.has_class("narrow") is narrow and dash.compact is compact
            notice = text_of(app, "#too-small")
            assert ("the plots need a terminal of at least 80x19" in notice) is narrow
            timing = text_of(app, "#timing")
            assert ("estimation" in timing.splitlines()[1]) is compact  # two phases a line when compact
            side = app.query_one("#side")
            # every line of every side panel is inside the column's scrollable area
            assert side.virtual_size.height >= sum(w.outer_size.height for w in side.children)
            if size == (100, 30):  # 3 points, 2 arms: the compact panels fit without scrolling
                assert side.max_scroll_y == 0
            status = text_of(app, "#status")
            assert "CONVERGED" in status and "it 281" in status  # wrapped, not cut, on a narrow terminal

    run(scenario())


def test_plots_show_the_same_iteration_as_the_numbers_at_every_refresh() -> None:
    """The plots are redrawn with the numbers: after each batch of cycles the error plot's time axis
    ends at the time the status line shows."""
    trial = ReplayTrial(gated=True)

    async def scenario() -> None:
        app = TrialApp(trial, refresh_period_s=0.02)
        async with app.run_test(size=SIZE) as pilot:
            for n in (5, 17, 40):
                trial.release(n - app.view.iterations)
                await until(pilot, lambda n=n: app.view.iterations == n and f"it {n} " in text_of(app, "#status"),
                            what=f"{n} iterations")
                await pilot.pause()
                t = app.view.time_s.values[-1]
                assert f"t {t:.2f} s" in text_of(app, "#status")
                assert f"{t:.2f} s" in text_of(app, "#error-plot").splitlines()[-2]
            trial.control.request_stop()
            trial.release(1)
            await until(pilot, lambda: app.view.finished, what="the end")

    run(scenario())


def test_console_summary_line_after_the_tui_is_the_console_runs() -> None:
    import io

    from dloctl.loop.records import TrialSummary
    from dloctl.loop.sinks import ConsoleSink
    from dloctl.tui.view import print_summary

    _, _, old = recorded()
    summary = TrialSummary.from_dict(old)
    a, b = io.StringIO(), io.StringIO()
    print_summary(summary, a)
    ConsoleSink(b).on_end(summary)
    assert a.getvalue() == b.getvalue() and a.getvalue().startswith("dloctl: converged after")


# ---------------------------------------------------------------------------------------------------------
# the setup, typed (issue 25): the panels read RunSetup's attributes, with the fallbacks of a view that has
# no setup yet (the monitor before setup.json exists)

def test_panels_fall_back_before_the_setup_is_known() -> None:
    from dloctl.tui.dashboard import side_lines, title_of
    from dloctl.tui.text import errors_text, period_lines, stability_text

    view = TrialView()
    assert view.setup is None and title_of(view) == "dloctl  ? / ?  seed ?"
    assert view.tolerance_mm == 1.0 and math.isnan(view.dt_s) and math.isnan(view.timeout_s)
    view.add({"iteration": 0, "time_s": 0.0, "errors_mm": [5.0, 6.0], "mean_error_mm": 5.5, "max_error_mm": 6.0})
    errors = errors_text(view).plain
    assert "initial - mm  tol 1 mm" in errors and "K -  [-, -]" in errors and " s 0." not in errors
    assert "threshold  -" in stability_text(view).plain and period_lines(view) == []
    # no record with grippers and no setup: two arms (3 rows each in full, 2 compact)
    three_arms = TrialView(full_setup(arms=3))
    three_arms.add({"iteration": 0, "time_s": 0.0, "errors_mm": [5.0, 6.0], "mean_error_mm": 5.5, "max_error_mm": 6.0})
    assert side_lines(three_arms, False) - side_lines(view, False) == 3
    assert side_lines(three_arms, True) - side_lines(view, True) == 2


def test_panels_read_the_typed_setup() -> None:
    from dloctl.tui.dashboard import title_of
    from dloctl.tui.text import errors_text, stability_text

    view = TrialView()
    view.start(full_setup(object="rubber_band", seed=7, gain_bounds=[0.05, 2.0], initial_mean_error_mm=12.5,
                          tolerance_mm=0.5, sigma_threshold=2e-3, dt_s=0.02), timeout_s=30.0)
    assert title_of(view, "live") == "dloctl  rubber_band / biarm  seed 7   live"
    assert view.tolerance_mm == 0.5 and view.dt_s == 0.02 and view.timeout_s == 30.0
    view.add({"iteration": 0, "time_s": 1.0, "errors_mm": [5.0, 6.0, 7.0], "mean_error_mm": 6.0, "max_error_mm": 7.0,
              "sigma_min": 4e-3})
    assert view.remaining_s() == 29.0
    errors = errors_text(view).plain
    assert "p0  s 0.250 m" in errors and "p2  s 0.750 m" in errors
    assert "initial 12.5 mm  tol 0.5 mm" in errors and "[0.05, 2]" in errors
    stability = stability_text(view).plain
    assert "threshold  2.000e-03" in stability and "margin     ×2  LOW" in stability
