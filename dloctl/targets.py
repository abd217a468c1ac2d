"""Target shape files: the control points of a shape, saved once and reached again
(``task.target=file task.target_file=PATH``).

Format (JSON, ``schema`` ``dloctl.target/1``)::

    {"schema": "dloctl.target/1", "object": "steel_cable", "frame": "world",
     "marker_s": [0.16, 0.32, 0.48, 0.64], "points": [[x, y, z], ...]}

``points`` [m] are the desired positions of the markers at arclengths ``marker_s`` [m], in the world
frame. Every run writes the shape it ended in as ``final_target.json`` in its run directory, in this
format, and ``dloctl twin`` writes attainable targets the same way.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dloctl.errors import ConfigError

__all__ = ["TARGET_SCHEMA", "read_target_file", "target_document"]

TARGET_SCHEMA = "dloctl.target/1"


def target_document(object_name: str, marker_s: Sequence[float], points: Any) -> dict[str, Any]:
    """The JSON document of a target file."""
    return {"schema": TARGET_SCHEMA, "object": object_name, "frame": "world",
            "marker_s": [float(s) for s in marker_s], "points": np.asarray(points, dtype=float).tolist()}


def read_target_file(path: str, object_name: str, marker_s: np.ndarray) -> np.ndarray:
    """The (n_c, 3) target points of the file at ``path`` for an object named ``object_name`` with
    markers at ``marker_s``. Raises ConfigError (one line naming the file and what is wrong)."""
    key = "task.target_file"
    if not path:
        raise ConfigError(f"{key} is empty; task.target=file needs the path of a target file ({TARGET_SCHEMA})")
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"{key} {path!r} cannot be read: {err.strerror or err}") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ConfigError(f"{key} {path!r} is not a JSON target file: {err}") from None
    if not isinstance(doc, dict) or doc.get("schema") != TARGET_SCHEMA:
        raise ConfigError(f"{key} {path!r}: not a {TARGET_SCHEMA} file (its 'schema' key is {doc.get('schema') if isinstance(doc, dict) else None!r})")
    if doc.get("frame") != "world":
        raise ConfigError(f"{key} {path!r}: frame must be 'world', got {doc.get('frame')!r}")
    if doc.get("object") != object_name:
        raise ConfigError(f"{key} {path!r} is a target for object {doc.get('object')!r}, not {object_name!r}")
    try:
        s = np.asarray(doc.get("marker_s"), dtype=float)
        pts = np.asarray(doc.get("points"), dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{key} {path!r}: marker_s must be a list of numbers and points a list of [x, y, z]") from None
    if s.shape != marker_s.shape or not np.allclose(s, marker_s, rtol=0, atol=1e-9):
        raise ConfigError(f"{key} {path!r}: its markers are at {s.tolist()} m, the object's at {marker_s.tolist()} m")
    if pts.shape != (len(marker_s), 3) or not np.all(np.isfinite(pts)):
        raise ConfigError(f"{key} {path!r}: points must be {len(marker_s)} finite [x, y, z] rows")
    return pts
