"""The compiled gRPC front (``front.cc``, ``KOOPLINE_GRPC_FRONT``) and its bridge to the serve
process, and the build of C++ programs against gRPC's C++ library.

grpcio's Python server spends about 0.7 ms of interpreter time on every call before the
service computes anything, and the calls it has not picked up yet wait in the gRPC core's
queue, unseen: past saturation the core cancels them (``CANCELLED``) instead of the service
refusing them.  ``koopline-grpc-front`` serves the same ``koopline.v1.QualityControl``,
``grpc.health.v1`` and reflection from gRPC's C++ callback API on threads of its own, stamps
each call as it arrives (``CLOCK_MONOTONIC``, the clock of ``time.perf_counter``), and hands
it over one Unix stream socket to this process, where :class:`NativeGrpcServer` reads every
waiting call at once, refuses at once what the admission gate refuses (it sees the real
arrival), and computes the rest one per loop iteration (or on worker threads where the store
does network I/O), exactly as the grpc.aio server does (:class:`~.server.PostCalls`).  Past
saturation this process is busy computing, and a call it has to refuse would wait for it:
so the front also refuses on arrival, itself, what the gate would refuse on arrival, at the
gate's pace that this process keeps it informed of (``PACE`` frames), and reports each such
refusal for the metrics.  The frame format is in ``front.cc``'s header comment.

The program is built once per sources, ``.proto`` and compiler into
``<tools_dir>/grpc-front/<hash>/`` (``koopline grpc-front build``, ``make grpc-front``), from
Debian's :data:`DEBIAN_PACKAGES`; ``KOOPLINE_GRPC_FRONT=auto`` (the default) uses it where it
is built and the grpc.aio server otherwise, ``native`` insists on it, ``python`` never uses it.
"""

from __future__ import annotations

import asyncio
import contextvars
import functools
import hashlib
import logging
import os
import shutil
import struct
import subprocess
import tempfile
import threading
import time
import uuid
from collections import deque
from concurrent import futures
from pathlib import Path

import grpc
import uvloop
from koopline.service.errors import ServiceError
from koopline.service.grpc_api.codegen import stubs
from koopline.service.grpc_api.server import INTERNAL_MESSAGE, PostCalls, response_to_proto
from koopline.service.logs import new_request_id, request_id_var
from koopline.service.runtime import ServiceRuntime

__all__ = ["DEBIAN_PACKAGES", "FRONT", "NativeBuildError", "NativeGrpcServer", "build_front",
           "build_programs", "built_front", "grpc_build_tools"]

log = logging.getLogger("koopline.service")
pb2, _ = stubs()

HERE = Path(__file__).resolve().parent
PROTO = HERE / "koopline.proto"
FRONT = "koopline-grpc-front"
FRONT_SOURCE = HERE / "front.cc"
#: what a build against gRPC's C++ library needs, as Debian packages
DEBIAN_PACKAGES = ("libgrpc++-dev protobuf-compiler-grpc libprotobuf-dev protobuf-compiler "
                   "pkg-config g++")

#: the frame protocol's version (front.cc's kProtocol): a front of another version refuses
#: to start, naming both
PROTOCOL = 3
_CALL, _OK, _ERROR, _HEALTH, _STOP, _BOUND, _PACE, _REFUSED = 1, 2, 3, 4, 5, 6, 7, 8
_CALL_HEAD = struct.Struct("<QqqH")
_PACE_BODY = struct.Struct("<IIIIII")
_REFUSED_BODY = struct.Struct("<BqII")
_REFUSAL_REASONS = ("queue", "in_flight")
#: the gate's pace is sent to the front when it moved by this fraction, or after this long
_PACE_CHANGE = 0.02
_PACE_EVERY_S = 0.1
_U16, _U32 = struct.Struct("<H"), struct.Struct("<I")
#: seconds the front has to bind its port and say so
_BIND_TIMEOUT_S = 10.0
#: seconds between restarts of a front that died
_RESTART_DELAY_S = 1.0


class NativeBuildError(RuntimeError):
    """A program cannot be built against gRPC's C++ library here (the message says why)."""


