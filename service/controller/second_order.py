"""Objective, gradient and Hessian of the OCP in condensed form, for the fast path.

**Condensed form.**  The latent chain of the mean path is linear, μ_m = u_m + K_m μ_{m−1}, so
it is eliminated at build time.  For the OCP at stage k, the pre-activation of horizon stage
m's first head layer is::

    a_m = W1_m μ_m + b1_m = P_m h_k + Σ_{j=k+1..m} G_{m,j} r_j + c_m,
    Φ_{m,j} = K_m ⋯ K_{j+1} (Φ_{j,j} = I),   P_m = W1_m Φ_{m,k}

with r_j the *source* of stage j.  Where stage j's encoder ends in an affine layer with
identity activation, u_j = We_j s_j + be_j, and folding We_j is cheaper (its input s_j, the
last hidden layer, is narrower than the latent: counted over all the heads m ≥ j that use
it), r_j = s_j and G_{m,j} = W1_m Φ_{m,j} We_j, be_j folded into c_m; otherwise (a nonlinear
last layer, or a latent narrower than s_j as in the trained R2R model) r_j = u_j, the whole
encoder, and G_{m,j} = W1_m Φ_{m,j}.  c_m = b1_m + the folded biases.  G and c are computed
once, in numpy; stacked over the heads, a = P h_k + Σ_j G_j r_j + c is one product per
stage.  r_j depends only on stage j's own decisions; P h_k (formed along the chain, so P
needs no matrix of its own), c and the stages without decisions do not depend on z at all:
they are the *prepared* parameters a₀, computed once per solve (``<prefix>_prep``).  For 10
stages × latent 160 (hidden 64), at k = 1, this is ≈ 6× fewer multiply-adds per
Gauss-Newton evaluation (0.57 M against 3.4 M) than pushing the growing jet of μ through
every 160 × 160 K_m, ≈ 9× fewer for the exact Hessian (0.85 M against 7.9 M), and the
Newton loop never touches a latent-sized matrix.

**Derivatives.**  Forward mode to first order, every vector carrying its value and its
∂/∂z columns as one matrix (the stage's own n_j decisions in the encoder and G_j r_j; all
the decisions upstream in a head), gives the deviations d and their Jacobian J, so
f = Σ w d² + Σ r z², ∇f = 2 Jᵀ(w∘d) + 2 r∘z and the Gauss-Newton matrix 2 JᵀWJ + 2 diag(r)
(``gauss_newton``: first derivatives only, positive semi-definite, and near an optimum
with small deviations the exact Hessian but for Σ 2 w d ∇²d).  The exact Hessian
(``exact``) adds that term, ∇²(λᵀd) with λ = 2 w∘d held fixed, by one reverse sweep of
adjoint vectors (values only): the condensed mean path and the heads are affine maps and
elementwise activations, so each activation σ(a) whose output has the adjoint x̄
contributes Aᵀ diag(x̄∘σ''(a)) A, A = ∂a/∂z the pre-activation's forward columns, and affine
maps contribute nothing (forward-over-reverse, as in "edge pushing").  The adjoint of the
head pre-activations, ā, reaches stage j's source as G_jᵀ ā; an activation of stage j's
encoder adds an n_j × n_j block.  So the exact Hessian costs a Gauss-Newton evaluation plus
one adjoint column instead of n_z(n_z+1)/2 second-derivative columns (carrying stage j's
n_j(n_j+1)/2 own ones forward through G_j instead measured ≈ 10 % slower: compute, where
G_jᵀ ā is a second pass over memory).  Gradient and objective are the same in both, so both
stop at the same optimality test.

**Rounding.**  Deviations are formed as d = σ_m ŷ_m − σ_src ŷ_src + (μ_m − μ_src) (or
σ_m ŷ_m + (μ_m − τ)), not as differences of qualities in physical units: for the R2R widths
(≈ 1e5 µm, σ ≈ 100 µm) that difference costs ≈ 1e-11 µm of every deviation, a rounding floor
of f far above the decrease a converging Newton step makes (the line search then backtracks
to nothing).  ``f`` and ``dev`` (:meth:`CondensedProblem.value_functions`) are the value
parts of the same computation, so the line search compares like with like.

The maths is the same OCP as :meth:`FeedforwardProblem.expressions` (the tests check the
two agree to rounding); only the evaluation differs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from koopline.model_store.mean_path import ACTIVATIONS, Dense

from .problem import FeedforwardProblem

__all__ = ["HESSIANS", "CondensedPlan", "CondensedProblem", "condensed_plan", "prepared_size",
           "structured_functions", "value_functions"]

HESSIANS = ("gauss_newton", "exact")


# --------------------------------------------------------------------------------------
# the plan: every constant of the condensed form, in numpy
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Source:
    """Horizon stage j's contribution to the stacked head pre-activations."""

    stage: int  # 1-based
    layers: list[Dense]  # encoder layers that produce r_j (all but the last where folded)
    folded: bool  # We_j is inside G
    G: np.ndarray  # rows of the heads m ≥ j (from row `row` on) × dim r_j
    row: int  # first row of head j in the stacked pre-activations
    dec: tuple[int, int]  # [start, stop) of stage j's decisions


