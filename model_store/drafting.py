"""Draft a stage schema from a recorded table, and check a schema and its data (torch-free).

`koopline line init` and `koopline line check` are built on these functions:

- :func:`draft_schema` groups a table's columns into stages (by a naming pattern such as
  ``^(?P<stage>[a-z]+)_`` or by a mapping file), takes each variable's physical range from
  the data with a margin, and leaves what only the line's engineer knows blank: units are
  empty, no input is controllable, every quality has weight 0 (not an objective) until the
  engineer names a target for it.
- :func:`check_line` names every problem of a schema file and, optionally, its data: the
  schema field (``stages[2].inputs[0] (heat_power).bounds``), the column and the rows.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from koopline.model_store.dataset import column_problems, find_data_file, read_table
from koopline.model_store.schema import StageSchema
from pydantic import ValidationError

__all__ = ["DEFAULT_STAGE_PATTERN", "Problem", "check_line", "draft_schema", "read_stage_map"]

#: columns named ``<stage>_<variable>``: the stage is the text before the first underscore
DEFAULT_STAGE_PATTERN = r"^(?P<stage>[A-Za-z0-9]+)_"


@dataclass(frozen=True)
class Problem:
    """One finding of `koopline line check`: where (a schema field, a column, rows) and what."""

    severity: Literal["error", "warning"]
    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.severity}: {self.where}: {self.message}"


# --- drafting ------------------------------------------------------------------------------
def read_stage_map(path: str | Path) -> list[tuple[str, list[str], list[str]]]:
    """A mapping file: JSON ``{"<stage>": {"inputs": [columns], "qualities": [columns]}, ...}``
    in line order; returns (stage, inputs, qualities) per stage."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"stage mapping file {p} does not exist")
    try:
        doc = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(doc, dict) or not doc:
        raise ValueError(f'{p}: expected {{"<stage>": {{"inputs": [...], "qualities": [...]}}, ...}}')
    out = []
    for stage, spec in doc.items():
        if not isinstance(spec, dict) or set(spec) - {"inputs", "qualities"}:
            raise ValueError(f"{p}: stage {stage!r}: expected an object with 'inputs' and 'qualities'")
        ins, qs = spec.get("inputs", []), spec.get("qualities", [])
        if not all(isinstance(c, str) for c in [*ins, *qs]):
            raise ValueError(f"{p}: stage {stage!r}: column names must be strings")
        out.append((str(stage), list(ins), list(qs)))
    return out


def _range(col: np.ndarray, margin: float) -> list[float]:
    """[min, max] of the data widened by `margin` of the span, rounded outward to 3
    significant digits of the span."""
    lo, hi = float(np.min(col)), float(np.max(col))
    span = hi - lo if hi > lo else max(abs(hi), 1e-12)
    lo, hi = lo - margin * span, hi + margin * span
    step = 10.0 ** (math.floor(math.log10(span)) - 2)
    return [float(f"{math.floor(lo / step) * step:.12g}"), float(f"{math.ceil(hi / step) * step:.12g}")]


def _group(columns: dict[str, np.ndarray], stage_pattern: str, is_quality) -> tuple[
        list[tuple[str, list[str], list[str]]], list[str]]:
    try:
        rx = re.compile(stage_pattern)
    except re.error as e:
        raise ValueError(f"--stage-pattern {stage_pattern!r} is not a regular expression ({e})") from None
    if rx.groups < 1:
        raise ValueError(f"--stage-pattern {stage_pattern!r} needs a group naming the stage, "
                         "e.g. '^(?P<stage>[a-z]+)_'")
    stages: dict[str, tuple[list[str], list[str]]] = {}
    skipped = []
    for name in columns:
        m = rx.search(name)
        if m is None:
            skipped.append(name)
            continue
        stage = m.group("stage") if "stage" in rx.groupindex else m.group(1)
        ins, qs = stages.setdefault(stage, ([], []))
        (qs if is_quality(name) else ins).append(name)
    return [(s, ins, qs) for s, (ins, qs) in stages.items()], skipped


