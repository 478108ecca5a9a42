"""`koopline sim bench`: time the training campaign and the test-trial calibration.

Writes ``simulator.json`` (fields of ``shared/design/benchmarks.md``: ``generate_trials``,
``generate_s``, ``uncontrolled_max_dev_um``, ``machine``, ``timestamp``) and a Markdown
summary ``simulator.md``.  ``generate_s`` is the wall time of the whole campaign command:
scenario drawing, simulation on the available cores, product tracking and the Parquet
write.
"""

from __future__ import annotations

import json
import resource
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

from koopline.model_store.provenance import machine_info

__all__ = ["run_benchmark"]




def run_benchmark(trials: int = 200, duration_s: float = 100.0, workers: int | None = None,
                  out: str | Path = "bench/results") -> dict:
    from koopline.simulator.campaign import disturbance_test_trials, run_scenarios
    from koopline.simulator.dataset import load_dataset, write_dataset
    from koopline.simulator.params import R2RParams
    from koopline.simulator.scenarios import training_campaign

    p = R2RParams()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        scenarios = training_campaign(p, trials, duration_s, seed=0)
        res = run_scenarios(p, scenarios, 0, workers=workers, progress=True)
        write_dataset(Path(tmp) / "train", res, p, 0, "training")
        generate_s = time.perf_counter() - t0
        rows = load_dataset(Path(tmp) / "train").table.num_rows

        t0 = time.perf_counter()
        test, cal = disturbance_test_trials(p, workers=workers)
        test_res = run_scenarios(p, test, 1, workers=workers, progress=True)
        write_dataset(Path(tmp) / "test", test_res, p, 1, "test")
        scenarios_s = time.perf_counter() - t0
        devs = load_dataset(Path(tmp) / "test").manifest["max_pitch_deviation_um"]
    peak_kb = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                  resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    machine = machine_info()  # once: it times the host's Python speed
    result = {
        "generate_trials": trials,
        "generate_duration_s": duration_s,
        "generate_s": round(generate_s, 2),
        "generate_rows": rows,
        "workers": workers or machine["cores"],
        "uncontrolled_max_dev_um": [round(d, 2) for d in devs],
        "uncontrolled_targets_um": list(cal.targets_um),
        "disturbance_amplitude_k": [round(a, 3) for a in cal.amplitude_k],
        "calibration": asdict(cal),
        "scenarios_s": round(scenarios_s, 2),
        "peak_rss_mb": round(peak_kb / 1024, 1),
        "machine": machine,
        "timestamp": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "simulator.json").write_text(json.dumps(result, indent=2) + "\n")
    m = result["machine"]
    md = [
        "# Simulator benchmark",
        "",
        f"Machine: {m['cores']} cores, {m['cpu_model']}; {result['timestamp']}.",
        "",
        "| figure | value | target |",
        "|---|---|---|",
        f"| training campaign ({trials} trials x {duration_s:g} s, {result['workers']} "
        f"workers) | {generate_s:.1f} s | <= 180 s |",
        f"| rows (products through all stages) | {rows} | |",
        "| uncontrolled max(abs(l2-l1), abs(l3-l1)), test trials 1-3 | "
        + " / ".join(f"{d:.1f}" for d in devs) + " um | 60 / 120 / 180 um (+-10 %) |",
        "| Gamma1 disturbance amplitudes (calibrated) | "
        + " / ".join(f"{a:.2f}" for a in cal.amplitude_k) + " K | |",
        f"| calibration + test trials | {scenarios_s:.1f} s | |",
        f"| peak RSS (largest process) | {result['peak_rss_mb']:.0f} MB | |",
        "",
        "Rerun: `koopline sim bench`.",
    ]
    (out / "simulator.md").write_text("\n".join(md) + "\n")
    return result
