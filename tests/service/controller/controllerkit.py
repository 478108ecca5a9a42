"""Helpers of the controller tests: a linear-Gaussian toy line whose optimum is known in
closed form."""

from __future__ import annotations

import numpy as np
from koopline.model_store.mean_path import Dense, MeanPath, StageWeights
from koopline.model_store.schema import StageSchema


def linear_toy(*, seed: int = 0, max_delta: float = 5.0, track: bool = False,
               n_stages: int = 3, fixed: tuple[int, ...] = ()) -> tuple[StageSchema, MeanPath, list[dict[str, float]]]:
    """A linear SDK (identity activations): stage 1 input a1 (measured only); stages ≥ 2 have
    a controllable u_k (except stages in ``fixed``) and a measured w_k; qualities y_k (nominal target, or track y1)."""
    rng = np.random.default_rng(seed)
    stages, weights, nominal = [], [], []
    for k in range(1, n_stages + 1):
        ins = [{"name": f"a{k}" if k == 1 else f"w{k}", "unit": "1", "physical_range": [-100.0, 100.0]}]
        if k > 1 and k not in fixed:
            ins.append({"name": f"u{k}", "unit": "1", "physical_range": [-100.0, 100.0],
                        "controllable": True, "bounds": [-50.0, 50.0], "max_delta": max_delta})
        q = {"name": f"y{k}", "unit": "1", "physical_range": [-1e4, 1e4]}
        if track and k > 1:
            q["target"] = {"kind": "track", "quality": "y1"}
        stages.append({"name": f"S{k}", "inputs": ins, "qualities": [q]})
        n_in, d = len(ins), 3
        enc = [Dense(rng.normal(size=(d, n_in)), rng.normal(size=d), "identity")]
        head = [Dense(rng.normal(size=(1, d)), rng.normal(size=1), "identity")]
        K = None if k == 1 else 0.5 * rng.normal(size=(d, d))
        weights.append(StageWeights(enc, head, K, rng.normal(size=n_in), 1 + rng.random(n_in),
                                    rng.normal(size=1), 1 + rng.random(1)))
        nominal.append({i["name"]: float(rng.normal()) for i in ins})
    schema = StageSchema.model_validate({"line": "linear-toy", "stages": stages})
    return schema, MeanPath(weights), nominal
