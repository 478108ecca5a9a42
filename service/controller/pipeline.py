"""The controller's build as four separately callable steps (as acados does).

    desc = describe(bundle, ControllerConfig())     # the OCPs: dims, parameters, bounds (pure)
    src = generate(desc, cache_dir)                 # C code + manifest.json on disk
    lib = compile_library(src, "gcc", compiler_flags("gcc"))   # shared libraries on disk
    ev = load(desc, lib)                            # evaluators (per-process prototypes)

:class:`FeedforwardController` runs exactly these steps (``_build``); each step's output on
disk is re-used by a later run without redoing the earlier steps, and can be reopened on
its own (:meth:`GeneratedSource.open`, :meth:`CompiledLibrary.open`).

Cache layout (every file written to a temporary name and renamed into place, so processes
sharing one cache directory never see a half-written file; no ``os.chdir``)::

    <cache_dir>/gen-<formulation key>/manifest.json   what the generated code was made from
    <cache_dir>/gen-<formulation key>/<unit>.c        the generated C of each unit
    <cache_dir>/<library key>/manifest.json           the above + C hashes, compiler, flags
    <cache_dir>/<library key>/<unit>.c, <unit>.so     the exact C compiled, and its library

Units: ``fast`` (the fast path's f/∇f/∇²f, f and deviations of every stage with decisions,
and the mean path of every stage) or ``nlp_k<k>`` (IPOPT's problem functions of stage k).

The formulation key hashes the mean-path weights, the stage schema, the problem structure,
the Hessian choice, the CasADi version and every source file of this package and of
``model_store/mean_path.py`` (:func:`sources_sha256`: no hand-kept list of "generators",
so moved code can never reuse stale output).  The library key hashes that manifest, the
generated C itself, the compiler's version and the flags.  So a changed model, formulation,
generator, code or compiler never loads a stale library, and an unchanged one is never
regenerated or rebuilt.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import math
import os
import shutil
import subprocess
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from koopline.model_store import mean_path as _mean_path_module
from koopline.model_store.mean_path import MeanPath
from koopline.model_store.schema import QualityTarget, SchemaError, StageSchema

from .build import CompilerUnavailable, compiler_version, tune_source
from .config import ControllerConfig
from .problem import FeedforwardProblem
from .solvers import (
    FastEvaluator,
    MeanPathEvaluator,
    fast_library_functions,
    load_native_newton,
    nlp_dependencies,
)

__all__ = ["CompiledLibrary", "ControllerDescription", "Evaluators", "GeneratedSource",
           "compile_library", "describe", "generate", "load", "sources_sha256"]

log = logging.getLogger(__name__)

_PACKAGE = Path(__file__).resolve().parent


# --------------------------------------------------------------------------------------
# source hash
# --------------------------------------------------------------------------------------

def sources_sha256(package: Path | None = None, extra: tuple[Path, ...] | None = None) -> str:
    """sha256 over every file of the controller package (``package``, default this one,
    recursively, bytecode caches left out) and the ``extra`` files (default: the model's
    mean-path module), each with its path relative to its root: any edited, added, removed
    or renamed file changes it.  The default is computed once per process (the code it
    describes is the code this process runs)."""
    if package is None and extra is None:
        return _this_package_sha256()
    return _hash_sources(Path(package or _PACKAGE),
                         extra if extra is not None else (Path(_mean_path_module.__file__),))


@functools.lru_cache(maxsize=1)
def _this_package_sha256() -> str:
    return _hash_sources(_PACKAGE, (Path(_mean_path_module.__file__),))


def _hash_sources(package: Path, extra: tuple[Path, ...]) -> str:
    h = hashlib.sha256()
    files = sorted(p for p in package.rglob("*")
                   if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc")
    for p in files:
        h.update(p.relative_to(package).as_posix().encode() + b"\0")
        h.update(hashlib.sha256(p.read_bytes()).digest())
    for p in extra:
        h.update(Path(p).name.encode() + b"\0")
        h.update(hashlib.sha256(Path(p).read_bytes()).digest())
    return h.hexdigest()


def _weights_sha256(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _key(manifest: dict) -> str:
    return hashlib.sha256(json.dumps(manifest, sort_keys=True).encode()).hexdigest()[:20]


# --------------------------------------------------------------------------------------
# 1. describe
# --------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ControllerDescription:
    """The feed-forward OCPs of one line and model under one configuration (pure data).

    ``problems``: the OCP of each stage k < N (dims, parameter layout, decisions with their
    bounds, quality terms).  ``nominal``: the line's operating point per stage (input vector
    in schema order, schema units), None when the model has none; ``y_nominal``: the model's
    predicted qualities along it.  ``weights``: per stage, the unit-free Q and R vectors.
    """

    schema: StageSchema
    mean_path: MeanPath
    config: ControllerConfig
    version: str
    targets: dict[str, QualityTarget]
    nominal: list[np.ndarray] | None
    y_nominal: list[np.ndarray] | None
    input_coupling: list[dict[str, dict[str, float]]] | None
    problems: dict[int, FeedforwardProblem]
    weights: dict[int, tuple[np.ndarray, np.ndarray]]
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def decided(self) -> dict[int, FeedforwardProblem]:
        """The stages' problems that have decision variables (the ones code is made for)."""
        return {k: pr for k, pr in self.problems.items() if pr.n_z > 0}

    def units(self, solver: str | None = None) -> list[str]:
        """The compiled units `solver` (default: the config's) needs; [] for uncompiled IPOPT
        or when no stage has anything to decide."""
        solver = solver or self.config.solver
        if not self.decided:
            return []
        if solver == "fast":
            return ["fast"]
        if solver == "ipopt_compiled":
            return [f"nlp_k{k}" for k in self.decided]
        return []

    def functions(self, unit: str) -> list[ca.Function]:
        """The CasADi functions that make up `unit`."""
        if unit == "fast":
            return fast_library_functions(self.decided, self.mean_path, self.config.hessian)
        if unit.startswith("nlp_k") and unit[5:].isdigit() and int(unit[5:]) in self.decided:
            return nlp_dependencies(self.problems[int(unit[5:])])
        raise ValueError(f"unknown unit {unit!r}; this controller has {self.units('fast')} "
                         f"and {self.units('ipopt_compiled')}")

    def manifest(self, sources: str | None = None) -> dict:
        """What the generated code is made from (plain data; hashed into the formulation key).
        ``sources``: the package sources' hash (default :func:`sources_sha256`)."""
        if sources is None and "manifest" in self._cache:
            return self._cache["manifest"]
        m = {
            "casadi": ca.__version__,
            "sources_sha256": sources or sources_sha256(),
            "weights_sha256": _weights_sha256(self.mean_path.to_arrays()),
            "schema_sha256": hashlib.sha256(self.schema.to_json().encode()).hexdigest(),
            "structure": {"problems": [pr.structure() for pr in self.decided.values()],
                          "hessian": self.config.hessian},
            "dims": {str(k): {"n_z": pr.n_z, "n_p": pr.n_p, "n_q": pr.n_q,
                              "latent_dim": pr.latent_dim}
                     for k, pr in self.decided.items()},
        }
        if sources is None:
            self._cache["manifest"] = m
        return m

    def key(self, sources: str | None = None) -> str:
        """The formulation key (hex, 20 chars): the generated code's directory name."""
        return _key(self.manifest(sources))


