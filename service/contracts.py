"""Wire contracts of the control service: the JSON bodies of its HTTP API.

This module imports only pydantic and the standard library, so that clients (the
simulator's closed-loop client, gateways, the load generator) can build and read the
service's messages without FastAPI, CasADi or the model.  The gRPC messages in
``service/grpc_api/koopline.proto`` mirror these one to one.

Units: every measurement, quality, command delta and set point is in the unit the line's
stage schema declares for that variable (``GET /schema``).  Stage numbers are 1-based.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field

__all__ = [
    "ID_PATTERN",
    "ActivationResponse",
    "DriftReport",
    "EnvelopeEntry",
    "FeedbackReport",
    "LineResponse",
    "OperatingPointRequest",
    "OperatingPointResponse",
    "QualityPostRequest",
    "QualityPostResponse",
    "Command",
    "ErrorBody",
    "FiniteFloat",
    "MeasurementRequest",
    "MeasurementResponse",
    "ModelEntry",
    "ModelsResponse",
    "PredictedDeviation",
    "ProductRecord",
    "ReadinessResponse",
    "SchemaResponse",
    "SolverReport",
    "SolverStatus",
    "StageRecord",
    "StateHealth",
]

#: product and line ids: printable, no spaces or slashes (they appear in URL paths)
ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._:\-]{0,127}$"

#: a JSON number that is finite; strings and booleans are refused (no silent coercion)
FiniteFloat = Annotated[float, Field(strict=True, allow_inf_nan=False)]

#: ``optimal``/``deadline``/``failed``/``infeasible`` come from the solver;
#: ``none`` means there was nothing to solve (the last stage).
SolverStatus = Literal["optimal", "deadline", "failed", "infeasible", "fallback", "none"]


class _Wire(BaseModel):
    model_config = ConfigDict(extra="forbid")


class MeasurementRequest(_Wire):
    """Body of ``POST /stages/{k}/measurements``: product `product_id` has passed stage k."""

    product_id: str = Field(pattern=ID_PATTERN, description="the product (web segment, part) id")
    line_id: str = Field(default="default", pattern=ID_PATTERN, description="the line instance")
    measurements: dict[str, FiniteFloat] = Field(
        description="exactly stage k's declared inputs X_k, name -> value in the schema's unit"
    )
    quality: dict[str, FiniteFloat] | None = Field(
        default=None,
        description="measured qualities Y_k of stage k, when the line measures them there "
        "(used as tracking targets downstream and recorded for monitoring)",
    )
    timestamp: AwareDatetime | None = Field(
        default=None, description="RFC 3339 time the product left stage k; server time if absent"
    )
    downstream_nominal: dict[int, dict[str, FiniteFloat]] | None = Field(
        default=None,
        description="planned settings of later stages, stage -> {input -> value}; inputs left "
        "out come from the line's latest reported settings, else the bundle's operating point",
    )


class Command(_Wire):
    """One controllable input's adjustment for a downstream stage."""

    delta: float = Field(description="ΔX, in the input's unit")
    setpoint: float = Field(description="nominal + ΔX: the set point to apply, in the input's unit")


class PredictedDeviation(_Wire):
    """Predicted deviation of one downstream quality from its target (quality's unit)."""

    model_config = ConfigDict(extra="forbid", serialize_by_alias=True, validate_by_name=True,
                              validate_by_alias=True)

    without: float = Field(description="with the nominal settings (no commands)")
    with_: float = Field(alias="with", description="with the returned commands applied")


class SolverReport(_Wire):
    status: SolverStatus
    iterations: int = Field(ge=0)
    solve_ms: float = Field(ge=0, description="wall time of the solve, milliseconds")


