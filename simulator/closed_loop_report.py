"""Closed-loop results: the table (Markdown + JSON) and the Fig.-7/Fig.-8 style plots."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from koopline.model_store.provenance import machine_info, timestamp
from koopline.simulator.closed_loop import (
    ClosedLoopConfig,
    Supervisor,
    TrialOutcome,
    run_comparison,
)
from koopline.simulator.params import R2RParams
from koopline.simulator.scenarios import Scenario
from koopline.simulator.variants import PlantVariant

__all__ = ["compare_and_report", "plot_deviations", "plot_actuators", "write_report"]

_COLOURS = {"none": "tab:blue", "sdk": "tab:red", "linear": "tab:green", "oracle": "tab:gray"}


def _colour(name: str) -> str:
    return _COLOURS.get(name, "tab:purple")


def results_payload(outcomes: list[TrialOutcome], supervisors: dict[str, Supervisor],
                    config: dict) -> dict:
    """The ``closed_loop.json`` content (fields of benchmarks.md, plus detail)."""
    trials = []
    for o in outcomes:
        s = o.summary()
        trials.append({"trial": o.trial + 1, "controller": o.controller, **s,
                       "wall_s": round(o.wall_s, 2)})
    sup = {}
    for name, sv in supervisors.items():
        st = sv.stats
        sup[name] = {
            "posts": st.posts, "errors": st.errors, "fallbacks": st.fallbacks,
            "skipped_entered_before_run": st.skipped, "error_samples": st.error_samples,
        }
        for key, values in (("solve_ms", st.solve_ms), ("request_ms", st.request_ms)):
            if values:
                a = np.asarray(values)
                sup[name][key] = {"p50": float(np.percentile(a, 50)),
                                  "p99": float(np.percentile(a, 99)), "max": float(a.max())}
    return {"trials": trials, "supervisors": sup, "config": config,
            "machine": machine_info(), "timestamp": timestamp()}


def markdown_table(payload: dict) -> str:
    rows = ["| trial | controller | max l2−l1 [µm] | max l3−l1 [µm] | RMS l2−l1 [µm] | RMS l3−l1 [µm] |",
            "|---|---|---|---|---|---|"]
    for t in payload["trials"]:
        rows.append(f"| {t['trial']} | {t['controller']} | {t['max_dev2_um']:.1f} | "
                    f"{t['max_dev3_um']:.1f} | {t['rms_dev2_um']:.1f} | {t['rms_dev3_um']:.1f} |")
    lines = ["# Closed loop: Γ1-disturbance test trials", "", *rows, ""]
    for name, s in payload["supervisors"].items():
        bits = [f"{s['posts']} posts", f"{s['errors']} errors", f"{s['fallbacks']} fallbacks"]
        if "solve_ms" in s:
            bits.append("solve p50/p99/max {p50:.3f}/{p99:.3f}/{max:.3f} ms".format(**s["solve_ms"]))
        if "request_ms" in s:
            bits.append("request p50/p99 {p50:.2f}/{p99:.2f} ms".format(**s["request_ms"]))
        lines.append(f"- `{name}`: " + ", ".join(bits))
    m = payload["machine"]
    lines += ["", f"Machine: {m['cores']} cores, {m['cpu_model']}; "
              f"{payload['timestamp']}.", ""]
    return "\n".join(lines)


def _by_trial(outcomes: list[TrialOutcome]) -> dict[int, dict[str, TrialOutcome]]:
    out: dict[int, dict[str, TrialOutcome]] = {}
    for o in outcomes:
        out.setdefault(o.trial, {})[o.controller] = o
    return out


def plot_deviations(outcomes: list[TrialOutcome], path: Path) -> Path:
    """Fig. 7 style: l2−l1 and l3−l1 per product over time, with and without control."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trials = _by_trial(outcomes)
    fig, axes = plt.subplots(len(trials), 2, figsize=(11, 2.8 * len(trials)), squeeze=False,
                             sharex=True)
    for r, (trial, runs) in enumerate(sorted(trials.items())):
        for c, key in enumerate(("dev2_um", "dev3_um")):
            ax = axes[r][c]
            for name, o in runs.items():
                t = [p["time_s_3"] for p in o.products]
                y = [p[key] for p in o.products]
                ax.plot(t, y, color=_colour(name), lw=1.0 if name != "none" else 1.4,
                        ls="--" if name == "oracle" else "-", label=name)
            ax.axhline(0, color="k", lw=0.5)
            ax.set_ylabel(("l2 − l1" if c == 0 else "l3 − l1") + " [µm]")
            ax.set_title(f"trial {trial + 1}", fontsize=9)
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time the product leaves stage III [s]")
    axes[0][0].legend(fontsize=8, ncol=4)
    fig.suptitle("Pitch deviation per product, with and without feed-forward control")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_actuators(outcomes: list[TrialOutcome], path: Path, controller: str = "sdk") -> Path:
    """Fig. 8 style: motor torques u2, u3 and the set points the controller moved."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trials = _by_trial(outcomes)
    fig, axes = plt.subplots(len(trials), 3, figsize=(13, 2.8 * len(trials)), squeeze=False,
                             sharex=True)
    for r, (trial, runs) in enumerate(sorted(trials.items())):
        for name in (controller, "none"):
            if name not in runs:
                continue
            rec = runs[name].recording
            t, v = rec.time_s, rec.values
            ls = "-" if name == controller else ":"
            axes[r][0].plot(t, v["u2"], ls, color="tab:orange", lw=1, label=f"u2 ({name})")
            axes[r][0].plot(t, v["u3"], ls, color="tab:purple", lw=1, label=f"u3 ({name})")
            axes[r][1].plot(t, v["t2_sp"], ls, color="tab:orange", lw=1, label=f"t2_sp ({name})")
            axes[r][1].plot(t, v["t3_sp"], ls, color="tab:purple", lw=1, label=f"t3_sp ({name})")
            axes[r][2].plot(t, v["Gamma1"], ls, color="tab:blue", lw=1, label=f"Γ1 ({name})")
            axes[r][2].plot(t, v["Gamma2_sp"], ls, color="tab:orange", lw=1, label=f"Γ2_sp ({name})")
            axes[r][2].plot(t, v["Gamma3_sp"], ls, color="tab:purple", lw=1, label=f"Γ3_sp ({name})")
        axes[r][0].set_ylabel("torque [N·m]")
        axes[r][1].set_ylabel("tension set point [N]")
        axes[r][2].set_ylabel("chamber [°C]")
        for ax in axes[r]:
            ax.set_title(f"trial {trial + 1}", fontsize=9)
            ax.grid(alpha=0.3)
    for ax in axes[0]:
        ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(f"Actuators under the {controller} feed-forward controller (dotted: no control)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(outcomes: list[TrialOutcome], supervisors: dict[str, Supervisor],
                 config: dict, out_dir: Path, *, results_dir: Path | None = None) -> dict:
    """Write closed_loop.json/.md and the two plots under `out_dir` (and the JSON/MD also
    under `results_dir`, e.g. bench/results)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    payload = results_payload(outcomes, supervisors, config)
    md = markdown_table(payload)
    targets = [out_dir] + ([results_dir] if results_dir else [])
    for d in targets:
        d.mkdir(parents=True, exist_ok=True)
        (d / "closed_loop.json").write_text(json.dumps(payload, indent=2) + "\n")
        (d / "closed_loop.md").write_text(md)
    plot_deviations(outcomes, out_dir / "closed_loop_deviation.png")
    ctrl = "sdk" if any(o.controller == "sdk" for o in outcomes) else outcomes[-1].controller
    plot_actuators(outcomes, out_dir / "closed_loop_actuators.png", controller=ctrl)
    payload["markdown"] = md
    return payload


def compare_and_report(params: R2RParams, scenarios: list[Scenario], supervisors: list[Supervisor],
                       *, trials: list[int], config: ClosedLoopConfig, duration_s: float | None,
                       meta: dict, out_dir: Path, results_dir: Path | None = None,
                       progress: bool | None = None,
                       variant: PlantVariant | None = None) -> tuple[dict, int]:
    """Run test trials ``trials`` (numbered from 1) under every supervisor on plant
    `variant` and write the report (:func:`write_report`); returns the payload and the
    number of failed requests.  `progress`: a bar, None = only on a terminal."""
    outcomes = run_comparison(params, scenarios, supervisors, trials=[t - 1 for t in trials],
                              config=config, duration_s=duration_s, progress=progress,
                              variant=variant)
    payload = write_report(
        outcomes, {s.name: s for s in supervisors},
        {"cycle_s": config.cycle_s, "lead_s": config.lead_s, "duration_s": duration_s, **meta},
        out_dir, results_dir=results_dir)
    return payload, sum(s.stats.errors for s in supervisors)
