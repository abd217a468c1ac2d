"""The hardware code path's set-up and clean-up with a world-less robot (unit-level fakes of a device;
the real end-to-end evidence is tests/test_realtime_cell.py): every configuration error is found before
the robot connects or moves, the slow approach to task.initial_poses runs under the trial's clean-up
(an interrupt or a fault mid-approach stops the arms and writes a summary), commands always carry the
period the supervisor limited them for, and the real-time clock keeps cycle 0 out of its statistics."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from loop_helpers import run_config

from dloctl import registry
from dloctl.contracts import Frame, Pose
from dloctl.errors import ConfigError, HardwareError
from dloctl.loop.progress import LoopClock
from dloctl.loop.runner import build_trial
from dloctl.loop.sinks import RunWriter
from dloctl.rod.so3 import exp_so3

LOG: list[tuple[str, Any]] = []


@dataclass
class BotConfig:
    fault_at: int = -1  # command number that raises HardwareError (-1: never)
    interrupt_at: int = -1  # command number that raises KeyboardInterrupt


class Bot:
    """Two arms that integrate their twists; logs every call."""

    Config = BotConfig

    def __init__(self, config: BotConfig, context: Any) -> None:
        self.config = config
        R = exp_so3(np.array([0.0, math.pi / 2, 0.0]))
        self.poses = [Pose(np.zeros(3), R), Pose(np.array([0.5, 0.0, 0.0]), R)]
        self.n = 0

    def open(self) -> None:
        LOG.append(("open", None))

    def grippers(self) -> list[Pose]:
        return list(self.poses)

    def command(self, twists: np.ndarray, dt_s: float) -> None:
        self.n += 1
        LOG.append(("command", dt_s))
        if self.n == self.config.fault_at:
            raise HardwareError("arm 1: cartesian_reflex")
        if self.n == self.config.interrupt_at:
            raise KeyboardInterrupt
        self.poses = [Pose(p.p + t[:3] * dt_s, exp_so3(t[3:] * dt_s) @ p.R) for p, t in zip(self.poses, twists, strict=True)]

    def hold(self) -> None:
        LOG.append(("hold", None))

    def stop(self) -> None:
        LOG.append(("stop", None))

    def wrenches(self) -> None:
        return None

    def close(self) -> None:
        LOG.append(("close", None))


@dataclass
class CamConfig:
    pass


class Cam:
    Config = CamConfig

    def __init__(self, config: CamConfig, context: Any) -> None:
        self.n_c = len(context.marker_s)
        self.seq = 0

    def open(self) -> None:
        LOG.append(("cam open", None))

    def read(self, now_s: float) -> Frame:
        self.seq += 1
        return Frame(now_s, np.tile(np.array([0.1, 0.0, 0.0]), (self.n_c, 1)), self.seq)

    def close(self) -> None:
        pass


@pytest.fixture
def fakes(monkeypatch: pytest.MonkeyPatch) -> None:
    real = registry.load_class
    monkeypatch.setattr(registry, "load_class", lambda group, name: {"bot": Bot, "cam": Cam}.get(name) or real(group, name))
    LOG.clear()


POSES = "task.initial_poses=[[0.0,0.0,0.0,0.0,1.5707963,0.0],[0.45,0.02,0.0,0.0,1.5707963,0.0]]"
POINTS = "task.target_points=[[0.1,0.0,0.0],[0.2,0.0,0.0],[0.3,0.0,0.0],[0.4,0.0,0.0]]"


def _cfg(*overrides: str) -> Any:
    rc = run_config("object=steel_cable", "task.initial=poses", POSES, *overrides)
    rc.robot.name, rc.robot.params = "bot", {}
    rc.perception.name, rc.perception.params = "cam", {}
    return rc


@pytest.mark.parametrize(("overrides", "match"), [
    ((), r"task\.target=random needs a simulating robot"),  # the task's target is random by default
    (("task.target=points", POINTS, "jacobian.params.fixed=[p0,zz]"), r"jacobian mask entry 'zz'"),
])
def test_configuration_errors_come_before_the_robot_connects(fakes: None, overrides: tuple[str, ...], match: str) -> None:
    rc = _cfg(*overrides)
    with pytest.raises(ConfigError, match=match):
        build_trial(rc, [])
    assert LOG == []  # never opened, never commanded


@pytest.mark.parametrize(("param", "status", "reason"), [
    ({"interrupt_at": 5}, "interrupted", r"^interrupted"),
    ({"fault_at": 5}, "safety_stop", r"^hardware fault: arm 1: cartesian_reflex$"),
])
def test_a_fault_during_the_approach_stops_the_arms_and_writes_a_summary(
        fakes: None, tmp_path: Path, param: dict[str, int], status: str, reason: str) -> None:
    import re

    rc = _cfg("task.target=points", POINTS)
    rc.robot.params = param
    rc.run_dir = str(tmp_path)
    trial = build_trial(rc, [RunWriter(tmp_path)])
    assert [e for e, _ in LOG] == ["open", "cam open"]  # opened after every plugin was built and checked
    summary = trial.run()
    assert summary.status == status and re.search(reason, summary.reason), summary
    events = [e for e, _ in LOG]
    assert events[events.index("command") :].count("command") == 5  # the approach moved, then the fault
    assert "stop" in events[events.index("command") :] and events[-1] == "close"
    assert (tmp_path / "summary.json").exists()


def test_commands_carry_the_nominal_period_under_the_real_time_clock(fakes: None, tmp_path: Path) -> None:
    rc = _cfg("task.target=points", POINTS, "task.max_iterations=30", "clock=realtime")
    trial = build_trial(rc, [])
    trial.run()
    dts = {dt for e, dt in LOG if e == "command"}
    assert dts == {rc.controller.dt_s}, dts  # never a measured (longer) period: the supervisor limited for dt_s


def test_real_time_clock_keeps_cycle_zero_out_of_its_statistics() -> None:
    t = [0.0]
    sleeps: list[float] = []

    def sleep(d: float) -> None:
        sleeps.append(d)
        t[0] += d

    clock = LoopClock(False, 0.01, 0.0, wall=lambda: t[0], paced=True, sleep=sleep)
    t[0] = 0.3  # cycle 0: the t = 0 estimate took 0.3 s
    assert clock.wait() == pytest.approx(0.3) and clock.overruns == 0 and clock.periods == []
    clock.tick(False)
    for k in range(10):
        t[0] += 0.002 if k != 4 else 0.025  # cycle 5 overruns
        clock.wait()
        clock.tick(False)
    assert clock.first_cycle_s == pytest.approx(0.3)
    assert clock.overruns == 1
    assert len(clock.periods) == 10 and clock.periods[0] == pytest.approx(0.01)
    assert clock.periods[4] == pytest.approx(0.025)  # the overrun, not absorbed
    assert clock.periods[5] == pytest.approx(0.01)  # the schedule restarted at the overrun: no catch-up burst
    assert clock.cycle_rate_hz == pytest.approx(10 / (9 * 0.01 + 0.025))  # 10 cycles after cycle 0, over their periods
