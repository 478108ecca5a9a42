"""Overload benchmark (benchmarks.md, "overload"): the saturation rate of each protocol, then
twice that rate for 30 s, then normal load, against a real `koopline serve`.

- Saturation search: open-loop product sequences (as `koopline loadtest`) at rising rates
  (x ``step`` from ``start_rps``) for ``probe_s`` seconds each, then a bisection between the
  last rate that held and the first that did not (when ``start_rps`` itself does not hold,
  first down by ``step`` until a rate holds); a rate holds when ≥ 99.9 % of the posts
  are accepted (200) and the accepted ones' p99 is ≤ 10 ms.  The saturation rate is the
  highest rate that held.
- Overload: one continuous run of ``baseline_s`` at the normal rate, ``overload_s`` at twice
  the saturation rate, then ``after_s`` at the normal rate again.  Every post is classified:
  accepted (200), refused (HTTP 503 ``overloaded``/``deadline_exceeded``, gRPC
  ``RESOURCE_EXHAUSTED``), or another error (anything else, including gRPC ``CANCELLED`` by
  the gRPC core's bounded queue, reported apart as ``grpc_core_cancelled``).  Latency is
  measured from the post's scheduled send time (open loop: a client that falls behind books
  its own delay), end to end.
- Recovery: the send time of the last post after the overload that was not accepted within
  the normal latency (2 × the baseline's accepted p99, at least baseline p99 + 1 ms),
  minus the end of the overload (0 when none).

Clients (``client``: ``auto``, ``native`` or ``python``; ``koopline loadtest --overload
--overload-client``).  On 2 cores a Python client's own CPU competes with the server's (the
grpc.aio client "saturated" the service at ~290 req/s where the compiled one held 300 req/s
at p99 3 ms), so each protocol is driven by a compiled generator where it builds
(:mod:`koopline.bench.loadgen`): ``koopline-http-loadgen`` (HTTP/1.1 keep-alive connections,
epoll, one thread; needs only g++) and ``koopline-grpc-loadgen`` (gRPC C++ callback API;
needs the gRPC C++ development packages).  Each run (the warm-up, every probe, the overload
run) is one generator process fed a text plan on stdin: the target, ``connections <n>``
(HTTP connections, or gRPC channels each with a connection of its own), the line, token
and prefix, the stages' names and product lines (product j uses line j mod their number,
at most :data:`PLAN_PRODUCTS`), and the load as ``phase <rate_rps> <duration_s>`` lines,
run one after the other, open loop; it prints ``warm``, waits for ``go``, runs, then prints
one line per post ``post <phase> <due_s> <latency_ms> <outcome> <solve_ms> <fallback>
[detail]`` (outcome: the HTTP status or ``error`` with what happened; ``ok`` or the gRPC
status code name) and ``summary <sent> <elapsed_s> <max_schedule_lag_ms>``; a bad plan
exits with status 2 and a message naming the problem.  ``auto`` falls back to the
project's Python asyncio clients (HTTP/1.1 keep-alive pool; grpc.aio) per protocol, with a
warning; the file records which client each protocol used (``clients``, and ``client`` per
overload run), and the achieved offered rate (``offered_rps``) is what was sent, not what
was asked for.  Run on a quiet machine.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

__all__ = ["CLIENTS", "OverloadConfig", "run_overload"]

log = logging.getLogger("koopline.loadtest")

ACCEPT_FRACTION = 0.999
ACCEPTED_P99_MS = 10.0
TARGETS = {"saturation_rps": 800, "accepted_p99_ms": 10.0, "refused_p99_ms": 2.0,
           "other_errors": 0, "recovery_s": 1.0}
CLIENTS = ("auto", "native", "python")
#: a compiled generator's plan holds at most this many product lines (reused cyclically,
#: each post with a product id of its own): a 30 s overload at thousands of posts per second
#: would otherwise be a plan of tens of MB
PLAN_PRODUCTS = 20_000
_REFUSED_HTTP = ("overloaded", "deadline_exceeded")


@dataclass(frozen=True)
class OverloadConfig:
    url: str = "http://127.0.0.1:8000"
    grpc: str = "127.0.0.1:50051"
    protocols: tuple[str, ...] = ("http", "grpc")
    token: str | None = None
    start_rps: float = 200.0
    max_rps: float = 5000.0
    step: float = 1.5
    bisect: int = 3
    probe_s: float = 5.0
    normal_rps: float = 300.0
    baseline_s: float = 5.0
    overload_s: float = 30.0
    after_s: float = 10.0
    connections: int = 128
    grpc_channels: int = 4  # each its own connection (several serve processes on one port)
    warmup_s: float = 3.0  # unrecorded load at the normal rate before each protocol's search
    saturation_rps: float | None = None  # given: skip the search (e.g. a rerun of the overload)
    seed: int = 0
    line_id: str = "default"
    spawn: bool = False
    out: str | None = None
    client: str = "auto"  # auto | native | python, for both protocols (see the docstring)
    tools_dir: Path | None = None  # where the compiled generators are built (None: the cache)


@dataclass
class Post:
    t_due: float  # s from the run's start
    latency_ms: float
    outcome: str  # accepted | refused | error
    detail: str = ""
    #: of `latency_ms`, the generator's own lateness before it sent the post (the compiled
    #: generators measure it: their wake-up on these cores; None: not measured)
    lag_ms: float | None = None


@dataclass
class Run:
    posts: list[Post] = field(default_factory=list)
    sent: int = 0
    max_lag_ms: float = 0.0


#: one open-loop run: (schedule [(rate per s, seconds), ...], product-id prefix) -> Run
Runner = Callable[[list[tuple[float, float]], str], Run]


async def _drive(schedule: list[tuple[float, float]], seq, one) -> Run:
    """The schedule's posts (open loop), each `one(run, due, due_s, ...)`, into one Run."""
    from koopline.bench.loadtest import open_loop

    run = Run()
    run.sent, run.max_lag_ms, _ = await open_loop(
        schedule, seq, lambda due, due_s, *post: one(run, due, due_s, *post))
    return run