@dataclass(frozen=True)
class _Head:
    stage: int
    layers: list[Dense]  # head layers; layers[0].W, .b are folded into P, G and c
    rows: tuple[int, int]  # [start, stop) in the stacked pre-activations
    nz: int  # decisions of horizon stages ≤ this one (the first nz of z)


@dataclass(frozen=True)
class CondensedPlan:
    """The condensed mean path of one problem: a = P h_k + Σ_j G_j r_j + c (stacked heads;
    P h_k is formed in the prepared parameters, once per solve, along the chain itself)."""

    c: np.ndarray  # Σ hidden
    sources: list[_Source]
    heads: list[_Head]

    def multiply_adds(self, hessian: str | None) -> int:
        """Multiply-adds of the products with G per evaluation (``hessian`` None: values
        only; P h_k is in the prepared parameters): every column of a source's jet is one
        pass over its G (the value and n_j derivatives), and the exact Hessian's adjoint one
        more, over G_jᵀ."""
        n = 0
        for s in self.sources:
            nj = s.dec[1] - s.dec[0]
            if nj:
                n += s.G.size * (1 + (0 if hessian is None else nj) + (hessian == "exact"))
        return n


def condensed_plan(problem: FeedforwardProblem) -> CondensedPlan:
    """P, G and c of `problem` (see the module docstring), folding We_j where cheaper."""
    mp, pr = problem.mean_path, problem
    stages = pr.stages
    hid = {m: mp.stages[m - 1].head[0].W.shape[0] for m in stages}
    rows, r0 = {}, 0
    for m in stages:
        rows[m] = (r0, r0 + hid[m])
        r0 += hid[m]
    dec, n0 = {}, 0
    for m in stages:
        idx = [i for i, d in enumerate(pr.decisions) if d.stage == m]
        if idx != list(range(n0, n0 + len(idx))):
            raise AssertionError("decisions are not grouped by stage")  # problem.py orders them
        dec[m] = (n0, n0 + len(idx))
        n0 += len(idx)
    # Q[m][j] = W1_m Φ_{m,j} for horizon stages j ≤ m: Q[m][j] = Q[m][j+1] K_{j+1}
    Q: dict[int, dict[int, np.ndarray]] = {}
    for m in stages:
        Q[m] = {m: mp.stages[m - 1].head[0].W}
        for j in range(m - 1, pr.k, -1):
            Q[m][j] = Q[m][j + 1] @ mp.stages[j].K
    c = np.concatenate([mp.stages[m - 1].head[0].b for m in stages])
    sources = []
    for j in stages:
        enc = mp.stages[j - 1].encoder
        last = enc[-1]
        below = [m for m in stages if m >= j]
        n_rows = sum(hid[m] for m in below)
        lat, inner = last.W.shape
        # fold We_j where the last layer is affine and the products are cheaper with it
        # inside G: n_rows × inner for every column, against lat × inner + n_rows × lat
        folded = last.activation == "identity" and n_rows * inner < lat * (inner + n_rows)
        if folded:
            G = np.vstack([Q[m][j] @ last.W for m in below])
            for m in below:
                a, b = rows[m]
                c[a:b] += Q[m][j] @ last.b
            layers = list(enc[:-1])
        else:
            G = np.vstack([Q[m][j] for m in below])
            layers = list(enc)
        sources.append(_Source(j, layers, folded, G, rows[j][0], dec[j]))
    heads = [_Head(m, list(mp.stages[m - 1].head), rows[m], dec[m][1]) for m in stages]
    return CondensedPlan(c, sources, heads)


