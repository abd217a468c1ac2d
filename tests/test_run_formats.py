"""Round trip of the run formats (rosbags' test_roundtrip.py): records written by the run writer and
read back through dloctl.loop.records compare equal, field by field (NaN written as null reads back as
NaN); readers refuse a file from a newer schema version and map the keys of older ones."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dloctl.loop.records import (
    SCHEMA_VERSION,
    IterationRecord,
    RunSetup,
    TrialSummary,
    from_row,
    read_trace,
)
from dloctl.loop.sinks import RunWriter


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return bool(a == b) and type(a) is type(b) or (isinstance(a, (int, float)) and isinstance(b, (int, float)) and a == b)


def _record(k: int, rng: np.random.Generator) -> IterationRecord:
    f = lambda: float(rng.normal())  # noqa: E731
    errors = [abs(f()) for _ in range(3)]
    return IterationRecord(
        iteration=k, time_s=0.01 * k, wall_s=0.002 * k, errors_mm=errors, mean_error_mm=float(np.mean(errors)),
        max_error_mm=max(errors), gamma_hat=[f() for _ in range(12)], gamma_next=[] if k % 3 else [f() for _ in range(12)],
        grippers=[[f() for _ in range(6)] for _ in range(2)], targets=[[f() for _ in range(6)] for _ in range(2)],
        commands=[[f() for _ in range(6)] for _ in range(2)], sigma_min=f(), cosine=math.nan if k % 2 else f(),
        gain=0.05, held=bool(k % 4 == 0), hold_reason="paused" if k % 4 == 0 else "", frames_dropped=k % 2,
        timing_ms={"perception": abs(f()), "cycle": abs(f())}, markers=[[f() for _ in range(3)] for _ in range(3)],
        model_points=[[f() for _ in range(3)] for _ in range(3)], frame_seq=k, frame_age_s=0.0, supervisor="speed limited x0.5",
        speed_scale=0.5, updated=bool(k % 2), event="gain 0.05 -> 0.06" if k == 2 else "", fold_margin=math.nan,
        fold_guarded=k == 1, fold_barrier=False, stiffness_scale=2.0, period_s=0.01, overrun=k == 3,
        wrenches=[[f() for _ in range(6)] for _ in range(2)],
    )


def _setup() -> RunSetup:
    return RunSetup(
        object="steel_cable", task="biarm", seed=3, arms=2, marker_s=[0.16, 0.32], n_markers=2,
        target=[[0.1, 0.0, 0.0], [0.2, 0.0, 0.0]], initial_markers=[[0.1, 0.0, -0.01], [0.2, 0.0, -0.02]],
        initial_mean_error_mm=15.0, tolerance_mm=1.0, dt_s=0.01, run_dir="runs/x", sigma_threshold=1e-6,
        max_speed_m_s=0.1, max_angular_speed_rad_s=0.6, gain_bounds=[0.01, 0.5], gain_step=0.01, stale_timeout_s=0.5,
        workspace_min=[-1.0, -1.0, -1.0], workspace_max=[1.5, 1.0, 1.0], max_separation_m=0.784, length=0.8,
        initial_grippers=[[0.0] * 6, [0.6, 0, 0, 0, 1.57, 0]], target_shape=None, initial_shape=[[0.0, 0.0, 0.0]] * 41,
        target_grippers=None, clock="realtime",
    )


def test_trace_setup_and_summary_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    records = [_record(k, rng) for k in range(7)]
    setup = _setup()
    summary = TrialSummary("interrupted", "interrupted by SIGTERM", 7, 0.5, math.nan, 20.0, None, 0.07, 0.3,
                           object="steel_cable", task="biarm", seed=3, compute_rate_hz=4000.0, clock="realtime",
                           overruns=2, period_jitter_ms=0.05, snaps=None)
    w = RunWriter(tmp_path)
    w.on_start(setup.to_dict())
    for r in records:
        w.on_iteration(r)
    w.on_end(summary)
    back = [from_row(row) for row in read_trace(str(tmp_path / "trace.jsonl"))]
    assert len(back) == len(records)
    for r, b in zip(records, back, strict=True):
        for f in dataclasses.fields(IterationRecord):
            assert _same(getattr(r, f.name), getattr(b, f.name)), (r.iteration, f.name, getattr(r, f.name), getattr(b, f.name))
    setup_back = RunSetup.from_dict(json.loads((tmp_path / "setup.json").read_text()))
    for f in dataclasses.fields(RunSetup):
        assert _same(getattr(setup, f.name), getattr(setup_back, f.name)), f.name
    summary_back = TrialSummary.from_dict(json.loads((tmp_path / "summary.json").read_text()))
    for f in dataclasses.fields(TrialSummary):
        assert _same(getattr(summary, f.name), getattr(summary_back, f.name)), f.name
    assert summary_back.schema_version == setup_back.schema_version == SCHEMA_VERSION


def test_a_newer_schema_is_refused_and_an_older_summary_is_mapped() -> None:
    s = json.loads(TrialSummary("converged", "", 1, 0.5, 0.6, 20.0, 0.1, 0.01, 0.1).to_json())
    with pytest.raises(ValueError, match=r"summary: schema_version 2 is newer than this dloctl's \(1\)"):
        TrialSummary.from_dict({**s, "schema_version": SCHEMA_VERSION + 1})
    old = {k: v for k, v in s.items() if k not in ("schema_version", "compute_rate_hz")} | {"loop_rate_hz": 1234.0}
    read = TrialSummary.from_dict(old)
    assert read.schema_version == 0 and read.compute_rate_hz == 1234.0
    with pytest.raises(ValueError, match=r"setup: missing key 'object'"):
        RunSetup.from_dict({})
    with pytest.raises(ValueError, match=r"trace row: missing key 'iteration'"):
        from_row({"time_s": 0.0})


def test_the_checked_readers_refuse_a_newer_schema_and_read_older_files(tmp_path: Path) -> None:
    from dloctl.loop.runfiles import read_setup, read_summary

    s = json.loads(TrialSummary("converged", "", 1, 0.5, 0.6, 20.0, 0.1, 0.01, 0.1).to_json())
    (tmp_path / "summary.json").write_text(json.dumps({**s, "schema_version": SCHEMA_VERSION + 1}))
    data, problems, exists = read_summary(tmp_path / "summary.json")
    assert data is None and exists and problems == ["summary.json: summary: schema_version 2 is newer than this dloctl's (1); upgrade dloctl"]
    old = {k: v for k, v in s.items() if k not in ("schema_version", "compute_rate_hz")} | {"loop_rate_hz": 99.0}
    (tmp_path / "summary.json").write_text(json.dumps(old))
    data, problems, _ = read_summary(tmp_path / "summary.json")
    assert problems == [] and isinstance(data, TrialSummary) and data.compute_rate_hz == 99.0  # old key mapped
    (tmp_path / "setup.json").write_text(json.dumps({**_setup().to_dict(), "schema_version": SCHEMA_VERSION + 1}))
    assert read_setup(tmp_path / "setup.json") is None
    recorded = Path(__file__).parent / "data" / "tui_run" / "setup.json"  # written before schema_version existed
    setup = read_setup(recorded)
    assert isinstance(setup, RunSetup) and setup.schema_version == 0 and math.isnan(setup.gain_step) and setup.object


def test_a_trace_line_is_the_flattened_row_and_reads_back_bit_for_bit() -> None:
    """row_json (orjson) writes what json.dumps(to_row(record)) wrote, and every float reads back as the
    same double: random doubles over the whole exponent range, subnormals, ±0, non-finite -> null, numpy
    arrays and scalars in place of lists and floats."""
    from dloctl.loop.records import row_json, to_row

    rng = np.random.default_rng(7)
    doubles = (rng.normal(size=400) * 10.0 ** rng.integers(-300, 300, size=400)).tolist() + [5e-324, -0.0, 1e308, 0.1, 1 / 3]
    for k in range(20):
        rec = _record(k, rng)
        rec.gamma_hat = doubles[k * 12:(k + 1) * 12]
        rec.model_shape = rng.normal(size=(21, 3))  # an array where a list is declared: written as the list
        rec.sigma_min = np.float64(doubles[300 + k])  # type: ignore[assignment]
        rec.frames_dropped = np.int64(k)  # type: ignore[assignment]
        rec.robot_status = {"fault": None, "rates": np.array([0.99, 1.0]), 3: {1.5, 2.5}, "inf": math.inf}
        line = row_json(rec)
        assert line.endswith(b"\n") and line.count(b"\n") == 1
        got = json.loads(line)
        assert got["gamma_hat"] == rec.gamma_hat and [math.copysign(1, v) for v in got["gamma_hat"]] == [math.copysign(1, v) for v in rec.gamma_hat]
        assert got["model_shape"] == rec.model_shape.tolist() and got["sigma_min"] == float(rec.sigma_min)
        assert got["robot_status"] == {"fault": None, "rates": [0.99, 1.0], "3": [1.5, 2.5], "inf": None}
        rec.model_shape, rec.robot_status = rec.model_shape.tolist(), {}
        rec.sigma_min, rec.frames_dropped = float(rec.sigma_min), int(rec.frames_dropped)
        assert json.loads(row_json(rec)) == json.loads(json.dumps(to_row(rec)))  # same keys, same values, NaN -> null
        assert (k % 2 == 0) or got["cosine"] is None
