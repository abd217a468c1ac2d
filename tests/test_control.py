"""The pure control layer: damped pseudo-inverse, the FD deformation Jacobian against an independent
difference of the IVP, the control law (paper eqs. 2-3) and the safety supervisor. No plugin is built
through the registry here: the ``fd`` plugin class is constructed directly, as the core would."""

from __future__ import annotations

import numpy as np
import pytest
from rod_cases import bent_twisted_case

from dloctl.config import SafetyConfig
from dloctl.contracts import JacobianResult, PluginContext, Pose
from dloctl.control.fd import characteristic_scales
from dloctl.control.jacobians import FDConfig, FDJacobian, FDMaskedJacobian, parse_mask
from dloctl.control.law import pose_twist, saturate, shape_step
from dloctl.control.linalg import damped_pinv, force_moment_sigmas, normal_solve_into
from dloctl.control.safety import Supervisor
from dloctl.errors import ConfigError
from dloctl.rod import Gamma0, RodModel
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import exp_so3, log_so3

EPS = np.finfo(float).eps
# Reference central differences with step eps^(1/3) of each column's characteristic scale: truncation
# O(h^2) and rounding O(eps/h) are both ~eps^(2/3) ~ 4e-11 relative (measured against a 1e-4 step: 2e-9).
REF_STEP = EPS ** (1.0 / 3.0)
# Forward differences (the plugin's default) use h = sqrt(eps) x scale: truncation (h/2)|f''| and rounding
# eps|f|/h are both ~sqrt(eps) ~ 1.5e-8 relative per unit scaled second derivative. The bent 3D case has
# scaled second derivatives of O(1-10) (measured error 5e-8); 1e-6 leaves ~60x margin on sqrt(eps).
FORWARD_RTOL = 1e-6
# Central differences (plugin) vs the reference: both ~eps^(2/3) ~ 4e-11 (measured 4e-11); 100x margin.
CENTRAL_RTOL = 1e-8
# A few floating-point operations (products, a norm, a division) on O(1) numbers each round by eps/2, so
# exact-arithmetic identities hold to ~10 eps; 1e-12 relative is a ~4500x margin that still catches any bug.
ROUND = 1e-12
# Positions summed over <= 400 periods at |p| <= 0.5 m: ~400 eps x 0.5 m ~ 4e-14 m of round-off.
SUM_ROUND_M = 1e-12


# ---------------------------------------------------------------------------------------------- fixtures
def bent_3d_case() -> tuple[RodModel, Gamma0, np.ndarray]:
    """The IVP tests' strongly nonlinear case (anisotropic, precurved rod under gravity bent out of
    plane, 2.5 rad between the end frames) with four control points."""
    model, gamma0 = bent_twisted_case()
    return model, gamma0, np.array([0.15, 0.3, 0.45, 0.6])


