"""The report's numbers: per-trial table, the paper's summary counts, Table II, loop timing.

Units: errors [mm], times [s] (simulated when the robot simulates), convergence rates [1/s], loop rates
[Hz] (three, each named for what it measures: :func:`rates`), timings [ms].
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from dloctl.loop.records import TrialSummary
from dloctl.sweep.collect import SweepRuns, TrialRun
from dloctl.sweep.outcome import CONVERGED_MM, FAILED_MM, outcome_of
from dloctl.sweep.paper import PAPER_ARAP_COSINE, PAPER_COSINE

__all__ = [
    "exp_rate",
    "trial_row",
    "trials_table",
    "paper_summary",
    "cosine_table",
    "column_median",
    "SHAPE_GOAL_MM",
    "timing_table",
    "realtime_table",
    "REALTIME_GOALS",
    "summary_row",
    "rates",
    "corrupt_row",
    "PAPER_COSINE",
    "INT_COLUMNS",
    "OUTCOME_CLASSES",
    "COSINE_ROWS",
]

# counts: integers in the table and in the parquet (nullable: NA where a trial has no value)
INT_COLUMNS = ("seed", "iterations", "held_cycles", "fold_guard_cycles", "fold_barrier_cycles", "snaps", "servo_probes", "response_cycles", "restart_holds")
OUTCOME_CLASSES = ("converged", "above_1mm", "failed")  # the outcomes of trials that ran to an end
OBJECT_ORDER = ("rubber_band", "steel_cable", "sheathed_cable")
PHASES = ("perception", "estimation", "jacobian", "law", "robot", "cycle")  # the loop's order


SHAPE_GOAL_MM = 5.0  # the whole shape "reached": node-wise max within 5 mm of the target shape


def exp_rate(time_s: np.ndarray, error_mm: np.ndarray, floor_mm: float = CONVERGED_MM) -> tuple[float, float]:
    """(λ [1/s], R²) of the least-squares fit log e(t) = a - λ t, from the start until the error first
    falls below ``floor_mm`` (below it, sensor noise and the stop window flatten the curve).

    NaN when fewer than 3 finite positive samples remain. R² says how exponential the curve is.
    """
    t = np.asarray(time_s, dtype=float)
    e = np.asarray(error_mm, dtype=float)
    ok = np.isfinite(t) & np.isfinite(e) & (e > 0)
    t, e = t[ok], e[ok]
    below = np.nonzero(e < floor_mm)[0]
    if below.size:
        t, e = t[: below[0] + 1], e[: below[0] + 1]
    if t.size < 3 or np.ptp(t) == 0:
        return math.nan, math.nan
    y = np.log(e)
    slope, intercept = np.polyfit(t, y, 1)
    resid = y - (intercept + slope * t)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / ss_tot if ss_tot > 0 else math.nan
    return float(-slope), r2


def _finite_or_nan(value: float | None) -> float:
    """A summary's optional number (``time_to_1mm_s``: None when never reached) as a float, NaN for None."""
    return math.nan if value is None else float(value)


def rates(s: TrialSummary | None) -> dict[str, float]:
    """The summary's three rates [Hz], each named for what it measures:

    - ``compute_rate_hz``: 1000 / the median compute time [ms] of a cycle that took a shape step (the
      cycle without the robot step: what the controller could sustain). Older summaries call it
      ``loop_rate_hz``; the reader maps that key to this one.
    - ``cycle_rate_hz``: iterations / the loop clock's duration (simulated time in simulation): the
      control rate the loop ran at. The reader derives it as iterations / ``duration_s`` when the summary
      predates it (:func:`dloctl.loop.records.derive_summary_rates`).
    - ``wall_rate_hz``: iterations / wall-clock seconds. Derived as iterations / ``wall_s`` likewise.
    """
    if s is None:
        return {"compute_rate_hz": math.nan, "cycle_rate_hz": math.nan, "wall_rate_hz": math.nan}
    return {"compute_rate_hz": s.compute_rate_hz, "cycle_rate_hz": s.cycle_rate_hz, "wall_rate_hz": s.wall_rate_hz}


