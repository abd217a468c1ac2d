"""Properties of the safety supervisor (dloctl.control.safety) for arbitrary input.

Hypothesis draws limits, twists (NaN, ±inf and huge values included), gripper poses (inside and outside
the box, near its walls, at and beyond the separation limit, occasionally NaN), periods and histories of
filter calls (so the acceleration limit works from a non-zero previous output). Whatever it draws, the
output is finite, and no speed, workspace or separation limit is exceeded; the acceleration limit holds
unless a position limit (wall or separation) had to act, in which case the position limit wins (see
``Supervisor.filter``). Non-finite input always gives zero twists and a stop reason.

Tolerances. Speed, workspace and separation are checked with no tolerance at all: the supervisor's last
step checks its output with the same floating-point expressions used here (|v| by ``math.hypot``, next
position ``p + v dt``, next distance ``|(p_b + v_b dt) - (p_a + v_a dt)|``), so a pass there is a pass
here bit for bit. ``np.linalg.norm`` (a BLAS dot product, then sqrt) may round differently from
``math.hypot``: each is within 2 ulp of the exact norm, so it is checked to ``vmax (1 + 4 eps)``. The
acceleration bound is checked to ``amax dt (1 + 8 eps) + 2 eps (|v_prev| + |v_out|)``: the blend
``prev + t (cmd - prev)`` rounds each component once (eps/2 of |v_out|), the subtraction this test does
to recover the change rounds once more (eps/2 of |v_prev| + |v_out|), and the blend factor
``amax dt / |cmd - prev|`` carries a few roundings of its own (< 4 eps relative).
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict
from types import SimpleNamespace
from typing import Any, cast

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dloctl.config import SafetyConfig
from dloctl.contracts import Pose
from dloctl.control.safety import NOTE_ACCEL, NOTE_RECHECK, NOTE_SEPARATION, NOTE_WALL, Supervisor, Verdict
from dloctl.errors import ConfigError

EPS = float(np.finfo(float).eps)
NAN, INF = math.nan, math.inf
L_ROD = 0.5
LO, HI = (-1.0, -1.0, -1.0), (1.5, 1.0, 1.0)  # the default box
POSITION_NOTES = (NOTE_WALL, NOTE_SEPARATION, NOTE_RECHECK)

# Example counts keep the file at ~10 s of CPU; 3000 examples per property were run once with no failure.
PROPS = settings(deadline=None, max_examples=120)
PROPS_LONG = settings(deadline=None, max_examples=50)  # 25 periods each


def rotation(rotvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: the rotation by |w| about w (exact enough for a pose the filter only checks)."""
    th = float(np.linalg.norm(rotvec))
    if th < 1e-12:
        return np.eye(3)
    k = rotvec / th
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(th) * K + (1.0 - math.cos(th)) * (K @ K)


def safety_cfg(**kw: Any) -> SafetyConfig:
    """Safety limits as a plain object (what a plugin might pass): nothing validates them but the supervisor."""
    base = asdict(SafetyConfig())
    base.update(kw)
    return cast(SafetyConfig, SimpleNamespace(**base))  # duck-typed on purpose: no dataclass check runs


# ------------------------------------------------------------------------------------------------ strategies
finite_component = st.one_of(
    st.floats(-1.0, 1.0),  # the law's usual range
    st.floats(-1e300, 1e300),  # huge: the norms must not overflow into inf or NaN
    st.sampled_from([0.0, -0.0, 5e-324, 1e-300, 0.1, -0.1]),
)
non_finite = st.sampled_from([NAN, INF, -INF])

limits = st.fixed_dictionaries({
    "max_speed_m_s": st.one_of(st.floats(1e-3, 1.0), st.just(0.1), st.just(1e9)),
    "max_angular_speed_rad_s": st.one_of(st.floats(1e-3, 2.5), st.just(0.6), st.just(1e9)),
    "max_accel_m_s2": st.one_of(st.floats(1e-2, 13.0), st.just(1.0), st.just(1e9)),  # 1e9: accel not binding
    "max_angular_accel_rad_s2": st.one_of(st.floats(1e-2, 25.0), st.just(6.0), st.just(1e9)),
    "separation_margin": st.one_of(st.floats(0.0, 0.5), st.just(0.02)),
})
periods = st.one_of(st.just(0.01), st.floats(1e-4, 0.05), st.floats(0.05, 1.0))  # > 0.1 s: beyond the wall horizon