def _http_runner(cfg: OverloadConfig):
    import orjson
    from koopline.bench.loadtest import _body, _HttpConn

    u = urlsplit(cfg.url)
    host, port = u.hostname or "127.0.0.1", u.port or 80
    hdr = b"Content-Type: application/json\r\n"
    if cfg.token:
        hdr += f"Authorization: Bearer {cfg.token}\r\n".encode()

    async def main(schedule, seq) -> Run:
        pool: asyncio.Queue = asyncio.Queue()
        for _ in range(cfg.connections):
            pool.put_nowait(_HttpConn(host, port, hdr))

        async def one(run, due, due_rel, pid, k, item, prod):
            conn = await pool.get()
            try:
                status, data = await conn.request(
                    f"/stages/{k}/measurements", orjson.dumps(_body(pid, item, cfg.line_id)))
                now = time.perf_counter()
                lat = (now - due) * 1e3
                if status == 200:
                    run.posts.append(Post(due_rel, lat, "accepted"))
                    seq.done(pid, k, prod, now)
                    return
                code = ""
                try:
                    code = orjson.loads(data).get("error", "")
                except orjson.JSONDecodeError:
                    pass
                refused = status == 503 and code in _REFUSED_HTTP
                run.posts.append(Post(due_rel, lat, "refused" if refused else "error",
                                      f"HTTP {status} {code}"))
            except Exception as e:  # noqa: BLE001 - every failure is an error of the run
                run.posts.append(Post(due_rel, (time.perf_counter() - due) * 1e3, "error",
                                      f"{type(e).__name__}: {e}"))
            finally:
                pool.put_nowait(conn)

        out = await _drive(schedule, seq, one)
        while not pool.empty():
            pool.get_nowait().close()
        return out

    return main


def _python_runner(main, source) -> Runner:
    """A Python client's coroutine `main(schedule, seq)` as a :data:`Runner`."""
    from koopline.bench.loadtest import Sequencer

    return lambda schedule, prefix: asyncio.run(main(schedule, Sequencer(source, prefix)))


