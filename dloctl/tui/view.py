"""What the TUI shows of one trial, folded from its records; no Textual here.

The same :class:`TrialView` is fed by the live sink and by the monitor (trace rows read from disk, typed
by :class:`dloctl.tui.follow.TraceFollower`): :meth:`TrialView.add` takes an ``IterationRecord`` (a row
mapping is typed first, :func:`dloctl.loop.records.from_row`), so its fields are read by attribute.
A hand-written row may hold ``null`` or an integer where the record has a float, so numbers still go
through :func:`num`.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from dloctl.loop.records import IterationRecord, RunSetup, TrialSummary, from_row
from dloctl.tui.cycles import PAUSED, PauseLog, PeriodWatch

__all__ = ["TrialView", "Series", "num", "record_of", "print_summary", "STALE_AFTER_S", "PHASES", "OVERRUN_FLAG"]

PHASES = ("perception", "estimation", "jacobian", "law", "robot", "cycle")
# The records carry no frame age, so staleness is inferred from markers that repeat bit for bit (the
# perception contract returns the previous frame, same seq, between frames). 0.1 s is ten 100 Hz control
# periods, longer than any motion-capture or camera frame interval we drive; the supervisor's own stale
# timeout (controller.safety.stale_timeout_s, 0.5 s by default) is the real limit and stops the trial.
STALE_AFTER_S = 0.1
_WINDOW = 50  # iterations averaged for the rates, the per-phase timing and the period's spread
OVERRUN_FLAG = "OVERRUNS"  # the status line's flag of cycles that overran their period (clock=realtime)


def num(value: Any) -> float:
    """A record's number as float; ``None`` (a NaN on disk) and junk become NaN."""
    if value is None:
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def record_of(record: IterationRecord | Mapping[str, Any]) -> IterationRecord:
    """An ``IterationRecord`` as it is, a trace row (a mapping) typed (keys it lacks unknown:
    :func:`~dloctl.loop.records.from_row`'s ``partial``). Raises ``TypeError`` for anything else."""
    if isinstance(record, IterationRecord):
        return record
    if isinstance(record, Mapping):
        return from_row(record, partial=True)
    raise TypeError(f"not a record: {type(record).__name__}")


def print_summary(summary: Any, stream: Any = None) -> None:
    """Print the summary line a console run (``ui=none``) ends with, for a ``TrialSummary``: what the
    CLI prints after the TUI has closed (the same formatter, :class:`dloctl.loop.sinks.ConsoleSink`)."""
    from dloctl.loop.sinks import ConsoleSink

    ConsoleSink(stream).on_end(summary)


class Series:
    """A growing float array, amortized O(1) append, read as a NumPy view."""

    def __init__(self) -> None:
        self._data = np.empty(256)
        self._n = 0

    def append(self, value: float) -> None:
        if self._n == len(self._data):
            self._data = np.concatenate([self._data, np.empty(len(self._data))])
        self._data[self._n] = value
        self._n += 1

    @property
    def values(self) -> np.ndarray:
        return self._data[: self._n]

    def __len__(self) -> int:
        return self._n