@st.composite
def coordinate(draw: st.DrawFn, a: int) -> float:
    lo, hi = LO[a], HI[a]
    return draw(st.one_of(
        st.floats(lo, hi),  # inside
        st.sampled_from([lo, hi]),  # on a wall
        st.floats(hi - 1e-3, hi), st.floats(lo, lo + 1e-3),  # near a wall
        st.floats(lo - 0.5, hi + 0.5),  # sometimes outside
    ))


@st.composite
def position(draw: st.DrawFn) -> np.ndarray:
    return np.array([draw(coordinate(a)) for a in range(3)])


@st.composite
def pose(draw: st.DrawFn, p: np.ndarray | None = None) -> Pose:
    rv = np.array(draw(st.lists(st.floats(-4.0, 4.0), min_size=3, max_size=3)))
    return Pose(draw(position()) if p is None else p, rotation(rv))


@st.composite
def scenario(draw: st.DrawFn) -> tuple[Supervisor, list[Pose]]:
    """A supervisor and starting gripper poses; the ends at, near or beyond the separation limit often."""
    arms = draw(st.sampled_from([1, 2]))
    kw = draw(limits)
    base = Pose(np.array([0.0, 0.0, 0.0]), np.eye(3)) if arms == 1 else None
    sup = Supervisor(safety_cfg(**kw), L_ROD, arms, base)
    first = draw(pose()) if arms == 2 else base
    assert first is not None
    # the far end: anywhere, or at a distance around L (1 - margin) from the first end / the clamp
    smax = sup.max_separation
    direction = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3)))
    if draw(st.booleans()) and np.linalg.norm(direction) > 1e-3:
        dist = draw(st.one_of(st.just(smax), st.floats(0.9 * smax, 1.1 * smax), st.floats(0.0, L_ROD)))
        far = draw(pose(first.p + dist * direction / np.linalg.norm(direction)))
    else:
        far = draw(pose())
    return sup, ([first, far] if arms == 2 else [far])


@st.composite
def twist_rows(draw: st.DrawFn, arms: int) -> np.ndarray:
    return np.array(draw(st.lists(st.lists(finite_component, min_size=6, max_size=6), min_size=arms, max_size=arms)))


