"""The whole shape's error (dloctl.loop.shape_error) and its place in summary.json and the sweep rows.

Reference values: shapes built here (a straight rod along z, moved rigidly), so the distances and
angles are known in closed form."""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from dloctl.loop.shape_error import whole_shape_error
from dloctl.rod.so3 import exp_so3


def _straight(n: int = 101, length: float = 0.5, R: np.ndarray | None = None, offset=(0.0, 0.0, 0.0)) -> SimpleNamespace:
    R = np.eye(3) if R is None else R
    s = np.linspace(0.0, length, n)
    p = (R @ np.stack([np.zeros(n), np.zeros(n), s])).T + np.asarray(offset)
    return SimpleNamespace(p=p, R=np.repeat(R[None], n, axis=0))


def test_a_translated_rod_is_off_by_the_translation_everywhere() -> None:
    e = whole_shape_error(_straight(offset=(0.003, 0.0, 0.004)), _straight())
    assert e["shape_error_mean_mm"] == pytest.approx(5.0) and e["shape_error_max_mm"] == pytest.approx(5.0)
    assert e["end_position_error_mm"] == pytest.approx([5.0, 5.0]) and e["end_angle_error_deg"] == pytest.approx([0.0, 0.0], abs=1e-9)


def test_a_rod_turned_about_its_s0_end_grows_linearly_along_s() -> None:
    a = 0.1  # rad about x at s = 0: a node at s is off by 2 s sin(a / 2)
    e = whole_shape_error(_straight(R=exp_so3(np.array([a, 0.0, 0.0]))), _straight())
    chord = 2 * 0.5 * math.sin(a / 2) * 1e3
    assert e["shape_error_max_mm"] == pytest.approx(chord) and e["end_position_error_mm"] == pytest.approx([0.0, chord], abs=1e-9)
    assert e["shape_error_mean_mm"] == pytest.approx(chord / 2, rel=1e-9)  # nodes evenly in s
    assert e["end_angle_error_deg"] == pytest.approx([math.degrees(a)] * 2)