def _grpc_runner(cfg: OverloadConfig):
    import grpc
    from koopline.service.grpc_api.codegen import stubs

    pb2, pb2_grpc = stubs()
    md = (("authorization", f"Bearer {cfg.token}"),) if cfg.token else ()

    async def main(schedule, seq) -> Run:
        # one connection per channel (no shared subchannel pool): with several serve
        # processes on one port (SO_REUSEPORT) the kernel spreads connections, not calls
        channels = [grpc.aio.insecure_channel(cfg.grpc, options=[
            ("grpc.use_local_subchannel_pool", 1), ("grpc.primary_user_agent", f"ch{i}")])
            for i in range(max(1, cfg.grpc_channels))]
        try:
            for ch in channels:
                await asyncio.wait_for(ch.channel_ready(), 10)
            stubs_ = [pb2_grpc.QualityControlStub(ch) for ch in channels]
            turn = [0]

            async def one(run, due, due_rel, pid, k, item, prod):
                msg = pb2.MeasurementRequest(stage=k, product_id=pid, line_id=cfg.line_id,
                                             measurements=item["x"], quality=item["y"])
                turn[0] += 1
                stub = stubs_[turn[0] % len(stubs_)]
                try:
                    await stub.PostMeasurements(msg, metadata=md, timeout=10.0)
                except grpc.RpcError as e:
                    code = e.code()
                    run.posts.append(Post(
                        due_rel, (time.perf_counter() - due) * 1e3,
                        "refused" if code == grpc.StatusCode.RESOURCE_EXHAUSTED else "error",
                        code.name))
                    return
                now = time.perf_counter()
                run.posts.append(Post(due_rel, (now - due) * 1e3, "accepted"))
                seq.done(pid, k, prod, now)

            return await _drive(schedule, seq, one)
        finally:
            for ch in channels:
                await ch.close()

    return main


# --------------------------------------------------------------------------------------
# the compiled generators (koopline.bench.loadgen): one process per run
# --------------------------------------------------------------------------------------

class NativeRunner:
    """A :data:`Runner` driving one protocol's compiled generator (`exe`): per run, one
    process fed a phased plan (see the module docstring), its ``post`` lines classified as
    the Python clients classify their answers."""

    def __init__(self, cfg: OverloadConfig, proto: str, exe: Path, source) -> None:
        from koopline.bench.loadtest import _TRANSIT_S, check_plan_words, plan_stage_lines

        if proto == "http":
            u = urlsplit(cfg.url)
            host, port = u.hostname or "127.0.0.1", u.port or 80
            target = f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
            connections = cfg.connections
        else:
            target, connections = cfg.grpc, max(1, cfg.grpc_channels)
        check_plan_words({"line id": cfg.line_id, "token": cfg.token or "", "address": target})
        self.proto, self.exe, self.source = proto, exe, source
        self._head = [f"target {target}", f"connections {connections}", f"line {cfg.line_id}",
                      f"transit {_TRANSIT_S!r}", f"stages {source.n_stages}",
                      *([f"token {cfg.token}"] if cfg.token else []), *plan_stage_lines(source)]
        self._products: list[str] = []  # product lines, made once, as far as needed

    def plan(self, schedule: list[tuple[float, float]], prefix: str) -> str:
        """The plan of one run of `schedule` (its phases) with product ids `prefix`-j."""
        from koopline.bench.loadtest import plan_product_line

        posts = sum(int(secs * rate) for rate, secs in schedule)
        n = min(posts + 1, PLAN_PRODUCTS)
        while len(self._products) < n:
            self._products.append(plan_product_line(self.source, len(self._products)))
        return "\n".join([*self._head, f"prefix {prefix}",
                          *(f"phase {float(r)!r} {float(secs)!r}" for r, secs in schedule),
                          *self._products[:n], "end"]) + "\n"

    def __call__(self, schedule: list[tuple[float, float]], prefix: str) -> Run:
        plan = self.plan(schedule, prefix)
        timeout = sum(secs for _, secs in schedule) + 30 + 60  # the stragglers' 30 s, slack
        from koopline.bench.loadgen import drive

        out, status = drive(self.exe, plan, timeout)
        run = parse_posts(self.proto, out)
        if run is None:
            raise RuntimeError(f"{self.exe.name} reported no summary (exit status {status})")
        return run


