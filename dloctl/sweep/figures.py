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

import matplotlib.pyplot as plt  # noqa: E402  # after the backend is chosen
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from dloctl.sweep.collect import SweepRuns, TrialRun  # noqa: E402
from dloctl.sweep.outcome import CONVERGED_MM, FAILED_MM  # noqa: E402

__all__ = ["final_error_bars", "error_curves", "repeatability", "shapes_3d", "repeat_groups", "COLORS"]

COLORS = {"converged": "tab:green", "above_1mm": "tab:orange", "failed": "tab:red", "error": "tab:gray",
          "incomplete": "lightgray", "corrupt": "tab:purple"}
DPI = 110


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def final_error_bars(df: pd.DataFrame, path: Path, title: str) -> Path | None:
    """Final mean error per trial (the paper's figure of final errors), log scale, 1 and 3 mm marked."""
    if not len(df):
        return None
    fig, ax = plt.subplots(figsize=(max(5.0, 0.22 * len(df) + 2), 3.2))
    x = np.arange(len(df))
    err = df["final_mean_error_mm"].to_numpy(dtype=float)
    finite = err[np.isfinite(err)]
    floor = max(float(finite.min()) * 0.5, 1e-3) if finite.size else 0.1
    heights = np.where(np.isfinite(err), err, floor)
    ax.bar(x, heights, color=[COLORS[o] for o in df["outcome"]], hatch=None)
    for i, o in enumerate(df["outcome"]):
        if o in ("error", "incomplete", "corrupt"):
            ax.text(i, floor, o, rotation=90, ha="center", va="bottom", fontsize=7)
    ax.axhline(CONVERGED_MM, color="k", lw=0.8, ls="--", label="1 mm")
    ax.axhline(FAILED_MM, color="tab:red", lw=0.8, ls=":", label="3 mm (failed)")
    ax.set_yscale("log")
    ax.set_xticks(x, [str(s) for s in df["seed"]], fontsize=7)
    ax.set_xlabel("trial seed")
    ax.set_ylabel("final mean error [mm]")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))  # outside: never over a bar
    return _save(fig, path)


def error_curves(sweep: SweepRuns, df: pd.DataFrame, path: Path, title: str) -> Path | None:
    """Mean marker error over time for every trial, log scale, coloured by outcome."""
    pairs = zip(sweep.trials, df["outcome"], strict=True)
    runs = [(t, o) for t, o in pairs if len(t.trace) and "mean_error_mm" in t.trace]
    if not runs:
        return None
    fig, ax = plt.subplots(figsize=(6, 3.6))
    for t, o in runs:
        ax.plot(t.trace["time_s"], t.trace["mean_error_mm"], color=COLORS[o], lw=0.8, alpha=0.8)
    ax.axhline(CONVERGED_MM, color="k", lw=0.8, ls="--")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("mean marker error [mm]")
    ax.set_title(title, fontsize=9)
    for o, c in COLORS.items():
        if o in set(df["outcome"]):
            ax.plot([], [], color=c, label=o)
    ax.legend(fontsize=7)
    return _save(fig, path)


def repeat_groups(sweep: SweepRuns) -> list[list[TrialRun]]:
    """Trials that share one target (the repeatability experiment), largest group first; only groups
    of two trials or more."""
    groups: dict[tuple[float, ...], list[TrialRun]] = {}
    for t in sweep.trials:
        target = (t.setup or {}).get("target")
        if target:
            groups.setdefault(tuple(np.asarray(target, dtype=float).ravel().tolist()), []).append(t)
    return sorted((g for g in groups.values() if len(g) > 1), key=len, reverse=True)


def _pts(data: Any) -> np.ndarray | None:
    if not data:
        return None
    a = np.asarray(data, dtype=float)
    return a if a.ndim == 2 and a.shape[1] == 3 else None


def _equal_3d(ax: Any, clouds: list[np.ndarray]) -> None:
    allp = np.vstack(clouds)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    mid, half = (lo + hi) / 2, max(float((hi - lo).max()) / 2, 1e-3)
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.tick_params(labelsize=6)


def repeatability(sweep: SweepRuns, path: Path, reference_shape: Any = None) -> Path | None:
    """Error curves and final shapes of the trials that share a target (paper's repeatability figure)."""
    groups = repeat_groups(sweep)
    if not groups:
        return None
    group = groups[0]
    fig = plt.figure(figsize=(10, 4))
    ax = fig.add_subplot(1, 2, 1)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    clouds = []
    for i, t in enumerate(group):
        color = f"C{i % 10}"
        if len(t.trace):
            ax.plot(t.trace["time_s"], t.trace["mean_error_mm"], color=color, lw=1, label=f"seed {t.seed}")
        final = _pts((t.shapes or {}).get("final"))
        if final is not None:
            ax3.plot(*final.T, color=color, lw=1.2)
            clouds.append(final)
    target_pts = _pts((group[0].setup or {}).get("target"))
    desired = _pts((group[0].shapes or {}).get("target")) if _pts(reference_shape) is None else _pts(reference_shape)
    if desired is not None:
        ax3.plot(*desired.T, color="k", ls=":", lw=1.5, label="desired")
        clouds.append(desired)
    if target_pts is not None:
        ax3.scatter(*target_pts.T, color="k", marker="x", s=30, label="target markers")
        clouds.append(target_pts)
    ax.axhline(CONVERGED_MM, color="k", lw=0.8, ls="--")
    ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("mean marker error [mm]")
    ax.set_title(f"{len(group)} trials, one target: error over time", fontsize=9)
    ax.legend(fontsize=7)
    ax3.set_title("final shapes", fontsize=9)
    if clouds:
        _equal_3d(ax3, clouds)
    ax3.legend(fontsize=7)
    return _save(fig, path)


def shapes_3d(
    sweep: SweepRuns, df: pd.DataFrame, path: Path, sample: int = 6, reference_shape: Any = None
) -> Path | None:
    """Initial, final and desired shapes in 3D for up to ``sample`` trials spread over the sweep."""
    have = [i for i, t in enumerate(sweep.trials) if _pts((t.shapes or {}).get("final")) is not None]
    if not have:
        return None
    pick = [have[int(round(j))] for j in np.linspace(0, len(have) - 1, min(sample, len(have)))]
    pick = list(dict.fromkeys(pick))
    ncol = min(3, len(pick))
    nrow = math.ceil(len(pick) / ncol)
    fig = plt.figure(figsize=(3.4 * ncol, 3.2 * nrow))
    for k, i in enumerate(pick):
        t, row = sweep.trials[i], df.iloc[i]
        ax = fig.add_subplot(nrow, ncol, k + 1, projection="3d")
        shapes = t.shapes or {}
        curves = [("initial", shapes.get("initial"), dict(color="tab:gray", ls="--")),
                  ("final", shapes.get("final"), dict(color="tab:blue")),
                  ("desired", shapes.get("target") or reference_shape, dict(color="tab:green", ls=":"))]
        clouds = []
        for label, data, style in curves:
            p = _pts(data)
            if p is not None:
                ax.plot(*p.T, lw=1.3, label=label, **style)
                clouds.append(p)
        target = _pts((t.setup or {}).get("target"))
        if target is not None:
            ax.scatter(*target.T, color="tab:green", marker="x", s=20)
            clouds.append(target)
        if clouds:
            _equal_3d(ax, clouds)
        ax.set_title(f"seed {t.seed}: {row['outcome']}, {row['final_mean_error_mm']:.2f} mm", fontsize=8)
        if k == 0:
            ax.legend(fontsize=6)
    return _save(fig, path)
