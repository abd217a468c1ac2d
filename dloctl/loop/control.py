"""Thread-safe handle to steer a running loop (pause, safe stop, interrupt, gain) from a UI or a signal."""

from __future__ import annotations

import threading

__all__ = ["LoopControl"]


class LoopControl:
    """Requests are taken by the loop at the start of the next cycle; the safety supervisor still
    filters every command, so nothing here can bypass it."""

    def __init__(self, gain: float, gain_min: float, gain_max: float, gain_step: float) -> None:
        self._lock = threading.Lock()
        self._paused = False
        self._stop_reason = ""
        self._interrupt_reason = ""
        self._gain = gain
        self.gain_min, self.gain_max, self.gain_step = gain_min, gain_max, gain_step
        self._events: list[str] = []

    @property
    def paused(self) -> bool:
        with self._lock:
            return self._paused

    @property
    def stop_reason(self) -> str:
        with self._lock:
            return self._stop_reason

    @property
    def interrupt_reason(self) -> str:
        """Non-empty once :meth:`request_interrupt` was called: the loop stops the arms and ends the
        trial with status ``interrupted`` and this reason."""
        with self._lock:
            return self._interrupt_reason

    @property
    def gain(self) -> float:
        with self._lock:
            return self._gain

    def toggle_pause(self) -> bool:
        with self._lock:
            self._paused = not self._paused
            self._events.append("paused" if self._paused else "resumed")
            return self._paused

    def request_stop(self, reason: str = "safe stop requested by the operator") -> None:
        with self._lock:
            if not self._stop_reason:
                self._stop_reason = reason

    def request_interrupt(self, reason: str = "interrupted") -> None:
        """End the trial as interrupted (ctrl+c in the TUI; a signal caught outside the loop's thread).
        The first reason given is kept."""
        with self._lock:
            if not self._interrupt_reason:
                self._interrupt_reason = reason

    def change_gain(self, steps: int) -> float:
        """Move K by ``steps`` x gain_step, clipped to [gain_min, gain_max]; returns the new K."""
        with self._lock:
            old = self._gain
            new = min(self.gain_max, max(self.gain_min, round(old + steps * self.gain_step, 12)))
            if new != old:
                self._gain = new
                self._events.append(f"gain {old:.4g} -> {new:.4g}")
            return new

    def take_events(self) -> str:
        with self._lock:
            ev, self._events = self._events, []
        return "; ".join(ev)
