"""Shared helpers of the loop tests: compose a run config the way the CLI does, run a trial in-process."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dloctl.cli import rewrite_overrides
from dloctl.config import RunConfig, compose_config
from dloctl.loop.records import RunSetup, TrialSummary
from dloctl.loop.runner import Trial, build_trial
from dloctl.loop.sinks import RunWriter


def run_config(*overrides: str) -> RunConfig:
    return compose_config(rewrite_overrides(["ui=none", *overrides]))[1]


def run_trial(run_dir: Path, *overrides: str) -> tuple[Trial, TrialSummary]:
    cfg = run_config(*overrides)
    cfg.run_dir = str(run_dir)
    trial = build_trial(cfg, [RunWriter(run_dir)])
    return trial, trial.run()


def processes_in(cwd: Path) -> list[int]:
    """Processes whose working directory is ``cwd``: a sweep, its multirun, the launcher's workers and a
    twin it started (they inherit it; their command lines need not name the sweep). Linux /proc."""
    import os

    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and Path(os.readlink(proc / "cwd")) == cwd:
                pids.append(int(proc.name))
        except OSError:  # the process ended while we looked, or is not ours to inspect
            continue
    return pids


def plugin_site(root: Path, module: str, source: str, entry: str, env: dict[str, str], group: str = "dloctl.robot") -> dict[str, str]:
    """An installed plugin without pip: ``module``.py holding ``source`` and a dist-info declaring
    ``entry`` (e.g. ``"myrobot = myrobot_pkg:MyRobot"``; several separated by newlines) in the entry-point
    ``group``, in ``root/site``; returns ``env`` with that folder first on PYTHONPATH (importlib.metadata
    finds the entry point)."""
    import os

    site = root / "site"
    site.mkdir()
    (site / f"{module}.py").write_text(source, encoding="utf-8")
    info = site / f"{module}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {module.replace('_', '-')}\nVersion: 0.1\n", encoding="utf-8")
    (info / "entry_points.txt").write_text(f"[{group}]\n{entry}\n", encoding="utf-8")
    return {**env, "PYTHONPATH": os.pathsep.join([str(site), *filter(None, [env.get("PYTHONPATH")])])}


def full_setup(**overrides: Any) -> RunSetup:
    """A complete :class:`RunSetup` (every required field: a steel cable's bi-arm task, 3 markers, world
    frame [m]) with ``overrides`` replacing fields by name, for a test that needs only a few of them."""
    fields: dict[str, Any] = {
        "object": "steel_cable", "task": "biarm", "seed": 3, "arms": 2, "marker_s": [0.25, 0.5, 0.75], "n_markers": 3,
        "target": [[0.1, 0.0, 0.0]] * 3, "initial_markers": [[0.1, 0.0, 0.01]] * 3, "initial_mean_error_mm": 12.5,
        "tolerance_mm": 1.0, "dt_s": 0.01, "run_dir": "/tmp/run", "sigma_threshold": 1e-3, "max_speed_m_s": 0.1,
        "max_angular_speed_rad_s": 0.5, "gain_bounds": [0.01, 1.0], "length": 0.8,
    }
    return RunSetup(**(fields | overrides))
