"""``koopline loadtest``: drive a running service at a fixed rate, measure latency.

Open-loop load: request i is due at ``t0 + i / rate`` whatever the previous answers did.
Each request is one stage post of a realistic product sequence: products enter at stage 1
and move on to stage k+1 once their stage-k answer came back and a transit time has
passed, so at steady state every stage is posted at the same rate and the service keeps
thousands of products in state.  Measurements are the bundle's nominal operating point
(from ``GET /schema``) plus Gaussian noise, clipped to the physical ranges, or rows of a
dataset with the schema's columns.

Latency is measured by the client from writing the request to reading the whole answer
(end to end over loopback).  Each protocol has, by choice (``http_client``,
``grpc_client``), a compiled generator of :mod:`koopline.bench.loadgen` (HTTP/1.1 on epoll,
gRPC on the C++ callback API: microseconds of client cost per call) or a Python client (a
small keep-alive HTTP/1.1 client on asyncio streams; ``grpc.aio``: a fraction of a
millisecond of CPU and several thread hand-offs per call, on the same cores as the service,
all booked as latency); ``auto`` takes the compiled one where it builds.  Each protocol runs
separately for the duration.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import re
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
from koopline.model_store.provenance import host_text, machine_info, python_speed, timestamp
from koopline.service.contracts import SchemaResponse

__all__ = ["FLOOR_SERVERS", "LoadtestConfig", "LoadtestReport", "ProtocolResult", "idle_wakeup_probe",
           "floor_summary", "run_floor", "run_loadtest", "wakeup_text"]

log = logging.getLogger("koopline.loadtest")

_TRANSIT_S = 0.2  # a product's time between the answer of stage k and its stage-k+1 post


@dataclass(frozen=True)
class LoadtestConfig:
    url: str = "http://127.0.0.1:8000"
    grpc: str = "127.0.0.1:50051"
    protocols: list[str] = field(default_factory=lambda: ["http", "grpc"])
    rate_rps: float = 300.0
    duration_s: float = 60.0
    warmup_s: float = 2.0
    connections: int = 16
    dataset: str | None = None
    noise: float = 0.01
    seed: int = 0
    line_id: str = "default"
    token: str | None = None
    spawn: bool = False
    serve_pid: int | None = None
    out: str | None = None
    grpc_client: str = "auto"  # native | python | auto (native where it builds)
    http_client: str = "auto"  # native | python | auto (native where it builds)
    #: the registry --floor reads the active bundle's schema from (the shipped bundles
    #: are its fallback); None: the user's default registry
    model_store: Path | None = None
    #: the spawned service's log (None: a file in the temporary directory)
    serve_log: Path | None = None
    #: where the compiled load tools are built (None: the user's cache)
    tools_dir: Path | None = None


@dataclass
class ProtocolResult:
    """One protocol's run: latencies in ms (client side, end to end)."""

    protocol: str
    client: str = "python"
    duration_s: float = 0.0
    sent: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    errors: int = 0
    error_samples: list[str] = field(default_factory=list)
    max_lag_ms: float = 0.0
    fallbacks: int = 0
    server_p50_ms: float | None = None
    server_p99_ms: float | None = None

    @property
    def rate_rps(self) -> float:
        """Answered requests per second of the run."""
        return len(self.latencies_ms) / self.duration_s if self.duration_s else 0.0

    def summary(self) -> dict:
        lat = np.asarray(self.latencies_ms) if self.latencies_ms else np.array([math.nan])
        sol = np.asarray(self.solve_ms) if self.solve_ms else np.array([math.nan])
        return {
            "rate_rps": round(self.rate_rps, 1),
            "target_rate_rps": None,
            "duration_s": round(self.duration_s, 2),
            "requests": self.sent,
            "p50_ms": _r(np.percentile(lat, 50)),
            "p99_ms": _r(np.percentile(lat, 99)),
            "max_ms": _r(lat.max()),
            "errors": self.errors,
            "solve_p50_ms": _r(np.percentile(sol, 50)),
            "solve_p99_ms": _r(np.percentile(sol, 99)),
            "solve_max_ms": _r(sol.max()),
            "fallbacks": self.fallbacks,
            "max_schedule_lag_ms": _r(self.max_lag_ms),
            "server_p50_ms_le": self.server_p50_ms,
            "server_p99_ms_le": self.server_p99_ms,
            "error_samples": self.error_samples[:5],
            "client": self.client,
        }


def _r(v: float) -> float | None:
    return round(float(v), 3) if math.isfinite(v) else None


