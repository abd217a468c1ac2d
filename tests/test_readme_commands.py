"""The README's code, run as written (issue 28): every ```python block executes (the run directory it
reads is a recorded run), and every command line of its ```bash blocks is typed as a user types it (a
subprocess of the installed `dloctl`, cwd a tmp dir), cheaply:

- a simulated `dloctl run ...` with `task.max_iterations=2 ui=none` appended: exit 3 (the iteration
  limit), a run directory whose trace has >= 1 row and whose summary is checked by `check_trial_dir`;
- `ui=tui` without a terminal: refused in one line (exit 2); a line that needs hardware (`robot=franka`,
  an OptiTrack at 10.0.0.5, a real-arm plugin): accepted up to the device, whose one line names what it
  could not reach; the OptiTrack rehearsal runs against the in-process Motive emulator;
- `dloctl sweep ...` with `--dry-run` (the plan, nothing runs): exit 0;
- the other subcommands run for real where that is cheap (`plugins`, `check-plugin`, `export` and
  `replay` of a run made here, `recover` of a simulated run, `mocap serve` until its banner), else
  `--help` exits 0 (`monitor` and `report`: a TUI, and sweeps that would take minutes to make);
- installation, cloning, the whole test suite and benchmarks are skipped by the explicit `SKIPPED` list.

A line that fails is a README bug: it is listed in `README_BUGS` (strict xfail, with what happens), not
edited here. `test_every_readme_bash_command_has_a_check` fails for a new line nobody classified."""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from dloctl.loop.runfiles import check_trial_dir

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
RUN_PLACEHOLDER = "runs/<date>/<run>"  # the run directory the README's snippets read
ENV = {**os.environ, "NUMBA_CACHE_DIR": os.environ.get("NUMBA_CACHE_DIR", "/tmp/numba-cache")}


