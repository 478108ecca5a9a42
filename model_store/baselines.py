"""Baseline quality models for the Table-1 comparison (paper case study 1).

Every model follows one shape: ``Model(schema, seed=...).fit(train) -> self`` and
``predict(X) -> [Y_1, ..., Y_N]`` (physical units, one (n, q_k) array per stage).

* :class:`StagewiseANN` – one fully connected network per stage (64 hidden ReLU units).
* :class:`StagewiseRF` – one random forest per stage (30 trees, depth 10, min leaf 1 %).
* :class:`LinearSoV` – the linear stream-of-variation model: ``Ȳ_k = B_k X̄_k + A_k Ȳ_{k−1} + c_k``
  (normalised), fitted by ridge regression stage by stage; exportable as a bundle of kind
  ``linear`` (a :class:`MeanPath` with identity activations), so it can be served.
* :class:`R2RHybrid` – physics-informed, R2R only: the pitch relation
  ``l_k = (t_k/AE + 1) l0 + α(θ_k − Γ0) l0`` with θ_k a fitted linear mix of the chamber
  temperatures Γ_1..Γ_k (advection of the web temperature) and fitted coefficients, fed by
  a learned tension model (optionally plus a learned pitch correction).

The stage-wise models see the product's inputs of all stages up to k (X_1..X_k), since
stage-k quality depends on all of them; this is the fair form of "one model per stage".
"""

from __future__ import annotations

import numpy as np
from koopline.model_store.dataset import LineDataset
from koopline.model_store.mean_path import Dense, MeanPath, StageWeights
from koopline.model_store.schema import StageSchema
from koopline.model_store.sdk import Normaliser

__all__ = ["LinearSoV", "R2RHybrid", "StagewiseANN", "StagewiseRF", "export_linear_bundle"]


def _inputs(X: LineDataset | list[np.ndarray]) -> list[np.ndarray]:
    return X.X if isinstance(X, LineDataset) else list(X)