# --------------------------------------------------------------------------------------
# building
# --------------------------------------------------------------------------------------

def _run(cmd: list[str], what: str) -> str:
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.SubprocessError) as e:
        raise NativeBuildError(f"{what}: {e}") from None
    if r.returncode != 0:
        raise NativeBuildError(f"{what} failed: {(r.stderr or r.stdout).strip()[-2000:]}")
    return r.stdout


def grpc_build_tools(hint: str = "make grpc-front") -> tuple[str, str, str, str]:
    """protoc, grpc_cpp_plugin, pkg-config and the C++ compiler (``$CXX``, else g++);
    :class:`NativeBuildError` naming what is missing and what installs it (`hint`)."""
    protoc, plugin, pkg, cxx = (shutil.which(t) for t in
                                ("protoc", "grpc_cpp_plugin", "pkg-config",
                                 os.environ.get("CXX", "g++")))
    missing = [n for n, t in (("protoc", protoc), ("grpc_cpp_plugin", plugin),
                              ("pkg-config", pkg), ("a C++ compiler", cxx)) if t is None]
    if missing:
        raise NativeBuildError(f"{', '.join(missing)} not found; install {DEBIAN_PACKAGES} "
                               f"({hint})")
    if subprocess.run([pkg, "--exists", "grpc++", "protobuf"]).returncode != 0:
        raise NativeBuildError(f"pkg-config knows no grpc++/protobuf; install "
                               f"{DEBIAN_PACKAGES} ({hint})")
    return protoc, plugin, pkg, cxx


def _build_dir(sources: dict[str, Path], headers: tuple[Path, ...], root: Path,
               tools: tuple[str, str, str, str]) -> Path:
    protoc, _, pkg, cxx = tools
    versions = _run([protoc, "--version"], "protoc --version") + _run(
        [pkg, "--modversion", "grpc++", "protobuf"], "pkg-config --modversion") + _run(
        [cxx, "--version"], f"{cxx} --version").splitlines()[0]
    h = hashlib.sha256(b"".join(p.read_bytes() for p in (*sources.values(), *headers))
                       + (PROTO.read_text() + versions).encode()).hexdigest()
    return root / h[:20]


def build_programs(sources: dict[str, Path], root: Path, *, headers: tuple[Path, ...] = (),
                   libs: tuple[str, ...] = (), hint: str = "make grpc-front",
                   build: bool = True) -> Path | None:
    """The directory under `root` holding the programs `sources` (name → ``.cc``) compiled
    with the C++ code of ``koopline.proto`` against gRPC's C++ library (and `libs`), built
    now where they are not yet (about 20 s a program) unless `build` is false (then None).
    Keyed on the sources, `headers`, the .proto and the tools' versions."""
    tools = grpc_build_tools(hint)
    directory = _build_dir(sources, headers, root, tools)
    if all((directory / exe).is_file() for exe in sources):
        return directory
    if not build:
        return None
    protoc, plugin, pkg, cxx = tools
    work = directory / f"tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    work.mkdir(parents=True)
    try:
        _run([protoc, f"-I{PROTO.parent}", f"--cpp_out={work}", f"--grpc_out={work}",
              f"--plugin=protoc-gen-grpc={plugin}", str(PROTO)], "protoc (C++ code)")
        flags = _run([pkg, "--cflags", "--libs", "grpc++", "protobuf"], "pkg-config").split()
        includes = sorted({f"-I{h.parent}" for h in headers})
        for exe, src in sources.items():
            _run([cxx, "-std=c++17", "-O2", f"-I{work}", *includes, str(src),
                  str(work / "koopline.pb.cc"), str(work / "koopline.grpc.pb.cc"),
                  "-o", str(work / exe), *flags, *libs, "-lpthread"], f"compiling {src.name}")
        for exe in sources:
            os.replace(work / exe, directory / exe)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return directory


def _front_root(tools_dir: Path | None) -> Path:
    from koopline.model_store.settings import default_tools_dir

    return (Path(tools_dir) if tools_dir is not None else default_tools_dir()) / "grpc-front"


