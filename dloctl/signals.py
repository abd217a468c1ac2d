"""Signal handling for every dloctl process, in one place (the bottom layer: anyone may import it).

- ``signals_as_interrupt``: while inside, SIGINT and SIGTERM raise ``KeyboardInterrupt`` in the main
  thread, named by the signal (``"interrupted by SIGTERM"``); a second signal while the first is handled
  (the arms stopping, the summary being written) only prints a note, a third raises again; once the
  trial's summary is written (``note_trial_ended``) the first signal only prints a note. ``last_signal()``,
  ``signal_count()``, ``interrupt_reason()``, ``interrupted_by()`` and ``ended_before_signal()`` let the
  one who catches the interrupt write the right reason. ``dloctl run`` (``dloctl.cli``) and a trial
  (``dloctl.services``) use it; the terminal UI takes the same signals into its event loop and counts
  them with ``note_signal``.
- ``handling(handler, signals)``: any handler installed for the inside of a ``with`` and the previous
  ones restored (main thread only); ``sigterm_as_interrupt()``: SIGTERM is Ctrl-C (``interrupt_on_signal``)
  for a sweep's driver, a twin battery and the Motive emulator; ``ignore(sig)``: a child that must not
  take the terminal's Ctrl-C (the bag writer).

The process side (a sweep's processes dying with their parent, process groups) is ``dloctl.lifeline``,
which installs and ignores its SIGTERM through ``install``/``ignore`` from here.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from types import FrameType
from typing import Any

__all__ = [
    "Handler",
    "signals_as_interrupt",
    "deferred",
    "last_signal",
    "signal_count",
    "note_signal",
    "note_trial_ended",
    "ended_before_signal",
    "uses_interrupt_handler",
    "interrupted_by",
    "interrupt_reason",
    "interrupt_on_signal",
    "handling",
    "install",
    "sigterm_as_interrupt",
    "ignore",
]

Handler = Callable[[int, Any], Any]  # a signal handler: (signal number, the interrupted frame or None)
INTERRUPT_SIGNALS = (signal.SIGINT, signal.SIGTERM)

_last_signal: str | None = None
_signal_count = 0
_signals_at_end: int | None = None  # signal_count() when the trial's summary was written; None: not yet
_defer_depth = 0  # > 0: inside deferred(): an interrupt waits for its end
_pending: KeyboardInterrupt | None = None


def signal_count() -> int:
    """Signals taken by ``signals_as_interrupt``'s handler since it was last entered (a loop compares two
    readings: an increase is a signal during its run, whatever an earlier run left behind)."""
    return _signal_count


def interrupted_by(err: BaseException, signals_before: int) -> bool:
    """True if ``err`` is really an interrupt: a KeyboardInterrupt in its cause/context chain (one raised
    inside compiled code surfaces as SystemError), or a signal taken since ``signal_count()`` read
    ``signals_before``."""
    seen: set[int] = set()
    e: BaseException | None = err
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return _signal_count > signals_before


def last_signal() -> str | None:
    """Name of the signal ("SIGINT" or "SIGTERM") that interrupted the run, None if none did.

    Reset when ``signals_as_interrupt`` is entered. A ``KeyboardInterrupt`` with ``last_signal() is None``
    came from elsewhere (Python's own SIGINT handling outside the context, or raised by code).
    """
    return _last_signal


def interrupt_reason() -> str:
    """The summary's reason for an interrupted run: ``"interrupted by SIGTERM"`` etc."""
    return f"interrupted by {_last_signal or 'SIGINT'}"


def note_signal(signum: int) -> int:
    """Count a SIGINT/SIGTERM taken for the current run (the first one names ``last_signal()``); returns
    how many have been taken. ``_handler`` calls it, and so does a UI that takes the signals in its own
    event loop instead (the terminal UI: no ``KeyboardInterrupt`` then, see ``uses_interrupt_handler``)."""
    global _last_signal, _signal_count
    _signal_count += 1
    if _signal_count == 1:
        _last_signal = signal.Signals(signum).name
    return _signal_count


def note_trial_ended() -> None:
    """The trial has ended and its summary is written (the run writer calls this once it is): from now on
    a signal is not the trial's. Under ``signals_as_interrupt`` the first one after this only prints a note
    (closing the plugins and the bag finishes, and the summary stays as written) if no signal had come
    before; another raises."""
    global _signals_at_end
    if _signals_at_end is None:
        _signals_at_end = _signal_count


def ended_before_signal(signals_before: int) -> bool:
    """True if the trial's summary was written (:func:`note_trial_ended`) before any signal since
    ``signal_count()`` read ``signals_before``: a signal that came afterwards must not rewrite it."""
    return _signals_at_end is not None and _signals_at_end <= signals_before


def uses_interrupt_handler(signum: int) -> bool:
    """True if ``signals_as_interrupt`` currently handles ``signum`` in this process (so a UI may take it
    over for the run and must hand it back afterwards)."""
    return signal.getsignal(signum) is _handler


def _handler(signum: int, frame: FrameType | None) -> None:
    try:
        _decide(signum)
    except KeyboardInterrupt as err:
        global _pending
        if _defer_depth > 0:
            _pending = _pending or err  # raised at the end of the deferred section
            return
        raise


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """A section an interrupt does not cut in two: a signal that would raise inside it raises when it
    ends (the loop emits a cycle's record and counts it here, so the summary's iteration count and the
    trace's rows agree whenever a SIGTERM lands). Nestable; only ``signals_as_interrupt``'s handler defers."""
    global _defer_depth, _pending
    _defer_depth += 1
    try:
        yield
    finally:
        _defer_depth -= 1
        if _defer_depth == 0 and _pending is not None:
            err, _pending = _pending, None
            raise err


def _decide(signum: int) -> None:
    count = note_signal(signum)
    if _signals_at_end == 0:  # the trial had ended by itself before this signal: its summary is kept either way
        if count == 1:  # let its clean-up (closing the plugins, the bag) finish
            print(f"dloctl: {signal.Signals(signum).name} after the trial had ended: finishing the clean-up, the summary "
                  "stays as written; signal again to abort at once", file=sys.stderr, flush=True)
            return
        raise KeyboardInterrupt(f"interrupted again by {signal.Signals(signum).name}")
    if count == 1:
        raise KeyboardInterrupt(interrupt_reason())
    if count == 2:
        # the first one is still being handled (arms stopping, summary being written): let it finish
        print("dloctl: stopping the arms and writing the summary; signal again to abort at once", file=sys.stderr, flush=True)
        return
    raise KeyboardInterrupt(f"interrupted again by {signal.Signals(signum).name}")


@contextlib.contextmanager
def signals_as_interrupt(signals: tuple[signal.Signals, ...] = INTERRUPT_SIGNALS) -> Iterator[Callable[[], str | None]]:
    """While inside, each of ``signals`` raises ``KeyboardInterrupt`` in the main thread (Ctrl-C's way).

    The first signal raises; a second one while the first is being handled only prints a note (so the arms'
    stop and the summary are not themselves interrupted); a third raises again. Once the trial has ended by
    itself (:func:`note_trial_ended` before any signal), the first signal only prints a note and the next
    raises. The previous handlers are restored on exit (:func:`handling`). Outside the main thread (where
    handlers cannot be installed) this does nothing. Yields ``last_signal``.
    """
    global _last_signal, _signal_count, _signals_at_end, _pending
    if not _is_main_thread():
        yield last_signal
        return
    _last_signal, _signal_count, _signals_at_end, _pending = None, 0, None, None
    try:
        with handling(_handler, signals):
            yield last_signal
    finally:
        _last_signal = None  # a later Ctrl-C outside the context is not this run's signal


def _is_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


# ------------------------------------------------------------------------------ other handlers, scoped


def interrupt_on_signal(signum: int, frame: object) -> None:
    """A signal handler: note the signal (the exit line names it) and raise KeyboardInterrupt, Ctrl-C's way
    (no second-signal grace: for a process with nothing to finish but stopping its children)."""
    note_signal(signum)  # the one line at exit names the signal that came (SIGTERM, not "SIGINT")
    raise KeyboardInterrupt(interrupt_reason())


def install(signum: int, handler: Handler | int) -> Handler | int | None:
    """``signal.signal(signum, handler)`` (``handler`` may be ``signal.SIG_IGN``/``SIG_DFL``); returns the
    previous handler. Raises ValueError outside the main thread (as ``signal.signal`` does)."""
    return signal.signal(signum, handler)


def ignore(signum: int) -> None:
    """Ignore ``signum`` in this process from now on (the bag writer ignores the terminal's SIGINT: the loop
    it serves ends the recording)."""
    install(signum, signal.SIG_IGN)


@contextlib.contextmanager
def handling(handler: Handler, signals: tuple[signal.Signals, ...] = INTERRUPT_SIGNALS) -> Iterator[None]:
    """While inside, ``handler`` handles each of ``signals``; the previous handlers are restored on exit.
    Outside the main thread (where handlers cannot be installed) this does nothing."""
    if not _is_main_thread():
        yield
        return
    previous = {s: install(s, handler) for s in signals}
    try:
        yield
    finally:
        for s, h in previous.items():
            install(s, h if h is not None else signal.SIG_DFL)


def sigterm_as_interrupt() -> contextlib.AbstractContextManager[None]:
    """While inside, SIGTERM (a kill, a cancelled batch job) raises KeyboardInterrupt as Ctrl-C does
    (:func:`interrupt_on_signal`); SIGINT keeps Python's own handler."""
    return handling(interrupt_on_signal, (signal.SIGTERM,))
