"""The divergence guard's retreat (controller.divergence.retreat) and the end-of-trial return to the
best poses (task.return_to_best): the arms retrace their path since the best error.

Reference values: trials of the robustness battery's heterogeneous steel cable measured in this
configuration (docs/robustness.md, "No runaway")."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dloctl.contracts import Pose
from dloctl.loop.retreat import PATH_STEP_M, begin_retrace, record_path, retreat_done, return_to_best
from dloctl.loop.state import LoopState

HETEROGENEOUS = ("object=steel_cable", "robot.params.profile_breaks=[0,0.25,0.6,1]", "robot.params.profile_factors=[0.5,2.0,1.0]")


def _poses(x: float) -> list[Pose]:
    return [Pose(np.array([x, 0.0, 0.0]), np.eye(3)), Pose(np.array([x + 0.5, 0.0, 0.0]), np.eye(3))]


def _state() -> LoopState:
    return LoopState(clock=None, progress=None, cosines=None, guard=None, end_targets="tangent")  # type: ignore[arg-type]


def test_the_path_since_the_best_error_is_kept_in_waypoints_and_retraced_newest_first() -> None:
    st = _state()  # only the path bookkeeping, no plugins
    for i, mean in enumerate([10.0, 8.0, 9.0, 9.5, 12.0, 15.0]):
        st.mean = mean
        record_path(st, _poses(i * 1e-3))  # 1 mm a cycle
    assert st.best_mean == 8.0 and st.best_grippers is not None and float(st.best_grippers[0].p[0]) == pytest.approx(1e-3)
    # waypoints about PATH_STEP_M apart after the best (x = 1 mm), every 1 mm step that left the last one's 2 mm
    first = [float(w[0].p[0]) for w in st.path]
    assert first == pytest.approx([3e-3, 5e-3])
    st.mean = 7.0  # a new best restarts the path
    record_path(st, _poses(0.01))
    assert st.best_mean == 7.0 and st.path == []
    for i in range(1, 8):
        st.mean = 7.0 + i
        record_path(st, _poses(0.01 + i * 1e-3))
    xs = [float(w[0].p[0]) for w in st.path]
    assert len(xs) >= 2 and all(b - a >= PATH_STEP_M - 1e-9 for a, b in zip([0.01, *xs], xs, strict=False))
    begin_retrace(st, lambda: pytest.fail("the best poses are known: the current ones are not read"))
    assert st.retreat_to is not None and float(st.retreat_to[0].p[0]) == pytest.approx(xs[-1])
    st.retreat_until = math.inf
    visited = [float(st.retreat_to[0].p[0])]
    for _ in range(20):  # the arms reach each waypoint: on to the previous one, back to the best poses
        if retreat_done(st, st.retreat_to, 0.0):
            break
        visited.append(float(st.retreat_to[0].p[0]))
    assert visited == pytest.approx([*xs[::-1], 0.01])  # newest waypoint first, the best poses last
    assert not st.retreat_path
    assert not retreat_done(st, _poses(0.0115), 0.0)  # 1.5 mm from the best poses: not back yet
    assert retreat_done(st, _poses(0.0105), 0.0)  # within BACK_M
    st.retreat_until = -1.0
    assert retreat_done(st, _poses(0.5), 0.0)  # out of time


def _trace(run_dir):
    return [json.loads(line) for line in (run_dir / "trace.jsonl").read_text().splitlines()]


@pytest.mark.slow
def test_a_runaway_ends_near_its_best_error_with_the_guard_retreating(tmp_path) -> None:
    """Seed 102: unguarded the error falls to 137.6 mm and then runs away to 192 mm (measured); with
    the guard retreating it ends within 3 mm of its best, not converged, saying why."""
    from loop_helpers import run_trial

    _, off = run_trial(tmp_path / "off", *HETEROGENEOUS, "seed=102")
    best_off = min(r["mean_error_mm"] for r in _trace(tmp_path / "off"))
    assert off.final_mean_error_mm > best_off + 10.0, (off.final_mean_error_mm, best_off)

    _, on = run_trial(tmp_path / "on", *HETEROGENEOUS, "seed=102", "controller.divergence.enabled=true",
                      "controller.divergence.retreat=true")
    rows = _trace(tmp_path / "on")
    best = min(r["mean_error_mm"] for r in rows)
    assert on.status == "not_converged" and on.final_mean_error_mm <= best + 3.0, (on, best)
    assert sum("retreat 1 to the poses of the best error" in r["event"] for r in rows) == 1
    retreating = [r for r in rows if not r["updated"] and not r["held"]]
    assert retreating  # cycles that drove the arms back without a shape step


@pytest.mark.parametrize("on, mean, returns", [(True, 12.0, True), (True, 8.5, False), (False, 12.0, False)])
def test_a_not_converged_end_returns_to_the_best_poses_only_when_asked_and_above_the_margin(on, mean, returns) -> None:
    from loop_helpers import run_config

    cfg = run_config(f"task.return_to_best={str(on).lower()}", "task.return_margin_mm=1.0")
    st = _state()
    st.mean = 8.0
    record_path(st, _poses(0.0))
    st.mean = mean
    record_path(st, _poses(0.01))
    event = return_to_best(st, "timeout", 3.0, cfg.task, lambda: pytest.fail("the best poses are known"))
    assert bool(event) is returns
    if returns:
        assert st.retreat_end == "timeout" and st.retreat_until == pytest.approx(3.0 + cfg.task.return_timeout_s)
        assert st.retreat_to is not None and "returning the arms to the poses of the best error 8.00 mm" in event
    else:
        assert st.retreat_to is None and st.retreat_end == ""
