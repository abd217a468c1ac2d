"""The arms held at rest while the estimator searches afresh mid-trial (``controller.restart_hold``,
``contracts.RestartingEstimator`` / ``RestingRobot``; docs/twin.md "Fresh seeds").

The ``fit`` estimator restarts (a fresh t = 0 search, hundreds of ms on a real cell) when its markers'
misfit passes ``reinit_misfit_m``; here that is set below the 0.2 mm marker noise so that it restarts
every ``reinit_every`` cycles in a short simulated trial. Under ``clock=sim`` the default (auto) leaves
such trials as they were, bit for bit; ``always`` holds the arms before each search, and the
supervisor then ramps the command up from rest (its acceleration limit from zero twist)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dloctl.config import compose_config
from dloctl.errors import ConfigError
from dloctl.loop.runner import build_trial
from dloctl.loop.sinks import RunWriter

RESTARTING = ["object=steel_cable", "seed=3", "task.max_iterations=120", "++estimator.params.reinit_misfit_m=0.0001",
              "++estimator.params.reinit_every=50"]


def _run(tmp_path: Path, name: str, *overrides: str, written: list[str] | None = None) -> tuple[object, list[dict[str, object]]]:
    """The trial with ``overrides``; its config.yaml from ``written`` overrides instead when given."""
    from omegaconf import OmegaConf

    cfg, rc = compose_config([*RESTARTING, *overrides])
    if written is not None:
        cfg, _ = compose_config([*RESTARTING, *written])
    run = tmp_path / name
    rc.run_dir = str(run)
    run.mkdir()
    (run / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))  # as `dloctl run` writes it: a replay reads it
    summary = build_trial(rc, [RunWriter(run)]).run()
    rows = [json.loads(line) for line in (run / "trace.jsonl").read_text().splitlines()]
    return summary, rows


def test_a_restart_mid_trial_holds_the_arms_and_the_next_command_ramps_up_from_rest(tmp_path: Path) -> None:
    held, rows = _run(tmp_path, "always", "controller.restart_hold=always")
    plain, plain_rows = _run(tmp_path, "never", "controller.restart_hold=never")
    default, default_rows = _run(tmp_path, "auto")
    assert held.restart_holds >= 1 and plain.restart_holds == default.restart_holds == 0  # type: ignore[attr-defined]
    # auto under clock=sim is never: the same trial to the last bit
    assert [r["commands"] for r in default_rows] == [r["commands"] for r in plain_rows]
    noted = [r["iteration"] for r in rows if "the arms held for the estimator's fresh search" in str(r["event"])]
    assert len(noted) == held.restart_holds  # type: ignore[attr-defined]
    k = int(noted[0]) - 1  # the search ran in the cycle before the one whose record says so
    assert k >= 50
    _, rc = compose_config(RESTARTING)
    dv = rc.controller.safety.max_accel_m_s2 * rc.controller.dt_s  # the supervisor's largest change per cycle [m/s]
    cmd = np.asarray(rows[k]["commands"], dtype=float)
    before = np.asarray(plain_rows[k]["commands"], dtype=float)
    # from rest: no arm's linear speed above one cycle's acceleration; without the hold it went on at speed
    assert np.linalg.norm(cmd[:, :3], axis=1).max() <= dv * (1 + 1e-9)
    assert np.linalg.norm(before[:, :3], axis=1).max() > dv
    # the cycles before the first hold are the same trial
    assert [r["commands"] for r in rows[:k]] == [r["commands"] for r in plain_rows[:k]]


def test_restart_hold_never_is_refused_on_a_wall_clock_before_anything_moves() -> None:
    _, rc = compose_config(["object=steel_cable", "clock=realtime", "controller.restart_hold=never"])
    with pytest.raises(ConfigError, match=r"controller\.restart_hold=never needs clock=sim.*use auto or always"):
        build_trial(rc, [])


def test_a_recording_with_holds_replays_them_in_the_same_cycles(tmp_path: Path) -> None:
    """The replay runs under clock=sim: it takes the recording's holds from setup.json (restart_hold),
    so the supervisor starts from rest in the same cycles and every replayed twist is the recorded one.
    The recording's config.yaml says ``auto``, as a wall-clock trial's does (auto held there; under the
    replay's clock=sim it would not)."""
    from dloctl.commands.bag import replay_main

    held, _ = _run(tmp_path, "rec", "controller.restart_hold=always", written=[])
    assert held.restart_holds >= 1  # type: ignore[attr-defined]
    assert json.loads((tmp_path / "rec" / "setup.json").read_text())["restart_hold"] is True
    assert replay_main([str(tmp_path / "rec"), f"hydra.run.dir={tmp_path / 'replay'}", "ui=none"]) == 0
    total = json.loads((tmp_path / "replay" / "replay.json").read_text())
    assert total["cycles_replayed"] == total["identical_cycles"] == 120
    assert json.loads((tmp_path / "replay" / "summary.json").read_text())["restart_holds"] == held.restart_holds  # type: ignore[attr-defined]


def test_a_robot_fault_in_the_hold_ends_the_trial_even_where_the_estimator_catches_errors(tmp_path: Path) -> None:
    """``fit`` wraps its restart's search in ``except DloctlError`` (no equilibrium: keep following), and
    HardwareError is a DloctlError: the runner keeps the fault the hold raised and raises it again after
    the update, so the trial ends ``safety_stop`` in that cycle instead of commanding on."""
    from dloctl.errors import HardwareError

    _, rc = compose_config([*RESTARTING, "controller.restart_hold=always"])
    trial = build_trial(rc, [])
    robot = trial.plugins.robot

    def faulty_hold() -> None:
        raise HardwareError("robot sim: reflex while holding (injected)")

    robot.hold = faulty_hold  # type: ignore[method-assign]
    summary = trial.run()
    assert summary.status == "safety_stop" and "reflex while holding (injected)" in summary.reason
    assert summary.iterations <= 51 and summary.restart_holds == 0
    assert trial.plugins.estimator.on_restart is None  # type: ignore[attr-defined]  # the hook is gone with the loop