def corrupt_row(sweep: str, run: TrialRun) -> dict[str, Any]:
    """The row of a trial whose files do not check: no number is taken from them."""
    setup = run.setup
    nan = math.nan
    return {
        "sweep": sweep, "trial": run.name, "object": setup.object if setup else "", "task": setup.task if setup else "",
        "seed": run.seed, "outcome": "corrupt", "status": "corrupt", "initial_error_mm": nan,
        "final_mean_error_mm": nan, "final_max_error_mm": nan, "iterations": 0, "time_to_1mm_s": nan,
        "time_to_converge_s": nan, "duration_s": nan, "wall_s": nan, "exp_rate_per_s": nan, "exp_fit_r2": nan,
        "mean_cosine": nan, "compute_rate_hz": nan, "cycle_rate_hz": nan, "wall_rate_hz": nan, "held_cycles": 0,
        "stiffness_scale": nan, "fold_guard_cycles": 0, "fold_barrier_cycles": 0, "snaps": None, "servo_probes": 0, "response_cycles": 0,
        "restart_holds": 0, "best_error_mm": nan, "above_best_mm": nan, "jacobian_weight_mean": nan, "probing_share": nan,
        "shape_error_mean_mm": nan, "shape_error_max_mm": nan,
        "reason": "corrupt: " + "; ".join(run.problems),
    }


def _trace_numbers(tr: pd.DataFrame) -> dict[str, float]:
    """What the report takes from a trial's trace: the exponential rate [1/s] and its R² over the unheld
    cycles, the lowest mean error [mm], and (jacobian=adaptive) the correction's mean weight and the
    share of cycles that probed (trust < 1)."""
    rate, r2 = math.nan, math.nan
    if len(tr) and "mean_error_mm" in tr:
        rows = tr[~tr["held"].astype(bool)] if "held" in tr else tr
        rate, r2 = exp_rate(rows["time_s"].to_numpy(), rows["mean_error_mm"].to_numpy())
    lowest = math.nan
    if len(tr) and "mean_error_mm" in tr and tr["mean_error_mm"].notna().any():
        lowest = float(tr["mean_error_mm"].min())
    return {"exp_rate_per_s": rate, "exp_fit_r2": r2, "trace_best_mm": lowest,
            "jacobian_weight_mean": float(tr["jacobian_weight"].mean()) if "jacobian_weight" in tr else math.nan,
            "probing_share": float((tr["jacobian_trust"] < 1).mean()) if "jacobian_trust" in tr else math.nan}


def _summary_numbers(s: TrialSummary | None, n_trace: int) -> dict[str, Any]:
    """The row's columns taken from the summary (NaN, 0 or NA without one; ``iterations``: the trace's
    length then)."""
    if s is None:
        return {"status": "incomplete", "final_mean_error_mm": math.nan, "final_max_error_mm": math.nan,
                "iterations": n_trace, "time_to_1mm_s": math.nan, "time_to_converge_s": math.nan,
                "duration_s": math.nan, "wall_s": math.nan, "mean_cosine": math.nan, **rates(None),
                "held_cycles": 0, "stiffness_scale": math.nan, "fold_guard_cycles": 0, "fold_barrier_cycles": 0,
                "snaps": None, "servo_probes": 0, "response_cycles": 0, "restart_holds": 0}
    return {
        "status": s.status or "incomplete", "final_mean_error_mm": s.final_mean_error_mm,
        "final_max_error_mm": s.final_max_error_mm, "iterations": s.iterations,
        "time_to_1mm_s": _finite_or_nan(s.time_to_1mm_s),
        "time_to_converge_s": s.duration_s if s.status == "converged" else math.nan,
        "duration_s": s.duration_s, "wall_s": s.wall_s, "mean_cosine": s.mean_cosine, **rates(s),
        "held_cycles": s.held_cycles, "stiffness_scale": s.stiffness_scale,
        "fold_guard_cycles": s.fold_guard_cycles, "fold_barrier_cycles": s.fold_barrier_cycles,
        "snaps": s.snaps,  # None (NA): not simulated (or a run from before the field)
        "servo_probes": s.servo_probes,
        "response_cycles": s.response_cycles,  # shape steps on controller.response's learned map
        "restart_holds": s.restart_holds,  # the arms held for the estimator's fresh searches (hardware; 0 in simulation)
    }


