"""The stochastic deep Koopman (SDK) model of quality propagation (paper section II-A).

Per stage k (0-based here, 1-based in the paper):

* VAE encoder φ_k: normalised X_k → (μ̂_k, ln σ̂_k); decoder ψ_k: Ĥ_k → X̃_k (reconstruction
  regulariser only); quality head MLP_k: H_k → Ỹ_k.
* Koopman propagation ``μ_k = μ̂_k + K^μ_{k−1} μ_{k−1}``, ``ln σ_k = ln σ̂_k + K^σ_{k−1} ln σ_{k−1}``
  (stage 1 starts the chain: μ_1 = μ̂_1, ln σ_1 = ln σ̂_1); ``H_k = μ_k + ε σ_k``, ε ~ N(0, I).
* Loss ``Σ_k ρ_k L_pred,k + θ_k L_recon,k + ω_k L_KLD,k`` with L_pred and L_recon the mean
  squared-error norms on normalised data and L_KLD = KL(N(μ̂_k, σ̂_k²) ‖ N(0, I)).

Optionally (``linear_skip``, on in the R2R reference settings) each encoder mean and head gets a
linear path, ``μ̂_k = S_k x̄_k + MLP(x̄_k)`` and ``Ỹ_k = T_k H_k + MLP(H_k)``, so the SDK contains
the linear stream-of-variation model; it exports exactly as a plain Dense chain
(:func:`with_linear_skip`).

Inputs and qualities are normalised with training statistics computed in float64 (pitch
lengths are ≈1e5 µm with deviations of tens of µm) and stored in the model.  The mean path
(ε = 0) exports to :class:`model_store.mean_path.MeanPath`, which the controller uses.
"""

from __future__ import annotations

import io
import json
import logging
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from koopline.model_store.dataset import LineDataset
from koopline.model_store.mean_path import Dense, MeanPath, StageWeights
from koopline.model_store.schema import StageSchema
from pydantic import BaseModel, ConfigDict, Field, model_validator
from torch import nn

__all__ = ["LatentState", "Normaliser", "SDKConfig", "SDKRegressor", "export_bundle", "load_from_bundle",
           "with_linear_skip"]

log = logging.getLogger(__name__)

_TORCH_ACT = {"tanh": nn.Tanh, "silu": nn.SiLU, "elu": nn.ELU, "relu": nn.ReLU,
              "sigmoid": nn.Sigmoid, "softplus": nn.Softplus}


# activations with act(z) − act(−z) = z: a linear skip path is carried exactly through them
_ODD_IDENTITY = frozenset({"silu", "relu"})


