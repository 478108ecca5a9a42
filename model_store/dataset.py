"""Datasets of a line: one row per product, one column per schema variable (torch-free).

A dataset directory holds ``dataset.parquet`` (or ``dataset.csv``) and ``schema.json``; a
single Parquet/CSV file can be given with a separate schema.  Loading checks every schema
variable is a numeric column, finite, and (by default) inside its physical range, and
says which column and row break a rule.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from koopline.model_store.schema import SchemaError, StageSchema

__all__ = ["ColumnProblem", "DatasetError", "LineDataset", "column_problems", "find_data_file",
           "load_dataset", "read_table", "sha256_file"]

DATA_FILES = ("dataset.parquet", "dataset.csv")


class DatasetError(ValueError):
    """A dataset cannot be used with its schema; the message names the file and column."""


@dataclass(frozen=True)
class LineDataset:
    """Products of one line.  Arrays are float64 in the schema's units.

    ``X[k]``: (n, p_k) inputs of 0-based stage k in schema order; ``Y[k]``: (n, q_k) qualities;
    ``times[k]``: (n,) when each product was at stage k [s] (columns ``time_s_1..N``), if the
    data has them (lagged-actuator identification needs them).
    """

    schema: StageSchema
    X: list[np.ndarray]
    Y: list[np.ndarray]
    ids: np.ndarray
    groups: np.ndarray | None
    fingerprint: str
    source: str = ""
    times: list[np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.ids)

    def subset(self, idx: np.ndarray) -> LineDataset:
        """Rows `idx` (indices or boolean mask) as a new dataset."""
        idx = np.asarray(idx)
        return LineDataset(
            self.schema, [x[idx] for x in self.X], [y[idx] for y in self.Y], self.ids[idx],
            None if self.groups is None else self.groups[idx], self.fingerprint, self.source,
            None if self.times is None else [t[idx] for t in self.times],
        )

    def column(self, name: str) -> np.ndarray:
        """One variable's values (n,)."""
        k = self.schema.stage_of(name) - 1
        st = self.schema.stages[k]
        if name in st.input_names:
            return self.X[k][:, st.input_names.index(name)]
        return self.Y[k][:, st.quality_names.index(name)]

    @classmethod
    def from_columns(cls, schema: StageSchema, columns: dict[str, np.ndarray], *,
                     source: str = "data", fingerprint: str = "",
                     check_ranges: bool = True) -> LineDataset:
        """Build from named columns (e.g. a table read from disk), with every check."""
        for problem in column_problems(schema, columns, check_ranges=check_ranges):
            raise DatasetError(f"{source}: {problem.message}")
        arrays = {name: np.asarray(columns[name]).astype(np.float64)
                  for name in [*schema.input_names, *schema.quality_names]}
        n = len(next(iter(arrays.values())))
        ids = np.asarray(columns[schema.id_column]) if schema.id_column in columns else np.arange(n)
        groups = None
        if schema.group_column and schema.group_column in columns:
            groups = np.asarray(columns[schema.group_column])
        X = [np.column_stack([arrays[v] for v in st.input_names]) for st in schema.stages]
        Y = [np.column_stack([arrays[v] for v in st.quality_names]) for st in schema.stages]
        names = [f"time_s_{k}" for k in range(1, schema.n_stages + 1)]
        times = None
        if all(c in columns for c in names):
            times = [np.asarray(columns[c], float) for c in names]
            if not all(np.isfinite(t).all() for t in times):
                raise DatasetError(f"{source}: the time_s_k columns have NaN/inf values")
        return cls(schema, X, Y, ids, groups, fingerprint, source, times)


@dataclass(frozen=True)
class ColumnProblem:
    """One way a table breaks its schema: the column (and first row) concerned."""

    column: str | None
    message: str
    rows: tuple[int, ...] = ()


