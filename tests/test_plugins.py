"""Plugins: one conformance test over every installed plugin of every group (harlequin's
``all_adapters`` fixture), the registry against faked ``importlib.metadata`` entry points (as pluggy's
tests fake distributions), and a third-party plugin installed from a ``.dist-info`` on PYTHONPATH and
driven through the real ``dloctl`` command.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from dloctl import registry
from dloctl.contracts import (
    GROUPS,
    Estimator,
    EstimatorInput,
    Frame,
    Jacobian,
    JacobianResult,
    Perception,
    PluginContext,
    Pose,
    Robot,
)
from dloctl.control.fd import characteristic_scales
from dloctl.errors import ConfigError, HardwareError, PluginError
from dloctl.loop.task import tangent_frame
from dloctl.rod import Gamma0, RodModel, integrate, solve_clamped_clamped
from dloctl.rod.ivp import plan_points, positions_at
from dloctl.rod.so3 import log_so3

PROTOCOLS = {"perception": Perception, "estimator": Estimator, "jacobian": Jacobian, "robot": Robot}
LENGTH = 0.5
MARKERS = np.array([0.125, 0.25, 0.375])
HORIZONTAL = tangent_frame(np.array([1.0, 0.0, 0.0]))
GRIPPERS = [Pose(np.zeros(3), HORIZONTAL), Pose(np.array([0.4, 0.0, 0.0]), HORIZONTAL)]
DT = 0.01
EPS = np.finfo(float).eps
# An estimate whose model ends miss the measured grippers by more than the loop's default convergence
# tolerance (task.tolerance_mm = 1 mm) would move the arms by that much on its own: the contract's bound.
END_POSE_TOL_M = 1e-3
END_POSE_TOL_RAD = END_POSE_TOL_M / LENGTH  # the same 1 mm at the far end of a rod of length L
# A Jacobian plugin must match central differences of the IVP at least as well as forward differences
# with a sqrt(eps) step do: error ~sqrt(eps) (1.5e-8) x the scaled second derivatives (O(1-10)), 1e-6 bound.
JACOBIAN_RTOL = 1e-6
REF_STEP = EPS ** (1.0 / 3.0)  # reference central differences: error ~eps^(2/3) ~ 4e-11


def all_plugins() -> list[tuple[str, str]]:
    return [(group, name) for group in GROUPS for name in registry.available(group)]


def small_model() -> RodModel:
    return RodModel.rectangular(LENGTH, 0.01, 0.01, 3.2e6, 0.5, 1100.0, n_segments=50)


@pytest.fixture(scope="module")
def sim() -> dict[str, Any]:
    """A simulated context: a 0.5 m rubber band held horizontally 0.4 m apart; ``sim_rod`` provides
    the world that simulated perception reads."""
    model = small_model()
    ctx = PluginContext(model=model, marker_s=MARKERS, arms=2, rng=np.random.default_rng(0),
                        initial_poses=list(GRIPPERS), dt_s=DT)
    world_robot = registry.build("robot", "sim_rod", {}, ctx)
    ctx.world = world_robot.world
    gamma0 = solve_clamped_clamped(model, (GRIPPERS[0].p, GRIPPERS[0].R), (GRIPPERS[1].p, GRIPPERS[1].R)).gamma0
    return {"ctx": ctx, "model": model, "robot": world_robot, "gamma0": gamma0}


def fresh_context(sim: dict[str, Any], seed: int = 1) -> PluginContext:
    """The module's simulated context with its own seeded generator (a plugin under test may draw)."""
    return dataclasses.replace(sim["ctx"], rng=np.random.default_rng(seed))


# ---------------------------------------------------------------------------------------------- conformance
@pytest.fixture(params=all_plugins(), ids=lambda p: f"{p[0]}:{p[1]}")
def plugin(request: pytest.FixtureRequest) -> tuple[str, str]:
    return request.param


def test_every_group_has_a_builtin_plugin() -> None:
    groups = {g for g, _ in all_plugins()}
    assert groups == set(GROUPS)


DRIVES_REAL_ARMS = {("robot", "franka")}


