"""The commands layer (dloctl.commands, docs/architecture.md): plugin commands come through the
entry-point group ``dloctl.command`` (a third party's exactly as the Franka ``recover``), and the
import graph of dloctl has no cycle other than the exceptions .importlinter names."""

from __future__ import annotations

import configparser
import os
import subprocess
import sys
from pathlib import Path

import grimp
import pytest
from loop_helpers import plugin_site

from dloctl import cli, commands

ROOT = Path(__file__).resolve().parents[1]
DLOCTL = [sys.executable, "-m", "dloctl.cli"]
ENV = {**os.environ, "NUMBA_CACHE_DIR": os.environ.get("NUMBA_CACHE_DIR", "/tmp/numba-cache")}

HELLO = '''
import sys

def main(args):
    if "--help" in args:
        print("usage: dloctl hello [NAME]")
        return 0
    print("hello " + (args[0] if args else "world"))
    return 4 if "--fail" in args else 0
'''


def command_site(root: Path, module: str, source: str, entries: list[str]) -> dict[str, str]:
    """An installed distribution without pip whose ``[dloctl.command]`` group declares ``entries`` (e.g.
    ``"hello = hello_cmd:main"``): tests/loop_helpers.py's plugin_site for that group."""
    return plugin_site(root, module, source, "\n".join(entries), ENV, group="dloctl.command")


def dloctl(*args: str, cwd: Path, env: dict[str, str] = ENV) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*DLOCTL, *args], cwd=cwd, capture_output=True, text=True, timeout=120, env=env)


def test_a_third_party_command_is_listed_and_run(tmp_path: Path) -> None:
    env = command_site(tmp_path, "hello_cmd", HELLO, ["hello = hello_cmd:main"])
    listed = dloctl("--help", cwd=tmp_path, env=env)
    assert listed.returncode == 0
    line = next(x for x in listed.stdout.splitlines() if x.startswith("  hello "))
    assert "hello_cmd:main" in line and "hello-cmd 0.1" in line
    assert listed.stdout.index("  calibrate ") < listed.stdout.index("  hello ") < listed.stdout.index("options:")
    ran = dloctl("hello", "cable", cwd=tmp_path, env=env)
    assert (ran.returncode, ran.stdout) == (0, "hello cable\n")
    assert dloctl("hello", "--fail", cwd=tmp_path, env=env).returncode == 4  # its own exit code is dloctl's
    assert dloctl("hello", "--help", cwd=tmp_path, env=env).stdout == "usage: dloctl hello [NAME]\n"
    unknown = dloctl("nope", cwd=tmp_path, env=env)
    assert unknown.returncode == cli.EXIT_USAGE
    assert unknown.stderr.strip().endswith("replay, twin, calibrate, hello, recover")  # built-ins, then plugins by name


def test_without_the_distribution_the_command_is_unknown(tmp_path: Path) -> None:
    res = dloctl("hello", cwd=tmp_path)
    assert res.returncode == cli.EXIT_USAGE
    assert "unknown command 'hello'" in res.stderr and "hello" not in dloctl("--help", cwd=tmp_path).stdout


def test_a_broken_plugin_command_is_one_line_not_a_traceback(tmp_path: Path) -> None:
    env = command_site(tmp_path, "broken_cmd", "raise ImportError('no SDK here')\n", ["broken = broken_cmd:main"])
    assert "  broken " in dloctl("--help", cwd=tmp_path, env=env).stdout  # listing imports nothing
    res = dloctl("broken", cwd=tmp_path, env=env)
    assert res.returncode == cli.EXIT_USAGE
    assert "Traceback" not in res.stderr
    assert res.stderr.strip() == ("dloctl: error: command 'broken' (broken_cmd:main, from broken-cmd) failed to import: "
                                  "no SDK here")


