"""The service's core, shared by HTTP and gRPC: model lifecycle and the stage post.

:class:`ModelSlot` holds the :class:`ServedModel` being served (an opened bundle and its
warm feed-forward controller).  A request takes the slot's current model once, at its
start, and uses it to the end, so a hot switch (:meth:`ModelSlot.activate`) never changes
the model under an in-flight request; the new model is loaded and warmed completely
before the swap, and a bundle that fails anywhere on the way is refused while the old
model keeps serving.

:class:`ControlEngine` implements ``POST /stages/{k}/measurements`` as admit → plan →
commit → answer: :func:`~koopline.service.plan.admit` checks the request once against the
served schema, :func:`~koopline.service.plan.plan_post` computes (purely) what would be
answered and stored for the product's current state, and the engine commits that plan with
the store's one compare-and-set (re-planned on a race) and records its metrics.  Every
check happens before the commit, so no error changes stored state.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from koopline.model_store.bundle import Bundle, BundleError
from koopline.model_store.registry import Registry
from koopline.model_store.schema import StageSchema, ValueRejected
from koopline.service.contracts import (
    MeasurementRequest,
    MeasurementResponse,
    QualityPostRequest,
    QualityPostResponse,
)
from koopline.service.controller import ControllerConfig, FeedforwardController
from koopline.service.errors import ServiceError
from koopline.service.line_control import LineControl
from koopline.service.metrics import ServiceMetrics
from koopline.service.plan import (
    PostResult,
    admit,
    check_idempotency_key,
    plan_post,
    recorded_reference,
    rejected_value,
)
from koopline.service.state import Commit, ProductState, StateStore, StateStoreError

__all__ = [
    "ControlEngine",
    "ModelSlot",
    "PostResult",
    "ServedModel",
    "check_idempotency_key",
]

log = logging.getLogger("koopline.service")

_MAX_COMMIT_TRIES = 5


def _not_ready(reason: str) -> ServiceError:
    return ServiceError(503, "not_ready", f"the service is not ready: {reason}")


# --------------------------------------------------------------------------------------
# model lifecycle
# --------------------------------------------------------------------------------------

@dataclass
class ServedModel:
    """An opened bundle and its warm controller.

    The controller may be called from any number of threads (HTTP and gRPC workers): it
    keeps one set of CasADi solver objects per thread over shared compiled artefacts.
    """

    bundle: Bundle
    controller: FeedforwardController
    warm_s: float

    @property
    def version(self) -> str:
        return self.bundle.version

    @property
    def schema(self) -> StageSchema:
        return self.bundle.schema

    @functools.cached_property
    def nominal(self) -> dict[int, dict[str, float]]:
        """X_nom per 1-based stage, schema units (shared: copy before changing)."""
        return {k: dict(d) for k, d in enumerate(self.bundle.nominal_inputs, start=1)}

    @property
    def nominal_vectors(self) -> list[np.ndarray]:
        """X_nom per stage (index k-1) as input vectors, schema order and units (shared:
        copy before changing)."""
        return self.controller.description.nominal

    def stored_latent(self, state: ProductState) -> np.ndarray | None:
        """A product's stored latent (after its last stage) if this model can continue from
        it: recorded under this version, finite, of this model's length; else None (the
        engine then replays the stored measurements)."""
        if state.model_version != self.version or not state.last_stage:
            return None
        h = np.asarray(state.latent, float)
        want = self.controller.mean_path.stages[state.last_stage - 1].latent_dim
        return h if h.shape == (want,) and np.isfinite(h).all() else None

    def step(self, k: int, h_prev: np.ndarray | None, x: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
        """Latent mean and predicted qualities (schema order) after stage k, for inputs the
        engine has admitted (`x`: exactly stage k's inputs as a vector, each in range) and
        `h_prev` of this model: one evaluation, nothing checked again."""
        return self.controller.evaluate_stage(k, h_prev, x)


def _layout(schema: StageSchema) -> list[tuple[list[str], list[str]]]:
    return [(st.input_names, st.quality_names) for st in schema.stages]


class ModelSlot:
    """The model being served, and its replacement by another version (hot switch)."""

    def __init__(self, registry: Registry, *, latency_budget_s: float,
                 controller_config_path: Path | None = None,
                 solver_cache: Path | None = None,
                 metrics: ServiceMetrics | None = None,
                 accept_schema: Callable[[StageSchema], None] | None = None) -> None:
        self.registry = registry
        self.accept_schema = accept_schema
        """raises ValueError if the deployment's configuration does not fit a schema (the
        line config file names an input it lacks)"""
        self.latency_budget_s = latency_budget_s
        self.controller_config_path = controller_config_path
        self.solver_cache = solver_cache  # where the config file names none
        self.metrics = metrics
        self._current: ServedModel | None = None
        self._switch = threading.Lock()
        self.last_error: str | None = None

    @property
    def current(self) -> ServedModel | None:
        return self._current

    def require(self) -> ServedModel:
        m = self._current
        if m is None:
            raise _not_ready(self.last_error or "no model loaded yet")
        return m

    def _build(self, bundle: Bundle) -> ServedModel:
        cfg = (ControllerConfig.load(self.controller_config_path)
               if self.controller_config_path is not None else ControllerConfig())
        cfg = cfg.model_copy(update={"deadline_s": self.latency_budget_s,
                                     "cache_dir": cfg.cache_dir or self.solver_cache})
        t0 = time.perf_counter()
        ctrl = FeedforwardController(bundle, cfg)
        ctrl.build()
        served = ServedModel(bundle, ctrl, 0.0)
        _smoke_test(served)  # also the warm-up: solves every stage at the nominal point
        served.warm_s = time.perf_counter() - t0
        return served

    def activate(self, version: str | None = None) -> ServedModel:
        """Load, verify and warm `version` (default: the registry's active one), then swap
        it in; on any failure keep the old one.  The registry's alias is not changed here.

        Raises :class:`ServiceError` 404 (unknown version) or 409 (bundle refused).
        """
        with self._switch:
            old = self._current
            try:
                if version is None:
                    version = self.registry.active_version()
                    if version is None:
                        raise ServiceError(
                            404, "no_active_model",
                            f"no active bundle in {self.registry.root}: publish one and activate it")
                if version not in self.registry.versions():
                    raise ServiceError(
                        404, "unknown_model",
                        f"no bundle {version!r} in {self.registry.root}; published: "
                        f"{self.registry.versions() or 'none'}", field="version")
                try:
                    bundle = self.registry.verify(version)
                except BundleError as e:
                    raise ServiceError(409, "bundle_refused", str(e), field="version") from None
                if self.accept_schema is not None:
                    try:
                        self.accept_schema(bundle.schema)
                    except ValueError as e:
                        raise ServiceError(409, "bundle_refused", f"bundle {version}: {e}",
                                           field="version") from None
                if old is not None and _layout(old.schema) != _layout(bundle.schema):
                    raise ServiceError(
                        409, "incompatible_schema",
                        f"bundle {version} describes another line layout than the served "
                        f"{old.version} (stage inputs/qualities differ); products in flight "
                        "could not continue: start a separate deployment", field="version")
                try:
                    served = self._build(bundle)
                except ServiceError:
                    raise
                except Exception as e:  # noqa: BLE001 - any failure to build refuses the bundle
                    log.exception("bundle %s failed to warm", version)
                    raise ServiceError(409, "bundle_refused",
                                       f"bundle {version} cannot be served: {e}",
                                       field="version") from None
            except ServiceError as e:
                if self.metrics:
                    self.metrics.activations.labels("refused").inc()
                if old is None:
                    self.last_error = e.body.message
                raise
            self._current = served
            self.last_error = None
            if self.metrics:
                self.metrics.activations.labels("ok").inc()
                self.metrics.set_model(served.version, served.bundle.kind,
                                       served.bundle.content_hash)
                self.metrics.model_warm.set(served.warm_s)
            log.info("serving model", extra={"model_version": served.version,
                                             "previous": old.version if old else None,
                                             "warm_s": round(served.warm_s, 4)})
            return served


def _smoke_test(m: ServedModel) -> None:
    """One product through every stage at the nominal point, on the service's own path
    (compiled evaluation, planned solve): finite latents and answers."""
    h = None
    n = m.schema.n_stages
    tracked: dict[str, float] = {}
    for k in range(1, n + 1):
        h_prev = h
        h, y = m.step(k, h, m.nominal_vectors[k - 1])
        # the compiled mean path must be the model: compare with the numpy reference
        h_ref = m.controller.propagate(k, h_prev, m.nominal[k])
        y_ref = m.controller.predict(k, h_ref)
        if not (np.allclose(h, h_ref, rtol=1e-9, atol=1e-12, equal_nan=True) and
                np.allclose(y, list(y_ref.values()), rtol=1e-9, atol=1e-12, equal_nan=True)):
            raise BundleError(f"stage {k}: the compiled mean path disagrees with the model's "
                              "reference evaluation at the nominal point")
        if not np.all(np.isfinite(h)):
            raise BundleError(f"stage {k}: latent state is not finite at the nominal point")
        if not np.all(np.isfinite(y)):
            raise BundleError(f"stage {k}: predicted qualities are not finite at the nominal point")
        tracked.update(zip(m.schema.stage(k).quality_names, y.tolist(), strict=True))
        if k < n:
            res = m.controller.solve_planned(
                k, h, {j: m.nominal_vectors[j - 1] for j in range(k + 1, n + 1)},
                dict(tracked), deadline_s=math.inf)
            if res.fallback:
                raise BundleError(f"stage {k}: the warm-up solve at the nominal point ended "
                                  f"{res.status!r}: {res.message}")


# --------------------------------------------------------------------------------------
# the stage post
# --------------------------------------------------------------------------------------

class ControlEngine:
    """Stage posts and product look-ups over a model slot and a state store (thread-safe)."""

    def __init__(self, slot: ModelSlot, store: StateStore, metrics: ServiceMetrics, *,
                 line_control: LineControl | None = None, lines: list[str] | None = None,
                 advisory_lines: list[str] | None = None) -> None:
        self.slot = slot
        self.store = store
        self.metrics = metrics
        self.line_control = line_control
        self._lines = set(lines) if lines else None
        self._advisory = frozenset(advisory_lines or ())

    # --- POST /stages/{k}/measurements ------------------------------------------------
    def post(self, k: int, req: MeasurementRequest, *, idempotency_key: str | None = None,
             api: str = "http") -> PostResult:
        """Handle one stage post; raises :class:`ServiceError` (nothing is stored then)."""
        m = self.slot.current
        stage_label = str(k) if m is not None and 1 <= k <= m.schema.n_stages else "other"
        try:
            out = self._post(k, req, idempotency_key)
        except ServiceError as e:
            e = self._state_lost(e, k, req)
            self.metrics.child(self.metrics.measurements, api, stage_label, e.code).inc()
            raise e from None
        self.metrics.child(self.metrics.measurements, api, stage_label,
                           "replayed" if out.replayed else "ok").inc()
        return out

    def _state_lost(self, e: ServiceError, k: int, req: MeasurementRequest) -> ServiceError:
        """A product with no state at a later stage, soon after the store lost its contents,
        was most likely in the line then: say so (409 ``state_lost``), not ``missing_stage``."""
        if e.code != "missing_stage" or e.body.expected_stage != 1 or k <= 1 \
                or not self.store.lost_recently():
            return e
        return ServiceError(
            409, "state_lost", f"product {req.product_id!r} has no recorded stage, and the "
            "state store lost its contents recently (see /readyz): its earlier stages were "
            "most likely recorded and are gone; it cannot be controlled from here on (post its "
            "next product from stage 1)", field="product_id", stage=k, expected_stage=1)

    def _post(self, k: int, req: MeasurementRequest, idem_key: str | None) -> PostResult:
        model = self.slot.require()
        post = admit(model.schema, k, req, idem_key, lines=self._lines)
        line, pid = req.line_id, req.product_id
        try:
            for _ in range(_MAX_COMMIT_TRIES):
                if post.idempotency_key is not None:
                    rec = self.store.idempotent(line, post.idempotency_key)
                    if rec is not None:
                        if rec.fingerprint != post.fingerprint:
                            raise ServiceError(
                                409, "idempotency_key_reused",
                                f"Idempotency-Key {post.idempotency_key!r} was used for a "
                                "different request on this line", field="Idempotency-Key")
                        return PostResult(MeasurementResponse.model_validate_json(rec.response),
                                          rec.response, True)
                state, rev = self.store.load(line, pid)
                plan = plan_post(model, post, state, rev,
                                 line_settings=lambda: self.store.line_settings(line),
                                 deadline_s=self.slot.latency_budget_s,
                                 advisory=line in self._advisory, line_control=self.line_control)
                if self.store.commit(plan.commit):
                    self._record_metrics(k, plan.result.response)
                    self._record_measured(model.schema, k, req.quality or {}, plan.commit.state)
                    if self.line_control is not None:
                        self.line_control.committed(line, plan.clips,
                                                    plan.result.response.commands)
                        st = plan.commit.state
                        self.line_control.observe(
                            line, model, k, req.quality or {}, st.stages[-1].predicted_quality,
                            recorded_reference(model, self.line_control, st, k)
                            if req.quality else None)
                    return plan.result
            raise ServiceError(409, "concurrent_update",
                               f"product {pid!r} was updated concurrently; retry",
                               field="product_id", stage=k)
        except StateStoreError as e:
            raise ServiceError(503, "state_unavailable", str(e)) from None

    def _record_measured(self, schema: StageSchema, k: int, measured: dict[str, float],
                         state: ProductState) -> None:
        """Achieved deviation of measured qualities that track an earlier one (monitoring)."""
        if not measured:
            return
        known: dict[str, float] = {}
        for rec in state.stages:
            known.update(rec.predicted_quality)
            known.update(rec.quality)
        for q in schema.stage(k).qualities:
            if q.name in measured and q.target.kind == "track" and q.target.quality in known:
                self.metrics.child(self.metrics.measured_deviation, str(k), q.name).set(
                    measured[q.name] - known[q.target.quality])

    def _record_metrics(self, k: int, resp: MeasurementResponse) -> None:
        m = self.metrics
        if resp.solver.status == "none":
            return
        st = str(k)
        m.child(m.solve_duration, st).observe(resp.solver.solve_ms / 1e3)
        m.child(m.solver_iterations, st).observe(resp.solver.iterations)
        m.child(m.solves, st, resp.solver.status).inc()
        if resp.fallback:
            m.child(m.fallbacks, st).inc()
        if not resp.deadline_met:
            m.child(m.deadline_misses, st).inc()
        for j, qs in resp.predicted_deviation.items():
            for q, dev in qs.items():
                m.child(m.predicted_deviation, str(j), q, "without").set(dev.without)
                m.child(m.predicted_deviation, str(j), q, "with").set(dev.with_)

    # --- POST /products/{id}/stages/{k}/quality ---------------------------------------------
    def post_quality(self, product_id: str, k: int, req: QualityPostRequest) -> QualityPostResponse:
        """Qualities of stage k measured after the stage post (a sensor downstream): stored
        with the product's stage record and fed back; raises ServiceError (nothing stored)."""
        model = self.slot.require()
        schema = model.schema
        if not 1 <= k <= schema.n_stages:
            raise ServiceError(404, "unknown_stage", f"stage {k} does not exist: line "
                               f"{schema.line!r} has stages 1..{schema.n_stages}", field="k",
                               stage=k)
        self.require_line(req.line_id)
        try:
            schema.values(k, req.quality, kind="quality", exact=False)
        except ValueRejected as e:
            raise rejected_value(e, "quality", "quality") from None
        try:
            for _ in range(_MAX_COMMIT_TRIES):
                state, rev = self.store.load(req.line_id, product_id)
                if state is None:
                    raise ServiceError(404, "unknown_product",
                                       f"no state for product {product_id!r} on line "
                                       f"{req.line_id!r} (never posted, or expired)",
                                       field="product_id")
                if state.last_stage < k:
                    raise ServiceError(409, "missing_stage",
                                       f"product {product_id!r}: stage {k} is not recorded yet "
                                       f"(last recorded stage {state.last_stage}): post its "
                                       "measurements first", field="k", stage=k,
                                       expected_stage=state.last_stage + 1)
                rec = state.stages[k - 1]
                again = sorted(set(req.quality) & set(rec.quality))
                if again:
                    raise ServiceError(409, "quality_already_recorded",
                                       f"product {product_id!r} stage {k}: {again} already "
                                       "measured", field=f"quality.{again[0]}", stage=k)
                new_rec = rec.model_copy(update={"quality": {**rec.quality, **req.quality}})
                stages = [*state.stages[:k - 1], new_rec, *state.stages[k:]]
                new_state = state.model_copy(update={"stages": stages})
                commit = Commit(state=new_state, expected_rev=rev, stage=k, stage_inputs=None,
                                complete=state.last_stage >= schema.n_stages)
                if self.store.commit(commit):
                    break
            else:
                raise ServiceError(409, "concurrent_update",
                                   f"product {product_id!r} was updated concurrently; retry",
                                   field="product_id", stage=k)
        except StateStoreError as e:
            raise ServiceError(503, "state_unavailable", str(e)) from None
        residual = {q: v - rec.predicted_quality[q] for q, v in req.quality.items()
                    if q in rec.predicted_quality}
        if self.line_control is not None and rec.model_version == model.version:
            # (another model's residuals say nothing)
            self.line_control.observe(req.line_id, model, k, dict(req.quality),
                                      rec.predicted_quality,
                                      recorded_reference(model, self.line_control, new_state, k))
        self._record_measured(schema, k, dict(req.quality), new_state)
        return QualityPostResponse(product_id=product_id, line_id=req.line_id, stage=k,
                                   residual=residual)

    def require_line(self, line_id: str) -> None:
        if self._lines is not None and line_id not in self._lines:
            raise ServiceError(404, "unknown_line",
                               f"line_id {line_id!r} is not a line served here; lines: "
                               f"{sorted(self._lines or ())}", field="line_id")

    # --- GET /products/{id} -------------------------------------------------------------
    def product(self, line_id: str, product_id: str) -> ProductState:
        try:
            state, _ = self.store.load(line_id, product_id)
        except StateStoreError as e:
            raise ServiceError(503, "state_unavailable", str(e)) from None
        if state is None:
            raise ServiceError(404, "unknown_product",
                               f"no state for product {product_id!r} on line {line_id!r} "
                               "(never posted, or expired)", field="product_id")
        return state
