"""`koopline` sub-commands of the benchmark and load tooling: ``koopline loadtest``,
``koopline controller bench`` and ``koopline sim bench`` (heavy imports stay inside the
handlers)."""

from __future__ import annotations

import argparse
from pathlib import Path

from koopline.simulator.cli import _positive_int, duration


def register(sub: argparse._SubParsersAction, sim: argparse._SubParsersAction) -> None:
    """Add the benchmark commands: top-level ones to `sub`, ``sim bench`` to the `sim` group."""
    _register_loadtest(sub)
    _register_controller(sub)
    _register_sim_bench(sim)
    _register_opcua(sim)


# --- koopline sim closed-loop-opcua -------------------------------------------------------

def _register_opcua(ss: argparse._SubParsersAction) -> None:
    from koopline.simulator.cli import trial_list

    b = ss.add_parser(
        "closed-loop-opcua", help="the test trials over OPC UA: sim plc <-> gateway <-> serve",
        description="Run each test trial with the plant behind `koopline sim plc`, "
        "`koopline gateway` between it and a `koopline serve` of the shipped SDK bundle (and "
        "once without the gateway: controller none); score from the plant side and compare "
        "with bench/results/closed_loop.json.")
    b.add_argument("--trials", default="1,2,3", type=trial_list)
    b.add_argument("--speed", type=float, default=2.0,
                   help="plant seconds per wall second of the controlled runs")
    b.add_argument("--duration", type=duration, default=None, help="shorten each trial [s]")
    b.add_argument("--grpc", action="store_true", help="the gateway posts over gRPC")
    b.add_argument("--test-data", default="data/r2r/test")
    b.add_argument("--out", default="out/closed_loop_opcua", help="logs, records, results")
    b.add_argument("--results", action="store_true",
                   help="also write bench/results/closed_loop_opcua.{json,md}")
    b.add_argument("--reuse-none", action="store_true",
                   help="reuse complete `none` PLC records of an earlier run in --out (the "
                   "uncontrolled plant does not depend on the gateway)")
    b.set_defaults(func=_opcua)


def _opcua(args) -> int:
    from pathlib import Path

    from koopline.bench.opcua_loop import run_benchmark

    payload = run_benchmark(trials=args.trials, speed=args.speed, out=Path(args.out),
                            results=Path("bench/results") if args.results else None,
                            duration_s=args.duration, test_data=args.test_data, grpc=args.grpc,
                            reuse_none=args.reuse_none)
    print(payload["markdown"])
    ok = payload["failed_posts"] == 0 and payload["late_or_wrong_writes"] == 0
    return 0 if ok else 1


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
    r.add_argument("--test-data",
                   help="dataset folder whose manifest holds the calibrated test trials "
                   "(default: <datasets>/r2r/test; each run also leaves them in "
                   "out/robustness-test-trials)")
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
    st = args.settings
    doc = run_benchmark(args.out, store=st.model_store, shipped=st.shipped_bundles,
                        variants=variants, trials=trial_list(args.trials),
                        echo_products=args.echo_products, duration_s=args.duration,
                        test_data=str(args.test_data or st.r2r_data("test")),
                        baseline_variants=baseline)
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
    p.add_argument("--http-client", choices=("auto", "native", "python"), default="auto",
                   help="HTTP load generator: the compiled one (C++, epoll; needs g++), the "
                   "Python asyncio client, or auto: the compiled one where it builds (default)")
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
    p.add_argument("--token", help="bearer token (default: the settings' KOOPLINE_API_TOKEN, "
                   "else the first of KOOPLINE_API_TOKENS)")
    p.add_argument("--spawn", action="store_true", help="start and stop `koopline serve` itself")
    p.add_argument("--floor", action="store_true",
                   help="instead of a service, measure the gRPC latency floor: the same load "
                   "(compiled generator) against canned-answer servers, grpcio's Python one "
                   "and a C++ one, on the --grpc address")
    p.add_argument("--overload", action="store_true",
                   help="instead: the overload benchmark (benchmarks.md): the saturation rate "
                   "of each protocol, then twice that rate for --overload-s, then normal load "
                   "(--rate); writes --out (bench/results/overload.json)")
    p.add_argument("--overload-s", type=float, default=30.0,
                   help="--overload: seconds at twice the saturation rate (default 30)")
    p.add_argument("--probe-s", type=float, default=5.0,
                   help="--overload: seconds per rate of the saturation search (default 5)")
    p.add_argument("--start-rate", type=float, default=200.0,
                   help="--overload: first rate of the saturation search (default 200)")
    p.add_argument("--baseline-s", type=float, default=5.0,
                   help="--overload: seconds of normal load before the overload (default 5)")
    p.add_argument("--after-s", type=float, default=10.0,
                   help="--overload: seconds of normal load after it (default 10)")
    p.add_argument("--saturation", type=float, default=None,
                   help="--overload: take this saturation rate instead of searching for it")
    p.add_argument("--overload-client", choices=("auto", "native", "python"), default="auto",
                   help="--overload: load generators of both protocols: the compiled ones "
                   "(HTTP: needs g++; gRPC: libgrpc++-dev, see `make loadgen`), the Python "
                   "asyncio clients, or auto: the compiled one of each protocol where it "
                   "builds (default); the result file records which ran")
    p.add_argument("--serve-pid", type=int, help="pid of the serve process (for rss_mb)")
    p.add_argument("--out", help="write the results JSON here (and a .md next to it)")
    p.add_argument("--max-errors", type=int, default=None,
                   help="exit 1 if more errors than this (CI: 0)")
    p.add_argument("--max-solve-p99-ms", type=float, default=None,
                   help="exit 1 if the solve-time p99 exceeds this (CI: 10)")
    p.set_defaults(func=_loadtest)


