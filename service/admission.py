"""Admission control: refuse a stage post at once instead of queueing it.

A line gains nothing from an answer that arrives after its product moved on, so past
saturation the service refuses fast.  Every post carries a deadline (the client's: gRPC
deadline, HTTP ``X-Deadline-Ms`` / ``Request-Timeout``; else ``KOOPLINE_DEFAULT_DEADLINE_MS``,
by default the latency budget), counted from its arrival.  :class:`AdmissionGate` admits a
post only while fewer than ``max_in_flight`` are in flight in the process (both protocols) and
only if it can still start in time: the time it already waited plus the recent service time
of a post must fit in its deadline.  A refused post is answered 503 + ``Retry-After`` (HTTP) /
``RESOURCE_EXHAUSTED`` (gRPC), counted in ``koopline_refused_total{protocol,reason}``, and
stores nothing (it never reaches the engine).

Two things make the waits visible in time, so that a refusal comes at once and an admitted
post still finishes within its deadline:

- **Work ahead.**  A post is refused on arrival when the posts already in flight ahead of it
  (both protocols: they share one interpreter) would keep it from finishing in time, at the
  recent pace of the line (the larger of a post's computation time and the time between two
  posts' ends while others waited), counting one more turn for the time it sat unread in
  its socket while the loop computed a post (:meth:`AdmissionGate.enter`): it does not wait
  in line first.
- **One post per loop turn** (:class:`LoopTurns`).  A post computed inline runs on its event
  loop without yielding, and the loop reads its sockets only between callbacks: posts that
  arrive while a batch is computed sit in the kernel's socket buffers, unstamped, until the
  whole batch is done (measured at twice the saturation rate: accepted HTTP p99 21 ms against
  a 10 ms deadline, refusals p99 120-420 ms).  Inline posts of one loop therefore take turns,
  one per loop iteration, so the loop reads (stamps, and refuses where it must) between any
  two posts.

Where posts run on worker threads instead (the state store does network I/O, ``offload``),
the posts ahead overlap: each spends part of its time waiting on the network with the GIL
released, so neither its duration nor the time between two ends says how fast the line
moves.  The pace there is the process's user CPU time per finished post (one interpreter:
the GIL serialises the computing part; the kernel's share of the network I/O is not), over
windows of a quarter second, and a post is refused when the posts ahead at that pace plus
its own duration would not fit its deadline.
"""

from __future__ import annotations

import asyncio
import resource
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import TypeVar

from koopline.service.errors import ServiceError
from koopline.service.metrics import ServiceMetrics

__all__ = ["AdmissionGate", "LoopTurns", "Refused", "parse_deadline_header"]

T = TypeVar("T")

#: seconds a refused client is told to wait (HTTP Retry-After is whole seconds)
RETRY_AFTER_S = 1
#: weight of the latest post in the running mean of the service time
_EWMA = 0.05
#: a sample of a post's duration or of the time between two ends counts at most this many
#: times the running mean: a stall of the loop (a collection, a descheduled vCPU) is over
#: when it is over, and it must not make the gate refuse at moderate load for the next
#: hundred posts (measured: with the raw samples 1.5-2 % refused at 560 req/s after stalls)
_STALL = 2.0
#: offload: the process CPU per finished post is measured over windows this long (s) and of
#: at least this many posts, and each window weighs this much in the running mean
_CPU_WINDOW_S = 0.25
_CPU_WINDOW_POSTS = 5
_CPU_EWMA = 0.3


