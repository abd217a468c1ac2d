"""The run directory's readers return typed objects (issue 25): ``read_summary`` a TrialSummary,
``read_setup`` a RunSetup, the monitor's rows IterationRecords, the sweep's TrialRun both; one schema
(the dataclasses' fields) decides what is valid, and a problem names the key and what would be valid.

The reference for every value here is the file the test writes itself (RunWriter, or JSON by hand)."""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from pathlib import Path
from typing import Any

import pytest

from dloctl.loop.records import (
    IterationRecord,
    RunSetup,
    TrialSummary,
    from_row,
    required_keys,
    schema_problems,
)
from dloctl.loop.runfiles import check_trial_dir, read_setup, read_summary, summary_problems
from dloctl.loop.sinks import RunWriter


def _setup() -> RunSetup:
    return RunSetup("steel_cable", "biarm", 3, 2, [0.25, 0.5, 0.75], 3, [[0.1, 0.0, 0.0]] * 3, [[0.1, 0.0, 0.01]] * 3,
                    12.5, 1.0, 0.01, "/tmp/run", 1e-3, 0.1, 0.5, [0.01, 1.0], 0.8)


def _summary() -> TrialSummary:
    return TrialSummary("converged", "below 1 mm", 40, 0.5, 0.7, 12.5, 0.3, 0.4, 1.2, object="steel_cable",
                        task="biarm", seed=3, compute_rate_hz=900.0, cycle_rate_hz=100.0, wall_rate_hz=33.0, snaps=0)


def _record(k: int) -> IterationRecord:
    return IterationRecord(k, 0.01 * k, 0.03 * k, [1.0, 2.0, 3.0], 2.0, 3.0, [0.0] * 12, [0.0] * 12, [[0.0] * 6] * 2,
                           [[0.0] * 6] * 2, [[0.0] * 6] * 2, 1e-2, math.nan, 0.1, timing_ms={"cycle": 2.0})


def _write_run(run_dir: Path, n: int = 5) -> None:
    w = RunWriter(run_dir)
    w.on_start(_setup().to_dict())
    for k in range(n):
        w.on_iteration(_record(k))
    w.on_end(_summary())


def _is(value: Any, annotation: str) -> bool:
    """Whether ``value`` is of the field annotation ``annotation`` (the run formats' few kinds)."""
    kinds = {"str": str, "int": int, "float": float, "bool": bool, "list": list, "dict": dict}
    options = [a.strip() for a in annotation.split("|")]
    return any((value is None) if a == "None" else isinstance(value, kinds[a.split("[")[0]]) for a in options)


def test_the_readers_return_typed_objects(tmp_path: Path) -> None:
    from dloctl.sweep.collect import load_trial
    from dloctl.tui.follow import TraceFollower

    _write_run(tmp_path / "run")
    summary, problems, exists = read_summary(tmp_path / "run" / "summary.json")
    assert isinstance(summary, TrialSummary) and problems == [] and exists and summary == TrialSummary.from_dict(
        json.loads((tmp_path / "run" / "summary.json").read_text()))
    setup = read_setup(tmp_path / "run" / "setup.json")
    assert isinstance(setup, RunSetup) and setup.target == _setup().target and setup.seed == 3
    run = load_trial(tmp_path / "run")
    assert isinstance(run.summary, TrialSummary) and isinstance(run.setup, RunSetup) and run.seed == 3
    assert list(run.trace["iteration"]) == [0, 1, 2, 3, 4]
    follower = TraceFollower(tmp_path / "run")
    rows = follower.poll()
    assert [type(r) for r in rows] == [IterationRecord] * 5 and [r.iteration for r in rows] == [0, 1, 2, 3, 4]
    assert isinstance(follower.setup, RunSetup) and isinstance(follower.summary, TrialSummary)
    assert isinstance(check_trial_dir(tmp_path / "run").summary, TrialSummary)


def test_a_summary_read_back_holds_its_declared_types(tmp_path: Path) -> None:
    """What mypy checks a consumer against (the dataclass's annotations) is what the reader returns: an
    integer written for a float reads as a float, a null float as NaN, an optional null as None."""
    data = json.loads(_summary().to_json())
    data |= {"final_mean_error_mm": 1, "stiffness_scale": None, "time_to_1mm_s": None, "snaps": None}
    (tmp_path / "summary.json").write_text(json.dumps(data))
    summary, problems, _ = read_summary(tmp_path / "summary.json")
    assert summary is not None, problems
    hints = typing.get_type_hints(TrialSummary)
    for f in dataclasses.fields(TrialSummary):
        assert _is(getattr(summary, f.name), str(f.type)), (f.name, getattr(summary, f.name), hints[f.name])
    assert summary.final_mean_error_mm == 1.0 and math.isnan(summary.stiffness_scale)
    assert summary.time_to_1mm_s is None and summary.snaps is None
    setup = read_setup(_write_setup(tmp_path, _setup().to_dict() | {"tolerance_mm": 2, "gain_step": None}))
    assert setup is not None
    for f in dataclasses.fields(RunSetup):
        assert _is(getattr(setup, f.name), str(f.type)), (f.name, getattr(setup, f.name))
    assert setup.tolerance_mm == 2.0 and isinstance(setup.tolerance_mm, float) and math.isnan(setup.gain_step)


def _write_setup(tmp_path: Path, data: Any) -> Path:
    path = tmp_path / "setup.json"
    path.write_text(json.dumps(data))
    return path


