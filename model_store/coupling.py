"""Input coupling: how a stage's measured inputs follow its controllable set points (torch-free).

A stage model sees every measured input of its stage, some of which are consequences of the
controllable set points (R2R: the torque u3 that the tension loop applies to hold t3_sp; the
chamber temperature Gamma2 that follows its set point Gamma2_sp).  When the controller
moves a set point, those inputs move with it, and a model that predicts from the torque
would misjudge the command if the torque were held at its old value.  The steady-state
gains ``∂x_dependent/∂x_controllable`` are fitted here from the training data by least
squares (all controllable inputs of the line as regressors, to separate their effects),
kept for the same stage only (a command for stage k acts while the product is in stage k),
and stored in the bundle manifest for the controller:

    X_l = X_nom,l + ΔX_l (controllable entries) + G_l ΔX_l (dependent entries)

Lagged actuators.  An input that follows a set point with a time constant τ (a chamber, a
heater) is, sample by sample, a low-pass filtered copy of the set point; a static regression
on such samples under-estimates the steady-state gain (the samples taken while it is still
settling count as "less response per unit of set point").  Where the data has the products'
stage times, each controllable regressor is therefore replaced by its first-order response

    r_i = a_i r_{i−1} + (1 − a_i)(x_{i−1} + x_i)/2,    a_i = exp(−(t_i − t_{i−1})/τ),

run along each group (trial) in time order, plus one free decay term ``exp(−(t − t_0)/τ)``
per group for the unknown state at the group's first sample.  τ is the input's declared
``lag_s`` (schema format 2), else identified: the τ of a grid under which the input that
follows this set point is best explained (R², :func:`identify_lags`).  τ = 0 is the static regression.
"""

from __future__ import annotations

import numpy as np
from koopline.model_store.dataset import LineDataset

__all__ = ["LAG_GRID_S", "MIN_LAG_GAIN_R2", "first_order_response", "fit_input_coupling", "identify_lags"]

LAG_GRID_S = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 90.0, 120.0)
"""candidate time constants [s] for an input without a declared ``lag_s``"""
MIN_LAG_GAIN_R2 = 0.01
"""a lag is identified only where it explains the following input this much better (R²)"""


def first_order_response(x: np.ndarray, t: np.ndarray, groups: np.ndarray | None, tau_s: float
                         ) -> tuple[np.ndarray, np.ndarray]:
    """(response r (n,), decay columns (n, n_groups)) of set-point samples `x` at times `t`
    [s] through a first-order lag `tau_s` [s], per group in time order (see the module doc);
    rows keep their order.  ``tau_s = 0``: r = x and no decay columns."""
    x = np.asarray(x, float)
    if tau_s <= 0:
        return x.copy(), np.zeros((len(x), 0))
    t = np.asarray(t, float)
    g = np.zeros(len(x), int) if groups is None else np.unique(groups, return_inverse=True)[1]
    r = np.empty_like(x)
    decay = np.zeros((len(x), int(g.max()) + 1 if len(g) else 0))
    for gi in range(decay.shape[1]):
        idx = np.flatnonzero(g == gi)
        idx = idx[np.argsort(t[idx], kind="stable")]
        tg, xg = t[idx], x[idx]
        a = np.exp(-np.diff(tg) / tau_s)
        rg = np.empty_like(xg)
        rg[0] = xg[0]
        mid = 0.5 * (xg[1:] + xg[:-1])
        for i in range(1, len(xg)):
            rg[i] = a[i - 1] * rg[i - 1] + (1.0 - a[i - 1]) * mid[i - 1]
        r[idx] = rg
        decay[idx, gi] = np.exp(-(tg - tg[0]) / tau_s)
    return r, decay


def _controllable(data: LineDataset) -> list[tuple[int, int]]:
    return [(k, j) for k, st in enumerate(data.schema.stages) for j, i in enumerate(st.inputs)
            if i.controllable]