def trial_row(sweep: str, run: TrialRun) -> dict[str, Any]:
    """The trial's row of the report's table (:data:`dloctl.sweep.report.TRIAL_COLUMNS` order is the
    report's): errors [mm], times [s], rates [Hz, 1/s]."""
    if run.corrupt:
        return corrupt_row(sweep, run)
    s, setup = run.summary, run.setup
    nums = _summary_numbers(s, len(run.trace))
    trace = _trace_numbers(run.trace)
    final = nums["final_mean_error_mm"]
    # the runner's best (unheld complete frames); a run from before it: the trace's
    best = s.best_mean_error_mm if s is not None else math.nan
    if not math.isfinite(best):
        best = trace["trace_best_mm"]
    initial = s.initial_mean_error_mm if s is not None else math.nan
    if not math.isfinite(initial) and setup is not None:
        initial = setup.initial_mean_error_mm
    named = s if s is not None else setup
    return {
        "sweep": sweep, "trial": run.name, "object": named.object if named else "",
        "task": named.task if named else "", "seed": run.seed,
        "outcome": outcome_of(s), "status": nums["status"],
        "initial_error_mm": initial, "final_mean_error_mm": final, "final_max_error_mm": nums["final_max_error_mm"],
        "iterations": nums["iterations"], "time_to_1mm_s": nums["time_to_1mm_s"],
        "time_to_converge_s": nums["time_to_converge_s"], "duration_s": nums["duration_s"], "wall_s": nums["wall_s"],
        "exp_rate_per_s": trace["exp_rate_per_s"], "exp_fit_r2": trace["exp_fit_r2"], "mean_cosine": nums["mean_cosine"],
        "compute_rate_hz": nums["compute_rate_hz"], "cycle_rate_hz": nums["cycle_rate_hz"],
        "wall_rate_hz": nums["wall_rate_hz"], "held_cycles": nums["held_cycles"],
        "stiffness_scale": nums["stiffness_scale"], "fold_guard_cycles": nums["fold_guard_cycles"],
        "fold_barrier_cycles": nums["fold_barrier_cycles"], "snaps": nums["snaps"], "servo_probes": nums["servo_probes"],
        "response_cycles": nums["response_cycles"], "restart_holds": nums["restart_holds"],
        # the lowest mean error the trace reached, and how far above it the trial ended (a runaway: > 3 mm)
        "best_error_mm": best, "above_best_mm": final - best if math.isfinite(final) and math.isfinite(best) else math.nan,
        # the whole rod against the target shape (simulation): node-wise mean and max over 41 nodes [mm]
        "shape_error_mean_mm": s.shape_error_mean_mm if s is not None else math.nan,
        "shape_error_max_mm": s.shape_error_max_mm if s is not None else math.nan,
        # jacobian=adaptive: the correction's mean weight and the share of cycles that probed (trust < 1)
        "jacobian_weight_mean": trace["jacobian_weight_mean"], "probing_share": trace["probing_share"],
        "reason": s.reason if s is not None else "no summary.json (not run, running, or killed)",
    }


def trials_table(sweep: SweepRuns) -> pd.DataFrame:
    """One row per trial; ``outcome`` is the paper's class (see :func:`dloctl.sweep.outcome.outcome`)."""
    df = pd.DataFrame([trial_row(sweep.name, t) for t in sweep.trials])
    for col in INT_COLUMNS:
        if col in df:
            df[col] = df[col].astype("Int64")
    return df


