"""The service's core, shared by HTTP and gRPC: model lifecycle and the stage post.

:class:`ModelSlot` holds the :class:`ServedModel` being served (an opened bundle and its
warm feed-forward controller).  A request takes the slot's current model once, at its
start, and uses it to the end, so a hot switch (:meth:`ModelSlot.activate`) never changes
the model under an in-flight request; the new model is loaded and warmed completely
before the swap, and a bundle that fails anywhere on the way is refused while the old
model keeps serving.

:class:`ControlEngine` implements ``POST /stages/{k}/measurements``: validate against the
served schema, check the product's stage order, propagate its latent state, solve for the
downstream commands, and commit the new state with compare-and-set (retried on a race).
Every check happens before the commit, so no error changes stored state.
"""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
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
from koopline.model_store.schema import SchemaError, StageSchema
from koopline.service.contracts import (
    Command,
    MeasurementRequest,
    MeasurementResponse,
    PredictedDeviation,
    QualityPostRequest,
    QualityPostResponse,
    SolverReport,
    StageRecord,
)
from koopline.service.controller import ControllerConfig, FeedforwardController, FeedforwardResult
from koopline.service.errors import ServiceError
from koopline.service.line_control import LineControl
from koopline.service.metrics import ServiceMetrics
from koopline.service.state import (
    Commit,
    IdempotencyRecord,
    ProductState,
    StateStore,
    StateStoreError,
)

__all__ = [
    "ControlEngine",
    "ModelSlot",
    "PostResult",
    "ServedModel",
]

log = logging.getLogger("koopline.service")

_IDEM_PATTERN_CHARS = set(map(chr, range(0x21, 0x7F))) - {"|"}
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

    @functools.cached_property
    def _names(self) -> list[tuple[list[str], list[str]]]:
        return _layout(self.schema)

    def stored_latent(self, state: ProductState) -> np.ndarray | None:
        """A product's stored latent (after its last stage) if this model can continue from
        it: recorded under this version, finite, of this model's length; else None (the
        engine then replays the stored measurements)."""
        if state.model_version != self.version or not state.last_stage:
            return None
        h = np.asarray(state.latent, float)
        want = self.controller.mean_path.stages[state.last_stage - 1].latent_dim
        return h if h.shape == (want,) and np.isfinite(h).all() else None

    def step(self, k: int, h_prev: np.ndarray | None, x: dict[str, float]
             ) -> tuple[np.ndarray, dict[str, float]]:
        """Latent mean and predicted qualities after stage k, for measurements the engine
        has accepted (exactly stage k's inputs, each in range when posted) and `h_prev` of
        this model: one evaluation, nothing checked again."""
        names, qualities = self._names[k - 1]
        h, y = self.controller.evaluate_stage(k, h_prev, np.array([x[n] for n in names], float))
        return h, dict(zip(qualities, y.tolist(), strict=True))

    def solve(self, k: int, h: np.ndarray, **kw) -> FeedforwardResult:
        return self.controller.solve(k, h, **kw)


def _layout(schema: StageSchema) -> list[tuple[list[str], list[str]]]:
    return [(st.input_names, st.quality_names) for st in schema.stages]


class ModelSlot:
    """The model being served, and its replacement by another version (hot switch)."""

    def __init__(self, registry: Registry, *, latency_budget_s: float,
                 controller_config_path: Path | None = None,
                 metrics: ServiceMetrics | None = None,
                 accept_schema: Callable[[StageSchema], None] | None = None) -> None:
        self.registry = registry
        self.accept_schema = accept_schema
        """raises ValueError if the deployment's configuration does not fit a schema (the
        line config file names an input it lacks)"""
        self.latency_budget_s = latency_budget_s
        self.controller_config_path = controller_config_path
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
        if self.controller_config_path is not None:
            cfg = ControllerConfig.load(self.controller_config_path)
            cfg = cfg.model_copy(update={"deadline_s": self.latency_budget_s})
        else:
            cfg = ControllerConfig(deadline_s=self.latency_budget_s)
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
    """One product through every stage at the nominal point: finite latents and answers."""
    h = None
    n = m.schema.n_stages
    tracked: dict[str, float] = {}
    for k in range(1, n + 1):
        h_prev = h
        h, y = m.step(k, h, m.nominal[k])
        # the compiled mean path must be the model: compare with the numpy reference
        h_ref = m.controller.propagate(k, h_prev, m.nominal[k])
        y_ref = m.controller.predict(k, h_ref)
        if not (np.allclose(h, h_ref, rtol=1e-9, atol=1e-12, equal_nan=True) and
                np.allclose(list(y.values()), list(y_ref.values()), rtol=1e-9, atol=1e-12,
                            equal_nan=True)):
            raise BundleError(f"stage {k}: the compiled mean path disagrees with the model's "
                              "reference evaluation at the nominal point")
        if not np.all(np.isfinite(h)):
            raise BundleError(f"stage {k}: latent state is not finite at the nominal point")
        if not all(np.isfinite(v) for v in y.values()):
            raise BundleError(f"stage {k}: predicted qualities are not finite at the nominal point")
        tracked.update(y)
        if k < n:
            res = m.solve(k, h, nominal={j: m.nominal[j] for j in range(k + 1, n + 1)},
                          tracked=dict(tracked), deadline_s=math.inf)
            if res.fallback:
                raise BundleError(f"stage {k}: the warm-up solve at the nominal point ended "
                                  f"{res.status!r}: {getattr(res, 'message', '')}")