def test_plugin_conforms_to_its_group_contract(plugin: tuple[str, str], sim: dict[str, Any]) -> None:
    group, name = plugin
    cls = registry.load_class(group, name)
    assert dataclasses.is_dataclass(cls.Config) and isinstance(cls.Config, type)
    ctx = fresh_context(sim)
    obj = registry.build(group, name, {}, ctx)  # default params, simulated context
    assert isinstance(obj, PROTOCOLS[group])
    assert isinstance(obj, cls)
    if (group, name) in DRIVES_REAL_ARMS:
        # nothing to drive without its robot: construction and the contract only here; its motions are
        # checked through the real libfranka against franky-sim (tests/test_franka_sim.py)
        with pytest.raises(HardwareError, match="not connected"):
            obj.grippers()
        return
    CHECKS[group](obj, ctx, sim)


def check_perception(cam: Any, ctx: PluginContext, sim: dict[str, Any]) -> None:
    frame = cam.read(0.0)
    assert isinstance(frame, Frame)
    assert frame.markers.shape == (MARKERS.size, 3) and frame.markers.dtype == float
    assert isinstance(frame.seq, int) and np.isfinite(frame.stamp_s)
    cam.close()


def check_estimator(est: Any, ctx: PluginContext, sim: dict[str, Any]) -> None:
    markers = sim["robot"].world.markers()
    data = EstimatorInput(Frame(0.0, markers, 1), np.zeros(3 * MARKERS.size), [Pose(g.p, g.R) for g in GRIPPERS])
    gamma0 = est.initialize(data)
    assert isinstance(gamma0, Gamma0)
    # an estimator that adapts the model (fit's stiffness scale) exposes it as ``model``; the loop
    # integrates Γ̂0 with that model, and so does this check
    shape = integrate(getattr(est, "model", None) or sim["model"], gamma0)
    # the model's ends at Γ̂0 are the measured grippers (s = 0 and s = L)
    for k, g in ((0, GRIPPERS[0]), (-1, GRIPPERS[1])):
        assert np.linalg.norm(shape.p[k] - g.p) < END_POSE_TOL_M
        assert np.linalg.norm(log_so3(shape.R[k] @ g.R.T)) < END_POSE_TOL_RAD
    jac = registry.build("jacobian", "fd", {}, ctx).compute(sim["model"], gamma0, plan_points(sim["model"], MARKERS))
    nxt = est.update(dataclasses.replace(data, previous=gamma0, jacobian=jac))
    assert isinstance(nxt, Gamma0)
    assert all(np.all(np.isfinite(a)) for a in (nxt.p0, nxt.R0, nxt.n0, nxt.m0))


def reference_jacobian(model: RodModel, gamma0: Gamma0, s: np.ndarray) -> np.ndarray:
    """(3k, 12) central differences of positions_at with steps REF_STEP x the characteristic scales."""
    plan = plan_points(model, s)
    scale = characteristic_scales(model.length, model.characteristic_bending)
    J = np.empty((3 * s.size, 12))
    for j in range(12):
        d = np.zeros(12)
        d[j] = REF_STEP * scale[j]
        J[:, j] = (positions_at(model, gamma0.perturbed(d), plan)[0]
                   - positions_at(model, gamma0.perturbed(-d), plan)[0]).reshape(-1) / (2 * d[j])
    return J


def check_jacobian(jac: Any, ctx: PluginContext, sim: dict[str, Any]) -> None:
    model, gamma0 = sim["model"], sim["gamma0"]
    plan = plan_points(model, MARKERS)
    res = jac.compute(model, gamma0, plan)
    assert isinstance(res, JacobianResult)
    assert res.J.shape == (3 * MARKERS.size, 12)
    assert res.scale.shape == (12,) and np.all(res.scale > 0)
    assert res.mask.shape == (12,) and res.mask.dtype == bool and res.mask.any()
    assert res.J_end is None or res.J_end.shape == (6, 12)
    assert np.all(res.J[:, ~res.mask] == 0.0)
    ref = reference_jacobian(model, gamma0, MARKERS)
    free = res.mask
    J = res.model_J  # the model's own Jacobian (J_model where J carries another map: a learned correction, the oracle's)
    err = np.linalg.norm((J - ref)[:, free] * res.scale[free]) / np.linalg.norm(ref[:, free] * res.scale[free])
    assert err < JACOBIAN_RTOL
    pts, pe, _ = positions_at(model, gamma0, plan)
    # the model at Γ0: the same IVP on the same grid, round-off of 50 steps ~ 50 eps L
    np.testing.assert_allclose(res.points, pts, rtol=0, atol=50 * EPS * LENGTH)
    np.testing.assert_allclose(res.end_pose.p, pe, rtol=0, atol=50 * EPS * LENGTH)


