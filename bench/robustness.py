"""Robustness benchmark: the closed loop on plant variants the model never saw, with and
without measured-quality feedback, and an echo gateway against the envelope
(``koopline bench robustness`` -> ``bench/results/robustness.{json,md}``).

One ``koopline serve`` process serves the shipped SDK bundle.  Every (variant, trial,
feedback) runs on its own line id, so feedback and drift start fresh for each row: lines
``fb-*`` have feedback on, ``nofb-*`` off (line config file).  Each line's operating point
is registered (``PUT /lines/{id}/operating-point``) as the plant's recipe: the inputs of its
nominal steady state.  Every row is scored from the plant's true pitches.

The echo gateway posts stage-1 samples of a plant trial for ``echo_products`` products and
reports every commanded set point back as the next product's ``downstream_nominal`` (a
gateway that reads back what it wrote); ``max_excursion_ratio`` is the largest
|set point − operating point| / max_delta over every answer of the benchmark.
"""

from __future__ import annotations

import json
import logging
import secrets
import tempfile
import time
from pathlib import Path

import httpx
from koopline.model_store.provenance import machine_info, timestamp
from koopline.simulator.closed_loop import (
    TEST_SEED,
    ClosedLoopConfig,
    NoSupervisor,
    ServiceSupervisor,
    calibrated_test_trials,
    run_trial,
)
from koopline.simulator.params import R2RParams
from koopline.simulator.r2r_plant import R2RPlant
from koopline.simulator.r2r_schema import r2r_schema
from koopline.simulator.steady_state import nominal_stage_values
from koopline.simulator.variants import PLANT_VARIANTS

log = logging.getLogger(__name__)

__all__ = ["run_benchmark"]


def _line_config(lines_fb: list[str], lines_nofb: list[str]) -> dict:
    on = {"feedback": {"enabled": True}}
    off = {"feedback": {"enabled": False}}
    return {"lines": {**{lid: on for lid in lines_fb}, **{lid: off for lid in lines_nofb}}}


class _Recorder:
    """Wraps a post callable: keeps every answer's set points (envelope check) and the
    line's drift state after the trial."""

    def __init__(self, post):
        self._post = post
        self.setpoints: list[tuple[str, float]] = []

    def __call__(self, stage: int, body: dict) -> dict:
        ans = self._post(stage, body)
        for cmds in ans.get("commands", {}).values():
            for name, c in cmds.items():
                self.setpoints.append((name, float(c["setpoint"])))
        return ans


def _excursion(setpoints, op: dict[str, float], max_delta: dict[str, float]) -> float:
    return max((abs(sp - op[n]) / max_delta[n] for n, sp in setpoints), default=0.0)


