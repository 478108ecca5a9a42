"""Score a bundle on a dataset without retraining (`koopline model score`; torch-free).

The bundle's mean path (what the controller uses) predicts every product's qualities from
its measured inputs, stage by stage.  Per quality: RMSE in the schema's unit and normalised
(divided by the bundle's training standard deviation of that quality), the same for a
model that predicts the training mean (the bar any model must clear), and the skill
``1 − RMSE / RMSE_mean``; per trial (the schema's group column) and overall.  Qualities
whose controller target tracks an upstream quality also get the error of the predicted
deviation (what the feed-forward controller cancels).
"""

from __future__ import annotations

import numpy as np
from koopline.model_store.bundle import Bundle
from koopline.model_store.dataset import LineDataset
from koopline.model_store.evaluate import deviation_errors
from koopline.model_store.provenance import timestamp
from koopline.model_store.units import format_value

__all__ = ["predict_mean_path", "score_bundle", "score_table"]


def predict_mean_path(bundle: Bundle, data: LineDataset) -> list[np.ndarray]:
    """The bundle's mean-path predictions Y[k] (n, q_k) for every product of `data`."""
    mp = bundle.mean_path
    pred = [np.empty_like(y) for y in data.Y]
    for i in range(len(data)):
        h = None
        for k in range(mp.n_stages):
            h = mp.propagate_np(k, h, data.X[k][i])
            pred[k][i] = mp.predict_np(k, h)
    return pred


def _errors(pred: list[np.ndarray], data: LineDataset, bundle: Bundle, rows: np.ndarray) -> dict:
    out = {}
    for k, st in enumerate(data.schema.stages):
        w = bundle.mean_path.stages[k]
        for j, q in enumerate(st.qualities):
            y = data.Y[k][rows, j]
            rmse = float(np.sqrt(np.mean((pred[k][rows, j] - y) ** 2)))
            base = float(np.sqrt(np.mean((w.y_mean[j] - y) ** 2)))
            out[data.schema.quality_key(k + 1, q.name)] = {
                "unit": q.unit, "rmse": rmse, "rmse_normalised": rmse / float(w.y_std[j]),
                "rmse_predict_mean": base, "rmse_predict_mean_normalised": base / float(w.y_std[j]),
                "skill": 1.0 - rmse / base if base > 0 else None, "n": int(len(rows)),
            }
    return out


def score_bundle(bundle: Bundle, data: LineDataset) -> dict:
    """Scores of `bundle` on `data` as a JSON-ready document (see the module doc)."""
    if [(st.input_names, st.quality_names) for st in bundle.schema.stages] != [
            (st.input_names, st.quality_names) for st in data.schema.stages]:
        raise ValueError(f"dataset {data.source} is not laid out like bundle {bundle.version}'s "
                         f"line {bundle.schema.line!r}")
    pred = predict_mean_path(bundle, data)
    every = np.arange(len(data))
    trials = {}
    if data.groups is not None:
        for g in dict.fromkeys(data.groups.tolist()):
            rows = np.flatnonzero(data.groups == g)
            trials[str(g)] = {"qualities": _errors(pred, data, bundle, rows),
                              "deviations": deviation_errors([p[rows] for p in pred], data.subset(rows))}
    return {
        "bundle": bundle.version, "line": bundle.schema.line, "data": data.source,
        "data_fingerprint": data.fingerprint, "n_products": len(data),
        "group_column": data.schema.group_column if data.groups is not None else None,
        "overall": {"qualities": _errors(pred, data, bundle, every),
                    "deviations": deviation_errors(pred, data)},
        "trials": trials, "timestamp": timestamp(),
    }


def score_table(doc: dict) -> str:
    """The scores as a plain-text table, in the schema's units (SI-prefixed)."""
    lines = [f"bundle {doc['bundle']} on {doc['data']} ({doc['n_products']} products)", ""]
    head = f"{'quality':<32} {'RMSE':>12} {'nRMSE':>8} {'mean-predictor':>15} {'skill':>7}"
    sections = [("overall", doc["overall"])] + [(f"{doc['group_column']} {t}", v)
                                                for t, v in doc["trials"].items()]
    for title, sec in sections:
        lines += [f"[{title}]", head]
        for key, e in sec["qualities"].items():
            skill = "-" if e["skill"] is None else f"{e['skill']:.3f}"
            lines.append(f"{key:<32} {format_value(e['rmse'], e['unit']):>12} "
                         f"{e['rmse_normalised']:>8.4f} "
                         f"{format_value(e['rmse_predict_mean'], e['unit']):>15} {skill:>7}")
        for lab, d in sec["deviations"].items():
            lines.append(f"{'deviation ' + lab:<32} {format_value(d['rmse'], d['unit']):>12} "
                         f"{'':>8} {'true std ' + format_value(d['true_std'], d['unit']):>15}")
        lines.append("")
    lines.append("nRMSE: RMSE / the bundle's training std of the quality; mean-predictor: RMSE of "
                 "predicting the training mean; skill = 1 − RMSE / mean-predictor RMSE.")
    return "\n".join(lines)
