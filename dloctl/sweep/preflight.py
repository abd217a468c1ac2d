"""Checks before a battery is launched, in the parent process.

The shared overrides are composed once (a bad one stops the sweep with one line, before any trial
starts); each trial's own values are merged onto that config and type-checked, so a trial whose config
is invalid gets an ``error`` summary instead of taking the whole multirun down (Hydra composes every
job's config inside the launcher, and one failing composition aborts all of them).
"""

from __future__ import annotations

import copy
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from dloctl.errors import ConfigError

__all__ = ["compose_base", "check_trial"]


def compose_base(overrides: list[str]) -> DictConfig:
    """The run config composed from ``overrides`` (already rewritten). Raises ConfigError."""
    from dloctl.config import compose_config, validate_task
    from dloctl.services import check_overrides

    plain = [o for o in overrides if not o.startswith("hydra")]
    check_overrides(plain)  # the CLI's one-line messages for unknown group options and bad keys
    cfg, rc = compose_config(plain)
    validate_task(rc.object, rc.task)
    return cfg


def check_trial(base: DictConfig, values: dict[str, Any]) -> Any:
    """The trial's RunConfig: ``values`` (dotted keys) merged onto ``base``. Raises ConfigError."""
    from dloctl.config import RunConfig, validate_task

    cfg = copy.deepcopy(base)
    try:
        for key, value in values.items():
            free = ".params." in key  # plugin parameters are checked by the plugin's own Config
            if not free and OmegaConf.select(cfg, key, default=_MISSING) is _MISSING:
                raise ConfigError(f"trial value {key!r}: no such key in the run config")
            OmegaConf.update(cfg, key, value, merge=True)
        rc = OmegaConf.to_object(cfg)
    except OmegaConfBaseException as err:
        raise ConfigError(f"trial value: {' '.join(str(err).split())}") from None
    assert isinstance(rc, RunConfig)
    validate_task(rc.object, rc.task)
    return rc


_MISSING = object()
