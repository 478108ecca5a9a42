"""Running scenarios in batch: vectorised chunks, in parallel, into product rows.

All trials of a chunk are integrated together as one vectorised state
(:class:`simulator.plant.LineSimulation`); chunks run in worker processes.  Every trial's
randomness comes from its own streams (:func:`simulator.scenarios.scenario_rng`), so the
result does not depend on the number of workers.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import queue
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
from koopline.model_store.settings import progress_disable
from koopline.simulator.line import STAGE_INPUTS, STAGE_QUALITIES, STAGE_SETPOINTS
from koopline.simulator.params import R2RParams
from koopline.simulator.plant import (
    LineSimulation,
    ProcessNoise,
    SetpointSchedule,
    operating_point_channels,
)
from koopline.simulator.products import ProductTracker, StageBlock, product_id
from koopline.simulator.scenarios import (
    NOISE_STREAM,
    SENSOR_STREAM,
    Scenario,
    SetpointChange,
    disturbance_shapes,
    scenario_rng,
)
from koopline.simulator.steady_state import nominal_operating_point, steady_state

__all__ = [
    "DisturbanceCalibration",
    "TrialResult",
    "build_simulation",
    "disturbance_test_trials",
    "max_pitch_deviation_um",
    "product_rows",
    "run_scenarios",
]

log = logging.getLogger(__name__)


@dataclass
class TrialResult:
    """One simulated trial: its stage samples and, if asked for, its full recording."""

    trial: int
    scenario: Scenario
    blocks: list[StageBlock]
    times: np.ndarray | None = None
    """recording times (T,) [s]"""
    recording: np.ndarray | None = None
    """(T, len(RECORD_NAMES)) recorded variables"""


def build_simulation(
    p: R2RParams, scenarios: list[Scenario], seed: int, trials: list[int]
) -> LineSimulation:
    """The vectorised simulation of `scenarios` (trial numbers `trials`) under `seed`."""
    base = np.stack([operating_point_channels(s.initial) for s in scenarios], axis=1)
    schedule = SetpointSchedule(base)
    for j, s in enumerate(scenarios):
        for ch in sorted(s.changes, key=lambda c: c.at_s):
            schedule.add(j, ch.channel, ch.at_s, ch.value, ch.ramp_s)
    noise = [ProcessNoise(p, scenario_rng(seed, t, NOISE_STREAM)) for t in trials]
    return LineSimulation(p, [s.initial for s in scenarios], schedule, noise)


def _simulate_chunk(p, scenarios, seed, trials, keep_recording, report=None) -> list[TrialResult]:
    durations = {s.duration_s for s in scenarios}
    if len(durations) != 1:
        raise ValueError("a chunk's scenarios must share one duration")
    sim = build_simulation(p, scenarios, seed, trials)
    ticks = round(durations.pop() / p.gains.sample_s)
    n = len(scenarios)
    sim.advance(ticks, progress=(lambda _: report(n)) if report else None)
    times, vals = sim.recording()
    out = []
    for j, (trial, s) in enumerate(zip(trials, scenarios, strict=True)):
        tracker = ProductTracker(p, sim.x0[:, j], scenario_rng(seed, trial, SENSOR_STREAM))
        blocks = tracker.collect(times, vals[:, :, j])
        out.append(TrialResult(
            trial, s, blocks,
            times if keep_recording else None, vals[:, :, j].copy() if keep_recording else None,
        ))
    return out


_progress_queue = None


def _init_worker(q) -> None:
    global _progress_queue
    _progress_queue = q


def _chunk_job(args):
    p, scenarios, seed, trials, keep = args
    q = _progress_queue
    return _simulate_chunk(p, scenarios, seed, trials, keep, (lambda k: q.put(k)) if q else None)


def run_scenarios(
    p: R2RParams,
    scenarios: list[Scenario],
    seed: int,
    workers: int | None = None,
    progress: bool | None = False,
    keep_recording: bool = False,
) -> list[TrialResult]:
    """Simulate every scenario (trial i = ``scenarios[i]``), vectorised in `workers`
    parallel chunks (default: the available cores), with a tqdm bar in trial-seconds
    (`progress`: None = only on a terminal, True = always, False = never)."""
    if not scenarios:
        raise ValueError("no scenarios to run")
    avail = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    workers = max(1, min(workers or avail or 1, len(scenarios)))
    total = sum(s.duration_s for s in scenarios)
    bar = None
    if progress is not False:
        from tqdm import tqdm

        bar = tqdm(total=round(total), unit="trial·s", desc="simulating", smoothing=0.1,
                   disable=progress_disable(progress))
        if bar.disable:
            bar = None
    trials = list(range(len(scenarios)))
    # chunks of one duration, split as evenly as possible over the workers
    by_dur: dict[float, list[int]] = {}
    for i, s in enumerate(scenarios):
        by_dur.setdefault(s.duration_s, []).append(i)
    jobs = []
    for idx in by_dur.values():
        for part in np.array_split(np.array(idx), min(workers, len(idx))):
            ids = part.tolist()
            jobs.append((p, [scenarios[i] for i in ids], seed, [trials[i] for i in ids],
                         keep_recording))
    results: list[TrialResult] = []
    try:
        if workers == 1:
            for job in jobs:
                n = len(job[1])
                results += _simulate_chunk(*job, report=(lambda _k, n=n: bar.update(n)) if bar
                                           else None)
        else:
            ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else None
            with contextlib.ExitStack() as stack:
                q = stack.enter_context((ctx or mp).Manager()).Queue() if bar else None
                ex = stack.enter_context(ProcessPoolExecutor(
                    workers, mp_context=ctx, initializer=_init_worker, initargs=(q,)))
                futures = [ex.submit(_chunk_job, job) for job in jobs]
                while q is not None and not all(f.done() for f in futures):
                    try:
                        bar.update(q.get(timeout=0.2))
                    except queue.Empty:
                        pass
                for f in futures:
                    results += f.result()
    finally:
        if bar is not None:
            bar.n = round(total)
            bar.close()
    results.sort(key=lambda r: r.trial)
    return results


def product_rows(res: TrialResult) -> dict[str, np.ndarray]:
    """The dataset rows of one trial: every product with all three stage samples."""
    n = min(len(b.product) for b in res.blocks)
    for b in res.blocks:
        if not np.array_equal(b.product[:n], np.arange(n)):
            raise RuntimeError(f"trial {res.trial}: stage {b.stage} samples out of order")
    cols: dict[str, np.ndarray] = {
        "product_id": np.array([product_id(res.trial, i) for i in range(n)], dtype=object),
        "trial": np.full(n, res.trial, dtype=np.int64),
    }
    for b in res.blocks:
        cols[f"time_s_{b.stage}"] = b.time_s[:n]
    for b in res.blocks:
        for j, name in enumerate(STAGE_INPUTS[b.stage - 1]):
            cols[name] = b.inputs[:n, j]
        for j, name in enumerate(STAGE_QUALITIES[b.stage - 1]):
            cols[name] = b.qualities[:n, j]
        for j, name in enumerate(STAGE_SETPOINTS[b.stage - 1]):
            cols[name] = b.setpoints[:n, j]
    return cols


def max_pitch_deviation_um(rows: dict[str, np.ndarray]) -> float:
    """max over products of max(|l2 − l1|, |l3 − l1|) [um] (same product, own stage times)."""
    d2 = np.abs(rows["l2"] - rows["l1"])
    d3 = np.abs(rows["l3"] - rows["l1"])
    return float(max(d2.max(initial=0.0), d3.max(initial=0.0)))


@dataclass(frozen=True)
class DisturbanceCalibration:
    """How the test trials' Γ1-disturbance amplitudes were found."""

    targets_um: tuple[float, ...]
    """wanted uncontrolled max(|l2 − l1|, |l3 − l1|) per trial [um]"""
    steady_gain_um_per_k: float
    """steady-state physics: max pitch deviation per K of Γ1 disturbance [um/K]"""
    first_amplitude_k: tuple[float, ...]
    """target / steady gain [K]"""
    first_max_um: tuple[float, ...]
    """noise-free simulated max deviation at the first amplitude [um]"""
    amplitude_k: tuple[float, ...]
    """final amplitudes [K]: first amplitude × target / first max (the response is linear)"""


