"""The report's figures (matplotlib, Agg backend, PNG): the paper's figures for a sweep.

Each function draws one figure from the loaded run directories, saves it to ``path`` and returns the
path, or None when the sweep has nothing to draw for it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # files only: no display, and safe in worker processes

import matplotlib.patches  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402  # after the backend is chosen
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from dloctl.sweep.collect import SweepRuns, TrialRun  # noqa: E402
from dloctl.sweep.outcome import CONVERGED_MM, FAILED_MM  # noqa: E402

__all__ = ["final_error_bars", "pooled_final_error", "error_curves", "paused_spans", "repeatability", "shapes_3d", "shape_sample", "repeat_groups", "COLORS"]

COLORS = {"converged": "tab:green", "above_1mm": "tab:orange", "failed": "tab:red", "error": "tab:gray",
          "incomplete": "lightgray", "corrupt": "tab:purple"}
LABELS = {"converged": "below 1 mm", "above_1mm": "1-3 mm", "failed": "failed (> 3 mm)", "error": "error",
          "incomplete": "incomplete", "corrupt": "corrupt"}
DPI = 110


def _save(fig: Any, path: Path, rect: tuple[float, float, float, float] | None = None) -> Path:
    """Lay ``fig`` out (within ``rect`` of the figure, if given), write it to ``path`` and close it."""
    fig.tight_layout(rect=rect)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _error_axis_top(err: np.ndarray) -> float:
    """The final-error axis' top [mm]: a little above 3 mm, or above the largest error if that is below 10 mm."""
    finite = err[np.isfinite(err)]
    return max(FAILED_MM * 1.2, min(float(finite.max()) * 1.08 if finite.size else 0.0, 10.0))


def _error_bars(ax: Any, df: pd.DataFrame, top: float) -> None:
    """One bar per trial of ``df`` (final mean error, coloured by outcome) on ``ax``, clipped at ``top``
    with the value written there; the 1 mm and 3 mm lines; x labelled by seed."""
    x = np.arange(len(df))
    err = df["final_mean_error_mm"].to_numpy(dtype=float, na_value=np.nan)
    heights = np.where(np.isfinite(err), np.minimum(err, top), 0.0)
    ax.bar(x, heights, color=[COLORS[o] for o in df["outcome"]])
    for i, (o, e) in enumerate(zip(df["outcome"], err, strict=True)):
        if o in ("error", "incomplete", "corrupt"):
            ax.text(i, 0.02 * top, o, rotation=90, ha="center", va="bottom", fontsize=7)
        elif np.isfinite(e) and e > top:
            ax.text(i, top, f"{e:.1f} mm", rotation=90, ha="center", va="top", fontsize=7, color="white")
    ax.axhline(CONVERGED_MM, color="k", lw=0.8, ls="--", label="1 mm")
    ax.axhline(FAILED_MM, color="tab:red", lw=0.8, ls=":", label="3 mm (failed above)")
    ax.set_ylim(0.0, top)
    ax.set_xticks(x, [str(s) for s in df["seed"]], fontsize=7)
    ax.set_xlim(-0.6, len(df) - 0.4)


def _outcome_swatches(ax: Any, outcomes: set[str]) -> None:
    for o, c in COLORS.items():
        if o in outcomes:
            ax.bar([0], [0], color=c, label=LABELS[o])  # legend swatch only (zero height)


def final_error_bars(df: pd.DataFrame, path: Path, title: str) -> Path | None:
    """Final mean error per trial (the paper's figure of final errors) on a linear axis from 0, with
    the 1 mm and 3 mm (failed) lines. The axis ends a little above 3 mm or above the largest error if
    that is below 10 mm; a larger error runs off the top, its value written there."""
    if not len(df):
        return None
    fig, ax = plt.subplots(figsize=(max(5.0, 0.22 * len(df) + 2.5), 3.2))
    _error_bars(ax, df, _error_axis_top(df["final_mean_error_mm"].to_numpy(dtype=float, na_value=np.nan)))
    ax.set_xlabel("trial seed")
    ax.set_ylabel("final mean error [mm]")
    ax.set_title(title, fontsize=9)
    _outcome_swatches(ax, set(df["outcome"]))
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # outside: never over a bar
    return _save(fig, path)


