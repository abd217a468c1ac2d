"""dloctl.tracking: acquisition of the marker ordering, gated tracking, occlusions, ghosts, foreign markers.

Scenes are seeded and exact: every test knows which input row is which control point and asserts the
assignment row by row (``assigned``), the NaN rows and the counts, not only that something happened.
Noise is 0.2 mm (the simulated perception's default), far below every gate (20 mm) and gap bound (5 mm
slack), so none of the asserted outcomes depends on the draw.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dloctl.errors import ConfigError, ParameterError
from dloctl.tracking import MarkerTracker, TrackerConfig, TrackResult

S = np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])  # equally spaced: the direction needs a hint
S_ASYM = np.array([0.05, 0.15, 0.3, 0.5, 0.75])  # growing gaps: the gaps alone tell the ends apart
NOISE_M = 2e-4
N_FRAMES = 100


def arc(s: np.ndarray, kappa: float, yaw: float = 0.0, shift: np.ndarray | None = None) -> np.ndarray:
    """Points at arclengths s on a circular arc of curvature kappa [1/m] from the origin, tangent +z at
    s = 0, bending towards +x, turned by ``yaw`` about z and shifted by ``shift`` (world frame)."""
    if abs(kappa) < 1e-9:
        p = np.stack([np.zeros_like(s), np.zeros_like(s), s], axis=1)
    else:
        p = np.stack([(1 - np.cos(kappa * s)) / kappa, np.zeros_like(s), np.sin(kappa * s) / kappa], axis=1)
    c, w = np.cos(yaw), np.sin(yaw)
    p = p @ np.array([[c, -w, 0.0], [w, c, 0.0], [0.0, 0.0, 1.0]]).T
    return p + (0.0 if shift is None else shift)


def moving(frame: int, s: np.ndarray = S) -> np.ndarray:
    """The cable at ``frame`` of 100: bends from kappa 0.5 to 4 1/m while turning and drifting; a marker
    moves at most ~7 mm per frame (asserted in test_scene_moves_as_described)."""
    t = frame / N_FRAMES
    return arc(s, 0.5 + 3.5 * t, yaw=0.6 * t, shift=np.array([0.05 * t, 0.03 * t, 0.0]))


def shuffled(points: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(inputs, perm) with inputs[perm[i]] = points[i] + noise: the true input row of control point i."""
    order = rng.permutation(points.shape[0])  # inputs[j] = points[order[j]]
    inputs = points[order] + rng.normal(0.0, NOISE_M, size=points.shape)
    return inputs, np.argsort(order)


def tracker(s: np.ndarray = S, **kw: object) -> MarkerTracker:
    start = kw.pop("start_point", np.zeros(3))
    guess = kw.pop("initial_guess", None)
    return MarkerTracker(s, TrackerConfig(**kw), start_point=start, initial_guess=guess)  # type: ignore[arg-type]


def expect(res: TrackResult, truth: np.ndarray) -> None:
    """``assigned`` equals ``truth`` (-1: a NaN row) and the points are the assigned inputs."""
    np.testing.assert_array_equal(res.assigned, truth)
    assert np.all(np.isnan(res.points[truth < 0]))
    assert np.all(np.isfinite(res.points[truth >= 0]))


def test_scene_moves_as_described() -> None:
    steps = np.linalg.norm(np.diff(np.stack([moving(f) for f in range(N_FRAMES + 1)]), axis=0), axis=2)
    assert 0.002 < steps.max() < 0.008  # fast enough that a 10-frame occlusion moves a marker past the 20 mm gate
    assert np.linalg.norm(moving(40) - moving(30), axis=1).max() > 0.02


# -- acquisition ------------------------------------------------------------------------------------
def test_acquire_from_start_point_shuffled_points() -> None:
    rng = np.random.default_rng(1)
    inputs, perm = shuffled(moving(50), rng)
    res = tracker().update(inputs)
    assert res.acquired and res.new_acquisition and res.reason == ""
    expect(res, perm)
    np.testing.assert_array_equal(res.points, inputs[perm])
    assert res.rejected == 0 and res.ghosts == 0


def test_acquire_from_initial_guess_shuffled_points() -> None:
    rng = np.random.default_rng(2)
    truth = moving(80)
    guess = truth + rng.uniform(-0.012, 0.012, size=truth.shape)  # a model shape off by ~1 cm
    inputs, perm = shuffled(truth, rng)
    res = tracker(start_point=None, initial_guess=guess).update(inputs)
    assert res.acquired
    expect(res, perm)


