"""Product state stores: compare-and-set, TTL, idempotency records, line settings; the
Redis store against the real server at 127.0.0.1:6379."""

from __future__ import annotations

import math
import threading
import time
import uuid

import pytest
from koopline.service.contracts import SolverReport, StageRecord
from koopline.service.state import (
    Commit,
    IdempotencyRecord,
    MemoryStateStore,
    ProductState,
    RedisStateStore,
    StateStoreError,
    make_store,
)

REDIS = "redis://127.0.0.1:6379/0"


def _state(pid: str, stage: int) -> ProductState:
    rec = StageRecord(stage=stage, timestamp="2026-01-01T00:00:00Z", model_version="v1",
                      measurements={"a": 1.0}, solver=SolverReport(status="none", iterations=0,
                                                                   solve_ms=0.0))
    return ProductState(line_id="L", product_id=pid, model_version="v1", last_stage=stage,
                        latent=[0.5, -1.0], stages=[rec])


@pytest.fixture(params=["memory", "redis"])
def make(request):
    stores = []

    def factory(ttl_s: float = 60.0):
        if request.param == "memory":
            s = MemoryStateStore(ttl_s)
        else:
            s = RedisStateStore(REDIS, ttl_s, namespace=f"test-{uuid.uuid4().hex[:8]}")
            if not s.ping():
                pytest.fail("Redis at 127.0.0.1:6379 does not answer (make services)")
        stores.append(s)
        return s

    yield factory
    for s in stores:
        if isinstance(s, RedisStateStore):
            keys = s._r.keys(s._ns + "*")
            if keys:
                s._r.delete(*keys)
        s.close()


def test_states_are_immutable_and_complete_products_round_trip(make):
    s = make()
    first = _state("p", 1)
    assert s.commit(Commit(first, 0, 1, {"a": 1.0}))
    loaded, rev = s.load("L", "p")
    with pytest.raises(ValueError, match="frozen"):
        loaded.last_stage = 5  # nobody can change a stored state in place
    done = first.model_copy(update={"last_stage": 2, "stages": [*first.stages, first.stages[0]]})
    assert s.commit(Commit(done, rev, 2, {"a": 1.0}, complete=True))
    again, rev2 = s.load("L", "p")
    assert rev2 == 2 and again == done and again.to_json() == done.to_json()
    assert loaded == first  # the earlier answer of load is unchanged by the later commit


def test_memory_store_keeps_complete_products_compactly():
    s = MemoryStateStore(60.0, max_objects=1)
    s.commit(Commit(_state("open", 1), 0, 1, {}))
    s.commit(Commit(_state("done", 1), 0, 1, {}, complete=True))
    assert isinstance(s._objects["L|open"], ProductState)
    assert "L|done" not in s._objects and s._products["L|done"].endswith(_state("done", 1).to_json())
    assert s.load("L", "done")[0] == _state("done", 1)
    assert s.load("L", "open")[0] is s._objects["L|open"]


def test_memory_store_keeps_every_product_as_json_by_default():
    """No objects for the garbage collector to scan (its pauses grew with them), and a
    non-finite latent survives the round trip as such."""
    s = MemoryStateStore(60.0)
    damaged = _state("open", 1).model_copy(update={"latent": [float("nan"), float("inf"), 1.0]})
    s.commit(Commit(damaged, 0, 1, {}))
    assert not s._objects and isinstance(s._products["L|open"], str)
    got = s.load("L", "open")[0].latent
    assert math.isnan(got[0]) and got[1:] == [float("inf"), 1.0]


def test_memory_store_keeps_at_most_max_objects_as_objects():
    s = MemoryStateStore(60.0, max_objects=3)
    for i in range(6):
        s.commit(Commit(_state(f"p{i}", 1), 0, 1, {}))
    kinds = {k.split("|")[1]: k in s._objects for k in s._products}
    assert kinds == {"p0": False, "p1": False, "p2": False, "p3": True, "p4": True, "p5": True}
    assert [s.load("L", f"p{i}")[0] for i in range(6)] == [_state(f"p{i}", 1) for i in range(6)]
    assert list(s._products) == [f"L|p{i}" for i in range(6)]  # recency order unchanged
    none = make_store("memory", ttl_s=60.0, max_objects=0)
    none.commit(Commit(_state("p", 1), 0, 1, {}))
    assert not none._objects and none._products["L|p"].endswith(_state("p", 1).to_json())
    assert none.load("L", "p")[0] == _state("p", 1)


def test_an_evicted_product_frees_its_object_slot():
    s = MemoryStateStore(60.0, max_products=2, max_objects=3)
    for i in range(3):  # p0 is evicted by p2
        s.commit(Commit(_state(f"p{i}", 1), 0, 1, {}))
    assert s.load("L", "p0") == (None, 0)
    # p0's object slot went with it: the slots count live products only
    assert list(s._objects) == list(s._products) == ["L|p1", "L|p2"]
    assert all(isinstance(v, ProductState) for v in s._objects.values())


