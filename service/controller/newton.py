"""Projected Newton on a box (Bertsekas 1982), for small smooth NLPs with exact Hessians.

Each iteration splits the variables into an ε-active set (at a bound with the gradient
pushing outward: moved by a projected gradient step) and a free set (a Newton step with the
exact Hessian, eigenvalues floored so that it is a descent direction), then backtracks along
the projection arc until the Armijo condition holds.  Near a non-degenerate solution it
identifies the active set and converges quadratically, which is what makes objective gaps of
1e-12 relative reachable in a handful of iterations.

newton.c is the same algorithm in C; where the free block is certainly positive definite
(a Cholesky factorisation of H − 1e-10 max(1, ‖H‖∞)·I succeeds) it solves the same Newton
step by Cholesky rather than by an eigen-decomposition.

With ``fgh_exact`` given, ``fgh``'s Hessian is an approximation (Gauss-Newton): it is used
while the projected gradient shrinks at least ``1/_SWITCH``-fold per iteration (GN converges
that fast where the deviations left at the optimum are small), then the exact Hessian for
good (large-residual problems, where GN alone converges only linearly).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["NewtonOutcome", "projected_newton"]

_ARMIJO = 1e-4
_DECREMENT = 1e-13
_MAX_BACKTRACK = 30
_SWITCH = 0.25


@dataclass(frozen=True)
class NewtonOutcome:
    z: np.ndarray
    f: float
    iterations: int
    status: str  # "optimal" | "deadline" | "failed"
    message: str = ""


def projected_newton(
    fgh: Callable[[np.ndarray], tuple[float, np.ndarray, np.ndarray]],
    fval: Callable[[np.ndarray], float],
    z0: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    tol: float,
    max_iter: int,
    t_end: float = float("inf"),
    fgh_exact: Callable[[np.ndarray], tuple[float, np.ndarray, np.ndarray]] | None = None,
) -> NewtonOutcome:
    """Minimise f on lo ≤ z ≤ hi from z0; stop when ‖z − P(z − ∇f)‖∞ ≤ tol.

    ``fgh(z) -> (f, g, H)``; ``fval(z) -> f``; ``fgh_exact``: see the module docstring.
    ``t_end`` is a ``time.perf_counter()`` deadline checked once per iteration and per
    backtracking step.
    """
    z = np.clip(np.asarray(z0, float), lo, hi)
    f, g, H = fgh(z)
    f = float(f)
    if not np.isfinite(f) or not np.all(np.isfinite(g)):
        return NewtonOutcome(z, f, 0, "failed", "objective or gradient not finite at the start")
    pg_prev, active_prev = float("inf"), None
    for it in range(1, max_iter + 1):
        pg_norm = _proj_grad(z, g, lo, hi)
        if pg_norm <= tol:
            return NewtonOutcome(z, f, it - 1, "optimal")
        if time.perf_counter() > t_end:
            return NewtonOutcome(z, f, it - 1, "deadline", "deadline reached")
        active = _active(z, g, lo, hi, pg_norm)
        # the local rate is GN's only once the active set has settled: switch when it holds
        # still and the projected gradient shrinks less than 1/_SWITCH-fold
        if (fgh_exact is not None and active_prev is not None
                and np.array_equal(active, active_prev) and pg_norm > _SWITCH * pg_prev):
            fgh, fgh_exact = fgh_exact, None
            f, g, H = fgh(z)
            f = float(f)
            if not np.isfinite(f) or not np.all(np.isfinite(g)):
                return NewtonOutcome(z, f, it - 1, "failed", "objective or gradient not finite")
            pg_norm = _proj_grad(z, g, lo, hi)
            if pg_norm <= tol:
                return NewtonOutcome(z, f, it - 1, "optimal")
            active = _active(z, g, lo, hi, pg_norm)
        pg_prev, active_prev = pg_norm, active
        free = ~active
        d = -g.copy()
        convex = True
        if free.any():
            Hf = H[np.ix_(free, free)]
            if not np.all(np.isfinite(Hf)):
                return NewtonOutcome(z, f, it, "failed", "Hessian not finite")
            w, V = np.linalg.eigh(Hf)
            floor = 1e-10 * max(1.0, float(np.max(np.abs(w))))
            convex = bool(w[0] > floor)
            w = np.maximum(np.abs(w), floor)  # |λ|: a descent direction at saddles too
            d[free] = -(V @ ((V.T @ g[free]) / w))
            # Newton decrement: the quadratic model's predicted decrease, exact near a
            # minimiser.  Below _DECREMENT of f (+ an absolute floor for f ≈ 0) further steps
            # are beneath the floating-point resolution of f itself.
            at_bound = np.all((z[active] == lo[active]) | (z[active] == hi[active]))
            if convex and at_bound and -0.5 * float(g[free] @ d[free]) <= _DECREMENT * abs(f) + 1e-24:
                return NewtonOutcome(z, f, it - 1, "optimal", "Newton decrement below resolution")
        alpha = 1.0
        new = None  # (f, g, H) at the accepted point when the full step was taken
        for bt in range(_MAX_BACKTRACK):
            zn = np.clip(z + alpha * d, lo, hi)
            if bt == 0:  # the full step is usually accepted: evaluate its derivatives at once
                new = fgh(zn)
                fn = float(new[0])
            else:
                new = None
                fn = float(fval(zn))
            if np.isfinite(fn) and fn <= f + _ARMIJO * float(g @ (zn - z)):
                break
            if time.perf_counter() > t_end:
                return NewtonOutcome(z, f, it, "deadline", "deadline reached in line search")
            alpha *= 0.5
        else:
            # No decrease representable in floating point: z is optimal to machine precision
            # if the projected gradient is tiny relative to the objective, else a failure.
            if pg_norm <= 1e3 * tol or abs(float(g @ (zn - z))) <= 1e-15 * max(1.0, abs(f)):
                return NewtonOutcome(z, f, it, "optimal", "converged to machine precision")
            return NewtonOutcome(z, f, it, "failed", "line search found no decrease")
        if f - fn <= 4e-16 * abs(f) and np.max(np.abs(zn - z)) <= 1e-12 * (1.0 + np.max(np.abs(z))):
            return NewtonOutcome(zn, min(f, fn), it, "optimal", "stalled at floating-point resolution")
        z = zn
        f, g, H = new if new is not None else fgh(z)
        f = float(f)
        if not np.isfinite(f) or not np.all(np.isfinite(g)):
            return NewtonOutcome(z, f, it, "failed", "objective or gradient not finite")
    if _proj_grad(z, g, lo, hi) <= tol:
        return NewtonOutcome(z, f, max_iter, "optimal")
    return NewtonOutcome(z, f, max_iter, "failed", f"no convergence in {max_iter} iterations")


def _active(z: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray, pg_norm: float
            ) -> np.ndarray:
    """The ε-active set: at (within ε of) a bound with the gradient pushing outward."""
    eps = min(1e-3, pg_norm)
    return ((z <= lo + eps) & (g > 0)) | ((z >= hi - eps) & (g < 0))


def _proj_grad(z: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """‖z − P(z − g)‖∞, the optimality measure (0 for no variables)."""
    return float(np.max(np.abs(z - np.clip(z - g, lo, hi)))) if z.size else 0.0
