"""Split deployment over MQTT: the FC on one host, one agent per companion computer.

:func:`run_fc` (``fleet fc``) runs the fulfilment centre over an :class:`MqttBus` with a
persistent session and keeps its orders in SQLite (:class:`OrderStore`); :func:`run_agent`
(``fleet agent``) runs one UAV's bidding agent over MQTT with its vehicle over MAVLink.

What a restarted FC resumes from its store (see ``docs/deployment.md``):

- the sim clock: the wall-clock origin (``time.time`` at sim time 0) and the speedup are
  kept in the store's meta, so sim time keeps running while the FC is down and a restart
  continues on the same time line as the agents;
- every order (records, queue, allocations, history), the index of the next seeded order
  (orders that arrived while it was down are revealed at once, none twice), the next id
  of a submitted order, the request ids already taken and the read position in the orders
  file;
- task ids: a new incarnation numbers its tasks above every id the old one may have used,
  so a stale bid held by the broker never counts in a new auction.

Time base: reports carry the agent's ``time_s``. Each agent aligns its clock with the FC's
sim time from the announcements it hears (a task's ``time_s`` is the FC's sim time when it
was sent, so ``task.time_s - local now`` bounds the offset from below; the largest bound
seen is kept), so reports published while the FC was down keep the moment they happened.

Robustness the split adds on top of :class:`FcService` (QoS 1 is at least once, and a
process may die between two messages):

- duplicate reports (same order, UAV, outcome and time) are dropped, and a re-queueing
  report from a UAV that no longer holds the order is ignored, so a redelivered message
  never re-queues an order another UAV is flying;
- an order is taken back (``released``) when the UAV it was awarded to answers a *later*
  task: the UAV never took the award (lost while the FC or the broker restarted, or
  refused by the agent), and all its reports for earlier missions came before that bid;
- submitted orders with a ``request_id`` are taken once, however often they arrive.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import time
from collections import deque
from pathlib import Path
from typing import Any

from fleet_controller._exceptions import ConfigError
from fleet_controller.agent import UavState
from fleet_controller.clock import ScaledClock
from fleet_controller.config import SimConfig
from fleet_controller.fc import FulfilmentCentre
from fleet_controller.live import LiveConfig, LiveRun, _bring_home, _metrics
from fleet_controller.messages import (
    Bid,
    DeliveryReport,
    OrderRejected,
    OrderRequest,
    TaskAnnouncement,
    UavStatus,
)
from fleet_controller.mqtt import MqttBus, parse_mqtt_url
from fleet_controller.runtime import AgentService, FcService
from fleet_controller.sim import build_agents, fleet_soh, order_schedule
from fleet_controller.store import OrderStore, validate_order_request

__all__ = ["SplitAgentService", "SplitFcService", "fc_client_id", "run_agent", "run_fc"]

log = logging.getLogger("fleet_controller.split")

#: Task ids are reserved in blocks of this size in the store: a restarted FC starts above
#: the block its predecessor was using.
TASK_ID_BLOCK = 100_000
_REQUEUEING = frozenset({"returned", "released", "lost"})


def fc_client_id(prefix: str) -> str:
    """The FC's fixed MQTT client id (its persistent session) for a topic prefix."""
    return f"{prefix.replace('/', '-')}-fc"


def agent_client_id(prefix: str, uav_id: int) -> str:
    """Agent ``uav_id``'s fixed MQTT client id."""
    return f"{prefix.replace('/', '-')}-agent-{uav_id}"


# =============================================================================== the FC