# ------------------------------------------------------------------------------------------------ checks
def ends(sup: Supervisor, ps: list[np.ndarray], tw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    if sup.arms == 2:
        return ps[0], ps[1], tw[0, :3], tw[1, :3]
    assert sup.base is not None
    return sup.base.p, ps[0], np.zeros(3), tw[0, :3]


def check_limits(sup: Supervisor, cmd: np.ndarray, grippers: list[Pose], dt: float, prev: np.ndarray, v: Verdict) -> None:
    """Every property of one valid filter call (see the module docstring for the tolerances)."""
    out = v.twists
    assert v.stop_reason == ""
    assert out.shape == (sup.arms, 6) and np.all(np.isfinite(out))
    assert 0.0 <= v.speed_scale <= 1.0
    vmax, wmax = sup.max_speed, sup.max_angular_speed
    for i in range(sup.arms):
        # speed: exact with the supervisor's own norm, 4 eps with numpy's
        assert math.hypot(*out[i, :3]) <= vmax and math.hypot(*out[i, 3:]) <= wmax, (out[i], vmax, wmax)
        assert np.linalg.norm(out[i, :3]) <= vmax * (1 + 4 * EPS) and np.linalg.norm(out[i, 3:]) <= wmax * (1 + 4 * EPS)
        # workspace: a gripper inside the box on an axis stays inside it for one period, and approaches
        # the wall at most at (distance to it) / max(wall horizon, dt); outside, it does not move further out
        p = grippers[i].p
        h = max(sup.wall_horizon_s, dt)
        for a in range(3):
            va, nxt = out[i, a], p[a] + out[i, a] * dt
            if LO[a] <= p[a] <= HI[a]:
                assert LO[a] <= nxt <= HI[a], (i, a, p[a], va, dt)
                assert (va <= (HI[a] - p[a]) / h) if va > 0 else (-va <= (p[a] - LO[a]) / h)
            elif p[a] > HI[a]:
                assert va <= 0.0
            else:
                assert va >= 0.0
    # separation: the next distance never exceeds max(L (1 - margin), the current distance)
    pa, pb, wa, wb = ends(sup, [g.p for g in grippers], out)
    now = math.hypot(*(pb - pa))
    nxt = math.hypot(*((pb + wb * dt) - (pa + wa * dt)))
    assert nxt <= max(sup.max_separation, now), (now, nxt, sup.max_separation)
    # acceleration: holds unless a position limit had to act (then the position limit wins, above)
    if not any(n in v.notes for n in POSITION_NOTES):
        for i in range(sup.arms):
            for sl, amax in ((slice(0, 3), sup.max_accel), (slice(3, 6), sup.max_angular_accel)):
                dv = math.hypot(*(out[i, sl] - prev[i, sl]))
                tol = 2 * EPS * (math.hypot(*out[i, sl]) + math.hypot(*prev[i, sl]))
                assert dv <= amax * dt * (1 + 8 * EPS) + tol, (i, sl, dv, amax * dt)
    # direction: when only the speed limit acted, every arm is scaled by the one common factor
    if not any(n in v.notes for n in (NOTE_ACCEL, *POSITION_NOTES)):
        np.testing.assert_array_equal(out, cmd * v.speed_scale)
        if v.speed_scale == 1.0:
            assert v.notes == ""


# ------------------------------------------------------------------------------------------------ properties
@PROPS
@given(data=st.data(), start=scenario(), dt=periods)
def test_no_limit_is_exceeded_over_a_history(data: st.DataObject, start: tuple[Supervisor, list[Pose]], dt: float) -> None:
    sup, grippers = start
    prev = np.zeros((sup.arms, 6))
    for _ in range(data.draw(st.integers(1, 8), label="steps")):
        action = data.draw(st.sampled_from(["move", "move", "move", "jump", "hold"]), label="action")
        if action == "hold":
            assert np.all(sup.hold() == 0.0)
            prev = np.zeros((sup.arms, 6))
            continue
        if action == "jump":  # the measured poses jump (a re-grasp, a perception glitch)
            grippers = [data.draw(pose(), label="jump") for _ in range(sup.arms)]
        cmd = data.draw(twist_rows(sup.arms), label="cmd")
        v = sup.filter(cmd.copy(), grippers, dt)
        check_limits(sup, cmd, grippers, dt, prev, v)
        prev = v.twists
        # the arms move as commanded (positions only; a pure rotation keeps the test about the filter)
        grippers = [Pose(g.p + prev[i, :3] * dt, g.R) for i, g in enumerate(grippers)]


@PROPS_LONG
@given(start=scenario(), dt=periods, data=st.data())
def test_a_sustained_command_never_breaks_a_limit(start: tuple[Supervisor, list[Pose]], dt: float, data: st.DataObject) -> None:
    """The same (often outward, separating) command for many periods, as a stuck law would send."""
    sup, grippers = start
    cmd = data.draw(twist_rows(sup.arms), label="cmd")
    prev = np.zeros((sup.arms, 6))
    for _ in range(25):
        v = sup.filter(cmd, grippers, dt)
        check_limits(sup, cmd, grippers, dt, prev, v)
        prev = v.twists
        grippers = [Pose(g.p + prev[i, :3] * dt, g.R) for i, g in enumerate(grippers)]


@PROPS
@given(start=scenario(), dt=periods, data=st.data())
def test_non_finite_input_gives_zeros_and_a_stop_reason(start: tuple[Supervisor, list[Pose]], dt: float, data: st.DataObject) -> None:
    sup, grippers = start
    valid = list(grippers)
    cmd = data.draw(twist_rows(sup.arms), label="cmd")
    sup.filter(cmd, grippers, 0.01)  # a non-zero previous output
    where = data.draw(st.sampled_from(["twist", "p", "R", "dt"]), label="where")
    bad = data.draw(non_finite, label="bad")
    arm = data.draw(st.integers(0, sup.arms - 1), label="arm")
    if where == "twist":
        cmd = cmd.copy()
        cmd[arm, data.draw(st.integers(0, 5), label="component")] = bad
        expect = f"non-finite commanded twist for arm {arm}: "
    elif where in ("p", "R"):
        g = grippers[arm]
        p, R = g.p.copy(), g.R.copy()
        (p if where == "p" else R).flat[data.draw(st.integers(0, 2 if where == "p" else 8), label="index")] = bad
        grippers = [*grippers[:arm], Pose(p, R), *grippers[arm + 1:]]
        expect = f"non-finite gripper {arm} pose: {where} "
    else:
        dt = bad
        expect = "non-finite or non-positive period dt_s"
    v = sup.filter(cmd, grippers, dt)
    assert np.all(v.twists == 0.0) and v.twists.shape == (sup.arms, 6)
    assert v.stop_reason.startswith(expect), v.stop_reason
    assert v.speed_scale == 0.0
    # the arms are to be stopped: the next command ramps up from rest again
    again = data.draw(twist_rows(sup.arms), label="again")
    check_limits(sup, again, valid, 0.01, np.zeros((sup.arms, 6)), sup.filter(again, valid, 0.01))


sigmas = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([NAN, INF, -INF, -1.0, 0.0, 1e-6, 5e-7]))
stales = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(0.0, 1.0), st.sampled_from([NAN, INF, -INF, 0.5]))


