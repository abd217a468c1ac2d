"""Where a report's runs came from and how to make them again: dloctl version, commit, overrides, command."""

from __future__ import annotations

import json
import shlex
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dloctl import __version__
from dloctl.sweep.paper import seed_ranges

__all__ = ["Provenance", "provenance_of", "git_commit"]


def git_commit(where: Path | None = None) -> str | None:
    """The commit of the git work tree holding ``where`` (default: this dloctl's source), with
    ``+changes`` when files differ from it; None outside a repository or without git."""
    where = where or Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(where), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                              text=True, timeout=5, check=False)
        if head.returncode != 0 or not head.stdout.strip():
            return None
        dirty = subprocess.run(["git", "-C", str(where), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("+changes" if dirty.returncode == 0 and dirty.stdout.strip() else "")


@dataclass
class Provenance:
    report_version: str  # the dloctl that built the report
    run_version: str | None  # the dloctl that ran the sweep (sweep.json), if recorded
    commit: str | None  # git commit of the dloctl that built the report (None: not a git checkout)
    run_commit: str | None  # ... of the one that ran the sweep, if sweep.json records it
    overrides: list[str] = field(default_factory=list)  # shared by every trial, as resolved by the sweep
    per_trial: str = ""  # what each trial sets on top (its seed, ...)
    command: str = ""  # re-runs the trials
    report_command: str = ""  # rebuilds this report from the run directories

    def lines(self) -> list[str]:
        out = [f"Report built by dloctl {self.report_version}" + (f", commit {self.commit}" if self.commit else "") + "."]
        if self.run_version or self.run_commit:
            out.append(f"Trials run by dloctl {self.run_version or '?'}" + (f", commit {self.run_commit}" if self.run_commit else "") + ".")
        out.append("Overrides of every trial: " + (" ".join(self.overrides) if self.overrides else "none") + "."
                   + (f" Per trial: {self.per_trial}." if self.per_trial else ""))
        if self.command:
            what = "this run" if self.command.startswith("dloctl run") else "the trials (into a new directory)"
            out.append(f"Re-run {what}: {self.command}")
        out.append(f"Rebuild this report: {self.report_command}")
        return out


def _battery_overrides(name: str) -> list[str] | None:
    from dloctl.errors import ConfigError
    from dloctl.sweep.battery import load_battery

    try:
        return list(load_battery(name).overrides)
    except (ConfigError, OSError):
        return None


def _hydra_overrides(run_dir: Path) -> list[str]:
    path = run_dir / ".hydra" / "overrides.yaml"
    try:
        from omegaconf import OmegaConf

        data = OmegaConf.to_container(OmegaConf.load(path))
    except Exception:  # noqa: BLE001  # a missing or unreadable file: no overrides known
        return []
    return [str(x) for x in data] if isinstance(data, list) else []


def _flatten(data: Any, prefix: str = "") -> list[str]:
    """``{"task": {"target": "points"}, "seed": 0}`` -> ``["task.target=points", "seed=0"]`` (lists as JSON)."""
    if isinstance(data, dict):
        return [item for k, v in data.items() for item in _flatten(v, f"{prefix}{k}.")]
    value = json.dumps(data, separators=(",", ":")) if isinstance(data, (list, dict)) else str(data)
    return [f"{prefix[:-1]}={value}"]


def _expand_trial(overrides: list[str], run_dir: Path) -> list[str]:
    """A sweep's trial selects its generated config with ``+trial=<name>`` (``battery_conf/<name>.yaml``
    beside the trial): replaced by the values it sets, so the command runs outside the sweep too."""
    out = []
    for o in overrides:
        name = o.partition("=")[2] if o.startswith("+trial=") else ""
        conf = run_dir.parent / "battery_conf" / "trial" / f"{name}.yaml"
        if not conf.is_file():
            conf = run_dir.parent / "battery_conf" / f"{name}.yaml"
        if name and conf.is_file():
            from omegaconf import OmegaConf

            out += _flatten(OmegaConf.to_container(OmegaConf.load(conf)))
        else:
            out.append(o)
    return out


def provenance_of(path: Path, meta: dict[str, Any], seeds: list[int], single_run: bool) -> Provenance:
    """From ``sweep.json`` (``meta``) and the run directories under ``path``."""
    q = shlex.quote
    prov = Provenance(__version__, meta.get("dloctl_version"), git_commit(), meta.get("commit"),
                      report_command=f"dloctl report {q(str(path))}")
    if single_run:
        prov.overrides = _expand_trial(_hydra_overrides(path), path)
        prov.command = " ".join(["dloctl run", *map(q, prov.overrides)]) if prov.overrides else ""
        prov.per_trial = ""
        return prov
    if not meta:
        return prov
    prov.overrides = [str(o) for o in meta.get("overrides", [])]
    battery = str(meta.get("battery", "?"))
    obj = meta.get("object")
    shared = _battery_overrides(battery)
    extra = [o for o in prov.overrides if o not in (shared or []) and o != f"object={obj}"]
    seed_text = seed_ranges(seeds).replace(" ", "")
    words = ["dloctl sweep", f"battery={battery}"] + ([f"object={obj}"] if obj else [])
    words += [f"seeds={seed_text}"] if seeds else []
    words += [*extra, *[str(x) for x in meta.get("launcher", [])], "--out", "NEW_DIR"]
    prov.command = " ".join(q(w) if w not in ("dloctl sweep",) else w for w in words)
    if meta.get("kind") == "repeatability":
        ref = (meta.get("reference") or {}).get("seed")
        prov.per_trial = (f"the target of reference seed {ref} (task.target=points) and that trial's initial gripper poses, "
                          "perturbed per seed (task.initial=poses); each trial's values are in battery_conf/")
    else:
        prov.per_trial = "its seed (battery_conf/<trial>.yaml); each trial's resolved config is <trial>/config.yaml"
    return prov