class MeasurementResponse(_Wire):
    """Answer to a stage post: the commands ΔX_{k+1..N} and what they are predicted to do."""

    product_id: str
    line_id: str
    stage: int
    model_version: str
    timestamp: datetime = Field(description="the stage time recorded for the product")
    commands: dict[int, dict[str, Command]] = Field(
        description="downstream stage -> controllable input -> command; empty at the last stage"
    )
    predicted_deviation: dict[int, dict[str, PredictedDeviation]] = Field(
        description="downstream stage -> quality -> deviation from target without/with commands"
    )
    solver: SolverReport
    deadline_met: bool = Field(description="the solve finished within the latency budget")
    fallback: bool = Field(
        description="the solve failed or timed out: the commands hold the planning base "
        "clipped into the envelope (ΔX = 0 where it was inside), or return to the line's "
        "operating point where the line is configured so (fallback = recipe)")
    advisory: bool = Field(
        default=False, description="the line runs in advisory mode (KOOPLINE_ADVISORY_LINES): "
        "the commands are recommendations for an operator, not to be applied by the gateway")
    warnings: list[str] = Field(
        default_factory=list, description="what was flagged: values outside the envelope "
        "that were clipped for planning, a drift hold, a step limit that yielded")


class ErrorBody(_Wire):
    """Every 4xx/5xx answer.  `field` names the offending field (dotted path) when one does."""

    error: str = Field(description="machine-readable code, e.g. 'invalid_measurement'")
    message: str = Field(description="what is wrong, for a line engineer")
    field: str | None = Field(default=None, description="dotted path of the offending field")
    stage: int | None = Field(default=None, description="the stage concerned")
    expected_stage: int | None = Field(
        default=None, description="409: the stage this product must be posted for next"
    )


class StageRecord(_Wire):
    """What the service recorded for one stage of one product."""

    stage: int
    timestamp: datetime
    model_version: str
    measurements: dict[str, float]
    quality: dict[str, float] = Field(default_factory=dict, description="measured, if posted")
    predicted_quality: dict[str, float] = Field(
        default_factory=dict, description="the model's prediction of this stage's qualities"
    )
    commands: dict[int, dict[str, Command]] = Field(default_factory=dict)
    solver: SolverReport
    fallback: bool = False


class ProductRecord(_Wire):
    """``GET /products/{id}``: a product's state and the commands issued, for traceability."""

    product_id: str
    line_id: str
    last_stage: int
    n_stages: int
    complete: bool
    model_version: str
    stages: list[StageRecord]


class SchemaResponse(_Wire):
    model_version: str
    schema_: dict[str, Any] = Field(alias="schema", description="the active stage schema")
    nominal_inputs: dict[int, dict[str, float]] = Field(
        description="the bundle's nominal operating point per stage (schema units)"
    )
    model_config = ConfigDict(extra="forbid", serialize_by_alias=True, validate_by_name=True,
                              validate_by_alias=True)


class ModelEntry(_Wire):
    version: str
    kind: str | None = None
    active_in_registry: bool = False
    serving: bool = False
    error: str | None = Field(default=None, description="why this bundle cannot be opened")


class ModelsResponse(_Wire):
    serving: str | None
    models: list[ModelEntry]


class ActivationResponse(_Wire):
    serving: str
    previous: str | None
    persisted: bool = Field(description="the registry's active alias now names this version")
    warm_s: float = Field(description="seconds spent loading and warming the solver")


class StateHealth(_Wire):
    """The product state store as the last background check found it (never waited on)."""

    backend: str = Field(description="'memory' or 'redis'")
    up: bool = Field(description="the store answered its last check")
    checked_s_ago: float | None = Field(
        default=None, description="seconds since that check (None: checked on every call)")
    state_lost: int = Field(
        default=0, description="times the store was found to have lost its contents (a new "
        "store epoch: e.g. Redis restarted without persistence)")
    state_lost_s_ago: float | None = Field(
        default=None, description="seconds since the last such loss; within a TTL of it, "
        "products missing from the store get 409 state_lost")


class ReadinessResponse(_Wire):
    ready: bool
    model_version: str | None = None
    reason: str | None = None
    state: StateHealth | None = Field(default=None, description="the state store's health")


# --- the line: operating point, envelope, feedback, drift (plant-floor.md §1-3) --------------

