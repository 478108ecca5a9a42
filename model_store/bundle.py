"""Model bundles: immutable, versioned, self-verifying directories (torch-free).

A bundle holds everything the online side needs to serve one trained model::

    <bundle>/
      manifest.json          BundleManifest: format, version, kind, stage schema, dims,
                             nominal operating point, normalisation, training config,
                             data fingerprint, metrics, library versions, sha256 of every file
      weights.npz            the mean path (MeanPath.to_arrays(); numpy, no pickles)
      casadi/propagate_<k>.casadi, casadi/predict_<k>.casadi
                             the mean-path CasADi functions (MX, Function.save), built natively
                             from the weights: no libtorch needed to read or evaluate them
      <extra files>          e.g. the full torch state of an SDK (for retraining/analysis)
      cache/                 optional platform artefacts added later (compiled solvers);
                             not part of the content and not hashed

Reading a bundle (:meth:`Bundle.open`) checks the format version, every file's hash, that
the weights fit the schema and the manifest's dimensions, and that the serialized CasADi
functions reproduce the numpy mean path; anything else is refused with a
:class:`BundleError` that says what is wrong.  This module never imports torch.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
import platform
import re
import shutil
import sys
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from koopline.model_store.dataset import sha256_file
from koopline.model_store.mean_path import MeanPath, MeanPathFunctions
from koopline.model_store.schema import SchemaError, StageSchema, validation_summary
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

__all__ = [
    "BUNDLE_FORMAT_VERSION",
    "Bundle",
    "BundleError",
    "BundleManifest",
    "write_bundle",
]

BUNDLE_FORMAT_VERSION = 1
MANIFEST = "manifest.json"
WEIGHTS = "weights.npz"
CASADI_DIR = "casadi"
CACHE_DIR = "cache"
VERSION_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._+-]{0,99}$"
_RESERVED = {MANIFEST, WEIGHTS}
# serialized functions must reproduce the numpy mean path to this (relative) tolerance
_FN_RTOL = 1e-9


class BundleError(ValueError):
    """A bundle is corrupt, partial, incompatible or missing; the message says which."""


with warnings.catch_warnings():
    # `schema` is the domain name for the line layout; it shadows pydantic's deprecated
    # BaseModel.schema() classmethod, which nothing here uses.
    warnings.filterwarnings("ignore", message='Field name "schema"', category=UserWarning)

    class BundleManifest(BaseModel):
        """What a bundle is; stored as ``manifest.json``."""

        model_config = ConfigDict(frozen=True, extra="forbid")

        format_version: int = Field(description="bundle format; this koopline reads 1")
        version: str = Field(pattern=VERSION_PATTERN, description="unique name in a registry")
        kind: str = Field(pattern=r"^[a-z][a-z0-9_-]*$", description="'sdk', 'linear', ...")
        created: str = Field(description="UTC creation time, ISO 8601")
        schema: StageSchema
        latent_dims: list[int] = Field(description="latent dimension d_k per stage")
        nominal_inputs: list[dict[str, float]] = Field(
            description="operating point X_nom,k per stage, physical units (schema units)"
        )
        normalisation: list[dict[str, list[float]]] = Field(
            default_factory=list,
            description="per stage x_mean, x_std, y_mean, y_std in physical units "
            "(copied from the weights for readers; checked against them on open)",
        )
        input_coupling: list[dict[str, dict[str, float]]] = Field(
            default_factory=list,
            description="per stage: dependent input -> {controllable input: steady-state gain}; "
            "how measured inputs follow a set-point command (model_store.coupling); [] if none")
        training: dict[str, Any] = Field(default_factory=dict, description="training config")
        data_fingerprint: str = Field(default="", description="sha256 of the training data")
        metrics: dict[str, Any] = Field(default_factory=dict, description="evaluation metrics")
        library_versions: dict[str, str] = Field(default_factory=dict)
        files: dict[str, str] = Field(description="relative path -> sha256 hex of its bytes")

        @field_validator("files")
        @classmethod
        def _paths_are_relative(cls, v: dict[str, str]) -> dict[str, str]:
            for p, h in v.items():
                _check_relpath(p)
                if not re.fullmatch(r"[0-9a-f]{64}", h):
                    raise ValueError(f"files[{p!r}]: {h!r} is not a sha256 hex digest")
            return v


def _check_relpath(p: str) -> None:
    pp = Path(p)
    if pp.is_absolute() or ".." in pp.parts or p != pp.as_posix() or not p:
        raise ValueError(f"bundle file path {p!r} must be relative, normalised and inside the bundle")
    if pp.parts[0] == CACHE_DIR or p == MANIFEST:
        raise ValueError(f"bundle file path {p!r} is reserved")


def _write_synced(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def fsync_dir(path: Path) -> None:
    """fsync a directory (makes a rename inside it durable)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """fsync every file and directory under `root` (used before an atomic rename)."""
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            fd = os.open(Path(dirpath) / name, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(Path(dirpath))


def library_versions() -> dict[str, str]:
    """Versions of the libraries a bundle's content depends on (torch only if loaded)."""
    import pydantic

    out = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "casadi": ca.__version__,
        "pydantic": pydantic.VERSION,
    }
    try:
        from importlib.metadata import version

        out["koopline"] = version("koopline")
    except Exception:  # noqa: BLE001 - not installed as a distribution (source checkout)
        pass
    torch = sys.modules.get("torch")  # never import torch here; record it if the writer used it
    if torch is not None:
        out["torch"] = str(torch.__version__)
    return out


