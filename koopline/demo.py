"""`koopline demo`: the main job, end to end on this machine.

Starts the control service as its own processes (one serving the SDK bundle, one the
linear stream-of-variation bundle, both from the model registry), runs the simulator's
closed-loop client against them over HTTP on the three Γ1-disturbance test trials, next to
"no control" and the physics oracle, prints the results table, writes the Fig. 7/8 style
plots, and stops the services.  With ``--full`` it first regenerates the datasets and
retrains the reference bundles (into a registry under the output folder, so the shipped
bundles stay untouched).

This is an edge script (like the tests): it may import every area.  The plant still only
talks to the service over its API.
"""

from __future__ import annotations

import argparse
import json
import logging
import secrets
import subprocess
import sys
from contextlib import ExitStack, contextmanager
from pathlib import Path

from koopline.serve_process import ServeProcess
from koopline.simulator.cli import duration, trial_list

log = logging.getLogger("koopline.demo")

def register(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("demo", help="closed loop simulator <-> service on the shipped model")
    d.add_argument("--full", action="store_true",
                   help="regenerate the data and retrain the bundles first")
    d.add_argument("--out", type=Path, default=Path("out/demo"), help="table, plots, logs")
    d.add_argument("--trials", default="1,2,3", type=trial_list,
                   help="test trials to run, e.g. 1,3")
    d.add_argument("--duration", type=duration, default=None, help="shorten each trial [s]")
    d.add_argument("--grpc", action="store_true", help="drive the services over gRPC")
    d.add_argument("--results", action="store_true",
                   help="also write bench/results/closed_loop.{json,md}")
    d.set_defaults(func=run)


def r2r_line_config(chamber_setpoints: bool = False) -> dict:
    """The line config entry (``koopline serve --line-config``, see service/README.md) of
    the simulated R2R line: how its actuators follow a command (``lag_s``; the chambers lag
    τ_c = 30 s, so the feed-forward plans each product with the chamber temperatures it will
    meet and leaves the chamber set points alone, the tension set points do the work)."""
    from koopline.simulator.r2r_schema import actuator_lags

    return {"lag_s": actuator_lags(chamber_setpoints)}


def write_r2r_line_config(path: Path, lines: dict[str, dict] | None = None) -> Path:
    """A line config file for the R2R line: `lines` (line id -> extra entries, e.g. feedback)
    each with :func:`r2r_line_config`, and ``*`` (every other line) with it alone."""
    entry = r2r_line_config()
    doc = {"lines": {"*": entry, **{lid: {**entry, **extra} for lid, extra in (lines or {}).items()}}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


@contextmanager
def running_service(label: str, version: str, store: Path, log_dir: Path, token: str, *,
                    line_config: Path | None = None, **settings):
    """A `koopline serve` of bundle `version` on free loopback ports taking bearer `token`
    (and an admin token of its own), with `line_config` (default: the R2R line's, written
    into `log_dir`) and further ServiceSettings `settings`; stopped on exit."""
    if line_config is None:
        line_config = write_r2r_line_config(log_dir / f"lines-{label}.json")
    with ServeProcess({"model_store": store, "model_version": version, "api_tokens": [token],
                       "admin_token": "admin-" + secrets.token_hex(16), "access_log": False,
                       "line_config": line_config, **settings},
                      log_path=log_dir / f"service-{label}.log") as svc:
        ready_s = svc.wait_ready()
        log.info("service %s (%s) ready in %.1f s at %s", label, version, ready_s, svc.url)
        yield svc


def _sh(*args: str) -> None:
    cmd = [sys.executable, "-m", "koopline", *args]
    log.info("$ koopline %s", " ".join(args))
    subprocess.run(cmd, check=True)


def _bundles(store: Path, shipped: bool) -> dict[str, str]:
    """kind -> version to serve: the active bundle for its kind, else the newest of a kind
    (the user's registry `store`, then the shipped bundles)."""
    from koopline.model_store.registry import SHIPPED_ROOT, Registry

    reg = Registry(store, shipped=SHIPPED_ROOT if shipped else None)
    active = reg.active_version()
    out: dict[str, str] = {}
    # newest last, the active bundle after everything: later entries win
    for b in sorted(reg.list(), key=lambda b: (b.version == active, b.created or "")):
        if b.kind:
            out[b.kind] = b.version
    return out


def run(args) -> int:
    from koopline.simulator.closed_loop import (
        ClosedLoopConfig,
        NoSupervisor,
        OracleSupervisor,
        ServiceSupervisor,
        calibrated_test_trials,
    )
    from koopline.simulator.closed_loop_report import compare_and_report
    from koopline.simulator.params import R2RParams

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    settings = args.settings
    store = settings.model_store
    test_dir = settings.r2r_data("test")
    if args.full:
        data = out / "data"
        store = out / "bundles"
        test_dir = data / "test"
        _sh("sim", "generate", "--out", str(data / "train"))
        _sh("sim", "scenarios", "--out", str(test_dir))
        _sh("model", "train-reference", "--registry", str(store), "--train", str(data / "train"),
            "--test", str(test_dir), "--results", str(out))
    bundles = _bundles(store, settings.shipped_bundles)
    missing = [k for k in ("sdk", "linear") if k not in bundles]
    if missing:
        raise ValueError(f"the registry {store} has no bundle of kind {missing}; run "
                         "`make demo-full` (or `koopline model train-reference`)")

    p = R2RParams()
    scenarios = calibrated_test_trials(p, str(test_dir))
    cfg = ClosedLoopConfig()
    sups = [NoSupervisor(), OracleSupervisor(p)]
    with ExitStack() as stack:
        for kind in ("sdk", "linear"):
            token = "demo-" + secrets.token_hex(16)
            svc = stack.enter_context(running_service(kind, bundles[kind], store, out, token))
            sup = (ServiceSupervisor.connect(kind, grpc=svc.grpc, token=token) if args.grpc
                   else ServiceSupervisor.connect(kind, url=svc.url, token=token))
            stack.callback(sup.close)
            sups.append(sup)
        payload, errors = compare_and_report(
            p, scenarios, sups, trials=args.trials, config=cfg, duration_s=args.duration,
            meta={"transport": "grpc" if args.grpc else "http", "bundles": bundles},
            out_dir=out, results_dir=Path("bench/results") if args.results else None,
            progress=settings.progress)
    print(payload["markdown"])
    print(f"plots: {out / 'closed_loop_deviation.png'}, {out / 'closed_loop_actuators.png'}")
    if errors:
        log.error("%d requests failed; see %s", errors, out / "closed_loop.json")
    return 1 if errors else 0