def _wrong_value(annotation: str) -> Any:
    """A JSON value no field of ``annotation`` accepts."""
    return "text" if annotation.split(" ")[0] != "str" else 7


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(TrialSummary) if f.name != "schema_version"])
def test_a_summary_key_of_the_wrong_type_is_named_with_what_is_valid(tmp_path: Path, name: str) -> None:
    f = next(f for f in dataclasses.fields(TrialSummary) if f.name == name)
    bad = _wrong_value(str(f.type))
    (tmp_path / "summary.json").write_text(json.dumps(json.loads(_summary().to_json()) | {name: bad}))
    summary, problems, exists = read_summary(tmp_path / "summary.json")
    assert summary is None and exists and len(problems) == 1, problems
    assert problems[0].startswith(f"summary.json: {name!r} is {bad!r}, not "), problems


@pytest.mark.parametrize("name", required_keys(TrialSummary))
def test_a_summary_missing_a_key_is_named(tmp_path: Path, name: str) -> None:
    data = {k: v for k, v in json.loads(_summary().to_json()).items() if k != name}
    (tmp_path / "summary.json").write_text(json.dumps(data))
    summary, problems, _ = read_summary(tmp_path / "summary.json")
    assert summary is None and problems == [f"summary.json misses {name!r}"]


def test_the_summary_messages_the_report_shows() -> None:
    """The lines `dloctl report` prints for a corrupt summary (tests/test_sweep_faults.py checks them in
    the report): the key, the value and what would be valid."""
    good = json.loads(_summary().to_json())
    assert summary_problems([good]) == ["summary.json holds a JSON list, not an object"]
    assert summary_problems(good | {"iterations": "many"}) == ["summary.json: 'iterations' is 'many', not an integer >= 0"]
    assert summary_problems(good | {"iterations": -1}) == ["summary.json: 'iterations' is -1, not an integer >= 0"]
    assert summary_problems(good | {"snaps": 1.5}) == ["summary.json: 'snaps' is 1.5, not an integer >= 0 or null"]
    assert summary_problems(good | {"final_mean_error_mm": "0.3"}) == [
        "summary.json: 'final_mean_error_mm' is '0.3', not a number or null"]
    assert summary_problems(good | {"held_cycles": True}) == ["summary.json: 'held_cycles' is True, not an integer >= 0"]
    (status,) = summary_problems(good | {"status": "great"})
    assert status.startswith("summary.json: status 'great' is not one of converged, not_converged")
    old = {k: v for k, v in good.items() if k != "compute_rate_hz"} | {"loop_rate_hz": "fast"}  # an old name, checked as the new
    assert summary_problems(old) == ["summary.json: 'compute_rate_hz' is 'fast', not a number or null"]


def test_every_field_of_the_run_formats_has_a_check() -> None:
    """The schema is the dataclasses': a field of a type the check does not know fails here, not in a
    reader at run time."""
    for cls, make in ((TrialSummary, _summary), (RunSetup, _setup)):
        assert schema_problems(cls, dataclasses.asdict(make()), "x") == []
    assert schema_problems(RunSetup, {}, "setup.json")[0] == "setup.json misses 'object'"


def test_a_setup_that_does_not_check_is_not_read(tmp_path: Path) -> None:
    good = _setup().to_dict()
    assert read_setup(_write_setup(tmp_path, good)) == RunSetup.from_dict(good)
    assert read_setup(_write_setup(tmp_path, {k: v for k, v in good.items() if k != "target"})) is None
    assert read_setup(_write_setup(tmp_path, good | {"seed": "three"})) is None
    assert read_setup(_write_setup(tmp_path, [good])) is None
    (tmp_path / "setup.json").write_text('{"object": "steel')  # half written
    assert read_setup(tmp_path / "setup.json") is None


def test_an_older_summary_gets_the_rates_it_lacks_derived_from_its_counts(tmp_path: Path) -> None:
    """A summary from before cycle_rate_hz / wall_rate_hz: iterations / duration_s and iterations /
    wall_s (what the report always derived for it); a rate the file has (null included) is kept."""
    old = {k: v for k, v in json.loads(_summary().to_json()).items() if k not in ("cycle_rate_hz", "wall_rate_hz")}
    (tmp_path / "summary.json").write_text(json.dumps(old))
    summary, _, _ = read_summary(tmp_path / "summary.json")
    assert summary is not None and summary.cycle_rate_hz == 40 / 0.4 and summary.wall_rate_hz == 40 / 1.2
    # iterations > 0, so a derived rate would be a number: the file's null is kept as NaN, the absent one derived
    (tmp_path / "summary.json").write_text(json.dumps(old | {"cycle_rate_hz": None}))
    summary, _, _ = read_summary(tmp_path / "summary.json")
    assert summary is not None and math.isnan(summary.cycle_rate_hz) and summary.wall_rate_hz == 40 / 1.2


def test_a_partial_trace_row_reads_with_its_missing_keys_unknown() -> None:
    record = from_row({"iteration": 4, "time_s": 0.04, "errors_mm": [1.0], "cosine": None}, partial=True)
    assert record.iteration == 4 and record.errors_mm == [1.0] and math.isnan(record.cosine)
    assert math.isnan(record.sigma_min) and record.grippers == [] and record.updated is True
    assert from_row({"time_s": 0.0}, partial=True).iteration == -1
    with pytest.raises(ValueError, match=r"trace row: missing key 'wall_s'"):
        from_row({"iteration": 0, "time_s": 0.0})
