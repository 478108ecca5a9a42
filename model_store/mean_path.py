"""The mean path of a stage-propagation model, as plain arrays and as CasADi functions.

With ε = 0 (the paper's approximation for control) a trained SDK reduces to, per stage k::

    x̄_k   = (X_k − x_mean_k) / x_std_k                     (normalisation)
    μ_k   = enc_k(x̄_k) + K_k μ_{k−1}                       (K_1 = 0: stage 1 starts the chain)
    Y_k   = head_k(μ_k) · y_std_k + y_mean_k               (quality head, physical units)

where ``enc_k`` (the encoder's mean output μ̂_k) and ``head_k`` are small MLPs.  A linear
stream-of-variation model is the same structure with one linear layer each, so every bundle
kind exposes this one mean path.  This module is torch-free: weights are numpy arrays, and the
CasADi functions are built natively from them (no libtorch at run time).

Stage indices here are 0-based (``stages[0]`` is stage 1 on the wire).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["ACTIVATIONS", "Dense", "MeanPath", "MeanPathFunctions", "StageWeights", "random_mean_path"]

# name -> (numpy, casadi) implementations; smooth ones are preferred for IPOPT/Newton.
ACTIVATIONS = {
    "identity": (lambda z: z, lambda z: z),
    "tanh": (np.tanh, ca.tanh),
    "relu": (lambda z: np.maximum(z, 0.0), lambda z: ca.fmax(z, 0)),
    "elu": (lambda z: np.where(z > 0, z, np.expm1(np.minimum(z, 0))),
            lambda z: ca.if_else(z > 0, z, ca.exp(z) - 1)),
    "softplus": (lambda z: np.logaddexp(0.0, z), lambda z: ca.log1p(ca.exp(-ca.fabs(z))) + ca.fmax(z, 0)),
    "silu": (lambda z: z / (1 + np.exp(-z)), lambda z: z / (1 + ca.exp(-z))),
    "sigmoid": (lambda z: 1 / (1 + np.exp(-z)), lambda z: 1 / (1 + ca.exp(-z))),
}


@dataclass(frozen=True)
class Dense:
    """One affine layer y = W z + b followed by `activation` (W: out × in)."""

    W: np.ndarray
    b: np.ndarray
    activation: str = "identity"

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}; known: {sorted(ACTIVATIONS)}")
        if self.W.ndim != 2 or self.b.shape != (self.W.shape[0],):
            raise ValueError(f"layer shapes W{self.W.shape} b{self.b.shape} do not match")


def _mlp_np(layers: list[Dense], z: np.ndarray) -> np.ndarray:
    for L in layers:
        z = ACTIVATIONS[L.activation][0](L.W @ z + L.b)
    return z


def _mlp_ca(layers: list[Dense], z):
    for L in layers:
        z = ACTIVATIONS[L.activation][1](ca.mtimes(ca.DM(L.W), z) + ca.DM(L.b))
    return z


@dataclass(frozen=True)
class StageWeights:
    """Mean-path weights of one stage.  `K` is None for stage 1 (d_k × d_{k−1} otherwise)."""

    encoder: list[Dense]
    head: list[Dense]
    K: np.ndarray | None
    x_mean: np.ndarray
    x_std: np.ndarray
    y_mean: np.ndarray
    y_std: np.ndarray

    @property
    def n_inputs(self) -> int:
        return self.encoder[0].W.shape[1]

    @property
    def latent_dim(self) -> int:
        return self.encoder[-1].W.shape[0]

    @property
    def n_qualities(self) -> int:
        return self.head[-1].W.shape[0]


@dataclass(frozen=True)
class MeanPathFunctions:
    """CasADi functions in physical units.

    ``propagate[0](x_1) -> h_1``; ``propagate[k](h_k, x_{k+1}) -> h_{k+1}`` for k ≥ 1;
    ``predict[k](h_{k+1}) -> y_{k+1}``.
    """

    propagate: list[ca.Function]
    predict: list[ca.Function]


@dataclass(frozen=True)
class MeanPath:
    stages: list[StageWeights]
    _fns: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        for k, st in enumerate(self.stages):
            if k == 0 and st.K is not None:
                raise ValueError("stage 1 has no upstream: its K must be None")
            if k > 0:
                want = (st.latent_dim, self.stages[k - 1].latent_dim)
                if st.K is None or st.K.shape != want:
                    got = None if st.K is None else st.K.shape
                    raise ValueError(f"stage {k + 1}: K has shape {got}, expected {want}")
            if st.head[0].W.shape[1] != st.latent_dim:
                raise ValueError(f"stage {k + 1}: head input does not match latent dim")
            for name, n in (("x", st.n_inputs), ("y", st.n_qualities)):
                for part in ("mean", "std"):
                    a = getattr(st, f"{name}_{part}")
                    if a.shape != (n,):
                        raise ValueError(f"stage {k + 1}: {name}_{part} has shape {a.shape}, expected ({n},)")

    @property
    def n_stages(self) -> int:
        return len(self.stages)

    # --- numpy evaluation (reference; also what the tests compare against) ------------
    def propagate_np(self, k: int, h_prev: np.ndarray | None, x: np.ndarray) -> np.ndarray:
        st = self.stages[k]
        h = _mlp_np(st.encoder, (np.asarray(x, float) - st.x_mean) / st.x_std)
        if k > 0:
            h = h + st.K @ np.asarray(h_prev, float)
        return h

    def predict_np(self, k: int, h: np.ndarray) -> np.ndarray:
        st = self.stages[k]
        return _mlp_np(st.head, np.asarray(h, float)) * st.y_std + st.y_mean

    # --- CasADi ---------------------------------------------------------------------------
    def casadi_functions(self, sym=ca.SX) -> MeanPathFunctions:
        """Build (once per symbol type) the mean path's functions, natively from the weights.
        Shared: use them symbolically (to build other functions); a thread that evaluates
        needs its own (:meth:`build_casadi_functions`)."""
        if sym not in self._fns:
            self._fns[sym] = self.build_casadi_functions(sym)
        return self._fns[sym]

    def build_casadi_functions(self, sym=ca.SX) -> MeanPathFunctions:
        """Build new functions with symbols of type `sym` (``ca.SX`` or ``ca.MX``).

        SX is fastest to evaluate and differentiate; MX keeps each weight matrix as one
        constant, which makes a far smaller serialized file (what bundles store).
        """
        prop, pred = [], []
        for k, st in enumerate(self.stages):
            x = sym.sym("x", st.n_inputs)
            xn = (x - ca.DM(st.x_mean)) / ca.DM(st.x_std)
            mu = _mlp_ca(st.encoder, xn)
            if k == 0:
                prop.append(ca.Function(f"propagate_{k + 1}", [x], [mu], ["x"], ["h"]))
            else:
                hp = sym.sym("h_prev", self.stages[k - 1].latent_dim)
                mu = mu + ca.mtimes(ca.DM(st.K), hp)
                prop.append(ca.Function(f"propagate_{k + 1}", [hp, x], [mu], ["h_prev", "x"], ["h"]))
            h = sym.sym("h", st.latent_dim)
            y = _mlp_ca(st.head, h) * ca.DM(st.y_std) + ca.DM(st.y_mean)
            pred.append(ca.Function(f"predict_{k + 1}", [h], [y], ["h"], ["y"]))
        return MeanPathFunctions(prop, pred)

    # --- storage: one .npz of named arrays + activation names ------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {"n_stages": np.array(self.n_stages)}
        for k, st in enumerate(self.stages):
            p = f"stage{k}"
            for part in ("encoder", "head"):
                layers = getattr(st, part)
                out[f"{p}/{part}/n"] = np.array(len(layers))
                for j, L in enumerate(layers):
                    out[f"{p}/{part}/{j}/W"] = L.W
                    out[f"{p}/{part}/{j}/b"] = L.b
                    out[f"{p}/{part}/{j}/activation"] = np.array(L.activation)
            if st.K is not None:
                out[f"{p}/K"] = st.K
            for a in ("x_mean", "x_std", "y_mean", "y_std"):
                out[f"{p}/{a}"] = getattr(st, a)
        return out

    @classmethod
    def from_arrays(cls, arr: dict[str, np.ndarray]) -> MeanPath:
        try:
            stages = []
            for k in range(int(arr["n_stages"])):
                p = f"stage{k}"
                parts = {}
                for part in ("encoder", "head"):
                    parts[part] = [
                        Dense(np.asarray(arr[f"{p}/{part}/{j}/W"], float),
                              np.asarray(arr[f"{p}/{part}/{j}/b"], float),
                              str(arr[f"{p}/{part}/{j}/activation"]))
                        for j in range(int(arr[f"{p}/{part}/n"]))
                    ]
                K = np.asarray(arr[f"{p}/K"], float) if f"{p}/K" in arr else None
                stats = {a: np.asarray(arr[f"{p}/{a}"], float) for a in ("x_mean", "x_std", "y_mean", "y_std")}
                stages.append(StageWeights(parts["encoder"], parts["head"], K, **stats))
        except KeyError as e:
            raise ValueError(f"mean-path weights are incomplete: missing array {e}") from None
        return cls(stages)

    def save(self, path: str | Path) -> None:
        with open(path, "wb") as f:
            np.savez(f, **self.to_arrays())

    @classmethod
    def load(cls, path: str | Path) -> MeanPath:
        with np.load(path, allow_pickle=False) as z:
            return cls.from_arrays({k: z[k] for k in z.files})


def random_mean_path(
    schema,
    *,
    latent_dim: int | list[int] = 8,
    hidden: int = 16,
    activation: str = "tanh",
    seed: int = 0,
) -> MeanPath:
    """A randomly initialised mean path that fits `schema` (a StageSchema): for toy bundles
    in tests and demos, not a model of anything.

    Normalisation centres each variable on the middle of its physical range with one sixth
    of the range as scale, so the schema's nominal operating point is sensible.
    """
    rng = np.random.default_rng(seed)
    dims = [latent_dim] * schema.n_stages if isinstance(latent_dim, int) else list(latent_dim)
    if len(dims) != schema.n_stages:
        raise ValueError(f"latent_dim has {len(dims)} entries, the schema has {schema.n_stages} stages")

    def layer(n_out: int, n_in: int, act: str) -> Dense:
        return Dense(rng.normal(0, 1 / np.sqrt(n_in), (n_out, n_in)), rng.normal(0, 0.1, n_out), act)

    def stats(variables) -> tuple[np.ndarray, np.ndarray]:
        r = np.array([v.physical_range for v in variables], float)
        return r.mean(axis=1), (r[:, 1] - r[:, 0]) / 6

    stages = []
    for k, st in enumerate(schema.stages):
        d, p, q = dims[k], len(st.inputs), len(st.qualities)
        xm, xs = stats(st.inputs)
        ym, ys = stats(st.qualities)
        K = None if k == 0 else rng.normal(0, 0.5 / np.sqrt(dims[k - 1]), (d, dims[k - 1]))
        stages.append(StageWeights(
            encoder=[layer(hidden, p, activation), layer(d, hidden, "identity")],
            head=[layer(hidden, d, activation), layer(q, hidden, "identity")],
            K=K, x_mean=xm, x_std=xs, y_mean=ym, y_std=ys,
        ))
    return MeanPath(stages)
