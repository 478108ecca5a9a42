"""What the engine asks about a line on each post: the planning base inside the envelope, the
feedback corrections, and what to remember afterwards (see :mod:`service.lines`,
:mod:`service.feedback`).  One :class:`LineControl` per process, thread-safe."""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

import numpy as np
from koopline.model_store.schema import Input, SchemaError, StageSchema
from koopline.service.contracts import (
    Command,
    DriftReport,
    EnvelopeEntry,
    FeedbackReport,
    LineResponse,
    OperatingPointRequest,
    OperatingPointResponse,
)
from koopline.service.errors import ServiceError
from koopline.service.feedback import QualityMonitor
from koopline.service.lines import (
    LineConfig,
    LineConfigFile,
    OperatingPointRegistry,
    ResolvedLine,
    resolve_operating_point,
)
from koopline.service.metrics import ServiceMetrics

__all__ = ["LineControl", "Plan"]

log = logging.getLogger("koopline.service")

_STATE_CODE = {"ok": 0, "drifting": 1, "out_of_model": 2}


@dataclass
class Plan:
    """The planning inputs of one post: base settings of the downstream stages (clipped into
    the envelope), the envelope box of every controllable input, target corrections."""

    base: dict[int, dict[str, float]]
    box: dict[int, dict[str, tuple[float, float]]]
    operating_point: dict[int, dict[str, float]]
    corrections: dict[str, tuple[float, float]]
    """downstream quality -> (bias, gain) of the line's feedback"""
    hold: bool
    warnings: list[str]
    clips: list[tuple[int, str, str]]
    """(stage, input, source) of every value clipped: counted once the post is committed"""
    held: frozenset[tuple[int, str]] = frozenset()
    """(stage, input) of the lagging inputs: planned at their base with ΔX = 0, not commanded"""


def _fmt(v: float) -> str:
    return f"{v:.6g}"


