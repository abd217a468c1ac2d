"""Under which conditions a sweep's trials ran, in one sentence for wherever ours stands beside the
paper's hardware numbers: simulated or real arms, the true object's factors and model errors (the robot
plugin's parameters), the marker noise (the perception's), and how a trial stops (task.tolerance_mm for
task.window iterations). Read from each trial's ``config.yaml`` (the resolved run config)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Sequence
from typing import Any

import yaml

from dloctl.sweep.collect import SweepRuns

__all__ = ["trial_settings", "conditions_sentence"]

_KEYS = ("robot", "perception", "task.tolerance_mm", "task.window", "clock")


def _flatten(prefix: str, value: Any, out: dict[str, str]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}", v, out)
    else:
        out[prefix] = str(value)


def _settings_of(cfg: dict[str, Any]) -> dict[str, str]:
    """The settings of one resolved config that say how it was measured (dotted key -> value)."""
    out: dict[str, str] = {}
    for group in ("robot", "perception"):
        choice = cfg.get(group) or {}
        out[group] = str(choice.get("name", "?"))
        _flatten(f"{group}.params", choice.get("params") or {}, out)
    task = cfg.get("task") or {}
    for key in ("tolerance_mm", "window"):
        if key in task:
            out[f"task.{key}"] = str(task[key])
    if "clock" in cfg:
        out["clock"] = str(cfg["clock"])
    return out


def trial_settings(sweeps: Iterable[SweepRuns]) -> dict[str, list[str]]:
    """Every setting of :func:`_settings_of` over the trials of ``sweeps`` that have a config.yaml:
    dotted key -> its distinct values, sorted."""
    seen: dict[str, set[str]] = {}
    for sweep in sweeps:
        for t in sweep.trials:
            cfg = None
            with contextlib.suppress(OSError, yaml.YAMLError):
                cfg = yaml.safe_load((t.path / "config.yaml").read_text(encoding="utf-8"))
            if isinstance(cfg, dict):
                for k, v in _settings_of(cfg).items():
                    seen.setdefault(k, set()).add(v)
    return {k: sorted(v) for k, v in seen.items()}


def _values(settings: dict[str, list[str]], key: str) -> str:
    return " or ".join(settings.get(key, ["?"]))


def _params(settings: dict[str, list[str]], group: str) -> str:
    given = [f"{k.split('.', 2)[2]}={_values(settings, k)}" for k in settings if k.startswith(f"{group}.params.")]
    return ", ".join(given) if given else "its defaults"


def conditions_sentence(sweeps: Sequence[SweepRuns]) -> str:
    """How ours was measured and how a trial stops, in one sentence (empty when no trial has a config)."""
    from dloctl import registry
    from dloctl.errors import DloctlError

    s = trial_settings(sweeps)
    if not s:
        return ""
    robots = s.get("robot", [])
    simulated = True
    for name in robots:
        try:
            simulated = simulated and registry.simulates(registry.load_class("robot", name))
        except DloctlError:
            simulated = False
    where = "in simulation" if simulated else "on real or emulated arms"
    return (f"Ours were measured {where}: robot={_values(s, 'robot')} with {_params(s, 'robot')} (the true object's "
            f"factors and model errors against the controller's model; other parameters at the plugin's defaults), "
            f"perception={_values(s, 'perception')} with {_params(s, 'perception')}"
            f"{' (noise_std_m: the marker noise σ [m])' if 'perception.params.noise_std_m' in s else ''}; "
            f"a trial stops converged when the mean marker error stays below {_values(s, 'task.tolerance_mm')} mm for "
            f"{_values(s, 'task.window')} iterations (task.tolerance_mm, task.window), else on the timeout, the "
            "iteration limit, a stall or a safety stop. The paper's numbers are real objects on its hardware.")
