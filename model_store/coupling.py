"""Input coupling: how a stage's measured inputs follow its controllable set points (torch-free).

A stage model sees every measured input of its stage, some of which are consequences of the
controllable set points (R2R: the torque u3 that the tension loop applies to hold t3_sp).
When the controller moves a set point, those inputs move with it, and a model that predicts
from the torque would misjudge the command if the torque were held at its old value.  The
steady-state gains ``∂x_dependent/∂x_controllable`` are fitted here from the training data
by least squares (all controllable inputs of the line as regressors, to separate their
effects), kept for the same stage only (a command for stage k acts while the product is in
stage k), and stored in the bundle manifest for the controller:

    X_l = X_nom,l + ΔX_l (controllable entries) + G_l ΔX_l (dependent entries)
"""

from __future__ import annotations

import numpy as np
from koopline.model_store.dataset import LineDataset

__all__ = ["fit_input_coupling"]


def fit_input_coupling(data: LineDataset, min_r2: float = 0.2) -> list[dict[str, dict[str, float]]]:
    """Per stage: dependent input -> {controllable input of that stage: gain} (units of the
    dependent input per unit of the controllable one).  Inputs the controllable ones explain
    with R² < `min_r2` are left out (their variation is not caused by the set points)."""
    schema = data.schema
    ctrl = [(k, j) for k, st in enumerate(schema.stages) for j, i in enumerate(st.inputs) if i.controllable]
    out: list[dict[str, dict[str, float]]] = [{} for _ in schema.stages]
    if not ctrl:
        return out
    C = np.column_stack([data.X[k][:, j] for k, j in ctrl])
    Z = np.hstack([C - C.mean(0), np.ones((len(C), 1))])
    for k, st in enumerate(schema.stages):
        mine = [c for c, (kk, _) in enumerate(ctrl) if kk == k]
        if not mine:
            continue
        for j, inp in enumerate(st.inputs):
            if inp.controllable:
                continue
            y = data.X[k][:, j]
            if y.var() == 0:
                continue
            beta = np.linalg.lstsq(Z, y, rcond=None)[0]
            r2 = 1 - np.mean((Z @ beta - y) ** 2) / y.var()
            if r2 >= min_r2:
                out[k][inp.name] = {st.inputs[ctrl[c][1]].name: float(beta[c]) for c in mine}
    return out
