"""The drift monitor on the R2R plant variants, through a real `koopline serve` process with
the shipped SDK bundle: `drifting` on every plant the model never saw (and still so while the
correction holds the deviation), `ok` on the plant it was trained on."""

from __future__ import annotations

import httpx
import pytest
from koopline.simulator.closed_loop import ServiceSupervisor, http_poster, run_trial
from koopline.simulator.params import R2RParams
from koopline.simulator.scenarios import Scenario, SetpointChange
from koopline.simulator.steady_state import nominal_operating_point, nominal_stage_values
from koopline.simulator.variants import PLANT_VARIANTS
from servicekit import ADMIN, API_TOKEN, AUTH, ROOT

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


@pytest.fixture(scope="module")
def r2r_service(tmp_path_factory):
    from servicekit import ServeProcess

    tmp = tmp_path_factory.mktemp("drift")
    svc = ServeProcess(ROOT / "model_store" / "bundles", ROOT / ".cache" / "solvers",
                       tmp / "logs", KOOPLINE_LINE_DIR=str(tmp / "lines"),
                       KOOPLINE_LATENCY_BUDGET_MS="50")
    try:
        svc.wait_ready(timeout=600)  # compiles the shipped bundle's solver if not cached
        yield svc
    finally:
        svc.stop()


def _run_line(svc, line: str, variant: str, changes=(), duration_s: float = 120.0) -> dict:
    """One trial of `variant` on `line` (its operating point the plant's recipe) through the
    service, the R2R line's nominal operating point and `changes`; GET /lines/{line} after."""
    p = R2RParams()
    xs, _ = nominal_stage_values(p)
    r = httpx.put(f"{svc.url}/lines/{line}/operating-point", headers=ADMIN, timeout=30,
                  json={"values": {n: v for x in xs for n, v in x.items()}})
    assert r.status_code == 200, r.text
    post, close = http_poster(svc.url, API_TOKEN, timeout_s=30.0)
    try:
        sup = ServiceSupervisor("sdk", post, line_id=line)
        run_trial(p, Scenario("trial", duration_s, nominal_operating_point(p), tuple(changes)),
                  sup, seed=1, trial=0, variant=PLANT_VARIANTS[variant])
    finally:
        close()
    assert sup.stats.errors == 0, sup.stats.error_samples
    return httpx.get(f"{svc.url}/lines/{line}", headers=AUTH, timeout=30).json()


@pytest.mark.parametrize("variant", list(PLANT_VARIANTS))
def test_drift_state_on_each_plant_variant(r2r_service, variant):
    rep = _run_line(r2r_service, f"drift-{variant}", variant)
    states = {(f["stage"], f["quality"]): f for f in rep["feedback"]}
    pitches = [states[(k, f"l{k}")] for k in (1, 2, 3)]
    assert all(f["samples"] >= 40 for f in pitches)
    if variant == "nominal":
        assert rep["drift"]["state"] == "ok", pitches
        return
    # drifting, or out_of_model where the raw residual exceeds what the correction may hold
    # (thermal expansion +30 %: the stage-I pitch reads ~70 um above the model, more than its
    # whole spread in the training data, the default bound)
    assert rep["drift"]["state"] in ("drifting", "out_of_model"), pitches
    drifting = [f for f in pitches if f["state"] == "drifting"]
    # the correction holds the corrected residual well below the raw one: the state stays
    for f in drifting:
        assert abs(f["corrected_residual"]) < 0.5 * abs(f["raw_residual"]), f
    for f in pitches:
        if f["state"] == "out_of_model":
            assert abs(f["raw_residual"]) > abs(f["correction"])


@pytest.mark.parametrize("variant", ["thin_web", "nominal"])
def test_the_gain_feedback_learns_how_the_plant_answers_the_commands(r2r_service, variant):
    """A Γ1 disturbance that comes and goes makes the tension commands vary: on a web 15 %
    thinner the plant stretches 1/0.85 − 1 ≈ 18 % more per newton than the model says, and
    the gain feedback finds about that (bounded, exposed in GET /lines and /metrics); on the
    trained-on plant it stays near 0."""
    line = f"gain-{variant}"
    rep = _run_line(r2r_service, line, variant, (SetpointChange("Gamma1_dist", 20.0, 25.0, 60.0),
                                                 SetpointChange("Gamma1_dist", 110.0, 0.0, 60.0)),
                    duration_s=200.0)
    gains = {f["quality"]: f["gain"] for f in rep["feedback"] if f["quality"] in ("l2", "l3")}
    if variant == "thin_web":
        assert all(0.08 < g < 0.3 for g in gains.values()), gains
    else:
        assert all(abs(g) < 0.05 for g in gains.values()), gains
    metrics = httpx.get(f"{r2r_service.url}/metrics", headers=AUTH, timeout=30).text
    assert f'koopline_feedback_gain{{line="{line}",quality="l2",stage="2"}}' in metrics