def check_robot(robot: Any, ctx: PluginContext, sim: dict[str, Any]) -> None:
    before = robot.grippers()
    assert len(before) == ctx.arms and all(isinstance(g, Pose) for g in before)
    v = 0.05  # m/s up, every arm: a rigid translation of the held object
    for _ in range(3):
        robot.command(np.tile([0.0, 0.0, v, 0.0, 0.0, 0.0], (ctx.arms, 1)), DT)
    after = robot.grippers()
    for b, a in zip(before, after, strict=True):
        d = a.p - b.p
        # moved up, only up: lateral drift within a float32 driver round-trip (~1e-7, sim: exactly 0)
        assert d[2] > 0 and np.linalg.norm(d[:2]) <= 1e-6 * np.linalg.norm(d)
        assert d[2] <= 3 * v * DT * (1 + 1e-6)  # never faster than commanded (same float32 allowance)
    w = robot.wrenches()
    assert w is None or w.shape == (ctx.arms, 6)
    robot.hold()
    robot.stop()
    robot.close()


CHECKS = {"perception": check_perception, "estimator": check_estimator, "jacobian": check_jacobian,
          "robot": check_robot}


def test_builtin_plugins_are_registered_by_the_dloctl_distribution() -> None:
    # built-ins register exactly like a third party: through entry points of the dloctl distribution
    for group, name in all_plugins():
        info = registry.available(group)[name]
        if info.value.startswith(("dloctl.", "dloctl_plugins.")):
            assert info.distribution == "dloctl" and info.group == group


