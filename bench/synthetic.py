"""A synthetic stand-in for the R2R line: its stage schema, a random mean path of the trained
model's size, and random disturbance cases.

Used by the controller's tests and by the solver benchmark until (and unless) a trained
bundle and the simulator's test scenarios exist.  Nothing here claims to be the plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from koopline.model_store.mean_path import MeanPath, random_mean_path
from koopline.model_store.schema import StageSchema

__all__ = ["NOMINAL", "DisturbanceCase", "SyntheticBundle", "nominal_inputs", "r2r_like_schema",
           "random_cases", "synthetic_mean_path"]

# line speed v [m/s], tension set point t_sp [N], chamber temperature Gamma [degC]
NOMINAL = [{f"v{k}": 0.1, f"t{k}_sp": 30.0, f"Gamma{k}": 50.0} for k in (1, 2, 3)]


def nominal_inputs(n_stages: int = 3) -> list[dict[str, float]]:
    """The nominal operating point of :func:`r2r_like_schema` with `n_stages` stages."""
    return [{f"v{k}": 0.1, f"t{k}_sp": 30.0, f"Gamma{k}": 50.0} for k in range(1, n_stages + 1)]


def r2r_like_schema(n_stages: int = 3) -> StageSchema:
    """`n_stages` stages shaped like R2R's (three by default); t_sp and Gamma of every stage
    but the first controllable; every l_k tracks l1.

    Physical ranges are centred on the nominal point, so :func:`random_mean_path`'s
    normalisation (range middle, range / 6) is the R2R one: t ≈ 30 ± 10 N, Γ ≈ 50 ± 10 °C,
    l ≈ 1e5 ± 100 µm.
    """
    if n_stages < 2:
        raise ValueError(f"a line to control needs at least 2 stages, got {n_stages}")
    stages = []
    for k in range(1, n_stages + 1):
        ctrl = k > 1
        stages.append({
            "name": ["I", "II", "III"][k - 1] if n_stages == 3 else f"S{k}",
            "inputs": [
                {"name": f"v{k}", "unit": "m/s", "physical_range": [0.0, 0.2]},
                {"name": f"t{k}_sp", "unit": "N", "physical_range": [0.0, 60.0],
                 "controllable": ctrl, **({"bounds": [10.0, 50.0], "max_delta": 25.0} if ctrl else {})},
                {"name": f"Gamma{k}", "unit": "degC", "physical_range": [20.0, 80.0],
                 "controllable": ctrl, **({"bounds": [30.0, 70.0], "max_delta": 15.0} if ctrl else {})},
            ],
            "qualities": [
                {"name": f"t{k}", "unit": "N", "physical_range": [0.0, 60.0], "weight": 0.0},
                {"name": f"l{k}", "unit": "um", "physical_range": [99700.0, 100300.0],
                 **({"target": {"kind": "track", "quality": "l1"}} if k > 1 else {})},
            ],
        })
    line = "r2r-synthetic" if n_stages == 3 else f"r2r-synthetic-{n_stages}"
    return StageSchema.model_validate({"line": line, "stages": stages})


def synthetic_mean_path(schema: StageSchema, *, seed: int = 0, latent_dim: int = 40,
                        hidden: int = 64) -> MeanPath:
    """A random mean path, by default of the trained R2R model's size (latent 40, hidden 64,
    tanh)."""
    return random_mean_path(schema, latent_dim=latent_dim, hidden=hidden, seed=seed)


class SyntheticBundle:
    """The parts of a bundle the controller reads, for a synthetic line."""

    def __init__(self, mean_path: MeanPath, schema: StageSchema,
                 nominal: list[dict[str, float]]) -> None:
        self.mean_path, self.schema, self.nominal_inputs = mean_path, schema, nominal
        self.version = "synthetic"


@dataclass(frozen=True)
class DisturbanceCase:
    """A product disturbed upstream: its measured inputs for stages 1..k (physical units)."""

    k: int
    inputs: list[dict[str, float]]


def random_cases(schema: StageSchema, n: int, *, seed: int = 0) -> list[DisturbanceCase]:
    """``n`` products at stage 1 or 2 (alternating): Gamma1 disturbed by up to ±30 K, other
    measured inputs within ±5 % (stage II inputs as if a previous command had moved them)."""
    rng = np.random.default_rng(seed)
    out = []
    for c in range(n):
        k = 1 + c % (schema.n_stages - 1)
        xs = []
        nominal = nominal_inputs(schema.n_stages)
        for j in range(k):
            x = {}
            for inp in schema.stage(j + 1).inputs:
                v = nominal[j][inp.name]
                v *= 1 + rng.uniform(-0.05, 0.05)
                if inp.name == "Gamma1":
                    v = nominal[0]["Gamma1"] + rng.uniform(-30, 30)
                lo, hi = inp.bounds or inp.physical_range
                x[inp.name] = float(np.clip(v, lo, hi))
            xs.append(x)
        out.append(DisturbanceCase(k, xs))
    return out