def describe(model: Any, config: ControllerConfig | None = None, *,
             schema: StageSchema | None = None,
             nominal_inputs: list[dict[str, float]] | None = None,
             input_coupling: list[dict[str, dict[str, float]]] | None = None
             ) -> ControllerDescription:
    """Step 1: the OCPs from a bundle (or a MeanPath with its ``schema``) and a config.

    Pure (nothing on disk).  Raises ValueError naming the problem when the model, schema,
    operating point, coupling or config do not fit together (see
    :class:`~koopline.service.controller.FeedforwardController` for the arguments).
    """
    if isinstance(model, MeanPath):
        if schema is None:
            raise ValueError("a MeanPath needs its StageSchema (schema=...)")
        mp = model
    elif hasattr(model, "mean_path") and hasattr(model, "schema"):
        mp, schema = model.mean_path, model.schema
        if nominal_inputs is None:
            nominal_inputs = getattr(model, "nominal_inputs", None)
        if input_coupling is None:
            input_coupling = getattr(model, "input_coupling", None) or None
    else:
        raise TypeError(f"expected a Bundle or a MeanPath, got {type(model).__name__}")
    cfg = config or ControllerConfig()
    _check_model_matches_schema(mp, schema)
    targets = _resolve_targets(schema, cfg)
    _check_config_names(schema, cfg)
    nominal = _nominal_vectors(schema, nominal_inputs)
    coupling = _check_coupling(schema, input_coupling)
    y_nominal = _nominal_predictions(mp, nominal)
    n = schema.n_stages
    problems: dict[int, FeedforwardProblem] = {}
    for k in range(1, n):
        horizon = n - k if cfg.horizon is None else min(cfg.horizon, n - k)
        problems[k] = FeedforwardProblem(mp, schema, k, horizon, targets, cfg.rate_limits, coupling)
    for pr in problems.values():
        for qt in pr.qualities:
            if qt.target.kind == "nominal" and y_nominal is None:
                raise ValueError(
                    f"quality {qt.name!r} (stage {qt.stage}) has a 'nominal' target, which needs "
                    "the line's nominal operating point (nominal_inputs)")
    weights = {k: _weight_vectors(schema, cfg, pr) for k, pr in problems.items()}
    return ControllerDescription(schema, mp, cfg, str(getattr(model, "version", "") or ""),
                                 targets, nominal, y_nominal, coupling, problems, weights)