def pooled_final_error(per_object: dict[str, pd.DataFrame], path: Path, title: str) -> Path | None:
    """:func:`final_error_bars` for several objects' trials pooled (the paper's experiment 1 spans its
    three objects): one row of bars per object, the same linear axis from 0 [mm] in every row."""
    frames = {o: d for o, d in per_object.items() if len(d)}
    if not frames:
        return None
    every = np.concatenate([d["final_mean_error_mm"].to_numpy(dtype=float, na_value=np.nan) for d in frames.values()])
    top = _error_axis_top(every)
    width = max(5.0, 0.22 * max(len(d) for d in frames.values()) + 2.5)
    fig, axes = plt.subplots(len(frames), 1, figsize=(width, 1.9 * len(frames) + 0.8), squeeze=False)
    outcomes: set[str] = set()
    for ax, (obj, d) in zip(axes[:, 0], frames.items(), strict=True):
        _error_bars(ax, d, top)
        n_ok = int((d["outcome"] == "converged").sum())
        ax.set_ylabel("final mean\nerror [mm]", fontsize=8)
        ax.set_title(f"{obj}: {n_ok}/{len(d)} below 1 mm", fontsize=8)
        outcomes |= set(d["outcome"])
    axes[-1, 0].set_xlabel("trial seed")
    _outcome_swatches(axes[0, 0], outcomes)
    axes[0, 0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.suptitle(title, fontsize=9)
    return _save(fig, path)


PAUSE_COLOR = "0.85"
PAUSE_STYLE: dict[str, Any] = {"color": PAUSE_COLOR, "lw": 0, "zorder": 0}  # a pause, shaded the same way in every time figure


def paused_spans(trace: pd.DataFrame) -> list[tuple[float, float]]:
    """The trial's pauses as (start, end) times [s] of the loop's clock: runs of rows held with
    ``hold_reason`` ``paused`` (space in the terminal UI), each to the next row's time."""
    if not len(trace) or "hold_reason" not in trace or "time_s" not in trace:
        return []
    paused = (trace["hold_reason"] == "paused").to_numpy()
    t = trace["time_s"].to_numpy(dtype=float)
    spans, start = [], None
    for i, p in enumerate(paused):
        if p and start is None:
            start = t[i]
        if start is not None and (not p or i == len(t) - 1):
            spans.append((float(start), float(t[i])))
            start = None
    return spans


def _shade_pauses(ax: Any, trace: pd.DataFrame) -> bool:
    """Shade ``trace``'s pauses on a time axis; True when there was one."""
    spans = paused_spans(trace)
    for a, b in spans:
        ax.axvspan(a, b, **PAUSE_STYLE)
    return bool(spans)


def error_curves(sweep: SweepRuns, df: pd.DataFrame, path: Path, title: str, columns: int = 7) -> Path | None:
    """Mean marker error over time as small multiples, one panel per trial titled by its seed (and final
    error), coloured by outcome, on shared log and time axes with the 1 mm line; a pause is shaded."""
    pairs = zip(sweep.trials, df["outcome"], df["final_mean_error_mm"], strict=True)
    runs = [(t, o, e) for t, o, e in pairs if len(t.trace) and "mean_error_mm" in t.trace]
    if not runs:
        return None
    ncol = min(columns, len(runs))
    nrow = math.ceil(len(runs) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(1.45 * ncol + 1.6, 1.15 * nrow + 1.0), sharex=True, sharey=True, squeeze=False)
    paused = False
    for ax, (t, o, e) in zip(axes.ravel(), runs, strict=False):
        paused |= _shade_pauses(ax, t.trace)
        ax.plot(t.trace["time_s"], t.trace["mean_error_mm"], color=COLORS[o], lw=0.9)
        ax.axhline(CONVERGED_MM, color="k", lw=0.6, ls="--")
        final = f"{e:.2f} mm" if isinstance(e, float) and math.isfinite(e) else o
        ax.set_title(f"seed {t.seed}: {final}", fontsize=6.5, pad=2)
        ax.tick_params(labelsize=6)
    for k, ax in enumerate(axes.ravel()):
        if k >= len(runs):
            ax.set_visible(False)
        elif k + ncol >= len(runs):  # the lowest panel of its column: it carries the time axis
            ax.xaxis.set_tick_params(labelbottom=True)
            ax.set_xlabel("time [s]", fontsize=7)
    axes[0, 0].set_yscale("log")
    fig.supylabel("mean marker error [mm]", fontsize=8)
    handles: list[Any] = [plt.Line2D([], [], color=c, lw=1.2, label=LABELS[k]) for k, c in COLORS.items() if k in {o for _, o, _ in runs}]
    handles.append(plt.Line2D([], [], color="k", lw=0.8, ls="--", label="1 mm"))
    if paused:
        handles.append(matplotlib.patches.Patch(label="paused", color=PAUSE_COLOR))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    fig.suptitle(title, fontsize=9)
    return _save(fig, path, rect=(0, 0.35 / fig.get_figheight(), 1, 1))  # the legend's strip at the bottom


def repeat_groups(sweep: SweepRuns) -> list[list[TrialRun]]:
    """Trials that share one target (the repeatability experiment), largest group first; only groups
    of two trials or more."""
    groups: dict[tuple[float, ...], list[TrialRun]] = {}
    for t in sweep.trials:
        target = t.setup.target if t.setup is not None else None
        if target:
            groups.setdefault(tuple(np.asarray(target, dtype=float).ravel().tolist()), []).append(t)
    return sorted((g for g in groups.values() if len(g) > 1), key=len, reverse=True)


def _target_points(trial: TrialRun) -> list[list[float]] | None:
    """The trial's target marker points (n_c, 3) [m], world frame; None without a setup."""
    return trial.setup.target if trial.setup is not None else None


def _pts(data: Any) -> np.ndarray | None:
    """(n, 3) points [m] of a JSON list, None when absent or mis-shaped."""
    if not data:
        return None
    a = np.asarray(data, dtype=float)
    return a if a.ndim == 2 and a.shape[1] == 3 else None


def _mm(data: Any) -> np.ndarray | None:
    """:func:`_pts` in mm (the figures' unit)."""
    p = _pts(data)
    return None if p is None else p * 1e3


def _equal_3d(ax: Any, clouds: list[np.ndarray]) -> None:
    allp = np.vstack(clouds)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1.0)  # [mm]
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.tick_params(labelsize=6, pad=0)
    for axis, name in (("x", "x"), ("y", "y"), ("z", "z")):
        getattr(ax, f"set_{axis}label")(f"{name} [mm]", fontsize=7, labelpad=-2)