class _FcBus(MqttBus):
    """The FC's bus: payloads on ``orders/submit`` that do not decode are kept for rejection.

    :class:`MqttBus` drops a message that does not decode; a submitted order that is
    invalid must be answered with an :class:`OrderRejected` instead.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.bad_orders: asyncio.Queue[bytes] = asyncio.Queue()
        self._submit_topic = f"{self.prefix}/orders/submit"

    def _decode(self, topic: str, payload: Any) -> Any:
        msg = super()._decode(topic, payload)
        if msg is None and topic == self._submit_topic:
            self.bad_orders.put_nowait(bytes(payload))
        return msg


class _StoreWithExtras:
    """An :class:`OrderStore` whose next ``add`` also writes a request id and meta entries.

    :meth:`FcService.submit` stores the order and ``next_submitted_id`` in two commits and
    without the request id; through this wrapper the order, its request id, the next id
    and (for the orders file) the read position are one commit.
    """

    def __init__(self, store: OrderStore) -> None:
        self._store = store
        self.pending: tuple[str, dict[str, Any]] = ("", {})

    def __getattr__(self, name: str) -> Any:
        return getattr(self._store, name)

    def add(self, order: Any, source: str = "generated", **kw: Any) -> bool:
        if source == "submitted":
            rid, meta = self.pending
            self.pending = ("", {})
            kw["request_id"] = rid
            kw["meta"] = {**meta, "next_submitted_id": order.order_id + 1}
        return self._store.add(order, source, **kw)


class SplitFcService(FcService):
    """:class:`FcService` for a bus with at-least-once delivery and a restartable FC.

    See the module docstring for what it adds; everything else is :class:`FcService`.
    """

    def __init__(self, *args: Any, first_task_id: int = 1, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.request_ids: dict[str, int] = {}
        self.duplicates_dropped = 0
        self.reclaimed = 0
        #: order id -> (UAV, task id of its award); restored ones count from before this run
        self._awarded: dict[int, tuple[int, int]] = {}
        self._first_task_id = first_task_id
        self._task_ids_reserved = first_task_id  # ids below this may be in use (stored)
        self.fc._next_task_id = max(self.fc._next_task_id, first_task_id)
        store = self.store
        for rec in self.fc.records.values():
            if rec.status in ("allocated", "reserved") and rec.uav_id is not None:
                self._awarded[rec.order.order_id] = (rec.uav_id, first_task_id - 1)
        if store is not None:
            for s in store.load():
                if s.source != "submitted":
                    continue
                if s.request_id:
                    self.request_ids[s.request_id] = s.order.order_id
                self.next_submitted_id = max(self.next_submitted_id, s.order.order_id + 1)
            self.store = _StoreWithExtras(store)

    # -- persistence: the whole record, history included (restart dedupe reads it) --------

    def _persist(self, order_id: int) -> None:
        if self.store is not None:
            self.store.save(self.fc.records[order_id])

    def _reserve_task_ids(self) -> None:
        if self.store is not None and self.fc._next_task_id >= self._task_ids_reserved:
            self._task_ids_reserved = self.fc._next_task_id + TASK_ID_BLOCK
            self.store.set_meta("task_id_floor", self._task_ids_reserved)

    # -- orders ---------------------------------------------------------------------------

    async def reject(self, reason: str, raw: dict[str, Any]) -> None:
        """Refuse a submitted order: count it and publish an :class:`OrderRejected`."""
        self.stats.rejected_orders += 1
        log.warning("order rejected: %s (%r)", reason, raw)
        rid = raw.get("request_id", "")
        await self.bus.publish(
            OrderRejected(
                reason=reason, request=raw, request_id=rid if isinstance(rid, str) else ""
            )
        )

    async def submit(
        self, request: OrderRequest | dict[str, Any], meta: dict[str, Any] | None = None
    ) -> int | None:
        """As :meth:`FcService.submit`; a ``request_id`` already taken is not taken again.

        ``meta`` entries are committed with the order (e.g. the orders file position).
        """
        raw = request.to_dict() if isinstance(request, OrderRequest) else dict(request)
        rid = raw.get("request_id", "")
        if isinstance(rid, str) and rid in self.request_ids:
            log.info("order request %r already taken as order %d", rid, self.request_ids[rid])
            if meta and self.store is not None:
                for k, v in meta.items():
                    self.store.set_meta(k, v)
            return self.request_ids[rid]
        if isinstance(self.store, _StoreWithExtras):
            self.store.pending = (rid if isinstance(rid, str) else "", dict(meta or {}))
        oid = await super().submit(request)
        if isinstance(self.store, _StoreWithExtras):
            self.store.pending = ("", {})
        if oid is not None and isinstance(rid, str) and rid:
            self.request_ids[rid] = oid
        return oid

    async def submit_raw(self, data: Any, meta: dict[str, Any] | None = None) -> int | None:
        """Check a payload (JSON text or dict) and submit it, or reject it with a reason."""
        req = validate_order_request(
            data,
            distance_range_m=self.distance_range_m,
            mass_range_kg=self.mass_range_kg,
        )
        if isinstance(req, str):
            raw = data if isinstance(data, dict) else _raw_payload(data)
            await self.reject(req, raw)
            if meta and self.store is not None:
                for k, v in meta.items():
                    self.store.set_meta(k, v)
            return None
        return await self.submit(req, meta)

    # -- reports and bids -----------------------------------------------------------------

    def _on_report(self, r: DeliveryReport) -> None:
        rec = self.fc.records.get(r.order_id)
        if rec is not None:
            uav = r.uav_id if r.outcome in ("delivered", "aborted") else -1
            if (r.time_s, r.outcome, uav) in {tuple(h) for h in rec.history}:
                self.duplicates_dropped += 1
                return
            if r.outcome in _REQUEUEING and rec.status != "queued" and rec.uav_id != r.uav_id:
                log.warning("ignored %r: order %d is with UAV %s", r, r.order_id, rec.uav_id)
                self.duplicates_dropped += 1
                return
        if r.outcome in _REQUEUEING or r.outcome == "delivered":
            self._awarded.pop(r.order_id, None)
        super()._on_report(r)

    def _on_bid(self, bid: Bid) -> None:
        for oid, (uav, task_id) in list(self._awarded.items()):
            if uav != bid.uav_id or bid.task_id <= task_id:
                continue
            del self._awarded[oid]
            rec = self.fc.records[oid]
            if rec.status in ("allocated", "reserved") and rec.uav_id == uav:
                log.warning("UAV %d answers task %d: it never took order %d; re-queued",
                            uav, bid.task_id, oid)  # fmt: skip
                self.reclaimed += 1
                self.fc.requeue(oid, self.clock.now(), reason="released")
                self._persist(oid)
        super()._on_bid(bid)

    async def _run_auction(self, task: TaskAnnouncement, avail: list[int]) -> None:
        self._reserve_task_ids()
        await super()._run_auction(task, avail)
        rec = self.fc.records[task.order_id]
        if rec.status in ("allocated", "reserved") and rec.uav_id is not None:
            self._awarded[task.order_id] = (rec.uav_id, task.task_id)


def _raw_payload(data: Any) -> dict[str, Any]:
    if isinstance(data, bytes | bytearray):
        data = data.decode("utf-8", "replace")
    try:
        value = json.loads(data) if isinstance(data, str) else data
    except ValueError:
        return {"payload": str(data)[:200]}
    return value if isinstance(value, dict) else {"payload": value}


async def _reject_bad_mqtt_orders(bus: _FcBus, fc: SplitFcService) -> None:
    while True:
        await fc.submit_raw(await bus.bad_orders.get())


async def watch_orders_file(path: Path, fc: SplitFcService, *, poll_s: float = 0.2) -> None:
    """Tail a JSON lines file of orders, resuming at the position kept in the store.

    Each complete line is one order (see :func:`validate_order_request`); a line without
    a ``request_id`` gets ``file:<byte offset>`` so a line is never taken twice.
    """
    store = fc.store
    pos = int(store.get_meta("orders_file_pos", 0)) if store is not None else 0
    while True:
        if path.exists():
            if path.stat().st_size < pos:  # truncated or replaced: start over
                pos = 0
            with path.open("rb") as f:
                f.seek(pos)
                for line in f:
                    if not line.endswith(b"\n"):
                        break
                    start, pos = pos, pos + len(line)
                    meta = {"orders_file_pos": pos}
                    if not line.strip():
                        continue
                    data: Any = line
                    with contextlib.suppress(ValueError):
                        data = json.loads(line)
                    if isinstance(data, dict) and "request_id" not in data:
                        data["request_id"] = f"file:{start}"
                    await fc.submit_raw(data, meta)
        await asyncio.sleep(poll_s)


def _restore_clock(store: OrderStore | None, config: LiveConfig, speedup: float | None) -> Any:
    """``(origin, speedup, resumed)``; checks a resumed store was made by the same run."""
    run_meta = {"config": config.sim.to_dict(), "hours": config.hours}
    run_meta = json.loads(json.dumps(run_meta))
    if store is None or store.get_meta("origin_wall") is None:
        origin, speed = time.time(), 1.0 if speedup is None else speedup
        if store is not None:
            for k, v in {**run_meta, "speedup": speed, "origin_wall": origin}.items():
                store.set_meta(k, v)
        return origin, speed, False
    for key, value in run_meta.items():
        stored = store.get_meta(key)
        if stored != value:
            diff = value
            if isinstance(value, dict) and isinstance(stored, dict):
                diff = {k: v for k, v in value.items() if stored.get(k) != v}
            raise ConfigError(
                f"the store {store.path!s} belongs to another run: {key} differs ({diff!r}); "
                "use the same flags or a new --store"
            )
    speed = float(store.get_meta("speedup"))
    if speedup is not None and speedup != speed:
        raise ConfigError(f"--speedup {speedup:g} differs from the stored run's {speed:g}")
    return float(store.get_meta("origin_wall")), speed, True


async def run_fc(
    config: LiveConfig,
    *,
    mqtt_url: str,
    speedup: float | None = None,
    client_id: str | None = None,
    stop: asyncio.Event | None = None,
    uav_timeout_s: float = 5.0,
    on_start: Any = None,
) -> dict[str, Any]:
    """Run the FC over MQTT until the horizon (or ``stop``); return the run's metrics.

    ``config.store_path`` and ``config.orders_file`` are used as in ``fleet run``;
    ``speedup`` None means the stored run's (or 1 for a new one).
    """
    sim = config.sim
    stop = stop or asyncio.Event()
    wall0 = time.perf_counter()
    url = parse_mqtt_url(mqtt_url)
    with contextlib.ExitStack() as closing:
        store = None
        if config.store_path:
            store = OrderStore(config.store_path)
            closing.callback(store.close)
        origin, speed, resumed = _restore_clock(store, config, speedup)
        config = dataclasses.replace(config, speedup=speed)
        clock = ScaledClock(speed, origin=origin, time_fn=time.time)
        fc_core = FulfilmentCentre(sim.parsed_strategy.rule, advert_period_s=sim.advert_period_s)
        first_task = 1
        if store is not None:
            restored = store.restore_into(fc_core)
            first_task = int(store.get_meta("task_id_floor", 1))
            if resumed:
                log.warning("resumed %d orders at sim %.0f s", restored, clock.now())
        bus = _FcBus(
            mqtt_url,
            client_id=client_id or fc_client_id(url.prefix),
            persistent_session=True,
        )
        async with bus:
            # Subscribed (SUBACK) before anything runs: from here on the broker keeps what
            # is sent to the FC, and what arrives before the listener is held for it.
            async with bus.subscribe(Bid, DeliveryReport, UavStatus, OrderRequest):
                pass
            fc = SplitFcService(
                fc_core,
                bus,
                clock,
                schedule=order_schedule(sim),
                horizon_s=config.horizon_s,
                store=store,
                bid_window_s=config.bid_window_s,
                uav_timeout_s=uav_timeout_s,
                mass_range_kg=(sim.mass_min_kg, sim.mass_max_kg),
                distance_range_m=(sim.distance_min_m, sim.distance_max_m),
                first_task_id=first_task,
            )
            run = LiveRun(config, clock=clock, fc=fc, bus=bus)
            if on_start is not None:
                on_start(run)
            async with asyncio.TaskGroup() as tg:
                fc_task = tg.create_task(fc.run(), name="fleet[fc].service")
                extra = [
                    tg.create_task(_reject_bad_mqtt_orders(bus, fc), name="fleet[fc].rejects"),
                    tg.create_task(stop.wait(), name="fleet[fc].stop"),
                ]
                if config.orders_file:
                    extra.append(
                        tg.create_task(
                            watch_orders_file(Path(config.orders_file), fc),
                            name="fleet[fc].orders_file",
                        )
                    )
                await asyncio.wait([fc_task, extra[1]], return_when=asyncio.FIRST_COMPLETED)
                run.stopped_early = not fc_task.done()
                for t in (fc_task, *extra):
                    t.cancel()
            end_sim = min(clock.now(), config.horizon_s)
            metrics = fc_metrics(run, end_sim, time.perf_counter() - wall0)
    return metrics


def fc_metrics(run: LiveRun, end_sim_s: float, wall_s: float) -> dict[str, Any]:
    """The ``fleet run`` record, with per-UAV counts from the FC's order history."""
    fc = run.fc
    assert isinstance(fc, SplitFcService)
    m = _metrics(run, end_sim_s, wall_s)
    soh = m["config"]["soh"]
    counts = {u: {"delivered": 0, "aborted": 0} for u in range(len(soh))}
    for rec in fc.fc.records.values():
        for _, event, uav in rec.history:
            if event in ("delivered", "aborted") and uav in counts:
                counts[uav][event] += 1
    states = {u: st.state for u, (st, _) in fc.status.items()}
    m["uavs"] = [
        {"uav_id": u, "soh": soh[u], **c, "state": states.get(u, "unknown")}
        for u, c in counts.items()
    ]
    m["airborne_at_end"] = sorted(
        u for u, s in states.items() if s in (UavState.DELIVER.value, UavState.RETURN.value)
    )
    m["stopped_early"] = run.stopped_early
    m["rejected_orders"] = fc.stats.rejected_orders
    m["awards"] = fc.stats.awards
    m["reclaimed"] = fc.reclaimed
    return m


