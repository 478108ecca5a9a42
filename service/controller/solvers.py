"""The three ways to solve one :class:`FeedforwardProblem`: fast path, IPOPT, IPOPT compiled.

None of these objects is thread-safe on its own (CasADi solver memory and ctypes work
arrays are per instance); the controller gives every thread its own instances, built from
the shared, immutable artefacts (problem, compiled library path, CasADi functions).
"""

from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
from koopline.model_store.mean_path import MeanPath

from .build import CompiledFunction
from .newton import NewtonOutcome, projected_newton
from .problem import FeedforwardProblem
from .second_order import CondensedProblem, prepared_size

__all__ = ["FastEvaluator", "IpoptSolver", "MeanPathEvaluator", "SolveOutcome", "fast_functions",
           "fast_library_functions", "fast_solve", "mean_path_functions"]


@dataclass(frozen=True)
class SolveOutcome:
    z: np.ndarray  # decision in scaled units (ΔX / s)
    f: float  # objective, unit-free
    iterations: int
    status: str  # optimal | deadline | failed
    message: str = ""


def fast_functions(problem: FeedforwardProblem, prefix: str,
                   hessian: str | None = "gauss_newton") -> list[ca.Function]:
    """The fast path's functions, in condensed form (:mod:`.second_order`):
    ``<prefix>_prep(p) -> q`` (the prepared parameters, once per solve), then of (z, q)
    ``<prefix>_fgh`` (``hessian``: ``gauss_newton`` or ``exact``), ``<prefix>_f``,
    ``<prefix>_dev`` and, with Gauss-Newton, ``<prefix>_fghx`` (the exact Hessian, for
    problems where GN converges slowly).  ``hessian=None``: ``prep``, ``f`` and ``dev``
    only (deviations for IPOPT, stages with nothing to decide)."""
    cp = CondensedProblem(problem)
    fns = [cp.prep(f"{prefix}_prep"), *cp.value_functions(prefix)]
    if hessian is None:
        return fns
    fns.insert(1, cp.fgh(f"{prefix}_fgh", hessian))
    if hessian == "gauss_newton":
        fns.append(cp.fgh(f"{prefix}_fghx", "exact"))
    return fns


def fast_library_functions(problems: dict[int, FeedforwardProblem], mp: MeanPath,
                           hessian: str) -> list[ca.Function]:
    """Everything the fast library holds: each stage's OCP functions (``ff_k<k>_*``) and
    the mean path's (``mp_k<k>``) for the stage posts (the ``fast`` unit of
    :mod:`.pipeline`)."""
    return [fn for k, pr in problems.items()
            for fn in fast_functions(pr, f"ff_k{k}", hessian)] + mean_path_functions(mp)


def mean_path_functions(mp: MeanPath) -> list[ca.Function]:
    """``mp_k<k>``: (h_{k-1}, x_k) -> (h_k, y_k) per stage k (stage 1: x_1 only), physical
    units; MX, so the generated code is dense products over the constant weights."""
    fns = mp.casadi_functions(ca.MX)  # used symbolically only: the shared ones do
    out = []
    for k, (prop, pred) in enumerate(zip(fns.propagate, fns.predict, strict=True), start=1):
        x = ca.MX.sym("x", mp.stages[k - 1].n_inputs)
        if k == 1:
            args, h = [x], prop(x)
        else:
            hp = ca.MX.sym("h_prev", mp.stages[k - 2].latent_dim)
            args, h = [hp, x], prop(hp, x)
        out.append(ca.Function(f"mp_k{k}", args, [h, pred(h)]))
    return out


