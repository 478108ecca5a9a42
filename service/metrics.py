"""Prometheus metrics of the control service (registry injected, never the global one).

Names follow Prometheus conventions: base units (``_seconds``), counters end in ``_total``,
labels have low cardinality (API, route, status, stage, quality) and never carry a product
id.  Latency buckets start at 50 µs, so sub-millisecond answers are resolved.
"""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CONTENT_TYPE_LATEST as CONTENT_TYPE
from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    Info,
    ProcessCollector,
    generate_latest,
)

__all__ = ["CONTENT_TYPE", "LATENCY_BUCKETS_S", "ServiceMetrics"]

#: seconds; dense below 5 ms (the service's budget), sparse above
LATENCY_BUCKETS_S = (0.00005, 0.0001, 0.00025, 0.0005, 0.00075, 0.001, 0.0015, 0.002, 0.003,
                     0.005, 0.0075, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0, 2.5)
_ITERATION_BUCKETS = (0, 1, 2, 3, 4, 5, 7, 10, 15, 20, 30, 50, 100)


class ServiceMetrics:
    """Every metric the service exports, registered on `registry`."""

    def __init__(self, registry: CollectorRegistry | None = None, *, process: bool = True) -> None:
        self.registry = registry if registry is not None else CollectorRegistry()
        r = self.registry
        if process:  # process_resident_memory_bytes etc. (Linux /proc)
            ProcessCollector(registry=r)
        self.http_duration = Histogram(
            "koopline_http_request_duration_seconds", "HTTP request duration, server side",
            ["route", "method", "status"], buckets=LATENCY_BUCKETS_S, registry=r)
        self.grpc_duration = Histogram(
            "koopline_grpc_request_duration_seconds", "gRPC call duration, server side",
            ["method", "code"], buckets=LATENCY_BUCKETS_S, registry=r)
        self.measurements = Counter(
            "koopline_measurements_total", "Stage posts by API, stage and outcome "
            "(ok, replayed, or the error code)", ["api", "stage", "outcome"], registry=r)
        self.solve_duration = Histogram(
            "koopline_solve_duration_seconds", "Feed-forward OCP solve wall time",
            ["stage"], buckets=LATENCY_BUCKETS_S, registry=r)
        self.solver_iterations = Histogram(
            "koopline_solver_iterations", "Solver iterations per solve", ["stage"],
            buckets=_ITERATION_BUCKETS, registry=r)
        self.solves = Counter(
            "koopline_solves_total", "Solves by stage and status", ["stage", "status"], registry=r)
        self.fallbacks = Counter(
            "koopline_fallbacks_total", "Answers with the safe fallback ΔX = 0", ["stage"],
            registry=r)
        self.deadline_misses = Counter(
            "koopline_deadline_misses_total", "Solves that ran past the latency budget", ["stage"],
            registry=r)
        self.predicted_deviation = Gauge(
            "koopline_predicted_deviation", "Latest predicted deviation from target of a "
            "downstream quality, in the quality's unit, without and with the commands",
            ["stage", "quality", "commands"], registry=r)
        self.measured_deviation = Gauge(
            "koopline_measured_deviation", "Latest measured deviation of a quality from the "
            "earlier quality it tracks (e.g. l3 - l1), in the quality's unit", ["stage", "quality"],
            registry=r)
        self.products = Gauge(
            "koopline_products_in_state", "Products whose state the store holds", registry=r)
        self.evictions = Counter(
            "koopline_state_evictions_total", "Products evicted from the memory store at its "
            "size limit (before their TTL)", registry=r)
        self.ready = Gauge("koopline_ready", "1 when a model is loaded and warm", registry=r)
        self.model = Info("koopline_model", "The bundle being served", registry=r)
        self.activations = Counter(
            "koopline_model_activations_total", "Model activations by result", ["result"],
            registry=r)
        self.model_warm = Gauge(
            "koopline_model_warm_seconds", "Seconds the last model load and solver warm-up took",
            registry=r)
        # --- overload and state health (issue 17) ---
        self.refused = Counter(
            "koopline_refused_total", "Stage posts refused at once without being computed "
            "(reason in_flight: the process's bound on posts in flight; deadline: the post "
            "could not start before its deadline)", ["protocol", "reason"], registry=r)
        self.queue_wait = Histogram(
            "koopline_queue_wait_seconds", "From a post's arrival (HTTP: the loop read its "
            "first byte; gRPC: the handler started) to its admission", ["protocol"],
            buckets=LATENCY_BUCKETS_S, registry=r)
        self.http_residence = Histogram(
            "koopline_http_residence_seconds", "From the loop reading a request's first byte "
            "to its answer handed to the transport (the request's whole time in the process; "
            "the client's latency beyond it is spent in the kernel, wake-ups and the client)",
            ["route"], buckets=LATENCY_BUCKETS_S, registry=r)
        self.in_flight = Gauge("koopline_posts_in_flight", "Stage posts admitted and not yet "
                               "answered", registry=r)
        self.state_up = Gauge("koopline_state_store_up", "1 when the state store answered its "
                              "last check (and its breaker is closed)", registry=r)
        self.state_lost = Counter(
            "koopline_state_lost_total", "Times the state store was found to have lost its "
            "contents (a new store epoch: e.g. Redis restarted without persistence)", registry=r)
        self.grpc_front_restarts = Counter(
            "koopline_grpc_front_restarts_total", "Times the compiled gRPC front "
            "(KOOPLINE_GRPC_FRONT) stopped unexpectedly and was started again", registry=r)
        self.envelope_clips = Counter(
            "koopline_envelope_clips_total", "Values outside the envelope (measurements, "
            "downstream_nominal, the line's latest readings) recorded and clipped for planning",
            ["stage", "input", "source"], registry=r)
        self.drift_z = Gauge(
            "koopline_drift_z", "Drift z-score of a quality: EWMA of measured - predicted "
            "(before correction) over its std under the bundle's validation residuals",
            ["line", "stage", "quality"], registry=r)
        self.drift_state = Gauge(
            "koopline_drift_state", "Drift state of a quality: 0 ok, 1 drifting, 2 out_of_model",
            ["line", "stage", "quality"], registry=r)
        self.feedback_correction = Gauge(
            "koopline_feedback_correction", "Bias correction added to a quality's predictions, "
            "in the quality's unit", ["line", "stage", "quality"], registry=r)
        self.feedback_gain = Gauge(
            "koopline_feedback_gain", "Gain correction of a quality's predicted commanded "
            "effect (dimensionless; 0: none)", ["line", "stage", "quality"], registry=r)

        self._children: dict[tuple, object] = {}

    def child(self, metric, *labels: str):
        """``metric.labels(*labels)``, cached: the request path pays a dict lookup, not
        prometheus_client's label validation (labels are low-cardinality by design)."""
        key = (id(metric), labels)
        c = self._children.get(key)
        if c is None:
            c = self._children[key] = metric.labels(*labels)
        return c

    def count_products_with(self, fn: Callable[[], int]) -> None:
        """Read the product count from `fn` at every scrape."""
        def read() -> float:
            try:
                return float(fn())
            except Exception:  # noqa: BLE001 - a scrape must not fail on a store outage
                return float("nan")

        self.products.set_function(read)

    def set_model(self, version: str, kind: str, content_hash: str) -> None:
        self.model.info({"version": version, "kind": kind, "content_hash": content_hash[:16]})

    def exposition(self) -> bytes:
        return generate_latest(self.registry)
