"""The Table-1 comparison: every model trained over several seeds, scored on held-out data.

Scores are RMSE per ``"<stage name>.<quality>"`` on normalised data (each quality divided
by its training-set standard deviation), mean ± std over seeds, as in the paper's Table 1.
For qualities whose controller target tracks an upstream quality (R2R: l2, l3 track l1),
the error of the predicted deviation (e.g. l2 − l1) is also reported in physical units,
because that is what the feed-forward controller acts on.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from koopline.model_store.dataset import LineDataset
from koopline.model_store.provenance import machine_info, timestamp
from koopline.model_store.schema import StageSchema
from koopline.model_store.units import scale_for

__all__ = ["MODELS", "EvaluationReport", "deviation_keys", "deviation_sensitivities", "evaluate",
           "make_model", "r2r_physics_sensitivities",
           "normalised_rmse", "write_report"]

log = logging.getLogger(__name__)

MODELS = ("sdk", "ann", "rf", "linear", "hybrid")






def make_model(name: str, schema: StageSchema, seed: int, sdk_overrides: dict | None = None):
    """A fresh, unfitted model by name (one of :data:`MODELS`)."""
    from koopline.model_store import baselines

    if name == "sdk":
        from koopline.model_store.sdk import SDKRegressor

        return SDKRegressor(schema, **{"progress": False, **(sdk_overrides or {}), "seed": seed})
    factories: dict[str, Callable] = {"ann": baselines.StagewiseANN, "rf": baselines.StagewiseRF,
                                      "linear": baselines.LinearSoV, "hybrid": baselines.R2RHybrid}
    if name not in factories:
        raise ValueError(f"unknown model {name!r}; known: {', '.join(MODELS)}")
    return factories[name](schema, seed=seed)


def normalised_rmse(pred: list[np.ndarray], truth: LineDataset, scale: list[np.ndarray]) -> dict[str, float]:
    """RMSE per "<stage>.<quality>" of `pred` against `truth`, divided by `scale` (per quality)."""
    out = {}
    for k, st in enumerate(truth.schema.stages):
        err = np.sqrt(((pred[k] - truth.Y[k]) ** 2).mean(axis=0)) / scale[k]
        for j, q in enumerate(st.quality_names):
            out[truth.schema.quality_key(k + 1, q)] = float(err[j])
    return out


def deviation_keys(schema: StageSchema) -> list[tuple[str, int, int, int, int]]:
    """(label, stage, index, source stage, source index) of every 'track' quality target."""
    out = []
    for k, st in enumerate(schema.stages):
        for j, q in enumerate(st.qualities):
            if q.target.kind == "track":
                sk = schema.stage_of(q.target.quality) - 1
                sj = schema.stages[sk].quality_names.index(q.target.quality)
                out.append((f"{q.name}-{q.target.quality}", k, j, sk, sj))
    return out


def deviation_errors(pred: list[np.ndarray], truth: LineDataset) -> dict[str, dict[str, float]]:
    """Errors of predicted tracked deviations (e.g. l2 − l1), physical units."""
    out = {}
    for label, k, j, sk, sj in deviation_keys(truth.schema):
        e = (pred[k][:, j] - pred[sk][:, sj]) - (truth.Y[k][:, j] - truth.Y[sk][:, sj])
        true_dev = truth.Y[k][:, j] - truth.Y[sk][:, sj]
        out[label] = {"rmse": float(np.sqrt(np.mean(e**2))), "max_abs": float(np.max(np.abs(e))),
                      "true_std": float(np.std(true_dev)),
                      "unit": truth.schema.stages[k].qualities[j].unit}
    return out


@dataclass
class EvaluationReport:
    """Scores of each model: per key a list over seeds."""

    keys: list[str]
    seeds: list[int]
    rmse: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    deviation: dict[str, dict[str, list[dict]]] = field(default_factory=dict)
    fit_seconds: dict[str, list[float]] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)

    def summary(self) -> dict:
        models = {
            m: {k: {"rmse_mean": float(np.mean(v)), "rmse_std": float(np.std(v))} for k, v in per.items()}
            for m, per in self.rmse.items()
        }
        dev = {
            m: {lab: {"rmse_mean": float(np.mean([r["rmse"] for r in rows])),
                      "rmse_std": float(np.std([r["rmse"] for r in rows])),
                      "max_abs_mean": float(np.mean([r["max_abs"] for r in rows])),
                      "true_std": rows[0]["true_std"], "unit": rows[0]["unit"]}
                for lab, rows in per.items()}
            for m, per in self.deviation.items()
        }
        return {"models": models, "deviation_error": dev,
                "fit_s_mean": {m: float(np.mean(v)) for m, v in self.fit_seconds.items()},
                "seeds": self.seeds, "skipped": self.skipped}


def evaluate(train: LineDataset, test: LineDataset, models: tuple[str, ...] | list[str] = MODELS,
             seeds: list[int] | range = range(10), sdk_overrides: dict | None = None,
             progress: bool | None = None, keep: dict | None = None) -> EvaluationReport:
    """Fit every model once per seed on `train`, score it on `test`.

    Deterministic models (``linear``) are fitted once.  A model that does not apply to the
    line (the R2R hybrid on another line) is skipped with the reason.  `keep`, if a dict,
    receives the seed-0 (first seed) predictions per model for plotting.
    """
    from koopline.model_store.sdk import Normaliser
    from koopline.model_store.settings import progress_disable
    from tqdm.auto import tqdm

    scale = Normaliser.fit(train.X, train.Y).y_std
    report = EvaluationReport(list(normalised_rmse(train.Y, train, scale)), list(seeds))
    jobs = [(m, s) for m in models for s in (list(seeds)[:1] if m == "linear" else seeds)]
    for name, seed in tqdm(jobs, desc="evaluate", disable=progress_disable(progress)):
        try:
            model = make_model(name, train.schema, seed, sdk_overrides)
        except ValueError as e:
            report.skipped[name] = str(e)
            continue
        t0 = time.perf_counter()
        model.fit(train)
        report.fit_seconds.setdefault(name, []).append(time.perf_counter() - t0)
        pred = model.predict(test)
        for key, v in normalised_rmse(pred, test, scale).items():
            report.rmse.setdefault(name, {}).setdefault(key, []).append(v)
        for lab, v in deviation_errors(pred, test).items():
            report.deviation.setdefault(name, {}).setdefault(lab, []).append(v)
        if keep is not None and name not in keep:
            keep[name] = pred
        log.info("%s seed %d: %s", name, seed, {k: round(v[-1], 4) for k, v in report.rmse[name].items()})
    return report


def write_report(report: EvaluationReport, out_dir: str | Path, *, extra: dict | None = None,
                 name: str = "prediction") -> tuple[Path, Path]:
    """Write ``<name>.json`` and ``<name>.md`` (Table-1 style) to `out_dir`."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s = report.summary()
    doc = {**s, **(extra or {}), "machine": machine_info(), "timestamp": timestamp()}
    jpath = out_dir / f"{name}.json"
    jpath.write_text(json.dumps(doc, indent=2) + "\n")

    mpath = out_dir / f"{name}.md"
    mpath.write_text(report_markdown(doc))
    return jpath, mpath