class MeanPathEvaluator:
    """The mean path of every stage from the compiled ``mp_k<k>`` functions (in the fast
    path's library): one call per stage post instead of a dozen numpy operations.  Not
    thread-safe: :meth:`clone`."""

    def __init__(self, library: Path, mp: MeanPath) -> None:
        lib = ctypes.CDLL(str(library))
        self._fns = {}
        for k, st in enumerate(mp.stages, start=1):
            ins = [st.n_inputs] if k == 1 else [mp.stages[k - 2].latent_dim, st.n_inputs]
            self._fns[k] = CompiledFunction(lib, f"mp_k{k}", ins, [st.latent_dim, st.n_qualities])

    def clone(self) -> MeanPathEvaluator:
        new = object.__new__(MeanPathEvaluator)
        new._fns = {k: fn.clone() for k, fn in self._fns.items()}
        return new

    def __call__(self, k: int, h_prev, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h_k, y_k), fresh arrays."""
        fn = self._fns[k]
        h, y = fn(x) if k == 1 else fn(h_prev, x)
        return h.copy(), y.copy()


class _CasadiFunction:
    """An uncompiled CasADi function with :class:`CompiledFunction`'s calling convention:
    dense outputs as flat arrays, column-major (where no compiler was available)."""

    def __init__(self, fn: ca.Function) -> None:
        self._fn = fn

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        return [np.asarray(r, float).ravel(order="F") for r in self._fn.call(list(args))]

    def clone(self) -> _CasadiFunction:
        # a private copy: CasADi function objects are not shared across threads
        return _CasadiFunction(ca.Function.deserialize(self._fn.serialize()))


class FastEvaluator:
    """Objective, gradient, Hessian and deviations of one problem for one thread, by role:
    ``fgh`` (f, ∇f, H: Gauss-Newton or exact, as built), ``f``, ``dev`` and, with
    Gauss-Newton, ``fghx`` (the exact Hessian).  Every method takes the problem's
    parameter vector p; the prepared parameters (``prep``, :mod:`.second_order`) of the
    last p are kept, so a solve prepares them once.

    Backed by a compiled library (ctypes, no CasADi objects at call time) or, when no
    compiler was available, by the uncompiled CasADi functions; ``hessian=None`` builds
    ``f`` and ``dev`` only (deviations for IPOPT, stages with nothing to decide).
    """

    def __init__(self, problem: FeedforwardProblem, prefix: str, *, library: Path | None,
                 hessian: str | None = "gauss_newton") -> None:
        self.problem, self.prefix = problem, prefix
        self._p = self._q = None
        nz, npar, nq, nqp = problem.n_z, problem.n_p, problem.n_q, prepared_size(problem)
        if library is not None:
            lib = ctypes.CDLL(str(library))
            outputs = {"fgh": [1, nz, nz * nz], "f": [1], "dev": [nq], "fghx": [1, nz, nz * nz]}
            if not hasattr(lib, f"{prefix}_fghx"):  # the only optional one (exact Hessian built)
                del outputs["fghx"]
            self._fns = {role: CompiledFunction(lib, f"{prefix}_{role}", [nz, nqp], out)
                         for role, out in outputs.items()}
            self._fns["prep"] = CompiledFunction(lib, f"{prefix}_prep", [npar], [nqp])
        else:
            self._fns = {fn.name().removeprefix(f"{prefix}_"): _CasadiFunction(fn)
                         for fn in fast_functions(problem, prefix, hessian)}

    native: ctypes.CDLL | None = None  # the compiled Newton loop (newton.c), if available

    @property
    def compiled(self) -> bool:
        return all(isinstance(fn, CompiledFunction) for fn in self._fns.values())

    @property
    def has_exact_fallback(self) -> bool:
        """True when ``fgh`` is Gauss-Newton and the exact Hessian is there to switch to."""
        return "fghx" in self._fns

    def clone(self) -> FastEvaluator:
        new = object.__new__(FastEvaluator)
        new.problem, new.prefix = self.problem, self.prefix
        new._p = new._q = None
        new._fns = {role: fn.clone() for role, fn in self._fns.items()}
        new.native = self.native
        return new

    def native_capable(self) -> bool:
        """newton.c's limits: ≤ 32 decisions, ≤ 256 argument slots of the generated code."""
        return (self.compiled and "fgh" in self._fns and self.problem.n_z <= 32
                and max(max(fn.n_arg, fn.n_res) for role, fn in self._fns.items()
                        if role not in ("dev", "prep")) <= 256)

    def prepared(self, p: np.ndarray) -> np.ndarray:
        """The prepared parameters of `p` (computed once per distinct p)."""
        p = np.asarray(p, float)
        if self._q is None or not np.array_equal(p, self._p):
            self._q = self._fns["prep"](p)[0].copy()
            self._p = p.copy()
        return self._q

    def newton_native(self, p: np.ndarray, z0: np.ndarray, lo: np.ndarray, hi: np.ndarray, *,
                      tol: float, max_iter: int, budget_s: float) -> NewtonOutcome:
        """The whole projected Newton solve in C (newton.c), GIL released."""
        fn = self.native.ff_newton
        fgh, iw1, w1 = self._fns["fgh"].pointers
        fv, iw2, w2 = self._fns["f"].pointers
        fx, iw3, w3 = self._fns["fghx"].pointers if "fghx" in self._fns else (None, None, None)
        q = self.prepared(p)
        lo = np.ascontiguousarray(lo, float)
        hi = np.ascontiguousarray(hi, float)
        z = np.array(z0, float)
        f = ctypes.c_double()
        it = ctypes.c_int()
        why = ctypes.c_int()
        rc = fn(fgh, iw1, w1, fv, iw2, w2, fx, iw3, w3, q.ctypes.data, len(z), lo.ctypes.data,
                hi.ctypes.data, z.ctypes.data, tol, max_iter,
                budget_s if np.isfinite(budget_s) else -1.0,
                ctypes.byref(f), ctypes.byref(it), ctypes.byref(why))
        status = {0: "optimal", 1: "deadline"}.get(rc, "failed")
        return NewtonOutcome(z, f.value, it.value, status, _NATIVE_REASONS.get((rc, why.value), ""))

    def fgh(self, z: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        return self._eval_fgh("fgh", z, p)

    def fgh_exact(self, z: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """The exact-Hessian fgh (only where :attr:`has_exact_fallback`)."""
        return self._eval_fgh("fghx", z, p)

    def _eval_fgh(self, role: str, z: np.ndarray, p: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        nz = self.problem.n_z
        f, g, H = self._fns[role](z, self.prepared(p))
        return float(f[0]), g.copy(), H.reshape(nz, nz, order="F").copy()

    def f(self, z: np.ndarray, p: np.ndarray) -> float:
        return float(self._fns["f"](z, self.prepared(p))[0][0])

    def dev(self, z: np.ndarray, p: np.ndarray) -> np.ndarray:
        return self._fns["dev"](z, self.prepared(p))[0].copy()


_NATIVE_REASONS = {
    (0, 1): "Newton decrement below resolution", (0, 2): "converged to machine precision",
    (0, 3): "stalled at floating-point resolution", (1, 0): "deadline reached",
    (2, 4): "line search found no decrease", (2, 5): "objective, gradient or Hessian not finite",
    (2, 6): "no convergence within the iteration limit",
}


def load_native_newton(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    vp, ci, cd = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    lib.ff_newton.argtypes = [vp, vp, vp, vp, vp, vp, vp, vp, vp, vp, ci, vp, vp, vp, cd, ci, cd,
                              ctypes.POINTER(cd), ctypes.POINTER(ci), ctypes.POINTER(ci)]
    lib.ff_newton.restype = ci
    return lib


def fast_solve(ev: FastEvaluator, p: np.ndarray, lo: np.ndarray, hi: np.ndarray, *,
               tol: float, max_iter: int, starts: int, t_end: float) -> SolveOutcome:
    """Projected Newton from ΔX = 0 (and ``starts − 1`` further deterministic box points).

    The best optimal outcome is kept; later starts run only while time is left.
    """
    best: SolveOutcome | None = None
    total = 0
    for s in range(starts):
        if s == 0:
            z0 = np.zeros(len(lo))
        else:
            if time.perf_counter() > t_end:
                break
            u = np.random.default_rng(s).uniform(size=len(lo))
            z0 = lo + u * (hi - lo)
        if ev.native is not None:
            out = ev.newton_native(p, z0, lo, hi, tol=tol, max_iter=max_iter,
                                   budget_s=max(t_end - time.perf_counter(), 0.0))
        else:
            exact = (lambda z: ev.fgh_exact(z, p)) if ev.has_exact_fallback else None
            out = projected_newton(lambda z: ev.fgh(z, p), lambda z: ev.f(z, p), z0, lo, hi,
                                   tol=tol, max_iter=max_iter, t_end=t_end, fgh_exact=exact)
        total += out.iterations
        cand = SolveOutcome(out.z, out.f, total, out.status, out.message)
        if s == 0 and out.status != "optimal":
            return cand
        if out.status == "optimal" and (best is None or out.f < best.f):
            best = cand
    assert best is not None  # start 0 either returned or set best
    return SolveOutcome(best.z, best.f, total, best.status, best.message)


class IpoptSolver:
    """IPOPT through CasADi on one problem: ``mx`` (uncompiled MX graph, the paper's set-up),
    ``sx`` (uncompiled SX) or ``compiled`` (the problem functions from a shared library)."""

    def __init__(self, problem: FeedforwardProblem, mode: str, *, library: Path | None = None,
                 tol: float = 1e-8, max_iter: int = 100, max_wall_time: float | None = None) -> None:
        self.problem, self.mode = problem, mode
        opts = {
            "print_time": False,
            "error_on_fail": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": tol,
            "ipopt.max_iter": max_iter,
        }
        if max_wall_time is not None and np.isfinite(max_wall_time):
            opts["ipopt.max_wall_time"] = float(max_wall_time)
        if mode == "compiled":
            if library is None:
                raise ValueError("IPOPT compiled mode needs the compiled library")
            self._solver = ca.nlpsol(f"ff_k{problem.k}", "ipopt", str(library), opts)
        elif mode in ("mx", "sx"):
            z, p, f, _ = problem.expressions(ca.MX if mode == "mx" else ca.SX)
            self._solver = ca.nlpsol(f"ff_k{problem.k}", "ipopt", {"x": z, "p": p, "f": f}, opts)
        else:
            raise ValueError(f"unknown IPOPT mode {mode!r}")

    @staticmethod
    def mx_solver_for_codegen(problem: FeedforwardProblem) -> ca.Function:
        z, p, f, _ = problem.expressions(ca.MX)
        return ca.nlpsol("nlp_codegen", "ipopt", {"x": z, "p": p, "f": f},
                         {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes"})

    def solve(self, z0: np.ndarray, p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> SolveOutcome:
        sol = self._solver(x0=z0, p=p, lbx=lo, ubx=hi)
        st = self._solver.stats()
        ret = str(st.get("return_status", ""))
        z = np.asarray(sol["x"], float).ravel()
        f = float(sol["f"])
        if st.get("success", False):
            status = "optimal"
        elif "WallTime" in ret or "CpuTime" in ret:
            status = "deadline"
        else:
            status = "failed"
        return SolveOutcome(z, f, int(st.get("iter_count", 0)), status, ret)


def nlp_dependencies(problem: FeedforwardProblem) -> list[ca.Function]:
    """The oracle and derivative functions IPOPT needs, for code generation."""
    s = IpoptSolver.mx_solver_for_codegen(problem)
    names = ["nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l", "nlp_grad"]
    return [s.oracle()] + [s.get_function(n) for n in names if s.has_function(n)]