def repeatability(sweep: SweepRuns, path: Path, reference_shape: Any = None) -> Path | None:
    """Error curves and final shapes [mm, world frame] of the trials that share a target (the paper's
    repeatability figure); the legend names every curve and mark. A trial's pause is shaded in its own
    colour (the trials share one time axis)."""
    groups = repeat_groups(sweep)
    if not groups:
        return None
    group = groups[0]
    fig = plt.figure(figsize=(11, 4.2))
    ax = fig.add_subplot(1, 2, 1)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    clouds = []
    for i, t in enumerate(group):
        color = f"C{i % 10}"
        if len(t.trace):
            for k, (a, b) in enumerate(paused_spans(t.trace)):  # several trials share the axis: the pause is this one's
                ax.axvspan(a, b, color=color, alpha=0.18, lw=0, zorder=0, label=f"seed {t.seed}: paused" if k == 0 else None)
            ax.plot(t.trace["time_s"], t.trace["mean_error_mm"], color=color, lw=1, label=f"seed {t.seed}")
        final = _mm((t.shapes or {}).get("final"))
        if final is not None:
            ax3.plot(*final.T, color=color, lw=1.2, label=f"seed {t.seed}: final shape")
            clouds.append(final)
    target_pts = _mm(_target_points(group[0]))
    desired = _mm((group[0].shapes or {}).get("target")) if _mm(reference_shape) is None else _mm(reference_shape)
    if desired is not None:
        ax3.plot(*desired.T, color="k", ls=":", lw=1.5, label="desired shape")
        clouds.append(desired)
    if target_pts is not None:
        ax3.scatter(*target_pts.T, color="k", marker="x", s=30, label="target marker points")
        clouds.append(target_pts)
    ax.axhline(CONVERGED_MM, color="k", lw=0.8, ls="--", label="1 mm")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("mean marker error [mm]")
    ax.set_title(f"{len(group)} trials, one target: error over time", fontsize=9)
    ax.legend(fontsize=7)
    ax3.set_title("final shapes (world frame)", fontsize=9)
    if clouds:
        _equal_3d(ax3, clouds)
    ax3.legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    return _save(fig, path)


