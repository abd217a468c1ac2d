"""Unlabeled mocap markers on a cable → the control points, frame after frame (pure: arrays in, arrays out).

Motive streams the markers on a cable as single, unlabeled points whose ids change whenever a marker is
occluded, mixed with ghosts (reflections) and foreign markers (the grippers' rigid-body markers).
:class:`MarkerTracker` keeps the map from those points to the control points at the arclengths
``marker_s``: it *acquires* an ordering once (along the cable from the s = 0 end, or against an expected
shape), then *tracks* it by gated assignment to predicted positions. Geometry alone decides; Motive ids
are reported, never trusted. No clock, no I/O, no random state; every position is in the frame of the
input points (the plugin converts Motive's y-up frame to the world frame before calling ``update``),
in metres. The algorithm and its limits, in plain words: ``docs/tracking.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from scipy.optimize import linear_sum_assignment

from dloctl.errors import ConfigError, ParameterError
from dloctl.validation import check_dataclass, spec

__all__ = ["TrackerConfig", "TrackResult", "MarkerTracker"]

# Acquisition is a depth-first search over orderings; past this many visited nodes in one frame it gives
# up (reason "ambiguous") rather than stall the receiver: 10 markers and 10 ghosts visit a few hundred.
_MAX_NODES = 20_000
# Cost of a forbidden pair in the gated assignment: larger than any sum of admissible squared distances
# (at most n_c x gate^2), so the solver first maximises the number of admissible pairs.
_FORBIDDEN = 1e12


@dataclass
class TrackerConfig:
    """Parameters of :class:`MarkerTracker` (lengths in metres, counts in frames)."""

    max_jump_m: float = spec(0.02, gt=0, le=1.0, unit="m",
                             why="largest motion of a marker between two frames: the tracking and re-acquisition gate")
    gap_tolerance: float = spec(0.3, gt=0, lt=1.0,
                                why="relative tolerance on the arclength gap between markers when ordering them at acquisition")
    gap_slack_m: float = spec(0.005, ge=0, le=0.1, unit="m",
                              why="absolute slack on the gap bounds: noise and markers sitting off the centreline")
    ghost_distance_m: float = spec(0.03, gt=0, le=1.0, unit="m",
                                   why="inputs farther than this from every expected position are ghosts; the gate around initial_guess")
    exclusion_radius_m: float = spec(0.005, gt=0, le=0.1, unit="m",
                                     why="inputs this close to a position in exclude (gripper rigid-body markers) are foreign")
    confirm_frames: int = spec(1, ge=1, le=1000,
                               why="consecutive frames a reappearing marker must be seen before its control point is reported")
    acquire_missing: int = spec(0, ge=0, le=99, why="control points that may be unseen when the ordering is acquired")
    lost_reset_frames: int = spec(120, ge=0, le=1_000_000,
                                  why="frames with no control point seen before the ordering is acquired again; 0: never")
    predict_velocity: bool = True  # constant-velocity prediction of a tracked marker (else constant position)


@dataclass
class TrackResult:
    """What :meth:`MarkerTracker.update` saw in one frame.

    Attributes:
        points: (n_c, 3) measured position of each control point [m] (frame of the inputs), NaN rows for
            control points not seen this frame (or before acquisition).
        assigned: (n_c,) index into the input ``points`` of each control point's marker, or -1.
        rejected: finite inputs not assigned (foreign + ghosts + the rest: beyond the gate, breaking the
            arclength gaps, or waiting for ``confirm_frames``). NaN input rows are counted in ``invalid``.
        acquired: the tracker has an ordering (False until the first successful acquisition, and again
            after ``lost_reset_frames`` frames with nothing seen).
        reacquired: control points that came back this frame after being unseen.
        lost: control points seen in the previous frame and not in this one.
        new_acquisition: the ordering was acquired in this frame.
        foreign: inputs within ``exclusion_radius_m`` of a position in ``exclude``.
        ghosts: unassigned inputs farther than ``ghost_distance_m`` from every control point's current
            position (0 while not acquired: there is nothing to compare with).
        invalid: input rows with a NaN or infinite coordinate.
        ids: (n_c,) the input id of each control point's marker, -1 if none; None when no ids were given.
        id_changes: control points tracked from the previous frame whose marker id changed (Motive
            relabelled it; the tracker did not follow the id).
        reason: why the tracker is not acquired this frame ("" once acquired).
    """

    points: np.ndarray
    assigned: np.ndarray
    rejected: int
    acquired: bool
    reacquired: list[int] = field(default_factory=list)
    lost: list[int] = field(default_factory=list)
    new_acquisition: bool = False
    foreign: int = 0
    ghosts: int = 0
    invalid: int = 0
    ids: np.ndarray | None = None
    id_changes: int = 0
    reason: str = ""


def _point(value: np.ndarray | None, name: str) -> np.ndarray | None:
    if value is None:
        return None
    p = np.asarray(value, dtype=float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ParameterError(f"{name} must be 3 finite coordinates [m], got {np.asarray(value).tolist()!r}")
    return p.copy()


class MarkerTracker:
    """Maps unordered, unlabeled marker positions to the control points at ``marker_s``.

    Args:
        marker_s: (n_c,) arclengths of the control points along the cable [m], strictly increasing,
            s = 0 at the first gripper.
        config: the parameters (checked here; a bad value raises ConfigError naming ``config_key``.field).
        start_point: (3,) position of the s = 0 rod end if known (the first gripper) [m].
        initial_guess: (n_c, 3) expected positions of the control points (e.g. the model's shape) [m];
            it takes precedence over ``start_point``.
        end_point: (3,) position of the s = ``length_m`` end if known (the second gripper) [m]; needs
            ``length_m``. It constrains the far end of the ordering.
        length_m: the cable length [m] (only used with ``end_point``).
        config_key: the config path shown in error messages.

    Acquisition (the first frame with enough markers, and after a total loss):

    - with ``initial_guess``: assignment of minimum total squared distance (Hungarian algorithm) of
      the inputs within ``ghost_distance_m`` of a guessed position, accepted if at most
      ``acquire_missing`` control points stay unmatched and no two matched markers are farther apart than
      the cable between them allows;
    - else an ordering along the cable: a chain from ``start_point`` (or, without it, from any marker)
      in which consecutive markers i, j are between (1 - gap_tolerance) Δs - gap_slack_m and
      (1 + gap_tolerance) Δs + gap_slack_m apart (Δs = s_j - s_i: a cable is inextensible, and not
      folded tight between two markers), and any two markers no farther apart than the upper bound. Of
      all such chains the tracker keeps the one whose chords match the arclength gaps best (a search,
      not a greedy nearest neighbour, so a ghost beside the cable cannot divert the chain).

    Without ``start_point`` and ``initial_guess`` the arclength gaps alone tell the two ends apart, which
    works only when the gaps are not symmetric: if the reversed chain fits them too (equally spaced
    markers, e.g. every object in ``conf/object``), the direction of the cable is ambiguous and the
    tracker refuses to acquire (``reason`` says so) rather than guess; give ``start_point``.

    Tracking: every tracked control point is predicted (its last position, plus its last per-frame
    velocity with ``predict_velocity``) and the markers are assigned to the predictions by minimum total
    squared distance, a pair farther apart than ``max_jump_m`` (times the frames elapsed) being
    forbidden. A control point without a marker in its gate is a NaN row; its position is carried along
    with the motion of its nearest tracked neighbours along the cable (interpolated by arclength), and it
    is re-acquired by an input left over by the tracked points (never by taking another point's marker)
    that lies within the gate of that prediction and within the arclength bounds of its tracked
    neighbours, seen for ``confirm_frames`` consecutive frames.
    """

    def __init__(self, marker_s: np.ndarray, config: TrackerConfig, start_point: np.ndarray | None = None,
                 initial_guess: np.ndarray | None = None, *, end_point: np.ndarray | None = None,
                 length_m: float | None = None, config_key: str = "tracker") -> None:
        if not isinstance(config, TrackerConfig):
            raise TypeError(f"config must be a TrackerConfig (OmegaConf.to_object of a structured config), got {type(config).__name__}")
        check_dataclass(config, config_key)
        s = np.asarray(marker_s, dtype=float)
        if s.ndim != 1 or s.size == 0 or not np.all(np.isfinite(s)) or np.any(s < 0):
            raise ConfigError(f"marker_s must be a non-empty list of finite arclengths >= 0 [m], got {np.asarray(marker_s).tolist()!r}")
        if np.any(np.diff(s) <= 0):
            raise ConfigError(f"marker_s must increase strictly along the cable, got {s.tolist()}")
        n = s.size
        if config.acquire_missing >= n:
            raise ConfigError(f"{config_key}.acquire_missing must be below the number of control points ({n}), got {config.acquire_missing}")
        if n >= 2:
            # Two neighbours can come as close as the lower gap bound; a gate that wide would let a point
            # whose marker is hidden take its neighbour's marker.
            closest = (1.0 - config.gap_tolerance) * float(np.min(np.diff(s))) - config.gap_slack_m
            if config.max_jump_m >= closest:
                raise ConfigError(f"{config_key}.max_jump_m must be below the closest two markers may come ({closest:.4g} m: "
                                  f"(1 - gap_tolerance) x smallest gap - gap_slack_m), got {config.max_jump_m}")
        self.config = config
        self.marker_s = s.copy()
        # the gate grows with the frames elapsed (dropped frames, a late read), but never beyond the
        # closest two markers may come: past that a point could take its neighbour's marker
        self._gate_cap = closest if n >= 2 else math.inf
        self._n = n
        self._start: np.ndarray | None = None
        self._guess: np.ndarray | None = None
        self.start_point = start_point
        self.initial_guess = initial_guess
        self.set_end(end_point, length_m)
        self.reset()
        # Compile (or load from numba's cache) the per-frame kernel now, not in the first tracked frame.
        _usual_frame_kernel(np.zeros((1, 3)), np.zeros((0, 3)), np.zeros((1, 3)), 1.0, 1.0, 1.0)

    # -- hints -------------------------------------------------------------------------------------
    @property
    def start_point(self) -> np.ndarray | None:
        """(3,) position of the s = 0 end used at the next acquisition [m], or None; settable at any
        time (e.g. from the gripper's live pose)."""
        return None if self._start is None else self._start.copy()

    @start_point.setter
    def start_point(self, value: np.ndarray | None) -> None:
        self._start = _point(value, "start_point")

    @property
    def end_point(self) -> np.ndarray | None:
        """(3,) position of the s = ``length_m`` end used at the next acquisition [m], or None."""
        return None if self._end is None else self._end.copy()

    def set_end(self, end_point: np.ndarray | None, length_m: float | None) -> None:
        """Set (or, with two Nones, clear) the far-end hint at any time: the s = ``length_m`` end's position
        (the second gripper, or the one arm's gripper with the other end clamped) [m]. Raises
        ParameterError as the constructor does."""
        if (end_point is None) != (length_m is None):
            raise ParameterError("end_point and length_m go together: give both or neither")
        if length_m is not None and not (math.isfinite(length_m) and length_m >= self.marker_s[-1]):
            raise ParameterError(f"length_m must be a finite length >= the last marker arclength ({self.marker_s[-1]} m), got {length_m!r}")
        self._end = _point(end_point, "end_point")
        self._length = None if length_m is None else float(length_m)

    @property
    def initial_guess(self) -> np.ndarray | None:
        """(n_c, 3) expected positions used at the next acquisition [m], or None; settable."""
        return None if self._guess is None else self._guess.copy()

    @initial_guess.setter
    def initial_guess(self, value: np.ndarray | None) -> None:
        if value is None:
            self._guess = None
            return
        g = np.asarray(value, dtype=float)
        if g.shape != (self._n, 3) or not np.all(np.isfinite(g)):
            raise ParameterError(f"initial_guess must be ({self._n}, 3) finite positions [m], one per control point, got shape {g.shape}")
        self._guess = g.copy()

    @property
    def acquired(self) -> bool:
        """The tracker has an ordering."""
        return self._acquired

    @property
    def estimate(self) -> np.ndarray:
        """(n_c, 3) current position of every control point [m]: measured when seen in the last frame,
        carried along with its neighbours otherwise; NaN before acquisition."""
        return self._x.copy()

    def reset(self) -> None:
        """Forget the ordering (the hints stay): the next frame acquires again."""
        n = self._n
        self._acquired = False
        self._x = np.full((n, 3), np.nan)
        self._v = np.zeros((n, 3))
        self._seen = np.zeros(n, dtype=bool)
        self._all_seen = False
        self._ids = np.full(n, -1, dtype=np.int64)
        self._pending = np.zeros(n, dtype=np.int64)
        self._pending_p = np.zeros((n, 3))
        self._idle = 0

    # -- per frame ---------------------------------------------------------------------------------
    def update(self, points: np.ndarray, ids: np.ndarray | None = None, exclude: np.ndarray | None = None, *,
               frames: int = 1) -> TrackResult:
        """Assign this frame's candidate markers to the control points.

        Args:
            points: (k, 3) candidate markers [m] in the world frame, any order; NaN rows, ghosts and
                foreign markers allowed.
            ids: (k,) integer ids of the candidates (Motive's), or None: reported, never used to assign.
            exclude: (m, 3) positions known to be foreign (gripper rigid-body markers) [m], NaN rows ignored.
            frames: mocap frames elapsed since the previous call (> 1 after dropped frames): scales the
                velocity prediction and the gate.

        Raises ParameterError for inputs of the wrong shape.
        """
        pts = points if isinstance(points, np.ndarray) and points.dtype == np.float64 else np.asarray(points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ParameterError(f"points must be a (k, 3) array of positions [m], got shape {pts.shape}")
        k = pts.shape[0]
        id_arr = None
        if ids is not None:
            id_arr = np.asarray(ids).astype(np.int64, copy=False)
            if id_arr.shape != (k,):
                raise ParameterError(f"ids must be ({k},) integers, one per point, got shape {id_arr.shape}")
        if frames < 1:
            raise ParameterError(f"frames must be an integer >= 1, got {frames!r}")
        ex = _NO_POINTS
        if exclude is not None:
            ex = exclude if isinstance(exclude, np.ndarray) and exclude.dtype == np.float64 else np.asarray(exclude, dtype=float)
            if ex.ndim != 2 or ex.shape[1] != 3:
                raise ParameterError(f"exclude must be an (m, 3) array of positions [m], got shape {ex.shape}")
        if self._all_seen and k >= self._n:
            fast = self._usual_frame(pts, ex, id_arr, frames)
            if fast is not None:
                return fast
        usable = np.isfinite(pts).all(axis=1)
        clean = bool(usable.all())
        invalid = 0 if clean else k - int(np.count_nonzero(usable))
        foreign = 0
        if ex.size and k:
            diff = pts[:, None, :] - ex[None, :, :]
            near = (np.einsum("ijk,ijk->ij", diff, diff) <= self.config.exclusion_radius_m ** 2).any(axis=1)  # NaN: False
            foreign = int(np.count_nonzero(near))
            if foreign:
                usable = usable & ~near
                clean = False
        if clean:
            idx = None
            cand = pts
        else:
            idx = np.flatnonzero(usable)
            cand = pts[idx]
        was_acquired = self._acquired
        if was_acquired:
            assign_c, out, reacq, lost, reason, ghosts, n_assigned = self._track(cand, frames)
        else:
            assign_c, out, reason, ghosts, n_assigned = self._acquire(cand)
            reacq, lost = [], []
        all_got = n_assigned == self._n
        if idx is None:
            assigned = assign_c
        elif n_assigned:
            assigned = idx[assign_c] if all_got else np.where(assign_c >= 0, idx[assign_c], -1)
        else:
            assigned = np.full(self._n, -1, dtype=np.int64)
        ids_out = None
        id_changes = 0
        if id_arr is not None:
            ids_out = id_arr[assigned] if all_got else np.where(assigned >= 0, id_arr[assigned], -1) if k else assigned.copy()
            id_changes = int(np.count_nonzero((ids_out != self._ids) & (self._ids >= 0) & (ids_out >= 0)))
            self._ids = ids_out
        return TrackResult(points=out, assigned=assigned, rejected=k - invalid - n_assigned, acquired=self._acquired,
                           reacquired=reacq, lost=lost, new_acquisition=not was_acquired and self._acquired, foreign=foreign,
                           ghosts=ghosts, invalid=invalid, ids=ids_out, id_changes=id_changes, reason=reason)

    # -- tracking ----------------------------------------------------------------------------------
    def _gate(self, frames: int) -> float:
        """The assignment gate [m] after ``frames`` mocap frames: max_jump_m per frame, capped."""
        return min(self.config.max_jump_m * frames, self._gate_cap)

    def _usual_frame(self, pts: np.ndarray, ex: np.ndarray, id_arr: np.ndarray | None, frames: int) -> TrackResult | None:
        """The frame at 360 Hz, in one compiled pass: every control point tracked, exactly one usable
        input in each gate and none in two. Same result as the general path (which handles the rest);
        None if this frame is not such a frame."""
        cfg = self.config
        x = self._x
        pred = x + self._v * frames if cfg.predict_velocity else x
        # One compiled specialisation only (C-contiguous, writeable float64): a read-only buffer from a
        # decoder or a strided view would otherwise compile another one inside the receiver's frame.
        if not (pts.flags.c_contiguous and pts.flags.writeable):
            pts = np.array(pts)
        if not (ex.flags.c_contiguous and ex.flags.writeable):
            ex = np.array(ex)
        c, counts = _usual_frame_kernel(pts, ex, pred, self._gate(frames) ** 2, cfg.exclusion_radius_m ** 2,
                                        cfg.ghost_distance_m ** 2)
        if c[0] < 0:
            return None
        new_x = pts[c]
        self._v = new_x - x if frames == 1 else (new_x - x) / frames
        self._x = new_x
        self._idle = 0
        ids_out = None
        id_changes = 0
        if id_arr is not None:
            ids_out = id_arr[c]
            id_changes = int(np.count_nonzero((ids_out != self._ids) & (self._ids >= 0)))
            self._ids = ids_out
        foreign, ghosts, invalid = counts.tolist()
        return TrackResult(points=new_x.copy(), assigned=c, rejected=pts.shape[0] - invalid - self._n, acquired=True,
                           foreign=foreign, ghosts=ghosts, invalid=invalid, ids=ids_out, id_changes=id_changes)

    def _ghosts(self, d2: np.ndarray, used: np.ndarray) -> int:
        """Candidates not used whose squared distances d2 (n_c, m) to every expected position exceed
        ghost_distance_m^2."""
        if used.all():
            return 0
        return int(np.count_nonzero(d2[:, ~used].min(axis=0) > self.config.ghost_distance_m ** 2))

    def _track(self, cand: np.ndarray, frames: int) -> tuple[np.ndarray, np.ndarray, list[int], list[int], str, int, int]:
        """One tracking frame: (index into cand per control point or -1, measured points with NaN rows,
        re-acquired, lost, reason, ghosts, number assigned). The usual frame (:meth:`_track_usual`),
        else the tracked points matched (:meth:`_match_tracked`), the hidden ones re-acquired
        (:meth:`_reacquire`) and the frame's outcome (:meth:`_track_outcome`)."""
        gate2 = self._gate(frames) ** 2
        # Expected positions: tracked points moved by their velocity, hidden ones where they were carried
        # (their velocity is zero).
        pred = self._x + self._v * frames if self.config.predict_velocity else self._x
        d2 = _squared_distances(pred, cand)
        if self._all_seen and cand.shape[0] >= self._n:
            usual = self._track_usual(cand, d2, gate2, frames)
            if usual is not None:
                return usual
        seen = self._seen
        assign_c, used, matched, new_x = self._match_tracked(cand, d2, gate2, frames)
        lost = [int(i) for i in np.flatnonzero(seen & ~matched)]
        reacq = self._reacquire(cand, gate2, assign_c, used, matched, new_x)
        self._x = new_x
        return self._track_outcome(assign_c, used, d2, cand.shape[0], reacq, lost)

    def _track_usual(self, cand: np.ndarray, d2: np.ndarray, gate2: float,
                     frames: int) -> tuple[np.ndarray, np.ndarray, list[int], list[int], str, int, int] | None:
        """The usual frame: every point tracked, exactly one marker in each gate, no marker in two
        (``d2`` (n_c, m) squared distances [m^2] to the expected positions, ``gate2`` the gate's square).
        :meth:`_track`'s result, or None when this frame is not one."""
        ok = d2 <= gate2
        cols = ok.sum(axis=0)
        if not (cols.max() <= 1 and (ok.sum(axis=1) == 1).all()):
            return None
        n, m = self._n, cand.shape[0]
        c = ok.argmax(axis=1)
        new_x = cand[c]
        x = self._x
        self._v = new_x - x if frames == 1 else (new_x - x) / frames
        self._x = new_x
        self._idle = 0
        ghosts = self._ghosts(d2, cols > 0) if m > n else 0
        return c, new_x.copy(), [], [], "", ghosts, n

    def _match_tracked(self, cand: np.ndarray, d2: np.ndarray, gate2: float,
                       frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The tracked (seen) points matched to candidates inside their gates; their velocities [m per
        frame] updated (zero for the rest), the unmatched carried along (:meth:`_carried`). Returns
        (index into cand per point or -1, candidates used, matched, the points' new positions [m])."""
        n, m = self._n, cand.shape[0]
        x = self._x
        assign_c = np.full(n, -1, dtype=np.int64)  # into cand
        used = np.zeros(m, dtype=bool)
        rows = np.flatnonzero(self._seen)
        if rows.size and m:
            r, c = _gated_assignment(d2[rows], gate2)
            assign_c[rows[r]] = c
            used[c] = True
        matched = assign_c >= 0
        new_x = x.copy()
        delta = np.zeros((n, 3))
        self._v = np.zeros((n, 3))
        if matched.any():
            meas = cand[assign_c[matched]]
            delta[matched] = meas - x[matched]
            new_x[matched] = meas
            self._v[matched] = delta[matched] / frames
        if not matched.all():
            new_x[~matched] += self._carried(matched, delta)[~matched]
        return assign_c, used, matched, new_x

    def _reacquire(self, cand: np.ndarray, gate2: float, assign_c: np.ndarray, used: np.ndarray, matched: np.ndarray,
                   new_x: np.ndarray) -> list[int]:
        """Hidden points re-acquired: a free candidate in the gate of a hidden point's carried position
        that fits its neighbours, seen there for ``confirm_frames`` frames in a row. Updates
        ``assign_c``, ``used`` and ``new_x`` in place; returns the points re-acquired this frame."""
        seen = self._seen
        reacq: list[int] = []
        hidden = np.flatnonzero(~seen)
        if not (hidden.size and not used.all()):
            self._pending[~seen] = 0
            return reacq
        free = np.flatnonzero(~used)
        diff = new_x[hidden][:, None, :] - cand[free][None, :, :]
        r, c = _gated_assignment(np.einsum("ijk,ijk->ij", diff, diff), gate2)
        hit = np.zeros(self._n, dtype=bool)
        for i, j in zip(hidden[r].tolist(), free[c].tolist(), strict=True):
            p = cand[j]
            if not self._fits_neighbours(i, p, matched, new_x):
                continue
            hit[i] = True
            if self._pending[i] and float(((p - self._pending_p[i]) ** 2).sum()) <= gate2:
                self._pending[i] += 1
            else:
                self._pending[i] = 1
            self._pending_p[i] = p
            if self._pending[i] >= self.config.confirm_frames:
                self._pending[i] = 0
                assign_c[i] = j
                used[j] = True
                new_x[i] = p
                reacq.append(i)
        self._pending[~hit & ~seen] = 0
        return reacq

    def _track_outcome(self, assign_c: np.ndarray, used: np.ndarray, d2: np.ndarray, m: int, reacq: list[int],
                       lost: list[int]) -> tuple[np.ndarray, np.ndarray, list[int], list[int], str, int, int]:
        """The frame's result once assigned (see :meth:`_track`): which points are seen now, and after
        ``lost_reset_frames`` frames without any, the ordering acquired again."""
        cfg = self.config
        got = assign_c >= 0
        self._seen = got
        self._all_seen = bool(got.all())
        out = np.where(got[:, None], self._x, np.nan)
        ghosts = self._ghosts(d2, used) if m else 0
        n_got = int(np.count_nonzero(got))
        if n_got:
            self._idle = 0
            return assign_c, out, sorted(reacq), lost, "", ghosts, n_got
        self._idle += 1
        reason = ""
        if cfg.lost_reset_frames and self._idle >= cfg.lost_reset_frames:
            if self._guess is not None:
                self._guess = self._x.copy()  # the constructor's guess is older than the last estimate
            self.reset()
            reason = f"no control point seen for {cfg.lost_reset_frames} frames: acquiring the ordering again"
        return assign_c, out, [], lost, reason, ghosts, 0

    def _carried(self, matched: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """(n_c, 3) this frame's displacement of every control point, interpolated by arclength between
        the nearest matched neighbours (the nearest one beyond the last; zero if none is matched)."""
        if not matched.any():
            return np.zeros_like(delta)
        s = self.marker_s
        sm = s[matched]
        dm = delta[matched]
        return np.stack([np.interp(s, sm, dm[:, a]) for a in range(3)], axis=1)

    def _fits_neighbours(self, i: int, p: np.ndarray, matched: np.ndarray, x: np.ndarray) -> bool:
        """A re-acquisition candidate p for control point i lies no farther from the nearest matched
        neighbour on each side than the cable between them allows."""
        cfg = self.config
        s = self.marker_s
        for step in (-1, 1):
            j = i + step
            while 0 <= j < self._n and not matched[j]:
                j += step
            if 0 <= j < self._n:
                hi = (1.0 + cfg.gap_tolerance) * abs(s[j] - s[i]) + cfg.gap_slack_m
                if float(((p - x[j]) ** 2).sum()) > hi * hi:
                    return False
        return True

    # -- acquisition -------------------------------------------------------------------------------
    def _acquire(self, cand: np.ndarray) -> tuple[np.ndarray, np.ndarray, str, int, int]:
        """One acquisition attempt: (index into cand per control point or -1, measured points with NaN
        rows, reason if not acquired, ghosts, number assigned)."""
        n = self._n
        need = n - self.config.acquire_missing
        none = np.full(n, -1, dtype=np.int64)
        nan = np.full((n, 3), np.nan)
        if cand.shape[0] < need:
            return none, nan, f"{cand.shape[0]} usable markers, at least {need} needed to acquire", 0, 0
        if self._guess is not None:
            assign_c, reason = self._acquire_guess(cand)
        else:
            assign_c, reason = self._acquire_chain(cand)
        if assign_c is None:
            return none, nan, reason, 0, 0
        got = assign_c >= 0
        x = np.full((n, 3), np.nan)
        x[got] = cand[assign_c[got]]
        out = x.copy()
        if not got.all():
            x[~got] = self._fill(got, x)[~got]
        self._x = x
        self._v = np.zeros((n, 3))
        self._seen = got.copy()
        self._all_seen = bool(got.all())
        self._pending[:] = 0
        self._idle = 0
        self._acquired = True
        used = np.zeros(cand.shape[0], dtype=bool)
        used[assign_c[got]] = True
        diff = x[:, None, :] - cand[None, :, :]
        ghosts = self._ghosts(np.einsum("ijk,ijk->ij", diff, diff), used)
        return assign_c, out, "", ghosts, int(np.count_nonzero(got))

    def _fill(self, got: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Positions for control points unseen at acquisition: the guess moved with its nearest
        matched neighbours, else linear in arclength through the matched ones (extrapolated at the ends)."""
        s = self.marker_s
        if self._guess is not None:
            off = np.where(got[:, None], x - self._guess, 0.0)
            return self._guess + self._carried(got, off)
        sg = s[got]
        xg = x[got]
        if sg.size == 1:
            return np.broadcast_to(xg[0], x.shape).copy()
        out = np.empty_like(x)
        for a in range(3):
            out[:, a] = np.interp(s, sg, xg[:, a])
            lo = s < sg[0]
            hi = s > sg[-1]
            out[lo, a] = xg[0, a] + (s[lo] - sg[0]) * (xg[1, a] - xg[0, a]) / (sg[1] - sg[0])
            out[hi, a] = xg[-1, a] + (s[hi] - sg[-1]) * (xg[-1, a] - xg[-2, a]) / (sg[-1] - sg[-2])
        return out

    def _upper(self, ds: float) -> float:
        return (1.0 + self.config.gap_tolerance) * ds + self.config.gap_slack_m

    def _lower(self, ds: float) -> float:
        return max(0.0, (1.0 - self.config.gap_tolerance) * ds - self.config.gap_slack_m)

    def _acquire_guess(self, cand: np.ndarray) -> tuple[np.ndarray | None, str]:
        assert self._guess is not None
        cfg = self.config
        n = self._n
        d2 = ((self._guess[:, None, :] - cand[None, :, :]) ** 2).sum(axis=2)
        r, c = _gated_assignment(d2, cfg.ghost_distance_m ** 2)
        assign_c = np.full(n, -1, dtype=np.int64)
        assign_c[r] = c
        missing = n - r.size
        if missing > cfg.acquire_missing:
            return None, (f"{r.size} of {n} control points have a marker within ghost_distance_m = {cfg.ghost_distance_m} m "
                          f"of initial_guess, at least {n - cfg.acquire_missing} needed")
        bad = self._gap_violation(assign_c, cand)
        if bad:
            return None, f"the markers nearest initial_guess break the arclength gaps ({bad}): the guess is too far from the cable"
        return assign_c, ""

    def _gap_violation(self, assign_c: np.ndarray, cand: np.ndarray) -> str:
        """'' if no two assigned markers are farther apart than the cable between them allows (and the
        known ends), else the first offending pair."""
        s = self.marker_s
        got = np.flatnonzero(assign_c >= 0)
        anchors = [(float(s[i]), cand[assign_c[i]], f"control point {i}") for i in got]
        if self._start is not None:
            anchors.insert(0, (0.0, self._start, "start_point"))
        if self._end is not None and self._length is not None:
            anchors.append((self._length, self._end, "end_point"))
        for a in range(len(anchors)):
            for b in range(a + 1, len(anchors)):
                sa, pa, na = anchors[a]
                sb, pb, nb = anchors[b]
                d = float(np.linalg.norm(pb - pa))
                if d > self._upper(sb - sa):
                    return f"{na} and {nb} are {d:.4f} m apart, the cable between them {sb - sa:.4f} m"
        return ""

    def _acquire_chain(self, cand: np.ndarray) -> tuple[np.ndarray | None, str]:
        search = _ChainSearch(self, cand)
        best = search.run()
        if search.nodes > _MAX_NODES:
            return None, f"ordering ambiguous: more than {_MAX_NODES} candidate chains (too many ghosts near the cable?)"
        if best is None:
            hint = "from start_point " if self._start is not None else ""
            return None, (f"no ordering of the {cand.shape[0]} usable markers {hint}fits the arclength gaps "
                          f"within gap_tolerance = {self.config.gap_tolerance}")
        if self._start is None and self._end is None and self._n >= 2:
            rev = best[::-1].copy()
            if np.count_nonzero(rev >= 0) >= 2 and search.feasible(rev):
                return None, ("direction of the cable ambiguous: the markers fit the arclength gaps from either end; "
                              "give start_point or initial_guess")
        return best, ""


class _ChainSearch:
    """Depth-first search for the ordering of candidates along the cable (see :class:`MarkerTracker`).

    A chain assigns candidates (or nothing, at most ``acquire_missing`` times) to control points 0, 1, ...
    in order. Chains are ranked by (missing points, Σ e²) with e = (chord - Δs) / max(Δs, slack) per link;
    branches that cannot beat the best chain found are cut."""

    def __init__(self, tracker: MarkerTracker, cand: np.ndarray) -> None:
        cfg = tracker.config
        self.s = tracker.marker_s
        self.n = tracker._n
        self.cand = cand
        self.m = cand.shape[0]
        self.tol = cfg.gap_tolerance
        self.slack = cfg.gap_slack_m
        self.skips = cfg.acquire_missing
        self.start = tracker._start
        self.end = tracker._end
        self.length = tracker._length
        diff = cand[:, None, :] - cand[None, :, :]
        self.D = np.sqrt((diff * diff).sum(axis=2))
        self.d_start = None if self.start is None else np.linalg.norm(cand - self.start, axis=1)
        self.d_end = None if self.end is None else np.linalg.norm(cand - self.end, axis=1)
        self.nodes = 0
        self.best: np.ndarray | None = None
        self.best_key = (math.inf, math.inf)

    def _link_err(self, d: np.ndarray | float, ds: float) -> np.ndarray | float:
        return (d - ds) / max(ds, self.slack, 1e-9)

    def _bounds(self, ds: float) -> tuple[float, float]:
        return max(0.0, (1.0 - self.tol) * ds - self.slack), (1.0 + self.tol) * ds + self.slack

    def run(self) -> np.ndarray | None:
        assign = np.full(self.n, -1, dtype=np.int64)
        used = np.zeros(self.m, dtype=bool)
        self._step(0, assign, used, 0, 0.0)
        return self.best

    def _step(self, i: int, assign: np.ndarray, used: np.ndarray, missing: int, cost: float) -> None:
        self.nodes += 1
        if self.nodes > _MAX_NODES or (missing, cost) >= self.best_key:
            return
        s = self.s
        if i == self.n:
            if self.end is not None and self.length is not None:
                got = np.flatnonzero(assign >= 0)
                if got.size == 0:
                    return
                last = int(got[-1])
                lo, hi = self._bounds(self.length - s[last])
                d = float(self.d_end[assign[last]])  # type: ignore[index]
                if not lo <= d <= hi:
                    return
                cost += float(self._link_err(d, self.length - s[last])) ** 2
            if (missing, cost) < self.best_key:
                self.best_key = (missing, cost)
                self.best = assign.copy()
            return
        got = np.flatnonzero(assign[:i] >= 0)
        ok = ~used
        if got.size:
            last = int(got[-1])
            ds = float(s[i] - s[last])
            d = self.D[assign[last]]
            lo, hi = self._bounds(ds)
            ok = ok & (d >= lo) & (d <= hi)
            err = self._link_err(d, ds)
            for j in got[:-1].tolist():
                ok &= self.D[assign[j]] <= (1.0 + self.tol) * (s[i] - s[j]) + self.slack
            if self.d_start is not None:
                ok &= self.d_start <= (1.0 + self.tol) * s[i] + self.slack
        elif self.d_start is not None:
            lo, hi = self._bounds(float(s[i]))
            ok = ok & (self.d_start >= lo) & (self.d_start <= hi)
            err = self._link_err(self.d_start, float(s[i]))
        else:
            err = np.zeros(self.m)
        if self.d_end is not None and self.length is not None:
            ok &= self.d_end <= (1.0 + self.tol) * (self.length - s[i]) + self.slack
        choices = np.flatnonzero(ok)
        e2 = np.asarray(err, dtype=float)[choices] ** 2
        for c, e in zip(choices[np.argsort(e2, kind="stable")].tolist(), np.sort(e2, kind="stable").tolist(), strict=True):
            assign[i] = c
            used[c] = True
            self._step(i + 1, assign, used, missing, cost + e)
            used[c] = False
            assign[i] = -1
        if missing < self.skips:
            self._step(i + 1, assign, used, missing + 1, cost)

    def feasible(self, assign: np.ndarray) -> bool:
        """The ordering ``assign`` satisfies the consecutive and pairwise gap bounds."""
        got = np.flatnonzero(assign >= 0).tolist()
        for a, i in enumerate(got):
            for j in got[a + 1:]:
                d = float(self.D[assign[i], assign[j]])
                lo, hi = self._bounds(float(self.s[j] - self.s[i]))
                if d > hi or (j == got[a + 1] and d < lo):
                    return False
        return True


_NO_POINTS = np.zeros((0, 3))


@njit(cache=True)
def _usual_frame_kernel(pts: np.ndarray, ex: np.ndarray, pred: np.ndarray, gate2: float, excl2: float,
                        ghost2: float) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover (compiled)
    """(c, counts): c (n,) the input in each prediction's gate, or c[0] = -1 if some gate holds no usable
    input or two, or an input lies in two gates; counts = (foreign, ghosts, invalid) among the inputs.
    Inputs with a non-finite coordinate are invalid, those within sqrt(excl2) of an ``ex`` row foreign."""
    n = pred.shape[0]
    k = pts.shape[0]
    c = np.full(n, -1, dtype=np.int64)
    counts = np.zeros(3, dtype=np.int64)
    for j in range(k):
        x, y, z = pts[j, 0], pts[j, 1], pts[j, 2]
        if not (np.isfinite(x) and np.isfinite(y) and np.isfinite(z)):
            counts[2] += 1
            continue
        foreign = False
        for e in range(ex.shape[0]):
            if (x - ex[e, 0]) ** 2 + (y - ex[e, 1]) ** 2 + (z - ex[e, 2]) ** 2 <= excl2:
                foreign = True
                break
        if foreign:
            counts[0] += 1
            continue
        hits = 0
        nearest = np.inf
        for i in range(n):
            d2 = (x - pred[i, 0]) ** 2 + (y - pred[i, 1]) ** 2 + (z - pred[i, 2]) ** 2
            nearest = min(nearest, d2)
            if d2 <= gate2:
                hits += 1
                if c[i] >= 0:  # a second input in this gate
                    c[0] = -1
                    return c, counts
                c[i] = j
        if hits > 1:
            c[0] = -1
            return c, counts
        if hits == 0 and nearest > ghost2:
            counts[1] += 1
    for i in range(n):
        if c[i] < 0:
            c[0] = -1
            return c, counts
    return c, counts


def _squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, m) squared distances [m^2] between points ``a`` (n, 3) and ``b`` (m, 3); (n, 0) for no ``b``."""
    if b.shape[0] == 0:
        return np.zeros((a.shape[0], 0))
    diff = a[:, None, :] - b[None, :, :]
    return np.einsum("ijk,ijk->ij", diff, diff)


def _gated_assignment(d2: np.ndarray, gate2: float) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the assignment of minimum total squared distance among pairs with
    d2 <= gate2, maximising first the number of such pairs. When the admissible pairs already form a
    matching (the usual frame: one marker per gate) it is the answer and the solver is skipped."""
    ok = d2 <= gate2
    if not ok.any():
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    if ok.sum(axis=1).max() <= 1 and ok.sum(axis=0).max() <= 1:
        r, c = np.nonzero(ok)
        return r.astype(np.int64), c.astype(np.int64)
    r, c = linear_sum_assignment(np.where(ok, d2, _FORBIDDEN))
    keep = ok[r, c]
    return r[keep].astype(np.int64), c[keep].astype(np.int64)