class SDKConfig(BaseModel):
    """Architecture and training settings.  Defaults are the paper's R2R settings where it
    gives them (latent 40, θ = 0.01, ω = 5e-7, ρ = 1 for stage 1 and 10 downstream)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    latent_dim: int | list[int] = Field(default=40, description="d_k per stage (or one for all)")
    hidden: int = Field(default=64, ge=1, description="units per hidden layer (encoder/decoder/head)")
    encoder_layers: int = Field(default=2, ge=1, description="hidden layers of φ_k and ψ_k")
    head_layers: int = Field(default=1, ge=1, description="hidden layers of MLP_k")
    activation: Literal["tanh", "silu", "elu", "softplus", "sigmoid", "relu"] = Field(
        default="silu", description="smooth by default: the controller differentiates the mean path")
    linear_skip: bool = Field(
        default=False, description="add a linear path to each encoder mean and head "
        "(μ̂ = S x̄ + MLP(x̄), Ỹ = T H + MLP(H)), so the SDK contains the linear SoV model; "
        "needs an odd-part-identity activation (silu or relu) to export exactly")
    rho: list[float] | None = Field(default=None, description="ρ_k; default 1 then 10 downstream")
    theta: float | list[float] = 0.01
    omega: float | list[float] = 5e-7
    training: Literal["end_to_end", "two_step"] = "end_to_end"
    optimizer: Literal["adam", "sgd"] = Field(
        default="adam", description="the paper used SGD; Adam reaches the same loss in fewer epochs")
    lr: float = Field(default=2e-3, gt=0)
    momentum: float = Field(default=0.9, ge=0, lt=1, description="SGD momentum")
    weight_decay: float = Field(default=0.0, ge=0)
    batch_size: int = Field(default=256, ge=1)
    max_epochs: int = Field(default=400, ge=1)
    patience: int = Field(default=40, ge=1, description="epochs without validation gain before stopping")
    val_fraction: float = Field(default=0.1, gt=0, lt=0.5, description="shuffled validation split")
    init_log_sigma: float = Field(
        default=-3.0, description="initial ln σ̂ (encoder output bias): starts with little "
        "sampling noise so the heads learn before the VAE spreads the latent")
    lr_decay: float = Field(default=0.5, gt=0, le=1, description="LR factor on a validation plateau")
    seed: int = 0
    threads: int | None = Field(
        default=1, ge=1, description="torch CPU threads; 1 is fastest for these small networks "
        "(more threads only add contention); None: torch's default")
    progress: bool | None = None  # None: a bar only on a terminal

    @model_validator(mode="after")
    def _positive_dims(self) -> SDKConfig:
        dims = [self.latent_dim] if isinstance(self.latent_dim, int) else self.latent_dim
        if not dims or min(dims) < 1:
            raise ValueError("latent_dim must be ≥ 1")
        if self.linear_skip and self.activation not in _ODD_IDENTITY:
            raise ValueError(f"linear_skip needs activation in {sorted(_ODD_IDENTITY)} (exact export "
                             f"to the mean path), not {self.activation!r}")
        return self

    def per_stage(self, n: int) -> dict[str, list]:
        def expand(v, name, default=None):
            if v is None:
                v = default
            v = [v] * n if isinstance(v, (int, float)) else list(v)
            if len(v) != n:
                raise ValueError(f"{name} has {len(v)} entries, the line has {n} stages")
            return v

        return {
            "latent_dim": expand(self.latent_dim, "latent_dim"),
            "rho": expand(self.rho, "rho", [1.0] + [10.0] * (n - 1)),
            "theta": expand(self.theta, "theta"),
            "omega": expand(self.omega, "omega"),
        }


@dataclass(frozen=True)
class Normaliser:
    """Per-stage affine normalisation (float64 statistics of the training data)."""

    x_mean: list[np.ndarray]
    x_std: list[np.ndarray]
    y_mean: list[np.ndarray]
    y_std: list[np.ndarray]

    @classmethod
    def fit(cls, X: list[np.ndarray], Y: list[np.ndarray]) -> Normaliser:
        def std(a):
            s = a.std(axis=0)
            # a constant column carries no information: scale 1 keeps it finite
            return np.where(s > 1e-12 * np.maximum(1.0, np.abs(a.mean(axis=0))), s, 1.0)

        return cls([x.mean(axis=0) for x in X], [std(x) for x in X],
                   [y.mean(axis=0) for y in Y], [std(y) for y in Y])

    def x(self, X: list[np.ndarray]) -> list[np.ndarray]:
        return [(np.asarray(x, np.float64) - m) / s for x, m, s in zip(X, self.x_mean, self.x_std, strict=True)]

    def y(self, Y: list[np.ndarray]) -> list[np.ndarray]:
        return [(np.asarray(y, np.float64) - m) / s for y, m, s in zip(Y, self.y_mean, self.y_std, strict=True)]

    def y_inv(self, Yn: list[np.ndarray]) -> list[np.ndarray]:
        return [np.asarray(y, np.float64) * s + m for y, m, s in zip(Yn, self.y_mean, self.y_std, strict=True)]


@dataclass(frozen=True)
class LatentState:
    """The quality indicator H_k ~ N(mu, sigma²) of each product after one stage: (n, d_k)."""

    mu: np.ndarray
    sigma: np.ndarray


def with_linear_skip(layers: list[Dense], S: np.ndarray) -> list[Dense]:
    """The Dense chain computing ``chain(z) + S z`` exactly (S: out × in).

    A vector c (z itself, or S z when the output is narrower than the input) is carried
    through every hidden layer as the pair (act(c), act(−c)) and recovered as their
    difference, which is c for activations with act(c) − act(−c) = c (silu:
    c·σ(c) + c·σ(−c) = c; relu).  Each hidden layer grows by 2·min(in, out) units.
    """
    if len(layers) < 2:
        return [Dense(layers[0].W + S, layers[0].b.copy(), layers[0].activation)]
    acts = {L.activation for L in layers[:-1]}
    if not acts <= _ODD_IDENTITY or layers[-1].activation != "identity":
        raise ValueError(f"a linear skip can be carried only through {sorted(_ODD_IDENTITY)} "
                         f"hidden layers into an identity output, not {[L.activation for L in layers]}")
    n_in, n_out = layers[0].W.shape[1], layers[-1].W.shape[0]
    if S.shape != (n_out, n_in):
        raise ValueError(f"skip matrix {S.shape} does not map {n_in} inputs to {n_out} outputs")
    # carry z and apply S at the end, or apply S first and carry S z: whichever is narrower
    first, last = (np.eye(n_in), S) if n_in <= n_out else (S, np.eye(n_out))
    m, zero = first.shape[0], np.zeros
    carry = np.block([[np.eye(m), -np.eye(m)], [-np.eye(m), np.eye(m)]])
    out = [Dense(np.vstack([layers[0].W, first, -first]), np.concatenate([layers[0].b, zero(2 * m)]),
                 layers[0].activation)]
    for L in layers[1:-1]:
        W = np.block([[L.W, zero((L.W.shape[0], 2 * m))], [zero((2 * m, L.W.shape[1])), carry]])
        out.append(Dense(W, np.concatenate([L.b, zero(2 * m)]), L.activation))
    out.append(Dense(np.hstack([layers[-1].W, last, -last]), layers[-1].b.copy(), "identity"))
    return out


def _mlp(n_in: int, n_out: int, hidden: int, layers: int, act: str) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = n_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), _TORCH_ACT[act]()]
        d = hidden
    mods.append(nn.Linear(d, n_out))
    return nn.Sequential(*mods)


class SDKNet(nn.Module):
    """The SDK network on normalised data (see the module doc for the equations)."""

    def __init__(self, n_inputs: list[int], n_qualities: list[int], latent: list[int],
                 hidden: int, encoder_layers: int, head_layers: int, activation: str,
                 linear_skip: bool = False) -> None:
        super().__init__()
        self.latent = latent
        self.linear_skip = linear_skip
        self.encoders = nn.ModuleList(
            [_mlp(p, 2 * d, hidden, encoder_layers, activation) for p, d in zip(n_inputs, latent, strict=True)])
        self.decoders = nn.ModuleList(
            [_mlp(d, p, hidden, encoder_layers, activation) for p, d in zip(n_inputs, latent, strict=True)])
        self.heads = nn.ModuleList(
            [_mlp(d, q, hidden, head_layers, activation) for q, d in zip(n_qualities, latent, strict=True)])
        # K_{k-1} maps stage k-1's latent to stage k's; zero start: stages begin independent
        self.K_mu = nn.ParameterList(
            [nn.Parameter(torch.zeros(latent[k], latent[k - 1])) for k in range(1, len(latent))])
        self.K_sigma = nn.ParameterList(
            [nn.Parameter(torch.zeros(latent[k], latent[k - 1])) for k in range(1, len(latent))])
        if linear_skip:  # S_k: x̄_k → μ̂_k and T_k: H_k → Ỹ_k, no bias (the MLPs carry it)
            self.enc_skip = nn.ModuleList(
                [nn.Linear(p, d, bias=False) for p, d in zip(n_inputs, latent, strict=True)])
            self.head_skip = nn.ModuleList(
                [nn.Linear(d, q, bias=False) for q, d in zip(n_qualities, latent, strict=True)])

    def head(self, k: int, H: torch.Tensor) -> torch.Tensor:
        """Ỹ_k of the quality indicator H_k (normalised)."""
        y = self.heads[k](H)
        return y + self.head_skip[k](H) if self.linear_skip else y

    def encode(self, k: int, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(μ̂_k, ln σ̂_k) of normalised inputs x."""
        out = self.encoders[k](x)
        d = self.latent[k]
        mu_hat = out[:, :d] + self.enc_skip[k](x) if self.linear_skip else out[:, :d]
        return mu_hat, out[:, d:]

    def forward(self, xs: list[torch.Tensor], eps: list[torch.Tensor] | None = None,
                eps_hat: list[torch.Tensor] | None = None) -> dict[str, list[torch.Tensor]]:
        """Propagate through all stages.  `eps` (per stage, like μ) samples H_k; None: ε = 0.
        `eps_hat` samples Ĥ_k for the decoder; None: Ĥ_k = μ̂_k."""
        out: dict[str, list[torch.Tensor]] = {k: [] for k in
                                              ("mu_hat", "logsig_hat", "mu", "logsig", "H", "y", "x_rec")}
        for k, x in enumerate(xs):
            mu_hat, logsig_hat = self.encode(k, x)
            if k == 0:
                mu, logsig = mu_hat, logsig_hat
            else:
                mu = mu_hat + out["mu"][-1] @ self.K_mu[k - 1].T
                logsig = logsig_hat + out["logsig"][-1] @ self.K_sigma[k - 1].T
            H = mu if eps is None else mu + eps[k] * torch.exp(logsig)
            H_hat = mu_hat if eps_hat is None else mu_hat + eps_hat[k] * torch.exp(logsig_hat)
            for name, v in (("mu_hat", mu_hat), ("logsig_hat", logsig_hat), ("mu", mu),
                            ("logsig", logsig), ("H", H)):
                out[name].append(v)
            out["y"].append(self.head(k, H))
            out["x_rec"].append(self.decoders[k](H_hat))
        return out


