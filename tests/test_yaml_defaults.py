"""One source of truth for defaults: the dataclasses. The YAML files select and comment.

Every value in a YAML file of ``conf/`` is compared with the default of the dataclass field it sets:
``ControllerConfig``/``TaskConfig`` (and their nested ``safety``/``workspace``) for the core groups,
``RunConfig`` for ``conf/config.yaml``'s top-level keys, and each plugin's own ``Config`` (found by the
file's ``name`` through the group's entry points) for ``params``. A value that differs from the default
must say why on its own line, in a comment starting ``# differs from default:`` followed by the reason;
a value equal to the default must not carry that comment (a stale mark). ``name`` keys are the option's
identity and must equal the file's stem.

Objects (``conf/object/``) are data, not defaults: each file describes one physical object, so its
values differ from ``ObjectConfig``'s placeholders by nature. They are exempt from the mark; instead each
object file must begin with a comment saying where its values come from. Batteries (``conf/battery/``)
are experiment definitions with no dataclass of their own and are not checked here.
"""

from __future__ import annotations

import dataclasses
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import pytest
import yaml
from omegaconf import OmegaConf

from dloctl.config import ControllerConfig, RunConfig, TaskConfig

CONF = Path(__file__).resolve().parents[1] / "conf"
MARK = "# differs from default:"
CORE_SCHEMAS: dict[str, type] = {"controller": ControllerConfig, "task": TaskConfig}
PLUGIN_GROUPS = ("perception", "estimator", "jacobian", "robot")
SKIPPED_KEYS = ("defaults", "hydra")  # Hydra's own keys, not config values


def _key_lines(path: Path) -> dict[tuple[str, ...], int]:
    """Key path -> 0-based line of the key in ``path`` (from the YAML node tree, so comments do not matter)."""
    lines: dict[tuple[str, ...], int] = {}

    def walk(node: yaml.Node, prefix: tuple[str, ...]) -> None:
        if isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                lines[(*prefix, key.value)] = key.start_mark.line
                walk(value, (*prefix, key.value))

    walk(yaml.compose(path.read_text()), ())
    return lines


def _defaults(schema: type) -> dict[str, Any]:
    """Field name -> default value, nested dataclasses as dicts (the instance made with no arguments)."""
    instance = schema()
    return {f.name: _plain(getattr(instance, f.name)) for f in dataclasses.fields(schema)}


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    return value


def _plugin_schema(group: str, name: str) -> type:
    found = entry_points(group=f"dloctl.{group}").select(name=name)
    assert found, f"conf/{group}/{name}.yaml: no plugin {name!r} in entry-point group dloctl.{group}"
    return next(iter(found)).load().Config


def _differences(values: dict[str, Any], defaults: dict[str, Any], prefix: tuple[str, ...]) -> tuple[list[tuple[str, ...]], list[tuple[str, ...]], list[str]]:
    """(keys differing from the default, keys equal to it, unknown keys) of ``values``, recursively."""
    differ: list[tuple[str, ...]] = []
    equal: list[tuple[str, ...]] = []
    unknown: list[str] = []
    for key, value in values.items():
        path = (*prefix, key)
        if key not in defaults:
            unknown.append(".".join(path))
        elif isinstance(value, dict) and isinstance(defaults[key], dict):
            d, e, u = _differences(value, defaults[key], path)
            differ, equal, unknown = differ + d, equal + e, unknown + u
        elif value == defaults[key]:
            equal.append(path)
        else:
            differ.append(path)
    return differ, equal, unknown


def _cases() -> list[tuple[Path, type, tuple[str, ...]]]:
    """(file, schema, key prefix under which the schema's fields live) for every checked YAML file."""
    cases: list[tuple[Path, type, tuple[str, ...]]] = [(CONF / "config.yaml", RunConfig, ())]
    for group, schema in CORE_SCHEMAS.items():
        cases += [(p, schema, ()) for p in sorted((CONF / group).glob("*.yaml"))]
    for group in PLUGIN_GROUPS:
        for p in sorted((CONF / group).glob("*.yaml")):
            if p.stem != "_plugin":  # the fallback for plugins without a file: name ???, no params
                cases.append((p, _plugin_schema(group, p.stem), ("params",)))
    return cases


def _check(path: Path, schema: type, prefix: tuple[str, ...]) -> list[str]:
    """Problems of one file, one line each (empty: the file agrees with its dataclass)."""
    text = path.read_text().splitlines()
    lines = _key_lines(path)
    loaded = OmegaConf.to_container(OmegaConf.load(path))  # Hydra's own YAML reading (1e-3 is a float)
    assert isinstance(loaded, dict)
    rel = path.relative_to(CONF)
    problems: list[str] = []
    if "name" in loaded and path.name != "config.yaml" and loaded["name"] != path.stem:
        problems.append(f"conf/{rel}: name {loaded['name']!r} is not the file's stem {path.stem!r}")
    values: Any = loaded
    for part in prefix:
        values = values.get(part) or {}
    if prefix == ():
        values = {k: v for k, v in values.items() if k not in (*SKIPPED_KEYS, "name")}
    differ, equal, unknown = _differences(values, _defaults(schema), prefix)
    problems += [f"conf/{rel}: {key} is not a field of {schema.__name__}" for key in unknown]
    for key in differ:
        line = text[lines[key]]
        reason = line.partition(MARK)[2].strip()
        if not reason:
            problems.append(f"conf/{rel}:{lines[key] + 1}: {'.'.join(key)} differs from {schema.__name__}'s default without '{MARK} <why>'")
    for key in equal:
        if MARK in text[lines[key]]:
            problems.append(f"conf/{rel}:{lines[key] + 1}: {'.'.join(key)} equals {schema.__name__}'s default but is marked '{MARK}'")
    return problems


@pytest.mark.parametrize(("path", "schema", "prefix"), [pytest.param(*case, id=str(case[0].relative_to(CONF))) for case in _cases()])
def test_yaml_values_differ_from_dataclass_defaults_only_with_a_reason(path: Path, schema: type, prefix: tuple[str, ...]) -> None:
    assert _check(path, schema, prefix) == []


@pytest.mark.parametrize("path", sorted((CONF / "object").glob("*.yaml")), ids=lambda p: p.name)
def test_object_files_say_where_their_values_come_from(path: Path) -> None:
    first = path.read_text().splitlines()[0]
    assert first.startswith("# ") and len(first) > 20, f"conf/object/{path.name}: begin with a comment giving the object's sources"
    assert yaml.safe_load(path.read_text())["name"] == path.stem


def test_the_check_catches_an_unmarked_difference_and_a_stale_mark(tmp_path: Path) -> None:
    """Control: the checker itself reports what it must (a file outside conf/ cannot hide in the listing)."""
    bad = tmp_path / "default.yaml"
    bad.write_text("gain: 0.07\ndamping: 1.0e-3  # differs from default: not really\nsafety:\n  sigma_min: 1.0e-5  # differs from default: tighter\n")
    global CONF
    saved, CONF = CONF, tmp_path
    try:
        problems = _check(bad, ControllerConfig, ())
    finally:
        CONF = saved
    assert len(problems) == 2, problems
    assert "gain differs" in problems[0] and "damping equals" in problems[1]
