"""The closed loop: the simulated R2R line driven by a supervisor (the paper's case study 2).

A *supervisor* sees the products' stage samples as the line produces them and plans
set points for the downstream stages of each product.  Four are compared on the same
plant and disturbance trials:

- ``none``: no supervisory control (the line runs at its nominal set points);
- ``service``: a client of the running koopline service (HTTP or gRPC) — whatever bundle
  it serves (the SDK feed-forward, or the linear stream-of-variation model);
- ``oracle``: set points computed from the plant's own physics (steady-state pitch relation,
  web-temperature propagation) and the product's measurements: the bound on what any
  model could achieve with the same commands and timing.

Timing, as a gateway on a real line would do it.  Every supervisory cycle (``cycle_s``,
default 10 s as in the paper) the client posts the stage samples collected since the last
cycle, in time order.  The answer for product P holds set points for P's downstream
stages; the set point for stage l is applied ``lead_s`` before P is due to be sampled in
stage l (its arrival is forecast from the transport delay), so that the span's tension loop
has settled when P's pitch is measured.  A later answer for the same product and stage (the
receding horizon re-solved at the next stage) replaces the earlier one.  The plant never
sees the model: only set points go in, only measurements come out.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np
from koopline.simulator.params import R2RParams
from koopline.simulator.r2r_plant import PlantRecording, R2RPlant, StageSample
from koopline.simulator.scenarios import Scenario
from koopline.simulator.steady_state import (
    tension_for_pitch,
    web_temperature_for_pitch,
    web_temperature_next,
)
from koopline.simulator.variants import PlantVariant

log = logging.getLogger(__name__)

__all__ = [
    "ClosedLoopConfig",
    "NoSupervisor",
    "OracleSupervisor",
    "PlannedSetpoint",
    "PostedSample",
    "ServiceSupervisor",
    "Supervisor",
    "TrialOutcome",
    "run_comparison",
    "run_trial",
    "calibrated_test_trials",
    "complete_products",
]


@dataclass(frozen=True)
class ClosedLoopConfig:
    cycle_s: float = 10.0
    """supervisory cycle: the client posts what it has collected this often [s]"""
    lead_s: float = 0.5
    """a product's stage-l set point is applied this long before its stage-l sample [s]:
    the span-tension loop reaches 90 % of a set-point step in 0.3 s (measured on the
    noise-free plant), and the pitch is set by the span's strain at the sample time"""
    step_s: float = 0.1
    """resolution at which planned set points are applied [s]"""
    track_arrival: bool = False
    """re-forecast each planned set point's product arrival at every step and apply it at
    the first step within ``lead_s`` of that forecast (what the product tracking of
    ``koopline sim plc`` does with a tagged set point), instead of fixing its due time from
    the forecast made when it was planned (the default, the reference loop)"""

    def __post_init__(self) -> None:
        for name in ("cycle_s", "lead_s", "step_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of seconds, got {v}")
        if self.step_s > self.cycle_s:
            raise ValueError("step_s must not exceed cycle_s")


@dataclass(frozen=True)
class PlannedSetpoint:
    """An absolute set point for controllable input `name` of `stage`, meant for `product_id`."""

    product_id: str
    stage: int
    name: str
    value: float


@dataclass(frozen=True)
class PostedSample:
    """One stage sample a :class:`ServiceSupervisor` posted (in the order posted)."""

    product_id: str
    """the plant's product id"""
    stage: int
    time_s: float
    """when the sample was taken [s] (posted in the first supervisory cycle after it)"""
    quality: bool
    """whether the post carried the sample's measured qualities"""
    commands: dict[int, dict[str, float]] = field(default_factory=dict)
    """the answer's set points: downstream stage -> controllable input -> set point"""


@dataclass
class SupervisorStats:
    posts: int = 0
    errors: int = 0
    fallbacks: int = 0
    skipped: int = 0
    """samples not posted: the product entered the line before the run (no stage-1 post)"""
    solve_ms: list[float] = field(default_factory=list)
    request_ms: list[float] = field(default_factory=list)
    error_samples: list[str] = field(default_factory=list)


