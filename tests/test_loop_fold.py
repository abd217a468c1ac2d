"""The loop's defences against the 2x model error and folds of the equilibrium branch, end to end on the
simulated rubber band (seed 4 of the biarm35 battery: its straight path to the target crosses a fold)."""

from __future__ import annotations

import numpy as np
import pytest
from loop_helpers import run_config

from dloctl.errors import ConfigError
from dloctl.loop.runner import build_trial
from dloctl.rod.so3 import exp_so3, log_so3

SEED4 = ("task=biarm", "object=rubber_band", "seed=4", "controller.end_targets=tangent", "controller.fold_release_s=0")


def _run(*overrides: str):
    trial = build_trial(run_config(*overrides), [])
    records = []

    class Keep:
        def on_start(self, info): ...
        def on_iteration(self, rec): records.append(rec)
        def on_end(self, summary): ...

    trial.sinks.append(Keep())
    return trial, trial.run(), records


def test_fold_guard_keeps_the_object_off_the_fold_and_converges():
    trial, summary, records = _run(*SEED4)
    assert summary.status == "converged" and summary.final_mean_error_mm < 1.0
    assert trial.world.snaps == 0  # the simulated object never jumped branches
    assert summary.fold_guard_cycles > 0 and any(r.fold_guarded for r in records)
    # the barrier itself bent steps (not only the null-space ascent), and the records say which
    assert trial.fold_guard.activations > 0 and summary.fold_barrier_cycles == trial.fold_guard.activations
    assert sum(r.fold_barrier for r in records) == summary.fold_barrier_cycles
    margins = np.array([r.fold_margin for r in records if r.updated and np.isfinite(r.fold_margin)])
    # the barrier is first order and the arms lag their targets, so the margin may dip below the floor,
    # but it stays well off the fold (h = 0)
    assert margins.min() > 0.5 * trial.cfg.controller.fold_floor
    # the stiffness estimate found the simulated object's factor (robot sim_rod: bending and torsion x2)
    assert summary.stiffness_scale == pytest.approx(2.0, rel=0.03)


def test_without_the_guard_the_same_trial_snaps_through():
    # on the model's map alone (controller.response off): with the map from the loop's own motion this
    # trial does not snap even without the guard (measured), which says nothing about the guard
    trial, summary, _ = _run(*SEED4, "controller.fold_zone=0", "controller.fold_ascent_zone=0", "controller.response.enabled=false")
    assert trial.world.snaps >= 1 and summary.status != "converged"
    assert summary.fold_guard_cycles == 0


# measured with the fit estimator's finite-difference columns: with its exact columns (the default)
# the barrier alone no longer snaps this seed, so the scene keeps the estimator it was found with
SEED29 = ("task=biarm", "object=rubber_band", "seed=29", "estimator.params.columns=fd")


def test_null_space_ascent_steers_around_a_fold_the_barrier_alone_cannot():
    # seed 29 of the rubber-band battery: with the barrier alone the guard stops at the fold, is
    # released and the object snaps (measured, session 2); the ascent keeps the margin from falling
    trial, summary, records = _run(*SEED29)
    assert summary.status == "converged" and summary.final_mean_error_mm < 1.0
    assert trial.world.snaps == 0
    # the ascent acted on cycles where the barrier did not
    assert summary.fold_guard_cycles > summary.fold_barrier_cycles == trial.fold_guard.activations
    assert any(r.fold_guarded and not r.fold_barrier for r in records)
    margins = np.array([r.fold_margin for r in records if r.updated and np.isfinite(r.fold_margin)])
    assert margins.min() > 0.5 * trial.cfg.controller.fold_floor  # well off the fold (h = 0) throughout
    assert summary.snaps == 0
    barrier_only, summary_b, _ = _run(*SEED29, "controller.fold_ascent_zone=0")
    assert barrier_only.world.snaps >= 1 and summary_b.status != "converged"
    assert summary_b.snaps == barrier_only.world.snaps  # the summary (and so the report) counts them


def test_trust_region_caps_every_end_increment():
    _, _, records = _run("task=biarm", "object=steel_cable", "seed=1", "task.max_iterations=60")
    c = run_config("task=biarm").controller
    max_t = c.step_limit * c.safety.max_speed_m_s / c.translation_gain
    max_r = c.step_limit * c.safety.max_angular_speed_rad_s / c.rotation_gain
    steps, binding = 0, 0
    for r in records:
        if not r.updated or not r.targets:
            continue
        for g, t in zip(r.grippers, r.targets, strict=True):
            dp = np.linalg.norm(np.subtract(t[:3], g[:3]))
            # the target's rotation is exp(Δθ) R_gripper, so log(R_t R_g^T) is the increment exactly
            dr = np.linalg.norm(log_so3(exp_so3(np.array(t[3:])) @ exp_so3(np.array(g[3:])).T))
            assert dp <= max_t * (1 + 1e-9) and dr <= max_r * (1 + 1e-9)
            binding += dp >= 0.999 * max_t or dr >= 0.999 * max_r
            steps += 1
        # eq. (3) on an increment inside the region asks for no more than the speed limits
        assert r.speed_scale >= 0.999
    assert steps > 50 and binding > 0  # the region was reached, so the bound was really exercised


@pytest.mark.parametrize(("key", "value"), [("end_targets", "chord"), ("fold_rate", "0"), ("step_limit", "-1"), ("fold_ascent_cap", "0"),
                          ("fold_ascent_cap", "nan"), ("fold_ascent_zone", "-0.01"), ("fold_ascent_rate", "2")])
def test_bad_controller_options_name_the_key(key, value):
    with pytest.raises(ConfigError, match=f"controller.*{key}"):
        build_trial(run_config("task=biarm", f"controller.{key}={value}"), [])
