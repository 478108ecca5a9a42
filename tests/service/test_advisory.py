"""Advisory lines (KOOPLINE_ADVISORY_LINES): the answers are marked advisory, on HTTP and
gRPC, and nothing else about them changes."""

from __future__ import annotations

import grpc
import pytest
from koopline.service.grpc_api.codegen import stubs
from servicekit import API_TOKEN, post, stage_inputs

pytestmark = [pytest.mark.e2e]

pb2, pb2_grpc = stubs()


def test_advisory_lines_are_marked_and_otherwise_identical(spawn):
    # a generous deadline: the comparison must not depend on how loaded the machine is
    svc = spawn(KOOPLINE_ADVISORY_LINES="line-adv", KOOPLINE_LATENCY_BUDGET_MS="2000")
    svc.wait_ready()
    answers = {}
    for line in ("default", "line-adv"):
        for k in (1, 2):
            r = post(svc, k, {"product_id": f"p-{line}", "line_id": line,
                              "measurements": stage_inputs(k, shift=1.0)})
            assert r.status_code == 200, r.text
            answers[line, k] = r.json()
    for k in (1, 2):
        adv, plain = answers["line-adv", k], answers["default", k]
        assert adv.pop("advisory") is True and plain.pop("advisory") is False
        for a in (adv, plain):
            a.pop("line_id"), a.pop("product_id"), a.pop("timestamp"), a["solver"].pop("solve_ms"), a.pop("deadline_met")
        assert adv == plain  # same commands, deviations, status
    assert answers["line-adv", 1]["commands"], "stage 1 must command the later stages"

    with grpc.insecure_channel(svc.grpc) as ch:
        stub = pb2_grpc.QualityControlStub(ch)
        md = (("authorization", f"Bearer {API_TOKEN}"),)
        for line, want in (("line-adv", True), ("default", False)):
            g = stub.PostMeasurements(pb2.MeasurementRequest(
                stage=1, product_id=f"g-{line}", line_id=line, measurements=stage_inputs(1)),
                metadata=md, timeout=10)
            assert g.advisory is want and g.commands


def test_advisory_setting_is_a_comma_separated_list():
    from koopline.service.settings import ServiceSettings

    s = ServiceSettings(auth="off", advisory_lines="a, b,,c")
    assert s.advisory_lines == ["a", "b", "c"]
    assert ServiceSettings(auth="off").advisory_lines == []