def _val_split(n: int, seed: int, frac: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    perm = np.random.default_rng(seed).permutation(n)
    n_val = max(1, int(round(frac * n)))
    return perm[n_val:], perm[:n_val]


class _Stagewise:
    """One regressor per stage on normalised X_1..X_k → Ȳ_k."""

    def __init__(self, schema: StageSchema, seed: int = 0) -> None:
        self.schema = schema
        self.seed = seed
        self.models_: list = []
        self.norm_: Normaliser | None = None

    def _make(self, k: int):  # pragma: no cover - abstract
        raise NotImplementedError

    def fit(self, data: LineDataset):
        tr, _ = _val_split(len(data), self.seed)
        self.norm_ = Normaliser.fit([x[tr] for x in data.X], [y[tr] for y in data.Y])
        Xn, Yn = self.norm_.x(data.X), self.norm_.y(data.Y)
        self.models_ = []
        for k in range(self.schema.n_stages):
            m = self._make(k)
            m.fit(np.hstack(Xn[: k + 1]), Yn[k] if Yn[k].shape[1] > 1 else Yn[k].ravel())
            self.models_.append(m)
        return self

    def predict(self, X) -> list[np.ndarray]:
        Xn = self.norm_.x(_inputs(X))
        out = [m.predict(np.hstack(Xn[: k + 1])).reshape(len(Xn[0]), -1) for k, m in enumerate(self.models_)]
        return self.norm_.y_inv(out)


class StagewiseANN(_Stagewise):
    """Per stage: inputs → 64 ReLU → qualities (the paper's 'two-layer' network), Adam,
    early stopping on a 10 % validation split."""

    kind = "ann"

    def __init__(self, schema: StageSchema, seed: int = 0, hidden: tuple[int, ...] = (64,)) -> None:
        super().__init__(schema, seed)
        self.hidden = hidden

    def _make(self, k: int):
        from sklearn.neural_network import MLPRegressor

        return MLPRegressor(hidden_layer_sizes=self.hidden, activation="relu", solver="adam",
                            learning_rate_init=1e-3, batch_size=256, max_iter=500,
                            early_stopping=True, validation_fraction=0.1, n_iter_no_change=20,
                            random_state=self.seed + 1000 * k)


class StagewiseRF(_Stagewise):
    """Per stage: random forest, 30 estimators, max depth 10, min samples per leaf 1 %."""

    kind = "rf"

    def _make(self, k: int):
        from sklearn.ensemble import RandomForestRegressor

        return RandomForestRegressor(n_estimators=30, max_depth=10, min_samples_leaf=0.01,
                                     random_state=self.seed + 1000 * k, n_jobs=1)


def _ridge(Z: np.ndarray, Y: np.ndarray, alpha: float) -> np.ndarray:
    """Ridge coefficients (with an unpenalised intercept as the last row)."""
    Z1 = np.hstack([Z, np.ones((len(Z), 1))])
    P = alpha * np.eye(Z1.shape[1])
    P[-1, -1] = 0.0
    return np.linalg.solve(Z1.T @ Z1 + P, Z1.T @ Y)


class LinearSoV:
    """Linear stream of variation on normalised data: ``Ȳ_k = B_k X̄_k + A_k Ȳ_{k−1} + c_k``.

    Fitted stage by stage by ridge regression with the measured upstream qualities as
    regressors (the classical SoV identification); the ridge penalty is chosen on a 10 %
    validation split of the full chained prediction.  Prediction chains the predicted
    qualities, so it is exactly a :class:`MeanPath` with identity layers (latent = Ȳ_k).
    """

    kind = "linear"
    ALPHAS = (1e-6, 1e-4, 1e-2, 1e-1, 1.0, 10.0, 100.0)

    def __init__(self, schema: StageSchema, seed: int = 0, alpha: float | None = None) -> None:
        self.schema = schema
        self.seed = seed
        self.alpha = alpha
        self.mean_path_: MeanPath | None = None
        self.alpha_: float | None = None

    def _fit_alpha(self, Xn, Yn, idx, alpha) -> MeanPath:
        stages = []
        for k in range(self.schema.n_stages):
            Z = Xn[k][idx] if k == 0 else np.hstack([Xn[k][idx], Yn[k - 1][idx]])
            beta = _ridge(Z, Yn[k][idx], alpha)
            p, q = Xn[k].shape[1], Yn[k].shape[1]
            B, c = beta[:p].T, beta[-1]
            A = None if k == 0 else beta[p:-1].T
            stages.append(StageWeights(
                encoder=[Dense(B, c, "identity")], head=[Dense(np.eye(q), np.zeros(q), "identity")],
                K=A, x_mean=self.norm_.x_mean[k], x_std=self.norm_.x_std[k],
                y_mean=self.norm_.y_mean[k], y_std=self.norm_.y_std[k]))
        return MeanPath(stages)

    def fit(self, data: LineDataset) -> LinearSoV:
        tr, val = _val_split(len(data), self.seed)
        self.norm_ = Normaliser.fit([x[tr] for x in data.X], [y[tr] for y in data.Y])
        Xn, Yn = self.norm_.x(data.X), self.norm_.y(data.Y)
        alphas = [self.alpha] if self.alpha is not None else list(self.ALPHAS)
        best = None
        for a in alphas:
            mp = self._fit_alpha(Xn, Yn, tr, a)
            P = _chain(mp, [x[val] for x in data.X])
            err = sum(float((((p - y) / s) ** 2).mean())
                      for p, y, s in zip(P, [y[val] for y in data.Y], self.norm_.y_std, strict=True))
            if best is None or err < best[0]:
                best = (err, a)
        self.alpha_ = best[1]
        self.mean_path_ = self._fit_alpha(Xn, Yn, np.arange(len(data)), self.alpha_)
        return self

    def predict(self, X) -> list[np.ndarray]:
        return _chain(self.mean_path_, _inputs(X))

    def to_mean_path(self) -> MeanPath:
        return self.mean_path_


def _chain(mp: MeanPath, X: list[np.ndarray]) -> list[np.ndarray]:
    """Vectorised mean-path prediction for many products: list of (n, q_k)."""
    from koopline.model_store.mean_path import ACTIVATIONS

    def mlp(layers, z):
        for L in layers:
            z = ACTIVATIONS[L.activation][0](z @ L.W.T + L.b)
        return z

    out, h = [], None
    for k, st in enumerate(mp.stages):
        hk = mlp(st.encoder, (np.asarray(X[k], float) - st.x_mean) / st.x_std)
        if k > 0:
            hk = hk + h @ st.K.T
        out.append(mlp(st.head, hk) * st.y_std + st.y_mean)
        h = hk
    return out


def export_linear_bundle(model: LinearSoV, dest, *, data_fingerprint: str = "",
                         metrics: dict | None = None, version: str | None = None,
                         input_coupling: list[dict[str, dict[str, float]]] | None = None):
    """Write a fitted :class:`LinearSoV` as a bundle of kind ``linear``."""
    from koopline.model_store.bundle import write_bundle

    return write_bundle(dest, schema=model.schema, mean_path=model.to_mean_path(), kind="linear",
                        training={"model": "ridge stream-of-variation", "alpha": model.alpha_,
                                  "seed": model.seed},
                        data_fingerprint=data_fingerprint, metrics=metrics, version=version,
                        input_coupling=input_coupling)


class R2RHybrid:
    """Physics-informed model of the R2R line (see the module doc).

    Pitch qualities ``l_k``: ``l_k = c_0 + c_t t̂_k + Σ_{j≤k} c_j Γ_j [+ r_k(X_1..X_k)]``: the
    pitch relation, its coefficients fitted by least squares on the *measured* tensions
    (physics: c_t = l0/AE, Σ c_j = α l0, θ_k a linear mix of the chamber temperatures), used
    with the tension t̂_k of a learned model: ``tension="linear"`` (ridge SoV, the default: the
    most accurate variant on the R2R data) or ``"ann"``.  ``residual=True`` adds a stage-wise
    ANN on the pitch residual (off by default: on the R2R data it fits noise and transients and
    raises the test error).
    """

    kind = "hybrid"

    def __init__(self, schema: StageSchema, seed: int = 0, tension: str = "linear",
                 residual: bool = False) -> None:
        if tension not in ("ann", "linear"):
            raise ValueError(f"tension model must be 'ann' or 'linear', not {tension!r}")
        self.tension = tension
        self.residual = residual
        n = schema.n_stages
        need = [(f"t{k}", f"l{k}", f"Gamma{k}") for k in range(1, n + 1)]
        for k, (t, pitch, g) in enumerate(need):
            st = schema.stages[k]
            if t not in st.quality_names or pitch not in st.quality_names or g not in st.input_names:
                raise ValueError(
                    f"the R2R hybrid needs qualities {t}, {pitch} and input {g} in stage {k + 1}; "
                    f"schema {schema.line!r} has {st.quality_names} / {st.input_names}"
                )
        self.schema = schema
        self.seed = seed

    def _phys(self, X: list[np.ndarray], t_hat: list[np.ndarray], k: int) -> np.ndarray:
        gam = [X[j][:, self.schema.stages[j].input_names.index(f"Gamma{j + 1}")] for j in range(k + 1)]
        return np.column_stack([t_hat[k][:, self.schema.stages[k].quality_names.index(f"t{k + 1}")], *gam])

    def _pitch_phys(self, X: list[np.ndarray], t_hat: list[np.ndarray]) -> list[np.ndarray]:
        return [np.hstack([self._phys(X, t_hat, k), np.ones((len(X[0]), 1))]) @ self.coef_[k]
                for k in range(self.schema.n_stages)]

    def _pitch_index(self, k: int) -> int:
        return self.schema.stages[k].quality_names.index(f"l{k + 1}")

    def fit(self, data: LineDataset) -> R2RHybrid:
        cls = StagewiseANN if self.tension == "ann" else LinearSoV
        self.tension_ = cls(self.schema, seed=self.seed).fit(data)
        t_hat = self.tension_.predict(data)
        # the pitch relation holds for the measured tension: fit it there, predict with t̂
        self.coef_ = [_ridge(self._phys(data.X, data.Y, k), data.Y[k][:, self._pitch_index(k)], 1e-9)
                      for k in range(self.schema.n_stages)]
        if not self.residual:
            self.residual_ = None
            return self
        resid_Y = [y.copy() for y in data.Y]
        for k, phys in enumerate(self._pitch_phys(data.X, t_hat)):
            resid_Y[k][:, self._pitch_index(k)] -= phys
        resid = LineDataset(self.schema, data.X, resid_Y, data.ids, data.groups, data.fingerprint)
        self.residual_ = StagewiseANN(self.schema, self.seed + 7).fit(resid)
        return self

    def predict(self, X) -> list[np.ndarray]:
        X = _inputs(X)
        out = self.tension_.predict(X)
        r = self.residual_.predict(X) if self.residual_ is not None else None
        for k, phys in enumerate(self._pitch_phys(X, out)):
            li = self._pitch_index(k)
            out[k][:, li] = phys + (r[k][:, li] if r is not None else 0.0)
        return out
