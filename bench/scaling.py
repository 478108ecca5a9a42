"""Scaling benchmark (benchmarks.md, "scaling"): how the fast path's solve time grows with the
line, and what one stored product costs the service.

- Solve time: synthetic R2R-like lines (:func:`~koopline.bench.synthetic.r2r_like_schema`)
  of 3, 6 and 10 stages with random mean paths of latent size 40, 80 and 160 (hidden 64, as
  the trained R2R model); for each, the fast path the service uses is built (compiled, or
  loaded from the cache) and solves ``n`` disturbance cases of every stage but the last
  (:func:`~koopline.bench.solver.synthetic_cases`), with no deadline: p50/p99/max wall time of
  the whole ``solve`` call.
- Bytes per product: the real stage-post path (``ControlEngine`` over the in-process store)
  posts ``products`` products of the 3-stage line through every stage, and the traced Python
  allocation that the store still holds afterwards is divided by their number; the same for
  products still in the line (after stage 1).  Both as the service keeps them by default: as
  JSON (``KOOPLINE_STATE_MAX_OBJECTS=0``).

Times depend on the machine and its load: run on a quiet one; the file records both.
"""

from __future__ import annotations

import gc
import json
import logging
import math
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

__all__ = ["DEFAULT_LATENTS", "DEFAULT_STAGES", "bytes_per_product", "run_scaling",
           "service_throughput", "solve_times"]

log = logging.getLogger("koopline.bench")

DEFAULT_STAGES = (3, 6, 10)
DEFAULT_LATENTS = (40, 80, 160)
TARGET_10x160_P99_MS = 5.0


def solve_times(n_stages: int, latent: int, n: int, *, cache_dir: Path | None = None,
                seed: int = 0) -> dict:
    """Fast-path solve times of one synthetic line (see the module docstring)."""
    from koopline.bench.solver import synthetic_cases
    from koopline.bench.synthetic import (
        SyntheticBundle,
        nominal_inputs,
        r2r_like_schema,
        synthetic_mean_path,
    )
    from koopline.service.controller import ControllerConfig, FeedforwardController

    schema = r2r_like_schema(n_stages)
    model = SyntheticBundle(synthetic_mean_path(schema, latent_dim=latent, seed=seed), schema,
                            nominal_inputs(n_stages))
    cfg = ControllerConfig(solver="fast", **({"cache_dir": cache_dir} if cache_dir else {}))
    ctl = FeedforwardController(model, cfg)
    t0 = time.perf_counter()
    info = ctl.warm()
    build_s = time.perf_counter() - t0
    cases = synthetic_cases(ctl, n, seed)
    times, statuses = [], {}
    for case in cases:
        r = ctl.solve(case.k, case.h, tracked=case.tracked, deadline_s=math.inf)
        times.append(r.solve_s * 1e3)
        statuses[r.status] = statuses.get(r.status, 0) + 1
    t = np.asarray(times)
    return {"stages": n_stages, "latent": latent, "n": len(cases),
            "p50_ms": round(float(np.percentile(t, 50)), 4),
            "p99_ms": round(float(np.percentile(t, 99)), 4),
            "max_ms": round(float(t.max()), 4), "status": statuses,
            "build_s": round(build_s, 2), "compiled": info.compiled, "reused": info.reused}


