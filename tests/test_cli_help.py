"""``dloctl --version``, ``dloctl plugins --help`` and the run-specific ``dloctl run --help``; Hydra's own
flags on ``dloctl run`` are refused with one line and exit 2."""

from __future__ import annotations

import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dloctl import cli

DLOCTL = [sys.executable, "-m", "dloctl.cli"]
ENV = {**os.environ, "NUMBA_CACHE_DIR": os.environ.get("NUMBA_CACHE_DIR", "/tmp/numba-cache")}


def dloctl(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*DLOCTL, *args], cwd=cwd, capture_output=True, text=True, timeout=120, env=ENV)


def test_version_prints_the_installed_distribution_version(tmp_path):
    res = dloctl("--version", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"dloctl {importlib.metadata.version('dloctl')}"


def test_plugins_help(tmp_path):
    res = dloctl("plugins", "--help", cwd=tmp_path)
    assert res.returncode == 0 and res.stdout.startswith("usage: dloctl plugins"), (res.stdout, res.stderr)
    res = dloctl("plugins", "extra", cwd=tmp_path)
    assert res.returncode == 2 and res.stderr.strip() == "dloctl: error: dloctl plugins takes no arguments, got 'extra'"


def test_run_help_is_run_specific(tmp_path):
    from dloctl.registry import available

    res = dloctl("run", "--help", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    text = res.stdout
    assert text.startswith("usage: dloctl run ")
    assert "sweep     run a battery" not in text  # not the top-level usage
    groups = {}
    for line in text.split("config groups", 1)[1].split("\n\n", 1)[0].splitlines()[1:]:
        name, options = line.split(None, 1)
        groups[name] = options.split(", ")
    assert set(groups) == set(cli.CONFIG_GROUPS)
    for group, options in groups.items():
        assert not any(o.startswith("_") for o in options), (group, options)  # no internal _plugin option
        assert set(options) >= {o for o in cli.group_options(group) if not o.startswith("_")}
        if group in cli.PLUGIN_GROUPS:
            assert set(options) >= set(available(group)), group  # installed plugins without a YAML file too
    for key, _ in cli.COMMON_KEYS:
        assert f"  {key} " in text
    for _, typed, what in cli.TUI_KEYS:
        assert f"  {typed:8s} {what}" in text
    for code in ("0 ", "2 ", "3 ", "1 ", "130 "):
        assert f"\n  {code}" in text
    assert "interrupted" in text and "-h/--help" in text


def test_tui_keys_in_help_match_the_apps_bindings():
    from dloctl.tui.app import TrialApp

    # a binding without a description is no key of its own (the steering keys' "ended" fallback once over)
    bindings = {(b.key, b.description) for b in TrialApp.BINDINGS if b.description}
    assert {(key, what) for key, _, what in cli.TUI_KEYS} == bindings


def test_common_keys_in_help_exist_in_the_composed_config():
    from omegaconf import OmegaConf

    from dloctl.config import compose_config

    cfg, _ = compose_config([])
    for key, _ in cli.COMMON_KEYS:
        if key.startswith("hydra.") or "<key>" in key:
            head = key.split(".")[0]
            assert head == "hydra" or head in cli.PLUGIN_GROUPS, key
            continue
        assert OmegaConf.select(cfg, key, default="__missing__") != "__missing__", key


@pytest.mark.parametrize(
    "args",
    [["--cfg", "job"], ["--cfg=job"], ["--info"], ["-m", "seed=1,2"], ["--multirun"], ["--run"], ["-c", "job"],
     ["--shell-completion"], ["--config-dir=/tmp"], ["seed=1,2"], ["seed=range(3)"]],
)
def test_hydra_flags_and_sweeps_on_run_are_one_line_exit_2(tmp_path, args):
    res = dloctl("run", "ui=none", *args, cwd=tmp_path)
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert res.returncode == 2, (res.returncode, res.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith("dloctl: error: "), res.stderr
    assert ("not the option" in lines[0]) or ("is a sweep" in lines[0])
    assert not (tmp_path / "runs").exists()  # nothing ran


@pytest.mark.parametrize("command, synopsis", [("twin", "usage: dloctl twin object="), ("calibrate", "usage: dloctl calibrate robot=franka")])
@pytest.mark.parametrize("flag", ["--help", "-h"])
def test_twin_and_calibrate_help_print_usage_exit_0(tmp_path, command, synopsis, flag):
    res = dloctl(command, flag, cwd=tmp_path)
    assert res.returncode == 0, (res.returncode, res.stderr)
    assert res.stdout.startswith(synopsis), res.stdout[:300]
    assert "``" not in res.stdout and res.stderr == ""  # plain text, nothing refused
    assert not (tmp_path / "runs").exists()  # help starts no cell


def test_run_help_names_target_file(tmp_path):
    res = dloctl("run", "--help", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    line = next(ln for ln in res.stdout.splitlines() if ln.lstrip().startswith("task.target "))
    assert "file (task.target_file=PATH)" in line
    assert "  task.target_file " in res.stdout
    assert "dloctl run task.target=file task.target_file=" in res.stdout  # the example, as the README has it


def test_capture_target_usage_says_it_writes_json(tmp_path):
    res = dloctl("--help", cwd=tmp_path)
    line = next(ln for ln in res.stdout.splitlines() if ln.lstrip().startswith("capture-target"))
    assert "OUT.yaml" not in line and "OUT.json" in line and "JSON" in line, line
