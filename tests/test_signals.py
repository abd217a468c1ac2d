"""dloctl.signals (every process's signal handling) and lifeline.stop_process (a child's bounded stop).

The reference is POSIX signal semantics (signal(7)): a handler installed with ``signal.signal`` runs in the
main thread at the next bytecode; SIG_IGN'd signals are not delivered; SIGKILL cannot be caught.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from dloctl import lifeline, signals


def _raise_soon(sig: int) -> None:
    os.kill(os.getpid(), sig)
    time.sleep(5)  # the handler runs at the next bytecode; never reached


def test_handling_installs_for_the_inside_and_restores_the_previous_handlers() -> None:
    seen: list[int] = []
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with signals.handling(lambda s, _f: seen.append(s)):
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.01)
    assert seen == [signal.SIGTERM, signal.SIGINT]
    assert {s: signal.getsignal(s) for s in before} == before


def test_handling_outside_the_main_thread_does_nothing() -> None:
    errors: list[BaseException] = []

    def body() -> None:
        try:
            with signals.handling(lambda s, _f: None):
                pass
        except BaseException as err:  # noqa: BLE001  # the test says what was raised
            errors.append(err)

    before = signal.getsignal(signal.SIGTERM)
    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert errors == [] and signal.getsignal(signal.SIGTERM) is before


def test_sigterm_as_interrupt_raises_named_keyboard_interrupt_and_leaves_sigint_alone() -> None:
    before_int, before_term = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with signals.signals_as_interrupt():  # resets the counters this test reads
        pass
    with pytest.raises(KeyboardInterrupt, match="interrupted by SIGTERM"), signals.sigterm_as_interrupt():
        assert signal.getsignal(signal.SIGINT) is before_int
        _raise_soon(signal.SIGTERM)
    assert signal.getsignal(signal.SIGTERM) is before_term
    assert signals.signal_count() == 1


def test_signals_as_interrupt_second_signal_is_a_note_third_raises(capsys: pytest.CaptureFixture[str]) -> None:
    with signals.signals_as_interrupt():
        with pytest.raises(KeyboardInterrupt, match="^interrupted by SIGINT$"):
            _raise_soon(signal.SIGINT)
        os.kill(os.getpid(), signal.SIGTERM)  # while the first is handled: a note, no raise
        time.sleep(0.01)
        assert "signal again to abort at once" in capsys.readouterr().err
        with pytest.raises(KeyboardInterrupt, match="interrupted again by SIGTERM"):
            _raise_soon(signal.SIGTERM)
        assert signals.signal_count() == 3 and signals.last_signal() == "SIGINT"
    assert signals.last_signal() is None  # outside, a later Ctrl-C is not this run's


def test_after_the_trial_ended_the_first_signal_only_notes(capsys: pytest.CaptureFixture[str]) -> None:
    with signals.signals_as_interrupt():
        signals.note_trial_ended()
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.01)
        assert "after the trial had ended" in capsys.readouterr().err
        assert signals.ended_before_signal(0)
        with pytest.raises(KeyboardInterrupt, match="interrupted again by SIGINT"):
            _raise_soon(signal.SIGINT)


def test_interrupted_by_follows_the_cause_chain_and_the_count() -> None:
    with signals.signals_as_interrupt():
        try:
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as inner:
                raise SystemError("inside compiled code") from inner
        except SystemError as err:
            assert signals.interrupted_by(err, 0)
        assert not signals.interrupted_by(ValueError("no"), 0)
        signals.note_signal(signal.SIGTERM)
        assert signals.interrupted_by(ValueError("after a swallowed signal"), 0)
        assert signals.interrupt_reason() == "interrupted by SIGTERM"


def test_ignore_in_a_child_keeps_it_running_through_sigint() -> None:
    code = ("import signal, sys, time; from dloctl.signals import ignore; ignore(signal.SIGINT); "
            "print('ready', flush=True); time.sleep(0.5); sys.exit(7)")
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None and child.stdout.readline().strip() == "ready"
    child.send_signal(signal.SIGINT)
    assert child.wait(timeout=30) == 7  # exited by itself: SIGINT was ignored


def test_stop_process_kills_a_child_that_ignores_the_signal() -> None:
    code = "import signal, time; signal.signal(signal.SIGINT, signal.SIG_IGN); print('ready', flush=True); time.sleep(60)"
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None and child.stdout.readline().strip() == "ready"
    assert lifeline.stop_process(child, signal.SIGINT, 0.3, kill_wait_s=10.0) == -signal.SIGKILL


def test_stop_process_lets_a_child_end_on_the_signal_and_tolerates_an_ended_one() -> None:
    child = subprocess.Popen([sys.executable, "-c", "import time; print('ready', flush=True); time.sleep(60)"],
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout is not None and child.stdout.readline().strip() == "ready"
    assert lifeline.stop_process(child, signal.SIGTERM, 30.0) == -signal.SIGTERM
    assert lifeline.stop_process(child, signal.SIGTERM, 30.0) == -signal.SIGTERM  # gone already: same code


def test_stop_process_of_a_group_reaches_its_other_members() -> None:
    # the leader starts a grandchild in its group and ignores SIGTERM; the grandchild does not
    code = ("import signal, subprocess, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "g = subprocess.Popen([sys.executable, '-c', 'import signal, time; signal.signal(signal.SIGTERM, signal.SIG_DFL); "
            "time.sleep(60)']); print(g.pid, flush=True); time.sleep(60)")
    leader = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, start_new_session=True)
    assert leader.stdout is not None
    grandchild = int(leader.stdout.readline())
    assert lifeline.stop_process(leader, signal.SIGTERM, 0.5, group=True) == -signal.SIGKILL
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and _alive(grandchild):
        time.sleep(0.05)
    assert not _alive(grandchild)


def _alive(pid: int) -> bool:
    """True while ``pid`` exists and is not a zombie (/proc/<pid>/stat field 3)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
    except OSError:
        return False
    return stat[stat.rfind(")") + 2] not in "ZX"


def test_the_motive_emulator_stops_on_sigterm_like_ctrl_c() -> None:
    """``dloctl mocap serve`` under ``sigterm_as_interrupt``: SIGTERM ends the server's wait, it stops and
    says how many frames it sent, exit 0 (as Ctrl-C does), not the default death by SIGTERM (-15)."""
    from test_natnet_client import free_port

    proc = subprocess.Popen([sys.executable, "-m", "dloctl.cli", "mocap", "serve", "--command-port", str(free_port()),
                             "--data-port", str(free_port()), "--duration", "60", "--object", "steel_cable"],  # no default port
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and "Ctrl-C stops" in proc.stdout.readline()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0 and out.startswith("sent ") and "Traceback" not in err, (proc.returncode, out, err)


def test_a_signal_inside_a_deferred_section_raises_at_its_end() -> None:
    """signals_as_interrupt + deferred(): a SIGTERM that lands between a cycle's record and its count
    waits for the section's end (the summary's iterations equal the trace's rows: a full-suite run
    once saw 726 against 727); outside the section it raises at once."""
    import os
    import signal as sig

    from dloctl.signals import deferred, signals_as_interrupt

    done = []
    with signals_as_interrupt():
        with pytest.raises(KeyboardInterrupt, match="SIGTERM"), deferred():
            os.kill(os.getpid(), sig.SIGTERM)
            for _ in range(1000):  # the handler runs between bytecodes: give it some
                pass
            done.append("record")
            done.append("count")
        assert done == ["record", "count"]
    with signals_as_interrupt(), pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), sig.SIGTERM)
        for _ in range(100000):
            pass
        done.append("never")
    assert "never" not in done
