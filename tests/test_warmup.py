"""The kernels' warm-up (dloctl.warmup): every numba kernel a real-time trial runs is compiled, or loaded
from the cache, before any device opens — also on a fresh install (an empty numba cache)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from dloctl import warmup
from dloctl.config import compose_config
from dloctl.services import rewrite_overrides


def config(*overrides: str) -> Any:
    return compose_config(rewrite_overrides(list(overrides)))[1]


@pytest.mark.parametrize(("overrides", "needed"), [
    ((), False),  # the default: sim_rod on the simulated clock
    (("clock=realtime",), True),
    (("clock=frame",), True),  # paced on mocap frames: a real-time trial too
    (("robot=franka", "perception=optitrack"), True),  # auto with real arms: realtime
    (("robot=der_rod",), False),
])
def test_only_real_time_trials_are_warmed_up(overrides: tuple[str, ...], needed: bool) -> None:
    assert warmup.needs_warm_up(config(*overrides)) is needed


def test_the_simulated_copy_runs_the_trials_controller_estimator_and_jacobian_on_the_simulated_rod() -> None:
    rc = config("robot=franka", "perception=optitrack", "estimator=shooting", "jacobian=fd", "object=steel_cable", "controller.gain=0.3")
    copy = warmup._simulated_copy(rc)
    assert (copy.robot.name, copy.perception.name, str(copy.clock.value), str(copy.ui.value), str(copy.record.value)) == (
        "sim_rod", "sim", "sim", "none", "none")
    assert copy.estimator == rc.estimator and copy.jacobian == rc.jacobian and copy.controller == rc.controller and copy.object == rc.object
    assert copy.task.arms == rc.task.arms and copy.task.max_iterations == warmup.WARM_ITERATIONS and copy.task.target.value == "random"


def test_the_line_says_whether_it_compiles_or_loads(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    assert not warmup.cache_is_warm()
    lines: list[str] = []
    warmup.announce(warmup.cache_is_warm(), lines.append)
    (tmp_path / "dloctl_x" / "rod").mkdir(parents=True)
    (tmp_path / "dloctl_x" / "rod" / "kernels.integrate-12.py311.nbi").write_bytes(b"")
    assert warmup.cache_is_warm()
    warmup.announce(warmup.cache_is_warm(), lines.append)
    assert lines == ["dloctl: compiling the rod kernels before the devices open (first run, ~30 s)...",
                     "dloctl: loading the compiled rod kernels before the devices open..."]


# Runs `dloctl run` in this interpreter with a listener on numba's compile events (numba.core.event; a
# load from the cache is not one) and marks when the real (not simulated-clock) trial opens its devices.
PROBE = r"""
import json, sys
import numba.core.event as ev
seen, opened = [], []
class Listener(ev.Listener):
    def on_start(self, event):
        seen.append((str(event.data.get("dispatcher")), bool(opened)))
    def on_end(self, event):
        pass
ev.register("numba:compile", Listener())
from dloctl.loop import runner
original = runner.Trial._open_plugins
def marked(self):
    if str(getattr(self.cfg.clock, "value", self.cfg.clock)) != "sim":
        opened.append(True)
    return original(self)
runner.Trial._open_plugins = marked
from dloctl.cli import main
try:
    code = main(sys.argv[2:])
except SystemExit as e:
    code = e.code
json.dump({"code": code, "before": [d for d, o in seen if not o], "after": [d for d, o in seen if o], "opened": bool(opened)}, open(sys.argv[1], "w"))
"""


@pytest.mark.slow
def test_a_fresh_install_compiles_everything_before_a_real_time_trial_opens_its_devices(tmp_path: Path) -> None:
    """An empty numba cache (a fresh install), a real-time trial (clock=realtime on the simulated rod: the
    same estimator, Jacobian and law kernels as on real arms, without them): numba compiles nothing once the
    trial opens its devices. Measured on this (loaded) machine: without the warm-up 27 of 96 compilations came
    after the devices opened (the Jacobian's, the law's, the linear algebra's: the simulated rod's set-up
    compiles the rest before) and the first cycle took 56.1 s; with it 0 of 97, first cycle 0.54 s. The
    first cycle is printed, not bounded: what it still holds is the estimator's t = 0 search (0.67-0.71 s
    measured with a warm cache), which needs the first frame (dloctl.loop: not a compilation)."""
    cache = tmp_path / "numba"
    cache.mkdir()
    out, run_dir = tmp_path / "probe.json", tmp_path / "run"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run([sys.executable, "-c", PROBE, str(out), "run", "clock=realtime", "task.max_iterations=5", "ui=none", "record=none",
                           f"hydra.run.dir={run_dir}"], capture_output=True, text=True, timeout=1800, env=env)
    assert "dloctl: compiling the rod kernels before the devices open (first run, ~30 s)..." in proc.stderr, proc.stderr[-2000:]
    probe = json.loads(out.read_text())
    assert probe["opened"] and len(probe["before"]) > 10, probe  # it did compile (the cache was empty), and the trial opened
    assert probe["after"] == [], probe["after"]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["iterations"] == 5, summary
    print(f"first cycle {summary['first_cycle_s']:.3f} s (period 0.01 s); {len(probe['before'])} compilations, all before the devices opened")


def test_an_interrupt_during_the_warm_up_is_raised_so_the_trial_does_not_start(monkeypatch: pytest.MonkeyPatch) -> None:
    """Trial.run turns a KeyboardInterrupt into an ``interrupted`` summary; the warm-up must not swallow it."""
    import types

    import dloctl.loop.runner as runner

    trial = types.SimpleNamespace(run=lambda: types.SimpleNamespace(status="interrupted", reason="interrupted by SIGINT"),
                                  plugins=types.SimpleNamespace(robot=types.SimpleNamespace(close=lambda: None)))
    monkeypatch.setattr(runner, "build_trial", lambda cfg, sinks: trial)
    with pytest.raises(KeyboardInterrupt, match="SIGINT"):
        warmup.warm_up(config("clock=realtime"), say=lambda line: None)
    assert warmup.warm_up(config(), say=lambda line: None) == 0.0  # simulated clock: nothing to warm
