"""A virtual PLC: the R2R plant behind an OPC UA server (``koopline sim plc``).

The plant (:class:`simulator.r2r_plant.R2RPlant`) runs one scenario in real or scaled time
(``speed`` plant seconds per wall second) in steps of ``params.record_s``.  The address space,
namespace ``urn:koopline:sim-plc`` (string node ids, so tag maps can name them stably as
``nsu=urn:koopline:sim-plc;s=...``):

- ``Line``: ``StartTime`` (DateTime: when this PLC run started, the epoch of its product
  ids), ``PlantTime`` [s] (line time, updated every step), ``TimeScale`` (plant s per wall
  s), ``Running``;
- ``Stage{k}`` (an event notifier): ``Stage{k}.Inputs.<name>`` and
  ``Stage{k}.Qualities.<name>`` for every schema input and quality (Double, with
  ``EngineeringUnits`` and ``EURange`` properties; inputs: the live readings, refreshed
  every second of plant time; qualities: the latest product's sample), ``ProductsPassed`` (UInt32 counter), ``ProductId`` (the latest product sampled),
  ``PassTime`` [s]; a ``ProductPassed`` event per product (event type
  ``Stage{k}PassedEventType``, fields ``ProductId``, ``PassTime``, every input and
  quality of the stage and every input of the later stages (their readings in the step
  the sample was taken) under its node's browse name: one consistent sample per product,
  taken in plant time, queued, never overwritten); a ``ForecastArrival(product_id) ->
  plant time [s]`` method (the line's product tracking);
- ``Stage{k}.Setpoints.<name>`` (writable, Double) for each controllable input of stage k,
  plus ``Stage{k}.Setpoints.ProductId`` (writable String: the product a set point is meant
  for, ``""`` for the recipe), ``Stage{k}.Setpoints.LeadTime`` (writable Double [s]) and
  read-only ``Stage{k}.Recipe.<name>``.  A group tagged with a product and a lead time
  > 0 waits (in product order, one queue per stage; a newer group for the same product
  replaces it) and takes effect at the first step at which the product tracking forecasts
  its product within that lead of the stage (decided on plant time: the same trial gives
  the same plant whatever the wall-clock timing of the writes); otherwise, and a recipe
  group (tag ``""``, which also clears the queue), from the first step after it is
  written.  The plant's low-level loops then follow it (the tension PI of the span,
  the chamber's heater loop).  Out-of-bounds values are refused (the nodes are put back
  to the group last accepted and the refusal counted).

Every set-point write is audited against the product tracking: a write tagged with a
product that has already been sampled at that stage is *late*, one tagged with a product
that is not the next one due there is *wrong*.  :meth:`VirtualPlc.report` holds the
counts and the trial's score (the same per-product deviations as the in-process closed
loop).

Security: Basic256Sha256 Sign&Encrypt with a self-signed certificate generated into
``cert_dir`` and user/password authentication; the unencrypted endpoint and anonymous
sessions only when ``allow_anonymous`` is set.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import logging
import math
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

from koopline.simulator.closed_loop import TrialOutcome, complete_products
from koopline.simulator.params import R2RParams
from koopline.simulator.r2r_plant import R2RPlant, StageSample, parse_product_id
from koopline.simulator.r2r_schema import COMMAND_CHANNEL, r2r_schema
from koopline.simulator.scenarios import Scenario

log = logging.getLogger(__name__)

__all__ = ["NAMESPACE", "PlcConfig", "PlcReport", "VirtualPlc", "ensure_certificate"]

NAMESPACE = "urn:koopline:sim-plc"
_LIVE_EVERY = 10  # input nodes show the live readings, refreshed every 10 plant steps (1 s)


@dataclass(frozen=True)
class PlcConfig:
    endpoint: str = "opc.tcp://127.0.0.1:4840/koopline/plc"
    speed: float = 1.0
    """plant seconds per wall second (1: real time)"""
    cert_dir: Path = Path("out/plc-certs")
    """where the server's key and self-signed certificate live (generated when missing)"""
    users: dict[str, str] = field(default_factory=dict)
    """user name -> password accepted on the encrypted endpoint"""
    allow_anonymous: bool = False
    """also offer the unencrypted endpoint and anonymous sessions"""
    duration_s: float | None = None
    """stop the line after this much plant time (default: the scenario's duration)"""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speed) and 0 < self.speed <= 100):
            raise ValueError(f"speed must be in (0, 100] plant s per wall s, got {self.speed}")
        if not self.users and not self.allow_anonymous:
            raise ValueError("the secured PLC needs at least one user (or allow_anonymous)")
        for user, pw in self.users.items():
            if not user or len(pw) < 8:
                raise ValueError(f"user {user!r}: a password of at least 8 characters is needed")


