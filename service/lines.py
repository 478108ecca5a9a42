"""The line on the plant floor: its operating point, its safety envelope (plant-floor.md §1-2).

Operating point (the recipe the line runs when koopline does nothing): per input, the first
of what an admin registered (``PUT /lines/{id}/operating-point``), the line config file
given to ``koopline serve``, the schema's ``nominal`` (format 2), the bundle's training
mean (a WARNING at start-up and in ``GET /lines/{id}``).

Durability: a registered operating point is a versioned JSON file,
``<line_dir>/<line_id>/operating-point/v<version>.json``, written to a temporary file,
fsynced and hard-linked to its final name (a version is created once, never overwritten:
two replicas racing for the same version number cannot both win), plus one line in
``<line_dir>/<line_id>/audit.jsonl`` (who, when, version, values).  Every replica reads the
same files (a shared volume) and re-reads a line's folder when it hears a change notice on
Redis (channel ``{ns}:lines``) or, without one, at most ``refresh_s`` after a change.
Redis holds nothing that matters: a restart of Redis or of the service loses nothing.

Envelope of a controllable input on a line, for every answer (fallbacks included):
``[max(bounds_lo, op − max_delta, last − max_step), min(bounds_hi, op + max_delta,
last + max_step)]`` with ``op`` the operating point and ``last`` the set point last
commanded on the line for that input (per process).  Where the step limit does not meet
the rest (the operating point moved far), the step limit yields (flagged).  The planning
base (``downstream_nominal``, else the line's latest readings, else the operating point)
is clipped into the envelope and every clip is flagged: ΔX = 0 then holds a set point
inside it.

Lagging actuators: a controllable input whose actuator follows its set point with a time
constant (``lag_s``, the line config's else the schema's) longer than the time a command has
before its product's sample (the line's ``lead_s``) cannot move the product it would be
planned for: a chamber with τ = 30 s gets 1.7 % of the way in 0.5 s.  Such an input is
planned at its reading (the value the product will meet) with ΔX = 0 and is not commanded:
the answers leave its set point where the line holds it.  (Commanding it against its own
lagging reading, as if the product would meet the commanded value, drives the actuator as
an integrator whose error the product pays; the fresher the reading, the less damped.)
"""

from __future__ import annotations

import datetime as _dt
import json
import logging
import math
import os
import re
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from koopline.model_store.schema import SchemaError, StageSchema
from koopline.service.contracts import OperatingPointResponse
from koopline.service.errors import ServiceError
from koopline.service.feedback import DriftConfig, FeedbackConfig
from pydantic import BaseModel, ConfigDict, Field, ValidationError

__all__ = [
    "LineConfig",
    "LineConfigFile",
    "OperatingPointRecord",
    "OperatingPointRegistry",
    "ResolvedLine",
    "resolve_operating_point",
]

log = logging.getLogger("koopline.service")

Source = Literal["registered", "line_config", "schema_nominal", "training_mean"]
_VERSION_FILE = re.compile(r"^v(\d{6,})\.json$")


