"""The PLC side end to end, real processes only: `koopline sim plc` (the plant behind OPC UA),
`koopline gateway` and `koopline serve` on the shipped SDK bundle."""

from __future__ import annotations

import json
import time

import pytest
from gatewaykit import QUICK, ROOT, opcua_read
from koopline.bench.opcua_loop import GatewayProcess, PlcProcess
from koopline.simulator.closed_loop import TEST_SEED, NoSupervisor, run_trial
from koopline.simulator.params import R2RParams
from koopline.simulator.scenarios import Scenario

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def _wait(cond, timeout: float, what: str, every: float = 0.3):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = cond()
        if v:
            return v
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def test_short_trial_through_plc_gateway_and_service(tmp_path, service, secrets_, scenario_file):
    """One trial segment (60 s of plant time at 2x real time): the SDK loop through OPC UA
    removes most of the Γ1 step's deviation, no post fails, no write is late or for the
    wrong product, only the tension set points are commanded (the R2R line config: the
    chambers lag), and shutdown returns the set points to the recipe.  Product by product it
    is the in-process HTTP loop at the gateway's cadence (a post per sample as it is taken,
    the later stages' readings of that step, each set point in force from the first step
    within `lead_s` of its product): the plant is deterministic in plant time, so the
    OPC UA path's timing must change nothing (unless the service fell back: a solve that
    missed its deadline on a busy host)."""
    from koopline.bench.opcua_loop import _service_counters, same_cadence_in_process
    from servicekit import API_TOKEN

    duration = 60.0
    scenario, p = Scenario.from_dict(QUICK), R2RParams()
    none = run_trial(p, scenario, NoSupervisor(), seed=TEST_SEED, trial=0,
                     duration_s=duration).summary()
    before = _service_counters(service.url)["koopline_fallbacks_total"]
    plc = PlcProcess(tmp_path, trial=1, secrets_=secrets_, speed=2.0, scenarios=scenario_file,
                     duration_s=duration, record=tmp_path / "plc.json", exit_at_end=False)
    gw = None
    sp = ["Stage2.Setpoints.ProductId", "Stage3.Setpoints.ProductId", "Stage2.Setpoints.t2_sp",
          "Stage2.Recipe.t2_sp", "Stage3.Setpoints.Gamma3", "Stage3.Recipe.Gamma3"]
    try:
        plc.wait_listening()
        gw = GatewayProcess(tmp_path, opcua=plc.url, service_url=service.url, secrets_=secrets_)
        _wait(lambda: gw.health()[1].get("line_time_s", 0) >= duration - 1e-6, 300,
              "the end of the trial", every=1.0)
        time.sleep(1.0)
        m = gw.metrics()
        # the chambers were never commanded: their set points still hold the recipe
        g2, rg2, g3_, rg3 = opcua_read(plc.url, secrets_, [
            "Stage2.Setpoints.Gamma2", "Stage2.Recipe.Gamma2", "Stage3.Setpoints.Gamma3",
            "Stage3.Recipe.Gamma3"], tmp_path / "c0")
        assert (g2, g3_) == (rg2, rg3)
        assert gw.stop() == 0, gw.logs()[-2000:]
        # graceful shutdown: every set point back to the recipe
        tag2, tag3, t2, r2, g3, r3 = opcua_read(plc.url, secrets_, sp, tmp_path / "c")
        assert tag2 == tag3 == "" and t2 == r2 and g3 == r3
    finally:
        if gw is not None:
            gw.stop()
        plc.stop()
    fallbacks = _service_counters(service.url)["koopline_fallbacks_total"] - before
    rep = plc.report()
    s = rep["summary"]
    same = same_cadence_in_process(1, QUICK, url=service.url, token=API_TOKEN,
                                   record=tmp_path / "plc.json", duration_s=duration)
    assert none["max_dev_um"] > 25.0, none
    assert s["products"] == none["products"] == same["products_compared"] and s["products"] > 25
    assert s["max_dev_um"] < 0.5 * none["max_dev_um"], (s, none)
    print(f"OPC UA loop {s['max_dev_um']:.2f} um, in process {same['max_dev_um']:.2f} um; "
          f"service fallbacks {fallbacks:.0f} (in process {same['fallbacks']:.0f})")
    if fallbacks == same["fallbacks"] == 0:
        assert same["max_product_gap_um"] < 0.01, same
    else:  # a held answer moves its product, and the plant from there on
        assert abs(s["rms_dev_um"] - same["rms_dev_um"]) < 0.2 * s["rms_dev_um"], same
    assert m["koopline_gateway_failed_posts_total"] == 0, gw.logs()[-3000:]
    assert m["koopline_gateway_posts_total{outcome=ok,stage=1}"] >= s["products"]
    assert rep["late_writes"] == 0 and rep["wrong_writes"] == 0, rep
    assert rep["writes"] > s["products"]  # commands for stages 2 and 3
    assert m["koopline_gateway_readback_mismatch_total"] == 0
    logs = [json.loads(line) for line in gw.logs().splitlines() if line.startswith("{")]
    assert any("returned to the recipe (shutdown)" in r["msg"] for r in logs)


