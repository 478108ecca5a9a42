"""The gateway loop: PLC stage events in, service posts out, set points back to the PLC.

Per product-passed event (product P at stage k, read from the event's fields, so each post
is one consistent sample):

1. post stage k of P to the service (after P's stage k−1 post succeeded; a product whose
   stage 1 passed before the gateway saw it is skipped), product id ``<epoch>-<P>`` and
   ``Idempotency-Key: <epoch>:<P>:<k>``, the epoch being the PLC's start time: a product id
   the PLC reuses after a restart is another product to the service and never replays an
   answer meant for the old one.  The later stages' readings go as
   ``downstream_nominal``: those the event carries (a snapshot of the pass, whenever its
   notification arrives), else the live nodes.  Failures that may pass (down, time-out,
   overload) are retried until P's window closes: when P is due at stage k+1 (the last
   stage: ``hold_s`` after it passed);
2. for each stage l of the answer, ask the PLC when P reaches l (the stage's forecast
   method) and plan the write for ``lead_s`` before that; a command whose product has
   already passed (or is about to) is dropped and counted, never written for another;
3. on each tick of the PLC's clock the due writes are made: the stage's product tag and
   set points in one write request, then read back and compared.  Where the stage has a
   lead node the PLC applies them itself, ``lead_s`` before the product on its tracking:
   the gateway writes ``lead_s`` there and sends the write that much earlier.  A later
   answer for the same product and stage replaces the plan;
4. a stage without a fresh command for ``hold_s`` (service down, product skipped) goes
   back to its recipe: the set points hold that long, then the recipe values are written
   (tag ``""``).  On shutdown every stage returns to its recipe.

The OPC UA session is watched (a clock read per second); when it drops the gateway
reconnects with back-off, validates the tag map again, re-reads the epoch and resubscribes;
plans made for the old epoch's products are dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from koopline.gateway.metrics import GatewayMetrics
from koopline.gateway.service_client import (
    ServiceClient,
    ServiceRefused,
    ServiceUnavailable,
)
from koopline.gateway.settings import GatewaySettings
from koopline.gateway.tagmap import TagMap, TagMapError, check_against_schema
from koopline.model_store.schema import StageSchema

log = logging.getLogger("koopline.gateway")

__all__ = ["Gateway", "PlcUnavailable"]

_WRITE_AHEAD_S = 0.15  # a write is sent this long before its due time [line s], so that it
# lands (request, the PLC's next cycle) by then rather than after: `lead_s` is the settling
# time the product gets, not a deadline the write may overrun
_MIN_MARGIN = 0.2  # a write later than this fraction of lead_s before its product: dropped
_OPCUA_TIMEOUT_S = 10.0  # one OPC UA request (a busy host answers slowly; not an outage)
_EXTRAPOLATE_MAX_S = 0.3  # the clock is extrapolated at most this far past its last update
_SCHEDULE_EVERY_S = 0.02  # the write scheduler also wakes this often between clock updates


class PlcUnavailable(Exception):
    """The OPC UA session is gone (or never came up)."""


@dataclass
class _Stage:
    k: int
    source: object = None
    forecast: object = None
    tag: object = None
    setpoints: dict = field(default_factory=dict)  # name -> node
    recipe: dict[str, float] = field(default_factory=dict)
    fields: dict[str, str] = field(default_factory=dict)  # schema name -> event field
    live: dict[str, object] = field(default_factory=dict)  # schema input -> node
    later: dict[int, dict[str, str]] = field(default_factory=dict)
    """later stage j -> schema input -> field of this stage's event carrying its reading"""
    lead: object = None  # the PLC's LeadTime node of the set points (None: applied at once)
    pending: dict[str, tuple[float, float, dict[str, float]]] = field(default_factory=dict)
    """product -> (write due, product's arrival [line s], set points)"""
    last_command_s: float = -math.inf
    at_recipe: bool = True


