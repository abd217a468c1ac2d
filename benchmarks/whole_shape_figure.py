"""The whole shape's gap, markers only against the null-space step, side by side (README, "The whole shape").

    python benchmarks/whole_shape_figure.py DEFAULT_SWEEP SHAPE_GAIN_SWEEP --out docs/img/whole_shape.png

Each sweep is a `dloctl sweep battery=biarm35 ...` directory (the second with `controller.shape_gain=1`).
Per trial: the node-wise maximum distance between the final and the target rod (summary.json
`shape_error_max_mm`, 41 nodes, world frame) and the markers' final mean error; one panel per sweep,
trials in seed order, a log axis with the 5 mm line (the issue's goal) and the markers' 1 mm line.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from dloctl.loop.records import TrialSummary  # noqa: E402
from dloctl.loop.runfiles import read_summary  # noqa: E402


def trials(sweep: Path) -> list[TrialSummary]:
    """The sweep's trial summaries (read and checked by :func:`read_summary`; an unreadable one is left
    out and named), in seed order."""
    out = []
    for f in sweep.glob("trial_s*/summary.json"):
        s, problems, _ = read_summary(f)
        if s is None:
            print(f"skipped {f}: {'; '.join(problems)}")
            continue
        out.append(s)
    return sorted(out, key=lambda s: s.seed)


def _or_nan(v: float) -> float:
    """``v``, NaN for 0 as well (the figure's log axis has no 0; the old ``or nan`` of a null or 0)."""
    return v if v and not math.isnan(v) else math.nan


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("default", type=Path)
    ap.add_argument("shape_gain", type=Path)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--title", default="steel cable, biarm35 seeds 0-34")
    a = ap.parse_args()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for ax, d, name in zip(axes, (a.default, a.shape_gain), ("markers only (default)", "controller.shape_gain=1"), strict=True):
        rows = trials(d)
        seeds = [s.seed for s in rows]
        shape = [_or_nan(s.shape_error_max_mm) for s in rows]
        marks = [_or_nan(s.final_mean_error_mm) for s in rows]
        within = sum(1 for v in shape if v <= 5.0)
        below = sum(1 for v in marks if v < 1.0)
        ax.bar(range(len(seeds)), shape, color="tab:blue", label="whole shape: node-wise max [mm]")
        ax.plot(range(len(seeds)), marks, "o", color="tab:orange", ms=3, label="markers: final mean [mm]")
        ax.axhline(5.0, color="k", ls="--", lw=0.8)
        ax.axhline(1.0, color="tab:orange", ls=":", lw=0.8)
        ax.set_yscale("log")
        ax.set_xticks(range(0, len(seeds), 5), [str(seeds[i]) for i in range(0, len(seeds), 5)])
        ax.set_xlabel("trial (seed)")
        ax.set_title(f"{name}\n{within}/{len(rows)} within 5 mm, markers {below}/{len(rows)} below 1 mm", fontsize=9)
    axes[0].set_ylabel("error [mm] (log)")
    axes[0].legend(fontsize=7, loc="upper right")
    fig.suptitle(a.title, fontsize=10)
    fig.tight_layout()
    a.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
