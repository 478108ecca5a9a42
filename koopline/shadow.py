"""Shadow mode (`koopline shadow`): run the controller beside a line on its recorded data.

Before a plant closes the loop it replays a recorded dataset (CSV or Parquet, any line)
through a running service, as the line's gateway would: products enter in the order of the
file, one per tick, and each tick posts every product in the line at its next stage (a
pipeline: product *i* at stage *k* while product *i − 1* is at stage *k + 1*).  Each post
carries the product's recorded measurements and qualities of that stage, and as the
planned settings of the later stages (``downstream_nominal``) the set points the line
actually ran, so that the answer says what the controller would have changed
(recommended − actual) and what it predicts with and without the change.  Once a product
is through, ``GET /products/{id}`` gives the model's prediction of every quality.

Output: ``shadow.json`` (every post and the summary) and ``shadow.html``, one self-contained
page (plots as inline PNG): measured vs predicted per quality, recommended vs actual set
points, predicted deviations with and without the commands, solver status, fallbacks and
deadlines.  All values are in the units of the served schema, SI-prefixed for reading.

This is a client: it reads the service's wire contracts only (never the model or the
controller), over HTTP.
"""

from __future__ import annotations

import argparse
import base64
import datetime as _dt
import html
import io
import json
import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from koopline.model_store.dataset import column_problems, find_data_file, read_table
from koopline.model_store.provenance import timestamp
from koopline.model_store.schema import StageSchema
from koopline.model_store.units import format_value, scale_for
from koopline.service.contracts import (
    ID_PATTERN,
    ErrorBody,
    MeasurementResponse,
    ProductRecord,
    SchemaResponse,
)

__all__ = ["ShadowRun", "register", "replay", "write_report"]

log = logging.getLogger(__name__)


@dataclass
class ShadowRun:
    """What a replay collected (JSON-ready through :meth:`to_json`)."""

    service: str
    data: str
    line_id: str
    model_version: str
    schema: StageSchema
    nominal: dict[int, dict[str, float]]
    rows: dict[str, np.ndarray]
    product_ids: list[str]
    answers: dict[tuple[int, int], MeasurementResponse] = field(default_factory=dict)
    errors: list[dict] = field(default_factory=list)
    predicted: dict[int, dict[str, float]] = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def n(self) -> int:
        return len(self.product_ids)

    def to_json(self) -> dict:
        posts = [{"product": self.product_ids[i], "row": i, "stage": k,
                  **json.loads(a.model_dump_json())} for (i, k), a in sorted(self.answers.items())]
        return {"service": self.service, "data": self.data, "line_id": self.line_id,
                "model_version": self.model_version, "line": self.schema.line,
                "n_products": self.n, "wall_s": round(self.wall_s, 3), "timestamp": timestamp(),
                "summary": summarise(self), "errors": self.errors, "posts": posts}


# --- the replay ---------------------------------------------------------------------------
def _get(client: httpx.Client, path: str, **kw) -> httpx.Response:
    r = client.get(path, **kw)
    if r.status_code != 200:
        raise ValueError(f"GET {client.base_url}{path}: HTTP {r.status_code}: {_message(r)}")
    return r


def _message(r: httpx.Response) -> str:
    try:
        return ErrorBody.model_validate_json(r.content).message
    except ValueError:
        return r.text[:200]


