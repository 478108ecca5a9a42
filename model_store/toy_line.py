"""A small synthetic line for tests and examples: 'press-bake', 2 stages (torch-free).

Its shape and names differ from the R2R line on purpose (3 + 2 inputs, 1 + 2 qualities, a
quality that tracks an upstream one), and its data follow a known nonlinear propagation,
so code that must work for any line can be checked on it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from koopline.model_store.dataset import LineDataset
from koopline.model_store.schema import StageSchema

__all__ = ["press_bake_data", "press_bake_schema", "write_press_bake_dataset"]


def press_bake_schema() -> StageSchema:
    """The press-bake line's stage schema."""
    return StageSchema.model_validate(_schema_dict())


def _schema_dict() -> dict:
    """A 2-stage 'press and bake' line: names and shapes unlike the R2R line."""
    return {
        "line": "press-bake",
        "id_column": "part",
        "group_column": "batch",
        "stages": [
            {
                "name": "press",
                "inputs": [
                    {"name": "force", "unit": "kN", "physical_range": [0.0, 100.0]},
                    {"name": "dwell", "unit": "s", "physical_range": [0.0, 10.0]},
                    {"name": "die_temp", "unit": "degC", "physical_range": [20.0, 200.0]},
                ],
                "qualities": [{"name": "thickness", "unit": "mm", "physical_range": [0.5, 3.0]}],
            },
            {
                "name": "bake",
                "inputs": [
                    {"name": "oven_temp", "unit": "degC", "physical_range": [100.0, 300.0],
                     "controllable": True, "bounds": [150.0, 250.0]},
                    {"name": "belt_speed", "unit": "m/min", "physical_range": [0.1, 5.0]},
                ],
                "qualities": [
                    {"name": "hardness", "unit": "HV", "physical_range": [50.0, 400.0]},
                    {"name": "final_thickness", "unit": "mm", "physical_range": [0.5, 3.0],
                     "target": {"kind": "track", "quality": "thickness"}},
                ],
            },
        ],
    }


def press_bake_data(n_batches: int = 20, per_batch: int = 50, seed: int = 0) -> LineDataset:
    """Synthetic products: the baked thickness and hardness depend nonlinearly on the
    pressed thickness (upstream) and on the bake settings; small measurement noise."""
    rng = np.random.default_rng(seed)
    n = n_batches * per_batch
    force = rng.uniform(20, 80, n)
    dwell = rng.uniform(1, 9, n)
    die = rng.uniform(60, 180, n)
    thick = 2.5 - 0.015 * force * (1 - np.exp(-dwell / 3)) + 0.002 * (die - 120) + rng.normal(0, 0.005, n)
    oven = rng.uniform(150, 250, n)
    belt = rng.uniform(0.5, 4.0, n)
    exposure = (oven - 100) / belt
    hard = 100 + 80 * np.tanh(exposure / 60) + 40 * (2.5 - thick) + rng.normal(0, 1.0, n)
    final = thick * (1 - 2e-4 * (oven - 150)) - 0.01 * np.log(belt) + rng.normal(0, 0.002, n)
    cols = {"part": np.arange(n), "batch": np.repeat(np.arange(n_batches), per_batch),
            "force": force, "dwell": dwell, "die_temp": die, "thickness": thick,
            "oven_temp": oven, "belt_speed": belt, "hardness": hard, "final_thickness": final}
    return LineDataset.from_columns(press_bake_schema(), cols, source=f"press-bake(seed={seed})")


def write_press_bake_dataset(dest, *, fmt: str = "csv", **kw) -> Path:
    """Write press_bake_data(**kw) as a dataset directory (dataset.<fmt> + schema.json)."""
    import pyarrow as pa

    data = press_bake_data(**kw)
    schema = data.schema
    cols = {schema.id_column: data.ids, schema.group_column: data.groups}
    for name in [*schema.input_names, *schema.quality_names]:
        cols[name] = data.column(name)
    table = pa.table(cols)
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    if fmt == "csv":
        import pyarrow.csv as pacsv

        pacsv.write_csv(table, dest / "dataset.csv")
    elif fmt == "parquet":
        import pyarrow.parquet as pq

        pq.write_table(table, dest / "dataset.parquet")
    else:
        raise ValueError(f"unknown format {fmt!r} (csv or parquet)")
    schema.save(dest / "schema.json")
    return dest
