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
