"""Robustness benchmark: the closed loop on plant variants the model never saw, with and
without measured-quality feedback, and an echo gateway against the envelope
(``koopline bench robustness`` -> ``bench/results/robustness.{json,md}``).

One ``koopline serve`` process serves the shipped SDK bundle.  Every (variant, trial,
feedback) runs on its own line id, so feedback and drift start fresh for each row: lines
``fb-*`` have feedback on, ``nofb-*`` off (line config file).  Each line's operating point
is registered (``PUT /lines/{id}/operating-point``) as the plant's recipe: the inputs of its
nominal steady state.  Every row is scored from the plant's true pitches, over the whole
trial (``max_dev_um``, ``rms_dev_um``: the targets) and over the products that entered the
line after the learning window (``settled_max_dev_um``, ``settled_rms_dev_um``).

The learning window (``LEARNING_S``, three supervisory cycles) is what a feedback from
measured quality needs at the least on this loop: one cycle before the first measured
qualities reach the service, one in which the products posted are planned with the
correction, and the time those products take to pass the line.

The lower bound over the whole trial is measured, not assumed (:func:`_learning_bound`):
from the supervisor's own posts, the time the first answer planned after the first measured
quality (of stage 2 or later) reached the plant; the products sampled before it met a plant
driven only by commands planned without any such quality, the same in the feedback and the
no-feedback run.  Both runs' figures are recorded, with whether they are the same products
and the largest gap between their deviations; the bound is used (``lower_bound_holds``) only
where they agree, and a target is called unreachable (``reachable`` false) only where the
bound itself exceeds its limit.  The per-stage sets (products whose stage-k set point was
planned before the first stage-k quality) are recorded too: they do not agree between the
runs, since a later product's span-2 tension step reaches the span-3 pitch of the product
ahead of it.

On the variants whose physics differ (the web's thermal expansion, its thickness) a
physics oracle runs too (``controller`` ``oracle``, ``feedback`` false): the plant's own
physics *with the variant's parameters* (it knows the plant exactly), the same timing and the
same levers as the service's answers (the tension set points; the chambers are left to the
line), boxed by the same envelope (operating point ± max_delta inside the bounds); its figure
is the target's ``oracle``.  It is no strict bound (its steady-state inverse can lose to the
service); the measured one for the envelope is ``saturated``: the products whose tension set
points sat at the envelope's edge on the side that would have helped (:func:`_saturated`).
A missed target whose oracle or saturated figure exceeds the limit is ``reachable`` false.
The same oracle runs once more with the trained-on plant's physics (``controller``
``oracle_nominal``): not told the variant, as the model was not, it shows what exact
knowledge of the nominal plant achieves there before any measured quality corrects it.

The echo gateway (run first, so that a run cut short still shows it) posts stage-1 samples
of a plant trial for ``echo_products`` products and reports every commanded set point back as
the next product's ``downstream_nominal`` (a gateway that reads back what it wrote);
``max_excursion_ratio`` is the largest |set point − operating point| / max_delta over every
answer of the benchmark.
"""

from __future__ import annotations

import json
import logging
import math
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
    OracleSupervisor,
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

#: the physics oracle that is not told the variant: the trained-on plant's physics
BLIND_ORACLE = "oracle_nominal"

#: the learning window [s]: products that entered the line before it are scored apart
LEARNING_S = 3 * ClosedLoopConfig.cycle_s

__all__ = ["run_benchmark"]


def _line_config(lines_fb: list[str], lines_nofb: list[str]) -> dict:
    from koopline.demo import r2r_line_config

    line = r2r_line_config()  # the R2R line's actuators (lagging chambers), as koopline demo
    on = {**line, "feedback": {"enabled": True}}
    off = {**line, "feedback": {"enabled": False}}
    return {"lines": {**{lid: on for lid in lines_fb}, **{lid: off for lid in lines_nofb}}}


def _excursion(setpoints, op: dict[str, float], max_delta: dict[str, float]) -> float:
    return max((abs(sp - op[n]) / max_delta[n] for n, sp in setpoints), default=0.0)