class Supervisor:
    """Plans downstream set points from stage samples.  Subclasses implement :meth:`plan`."""

    name = "supervisor"

    def __init__(self) -> None:
        self.stats = SupervisorStats()

    def start_trial(self, trial: int) -> None:
        """Called before each trial (fresh product state on the supervisor's side)."""

    def plan(self, samples: list[StageSample]) -> list[PlannedSetpoint]:
        raise NotImplementedError

    def observe(self, readings: list[dict[str, float]]) -> None:
        """The line's instrument readings per stage at the cycle time (before :meth:`plan`)."""

    def close(self) -> None:
        """Release connections."""


class NoSupervisor(Supervisor):
    """No supervisory control: the line keeps its nominal set points."""

    name = "none"

    def plan(self, samples: list[StageSample]) -> list[PlannedSetpoint]:
        return []


class OracleSupervisor(Supervisor):
    """Set points from the plant's own physics: the pitch relation
    ``l = (t/AE + 1)·l0 + α(θ − Γ0)·l0`` solved for the tension that makes ``l_l = l_1`` of
    the same product, with θ_l propagated from the product's stage-1 web temperature
    (recovered from its measured t1, l1) through the steady web-temperature relation and the
    chamber temperatures measured most recently.  Only tension set points are moved."""

    name = "oracle"

    def __init__(self, params: R2RParams, bounds: dict[str, tuple[float, float]] | None = None):
        super().__init__()
        self.p = params
        if bounds is None:  # the admissible set points of the R2R schema
            from koopline.simulator.r2r_schema import r2r_schema

            bounds = {v.name: v.bounds for st in r2r_schema().stages for v in st.inputs
                      if v.controllable}
        self.bounds = bounds
        self._l1: dict[str, tuple[float, float]] = {}
        self._chamber: dict[int, float] = {}
        self._speed = params.nominal_line_speed

    def start_trial(self, trial: int) -> None:
        self._l1.clear()
        self._chamber.clear()

    def _theta_next(self, theta_prev: float, k: int) -> float:
        gamma = self._chamber.get(k, self.p.nominal_chamber)
        return web_temperature_next(self.p, k, theta_prev, gamma, self._speed)

    def plan(self, samples: list[StageSample]) -> list[PlannedSetpoint]:
        p = self.p
        out = []
        for s in samples:
            self._chamber[s.stage] = s.inputs[f"Gamma{s.stage}"]
            self._speed = s.inputs.get("v1", self._speed)
            if s.stage == 1:
                l1 = s.qualities["l1"] * 1e-6  # um -> m
                self._l1[s.product_id] = (l1, web_temperature_for_pitch(p, l1, s.qualities["t1"]))
            if s.product_id not in self._l1 or s.stage >= 3:
                continue
            l1, theta = self._l1[s.product_id]
            for k in range(2, 4):
                theta = self._theta_next(theta, k)
                if k <= s.stage:
                    continue
                t_sp = tension_for_pitch(p, l1, theta)
                lo, hi = self.bounds[f"t{k}_sp"]
                out.append(PlannedSetpoint(s.product_id, k, f"t{k}_sp", float(np.clip(t_sp, lo, hi))))
        self.stats.posts += len(samples)
        return out


