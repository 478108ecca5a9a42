"""The closed loop over OPC UA: ``koopline sim plc`` <-> ``koopline gateway`` <-> ``koopline
serve``, each a real process (``koopline bench opcua`` writes
``bench/results/closed_loop_opcua.{json,md}``).

Per test trial and controller: a PLC process runs the trial in scaled time (the same plant,
scenario and random streams as the in-process closed loop's trial), and for ``sdk`` a
gateway process connects it to the service (the shipped SDK bundle).  The plant side
scores the trial (per-product l2−l1, l3−l1 from its own samples) and audits every set-point
write against its product tracking (late: the product had passed; wrong: another product
was due first); the gateway's metrics give the failed posts and its late drops.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import httpx
import numpy as np

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
TAG_MAP = ROOT / "gateway" / "r2r_tags.toml"
USER = "koopline-gateway"

__all__ = ["GatewayProcess", "PlcProcess", "Secrets", "free_port", "run_benchmark"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class Secrets:
    """The OPC UA user's password and the service token, in files only their owner reads."""

    password_file: Path
    token_file: Path
    token: str

    @classmethod
    def create(cls, folder: Path, token: str | None = None) -> Secrets:
        folder.mkdir(parents=True, exist_ok=True)
        pw, tok = folder / "opcua-password", folder / "service-token"
        token = token or "gw-" + secrets.token_hex(16)
        for f, v in ((pw, secrets.token_urlsafe(18)), (tok, token)):
            f.write_text(v)
            f.chmod(0o600)
        return cls(pw, tok, token)