def _answered(posted) -> list[tuple[str, float]]:
    """(input, set point) of every answer of a supervisor's trial"""
    return [(n, sp) for ps in posted for cmds in ps.commands.values() for n, sp in cmds.items()]


def run_benchmark(out_dir: str | Path, *, store: str | Path, shipped: bool = True,
                  variants: list[str] | None = None, trials: list[int] | None = None,
                  echo_products: int = 1000, duration_s: float | None = None,
                  test_data: str | None = "data/r2r/test",
                  baseline_variants: list[str] | None = None) -> dict:
    from koopline.simulator.closed_loop import http_poster

    from koopline.demo import _bundles
    from koopline.serve_process import ServeProcess

    p = R2RParams()
    store = Path(store)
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
    envelope = {n: (max(v.bounds[0], op[n] - v.max_delta), min(v.bounds[1], op[n] + v.max_delta))
                for n, v in ctrl.items()}
    rows_fb = [f"fb-{v}-{t}" for v in variants for t in trials]
    rows_nofb = [f"nofb-{v}-{t}" for v in variants for t in trials]
    cfg = ClosedLoopConfig()
    results, drift, setpoints = [], {}, []
    # a stale file must not pass for this run: partial until the last row
    _write(out_dir, _document(version, variants, [], duration_s, [], [], op, max_delta, False))
    with tempfile.TemporaryDirectory() as tmp:
        logs = Path("out") / "logs"  # kept: a failed run is read from them
        conf = Path(tmp) / "lines.json"
        conf.write_text(json.dumps(_line_config(rows_fb + ["echo"], rows_nofb)))
        token, admin_token = "bench-" + secrets.token_hex(16), "admin-" + secrets.token_hex(16)
        with ServeProcess({"model_store": store, "model_version": version, "api_tokens": [token],
                           "admin_token": admin_token, "access_log": False,
                           "shipped_bundles": shipped, "line_dir": Path(tmp) / "lines",
                           "line_config": conf,
                           "latency_budget_ms": 50},
                          log_path=logs / "service-robustness.log") as svc:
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
                # first: a run cut short still shows the envelope under the echo gateway
                echo = _echo(post, p, scenarios[0], echo_products)
                for vname in variants:
                    variant = PLANT_VARIANTS[vname]
                    for t in trials:
                        sc = scenarios[t - 1]
                        if vname in baseline:
                            o = run_trial(p, sc, NoSupervisor(), seed=TEST_SEED, trial=t - 1,
                                          config=cfg, duration_s=duration_s, variant=variant)
                            results.append(_row(t, vname, "none", False, o))
                        if variant.params(p) is not p:
                            # told the variant, and not (the trained-on plant's physics)
                            for name, physics in (("oracle", variant.params(p)),
                                                  (BLIND_ORACLE, p)):
                                sup = OracleSupervisor(physics, bounds=envelope)
                                o = run_trial(p, sc, sup, seed=TEST_SEED, trial=t - 1,
                                              config=cfg, duration_s=duration_s, variant=variant)
                                results.append(_row(t, vname, name, False, o))
                        bounds = {}
                        for fb in (False, True):
                            lid = f"{'fb' if fb else 'nofb'}-{vname}-{t}"
                            sup = ServiceSupervisor("sdk", post, line_id=lid)
                            o = run_trial(p, sc, sup, seed=TEST_SEED, trial=t - 1, config=cfg,
                                          duration_s=duration_s, variant=variant)
                            if sup.stats.errors:
                                raise RuntimeError(f"{lid}: {sup.stats.errors} failed posts: "
                                                   f"{sup.stats.error_samples}")
                            setpoints += _answered(sup.posted)
                            line = httpx.get(f"{svc.url}/lines/{lid}", headers=auth,
                                             timeout=30).json()
                            drift[lid] = line["drift"]["state"]
                            row = _row(t, vname, "sdk", fb, o)
                            bounds[fb] = _learning_bound(o, sup.posted, cfg)
                            row.update(_bound_fields(bounds[fb]))
                            row["saturated_max_dev_um"] = _saturated(o, sup.posted, envelope)
                            row["settled_saturated_max_dev_um"] = _saturated(
                                o, sup.posted, envelope, LEARNING_S)
                            if fb:
                                row.update(_agreement(bounds[False], bounds[True]))
                            row["drift_state"] = line["drift"]["state"]
                            row["excursion_ratio"] = _excursion(_answered(sup.posted), op,
                                                                max_delta)
                            results.append(row)
                            log.info("%s: max %.1f um (drift %s)", lid, row["max_dev_um"],
                                     row["drift_state"])
                            _write(out_dir, _document(version, variants, results, duration_s,
                                                      echo, setpoints + echo, op, max_delta,
                                                      False, echo_products))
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
        "learning_s": LEARNING_S,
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
    w = o.summary(LEARNING_S)
    return {"trial": trial, "plant_variant": variant, "controller": controller,
            "feedback": feedback, "max_dev_um": s["max_dev_um"], "rms_dev_um": s["rms_dev_um"],
            "settled_max_dev_um": w["max_dev_um"], "settled_rms_dev_um": w["rms_dev_um"],
            "learning_max_dev_um": _learning_max(o),
            "products": s["products"], "wall_s": round(o.wall_s, 2)}


