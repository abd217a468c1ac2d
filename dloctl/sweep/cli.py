"""``dloctl sweep``: run a battery of trials as one Hydra multirun, resumable, with a progress bar.

The parent process plans the trials, checks their configs, writes one generated config per trial and
starts ``python -m dloctl.sweep`` (the multirun, with any Hydra launcher) as a child whose output goes
to ``sweep.log``; meanwhile it watches the sweep directory and draws the progress bar. At the end it
builds the report.

Exit codes: 0 every trial has a final summary (whatever its outcome), 3 some trials did not finish
(the launcher failed), 2 usage or config error (including a sweep already running), 130 interrupted
(Ctrl-C / SIGINT or SIGTERM: the multirun and its workers are stopped; re-run to resume).

Faults: the multirun and its workers die with this process, even when it is SIGKILLed
(:mod:`dloctl.lifeline`); a worker that dies costs its own trial only (:mod:`dloctl.sweep.supervise`);
a resume never appends to what an earlier run wrote: an unfinished trial's directory is moved aside as
``<trial>.partial-<n>`` and the trial starts again in an empty one, and a directory that a live process
still owns stops the sweep with one line. A finished trial whose summary or trace does not check
(:mod:`dloctl.sweep.validate`) gets one warning line and runs again.
"""

from __future__ import annotations

import json
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dloctl.errors import ConfigError
from dloctl.sweep.battery import BatteryConfig, battery_names, load_battery, parse_seeds
from dloctl.sweep.launch import hydra_quote, launcher_overrides, sweep_lock
from dloctl.sweep.plan import (
    CONF_SUBDIR,
    TrialSpec,
    clear_trial_dir,
    is_launcher_override,
    sweep_dir_name,
    trial_name,
    trial_status,
    write_trial_configs,
)

__all__ = ["main", "USAGE"]

USAGE = """usage: dloctl sweep battery=NAME|FILE.yaml [object=NAME[,NAME...]] [seeds=0-9] [case=NAME[,NAME...]] [options] [overrides]

Runs every trial of a battery as one Hydra multirun (default launcher: joblib, one worker per core),
then writes the report. Re-running the same command resumes: finished trials are not run again, an
unfinished one starts again from scratch (what it had written is kept as trial_s<seed>.partial-<n>).
seeds: N, N,M,... or FIRST-LAST, each 0..4294967295, at most 10000 trials per command. The sweep
directory keeps every seed range run into it; the report at the end counts this command's seeds
(dloctl report DIR counts them all, dloctl report DIR seeds=... some).
A battery with cases (battery=robustness) runs each case as a sweep of its own,
runs/sweeps/<battery>-<case>_<object>, and ends with one comparison table; case= picks some.

options:
  -j N, --jobs N     parallel workers (joblib n_jobs, submitit array_parallelism); default: one per core
  --out DIR          the sweep directory (default: runs/sweeps/<battery>_<object>, plus _<hash of the
                     overrides> when overrides are given; the sweep prints the directory it uses)
  --retry-errors     run again the trials whose summary says error
  --no-report        do not build the report at the end
  --dry-run          print the plan and the multirun's command line; run nothing
  -q, --quiet        no progress bar

overrides: run overrides shared by every trial (task.timeout_s=10, estimator=vision, ...) and launcher
choices, e.g. hydra/launcher=submitit_slurm hydra.launcher.partition=cpu, hydra/launcher=ray.

exit code: 0 when every trial finished, whatever its outcome (the report says how they ended);
3 when some did not (launcher failure: re-run to resume); 2 usage or config error; 130 interrupted
(Ctrl-C or SIGTERM: re-run to resume).
"""


@dataclass
class Options:
    battery: str = ""
    objects: list[str] = field(default_factory=list)
    seeds: list[int] | None = None
    cases: list[str] | None = None  # case=a,b: only these cases of a battery with cases
    jobs: int | None = None
    out: Path | None = None
    retry_errors: bool = False
    report: bool = True
    dry_run: bool = False
    quiet: bool = False
    overrides: list[str] = field(default_factory=list)  # run overrides
    launcher: list[str] = field(default_factory=list)  # hydra.* overrides