def replay(service: str, data: str | Path, *, token: str | None = None, line_id: str = "shadow",
           id_prefix: str | None = None, limit: int | None = None, timeout_s: float = 10.0,
           send_quality: bool = True) -> ShadowRun:
    """Replay the products of `data` through the service at `service` (see the module doc)."""
    import re

    if not re.fullmatch(ID_PATTERN, line_id):
        raise ValueError(f"--line-id {line_id!r} is not a valid line id (pattern {ID_PATTERN})")
    table_path = find_data_file(data)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    with httpx.Client(base_url=service.rstrip("/"), headers=headers, timeout=timeout_s) as client:
        try:
            served = SchemaResponse.model_validate_json(_get(client, "/schema").content)
        except httpx.TransportError as e:
            raise ValueError(f"cannot reach the service at {service}: {e}") from None
        schema = StageSchema.model_validate(served.schema_)
        cols = read_table(table_path)
        problems = [p.message for p in column_problems(schema, cols, check_ranges=False)]
        if problems:
            raise ValueError(f"{table_path} does not fit the served line {schema.line!r}: "
                             + "; ".join(problems))
        n = len(next(iter(cols.values())))
        n = min(n, limit) if limit else n
        ids_raw = (cols[schema.id_column] if schema.id_column in cols else np.arange(n))[:n]
        prefix = id_prefix if id_prefix is not None else _dt.datetime.now(_dt.UTC).strftime("s%H%M%S-")
        pids = [f"{prefix}{v}" for v in ids_raw]
        bad = [p for p in pids if not re.fullmatch(ID_PATTERN, p)]
        if bad:
            raise ValueError(f"product ids {bad[:3]} are not valid ids (pattern {ID_PATTERN})")
        if len(set(pids)) != len(pids):
            raise ValueError(f"{table_path}: product ids in {schema.id_column!r} repeat")
        run = ShadowRun(service, str(table_path), line_id, served.model_version, schema,
                        served.nominal_inputs,
                        {name: np.asarray(cols[name], float)[:n]
                         for name in [*schema.input_names, *schema.quality_names]}, pids)
        N = schema.n_stages
        failed: set[int] = set()
        t0 = time.perf_counter()
        for tick in range(n + N - 1):
            for k in range(N, 0, -1):  # downstream first: the line's order within a tick
                i = tick - (k - 1)
                if not 0 <= i < n or i in failed:
                    continue
                body = _request(run, i, k, send_quality)
                r = client.post(f"/stages/{k}/measurements", json=body)
                if r.status_code == 200:
                    run.answers[i, k] = MeasurementResponse.model_validate_json(r.content)
                else:
                    failed.add(i)
                    run.errors.append({"product": pids[i], "row": i, "stage": k,
                                       "status": r.status_code, "message": _message(r)})
                    log.warning("product %s stage %d: HTTP %d %s", pids[i], k, r.status_code,
                                _message(r))
            done = tick - (N - 1)
            if 0 <= done < n and done not in failed:
                rec = ProductRecord.model_validate_json(_get(
                    client, f"/products/{pids[done]}", params={"line_id": line_id}).content)
                run.predicted[done] = {q: v for s in rec.stages for q, v in s.predicted_quality.items()}
        run.wall_s = time.perf_counter() - t0
    return run


def _request(run: ShadowRun, i: int, k: int, send_quality: bool) -> dict:
    sch = run.schema
    st = sch.stage(k)
    body: dict = {"product_id": run.product_ids[i], "line_id": run.line_id,
                  "measurements": {v: float(run.rows[v][i]) for v in st.input_names}}
    if send_quality:
        body["quality"] = {q: float(run.rows[q][i]) for q in st.quality_names}
    plan = {j: {inp.name: float(run.rows[inp.name][i]) for inp in sch.stage(j).controllable}
            for j in range(k + 1, sch.n_stages + 1)}
    plan = {j: v for j, v in plan.items() if v}
    if plan:
        body["downstream_nominal"] = plan
    return body


# --- the summary --------------------------------------------------------------------------
def _rms(a) -> float:
    a = np.asarray(a, float)
    return float(np.sqrt(np.mean(a**2))) if a.size else float("nan")


def _last_commands(run: ShadowRun, j: int) -> dict[str, np.ndarray]:
    """Per controllable input of stage j: the set point recommended by the product's last
    post before stage j (stage j − 1), NaN where there was none."""
    out = {}
    for inp in run.schema.stage(j).controllable:
        out[inp.name] = np.array([
            a.commands[j][inp.name].setpoint if (a := run.answers.get((i, j - 1))) is not None
            and j in a.commands and inp.name in a.commands[j] else np.nan
            for i in range(run.n)])
    return out