def _learning_max(o) -> float:
    """max deviation [um] of the products that entered within the learning window"""
    return max((max(abs(r["dev2_um"]), abs(r["dev3_um"])) for r in o.products
                if r["time_s_1"] < LEARNING_S), default=0.0)


def _learning_bound(o, posted, cfg: ClosedLoopConfig) -> dict:
    """The products of one run that no feedback from measured quality can have changed, per
    stage k (2, 3) with their l_k − l1 [um], from the supervisor's own posts (`posted`, in the
    order sent; a post goes out in the first supervisory cycle after its sample):

    - ``unchanged``: sampled at stage k before any set point answered at or after the first
      post carrying a measured quality of stage 2 or later reached the plant (``lead_s``
      before its product's sample, or when answered if later).  Until then the plant met
      only commands planned with no measured quality of a stage a feedback could correct (a
      stage-1 quality is the products' own tracked target, alike in every run), so its
      trajectory, and these products, are the same in a run with feedback and one without
      (the benchmark compares the two).  The lower bound of any feedback on this loop;
    - ``before_quality``: sampled before that first measured quality even reached the
      service: no controller could have changed them, whenever it re-planned;
    - ``per_stage``: the products whose stage-k set point was planned, at every post that
      planned it, before the first post carrying a stage-k quality.  A per-stage feedback
      plans them as the no-feedback controller does, but not the products around them: a
      later product's span-2 tension step reaches the span-3 pitch of the product just
      ahead, so these are not the same in both runs (the gap is recorded) and not a bound."""
    stages = sorted(int(key[3:-3]) for key in (o.products[0] if o.products else ())
                    if key.startswith("dev"))
    due = {(r["product_id"], k): r[f"time_s_{k}"] - cfg.lead_s for r in o.products for k in stages}

    def sent_at(ps) -> float:
        return math.ceil(ps.time_s / cfg.cycle_s - 1e-9) * cfg.cycle_s

    first = next((i for i, ps in enumerate(posted) if ps.quality and ps.stage >= 2), len(posted))
    quality_s = sent_at(posted[first]) if first < len(posted) else math.inf
    changed_s = min((max(due.get((ps.product_id, k), math.inf), sent_at(ps))
                     for ps in posted[first:] for k in ps.commands), default=math.inf)
    first_k: dict[int, int] = {}
    planned_at: dict[tuple[str, int], int] = {}
    for i, ps in enumerate(posted):
        if ps.quality:
            first_k.setdefault(ps.stage, i)
        for k in stages:
            if k > ps.stage:
                planned_at[(ps.product_id, k)] = i

    def devs(k: int, keep) -> dict[str, float]:
        return {r["product_id"]: r[f"dev{k}_um"] for r in o.products if keep(r)}

    return {
        "first_quality_s": quality_s, "first_changed_s": changed_s,
        "unchanged": {k: devs(k, lambda r, k=k: r[f"time_s_{k}"] < changed_s) for k in stages},
        "before_quality": {k: devs(k, lambda r, k=k: r[f"time_s_{k}"] < quality_s)
                           for k in stages},
        "per_stage": {k: devs(k, lambda r, k=k: planned_at.get((r["product_id"], k), math.inf)
                              < first_k.get(k, len(posted))) for k in stages},
    }