def bytes_per_product(products: int = 2000, *, cache_dir: Path | None = None) -> dict:
    """Traced bytes the in-process store holds per product posted through the real engine:
    complete products (all stages) and products still in the line (after stage 1), each kept
    as JSON as by default."""
    from koopline.bench.synthetic import nominal_inputs, r2r_like_schema, synthetic_mean_path
    from koopline.model_store.bundle import write_bundle
    from koopline.model_store.registry import Registry
    from koopline.service.contracts import MeasurementRequest
    from koopline.service.engine import ControlEngine, ModelSlot
    from koopline.service.metrics import ServiceMetrics
    from koopline.service.state import MemoryStateStore

    schema = r2r_like_schema(3)
    nominal = nominal_inputs(3)
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "bundles"
        write_bundle(Path(tmp) / "staged", schema=schema, kind="sdk", version="scaling",
                     mean_path=synthetic_mean_path(schema), nominal_inputs=nominal)
        reg = Registry(root)
        reg.publish(Path(tmp) / "staged")
        config = None
        if cache_dir is not None:
            config = Path(tmp) / "controller.json"
            config.write_text(json.dumps({"cache_dir": str(cache_dir)}))
        slot = ModelSlot(reg, latency_budget_s=math.inf, controller_config_path=config)
        slot.activate("scaling")
        out = {}
        for label, stages in (("complete", 3), ("in_line", 1)):
            store = MemoryStateStore(3600.0, max_products=products + 1)  # as served: JSON
            engine = ControlEngine(slot, store, ServiceMetrics(process=False))
            reqs = []
            for j in range(products):
                reqs.append([MeasurementRequest(
                    product_id=f"{label}-{j}",
                    measurements={name: v * (1 + 0.01 * rng.normal())
                                  for name, v in nominal[k - 1].items()})
                    for k in range(1, stages + 1)])
            gc.collect()
            tracemalloc.start()
            before = tracemalloc.get_traced_memory()[0]
            for j, per_stage in enumerate(reqs):
                for k, req in enumerate(per_stage, start=1):
                    engine.post(k, req, idempotency_key=f"{label}-{j}-{k}")
            gc.collect()
            held = tracemalloc.get_traced_memory()[0] - before
            tracemalloc.stop()
            out[label] = round(held / products)
            del store, engine
    return {"bytes_per_product": out["complete"], "bytes_per_product_in_line": out["in_line"],
            "products": products, "line": "r2r-synthetic (3 stages, latent 40)",
            "includes": "product state and its idempotency records (one per stage), as the "
                        "memory store keeps them by default (JSON)"}


def _all_ready(url: str, spawned: list, timeout: float = 900.0) -> None:
    """Until /readyz answers 200 on 20 fresh connections in a row (each may reach any of
    the processes sharing the port)."""
    import httpx
    for p in spawned:
        p.wait_ready(timeout)
    t0, ok = time.monotonic(), 0
    while ok < 20:
        if time.monotonic() - t0 > timeout:
            raise TimeoutError(f"{url}: not every serve process ready after {timeout} s")
        try:
            ok = ok + 1 if httpx.get(f"{url}/readyz", timeout=2).status_code == 200 else 0
        except httpx.TransportError:
            ok = 0
        time.sleep(0.02)


def service_throughput(url: str, grpc: str, token: str | None, *, processes=(1, 2),
                       redis_url: str = "redis://127.0.0.1:6379/0", probe_s: float = 5.0,
                       start_rps: float = 200.0, protocols=("http", "grpc")) -> list[dict]:
    """Saturation rate (the overload benchmark's search) of 1, 2, ... `koopline serve`
    processes sharing one HTTP and one gRPC port (``KOOPLINE_REUSE_PORT``: the kernel spreads
    connections) and product state in Redis (a namespace of their own, removed after)."""
    import uuid

    from koopline.bench.loadtest import LoadtestConfig, ProductSource, _get, _spawn
    from koopline.bench.overload import (
        OverloadConfig,
        _native_program,
        client_name,
        make_runner,
        saturation,
    )
    from koopline.service.contracts import SchemaResponse

    cfg = OverloadConfig(url=url, grpc=grpc, token=token, probe_s=probe_s, start_rps=start_rps)
    programs = {proto: _native_program(proto, cfg.client, cfg.tools_dir) for proto in protocols}
    out = []
    for n in processes:
        ns = f"scaling-{uuid.uuid4().hex[:8]}"
        settings = {"state_backend": "redis", "redis_url": redis_url,
                    "state_namespace": ns, "reuse_port": True}
        lt = LoadtestConfig(url=url, grpc=grpc, token=token)
        spawned = [_spawn(lt, settings) for _ in range(n)]
        try:
            _all_ready(url, spawned)
            schema = SchemaResponse.model_validate_json(_get(f"{url}/schema", token).text)
            source = ProductSource(schema, lt)
            row: dict = {"processes": n, "state": "redis"}
            for proto in protocols:
                runner = make_runner(cfg, proto, programs[proto], source)
                sat, probes = saturation(cfg, runner, f"{ns}-{proto}")
                row[f"{proto}_saturation_rps"] = sat
                row[f"{proto}_client"] = client_name(programs[proto])
                row[f"{proto}_probes"] = probes
            out.append(row)
        finally:
            for p in spawned:
                p.stop()
            _drop_namespace(redis_url, ns)
    return out


