"""The ``analytic`` Jacobian plugin: exact sensitivities of the discrete IVP.

Reference: central differences of :func:`dloctl.rod.ivp.positions_at` (the discrete IVP itself),
Richardson-extrapolated with δ = 1e-4 of the characteristic scales. Its own error is round-off
(~ε/δ times the IVP's conditioning, ~1e-9) and, for the strongly bent strip, O(δ^4) truncation (~1e-8);
measured agreement is 2e-10..1.3e-8, so the issue's bound of 1e-6 leaves a margin of ~100. Dropping
the dexp^-1 double-commutator term from the tangent shows up at 3e-7..2e-2 (caught on all but the
stiff steel case), a frame mix-up in δd at order 1.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from dloctl import registry
from dloctl.contracts import JacobianResult, PluginContext
from dloctl.control.analytic import AnalyticConfig, AnalyticJacobian
from dloctl.control.fd import characteristic_scales
from dloctl.control.jacobians import FDConfig, FDJacobian
from dloctl.errors import ConfigError
from dloctl.rod import Gamma0, RodModel
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import exp_so3, log_so3

REL_TOL = 1e-6  # the acceptance bound on the per-column relative error (see module docstring)
FD_REL_STEP = 1e-4  # reference step, a fraction of the characteristic scales (L, 1 rad, EI/L^2, EI/L)


def _gravity_band() -> RodModel:
    # rubber band (docs/physics.md), square section: isotropic bending, heavy relative to its stiffness
    return RodModel.rectangular(0.5, 0.01, 0.01, 3.2e6, 0.5, 1100.0)


def _anisotropic() -> RodModel:
    # flat strip (EIx / EIy = 0.16) with a rest curvature and a distributed moment, odd segment count
    strip = RodModel.rectangular(0.6, 0.012, 0.0048, 5e6, 0.45, 1200.0, n_segments=37)
    return strip.with_options(rest_curvature=[1.5, -0.8, 0.4], distributed_moment=np.array([0.0, 0.002, -0.001]))


def _heterogeneous() -> RodModel:
    # three pieces of different section, stiffness and density (a sheathed cable with a stiff sleeve),
    # gravity off the axes
    soft = RodModel.circular(0.25, 0.003, 2e7, 0.4, 1300.0)
    sleeve = RodModel.rectangular(0.1, 0.008, 0.005, 1e8, 0.35, 2000.0)
    tail = RodModel.circular(0.3, 0.002, 5e7, shear_modulus=1.5e7, density=900.0)
    return RodModel.concatenate([soft, sleeve, tail], n_segments=53).with_options(gravity=[1.5, -2.0, -9.5])


def _steel() -> RodModel:
    return RodModel.circular(0.8, 0.002, 5e9, 0.303, 6240.0)


MODELS = {"gravity": _gravity_band, "anisotropic": _anisotropic, "heterogeneous": _heterogeneous, "steel": _steel}


def _gamma(model: RodModel, seed: int) -> Gamma0:
    """A Γ0 giving a large 3D deflection: wrench components of a few EI/L^2, EI/L."""
    rng = np.random.default_rng(seed)
    L, ei = model.length, model.characteristic_bending
    return Gamma0(
        rng.normal(0.0, 0.1, 3),
        exp_so3(rng.normal(0.0, 1.0, 3)),
        rng.normal(0.0, 3.0, 3) * ei / L**2,
        rng.normal(0.0, 3.0, 3) * ei / L,
    )


def _arclengths(model: RodModel) -> np.ndarray:
    """Control points inside steps, on a node, at both ends, deliberately not sorted."""
    L = model.length
    s = model.grid.s
    return np.array([0.61 * L, s[7], 0.123 * L, L, 0.0, 0.377 * L + 1e-4])


def _central(model: RodModel, g: Gamma0, plan, step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference J (3k, 12) and J_end (6, 12) of positions_at (world-frame rotations)."""
    k = plan.idx.shape[0]
    J, Je = np.empty((3 * k, 12)), np.empty((6, 12))
    for c in range(12):
        d = np.zeros(12)
        d[c] = step[c]
        pa, ea, Ra = positions_at(model, g.perturbed(d), plan)
        pb, eb, Rb = positions_at(model, g.perturbed(-d), plan)
        J[:, c] = (pa - pb).reshape(-1) / (2 * step[c])
        Je[:3, c] = (ea - eb) / (2 * step[c])
        Je[3:, c] = log_so3(Ra @ Rb.T) / (2 * step[c])
    return J, Je