def paper_summary(df: pd.DataFrame) -> dict[str, Any]:
    """Counts as the paper gives them: of N trials, how many ended above 1 mm (failures included) and
    how many failed (> 3 mm); errors, incomplete and corrupt trials are counted apart, never as outcomes
    (a corrupt trial's row carries no numbers, so no mean or median includes it)."""
    n = len(df)
    oc = df["outcome"].value_counts() if n else pd.Series(dtype=int)
    ended = df[df["outcome"].isin(OUTCOME_CLASSES)] if n else df
    cos = ended["mean_cosine"].dropna() if n else pd.Series(dtype=float)
    final = df["final_mean_error_mm"].dropna() if n else pd.Series(dtype=float)
    shape = df["shape_error_max_mm"].dropna() if n and "shape_error_max_mm" in df else pd.Series(dtype=float)
    return {
        "trials": n,
        "converged": int(oc.get("converged", 0)),
        "above_1mm": int(oc.get("above_1mm", 0) + oc.get("failed", 0)),
        "failed": int(oc.get("failed", 0)),
        "error": int(oc.get("error", 0)),
        "incomplete": int(oc.get("incomplete", 0)),
        "corrupt": int(oc.get("corrupt", 0)),
        "final_error_mean_mm": float(final.mean()) if len(final) else math.nan,
        "final_error_median_mm": float(final.median()) if len(final) else math.nan,
        "final_error_max_mm": float(final.max()) if len(final) else math.nan,
        # the per-point maximum beside the mean: trials below 1 mm at every marker, and the median final max
        "max_below_1mm": int(((df["outcome"] == "converged") & (df["final_max_error_mm"] <= CONVERGED_MM)).sum()) if n else 0,
        "final_max_median_mm": float(df["final_max_error_mm"].median()) if n else math.nan,
        "cosine_mean": float(cos.mean()) if len(cos) else math.nan,
        "cosine_std": float(cos.std(ddof=1)) if len(cos) > 1 else math.nan,
        "with_cosine": len(cos),
        "without_cosine": len(ended) - len(cos),  # ran to an end, but the cosine was never defined
        "time_to_1mm_median_s": float(df["time_to_1mm_s"].median()) if n else math.nan,
        "exp_rate_median_per_s": float(df["exp_rate_per_s"].median()) if n else math.nan,
        # simulation only: trials in which the object snapped through to another branch (NaN: no data)
        "snapped": int((df["snaps"] > 0).sum()) if n and "snaps" in df and df["snaps"].notna().any() else math.nan,
        "snaps_total": int(df["snaps"].sum()) if n and "snaps" in df and df["snaps"].notna().any() else math.nan,
        # trials that ended more than 3 mm above the best error they had reached (the loop ran away)
        "runaways": int((df["above_best_mm"] > FAILED_MM).sum()) if n and "above_best_mm" in df else 0,
        # the whole shape (where the target shape is known): median node-wise max, and trials within 5 mm
        "shape_max_median_mm": float(shape.median()) if len(shape) else math.nan,
        "shape_within_5mm": int((shape <= SHAPE_GOAL_MM).sum()) if len(shape) else math.nan,
        "with_shape": len(shape),
    }


def cosine_table(df: pd.DataFrame) -> pd.DataFrame:
    """Table II's layout: one column per group of trials (``df["group"]`` when present, else the
    object), rows mean / std (inter-trial, ddof 1) of the trials' mean cosines, the number of trials
    with a cosine and of those without one (they ran to an end but never moved the markers 3 mm within a
    10-cycle window: the cosine is undefined, see README); then the paper's columns for the same
    objects and its ARAP-SS column. Groups are never pooled: each sweep's battery is its own column."""
    key = df["group"] if "group" in df else df["object"]
    objects = [o for o in OBJECT_ORDER if o in set(df["object"])] + sorted(set(df["object"]) - set(OBJECT_ORDER))
    order = sorted(set(key), key=lambda g: (min(objects.index(o) for o in set(df.loc[key == g, "object"])), str(g)))
    cols: dict[str, list[float]] = {}
    for g in order:
        rows = df[key == g]
        ended = rows[rows["outcome"].isin(OUTCOME_CLASSES)]
        c = ended["mean_cosine"].dropna()
        cols[f"ours ({g})"] = [c.mean() if len(c) else math.nan, c.std(ddof=1) if len(c) > 1 else math.nan,
                               len(c), len(ended) - len(c)]
    for obj in objects:
        if obj in PAPER_COSINE:
            m, s = PAPER_COSINE[obj]
            cols[f"paper ({obj})"] = [m, s, math.nan, math.nan]
    cols["paper (ARAP-SS)"] = [*PAPER_ARAP_COSINE, math.nan, math.nan]
    return pd.DataFrame(cols, index=list(COSINE_ROWS))


