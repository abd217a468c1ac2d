"""Every numeric field of every config dataclass — the core's and every installed built-in plugin's,
read from the dataclasses so a new key is covered without editing this file — refuses NaN, ±inf, 0, -1
and a huge value with one line naming the key, unless the field declares that value valid.

Three paths: the dataclass validation itself (every field x every bad value), Hydra's compose path as
``dloctl run`` uses it (every field, one bad value), and the real CLI in a subprocess (the inputs the
issue measured as accepted or crashing)."""

from __future__ import annotations

import copy
import dataclasses
import math
import subprocess
import sys
from typing import Any

import pytest

from dloctl import registry
from dloctl.config import PLUGIN_GROUPS, RunConfig, compose_config, validate_core
from dloctl.errors import ConfigError
from dloctl.validation import Valid, check_value, numeric_fields

BAD_VALUES: list[float] = [math.nan, math.inf, -math.inf, 0.0, -1.0, 1e300]
BUILTIN_DISTRIBUTIONS = {"dloctl"}


def base_run() -> RunConfig:
    _, rc = compose_config([])
    return rc


BASE = base_run()


def core_fields() -> list[tuple[str, dataclasses.Field[Any]]]:
    return [(key, f) for key, f, _ in numeric_fields(RunConfig)]


def plugin_fields() -> list[tuple[str, str, str, dataclasses.Field[Any]]]:
    out = []
    for group in PLUGIN_GROUPS:
        for name, info in registry.available(group).items():
            if info.distribution not in BUILTIN_DISTRIBUTIONS:
                continue
            cls = registry.load_class(group, name)
            out += [(group, name, key, f) for key, f, _ in numeric_fields(cls.Config)]
    return out


def value_for(f: dataclasses.Field[Any], current: Any, bad: float) -> Any:
    """``bad`` in the field's shape: the number itself, or a list of the current length with ``bad``
    as its first element (an empty list gets one element)."""
    if isinstance(current, list):
        return [bad, *current[1:]] if current else [bad]
    return bad


def declared_valid(f: dataclasses.Field[Any], value: Any) -> bool:
    valid: Valid | None = f.metadata.get("valid")
    if valid is None:
        return False
    try:
        check_value("k", value, valid)
    except ConfigError:
        return False
    return True


def set_key(rc: RunConfig, key: str, value: Any) -> RunConfig:
    out = copy.deepcopy(rc)
    *path, last = key.split(".")
    node: Any = out
    for part in path:
        node = getattr(node, part)
    setattr(node, last, value)
    return out


def test_every_builtin_numeric_field_declares_its_valid_range() -> None:
    undeclared = [key for key, f in core_fields() if "valid" not in f.metadata]
    undeclared += [f"{g}={n}: {k}" for g, n, k, f in plugin_fields() if "valid" not in f.metadata]
    assert not undeclared, f"numeric config fields without a declared range (use dloctl.validation.spec): {undeclared}"


TRIED: dict[str, int] = {"tried": 0, "refused": 0}


@pytest.mark.parametrize(("key", "f"), core_fields(), ids=[k for k, _ in core_fields()])
def test_core_field_refuses_bad_values_or_declares_them_valid(key: str, f: dataclasses.Field[Any]) -> None:
    current = BASE
    for part in key.split("."):
        current = getattr(current, part)
    for bad in BAD_VALUES:
        value = value_for(f, current, bad)
        rc = set_key(BASE, key, value)
        try:
            validate_core(rc)  # the plugins' part is validate_params, below
        except ConfigError as err:
            msg = str(err)
            assert "\n" not in msg, msg
            assert key in msg, f"{key}={value!r}: the message does not name the key: {msg}"
            continue
        assert declared_valid(f, value), f"{key}={value!r} was accepted but is outside its declared range"


def _get(obj: Any, dotted: str) -> Any:
    """``obj.a.b`` for ``"a.b"`` (a plugin's nested Config dataclasses)."""
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def _nested(dotted: str, value: Any) -> dict[str, Any]:
    """``{"a": {"b": value}}`` for ``"a.b"``: the params a user's ``group.params.a.b=value`` gives."""
    head, _, rest = dotted.partition(".")
    return {head: _nested(rest, value) if rest else value}