def column_problems(schema: StageSchema, columns: dict[str, np.ndarray], *,
                    check_ranges: bool = True, max_rows: int = 5) -> Iterator[ColumnProblem]:
    """Every problem of `columns` against `schema`, column by column (missing, not numeric,
    NaN/inf, outside the physical range; up to `max_rows` offending rows each)."""
    missing = [n for n in [*schema.input_names, *schema.quality_names] if n not in columns]
    if missing:
        yield ColumnProblem(None, f"columns {missing} of schema {schema.line!r} are missing; "
                            f"found {sorted(columns)}")
    n = None
    for st in schema.stages:
        for var in [*st.inputs, *st.qualities]:
            if var.name not in columns:
                continue
            col = np.asarray(columns[var.name])
            n = len(col) if n is None else n
            if col.dtype.kind not in "iuf":
                yield ColumnProblem(var.name, f"column {var.name!r} is not numeric (dtype {col.dtype})")
                continue
            col = col.astype(np.float64)
            bad = np.flatnonzero(~np.isfinite(col))
            if len(bad):
                yield ColumnProblem(var.name, f"column {var.name!r} has {len(bad)} NaN/inf values "
                                    f"(first at row {int(bad[0])})", tuple(bad[:max_rows].tolist()))
            if check_ranges:
                lo, hi = var.physical_range
                out = np.flatnonzero((col < lo) | (col > hi))
                if len(out):
                    i = int(out[0])
                    yield ColumnProblem(
                        var.name, f"column {var.name!r} has {len(out)} values outside the physical "
                        f"range [{lo}, {hi}] {var.unit} (row {i}: {col[i]}); wrong units?",
                        tuple(out[:max_rows].tolist()))
    if n == 0:
        yield ColumnProblem(None, "no rows")


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file's bytes (dataset fingerprints, bundle file hashes)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_table(path: str | Path) -> dict[str, np.ndarray]:
    """The columns of a .parquet or .csv file, by name."""
    path = Path(path)
    try:
        if path.suffix == ".parquet":
            import pyarrow.parquet as pq

            table = pq.read_table(path)
        elif path.suffix == ".csv":
            import pyarrow.csv as pacsv

            table = pacsv.read_csv(path)
        else:
            raise DatasetError(f"{path}: unsupported data file (use .parquet or .csv)")
    except DatasetError:
        raise
    except Exception as e:  # noqa: BLE001 - pyarrow raises several types for unreadable files
        raise DatasetError(f"{path}: cannot be read as a table ({e})") from None
    return {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}


def find_data_file(path: str | Path) -> Path:
    """The table of a dataset: `path` itself (a .parquet/.csv file) or the dataset.parquet
    (else dataset.csv) in directory `path`."""
    path = Path(path)
    if path.is_dir():
        files = [path / f for f in DATA_FILES if (path / f).is_file()]
        if not files:
            raise DatasetError(f"{path}: no {' or '.join(DATA_FILES)} in this directory")
        return files[0]
    if path.is_file():
        return path
    raise DatasetError(f"dataset {path} does not exist")


def load_dataset(path: str | Path, schema: StageSchema | str | Path | None = None, *,
                 check_ranges: bool = True) -> LineDataset:
    """Load a dataset directory or file.

    `schema` defaults to ``schema.json`` beside the data.  If both are present and differ
    in their variables, the given schema wins only when the directory's agrees with it on
    stage layout; otherwise a :class:`DatasetError` says how they differ.
    """
    path = Path(path)
    data_file = find_data_file(path)
    beside = (path if path.is_dir() else path.parent) / "schema.json"
    try:
        own = StageSchema.load(beside) if beside.is_file() else None
        if schema is None:
            if own is None:
                raise DatasetError(f"{path}: no schema.json beside the data; pass a schema")
            schema = own
        elif not isinstance(schema, StageSchema):
            schema = StageSchema.load(schema)
    except SchemaError as e:
        raise DatasetError(str(e)) from None
    if own is not None and own is not schema:
        a = [(st.input_names, st.quality_names) for st in own.stages]
        b = [(st.input_names, st.quality_names) for st in schema.stages]
        if a != b:
            raise DatasetError(
                f"{path}: the given schema ({schema.line!r}) does not match the dataset's own "
                f"schema.json ({own.line!r}): stages {b} vs {a}"
            )
    cols = read_table(data_file)
    return LineDataset.from_columns(schema, cols, source=str(data_file),
                                    fingerprint=sha256_file(data_file), check_ranges=check_ranges)
