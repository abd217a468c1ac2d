"""Declared valid ranges for config dataclass fields, and the one function that checks them.

Every field of every config dataclass (the core's in :mod:`dloctl.config`, each plugin's ``Config``)
declares what is valid next to its default::

    @dataclass
    class MyConfig:
        rate_hz: float = spec(100.0, gt=0, le=1e4, unit="Hz")
        mode: Mode = spec(Mode.fast)                       # an Enum: Hydra checks the choices
        box: list[float] = spec([0.0, 0.0, 0.0], length=3)  # elementwise range and a fixed length

:func:`check_dataclass` walks an instance (nested dataclasses included) and raises one
:class:`~dloctl.errors.ConfigError` naming the first bad key, its value and what would be valid. A
numeric field without a declaration is still checked: it must be finite (NaN and ±inf are never a
sensible parameter; a third-party plugin gets that much for free). This module imports nothing heavy
(no Hydra, no numba): plugins import it for ``spec``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

from dloctl.errors import ConfigError

__all__ = ["Valid", "spec", "check_dataclass", "check_value", "describe", "numeric_fields", "SAFE_NAME"]

# A name that becomes a path component of a run directory: letters, digits, '_', '-', '.', not
# starting with '.', at most 64 characters (so ``object.name=../../x`` cannot leave runs/).
SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}")


@dataclass(frozen=True)
class Valid:
    """What a field accepts. Bounds apply to the number, or to every element of a list.

    ``finite``: NaN and ±inf refused (default). ``length``: exact list length; ``min_length`` /
    ``max_length``: bounds on it. ``pattern``: a string field's full match. ``ordered``: a list must be
    non-decreasing (ranges like [lo, hi]). ``why``: appended to the message (what a value means).
    """

    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    lt: float | None = None
    finite: bool = True
    length: int | None = None
    min_length: int | None = None
    max_length: int | None = None
    pattern: str | None = None
    ordered: bool = False
    why: str = ""
    unit: str = ""


def spec(default: Any, *, ge: float | None = None, gt: float | None = None, le: float | None = None,
         lt: float | None = None, finite: bool = True, length: int | None = None, min_length: int | None = None,
         max_length: int | None = None, pattern: str | None = None, ordered: bool = False, why: str = "",
         unit: str = "") -> Any:
    """A dataclass field with default ``default`` (lists are copied per instance) and its valid range."""
    valid = Valid(ge, gt, le, lt, finite, length, min_length, max_length, pattern, ordered, why, unit)
    meta = {"valid": valid}
    if isinstance(default, (list, dict)):
        value = default
        return dataclasses.field(default_factory=lambda: type(value)(value), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() and abs(v) < 1e16 else f"{v:g}"


def describe(valid: Valid) -> str:
    """Human wording of a :class:`Valid`, e.g. ``a number in (0, 1]``."""
    parts: list[str] = []
    lo = "(" + _num(valid.gt) if valid.gt is not None else "[" + _num(valid.ge) if valid.ge is not None else None
    hi = _num(valid.lt) + ")" if valid.lt is not None else _num(valid.le) + "]" if valid.le is not None else None
    if lo and hi:
        parts.append(f"in {lo}, {hi}")
    elif lo:
        parts.append(f"> {_num(valid.gt)}" if valid.gt is not None else f">= {_num(valid.ge)}")  # type: ignore[arg-type]
    elif hi:
        parts.append(f"< {_num(valid.lt)}" if valid.lt is not None else f"<= {_num(valid.le)}")  # type: ignore[arg-type]
    text = ("finite " if valid.finite and not parts else "") + ("number " + " ".join(parts) if parts else "number")
    if valid.unit:
        text += f" [{valid.unit}]"
    return text


def _bad_number(x: Any, valid: Valid) -> bool:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return True
    if isinstance(x, float) and math.isnan(x):
        return True
    if valid.finite and not math.isfinite(x):
        return True
    if valid.ge is not None and not x >= valid.ge:
        return True
    if valid.gt is not None and not x > valid.gt:
        return True
    if valid.le is not None and not x <= valid.le:
        return True
    return valid.lt is not None and not x < valid.lt


def check_value(key: str, value: Any, valid: Valid) -> None:
    """Raise ConfigError if ``value`` is not what ``valid`` accepts (numbers, lists of numbers, strings)."""
    why = f" ({valid.why})" if valid.why else ""
    if isinstance(value, str) or valid.pattern is not None:
        if valid.pattern is not None and not (isinstance(value, str) and re.fullmatch(valid.pattern, value)):
            raise ConfigError(f"{key} must be {valid.why or 'a string matching ' + repr(valid.pattern)}, got {value!r}")
        return
    if isinstance(value, Sequence):
        items = list(value)
        n = len(items)
        if valid.length is not None and n != valid.length:
            raise ConfigError(f"{key} must have {valid.length} elements{why}, got {value!r}")
        if valid.min_length is not None and n < valid.min_length:
            raise ConfigError(f"{key} must have at least {valid.min_length} elements{why}, got {value!r}")
        if valid.max_length is not None and n > valid.max_length:
            raise ConfigError(f"{key} must have at most {valid.max_length} elements{why}, got {n} elements")
        for i, x in enumerate(items):
            if isinstance(x, Sequence) and not isinstance(x, str):
                raise ConfigError(f"{key}[{i}] must be a number, got {x!r}")
            if _bad_number(x, valid):
                raise ConfigError(f"{key}[{i}] must be a {describe(valid)}{why}, got {x!r}")
        if valid.ordered and any(b < a for a, b in zip(items, items[1:], strict=False)):
            raise ConfigError(f"{key} must be in increasing order (lo, hi){why}, got {value!r}")
        return
    if isinstance(value, (bool, Enum)):
        return
    if _bad_number(value, valid):
        raise ConfigError(f"{key} must be a {describe(valid)}{why}, got {value!r}")


_FINITE = Valid()


def _check_any(key: str, value: Any) -> None:
    """Undeclared fields: numbers (and lists of numbers) must be finite."""
    if isinstance(value, (bool, str, Enum)) or value is None:
        return
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{key} must be a finite number, got {value!r}")
    if isinstance(value, (list, tuple)):
        for i, x in enumerate(value):
            _check_any(f"{key}[{i}]", x)
    if isinstance(value, dict):
        for k, x in value.items():
            _check_any(f"{key}.{k}", x)


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    """typing.get_type_hints of a dataclass, cached (resolving string annotations costs ~50 us)."""
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def check_dataclass(obj: Any, prefix: str) -> None:
    """Check every field of the dataclass instance ``obj`` (recursively) against its declaration;
    ``prefix`` is the config path shown in messages (``controller``, ``robot.params``)."""
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = f"{prefix}.{f.name}" if prefix else f.name
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            check_dataclass(value, key)
            continue
        t = hints.get(f.name)
        if isinstance(t, type) and issubclass(t, Enum):
            choices = [m.value for m in t]
            if value not in choices:
                raise ConfigError(f"{key} must be one of {', '.join(map(str, choices))}, got {value!r}")
            continue
        valid = f.metadata.get("valid")
        if valid is None:
            _check_any(key, value)
        else:
            check_value(key, value, valid)


def numeric_fields(cls: type, prefix: str = "") -> list[tuple[str, dataclasses.Field[Any], type]]:
    """(key, field, owning class) of every numeric or list-of-numbers field of the dataclass ``cls``,
    nested dataclasses included (for tests that enumerate the configuration)."""
    out: list[tuple[str, dataclasses.Field[Any], type]] = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        t = hints.get(f.name)
        if isinstance(t, type) and dataclasses.is_dataclass(t):
            out += numeric_fields(t, key)
            continue
        origin = typing.get_origin(t)
        args = typing.get_args(t)
        if t in (int, float) or (origin is list and args and args[0] in (int, float)):
            out.append((key, f, cls))
    return out