COSINE_ROWS = {"mean": ".4f", "std": ".4f", "trials with a cosine": "d", "trials without a cosine": "d"}


def timing_table(sweep: SweepRuns) -> pd.DataFrame:
    """Per loop phase (the trace's ``t_<phase>_ms``): mean, median, p95, max over the cycles that took
    a shape step (``updated``), the cycles ``compute_rate_hz`` is defined on, each trial's first cycle
    left out; that first cycle (numba compilation, the t = 0 search for Γ0) is kept apart: the median and
    max over trials of its time."""
    frames, firsts = [], []
    for t in sweep.trials:
        tr = t.trace
        if len(tr) and "updated" in tr:
            rest = tr.iloc[1:]
            frames.append(rest[rest["updated"].astype(bool)])
            firsts.append(tr.iloc[:1])
    found = {c[2:-3] for f in frames for c in f.columns if c.startswith("t_") and c.endswith("_ms")}
    phases = [p for p in PHASES if p in found] + sorted(found - set(PHASES))
    cols = [f"t_{p}_ms" for p in phases]
    names = ["mean_ms", "median_ms", "p95_ms", "max_ms", "cycles", "first_cycle_median_ms", "first_cycle_max_ms"]
    if not frames or not cols:
        return pd.DataFrame(columns=names)
    all_rows = pd.concat(frames, ignore_index=True)
    first_rows = pd.concat(firsts, ignore_index=True)
    out = {}
    for c in cols:
        v = all_rows[c].dropna().to_numpy(dtype=float) if c in all_rows else np.array([])
        f = first_rows[c].dropna().to_numpy(dtype=float) if c in first_rows else np.array([])
        row: dict[str, Any] = {"mean_ms": v.mean(), "median_ms": np.median(v), "p95_ms": np.percentile(v, 95),
                               "max_ms": v.max(), "cycles": v.size} if v.size else {"cycles": 0}
        if f.size:
            row.update(first_cycle_median_ms=np.median(f), first_cycle_max_ms=f.max())
        out[c[2:-3]] = row
    table = pd.DataFrame(out).T.reindex(columns=names)
    table["cycles"] = table["cycles"].astype("Int64")
    return table


# issue #16's goals for a real-time trial on the hardware path (100 Hz loop, mocap over NatNet)
REALTIME_GOALS = {"command_latency_p99_ms": 5.0, "period_jitter_p99_ms": 2.0, "overruns": 0}


def _p(v: np.ndarray, q: float) -> float:
    return float(np.percentile(v, q)) if v.size else math.nan


def _realtime_row(status: str, final_mm: float, cycles: int, overruns: int, vals: dict[str, np.ndarray]) -> dict[str, Any]:
    """One row of :func:`realtime_table` from its samples (``dev``: |period - dt_s| [ms], ``mocap``,
    ``cmd`` [ms], ``skew`` [ms], ``rate``)."""
    return {"status": status, "final_mm": final_mm, "cycles": cycles, "overruns": overruns,
            "period_jitter_p99_ms": _p(vals["dev"], 99),
            "mocap_latency_p50_ms": _p(vals["mocap"], 50), "mocap_latency_p99_ms": _p(vals["mocap"], 99),
            "command_latency_p50_ms": _p(vals["cmd"], 50), "command_latency_p99_ms": _p(vals["cmd"], 99),
            "command_skew_p99_ms": _p(vals["skew"], 99),
            "success_rate_min": float(vals["rate"].min()) if vals["rate"].size else math.nan}