def test_initial_guess_too_far_from_the_cable_is_not_acquired() -> None:
    rng = np.random.default_rng(3)
    inputs, _ = shuffled(moving(80), rng)
    res = tracker(start_point=None, initial_guess=moving(80) + [0.05, 0.0, 0.0]).update(inputs)
    assert not res.acquired and "ghost_distance_m" in res.reason
    assert np.all(res.assigned == -1) and np.all(np.isnan(res.points))


def test_acquire_rejects_ghosts_and_foreign_markers() -> None:
    rng = np.random.default_rng(4)
    truth = moving(60)
    tangent = truth[3] - truth[2]
    ghosts = np.array([
        truth[2] + 0.25 * tangent,           # on the cable, 25 mm past marker 2: a chain 1 -> ghost -> 3 fits the gaps too
        truth[4] + [0.0, 0.06, 0.0],         # 6 cm beside a marker
        truth[0] + [0.0, -0.015, 0.015],     # 21 mm from the first marker
        [0.4, 0.4, 0.4],                     # far away
    ])
    foreign = np.array([[0.0, 0.012, -0.01], [0.0, -0.012, -0.01]])  # gripper rigid-body markers
    inputs, perm = shuffled(truth, rng)
    allin = np.vstack([inputs, ghosts, foreign + 1e-4, [[np.nan] * 3]])
    res = tracker().update(allin, exclude=foreign)
    assert res.acquired
    expect(res, perm)
    assert (res.rejected, res.foreign, res.invalid) == (6, 2, 1)
    assert res.ghosts == 2  # the far one and the one 6 cm aside; the other two are within ghost_distance_m of a marker


def test_acquire_without_hints_needs_asymmetric_gaps() -> None:
    rng = np.random.default_rng(5)
    inputs, perm = shuffled(arc(S_ASYM, 1.5), rng)
    res = tracker(S_ASYM, start_point=None).update(inputs)
    assert res.acquired
    expect(res, perm)
    inputs, _ = shuffled(arc(S, 1.5), rng)
    res = tracker(S, start_point=None).update(inputs)
    assert not res.acquired and "direction of the cable ambiguous" in res.reason
    assert np.all(res.assigned == -1)


def test_acquire_with_end_point_only_resolves_direction() -> None:
    rng = np.random.default_rng(6)
    length = 0.7
    truth = arc(np.append(S, length), 1.5)
    inputs, perm = shuffled(truth[:-1], rng)
    t = MarkerTracker(S, TrackerConfig(), end_point=truth[-1], length_m=length)
    res = t.update(inputs)
    assert res.acquired
    expect(res, perm)


# A frame the Motive emulator sent at a trial's start (steel cable, seed 2: markers at s = 0.16 ... 0.64 of
# 0.8 m, 2 ghosts): chained from the first gripper alone, m0 -> m1 -> ghost -> ghost fits the gaps better
# than the cable does (each chord within 30 % of 0.16 m; the chain folds back, which the gaps allow)
FOLD_FRAME = np.array([[0.221, -0.218, 0.144], [0.133, -0.117, 0.059], [0.498, -0.165, 0.119], [0.369, -0.233, 0.179],
                       [0.188, -0.231, 0.139], [0.173, -0.109, 0.044]])
FOLD_TRUE = FOLD_FRAME[[1, 0, 3, 2]]
FOLD_START, FOLD_END = np.array([0.0075, -0.0041, -0.0287]), np.array([0.634, -0.128, 0.050])  # the grippers (rod ends)


def test_the_far_end_keeps_a_ghost_from_standing_in_for_the_far_markers() -> None:
    s = np.array([0.16, 0.32, 0.48, 0.64])
    alone = MarkerTracker(s, TrackerConfig(), start_point=FOLD_START)
    got = alone.update(FOLD_FRAME).points
    assert alone.acquired and not np.allclose(got, FOLD_TRUE)  # the folded chain: what the far-end hint is for
    both = MarkerTracker(s, TrackerConfig(), start_point=FOLD_START)
    both.set_end(FOLD_END, 0.8)
    res = both.update(FOLD_FRAME)
    assert res.acquired and np.allclose(res.points, FOLD_TRUE) and np.allclose(both.end_point, FOLD_END)
    with pytest.raises(ParameterError, match="go together"):
        both.set_end(FOLD_END, None)
    with pytest.raises(ParameterError, match="length_m must be"):
        both.set_end(FOLD_END, 0.5)