def parse_posts(proto: str, text: str) -> Run | None:
    """A compiled generator's phased output as a Run, every post classified (None: no
    summary line, the run did not finish)."""
    run, summary = Run(), False
    for line in text.splitlines():
        kind, _, rest = line.partition(" ")
        if kind == "summary":
            sent, _, lag = rest.split()
            run.sent, run.max_lag_ms, summary = int(sent), float(lag), True
            continue
        if kind != "post":
            continue
        _phase, due_s, lat, outcome, _solve, _fallback, lag, *detail = rest.split(" ", 7)
        text_ = detail[0] if detail else ""
        if proto == "grpc":
            if outcome == "ok":
                post = Post(float(due_s), float(lat), "accepted")
            else:  # the code name, as the Python client's detail
                post = Post(float(due_s), float(lat),
                            "refused" if outcome == "RESOURCE_EXHAUSTED" else "error", outcome)
        elif outcome == "200":
            post = Post(float(due_s), float(lat), "accepted")
        elif outcome == "error":  # no answer: what happened ("connect: ...", "timeout: ...")
            post = Post(float(due_s), float(lat), "error", text_)
        else:
            refused = outcome == "503" and text_ in _REFUSED_HTTP
            post = Post(float(due_s), float(lat), "refused" if refused else "error",
                        f"HTTP {outcome} {text_}")
        post.lag_ms = float(lag)
        run.posts.append(post)
    return run if summary else None


def make_runner(cfg: OverloadConfig, proto: str, exe: Path | None, source) -> Runner:
    """The protocol's :data:`Runner`: its compiled generator `exe` (from
    :func:`_native_program`), or the Python client where that is None."""
    if exe is not None:
        return NativeRunner(cfg, proto, exe, source)
    return _python_runner(_http_runner(cfg) if proto == "http" else _grpc_runner(cfg), source)


def client_name(exe: Path | None) -> str:
    return "python" if exe is None else "native"


def _native_program(proto: str, choice: str, tools_dir: Path | None) -> Path | None:
    """The protocol's compiled generator, or None for the Python client (``auto``: where the
    compiled one cannot be built, with a warning saying why)."""
    if choice not in CLIENTS:
        raise ValueError(f"unknown client {choice!r}; use one of {', '.join(CLIENTS)}")
    if choice == "python":
        return None
    from koopline.bench.loadgen import GENERATOR, HTTP_GENERATOR, LoadgenUnavailable, ensure_built

    try:
        return ensure_built(HTTP_GENERATOR if proto == "http" else GENERATOR, tools_dir)
    except LoadgenUnavailable as e:
        if choice == "native":
            raise ValueError(f"client native: the compiled {proto} generator: {e}") from None
        log.warning("compiled %s load generator unavailable (%s): using the Python client",
                    proto, e)
        return None


def _p99(values: list[float]) -> float | None:
    return round(float(np.percentile(values, 99)), 3) if values else None


def _holds(run: Run) -> tuple[bool, float, float | None]:
    acc = [p.latency_ms for p in run.posts if p.outcome == "accepted"]
    frac = len(acc) / run.sent if run.sent else 0.0
    p99 = _p99(acc)
    return frac >= ACCEPT_FRACTION and p99 is not None and p99 <= ACCEPTED_P99_MS, frac, p99


#: the saturation search goes no lower than this (req/s): below it the service is broken
MIN_SEARCH_RPS = 20.0