def _reference(model: RodModel, g: Gamma0, plan) -> tuple[np.ndarray, np.ndarray]:
    step = characteristic_scales(model.length, model.characteristic_bending) * FD_REL_STEP
    J1, Je1 = _central(model, g, plan, step)
    J2, Je2 = _central(model, g, plan, step / 2)
    return (4 * J2 - J1) / 3, (4 * Je2 - Je1) / 3  # Richardson: cancels the δ^2 term


def _column_errors(A: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return np.abs(A - ref).max(axis=0) / np.abs(ref).max(axis=0)


def _bend_angle(model: RodModel, g: Gamma0) -> float:
    _, _, RL = positions_at(model, g, plan_points(model, np.array([model.length])))
    return float(np.arccos(np.clip(g.R0[:, 2] @ RL[:, 2], -1.0, 1.0)))


@pytest.mark.parametrize("name", sorted(MODELS))
@pytest.mark.parametrize("seed", [0, 1])
def test_matches_central_differences_on_bent_rods(name: str, seed: int) -> None:
    model = MODELS[name]()
    g = _gamma(model, seed)
    assert _bend_angle(model, g) > 0.5, "the case must be strongly bent to test the nonlinear terms"
    plan = plan_points(model, _arclengths(model))
    res = AnalyticJacobian(AnalyticConfig()).compute(model, g, plan)
    J_ref, Je_ref = _reference(model, g, plan)
    # the s = 0 point does not move with θ0, n0, m0: compare it absolutely, every other column relatively
    assert np.abs(res.J[12:15, 3:]).max() == 0.0
    err = _column_errors(np.delete(res.J, np.s_[12:15], axis=0), np.delete(J_ref, np.s_[12:15], axis=0))
    assert err.max() <= REL_TOL, f"J column errors {err}"
    assert res.J_end is not None
    # the end rotation does not depend on p0: those entries are exactly zero in both
    assert np.abs(res.J_end[3:, :3]).max() == 0.0 and np.abs(Je_ref[3:, :3]).max() < 1e-9
    err_end = np.concatenate(
        [_column_errors(res.J_end[:, 3:], Je_ref[:, 3:]), _column_errors(res.J_end[:3, :3], Je_ref[:3, :3])]
    )
    assert err_end.max() <= REL_TOL, f"J_end column errors {err_end}"


def test_points_and_end_pose_are_those_of_positions_at() -> None:
    model = _heterogeneous()
    g = _gamma(model, 3)
    plan = plan_points(model, _arclengths(model))
    res = AnalyticJacobian(AnalyticConfig()).compute(model, g, plan)
    pts, pe, Re = positions_at(model, g, plan)
    # same arithmetic as the IVP kernel, in the plan's (unsorted) order: bit-identical
    np.testing.assert_array_equal(res.points, pts)
    np.testing.assert_array_equal(res.end_pose.p, pe)
    np.testing.assert_array_equal(res.end_pose.R, Re)


def test_p0_columns_are_the_identity() -> None:
    model = _gravity_band()
    res = AnalyticJacobian(AnalyticConfig()).compute(model, _gamma(model, 0), plan_points(model, np.array([0.1, 0.4])))
    np.testing.assert_array_equal(res.J[:, :3], np.vstack([np.eye(3)] * 2))
    assert res.J_end is not None
    np.testing.assert_array_equal(res.J_end[:, :3], np.vstack([np.eye(3), np.zeros((3, 3))]))


def test_contract_and_scales() -> None:
    model = _steel()
    plan = plan_points(model, np.array([0.16, 0.32, 0.48, 0.64]))
    res = AnalyticJacobian(AnalyticConfig()).compute(model, _gamma(model, 2), plan)
    assert isinstance(res, JacobianResult)
    assert res.J.shape == (12, 12) and res.J_end is not None and res.J_end.shape == (6, 12)
    assert res.points.shape == (4, 3) and res.end_pose.p.shape == (3,) and res.end_pose.R.shape == (3, 3)
    np.testing.assert_array_equal(res.scale, characteristic_scales(model.length, model.characteristic_bending))
    assert res.mask.dtype == bool and res.mask.all()


def test_agrees_with_the_fd_plugin() -> None:
    # fd central differences (step eps^(1/3)) carry ~1e-9..1e-7 relative truncation error on this case
    model = _gravity_band()
    g = _gamma(model, 1)
    plan = plan_points(model, np.array([0.125, 0.25, 0.375]))
    a = AnalyticJacobian(AnalyticConfig()).compute(model, g, plan)
    f = FDJacobian(FDConfig(scheme="central")).compute(model, g, plan)
    assert _column_errors(a.J, f.J).max() < 1e-6
    assert a.J_end is not None and f.J_end is not None
    assert _column_errors(a.J_end[:, 3:], f.J_end[:, 3:]).max() < 1e-6


# ---------------------------------------------------------------------------------------------- masks
def _ctx(model: RodModel, arms: int) -> PluginContext:
    return PluginContext(model=model, marker_s=np.array([0.2, 0.4]), arms=arms, rng=np.random.default_rng(0))


@pytest.mark.parametrize(
    ("fixed", "arms"), [([], 2), (["p0", "R0"], 2), (["R0.z"], 2), (["n0", "m0.x"], 2), ([], 1), (["m0"], 1)]
)
def test_mask_zeroes_fixed_columns_and_keeps_the_others(fixed: list[str], arms: int) -> None:
    model = _anisotropic()
    g = _gamma(model, 4)
    plan = plan_points(model, np.array([0.2, 0.4]))
    free = AnalyticJacobian(AnalyticConfig()).compute(model, g, plan)
    plugin = AnalyticJacobian(AnalyticConfig(fixed=fixed), _ctx(model, arms))
    # same semantics as fd, which the loop and the estimators already rely on
    np.testing.assert_array_equal(plugin.mask, FDJacobian(FDConfig(fixed=fixed), _ctx(model, arms)).mask)
    res = plugin.compute(model, g, plan)
    np.testing.assert_array_equal(res.mask, plugin.mask)
    assert res.J_end is not None and free.J_end is not None
    assert not res.J[:, ~res.mask].any() and not res.J_end[:, ~res.mask].any()
    # each direction is propagated on its own: the free columns do not depend on which others are fixed
    # (equal to round-off: the lanes a column lands in may change the order of fused operations)
    np.testing.assert_allclose(res.J[:, res.mask], free.J[:, res.mask], rtol=1e-13, atol=1e-16)
    np.testing.assert_allclose(res.J_end[:, res.mask], free.J_end[:, res.mask], rtol=1e-13, atol=1e-16)


def test_single_arm_fixes_the_clamped_end() -> None:
    plugin = AnalyticJacobian(AnalyticConfig(), _ctx(_gravity_band(), 1))
    assert not plugin.mask[:6].any() and plugin.mask[6:].all()


def test_bad_mask_entry_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"jacobian mask entry 'q0' is not a Γ0 component"):
        AnalyticJacobian(AnalyticConfig(fixed=["q0"]))


