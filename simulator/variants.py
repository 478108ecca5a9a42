"""Plant variants: the R2R line as it may differ from the plant a model was trained on.

A :class:`PlantVariant` changes the plant, never the scenario's recipe: the same operating
point and disturbances run on a different web, a miscalibrated sensor or a drifting room.
The model (trained on the nominal plant) never saw them, so a supervisor that keeps the
pitch deviations small on a variant has to learn the difference from measured qualities.

- ``nominal``: the trained-on plant;
- ``thermal_expansion``: the web's thermal expansion coefficient α +30 % (another film
  grade): every kelvin of web temperature stretches the pitch 30 % more;
- ``thin_web``: the web 15 % thinner (A·E −15 %): the same tension stretches it more;
- ``pitch_sensor_offset``: the stage-II pitch camera reads +2 µm (a calibration offset,
  invisible in its own readings);
- ``ambient_drift``: the room warms by 5 K linearly over the trial (the web enters span 1
  at room temperature; see :mod:`simulator.plant`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

from koopline.simulator.params import R2RParams

if TYPE_CHECKING:
    from koopline.simulator.scenarios import Scenario

__all__ = ["PLANT_VARIANTS", "PlantVariant", "plant_variant"]


@dataclass(frozen=True)
class PlantVariant:
    """How a plant differs from the nominal one."""

    name: str
    description: str
    alpha_factor: float = 1.0
    """thermal expansion coefficient α multiplied by this [-]"""
    thickness_factor: float = 1.0
    """web thickness multiplied by this [-]"""
    sensor_offset: dict[str, float] = field(default_factory=dict)
    """measured quality name -> offset added to every reading (schema unit, e.g. um)"""
    ambient_drift_k: float = 0.0
    """room-temperature change over the whole trial, linear from 0 [K]"""

    def __post_init__(self) -> None:
        for f in ("alpha_factor", "thickness_factor"):
            v = getattr(self, f)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"plant variant {self.name}: {f} must be > 0, got {v}")
        if not math.isfinite(self.ambient_drift_k):
            raise ValueError(f"plant variant {self.name}: ambient_drift_k must be finite")

    def params(self, p: R2RParams) -> R2RParams:
        """The plant's parameters under this variant."""
        if self.alpha_factor == 1.0 and self.thickness_factor == 1.0:
            return p
        return replace(p, alpha=p.alpha * self.alpha_factor,
                       thickness=p.thickness * self.thickness_factor)

    def scenario(self, s: Scenario) -> Scenario:
        """`s` with this variant's room drift added (the recipe and disturbances unchanged)."""
        if not self.ambient_drift_k:
            return s
        from koopline.simulator.scenarios import SetpointChange

        drift = SetpointChange("ambient_dist", 0.0, self.ambient_drift_k, s.duration_s)
        return replace(s, changes=(*s.changes, drift),
                       description=f"{s.description}; room {self.ambient_drift_k:+g} K over "
                       f"the trial")


PLANT_VARIANTS: dict[str, PlantVariant] = {v.name: v for v in (
    PlantVariant("nominal", "the plant the model was trained on"),
    PlantVariant("thermal_expansion", "web thermal expansion coefficient +30 %",
                 alpha_factor=1.3),
    PlantVariant("thin_web", "web 15 % thinner (A*E -15 %)", thickness_factor=0.85),
    PlantVariant("pitch_sensor_offset", "stage-II pitch sensor reads +2 um",
                 sensor_offset={"l2": 2.0}),
    PlantVariant("ambient_drift", "room temperature drifts +5 K over the trial",
                 ambient_drift_k=5.0),
)}
"""the variants by name (``koopline sim closed-loop --plant-variant``)"""


def plant_variant(name: str) -> PlantVariant:
    """The variant called `name`; ValueError naming the known ones otherwise."""
    try:
        return PLANT_VARIANTS[name]
    except KeyError:
        raise ValueError(f"unknown plant variant {name!r}; known: {sorted(PLANT_VARIANTS)}") from None
