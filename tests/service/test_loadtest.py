"""`koopline loadtest`: the CI version (zero errors, solve p99 under the paper's 10 ms) against
a service it spawns itself, and the product sequencing it relies on."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time

import pytest
from koopline.bench.loadtest import LoadtestConfig, ProductSource, Sequencer
from koopline.service.contracts import SchemaResponse
from servicekit import API_TOKEN, ROOT, free_port, toy_schema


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


def test_product_j_is_the_same_in_every_run_of_one_configuration():
    """HTTP, gRPC and each floor server drive the same products, whatever was drawn before."""
    schema = toy_schema()
    resp = SchemaResponse(model_version="v", schema_=schema.model_dump(mode="json"),
                          nominal_inputs={1: {"a1": 5, "b1": 50}, 2: {"u2": 5, "b2": 50},
                                          3: {"u3": 5, "b3": 50}})
    a, b = ProductSource(resp, LoadtestConfig(noise=0.05)), ProductSource(resp, LoadtestConfig(noise=0.05))
    first = [a.product(j) for j in range(5)]
    assert [b.product(j) for j in reversed(range(5))][::-1] == first
    assert first[0] != first[1]  # noisy, not constant
    assert ProductSource(resp, LoadtestConfig(noise=0.05, seed=1)).product(0) != first[0]


@pytest.fixture(scope="module")
def native_generator():
    """The compiled gRPC load generator; `make test` (KLTEST_REQUIRE_LOADGEN=1) requires it."""
    from koopline.bench.loadgen import LoadgenUnavailable, ensure_built

    try:
        return ensure_built()
    except LoadgenUnavailable as e:
        if os.environ.get("KLTEST_REQUIRE_LOADGEN"):
            pytest.fail(f"the compiled load generator must build here: {e}")
        pytest.skip(f"compiled load generator unavailable: {e}")


@pytest.fixture(scope="module")
def http_generator():
    """The compiled HTTP load generator (a C++ compiler alone); required as the gRPC one."""
    from koopline.bench.loadgen import HTTP_GENERATOR, LoadgenUnavailable, ensure_built

    try:
        return ensure_built(HTTP_GENERATOR)
    except LoadgenUnavailable as e:
        if os.environ.get("KLTEST_REQUIRE_LOADGEN"):
            pytest.fail(f"the compiled HTTP load generator must build here: {e}")
        pytest.skip(f"compiled HTTP load generator unavailable: {e}")


def _loadtest(toy_registry, solver_cache, tmp_path, *args: str, **serve_env: str):
    http, grpc_port = free_port(), free_port()
    out = tmp_path / "service.json"
    env = {**os.environ, "KOOPLINE_MODEL_STORE": str(toy_registry),
           "KOOPLINE_SOLVER_CACHE": str(solver_cache), "KOOPLINE_API_TOKENS": API_TOKEN,
           "KOOPLINE_LOADTEST_SERVE_LOG": str(tmp_path / "serve.log"),
           # the test machine is shared: no post is refused for its load (admission control
           # has its own tests)
           "KOOPLINE_DEFAULT_DEADLINE_MS": "10000", "KOOPLINE_GRPC_MAX_PENDING": "1000",
           **serve_env}
    r = subprocess.run(
        [sys.executable, "-m", "koopline", "loadtest", "--spawn",
         "--url", f"http://127.0.0.1:{http}", "--grpc", f"127.0.0.1:{grpc_port}",
         "--rate", "100", "--duration", "4", "--warmup", "0.5", "--out", str(out),
         "--max-errors", "0", "--max-solve-p99-ms", "10", *args],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    return r, (json.loads(out.read_text()) if out.is_file() else None)


@pytest.mark.e2e
@pytest.mark.slow
def test_ci_loadtest_zero_errors_and_solves_under_10_ms(toy_registry, solver_cache, tmp_path):
    r, doc = _loadtest(toy_registry, solver_cache, tmp_path, "--grpc-client", "python",
                       "--http-client", "python")
    assert r.returncode == 0, r.stdout + r.stderr
    for proto in ("http", "grpc"):
        res = doc[proto]
        assert res["errors"] == 0
        assert res["requests"] == 400
        assert res["rate_rps"] == pytest.approx(100, rel=0.15)
        assert 0 < res["p50_ms"] <= res["p99_ms"] <= res["max_ms"]
        assert res["solve_p99_ms"] < 10
        assert 0 < res["server_p50_ms_le"] <= res["server_p99_ms_le"]
    assert doc["grpc"]["client"] == doc["http"]["client"] == "python"
    assert 0 < doc["rss_mb"] < 1000 and 0 < doc["ready_s"] < 60
    assert doc["machine"]["cores"] >= 1 and doc["timestamp"]
    # the host's Python speed before and after the load, and the report says both
    m = doc["machine"]
    assert 0 < m["speed_before"]["loop_ms"] and 0 < m["speed"]["loop_ms"]
    assert f"{m['speed_before']['loop_ms']:g} ms before the run" in (tmp_path / "service.md").read_text()
    wake = doc["idle_wakeup"]
    assert wake["gap_ms"] == 10.0 and wake["samples"] == 200  # the gap between posts at 100/s
    assert 0 < wake["p50_us"] <= wake["p99_us"]
    assert wake["sleep_late_p50_us"] <= wake["sleep_late_p99_us"]
    assert "a thread woken after 10.0 ms idle runs after" in r.stdout
    assert (tmp_path / "service.md").read_text().startswith("# Service latency")


@pytest.mark.e2e
@pytest.mark.slow
@pytest.mark.parametrize("proto", ["grpc", "http"])
def test_native_generators_drive_the_same_product_sequences(
        native_generator, toy_registry, solver_cache, tmp_path, proto):
    r, doc = _loadtest(toy_registry, solver_cache, tmp_path, "--protocols", proto,
                       f"--{proto}-client", "native")
    assert r.returncode == 0, r.stdout + r.stderr
    res = doc[proto]
    assert res["client"] == "native" and "(native client)" in r.stdout
    # every post accepted: each product went 1, 2, 3 in order (else the service answers 409)
    assert res["errors"] == 0 and res["requests"] == 400
    assert res["rate_rps"] == pytest.approx(100, rel=0.15)
    assert 0 < res["p50_ms"] <= res["p99_ms"] <= res["max_ms"]
    assert 0 < res["solve_p50_ms"] <= res["solve_p99_ms"] < 10
    # the server saw the measured run (its histogram moved by the run's posts)
    assert 0 < res["server_p50_ms_le"] <= res["server_p99_ms_le"]


@pytest.mark.e2e
@pytest.mark.slow
def test_native_grpc_generator_counts_refused_calls_as_errors(
        native_generator, toy_registry, solver_cache, tmp_path):
    # the service serves line "default" only: every post for line "other" is refused
    r, doc = _loadtest(toy_registry, solver_cache, tmp_path, "--protocols", "grpc",
                       "--grpc-client", "native", "--line-id", "other", KOOPLINE_LINES="default")
    assert r.returncode == 1 and "FAIL: 400 errors > 0" in r.stdout, r.stdout + r.stderr
    res = doc["grpc"]
    assert res["errors"] == 400 and res["p50_ms"] is None
    assert res["error_samples"][0].startswith("NOT_FOUND line_id 'other' is not a line served")


def test_native_grpc_generator_refuses_a_bad_plan(native_generator):
    r = subprocess.run([str(native_generator)], input="rate 0\nduration 5\ntarget x:1\nend\n",
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "rate and duration must be > 0" in r.stderr
    r = subprocess.run([str(native_generator)], input="stages 2\ninputs 3 a\n",
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "names stage 3 outside 1..2" in r.stderr
    r = subprocess.run([str(native_generator)], input="rate inf\n", capture_output=True,
                       text=True, timeout=30)
    assert r.returncode == 2 and "rate: 'inf' is not a finite number" in r.stderr
    plan = "stages 1\ninputs 1 a b\nproduct 1.5 2e-310 7\n"  # one value too many
    r = subprocess.run([str(native_generator)], input=plan, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2 and "product 0 has more values than the stages name" in r.stderr


def test_unknown_grpc_client_and_bad_rates_are_refused_before_anything_starts():
    from koopline.bench.loadtest import run_loadtest

    with pytest.raises(ValueError, match="unknown gRPC client 'java'"):
        run_loadtest(LoadtestConfig(grpc_client="java", spawn=True))
    with pytest.raises(ValueError, match="--rate must be a finite number > 0, got inf"):
        run_loadtest(LoadtestConfig(rate_rps=math.inf, spawn=True, grpc_client="python"))
    with pytest.raises(ValueError, match="--warmup must be a finite number >= 0, got -1"):
        run_loadtest(LoadtestConfig(warmup_s=-1, spawn=True, grpc_client="python"))


def test_idle_wakeup_probe_times_a_thread_woken_after_a_sleep():
    from koopline.bench.loadtest import idle_wakeup_probe

    t0 = time.perf_counter()
    w = idle_wakeup_probe(0.002, 30)
    assert time.perf_counter() - t0 >= 35 * 0.002  # it did sleep: 5 warm-up rounds + 30
    assert w["gap_ms"] == 2.0 and w["samples"] == 30
    # a wake-up costs something and, on any machine that runs this suite, well under 0.5 s
    assert 0 < w["p50_us"] <= w["p99_us"] < 5e5
    # a sleep never ends early (the clock is monotonic); late by a timer wake-up at most
    assert 0 <= w["sleep_late_p50_us"] <= w["sleep_late_p99_us"] < 5e5
    for gap, n in ((-1.0, 10), (math.nan, 10), (0.001, 0)):
        with pytest.raises(ValueError, match="gap_s must be ≥ 0 and samples ≥ 1"):
            idle_wakeup_probe(gap, n)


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


@pytest.mark.e2e
@pytest.mark.slow
def test_floor_measures_canned_python_and_cxx_servers(native_generator, toy_registry, tmp_path):
    out = tmp_path / "floor.json"
    env = {**os.environ, "KOOPLINE_MODEL_STORE": str(toy_registry)}
    r = subprocess.run(
        [sys.executable, "-m", "koopline", "loadtest", "--floor", "--grpc",
         f"127.0.0.1:{free_port()}", "--rate", "100", "--duration", "2", "--warmup", "0.5",
         "--out", str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    assert doc["model_version"] == "v1"
    for name in ("python_canned", "cxx_canned"):
        res = doc[name]
        assert res["errors"] == 0 and res["requests"] == 200 and res["client"] == "native"
        assert 0 < res["p50_ms"] <= res["p99_ms"] <= res["max_ms"]
    assert 0 < doc["idle_wakeup"]["p50_us"] <= doc["idle_wakeup"]["p99_us"]
    md = out.with_suffix(".md").read_text()
    assert md.startswith("# gRPC latency floor") and "a thread woken after 10.0 ms idle" in md


@pytest.mark.e2e
@pytest.mark.slow
@pytest.mark.parametrize("deadline_ms,outcome", [("0.001", "refused"), ("10000", "accepted")])
@pytest.mark.parametrize("client", ["native", "python"])
def test_overload_benchmark_classifies_every_post(toy_registry, solver_cache, tmp_path,
                                                  deadline_ms, outcome, client, request):
    """The overload benchmark's document on a short run: a deadline no post can meet makes
    every post a refusal (HTTP 503, gRPC RESOURCE_EXHAUSTED), a long one none; each post is
    counted once and the documented fields are there; with either client (the compiled
    generators, or the Python ones), recorded in the file."""
    if client == "native":  # skips where they cannot be built
        request.getfixturevalue("native_generator")
        request.getfixturevalue("http_generator")
    http, grpc_port = free_port(), free_port()
    out = tmp_path / "overload.json"
    env = {**os.environ, "KOOPLINE_MODEL_STORE": str(toy_registry),
           "KOOPLINE_SOLVER_CACHE": str(solver_cache), "KOOPLINE_API_TOKENS": API_TOKEN,
           "KOOPLINE_LOADTEST_SERVE_LOG": str(tmp_path / "serve.log"),
           "KOOPLINE_DEFAULT_DEADLINE_MS": deadline_ms}
    r = subprocess.run(
        [sys.executable, "-m", "koopline", "loadtest", "--overload", "--spawn",
         "--url", f"http://127.0.0.1:{http}", "--grpc", f"127.0.0.1:{grpc_port}",
         "--rate", "40", "--saturation", "40", "--overload-s", "1", "--baseline-s", "1",
         "--after-s", "1", "--warmup", "0.5", "--overload-client", client, "--out", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stdout + r.stderr
    doc = json.loads(out.read_text())
    assert doc["saturation_rps"] == {"http": 40.0, "grpc": 40.0}
    assert doc["clients"] == {"http": client, "grpc": client}
    for proto in ("http", "grpc"):
        o = doc["overload"][proto]
        assert o["client"] == client
        assert {"offered_rps", "duration_s", "accepted", "refused", "other_errors",
                "accepted_p99_ms", "refused_p99_ms", "recovery_s"} <= set(o)
        assert o["sent"] == 80 and o["accepted"] + o["refused"] + o["other_errors"] == 80
        assert o["other_errors"] == 0, o
        assert o[outcome] == 80, o
        if outcome == "refused":
            assert o["accepted_p99_ms"] is None and o["refused_p99_ms"] > 0
            assert o["recovery_s"] > 0  # never back to normal: every later post refused too
        else:
            assert o["refused_p99_ms"] is None and o["accepted_p99_ms"] > 0
    refused_server = sum(v for k, v in doc["server_refused_total"].items())
    # warm-up 20, baseline 40, overload 80, after 40 per protocol
    assert refused_server == (0 if outcome == "accepted" else 2 * (20 + 40 + 80 + 40))
    assert doc["machine"]["cores"] >= 1 and doc["timestamp"]
    assert doc["machine"]["speed_before"]["loop_ms"] > 0 and doc["machine"]["speed"]["loop_ms"] > 0
    md = (tmp_path / "overload.md").read_text()
    assert md.startswith("# Overload")
    name = "the compiled generator" if client == "native" else "the Python asyncio client"
    assert f"Clients: http: {name}; grpc: {name}" in md


def test_recovery_is_judged_on_windows_of_posts_not_on_single_posts():
    """The normal tail (a post now and then slower than twice the baseline p99) is no lack
    of recovery; a slow or refused spell after the overload is, for as long as it lasts."""
    from koopline.bench.overload import Post, recovery_time

    def posts(slow=(), refused=()):
        out = []
        for i in range(3000):  # 300 req/s for 10 s after an overload that ended at t = 5
            t = 5.0 + i / 300
            lat = 40.0 if any(a <= t - 5.0 < b for a, b in slow) else 1.0 + (i % 7) * 0.1
            out.append(Post(t, lat, "refused" if any(a <= t - 5.0 < b for a, b in refused)
                            else "accepted"))
        return out

    steady = posts()
    steady[1500] = Post(steady[1500].t_due, 9.0, "accepted")  # one slow post at 5 s
    assert recovery_time(steady, 5.0, 10.0, normal_ms=3.4) == 0.0
    assert recovery_time(posts(slow=[(0.0, 0.5)]), 5.0, 10.0, normal_ms=3.4) == \
        pytest.approx(0.5, abs=0.11)
    assert recovery_time(posts(refused=[(2.0, 2.2)]), 5.0, 10.0, normal_ms=3.4) == \
        pytest.approx(2.2, abs=0.11)
    assert recovery_time([], 5.0, 10.0, normal_ms=3.4) == 0.0