def draft_schema(columns: dict[str, np.ndarray], *, line: str,
                 stage_pattern: str = DEFAULT_STAGE_PATTERN,
                 stage_map: list[tuple[str, list[str], list[str]]] | None = None,
                 quality_pattern: str | None = None, qualities: list[str] | None = None,
                 id_column: str | None = None, group_column: str | None = None,
                 margin: float = 0.1) -> tuple[StageSchema, list[str]]:
    """A draft schema for the table `columns` and notes for the user (columns left out).

    Stages come from `stage_map` if given, else from `stage_pattern` (a regular expression
    whose group ``stage`` (or first group) names a column's stage; stages in the order their
    first column appears).  With a pattern, quality columns are those matching
    `quality_pattern` or listed in `qualities`; the others are inputs.
    """
    if not 0 <= margin < 10:
        raise ValueError(f"--margin must be in [0, 10), got {margin}")
    id_column = id_column or ("product_id" if "product_id" in columns else None)
    group_column = group_column if group_column is not None else (
        "trial" if "trial" in columns else None)
    for role, col in (("--id-column", id_column), ("--group-column", group_column)):
        if col and col not in columns:
            raise ValueError(f"{role} {col!r} is not a column; columns: {sorted(columns)}")
    reserved = {c for c in (id_column, group_column) if c}
    data = {n: c for n, c in columns.items() if n not in reserved}
    notes = []
    if stage_map is None:
        if quality_pattern is None and not qualities:
            raise ValueError("say which columns are qualities: --quality-pattern REGEX or "
                             "--qualities a,b,c (or give a --stage-map file)")
        try:
            qrx = re.compile(quality_pattern) if quality_pattern else None
        except re.error as e:
            raise ValueError(f"--quality-pattern {quality_pattern!r}: {e}") from None
        named = set(qualities or [])
        unknown = sorted(named - set(data))
        if unknown:
            raise ValueError(f"--qualities {unknown} are not columns; columns: {sorted(data)}")
        groups, skipped = _group(data, stage_pattern,
                                 lambda n: n in named or bool(qrx and qrx.search(n)))
        if skipped:
            notes.append(f"columns not matching the stage pattern, left out: {skipped}")
    else:
        groups = stage_map
        listed = {c for _, ins, qs in groups for c in [*ins, *qs]}
        unknown = sorted(listed - set(data))
        if unknown:
            raise ValueError(f"the stage mapping names columns that are not in the data: {unknown}")
        left = [n for n in data if n not in listed]
        if left:
            notes.append(f"columns not in the stage mapping, left out: {left}")
    stages = []
    for stage, ins, qs in groups:
        for c in [*ins, *qs]:
            if np.asarray(data[c]).dtype.kind not in "iuf":
                raise ValueError(f"column {c!r} (stage {stage!r}) is not numeric")
            if not np.all(np.isfinite(np.asarray(data[c], float))):
                raise ValueError(f"column {c!r} (stage {stage!r}) has NaN/inf values: clean the "
                                 "data first (`koopline line check` lists the rows)")
        if not ins or not qs:
            raise ValueError(f"stage {stage!r} has {len(ins)} input and {len(qs)} quality columns "
                             f"({[*ins, *qs]}); every stage needs at least one of each")

        def var(c):
            return {"name": c, "unit": "", "physical_range": _range(np.asarray(data[c], float), margin)}

        stages.append({"name": stage, "inputs": [var(c) for c in ins],
                       "qualities": [{**var(c), "weight": 0.0} for c in qs]})
    if len(stages) < 2:
        raise ValueError(f"found {len(stages)} stage(s) ({[s['name'] for s in stages]}): a line "
                         "needs at least 2; check --stage-pattern or the mapping")
    doc = {"line": line, "description": "drafted by `koopline line init`: fill in units, "
           "controllable inputs (bounds, max_delta) and quality targets/weights",
           "id_column": id_column or "product_id", "group_column": group_column, "stages": stages}
    try:
        return StageSchema.model_validate(doc), notes
    except ValidationError as e:
        from koopline.model_store.schema import validation_summary

        raise ValueError(f"the drafted schema is invalid: {validation_summary(e)}") from None


# --- checking ----------------------------------------------------------------------------
def _field_name(doc, loc: tuple) -> str:
    """``stages[2].inputs[0] (heat_power).bounds`` for a pydantic error location."""
    out, node = "", doc
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
            node = node[part] if isinstance(node, list) and part < len(node) else None
            if isinstance(node, dict) and "name" in node:
                out += f" ({node['name']})"
        else:
            out += ("." if out else "") + str(part)
            node = node.get(part) if isinstance(node, dict) else None
    return out or "schema"