def sdk_loss(out: dict[str, list[torch.Tensor]], xs: list[torch.Tensor], ys: list[torch.Tensor],
             rho: list[float], theta: list[float], omega: list[float]) -> tuple[torch.Tensor, dict]:
    """Σ_k ρ_k L_pred,k + θ_k L_recon,k + ω_k L_KLD,k (paper eqs. 7-10); also the parts."""
    total = torch.zeros(())
    parts = {"pred": 0.0, "recon": 0.0, "kld": 0.0}
    for k in range(len(xs)):
        l_pred = ((ys[k] - out["y"][k]) ** 2).sum(dim=1).mean()
        l_rec = ((xs[k] - out["x_rec"][k]) ** 2).sum(dim=1).mean()
        mu, ls = out["mu_hat"][k], out["logsig_hat"][k]
        l_kld = 0.5 * (mu**2 + torch.exp(2 * ls) - 1 - 2 * ls).sum(dim=1).mean()
        total = total + rho[k] * l_pred + theta[k] * l_rec + omega[k] * l_kld
        parts["pred"] += float(l_pred.detach())
        parts["recon"] += float(l_rec.detach())
        parts["kld"] += float(l_kld.detach())
    return total, parts


class SDKRegressor:
    """Scikit-learn shaped SDK: ``SDKRegressor(schema, config).fit(data).predict(X)``."""

    kind = "sdk"

    def __init__(self, schema: StageSchema, config: SDKConfig | None = None, **overrides) -> None:
        self.schema = schema
        base = config or SDKConfig()
        self.config = SDKConfig.model_validate({**base.model_dump(), **overrides}) if overrides else base
        self._dims = self.config.per_stage(schema.n_stages)
        self.net_: SDKNet | None = None
        self.norm_: Normaliser | None = None
        self.history_: list[dict] = []
        self.fit_seconds_: float | None = None
        self.best_epoch_: int | None = None

    # --- construction -------------------------------------------------------------------
    def _build(self) -> SDKNet:
        c = self.config
        net = SDKNet([len(s.inputs) for s in self.schema.stages],
                     [len(s.qualities) for s in self.schema.stages], self._dims["latent_dim"],
                     c.hidden, c.encoder_layers, c.head_layers, c.activation, c.linear_skip)
        with torch.no_grad():
            for enc, d in zip(net.encoders, self._dims["latent_dim"], strict=True):
                enc[-1].bias[d:] = c.init_log_sigma
        return net

    @property
    def is_fitted(self) -> bool:
        return self.net_ is not None

    def _require_fitted(self) -> SDKNet:
        if self.net_ is None or self.norm_ is None:
            raise RuntimeError("this SDKRegressor is not fitted yet: call fit() first")
        return self.net_

    # --- training -----------------------------------------------------------------------
    def fit(self, data: LineDataset) -> SDKRegressor:
        """Train on `data` (10 % shuffled validation split for early stopping); returns self."""
        if data.schema.stages != self.schema.stages:
            raise ValueError("the dataset's schema does not match the model's schema")
        c = self.config
        if c.threads:
            torch.set_num_threads(c.threads)
        torch.manual_seed(c.seed)
        rng = np.random.default_rng(c.seed)
        t0 = time.perf_counter()
        n = len(data)
        perm = rng.permutation(n)
        n_val = max(1, int(round(c.val_fraction * n)))
        if n - n_val < 2:
            raise ValueError(f"{n} products are too few to train on (need ≥ {n_val + 2})")
        val, tr = perm[:n_val], perm[n_val:]
        self.norm_ = Normaliser.fit([x[tr] for x in data.X], [y[tr] for y in data.Y])
        Xn = [torch.as_tensor(a, dtype=torch.float32) for a in self.norm_.x(data.X)]
        Yn = [torch.as_tensor(a, dtype=torch.float32) for a in self.norm_.y(data.Y)]
        self.net_ = self._build()
        self.history_ = []
        if c.training == "end_to_end":
            self._train_phase(Xn, Yn, tr, val, list(self.net_.parameters()), "end-to-end", rng)
        else:
            # step 1: each stage alone (K = 0 frozen): encoders, decoders, heads
            net = self.net_
            mods = (net.encoders, net.decoders, net.heads)
            if net.linear_skip:
                mods += (net.enc_skip, net.head_skip)
            local = [p for m in mods for p in m.parameters()]
            self._train_phase(Xn, Yn, tr, val, local, "step 1 (stages)", rng)
            # step 2: encoders/decoders frozen; Koopman matrices and heads learn the propagation
            prop = [*net.K_mu.parameters(), *net.K_sigma.parameters(), *net.heads.parameters()]
            if net.linear_skip:
                prop += list(net.head_skip.parameters())
            self._train_phase(Xn, Yn, tr, val, prop, "step 2 (Koopman)", rng)
        self.fit_seconds_ = time.perf_counter() - t0
        return self

    def _train_phase(self, Xn, Yn, tr, val, params, label, rng) -> None:
        from koopline.model_store.settings import progress_disable
        from tqdm.auto import tqdm

        c, net, d = self.config, self.net_, self._dims
        trainable = {id(p) for p in params}
        for p in net.parameters():
            p.requires_grad_(id(p) in trainable)
        if c.optimizer == "adam":
            opt = torch.optim.Adam(params, lr=c.lr, weight_decay=c.weight_decay)
        else:
            opt = torch.optim.SGD(params, lr=c.lr, momentum=c.momentum, weight_decay=c.weight_decay)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt, factor=c.lr_decay, patience=max(1, c.patience // 4))
        xv = [x[val] for x in Xn]
        yv = [y[val] for y in Yn]
        best, best_state, since = float("inf"), None, 0
        bar = tqdm(range(c.max_epochs), desc=f"SDK {label}", disable=progress_disable(c.progress), leave=False,
                   mininterval=0.5)
        for epoch in bar:
            net.train()
            order = tr[rng.permutation(len(tr))]
            tot = {"loss": 0.0, "pred": 0.0, "recon": 0.0, "kld": 0.0}
            nb = 0
            for i in range(0, len(order), c.batch_size):
                b = torch.as_tensor(order[i:i + c.batch_size])
                xb = [x[b] for x in Xn]
                yb = [y[b] for y in Yn]
                eps = [torch.randn(len(b), dk) for dk in d["latent_dim"]]
                eps_hat = [torch.randn(len(b), dk) for dk in d["latent_dim"]]
                out = net(xb, eps, eps_hat)
                loss, parts = sdk_loss(out, xb, yb, d["rho"], d["theta"], d["omega"])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                tot["loss"] += float(loss.detach())
                for kk, v in parts.items():
                    tot[kk] += v
                nb += 1
            net.eval()
            with torch.no_grad():
                # model selection on the mean path (ε = 0): what the controller uses
                out = net(xv)
                vpred = sum(d["rho"][k] * float(((yv[k] - out["y"][k]) ** 2).sum(1).mean())
                            for k in range(len(yv)))
            row = {"phase": label, "epoch": epoch, **{k: v / nb for k, v in tot.items()},
                   "val_pred": vpred, "lr": opt.param_groups[0]["lr"]}
            self.history_.append(row)
            bar.set_postfix(loss=f"{row['loss']:.4f}", pred=f"{row['pred']:.4f}", val=f"{vpred:.4f}")
            sched.step(vpred)
            if vpred < best * (1 - 1e-4):
                best, since, self.best_epoch_ = vpred, 0, epoch
                best_state = {k: v.detach().clone() for k, v in net.state_dict().items()}
            else:
                since += 1
                if since >= c.patience:
                    break
        bar.close()
        if best_state is not None:
            net.load_state_dict(best_state)
        for p in net.parameters():
            p.requires_grad_(True)
        log.info("SDK %s: %d epochs, best validation ρ-weighted MSE %.5f at epoch %s",
                 label, len(self.history_), best, self.best_epoch_)

    # --- prediction ------------------------------------------------------------------------
    def _inputs(self, X: LineDataset | list[np.ndarray]) -> list[torch.Tensor]:
        X = X.X if isinstance(X, LineDataset) else X
        if len(X) != self.schema.n_stages:
            raise ValueError(f"expected inputs for {self.schema.n_stages} stages, got {len(X)}")
        for k, (x, st) in enumerate(zip(X, self.schema.stages, strict=True)):
            if np.ndim(x) != 2 or np.shape(x)[1] != len(st.inputs):
                raise ValueError(f"stage {k + 1} inputs must be (n, {len(st.inputs)}) in order {st.input_names}")
        return [torch.as_tensor(a, dtype=torch.float32) for a in self.norm_.x(X)]

    def predict(self, X: LineDataset | list[np.ndarray]) -> list[np.ndarray]:
        """Mean prediction (ε = 0) of every stage's qualities, physical units: list of (n, q_k)."""
        net = self._require_fitted()
        net.eval()
        with torch.no_grad():
            out = net(self._inputs(X))
        return self.norm_.y_inv([y.numpy() for y in out["y"]])

    def propagate(self, X: LineDataset | list[np.ndarray]) -> list[LatentState]:
        """μ_k and σ_k of H_k per stage (the distribution the Koopman chain propagates)."""
        net = self._require_fitted()
        net.eval()
        with torch.no_grad():
            out = net(self._inputs(X))
        return [LatentState(m.numpy().astype(np.float64), np.exp(ls.numpy().astype(np.float64)))
                for m, ls in zip(out["mu"], out["logsig"], strict=True)]

    def sample(self, X: LineDataset | list[np.ndarray], n_samples: int = 100,
               seed: int = 0) -> list[np.ndarray]:
        """Monte-Carlo quality predictions H_k = μ_k + ε σ_k: list of (n_samples, n, q_k)."""
        net = self._require_fitted()
        net.eval()
        xs = self._inputs(X)
        g = torch.Generator().manual_seed(seed)
        draws: list[list[np.ndarray]] = [[] for _ in xs]
        with torch.no_grad():
            for _ in range(n_samples):
                eps = [torch.randn(len(xs[0]), dk, generator=g) for dk in self._dims["latent_dim"]]
                out = net(xs, eps)
                for k, y in enumerate(self.norm_.y_inv([y.numpy() for y in out["y"]])):
                    draws[k].append(y)
        return [np.stack(d) for d in draws]

    # --- export -----------------------------------------------------------------------------
    def to_mean_path(self) -> MeanPath:
        """The ε = 0 path as numpy weights (float64 copies of the trained parameters)."""
        net = self._require_fitted()

        def dense(seq: nn.Sequential, rows: slice | None = None) -> list[Dense]:
            mods = list(seq)
            layers = []
            for i, m in enumerate(mods):
                if not isinstance(m, nn.Linear):
                    continue
                act = "identity"
                if i + 1 < len(mods) and not isinstance(mods[i + 1], nn.Linear):
                    act = self.config.activation
                W = m.weight.detach().double().numpy().copy()
                b = m.bias.detach().double().numpy().copy()
                if rows is not None and i == len(mods) - 1:
                    W, b = W[rows], b[rows]
                layers.append(Dense(W, b, act))
            return layers

        def skip(lin: nn.Linear | None) -> np.ndarray | None:
            return None if lin is None else lin.weight.detach().double().numpy().copy()

        stages = []
        for k in range(self.schema.n_stages):
            d = self._dims["latent_dim"][k]
            K = None if k == 0 else net.K_mu[k - 1].detach().double().numpy().copy()
            enc, head = dense(net.encoders[k], slice(0, d)), dense(net.heads[k])
            if net.linear_skip:
                enc = with_linear_skip(enc, skip(net.enc_skip[k]))
                head = with_linear_skip(head, skip(net.head_skip[k]))
            stages.append(StageWeights(
                encoder=enc, head=head, K=K,
                x_mean=self.norm_.x_mean[k].copy(), x_std=self.norm_.x_std[k].copy(),
                y_mean=self.norm_.y_mean[k].copy(), y_std=self.norm_.y_std[k].copy()))
        return MeanPath(stages)

    # --- persistence (npz + JSON, no pickles) -------------------------------------------------
    STATE_FILE = "sdk_state.npz"

    def state_bytes(self) -> bytes:
        """Everything needed to rebuild this model (weights, normalisation, config, schema)."""
        net = self._require_fitted()
        arrays = {f"net/{k}": v.detach().numpy() for k, v in net.state_dict().items()}
        for part in ("x_mean", "x_std", "y_mean", "y_std"):
            for k, a in enumerate(getattr(self.norm_, part)):
                arrays[f"norm/{part}/{k}"] = a
        arrays["config"] = np.array(self.config.model_dump_json())
        arrays["schema"] = np.array(self.schema.to_json())
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        return buf.getvalue()

    @classmethod
    def from_state_bytes(cls, data: bytes) -> SDKRegressor:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrs = {k: z[k] for k in z.files}
        schema = StageSchema.from_json(str(arrs["schema"]))
        cfg = SDKConfig.model_validate(json.loads(str(arrs["config"])))
        m = cls(schema, cfg)
        n = schema.n_stages
        m.norm_ = Normaliser(*[[arrs[f"norm/{p}/{k}"] for k in range(n)]
                               for p in ("x_mean", "x_std", "y_mean", "y_std")])
        net = m._build()
        net.load_state_dict({k[4:]: torch.as_tensor(v) for k, v in arrs.items() if k.startswith("net/")})
        m.net_ = net
        return m


def export_bundle(model: SDKRegressor, dest, *, data_fingerprint: str = "", metrics: dict | None = None,
                  version: str | None = None, nominal_inputs: list[dict[str, float]] | None = None,
                  input_coupling: list[dict[str, dict[str, float]]] | None = None,
                  recipe: dict | None = None):
    """Write `model` as a bundle of kind ``sdk``: the mean path plus the full torch state
    (``sdk_state.npz``) so the model can be reloaded for analysis or retraining.  `recipe`
    (``{"preset": name, "settings": {...}}``, see model_store.training) goes into the
    manifest's ``training.recipe``."""
    from koopline.model_store.bundle import write_bundle

    model._require_fitted()
    training = {"config": model.config.model_dump(), "epochs": len(model.history_),
                "best_epoch": model.best_epoch_, "fit_seconds": model.fit_seconds_,
                "final": model.history_[-1] if model.history_ else None}
    if recipe is not None:
        training["recipe"] = recipe
    return write_bundle(dest, schema=model.schema, mean_path=model.to_mean_path(), kind=model.kind,
                        nominal_inputs=nominal_inputs, training=training,
                        data_fingerprint=data_fingerprint, metrics=metrics,
                        extra_files={SDKRegressor.STATE_FILE: model.state_bytes()}, version=version,
                        input_coupling=input_coupling)


def load_from_bundle(bundle) -> SDKRegressor:
    """The full SDK of an ``sdk`` bundle (a model_store.bundle.Bundle); needs torch."""
    if bundle.kind != "sdk":
        raise ValueError(f"bundle {bundle.version} is of kind {bundle.kind!r}, not 'sdk'")
    return SDKRegressor.from_state_bytes(bundle.file(SDKRegressor.STATE_FILE).read_bytes())
