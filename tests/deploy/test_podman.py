"""The serving image built and run with podman, and the replicated stack under a closed-loop
trial with one replica killed (shared/design/benchmarks.md, "deployment").

Podman, runc and debootstrap are installed from Debian when missing and the Debian base is
built once per machine (tests/deploy/ensure_podman.sh, cached outside the clone); skipped
only where podman cannot be had.  The figures go to ``$DEPLOY_RESULTS_DIR/deploy.{json,md}``
(default ``out/deploy``; ``make bench`` writes them to bench/results).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import subprocess
import threading
import time
import tomllib
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest
from koopline.model_store.provenance import machine_info, timestamp
from koopline.service.contracts import MeasurementResponse
from koopline.simulator.closed_loop import (
    TEST_SEED,
    ServiceSupervisor,
    calibrated_test_trials,
    run_trial,
)
from koopline.simulator.params import R2RParams

pytestmark = [pytest.mark.e2e, pytest.mark.slow, pytest.mark.timeout(2400)]

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
VERSION = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
IMAGE = f"localhost/koopline:{VERSION}"
REDIS_IMAGE = "localhost/koopline-test-redis:bookworm"
PROMETHEUS_IMAGE = "localhost/koopline-test-prometheus:bookworm"
CA_BUNDLE = Path("/etc/ssl/certs/ca-certificates.crt")
IMAGE_LIMIT_MB = 800
READY_LIMIT_S = 15.0
#: measured figures of this module, written out by the stack test (the last one)
RESULTS: dict = {}


@dataclass
class Podman:
    """The podman command with the test machine's containers.conf (runc, ulimits)."""

    env: dict[str, str]
    base: str

    def __call__(self, *args: str, timeout: float = 180, check: bool = True,
                 env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
        r = subprocess.run(["podman", *args], env={**self.env, **(env or {})},
                           capture_output=True, text=True, timeout=timeout)
        if check and r.returncode != 0:
            raise AssertionError(f"podman {' '.join(args[:3])} … failed ({r.returncode}):\n"
                                 f"{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
        return r

    def logs(self, name: str) -> str:
        r = self("logs", "--tail", "60", name, check=False)
        return (r.stdout + r.stderr)[-6000:]


@pytest.fixture(scope="module")
def podman() -> Podman:
    r = subprocess.run(["bash", str(HERE / "ensure_podman.sh")], capture_output=True, text=True,
                       timeout=1800)
    if r.returncode == 3:
        pytest.skip(f"podman cannot be had here: {r.stderr.strip()[-500:]}")
    assert r.returncode == 0, f"ensure_podman.sh failed:\n{r.stdout}\n{r.stderr}"
    got = dict(line.split("=", 1) for line in r.stdout.splitlines() if "=" in line)
    env = {**os.environ, "CONTAINERS_CONF": got["CONTAINERS_CONF"],
           "PATH": os.environ.get("PATH", "") + ":/usr/sbin:/sbin"}
    return Podman(env, got["BASE"])


def _build(podman: Podman, tag: str, containerfile: Path, context: Path, *args: str) -> float:
    t0 = time.perf_counter()
    extra = []
    if CA_BUNDLE.is_file():  # a TLS-intercepting proxy's CA, where the machine has one
        extra = ["-v", f"{CA_BUNDLE}:/run/build-ca.crt:ro", "--build-arg", "PIP_CERT=/run/build-ca.crt"]
    podman("build", "--format", "docker", "-f", str(containerfile), "--build-arg",
           f"BASE={podman.base}", *extra, *args, "-t", tag, str(context), timeout=1800)
    return time.perf_counter() - t0


@pytest.fixture(scope="module")
def image(podman: Podman) -> str:
    RESULTS["build_s"] = round(_build(podman, IMAGE, ROOT / "deploy" / "Dockerfile", ROOT), 1)
    size = int(podman("image", "inspect", "--format", "{{.Size}}", IMAGE).stdout.strip())
    base = int(podman("image", "inspect", "--format", "{{.Size}}", podman.base).stdout.strip())
    RESULTS["image_mb"] = round(size / 1e6, 1)
    RESULTS["base_image"] = {"name": podman.base, "mb": round(base / 1e6, 1)}
    return IMAGE


@pytest.fixture(scope="module")
def standins(podman: Podman) -> None:
    """Stand-ins for the upstream redis and prom/prometheus images (Debian packages)."""
    for tag, name in ((REDIS_IMAGE, "redis"), (PROMETHEUS_IMAGE, "prometheus")):
        _build(podman, tag, HERE / "images" / f"{name}.Containerfile", HERE / "images")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tokens() -> dict[str, str]:
    return {"KOOPLINE_API_TOKENS": f"api-{secrets.token_hex(16)}",
            "KOOPLINE_ADMIN_TOKEN": f"admin-{secrets.token_hex(16)}"}


def _wait_ready(url: str, t0: float, timeout_s: float, podman: Podman, name: str) -> float:
    """Seconds from `t0` to the first 200 of /readyz."""
    while time.perf_counter() - t0 < timeout_s:
        try:
            if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                return time.perf_counter() - t0
        except httpx.HTTPError:
            pass
        state = podman("inspect", "--format", "{{.State.Status}}", name, check=False).stdout.strip()
        assert state in ("running", "created", "configured"), \
            f"{name} is {state}:\n{podman.logs(name)}"
        logs = podman.logs(name)
        assert "no model served" not in logs, f"{name} will never be ready:\n{logs}"
        time.sleep(0.2)
    raise AssertionError(f"{name} not ready after {timeout_s} s:\n{podman.logs(name)}")


def _controller_built(podman: Podman, name: str) -> str:
    """The service's log line saying how the controller was built (reused or compiled)."""
    r = podman("logs", name)
    logs = r.stdout + r.stderr
    return next((ln for ln in logs.splitlines() if "controller built" in ln), "")


def test_the_image_is_small_torch_free_and_runs_as_a_non_root_user(podman: Podman, image: str):
    user = podman("image", "inspect", "--format", "{{.Config.User}}", image).stdout.strip()
    assert user.split(":")[0] not in ("", "0", "root"), user
    health = json.loads(podman("image", "inspect", "--format", "{{json .Config.Healthcheck}}",
                               image).stdout)
    assert health["Test"][-1].count("${KOOPLINE_HTTP_PORT:-8000}/readyz") == 1, health
    probe = ("import importlib.util as u, json; print(json.dumps({m: u.find_spec(m) is not None "
             "for m in ('torch', 'scipy', 'pyarrow', 'tqdm', 'grpc_tools', 'pip', 'koopline')}))")
    found = json.loads(podman("run", "--rm", image, "python", "-c", probe).stdout)
    assert found == {"torch": False, "scipy": False, "pyarrow": False, "tqdm": False,
                     "grpc_tools": False, "pip": False, "koopline": True}
    # what takes the space (each path on its own; du counts hard-linked copies once)
    sp = "/opt/koopline/lib/python3.11/site-packages"
    paths = {"python packages (/opt/koopline)": "/opt/koopline", "casadi": f"{sp}/casadi",
             "numpy (+ its OpenBLAS)": f"{sp}/numpy {sp}/numpy.libs", "grpcio": f"{sp}/grpc",
             "koopline": f"{sp}/koopline", "C compiler (/usr/lib/gcc)": "/usr/lib/gcc",
             "/usr/lib/x86_64-linux-gnu": "/usr/lib/x86_64-linux-gnu", "/usr/bin": "/usr/bin",
             "/usr/share": "/usr/share", "whole file system": "/"}
    script = "; ".join(f"echo $(du -scmx {p} 2>/dev/null | tail -1 | cut -f1)" for p in paths.values())
    sizes = podman("run", "--rm", image, "sh", "-c", script).stdout.split()
    RESULTS["space_mb"] = dict(zip(paths, map(int, sizes), strict=True))
    assert RESULTS["image_mb"] <= IMAGE_LIMIT_MB, RESULTS["space_mb"]


def test_the_image_serves_a_product_through_every_stage_on_a_read_only_root(
        podman: Podman, image: str):
    tag = uuid.uuid4().hex[:8]
    name, vol = f"koopline-test-{tag}", f"koopline-test-solvers-{tag}"
    http, grpc_port = _free_port(), _free_port()
    tokens = _tokens()
    url = f"http://127.0.0.1:{http}"
    auth = {"Authorization": f"Bearer {tokens['KOOPLINE_API_TOKENS']}"}
    # a new volume for the solver cache (podman fills it with the image's compiled solvers);
    # a non-default HTTP port: the HEALTHCHECK must follow the configuration
    t0 = time.perf_counter()
    podman("run", "-d", "--name", name, "--read-only", "-v", f"{vol}:/var/cache/koopline",
           "-e", "KOOPLINE_API_TOKENS", "-e", "KOOPLINE_ADMIN_TOKEN",
           "-e", "KOOPLINE_HTTP_PORT=8080", "-e", "KOOPLINE_GRPC_PORT=50099",
           "-e", "KOOPLINE_LATENCY_BUDGET_MS=100",  # a loaded test machine: no deadline misses
           "-p", f"127.0.0.1:{http}:8080", "-p", f"127.0.0.1:{grpc_port}:50099", image,
           env=tokens)
    try:
        ready = _wait_ready(url, t0, 180, podman, name)
        assert podman("healthcheck", "run", name, check=False).returncode == 0, podman.logs(name)
        # nothing can be written outside the volumes (the stubs were built into the image)
        w = podman("exec", name, "sh", "-c", "id -u; touch /opt/koopline/x 2>&1; "
                   "touch /models/x 2>&1; touch /tmp/x && echo tmp-ok", check=False).stdout
        assert w.splitlines()[0] == "10001" and w.count("Read-only file system") == 2, w
        assert "tmp-ok" in w, w

        schema = httpx.get(f"{url}/schema", headers=auth, timeout=5).json()
        nominal = schema["nominal_inputs"]
        n = len(schema["schema"]["stages"])
        pid = f"img-{tag}"
        for k in range(1, n + 1):
            r = httpx.post(f"{url}/stages/{k}/measurements", headers=auth, timeout=10,
                           json={"product_id": pid, "line_id": "default",
                                 "measurements": nominal[str(k)]})
            assert r.status_code == 200, r.text
            ans = MeasurementResponse.model_validate_json(r.content)
            # the last stage has nothing downstream to command
            assert ans.solver.status == ("none" if k == n else "optimal"), ans
            assert bool(ans.commands) == (k < n) and not ans.fallback, ans
        rec = httpx.get(f"{url}/products/{pid}", headers=auth, timeout=5).json()
        assert rec["complete"] and rec["last_stage"] == n, rec
        assert [s["stage"] for s in rec["stages"]] == list(range(1, n + 1)), rec
        # gRPC answers in the same container (stubs generated at build time)
        from koopline.simulator.closed_loop import grpc_poster

        post, close = grpc_poster(f"127.0.0.1:{grpc_port}", tokens["KOOPLINE_API_TOKENS"])
        try:
            g = post(1, {"product_id": f"grpc-{tag}", "line_id": "default",
                         "measurements": nominal["1"]})
        finally:
            close()
        assert g["commands"], g
        # ... through the compiled front the image carries (KOOPLINE_GRPC_FRONT=native)
        r = podman("logs", name)
        assert "gRPC through the compiled front" in r.stdout + r.stderr, podman.logs(name)
        ps = podman("exec", name, "sh", "-c", "cat /proc/[0-9]*/cmdline | tr '\\0' ' '",
                    check=False).stdout
        assert "/opt/front/koopline-grpc-front --listen" in ps, ps
        built = _controller_built(podman, name)
    except BaseException:
        print(podman.logs(name))
        raise
    finally:
        podman("rm", "-f", "-t", "2", name, check=False)
        podman("volume", "rm", "-f", vol, check=False)

    assert "reused={'fast': True}" in built, f"the image's compiled solver was not used: {built}"

    # the same start with an empty solver cache (in the /tmp tmpfs of --read-only): it
    # compiles them
    t1 = time.perf_counter()
    podman("run", "-d", "--name", name, "--read-only", "-e", "KOOPLINE_SOLVER_CACHE=/tmp/solvers",
           "-e", "KOOPLINE_API_TOKENS", "-e", "KOOPLINE_ADMIN_TOKEN",
           "-p", f"127.0.0.1:{http}:8000", image, env=tokens)
    try:
        ready_compiling = _wait_ready(url, t1, 600, podman, name)
        built = _controller_built(podman, name)
    finally:
        podman("rm", "-f", "-t", "2", name, check=False)
    assert "reused={'fast': False}" in built, f"an empty cache did not compile: {built}"
    RESULTS["ready_s"] = round(ready, 2)
    RESULTS["ready_compiling_s"] = round(ready_compiling, 2)
    assert ready <= READY_LIMIT_S, f"ready after {ready:.1f} s (solvers shipped in the image)"


@dataclass
class FailoverPoster:
    """Stage posts sent to the replicas alternately; a post that fails (connection error,
    timeout, 5xx) is retried on the other replica with the same Idempotency-Key, so a retry
    of a post the dead replica did commit is answered from its record, never applied twice.
    `on_post(n)` is called after the n-th acknowledged post (the test kills a replica there)."""

    urls: list[str]
    token: str
    on_post: object = None
    attempts: int = 4
    acked: dict[str, int] = field(default_factory=dict)
    served_by: dict[str, int] = field(default_factory=dict)
    retries: int = 0
    failed: list[str] = field(default_factory=list)
    _n: int = 0

    def __post_init__(self) -> None:
        self._clients = [httpx.Client(base_url=u, timeout=3.0,
                                      headers={"Authorization": f"Bearer {self.token}"})
                         for u in self.urls]

    def post(self, stage: int, body: dict) -> dict:
        key = f"{body['product_id']}.s{stage}"
        first = self._n % len(self._clients)
        err = ""
        for a in range(self.attempts):
            i = (first + a) % len(self._clients)
            try:
                r = self._clients[i].post(f"/stages/{stage}/measurements", json=body,
                                          headers={"Idempotency-Key": key})
            except httpx.HTTPError as e:
                err = f"{self.urls[i]}: {type(e).__name__}"
            else:
                if r.status_code == 200:
                    break
                if r.status_code < 500:  # the request itself is wrong: no retry
                    err = f"HTTP {r.status_code}: {r.text[:200]}"
                    self.failed.append(f"{key}: {err}")
                    raise RuntimeError(err)
                err = f"{self.urls[i]}: HTTP {r.status_code}"
            self.retries += 1
            time.sleep(0.05 * a)
        else:
            self.failed.append(f"{key}: {err}")
            raise RuntimeError(err)
        self._n += 1
        self.acked[body["product_id"]] = stage
        self.served_by[self.urls[i]] = self.served_by.get(self.urls[i], 0) + 1
        if self.on_post:
            self.on_post(self._n)
        return MeasurementResponse.model_validate_json(r.content).model_dump(by_alias=True)

    def close(self) -> None:
        for c in self._clients:
            c.close()


def _targets(prom: str) -> dict[str, str]:
    """replica label -> health of Prometheus' active koopline targets."""
    try:
        t = httpx.get(f"{prom}/api/v1/targets", timeout=2).json()["data"]["activeTargets"]
    except (httpx.HTTPError, ValueError, KeyError):
        return {}
    return {x["labels"].get("replica", x["scrapeUrl"]): x["health"] for x in t
            if x["labels"].get("job") == "koopline"}


def _wait_for(cond, timeout_s: float, what: str):
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout_s:
        v = cond()
        if v:
            return v
        time.sleep(0.5)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def test_two_replicas_on_redis_lose_nothing_when_one_is_killed_mid_trial(
        podman: Podman, image: str, standins: None, tmp_path: Path):
    pod = f"koopline-test-{uuid.uuid4().hex[:8]}"
    ports = {k: _free_port() for k in ("HTTP_A", "HTTP_B", "GRPC_A", "GRPC_B", "PROMETHEUS")}
    tokens = _tokens()
    # a loaded test machine: no post refused for missing the 10 ms deadline
    env = {**podman.env, **tokens, "STACK_POD": pod, "STACK_IMAGE": image,
           "STACK_LATENCY_BUDGET_MS": "100",
           "STACK_REDIS_IMAGE": REDIS_IMAGE, "STACK_PROMETHEUS_IMAGE": PROMETHEUS_IMAGE,
           **{f"STACK_{k}": str(v) for k, v in ports.items()}}
    stack = ROOT / "deploy" / "podman-stack.sh"
    url_a, url_b = (f"http://127.0.0.1:{ports[k]}" for k in ("HTTP_A", "HTTP_B"))
    prom = f"http://127.0.0.1:{ports['PROMETHEUS']}"
    up = subprocess.run(["bash", str(stack), "up"], env=env, capture_output=True, text=True,
                        timeout=300)
    assert up.returncode == 0, f"stack up failed:\n{up.stdout}\n{up.stderr}"
    killed = threading.Event()
    try:
        t0 = time.perf_counter()
        for u, c in ((url_a, f"{pod}-a"), (url_b, f"{pod}-b")):
            _wait_ready(u, t0, 240, podman, c)
        seen = _wait_for(lambda: (lambda t: t if list(t.values()).count("up") == 2 else None)(
            _targets(prom)), 60, "Prometheus to scrape both replicas")

        def kill_a(n: int) -> None:
            if n == KILL_AFTER and not killed.is_set():
                killed.set()
                # from another thread, so posts are in flight while the replica dies
                threading.Thread(target=podman, args=("kill", f"{pod}-a"), daemon=True).start()

        poster = FailoverPoster([url_a, url_b], tokens["KOOPLINE_API_TOKENS"], on_post=kill_a)
        sup = ServiceSupervisor("sdk-stack", poster.post, close=poster.close)
        p = R2RParams()
        scenario = calibrated_test_trials(p, str(ROOT / "data" / "r2r" / "test"))[0]
        try:
            outcome = run_trial(p, scenario, sup, seed=TEST_SEED, trial=0, duration_s=TRIAL_S)
        finally:
            sup.close()
        assert killed.is_set(), f"the trial ended after {poster._n} posts, before the kill"
        state_a = podman("inspect", "--format", "{{.State.Status}}", f"{pod}-a").stdout.strip()
        assert state_a == "exited", state_a
        # Prometheus notices the dead replica (it really scrapes both)
        _wait_for(lambda: _targets(prom).get("a") == "down", 30, "replica a to be down")

        # every acknowledged post is recorded: in the survivor's answer and in Redis
        auth = {"Authorization": f"Bearer {tokens['KOOPLINE_API_TOKENS']}"}
        lost = []
        with httpx.Client(base_url=url_b, headers=auth, timeout=5) as c:
            for pid, stage in poster.acked.items():
                r = c.get(f"/products/{pid}")
                if r.status_code != 200 or r.json()["last_stage"] < stage:
                    lost.append((pid, stage, r.status_code))
        keys = podman("exec", f"{pod}-redis", "redis-cli", "--scan", "--pattern",
                      "{koopline}:product:default|*").stdout.split()
        in_redis = {k.rsplit("|", 1)[1] for k in keys}
        lost += [(pid, s, "not in redis") for pid, s in poster.acked.items() if pid not in in_redis]
        posts = sum(poster.served_by.values())
    except BaseException:
        for c in ("a", "b", "prometheus"):
            print(f"--- {pod}-{c}\n{podman.logs(f'{pod}-{c}')}")
        raise
    finally:
        subprocess.run(["bash", str(stack), "down"], env=env, capture_output=True, timeout=120)

    summary = outcome.summary()
    RESULTS["stack"] = {
        "replicas": 2, "posts": posts, "failed_posts": len(poster.failed),
        "lost_records": len(lost), "prometheus_targets_up": list(seen.values()).count("up"),
        "retries": poster.retries, "killed_after_posts": KILL_AFTER,
        "posts_by_replica": {"a": poster.served_by.get(url_a, 0), "b": poster.served_by.get(url_b, 0)},
        "products": len(poster.acked), "trial_s": TRIAL_S,
        "max_dev_um": round(summary["max_dev_um"], 2), "rms_dev_um": round(summary["rms_dev_um"], 2),
        "skipped": sup.stats.skipped,
    }
    assert not poster.failed, poster.failed[:5]
    assert not lost, lost[:5]
    assert poster.served_by.get(url_a, 0) >= KILL_AFTER // 2 - 1 and poster.served_by.get(url_b, 0) > posts // 2
    assert posts > 2 * KILL_AFTER
    _write_results()


def test_the_compose_file_runs_the_stack_with_podman_compose(
        podman: Podman, image: str, standins: None):
    exe = shutil.which("podman-compose")
    if exe is None:
        pytest.skip("podman-compose not installed (Debian's package could not be had)")
    project = f"kltest{uuid.uuid4().hex[:8]}"
    ports = {k: _free_port() for k in ("HTTP_A", "HTTP_B", "GRPC_A", "GRPC_B", "PROMETHEUS")}
    tokens = _tokens()
    env = {**podman.env, **tokens, "REDIS_IMAGE": REDIS_IMAGE, "PROMETHEUS_IMAGE": PROMETHEUS_IMAGE,
           "STACK_LATENCY_BUDGET_MS": "100",
           **{f"STACK_{k}": str(v) for k, v in ports.items()}}
    compose = [exe, "-p", project, "-f", str(ROOT / "deploy" / "compose.yaml")]
    url_a, url_b = (f"http://127.0.0.1:{ports[k]}" for k in ("HTTP_A", "HTTP_B"))
    auth = {"Authorization": f"Bearer {tokens['KOOPLINE_API_TOKENS']}"}
    try:
        up = subprocess.run([*compose, "up", "-d", "redis", "koopline-a", "koopline-b",
                             "prometheus"], env=env, capture_output=True, text=True, timeout=300)
        assert up.returncode == 0, up.stdout[-3000:] + up.stderr[-3000:]
        t0 = time.perf_counter()
        for u, c in ((url_a, f"{project}_koopline-a_1"), (url_b, f"{project}_koopline-b_1")):
            _wait_ready(u, t0, 240, podman, c)
        _wait_for(lambda: list(_targets(f"http://127.0.0.1:{ports['PROMETHEUS']}").values())
                  .count("up") == 2, 60, "Prometheus to scrape both compose replicas")
        # one product, stage 1 on replica a and stage 2 on replica b: the state is shared
        nominal = httpx.get(f"{url_a}/schema", headers=auth, timeout=5).json()["nominal_inputs"]
        for k, u in ((1, url_a), (2, url_b)):
            r = httpx.post(f"{u}/stages/{k}/measurements", headers=auth, timeout=10,
                           json={"product_id": f"{project}-p", "measurements": nominal[str(k)]})
            assert r.status_code == 200, r.text
        rec = httpx.get(f"{url_a}/products/{project}-p", headers=auth, timeout=5).json()
        assert rec["last_stage"] == 2, rec
    finally:
        subprocess.run([*compose, "down"], env=env, capture_output=True, timeout=180)
        podman("volume", "rm", "-f", f"{project}_solver-cache", check=False)
        podman("network", "rm", "-f", f"{project}_default", check=False)


#: simulated seconds of test trial 1 (Γ1 step at 40 s) and the post after which replica a dies
TRIAL_S = 90.0
KILL_AFTER = 40


def _write_results() -> None:
    need = ("image_mb", "build_s", "ready_s", "stack")
    if any(k not in RESULTS for k in need):  # a partial run (-k): nothing to write
        return
    doc = {"benchmark": "deploy", "image": IMAGE, **RESULTS, "engine": _engine(),
           "machine": machine_info(), "timestamp": timestamp()}
    out = Path(os.environ.get("DEPLOY_RESULTS_DIR") or ROOT / "out" / "deploy")
    out.mkdir(parents=True, exist_ok=True)
    (out / "deploy.json").write_text(json.dumps(doc, indent=2) + "\n")
    (out / "deploy.md").write_text(_markdown(doc))


def _engine() -> str:
    r = subprocess.run(["podman", "--version"], capture_output=True, text=True)
    runc = shutil.which("runc") or "/usr/sbin/runc"
    v = subprocess.run([runc, "--version"], capture_output=True, text=True).stdout.splitlines()
    return f"{r.stdout.strip()}, {v[0] if v else 'runc'}"


def _markdown(d: dict) -> str:
    s = d["stack"]
    space = "\n".join(f"| `{p}` | {mb} |" for p, mb in sorted(d.get("space_mb", {}).items(),
                                                              key=lambda kv: -kv[1]))
    return f"""# Deployment (podman)

{d['timestamp']}, {d['machine'].get('cpu_model', '')}, {d['machine'].get('cores', '')} cores; {d['engine']}.
Base image `{d['base_image']['name']}` ({d['base_image']['mb']} MB, Debian bookworm by debootstrap).

| figure | value | target |
| --- | --- | --- |
| serving image, uncompressed | {d['image_mb']} MB | ≤ 800 MB, torch-free |
| build (this run; cached layers are reused) | {d['build_s']} s | |
| start to ready (new volume: the image's compiled solvers) | {d['ready_s']} s | ≤ 15 s |
| start to ready, empty solver cache (compiles them) | {d['ready_compiling_s']} s | |
| stack: replicas / Prometheus targets up | {s['replicas']} / {s['prometheus_targets_up']} | 2 / 2 |
| closed-loop trial: acknowledged posts (a / b) | {s['posts']} ({s['posts_by_replica']['a']} / {s['posts_by_replica']['b']}) | |
| replica a killed after post | {s['killed_after_posts']} | |
| retries to the other replica | {s['retries']} | |
| failed posts after retries | {s['failed_posts']} | 0 |
| lost records (acknowledged, not in the survivor's answer or Redis) | {s['lost_records']} | 0 |
| trial max / RMS deviation | {s['max_dev_um']} / {s['rms_dev_um']} µm | |

What takes the space (MB; hard-linked copies counted once):

| path | MB |
| --- | --- |
{space}
"""