def _schema_problems(path: Path) -> tuple[StageSchema | None, list[Problem]]:
    if not path.is_file():
        return None, [Problem("error", str(path), "the schema file does not exist")]
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        return None, [Problem("error", f"{path} line {e.lineno}", f"not valid JSON ({e.msg})")]
    try:
        schema = StageSchema.model_validate(doc)
    except ValidationError as e:
        return None, [Problem("error", _field_name(doc, tuple(err["loc"])), err["msg"])
                      for err in e.errors()]
    out = []
    for k, st in enumerate(schema.stages):
        for kind, vs in (("inputs", st.inputs), ("qualities", st.qualities)):
            for i, v in enumerate(vs):
                if not v.unit.strip():
                    out.append(Problem("error", f"stages[{k}].{kind}[{i}] ({v.name}).unit",
                                       "empty: give the column's unit (e.g. 'm', 'degC', 'kW'); "
                                       "every report prints values in it"))
        if k == 0 and st.controllable:
            out.append(Problem("warning", f"stages[0] ({st.name})",
                               f"controllable inputs {[i.name for i in st.controllable]} of the "
                               "first stage are never commanded (commands go to later stages)"))
        for i, inp in enumerate(st.inputs):
            if inp.controllable and inp.max_delta is None:
                out.append(Problem("warning", f"stages[{k}].inputs[{i}] ({inp.name}).max_delta",
                                   "not set: one command may move the set point across its "
                                   "whole bounds"))
    if not any(i.controllable for st in schema.stages[1:] for i in st.inputs):
        out.append(Problem("error", "stages", "no input of stages 2..N is controllable: the "
                           "controller has nothing to command (set controllable, bounds)"))
    if not any(q.weight > 0 for st in schema.stages for q in st.qualities):
        out.append(Problem("error", "stages", "no quality is an objective (every weight is 0): "
                           "give the qualities to control a weight > 0 and a target"))
    return schema, out


def _rows(rows: tuple[int, ...]) -> str:
    return f" (rows {', '.join(map(str, rows))}{', ...' if len(rows) >= 5 else ''})" if rows else ""


def _data_problems(schema: StageSchema, data: Path) -> list[Problem]:
    try:
        table = find_data_file(data)
        cols = read_table(table)
    except ValueError as e:
        return [Problem("error", str(data), str(e))]
    out = [Problem("error", f"{table}: column {p.column}" if p.column else str(table),
                   p.message + _rows(p.rows)) for p in column_problems(schema, cols)]
    if schema.id_column in cols:
        ids = np.asarray(cols[schema.id_column])
        _, first, counts = np.unique(ids, return_index=True, return_counts=True)
        dup = np.sort(first[counts > 1])
        if len(dup):
            out.append(Problem("error", f"{table}: column {schema.id_column}",
                               f"{len(dup)} product ids appear more than once{_rows(tuple(dup[:5].tolist()))}"))
    else:
        out.append(Problem("warning", f"{table}", f"no id column {schema.id_column!r}: products "
                           "are numbered by row"))
    if schema.group_column and schema.group_column not in cols:
        out.append(Problem("warning", f"{table}", f"no group column {schema.group_column!r}: the "
                           "data are one run (set group_column to null to silence this)"))
    for k, st in enumerate(schema.stages):
        for i, inp in enumerate(st.inputs):
            if inp.name not in cols or np.asarray(cols[inp.name]).dtype.kind not in "iuf":
                continue
            col = np.asarray(cols[inp.name], float)
            col = col[np.isfinite(col)]
            if col.size and np.ptp(col) == 0:
                out.append(Problem("warning", f"{table}: column {inp.name}",
                                   "constant: the model cannot learn its effect"))
            if inp.controllable and col.size:
                lo, hi = inp.bounds
                if lo < col.min() or hi > col.max():
                    out.append(Problem(
                        "warning", f"stages[{k}].inputs[{i}] ({inp.name}).bounds",
                        f"[{lo}, {hi}] {inp.unit} reach beyond the recorded set points "
                        f"[{col.min():.6g}, {col.max():.6g}]: commands there are extrapolation"))
    return out


def check_line(schema_path: str | Path, data: str | Path | None = None) -> tuple[
        StageSchema | None, list[Problem]]:
    """The schema at `schema_path` and every problem of it (and of `data`, if given)."""
    schema, problems = _schema_problems(Path(schema_path))
    if schema is not None and data is not None:
        problems += _data_problems(schema, Path(data))
    return schema, problems