def test_grids_of_different_sizes_are_compared_at_the_same_relative_arclength() -> None:
    e = whole_shape_error(_straight(n=41), _straight(n=201))
    assert e["shape_error_max_mm"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("obj", ["rubber_band", "steel_cable"])
def test_the_null_space_brings_the_whole_shape_where_the_markers_alone_do_not(tmp_path, obj) -> None:
    """Seed 0 (measured): with the markers alone (the default, controller.shape_gain=0) they end below
    1 mm while the rod's node-wise max is 47 mm (rubber band) / 23 mm (steel cable) off and the s = L end
    turned by more than 120 degrees; with the null-space step towards the target's end poses
    (controller.shape_gain=1) the whole rod ends within about 1 mm."""
    from loop_helpers import run_trial

    _, off = run_trial(tmp_path / "off", f"object={obj}", "seed=0")
    assert off.status == "converged" and off.final_mean_error_mm < 1.0
    assert off.shape_error_max_mm > 10.0 and max(off.end_angle_error_deg) > 90.0
    assert len(off.end_position_error_mm) == 2 and max(off.end_position_error_mm) <= off.shape_error_max_mm + 1e-9
    assert off.best_mean_error_mm <= off.final_mean_error_mm
    # the trace's per-cycle whole-shape error: the node-wise max of the row's true shape (21 nodes) from the
    # target's same nodes (shapes.json's 41 target nodes, every other one), recomputed from the files
    import json

    rows = [json.loads(ln) for ln in (tmp_path / "off" / "trace.jsonl").read_text().splitlines() if ln.strip()]
    target = np.asarray(json.loads((tmp_path / "off" / "shapes.json").read_text())["target"])[::2]
    for row in (rows[0], rows[len(rows) // 2], rows[-1]):
        want = float(np.max(np.linalg.norm(np.asarray(row["true_shape"]) - target, axis=1))) * 1e3
        assert row["shape_error_max_mm"] == pytest.approx(want, abs=1e-3)  # true_shape is rounded to 0.1 µm
    assert rows[-1]["shape_error_max_mm"] <= off.shape_error_max_mm + 1e-6  # 21 of the summary's 41 nodes
    _, on = run_trial(tmp_path / "on", f"object={obj}", "seed=0", "controller.shape_gain=1")
    assert on.status == "converged" and on.final_mean_error_mm < 1.0
    assert on.shape_error_max_mm < 5.0 and max(on.end_angle_error_deg) < 5.0
    # it converged once the grippers were within task.end_tolerance_mm (2 mm) of the target's end poses,
    # recomputed from the files: the last row's grippers against setup.json's target grippers
    assert "the ends within 2 mm of the target's end poses" in on.reason
    last = json.loads((tmp_path / "on" / "trace.jsonl").read_text().splitlines()[-1])
    goal = json.loads((tmp_path / "on" / "setup.json").read_text())["target_grippers"]
    assert max(float(np.linalg.norm(np.subtract(g[:3], t[:3]))) for g, t in zip(last["grippers"], goal, strict=True)) * 1e3 < 2.0


def test_the_null_space_step_leaves_the_markers_and_moves_the_ends_as_far_as_they_are_free() -> None:
    """A linear scene built here: 9 marker rows on 12 columns (3 free directions), G = ∂u/∂Γ0 invertible;
    the step must be invisible to the markers (J step = 0) and, in the free directions, exactly the Γ0
    change that brings the ends to their goal (a gain of 1 reaches it in one step)."""
    from dloctl.contracts import JacobianResult, Pose
    from dloctl.control.law import null_space_step

    rng = np.random.default_rng(3)
    J = rng.normal(size=(9, 12))
    J_end = rng.normal(size=(6, 12))
    jac = JacobianResult(J, np.ones(12), np.ones(12, dtype=bool), np.zeros((3, 3)), Pose(np.zeros(3), np.eye(3)), J_end)
    e_u = rng.normal(size=12)
    step = null_space_step(jac, 2, e_u, 1.0)
    assert np.linalg.norm(J @ step) < 1e-9 * np.linalg.norm(step)
    G = np.vstack([np.eye(6, 12), J_end])
    x = np.linalg.solve(G, e_u)
    _, _, Vt = np.linalg.svd(J)
    N = Vt[9:].T @ Vt[9:]
    assert np.allclose(step, N @ x, atol=1e-12)
    # as many independent marker rows as columns: nothing is free, no step
    Q = np.linalg.qr(rng.normal(size=(12, 12)))[0]
    full = JacobianResult(Q, np.ones(12), np.ones(12, dtype=bool), np.zeros((4, 3)), Pose(np.zeros(3), np.eye(3)), J_end)
    assert not null_space_step(full, 2, e_u, 1.0).any()
    # without J_end there is no map to the ends
    no_end = JacobianResult(J, np.ones(12), np.ones(12, dtype=bool), np.zeros((3, 3)), Pose(np.zeros(3), np.eye(3)))
    assert not null_space_step(no_end, 2, e_u, 1.0).any()


# ------------------------------------------------------------------- a discrete rod's shape (der_rod)
def _der_scene() -> tuple[Any, Any]:
    """A rubber band (conf/object/rubber_band.yaml, sim_rod's x2 true stiffness) clamped 0.4 m apart
    with the far end tilted, solved by der_rod's minimiser on 20 edges, and the same rod with its far
    clamp raised by 20 mm: two equilibria of the same discretisation."""
    from dloctl_plugins.robots.der_rod import DerRod, solve

    from dloctl.contracts import Pose
    from dloctl.rod import RodModel

    along_x = np.column_stack([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    model = RodModel.rectangular(0.5, 0.01, 0.01, 3.2e6, 0.5, 1100.0).scaled(bending=2.0, torsion=2.0)
    start = Pose(np.zeros(3), along_x)
    end = Pose(np.array([0.4, 0.05, 0.02]), exp_so3(np.array([0.2, 0.3, 0.1])) @ along_x)
    rod = DerRod(model, 20)
    return solve(rod, start, end), solve(rod, start, Pose(end.p + np.array([0.0, 0.0, 0.02]), end.R))


def test_a_discrete_rod_shape_is_compared_by_its_clamp_poses() -> None:
    """der_rod's DerShape has no per-node R, only its clamps' ``start`` and ``end`` poses: the end
    angles come from those. Reference: a rigid turn by a about the s = 0 clamp point (applied here to
    the points and both clamp poses) turns both ends by exactly a and leaves s = 0 in place; and the
    moved equilibrium is off at s = L by exactly the 20 mm the clamp moved, not at all at s = 0."""
    import dataclasses

    from dloctl.contracts import Pose

    shape, moved = _der_scene()
    assert not hasattr(shape, "R")
    a = 0.3
    Q = exp_so3(np.array([0.0, a, 0.0]))
    turned = dataclasses.replace(shape, p=shape.p @ Q.T, start=Pose(Q @ shape.start.p, Q @ shape.start.R),
                                 end=Pose(Q @ shape.end.p, Q @ shape.end.R))
    e = whole_shape_error(turned, shape)
    assert e["end_angle_error_deg"] == pytest.approx([math.degrees(a)] * 2, rel=1e-9)
    assert e["end_position_error_mm"][0] == pytest.approx(0.0, abs=1e-9)
    # the s = L clamp point moves on a circle about the y axis: a chord 2 r sin(a / 2), r its distance
    # from that axis (the x and z components of its offset from the s = 0 clamp, at the origin)
    r = float(np.hypot(shape.end.p[0], shape.end.p[2]))
    assert e["end_position_error_mm"][1] == pytest.approx(2 * r * math.sin(a / 2) * 1e3, rel=1e-9)
    e = whole_shape_error(moved, shape)
    assert e["end_position_error_mm"] == pytest.approx([0.0, 20.0], abs=1e-9)
    assert e["end_angle_error_deg"] == pytest.approx([0.0, 0.0], abs=1e-9)
    # the compared nodes include s = L, so the node-wise max is at least that end's 20 mm; s = 0 is 0
    assert 0.0 < e["shape_error_mean_mm"] < e["shape_error_max_mm"] and e["shape_error_max_mm"] >= 20.0 - 1e-9


def test_a_discrete_rod_against_a_cosserat_shape_of_the_same_clamps() -> None:
    """Mixed shapes (one with R rows, one with end poses only) compare their ends alike: the Cosserat
    solution between the same clamps has the same end poses (angles 0, positions 0 to round-off)."""
    from dloctl.rod import solve_clamped_clamped

    shape, _ = _der_scene()
    from dloctl.rod import RodModel

    model = RodModel.rectangular(0.5, 0.01, 0.01, 3.2e6, 0.5, 1100.0).scaled(bending=2.0, torsion=2.0)
    cosserat = solve_clamped_clamped(model, (shape.start.p, shape.start.R), (shape.end.p, shape.end.R))
    e = whole_shape_error(shape, cosserat)
    # the solvers' end-pose residuals: shooting converges to 1e-9 relative, the clamps are exact
    assert e["end_angle_error_deg"] == pytest.approx([0.0, 0.0], abs=1e-5)
    assert e["end_position_error_mm"] == pytest.approx([0.0, 0.0], abs=1e-5)
    # (the node-wise figures are not asserted here: a DerShape's rows sit at s = 0, (i - 1/2) l, L, so
    # equal row fractions are not equal arclengths against a Cosserat grid; a der_rod trial compares two
    # DerShapes of one discretisation, row for row)


@pytest.mark.slow
def test_the_servo_does_not_probe_while_the_loop_waits_for_the_ends(tmp_path) -> None:
    """With the null-space step and the servo both on, once the markers have converged the loop waits
    for the ends: the markers then stand still below tolerance, which the servo's progress test alone
    would call a stall (it probed there before the shape step told it the loop was waiting). The
    rubber band seed 24 (measured): the markers below 1 mm at ~6 s, the ends within 2 mm at ~10 s, no probe."""
    import json

    from loop_helpers import run_trial

    from dloctl.config import ControllerConfig

    _, s = run_trial(tmp_path, "object=rubber_band", "seed=24", "controller.shape_gain=1", "controller.servo.enabled=true", "controller.response.enabled=false")
    rows = [json.loads(ln) for ln in (tmp_path / "trace.jsonl").read_text().splitlines() if ln.strip()]
    first_below = next(i for i, r in enumerate(rows) if r["mean_error_mm"] < 1.0)
    c = ControllerConfig()
    # it waited longer than the servo's progress window (plus the convergence window) for the ends: the test could fail
    assert (len(rows) - first_below) * c.dt_s > c.servo.window_s + 10 * c.dt_s
    assert s.status == "converged" and "the ends within 2 mm" in s.reason
    assert s.servo_probes == 0 and all(r["servo"] == "model" for r in rows)
