"""A synthetic stand-in for the R2R line: its stage schema, a random mean path of the trained
model's size, and random disturbance cases.

Used by the controller's tests and by the solver benchmark until (and unless) a trained
bundle and the simulator's test scenarios exist.  Nothing here claims to be the plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model_store.mean_path import Dense, MeanPath, StageWeights
from model_store.schema import StageSchema

__all__ = ["DisturbanceCase", "r2r_like_schema", "random_cases", "random_mean_path", "NOMINAL"]

# line speed v [m/s], tension set point t_sp [N], chamber temperature Gamma [degC]
NOMINAL = [
    {"v1": 0.1, "t1_sp": 30.0, "Gamma1": 50.0},
    {"v2": 0.1, "t2_sp": 30.0, "Gamma2": 50.0},
    {"v3": 0.1, "t3_sp": 30.0, "Gamma3": 50.0},
]


def r2r_like_schema() -> StageSchema:
    """Three stages; t_sp and Gamma of stages II and III controllable; l2, l3 track l1."""
    stages = []
    for k in (1, 2, 3):
        ctrl = k > 1
        stages.append({
            "name": ["I", "II", "III"][k - 1],
            "inputs": [
                {"name": f"v{k}", "unit": "m/s", "physical_range": [0.0, 1.0]},
                {"name": f"t{k}_sp", "unit": "N", "physical_range": [0.0, 100.0],
                 "controllable": ctrl, **({"bounds": [10.0, 60.0], "max_delta": 25.0} if ctrl else {})},
                {"name": f"Gamma{k}", "unit": "degC", "physical_range": [0.0, 120.0],
                 "controllable": ctrl, **({"bounds": [30.0, 70.0], "max_delta": 15.0} if ctrl else {})},
            ],
            "qualities": [
                {"name": f"t{k}", "unit": "N", "physical_range": [0.0, 200.0], "weight": 0.0},
                {"name": f"l{k}", "unit": "um", "physical_range": [9.0e4, 1.1e5],
                 **({"target": {"kind": "track", "quality": "l1"}} if k > 1 else {})},
            ],
        })
    return StageSchema.model_validate({"line": "r2r-synthetic", "stages": stages})


def random_mean_path(schema: StageSchema, *, latent: int = 40, hidden: int = 64, seed: int = 0,
                     activation: str = "tanh") -> MeanPath:
    """A random mean path with the trained model's shape: encoder in→hidden→latent, head
    latent→hidden→qualities, Koopman matrices of spectral radius < 1, and the R2R
    normalisation (x around NOMINAL; t ≈ 30 ± 5 N, l ≈ 1e5 ± 100 um)."""
    rng = np.random.default_rng(seed)
    stages = []
    for k, st in enumerate(schema.stages):
        n_in, n_q = len(st.inputs), len(st.qualities)

        def layer(n_out, n_inp, act):
            return Dense(rng.normal(0, 1 / np.sqrt(n_inp), (n_out, n_inp)), rng.normal(0, 0.1, n_out), act)

        enc = [layer(hidden, n_in, activation), layer(latent, hidden, "identity")]
        head = [layer(hidden, latent, activation), layer(n_q, hidden, "identity")]
        K = None
        if k > 0:
            K = rng.normal(0, 1, (latent, latent))
            K *= 0.7 / max(abs(np.linalg.eigvals(K)))
        nom = NOMINAL[k] if k < len(NOMINAL) else {}
        x_mean = np.array([nom.get(i.name, 0.5 * sum(i.physical_range)) for i in st.inputs])
        x_std = np.array([0.01 if i.unit == "m/s" else 5.0 for i in st.inputs])
        y_mean = np.array([1.0e5 if q.unit == "um" else 30.0 for q in st.qualities])
        y_std = np.array([100.0 if q.unit == "um" else 5.0 for q in st.qualities])
        stages.append(StageWeights(enc, head, K, x_mean, x_std, y_mean, y_std))
    return MeanPath(stages)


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
        for j in range(k):
            x = {}
            for inp in schema.stage(j + 1).inputs:
                v = NOMINAL[j][inp.name]
                v *= 1 + rng.uniform(-0.05, 0.05)
                if inp.name == "Gamma1":
                    v = NOMINAL[0]["Gamma1"] + rng.uniform(-30, 30)
                lo, hi = inp.bounds or inp.physical_range
                x[inp.name] = float(np.clip(v, lo, hi))
            xs.append(x)
        out.append(DisturbanceCase(k, xs))
    return out
