"""The README's two commands in order on one venv: ``pip install .`` + ``dloctl run``, then ``pip install -e .``;
and what a fresh install's first real-time trial compiles.

A fresh venv gets dloctl installed from a copy of this repository's sources (so nothing is built inside
the checkout), first non-editable. Its numba cache is empty (a private XDG cache; the installed sources
have a new path), so its first trial compiles every kernel: that trial is a real-time one
(``clock=realtime`` on the simulated rod: the same estimator, Jacobian and law kernels as on real arms),
run through tests/compile_probe.py with the venv's interpreter, and numba must compile nothing once it
opens its devices (dloctl.warmup). Then the console script ``dloctl run`` runs on the warm cache, and the
same venv switches to an editable install and a fresh interpreter imports ``dloctl.rod``. Before the
numba cache moved out of the package, ``pip uninstall`` left ``site-packages/dloctl/**/__pycache__/
*.nbi|*.nbc`` behind, the folder became a namespace package shadowing the editable install, and the
import failed with "cannot import name 'RodModel' from 'dloctl.rod' (unknown location)". (One compile
of the whole kernel set serves both checks: it is the suite's longest step.)

To stay fast and offline the venv does not download dloctl's dependencies: it sees the test
interpreter's site-packages through symbolic links (every entry except dloctl's own distribution,
packages and editable hooks), and dloctl is installed ``--no-deps --no-build-isolation``. What is under
test — dloctl's files in the new venv's site-packages and what they write at run time — is real.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "dloctl", "plugins", "conf")  # what pyproject.toml's build reads
OWN_ENTRIES = ("dloctl", "dloctl_plugins", "dloctl_conf", "__editable__")  # the outer venv's dloctl install
NUMBA_CACHE_FILES = ("*.nbi", "*.nbc")


def _copy_sources(dst: Path) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info", *NUMBA_CACHE_FILES)
    for name in SOURCES:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dst / name, ignore=ignore)
        else:
            shutil.copy2(src, dst / name)


def _link_dependencies(deps: Path) -> None:
    """``deps/``: a link to every entry of this interpreter's site-packages except dloctl's own."""
    site = Path(sysconfig.get_paths()["purelib"])
    deps.mkdir()
    for entry in site.iterdir():
        if entry.name.startswith(OWN_ENTRIES) or entry.suffix == ".pth":
            continue
        (deps / entry.name).symlink_to(entry)


def _venv_site(venv: Path) -> Path:
    out = subprocess.run([str(venv / "bin" / "python"), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                         capture_output=True, text=True, check=True)
    return Path(out.stdout.strip())


def _run(cmd: list[str], cwd: Path, env: dict[str, str], timeout: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def _pip_install(venv: Path, *args: str, cwd: Path, env: dict[str, str]) -> None:
    # The test interpreter's pip, acting on the new venv (no ensurepip: faster, and no network).
    cmd = [sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "-q", "--no-deps", *args]
    done = _run(cmd, cwd, env, timeout=300)
    assert done.returncode == 0, f"{' '.join(cmd)} failed:\n{done.stdout}\n{done.stderr}"


@pytest.mark.long
def test_install_run_then_editable_in_one_venv_compiling_before_the_devices_open(tmp_path: Path) -> None:
    src, venv, work, cache_home = tmp_path / "src", tmp_path / "venv", tmp_path / "work", tmp_path / "xdg-cache"
    src.mkdir()
    work.mkdir()
    _copy_sources(src)
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    site = _venv_site(venv)
    _link_dependencies(tmp_path / "deps")
    (site / "_dloctl_test_deps.pth").write_text(f"{tmp_path / 'deps'}\n")

    # A user's environment: no NUMBA_CACHE_DIR of ours, a private XDG cache, nothing of the checkout on the path.
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "PYTHONPATH", "VIRTUAL_ENV")}
    env["XDG_CACHE_HOME"] = str(cache_home)
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"

    _pip_install(venv, str(src), cwd=work, env=env)
    installed = site / "dloctl"
    assert (installed / "rod" / "__init__.py").is_file(), "the non-editable install did not put dloctl in site-packages"

    # The first trial of the fresh install: real-time, with an empty cache (the warm-up compiles before the
    # devices open). Measured on this (loaded) machine without the warm-up: 27 of 96 compilations came after
    # the devices opened (the Jacobian's, the law's, the linear algebra's) and the first cycle took 56.1 s;
    # with it 0 of 97, first cycle 0.54 s. The estimator's t = 0 search runs before the loop on the set-up's
    # frame (ShapeStep.prepare): counted here, not timed (docs/franka.md, "First cycle").
    out, run_dir = tmp_path / "probe.json", tmp_path / "rt-run"
    probe_cmd = [str(venv / "bin" / "python"), str(Path(__file__).with_name("compile_probe.py")), str(out), "run",
                 "clock=realtime", "task.t0_search=auto", "task.max_iterations=5", "ui=none", "record=none",
                 f"hydra.run.dir={run_dir}"]
    proc = _run(probe_cmd, work, {**env, "PYTHONUNBUFFERED": "1"}, timeout=1800)
    assert "dloctl: compiling the rod kernels before the devices open (first run, ~30 s)..." in proc.stderr, proc.stderr[-2000:]
    probe = json.loads(out.read_text())
    assert probe["opened"] and len(probe["before"]) > 10, probe  # it did compile (the cache was empty), and the trial opened
    assert probe["after"] == [], probe["after"]
    assert probe["cycle0_searches"] == [0], probe  # cycle 0 of the real trial ran no t = 0 search (ShapeStep.prepare)
    rt_summary = json.loads((run_dir / "summary.json").read_text())
    assert rt_summary["iterations"] == 5, rt_summary

    cached = [p for pattern in NUMBA_CACHE_FILES for p in (cache_home / "dloctl" / "numba").rglob(pattern)]
    assert any(p.suffix == ".nbi" for p in cached), f"no numba index files under {cache_home}/dloctl/numba"
    in_package = [p for pattern in NUMBA_CACHE_FILES for p in installed.rglob(pattern)]
    assert not in_package, f"numba cache files inside the installed package: {in_package[:3]}"

    # the console script as a user types it (the cache now warm)
    run = _run([str(venv / "bin" / "dloctl"), "run", "ui=none", "task.max_iterations=5"], work, env, timeout=600)
    summaries = list((work / "runs").rglob("summary.json"))
    assert run.returncode == 3 and len(summaries) == 1, f"dloctl run: exit {run.returncode}\n{run.stdout}\n{run.stderr}"
    summary = json.loads(summaries[0].read_text())
    assert summary["iterations"] == 5 and summary["status"] == "not_converged", summary

    _pip_install(venv, "-e", str(src), cwd=work, env=env)
    probe = "import dloctl; from dloctl.rod import RodModel; print(dloctl.__file__)"
    imported = _run([str(venv / "bin" / "python"), "-c", probe], work, env, timeout=120)
    assert imported.returncode == 0, f"import after the editable reinstall failed:\n{imported.stderr}"
    assert Path(imported.stdout.strip()).resolve() == (src / "dloctl" / "__init__.py").resolve(), imported.stdout


def test_every_package_of_the_source_tree_is_in_the_install_list() -> None:
    """A non-editable install ships only pyproject.toml's ``packages``: a package missing there imports in
    the checkout (and the editable install) and fails everywhere else."""
    import tomllib

    root = Path(__file__).resolve().parents[1]
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(root).parts) for p in (root / "dloctl").rglob("__init__.py")}
    found |= {"dloctl_plugins" + "".join("." + x for x in p.parent.relative_to(root / "plugins").parts)
              for p in (root / "plugins").rglob("__init__.py")}
    assert found - listed == set()