def report_markdown(doc: dict) -> str:
    """The Table-1 style Markdown of a prediction report document (``prediction.json``)."""
    s = doc
    keys = list(next(iter(s["models"].values()))) if s["models"] else []
    n_seeds = len(s["seeds"])
    data_models = [m for m in s["models"] if m != "hybrid"]
    best = {k: min(data_models, key=lambda m: s["models"][m][k]["rmse_mean"]) for k in keys} if data_models else {}
    lines = [
        "# Prediction accuracy (Table-1 style)",
        "",
        f"Normalised test RMSE (divided by the training std of each quality), mean ± std over "
        f"{n_seeds} seeds; **bold**: best data-driven model. {doc['timestamp']}, "
        f"{doc['machine']['cores']} cores, {doc['machine']['cpu_model']}.",
        "",
        "| model | " + " | ".join(keys) + " | fit s |",
        "|---|" + "---|" * (len(keys) + 1),
    ]
    for m, per in s["models"].items():
        cells = []
        for k in keys:
            c = f"{per[k]['rmse_mean']:.4f} ± {per[k]['rmse_std']:.4f}"
            cells.append(f"**{c}**" if best.get(k) == m else c)
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {s['fit_s_mean'][m]:.1f} |")
    if s["deviation_error"]:
        first = next(iter(s["deviation_error"].values()))
        labs = list(first)
        # one display scale per deviation (SI-prefixed from the quality's unit), by its true std
        scales = {lab: scale_for(first[lab]["unit"], first[lab]["true_std"]) for lab in labs}
        lines += ["", "Error of the predicted tracked deviations (what the controller cancels), "
                  "physical units: RMSE mean ± std over seeds (in brackets: mean over seeds of "
                  "the max |error|); the header gives the std of the true deviation.", "",
                  "| model | " + " | ".join(
                      f"{lab} [{scales[lab].unit}] (std {scales[lab](first[lab]['true_std']):.3g})"
                      for lab in labs) + " |",
                  "|---|" + "---|" * len(labs)]
        for m, per in s["deviation_error"].items():
            lines.append(f"| {m} | " + " | ".join(
                f"{scales[lab](per[lab]['rmse_mean']):.3g} ± {scales[lab](per[lab]['rmse_std']):.2g} "
                f"({scales[lab](per[lab]['max_abs_mean']):.3g})" for lab in labs) + " |")
    if "sdk" in s["models"]:
        behind = [f"{k} ({best[k]} {s['models'][best[k]][k]['rmse_mean']:.4f} vs sdk "
                  f"{s['models']['sdk'][k]['rmse_mean']:.4f})" for k in keys if best.get(k) != "sdk"]
        lines += ["", "The SDK is the best data-driven model on every quality." if not behind else
                  "The SDK is **not** the best data-driven model on: " + "; ".join(behind) + "."]
    for m, why in s["skipped"].items():
        lines += ["", f"Skipped {m}: {why}"]
    for section, body in doc.get("markdown", {}).items():
        lines += ["", f"## {section}", "", body]
    return "\n".join(lines) + "\n"


