"""The plant stepped in time: the API the closed-loop client drives.

:class:`R2RPlant` runs one trial of the same vectorised simulation that batch generation
uses (one right-hand side, one controller, one product tracker), so a stepped trial and a
batch trial with the same scenario and seed are identical.

How a supervisory command reaches the plant: :meth:`R2RPlant.set_input` takes a
controllable input of the stage schema (``t2_sp``, ``t3_sp``, ``Gamma2``, ``Gamma3``) and
an **absolute** value; it moves the set-point channel of
:data:`simulator.r2r_schema.COMMAND_CHANNEL` (tension set point of the span's tension PI;
chamber temperature set point) at the given time, as a step or a ramp.  It takes effect at
the first controller sample (100 Hz) at or after that time and lasts until the next
change: the cascade's integrators honour a tension set point exactly in steady state
(a torque trim Δu ≈ R·Δt on the span's downstream roller), and the chamber follows its
set point with lag τ_c.  A supervisor that computes ΔX sets ``nominal + ΔX``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from koopline.simulator.campaign import build_simulation
from koopline.simulator.line import STAGE_INPUTS, STAGE_QUALITIES, STAGE_SETPOINTS
from koopline.simulator.params import OperatingPoint, R2RParams
from koopline.simulator.plant import CHANNELS, RECORD_NAMES
from koopline.simulator.products import ProductTracker, product_id
from koopline.simulator.r2r_schema import COMMAND_CHANNEL, r2r_schema
from koopline.simulator.scenarios import SENSOR_STREAM, Scenario, scenario_rng
from koopline.simulator.steady_state import nominal_operating_point
from koopline.simulator.variants import PLANT_VARIANTS, PlantVariant

__all__ = ["PlantRecording", "R2RPlant", "StageSample", "parse_product_id"]


@dataclass(frozen=True)
class StageSample:
    """One product's measurements at one stage (schema names and units)."""

    product_id: str
    trial: int
    stage: int
    """1-based stage k"""
    time_s: float
    """time the sample was taken [s]"""
    inputs: dict[str, float]
    """X_k: the stage's measured inputs"""
    qualities: dict[str, float]
    """Y_k: the stage's measured qualities (t_k [N], l_k [um])"""
    setpoints: dict[str, float] = field(default_factory=dict)
    """the stage's recorded set points beside its measured inputs (Gamma2_sp [degC], ...)"""
    true_qualities: dict[str, float] = field(default_factory=dict)
    """the plant's true qualities at the sample (no sensor noise or offset): for scoring"""

    def values(self, names: list[str]) -> dict[str, float]:
        """The measured inputs and recorded set points called `names` (a schema's stage
        inputs); KeyError names one this sample does not have."""
        both = {**self.inputs, **self.setpoints}
        return {n: both[n] for n in names}


