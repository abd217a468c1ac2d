"""The response trust (controller.trust, dloctl.loop.progress.ResponseTrust): τ on eq. (2)'s step,
set by the windowed cosine of predicted against measured control-point motion.

Reference values: τ's recursion is stated in TrustConfig (factors per cycle), so the sequences below
are computed from it by hand; the first cycle's step of a trial is the same estimate's step with and
without the trust, so its ratio must be τ's start value exactly."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from dloctl.config import ControllerConfig, TrustConfig, validate_controller
from dloctl.errors import ConfigError
from dloctl.loop.progress import ResponseTrust


def _trust(**kw: float) -> ResponseTrust:
    c = TrustConfig(enabled=True, **kw)  # type: ignore[arg-type]
    return ResponseTrust(c.start, c.floor, c.low, c.high, c.shrink, c.grow, c.creep)


def test_tau_grows_on_confirmed_motion_shrinks_on_opposed_motion_and_creeps_without_a_cosine() -> None:
    t = _trust()
    assert t.value == 0.3
    assert t.observe(0.95) == pytest.approx(0.33)  # above high: x 1.1
    assert t.observe(0.6) == pytest.approx(0.33)  # between low and high: unchanged
    assert t.observe(math.nan) == pytest.approx(0.3333)  # no cosine: x 1.01
    for _ in range(40):
        t.observe(0.99)
    assert t.value == 1.0  # never above 1
    for _ in range(100):
        t.observe(-0.9)  # the object moves against the prediction
    assert t.value == 0.05  # the floor
    n = 0
    while t.value < 1.0:  # with nothing to tell, it creeps back to 1 (a probing step grows until it is seen)
        t.observe(math.nan)
        n += 1
    assert n == math.ceil(math.log(1 / 0.05) / math.log(1.01))
    t.reset()
    assert t.value == 0.3


def test_inconsistent_trust_settings_are_one_line_naming_the_key() -> None:
    with pytest.raises(ConfigError, match=r"^controller\.trust\.low must be <= controller\.trust\.high \(0\.5\), got 0\.9$"):
        validate_controller(ControllerConfig(trust=TrustConfig(enabled=True, low=0.9, high=0.5)))
    with pytest.raises(ConfigError, match=r"^controller\.trust\.floor must be <= controller\.trust\.start"):
        validate_controller(ControllerConfig(trust=TrustConfig(enabled=True, floor=0.5, start=0.2)))


def test_a_trial_with_the_trust_scales_its_first_step_by_start_and_records_tau(tmp_path) -> None:
    from loop_helpers import run_trial

    rows = {}
    for name, extra in (("off", ()), ("on", ("controller.trust.enabled=true",))):
        run_trial(tmp_path / name, "object=steel_cable", "seed=0", "task.max_iterations=60", *extra)
        rows[name] = [json.loads(ln) for ln in (tmp_path / name / "trace.jsonl").read_text().splitlines() if ln.strip()]
    off, on = rows["off"], rows["on"]
    assert all(r["trust"] is None for r in off)
    assert on[0]["gamma_hat"] == off[0]["gamma_hat"]  # the same estimate at cycle 0
    step_off = np.subtract(off[0]["gamma_next"], off[0]["gamma_hat"])
    step_on = np.subtract(on[0]["gamma_next"], on[0]["gamma_hat"])
    assert np.linalg.norm(step_off) > 0
    lin = np.r_[0:3, 6:12]  # p0, n0, m0 add; θ0 composes as a rotation (its vector's difference is not linear)
    assert np.allclose(step_on[lin], 0.3 * step_off[lin], rtol=1e-9, atol=1e-15)
    assert np.allclose(step_on[3:6], 0.3 * step_off[3:6], rtol=1e-2)
    taus = [r["trust"] for r in on if r["trust"] is not None]
    assert taus[0] == 0.3 and all(0.05 <= x <= 1.0 for x in taus)
    assert max(taus) > 0.3  # the steel cable's response confirms the model: τ grows