def _deviations(run: ShadowRun, j: int, q: str) -> tuple[np.ndarray, np.ndarray]:
    """Predicted deviation of quality q (stage j) without/with the commands, from each
    product's stage j − 1 answer."""
    w, wo = np.full(run.n, np.nan), np.full(run.n, np.nan)
    for i in range(run.n):
        a = run.answers.get((i, j - 1))
        if a is not None and q in a.predicted_deviation.get(j, {}):
            d = a.predicted_deviation[j][q]
            wo[i], w[i] = d.without, d.with_
    return wo, w


def summarise(run: ShadowRun) -> dict:
    """Headline figures of a replay: prediction error, commands and the envelope, predicted
    improvement per quality, solver status, fallbacks, deadlines."""
    sch = run.schema
    answers = list(run.answers.values())
    solve = np.array([a.solver.solve_ms for a in answers if a.solver.status != "none"])
    status: dict[str, int] = {}
    for a in answers:
        status[a.solver.status] = status.get(a.solver.status, 0) + 1
    quality = {}
    for k, st in enumerate(sch.stages, start=1):
        for q in st.qualities:
            pred = np.array([run.predicted.get(i, {}).get(q.name, np.nan) for i in range(run.n)])
            ok = np.isfinite(pred)
            err = pred[ok] - run.rows[q.name][ok]
            entry = {"unit": q.unit, "stage": k, "n": int(ok.sum()), "rmse": _rms(err),
                     "std_measured": float(np.std(run.rows[q.name][ok])) if ok.any() else None}
            if k > 1 and q.weight > 0:
                wo, w = _deviations(run, k, q.name)
                m = np.isfinite(wo)
                entry.update(rms_deviation_without=_rms(wo[m]), rms_deviation_with=_rms(w[m]),
                             predicted_improvement=_rms(wo[m]) - _rms(w[m]))
            quality[sch.quality_key(k, q.name)] = entry
    commands, outside = {}, []
    for (i, k), a in run.answers.items():
        for j, cmds in a.commands.items():
            for name, c in cmds.items():
                inp = next(v for v in sch.stage(j).inputs if v.name == name)
                lo, hi = inp.bounds
                if not (lo - 1e-9 * (hi - lo) <= c.setpoint <= hi + 1e-9 * (hi - lo)) or (
                        inp.max_delta is not None and abs(c.delta) > inp.max_delta * (1 + 1e-9)):
                    outside.append({"product": run.product_ids[i], "stage": k, "input": name,
                                    "setpoint": c.setpoint, "delta": c.delta})
    for j in range(2, sch.n_stages + 1):
        for name, sp in _last_commands(run, j).items():
            m = np.isfinite(sp)
            change = sp[m] - run.rows[name][m]
            inp = next(v for v in sch.stage(j).inputs if v.name == name)
            commands[name] = {"unit": inp.unit, "stage": j, "n": int(m.sum()),
                              "mean_abs_change": float(np.mean(np.abs(change))) if m.any() else None,
                              "max_abs_change": float(np.max(np.abs(change))) if m.any() else None,
                              "bounds": list(inp.bounds), "max_delta": inp.max_delta}
    return {
        "posts": len(answers), "rejected": len(run.errors),
        "products_complete": len(run.predicted),
        "advisory": sum(a.advisory for a in answers),
        "fallbacks": sum(a.fallback for a in answers),
        "deadline_missed": sum(not a.deadline_met for a in answers),
        "solver_status": status,
        "solve_ms": {"p50": float(np.percentile(solve, 50)), "p99": float(np.percentile(solve, 99)),
                     "max": float(solve.max())} if solve.size else None,
        "qualities": quality, "commands": commands,
        "outside_envelope": outside,
    }