def test_all_fixed_gives_zero_jacobian() -> None:
    model = _gravity_band()
    res = AnalyticJacobian(AnalyticConfig(fixed=["p0", "R0", "n0", "m0"])).compute(
        model, _gamma(model, 0), plan_points(model, np.array([0.3]))
    )
    assert res.J_end is not None
    assert not res.J.any() and not res.J_end.any()


# ---------------------------------------------------------------------------------------------- plugin
def test_registered_and_built_through_the_registry() -> None:
    assert registry.load_class("jacobian", "analytic") is AnalyticJacobian
    model = _gravity_band()
    plugin = registry.build("jacobian", "analytic", {"fixed": ["R0.z"]}, _ctx(model, 2))
    assert isinstance(plugin, AnalyticJacobian) and not plugin.mask[5]
    with pytest.raises(ConfigError, match=r"jacobian plugin 'analytic': bad parameter 'scheme'"):
        registry.build("jacobian", "analytic", {"scheme": "central"}, _ctx(model, 2))


@pytest.mark.slow
def test_plugs_into_a_run(tmp_path: Path) -> None:
    # the installed console script of this interpreter's environment, as a user would run it
    script = shutil.which("dloctl", path=str(Path(sys.executable).parent))
    assert script is not None, "the dloctl console script is not installed next to the interpreter"
    cmd = [
        script, "run", "object=rubber_band", "task=biarm", "jacobian=analytic", "seed=1", "ui=none",
        "task.timeout_s=10", f"hydra.run.dir={tmp_path}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / "summary.json").exists()