def _weights_bytes(mean_path: MeanPath) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **mean_path.to_arrays())
    return buf.getvalue()


def _normalisation(mp: MeanPath) -> list[dict[str, list[float]]]:
    return [
        {a: [float(v) for v in getattr(st, a)] for a in ("x_mean", "x_std", "y_mean", "y_std")}
        for st in mp.stages
    ]


def _check_consistency(schema: StageSchema, mp: MeanPath, nominal: list[dict[str, float]] | None,
                       latent_dims: list[int] | None) -> None:
    """Raise BundleError unless weights, schema, dims and nominal inputs agree."""
    if mp.n_stages != schema.n_stages:
        raise BundleError(
            f"weights have {mp.n_stages} stages but the schema {schema.line!r} has {schema.n_stages}"
        )
    for k, (st, w) in enumerate(zip(schema.stages, mp.stages, strict=True), start=1):
        if w.n_inputs != len(st.inputs):
            raise BundleError(
                f"stage {k} ({st.name}): weights take {w.n_inputs} inputs, schema lists "
                f"{len(st.inputs)} {st.input_names}"
            )
        if w.n_qualities != len(st.qualities):
            raise BundleError(
                f"stage {k} ({st.name}): weights predict {w.n_qualities} qualities, schema "
                f"lists {len(st.qualities)} {st.quality_names}"
            )
        for a in ("x_std", "y_std"):
            s = getattr(w, a)
            if not (np.all(np.isfinite(s)) and np.all(s > 0)):
                raise BundleError(f"stage {k} ({st.name}): {a} must be finite and > 0")
    if latent_dims is not None and latent_dims != [w.latent_dim for w in mp.stages]:
        raise BundleError(
            f"manifest latent_dims {latent_dims} do not match the weights "
            f"{[w.latent_dim for w in mp.stages]}"
        )
    if nominal is None:
        return
    if len(nominal) != schema.n_stages:
        raise BundleError(f"nominal_inputs has {len(nominal)} stages, schema has {schema.n_stages}")
    for k, (st, nom) in enumerate(zip(schema.stages, nominal, strict=True), start=1):
        try:
            schema.values(k, nom)
        except SchemaError as e:
            raise BundleError(f"nominal_inputs of stage {k} ({st.name}): {e}") from None


def _check_coupling(schema: StageSchema, coupling: list[dict[str, dict[str, float]]]) -> None:
    if not coupling:
        return
    if len(coupling) != schema.n_stages:
        raise BundleError(f"input_coupling has {len(coupling)} stages, schema has {schema.n_stages}")
    for k, (st, c) in enumerate(zip(schema.stages, coupling, strict=True), start=1):
        ctrl = {i.name for i in st.controllable}
        for dep, gains in c.items():
            if dep not in st.input_names or dep in ctrl:
                raise BundleError(f"input_coupling stage {k}: {dep!r} is not a non-controllable input of {st.name}")
            bad = [g for g in gains if g not in ctrl]
            if bad:
                raise BundleError(f"input_coupling stage {k}: {bad} are not controllable inputs of {st.name}")
            if not all(np.isfinite(v) for v in gains.values()):
                raise BundleError(f"input_coupling stage {k}: gains of {dep!r} must be finite")