class OperatingPointRequest(_Wire):
    """Body of ``PUT /lines/{line_id}/operating-point`` (admin token): the line's recipe."""

    values: dict[str, FiniteFloat] = Field(
        min_length=1, description="input name -> value, schema units; any inputs of any stage "
        "(the others keep their next source: line config file, schema nominal, training mean)")
    expected_version: int | None = Field(
        default=None, ge=0, description="refuse (409) unless the registered version is this "
        "one (0: none registered yet): no lost update between two admins")
    changed_by: str = Field(default="admin", pattern=r"^[ -~]{1,64}$",
                            description="who makes the change (audit log)")
    comment: str = Field(default="", max_length=500, description="why (audit log)")


class OperatingPointResponse(_Wire):
    """The line's operating point as the service uses it now."""

    line_id: str
    version: int = Field(description="registered version (0: none registered)")
    values: dict[int, dict[str, float]] = Field(description="stage -> input -> value")
    sources: dict[int, dict[str, str]] = Field(
        description="stage -> input -> where the value comes from: registered, line_config, "
        "schema_nominal or training_mean")
    changed_by: str | None = None
    changed_at: datetime | None = None
    warnings: list[str] = Field(default_factory=list)


class EnvelopeEntry(_Wire):
    """The safety envelope of one controllable input on a line now."""

    stage: int
    input: str
    bounds: tuple[float, float] = Field(description="absolute limits of a set point")
    max_delta: float | None = Field(description="largest |set point − operating point|")
    max_step: float | None = Field(
        description="largest change between consecutive products' set points on the line")
    low: float = Field(description="the lowest set point admissible now")
    high: float = Field(description="the highest set point admissible now")
    last_setpoint: float | None = Field(description="the last set point commanded on the line")
    lag_s: float | None = Field(
        default=None, description="time constant [s] with which the line's actuator follows "
        "a command on this input (line config, else schema; null: not declared)")
    commanded: bool = Field(
        default=True, description="false: the actuator lags more than the line's lead_s, so "
        "answers plan the product with the input's reading and do not command it")


class FeedbackReport(_Wire):
    """Bias correction and drift of one quality of one stage on a line."""

    stage: int
    quality: str
    samples: int = Field(description="measured qualities seen since the model was switched in")
    correction: float = Field(description="bias b added to the model's predictions (EWMA, "
                              "bounded)")
    gain: float = Field(default=0.0, description="gain correction g [-]: the prediction's "
                        "commanded effect φ (vs the operating point) counts (1 + g) times; "
                        "bounded by feedback.max_gain, 0 when off")
    raw_residual: float | None = Field(description="EWMA of measured − predicted (uncorrected)")
    corrected_residual: float | None = Field(
        description="EWMA of measured − (predicted + correction + gain·φ)")
    z: float | None = Field(description="raw residual EWMA / its std under the bundle's "
                            "validation residuals (None: the bundle has none for this quality)")
    state: Literal["ok", "drifting", "out_of_model"]


class DriftReport(_Wire):
    state: Literal["ok", "drifting", "out_of_model"] = Field(description="the worst quality's")
    policy: Literal["warn", "hold"]


class LineResponse(_Wire):
    """``GET /lines/{line_id}``."""

    line_id: str
    model_version: str
    operating_point: OperatingPointResponse
    envelope: list[EnvelopeEntry]
    fallback: Literal["hold", "recipe"]
    feedback_enabled: bool
    feedback: list[FeedbackReport]
    drift: DriftReport
    clipped_values: int = Field(description="out-of-envelope values clipped for planning")


class QualityPostRequest(_Wire):
    """Body of ``POST /products/{id}/stages/{k}/quality``: qualities measured downstream."""

    line_id: str = Field(default="default", pattern=ID_PATTERN)
    quality: dict[str, FiniteFloat] = Field(min_length=1, description="name -> measured value")


class QualityPostResponse(_Wire):
    product_id: str
    line_id: str
    stage: int
    residual: dict[str, float] = Field(description="measured − predicted per quality")