# --- the report ---------------------------------------------------------------------------
def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def _plots(run: ShadowRun) -> list[tuple[str, str]]:
    """(title, base64 PNG) of every figure of the report."""
    try:
        import matplotlib
    except ImportError:
        raise ValueError("the shadow report's plots need matplotlib: pip install "
                         "'koopline[shadow]'") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sch, idx = run.schema, np.arange(run.n)
    out = []
    quals = [(k, q) for k, st in enumerate(sch.stages, start=1) for q in st.qualities]
    fig, axes = plt.subplots(len(quals), 1, figsize=(9, 1.9 * len(quals)), squeeze=False, sharex=True)
    for ax, (k, q) in zip(axes[:, 0], quals, strict=True):
        meas = run.rows[q.name]
        pred = np.array([run.predicted.get(i, {}).get(q.name, np.nan) for i in idx])
        s = scale_for(q.unit, np.std(meas) if np.std(meas) > 0 else meas)
        off = float(np.mean(meas))  # show the variation around the mean: readable at any scale
        ax.plot(idx, s(meas - off), color="k", lw=1.2, label="measured")
        ax.plot(idx, s(pred - off), color="tab:red", lw=1.0, label="predicted (served model)")
        ax.set_ylabel(f"[{s.unit}]", fontsize=8)
        ax.set_title(f"{sch.quality_key(k, q.name)} − {format_value(off, q.unit)}", fontsize=9)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("product (recorded order)")
    fig.tight_layout()
    out.append(("Measured vs predicted qualities", _png(fig)))

    ctrl = [(j, inp) for j in range(2, sch.n_stages + 1) for inp in sch.stage(j).controllable]
    if ctrl:
        fig, axes = plt.subplots(len(ctrl), 1, figsize=(9, 2.0 * len(ctrl)), squeeze=False, sharex=True)
        for ax, (j, inp) in zip(axes[:, 0], ctrl, strict=True):
            rec = _last_commands(run, j)[inp.name]
            s = scale_for(inp.unit, np.nanmax(np.abs(np.r_[run.rows[inp.name], inp.bounds])))
            ax.plot(idx, s(run.rows[inp.name]), color="k", lw=1.2, label="actual (recorded)")
            ax.plot(idx, s(rec), color="tab:blue", lw=1.0, label="recommended")
            for b in inp.bounds:
                ax.axhline(s(b), color="tab:gray", ls="--", lw=0.8)
            ax.set_ylabel(f"[{s.unit}]", fontsize=8)
            ax.set_title(f"{inp.name} (stage {j}); dashed: bounds", fontsize=9)
        axes[0, 0].legend(fontsize=7, loc="upper right")
        axes[-1, 0].set_xlabel("product (recorded order)")
        fig.tight_layout()
        out.append(("Recommended vs actual set points", _png(fig)))

    targets = [(k, q) for k, q in quals if k > 1 and q.weight > 0]
    if targets:
        fig, axes = plt.subplots(len(targets), 1, figsize=(9, 1.9 * len(targets)), squeeze=False,
                                 sharex=True)
        for ax, (k, q) in zip(axes[:, 0], targets, strict=True):
            wo, w = _deviations(run, k, q.name)
            s = scale_for(q.unit, np.nanmax(np.abs(wo)) if np.isfinite(wo).any() else 0.0)
            ax.plot(idx, s(wo), color="tab:gray", lw=1.0, label="without commands")
            ax.plot(idx, s(w), color="tab:green", lw=1.2, label="with commands")
            ax.axhline(0, color="k", lw=0.6)
            ax.set_ylabel(f"[{s.unit}]", fontsize=8)
            ax.set_title(f"predicted deviation of {sch.quality_key(k, q.name)} from its target "
                         f"(answer of stage {k - 1})", fontsize=9)
        axes[0, 0].legend(fontsize=7, loc="upper right")
        axes[-1, 0].set_xlabel("product (recorded order)")
        fig.tight_layout()
        out.append(("Predicted improvement", _png(fig)))

    fig, ax = plt.subplots(figsize=(9, 2.4))
    for k in range(1, sch.n_stages):
        ms = np.array([run.answers[i, k].solver.solve_ms if (i, k) in run.answers else np.nan
                       for i in idx])
        ax.plot(idx, ms, lw=0.9, label=f"stage {k} post")
        bad = [i for i in idx if (i, k) in run.answers and (run.answers[i, k].fallback
                                                            or not run.answers[i, k].deadline_met)]
        ax.plot(bad, ms[bad], "rx", ms=6, label="fallback / deadline missed" if k == 1 else None)
    ax.set_ylabel("solve [ms]", fontsize=8)
    ax.set_xlabel("product (recorded order)")
    ax.set_title("solver time per post; red x: fallback or missed deadline", fontsize=9)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    out.append(("Solver, fallbacks and deadlines", _png(fig)))
    return out


