"""Training jobs: fit a model on a dataset, write it as a bundle, publish the reference set.

The reference bundles shipped in ``model_store/bundles`` are reproduced by one command::

    koopline model train-reference            # data/r2r/train and data/r2r/test

which trains the SDK (seed 0, preset ``r2r``) and the linear stream-of-variation model
on the training campaign, scores both on the test trials (metrics go into the manifests),
publishes them to the registry, makes the SDK bundle active and writes
``bench/results/training.json``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import resource
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from koopline.model_store.bundle import Bundle
from koopline.model_store.dataset import LineDataset, load_dataset
from koopline.model_store.registry import Registry
from koopline.model_store.units import format_value

__all__ = ["DEFAULT_PRESET", "PRESETS", "R2R_SDK_DEFAULTS", "TrainResult", "describe", "recipe",
           "train_bundle", "train_reference", "write_training_report"]

log = logging.getLogger(__name__)


# The R2R reference settings: the paper's latent 40 and loss weights (SDKConfig defaults);
# batch and epochs sized for the 5-minute / 2-core training budget.  Selected on the 10 %
# validation split of the training campaign (never the test trials), mean nRMSE over the six
# qualities, splits of seeds 0 and 1: the linear skip path (the R2R physics is nearly linear;
# 0.0297 vs 0.0300 alone), early-stopping patience 80 instead of 30 (0.0287) and a smaller
# initial σ̂ (ln σ̂ = −6: 0.0286; seed-1 split 0.0272 vs 0.0277 for the plain SDK).
R2R_SDK_DEFAULTS: dict = {"batch_size": 512, "max_epochs": 300, "patience": 80,
                          "linear_skip": True, "init_log_sigma": -6.0}

#: The training recipes, by name: SDK settings applied over :class:`model_store.sdk.SDKConfig`'s
#: defaults.  ``default`` (SDKConfig as it is: the paper's architecture and loss weights) is
#: what `koopline model train` and `koopline model evaluate` use unless ``--preset`` names
#: another; a line's tuned settings are a named preset (``r2r``: the reference bundles,
#: `koopline model train-reference`).  ``--set``/``--config``/``--epochs`` go on top.  The
#: preset and the resolved settings are recorded in the bundle manifest (``training.recipe``).
DEFAULT_PRESET = "default"
PRESETS: dict[str, dict] = {DEFAULT_PRESET: {}, "r2r": R2R_SDK_DEFAULTS}


def recipe(preset: str = DEFAULT_PRESET, overrides: dict | None = None) -> dict:
    """The SDK settings of `preset` with `overrides` on top (raises for an unknown preset)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown training preset {preset!r}; presets: {', '.join(PRESETS)}")
    return {**PRESETS[preset], **(overrides or {})}


@dataclass(frozen=True)
class TrainResult:
    bundle_path: Path
    fit_seconds: float
    epochs: int
    metrics: dict


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far [MB]."""
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024 if sys.platform != "darwin" else kb / 2**20


def _fit(kind: str, train: LineDataset, overrides: dict, seed: int, progress: bool | None):
    from koopline.model_store.evaluate import make_model

    model = make_model(kind, train.schema, seed, {"progress": progress, **overrides})
    t0 = time.perf_counter()
    model.fit(train)
    return model, time.perf_counter() - t0


def _physics_parameters(data_dir: Path | None) -> dict | None:
    """Plant parameters recorded by the simulator in a dataset's manifest.json, if any."""
    if data_dir is None:
        return None
    p = Path(data_dir) / "manifest.json"
    try:
        return json.loads(p.read_text()).get("parameters") if p.is_file() else None
    except (json.JSONDecodeError, AttributeError):
        return None


def _metrics(model, train: LineDataset, test: LineDataset | None, coupling, nominal) -> dict:
    from koopline.model_store.evaluate import (
        deviation_errors,
        deviation_sensitivities,
        normalised_rmse,
        r2r_physics_sensitivities,
    )
    from koopline.model_store.sdk import Normaliser

    out: dict = {}
    mp = model.to_mean_path()
    out["sensitivities"] = deviation_sensitivities(mp, train.schema, nominal, coupling=coupling)
    params = _physics_parameters(Path(train.source).parent if train.source else None)
    if params is not None:
        try:
            out["sensitivities_plant_physics"] = r2r_physics_sensitivities(params, train.schema)
        except (KeyError, TypeError, ZeroDivisionError):
            pass  # not an R2R dataset
    if test is not None:
        pred = model.predict(test)
        out.update({"test_nrmse": normalised_rmse(pred, test, Normaliser.fit(train.X, train.Y).y_std),
                    "test_deviation_error": deviation_errors(pred, test),
                    "test_data_fingerprint": test.fingerprint})
    return out