def saturation(cfg: OverloadConfig, runner: Runner, prefix: str) -> tuple[float, list[dict]]:
    """The highest rate that held (see the module docstring) and every probe's figures."""
    probes = []

    def probe(rate: float) -> bool:
        run = runner([(rate, cfg.probe_s)], f"{prefix}-{int(rate)}-{len(probes)}")
        ok, frac, p99 = _holds(run)
        probes.append({"offered_rps": round(rate, 1), "accepted_fraction": round(frac, 5),
                       "accepted_p99_ms": p99, "holds": ok,
                       "max_schedule_lag_ms": round(run.max_lag_ms, 3)})
        log.info("saturation probe %.0f req/s: accepted %.4f, p99 %s ms -> %s", rate, frac,
                 p99, "holds" if ok else "does not hold")
        return ok

    good, bad = 0.0, None
    rate = cfg.start_rps
    while rate <= cfg.max_rps:
        if probe(rate):
            good = rate
            rate *= cfg.step
        else:
            bad = rate
            break
    # the first rate did not hold: down by the same step until one does (or to a floor)
    while good == 0.0 and bad is not None and bad / cfg.step >= MIN_SEARCH_RPS:
        rate = bad / cfg.step
        if probe(rate):
            good = rate
        else:
            bad = rate
    if bad is not None and good > 0:
        for _ in range(cfg.bisect):
            mid = (good + bad) / 2
            if probe(mid):
                good = mid
            else:
                bad = mid
    return round(good, 1), probes


#: "back to normal latency": judged on windows of posts, not on single posts
RECOVERY_WINDOW_S = 1.0
RECOVERY_STEP_S = 0.1


def _offending(p: Post, normal_ms: float | None) -> bool:
    """Not accepted, or slower than the normal latency."""
    return p.outcome != "accepted" or (normal_ms is not None and p.latency_ms > normal_ms)


def recovery_time(after: list, t_end: float, after_s: float, normal_ms: float | None,
                  window_s: float = RECOVERY_WINDOW_S, step_s: float = RECOVERY_STEP_S) -> float:
    """Seconds from the overload's end until latency is back to normal: the due time of the
    last post not accepted, or slower than `normal_ms` (twice the baseline p99), that lies in
    a window of `window_s` (windows start every `step_s`) which is itself not normal (a post
    not accepted, or its p99 above `normal_ms`).  Windows, not single posts: at the baseline
    itself 1 % of posts exceed its p99 and a few exceed twice it, so the last slow post of a
    normal load is no sign that it has not recovered (that figure is kept as
    ``last_slow_post_s``).  `after`: the posts due after the overload, in order of due time."""
    last = None
    n = max(int(round((after_s - window_s) / step_s)), 0)
    for i in range(n + 1):
        lo = t_end + i * step_s
        w = [p for p in after if lo <= p.t_due < lo + window_s]
        if not w:
            continue
        lat = [p.latency_ms for p in w]
        if any(p.outcome != "accepted" for p in w) or (
                normal_ms is not None and float(np.percentile(lat, 99)) > normal_ms):
            worst = max(p.t_due for p in w if _offending(p, normal_ms))
            last = worst if last is None else max(last, worst)
    return 0.0 if last is None else round(max(0.0, last - t_end), 3)


