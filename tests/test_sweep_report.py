"""The report's numbers and files, from synthetic run directories written by the real RunWriter."""

from __future__ import annotations

import base64
import io
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from dloctl.loop.records import IterationRecord, RunSetup, TrialSummary
from dloctl.loop.sinks import RunWriter
from dloctl.sweep.metrics import exp_rate
from dloctl.sweep.outcome import outcome_of
from dloctl.sweep.progress import Counts, ProgressBar, SweepWatcher, format_duration
from dloctl.sweep.report import build_report
from dloctl.sweep.report_cli import main as report_main

TARGET = [[0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [0.3, 0.0, 0.0]]
SHAPE = [[0.01 * i, 0.0, 0.0] for i in range(41)]


def write_trial(run_dir: Path, seed: int, rate: float, e0: float, status: str, cosine: float,
                target: list[list[float]] = TARGET, n: int = 50, dt: float = 0.01, first_jacobian_ms: float = 2.0,
                paused: range = range(0)) -> TrialSummary:
    """A trial whose mean error decays as e0 exp(-rate t), written as the loop writes it (its first
    cycle's Jacobian taking ``first_jacobian_ms``, the iterations ``paused`` held by a pause)."""
    w = RunWriter(run_dir)
    w.on_start(RunSetup("rubber_band", "biarm", seed, 2, [0.25, 0.5, 0.75], 3, target, target, e0, 1.0, dt, str(run_dir),
                        1e-3, 0.1, 0.5, [0.01, 1.0], 0.8).to_dict())
    errs = []
    for k in range(n):
        e = e0 * math.exp(-rate * k * dt)
        errs.append(e)
        w.on_iteration(IterationRecord(
            iteration=k, time_s=k * dt, wall_s=k * 1e-3, errors_mm=[e, e, e], mean_error_mm=e, max_error_mm=e,
            gamma_hat=[], gamma_next=[], grippers=[], targets=[], commands=[], sigma_min=1.0, cosine=cosine,
            gain=0.1, timing_ms={"perception": 0.1, "estimation": 1.0, "jacobian": first_jacobian_ms if k == 0 else 2.0, "law": 0.5,
                                 "robot": 0.4, "cycle": 4.0},
            held=k in paused, updated=k not in paused, hold_reason="paused" if k in paused else "",
        ))
    w.write_extra("shapes.json", {"target": SHAPE, "initial": SHAPE, "final": SHAPE, "final_markers": target})
    summary = TrialSummary(status, "", n, errs[-1], errs[-1] * 1.2, e0, None, n * dt, 0.5, "rubber_band", "biarm",
                           seed, mean_cosine=cosine, compute_rate_hz=250.0)
    w.on_end(summary)
    return summary


@pytest.fixture
def sweep(tmp_path: Path) -> Path:
    d = tmp_path / "sweep"
    write_trial(d / "trial_s0", 0, rate=8.0, e0=50.0, status="converged", cosine=0.99)  # 50 -> 0.49 mm
    write_trial(d / "trial_s1", 1, rate=4.0, e0=50.0, status="not_converged", cosine=0.97)  # -> 7 mm
    write_trial(d / "trial_s2", 2, rate=6.0, e0=20.0, status="not_converged", cosine=0.95)  # -> 1.06 mm
    # a crashed trial: summary only (set-up failed)
    RunWriter(d / "trial_s3").on_end(TrialSummary("error", "ValueError: boom", 0, math.nan, math.nan, math.nan,
                                                  None, 0.0, 0.0, "rubber_band", "biarm", 3, traceback="Traceback"))
    (d / "trial_s4" / ".hydra").mkdir(parents=True)  # started, never finished
    return d


def test_exp_rate_recovers_a_closed_form_decay() -> None:
    t = np.arange(0, 3, 0.01)
    rate, r2 = exp_rate(t, 80.0 * np.exp(-1.7 * t))
    # the fit of an exact exponential is exact up to float rounding of log and the normal equations
    assert rate == pytest.approx(1.7, rel=1e-9) and r2 == pytest.approx(1.0, abs=1e-12)
    # fitted only down to 1 mm: the flat noise floor after that does not slow the rate
    e = np.maximum(80.0 * np.exp(-1.7 * t), 0.5)
    assert exp_rate(t, e)[0] == pytest.approx(1.7, rel=1e-9)
    assert math.isnan(exp_rate(t[:2], e[:2])[0])


@pytest.mark.parametrize(
    ("summary", "want"),
    [
        ({"status": "converged", "final_mean_error_mm": 0.99, "iterations": 9}, "converged"),
        ({"status": "not_converged", "final_mean_error_mm": 1.0, "iterations": 9}, "above_1mm"),
        ({"status": "not_converged", "final_mean_error_mm": 3.0, "iterations": 9}, "above_1mm"),
        ({"status": "not_converged", "final_mean_error_mm": 3.01, "iterations": 9}, "failed"),
        ({"status": "safety_stop", "final_mean_error_mm": 0.5, "iterations": 9}, "converged"),
        ({"status": "safety_stop", "final_mean_error_mm": None, "iterations": 9}, "error"),
        # the loop stopped on a known failure (estimator): classed by its error, as the paper does
        ({"status": "error", "final_mean_error_mm": 67.5, "iterations": 100, "traceback": ""}, "failed"),
        ({"status": "error", "final_mean_error_mm": 0.5, "iterations": 100, "traceback": "Traceback"}, "error"),
        ({"status": "error", "final_mean_error_mm": None, "iterations": 0, "traceback": ""}, "error"),
        (None, "incomplete"),
    ],
)
def test_outcome_classes_follow_the_papers_thresholds(summary: dict | None, want: str) -> None:
    rest = {"reason": "", "final_max_error_mm": None, "initial_mean_error_mm": None, "time_to_1mm_s": None,
            "duration_s": 0.1, "wall_s": 0.1}  # the summary's other required keys: not what decides the class
    assert outcome_of(None if summary is None else TrialSummary.from_dict({**rest, **summary})) == want


def test_report_numbers_match_the_trial_summaries(sweep: Path) -> None:
    result = build_report(sweep)
    df = result.trials.set_index("seed")
    for seed in (0, 1, 2):
        s = json.loads((sweep / f"trial_s{seed}" / "summary.json").read_text())
        assert df.loc[seed, "final_mean_error_mm"] == s["final_mean_error_mm"]
        assert df.loc[seed, "mean_cosine"] == s["mean_cosine"]
    assert list(df["outcome"]) == ["converged", "failed", "above_1mm", "error", "incomplete"]
    assert df.loc[0, "exp_rate_per_s"] == pytest.approx(8.0, rel=1e-9)
    assert df.loc[0, "time_to_converge_s"] == pytest.approx(0.5)
    s = result.summary
    assert (s["trials"], s["converged"], s["above_1mm"], s["failed"], s["error"], s["incomplete"]) == (5, 1, 2, 1, 1, 1)
    assert s["cosine_mean"] == pytest.approx(np.mean([0.99, 0.97, 0.95]), abs=1e-15)
    assert s["cosine_std"] == pytest.approx(np.std([0.99, 0.97, 0.95], ddof=1), abs=1e-15)
    assert "5 trials: 1 below 1 mm, 2 above 1 mm (1 failed > 3 mm), 1 errors, 1 incomplete" in result.headline


def test_report_files_are_complete_and_self_contained(sweep: Path) -> None:
    result = build_report(sweep)
    for name in ("fig_final_error.png", "fig_error_curves.png", "fig_repeatability.png", "fig_shapes.png"):
        assert (result.out_dir / name).stat().st_size > 1000
    md = result.markdown.read_text()
    assert "Table II" in md and "ValueError: boom" in md and "![Final mean error per trial](fig_final_error.png)" in md
    html = result.html.read_text()
    assert html.count("data:image/png;base64,") == 4 and "src='fig_" not in html
    b64 = html.split("data:image/png;base64,")[1].split("'")[0]
    assert base64.b64decode(b64)[:8] == b"\x89PNG\r\n\x1a\n"
    timing = md.split("## Loop timing per phase")[1]
    # 3 traces x 49 cycles after the first, 2.0 ms each; the first cycles apart
    assert "| jacobian | 2.000 | 2.000 | 2.000 | 2.000 | 147 | 2.000 | 2.000 |" in timing


def test_per_trial_table_round_trips_through_csv_and_parquet(sweep: Path) -> None:
    result = build_report(sweep)
    back_pq = pd.read_parquet(result.parquet)
    pd.testing.assert_frame_equal(back_pq, result.trials)
    back_csv = pd.read_csv(result.csv)
    np.testing.assert_array_equal(back_csv["final_mean_error_mm"].to_numpy(), result.trials["final_mean_error_mm"])


def test_repeatability_figure_only_when_trials_share_a_target(tmp_path: Path) -> None:
    d = tmp_path / "s"
    write_trial(d / "trial_s0", 0, 8.0, 50.0, "converged", 0.99, target=TARGET)
    write_trial(d / "trial_s1", 1, 8.0, 50.0, "converged", 0.99, target=[[0.0, 0.1, 0.0]] * 3)
    result = build_report(d)
    assert not (result.out_dir / "fig_repeatability.png").exists()


def test_report_cli_one_and_several_sweeps(sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert report_main([str(sweep)]) == 0
    assert "report.html" in capsys.readouterr().out
    other = tmp_path / "other"
    write_trial(other / "trial_s0", 0, 8.0, 50.0, "converged", 0.98)
    assert report_main([str(sweep), str(other), "--out", str(tmp_path / "cmp")]) == 0
    out = capsys.readouterr().out
    table = pd.read_csv(tmp_path / "cmp" / "comparison.csv")
    assert list(table["sweep"]) == ["sweep", "other"] and list(table["trials"]) == [5, 1]
    assert list(table["converged"]) == [1, 1]
    # one Table II column per battery: the two sweeps are never pooled
    assert "ours (rubber_band, sweep)" in out and "ours (rubber_band, other)" in out and (tmp_path / "cmp" / "comparison.html").exists()


def test_report_cli_refuses_what_is_not_a_directory(tmp_path: Path) -> None:
    from dloctl.errors import ConfigError

    with pytest.raises(ConfigError, match="is not a directory"):
        report_main([str(tmp_path / "missing")])


def test_watcher_and_bar_count_trials_by_state(sweep: Path) -> None:
    names = [f"trial_s{i}" for i in range(6)]  # trial_s5 not started
    c = SweepWatcher(sweep, names).poll()
    assert (c.total, c.done, c.running, c.converged, c.above_1mm, c.failed, c.error) == (6, 4, 1, 1, 1, 1, 1)
    bar = ProgressBar(6, already_done=2, stream=io.StringIO(), tty=False, width=6)
    line = bar.render(c, elapsed_s=30.0)
    # 2 trials finished in 30 s this session, 2 remain: ETA 30 s
    assert line == "[####..] 4/6 done, 1 running | converged 1, >1 mm 1, failed 1, error 1 | 0:30 ETA 0:30"
    assert bar.render(Counts(total=6), 0.0).endswith("ETA --")
    assert format_duration(3725) == "1:02:05"


def test_report_of_some_seeds_counts_only_those(sweep: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A sweep directory keeps every seed range run into it; ``seeds=`` (and dloctl sweep's own report,
    over the seeds it was given) counts only the trials asked for, not the larger set on disk."""
    result = build_report(sweep, seeds=[0, 1])
    assert list(result.trials["seed"]) == [0, 1] and result.summary["trials"] == 2
    assert report_main([str(sweep), "seeds=0-2"]) == 0
    assert "sweep: 3 trials: 1 below 1 mm, 2 above 1 mm" in capsys.readouterr().out
    from dloctl.errors import ConfigError

    with pytest.raises(ConfigError, match="holds no trial of seeds 7-9"):
        build_report(sweep, seeds=[7, 8, 9])


def test_report_of_a_sweep_name_without_its_overrides_hash_names_the_hashed_one(tmp_path: Path) -> None:
    """`dloctl sweep battery=biarm35 object=steel_cable task.timeout_s=20` writes biarm35_steel_cable_<hash>;
    `dloctl report runs/sweeps/biarm35_steel_cable` then says where it is and with which overrides."""
    from dloctl.errors import ConfigError

    hashed = tmp_path / "biarm35_steel_cable_0123abcd"
    hashed.mkdir()
    (hashed / "sweep.json").write_text(json.dumps({"battery": "biarm35", "user_overrides": ["task.timeout_s=20"]}))
    with pytest.raises(ConfigError, match=r"gets a hash of them in its name: .*biarm35_steel_cable_0123abcd \(task.timeout_s=20\)"):
        report_main([str(tmp_path / "biarm35_steel_cable")])


def test_timing_keeps_the_first_cycle_apart(tmp_path: Path) -> None:
    """The first cycle (numba compilation, the t = 0 search) is not in the per-phase statistics: a
    900 ms first Jacobian leaves the max at 2 ms and shows as the first-cycle columns."""
    from dloctl.sweep.collect import load_sweep
    from dloctl.sweep.metrics import timing_table

    d = tmp_path / "s"
    write_trial(d / "trial_s0", 0, 8.0, 50.0, "converged", 0.99, first_jacobian_ms=900.0)
    write_trial(d / "trial_s1", 1, 8.0, 50.0, "converged", 0.99, first_jacobian_ms=500.0)
    row = timing_table(load_sweep(d)).loc["jacobian"]
    assert (row["max_ms"], row["cycles"]) == (2.0, 98)
    assert (row["first_cycle_median_ms"], row["first_cycle_max_ms"]) == (700.0, 900.0)


def test_a_pause_is_a_span_of_the_trace_and_shaded_in_the_time_figures(tmp_path: Path) -> None:
    from dloctl.sweep import figures
    from dloctl.sweep.collect import load_sweep

    d = tmp_path / "s"
    write_trial(d / "trial_s0", 0, 8.0, 50.0, "converged", 0.99, paused=range(10, 20))
    sweep = load_sweep(d)
    assert figures.paused_spans(sweep.trials[0].trace) == [(0.1, 0.2)]  # rows 10-19 paused, 20 runs again (dt 0.01)
    assert figures.paused_spans(load_sweep(d, [0]).trials[0].trace.iloc[:15]) == [(0.1, 0.14)]  # still paused at the end