def test_listing_plugins_imports_none_of_them() -> None:
    code = textwrap.dedent("""
        import contextlib, io, json, sys
        from dloctl.contracts import GROUPS
        from dloctl.registry import available
        from dloctl.cli import main
        with contextlib.redirect_stdout(io.StringIO()):
            assert main(["plugins"]) == 0
        values = [info.value for g in GROUPS for info in available(g).values()]
        modules = sorted({v.partition(":")[0] for v in values})
        print(json.dumps({"n": len(values), "imported": [m for m in modules if m in sys.modules],
                          "plugin_pkgs": [m for m in sys.modules if m.startswith("dloctl_plugins")],
                          "textual": "textual" in sys.modules}))
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["n"] == len(all_plugins())
    assert out["imported"] == [] and out["plugin_pkgs"] == [] and out["textual"] is False


# ---------------------------------------------------------------------------------------------- registry
TOY_MODULE = '''
from dataclasses import dataclass, field


@dataclass
class ToyConfig:
    gain: float = 1.0
    label: str = "toy"
    axes: list = field(default_factory=list)


class ToyRobot:
    Config = ToyConfig

    def __init__(self, config, context):
        if config.gain < 0:
            raise ValueError(f"gain must be >= 0, got {config.gain}")
        self.config = config
        self.context = context

    def open(self): pass
    def grippers(self): return []
    def command(self, twists, dt_s): pass
    def hold(self): pass
    def stop(self): pass
    def wrenches(self): return None
    def close(self): pass


class HalfRobot:
    """A robot written without reading the contract: no stop, no wrenches, no open."""

    Config = ToyConfig

    def __init__(self, config, context):
        pass

    def grippers(self): return []
    def command(self, twists, dt_s): pass
    def hold(self): pass
    def close(self): pass


class NoConfig:
    def __init__(self, config, context):
        pass


class PlainConfig:
    class Config:
        gain = 1.0

    def __init__(self, config, context):
        pass
'''


@dataclass(frozen=True)
class FakeDist:
    name: str
    version: str


@dataclass(frozen=True)
class FakeEntryPoint:
    """What the registry uses of an ``importlib.metadata.EntryPoint``: name, value, group, dist, load()."""

    name: str
    value: str
    group: str
    dist: FakeDist | None = FakeDist("acme-tools", "1.2")

    def load(self) -> Any:
        return metadata.EntryPoint(self.name, self.value, self.group).load()


@pytest.fixture(scope="module")
def toy_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("toy_plugins")
    (d / "toy_plugins_mod.py").write_text(TOY_MODULE, encoding="utf-8")
    (d / "broken_plugin_mod.py").write_text('raise ImportError("the acme SDK is not installed")\n', encoding="utf-8")
    return d


@dataclass
class FakeEntryPoints:
    eps: list[FakeEntryPoint]
    queried: list[str]  # entry-point groups asked for, in order


@pytest.fixture
def fake(monkeypatch: pytest.MonkeyPatch, toy_dir: Path) -> FakeEntryPoints:
    """Replace the installed entry points by ``fake.eps`` (tests append to it)."""
    state = FakeEntryPoints([], [])

    def entry_points(*, group: str) -> list[FakeEntryPoint]:
        state.queried.append(group)
        return [ep for ep in state.eps if ep.group == group]

    monkeypatch.setattr(metadata, "entry_points", entry_points)
    monkeypatch.syspath_prepend(str(toy_dir))
    return state


def robot_ep(name: str, value: str, dist: FakeDist | None = FakeDist("acme-tools", "1.2")) -> FakeEntryPoint:
    return FakeEntryPoint(name, value, "dloctl.robot", dist)


def a_context() -> PluginContext:
    return PluginContext(model=small_model(), marker_s=MARKERS, arms=2, rng=np.random.default_rng(0))


def test_available_reads_metadata_only(fake: FakeEntryPoints) -> None:
    fake.eps += [robot_ep("zeta", "toy_plugins_mod:ToyRobot"), robot_ep("alpha", "never_imported_mod:Robot", None),
                 FakeEntryPoint("cam", "never_imported_cam:Cam", "dloctl.perception")]
    infos = registry.available("robot")
    assert list(infos) == ["alpha", "zeta"]  # sorted by name
    assert infos["zeta"] == registry.PluginInfo("robot", "zeta", "toy_plugins_mod:ToyRobot", "acme-tools", "1.2")
    assert (infos["alpha"].distribution, infos["alpha"].version) == ("?", "?")  # no distribution metadata
    assert list(registry.available("perception")) == ["cam"]
    assert "never_imported_mod" not in sys.modules and "never_imported_cam" not in sys.modules
    assert fake.queried == ["dloctl.robot", "dloctl.perception"]  # one entry-point group per group


def test_unknown_group_is_refused_listing_the_groups() -> None:
    valid = "perception, estimator, jacobian, robot"
    with pytest.raises(PluginError, match=f"unknown plugin group 'sensor'; valid groups: {valid}"):
        registry.available("sensor")


def test_unknown_name_lists_the_installed_plugins(fake: FakeEntryPoints) -> None:
    fake.eps += [robot_ep("zeta", "toy_plugins_mod:ToyRobot"), robot_ep("alpha", "toy_plugins_mod:ToyRobot")]
    with pytest.raises(PluginError, match=r"^no robot plugin named 'acme'; installed: alpha, zeta$"):
        registry.load_class("robot", "acme")


def test_unknown_name_when_none_is_installed(fake: FakeEntryPoints) -> None:
    with pytest.raises(PluginError, match=r"^no jacobian plugin named 'fd'; installed: none installed$"):
        registry.build("jacobian", "fd", {}, a_context())


@pytest.mark.parametrize(("value", "reason"), [
    ("broken_plugin_mod:Robot", "the acme SDK is not installed"),
    ("no_such_module_xyz:Robot", "No module named 'no_such_module_xyz'"),
    ("toy_plugins_mod:Missing", "has no attribute 'Missing'"),
])
def test_a_plugin_whose_import_fails_is_a_plugin_error_with_the_reason(
    fake: FakeEntryPoints, value: str, reason: str
) -> None:
    fake.eps.append(robot_ep("broken", value))
    pattern = rf"robot plugin 'broken' \({re.escape(value)}\) failed to import: .*{reason}"
    with pytest.raises(PluginError, match=pattern):
        registry.load_class("robot", "broken")


@pytest.mark.parametrize("cls", ["NoConfig", "PlainConfig"])
def test_a_plugin_without_a_config_dataclass_is_refused(fake: FakeEntryPoints, cls: str) -> None:
    fake.eps.append(robot_ep("odd", f"toy_plugins_mod:{cls}"))
    with pytest.raises(PluginError, match=rf"robot plugin 'odd' \(toy_plugins_mod:{cls}\) has no Config dataclass"):
        registry.load_class("robot", "odd")


def test_build_validates_params_into_the_config_dataclass(fake: FakeEntryPoints) -> None:
    fake.eps.append(robot_ep("toy", "toy_plugins_mod:ToyRobot"))
    ctx = a_context()
    obj = registry.build("robot", "toy", {"gain": 2, "axes": ["x"]}, ctx)
    assert type(obj.config).__name__ == "ToyConfig"
    assert obj.config.gain == 2.0 and isinstance(obj.config.gain, float)  # int converted to the field's type
    assert obj.config.axes == ["x"] and obj.config.label == "toy" and obj.context is ctx
    assert registry.build("robot", "toy", None, ctx).config.gain == 1.0  # no params: the defaults


def test_build_verifies_the_plugin_against_its_group_protocol(fake: FakeEntryPoints) -> None:
    fake.eps.append(robot_ep("half", "toy_plugins_mod:HalfRobot"))
    with pytest.raises(PluginError, match=r"robot plugin 'half' \(toy_plugins_mod.HalfRobot\) does not satisfy "
                                          r"dloctl.contracts.Robot: missing open, stop, wrenches$"):
        registry.build("robot", "half", {}, a_context())


@pytest.mark.parametrize(("params", "match"), [
    ({"gian": 2.0},
     r"^robot plugin 'toy': bad parameter 'gian': Key 'gian' not in 'ToyConfig' \(valid keys: gain, label, axes\)$"),
    ({"gain": "high"},
     r"^robot plugin 'toy': bad parameter 'gain': Value 'high' of type 'str' could not be converted to Float"),
    ({"axes": "x"}, r"^robot plugin 'toy': bad parameter 'axes'"),
    ([1, 2], r"^robot.params for plugin 'toy' must be a mapping, got \[1, 2\]$"),
    ({"gain": -1.0}, r"^robot plugin 'toy': gain must be >= 0, got -1\.0$"),  # the plugin's own ValueError
])
def test_bad_params_are_config_errors_naming_group_plugin_and_key(
    fake: FakeEntryPoints, params: Any, match: str
) -> None:
    fake.eps.append(robot_ep("toy", "toy_plugins_mod:ToyRobot"))
    with pytest.raises(ConfigError, match=match):
        registry.build("robot", "toy", params, a_context())


@pytest.mark.parametrize(("group", "name", "params", "key"), [
    ("robot", "sim_rod", {"bending_factr": 2.0}, "bending_factr"),
    ("perception", "sim", {"noise_std_m": "loud"}, "noise_std_m"),
    ("jacobian", "fd", {"scheme": ["forward"]}, "scheme"),
    ("estimator", "fit", {"max_steps": 1.5}, "max_steps"),
])
def test_installed_plugins_refuse_bad_params_before_building(group: str, name: str, params: dict, key: str) -> None:
    cls = registry.load_class(group, name)
    with pytest.raises(ConfigError, match=rf"^{group} plugin '{name}': bad parameter '{key}'"):
        registry.validate_params(group, name, cls, params)


# ---------------------------------------------------------------------------------------------- third party
ACME_MODULE = '''
"""A third-party robot plugin: the simulated object, with an extra stiffness factor of its own."""

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

from dloctl_plugins.robots.sim_rod import SimRodConfig, SimRodRobot


@dataclass
class AcmeConfig(SimRodConfig):
    stiffness_boost: float = 1.0  # extra factor on the true object's bending stiffness


class AcmeRobot(SimRodRobot):
    Config = AcmeConfig

    def __init__(self, config, context):
        boosted = dataclasses.replace(config, bending_factor=config.bending_factor * config.stiffness_boost)
        super().__init__(boosted, context)
        Path("acme_report.json").write_text(json.dumps({
            "stiffness_boost": config.stiffness_boost,
            "model_bending": context.model.bending_stiffness.tolist(),
            "true_bending": self.world.model.bending_stiffness.tolist(),
        }))
'''


@pytest.fixture(scope="module")
def acme(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A third-party distribution ``acme-robot`` on PYTHONPATH: a module and its .dist-info."""
    site = tmp_path_factory.mktemp("acme_site")
    (site / "acme_robot.py").write_text(ACME_MODULE, encoding="utf-8")
    info = site / "acme_robot-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-robot\nVersion: 0.1\n", encoding="utf-8")
    (info / "entry_points.txt").write_text("[dloctl.robot]\nacme = acme_robot:AcmeRobot\n", encoding="utf-8")
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), *filter(None, [env.get("PYTHONPATH")])])
    exe = Path(sys.executable).with_name("dloctl")
    assert exe.exists(), f"the dloctl console script is not installed next to {sys.executable}"
    return {"site": site, "env": env, "exe": str(exe)}


