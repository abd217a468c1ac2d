"""The kernels' warm-up (dloctl.warmup): every numba kernel a real-time trial runs is compiled, or loaded
from the cache, before any device opens — also on a fresh install (an empty numba cache)."""

from __future__ import annotations

import dataclasses
import math
import types
from pathlib import Path
from typing import Any

import pytest

from dloctl import warmup
from dloctl.config import compose_config
from dloctl.estimation.start import CandidateSearch
from dloctl.loop import runner
from dloctl.loop.runner import build_trial
from dloctl.loop.step import ShapeStep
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


# The fresh-install check (an empty numba cache: numba compiles nothing once a real-time trial opens its
# devices) runs inside tests/test_install.py's fresh venv, which compiles every kernel anyway: one compile
# of the whole set for both (tests/compile_probe.py has the probe).


def test_an_interrupt_during_the_warm_up_is_raised_so_the_trial_does_not_start(monkeypatch: pytest.MonkeyPatch) -> None:
    """Trial.run turns a KeyboardInterrupt into an ``interrupted`` summary; the warm-up must not swallow it."""
    trial = types.SimpleNamespace(run=lambda: types.SimpleNamespace(status="interrupted", reason="interrupted by SIGINT"),
                                  plugins=types.SimpleNamespace(robot=types.SimpleNamespace(close=lambda: None)))
    monkeypatch.setattr(runner, "build_trial", lambda cfg, sinks: trial)
    with pytest.raises(KeyboardInterrupt, match="SIGINT"):
        warmup.warm_up(config("clock=realtime"), say=lambda line: None)
    assert warmup.warm_up(config(), say=lambda line: None) == 0.0  # simulated clock: nothing to warm


# ---------------------------------------------------------------- cycle 0 of a real-time trial
# What cycle 0 does is counted, not timed (a timed bound would be load-flaky on a shared machine): the
# estimator's t = 0 search (CandidateSearch.initialize: 3 + initial_candidates shooting solves, 0.33 s of
# the 0.34 s first cycle measured with a warm cache) is the only part of cycle 0 that is not an ordinary
# cycle's work; without it cycle 0 computed in 3.1 ms (period 10 ms).

def _count_searches(monkeypatch: pytest.MonkeyPatch) -> tuple[dict[str, int], dict[int, int]]:
    """Counts t = 0 searches: in all, and per cycle k during the shape step of cycle k."""
    total = {"n": 0}
    per_cycle: dict[int, int] = {}
    search, step = CandidateSearch.initialize, ShapeStep.__call__

    def counted(self: CandidateSearch, *args: Any, **kwargs: Any) -> Any:
        total["n"] += 1
        return search(self, *args, **kwargs)

    def stepped(self: ShapeStep, st: Any, *args: Any, **kwargs: Any) -> Any:
        before = total["n"]
        out = step(self, st, *args, **kwargs)
        per_cycle[st.k] = total["n"] - before
        return out

    monkeypatch.setattr(CandidateSearch, "initialize", counted)
    monkeypatch.setattr(ShapeStep, "__call__", stepped)
    return total, per_cycle


def _trial(*overrides: str) -> Any:
    return build_trial(config("ui=none", "record=none", "task.max_iterations=4", *overrides), [])


def _prepare_in_begin(monkeypatch: pytest.MonkeyPatch) -> None:
    """ShapeStep.prepare on the frame the runner's set-up reads before the loop, whatever task.t0_search
    says (the runner's _begin does it for auto / before_loop), so the step's part is tested alone."""
    begin = runner.Trial._begin

    def prepared(self: Any, st: Any) -> None:
        read, frames = self.plugins.perception.read, []
        self.plugins.perception.read = lambda now: frames.append(read(now)) or frames[-1]
        try:
            begin(self, st)
        finally:
            self.plugins.perception.read = read
        if st.gamma_hat is None:  # (once the runner prepares it itself, this adds nothing)
            assert self.stepper.prepare(st, frames[0], self.plugins.robot.grippers(), self.plugins.robot.wrenches())

    monkeypatch.setattr(runner.Trial, "_begin", prepared)


@pytest.mark.parametrize("estimator", ["fit", "shooting", "kinematic"])
def test_a_prepared_estimate_leaves_cycle_0_an_ordinary_update(monkeypatch: pytest.MonkeyPatch, estimator: str) -> None:
    """ShapeStep.prepare runs the t = 0 search once, before the loop; every cycle, 0 included, then
    refines with the estimator's update (no search), and the trial steps normally."""
    total, per_cycle = _count_searches(monkeypatch)
    _prepare_in_begin(monkeypatch)
    trial = _trial("clock=realtime", f"estimator={estimator}")
    summary = trial.run()
    assert summary.iterations == 4 and summary.status != "error", summary
    assert per_cycle == {0: 0, 1: 0, 2: 0, 3: 0} and total["n"] == 1, (per_cycle, total)


def test_prepare_refuses_an_incomplete_frame_and_leaves_the_search_to_cycle_0() -> None:
    trial = _trial("clock=realtime")
    try:
        frame = trial.plugins.perception.read(0.0)
        holed = dataclasses.replace(frame, markers=frame.markers.copy())
        holed.markers[1] = math.nan  # an occluded marker
        assert frame.complete and not holed.complete
        st = types.SimpleNamespace(gamma_hat=None, jac_prev=None, wrenches=None)
        assert trial.stepper.prepare(st, holed, trial.plugins.robot.grippers()) is False
        assert st.gamma_hat is None and st.jac_prev is None  # cycle 0 will search, as without prepare
    finally:
        trial.plugins.robot.close()


def test_a_simulated_trial_keeps_its_t0_search_in_cycle_0(monkeypatch: pytest.MonkeyPatch) -> None:
    """The simulated clock (the golden recordings): cycle 0 searches on its own frame, as before, so
    simulated results are unchanged bit for bit."""
    total, per_cycle = _count_searches(monkeypatch)
    summary = _trial().run()
    assert summary.iterations == 4, summary
    assert per_cycle[0] == 1 and total["n"] == 1, (per_cycle, total)


def test_a_real_time_trial_runs_no_t0_search_inside_the_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """The loop as built (no patch), task.t0_search=auto: a real-time trial's set-up prepares Γ̂0 on the
    frame it reads before the loop, so cycle 0 is an ordinary cycle; with in_loop cycle 0 searches
    (docs/franka.md, "First cycle"). Both set explicitly: the result does not depend on the default."""
    total, per_cycle = _count_searches(monkeypatch)
    summary = _trial("clock=realtime", "task.t0_search=auto").run()
    assert summary.iterations == 4, summary
    assert per_cycle.get(0) == 0 and total["n"] == 1, (per_cycle, total)
    per_cycle.clear()
    total["n"] = 0
    summary = _trial("clock=realtime", "task.t0_search=in_loop").run()
    assert summary.iterations == 4 and per_cycle.get(0) == 1 and total["n"] == 1, (per_cycle, total)