def test_acquisition_with_too_few_markers_retries_next_frame() -> None:
    rng = np.random.default_rng(7)
    t = tracker()
    inputs, perm = shuffled(moving(10), rng)
    res = t.update(np.delete(inputs, perm[3], axis=0))
    assert not res.acquired and "at least 6 needed" in res.reason
    assert np.all(np.isnan(res.points)) and np.all(res.assigned == -1) and res.rejected == 5
    inputs, perm = shuffled(moving(11), rng)
    res = t.update(inputs)
    assert res.acquired and res.new_acquisition
    expect(res, perm)


def test_acquire_missing_allows_a_hidden_point_then_reacquires_it() -> None:
    rng = np.random.default_rng(8)
    t = tracker(acquire_missing=1)
    inputs, perm = shuffled(moving(10), rng)
    res = t.update(np.delete(inputs, perm[2], axis=0))
    truth = np.where(perm > perm[2], perm - 1, perm)
    truth[2] = -1
    assert res.acquired
    expect(res, truth)
    inputs, perm = shuffled(moving(11), rng)
    res = t.update(inputs)
    expect(res, perm)
    assert res.reacquired == [2]


def test_no_ordering_fits_when_a_marker_is_beyond_its_gap() -> None:
    truth = moving(10)
    truth[4] += [0.0, 0.2, 0.0]  # 20 cm off: no chain of the gaps reaches it
    res = tracker().update(truth)
    assert not res.acquired and "fits the arclength gaps" in res.reason


# -- tracking ---------------------------------------------------------------------------------------
def run_scene(t: MarkerTracker, frames: range, rng: np.random.Generator, hide: dict[int, list[int]] | None = None,
              extra: dict[int, np.ndarray] | None = None,
              exclude: dict[int, np.ndarray] | None = None) -> list[tuple[TrackResult, np.ndarray]]:
    """Feed ``moving(f)`` for f in frames with the rows shuffled and ids reshuffled every frame; ``hide``
    maps a frame to the control points occluded in it, ``extra`` to rows appended (ghosts, foreign),
    ``exclude`` to the positions passed as foreign.
    Returns (result, expected assigned) per frame."""
    out = []
    for f in frames:
        inputs, perm = shuffled(moving(f), rng)
        hidden = sorted((hide or {}).get(f, []))
        keep = np.setdiff1d(np.arange(len(S)), perm[hidden])
        new_index = np.full(len(S), -1)
        new_index[keep] = np.arange(keep.size)
        inputs = inputs[keep]
        expected = new_index[perm]
        if extra and f in extra:
            inputs = np.vstack([inputs, extra[f]])
        ids = rng.permutation(1000)[: inputs.shape[0]]
        out.append((t.update(inputs, ids=ids, exclude=None if exclude is None else exclude[f]), expected))
    return out


def test_tracks_a_bending_cable_through_id_reshuffles() -> None:
    rng = np.random.default_rng(10)
    for res, expected in run_scene(tracker(), range(N_FRAMES + 1), rng):
        expect(res, expected)
        assert res.rejected == 0 and res.acquired
    assert res.id_changes == len(S)  # reshuffled ids every frame: reported, not followed


def test_id_swap_never_swaps_control_points() -> None:
    rng = np.random.default_rng(11)
    t = tracker()
    ids = np.arange(100, 100 + len(S))  # Motive's ids, stable: row i is control point i
    for f in range(20):
        res = t.update(moving(f) + rng.normal(0, NOISE_M, (len(S), 3)), ids=ids)
    np.testing.assert_array_equal(res.ids, ids)
    swapped = ids.copy()
    swapped[[2, 3]] = swapped[[3, 2]]
    res = t.update(moving(20) + rng.normal(0, NOISE_M, (len(S), 3)), ids=swapped)
    np.testing.assert_array_equal(res.assigned, np.arange(len(S)))  # the control points stay put
    np.testing.assert_array_equal(res.ids, swapped)
    assert res.id_changes == 2
    res = t.update(moving(21), ids=swapped)
    assert res.id_changes == 0


