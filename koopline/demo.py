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
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

import httpx

from koopline.simulator.cli import duration, trial_list

log = logging.getLogger("koopline.demo")

ROOT = Path(__file__).resolve().parents[1]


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


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServiceProcess:
    """A `koopline serve` child process on free loopback ports."""

    def __init__(self, label: str, version: str, store: Path, log_dir: Path,
                 extra_env: dict[str, str] | None = None):
        self.label, self.version = label, version
        self.http_port, self.grpc_port = _free_port(), _free_port()
        self.token = "demo-" + secrets.token_hex(16)
        self.admin = "admin-" + secrets.token_hex(16)
        env = dict(os.environ,
                   KOOPLINE_MODEL_STORE=str(store), KOOPLINE_MODEL_VERSION=version,
                   KOOPLINE_HTTP_PORT=str(self.http_port), KOOPLINE_GRPC_PORT=str(self.grpc_port),
                   KOOPLINE_API_TOKENS=self.token, KOOPLINE_ADMIN_TOKEN=self.admin,
                   KOOPLINE_ACCESS_LOG="false", **(extra_env or {}))
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = log_dir / f"service-{label}.log"
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "koopline", "serve"], env=env,
                                     cwd=ROOT, stdout=self._log, stderr=subprocess.STDOUT)
        self.url = f"http://127.0.0.1:{self.http_port}"
        self.grpc = f"127.0.0.1:{self.grpc_port}"

    def wait_ready(self, timeout_s: float = 300.0) -> float:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if self.proc.poll() is not None:
                raise RuntimeError(f"service '{self.label}' exited with {self.proc.returncode}; "
                                   f"see {self.log_path}")
            try:
                r = httpx.get(self.url + "/readyz", timeout=1.0)
                if r.status_code == 200 and r.json().get("ready"):
                    return time.monotonic() - t0
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise RuntimeError(f"service '{self.label}' not ready after {timeout_s:.0f} s; "
                           f"see {self.log_path}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()


@contextmanager
def running_service(label: str, version: str, store: Path, log_dir: Path,
                    extra_env: dict[str, str] | None = None):
    svc = ServiceProcess(label, version, store, log_dir, extra_env)
    try:
        ready_s = svc.wait_ready()
        log.info("service %s (%s) ready in %.1f s at %s", label, version, ready_s, svc.url)
        yield svc
    finally:
        svc.stop()


def _sh(*args: str) -> None:
    cmd = [sys.executable, "-m", "koopline", *args]
    log.info("$ koopline %s", " ".join(args))
    subprocess.run(cmd, cwd=ROOT, check=True)


def _bundles(store: Path) -> dict[str, str]:
    """kind -> version to serve: the active bundle for its kind, else the newest of a kind."""
    from koopline.model_store.registry import Registry

    reg = Registry(store)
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
    store = Path(os.environ.get("KOOPLINE_MODEL_STORE") or ROOT / "model_store" / "bundles")
    test_dir = ROOT / "data" / "r2r" / "test"
    if args.full:
        data = out / "data"
        store = out / "bundles"
        test_dir = data / "test"
        _sh("sim", "generate", "--out", str(data / "train"))
        _sh("sim", "scenarios", "--out", str(test_dir))
        _sh("model", "train-reference", "--registry", str(store), "--train", str(data / "train"),
            "--test", str(test_dir), "--results", str(out))
    bundles = _bundles(store)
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
            svc = stack.enter_context(running_service(kind, bundles[kind], store, out))
            sup = (ServiceSupervisor.connect(kind, grpc=svc.grpc, token=svc.token) if args.grpc
                   else ServiceSupervisor.connect(kind, url=svc.url, token=svc.token))
            stack.callback(sup.close)
            sups.append(sup)
        payload, errors = compare_and_report(
            p, scenarios, sups, trials=args.trials, config=cfg, duration_s=args.duration,
            meta={"transport": "grpc" if args.grpc else "http", "bundles": bundles},
            out_dir=out, results_dir=ROOT / "bench" / "results" if args.results else None)
    print(payload["markdown"])
    print(f"plots: {out / 'closed_loop_deviation.png'}, {out / 'closed_loop_actuators.png'}")
    if errors:
        log.error("%d requests failed; see %s", errors, out / "closed_loop.json")
    return 1 if errors else 0