class LineConfig(BaseModel):
    """One line's entry of the line config file (``koopline serve --line-config``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    operating_point: dict[str, float] = Field(
        default_factory=dict, description="input name -> recipe value (schema units)")
    max_step: dict[str, float] = Field(
        default_factory=dict, description="controllable input -> largest change between "
        "consecutive products' set points (overrides the schema's)")
    lag_s: dict[str, float] = Field(
        default_factory=dict, description="controllable input -> time constant [s] with which "
        "the line's actuator follows a command on it (first order; overrides the schema's "
        "lag_s; 0: it follows at once)")
    lead_s: float = Field(
        default=0.5, gt=0, description="how long before its product's sample a command takes "
        "effect on this line [s] (the gateway's lead_s): a controllable input whose lag_s "
        "exceeds it cannot move the product it would be planned for (a first-order actuator "
        "gets less than 63 % of the way in that time) and is not commanded per product")
    fallback: Literal["hold", "recipe"] = Field(
        default="hold", description="what a failed solve answers: hold the planning base "
        "(clipped into the envelope) or return to the operating point")
    feedback: FeedbackConfig = FeedbackConfig()
    drift: DriftConfig = DriftConfig()


class LineConfigFile(BaseModel):
    """The line config file: ``{"lines": {"<line_id>" | "*": LineConfig}}`` (JSON); ``*``
    applies to lines not named."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    lines: dict[str, LineConfig] = Field(default_factory=dict)

    @classmethod
    def load(cls, path: Path | None) -> LineConfigFile:
        if path is None:
            return cls()
        try:
            return cls.model_validate_json(Path(path).read_text())
        except OSError as e:
            raise ValueError(f"line config {path}: cannot be read ({e})") from None
        except ValidationError as e:
            from koopline.model_store.schema import validation_summary

            raise ValueError(f"line config {path}: {validation_summary(e)}") from None

    def line(self, line_id: str) -> LineConfig:
        return self.lines.get(line_id) or self.lines.get("*") or LineConfig()

    def check(self, schema: StageSchema) -> None:
        """Every name is an input of `schema` in its physical range (ValueError naming it)."""
        inputs = {v.name: v for st in schema.stages for v in st.inputs}
        for lid, lc in self.lines.items():
            for name, v in lc.operating_point.items():
                if name not in inputs:
                    raise ValueError(f"line config: lines.{lid}.operating_point.{name}: no such "
                                     f"input in the served schema")
                try:
                    inputs[name].check_value(v)
                except SchemaError as e:
                    raise ValueError(f"line config: lines.{lid}.operating_point.{e}") from None
            for name, v in lc.max_step.items():
                if name not in inputs or not inputs[name].controllable:
                    raise ValueError(f"line config: lines.{lid}.max_step.{name}: not a "
                                     "controllable input")
                if not v > 0:
                    raise ValueError(f"line config: lines.{lid}.max_step.{name} must be > 0")
            for name, v in lc.lag_s.items():
                if name not in inputs or not inputs[name].controllable:
                    raise ValueError(f"line config: lines.{lid}.lag_s.{name}: not a "
                                     "controllable input")
                if not (math.isfinite(v) and v >= 0):
                    raise ValueError(f"line config: lines.{lid}.lag_s.{name} must be a "
                                     "finite number ≥ 0")


class OperatingPointRecord(BaseModel):
    """One registered version of a line's operating point (the file's content)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    line_id: str
    version: int = Field(ge=1)
    values: dict[str, float]
    changed_by: str
    changed_at: _dt.datetime
    comment: str = ""


def _write_new(path: Path, data: bytes) -> bool:
    """Create `path` with `data` durably, only if it does not exist yet."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    try:
        os.link(tmp, path)  # atomic, and fails if another writer created this version
        return True
    except FileExistsError:
        return False
    finally:
        tmp.unlink(missing_ok=True)
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