def test_occlusion_bursts_give_nan_rows_then_reacquire_the_right_point() -> None:
    rng = np.random.default_rng(12)
    hide = {f: [4] for f in range(20, 31)}                  # one point, 11 frames (> 20 mm of motion)
    hide |= {f: [2, 3] for f in range(40, 52)}              # two neighbours together
    hide |= {f: [0, 5] for f in range(60, 64)}              # both ends
    hide |= {f: [1] for f in range(70, 72)} | {71: [1, 2]}  # overlapping bursts
    t = tracker()
    results = run_scene(t, range(N_FRAMES + 1), rng, hide=hide)
    for f, (res, expected) in enumerate(results):
        expect(res, expected)  # NaN exactly while hidden, the right marker as soon as it is back
        hidden_now, hidden_before = set(hide.get(f, [])), set(hide.get(f - 1, []))
        assert res.lost == sorted(hidden_now - hidden_before)
        assert res.reacquired == sorted(hidden_before - hidden_now)
        assert res.rejected == 0
    assert np.linalg.norm(moving(31)[4] - moving(20)[4]) > t.config.max_jump_m  # the carried prediction mattered


def test_hidden_point_is_carried_by_its_neighbours_not_left_behind() -> None:
    rng = np.random.default_rng(13)
    t = tracker()
    run_scene(t, range(0, 20), rng)
    run_scene(t, range(20, 40), rng, hide={f: [3] for f in range(20, 40)})
    err = np.linalg.norm(t.estimate[3] - moving(39)[3])
    moved = np.linalg.norm(moving(39)[3] - moving(19)[3])
    assert moved > 0.05 and err < 0.1 * moved


def test_ghosts_near_the_cable_outside_the_gate_are_rejected() -> None:
    rng = np.random.default_rng(14)
    # 23, 24 and 45 mm off markers 0, 1 and 3: outside the 20 mm gate; the 45 mm one is also beyond
    # ghost_distance_m (30 mm) from every expected position, the other two are not (margins > 3 mm,
    # more than markers 0 and 1 move between two frames: < 1.5 mm).
    offsets = np.array([[0.0, 0.023, 0.0], [0.024, 0.0, 0.0], [0.0, -0.045, 0.0]])
    extra = {f: moving(f)[[0, 1, 3]] + offsets for f in range(N_FRAMES + 1)}
    hide = {f: [3] for f in range(50, 55)}  # even with marker 3 hidden, its ghost is not taken
    for res, expected in run_scene(tracker(), range(N_FRAMES + 1), rng, hide=hide, extra=extra):
        expect(res, expected)
        assert res.rejected == 3 and res.ghosts == 1


def test_foreign_markers_in_exclude_are_rejected_even_inside_the_gate() -> None:
    gripper = {f: moving(f)[[0]] + [[0.012, 0.0, 0.0]] for f in range(N_FRAMES + 1)}  # 12 mm from marker 0
    hide = {f: [0] for f in range(30, 36)}
    # Control: without exclude, the gripper marker inside the gate of hidden control point 0 is taken for it.
    stolen = run_scene(tracker(), range(40), np.random.default_rng(15), hide=hide, extra=gripper)
    assert all(res.assigned[0] == len(S) - 1 for res, _ in stolen[30:36])  # the appended row, after the 5 seen markers
    exclude = {f: g + 3e-4 for f, g in gripper.items()}  # the rigid body's marker, as Motive fits it
    for res, expected in run_scene(tracker(), range(N_FRAMES + 1), np.random.default_rng(15), hide=hide, extra=gripper, exclude=exclude):
        expect(res, expected)
        assert res.foreign == 1 and res.rejected == 1 and res.ghosts == 0


def test_marker_jumping_beyond_the_gate_is_rejected_then_recovered() -> None:
    t = tracker()
    rng = np.random.default_rng(16)
    for f in range(30):
        res = t.update(moving(f) + rng.normal(0, NOISE_M, (len(S), 3)))
    jumped = moving(30)
    jumped[2] += [0.0, 0.035, 0.0]  # 35 mm in one frame: beyond the 20 mm gate
    res = t.update(jumped)
    np.testing.assert_array_equal(res.assigned, [0, 1, -1, 3, 4, 5])
    assert res.lost == [2] and res.rejected == 1 and res.ghosts == 1
    res = t.update(jumped)  # it stays there: still not the control point
    np.testing.assert_array_equal(res.assigned, [0, 1, -1, 3, 4, 5])
    res = t.update(moving(31))
    np.testing.assert_array_equal(res.assigned, np.arange(len(S)))
    assert res.reacquired == [2] and res.rejected == 0