@dataclass(frozen=True)
class PlantRecording:
    """Every recorded variable of a trial (see :data:`simulator.plant.RECORD_NAMES`)."""

    time_s: np.ndarray
    """(T,) record times [s]"""
    values: dict[str, np.ndarray]
    """name -> (T,) values in the unit of :data:`RECORD_NAMES`"""

    def save(self, path: str | Path) -> Path:
        """Write as Parquet (column ``time_s`` then every variable)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        path = Path(path)
        pq.write_table(pa.table({"time_s": self.time_s, **self.values}), path)
        return path


def parse_product_id(product: str) -> tuple[int, int]:
    """(trial, product index) of a product id of this simulator."""
    try:
        t, n = product.split("-")
        if not (t[0] == "t" and n[0] == "p"):
            raise ValueError
        return int(t[1:]), int(n[1:])
    except (ValueError, IndexError):
        raise ValueError(f"{product!r} is not a product id of this simulator "
                         "(expected like 't0000-p00012')") from None


class R2RPlant:
    """One trial of the R2R line, advanced on demand.

    Parameters: `params` (defaults), `scenario` (initial operating point and scheduled
    changes; default: the nominal operating point, no changes), `seed` and `trial`
    (select the trial's random streams: the same as batch trial `trial` under campaign
    `seed`), `variant` (a plant the model never saw: :mod:`simulator.variants`; its
    parameters, sensor offsets and room drift apply on top of `params` and `scenario`).
    """

    def __init__(
        self,
        params: R2RParams | None = None,
        scenario: Scenario | None = None,
        seed: int = 0,
        trial: int = 0,
        variant: PlantVariant | None = None,
    ):
        self.variant = variant or PLANT_VARIANTS["nominal"]
        base = params or R2RParams()
        self.params = self.variant.params(base)
        scenario = scenario or Scenario("interactive", math.inf, nominal_operating_point(base))
        self.scenario = self.variant.scenario(scenario)
        self.trial = trial
        self._sim = build_simulation(self.params, [self.scenario], seed, [trial])
        self._tracker = ProductTracker(
            self.params, self._sim.x0[:, 0], scenario_rng(seed, trial, SENSOR_STREAM),
            sensor_offset=self.variant.sensor_offset,
        )
        self._controllable = {v.name: v for sch in (r2r_schema(), r2r_schema(True))
                              for st in sch.stages for v in st.controllable}

    @property
    def time_s(self) -> float:
        """Plant time [s]."""
        return self._sim.time_s

    @property
    def initial(self) -> OperatingPoint:
        return self.scenario.initial

    def run_until(self, t_s: float) -> None:
        """Advance the plant to `t_s` [s] (rounded to the controller sample)."""
        ticks = round(t_s / self.params.gains.sample_s) - self._sim.tick
        if ticks < 0:
            raise ValueError(f"cannot run back in time: plant is at {self.time_s:.2f} s, "
                             f"asked for {t_s} s")
        self._sim.advance(ticks)

    def _check_time(self, at_s: float | None) -> float:
        at = self.time_s if at_s is None else float(at_s)
        if not math.isfinite(at) or at < self.time_s - 1e-9:
            raise ValueError(f"a change at {at_s} s is in the past (plant time "
                             f"{self.time_s:.2f} s)")
        return max(at, self.time_s)

    def set_setpoint(self, channel: str, value: float, at_s: float | None = None,
                     ramp_s: float = 0.0) -> None:
        """Move set-point `channel` (one of :data:`simulator.plant.CHANNELS`) to `value`
        at `at_s` [s] (default: now), as a step or over `ramp_s` [s]."""
        if channel not in CHANNELS:
            raise ValueError(f"unknown set-point channel {channel!r}; expected one of "
                             f"{list(CHANNELS)}")
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{channel}: value {value} is not finite")
        if channel == "line_speed" and not 0 < value <= 1.0:
            raise ValueError(f"line_speed {value} m/s is outside (0, 1]")
        if channel.startswith("t") and not 0 < value <= 200:
            raise ValueError(f"{channel}: {value} N is outside (0, 200]")
        self._sim.schedule.add(0, channel, self._check_time(at_s), value, ramp_s)

    def set_input(self, name: str, value: float, at_s: float | None = None,
                  ramp_s: float = 0.0) -> None:
        """Apply a supervisory command: controllable schema input `name` to the absolute
        `value` (schema unit) at `at_s` [s].  See the module doc for the mechanism."""
        if name not in COMMAND_CHANNEL:
            raise ValueError(f"{name!r} is not a controllable input; expected one of "
                             f"{sorted(COMMAND_CHANNEL)}")
        var = self._controllable[name]
        lo, hi = var.bounds
        if not (math.isfinite(value) and lo <= value <= hi):
            raise ValueError(f"{name}: {value} {var.unit} is outside the admissible bounds "
                             f"[{lo}, {hi}]")
        self.set_setpoint(COMMAND_CHANNEL[name], value, at_s, ramp_s)

    def setpoint(self, channel: str) -> float:
        """Current value of a set-point channel."""
        if channel not in CHANNELS:
            raise ValueError(f"unknown set-point channel {channel!r}")
        return float(self._sim.schedule.value_at(self.time_s)[CHANNELS.index(channel), 0])

    def pop_product_samples(self) -> list[StageSample]:
        """Stage samples taken since the last call, in time order."""
        times, vals = self._sim.recording()
        blocks = self._tracker.collect(times, vals[:, :, 0])
        out = []
        for b in blocks:
            k = b.stage - 1
            for i in range(len(b.product)):
                out.append(StageSample(
                    product_id=product_id(self.trial, int(b.product[i])), trial=self.trial,
                    stage=b.stage, time_s=float(b.time_s[i]),
                    inputs={n: float(b.inputs[i, j]) for j, n in enumerate(STAGE_INPUTS[k])},
                    qualities={n: float(b.qualities[i, j])
                               for j, n in enumerate(STAGE_QUALITIES[k])},
                    setpoints={n: float(b.setpoints[i, j])
                               for j, n in enumerate(STAGE_SETPOINTS[k])},
                    true_qualities={n: float(b.true_qualities[i, j])
                                    for j, n in enumerate(STAGE_QUALITIES[k])},
                ))
        out.sort(key=lambda s: (s.time_s, s.stage))
        return out

    def arrival_time_s(self, product: str, stage: int) -> float:
        """When `product` is (or was) sampled at `stage` [s]: the recorded time if it has
        passed, else a forecast at the current mass flow (exact if the line speed and the
        strain of the spans stay as they are)."""
        if stage not in (1, 2, 3):
            raise ValueError(f"stage {stage} does not exist: the line has stages 1..3")
        trial, n = parse_product_id(product)
        if trial != self.trial or n < 0:
            raise ValueError(f"product {product!r} does not belong to trial {self.trial}")
        times, vals = self._sim.recording()
        m0 = vals[:, RECORD_NAMES.index(f"M{stage - 1}"), 0]
        m1 = vals[:, RECORD_NAMES.index(f"M{stage}"), 0]
        c = 0.5 * (m0 + m1)
        pos = self._tracker.position(n)
        if pos <= c[-1]:
            return float(np.interp(pos, c, times))
        x = self._sim.x[:, 0]
        eps = np.concatenate([[self.params.wound_in_strain], x[4:7]])
        flow = x[0:4] / (1.0 + eps)  # material leaving rollers 0..3 [m/s]
        rate = 0.5 * (flow[stage - 1] + flow[stage])
        cnow = 0.5 * (x[12 + stage] + x[13 + stage])
        if rate <= 0:
            return math.inf
        return self.time_s + (pos - cnow) / rate

    def current_inputs(self) -> list[dict[str, float]]:
        """What each stage's instruments read now (X_k by schema name, stages 1..3), from
        the latest record, whichever product is in the stage."""
        _, vals = self._sim.recording()
        last = {n: float(vals[-1, i, 0]) for i, n in enumerate(RECORD_NAMES)}
        return [{n: last[n] for n in names} for names in STAGE_INPUTS]

    def recording(self) -> PlantRecording:
        """Every recorded variable so far."""
        times, vals = self._sim.recording()
        return PlantRecording(times.copy(), {n: vals[:, i, 0].copy()
                                             for i, n in enumerate(RECORD_NAMES)})
