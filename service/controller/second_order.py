"""Objective, gradient and Hessian of the OCP by structured forward mode.

Two Hessians: ``exact`` (second-order forward mode, below) and ``gauss_newton``.  The OCP is a
least-squares problem, f = Σ w_j d_j(z)² + Σ r_i z_i², so 2 Σ w_j ∇d_j ∇d_jᵀ + 2 diag(r) (the
Gauss-Newton matrix) needs first derivatives only: the jets carry 1 + n_z columns instead
of 1 + n_z + n_z(n_z+1)/2 (≈ 3× less work at n_z = 4), it is positive semi-definite, and
near an optimum with small deviations it is the exact Hessian but for Σ w_j d_j ∇²d_j.
Gradient and objective are exact in both, so both stop at the same optimality test.

Generic reverse-then-forward AD (``jacobian(gradient(f))``) sweeps the whole mean path ~15
times, one matrix-vector product per direction.  Here every intermediate vector carries its
value, its first derivatives and its second derivatives as the columns of one matrix, so a
layer costs one matrix-matrix product; and columns that are structurally zero are never
formed: stage l's encoder depends only on stage l's decisions, and second derivatives mix
stages only after a nonlinearity of a later stage.  For the R2R model this is ≈ 3× fewer
multiply-adds than generic AD, in products the compiler can vectorise.

The maths is the same OCP as :meth:`FeedforwardProblem.expressions` (the tests check the two
agree to rounding); only the derivative evaluation differs.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from koopline.model_store.mean_path import ACTIVATIONS, Dense

from .problem import FeedforwardProblem

__all__ = ["HESSIANS", "structured_functions"]

# a column label: ("v",) value, ("d", i) ∂/∂z_i, ("h", i, j) ∂²/∂z_i∂z_j with i ≤ j
Label = tuple


class _Jet:
    """A vector with its nonzero derivative columns: ``M[:, c]`` is the column ``labels[c]``."""

    def __init__(self, M, labels: list[Label]) -> None:
        self.M, self.labels = M, labels

    def col(self, label: Label):
        return self.M[:, self.labels.index(label)] if label in self.labels else None

    @property
    def value(self):
        return self.M[:, 0]


def _add(a: _Jet, b: _Jet) -> _Jet:
    labels = [("v",)] + sorted(set(a.labels[1:]) | set(b.labels[1:]))
    cols = []
    for lb in labels:
        ca_, cb = a.col(lb), b.col(lb)
        cols.append(ca_ if cb is None else cb if ca_ is None else ca_ + cb)
    return _Jet(ca.horzcat(*cols), labels)


def _affine(W: np.ndarray, b: np.ndarray | None, x: _Jet) -> _Jet:
    M = ca.mtimes(ca.DM(W), x.M)
    if b is not None:
        M = ca.horzcat(M[:, 0] + ca.DM(b), M[:, 1:]) if len(x.labels) > 1 else M + ca.DM(b)
    return _Jet(M, x.labels)


_ACT_CACHE: dict[tuple[str, int, bool], ca.Function] = {}


def _activation_derivatives(name: str, n: int, second: bool) -> ca.Function:
    """σ, σ' (and σ'' with `second`) elementwise for a length-n vector, from the mean
    path's own activation.  Without `second` σ'' is not even an output: a generated
    function computes every output it has, used or not."""
    key = (name, n, second)
    if key not in _ACT_CACHE:
        x = ca.MX.sym("a", n)
        e = ACTIVATIONS[name][1](x)
        outs = [e, ca.diag(ca.jacobian(e, x))]
        if second:
            outs.append(ca.diag(ca.jacobian(outs[1], x)))
        _ACT_CACHE[key] = ca.Function(f"act_{name}_{n}{'_d2' if second else ''}", [x], outs)
    return _ACT_CACHE[key]


def _activate(name: str, a: _Jet, second: bool) -> _Jet:
    if name == "identity":
        return a
    n = a.M.shape[0]
    s, d1, *d2 = _activation_derivatives(name, n, second)(a.value)
    dirs = [lb[1] for lb in a.labels if lb[0] == "d"]
    pairs = ({(i, j) for i in dirs for j in dirs if i <= j}
             | {lb[1:] for lb in a.labels if lb[0] == "h"}) if second else set()
    labels: list[Label] = [("v",)] + [("d", i) for i in dirs] + [("h", i, j) for i, j in sorted(pairs)]
    cols = [s] + [d1 * a.col(("d", i)) for i in dirs]
    for i, j in sorted(pairs):
        term = None
        if i in dirs and j in dirs:
            term = d2[0] * a.col(("d", i)) * a.col(("d", j))
        h = a.col(("h", i, j))
        if h is not None:
            term = d1 * h if term is None else term + d1 * h
        cols.append(term)
    return _Jet(ca.horzcat(*cols), labels)


def _mlp(layers: list[Dense], x: _Jet, second: bool) -> _Jet:
    for L in layers:
        x = _activate(L.activation, _affine(L.W, L.b, x), second)
    return x


HESSIANS = ("gauss_newton", "exact")


def structured_functions(problem: FeedforwardProblem, prefix: str,
                         hessian: str = "exact", *, name: str | None = None) -> list[ca.Function]:
    """``<prefix>_fgh(z, p) -> (f, ∇f, H)`` (or ``name``) by structured forward mode (dense
    outputs; H column-major n_z × n_z): H = ∇²f (``hessian="exact"``) or the Gauss-Newton
    matrix (``"gauss_newton"``)."""
    if hessian not in HESSIANS:
        raise ValueError(f"hessian must be one of {HESSIANS}, got {hessian!r}")
    second = hessian == "exact"
    pr = problem
    z = ca.MX.sym("z", pr.n_z)
    p = ca.MX.sym("p", pr.n_p)
    h_k, x_nom, tau, qw, rw = pr.unpack(p)
    h = _Jet(h_k, [("v",)])
    ys: dict[int, _Jet] = {}
    for pos, ls in enumerate(pr.stages):
        w = pr.mean_path.stages[ls - 1]
        x = x_nom[pos]
        labels: list[Label] = [("v",)]
        cols = []
        dx = []
        for i, d in enumerate(pr.decisions):
            if d.stage == ls:
                e = np.array(d.step)
                x = x + ca.DM(e) * z[i]
                labels.append(("d", i))
                dx.append(ca.DM(e / w.x_std))
        xn = (x - ca.DM(w.x_mean)) / ca.DM(w.x_std)
        cols = [xn, *dx]
        u = _mlp(w.encoder, _Jet(ca.horzcat(*cols), labels), second)
        kh = _Jet(ca.mtimes(ca.DM(w.K), h.M), h.labels)
        h = _add(u, kh)
        y = _mlp(w.head, h, second)
        ys[ls] = _Jet(y.M * ca.repmat(ca.DM(w.y_std), 1, len(y.labels)), y.labels)
        ys[ls] = _Jet(ca.horzcat(ys[ls].M[:, 0] + ca.DM(w.y_mean), ys[ls].M[:, 1:]), y.labels) \
            if len(y.labels) > 1 else _Jet(ys[ls].M + ca.DM(w.y_mean), y.labels)
    nz = pr.n_z
    f = ca.sum1(rw * z**2)
    g = [2 * rw[i] * z[i] for i in range(nz)]
    H = [[2 * rw[i] if i == j else ca.MX(0) for j in range(nz)] for i in range(nz)]
    for jq, qt in enumerate(pr.qualities):
        yj = ys[qt.stage]
        row = qt.index
        if qt.target_is_expression:
            src = ys[qt.tracked_stage]
            src_row = pr.schema.stage(qt.tracked_stage).quality_names.index(qt.target.quality)
            dj = _add(_Jet(yj.M[row, :], yj.labels), _Jet(-src.M[src_row, :], src.labels))
        else:
            dj = _Jet(ca.horzcat(yj.M[row, 0] - tau[jq], yj.M[row, 1:]), yj.labels) \
                if len(yj.labels) > 1 else _Jet(yj.M[row, 0] - tau[jq], yj.labels)
        wj = qw[jq] / qt.scale**2
        dv = dj.M[0, 0]
        f = f + wj * dv**2
        Jd = {i: dj.M[0, dj.labels.index(("d", i))] for i in range(nz) if ("d", i) in dj.labels}
        for i, gi in Jd.items():
            g[i] = g[i] + 2 * wj * dv * gi
        for i in range(nz):
            for j in range(i, nz):
                t = None
                if i in Jd and j in Jd:
                    t = Jd[i] * Jd[j]
                if ("h", i, j) in dj.labels:
                    hh = dv * dj.M[0, dj.labels.index(("h", i, j))]
                    t = hh if t is None else t + hh
                if t is not None:
                    H[i][j] = H[i][j] + 2 * wj * t
    for i in range(nz):
        for j in range(i):
            H[i][j] = H[j][i]
    Hm = ca.vertcat(*[ca.horzcat(*row) for row in H]) if nz else ca.MX(0, 0)
    return [ca.Function(name or f"{prefix}_fgh", [z, p], [f, ca.densify(ca.vertcat(*g)) if nz else ca.MX(0, 1),
                                                 ca.densify(Hm)], ["z", "p"], ["f", "g", "H"])]
