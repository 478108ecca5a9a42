"""Scenarios: what the line is commanded to do in a trial.

A :class:`Scenario` is an initial operating point (the trial starts at its steady state)
and a list of set-point changes (steps or ramps) on the plant channels of
:data:`simulator.plant.CHANNELS`, disturbances included.

- :func:`training_campaign`: the paper's 200 independent trials of 100 s, each from a
  steady state to other operating conditions (random steps and ramps of line speed,
  tension set points and chamber set points within :class:`CampaignRanges`).
- :func:`disturbance_shapes`: the three 300 s test trials' Γ1-disturbance profiles at unit
  amplitude; ``simulator.campaign.test_scenarios`` scales them with the physics so that the
  uncontrolled pitch deviations reach their targets.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from koopline.simulator.params import OperatingPoint, R2RParams
from koopline.simulator.plant import CHANNELS
from koopline.simulator.steady_state import nominal_operating_point

__all__ = [
    "CampaignRanges",
    "Scenario",
    "SetpointChange",
    "disturbance_shapes",
    "scenario_rng",
    "training_campaign",
]

SCENARIO_STREAM, NOISE_STREAM, SENSOR_STREAM = 0, 1, 2


def scenario_rng(seed: int, trial: int, stream: int) -> np.random.Generator:
    """Independent random stream `stream` of `trial` under campaign `seed` (so a trial's
    randomness does not depend on how trials are split across workers)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(trial, stream)))


@dataclass(frozen=True)
class SetpointChange:
    """Move `channel` to `value` (its unit) starting at `at_s` [s], linearly over `ramp_s`
    [s] (0: a step)."""

    channel: str
    at_s: float
    value: float
    ramp_s: float = 0.0

    def __post_init__(self) -> None:
        if self.channel not in CHANNELS:
            raise ValueError(f"unknown channel {self.channel!r}; expected one of {CHANNELS}")
        if not (np.isfinite(self.value) and self.at_s >= 0 and self.ramp_s >= 0):
            raise ValueError(f"invalid change {self}")


@dataclass(frozen=True)
class Scenario:
    """One trial: start at the steady state of `initial`, then apply `changes`."""

    name: str
    duration_s: float
    initial: OperatingPoint
    changes: tuple[SetpointChange, ...] = ()
    description: str = ""

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise ValueError(f"scenario {self.name}: duration_s must be > 0")
        for ch in self.changes:
            if ch.at_s > self.duration_s:
                raise ValueError(f"scenario {self.name}: change at {ch.at_s} s is after the end")

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "description": self.description,
            "duration_s": self.duration_s,
            "initial": asdict(self.initial),
            "changes": [asdict(c) for c in self.changes],
        }

    @classmethod
    def from_dict(cls, d: dict) -> Scenario:
        """The inverse of :meth:`to_dict` (e.g. a dataset manifest's scenarios)."""
        try:
            ini = d["initial"]
            return cls(
                name=d["name"], duration_s=float(d["duration_s"]),
                initial=OperatingPoint(float(ini["line_speed"]), tuple(ini["tension_sp"]),
                                       tuple(ini["chamber_sp"])),
                changes=tuple(SetpointChange(**c) for c in d.get("changes", ())),
                description=d.get("description", ""),
            )
        except (KeyError, TypeError) as e:
            raise ValueError(f"not a scenario description: {e}") from None


@dataclass(frozen=True)
class CampaignRanges:
    """Ranges the training campaign draws set points from (uniform)."""

    line_speed: tuple[float, float] = (0.08, 0.12)
    """line-speed reference [m/s]"""
    tension1: tuple[float, float] = (20.0, 40.0)
    """stage-I tension set point [N]"""
    tension23: tuple[float, float] = (10.0, 90.0)
    """stage-II/III tension set points [N] (the controllable bounds)"""
    chamber1: tuple[float, float] = (30.0, 90.0)
    """chamber-1 set point [degC]: covers the test disturbances"""
    chamber23: tuple[float, float] = (25.0, 70.0)
    """chamber-2/3 set points [degC] (the controllable bounds)"""
    changes: tuple[int, int] = (3, 7)
    """number of set-point changes per trial [min, max]"""
    nominal_start: float = 0.5
    """probability that a trial starts at the nominal operating point"""


