"""The training campaign and the calibrated Γ1-disturbance test trials."""

from __future__ import annotations

import numpy as np
import pytest
from koopline.simulator.campaign import (
    disturbance_test_trials,
    max_pitch_deviation_um,
    product_rows,
    run_scenarios,
)
from koopline.simulator.scenarios import CampaignRanges, training_campaign
from koopline.simulator.steady_state import nominal_operating_point


def test_training_campaign_is_reproducible_and_within_ranges(params):
    a = training_campaign(params, trials=40, duration_s=100.0, seed=0)
    b = training_campaign(params, trials=40, duration_s=100.0, seed=0)
    c = training_campaign(params, trials=40, duration_s=100.0, seed=1)
    assert a == b and a != c
    r = CampaignRanges()
    lim = {"line_speed": r.line_speed, "t1_sp": r.tension1, "t2_sp": r.tension23,
           "t3_sp": r.tension23, "Gamma1_sp": r.chamber1, "Gamma2_sp": r.chamber23,
           "Gamma3_sp": r.chamber23}
    channels = set()
    starts_nominal = 0
    for s in a:
        starts_nominal += s.initial == nominal_operating_point(params)
        assert r.changes[0] <= len(s.changes) <= r.changes[1]
        for ch in s.changes:
            lo, hi = lim[ch.channel]
            assert lo <= ch.value <= hi and 0 <= ch.at_s <= s.duration_s
            channels.add(ch.channel)
    assert channels == set(lim)  # every set point is exercised
    assert 5 < starts_nominal < 35
    with pytest.raises(ValueError, match="trials must be >= 1"):
        training_campaign(params, trials=0)


@pytest.mark.slow
def test_uncontrolled_test_trials_reach_60_120_180_um(params):
    scenarios, cal = disturbance_test_trials(params, workers=1)
    # calibrated with the physics: the amplitudes follow from the steady-state gain and
    # one noise-free run, not from constants
    # steady gain α·l0·(Δθ1 − Δθ3) per K of Γ1: the web lag passes 5/6 of it to θ1 and
    # (1/6)²·5/6 to θ3 at v/L = 0.1 1/s, τ_w = 2 s
    f = (1 / params.tau_web) / (0.1 + 1 / params.tau_web)
    want = params.alpha * params.pitch0 * 1e6 * (f - f * (1 - f) ** 2)
    assert cal.steady_gain_um_per_k == pytest.approx(want, rel=2e-3)
    assert [round(a / cal.amplitude_k[0], 1) for a in cal.amplitude_k] == [1.0, 2.0, 3.0]
    res = run_scenarios(params, scenarios, seed=1, workers=1)  # with all the noise
    devs = [max_pitch_deviation_um(product_rows(r)) for r in res]
    for d, target in zip(devs, (60.0, 120.0, 180.0), strict=True):
        assert abs(d - target) <= 0.1 * target, f"uncontrolled {d:.1f} um, want {target}"
    for r in res:
        rows = product_rows(r)
        assert r.scenario.duration_s == 300.0
        assert np.ptp(rows["t2_sp"]) < 1e-9 and np.ptp(rows["Gamma2"]) < 2.0  # uncontrolled
