"""The core of the simulated robots alone (dloctl.simrobot), without any plugin: the true object's
factors, twist limiting, gripper kinematics, and branch following on a toy object whose equilibria are
known in closed form (a straight segment between its ends, or the same segment 1 m higher when a warm
start "lands on another branch").

References: the factors' definitions (RodModel.scaled/with_profile), the limits' definitions (norms
clipped, the change's direction kept), Euler integration p + v dt and exp(ω dt) R, and the halving
scheme's own arithmetic (a move halved k times is 2^k substeps; every node of the halving tree solves
once).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from dloctl.contracts import Pose
from dloctl.errors import ConfigError, ConvergenceError, HardwareError
from dloctl.rod import RodModel
from dloctl.rod.so3 import exp_so3, log_so3
from dloctl.simrobot import (
    MAX_HALVINGS,
    BranchFollowingWorld,
    GripperLimits,
    SimulatedGrippers,
    TrueObjectConfig,
    advance_poses,
    jump_bound,
    limit_twists,
    midpose,
    true_object_model,
)

LENGTH = 0.5
EPS = np.finfo(float).eps
ROUND = 1e-12  # a few roundings of O(1) numbers (~10 eps) with a wide margin
I3 = np.eye(3)


def model() -> RodModel:
    return RodModel.rectangular(LENGTH, 0.01, 0.01, 3.2e6, 0.5, 1100.0, n_segments=20)


# ---------------------------------------------------------------------------------------------- the true object
def test_the_factors_scale_each_stiffness_and_the_anisotropy_scales_eiy_on_top() -> None:
    m = model()
    cfg = TrueObjectConfig(bending_factor=3.0, torsion_factor=1.5, axial_factor=0.5, anisotropy=2.0)
    true = true_object_model(m, cfg, "toy", shear_factor=0.25)
    np.testing.assert_allclose(true.bending_stiffness, m.bending_stiffness * [3.0, 6.0, 1.5], rtol=EPS)
    np.testing.assert_allclose(true.shear_stiffness, m.shear_stiffness * [0.25, 0.25, 0.5], rtol=EPS)
    # the defaults: twice as stiff in bending and torsion, GA untouched without a shear factor
    plain = true_object_model(m, TrueObjectConfig(), "toy")
    np.testing.assert_allclose(plain.bending_stiffness, m.bending_stiffness * 2.0, rtol=EPS)
    np.testing.assert_array_equal(plain.shear_stiffness, m.shear_stiffness)
    np.testing.assert_array_equal(plain.rest_curvature, m.rest_curvature)


def test_a_profile_multiplies_each_piece_and_the_rest_curvature_is_the_configured_one() -> None:
    m = model()
    cfg = TrueObjectConfig(bending_factor=1.0, torsion_factor=1.0, profile_breaks=[0.0, 0.4, 1.0], profile_factors=[1.0, 3.0],
                           rest_curvature=[2.0, 0.0, -1.0])
    true = true_object_model(m, cfg, "toy")
    np.testing.assert_allclose(true.breaks, [0.0, 0.4 * LENGTH, LENGTH], rtol=ROUND)
    np.testing.assert_allclose(true.bending_stiffness, m.bending_stiffness * np.array([[1.0], [3.0]]), rtol=EPS)
    np.testing.assert_array_equal(true.rest_curvature, [[2.0, 0.0, -1.0]] * 2)


def test_a_profile_the_model_refuses_is_a_config_error_naming_the_plugin() -> None:
    cfg = TrueObjectConfig(profile_breaks=[0.0, 1.0], profile_factors=[1.0, 2.0])
    with pytest.raises(ConfigError, match=r"^robot toy: profile factors must be 1 positive numbers"):
        true_object_model(model(), cfg, "toy")


# ---------------------------------------------------------------------------------------------- twist limits
LIMITS = GripperLimits(max_speed_m_s=0.25, max_angular_speed_rad_s=1.5, max_accel_m_s2=2.0, max_angular_accel_rad_s2=12.0)
DT = 0.01


def test_a_twist_within_the_limits_passes_unchanged() -> None:
    current = np.array([[0.1, 0.0, 0.0, 0.0, 0.5, 0.0]])
    wanted = current + [[0.005, 0.01, 0.0, 0.05, 0.0, 0.0]]  # |Δv| < 2 * 0.01, |Δω| < 12 * 0.01
    np.testing.assert_allclose(limit_twists(wanted, current, LIMITS, DT), wanted, rtol=ROUND, atol=0)


def test_the_speed_is_clipped_in_norm_and_keeps_its_direction() -> None:
    wanted = np.array([[3.0, 4.0, 0.0, 0.0, 0.0, 30.0]])
    fast = GripperLimits(LIMITS.max_speed_m_s, LIMITS.max_angular_speed_rad_s, 1e9, 1e9)  # no acceleration limit
    got = limit_twists(wanted, np.zeros((1, 6)), fast, DT)
    np.testing.assert_allclose(got[0, :3], [0.15, 0.2, 0.0], rtol=ROUND)  # 0.25 along (3, 4, 0) / 5
    np.testing.assert_allclose(got[0, 3:], [0.0, 0.0, 1.5], rtol=ROUND)


def test_the_change_is_clipped_to_the_acceleration_times_dt_along_its_direction() -> None:
    current = np.array([[0.0, 0.1, 0.0, 0.0, 0.0, 0.0], [0.0] * 6])
    wanted = np.array([[0.0, 0.1, 0.2, 1.0, 0.0, 0.0], [0.0] * 6])  # Δv = 0.2 z, Δω = 1 x
    got = limit_twists(wanted, current, LIMITS, DT)
    np.testing.assert_allclose(got[0], [0.0, 0.1, 2.0 * DT, 12.0 * DT, 0.0, 0.0], rtol=ROUND, atol=0)
    np.testing.assert_array_equal(got[1], 0.0)  # each arm on its own


@pytest.mark.parametrize("seed", range(5))
def test_whatever_is_wanted_the_limits_hold(seed: int) -> None:
    rng = np.random.default_rng(seed)
    current = limit_twists(rng.normal(0, 1, (2, 6)), np.zeros((2, 6)), GripperLimits(0.25, 1.5, 1e9, 1e9), DT)
    for _ in range(20):
        new = limit_twists(rng.normal(0, 3, (2, 6)), current, LIMITS, DT)
        for sl, vmax, amax in ((slice(0, 3), 0.25, 2.0), (slice(3, 6), 1.5, 12.0)):
            assert np.all(np.linalg.norm(new[:, sl], axis=1) <= vmax * (1 + ROUND))
            assert np.all(np.linalg.norm(new[:, sl] - current[:, sl], axis=1) <= amax * DT * (1 + ROUND))
        current = new


def test_poses_advance_by_v_dt_and_turn_by_exp_of_omega_dt_about_world_axes() -> None:
    R0 = exp_so3(np.array([0.3, -0.2, 0.1]))
    tw = np.array([[0.1, -0.2, 0.3, 0.0, 0.0, 1.0]])
    (moved,) = advance_poses([Pose(np.array([1.0, 2.0, 3.0]), R0)], tw, 0.5)
    np.testing.assert_allclose(moved.p, [1.05, 1.9, 3.15], rtol=ROUND)
    c, s = np.cos(0.5), np.sin(0.5)
    np.testing.assert_allclose(moved.R, np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R0, atol=ROUND)
    np.testing.assert_allclose(moved.R.T @ moved.R, I3, atol=ROUND)


# ---------------------------------------------------------------------------------------------- grippers
class ToyGrippers(SimulatedGrippers):
    plugin = "toy"


AT_REST = [Pose(np.zeros(3), I3), Pose(np.array([0.4, 0.0, 0.0]), I3)]


def test_limits_must_be_positive_and_a_pose_per_arm() -> None:
    with pytest.raises(ConfigError, match=r"^robot toy: max_speed_m_s must be > 0, got nan"):
        ToyGrippers(replace(LIMITS, max_speed_m_s=float("nan")), 2)
    with pytest.raises(ConfigError, match=r"^robot toy: max_angular_accel_rad_s2 must be > 0, got -1.0"):
        ToyGrippers(replace(LIMITS, max_angular_accel_rad_s2=-1.0), 2)
    with pytest.raises(ConfigError, match=r"^robot toy: 1 initial poses for 2 arms"):
        ToyGrippers(LIMITS, 2)._place_grippers(AT_REST[:1])


def test_a_constant_command_ramps_up_at_the_acceleration_limit_then_cruises() -> None:
    g = ToyGrippers(LIMITS, 2)
    g._place_grippers(AT_REST)
    want = np.tile([1.0, 0.0, 0.0, 0.0, 0.0, 0.0], (2, 1))  # 4 x the speed limit along x
    for _ in range(20):
        g._move_grippers(want, DT)
    # v_k = min(k a dt, v_max): 0.02, 0.04, ... 0.24, then 0.25 (k >= 13); x = sum v_k dt
    v = np.minimum(np.arange(1, 21) * 2.0 * DT, 0.25)
    np.testing.assert_allclose([q.p[0] for q in g.grippers()], [0.0 + v.sum() * DT, 0.4 + v.sum() * DT], rtol=ROUND)
    np.testing.assert_allclose(g.velocities()[:, 0], 0.25, rtol=ROUND)
    assert g.time_s == pytest.approx(20 * DT, rel=ROUND)


def test_hold_starts_the_next_command_from_rest_and_stop_refuses_every_later_one() -> None:
    g = ToyGrippers(LIMITS, 2)
    g._place_grippers(AT_REST)
    want = np.tile([1.0, 0.0, 0.0, 0.0, 0.0, 0.0], (2, 1))
    for _ in range(5):
        g._move_grippers(want, DT)
    g.hold()
    np.testing.assert_array_equal(g.velocities(), 0.0)
    g._move_grippers(want, DT)
    np.testing.assert_allclose(g.velocities()[:, 0], 2.0 * DT, rtol=ROUND)  # one step of acceleration from rest
    g.stop()
    g.stop()  # idempotent
    before = g.grippers()
    for _ in range(3):
        g._move_grippers(want, DT)
    assert g.stopped and not g.velocities().any()
    for a, b in zip(before, g.grippers(), strict=True):
        np.testing.assert_array_equal(a.p, b.p)
        np.testing.assert_array_equal(a.R, b.R)


def test_grippers_are_copies_and_placing_copies_the_poses() -> None:
    poses = [Pose(np.zeros(3), I3.copy()), Pose(np.array([0.4, 0.0, 0.0]), I3.copy())]
    g = ToyGrippers(LIMITS, 2)
    g._place_grippers(poses)
    poses[0].p[0] = 9.0
    got = g.grippers()
    got[1].p[0] = 9.0
    assert [q.p[0] for q in g.grippers()] == [0.0, 0.4]


# ---------------------------------------------------------------------------------------------- the branch
def test_jump_bound_is_five_times_the_larger_end_motion_plus_a_fifth_of_a_percent_of_l() -> None:
    a = (AT_REST[0], AT_REST[1])
    turned = Pose(AT_REST[1].p, exp_so3(np.array([0.0, 0.02, 0.0])))
    b = (Pose(np.array([0.003, 0.0, 0.004]), I3), turned)  # s = 0 moves 5 mm, s = L turns 0.02 rad
    assert jump_bound(a, b, LENGTH) == pytest.approx(5.0 * (0.005 + 0.02 * LENGTH) + 0.002 * LENGTH, rel=ROUND)
    assert jump_bound(a, a, LENGTH) == pytest.approx(0.002 * LENGTH, rel=ROUND)


def test_midpose_is_halfway_in_position_and_along_the_rotation() -> None:
    a = Pose(np.array([0.0, 0.0, 0.0]), exp_so3(np.array([0.1, 0.0, 0.0])))
    b = Pose(np.array([0.2, -0.4, 0.6]), exp_so3(np.array([0.1, 0.8, -0.3])))
    m = midpose(a, b)
    np.testing.assert_allclose(m.p, [0.1, -0.2, 0.3], rtol=ROUND)
    whole = float(np.linalg.norm(log_so3(b.R @ a.R.T)))
    assert float(np.linalg.norm(log_so3(m.R @ a.R.T))) == pytest.approx(whole / 2, rel=1e-9)
    assert float(np.linalg.norm(log_so3(b.R @ m.R.T))) == pytest.approx(whole / 2, rel=1e-9)


@dataclass(frozen=True)
class ToyShape:
    """The toy object's equilibrium: 5 points on the segment between the ends, 1 m higher on branch 1."""

    p: np.ndarray
    end_p: np.ndarray
    branch: int
    fresh: bool


