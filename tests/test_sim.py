"""The simulation plugins: ``sim_rod`` (the true object held by simulated grippers) and ``sim``
perception (markers read off it with noise, dropout, latency, a frame rate and freezing).

Both are built through the registry exactly as the loop builds them. The rod is a 0.5 m rubber band
(10 mm x 10 mm, E = 3.2 MPa) on a coarse 50-step grid: the tests check the plugins, not the integrator.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from dloctl import registry
from dloctl.contracts import Frame, PluginContext, Pose
from dloctl.errors import ConfigError, ConvergenceError, HardwareError, PluginError
from dloctl.loop.task import tangent_frame
from dloctl.rod import RodModel, solve_clamped_clamped
from dloctl.rod.shooting import DEFAULT_TOL
from dloctl.rod.so3 import log_so3

LENGTH = 0.5
MARKERS = np.array([0.125, 0.25, 0.375])
HORIZONTAL = tangent_frame(np.array([1.0, 0.0, 0.0]))  # local z (tangent) along world +x
START = Pose(np.zeros(3), HORIZONTAL)
END = Pose(np.array([0.4, 0.0, 0.0]), HORIZONTAL)
DT = 0.01
EPS = np.finfo(float).eps
# Clamped-clamped solutions meet their end poses to 10 x DEFAULT_TOL (scaled: / L in position, rad in
# rotation): the re-integration check of solve_clamped_clamped.
POSE_TOL_M = 10 * DEFAULT_TOL * LENGTH
POSE_TOL_RAD = 10 * DEFAULT_TOL
# A few floating-point operations on O(1) numbers round by ~10 eps; 1e-12 relative is a wide margin.
ROUND = 1e-12
# A shape effect worth the name: 1 mm, far above the solve tolerance (~1e-10 m), far below the ~cm effects.
VISIBLE_M = 1e-3


def small_model() -> RodModel:
    return RodModel.rectangular(LENGTH, 0.01, 0.01, 3.2e6, 0.5, 1100.0, n_segments=50)


def context(arms: int = 2, seed: int = 0, initial: list[Pose] | None = None, world: object = None) -> PluginContext:
    base = START if arms == 1 else None
    if initial is None:
        initial = [START, END] if arms == 2 else [END]
    return PluginContext(model=small_model(), marker_s=MARKERS, arms=arms, rng=np.random.default_rng(seed),
                         base_pose=base, world=world, initial_poses=initial, dt_s=DT)


def sim_robot(arms: int = 2, **params: object):  # type: ignore[no-untyped-def]
    return registry.build("robot", "sim_rod", params, context(arms))


def sim_perception(robot, seed: int = 0, **params: object):  # type: ignore[no-untyped-def]
    ctx = context(robot.arms, seed, world=robot.world)
    return registry.build("perception", "sim", params, ctx)


def end_pose_error(shape, pose: Pose, at_end: bool = True) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    k = -1 if at_end else 0
    return (float(np.linalg.norm(shape.p[k] - pose.p)), float(np.linalg.norm(log_so3(shape.R[k] @ pose.R.T))))


# ---------------------------------------------------------------------------------------------- sim_rod
def test_place_settles_the_true_object_on_a_stable_equilibrium_between_the_grippers() -> None:
    robot = sim_robot()
    shape = robot.world.shape
    assert shape is not None and shape.stable is True
    assert end_pose_error(shape, START, at_end=False) == (0.0, 0.0)  # the IVP starts at the s = 0 gripper
    dp, dr = end_pose_error(shape, END)
    assert dp <= POSE_TOL_M and dr <= POSE_TOL_RAD
    markers = robot.world.markers()
    assert markers.shape == (3, 3)
    # a sagging band, not an arch: every marker below the grippers, the middle one lowest (gravity -z)
    assert np.all(markers[:, 2] < 0) and markers[1, 2] < min(markers[0, 2], markers[2, 2])


def test_place_refuses_the_wrong_number_of_poses() -> None:
    robot = sim_robot()
    with pytest.raises(ConfigError, match="robot sim_rod: 1 initial poses for 2 arms"):
        robot.place([START])


def test_true_object_is_stiffer_than_the_model_by_the_configured_factors() -> None:
    ctx = context()
    robot = registry.build("robot", "sim_rod", {"bending_factor": 3.0, "torsion_factor": 1.5, "axial_factor": 0.5,
                                                "shear_factor": 2.5}, ctx)
    true, model = robot.world.model, ctx.model
    # exact products of the configured factors
    np.testing.assert_array_equal(true.bending_stiffness, model.bending_stiffness * [3.0, 3.0, 1.5])
    np.testing.assert_array_equal(true.shear_stiffness, model.shear_stiffness * [2.5, 2.5, 0.5])
    np.testing.assert_array_equal(true.linear_density, model.linear_density)  # stiffness only, same weight


def test_default_true_object_is_twice_as_stiff_in_bending_and_torsion() -> None:
    ctx = context()
    robot = registry.build("robot", "sim_rod", {}, ctx)
    np.testing.assert_array_equal(robot.world.model.bending_stiffness, ctx.model.bending_stiffness * 2.0)
    np.testing.assert_array_equal(robot.world.model.shear_stiffness, ctx.model.shear_stiffness)


def test_anisotropy_multiplies_eiy_over_eix() -> None:
    ctx = context()
    robot = registry.build("robot", "sim_rod", {"anisotropy": 2.0}, ctx)
    np.testing.assert_array_equal(robot.world.model.bending_stiffness, ctx.model.bending_stiffness * [2.0, 4.0, 2.0])
    # the square band is isotropic in the model; the anisotropic true object sags less (gravity bends
    # it about local y, whose stiffness EIy doubled)
    iso = sim_robot()
    assert robot.world.markers()[1, 2] > iso.world.markers()[1, 2] + VISIBLE_M


def test_heterogeneity_profile_makes_a_piecewise_true_object() -> None:
    ctx = context()
    robot = registry.build("robot", "sim_rod", {"profile_breaks": [0.0, 0.4, 1.0], "profile_factors": [1.0, 3.0]}, ctx)
    true = robot.world.model
    np.testing.assert_allclose(true.breaks, [0.0, 0.2, 0.5], rtol=ROUND)  # fractions x L: one product
    np.testing.assert_array_equal(true.bending_stiffness, ctx.model.bending_stiffness * 2.0 * np.array([[1.0], [3.0]]))
    # stiffer towards s = L: the sag is no longer symmetric about the middle
    m = robot.world.markers()
    assert m[2, 2] > m[0, 2] + VISIBLE_M


def test_rest_curvature_changes_the_true_shape() -> None:
    ctx = context()
    robot = registry.build("robot", "sim_rod", {"rest_curvature": [3.0, 0.0, 0.0]}, ctx)
    np.testing.assert_array_equal(robot.world.model.rest_curvature, [[3.0, 0.0, 0.0]])
    np.testing.assert_array_equal(ctx.model.rest_curvature, [[0.0, 0.0, 0.0]])  # the model is untouched
    assert robot.world.shape.stable is True
    # curved about local x (world -z here): the band bows sideways, out of its sagging plane
    assert np.abs(robot.world.markers()[:, 1]).max() > 5 * VISIBLE_M
    # without it the problem is symmetric about the x-z plane: y is zero up to round-off (~1e-21 m seen)
    assert np.abs(sim_robot().world.markers()[:, 1]).max() < ROUND * LENGTH


def test_in_plane_rest_curvature_keeps_a_planar_shape_and_loads_the_clamps() -> None:
    # Closed form: with both end frames fixed and the shape in one plane, ∫ u ds is fixed by the end
    # frames, so a uniform rest curvature u* in that plane only adds a constant to the energy: the
    # equilibrium shape is the same, and the internal moment m = R Kbt (u - u*) shifts by -R Kbt u*.
    u_star = 3.0
    plain, curved = sim_robot(), sim_robot(rest_curvature=[0.0, u_star, 0.0])  # about local y = world y
    np.testing.assert_allclose(curved.world.shape.p, plain.world.shape.p, rtol=0, atol=POSE_TOL_M)
    eiy = curved.world.model.bending_stiffness[0, 1]
    shift = curved.wrenches()[0, 3:] - plain.wrenches()[0, 3:]
    # both solves meet the same end poses to 10 DEFAULT_TOL (scaled); the shooting unknowns (n0, m0) in
    # units of EI/L^2, EI/L are then as accurate for this well-conditioned O(1) problem
    expected = START.R @ [0.0, -eiy * u_star, 0.0]
    np.testing.assert_allclose(shift, expected, rtol=0, atol=10 * DEFAULT_TOL * eiy / LENGTH)


@pytest.mark.parametrize(("params", "match"), [
    ({"profile_breaks": [0.0, 1.0], "profile_factors": [1.0, 2.0]}, r"robot sim_rod: profile factors must be 1"),
    ({"bending_factor": 0.0}, r"^robot\.params\.bending_factor must be a number in \(0, 1000\], got 0\.0$"),
    ({"max_accel_m_s2": 0.0}, r"^robot\.params\.max_accel_m_s2 must be a number in \(0, 1000\] \[m/s\^2\], got 0\.0$"),
])
def test_bad_true_object_parameters_are_config_errors(params: dict, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        registry.build("robot", "sim_rod", params, context())


def test_a_failed_warm_start_is_halved_and_lands_where_a_solve_from_scratch_does(monkeypatch: pytest.MonkeyPatch) -> None:
    """The object follows its branch with dloctl.simrobot's halving: warm starts that move the s = L end
    by more than 6 mm from the guess's are made to fail, so a 20 mm move is solved in quarters (the whole
    move and both halves fail: 1 + 2 (1 + 2) solves, no snap). Reference: the solve from scratch
    (continuation) at the final poses, on the same sagging branch; both meet their end poses to
    10 DEFAULT_TOL (scaled), and the shapes agree to that (as in the rest-curvature test above; 4e-12 m
    measured)."""
    robot = sim_robot()
    world = robot.world
    real = type(world)._solve

    def picky(self, a: Pose, b: Pose, guess):  # type: ignore[no-untyped-def]
        if guess is not None and float(np.linalg.norm(b.p - guess.p[-1])) > 0.006:
            raise ConvergenceError("forced", 1.0, 0)
        return real(self, a, b, guess)

    monkeypatch.setattr(type(world), "_solve", picky)
    world.solves = 0
    moved = Pose(END.p + np.array([0.0, 0.0, 0.02]), END.R)
    shape = world.settle(START, moved)
    assert (world.solves, world.snaps) == (7, 0)
    direct = solve_clamped_clamped(world.model, (START.p, START.R), (moved.p, moved.R))
    np.testing.assert_allclose(shape.p, direct.p, rtol=0, atol=POSE_TOL_M)


def test_command_integrates_twists_within_speed_and_acceleration_limits() -> None:
    robot = sim_robot()
    c = robot.config
    start = robot.grippers()
    # both grippers asked for 1 m/s up: a rigid translation, the shape only moves
    twist = np.array([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]] * 2)
    speeds = []
    for _ in range(20):
        before = robot.grippers()
        robot.command(twist, DT)
        v = robot.velocities()
        speeds.append(float(np.linalg.norm(v[0, :3])))
        after = robot.grippers()
        for b, a, vi in zip(before, after, v, strict=True):
            # explicit Euler on p: (p + v dt) - p recovers v dt up to one rounding of eps |p| (|p| <= 0.4 m)
            np.testing.assert_allclose(a.p - b.p, vi[:3] * DT, rtol=0, atol=4 * EPS * 0.4)
    # from rest: + a_max dt per period until the speed limit
    expected = np.minimum(c.max_accel_m_s2 * DT * np.arange(1, 21), c.max_speed_m_s)
    np.testing.assert_allclose(speeds, expected, rtol=ROUND)
    end = robot.grippers()
    for s, e in zip(start, end, strict=True):
        # 20 Euler sums vs one sum here: 20 roundings of eps |p|
        np.testing.assert_allclose(e.p - s.p, [0.0, 0.0, expected.sum() * DT], rtol=ROUND, atol=20 * EPS * 0.4)
        np.testing.assert_array_equal(e.R, s.R)
    # the object followed: its ends are at the grippers
    dp, dr = end_pose_error(robot.world.shape, end[1])
    assert dp <= POSE_TOL_M and dr <= POSE_TOL_RAD
    assert np.all(robot.world.shape.p[0] == end[0].p)


def test_command_rotates_in_the_world_frame_within_angular_limits() -> None:
    robot = sim_robot()
    c = robot.config
    twist = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 10.0], [0.0] * 6])  # spin gripper 0 about world z
    for k in range(1, 6):
        R_before = robot.grippers()[0].R
        robot.command(twist, DT)
        w = robot.velocities()[0, 3:]
        limit = min(c.max_angular_accel_rad_s2 * DT * k, c.max_angular_speed_rad_s)
        assert np.linalg.norm(w) == pytest.approx(limit, rel=ROUND)
        # R_new = exp(ω dt) R_old: the increment is a world-frame rotation about z (log round-off ~1e-15)
        np.testing.assert_allclose(log_so3(robot.grippers()[0].R @ R_before.T), w * DT, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(robot.velocities()[1], 0.0)


def test_stop_then_command_does_not_move() -> None:
    robot = sim_robot()
    robot.command(np.array([[0.0, 0.0, 0.02, 0.0, 0.0, 0.0]] * 2), DT)
    robot.stop()
    held = robot.grippers()
    markers = robot.world.markers()
    for _ in range(5):
        robot.command(np.array([[0.1, 0.0, 0.1, 0.0, 0.3, 0.0]] * 2), DT)
    assert np.all(robot.velocities() == 0.0)
    for h, g in zip(held, robot.grippers(), strict=True):
        np.testing.assert_array_equal(g.p, h.p)
        np.testing.assert_array_equal(g.R, h.R)
    # the object re-settles at the same poses from its own shape: same equilibrium to the solve tolerance
    np.testing.assert_allclose(robot.world.markers(), markers, rtol=0, atol=POSE_TOL_M)


def test_hold_zeroes_the_velocity_but_a_later_command_moves_again() -> None:
    robot = sim_robot()
    robot.command(np.array([[0.0, 0.0, 0.02, 0.0, 0.0, 0.0]] * 2), DT)
    robot.hold()
    assert np.all(robot.velocities() == 0.0)
    p = robot.grippers()[0].p
    robot.command(np.array([[0.0, 0.0, 0.02, 0.0, 0.0, 0.0]] * 2), DT)
    assert robot.grippers()[0].p[2] > p[2]


def rod_curvature_max(shape) -> float:  # type: ignore[no-untyped-def]
    """max |u - u*| over the nodes [1/m]: u = Kbt^-1 R^T m (local frame)."""
    kbt_inv = 1.0 / shape.model.bending_stiffness[0]
    local_m = np.einsum("nji,nj->ni", shape.R, shape.m)
    return float(np.linalg.norm(local_m * kbt_inv, axis=1).max())


def test_wrenches_are_the_rod_end_loads_and_balance_the_weight() -> None:
    robot = sim_robot()
    robot.command(np.array([[0.0, 0.02, 0.0, 0.1, 0.0, 0.0], [0.0, -0.02, 0.01, 0.0, 0.2, 0.0]]), DT)  # 3D shape
    shape = robot.world.shape
    w = robot.wrenches()
    assert w.shape == (2, 6)
    np.testing.assert_array_equal(w[0], np.concatenate([shape.n[0], shape.m[0]]))
    np.testing.assert_array_equal(w[1], -np.concatenate([shape.n[-1], shape.m[-1]]))
    # Force balance of the rod: n' = -f, so n(L) = n(0) - W with W = ∫ f ds = ρ A L g the weight. The
    # object pushes gripper 0 with n(0) and gripper L with -n(L): together n(0) - n(L) = W, the weight
    # hangs on the grippers (pointing down).
    weight = robot.world.model.weight
    assert weight[2] < 0 and weight[0] == weight[1] == 0.0
    # n' = -f is constant per step, integrated exactly by RK4: round-off of 50 steps ~ 50 eps |n|
    tol = 50 * np.finfo(float).eps * np.abs(shape.n).max()
    np.testing.assert_allclose(w[0, :3] + w[1, :3], weight, rtol=0, atol=tol)
    # Moment balance about the origin: (m + p x n)' = -p x f, so the moments the object exerts,
    # m(0) + p(0) x n(0) - m(L) - p(L) x n(L), equal ∫ p x f ds, the weight's moment.
    moments = w[0, 3:] + np.cross(shape.p[0], w[0, :3]) + w[1, 3:] + np.cross(shape.p[-1], w[1, :3])
    f = robot.world.model.linear_density[0] * robot.world.model.gravity
    integrand = np.cross(shape.p, f)
    h = np.diff(shape.s)
    trapezoid = np.sum(0.5 * (integrand[1:] + integrand[:-1]) * h[:, None], axis=0)
    # trapezoid error <= L h^2 / 12 max |p'' x f| with |p''| <= curvature x stretch (stretch < 1.01 here)
    bound = LENGTH * h.max() ** 2 / 12 * rod_curvature_max(shape) * 1.01 * np.linalg.norm(f)
    np.testing.assert_allclose(moments, trapezoid, rtol=0, atol=bound)
    assert np.linalg.norm(trapezoid) > 100 * bound  # the check is not vacuous


def test_nothing_to_report_before_the_object_is_placed() -> None:
    ctx = PluginContext(model=small_model(), marker_s=MARKERS, arms=2, rng=np.random.default_rng(0))  # no poses
    robot = registry.build("robot", "sim_rod", {}, ctx)
    assert robot.wrenches() is None
    with pytest.raises(HardwareError, match="the simulated object has not been placed yet"):
        robot.world.markers()


def test_slippage_moves_the_object_end_relative_to_the_gripper_over_time() -> None:
    duration = 0.1
    robot = sim_robot(slip_along_m=0.01, slip_about_rad=0.5, slip_duration_s=duration)
    still = np.zeros((2, 6))
    for k in range(1, 16):
        robot.command(still, DT)
        g = robot.grippers()[1]
        frac = min(1.0, k * DT / duration)
        shape = robot.world.shape
        # the s = L end: shifted along the gripper's axis and turned about it, growing linearly
        # solve tolerance, plus the rounding of the difference (eps |p|) and of the log map (~1e-15 rad)
        np.testing.assert_allclose(shape.p[-1] - g.p, g.R[:, 2] * 0.01 * frac, rtol=0, atol=POSE_TOL_M + 4 * EPS * 0.4)
        np.testing.assert_allclose(log_so3(g.R.T @ shape.R[-1]), [0.0, 0.0, 0.5 * frac], rtol=0,
                                   atol=POSE_TOL_RAD + 1e-14)
    # the grippers themselves never moved
    np.testing.assert_array_equal(robot.grippers()[1].p, END.p)
    np.testing.assert_array_equal(robot.grippers()[0].p, START.p)


def test_single_arm_clamps_s0_at_the_base_pose() -> None:
    robot = sim_robot(arms=1)
    assert len(robot.grippers()) == 1
    shape = robot.world.shape
    assert end_pose_error(shape, START, at_end=False) == (0.0, 0.0)  # the clamp
    dp, dr = end_pose_error(shape, END)
    assert dp <= POSE_TOL_M and dr <= POSE_TOL_RAD
    w = robot.wrenches()
    assert w.shape == (1, 6)
    np.testing.assert_array_equal(w[0], -np.concatenate([shape.n[-1], shape.m[-1]]))
    for _ in range(5):
        robot.command(np.array([[0.0, 0.0, 0.05, 0.0, 0.0, 0.0]]), DT)
    shape = robot.world.shape
    # the arm moved the far end, the clamp did not move
    assert end_pose_error(shape, START, at_end=False) == (0.0, 0.0)
    assert robot.grippers()[0].p[2] > 0
    dp, dr = end_pose_error(shape, robot.grippers()[0])
    assert dp <= POSE_TOL_M and dr <= POSE_TOL_RAD


# ---------------------------------------------------------------------------------------------- sim perception
def test_noise_std_matches_noise_std_m() -> None:
    robot = sim_robot()
    sigma = 1e-3
    cam = sim_perception(robot, seed=7, noise_std_m=sigma)
    truth = robot.world.markers()
    x = np.concatenate([(cam.read(k * DT).markers - truth).ravel() for k in range(400)])
    n = x.size  # 3600 per-axis samples
    # (n-1) s^2 / σ^2 ~ χ²(n-1): the two-sided 1e-6 quantiles bound the sample variance
    lo, hi = stats.chi2.ppf([0.5e-6, 1 - 0.5e-6], n - 1) / (n - 1)
    assert lo < np.var(x, ddof=1) / sigma**2 < hi
    # mean ~ N(0, σ²/n): within 5 standard errors (two-sided p ~ 6e-7)
    assert abs(x.mean()) < 5 * sigma / math.sqrt(n)


def test_default_noise_is_the_papers_0_2_mm() -> None:
    robot = sim_robot()
    assert sim_perception(robot).config.noise_std_m == 0.0002


def test_same_seed_same_frames_different_seed_different_frames() -> None:
    robot = sim_robot()
    a = [sim_perception(robot, seed=3).read(0.0).markers for _ in range(2)]
    b = sim_perception(robot, seed=4).read(0.0).markers
    np.testing.assert_array_equal(a[0], a[1])
    assert not np.array_equal(a[0], b)


def test_dropout_gives_whole_nan_rows_at_the_configured_rate() -> None:
    robot = sim_robot()
    p = 0.25
    cam = sim_perception(robot, seed=11, dropout_probability=p, noise_std_m=0.0)
    frames = [cam.read(k * DT) for k in range(400)]
    rows = np.concatenate([f.markers for f in frames])
    lost = np.isnan(rows).any(axis=1)
    assert np.array_equal(lost, np.isnan(rows).all(axis=1))  # a marker is seen or not, never half
    n = lost.size  # 1200 Bernoulli(p) draws: within 5 binomial standard errors
    assert abs(lost.mean() - p) < 5 * math.sqrt(p * (1 - p) / n)
    assert all(f.complete == (not np.isnan(f.markers).any()) for f in frames)
    assert any(not f.complete for f in frames) and any(f.complete for f in frames)
    # the markers that are seen are exact (no noise configured)
    truth = np.tile(robot.world.markers(), (400, 1))
    np.testing.assert_array_equal(rows[~lost], truth[~lost])


def test_latency_delays_frames() -> None:
    robot = sim_robot()
    latency = 0.05
    cam = sim_perception(robot, noise_std_m=0.0, latency_s=latency)
    first = robot.world.markers()
    f0 = cam.read(0.0)
    # nothing has arrived yet: an empty frame, seq 0, all markers NaN
    assert f0.seq == 0 and not np.isfinite(f0.markers).any()
    frames = [f0]
    for k in range(1, 11):
        robot.command(np.array([[0.0, 0.0, 0.05, 0.0, 0.0, 0.0]] * 2), DT)  # the object rises meanwhile
        frames.append(cam.read(k * DT))
    lag = round(latency / DT)
    for k, f in enumerate(frames):
        if k < lag:
            assert f.seq == 0
        else:
            # the frame observed latency_s ago (same float grid as the reads)
            # the same products k x DT as the reads; the perception allows itself 1e-12 s of slack
            assert f.stamp_s == pytest.approx((k - lag) * DT, abs=1e-12) and f.seq == k - lag + 1
    np.testing.assert_array_equal(frames[lag].markers, first)  # what the camera saw at t = 0
    assert frames[-1].markers[1, 2] < robot.world.markers()[1, 2]  # older than the object now


def test_rate_hz_repeats_frames_with_the_same_seq() -> None:
    robot = sim_robot()
    cam = sim_perception(robot, rate_hz=20.0)
    frames = [cam.read(k * DT) for k in range(101)]  # 100 Hz reads over 1 s
    seqs = [f.seq for f in frames]
    # a new frame every 1/20 s: at k = 0, 5, 10, ..., 100 -> 21 frames
    assert sorted(set(seqs)) == list(range(1, 22))
    for k, f in enumerate(frames):
        assert f.seq == k // 5 + 1
        if k % 5:
            assert f is frames[k - 1]  # between frames the previous frame is returned as is
    assert all(np.diff(seqs) >= 0)


def test_freeze_after_s_stops_new_frames() -> None:
    robot = sim_robot()
    cam = sim_perception(robot, freeze_after_s=0.105)
    frames = [cam.read(k * DT) for k in range(31)]
    seqs = [f.seq for f in frames]
    assert seqs[:11] == list(range(1, 12))  # t = 0 ... 0.10: a frame each read
    assert set(seqs[11:]) == {11}  # frozen: the last frame forever
    assert all(f.stamp_s == pytest.approx(0.10, abs=1e-12) for f in frames[11:])  # 10 x DT, as read


def test_frames_have_one_row_per_marker_and_satisfy_the_contract() -> None:
    robot = sim_robot()
    f = sim_perception(robot).read(0.0)
    assert isinstance(f, Frame) and f.markers.shape == (3, 3) and f.complete and f.dropped == 0


def test_sim_perception_without_a_simulating_robot_is_a_plugin_error() -> None:
    ctx = PluginContext(model=small_model(), marker_s=MARKERS, arms=2, rng=np.random.default_rng(0), world=None)
    needs = r"perception 'sim' needs a robot that simulates the object \(robot=sim_rod\)"
    with pytest.raises(PluginError, match=needs):
        registry.build("perception", "sim", {}, ctx)


@pytest.mark.parametrize(("params", "match"), [
    ({"noise_std_m": -1e-4}, r"^perception\.params\.noise_std_m must be a number in \[0, 0\.05\] \[m\] \(marker noise standard deviation\), got -0\.0001$"),
    ({"dropout_probability": 1.0}, r"^perception\.params\.dropout_probability must be a number in \[0, 1\), got 1\.0$"),
    ({"latency_s": -0.1}, r"^perception\.params\.latency_s must be a number in \[0, 10\] \[s\], got -0\.1$"),
    ({"rate_hz": -5.0}, r"^perception\.params\.rate_hz must be a number in \[0, 1000000\] \[Hz\] \(0: a new frame every read\), got -5\.0$"),
])
def test_bad_perception_parameters_are_config_errors(params: dict, match: str) -> None:
    robot = sim_robot()
    with pytest.raises(ConfigError, match=match):
        sim_perception(robot, **params)
