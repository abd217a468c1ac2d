"""``dloctl recover``: the operator's explicit error recovery of the Franka arms (libfranka's automatic
error recovery, ``recover_from_errors``), after a reflex ended a trial. Never run by the loop itself.

Usage::

    dloctl recover [--yes] [CONFIG.yaml] [robot.params.KEY=VALUE ...]

CONFIG.yaml: a run directory's ``config.yaml`` (its ``robot.params`` are used; ``robot.name`` must be
franka); KEY=VALUE overrides follow (OmegaConf dot-list syntax). Without ``--yes`` it asks the operator to
type ``recover`` first. Exit codes: 0 every arm recovered, 3 an arm did not, 2 usage or config error.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from dloctl.contracts import PluginContext
from dloctl.errors import ConfigError, DloctlError

__all__ = ["recover_main", "CONFIRM_WORD"]

CONFIRM_WORD = "recover"
USAGE = "usage: dloctl recover [--yes] [CONFIG.yaml] [robot.params.KEY=VALUE ...]"


def _params(args: list[str]) -> dict[str, Any]:
    from omegaconf import DictConfig, OmegaConf

    params: Any = OmegaConf.create({})
    overrides = []
    for a in args:
        if "=" in a:
            if not a.startswith("robot.params."):
                raise ConfigError(f"recover: only robot.params.KEY=VALUE overrides are taken, got {a!r}")
            overrides.append(a[len("robot.params."):])
        else:
            path = Path(a)
            if not path.is_file():
                raise ConfigError(f"recover: {a!r} is neither a config file nor a robot.params.KEY=VALUE override")
            cfg = OmegaConf.load(path)
            if not isinstance(cfg, DictConfig):
                raise ConfigError(f"recover: {a} is not a run's config.yaml (a mapping with robot.params)")
            robot = cfg.get("robot", {})
            if robot.get("name", "franka") != "franka":
                raise ConfigError(f"recover: {a} is a robot={robot.get('name')} run; dloctl recover is for robot=franka")
            params = OmegaConf.merge(params, robot.get("params", {}) or {})
    try:
        params = OmegaConf.merge(params, OmegaConf.from_dotlist(overrides))
    except Exception as err:  # noqa: BLE001  # an unparsable override is a usage error
        raise ConfigError(f"recover: bad override: {' '.join(str(err).split())}") from None
    out = OmegaConf.to_container(params, resolve=True)
    assert isinstance(out, dict)
    return {str(k): v for k, v in out.items()}


def recover_main(args: list[str], stdin: TextIO | None = None, stdout: TextIO | None = None) -> int:
    """Recover the configured arms; see the module docstring. Returns the exit code."""
    from dloctl_plugins.robots.franka import FrankaRobot

    from dloctl import registry

    stdin, stdout = stdin or sys.stdin, stdout or sys.stdout
    if any(a in ("-h", "--help") for a in args):
        print(USAGE, file=stdout)
        return 0
    yes = "--yes" in args
    params = _params([a for a in args if a != "--yes"])
    config = registry.validate_params("robot", "franka", FrankaRobot, params)
    holds = [str(getattr(a.holds, "value", a.holds)) for a in config.arms]
    # the task is whatever the arms say: two arms a bi-arm cell, one a clamped single arm
    context = PluginContext(model=None, marker_s=np.zeros(0), arms=len(holds), rng=np.random.default_rng(0))  # type: ignore[arg-type]
    robot = FrankaRobot(config, context)
    hosts = ", ".join(f"{a.host} (holds {h})" for a, h in zip(config.arms, holds, strict=True))
    if not yes:
        print(f"Recover the Franka arms at {hosts} from their errors? They may move when released.\n"
              f"Check that the cell is clear and the object is safe, then type {CONFIRM_WORD!r}: ", end="", file=stdout, flush=True)
        answer = stdin.readline().strip()
        if answer != CONFIRM_WORD:
            print("not confirmed; nothing done", file=stdout)
            return 2
    robot.open()
    try:
        lines = robot.recover()
    except DloctlError:
        robot.close()
        raise
    for line in lines:
        print(line, file=stdout)
    robot.close()
    return 0 if robot.fault is None and all("NOT" not in ln for ln in lines) else 3
