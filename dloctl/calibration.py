"""The calibration file ``dloctl calibrate`` writes (``schema: dloctl.calibration/1``; the fields are in
:mod:`dloctl.twin.calibrate`'s docstring), read here so that plugins (``robot=franka``'s
``calibration_file``) need nothing above the core."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dloctl.errors import ConfigError

__all__ = ["CALIBRATION_SCHEMA", "read_calibration"]

CALIBRATION_SCHEMA = "dloctl.calibration/1"


def read_calibration(path: str | Path) -> dict[str, Any]:
    """A calibration file's document; ConfigError (one line) if it is not one."""
    import yaml

    try:
        doc = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError) as err:
        raise ConfigError(f"calibration file {str(path)!r} cannot be read: {err}") from None
    if not isinstance(doc, dict) or doc.get("schema") != CALIBRATION_SCHEMA:
        raise ConfigError(f"calibration file {str(path)!r} is not a {CALIBRATION_SCHEMA} file")
    return doc
