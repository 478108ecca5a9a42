"""FeedforwardController: the paper's feed-forward OCP for every stage of one bundle.

Thread safety: one controller may be shared by any number of threads.  Building (code
generation, compilation, loading) happens once under a lock; every thread then gets its own
solver instances and work buffers (``threading.local``) over the shared, immutable artefacts
(compiled libraries are reentrant; CasADi function and IPOPT objects are never shared across
threads).  Separate processes each load the cached libraries; builds are atomic renames, so
processes sharing one cache directory never see a half-written library.
"""

from __future__ import annotations

import functools
import logging
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from koopline.model_store.schema import StageSchema, ValueRejected

from .build import CompilerUnavailable, compiler_flags, compiler_version, ensure_source_library
from .config import ControllerConfig
from .pipeline import compile_library, describe, generate, load
from .problem import FeedforwardProblem
from .solvers import IpoptSolver, SolveOutcome, fast_solve

__all__ = ["BuildInfo", "FeedforwardController", "FeedforwardResult", "QualityCorrection"]

log = logging.getLogger(__name__)

Status = Literal["optimal", "deadline", "failed", "infeasible"]
StageValues = dict[int, dict[str, float]]


_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)


@dataclass(frozen=True)
class QualityCorrection:
    """Measured-quality feedback on one downstream quality: the plant's quality is taken as
    ``prediction + bias + gain·(prediction − reference)`` (``reference``: the model's
    prediction of it with the commanded inputs at the line's operating point; quality units,
    gain dimensionless, > −1)."""

    bias: float
    gain: float = 0.0
    reference: float = 0.0


@dataclass(frozen=True, eq=False)
class FeedforwardResult:
    """The answer for one product at stage ``stage`` (1-based).

    As vectors over ``problem`` (None at the last stage): ``delta_vector``/``setpoint_vector``
    per decision (``problem.decisions`` order, the inputs' units; setpoint = nominal + delta),
    ``deviation_without``/``deviation_with`` per quality term (``problem.qualities`` order,
    the qualities' units: predicted deviation from the target with ΔX = 0 and with the
    returned ΔX; NaN where the model's prediction is not finite).  The same by name:
    ``delta``/``setpoint`` (downstream stage -> controllable input -> value) and
    ``predicted_without``/``predicted_with`` (stage -> quality -> deviation; non-finite
    predictions left out, so no value is ever NaN).

    ``fallback`` means ΔX = 0 was returned because the solve failed, ran out of time or was
    infeasible (then setpoint = nominal: no change).  Otherwise every setpoint lies inside
    its absolute bounds and every |delta| within max_delta (and the rate limit around
    ``previous``).  ``objective`` is unit-free (None if not finite).  ``solve_s`` is the
    wall time of the whole call, s (less the one-time build when the controller was cold).
    """

    stage: int
    status: Status
    fallback: bool
    deadline_met: bool
    iterations: int
    solve_s: float
    objective: float | None
    problem: FeedforwardProblem | None = None
    delta_vector: np.ndarray = field(default_factory=lambda: _EMPTY)
    setpoint_vector: np.ndarray = field(default_factory=lambda: _EMPTY)
    deviation_without: np.ndarray = field(default_factory=lambda: _EMPTY)
    deviation_with: np.ndarray = field(default_factory=lambda: _EMPTY)
    solver: str = ""
    message: str = ""

    @functools.cached_property
    def delta(self) -> StageValues:
        return self._by_decision(self.delta_vector)

    @functools.cached_property
    def setpoint(self) -> StageValues:
        return self._by_decision(self.setpoint_vector)

    @functools.cached_property
    def predicted_without(self) -> StageValues:
        return self._by_quality(self.deviation_without)

    @functools.cached_property
    def predicted_with(self) -> StageValues:
        return self._by_quality(self.deviation_with)

    def _by_decision(self, v: np.ndarray) -> StageValues:
        out: StageValues = {}
        for dec, x in zip(self.problem.decisions if self.problem else (), v.tolist(), strict=True):
            out.setdefault(dec.stage, {})[dec.name] = x
        return out

    def _by_quality(self, d: np.ndarray) -> StageValues:
        out: StageValues = {}
        for qt, v in zip(self.problem.qualities if self.problem else (), d.tolist(), strict=True):
            if math.isfinite(v):
                out.setdefault(qt.stage, {})[qt.name] = v
        return out