def _drop_namespace(redis_url: str, ns: str) -> None:
    import redis

    r = redis.Redis.from_url(redis_url)
    try:
        keys = list(r.scan_iter(match="{" + ns + "}*", count=1000))
        if keys:
            r.delete(*keys)
    finally:
        r.close()


def run_scaling(*, stages=DEFAULT_STAGES, latents=DEFAULT_LATENTS, n: int = 1000,
                products: int = 2000, cache_dir: Path | None = None,
                throughput: dict | None = None) -> dict:
    """The benchmark document (benchmarks.md "Result files": ``cases``, ``bytes_per_product``;
    with `throughput` (:func:`service_throughput`'s keyword arguments) also ``throughput``)."""
    from koopline.model_store.provenance import machine_info, python_speed, timestamp

    speed_before = python_speed()
    cases = []
    for s in stages:
        for lat in latents:
            log.info("scaling: %d stages x latent %d", s, lat)
            cases.append(solve_times(s, lat, n, cache_dir=cache_dir))
    mem = bytes_per_product(products, cache_dir=cache_dir)
    target = next((c for c in cases if c["stages"] == 10 and c["latent"] == 160), None)
    extra = {"throughput": service_throughput(**throughput)} if throughput else {}
    return {"cases": cases, **mem, **extra,
            "targets": {"10x160_fast_p99_ms": TARGET_10x160_P99_MS},
            "meets_target": None if target is None else target["p99_ms"] <= TARGET_10x160_P99_MS,
            "machine": machine_info(speed_before), "timestamp": timestamp()}


def markdown(doc: dict) -> str:
    """The result document as Markdown (an optional ``baseline``: other code's solve times
    measured in the same session, for comparison)."""
    from koopline.model_store.provenance import host_text

    m = doc["machine"]
    lines = ["# Scaling", "",
             f"Fast-path solve time on synthetic R2R-like lines (random mean paths, hidden 64), "
             f"{host_text(m)}, {doc['timestamp']}.", "",
             "| stages | latent | solves | p50 (ms) | p99 (ms) | max (ms) | build (s) |",
             "|---|---|---|---|---|---|---|"]
    for c in doc["cases"]:
        lines.append(f"| {c['stages']} | {c['latent']} | {c['n']} | {c['p50_ms']} | "
                     f"{c['p99_ms']} | {c['max_ms']} | {c['build_s']} |")
    lines += [*([""] if doc.get("baseline") else []),
              *[f"Same host and session, {b['code']} ({b['when']} this run): {b['stages']} x "
                f"{b['latent']} p50 {b['p50_ms']} / p99 {b['p99_ms']} / max {b['max_ms']} ms "
                f"({b['n']} solves)." for b in doc.get("baseline", [])]]
    lines += ["", f"Memory per stored product ({doc['line']}, {doc['products']} products, "
              f"{doc['includes']}): {doc['bytes_per_product']} B complete, "
              f"{doc['bytes_per_product_in_line']} B still in the line.", "",
              *[f"Service saturation with {t['processes']} serve process(es) on one port, "
                f"state in Redis: HTTP {t.get('http_saturation_rps')} req/s, gRPC "
                f"{t.get('grpc_saturation_rps')} req/s (≥ 99.9 % accepted, accepted p99 ≤ "
                "10 ms)." for t in doc.get("throughput", [])], "",
              f"Target: 10 stages x latent 160, fast p99 ≤ {TARGET_10x160_P99_MS} ms "
              f"(met: {doc['meets_target']}).  Rerun on a quiet machine before quoting.", ""]
    return "\n".join(lines)


def write(doc: dict, out: Path) -> tuple[Path, Path]:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    md = out.with_suffix(".md")
    md.write_text(markdown(doc))
    return out, md
