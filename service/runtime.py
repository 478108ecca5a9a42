"""One service process's parts, wired once and shared by the HTTP and gRPC servers.

:class:`ServiceRuntime` owns the settings, metrics, product state store, model slot and
engine, and the process's readiness: ready when a model is loaded and warm and the process
is not draining.  Readiness changes are pushed to listeners (the gRPC health service).
"""

from __future__ import annotations

import gc
import logging
import threading
import time
from collections.abc import Callable

from koopline.model_store.registry import SHIPPED_ROOT, Registry
from koopline.service.admission import AdmissionGate, LoopTurns
from koopline.service.contracts import (
    ActivationResponse,
    ModelEntry,
    ModelsResponse,
    ReadinessResponse,
    SchemaResponse,
    StateHealth,
)
from koopline.service.engine import ControlEngine, ModelSlot, ServedModel
from koopline.service.errors import ServiceError
from koopline.service.line_control import LineControl
from koopline.service.lines import LineConfigFile, OperatingPointRegistry
from koopline.service.metrics import ServiceMetrics
from koopline.service.settings import ServiceSettings
from koopline.service.state import StateStoreError, make_store
from prometheus_client import CollectorRegistry

__all__ = ["ServiceRuntime"]

log = logging.getLogger("koopline.service")


def _freeze_heap() -> None:
    """Move everything allocated so far (libraries, the model, the compiled solver) out of
    the cyclic collector's reach: full collections while serving then scan only request
    garbage (measured: a 17 ms gen-2 pause otherwise)."""
    gc.collect()
    gc.freeze()


#: consecutive failed background checks of a remote store that make the process not ready
_DOWN_AFTER_CHECKS = 2