def build_front(tools_dir: Path | None = None) -> Path:
    """The compiled front, built now where it is not yet (:class:`NativeBuildError` else)."""
    directory = build_programs({FRONT: FRONT_SOURCE}, _front_root(tools_dir),
                               libs=("-lgrpc++_reflection",))
    assert directory is not None
    return directory / FRONT


def built_front(tools_dir: Path | None = None,
                prebuilt: Path | None = None) -> tuple[Path | None, str | None]:
    """(the compiled front, None) where it is built for these sources and tools, or
    `prebuilt` (``KOOPLINE_GRPC_FRONT_EXE``) where given and executable; else (None, why
    not).  Builds nothing."""
    if prebuilt is not None:
        prebuilt = Path(prebuilt)
        if prebuilt.is_file() and os.access(prebuilt, os.X_OK):
            return prebuilt, None
        return None, f"KOOPLINE_GRPC_FRONT_EXE={prebuilt} is not an executable file"
    try:
        directory = build_programs({FRONT: FRONT_SOURCE}, _front_root(tools_dir),
                                   libs=("-lgrpc++_reflection",), build=False)
    except NativeBuildError as e:
        return None, str(e)
    if directory is None:
        return None, "not built for these sources (koopline grpc-front build, make grpc-front)"
    return directory / FRONT, None


# --------------------------------------------------------------------------------------
# the bridge
# --------------------------------------------------------------------------------------

def _frame(kind: int, payload: bytes) -> bytes:
    return _U32.pack(1 + len(payload)) + bytes((kind,)) + payload


def _error_frame(call_id: int, code: grpc.StatusCode, message: str,
                 trailing: tuple[tuple[str, str], ...]) -> bytes:
    msg = message.encode()
    parts = [struct.pack("<QBI", call_id, code.value[0], len(msg)), msg, _U16.pack(len(trailing))]
    for k, v in trailing:
        kb, vb = k.encode(), v.encode()
        parts += [_U16.pack(len(kb)), kb, _U32.pack(len(vb)), vb]
    return _frame(_ERROR, b"".join(parts))


class _Call:
    __slots__ = ("id", "arrival", "md", "k", "req", "remaining", "token")

    def __init__(self, call_id: int, arrival: float, md: dict) -> None:
        self.id, self.arrival, self.md = call_id, arrival, md
        self.k = self.req = self.remaining = None