@dataclass
class LoadtestReport:
    results: dict[str, ProtocolResult]
    config: LoadtestConfig
    rss_mb: float | None = None
    ready_s: float | None = None
    model_version: str | None = None
    idle_wakeup: dict | None = None  # idle_wakeup_probe() before the load
    speed_before: dict | None = None  # python_speed() before the load

    @property
    def total_errors(self) -> int:
        return sum(r.errors for r in self.results.values())

    @property
    def max_solve_p99_ms(self) -> float:
        vals = [r.summary()["solve_p99_ms"] for r in self.results.values()]
        vals = [v for v in vals if v is not None]
        return max(vals) if vals else math.inf

    def to_json(self) -> dict:
        doc: dict = {}
        for name, r in self.results.items():
            s = r.summary()
            s["target_rate_rps"] = self.config.rate_rps
            doc[name] = s
        doc.update({
            "rss_mb": self.rss_mb, "ready_s": self.ready_s, "model_version": self.model_version,
            "idle_wakeup": self.idle_wakeup,
            "targets": {"rate_rps": 300, "duration_s": 60, "http_p99_ms": 3.0,
                        "grpc_p99_ms": 3.0, "errors": 0, "rss_mb": 300, "ready_s": 10.0},
            "machine": machine_info(self.speed_before),
            "timestamp": timestamp(),
        })
        return doc

    def summary(self) -> str:
        lines = []
        for name, r in self.results.items():
            s = r.summary()
            lines.append(f"{name:5s} {s['rate_rps']:7.1f} req/s for {s['duration_s']:.1f} s: "
                         f"p50 {s['p50_ms']} ms, p99 {s['p99_ms']} ms, max {s['max_ms']} ms, "
                         f"errors {s['errors']}, solve p99 {s['solve_p99_ms']} ms, "
                         f"server-side p99 ≤ {s['server_p99_ms_le']} ms ({s['client']} client)")
            for e in s["error_samples"]:
                lines.append(f"      error: {e}")
        if self.rss_mb is not None:
            lines.append(f"serve rss {self.rss_mb:.1f} MB")
        if self.ready_s is not None:
            lines.append(f"start-up to ready (cached solver) {self.ready_s:.2f} s")
        if self.idle_wakeup is not None:
            lines.append(wakeup_text(self.idle_wakeup))
        return "\n".join(lines)

    def markdown(self, doc: dict | None = None) -> str:
        """The .md beside the JSON; `doc`: that JSON (:meth:`to_json`), so both tell the same
        time stamp and machine load."""
        doc = doc or self.to_json()
        m = doc["machine"]
        out = ["# Service latency and footprint", "",
               f"`koopline loadtest` against `koopline serve` over loopback, model "
               f"`{self.model_version}`, {host_text(m)}, {doc['timestamp']}.",
               "", "| protocol | client | rate (req/s) | duration (s) | p50 (ms) | p99 (ms) | "
               "max (ms) | errors | solve p99 (ms) | server p99 (ms, bucket ≤) |",
               "|---|---|---|---|---|---|---|---|---|---|"]
        for name in self.results:
            s = doc[name]
            out.append(f"| {name} | {s['client']} | {s['rate_rps']} | {s['duration_s']} | "
                       f"{s['p50_ms']} | {s['p99_ms']} | {s['max_ms']} | {s['errors']} | "
                       f"{s['solve_p99_ms']} | {s['server_p99_ms_le']} |")
        out += ["", "Latencies are client-side, end to end over loopback; the server-side p99 is "
                "the upper bound of the Prometheus bucket holding it.  Host load average (1 min) "
                f"at the end: {m.get('load_average_1m')} on {m['cores']} cores.",
                "", f"RSS of the serve process after the load: {self.rss_mb} MB; start-up to "
                f"ready with a cached compiled solver: {self.ready_s} s.", "",
                *([wakeup_text(self.idle_wakeup) + ".", ""] if self.idle_wakeup else []),
                "Targets: ≥ 300 req/s for ≥ 60 s, p99 ≤ 3 ms (HTTP and gRPC), 0 errors, "
                "RSS ≤ 300 MB, ready ≤ 10 s.  Shared 2-core machines are noisy: rerun on a quiet "
                "one before quoting.", ""]
        return "\n".join(out)




# --------------------------------------------------------------------------------------
# product sequences
# --------------------------------------------------------------------------------------