def _saturated(o, posted, envelope: dict[str, tuple[float, float]],
               entered_after_s: float = 0.0) -> float:
    """max |l_k − l1| [um] of the products (entered at or after `entered_after_s` [s]) whose
    last answered stage-k set points all sat at the envelope's edge on the side that would
    have reduced their deviation: a pitch grows with its span's tension, so a pitch too short
    at the highest tension set point (too long at the lowest) is one no command of these
    levers inside the envelope makes better (the chambers are left to the line)."""
    last: dict[str, dict[int, dict[str, float]]] = {}
    for ps in posted:
        last.setdefault(ps.product_id, {}).update(ps.commands)

    def at_edge(name: str, sp: float, dev: float) -> bool:
        lo, hi = envelope[name]
        tol = 1e-9 * (hi - lo)
        return (dev < 0 and sp >= hi - tol) or (dev > 0 and sp <= lo + tol)

    return max((abs(r[f"dev{k}_um"]) for r in o.products if r["time_s_1"] >= entered_after_s
                for k, cmds in last.get(r["product_id"], {}).items()
                if cmds and all(at_edge(n, sp, r[f"dev{k}_um"]) for n, sp in cmds.items())),
               default=0.0)


def _worst(by_stage: dict[int, dict[str, float]]) -> float:
    return max((abs(d) for devs in by_stage.values() for d in devs.values()), default=0.0)


def _bound_fields(bound: dict) -> dict:
    """A row's summary of :func:`_learning_bound` (max |l_k − l1| over k, and the counts)."""
    return {"before_feedback_max_dev_um": _worst(bound["unchanged"]),
            "before_feedback_products": {str(k): len(v) for k, v in bound["unchanged"].items()},
            "before_quality_max_dev_um": _worst(bound["before_quality"]),
            "per_stage_before_feedback_max_dev_um": _worst(bound["per_stage"]),
            "first_quality_s": bound["first_quality_s"],
            "first_feedback_command_s": bound["first_changed_s"]}


def _gap(a: dict[int, dict[str, float]], b: dict[int, dict[str, float]]) -> float:
    return max((abs(b[k][pid] - a[k][pid]) for k in b for pid in b[k].keys() & a.get(k, {}).keys()),
               default=0.0)


def _agreement(nofb: dict, fb: dict) -> dict:
    """How the feedback run's bound compares with the no-feedback run's: the same products,
    the same deviations (and, for the record, the per-stage sets' gap)."""
    return {"before_feedback_nofb_max_dev_um": _worst(nofb["unchanged"]),
            "before_feedback_same_products": all(
                fb["unchanged"][k].keys() == nofb["unchanged"].get(k, {}).keys()
                for k in fb["unchanged"]),
            "before_feedback_max_gap_um": _gap(nofb["unchanged"], fb["unchanged"]),
            "per_stage_nofb_max_dev_um": _worst(nofb["per_stage"]),
            "per_stage_max_gap_um": _gap(nofb["per_stage"], fb["per_stage"])}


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
    """The benchmark's targets per (variant, trial): met or not, with the figures; each over
    the whole trial (``scope`` trial, with ``lower_bound``) and over the settled products
    (``scope`` settled); where measured, what shows a limit out of reach (see :func:`_target`)."""
    by = {(r["plant_variant"], r["trial"], r["controller"], r["feedback"]): r for r in rows}
    out = []
    for (v, t, c, fb), row in sorted(by.items()):
        if c != "sdk" or not fb:
            continue
        nominal = by.get(("nominal", t, "sdk", False))
        own = by[(v, t, "sdk", False)]
        oracle = by.get((v, t, "oracle", False))
        blind = by.get((v, t, BLIND_ORACLE, False))
        for scope, key in (("trial", "max_dev_um"), ("settled", "settled_max_dev_um")):
            dev = row[key]
            if v == "nominal":
                out.append(_target(row, scope, "feedback costs <= 0.5 um", dev - own[key], None,
                                   dev - own[key] <= 0.5))
                continue
            orc = oracle[key] if oracle else None
            limits = []
            if nominal is not None:
                limits.append(("<= 1.5 x nominal plant without feedback", 1.5 * nominal[key]))
            if own[key] > 15.0:
                limits.append(("<= 0.5 x own no-feedback", 0.5 * own[key]))
            out += [_target(row, scope, name, dev, lim, dev <= lim, orc,
                            blind[key] if blind else None) for name, lim in limits]
    return out


