"""The tag map: which OPC UA nodes hold what the service's stage schema names (TOML).

See gateway/README.md for the format; :func:`load_tag_map` reads and checks one file,
:func:`check_against_schema` checks it against the served schema (every error names the
tag).  Node ids are OPC UA strings (``ns=2;s=...``, ``nsu=URI;s=...``, ``i=...``); an id
without ``ns=``/``nsu=`` lies in the map's ``namespace``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

from koopline.model_store.schema import StageSchema
from pydantic import BaseModel, ConfigDict, Field, ValidationError

__all__ = ["SetpointTag", "StageTags", "TagMap", "TagMapError", "check_against_schema",
           "load_tag_map"]


class TagMapError(ValueError):
    """A tag map that cannot drive the line: the message names the tag."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SetpointTag(_Strict):
    node: str
    """the writable set-point node"""
    recipe: str
    """the node holding the recipe value the set point returns to"""


class StageTags(_Strict):
    source: str
    """the object that emits the stage's product-passed events"""
    event_type: str
    """the event type of those events"""
    product_field: str = "ProductId"
    """event field: the product's id at the PLC"""
    time_field: str = "PassTime"
    """event field: when the product passed [line s, the clock's time base]"""
    forecast_method: str | None = None
    """method of `source`: (product id) -> when that product reaches this stage [line s];
    required for a stage with set points"""
    setpoint_product: str | None = None
    """writable string node: the product the stage's set points are meant for ("" = recipe)"""
    setpoint_lead: str | None = None
    """optional writable Double node: the PLC applies the written set points this long [line
    s] before their product reaches the stage, on its own product tracking (the gateway
    writes its ``lead_s``; 0 with the recipe)"""
    measurements: dict[str, str] = Field(default_factory=dict)
    """schema input name -> node (the event carries it under the node's browse name)"""
    quality: dict[str, str] = Field(default_factory=dict)
    """schema quality name -> node (optional: measured qualities to post)"""
    setpoints: dict[str, SetpointTag] = Field(default_factory=dict)
    """controllable schema input name -> its set-point and recipe nodes"""


class PlcTags(_Strict):
    clock: str
    """the PLC's line clock [s] (Double): the time base of pass times and forecasts"""
    start_time: str | None = None
    """DateTime of the PLC's start: the epoch of its product ids (default: the gateway's)"""
    time_scale: str | None = None
    """Double: clock seconds per wall second (default 1); with the clock's source
    timestamps it lets the gateway extrapolate the clock between updates"""


class TagMap(_Strict):
    namespace: str | None = None
    """namespace URI of node ids given without ``ns=``/``nsu=``"""
    plc: PlcTags
    stages: dict[int, StageTags]

    def node_id(self, ref: str) -> str:
        """`ref` with the default namespace made explicit (``nsu=URI;...``)."""
        if ref.startswith(("ns=", "nsu=")) or self.namespace is None:
            return ref
        return f"nsu={self.namespace};{ref}"

    def all_nodes(self) -> dict[str, str]:
        """tag path (as written in the file) -> node id, for every node the map names."""
        out = {"plc.clock": self.plc.clock}
        if self.plc.start_time:
            out["plc.start_time"] = self.plc.start_time
        if self.plc.time_scale:
            out["plc.time_scale"] = self.plc.time_scale
        for k, st in self.stages.items():
            p = f"stages.{k}"
            out[f"{p}.source"] = st.source
            out[f"{p}.event_type"] = st.event_type
            if st.forecast_method:
                out[f"{p}.forecast_method"] = st.forecast_method
            if st.setpoint_product:
                out[f"{p}.setpoint_product"] = st.setpoint_product
            if st.setpoint_lead:
                out[f"{p}.setpoint_lead"] = st.setpoint_lead
            for group in ("measurements", "quality"):
                for name, node in getattr(st, group).items():
                    out[f"{p}.{group}.{name}"] = node
            for name, sp in st.setpoints.items():
                out[f"{p}.setpoints.{name}.node"] = sp.node
                out[f"{p}.setpoints.{name}.recipe"] = sp.recipe
        return {tag: self.node_id(ref) for tag, ref in out.items()}


def load_tag_map(path: str | Path) -> TagMap:
    """Read and check a tag-map file (TOML)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise TagMapError(f"tag map {path} does not exist") from None
    except tomllib.TOMLDecodeError as e:
        raise TagMapError(f"tag map {path} is not valid TOML: {e}") from None
    try:
        tm = TagMap.model_validate(raw)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise TagMapError(f"tag map {path}: {where}: {first['msg']}") from None
    for k, st in tm.stages.items():
        if st.setpoints and not (st.forecast_method and st.setpoint_product):
            raise TagMapError(f"tag map {path}: stages.{k} has set points but no "
                              "forecast_method / setpoint_product")
    return tm


def check_against_schema(tm: TagMap, schema: StageSchema) -> None:
    """Every stage of `schema` mapped with exactly its inputs, known qualities, and a set
    point for every controllable input of a stage after the first."""
    n = len(schema.stages)
    extra = sorted(set(tm.stages) - set(range(1, n + 1)))
    if extra:
        raise TagMapError(f"stages.{extra[0]}: the served line has stages 1..{n} only")
    for k, st in enumerate(schema.stages, start=1):
        if k not in tm.stages:
            raise TagMapError(f"stages.{k} ({st.name}): not in the tag map")
        tags = tm.stages[k]
        names = [v.name for v in st.inputs]
        for name in tags.measurements:
            if name not in names:
                raise TagMapError(f"stages.{k}.measurements.{name}: stage {k} has no input "
                                  f"{name!r} (inputs: {', '.join(names)})")
        for name in names:
            if name not in tags.measurements:
                raise TagMapError(f"stages.{k}.measurements.{name}: schema input not mapped")
        qualities = [q.name for q in st.qualities]
        for name in tags.quality:
            if name not in qualities:
                raise TagMapError(f"stages.{k}.quality.{name}: stage {k} has no quality "
                                  f"{name!r} (qualities: {', '.join(qualities)})")
        ctrl = [v.name for v in st.inputs if v.controllable]
        for name in tags.setpoints:
            if name not in ctrl:
                raise TagMapError(f"stages.{k}.setpoints.{name}: not a controllable input "
                                  f"of stage {k} (controllable: {', '.join(ctrl) or 'none'})")
        if k > 1:
            for name in ctrl:
                if name not in tags.setpoints:
                    raise TagMapError(f"stages.{k}.setpoints.{name}: controllable input "
                                      "without a set-point tag")