def parse_args(args: list[str]) -> Options:
    opts = Options()
    it = iter(args)
    for item in it:
        if item in ("-j", "--jobs", "--out"):
            value = next(it, None)
            if value is None:
                raise ConfigError(f"{item} needs a value")
            item = f"{item}={value}"
        key, eq, value = item.partition("=")
        if key in ("-j", "--jobs"):
            try:
                opts.jobs = int(value)
            except ValueError:
                raise ConfigError(f"--jobs must be a positive integer, got {value!r}") from None
            if opts.jobs < 1:
                raise ConfigError(f"--jobs must be a positive integer, got {value!r}")
        elif key == "--out":
            opts.out = Path(value)
        elif item == "--retry-errors":
            opts.retry_errors = True
        elif item == "--no-report":
            opts.report = False
        elif item == "--dry-run":
            opts.dry_run = True
        elif item in ("-q", "--quiet"):
            opts.quiet = True
        elif item.startswith("-"):
            raise ConfigError(f"unknown option {item!r}; see dloctl sweep --help")
        elif not eq:
            raise ConfigError(f"argument {item!r} is not key=value; see dloctl sweep --help")
        elif key == "battery":
            opts.battery = value
        elif key == "object":
            opts.objects = [v for v in value.split(",") if v]
        elif key == "seeds":
            opts.seeds = parse_seeds(value)
        elif key == "case":
            opts.cases = [v for v in value.split(",") if v]
        elif key.lstrip("+~") == "seed":
            raise ConfigError("a battery sets each trial's seed; choose trials with seeds=0-9 (or seeds=3,5)")
        elif key.lstrip("+~") in ("hydra.sweep.dir", "hydra.sweep.subdir", "hydra.run.dir"):
            # the sweep's own bookkeeping (sweep.json, its lock, resumption) lives in the sweep directory
            raise ConfigError(f"{key} is set by dloctl sweep; choose the sweep directory with --out DIR")
        elif is_launcher_override(item):
            opts.launcher.append(item)
        else:
            _refuse_sweep(item)
            opts.overrides.append(item)
    if not opts.battery:
        raise ConfigError(f"battery=NAME is required; valid: {', '.join(battery_names())} (or a .yaml path)")
    return opts


def _refuse_sweep(item: str) -> None:
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        override = OverridesParser.create().parse_override(item)
    except HydraException as err:
        raise ConfigError(f"cannot parse override {item!r}: {' '.join(str(err).split())}") from None
    if override.is_sweep_override():
        raise ConfigError(f"{item!r} sweeps {override.key_or_group}: a battery varies seeds only; "
                          "run one sweep per value (each gets its own directory)")


def _merge_overrides(battery: list[str], user: list[str]) -> list[str]:
    """Battery overrides, each replaced by the user's override of the same key."""
    def key(o: str) -> str:
        return o.partition("=")[0].lstrip("+~")

    mine = {key(o) for o in user}
    return [o for o in battery if key(o) not in mine] + list(user)


def main(args: list[str]) -> int:
    if any(a in ("-h", "--help") for a in args):
        print(USAGE + f"\nbatteries: {', '.join(battery_names())}")
        return 0
    opts = parse_args(args)
    battery = load_battery(opts.battery)
    objects = opts.objects or list(battery.objects)
    if not objects:
        raise ConfigError(f"battery {battery.name!r} names no objects; give object=NAME")
    batteries = battery.case_batteries(opts.cases)
    if opts.out is not None and len(objects) * len(batteries) > 1:
        raise ConfigError("--out names one sweep directory; give one object (and one case=) with it")
    codes, dirs = [], []
    for obj in objects:
        for b in batteries:
            code, sweep_dir = run_sweep(b, obj, opts)
            codes.append(code)
            dirs.append(sweep_dir)
    if len(dirs) > 1 and opts.report and not opts.dry_run:
        from dloctl.sweep.report_cli import main as report_main

        report_main([str(d) for d in dirs] + ([f"seeds={','.join(map(str, opts.seeds))}"] if opts.seeds is not None else []))
    return max(codes)