_CHANNEL_WEIGHTS = {
    "line_speed": 0.6, "t1_sp": 0.8, "t2_sp": 1.5, "t3_sp": 1.5,
    "Gamma1_sp": 1.5, "Gamma2_sp": 1.2, "Gamma3_sp": 1.2,
}


def _draw(rng: np.random.Generator, r: CampaignRanges, channel: str) -> float:
    rng_of = {
        "line_speed": r.line_speed, "t1_sp": r.tension1, "t2_sp": r.tension23,
        "t3_sp": r.tension23, "Gamma1_sp": r.chamber1, "Gamma2_sp": r.chamber23,
        "Gamma3_sp": r.chamber23,
    }[channel]
    return float(rng.uniform(*rng_of))


def training_campaign(
    p: R2RParams,
    trials: int = 200,
    duration_s: float = 100.0,
    seed: int = 0,
    ranges: CampaignRanges | None = None,
) -> list[Scenario]:
    """The training campaign: `trials` random scenarios of `duration_s` seconds each."""
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if not duration_s >= 10:
        raise ValueError(f"duration must be >= 10 s, got {duration_s}")
    r = ranges or CampaignRanges()
    nominal = nominal_operating_point(p)
    names = list(_CHANNEL_WEIGHTS)
    w = np.array([_CHANNEL_WEIGHTS[n] for n in names])
    w = w / w.sum()
    out = []
    for trial in range(trials):
        rng = scenario_rng(seed, trial, SCENARIO_STREAM)
        if rng.uniform() < r.nominal_start:
            init = nominal
        else:
            init = OperatingPoint(
                line_speed=_draw(rng, r, "line_speed"),
                tension_sp=(_draw(rng, r, "t1_sp"), _draw(rng, r, "t2_sp"),
                            _draw(rng, r, "t3_sp")),
                chamber_sp=(_draw(rng, r, "Gamma1_sp"), _draw(rng, r, "Gamma2_sp"),
                            _draw(rng, r, "Gamma3_sp")),
            )
        n_changes = int(rng.integers(r.changes[0], r.changes[1] + 1))
        times = np.sort(rng.uniform(0.05 * duration_s, 0.85 * duration_s, n_changes))
        changes = []
        for t in times:
            ch = str(rng.choice(names, p=w))
            ramp = 0.0 if rng.uniform() < 0.5 else float(rng.uniform(2.0, 0.2 * duration_s))
            changes.append(SetpointChange(ch, round(float(t), 2), _draw(rng, r, ch),
                                          round(min(ramp, duration_s - t), 2)))
        out.append(Scenario(
            name=f"train-{trial:04d}", duration_s=duration_s, initial=init,
            changes=tuple(changes),
            description=f"random set-point steps/ramps ({n_changes} changes)",
        ))
    return out


def disturbance_shapes() -> list[tuple[str, str, list[tuple[float, float, float]]]]:
    """The three test trials' Γ1-disturbance profiles at unit amplitude.

    Each is ``(name, description, [(at_s, value_per_unit_amplitude, ramp_s), ...])`` on
    channel ``Gamma1_dist`` (K added to chamber 1's input), within 300 s.
    """
    return [
        ("test-1", "Gamma1 disturbance: step up at 40 s, back at 190 s",
         [(40.0, 1.0, 0.0), (190.0, 0.0, 0.0)]),
        ("test-2", "Gamma1 disturbance: ramp up 30-90 s, hold, ramp down 200-250 s",
         [(30.0, 1.0, 60.0), (200.0, 0.0, 50.0)]),
        ("test-3", "Gamma1 disturbance: step to half at 20 s, ramp to full 80-120 s, "
                   "hold, step down at 240 s",
         [(20.0, 0.5, 0.0), (80.0, 1.0, 40.0), (240.0, 0.0, 0.0)]),
    ]