class ToyWorld(BranchFollowingWorld[ToyShape]):
    """A warm start from a guess whose s = L end is more than ``reach`` [m] away jumps to branch 1
    (``fail``: raises ConvergenceError instead); a solve with its s = L end beyond x = ``x_fail`` fails."""

    plugin = "toy"

    def __init__(self, arms: int = 2, base: Pose | None = None, reach: float = 1.0, fail: bool = False,
                 x_fail: float = np.inf) -> None:
        super().__init__(model(), np.array([0.25]), arms, base)
        self.reach, self.fail, self.x_fail = reach, fail, x_fail
        self.guessed: list[bool] = []

    def _solve(self, start: Pose, end: Pose, guess: ToyShape | None) -> ToyShape:
        self.guessed.append(guess is not None)
        far = guess is not None and float(np.linalg.norm(end.p - guess.end_p)) > self.reach
        if end.p[0] > self.x_fail or (far and self.fail):
            raise ConvergenceError("toy: no equilibrium", 1.0, 1)
        branch = 1 if far else 0
        p = np.linspace(start.p, end.p, 5) + [0.0, 0.0, float(branch)]
        return ToyShape(p, end.p.copy(), branch, guess is None)

    def markers(self) -> np.ndarray:
        return self.placed().p[2:3]


