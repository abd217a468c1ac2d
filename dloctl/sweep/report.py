"""Build a sweep's report from its run directories alone: tables, the paper's summary, figures.

Written to ``<sweep>/report/``: ``report.md`` (figures linked), ``report.html`` (self-contained, figures
embedded), ``trials.csv`` and ``trials.parquet`` (the per-trial table), ``fig_*.png``. Several sweeps
give one comparison table (:func:`compare`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from dloctl.loop.shape_error import SHAPE_ERROR_NODES
from dloctl.sweep import figures
from dloctl.sweep.collect import SweepRuns, load_sweep
from dloctl.sweep.conditions import conditions_sentence
from dloctl.sweep.metrics import (
    COSINE_ROWS,
    OBJECT_ORDER,
    OUTCOME_CLASSES,
    REALTIME_GOALS,
    SHAPE_GOAL_MM,
    column_median,
    cosine_table,
    paper_summary,
    realtime_table,
    summary_row,
    timing_table,
    trials_table,
)
from dloctl.sweep.paper import EXPERIMENTS, comparison, experiment_for, pooled_comparison, seed_ranges
from dloctl.sweep.provenance import provenance_of
from dloctl.sweep.render import Doc

__all__ = ["ReportResult", "build_report", "compare", "headline", "warnings_of", "RATES_NOTE", "shown_trials"]

RATES_NOTE = ("Rates: compute_rate_hz is 1000 / the median compute time of a cycle that took a shape step (the "
              "cycle without the robot step); cycle_rate_hz is iterations / the loop clock's duration (simulated "
              "time in simulation), the control rate the loop ran at; wall_rate_hz is iterations / wall-clock "
              "seconds. Summaries written before these names have loop_rate_hz, read as compute_rate_hz.")

TRIAL_COLUMNS = ["seed", "outcome", "initial_error_mm", "final_mean_error_mm", "final_max_error_mm",
                 "iterations", "time_to_1mm_s", "time_to_converge_s", "exp_rate_per_s", "exp_fit_r2",
                 "mean_cosine", "stiffness_scale", "fold_guard_cycles", "fold_barrier_cycles", "snaps", "compute_rate_hz", "cycle_rate_hz",
                 "wall_rate_hz", "wall_s"]


SUMMARY_LABELS = {
    "trials": "trials", "converged": "below 1 mm", "above_1mm": "above 1 mm (failed included)",
    "failed": "failed (> 3 mm)", "error": "error (crashed or set-up failed)", "incomplete": "incomplete (no summary, or interrupted)",
    "corrupt": "corrupt (summary or trace does not check)",
    "final_error_mean_mm": "final mean error, mean over trials [mm]",
    "final_error_median_mm": "final mean error, median [mm]", "final_error_max_mm": "final mean error, max [mm]",
    "max_below_1mm": "below 1 mm at every marker too (final per-point max)", "final_max_median_mm": "final per-point max, median [mm]",
    "cosine_mean": "cosine similarity, mean", "cosine_std": "cosine similarity, std (ddof 1)",
    "with_cosine": "trials with a cosine", "without_cosine": "trials without a cosine (markers never moved 3 mm in 10 cycles)",
    "time_to_1mm_median_s": "time to 1 mm, median [s]", "exp_rate_median_per_s": "exponential rate, median [1/s]",
    "snapped": "trials with a snap-through (simulation)",
}
SUMMARY_FORMATS = {"final_error_mean_mm": ".3f", "final_max_median_mm": ".3f", "final_error_median_mm": ".3f", "final_error_max_mm": ".3f",
                   "cosine_mean": ".4f", "cosine_std": ".4f", "time_to_1mm_median_s": ".2f", "exp_rate_median_per_s": ".3f"}
# the status a trial's outcome implies; the trials table writes the status only where it says more
_USUAL_STATUS = {"converged": "converged", "above_1mm": "not_converged", "failed": "not_converged", "error": "error",
                 "incomplete": "incomplete", "corrupt": "corrupt"}


def shown_trials(df: pd.DataFrame) -> pd.DataFrame:
    """The trials table as the report shows it: :data:`TRIAL_COLUMNS`, with one ``outcome`` column that
    carries the loop's status in brackets where it is not the usual one for that outcome (e.g.
    ``converged (safety_stop)``); trials.csv / .parquet keep ``outcome`` and ``status`` apart."""
    out = df[TRIAL_COLUMNS].copy()
    out["outcome"] = [o if _USUAL_STATUS.get(o) == st else f"{o} ({st})" for o, st in zip(df["outcome"], df["status"], strict=True)]
    return out


@dataclass
class ReportResult:
    out_dir: Path
    markdown: Path
    html: Path
    csv: Path
    parquet: Path
    trials: pd.DataFrame
    summary: dict[str, Any]
    headline: str
    warnings: list[str]


def warnings_of(sweep: SweepRuns) -> list[str]:
    """One line per corrupt trial: which and why (what :func:`build_report` and :func:`compare` warn)."""
    return [f"warning: {t.path}: corrupt, not counted: {'; '.join(t.problems)}" for t in sweep.trials if t.corrupt]


def headline(name: str, s: dict[str, Any]) -> str:
    cos = (f"cosine {s['cosine_mean']:.4f} ± {s['cosine_std']:.4f}" if math.isfinite(s["cosine_std"])
           else f"cosine {s['cosine_mean']:.4f}")
    extra = f", {s['incomplete']} incomplete" if s["incomplete"] else ""
    extra += f", {s['corrupt']} corrupt" if s.get("corrupt") else ""
    return (f"{name}: {s['trials']} trials: {s['converged']} below 1 mm, {s['above_1mm']} above 1 mm "
            f"({s['failed']} failed > 3 mm), {s['error']} errors{extra}; {cos}")


def _describe(sweep: SweepRuns, seeds: list[int]) -> str:
    m = sweep.meta
    if not m:
        if len(sweep.trials) == 1 and sweep.trials[0].path == sweep.path:
            return f"One run directory, {sweep.path} (not a battery)."
        return f"Run directories in {sweep.path} (no sweep.json: battery unknown)."
    name, kind = m.get("battery"), m.get("kind")
    full = _battery_seeds(str(name))
    subset = full is not None and set(seeds) != set(full)
    what = (f"a subset: {len(seeds)} of the battery's {len(full)} trials (seeds {seed_ranges(seeds)}; the battery's are "
            f"{seed_ranges(full)})" if subset and full is not None else f"{m.get('description', '')}")
    if kind == "repeatability":
        ref = (m.get("reference") or {}).get("seed")
        what += f"; the target is reference seed {ref}'s"
    return f"Battery {name} ({kind}), {what}. Object {m.get('object')}, {len(seeds)} trials (seeds {seed_ranges(seeds)})."


def _battery_seeds(name: str) -> list[int] | None:
    """The seeds of the battery file ``name`` as it is now (None when it cannot be read)."""
    from dloctl.errors import ConfigError
    from dloctl.sweep.battery import load_battery

    try:
        return load_battery(name).seed_list()
    except (ConfigError, OSError):
        return None


def _no_cosine(df: pd.DataFrame) -> pd.Series:
    """The trials that ran to an end without a cosine (the ones Table II counts apart)."""
    if not len(df):
        return pd.Series(dtype=bool)
    return df["outcome"].isin(OUTCOME_CLASSES) & df["mean_cosine"].isna()


def _named(rows: pd.DataFrame, limit: int = 12) -> str:
    """``seed 3, seed 7, ...`` naming ``rows`` by seed (and object, when several), '' when none."""
    if not len(rows):
        return ""
    several = "object" in rows and rows["object"].nunique() > 1
    names = [f"{r['object']} seed {r['seed']}" if several else f"seed {r['seed']}" for _, r in rows.iterrows()]
    more = f", and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def _in_brackets(text: str) -> str:
    return f" ({text})" if text else ""


def _seeds(sweep: SweepRuns) -> list[int]:
    return sorted({t.seed for t in sweep.trials if t.seed is not None})


def _tasks(df: pd.DataFrame) -> set[str]:
    return {str(t) for t in df["task"] if t} if len(df) and "task" in df else set()


def build_report(sweep_dir: str | Path, out_dir: str | Path | None = None, seeds: Sequence[int] | None = None) -> ReportResult:
    """The report of ``sweep_dir`` (its trials of ``seeds`` when given) in ``out_dir`` (default
    ``<sweep>/report``)."""
    sweep = load_sweep(sweep_dir, seeds)
    out = Path(out_dir) if out_dir is not None else sweep.path / "report"
    out.mkdir(parents=True, exist_ok=True)
    df = trials_table(sweep)
    s = paper_summary(df) if len(df) else paper_summary(pd.DataFrame(columns=["outcome", "status"] + TRIAL_COLUMNS))
    line = headline(sweep.name, s)
    ref_shape = (sweep.meta.get("reference") or {}).get("target_shape")
    seeds = _seeds(sweep)
    single = len(sweep.trials) == 1 and sweep.trials[0].path == sweep.path
    objects = sorted({str(o) for o in df["object"] if o}) if len(df) else []

    doc = Doc(f"dloctl sweep report: {sweep.name}")
    doc.p(_describe(sweep, seeds))
    _summary_sections(doc, sweep, df, s)
    doc.h("Compared with the paper")
    text, table = comparison(None if single else experiment_for(sweep.meta, _tasks(df)), s, objects, conditions_sentence([sweep]))
    doc.p(text)
    if table is not None:
        doc.table(table, index=True)
    _table_sections(doc, sweep, df, s)
    _trial_sections(doc, sweep, df)
    _figure_section(doc, sweep, df, s, out, ref_shape)
    _provenance_section(doc, sweep, seeds, single)

    md, html_path, csv, parquet = out / "report.md", out / "report.html", out / "trials.csv", out / "trials.parquet"
    md.write_text(doc.markdown(out), encoding="utf-8")
    html_path.write_text(doc.html(), encoding="utf-8")
    df.to_csv(csv, index=False)
    df.to_parquet(parquet, index=False)
    return ReportResult(out, md, html_path, csv, parquet, df, s, line, warnings_of(sweep))


def _summary_sections(doc: Doc, sweep: SweepRuns, df: pd.DataFrame, s: dict[str, Any]) -> None:
    """The report's summary (the paper's counts), how a trial ends, and the whole shape where it is known."""
    doc.h("Summary (paper section V)")
    doc.p(f"Of {s['trials']} trials, {s['above_1mm']} ended with a final mean error above 1 mm and "
          f"{s['failed']} of those failed (final error > 3 mm); {s['converged']} ended below 1 mm. "
          f"{s['error']} trials crashed (error: a traceback, or set-up failed), {s['incomplete']} have no final "
          f"summary (not run, running, killed or interrupted) and {s['corrupt']} are corrupt (their summary or trace "
          f"does not check); they are not counted as outcomes. A trial the loop stopped on a known failure (e.g. the "
          f"estimator found no equilibrium) is classed by its final error, as the paper counts it. Trials without a cosine "
          f"(markers never moved 3 mm within 10 cycles; not in Table II's mean): {_named(df[_no_cosine(df)]) or 'none'}.")
    doc.table(pd.DataFrame({"value": [s[k] for k in SUMMARY_LABELS]}, index=list(SUMMARY_LABELS.values())),
              index=True, row_formats={SUMMARY_LABELS[k]: SUMMARY_FORMATS.get(k, "d") for k in SUMMARY_LABELS})
    tol = next((t.setup.tolerance_mm for t in sweep.trials if t.setup is not None and math.isfinite(t.setup.tolerance_mm) and t.setup.tolerance_mm), math.nan)
    tol_text = f"{tol:g} mm" if math.isfinite(tol) else "task.tolerance_mm"
    doc.p(f"How a trial ends: converged when the mean marker error stays below {tol_text} for the task's window of "
          "iterations (task.tolerance_mm, task.window); not converged on the timeout, the iteration limit or a stall; "
          "safety stop when the supervisor or the robot stops it. The per-point maximum beside the mean: median "
          f"final max {column_median(df, 'final_max_error_mm'):.3f} mm. Simulated conditions (true object vs the "
          "controller's model, marker noise, model errors) are in each trial's config.yaml and setup.json "
          "(object_truth); the paper's figures are hardware.")
    if len(df) and "shape_error_max_mm" in df and df["shape_error_max_mm"].notna().any():
        doc.h("The whole shape")
        doc.p(f"Where the target shape is known (simulation), the final rod against it, node-wise over {SHAPE_ERROR_NODES} "
              f"nodes: median max {s['shape_max_median_mm']:.2f} mm, {s['shape_within_5mm']} of {s['with_shape']} trials "
              f"within {SHAPE_GOAL_MM:g} mm everywhere. The markers reaching their targets does not bring the rest of the rod there "
              "(controller.shape_gain, README).")
        doc.table(df[["trial", "final_mean_error_mm", "shape_error_mean_mm", "shape_error_max_mm"]].sort_values(
            "shape_error_max_mm", ascending=False).head(10), index=False)


def _table_sections(doc: Doc, sweep: SweepRuns, df: pd.DataFrame, s: dict[str, Any]) -> None:
    """Table II, the loop timing per phase and, for real-time trials, their timing."""
    if len(df):
        doc.h("Cosine similarity (Table II layout)")
        doc.p("Mean over trials of each trial's mean cosine similarity between predicted and measured "
              "control-point motion, and the inter-trial standard deviation (ddof 1), over the trials that ran to an "
              "end (below 1 mm, above, failed). A trial whose markers never moved 3 mm within a 10-cycle window has "
              f"no cosine: {s['without_cosine']} such trials here{_in_brackets(_named(df[_no_cosine(df)]))}, counted in the last row, not in "
              "the mean. The paper's columns are its Table II: its three objects over all its tests, and the ARAP-SS method.")
        doc.table(cosine_table(df), index=True, row_formats=COSINE_ROWS)
    timing = timing_table(sweep)
    if len(timing):
        doc.h("Loop timing per phase")
        doc.p("From the trace's t_<phase>_ms columns, over the cycles that took a shape step, each trial's first cycle "
              "left out: it compiles the numba kernels on a fresh install and runs the t = 0 search for Γ0, so its time "
              "is in the last two columns apart (median and max over the trials).")
        doc.table(timing, index=True)
    realtime = realtime_table(sweep)
    if len(realtime):
        doc.h("Real time")
        goals = REALTIME_GOALS
        doc.p("The trials run under clock=realtime (a cell, or the twin): per trial and over all their cycles (row all: "
              "its final_mm is the largest), p99 of the loop period's deviation from dt_s, overruns, the mocap latency "
              "(exposure to receipt, the perception's stamps), the latency from a frame's exposure to the command sent "
              "in the cycle that read it (including the wait for that cycle), the skew between the arms' moves of one "
              f"cycle and libfranka's lowest control success rate. Goals: command latency p99 <= {goals['command_latency_p99_ms']:g} ms, "
              f"period jitter p99 <= {goals['period_jitter_p99_ms']:g} ms, {goals['overruns']} overruns, every trial below 1 mm.")
        doc.table(realtime, index=True)


def _trial_sections(doc: Doc, sweep: SweepRuns, df: pd.DataFrame) -> None:
    """The per-trial table, the corrupt trials and the errors."""
    doc.h("Trials")
    doc.p(RATES_NOTE + " The outcome column gives the loop's status in brackets where it is not the usual one "
          "(converged below 1 mm, not_converged above); trials.csv and trials.parquet hold both columns.")
    doc.table(shown_trials(df) if len(df) else df)
    corrupt = [t for t in sweep.trials if t.corrupt]
    if corrupt:
        doc.h("Corrupt trials")
        doc.p("Their files contradict what the run writer guarantees; nothing of them is counted. Re-running the "
              "sweep runs them again (the old directory is moved aside as <trial>.partial-<n>).")
        for t in corrupt:
            doc.p(f"{t.name}: {'; '.join(t.problems)}")
    errors = df[df["outcome"] == "error"] if len(df) else df
    if len(errors):
        doc.h("Errors")
        for _, row in errors.iterrows():
            doc.p(f"seed {row['seed']} ({row['trial']}): {row['reason']}")


def _figure_section(doc: Doc, sweep: SweepRuns, df: pd.DataFrame, s: dict[str, Any], out: Path, ref_shape: Any) -> None:
    """The figures, drawn into ``out``."""
    doc.h("Figures")
    doc.p("Final mean error per trial on a linear axis from 0 [mm] with the 1 mm and 3 mm lines (an error above the "
          "axis has its value written at the top); the mean marker error over time, one panel per trial titled by its "
          "seed and final error, coloured by outcome, on shared log and time axes; shapes in the world frame [mm] of "
          "the worst trials (largest final error, or largest node-wise whole-shape error where the target shape is "
          "known; titled worst) and of others spread over the sweep: initial and final shapes of the true (simulated) "
          "object, the desired shape, the target marker points and the markers measured at the end. A pause (the "
          "terminal UI's space) is shaded in every time figure: grey in a trial's own panel, in the trial's colour "
          "where trials share an axis; its rows are held, so the timing table (shape steps only) leaves them out.")
    title = f"{sweep.name}: {s['converged']}/{s['trials']} below 1 mm"
    doc.image(figures.final_error_bars(df, out / "fig_final_error.png", title),
              "Final mean error per trial")
    doc.image(figures.error_curves(sweep, df, out / "fig_error_curves.png", sweep.name),
              "Error over time, every trial")
    doc.image(figures.repeatability(sweep, out / "fig_repeatability.png", ref_shape),
              "Trials sharing one target: error over time and final shapes")
    doc.image(figures.shapes_3d(sweep, df, out / "fig_shapes.png", reference_shape=ref_shape),
              "Initial, final and desired shapes of a sample of trials")


def _provenance_section(doc: Doc, sweep: SweepRuns, seeds: list[int], single: bool) -> None:
    """How to make the runs and this report again."""
    doc.h("Reproducing this report")
    prov = provenance_of(sweep.path, sweep.meta, seeds, single)
    for text in prov.lines():
        if text.startswith(("Re-run", "Rebuild")):
            head, _, command = text.partition(": ")
            doc.p(head + ":")
            doc.code(command)
        else:
            doc.p(text)


def compare(sweep_dirs: Sequence[str | Path], warnings: list[str] | None = None,
            seeds: Sequence[int] | None = None, out_dir: Path | None = None) -> tuple[pd.DataFrame, pd.DataFrame, Doc]:
    """(one row per sweep, Table II with one column per battery and object, the document holding
    both); the corrupt trials' warning lines are appended to ``warnings`` when given. Trials of
    different batteries are never pooled: sweeps of the same battery and object share a column; a sweep
    without sweep.json (battery unknown) has a column of its own. Sweeps of one bi-arm battery on
    several objects are also pooled into one row beside the paper's experiment 1 (its 35 tests span its
    three objects), with a figure in ``out_dir`` when given."""
    rows, frames, loaded = [], [], []
    for d in sweep_dirs:
        sweep = load_sweep(d, seeds)
        if warnings is not None:
            warnings += warnings_of(sweep)
        df = trials_table(sweep)
        if len(df):
            battery = sweep.meta.get("battery")
            df["group"] = [f"{battery}, {o}" if battery else f"{o}, {sweep.name}" for o in df["object"]]
        frames.append(df)
        loaded.append((sweep, df))
        row = summary_row(sweep, df) if len(df) else {"sweep": sweep.name, "trials": 0}
        exp = experiment_for(sweep.meta, _tasks(df))
        row["paper"] = ("—" if exp is None else f"exp. {exp.number}: " + (
            f"{exp.below_1mm} / {exp.trials} below 1 mm" if exp.trials else "no count given"))
        rows.append(row)
    pools = _pools(loaded)
    for battery, members in pools.items():
        for r in rows:
            if r.get("battery") == battery and r["sweep"] in {m.name for m, _ in members}:
                r["paper"] = "exp. 1: see the pooled row"
        rows.append(_pooled_row(battery, members))
    table = pd.DataFrame(rows)
    for col in ("trials", "converged", "above_1mm", "failed", "error", "incomplete", "corrupt", "below_1mm_every_marker"):
        if col in table:
            table[col] = table[col].astype("Int64")
    both = [f for f in frames if len(f)]
    cos = cosine_table(pd.concat(both, ignore_index=True)) if both else pd.DataFrame()
    doc = Doc("dloctl sweep comparison")
    doc.p("Counts as in the paper: above_1mm includes the failed trials (> 3 mm); errors, incomplete and corrupt "
          "trials are counted apart. The paper column names the paper's matching experiment and its count (experiment "
          "1's 35 tests span its three objects: sweeps of one bi-arm battery on several objects are pooled into one "
          "row, compared below; experiment 3 gives no count). The rate columns are medians over the trials of each "
          "summary rate. " + RATES_NOTE + (" " + conditions_sentence([sw for sw, _ in loaded]) if loaded else ""))
    doc.table(table)
    for battery, members in pools.items():
        _pooled_section(doc, battery, members, out_dir)
    if len(cos):
        doc.h("Cosine similarity (Table II layout)")
        every = pd.concat(both, ignore_index=True)
        doc.p("One column per battery and object (trials of different batteries are never pooled), over the trials "
              "that ran to an end; trials without a cosine (markers never moved 3 mm within 10 cycles) are counted "
              "in the last row" + _in_brackets(_named(every[_no_cosine(every)]))
              + ". The paper's columns are its Table II (its objects over all its tests, and ARAP-SS).")
        doc.table(cos, index=True, row_formats=COSINE_ROWS)
    return table, cos, doc


def _pools(loaded: list[tuple[SweepRuns, pd.DataFrame]]) -> dict[str, list[tuple[SweepRuns, pd.DataFrame]]]:
    """The sweeps to pool, by battery: those whose battery is experiment 1 (bi-arm) when they cover two
    objects or more."""
    by_battery: dict[str, list[tuple[SweepRuns, pd.DataFrame]]] = {}
    for sweep, df in loaded:
        battery = sweep.meta.get("battery")
        if battery and len(df) and experiment_for(sweep.meta, _tasks(df)) is EXPERIMENTS[1]:
            by_battery.setdefault(str(battery), []).append((sweep, df))
    return {b: m for b, m in by_battery.items() if len({s.object for s, _ in m}) > 1}


def _pooled_frames(members: list[tuple[SweepRuns, pd.DataFrame]]) -> tuple[pd.DataFrame, dict[str, pd.DataFrame]]:
    """(every trial of ``members``, each object's trials), objects in the paper's order."""
    pooled = pd.concat([df for _, df in members], ignore_index=True)
    objects = sorted({str(o) for o in pooled["object"]}, key=lambda o: (OBJECT_ORDER.index(o) if o in OBJECT_ORDER else 99, o))
    return pooled, {o: pooled[pooled["object"] == o].reset_index(drop=True) for o in objects}


def _pooled_row(battery: str, members: list[tuple[SweepRuns, pd.DataFrame]]) -> dict[str, Any]:
    pooled, per_object = _pooled_frames(members)
    meta = {"battery": battery, "object": "+".join(per_object)}
    row = summary_row(SweepRuns(Path("."), f"pooled: {battery}", meta, []), pooled)
    exp = EXPERIMENTS[1]
    row["paper"] = f"exp. 1: {exp.below_1mm} / {exp.trials} below 1 mm (pooled, as ours)"
    return row


def _pooled_section(doc: Doc, battery: str, members: list[tuple[SweepRuns, pd.DataFrame]], out_dir: Path | None) -> None:
    """The pooled comparison with experiment 1: counts beside the paper's, each object's, a figure."""
    pooled, per_object = _pooled_frames(members)
    text, table = pooled_comparison(EXPERIMENTS[1], paper_summary(pooled), {o: paper_summary(d) for o, d in per_object.items()},
                                    conditions_sentence([s for s, _ in members]))
    doc.h(f"Pooled over the objects ({battery}), compared with the paper's experiment 1")
    doc.p(text)
    doc.table(table, index=True)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        s = paper_summary(pooled)
        doc.image(figures.pooled_final_error(per_object, out_dir / f"fig_pooled_{battery}.png",
                                             f"{battery}, pooled: {s['converged']}/{s['trials']} below 1 mm "
                                             f"(paper: {EXPERIMENTS[1].below_1mm}/{EXPERIMENTS[1].trials})"),
                  "Final mean error per trial, one row per object")
