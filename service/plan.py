"""A stage post as two pure steps: admit the request, then plan its answer and its record.

:func:`admit` checks a ``POST /stages/{k}/measurements`` once against the served stage
schema (every value check is :meth:`StageSchema.values`) and converts its values once to
vectors: a :class:`StagePost`.  :func:`plan_post` takes that post, the served model and
the product's stored state and says what would be answered and stored: the stage order,
the replay of a product recorded under another model, the tracked qualities, the
downstream settings (request over the line's latest over the bundle's), the solve, and one
mapping of the solver's vectors to the wire types.  Neither writes anything; the engine
(:class:`~koopline.service.engine.ControlEngine`) commits a plan with the store's one
compare-and-set and answers with it.

Values change form twice on the way: the request's dicts become vectors here (schema
order and units) and stay vectors through the model and the solver; the solver's vectors
become the wire types (:class:`MeasurementResponse`, :class:`StageRecord`) once, and the
response becomes JSON at the edge (``PostResult.body``) or a protobuf message (gRPC).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from koopline.model_store.schema import StageSchema, ValueRejected
from koopline.service.contracts import (
    Command,
    MeasurementRequest,
    MeasurementResponse,
    PredictedDeviation,
    SolverReport,
    StageRecord,
)
from koopline.service.controller import QualityCorrection
from koopline.service.errors import ServiceError
from koopline.service.state import Commit, IdempotencyRecord, ProductState

if TYPE_CHECKING:
    from koopline.service.controller import FeedforwardResult
    from koopline.service.engine import ServedModel
    from koopline.service.line_control import LineControl

__all__ = ["PostPlan", "PostResult", "StagePost", "admit", "check_idempotency_key", "plan_post",
           "recorded_reference", "rejected_value"]

_IDEM_PATTERN_CHARS = set(map(chr, range(0x21, 0x7F))) - {"|"}
_NO_SOLVE = SolverReport(status="none", iterations=0, solve_ms=0.0)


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


# --------------------------------------------------------------------------------------
# admit: request -> StagePost (checked once, values as vectors)
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class StagePost:
    """A stage post admitted against the served schema.

    ``inputs``: stage k's measurements X_k as a vector (schema order and units).
    ``planned``: the request's ``downstream_nominal`` per later stage as input vectors
    (schema order and units; NaN where the request leaves an input to the line's latest or
    the bundle's setting).  ``fingerprint``: the request's hash ("" without a key).
    """

    k: int
    request: MeasurementRequest
    inputs: np.ndarray
    planned: dict[int, np.ndarray]
    idempotency_key: str | None
    fingerprint: str


def check_idempotency_key(key: str | None) -> str | None:
    """A key is 1..255 printable ASCII characters without '|'; raises ServiceError 422."""
    if key is None:
        return None
    if not 1 <= len(key) <= 255 or not set(key) <= _IDEM_PATTERN_CHARS:
        raise ServiceError(422, "invalid_idempotency_key",
                           "Idempotency-Key must be 1 to 255 printable ASCII characters "
                           "without spaces or '|'", field="Idempotency-Key")
    return key


def request_fingerprint(k: int, req: MeasurementRequest) -> str:
    """sha256 of the stage and the parsed request in a canonical form: names sorted in
    every map, absent and empty maps alike, the timestamp in UTC; so the same post gives the
    same fingerprint whatever order its names arrived in, and over HTTP or gRPC."""
    d = req.model_dump(mode="python", exclude_none=True)
    for name in ("quality", "downstream_nominal"):
        if not d.get(name):
            d.pop(name, None)
    if "downstream_nominal" in d:
        d["downstream_nominal"] = {str(j): v for j, v in d["downstream_nominal"].items()}
    if "timestamp" in d:
        d["timestamp"] = d["timestamp"].astimezone(_dt.UTC).isoformat()
    text = json.dumps(d, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(f"{k}|{text}".encode()).hexdigest()


def rejected_value(e: ValueRejected, where: str, what: str) -> ServiceError:
    """The 422 of a value :meth:`StageSchema.values` refused, for request field `where`."""
    if e.reason == "unknown":
        return ServiceError(422, f"unknown_{what}", f"{where}.{e.name}: {e}",
                            field=f"{where}.{e.name}", stage=e.stage)
    if e.reason == "missing":
        return ServiceError(422, "missing_measurement", f"{where}: {e}",
                            field=f"{where}.{e.name}", stage=e.stage)
    return ServiceError(422, "out_of_range", f"{where}.{e}", field=f"{where}.{e.name}",
                        stage=e.stage)


def admit(schema: StageSchema, k: int, req: MeasurementRequest, idempotency_key: str | None,
          *, lines: Collection[str] | None = None) -> StagePost:
    """Check a post of stage k against `schema` (once) and convert its values to vectors;
    `lines`: the line ids served (None: any).

    Raises :class:`ServiceError`: 404 ``unknown_stage``/``unknown_line``, 422
    ``invalid_idempotency_key``, ``unknown_measurement``, ``missing_measurement``,
    ``out_of_range``, ``unknown_quality``, ``unknown_input``, ``invalid_downstream_stage``.
    """
    n = schema.n_stages
    if not 1 <= k <= n:
        raise ServiceError(404, "unknown_stage",
                           f"stage {k} does not exist: line {schema.line!r} has stages 1..{n}",
                           field="k", stage=k)
    if lines is not None and req.line_id not in lines:
        raise ServiceError(404, "unknown_line",
                           f"line_id {req.line_id!r} is not a line served here; lines: "
                           f"{sorted(lines or ())}", field="line_id")
    key = check_idempotency_key(idempotency_key)
    fp = request_fingerprint(k, req) if key is not None else ""
    try:
        x = schema.values(k, req.measurements)
    except ValueRejected as e:
        raise rejected_value(e, "measurements", "measurement") from None
    if req.quality:
        try:
            schema.values(k, req.quality, kind="quality", exact=False)
        except ValueRejected as e:
            raise rejected_value(e, "quality", "quality") from None
    planned: dict[int, np.ndarray] = {}
    for j, values in (req.downstream_nominal or {}).items():
        if not k < j <= n:
            raise ServiceError(
                422, "invalid_downstream_stage",
                f"downstream_nominal.{j}: only later stages {k + 1}..{n} can be planned "
                f"after stage {k}", field=f"downstream_nominal.{j}", stage=j)
        try:
            planned[j] = schema.values(j, values, exact=False)
        except ValueRejected as e:
            raise rejected_value(e, f"downstream_nominal.{j}", "input") from None
    return StagePost(k, req, x, planned, key, fp)


# --------------------------------------------------------------------------------------
# plan: (post, model, stored state) -> what is answered and stored
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class PostPlan:
    """What one post answers and stores: ``commit`` (the new state, for the store's
    compare-and-set) and ``result`` (the answer, once committed); ``clips``: (stage, input,
    source) of every value clipped into the line's envelope (counted once committed)."""

    commit: Commit
    result: PostResult
    clips: list[tuple[int, str, str]] = field(default_factory=list)


def plan_post(model: ServedModel, post: StagePost, state: ProductState | None, rev: int, *,
              line_settings: Callable[[], Mapping[int, Mapping[str, float]]],
              deadline_s: float, now: _dt.datetime | None = None,
              advisory: bool = False, line_control: LineControl | None = None) -> PostPlan:
    """The answer to `post` for a product in `state` (revision `rev`) under `model`.

    ``line_settings`` reads the line's latest measured inputs (called only when downstream
    stages are planned); ``deadline_s``: the solve's wall-time budget; ``now``: the stage
    time when the request has none (default: the clock); ``advisory``: the line runs in
    advisory mode (the answer says so; nothing else changes); ``line_control``: the line's
    operating point, envelope and feedback (:mod:`~koopline.service.line_control`): the
    downstream settings are based on the operating point and clipped into the envelope, the
    solve is boxed by it and its targets corrected, the commands finished inside it, and
    what was clipped is flagged in ``warnings`` (None: the bundle's nominal settings and the
    schema's bounds only).  Writes nothing.  Raises
    :class:`ServiceError` 409 (``missing_stage``, ``product_complete``,
    ``stage_already_recorded``, ``replay_out_of_range``).
    """
    k, req = post.k, post.request
    schema = model.schema
    n = schema.n_stages
    _check_order(state, k, n, req.product_id)
    stages = state.stages if state is not None else []

    # latent state after stage k-1, under the served model (replayed after a switch); the
    # product's qualities so far: measured where posted, else predicted
    tracked: dict[str, float] = {}
    h_prev = model.stored_latent(state) if state is not None else None
    if h_prev is not None or not stages:
        for rec in stages:
            tracked.update(rec.predicted_quality)
    else:  # recorded under another model (or unusable): replay, predictions too
        h_prev, replayed = _replay(model, state, k)
        tracked.update(replayed)
    for rec in stages:
        tracked.update(rec.quality)
    h, y = model.step(k, h_prev, post.inputs)
    predicted = dict(zip(schema.stage(k).quality_names, y.tolist(), strict=True))
    tracked.update(predicted)
    measured = req.quality or {}
    tracked.update(measured)
    ts = req.timestamp or now or _dt.datetime.now(_dt.UTC)

    warnings: list[str] = []
    clips: list[tuple[int, str, str]] = []
    if line_control is not None:
        warnings, clips = line_control.check_measurements(model, k, req.measurements)
    if k < n:
        previous = None
        if stages:  # this product's plan from its last stage
            previous = {j: {name: c.delta for name, c in cmds.items()}
                        for j, cmds in stages[-1].commands.items() if j > k} or None
        if line_control is None:
            res = model.controller.solve_planned(
                k, h, _downstream_nominal(model, post, line_settings()), tracked,
                previous=previous, deadline_s=deadline_s)
            commands, deviation = _wire_commands(res)
        else:
            lp = line_control.plan(req.line_id, model, k, req.downstream_nominal or {},
                                   line_settings())
            warnings += lp.warnings
            clips += lp.clips
            base = {j: np.array([lp.base[j][name] for name in schema.stage(j).input_names],
                                dtype=float) for j in range(k + 1, n + 1)}
            corrections: dict[str, float | QualityCorrection] = {
                q: b for q, (b, _) in lp.corrections.items()}
            if any(g for _, g in lp.corrections.values()):
                ref = _reference(model, line_control, req.line_id,
                                 [*_recorded_inputs(schema, stages), post.inputs,
                                  *(base[j] for j in range(k + 1, n + 1))])
                corrections = {q: QualityCorrection(b, g, ref[q]) if g else b
                               for q, (b, g) in lp.corrections.items()}
            res = model.controller.solve_planned(
                k, h, base, tracked, previous=previous, deadline_s=deadline_s, box=lp.box,
                corrections=corrections)
            commands, deviation = _wire_commands(res)
            commands = line_control.finish(req.line_id, lp, commands, res.fallback)
        solver = SolverReport(status=res.status, iterations=res.iterations,
                              solve_ms=res.solve_s * 1e3)
        deadline_met, fallback = res.deadline_met, res.fallback
    else:
        commands, deviation = {}, {}
        solver, deadline_met, fallback = _NO_SOLVE, True, False

    resp = MeasurementResponse(
        product_id=req.product_id, line_id=req.line_id, stage=k, model_version=model.version,
        timestamp=ts, commands=commands, predicted_deviation=deviation, solver=solver,
        deadline_met=deadline_met, fallback=fallback, advisory=advisory, warnings=warnings)
    result = PostResult(resp, None, False)
    record = StageRecord(
        stage=k, timestamp=ts, model_version=model.version, measurements=req.measurements,
        quality=measured, predicted_quality=predicted, commands=commands, solver=solver,
        fallback=fallback)
    new_state = ProductState(
        line_id=req.line_id, product_id=req.product_id, model_version=model.version,
        last_stage=k, latent=h.tolist(), stages=[*stages, record])
    key = post.idempotency_key
    commit = Commit(state=new_state, expected_rev=rev, stage=k, stage_inputs=req.measurements,
                    idempotency_key=key,
                    idempotency=IdempotencyRecord(post.fingerprint, result.body)
                    if key is not None else None, complete=k == n)
    return PostPlan(commit, result, clips)


def _recorded_inputs(schema: StageSchema, stages) -> list[np.ndarray]:
    return [schema.values(rec.stage, rec.measurements) for rec in stages]


def _reference(model: ServedModel, line_control: LineControl, line_id: str,
               inputs: list[np.ndarray]) -> dict[str, float]:
    """quality -> the model's prediction for a product of stages 1..len(`inputs`) with
    these inputs, their commanded ones at the line's operating point (the reference of the
    gain feedback, :mod:`service.feedback`)."""
    out: dict[str, float] = {}
    h = None
    for j, x in enumerate(inputs, start=1):
        h, y = model.step(j, h, line_control.reference_inputs(line_id, model, j, x))
        out.update(zip(model.schema.stage(j).quality_names, y.tolist(), strict=True))
    return out


def recorded_reference(model: ServedModel, line_control: LineControl, state: ProductState,
                       k: int) -> dict[str, float] | None:
    """The gain feedback's reference for stage k of a recorded product (its recorded
    measurements of stages 1..k, commanded inputs at the operating point); None when the
    line learns no gain or the records do not fit the served model."""
    if not line_control.gains(state.line_id):
        return None
    try:
        inputs = _recorded_inputs(model.schema, state.stages[:k])
    except ValueRejected:
        return None
    return _reference(model, line_control, state.line_id, inputs)


def _check_order(state: ProductState | None, k: int, n: int, pid: str) -> None:
    last = state.last_stage if state is not None else 0
    if last == k - 1:
        return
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


def _replay(model: ServedModel, state: ProductState, k: int
            ) -> tuple[np.ndarray | None, dict[str, float]]:
    """The latent after the product's recorded stages and their predicted qualities, under
    `model` (same line layout: activation refuses another; the served bundle's ranges may
    be narrower than the old one's: 409 then)."""
    schema = model.schema
    h: np.ndarray | None = None
    predicted: dict[str, float] = {}
    for rec in state.stages:
        try:
            x = schema.values(rec.stage, rec.measurements)
        except ValueRejected as e:
            raise ServiceError(
                409, "replay_out_of_range",
                f"product {state.product_id!r} was recorded under "
                f"{state.model_version or 'another model'} and cannot be continued under "
                f"{model.version}: its stage {rec.stage} {e}", field="product_id",
                stage=k) from None
        h, y = model.step(rec.stage, h, x)
        predicted.update(zip(schema.stage(rec.stage).quality_names, y.tolist(), strict=True))
    return h, predicted


def _downstream_nominal(model: ServedModel, post: StagePost,
                        latest: Mapping[int, Mapping[str, float]]) -> dict[int, np.ndarray]:
    """Settings of stages k+1..N as input vectors: the request's, else the line's latest,
    else the bundle's."""
    schema = model.schema
    out = {}
    for j in range(post.k + 1, schema.n_stages + 1):
        x = model.nominal_vectors[j - 1].copy()
        seen = latest.get(j)
        if seen:
            index = schema.stage(j).input_index
            for name, v in seen.items():
                i = index.get(name)
                if i is not None:
                    x[i] = v
        planned = post.planned.get(j)
        if planned is not None:
            given = ~np.isnan(planned)
            x[given] = planned[given]
        out[j] = x
    return out


def _wire_commands(res: FeedforwardResult) -> tuple[dict[int, dict[str, Command]],
                                                    dict[int, dict[str, PredictedDeviation]]]:
    """The solver's vectors as the wire's commands and predicted deviations (the one
    mapping; a deviation is left out where the model's prediction is not finite)."""
    commands: dict[int, dict[str, Command]] = {}
    deviation: dict[int, dict[str, PredictedDeviation]] = {}
    pr = res.problem
    if pr is None:
        return commands, deviation
    for dec, d, sp in zip(pr.decisions, res.delta_vector.tolist(), res.setpoint_vector.tolist(),
                          strict=True):
        commands.setdefault(dec.stage, {})[dec.name] = Command(delta=d, setpoint=sp)
    for qt, w0, w1 in zip(pr.qualities, res.deviation_without.tolist(),
                          res.deviation_with.tolist(), strict=True):
        if math.isfinite(w0) and math.isfinite(w1):
            deviation.setdefault(qt.stage, {})[qt.name] = PredictedDeviation(without=w0, with_=w1)
    return commands, deviation
