"""The stage schema: a manufacturing line's layout as data.

A :class:`StageSchema` lists the stages in order; for each stage the process inputs X_k
and quality indices Y_k with units and physical ranges, which inputs are controllable
(decision variables of the feed-forward controller) with their admissible bounds, and the
controller's target for each quality.  The R2R line is one schema; any user's line is
another.  Every part of koopline (simulator datasets, training, bundles, controller,
service) reads this one format, stored as JSON.

Variable names are unique across the whole line, so a dataset row (one product followed
through all stages) has one column per variable.

Format versions: 2 adds three optional fields per input (``nominal``, the recipe value;
``lag_s``, the time constant with which the plant follows a set point; ``max_step``, the
largest change between consecutive products' commands).  Version-1 schemas (the shipped
bundles) stay readable and serialise exactly as before: a field left unset is not written.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    ValidationError,
    model_serializer,
    model_validator,
)

FORMAT_VERSION = 2
"""the format this koopline writes"""
READABLE_FORMAT_VERSIONS = (1, 2)
"""the formats it reads"""
V2_INPUT_FIELDS = ("nominal", "lag_s", "max_step")
"""input fields that need format version 2"""

__all__ = [
    "FORMAT_VERSION",
    "READABLE_FORMAT_VERSIONS",
    "Input",
    "Quality",
    "QualityTarget",
    "SchemaError",
    "Stage",
    "StageSchema",
    "ValueRejected",
    "validation_summary",
]


class SchemaError(ValueError):
    """A stage schema (or data checked against one) is invalid; the message says where."""


class ValueRejected(SchemaError):
    """Values checked against a stage were refused (:meth:`StageSchema.values`).

    ``reason``: ``unknown`` (a name the stage does not have), ``missing`` (an exact set
    lacks a name; ``name`` is the first missing one) or ``invalid`` (not a finite number in
    the variable's physical range); ``name``: the variable concerned; ``stage``: 1-based.
    """

    def __init__(self, message: str, *, stage: int,
                 reason: Literal["unknown", "missing", "invalid"], name: str) -> None:
        super().__init__(message)
        self.stage, self.reason, self.name = stage, reason, name


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class Variable(_Frozen):
    name: str = Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$", description="unique across the line")
    unit: str = Field(description="SI or plant unit, e.g. 'N', 'm', 'degC', 'm/s'")
    description: str = ""
    physical_range: tuple[float, float] = Field(
        description="[low, high] in `unit`: values outside are rejected as bad input"
    )

    @model_validator(mode="after")
    def _range_ordered(self) -> Variable:
        lo, hi = self.physical_range
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"{self.name}: physical_range must be finite with low < high")
        return self

    def check_value(self, value: float) -> None:
        """Raise :class:`SchemaError` naming this variable if `value` is not admissible."""
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise SchemaError(f"{self.name}: expected a number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise SchemaError(f"{self.name}: value {value} is not finite")
        lo, hi = self.physical_range
        if not lo <= value <= hi:
            raise SchemaError(
                f"{self.name}: {value} {self.unit} is outside the physical range [{lo}, {hi}]"
            )


class Input(Variable):
    """A process input X_{k,i}.  Controllable inputs are decision variables of the OCP."""

    controllable: bool = False
    bounds: tuple[float, float] | None = Field(
        default=None,
        description="admissible set-point range [low, high] in `unit` (controllable inputs)",
    )
    max_delta: float | None = Field(
        default=None, gt=0, description="admissible |ΔX| of one command, in `unit`"
    )
    rate_limit: float | None = Field(
        default=None, gt=0,
        description="optional max |ΔX| change between one product's successive re-solves")
    nominal: float | None = Field(
        default=None, description="(format 2) the recipe value of this input at the line's "
        "operating point, in `unit`; inside `bounds` (controllable) and the physical range")
    lag_s: float | None = Field(
        default=None, ge=0, description="(format 2, controllable inputs) time constant [s] "
        "with which the plant's measured response follows this set point (first order)")
    max_step: float | None = Field(
        default=None, gt=0, description="(format 2, controllable inputs) largest change of "
        "the commanded set point between consecutive products on a line, in `unit`")

    @model_serializer(mode="wrap")
    def _omit_unset_v2(self, handler: SerializerFunctionWrapHandler) -> dict:
        # a version-1 schema dumps byte for byte as before (bundle content hashes)
        d = handler(self)
        for f in V2_INPUT_FIELDS:
            if d.get(f) is None:
                d.pop(f, None)
        return d

    @model_validator(mode="after")
    def _controllable_has_bounds(self) -> Input:
        if self.controllable and self.bounds is None:
            raise ValueError(f"{self.name}: a controllable input needs `bounds`")
        if self.bounds is not None:
            lo, hi = self.bounds
            plo, phi = self.physical_range
            if not (lo < hi and plo <= lo and hi <= phi):
                raise ValueError(
                    f"{self.name}: bounds {self.bounds} must satisfy low < high and lie "
                    f"inside the physical range {self.physical_range}"
                )
        if self.nominal is not None:
            lo, hi = self.bounds or self.physical_range
            if not (math.isfinite(self.nominal) and lo <= self.nominal <= hi):
                raise ValueError(f"{self.name}: nominal {self.nominal} must lie inside "
                                 f"{'bounds' if self.bounds else 'the physical range'} [{lo}, {hi}]")
        if not self.controllable:
            bad = [f for f in ("lag_s", "max_step") if getattr(self, f) is not None]
            if bad:
                raise ValueError(f"{self.name}: {bad} apply to controllable inputs only")
        return self


class QualityTarget(_Frozen):
    """What the controller drives a quality to.

    - ``nominal``: the quality the model predicts for the product under nominal operation
      at every stage (the paper's ΔY = MLP(H) − MLP(H_nom)).
    - ``track``: the same product's value of quality ``quality`` at an earlier stage
      (R2R: l2 and l3 track l1); measured if the gateway sent it, else predicted.
    """

    kind: Literal["nominal", "track"] = "nominal"
    quality: str | None = Field(default=None, description="tracked quality name (kind=track)")

    @model_validator(mode="after")
    def _track_names_quality(self) -> QualityTarget:
        if self.kind == "track" and not self.quality:
            raise ValueError("a 'track' target must name the tracked `quality`")
        return self


class Quality(Variable):
    """A quality index Y_{k,j}."""

    target: QualityTarget = QualityTarget()
    weight: float = Field(default=1.0, ge=0, description="default diagonal Q weight")


class Stage(_Frozen):
    name: str = Field(description="display name, e.g. 'I'")
    inputs: list[Input] = Field(min_length=1)
    qualities: list[Quality] = Field(min_length=1)

    @property
    def input_names(self) -> list[str]:
        return [v.name for v in self.inputs]

    @property
    def quality_names(self) -> list[str]:
        return [v.name for v in self.qualities]

    @property
    def controllable(self) -> list[Input]:
        return [v for v in self.inputs if v.controllable]

    @functools.cached_property
    def input_index(self) -> dict[str, int]:
        """Input name -> its position in the stage's input vector."""
        return {v.name: i for i, v in enumerate(self.inputs)}

    @functools.cached_property
    def _by_name(self) -> dict[str, dict[str, tuple[int, Variable]]]:
        return {kind: {v.name: (i, v) for i, v in enumerate(variables)}
                for kind, variables in (("input", self.inputs), ("quality", self.qualities))}


class StageSchema(_Frozen):
    """A line: stages in order (stage k is ``stages[k-1]``, 1-based on the wire)."""

    format_version: int = FORMAT_VERSION
    line: str = Field(description="line name")
    description: str = ""
    id_column: str = Field(default="product_id", description="dataset column: product id")
    group_column: str | None = Field(
        default="trial", description="dataset column grouping rows into runs/trials, if any"
    )
    stages: list[Stage] = Field(min_length=2)

    @model_validator(mode="after")
    def _consistent(self) -> StageSchema:
        if self.format_version not in READABLE_FORMAT_VERSIONS:
            raise ValueError(
                f"schema format_version {self.format_version} is not supported "
                f"(this koopline reads {list(READABLE_FORMAT_VERSIONS)})"
            )
        if self.format_version < 2:
            for st in self.stages:
                for v in st.inputs:
                    used = [f for f in V2_INPUT_FIELDS if getattr(v, f) is not None]
                    if used:
                        raise ValueError(f"input {v.name!r} uses {used}, which need "
                                         "format_version 2")
        seen: dict[str, int] = {}
        for k, st in enumerate(self.stages, start=1):
            for v in [*st.inputs, *st.qualities]:
                if v.name in seen:
                    raise ValueError(
                        f"variable {v.name!r} appears in stage {seen[v.name]} and stage {k}: "
                        "names must be unique across the line"
                    )
                seen[v.name] = k
        for k, st in enumerate(self.stages, start=1):
            for q in st.qualities:
                if q.target.kind == "track":
                    src = q.target.quality
                    if src not in seen or seen[src] >= k or src not in self.quality_names:
                        raise ValueError(
                            f"quality {q.name!r} (stage {k}) tracks {src!r}, which must be a "
                            "quality of an earlier stage"
                        )
        if self.id_column in seen or (self.group_column and self.group_column in seen):
            raise ValueError("id_column/group_column clash with a variable name")
        return self

    # --- lookups -------------------------------------------------------------------
    @property
    def n_stages(self) -> int:
        return len(self.stages)

    @property
    def input_names(self) -> list[str]:
        return [n for st in self.stages for n in st.input_names]

    @property
    def quality_names(self) -> list[str]:
        return [n for st in self.stages for n in st.quality_names]

    def stage(self, k: int) -> Stage:
        """Stage k, 1-based; raises :class:`SchemaError` for an unknown stage."""
        if not 1 <= k <= self.n_stages:
            raise SchemaError(f"stage {k} does not exist: this line has stages 1..{self.n_stages}")
        return self.stages[k - 1]

    def stage_of(self, name: str) -> int:
        """1-based stage of a variable name."""
        for k, st in enumerate(self.stages, start=1):
            if name in st.input_names or name in st.quality_names:
                return k
        raise SchemaError(f"unknown variable {name!r}")

    def quality_key(self, k: int, name: str) -> str:
        """Stable key "<stage name>.<quality>" used in reports and results files."""
        return f"{self.stage(k).name}.{name}"

    def values(self, k: int, values: Mapping[str, float], *,
               kind: Literal["input", "quality"] = "input", exact: bool = True) -> np.ndarray:
        """Stage k's inputs (or qualities) from `values` (name -> value, schema units) as one
        vector in schema order, every value checked: the one check of values against the
        schema, for any caller (service, controller, datasets).

        ``exact``: `values` must name exactly the stage's variables; otherwise a partial set,
        its absent variables NaN in the vector.  Raises :class:`ValueRejected`: an unknown
        name first (in `values`' order), then a missing one, then a value that is not a
        finite number inside its physical range.
        """
        st = self.stage(k)
        by = st._by_name[kind]
        for name in values:
            if name not in by:
                raise ValueRejected(
                    f"stage {k} ({st.name}) has no {kind} {name!r}; expected "
                    f"{'exactly ' if exact else 'some of '}{sorted(by)}",
                    stage=k, reason="unknown", name=name)
        if exact and len(values) != len(by):
            missing = [n for n in by if n not in values]
            raise ValueRejected(
                f"stage {k} ({st.name}) needs {missing} as well (expected exactly {list(by)})",
                stage=k, reason="missing", name=missing[0])
        out = np.full(len(by), np.nan)
        for name, v in values.items():
            i, var = by[name]
            try:
                var.check_value(v)
            except SchemaError as e:
                raise ValueRejected(str(e), stage=k, reason="invalid", name=name) from None
            out[i] = v
        return out

    def input_vector(self, k: int, values: Mapping[str, float]) -> np.ndarray:
        """Exactly stage k's inputs, each in its physical range, as a vector (schema order)."""
        return self.values(k, values)

    def check_inputs(self, k: int, values: Mapping[str, float]) -> None:
        """Check that `values` are exactly stage k's inputs, each in its physical range."""
        self.values(k, values)

    def check_qualities(self, k: int, values: Mapping[str, float]) -> None:
        """Check a (possibly partial) set of stage k's qualities."""
        self.values(k, values, kind="quality", exact=False)

    # --- files ---------------------------------------------------------------------
    def to_json(self) -> str:
        return self.model_dump_json(indent=2)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(self.to_json() + "\n")
        return path

    @classmethod
    def from_json(cls, text: str, *, source: str = "schema") -> StageSchema:
        try:
            return cls.model_validate(json.loads(text))
        except json.JSONDecodeError as e:
            raise SchemaError(f"{source}: not valid JSON ({e})") from None
        except ValidationError as e:
            raise SchemaError(f"{source}: invalid stage schema: {validation_summary(e)}") from None

    @classmethod
    def load(cls, path: str | Path) -> StageSchema:
        path = Path(path)
        if not path.is_file():
            raise SchemaError(f"schema file {path} does not exist")
        return cls.from_json(path.read_text(), source=str(path))


def validation_summary(e: ValidationError) -> str:
    """A pydantic error as one line: ``field.path: message; ...``."""
    parts = []
    for err in e.errors():
        loc = ".".join(str(x) for x in err["loc"])
        parts.append(f"{loc}: {err['msg']}" if loc else err["msg"])
    return "; ".join(parts)