class ProductSource:
    """Stage inputs (and stage qualities, from a dataset) of product j: a function of j and
    the seed alone, so every run of one configuration (HTTP, gRPC, each floor server) drives
    the same products."""

    def __init__(self, schema_resp: SchemaResponse, cfg: LoadtestConfig) -> None:
        from koopline.model_store.schema import StageSchema

        self.schema = StageSchema.model_validate(schema_resp.schema_)
        self.nominal = schema_resp.nominal_inputs
        self.noise = cfg.noise
        self.seed = cfg.seed
        self.rows: list[dict] | None = None
        if cfg.dataset:
            self.rows = _read_rows(cfg.dataset, self.schema)

    @property
    def n_stages(self) -> int:
        return self.schema.n_stages

    def product(self, j: int) -> dict[int, tuple[dict, dict]]:
        """stage -> (measurements, quality) for product j."""
        out = {}
        row = self.rows[j % len(self.rows)] if self.rows else None
        rng = np.random.default_rng((self.seed, j)) if row is None else None
        for k, st in enumerate(self.schema.stages, start=1):
            if row is not None:
                x = {v.name: float(row[v.name]) for v in st.inputs}
                y = {q.name: float(row[q.name]) for q in st.qualities
                     if q.name in row and row[q.name] is not None and math.isfinite(row[q.name])}
            else:
                x = {}
                for v in st.inputs:
                    lo, hi = v.physical_range
                    val = self.nominal[k][v.name] + rng.normal(0, self.noise * (hi - lo))
                    x[v.name] = float(min(max(val, lo), hi))
                y = {}
            out[k] = (x, y)
        return out


def _read_rows(path: str, schema) -> list[dict]:
    import pyarrow.csv as pcsv
    import pyarrow.parquet as pq

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"dataset {p} does not exist")
    table = pq.read_table(p) if p.suffix in (".parquet", ".pq") else pcsv.read_csv(p)
    need = schema.input_names
    missing = [n for n in need if n not in table.column_names]
    if missing:
        raise ValueError(f"dataset {p} lacks the schema's input columns {missing}")
    cols = [c for c in need + schema.quality_names if c in table.column_names]
    rows = table.select(cols).to_pylist()
    if not rows:
        raise ValueError(f"dataset {p} has no rows")
    return rows


class Sequencer:
    """Which stage post comes next: a due later stage of a product in the line, else a new
    product at stage 1 (thread-safe)."""

    def __init__(self, source: ProductSource, prefix: str) -> None:
        self.source = source
        self.prefix = prefix
        self._lock = threading.Lock()
        self._due: deque[tuple[float, str, int, dict]] = deque()
        self._next = 0

    def next(self, now: float) -> tuple[str, int, dict, dict]:
        with self._lock:
            if self._due and self._due[0][0] <= now:
                _, pid, k, prod = self._due.popleft()
            else:
                j = self._next
                self._next += 1
                pid, k, prod = f"{self.prefix}-{j}", 1, self.source.product(j)
        x, y = prod[k]
        return pid, k, {"x": x, "y": y}, prod

    def done(self, pid: str, k: int, prod: dict, now: float) -> None:
        if k < self.source.n_stages:
            with self._lock:
                self._due.append((now + _TRANSIT_S, pid, k + 1, prod))


def _body(pid: str, item: dict, line_id: str) -> dict:
    b = {"product_id": pid, "line_id": line_id, "measurements": item["x"]}
    if item["y"]:
        b["quality"] = item["y"]
    return b


# --------------------------------------------------------------------------------------
# HTTP: a minimal keep-alive HTTP/1.1 client (low client overhead on a 2-core machine)
# --------------------------------------------------------------------------------------

class _HttpConn:
    def __init__(self, host: str, port: int, headers: bytes) -> None:
        self.host, self.port, self.headers = host, port, headers
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def request(self, path: str, body: bytes) -> tuple[int, bytes]:
        if self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
            sock = self.writer.get_extra_info("socket")
            if sock is not None:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        head = (f"POST {path} HTTP/1.1\r\nHost: {self.host}\r\n".encode() + self.headers
                + f"Content-Length: {len(body)}\r\n\r\n".encode())
        self.writer.write(head + body)
        try:
            raw = await self.reader.readuntil(b"\r\n\r\n")
            status = int(raw[9:12])
            m = re.search(rb"(?i)\r\ncontent-length:\s*(\d+)", raw)
            if m is None:
                raise ValueError("answer without Content-Length")
            data = await self.reader.readexactly(int(m.group(1)))
            if re.search(rb"(?i)\r\nconnection:\s*close", raw):
                self.close()
            return status, data
        except Exception:
            self.close()
            raise

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


