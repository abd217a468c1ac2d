"""Why trials of a robustness sweep did not reach 1 mm: trace evidence per case (docs/robustness.md).

    python benchmarks/robustness_why.py runs/sweeps/robustness-*_steel_cable

For every trial that ended at or above 1 mm: its best mean error, whether the object snapped through
(`snaps` in summary.json: the simulated object jumped to another equilibrium branch), which estimator
unknowns ended at a bound of their range (the fit's defaults: stiffness and each profile factor in
[0.25, 4], slip within 5 cm and pi), the trial's mean cosine between predicted and measured marker
motion, and how it stopped. Prints one table per sweep directory and a line per case.
"""

from __future__ import annotations

import argparse
import math
import statistics
from pathlib import Path
from typing import Any

from dloctl.loop.records import TrialSummary
from dloctl.loop.runfiles import read_summary

BOUNDS = {"stiffness_scale": (0.25, 4.0), "stiffness_profile": (0.25, 4.0), "slip_along_m": (-0.05, 0.05),
          "slip_about_rad": (-math.pi, math.pi), "anisotropy": (0.5, 2.0)}
AT_BOUND = 0.01  # relative distance to a bound counted as "at the bound"


def at_bounds(model: dict[str, Any] | None) -> list[str]:
    """Names of the estimated unknowns within AT_BOUND of a bound of their range."""
    out: list[str] = []
    for name, value in (model or {}).items():
        if name not in BOUNDS or value is None:
            continue
        lo, hi = BOUNDS[name]
        for v in value if isinstance(value, list) else [value]:
            if abs(v - lo) <= AT_BOUND * abs(lo) or abs(v - hi) <= AT_BOUND * abs(hi):
                out.append(name)
                break
    return out


def why(s: TrialSummary) -> str:
    """A short classification of a trial that did not reach 1 mm, from its summary."""
    parts = []
    if s.snaps:
        parts.append(f"snapped x{s.snaps}")
    b = at_bounds(s.estimated_model)
    if b:
        parts.append("at bound: " + ",".join(b))
    cos = s.mean_cosine
    if math.isfinite(cos) and cos < 0.5:
        parts.append(f"cosine {cos:.2f}")
    return "; ".join(parts) or "slow (no snap, estimates inside bounds)"


def sweep_rows(d: Path) -> list[TrialSummary]:
    """The sweep's trial summaries in name order, read and checked by :func:`read_summary` (an
    unreadable one is left out and named)."""
    rows = []
    for f in sorted(d.glob("trial_s*/summary.json")):
        s, problems, _ = read_summary(f)
        if s is None:
            print(f"skipped {f}: {'; '.join(problems)}")
            continue
        rows.append(s)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path)
    args = ap.parse_args()
    for d in args.dirs:
        rows = sweep_rows(d)
        bad = [s for s in rows if not s.final_mean_error_mm < 1.0]  # NaN (no error known) counts as not below
        snapped = sum(1 for s in bad if s.snaps)
        bounded = sum(1 for s in bad if at_bounds(s.estimated_model))
        best = [s.best_mean_error_mm for s in bad if not math.isnan(s.best_mean_error_mm)]
        med = statistics.median(best) if best else math.nan
        print(f"{d.name}: {len(rows)} trials, {len(bad)} not below 1 mm; of those {snapped} snapped, "
              f"{bounded} with an estimate at a bound; median best error {med:.1f} mm")
        for s in bad:
            print(f"  seed {s.seed}: final {s.final_mean_error_mm:.2f} mm, best {s.best_mean_error_mm:.2f} mm — {why(s)}")


if __name__ == "__main__":
    main()
