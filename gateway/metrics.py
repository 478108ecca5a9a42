"""The gateway's own Prometheus metrics and its health/metrics HTTP endpoint."""

from __future__ import annotations

import asyncio
import json
import logging

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

log = logging.getLogger("koopline.gateway")

__all__ = ["GatewayMetrics", "serve_health"]


class GatewayMetrics:
    """Counters of one gateway process (a registry of its own)."""

    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        p = "koopline_gateway_"
        self.passes = Counter(p + "product_passes", "product-passed events received", ["stage"],
                              registry=r)
        self.posts = Counter(p + "posts", "stage posts to the service by outcome (ok, "
                             "unavailable = retried or given up, refused)", ["stage", "outcome"],
                             registry=r)
        self.failed_posts = Counter(p + "failed_posts", "stage posts given up (window closed "
                                    "or refused)", registry=r)
        self.post_latency = Histogram(
            p + "post_latency_seconds", "service round trip of a successful post",
            buckets=(.001, .002, .005, .01, .02, .05, .1, .2, .5, 1, 2, 5), registry=r)
        self.writes = Counter(p + "setpoint_writes", "set-point group writes to the PLC",
                              ["kind"], registry=r)
        self.late_drops = Counter(p + "late_drops", "commands dropped: their product had "
                                  "passed (or was due) before the write", registry=r)
        self.superseded = Counter(p + "superseded", "planned writes replaced by a later-due "
                                  "write on the same tick", registry=r)
        self.readback_mismatch = Counter(p + "readback_mismatch", "writes whose read-back "
                                         "differed", registry=r)
        self.skipped = Counter(p + "skipped", "stage samples not posted: an earlier stage of "
                               "the product was not posted", registry=r)
        self.bad_events = Counter(p + "bad_events", "malformed product-passed events",
                                  registry=r)
        self.reconnects = Counter(p + "reconnects", "OPC UA sessions re-established",
                                  registry=r)
        self.plc_connected = Gauge(p + "plc_connected", "1 while the OPC UA session is up",
                                   registry=r)

    def text(self) -> bytes:
        return generate_latest(self.registry)


async def serve_health(host: str, port: int, metrics: GatewayMetrics, health) -> asyncio.Server:
    """``GET /metrics`` (Prometheus text) and ``GET /healthz`` (200 while `health()` says
    ok, else 503; JSON body) on `host`:`port`."""

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            line = (await asyncio.wait_for(reader.readline(), 5.0)).decode("latin-1")
            while (await asyncio.wait_for(reader.readline(), 5.0)) not in (b"\r\n", b"\n", b""):
                pass
            parts = line.split()
            path = parts[1] if len(parts) > 1 else ""
            if path == "/metrics":
                status, ctype, body = 200, "text/plain; version=0.0.4", metrics.text()
            elif path == "/healthz":
                ok, doc = health()
                status, ctype, body = (200 if ok else 503), "application/json", \
                    json.dumps(doc).encode()
            else:
                status, ctype, body = 404, "text/plain", b"not found\n"
            reason = {200: "OK", 404: "Not Found", 503: "Service Unavailable"}[status]
            writer.write(f"HTTP/1.1 {status} {reason}\r\nContent-Type: {ctype}\r\n"
                         f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n".encode()
                         + body)
            await writer.drain()
        except (TimeoutError, ConnectionError):
            pass
        finally:
            writer.close()

    server = await asyncio.start_server(handle, host, port)
    log.info("gateway metrics and health on http://%s:%d/", host,
             server.sockets[0].getsockname()[1])
    return server