def overload_run(cfg: OverloadConfig, runner: Runner, prefix: str, sat_rps: float,
                 client: str = "python") -> dict:
    over = 2 * sat_rps
    schedule = [(cfg.normal_rps, cfg.baseline_s), (over, cfg.overload_s),
                (cfg.normal_rps, cfg.after_s)]
    run = runner(schedule, prefix)
    t_over, t_end = cfg.baseline_s, cfg.baseline_s + cfg.overload_s
    base = [p.latency_ms for p in run.posts if p.t_due < t_over and p.outcome == "accepted"]
    in_over = [p for p in run.posts if t_over <= p.t_due < t_end]
    after = sorted((p for p in run.posts if p.t_due >= t_end), key=lambda p: p.t_due)
    base_p99 = _p99(base)
    normal_ms = None if base_p99 is None else max(2 * base_p99, base_p99 + 1.0)
    bad_after = [p for p in after if _offending(p, normal_ms)]
    recovery = recovery_time(after, t_end, cfg.after_s, normal_ms)
    acc = [p.latency_ms for p in in_over if p.outcome == "accepted"]
    ref = [p.latency_ms for p in in_over if p.outcome == "refused"]
    # the generator's own lateness (its wake-up on the cores it shares with the server),
    # where it measured it: the figures from the send beside those from the due time
    lags = [p.lag_ms for p in in_over if p.lag_ms is not None]
    ref_sent = [p.latency_ms - p.lag_ms for p in in_over
                if p.outcome == "refused" and p.lag_ms is not None]
    errors = [p for p in in_over if p.outcome == "error"]
    details: dict[str, int] = {}
    for p in errors:
        details[p.detail.split(":", 1)[0]] = details.get(p.detail.split(":", 1)[0], 0) + 1
    sent_over = int(over * cfg.overload_s)
    return {
        "offered_rps": round(len(in_over) / cfg.overload_s, 1),
        "target_offered_rps": round(over, 1),
        "duration_s": cfg.overload_s,
        "sent": sent_over,
        "accepted": len(acc), "refused": len(ref), "other_errors": len(errors),
        "other_error_kinds": details,
        "grpc_core_cancelled": details.get("CANCELLED", 0),
        "accepted_p50_ms": round(float(np.percentile(acc, 50)), 3) if acc else None,
        "accepted_p99_ms": _p99(acc),
        "refused_p99_ms": _p99(ref),
        "client_lag_p99_ms": _p99(lags),
        "refused_p99_from_send_ms": _p99(ref_sent),
        "recovery_s": recovery,
        "normal": {"rate_rps": cfg.normal_rps, "baseline_accepted_p99_ms": base_p99,
                   "normal_latency_ms": None if normal_ms is None else round(normal_ms, 3),
                   "after_posts": len(after), "after_not_normal": len(bad_after),
                   "last_slow_post_s": round(max(0.0, bad_after[-1].t_due - t_end), 3)
                   if bad_after else None,
                   "recovery_window_s": RECOVERY_WINDOW_S,
                   "after_errors": sum(p.outcome != "accepted" for p in after)},
        "max_schedule_lag_ms": round(run.max_lag_ms, 3),
        "client": client,
    }


def run_overload(cfg: OverloadConfig) -> dict:
    """Saturation and overload per protocol (spawning `koopline serve` if asked)."""
    from koopline.bench.loadtest import (
        LoadtestConfig,
        ProductSource,
        _get,
        _spawn,
        _write_results,
    )
    from koopline.model_store.provenance import machine_info, python_speed, timestamp
    from koopline.service.contracts import SchemaResponse

    for p in cfg.protocols:
        if p not in ("http", "grpc"):
            raise ValueError(f"unknown protocol {p!r}; use http and/or grpc")
    for name in ("start_rps", "max_rps", "probe_s", "normal_rps", "baseline_s", "overload_s",
                 "after_s"):
        v = getattr(cfg, name)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {v}")
    if not cfg.step > 1:
        raise ValueError(f"step must be > 1, got {cfg.step}")
    # the compiled generators are built (or found missing) before anything starts
    programs = {proto: _native_program(proto, cfg.client, cfg.tools_dir)
                for proto in cfg.protocols}
    clients = {proto: client_name(exe) for proto, exe in programs.items()}
    lt = LoadtestConfig(url=cfg.url, grpc=cfg.grpc, token=cfg.token, seed=cfg.seed,
                        line_id=cfg.line_id)
    speed_before = python_speed()
    spawned = None
    try:
        if cfg.spawn:
            spawned = _spawn(lt)
            spawned.wait_ready(900.0)
        r = _get(f"{cfg.url}/schema", cfg.token)
        if r.status_code != 200:
            raise RuntimeError(f"GET /schema answered {r.status_code}: {r.text[:300]}")
        schema = SchemaResponse.model_validate_json(r.text)
        source = ProductSource(schema, lt)
        run_id = f"ov{int(time.time())}"
        sat, over, probes = {}, {}, {}
        for proto in cfg.protocols:
            runner = make_runner(cfg, proto, programs[proto], source)
            log.info("overload %s: %s client", proto, clients[proto])
            if cfg.warmup_s > 0:
                runner([(cfg.normal_rps, cfg.warmup_s)], f"{run_id}-{proto}-w")
            if cfg.saturation_rps is not None:
                sat[proto], probes[proto] = cfg.saturation_rps, []
            else:
                sat[proto], probes[proto] = saturation(cfg, runner, f"{run_id}-{proto}-s")
            if sat[proto] <= 0:
                log.warning("%s: not even %.0f req/s held; the overload run is skipped",
                            proto, cfg.start_rps)
                continue
            over[proto] = overload_run(cfg, runner, f"{run_id}-{proto}-o", sat[proto],
                                       clients[proto])
        refused = _refused_metrics(cfg.url)
    finally:
        if spawned is not None:
            spawned.stop()
    doc = {"saturation_rps": sat, "overload": over, "probes": probes, "clients": clients,
           "server_refused_total": refused,
           "criteria": {"accepted_fraction": ACCEPT_FRACTION, "accepted_p99_ms": ACCEPTED_P99_MS},
           "targets": TARGETS,
           "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.__dict__.items()
                      if k not in ("token", "out")},
           "model_version": schema.model_version, "machine": machine_info(speed_before),
           "timestamp": timestamp()}
    if cfg.out:
        _write_results(cfg.out, doc, markdown(doc))
    return doc