def plan_trials(battery: BatteryConfig, base: Any, seeds: list[int]) -> tuple[list[TrialSpec], dict[str, Any] | None]:
    """The battery's trials (and the repeatability reference, as JSON) for the composed config ``base``."""
    if battery.kind == "repeatability":
        from dloctl.sweep.preflight import check_trial
        from dloctl.sweep.reference import repeatability_trials

        rc = check_trial(base, {"seed": battery.reference_seed})
        reference, specs = repeatability_trials(rc, seeds, battery.initial_perturbation)
        for spec in specs:
            spec.values.update(battery.settings_for(spec.seed))
        return specs, reference.to_json()
    return [TrialSpec(s, battery.settings_for(s)) for s in seeds], None


def run_sweep(battery: BatteryConfig, obj: str, opts: Options) -> tuple[int, Path]:
    """Plan, check, launch and report one battery on one object; returns (exit code, sweep dir)."""
    from dloctl.services import rewrite_overrides
    from dloctl.sweep.preflight import compose_base

    overrides = _merge_overrides([*battery.overrides, f"object={obj}"], opts.overrides)
    if not any(o.partition("=")[0] == "ui" for o in overrides):
        overrides.append("ui=none")
    if "ui=tui" in overrides:
        raise ConfigError("ui=tui cannot run inside a sweep's workers; watch a sweep with dloctl monitor")
    run_overrides = rewrite_overrides(overrides)
    base = compose_base(run_overrides)
    sweep_dir = (opts.out or Path("runs") / "sweeps" / sweep_dir_name(battery.name, obj, opts.overrides)).absolute()
    seeds = opts.seeds if opts.seeds is not None else battery.seed_list()
    _check_same_sweep(sweep_dir, battery, run_overrides)
    specs, reference = plan_trials(battery, base, seeds)
    if opts.dry_run:
        pending = [s for s in specs if trial_status(sweep_dir / s.name) is None]
        hydra_args, launcher = _multirun_args(sweep_dir, opts, run_overrides, pending)
        _announce(battery, obj, specs, len(specs) - len(pending), len(pending), launcher, sweep_dir)
        print("  python -m dloctl.sweep " + " ".join(hydra_args))
        if battery.twin:
            print("  (one trial at a time, each against its own dloctl twin: the twin's run overrides are added when it has started)")
        return 0, sweep_dir
    if battery.twin:
        from dloctl.sweep.twin_trials import require_twin

        remote = [o for o in opts.launcher if o.startswith("hydra/launcher=") and o.split("=", 1)[1] not in ("joblib", "basic")]
        if remote:
            raise ConfigError(f"{remote[0]}: a twin battery runs its trials on this machine (its twins listen on loopback); "
                              "drop the launcher override (joblib, one trial at a time)")
        require_twin()
    sweep_dir.mkdir(parents=True, exist_ok=True)
    with sweep_lock(sweep_dir):
        launch = _prepare_trials(sweep_dir, base, obj, specs, opts.retry_errors)
        _, launcher = _multirun_args(sweep_dir, opts, run_overrides, launch)
        finished = sum(1 for s in specs if trial_status(sweep_dir / s.name) is not None)
        _announce(battery, obj, specs, finished, len(launch), launcher, sweep_dir)
        _write_sweep_json(sweep_dir, battery, obj, run_overrides, opts, specs, reference)
        code = 0
        if launch and battery.twin:
            from dloctl.sweep.twin_trials import run_twin_trials

            def args_with(batch: list[TrialSpec], extra: list[str]) -> list[str]:
                # the twin's run overrides (robot, perception, target) after the battery's and the user's
                return _multirun_args(sweep_dir, opts, rewrite_overrides(_merge_overrides(overrides, extra)), batch)[0]

            code = run_twin_trials(sweep_dir, launch, obj, str(base.task.name), battery.twin_args, args_with, opts.quiet)
        elif launch:
            from dloctl.sweep.supervise import run_trials

            def args_for(batch: list[TrialSpec]) -> list[str]:
                return _multirun_args(sweep_dir, opts, run_overrides, batch)[0]

            code = run_trials(sweep_dir, launch, args_for, obj, opts.quiet)
    statuses = [trial_status(sweep_dir / s.name) for s in specs]
    missing = [s.name for s, st in zip(specs, statuses, strict=True) if st is None]
    if not opts.report:  # the report's headline is not printed: one line of outcomes instead
        counts = Counter(st or "unfinished" for st in statuses)
        parts = ", ".join(f"{n} {k}" for k, n in sorted(counts.items()))
        print(f"dloctl sweep: {obj}: {len(specs)} trials: {parts}; dloctl report {sweep_dir} builds the report")
    if missing:
        print(f"dloctl sweep: {len(missing)} trials did not finish ({', '.join(missing[:5])}"
              f"{', ...' if len(missing) > 5 else ''}); re-run the same command to resume", file=sys.stderr)
        code = 3
    if opts.report:
        from dloctl.sweep.report import build_report

        result = build_report(sweep_dir, seeds=[s.seed for s in specs])  # this command's trials, not every seed the directory holds
        for line in result.warnings:
            print(f"dloctl sweep: {line}", file=sys.stderr)
        print(result.headline)
        print(f"dloctl sweep: report {result.html}")
    return code, sweep_dir


