"""The report as a researcher reads it (issue 18): the paper's matching experiment, Table II per battery,
one format per column, figures' axes and legends, and how to make the runs again."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
from test_sweep_report import write_trial

from dloctl.sweep import figures
from dloctl.sweep.paper import EXPERIMENTS, experiment_for, seed_ranges
from dloctl.sweep.render import column_format, fmt
from dloctl.sweep.report import build_report, compare


def _sweep(d: Path, battery: str | None, kind: str = "seeds", seeds: tuple[int, ...] = (0, 1), cosines: tuple[float, ...] = (0.99, 0.97),
           task: str = "biarm") -> Path:
    for seed, cos in zip(seeds, cosines, strict=True):
        write_trial(d / f"trial_s{seed}", seed, rate=8.0, e0=50.0, status="converged", cosine=cos)
        if task != "biarm":  # the writer's trials are bi-arm; a single-arm battery's say so in setup and summary
            for name in ("setup.json", "summary.json"):
                p = d / f"trial_s{seed}" / name
                p.write_text(p.read_text().replace('"biarm"', f'"{task}"'))
    if battery is not None:
        meta = {"battery": battery, "kind": kind, "description": "bi-arm shape control, 35 random attainable targets",
                "object": "rubber_band", "overrides": ["task=biarm", "ui=none", "object=rubber_band", "task.timeout_s=20"],
                "launcher": [], "seeds": list(seeds), "dloctl_version": "0.1.0",
                "reference": {"seed": 0} if kind == "repeatability" else None}
        (d / "sweep.json").write_text(json.dumps(meta))
    return d


def test_each_battery_is_compared_with_its_experiment_and_a_subset_says_so(tmp_path: Path) -> None:
    md = build_report(_sweep(tmp_path / "b", "biarm35")).markdown.read_text()
    assert "a subset: 2 of the battery's 35 trials (seeds 0-1; the battery's are 0-34)" in md
    assert "35 random attainable targets" not in md  # the battery's description is not claimed for a subset
    assert "Paper, experiment 1 (section V-A" in md and "span its three objects" in md
    assert "| below 1 mm | 2 | 29 | 1.000 | 0.829 |" in md  # ours vs the paper's 29 of 35, and the shares
    assert "6 of 35" not in md

    md = build_report(_sweep(tmp_path / "r", "repeatability", kind="repeatability")).markdown.read_text()
    assert "Paper, experiment 2 (section V-B" in md and "4 of 5 below 1 mm" in md and "experiment 1" not in md
    assert "| below 1 mm | 2 | 4 |" in md

    md = build_report(_sweep(tmp_path / "s", "single_arm", task="single_arm")).markdown.read_text()
    assert "Paper, experiment 3 (section V-C" in md and "no count of tests and no final error are given" in md

    one = tmp_path / "b" / "trial_s0"
    md = build_report(one, tmp_path / "one_report").markdown.read_text()
    assert "One run directory" in md and "Not a battery" in md and "Paper, experiment" not in md


def test_experiment_mapping_and_seed_ranges() -> None:
    assert experiment_for({}, {"biarm"}) is None
    assert experiment_for({"battery": "x", "kind": "repeatability"}, {"biarm"}) is EXPERIMENTS[2]
    assert experiment_for({"battery": "x", "kind": "seeds"}, {"single_arm"}) is EXPERIMENTS[3]
    assert experiment_for({"battery": "x", "kind": "seeds"}, {"biarm", "single_arm"}) is EXPERIMENTS[1]
    e1 = EXPERIMENTS[1]
    assert (e1.trials, e1.below_1mm, e1.above_1mm, e1.failed) == (35, 29, 6, 4) and e1.below_1mm + e1.above_1mm == e1.trials
    assert seed_ranges([5, 0, 1, 2, 7, 8]) == "0-2, 5, 7-8"


def test_table_ii_never_pools_batteries_and_counts_trials_without_a_cosine(tmp_path: Path) -> None:
    a = _sweep(tmp_path / "a", "biarm35", cosines=(0.99, 0.97))
    b = _sweep(tmp_path / "b", "repeatability", kind="repeatability", cosines=(0.95, math.nan))
    c = _sweep(tmp_path / "c", "biarm35", seeds=(2,), cosines=(0.98,))
    _, cos, doc = compare([a, b, c])
    assert list(cos.columns) == ["ours (biarm35, rubber_band)", "ours (repeatability, rubber_band)", "paper (rubber_band)",
                                 "paper (ARAP-SS)"]
    ours = cos["ours (biarm35, rubber_band)"]  # the two biarm35 sweeps of one object share a column
    assert ours["mean"] == pytest.approx((0.99 + 0.97 + 0.98) / 3) and ours["trials with a cosine"] == 3
    rep = cos["ours (repeatability, rubber_band)"]
    assert rep["mean"] == 0.95 and rep["trials with a cosine"] == 1 and rep["trials without a cosine"] == 1
    assert tuple(cos["paper (ARAP-SS)"][["mean", "std"]]) == (0.8483, 0.0379)
    assert "| trials without a cosine | 0 | 1 | — | — |" in doc.markdown(tmp_path)
    md = build_report(b).markdown.read_text()
    assert "no cosine: 1 such trials here" in md and "| trials without a cosine | 1 |" in md


def test_tables_show_integers_as_integers_one_format_per_column_and_no_duplicate_column(tmp_path: Path) -> None:
    result = build_report(_sweep(tmp_path / "s", "biarm35"))
    back = pd.read_parquet(result.parquet)
    for col in ("iterations", "snaps", "seed", "fold_guard_cycles"):
        assert str(back[col].dtype) == "Int64", col
    md = result.markdown.read_text()
    trials = md.split("## Trials")[1].split("## Figures")[0]
    header = next(line for line in trials.splitlines() if line.startswith("| seed"))
    assert "| outcome |" in header and "status" not in header  # one column: the status only where it says more
    row = next(line for line in trials.splitlines() if line.startswith("| 0 |")).split(" | ")
    cols = header.strip("| ").split(" | ")
    assert row[cols.index("iterations")] == "50" and row[cols.index("final_mean_error_mm")] == f"{50 * math.exp(-8 * 0.49):.3f}"
    assert row[cols.index("mean_cosine")] == "0.9900" and row[cols.index("snaps")] == "—"
    timing = md.split("## Loop timing per phase")[1]
    assert "| jacobian | 2.000 | 2.000 | 2.000 | 2.000 | 100 |" in timing  # 2 traces x 50 cycles: an integer count
    html = result.html.read_text()
    assert html.count("<div class='wide'><table>") == html.count("<table>") > 0  # every table scrolls inside the page
    # one format per column whatever the values
    assert column_format("x", pd.Series([0.1, 2.0, 4.0])) == ".3f" and column_format("n", pd.Series([1, 2])) == "d"
    assert column_format("x", pd.Series([2.017e4, 3.0])) == ".0f" and column_format("x", pd.Series([3e7])) == ".3e"
    assert fmt(2.017e4, "d") == "20170" and fmt(pd.NA) == "—" and fmt(float("nan"), ".3f") == "—"


def test_report_says_how_to_make_its_runs_again(tmp_path: Path) -> None:
    d = _sweep(tmp_path / "s", "biarm35")
    md = build_report(d).markdown.read_text()
    repro = md.split("## Reproducing this report")[1]
    assert "Report built by dloctl 0.1.0" in repro and "Trials run by dloctl 0.1.0" in repro
    assert "Overrides of every trial: task=biarm ui=none object=rubber_band task.timeout_s=20." in repro
    # the battery's own overrides are not repeated; the user's are
    assert "dloctl sweep battery=biarm35 object=rubber_band seeds=0-1 task.timeout_s=20 --out NEW_DIR" in repro
    assert f"dloctl report {d}" in repro


@pytest.fixture
def captured(monkeypatch: pytest.MonkeyPatch) -> Any:
    """The figures the report draws, kept open for inspection (closed after the test)."""
    figs: list[Any] = []

    def save(fig: Any, path: Path, rect: Any = None) -> Path:
        fig.tight_layout(rect=rect)
        fig.savefig(path, dpi=figures.DPI)
        figs.append(fig)
        return path

    monkeypatch.setattr(figures, "_save", save)
    yield figs
    for f in figs:
        figures.plt.close(f)


def test_figures_final_error_linear_from_zero_and_legends_name_every_mark(tmp_path: Path, captured: list[Any]) -> None:
    d = _sweep(tmp_path / "s", "biarm35")
    write_trial(d / "trial_s2", 2, rate=4.0, e0=50.0, status="not_converged", cosine=0.97)  # 7 mm: failed
    build_report(d)
    bars, curves, shapes = captured[0].axes[0], captured[1].axes[0], captured[-1]
    assert bars.get_yscale() == "linear" and bars.get_ylim()[0] == 0.0
    assert {t.get_text() for t in bars.get_legend().get_texts()} == {"1 mm", "3 mm (failed above)", "below 1 mm",
                                                                     "failed (> 3 mm)"}
    assert sorted(line.get_ydata()[0] for line in bars.get_lines()) == [1.0, 3.0]
    assert {t.get_text() for t in curves.get_legend().get_texts()} == {"one trial: below 1 mm", "one trial: failed (> 3 mm)",
                                                                       "1 mm"}
    ax3 = shapes.axes[0]
    assert (ax3.get_xlabel(), ax3.get_ylabel(), ax3.get_zlabel()) == ("x [mm]", "y [mm]", "z [mm]")
    names = {t.get_text() for t in shapes.legends[0].get_texts()}
    assert names == {"initial shape (true object, t = 0)", "final shape (true object, at the end)", "desired shape",
                     "target marker points", "measured markers at the end"}
    # shapes are drawn in mm: the writer's shape runs 0..0.4 m in x
    assert max(max(line.get_data_3d()[0]) for line in ax3.get_lines()) == pytest.approx(400.0)