# --------------------------------------------------------------------------------------
# 2. generate
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Artefacts:
    """One step's output directory: a file ``<unit><suffix>`` per unit and a manifest."""

    directory: Path
    key: str
    manifest: dict
    reused: dict[str, bool]  # unit -> True if found on disk, False if made now

    suffix = ""

    @property
    def units(self) -> list[str]:
        return sorted(self.reused)

    def path(self, unit: str) -> Path:
        return self.directory / f"{unit}{self.suffix}"

    @classmethod
    def open(cls, directory: str | Path):
        """The step's output written earlier (by any process) in `directory`."""
        directory = Path(directory)
        manifest = _read_manifest(directory)
        units = {p.name.removesuffix(cls.suffix): True for p in directory.glob(f"*{cls.suffix}")
                 if ".tmp" not in p.name}
        if not units:
            raise FileNotFoundError(f"{directory} holds no {cls.suffix} files")
        return cls(directory, directory.name.removeprefix("gen-"), manifest, units)


class GeneratedSource(_Artefacts):
    """Generated C on disk: ``directory/<unit>.c`` and ``directory/manifest.json``; ``key``:
    the formulation key."""

    suffix = ".c"


def generate(description: ControllerDescription, cache_dir: str | Path,
             units: list[str] | None = None, *, sources: str | None = None) -> GeneratedSource:
    """Step 2: C code of `units` (default: what the config's solver needs) under
    ``<cache_dir>/gen-<formulation key>/``; a unit already there is re-used, not regenerated.
    ``sources``: the package sources' hash (default :func:`sources_sha256`)."""
    units = description.units() if units is None else list(units)
    manifest = description.manifest(sources)
    key = _key(manifest)
    directory = Path(cache_dir) / f"gen-{key}"
    reused: dict[str, bool] = {}
    for unit in units:
        target = directory / f"{unit}.c"
        if target.is_file():
            reused[unit] = True
            continue
        fns = description.functions(unit)  # before anything is written: a bad unit raises
        t0 = time.perf_counter()
        directory.mkdir(parents=True, exist_ok=True)
        _write_manifest(directory, manifest)
        # CasADi names its symbols after the file: generate under the final name in a
        # private folder, then rename into place (deterministic text, atomic)
        tmp = directory / f".tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        tmp.mkdir()
        try:
            cg = ca.CodeGenerator(f"{unit}.c", {"with_header": False})
            for fn in fns:
                cg.add(fn)
            cg.generate(str(tmp) + os.sep)
            tune_source(tmp / f"{unit}.c")
            os.replace(tmp / f"{unit}.c", target)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        reused[unit] = False
        log.info("generated %s in %.1f s -> %s", unit, time.perf_counter() - t0, target)
    return GeneratedSource(directory, key, manifest, reused)


# --------------------------------------------------------------------------------------
# 3. compile
# --------------------------------------------------------------------------------------

class CompiledLibrary(_Artefacts):
    """Shared libraries on disk: ``directory/<unit>.so``, the C each was built from, and
    ``directory/manifest.json``; ``key``: the library key."""

    suffix = ".so"