def ends_at(x: float) -> tuple[Pose, Pose]:
    return AT_REST[0], Pose(np.array([x, 0.0, 0.0]), I3)


def placed_world(reach: float = 1.0, fail: bool = False, x_fail: float = np.inf) -> ToyWorld:
    """A toy object placed from scratch with its s = L end at x = 0.4 m, the counters cleared."""
    w = ToyWorld(reach=reach, fail=fail, x_fail=x_fail)
    w.settle(*ends_at(0.4))
    w.solves, w.guessed = 0, []
    return w


def test_a_small_move_is_one_warm_started_solve() -> None:
    w = placed_world(reach=0.01)
    shape = w.settle(*ends_at(0.405))
    assert (w.solves, w.snaps, w.guessed) == (1, 0, [True]) and shape.branch == 0 and w.shape is shape
    np.testing.assert_allclose(shape.p[-1], [0.405, 0.0, 0.0], rtol=ROUND)


def test_a_jump_is_avoided_by_halving_the_move_until_the_substeps_stay_on_the_branch() -> None:
    w = placed_world(reach=0.01)
    shape = w.settle(*ends_at(0.43))  # 30 mm: jumps; halves of 15 mm jump; quarters of 7.5 mm do not
    assert shape.branch == 0 and w.snaps == 0
    np.testing.assert_allclose(shape.p[-1], [0.43, 0.0, 0.0], rtol=ROUND)
    assert w.solves == 1 + 2 * (1 + 2)  # the whole move, then each half: its own try and its two quarters