class _Handler:
    """asyncua subscription callbacks of one session: straight onto the gateway's queues;
    a stale session's late notifications (its client still unwinding) are ignored."""

    def __init__(self, gw: Gateway, session: int):
        self.gw, self.session = gw, session

    def _current(self) -> bool:
        return self.session == self.gw._session_no

    def event_notification(self, event) -> None:
        if self._current():
            self.gw._events.put_nowait(event)

    def datachange_notification(self, node, val, data) -> None:
        if self._current():
            self.gw._on_datachange(node, val, data.monitored_item.Value.SourceTimestamp)

    def status_change_notification(self, status) -> None:
        log.warning("OPC UA subscription status change: %s", status)


class Gateway:
    """One gateway between the PLC at ``settings.opcua_url`` and the service."""

    def __init__(self, settings: GatewaySettings, tags: TagMap, service: ServiceClient,
                 metrics: GatewayMetrics | None = None):
        self.s = settings
        self.tags = tags
        self.service = service
        self.m = metrics or GatewayMetrics()
        self.schema: StageSchema | None = None
        self.stopping = asyncio.Event()
        self.epoch = ""
        self.plc_connected = False
        self._client = None
        self._stages: dict[int, _Stage] = {}
        self._by_source: dict[str, int] = {}
        self._live_nodes: dict[str, tuple[int, str]] = {}
        self._live_values: dict[int, dict[str, float]] = {}
        self._events: asyncio.Queue = asyncio.Queue()
        self._tick = asyncio.Event()
        self._clock_node_id = None
        self._clock_s = -math.inf
        self._clock_at = time.time()  # wall time at which the line was at _clock_s
        self._time_scale = 1.0
        self._passed: dict[tuple[str, int], float] = {}
        self._posts: dict[tuple[str, int], asyncio.Task] = {}
        self._sem = asyncio.Semaphore(settings.max_in_flight)
        self._write_lock = asyncio.Lock()
        self._readbacks: set[asyncio.Task] = set()
        self._session_no = 0
        self._subscribed_once = False
        self._scale_est = 1.0

    # --- start ----------------------------------------------------------------------------
    async def load_schema(self) -> StageSchema:
        """``GET /schema`` (retried while the service is unavailable) and the tag-map check."""
        delay = 0.2
        while True:
            try:
                self.schema = await self.service.schema()
                break
            except ServiceUnavailable as e:
                if self.stopping.is_set():
                    raise
                log.warning("service not available for GET /schema (%s): retrying", e)
                await asyncio.sleep(delay)
                delay = min(2 * delay, self.s.reconnect_max_s)
        check_against_schema(self.tags, self.schema)
        return self.schema

    async def run(self) -> None:
        """Connect, serve until :meth:`stop`, reconnect whenever the PLC drops."""
        if self.schema is None:
            await self.load_schema()
        delay = 0.2
        while not self.stopping.is_set():
            try:
                await self._session()
                delay = 0.2
            except TagMapError:
                raise
            except Exception as e:  # noqa: BLE001 - every session failure means: reconnect
                self.plc_connected = False
                self.m.plc_connected.set(0)
                if self.stopping.is_set():
                    break
                log.warning("OPC UA session lost or refused: %s: %s; reconnecting in %.1f s",
                            type(e).__name__, e, delay)
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(self.stopping.wait(), delay)
                delay = min(2 * delay, self.s.reconnect_max_s)

    def stop(self) -> None:
        self.stopping.set()

    def health(self) -> tuple[bool, dict]:
        """(healthy, details) for ``/healthz``: healthy while the OPC UA session is up."""
        return self.plc_connected, {
            "plc_connected": self.plc_connected, "epoch": self.epoch,
            "stopping": self.stopping.is_set(), "line_time_s": self._clock_s,
            "schema_checked": self.schema is not None}

    # --- the OPC UA session ----------------------------------------------------------------
    async def _make_client(self):
        from asyncua import Client, ua
        from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

        # asyncua's own watchdog probes the server with a time-out of min(its interval,
        # session time-out / 2): at its 1 s default a busy host reads as an outage
        c = Client(self.s.opcua_url, timeout=_OPCUA_TIMEOUT_S,
                   watchdog_intervall=_OPCUA_TIMEOUT_S)
        c.application_uri = "urn:koopline:gateway"
        c.name = "koopline gateway"
        c.session_timeout = 30_000
        if not self.s.opcua_insecure:
            cert, key = await asyncio.to_thread(_client_certificate, self.s.cert_dir)
            c.set_user(self.s.opcua_user)
            c.set_password(self.s.opcua_password.get_secret_value())
            await c.set_security(SecurityPolicyBasic256Sha256, str(cert), str(key),
                                 mode=ua.MessageSecurityMode.SignAndEncrypt)
        return c

    async def _session(self) -> None:
        self._session_no += 1  # from now on the older sessions' late notifications are ignored
        client = await self._make_client()
        await client.connect()
        try:
            self._client = client
            await self._bind(client)
            sub = await client.create_subscription(20, _Handler(self, self._session_no))
            for st in self._stages.values():
                await sub.subscribe_events(st.source, await self._event_type(st.k))
            await sub.subscribe_data_change([client.get_node(self._clock_node_id),
                                             *[client.get_node(n) for n in self._live_nodes]])
            if self._subscribed_once:
                self.m.reconnects.inc()
            self._subscribed_once = True
            self.plc_connected = True
            self.m.plc_connected.set(1)
            log.info("connected to %s (epoch %s), subscribed to %d stages",
                     self.s.opcua_url, self.epoch, len(self._stages))
            tasks = [asyncio.create_task(self._dispatch()), asyncio.create_task(self._schedule()),
                     asyncio.create_task(self._watch(client))]
            stop = asyncio.create_task(self.stopping.wait())
            done, _ = await asyncio.wait([*tasks, stop], return_when=asyncio.FIRST_COMPLETED)
            for t in tasks + [stop]:
                t.cancel()
            for t in tasks:
                if t in done and not t.cancelled() and t.exception():
                    raise t.exception()
            if self.stopping.is_set():
                await self._all_to_recipe("shutdown")
        finally:
            self.plc_connected = False
            self.m.plc_connected.set(0)
            self._client = None
            with contextlib.suppress(Exception):
                await asyncio.wait_for(client.disconnect(), 3.0)

    async def _node_id(self, client, tag: str, ref: str):
        from asyncua import ua

        try:
            if ref.startswith("nsu="):
                uri, rest = ref[4:].split(";", 1)
                try:
                    idx = await client.get_namespace_index(uri)
                except ValueError:
                    raise TagMapError(f"{tag}: namespace {uri!r} is not on the PLC") from None
                ref = f"ns={idx};{rest}"
            return ua.NodeId.from_string(ref)
        except TagMapError:
            raise
        except (ValueError, ua.UaStringParsingError) as e:
            raise TagMapError(f"{tag}: {ref!r} is not an OPC UA node id ({e})") from None

    async def _bind(self, client) -> None:
        """Resolve and check every tag against the PLC's nodes; read epoch and recipes."""
        from asyncua import ua

        want_class = {"source": ua.NodeClass.Object, "event_type": ua.NodeClass.ObjectType,
                      "forecast_method": ua.NodeClass.Method}
        ids = {tag: await self._node_id(client, tag, ref)
               for tag, ref in self.tags.all_nodes().items()}
        nodes = {tag: client.get_node(nid) for tag, nid in ids.items()}
        tags = list(nodes)
        classes = await client.read_attributes([nodes[t] for t in tags], ua.AttributeIds.NodeClass)
        names = await client.read_attributes([nodes[t] for t in tags], ua.AttributeIds.BrowseName)
        browse = {}
        for tag, c, n in zip(tags, classes, names, strict=True):
            if not c.StatusCode.is_good():
                raise TagMapError(f"{tag}: node {ids[tag].to_string()} does not exist on the PLC "
                                  f"({c.StatusCode.name})")
            want = want_class.get(tag.rsplit(".", 1)[-1], ua.NodeClass.Variable)
            if c.Value.Value != want:
                raise TagMapError(f"{tag}: node {ids[tag].to_string()} is a "
                                  f"{ua.NodeClass(c.Value.Value).name}, expected a {want.name}")
            browse[tag] = n.Value.Value.Name
        self._clock_node_id = ids["plc.clock"]
        if "plc.start_time" in ids:
            started = await nodes["plc.start_time"].read_value()
            epoch = f"e{int(started.replace(tzinfo=dt.UTC).timestamp() * 1000)}"
        else:
            epoch = self.epoch or f"g{int(time.time() * 1000)}"
        if epoch != self.epoch:
            if self.epoch:
                log.warning("PLC epoch changed %s -> %s (restarted): dropping the old plans",
                            self.epoch, epoch)
            self.epoch = epoch
            self._passed.clear()
            self._posts.clear()
            while not self._events.empty():  # events of the old run's products
                self._events.get_nowait()
        dv = await nodes["plc.clock"].read_data_value()
        self._clock_s, self._clock_at = float(dv.Value.Value), _wall_of(dv.SourceTimestamp)
        if "plc.time_scale" in nodes:
            scale = float(await nodes["plc.time_scale"].read_value())
            if not (math.isfinite(scale) and scale > 0):
                raise TagMapError(f"plc.time_scale: {scale} is not a positive number")
            self._time_scale = scale
        stages, self._by_source, self._live_nodes = {}, {}, {}
        for k, st in self.tags.stages.items():
            p = f"stages.{k}"
            s = _Stage(k, source=nodes[f"{p}.source"])
            self._by_source[ids[f"{p}.source"].to_string()] = k
            fields = await self._event_fields(client, nodes[f"{p}.event_type"])
            for f_tag, fname in ((f"{p}.product_field", st.product_field),
                                 (f"{p}.time_field", st.time_field)):
                if fname not in fields:
                    raise TagMapError(f"{f_tag}: the event type has no field {fname!r} "
                                      f"(fields: {', '.join(sorted(fields))})")
            for group in ("measurements", "quality"):
                for name in getattr(st, group):
                    tag = f"{p}.{group}.{name}"
                    if browse[tag] not in fields:
                        raise TagMapError(f"{tag}: the stage's event carries no field "
                                          f"{browse[tag]!r} (the node's browse name)")
                    s.fields[name] = browse[tag]
                    if group == "measurements" and k > 1:
                        s.live[name] = ids[tag]
                        self._live_nodes[ids[tag]] = (k, name)
            own = {*s.fields.values(), st.product_field, st.time_field}
            for j, later in self.tags.stages.items():
                carried = {name: browse[f"stages.{j}.measurements.{name}"]
                           for name in later.measurements}
                if j > k and carried and all(f in fields and f not in own
                                             for f in carried.values()):
                    s.later[j] = carried
            if st.setpoints:
                s.forecast = nodes[f"{p}.forecast_method"]
                s.tag = nodes[f"{p}.setpoint_product"]
                s.lead = nodes.get(f"{p}.setpoint_lead")
                s.setpoints = {n: nodes[f"{p}.setpoints.{n}.node"] for n in st.setpoints}
                recipe_nodes = [nodes[f"{p}.setpoints.{n}.recipe"] for n in st.setpoints]
                s.recipe = dict(zip(st.setpoints, map(float, await client.read_values(
                    recipe_nodes)), strict=True))
                s.at_recipe = (await s.tag.read_value()) == ""
                s.last_command_s = self._clock_s
                old = self._stages.get(k)
                if old is not None and old.pending and epoch == self.epoch:
                    s.pending = old.pending  # the same PLC run: the plans still hold
            stages[k] = s
        self._stages = stages

    async def _event_fields(self, client, etype) -> set[str]:
        names = set()
        node = etype
        from asyncua import ua

        while node is not None and node.nodeid != ua.NodeId(ua.ObjectIds.BaseEventType):
            for prop in await node.get_properties():
                names.add((await prop.read_browse_name()).Name)
            parents = await node.get_references(ua.ObjectIds.HasSubtype, ua.BrowseDirection.Inverse)
            node = client.get_node(parents[0].NodeId) if parents else None
        return names

    async def _event_type(self, k: int):
        return self._client.get_node(await self._node_id(
            self._client, f"stages.{k}.event_type",
            self.tags.node_id(self.tags.stages[k].event_type)))

    async def _watch(self, client) -> None:
        """Heartbeat: a clock read each second; a failure ends the session."""
        node = client.get_node(self._clock_node_id)
        while True:
            await asyncio.sleep(1.0)
            try:
                await asyncio.wait_for(node.read_value(), _OPCUA_TIMEOUT_S)
            except Exception as e:  # noqa: BLE001
                raise PlcUnavailable(f"heartbeat read failed: {type(e).__name__}: {e}") from e

    # --- subscriptions ---------------------------------------------------------------------
    def _on_datachange(self, node, val, stamp=None) -> None:
        if node.nodeid == self._clock_node_id:
            if float(val) >= self._clock_s:  # the line's clock never runs back within a run
                self._clock_s = float(val)
                self._clock_at = _wall_of(stamp)
                self._tick.set()
            return
        where = self._live_nodes.get(node.nodeid)
        if where is not None and isinstance(val, float) and math.isfinite(val):
            self._live_values.setdefault(where[0], {})[where[1]] = val

    async def _dispatch(self) -> None:
        while True:
            ev = await self._events.get()
            try:
                self._on_pass(ev)
            except Exception:  # noqa: BLE001 - one malformed event must not stop the line
                self.m.bad_events.inc()
                log.exception("malformed product-passed event: %s", ev)

    def _on_pass(self, ev) -> None:
        k = self._by_source.get(ev.SourceNode.to_string())
        if k is None:
            return
        st_tags, st = self.tags.stages[k], self._stages[k]
        pid = str(getattr(ev, st_tags.product_field))
        t_pass = float(getattr(ev, st_tags.time_field))
        values = {n: float(getattr(ev, f)) for n, f in st.fields.items()}
        # the later stages' readings as the event carries them (a snapshot of the pass, the
        # same whenever the notification arrives), else their live nodes when posting
        later = {j: {n: float(getattr(ev, f)) for n, f in m.items()} for j, m in st.later.items()}
        self._passed[(pid, k)] = t_pass
        self.m.passes.labels(stage=str(k)).inc()
        prev = self._posts.pop((pid, k - 1), None) if k > 1 else None
        if k > 1 and prev is None:
            self.m.skipped.inc()
            log.debug("%s stage %d: its earlier stages were not posted: skipped", pid, k)
            if k == len(self._stages):
                for j in range(1, k + 1):
                    self._passed.pop((pid, j), None)
            return
        task = asyncio.create_task(self._post_stage(self.epoch, pid, k, t_pass, values, later,
                                                    prev))
        if k < len(self._stages):
            self._posts[(pid, k)] = task
        else:
            for j in range(1, k + 1):
                self._passed.pop((pid, j), None)

    # --- posting ---------------------------------------------------------------------------
    async def _post_stage(self, epoch: str, pid: str, k: int, t_pass: float,
                          values: dict[str, float], later: dict[int, dict[str, float]],
                          prev: asyncio.Task | None) -> bool:
        if prev is not None and not await prev:
            self.m.skipped.inc()
            return False
        st_tags = self.tags.stages[k]
        body = {"product_id": f"{epoch}-{pid}", "line_id": self.s.line_id,
                "measurements": {n: values[n] for n in st_tags.measurements}}
        q = {n: values[n] for n in st_tags.quality}
        if q:
            body["quality"] = q
        later = {**{j: dict(v) for j, v in self._live_values.items()
                    if j > k and len(v) == len(self.tags.stages[j].measurements)}, **later}
        if later:
            body["downstream_nominal"] = later
        key = f"{epoch}:{pid}:{k}"
        deadline, delay = None, 0.05
        while True:
            t0 = time.perf_counter()
            try:
                async with self._sem:
                    commands = await self.service.post(k, body, key)
            except ServiceUnavailable as e:
                self.m.posts.labels(stage=str(k), outcome="unavailable").inc()
                if deadline is None:
                    deadline = await self._window(pid, k, t_pass)
                if epoch != self.epoch or self.stopping.is_set() or \
                        self.now() + delay * self._scale() >= deadline:
                    self.m.failed_posts.inc()
                    log.warning("%s stage %d: post failed, window closed: %s", pid, k, e)
                    return False
                log.info("%s stage %d: service unavailable (%s): retrying", pid, k, e)
                await asyncio.sleep(delay)
                delay = min(2 * delay, 1.0)
                continue
            except ServiceRefused as e:
                self.m.posts.labels(stage=str(k), outcome="refused").inc()
                self.m.failed_posts.inc()
                log.warning("%s stage %d: post refused: %s", pid, k, e)
                return False
            break
        self.m.posts.labels(stage=str(k), outcome="ok").inc()
        self.m.post_latency.observe(time.perf_counter() - t0)
        if epoch == self.epoch:
            for stage, sps in commands.items():
                await self._plan(pid, stage, sps)
        return True

    def now(self) -> float:
        """The line's time now [clock s]: its last update, extrapolated at the time scale
        from the update's source time stamp (at most ``_EXTRAPOLATE_MAX_S``), so that a
        late notification does not make a write late."""
        ahead = (time.time() - self._clock_at) * self._time_scale
        return self._clock_s + min(max(ahead, 0.0), _EXTRAPOLATE_MAX_S)

    def _scale(self) -> float:
        """Line seconds per wall second (for retry budgets): from the clock's progress."""
        return max(1.0, self._scale_est)

    async def _window(self, pid: str, k: int, t_pass: float) -> float:
        """Line time by which a post of (pid, k) is useless: pid due at stage k+1."""
        nxt = self._stages.get(k + 1)
        if nxt is not None and nxt.forecast is not None:
            with contextlib.suppress(Exception):
                return await self._forecast(nxt, pid) - self.s.lead_s
        return t_pass + self.s.hold_s

    async def _forecast(self, st: _Stage, pid: str) -> float:
        from asyncua import ua

        parent = self._client.get_node(ua.NodeId.from_string(st.source.nodeid.to_string()))
        return float(await parent.call_method(st.forecast, pid))

    async def _plan(self, pid: str, k: int, sps: dict[str, float]) -> None:
        st = self._stages.get(k)
        if st is None or not st.setpoints:
            return
        unknown = set(sps) - set(st.setpoints)
        if unknown:
            log.error("%s: the service commanded %s at stage %d: no set-point tag", pid,
                      sorted(unknown), k)
            sps = {n: v for n, v in sps.items() if n in st.setpoints}
        if (pid, k) in self._passed:
            self._late(pid, k, "its answer came after it passed")
            return
        try:
            arrival = await self._forecast(st, pid)
        except Exception as e:  # noqa: BLE001
            log.warning("%s stage %d: no arrival forecast (%s): command dropped", pid, k, e)
            self.m.late_drops.inc()
            return
        if arrival - self.now() < _MIN_MARGIN * self.s.lead_s:
            self._late(pid, k, "it is due now")
            return
        st.pending[pid] = (arrival - self.s.lead_s, arrival, sps)

    def _late(self, pid: str, k: int, why: str) -> None:
        self.m.late_drops.inc()
        log.warning("%s stage %d: command dropped, %s", pid, k, why)

    # --- writing ---------------------------------------------------------------------------
    async def _schedule(self) -> None:
        last_wall, last_clock = time.monotonic(), self._clock_s
        while True:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._tick.wait(), _SCHEDULE_EVERY_S)
            self._tick.clear()
            now = self.now()
            wall = time.monotonic()
            if wall - last_wall >= 1.0:
                self._scale_est = (now - last_clock) / (wall - last_wall)
                last_wall, last_clock = wall, now
            batch = []
            for st in self._stages.values():
                if not st.setpoints:
                    continue
                # a PLC that applies on its own tracking (a lead node) takes the write a
                # lead earlier: a busy host's stall then delays the write, not the product's
                ahead = _WRITE_AHEAD_S + (self.s.lead_s if st.lead is not None else 0.0)
                due = [(d, pid) for pid, (d, _, _) in st.pending.items() if d <= now + ahead]
                if due:
                    _, pid = max(due)
                    _, arrival, sps = st.pending[pid]
                    for _, p in due:
                        del st.pending[p]
                    if len(due) > 1:
                        self.m.superseded.inc(len(due) - 1)
                    if (pid, st.k) in self._passed or arrival - now < _MIN_MARGIN * self.s.lead_s:
                        self._late(pid, st.k, "it passed (or is about to) before its write")
                        continue
                    batch.append((st, pid, sps))
                elif not st.at_recipe and now - st.last_command_s > self.s.hold_s:
                    log.warning("stage %d: no fresh command for %.1f s: back to the recipe",
                                st.k, now - st.last_command_s)
                    batch.append((st, "", st.recipe))
            if batch:
                await self._write(batch)

    async def _write(self, batch: list[tuple[_Stage, str, dict[str, float]]]) -> None:
        """One write request for every stage due now (product tag and set points), then a
        read-back of the same nodes in the background."""
        from asyncua import ua

        nodes, values, want = [], [], []
        for st, pid, sps in batch:
            nums = [float(v) for v in sps.values()]
            nodes += [st.tag, *(st.setpoints[n] for n in sps)]
            if st.lead is not None:  # the PLC applies a product's set points on its tracking
                nodes.append(st.lead)
                nums.append(float(self.s.lead_s) if pid else 0.0)
            values += [ua.DataValue(ua.Variant(pid, ua.VariantType.String)),
                       *(ua.DataValue(ua.Variant(v, ua.VariantType.Double)) for v in nums)]
            want += [pid, *nums]
        async with self._write_lock:
            await self._client.write_values(nodes, values)
        now = self.now()
        for st, pid, _ in batch:
            self.m.writes.labels(kind="recipe" if pid == "" else "command").inc()
            if pid:
                st.last_command_s = now
            st.at_recipe = pid == ""
        client = self._client
        task = asyncio.create_task(self._read_back(client, nodes, want, batch))
        self._readbacks.add(task)
        task.add_done_callback(self._readbacks.discard)

    async def _read_back(self, client, nodes, want, batch) -> None:
        try:
            back = await client.read_values(nodes)
        except Exception as e:  # noqa: BLE001 - the session watch handles an outage
            log.warning("read-back failed: %s", e)
            return
        if back != want:
            # (a newer write landing before the read would show here too: writes of one
            # stage are a product apart, typically a second, reads take milliseconds)
            self.m.readback_mismatch.inc()
            log.error("read back %s after writing %s (stages %s)", back, want,
                      [st.k for st, _, _ in batch])

    async def _all_to_recipe(self, why: str) -> None:
        for st in self._stages.values():
            st.pending.clear()
        batch = [(st, "", st.recipe) for st in self._stages.values() if st.setpoints]
        try:
            await self._write(batch)
            await asyncio.gather(*self._readbacks)
        except Exception as e:  # noqa: BLE001
            log.error("could not return the set points to the recipe (%s): %s", why, e)
            return
        log.info("set points returned to the recipe (%s)", why)


def _wall_of(stamp) -> float:
    """A DataValue source time stamp as wall-clock seconds (now when there is none)."""
    if stamp is None:
        return time.time()
    if stamp.tzinfo is None:
        stamp = stamp.replace(tzinfo=dt.UTC)
    return stamp.timestamp()


def _client_certificate(cert_dir: Path) -> tuple[Path, Path]:
    """The gateway's OPC UA application key and self-signed certificate (generated once)."""
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from cryptography.x509.oid import ExtendedKeyUsageOID

    cert_dir.mkdir(parents=True, exist_ok=True)
    cert, key = cert_dir / "gateway-cert.der", cert_dir / "gateway-key.pem"
    asyncio.run(setup_self_signed_certificate(
        key, cert, "urn:koopline:gateway", "localhost", [ExtendedKeyUsageOID.CLIENT_AUTH],
        {"organizationName": "koopline", "commonName": "koopline gateway"}))
    key.chmod(0o600)
    return cert, key