def compile_library(source: GeneratedSource, compiler: str, flags: tuple[str, ...],
                    cache_dir: str | Path | None = None) -> CompiledLibrary:
    """Step 3: every unit of `source` compiled into ``<cache_dir>/<library key>/`` (default
    cache_dir: the one `source` lies in).  The key covers the generated C, so a library is
    only ever re-used for exactly the code it was compiled from.  Raises
    :class:`CompilerUnavailable` when the compiler is missing or fails."""
    cc_id = compiler_version(compiler)
    texts = {u: source.path(u).read_bytes() for u in source.units}
    manifest = {**source.manifest, "generated": source.key,
                "c_sha256": {u: hashlib.sha256(t).hexdigest() for u, t in texts.items()},
                "compiler": cc_id, "cflags": list(flags)}
    key = _key(manifest)
    directory = Path(cache_dir if cache_dir is not None else source.directory.parent) / key
    reused: dict[str, bool] = {}
    for unit, text in texts.items():
        so = directory / f"{unit}.so"
        if so.is_file():
            reused[unit] = True
            continue
        directory.mkdir(parents=True, exist_ok=True)
        _write_manifest(directory, manifest)
        _compile_unit(directory, unit, text, compiler, flags)
        reused[unit] = False
    return CompiledLibrary(directory, key, manifest, reused)


def _compile_unit(directory: Path, unit: str, text: bytes, compiler: str,
                  flags: tuple[str, ...]) -> None:
    tag = f".tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    src_tmp, so_tmp = directory / f"{unit}{tag}.c", directory / f"{unit}{tag}.so"
    src_tmp.write_bytes(text)  # the very bytes the key was computed from
    cmd = [shutil.which(compiler) or compiler, *flags, str(src_tmp), "-o", str(so_tmp), "-lm"]
    t0 = time.perf_counter()
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.SubprocessError) as e:
        src_tmp.unlink(missing_ok=True)
        raise CompilerUnavailable(f"compiling {unit}: {e}") from None
    if r.returncode != 0:
        src_tmp.unlink(missing_ok=True)
        so_tmp.unlink(missing_ok=True)
        raise CompilerUnavailable(f"compiling {unit} failed: {r.stderr.strip()[-2000:]}")
    os.replace(src_tmp, directory / f"{unit}.c")
    os.replace(so_tmp, directory / f"{unit}.so")
    log.info("compiled %s in %.1f s -> %s", unit, time.perf_counter() - t0, directory / f"{unit}.so")


# --------------------------------------------------------------------------------------
# 4. load
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Evaluators:
    """What a controller solves with (prototypes: every thread works on its own clones).

    ``fast``: per stage k < N, the fast path's evaluator (compiled where ``compiled`` says,
    else uncompiled CasADi; deviations only for stages without decisions); ``mean``: the
    compiled mean path, None without the fast library; ``nlp``: per stage, IPOPT's compiled
    problem library."""

    fast: dict[int, FastEvaluator]
    mean: MeanPathEvaluator | None
    nlp: dict[int, Path]

    @property
    def compiled(self) -> set[int]:
        return {k for k, ev in self.fast.items() if ev.compiled}


def load(description: ControllerDescription, library: CompiledLibrary | None = None, *,
         native_newton: Path | None = None) -> Evaluators:
    """Step 4: evaluators over `library`'s units (None: all uncompiled), with the native
    Newton loop (``newton.so``) where given and the problem fits it."""
    d = description
    fast: dict[int, FastEvaluator] = {}
    mean = None
    nlp: dict[int, Path] = {}
    if library is not None and "fast" in library.reused:
        so = library.path("fast")
        fast = {k: FastEvaluator(pr, f"ff_k{k}", library=so) for k, pr in d.decided.items()}
        mean = MeanPathEvaluator(so, d.mean_path)
        native = load_native_newton(native_newton) if native_newton is not None else None
        for ev in fast.values():
            if native is not None and ev.native_capable():
                ev.native = native
    if library is not None:
        nlp = {int(u[5:]): library.path(u) for u in library.reused if u.startswith("nlp_k")}
    # uncompiled evaluators where none was compiled: the fast path without a compiler and
    # deviations for IPOPT (a call may ask for either solver); stages with nothing
    # controllable downstream need only the deviations
    for k, pr in d.problems.items():
        if k not in fast:
            fast[k] = FastEvaluator(pr, f"ff_k{k}", library=None,
                                    hessian=d.config.hessian if pr.n_z > 0 else None)
    return Evaluators(fast, mean, nlp)


# --------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------

def _write_manifest(directory: Path, manifest: dict) -> None:
    path = directory / "manifest.json"
    if path.is_file():
        return
    tmp = directory / f"manifest.json.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def _read_manifest(directory: Path) -> dict:
    path = directory / "manifest.json"
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise FileNotFoundError(f"{path}: no readable manifest ({e})") from None


# --------------------------------------------------------------------------------------
# describe's checks
# --------------------------------------------------------------------------------------

