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
    assert "| below 1 mm (mean over the markers) | 2 | 29 | 1.000 | 0.829 |" in md  # ours vs the paper's 29 of 35, and the shares
    assert "6 of 35" not in md

    md = build_report(_sweep(tmp_path / "r", "repeatability", kind="repeatability")).markdown.read_text()
    assert "Paper, experiment 2 (section V-B" in md and "4 of 5 below 1 mm" in md and "experiment 1" not in md
    assert "| below 1 mm (mean over the markers) | 2 | 4 |" in md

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
    assert "| jacobian | 2.000 | 2.000 | 2.000 | 2.000 | 98 | 2.000 | 2.000 |" in timing  # 2 traces x 49 cycles after the first: an integer count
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
    bars, curves, shapes = captured[0].axes[0], captured[1], captured[-1]
    assert bars.get_yscale() == "linear" and bars.get_ylim()[0] == 0.0
    assert {t.get_text() for t in bars.get_legend().get_texts()} == {"1 mm", "3 mm (failed above)", "below 1 mm",
                                                                     "failed (> 3 mm)"}
    assert sorted(line.get_ydata()[0] for line in bars.get_lines()) == [1.0, 3.0]
    # error curves: small multiples, one panel per trial named by its seed, shared log axis, one legend
    assert {t.get_text() for t in curves.legends[0].get_texts()} == {"below 1 mm", "failed (> 3 mm)", "1 mm"}
    panels = [ax for ax in curves.axes if ax.get_visible()]
    assert [ax.get_title().split(":")[0] for ax in panels] == ["seed 0", "seed 1", "seed 2"]
    assert panels[2].get_title() == f"seed 2: {50 * math.exp(-4 * 0.49):.2f} mm" and panels[0].get_yscale() == "log"
    # the shape panels always include the worst trials (here seed 2, 7 mm, and the next worst)
    titles = [ax.get_title() for ax in shapes.axes]
    assert any(t.startswith("worst: seed 2: failed") for t in titles) and sum(t.startswith("worst: ") for t in titles) == 2
    ax3 = shapes.axes[0]
    assert (ax3.get_xlabel(), ax3.get_ylabel(), ax3.get_zlabel()) == ("x [mm]", "y [mm]", "z [mm]")
    names = {t.get_text() for t in shapes.legends[0].get_texts()}
    assert names == {"initial shape (true object, t = 0)", "final shape (true object, at the end)", "desired shape",
                     "target marker points", "measured markers at the end"}
    # shapes are drawn in mm: the writer's shape runs 0..0.4 m in x
    assert max(max(line.get_data_3d()[0]) for line in ax3.get_lines()) == pytest.approx(400.0)


def _object_sweep(d: Path, obj: str, statuses: dict[int, tuple[str, float]]) -> Path:
    """A biarm35 sweep of ``obj``: seed -> (status, rate); each trial's files name the object."""
    for seed, (status, rate) in statuses.items():
        write_trial(d / f"trial_s{seed}", seed, rate=rate, e0=50.0, status=status, cosine=0.98)
        for name in ("setup.json", "summary.json"):
            p = d / f"trial_s{seed}" / name
            p.write_text(p.read_text().replace('"rubber_band"', f'"{obj}"'))
    (d / "sweep.json").write_text(json.dumps({"battery": "biarm35", "kind": "seeds", "object": obj, "seeds": list(statuses)}))
    return d


def test_report_of_the_three_objects_pools_them_into_one_row_beside_the_paper(tmp_path: Path, captured: list[Any]) -> None:
    """`dloctl report A B C` over one bi-arm battery's three objects: one pooled row (the paper's 35 tests
    span its three objects) beside experiment 1, instead of its count repeated per object; a figure."""
    from dloctl.sweep.report_cli import main as report_main

    fast, slow = ("converged", 9.0), ("not_converged", 4.0)  # 50 mm -> 0.61 mm; -> 7.0 mm (failed)
    dirs = [_object_sweep(tmp_path / "band", "rubber_band", {0: fast, 1: fast}),
            _object_sweep(tmp_path / "steel", "steel_cable", {0: fast, 1: slow}),
            _object_sweep(tmp_path / "sheathed", "sheathed_cable", {0: fast, 1: fast})]
    _, _, doc = compare(dirs, out_dir=tmp_path / "cmp")
    md = doc.markdown(tmp_path / "cmp")
    table = compare(dirs)[0]
    pooled = table[table["sweep"] == "pooled: biarm35"].iloc[0]
    assert (pooled["trials"], pooled["converged"], pooled["above_1mm"], pooled["failed"]) == (6, 5, 1, 1)
    assert pooled["below_1mm_every_marker"] == 5  # the writer's max is 1.2 x the mean: 0.73 mm for the fast trials
    assert pooled["paper"] == "exp. 1: 29 / 35 below 1 mm (pooled, as ours)"
    assert list(table["paper"][:3]) == ["exp. 1: see the pooled row"] * 3  # not the 35-test count per object
    assert "## Pooled over the objects (biarm35), compared with the paper's experiment 1" in md
    assert "| below 1 mm (mean over the markers) | 5 | 2 | 1 | 2 | 29 |" in md  # pooled, each object, the paper
    assert "| below 1 mm, the other reading of the paper's count | 5 | 2 | 1 | 2 | 25 |" in md
    assert "read as 29 of 35 below 1 mm" in md and "gives 25 of 35" in md
    assert "![Final mean error per trial, one row per object](fig_pooled_biarm35.png)" in md
    fig = captured[-1]
    assert [ax.get_title() for ax in fig.axes] == ["rubber_band: 2/2 below 1 mm", "steel_cable: 1/2 below 1 mm",
                                                   "sheathed_cable: 2/2 below 1 mm"]
    assert len({ax.get_ylim() for ax in fig.axes}) == 1  # one axis for all three rows
    assert report_main([str(d) for d in dirs]) == 0


def test_shape_panels_always_include_the_worst_trials() -> None:
    import numpy as np

    err = np.linspace(0.2, 0.9, 35)
    err[[4, 17, 30]] = [40.0, 12.0, 25.0]
    df = pd.DataFrame({"final_mean_error_mm": err})
    worst, pick = figures.shape_sample(df, list(range(35)), 6)
    assert worst == {4, 17, 30} and len(pick) == 6 and worst <= set(pick)
    df["shape_error_max_mm"] = np.where(np.arange(35) == 8, 60.0, 1.0)  # the whole shape known: ranked by its max
    assert 8 in figures.shape_sample(df, list(range(35)), 6)[0]


def test_a_pause_is_shaded_in_every_time_figure(tmp_path: Path, captured: list[Any]) -> None:
    """One trial paused for rows 10-19 (t 0.10-0.20 s): shaded in its own error-curve panel (and named in
    the legend) and, in the repeatability overlay where trials share the axis, shaded and named as its."""
    d = tmp_path / "s"
    write_trial(d / "trial_s0", 0, rate=8.0, e0=50.0, status="converged", cosine=0.99)
    write_trial(d / "trial_s1", 1, rate=8.0, e0=50.0, status="converged", cosine=0.99, paused=range(10, 20))
    build_report(d)
    curves, repeat = captured[1], captured[2]
    panels = [ax for ax in curves.axes if ax.get_visible()]
    assert [len(ax.patches) for ax in panels] == [0, 1]  # the span, in seed 1's panel only
    assert "paused" in {t.get_text() for t in curves.legends[0].get_texts()}
    overlay = repeat.axes[0]
    assert len(overlay.patches) == 1 and "seed 1: paused" in overlay.get_legend_handles_labels()[1]