def _run_http(cfg: LoadtestConfig, seq: Sequencer, duration: float) -> ProtocolResult:
    import orjson

    u = urlsplit(cfg.url)
    host, port = u.hostname or "127.0.0.1", u.port or 80
    hdr = b"Content-Type: application/json\r\n"
    if cfg.token:
        hdr += f"Authorization: Bearer {cfg.token}\r\n".encode()
    res = ProtocolResult("http")

    async def main() -> None:
        pool: asyncio.Queue[_HttpConn] = asyncio.Queue()
        for _ in range(cfg.connections):
            pool.put_nowait(_HttpConn(host, port, hdr))

        async def one(pid, k, item, prod):
            conn = await pool.get()
            t_send = time.perf_counter()
            try:
                status, data = await conn.request(
                    f"/stages/{k}/measurements", orjson.dumps(_body(pid, item, cfg.line_id)))
                dt = (time.perf_counter() - t_send) * 1e3
                if status != 200:
                    res.errors += 1
                    res.error_samples.append(f"HTTP {status} {data[:200]!r}")
                    return
                doc = orjson.loads(data)
                res.latencies_ms.append(dt)
                if doc["solver"]["status"] != "none":
                    res.solve_ms.append(doc["solver"]["solve_ms"])
                res.fallbacks += bool(doc["fallback"])
                seq.done(pid, k, prod, time.perf_counter())
            except Exception as e:  # noqa: BLE001 - every failure is an error of the run
                res.errors += 1
                res.error_samples.append(f"{type(e).__name__}: {e}")
            finally:
                pool.put_nowait(conn)

        await _fixed_rate(cfg, seq, res, duration, one)
        while not pool.empty():
            pool.get_nowait().close()

    asyncio.run(main())
    return res


# --------------------------------------------------------------------------------------
# gRPC
# --------------------------------------------------------------------------------------

async def open_loop(schedule: list[tuple[float, float]], seq: Sequencer, start
                    ) -> tuple[int, float, float]:
    """Open-loop load over segments of (rate per second, seconds): post i of a segment is
    due at the segment's start + i / rate, whatever the answers' latency; at each due time
    `start(due, due_s, product, stage, item, prod)` gives the post's coroutine (`due`: its
    ``time.perf_counter()``, `due_s`: seconds from the run's start).  Waits for the
    stragglers (30 s at most); returns (posts sent, max schedule lag ms, elapsed s)."""
    tasks: set[asyncio.Task] = set()
    t0 = time.perf_counter()
    seg_start, sent, lag = 0.0, 0, 0.0
    for rate, secs in schedule:
        for i in range(int(secs * rate)):
            due_s = seg_start + i / rate
            due = t0 + due_s
            now = time.perf_counter()
            if due > now:
                await asyncio.sleep(due - now)
                now = time.perf_counter()
            lag = max(lag, (now - due) * 1e3)
            t = asyncio.ensure_future(start(due, due_s, *seq.next(now)))
            tasks.add(t)
            t.add_done_callback(tasks.discard)
            sent += 1
        seg_start += secs
    if tasks:
        await asyncio.wait(tasks, timeout=30)
    return sent, lag, time.perf_counter() - t0


async def _fixed_rate(cfg: LoadtestConfig, seq: Sequencer, res: ProtocolResult,
                      duration: float, one) -> None:
    """Open-loop load: start `one(product, stage, item, prod)` at `cfg.rate_rps` for
    `duration` seconds, whatever the answers' latency, then wait for the stragglers."""
    res.sent, lag, res.duration_s = await open_loop(
        [(cfg.rate_rps, duration)], seq, lambda due, due_s, *post: one(*post))
    res.max_lag_ms = max(res.max_lag_ms, lag)


def _run_grpc(cfg: LoadtestConfig, seq: Sequencer, duration: float) -> ProtocolResult:
    """The gRPC run on one asyncio loop (grpc.aio): one thread, like the HTTP client."""
    import grpc
    from koopline.service.grpc_api.codegen import stubs

    pb2, pb2_grpc = stubs()
    md = (("authorization", f"Bearer {cfg.token}"),) if cfg.token else ()
    res = ProtocolResult("grpc")

    async def main() -> None:
        async with grpc.aio.insecure_channel(cfg.grpc) as channel:
            await asyncio.wait_for(channel.channel_ready(), 10)
            stub = pb2_grpc.QualityControlStub(channel)
            async def one(pid, k, item, prod):
                msg = pb2.MeasurementRequest(stage=k, product_id=pid, line_id=cfg.line_id,
                                             measurements=item["x"], quality=item["y"])
                t_send = time.perf_counter()
                try:
                    r = await stub.PostMeasurements(msg, metadata=md, timeout=10.0)
                except grpc.RpcError as e:
                    res.errors += 1
                    res.error_samples.append(f"{e.code().name}: {e.details()}")
                    return
                res.latencies_ms.append((time.perf_counter() - t_send) * 1e3)
                if r.solver.status != "none":
                    res.solve_ms.append(r.solver.solve_ms)
                res.fallbacks += bool(r.fallback)
                seq.done(pid, k, prod, time.perf_counter())

            await _fixed_rate(cfg, seq, res, duration, one)

    asyncio.run(main())
    return res