def _user_cpu() -> float:
    """The process's user CPU time (s), all threads."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_utime


class Refused(ServiceError):
    """A post refused by admission control (503 ``overloaded`` / ``deadline_exceeded``)."""

    def __init__(self, code: str, message: str, reason: str) -> None:
        super().__init__(503, code, message)
        self.reason = reason
        self.retry_after_s = RETRY_AFTER_S


def parse_deadline_header(x_deadline_ms: str | None, request_timeout: str | None) -> float | None:
    """The client's deadline in seconds from `X-Deadline-Ms` (milliseconds) or
    `Request-Timeout` (seconds), the smaller of both; None when neither is sent.

    Raises ServiceError 422 ``invalid_deadline`` for anything but a positive finite number."""
    out = None
    for name, raw, scale in (("X-Deadline-Ms", x_deadline_ms, 1e-3),
                             ("Request-Timeout", request_timeout, 1.0)):
        if raw is None:
            continue
        try:
            v = float(raw)
        except ValueError:
            v = float("nan")
        if not (v > 0 and v < 1e9):
            raise ServiceError(422, "invalid_deadline",
                               f"{name} must be a positive number ({'ms' if scale < 1 else 's'})",
                               field=name)
        out = v * scale if out is None else min(out, v * scale)
    return out


class AdmissionGate:
    """The process's bound on posts in flight, and the start-in-time check (thread-safe)."""

    def __init__(self, max_in_flight: int, default_deadline_s: float,
                 metrics: ServiceMetrics, *, concurrent: bool = False,
                 headroom: float = 0.6) -> None:
        """`concurrent`: posts run on worker threads and overlap (see the module docstring).
        `headroom`: the share of the time the posts ahead may take that admission on
        arrival keeps free for them to run slow: they must fit in ``(1 - headroom)`` of what
        the deadline leaves after the post's wait and its own time.  The posts ahead are
        judged at their mean pace, and they vary (a stage-1 solve takes longer than a
        stage-3 one, a collection or a descheduled vCPU stalls the loop, a host's slow spell
        slows all of them at once): a post admitted to finish just within its deadline at
        the mean pace would often be refused late (when its turn comes), or answered late.
        0.6 admits a queue that may run 2.5 times slower than its mean.  The share is of
        the queue's time, not of the deadline: where a post is slow (a slow host, a large
        model) a share of the deadline would refuse even the post behind a single one."""
        if not 0.0 <= headroom < 1.0:
            raise ValueError(f"headroom must be in [0, 1), got {headroom}")
        self.headroom = float(headroom)
        self.max_in_flight = int(max_in_flight)
        self.concurrent = bool(concurrent)
        self.default_deadline_s = float(default_deadline_s)
        self.metrics = metrics
        self._lock = threading.Lock()
        self._in_flight = 0
        self._front_in_flight = 0  # of those, entered front_judged
        self.service_s = 0.0  # running mean of an admitted post's duration
        # running mean of the time between two posts' ends while others wait: what a post
        # in line really costs (its parsing, answer and the refusals in between included)
        self.interval_s = 0.0
        self._last_leave: float | None = None
        # concurrent: running mean of the process CPU time per finished post, and the
        # start of the window it is being measured over (wall, process CPU, posts finished)
        self.cpu_per_post_s = 0.0
        self._finished = 0
        self._window = (time.perf_counter(), _user_cpu(), 0)

    @property
    def in_flight(self) -> int:
        return self._in_flight

    @property
    def in_flight_beside_front(self) -> int:
        """Posts in flight that the front did not admit (HTTP's, while gRPC goes through
        the compiled front): the front counts its own calls ahead, not these, and they are
        ahead of its next call just the same (one order for both: :class:`LoopTurns`)."""
        return self._in_flight - self._front_in_flight

    def _refuse(self, protocol: str, reason: str, code: str, message: str) -> Refused:
        self.metrics.child(self.metrics.refused, protocol, reason).inc()
        return Refused(code, message, reason)

    def enter(self, protocol: str, arrival: float | None = None,
              deadline_s: float | None = None, *, front_judged: bool = False) -> None:
        """Count one more post in flight, or raise :class:`Refused`: when the bound is hit,
        or (given its `arrival`, ``time.perf_counter()``) when the posts in flight ahead of
        it would keep it from starting and finishing within `deadline_s` (None: the
        default): the time it waited, plus its own time, plus the posts ahead at the recent
        pace each, the posts ahead counted ``1 / (1 - headroom)`` times over (see
        ``__init__``).

        `front_judged`: a front (the compiled gRPC front) stamped the arrival as the call came
        in and admitted it by this same rule, at this gate's pace, before handing it over.
        Then no unread turn is counted (the wait in the socket is in the time waited), and
        only half the headroom is kept for the posts ahead: the front and this gate judge
        from views a socket apart (the front counts the calls it handed over at their
        arrival; this gate those in flight here once it reads the call, and the time it
        waited), so a call near the threshold admitted by one would otherwise often be
        refused by the other, after its wait in the socket instead of at once (measured at
        twice gRPC's saturation: 7-9 % of refusals, p99 3.2-3.9 ms against the front's
        0.6-1.1 ms).  Half the headroom still refuses here, at once, the call whose wait in
        the socket ate into its margin."""
        with self._lock:
            ahead = self._in_flight
            if ahead >= self.max_in_flight:
                full = True
            else:
                full = False
                self._in_flight += 1
                self._front_in_flight += front_judged
                n = self._in_flight
        if full:
            raise self._refuse(protocol, "in_flight", "overloaded",
                               f"refused at once: {self.max_in_flight} posts are in flight "
                               "(KOOPLINE_MAX_IN_FLIGHT); retry later")
        self.metrics.in_flight.set(n)
        if arrival is None or ahead == 0:
            return
        deadline = self.default_deadline_s if deadline_s is None else deadline_s
        waited = time.perf_counter() - arrival
        each, own = self.pace()
        turns = ahead + (1 if not front_judged and not self.concurrent else 0)
        headroom = self.headroom / 2 if front_judged else self.headroom
        if waited + own + turns * each / (1.0 - headroom) > deadline:
            self.leave(finished=False, front_judged=front_judged)
            raise self._refuse(
                protocol, "queue", "overloaded",
                f"refused at once: {ahead} posts ahead would keep this one from finishing "
                f"within its {deadline * 1e3:.1f} ms deadline (about {each * 1e3:.1f} ms "
                "each); retry later")

    def pace(self) -> tuple[float, float]:
        """(what each post in flight ahead costs a newcomer, what it costs itself), in s.
        Inline: the recent pace of the line, for each post ahead and for itself (a post
        whose arrival was stamped late adds one more: the turn in which it sat unread in its
        socket while the loop computed a post, see :meth:`enter`).  Concurrent: the line's
        CPU pace for the posts ahead (they overlap) and a post's duration for itself."""
        if self.concurrent:
            return self.cpu_per_post_s or self.service_s, self.service_s
        each = max(self.service_s, self.interval_s)
        return each, each

    def _capped(self, sample: float) -> float:
        """A duration sample as the running means take it: at most _STALL times the mean
        post (a stall is not the line's pace)."""
        return min(sample, _STALL * self.service_s) if self.service_s > 0 else sample

    def leave(self, *, finished: bool = True, front_judged: bool = False) -> None:
        """One post fewer in flight; `finished`: it was computed (its end paces the line);
        `front_judged`: as it was entered (:meth:`enter`)."""
        now = time.perf_counter()
        with self._lock:
            self._in_flight -= 1
            self._front_in_flight -= front_judged
            n = self._in_flight
            if finished:
                if self._last_leave is not None:  # it waited behind the last: the pace
                    gap = self._capped(now - self._last_leave)
                    self.interval_s += _EWMA * (gap - self.interval_s)
                self._last_leave = now if n > 0 else None
                self._finished += 1
                if self.concurrent:
                    self._measure_pace(now)
        self.metrics.in_flight.set(n)

    def _measure_pace(self, now: float) -> None:
        """Close the CPU-per-post window when it is long enough (under the lock)."""
        wall0, cpu0, done0 = self._window
        posts = self._finished - done0
        if now - wall0 < _CPU_WINDOW_S or posts < _CPU_WINDOW_POSTS:
            return
        cpu = _user_cpu()
        per = (cpu - cpu0) / posts
        self.cpu_per_post_s = (per if self.cpu_per_post_s == 0.0
                               else self.cpu_per_post_s + _CPU_EWMA * (per - self.cpu_per_post_s))
        self._window = (now, cpu, self._finished)

    def check_start(self, protocol: str, arrival: float, deadline_s: float | None, *,
                    observe: bool = True) -> float:
        """Raise :class:`Refused` if a post that arrived at `arrival` (``time.perf_counter()``)
        cannot start now and finish within `deadline_s` of it (None: the default); else
        return now.  `observe`: record the wait (once per post)."""
        deadline = self.default_deadline_s if deadline_s is None else deadline_s
        now = time.perf_counter()
        waited = now - arrival
        if observe:
            self.metrics.child(self.metrics.queue_wait, protocol).observe(waited)
        # never let a slow spell lock the gate: a post may always use half its deadline
        need = min(self.service_s, deadline / 2)
        if waited + need > deadline:
            raise self._refuse(
                protocol, "deadline", "deadline_exceeded",
                f"refused at once: the post waited {waited * 1e3:.1f} ms of its "
                f"{deadline * 1e3:.1f} ms deadline and a post takes about {need * 1e3:.1f} ms; "
                "retry later")
        return now

    def run(self, protocol: str, arrival: float, deadline_s: float | None,
            fn: Callable[[], T]) -> T:
        """Run `fn` (the post) if it can start in time, on the calling thread; raise
        :class:`Refused` otherwise.  `arrival`: ``time.perf_counter()`` at the post's arrival;
        `deadline_s`: the client's deadline from then (None: the default)."""
        now = self.check_start(protocol, arrival, deadline_s)
        try:
            return fn()
        finally:
            dt = self._capped(time.perf_counter() - now)
            self.service_s += _EWMA * (dt - self.service_s)