def _fmt(v, unit: str) -> str:
    return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format_value(v, unit)


def _html(doc: dict, plots: list[tuple[str, str]]) -> str:
    s = doc["summary"]
    esc = html.escape
    rows_q = "".join(
        f"<tr><td>{esc(key)}</td><td>{_fmt(e['rmse'], e['unit'])}</td>"
        f"<td>{_fmt(e['std_measured'], e['unit'])}</td>"
        f"<td>{_fmt(e.get('rms_deviation_without'), e['unit'])}</td>"
        f"<td>{_fmt(e.get('rms_deviation_with'), e['unit'])}</td>"
        f"<td>{_fmt(e.get('predicted_improvement'), e['unit'])}</td></tr>"
        for key, e in s["qualities"].items())
    rows_c = "".join(
        f"<tr><td>{esc(name)}</td><td>{c['stage']}</td><td>{_fmt(c['mean_abs_change'], c['unit'])}</td>"
        f"<td>{_fmt(c['max_abs_change'], c['unit'])}</td>"
        f"<td>{_fmt(c['bounds'][0], c['unit'])} … {_fmt(c['bounds'][1], c['unit'])}</td>"
        f"<td>{_fmt(c['max_delta'], c['unit'])}</td></tr>" for name, c in s["commands"].items())
    solve = s["solve_ms"] or {}
    facts = [("service", doc["service"]), ("model version", doc["model_version"]),
             ("line", f"{doc['line']} (line id {doc['line_id']})"), ("data", doc["data"]),
             ("products", f"{doc['n_products']} ({s['products_complete']} through every stage)"),
             ("posts", f"{s['posts']} answered, {s['rejected']} rejected"),
             ("advisory answers", s["advisory"]), ("fallbacks", s["fallbacks"]),
             ("deadlines missed", s["deadline_missed"]),
             ("solver status", ", ".join(f"{k}: {v}" for k, v in s["solver_status"].items())),
             ("solve time", f"p50 {solve.get('p50', 0):.2f} ms, p99 {solve.get('p99', 0):.2f} ms"
              if solve else "–"),
             ("commands outside bounds / max_delta", len(s["outside_envelope"])),
             ("replay", f"{doc['wall_s']:.1f} s, {doc['timestamp']}")]
    errors = "".join(f"<li>{esc(e['product'])} stage {e['stage']}: HTTP {e['status']} "
                     f"{esc(e['message'])}</li>" for e in doc["errors"][:50])
    figs = "".join(f'<h2>{esc(t)}</h2><img alt="{esc(t)}" src="data:image/png;base64,{b}">'
                   for t, b in plots)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>koopline shadow report: {esc(doc['line'])}</title>