def _check_model_matches_schema(mp: MeanPath, schema: StageSchema) -> None:
    if mp.n_stages != schema.n_stages:
        raise ValueError(f"model has {mp.n_stages} stages, schema {schema.n_stages}")
    for k, (w, st) in enumerate(zip(mp.stages, schema.stages, strict=True), start=1):
        if w.n_inputs != len(st.inputs) or w.n_qualities != len(st.qualities):
            raise ValueError(
                f"stage {k}: model has {w.n_inputs} inputs/{w.n_qualities} qualities, schema "
                f"{len(st.inputs)}/{len(st.qualities)}")


def _resolve_targets(schema: StageSchema, cfg: ControllerConfig) -> dict[str, QualityTarget]:
    names = schema.quality_names
    bad = [n for n in cfg.targets if n not in names]
    if bad:
        raise ValueError(f"controller config targets: unknown qualities {bad}; known {names}")
    out = {}
    for k, st in enumerate(schema.stages, start=1):
        for q in st.qualities:
            t = cfg.targets.get(q.name, q.target)
            if t.kind == "track":
                if t.quality not in names or schema.stage_of(t.quality) >= k:
                    raise ValueError(
                        f"controller config targets: {q.name} (stage {k}) cannot track {t.quality!r}: "
                        "it must be a quality of an earlier stage")
            out[q.name] = t
    return out


def _check_config_names(schema: StageSchema, cfg: ControllerConfig) -> None:
    quals = set(schema.quality_names)
    ctrl = {i.name for st in schema.stages for i in st.controllable}
    for what, names, known in (("q_weights", cfg.q_weights, quals), ("r_weights", cfg.r_weights, ctrl),
                               ("rate_limits", cfg.rate_limits, ctrl)):
        bad = sorted(set(names) - known)
        if bad:
            raise ValueError(f"controller config {what}: unknown names {bad}; known {sorted(known)}")
        neg = [n for n, v in names.items() if not (math.isfinite(v) and v >= 0)]
        if neg or (what == "rate_limits" and any(v <= 0 for v in names.values())):
            raise ValueError(f"controller config {what}: values must be finite and positive: {names}")


def _check_coupling(schema: StageSchema, coupling) -> list[dict[str, dict[str, float]]] | None:
    if not coupling:
        return None
    if len(coupling) != schema.n_stages:
        raise ValueError(f"input_coupling: {len(coupling)} stages, the schema has {schema.n_stages}")
    for k, (st, c) in enumerate(zip(schema.stages, coupling, strict=True), start=1):
        ctrl = {i.name for i in st.controllable}
        for dep, gains in c.items():
            if dep not in st.input_names or dep in ctrl or not set(gains) <= ctrl:
                raise ValueError(f"input_coupling stage {k}: {dep!r} <- {sorted(gains)} is not "
                                 "a measured input following controllable inputs of that stage")
            if not all(math.isfinite(float(v)) for v in gains.values()):
                raise ValueError(f"input_coupling stage {k}: gains of {dep!r} must be finite")
    return [{d: {c: float(v) for c, v in g.items()} for d, g in st.items()} for st in coupling]


def _nominal_vectors(schema: StageSchema, nominal_inputs) -> list[np.ndarray] | None:
    if nominal_inputs is None:
        return None
    if len(nominal_inputs) != schema.n_stages:
        raise ValueError(f"nominal_inputs: {len(nominal_inputs)} stages, the schema has {schema.n_stages}")
    out = []
    for k, vals in enumerate(nominal_inputs, start=1):
        try:
            out.append(schema.input_vector(k, dict(vals)))
        except SchemaError as e:
            raise ValueError(f"nominal operating point: {e}") from None
    return out


def _nominal_predictions(mp: MeanPath, nominal: list[np.ndarray] | None) -> list[np.ndarray] | None:
    if nominal is None:
        return None
    ys, h = [], None
    for k in range(mp.n_stages):
        h = mp.propagate_np(k, h, nominal[k])
        ys.append(mp.predict_np(k, h))
    return ys


def _weight_vectors(schema: StageSchema, cfg: ControllerConfig, pr: FeedforwardProblem
                    ) -> tuple[np.ndarray, np.ndarray]:
    qual = {q.name: q for st in schema.stages for q in st.qualities}
    q = np.array([cfg.q_weights.get(t.name, qual[t.name].weight) for t in pr.qualities], float)
    r = np.array([cfg.r_weights.get(d.name, cfg.r_default) for d in pr.decisions], float)
    return q, r
