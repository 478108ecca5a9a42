"""`koopline sim ...`: the simulator's sub-commands (heavy imports stay inside the handlers).

- ``sim generate``: the training campaign as a dataset folder;
- ``sim scenarios``: the three calibrated Γ1-disturbance test trials (uncontrolled);
- ``sim schema``: the R2R stage schema as JSON;
- ``sim plot``: a Fig.-6 style PNG of one trial of a dataset;
- ``sim bench``: time the campaign and write ``bench/results/simulator.{json,md}``;
- ``sim plc``: one test trial behind an OPC UA server, a virtual PLC (``simulator.plc``).
"""

from __future__ import annotations

import argparse
import logging

from koopline.simulator.variants import PLANT_VARIANTS

log = logging.getLogger(__name__)


def _int_at_least(low: int, what: str):
    """An argparse type: an integer >= `low`, refused with a message saying so."""

    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {s!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be {what}, got {v}")
        return v

    return parse


_positive_int = _int_at_least(1, "a positive integer")
_seed = _int_at_least(0, "a non-negative integer")


def duration(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {s!r}") from None
    if not (10.0 <= v <= 3600.0):
        raise argparse.ArgumentTypeError(f"must be between 10 and 3600 s, got {s}")
    return v


def register(sub: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """Add this area's sub-commands to the top-level parser; returns the `sim` group."""
    sim = sub.add_parser("sim", help="R2R plant simulator: datasets, scenarios, plots")
    ss = sim.add_subparsers(dest="sim_command", metavar="SIM_COMMAND", required=True)

    g = ss.add_parser("generate", help="simulate the training campaign into a dataset folder")
    g.add_argument("--out", help="dataset folder (created; default: <datasets>/r2r/train, "
                   "KOOPLINE_DATASETS, else user_data_dir/datasets)")
    g.add_argument("--trials", type=_positive_int, default=200)
    g.add_argument("--duration", type=duration, default=100.0, help="seconds per trial")
    g.add_argument("--seed", type=_seed, default=0)
    g.add_argument("--workers", type=_positive_int, default=None,
                   help="parallel processes (default: available cores)")
    g.set_defaults(func=_generate)

    s = ss.add_parser("scenarios", help="the three 300 s Gamma1-disturbance test trials")
    s.add_argument("--out", help="dataset folder (created; default: <datasets>/r2r/test)")
    s.add_argument("--seed", type=_seed, default=1)
    s.add_argument("--workers", type=_positive_int, default=None)
    s.set_defaults(func=_scenarios)

    sc = ss.add_parser("schema", help="write the R2R stage schema (JSON)")
    sc.add_argument("--out", required=True, help="output file")
    sc.set_defaults(func=_schema)

    p = ss.add_parser("plot", help="plot tensions, pitches and l3-l1 of one trial (PNG)")
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--trial", type=_seed, default=0)
    p.add_argument("--out", required=True, help="PNG file")
    p.set_defaults(func=_plot)

    c = ss.add_parser(
        "closed-loop",
        help="drive the test trials through a running koopline service (case study 2)",
        description="Run the three Gamma1-disturbance test trials with the plant driven by "
        "supervisors: 'none', 'oracle' (plant physics) and 'service' (the koopline service at "
        "--service over HTTP, or --grpc). Writes a results table and Fig. 7/8 style plots.",
    )
    c.add_argument("--service", default=None, help="service base URL, e.g. http://127.0.0.1:8000")
    c.add_argument("--grpc", default=None, metavar="HOST:PORT",
                   help="talk gRPC to this address instead of HTTP")
    c.add_argument("--token", default=None,
                   help="bearer token (default: the settings' KOOPLINE_API_TOKEN, else the "
                   "first of KOOPLINE_API_TOKENS)")
    c.add_argument("--label", default="sdk",
                   help="name of the service's controller in the results (sdk, linear, ...)")
    c.add_argument("--line-id", default="default", help="line id the service serves")
    c.add_argument("--controllers", default=None,
                   help="comma list of none, oracle, service (default: all that apply)")
    c.add_argument("--trials", default="1,2,3", type=trial_list, help="e.g. 1,3")
    c.add_argument("--duration", type=duration, default=None,
                   help="shorten each trial to this many seconds")
    c.add_argument("--cycle", type=_seconds, default=10.0, help="supervisory cycle [s]")
    c.add_argument("--lead", type=_seconds, default=0.5,
                   help="apply a product's set point this long before its sample [s]")
    c.add_argument("--test-data",
                   help="test dataset whose manifest holds the calibrated trials "
                   "(default: <datasets>/r2r/test)")
    c.add_argument("--plant-variant", default="nominal", choices=sorted(PLANT_VARIANTS),
                   help="run on a plant the model never saw (default: the nominal plant)")
    c.add_argument("--out", default="out/closed_loop", help="folder for the table and plots")
    c.add_argument("--results", action="store_true",
                   help="also write bench/results/closed_loop.{json,md} (nominal plant only)")
    c.set_defaults(func=_closed_loop)

    q = ss.add_parser(
        "plc", help="run a test trial behind an OPC UA server (a virtual PLC)",
        description="The R2R plant in real or scaled time behind an OPC UA server: a node per "
        "schema input and quality, product-passed events, writable set points (see "
        "simulator/plc.py).  Basic256Sha256 Sign&Encrypt with a generated certificate and "
        "user/password; --anonymous also offers an unencrypted anonymous endpoint.")
    q.add_argument("--endpoint", default="opc.tcp://127.0.0.1:4840/koopline/plc")
    q.add_argument("--speed", type=float, default=1.0,
                   help="plant seconds per wall second (default 1: real time)")
    q.add_argument("--trial", type=_positive_int, default=1, help="test trial 1..3")
    q.add_argument("--scenarios", default=None,
                   help="JSON file with a list of scenarios (default: the calibrated test trials)")
    q.add_argument("--test-data", default="data/r2r/test",
                   help="test dataset whose manifest holds the calibrated trials")
    q.add_argument("--duration", type=float, default=None, help="stop the line after this "
                   "much plant time [s]")
    q.add_argument("--user", default=None, help="OPC UA user name")
    q.add_argument("--password-file", default=None, help="file holding the user's password")
    q.add_argument("--anonymous", action="store_true",
                   help="also allow unencrypted, anonymous sessions")
    q.add_argument("--certs", default="out/plc-certs", help="server key/certificate folder")
    q.add_argument("--start-when-subscribed", action="store_true",
                   help="keep the line at t=0 until a client subscribes to every stage's events")
    q.add_argument("--record", default=None, help="write the run's report (score, write "
                   "audit) here as JSON when the line stops")
    q.add_argument("--exit-at-end", action="store_true",
                   help="exit when the line stops (default: keep serving until SIGTERM)")
    q.set_defaults(func=_plc)
    return ss


def _plc(args) -> int:
    import asyncio
    import json
    import signal
    from dataclasses import asdict
    from pathlib import Path

    from koopline.simulator.closed_loop import TEST_SEED, calibrated_test_trials
    from koopline.simulator.params import R2RParams
    from koopline.simulator.plc import PlcConfig, VirtualPlc
    from koopline.simulator.scenarios import Scenario

    users = {}
    if args.user:
        if not args.password_file or not Path(args.password_file).is_file():
            raise ValueError("--user needs --password-file naming an existing file")
        users[args.user] = Path(args.password_file).read_text().strip()
    cfg = PlcConfig(endpoint=args.endpoint, speed=args.speed, cert_dir=Path(args.certs),
                    users=users, allow_anonymous=args.anonymous, duration_s=args.duration)
    p = R2RParams()
    if args.scenarios:
        doc = json.loads(Path(args.scenarios).read_text())
        scenarios = [Scenario.from_dict(d) for d in (doc["scenarios"] if isinstance(doc, dict)
                                                     else doc)]
    else:
        scenarios = calibrated_test_trials(p, args.test_data)
    if args.trial > len(scenarios):
        raise ValueError(f"--trial {args.trial}: there are {len(scenarios)} scenarios")
    logging.getLogger("asyncua").setLevel(logging.WARNING)

    async def main() -> None:
        plc = VirtualPlc(cfg, scenarios[args.trial - 1], seed=TEST_SEED, trial=args.trial - 1,
                         params=p, start_when_subscribed=args.start_when_subscribed)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, plc.stop)
        task = asyncio.create_task(plc.run())
        if args.exit_at_end:
            done = asyncio.create_task(plc.finished.wait())
            await asyncio.wait([task, done], return_when=asyncio.FIRST_COMPLETED)
            done.cancel()
            plc.stop()
        await task
        if args.record:
            Path(args.record).write_text(json.dumps(asdict(plc.report), indent=1) + "\n")

    asyncio.run(main())
    return 0


def trial_list(s: str) -> list[int]:
    try:
        out = sorted({int(x) for x in s.split(",") if x.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected trial numbers like 1,2,3, got {s!r}") from None
    if not out or any(not 1 <= t <= 3 for t in out):
        raise argparse.ArgumentTypeError(f"trials are numbered 1..3, got {s!r}")
    return out


def _seconds(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {s!r}") from None
    if not (0 < v <= 600):
        raise argparse.ArgumentTypeError(f"must be in (0, 600] s, got {s}")
    return v


def _closed_loop(args) -> int:
    from pathlib import Path

    from koopline.simulator.closed_loop import (
        ClosedLoopConfig,
        NoSupervisor,
        OracleSupervisor,
        ServiceSupervisor,
        calibrated_test_trials,
    )
    from koopline.simulator.closed_loop_report import compare_and_report
    from koopline.simulator.params import R2RParams

    if args.results and args.plant_variant != "nominal":
        raise ValueError("--results records the nominal plant only; robustness on the plant "
                         "variants is 'koopline sim robustness'")
    has_service = bool(args.service or args.grpc)
    wanted = (args.controllers.split(",") if args.controllers
              else ["none", "oracle"] + (["service"] if has_service else []))
    unknown = [c for c in wanted if c not in ("none", "oracle", "service")]
    if unknown:
        raise ValueError(f"--controllers: unknown {unknown}; use none, oracle, service")
    if "service" in wanted and not has_service:
        raise ValueError("controller 'service' needs --service URL or --grpc HOST:PORT")
    token = args.token or args.settings.client_token()
    test_data = args.test_data or args.settings.r2r_data("test")
    p = R2RParams()
    make = {"none": NoSupervisor, "oracle": lambda: OracleSupervisor(p),
            "service": lambda: ServiceSupervisor.connect(
                args.label, url=args.service, grpc=args.grpc, token=token, line_id=args.line_id)}
    sups = [make[c]() for c in wanted]
    cfg = ClosedLoopConfig(cycle_s=args.cycle, lead_s=args.lead)
    try:
        payload, errors = compare_and_report(
            p, calibrated_test_trials(p, str(test_data)), sups, trials=args.trials, config=cfg,
            duration_s=args.duration, meta={"transport": "grpc" if args.grpc else "http",
                                            "plant_variant": args.plant_variant},
            out_dir=Path(args.out), results_dir=Path("bench/results") if args.results else None,
            progress=args.settings.progress, variant=PLANT_VARIANTS[args.plant_variant])
    finally:
        for s in sups:
            s.close()
    print(payload["markdown"])
    return 1 if errors else 0


def _check_out_dir(path: str | None, settings, part: str):
    from pathlib import Path

    out = Path(path) if path else settings.r2r_data(part)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    return out


def _generate(args) -> int:
    import time

    from koopline.simulator.campaign import run_scenarios
    from koopline.simulator.dataset import write_dataset
    from koopline.simulator.params import R2RParams
    from koopline.simulator.scenarios import training_campaign

    out = _check_out_dir(args.out, args.settings, "train")
    p = R2RParams()
    scenarios = training_campaign(p, args.trials, args.duration, args.seed)
    t0 = time.perf_counter()
    res = run_scenarios(p, scenarios, args.seed, workers=args.workers,
                        progress=args.settings.progress)
    wall = time.perf_counter() - t0
    write_dataset(out, res, p, args.seed, "training", {"simulate_s": round(wall, 2)})
    log.info("wrote %s: %d trials in %.1f s", out, len(res), wall)
    print(f"{out}: {len(res)} trials x {args.duration:g} s simulated in {wall:.1f} s")
    return 0


def _scenarios(args) -> int:
    from dataclasses import asdict

    from koopline.simulator.campaign import disturbance_test_trials, run_scenarios
    from koopline.simulator.dataset import write_dataset
    from koopline.simulator.params import R2RParams

    out = _check_out_dir(args.out, args.settings, "test")
    p = R2RParams()
    scenarios, cal = disturbance_test_trials(p, workers=args.workers)
    res = run_scenarios(p, scenarios, args.seed, workers=args.workers,
                        progress=args.settings.progress)
    write_dataset(out, res, p, args.seed, "test", {"calibration": asdict(cal)})
    from koopline.simulator.dataset import load_dataset

    devs = load_dataset(out).manifest["max_pitch_deviation_um"]
    print(f"{out}: 3 test trials, uncontrolled max |l_k - l1| = "
          + ", ".join(f"{d:.1f}" for d in devs) + " um "
          + f"(Gamma1 amplitudes {', '.join(f'{a:.2f}' for a in cal.amplitude_k)} K)")
    return 0


def _schema(args) -> int:
    from pathlib import Path

    from koopline.simulator.r2r_schema import r2r_schema

    out = Path(args.out)
    if out.is_dir():
        raise ValueError(f"--out {out} is a folder; give a file name")
    out.parent.mkdir(parents=True, exist_ok=True)
    r2r_schema().save(out)
    print(out)
    return 0


def _plot(args) -> int:
    from koopline.simulator.dataset import load_dataset
    from koopline.simulator.plots import plot_trial

    ds = load_dataset(args.dataset)
    out = plot_trial(ds, args.trial, args.out)
    print(out)
    return 0


