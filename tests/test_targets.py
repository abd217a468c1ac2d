"""Target files (dloctl.target/1) carrying the grippers' poses with the markers (issue 28): written,
read back, compared; a file without them stays a markers-only target; bad gripper rows are refused in
one line naming the file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dloctl.config import ObjectConfig, TaskConfig, validate_task
from dloctl.contracts import Pose
from dloctl.errors import ConfigError
from dloctl.rod.so3 import exp_so3
from dloctl.targets import TARGET_SCHEMA, read_target, read_target_file, target_document

MARKERS = np.array([0.125, 0.25, 0.375])  # ObjectConfig()'s default markers
POINTS = [[0.1, 0.0, 0.3], [0.2, 0.05, 0.3], [0.3, 0.0, 0.3]]


def _poses(rng: np.random.Generator, n: int) -> list[Pose]:
    return [Pose(rng.uniform(-1, 1, 3), exp_so3(rng.uniform(-1.5, 1.5, 3))) for _ in range(n)]


def _write(tmp_path: Path, doc: dict[str, Any]) -> str:
    path = tmp_path / "target.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    return str(path)


def test_grippers_round_trip_through_the_file(tmp_path: Path) -> None:
    poses = _poses(np.random.default_rng(0), 2)
    doc = target_document("object", MARKERS.tolist(), POINTS, poses)
    assert doc["schema"] == TARGET_SCHEMA and len(doc["grippers"]) == 2 and len(doc["grippers"][0]) == 6
    back = read_target(_write(tmp_path, doc), "object", MARKERS, arms=2)
    np.testing.assert_array_equal(back.points, np.asarray(POINTS))
    assert back.grippers is not None
    for got, want in zip(back.grippers, poses, strict=True):
        # JSON keeps the floats exactly; exp(log(R)) is exact to rounding (a few ulps of 1)
        np.testing.assert_array_equal(got.p, want.p)
        np.testing.assert_allclose(got.R, want.R, rtol=0, atol=1e-14)
    np.testing.assert_allclose(back.gripper_rows(), doc["grippers"], rtol=0, atol=1e-13)  # log(exp(w)): rounding


def test_a_file_without_grippers_is_a_markers_only_target(tmp_path: Path) -> None:
    doc = target_document("object", MARKERS.tolist(), POINTS)
    assert "grippers" not in doc
    path = _write(tmp_path, doc)
    assert read_target(path, "object", MARKERS, arms=2).grippers is None
    np.testing.assert_array_equal(read_target_file(path, "object", MARKERS), np.asarray(POINTS))


@pytest.mark.parametrize(("grippers", "arms", "match"), [
    ([[0, 0, 0, 0, 0]], None, "grippers must be one or two rows of"),
    ([[0, 0, 0, 0, 0, float("nan")]], None, "grippers must be one or two rows of"),
    ([[11.0, 0, 0, 0, 0, 0]], None, "grippers must be one or two rows of"),  # beyond ±10 m
    ([[0, 0, 0, 7.0, 0, 0]], None, "grippers must be one or two rows of"),  # rotation vector above 2π
    ([[0, 0, 0, 0, 0, 0]] * 3, None, "grippers must be one or two rows of"),
    ("abc", None, "grippers must be"),
    ([[0, 0, 0, 0, 0, 0]], 2, "holds 1 gripper poses; the task has 2 arms"),
])
def test_bad_gripper_rows_are_refused_naming_the_file(tmp_path: Path, grippers: Any, arms: int | None, match: str) -> None:
    doc = {**target_document("object", MARKERS.tolist(), POINTS), "grippers": grippers}
    with pytest.raises(ConfigError, match=rf"task\.target_file '.*target\.json'.*{match}"):
        read_target(_write(tmp_path, doc), "object", MARKERS, arms)


def test_validate_task_checks_the_grippers_against_the_tasks_arms(tmp_path: Path) -> None:
    poses = _poses(np.random.default_rng(1), 1)
    path = _write(tmp_path, target_document("object", MARKERS.tolist(), POINTS, poses))
    validate_task(ObjectConfig(), TaskConfig(arms=1, target="file", target_file=path))
    with pytest.raises(ConfigError, match="holds 1 gripper poses; the task has 2 arms"):
        validate_task(ObjectConfig(), TaskConfig(arms=2, target="file", target_file=path))


def test_a_runs_final_target_carries_the_grippers_read_with_its_last_markers(tmp_path: Path) -> None:
    """final_target.json: the last cycle's markers and the gripper poses read in that same cycle (the
    trace's last row holds both), so `task.target=file` of it knows its end poses."""
    from loop_helpers import run_trial

    from dloctl.loop.records import read_trace

    _, summary = run_trial(tmp_path, "object=steel_cable", "task=biarm", "seed=2", "task.max_iterations=12")
    assert summary.iterations == 12
    last = read_trace(str(tmp_path / "trace.jsonl"))[-1]
    doc = json.loads((tmp_path / "final_target.json").read_text(encoding="utf-8"))
    np.testing.assert_array_equal(np.asarray(doc["points"]), np.asarray(last["markers"]))
    np.testing.assert_allclose(np.asarray(doc["grippers"]), np.asarray(last["grippers"]), rtol=0, atol=1e-12)  # both rounded from one pose
    back = read_target(str(tmp_path / "final_target.json"), "steel_cable", np.asarray(doc["marker_s"]), arms=2)
    assert back.grippers is not None and len(back.grippers) == 2