def shape_sample(df: pd.DataFrame, have: list[int], sample: int) -> tuple[set[int], list[int]]:
    """(the worst, every trial to draw): of the rows ``have`` of ``df`` (trials with a final shape), the
    ``ceil(sample / 2)`` with the largest final mean error (or, where the whole-shape error is known,
    the largest node-wise max), then the rest spread evenly over the others, up to ``sample`` in all,
    in the sweep's order."""
    n = min(sample, len(have))
    key = "shape_error_max_mm" if "shape_error_max_mm" in df and df["shape_error_max_mm"].iloc[have].notna().any() else "final_mean_error_mm"
    err = df[key].to_numpy(dtype=float, na_value=np.nan)
    ranked = sorted(have, key=lambda i: (-err[i] if math.isfinite(err[i]) else math.inf, i))
    worst = set(ranked[: math.ceil(n / 2)])
    others = [i for i in have if i not in worst]
    spread = [others[int(round(j))] for j in np.linspace(0, len(others) - 1, n - len(worst))] if others and n > len(worst) else []
    return worst, sorted(worst | set(spread))


# what each mark of a shape figure is (drawn, and named in the figure's one legend)
SHAPE_MARKS = (
    ("initial", "initial shape (true object, t = 0)", dict(color="tab:gray", ls="--", lw=1.3)),
    ("final", "final shape (true object, at the end)", dict(color="tab:blue", lw=1.3)),
    ("target", "desired shape", dict(color="tab:green", ls=":", lw=1.6)),
)


def shapes_3d(
    sweep: SweepRuns, df: pd.DataFrame, path: Path, sample: int = 6, reference_shape: Any = None
) -> Path | None:
    """Initial, final and desired shapes in 3D [mm, world frame] for up to ``sample`` trials: the worst
    ones always (:func:`shape_sample`), the rest spread over the sweep, with the target marker points and
    the final measured markers; one legend names them all."""
    have = [i for i, t in enumerate(sweep.trials) if _pts((t.shapes or {}).get("final")) is not None]
    if not have:
        return None
    worst, pick = shape_sample(df, have, sample)
    ncol = min(3, len(pick))
    nrow = math.ceil(len(pick) / ncol)
    fig = plt.figure(figsize=(3.6 * ncol, 3.4 * nrow + 0.7))
    handles: dict[str, Any] = {}
    for k, i in enumerate(pick):
        t, row = sweep.trials[i], df.iloc[i]
        ax = fig.add_subplot(nrow, ncol, k + 1, projection="3d")
        shapes = t.shapes or {}
        clouds = []
        for key, label, style in SHAPE_MARKS:
            p = _mm(shapes.get(key) or (reference_shape if key == "target" else None))
            if p is not None:
                (handles[label],) = ax.plot(*p.T, **style)
                clouds.append(p)
        target = _mm(_target_points(t))
        if target is not None:
            handles["target marker points"] = ax.scatter(*target.T, color="tab:green", marker="x", s=24)
            clouds.append(target)
        final_markers = _mm(shapes.get("final_markers"))
        if final_markers is not None:
            handles["measured markers at the end"] = ax.scatter(*final_markers.T, facecolors="none",
                                                                edgecolors="tab:blue", marker="o", s=22)
            clouds.append(final_markers)
        if clouds:
            _equal_3d(ax, clouds)
        final = row["final_mean_error_mm"]
        err = f"{final:.3f} mm" if isinstance(final, float) and math.isfinite(final) else "no final error"
        shape_max = row.get("shape_error_max_mm", math.nan)
        if isinstance(shape_max, float) and math.isfinite(shape_max):
            err += f"\nwhole shape: max {shape_max:.1f} mm off"
        ax.set_title(f"{'worst: ' if i in worst else ''}seed {t.seed}: {LABELS.get(row['outcome'], row['outcome'])}, {err}", fontsize=8)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(3, len(handles)), fontsize=7,
               frameon=False)
    top = 1 - 0.2 / fig.get_figheight()  # room above for two-line titles (tight_layout does not see a 3D title)
    return _save(fig, path, rect=(0, 0.84 / fig.get_figheight(), 1, top))  # the legend's strip at the bottom