class TrialView:
    """Setup, per-iteration history (time, per-point/mean/max error, σ_min) and the latest record.

    Units as in the trace: time [s], errors [mm], positions [m], twists [m/s, rad/s], timing [ms].
    :attr:`setup` is the trial's :class:`RunSetup` (None until :meth:`start`: the panels then show their
    fallbacks). ``timeout_s`` is the task's limit on active (unpaused) loop time [s], as :meth:`start` is
    given it from the run's config (setup.json does not carry it); NaN when unknown.
    """

    def __init__(self, setup: RunSetup | None = None) -> None:
        self.setup: RunSetup | None = setup
        self.summary: TrialSummary | None = None
        self.time_s = Series()
        self.mean_mm = Series()
        self.max_mm = Series()
        self.sigma_min = Series()
        self.fold_margin = Series()  # h of the fold guard (NaN in traces written before it existed)
        self.fold_state = ""  # what the guard did in the record of the last finite h: free, ascent, barrier
        self.point_mm: list[Series] = []
        self.record: IterationRecord | None = None  # the latest record (the panels read its attributes)
        self.model_points: list[list[float]] | None = None  # last model control points at Γ̂0 [m]
        # the rods as node positions [m], world frame, when the records carry them: the model's shape at
        # Γ̂0 (``model_shape``) and, in simulation, the object's true shape (``true_shape``)
        self.model_shape: list[list[float]] | None = None
        self.true_shape: list[list[float]] | None = None
        self.iterations = 0
        self.held_cycles = 0  # cycles held for a reason other than a pause (missing markers, the guard)
        self.pauses = PauseLog()
        self.periods = PeriodWatch(_WINDOW)
        # the latest record's cosine of the loop's window (NaN: too little motion in it), and the last
        # defined one with its iteration
        self.cosine = math.nan
        self.last_cosine: tuple[float, int] | None = None
        self.timeout_s = math.nan
        self.frames_dropped = 0
        self.gain = math.nan
        self.events: deque[str] = deque(maxlen=4)
        self.frame_age_s = 0.0
        self._last_markers: Any = None
        self._last_new_frame_t = 0.0
        self._wall: deque[tuple[int, float]] = deque(maxlen=_WINDOW + 1)  # (iterations, wall_s)
        self._timing: deque[Mapping[str, Any]] = deque(maxlen=_WINDOW)
        self._compute_ms: deque[float] = deque(maxlen=_WINDOW)  # compute time of the updating cycles

    # ------------------------------------------------------------------ feeding
    def start(self, setup: RunSetup, timeout_s: float = math.nan) -> None:
        """The trial's setup (live: what the loop hands its sinks; read back: :func:`read_setup`'s), read
        by the panels through its attributes; ``timeout_s`` [s]: the task's timeout from the run's config
        (NaN when unknown)."""
        self.setup = setup
        self.timeout_s = num(timeout_s)

    def end(self, summary: TrialSummary) -> None:
        """The trial's summary (live, or read back by :func:`dloctl.loop.runfiles.read_summary`)."""
        self.summary = summary

    def add(self, record: IterationRecord | Mapping[str, Any]) -> None:
        """Fold one cycle's record into the history (see :func:`record_of`)."""
        r = record_of(record)
        t = num(r.time_s)
        errors = [num(e) for e in r.errors_mm or []]
        while len(self.point_mm) < len(errors):
            self.point_mm.append(Series())
            for _ in range(len(self.time_s)):
                self.point_mm[-1].append(math.nan)
        self.time_s.append(t)
        for i, s in enumerate(self.point_mm):
            s.append(errors[i] if i < len(errors) else math.nan)
        mean = num(r.mean_error_mm) if errors and all(e == e for e in errors) else math.nan
        self.mean_mm.append(mean)
        self.max_mm.append(num(r.max_error_mm) if mean == mean else math.nan)
        self.sigma_min.append(num(r.sigma_min))
        self._fold(r)
        # a row without its number (hand-written) is the next one
        self.iterations = (r.iteration if r.iteration >= 0 else self.iterations) + 1
        paused = r.hold_reason == PAUSED
        self.pauses.add(t, paused)
        self.held_cycles += bool(r.held) and not paused
        self.periods.add(self.iterations - 1, num(r.period_s), bool(r.overrun))
        self.cosine = num(r.cosine)
        if math.isfinite(self.cosine):
            self.last_cosine = (self.cosine, self.iterations - 1)
        self.frames_dropped += int(r.frames_dropped or 0)
        self.gain = num(r.gain)
        if r.event:
            self.events.append(f"it {self.iterations - 1}: {r.event}")
        self._frame(r, t)
        self._wall.append((self.iterations, num(r.wall_s)))
        timing = r.timing_ms or {}
        self._timing.append(timing)
        if r.updated and not r.held:
            compute = num(timing.get("cycle")) - num(timing.get("robot", 0.0))
            if compute > 0:
                self._compute_ms.append(compute)
        self.record = r

    def _fold(self, r: IterationRecord) -> None:
        """The fold guard's margin h and state (free, ascent, barrier) of record ``r``."""
        h = num(r.fold_margin)
        self.fold_margin.append(h)
        if math.isfinite(h):  # held / tracking cycles record NaN and no guard state: keep the last
            self.fold_state = "barrier" if r.fold_barrier else "ascent" if r.fold_guarded else "free"

    def _frame(self, r: IterationRecord, t: float) -> None:
        """The perception's frame age (markers repeated bit for bit: no new frame) and the rods of record
        ``r`` at time ``t`` [s]: model control points, model and true shape [m], world frame."""
        if r.markers != self._last_markers:
            self._last_markers = r.markers
            self._last_new_frame_t = t
        self.frame_age_s = t - self._last_new_frame_t
        if r.model_points and all(v is not None and v == v for p in r.model_points for v in p):
            self.model_points = r.model_points
        for shape, key in ((r.model_shape, "model_shape"), (r.true_shape, "true_shape")):
            if shape and all(v is not None and v == v for p in shape for v in p):
                setattr(self, key, shape)

    # ------------------------------------------------------------------ derived
    @property
    def n_points(self) -> int:
        return len(self.point_mm)

    @property
    def tolerance_mm(self) -> float:
        """The task's tolerance [mm]; 1.0 before the setup is known."""
        return num(self.setup.tolerance_mm) if self.setup is not None else 1.0

    @property
    def dt_s(self) -> float:
        """The control period [s]; NaN before the setup is known."""
        return num(self.setup.dt_s) if self.setup is not None else math.nan

    def remaining_s(self) -> float:
        """Active loop time left before the task's timeout [s] (negative past it); NaN when unknown."""
        if not len(self.time_s):
            return self.timeout_s
        return self.timeout_s - self.pauses.active_s(float(self.time_s.values[-1]))

    def _record_mapping(self, name: str) -> dict[str, Any]:
        """The latest record's mapping field ``name`` as a dict, ``{}`` when absent or not a mapping."""
        status = getattr(self.record, name, None) if self.record is not None else None
        return dict(status) if isinstance(status, Mapping) else {}

    def jacobian_status(self) -> dict[str, Any]:
        """The latest record's ``jacobian_status`` (an observing Jacobian's weight, trust, probing, ...),
        ``{}`` when the Jacobian does not observe."""
        return self._record_mapping("jacobian_status")

    def response_status(self) -> dict[str, Any]:
        """The latest record's ``response`` (controller.response: readings in its window, τ, the learned
        map's weight, the dither), ``{}`` when it is off."""
        return self._record_mapping("response")

    def current_errors_mm(self) -> list[float]:
        return [s.values[-1] if len(s) else math.nan for s in self.point_mm]

    def last_good(self, series: Series) -> float:
        """The latest finite value of ``series`` (a held cycle with missing markers has NaN errors)."""
        v = series.values
        finite = v[np.isfinite(v)]
        return float(finite[-1]) if finite.size else math.nan

    def wall_rate_hz(self) -> float:
        """Iterations per second of wall time over the last ``_WINDOW`` records (how fast the trial runs;
        a trimmed trace that skips iterations still gives it). NaN until two records have a wall time."""
        w = [(k, t) for k, t in self._wall if t == t]
        if len(w) < 2 or w[-1][1] <= w[0][1]:
            return math.nan
        return (w[-1][0] - w[0][0]) / (w[-1][1] - w[0][1])

    def compute_rate_hz(self) -> float:
        """1000 / median compute time [ms] (cycle minus robot: perception..supervisor) of the updating
        cycles among the last ``_WINDOW``: the rate the controller could run at, the summary's
        ``compute_rate_hz`` over a window. NaN before the first shape step."""
        return 1e3 / float(np.median(self._compute_ms)) if self._compute_ms else math.nan

    def phase_ms(self) -> dict[str, float]:
        """Mean per-phase time [ms] over the cycles of the window that ran that phase."""
        out = {}
        for phase in PHASES:
            vals = [num(t.get(phase)) for t in self._timing if t.get(phase) is not None]
            vals = [v for v in vals if v == v]
            out[phase] = float(np.mean(vals)) if vals else math.nan
        return out

    @property
    def finished(self) -> bool:
        return self.summary is not None

    def status(self) -> tuple[str, str]:
        """(state, detail): state is waiting, running, paused, holding, converged, not converged,
        safety stop, interrupted or error; detail says why."""
        if self.summary is not None:
            return self.summary.status.replace("_", " "), self.summary.reason
        if self.record is None:
            return "waiting", "no iteration yet"
        reason = str(self.record.hold_reason or "")
        if reason == PAUSED:
            return "paused", "arms holding"
        if self.record.held:
            return "holding", reason
        return "running", ""

    def flags(self) -> list[str]:
        """Warnings for the status line: overruns and period jitter (clock=realtime), stale perception,
        dropped frames, held cycles (pauses are not held cycles: the status says PAUSED)."""
        out = []
        if self.periods.overruns:
            out.append(f"{OVERRUN_FLAG} {self.periods.overruns} of {self.periods.cycles} cycles")
        if self.periods.jitter_flagged(self.dt_s):
            _, std, dev = self.periods.spread_ms(self.dt_s)
            out.append(f"period jitter ±{std:.2f} ms (max {dev:.1f} ms off {self.dt_s * 1e3:g} ms)")
        if self.record is not None and self.frame_age_s > STALE_AFTER_S:
            out.append(f"perception stale {self.frame_age_s:.2f} s")
        if self.frames_dropped:
            out.append(f"frames dropped {self.frames_dropped}")
        if self.held_cycles:
            out.append(f"held cycles {self.held_cycles}")
        return out