# --------------------------------------------------------------------------------------
# jets: a value column and first-derivative columns, as one matrix
# --------------------------------------------------------------------------------------

_ACT_CACHE: dict[tuple[str, int, int], ca.Function] = {}


def _activation(name: str, n: int, order: int) -> ca.Function:
    """σ and its derivatives up to `order` (0, 1 or 2), elementwise for a length-n vector,
    from the mean path's own activation.  A generated function computes every output it has,
    used or not, hence one function per order."""
    key = (name, n, order)
    if key not in _ACT_CACHE:
        x = ca.MX.sym("a", n)
        outs = [ACTIVATIONS[name][1](x)]
        for _ in range(order):
            outs.append(ca.diag(ca.jacobian(outs[-1], x)))
        _ACT_CACHE[key] = ca.Function(f"act_{name}_{n}_d{order}", [x], outs)
    return _ACT_CACHE[key]


@dataclass
class _Step:
    """What the reverse sweep needs of one layer: its weights, σ'(a), σ''(a) and A = ∂a/∂z
    (d1 None: identity activation; A None: no derivative columns)."""

    layer: Dense
    d1: object | None = None
    d2: object | None = None
    A: object | None = None


def _affine(W: np.ndarray, b: np.ndarray, X):
    """W X + b on the value column of the jet X."""
    M = ca.mtimes(ca.DM(W), X)
    return ca.horzcat(M[:, 0] + ca.DM(b), M[:, 1:]) if M.shape[1] > 1 else M + ca.DM(b)


def _activate(L: Dense, M, record: list[_Step] | None):
    """L's activation on the pre-activation jet M (value + n derivative columns);
    ``record``: keep σ', σ'' and A for the reverse sweep."""
    if L.activation == "identity":
        if record is not None:
            record.append(_Step(L))
        return M
    n = M.shape[1] - 1
    order = 2 if record is not None else min(n, 1)
    s, *d = _activation(L.activation, M.shape[0], order).call([M[:, 0]])
    A = M[:, 1:] if n else None
    if record is not None:
        record.append(_Step(L, d[0], d[1], A))
    return s if A is None else ca.horzcat(s, A * ca.repmat(d[0], 1, n))


def _forward(layers: list[Dense], X, record: list[_Step] | None):
    for L in layers:
        X = _activate(L, _affine(L.W, L.b, X), record)
    return X


def _transposed(W: np.ndarray) -> ca.DM:
    """Wᵀ as a constant of its own: its products run down contiguous columns."""
    return ca.DM(np.ascontiguousarray(W.T))


def _reverse(steps: list[_Step], xbar, blocks: list, offset: int):
    """Adjoints back through `steps`, from the adjoint x̄ of their output: each activation
    adds (offset, Aᵀ diag(x̄∘σ'') A) to `blocks` (offset: the decision of A's first column).
    Returns the adjoint of the first step's pre-activation."""
    abar = xbar
    for i in range(len(steps) - 1, -1, -1):
        st = steps[i]
        abar = xbar
        if st.d1 is not None:
            if st.A is not None:
                n = st.A.shape[1]
                blocks.append((offset, ca.mtimes(st.A.T, st.A * ca.repmat(xbar * st.d2, 1, n))))
            abar = xbar * st.d1
        if i > 0:
            xbar = ca.mtimes(_transposed(st.layer.W), abar)
    return abar


