"""FeedforwardController: the paper's feed-forward OCP for every stage of one bundle.

Thread safety: one controller may be shared by any number of threads.  Building (code
generation, compilation, loading) happens once under a lock; every thread then gets its own
solver instances and work buffers (``threading.local``) over the shared, immutable artefacts
(compiled libraries are reentrant; CasADi function and IPOPT objects are never shared across
threads).  Separate processes each load the cached libraries; builds are atomic renames, so
processes sharing one cache directory never see a half-written library.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from koopline.model_store.mean_path import MeanPath
from koopline.model_store.schema import QualityTarget, SchemaError, StageSchema

from .build import (
    CompilerUnavailable,
    compiler_flags,
    compiler_version,
    ensure_library,
    ensure_source_library,
    formulation_key,
)
from .config import ControllerConfig
from .problem import FeedforwardProblem
from .solvers import (
    FastEvaluator,
    IpoptSolver,
    MeanPathEvaluator,
    SolveOutcome,
    fast_library_functions,
    fast_solve,
    load_native_newton,
    nlp_dependencies,
)

__all__ = ["BuildInfo", "FeedforwardController", "FeedforwardResult"]

log = logging.getLogger(__name__)

Status = Literal["optimal", "deadline", "failed", "infeasible"]
StageValues = dict[int, dict[str, float]]


@dataclass(frozen=True)
class FeedforwardResult:
    """The answer for one product at stage ``stage`` (1-based).

    ``delta``/``setpoint``: per downstream stage of the horizon, per controllable input, in
    the schema's units (setpoint = nominal + delta).  ``predicted_without``/``predicted_with``:
    per downstream stage and quality, the predicted deviation from its target (quality's
    unit) with ΔX = 0 and with the returned ΔX; non-finite predictions (a broken model) are
    left out, so no value is ever NaN.  ``fallback`` means ΔX = 0 was returned because the
    solve failed, ran out of time or was infeasible (then setpoint = nominal: no change).
    Otherwise every setpoint lies inside its absolute bounds and every |delta| within
    max_delta (and the rate limit around ``previous``).  ``objective`` is unit-free (None if
    not finite).  ``solve_s`` is the wall time of the whole call, s.
    """

    stage: int
    status: Status
    fallback: bool
    deadline_met: bool
    iterations: int
    solve_s: float
    objective: float | None
    delta: StageValues = field(default_factory=dict)
    setpoint: StageValues = field(default_factory=dict)
    predicted_without: StageValues = field(default_factory=dict)
    predicted_with: StageValues = field(default_factory=dict)
    solver: str = ""
    message: str = ""


@dataclass(frozen=True)
class BuildInfo:
    """Where the compiled artefacts are and how they were obtained."""

    key: str | None  # content hash of the formulation (None: nothing compiled)
    directory: Path | None
    compiled: bool  # False: uncompiled CasADi fallback (no compiler, or compile=False)
    reused: dict[str, bool]  # unit name -> True if loaded from cache, False if built now
    build_s: float


class FeedforwardController:
    """Solve the feed-forward OCP for products of one line and one model.

    ``model`` is a bundle (anything with ``.mean_path``, ``.schema`` and ``.nominal_inputs``,
    e.g. :class:`model_store.bundle.Bundle`) or a :class:`MeanPath`, in which case ``schema``
    (and, for ``nominal`` targets or default downstream settings, ``nominal_inputs``: one dict
    name -> value per stage, the line's operating point) must be given.  ``input_coupling``
    (a bundle's, by default): per stage, dependent input -> {controllable input: steady-state
    gain}; a command then moves those measured inputs too in the model's prediction.
    """

    def __init__(self, model: Any, config: ControllerConfig | None = None, *,
                 schema: StageSchema | None = None,
                 nominal_inputs: list[dict[str, float]] | None = None,
                 input_coupling: list[dict[str, dict[str, float]]] | None = None) -> None:
        if isinstance(model, MeanPath):
            if schema is None:
                raise ValueError("a MeanPath needs its StageSchema (schema=...)")
            mean_path = model
        elif hasattr(model, "mean_path") and hasattr(model, "schema"):
            mean_path, schema = model.mean_path, model.schema
            if nominal_inputs is None:
                nominal_inputs = getattr(model, "nominal_inputs", None)
            if input_coupling is None:
                input_coupling = getattr(model, "input_coupling", None) or None
        else:
            raise TypeError(f"expected a Bundle or a MeanPath, got {type(model).__name__}")
        self.config = config or ControllerConfig()
        self.schema, self.mean_path = schema, mean_path
        self.version = str(getattr(model, "version", "") or "")
        _check_model_matches_schema(mean_path, schema)
        self._targets = _resolve_targets(schema, self.config)
        _check_config_names(schema, self.config)
        self._nominal = _nominal_vectors(schema, nominal_inputs)
        self.input_coupling = _check_coupling(schema, input_coupling)
        self._y_nominal = self._nominal_predictions()
        n = schema.n_stages
        self.problems: dict[int, FeedforwardProblem] = {}
        for k in range(1, n):
            horizon = n - k if self.config.horizon is None else min(self.config.horizon, n - k)
            self.problems[k] = FeedforwardProblem(mean_path, schema, k, horizon, self._targets,
                                                  self.config.rate_limits, self.input_coupling)
        for pr in self.problems.values():
            for qt in pr.qualities:
                if qt.target.kind == "nominal" and self._y_nominal is None:
                    raise ValueError(
                        f"quality {qt.name!r} (stage {qt.stage}) has a 'nominal' target, which needs "
                        "the line's nominal operating point (nominal_inputs)")
        self._weights = {k: self._weight_vectors(pr) for k, pr in self.problems.items()}
        self._lock = threading.Lock()
        self._local = threading.local()
        self._protos: dict[int, FastEvaluator] = {}
        self._mean: MeanPathEvaluator | None = None
        self._nlp_libs: dict[int, Path | None] = {}
        self.build_info: BuildInfo | None = None

    # --- model evaluation (numpy reference path) -------------------------------------------
    @property
    def n_stages(self) -> int:
        return self.schema.n_stages

    def propagate(self, k: int, h_prev: np.ndarray | None, x: dict[str, float]) -> np.ndarray:
        """Latent mean after stage k (1-based) from the upstream one and stage k's measured
        inputs (physical units; exactly the stage's inputs, each in its physical range)."""
        self.schema.check_inputs(k, x)
        xv = np.array([float(x[n]) for n in self.schema.stage(k).input_names])
        if k == 1:
            if h_prev is not None:
                raise ValueError("stage 1 starts the chain: h_prev must be None")
            return self.mean_path.propagate_np(0, None, xv)
        want = self.mean_path.stages[k - 2].latent_dim
        h_prev = _finite_vector(h_prev, want, f"latent state before stage {k}")
        return self.mean_path.propagate_np(k - 1, h_prev, xv)

    def evaluate_stage(self, k: int, h_prev: np.ndarray | None, x: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
        """(h_k, y_k): latent mean and predicted qualities after stage k, for inputs the
        caller has checked (`x`: stage k's inputs in schema order, each in range; `h_prev`:
        this model's latent after stage k−1, None for stage 1).  Nothing is checked here:
        use :meth:`propagate` / :meth:`predict` for anything else.  Compiled with the fast
        path's library where it was built, else numpy (same values to rounding)."""
        mean = self._thread_state()["mean"] if self.build_info is not None else None
        if mean is not None:
            return mean(k, h_prev, x)
        h = self.mean_path.propagate_np(k - 1, h_prev, x)
        return h, self.mean_path.predict_np(k - 1, h)

    def predict(self, k: int, h: np.ndarray) -> dict[str, float]:
        """Predicted qualities of stage k (physical units) from its latent mean."""
        self.schema.stage(k)
        h = _finite_vector(h, self.mean_path.stages[k - 1].latent_dim, f"latent state of stage {k}")
        y = self.mean_path.predict_np(k - 1, h)
        return dict(zip(self.schema.stage(k).quality_names, map(float, y), strict=True))

    # --- build -------------------------------------------------------------------------------
    def warm(self) -> BuildInfo:
        """Build or load everything the configured solver needs, then solve once per stage
        (a product on the nominal path), so the first request pays no set-up cost."""
        info = self.build()
        if self._nominal is not None:
            h, tracked = None, {}
            for k in range(1, self.n_stages):
                h = self.mean_path.propagate_np(k - 1, h, self._nominal[k - 1])
                tracked.update(self.predict(k, h))
                self.solve(k, h, tracked=tracked, deadline_s=math.inf)
        return info

    def build(self) -> BuildInfo:
        """Build or load (once) the compiled artefacts the configured solver needs."""
        if self.build_info is not None:
            return self.build_info
        with self._lock:
            if self.build_info is None:
                self.build_info = self._build()
        return self.build_info

    def _build(self) -> BuildInfo:
        t0 = time.perf_counter()
        cfg = self.config
        solver = cfg.solver
        problems = {k: pr for k, pr in self.problems.items() if pr.n_z > 0}
        key = directory = None
        reused: dict[str, bool] = {}
        compiled = False
        want_compile = cfg.compile and solver in ("fast", "ipopt_compiled")
        if want_compile and problems:
            cc = cfg.resolved_compiler()
            try:
                cc_id = compiler_version(cc)
                flags = compiler_flags(cc, cfg.isa)
                structure = {"problems": [pr.structure() for pr in problems.values()],
                             "hessian": cfg.hessian}
                key, manifest = formulation_key(self.mean_path.to_arrays(), self.schema.to_json(),
                                                structure, cc_id, flags)
                directory = cfg.resolved_cache_dir() / key
                if solver == "fast":
                    so, reused["fast"] = ensure_library(
                        directory, "fast",
                        lambda: fast_library_functions(problems, self.mean_path, cfg.hessian),
                        cc, manifest)
                    self._protos = {k: FastEvaluator(pr, f"ff_k{k}", library=so)
                                    for k, pr in problems.items()}
                    self._mean = MeanPathEvaluator(so, self.mean_path)
                    try:
                        native = load_native_newton(ensure_source_library(
                            cfg.resolved_cache_dir(), Path(__file__).with_name("newton.c"), cc,
                            flags))
                    except (CompilerUnavailable, OSError) as e:
                        log.warning("native Newton loop unavailable (%s): the compiled functions are "
                                    "driven from Python (slower, same results)", e)
                        native = None
                    for ev in self._protos.values():
                        if native is not None and ev.native_capable():
                            ev.native = native
                else:
                    for k, pr in problems.items():
                        so, reused[f"nlp_k{k}"] = ensure_library(
                            directory, f"nlp_k{k}", lambda pr=pr: nlp_dependencies(pr), cc, manifest)
                        self._nlp_libs[k] = so
                compiled = True
            except CompilerUnavailable as e:
                log.warning("solver compilation unavailable (%s): using uncompiled CasADi functions "
                            "(slower, same results)", e)
                self._nlp_libs.clear()
                self._protos.clear()
                self._mean = None
        # uncompiled evaluators where none was compiled: the fast path without a compiler and
        # deviations for IPOPT (a call may ask for either solver); stages with nothing
        # controllable downstream need only the deviations
        for k, pr in self.problems.items():
            if k not in self._protos:
                self._protos[k] = FastEvaluator(pr, f"ff_k{k}", library=None,
                                                hessian=cfg.hessian if pr.n_z > 0 else None)
        info = BuildInfo(key, directory, compiled, reused, time.perf_counter() - t0)
        log.info("controller built: solver=%s compiled=%s key=%s reused=%s in %.2f s",
                 solver, compiled, key, reused, info.build_s)
        return info

    def _thread_state(self) -> dict:
        st = getattr(self._local, "state", None)
        if st is None:
            st = {"fast": {k: ev.clone() for k, ev in self._protos.items()}, "ipopt": {},
                  "mean": self._mean.clone() if self._mean is not None else None}
            self._local.state = st
        return st

    def _ipopt(self, k: int, mode: str, deadline_s: float) -> IpoptSolver:
        """This thread's IPOPT for stage k; IPOPT's wall-time limit is fixed per instance, so
        one instance per distinct deadline (in practice: the config's, and unlimited)."""
        st = self._thread_state()["ipopt"]
        key = (k, mode, deadline_s)
        if key not in st:
            lib = self._nlp_libs.get(k) if mode == "compiled" else None
            if mode == "compiled" and lib is None:
                mode = "sx"  # compiler unavailable: same problem, uncompiled SX
            if len(st) > 16:
                st.clear()
            st[key] = IpoptSolver(self.problems[k], mode, library=lib,
                                  max_iter=max(self.config.max_iterations, 100),
                                  max_wall_time=deadline_s)
        return st[key]

    # --- solve -------------------------------------------------------------------------------
    def solve(self, k: int, h_k: np.ndarray, *, nominal: StageValues | None = None,
              tracked: dict[str, float] | None = None, previous: StageValues | None = None,
              deadline_s: float | None = None, solver: str | None = None,
              box: dict[int, dict[str, tuple[float, float]]] | None = None,
              corrections: dict[str, float] | None = None) -> FeedforwardResult:
        """Plan ΔX for the downstream stages of a product that has passed stage k (1-based).

        ``h_k``: its latent mean after stage k.  ``nominal``: planned settings of downstream
        stages (stage -> input -> value, physical units; missing ones from the line's
        operating point).  ``tracked``: known values of tracked qualities at stages ≤ k
        (e.g. {"l1": ...}, physical units; a stage-k one is predicted from h_k if absent).
        ``previous``: the last commanded ΔX per stage (for rate limits).  ``deadline_s``:
        wall-time budget (default: the config's).  ``solver`` overrides the config's
        (``fast`` | ``ipopt`` | ``ipopt_compiled``).  ``box``: absolute set-point limits per
        stage and controllable input (the line's envelope), intersected with the schema's;
        ``corrections``: per downstream quality, a bias added to the model's prediction
        (measured-quality feedback: the target shifts by −bias).
        Bad arguments raise ValueError naming the field; solver trouble never raises.
        """
        t0 = time.perf_counter()
        deadline = self.config.deadline_s if deadline_s is None else float(deadline_s)
        if not deadline > 0:
            raise ValueError(f"deadline_s must be > 0, got {deadline_s}")
        self.schema.stage(k)
        solver = solver or self.config.solver
        if solver not in ("fast", "ipopt", "ipopt_compiled"):
            raise ValueError(f"unknown solver {solver!r}; use fast, ipopt or ipopt_compiled")
        if k == self.n_stages or self.problems[k].n_z == 0:
            h_k = _finite_vector(h_k, self.mean_path.stages[k - 1].latent_dim, f"latent state of stage {k}")
            res = self._no_decisions(k, h_k, nominal, tracked, t0, deadline, solver, corrections)
            return res
        pr = self.problems[k]
        h_k = _finite_vector(h_k, pr.latent_dim, f"latent state of stage {k}")
        nom = self._nominal_for(pr, nominal)
        p = self._parameters(pr, h_k, nom, tracked, corrections)
        lo_d, hi_d = pr.delta_bounds(nom, previous)
        for i, d in enumerate(pr.decisions):
            lim = (box or {}).get(d.stage, {}).get(d.name)
            if lim is not None:
                x0 = nom[d.stage][d.index]
                lo_d[i], hi_d[i] = max(lo_d[i], lim[0] - x0), min(hi_d[i], lim[1] - x0)
        s = pr.scales
        self.build()
        ev = self._thread_state()["fast"][k]
        zero = np.zeros(pr.n_z)
        t_end = t0 + deadline
        if (lo_d > hi_d).any():
            bad = [d.name for d, a, b in zip(pr.decisions, lo_d, hi_d, strict=True) if a > b]
            out = SolveOutcome(zero, math.nan, 0, "infeasible",
                               f"no admissible adjustment for {bad} (bounds, max_delta and rate limits do not intersect)")
        else:
            lo, hi = lo_d / s, hi_d / s
            try:
                if solver == "fast":
                    out = fast_solve(ev, p, lo, hi, tol=self.config.tolerance,
                                     max_iter=self.config.max_iterations,
                                     starts=self.config.fast_starts, t_end=t_end)
                else:
                    mode = "compiled" if solver == "ipopt_compiled" else "mx"
                    out = self._ipopt(k, mode, deadline).solve(np.clip(zero, lo, hi), p, lo, hi)
                    if time.perf_counter() > t_end and out.status == "optimal":
                        out = SolveOutcome(out.z, out.f, out.iterations, "deadline", "finished after the deadline")
            except Exception as e:  # a solver must never take the service down (numpy's
                # LinAlgError is a ValueError: argument errors are raised above, not here)
                log.exception("feed-forward solve failed at stage %d", k)
                out = SolveOutcome(zero, math.nan, 0, "failed", f"{type(e).__name__}: {e}")
        ok = out.status == "optimal" and np.isfinite(out.z).all() and math.isfinite(out.f)
        if out.status == "optimal" and not ok:
            out = SolveOutcome(zero, math.nan, out.iterations, "failed", "solution not finite")
        if ok:
            delta = np.clip(out.z * s, lo_d, hi_d)
            z = delta / s
            f = out.f
        else:
            delta, z = zero, zero
            f = _safe(lambda: ev.f(zero, p))
        d0 = _safe_vec(lambda: ev.dev(zero, p), pr.n_q)
        d1 = d0 if not ok else _safe_vec(lambda: ev.dev(z, p), pr.n_q)
        commands: StageValues = {ls: {} for ls in pr.stages if any(d.stage == ls for d in pr.decisions)}
        setpoints: StageValues = {ls: {} for ls in commands}
        for i, dec in enumerate(pr.decisions):
            x0 = nom[dec.stage][dec.index]
            commands[dec.stage][dec.name] = float(delta[i])
            sp = x0 + float(delta[i])
            if ok:  # never outside the absolute bounds, even by rounding
                sp = min(max(sp, dec.bounds[0]), dec.bounds[1])
            setpoints[dec.stage][dec.name] = float(sp)
        elapsed = time.perf_counter() - t0
        return FeedforwardResult(
            stage=k, status=out.status,
            fallback=not ok, deadline_met=elapsed <= deadline, iterations=int(out.iterations),
            solve_s=elapsed, objective=f if f is not None and math.isfinite(f) else None,
            delta=commands, setpoint=setpoints,
            predicted_without=_by_stage(pr, d0), predicted_with=_by_stage(pr, d1),
            solver=solver, message=out.message)

    def _no_decisions(self, k, h_k, nominal, tracked, t0, deadline, solver,
                      corrections=None) -> FeedforwardResult:
        """Stage N (or nothing controllable downstream): no commands; deviations if any."""
        pred: StageValues = {}
        if k < self.n_stages:
            pr = self.problems[k]
            nom = self._nominal_for(pr, nominal)
            p = self._parameters(pr, h_k, nom, tracked, corrections)
            self.build()
            ev = self._thread_state()["fast"][k]
            pred = _by_stage(pr, _safe_vec(lambda: ev.dev(np.zeros(0), p), pr.n_q))
        elapsed = time.perf_counter() - t0
        return FeedforwardResult(k, "optimal", False, elapsed <= deadline, 0, elapsed, 0.0,
                                 {}, {}, pred, pred, solver, "no decision variables downstream")

    # --- request -> NLP parameters -------------------------------------------------------------
    def _nominal_for(self, pr: FeedforwardProblem, nominal: StageValues | None) -> dict[int, np.ndarray]:
        nominal = nominal or {}
        for ls in nominal:
            if not isinstance(ls, int) or not pr.k < ls <= self.n_stages:
                raise ValueError(f"nominal: stage {ls!r} is not downstream of stage {pr.k}")
        out = {}
        for ls in pr.stages:
            names = self.schema.stage(ls).input_names
            given = nominal.get(ls, {})
            unknown = [n for n in given if n not in names]
            if unknown:
                raise ValueError(f"nominal stage {ls}: unknown inputs {unknown}; expected {names}")
            vec = np.empty(len(names))
            for i, n in enumerate(names):
                if n in given:
                    v = given[n]
                    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                        raise ValueError(f"nominal stage {ls}: {n} = {v!r} is not a finite number")
                    vec[i] = float(v)
                elif self._nominal is not None:
                    vec[i] = self._nominal[ls - 1][i]
                else:
                    raise ValueError(f"nominal stage {ls}: {n} missing and the model has no nominal operating point")
            out[ls] = vec
        return out

    def _parameters(self, pr: FeedforwardProblem, h_k: np.ndarray, nom: dict[int, np.ndarray],
                    tracked: dict[str, float] | None,
                    corrections: dict[str, float] | None = None) -> np.ndarray:
        tracked = tracked or {}
        for n, v in tracked.items():
            if n not in self._targets:
                raise ValueError(f"tracked: unknown quality {n!r}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"tracked: {n} = {v!r} is not a finite number")
        tau = np.zeros(pr.n_q)
        pred_k: dict[str, float] | None = None
        for j, qt in enumerate(pr.qualities):
            if qt.target.kind == "nominal":
                tau[j] = self._y_nominal[qt.stage - 1][qt.index]
            elif not qt.target_is_expression:
                name = qt.target.quality
                if name in tracked:
                    tau[j] = float(tracked[name])
                elif qt.tracked_stage == pr.k:
                    pred_k = pred_k or self.predict(pr.k, h_k)
                    tau[j] = pred_k[name]
                else:
                    raise ValueError(
                        f"tracked: the value of {name!r} (stage {qt.tracked_stage}) is needed as the "
                        f"target of {qt.name!r}")
        for j, qt in enumerate(pr.qualities):  # prediction + bias = target
            tau[j] -= (corrections or {}).get(qt.name, 0.0)
        q, r = self._weights[pr.k]
        return pr.pack(h_k, [nom[ls] for ls in pr.stages], tau, q, r)

    def _weight_vectors(self, pr: FeedforwardProblem) -> tuple[np.ndarray, np.ndarray]:
        cfg = self.config
        qual = {q.name: q for st in self.schema.stages for q in st.qualities}
        q = np.array([cfg.q_weights.get(t.name, qual[t.name].weight) for t in pr.qualities], float)
        r = np.array([cfg.r_weights.get(d.name, cfg.r_default) for d in pr.decisions], float)
        return q, r

    def _nominal_predictions(self) -> list[np.ndarray] | None:
        if self._nominal is None:
            return None
        ys, h = [], None
        for k in range(self.n_stages):
            h = self.mean_path.propagate_np(k, h, self._nominal[k])
            ys.append(self.mean_path.predict_np(k, h))
        return ys


# --- helpers ------------------------------------------------------------------------------------
def _by_stage(pr: FeedforwardProblem, d: np.ndarray) -> StageValues:
    out: StageValues = {}
    for qt, v in zip(pr.qualities, d, strict=True):
        if math.isfinite(v):
            out.setdefault(qt.stage, {})[qt.name] = float(v)
    return out


def _safe(fn) -> float | None:
    try:
        v = float(fn())
    except Exception:
        return None
    return v if math.isfinite(v) else None


def _safe_vec(fn, n: int) -> np.ndarray:
    try:
        return np.asarray(fn(), float).reshape(n)
    except Exception:
        return np.full(n, np.nan)


def _finite_vector(h, n: int, what: str) -> np.ndarray:
    if h is None:
        raise ValueError(f"{what} is missing")
    a = np.asarray(h, dtype=float)
    if a.shape != (n,):
        raise ValueError(f"{what} has shape {a.shape}, expected ({n},)")
    if not np.isfinite(a).all():
        raise ValueError(f"{what} contains NaN or inf")
    return a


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
            schema.check_inputs(k, dict(vals))
        except SchemaError as e:
            raise ValueError(f"nominal operating point: {e}") from None
        out.append(np.array([float(vals[n]) for n in schema.stage(k).input_names]))
    return out