def reference_jacobian(model: RodModel, gamma0: Gamma0, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Independent central differences of :func:`positions_at`: (3k, 12) control-point block and
    (6, 12) end-pose block (position, world-frame rotation vector log(R+ R-^T) / 2h)."""
    plan = plan_points(model, s)
    scale = characteristic_scales(model.length, model.characteristic_bending)
    J = np.empty((3 * s.size, 12))
    Je = np.empty((6, 12))
    for j in range(12):
        d = np.zeros(12)
        d[j] = REF_STEP * scale[j]
        pa, pea, Rea = positions_at(model, gamma0.perturbed(d), plan)
        pb, peb, Reb = positions_at(model, gamma0.perturbed(-d), plan)
        J[:, j] = (pa - pb).reshape(-1) / (2 * d[j])
        Je[:3, j] = (pea - peb) / (2 * d[j])
        Je[3:, j] = log_so3(Rea @ Reb.T) / (2 * d[j])
    return J, Je


def scaled_rel_error(A: np.ndarray, B: np.ndarray, scale: np.ndarray) -> float:
    """||(A - B) diag(scale)||_F / ||B diag(scale)||_F: columns in their characteristic units."""
    return float(np.linalg.norm((A - B) * scale) / np.linalg.norm(B * scale))


@pytest.fixture(scope="module")
def bent() -> dict[str, object]:
    model, gamma0, s = bent_3d_case()
    J, Je = reference_jacobian(model, gamma0, s)
    scale = characteristic_scales(model.length, model.characteristic_bending)
    return {"model": model, "gamma0": gamma0, "s": s, "plan": plan_points(model, s), "J": J, "Je": Je,
            "scale": scale}


# ---------------------------------------------------------------------------------------------- linalg
def test_damped_pinv_without_damping_is_moore_penrose() -> None:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(9, 6))
    pinv, s = damped_pinv(A, 0.0)
    # both are SVD based: backward-stable to a few eps x cond(A) (cond ~ 5 here)
    np.testing.assert_allclose(pinv, np.linalg.pinv(A), rtol=0, atol=1e3 * EPS * np.abs(pinv).max())
    np.testing.assert_allclose(s, np.linalg.svd(A, compute_uv=False), rtol=1e3 * EPS)


def test_damped_pinv_without_damping_drops_null_directions_like_pinv() -> None:
    rng = np.random.default_rng(1)
    A = rng.normal(size=(9, 3)) @ rng.normal(size=(3, 6))  # rank 3: three singular values ~1e-16 sigma_max
    pinv, _ = damped_pinv(A, 0.0)
    # the kept part has cond ~10: SVD round-off ~eps x cond x |pinv|, with a 1e3 margin
    np.testing.assert_allclose(pinv, np.linalg.pinv(A), rtol=0, atol=1e4 * EPS * np.abs(pinv).max())
    assert np.linalg.matrix_rank(pinv) == 3


def test_damped_pinv_shrinks_each_singular_value_to_sigma_over_sigma2_plus_eps2() -> None:
    rng = np.random.default_rng(2)
    U, _ = np.linalg.qr(rng.normal(size=(9, 6)))
    V, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    sigma = np.array([3.0, 1.0, 0.3, 0.1, 0.03, 0.01])
    A = (U * sigma) @ V.T
    damping = 0.05
    pinv, s = damped_pinv(A, damping)
    expected = (V * (sigma / (sigma**2 + damping**2))) @ U.T
    # SVD backward error ~ a few eps ||A|| (||A|| = 3), amplified by at most 1/(2 damping) = 10
    np.testing.assert_allclose(pinv, expected, rtol=0, atol=1e3 * EPS)
    np.testing.assert_allclose(s, sigma, rtol=0, atol=1e2 * EPS * sigma[0])
    # the damped gain never exceeds 1 / (2 damping), whatever sigma
    assert np.linalg.norm(pinv, 2) <= 1.0 / (2 * damping) * (1 + ROUND)


def test_force_moment_sigmas_are_singular_values_of_the_unmasked_wrench_columns() -> None:
    rng = np.random.default_rng(3)
    Js = rng.normal(size=(9, 12))
    mask = np.ones(12, dtype=bool)
    # the same SVD of the same columns: equal up to LAPACK's round-off (a few eps relative)
    np.testing.assert_allclose(force_moment_sigmas(Js, mask), np.linalg.svd(Js[:, 6:12], compute_uv=False),
                               rtol=1e2 * EPS)
    mask[8] = False  # n0.z fixed: its column leaves the rigidity monitor
    np.testing.assert_allclose(force_moment_sigmas(Js, mask),
                               np.linalg.svd(Js[:, [6, 7, 9, 10, 11]], compute_uv=False), rtol=1e2 * EPS)
    mask[6:12] = False
    assert force_moment_sigmas(Js, mask).shape == (0,)


# ---------------------------------------------------------------------------------------------- FD Jacobian
def test_characteristic_scales_are_length_radian_force_and_moment() -> None:
    np.testing.assert_array_equal(
        characteristic_scales(0.5, 2.0e-3),
        [0.5] * 3 + [1.0] * 3 + [2.0e-3 / 0.25] * 3 + [2.0e-3 / 0.5] * 3,
    )


def test_forward_fd_jacobian_matches_independent_central_difference(bent: dict) -> None:
    res = FDJacobian(FDConfig(), None).compute(bent["model"], bent["gamma0"], bent["plan"])
    assert res.J.shape == (12, 12) and res.J_end is not None and res.J_end.shape == (6, 12)
    assert scaled_rel_error(res.J, bent["J"], bent["scale"]) < FORWARD_RTOL
    np.testing.assert_array_equal(res.scale, bent["scale"])
    assert res.mask.all()


def test_central_fd_jacobian_matches_independent_central_difference(bent: dict) -> None:
    res = FDJacobian(FDConfig(scheme="central"), None).compute(bent["model"], bent["gamma0"], bent["plan"])
    assert scaled_rel_error(res.J, bent["J"], bent["scale"]) < CENTRAL_RTOL
    assert scaled_rel_error(res.J_end, bent["Je"], bent["scale"]) < CENTRAL_RTOL


def test_forward_and_central_schemes_agree(bent: dict) -> None:
    fwd = FDJacobian(FDConfig(scheme="forward"), None).compute(bent["model"], bent["gamma0"], bent["plan"])
    cen = FDJacobian(FDConfig(scheme="central"), None).compute(bent["model"], bent["gamma0"], bent["plan"])
    # the central result is exact to ~4e-11, so the difference is the forward error bound
    assert scaled_rel_error(fwd.J, cen.J, bent["scale"]) < FORWARD_RTOL
    assert scaled_rel_error(fwd.J_end, cen.J_end, bent["scale"]) < FORWARD_RTOL


def test_fd_jacobian_points_and_end_pose_are_the_ivp_at_gamma0(bent: dict) -> None:
    res = FDJacobian(FDConfig(), None).compute(bent["model"], bent["gamma0"], bent["plan"])
    pts, pe, Re = positions_at(bent["model"], bent["gamma0"], bent["plan"])
    # the same compiled integration on the same grid: identical arithmetic
    np.testing.assert_array_equal(res.points, pts)
    np.testing.assert_array_equal(res.end_pose.p, pe)
    np.testing.assert_array_equal(res.end_pose.R, Re)


def test_j_end_matches_differences_of_the_end_pose(bent: dict) -> None:
    res = FDJacobian(FDConfig(), None).compute(bent["model"], bent["gamma0"], bent["plan"])
    # forward-difference bound as for J; the small-angle vee of Ra Rb^T differs from log by O(d^3)
    assert scaled_rel_error(res.J_end, bent["Je"], bent["scale"]) < FORWARD_RTOL
    # the last control point is s = L: its rows of J are the end-position rows of J_end (the same last
    # step, integrated as a point and as the end: equal up to round-off)
    np.testing.assert_allclose(res.J[-3:], res.J_end[:3], rtol=0, atol=ROUND * np.abs(res.J_end[:3]).max())


def test_relative_step_override_is_used(bent: dict) -> None:
    coarse = FDJacobian(FDConfig(relative_step=1e-2), None).compute(bent["model"], bent["gamma0"], bent["plan"])
    fine = FDJacobian(FDConfig(), None).compute(bent["model"], bent["gamma0"], bent["plan"])
    # a 1e-2 forward step has truncation error ~1e-2 x O(1): visibly worse than the default
    err_coarse = scaled_rel_error(coarse.J, bent["J"], bent["scale"])
    assert err_coarse > 100 * scaled_rel_error(fine.J, bent["J"], bent["scale"])


@pytest.mark.parametrize(
    ("fixed", "zero_cols"),
    [
        (["p0", "R0"], list(range(6))),
        (["R0.z"], [5]),
        (["p0.x", "m0"], [0, 9, 10, 11]),
        (["n0.y"], [7]),
    ],
)
def test_masked_columns_are_exactly_zero_and_the_others_unchanged(
    bent: dict, fixed: list[str], zero_cols: list[int]
) -> None:
    full = FDJacobian(FDConfig(), None).compute(bent["model"], bent["gamma0"], bent["plan"])
    res = FDJacobian(FDConfig(fixed=fixed), None).compute(bent["model"], bent["gamma0"], bent["plan"])
    free = [c for c in range(12) if c not in zero_cols]
    assert not res.mask[zero_cols].any() and res.mask[free].all()
    assert np.all(res.J[:, zero_cols] == 0.0) and np.all(res.J_end[:, zero_cols] == 0.0)
    # free columns are the same perturbations, integrated by the same code: bitwise identical
    np.testing.assert_array_equal(res.J[:, free], full.J[:, free])
    np.testing.assert_array_equal(res.J_end[:, free], full.J_end[:, free])


def test_fd_masked_plugin_fixes_p0_and_r0_by_default(bent: dict) -> None:
    res = FDMaskedJacobian(FDMaskedJacobian.Config(), None).compute(bent["model"], bent["gamma0"], bent["plan"])
    assert np.all(res.J[:, :6] == 0.0)
    assert res.mask.tolist() == [False] * 6 + [True] * 6


def test_single_arm_context_fixes_the_clamped_end(bent: dict) -> None:
    ctx = PluginContext(model=bent["model"], marker_s=bent["s"], arms=1, rng=np.random.default_rng(0),
                        base_pose=Pose(np.zeros(3), np.eye(3)))
    res = FDJacobian(FDConfig(fixed=["n0.z"]), ctx).compute(bent["model"], bent["gamma0"], bent["plan"])
    assert res.mask.tolist() == [False] * 6 + [True, True, False] + [True] * 3


@pytest.mark.parametrize("bad", ["q0", "R0.w", "r0", "n0.xy", "m", "p0.X"])
def test_parse_mask_rejects_bad_names_listing_valid_ones(bad: str) -> None:
    valid = r"valid: p0, R0, n0, m0 or one axis like R0\.z"
    with pytest.raises(ConfigError, match=rf"{bad!r} is not a Γ0 component; {valid}"):
        parse_mask(["p0", bad])


def test_parse_mask_blocks_and_axes() -> None:
    assert parse_mask([]).all()
    assert np.flatnonzero(~parse_mask(["R0"])).tolist() == [3, 4, 5]
    assert np.flatnonzero(~parse_mask(["R0.z", "n0.x"])).tolist() == [5, 6]


@pytest.mark.parametrize(("config", "match"), [
    (FDConfig(scheme="backward"), "scheme must be forward or central, got 'backward'"),
    (FDConfig(relative_step=-1e-6), "relative_step must be >= 0, got -1e-06"),
])
def test_fd_plugin_refuses_bad_config(config: FDConfig, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        FDJacobian(config, None)


# ---------------------------------------------------------------------------------------------- law
def toy_jacobian(rng: np.random.Generator, scale: np.ndarray, mask: np.ndarray | None = None) -> JacobianResult:
    """A well-conditioned square (12, 12) J in physical units (columns divided by their scales), for
    a linear toy plant p(x) = J x with four control points."""
    Q1, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    Q2, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    Js = (Q1 * np.linspace(1.0, 2.0, 12)) @ Q2.T  # scaled J: singular values 1..2, cond 2
    L = scale[0]
    J = Js * L / scale  # shape_step works on J diag(scale) / L
    m = np.ones(12, dtype=bool) if mask is None else mask
    return JacobianResult(J, scale, m, np.zeros((4, 3)), Pose(np.zeros(3), np.eye(3)))


@pytest.mark.parametrize("gain", [0.1, 0.5, 1.0])
def test_shape_step_reduces_linear_error_by_one_minus_gain_per_step(gain: float) -> None:
    rng = np.random.default_rng(4)
    scale = characteristic_scales(0.5, 2.7e-3)
    jac = toy_jacobian(rng, scale)
    target = rng.normal(size=12) * 0.05
    x = np.zeros(12)
    err = target - jac.J @ x
    for _ in range(5):
        step = shape_step(jac, err, gain, 0.0).step
        x = x + step
        new = target - jac.J @ x
        # undamped inverse of a cond-2 square matrix: exact to a few eps x cond x |p| (|p| ~ |target|)
        np.testing.assert_allclose(new, (1 - gain) * err, rtol=0, atol=1e3 * EPS * np.abs(target).max())
        err = new


def test_damped_shape_step_contracts_by_one_minus_gain_up_to_eps2_over_sigma2() -> None:
    rng = np.random.default_rng(5)
    scale = characteristic_scales(0.5, 2.7e-3)
    jac = toy_jacobian(rng, scale)
    gain, damping = 0.3, 1e-3
    err = rng.normal(size=12) * 0.05
    new = err - jac.J @ shape_step(jac, err, gain, damping).step
    # with damping each singular direction contracts by 1 - K σ²/(σ²+ε²) = 1 - K + K ε²/(σ²+ε²), so the
    # norm ratio lies in [1 - K, 1 - K + K ε²/σ_min²] (σ_min = 1), up to round-off
    ratio = np.linalg.norm(new) / np.linalg.norm(err)
    assert 1 - gain - ROUND <= ratio <= 1 - gain + gain * damping**2 + ROUND


def test_shape_step_masked_rows_are_zero_and_sigmas_from_the_wrench_block() -> None:
    rng = np.random.default_rng(6)
    scale = characteristic_scales(0.5, 2.7e-3)
    mask = parse_mask(["p0", "R0"])
    jac = toy_jacobian(rng, scale, mask)
    law = shape_step(jac, rng.normal(size=12), 0.2, 1e-3)
    assert np.all(law.gain_pinv[:6] == 0.0) and np.all(law.step[:6] == 0.0)
    expected = np.linalg.svd((jac.J * scale / scale[0])[:, 6:], compute_uv=False)
    # the same scaled columns (J scale / L round-trips to a few eps) through the same SVD
    np.testing.assert_allclose(law.sigmas, expected, rtol=1e2 * EPS)
    assert law.sigma_min == pytest.approx(expected.min(), rel=1e2 * EPS)


def test_shape_step_is_gain_pinv_times_error() -> None:
    rng = np.random.default_rng(7)
    jac = toy_jacobian(rng, characteristic_scales(0.8, 0.06))
    err = rng.normal(size=12)
    law = shape_step(jac, err, 0.1, 1e-3)
    np.testing.assert_array_equal(law.step, law.gain_pinv @ err)


def test_pose_twist_is_minus_gain_times_translation_and_rotation_error() -> None:
    rng = np.random.default_rng(8)
    R_star = exp_so3(rng.normal(size=3))
    w = np.array([0.1, -0.2, 0.05])  # world-frame rotation error: R = exp(w) R*
    target = Pose(np.array([0.3, 0.1, 0.2]), R_star)
    e_t = np.array([0.01, -0.02, 0.005])
    current = Pose(target.p + e_t, exp_so3(w) @ R_star)
    tw = pose_twist(current, target, 20.0, 5.0, np.inf, np.inf)
    np.testing.assert_allclose(tw[:3], -20.0 * e_t, rtol=ROUND)  # (p* + e) - p*: one rounding
    # log(exp(w)) = w to the round-off of the log map (~1e-15 rad)
    np.testing.assert_allclose(tw[3:], -5.0 * w, rtol=0, atol=1e-13)


def test_pose_twist_saturates_keeping_direction() -> None:
    target = Pose(np.zeros(3), np.eye(3))
    current = Pose(np.array([0.3, -0.4, 0.0]), exp_so3(np.array([0.0, 0.0, 0.5])))
    tw = pose_twist(current, target, 20.0, 20.0, 0.1, 0.6)
    np.testing.assert_allclose(np.linalg.norm(tw[:3]), 0.1, rtol=ROUND)
    np.testing.assert_allclose(tw[:3] / 0.1, [-0.6, 0.8, 0.0], rtol=ROUND)
    np.testing.assert_allclose(tw[3:], [0.0, 0.0, -0.6], rtol=ROUND)  # log of exp, then a rescale
    # a twist already within the limit is returned unchanged
    v = np.array([0.01, 0.0, 0.0])
    assert saturate(v, 0.1) is v
    assert np.all(saturate(np.zeros(3), 0.0) == 0.0)


# ---------------------------------------------------------------------------------------------- supervisor
L_ROD = 0.5


def relaxed(**kw: float) -> SafetyConfig:
    """Safety limits with only the ones under test binding."""
    base = {"max_speed_m_s": 1e9, "max_angular_speed_rad_s": 1e9, "max_accel_m_s2": 1e9,
            "max_angular_accel_rad_s2": 1e9, "workspace_min": [-10.0] * 3, "workspace_max": [10.0] * 3}
    base.update(kw)
    return SafetyConfig(**base)  # type: ignore[arg-type]  # typed keys above


def poses(*points: list[float]) -> list[Pose]:
    return [Pose(np.asarray(p, dtype=float), np.eye(3)) for p in points]


def assert_one_common_factor(out: np.ndarray, cmd: np.ndarray) -> float:
    """``out`` = f ``cmd`` for one scalar f in (0, 1] (every arm, linear and angular); returns f."""
    f = float(np.linalg.norm(out) / np.linalg.norm(cmd))
    np.testing.assert_allclose(out, f * cmd, rtol=0, atol=ROUND * np.abs(cmd).max())  # one product each
    assert 0.0 < f <= 1.0
    return f


def test_speed_limit_scales_all_arms_by_one_factor() -> None:
    sup = Supervisor(relaxed(max_speed_m_s=0.1, max_angular_speed_rad_s=0.6), L_ROD, 2, None)
    cmd = np.array([[0.3, 0.0, 0.0, 0.0, 0.2, 0.0], [0.0, 0.05, -0.02, 0.1, 0.0, 0.0]])
    out = sup.filter(cmd, poses([0, 0, 0], [0.3, 0, 0]), 0.01).twists
    f = assert_one_common_factor(out, cmd)
    assert f == pytest.approx(0.1 / 0.3, rel=ROUND)  # the fastest arm sets the factor
    assert np.linalg.norm(out[0, :3]) == pytest.approx(0.1, rel=ROUND)


def test_angular_speed_limit_scales_translation_too() -> None:
    sup = Supervisor(relaxed(max_speed_m_s=0.1, max_angular_speed_rad_s=0.6), L_ROD, 2, None)
    cmd = np.array([[0.05, 0.0, 0.0, 0.0, 0.0, 1.2], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    out = sup.filter(cmd, poses([0, 0, 0], [0.3, 0, 0]), 0.01).twists
    assert assert_one_common_factor(out, cmd) == pytest.approx(0.5, rel=ROUND)


def test_acceleration_limit_scales_all_arms_by_one_factor() -> None:
    dt = 0.01
    sup = Supervisor(relaxed(max_accel_m_s2=1.0, max_angular_accel_rad_s2=6.0), L_ROD, 2, None)
    cmd = np.array([[0.05, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.02, 0.0, 0.0, 0.0, 0.03]])
    grippers = poses([0, 0, 0], [0.3, 0, 0])
    out = sup.filter(cmd, grippers, dt).twists
    # from rest: dv = 0.05 would need 5 m/s^2; one factor 0.01 / 0.05 for every arm
    assert assert_one_common_factor(out, cmd) == pytest.approx(1.0 * dt / 0.05, rel=ROUND)
    # ramping up, every step changes the binding arm's velocity by exactly a_max dt, direction kept
    last = out
    for _ in range(3):
        out = sup.filter(cmd, grippers, dt).twists
        assert np.linalg.norm(out[0, :3] - last[0, :3]) == pytest.approx(1.0 * dt, rel=ROUND)
        assert_one_common_factor(out, cmd)
        last = out


def integrate_separation(sup: Supervisor, cmd: np.ndarray, start: list[Pose], dt: float, steps: int) -> list[float]:
    """Apply the supervisor's output to gripper positions for ``steps`` periods; distances s=0 to s=L."""
    ps = [g.p.copy() for g in start]
    base = sup.base.p if sup.base is not None else None
    out = []
    for _ in range(steps):
        tw = sup.filter(cmd, [Pose(p, np.eye(3)) for p in ps], dt).twists
        ps = [p + tw[i, :3] * dt for i, p in enumerate(ps)]
        a = ps[0] if base is None else base
        out.append(float(np.linalg.norm(ps[-1] - a)))
    return out


@pytest.mark.parametrize("cmd", [
    [[-0.05, 0.0, 0.0, 0, 0, 0], [0.05, 0.0, 0.0, 0, 0, 0]],  # both arms pulling apart
    [[0.0, 0.0, 0.0, 0, 0, 0], [0.08, 0.0, 0.0, 0, 0, 0]],  # one arm pulling
    [[0.02, 0.0, 0.0, 0, 0, 0], [0.1, 0.0, 0.0, 0, 0, 0]],  # both moving the same way, one faster
])
def test_separation_never_exceeds_length_times_one_minus_margin(cmd: list[list[float]]) -> None:
    sup = Supervisor(relaxed(max_speed_m_s=0.1), L_ROD, 2, None)
    d = integrate_separation(sup, np.array(cmd), poses([0, 0, 0], [0.4, 0, 0]), 0.01, 400)
    limit = L_ROD * (1 - sup.cfg.separation_margin)
    # the correction removes the separating velocity exactly; only the position sums' round-off remains
    assert max(d) <= limit + SUM_ROUND_M
    assert d[-1] > limit - 0.1 * 0.01  # it stops within one period's relative travel (<= 0.1 m/s) of it


def test_separation_beyond_the_limit_only_shrinks() -> None:
    sup = Supervisor(relaxed(max_speed_m_s=0.1), L_ROD, 2, None)
    cmd = np.array([[0.0] * 6, [0.01, 0, 0, 0, 0, 0]])  # still asking to separate
    d = integrate_separation(sup, cmd, poses([0, 0, 0], [0.495, 0, 0]), 0.01, 20)
    assert np.all(np.diff([0.495, *d]) <= SUM_ROUND_M)
    assert d[-1] <= L_ROD * (1 - sup.cfg.separation_margin) + SUM_ROUND_M


def test_single_arm_separation_from_the_clamp_is_limited() -> None:
    base = Pose(np.zeros(3), np.eye(3))
    sup = Supervisor(relaxed(max_speed_m_s=0.1), L_ROD, 1, base)
    d = integrate_separation(sup, np.array([[0.0, 0.0, 0.1, 0, 0, 0]]), poses([0, 0, 0.4]), 0.01, 300)
    assert max(d) <= L_ROD * (1 - sup.cfg.separation_margin) + SUM_ROUND_M


def test_workspace_bound_caps_only_outward_velocity() -> None:
    box = relaxed(workspace_min=[-1.0, -1.0, -0.2], workspace_max=[1.0, 1.0, 1.0])
    sup = Supervisor(box, L_ROD, 2, None)
    horizon = sup.wall_horizon_s
    grippers = poses([0.9995, 0.0, 0.0], [0.7, 0.0, -0.2])  # 0.36 m apart: separation not binding
    cmd = np.array([[0.1, 0.02, 0.0, 0.0, 0.0, 0.3], [0.0, 0.01, -0.1, 0.0, 0.0, 0.0]])
    v = sup.filter(cmd, grippers, 0.01)
    # towards a wall at most (distance to it) / horizon: 0.5 mm away -> 0.005 m/s; on the wall -> 0;
    # components along the wall and rotations untouched
    expected = np.array([[0.0005 / horizon, 0.02, 0.0, 0.0, 0.0, 0.3], [0.0, 0.01, 0.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(v.twists, expected, rtol=ROUND, atol=0)  # a difference over a constant
    assert "gripper 0 near workspace bound" in v.notes and "gripper 1 near workspace bound" in v.notes
    # moving back inside is not limited
    back = sup.filter(-cmd, grippers, 0.01).twists
    np.testing.assert_array_equal(back, -cmd)


def test_workspace_wall_is_never_crossed_under_a_persistent_outward_command() -> None:
    box = relaxed(workspace_min=[-1.0, -1.0, -1.0], workspace_max=[1.0, 1.0, 1.0], max_speed_m_s=0.1)
    sup = Supervisor(box, L_ROD, 2, None)
    ps = [np.array([0.7, 0.0, 0.0]), np.array([0.95, 0.0, 0.3])]
    cmd = np.array([[0.0, 0.0, 0.0, 0, 0, 0], [0.1, 0.0, 0.0, 0, 0, 0]])
    xs = []
    for _ in range(300):
        tw = sup.filter(cmd, [Pose(p, np.eye(3)) for p in ps], 0.01).twists
        ps = [p + tw[i, :3] * 0.01 for i, p in enumerate(ps)]
        xs.append(ps[1][0])
    assert max(xs) <= 1.0  # the gap shrinks by (1 - dt / horizon) per period: it never reaches the wall
    assert xs[-1] > 1.0 - 1e-6  # ... but it gets there: 0.1 m/s until 1 cm away, then 0.01 x 0.9^260 ~ 1e-14
    assert np.all(np.diff(xs) >= 0)


def test_hold_resets_the_acceleration_reference() -> None:
    sup = Supervisor(relaxed(max_accel_m_s2=1.0), L_ROD, 2, None)
    cmd = np.array([[0.005, 0, 0, 0, 0, 0], [0.0] * 6])
    sup.filter(cmd, poses([0, 0, 0], [0.3, 0, 0]), 0.01)
    assert np.all(sup.hold() == 0.0)
    out = sup.filter(-cmd, poses([0, 0, 0], [0.3, 0, 0]), 0.01).twists
    np.testing.assert_array_equal(out, -cmd)  # dv = 0.005 from rest is within a_max dt = 0.01


def test_stop_check_reasons() -> None:
    cfg = SafetyConfig(sigma_min=1e-6, stale_timeout_s=0.5, workspace_min=[-1, -1, -1], workspace_max=[1, 1, 1])
    sup = Supervisor(cfg, L_ROD, 2, None)
    inside = poses([0, 0, 0], [0.3, 0, 0])
    assert sup.stop_check(1e-3, 0.0, inside) == ""
    assert sup.stop_check(float("nan"), 0.0, inside) == ""  # no Jacobian yet: nothing to judge
    assert sup.stop_check(1e-3, 0.5, inside) == ""  # exactly at the timeout is not stale yet
    assert sup.stop_check(5e-7, 0.0, inside) == "stability: sigma_min 5e-07 below threshold 1e-06"
    assert sup.stop_check(1e-3, 0.51, inside) == "perception stale for 0.51 s (timeout 0.50 s)"
    outside = poses([0, 0, 0], [0.3, 0, 1.2])
    assert sup.stop_check(1e-3, 0.0, outside) == "gripper 1 at [0.3, 0.0, 1.2] is outside the workspace box"
    # stability is checked first
    assert sup.stop_check(1e-9, 2.0, outside).startswith("stability:")


@pytest.mark.parametrize("arm", [0, 1])
@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("face", ["min", "max"])
def test_stop_check_workspace_round_off_is_1e_9_m_on_every_face(face: str, axis: int, arm: int) -> None:
    """The box allows 1e-9 m of round-off (the docstring's figure): a gripper exactly at the bound -+ 1e-9
    is inside, one float further out is outside, on each of the six faces and for either arm."""
    lo, hi = [-1.0, -0.5, 0.1], [1.5, 0.5, 0.9]
    sup = Supervisor(SafetyConfig(workspace_min=lo, workspace_max=hi), L_ROD, 2, None)
    edge = lo[axis] - 1e-9 if face == "min" else hi[axis] + 1e-9
    beyond = float(np.nextafter(edge, -np.inf if face == "min" else np.inf))
    for x, outside in ((edge, False), (beyond, True)):
        p = [[0.0, 0.0, 0.5], [0.3, 0.0, 0.5]]
        p[arm][axis] = x
        reason = sup.stop_check(1e-3, 0.0, poses(*p))
        assert reason.endswith("is outside the workspace box") if outside else reason == ""
        assert reason.startswith(f"gripper {arm} at") or not outside

def test_compiled_normal_solve_matches_lapack_and_refuses_a_singular_gram():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(22, 13)) * np.logspace(0, -3, 13)  # columns of very different weight
    r = rng.normal(size=22)
    G = A.T @ A
    # reference: LAPACK's LU on the same damped normal equations
    ref = np.linalg.solve(G + 1e-8 * np.trace(G) / 13 * np.eye(13), A.T @ r)
    out = np.empty(13)
    assert normal_solve_into(A, r, 1e-8, out)
    np.testing.assert_allclose(out, ref, rtol=1e-8, atol=1e-12 * np.abs(ref).max())
    # a zero column without damping: the Gram matrix is singular, the kernel says so
    A[:, 4] = 0.0
    assert not normal_solve_into(A, r, 0.0, out)