class ServiceSupervisor(Supervisor):
    """A client of the koopline service: posts each stage sample, plans the returned set
    points.  `post` sends one request and returns the decoded answer as a dict shaped like
    :class:`service.contracts.MeasurementResponse` (see :func:`http_poster`,
    :func:`grpc_poster`)."""

    def __init__(self, name: str, post: Callable[[int, dict], dict], line_id: str = "default",
                 close: Callable[[], None] | None = None,
                 input_names: list[list[str]] | None = None, send_quality: bool = True):
        super().__init__()
        self.name = name
        self._post = post
        self._close = close
        self.line_id = line_id
        self.input_names = input_names
        """per stage, the inputs the served schema declares (None: the sample's measured
        inputs, the default R2R schema)"""
        self.send_quality = send_quality
        """post the measured qualities with each stage (the service's feedback and tracked
        targets use them)"""
        self._run = ""
        self._latest: dict[int, dict[str, float]] = {}
        self._posted: dict[str, int] = {}
        self.posted: list[PostedSample] = []
        """every successful post of the current trial, in the order sent"""

    @classmethod
    def connect(cls, name: str, *, url: str | None = None, grpc: str | None = None,
                token: str | None = None, line_id: str = "default") -> ServiceSupervisor:
        """A supervisor talking to the service at `url` (HTTP) or `grpc` (host:port)."""
        if not (url or grpc):
            raise ValueError("a service supervisor needs an HTTP URL or a gRPC address")
        post, close = grpc_poster(grpc, token) if grpc else http_poster(url, token)
        names = served_input_names(url, token) if url else None
        return cls(name, post, line_id=line_id, close=close, input_names=names)

    def close(self) -> None:
        if self._close:
            self._close()
            self._close = None

    def start_trial(self, trial: int) -> None:
        # product ids are unique per run, so reruns never collide with stored product state
        self._run = f"{int(time.time() * 1e3) % 10**10:010d}"
        self._posted.clear()
        self._latest.clear()
        self.posted = []

    def observe(self, readings: list[dict[str, float]]) -> None:
        # what each stage's instruments read now: the downstream settings a gateway sends
        # as the nominal of later stages
        self._latest = {k: dict(r) for k, r in enumerate(readings, start=1)}

    def plan(self, samples: list[StageSample]) -> list[PlannedSetpoint]:
        out = []
        for s in samples:
            if self._posted.get(s.product_id, 0) != s.stage - 1:
                self.stats.skipped += 1
                continue
            x = s.values(self.input_names[s.stage - 1]) if self.input_names else s.inputs
            body = {"product_id": f"cl{self._run}-{s.product_id}", "line_id": self.line_id,
                    "measurements": x}
            if self.send_quality:
                body["quality"] = s.qualities
            later = {k: v for k, v in self._latest.items() if k > s.stage}
            if self.input_names:
                later = {k: {n: v[n] for n in self.input_names[k - 1] if n in v}
                         for k, v in later.items()}
            if later:
                body["downstream_nominal"] = later
            t0 = time.perf_counter()
            try:
                ans = self._post(s.stage, body)
            except Exception as e:  # noqa: BLE001 - every failure is counted and reported
                self.stats.errors += 1
                if len(self.stats.error_samples) < 5:
                    self.stats.error_samples.append(f"{s.product_id} stage {s.stage}: {e}")
                continue
            self.stats.request_ms.append((time.perf_counter() - t0) * 1e3)
            self.stats.posts += 1
            self._posted[s.product_id] = s.stage
            self.stats.fallbacks += bool(ans.get("fallback"))
            if ans["solver"]["status"] != "none":
                self.stats.solve_ms.append(float(ans["solver"]["solve_ms"]))
            answered: dict[int, dict[str, float]] = {}
            for stage, cmds in ans.get("commands", {}).items():
                for name, c in cmds.items():
                    answered.setdefault(int(stage), {})[name] = float(c["setpoint"])
                    out.append(PlannedSetpoint(s.product_id, int(stage), name, float(c["setpoint"])))
            self.posted.append(PostedSample(s.product_id, s.stage, s.time_s,
                                            bool(self.send_quality and s.qualities), answered))
        return out


def served_input_names(base_url: str, token: str | None) -> list[list[str]]:
    """Per stage, the input names of the schema the service at `base_url` serves."""
    import httpx

    headers = {"Authorization": f"Bearer {token}"} if token else {}
    r = httpx.get(base_url.rstrip("/") + "/schema", headers=headers, timeout=10.0)
    if r.status_code != 200:
        raise RuntimeError(f"GET /schema: HTTP {r.status_code}: {r.text[:300]}")
    return [[v["name"] for v in st["inputs"]] for st in r.json()["schema"]["stages"]]


def http_poster(base_url: str, token: str | None, timeout_s: float = 5.0):
    """A `post` callable for :class:`ServiceSupervisor` over HTTP, and its closer."""
    import httpx
    from koopline.service.contracts import MeasurementRequest, MeasurementResponse

    headers = {"Authorization": f"Bearer {token}"} if token else {}
    client = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout_s)

    def post(stage: int, body: dict) -> dict:
        req = MeasurementRequest.model_validate(body)
        r = client.post(f"/stages/{stage}/measurements",
                        content=req.model_dump_json(exclude_none=True),
                        headers={"Content-Type": "application/json"})
        if r.status_code != 200:
            raise RuntimeError(f"HTTP {r.status_code}: {r.text[:300]}")
        return MeasurementResponse.model_validate_json(r.content).model_dump(by_alias=True)

    return post, client.close