# --------------------------------------------------------------------------------------
# the functions
# --------------------------------------------------------------------------------------

@dataclass
class _Pass:
    """One evaluation's forward pass: ŷ, its Jacobian (None for values only) and what the
    exact Hessian's reverse sweep needs."""

    yhat: object
    jac: object | None
    heads: list = field(default_factory=list)  # per head: its steps
    sources: list = field(default_factory=list)  # per source with decisions: (source, steps)


class CondensedProblem:
    """The condensed functions of one problem (MX).

    The parameters are *prepared* once per solve: ``<prefix>_prep(p) -> q`` with
    q = [a₀, p], a₀ = P h_k + c + the parts of stages without decisions (all that does not
    depend on z); ``fgh``, ``f`` and ``dev`` take (z, q).  :func:`structured_functions` and
    :func:`value_functions` compose the two into functions of (z, p).
    """

    def __init__(self, problem: FeedforwardProblem) -> None:
        self.pr = problem
        self.plan = condensed_plan(problem)
        self.n_a = self.plan.c.shape[0]
        self.z = ca.MX.sym("z", problem.n_z)
        self.q = ca.MX.sym("q", self.n_a + problem.n_p)
        self.a0 = self.q[:self.n_a]
        _, self.x_nom, self.tau, self.qw, self.rw = problem.unpack(self.q[self.n_a:])
        self._deviation_map()

    # --- parameters ------------------------------------------------------------------------
    def prep(self, name: str) -> ca.Function:
        """``name(p) -> q``: a₀ = P h_k + c + Σ_{stages without decisions} G_j r_j, then p.

        P_m h_k = W1_m K_m ⋯ K_{k+1} h_k is formed along the chain (K and W1 are constants
        of the mean path's own functions too): once per solve, it needs no matrix of its own."""
        plan, mp = self.plan, self.pr.mean_path
        p = ca.MX.sym("p", self.pr.n_p)
        h_k, x_nom, *_ = self.pr.unpack(p)
        mu, ph = h_k, []
        for m in self.pr.stages:
            mu = ca.mtimes(ca.DM(mp.stages[m - 1].K), mu)
            ph.append(ca.mtimes(ca.DM(mp.stages[m - 1].head[0].W), mu))
        a0 = ca.vertcat(*ph) + ca.DM(plan.c)
        for src in plan.sources:
            if src.dec[1] == src.dec[0]:
                r = _forward(src.layers, self._inputs(src, x_nom, None), None)
                a0 = a0 + ca.vertcat(ca.MX(src.row, 1), ca.mtimes(ca.DM(src.G), r))
        return ca.Function(name, [p], [ca.densify(ca.vertcat(a0, p))], ["p"], ["q"])

    def _inputs(self, src: _Source, x_nom, z, jet: bool = False):
        """Stage j's normalised inputs (``z`` None: at no adjustment; `jet`: with ∂/∂z_i of
        the stage's own decisions as further columns)."""
        pr = self.pr
        w = pr.mean_path.stages[src.stage - 1]
        x = x_nom[pr.stages.index(src.stage)]
        dx = []
        if z is not None:
            for i in range(*src.dec):
                e = np.array(pr.decisions[i].step)
                x = x + ca.DM(e) * z[i]
                dx.append(ca.DM(e / w.x_std))
        xn = (x - ca.DM(w.x_mean)) / ca.DM(w.x_std)
        return ca.horzcat(xn, *dx) if jet and dx else xn

    def _deviation_map(self) -> None:
        """d = S ŷ + e (ŷ: the heads' normalised outputs, stacked): S carries ±σ_y, e the
        offsets μ_m − μ_src, or μ_m − τ."""
        pr, mp = self.pr, self.pr.mean_path
        q_off, off = {}, 0
        for m in pr.stages:
            q_off[m] = off
            off += mp.stages[m - 1].n_qualities
        S = np.zeros((pr.n_q, off))
        e = []
        for jq, qt in enumerate(pr.qualities):
            st = mp.stages[qt.stage - 1]
            S[jq, q_off[qt.stage] + qt.index] = st.y_std[qt.index]
            mu = float(st.y_mean[qt.index])
            if qt.target_is_expression:
                src = mp.stages[qt.tracked_stage - 1]
                i = pr.schema.stage(qt.tracked_stage).quality_names.index(qt.target.quality)
                S[jq, q_off[qt.tracked_stage] + i] -= src.y_std[i]
                e.append(ca.MX(mu - float(src.y_mean[i])))
            else:
                e.append(mu - self.tau[jq])
        self.S = ca.sparsify(ca.DM(S))
        self.e = ca.vertcat(*e) if e else ca.MX(0, 1)
        self.wq = self.qw / ca.DM([qt.scale**2 for qt in pr.qualities]) if pr.n_q else ca.MX(0, 1)

    # --- the mean path, condensed ----------------------------------------------------------
    def _forward(self, order: int) -> _Pass:
        """The forward pass: `order` 0 values only, 1 with first derivatives, 2 also
        recording for the exact Hessian's reverse sweep."""
        plan, nz = self.plan, self.pr.n_z
        out = _Pass(None, None)
        contrib = []  # (source, G_j R_j): the value and the stage's derivative columns
        for src in plan.sources:
            if src.dec[1] == src.dec[0]:
                continue  # in a₀
            steps: list[_Step] | None = [] if order == 2 else None
            R = _forward(src.layers, self._inputs(src, self.x_nom, self.z, order > 0), steps)
            contrib.append((src, ca.mtimes(ca.DM(src.G), R)))
            out.sources.append((src, steps))
        ys, jac = [], []
        for hd in plan.heads:
            a, b = hd.rows
            v, cols = self.a0[a:b], []
            for src, M in contrib:
                if src.row <= a:  # stage j ≤ m
                    v = v + M[a - src.row: b - src.row, 0]
                    if order:
                        cols.append(M[a - src.row: b - src.row, 1:])
            # the first layer's affine part is in P, G and c: its activation only
            steps = [] if order == 2 else None
            X = _activate(hd.layers[0], ca.horzcat(v, *cols) if cols else v, steps)
            Y = _forward(hd.layers[1:], X, steps)
            out.heads.append(steps)
            ys.append(Y[:, 0])
            if order:
                J = Y[:, 1:]
                jac.append(ca.horzcat(J, ca.MX(Y.shape[0], nz - hd.nz)) if nz > hd.nz else J)
        out.yhat = ca.vertcat(*ys)
        out.jac = ca.vertcat(*jac) if order else None
        return out

    def deviations(self, yhat):
        return ca.mtimes(self.S, yhat) + self.e

    def objective(self, d):
        return ca.sum1(self.rw * self.z**2) + ca.sum1(self.wq * d**2)

    # --- functions of (z, q) ---------------------------------------------------------------
    def value_functions(self, prefix: str) -> list[ca.Function]:
        """``<prefix>_f(z, q) -> f`` and ``<prefix>_dev(z, q) -> d`` (physical deviations)."""
        d = self.deviations(self._forward(0).yhat)
        z, q = self.z, self.q
        return [ca.Function(f"{prefix}_f", [z, q], [self.objective(d)], ["z", "q"], ["f"]),
                ca.Function(f"{prefix}_dev", [z, q], [ca.densify(d)], ["z", "q"], ["d"])]

    def fgh(self, name: str, hessian: str) -> ca.Function:
        """``name(z, q) -> (f, ∇f, H)``, H exact or Gauss-Newton (`hessian`); dense outputs,
        H column-major n_z × n_z."""
        if hessian not in HESSIANS:
            raise ValueError(f"hessian must be one of {HESSIANS}, got {hessian!r}")
        z, q, nz = self.z, self.q, self.pr.n_z
        fw = self._forward((2 if hessian == "exact" else 1) if nz else 0)
        d = self.deviations(fw.yhat)
        f = self.objective(d)
        if nz == 0:
            return ca.Function(name, [z, q], [f, ca.MX(0, 1), ca.MX(0, 0)], ["z", "q"],
                               ["f", "g", "H"])
        J = ca.mtimes(self.S, fw.jac)  # n_q × n_z
        wd = self.wq * d
        g = 2 * ca.mtimes(J.T, wd) + 2 * self.rw * z
        H = 2 * ca.mtimes(J.T, J * ca.repmat(self.wq, 1, nz)) + ca.diag(2 * self.rw)
        if hessian == "exact":
            H = H + self._curvature(2 * wd, fw)
        H = 0.5 * (H + H.T)  # exactly symmetric
        return ca.Function(name, [z, q], [f, ca.densify(g), ca.densify(H)],
                           ["z", "q"], ["f", "g", "H"])

    def _curvature(self, lam, fw: _Pass):
        """∇²(λᵀ d) for fixed λ by the reverse sweep (module docstring): through the heads,
        to the stacked pre-activations (ā), through G_jᵀ to each source and its encoder."""
        plan, nz = self.plan, self.pr.n_z
        ybar = ca.mtimes(self.S.T, lam)
        blocks: list = []
        abar, q0 = [], 0
        for hd, steps in zip(plan.heads, fw.heads, strict=True):
            nq = hd.layers[-1].W.shape[0]
            abar.append(_reverse(steps, ybar[q0:q0 + nq], blocks, 0))
            q0 += nq
        abar = ca.vertcat(*abar)
        for src, steps in fw.sources:
            if steps:
                rho = ca.mtimes(_transposed(src.G), abar[src.row:])
                _reverse(steps, rho, blocks, src.dec[0])
        H = ca.MX(nz, nz)
        for off, B in blocks:
            n = B.shape[0]
            H = H + ca.diagcat(ca.MX(off, off), B, ca.MX(nz - off - n, nz - off - n))
        return H

    # --- functions of (z, p) ---------------------------------------------------------------
    def composed(self, fn: ca.Function, name: str, prep: ca.Function | None = None) -> ca.Function:
        """`fn`(z, q) as a function of (z, p): fn(z, prep(p))."""
        prep = prep or self.prep("prep")
        z = ca.MX.sym("z", self.pr.n_z)
        p = ca.MX.sym("p", self.pr.n_p)
        return ca.Function(name, [z, p], fn.call([z, prep(p)]), ["z", "p"], fn.name_out())