def train_bundle(train: LineDataset, out: str | Path, *, kind: str = "sdk", seed: int = 0,
                 overrides: dict | None = None, test: LineDataset | None = None,
                 version: str | None = None, preset: str = DEFAULT_PRESET,
                 progress: bool | None = None) -> TrainResult:
    """Fit a model of `kind` ('sdk' or 'linear') on `train` and write it as a bundle at `out`.

    An SDK is trained with the recipe ``recipe(preset, overrides)``; both are recorded in
    the manifest (``training.recipe``).  `progress`: the training bar, None = only on a
    terminal."""
    from koopline.model_store.baselines import export_linear_bundle
    from koopline.model_store.sdk import export_bundle

    if kind not in ("sdk", "linear"):
        raise ValueError(f"bundles can be made of kind 'sdk' or 'linear', not {kind!r}")
    from koopline.model_store.coupling import fit_input_coupling

    settings = recipe(preset, overrides) if kind == "sdk" else {}
    model, secs = _fit(kind, train, settings, seed, progress)
    coupling = fit_input_coupling(train)
    mp = model.to_mean_path()
    nominal = [{n: float(v) for n, v in zip(st.input_names, w.x_mean, strict=True)}
               for st, w in zip(train.schema.stages, mp.stages, strict=True)]
    metrics = _metrics(model, train, test, coupling, nominal)
    common = dict(data_fingerprint=train.fingerprint, metrics=metrics, version=version,
                  input_coupling=coupling)
    if kind == "sdk":
        path = export_bundle(model, out, nominal_inputs=nominal,
                             recipe={"preset": preset, "settings": settings}, **common)
        epochs = len(model.history_)
    else:
        path = export_linear_bundle(model, out, **common)
        epochs = 0
    log.info("trained %s in %.1f s; bundle %s", kind, secs, path)
    return TrainResult(Path(path), secs, epochs, metrics)


def train_reference(train_dir: str | Path, test_dir: str | Path | None, registry: Registry,
                    results_dir: str | Path | None = None, overrides: dict | None = None,
                    preset: str = "r2r", progress: bool | None = None) -> dict[str, str]:
    """Train, publish and activate the reference bundles of the R2R line (preset ``r2r``) in
    `registry`; returns kind -> version."""
    from koopline.model_store.provenance import machine_info, timestamp

    train = load_dataset(train_dir)
    test = load_dataset(test_dir) if test_dir is not None else None
    line = train.schema.line
    overrides = recipe(preset, overrides)
    versions: dict[str, str] = {}
    timings: dict[str, TrainResult] = {}
    with tempfile.TemporaryDirectory(prefix="koopline-staging-") as tmp:
        for kind in ("sdk", "linear"):
            version = f"{line}-{kind}-{train.fingerprint[:10]}"
            if kind == "sdk":  # the settings are part of what a version names
                version += "-" + hashlib.sha256(json.dumps(overrides, sort_keys=True).encode()).hexdigest()[:6]
            res = train_bundle(train, Path(tmp) / kind, kind=kind, seed=0, overrides=overrides,
                               test=test, version=version, preset=preset, progress=progress)
            size = sum(p.stat().st_size for p in res.bundle_path.rglob("*") if p.is_file())
            log.info("%s bundle: %.2f MB", kind, size / 1e6)
            versions[kind] = registry.publish(res.bundle_path)
            timings[kind] = res
    registry.activate(versions["sdk"])
    if results_dir is not None:
        sdk = timings["sdk"]
        doc = {"train_s": round(sdk.fit_seconds, 2), "peak_rss_mb": round(peak_rss_mb(), 1),
               "epochs": sdk.epochs, "n_products": len(train), "dataset": str(train_dir),
               "data_fingerprint": train.fingerprint, "preset": preset, "sdk_config": overrides,
               "linear_train_s": round(timings["linear"].fit_seconds, 3),
               "bundles": versions, "machine": machine_info(), "timestamp": timestamp()}
        write_training_report(results_dir, doc, registry)
    return versions