def test_service_killed_mid_trial_gateway_holds_then_recipe_then_recovers(
        tmp_path, secrets_, scenario_file):
    from servicekit import ServeProcess

    hold = 6.0
    service = ServeProcess(ROOT / "model_store" / "bundles", ROOT / ".cache" / "solvers",
                           tmp_path / "serve1", KOOPLINE_ACCESS_LOG="false")
    plc = PlcProcess(tmp_path, trial=1, secrets_=secrets_, speed=1.0, scenarios=scenario_file,
                     duration_s=400.0, exit_at_end=False, record=tmp_path / "plc.json")
    gw = svc2 = None
    sp = ["Stage2.Setpoints.ProductId", "Stage2.Setpoints.t2_sp", "Stage2.Recipe.t2_sp"]
    try:
        service.wait_ready(timeout=300)
        plc.wait_listening()
        gw = GatewayProcess(tmp_path, opcua=plc.url, service_url=service.url,
                            secrets_=secrets_, hold_s=hold)
        _wait(lambda: gw.metric("koopline_gateway_setpoint_writes_total{kind=command}") >= 10,
              180, "command writes")
        service.proc.kill()  # SIGKILL: mid-trial, no drain
        service.proc.wait(10)
        # the gateway holds (writes only what it was answered), then returns to the recipe
        _wait(lambda: gw.metric("koopline_gateway_setpoint_writes_total{kind=recipe}") >= 1,
              90, "the return to the recipe")
        tag, value, recipe = opcua_read(plc.url, secrets_, sp, tmp_path / "c")
        assert tag == "" and value == recipe
        logs = [json.loads(x) for x in gw.logs().splitlines() if x.startswith("{")]
        held = [r for r in logs if "back to the recipe" in r["msg"]]
        assert held and all(float(r["msg"].split(" for ")[1].split(" s")[0]) >= hold
                            for r in held)
        m = gw.metrics()
        assert m["koopline_gateway_posts_total{outcome=unavailable,stage=1}"] > 0
        assert gw.health()[0] == 200  # the PLC session is fine: the gateway stays healthy
        # the service comes back on the same ports
        svc2 = ServeProcess(ROOT / "model_store" / "bundles", ROOT / ".cache" / "solvers",
                            tmp_path / "serve2", KOOPLINE_HTTP_PORT=str(service.http_port),
                            KOOPLINE_GRPC_PORT=str(service.grpc_port),
                            KOOPLINE_ACCESS_LOG="false")
        svc2.url = service.url
        svc2.wait_ready(timeout=300)
        before = gw.metrics()["koopline_gateway_setpoint_writes_total{kind=command}"]
        _wait(lambda: gw.metric("koopline_gateway_setpoint_writes_total{kind=command}")
              >= before + 5, 120, "command writes after the service returned")
        assert opcua_read(plc.url, secrets_, sp[:1], tmp_path / "c")[0].startswith("t0000-p")
    finally:
        if gw is not None:
            gw.stop()
        plc.stop()
        service.stop()
        if svc2 is not None:
            svc2.stop()
    # nothing stale was ever written for another product (plant-side audit)
    rep = plc.report()
    assert rep["late_writes"] == 0 and rep["wrong_writes"] == 0, rep
    assert rep["recipe_writes"] >= 2


@pytest.fixture(scope="module")
def running_plc(tmp_path_factory, secrets_, scenario_file):
    """A PLC that runs the quick scenario in real time, for the start-up checks."""
    d = tmp_path_factory.mktemp("plc")
    plc = PlcProcess(d, trial=1, secrets_=secrets_, speed=1.0, scenarios=scenario_file,
                     start_when_subscribed=False, exit_at_end=False)
    try:
        plc.wait_listening()
        yield plc
    finally:
        plc.stop()