# --------------------------------------------------------------------------------------
# the stage post
# --------------------------------------------------------------------------------------

@dataclass
class PostResult:
    """An answer: the response, its JSON body (stored for replays), and whether replayed.

    The body is serialised on first use (HTTP answers, idempotency records): a gRPC post
    without an Idempotency-Key never needs it."""

    response: MeasurementResponse
    _body: str | None
    replayed: bool

    @property
    def body(self) -> str:
        if self._body is None:
            self._body = self.response.model_dump_json()
        return self._body


def _check_values(schema: StageSchema, k: int, values: dict[str, float], *, where: str,
                  kind: str, exact: bool) -> None:
    st = schema.stage(k)
    variables = st.inputs if kind == "input" else st.qualities
    by = {v.name: v for v in variables}
    for name in values:
        if name not in by:
            what = "measurement" if where == "measurements" else kind
            raise ServiceError(
                422, f"unknown_{what}",
                f"{where}.{name}: stage {k} ({st.name}) has no {kind} {name!r}; expected "
                f"{'exactly ' if exact else 'some of '}{sorted(by)}",
                field=f"{where}.{name}", stage=k)
    if exact:
        missing = [n for n in by if n not in values]
        if missing:
            raise ServiceError(
                422, "missing_measurement",
                f"{where}: stage {k} ({st.name}) needs {missing} as well (expected exactly "
                f"{list(by)})", field=f"{where}.{missing[0]}", stage=k)
    for name, v in values.items():
        try:
            by[name].check_value(v)
        except SchemaError as e:
            raise ServiceError(422, "out_of_range", f"{where}.{e}", field=f"{where}.{name}",
                               stage=k) from None


def check_idempotency_key(key: str | None) -> str | None:
    """A key is 1..255 printable ASCII characters without '|'; raises ServiceError 422."""
    if key is None:
        return None
    if not 1 <= len(key) <= 255 or not set(key) <= _IDEM_PATTERN_CHARS:
        raise ServiceError(422, "invalid_idempotency_key",
                           "Idempotency-Key must be 1 to 255 printable ASCII characters "
                           "without spaces or '|'", field="Idempotency-Key")
    return key


def _fingerprint(k: int, req: MeasurementRequest) -> str:
    return hashlib.sha256(f"{k}|{req.model_dump_json()}".encode()).hexdigest()


