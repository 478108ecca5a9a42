"""Admission control in process: the refusal for the work ahead, and loop turns."""

from __future__ import annotations

import asyncio
import time

import pytest
from koopline.service.admission import AdmissionGate, LoopTurns, Refused
from koopline.service.metrics import ServiceMetrics


def _gate(service_s: float, max_in_flight: int = 32) -> AdmissionGate:
    gate = AdmissionGate(max_in_flight, 0.010, ServiceMetrics(process=False))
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
    gate = _gate(0.0001)
    gate.enter("http", time.perf_counter(), None)
    gate.enter("http", time.perf_counter(), None)
    gate.leave()  # one still in flight: starts the clock
    time.sleep(0.02)
    gate.leave()  # 20 ms later, a backlog still there when the first ended: sampled
    assert gate.interval_s == pytest.approx(0.05 * 0.02, rel=0.5)
    before = gate.interval_s
    gate.enter("http", time.perf_counter(), None)
    time.sleep(0.02)
    gate.leave()  # alone: an idle gap is not the pace
    assert gate.interval_s == before
