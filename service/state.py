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

import json
import threading
import time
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
#: state for the R2R line (measured: 30,000 complete products ≈ 90 MB as JSON, and 4,096 in
#: the line kept as objects ≈ +46 MB), so one serve process stays under the 300 MB footprint
DEFAULT_MAX_PRODUCTS = 30_000
#: products still in the line kept as objects (the rest of the bound as JSON)
DEFAULT_MAX_OBJECTS = 4096


class StateStoreError(RuntimeError):
    """The state backend cannot be reached or answered nonsense (the service answers 503)."""


class ProductState(BaseModel):
    """One product's state after its last posted stage."""

    model_config = ConfigDict(extra="forbid", frozen=True)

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
    """

    def __init__(self, ttl_s: float, max_products: int = DEFAULT_MAX_PRODUCTS,
                 on_evict: Callable[[], None] | None = None,
                 max_objects: int = DEFAULT_MAX_OBJECTS) -> None:
        super().__init__(ttl_s)
        self.max_products = int(max_products)
        self.max_objects = int(max_objects)
        self._objects: OrderedDict[tuple[str, str], None] = OrderedDict()  # kept as objects
        self._on_evict = on_evict
        self._lock = threading.Lock()
        # insertion order == expiry order, since every write moves the entry to the end;
        # (revision, state object or its JSON, expiry)
        self._products: OrderedDict[tuple[str, str],
                                    tuple[int, ProductState | str, float]] = OrderedDict()
        self._idem: OrderedDict[tuple[str, str], tuple[str, float]] = OrderedDict()
        self._lines: dict[str, dict[int, dict[str, float]]] = {}

    def _purge(self, now: float) -> None:
        while self._products and next(iter(self._products.values()))[2] <= now:
            self._drop_oldest_product()
        while self._idem and next(iter(self._idem.values()))[1] <= now:
            self._idem.popitem(last=False)

    def _drop_oldest_product(self) -> None:
        """Expiry or eviction: the product goes, and its slot among the objects with it."""
        key, _ = self._products.popitem(last=False)
        self._objects.pop(key, None)

    def load(self, line_id: str, product_id: str) -> tuple[ProductState | None, int]:
        with self._lock:
            entry = self._products.get((line_id, product_id))
        if entry is None or entry[2] <= time.monotonic():
            return None, 0
        data = entry[1]
        return (ProductState.from_json(data) if isinstance(data, str) else data), entry[0]

    def commit(self, c: Commit) -> bool:
        key = (c.state.line_id, c.state.product_id)
        data = c.state.to_json() if c.complete else c.state
        now = time.monotonic()
        with self._lock:
            self._purge(now)
            entry = self._products.get(key)
            rev = entry[0] if entry is not None else 0
            if rev != c.expected_rev:
                return False
            self._products[key] = (rev + 1, data, now + self.ttl_s)
            self._products.move_to_end(key)
            if c.complete:
                self._objects.pop(key, None)
            else:
                self._objects[key] = None
                self._objects.move_to_end(key)
                while len(self._objects) > self.max_objects:  # the oldest become JSON
                    old, _ = self._objects.popitem(last=False)
                    entry = self._products.get(old)
                    if entry is not None and not isinstance(entry[1], str):
                        self._products[old] = (entry[0], entry[1].to_json(), entry[2])
            if c.idempotency_key is not None and c.idempotency is not None:
                ikey = (c.state.line_id, c.idempotency_key)
                self._idem[ikey] = (c.idempotency.to_json(), now + self.ttl_s)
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
            entry = self._idem.get((line_id, key))
        if entry is None or entry[1] <= time.monotonic():
            return None
        return IdempotencyRecord.from_json(entry[0])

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


# KEYS: product hash, idempotency key, line-settings hash, products zset
# ARGV: expected rev, state JSON, ttl ms, idempotency JSON or '', stage, stage inputs JSON or '',
#       zset member, expiry score (ms since epoch)
_COMMIT_LUA = """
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

    def __init__(self, url: str, ttl_s: float, namespace: str = "koopline") -> None:
        super().__init__(ttl_s)
        import redis

        self._redis_mod = redis
        self._r = redis.Redis.from_url(url, socket_timeout=2.0, socket_connect_timeout=2.0,
                                       health_check_interval=30)
        self._ns = "{" + namespace + "}"
        self._commit = self._r.register_script(_COMMIT_LUA)
        self.url = url

    def _key(self, kind: str, line_id: str, rest: str | None = None) -> str:
        return f"{self._ns}:{kind}:{line_id}" + (f"|{rest}" if rest is not None else "")

    def _call(self, fn, *a, **kw):
        try:
            return fn(*a, **kw)
        except self._redis_mod.RedisError as e:
            raise StateStoreError(f"state store (Redis) unavailable: {e}") from None

    def load(self, line_id: str, product_id: str) -> tuple[ProductState | None, int]:
        rev, data = self._call(self._r.hmget, self._key("product", line_id, product_id),
                               ["rev", "data"])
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
                  f"{self._ns}:products"],
            args=[str(c.expected_rev), c.state.to_json(), ttl_ms, idem, str(c.stage),
                  "" if c.stage_inputs is None else json.dumps(c.stage_inputs), f"{line}|{pid}",
                  int(time.time() * 1000) + ttl_ms],
        )
        return bool(ok)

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
               max_objects: int = DEFAULT_MAX_OBJECTS) -> StateStore:
    """The store a service's settings ask for."""
    if backend == "memory":
        return MemoryStateStore(ttl_s, max_products, on_evict, max_objects)
    if backend == "redis":
        store = RedisStateStore(redis_url, ttl_s, namespace)
        if not store.ping():
            raise StateStoreError(
                f"KOOPLINE_STATE_BACKEND=redis but {redact_url(redis_url)} does not answer")
        return store
    raise ValueError(f"unknown state backend {backend!r}; use 'memory' or 'redis'")