@PROPS
@given(sigma=sigmas, stale=stales, data=st.data())
def test_stop_check_stops_exactly_when_something_is_wrong(sigma: float, stale: float, data: st.DataObject) -> None:
    sup = Supervisor(safety_cfg(), L_ROD, 2, None)
    grippers = [data.draw(pose(), label="gripper") for _ in range(2)]
    if data.draw(st.booleans(), label="spoil a pose"):
        i = data.draw(st.integers(0, 1), label="arm")
        p = grippers[i].p.copy()
        p[data.draw(st.integers(0, 2), label="axis")] = data.draw(non_finite, label="bad")
        grippers[i] = Pose(p, grippers[i].R)
    finite_poses = all(np.all(np.isfinite(g.p)) and np.all(np.isfinite(g.R)) for g in grippers)
    inside = finite_poses and all(np.all(g.p >= np.array(LO) - 1e-9) and np.all(g.p <= np.array(HI) + 1e-9) for g in grippers)
    sigma_bad = math.isinf(sigma) or sigma < 0 or (math.isfinite(sigma) and sigma < sup.sigma_threshold)
    stale_bad = not math.isfinite(stale) or stale > sup.stale_timeout
    reason = sup.stop_check(sigma, stale, grippers)
    assert (reason != "") == (not inside or sigma_bad or stale_bad), (sigma, stale, reason)
    if not finite_poses:
        assert reason.startswith("non-finite gripper")
    elif not math.isfinite(stale):
        assert reason.startswith("non-finite perception staleness")
    elif math.isinf(sigma) or sigma < 0:
        assert "not a valid estimate" in reason


# ------------------------------------------------------------------------------------------------ examples
def test_speed_is_rechecked_after_the_separation_correction() -> None:
    """At the limit, opposite sideways motion at full speed: removing the separating part adds speed to
    both arms along their axis, so the last step scales all twists down (the direction kept)."""
    sup = Supervisor(safety_cfg(max_accel_m_s2=1e9), L_ROD, 2, None)
    smax = sup.max_separation
    grippers = [Pose(np.zeros(3), np.eye(3)), Pose(np.array([smax, 0.0, 0.0]), np.eye(3))]
    cmd = np.array([[0.0, -0.1, 0.0, 0, 0, 0], [0.0, 0.1, 0.0, 0, 0, 0]])
    v = sup.filter(cmd, grippers, 0.01)
    assert max(math.hypot(*v.twists[i, :3]) for i in range(2)) <= 0.1  # HEAD: 0.1000002 m/s
    assert NOTE_SEPARATION in v.notes and NOTE_RECHECK in v.notes
    check_limits(sup, cmd, grippers, 0.01, np.zeros((2, 6)), v)