def _refused_metrics(url: str) -> dict[str, float]:
    """``koopline_refused_total`` by protocol and reason, as the server counted them."""
    import httpx

    try:
        text = httpx.get(f"{url}/metrics", timeout=5).text
    except httpx.HTTPError:
        return {}
    out = {}
    for line in text.splitlines():
        if line.startswith("koopline_refused_total{"):
            labels, _, value = line.rpartition(" ")
            out[labels[len("koopline_refused_total"):]] = float(value)
    return out


def _or_dash(v) -> str:
    return "-" if v is None else str(v)


def markdown(doc: dict) -> str:
    from koopline.model_store.provenance import host_text

    m = doc["machine"]
    lines = ["# Overload", "",
             f"`koopline loadtest --overload` against `koopline serve` over loopback, model "
             f"`{doc['model_version']}`, {host_text(m)}, "
             f"{doc['timestamp']}.", "",
             "| protocol | saturation (req/s) | offered (req/s) | accepted | refused | other "
             "errors | accepted p99 (ms) | refused p99 (ms) | refused p99 from the send (ms) "
             "| generator's lateness p99 (ms) | recovery (s) | client |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for proto, sat in doc["saturation_rps"].items():
        o = doc["overload"].get(proto, {})
        lines.append(f"| {proto} | {sat} | {o.get('offered_rps')} | {o.get('accepted')} | "
                     f"{o.get('refused')} | {o.get('other_errors')} | {o.get('accepted_p99_ms')} "
                     f"| {o.get('refused_p99_ms')} | {_or_dash(o.get('refused_p99_from_send_ms'))} "
                     f"| {_or_dash(o.get('client_lag_p99_ms'))} | {o.get('recovery_s')} "
                     f"| {o.get('client')} |")
    clients = doc.get("clients", {})
    names = {"native": "the compiled generator", "python": "the Python asyncio client"}
    used = "; ".join(f"{proto}: {names.get(c, c)}" for proto, c in clients.items())
    lines += ["", "Saturation: the highest offered rate with ≥ 99.9 % of posts accepted and "
              "accepted p99 ≤ 10 ms; then twice that rate for the overload.  Latency from each "
              "post's scheduled send time, end to end.  Clients: "
              f"{used or 'not recorded'} (on the same cores as the server; a Python client's "
              "own CPU competes with it).  Recovery: from the overload's end until every 1 s "
              "window of posts (stepping 0.1 s) has all posts accepted and its p99 within twice "
              "the baseline p99 (the last single post that slow is `last_slow_post_s`).  From "
              "the send: less each post's own lateness in the generator (due time to send; "
              "the compiled generators measure it, '-' where not measured).",
              f"Targets: {json.dumps(doc['targets'])}.  Rerun on a quiet machine before "
              "quoting.", ""]
    return "\n".join(lines)