@dataclass
class PlcReport:
    """What the PLC saw in one run (plant side, independent of any client)."""

    trial: int
    started: str
    plant_time_s: float = 0.0
    writes: int = 0
    """set-point writes applied (a write = one change of a stage's set-point group)"""
    recipe_writes: int = 0
    late_writes: int = 0
    """tagged with a product already sampled at that stage"""
    wrong_writes: int = 0
    """tagged with a product that is not the next one due at that stage"""
    refused_writes: int = 0
    """out of bounds or not a number: not applied"""
    applied: list[dict] = field(default_factory=list)
    """every set-point group applied: plant time [s] it took effect from, stage, product tag
    and values (schema names and units)"""
    leads_s: list[float] = field(default_factory=list)
    """per product-tagged write in time: how long before its product's sample it took effect
    [plant s] (the settling time the product got)"""
    max_lag_s: float = 0.0
    """the most the plant fell behind its scaled wall clock in one step [plant s] (it then
    goes on at its pace from there: the line runs slower, never faster, than `speed`)"""
    lag_total_s: float = 0.0
    """plant time lost to a busy host over the run [plant s]"""
    summary: dict = field(default_factory=dict)
    """the trial's score (see :meth:`simulator.closed_loop.TrialOutcome.summary`)"""
    products: list[dict] = field(default_factory=list)


def ensure_certificate(cert_dir: Path, app_uri: str, host: str) -> tuple[Path, Path]:
    """A key and self-signed certificate for `app_uri` in `cert_dir` (created when
    missing or invalid): (certificate .der, key .pem)."""
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from cryptography.x509.oid import ExtendedKeyUsageOID

    cert_dir.mkdir(parents=True, exist_ok=True)
    cert, key = cert_dir / "cert.der", cert_dir / "key.pem"
    asyncio.run(setup_self_signed_certificate(
        key, cert, app_uri, host,
        [ExtendedKeyUsageOID.CLIENT_AUTH, ExtendedKeyUsageOID.SERVER_AUTH],
        {"countryName": "NL", "organizationName": "koopline", "commonName": app_uri}))
    key.chmod(0o600)
    return cert, key


class _Users:
    """asyncua user manager: user/password, anonymous only when allowed."""

    def __init__(self, users: dict[str, str], allow_anonymous: bool):
        self.users, self.allow_anonymous = users, allow_anonymous

    def get_user(self, iserver, username=None, password=None, certificate=None):
        import hmac

        from asyncua.crypto.permission_rules import User, UserRole

        if username is None:
            return User(role=UserRole.User) if self.allow_anonymous else None
        want = self.users.get(username)
        given = password.decode() if isinstance(password, bytes) else (password or "")
        if want is not None and hmac.compare_digest(want.encode(), given.encode()):
            return User(role=UserRole.User, name=username)
        log.warning("PLC: refused user %r (bad credentials)", username)
        return None