def realtime_table(sweep: SweepRuns) -> pd.DataFrame:
    """Per trial run under ``clock=realtime`` (and ``all``, over every cycle of them): what only a
    real-time run has. ``period_jitter_p99_ms``: p99 of |measured period - dt_s| (cycle 0, the set-up's
    tail, excluded); ``overruns``: cycles that ended after their successor's scheduled start;
    ``mocap_latency``: the frame's exposure to its receipt (the perception's stamps, Motive's clock);
    ``command_latency``: the frame's exposure to this cycle's command sent (it includes the wait for the
    next cycle; counted once per frame, in the first cycle that read it: a cycle that reads the same frame
    again adds no new latency); ``command_skew_p99_ms``: between the arms' moves of one cycle; ``success_rate_min``:
    libfranka's lowest control_command_success_rate. Row ``all``: its ``final_mm`` is the largest final
    error. Empty when no trial ran in real time."""
    rows: dict[str, dict[str, Any]] = {}
    pooled: dict[str, list[np.ndarray]] = {k: [] for k in ("dev", "mocap", "cmd", "skew", "rate")}
    for t in sweep.trials:
        summ = t.summary
        if summ is None or summ.clock not in ("realtime", "frame"):  # a real-time trial without a trace (its set-up failed) still counts
            continue
        tr = t.trace
        dt = t.setup.dt_s if t.setup is not None and math.isfinite(t.setup.dt_s) and t.setup.dt_s else 0.01

        def col(name: str, frame: pd.DataFrame = tr) -> np.ndarray:
            return frame[name].dropna().to_numpy(dtype=float) if name in frame else np.zeros(0)

        # a frame's latency counts once: in the first cycle that read it (frame_seq changed)
        first = tr[tr["frame_seq"].diff().fillna(1) != 0] if "frame_seq" in tr and len(tr) else tr
        dev = np.abs(col("period_s", tr.iloc[1:]) - dt) * 1e3
        vals = {"dev": dev, "mocap": col("frame_latency_ms", first), "cmd": col("command_latency_ms", first),
                "skew": col("command_skew_ms"), "rate": col("success_rate_min")}
        for k, v in vals.items():
            pooled[k].append(v)
        n_over = int(tr["overrun"].fillna(False).astype(bool).iloc[1:].sum()) if "overrun" in tr and len(tr) else 0
        rows[t.name] = _realtime_row(summ.status, summ.final_mean_error_mm, len(tr), n_over, vals)
    if not rows:
        return pd.DataFrame()
    finals = np.array([float(r["final_mm"]) for r in rows.values()], dtype=float)
    worst = float(np.nanmax(finals)) if np.isfinite(finals).any() else math.nan  # a trial without a final error: not counted
    rows["all"] = _realtime_row(f"{int(np.sum(finals < CONVERGED_MM))}/{len(finals)} below 1 mm", worst,
                                sum(r["cycles"] for r in rows.values()), sum(r["overruns"] for r in rows.values()),
                                {k: np.concatenate(v) for k, v in pooled.items()})
    return pd.DataFrame(rows).T


def column_median(df: pd.DataFrame, col: str) -> float:
    """The median of a column over the trials that have it (NaN if none)."""
    v = df[col].dropna() if len(df) and col in df else pd.Series(dtype=float)
    return float(v.median()) if len(v) else math.nan


def summary_row(sweep: SweepRuns, df: pd.DataFrame) -> dict[str, Any]:
    """One line of the comparison table of several sweeps."""
    s = paper_summary(df)

    return {
        "sweep": sweep.name, "battery": sweep.meta.get("battery", ""), "object": sweep.object,
        **{k: s[k] for k in ("trials", "converged", "above_1mm", "failed", "error", "incomplete", "corrupt")},
        "final_mean_mm": s["final_error_mean_mm"], "final_median_mm": s["final_error_median_mm"],
        "final_max_mm": s["final_error_max_mm"],
        # the per-point maximum beside the mean: below 1 mm at every marker too, and the median final per-point max
        "below_1mm_every_marker": s["max_below_1mm"], "final_point_max_median_mm": s["final_max_median_mm"],
        "cosine_mean": s["cosine_mean"], "cosine_std": s["cosine_std"],
        "time_to_1mm_median_s": s["time_to_1mm_median_s"], "exp_rate_median_per_s": s["exp_rate_median_per_s"],
        "snapped": s["snapped"], "snaps_total": s["snaps_total"], "runaways": s["runaways"],
        "shape_max_median_mm": s["shape_max_median_mm"], "shape_within_5mm": s["shape_within_5mm"],
        # medians over the trials of each summary rate (see :func:`rates`), named as in the summaries
        "compute_rate_hz_median": column_median(df, "compute_rate_hz"), "cycle_rate_hz_median": column_median(df, "cycle_rate_hz"),
        "wall_rate_hz_median": column_median(df, "wall_rate_hz"),
    }