<style>body{{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}}
table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #bbb;padding:3px 8px;
font-size:13px;text-align:right}}td:first-child,th:first-child{{text-align:left}}
img{{max-width:100%}}h1{{font-size:22px}}h2{{font-size:17px;margin-top:1.6em}}</style></head>
<body><h1>Shadow run of line {esc(doc['line'])}</h1>
<p>The recorded products replayed through the service in their recorded order, stage by
stage; the service's commands were not applied. Values in the schema's units.</p>
<table>{''.join(f'<tr><th>{esc(k)}</th><td>{esc(str(v))}</td></tr>' for k, v in facts)}</table>
<h2>Qualities</h2>
<table><tr><th>quality</th><th>RMSE measured vs predicted</th><th>std measured</th>
<th>RMS predicted deviation without</th><th>with commands</th><th>predicted improvement</th></tr>
{rows_q}</table>
<h2>Commands (recommended − actual set point)</h2>
<table><tr><th>input</th><th>stage</th><th>mean |change|</th><th>max |change|</th><th>bounds</th>
<th>max_delta</th></tr>{rows_c}</table>
{f'<h2>Rejected posts</h2><ul>{errors}</ul>' if errors else ''}
{figs}
</body></html>
"""


def write_report(run: ShadowRun, out_dir: str | Path) -> tuple[Path, Path]:
    """Write ``shadow.json`` and ``shadow.html`` into `out_dir`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = run.to_json()
    jpath = out / "shadow.json"
    jpath.write_text(json.dumps(doc, indent=2) + "\n")
    hpath = out / "shadow.html"
    hpath.write_text(_html(doc, _plots(run)))
    return jpath, hpath


# --- CLI ------------------------------------------------------------------------------------
def _cmd_shadow(args) -> int:
    token = None
    if args.token_file:
        p = Path(args.token_file)
        if not p.is_file():
            raise FileNotFoundError(f"token file {p} does not exist")
        token = p.read_text().strip()
    elif args.token_env:
        token = os.environ.get(args.token_env)
        if not token:
            raise ValueError(f"--token-env {args.token_env}: that environment variable is empty")
    run = replay(args.service, args.data, token=token, line_id=args.line_id,
                 id_prefix=args.id_prefix, limit=args.limit, send_quality=not args.no_quality)
    jpath, hpath = write_report(run, args.out)
    s = json.loads(jpath.read_text())["summary"]
    print(f"{run.n} products, {s['posts']} posts answered, {s['rejected']} rejected, "
          f"{s['fallbacks']} fallbacks, {s['deadline_missed']} deadlines missed, "
          f"{len(s['outside_envelope'])} commands outside the envelope")
    for key, e in s["qualities"].items():
        if "predicted_improvement" in e:
            print(f"  {key}: predicted RMS deviation {_fmt(e['rms_deviation_without'], e['unit'])}"
                  f" -> {_fmt(e['rms_deviation_with'], e['unit'])} with the commands")
    print(f"wrote {hpath} and {jpath}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add `koopline shadow` to the top-level parser."""
    p = sub.add_parser(
        "shadow", help="replay recorded products through a running service; HTML + JSON report",
        description="Shadow mode: post a recorded dataset (CSV/Parquet, the served line's "
        "columns) to a running service in product order, stage by stage, as the gateway "
        "would; collect the commands and the predicted deviations with and without them; "
        "write shadow.html (self-contained, with plots) and shadow.json.")
    p.add_argument("--service", required=True, help="base URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--data", required=True, type=Path, help=".csv/.parquet file or dataset directory")
    p.add_argument("--out", type=Path, default=Path("shadow"), help="report directory (default ./shadow)")
    p.add_argument("--line-id", default="shadow",
                   help="line id to post under (default 'shadow', apart from the live line's)")
    p.add_argument("--id-prefix", help="prefix of the posted product ids (default: s<HHMMSS>-)")
    p.add_argument("--limit", type=int, help="replay only the first N products")
    p.add_argument("--no-quality", action="store_true", help="do not post the measured qualities")
    p.add_argument("--token-file", help="file holding the bearer token")
    p.add_argument("--token-env", help="environment variable holding the bearer token")
    p.set_defaults(func=_cmd_shadow)
