"""The conformance suite (dloctl.conformance) passes on every installed built-in plugin, for both
tasks, and reports a plugin that breaks its contract one problem per line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dloctl import conformance, registry
from dloctl.contracts import GROUPS

BUILTINS = [(g, n) for g in GROUPS for n, info in registry.available(g).items() if info.distribution == "dloctl"]
# Plugins whose open() reaches a device or a recording their defaults do not name: checked here up to
# open(); with open() against the real protocol in their own tests (test_franka_sim.py, test_optitrack_perception.py,
# test_bag_replay.py).
NEEDS_A_DEVICE = {("robot", "franka"), ("perception", "optitrack"), ("perception", "replay"), ("robot", "replay")}
# Plugins whose defaults describe the bi-arm cell: the single-arm check gives them its own (one arm, holding s = L)
SINGLE_ARM_PARAMS: dict[tuple[str, str], dict[str, Any]] = {("robot", "franka"): {"arms": [{"host": "172.16.0.3", "holds": "sL"}]}}


@pytest.mark.parametrize(("group", "name"), BUILTINS, ids=[f"{g}={n}" for g, n in BUILTINS])
@pytest.mark.parametrize("arms", [2, 1])
def test_every_builtin_plugin_is_conformant(group: str, name: str, arms: int) -> None:
    params = SINGLE_ARM_PARAMS.get((group, name)) if arms == 1 else None
    assert conformance.check_plugin(group, name, params, arms=arms, open_device=(group, name) not in NEEDS_A_DEVICE) == []


class Camera:
    """A device perception plugin: connects in open(), which has no camera to reach here."""

    from dloctl_plugins.perception.sim import SimPerceptionConfig as Config

    def __init__(self, config: Any, context: Any) -> None:
        self.opened = False

    def open(self) -> None:
        raise OSError("no camera at 10.0.0.5")

    def read(self, now_s: float) -> Any:
        raise AssertionError("not reached")

    def close(self) -> None:
        pass


def test_a_device_plugin_is_not_opened_unless_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    real = registry.load_class
    monkeypatch.setattr(registry, "load_class", lambda group, name: Camera if group == "perception" else real(group, name))
    assert conformance.check_plugin("perception", "camera") == []
    problems = conformance.check_plugin("perception", "camera", open_device=True)
    assert problems == ["open(): OSError: no camera at 10.0.0.5"]


class NoisyJacobian:
    """Breaks two promises: masked columns are not zero, and construction opens a socket."""

    from dloctl.control.analytic import AnalyticConfig as Config

    def __init__(self, config: Any, context: Any) -> None:
        import socket

        self.mask = np.ones(12, dtype=bool)
        self.mask[0] = False
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))

    def compute(self, model: Any, gamma0: Any, plan: Any) -> Any:
        raise AssertionError("not reached")


def test_a_plugin_that_breaks_the_contract_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(registry, "load_class", lambda group, name: NoisyJacobian)
    problems = conformance.check_plugin("jacobian", "noisy")
    assert len(problems) == 1 and problems[0].startswith("construction from Config without I/O: OSError: dloctl conformance: network I/O")


def test_a_jacobian_with_nonzero_masked_columns_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    from dloctl.control.analytic import AnalyticJacobian

    class Leaky(AnalyticJacobian):
        def compute(self, model: Any, gamma0: Any, plan: Any) -> Any:
            res = super().compute(model, gamma0, plan)
            res.J[:, 0] = 1.0  # a masked column moving
            return res

        def __init__(self, config: Any, context: Any = None) -> None:
            super().__init__(config, context)
            self.mask[0] = False

    monkeypatch.setattr(registry, "load_class", lambda group, name: Leaky)
    # its inherited compute_with (a SensitivityJacobian's) does not leak: the two disagree
    assert conformance.check_plugin("jacobian", "leaky") == ["masked columns of J are not zero",
                                                             "compute_with() gives another Jacobian than compute() at the same Γ0"]


def test_a_sensitivity_jacobian_whose_columns_are_not_the_sensitivities_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    """compute_with is checked on directions whose sensitivities need no model derivative: one starting
    along a free wrench component must give J's column of it; a plugin that returns other columns is
    reported, the analytic Jacobian (above, with every built-in, also with n0 fixed) is not."""
    import dataclasses

    from dloctl.contracts import ParameterColumns
    from dloctl.control.analytic import AnalyticJacobian

    class Swapped(AnalyticJacobian):
        def compute_with(self, model: Any, gamma0: Any, plan: Any, directions: Any, shape: Any = None) -> Any:
            res = super().compute_with(model, gamma0, plan, directions, shape)
            p = res.parameters
            return dataclasses.replace(res, parameters=ParameterColumns(p.directions, p.J[:, ::-1].copy(), p.J_end, p.plan))

    assert conformance.check_plugin("jacobian", "analytic", {"fixed": ["n0"]}) == []
    monkeypatch.setattr(registry, "load_class", lambda group, name: Swapped)
    assert conformance.check_plugin("jacobian", "swapped") == [
        "ParameterColumns.J is not the sensitivity of its directions (a direction along a free wrench component must give J's column of it)"]


def test_a_sensitivity_jacobian_whose_shape_points_are_wrong_is_reported(monkeypatch: pytest.MonkeyPatch) -> None:
    """compute_with's ``shape``: the analytic Jacobian's points are positions_at's (conformant, above); a
    plugin that returns other points is reported, and so is one whose compute_with does not take ``shape``
    (the loop passes it every cycle)."""
    from dloctl.control.analytic import AnalyticJacobian

    class Off(AnalyticJacobian):
        def compute_with(self, model: Any, gamma0: Any, plan: Any, directions: Any, shape: Any = None) -> Any:
            res = super().compute_with(model, gamma0, plan, directions, shape)
            if res.shape_points is not None:
                res.shape_points = res.shape_points + 1e-4  # 0.1 mm off
            return res

    class Four(AnalyticJacobian):
        def compute_with(self, model: Any, gamma0: Any, plan: Any, directions: Any) -> Any:
            return super().compute_with(model, gamma0, plan, directions)

    monkeypatch.setattr(registry, "load_class", lambda group, name: Off)
    problems = conformance.check_plugin("jacobian", "off")
    assert len(problems) == 1 and problems[0].startswith("compute_with(shape=plan) must give JacobianResult.shape_points"), problems
    monkeypatch.setattr(registry, "load_class", lambda group, name: Four)
    problems = conformance.check_plugin("jacobian", "four")
    assert len(problems) == 1 and problems[0].startswith("compute_with(shape=...): TypeError"), problems


def test_a_sensitivity_jacobian_that_draws_no_shape_runs_the_same_trial(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A SensitivityJacobian that leaves ``shape_points`` None (it takes ``shape`` but draws nothing) still
    carries the fit's columns, and the loop integrates the trace's whole rod itself: the same trace rows as
    the analytic Jacobian drawing it in its own pass, bit for bit (the rows without wall-clock fields)."""
    import json

    from loop_helpers import run_trial

    from dloctl.control.analytic import AnalyticJacobian

    calls = []

    class NoShape(AnalyticJacobian):
        def compute_with(self, model: Any, gamma0: Any, plan: Any, directions: Any, shape: Any = None) -> Any:
            calls.append(shape is not None)
            return super().compute_with(model, gamma0, plan, directions)

    def rows(d: Path) -> list[dict[str, Any]]:
        return [{k: v for k, v in json.loads(line).items() if k not in ("wall_s", "timing_ms") and not k.startswith("t_")}
                for line in (d / "trace.jsonl").read_text().splitlines()]

    ov = ("object=steel_cable", "seed=2", "task.max_iterations=40", "record=none")
    run_trial(tmp_path / "analytic", *ov)
    original = registry.load_class
    monkeypatch.setattr(registry, "load_class", lambda group, name: NoShape if (group, name) == ("jacobian", "analytic") else original(group, name))
    run_trial(tmp_path / "no_shape", *ov)
    assert len(calls) >= 39 and sum(calls) >= 39  # every cycle's Jacobian carried the columns and was asked for the shape
    a, b = rows(tmp_path / "analytic"), rows(tmp_path / "no_shape")
    assert len(a) == 40 and a == b