def test_a_wall_outranks_the_acceleration_limit() -> None:
    """Moving at 0.1 m/s towards a wall and reported 0.1 mm from it: the wall cap (0.001 m/s) is a
    deceleration of 0.099 m/s in one 10 ms period, ten times a_max dt; the wall wins."""
    sup = Supervisor(safety_cfg(max_accel_m_s2=1.0), L_ROD, 2, None)
    far = [Pose(np.array([0.0, 0.0, 0.0]), np.eye(3)), Pose(np.array([0.3, 0.0, 0.0]), np.eye(3))]
    cmd = np.array([[0.0] * 6, [0.1, 0, 0, 0, 0, 0]])
    for _ in range(20):  # ramp up to 0.1 m/s at 1 m/s^2
        v = sup.filter(cmd, far, 0.01)
    assert v.twists[1, 0] == pytest.approx(0.1)
    near = [far[0], Pose(np.array([HI[0] - 1e-4, 0.0, 0.0]), np.eye(3))]  # 0.3 m -> 1.4999 m: a jump
    sup.max_separation = 10.0  # the jump is about the wall, not the cable
    v = sup.filter(cmd, near, 0.01)
    assert v.twists[1, 0] == pytest.approx(1e-4 / sup.wall_horizon_s, rel=1e-9)
    assert 0.1 - v.twists[1, 0] > 9 * sup.max_accel * 0.01
    assert "gripper 1 " + NOTE_WALL in v.notes
    assert near[1].p[0] + v.twists[1, 0] * 0.01 <= HI[0]


def test_a_period_longer_than_the_wall_horizon_still_stays_inside() -> None:
    sup = Supervisor(safety_cfg(max_speed_m_s=1.0, max_accel_m_s2=1e9), L_ROD, 2, None)
    grippers = [Pose(np.array([0.2, 0.0, 0.7]), np.eye(3)), Pose(np.array([0.2, 0.0, 0.95]), np.eye(3))]  # 0.25 m apart
    v = sup.filter(np.array([[0.0] * 6, [0, 0, 1.0, 0, 0, 0]]), grippers, 0.5)  # 0.5 s > 0.1 s horizon
    assert v.twists[1, 2] == pytest.approx(0.05 / 0.5)
    assert 0.95 + v.twists[1, 2] * 0.5 <= 1.0


def test_huge_finite_twists_are_scaled_not_overflowed() -> None:
    sup = Supervisor(safety_cfg(max_accel_m_s2=1e9, max_angular_accel_rad_s2=1e9), L_ROD, 2, None)
    cmd = np.array([[1e300, 1e300, 0, 0, 0, 1e300], [0.0, -1e300, 0, 0, 0, 0]])
    v = sup.filter(cmd, [Pose(np.zeros(3), np.eye(3)), Pose(np.array([0.3, 0, 0]), np.eye(3))], 0.01)
    assert v.speed_scale > 0 and np.all(np.isfinite(v.twists))
    np.testing.assert_array_equal(v.twists, cmd * v.speed_scale)
    assert math.hypot(*v.twists[0, :3]) <= 0.1 and math.hypot(*v.twists[0, 3:]) <= 0.6


@pytest.mark.parametrize(("twists", "dt", "match"), [
    ([[NAN, 0, 0, 0, 0, 0], [0] * 6], 0.01, r"^non-finite commanded twist for arm 0: \[nan, 0\.0"),
    ([[0] * 6, [0, 0, 0, 0, INF, 0]], 0.01, r"^non-finite commanded twist for arm 1: \[0\.0, 0\.0, 0\.0, 0\.0, inf"),
    ([[0] * 6], 0.01, r"^commanded twists have shape \(1, 6\), expected \(2, 6\)$"),
    ([[0] * 5, [0] * 5], 0.01, r"^commanded twists have shape \(2, 5\)"),
    ([["a"] * 6, [0] * 6], 0.01, r"^commanded twists are not numeric$"),
    ([[0] * 6, [0] * 6], NAN, r"^non-finite or non-positive period dt_s nan \(must be a finite number > 0 \[s\]\)$"),
    ([[0] * 6, [0] * 6], 0.0, r"^non-finite or non-positive period dt_s 0\.0"),
    ([[0] * 6, [0] * 6], -0.01, r"^non-finite or non-positive period dt_s -0\.01"),
    ([[0] * 6, [0] * 6], INF, r"^non-finite or non-positive period dt_s inf"),
])
def test_filter_refuses_bad_input(twists: list[list[Any]], dt: float, match: str) -> None:
    sup = Supervisor(safety_cfg(), L_ROD, 2, None)
    v = sup.filter(np.array([[0.05, 0, 0, 0, 0, 0], [0] * 6]), [Pose(np.zeros(3), np.eye(3)), Pose(np.array([0.3, 0, 0]), np.eye(3))], 0.01)
    assert np.any(v.twists != 0)
    v = sup.filter(twists, [Pose(np.zeros(3), np.eye(3)), Pose(np.array([0.3, 0, 0]), np.eye(3))], dt)  # type: ignore[arg-type]  # bad on purpose
    assert np.all(v.twists == 0.0) and v.twists.shape == (2, 6)
    assert v.stop_reason and "\n" not in v.stop_reason
    assert re.search(match, v.stop_reason), v.stop_reason