def write_training_report(results_dir: str | Path, doc: dict, registry: Registry) -> Path:
    """Write training.json and training.md (with the deviation gains of the reference
    bundles against the plant physics) to `results_dir`."""
    out = Path(results_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "training.json").write_text(json.dumps(doc, indent=2) + "\n")
    versions = doc["bundles"]
    lines = [
        "# SDK training cost", "",
        f"`koopline model train-reference` on {doc['n_products']} products ({doc['dataset']}): "
        f"{doc['train_s']} s wall for {doc['epochs']} epochs (early stopping), peak RSS "
        f"{doc['peak_rss_mb']} MB, {doc['machine']['cores']} cores ({doc['machine']['cpu_model']}), "
        f"{doc['timestamp']}. Target: ≤ 300 s, ≤ 4 GB.", "",
        f"Published bundles: {', '.join(versions.values())} (active: {versions['sdk']}).", "",
        "## Gains of the controllable inputs on the tracked deviations", "",
        "At the bundle's nominal point, with the fitted input coupling (e.g. u3 follows t3_sp); "
        "plant physics (R2R only) = steady-state relations with the simulator's parameters.", "",
        "| bundle | deviation | " + " | ".join(["input", "model", "plant physics"]) + " |",
        "|---|---|---|---|---|",
    ]
    errors = []
    for kind, v in versions.items():
        m = registry.open(v, verify=False).manifest.metrics
        phys = m.get("sensitivities_plant_physics", {})
        for lab, gains in m.get("sensitivities", {}).items():
            for name, g in gains.items():
                ref = phys.get(lab, {}).get(name)
                unit = gain_unit(registry.open(v, verify=False).schema, lab, name)
                lines.append(f"| {kind} | {lab} | {name} | {g:.3f} {unit} | "
                             f"{'' if ref is None else f'{ref:.3f}'} |")
        dev = m.get("test_deviation_error", {})
        if dev:
            errors.append(f"- {kind}: " + ", ".join(
                f"{lab} RMSE {format_value(d['rmse'], d['unit'])} "
                f"(max {format_value(d['max_abs'], d['unit'])})" for lab, d in dev.items()))
    lines += [""]
    if errors:
        lines += ["Test-trial error of the predicted deviations:", "", *errors]
    path = out / "training.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def gain_unit(schema, deviation: str, input_name: str) -> str:
    """Unit of a deviation gain: the deviation's quality unit per the input's unit."""
    from koopline.model_store.units import ratio_unit

    quality = deviation.split("-", 1)[0]
    by = {v.name: v for st in schema.stages for v in [*st.inputs, *st.qualities]}
    q, i = by.get(quality), by.get(input_name)
    return ratio_unit(q.unit if q else "", i.unit if i else "")


def describe(bundle: Bundle) -> str:
    """Human-readable summary of a bundle (for `koopline model show`): values in the
    schema's units, SI-prefixed where the unit takes a prefix."""
    m = bundle.manifest
    lines = [f"version:      {m.version}", f"kind:         {m.kind}", f"line:         {m.schema.line}",
             f"created:      {m.created}", f"content hash: {bundle.content_hash}",
             f"latent dims:  {m.latent_dims}", f"data:         {m.data_fingerprint or '-'}",
             "stages:"]
    for k, (st, nom) in enumerate(zip(m.schema.stages, m.nominal_inputs, strict=True), start=1):
        ins = ", ".join(f"{n}={format_value(nom[n], i.unit, digits=4)}" + ("*" if i.controllable else "")
                        for n, i in zip(st.input_names, st.inputs, strict=True))
        lines.append(f"  {k} {st.name}: X_nom [{ins}] -> {st.quality_names}")
    lines.append("  (* controllable)")
    rec = m.training.get("recipe")
    if rec:
        settings = ", ".join(f"{k}={v}" for k, v in rec.get("settings", {}).items()) or "SDKConfig defaults"
        lines.append(f"recipe:       preset {rec.get('preset')!r} ({settings})")
    nr = m.metrics.get("test_nrmse")
    if nr:
        lines.append("test normalised RMSE: " + ", ".join(f"{k}={v:.4f}" for k, v in nr.items()))
    dv = m.metrics.get("test_deviation_error")
    if dv:
        lines.append("test deviation error: " + ", ".join(
            f"{k} rmse={format_value(v['rmse'], v['unit'])}" for k, v in dv.items()))
    sens = m.metrics.get("sensitivities")
    if sens:
        phys = m.metrics.get("sensitivities_plant_physics", {})
        lines.append("deviation gains per controllable input at X_nom (model"
                     + (" [R2R plant physics]):" if phys else "):"))
        for lab, g in sens.items():
            lines.append(f"  {lab}: " + ", ".join(
                f"{n}={v:.3g} {gain_unit(m.schema, lab, n)}"
                + (f" [{phys[lab][n]:.3g}]" if n in phys.get(lab, {}) else "")
                for n, v in g.items()))
    if m.input_coupling and any(m.input_coupling):
        lines.append("input coupling: " + "; ".join(
            f"{dep} += " + " + ".join(f"{g:.4g}·Δ{c}" for c, g in gains.items())
            for stage in m.input_coupling for dep, gains in stage.items()))
    lines.append("files: " + ", ".join(f"{p} ({(bundle.path / p).stat().st_size // 1024} KiB)"
                                      for p in sorted(m.files)))
    return "\n".join(lines)