def _default_version(kind: str, content_hash: str) -> str:
    ts = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return f"{kind}-{ts}-{content_hash[:8]}"


def _content_hash(m: BundleManifest) -> str:
    """sha256 over what determines the bundle's behaviour (not its name or creation time)."""
    doc = {
        "format_version": m.format_version,
        "kind": m.kind,
        "schema": json.loads(m.schema.model_dump_json()),
        "latent_dims": m.latent_dims,
        "nominal_inputs": m.nominal_inputs,
        "input_coupling": m.input_coupling,
        "files": dict(sorted(m.files.items())),
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def write_bundle(
    dest_dir: str | Path,
    *,
    schema: StageSchema,
    mean_path: MeanPath,
    kind: str,
    nominal_inputs: list[dict[str, float]] | None = None,
    training: dict[str, Any] | None = None,
    data_fingerprint: str = "",
    metrics: dict[str, Any] | None = None,
    extra_files: dict[str, bytes | str | Path] | None = None,
    version: str | None = None,
    input_coupling: list[dict[str, dict[str, float]]] | None = None,
) -> Path:
    """Write a complete bundle to `dest_dir` (which must not exist yet) and return its path.

    `nominal_inputs` defaults to the mean path's input normalisation means (the training
    data's mean operating point).  `input_coupling` (see :mod:`model_store.coupling`) says
    per stage how dependent inputs follow the controllable ones.  `extra_files` maps a relative path to bytes, text or a
    file to copy.  `version` defaults to ``<kind>-<UTC time>-<hash prefix>``.  The bundle is
    written to a temporary sibling and renamed into place, so `dest_dir` is either absent
    or complete.  Torch-free.
    """
    dest = Path(dest_dir)
    if dest.exists():
        raise BundleError(f"{dest} already exists: bundles are immutable, choose a new directory")
    _check_consistency(schema, mean_path, None, None)
    if nominal_inputs is None:
        nominal_inputs = [
            {n: float(v) for n, v in zip(st.input_names, w.x_mean, strict=True)}
            for st, w in zip(schema.stages, mean_path.stages, strict=True)
        ]
    nominal_inputs = [{k: float(v) for k, v in d.items()} for d in nominal_inputs]
    _check_consistency(schema, mean_path, nominal_inputs, None)
    _check_coupling(schema, input_coupling or [])

    blobs: dict[str, bytes] = {WEIGHTS: _weights_bytes(mean_path)}
    for name, src in (extra_files or {}).items():
        try:
            _check_relpath(name)
        except ValueError as e:
            raise BundleError(f"extra_files: {e}") from None
        if name in _RESERVED or Path(name).parts[0] == CASADI_DIR:
            raise BundleError(f"extra_files: {name!r} is reserved for the bundle format")
        if isinstance(src, Path):
            blobs[name] = src.read_bytes()
        elif isinstance(src, str):
            blobs[name] = src.encode()
        else:
            blobs[name] = bytes(src)

    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.parent / f".{dest.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        for name, data in blobs.items():
            _write_synced(tmp / name, data)
        fns = mean_path.build_casadi_functions(ca.MX)
        (tmp / CASADI_DIR).mkdir()
        for k in range(mean_path.n_stages):
            fns.propagate[k].save(str(tmp / CASADI_DIR / f"propagate_{k + 1}.casadi"))
            fns.predict[k].save(str(tmp / CASADI_DIR / f"predict_{k + 1}.casadi"))
        files = {
            p.relative_to(tmp).as_posix(): sha256_file(p)
            for p in sorted(tmp.rglob("*")) if p.is_file()
        }
        draft = dict(
            format_version=BUNDLE_FORMAT_VERSION,
            version="draft",
            kind=kind,
            created=_dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            schema=schema,
            latent_dims=[w.latent_dim for w in mean_path.stages],
            nominal_inputs=nominal_inputs,
            normalisation=_normalisation(mean_path),
            input_coupling=input_coupling or [],
            training=training or {},
            data_fingerprint=data_fingerprint,
            metrics=metrics or {},
            library_versions=library_versions(),
            files=files,
        )
        try:
            manifest = BundleManifest(**draft)
            manifest = manifest.model_copy(
                update={"version": version or _default_version(kind, _content_hash(manifest))}
            )
            manifest = BundleManifest.model_validate(json.loads(manifest.model_dump_json()))
        except ValidationError as e:
            raise BundleError(f"invalid bundle manifest: {e}") from None
        _write_synced(tmp / MANIFEST, (manifest.model_dump_json(indent=2) + "\n").encode())
        fsync_tree(tmp)
        os.rename(tmp, dest)
        fsync_dir(dest.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


@dataclass(frozen=True)
class Bundle:
    """An opened, verified bundle.  Build with :meth:`Bundle.open`."""

    path: Path
    manifest: BundleManifest
    mean_path: MeanPath
    content_hash: str
    _fns: list = field(default_factory=list, repr=False, compare=False)

    @property
    def version(self) -> str:
        return self.manifest.version

    @property
    def kind(self) -> str:
        return self.manifest.kind

    @property
    def schema(self) -> StageSchema:
        return self.manifest.schema

    @property
    def nominal_inputs(self) -> list[dict[str, float]]:
        """X_nom,k per stage (0-based list), physical units."""
        return self.manifest.nominal_inputs

    def nominal_vector(self, k: int) -> np.ndarray:
        """X_nom of 0-based stage `k` as a vector in the schema's input order."""
        nom = self.manifest.nominal_inputs[k]
        return np.array([nom[n] for n in self.schema.stages[k].input_names], float)

    @property
    def input_coupling(self) -> list[dict[str, dict[str, float]]]:
        """Per 0-based stage: dependent input -> {controllable input: gain} ([] if none)."""
        return self.manifest.input_coupling

    def coupling_matrix(self, k: int) -> np.ndarray:
        """(p_k × p_k) matrix M of 0-based stage `k` with ``X = X_nom + M ΔX`` for a command ΔX
        that is non-zero on controllable entries only: identity plus the coupling gains
        (row: dependent input, column: controllable input).  Identity without coupling."""
        names = self.schema.stages[k].input_names
        M = np.eye(len(names))
        if self.manifest.input_coupling:
            for dep, gains in self.manifest.input_coupling[k].items():
                for ctrl, g in gains.items():
                    M[names.index(dep), names.index(ctrl)] = g
        return M

    def file(self, name: str) -> Path:
        """Path of a listed bundle file (e.g. an extra file); BundleError if not listed."""
        if name not in self.manifest.files:
            raise BundleError(f"bundle {self.version}: no file {name!r}; it has {sorted(self.manifest.files)}")
        return self.path / name

    def casadi_functions(self) -> MeanPathFunctions:
        """The serialized mean-path functions (``Function.load``; MX, call ``.expand()`` for
        SX), loaded once.  ``mean_path.casadi_functions()`` builds the same from the weights.

        A CasADi Function keeps work memory per object: do not call one object from several
        threads at once (give each worker its own, e.g. ``mean_path.build_casadi_functions``)."""
        if not self._fns:
            self._fns.append(_load_functions(self.path, self.mean_path.n_stages))
        return self._fns[0]

    @classmethod
    def open(cls, path: str | Path, verify: bool = True) -> Bundle:
        """Open the bundle at `path`.

        With ``verify`` (the default) every listed file's sha256 is checked and unlisted
        files (outside ``cache/``) are refused; always checked: the manifest, the format
        version, that the weights fit schema and dimensions, and that the serialized
        CasADi functions load and reproduce the numpy mean path.
        """
        path = Path(path)
        if not path.is_dir():
            raise BundleError(f"bundle {path} does not exist (or is not a directory)")
        mpath = path / MANIFEST
        if not mpath.is_file():
            raise BundleError(f"bundle {path}: {MANIFEST} is missing (partial or not a bundle)")
        try:
            raw = json.loads(mpath.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise BundleError(f"bundle {path}: {MANIFEST} is not valid JSON ({e})") from None
        if not isinstance(raw, dict):
            raise BundleError(f"bundle {path}: {MANIFEST} is not a JSON object")
        fv = raw.get("format_version")
        if fv != BUNDLE_FORMAT_VERSION:
            raise BundleError(
                f"bundle {path}: format_version {fv!r} is incompatible; this koopline reads "
                f"bundle format {BUNDLE_FORMAT_VERSION}"
            )
        try:
            manifest = BundleManifest.model_validate(raw)
        except ValidationError as e:
            raise BundleError(f"bundle {path}: invalid manifest: {validation_summary(e)}") from None

        for name, want in manifest.files.items():
            fp = path / name
            if not fp.is_file():
                raise BundleError(f"bundle {manifest.version}: file {name} is missing (partial bundle)")
            if verify:
                got = sha256_file(fp)
                if got != want:
                    raise BundleError(
                        f"bundle {manifest.version}: {name} is corrupt (sha256 {got[:12]}…, "
                        f"manifest says {want[:12]}…)"
                    )
        if verify:
            listed = set(manifest.files)
            for p in sorted(path.rglob("*")):
                rel = p.relative_to(path)
                if p.is_file() and rel.parts[0] != CACHE_DIR and rel.as_posix() not in listed | {MANIFEST}:
                    raise BundleError(
                        f"bundle {manifest.version}: unlisted file {rel.as_posix()} (not part of "
                        "the published content)"
                    )
        if WEIGHTS not in manifest.files:
            raise BundleError(f"bundle {manifest.version}: manifest lists no {WEIGHTS}")
        try:
            mp = MeanPath.load(path / WEIGHTS)
        except BundleError:
            raise
        except Exception as e:  # noqa: BLE001 - any unreadable weights file is a bundle error
            raise BundleError(f"bundle {manifest.version}: {WEIGHTS} cannot be read: {e}") from None
        try:
            _check_consistency(manifest.schema, mp, manifest.nominal_inputs, manifest.latent_dims)
        except BundleError as e:
            raise BundleError(f"bundle {manifest.version}: {e}") from None
        try:
            _check_coupling(manifest.schema, manifest.input_coupling)
        except BundleError as e:
            raise BundleError(f"bundle {manifest.version}: {e}") from None
        if manifest.normalisation and manifest.normalisation != _normalisation(mp):
            raise BundleError(f"bundle {manifest.version}: manifest normalisation differs from the weights")
        b = cls(path=path, manifest=manifest, mean_path=mp, content_hash=_content_hash(manifest))
        b._check_functions()
        return b

    def _check_functions(self) -> None:
        """The serialized functions must reproduce the numpy mean path at the nominal point."""
        try:
            fns = self.casadi_functions()
        except BundleError:
            raise
        except Exception as e:  # noqa: BLE001 - CasADi raises RuntimeError on bad files
            raise BundleError(f"bundle {self.version}: CasADi functions cannot be loaded: {e}") from None
        mp = self.mean_path
        h = None
        for k in range(mp.n_stages):
            x = self.nominal_vector(k)
            want_h = mp.propagate_np(k, h, x)
            got_h = np.asarray(fns.propagate[k](x) if k == 0 else fns.propagate[k](h, x)).ravel()
            want_y = mp.predict_np(k, want_h)
            got_y = np.asarray(fns.predict[k](want_h)).ravel()
            for what, got, want in (("propagate", got_h, want_h), ("predict", got_y, want_y)):
                if got.shape != want.shape or not np.allclose(got, want, rtol=_FN_RTOL, atol=_FN_RTOL):
                    raise BundleError(
                        f"bundle {self.version}: casadi/{what}_{k + 1} does not match the weights"
                    )
            h = want_h


def _load_functions(path: Path, n: int) -> MeanPathFunctions:
    prop, pred = [], []
    for k in range(1, n + 1):
        for lst, what in ((prop, "propagate"), (pred, "predict")):
            fp = path / CASADI_DIR / f"{what}_{k}.casadi"
            if not fp.is_file():
                raise BundleError(f"bundle {path.name}: {fp.relative_to(path)} is missing")
            lst.append(ca.Function.load(str(fp)))
    return MeanPathFunctions(prop, pred)