def test_third_party_plugin_is_listed_with_its_distribution(acme: dict[str, Any], tmp_path: Path) -> None:
    res = subprocess.run([acme["exe"], "plugins"], cwd=tmp_path, env=acme["env"], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    robot_lines = lines[lines.index("dloctl.robot") + 1:]
    listed = r"\s+acme\s+acme_robot:AcmeRobot\s+\[acme-robot 0\.1\]"
    assert any(re.fullmatch(listed, ln) for ln in robot_lines), res.stdout
    assert any(re.match(r"\s+sim_rod\s", ln) for ln in robot_lines)  # the built-in is still there
    assert not (tmp_path / "acme_report.json").exists()  # listing did not import (hence not build) it


def test_third_party_plugin_runs_a_trial_from_the_cli(acme: dict[str, Any], tmp_path: Path) -> None:
    boost = 1.5
    args = [acme["exe"], "run", "robot=acme", f"robot.params.stiffness_boost={boost}", "object=rubber_band",
            "task=biarm", "seed=1", "ui=none", "task.timeout_s=15"]
    res = subprocess.run(args, cwd=tmp_path, env=acme["env"], capture_output=True, text=True, timeout=300)
    assert res.returncode in (0, 3), res.stderr[-2000:]
    summaries = list((tmp_path / "runs").rglob("summary.json"))
    assert len(summaries) == 1
    summary = json.loads(summaries[0].read_text())
    assert (res.returncode == 0) == (summary["status"] == "converged"), summary
    assert summary["status"] in ("converged", "not_converged", "safety_stop"), summary
    config = yaml.safe_load((summaries[0].parent / "config.yaml").read_text())
    assert config["robot"]["name"] == "acme" and config["robot"]["params"]["stiffness_boost"] == boost
    # the parameter reached the plugin: the true object is bending_factor (2) x boost stiffer
    report = json.loads((tmp_path / "acme_report.json").read_text())
    ratio = np.array(report["true_bending"])[:, :2] / np.array(report["model_bending"])[:, :2]
    np.testing.assert_allclose(ratio, 2.0 * boost, rtol=4 * EPS)  # two products of exact factors


def test_third_party_plugin_misspelt_param_fails_before_anything_moves(acme: dict[str, Any], tmp_path: Path) -> None:
    args = [acme["exe"], "run", "robot=acme", "robot.params.stiffnes_boost=1.5", "object=rubber_band", "ui=none"]
    res = subprocess.run(args, cwd=tmp_path, env=acme["env"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    errors = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(errors) == 1
    assert errors[0].startswith("dloctl: error: robot plugin 'acme': bad parameter 'stiffnes_boost'")
    assert "stiffness_boost" in errors[0]  # the valid keys are listed, the plugin's own included
    assert not (tmp_path / "acme_report.json").exists()  # refused before the plugin was built


def test_the_registry_scans_the_installed_plugins_again_when_an_installation_changes(tmp_path: Path,
                                                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """The entry-point scan is kept per process (it costs ~0.1 s and a trial looks plugins up a dozen
    times) but not past a change: a distribution installed into a folder on sys.path after the first
    lookup is listed and loadable at the next one, and gone once removed."""
    import shutil
    import time

    site = tmp_path / "site"
    site.mkdir()
    monkeypatch.syspath_prepend(str(site))
    before = registry.available("robot")
    assert "late" not in before and registry.available("robot") == before
    time.sleep(0.01)  # a new directory entry: the folder's modification time moves on
    (site / "late_robot.py").write_text(ACME_MODULE.replace("AcmeRobot", "LateRobot"), encoding="utf-8")
    info = site / "late_robot-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: late-robot\nVersion: 0.1\n", encoding="utf-8")
    (info / "entry_points.txt").write_text("[dloctl.robot]\nlate = late_robot:LateRobot\n", encoding="utf-8")
    after = registry.available("robot")
    assert after["late"].distribution == "late-robot" and set(after) == {*before, "late"}
    assert registry.load_class("robot", "late").__name__ == "LateRobot"
    time.sleep(0.01)
    shutil.rmtree(info)
    assert registry.available("robot") == before