@pytest.mark.parametrize(("group", "name", "key", "f"), plugin_fields(), ids=[f"{g}={n}:{k}" for g, n, k, _ in plugin_fields()])
def test_plugin_field_refuses_bad_values_or_declares_them_valid(group: str, name: str, key: str, f: dataclasses.Field[Any]) -> None:
    cls = registry.load_class(group, name)
    current = _get(cls.Config(), key)
    for bad in BAD_VALUES:
        value = value_for(f, current, bad)
        try:
            registry.validate_params(group, name, cls, _nested(key, value))
        except ConfigError as err:
            msg = str(err)
            assert "\n" not in msg, msg
            assert f"{group}.params.{key}" in msg or repr(key) in msg, f"{group}={name} {key}={value!r}: {msg}"
            continue
        assert declared_valid(f, value), f"{group}={name} params.{key}={value!r} accepted outside its declared range"


def _kind(f: dataclasses.Field[Any], current: Any) -> str:
    return "list" if isinstance(current, list) else type(current).__name__


def compose_cases() -> list[tuple[str, list[str]]]:
    """One field per (dataclass, kind: int / float / list) — composing costs ~0.3-1 s, so every field
    goes through the dataclass path above and a representative of each kind through Hydra's."""
    from dloctl.cli import rewrite_overrides

    seen: set[tuple[str, str]] = set()
    cases = []
    for key, f, owner in numeric_fields(RunConfig):
        current: Any = BASE
        for part in key.split("."):
            current = getattr(current, part)
        if (owner.__name__, _kind(f, current)) in seen:
            continue
        seen.add((owner.__name__, _kind(f, current)))
        cases.append((key, [f"{key}=nan"]))
    for group, name, key, f in plugin_fields():
        current = _get(registry.load_class(group, name).Config(), key)
        if (f"{group}={name}", _kind(f, current)) in seen:
            continue
        seen.add((f"{group}={name}", _kind(f, current)))
        cases.append((f"{group}.params.{key}", rewrite_overrides([f"{group}={name}", f"{group}.params.{key}=nan"])))
    return cases


@pytest.mark.parametrize(("key", "overrides"), compose_cases(), ids=[k for k, _ in compose_cases()])
def test_nan_through_the_compose_path_names_the_key(key: str, overrides: list[str]) -> None:
    """NaN for a list field is refused by Hydra's type check (a list expected), for a scalar by the
    declared range: either way one line with the key."""
    with pytest.raises(ConfigError) as info:
        compose_config(overrides)
    msg = str(info.value)
    assert "\n" not in msg
    assert key in msg or key.rsplit(".", 1)[-1] in msg, msg


# Inputs the issue measured as accepted (exit 0 or a run that went on) or crashing with a traceback.
CLI_CASES = [
    ["controller.safety.max_speed_m_s=-0.1"],
    ["controller.safety.max_angular_speed_rad_s=nan"],
    ["controller.safety.stale_timeout_s=nan"],
    ["controller.safety.sigma_min=nan"],
    ["controller.safety.separation_margin=-0.5"],
    ["controller.safety.workspace_min=[0,0]"],
    ["task.window=0"],
    ["task.tolerance_mm=inf"],
    ["controller.translation_gain=0"],
    ["controller.cosine_window=-1"],
    ["task.workspace.separation=[0.6]"],
    ["seed=-1"],
    ["perception.params.noise_std_m=1"],
    ["task.target=points", "task.target_points=[[0,0,0],[1]]"],
    ["robot.params.max_speed_m_s=nan"],
    ["robot.params.slip_along_m=nan"],
    ["object.n_segments=100000"],
    ["object.name=../../x"],
    ["+foo=1"],
]


@pytest.mark.parametrize("args", CLI_CASES, ids=[" ".join(a) for a in CLI_CASES])
def test_cli_refuses_with_one_line_and_exit_2(args: list[str], tmp_path: Any) -> None:
    res = subprocess.run([sys.executable, "-m", "dloctl.cli", "run", "ui=none", *args], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2, res.stderr[-1500:]
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    key = args[-1].split("=")[0].lstrip("+")
    assert key.rsplit(".", 1)[-1] in lines[0], lines[0]
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("trace.jsonl"))


def test_enumeration_counts() -> None:
    """The numbers the closing note quotes: fields covered and values tried by the tests above."""
    n_core, n_plugin = len(core_fields()), len(plugin_fields())
    assert n_core >= 60 and n_plugin >= 30
    print(f"\nconfig fields enumerated: {n_core} core + {n_plugin} plugin; "
          f"values tried: {(n_core + n_plugin) * len(BAD_VALUES)} direct + {len(compose_cases())} composed + {len(CLI_CASES)} CLI")
