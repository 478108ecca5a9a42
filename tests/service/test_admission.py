"""Admission control in process: the refusal for the work ahead, and loop turns."""

from __future__ import annotations

import asyncio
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


def test_the_headroom_keeps_a_share_of_the_deadline_free_on_arrival():
    """Headroom 0.2 of a 1 s deadline: the work ahead must fit 0.8 s.  At 0.18 s a post,
    2 ahead + itself + its unread turn (0.72 s) fits; 3 ahead (0.9 s) would fit the
    deadline but not the headroom; a front's stamp (no unread turn: 0.72 s) lets it in.
    (Seconds, so that another thread holding the interpreter cannot eat the margin.)"""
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


def test_a_call_the_front_admitted_is_refused_here_only_past_half_the_headroom():
    """Headroom 0.6 of a 1 s deadline at 95 ms a post: on arrival here the work ahead must
    fit 0.4 s, so 3 ahead + itself + its unread turn (0.475 s) is refused.  A call the front
    already admitted by that rule keeps only half the headroom here (0.7 s): up to 6 ahead +
    itself (0.665 s) is admitted, 7 ahead (0.76 s) refused, and so is a call whose wait in
    the socket ate the margin (0.15 s waited + 6 ahead + itself: 0.815 s)."""
    gate = _gate(0.095, headroom=0.6)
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