def _prepare_trials(
    sweep_dir: Path, base: Any, obj: str, specs: list[TrialSpec], retry_errors: bool
) -> list[TrialSpec]:
    """Write the trial configs; return the trials to launch, their directories made room for. A trial
    runs when it has no final summary (an unfinished run's directory is moved aside), when its summary
    or trace does not check (a warning line; moved aside), when its config changed since it ran, or
    (``retry_errors``) when it ended in error (those two: removed). A trial whose config does not check
    gets an error summary and is not launched. Raises ConfigError, before anything is moved, when a
    live process still owns one of the trial directories."""
    from dloctl.sweep.preflight import check_trial
    from dloctl.sweep.supervise import make_room
    from dloctl.sweep.validate import check_trial_dir

    conf = sweep_dir / CONF_SUBDIR / "trial"
    old = {s.name: _read(conf / f"{s.name}.yaml") for s in specs}
    _refuse_busy(sweep_dir, specs)
    write_trial_configs(sweep_dir, specs)
    launch = []
    for spec in specs:
        trial_dir = sweep_dir / spec.name
        status = trial_status(trial_dir)
        changed = old[spec.name] != _read(conf / f"{spec.name}.yaml")
        problems = check_trial_dir(trial_dir, parse=False).problems if status is not None else []
        if problems:
            print(f"dloctl sweep: warning: {trial_dir}: corrupt, runs again: {'; '.join(problems)}", file=sys.stderr)
        elif status is not None and not changed and not (status == "error" and retry_errors):
            continue
        if status is not None and not problems:
            clear_trial_dir(trial_dir)  # a finished result, superseded
        else:
            make_room(trial_dir)
        try:
            check_trial(base, {"seed": spec.seed, **spec.values})
        except ConfigError as err:
            _write_config_error(sweep_dir / spec.name, obj, spec, err)
            print(f"dloctl sweep: {spec.name}: error: {err}", file=sys.stderr)
            continue
        launch.append(spec)
    return launch