class ControlEngine:
    """Stage posts and product look-ups over a model slot and a state store (thread-safe)."""

    def __init__(self, slot: ModelSlot, store: StateStore, metrics: ServiceMetrics,
                 line_control: LineControl, *, lines: list[str] | None = None) -> None:
        self.slot = slot
        self.store = store
        self.metrics = metrics
        self.line_control = line_control
        self._lines = set(lines) if lines else None

    def line_accepted(self, line_id: str) -> bool:
        """Any line id when none are configured, else one of ``KOOPLINE_LINES``."""
        return self._lines is None or line_id in self._lines

    # --- POST /stages/{k}/measurements ------------------------------------------------
    def post(self, k: int, req: MeasurementRequest, *, idempotency_key: str | None = None,
             api: str = "http") -> PostResult:
        """Handle one stage post; raises :class:`ServiceError` (nothing is stored then)."""
        m = self.slot.current
        stage_label = str(k) if m is not None and 1 <= k <= m.schema.n_stages else "other"
        try:
            out = self._post(k, req, idempotency_key)
        except ServiceError as e:
            self.metrics.child(self.metrics.measurements, api, stage_label, e.code).inc()
            raise
        self.metrics.child(self.metrics.measurements, api, stage_label,
                           "replayed" if out.replayed else "ok").inc()
        return out

    def _post(self, k: int, req: MeasurementRequest, idem_key: str | None) -> PostResult:
        model = self.slot.require()
        schema = model.schema
        n = schema.n_stages
        if not 1 <= k <= n:
            raise ServiceError(404, "unknown_stage",
                               f"stage {k} does not exist: line {schema.line!r} has stages 1..{n}",
                               field="k", stage=k)
        self.require_line(req.line_id)
        idem_key = check_idempotency_key(idem_key)
        fp = _fingerprint(k, req) if idem_key is not None else ""
        _check_values(schema, k, req.measurements, where="measurements", kind="input", exact=True)
        if req.quality:
            _check_values(schema, k, req.quality, where="quality", kind="quality", exact=False)
        for j, values in (req.downstream_nominal or {}).items():
            if not k < j <= n:
                raise ServiceError(
                    422, "invalid_downstream_stage",
                    f"downstream_nominal.{j}: only later stages {k + 1}..{n} can be planned "
                    f"after stage {k}", field=f"downstream_nominal.{j}", stage=j)
            _check_values(schema, j, values, where=f"downstream_nominal.{j}", kind="input",
                          exact=False)

        try:
            for _ in range(_MAX_COMMIT_TRIES):
                if idem_key is not None:
                    rec = self.store.idempotent(req.line_id, idem_key)
                    if rec is not None:
                        if rec.fingerprint != fp:
                            raise ServiceError(
                                409, "idempotency_key_reused",
                                f"Idempotency-Key {idem_key!r} was used for a different "
                                "request on this line", field="Idempotency-Key")
                        return PostResult(MeasurementResponse.model_validate_json(rec.response),
                                          rec.response, True)
                state, rev = self.store.load(req.line_id, req.product_id)
                commit, result, clips = self._compute(model, k, req, state, rev, idem_key, fp)
                if self.store.commit(commit):
                    self._record_metrics(k, result.response)
                    self._record_measured(model.schema, k, req.quality or {}, commit.state)
                    self.line_control.committed(req.line_id, clips, result.response.commands)
                    self.line_control.observe(req.line_id, model, k, req.quality or {},
                                              commit.state.stages[-1].predicted_quality)
                    return result
            raise ServiceError(409, "concurrent_update",
                               f"product {req.product_id!r} was updated concurrently; retry",
                               field="product_id", stage=k)
        except StateStoreError as e:
            raise ServiceError(503, "state_unavailable", str(e)) from None

    def _compute(self, model: ServedModel, k: int, req: MeasurementRequest,
                 state: ProductState | None, rev: int, idem_key: str | None, fp: str
                 ) -> tuple[Commit, PostResult, list[tuple[int, str, str]]]:
        schema = model.schema
        n = schema.n_stages
        pid = req.product_id
        last = state.last_stage if state is not None else 0
        if last != k - 1:
            if state is None:
                raise ServiceError(409, "missing_stage",
                                   f"product {pid!r} has no recorded stage: post stage 1 first "
                                   f"(stage {k - 1} is missing)", field="product_id", stage=k,
                                   expected_stage=1)
            if last >= n:
                raise ServiceError(409, "product_complete",
                                   f"product {pid!r} has already passed all {n} stages",
                                   field="product_id", stage=k)
            if last >= k:
                raise ServiceError(409, "stage_already_recorded",
                                   f"stage {k} of product {pid!r} is already recorded (last "
                                   f"stage {last}); retry with the same Idempotency-Key to get "
                                   "the stored answer", field="product_id", stage=k,
                                   expected_stage=last + 1)
            raise ServiceError(409, "missing_stage",
                               f"product {pid!r}: stage {last + 1} is missing (last recorded "
                               f"stage {last}, posted stage {k})", field="product_id", stage=k,
                               expected_stage=last + 1)

        # latent state after stage k-1, under the served model (replayed after a switch)
        h_prev = None
        upstream_predicted: dict[str, float] = {}
        if state is not None:
            h_prev = model.stored_latent(state)
            if h_prev is not None:
                for rec in state.stages:
                    upstream_predicted.update(rec.predicted_quality)
            else:  # recorded under another model (or unusable): replay, predictions too
                for rec in state.stages:  # (same line layout: activation refuses another)
                    try:  # the served bundle's ranges may be narrower than the old one's
                        schema.check_inputs(rec.stage, rec.measurements)
                    except SchemaError as e:
                        raise ServiceError(
                            409, "replay_out_of_range",
                            f"product {pid!r} was recorded under {state.model_version or 'another model'} "
                            f"and cannot be continued under {model.version}: its stage {rec.stage} "
                            f"{e}", field="product_id", stage=k) from None
                    h_prev, pred = model.step(rec.stage, h_prev, rec.measurements)
                    upstream_predicted.update(pred)
        h, predicted = model.step(k, h_prev, req.measurements)
        measured = dict(req.quality or {})
        ts = req.timestamp or _dt.datetime.now(_dt.UTC)

        commands: dict[int, dict[str, Command]] = {}
        deviation: dict[int, dict[str, PredictedDeviation]] = {}
        # the product's qualities so far: measured where posted, else predicted
        tracked: dict[str, float] = dict(upstream_predicted)
        for rec in state.stages if state is not None else []:
            tracked.update(rec.quality)
        tracked.update(predicted)
        tracked.update(measured)
        lc = self.line_control
        warnings, clips = lc.check_measurements(model, k, req.measurements)
        if k < n:
            plan = lc.plan(req.line_id, model, k, req.downstream_nominal or {},
                           self.store.line_settings(req.line_id))
            warnings += plan.warnings
            clips += plan.clips
            previous = None
            if state is not None and state.stages:  # this product's plan from its last stage
                previous = {j: {n: c.delta for n, c in cmds.items()}
                            for j, cmds in state.stages[-1].commands.items() if j > k} or None
            res = model.solve(k, h, nominal=plan.base, tracked=tracked, previous=previous,
                              deadline_s=self.slot.latency_budget_s, box=plan.box,
                              corrections=plan.corrections)
            for j, deltas in res.delta.items():
                sp = res.setpoint[j]
                commands[j] = {name: Command(delta=d, setpoint=sp[name])
                               for name, d in deltas.items()}
            commands = lc.finish(req.line_id, plan, commands, res.fallback)
            for j, without in res.predicted_without.items():
                with_ = res.predicted_with[j]
                deviation[j] = {q: PredictedDeviation(without=v, with_=with_[q])
                                for q, v in without.items()}
            solver = SolverReport(status=res.status, iterations=res.iterations,
                                  solve_ms=res.solve_s * 1e3)
            deadline_met, fallback = res.deadline_met, res.fallback
        else:
            solver = SolverReport(status="none", iterations=0, solve_ms=0.0)
            deadline_met, fallback = True, False

        resp = MeasurementResponse(
            product_id=pid, line_id=req.line_id, stage=k, model_version=model.version,
            timestamp=ts, commands=commands, predicted_deviation=deviation, solver=solver,
            deadline_met=deadline_met, fallback=fallback, warnings=warnings)
        result = PostResult(resp, None, False)
        record = StageRecord(
            stage=k, timestamp=ts, model_version=model.version,
            measurements=dict(req.measurements), quality=measured, predicted_quality=predicted,
            commands=commands, solver=solver, fallback=fallback)
        new_state = ProductState(
            line_id=req.line_id, product_id=pid, model_version=model.version, last_stage=k,
            latent=h.tolist(), stages=[*(state.stages if state is not None else []), record])
        commit = Commit(state=new_state, expected_rev=rev, stage=k,
                        stage_inputs=dict(req.measurements), idempotency_key=idem_key,
                        idempotency=IdempotencyRecord(fp, result.body) if idem_key is not None
                        else None, complete=k == n)
        return commit, result, clips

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
        _check_values(schema, k, req.quality, where="quality", kind="quality", exact=False)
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
        if rec.model_version == model.version:  # another model's residuals say nothing
            self.line_control.observe(req.line_id, model, k, dict(req.quality),
                                      rec.predicted_quality)
        self._record_measured(schema, k, dict(req.quality), new_state)
        return QualityPostResponse(product_id=product_id, line_id=req.line_id, stage=k,
                                   residual=residual)

    def require_line(self, line_id: str) -> None:
        if not self.line_accepted(line_id):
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
