"""Line config file, the operating point registry on disk and the source order (in process)."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from koopline.service.errors import ServiceError
from koopline.service.feedback import DriftConfig, FeedbackConfig, QualityFeedback
from koopline.service.lines import (
    LineConfig,
    LineConfigFile,
    OperatingPointRegistry,
    resolve_operating_point,
)
from servicekit import toy_schema

MEAN = {1: {"a1": 5.0, "b1": 50.0}, 2: {"u2": 5.0, "b2": 50.0}, 3: {"u3": 5.0, "b3": 50.0}}


def test_sources_in_order_registered_config_nominal_mean(tmp_path):
    doc = json.loads(toy_schema().model_dump_json())
    doc["format_version"] = 2
    doc["stages"][2]["inputs"][0]["nominal"] = 4.0  # u3
    from koopline.model_store.schema import StageSchema

    schema = StageSchema.model_validate(doc)
    reg = OperatingPointRegistry(tmp_path)
    rec = reg.register("l1", {"u2": 2.0}, changed_by="t")
    r = resolve_operating_point(schema, MEAN, rec, LineConfig(operating_point={"u2": 9.0, "b2": 40.0}))
    assert r.values[2] == {"u2": 2.0, "b2": 40.0} and r.values[3]["u3"] == 4.0
    assert r.sources[2] == {"u2": "registered", "b2": "line_config"}
    assert r.sources[3] == {"u3": "schema_nominal", "b3": "training_mean"}
    assert r.warnings == []  # only non-controllable inputs come from the mean
    r0 = resolve_operating_point(toy_schema(), MEAN, None, LineConfig())
    assert "['u2', 'u3']" in r0.warnings[0] and "training-data mean" in r0.warnings[0]


def test_registry_versions_are_files_created_once(tmp_path):
    reg = OperatingPointRegistry(tmp_path, refresh_s=0.0)
    assert reg.current("l1") is None
    a = reg.register("l1", {"u2": 2.0}, changed_by="anna", comment="first")
    b = reg.register("l1", {"u2": 3.0}, changed_by="ben", expected_version=1)
    assert (a.version, b.version) == (1, 2)
    files = sorted(p.name for p in (tmp_path / "l1" / "operating-point").iterdir())
    assert files == ["v000001.json", "v000002.json"]  # no temporary file left behind
    assert OperatingPointRegistry(tmp_path).current("l1").values == {"u2": 3.0}
    with pytest.raises(ServiceError, match="has operating point version 2, not 1"):
        reg.register("l1", {"u2": 4.0}, changed_by="x", expected_version=1)
    assert [e["version"] for e in reg.audit("l1")] == [1, 2]
    assert reg.audit("l1")[0]["changed_by"] == "anna"
    # racing writers never lose a version: each gets its own number
    out, errs = [], []

    def write(i):
        try:
            out.append(OperatingPointRegistry(tmp_path).register("l2", {"u2": float(i)},
                                                                  changed_by=f"w{i}").version)
        except ServiceError as e:  # noqa: PERF203
            errs.append(e)

    ts = [threading.Thread(target=write, args=(i,)) for i in range(8)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errs and sorted(out) == list(range(1, 9))


@pytest.mark.parametrize("text, error, checked", [
    ('{"lines": {"a": {"fallback": "panic"}}}', r"lines.a.fallback", False),
    ('{"lines": {"a": {"operating_point": {"zz": 1.0}}}}',
     r"lines.a.operating_point.zz: no such input", True),
    ('{"lines": {"a": {"operating_point": {"u2": 11.0}}}}',
     r"operating_point.u2: 11.0 u is outside the physical", True),
    ('{"lines": {"a": {"max_step": {"b2": 1.0}}}}', r"max_step.b2: not a controllable input", True),
    ('{"lines": {"a": {"lag_s": {"b2": 30.0}}}}', r"lag_s.b2: not a controllable input", True),
    ('{"lines": {"a": {"lag_s": {"u2": -1.0}}}}', r"lag_s.u2 must be a finite number", True),
])
def test_line_config_file_errors_name_the_problem(tmp_path, text, error, checked):
    p = tmp_path / "lines.json"
    p.write_text(text)
    with pytest.raises(ValueError, match=error):
        cfg = LineConfigFile.load(p)
        if checked:
            cfg.check(toy_schema())


def test_a_line_config_default_entry_applies_to_every_line(tmp_path):
    p = tmp_path / "lines.json"
    p.write_text('{"lines": {"*": {"fallback": "recipe"}}}')
    assert LineConfigFile.load(p).line("any").fallback == "recipe"


def _two_lever_model():
    """A stub served model: the toy line whose stages 2 and 3 also have a chamber g2 / g3
    (controllable, its actuator lagging), for LineControl in process."""
    from types import SimpleNamespace

    from koopline.model_store.schema import StageSchema

    doc = json.loads(toy_schema().model_dump_json())
    for k in (2, 3):
        doc["stages"][k - 1]["inputs"].append(
            {"name": f"g{k}", "unit": "degC", "physical_range": [0, 100], "controllable": True,
             "bounds": [20, 80], "max_delta": 20.0})
    schema = StageSchema.model_validate(doc)
    nominal = {k: {**MEAN[k], **({f"g{k}": 50.0} if k > 1 else {})} for k in MEAN}
    return SimpleNamespace(schema=schema, nominal=nominal, version="m1",
                           bundle=SimpleNamespace(manifest=SimpleNamespace(metrics={},
                                                                           normalisation=[])))


def test_a_lagging_actuator_is_planned_at_its_reading_and_not_commanded(tmp_path):
    from koopline.service.contracts import Command
    from koopline.service.line_control import LineControl
    from koopline.service.metrics import ServiceMetrics

    model = _two_lever_model()
    cfg = LineConfigFile.model_validate({"lines": {
        "slow": {"lag_s": {"g2": 30.0, "g3": 30.0}},  # 30 s chambers, 0.5 s lead: held
        "quick": {"lag_s": {"g2": 0.2}, "lead_s": 0.5}}})  # settles within the lead
    cfg.check(model.schema)
    lc = LineControl(OperatingPointRegistry(tmp_path), cfg, ServiceMetrics(process=False))
    latest = {2: {"u2": 5.0, "b2": 50.0, "g2": 53.0}, 3: {"u3": 5.0, "b3": 50.0, "g3": 51.0}}
    plan = lc.plan("slow", model, 1, {}, latest)
    assert plan.held == {(2, "g2"), (3, "g3")}
    # the product meets the chambers as they read: ΔX = 0 there, the rest free in the envelope
    assert plan.base[2]["g2"] == 53.0 and plan.box[2]["g2"] == (53.0, 53.0)
    assert plan.box[3]["g3"] == (51.0, 51.0) and plan.box[2]["u2"] == (1.0, 9.0)
    solved = {2: {"u2": Command(delta=1.0, setpoint=6.0), "g2": Command(delta=0.0, setpoint=53.0)},
              3: {"u3": Command(delta=-1.0, setpoint=4.0),
                  "g3": Command(delta=0.0, setpoint=51.0)}}
    for fallback in (False, True):  # a fallback leaves the chambers alone too
        out = lc.finish("slow", plan, solved, fallback)
        assert {j: set(c) for j, c in out.items()} == {2: {"u2"}, 3: {"u3"}}
    lc.committed("slow", plan.clips, lc.finish("slow", plan, solved, False))
    env = {e.input: e for e in lc.report("slow", model).envelope}
    assert not env["g2"].commanded and env["g2"].lag_s == 30.0 and env["g2"].last_setpoint is None
    assert env["u2"].commanded and env["u2"].last_setpoint == 6.0
    # an actuator that settles within the lead is commanded as before
    quick = lc.plan("quick", model, 1, {}, latest)
    assert quick.held == set() and quick.box[2]["g2"] == (30.0, 70.0)  # op 50 ± max_delta
    assert set(lc.finish("quick", quick, solved, False)[2]) == {"u2", "g2"}


def test_correction_is_bounded_and_the_state_follows_the_raw_residual():
    fb, dr = FeedbackConfig(max_correction=0.3), DriftConfig(min_samples=5)
    f = QualityFeedback(sigma=1.0, spread=10.0)  # bound: 0.3 x the training spread
    for _ in range(50):
        f.observe(10.0, fb, dr)  # the plant reads 10 sigma above the model
    assert f.correction == 3.0  # bounded
    assert f.state(fb, dr) == "out_of_model"
    g = QualityFeedback(sigma=1.0, spread=10.0)
    for _ in range(100):
        g.observe(2.0, fb, dr)
    assert g.correction == pytest.approx(2.0) and g.state(fb, dr) == "drifting"
    assert abs(g.corrected) < 0.1  # the correction holds it; the raw residual still says drift
    h = QualityFeedback(sigma=1.0, spread=10.0)
    for i in range(50):
        h.observe((-1) ** i * 0.5, fb, dr)
    assert h.state(fb, dr) == "ok"
    assert QualityFeedback(sigma=None).z(dr) is None


def test_drift_z_is_exact_from_the_first_sample_and_the_correction_starts_there():
    fb, dr = FeedbackConfig(), DriftConfig.model_validate({"lambda": 0.05, "min_samples": 1})
    f = QualityFeedback(sigma=2.0, spread=50.0)
    f.observe(2.0, fb, dr)  # one residual of 1 sigma is a z of 1, not 1/sqrt(lambda/(2-lambda))
    assert f.z(dr) == pytest.approx(1.0) and f.state(fb, dr) == "ok"
    assert f.correction == pytest.approx(2.0)  # the EWMA starts at the first residual
    for _ in range(400):
        f.observe(2.0, fb, dr)  # a steady 1-sigma bias: z tends to 1 / sqrt(lambda/(2-lambda))
    assert f.z(dr) == pytest.approx(1.0 / (0.05 / 1.95) ** 0.5, rel=1e-6)
    assert f.state(fb, dr) == "drifting"
    # unit without a recorded spread: max_correction is in the quality's own unit
    g = QualityFeedback(sigma=None)
    g.observe(7.0, FeedbackConfig(max_correction=3.0), dr)
    assert g.correction == 3.0


def test_gain_learns_the_plants_response_to_the_commands_bounded_and_regularised():
    fb, dr = FeedbackConfig(), DriftConfig(min_samples=5)
    rng = np.random.default_rng(0)
    # the plant answers commands 20 % more strongly than the model, on top of a 3-unit bias
    f = QualityFeedback(sigma=1.0, spread=10.0)
    for i in range(400):
        phi = 20.0 * np.sin(i / 15.0)
        f.observe(3.0 + 0.2 * phi + 0.3 * rng.standard_normal(), fb, dr, phi)
    assert f.gain == pytest.approx(0.2, abs=0.02) and f.correction == pytest.approx(3.0, abs=0.5)
    assert f.predicted(10.0) == pytest.approx(f.correction + 10.0 * f.gain)
    # commands that never vary teach no gain: the bias does the work
    g = QualityFeedback(sigma=1.0, spread=10.0)
    for _ in range(200):
        g.observe(3.0, fb, dr, 5.0)
    assert g.gain == pytest.approx(0.0, abs=1e-9) and g.correction == pytest.approx(3.0)
    # bounded by max_gain; max_gain 0 is bias only
    h = QualityFeedback(sigma=1.0, spread=10.0)
    for i in range(200):
        phi = 20.0 * np.sin(i / 5.0)
        h.observe(2.0 * phi, FeedbackConfig(max_gain=0.3), dr, phi)
    assert h.gain == 0.3
    off = QualityFeedback(sigma=1.0, spread=10.0)
    for i in range(50):
        off.observe(0.5 * i, FeedbackConfig(max_gain=0.0), dr, float(i))
    assert off.gain == 0.0


@pytest.mark.parametrize("bad", [{"max_gain": -0.1}, {"max_gain": 1.0}, {"gain_lambda": 0},
                                 {"gain_lambda": 1.5}, {"gain_prior": 0}, {"gain": 0.2}])
def test_gain_settings_are_validated(bad):
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        FeedbackConfig.model_validate(bad)


def test_a_model_switch_resets_bias_gain_and_drift(tmp_path):
    from types import SimpleNamespace

    from koopline.service.line_control import LineControl
    from koopline.service.metrics import ServiceMetrics

    model = _two_lever_model()
    lc = LineControl(OperatingPointRegistry(tmp_path), LineConfigFile.model_validate({"lines": {}}),
                     ServiceMetrics(process=False))
    for i in range(60):  # the plant answers the commands 20 % more strongly, plus a bias
        phi = 5.0 * np.sin(i / 4.0)
        lc.observe("a", model, 2, {"q2": 0.5 + 1.2 * phi}, {"q2": phi}, {"q2": 0.0})
    (fb,) = lc.report("a", model).feedback
    assert fb.samples == 60 and fb.gain == pytest.approx(0.2, abs=0.05) and fb.correction
    switched = SimpleNamespace(**{**vars(model), "version": "m2"})
    assert lc.report("a", switched).feedback == []
    assert lc.monitor(switched).corrections("a", range(2, 4), FeedbackConfig(gate="always"),
                                            DriftConfig()) == {}
    # the old model's figures are not kept for a switch back either
    assert lc.report("a", model).feedback == []
