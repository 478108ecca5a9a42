"""A small synthetic plant that is not R2R: a 4-stage film line (cast → heat → stretch → wind).

Own names and units, qualities in metres, and a slow heater: the heater temperature follows
its power set point with a lag of ~15 products, so a recorded product's temperature is not
the one its set point would give at steady state.  Columns are named ``<stage>_<variable>``,
as a plant historian might export them; one row per product, ``product_id`` and ``trial``.

    cast:    cast_melt_temp [degC], cast_gap [mm]            -> cast_thickness [m]   (~100 µm)
    heat:    heat_power [kW] (set point), heat_temp [degC]   -> heat_width [m]       (~0.5 m)
    stretch: stretch_ratio [1] (set point), stretch_tension [N] -> stretch_thickness [m] (~33 µm)
    wind:    wind_tension [N] (set point), wind_speed [m/s]  -> wind_thickness [m], wind_width [m]

The physics is made up but smooth and mildly nonlinear; set points are varied in the
recordings (as a plant's step tests would) so their effects can be learned.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: the units a line engineer would write into the drafted schema
UNITS = {
    "cast_melt_temp": "degC", "cast_gap": "mm", "cast_thickness": "m",
    "heat_power": "kW", "heat_temp": "degC", "heat_width": "m",
    "stretch_ratio": "1", "stretch_tension": "N", "stretch_thickness": "m",
    "wind_tension": "N", "wind_speed": "m/s", "wind_thickness": "m", "wind_width": "m",
}
#: the set points the controller may move: bounds and the largest move of one command
CONTROLLABLE = {"heat_power": ([8.5, 11.5], 1.0), "stretch_ratio": ([2.93, 3.07], 0.05),
                "wind_tension": ([45.0, 55.0], 4.0)}
QUALITY_PATTERN = "_(thickness|width)$"


def _ar1(rng, n, mean, std, phi=0.9):
    x = np.empty(n)
    x[0] = rng.normal(0, std)
    e = rng.normal(0, std * np.sqrt(1 - phi**2), n)
    for t in range(1, n):
        x[t] = phi * x[t - 1] + e[t]
    return mean + x


def foil_table(n_trials: int, per_trial: int, seed: int) -> dict[str, np.ndarray]:
    """The recorded products of `n_trials` runs of `per_trial` products each."""
    rng = np.random.default_rng(seed)
    cols: dict[str, list] = {}
    for trial in range(n_trials):
        n = per_trial
        melt = _ar1(rng, n, 230.0, 2.0)
        gap = _ar1(rng, n, 0.50, 0.01, phi=0.95)
        thick1 = 1e-4 * (gap / 0.5) * (1 - 0.004 * (melt - 230)) + rng.normal(0, 2e-7, n)
        # heater power: step tests every 20 products; the temperature lags it (τ = 15 products)
        power = np.repeat(rng.uniform(8.7, 11.3, n // 20 + 1), 20)[:n]
        temp = np.empty(n)
        t = 150.0 + 10.0 * (power[0] - 10.0)
        for i in range(n):
            t += (150.0 + 10.0 * (power[i] - 10.0) - t) / 15.0
            temp[i] = t + rng.normal(0, 0.2)
        width2 = 0.5 * (1 - 5e-4 * (temp - 150)) + 2e-2 * (thick1 - 1e-4) / 1e-4 * 0.05 \
            + rng.normal(0, 3e-5, n)
        ratio = rng.uniform(2.92, 3.08, n)
        tension3 = 200 + 500 * (ratio - 3) + rng.normal(0, 2.0, n)
        thick3 = thick1 / ratio * (1 + 1e-3 * (temp - 150)) + rng.normal(0, 1e-7, n)
        wtension = rng.uniform(44.0, 56.0, n)
        speed = _ar1(rng, n, 2.0, 0.03)
        thick4 = thick3 * (1 - 2e-3 * (wtension - 50)) * (1 + 0.01 * (speed - 2)) + rng.normal(0, 1e-7, n)
        width4 = width2 * (1 - 8e-4 * (wtension - 50)) + rng.normal(0, 2e-5, n)
        block = {
            "product_id": [f"T{trial}-P{i:04d}" for i in range(n)], "trial": [trial] * n,
            "cast_melt_temp": melt, "cast_gap": gap, "cast_thickness": thick1,
            "heat_power": power, "heat_temp": temp, "heat_width": width2,
            "stretch_ratio": ratio, "stretch_tension": tension3, "stretch_thickness": thick3,
            "wind_tension": wtension, "wind_speed": speed, "wind_thickness": thick4,
            "wind_width": width4,
        }
        for k, v in block.items():
            cols.setdefault(k, []).extend(list(v))
    return {k: np.asarray(v) for k, v in cols.items()}


def write_table(cols: dict[str, np.ndarray], path: Path) -> Path:
    """Write the table as .csv or .parquet (by the suffix of `path`)."""
    import pyarrow as pa

    table = pa.table(cols)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".csv":
        import pyarrow.csv as pacsv

        pacsv.write_csv(table, path)
    else:
        import pyarrow.parquet as pq

        pq.write_table(table, path)
    return path


def edit_schema(doc: dict) -> dict:
    """What the line engineer does to the drafted schema (as JSON): units, the set points
    the controller may move, and the qualities to control with their targets."""
    for st in doc["stages"]:
        for v in [*st["inputs"], *st["qualities"]]:
            v["unit"] = UNITS[v["name"]]
        for v in st["inputs"]:
            if v["name"] in CONTROLLABLE:
                bounds, max_delta = CONTROLLABLE[v["name"]]
                v.update(controllable=True, bounds=bounds, max_delta=max_delta)
                lo, hi = v["physical_range"]  # the bounds must lie inside the physical range
                v["physical_range"] = [min(lo, bounds[0]), max(hi, bounds[1])]
        for q in st["qualities"]:
            if q["name"] in ("stretch_thickness", "wind_thickness"):
                q.update(weight=1.0, target={"kind": "nominal"})
            elif q["name"] == "wind_width":
                q.update(weight=1.0, target={"kind": "track", "quality": "heat_width"})
    return doc
