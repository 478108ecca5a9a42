"""Datasets on disk: ``dataset.parquet`` + ``schema.json`` + ``manifest.json`` in one folder.

One row per product (web segment) followed through all stages: ``product_id`` (str,
unique), ``trial`` (int), ``time_s_1..time_s_3`` (time of the product's stage-k sample,
[s]), then one column per schema variable (schema units), then the recorded set points of
:data:`simulator.line.STAGE_SETPOINTS` that the schema does not list (``Gamma2_sp``,
``Gamma3_sp`` [degC]: what the chambers were told, beside what they measured).  The
manifest records the
generator, seed, trials, duration, parameters and scenario descriptions.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from koopline.model_store.schema import StageSchema
from koopline.simulator.campaign import TrialResult, max_pitch_deviation_um, product_rows
from koopline.simulator.line import STAGE_SETPOINTS
from koopline.simulator.params import R2RParams
from koopline.simulator.r2r_schema import r2r_schema

__all__ = ["DATASET_FILE", "MANIFEST_FILE", "SCHEMA_FILE", "Dataset", "load_dataset",
           "write_dataset"]

DATASET_FILE = "dataset.parquet"
SCHEMA_FILE = "schema.json"
MANIFEST_FILE = "manifest.json"
GENERATOR = "koopline.simulator/1"


class DatasetError(ValueError):
    """A dataset folder is missing, incomplete or inconsistent with its schema."""


def _columns(schema: StageSchema) -> list[str]:
    times = [f"time_s_{k}" for k in range(1, schema.n_stages + 1)]
    group = [schema.group_column] if schema.group_column else []
    return [schema.id_column, *group, *times,
            *(n for st in schema.stages for n in [*st.input_names, *st.quality_names])]


def write_dataset(
    out: str | Path,
    results: list[TrialResult],
    p: R2RParams,
    seed: int,
    kind: str,
    extra: dict | None = None,
) -> Path:
    """Write `results` as a dataset folder (created; existing files are replaced)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    schema = r2r_schema()
    per_trial = [product_rows(r) for r in results]
    cols = _columns(schema)
    cols += [n for names in STAGE_SETPOINTS for n in names if n not in cols]
    data = {c: np.concatenate([rows[c] for rows in per_trial]) for c in cols}
    arrays = {
        c: pa.array(data[c].tolist(), pa.string()) if c == schema.id_column
        else pa.array(data[c], pa.int64() if c == schema.group_column else pa.float64())
        for c in cols
    }
    table = pa.table(arrays)
    tmp = out / (DATASET_FILE + ".tmp")
    pq.write_table(table, tmp)
    tmp.replace(out / DATASET_FILE)
    schema.save(out / SCHEMA_FILE)
    manifest = {
        "generator": GENERATOR,
        "kind": kind,
        "seed": seed,
        "trials": len(results),
        "duration_s": sorted({r.scenario.duration_s for r in results}),
        "rows": table.num_rows,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "python": platform.python_version(),
        "parameters": asdict(p),
        "max_pitch_deviation_um": [max_pitch_deviation_um(rows) for rows in per_trial],
        "scenarios": [r.scenario.to_dict() for r in results],
        **(extra or {}),
    }
    (out / MANIFEST_FILE).write_text(json.dumps(manifest, indent=1) + "\n")
    return out


@dataclass(frozen=True)
class Dataset:
    """A loaded dataset: the table (pyarrow), its stage schema and manifest."""

    path: Path
    table: object
    """pyarrow.Table, one row per product"""
    schema: StageSchema
    manifest: dict

    def column(self, name: str) -> np.ndarray:
        if name not in self.table.column_names:
            raise DatasetError(f"{self.path}: no column {name!r}")
        return self.table.column(name).to_numpy(zero_copy_only=False)

    def trial(self, trial: int) -> dict[str, np.ndarray]:
        """The rows of one trial as column arrays, in product order."""
        import pyarrow.compute as pc

        sub = self.table.filter(pc.equal(self.table.column("trial"), trial))
        if sub.num_rows == 0:
            trials = sorted(set(self.column("trial").tolist()))
            raise DatasetError(
                f"{self.path}: trial {trial} not found; trials are {trials[0]}..{trials[-1]}"
            )
        return {c: sub.column(c).to_numpy(zero_copy_only=False) for c in sub.column_names}


def load_dataset(path: str | Path) -> Dataset:
    """Read and check a dataset folder; raises :class:`DatasetError` naming the problem."""
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"dataset folder {path} does not exist")
    for f in (DATASET_FILE, SCHEMA_FILE, MANIFEST_FILE):
        if not (path / f).is_file():
            raise DatasetError(f"dataset {path} is incomplete: {f} is missing")
    schema = StageSchema.load(path / SCHEMA_FILE)
    try:
        manifest = json.loads((path / MANIFEST_FILE).read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path / MANIFEST_FILE}: not valid JSON ({e})") from None
    try:
        table = pq.read_table(path / DATASET_FILE)
    except Exception as e:  # pyarrow raises several types for damaged files
        raise DatasetError(f"{path / DATASET_FILE}: cannot be read as Parquet ({e})") from None
    want = _columns(schema)
    missing = [c for c in want if c not in table.column_names]
    if missing:
        raise DatasetError(f"{path}: columns {missing} of the schema are missing")
    ids = table.column(schema.id_column).to_pylist()
    if len(set(ids)) != len(ids):
        raise DatasetError(f"{path}: product ids are not unique")
    for c in want[1:]:
        a = table.column(c).to_numpy(zero_copy_only=False).astype(float)
        if not np.all(np.isfinite(a)):
            raise DatasetError(f"{path}: column {c!r} has non-finite values")
    return Dataset(path, table, schema, manifest)
