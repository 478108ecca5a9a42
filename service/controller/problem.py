"""The paper's feed-forward OCP (Eq. quality_control_formulation, ε = 0) as pure functions.

For a product that has passed stage k with latent mean h_k, plan the adjustments ΔX_l of the
controllable inputs of the downstream stages l = k+1 .. k+H::

    min_z   Σ_{ls,j} q_lj ((y_lj(z) − τ_lj) / σ_j)²  +  Σ_i r_i z_i²        z_i = ΔX_i / s_i
    s.t.    h_l = f_l(h_{ls−1}, X_nom,ls + ΔX_l),   y_l = MLP_l(h_l)
            lo ≤ z ≤ hi        (max_delta ∩ absolute bounds around nominal ∩ rate limits)

G_l is the identity plus the bundle's input coupling: measured inputs that follow a set point
in steady state (R2R: the torque u_k that holds t_k_sp) move with the command.
Targets τ are the product's nominal-operation prediction (``nominal``), or another quality of
the same product (``track``): known (a parameter) when that quality is at stage ≤ k, else the
model's prediction under the planned commands (an expression of z).

The NLP parameters p = [h_k, X_nom of every stage in the horizon (all inputs, physical units),
τ (physical units), q, r] make one built problem serve every product; only the structure
(k, H, target kinds, scales) is fixed.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from koopline.model_store.mean_path import MeanPath
from koopline.model_store.schema import QualityTarget, StageSchema

__all__ = ["Decision", "FeedforwardProblem", "QualityTerm"]


@dataclass(frozen=True)
class Decision:
    """One decision variable: controllable input ``name`` of stage ``stage`` (1-based)."""

    stage: int
    name: str
    index: int  # position among the stage's inputs
    scale: float  # s_i, in the input's unit: z = ΔX / s
    bounds: tuple[float, float]  # absolute admissible set-point range, input's unit
    max_delta: float | None  # |ΔX| limit, input's unit
    rate_limit: float | None  # |ΔX − previous ΔX| limit, input's unit
    step: tuple[float, ...]  # change of all the stage's inputs per unit z (scale × coupling column)


@dataclass(frozen=True)
class QualityTerm:
    """One quality deviation term of the objective."""

    stage: int
    name: str
    index: int  # position among the stage's qualities
    scale: float  # σ_j, in the quality's unit
    target: QualityTarget
    tracked_stage: int | None  # 1-based stage of the tracked quality (track targets)
    target_is_expression: bool  # tracked quality lies inside the horizon: τ depends on z


class FeedforwardProblem:
    """The OCP at stage ``k`` (1-based, 1 ≤ k < N) with horizon ``horizon`` stages."""

    def __init__(
        self,
        mean_path: MeanPath,
        schema: StageSchema,
        k: int,
        horizon: int,
        targets: dict[str, QualityTarget],
        rate_limits: dict[str, float],
        input_coupling: list[dict[str, dict[str, float]]] | None = None,
    ) -> None:
        n = schema.n_stages
        if not 1 <= k < n:
            raise ValueError(f"an OCP needs a downstream stage: k={k} is not in 1..{n - 1}")
        if horizon < 1:
            raise ValueError("horizon must be ≥ 1")
        self.mean_path, self.schema, self.k = mean_path, schema, k
        self.stages = list(range(k + 1, min(n, k + horizon) + 1))
        self.decisions: list[Decision] = []
        self.qualities: list[QualityTerm] = []
        for ls in self.stages:
            st, w = schema.stage(ls), mean_path.stages[ls - 1]
            for i, inp in enumerate(st.inputs):
                if inp.controllable:
                    scale = inp.max_delta if inp.max_delta is not None else float(w.x_std[i])
                    # how stage ls's inputs move per unit command of this one: itself, plus
                    # the measured inputs that follow it (the bundle's input coupling)
                    direction = np.zeros(len(st.inputs))
                    direction[i] = 1.0
                    if input_coupling:
                        for dep, gains in input_coupling[ls - 1].items():
                            if inp.name in gains:
                                direction[st.input_names.index(dep)] = float(gains[inp.name])
                    self.decisions.append(Decision(
                        ls, inp.name, i, float(scale), inp.bounds, inp.max_delta,
                        rate_limits.get(inp.name, inp.rate_limit), tuple(direction * scale)))
            for j, q in enumerate(st.qualities):
                tgt = targets.get(q.name, q.target)
                ts = None
                if tgt.kind == "track":
                    ts = schema.stage_of(tgt.quality)
                    if ts >= ls or tgt.quality not in schema.stage(ts).quality_names:
                        raise ValueError(
                            f"target of {q.name}: tracked {tgt.quality!r} is not a quality upstream of stage {ls}")
                self.qualities.append(QualityTerm(
                    ls, q.name, j, float(w.y_std[j]), tgt, ts, ts is not None and ts > k))
        # parameter layout
        self.latent_dim = mean_path.stages[k - 1].latent_dim
        self.n_inputs = [mean_path.stages[ls - 1].n_inputs for ls in self.stages]
        self.n_z = len(self.decisions)
        self.n_q = len(self.qualities)
        self.n_p = self.latent_dim + sum(self.n_inputs) + 2 * self.n_q + self.n_z
        self.scales = np.array([d.scale for d in self.decisions])  # s_i, input units
        self.scales.setflags(write=False)
        # absolute admissible set points of the decisions, inputs' units
        self.bounds_lo = np.array([d.bounds[0] for d in self.decisions], float)
        self.bounds_hi = np.array([d.bounds[1] for d in self.decisions], float)
        self.bounds_lo.setflags(write=False)
        self.bounds_hi.setflags(write=False)

    # --- structure, for cache keys -------------------------------------------------------
    def structure(self) -> dict:
        """Everything that shapes the generated code, as plain data (hashed into the cache key)."""
        return {
            "k": self.k,
            "stages": self.stages,
            "decisions": [[d.stage, d.name, d.scale, list(d.step)] for d in self.decisions],
            "qualities": [[q.stage, q.name, q.scale, q.target.kind, q.target.quality]
                          for q in self.qualities],
        }

    # --- parameters ------------------------------------------------------------------------
    def pack(self, h_k: np.ndarray, nominal: list[np.ndarray], targets: np.ndarray,
             q: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Parameter vector from h_k, per-stage nominal input vectors, τ, q and r."""
        return np.concatenate([h_k, *nominal, targets, q, r]).astype(float)

    def unpack(self, p):
        """The inverse of :meth:`pack` on a symbolic (or numeric) parameter vector:
        ``(h_k, [nominal inputs per horizon stage], τ, q, r)``."""
        off = self.latent_dim
        h = p[:off]
        x_nom = []
        for n_in in self.n_inputs:
            x_nom.append(p[off: off + n_in])
            off += n_in
        tau = p[off: off + self.n_q]
        qw = p[off + self.n_q: off + 2 * self.n_q]
        rw = p[off + 2 * self.n_q:]
        return h, x_nom, tau, qw, rw

    # --- the formulation, for any CasADi symbol type ----------------------------------------
    def expressions(self, sym=ca.MX):
        """Symbols z, p and expressions (objective f, deviation vector d in physical units).

        The mean-path functions are built in ``sym`` too: with MX each layer stays one dense
        matrix product, so the generated code (and its derivatives) are loops over the
        weights rather than ~10⁵ scalar statements (a second, not minutes, of gcc, and a
        faster library).
        """
        fns = self.mean_path.casadi_functions(sym)
        z = sym.sym("z", self.n_z)
        p = sym.sym("p", self.n_p)
        h, x_nom, tau, qw, rw = self.unpack(p)
        ys = []
        for pos, ls in enumerate(self.stages):
            x = x_nom[pos]
            for i, d in enumerate(self.decisions):
                if d.stage == ls:
                    x = x + ca.DM(d.step) * z[i]
            h = fns.propagate[ls - 1](h, x)
            ys.append(fns.predict[ls - 1](h))
        devs = []
        for j, qt in enumerate(self.qualities):
            y = ys[self.stages.index(qt.stage)][qt.index]
            if qt.target_is_expression:
                src_stage = qt.tracked_stage
                src_idx = self.schema.stage(src_stage).quality_names.index(qt.target.quality)
                target = ys[self.stages.index(src_stage)][src_idx]
            else:
                target = tau[j]
            devs.append(y - target)
        d = ca.vertcat(*devs)
        scale_y = ca.DM([qt.scale for qt in self.qualities])
        f = ca.sum1(qw * (d / scale_y) ** 2) + ca.sum1(rw * z**2)
        return z, p, f, d

    def ad_functions(self, prefix: str) -> list[ca.Function]:
        """``<prefix>_fgh`` by generic AD (the reference), then :meth:`value_functions`."""
        z, p, f, _ = self.expressions(ca.MX)
        g = ca.gradient(f, z)
        H = ca.jacobian(g, z)
        return [ca.Function(f"{prefix}_fgh", [z, p], [f, ca.densify(g), ca.densify(H)],
                            ["z", "p"], ["f", "g", "H"]), *self.value_functions(prefix)]

    def value_functions(self, prefix: str) -> list[ca.Function]:
        """``<prefix>_f(z,p) -> f`` and ``<prefix>_dev(z,p) -> d`` (physical deviations)."""
        z, p, f, d = self.expressions(ca.MX)
        return [ca.Function(f"{prefix}_f", [z, p], [f], ["z", "p"], ["f"]),
                ca.Function(f"{prefix}_dev", [z, p], [ca.densify(d)], ["z", "p"], ["d"])]

    # --- bounds ----------------------------------------------------------------------------
    def delta_bounds(self, nominal: dict[int, np.ndarray],
                     previous: dict[int, dict[str, float]] | None) -> tuple[np.ndarray, np.ndarray]:
        """Box [lo, hi] on ΔX (physical units): max_delta ∩ (bounds − nominal) ∩ rate limits.

        ``nominal[ls]`` is stage ls's input vector; ``previous`` the last commanded ΔX per stage.
        lo > hi somewhere means the problem is infeasible.
        """
        lo = np.empty(self.n_z)
        hi = np.empty(self.n_z)
        for i, d in enumerate(self.decisions):
            x0 = nominal[d.stage][d.index]
            a, b = d.bounds[0] - x0, d.bounds[1] - x0
            if d.max_delta is not None:
                a, b = max(a, -d.max_delta), min(b, d.max_delta)
            if d.rate_limit is not None and previous and d.name in previous.get(d.stage, {}):
                prev = float(previous[d.stage][d.name])
                a, b = max(a, prev - d.rate_limit), min(b, prev + d.rate_limit)
            lo[i], hi[i] = a, b
        return lo, hi

