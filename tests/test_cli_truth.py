"""The CLI as a new user meets it (issue 28): what it says is true and the same across commands —
subprocesses typed the way a user types them, exit codes, one-line messages."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

DLOCTL = [sys.executable, "-m", "dloctl.cli"]
ENV = {**os.environ, "NUMBA_CACHE_DIR": os.environ.get("NUMBA_CACHE_DIR", "/tmp/numba-cache")}


def dloctl(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*DLOCTL, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=ENV)


def one_error_line(res: subprocess.CompletedProcess[str]) -> str:
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("dloctl: error: "), res.stderr[-2000:]
    return lines[0]


@pytest.mark.parametrize(
    "plugin, params",
    [("robot=nosuch", []), ("robot=sim_rod", ["robot.params.bogus=1"]), ("robot=sim_rod", ["robot.params.bending_factor=-1"]),
     ("jacobian=fd", ["jacobian.params.scheme=back"])],
)
def test_check_plugin_refuses_what_run_refuses_with_the_same_line_exit_2(tmp_path, plugin, params):
    run = dloctl("run", plugin, *params, "ui=none", cwd=tmp_path)
    check = dloctl("check-plugin", plugin, *params, cwd=tmp_path)
    assert run.returncode == 2 and check.returncode == 2, (run.returncode, check.returncode, check.stdout, check.stderr)
    assert one_error_line(check) == one_error_line(run)
    assert check.stdout == ""  # no conformance report for a command line that names no checkable plugin
    assert not (tmp_path / "runs").exists()


def test_check_plugin_good_parameters_still_run_the_checks(tmp_path):
    res = dloctl("check-plugin", "robot=sim_rod", "robot.params.bending_factor=2", "arms=1", cwd=tmp_path, timeout=300)
    assert res.returncode == 0 and res.stdout.strip() == "robot plugin 'sim_rod': conformant", res.stdout + res.stderr[-2000:]


@pytest.mark.parametrize(
    "override, line",
    [("objet=steel_cable", "unknown key 'objet': did you mean 'object'?"),
     ("+objet=steel_cable", "unknown key 'objet': did you mean 'object'?"),
     ("controler.gain=0.2", "unknown key 'controler': did you mean 'controller'?"),
     ("task.timout_s=3", "unknown key 'task.timout_s': did you mean 'task.timeout_s'?")],
)
def test_misspelt_key_is_one_line_with_the_likely_key_exit_2(tmp_path, override, line):
    res = dloctl("run", override, "ui=none", cwd=tmp_path)
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert one_error_line(res) == f"dloctl: error: {line}"
    assert "+objet" not in res.stderr and "To append" not in res.stderr  # not Hydra's hint, which is refused next
    assert not (tmp_path / "runs").exists()


def test_unknown_key_without_a_close_match_lists_the_valid_ones(tmp_path):
    res = dloctl("run", "zzz=1", "ui=none", cwd=tmp_path)
    assert res.returncode == 2
    err = one_error_line(res)
    assert err.startswith("dloctl: error: unknown key 'zzz'; valid top-level keys: ") and "object" in err and "seed" in err


SLOW_CLOSE_MODULE = '''
"""sim_rod whose close() takes a while (as a real arm's may): the trial has ended and written its summary
when it is called, so a signal meanwhile comes during the clean-up."""

import os
import time
from pathlib import Path

from dloctl_plugins.robots.sim_rod import SimRodRobot


class SlowCloseRobot(SimRodRobot):
    closed = False

    def close(self):
        if not self.closed:
            self.closed = True
            Path(os.environ["SLOW_CLOSE_MARKER"]).write_text("closing", encoding="utf-8")
            time.sleep(float(os.environ["SLOW_CLOSE_S"]))
        super().close()
'''


@pytest.fixture
def slow_close_site(tmp_path: Path) -> dict[str, str]:
    from loop_helpers import plugin_site

    env = plugin_site(tmp_path, "slow_close_robot", SLOW_CLOSE_MODULE, "slowclose = slow_close_robot:SlowCloseRobot", ENV)
    return {**env, "SLOW_CLOSE_MARKER": str(tmp_path / "closing"), "SLOW_CLOSE_S": "4", "PYTHONUNBUFFERED": "1"}


def test_sigterm_after_the_trial_ended_keeps_its_summary(tmp_path, slow_close_site):
    import json
    import signal
    import time

    run_dir = tmp_path / "run"
    proc = subprocess.Popen([*DLOCTL, "run", "object=rubber_band", "robot=slowclose", "seed=3", "task.max_iterations=5", "ui=none",
                             f"hydra.run.dir={run_dir}"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=slow_close_site)
    marker = tmp_path / "closing"
    deadline = time.monotonic() + 240
    while not marker.exists():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the trial did not end"
        time.sleep(0.02)
    written = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))  # the trial's own, before the signal
    assert written["status"] == "not_converged" and written["iterations"] == 5, written
    proc.send_signal(signal.SIGTERM)  # while the robot is still closing
    out, err = proc.communicate(timeout=60)
    after = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    assert after == written, (after["status"], after["reason"], err[-2000:])  # not rewritten as interrupted
    assert proc.returncode == 3, (proc.returncode, err[-2000:])  # the trial's exit code (not converged), not 130
    assert "SIGTERM after the trial had ended" in err and "Traceback" not in err, err[-2000:]


def test_after_the_trial_ended_the_first_signal_only_notes_and_the_next_aborts(capsys):
    import signal
    import time

    from dloctl import signals

    with signals.signals_as_interrupt():
        assert not signals.ended_before_signal(0)
        signals.note_trial_ended()
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)  # the handler runs here: a note, no KeyboardInterrupt
        assert signals.signal_count() == 1 and signals.ended_before_signal(0)
        assert "SIGTERM after the trial had ended" in capsys.readouterr().err
        with pytest.raises(KeyboardInterrupt, match="interrupted again by SIGTERM"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
    with signals.signals_as_interrupt():  # a new run: its trial has not ended, a signal interrupts it
        assert not signals.ended_before_signal(0)
        with pytest.raises(KeyboardInterrupt, match="interrupted by SIGTERM"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)


def test_a_trial_that_never_reached_1mm_says_never_below_1mm(tmp_path):
    res = dloctl("run", "object=steel_cable", "task.timeout_s=0.3", "ui=console", cwd=tmp_path)
    assert res.returncode == 3, res.stderr[-2000:]
    last = [ln for ln in res.stdout.splitlines() if ln.startswith("dloctl: not_converged")]
    assert last and "never below 1 mm" in last[0] and "at never" not in last[0], res.stdout[-2000:]


def test_a_quiet_sweep_without_report_prints_its_outcomes(tmp_path):
    out = tmp_path / "sw"
    res = dloctl("sweep", "battery=biarm35", "object=steel_cable", "seeds=0-1", "task.timeout_s=0.3", "-j", "1", "-q",
                 "--no-report", "--out", str(out), cwd=tmp_path, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    lines = [ln for ln in res.stdout.splitlines() if "trials:" in ln]
    assert lines == [f"dloctl sweep: steel_cable: 2 trials: 2 not_converged; dloctl report {out} builds the report"], res.stdout


ARMS = "robot.params.arms=[{host: 172.16.0.2, holds: s0}, {host: 172.16.0.3, holds: sL, base_pose: [0.8,0,0,0,0,3.14159]}]"


def test_franka_without_arms_is_refused_at_once_naming_the_key(tmp_path):
    """robot=franka without robot.params.arms used to fall back to the default host 172.16.0.2 and fail
    after about a minute of connecting: now one line naming the key, before anything is built."""
    res = dloctl("run", "robot=franka", "task.initial=current", "perception=optitrack", cwd=tmp_path, timeout=60)
    assert res.returncode == 2
    line = one_error_line(res)
    assert line.startswith("dloctl: error: robot=franka needs robot.params.arms: the cell's arms, e.g. robot.params.arms=")
    assert not (tmp_path / "runs").exists()


def test_real_arms_with_the_simulation_defaults_get_one_line_naming_the_three_overrides(tmp_path):
    """A robot that drives real arms with the defaults task.initial=random, task.target=random and
    perception=sim: one line saying all three overrides to give (it was refused three times, one a run)."""
    res = dloctl("run", "robot=franka", ARMS, cwd=tmp_path, timeout=60)
    assert res.returncode == 2
    line = one_error_line(res)
    assert "robot=franka drives real arms, but task.initial=random, task.target=random, perception=sim: each needs a simulating robot" in line
    for give in ("task.initial=current", "task.target=file task.target_file=PATH", "perception=optitrack"):
        assert give in line
    res = dloctl("run", "robot=franka", ARMS, "task.initial=current", "perception=optitrack", cwd=tmp_path, timeout=60)
    assert one_error_line(res).endswith("task.target=random needs a simulating robot (robot=sim_rod): "
                                        "give task.target=file task.target_file=PATH (or points)")


def test_tui_without_a_terminal_is_refused_with_one_line(tmp_path):
    """ui=tui with stdin and stdout not a terminal (a pipe here): refused before the run dir exists,
    instead of a trial whose app could neither draw nor read keys."""
    res = subprocess.run([*DLOCTL, "run", "ui=tui"], cwd=tmp_path, capture_output=True, text=True, timeout=60, env=ENV,
                         stdin=subprocess.DEVNULL)
    assert res.returncode == 2
    assert one_error_line(res).startswith("dloctl: error: ui=tui needs a terminal")
    assert not (tmp_path / "runs").exists()


def test_simulates_reads_the_robot_class_before_it_is_built():
    from dloctl import registry

    assert registry.simulates(registry.load_class("robot", "sim_rod"))
    assert registry.simulates(registry.load_class("robot", "der_rod"))
    assert not registry.simulates(registry.load_class("robot", "franka"))
