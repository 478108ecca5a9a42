"""Admission control in process: the refusal for the work ahead, and loop turns."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
from koopline.service.admission import AdmissionGate, LoopTurns, Refused, _user_cpu
from koopline.service.metrics import ServiceMetrics


def _gate(service_s: float, max_in_flight: int = 32, headroom: float = 0.0) -> AdmissionGate:
    gate = AdmissionGate(max_in_flight, 0.010, ServiceMetrics(process=False), headroom=headroom)
    gate.service_s = service_s
    return gate


def test_a_post_is_refused_on_arrival_when_the_work_ahead_would_miss_its_deadline():
    gate = _gate(0.0026)
    now = time.perf_counter()
    for _ in range(2):  # the second: 1 ahead, itself, the turn it sat unread: 7.8 ms
        gate.enter("http", now, None)
    with pytest.raises(Refused) as e:  # 2 ahead: 10.4 ms
        gate.enter("http", now, None)
    assert e.value.code == "overloaded" and e.value.reason == "queue"
    assert "2 posts ahead" in e.value.body.message
    assert gate.in_flight == 2  # the refused one is not counted
    gate.enter("http", now, 0.050)  # a longer deadline of its own: admitted
    assert gate.in_flight == 3
    gate.enter("grpc")  # no arrival given: only the in-flight bound applies
    assert gate.in_flight == 4


def test_the_headroom_lets_the_posts_ahead_run_slower_than_their_mean():
    """Headroom 0.2: the posts ahead (and the turn a post sat unread) count 1 / 0.8 times.
    At 0.18 s a post and a 1 s deadline, 2 ahead + the unread turn (3 x 0.225 s) + itself
    (0.855 s) fits; 3 ahead (1.08 s) would fit at the mean pace (0.9 s) but not with the
    headroom; a front's stamp (no unread turn, half the headroom: 3 x 0.2 + 0.18 = 0.78 s)
    lets it in.  (Seconds, so that another thread holding the interpreter cannot eat the
    margin.)"""
    gate = _gate(0.18, headroom=0.2)
    now = time.perf_counter()
    for _ in range(3):
        gate.enter("http", now, 1.0)
    with pytest.raises(Refused, match="3 posts ahead"):
        gate.enter("http", now, 1.0)
    gate.enter("grpc", now, 1.0, front_judged=True)
    assert gate.in_flight == 4
    with pytest.raises(ValueError, match="headroom"):
        AdmissionGate(32, 0.010, ServiceMetrics(process=False), headroom=1.0)


def test_the_headroom_is_a_share_of_the_queue_not_of_the_deadline():
    """Where a post is slow against its deadline (0.15 s of 1 s), headroom 0.6 still admits
    the post behind one: itself + that one and its unread turn at 2.5 times the pace
    (0.15 + 2 x 0.375 = 0.9 s), where keeping 0.6 of the deadline free would have left
    0.4 s for 0.45 s of work; the post behind two (1.275 s) is refused."""
    gate = _gate(0.15, headroom=0.6)
    now = time.perf_counter()
    gate.enter("http", now, 1.0)
    gate.enter("http", now, 1.0)
    with pytest.raises(Refused, match="2 posts ahead"):
        gate.enter("http", now, 1.0)
    assert gate.in_flight == 2


def test_a_call_the_front_admitted_is_refused_here_only_past_half_the_headroom():
    """Headroom 0.6 at 0.1 s a post and a 1 s deadline: on arrival here the posts ahead and
    the unread turn count 2.5 times, so 3 ahead (0.1 + 4 x 0.25 = 1.1 s) is refused.  A
    call the front already admitted by that rule keeps only half the headroom here (the
    posts ahead count 1 / 0.7 times): up to 6 ahead is admitted (0.96 s), 7 refused
    (1.1 s), and so is a call whose wait in the socket ate the margin (0.15 s waited + 6
    ahead: 1.11 s)."""
    gate = _gate(0.1, headroom=0.6)
    now = time.perf_counter()
    for _ in range(3):
        gate.enter("grpc", now, 1.0, front_judged=True)
    with pytest.raises(Refused, match="3 posts ahead"):
        gate.enter("http", now, 1.0)
    for _ in range(3):  # 3, 4 and 5 ahead
        gate.enter("grpc", now, 1.0, front_judged=True)
    with pytest.raises(Refused, match="6 posts ahead"):
        gate.enter("grpc", time.perf_counter() - 0.15, 1.0, front_judged=True)
    gate.enter("grpc", now, 1.0, front_judged=True)  # 6 ahead
    with pytest.raises(Refused, match="7 posts ahead"):
        gate.enter("grpc", now, 1.0, front_judged=True)
    assert gate.in_flight == 7


def test_overlapping_posts_are_judged_at_the_process_cpu_pace_not_their_duration():
    """Worker threads (offload): posts of 4 ms each (mostly network waits) at a CPU pace of
    1 ms: with 3 ahead 3 x 1 + 4 = 7 ms fits 10 ms, where the serial rule (5 x 4 ms) would
    refuse; at a CPU pace of 2.5 ms a post with 4 ahead (4 x 2.5 + 4 ms) is refused."""
    gate = AdmissionGate(32, 0.010, ServiceMetrics(process=False), concurrent=True,
                         headroom=0.0)
    gate.service_s, gate.cpu_per_post_s = 0.004, 0.001
    now = time.perf_counter()
    for _ in range(4):
        gate.enter("http", now, None)
    assert gate.in_flight == 4
    gate.cpu_per_post_s = 0.0025
    with pytest.raises(Refused, match="4 posts ahead"):
        gate.enter("http", now, None)
    serial = _gate(0.004)  # 1 ahead: 3 x 4 = 12 ms > 10: the serial rule refuses the second
    serial.enter("http", now, None)
    with pytest.raises(Refused):
        serial.enter("http", now, None)


def test_the_process_cpu_pace_is_measured_over_windows_of_finished_posts():
    """Each window of >= 0.25 s and >= 5 finished posts closes with the process CPU time per
    post; a busy loop of known CPU per post gives that figure."""
    gate = AdmissionGate(32, 0.010, ServiceMetrics(process=False), concurrent=True)
    assert gate.cpu_per_post_s == 0.0
    t_end = time.perf_counter() + 0.6
    while time.perf_counter() < t_end:
        gate.enter("http")
        t = _user_cpu()
        while _user_cpu() - t < 0.002:  # 2 ms of user CPU per post
            pass
        gate.leave()
    assert 0.0018 <= gate.cpu_per_post_s <= 0.004, gate.cpu_per_post_s
    serial = _gate(0.001)
    serial.enter("http")
    serial.leave()
    assert serial.cpu_per_post_s == 0.0  # measured only where posts overlap


def test_the_first_post_in_flight_is_never_refused_for_the_work_ahead():
    gate = _gate(1.0)  # a slow spell inflated the running mean
    gate.enter("http", time.perf_counter(), None)
    assert gate.in_flight == 1


def test_posts_on_one_loop_take_turns_one_per_iteration():
    """Between two posts the loop runs a full iteration: a callback scheduled by the first
    post runs before the second post starts (that is where the loop reads its sockets)."""
    events: list[str] = []

    async def main() -> None:
        turns = LoopTurns()
        loop = asyncio.get_running_loop()

        async def post(name: str) -> None:
            await turns.acquire()
            try:
                events.append(f"{name} runs")
                loop.call_soon(events.append, f"tick after {name}")
            finally:
                turns.release()

        await asyncio.gather(post("a"), post("b"), post("c"))
        assert turns.waiting == 0
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        await turns.acquire()  # free again: at once
        turns.release()

    asyncio.run(main())
    assert events[:6] == ["a runs", "tick after a", "b runs", "tick after b", "c runs",
                          "tick after c"], events


def test_a_cancelled_waiter_gives_its_turn_on():
    async def main() -> list[str]:
        turns, order = LoopTurns(), []
        await turns.acquire()

        async def post(name: str) -> None:
            await turns.acquire()
            order.append(name)
            turns.release()

        a, b = asyncio.ensure_future(post("a")), asyncio.ensure_future(post("b"))
        await asyncio.sleep(0)
        a.cancel()
        turns.release()
        await asyncio.gather(a, b, return_exceptions=True)
        return order

    assert asyncio.run(main()) == ["b"]


def test_the_pace_of_the_line_counts_where_posts_cost_more_than_their_computation():
    """Posts computed in 0.1 ms but ending 3 ms apart while others wait (parsing, answers,
    refusals in between): the wait ahead is judged by the 3 ms."""
    gate = _gate(0.0001)
    gate.interval_s = 0.003
    for _ in range(2):
        gate.enter("http", time.perf_counter(), None)
    with pytest.raises(Refused) as e:  # 2 ahead at 3 ms each (+ itself, + a turn): ≈ 12 ms
        gate.enter("http", time.perf_counter(), None)
    assert e.value.reason == "queue" and "about 3.0 ms each" in e.value.body.message


def test_the_pace_is_sampled_only_while_posts_wait():
    gate = _gate(0.015)
    gate.enter("http", time.perf_counter(), 10.0)
    gate.enter("http", time.perf_counter(), 10.0)
    gate.leave()  # one still in flight: starts the clock
    time.sleep(0.02)
    gate.leave()  # 20 ms later, a backlog still there when the first ended: sampled
    assert gate.interval_s == pytest.approx(0.05 * 0.02, rel=0.5)
    before = gate.interval_s
    gate.enter("http", time.perf_counter(), 10.0)
    time.sleep(0.02)
    gate.leave()  # alone: an idle gap is not the pace
    assert gate.interval_s == before


def test_a_stall_counts_as_at_most_twice_the_running_mean():
    """A 100 ms stall between two ends, with posts of 10 ms: the pace takes a sample of 20 ms,
    not 100 (a stall must not make the gate refuse at moderate load long after it)."""
    gate = _gate(0.010)
    gate.enter("http", time.perf_counter(), 10.0)
    gate.enter("http", time.perf_counter(), 10.0)
    gate.leave()
    time.sleep(0.1)
    gate.leave()
    assert gate.interval_s == pytest.approx(0.05 * 0.020, rel=1e-6)
    gate.run("http", time.perf_counter(), 1.0, lambda: time.sleep(0.1))  # a stalled post
    assert gate.service_s == pytest.approx(0.010 + 0.05 * (0.020 - 0.010), rel=1e-6)


def test_posts_of_two_event_loops_take_turns_in_the_order_they_asked():
    """HTTP's loop and the gRPC bridge's share one order: with the turn held on loop A, a
    post of loop B (a thread of its own) asks first, then one of A; A's release hands the
    turn to B's post, on B's thread, and B's release to A's."""
    turns, events = LoopTurns(), []
    b_loop = asyncio.new_event_loop()
    b_thread = threading.Thread(target=b_loop.run_forever, daemon=True)
    b_thread.start()

    def b_post() -> None:  # callback style, as the gRPC bridge
        def run() -> None:
            events.append(("b runs", threading.current_thread() is b_thread))
            turns.release()

        if turns.request(run):
            b_loop.call_soon(run)

    async def main() -> None:
        await turns.acquire()
        b_loop.call_soon_threadsafe(b_post)
        while turns.waiting == 0:  # b's request is in
            await asyncio.sleep(0.001)
        second = asyncio.ensure_future(turns.acquire())
        await asyncio.sleep(0.01)
        assert not second.done() and turns.waiting == 2
        events.append(("a releases", True))
        turns.release()
        await asyncio.wait_for(second, 5)
        events.append(("a's second runs", True))
        turns.release()

    try:
        asyncio.run(main())
    finally:
        b_loop.call_soon_threadsafe(b_loop.stop)
        b_thread.join(5)
        b_loop.close()
    assert events == [("a releases", True), ("b runs", True), ("a's second runs", True)], events
    assert turns.waiting == 0


def test_requests_of_dropped_posts_are_taken_back():
    async def main() -> None:
        turns, ran = LoopTurns(), []

        def grant() -> None:
            ran.append("dropped one ran")
            turns.release()

        await turns.acquire()
        assert not turns.request(grant) and not turns.request(grant)
        turns.withdraw(grant, 1)
        assert turns.waiting == 1
        turns.release()
        for _ in range(3):
            await asyncio.sleep(0)
        assert ran == ["dropped one ran"] and turns.waiting == 0
        await asyncio.wait_for(turns.acquire(), 1)  # free again
        turns.release()

    asyncio.run(main())


def test_the_posts_a_front_did_not_admit_are_counted_apart():
    """The gRPC front counts its own calls ahead; the gate tells it how many others (HTTP's)
    are in flight, through every path in and out, a refusal on entry included."""
    gate = _gate(0.001, headroom=0.0)
    now = time.perf_counter()
    gate.enter("grpc", now, 1.0, front_judged=True)
    gate.enter("grpc", now, 1.0, front_judged=True)
    gate.enter("http", now, 1.0)
    assert gate.in_flight == 3 and gate.in_flight_beside_front == 1
    with pytest.raises(Refused):  # 3 ahead of a 2 ms deadline: refused, counted out again
        gate.enter("grpc", now, 0.002, front_judged=True)
    assert gate.in_flight == 3 and gate.in_flight_beside_front == 1
    gate.leave(front_judged=True)
    assert gate.in_flight_beside_front == 1
    gate.leave()
    assert gate.in_flight == 1 and gate.in_flight_beside_front == 0
