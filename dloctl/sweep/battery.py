"""Batteries: named sets of trials (``conf/battery/*.yaml``), loaded and type-checked.

A battery is not a group of the run config: it is read by ``dloctl sweep``, which turns it into one
Hydra multirun. Each trial is one seed; what a trial sets beyond the shared overrides (its seed, a
fixed target, perturbed initial poses, per-trial values) is written as a small generated config that
the multirun selects with ``+trial=<name>`` (Hydra's "experiment" pattern), so any launcher runs it.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from dloctl.errors import ConfigError

__all__ = [
    "BatteryConfig",
    "PerturbationConfig",
    "TrialSettings",
    "KINDS",
    "battery_dir",
    "battery_names",
    "load_battery",
    "parse_seeds",
    "MAX_TRIALS",
    "MAX_SEED",
]

KINDS = ("seeds", "repeatability")
MAX_TRIALS = 10_000  # trials per battery (per sweep command): the plan, the configs and the launcher's job list stay small
MAX_SEED = 2**32 - 1  # numpy's classic seed range; a trial's seed selects its random target and initial shape


@dataclass
class PerturbationConfig:
    """Repeatability: how far each trial's initial gripper poses are moved from the reference trial's
    (uniform within a ball), like the paper's initial shapes set by hand, slightly different each time."""

    translation_m: float = 0.02
    rotation_rad: float = 0.1


@dataclass
class TrialSettings:
    """Config values for one seed only, as ``dotted.key: value`` (e.g. a longer timeout for seed 7)."""

    seed: int = 0
    values: dict[str, Any] = field(default_factory=dict)


@dataclass
class BatteryConfig:
    """A battery: the trials of one experiment, run on one object per sweep.

    ``kind``: ``seeds`` (one trial per seed: random attainable target and initial shape) or
    ``repeatability`` (the target of trial ``reference_seed`` for every trial, the initial gripper
    poses of that trial perturbed by ``initial_perturbation``, a different perturbation per seed).
    Seeds are ``seeds`` if given, else ``first_seed`` .. ``first_seed + trials - 1``.
    """

    description: str = ""
    kind: str = "seeds"
    overrides: list[str] = field(default_factory=list)  # run overrides shared by every trial
    objects: list[str] = field(default_factory=list)  # objects used when the command gives none
    seeds: list[int] = field(default_factory=list)
    first_seed: int = 0
    trials: int = 0
    reference_seed: int = 0
    initial_perturbation: PerturbationConfig = field(default_factory=PerturbationConfig)
    trial_settings: list[TrialSettings] = field(default_factory=list)
    # named variants, each run as a sweep of its own (``<battery>-<case>_<object>``) with the battery's
    # overrides plus the case's, on the same seeds: e.g. one model error per case (battery=robustness)
    cases: dict[str, list[str]] = field(default_factory=dict)
    # hardware-in-the-loop: each trial runs, one at a time, against its own ``dloctl twin`` (the object,
    # the task and the trial's seed, plus ``twin_args``) with the twin's ``dloctl run`` overrides (robot,
    # perception, target file) after the battery's; needs the franka extra (franky, franky-sim)
    twin: bool = False
    twin_args: list[str] = field(default_factory=list)  # e.g. [--faults, "occlusion=1,drop=0.01", --nominal]
    name: str = ""  # filled from the file name

    def case_batteries(self, only: list[str] | None = None) -> list[BatteryConfig]:
        """One battery per case (named ``<battery>-<case>``, the case's overrides after the battery's),
        or ``[self]`` without cases; ``only``: these cases, in this order. Raises ConfigError."""
        if not self.cases:
            if only:
                raise ConfigError(f"battery {self.name!r} has no cases; drop case=")
            return [self]
        names = list(only) if only else list(self.cases)
        unknown = [n for n in names if n not in self.cases]
        if unknown:
            raise ConfigError(f"battery {self.name!r} has no case {unknown[0]!r}; valid: {', '.join(self.cases)}")
        return [replace(self, name=f"{self.name}-{n}", overrides=[*self.overrides, *self.cases[n]], cases={},
                        description=f"{self.description} [case {n}]") for n in names]

    def seed_list(self) -> list[int]:
        return list(self.seeds) if self.seeds else list(range(self.first_seed, self.first_seed + self.trials))

    def settings_for(self, seed: int) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for ts in self.trial_settings:
            if ts.seed == seed:
                out.update(ts.values)
        return out


def battery_dir() -> Path:
    from dloctl.services import conf_dir

    return conf_dir() / "battery"


def battery_names() -> list[str]:
    return sorted(p.stem for p in battery_dir().glob("*.yaml"))


def load_battery(name_or_path: str) -> BatteryConfig:
    """A battery by name (``conf/battery/NAME.yaml``) or by path to a YAML file. Raises ConfigError."""
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = battery_dir() / f"{name_or_path}.yaml"
        if not path.is_file():
            valid = ", ".join(battery_names())
            raise ConfigError(f"unknown battery {name_or_path!r}; valid: {valid} (or a path to a .yaml file)")
    elif not path.is_file():
        raise ConfigError(f"battery file {str(path)!r} does not exist")
    try:
        raw = OmegaConf.load(path)
        merged = OmegaConf.merge(OmegaConf.structured(BatteryConfig), raw)
        battery: BatteryConfig = OmegaConf.to_object(merged)  # type: ignore[assignment]  # schema is BatteryConfig
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or "?"
        msg = str(err).splitlines()[0]
        raise ConfigError(f"battery {str(path)!r}: bad key {key!r}: {msg}") from None
    battery.name = battery.name or path.stem
    _check(battery, path)
    return battery


