"""The run formats: in-memory records of a trial and their on-disk form.

A run directory holds ``setup.json`` (:class:`RunSetup`, written at start), ``trace.jsonl`` (one
:class:`IterationRecord` per line as :func:`to_row` flattens it, appended and flushed each iteration, so
a run killed at any moment keeps every completed iteration and ``pandas.read_json(path, lines=True)``
reads it) and ``summary.json`` (:class:`TrialSummary`, written at the end). ``setup.json`` and
``summary.json`` carry ``schema_version`` (:data:`SCHEMA_VERSION`); the trace's version is its
setup's. NaN is written as ``null``. Read them back with :mod:`dloctl.loop.runfiles`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields
from typing import Any, TypeGuard

import numpy as np
import orjson

from dloctl.jsonio import json_default

__all__ = [
    "IterationRecord", "TrialSummary", "to_row", "row_json", "json_default", "read_trace", "upgrade_summary", "STATUS_CONVERGED",
    "STATUS_NOT_CONVERGED", "STATUS_SAFETY_STOP", "STATUS_INTERRUPTED", "STATUS_ERROR", "RENAMED_SUMMARY_KEYS",
    "SCHEMA_VERSION", "RunSetup", "STATUSES", "from_row", "schema_problems", "required_keys",
    "derive_summary_rates", "DERIVED_SUMMARY_RATES",
]

SCHEMA_VERSION = 1  # of setup.json, trace.jsonl and summary.json; raised on an incompatible change

STATUS_CONVERGED = "converged"
STATUS_NOT_CONVERGED = "not_converged"  # timeout, iteration limit, stall
STATUS_SAFETY_STOP = "safety_stop"  # the supervisor, an operator's safe stop, a robot fault
STATUS_INTERRUPTED = "interrupted"  # SIGINT / SIGTERM / ctrl+c: the arms were stopped, the trial cut short
STATUS_ERROR = "error"  # a crash or a failed write of the run directory

STATUSES = (STATUS_CONVERGED, STATUS_NOT_CONVERGED, STATUS_SAFETY_STOP, STATUS_INTERRUPTED, STATUS_ERROR)

# Summary keys written by earlier versions -> today's name. ``loop_rate_hz`` was 1 / median compute time
# of the updating cycles, which is what ``compute_rate_hz`` is now.
RENAMED_SUMMARY_KEYS = {"loop_rate_hz": "compute_rate_hz"}
# Rates added after the first summaries -> the duration [s] they are derived from for an older file
DERIVED_SUMMARY_RATES = {"cycle_rate_hz": "duration_s", "wall_rate_hz": "wall_s"}


@dataclass
class IterationRecord:
    """One control cycle. Units: time [s], errors [mm], poses [m] and rotation vectors [rad]."""

    iteration: int
    time_s: float
    wall_s: float
    errors_mm: list[float]
    mean_error_mm: float
    max_error_mm: float
    gamma_hat: list[float]  # Γ̂0,k: p0 (3), rotvec R0 (3), n0 (3), m0 (3)
    gamma_next: list[float]  # Γ0,k+1, same layout
    grippers: list[list[float]]  # per arm: p (3), rotvec (3)
    targets: list[list[float]]  # per arm target pose, same layout
    commands: list[list[float]]  # per arm commanded twist after the supervisor: v (3), ω (3)
    sigma_min: float
    cosine: float  # NaN when undefined (too little motion in the window)
    gain: float
    held: bool = False  # a cycle that held the arms (missing markers, NaN, paused)
    hold_reason: str = ""
    frames_dropped: int = 0
    timing_ms: dict[str, float] = field(default_factory=dict)
    markers: list[list[float]] = field(default_factory=list)  # measured (n_c, 3) [m]
    model_points: list[list[float]] = field(default_factory=list)  # model control points at Γ̂0 [m]
    frame_seq: int = 0  # perception frame counter (unchanged = no new frame this cycle)
    frame_age_s: float = 0.0  # time since the last new perception frame [s]
    supervisor: str = ""  # what the safety supervisor limited this cycle ("" = nothing)
    speed_scale: float = 1.0  # common factor the supervisor applied to the twists (1 = unclipped)
    updated: bool = True  # a shape step was taken (False: tracking the previous targets, or held)
    event: str = ""  # e.g. "gain 0.10 -> 0.12", "paused", "resumed"
    fold_margin: float = math.nan  # h = σ_min of the scaled ∂end pose/∂(n0, m0) at Γ̂0 (0 at a fold)
    fold_guarded: bool = False  # the fold guard changed this cycle's step (null-space ascent or barrier)
    fold_barrier: bool = False  # ... its barrier did (bent the step against the markers' motion)
    stiffness_scale: float = math.nan  # the estimator's stiffness factor on the configured model, if it adapts one
    period_s: float = math.nan  # measured time from this cycle's start to the next's [s] (dt_s under clock=sim)
    overrun: bool = False  # clock=realtime: this cycle ended after the next one's scheduled start
    wrenches: list[list[float]] = field(default_factory=list)  # per arm f (3) [N], m (3) [N m] on the gripper, if measured
    gripper_rotations: list[list[float]] = field(default_factory=list)  # per arm R row-major (9): exact, for bit-for-bit replay
    model_shape: list[list[float]] = field(default_factory=list)  # the model's rod at Γ̂0, 21 nodes evenly in s [m], world (0.1 µm); [] without a shape step
    true_shape: list[list[float]] = field(default_factory=list)  # simulation only: the object's equilibrium after this cycle, 21 nodes [m]
    shape_error_max_mm: float = math.nan  # simulation with a known target shape: node-wise max of true_shape from the target's same nodes [mm]
    robot_status: dict[str, Any] = field(default_factory=dict)  # a ReportingRobot's status() (e.g. Franka success rates)
    jacobian_status: dict[str, Any] = field(default_factory=dict)  # an ObservingJacobian's status() (prediction errors, weight, trust)
    servo: str = ""  # controller.servo's mode this cycle: model | probe | servo ("" off, or no shape step)
    response: dict[str, Any] = field(default_factory=dict)  # controller.response.status(): window, tau, dither [mm] ({} off)
    frame_latency_ms: float = math.nan  # the perception's own latency of this frame (exposure to receipt), if it measures one
    command_latency_ms: float = math.nan  # clock=realtime: the frame's capture (stamp_s) to this cycle's command sent [ms]
    frame_number: int = -1  # the sensor's own number of the frame this cycle read (Motive's), -1 if none
    command_sent_s: float = math.nan  # clock=realtime: when this cycle's command went out, time.perf_counter() [s] (the machine's monotonic clock)


@dataclass
class RunSetup:
    """setup.json: what a trial set out to do. Units: m, mm, s, m/s, rad/s; poses as p (3) + rotation
    vector (3); shapes as 41 node positions (None when the object is not simulated)."""

    object: str
    task: str
    seed: int
    arms: int
    marker_s: list[float]
    n_markers: int
    target: list[list[float]]  # (n_c, 3) target marker positions [m], world frame
    initial_markers: list[list[float]]
    initial_mean_error_mm: float
    tolerance_mm: float
    dt_s: float
    run_dir: str
    sigma_threshold: float
    max_speed_m_s: float
    max_angular_speed_rad_s: float
    gain_bounds: list[float]
    length: float
    # keys added after the first version (older files read with these defaults)
    gain_step: float = math.nan
    stale_timeout_s: float = math.nan
    workspace_min: list[float] = field(default_factory=list)
    workspace_max: list[float] = field(default_factory=list)
    max_separation_m: float = math.nan
    initial_grippers: list[list[float]] = field(default_factory=list)
    target_shape: list[list[float]] | None = None
    initial_shape: list[list[float]] | None = None
    target_grippers: list[list[float]] | None = None
    clock: str = "sim"
    object_truth: dict[str, Any] | None = None  # simulation: how the true object differs (SimulationTruth.truth())
    # the estimator's t = 0 search ran before the loop, on the frame of initial_markers (ShapeStep.prepare)
    t0_before_loop: bool = False
    # the arms were held at rest for the estimator's fresh searches (controller.restart_hold; a replay does the same)
    restart_hold: bool = False
    schema_version: int = SCHEMA_VERSION

    def to_dict(self) -> dict[str, Any]:
        return _clean(asdict(self))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RunSetup:
        """Read back a setup.json mapping (``null`` floats become NaN, unknown keys are ignored; raises
        ``ValueError`` naming the first missing key, or a newer schema version)."""
        return _from_dict(cls, data, "setup")


def _from_dict(cls: Any, data: Mapping[str, Any], what: str) -> Any:
    version = data.get("schema_version", 0)  # files written before the version existed are version 0
    if not isinstance(version, int) or version > SCHEMA_VERSION:
        raise ValueError(f"{what}: schema_version {version!r} is newer than this dloctl's ({SCHEMA_VERSION}); upgrade dloctl")
    kwargs: dict[str, Any] = {}
    for f in fields(cls):
        if f.name not in data:
            if f.default is MISSING and f.default_factory is MISSING:
                raise ValueError(f"{what}: missing key {f.name!r}")
            continue
        kwargs[f.name] = _typed_value(data[f.name], str(f.type))
    kwargs["schema_version"] = version
    return cls(**kwargs)


def _typed_value(value: Any, annotation: str) -> Any:
    """A JSON value as its field's type holds it: a float field's ``null`` is NaN and its integer a float
    (JSON writes 1.0 as 1 in some writers), so a float field always holds a float."""
    if annotation in ("float", "float | None") and _is_int(value):
        return float(value)
    return math.nan if value is None and annotation == "float" else value


def _is_int(v: Any) -> TypeGuard[int]:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> TypeGuard[float]:
    return (_is_int(v) or isinstance(v, float)) and not (isinstance(v, float) and math.isinf(v))


# What a JSON value must be for each field annotation of the run formats, and how a problem names it.
# One table for every typed reader: a field whose annotation is not here fails :func:`schema_problems`.
_VALUE_CHECKS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "str": (lambda v: isinstance(v, str), "text"),
    "int": (lambda v: _is_int(v) and v >= 0, "an integer >= 0"),
    "int | None": (lambda v: v is None or (_is_int(v) and v >= 0), "an integer >= 0 or null"),
    "float": (lambda v: v is None or _is_number(v), "a number or null"),
    "float | None": (lambda v: v is None or _is_number(v), "a number or null"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "list[float]": (lambda v: isinstance(v, list), "a list"),
    "list[list[float]]": (lambda v: isinstance(v, list), "a list"),
    "list[list[float]] | None": (lambda v: v is None or isinstance(v, list), "a list or null"),
    "dict[str, Any]": (lambda v: isinstance(v, dict), "an object"),
    "dict[str, Any] | None": (lambda v: v is None or isinstance(v, dict), "an object or null"),
}


def required_keys(cls: Any) -> tuple[str, ...]:
    """The keys every file of dataclass ``cls`` holds: its fields without a default."""
    return tuple(f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING)


def schema_problems(cls: Any, data: Mapping[str, Any], file: str) -> list[str]:
    """Why ``data`` is not a valid ``cls`` (:class:`RunSetup`, :class:`TrialSummary`) mapping, one line per
    key naming it and what would be valid (``file`` begins each line); empty when it is one. Derived from
    the dataclass's fields, so the check and the type cannot drift apart. Unknown keys are no problem
    (a newer dloctl's additive keys); the schema version is :func:`_from_dict`'s."""
    out = [f"{file} misses {key!r}" for key in required_keys(cls) if key not in data]
    for f in fields(cls):
        if f.name == "schema_version" or f.name not in data:
            continue
        valid, what = _VALUE_CHECKS[str(f.type)]
        if not valid(data[f.name]):
            out.append(f"{file}: {f.name!r} is {data[f.name]!r}, not {what}")
    return out


@dataclass
class TrialSummary:
    """summary.json: the outcome of a trial."""

    status: str  # converged | not_converged | safety_stop | interrupted | error
    reason: str
    iterations: int
    final_mean_error_mm: float
    final_max_error_mm: float
    initial_mean_error_mm: float
    time_to_1mm_s: float | None
    duration_s: float
    wall_s: float
    object: str = ""
    task: str = ""
    seed: int = 0
    held_cycles: int = 0
    # Three rates, three measurements [Hz]:
    compute_rate_hz: float = math.nan  # 1000 / median compute time [ms] of a shape-step cycle (perception..supervisor, robot excluded)
    cycle_rate_hz: float = math.nan  # control cycles per second of the loop's clock, paused cycles excluded (100 at dt_s 0.01)
    wall_rate_hz: float = math.nan  # iterations / wall_s: how fast the trial ran in wall time
    mean_cosine: float = math.nan
    stiffness_scale: float = math.nan  # final estimate of an adapting estimator (NaN: the model was not adapted)
    estimated_model: dict[str, Any] | None = None  # a DescribingEstimator's final model_unknowns()
    fold_guard_cycles: int = 0  # cycles whose step the fold guard changed (ascent or barrier)
    fold_barrier_cycles: int = 0  # ... of which its barrier bent the step
    servo_probes: int = 0  # probing rounds of the measured-response servo (controller.servo)
    response_cycles: int = 0  # shape steps that stepped with controller.response's learned map (weight > 0)
    restart_holds: int = 0  # the arms held at rest for an estimator's fresh search mid-trial (controller.restart_hold)
    snaps: int | None = None  # simulated object's snap-throughs to another branch (None: not simulated)
    clock: str = "sim"  # the loop's time base: sim (dt_s per cycle) or realtime (paced on the monotonic clock)
    schema_version: int = SCHEMA_VERSION
    overruns: int = 0  # clock=realtime: cycles that overran their period
    period_jitter_ms: float = math.nan  # standard deviation of the measured cycle periods [ms] (cycle 0 excluded)
    period_max_deviation_ms: float = math.nan  # largest |period - dt_s| [ms] (cycle 0 excluded)
    first_cycle_s: float = math.nan  # wall time of cycle 0: the set-up's tail and the t = 0 estimate [s]
    # the whole rod against the target shape, where that is known (simulation: a random target, a file's
    # shape): node-wise mean and max [mm] over 41 nodes, each end's position [mm] and angle [deg] (s = 0,
    # s = L); on hardware with the target's end poses known only the ends (from the grippers); NaN / [] when unknown
    shape_error_mean_mm: float = math.nan
    shape_error_max_mm: float = math.nan
    end_position_error_mm: list[float] = field(default_factory=list)
    end_angle_error_deg: list[float] = field(default_factory=list)
    best_mean_error_mm: float = math.nan  # the smallest mean marker error of the trial [mm]
    traceback: str = ""

    def to_json(self) -> str:
        return json.dumps(_clean(asdict(self)), indent=2)

    @property
    def loop_rate_hz(self) -> float:
        """The old name of :attr:`compute_rate_hz` (read-only; summaries on disk use the new name)."""
        return self.compute_rate_hz

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrialSummary:
        """A summary read back from summary.json (this version's or an earlier one's): old key names
        are mapped (:data:`RENAMED_SUMMARY_KEYS`), ``null`` floats become NaN, unknown keys are ignored.
        Raises ``ValueError`` naming the first missing required key."""
        return _from_dict(cls, upgrade_summary(data), "summary")


def upgrade_summary(data: Mapping[str, Any]) -> dict[str, Any]:
    """A summary mapping with today's key names (``loop_rate_hz`` -> ``compute_rate_hz``); a key present
    under both names keeps the new one's value."""
    out = dict(data)
    for old, new in RENAMED_SUMMARY_KEYS.items():
        if old in out:
            value = out.pop(old)
            out.setdefault(new, value)
    return out


def derive_summary_rates(data: Mapping[str, Any]) -> dict[str, Any]:
    """A summary mapping with the rates a summary from before them lacks derived from its counts:
    ``cycle_rate_hz`` = iterations / ``duration_s``, ``wall_rate_hz`` = iterations / ``wall_s`` [Hz]
    (null: no iteration or no time); a rate the file has, or one that cannot be derived, is left as it is."""
    out = dict(data)
    n = out.get("iterations")
    for key, duration in DERIVED_SUMMARY_RATES.items():
        d = out.get(duration)
        if key not in out and _is_int(n) and _is_number(d):
            out[key] = n / d if n > 0 and d > 0 else None
    return out


def _clean(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.generic):
        return _clean(obj.item())
    return obj


def to_row(record: IterationRecord) -> dict[str, Any]:
    """Flat on-disk row: lists stay lists, per-point errors and timings also as scalar columns."""
    row = _clean(asdict(record))
    for i, e in enumerate(record.errors_mm):
        row[f"error_{i}_mm"] = _clean(float(e))
    for k, v in record.timing_ms.items():
        row[f"t_{k}_ms"] = _clean(float(v))
    del row["timing_ms"]
    row["timing_ms"] = _clean(dict(record.timing_ms))
    return row


_RECORD_FIELDS = tuple(f.name for f in fields(IterationRecord))
_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS | orjson.OPT_APPEND_NEWLINE


def row_json(record: IterationRecord) -> bytes:
    """The trace line of ``record``: :func:`to_row`'s mapping as one line of JSON (``\\n``-terminated,
    UTF-8), non-finite numbers as ``null``, in ~2 % of ``json.dumps(to_row(record))``'s time (orjson; the
    record's lists are not copied). Floats are written in their shortest round-trip form, so a value read
    back is bit-identical to the one written."""
    row = {name: getattr(record, name) for name in _RECORD_FIELDS}
    timing = row.pop("timing_ms")
    for i, e in enumerate(record.errors_mm):
        row[f"error_{i}_mm"] = e
    for k, v in timing.items():
        row[f"t_{k}_ms"] = v
    row["timing_ms"] = timing
    return orjson.dumps(row, default=json_default, option=_ORJSON_OPTIONS)


def from_row(row: Mapping[str, Any], partial: bool = False) -> IterationRecord:
    """The IterationRecord of an on-disk trace row (:func:`to_row`'s inverse: the flattened
    ``error_i_mm`` / ``t_*_ms`` columns are dropped, ``null`` floats become NaN). Raises ``ValueError``
    naming the first missing key; ``partial``: a row that lacks keys every record has (a hand-written or
    trimmed trace) reads with them unknown instead: NaN, ``[]``, or -1 for ``iteration``."""
    kwargs: dict[str, Any] = {}
    for k, v in row.items():
        f = _RECORD_FIELD_TYPES.get(k)
        if f is not None:
            kwargs[k] = math.nan if v is None and f == "float" else v
    for name in _REQUIRED_RECORD_FIELDS:
        if name not in kwargs:
            if not partial:
                raise ValueError(f"trace row: missing key {name!r}")
            kwargs[name] = _UNKNOWN[_RECORD_FIELD_TYPES[name]]()
    return IterationRecord(**kwargs)


_RECORD_FIELD_TYPES = {f.name: str(f.type) for f in fields(IterationRecord)}
_REQUIRED_RECORD_FIELDS = required_keys(IterationRecord)
# a partial row's missing required field, by annotation (iteration -1: not numbered)
_UNKNOWN: dict[str, Callable[[], Any]] = {"int": lambda: -1, "float": lambda: math.nan, "list[float]": list,
                                          "list[list[float]]": list}


def read_trace(path: str) -> list[dict[str, Any]]:
    """Rows of a trace file; a torn last line (run killed mid-write) is ignored."""
    rows = []
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                rows.append(orjson.loads(line))
            except orjson.JSONDecodeError:
                break
    return rows
