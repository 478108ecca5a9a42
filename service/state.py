"""Product state stores: per (line, product) state between a product's stage posts.

A :class:`ProductState` is what the service remembers about one product: the model version
and latent state H_k after its last stage, and one :class:`~service.contracts.StageRecord`
per stage posted (measurements, measured and predicted qualities, commands issued).

Stores keep, with a TTL counted from the product's last post:

- product states, updated by compare-and-set on a revision number, so two replicas (or two
  threads) racing on one product never both win;
- idempotency records (``Idempotency-Key`` -> request fingerprint + stored answer), written
  in the same atomic step as the state they belong to;
- the line's latest reported settings (the stage inputs last measured on each line), the
  default nominal for downstream stages.

:class:`MemoryStateStore` lives in the process (the default, one replica);
:class:`RedisStateStore` shares state between replicas through one Redis server, with
every commit one Lua script (atomic on the server).
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
import uuid
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from urllib.parse import urlsplit, urlunsplit

from koopline.service.contracts import StageRecord
from pydantic import BaseModel, ConfigDict

__all__ = [
    "DEFAULT_MAX_OBJECTS",
    "DEFAULT_MAX_PRODUCTS",
    "Commit",
    "IdempotencyRecord",
    "MemoryStateStore",
    "ProductState",
    "RedisStateStore",
    "StateStore",
    "StateStoreError",
    "make_store",
    "redact_url",
]

#: the memory store's default bound: a full store at the defaults holds ≈ 140 MB of product
#: state for the R2R line (measured: 30,000 complete products ≈ 90 MB as JSON; products in the
#: line kept as objects cost ≈ +11 KB each), so one serve process stays under the 300 MB footprint
DEFAULT_MAX_PRODUCTS = 30_000

log = logging.getLogger("koopline.service")
#: products still in the line kept as objects (the rest of the bound as JSON).  None by
#: default: each object is ≈ 32 containers that the cyclic garbage collector scans, and 4,096
#: of them made gen-2 pauses of 24-57 ms under load (measured at 600-1350 req/s on a 2-core
#: AMD EPYC host; none with 0), against 16 µs to parse a product's JSON on its next post
DEFAULT_MAX_OBJECTS = 0


class StateStoreError(RuntimeError):
    """The state backend cannot be reached or answered nonsense (the service answers 503)."""


class ProductState(BaseModel):
    """One product's state after its last posted stage.  Its JSON (the stored form) keeps
    non-finite numbers as NaN / Infinity tokens, so a damaged latent reads back as damaged
    (and is replayed from the stored measurements) instead of failing to parse."""

    model_config = ConfigDict(extra="forbid", frozen=True, ser_json_inf_nan="constants")

    line_id: str
    product_id: str
    model_version: str = ""
    last_stage: int = 0
    latent: list[float] = []
    stages: list[StageRecord] = []

    def to_json(self) -> str:
        return self.model_dump_json()

    @classmethod
    def from_json(cls, text: str | bytes) -> ProductState:
        return cls.model_validate_json(text)


@dataclass(frozen=True)
class IdempotencyRecord:
    """A stored answer: `fingerprint` identifies the request, `response` is its JSON body."""

    fingerprint: str
    response: str

    def to_json(self) -> str:
        return json.dumps({"fingerprint": self.fingerprint, "response": self.response})

    @classmethod
    def from_json(cls, text: str | bytes) -> IdempotencyRecord:
        d = json.loads(text)
        return cls(d["fingerprint"], d["response"])


@dataclass(frozen=True)
class Commit:
    """One accepted stage post: the new state, and what goes with it atomically.

    ``complete``: the product has passed its last stage (no further post will load it, so a
    store may keep it compactly)."""

    state: ProductState
    expected_rev: int
    stage: int
    stage_inputs: dict[str, float] | None
    """the stage's measured inputs, the line's latest settings from now (None: leave them,
    e.g. a quality measured later)"""
    idempotency_key: str | None = None
    idempotency: IdempotencyRecord | None = None
    complete: bool = False


class StateStore(ABC):
    """Interface of a product state store (thread-safe)."""

    def __init__(self, ttl_s: float) -> None:
        self.ttl_s = float(ttl_s)

    @abstractmethod
    def load(self, line_id: str, product_id: str) -> tuple[ProductState | None, int]:
        """The product's state and its revision (``(None, 0)`` if unknown or expired)."""

    @abstractmethod
    def commit(self, c: Commit) -> bool:
        """Store `c` if the product's revision is still `c.expected_rev`; False if it moved."""

    @abstractmethod
    def idempotent(self, line_id: str, key: str) -> IdempotencyRecord | None:
        """The stored answer for an idempotency key on a line, if any."""

    @abstractmethod
    def line_settings(self, line_id: str) -> dict[int, dict[str, float]]:
        """The latest measured inputs per stage on a line."""

    @abstractmethod
    def n_products(self) -> int:
        """Products currently held (not expired)."""

    @abstractmethod
    def ping(self) -> bool:
        """True if the backend answers."""

    #: the store does network I/O (its health is checked in the background, not per call)
    remote = False
    #: monotonic time the store last found its contents lost (a new epoch), or None
    lost_at: float | None = None
    #: times the contents were found lost
    losses = 0

    def lost_recently(self) -> bool:
        """The contents were lost within a TTL: a product missing now may have been in the
        line (its next stage gets 409 ``state_lost``, not ``missing_stage``)."""
        t = self.lost_at
        return t is not None and time.monotonic() - t < self.ttl_s

    def check(self) -> bool:
        """One background health check (reachable, contents not lost); True if up."""
        return self.ping()

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release connections."""


class MemoryStateStore(StateStore):
    """In-process store with TTL; expired entries are dropped as new posts arrive.

    The `max_objects` most recently updated products still in the line are kept as the
    :class:`ProductState` object itself (their next post loads it without parsing; the store
    and its callers never mutate a state: a post builds a new one); every other product as
    JSON (about 2.7 KB instead of 13.6 KB for the R2R line's three stages).  At most
    `max_products` products (and as many idempotency records) are kept: beyond that the
    least recently updated is evicted (`on_evict` is called), so memory stays bounded at
    any post rate.  Use the Redis store for longer retention.

    Entries kept as JSON are strings, keys and values alike (``<line>|<product>``, as the
    Redis store's keys: ids cannot contain ``|``; the value ``<rev> <expiry> <JSON>``), never
    tuples: the cyclic collector tracks a new tuple until a collection of its generation
    looks at it, and a full store, where every commit frees an old entry as it makes a new
    one, leaves the allocation count that triggers those collections flat.  Measured: the
    store's tuples piled up, still tracked, 72,905 objects 10,000 products past the bound,
    and the full collection that finally came took 24.7 ms.
    """

    def __init__(self, ttl_s: float, max_products: int = DEFAULT_MAX_PRODUCTS,
                 on_evict: Callable[[], None] | None = None,
                 max_objects: int = DEFAULT_MAX_OBJECTS) -> None:
        super().__init__(ttl_s)
        self.max_products = int(max_products)
        self.max_objects = int(max_objects)
        # the products kept as objects (their revision and expiry are in _products)
        self._objects: OrderedDict[str, ProductState] = OrderedDict()
        self._on_evict = on_evict
        self._lock = threading.Lock()
        # insertion order == expiry order, since every write moves the entry to the end;
        # key -> "<rev> <expiry> <JSON>", or "<rev> <expiry>" for a product kept as an object
        self._products: OrderedDict[str, str] = OrderedDict()
        self._idem: OrderedDict[str, str] = OrderedDict()  # key -> "<expiry> <JSON>"
        self._lines: dict[str, dict[int, dict[str, float]]] = {}

    @staticmethod
    def _key(line_id: str, name: str) -> str:
        return f"{line_id}|{name}"

    def _purge(self, now: float) -> None:
        while self._products and _product_head(next(iter(self._products.values())))[1] <= now:
            self._drop_oldest_product()
        while self._idem and _idem_head(next(iter(self._idem.values())))[0] <= now:
            self._idem.popitem(last=False)

    def _drop_oldest_product(self) -> None:
        """Expiry or eviction: the product goes, and its object with it."""
        key, _ = self._products.popitem(last=False)
        self._objects.pop(key, None)

    def load(self, line_id: str, product_id: str) -> tuple[ProductState | None, int]:
        key = self._key(line_id, product_id)
        with self._lock:
            entry = self._products.get(key)
            obj = self._objects.get(key) if entry is not None else None
        if entry is None:
            return None, 0
        rev, expiry, at = _product_head(entry)
        if expiry <= time.monotonic():
            return None, 0
        return (obj if obj is not None else ProductState.from_json(entry[at:])), rev

    def commit(self, c: Commit) -> bool:
        key = self._key(c.state.line_id, c.state.product_id)
        now = time.monotonic()
        expiry = now + self.ttl_s
        with self._lock:
            self._purge(now)
            entry = self._products.get(key)
            rev = _product_head(entry)[0] if entry is not None else 0
            if rev != c.expected_rev:
                return False
            if c.complete or self.max_objects <= 0:
                self._products[key] = f"{rev + 1} {expiry!r} {c.state.to_json()}"
                self._objects.pop(key, None)
            else:
                self._products[key] = f"{rev + 1} {expiry!r}"
                self._objects[key] = c.state
                self._objects.move_to_end(key)
                while len(self._objects) > self.max_objects:  # the oldest become JSON
                    old, state = self._objects.popitem(last=False)
                    head = self._products.get(old)
                    if head is not None:
                        self._products[old] = f"{head} {state.to_json()}"
            self._products.move_to_end(key)
            if c.idempotency_key is not None and c.idempotency is not None:
                ikey = self._key(c.state.line_id, c.idempotency_key)
                self._idem[ikey] = f"{expiry!r} {c.idempotency.to_json()}"
                self._idem.move_to_end(ikey)
            if c.stage_inputs is not None:
                self._lines.setdefault(c.state.line_id, {})[c.stage] = dict(c.stage_inputs)
            evicted = 0
            while len(self._products) > self.max_products:
                self._drop_oldest_product()
                evicted += 1
            while len(self._idem) > self.max_products:
                self._idem.popitem(last=False)
        if evicted and self._on_evict is not None:
            for _ in range(evicted):
                self._on_evict()
        return True

    def idempotent(self, line_id: str, key: str) -> IdempotencyRecord | None:
        with self._lock:
            entry = self._idem.get(self._key(line_id, key))
        if entry is None:
            return None
        expiry, at = _idem_head(entry)
        if expiry <= time.monotonic():
            return None
        return IdempotencyRecord.from_json(entry[at:])

    def line_settings(self, line_id: str) -> dict[int, dict[str, float]]:
        with self._lock:
            return {k: dict(v) for k, v in self._lines.get(line_id, {}).items()}

    def n_products(self) -> int:
        now = time.monotonic()
        with self._lock:
            self._purge(now)
            return len(self._products)

    def ping(self) -> bool:
        return True


def _product_head(entry: str) -> tuple[int, float, int]:
    """A memory-store product entry "<rev> <expiry> <JSON>" (or "<rev> <expiry>" where the
    product is kept as an object): its revision, its expiry and where its JSON starts (the
    JSON itself is not copied)."""
    i = entry.index(" ")
    j = entry.find(" ", i + 1)
    j = len(entry) if j < 0 else j
    return int(entry[:i]), float(entry[i + 1:j]), j + 1


def _idem_head(entry: str) -> tuple[float, int]:
    """A memory-store idempotency entry "<expiry> <JSON>": its expiry and where its JSON
    starts."""
    i = entry.index(" ")
    return float(entry[:i]), i + 1


# KEYS: product hash, idempotency key, line-settings hash, products zset, store epoch
# ARGV: expected rev, state JSON, ttl ms, idempotency JSON or '', stage, stage inputs JSON or '',
#       zset member, expiry score (ms since epoch), expected store epoch
# returns 1 (stored), 0 (revision moved), -1 (the store's epoch is not ours: contents lost)
_COMMIT_LUA = """
if redis.call('GET', KEYS[5]) ~= ARGV[9] then return -1 end
local cur = redis.call('HGET', KEYS[1], 'rev')
if not cur then cur = '0' end
if cur ~= ARGV[1] then return 0 end
redis.call('HSET', KEYS[1], 'rev', tostring(tonumber(cur) + 1), 'data', ARGV[2])
redis.call('PEXPIRE', KEYS[1], ARGV[3])
if ARGV[4] ~= '' then redis.call('SET', KEYS[2], ARGV[4], 'PX', ARGV[3]) end
if ARGV[6] ~= '' then
  redis.call('HSET', KEYS[3], ARGV[5], ARGV[6])
  redis.call('PEXPIRE', KEYS[3], ARGV[3])
end
redis.call('ZADD', KEYS[4], ARGV[8], ARGV[7])
return 1
"""


class RedisStateStore(StateStore):
    """Redis-backed store shared by replicas.

    Keys (all under one hash tag ``{namespace}``, so they share a cluster slot)::

        {ns}:product:<line>|<product>   hash {rev, data}            PEXPIRE ttl
        {ns}:idem:<line>|<key>          JSON idempotency record     PX ttl
        {ns}:line:<line>                hash stage -> inputs JSON   PEXPIRE ttl
        {ns}:products                   zset <line>|<product> -> expiry (ms), for counting

    Line and product ids cannot contain ``|`` (see ``contracts.ID_PATTERN``), so the keys
    are unambiguous.  A commit is one Lua script: compare the revision, write state,
    idempotency record, line settings and expiry together, or nothing.
    """

    remote = True

    def __init__(self, url: str, ttl_s: float, namespace: str = "koopline", *,
                 timeout_s: float = 2.0, breaker_s: float = 1.0) -> None:
        super().__init__(ttl_s)
        import redis
        from redis.backoff import NoBackoff
        from redis.retry import Retry

        self._redis_mod = redis
        # every wait bounded: one connect or read takes at most timeout_s, and only a dropped
        # connection (e.g. after a restart) is retried, once, at once (redis-py's default
        # retries timeouts three times with back-off: seconds against a stalled server)
        self._r = redis.Redis.from_url(
            url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s,
            health_check_interval=30, retry_on_timeout=False,
            retry=Retry(NoBackoff(), 1, supported_errors=(redis.ConnectionError,)))
        self._ns = "{" + namespace + "}"
        self._epoch_key = f"{self._ns}:epoch"
        self._commit = self._r.register_script(_COMMIT_LUA)
        self.url = url
        self.breaker_s = float(breaker_s)
        self._open_until = 0.0  # circuit breaker: calls fail at once until then
        self._failures = 0
        self._epoch_lock = threading.Lock()
        self.epoch: str | None = None
        with contextlib.suppress(StateStoreError):
            self._adopt_epoch()

    def _key(self, kind: str, line_id: str, rest: str | None = None) -> str:
        return f"{self._ns}:{kind}:{line_id}" + (f"|{rest}" if rest is not None else "")

    def _call(self, fn, *a, **kw):
        if time.monotonic() < self._open_until:
            raise StateStoreError("state store (Redis) unavailable: it failed moments ago "
                                  f"(circuit open for {self.breaker_s:g} s); not tried")
        try:
            out = fn(*a, **kw)
        except self._redis_mod.RedisError as e:
            self._failures += 1
            if self._failures >= _BREAKER_FAILURES:
                if self._open_until == 0.0:
                    log.warning("state store (Redis) failing (%s): refusing posts at once "
                                "for %g s at a time until it answers", e, self.breaker_s)
                self._open_until = time.monotonic() + self.breaker_s
            raise StateStoreError(f"state store (Redis) unavailable: {e}") from None
        self._failures = 0
        return out

    # --- the store epoch: a random id kept in Redis; another one (or none) means the
    # server lost its contents (restarted without persistence, flushed, failed over) ----
    def _adopt_epoch(self) -> None:
        """Set a new epoch if the server has none (one replica wins), then use the server's."""
        pipe = self._r.pipeline(transaction=True)
        pipe.set(self._epoch_key, uuid.uuid4().hex, nx=True)
        pipe.get(self._epoch_key)
        epoch = self._call(pipe.execute)[1]
        self.epoch = epoch.decode() if isinstance(epoch, bytes) else epoch

    def _saw_epoch(self, epoch: bytes | str | None) -> None:
        """Compare the server's epoch with ours; on a change, record the loss and adopt."""
        if isinstance(epoch, bytes):
            epoch = epoch.decode()
        if epoch is not None and epoch == self.epoch:
            return
        with self._epoch_lock:
            if epoch is not None and epoch == self.epoch:
                return
            known = self.epoch
            self._adopt_epoch()
            if known is None:  # first contact (the server was down at start): nothing lost
                return
            self.lost_at = time.monotonic()
            self.losses += 1
        log.error("state store (Redis) lost its contents: its epoch changed (%s -> %s; "
                  "restarted without persistence, flushed or failed over); every product "
                  "in the line and every idempotency record is gone: their next stages get "
                  "409 state_lost", known, self.epoch)
        if self.on_lost is not None:
            self.on_lost()

    on_lost: Callable[[], None] | None = None

    def check(self) -> bool:
        """Ping and compare the epoch, bypassing (and on success closing) the breaker."""
        try:
            epoch = self._r.get(self._epoch_key)
        except self._redis_mod.RedisError:
            return False
        self._open_until, self._failures = 0.0, 0
        try:
            self._saw_epoch(epoch)
        except StateStoreError:
            return False
        return True

    def load(self, line_id: str, product_id: str) -> tuple[ProductState | None, int]:
        pipe = self._r.pipeline(transaction=False)
        pipe.hmget(self._key("product", line_id, product_id), ["rev", "data"])
        pipe.get(self._epoch_key)
        (rev, data), epoch = self._call(pipe.execute)
        self._saw_epoch(epoch)
        if rev is None or data is None:
            return None, 0
        return ProductState.from_json(data), int(rev)

    def commit(self, c: Commit) -> bool:
        line, pid = c.state.line_id, c.state.product_id
        ttl_ms = max(1, int(self.ttl_s * 1000))
        idem_key = (self._key("idem", line, c.idempotency_key)
                    if c.idempotency_key is not None else self._key("idem", line, "-"))
        idem = c.idempotency.to_json() if (c.idempotency and c.idempotency_key) else ""
        ok = self._call(
            self._commit,
            keys=[self._key("product", line, pid), idem_key, self._key("line", line),
                  f"{self._ns}:products", self._epoch_key],
            args=[str(c.expected_rev), c.state.to_json(), ttl_ms, idem, str(c.stage),
                  "" if c.stage_inputs is None else json.dumps(c.stage_inputs), f"{line}|{pid}",
                  int(time.time() * 1000) + ttl_ms, self.epoch or ""],
        )
        if ok == -1:  # contents lost since the load: adopt the new epoch, re-decide the post
            self._saw_epoch(self._call(self._r.get, self._epoch_key))
            return False
        return ok == 1

    def idempotent(self, line_id: str, key: str) -> IdempotencyRecord | None:
        raw = self._call(self._r.get, self._key("idem", line_id, key))
        return IdempotencyRecord.from_json(raw) if raw is not None else None

    def line_settings(self, line_id: str) -> dict[int, dict[str, float]]:
        raw = self._call(self._r.hgetall, self._key("line", line_id))
        return {int(k): json.loads(v) for k, v in raw.items()}

    def n_products(self) -> int:
        z = f"{self._ns}:products"
        pipe = self._r.pipeline(transaction=True)
        pipe.zremrangebyscore(z, "-inf", int(time.time() * 1000))
        pipe.zcard(z)
        return int(self._call(pipe.execute)[1])

    def ping(self) -> bool:
        try:
            return bool(self._r.ping())
        except self._redis_mod.RedisError:
            return False

    def close(self) -> None:
        self._r.close()


#: consecutive failed Redis calls that open the circuit breaker
_BREAKER_FAILURES = 2


def redact_url(url: str) -> str:
    """`url` with any password replaced by ``***`` (for logs and error messages)."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.rsplit("@", 1)
    user = parts.username or ""
    return urlunsplit(parts._replace(netloc=f"{user}:***@{netloc[-1]}"))


def make_store(backend: str, *, ttl_s: float, redis_url: str = "", namespace: str = "koopline",
               max_products: int = DEFAULT_MAX_PRODUCTS, on_evict: Callable[[], None] | None = None,
               max_objects: int = DEFAULT_MAX_OBJECTS, timeout_s: float = 2.0,
               breaker_s: float = 1.0) -> StateStore:
    """The store a service's settings ask for."""
    if backend == "memory":
        return MemoryStateStore(ttl_s, max_products, on_evict, max_objects)
    if backend == "redis":
        store = RedisStateStore(redis_url, ttl_s, namespace, timeout_s=timeout_s,
                                breaker_s=breaker_s)
        if not store.ping():
            raise StateStoreError(
                f"KOOPLINE_STATE_BACKEND=redis but {redact_url(redis_url)} does not answer")
        return store
    raise ValueError(f"unknown state backend {backend!r}; use 'memory' or 'redis'")