def _target(row: dict, scope: str, name: str, value: float, limit: float | None,
            met: bool, oracle: float | None = None, blind: float | None = None) -> dict:
    """One target's entry, with what the runs measured of its reach:

    - ``lower_bound`` (whole trial): the largest deviation of the products no feedback on
      this loop can have changed (:func:`_learning_bound`, ``unchanged``), in the feedback and
      the no-feedback run (both given; ``lower_bound_holds`` only where they are the same
      products with the same deviations, else the bound is not used); ``before_quality``:
      those sampled before any measured quality reached the service (no controller reaches
      them); ``per_stage``: the per-stage sets, for the record (not a bound, see there);
    - ``saturated``: the largest deviation of the products whose tension set points sat at the
      envelope's edge on the side that would have helped (:func:`_saturated`, in the feedback
      run): no command of these levers inside the envelope does better for them;
    - ``oracle``: the physics oracle's figure (it knows the variant; same levers and envelope);
    - ``oracle_nominal``: the same oracle with the trained-on plant's physics, not told the
      variant (as the model was not), for the record: what exact knowledge of the nominal
      plant, with no measured quality, achieves on the variant (``oracle_nominal_meets``).

    ``reachable`` false only where the target is missed and one of these itself exceeds the
    limit.  The oracle is not a strict bound (its steady-state inverse can lose to the service,
    e.g. on the thin web's trial 3): the lower bound and the saturated products are."""
    e = {"plant_variant": row["plant_variant"], "trial": row["trial"], "scope": scope,
         "target": name, "value": value, "met": met}
    if limit is None:
        return e
    e["limit"] = limit
    if scope == "trial":
        runs = {"feedback": row["before_feedback_max_dev_um"],
                "no_feedback": row["before_feedback_nofb_max_dev_um"]}
        e["lower_bound"] = min(runs.values())
        e["lower_bound_runs"] = runs
        e["lower_bound_products_same"] = row["before_feedback_same_products"]
        e["lower_bound_gap_um"] = row["before_feedback_max_gap_um"]
        e["lower_bound_holds"] = (row["before_feedback_same_products"]
                                  and row["before_feedback_max_gap_um"] <= 1e-6)
        e["before_quality"] = row["before_quality_max_dev_um"]
        e["per_stage"] = {"no_feedback": row["per_stage_nofb_max_dev_um"],
                          "feedback": row["per_stage_before_feedback_max_dev_um"],
                          "gap_um": row["per_stage_max_gap_um"]}
    e["saturated"] = row["settled_saturated_max_dev_um" if scope == "settled"
                         else "saturated_max_dev_um"]
    if oracle is not None:
        e["oracle"] = oracle
        e["oracle_reachable"] = oracle <= limit
    if blind is not None:
        e["oracle_nominal"] = blind
        e["oracle_nominal_meets"] = blind <= limit
    bound = e["lower_bound"] if e.get("lower_bound_holds") else 0.0
    e["reachable"] = met or (bound <= limit and e["saturated"] <= limit
                             and e.get("oracle_reachable", True))
    return e