def code_blocks(text: str, language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```$", text, flags=re.S | re.M)


def section(text: str, title: str) -> str:
    return text.split(f"\n## {title}\n", 1)[1].split("\n## ", 1)[0]


PYTHON_BLOCKS = code_blocks(README, "python")


def test_the_readme_has_the_python_blocks_this_file_runs():
    assert len(PYTHON_BLOCKS) >= 2
    assert any("check_trial_dir" in b for b in PYTHON_BLOCKS)


@pytest.mark.parametrize("index", range(len(PYTHON_BLOCKS)))
def test_readme_python_block_runs_as_written(tmp_path, index):
    block = PYTHON_BLOCKS[index]
    run = tmp_path / "runs" / "2026-01-01" / "recorded"
    shutil.copytree(ROOT / "tests" / "data" / "tui_run", run)
    code = block.replace(RUN_PLACEHOLDER, str(run.relative_to(tmp_path)))
    # what the block's names hold afterwards: each must exist, i.e. every line ran
    names = sorted({m for m in re.findall(r"^(\w+) = ", block, flags=re.M)})
    probe = code + "\nprint(" + repr(names) + ", [type(v).__name__ for v in (" + "".join(f"{n}, " for n in names) + ")])\n"
    res = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=300, env=ENV)
    assert res.returncode == 0, res.stderr[-3000:]
    assert res.stdout.strip().startswith(repr(names)), res.stdout
    if "check_trial_dir" in block:  # it read the recorded run: one typed record per trace row, its summary
        res = subprocess.run([sys.executable, "-c", code + "\nprint(len(trace), len(records), len(check.rows), summary.status, setup.object)"],
                             cwd=tmp_path, capture_output=True, text=True, timeout=300, env=ENV)
        rows = sum(1 for line in (run / "trace.jsonl").read_text().splitlines() if line.strip())
        assert res.stdout.split() == [str(rows), str(rows), str(rows), "converged", "rubber_band"], res.stdout + res.stderr[-2000:]


ARM_MODULE = '''
"""A robot that drives real arms (not a SimulatingRobot): its open() reports that no arm answers."""

from dataclasses import dataclass

from dloctl.errors import HardwareError


@dataclass
class Config:
    port: str = "/dev/ttyACM0"


class MyRobot:
    Config = Config

    def __init__(self, config, context):
        self.config = config

    def open(self):
        raise HardwareError(f"myrobot: no arm answers on {self.config.port}")

    def grippers(self):
        raise HardwareError("myrobot: not open")

    def command(self, twists, dt_s):
        raise HardwareError("myrobot: not open")

    def hold(self):
        pass

    def stop(self):
        pass

    def wrenches(self):
        return None

    def close(self):
        pass
'''




# ---- the ```bash blocks, one case per command ------------------------------------------------------

DLOCTL_EXE = Path(sys.executable).with_name("dloctl")  # the console script `pip install` puts on PATH
DLOCTL = [str(DLOCTL_EXE)] if DLOCTL_EXE.exists() else [sys.executable, "-m", "dloctl.cli"]
CUTOFF = ["task.max_iterations=2", "ui=none"]  # a simulated run stops after its first cycles (exit 3)
PLAN_ONLY = "--dry-run"  # dloctl sweep: print the plan, run nothing

# Not run, and why (a prefix of the command as the README writes it):
SKIPPED = {
    "python3.11 -m venv": "creates a virtualenv: this test runs inside the installed one; tests/test_install.py makes a fresh one",
    ". .venv/bin/activate": "activates the virtualenv this test already runs in",
    "pip install": ("downloads from an index (network, minutes); tests/test_install.py does the README's `pip install .` + "
                    "`dloctl run` and `pip install -e .` offline; the plugin on the [franka] extra's SDK is tests/test_franka_sim.py's"),
    "python -m pytest": "the whole test suite, of which this file is a part",
    "git clone": "network",
    "python benchmarks/": "benchmarks take minutes; their results are in benchmarks/results/",
}

# README lines that fail as written (README.md is not edited here): command prefix -> what happens.
README_BUGS: dict[str, str] = {}  # line prefix -> what happens (strict xfail); none known


@dataclass(frozen=True)
class BashLine:
    """One command of a README ```bash block: ``lineno`` the README line it starts on (1-based),
    ``text`` with backslash continuations joined, its trailing comment and `&&` neighbours split off."""

    lineno: int
    text: str

    @property
    def words(self) -> list[str]:
        return shlex.split(self.text)

    @property
    def case_id(self) -> str:
        return f"L{self.lineno}-" + "-".join(self.words[:6])[:80]


def bash_lines(text: str) -> list[BashLine]:
    """Every command of every ```bash block of ``text``, in README order."""
    out: list[BashLine] = []
    inside, pending, start = False, "", 0
    for n, raw in enumerate(text.splitlines(), start=1):
        if raw.startswith("```"):
            inside = raw == "```bash"
            continue
        if not inside or not raw.strip():
            continue
        start = start or n
        if raw.rstrip().endswith("\\"):
            pending += raw.rstrip()[:-1] + " "
            continue
        command = re.sub(r"\s+#.*$", "", pending + raw).strip()
        out.extend(BashLine(start, part.strip()) for part in command.split(" && "))
        pending, start = "", 0
    return out


BASH_LINES = bash_lines(README)


def dloctl(args: list[str], cwd: Path, env: dict[str, str] = ENV, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    """``dloctl ARGS`` typed in ``cwd`` (no terminal: stdin is /dev/null)."""
    return subprocess.run([*DLOCTL, *args], cwd=cwd, env=env, stdin=subprocess.DEVNULL, capture_output=True,
                          text=True, timeout=timeout)


def write_target(path: Path) -> None:
    """A dloctl.target/1 file for the default object: a straight cable with 10 % slack [m, world frame]."""
    from dloctl.config import compose_config
    from dloctl.targets import target_document

    _, rc = compose_config([])
    markers = list(rc.object.markers)
    points = [[0.9 * s, 0.0, 0.3] for s in markers]
    path.write_text(json.dumps(target_document(rc.object.name, markers, points)), encoding="utf-8")


def trial_dirs(cwd: Path) -> list[Path]:
    """Run directories (a summary.json or a trace.jsonl) under ``cwd``/runs, oldest first."""
    found = {p.parent for pattern in ("summary.json", "trace.jsonl") for p in (cwd / "runs").rglob(pattern)}
    return sorted(found, key=lambda p: p.stat().st_mtime_ns)


def assert_first_cycles(run: Path, res: subprocess.CompletedProcess[str]) -> None:
    """``run`` stopped by CUTOFF: exit 3, a checked summary and a trace with 1-2 rows."""
    check = check_trial_dir(run)
    assert not check.problems, check.problems
    assert check.summary is not None and check.summary.status == "not_converged", check.summary
    assert 1 <= len(check.rows) <= 2 and check.summary.iterations == len(check.rows)
    assert res.returncode == 3, (res.returncode, res.stderr[-2000:])


FIRST_RUN = next(ln for ln in BASH_LINES if ln.words[:2] == ["dloctl", "run"])  # the Install section's run


@pytest.fixture(scope="module")
def made_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    """The README's first `dloctl run` line, stopped after its first cycles: its case checks it, and the
    lines that read `runs/<date>/<run>` read a copy of it."""
    cwd = tmp_path_factory.mktemp("made_run")
    res = dloctl(FIRST_RUN.words[1:] + CUTOFF, cwd)
    runs = trial_dirs(cwd)
    assert len(runs) == 1, (runs, res.stderr[-2000:])
    return runs[0], res


class Case:
    """What a command line needs: ``words`` as typed (placeholders filled), ``cwd`` a fresh tmp dir."""

    def __init__(self, line: BashLine, cwd: Path, made: tuple[Path, subprocess.CompletedProcess[str]]):
        self.line, self.cwd, self.made = line, cwd, made
        self.words = line.words
        if any(RUN_PLACEHOLDER in w for w in self.words):
            self.run_copy = cwd / "runs" / "2026-01-01" / "made"
            shutil.copytree(made[0], self.run_copy)
            rel = str(self.run_copy.relative_to(cwd))
            self.words = [w.replace(RUN_PLACEHOLDER, rel) for w in self.words]
        if "task.target_file=shape.json" in self.words:
            write_target(cwd / "shape.json")

    def type(self, *extra: str, env: dict[str, str] = ENV) -> subprocess.CompletedProcess[str]:
        return dloctl([*self.words[1:], *extra], self.cwd, env)


def check_sim_run(case: Case) -> None:
    """A simulated run (the OptiTrack rehearsal too: its emulator is in-process) to its first cycles."""
    if case.line == FIRST_RUN:
        assert_first_cycles(*case.made)
        return
    before = set(trial_dirs(case.cwd))
    res = case.type(*CUTOFF)
    new = [d for d in trial_dirs(case.cwd) if d not in before]
    assert len(new) == 1, (new, res.returncode, res.stderr[-2000:])
    assert_first_cycles(new[0], res)
    assert_config_took(new[0], case.words[2:])


def assert_config_took(run: Path, overrides: list[str]) -> None:
    """Every dotted ``key=value`` the line types is the value in the run's config.yaml (what ran)."""
    import yaml
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(run / "config.yaml")
    for key, value in (o.split("=", 1) for o in overrides if "=" in o and "." in o.split("=", 1)[0]):
        assert OmegaConf.select(cfg, key) == yaml.safe_load(value), (key, value, OmegaConf.select(cfg, key))


def check_tui_without_terminal(case: Case) -> None:
    res = case.type()
    assert res.returncode == 2 and "needs a terminal" in res.stderr, (res.returncode, res.stderr[-2000:])
    assert not trial_dirs(case.cwd)  # refused before a run directory is made


def check_one_line_refusal(res: subprocess.CompletedProcess[str], *needles: str) -> str:
    """Exit 2, no traceback, one `dloctl: error:` line holding every needle; returns that line."""
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("dloctl: error:")]
    assert res.returncode == 2 and len(errors) == 1, (res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr
    assert all(n in errors[0] for n in needles), errors[0]
    return errors[0]


def check_franka(case: Case) -> None:
    """No arm answers here: the config must be accepted and the one line name the arm or server it could
    not reach (not a missing key)."""
    res = case.type("ui=none")
    line = check_one_line_refusal(res)
    assert "needs robot.params" not in line and "franka" in line, line


def check_real_arm_plugin(case: Case) -> None:
    from loop_helpers import plugin_site

    env = plugin_site(case.cwd, "myrobot_pkg", ARM_MODULE, "myrobot = myrobot_pkg:MyRobot", ENV)
    res = case.type("ui=none", env=env)
    assert "needs a simulating robot" not in res.stderr, res.stderr[-2000:]
    assert "myrobot: no arm answers on /dev/ttyUSB0" in res.stderr, (res.returncode, res.stderr[-2000:])  # it got to open()
    assert "Traceback" not in res.stderr
    # without the three overrides the README names, the same robot is refused before anything moves
    res = dloctl(["run", "robot=myrobot", "robot.params.port=/dev/ttyUSB0", "ui=none"], case.cwd, env)
    assert res.returncode == 2 and "needs a simulating robot" in res.stderr, res.stderr[-2000:]


def check_sweep_plan(case: Case) -> None:
    res = case.type(PLAN_ONLY)
    assert res.returncode == 0, res.stderr[-2000:]
    assert re.search(r"\d+ trials", res.stdout + res.stderr), res.stdout[-2000:]
    assert not list(case.cwd.rglob("summary.json"))  # the plan only: nothing ran


def check_help(case: Case) -> None:
    """A command too costly to run here (a live TUI, sweeps that take minutes): its --help."""
    res = dloctl([case.words[1], "--help"], case.cwd)
    assert res.returncode == 0 and f"dloctl {case.words[1]}" in res.stdout, (res.returncode, res.stderr[-2000:])


def check_run_help(case: Case) -> None:
    res = case.type()
    assert res.returncode == 0 and "exit codes" in res.stdout and "task.target_file" in res.stdout, res.stdout[-2000:]


def check_version(case: Case) -> None:
    from dloctl import __version__

    res = case.type()
    assert res.returncode == 0 and res.stdout.strip() == f"dloctl {__version__}", res.stdout + res.stderr


def check_plugins(case: Case) -> None:
    res = case.type()
    assert res.returncode == 0, res.stderr[-2000:]
    for group in ("dloctl.robot", "dloctl.perception", "dloctl.estimator", "dloctl.jacobian"):
        assert group in res.stdout, res.stdout
    assert "sim_rod" in res.stdout and "franka" in res.stdout


def check_check_plugin(case: Case) -> None:
    """`check-plugin robot=myrobot` against the Plugins section's real-arm plugin (no I/O in checks)."""
    from loop_helpers import plugin_site

    env = plugin_site(case.cwd, "myrobot_pkg", ARM_MODULE, "myrobot = myrobot_pkg:MyRobot", ENV)
    res = case.type(env=env)
    assert res.returncode == 0 and "'myrobot': conformant" in res.stdout, (res.returncode, res.stdout, res.stderr[-2000:])


def check_capture_unreachable(case: Case) -> None:
    """No OptiTrack at 10.0.0.5 here: one line naming the server it could not reach, no file written."""
    res = case.type()
    check_one_line_refusal(res, "10.0.0.5")
    assert not (case.cwd / case.words[2]).exists()


def check_recover_of_sim_run(case: Case) -> None:
    """A simulated run's config: refused in one line (recover clears a Franka's reflex), nothing asked."""
    check_one_line_refusal(case.type(), "robot=sim_rod", "robot=franka")


def check_export(case: Case) -> None:
    res = case.type()
    assert res.returncode == 0, res.stderr[-2000:]
    assert (case.run_copy / "rosbag").is_dir() and "rosbag" in res.stdout, res.stdout


def check_replay(case: Case) -> None:
    """The bag is the made run's, exported first (the README's line before)."""
    res = dloctl(["export", str(case.run_copy.relative_to(case.cwd))], case.cwd)
    assert res.returncode == 0, res.stderr[-2000:]
    res = case.type()
    assert res.returncode == 0 and "replayed" in res.stdout, (res.returncode, res.stdout[-2000:], res.stderr[-2000:])
    replays = [d for d in trial_dirs(case.cwd) if "replay" in d.name]
    assert len(replays) == 1 and check_trial_dir(replays[0]).rows


def check_mocap_serve(case: Case) -> None:
    """The emulator prints its banner with the version and rate asked, streams, and stops on Ctrl-C."""
    proc = subprocess.Popen([*DLOCTL, *case.words[1:]], cwd=case.cwd, env=ENV, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        banner = proc.stdout.readline() if proc.stdout else ""
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:  # never leave a server holding the README's port for the next test
            proc.kill()
            out, err = proc.communicate()
    assert "NatNet 4.1" in banner and "240 Hz" in banner, (banner, out, err[-2000:])
    assert "Traceback" not in err and proc.returncode in (0, 130), (proc.returncode, err[-2000:])


def check_for(line: BashLine) -> Callable[[Case], None]:
    """The check of one README command (LookupError: nobody classified it)."""
    w = line.words
    if w[:1] != ["dloctl"] or len(w) < 2:
        raise LookupError(line.text)
    by_command: dict[str, Callable[[Case], None]] = {
        "--version": check_version, "sweep": check_sweep_plan, "plugins": check_plugins,
        "check-plugin": check_check_plugin, "capture-target": check_capture_unreachable,
        "recover": check_recover_of_sim_run, "mocap": check_help, "export": check_export,  # serve: test_optitrack_perception (free port)
        "replay": check_replay, "monitor": check_help, "report": check_help,
    }
    if w[1] != "run":
        return by_command[w[1]]
    if "--help" in w:
        return check_run_help
    if "ui=tui" in w:
        return check_tui_without_terminal
    if "robot=franka" in w:
        return check_franka
    if "robot=myrobot" in w:
        return check_real_arm_plugin
    if "perception=optitrack" in w and "robot.params.mocap.serve=true" not in w:
        raise LookupError(line.text)  # an OptiTrack line without the emulator: needs a check of its own
    return check_sim_run


def skip_reason(line: BashLine) -> str | None:
    return next((why for prefix, why in SKIPPED.items() if line.text.startswith(prefix)), None)


NETWORK_WORDS = ("mocap", "optitrack", "viz=foxglove", "twin", "robot=franka", "capture-target")


def _param(line: BashLine) -> object:
    marks: list[pytest.MarkDecorator] = []
    if any(w in line.text for w in NETWORK_WORDS):
        # the README's lines use the default ports (Motive 1510/1511, Foxglove 8765): one at a time, on the
        # worker that runs the real-time tests and the twin, whose servers use ports too
        marks.append(pytest.mark.xdist_group("realtime"))
    bug = next((r for prefix, r in README_BUGS.items() if line.text.startswith(prefix)), None)
    if bug:
        marks.append(pytest.mark.xfail(strict=True, reason=f"README line {line.lineno}: {bug}"))
    return pytest.param(line, id=line.case_id, marks=marks)


def test_every_readme_bash_command_has_a_check():
    """Each command is skipped by name (SKIPPED) or has a check: a new README line cannot go untried."""
    assert len(BASH_LINES) >= 30
    unclassified = []
    for line in BASH_LINES:
        if skip_reason(line) is None:
            try:
                check_for(line)
            except (LookupError, KeyError):
                unclassified.append(f"L{line.lineno}: {line.text}")
    assert not unclassified, unclassified
    assert all(any(ln.text.startswith(p) for ln in BASH_LINES) for p in README_BUGS), "a README_BUGS entry matches no line"


def test_the_lines_not_run_here_are_the_ones_other_tests_run():
    """The lines SKIPPED names are not parametrized here (no skipped cases): they are the Quickstart's
    venv/install/suite commands and the benchmarks, and the Quickstart's two install commands are exactly
    the ones tests/test_install.py performs (`pip install .` then `pip install -e '.[dev]'`)."""
    not_run = [ln.text for ln in BASH_LINES if skip_reason(ln) is not None]
    assert "pip install ." in not_run and "pip install -e '.[dev]'" in not_run and "python -m pytest -n 2 -q -m 'not twin'" in not_run \
        and "python -m pytest -q -m twin" in not_run, not_run
    assert all(skip_reason(ln) is None for ln in BASH_LINES if ln.text.startswith("dloctl "))  # every dloctl line is run


@pytest.mark.parametrize("line", [_param(ln) for ln in BASH_LINES if skip_reason(ln) is None])
def test_readme_bash_command(line: BashLine, tmp_path: Path, made_run: tuple[Path, subprocess.CompletedProcess[str]]) -> None:
    check_for(line)(Case(line, tmp_path, made_run))


def test_readme_franka_line_with_the_arms_its_refusal_suggests_reaches_the_first_arm(tmp_path: Path) -> None:
    """The README's hardware line (refused at once when it lacks robot.params.arms) plus the
    example override that refusal prints: accepted up to the first arm, which does not answer here (no
    FCI at 172.16.0.2, or no real-time kernel) -- the one line names that arm. Once the README's line
    carries its arms, it is run as it stands (172.16.0.2 is the example host of conf/robot/franka.yaml)."""
    line = next(ln for ln in BASH_LINES if ln.text.startswith("dloctl run robot=franka"))
    write_target(tmp_path / "shape.json")
    suggested: list[str] = []
    if not any(w.startswith("robot.params.arms=") for w in line.words):  # the README's line today
        refusal = check_one_line_refusal(dloctl([*line.words[1:], "ui=none"], tmp_path), "robot.params.arms")
        m = re.search(r"e\.g\. (robot\.params\.arms='\[.*\]')", refusal)
        assert m, refusal
        suggested = shlex.split(m.group(1))
        assert len(suggested) == 1
    reached = check_one_line_refusal(dloctl([*line.words[1:], *suggested, "ui=none"], tmp_path), "arm 0 (172.16.0.2")
    assert "needs robot.params" not in reached
    assert not list(tmp_path.rglob("trace.jsonl"))  # no cycle ran
