"""Shared helpers of the loop tests: compose a run config the way the CLI does, run a trial in-process."""

from __future__ import annotations

from pathlib import Path

from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from omegaconf import OmegaConf

from dloctl.cli import rewrite_overrides
from dloctl.config import RunConfig, register_schemas
from dloctl.loop.records import TrialSummary
from dloctl.loop.runner import Trial, build_trial
from dloctl.loop.sinks import RunWriter


def run_config(*overrides: str) -> RunConfig:
    register_schemas()
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="dloctl_conf", version_base="1.3"):
        cfg = compose(config_name="config", overrides=rewrite_overrides(["ui=none", *overrides]))
    GlobalHydra.instance().clear()
    rc = OmegaConf.to_object(cfg)
    assert isinstance(rc, RunConfig)
    return rc


def run_trial(run_dir: Path, *overrides: str) -> tuple[Trial, TrialSummary]:
    cfg = run_config(*overrides)
    cfg.run_dir = str(run_dir)
    trial = build_trial(cfg, [RunWriter(run_dir)])
    return trial, trial.run()