def test_filter_refuses_bad_gripper_poses() -> None:
    sup = Supervisor(safety_cfg(), L_ROD, 2, None)
    ok = Pose(np.zeros(3), np.eye(3))
    cmd = np.zeros((2, 6))
    assert sup.filter(cmd, [ok, Pose(np.array([0.0, NAN, 0.0]), np.eye(3))], 0.01).stop_reason == "non-finite gripper 1 pose: p [0.0, nan, 0.0]"
    R = np.eye(3)
    R[2, 2] = INF
    assert sup.filter(cmd, [Pose(np.zeros(3), R), ok], 0.01).stop_reason.startswith("non-finite gripper 0 pose: R [[1.0, 0.0, 0.0]")
    assert sup.filter(cmd, [ok], 0.01).stop_reason == "expected 2 gripper poses, got 1"
    assert sup.filter(cmd, [ok, Pose(np.zeros(2), np.eye(3))], 0.01).stop_reason.startswith("invalid gripper 1 pose: shapes p (2,)")


def test_stop_check_reasons_for_invalid_values() -> None:
    sup = Supervisor(safety_cfg(sigma_min=1e-6, stale_timeout_s=0.5), L_ROD, 2, None)
    inside = [Pose(np.zeros(3), np.eye(3)), Pose(np.array([0.3, 0, 0]), np.eye(3))]
    assert sup.stop_check(NAN, 0.0, inside) == ""  # no stability estimate yet: not a stop
    assert sup.stop_check(1e-3, NAN, inside) == "non-finite perception staleness nan s (timeout 0.50 s)"
    assert sup.stop_check(1e-3, INF, inside) == "non-finite perception staleness inf s (timeout 0.50 s)"
    assert sup.stop_check(INF, 0.0, inside) == "stability: sigma_min inf is not a valid estimate (a singular value is finite and >= 0)"
    assert sup.stop_check(-INF, 0.0, inside).startswith("stability: sigma_min -inf is not a valid estimate")
    assert sup.stop_check(-1e-3, 0.0, inside).startswith("stability: sigma_min -0.001 is not a valid estimate")
    bad = [inside[0], Pose(np.array([0.3, 0, 0]), np.full((3, 3), NAN))]
    assert sup.stop_check(1e-3, 0.0, bad).startswith("non-finite gripper 1 pose: R [[nan")
    assert sup.stop_check(1e-3, 0.0, [Pose(np.array([INF, 0, 0]), np.eye(3)), inside[1]]) == "non-finite gripper 0 pose: p [inf, 0.0, 0.0]"
    assert sup.stop_check(1e-3, 0.0, inside[:1]) == "expected 2 gripper poses, got 1"


# ------------------------------------------------------------------------------------------------ limits
K = "controller.safety."
POSITIVE = ("max_speed_m_s", "max_angular_speed_rad_s", "max_accel_m_s2", "max_angular_accel_rad_s2", "stale_timeout_s")


@pytest.mark.parametrize("key", POSITIVE)
@pytest.mark.parametrize("value", [NAN, INF, -INF, 0.0, -0.1, "0.1", True, None])
def test_positive_limits_are_refused_unless_finite_and_positive(key: str, value: Any) -> None:
    with pytest.raises(ConfigError, match=rf"^{K}{key} must be a finite number > 0 \[[^]]+\], got {re.escape(repr(value))}$"):
        Supervisor(safety_cfg(**{key: value}), L_ROD, 2, None)