def test_check_plugin_command_line() -> None:
    ok = subprocess.run([sys.executable, "-m", "dloctl.cli", "check-plugin", "jacobian=fd", "arms=1", "open=1"],
                        capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0 and ok.stdout.strip() == "jacobian plugin 'fd': conformant", ok.stderr[-2000:]
    bad = subprocess.run([sys.executable, "-m", "dloctl.cli", "check-plugin", "jacobian=fd", "jacobian.params.scheme=back"],
                         capture_output=True, text=True, timeout=300)
    # a parameter the Config refuses is a config error, as under dloctl run (exit 2, one line), not a problem of the plugin
    assert bad.returncode == 2 and "jacobian plugin 'fd': bad parameter 'scheme'" in bad.stderr, bad.stdout + bad.stderr
    usage = subprocess.run([sys.executable, "-m", "dloctl.cli", "check-plugin", "gripper=x"], capture_output=True, text=True, timeout=120)
    assert usage.returncode == 2 and usage.stderr.count("\n") == 1 and "GROUP one of perception" in usage.stderr
    arms = subprocess.run([sys.executable, "-m", "dloctl.cli", "check-plugin", "jacobian=fd", "arms=x"], capture_output=True, text=True, timeout=120)
    assert arms.returncode == 2 and arms.stderr.strip() == "dloctl: error: check-plugin: arms must be 1 or 2, got 'x'", arms.stderr