class OperatingPointRegistry:
    """Registered operating points, as versioned files (see the module doc; thread-safe)."""

    def __init__(self, root: Path, *, redis_url: str | None = None, namespace: str = "koopline",
                 refresh_s: float = 1.0) -> None:
        self.root = Path(root)
        self.refresh_s = refresh_s
        self._cache: dict[str, tuple[float, OperatingPointRecord | None]] = {}
        self._lock = threading.Lock()
        self._channel = "{" + namespace + "}:lines"
        self._redis = None
        self._stop = threading.Event()
        if redis_url:
            import redis

            self._redis = redis.Redis.from_url(redis_url, socket_timeout=2.0,
                                               socket_connect_timeout=2.0)
            threading.Thread(target=self._listen, name="koopline-line-notices",
                             daemon=True).start()

    def _dir(self, line_id: str) -> Path:
        return self.root / line_id / "operating-point"

    def _read_latest(self, line_id: str) -> OperatingPointRecord | None:
        d = self._dir(line_id)
        try:
            names = [m for m in (_VERSION_FILE.match(n) for n in os.listdir(d)) if m]
        except FileNotFoundError:
            return None
        if not names:
            return None
        latest = max(names, key=lambda m: int(m.group(1)))
        try:
            return OperatingPointRecord.model_validate_json((d / latest.group(0)).read_text())
        except (OSError, ValidationError) as e:
            log.error("operating point file %s is unreadable: %s", d / latest.group(0), e)
            raise ServiceError(503, "operating_point_unreadable",
                               f"the registered operating point of line {line_id!r} cannot be "
                               "read (see the log)") from None

    def current(self, line_id: str) -> OperatingPointRecord | None:
        """The latest registered version (re-read at most `refresh_s` after a change, at
        once after a notice)."""
        now = time.monotonic()
        hit = self._cache.get(line_id)
        if hit is not None and now - hit[0] < self.refresh_s:
            return hit[1]
        rec = self._read_latest(line_id)
        with self._lock:
            self._cache[line_id] = (now, rec)
        return rec

    def register(self, line_id: str, values: dict[str, float], *, changed_by: str,
                 comment: str = "", expected_version: int | None = None) -> OperatingPointRecord:
        """Write the next version (409 if `expected_version` is not the current one)."""
        d = self._dir(line_id)
        d.mkdir(parents=True, exist_ok=True)
        for _ in range(20):
            cur = self._read_latest(line_id)
            have = cur.version if cur else 0
            if expected_version is not None and expected_version != have:
                raise ServiceError(409, "operating_point_version",
                                   f"line {line_id!r} has operating point version {have}, not "
                                   f"{expected_version}: read it again and retry",
                                   field="expected_version")
            rec = OperatingPointRecord(line_id=line_id, version=have + 1, values=dict(values),
                                       changed_by=changed_by,
                                       changed_at=_dt.datetime.now(_dt.UTC), comment=comment)
            if _write_new(d / f"v{rec.version:06d}.json", rec.model_dump_json().encode()):
                break
        else:
            raise ServiceError(409, "concurrent_update",
                               f"operating point of line {line_id!r} changed concurrently; retry")
        audit = {"event": "operating_point_registered", **json.loads(rec.model_dump_json())}
        with open(self.root / line_id / "audit.jsonl", "a") as f:
            f.write(json.dumps(audit, sort_keys=True) + "\n")
            f.flush()
            os.fsync(f.fileno())
        log.warning("operating point registered", extra={
            "line_id": line_id, "version": rec.version, "changed_by": changed_by})
        with self._lock:
            self._cache[line_id] = (time.monotonic(), rec)
        self._notify(line_id, rec.version)
        return rec

    def audit(self, line_id: str) -> list[dict]:
        p = self.root / line_id / "audit.jsonl"
        return [json.loads(x) for x in p.read_text().splitlines()] if p.is_file() else []

    # --- change notices ---------------------------------------------------------------
    def _notify(self, line_id: str, version: int) -> None:
        if self._redis is None:
            return
        try:
            self._redis.publish(self._channel, json.dumps({"line_id": line_id, "version": version}))
        except Exception as e:  # noqa: BLE001 - the file is the truth; others poll
            log.warning("operating point change notice not sent (Redis: %s); replicas pick it "
                        "up within %.1f s", e, self.refresh_s)

    def _listen(self) -> None:
        while not self._stop.is_set():
            try:
                ps = self._redis.pubsub(ignore_subscribe_messages=True)
                ps.subscribe(self._channel)
                while not self._stop.is_set():
                    msg = ps.get_message(timeout=1.0)
                    if msg and msg.get("type") == "message":
                        try:
                            line_id = json.loads(msg["data"])["line_id"]
                        except (ValueError, KeyError, TypeError):
                            continue
                        with self._lock:
                            self._cache.pop(line_id, None)
            except Exception as e:  # noqa: BLE001 - Redis restarts: listen again
                log.debug("line notices: %s", e)
                self._stop.wait(1.0)

    def close(self) -> None:
        self._stop.set()


@dataclass
class ResolvedLine:
    """A line's operating point under one served model."""

    values: dict[int, dict[str, float]]
    sources: dict[int, dict[str, Source]]
    record: OperatingPointRecord | None
    warnings: list[str] = field(default_factory=list)

    def response(self, line_id: str) -> OperatingPointResponse:
        r = self.record
        return OperatingPointResponse(
            line_id=line_id, version=r.version if r else 0, values=self.values,
            sources=self.sources, changed_by=r.changed_by if r else None,
            changed_at=r.changed_at if r else None, warnings=list(self.warnings))


def resolve_operating_point(schema: StageSchema, training_mean: dict[int, dict[str, float]],
                            record: OperatingPointRecord | None, config: LineConfig
                            ) -> ResolvedLine:
    """Per input, the first of: registered, line config, schema nominal, training mean."""
    reg = record.values if record else {}
    values: dict[int, dict[str, float]] = {}
    sources: dict[int, dict[str, Source]] = {}
    from_mean = []
    for k, st in enumerate(schema.stages, start=1):
        values[k], sources[k] = {}, {}
        for v in st.inputs:
            if v.name in reg:
                val, src = reg[v.name], "registered"
            elif v.name in config.operating_point:
                val, src = config.operating_point[v.name], "line_config"
            elif v.nominal is not None:
                val, src = v.nominal, "schema_nominal"
            else:
                val, src = training_mean[k][v.name], "training_mean"
                if v.controllable:
                    from_mean.append(v.name)
            values[k][v.name], sources[k][v.name] = float(val), src
    warnings = []
    if from_mean:
        warnings.append(
            f"the operating point of {from_mean} is the training-data mean: no registered "
            "value, line config entry or schema nominal; register the line's recipe with "
            "PUT /lines/{line_id}/operating-point")
    return ResolvedLine(values, sources, record, warnings)
