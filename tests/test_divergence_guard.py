"""The divergence guard's decisions (dloctl.loop.progress.DivergenceGuard) on synthetic error curves, and
its wiring into the loop (a diverging simulated trial ends safety_stop with the errors in its reason)."""

from __future__ import annotations

import math

import pytest

from dloctl.loop.progress import DivergenceGuard


def guard(**kw: float) -> DivergenceGuard:
    args = {"margin_mm": 3.0, "margin_ratio": 0.1, "cosine_below": -0.2, "cosine_cycles": 5, "recover_s": 1.0,
            "slow_factor": 0.5, "hold_s": 0.5}
    args.update(kw)
    return DivergenceGuard(**args)  # type: ignore[arg-type]


def feed(g: DivergenceGuard, curve: list[float], dt: float = 0.01, cosine: float = math.nan) -> list[tuple[int, str]]:
    """The guard's answers along ``curve`` (one per ``dt``), up to its first STOP (the loop ends there)."""
    out = []
    for i, m in enumerate(curve):
        if r := g.observe(m, i * dt, cosine):
            out.append((i, r))
            if r == DivergenceGuard.STOP:
                break
    return out


def test_a_converging_curve_with_small_bumps_is_left_alone() -> None:
    g = guard()
    curve = [100 - i * 0.1 for i in range(900)] + [10.0 + 1.2 * math.sin(i / 5) for i in range(200)]  # 2.4 mm peak to peak, as measured
    assert feed(g, curve) == [] and g.level == 0 and g.gain_factor == 1.0


def test_the_line_is_best_plus_margin_plus_ratio_of_best() -> None:
    g = guard()
    g.observe(20.0, 0.0, math.nan)
    assert g.line_mm() == pytest.approx(20.0 + 3.0 + 2.0)
    assert g.observe(24.9, 0.01, math.nan) == ""
    assert g.observe(25.1, 0.02, math.nan) == DivergenceGuard.SLOW and g.gain_factor == 0.5


def test_a_runaway_escalates_slow_hold_stop_and_ends_within_three_margins() -> None:
    g = guard()
    curve = [10.0] * 10 + [10.0 + 0.5 * i for i in range(1, 200)]
    events = feed(g, curve)
    assert [r for _, r in events] == [DivergenceGuard.SLOW, DivergenceGuard.HOLD, DivergenceGuard.STOP]
    stop_at = events[-1][0]
    assert curve[stop_at] <= g.line_mm() + 2 * g.margin_mm + 3 * 0.5  # a sample of overshoot per level
    assert g.events == 3


def test_no_improvement_escalates_after_recover_s_and_improvement_gives_time() -> None:
    g = guard(recover_s=1.0)
    feed(g, [10.0] * 5)
    assert g.observe(16.0, 0.05, math.nan) == DivergenceGuard.SLOW  # line: 10 + 3 + 1 = 14 mm
    # not better, not 3 mm worse: nothing for recover_s, then the next level
    assert all(g.observe(16.0 + i * 0.02, 0.05 + i * 0.01, math.nan) == "" for i in range(1, 100))
    assert g.observe(18.0, 1.2, math.nan) == DivergenceGuard.HOLD and g.ref_mm == 18.0
    # falling by more than max(1 mm, 10 % of the excess over the best) restarts the level's clock
    assert g.observe(16.9, 1.3, math.nan) == "" and g.ref_mm == 16.9 and g.ref_t == 1.3
    assert g.observe(16.5, 2.2, math.nan) == ""  # within recover_s of the improvement
    assert g.observe(13.5, 2.3, math.nan) == "recovered" and g.level == 0 and g.gain_factor == 1.0


def test_opposed_motion_counts_only_when_the_error_is_not_at_its_best() -> None:
    g = guard(cosine_cycles=5)
    g.observe(10.0, 0.0, math.nan)
    assert feed(g, [10.0] * 20, cosine=-0.9) == []  # opposed but at its best: noise, not divergence
    g2 = guard(cosine_cycles=5)
    g2.observe(10.0, 0.0, math.nan)
    events = feed(g2, [11.5] * 20, cosine=-0.9)
    assert events and events[0] == (4, DivergenceGuard.SLOW)


@pytest.mark.slow
def test_a_diverging_trial_ends_safety_stop_with_the_errors(tmp_path) -> None:
    """Steel cable whose far 60 % is 3x stiffer than the model (issue 13's case), seed 104: without the
    guard the error runs from 74 mm to 249 mm before a snap-through (measured, eq. (2) on the model's map:
    controller.response off — with it this trial does not diverge, 12.2 mm at 5 s, its best); with the
    guard the trial stops."""
    from test_tui_support import build_trial

    trial = build_trial(tmp_path, "object=steel_cable", "seed=104", "+robot.params.profile_breaks=[0,0.4,1]",
                        "+robot.params.profile_factors=[1.0,3.0]", "controller.divergence.enabled=true", "task.timeout_s=5",
                        "controller.response.enabled=false")
    summary = trial.run()
    assert summary.status == "safety_stop" and summary.reason.startswith("diverging: mean error"), summary
    import json

    rows = [json.loads(line) for line in (tmp_path / "trace.jsonl").read_text().splitlines()]
    events = [r["event"] for r in rows if "divergence guard" in r["event"]]
    assert any("(slow)" in e for e in events) and any("(hold)" in e for e in events)
    assert max(r["mean_error_mm"] for r in rows) < 120.0  # stopped long before the 249 mm it reaches unguarded
    held = [r for r in rows if r["hold_reason"].startswith("divergence guard")]
    assert held and all(r["commands"] == [[0.0] * 6] * 2 for r in held)
