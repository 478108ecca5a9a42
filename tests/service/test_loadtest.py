"""`koopline loadtest`: the CI version (zero errors, solve p99 under the paper's 10 ms) against
a service it spawns itself, and the product sequencing it relies on."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from servicekit import API_TOKEN, ROOT, free_port, toy_schema

from service.contracts import SchemaResponse
from service.loadtest import LoadtestConfig, ProductSource, Sequencer


def test_sequencer_moves_each_product_through_the_stages_in_order():
    schema = toy_schema()
    resp = SchemaResponse(model_version="v", schema_=schema.model_dump(mode="json"),
                          nominal_inputs={1: {"a1": 5, "b1": 50}, 2: {"u2": 5, "b2": 50},
                                          3: {"u3": 5, "b3": 50}})
    src = ProductSource(resp, LoadtestConfig(noise=0.05))
    seq = Sequencer(src, "t")
    seen: dict[str, list[int]] = {}
    now = 0.0
    for _ in range(300):
        pid, k, item, prod = seq.next(now)
        seen.setdefault(pid, []).append(k)
        assert set(item["x"]) == set(schema.stage(k).input_names)
        for v in schema.stage(k).inputs:
            lo, hi = v.physical_range
            assert lo <= item["x"][v.name] <= hi
        seq.done(pid, k, prod, now)
        now += 0.01
    assert all(ks == list(range(1, len(ks) + 1)) for ks in seen.values())
    assert sum(len(ks) == 3 for ks in seen.values()) > 50


@pytest.mark.e2e
@pytest.mark.slow
def test_ci_loadtest_zero_errors_and_solves_under_10_ms(toy_registry, solver_cache, tmp_path):
    http, grpc_port = free_port(), free_port()
    out = tmp_path / "service.json"
    env = {**os.environ, "KOOPLINE_MODEL_STORE": str(toy_registry),
           "KOOPLINE_SOLVER_CACHE": str(solver_cache), "KOOPLINE_API_TOKENS": API_TOKEN,
           "KOOPLINE_LOADTEST_SERVE_LOG": str(tmp_path / "serve.log")}
    r = subprocess.run(
        [sys.executable, "-m", "koopline_cli", "loadtest", "--spawn",
         "--url", f"http://127.0.0.1:{http}", "--grpc", f"127.0.0.1:{grpc_port}",
         "--rate", "100", "--duration", "4", "--warmup", "0.5", "--out", str(out),
         "--max-errors", "0", "--max-solve-p99-ms", "10"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    for proto in ("http", "grpc"):
        res = doc[proto]
        assert res["errors"] == 0
        assert res["requests"] == 400
        assert res["rate_rps"] == pytest.approx(100, rel=0.15)
        assert 0 < res["p50_ms"] <= res["p99_ms"] <= res["max_ms"]
        assert res["solve_p99_ms"] < 10
        assert 0 < res["server_p50_ms_le"] <= res["server_p99_ms_le"]
    assert 0 < doc["rss_mb"] < 1000 and 0 < doc["ready_s"] < 60
    assert doc["machine"]["cores"] >= 1 and doc["timestamp"]
    assert (tmp_path / "service.md").read_text().startswith("# Service latency")


def test_dataset_rows_feed_the_products(tmp_path):
    schema = toy_schema()
    csv = tmp_path / "rows.csv"
    csv.write_text("a1,b1,q1,u2,b2,q2,u3,b3,q3\n1,30,40,2,31,41,3,32,42\n4,60,50,5,61,51,6,62,52\n")
    resp = SchemaResponse(model_version="v", schema_=schema.model_dump(mode="json"),
                          nominal_inputs={1: {"a1": 5, "b1": 50}, 2: {"u2": 5, "b2": 50},
                                          3: {"u3": 5, "b3": 50}})
    src = ProductSource(resp, LoadtestConfig(dataset=str(csv)))
    p1 = src.product(1)
    assert p1[1] == ({"a1": 4.0, "b1": 60.0}, {"q1": 50.0})
    assert p1[3][0] == {"u3": 6.0, "b3": 62.0}
    assert src.product(2)[2][0] == {"u2": 2.0, "b2": 31.0}  # rows are reused cyclically
    (tmp_path / "bad.csv").write_text("a1,b1\n1,2\n")
    with pytest.raises(ValueError, match="lacks the schema's input columns"):
        ProductSource(resp, LoadtestConfig(dataset=str(tmp_path / "bad.csv")))