def _check(b: BatteryConfig, path: Path) -> None:
    where = f"battery {str(path)!r}"
    if b.kind not in KINDS:
        raise ConfigError(f"{where}: kind must be one of {', '.join(KINDS)}, got {b.kind!r}")
    # sizes first: seed_list() expands trials: N, which must not be allowed to exhaust memory
    if b.trials < 0 or b.trials > MAX_TRIALS or len(b.seeds) > MAX_TRIALS:
        raise ConfigError(f"{where}: trials must be 0..{MAX_TRIALS} and seeds: at most {MAX_TRIALS} values, "
                          f"got trials: {b.trials} and {len(b.seeds)} seeds")
    bad = [s for s in [*b.seeds, b.first_seed, b.reference_seed] if not 0 <= s <= MAX_SEED]
    if bad or (not b.seeds and b.trials and b.first_seed + b.trials - 1 > MAX_SEED):
        raise ConfigError(f"{where}: seeds (seeds, first_seed, reference_seed, first_seed + trials - 1) must be "
                          f"0..{MAX_SEED}, got {bad[0] if bad else b.first_seed + b.trials - 1}")
    if not b.seed_list():
        raise ConfigError(f"{where}: no trials; give seeds: [..] or trials: N (> 0)")
    if len(set(b.seed_list())) != len(b.seed_list()):
        raise ConfigError(f"{where}: seeds repeat: {b.seed_list()}")
    for case, items in b.cases.items():
        if not re.fullmatch(r"[a-z0-9][a-z0-9_]{0,39}", case):
            raise ConfigError(f"{where}: case name {case!r} must be 1-40 of a-z, 0-9, _ (it names a sweep directory)")
        if not isinstance(items, list):
            raise ConfigError(f"{where}: case {case!r} must be a list of key=value overrides")
    for item in [*b.overrides, *(o for items in b.cases.values() for o in items)]:
        key = item.partition("=")[0].lstrip("+~")
        if "=" not in item:
            raise ConfigError(f"{where}: override {item!r} is not key=value")
        if key in ("seed", "object"):
            raise ConfigError(f"{where}: override {item!r}: seeds and objects are set by the battery, not overrides")
    p = b.initial_perturbation
    if p.translation_m < 0 or p.rotation_rad < 0:
        raise ConfigError(f"{where}: initial_perturbation must be >= 0, got {p!r}")
    if b.twin and b.kind != "seeds":
        raise ConfigError(f"{where}: twin: true needs kind: seeds (each trial's target is its twin's), got kind {b.kind!r}")
    for arg in b.twin_args:
        if arg.split("=", 1)[0] in ("--out", "object", "task", "seed"):
            raise ConfigError(f"{where}: twin_args {arg!r}: the sweep sets the twin's object, task, seed and --out")
    known = set(b.seed_list())
    for ts in b.trial_settings:
        if ts.seed not in known:
            raise ConfigError(f"{where}: trial_settings for seed {ts.seed}, which is not one of the battery's seeds")


_RANGE = re.compile(r"^(\d+)-(\d+)$")
_SEED = re.compile(r"^\d+$")


def _seed_error(text: str, why: str) -> ConfigError:
    return ConfigError(f"seeds={text!r}: {why}; give seeds as N, N,M,... or FIRST-LAST "
                       f"(integers 0..{MAX_SEED}, at most {MAX_TRIALS} trials)")


def parse_seeds(text: str) -> list[int]:
    """``3``, ``0,4,7`` or ``0-9`` (inclusive) → seeds, each in 0..MAX_SEED, no repeats, at most
    MAX_TRIALS of them (counted before any range is expanded). Raises ConfigError."""
    parts = [part.strip() for part in text.split(",")]
    ranges: list[tuple[int, int]] = []
    for part in parts:
        m = _RANGE.match(part)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if hi < lo:
                raise _seed_error(text, f"range {part} is empty (FIRST must be <= LAST)")
        elif _SEED.match(part):
            lo = hi = int(part)
        elif part.startswith("-") and _SEED.match(part[1:]):
            raise _seed_error(text, f"seed {part} is negative")
        else:
            raise _seed_error(text, f"{part!r} is not a seed or a range")
        if hi > MAX_SEED:
            raise _seed_error(text, f"seed {hi} is above {MAX_SEED}")
        ranges.append((lo, hi))
    count = sum(hi - lo + 1 for lo, hi in ranges)
    if count > MAX_TRIALS:
        raise ConfigError(f"seeds={text!r}: {count} trials, more than a battery's maximum of {MAX_TRIALS} per command; "
                          f"run it in parts (seeds=0-{MAX_TRIALS - 1}, then seeds={MAX_TRIALS}-{2 * MAX_TRIALS - 1}, ...: "
                          "each part resumes the same sweep directory)")
    out = [s for lo, hi in ranges for s in range(lo, hi + 1)]
    if len(set(out)) != len(out):
        raise _seed_error(text, "seeds repeat")
    return out
