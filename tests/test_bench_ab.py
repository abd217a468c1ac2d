"""benchmarks/bench_ab.py's summary: per row and side, the range and median over the alternating runs
(the script itself runs benchmarks for minutes and is not run here)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from types import ModuleType


def _module() -> ModuleType:
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_ab.py"
    spec = importlib.util.spec_from_file_location("bench_ab", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _row(case: str, us: float, ivps: float | None) -> dict[str, object]:
    return {"group": "closed", "object": "steel_cable", "case": case, "median_us": us, "ivps": ivps}


def test_the_summary_gives_each_sides_range_and_median() -> None:
    ab = _module()
    runs = {"ref": [[_row("4 points", 300.0, 16.0)], [_row("4 points", 500.0, 25.0)], [_row("4 points", 400.0, 24.0)]],
            "new": [[_row("4 points", 280.0, 14.0), _row("only new", 10.0, None)], [_row("4 points", 260.0, 15.0)]]}
    table = dict(ab.summarize(runs))
    assert table["closed | steel_cable | 4 points"]["ref"] == (16.0, 24.0, 25.0, 300.0, 400.0, 500.0)
    assert table["closed | steel_cable | 4 points"]["new"] == (14.0, 14.5, 15.0, 260.0, 270.0, 280.0)
    only = table["closed | steel_cable | only new"]
    assert "ref" not in only and all(math.isnan(v) for v in only["new"][:3]) and only["new"][3:] == (10.0, 10.0, 10.0)
