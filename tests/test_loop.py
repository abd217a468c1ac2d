"""Closed-loop acceptance in simulation (issue 3), asserted on the run's own outputs.

Every run uses the defaults unless stated: the true object is 2x stiffer in bending and torsion than
the controller's model (robot.params.bending_factor/torsion_factor = 2) and markers carry 0.2 mm noise.
Seeds are fixed; the README's results section reports the success rate over whole batteries.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from loop_helpers import run_config, run_trial

WINDOW = run_config().task.window  # iterations below tolerance that end a trial (conf/task/biarm.yaml)


def _trace(run_dir):
    return pd.read_json(run_dir / "trace.jsonl", lines=True)


def _summary(run_dir):
    return json.loads((run_dir / "summary.json").read_text())


def _assert_converged(run_dir, summary):
    assert summary.status == "converged", summary.reason
    trace = _trace(run_dir)
    on_disk = _summary(run_dir)
    assert on_disk["status"] == "converged"
    assert len(trace) == summary.iterations == on_disk["iterations"]
    # the last `task.window` measured errors are all below the task's tolerance (1 mm)
    setup = json.loads((run_dir / "setup.json").read_text())
    assert setup["tolerance_mm"] == 1.0
    assert (trace["mean_error_mm"].tail(WINDOW) < setup["tolerance_mm"]).all()
    assert on_disk["final_mean_error_mm"] < 1.0
    assert trace["mean_error_mm"].iloc[0] > 20.0  # it really started far from the target
    assert on_disk["time_to_1mm_s"] is not None
    return trace


@pytest.mark.slow
def test_steel_cable_biarm_converges_with_wrong_stiffness(tmp_path):
    cfg = run_config("object=steel_cable", "task=biarm")
    assert cfg.robot.params["bending_factor"] == 2.0 and cfg.robot.params["torsion_factor"] == 2.0
    assert cfg.perception.params["noise_std_m"] == pytest.approx(2e-4)
    trial, summary = run_trial(tmp_path, "object=steel_cable", "task=biarm", "seed=1")
    # the true object really differs from the model by the factors
    ratio = trial.world.model.bending_stiffness / trial.model.bending_stiffness
    assert np.allclose(ratio, 2.0)
    trace = _assert_converged(tmp_path, summary)
    # grippers never farther apart than L (1 - margin)
    g = np.array(trace["grippers"].tolist())
    sep = np.linalg.norm(g[:, 1, :3] - g[:, 0, :3], axis=1)
    assert sep.max() <= trial.model.length * (1 - cfg.controller.safety.separation_margin) + 1e-9


@pytest.mark.slow
def test_rubber_band_biarm_converges_with_wrong_stiffness(tmp_path):
    _, summary = run_trial(tmp_path, "object=rubber_band", "task=biarm", "seed=5")
    _assert_converged(tmp_path, summary)


@pytest.mark.slow
def test_sheathed_cable_single_arm_converges_with_masked_jacobian(tmp_path):
    trial, summary = run_trial(
        tmp_path, "object=sheathed_cable", "task=single_arm", "jacobian=fd_masked", "seed=0"
    )
    trace = _assert_converged(tmp_path, summary)
    # the clamped end never moves in the estimate: p0 stays at the base pose
    gh = np.array([row for row in trace["gamma_hat"] if row])
    assert np.abs(gh[:, :3] - np.array(trial.base.p)).max() < 1e-12
    assert len(trace["grippers"].iloc[0]) == 1


def test_unattainable_target_ends_not_converged_with_arms_stopped(tmp_path):
    # objective points 0.4 m below a reachable shape: spacing is valid, but the arms may not follow
    # them there (workspace box floor at z = -0.25 m), so the error cannot go to zero.
    pts = [[x, 0.0, -0.6] for x in (0.125, 0.25, 0.375)]
    trial, summary = run_trial(
        tmp_path, "object=rubber_band", "task=biarm", "task.target=points",
        f"task.target_points={json.dumps(pts)}", "task.stall_s=1.5", "task.timeout_s=6",
        "controller.safety.workspace_min=[-1.0,-1.0,-0.25]", "seed=2",
    )
    assert summary.status == "not_converged"
    assert "stalled" in summary.reason or "timeout" in summary.reason
    assert summary.final_mean_error_mm > 100
    assert trial.plugins.robot.stopped
    assert np.abs(trial.plugins.robot.velocities()).max() == 0.0
    assert _summary(tmp_path)["reason"] == summary.reason


def test_missing_markers_hold_the_arms_and_are_counted(tmp_path):
    _, summary = run_trial(
        tmp_path, "object=rubber_band", "seed=3", "perception.params.dropout_probability=0.2",
        "task.timeout_s=1.0",
    )
    trace = _trace(tmp_path)
    held = trace[trace["held"]]
    assert len(held) > 0 and summary.held_cycles == len(held)
    assert set(held["hold_reason"]) == {"markers missing or NaN"}
    # a held cycle commands zero velocity
    assert all(np.abs(np.array(c)).max() == 0.0 for c in held["commands"])


def test_stale_perception_stops_safely(tmp_path):
    _, summary = run_trial(
        tmp_path, "object=rubber_band", "seed=3", "perception.params.freeze_after_s=0.3",
        "controller.safety.stale_timeout_s=0.2",
    )
    assert summary.status == "safety_stop"
    assert "perception stale" in summary.reason
    assert summary.duration_s == pytest.approx(0.3 + 0.2, abs=0.05)


def test_stability_monitor_stops_below_threshold(tmp_path):
    _, summary = run_trial(tmp_path, "object=rubber_band", "seed=3", "controller.safety.sigma_min=1.0")  # the largest valid threshold
    assert summary.status == "safety_stop"
    assert summary.reason.startswith("stability: sigma_min")
    assert summary.iterations == 1


def test_same_seed_same_trial_bit_for_bit(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    run_trial(a, "object=rubber_band", "seed=4", "task.timeout_s=0.5")
    run_trial(b, "object=rubber_band", "seed=4", "task.timeout_s=0.5")
    ta, tb = _trace(a), _trace(b)
    assert len(ta) == len(tb) > 10
    assert ta["errors_mm"].tolist() == tb["errors_mm"].tolist()
    assert ta["commands"].tolist() == tb["commands"].tolist()


def test_trace_round_trip_and_cosine_metric(tmp_path):
    _, summary = run_trial(tmp_path, "object=rubber_band", "seed=5")
    trace = _trace(tmp_path)
    expected = {"iteration", "time_s", "errors_mm", "mean_error_mm", "max_error_mm", "gamma_hat",
                "gamma_next", "grippers", "targets", "commands", "sigma_min", "cosine", "gain",
                "t_perception_ms", "t_estimation_ms", "t_jacobian_ms", "t_law_ms", "t_robot_ms"}
    assert expected <= set(trace.columns)
    per_point = trace[[c for c in trace.columns if c.startswith("error_") and c.endswith("_mm")]]
    assert per_point.shape[1] == 3
    assert np.allclose(per_point.mean(axis=1), trace["mean_error_mm"])
    cos = trace["cosine"].dropna()
    assert len(cos) > 0 and ((cos >= -1) & (cos <= 1)).all()
    assert summary.mean_cosine == pytest.approx(cos.mean())


def test_a_failing_display_sink_is_detached_and_the_trial_goes_on(tmp_path, capsys):
    from loop_helpers import run_config

    from dloctl.loop.runner import build_trial
    from dloctl.loop.sinks import RunWriter

    class Broken:
        def on_start(self, info):
            pass

        def on_iteration(self, record):
            raise RuntimeError("terminal went away")

        def on_end(self, summary):
            raise AssertionError("detached sinks are not called again")

    cfg = run_config("object=rubber_band", "seed=3", "task.timeout_s=0.3")
    summary = build_trial(cfg, [RunWriter(tmp_path), Broken()]).run()
    assert summary.status == "not_converged" and summary.iterations > 10
    assert "display Broken failed (terminal went away); detached" in capsys.readouterr().err
    trace = _trace(tmp_path)
    assert len(trace) == summary.iterations
    assert {"frame_seq", "frame_age_s", "supervisor", "speed_scale"} <= set(trace.columns)
    assert (trace["frame_age_s"] == 0).all()  # sim perception delivers a frame every cycle