def grpc_poster(target: str, token: str | None, timeout_s: float = 5.0):
    """A `post` callable for :class:`ServiceSupervisor` over gRPC, and its closer."""
    import grpc
    from koopline.service.grpc_api.codegen import stubs

    pb2, pb2_grpc = stubs()
    channel = grpc.insecure_channel(target)
    grpc.channel_ready_future(channel).result(timeout=10)
    stub = pb2_grpc.QualityControlStub(channel)
    md = (("authorization", f"Bearer {token}"),) if token else ()

    def post(stage: int, body: dict) -> dict:
        msg = pb2.MeasurementRequest(stage=stage, product_id=body["product_id"],
                                     line_id=body["line_id"], measurements=body["measurements"],
                                     quality=body.get("quality") or {},
                                     downstream_nominal={
                                         k: pb2.Values(values=v)
                                         for k, v in body.get("downstream_nominal", {}).items()})
        r = stub.PostMeasurements(msg, timeout=timeout_s, metadata=md)
        return {
            "fallback": r.fallback,
            "solver": {"status": r.solver.status, "solve_ms": r.solver.solve_ms},
            "commands": {int(k): {n: {"delta": c.delta, "setpoint": c.setpoint}
                                  for n, c in sc.inputs.items()}
                         for k, sc in r.commands.items()},
        }

    return post, channel.close