def _refuse_busy(sweep_dir: Path, specs: list[TrialSpec]) -> None:
    """One line when some trial directory is still owned by a live process (a previous sweep's worker
    that outlived it): nothing may be moved or started under it."""
    from dloctl.loop.rundir import RunDirBusy, check_free

    for spec in specs:
        if (sweep_dir / spec.name).is_dir():
            try:
                check_free(sweep_dir / spec.name)
            except RunDirBusy as err:
                raise ConfigError(f"cannot resume {sweep_dir}: {err}") from None


def _multirun_args(sweep_dir: Path, opts: Options, run_overrides: list[str],
                   launch: list[TrialSpec]) -> tuple[list[str], str]:
    """(the multirun's command line running the trials ``launch``, the launcher's name)."""
    launcher, launcher_name = launcher_overrides(opts.launcher, opts.jobs, len(launch))
    hydra_args = [
        f"hydra.searchpath=[{hydra_quote('file://' + str(sweep_dir / CONF_SUBDIR))}]",
        f"hydra.sweep.dir={hydra_quote(str(sweep_dir))}",
        "hydra.sweep.subdir=${hydra:runtime.choices.trial}",  # the trial's directory is its config's name
        "hydra.job.name=trial",
        *launcher,
        *run_overrides,
        "+trial=" + ",".join(s.name for s in launch),
    ]
    return hydra_args, launcher_name


def _announce(battery: BatteryConfig, obj: str, specs: list[TrialSpec], finished: int, to_run: int, launcher: str,
              sweep_dir: Path) -> None:
    print(f"dloctl sweep: {battery.name} on {obj}: {len(specs)} trials ({finished} finished, {to_run} to run) "
          f"with {launcher} -> {sweep_dir}", flush=True)


def _read(path: Path) -> str | None:
    try:
        return path.read_text(encoding="utf-8")
    except OSError:
        return None


def _check_same_sweep(sweep_dir: Path, battery: BatteryConfig, run_overrides: list[str]) -> None:
    """Refuse to resume into a directory made by a different battery or different overrides."""
    try:
        old = json.loads((sweep_dir / "sweep.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return
    if old.get("battery") != battery.name or sorted(old.get("overrides", [])) != sorted(run_overrides):
        raise ConfigError(
            f"{sweep_dir} holds a sweep of battery {old.get('battery')!r} with overrides {old.get('overrides')}, "
            f"not {battery.name!r} with {run_overrides}; give another --out or remove it"
        )


def _write_sweep_json(sweep_dir: Path, battery: BatteryConfig, obj: str, run_overrides: list[str], opts: Options,
                      specs: list[TrialSpec], reference: dict[str, Any] | None) -> None:
    from dloctl import __version__
    from dloctl.sweep.provenance import git_commit

    try:  # a sweep run seed range by seed range lists all the trials it has
        old = json.loads((sweep_dir / "sweep.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        old = {}
    seeds = sorted(set(old.get("seeds", [])) | {s.seed for s in specs})
    data = {
        "battery": battery.name, "description": battery.description, "kind": battery.kind, "object": obj,
        "overrides": run_overrides, "user_overrides": [o for o in opts.overrides if not is_launcher_override(o)],
        "launcher": opts.launcher, "trials": [trial_name(s) for s in seeds],
        "seeds": seeds, "reference": reference, "dloctl_version": __version__, "commit": git_commit(),
        "updated": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    from dloctl.loop.rundir import atomic_write_text

    atomic_write_text(sweep_dir / "sweep.json", json.dumps(data, indent=1))


def _write_config_error(trial_dir: Path, obj: str, spec: TrialSpec, err: Exception) -> None:
    import math

    from dloctl.loop.records import TrialSummary
    from dloctl.loop.sinks import RunWriter

    nan = math.nan
    RunWriter(trial_dir).on_end(TrialSummary(
        status="error", reason=f"config: {err}", iterations=0, final_mean_error_mm=nan, final_max_error_mm=nan,
        initial_mean_error_mm=nan, time_to_1mm_s=None, duration_s=0.0, wall_s=0.0, object=obj,
        task=str(spec.values.get("task.name", "")), seed=spec.seed,
    ))