def _scaled(p: R2RParams, amplitudes) -> list[Scenario]:
    op = nominal_operating_point(p)
    out = []
    for (name, desc, shape), a in zip(disturbance_shapes(), amplitudes, strict=True):
        out.append(Scenario(
            name=name, duration_s=300.0, initial=op, description=f"{desc}; amplitude {a:.2f} K",
            changes=tuple(SetpointChange("Gamma1_dist", t, v * a, r) for t, v, r in shape),
        ))
    return out


def disturbance_test_trials(
    p: R2RParams, targets_um=(60.0, 120.0, 180.0), workers: int | None = None
) -> tuple[list[Scenario], DisturbanceCalibration]:
    """The three 300 s Γ1-disturbance test trials at the nominal operating point, with
    amplitudes calibrated on the noise-free plant so that without supervisory control
    max(|l2 − l1|, |l3 − l1|) reaches `targets_um`."""
    op = nominal_operating_point(p)
    ss0 = steady_state(p, op)
    ss1 = steady_state(p, op, chamber_disturbance=(1.0, 0.0, 0.0))
    dev = (ss1.pitch - ss1.pitch[0]) - (ss0.pitch - ss0.pitch[0])
    gain = float(np.max(np.abs(dev[1:]))) * 1e6
    first = tuple(t / gain for t in targets_um)
    quiet = p.without_noise()
    res = run_scenarios(quiet, _scaled(quiet, first), seed=0, workers=workers)
    first_max = tuple(max_pitch_deviation_um(product_rows(r)) for r in res)
    amps = tuple(a * t / m for a, t, m in zip(first, targets_um, first_max, strict=True))
    cal = DisturbanceCalibration(tuple(targets_um), gain, first, first_max, amps)
    log.info("test-trial calibration: gain %.3f um/K, amplitudes %s K", gain,
             ", ".join(f"{a:.2f}" for a in amps))
    return _scaled(p, amps), cal