class ServiceRuntime:
    """Settings, metrics, state store, model slot and engine of one process."""

    def __init__(self, settings: ServiceSettings, *,
                 registry: CollectorRegistry | None = None) -> None:
        self.settings = settings
        self.api_tokens = settings.api_token_values()
        self.metrics = ServiceMetrics(registry)
        self.store = make_store(settings.state_backend, ttl_s=settings.state_ttl_s,
                                redis_url=settings.redis_url, namespace=settings.state_namespace,
                                max_products=settings.state_max_products,
                                max_objects=settings.state_max_objects,
                                on_evict=self.metrics.evictions.inc,
                                timeout_s=settings.redis_timeout_s,
                                breaker_s=settings.state_breaker_s)
        self.store.on_lost = self.metrics.state_lost.inc
        # stage posts run on worker threads where the store does network I/O
        self.offload = settings.offload == "always" or (
            settings.offload == "auto" and settings.state_backend != "memory")
        self.admission = AdmissionGate(settings.max_in_flight, settings.deadline_s, self.metrics,
                                       concurrent=self.offload,
                                       headroom=settings.admission_headroom)
        # inline posts take turns, HTTP's on uvicorn's event loop and gRPC's on the compiled
        # front's bridge, first come first served across both (admission.py)
        self.turns = LoopTurns()
        # a remote store's health and product count are read by a background thread:
        # /readyz, /metrics and gRPC health report its last result and never wait on it
        self._store_up = True
        self._store_checked: float | None = None
        self._store_products = 0
        self._stop_monitor = threading.Event()
        self._monitor: threading.Thread | None = None
        self.metrics.state_up.set(1)
        self.metrics.count_products_with(
            (lambda: self._store_products) if self.store.remote else self.store.n_products)
        registry = Registry(settings.model_store,
                            shipped=SHIPPED_ROOT if settings.shipped_bundles else None)
        self.line_config = LineConfigFile.load(settings.line_config)
        self.slot = ModelSlot(registry, latency_budget_s=settings.latency_budget_ms / 1e3,
                              controller_config_path=settings.controller_config,
                              solver_cache=settings.solver_cache,
                              metrics=self.metrics, accept_schema=self.line_config.check)
        line_dir = settings.line_dir or self.slot.registry.root / "lines"
        self.line_registry = OperatingPointRegistry(
            line_dir, redis_url=settings.redis_url if settings.state_backend == "redis" else None,
            namespace=settings.state_namespace, refresh_s=settings.line_refresh_s)
        self.line_control = LineControl(self.line_registry, self.line_config, self.metrics)
        self.engine = ControlEngine(self.slot, self.store, self.metrics,
                                    line_control=self.line_control,
                                    lines=settings.lines, advisory_lines=settings.advisory_lines)
        self.draining = False
        self.started_at = time.monotonic()
        self.ready_at: float | None = None
        self._listeners: list[Callable[[bool], None]] = []
        self._loader: threading.Thread | None = None
        self._schema_cache: tuple[str, bytes] | None = None

    # --- readiness -------------------------------------------------------------------
    def on_readiness(self, fn: Callable[[bool], None]) -> None:
        """Call `fn(ready)` now and at every readiness change."""
        self._listeners.append(fn)
        fn(self.is_ready())

    def _notify(self) -> None:
        ready = self.is_ready()
        self.metrics.ready.set(1 if ready else 0)
        for fn in self._listeners:
            try:
                fn(ready)
            except Exception:  # noqa: BLE001 - a listener must not break the switch
                log.exception("readiness listener failed")

    def is_ready(self) -> bool:
        return self.slot.current is not None and not self.draining and self._store_up

    def state_health(self) -> StateHealth:
        now = time.monotonic()
        lost = self.store.lost_at
        checked = self._store_checked
        return StateHealth(
            backend=self.settings.state_backend, up=self._store_up,
            checked_s_ago=round(now - checked, 3) if checked is not None else None,
            state_lost=self.store.losses,
            state_lost_s_ago=round(now - lost, 3) if lost is not None else None)

    def readiness(self) -> ReadinessResponse:
        m = self.slot.current
        state = self.state_health()
        if self.draining:
            return ReadinessResponse(ready=False, model_version=m.version if m else None,
                                     reason="shutting down", state=state)
        if m is None:
            reason = self.slot.last_error or "loading the model"
            return ReadinessResponse(ready=False, reason=reason, state=state)
        if not state.up:
            return ReadinessResponse(ready=False, model_version=m.version,
                                     reason="the state store does not answer", state=state)
        return ReadinessResponse(ready=True, model_version=m.version, state=state)

    def _watch_store(self) -> None:
        """Background check of a remote store every ``state_probe_s`` (bounded by its
        timeouts): reachability (readiness follows it), epoch (lost contents), product count."""
        failed = 0
        while not self._stop_monitor.is_set():
            ok = self.store.check()
            if ok:
                try:
                    self._store_products = self.store.n_products()
                except StateStoreError:
                    ok = False
            self._store_checked = time.monotonic()
            failed = 0 if ok else failed + 1
            # down after two failed checks in a row (one slow answer is not an outage; the
            # posts' own calls and the breaker react at once), up again after one good one
            up = failed < _DOWN_AFTER_CHECKS
            if up != self._store_up:
                self._store_up = up
                self.metrics.state_up.set(1 if up else 0)
                (log.info if up else log.error)(
                    "state store %s", "answers again" if up else "does not answer: not ready")
                self._notify()
            self._stop_monitor.wait(self.settings.state_probe_s)

    # --- lifecycle -------------------------------------------------------------------
    def start(self) -> None:
        """Load the configured model in a background thread (the servers answer meanwhile)."""
        if self._loader is not None:
            return
        if self.store.remote and self._monitor is None:
            self._monitor = threading.Thread(target=self._watch_store, daemon=True,
                                             name="koopline-state-watch")
            self._monitor.start()

        def load() -> None:
            try:
                m = self.slot.activate(self.settings.model_version)
            except ServiceError as e:
                log.error("no model served: %s", e.body.message)
                self._notify()
                return
            except Exception:  # noqa: BLE001 - keep the process up, unready, and say why
                log.exception("model load failed")
                self.slot.last_error = "model load failed (see the log)"
                self._notify()
                return
            for line_id in sorted({"default", *self.line_config.lines} - {"*"}):
                self.line_control.resolved(line_id, m)  # a training-mean recipe: WARNING
            _freeze_heap()
            self.ready_at = time.monotonic()
            log.info("ready", extra={"model_version": m.version,
                                     "ready_s": round(self.ready_at - self.started_at, 3),
                                     "http_port": self.settings.http_port,
                                     "grpc_port": self.settings.grpc_port})
            self._notify()

        self._loader = threading.Thread(target=load, name="koopline-model-load", daemon=True)
        self._loader.start()

    def begin_drain(self) -> None:
        """Report not ready from now on (SIGTERM: load balancers stop sending)."""
        if not self.draining:
            self.draining = True
            log.info("draining: not ready any more")
            self._notify()

    def close(self) -> None:
        self._stop_monitor.set()
        if self._monitor is not None:
            self._monitor.join(5.0)
        self.line_registry.close()
        self.store.close()

    # --- models ----------------------------------------------------------------------
    def activate(self, version: str) -> ActivationResponse:
        prev = self.slot.current.version if self.slot.current else None
        served = self.slot.activate(version)
        persisted = True
        try:
            self.slot.registry.activate(version)
        except (OSError, ValueError) as e:
            persisted = False
            log.warning("serving %s but could not record it as the registry's active "
                        "version: %s", version, e)
        _freeze_heap()
        if self.ready_at is None:
            self.ready_at = time.monotonic()
        self._notify()
        return ActivationResponse(serving=served.version, previous=prev, persisted=persisted,
                                  warm_s=round(served.warm_s, 4))

    def models(self) -> ModelsResponse:
        serving = self.slot.current.version if self.slot.current else None
        entries = [ModelEntry(version=s.version, kind=s.kind, active_in_registry=s.active,
                              serving=s.version == serving, error=s.problem)
                   for s in self.slot.registry.list()]
        return ModelsResponse(serving=serving, models=entries)

    def schema_body(self, m: ServedModel) -> bytes:
        """``GET /schema`` body of the served model (built once per model)."""
        cached = self._schema_cache
        if cached is None or cached[0] != m.version:
            body = SchemaResponse(model_version=m.version,
                                  schema_=m.schema.model_dump(mode="json"),
                                  nominal_inputs=m.nominal).model_dump_json().encode()
            cached = self._schema_cache = (m.version, body)
        return cached[1]