# =============================================================================== agents


class SplitAgentService(AgentService):
    """:class:`AgentService` whose clock follows the FC's sim time (see the module doc)."""

    def __init__(self, *args: Any, resync_wall_s: float = 30.0, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.resync_wall_s = resync_wall_s
        self.synced = False
        self.recent_reports: deque[DeliveryReport] = deque(maxlen=8)
        self._last_task_id: int | None = None

    def sync_clock(self, fc_time_s: float) -> None:
        """Align the clock with an FC sim time seen now (only while waiting at the FC)."""
        if self.agent.state is not UavState.WAIT or not isinstance(self.clock, ScaledClock):
            return
        delta = fc_time_s - self.clock.now()
        if self.synced and -self.resync_wall_s * self.clock.speedup < delta <= 0:
            return  # the latency: the FC's clock is not behind ours
        self.clock.offset_s += delta
        if math.isfinite(self._offset):  # the vehicle-time mapping moves with the clock
            self._offset += delta
        self.synced = True

    async def _report(self, order_id: int, outcome: str, t: float) -> None:
        self.recent_reports.append(
            DeliveryReport(order_id=order_id, uav_id=self.uav_id, outcome=outcome, time_s=t)
        )
        await super()._report(order_id, outcome, t)

    async def _answer(self, task: TaskAnnouncement) -> None:
        # A gap in the task ids means a new FC incarnation or messages lost with a broker:
        # the FC may have missed our last reports (received but not yet processed when it
        # was killed). Sending them again before the answer lets it see them before the
        # bid that would make it take back an order we did fly; it drops duplicates.
        if self._last_task_id is None or task.task_id != self._last_task_id + 1:
            for r in self.recent_reports:
                await self.bus.publish(r)
        self._last_task_id = task.task_id
        self.sync_clock(task.time_s)
        await super()._answer(task)


async def _report_unfinished(service: AgentService) -> None:
    """After a stop: hand back an order the UAV holds and has not reported."""
    agent, order = service.agent, service.current_order
    if order is None:
        return
    a = agent.attempt
    if agent.state is UavState.PREPARE:
        outcome = "released"
    elif agent.state is UavState.DELIVER or (a is not None and a.outcome == "aborted"):
        outcome = "returned"
    else:
        return
    await service._report(order, outcome, service.clock.now())


async def run_agent(
    config: LiveConfig,
    *,
    uav_id: int,
    mavlink_url: str,
    mqtt_url: str,
    sysid: int | None = None,
    client_id: str | None = None,
    stop: asyncio.Event | None = None,
    on_start: Any = None,
) -> dict[str, Any]:
    """Run UAV ``uav_id``'s agent until ``stop``; bring the vehicle home; return counts."""
    from fleet_controller.mavlink import MavlinkLink

    sim = config.sim
    if isinstance(uav_id, bool) or not isinstance(uav_id, int) or not 0 <= uav_id < sim.uavs:
        raise ConfigError(f"--uav-id must be in 0..{sim.uavs - 1} (--uavs {sim.uavs}), "
                          f"got {uav_id!r}")  # fmt: skip
    url = parse_mqtt_url(mqtt_url)
    agent = build_agents(sim, fleet_soh(sim))[uav_id]
    stop = stop or asyncio.Event()
    state_path = None
    if config.state_dir:
        state_path = Path(config.state_dir) / f"uav-{uav_id:02d}.json"
    async with contextlib.AsyncExitStack() as stack:
        link = await stack.enter_async_context(MavlinkLink(mavlink_url))
        v = await link.vehicle(sysid, timeout_s=30.0, uav_id=uav_id)
        vehicle = await stack.enter_async_context(v)
        await vehicle.wait_ready(timeout_s=60.0)
        bus = MqttBus(
            mqtt_url,
            client_id=client_id or agent_client_id(url.prefix, uav_id),
            persistent_session=True,
        )
        await stack.enter_async_context(bus)
        clock = ScaledClock(config.speedup, time_fn=time.time)
        service = SplitAgentService(
            agent,
            vehicle,
            bus,
            clock,
            cruise_alt_m=config.cruise_alt_m,
            delivery_radius_m=sim.delivery_radius_m,
            state_path=state_path,
        )
        run = LiveRun(config, clock=clock, agents=[service], bus=bus)
        if on_start is not None:
            on_start(run)
        task = asyncio.create_task(service.run(), name=f"fleet[uav-{uav_id:02d}].agent")
        stopper = asyncio.create_task(stop.wait(), name=f"fleet[uav-{uav_id:02d}].stop")
        try:
            await asyncio.wait([task, stopper], return_when=asyncio.FIRST_COMPLETED)
        finally:
            stopper.cancel()
            task.cancel()
            await asyncio.gather(task, stopper, return_exceptions=True)
        if task.done() and not task.cancelled() and task.exception() is not None:
            raise task.exception()  # type: ignore[misc]
        await _bring_home(run)
        await _report_unfinished(service)
    return {
        "uav_id": uav_id,
        "delivered": agent.delivered_count,
        "aborted": agent.aborted_count,
        "state": agent.state.value,
        "airborne_at_end": run.airborne_at_end,
    }


def live_config(sim: SimConfig, **kw: Any) -> LiveConfig:
    """A :class:`LiveConfig` from the split commands' options (``None`` = default)."""
    fields = {f.name for f in dataclasses.fields(LiveConfig)}
    return LiveConfig(sim=sim, **{k: v for k, v in kw.items() if k in fields and v is not None})