def test_reacquisition_candidate_must_fit_the_gap_to_its_neighbour() -> None:
    # A wide gate (50 mm) and a tight gap tolerance (10 %): a candidate 45 mm beyond the hidden end point's
    # prediction is inside the gate but 145 mm from marker 4, more than the 115 mm the 100 mm of cable allows.
    t = tracker(max_jump_m=0.05, gap_tolerance=0.1)
    base = arc(S, 1.0)
    t.update(base)
    t.update(base[:5])
    tangent = (base[5] - base[4]) / np.linalg.norm(base[5] - base[4])
    res = t.update(np.vstack([base[:5], base[5] + 0.045 * tangent]))
    np.testing.assert_array_equal(res.assigned, [0, 1, 2, 3, 4, -1])
    assert res.rejected == 1
    res = t.update(np.vstack([base[:5], base[5] + 0.01 * tangent]))  # 10 mm off: fits, re-acquired
    np.testing.assert_array_equal(res.assigned, np.arange(6))


def test_confirm_frames_delays_reacquisition() -> None:
    rng = np.random.default_rng(17)
    hide = {f: [1] for f in range(10, 15)}
    results = run_scene(tracker(confirm_frames=3), range(30), rng, hide=hide)
    for f in range(15, 17):  # back in the inputs, but not yet confirmed: still NaN, the marker is rejected
        res, expected = results[f]
        expected = expected.copy()
        expected[1] = -1
        expect(res, expected)
        assert res.rejected == 1
    res, expected = results[17]
    expect(res, expected)
    assert res.reacquired == [1]


def test_a_flicker_of_one_frame_is_not_confirmed() -> None:
    t = tracker(confirm_frames=2)
    for f in range(10):
        t.update(moving(f))
    for f in range(10, 20):
        pts = np.delete(moving(f), 4, axis=0)
        if f == 14:
            pts = moving(f)
        res = t.update(pts)
        assert res.assigned[4] == -1
    assert t.update(moving(20)).assigned[4] == -1
    assert t.update(moving(21)).assigned[4] == 4


def test_everything_lost_for_long_acquires_again() -> None:
    t = tracker(lost_reset_frames=5)
    for f in range(5):
        t.update(moving(f))
    for _ in range(4):
        res = t.update(np.zeros((0, 3)))
        assert res.acquired and np.all(res.assigned == -1)
    res = t.update(np.zeros((0, 3)))
    assert not res.acquired and "acquiring the ordering again" in res.reason
    rng = np.random.default_rng(18)
    inputs, perm = shuffled(moving(90), rng)  # the cable moved far meanwhile: only a new acquisition finds it
    res = t.update(inputs)
    assert res.acquired and res.new_acquisition
    expect(res, perm)


def test_dropped_frames_widen_the_gate() -> None:
    base = arc(S, 1.0)
    for frames, seen in ((1, False), (2, True)):
        t = tracker(predict_velocity=False)
        t.update(base)
        res = t.update(base + [0.03, 0.0, 0.0], frames=frames)  # 30 mm: two frames of 15 mm
        assert bool(np.all(res.assigned >= 0)) is seen


def test_the_widened_gate_never_reaches_the_closest_two_markers_may_come() -> None:
    """After many dropped frames (a reader stalled by a loaded machine) the gate grows with the frames
    elapsed, but is capped at (1 - gap_tolerance) x smallest gap - gap_slack_m (65 mm here): beyond it a
    hidden point could take its neighbour's marker (seen once under load: a ghost 0.2 m away taken)."""
    base = arc(S, 1.0)
    t = tracker(predict_velocity=False)
    t.update(base)
    cap = (1.0 - t.config.gap_tolerance) * 0.1 - t.config.gap_slack_m
    res = t.update(base + [cap - 0.005, 0.0, 0.0], frames=500)  # within the cap: still the same points
    assert np.all(res.assigned >= 0)
    t2 = tracker(predict_velocity=False)
    t2.update(base)
    res = t2.update(base + [cap + 0.01, 0.0, 0.0], frames=500)  # 500 x 20 mm would be 10 m: capped
    assert np.all(res.assigned == -1) and res.lost == list(range(len(S)))