def test_a_jump_that_persists_at_the_finest_substep_is_one_snap_through_and_the_object_stays_on_the_new_branch() -> None:
    w = placed_world(reach=0.0)  # every warm start leaves branch 0: a fold right at the start
    shape = w.settle(*ends_at(0.41))
    assert w.snaps == 1 and shape.branch == 1
    # the first half is halved down to the finest substep (one try per level), which snaps; its sibling
    # and every later half start on branch 1 and stay there (one solve each)
    assert w.solves == MAX_HALVINGS + 2 + (MAX_HALVINGS - 1)


def test_a_failure_at_the_finest_substep_falls_back_to_a_solve_from_scratch() -> None:
    w = placed_world(reach=0.0, fail=True)  # every warm start fails: each of the finest substeps solves from scratch
    shape = w.settle(*ends_at(0.41))
    substeps = 2 ** MAX_HALVINGS
    assert w.snaps == substeps and shape.fresh and shape.branch == 0
    # each node of the halving tree (1 + 2 + 4 + 8 + 16) tries a warm start, each leaf then a fresh solve
    assert w.solves == 2 * substeps - 1 + substeps and w.guessed.count(False) == substeps


def test_when_no_equilibrium_is_left_the_shape_is_the_last_substep_reached() -> None:
    w = placed_world(x_fail=0.4105)
    with pytest.raises(ConvergenceError, match="toy: no equilibrium"):
        w.settle(*ends_at(0.416))  # substeps of 1 mm: 0.401 ... 0.410 are reached, 0.411 is not
    assert w.shape is not None and w.snaps == 1
    np.testing.assert_allclose(w.shape.p[-1], [0.410, 0.0, 0.0], rtol=ROUND)


def test_end_poses_one_arm_clamps_s0_at_the_base_and_needs_it() -> None:
    grip = [AT_REST[1]]
    assert ToyWorld(arms=1, base=AT_REST[0]).end_poses(grip) == (AT_REST[0], AT_REST[1])
    assert ToyWorld().end_poses(AT_REST) == (AT_REST[0], AT_REST[1])
    with pytest.raises(ConfigError, match=r"^robot toy: one arm needs the s = 0 clamp \(task.base_pose\)"):
        ToyWorld(arms=1).end_poses(grip)


def test_markers_need_a_placed_object_and_reset_solves_from_scratch() -> None:
    w = ToyWorld()
    with pytest.raises(HardwareError, match="the simulated object has not been placed yet"):
        w.markers()
    w.settle(*ends_at(0.4))
    w.settle(*ends_at(0.401))
    w.reset()
    assert w.shape is None
    w.settle(*ends_at(0.402))
    assert w.guessed == [False, True, False]
    np.testing.assert_allclose(w.markers(), [[0.201, 0.0, 0.0]], rtol=ROUND)