def _plan_text(cfg: LoadtestConfig, source: ProductSource, prefix: str, n_products: int,
               proto: str = "grpc") -> str:
    """A compiled generator's plan (see grpc_loadgen.cc): settings, names, products; the
    target is the gRPC address or the HTTP URL's host:port, by `proto`."""
    target = cfg.grpc if proto == "grpc" else _host_port(cfg.url)
    check_plan_words({"line id": cfg.line_id, "token": cfg.token or "", "address": target})
    lines = [f"rate {cfg.rate_rps!r}", f"warmup {cfg.warmup_s!r}", f"duration {cfg.duration_s!r}",
             f"transit {_TRANSIT_S!r}", f"target {target}", f"line {cfg.line_id}",
             f"prefix {prefix}", f"stages {source.n_stages}"]
    if proto == "http":
        lines.append(f"connections {cfg.connections}")
    if cfg.token:
        lines.append(f"token {cfg.token}")
    lines += plan_stage_lines(source)
    lines += [plan_product_line(source, j) for j in range(n_products)]
    lines.append("end")
    return "\n".join(lines) + "\n"


def check_plan_words(values: dict[str, str]) -> None:
    """A compiled generator's plan is white-space separated: refuse values with white space
    (`values`: what -> value)."""
    for what, v in values.items():
        if any(ch.isspace() for ch in v):
            raise ValueError(f"the {what} {v[:4]!r}… contains white space")


def plan_stage_lines(source: ProductSource) -> list[str]:
    """The plan's "inputs"/"qualities" lines: each stage's names, in the products' order."""
    lines = []
    for k, st in enumerate(source.schema.stages, start=1):
        lines.append(" ".join(["inputs", str(k), *st.input_names]))
        lines.append(" ".join(["qualities", str(k), *st.quality_names]))
    return lines


def plan_product_line(source: ProductSource, j: int) -> str:
    """Product j's "product" line: per stage its inputs, then its qualities ("nan": none)."""
    prod = source.product(j)
    vals: list[str] = ["product"]
    for k, st in enumerate(source.schema.stages, start=1):
        x, y = prod[k]
        vals += [repr(float(x[n])) for n in st.input_names]
        vals += [repr(float(y[n])) if n in y else "nan" for n in st.quality_names]
    return " ".join(vals)


def _host_port(url: str) -> str:
    parts = urlsplit(url)
    if parts.scheme != "http" or not parts.hostname:
        raise ValueError(f"the compiled HTTP load generator needs an http://host:port URL, got {url!r}")
    return f"{parts.hostname}:{parts.port or 80}"


def _run_native(cfg: LoadtestConfig, source: ProductSource, prefix: str, exe: Path,
                on_warm, proto: str) -> ProtocolResult:
    """A protocol's run with its compiled generator: the warm-up, `on_warm()`, the measured
    run (same load and sequencing as the Python clients, one process)."""
    res = ProtocolResult(proto, client="native")
    # every request may start a new product: never more products than requests
    n_products = int(math.ceil((cfg.warmup_s + cfg.duration_s) * cfg.rate_rps)) + 1
    plan = _plan_text(cfg, source, prefix, n_products, proto)
    from koopline.bench.loadgen import drive

    out, status = drive(exe, plan, cfg.duration_s + 60, on_warm)
    for line in out.splitlines():
        kind, _, rest = line.partition(" ")
        if kind == "ok":
            lat, solve, fallback = rest.split()
            res.latencies_ms.append(float(lat))
            if float(solve) >= 0:
                res.solve_ms.append(float(solve))
            res.fallbacks += fallback == "1"
        elif kind == "err":
            res.errors += 1
            res.error_samples.append(rest)
        elif kind == "summary":
            sent, elapsed, lag = rest.split()
            res.sent, res.duration_s, res.max_lag_ms = int(sent), float(elapsed), float(lag)
    if res.duration_s == 0:
        raise RuntimeError(f"{exe.name} reported no summary (exit status {status})")
    return res


def _generator(proto: str, choice: str, tools_dir: Path | None) -> Path | None:
    """The compiled generator's path for `proto`, or None for the Python client (``auto``:
    where the compiled one cannot be built, with a warning saying why)."""
    name = {"grpc": "gRPC", "http": "HTTP"}[proto]
    if choice not in ("auto", "native", "python"):
        raise ValueError(f"unknown {name} client {choice!r}; use auto, native or python")
    if choice == "python":
        return None
    from koopline.bench.loadgen import GENERATOR, HTTP_GENERATOR, LoadgenUnavailable, ensure_built

    try:
        return ensure_built(HTTP_GENERATOR if proto == "http" else GENERATOR, tools_dir)
    except LoadgenUnavailable as e:
        if choice == "native":
            raise ValueError(f"--{proto}-client native: {e}") from None
        log.warning("compiled %s load generator unavailable (%s): using the Python client",
                    name, e)
        return None


# --------------------------------------------------------------------------------------
# the floor: the same load against canned-answer servers
# --------------------------------------------------------------------------------------

FLOOR_SERVERS = ("python", "cxx")
_WAKEUP_SAMPLES = 200
_WAKEUP_MAX_GAP_S = 0.02