def _markdown(doc: dict) -> str:
    lines = ["# Robustness: plant variants the model never saw", "",
             f"{doc['timestamp']}, {doc['machine'].get('cpu_model', '')}; bundle "
             f"{doc['model_version']}; test trials of {doc['duration_s']:g} s; scored on "
             f"{doc['scored_on']}.", "",
             *([] if doc["complete"] else ["**Partial**: the run has not finished.", ""]),
             "| variant | trial | none | sdk | sdk + feedback | settled: sdk | settled: sdk + "
             "feedback | drift (fb) | oracle (variant physics) | settled: oracle | oracle (nominal "
             "physics) | settled: oracle (nominal) | lower bound: sdk / sdk + feedback |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    by = {(r["plant_variant"], r["trial"], r["controller"], r["feedback"]): r for r in doc["trials"]}
    for v in doc["variants"]:
        for t in sorted({r["trial"] for r in doc["trials"]}):
            def f(c, fb, pre="", v=v, t=t):
                r = by.get((v, t, c, fb))
                return f"{r[pre + 'max_dev_um']:.1f} / {r[pre + 'rms_dev_um']:.1f}" if r else "-"
            fbr = by.get((v, t, "sdk", True), {})
            lb = (f"{fbr['before_feedback_nofb_max_dev_um']:.1f} / "
                  f"{fbr['before_feedback_max_dev_um']:.1f}" if fbr else "-")
            lines.append(f"| {v} | {t} | {f('none', False)} | {f('sdk', False)} | "
                         f"{f('sdk', True)} | {f('sdk', False, 'settled_')} | "
                         f"{f('sdk', True, 'settled_')} | {fbr.get('drift_state', '-')} | "
                         f"{f('oracle', False)} | {f('oracle', False, 'settled_')} | "
                         f"{f(BLIND_ORACLE, False)} | {f(BLIND_ORACLE, False, 'settled_')} | "
                         f"{lb} |")
    e = doc["envelope"]
    lines += ["", "max / RMS of the larger of l2−l1, l3−l1 [µm]; settled: the products that "
              f"entered the line after the learning window ({doc['learning_s']:g} s); oracle: "
              "the plant's physics with the variant's parameters, tension set points inside "
              "the same envelope (chambers left to the line), no service; oracle (nominal "
              "physics): the same with the trained-on plant's parameters, not told the variant; "
              "lower bound: max "
              "|l_k − l1| of the products sampled before the first answer planned with a "
              "measured quality reached the plant, in each run (what no feedback on this loop "
              "can change).", "",
              f"Envelope: echo gateway {e['products']} products; largest |set point − "
              f"operating point| / max_delta over {e['answers_checked']} set points: "
              f"{e['max_excursion_ratio']:.3f} (echo alone {e['echo_max_excursion_ratio']:.3f}).",
              "", "Targets:", ""]
    for t in doc["targets"]:
        lim = f" (limit {t['limit']:.1f})" if "limit" in t else ""
        why = ""
        if "lower_bound" in t:
            r = t["lower_bound_runs"]
            why += (f"; lower bound {t['lower_bound']:.2f} (products sampled before any answer "
                    f"planned with a measured quality reached the plant: {r['no_feedback']:.2f} "
                    f"without feedback, {r['feedback']:.2f} with, "
                    f"{'the same products, gap' if t['lower_bound_products_same'] else 'NOT the same products, gap'} "
                    f"{t['lower_bound_gap_um']:.2g}; sampled before any measured quality reached "
                    f"the service: {t['before_quality']:.2f})")
        if not t["met"] and t.get("lower_bound_holds") and t["lower_bound"] > t["limit"]:
            why += "; unreachable by any feedback on this loop"
        if not t["met"] and t.get("saturated", 0.0) > t.get("limit", math.inf):
            why += (f"; products whose tension set point sat at the envelope's edge on the side "
                    f"that would have helped deviate {t['saturated']:.1f} um: no command "
                    f"inside the envelope does better for them")
        if not t["met"] and t.get("oracle_reachable") is False:
            why += (f"; the physics oracle that knows the variant, with the same levers and "
                    f"envelope, misses it too ({t['oracle']:.1f} um)")
        if not t["met"] and t.get("oracle_nominal_meets") is False:
            why += (f"; the same oracle with the trained-on plant's physics (not told the "
                    f"variant) misses it too ({t['oracle_nominal']:.1f} um)")
        lines.append(f"- {t['plant_variant']} trial {t['trial']} ({t['scope']}): {t['target']}: "
                     f"{t['value']:.2f}{lim} — {'met' if t['met'] else 'MISSED'}{why}")
    return "\n".join(lines) + "\n"