@dataclass(frozen=True)
class TrialOutcome:
    """One trial under one supervisor."""

    trial: int
    controller: str
    products: list[dict[str, float]]
    """per complete product: product_id, time_s_1..3, l2−l1, l3−l1 [um] from the plant's true
    pitches (``dev2_um``, ``dev3_um``: the score, which a sensor's noise or offset cannot
    hide or fake) and as measured (``measured_dev2_um``, ``measured_dev3_um``)"""
    recording: PlantRecording
    wall_s: float

    def deviations_um(self, entered_after_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        rows = [r for r in self.products if r["time_s_1"] >= entered_after_s]
        d2 = np.array([r["dev2_um"] for r in rows])
        d3 = np.array([r["dev3_um"] for r in rows])
        return d2, d3

    def summary(self, entered_after_s: float = 0.0) -> dict[str, float]:
        """max and RMS of l2−l1 and l3−l1 over the products (those that entered the line at
        or after `entered_after_s` [s] of the trial); the headline figure is the larger of
        the two."""
        d2, d3 = self.deviations_um(entered_after_s)
        s = {
            "max_dev2_um": float(np.max(np.abs(d2))), "max_dev3_um": float(np.max(np.abs(d3))),
            "rms_dev2_um": float(np.sqrt(np.mean(d2**2))), "rms_dev3_um": float(np.sqrt(np.mean(d3**2))),
        }
        s["max_dev_um"] = max(s["max_dev2_um"], s["max_dev3_um"])
        s["rms_dev_um"] = max(s["rms_dev2_um"], s["rms_dev3_um"])
        s["products"] = len(self.products)
        return s


def complete_products(samples: Iterable[StageSample]) -> list[dict[str, float]]:
    """Per product sampled at every stage: its id, stage-3 time and l2−l1, l3−l1 [um]."""
    by: dict[str, dict[int, StageSample]] = {}
    for s in samples:
        by.setdefault(s.product_id, {})[s.stage] = s
    rows = []
    for pid, st in by.items():
        if set(st) != {1, 2, 3}:
            continue
        l1, m1 = st[1].true_qualities["l1"], st[1].qualities["l1"]
        rows.append({"product_id": pid, "time_s_1": st[1].time_s, "time_s_2": st[2].time_s,
                     "time_s_3": st[3].time_s,
                     "dev2_um": st[2].true_qualities["l2"] - l1,
                     "dev3_um": st[3].true_qualities["l3"] - l1,
                     "measured_dev2_um": st[2].qualities["l2"] - m1,
                     "measured_dev3_um": st[3].qualities["l3"] - m1})
    rows.sort(key=lambda r: r["time_s_3"])
    return rows


def run_trial(
    params: R2RParams,
    scenario: Scenario,
    supervisor: Supervisor,
    *,
    seed: int,
    trial: int,
    config: ClosedLoopConfig = ClosedLoopConfig(),
    duration_s: float | None = None,
    variant: PlantVariant | None = None,
) -> TrialOutcome:
    """Run one trial of `scenario` with `supervisor` in the loop (on plant `variant`,
    default the nominal plant) and score it from the plant's true pitches."""
    t_wall = time.perf_counter()
    plant = R2RPlant(params, scenario, seed=seed, trial=trial, variant=variant)
    supervisor.start_trial(trial)
    duration = scenario.duration_s if duration_s is None else min(duration_s, scenario.duration_s)
    # pending[(stage, name)] = {product: (due_s, value)}
    pending: dict[tuple[int, str], dict[str, tuple[float, float]]] = {}
    collected: list[StageSample] = []
    everything: list[StageSample] = []
    next_cycle = config.cycle_s
    t = 0.0
    while t < duration - 1e-9:
        t = min(t + config.step_s, duration)
        plant.run_until(t)
        new = plant.pop_product_samples()
        collected += new
        everything += new
        if t >= next_cycle - 1e-9:
            next_cycle += config.cycle_s
            supervisor.observe(plant.current_inputs())
            for cmd in supervisor.plan(collected):
                due = plant.arrival_time_s(cmd.product_id, cmd.stage) - config.lead_s
                pending.setdefault((cmd.stage, cmd.name), {})[cmd.product_id] = (due, cmd.value)
            collected = []
        for (stage, name), plans in pending.items():
            if config.track_arrival:
                plans.update({pid: (plant.arrival_time_s(pid, stage) - config.lead_s, v)
                              for pid, (_, v) in plans.items()})
            due_now = [(d, v, pid) for pid, (d, v) in plans.items() if d <= t + 1e-9]
            if not due_now:
                continue
            _, value, _ = max(due_now)
            plant.set_input(name, value)
            for _, _, pid in due_now:
                del plans[pid]
    return TrialOutcome(trial, supervisor.name, complete_products(everything),
                        plant.recording(), time.perf_counter() - t_wall)


#: seed of the test trials (``koopline sim scenarios`` default): trial i of the closed loop
#: runs the same random streams as trial i of the uncontrolled test dataset.
TEST_SEED = 1


def calibrated_test_trials(params: R2RParams, test_dir: str | None = "data/r2r/test") -> list[Scenario]:
    """The three Γ1-disturbance test trials: read from the test dataset's manifest when it
    was generated with these parameters (no recalibration), else calibrated anew."""
    import json
    from dataclasses import asdict
    from pathlib import Path

    from koopline.simulator.campaign import disturbance_test_trials

    if test_dir:
        m = Path(test_dir) / "manifest.json"
        if m.is_file():
            man = json.loads(m.read_text())
            if man.get("parameters") == json.loads(json.dumps(asdict(params))):
                return [Scenario.from_dict(d) for d in man["scenarios"]]
            log.info("%s was made with other plant parameters: recalibrating the trials", m)
    scenarios, _ = disturbance_test_trials(params)
    return scenarios


def run_comparison(
    params: R2RParams,
    scenarios: list[Scenario],
    supervisors: list[Supervisor],
    *,
    trials: list[int] | None = None,
    config: ClosedLoopConfig = ClosedLoopConfig(),
    duration_s: float | None = None,
    progress: bool | None = None,
    variant: PlantVariant | None = None,
) -> list[TrialOutcome]:
    """Every selected trial (0-based indices) under every supervisor, on plant `variant` (a
    progress bar: None = only on a terminal, True = always, False = never)."""
    from koopline.model_store.settings import progress_disable
    from tqdm import tqdm

    trials = list(range(len(scenarios))) if trials is None else trials
    jobs = [(i, s) for i in trials for s in supervisors]
    out = []
    for i, sup in tqdm(jobs, desc="closed loop", unit="trial", disable=progress_disable(progress)):
        o = run_trial(params, scenarios[i], sup, seed=TEST_SEED, trial=i, config=config,
                      duration_s=duration_s, variant=variant)
        s = o.summary()
        log.info("trial %d %-7s max %.1f um, rms %.1f um (%.1f s)", i + 1, sup.name,
                 s["max_dev_um"], s["rms_dev_um"], o.wall_s)
        out.append(o)
    return out