def plot_predictions(test: LineDataset, preds: dict[str, list[np.ndarray]], path: str | Path,
                     *, max_points: int = 1500) -> Path:
    """Fig.-4 style: predictions vs ground truth over the test products, one panel per
    quality (and per tracked deviation)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    schema = test.schema
    panels = [(schema.quality_key(k + 1, q), k, j) for k, st in enumerate(schema.stages)
              for j, q in enumerate(st.quality_names)]
    devs = deviation_keys(schema)
    n = len(panels) + len(devs)
    ncol = 2
    fig, axes = plt.subplots((n + 1) // ncol, ncol, figsize=(12, 2.4 * ((n + 1) // ncol)), squeeze=False)
    idx = np.arange(min(len(test), max_points))
    styles = {"sdk": ("tab:red", 1.3), "linear": ("tab:green", 0.7), "ann": ("tab:orange", 0.7),
              "rf": ("tab:purple", 0.7), "hybrid": ("tab:blue", 0.7)}

    def draw(ax, truth, series, unit) -> str:
        """Plot in the unit SI-prefixed to the series' variation; returns the unit shown."""
        s = scale_for(unit, np.std(truth) if np.std(truth) > 0 else truth)
        ax.plot(idx, s(truth), color="k", lw=1.6, label="ground truth", zorder=2)
        for m, v in series.items():
            c, lw = styles.get(m, (None, 0.7))
            # the SDK on top; the baselines thin and faint behind it
            ax.plot(idx, s(v), color=c, lw=lw, label=m, alpha=1.0 if m == "sdk" else 0.6,
                    zorder=3 if m == "sdk" else 1)
        return s.unit
    for ax, (title, k, j) in zip(axes.flat, panels, strict=False):
        unit = draw(ax, test.Y[k][idx, j], {m: p[k][idx, j] for m, p in preds.items()},
                    schema.stages[k].qualities[j].unit)
        ax.set_title(f"{title} [{unit}]", fontsize=9)
    for ax, (lab, k, j, sk, sj) in zip(list(axes.flat)[len(panels):], devs, strict=False):
        unit = draw(ax, test.Y[k][idx, j] - test.Y[sk][idx, sj],
                    {m: p[k][idx, j] - p[sk][idx, sj] for m, p in preds.items()},
                    schema.stages[k].qualities[j].unit)
        ax.set_title(f"deviation {lab} [{unit}]", fontsize=9)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7, ncol=3)
    for ax in axes[-1]:
        ax.set_xlabel("test product index")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def deviation_sensitivities(mean_path, schema: StageSchema, nominal: list[dict[str, float]],
                            rel_step: float = 1e-3,
                            coupling: list[dict[str, dict[str, float]]] | None = None
                            ) -> dict[str, dict[str, float]]:
    """∂(tracked deviation)/∂(controllable input) of a mean path at the nominal point.

    Central finite differences on the numpy mean path; keys ``"<deviation>"`` →
    ``"<input>"`` → value in deviation unit per input unit (e.g. um/N).  This is what the
    feed-forward controller relies on: the gain of each lever on each deviation.  With
    `coupling` (:func:`model_store.coupling.fit_input_coupling`) the dependent inputs of the
    stage move with the lever (the total, steady-state effect of a command).
    """
    x0 = [np.array([nom[n] for n in st.input_names], float) for st, nom in zip(schema.stages, nominal, strict=True)]

    def predict(xs):
        h, ys = None, []
        for k in range(schema.n_stages):
            h = mean_path.propagate_np(k, h, xs[k])
            ys.append(mean_path.predict_np(k, h))
        return ys

    out: dict[str, dict[str, float]] = {}
    for k, st in enumerate(schema.stages):
        for i, inp in enumerate(st.inputs):
            if not inp.controllable:
                continue
            step = rel_step * (inp.bounds[1] - inp.bounds[0])
            ys = []
            for sgn in (+1, -1):
                xs = [x.copy() for x in x0]
                xs[k][i] += sgn * step
                for dep, gains in (coupling[k] if coupling else {}).items():
                    xs[k][st.input_names.index(dep)] += sgn * step * gains.get(inp.name, 0.0)
                ys.append(predict(xs))
            for lab, dk, dj, sk, sj in deviation_keys(schema):
                dev = [y[dk][dj] - y[sk][sj] for y in ys]
                out.setdefault(lab, {})[inp.name] = float((dev[0] - dev[1]) / (2 * step))
    return out