@dataclass(frozen=True)
class BuildInfo:
    """Where the compiled artefacts are and how they were obtained."""

    key: str | None  # the library key (None: nothing compiled)
    directory: Path | None  # the compiled libraries' directory
    compiled: bool  # False: uncompiled CasADi fallback (no compiler, or compile=False)
    reused: dict[str, bool]  # unit name -> True if loaded from cache, False if built now
    build_s: float
    generated: Path | None = None  # the generated C's directory


class FeedforwardController:
    """Solve the feed-forward OCP for products of one line and one model.

    ``model`` is a bundle (anything with ``.mean_path``, ``.schema`` and ``.nominal_inputs``,
    e.g. :class:`model_store.bundle.Bundle`) or a :class:`MeanPath`, in which case ``schema``
    (and, for ``nominal`` targets or default downstream settings, ``nominal_inputs``: one dict
    name -> value per stage, the line's operating point) must be given.  ``input_coupling``
    (a bundle's, by default): per stage, dependent input -> {controllable input: steady-state
    gain}; a command then moves those measured inputs too in the model's prediction.

    Built by the pipeline's steps (:mod:`.pipeline`): :func:`describe` here, then
    :meth:`build` = generate → compile → load.
    """

    def __init__(self, model: Any, config: ControllerConfig | None = None, *,
                 schema: StageSchema | None = None,
                 nominal_inputs: list[dict[str, float]] | None = None,
                 input_coupling: list[dict[str, dict[str, float]]] | None = None) -> None:
        d = describe(model, config, schema=schema, nominal_inputs=nominal_inputs,
                     input_coupling=input_coupling)
        self.description = d
        self.config, self.schema, self.mean_path, self.version = d.config, d.schema, d.mean_path, d.version
        self.input_coupling = d.input_coupling
        self.problems: dict[int, FeedforwardProblem] = d.problems
        self._targets, self._nominal, self._y_nominal = d.targets, d.nominal, d.y_nominal
        self._weights = d.weights
        self._lock = threading.Lock()
        self._local = threading.local()
        self._protos: dict = {}
        self._mean = None
        self._nlp_libs: dict[int, Path] = {}
        self.build_info: BuildInfo | None = None

    # --- model evaluation (numpy reference path) -------------------------------------------
    @property
    def n_stages(self) -> int:
        return self.schema.n_stages

    def propagate(self, k: int, h_prev: np.ndarray | None, x: dict[str, float]) -> np.ndarray:
        """Latent mean after stage k (1-based) from the upstream one and stage k's measured
        inputs (physical units; exactly the stage's inputs, each in its physical range)."""
        xv = self.schema.input_vector(k, x)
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
        """generate → compile → load (the pipeline's public steps), uncompiled without a
        compiler."""
        t0 = time.perf_counter()
        cfg, d = self.config, self.description
        units = d.units() if cfg.compile else []
        src = lib = native = None
        if units:
            cc = cfg.resolved_compiler()
            cache = cfg.resolved_cache_dir()
            try:
                compiler_version(cc)  # fail early and clearly, before generating anything
                flags = compiler_flags(cc, cfg.isa)
                src = generate(d, cache, units)
                lib = compile_library(src, cc, flags)
                if "fast" in units:
                    try:
                        native = ensure_source_library(cache, Path(__file__).with_name("newton.c"),
                                                       cc, flags)
                    except (CompilerUnavailable, OSError) as e:
                        log.warning("native Newton loop unavailable (%s): the compiled functions are "
                                    "driven from Python (slower, same results)", e)
            except CompilerUnavailable as e:
                log.warning("solver compilation unavailable (%s): using uncompiled CasADi functions "
                            "(slower, same results)", e)
                src = lib = None
        ev = load(d, lib, native_newton=native)
        self._protos, self._mean, self._nlp_libs = ev.fast, ev.mean, ev.nlp
        info = BuildInfo(lib.key if lib else None, lib.directory if lib else None, lib is not None,
                         dict(lib.reused) if lib else {}, time.perf_counter() - t0,
                         src.directory if src else None)
        log.info("controller built: solver=%s compiled=%s key=%s reused=%s in %.2f s",
                 cfg.solver, info.compiled, info.key, info.reused, info.build_s)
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
              corrections: dict[str, float | QualityCorrection] | None = None) -> FeedforwardResult:
        """Plan ΔX for the downstream stages of a product that has passed stage k (1-based).

        ``h_k``: its latent mean after stage k.  ``nominal``: planned settings of downstream
        stages (stage -> input -> value, physical units, each checked against the schema;
        missing ones from the line's operating point).  ``tracked``: known values of tracked
        qualities at stages ≤ k (e.g. {"l1": ...}, physical units; a stage-k one is
        predicted from h_k if absent).  ``previous``: the last commanded ΔX per stage (for
        rate limits).  ``deadline_s``: wall-time budget (default: the config's).  ``solver``
        overrides the config's (``fast`` | ``ipopt`` | ``ipopt_compiled``).  ``box``: absolute
        set-point limits per stage and controllable input (the line's envelope), intersected
        with the schema's; ``corrections``: per downstream quality, a bias added to the
        model's prediction (measured-quality feedback: the target shifts by −bias), or a
        :class:`QualityCorrection` with a gain as well.
        Bad arguments raise ValueError naming the field; solver trouble never raises.
        """
        t0 = time.perf_counter()
        deadline, solver = self._solve_args(k, deadline_s, solver)
        h_k = _finite_vector(h_k, self.mean_path.stages[k - 1].latent_dim,
                             f"latent state of stage {k}")
        pr = self.problems.get(k)
        nom = self._nominal_for(pr, nominal) if pr is not None else None
        return self._solve(k, h_k, nom, tracked, previous, deadline, solver, t0, box, corrections)

    def solve_planned(self, k: int, h_k: np.ndarray, nominal: Mapping[int, np.ndarray],
                      tracked: Mapping[str, float], *, previous: StageValues | None = None,
                      deadline_s: float | None = None,
                      box: Mapping[int, Mapping[str, tuple[float, float]]] | None = None,
                      corrections: Mapping[str, float | QualityCorrection] | None = None) -> FeedforwardResult:
        """:meth:`solve` for a caller that holds checked values (the service), with the
        config's solver: ``h_k`` this model's finite latent after stage k; ``nominal`` every
        downstream stage's complete input vector (schema order and units, checked against
        the schema); only ``tracked`` is checked here.  ``box``, ``corrections``: as in
        :meth:`solve`."""
        t0 = time.perf_counter()
        deadline, solver = self._solve_args(k, deadline_s, None)
        return self._solve(k, h_k, nominal if k < self.n_stages else None, tracked, previous,
                           deadline, solver, t0, box, corrections)

    def _solve_args(self, k: int, deadline_s: float | None, solver: str | None) -> tuple[float, str]:
        deadline = self.config.deadline_s if deadline_s is None else float(deadline_s)
        if not deadline > 0:
            raise ValueError(f"deadline_s must be > 0, got {deadline_s}")
        self.schema.stage(k)
        solver = solver or self.config.solver
        if solver not in ("fast", "ipopt", "ipopt_compiled"):
            raise ValueError(f"unknown solver {solver!r}; use fast, ipopt or ipopt_compiled")
        return deadline, solver

    def _solve(self, k: int, h_k: np.ndarray, nom: Mapping[int, np.ndarray] | None,
               tracked: Mapping[str, float] | None, previous: StageValues | None,
               deadline: float, solver: str, t0: float,
               box: Mapping[int, Mapping[str, tuple[float, float]]] | None = None,
               corrections: Mapping[str, float | QualityCorrection] | None = None) -> FeedforwardResult:
        if k == self.n_stages:  # nothing downstream
            elapsed = time.perf_counter() - t0
            return FeedforwardResult(k, "optimal", False, elapsed <= deadline, 0, elapsed, 0.0,
                                     solver=solver, message="no decision variables downstream")
        pr = self.problems[k]
        p = self._parameters(pr, h_k, nom, tracked, corrections)
        if self.build_info is None:  # a cold controller: its one-time build is no part of
            tb = time.perf_counter()  # the solve's time or deadline
            self.build()
            t0 += time.perf_counter() - tb
        ev = self._thread_state()["fast"][k]
        if pr.n_z == 0:  # nothing controllable downstream: deviations only
            d = _safe_vec(lambda: ev.dev(_EMPTY, p), pr.n_q)
            elapsed = time.perf_counter() - t0
            return FeedforwardResult(k, "optimal", False, elapsed <= deadline, 0, elapsed, 0.0,
                                     pr, _EMPTY, _EMPTY, d, d, solver,
                                     "no decision variables downstream")
        lo_d, hi_d = pr.delta_bounds(nom, previous)
        for i, d in enumerate(pr.decisions):
            lim = (box or {}).get(d.stage, {}).get(d.name)
            if lim is not None:
                x0 = nom[d.stage][d.index]
                lo_d[i], hi_d[i] = max(lo_d[i], lim[0] - x0), min(hi_d[i], lim[1] - x0)
        s = pr.scales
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
        x0 = np.array([nom[dec.stage][dec.index] for dec in pr.decisions])
        setpoint = x0 + delta
        if ok:  # never outside the absolute bounds, even by rounding
            setpoint = np.clip(setpoint, pr.bounds_lo, pr.bounds_hi)
        elapsed = time.perf_counter() - t0
        return FeedforwardResult(
            stage=k, status=out.status,
            fallback=not ok, deadline_met=elapsed <= deadline, iterations=int(out.iterations),
            solve_s=elapsed, objective=f if f is not None and math.isfinite(f) else None,
            problem=pr, delta_vector=delta, setpoint_vector=setpoint,
            deviation_without=d0, deviation_with=d1, solver=solver, message=out.message)

    # --- request -> NLP parameters -------------------------------------------------------------
    def _nominal_for(self, pr: FeedforwardProblem, nominal: StageValues | None) -> dict[int, np.ndarray]:
        """Complete input vectors of the horizon's stages: `nominal`'s values (checked
        against the schema) over the line's operating point."""
        nominal = nominal or {}
        for ls in nominal:
            if not isinstance(ls, int) or not pr.k < ls <= self.n_stages:
                raise ValueError(f"nominal: stage {ls!r} is not downstream of stage {pr.k}")
        out = {}
        for ls in pr.stages:
            if ls not in nominal and self._nominal is not None:  # all from the operating point
                out[ls] = self._nominal[ls - 1].copy()
                continue
            try:
                given = self.schema.values(ls, nominal.get(ls, {}), exact=False)
            except ValueRejected as e:
                what = f"unknown inputs [{e.name!r}] ({e})" if e.reason == "unknown" else str(e)
                raise ValueError(f"nominal stage {ls}: {what}") from None
            absent = np.isnan(given)
            if absent.any():
                if self._nominal is None:
                    n = self.schema.stage(ls).input_names[int(np.argmax(absent))]
                    raise ValueError(f"nominal stage {ls}: {n} missing and the model has no "
                                     "nominal operating point")
                given[absent] = self._nominal[ls - 1][absent]
            out[ls] = given
        return out

    def _parameters(self, pr: FeedforwardProblem, h_k: np.ndarray, nom: Mapping[int, np.ndarray],
                    tracked: Mapping[str, float] | None,
                    corrections: Mapping[str, float | QualityCorrection] | None = None) -> np.ndarray:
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
        q, r = self._weights[pr.k]
        for j, qt in enumerate(pr.qualities):
            c = (corrections or {}).get(qt.name)
            if c is None:
                continue
            if not isinstance(c, QualityCorrection):
                c = QualityCorrection(float(c))
            if c.gain and not qt.target_is_expression:
                # prediction·(1+g) − g·reference + bias = target; the term weighs (1+g)²
                # as much, as the plant's quality does
                q = q.copy() if q is self._weights[pr.k][0] else q
                tau[j] = (tau[j] - c.bias + c.gain * c.reference) / (1.0 + c.gain)
                q[j] *= (1.0 + c.gain) ** 2
            else:  # prediction + bias = target
                tau[j] -= c.bias
        return pr.pack(h_k, [nom[ls] for ls in pr.stages], tau, q, r)


# --- helpers ------------------------------------------------------------------------------------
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