class _BackendProtocol(asyncio.Protocol):
    """One front's connection: frames in, answers out."""

    def __init__(self, owner: NativeGrpcServer) -> None:
        self.owner = owner
        self.buf = bytearray()
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport) -> None:
        self.transport = transport
        self.owner._connected(self)

    def data_received(self, data: bytes) -> None:
        buf = self.buf
        buf += data
        while len(buf) >= 4:
            (n,) = _U32.unpack_from(buf)
            if len(buf) < 4 + n:
                break
            frame = bytes(buf[4:4 + n])
            del buf[:4 + n]
            self.owner._frame(frame)

    def connection_lost(self, exc) -> None:
        self.owner._lost(self)

    def send(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(data)


class NativeGrpcServer:
    """The gRPC server of one process through the compiled front: a child process serving
    the port, and this process's side of its socket on an asyncio loop of its own thread.
    Same interface as :class:`~.server.GrpcServer`: :meth:`start` binds (OSError when it
    cannot) and returns the port; :meth:`stop` lets in-flight calls finish within a grace
    period.  A front that dies is logged at ERROR and started again."""

    def __init__(self, runtime: ServiceRuntime, exe: Path) -> None:
        self.rt = runtime
        self.exe = exe
        self.calls = PostCalls(runtime)
        self.port: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._dir = Path(tempfile.mkdtemp(prefix="koopline-grpc-"))
        self._path = self._dir / "front.sock"
        self._proc: subprocess.Popen | None = None
        self._conn: _BackendProtocol | None = None
        self._bound: asyncio.Future | None = None
        self._queue: deque[_Call] = deque()  # admitted, each with a turn requested
        # per, own, when, others (see _send_pace)
        self._pace_sent: tuple[float, float, float, int] = (0.0, 0.0, 0.0, 0)
        self._stopping = False
        self._workers = (futures.ThreadPoolExecutor(runtime.settings.grpc_workers,
                                                    thread_name_prefix="koopline-grpc")
                         if runtime.offload else None)

    # --- lifecycle (any thread) ----------------------------------------------------------
    def start(self) -> int:
        started = threading.Event()
        error: list[BaseException] = []

        def run() -> None:
            loop = uvloop.new_event_loop()  # as uvicorn's: cheaper per callback and read
            asyncio.set_event_loop(loop)
            self._loop = loop
            try:
                loop.run_until_complete(self._start())
            except BaseException as e:  # noqa: BLE001 - handed to start()'s caller
                error.append(e)
                started.set()
                loop.close()
                return
            started.set()
            try:
                loop.run_forever()
            finally:
                loop.close()

        self._thread = threading.Thread(target=run, name="koopline-grpc-front", daemon=True)
        self._thread.start()
        started.wait()
        if error:
            self._thread.join()
            self._cleanup()
            raise error[0]
        self.rt.on_readiness(self._on_readiness)
        assert self.port is not None
        return self.port

    def stop(self, grace: float = 5.0) -> None:
        loop, proc = self._loop, self._proc
        if loop is None or self._thread is None or loop.is_closed():
            return
        self._stopping = True
        loop.call_soon_threadsafe(self._send, _frame(_STOP, _U32.pack(int(grace * 1e3))))
        if proc is not None:
            try:
                proc.wait(grace + 5.0)
            except subprocess.TimeoutExpired:
                log.warning("the gRPC front did not stop within %.0f s: killed", grace + 5.0)
                proc.kill()
                proc.wait(5.0)
        loop.call_soon_threadsafe(loop.stop)
        self._thread.join(5.0)
        if self._workers is not None:
            self._workers.shutdown(wait=False, cancel_futures=True)
        self._cleanup()

    def _cleanup(self) -> None:
        shutil.rmtree(self._dir, ignore_errors=True)

    # --- on the loop ---------------------------------------------------------------------
    async def _start(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.create_unix_server(lambda: _BackendProtocol(self), str(self._path))
        await self._spawn()

    async def _spawn(self) -> None:
        s = self.rt.settings
        host = s.host if ":" not in s.host else f"[{s.host}]"
        port = self.port if self.port is not None else s.grpc_port  # a restart keeps its port
        self._bound = asyncio.get_running_loop().create_future()
        self._proc = proc = subprocess.Popen(
            [str(self.exe), "--listen", f"{host}:{port}", "--backend", str(self._path),
             "--max-message", str(s.max_body_bytes), "--reuse-port", "1" if s.reuse_port else "0",
             "--protocol", str(PROTOCOL)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        deadline = time.monotonic() + _BIND_TIMEOUT_S
        while not self._bound.done():
            if proc.poll() is not None:
                raise OSError(f"cannot bind the gRPC port {s.host}:{port}: {self.exe.name} exited "
                              f"with status {proc.returncode} (its message is in the log above)")
            if time.monotonic() > deadline:
                proc.kill()
                raise OSError(f"{self.exe.name} did not bind {s.host}:{port} within "
                              f"{_BIND_TIMEOUT_S:.0f} s")
            await asyncio.wait([self._bound], timeout=0.02)
        self.port = self._bound.result()
        self._send(_frame(_HEALTH, bytes((1 if self.rt.is_ready() else 0,))))
        self._pace_sent = (0.0, 0.0, 0.0, 0)
        self._send_pace()

    def _send_pace(self) -> None:
        """Tell the front the admission gate's pace where it moved (or now and then), and
        how many posts it did not admit are in flight (HTTP's: they are ahead of its next
        call too; sent with an answer whenever that count changed)."""
        gate = self.rt.admission
        per, own = gate.pace()
        others = max(gate.in_flight_beside_front, 0)
        last_per, last_own, when, last_others = self._pace_sent
        now = time.monotonic()
        if (abs(per - last_per) <= _PACE_CHANGE * last_per
                and abs(own - last_own) <= _PACE_CHANGE * last_own and now - when < _PACE_EVERY_S
                and others == last_others):
            return
        self._pace_sent = (per, own, now, others)
        def us(v: float) -> int:
            return min(int(v * 1e6), 2**32 - 1)

        self._send(_frame(_PACE, _PACE_BODY.pack(
            us(per), us(own), min(gate.max_in_flight, 2**32 - 1), us(gate.default_deadline_s),
            round(gate.headroom * 1000), min(others, 2**32 - 1))))

    def _connected(self, conn: _BackendProtocol) -> None:
        self._conn = conn

    def _lost(self, conn: _BackendProtocol) -> None:
        if conn is not self._conn:
            return
        self._conn = None
        dropped = len(self._queue)
        while self._queue:  # their answers have nowhere to go: not computed, not stored
            self._queue.popleft()
            self.rt.admission.leave(finished=False, front_judged=True)
        self.rt.turns.withdraw(self._turn, dropped)
        if self._stopping:
            return
        code = self._proc.poll() if self._proc is not None else None
        log.error("the gRPC front stopped (exit status %s): starting it again", code)
        self.rt.metrics.grpc_front_restarts.inc()
        asyncio.get_running_loop().call_later(_RESTART_DELAY_S, self._restart)

    def _restart(self) -> None:
        if self._stopping:
            return
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(5.0)

        async def again() -> None:
            try:
                await self._spawn()
            except OSError as e:
                log.error("the gRPC front did not start again: %s; retrying", e)
                asyncio.get_running_loop().call_later(_RESTART_DELAY_S, self._restart)

        asyncio.ensure_future(again())

    def _send(self, data: bytes) -> None:
        if self._conn is not None:
            self._conn.send(data)

    def _on_readiness(self, ready: bool) -> None:  # any thread
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        loop.call_soon_threadsafe(self._send, _frame(_HEALTH, bytes((1 if ready else 0,))))

    def _frame(self, frame: bytes) -> None:
        kind = frame[0]
        if kind == _CALL:
            self._on_call(frame)
        elif kind == _REFUSED:
            reason, arrival_ns, answer_ns, _ahead = _REFUSED_BODY.unpack_from(frame, 1)
            m = self.rt.metrics
            m.child(m.refused, "grpc", _REFUSAL_REASONS[min(reason, 1)]).inc()
            self.calls.observe(grpc.StatusCode.RESOURCE_EXHAUSTED, arrival_ns / 1e9,
                               answer_ns / 1e9)
        elif kind == _BOUND and self._bound is not None and not self._bound.done():
            self._bound.set_result(_U32.unpack_from(frame, 1)[0])

    def _on_call(self, frame: bytes) -> None:
        """Decode, authorise, validate and admit a call at once (a refusal is answered now);
        queue the admitted one for its turn."""
        call_id, arrival_ns, deadline_ns, n = _CALL_HEAD.unpack_from(frame, 1)
        off = 1 + _CALL_HEAD.size
        md = {}
        for _ in range(n):
            (kl,) = _U16.unpack_from(frame, off)
            key = frame[off + 2:off + 2 + kl].decode()
            off += 2 + kl
            (vl,) = _U32.unpack_from(frame, off)
            md[key] = frame[off + 4:off + 4 + vl].decode(errors="replace")
            off += 4 + vl
        call = _Call(call_id, arrival_ns / 1e9, md)
        token = request_id_var.set(new_request_id(md.get("x-request-id")))
        try:
            request = pb2.MeasurementRequest.FromString(frame[off:])
            client = None if deadline_ns == 0 else (deadline_ns - arrival_ns) / 1e9
            call.k, call.req, call.remaining = self.calls.admit(md, request, call.arrival,
                                                                client, stamped_on_arrival=True)
        except ServiceError as e:
            self._fail(call, e)
            return
        except Exception:  # noqa: BLE001 - answered, logged with its request id
            log.exception("unhandled error in PostMeasurements")
            self._answer_error(call, grpc.StatusCode.INTERNAL, INTERNAL_MESSAGE, ())
            return
        finally:
            request_id_var.reset(token)
        if self._workers is not None:  # the store does network I/O: off the loop
            ctx = contextvars.copy_context()
            ctx.run(request_id_var.set, new_request_id(md.get("x-request-id")))
            fut = asyncio.get_running_loop().run_in_executor(
                self._workers, ctx.run, functools.partial(self._compute, call))
            fut.add_done_callback(functools.partial(self._computed, call))
            return
        self._queue.append(call)
        if self.rt.turns.request(self._turn):  # free: computed once the socket is read
            asyncio.get_running_loop().call_soon(self._turn)

    def _turn(self) -> None:
        """The process's turn has come for the oldest queued post (:class:`LoopTurns`,
        shared with HTTP's posts, one a loop iteration, so the loop reads and refuses in
        between): compute it, answer, give the turn on.  A call dropped from the queue
        (the front went away) leaves its turn to the next.

        After each answer this thread gives up its CPU for a moment (``sched_yield``)
        while every post in flight in the process is one of its own: past saturation it
        would otherwise compute post after post for a whole scheduler slice while the front's
        threads that woke on its core (the one that forwards this answer, those that refuse
        the next calls) wait behind it.  Measured on a 2-core AMD EPYC host at 1940 calls/s
        (twice gRPC's saturation there), four alternating pairs of 20 s runs: refusals' p99
        3.4-4.7 ms with the yield against 4.6-7.6 ms without (the pair's own figure lower
        every time), 1.6-3.4 % of refusals over 2 ms against 1.9-5.8 %; at 700 calls/s
        (below saturation) no difference beyond the runs' spread.  Not while HTTP posts are
        in flight too: ``os.sched_yield`` lets go of the GIL, and under both protocols' load
        at once (700 + 700 posts/s) a yield after every answer accepted fewer posts in three
        of four pairs (10.3-17.8 against 12.9-21.6 thousand in 20 s; the host's drift is as
        wide)."""
        if not self._queue:
            self.rt.turns.release()
            return
        call = self._queue.popleft()
        token = request_id_var.set(new_request_id(call.md.get("x-request-id")))
        try:
            self._reply(call, self._compute_or_error(call))
        finally:
            request_id_var.reset(token)
            self.rt.turns.release()
        if self.rt.admission.in_flight_beside_front == 0:  # no HTTP post in flight
            os.sched_yield()  # nothing else waiting for this CPU: it returns at once

    def _compute(self, call: _Call):
        try:
            return self.calls.post(call.md, call.k, call.req, call.arrival, call.remaining)
        finally:
            self.rt.admission.leave(front_judged=True)

    def _compute_or_error(self, call: _Call):
        try:
            return self._compute(call)
        except ServiceError as e:
            return e
        except Exception as e:  # noqa: BLE001 - answered, logged with its request id
            log.exception("unhandled error in PostMeasurements")
            return e

    def _computed(self, call: _Call, fut: asyncio.Future) -> None:
        exc = None if fut.cancelled() else fut.exception()
        if fut.cancelled() or (exc is not None and not isinstance(exc, ServiceError)):
            log.error("unhandled error in PostMeasurements", exc_info=exc)
        self._reply(call, exc if exc is not None else
                    (fut.result() if not fut.cancelled() else RuntimeError("cancelled")))

    def _reply(self, call: _Call, out) -> None:
        if isinstance(out, ServiceError):
            self._fail(call, out)
        elif isinstance(out, BaseException):
            self._answer_error(call, grpc.StatusCode.INTERNAL, INTERNAL_MESSAGE, ())
        else:
            body = response_to_proto(out.response).SerializeToString()
            self._send(_frame(_OK, struct.pack("<QB", call.id, 1 if out.replayed else 0) + body))
            self.calls.observe(grpc.StatusCode.OK, call.arrival)
            self._send_pace()

    def _fail(self, call: _Call, e: ServiceError) -> None:
        code, trailing = self.calls.error_status(e)
        self._answer_error(call, code, e.body.message, trailing)

    def _answer_error(self, call: _Call, code: grpc.StatusCode, message: str,
                      trailing: tuple[tuple[str, str], ...]) -> None:
        self._send(_error_frame(call.id, code, message, trailing))
        self.calls.observe(code, call.arrival)
        self._send_pace()