def prepared_size(problem: FeedforwardProblem) -> int:
    """Length of the prepared parameter vector q = [a₀, p] of `problem`."""
    mp = problem.mean_path
    return sum(mp.stages[m - 1].head[0].W.shape[0] for m in problem.stages) + problem.n_p


def structured_functions(problem: FeedforwardProblem, prefix: str,
                         hessian: str = "exact", *, name: str | None = None) -> list[ca.Function]:
    """``<prefix>_fgh(z, p) -> (f, ∇f, H)`` (or ``name``) in condensed form (dense outputs;
    H column-major n_z × n_z): H = ∇²f (``hessian="exact"``) or the Gauss-Newton matrix
    (``"gauss_newton"``); the parameters prepared inside, one function of (z, p)."""
    cp = CondensedProblem(problem)
    name = name or f"{prefix}_fgh"
    return [cp.composed(cp.fgh(f"{name}_q", hessian), name)]


def value_functions(problem: FeedforwardProblem, prefix: str) -> list[ca.Function]:
    """``<prefix>_f(z, p) -> f`` and ``<prefix>_dev(z, p) -> d`` (physical deviations) in
    condensed form, the parameters prepared inside."""
    cp = CondensedProblem(problem)
    prep = cp.prep("prep")
    return [cp.composed(fn, fn.name(), prep) for fn in cp.value_functions(prefix)]
