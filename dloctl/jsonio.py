"""JSON of the run formats with orjson: the fallback for what orjson does not take natively (shared by
the trace writer, :mod:`dloctl.loop.records`, and the bag recorder, :mod:`dloctl.bag.topics`)."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["json_default"]


def json_default(obj: Any) -> Any:
    """orjson's fallback: numpy arrays it does not take natively (non-contiguous, object dtype), numpy
    scalars, sets; anything else is written as its ``str`` (a status value of an unknown type must not
    cost the trace its line)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (set, frozenset)):
        return sorted(obj, key=str)
    return str(obj)