def idle_wakeup_probe(gap_s: float = 1 / 300, samples: int = _WAKEUP_SAMPLES) -> dict:
    """How long this machine takes to run a thread woken after idling: a thread blocked on
    a socket is sent one byte after ``gap_s`` of sleep (the gap between posts at 300 req/s)
    and stamps the time it runs (``p50_us``/``p99_us``: the delay); and how late the sleep
    itself ends (``sleep_late_*_us``: a timer wake-up).  Every hop of a request (client →
    server → handler → client) pays wake-ups like these; where the host halts idle vCPUs
    they made the same in-process stage post 2.5× slower after 3.3 ms idle than back to
    back (measured before this probe existed, which has not yet run on such a host), so it
    is recorded next to every latency run.  Takes ≈ samples × gap_s."""
    if not (math.isfinite(gap_s) and gap_s >= 0) or samples < 1:
        raise ValueError(f"idle_wakeup_probe: gap_s must be ≥ 0 and samples ≥ 1, got {gap_s}, {samples}")
    ping_a, ping_b = socket.socketpair()
    pong_a, pong_b = socket.socketpair()

    def stamp() -> None:
        while ping_b.recv(1) == b"x":
            pong_b.sendall(time.perf_counter_ns().to_bytes(8, "little"))

    thread = threading.Thread(target=stamp, name="koopline-wakeup-probe", daemon=True)
    thread.start()
    delays, late = [], []
    gap_ns = round(gap_s * 1e9)
    try:
        for i in range(samples + 5):  # the first few warm the path up
            due = time.perf_counter_ns() + gap_ns
            time.sleep(gap_s)
            t0 = time.perf_counter_ns()
            ping_a.sendall(b"x")
            ran = b""
            while len(ran) < 8:
                chunk = pong_a.recv(8 - len(ran))
                if not chunk:
                    raise RuntimeError("idle_wakeup_probe: the probe thread stopped")
                ran += chunk
            if i >= 5:
                delays.append((int.from_bytes(ran, "little") - t0) / 1e3)
                late.append((t0 - due) / 1e3)
    finally:
        ping_a.sendall(b"q")
        thread.join(5.0)
        for s in (ping_a, ping_b, pong_a, pong_b):
            s.close()
    out = {"gap_ms": round(gap_s * 1e3, 2), "samples": samples}
    for key, v in (("", delays), ("sleep_late_", late)):
        out[f"{key}p50_us"] = round(float(np.percentile(v, 50)), 1)
        out[f"{key}p99_us"] = round(float(np.percentile(v, 99)), 1)
    return out


def _run_probe(cfg: LoadtestConfig) -> dict:
    """The probe at the run's gap between posts (at most _WAKEUP_MAX_GAP_S: ≤ 4 s in all)."""
    return idle_wakeup_probe(min(1 / cfg.rate_rps, _WAKEUP_MAX_GAP_S), _WAKEUP_SAMPLES)


def wakeup_text(w: dict) -> str:
    return (f"machine: a thread woken after {w['gap_ms']} ms idle runs after p50 "
            f"{w['p50_us']} µs, p99 {w['p99_us']} µs; the sleep itself ends p50 "
            f"{w['sleep_late_p50_us']} / p99 {w['sleep_late_p99_us']} µs late "
            f"({w['samples']} samples, before the load)")


def run_floor(cfg: LoadtestConfig) -> dict:
    """The gRPC latency floor on this machine: the compiled generator's load (rate, duration,
    the served bundle's product sequences) against two servers that answer every post at
    once with a fixed answer: grpcio's Python asyncio server (what the service's gRPC
    server costs before any work) and a C++ gRPC server (transport and machine alone).
    Writes ``cfg.out`` (JSON and .md) when set; returns the document."""
    from koopline.bench.loadgen import CANNED, LoadgenUnavailable, ensure_built
    from koopline.model_store.registry import SHIPPED_ROOT, Registry
    from koopline.model_store.settings import default_registry_root

    _check_rates(cfg)
    try:
        generator = ensure_built(tools_dir=cfg.tools_dir)
        canned_cxx = ensure_built(CANNED, cfg.tools_dir)
    except LoadgenUnavailable as e:
        raise ValueError(f"--floor needs the compiled gRPC programs: {e}") from None
    bundle = Registry(cfg.model_store or default_registry_root(),
                      shipped=SHIPPED_ROOT).open_active(verify=False)
    schema_resp = SchemaResponse(model_version=bundle.version,
                                 schema_=bundle.schema.model_dump(mode="json"),
                                 nominal_inputs={k: dict(d) for k, d in
                                                 enumerate(bundle.nominal_inputs, start=1)})
    source = ProductSource(schema_resp, cfg)
    doc: dict = {"idle_wakeup": _run_probe(cfg)}
    speed_before = python_speed()
    for name in FLOOR_SERVERS:
        cmd = ([str(canned_cxx), cfg.grpc] if name == "cxx" else
               [sys.executable, "-m", "koopline.bench.loadgen.canned", cfg.grpc])
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            line = proc.stdout.readline().strip()
            if line != "listening":
                proc.wait(10)
                raise RuntimeError(f"canned {name} server did not start: {line} "
                                   f"{proc.stdout.read()[-1000:]}")
            res = _run_native(cfg, source, f"floor{int(time.time())}-{name}", generator,
                              lambda: None, "grpc")
        finally:
            _stop(proc, 10)
        s = res.summary()
        doc[f"{name}_canned"] = {k: s[k] for k in ("rate_rps", "duration_s", "requests", "p50_ms",
                                                   "p99_ms", "max_ms", "errors", "client")}
    doc.update({"target_rate_rps": cfg.rate_rps, "model_version": bundle.version,
                "machine": machine_info(speed_before), "timestamp": timestamp()})
    if cfg.out:
        _write_results(cfg.out, doc, _floor_markdown(doc))
    return doc


