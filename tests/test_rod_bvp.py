"""Boundary-value solves: closed forms, invariants, the traps of docs/physics.md and failure modes.

Frames: R0 = [[0,0,1],[0,1,0],[-1,0,0]] maps the local tangent z to world x, local y to world y and local
x to world -z, so gravity (world -z) loads a horizontal rod along its local x axis and bends it about
local y (stiffness EIy).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import simpson, solve_ivp

from dloctl.errors import ConvergenceError, ParameterError
from dloctl.rod import Gamma0, RodModel, integrate, is_stable, solve_clamped_clamped, solve_clamped_free
from dloctl.rod.shooting import DEFAULT_TOL, elastic_energy
from dloctl.rod.so3 import exp_so3, hat, log_so3

HORIZONTAL = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
ORIGIN = np.zeros(3)
MIRROR_Y = np.diag([1.0, -1.0, 1.0])


def rubber_band() -> RodModel:
    return RodModel.circular(0.5, 5e-3, 3.2e6, 0.5, 1100.0)


def steel_like() -> RodModel:
    return RodModel.circular(0.8, 2e-3, 5e9, 0.5, 1100.0)


def pose_error(shape, pL: np.ndarray, RL: np.ndarray) -> tuple[float, float]:
    """(|p(L) - pL| / L, |log(RL^T R(L))| [rad]) of a shape."""
    return (
        float(np.linalg.norm(shape.p[-1] - pL) / shape.model.length),
        float(np.linalg.norm(log_so3(RL.T @ shape.R[-1]))),
    )


def reference_end_pose(model: RodModel, gamma0: Gamma0) -> tuple[np.ndarray, np.ndarray]:
    """End pose of a homogeneous rod by scipy DOP853 (rtol 1e-12) on the 18 plain ODEs of paper eq. (1):
    an integrator independent of the compiled one."""
    kse_inv, kbt_inv = 1.0 / model.shear_stiffness[0], 1.0 / model.bending_stiffness[0]
    v_star, u_star = model.rest_strain[0], model.rest_curvature[0]
    f = model.linear_density[0] * model.gravity

    def rhs(_s: float, z: np.ndarray) -> np.ndarray:
        R, n, m = z[3:12].reshape(3, 3), z[12:15], z[15:18]
        dp = R @ (kse_inv * (R.T @ n) + v_star)
        u = kbt_inv * (R.T @ m) + u_star
        return np.concatenate([dp, (R @ hat(u)).ravel(), -f, -np.cross(dp, n) - model.distributed_moment])

    y0 = np.concatenate([gamma0.p0, gamma0.R0.ravel(), gamma0.n0, gamma0.m0])
    sol = solve_ivp(rhs, (0.0, model.length), y0, method="DOP853", rtol=1e-12, atol=1e-14)
    return sol.y[0:3, -1], sol.y[3:12, -1].reshape(3, 3)


def arc_positions(R0: np.ndarray, curvature: np.ndarray, s: np.ndarray) -> np.ndarray:
    """p(s) - p0 of a rod with constant curvature vector ``curvature`` (local, normal to e3) from R0:
    R0 (sin(k s)/k e3 + (1 - cos(k s))/k (a x e3)), a = curvature / k."""
    k = np.linalg.norm(curvature)
    a = curvature / k
    e3 = np.array([0.0, 0.0, 1.0])
    local = np.outer(np.sin(k * s) / k, e3) + np.outer((1 - np.cos(k * s)) / k, np.cross(a, e3))
    return local @ R0.T


# --------------------------------------------------------------------------------------- closed forms
@pytest.mark.parametrize("axis", [0, 1])
def test_pure_end_moment_bends_into_circular_arc_of_radius_ei_over_m(axis: int) -> None:
    # anisotropic section (EIx != EIy): bending about local x and local y give different radii
    model = RodModel.from_stiffness(
        0.5,
        bending_stiffness=(0.01, 0.025),
        torsional_stiffness=0.008,
        axial_stiffness=1e3,
        gravity=(0.0, 0.0, 0.0),
    )
    EI = model.bending_stiffness[0, axis]
    M = 3.0 * EI / model.length  # 3 rad of total bending
    tip_moment = M * HORIZONTAL[:, axis]  # along the local bending axis, which stays fixed in the world
    shape = solve_clamped_free(model, (ORIGIN, HORIZONTAL), tip_moment=tip_moment)
    radius = EI / M
    curvature = np.zeros(3)
    curvature[axis] = 1.0 / radius
    # n = 0 and u constant: RKMK is exact for R and RK4 is Simpson's rule for p, error
    # L (h/radius)^4 / 2880 * radius ~ 1e-11 m; the shooting tolerance (1e-10 EI/L on m) adds ~1e-10 L
    np.testing.assert_allclose(shape.p, arc_positions(HORIZONTAL, curvature, shape.s), rtol=0, atol=1e-9 * model.length)
    for k in (25, 50, 100):
        np.testing.assert_allclose(shape.R[k], HORIZONTAL @ exp_so3(shape.s[k] * curvature), rtol=0, atol=1e-9)
    # the arc bends towards a x e3 (a the bending axis), so its centre is p0 + radius R0 (a x e3)
    center = radius * (HORIZONTAL @ np.cross(curvature * radius, [0.0, 0.0, 1.0]))
    np.testing.assert_allclose(np.linalg.norm(shape.p - center, axis=1), radius, rtol=0, atol=1e-9 * model.length)


def test_pure_moment_on_two_pieces_gives_two_arcs() -> None:
    # heterogeneous rod (concatenate): each piece bends with its own radius EI_i / M, and the second arc
    # starts tangent to the first at the break, which must be a grid node
    soft = RodModel.from_stiffness(
        0.2, bending_stiffness=0.01, torsional_stiffness=0.008, axial_stiffness=1e3, gravity=(0.0, 0.0, 0.0)
    )
    stiff = RodModel.from_stiffness(
        0.3, bending_stiffness=0.03, torsional_stiffness=0.02, axial_stiffness=1e3, gravity=(0.0, 0.0, 0.0)
    )
    model = RodModel.concatenate([soft, stiff], n_segments=100)
    assert 0.2 in model.grid.s.tolist()
    M = 0.05
    shape = solve_clamped_free(model, (ORIGIN, HORIZONTAL), tip_moment=M * HORIZONTAL[:, 1])
    k1, k2 = np.array([0.0, M / 0.01, 0.0]), np.array([0.0, M / 0.03, 0.0])
    p_break = arc_positions(HORIZONTAL, k1, np.array([0.2]))[0]
    R_break = HORIZONTAL @ exp_so3(0.2 * k1)
    p_tip = p_break + arc_positions(R_break, k2, np.array([0.3]))[0]
    # same sources as the single arc: Simpson error and shooting tolerance, ~1e-10 L
    np.testing.assert_allclose(shape.p[-1], p_tip, rtol=0, atol=1e-9 * model.length)
    np.testing.assert_allclose(shape.R[-1], R_break @ exp_so3(0.3 * k2), rtol=0, atol=1e-9)


def small_load_rod(linear_density: float = 0.0) -> RodModel:
    """EI = 0.01 N m^2, GA = EA / 3 = 333 N (shear shows at ~1e-4), L = 0.5 m."""
    return RodModel.from_stiffness(
        0.5,
        bending_stiffness=0.01,
        torsional_stiffness=0.0077,
        axial_stiffness=1e3,
        linear_density=linear_density,
        gravity=(0.0, 0.0, -9.81) if linear_density else (0.0, 0.0, 0.0),
    )


def test_small_tip_load_deflects_pl3_over_3ei() -> None:
    model = small_load_rod()
    L, EI, GA = model.length, model.bending_stiffness[0, 1], model.shear_stiffness[0, 0]
    P = 3e-3 * EI / L**2  # delta / L = 1e-3
    shape = solve_clamped_free(model, (ORIGIN, HORIZONTAL), tip_force=(0.0, 0.0, -P))
    deflection = -shape.p[-1, 2]
    bending = P * L**3 / (3 * EI)
    shear = P * L / GA  # Timoshenko's shear term: a Cosserat rod shears by n / GA
    ratio = bending / L
    # Euler-Bernoulli misses the shear term (relative 3 EI / (GA L^2) = 3.6e-4) and the geometric
    # nonlinearity (relative ~(delta/L)^2, measured 1.03 (delta/L)^2)
    assert abs(deflection / bending - 1) <= 1.1 * shear / bending + 2 * ratio**2
    # with the shear term only the nonlinearity and the shooting tolerance (1e-10 EI/L^2 on n, so
    # ~1e-10 L / delta relative) remain
    assert abs(deflection / (bending + shear) - 1) <= 2 * ratio**2 + 10 * DEFAULT_TOL / ratio


def test_gravity_cantilever_small_deflection_wl4_over_8ei() -> None:
    model = small_load_rod(linear_density=2e-4)
    L, EI, GA = model.length, model.bending_stiffness[0, 1], model.shear_stiffness[0, 0]
    w = 2e-4 * 9.81
    shape = solve_clamped_free(model, (ORIGIN, HORIZONTAL))
    deflection = -shape.p[-1, 2]
    bending = w * L**4 / (8 * EI)  # delta / L = 3e-3
    shear = w * L**2 / (2 * GA)
    ratio = bending / L
    # sources as for the tip load; shear relative 4 EI / (GA L^2) = 4.8e-4; nonlinearity measured
    # 0.8 (delta/L)^2
    assert abs(deflection / bending - 1) <= 1.1 * shear / bending + 2 * ratio**2
    assert abs(deflection / (bending + shear) - 1) <= 2 * ratio**2 + 10 * DEFAULT_TOL / ratio


def test_clamped_clamped_uniform_load_midspan_wl4_over_384ei() -> None:
    model = small_load_rod(linear_density=2e-4)
    L, EI, GA, EA = (
        model.length,
        model.bending_stiffness[0, 1],
        model.shear_stiffness[0, 0],
        model.shear_stiffness[0, 2],
    )
    w = 2e-4 * 9.81
    shape = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), (np.array([L, 0.0, 0.0]), HORIZONTAL))
    assert shape.s[50] == pytest.approx(L / 2)
    deflection = -shape.p[50, 2]
    bending = w * L**4 / (384 * EI)
    shear = w * L**2 / (8 * GA)
    # with both ends held, the sag stretches the rod: tension ~2.4 EA (delta/L)^2 stiffens it by
    # ~T L^2 / (42 EI) (relative 6e-6 here); EB also misses shear (relative 48 EI / (GA L^2) = 5.8e-3)
    membrane = 0.1 * EA * deflection**2 / EI
    assert abs(deflection / bending - 1) <= 1.1 * shear / bending + membrane
    assert abs(deflection / (bending + shear) - 1) <= membrane + 10 * DEFAULT_TOL * L / deflection
    assert shape.stable is True


def test_anisotropic_ribbon_sags_by_its_bending_stiffness_in_each_orientation() -> None:
    # 12 x 4 mm ribbon: EIy / EIx = 9. Held flat (gravity along local x, bending about local y) and
    # on edge (cross-section turned 90 degrees about the tangent).
    ribbon = RodModel.rectangular(0.5, 0.012, 0.004, 2e8, 0.45, 10.0)
    L, w = ribbon.length, ribbon.linear_density[0] * 9.81
    on_edge = HORIZONTAL @ exp_so3(np.array([0.0, 0.0, math.pi / 2]))
    sags = {}
    for name, R, EI in (
        ("flat", HORIZONTAL, ribbon.bending_stiffness[0, 1]),
        ("edge", on_edge, ribbon.bending_stiffness[0, 0]),
    ):
        shape = solve_clamped_clamped(ribbon, (ORIGIN, R), (np.array([L, 0.0, 0.0]), R))
        assert shape.stable is True
        sags[name] = -shape.p[50, 2]
        GA, EA = ribbon.shear_stiffness[0, 0], ribbon.shear_stiffness[0, 2]
        expected = w * L**4 / (384 * EI) + w * L**2 / (8 * GA)
        # membrane stiffening as in the isotropic case (up to 2.7e-4 here) plus the shooting tolerance
        # relative to the sag (1e-10 L / delta)
        assert abs(sags[name] / expected - 1) <= 0.1 * EA * sags[name] ** 2 / EI + 10 * DEFAULT_TOL * L / sags[name]
    assert sags["flat"] < sags["edge"]
    # the flat one bends about the stiff axis
    assert ribbon.bending_stiffness[0, 1] / ribbon.bending_stiffness[0, 0] == pytest.approx(9.0)


# ------------------------------------------------------------------------------------------ invariants
def test_mirror_symmetric_problem_gives_mirror_symmetric_sag() -> None:
    model = rubber_band()
    shape = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), (np.array([0.45, 0.0, 0.0]), HORIZONTAL))
    # same end orientations: the problem is symmetric under x -> 0.45 - x with s -> L - s
    # (the forward integration is not, so the RK4 error ~1e-9 L and the tolerance remain)
    np.testing.assert_allclose(shape.p[::-1, 0], 0.45 - shape.p[:, 0], rtol=0, atol=1e-8 * model.length)
    np.testing.assert_allclose(shape.p[::-1, 2], shape.p[:, 2], rtol=0, atol=1e-8 * model.length)
    np.testing.assert_allclose(shape.p[:, 1], 0.0, rtol=0, atol=1e-12)  # in-plane loads: no y at all
    # the midpoint is the lowest point, and each clamp carries half the weight, so no vertical force is
    # left at midspan: n0 carries the grid's RK4 error and the tolerance (measured 3e-10 of the weight)
    assert np.argmin(shape.p[:, 2]) == 50
    assert abs(shape.n[50, 2]) <= 1e-8 * abs(model.weight[2])


def test_mirrored_3d_problem_gives_mirrored_shape() -> None:
    model = rubber_band()
    pL = np.array([0.38, 0.08, 0.03])
    RL = exp_so3(np.array([0.1, 0.2, -0.25])) @ HORIZONTAL
    shape = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), (pL, RL))
    # mirror y -> -y: positions M p, frames M R M (a proper rotation: local y flips with the world's)
    mirrored = solve_clamped_clamped(
        model, (ORIGIN, MIRROR_Y @ HORIZONTAL @ MIRROR_Y), (MIRROR_Y @ pL, MIRROR_Y @ RL @ MIRROR_Y)
    )
    assert shape.stable is True and mirrored.stable is True
    assert np.abs(shape.p[:, 1]).max() > 0.05  # a genuinely 3D shape
    # sign flips are exact in floating point, so only round-off differs (measured 1e-15)
    np.testing.assert_allclose(mirrored.p, shape.p @ MIRROR_Y, rtol=0, atol=1e-9 * model.length)
    np.testing.assert_allclose(mirrored.R, MIRROR_Y @ shape.R @ MIRROR_Y, rtol=0, atol=1e-9)


def test_clamped_clamped_solution_reintegrated_meets_both_poses() -> None:
    model = rubber_band()
    pL = np.array([0.38, 0.08, 0.03])
    RL = exp_so3(np.array([0.1, 0.2, -0.25])) @ HORIZONTAL
    shape = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), (pL, RL))
    np.testing.assert_array_equal(shape.p[0], ORIGIN)
    np.testing.assert_array_equal(shape.R[0], HORIZONTAL)
    again = integrate(model, shape.gamma0)
    dp, dR = pose_error(again, pL, RL)
    assert dp <= DEFAULT_TOL and dR <= DEFAULT_TOL  # the tolerance the solve was asked for
    assert shape.residual <= DEFAULT_TOL
    # an independent integrator (scipy DOP853) from the same Γ0 reaches the pose up to the RK4 error of
    # the 100-segment grid, estimated by Richardson from 100 and 200 segments (error ∝ h^4, so
    # e(100) = |x(100) - x(200)| 16/15; 20 % margin for the next order). Measured 9e-8 L and 1.4e-6 rad:
    # this shape curves up to 17 1/m, twice the IVP test case's curvature.
    fine = integrate(model.with_options(n_segments=200), shape.gamma0)
    error_p = np.linalg.norm(again.p[-1] - fine.p[-1]) * 16 / 15
    error_R = np.linalg.norm(log_so3(fine.R[-1].T @ again.R[-1])) * 16 / 15
    p_ref, R_ref = reference_end_pose(model, shape.gamma0)
    assert np.linalg.norm(p_ref - pL) <= 1.2 * error_p + DEFAULT_TOL * model.length
    assert np.linalg.norm(log_so3(RL.T @ R_ref)) <= 1.2 * error_R + DEFAULT_TOL


def test_clamped_free_solution_reintegrated_meets_tip_loads() -> None:
    model = rubber_band().scaled(bending=20.0)
    F, M = np.array([0.05, -0.1, 0.2]), np.array([0.002, 0.004, -0.001])
    shape = solve_clamped_free(model, (ORIGIN, HORIZONTAL), tip_force=F, tip_moment=M)
    again = integrate(model, shape.gamma0)
    EI, L = model.characteristic_bending, model.length
    # residual scaled by EI/L^2 (force) and EI/L (moment), as the solver measures it
    assert np.linalg.norm(again.n[-1] - F) <= DEFAULT_TOL * EI / L**2
    assert np.linalg.norm(again.m[-1] - M) <= DEFAULT_TOL * EI / L


def test_warm_start_from_nearby_solution_converges_in_few_iterations() -> None:
    model = rubber_band()
    cold = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), (np.array([0.45, 0.0, 0.0]), HORIZONTAL))
    moved = (np.array([0.451, 0.0, 0.0005]), exp_so3(np.array([0.0, 0.002, 0.0])) @ HORIZONTAL)  # ~1 mm
    warm = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), moved, guess=cold.gamma0)
    # Broyden-updated LM from 1e-3 to 1e-10 residual: superlinear, measured 5 steps; the physical path
    # from scratch takes ~70
    assert warm.iterations <= 8
    assert warm.residual <= DEFAULT_TOL
    assert warm.stable is True
    # and it is the same equilibrium the physical path reaches from scratch (tolerance-level agreement)
    scratch = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), moved)
    np.testing.assert_allclose(warm.p, scratch.p, rtol=0, atol=1e-8 * model.length)
    # a guess that already meets the tolerance costs no iteration at all
    again = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), moved, guess=warm.gamma0)
    assert again.iterations == 0


def test_failed_guess_falls_back_to_the_physical_path_unless_told_not_to() -> None:
    model = rubber_band()
    end = (np.array([0.45, 0.0, 0.0]), HORIZONTAL)
    scratch = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), end)
    wild = np.array([1e3, -1e3, 1e3, 50.0, -50.0, 50.0])  # a wrench no warm start recovers from in 15 steps
    with pytest.raises(ConvergenceError, match="from the guess"):
        solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), end, guess=wild, max_iterations=15, fallback=False)
    # with the default fallback the same call lands on the physical path's equilibrium
    rescued = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), end, guess=wild, max_iterations=15)
    np.testing.assert_allclose(rescued.p, scratch.p, rtol=0, atol=1e-8 * model.length)


def test_heterogeneous_clamped_clamped_solve_meets_poses() -> None:
    model = rubber_band().with_profile([0.0, 0.15, 0.35, 0.5], [1.0, 4.0, 1.0])
    pL = np.array([0.42, -0.05, 0.02])
    RL = exp_so3(np.array([0.0, -0.1, 0.2])) @ HORIZONTAL
    shape = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), (pL, RL))
    dp, dR = pose_error(integrate(model, shape.gamma0), pL, RL)
    assert dp <= DEFAULT_TOL and dR <= DEFAULT_TOL
    assert shape.stable is True
    # the stiff middle piece bends less: its mean curvature is below that of the soft ends
    curvature = np.linalg.norm(
        np.array([log_so3(a.T @ b) for a, b in zip(shape.R[:-1], shape.R[1:], strict=True)]), axis=1
    )
    middle = (shape.s[:-1] >= 0.15) & (shape.s[:-1] < 0.35)
    assert curvature[middle].mean() < curvature[~middle].mean()


# -------------------------------------------------------------------------------- docs/physics.md traps
def test_rubber_band_default_solve_is_stable_sag_not_arch() -> None:
    model = rubber_band()
    end = (np.array([0.45, 0.0, 0.0]), HORIZONTAL)
    sag = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), end)
    assert sag.p[50, 2] < -0.05  # midpoint well below the ends (measured -98 mm)
    assert sag.stable is True
    assert is_stable(sag)


def test_rubber_band_zero_guess_lands_on_unstable_arch() -> None:
    model = rubber_band()
    end = (np.array([0.45, 0.0, 0.0]), HORIZONTAL)
    arch = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), end, guess=np.zeros(6))
    assert arch.residual <= DEFAULT_TOL  # a converged equilibrium...
    assert arch.p[50, 2] > 0.05  # ...bulging upwards (measured +93 mm)...
    assert arch.stable is False  # ...that the conjugate-point test rejects
    assert not is_stable(arch)
    sag = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), end)
    # docs/physics.md: the arch is 191 mm from the sag (measured 191.0 mm) and has the higher energy
    assert np.linalg.norm(arch.p - sag.p, axis=1).max() == pytest.approx(0.191, abs=1e-3)
    assert elastic_energy(arch) > elastic_energy(sag)
    with pytest.raises(ConvergenceError, match="only an unstable equilibrium"):
        solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), end, guess=np.zeros(6), require_stable=True)


def test_steel_like_rod_default_solve_converges_to_stable_sag() -> None:
    model = steel_like()
    end = (np.array([0.72, 0.0, 0.0]), HORIZONTAL)
    shape = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), end)
    assert shape.residual <= DEFAULT_TOL
    assert shape.stable is True
    assert shape.p[50, 2] < -0.05  # sags (measured -156 mm at midspan)
    assert np.all(shape.p[1:-1, 2] < 0.0)


def test_gravity_cantilever_hangs_physically() -> None:
    model = RodModel.circular(0.5, 4e-3, 3.2e6, 0.5, 1100.0)
    shape = solve_clamped_free(model, (ORIGIN, HORIZONTAL))
    tip = shape.p[-1]
    assert tip[0] > 0.0 and tip[2] < 0.0
    # hangs: it never curls back or up (x non-decreasing, z non-increasing along s)
    assert np.all(np.diff(shape.p[:, 0]) >= 0.0) and np.all(np.diff(shape.p[:, 2]) <= 0.0)
    # the base carries the whole weight: exact (n' = -f integrated exactly), up to the force tolerance
    force_scale = model.characteristic_bending / model.length**2
    np.testing.assert_allclose(shape.gamma0.n0, model.weight, rtol=0, atol=DEFAULT_TOL * force_scale)
    # and the weight's moment about the base, m0 = ∫ (p - p0) x f ds (global equilibrium); Simpson on
    # 100 intervals of a smooth integrand, O(h^4) ~ 1e-7 relative
    f = model.linear_density[0] * model.gravity
    m0 = simpson(np.cross(shape.p - shape.p[0], f), x=shape.s, axis=0)
    np.testing.assert_allclose(shape.gamma0.m0, m0, rtol=0, atol=1e-6 * np.abs(m0).max())
    np.testing.assert_allclose(shape.n[-1], 0.0, rtol=0, atol=DEFAULT_TOL * force_scale)


# ----------------------------------------------------------------------------------------- failures
def test_unreachable_end_pose_raises_convergence_error_with_residual_and_iterations() -> None:
    model = rubber_band()
    # 1.5 L away: needs 50 % stretch; single shooting under that tension amplifies round-off by
    # e^(L sqrt(T/EI)) ~ e^90, so no path can converge (and none may return a shape that misses the pose)
    far = (np.array([0.75, 0.0, 0.0]), HORIZONTAL)
    with pytest.raises(ConvergenceError, match="no equilibrium found") as info:
        solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), far)
    err = info.value
    assert math.isfinite(err.residual) and err.residual > DEFAULT_TOL
    assert err.iterations > 0
    assert f"{err.residual:.3g}" in str(err) and str(err.iterations) in str(err)
    sag = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), (np.array([0.45, 0.0, 0.0]), HORIZONTAL))
    with pytest.raises(ConvergenceError):  # a warm start does not change that
        solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), far, guess=sag.gamma0)


def test_every_returned_shape_meets_its_poses() -> None:
    # random reachable and unreachable end poses: each solve either raises or meets the BCs
    model = rubber_band()
    rng = np.random.default_rng(11)
    for _ in range(6):
        pL = np.array([rng.uniform(0.2, 0.6), rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15)])
        RL = exp_so3(rng.normal(scale=0.3, size=3)) @ HORIZONTAL
        try:
            shape = solve_clamped_clamped(model, (ORIGIN, HORIZONTAL), (pL, RL), check_stability=False)
        except ConvergenceError as err:
            assert err.residual > DEFAULT_TOL
            continue
        dp, dR = pose_error(integrate(model, shape.gamma0), pL, RL)
        assert dp <= DEFAULT_TOL and dR <= DEFAULT_TOL


def test_clamped_free_failure_is_typed() -> None:
    model = rubber_band()
    # a 1 kN transverse tip force (2400 weights) with one LM iteration per continuation step: the load
    # ramp stalls, and the error reports the residual of the requested loads, not of the stalled step
    with pytest.raises(ConvergenceError, match="clamped-free load continuation stalled") as info:
        solve_clamped_free(model, (ORIGIN, HORIZONTAL), tip_force=(0.0, 0.0, 1e3), max_iterations=1)
    assert info.value.iterations > 0
    assert info.value.residual > 1.0  # 1 kN against a force scale EI/L^2 = 6e-3 N


# -------------------------------------------------------------------------------------- bad input
def test_solve_refuses_start_rotation_that_is_not_a_rotation() -> None:
    with pytest.raises(ParameterError, match=r"start rotation is not a rotation .*det = 8"):
        solve_clamped_clamped(rubber_band(), (ORIGIN, 2 * HORIZONTAL), (np.array([0.45, 0.0, 0.0]), HORIZONTAL))


def test_solve_refuses_reflection_as_end_rotation() -> None:
    with pytest.raises(ParameterError, match=r"end rotation is not a rotation .*det = -1"):
        solve_clamped_clamped(rubber_band(), (ORIGIN, HORIZONTAL), (np.array([0.45, 0.0, 0.0]), HORIZONTAL @ MIRROR_Y))


def test_solve_refuses_nan_end_position() -> None:
    with pytest.raises(ParameterError, match=r"end position must be finite, got \[0.45 +nan +0.\s*\]"):
        solve_clamped_clamped(rubber_band(), (ORIGIN, HORIZONTAL), (np.array([0.45, np.nan, 0.0]), HORIZONTAL))


def test_solve_refuses_nan_guess() -> None:
    with pytest.raises(ParameterError, match=r"guess must be finite, got \[ *0. +nan"):
        solve_clamped_clamped(
            rubber_band(),
            (ORIGIN, HORIZONTAL),
            (np.array([0.45, 0.0, 0.0]), HORIZONTAL),
            guess=np.array([0.0, np.nan, 0.0, 0.0, 0.0, 0.0]),
        )


def test_solve_refuses_guess_of_wrong_size() -> None:
    with pytest.raises(ParameterError, match=r"guess must be a Gamma0 or the 6 values \(n0, m0\), got shape \(5,\)"):
        solve_clamped_clamped(
            rubber_band(), (ORIGIN, HORIZONTAL), (np.array([0.45, 0.0, 0.0]), HORIZONTAL), guess=np.zeros(5)
        )


def test_solve_refuses_non_positive_tolerance() -> None:
    with pytest.raises(ParameterError, match=r"tol must be a positive finite number, got 0.0"):
        solve_clamped_clamped(rubber_band(), (ORIGIN, HORIZONTAL), (np.array([0.45, 0.0, 0.0]), HORIZONTAL), tol=0.0)


def test_solve_refuses_non_integer_iteration_budget() -> None:
    with pytest.raises(ParameterError, match=r"max_iterations must be a positive integer, got 2.5"):
        solve_clamped_free(rubber_band(), (ORIGIN, HORIZONTAL), max_iterations=2.5)  # type: ignore[arg-type]


def test_solve_refuses_infinite_tip_force() -> None:
    with pytest.raises(ParameterError, match=r"tip_force must be finite, got \[ *0. +inf +0.\]"):
        solve_clamped_free(rubber_band(), (ORIGIN, HORIZONTAL), tip_force=(0.0, np.inf, 0.0))


def test_solve_refuses_nan_tip_moment() -> None:
    with pytest.raises(ParameterError, match=r"tip_moment must be finite, got \[ *0. +0. +nan\]"):
        solve_clamped_free(rubber_band(), (ORIGIN, HORIZONTAL), tip_moment=(0.0, 0.0, np.nan))