def _loadtest(args: argparse.Namespace) -> int:
    from koopline.bench.loadtest import LoadtestConfig, run_loadtest

    settings = args.settings
    token = args.token or settings.client_token()
    protocols = [x.strip() for x in args.protocols.split(",") if x.strip()]
    cfg = LoadtestConfig(
        url=args.url, grpc=args.grpc, protocols=protocols, rate_rps=args.rate,
        duration_s=args.duration, warmup_s=args.warmup, connections=args.connections,
        dataset=args.dataset, noise=args.noise, seed=args.seed, line_id=args.line_id,
        token=token, spawn=args.spawn,
        serve_pid=args.serve_pid, out=args.out, grpc_client=args.grpc_client,
        http_client=args.http_client,
        model_store=settings.model_store, serve_log=settings.loadtest_serve_log,
        tools_dir=settings.tools_dir)
    if args.overload:
        return _overload(args, token, protocols)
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


def _overload(args: argparse.Namespace, token: str | None, protocols: list[str]) -> int:
    from koopline.bench.overload import OverloadConfig, markdown, run_overload

    cfg = OverloadConfig(url=args.url, grpc=args.grpc, protocols=tuple(protocols), token=token,
                         start_rps=args.start_rate, probe_s=args.probe_s, normal_rps=args.rate,
                         overload_s=args.overload_s, saturation_rps=args.saturation,
                         baseline_s=args.baseline_s, after_s=args.after_s,
                         warmup_s=args.warmup, seed=args.seed, line_id=args.line_id,
                         spawn=args.spawn, out=args.out, client=args.overload_client,
                         tools_dir=args.settings.tools_dir)
    doc = run_overload(cfg)
    print(markdown(doc))
    return 0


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
    b.add_argument("--model-store", help="bundle registry (default: KOOPLINE_MODEL_STORE, else "
                   "the user's; the shipped bundles are the fallback)")
    b.add_argument("--model-version", help="bundle version (default: the active one)")
    b.add_argument("--data",
                   help="disturbance cases: a dataset directory or .parquet/.csv file of the served "
                   "line (default: the R2R test trials, <datasets>/r2r/test)")
    b.add_argument("--synthetic", action="store_true", help="random model and cases (no bundle/data)")
    b.add_argument("-n", type=int, default=1000, help="number of solves per variant (default 1000)")
    b.add_argument("--config", help="ControllerConfig file (.json/.toml)")
    b.add_argument("--cache-dir", help="compiled-solver cache (default: KOOPLINE_SOLVER_CACHE, "
                   "else user_cache_dir('koopline')/solvers)")
    b.add_argument("--out", default="bench/results/solver.json", help="result JSON (a .md is written next to it)")
    b.set_defaults(func=_controller_bench)
    sc = csub.add_parser(
        "scaling", help="scaling benchmark -> bench/results/scaling.json",
        description="Fast-path solve time on synthetic R2R-like lines of --stages stages x "
        "--latent latent sizes (random mean paths), and the bytes the in-process store holds "
        "per product posted through the real engine.")
    sc.add_argument("--stages", default="3,6,10", help="comma-separated stage counts")
    sc.add_argument("--latent", default="40,80,160", help="comma-separated latent sizes")
    sc.add_argument("-n", type=int, default=1000, help="solves per line (default 1000)")
    sc.add_argument("--products", type=int, default=2000,
                    help="products posted for the memory figure (default 2000)")
    sc.add_argument("--cache-dir", help="compiled-solver cache (default KOOPLINE_SOLVER_CACHE or .cache/solvers)")
    sc.add_argument("--throughput", action="store_true",
                    help="also the service's saturation rate with 1 and 2 serve processes on one "
                    "port (SO_REUSEPORT, state in Redis: KOOPLINE_REDIS_URL), started here from "
                    "the KOOPLINE_* environment")
    sc.add_argument("--url", default="http://127.0.0.1:8000", help="--throughput: HTTP address")
    sc.add_argument("--grpc", default="127.0.0.1:50051", help="--throughput: gRPC address")
    sc.add_argument("--probe-s", type=float, default=5.0,
                    help="--throughput: seconds per rate of the saturation search")
    sc.add_argument("--out", default="bench/results/scaling.json")
    sc.set_defaults(func=_controller_scaling)