@pytest.mark.parametrize(("kw", "match"), [
    ({"separation_margin": -0.5}, rf"^{K}separation_margin must be a finite number in \[0, 1\), got -0\.5$"),
    ({"separation_margin": 1.0}, rf"^{K}separation_margin must be a finite number in \[0, 1\), got 1\.0$"),
    ({"separation_margin": NAN}, rf"^{K}separation_margin must be a finite number in \[0, 1\), got nan$"),
    ({"sigma_min": -1e-6}, rf"^{K}sigma_min must be a finite number >= 0, got -1e-06$"),
    ({"sigma_min": NAN}, rf"^{K}sigma_min must be a finite number >= 0, got nan$"),
    ({"sigma_min": INF}, rf"^{K}sigma_min must be a finite number >= 0, got inf$"),
    ({"workspace_min": [0.0, 0.0]}, rf"^{K}workspace_min must be a list of 3 finite numbers \[m\], got 2 elements: \[0\.0, 0\.0\]$"),
    ({"workspace_max": [1.0, 1.0, 1.0, 1.0]}, rf"^{K}workspace_max must be a list of 3 finite numbers \[m\], got 4 elements"),
    ({"workspace_max": 1.0}, rf"^{K}workspace_max must be a list of 3 finite numbers \[m\], got 1\.0$"),
    ({"workspace_min": [0.0, NAN, 0.0]}, rf"^{K}workspace_min\[1\] must be a finite number \[m\], got nan$"),
    ({"workspace_max": [1.0, 1.0, INF]}, rf"^{K}workspace_max\[2\] must be a finite number \[m\], got inf$"),
    ({"workspace_min": [-1.0, 1.0, -1.0]}, rf"^{K}workspace_min\[1\] must be < {K}workspace_max\[1\] = 1\.0, got 1\.0$"),
    ({"workspace_min": [-1.0, -1.0, 2.0]}, rf"^{K}workspace_min\[2\] must be < {K}workspace_max\[2\] = 1\.0, got 2\.0$"),
])
def test_bad_box_margin_and_threshold_are_refused(kw: dict[str, Any], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        Supervisor(safety_cfg(**kw), L_ROD, 2, None)


@pytest.mark.parametrize(("length", "arms", "base", "match"), [
    (0.0, 2, None, r"^object\.length must be a finite number > 0 \[m\], got 0\.0$"),
    (NAN, 2, None, r"^object\.length must be a finite number > 0 \[m\], got nan$"),
    (-0.5, 2, None, r"^object\.length must be a finite number > 0 \[m\], got -0\.5$"),
    (INF, 2, None, r"^object\.length must be a finite number > 0 \[m\], got inf$"),
    (0.5, 3, None, r"^arms must be 1 or 2, got 3$"),
    (0.5, 1, None, r"^task\.base_pose must be given with one arm \(the clamped end\), got None$"),
    (0.5, 1, Pose(np.array([0.0, NAN, 0.0]), np.eye(3)), r"^task\.base_pose must be a finite pose .*got a non-finite one: p \[0\.0, nan, 0\.0\]$"),
    (0.5, 1, Pose(np.zeros(3), np.full((3, 3), INF)), r"^task\.base_pose must be a finite pose .*got a non-finite one: R \[\[inf"),
])
def test_bad_length_arms_or_base_are_refused(length: float, arms: int, base: Pose | None, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        Supervisor(safety_cfg(), length, arms, base)


def test_valid_edges_are_accepted() -> None:
    """Margin 0 and a 0 stability threshold are valid (the stop then never fires on sigma)."""
    sup = Supervisor(safety_cfg(separation_margin=0.0, sigma_min=0.0), L_ROD, 1, Pose(np.zeros(3), np.eye(3)))
    assert sup.max_separation == L_ROD
    assert sup.stop_check(0.0, 0.0, [Pose(np.array([0.3, 0, 0]), np.eye(3))]) == ""
    # the real dataclass works the same as the plain object
    assert Supervisor(SafetyConfig(), L_ROD, 2, None).max_speed == SafetyConfig().max_speed_m_s
