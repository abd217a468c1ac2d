"""sim_rod's model errors beyond stiffness (docs/robustness.md): markers off their arclengths, length,
weight per length, grasp offsets, plastic creep. Each is checked against its definition on the true
object (the physics references are stated per test), then the battery's case machinery.

The rod is test_sim's 0.5 m rubber band on a 50-step grid.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from dloctl import registry
from dloctl.contracts import PluginContext, SimulationTruth
from dloctl.errors import ConfigError
from dloctl.rod import RodModel
from dloctl.rod.so3 import exp_so3, log_so3
from tests.test_sim import DT, END, LENGTH, MARKERS, POSE_TOL_M, POSE_TOL_RAD, START, context, small_model


def robot_with(seed: int = 0, arms: int = 2, model: RodModel | None = None, **params: object):  # type: ignore[no-untyped-def]
    ctx = context(arms, seed)
    if model is not None:
        ctx = PluginContext(model=model, marker_s=ctx.marker_s, arms=arms, rng=ctx.rng, base_pose=ctx.base_pose,
                            initial_poses=ctx.initial_poses, dt_s=DT)
    return registry.build("robot", "sim_rod", params, ctx)


def test_no_error_options_leave_the_true_object_and_every_draw_as_before() -> None:
    plain, zero = robot_with(), robot_with(marker_arclength_error_m=0.0, length_error=0.0, grasp_offset_m=0.0)
    np.testing.assert_array_equal(plain.world.marker_s, MARKERS)
    assert plain.world.model.length == LENGTH and plain.world.grasp is None and zero.world.grasp is None
    np.testing.assert_array_equal(plain.world.shape.p, zero.world.shape.p)


def test_marker_arclengths_are_drawn_within_the_magnitude_and_the_markers_sit_there() -> None:
    a = 0.005
    offsets = []
    for seed in range(40):
        robot = robot_with(seed, marker_arclength_error_m=a)
        d = robot.world.marker_s - MARKERS
        offsets.append(d)
        shape = robot.world.shape
        np.testing.assert_array_equal(robot.world.markers(), np.array([shape.at(s).p for s in robot.world.marker_s]))
        assert isinstance(robot, SimulationTruth)
        assert robot.truth()["marker_s"] == robot.world.marker_s.tolist()
    d = np.concatenate(offsets)
    # uniform on [-a, a]: all inside, spread over it (120 draws: the extremes come within 5 % of the bounds)
    assert np.all(np.abs(d) <= a) and d.min() < -0.9 * a and d.max() > 0.9 * a and abs(d.mean()) < 0.2 * a
    # a different seed, a different realization; the same seed, the same one
    np.testing.assert_array_equal(robot_with(3, marker_arclength_error_m=a).world.marker_s, offsets[3] + MARKERS)


def test_length_and_weight_errors_scale_the_true_rod() -> None:
    robot = robot_with(5, length_error=0.01, weight_error=0.2)
    t = robot.truth()
    model = robot.world.model
    assert 0.99 <= t["length_factor"] <= 1.01 and t["length_factor"] != 1.0 and 0.8 <= t["weight_factor"] <= 1.2
    assert model.length == pytest.approx(LENGTH * t["length_factor"], rel=1e-15)
    assert robot.world.shape.s[-1] == pytest.approx(model.length, rel=1e-12)  # the solved shape is that long
    base = small_model()
    np.testing.assert_allclose(model.linear_density, base.linear_density * t["weight_factor"], rtol=1e-15)
    # the weight the grippers carry: n(0) - n(L) = ρ A L g (test_sim's force balance) with the true ρ A and L
    w = robot.wrenches()
    np.testing.assert_allclose(w[0, :3] + w[1, :3], base.weight * t["weight_factor"] * t["length_factor"], rtol=1e-9, atol=1e-12)


def test_a_grasp_offset_puts_each_rod_end_off_its_tcp_and_the_wrench_is_taken_about_the_tcp() -> None:
    robot = robot_with(2, grasp_offset_m=0.003, grasp_offset_rad=0.05)
    offsets = robot.truth()["grasp_offsets"]
    assert len(offsets) == 2
    shape = robot.world.shape
    for k, (g, off) in enumerate(zip(robot.grippers(), offsets, strict=True)):
        d, w = np.array(off["translation_m"]), np.array(off["rotation_rad"])
        assert np.all(np.abs(d) <= 0.003) and np.all(np.abs(w) <= 0.05) and np.any(d) and np.any(w)
        # definition: end = gripper * offset (the offset in the gripper's frame)
        end = -1 if k else 0
        assert np.linalg.norm(shape.p[end] - (g.p + g.R @ d)) <= POSE_TOL_M
        assert np.linalg.norm(log_so3(shape.R[end] @ (g.R @ exp_so3(w)).T)) <= POSE_TOL_RAD
    # Static balance of the free body "object" about the world origin (reference: Newton-Euler for a
    # body at rest): the wrenches it exerts on the grippers, each moment about its TCP, carry the weight
    # and its moment: Σ (m_i + p_gi x f_i) = ∫ p x ρAg ds, Σ f_i = W. Taking the moments about the
    # rod ends instead (ignoring the offsets) breaks the balance by ~|d| |f|.
    w = robot.wrenches()
    g = robot.grippers()
    model = robot.world.model
    f = model.linear_density[0] * model.gravity
    integrand = np.cross(shape.p, f)
    h = np.diff(shape.s)
    weight_moment = np.sum(0.5 * (integrand[1:] + integrand[:-1]) * h[:, None], axis=0)
    about_tcp = sum(w[i, 3:] + np.cross(g[i].p, w[i, :3]) for i in range(2))
    wrong = sum(w[i, 3:] + np.cross(shape.p[0 if i == 0 else -1], w[i, :3]) for i in range(2))
    err, err_wrong = np.linalg.norm(about_tcp - weight_moment), np.linalg.norm(wrong - weight_moment)
    assert err < 1e-5 < err_wrong  # trapezoid error ~1e-6 N m here (test_sim's bound); the offsets' lever ~1e-4


def test_single_arm_offsets_only_the_held_end() -> None:
    robot = robot_with(4, arms=1, grasp_offset_m=0.003)
    assert len(robot.truth()["grasp_offsets"]) == 1
    shape = robot.world.shape
    assert np.linalg.norm(shape.p[0] - START.p) <= POSE_TOL_M  # the clamp holds s = 0 where it is
    d = np.array(robot.truth()["grasp_offsets"][0]["translation_m"])
    assert np.linalg.norm(shape.p[-1] - (END.p + END.R @ d)) <= POSE_TOL_M


def weightless() -> RodModel:
    return small_model().with_options(gravity=np.zeros(3))


def moment_rms(robot) -> float:  # type: ignore[no-untyped-def]
    return float(np.sqrt(np.mean(np.sum(robot.world.shape.m ** 2, axis=1))))


def test_plastic_creep_relaxes_the_bending_moment_at_the_rate_of_its_time_constant() -> None:
    """Reference (docs/robustness.md): with the ends held still and no load, u* -> u* + (dt / τ)(u - u*)
    leaves the current shape an equilibrium of the new rest curvature with every internal moment scaled
    by (1 - dt / τ) (the first variation of the elastic energy scales alike), so the moment decays as
    (1 - dt / τ)^k — up to the part of u - u* that varies inside a piece, which a piecewise-constant u*
    cannot follow. Bent into a 3D shape first; then held."""
    tau = 0.5
    robot = robot_with(0, model=weightless(), creep_time_s=tau, creep_pieces=25)
    elastic = robot_with(0, model=weightless())
    bend = np.array([[0.0, 0.02, 0.0, 0.4, 0.0, 0.0], [0.0, -0.02, 0.01, 0.0, 0.6, 0.0]])
    for r in (robot, elastic):
        for _ in range(10):
            r.command(bend, DT)
        for _ in range(10):  # the grippers brake within their acceleration limits (<= 5 steps), then stand
            r.command(np.zeros((2, 6)), DT)
        assert not np.any(r.velocities())
    m0, m_el = moment_rms(robot), moment_rms(elastic)
    assert m0 > 0.01 and m_el > m0  # bent, and already relaxed a little while bending
    shape0 = robot.world.shape.p.copy()
    steps = 35  # (1 - 0.02)^35 = 0.49
    for _ in range(steps):
        robot.command(np.zeros((2, 6)), DT)
        elastic.command(np.zeros((2, 6)), DT)
    ratio, expected = moment_rms(robot) / m0, (1 - DT / tau) ** steps
    assert expected * 0.95 <= ratio <= expected + 0.1, (ratio, expected)
    # held still, the shape moves only by what the piecewise u* cannot follow (~1 mm here, against the
    # ~2 cm the bend moved it) and its ends stay in the grippers
    moved = np.abs(robot.world.shape.p - shape0).max()
    assert moved < 0.005 * LENGTH and np.abs(robot.world.shape.p[[0, -1]] - shape0[[0, -1]]).max() <= POSE_TOL_M
    assert moment_rms(elastic) == pytest.approx(m_el, rel=1e-9)  # no creep: the held shape keeps its moment


def test_error_magnitudes_out_of_range_are_refused_naming_the_key() -> None:
    for key, value in (("marker_arclength_error_m", 0.2), ("length_error", -0.01), ("weight_error", 1.0),
                       ("grasp_offset_rad", 2.0), ("creep_time_s", -1.0), ("creep_pieces", 0)):
        with pytest.raises(ConfigError, match=key):
            robot_with(**{key: value})


# ---------------------------------------------------------------------------------------------- the battery
def test_the_robustness_battery_expands_into_one_sweep_per_case() -> None:
    from dloctl.sweep.battery import load_battery

    b = load_battery("robustness")
    cases = b.case_batteries()
    assert [c.name for c in cases][:2] == ["robustness-baseline", "robustness-heterogeneous"] and len(cases) == len(b.cases) >= 11
    grasp = next(c for c in cases if c.name == "robustness-grasp")
    assert grasp.overrides[:2] == b.overrides and "robot.params.grasp_offset_m=0.003" in grasp.overrides
    assert all(c.seed_list() == list(range(100, 135)) and not c.cases for c in cases)
    assert [c.name for c in b.case_batteries(["slip", "markers"])] == ["robustness-slip", "robustness-markers"]
    with pytest.raises(ConfigError, match="no case 'nope'; valid: baseline"):
        b.case_batteries(["nope"])
    with pytest.raises(ConfigError, match="has no cases"):
        load_battery("biarm35").case_batteries(["x"])


def test_a_bad_case_is_refused_before_anything_runs(tmp_path: Path) -> None:
    from dloctl.sweep.battery import load_battery

    bad = tmp_path / "b.yaml"
    bad.write_text("objects: [steel_cable]\ntrials: 2\ncases:\n  Bad/name: []\n")
    with pytest.raises(ConfigError, match="case name 'Bad/name'"):
        load_battery(str(bad))
    bad.write_text("objects: [steel_cable]\ntrials: 2\ncases:\n  a: [seed=3]\n")
    with pytest.raises(ConfigError, match="seeds and objects are set by the battery"):
        load_battery(str(bad))


def test_each_case_runs_as_its_own_sweep_from_the_cli(tmp_path: Path) -> None:
    import subprocess
    import sys

    (tmp_path / "mini.yaml").write_text(
        "overrides: [task=biarm, ui=none, task.timeout_s=1]\nobjects: [rubber_band]\nseeds: [100]\n"
        "cases:\n  plain: []\n  markers: [robot.params.marker_arclength_error_m=0.005]\n")
    proc = subprocess.run([sys.executable, "-m", "dloctl.cli", "sweep", "battery=mini.yaml", "-q", "-j", "1"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    sweeps = tmp_path / "runs" / "sweeps"
    assert sorted(p.name for p in sweeps.iterdir()) == ["mini-markers_rubber_band", "mini-plain_rubber_band"]
    truth = [json.loads((sweeps / f"mini-{c}_rubber_band" / "trial_s100" / "setup.json").read_text())["object_truth"]
             for c in ("plain", "markers")]
    assert not any(truth[0]["marker_offsets_m"]) and all(0 < abs(d) <= 0.005 for d in truth[1]["marker_offsets_m"])
    assert "mini-plain" in proc.stdout and "mini-markers" in proc.stdout  # the comparison table names both
    assert math.isfinite(json.loads((sweeps / "mini-markers_rubber_band" / "trial_s100" / "summary.json").read_text())["final_mean_error_mm"])