def r2r_physics_sensitivities(parameters: dict, schema: StageSchema) -> dict[str, dict[str, float]]:
    """Steady-state gains of the R2R plant from its parameters (the simulator's dataset
    manifest): l_k = (t_k/AE + 1) l0 + α(θ_k − Γ0) l0, θ_k = (a θ_{k−1} + Γ_k/τ_w)/(a + 1/τ_w),
    a = v/L; tension set points act on their own span only.  Units: um per N / per K."""
    AE = parameters["width"] * parameters["thickness"] * parameters["youngs_modulus"]
    l0_um = parameters["pitch0"] * 1e6
    alpha, tau = parameters["alpha"], parameters["tau_web"]
    a = [parameters["nominal_line_speed"] / L for L in parameters["span_length"]]
    n = schema.n_stages
    # dθ_j/dΓ_k for j ≥ k
    dtheta = np.zeros((n, n))
    for k in range(n):
        dtheta[k, k] = (1 / tau) / (a[k] + 1 / tau)
        for j in range(k + 1, n):
            dtheta[j, k] = dtheta[j - 1, k] * a[j] / (a[j] + 1 / tau)
    out: dict[str, dict[str, float]] = {}
    for lab, dk, _dj, _sk, _sj in deviation_keys(schema):
        for k, st in enumerate(schema.stages):
            for inp in st.controllable:
                if inp.name == f"t{k + 1}_sp":
                    g = l0_um / AE if k == dk else 0.0
                elif inp.name == f"Gamma{k + 1}":
                    g = alpha * l0_um * dtheta[dk, k]
                else:
                    continue
                out.setdefault(lab, {})[inp.name] = float(g)
    return out