def test_constant_velocity_prediction_follows_fast_motion() -> None:
    base = arc(S, 1.0)
    shifts = np.cumsum(np.minimum(np.arange(1, 16) * 0.004, 0.03))  # accelerates to 30 mm per frame
    for predict, expected_all in ((True, True), (False, False)):
        t = tracker(predict_velocity=predict)
        t.update(base)
        seen = [bool(np.all(t.update(base + [dx, 0.0, 0.0]).assigned >= 0)) for dx in shifts]
        assert all(seen) is expected_all


def test_nan_rows_in_the_input_are_ignored() -> None:
    t = tracker()
    pts = np.vstack([[[np.nan, 0.0, 0.0]], moving(0)])
    res = t.update(pts)
    np.testing.assert_array_equal(res.assigned, np.arange(1, len(S) + 1))
    assert res.invalid == 1 and res.rejected == 0


def test_reset_forgets_the_ordering_and_keeps_the_hints() -> None:
    t = tracker()
    t.update(moving(0))
    t.reset()
    assert not t.acquired and np.all(np.isnan(t.estimate))
    assert t.start_point is not None
    res = t.update(moving(0)[::-1].copy())
    np.testing.assert_array_equal(res.assigned, np.arange(len(S))[::-1])


# -- bad input --------------------------------------------------------------------------------------
@pytest.mark.parametrize(("kwargs", "match"), [
    ({"max_jump_m": -0.01}, r"tracker\.max_jump_m must be a number in \(0, 1\] \[m\]"),
    ({"gap_tolerance": 1.0}, r"tracker\.gap_tolerance must be a number in \(0, 1\)"),
    ({"confirm_frames": 0}, r"tracker\.confirm_frames"),
    ({"max_jump_m": 0.07}, r"tracker\.max_jump_m must be below the closest two markers may come \(0\.065 m"),
    ({"acquire_missing": 6}, r"tracker\.acquire_missing must be below the number of control points \(6\)"),
])
def test_bad_config_names_the_key(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        MarkerTracker(S, TrackerConfig(**kwargs))  # type: ignore[arg-type]


@pytest.mark.parametrize(("s", "match"), [
    ([0.1, 0.3, 0.2], "increase strictly"), ([], "non-empty"), ([0.1, float("nan")], "finite"), ([[0.1, 0.2]], "non-empty list"),
])
def test_bad_marker_s(s: list[float], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        MarkerTracker(np.array(s), TrackerConfig())


def test_bad_arrays_raise_parameter_error() -> None:
    with pytest.raises(ParameterError, match=r"initial_guess must be \(6, 3\)"):
        MarkerTracker(S, TrackerConfig(), initial_guess=np.zeros((5, 3)))
    with pytest.raises(ParameterError, match="start_point must be 3 finite"):
        MarkerTracker(S, TrackerConfig(), start_point=np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ParameterError, match="end_point and length_m go together"):
        MarkerTracker(S, TrackerConfig(), end_point=np.zeros(3))
    t = MarkerTracker(S, TrackerConfig())
    with pytest.raises(ParameterError, match=r"points must be a \(k, 3\)"):
        t.update(np.zeros((4, 2)))
    with pytest.raises(ParameterError, match=r"ids must be \(6,\)"):
        t.update(moving(0), ids=np.arange(5))
    with pytest.raises(ParameterError, match=r"exclude must be an \(m, 3\)"):
        t.update(moving(0), exclude=np.zeros(3))


def test_every_config_field_declares_its_range() -> None:
    for f in dataclasses.fields(TrackerConfig):
        if f.type in ("float", "int"):
            assert "valid" in f.metadata, f.name


def test_read_only_and_strided_inputs_are_accepted() -> None:
    t = tracker()
    t.update(moving(0))
    buf = np.hstack([moving(1), np.zeros((len(S), 1))])[:, :3]  # a strided view, as a decoder might hand over
    ro = moving(2).copy()
    ro.setflags(write=False)
    np.testing.assert_array_equal(t.update(buf).assigned, np.arange(len(S)))
    np.testing.assert_array_equal(t.update(ro, exclude=np.zeros((0, 3))).assigned, np.arange(len(S)))