class VirtualPlc:
    """One trial of the R2R plant behind an OPC UA server (see the module doc)."""

    def __init__(self, config: PlcConfig, scenario: Scenario, *, seed: int, trial: int,
                 params: R2RParams | None = None, start_when_subscribed: bool = False):
        self.config = config
        self.start_when_subscribed = start_when_subscribed
        self.params = params or R2RParams()
        self.scenario = scenario
        self.plant = R2RPlant(self.params, scenario, seed=seed, trial=trial)
        self.schema = r2r_schema()
        self.duration = scenario.duration_s if config.duration_s is None else min(
            config.duration_s, scenario.duration_s)
        self.started = dt.datetime.now(dt.UTC)
        self.report = PlcReport(trial=trial, started=self.started.isoformat())
        self._samples: list[StageSample] = []
        self._last_sampled: dict[int, int] = {}
        self._nodes: dict[str, object] = {}
        self._applied: dict[int, tuple] = {}  # stage -> (tag, *values) in force
        self._written: dict[int, tuple[tuple, float]] = {}  # stage -> last group seen, lead
        self._pending: dict[int, list[tuple[tuple, float]]] = {}  # stage -> groups waiting
        self._bounds = {v.name: v.bounds for st in self.schema.stages for v in st.inputs
                        if v.controllable}
        self.recipe = {name: self.plant.setpoint(ch) for name, ch in COMMAND_CHANNEL.items()}
        for k, st in enumerate(self.schema.stages, start=1):
            if st.controllable:
                self._applied[k] = ("", *(self.recipe[v.name] for v in st.controllable))
                self._written[k] = (self._applied[k], 0.0)
        self.stopped = asyncio.Event()
        self.finished = asyncio.Event()
        self.ready = False

    # --- address space ------------------------------------------------------------------
    async def _build(self):
        from asyncua import Server, ua

        cfg = self.config
        server = Server(user_manager=_Users(cfg.users, cfg.allow_anonymous))
        await server.init()
        server.set_endpoint(cfg.endpoint)
        server.set_server_name("koopline virtual PLC (R2R line)")
        app_uri = "urn:koopline:sim-plc:server"
        await server.set_application_uri(app_uri)
        host = _endpoint_host(cfg.endpoint)
        cert, key = await asyncio.to_thread(ensure_certificate, Path(cfg.cert_dir), app_uri, host)
        await server.load_certificate(str(cert))
        await server.load_private_key(str(key))
        policies = [ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt]
        tokens = [ua.UserNameIdentityToken]
        if cfg.allow_anonymous:
            policies.append(ua.SecurityPolicyType.NoSecurity)
            tokens.append(ua.AnonymousIdentityToken)
        server.set_security_policy(policies)
        server.set_identity_tokens(tokens)
        idx = await server.register_namespace(NAMESPACE)

        def nid(s: str):
            return ua.NodeId(s, idx)

        objects = server.nodes.objects
        line = await objects.add_object(nid("Line"), ua.QualifiedName("Line", idx))
        n = self._nodes
        n["StartTime"] = await line.add_variable(nid("Line.StartTime"), "StartTime",
                                                 self.started, ua.VariantType.DateTime)
        n["PlantTime"] = await line.add_variable(nid("Line.PlantTime"), "PlantTime", 0.0,
                                                 ua.VariantType.Double)
        n["TimeScale"] = await line.add_variable(nid("Line.TimeScale"), "TimeScale",
                                                 float(cfg.speed), ua.VariantType.Double)
        n["Running"] = await line.add_variable(nid("Line.Running"), "Running", True,
                                               ua.VariantType.Boolean)
        self._events = {}
        for k, st in enumerate(self.schema.stages, start=1):
            p = f"Stage{k}"
            obj = await objects.add_object(nid(p), ua.QualifiedName(p, idx))
            folders = {f: await obj.add_folder(nid(f"{p}.{f}"), f)
                       for f in ("Inputs", "Qualities", "Setpoints", "Recipe")}
            fields = [("ProductId", ua.VariantType.String), ("PassTime", ua.VariantType.Double)]
            for var, kind in [(v, "Inputs") for v in st.inputs] + [
                    (q, "Qualities") for q in st.qualities]:
                node = await folders[kind].add_variable(nid(f"{p}.{kind}.{var.name}"), var.name,
                                                        math.nan, ua.VariantType.Double)
                await _engineering(node, var.unit, var.physical_range, var.description)
                n[f"{p}.{var.name}"] = node
                fields.append((var.name, ua.VariantType.Double))
            # the later stages' readings at the pass: one snapshot, taken in plant time
            fields += [(v.name, ua.VariantType.Double) for later in self.schema.stages[k:]
                       for v in later.inputs]
            n[f"{p}.ProductsPassed"] = await obj.add_variable(
                nid(f"{p}.ProductsPassed"), "ProductsPassed", 0, ua.VariantType.UInt32)
            n[f"{p}.ProductId"] = await obj.add_variable(nid(f"{p}.ProductId"), "ProductId", "",
                                                         ua.VariantType.String)
            n[f"{p}.PassTime"] = await obj.add_variable(nid(f"{p}.PassTime"), "PassTime",
                                                        math.nan, ua.VariantType.Double)
            etype = await _event_type(server, nid, f"{p}PassedEventType", fields)
            self._events[k] = await server.get_event_generator(etype, obj)
            await obj.add_method(nid(f"{p}.ForecastArrival"), "ForecastArrival",
                                 self._forecaster(k), [ua.VariantType.String],
                                 [ua.VariantType.Double])
            ctrl = [v for v in st.inputs if v.controllable]
            if ctrl:
                for v in ctrl:
                    sp = await folders["Setpoints"].add_variable(nid(f"{p}.Setpoints.{v.name}"), v.name,
                                                self.recipe[v.name], ua.VariantType.Double)
                    await sp.set_writable()
                    await _engineering(sp, v.unit, v.bounds, f"set point of {v.name}")
                    n[f"{p}.sp.{v.name}"] = sp
                    n[f"{p}.recipe.{v.name}"] = await folders["Recipe"].add_variable(
                        nid(f"{p}.Recipe.{v.name}"), v.name, self.recipe[v.name],
                        ua.VariantType.Double)
                tag = await folders["Setpoints"].add_variable(nid(f"{p}.Setpoints.ProductId"), "ProductId", "",
                                             ua.VariantType.String)
                await tag.set_writable()
                n[f"{p}.sp.ProductId"] = tag
                lead = await folders["Setpoints"].add_variable(
                    nid(f"{p}.Setpoints.LeadTime"), "LeadTime", 0.0, ua.VariantType.Double)
                await lead.set_writable()
                await _engineering(lead, "s", (0.0, 60.0), "apply the set points this long "
                                   "before their product reaches the stage (0: at once)")
                n[f"{p}.sp.LeadTime"] = lead
        return server

    def _forecaster(self, k: int):
        from asyncua import ua

        def forecast(parent, product):
            try:
                t = self.plant.arrival_time_s(product.Value, k)
            except (ValueError, AttributeError) as e:
                raise ua.UaStatusCodeError(ua.StatusCodes.BadInvalidArgument) from e
            return [ua.Variant(float(t), ua.VariantType.Double)]

        return forecast

    # --- the line -----------------------------------------------------------------------
    async def _apply_writes(self) -> None:
        """Take in changed set-point groups (polled once per step), then apply those due.

        A group tagged with a product and a ``LeadTime`` > 0 waits until its product is
        forecast to reach the stage within that lead (the product tracking decides, on plant
        time, so when it takes effect does not depend on when in the step it was written);
        a recipe group (tag ``""``) or a lead of 0 takes effect at once."""
        from asyncua import ua

        for k, (seen, _) in self._written.items():
            p = f"Stage{k}"
            names = [v.name for v in self.schema.stages[k - 1].controllable]
            tag = await self._nodes[f"{p}.sp.ProductId"].read_value()
            values = [await self._nodes[f"{p}.sp.{nm}"].read_value() for nm in names]
            lead = await self._nodes[f"{p}.sp.LeadTime"].read_value()
            now = (tag, *values)
            if (now, lead) == self._written[k]:
                continue
            bad = [nm for nm, v in zip(names, values, strict=True) if not _within(
                v, self._bounds[nm])]
            if bad or not (isinstance(lead, float) and 0.0 <= lead <= 60.0):
                self.report.refused_writes += 1
                log.warning("PLC: refused set point(s) %s for %r (outside bounds)",
                            bad or ["LeadTime"], tag)
                for nm, v in zip(names, seen[1:], strict=True):
                    await self._nodes[f"{p}.sp.{nm}"].write_value(ua.Variant(
                        v, ua.VariantType.Double))
                await self._nodes[f"{p}.sp.ProductId"].write_value(seen[0])
                await self._nodes[f"{p}.sp.LeadTime"].write_value(ua.Variant(
                    self._written[k][1], ua.VariantType.Double))
                continue
            self._written[k] = (now, lead)
            queue = self._pending.setdefault(k, [])
            if not tag:  # the recipe: at once, instead of whatever waits
                queue.clear()
            queue[:] = [q for q in queue if q[0][0] != tag]  # a newer answer for that product
            queue.append((now, lead))
        for k, queue in self._pending.items():
            while queue:
                group, lead = queue[0]
                if group[0] and lead > 0:
                    try:
                        ahead = self.plant.arrival_time_s(group[0], k) - self.plant.time_s
                    except ValueError:
                        ahead = 0.0  # not a product of this line: audited (wrong) at once
                    if ahead > lead + 1e-9:
                        break
                queue.pop(0)
                self._apply(k, group)

    def _apply(self, k: int, group: tuple) -> None:
        names = [v.name for v in self.schema.stages[k - 1].controllable]
        for nm, v, old in zip(names, group[1:], self._applied[k][1:], strict=True):
            if v != old:
                self.plant.set_input(nm, float(v))
        self._applied[k] = group
        self.report.applied.append({"t_s": round(self.plant.time_s, 6), "stage": k,
                                    "tag": group[0], **dict(zip(names, group[1:], strict=True))})
        self._audit(k, group[0])

    def _audit(self, k: int, tag: str) -> None:
        self.report.writes += 1
        if tag == "":
            self.report.recipe_writes += 1
            return
        try:
            trial, n = parse_product_id(tag)
        except ValueError:
            trial, n = -1, -1
        last = self._last_sampled.get(k)
        if trial == self.plant.trial and (last is None or n > last):
            lead = self.plant.arrival_time_s(tag, k) - self.plant.time_s
            self.report.leads_s.append(round(lead, 3))
        if trial == self.plant.trial and last is not None and n <= last:
            self.report.late_writes += 1
            log.warning("PLC: late write for %s at stage %d (product %d already sampled)",
                        tag, k, last)
        elif trial != self.plant.trial or (last is not None and n != last + 1):
            self.report.wrong_writes += 1
            log.warning("PLC: write for %s at stage %d while product %s is next", tag, k,
                        None if last is None else last + 1)

    async def _publish(self, samples: list[StageSample]) -> None:
        from asyncua import ua

        readings = self.plant.current_inputs() if samples else []
        for s in samples:
            p = f"Stage{s.stage}"
            later = {n: v for r in readings[s.stage:] for n, v in r.items()}
            values = {**later, **s.inputs, **s.qualities}
            for name, v in s.qualities.items():
                await self._nodes[f"{p}.{name}"].write_value(ua.Variant(v, ua.VariantType.Double))
            _, n = parse_product_id(s.product_id)
            self._last_sampled[s.stage] = n
            count = self._nodes[f"{p}.ProductsPassed"]
            await self._nodes[f"{p}.ProductId"].write_value(s.product_id)
            await self._nodes[f"{p}.PassTime"].write_value(s.time_s)
            await count.write_value(ua.Variant((await count.read_value()) + 1,
                                               ua.VariantType.UInt32))
            ev = self._events[s.stage]
            ev.event.ProductId = s.product_id
            ev.event.PassTime = s.time_s
            for name, v in values.items():
                setattr(ev.event, name, v)
            await ev.trigger(message=f"{s.product_id} passed stage {s.stage}")
        self._samples += samples

    async def _publish_live(self) -> None:
        """The instruments' current readings on the input nodes (as an HMI shows them)."""
        from asyncua import ua

        for k, readings in enumerate(self.plant.current_inputs(), start=1):
            for name, v in readings.items():
                await self._nodes[f"Stage{k}.{name}"].write_value(
                    ua.Variant(v, ua.VariantType.Double))

    async def run(self) -> PlcReport:
        """Serve and run the line to the end of the trial; the server stays up until
        :meth:`stop` (or returns at once with ``exit_at_end``)."""
        from asyncua import ua

        server = await self._build()
        async with server:
            log.info("PLC: serving %s (trial %d, %.0f s of plant time at %gx)",
                     self.config.endpoint, self.plant.trial + 1, self.duration, self.config.speed)
            self.ready = True
            if self.start_when_subscribed:
                await self._wait_for_subscriber(server)
            step = self.params.record_s
            wall_due = t_start = time.monotonic()
            t = 0.0
            while t < self.duration - 1e-9 and not self.stopped.is_set():
                await self._apply_writes()
                t = min(t + step, self.duration)
                self.plant.run_until(t)
                await self._publish(self.plant.pop_product_samples())
                if round(t / step) % _LIVE_EVERY == 0:
                    await self._publish_live()
                now = dt.datetime.now(dt.UTC)  # when the line was at t: clients extrapolate
                await self._nodes["PlantTime"].write_value(ua.DataValue(
                    ua.Variant(t, ua.VariantType.Double), SourceTimestamp=now,
                    ServerTimestamp=now))
                # never faster than `speed`: a plant that fell behind (a busy host) goes on at
                # its pace from where it is instead of sprinting to catch up (a sprint would
                # squeeze the clients' lead times)
                wall_due += step / self.config.speed
                lag = time.monotonic() - wall_due
                if lag > 0:
                    self.report.max_lag_s = max(self.report.max_lag_s, lag * self.config.speed)
                    self.report.lag_total_s += lag * self.config.speed
                    wall_due = time.monotonic()
                await asyncio.sleep(max(0.0, -lag))
            await self._nodes["Running"].write_value(False)
            self._finish(time.monotonic() - t_start)
            log.info("PLC: line stopped at %.1f s: %d writes (%d late, %d wrong, %d refused)",
                     self.plant.time_s, self.report.writes, self.report.late_writes,
                     self.report.wrong_writes, self.report.refused_writes)
            self.finished.set()
            await self.stopped.wait()
        return self.report

    async def _wait_for_subscriber(self, server) -> None:
        """Until some session monitors every stage object for events (the line starts when
        its supervisor listens)."""
        want = {self._nodes[f"Stage{k}.ProductsPassed"].nodeid.Identifier.rsplit(".", 1)[0]
                for k in self._events}
        log.info("PLC: line waits for a client subscribed to %s", sorted(want))
        while not self.stopped.is_set():
            seen = set()
            for sub in server.iserver.subscription_service.subscriptions.values():
                seen |= {getattr(n, "Identifier", None) for n in
                         sub.monitored_item_srv._monitored_events}
            if want <= seen:
                return
            await asyncio.sleep(0.05)

    def _finish(self, wall_s: float) -> None:
        rows = complete_products(self._samples)
        self.report.plant_time_s = self.plant.time_s
        self.report.products = rows
        if rows:
            self.report.summary = TrialOutcome(self.plant.trial, "plc", rows,
                                               self.plant.recording(), wall_s).summary()

    def stop(self) -> None:
        self.stopped.set()