def _int_list(text: str, name: str, least: int) -> list[int]:
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"{name}: comma-separated whole numbers, got {text!r}") from None
    if not out or min(out) < least:
        raise ValueError(f"{name}: every value must be ≥ {least}, got {text!r}")
    return out


def _controller_scaling(args: argparse.Namespace) -> int:
    from pathlib import Path

    from koopline.bench.scaling import markdown, run_scaling, write

    if args.n < 1 or args.products < 1:
        raise ValueError("-n and --products must be ≥ 1")
    throughput = None
    if args.throughput:  # the serve processes' own settings: their token and Redis
        from koopline.service.settings import ServiceSettings

        serve = ServiceSettings()
        tokens = serve.api_token_values()
        throughput = {"url": args.url, "grpc": args.grpc, "token": tokens[0] if tokens else None,
                      "probe_s": args.probe_s, "redis_url": serve.redis_url}
    doc = run_scaling(stages=_int_list(args.stages, "--stages", 2),
                      latents=_int_list(args.latent, "--latent", 1), n=args.n,
                      products=args.products, throughput=throughput,
                      cache_dir=Path(args.cache_dir) if args.cache_dir else None)
    js, md = write(doc, Path(args.out))
    print(markdown(doc))
    print(f"wrote {js} and {md}")
    return 0


def _controller_bench(args: argparse.Namespace) -> int:
    from pathlib import Path

    from koopline.bench.solver import run_solver_bench, write_results
    from koopline.service.controller import ControllerConfig

    if args.n < 1:
        raise ValueError(f"-n must be ≥ 1, got {args.n}")
    cfg = ControllerConfig.load(args.config) if args.config else ControllerConfig()
    if args.synthetic:
        from koopline.bench.synthetic import (
            NOMINAL,
            SyntheticBundle,
            r2r_like_schema,
            synthetic_mean_path,
        )

        schema = r2r_like_schema()
        model = SyntheticBundle(synthetic_mean_path(schema), schema, NOMINAL)
        data = None
    else:
        from koopline.model_store.registry import SHIPPED_ROOT, Registry

        reg = Registry(args.model_store or args.settings.model_store,
                       shipped=SHIPPED_ROOT if args.settings.shipped_bundles else None)
        model = reg.open(args.model_version) if args.model_version else reg.open_active()
        from koopline.model_store.dataset import find_data_file

        data = Path(args.data) if args.data else args.settings.r2r_data("test")
        find_data_file(data)  # a clear error before the solvers are built
    doc = run_solver_bench(model, n=args.n, dataset_dir=data, config=cfg,
                           cache_dir=Path(args.cache_dir or args.settings.solver_cache),
                           progress=args.settings.progress)
    js, md = write_results(doc, Path(args.out))
    print(md.read_text())
    print(f"wrote {js} and {md}")
    return 0

