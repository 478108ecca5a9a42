"""The compiled gRPC front (``KOOPLINE_GRPC_FRONT=native``) against real serve processes:
refusals instead of the core's cancellations under a burst, the front's lifecycle (started
again when it dies, gone with its serve process), and a clear error where it is required but
cannot be had."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import pytest
from koopline.service.grpc_api.codegen import stubs
from servicekit import API_TOKEN, metric, stage_inputs, until

pytestmark = [pytest.mark.e2e]

pb2, pb2_grpc = stubs()
MD = (("authorization", f"Bearer {API_TOKEN}"),)
ROOT = Path(__file__).resolve().parents[2]


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _front_pid(svc) -> int:
    for c in _children(svc.pid):
        try:
            if b"koopline-grpc-front" in Path(f"/proc/{c}/cmdline").read_bytes():
                return c
        except OSError:
            continue
    raise AssertionError(f"no koopline-grpc-front child of {svc.pid}")


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"






def _call(svc, pid: str, timeout: float = 10):
    with grpc.insecure_channel(svc.grpc) as ch:
        return pb2_grpc.QualityControlStub(ch).PostMeasurements(
            pb2.MeasurementRequest(stage=1, product_id=pid, measurements=stage_inputs(1)),
            metadata=MD, timeout=timeout)


def _burst_while_frozen(svc, prefix: str, n: int):
    """`n` stage-1 calls sent at once while the serve process is frozen (SIGSTOP: as busy as
    it gets): the errors of those answered within 1 s (the front's own refusals), and every
    call's future, all answered once the process runs again."""
    os.kill(svc.pid, signal.SIGSTOP)
    try:
        with grpc.insecure_channel(svc.grpc) as ch:
            stub = pb2_grpc.QualityControlStub(ch)
            futs = [stub.PostMeasurements.future(pb2.MeasurementRequest(
                stage=1, product_id=f"{prefix}-{i}", measurements=stage_inputs(1)),
                metadata=MD, timeout=30) for i in range(n)]
            time.sleep(1.0)
            early = [f.exception() for f in futs if f.done()]
            os.kill(svc.pid, signal.SIGCONT)
            for f in futs:
                f.exception()
    finally:
        os.kill(svc.pid, signal.SIGCONT)
    return early, futs


def test_a_burst_beyond_what_fits_the_deadline_is_refused_not_cancelled(spawn, native_front):
    """300 calls at once with the real 10 ms deadline: grpcio's server leaves most in the
    core's queue (beyond KOOPLINE_GRPC_MAX_PENDING it cancels them); through the front every
    call is answered, OK or RESOURCE_EXHAUSTED with the service's code, and every refusal is
    counted."""
    svc = spawn(KOOPLINE_GRPC_FRONT="native", KOOPLINE_DEFAULT_DEADLINE_MS="10",
                KOOPLINE_GRPC_MAX_PENDING="32")
    svc.wait_ready()
    with grpc.insecure_channel(svc.grpc) as ch:
        stub = pb2_grpc.QualityControlStub(ch)
        futs = [stub.PostMeasurements.future(pb2.MeasurementRequest(
            stage=1, product_id=f"burst-{i}", measurements=stage_inputs(1)), metadata=MD,
            timeout=30) for i in range(300)]
        codes, refusals = [], []
        for f in futs:
            try:
                f.result()
                codes.append(grpc.StatusCode.OK)
            except grpc.RpcError as e:
                codes.append(e.code())
                if e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
                    refusals.append(dict(e.trailing_metadata() or ()))
    assert set(codes) <= {grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED}, set(codes)
    assert refusals and codes.count(grpc.StatusCode.OK) >= 1, codes
    assert all(t["koopline-error"] in ("overloaded", "deadline_exceeded")
               and t["retry-after"] == "1" for t in refusals), refusals[:3]
    assert metric(svc, "koopline_refused_total", protocol="grpc") == len(refusals)
    assert metric(svc, "koopline_posts_in_flight") == 0
    # a refused product stored nothing: its stage 1 goes through now
    i = codes.index(grpc.StatusCode.RESOURCE_EXHAUSTED)
    assert _call(svc, f"burst-{i}").stage == 1


def test_the_front_refuses_on_arrival_while_the_serve_process_is_busy(spawn, native_front):
    """The front judges arrivals at the gate's pace itself: with the serve process frozen
    (SIGSTOP: as busy as it gets), a burst is answered RESOURCE_EXHAUSTED at once, beyond the
    few calls that fit the deadline, each in the gate's words; once the process runs again
    it answers or refuses those few, and counts every refusal the front made."""
    svc = spawn(KOOPLINE_GRPC_FRONT="native", KOOPLINE_DEFAULT_DEADLINE_MS="5")
    svc.wait_ready()
    for i in range(20):  # the gate learns its pace (and tells the front)
        assert _call(svc, f"warm-{i}").stage == 1
    refused_before = metric(svc, "koopline_refused_total", protocol="grpc") or 0
    early, futs = _burst_while_frozen(svc, "frozen", 60)
    # a post of the toy model costs well under 1 ms: a few of them fit 5 ms, handed over
    assert len(early) >= 30, len(early)
    assert all(e is not None and e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
               for e in early), {e.code() if e else "OK" for e in early}
    assert all("posts ahead would keep this one from finishing within its 5.0 ms deadline"
               in e.details() and dict(e.trailing_metadata())["koopline-error"] == "overloaded"
               for e in early), early[0].details()
    codes = [f.exception().code() if f.exception() else grpc.StatusCode.OK for f in futs]
    assert set(codes) <= {grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED}
    refused = codes.count(grpc.StatusCode.RESOURCE_EXHAUSTED)
    until(lambda: metric(svc, "koopline_refused_total", protocol="grpc") - refused_before
          == refused)
    assert metric(svc, "koopline_posts_in_flight") == 0


def test_the_front_counts_the_http_posts_in_flight_ahead_of_its_calls(spawn, native_front):
    """HTTP's posts share the serve process with gRPC's calls, so the front counts them
    ahead of its calls too.  Three HTTP posts whose bodies are still coming in are in flight
    (a post is admitted before its body is read); the serve process tells the front so with
    its next answer; then, with the serve process frozen, a burst of 5 calls against
    KOOPLINE_MAX_IN_FLIGHT=4: the front hands over one (1 + 3 in flight) and refuses the
    other four at once, naming the bound (counting only its own calls it would have handed
    over four)."""
    svc = spawn(KOOPLINE_GRPC_FRONT="native", KOOPLINE_MAX_IN_FLIGHT="4",
                KOOPLINE_HTTP_BODY_TIMEOUT_S="60")
    svc.wait_ready()
    for i in range(10):  # the gate learns its pace (and tells the front)
        assert _call(svc, f"warm-{i}").stage == 1
    host, port = svc.url.removeprefix("http://").rsplit(":", 1)
    head = (f"POST /stages/1/measurements HTTP/1.1\r\nHost: {host}\r\n"
            f"Authorization: Bearer {API_TOKEN}\r\nContent-Type: application/json\r\n"
            "Content-Length: 400\r\n\r\n{").encode()
    socks = [socket.create_connection((host, int(port)), timeout=10) for _ in range(3)]
    try:
        for s in socks:
            s.sendall(head)
        until(lambda: metric(svc, "koopline_posts_in_flight") == 3)
        assert _call(svc, "after-http").stage == 1  # its answer tells the front of the three
        early, _ = _burst_while_frozen(svc, "mixed", 5)
    finally:
        for s in socks:
            s.close()
    assert len(early) == 4, [e.details() if e else "OK" for e in early]
    assert all(e is not None and e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
               and "4 posts are in flight (KOOPLINE_MAX_IN_FLIGHT)" in e.details()
               for e in early), [e.details() if e else "OK" for e in early]
    until(lambda: metric(svc, "koopline_posts_in_flight") == 0)


def test_refusals_do_not_wait_for_a_serve_process_that_does_not_read(spawn, native_front):
    """The front reports every refusal to the serve process (for its metrics); while that
    process is frozen it reads nothing, its socket's buffer fills after a few hundred
    reports, and a front that then blocked on the socket would hold the very threads that
    should refuse the next calls.  Thousands of calls to a frozen serve process are all
    refused while it stays frozen, but for the few it had admitted; once it runs again the
    reports reach it, every refusal counted."""
    # the bound on posts in flight is what the front may hand over at most: on a fast host
    # the pace alone lets ≈ 25 through within a 5 ms deadline (measured)
    bound = 12
    svc = spawn(KOOPLINE_GRPC_FRONT="native", KOOPLINE_DEFAULT_DEADLINE_MS="5",
                KOOPLINE_MAX_IN_FLIGHT=str(bound))
    svc.wait_ready()
    for i in range(20):  # the gate learns its pace (and tells the front)
        assert _call(svc, f"warm-{i}").stage == 1
    refused_before = metric(svc, "koopline_refused_total", protocol="grpc") or 0
    n = 3000
    os.kill(svc.pid, signal.SIGSTOP)
    try:
        with grpc.insecure_channel(svc.grpc) as ch:
            stub = pb2_grpc.QualityControlStub(ch)
            futs = []
            for i in range(n):
                futs.append(stub.PostMeasurements.future(pb2.MeasurementRequest(
                    stage=1, product_id=f"flood-{i}", measurements=stage_inputs(1)),
                    metadata=MD, timeout=60))
            t_end = time.monotonic() + 10
            while time.monotonic() < t_end and sum(not f.done() for f in futs) > bound:
                time.sleep(0.05)
            waiting = [i for i, f in enumerate(futs) if not f.done()]
            os.kill(svc.pid, signal.SIGCONT)
            for f in futs:
                f.exception()
    finally:
        os.kill(svc.pid, signal.SIGCONT)
    assert len(waiting) <= bound, f"{len(waiting)} of {n} calls unanswered while frozen"
    codes = [f.exception().code() if f.exception() else grpc.StatusCode.OK for f in futs]
    assert set(codes) <= {grpc.StatusCode.OK, grpc.StatusCode.RESOURCE_EXHAUSTED}
    assert all(codes[i] == grpc.StatusCode.RESOURCE_EXHAUSTED
               for i in range(n) if i not in set(waiting))
    refused = codes.count(grpc.StatusCode.RESOURCE_EXHAUSTED)
    until(lambda: metric(svc, "koopline_refused_total", protocol="grpc") - refused_before
          == refused, timeout=30)
    assert metric(svc, "koopline_posts_in_flight") == 0


def test_a_front_that_dies_is_started_again_on_its_port(spawn, native_front):
    svc = spawn(KOOPLINE_GRPC_FRONT="native")
    svc.wait_ready()
    assert _call(svc, "before").stage == 1
    first = _front_pid(svc)
    os.kill(first, signal.SIGKILL)
    until(lambda: metric(svc, "koopline_grpc_front_restarts_total") == 1)
    second = until(lambda: next((c for c in _children(svc.pid) if c != first and b"grpc-front"
                                  in Path(f"/proc/{c}/cmdline").read_bytes()), None))

    def answers() -> bool:
        try:
            return _call(svc, f"after-{time.monotonic_ns()}", timeout=2).stage == 1
        except grpc.RpcError:
            return False

    until(answers, timeout=15)
    assert any(r.get("level") == "ERROR" and "gRPC front stopped" in r.get("msg", "")
               for r in svc.log_records())
    assert second != first and _alive(second)


def test_the_front_does_not_outlive_its_serve_process(spawn, native_front):
    svc = spawn(KOOPLINE_GRPC_FRONT="native")
    svc.wait_ready()
    front = _front_pid(svc)
    svc.proc.send_signal(signal.SIGKILL)
    svc.proc.wait(10)
    until(lambda: not _alive(front), timeout=10)


def _serve_refused(registry: Path, **env: str) -> str:
    """`koopline serve` with `env` on top: it must stop at start with status 2; its stderr."""
    full = {**os.environ, "KOOPLINE_MODEL_STORE": str(registry), "KOOPLINE_API_TOKENS": API_TOKEN,
            **env}
    r = subprocess.run([sys.executable, "-m", "koopline", "serve", "--http-port", "0",
                        "--grpc-port", "0"], env=full, capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    assert r.returncode == 2, r.stderr[-2000:]
    return r.stderr


def test_a_required_front_that_cannot_be_had_stops_the_start_with_the_reason(tmp_path,
                                                                            toy_registry):
    err = _serve_refused(toy_registry, KOOPLINE_GRPC_FRONT="native",
                         KOOPLINE_TOOLS_DIR=str(tmp_path / "no-tools"))
    assert "KOOPLINE_GRPC_FRONT=native: the compiled gRPC front cannot be had: not built" \
        in err, err[-2000:]


def test_a_bad_grpc_front_setting_is_refused_by_name(tmp_path, toy_registry):
    err = _serve_refused(toy_registry, KOOPLINE_GRPC_FRONT="cpp")
    assert "grpc_front" in err, err[-2000:]


def test_a_prebuilt_front_is_used_as_is_without_build_tools(spawn, native_front, tmp_path):
    """KOOPLINE_GRPC_FRONT_EXE (an image without protoc or a compiler): the program is used
    where it is, nothing is built, and gRPC is served through it."""
    exe = tmp_path / "bin" / "koopline-grpc-front"
    exe.parent.mkdir()
    shutil.copy2(native_front, exe)
    svc = spawn(KOOPLINE_GRPC_FRONT="native", KOOPLINE_GRPC_FRONT_EXE=str(exe),
                KOOPLINE_TOOLS_DIR=str(tmp_path / "no-tools"))
    svc.wait_ready()
    assert _call(svc, "prebuilt").stage == 1
    assert str(exe) in Path(f"/proc/{_front_pid(svc)}/cmdline").read_bytes().decode(errors="replace")
    assert not (tmp_path / "no-tools").exists()


def test_a_prebuilt_front_that_is_missing_or_of_another_version_is_refused(
        tmp_path, toy_registry, native_front):
    err = _serve_refused(toy_registry, KOOPLINE_GRPC_FRONT="native",
                         KOOPLINE_GRPC_FRONT_EXE=str(tmp_path / "nothing"))
    assert f"KOOPLINE_GRPC_FRONT_EXE={tmp_path / 'nothing'} is not an executable file" \
        in err, err[-2000:]
    # a front of another frame protocol says so and binds nothing
    r = subprocess.run([str(native_front), "--listen", "127.0.0.1:0", "--backend",
                        str(tmp_path / "sock"), "--max-message", "1000", "--protocol", "1"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "speaks frame protocol 1" in r.stderr, r.stderr