def run_benchmark(out_dir: str | Path = "bench/results", *, store: str | Path | None = None,
                  shipped: bool = True,
                  variants: list[str] | None = None, trials: list[int] | None = None,
                  echo_products: int = 1000, duration_s: float | None = None,
                  test_data: str | None = "data/r2r/test",
                  baseline_variants: list[str] | None = None) -> dict:
    from koopline.simulator.closed_loop import http_poster

    from koopline.demo import ROOT, _bundles
    from koopline.serve_process import ServeProcess

    p = R2RParams()
    store = Path(store) if store else ROOT / "model_store" / "bundles"
    version = _bundles(store, shipped)["sdk"]
    scenarios = calibrated_test_trials(p, test_data)
    _keep_calibration(p, scenarios)
    variants = variants or list(PLANT_VARIANTS)
    baseline = set(variants if baseline_variants is None else baseline_variants)
    trials = trials or [1, 2, 3]
    schema = r2r_schema()
    ctrl = {v.name: v for st in schema.stages for v in st.controllable}
    xs, _ = nominal_stage_values(p)
    recipe = {n: v for x in xs for n, v in x.items()}
    op = {n: recipe[n] for n in ctrl}
    max_delta = {n: v.max_delta for n, v in ctrl.items()}
    rows_fb = [f"fb-{v}-{t}" for v in variants for t in trials]
    rows_nofb = [f"nofb-{v}-{t}" for v in variants for t in trials]
    cfg = ClosedLoopConfig()
    results, drift, setpoints = [], {}, []
    with tempfile.TemporaryDirectory() as tmp:
        conf = Path(tmp) / "lines.json"
        conf.write_text(json.dumps(_line_config(rows_fb + ["echo"], rows_nofb)))
        token, admin_token = "bench-" + secrets.token_hex(16), "admin-" + secrets.token_hex(16)
        with ServeProcess({"model_store": store, "model_version": version, "api_tokens": [token],
                           "admin_token": admin_token, "access_log": False,
                           "shipped_bundles": shipped, "line_dir": Path(tmp) / "lines",
                           "line_config": conf,
                           "latency_budget_ms": 50},
                          log_path=Path(tmp) / "logs" / "service-robustness.log") as svc:
            svc.wait_ready()
            admin = {"Authorization": f"Bearer {admin_token}"}
            auth = {"Authorization": f"Bearer {token}"}
            for lid in [*rows_fb, *rows_nofb, "echo"]:
                r = httpx.put(f"{svc.url}/lines/{lid}/operating-point", headers=admin,
                              json={"values": recipe, "changed_by": "bench-robustness",
                                    "comment": "the plant's nominal recipe"}, timeout=30)
                r.raise_for_status()
            post, close = http_poster(svc.url, token, timeout_s=30.0)
            try:
                for vname in variants:
                    variant = PLANT_VARIANTS[vname]
                    for t in trials:
                        sc = scenarios[t - 1]
                        if vname in baseline:
                            o = run_trial(p, sc, NoSupervisor(), seed=TEST_SEED, trial=t - 1,
                                          config=cfg, duration_s=duration_s, variant=variant)
                            results.append(_row(t, vname, "none", False, o))
                        for fb in (False, True):
                            lid = f"{'fb' if fb else 'nofb'}-{vname}-{t}"
                            rec = _Recorder(post)
                            sup = ServiceSupervisor("sdk", rec, line_id=lid)
                            o = run_trial(p, sc, sup, seed=TEST_SEED, trial=t - 1, config=cfg,
                                          duration_s=duration_s, variant=variant)
                            if sup.stats.errors:
                                raise RuntimeError(f"{lid}: {sup.stats.errors} failed posts: "
                                                   f"{sup.stats.error_samples}")
                            setpoints += rec.setpoints
                            line = httpx.get(f"{svc.url}/lines/{lid}", headers=auth,
                                             timeout=30).json()
                            drift[lid] = line["drift"]["state"]
                            row = _row(t, vname, "sdk", fb, o)
                            row["drift_state"] = line["drift"]["state"]
                            row["excursion_ratio"] = _excursion(rec.setpoints, op, max_delta)
                            results.append(row)
                            log.info("%s: max %.1f um (drift %s)", lid, row["max_dev_um"],
                                     row["drift_state"])
                            _write(out_dir, _document(version, variants, results, duration_s,
                                                      None, setpoints, op, max_delta, False))
                echo = _echo(post, p, scenarios[0], echo_products)
            finally:
                close()
    doc = _document(version, variants, results, duration_s, echo, setpoints + echo, op,
                    max_delta, True, echo_products)
    _write(out_dir, doc)
    return doc


def _document(version, variants, results, duration_s, echo, setpoints, op, max_delta,
              complete: bool, products: int = 0) -> dict:
    return {
        "benchmark": "robustness",
        "complete": complete,
        "machine": machine_info(),
        "timestamp": timestamp(),
        "model_version": version,
        "scored_on": "the plant's true pitches (no sensor noise or offset)",
        "duration_s": duration_s or 300.0,
        "variants": {v: PLANT_VARIANTS[v].description for v in variants},
        "trials": results,
        "envelope": {"products": products,
                     "max_excursion_ratio": _excursion(setpoints, op, max_delta),
                     "echo_max_excursion_ratio": _excursion(echo or (), op, max_delta),
                     "answers_checked": len(setpoints)},
        "targets": _targets(results),
    }


