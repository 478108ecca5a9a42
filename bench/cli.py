"""`koopline` sub-commands of the benchmark and load tooling: ``koopline loadtest``,
``koopline controller bench`` and ``koopline sim bench`` (heavy imports stay inside the
handlers)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from koopline.simulator.cli import _positive_int, duration


def register(sub: argparse._SubParsersAction, sim: argparse._SubParsersAction) -> None:
    """Add the benchmark commands: top-level ones to `sub`, ``sim bench`` to the `sim` group."""
    _register_loadtest(sub)
    _register_controller(sub)
    _register_sim_bench(sim)


# --- koopline sim bench -----------------------------------------------------------------

def _register_sim_bench(ss: argparse._SubParsersAction) -> None:
    b = ss.add_parser("bench", help="time the training campaign, write bench/results")
    b.add_argument("--trials", type=_positive_int, default=200)
    b.add_argument("--duration", type=duration, default=100.0)
    b.add_argument("--workers", type=_positive_int, default=None)
    b.add_argument("--out", default="bench/results", help="results folder")
    b.set_defaults(func=_sim_bench)

    r = ss.add_parser(
        "robustness", help="closed loop on plant variants, with and without feedback; echo "
        "gateway vs the envelope; write bench/results/robustness.{json,md}")
    r.add_argument("--variants", default=None, help="comma list (default: all)")
    r.add_argument("--trials", default="1,2,3", help="e.g. 1,3")
    r.add_argument("--echo-products", type=_positive_int, default=1000)
    r.add_argument("--duration", type=duration, default=None, help="shorten each trial [s]")
    r.add_argument("--baseline", default=None,
                   help="comma list of variants that also run without supervisor (default: all)")
    r.add_argument("--test-data", default="data/r2r/test",
                   help="dataset folder whose manifest holds the calibrated test trials "
                   "(each run also leaves them in out/robustness-test-trials)")
    r.add_argument("--out", default="bench/results", help="results folder")
    r.set_defaults(func=_robustness)


def _sim_bench(args) -> int:
    from koopline.bench.simulator import run_benchmark

    res = run_benchmark(args.trials, args.duration, args.workers, args.out)
    print(f"generate {res['generate_trials']} trials in {res['generate_s']:.1f} s; "
          f"uncontrolled max deviation {res['uncontrolled_max_dev_um']} um")
    return 0


def _robustness(args) -> int:
    from koopline.bench.robustness import run_benchmark
    from koopline.simulator.cli import trial_list
    from koopline.simulator.variants import plant_variant

    variants = args.variants.split(",") if args.variants else None
    baseline = args.baseline.split(",") if args.baseline else None
    for v in (variants or []) + (baseline or []):
        plant_variant(v)  # a clear error naming the known ones
    doc = run_benchmark(args.out, variants=variants, trials=trial_list(args.trials),
                        echo_products=args.echo_products, duration_s=args.duration,
                        test_data=args.test_data, baseline_variants=baseline)
    print((Path(args.out) / "robustness.md").read_text())
    return 0 if all(t["met"] for t in doc["targets"]) else 1


# --- koopline loadtest ------------------------------------------------------------------

def _register_loadtest(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "loadtest", help="drive a running service at a fixed rate; report latency",
        description="Post realistic product sequences (stage 1, 2, ..., N per product) at a "
        "fixed rate over HTTP and/or gRPC and report p50/p99/max latency, errors and the "
        "achieved rate.  With --spawn it starts `koopline serve` itself (from the current "
        "KOOPLINE_* environment), measures start-up to ready with a cached solver and the "
        "process's RSS after the load, and stops it.")
    p.add_argument("--url", default="http://127.0.0.1:8000", help="service HTTP base URL")
    p.add_argument("--grpc", default="127.0.0.1:50051", help="service gRPC address host:port")
    p.add_argument("--protocols", default="http,grpc", help="comma-separated: http, grpc")
    p.add_argument("--rate", type=float, default=300.0, help="requests per second (default 300)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds per protocol")
    p.add_argument("--warmup", type=float, default=2.0, help="unrecorded seconds before each run")
    p.add_argument("--connections", type=int, default=16, help="HTTP keep-alive connections")
    p.add_argument("--grpc-client", choices=("auto", "native", "python"), default="auto",
                   help="gRPC load generator: the compiled one (C++; needs libgrpc++-dev, "
                   "see `make loadgen`), the Python grpc.aio client, or auto: the "
                   "compiled one where it builds (default)")
    p.add_argument("--dataset", help="Parquet/CSV with the schema's columns (default: the "
                   "bundle's nominal operating point plus noise)")
    p.add_argument("--noise", type=float, default=0.01,
                   help="noise std as a fraction of each input's physical range")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--line-id", default="default")
    p.add_argument("--token-env", default="KOOPLINE_LOADTEST_TOKEN",
                   help="env var holding the bearer token (fallback: first of KOOPLINE_API_TOKENS)")
    p.add_argument("--spawn", action="store_true", help="start and stop `koopline serve` itself")
    p.add_argument("--floor", action="store_true",
                   help="instead of a service, measure the gRPC latency floor: the same load "
                   "(compiled generator) against canned-answer servers, grpcio's Python one "
                   "and a C++ one, on the --grpc address")
    p.add_argument("--serve-pid", type=int, help="pid of the serve process (for rss_mb)")
    p.add_argument("--out", help="write the results JSON here (and a .md next to it)")
    p.add_argument("--max-errors", type=int, default=None,
                   help="exit 1 if more errors than this (CI: 0)")
    p.add_argument("--max-solve-p99-ms", type=float, default=None,
                   help="exit 1 if the solve-time p99 exceeds this (CI: 10)")
    p.set_defaults(func=_loadtest)


def _loadtest(args: argparse.Namespace) -> int:
    from koopline.bench.loadtest import LoadtestConfig, run_loadtest

    token = os.environ.get(args.token_env) or next(
        (t.strip() for t in os.environ.get("KOOPLINE_API_TOKENS", "").split(",") if t.strip()),
        None)
    protocols = [x.strip() for x in args.protocols.split(",") if x.strip()]
    cfg = LoadtestConfig(
        url=args.url, grpc=args.grpc, protocols=protocols, rate_rps=args.rate,
        duration_s=args.duration, warmup_s=args.warmup, connections=args.connections,
        dataset=args.dataset, noise=args.noise, seed=args.seed, line_id=args.line_id,
        token=token, spawn=args.spawn, serve_pid=args.serve_pid, out=args.out,
        grpc_client=args.grpc_client)
    if args.floor:
        from koopline.bench.loadtest import FLOOR_SERVERS, floor_summary, run_floor

        doc = run_floor(cfg)
        print(floor_summary(doc))
        return 0 if all(doc[f"{n}_canned"]["errors"] == 0 for n in FLOOR_SERVERS) else 1
    report = run_loadtest(cfg)
    print(report.summary())
    ok = True
    if args.max_errors is not None and report.total_errors > args.max_errors:
        print(f"FAIL: {report.total_errors} errors > {args.max_errors}")
        ok = False
    if args.max_solve_p99_ms is not None and report.max_solve_p99_ms > args.max_solve_p99_ms:
        print(f"FAIL: solve p99 {report.max_solve_p99_ms:.3f} ms > {args.max_solve_p99_ms} ms")
        ok = False
    return 0 if ok else 1


# --- koopline controller (the feed-forward OCP: service/controller/) -----------------------

def _register_controller(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("controller", help="the feed-forward controller (OCP solvers)")
    csub = p.add_subparsers(dest="controller_command", metavar="COMMAND", required=True)
    b = csub.add_parser(
        "bench", help="solver latency benchmark -> bench/results/solver.json",
        description="Solve the feed-forward OCP on ≥ 1000 disturbance cases with IPOPT "
        "(uncompiled MX), IPOPT (compiled) and the fast path; p50/p99/max and the objective gap "
        "to a multi-start tight-tolerance IPOPT reference.  Uses the registry's active bundle and "
        "the simulator's test trials; --synthetic uses a random R2R-sized model instead.")
    b.add_argument("--model-store", help="bundle registry (default: KOOPLINE_MODEL_STORE or model_store/bundles)")
    b.add_argument("--model-version", help="bundle version (default: the active one)")
    b.add_argument("--data", default="data/r2r/test", help="test dataset directory (dataset.parquet)")
    b.add_argument("--synthetic", action="store_true", help="random model and cases (no bundle/data)")
    b.add_argument("-n", type=int, default=1000, help="number of solves per variant (default 1000)")
    b.add_argument("--config", help="ControllerConfig file (.json/.toml)")
    b.add_argument("--cache-dir", help="compiled-solver cache (default KOOPLINE_SOLVER_CACHE or .cache/solvers)")
    b.add_argument("--out", default="bench/results/solver.json", help="result JSON (a .md is written next to it)")
    b.set_defaults(func=_controller_bench)


def _controller_bench(args: argparse.Namespace) -> int:
    from pathlib import Path

    from koopline.bench.solver import run_solver_bench, write_results
    from koopline.service.controller import ControllerConfig

    if args.n < 1:
        raise ValueError(f"-n must be ≥ 1, got {args.n}")
    cfg = ControllerConfig.load(args.config) if args.config else ControllerConfig()
    if args.synthetic:
        from koopline.bench.synthetic import NOMINAL, r2r_like_schema, synthetic_mean_path

        schema = r2r_like_schema()
        model = _SyntheticBundle(synthetic_mean_path(schema), schema, NOMINAL)
        data = None
    else:
        from koopline.model_store.registry import Registry

        reg = Registry(args.model_store)
        model = reg.open(args.model_version) if args.model_version else reg.open_active()
        data = Path(args.data)
        if not (data / "dataset.parquet").is_file():
            raise ValueError(f"{data}: no dataset.parquet (generate the test trials, or use --synthetic)")
    doc = run_solver_bench(model, n=args.n, dataset_dir=data, config=cfg,
                           cache_dir=Path(args.cache_dir) if args.cache_dir else None)
    js, md = write_results(doc, Path(args.out))
    print(md.read_text())
    print(f"wrote {js} and {md}")
    return 0


class _SyntheticBundle:
    """The parts of a bundle the controller reads, for the synthetic line."""

    def __init__(self, mean_path, schema, nominal_inputs) -> None:
        self.mean_path, self.schema, self.nominal_inputs = mean_path, schema, nominal_inputs
        self.version = "synthetic"