def floor_summary(doc: dict) -> str:
    """The floor run's lines for the terminal."""
    lines = []
    for name in FLOOR_SERVERS:
        r = doc[f"{name}_canned"]
        lines.append(f"{name:6s} canned {r['rate_rps']:7.1f} req/s for {r['duration_s']:.1f} s: "
                     f"p50 {r['p50_ms']} ms, p99 {r['p99_ms']} ms, max {r['max_ms']} ms, "
                     f"errors {r['errors']}")
    return "\n".join([*lines, wakeup_text(doc["idle_wakeup"])])


def _floor_markdown(doc: dict) -> str:
    m = doc["machine"]
    rows = ["# gRPC latency floor", "",
            f"The compiled generator's load ({doc['target_rate_rps']} req/s, the product "
            f"sequences of `{doc['model_version']}`) against servers that answer at once with "
            f"a fixed answer; {host_text(m)}, {doc['timestamp']}.", "",
            "| server | rate (req/s) | duration (s) | p50 (ms) | p99 (ms) | max (ms) | errors |",
            "|---|---|---|---|---|---|---|"]
    labels = {"python": "grpcio asyncio server (Python), canned answer",
              "cxx": "gRPC C++ server, canned answer"}
    for name in FLOOR_SERVERS:
        r = doc[f"{name}_canned"]
        rows.append(f"| {labels[name]} | {r['rate_rps']} | {r['duration_s']} | {r['p50_ms']} | "
                    f"{r['p99_ms']} | {r['max_ms']} | {r['errors']} |")
    rows += ["", "What the service's own gRPC latency (`service.json`) adds above the first row "
             "is its work; the first row above the second is grpcio's Python server; the second "
             "is the transport and this machine's thread wake-ups.", "",
             wakeup_text(doc["idle_wakeup"]) + ".", ""]
    return "\n".join(rows)


# --------------------------------------------------------------------------------------
# orchestration
# --------------------------------------------------------------------------------------

def _get(url: str, token: str | None, timeout: float = 5.0):
    import httpx

    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.get(url, headers=headers, timeout=timeout)


_BUCKET = re.compile(r'^(koopline_(?:http|grpc)_request_duration_seconds)_bucket\{(.*)\} (\S+)$', re.M)


def _server_buckets(url: str, proto: str) -> dict[float, float]:
    """Cumulative server-side latency histogram of successful stage posts (le s -> count)."""
    try:
        text = _get(f"{url}/metrics", None).text
    except Exception:  # noqa: BLE001 - metrics are optional for the load test
        return {}
    out: dict[float, float] = {}
    for name, labels, val in _BUCKET.findall(text):
        if proto == "http" and not (name.startswith("koopline_http") and
                                    'route="/stages/{k}/measurements"' in labels and
                                    'status="200"' in labels):
            continue
        if proto == "grpc" and not (name.startswith("koopline_grpc") and 'code="OK"' in labels):
            continue
        le = re.search(r'le="([^"]+)"', labels).group(1)
        key = math.inf if le == "+Inf" else float(le)
        out[key] = out.get(key, 0.0) + float(val)
    return out


def _bucket_quantile(before: dict[float, float], after: dict[float, float], q: float
                     ) -> float | None:
    """Upper bucket bound (ms) below which a fraction q of the run's requests finished."""
    les = sorted(after)
    counts = [after[le] - before.get(le, 0.0) for le in les]
    if not counts or counts[-1] <= 0:
        return None
    for le, c in zip(les, counts, strict=True):
        if c >= q * counts[-1]:
            return le * 1e3 if math.isfinite(le) else None
    return None


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        return None
    return None