class LineControl:
    """Operating points, envelopes, feedback and drift of every line of a process."""

    def __init__(self, registry: OperatingPointRegistry, config: LineConfigFile,
                 metrics: ServiceMetrics) -> None:
        self.registry = registry
        self.config = config
        self.metrics = metrics
        self._lock = threading.Lock()
        self._last: dict[tuple[str, str], float] = {}
        self._clips: dict[str, int] = {}
        self._resolved: dict[tuple, ResolvedLine] = {}
        self._monitor: tuple[str, QualityMonitor] | None = None
        self._warned: set[tuple[str, str]] = set()

    # --- operating point ----------------------------------------------------------------
    def line_config(self, line_id: str) -> LineConfig:
        return self.config.line(line_id)

    def resolved(self, line_id: str, model) -> ResolvedLine:
        rec = self.registry.current(line_id)
        key = (line_id, rec.version if rec else 0, model.version)
        r = self._resolved.get(key)
        if r is None:
            r = resolve_operating_point(model.schema, model.nominal, rec, self.line_config(line_id))
            if len(self._resolved) > 256:
                self._resolved.clear()
            self._resolved[key] = r
            for w in r.warnings:
                if (line_id, model.version) not in self._warned:
                    self._warned.add((line_id, model.version))
                    log.warning("line %s: %s", line_id, w)
        return r

    def register(self, line_id: str, req: OperatingPointRequest, model) -> OperatingPointResponse:
        """Check every value against the served schema, then write the next version."""
        schema: StageSchema = model.schema
        inputs = {v.name: v for st in schema.stages for v in st.inputs}
        for name, v in req.values.items():
            if name not in inputs:
                raise ServiceError(422, "unknown_input",
                                   f"values.{name}: line {schema.line!r} has no input {name!r}",
                                   field=f"values.{name}")
            var = inputs[name]
            try:
                var.check_value(v)
            except SchemaError as e:
                raise ServiceError(422, "out_of_range", f"values.{e}", field=f"values.{name}",
                                   stage=schema.stage_of(name)) from None
            if var.controllable and not var.bounds[0] <= v <= var.bounds[1]:
                raise ServiceError(422, "out_of_bounds",
                                   f"values.{name}: {v} {var.unit} is outside the set-point "
                                   f"bounds {list(var.bounds)}: an operating point must be a "
                                   "set point the controller could command",
                                   field=f"values.{name}", stage=schema.stage_of(name))
        self.registry.register(line_id, dict(req.values), changed_by=req.changed_by,
                               comment=req.comment, expected_version=req.expected_version)
        return self.resolved(line_id, model).response(line_id)

    # --- envelope -----------------------------------------------------------------------
    def _max_step(self, line_id: str, v: Input) -> float | None:
        return self.line_config(line_id).max_step.get(v.name, v.max_step)

    def lag_s(self, line_id: str, v: Input) -> float | None:
        """The time constant [s] with which the line's actuator follows a command on
        controllable input `v` (the line config's, else the schema's; None: not declared)."""
        return self.line_config(line_id).lag_s.get(v.name, v.lag_s)

    def commanded(self, line_id: str, v: Input) -> bool:
        """Whether answers command `v`: not when its actuator lags more than the line's
        ``lead_s`` (a command would barely reach the product it is planned for)."""
        lag = self.lag_s(line_id, v)
        return lag is None or lag <= self.line_config(line_id).lead_s

    def _box(self, line_id: str, v: Input, op: float) -> tuple[float, float, bool]:
        """(low, high, step limit yielded) of controllable input `v` now."""
        lo, hi = v.bounds
        if v.max_delta is not None:
            lo, hi = max(lo, op - v.max_delta), min(hi, op + v.max_delta)
        step = self._max_step(line_id, v)
        last = self._last.get((line_id, v.name))
        if step is None or last is None:
            return lo, hi, False
        a, b = max(lo, last - step), min(hi, last + step)
        if a > b:
            return lo, hi, True
        return a, b, False

    @staticmethod
    def _clip(k: int, name: str, value: float, lo: float, hi: float, source: str,
              warnings: list[str], clips: list[tuple[int, str, str]]) -> float:
        if lo <= value <= hi:
            return value
        c = min(max(value, lo), hi)
        warnings.append(f"{source}.{k}.{name} = {_fmt(value)} is outside the envelope "
                        f"[{_fmt(lo)}, {_fmt(hi)}]: clipped to {_fmt(c)} for planning")
        clips.append((k, name, source))
        return c

    @staticmethod
    def check_measurements(model, k: int, x: dict[str, float]
                           ) -> tuple[list[str], list[tuple[int, str, str]]]:
        """(warnings, clips) for measured controllable inputs outside their bounds: recorded
        as measured; later products plan with the line's latest readings clipped."""
        warnings, clips = [], []
        for v in model.schema.stage(k).controllable:
            lo, hi = v.bounds
            if not lo <= x[v.name] <= hi:
                warnings.append(f"measurements.{v.name} = {_fmt(x[v.name])} is outside its "
                                f"bounds [{_fmt(lo)}, {_fmt(hi)}]: recorded; later products "
                                "plan with it clipped")
                clips.append((k, v.name, "measurements"))
        return warnings, clips

    def plan(self, line_id: str, model, k: int, planned: dict[int, dict[str, float]],
             latest: dict[int, dict[str, float]]) -> Plan:
        """Base settings of stages k+1..N: `planned` (downstream_nominal), else the line's
        `latest` readings, else the operating point; controllable ones clipped into the
        envelope (flagged).  A lagging input (see :meth:`commanded`) is boxed at its base:
        the product is planned with the value it will meet, and it is not commanded."""
        schema = model.schema
        r = self.resolved(line_id, model)
        warnings: list[str] = []
        clips: list[tuple[int, str, str]] = []
        base: dict[int, dict[str, float]] = {}
        box: dict[int, dict[str, tuple[float, float]]] = {}
        held: set[tuple[int, str]] = set()
        for j in range(k + 1, schema.n_stages + 1):
            d = dict(r.values[j])
            src = dict.fromkeys(d, "operating_point")
            for name, v in latest.get(j, {}).items():
                if name in d:
                    d[name], src[name] = v, "line_latest"
            for name, v in planned.get(j, {}).items():
                d[name], src[name] = v, "downstream_nominal"
            box[j] = {}
            for v in schema.stage(j).controllable:
                lo, hi, yielded = self._box(line_id, v, r.values[j][v.name])
                if yielded:
                    warnings.append(f"max_step of {v.name} yields to the envelope: the last "
                                    "set point is too far from the operating point")
                box[j][v.name] = (lo, hi)
                d[v.name] = self._clip(j, v.name, d[v.name], lo, hi, src[v.name], warnings,
                                       clips)
                if not self.commanded(line_id, v):
                    held.add((j, v.name))
                    box[j][v.name] = (d[v.name], d[v.name])
            base[j] = d
        lc = self.line_config(line_id)
        mon = self.monitor(model)
        corrections = mon.corrections(line_id, range(k + 1, schema.n_stages + 1), lc.feedback,
                                      lc.drift)
        hold = False
        if lc.drift.policy == "hold" and mon.worst_state(line_id, lc.feedback, lc.drift) != "ok":
            hold = True
            warnings.append("drift hold: the line's plant differs from the model; ΔX = 0")
        return Plan(base, box, r.values, corrections, hold, warnings, clips, frozenset(held))

    def finish(self, line_id: str, plan: Plan, commands: dict[int, dict[str, Command]],
               fallback: bool) -> dict[int, dict[str, Command]]:
        """The answer's commands inside the envelope: a hold or a fallback holds the base
        (ΔX = 0), or returns to the operating point where the line says ``recipe``.  Lagging
        inputs (``plan.held``) are left out: the line keeps their set points."""
        recipe = fallback and self.line_config(line_id).fallback == "recipe"
        out: dict[int, dict[str, Command]] = {}
        for j, cmds in commands.items():
            out[j] = {}
            for name, c in cmds.items():
                if (j, name) in plan.held:
                    continue
                lo, hi = plan.box[j][name]
                x0 = plan.base[j][name]
                if plan.hold or (fallback and not recipe):
                    sp = x0
                elif recipe:
                    sp = plan.operating_point[j][name]
                else:
                    sp = c.setpoint
                sp = min(max(sp, lo), hi)  # never outside, even by rounding
                # the solver's own command where it stands (its ΔX exactly, not re-derived)
                out[j][name] = c if sp == c.setpoint else Command(delta=sp - x0, setpoint=sp)
            if not out[j]:
                del out[j]
        return out

    def committed(self, line_id: str, clips: list[tuple[int, str, str]],
                  commands: dict[int, dict[str, Command]]) -> None:
        """After the commit: count the clips, remember the set points answered (the next
        product's max_step is around them)."""
        m = self.metrics
        for k, name, source in clips:
            m.child(m.envelope_clips, str(k), name, source).inc()
        with self._lock:
            if clips:
                self._clips[line_id] = self._clips.get(line_id, 0) + len(clips)
            for cmds in commands.values():
                for name, c in cmds.items():
                    self._last[(line_id, name)] = c.setpoint

    def reference_inputs(self, line_id: str, model, k: int, x: np.ndarray) -> np.ndarray:
        """Stage k's input vector `x` with its commanded inputs at the line's operating point
        and the measured inputs that follow them (the bundle's input coupling) moved along:
        what the model's gain feedback compares a product with (see :mod:`service.feedback`)."""
        schema = model.schema
        op = self.resolved(line_id, model).values[k]
        index = schema.stage(k).input_index
        coupling = (model.controller.input_coupling or [{}] * schema.n_stages)[k - 1]
        out = np.array(x, dtype=float)
        for v in schema.stage(k).controllable:
            if not self.commanded(line_id, v):
                continue
            i = index[v.name]
            d = op[v.name] - x[i]
            out[i] = op[v.name]
            for dep, gains in coupling.items():
                if v.name in gains:
                    out[index[dep]] += gains[v.name] * d
        return out

    # --- feedback and drift ---------------------------------------------------------------
    def monitor(self, model) -> QualityMonitor:
        """The served model's monitor (a new one, everything reset, after a switch)."""
        cur = self._monitor
        if cur is not None and cur[0] == model.version:
            return cur[1]
        with self._lock:
            if self._monitor is None or self._monitor[0] != model.version:
                self._monitor = (model.version, QualityMonitor(*quality_scales(model)))
                self._last.clear()
            return self._monitor[1]

    def gains(self, line_id: str) -> bool:
        """Whether the line's feedback learns a gain (then :meth:`observe` wants references)."""
        fb = self.line_config(line_id).feedback
        return fb.enabled and fb.max_gain > 0

    def observe(self, line_id: str, model, k: int, measured: dict[str, float],
                predicted: dict[str, float], reference: dict[str, float] | None = None
                ) -> dict[str, float]:
        """Feed a product's measured stage-k qualities (`reference`: the model's predictions
        with its commanded inputs at the operating point, see :meth:`reference_inputs`);
        updates the gauges."""
        if not measured:
            return {}
        lc = self.line_config(line_id)
        mon = self.monitor(model)
        res = mon.observe(line_id, k, measured, predicted, lc.feedback, lc.drift, reference)
        for kk, q, f in mon.reports(line_id):
            if kk != k or q not in res:
                continue
            m = self.metrics
            z = f.z(lc.drift)
            m.child(m.drift_z, line_id, str(k), q).set(z if z is not None else math.nan)
            m.child(m.drift_state, line_id, str(k), q).set(_STATE_CODE[f.state(lc.feedback, lc.drift)])
            m.child(m.feedback_correction, line_id, str(k), q).set(f.correction)
            m.child(m.feedback_gain, line_id, str(k), q).set(f.gain)
        return res

    # --- GET /lines/{id} --------------------------------------------------------------------
    def report(self, line_id: str, model) -> LineResponse:
        schema = model.schema
        r = self.resolved(line_id, model)
        lc = self.line_config(line_id)
        env = []
        for k, st in enumerate(schema.stages, start=1):
            for v in st.controllable:
                lo, hi, _ = self._box(line_id, v, r.values[k][v.name])
                env.append(EnvelopeEntry(stage=k, input=v.name, bounds=v.bounds,
                                         max_delta=v.max_delta, max_step=self._max_step(line_id, v),
                                         low=lo, high=hi,
                                         last_setpoint=self._last.get((line_id, v.name)),
                                         lag_s=self.lag_s(line_id, v),
                                         commanded=self.commanded(line_id, v)))
        mon = self.monitor(model)
        fb = [FeedbackReport(stage=k, quality=q, samples=f.n, correction=f.correction,
                             gain=f.gain,
                             raw_residual=f.raw if f.n else None,
                             corrected_residual=f.corrected if f.n else None,
                             z=f.z(lc.drift), state=f.state(lc.feedback, lc.drift))
              for k, q, f in mon.reports(line_id)]
        return LineResponse(
            line_id=line_id, model_version=model.version, operating_point=r.response(line_id),
            envelope=env, fallback=lc.fallback, feedback_enabled=lc.feedback.enabled,
            feedback=fb, drift=DriftReport(state=mon.worst_state(line_id, lc.feedback, lc.drift),
                                           policy=lc.drift.policy),
            clipped_values=self._clips.get(line_id, 0))


def quality_scales(model) -> tuple[dict[tuple[int, str], float | None],
                                   dict[tuple[int, str], float | None]]:
    """(stage, quality) -> the bundle's validation residual std [quality unit] (its test
    NRMSE times the quality's training std), and -> the quality's training std; None where
    the bundle records none."""
    m = model.bundle.manifest
    nrmse = (m.metrics or {}).get("test_nrmse", {}) if isinstance(m.metrics, dict) else {}
    norm = m.normalisation or []
    sigma: dict[tuple[int, str], float | None] = {}
    spread: dict[tuple[int, str], float | None] = {}
    for k, st in enumerate(model.schema.stages, start=1):
        for i, q in enumerate(st.qualities):
            e = nrmse.get(model.schema.quality_key(k, q.name))
            try:
                sd = float(norm[k - 1]["y_std"][i])
            except (IndexError, KeyError, TypeError):
                sd = None
            spread[(k, q.name)] = sd if sd and math.isfinite(sd) and sd > 0 else None
            sigma[(k, q.name)] = float(e) * sd if e is not None and spread[(k, q.name)] else None
    return sigma, spread
