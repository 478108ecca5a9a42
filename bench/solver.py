"""Solver latency benchmark (benchmarks.md, "solver latency").

For every disturbance case (a product of the simulator's test trials after stage 1 and after
stage 2, or synthetic cases when no trained bundle and test data exist) it solves the OCP with
IPOPT on uncompiled CasADi MX (the paper's set-up), IPOPT on the compiled problem functions,
and the fast path, one pass per variant, and compares each objective with a tight-tolerance IPOPT
reference started from ΔX = 0, from each variant's answer and from random points of the box
(the problem is non-convex).  Times are the wall time of the whole ``solve`` call, which is
what the service pays.
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from koopline.model_store.settings import progress_disable
from koopline.service.controller import ControllerConfig, FeedforwardController
from koopline.service.controller.solvers import IpoptSolver
from tqdm import tqdm

__all__ = ["BenchCase", "run_solver_bench", "write_results"]

log = logging.getLogger(__name__)

VARIANTS = {"ipopt_mx": "ipopt", "ipopt_compiled": "ipopt_compiled", "fast": "fast"}
GAP_FLOOR = 1e-12  # unit-free objective values below this count as 0 for the relative gap
REFERENCE_STARTS = 4  # random box points, besides ΔX = 0 and every variant's answer


@dataclass(frozen=True)
class BenchCase:
    k: int
    h: np.ndarray
    tracked: dict[str, float]


def real_cases(ctl: FeedforwardController, dataset_dir: Path, n: int) -> list[BenchCase]:
    """Products of the test trials after stages 1 .. N−1, measured l/t as tracked values;
    ``n`` evenly spaced among them."""
    import pyarrow.parquet as pq

    rows = pq.read_table(dataset_dir / "dataset.parquet").to_pylist()
    schema = ctl.schema
    cases = []
    for row in rows:
        h = None
        tracked: dict[str, float] = {}
        for k in range(1, schema.n_stages):
            h = ctl.propagate(k, h, {name: float(row[name]) for name in schema.stage(k).input_names})
            tracked.update({q: float(row[q]) for q in schema.stage(k).quality_names if q in row})
            cases.append(BenchCase(k, h, dict(tracked)))
    if len(cases) < n:
        raise ValueError(f"{dataset_dir}: only {len(cases)} disturbance cases, {n} requested")
    idx = np.linspace(0, len(cases) - 1, n).round().astype(int)
    return [cases[i] for i in idx]


def synthetic_cases(ctl: FeedforwardController, n: int, seed: int = 0) -> list[BenchCase]:
    from koopline.bench.synthetic import random_cases

    out = []
    for c in random_cases(ctl.schema, n, seed=seed):
        h, tracked = None, {}
        for j, x in enumerate(c.inputs, start=1):
            h = ctl.propagate(j, h, x)
            tracked.update(ctl.predict(j, h))
        out.append(BenchCase(c.k, h, tracked))
    return out


def _reference(ctl: FeedforwardController, case: BenchCase, candidates: list[np.ndarray],
               rng: np.random.Generator, cache: dict) -> float:
    """Best objective of tight-tolerance IPOPT from ΔX = 0, the candidates and random points."""
    pr = ctl.problems[case.k]
    if case.k not in cache:
        cache[case.k] = IpoptSolver(pr, "sx", tol=1e-12, max_iter=1000)
    solver = cache[case.k]
    nom = ctl._nominal_for(pr, None)
    p = ctl._parameters(pr, case.h, nom, case.tracked)
    lo, hi = pr.delta_bounds(nom, None)
    lo, hi = lo / pr.scales, hi / pr.scales
    starts = [np.zeros(pr.n_z), *candidates] + [lo + rng.uniform(size=pr.n_z) * (hi - lo)
                                                 for _ in range(REFERENCE_STARTS)]
    best = math.inf
    for z0 in starts:
        out = solver.solve(np.clip(z0, lo, hi), p, lo, hi)
        if out.status == "optimal" and math.isfinite(out.f):
            best = min(best, out.f)
    return best


def run_solver_bench(model, *, n: int = 1000, dataset_dir: Path | None = None,
                     cache_dir: Path | None = None, config: ControllerConfig | None = None,
                     seed: int = 0, progress: bool | None = None) -> dict:
    """Run the benchmark and return the result document (see benchmarks.md "Result files");
    `progress`: bars, None = only on a terminal."""
    base = config or ControllerConfig()
    if cache_dir is not None:
        base = base.model_copy(update={"cache_dir": cache_dir})
    ctls = {}
    build = {}
    for name, solver in VARIANTS.items():
        ctls[name] = FeedforwardController(model, base.model_copy(update={"solver": solver}))
        info = ctls[name].warm()
        build[name] = {"compiled": info.compiled, "build_s": round(info.build_s, 3),
                       "reused": info.reused}
    ref_ctl = ctls["fast"]
    if dataset_dir is not None:
        cases = real_cases(ref_ctl, dataset_dir, n)
        source = str(dataset_dir)
    else:
        cases = synthetic_cases(ref_ctl, n, seed)
        source = "synthetic (random model and cases; no trained bundle/test data given)"
    rng = np.random.default_rng(seed)
    times = {v: [] for v in VARIANTS}
    cpu = {v: [] for v in VARIANTS}  # thread CPU time: the same solves without preemption
    gaps = {v: [] for v in VARIANTS}
    iters = {v: [] for v in VARIANTS}
    status = {v: {} for v in VARIANTS}
    ref_cache: dict = {}
    # One pass per variant over all cases (each solver in its steady state, as a service runs
    # one), then the reference pass; the same cases and the same run for every variant.
    results: dict[str, list] = {}
    for v in VARIANTS:
        results[v] = []
        for case in tqdm(cases, desc=f"solver bench: {v}", unit="solve",
                         disable=progress_disable(progress)):
            c0 = time.thread_time()
            r = ctls[v].solve(case.k, case.h, tracked=case.tracked, deadline_s=math.inf)
            cpu[v].append((time.thread_time() - c0) * 1e3)
            results[v].append(r)
    for i, case in enumerate(tqdm(cases, desc="solver bench: reference", unit="case",
                                          disable=progress_disable(progress))):
        pr = ref_ctl.problems[case.k]
        cands = [np.array([results[v][i].delta[d.stage][d.name] for d in pr.decisions]) / pr.scales
                 for v in VARIANTS if not results[v][i].fallback]
        f_ref = _reference(ref_ctl, case, cands, rng, ref_cache)
        for v in VARIANTS:
            r = results[v][i]
            times[v].append(r.solve_s * 1e3)
            iters[v].append(r.iterations)
            status[v][r.status] = status[v].get(r.status, 0) + 1
            f = r.objective if r.objective is not None else math.inf
            gaps[v].append((f - f_ref) / max(abs(f_ref), GAP_FLOOR))
    variants = {}
    for v in VARIANTS:
        t = np.array(times[v])
        variants[v] = {
            "p50_ms": round(float(np.percentile(t, 50)), 4),
            "p99_ms": round(float(np.percentile(t, 99)), 4),
            "max_ms": round(float(t.max()), 4),
            "max_rel_gap": float(max(gaps[v])),
            "median_rel_gap": float(np.median(gaps[v])),
            "cpu_p50_ms": round(float(np.percentile(cpu[v], 50)), 4),
            "cpu_p99_ms": round(float(np.percentile(cpu[v], 99)), 4),
            "mean_iterations": round(float(np.mean(iters[v])), 2),
            "status": status[v],
            "build": build[v],
        }
    from koopline.model_store.provenance import machine_info

    return {
        "n": len(cases),
        "variants": variants,
        "cases": {"source": source, "model_version": ref_ctl.version or None,
                  "by_stage": {str(k): sum(c.k == k for c in cases) for k in sorted({c.k for c in cases})}},
        "reference": {"solver": "IPOPT (CasADi SX), tol 1e-12", "starts": f"ΔX=0, each variant's answer, "
                      f"{REFERENCE_STARTS} random box points", "gap": "(f − f_ref) / max(|f_ref|, "
                      f"{GAP_FLOOR:g}); negative = better than the reference"},
        "config": json.loads(base.model_dump_json(exclude={"cache_dir"})),
        "machine": machine_info(),
        "timestamp": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def write_results(doc: dict, out: Path) -> tuple[Path, Path]:
    """Write ``<out>`` (JSON) and the Markdown summary next to it."""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    m = doc["machine"]
    lines = [
        "# Solver latency", "",
        f"{doc['n']} solves of the feed-forward OCP on {doc['cases']['source']} "
        f"(model `{doc['cases']['model_version']}`; cases per stage {doc['cases']['by_stage']}).",
        f"Machine: {m['cores']} cores, {m['cpu_model']}; {doc['timestamp']}.", "",
        "| variant | p50 ms | p99 ms | max ms | CPU p50 / p99 ms | max rel. gap | mean iterations |",
        "|---|---|---|---|---|---|---|",
    ]
    for v, r in doc["variants"].items():
        lines.append(f"| {v} | {r['p50_ms']:.3f} | {r['p99_ms']:.3f} | {r['max_ms']:.3f} | "
                     f"{r['cpu_p50_ms']:.3f} / {r['cpu_p99_ms']:.3f} | "
                     f"{r['max_rel_gap']:.1e} | {r['mean_iterations']} |")
    lines += ["", f"Reference: {doc['reference']['solver']} from {doc['reference']['starts']}; "
              f"gap = {doc['reference']['gap']}.",
              "Times are wall time of the whole `solve` call (what the service pays); CPU columns "
              "are the calling thread's CPU time for the same calls (no preemption).",
              "Targets: fast p99 ≤ 1 ms, gap ≤ 1e-6.  Shared 2-core machines are noisy: rerun on a "
              "quiet one before quoting.", ""]
    md = out.with_suffix(".md")
    md.write_text("\n".join(lines))
    return out, md