def _write(out_dir, doc: dict) -> None:
    """The results so far (``complete`` false until the last row and the echo run)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "robustness.json").write_text(json.dumps(doc, indent=1) + "\n")
    (out / "robustness.md").write_text(_markdown(doc))


def _keep_calibration(p: R2RParams, scenarios) -> None:
    """The calibrated test trials as a manifest ``--test-data out/robustness-test-trials``
    reads again (calibrating takes minutes)."""
    from dataclasses import asdict

    d = Path("out") / "robustness-test-trials"
    d.mkdir(parents=True, exist_ok=True)
    (d / "manifest.json").write_text(json.dumps(
        {"parameters": asdict(p), "scenarios": [s.to_dict() for s in scenarios]}) + "\n")


def _row(trial: int, variant: str, controller: str, feedback: bool, o) -> dict:
    s = o.summary()
    return {"trial": trial, "plant_variant": variant, "controller": controller,
            "feedback": feedback, "max_dev_um": s["max_dev_um"], "rms_dev_um": s["rms_dev_um"],
            "products": s["products"], "wall_s": round(o.wall_s, 2)}


def _echo(post, p: R2RParams, scenario, n: int) -> list[tuple[str, float]]:
    """`n` stage-1 posts whose downstream_nominal is the previous answer's set points."""
    plant = R2RPlant(p, scenario, seed=TEST_SEED, trial=0)
    run = f"{int(time.time() * 1e3) % 10**10:010d}"
    last: dict[int, dict[str, float]] = {}
    out: list[tuple[str, float]] = []
    samples: list = []
    i = 0
    while i < n:
        if not samples:
            plant.run_until(plant.time_s + 10.0)
            samples = [s for s in plant.pop_product_samples() if s.stage == 1]
            continue
        s = samples.pop(0)
        body = {"product_id": f"echo{run}-{i}", "line_id": "echo", "measurements": s.inputs,
                "quality": s.qualities}
        if last:
            body["downstream_nominal"] = last
        ans = post(1, body)
        last = {int(k): {name: float(c["setpoint"]) for name, c in cmds.items()}
                for k, cmds in ans["commands"].items()}
        out += [(name, sp) for cmds in last.values() for name, sp in cmds.items()]
        i += 1
    return out


def _targets(rows: list[dict]) -> list[dict]:
    """The benchmark's targets per (variant, trial): met or not, with the figures."""
    by = {(r["plant_variant"], r["trial"], r["controller"], r["feedback"]): r["max_dev_um"]
          for r in rows}
    out = []
    for (v, t, c, fb), dev in sorted(by.items()):
        if c != "sdk" or not fb:
            continue
        nominal_nofb = by.get(("nominal", t, "sdk", False))
        own_nofb = by[(v, t, "sdk", False)]
        if v == "nominal":
            out.append({"plant_variant": v, "trial": t, "target": "feedback costs <= 0.5 um",
                        "value": dev - own_nofb, "met": dev - own_nofb <= 0.5})
            continue
        if nominal_nofb is not None:
            out.append({"plant_variant": v, "trial": t,
                        "target": "<= 1.5 x nominal plant without feedback",
                        "value": dev, "limit": 1.5 * nominal_nofb, "met": dev <= 1.5 * nominal_nofb})
        if own_nofb > 15.0:
            out.append({"plant_variant": v, "trial": t, "target": "<= 0.5 x own no-feedback",
                        "value": dev, "limit": 0.5 * own_nofb, "met": dev <= 0.5 * own_nofb})
    return out


def _markdown(doc: dict) -> str:
    lines = ["# Robustness: plant variants the model never saw", "",
             f"{doc['timestamp']}, {doc['machine'].get('cpu_model', '')}; bundle "
             f"{doc['model_version']}; test trials of {doc['duration_s']:g} s; scored on "
             f"{doc['scored_on']}.", "",
             "| variant | trial | none | sdk | sdk + feedback | drift (fb) |",
             "|---|---|---|---|---|---|"]
    by = {(r["plant_variant"], r["trial"], r["controller"], r["feedback"]): r for r in doc["trials"]}
    for v in doc["variants"]:
        for t in sorted({r["trial"] for r in doc["trials"]}):
            def f(c, fb, v=v, t=t):
                r = by.get((v, t, c, fb))
                return f"{r['max_dev_um']:.1f} / {r['rms_dev_um']:.1f}" if r else "-"
            d = by.get((v, t, "sdk", True), {}).get("drift_state", "-")
            lines.append(f"| {v} | {t} | {f('none', False)} | {f('sdk', False)} | "
                         f"{f('sdk', True)} | {d} |")
    e = doc["envelope"]
    lines += ["", "max / RMS of the larger of l2−l1, l3−l1 [µm].", "",
              f"Envelope: echo gateway {e['products']} products; largest |set point − "
              f"operating point| / max_delta over {e['answers_checked']} set points: "
              f"{e['max_excursion_ratio']:.3f} (echo alone {e['echo_max_excursion_ratio']:.3f}).",
              "", "Targets:", ""]
    for t in doc["targets"]:
        lim = f" (limit {t['limit']:.1f})" if "limit" in t else ""
        lines.append(f"- {t['plant_variant']} trial {t['trial']}: {t['target']}: "
                     f"{t['value']:.2f}{lim} — {'met' if t['met'] else 'MISSED'}")
    return "\n".join(lines) + "\n"