def test_commit_is_compare_and_set(make):
    s = make()
    assert s.load("L", "p") == (None, 0)
    assert s.commit(Commit(_state("p", 1), 0, 1, {"a": 1.0}))
    st, rev = s.load("L", "p")
    assert rev == 1 and st == _state("p", 1)
    # a second writer that read revision 0 loses
    assert not s.commit(Commit(_state("p", 1), 0, 1, {"a": 2.0}))
    assert s.load("L", "p")[0].latent == [0.5, -1.0]
    assert s.commit(Commit(_state("p", 2), 1, 2, {"b": 3.0}))
    assert s.load("L", "p")[1] == 2
    assert s.line_settings("L") == {1: {"a": 1.0}, 2: {"b": 3.0}}
    assert s.n_products() == 1


def test_idempotency_record_is_written_with_the_state(make):
    s = make()
    rec = IdempotencyRecord("fp", '{"answer": 1}')
    assert s.idempotent("L", "k1") is None
    # a losing commit writes no idempotency record either
    s.commit(Commit(_state("p", 1), 0, 1, {}))
    assert not s.commit(Commit(_state("p", 1), 0, 1, {}, "k1", rec))
    assert s.idempotent("L", "k1") is None
    assert s.commit(Commit(_state("q", 1), 0, 1, {}, "k1", rec))
    assert s.idempotent("L", "k1") == rec
    assert s.idempotent("other-line", "k1") is None


def test_ttl_expires_state_and_records(make):
    s = make(ttl_s=0.3)
    s.commit(Commit(_state("p", 1), 0, 1, {}, "k", IdempotencyRecord("f", "{}")))
    assert s.load("L", "p")[0] is not None
    time.sleep(0.5)
    assert s.load("L", "p") == (None, 0)
    assert s.idempotent("L", "k") is None
    assert s.n_products() == 0


def test_racing_writers_exactly_one_wins(make):
    s = make()
    wins = []
    barrier = threading.Barrier(8)

    def writer(i):
        barrier.wait()
        wins.append(s.commit(Commit(_state("race", 1), 0, 1, {"a": float(i)})))

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(wins) == [False] * 7 + [True]


def test_redis_keys_are_namespaced():
    ns = f"test-{uuid.uuid4().hex[:8]}"
    s = RedisStateStore(REDIS, 60, namespace=ns)
    try:
        s.commit(Commit(_state("p", 1), 0, 1, {}, "key", IdempotencyRecord("f", "{}")))
        keys = sorted(k.decode() for k in s._r.keys("{" + ns + "}*"))
        assert keys == [f"{{{ns}}}:epoch", f"{{{ns}}}:idem:L|key", f"{{{ns}}}:line:L",
                        f"{{{ns}}}:product:L|p", f"{{{ns}}}:products"]
        assert 0 < s._r.pttl(f"{{{ns}}}:product:L|p") <= 60_000
    finally:
        s._r.delete(*s._r.keys("{" + ns + "}*"))
        s.close()


def test_unreachable_redis_is_a_clear_error():
    with pytest.raises(StateStoreError, match="does not answer"):
        make_store("redis", ttl_s=1, redis_url="redis://127.0.0.1:1/0")
    with pytest.raises(ValueError, match="unknown state backend"):
        make_store("sqlite", ttl_s=1)


def test_memory_store_is_bounded_and_evicts_the_oldest():
    evicted = []
    s = MemoryStateStore(60, max_products=3, on_evict=lambda: evicted.append(1))
    for i in range(5):
        assert s.commit(Commit(_state(f"p{i}", 1), 0, 1, {}, f"k{i}", IdempotencyRecord("f", "{}")))
    assert s.n_products() == 3 and len(evicted) == 2
    assert s.load("L", "p0") == (None, 0) and s.load("L", "p4")[0] is not None
    assert s.idempotent("L", "k0") is None and s.idempotent("L", "k4") is not None


def test_a_full_memory_store_leaves_nothing_for_the_collector_to_track():
    """Every commit of a full store frees an old entry as it makes a new one, so the count
    that triggers the young generation's collections stays flat; entries that were tuples
    stayed tracked until a full collection came, which then took 24.7 ms (measured, 10,000
    products past the bound).  Strings are never tracked."""
    import gc

    s = MemoryStateStore(60.0, max_products=500)
    key = IdempotencyRecord(fingerprint="f", response="{}")
    gc.collect()
    gc.disable()
    try:
        before = len(gc.get_objects())
        for j in range(3000):
            st = _state(f"p{j}", 1)
            assert s.commit(Commit(st, 0, 1, None, idempotency_key=f"k{j}", idempotency=key,
                                   complete=True))
            del st
        grown = len(gc.get_objects()) - before
    finally:
        gc.enable()
    assert s.n_products() == 500 and s.idempotent("L", "k2999") == key
    assert s.idempotent("L", "k0") is None and s.load("L", "p0") == (None, 0)  # evicted
    assert grown < 100, f"{grown} objects left tracked by 3000 commits"