@pytest.mark.parametrize("old,new,message", [
    ('u2 = "s=Stage2.Inputs.u2"', 'u2 = "s=Stage2.Inputs.u9"',
     "stages.2.measurements.u2: node ns=2;s=Stage2.Inputs.u9 does not exist on the PLC"),
    ('t3_sp = { node = "s=Stage3.Setpoints.t3_sp"', 't3_sp = { node = "s=Stage3"',
     "stages.3.setpoints.t3_sp.node: node ns=2;s=Stage3 is a Object, expected a Variable"),
    ('u2 = "s=Stage2.Inputs.u2"', 'u7 = "s=Stage2.Inputs.u2"',
     "stages.2.measurements.u7: stage 2 has no input 'u7'"),
    ('namespace = "urn:koopline:sim-plc"', 'namespace = "urn:elsewhere"',
     "plc.clock: namespace 'urn:elsewhere' is not on the PLC"),
])
def test_a_wrong_tag_map_is_a_clear_start_up_error(tmp_path, service, secrets_, running_plc,
                                                   old, new, message):
    from koopline.bench.opcua_loop import TAG_MAP

    text = TAG_MAP.read_text()
    assert old in text
    bad = tmp_path / "tags.toml"
    bad.write_text(text.replace(old, new, 1))
    gw = GatewayProcess(tmp_path, opcua=running_plc.url, service_url=service.url,
                        secrets_=secrets_, tag_map=bad)
    try:
        rc = gw.wait(timeout=120)
    finally:
        gw.stop()
    assert rc == 2, gw.logs()[-2000:]
    assert message in gw.logs(), gw.logs()[-2000:]


def test_the_secured_plc_refuses_unauthenticated_clients(tmp_path, secrets_, running_plc):
    from asyncua.ua.uaerrors import BadIdentityTokenRejected, BadUserAccessDenied

    ok = opcua_read(running_plc.url, secrets_, ["Line.TimeScale"], tmp_path / "c")
    assert ok == [1.0]
    # no encryption: the PLC offers no such endpoint
    with pytest.raises(Exception, match="No matching endpoints"):
        opcua_read(running_plc.url, secrets_, ["Line.TimeScale"], tmp_path / "c",
                   secure=False, user=None)
    refused = (BadIdentityTokenRejected, BadUserAccessDenied, ConnectionError, TimeoutError,
               OSError)
    # encrypted, but anonymous
    with pytest.raises(Exception) as e:
        opcua_read(running_plc.url, secrets_, ["Line.TimeScale"], tmp_path / "c", user=None)
    assert isinstance(e.value, refused) or "Bad" in type(e.value).__name__, repr(e.value)
    # encrypted, wrong password
    with pytest.raises(Exception) as e:
        opcua_read(running_plc.url, secrets_, ["Line.TimeScale"], tmp_path / "c",
                   password="not-the-password")
    assert isinstance(e.value, refused) or "Bad" in type(e.value).__name__, repr(e.value)


def test_plc_restart_gateway_reconnects_and_resubscribes(tmp_path, service, secrets_,
                                                         scenario_file):
    from koopline.bench.opcua_loop import free_port

    port = free_port()
    plc = PlcProcess(tmp_path, trial=1, secrets_=secrets_, speed=1.0, scenarios=scenario_file,
                     port=port, exit_at_end=False, record=tmp_path / "a.json", name="plc-a")
    gw = plc2 = None
    ok = "koopline_gateway_posts_total{outcome=ok,stage=1}"
    try:
        plc.wait_listening()
        gw = GatewayProcess(tmp_path, opcua=plc.url, service_url=service.url, secrets_=secrets_)
        _wait(lambda: gw.metric(ok) >= 5, 180, "stage-1 posts")
        epoch1 = gw.health()[1]["epoch"]
        assert plc.stop() == 0
        _wait(lambda: gw.health()[0] == 503, 30, "the gateway to notice the PLC is gone")
        plc2 = PlcProcess(tmp_path, trial=1, secrets_=secrets_, speed=1.0,
                          scenarios=scenario_file, port=port, exit_at_end=False,
                          record=tmp_path / "b.json", name="plc-b")
        plc2.wait_listening()
        _wait(lambda: gw.health()[0] == 200, 120, "the gateway to reconnect")
        code, h = gw.health()
        assert h["epoch"] != epoch1  # a restarted PLC: a new epoch for its product ids
        before = gw.metrics()[ok]
        writes = "koopline_gateway_setpoint_writes_total{kind=command}"
        written = gw.metric(writes)
        _wait(lambda: gw.metric(ok) >= before + 5, 120, "posts after the restart")
        _wait(lambda: gw.metric(writes) > written, 120, "set points written after the restart")
        m = gw.metrics()
        assert m["koopline_gateway_reconnects_total"] >= 1
        # the restarted PLC reuses product ids: new epoch, new keys, so nothing is refused
        assert m["koopline_gateway_failed_posts_total"] == 0, gw.logs()[-3000:]
    finally:
        if gw is not None:
            gw.stop()
        plc.stop()
        if plc2 is not None:
            plc2.stop()
    rep = plc2.report()
    assert rep["writes"] > 0 and rep["late_writes"] == 0 and rep["wrong_writes"] == 0, rep