async def _event_type(server, nid, name: str, fields):
    """A BaseEventType subtype with string node ids (``<name>``, ``<name>.<field>``)."""
    from asyncua import ua

    base = server.get_node(ua.NodeId(ua.ObjectIds.BaseEventType))
    etype = await base.add_object_type(nid(name), name)
    for fname, vt in fields:
        prop = await etype.add_property(nid(f"{name}.{fname}"), fname, ua.get_default_value(vt),
                                        varianttype=vt)
        await prop.set_modelling_rule(True)
    return etype


async def _engineering(node, unit: str, rng, description: str) -> None:
    """The OPC UA engineering-unit properties of an analog item: EngineeringUnits and
    EURange (the schema's unit and range)."""
    from asyncua import ua

    eu = ua.EUInformation()
    eu.NamespaceUri = "http://www.opcfoundation.org/UA/units/un/cefact"
    eu.UnitId = -1
    eu.DisplayName = ua.LocalizedText(unit)
    eu.Description = ua.LocalizedText(unit)
    await node.add_property(ua.NodeId(f"{node.nodeid.Identifier}.EngineeringUnits",
                                      node.nodeid.NamespaceIndex), "EngineeringUnits", eu)
    if rng is not None:
        await node.add_property(ua.NodeId(f"{node.nodeid.Identifier}.EURange",
                                          node.nodeid.NamespaceIndex), "EURange",
                                ua.Range(Low=float(rng[0]), High=float(rng[1])))
    await node.write_attribute(ua.AttributeIds.Description,
                               ua.DataValue(ua.Variant(ua.LocalizedText(description))))


def _within(v, bounds) -> bool:
    return isinstance(v, float) and math.isfinite(v) and bounds[0] <= v <= bounds[1]


def _endpoint_host(endpoint: str) -> str:
    from urllib.parse import urlparse

    return urlparse(endpoint).hostname or socket.gethostname()