def _rss_from_metrics(url: str) -> float | None:
    try:
        text = _get(f"{url}/metrics", None).text
    except Exception:  # noqa: BLE001 - best effort
        return None
    m = re.search(r"^process_resident_memory_bytes (\S+)$", text, re.M)
    return round(float(m.group(1)) / 2**20, 1) if m else None


_READY_TIMEOUT_S = 900.0  # a first start may compile the solver


def _spawn(cfg: LoadtestConfig, settings: dict | None = None):
    """`koopline serve` on the ports and host of the run's URLs (`settings`: more service
    settings by field name; the rest from the environment), access log off; its log appended
    to ``cfg.serve_log``."""
    from koopline.serve_process import ServeProcess

    u = urlsplit(cfg.url)
    log_path = cfg.serve_log or (Path(tempfile.gettempdir())
                                 / f"koopline-loadtest-serve-{os.getpid()}.log")
    return ServeProcess({"http_port": u.port or 8000, "grpc_port": int(cfg.grpc.rsplit(":", 1)[1]),
                         "host": u.hostname, "access_log": False, **(settings or {})},
                        log_path=log_path, append_log=True)


def _stop(proc: subprocess.Popen, grace_s: float) -> None:
    """SIGTERM, then SIGKILL after `grace_s` (nothing if it has exited)."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _write_results(out: str | Path, doc: dict, markdown: str) -> None:
    """`out` (JSON) and the .md next to it."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    out.with_suffix(".md").write_text(markdown)


def _check_rates(cfg: LoadtestConfig) -> None:
    for name, v, positive in (("--rate", cfg.rate_rps, True), ("--duration", cfg.duration_s, True),
                              ("--warmup", cfg.warmup_s, False)):
        if not math.isfinite(v) or (v <= 0 if positive else v < 0):
            raise ValueError(f"{name} must be a finite number {'> 0' if positive else '>= 0'}, "
                             f"got {v}")


def run_loadtest(cfg: LoadtestConfig) -> LoadtestReport:
    """Run the configured load (spawning the service if asked) and write the results."""
    for p in cfg.protocols:
        if p not in ("http", "grpc"):
            raise ValueError(f"unknown protocol {p!r}; use http and/or grpc")
    _check_rates(cfg)
    generators = {p: _generator(p, cfg.http_client if p == "http" else cfg.grpc_client,
                                cfg.tools_dir) for p in cfg.protocols}
    wakeup = _run_probe(cfg)  # before anything runs
    speed_before = python_speed()
    spawned = None
    ready_s = None
    pid = cfg.serve_pid
    try:
        if cfg.spawn:
            # first start compiles (or loads) the solver; the second measures start-up to
            # ready with the cached compiled solver, as a restart in production would
            with _spawn(cfg) as first:
                first.wait_ready(_READY_TIMEOUT_S)
            spawned = _spawn(cfg)
            ready_s = round(spawned.wait_ready(_READY_TIMEOUT_S), 3)
            pid = spawned.pid
        r = _get(f"{cfg.url}/schema", cfg.token)
        if r.status_code != 200:
            raise RuntimeError(f"GET /schema answered {r.status_code}: {r.text[:300]}")
        schema_resp = SchemaResponse.model_validate_json(r.text)
        source = ProductSource(schema_resp, cfg)
        results = {}
        run_id = f"lt{int(time.time())}"
        for proto in cfg.protocols:
            log.info("loadtest %s: %.0f req/s for %.0f s", proto, cfg.rate_rps, cfg.duration_s)
            before: dict[float, float] = {}

            def snapshot(proto: str = proto, before: dict = before) -> None:
                before.update(_server_buckets(cfg.url, proto))

            if generators[proto] is not None:
                res = _run_native(cfg, source, f"{run_id}-{proto}", generators[proto], snapshot,
                                  proto)
            else:
                runner = _run_http if proto == "http" else _run_grpc
                seq = Sequencer(source, f"{run_id}-{proto}")
                if cfg.warmup_s > 0:
                    runner(cfg, seq, cfg.warmup_s)
                snapshot()
                res = runner(cfg, seq, cfg.duration_s)
            after = _server_buckets(cfg.url, proto)
            res.server_p50_ms = _bucket_quantile(before, after, 0.5)
            res.server_p99_ms = _bucket_quantile(before, after, 0.99)
            results[proto] = res
        rss = _rss_mb(pid) if pid else _rss_from_metrics(cfg.url)
        report = LoadtestReport(results, cfg, rss_mb=rss, ready_s=ready_s,
                                model_version=schema_resp.model_version, idle_wakeup=wakeup,
                                speed_before=speed_before)
    finally:
        if spawned is not None:
            spawned.stop(30.0)
    if cfg.out:
        doc = report.to_json()
        _write_results(cfg.out, doc, report.markdown(doc))
    return report