def test_a_plugin_cannot_take_a_builtin_name(tmp_path: Path) -> None:
    env = command_site(tmp_path, "thief_cmd", "def main(args):\n    print('stolen')\n    return 0\n",
                       ["run = thief_cmd:main", "export = thief_cmd:main"])
    help_text = dloctl("--help", cwd=tmp_path, env=env).stdout
    assert "thief_cmd" not in help_text
    res = dloctl("export", "--help", cwd=tmp_path, env=env)
    assert res.returncode == 0 and "stolen" not in res.stdout and "usage: dloctl export" in res.stdout


def test_recover_comes_from_the_entry_point_group(tmp_path: Path) -> None:
    """The Franka recovery is registered in pyproject.toml's [dloctl.command]; the core imports no plugin."""
    info = commands.plugin_commands()["recover"]
    assert info.value == "dloctl_plugins.robots.franka_cli:recover_main"
    res = dloctl("recover", "--help", cwd=tmp_path)
    assert res.returncode == 0 and res.stdout.startswith("usage: dloctl recover")
    assert "  recover " in dloctl("--help", cwd=tmp_path).stdout
    graph = grimp.build_graph("dloctl", "dloctl_plugins", exclude_type_checking_imports=True)
    into_plugins = [(m, i) for m in graph.modules if m.split(".")[0] == "dloctl"
                    for i in graph.find_modules_directly_imported_by(m) if i.split(".")[0] == "dloctl_plugins"]
    assert into_plugins == []


def test_builtin_commands_resolve_to_callables(tmp_path: Path) -> None:
    """Every built-in's "module:function" imports and is a callable (a typo would surface only when a user
    types the command). In a subprocess: the TUI's command imports textual."""
    code = "from dloctl import commands\nfor n in commands.BUILTIN:\n    commands.load(n)\nprint(len(commands.BUILTIN))"
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120, env=ENV)
    assert (res.returncode, res.stdout) == (0, f"{len(commands.BUILTIN)}\n"), res.stderr
    with pytest.raises(KeyError):
        commands.load("no-such-command")


def _ignored_imports() -> set[tuple[str, str]]:
    parser = configparser.ConfigParser()
    parser.read(ROOT / ".importlinter", encoding="utf-8")
    lines = parser["importlinter:contract:layers"].get("ignored_imports", "").splitlines()
    pairs = [tuple(x.strip() for x in line.split("->")) for line in lines if "->" in line]
    return {(a, b) for a, b in pairs}


def _component(module: str) -> str:
    return ".".join(module.split(".")[:2])


def _cycles(edges: set[tuple[str, str]]) -> list[set[str]]:
    """Strongly connected components of more than one node (Tarjan's algorithm)."""
    graph: dict[str, set[str]] = {}
    for a, b in edges:
        graph.setdefault(a, set()).add(b)
        graph.setdefault(b, set())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            part = set()
            while (w := stack.pop()) != v:
                part.add(w)
            part.add(v)
            if len(part) > 1:
                found.append(part)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_cycle_between_dloctls_packages_but_the_named_exceptions() -> None:
    """Package level (dloctl.<child>): with .importlinter's ignored imports left out, the graph is acyclic
    (lint-imports checks the layers; this checks that no cycle hides inside one layer's siblings), and
    every ignored import still exists (a stale exception is deleted, not kept)."""
    graph = grimp.build_graph("dloctl", exclude_type_checking_imports=True)
    direct = {(m, i) for m in graph.modules for i in graph.find_modules_directly_imported_by(m)}
    ignored = _ignored_imports()
    assert ignored <= direct, f"stale ignored imports in .importlinter: {sorted(ignored - direct)}"
    def packages(pairs: set[tuple[str, str]]) -> set[tuple[str, str]]:
        return {(_component(a), _component(b)) for a, b in pairs if _component(a) != _component(b)}
    assert _cycles(packages(direct - ignored)) == []
    assert _cycles({("a", "b"), ("b", "c"), ("c", "a"), ("c", "d")}) == [{"a", "b", "c"}]  # the finder finds one
