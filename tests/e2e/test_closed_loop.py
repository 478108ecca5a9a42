"""Closed loop end to end: the simulator drives the plant through a real `koopline serve`
process (shipped reference bundle), over HTTP and gRPC, on a shortened test trial."""

from __future__ import annotations

import json
import secrets
import subprocess
import sys
from pathlib import Path

import pytest
from koopline.model_store.registry import SHIPPED_ROOT
from koopline.simulator.closed_loop import (
    ClosedLoopConfig,
    NoSupervisor,
    ServiceSupervisor,
    calibrated_test_trials,
    run_comparison,
)
from koopline.simulator.closed_loop_report import write_report
from koopline.simulator.params import R2RParams

from koopline.demo import _bundles, running_service

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
STORE = SHIPPED_ROOT


def test_sdk_feedforward_removes_most_of_the_deviation_over_http_and_grpc(tmp_path: Path):
    p = R2RParams()
    scenarios = calibrated_test_trials(p, str(ROOT / "data" / "r2r" / "test"))
    version = _bundles(STORE, shipped=True)["sdk"]
    token = "e2e-" + secrets.token_hex(16)
    with running_service("sdk", version, STORE, tmp_path, token) as svc:
        sups = [NoSupervisor(), ServiceSupervisor.connect("sdk", url=svc.url, token=token),
                ServiceSupervisor.connect("sdk-grpc", grpc=svc.grpc, token=token)]
        try:
            # trial 1: Γ1 step at 40 s; by 110 s the uncontrolled deviation is ≈ 50 µm
            outcomes = run_comparison(p, scenarios, sups, trials=[0], duration_s=110.0,
                                      config=ClosedLoopConfig(), progress=False)
        finally:
            for sup in sups:
                sup.close()
    by = {o.controller: o.summary() for o in outcomes}
    assert by["none"]["max_dev_um"] > 30.0
    for name in ("sdk", "sdk-grpc"):
        assert by[name]["max_dev_um"] < 0.35 * by["none"]["max_dev_um"], by
        assert by[name]["rms_dev_um"] < 0.2 * by["none"]["rms_dev_um"], by
    for s in sups[1:]:
        assert s.stats.errors == 0, s.stats.error_samples
        assert s.stats.posts > 150
        assert s.stats.skipped < 40  # only products that entered before the run
    # HTTP and gRPC reach the same service and the same answers: the same plant outcome
    assert by["sdk"]["max_dev_um"] == pytest.approx(by["sdk-grpc"]["max_dev_um"], abs=1.0)

    payload = write_report(outcomes, {s.name: s for s in sups}, {"test": True}, tmp_path)
    for png in ("closed_loop_deviation.png", "closed_loop_actuators.png"):
        f = tmp_path / png
        assert f.is_file() and f.stat().st_size > 20_000, png
    data = json.loads((tmp_path / "closed_loop.json").read_text())
    assert {t["controller"] for t in data["trials"]} == {"none", "sdk", "sdk-grpc"}
    assert "| 1 | sdk |" in payload["markdown"]


def test_posting_cadence_does_not_change_the_outcome(tmp_path: Path):
    """A client posting each sample as its product passes (as the OPC UA gateway does) gets
    the outcome of the 10 s cycle.  It did not while the service commanded the chambers
    (τ_c = 30 s) as if a product met the commanded temperature: each command was planned
    against the chamber's lagging reading, so the chamber set point integrated the commands
    and the product paid the difference; the fresher the reading, the less damped (trial 3:
    max 11.9 µm and RMS 3.8 µm posting every 0.1 s, against 10.6 and 3.0 µm at 10 s; now
    7.2 / 2.2 against 7.1 / 2.1)."""
    from koopline.simulator.closed_loop import TEST_SEED, http_poster, run_trial
    from koopline.simulator.scenarios import Scenario, SetpointChange, disturbance_shapes
    from koopline.simulator.steady_state import nominal_operating_point

    p = R2RParams()
    name, desc, shape = disturbance_shapes()[2]
    amplitude = 36.80  # K: the calibrated trial 3 (180 µm uncontrolled), without recalibrating
    scenario = Scenario(name, 300.0, nominal_operating_point(p), tuple(
        SetpointChange("Gamma1_dist", t, v * amplitude, r) for t, v, r in shape), desc)
    version = _bundles(STORE, shipped=True)["sdk"]
    token = "e2e-" + secrets.token_hex(16)
    answers: list[dict] = []
    out, rec = {}, {}
    # a generous solve budget: this is about planning, not latency (a deadline fallback on a
    # loaded host would be another product's outcome)
    with running_service("sdk", version, STORE, tmp_path, token, latency_budget_ms=2000) as svc:
        post, close = http_poster(svc.url, token, timeout_s=30.0)

        def recording(stage: int, body: dict) -> dict:
            ans = post(stage, body)
            answers.append(ans)
            return ans

        try:
            for cycle in (10.0, 0.1):
                sup = ServiceSupervisor("sdk", recording)
                o = run_trial(p, scenario, sup, seed=TEST_SEED, trial=2,
                              config=ClosedLoopConfig(cycle_s=cycle, step_s=min(0.1, cycle)))
                assert sup.stats.errors == 0 and sup.stats.fallbacks == 0, sup.stats
                out[cycle], rec[cycle] = o.summary(), o.recording
        finally:
            close()
    slow, fast = out[10.0], out[0.1]
    assert slow["max_dev_um"] < 10.0, out  # 180 µm uncontrolled
    assert abs(fast["max_dev_um"] - slow["max_dev_um"]) <= 1.0, out
    assert fast["rms_dev_um"] <= 1.1 * slow["rms_dev_um"], out
    # the chambers are left at their recipe: the tension set points do the work
    assert answers and all(set(c) <= {"t2_sp", "t3_sp"} for a in answers
                           for c in a["commands"].values())
    for r in rec.values():
        for ch in ("Gamma2_sp", "Gamma3_sp"):
            assert r.values[ch].min() == r.values[ch].max() == 50.0


def test_closed_loop_cli_rejects_bad_arguments():
    r = subprocess.run([sys.executable, "-m", "koopline", "sim", "closed-loop",
                        "--controllers", "service"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2
    assert "needs --service URL or --grpc" in r.stderr
    r = subprocess.run([sys.executable, "-m", "koopline", "sim", "closed-loop",
                        "--cycle", "-1"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "--cycle" in r.stderr
    r = subprocess.run([sys.executable, "-m", "koopline", "demo", "--trials", "7"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "numbered 1..3" in r.stderr