class LoopTurns:
    """Posts computed inline take turns, at most one at a time in the process, first come
    first served across its event loops (uvicorn's for HTTP, the gRPC bridge's: they share
    one interpreter, and without one order between them the interpreter lock, not the
    arrival, decided who went next: with both protocols offered 2000 posts/s, HTTP's
    accepted p50 was 0.8-0.9 ms and gRPC's 6.6-6.7 ms, and gRPC's posts waited past what the
    gate foresaw).  A finished post hands the turn on in a later iteration of the next
    post's loop, so every loop reads its sockets (stamps arrivals, refuses what must be
    refused) before its next post is computed.  Thread-safe; coroutines use
    :meth:`acquire`, callback code :meth:`request`; both give the turn back with
    :meth:`release`."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        # the waiters, in order: (their loop, the callable that hands them the turn there)
        self._waiting: deque[tuple[asyncio.AbstractEventLoop, Callable[[], None]]] = deque()
        self._held = False

    @property
    def waiting(self) -> int:
        return len(self._waiting)

    def request(self, grant: Callable[[], None]) -> bool:
        """The turn for a post of the running loop: True when it is free (the caller holds
        it now); else False, and `grant` is called on this loop when the turn comes (the
        caller then holds it)."""
        entry = (asyncio.get_running_loop(), grant)
        with self._lock:
            if not self._held:
                self._held = True
                return True
            self._waiting.append(entry)
            return False

    def withdraw(self, grant: Callable[[], None], n: int) -> None:
        """Take back up to `n` requests made with `grant` that are still waiting (posts
        dropped before their turn)."""
        with self._lock:
            kept: deque = deque()
            for e in self._waiting:
                if n > 0 and e[1] == grant:
                    n -= 1
                else:
                    kept.append(e)
            self._waiting = kept

    async def acquire(self) -> None:
        """Wait for the turn (at once when nobody holds it)."""
        fut = asyncio.get_running_loop().create_future()

        def grant() -> None:
            if fut.cancelled():  # its waiter was cancelled as the turn came: hand it on
                self.release()
            else:
                fut.set_result(None)

        if self.request(grant):
            return
        try:
            await fut
        except asyncio.CancelledError:
            if fut.done() and not fut.cancelled():  # handed the turn as it was cancelled
                self.release()
            else:
                self.withdraw(grant, 1)
            raise

    def release(self) -> None:
        """Give the turn up: it stays held until this loop's next iteration, then goes to
        the next waiter (in a later iteration of its own loop)."""
        try:
            asyncio.get_running_loop().call_soon(self._hand_on)
        except RuntimeError:  # not on a loop
            self._hand_on()

    def _hand_on(self) -> None:
        with self._lock:
            if not self._waiting:
                self._held = False
                return
            loop, grant = self._waiting.popleft()
        try:
            here = asyncio.get_running_loop() is loop
        except RuntimeError:
            here = False
        if here:
            grant()
            return
        try:
            loop.call_soon_threadsafe(grant)
        except RuntimeError:  # its loop is closed: nobody waits there any more
            self._hand_on()