class _Child:
    """A `python -m koopline ...` child with its log in a file."""

    def __init__(self, name: str, args: list[str], log_dir: Path, env: dict | None = None):
        log_dir.mkdir(parents=True, exist_ok=True)
        self.log_path = log_dir / f"{name}.log"
        self._log = open(self.log_path, "ab")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "koopline", *args], cwd=ROOT,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                                     stdout=self._log, stderr=subprocess.STDOUT)
        self.name = name

    def logs(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL: the process dies mid-work."""
        if self.alive():
            self.proc.kill()
            self.proc.wait(10)

    def stop(self, timeout: float = 30.0) -> int:
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._log.close()
        return self.proc.returncode

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout)


class PlcProcess(_Child):
    """``koopline sim plc`` on a free port."""

    def __init__(self, log_dir: Path, *, trial: int, secrets_: Secrets, speed: float,
                 scenarios: Path | None = None, duration_s: float | None = None,
                 record: Path | None = None, start_when_subscribed: bool = True,
                 port: int | None = None, exit_at_end: bool = True, certs: Path | None = None,
                 name: str | None = None):
        self.port = port or free_port()
        self.url = f"opc.tcp://127.0.0.1:{self.port}/koopline/plc"
        self.record = record
        args = ["sim", "plc", "--endpoint", self.url, "--speed", str(speed), "--trial", str(trial),
                "--user", USER, "--password-file", str(secrets_.password_file),
                "--certs", str(certs or log_dir / "plc-certs")]
        if scenarios:
            args += ["--scenarios", str(scenarios)]
        if duration_s:
            args += ["--duration", str(duration_s)]
        if record:
            args += ["--record", str(record)]
        if start_when_subscribed:
            args.append("--start-when-subscribed")
        if exit_at_end:
            args.append("--exit-at-end")
        super().__init__(name or f"plc-{self.port}", args, log_dir)

    def wait_listening(self, timeout: float = 120.0) -> float:
        """Seconds until the OPC UA port accepts connections (the server init is slow)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if not self.alive():
                raise RuntimeError(f"PLC exited with {self.proc.returncode}:\n{self.logs()}")
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return time.monotonic() - t0
            time.sleep(0.2)
        raise TimeoutError(f"PLC not listening after {timeout} s:\n{self.logs()}")

    def report(self) -> dict:
        return json.loads(self.record.read_text())


class GatewayProcess(_Child):
    """``koopline gateway`` with its metrics/health port."""

    def __init__(self, log_dir: Path, *, opcua: str, service_url: str, secrets_: Secrets,
                 tag_map: Path = TAG_MAP, grpc: str | None = None, hold_s: float | None = None,
                 extra: list[str] | None = None, name: str | None = None):
        self.health_port = free_port()
        self.base = f"http://127.0.0.1:{self.health_port}"
        args = ["gateway", "--opcua", opcua, "--map", str(tag_map), "--service", service_url,
                "--user", USER, "--password-file", str(secrets_.password_file),
                "--token-file", str(secrets_.token_file), "--certs", str(log_dir / "gw-certs"),
                "--health-port", str(self.health_port)]
        if grpc:
            args += ["--grpc", grpc]
        if hold_s is not None:
            args += ["--hold", str(hold_s)]
        super().__init__(name or f"gateway-{self.health_port}", args + (extra or []), log_dir)

    def health(self) -> tuple[int, dict]:
        try:
            r = httpx.get(self.base + "/healthz", timeout=2.0)
            return r.status_code, r.json()
        except httpx.HTTPError:
            return 0, {}

    def wait_healthy(self, timeout: float = 120.0) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if not self.alive():
                raise RuntimeError(f"gateway exited with {self.proc.returncode}:\n{self.logs()}")
            if self.health()[0] == 200:
                return
            time.sleep(0.2)
        raise TimeoutError(f"gateway not healthy after {timeout} s:\n{self.logs()}")

    def metric(self, name: str) -> float:
        """One counter of :meth:`metrics` (0 while the endpoint is not up yet)."""
        try:
            return self.metrics().get(name, 0.0)
        except httpx.HTTPError:
            return 0.0

    def metrics(self) -> dict[str, float]:
        """The gateway's own counters, label sets summed: name -> value."""
        from prometheus_client.parser import text_string_to_metric_families

        out: dict[str, float] = {}
        text = httpx.get(self.base + "/metrics", timeout=5.0).text
        for fam in text_string_to_metric_families(text):
            for s in fam.samples:
                key = s.name if not s.labels else s.name + "{" + ",".join(
                    f"{k}={v}" for k, v in sorted(s.labels.items()) if k != "le") + "}"
                if s.name.endswith("_bucket"):
                    continue
                out[key] = out.get(key, 0.0) + s.value
                if s.labels:
                    out[s.name] = out.get(s.name, 0.0) + s.value
        return out


def _trial_row(trial: int, controller: str, report: dict) -> dict:
    s = report["summary"]
    leads = sorted(report.get("leads_s") or [0.0])
    return {"trial": trial, "controller": controller, **s,
            "write_lead_s": {"min": leads[0], "p01": leads[len(leads) // 100],
                             "p50": leads[len(leads) // 2]},
            "writes": report["writes"], "late_writes": report["late_writes"],
            "wrong_writes": report["wrong_writes"], "refused_writes": report["refused_writes"],
            "plc_max_lag_s": round(report["max_lag_s"], 3)}


def run_one(trial: int, controller: str, *, out: Path, scenarios: Path, speed: float,
            secrets_: Secrets, service_url: str | None, duration_s: float | None = None,
            grpc: str | None = None, reuse: bool = False) -> tuple[dict, dict]:
    """One trial under `controller` (``none``: the PLC alone; ``sdk``: with the gateway and
    the service).  Returns (trial row, gateway metrics)."""
    record = out / f"plc-trial{trial}-{controller}.json"
    if reuse and record.is_file():
        rep = json.loads(record.read_text())
        if rep.get("plant_time_s", 0) >= (duration_s or 300.0) - 1e-6:
            log.info("trial %d %s: the PLC record of an earlier run (%s) reused", trial,
                     controller, rep["started"])
            return _trial_row(trial, controller, rep), {}
    plc = PlcProcess(out / "logs", trial=trial, secrets_=secrets_, speed=speed,
                     scenarios=scenarios, duration_s=duration_s, record=record,
                     start_when_subscribed=controller != "none", certs=out / "plc-certs",
                     name=f"plc-trial{trial}-{controller}")
    gw = None
    metrics: dict = {}
    try:
        plc.wait_listening()
        if controller != "none":
            gw = GatewayProcess(out / "logs", opcua=plc.url, service_url=service_url,
                                secrets_=secrets_, grpc=grpc,
                                name=f"gateway-trial{trial}-{controller}")
        plan = (duration_s or 300.0) / speed
        rc = plc.wait(timeout=plan * 4 + 180)
        if rc != 0:
            raise RuntimeError(f"PLC exited with {rc}:\n{plc.logs()[-3000:]}")
        if gw is not None:
            metrics = gw.metrics()
    finally:
        if gw is not None:
            gw.stop()
        plc.stop()
    return _trial_row(trial, controller, plc.report()), metrics


def _http_reference(path: Path) -> dict[tuple[int, str], float]:
    if not path.is_file():
        return {}
    doc = json.loads(path.read_text())
    return {(t["trial"], t["controller"]): t["max_dev_um"] for t in doc["trials"]}


_SERVICE_COUNTERS = ("koopline_fallbacks_total", "koopline_deadline_misses_total")


def _service_counters(url: str) -> dict[str, float]:
    """The service's fallback and deadline-miss counters (label sets summed): a fallback
    holds the planning base for its product, so a trial's figure depends on how many there
    were (a loaded host misses solve deadlines)."""
    from prometheus_client.parser import text_string_to_metric_families

    out = dict.fromkeys(_SERVICE_COUNTERS, 0.0)
    try:
        text = httpx.get(url + "/metrics", timeout=5.0).text
    except httpx.HTTPError:
        return out
    for fam in text_string_to_metric_families(text):
        for smp in fam.samples:
            if smp.name in out:
                out[smp.name] += smp.value
    return out


def in_process(trial: int, scenario: dict, *, url: str, token: str, record: Path,
               duration_s: float | None, config, line_id: str) -> dict:
    """The trial in process (the simulator's own HTTP closed loop under `config`)
    against the same service on line `line_id`, compared product by product with the OPC UA
    run's PLC `record`.  Each such loop posts to a line of its own, so it never moves the
    service state (feedback, max_step) of the gateway's line, and every line sees the trials
    in the same order (the reference's line saw trial 1, 2, 3)."""
    from koopline.simulator.closed_loop import TEST_SEED, ServiceSupervisor, run_trial
    from koopline.simulator.params import R2RParams
    from koopline.simulator.scenarios import Scenario

    before = _service_counters(url)["koopline_fallbacks_total"]
    sup = ServiceSupervisor.connect("sdk", url=url, token=token, line_id=line_id)
    try:
        o = run_trial(R2RParams(), Scenario.from_dict(scenario), sup, seed=TEST_SEED,
                      trial=trial - 1, config=config, duration_s=duration_s)
    finally:
        sup.close()
    fallbacks = _service_counters(url)["koopline_fallbacks_total"] - before
    opc = {r["product_id"]: r for r in json.loads(record.read_text())["products"]}
    gaps = [abs(opc[r["product_id"]][q] - r[q]) for r in o.products if r["product_id"] in opc
            for q in ("dev2_um", "dev3_um")]
    s = o.summary()
    return {"max_dev_um": s["max_dev_um"], "rms_dev_um": s["rms_dev_um"],
            "fallbacks": fallbacks, "max_product_gap_um": max(gaps, default=float("nan")),
            "rms_product_gap_um": float(np.sqrt(np.mean(np.square(gaps)))) if gaps
            else float("nan"), "products_compared": len(gaps) // 2, "line_id": line_id}


def same_cadence_in_process(trial: int, scenario: dict, *, url: str, token: str,
                            record: Path, duration_s: float | None,
                            line_id: str = "same-cadence") -> dict:
    """:func:`in_process` at the gateway's cadence and with the PLC's rule (a post per
    sample in the step it is taken, each set point in force from the first step at which
    the product tracking forecasts its product within ``lead_s``: ``ClosedLoopConfig(
    cycle_s=0.1, track_arrival=True)``): what the OPC UA path itself adds (nothing, product
    by product, when no solve fell back) against what the cadence does to the HTTP loop
    (a 10 s cycle posts batches with the readings of the cycle)."""
    from koopline.simulator.closed_loop import ClosedLoopConfig

    return in_process(trial, scenario, url=url, token=token, record=record,
                      duration_s=duration_s, config=ClosedLoopConfig(
                          cycle_s=0.1, track_arrival=True), line_id=line_id)


def http_loop_in_process(trial: int, scenario: dict, *, url: str, token: str, record: Path,
                         duration_s: float | None, line_id: str = "http-reference") -> dict:
    """:func:`in_process` exactly as ``closed_loop.json`` is made (``ClosedLoopConfig()``:
    a 10 s cycle): the reference rerun now, on the code and service of this run."""
    from koopline.simulator.closed_loop import ClosedLoopConfig

    return in_process(trial, scenario, url=url, token=token, record=record,
                      duration_s=duration_s, config=ClosedLoopConfig(), line_id=line_id)


def run_benchmark(*, trials: list[int], speed: float, out: Path, results: Path | None,
                  none_speed: float = 10.0,
                  duration_s: float | None = None, test_data: str = "data/r2r/test",
                  grpc: bool = False, reuse_none: bool = False) -> dict:
    """Every trial under ``none`` and ``sdk``; the payload of closed_loop_opcua.json."""
    from koopline.model_store.provenance import machine_info, timestamp
    from koopline.simulator.closed_loop import calibrated_test_trials
    from koopline.simulator.params import R2RParams

    from koopline.demo import _bundles, running_service

    out.mkdir(parents=True, exist_ok=True)
    scen_file = out / "scenarios.json"
    p = R2RParams()
    # the calibration of an earlier run in `out` (a manifest like a test dataset's) is reused
    have = (out / "manifest.json").is_file()
    scen = [s.to_dict() for s in calibrated_test_trials(p, str(out) if have else test_data)]
    scen_file.write_text(json.dumps(scen, indent=1))
    (out / "manifest.json").write_text(json.dumps({"parameters": asdict(p), "scenarios": scen}))
    store = ROOT / "model_store" / "bundles"
    version = _bundles(store, True)["sdk"]
    rows, gateway = [], {}
    t_start = time.monotonic()
    token = "gw-" + secrets.token_hex(16)
    # the R2R line's config (its lagging chambers) as in the HTTP closed loop (koopline demo)
    with running_service("sdk", version, store, out / "logs", token) as svc:
        sec = Secrets.create(out / "secrets", token=token)
        for trial in trials:
            for controller in ("sdk", "none"):
                # the uncontrolled plant takes no inputs: its speed cannot change its outcome
                before = _service_counters(svc.url)
                row, m = run_one(trial, controller, out=out, scenarios=scen_file,
                                 speed=none_speed if controller == "none" else speed,
                                 secrets_=sec, service_url=svc.url, duration_s=duration_s,
                                 grpc=svc.grpc if grpc else None,
                                 reuse=reuse_none and controller == "none")
                after = _service_counters(svc.url)
                if controller != "none":
                    row["service"] = {k.removeprefix("koopline_").removesuffix("_total"):
                                      after[k] - before[k] for k in _SERVICE_COUNTERS}
                    rec = out / f"plc-trial{trial}-{controller}.json"
                    row["same_cadence_in_process"] = same_cadence_in_process(
                        trial, scen[trial - 1], url=svc.url, token=token, record=rec,
                        duration_s=duration_s)
                    row["http_loop_now"] = http_loop_in_process(
                        trial, scen[trial - 1], url=svc.url, token=token, record=rec,
                        duration_s=duration_s)
                if m:
                    row["gateway"] = {k: m.get(f"koopline_gateway_{k}_total", 0.0) for k in (
                        "posts", "failed_posts", "late_drops", "skipped", "reconnects",
                        "readback_mismatch", "superseded")}
                    row["gateway"]["writes"] = m.get("koopline_gateway_setpoint_writes_total", 0)
                    row["gateway"]["post_latency_mean_ms"] = 1e3 * m.get(
                        "koopline_gateway_post_latency_seconds_sum", 0) / max(
                        1, m.get("koopline_gateway_post_latency_seconds_count", 0))
                    gateway[trial] = row["gateway"]
                log.info("trial %d %s: max %.2f um", trial, controller, row["max_dev_um"])
                rows.append(row)
    ref = _http_reference(ROOT / "bench" / "results" / "closed_loop.json")
    for r in rows:
        http = ref.get((r["trial"], r["controller"]))
        if http is not None and duration_s is None:
            r["http_max_dev_um"] = http
            r["delta_vs_http_um"] = r["max_dev_um"] - http
    sdk = [r for r in rows if r["controller"] == "sdk"]
    payload = {
        "trials": rows,
        "failed_posts": int(sum(g["failed_posts"] for g in gateway.values())),
        "late_or_wrong_writes": int(sum(r["late_writes"] + r["wrong_writes"] for r in sdk)),
        "late_drops": int(sum(g["late_drops"] for g in gateway.values())),
        "within_1um_of_http": all(abs(r.get("delta_vs_http_um", float("inf"))) <= 1.0
                                  for r in sdk),
        "config": {"speed": speed, "none_speed": none_speed, "duration_s": duration_s, "transport": "grpc" if grpc
                   else "http", "model_version": version, "trials": trials,
                   "none_records_reused": reuse_none,
                   "wall_s": round(time.monotonic() - t_start, 1)},
        "machine": machine_info(), "timestamp": timestamp(),
    }
    md = markdown(payload)
    for d in [out] + ([results] if results else []):
        d.mkdir(parents=True, exist_ok=True)
        (d / "closed_loop_opcua.json").write_text(json.dumps(payload, indent=2) + "\n")
        (d / "closed_loop_opcua.md").write_text(md)
    payload["markdown"] = md
    return payload


def markdown(payload: dict) -> str:
    lines = ["# Closed loop over OPC UA: sim plc <-> gateway <-> serve", "",
             "| trial | controller | max dev [µm] | RMS dev [µm] | HTTP loop max [µm] | Δ [µm] "
             "| HTTP loop rerun now: max [µm] (per-product gap RMS / max) "
             "| in process, same cadence: max [µm] (largest per-product gap) "
             "| writes | late | wrong |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in payload["trials"]:
        http = r.get("http_max_dev_um")
        delta = r.get("delta_vs_http_um")
        same = r.get("same_cadence_in_process")
        same = "" if same is None else (f"{same['max_dev_um']:.2f} "
                                        f"({same['max_product_gap_um']:.3f})")
        now = r.get("http_loop_now")
        now = "" if now is None else (f"{now['max_dev_um']:.2f} ({now['rms_product_gap_um']:.2f}"
                                      f" / {now['max_product_gap_um']:.2f})")
        lines.append(f"| {r['trial']} | {r['controller']} | {r['max_dev_um']:.2f} | "
                     f"{r['rms_dev_um']:.2f} | {'' if http is None else f'{http:.2f}'} | "
                     f"{'' if delta is None else f'{delta:+.2f}'} | {now} | {same} | "
                     f"{r['writes']} | {r['late_writes']} | {r['wrong_writes']} |")
    c, m = payload["config"], payload["machine"]
    svc = [r["service"] for r in payload["trials"] if r.get("service")]
    lines += ["", f"Failed posts: {payload['failed_posts']}; service fallbacks (a solve that "
              f"failed or missed its deadline holds the planning base) "
              f"{int(sum(s['fallbacks'] for s in svc))}, deadline misses "
              f"{int(sum(s['deadline_misses'] for s in svc))}; late or wrong-product writes "
              f"(plant-side audit): {payload['late_or_wrong_writes']}; commands the gateway "
              f"dropped as late: {payload['late_drops']}; every SDK trial within 1 µm of the "
              f"HTTP closed loop: {payload['within_1um_of_http']}.",
              f"Plant at {c['speed']}x real time, posts over {c['transport']}, "
              f"bundle {c['model_version']}; machine: {m['cores']} cores, {m['cpu_model']}; "
              f"{payload['timestamp']}.", ""]
    return "\n".join(lines)
