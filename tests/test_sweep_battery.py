"""Batteries, sweep planning and pre-flight checks, in-process (no trial is run)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

from dloctl.errors import ConfigError
from dloctl.sweep.battery import MAX_TRIALS, battery_names, load_battery, parse_seeds
from dloctl.sweep.cli import _merge_overrides, parse_args
from dloctl.sweep.launch import launcher_overrides
from dloctl.sweep.plan import TrialSpec, sweep_dir_name, trial_status, write_trial_configs
from dloctl.sweep.preflight import check_trial, compose_base


def _write(tmp_path: Path, text: str, name: str = "b.yaml") -> str:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return str(path)


@pytest.mark.parametrize("name", battery_names())
def test_every_shipped_battery_loads_and_composes(name: str) -> None:
    b = load_battery(name)
    assert b.seed_list()
    for obj in b.objects:
        from dloctl.cli import rewrite_overrides

        compose_base(rewrite_overrides([*b.overrides, f"object={obj}"]))


def test_shipped_batteries_are_the_papers_experiments() -> None:
    b = load_battery("biarm35")
    assert b.seed_list() == list(range(35)) and "task=biarm" in b.overrides
    r = load_battery("repeatability")
    assert r.kind == "repeatability" and len(r.seed_list()) == 5
    s = load_battery("single_arm")
    assert {"task=single_arm", "jacobian=fd_masked"} <= set(s.overrides) and len(s.seed_list()) > 1


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("kind: grid\ntrials: 2\n", "kind must be one of seeds, repeatability"),
        ("trials: 0\n", "no trials"),
        ("seeds: [1, 1]\n", "seeds repeat"),
        ("trials: 2\novrrides: [a=b]\n", "bad key 'ovrrides'"),
        ("trials: 2\noverrides: [seed=3]\n", "seeds and objects are set by the battery"),
        ("trials: 2\ntrial_settings: [{seed: 9, values: {}}]\n", "seed 9, which is not one of"),
        ("trials: 2\ninitial_perturbation: {translation_m: -1}\n", "initial_perturbation must be >= 0"),
    ],
)
def test_bad_battery_files_name_the_problem(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_battery(_write(tmp_path, text))


def test_unknown_battery_lists_the_valid_ones() -> None:
    with pytest.raises(ConfigError, match="unknown battery 'nope'; valid: .*biarm35"):
        load_battery("nope")


def test_parse_seeds() -> None:
    assert parse_seeds("3") == [3]
    assert parse_seeds("0-3,7") == [0, 1, 2, 3, 7]
    assert len(parse_seeds(f"0-{MAX_TRIALS - 1}")) == MAX_TRIALS


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("5-2", r"seeds='5-2': range 5-2 is empty \(FIRST must be <= LAST\)"),
        ("a", r"seeds='a': 'a' is not a seed or a range"),
        ("-1", r"seeds='-1': seed -1 is negative"),
        ("1,1", "seeds repeat"),
        ("", "is not a seed or a range"),
        ("0-4294967296", "seed 4294967296 is above 4294967295"),
        (f"0-{MAX_TRIALS}", f"{MAX_TRIALS + 1} trials, more than a battery's maximum of {MAX_TRIALS}"),
        ("0-100000000000000000000", "above 4294967295"),  # refused before anything is expanded
        ("0-4000000000", "4000000001 trials"),
    ],
)
def test_parse_seeds_refuses_in_one_line(text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match) as err:
        parse_seeds(text)
    assert "\n" not in str(err.value)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("trials: 100000000\n", r"trials must be 0\.\.10000 .* got trials: 100000000"),
        ("first_seed: -3\ntrials: 2\n", "must be 0..4294967295, got -3"),
        ("seeds: [1, -2]\n", "got -2"),
    ],
)
def test_battery_sizes_and_seeds_are_bounded(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "big.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_battery(str(path))


def test_sweep_dir_name_depends_on_what_is_computed_not_how() -> None:
    assert sweep_dir_name("biarm35", "steel_cable", []) == "biarm35_steel_cable"
    a = sweep_dir_name("biarm35", "steel_cable", ["task.timeout_s=5"])
    assert a == sweep_dir_name("biarm35", "steel_cable", ["task.timeout_s=5", "hydra/launcher=ray"])
    assert a != sweep_dir_name("biarm35", "steel_cable", ["task.timeout_s=6"])
    assert a.startswith("biarm35_steel_cable_")
    assert sweep_dir_name("/x/tiny.yaml", "rubber_band", []) == "tiny_rubber_band"


def test_parse_args_splits_options_overrides_and_launcher() -> None:
    o = parse_args(["battery=biarm35", "object=a,b", "seeds=0-2", "-j", "3", "task.timeout_s=5",
                    "hydra/launcher=submitit_local", "--no-report"])
    assert (o.battery, o.objects, o.seeds, o.jobs, o.report) == ("biarm35", ["a", "b"], [0, 1, 2], 3, False)
    assert o.overrides == ["task.timeout_s=5"] and o.launcher == ["hydra/launcher=submitit_local"]


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["object=steel_cable"], "battery=NAME is required"),
        (["battery=biarm35", "seed=3"], "seeds=0-9"),
        (["battery=biarm35", "task.timeout_s=1,2"], "sweeps task.timeout_s: a battery varies seeds only"),
        (["battery=biarm35", "--jobs", "0"], "--jobs must be a positive integer"),
        (["battery=biarm35", "--frobnicate"], "unknown option"),
        (["battery=biarm35", "task.timeout_s"], "is not key=value"),
        (["battery=biarm35", "hydra.sweep.dir=/tmp/x"], r"hydra\.sweep\.dir is set by dloctl sweep; choose the sweep directory with --out DIR"),
        (["battery=biarm35", "hydra.run.dir=/tmp/x"], "choose the sweep directory with --out"),
    ],
)
def test_parse_args_refuses(args: list[str], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        parse_args(args)


def test_user_overrides_replace_the_batterys_own() -> None:
    assert _merge_overrides(["task=biarm", "ui=none"], ["task=single_arm"]) == ["ui=none", "task=single_arm"]


def test_launcher_defaults_to_joblib_one_worker_per_core_and_refuses_missing_ones() -> None:
    from dloctl.sweep.launch import cores

    out, name = launcher_overrides([], None, pending=100)
    assert (name, out) == ("joblib", ["hydra/launcher=joblib", f"hydra.launcher.n_jobs={cores()}"])
    out, name = launcher_overrides([], 4, pending=2)
    assert out[-1] == "hydra.launcher.n_jobs=2"  # never more workers than trials
    out, name = launcher_overrides(["hydra/launcher=submitit_local"], None, pending=2)
    assert name == "submitit_local" and out == ["hydra/launcher=submitit_local"]
    out, name = launcher_overrides(["hydra/launcher=submitit_local"], 3, pending=2)
    assert out[-1] == "hydra.launcher.array_parallelism=3"
    with pytest.raises(ConfigError, match="hydra/launcher 'nope' is not installed; installed: .*joblib"):
        launcher_overrides(["hydra/launcher=nope"], None, pending=1)


def test_a_sweep_directory_is_run_by_one_sweep_at_a_time(tmp_path: Path) -> None:
    import json
    import os
    import socket

    from dloctl.sweep.launch import sweep_lock

    with sweep_lock(tmp_path):
        assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()
        with pytest.raises(ConfigError, match=rf"being run by another dloctl sweep \(pid {os.getpid()} "), sweep_lock(tmp_path):
            pass
    assert not (tmp_path / ".lock").exists()
    # a lock left by a process that is gone is taken over (pid 2**22 + 1 is above Linux's pid_max), and
    # so is one in the format of earlier versions ("host pid")
    dead = {"pid": 2**22 + 1, "start_ticks": 1, "boot_id": "", "pgid": 2**22 + 1, "hostname": socket.gethostname(),
            "started": 0.0}
    for text in (json.dumps(dead), f"{socket.gethostname()} {2**22 + 1}"):
        (tmp_path / ".lock").write_text(text)
        with sweep_lock(tmp_path):
            assert json.loads((tmp_path / ".lock").read_text())["pid"] == os.getpid()


def test_trial_configs_round_trip_floats_bit_for_bit(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(4, 3)) * 0.1
    pts[0, 0] = 1e-17  # a float PyYAML writes in exponent form
    spec = TrialSpec(7, {"task.target": "points", "task.target_points": pts.tolist()})
    root = write_trial_configs(tmp_path, [spec])
    text = (root / "trial" / "trial_s7.yaml").read_text()
    assert text.startswith("# @package _global_")
    back = OmegaConf.load(root / "trial" / "trial_s7.yaml")
    assert back.seed == 7 and back.task.target == "points"
    assert np.array_equal(np.array(OmegaConf.to_object(back.task.target_points)), pts)


def test_trial_status_only_counts_final_summaries(tmp_path: Path) -> None:
    import json

    from dloctl.loop.records import TrialSummary

    assert trial_status(tmp_path) is None
    summary = json.loads(TrialSummary("converged", "", 5, 0.5, 0.7, 50.0, 1.0, 2.0, 1.0).to_json())
    (tmp_path / "summary.json").write_text(json.dumps(summary))
    assert trial_status(tmp_path) == "converged"
    (tmp_path / "summary.json").write_text(json.dumps({**summary, "status": "interrupted"}))
    assert trial_status(tmp_path) is None  # cut short by a signal: runs again
    (tmp_path / "summary.json").write_text('{"status": "converged"}')  # keys missing: does not check
    assert trial_status(tmp_path) is None
    (tmp_path / "summary.json").write_text('{"status": "conv')  # torn write
    assert trial_status(tmp_path) is None


def test_compose_base_refuses_bad_overrides_in_one_line() -> None:
    with pytest.raises(ConfigError, match="unknown object 'nope'; valid: .*rubber_band"):
        compose_base(["object=nope"])
    with pytest.raises(ConfigError, match="tolerance_mm"):
        compose_base(["task.tolerance_mm=-1"])


def test_check_trial_refuses_unknown_keys_and_bad_values() -> None:
    base = compose_base(["object=rubber_band", "ui=none"])
    rc = check_trial(base, {"seed": 4, "task.timeout_s": 2.5})
    assert rc.seed == 4 and rc.task.timeout_s == 2.5
    assert base.seed == 0  # the base config is not modified
    with pytest.raises(ConfigError, match="no such key"):
        check_trial(base, {"task.timeout": 2.5})
    with pytest.raises(ConfigError, match="timeout_s"):
        check_trial(base, {"task.timeout_s": "soon"})
    with pytest.raises(ConfigError, match="tolerance_mm must be .*got -1.0"):
        check_trial(base, {"task.tolerance_mm": -1.0})


def test_repeatability_trials_share_one_target_and_perturb_the_start() -> None:
    from dloctl.rod.so3 import exp_so3, log_so3
    from dloctl.sweep.battery import PerturbationConfig
    from dloctl.sweep.reference import repeatability_trials

    base = compose_base(["object=rubber_band", "task=biarm", "ui=none"])
    rc = check_trial(base, {"seed": 3})
    bound = PerturbationConfig(translation_m=0.02, rotation_rad=0.1)
    ref, specs = repeatability_trials(rc, [0, 1, 2], bound)
    assert [s.seed for s in specs] == [0, 1, 2]
    for spec in specs:
        assert spec.values["task.target"] == "points" and spec.values["task.initial"] == "poses"
        assert spec.values["task.target_points"] == ref.target.tolist()
        for row, ref_row in zip(spec.values["task.initial_poses"], ref.initial_poses, strict=True):
            a, b = np.asarray(row), np.asarray(ref_row)
            assert np.linalg.norm(a[:3] - b[:3]) <= bound.translation_m
            # rotation angle of R_trial R_ref^T; 1e-12 allows for the rotation-vector round trip
            assert np.linalg.norm(log_so3(exp_so3(a[3:]) @ exp_so3(b[3:]).T)) <= bound.rotation_rad + 1e-12
        check_trial(base, {"seed": spec.seed, **spec.values})  # a valid trial config
    starts = {tuple(np.ravel(s.values["task.initial_poses"])) for s in specs}
    assert len(starts) == 3  # a different start per seed
    again = repeatability_trials(rc, [0, 1, 2], bound)[1]
    assert [s.values for s in again] == [s.values for s in specs]  # seeded: the same plan every time


def test_the_multirun_launches_without_composing_every_trial_first() -> None:
    """dloctl sweep's multirun skips Hydra's sweeper composing every job's config before launching
    (dloctl.sweep.job.skip_batch_validation; the trials' configs were checked by the sweep's preflight):
    after Hydra's plugin scan has (re)loaded its core plugins, the sweeper it instantiates takes a batch
    of overrides that could not compose without complaint — and without the skip it refuses them."""
    code = '''
import sys
from dloctl.sweep import job
if sys.argv[1] == "skip":
    job.skip_batch_validation()
from hydra.core.plugins import Plugins
from hydra.plugins.sweeper import Sweeper
sweepers = [p for p in Plugins.instance().discover(Sweeper) if p.__name__ == "BasicSweeper"]
(cls,) = sweepers
s = cls(max_batch_size=None, params=None)
s.config = object()
class Loader:
    def load_sweep_config(self, master_config, sweep_overrides):
        raise RuntimeError("composed " + ",".join(sweep_overrides))
s.config_loader = Loader()
s.hydra_context = None
try:
    s.validate_batch_is_legal([["+trial=no_such_trial"]])
    print("skipped")
except RuntimeError as err:
    print(err)
'''
    out = {mode: subprocess.run([sys.executable, "-c", code, mode], capture_output=True, text=True, timeout=120) for mode in ("skip", "keep")}
    assert out["skip"].returncode == 0 and out["skip"].stdout.strip() == "skipped", out["skip"].stderr[-2000:]
    assert out["keep"].stdout.strip() == "composed +trial=no_such_trial", out["keep"].stderr[-2000:]