def _regressors(data: LineDataset, ctrl: list[tuple[int, int]], lags: dict[str, float]
                ) -> np.ndarray:
    """[responses of every controllable input (centred) | decay terms | 1]."""
    cols, extra = [], []
    for k, j in ctrl:
        name = data.schema.stages[k].inputs[j].name
        tau = lags.get(name, 0.0)
        t = data.times[k] if data.times is not None else None
        if tau > 0 and t is None:
            raise ValueError(f"{name}: a lag of {tau} s needs the products' stage times "
                             f"(dataset column time_s_{k + 1})")
        r, decay = first_order_response(data.X[k][:, j], t, data.groups, tau)
        cols.append(r - r.mean())
        extra.append(decay)
    return np.hstack([np.column_stack(cols), *extra, np.ones((len(data), 1))])


def _fit(Z: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least squares of every column of `Y` (n, m) on `Z`: (coefficients (p, m), R² (m,))."""
    beta = np.linalg.lstsq(Z, Y, rcond=None)[0]
    return beta, 1 - np.mean((Z @ beta - Y) ** 2, axis=0) / Y.var(axis=0)


def identify_lags(data: LineDataset, grid: tuple[float, ...] = LAG_GRID_S) -> dict[str, float]:
    """Time constant [s] of every controllable input: its declared ``lag_s``, else the
    grid value under which the input that follows it (the same stage's input with the
    largest standardised static gain) is best explained, if that beats the static fit by
    :data:`MIN_LAG_GAIN_R2`; 0 without the products' stage times."""
    ctrl = _controllable(data)
    lags = {data.schema.stages[k].inputs[j].name: data.schema.stages[k].inputs[j].lag_s
            for k, j in ctrl}
    unknown = [n for n, v in lags.items() if v is None]
    lags = {n: (v or 0.0) for n, v in lags.items()}
    if data.times is None:
        return lags
    for name in unknown:  # one pass, coordinate-wise: each input's lag with the others fixed
        k = data.schema.stage_of(name) - 1
        deps = [j for j, i in enumerate(data.schema.stages[k].inputs)
                if not i.controllable and data.X[k][:, j].var() > 0]
        if not deps:
            continue
        c = [data.schema.stages[kk].inputs[jj].name for kk, jj in ctrl].index(name)
        Y = data.X[k][:, deps]
        # the input that follows this set point: the largest standardised static gain
        beta, _ = _fit(_regressors(data, ctrl, {**lags, name: 0.0}), Y)
        x = data.X[k][:, data.schema.stages[k].input_names.index(name)]
        j = int(np.argmax(np.abs(beta[c]) * x.std() / Y.std(axis=0)))
        scores = [(float(_fit(_regressors(data, ctrl, {**lags, name: tau}), Y[:, [j]])[1][0]), tau)
                  for tau in grid]
        best, static = max(scores), next(sc for sc in scores if sc[1] == 0.0)
        lags[name] = best[1] if best[0] > static[0] + MIN_LAG_GAIN_R2 else 0.0
    return lags


def fit_input_coupling(data: LineDataset, min_r2: float = 0.2,
                       lags: dict[str, float] | None = None) -> list[dict[str, dict[str, float]]]:
    """Per stage: dependent input -> {controllable input of that stage: steady-state gain}
    (units of the dependent input per unit of the controllable one).  Inputs the controllable
    ones explain with R² < `min_r2` are left out (their variation is not caused by the set
    points).  `lags`: time constant [s] per controllable input (default :func:`identify_lags`)."""
    schema = data.schema
    ctrl = _controllable(data)
    out: list[dict[str, dict[str, float]]] = [{} for _ in schema.stages]
    if not ctrl:
        return out
    Z = _regressors(data, ctrl, identify_lags(data) if lags is None else lags)
    for k, st in enumerate(schema.stages):
        mine = [c for c, (kk, _) in enumerate(ctrl) if kk == k]
        if not mine:
            continue
        deps = [j for j, i in enumerate(st.inputs) if not i.controllable and data.X[k][:, j].var() > 0]
        if not deps:
            continue
        beta, r2 = _fit(Z, data.X[k][:, deps])
        for col, j in enumerate(deps):
            if r2[col] >= min_r2:
                out[k][st.inputs[j].name] = {st.inputs[ctrl[c][1]].name: float(beta[c, col])
                                             for c in mine}
    return out
