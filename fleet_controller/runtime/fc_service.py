"""The fulfilment centre in the loop (:class:`FcService`).

It drives the same sans-I/O :class:`~fleet_controller.core.fc.FulfilmentCentre` as the fast
simulator; what is here is only I/O: the bus, the clock and the order store. It reveals
orders as they arrive, advertises one task per 2-s slot of sim time while some UAV is
available (rule (i)), collects bids until every available UAV has answered (or the bid
window closes), resolves the auction with the core and publishes the award. Only the FC
awards, so a lost bid can never make two UAVs take the same order.

Its books stay right whatever arrives. The bus delivers at least once, so a message may
come twice, late or out of order, and any client with a broker account may send anything:

- Only the UAVs of the ``roster`` (the configured fleet) are heard; a bid, report or status
  from any other id is dropped.
- A report counts only from the UAV that holds the order and only for the state the order
  is in: ``delivered`` once (never after an abort of the same attempt), ``aborted`` once per
  attempt, ``returned``/``released`` only while the UAV holds the order. Each accepted
  report is in the order's history, so a redelivered one changes nothing; a ``lost``
  report counts once (its key is kept in the store).
- A submitted order with a ``request_id`` is taken once, however often it arrives.
- Task ids keep growing across restarts: blocks of :data:`TASK_ID_BLOCK` ids are reserved in
  the store, and a new incarnation starts above the last block.
- Another FC on the same bus (two ``fleet fc`` on one MQTT prefix, which would split the
  fleet's bids and counts) is noticed: over MQTT an FC starts its task ids at a random
  block (``first_task_id``), hears its own announcements, and one with an id it never
  issued is counted (``dropped["other_fc"]`` in the metrics) and logged as an error. It
  is not a reason to stop: the FC goes on as before.
- An award that was never taken is reclaimed: the UAV it went to answers a *later* task
  (it never took the award: lost while the FC or the broker restarted, or refused).
- A UAV that holds an order and has been silent past the mission's deadline
  (:func:`~fleet_controller.core.fc.mission_bound_s` from the award) is marked missing and
  its order goes back to the queue. If it comes back it is taken in again; its late
  ``delivered`` for that order counts only while nobody else holds the order, any other
  late report is dropped.
- The run ends at the horizon: a report stamped later is dropped (``after_horizon``), one
  stamped earlier that is still on its way is taken for ``drain_s`` wall seconds more.
- The counters (aborted, lost, awards, reclaimed, rejected orders, dropped input) come from
  the store after a restart.

Everything dropped is counted by reason in :attr:`FcStats.dropped` and logged (the 1st,
10th, 100th, ... of each reason); no message can stop the service.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import secrets
from collections import Counter
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

import energy
from fleet_controller.core.errors import BusError, ConfigError
from fleet_controller.core.fc import FulfilmentCentre, OrderRecord, OrderStatus, mission_bound_s
from fleet_controller.core.messages import (
    MAX_ID,
    Award,
    Bid,
    BidKind,
    DeliveryReport,
    InvalidMessage,
    Offer,
    OfferRequest,
    OrderRejected,
    OrderRequest,
    Outcome,
    TaskAnnouncement,
    UavState,
    UavStatus,
    echo_of,
    parse_order_request,
)
from fleet_controller.core.orders import Order
from fleet_controller.core.region import flight_out_s, offer_s
from fleet_controller.core.validation import (
    MAX_PAYLOAD_BYTES,
    BadInput,
    check_int,
    loads_json,
    log_worthy,
)
from fleet_controller.runtime.clock import Clock
from fleet_controller.transports.bus import Bus

__all__ = ["FC_INPUTS", "TASK_ID_BLOCK", "FcService", "FcStats", "Holding", "random_first_task_id"]

log = logging.getLogger("fleet_controller.runtime")

#: Task ids are reserved in blocks of this size in the store: a restarted FC starts above
#: the block its predecessor was using, so a stale bid never counts in a new auction.
TASK_ID_BLOCK: Final = 100_000
#: Id of the first order submitted while running (seeded orders count from 0).
FIRST_SUBMITTED_ID: Final = 10_000_000
#: What the FC subscribes to (its own announcements too: to notice another FC on the bus).
FC_INPUTS: Final = (
    Bid,
    DeliveryReport,
    UavStatus,
    OrderRequest,
    TaskAnnouncement,
    InvalidMessage,
)
#: How long (sim s) a reservation may be held past its forecast before the UAV gives it back.
RESERVATION_GRACE_S: Final = 60.0


def random_first_task_id() -> int:
    """A random multiple of :data:`TASK_ID_BLOCK` in ``[1, MAX_ID // 2]``: where the task ids
    of an FC on a shared bus start, so that two FCs on one prefix announce different ids
    (the upper half of the id range is left for growth: 10^9 tasks)."""
    return (1 + secrets.randbelow(MAX_ID // 2 // TASK_ID_BLOCK)) * TASK_ID_BLOCK


_HELD = (OrderStatus.ALLOCATED, OrderStatus.RESERVED)
_TAKEN_BACK = frozenset({"reclaimed", "missing"})  # the FC's own requeue events
_UAV_TERMINAL = frozenset({"delivered", "returned", "released", "lost"})


@dataclass(slots=True)
class FcStats:
    """What the FC counted (its part of the run's metrics)."""

    aborted: int = 0
    lost: int = 0
    announced: int = 0
    awards: int = 0
    rejected_orders: int = 0
    reclaimed: int = 0  #: orders taken back from a UAV (award never taken, or UAV missing)
    withdrawn: list[tuple[float, int, str]] = field(default_factory=list)
    late_slots: int = 0
    #: input refused, by reason (InvalidMessage codes, ``unknown_uav``, ``not_holder``, ...)
    dropped: Counter[str] = field(default_factory=Counter)
    #: missions that failed (not for lack of energy), by ``phase:reason``
    mission_failures: Counter[str] = field(default_factory=Counter)


@dataclass(slots=True)
class Holding:
    """An order awarded to a UAV, as the FC watches it."""

    order_id: int
    uav_id: int
    task_id: int  #: the award's task (restored holdings: below this run's first task)
    awarded_s: float  #: sim time of the award
    deadline_s: float  #: the mission is over by then (sim s), however it went


class FcService:
    """The fulfilment centre in the loop.

    Parameters
    ----------
    fc : FulfilmentCentre
        The core (queue rules, winner rule).
    bus : Bus
        Where tasks, bids, awards, reports and statuses travel.
    clock : Clock
        Sim time; wall-clock durations below are converted with ``clock.speedup``.
    schedule : (arrival_s, distance_m, mass_kg, bearing_deg) arrays
        The generated orders (:func:`fleet_controller.core.scenario.order_schedule`).
    horizon_s : float
        End of the operation period (sim s).
    store : OrderStore, optional
        SQLite persistence of every order change (:mod:`fleet_controller.transports.store`);
        the FC restores its orders, counters and positions from it.
    roster : collection of int, optional
        The UAV ids of the fleet; messages from any other id are dropped. None: any id.
    bid_window_s : float, default 0.5
        Wall-clock time to wait for missing answers before resolving an auction.
    uav_timeout_s : float, default 5
        Wall-clock silence after which a UAV is withdrawn from auctions.
    mass_range_kg, distance_range_m : (min, max), optional
        Submitted orders outside these (inclusive) ranges are rejected.
    home : (lat, lon), optional
        Where the FC is: orders that give their customer as ``lat_deg``/``lon_deg`` are
        placed from it (without it they are rejected, ``no_home``).
    energy_params : EnergyParams
        For the missions' deadlines (:func:`~fleet_controller.core.fc.mission_bound_s`).
    mission_factor, mission_extra_s : float
        The deadline's margin: ``factor`` times the longest flight, plus ``extra_s``.
    drain_s : float, default 0.5
        Wall seconds the FC still takes input after the horizon: the reports of what
        happened before it that were on their way (no new task is announced).
    first_task_id : int, optional
        Where a new FC's task ids start (:func:`random_first_task_id` over a shared bus);
        a restarted one goes on from its store. Default: 1.
    delivery_radius_m : float, default 0
        How far short of the customer a delivery ends (for :meth:`offer`'s flight out).

    With ``--routing auction`` the schedule starts empty: a router asks the FC for an
    :meth:`offer` when an order arrives, and gives it the orders it wins
    (:meth:`take_order`).
    """

    def __init__(
        self,
        fc: FulfilmentCentre,
        bus: Bus,
        clock: Clock,
        *,
        schedule: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        horizon_s: float,
        store: Any = None,
        roster: Collection[int] | None = None,
        bid_window_s: float = 0.5,
        uav_timeout_s: float = 5.0,
        mass_range_kg: tuple[float, float] | None = None,
        distance_range_m: tuple[float, float] | None = None,
        home: tuple[float, ...] | None = None,
        energy_params: energy.EnergyParams = energy.DEFAULT_PARAMS,
        mission_factor: float = 1.5,
        mission_extra_s: float = 300.0,
        drain_s: float = 0.5,
        first_task_id: int | None = None,
        delivery_radius_m: float = 0.0,
    ) -> None:
        self.fc = fc
        self.delivery_radius_m = float(delivery_radius_m)
        self.bus = bus
        self.clock = clock
        self.arrival, self.dist, self.mass, self.bearing = schedule
        self.horizon_s = horizon_s
        self.store = store
        self.roster = None if roster is None else frozenset(roster)
        self.bid_window_s = bid_window_s
        self.uav_timeout_s = uav_timeout_s
        self.mass_range_kg = mass_range_kg
        self.distance_range_m = distance_range_m
        self.home = None if home is None else (float(home[0]), float(home[1]))
        self.energy_params = energy_params
        self.mission_factor = mission_factor
        self.mission_extra_s = mission_extra_s
        self.drain_s = drain_s
        self.stats = FcStats()
        self.next_generated = 0
        self.next_submitted_id = FIRST_SUBMITTED_ID
        #: the latest status of each UAV and when (FC sim s) it came; a missing UAV's
        #: entry says ``state=missing`` (the dashboard's view of the fleet)
        self.status: dict[int, tuple[UavStatus, float]] = {}
        #: when (FC sim s) each UAV was last heard (status, bid or report)
        self.heard_s: dict[int, float] = {}
        #: UAVs silent past their mission's deadline (or idle and silent for longer than
        #: any mission could last)
        self.missing: set[int] = set()
        #: orders awarded and not yet back, by order id
        self.holdings: dict[int, Holding] = {}
        #: request id -> order id of every submitted order
        self.request_ids: dict[str, int] = {}
        #: read position in the orders file (kept in the store's meta too)
        self.orders_file_pos = 0
        self.orders_file_skip = False  # inside an over-long line that was rejected
        self.ready = asyncio.Event()  #: subscribed: what is published from now on arrives
        self.done = asyncio.Event()  #: the horizon was reached
        self._busy: dict[int, int] = {}  # UAV -> order awarded, status not caught up yet
        self._lost_reports: set[tuple[int, int, float]] = set()
        self._auction: tuple[TaskAnnouncement, set[int], list[Bid], asyncio.Event] | None = None
        self._started_s = clock.now()
        self._idle_missing_s = mission_bound_s(
            math.inf, params=energy_params, factor=mission_factor, extra_s=mission_extra_s
        )
        #: where this FC's task ids started (its first incarnation's first id)
        self.task_id_origin = self.fc.next_task_id
        self._restore()
        if first_task_id is not None and "task_id_origin" not in self._meta:
            try:
                check_int("first_task_id", first_task_id, lo=1, hi=MAX_ID // 2)
            except ValueError as exc:
                raise ConfigError(f"FcService: {exc}") from None
            if first_task_id > self.fc.next_task_id:
                self.fc.next_task_id = first_task_id
            self.task_id_origin = first_task_id
            if self.store is not None:
                self.store.write_meta({"task_id_origin": first_task_id})
        self._first_task_id = self.fc.next_task_id
        self._task_ids_reserved = self._first_task_id
        self._announced = False  # this incarnation has announced a task

    # -- restart ----------------------------------------------------------------------

    def _restore(self) -> None:
        store = self.store
        self._meta: dict[str, Any] = {}
        if store is not None:
            store.restore_into(self.fc)
            self._meta = meta = store.meta()
            self.task_id_origin = int(meta.get("task_id_origin", self.task_id_origin))
            self.next_generated = int(meta.get("next_generated", 0))
            self.next_submitted_id = int(meta.get("next_submitted_id", FIRST_SUBMITTED_ID))
            floor = int(meta.get("task_id_floor", 1))
            if floor > self.fc.next_task_id:
                self.fc.next_task_id = floor
            self._lost_reports = {
                (int(u), int(o), float(t)) for u, o, t in meta.get("lost_reports", [])
            }
            self.stats.rejected_orders = int(meta.get("rejected_orders", 0))
            self.stats.dropped.update({str(k): int(v) for k, v in meta.get("dropped", {}).items()})
            self.orders_file_pos = int(meta.get("orders_file_pos", 0))
            self.orders_file_skip = bool(meta.get("orders_file_skip", False))
            for s in store.load():
                if s.source != "submitted":
                    continue
                if s.request_id:
                    self.request_ids[s.request_id] = s.order.order_id
                self.next_submitted_id = max(self.next_submitted_id, s.order.order_id + 1)
        self.stats.lost = len(self._lost_reports)
        before_this_run = self.fc.next_task_id - 1
        for oid, rec in self.fc.records.items():
            for _, event, _ in rec.history:
                if event == "aborted":
                    self.stats.aborted += 1
                elif event == "allocated":
                    self.stats.awards += 1
                elif event in _TAKEN_BACK:
                    self.stats.reclaimed += 1
            if rec.status in _HELD and rec.uav_id is not None:
                awarded = max(
                    (t for t, e, u in rec.history if e == "allocated" and u == rec.uav_id),
                    default=self._started_s,
                )
                self.holdings[oid] = Holding(
                    order_id=oid,
                    uav_id=rec.uav_id,
                    task_id=before_this_run,
                    awarded_s=awarded,
                    deadline_s=awarded + self._bound(rec.order.distance_m, math.nan),
                )

    def _bound(self, distance_m: float, soc_percent: float) -> float:
        return mission_bound_s(
            distance_m,
            soc_percent if math.isfinite(soc_percent) else 100.0,
            params=self.energy_params,
            factor=self.mission_factor,
            extra_s=self.mission_extra_s,
        )

    def _counters_meta(self) -> dict[str, Any]:
        return {"dropped": dict(self.stats.dropped)}

    def save_counters(self) -> None:
        """Write the counters kept in the store's meta now (e.g. at the end of a run)."""
        if self.store is not None:
            self.store.write_meta(self._counters_meta())

    # -- input that is refused ----------------------------------------------------------

    def _drop(self, code: str, detail: str, *, level: int = logging.WARNING) -> None:
        self.stats.dropped[code] += 1
        n = self.stats.dropped[code]
        if log_worthy(n):
            log.log(level, "FC dropped input (%s, %d so far): %s", code, n, detail)

    def _known(self, uav_id: int, what: object) -> bool:
        if self.roster is not None and uav_id not in self.roster:
            self._drop("unknown_uav", f"{what!r}: UAV {uav_id} is not in the fleet")
            return False
        return True

    def _heard(self, uav_id: int) -> None:
        now = self.clock.now()
        self.heard_s[uav_id] = now
        if uav_id in self.missing:
            self.missing.discard(uav_id)
            log.warning("UAV %d is back after it went missing", uav_id)

    # -- orders ------------------------------------------------------------------------

    def _persist(self, order_id: int, meta: Mapping[str, Any] | None = None) -> None:
        if self.store is not None:  # status, UAV, attempts, delivery time and history
            entries = {**self._counters_meta(), **(meta or {})}
            self.store.save(self.fc.records[order_id], meta=entries)

    def _reveal_arrivals(self, now: float) -> None:
        n = self.arrival.size
        while self.next_generated < n and self.arrival[self.next_generated] <= now:
            k = self.next_generated
            order = Order(
                order_id=k,
                arrival_s=float(self.arrival[k]),
                distance_m=float(self.dist[k]),
                mass_kg=float(self.mass[k]),
                bearing_deg=float(self.bearing[k]),
            )
            self.next_generated += 1
            cursor = {"next_generated": self.next_generated}
            if order.order_id not in self.fc.records:
                if self.store is not None:  # the order and the cursor in one commit
                    self.store.add(order, source="generated", meta=cursor)
                self.fc.add_order(order)
            elif self.store is not None:
                self.store.write_meta(cursor)

    def take_order(
        self, arrival_s: float, distance_m: float, mass_kg: float, bearing_deg: float
    ) -> int:
        """Take an order routed here while running (``--routing auction``): it joins the
        schedule and is revealed at the next slot, as a generated order is (at once once
        the horizon is reached: an order that arrived before it is this FC's, pending).
        Orders come in arrival order. Returns its order id (its place in the schedule)."""
        n = self.arrival.size
        if n and arrival_s < self.arrival[n - 1]:
            raise ValueError(
                f"an order routed at {arrival_s!r} s arrives before the last, at "
                f"{float(self.arrival[n - 1])!r} s"
            )
        # after a restart the cursor may be past the schedule: the ids taken stay taken
        # (the padding is never revealed, the cursor is past it)
        pad = max(0, self.next_generated - n)
        self.arrival, self.dist, self.mass, self.bearing = (
            np.concatenate((np.asarray(col, dtype=float), np.full(pad, np.nan), [v]))
            for col, v in (
                (self.arrival, arrival_s),
                (self.dist, distance_m),
                (self.mass, mass_kg),
                (self.bearing, bearing_deg),
            )
        )
        if self.done.is_set():  # past the last slot: placed before the horizon, pending
            self._reveal_arrivals(self.horizon_s)
        return self.arrival.size - 1

    def queued_orders(self) -> int:
        """Orders in the queue, counting those that arrived and are revealed at the next
        slot."""
        return len(self.fc.queue) + max(0, self.arrival.size - self.next_generated)

    def offer(self, request: OfferRequest, starts: Mapping[int, float], *, fc: int = 0) -> Offer:
        """When this FC could deliver the order of ``request`` (the auction between FCs).

        ``starts`` holds each UAV's earliest start for the order, as its agent computes it
        (:meth:`~fleet_controller.core.agent.UavAgent.earliest_start_s`, from its own
        policy and SoC); the FC takes the earliest of the UAVs it counts as waiting
        (:meth:`available`), not before every order queued here was advertised once, plus
        the flight out (:func:`~fleet_controller.core.region.offer_s`, the simulator's
        arithmetic). No offer (NaN) once the horizon is reached. ``fc``: this FC's index.
        """
        queued = self.queued_orders()
        value = math.inf
        if request.time_s < self.horizon_s and not self.done.is_set():
            waiting = self.available()
            value = offer_s(
                request.time_s,
                [starts.get(u, math.inf) for u in waiting],
                queued,
                self.fc.advert_period_s,
                flight_out_s(
                    request.distance_m, self.delivery_radius_m, self.energy_params.speed_m_s
                ),
            )
        return Offer(
            order_id=request.order_id,
            fc=fc,
            time_s=request.time_s,
            value_s=value if math.isfinite(value) else math.nan,
            queued=queued,
        )

    async def submit(
        self,
        request: OrderRequest | InvalidMessage | Mapping[str, Any] | bytes | str,
        *,
        meta: Mapping[str, Any] | None = None,
    ) -> int | None:
        """Add an order submitted while running, or reject it with a reason.

        ``request`` is an :class:`OrderRequest`, raw input (a dict, or JSON bytes/text)
        or the :class:`InvalidMessage` a bus made of one. An order whose ``request_id`` was
        taken before is not taken again (its order id is returned). ``meta`` entries are
        committed with the order or the rejection (e.g. the orders file position). Bad input
        never raises.

        Returns:
            The order id, or None if the order was rejected.
        """
        if isinstance(request, InvalidMessage):
            req: OrderRequest | InvalidMessage = request
        else:
            data = request.to_dict() if isinstance(request, OrderRequest) else request
            req = parse_order_request(
                data,
                distance_range_m=self.distance_range_m,
                mass_range_kg=self.mass_range_kg,
                home=self.home,
            )
        if isinstance(req, InvalidMessage):
            await self._reject(req, meta)
            return None
        rid = req.request_id
        if rid and rid in self.request_ids:
            log.info("order request %r already taken as order %d", rid, self.request_ids[rid])
            self._drop("duplicate_request", f"request_id {rid!r}")
            if meta and self.store is not None:
                self.store.write_meta(meta)
            return self.request_ids[rid]
        oid = self.next_submitted_id
        self.next_submitted_id += 1
        order = Order(
            order_id=oid,
            arrival_s=max(0.0, self.clock.now()),
            distance_m=req.distance_m,
            mass_kg=req.mass_kg,
            bearing_deg=req.bearing_deg,
        )
        if self.store is not None:  # the order, its request id and the counters: one commit
            self.store.add(
                order,
                source="submitted",
                request_id=rid,
                meta={"next_submitted_id": self.next_submitted_id, **(meta or {})},
            )
        self.fc.add_order(order)
        if rid:
            self.request_ids[rid] = oid
        return oid

    async def _reject(self, bad: InvalidMessage, meta: Mapping[str, Any] | None) -> None:
        self.stats.rejected_orders += 1
        self._drop(bad.code, f"order rejected: {bad.reason}")
        if self.store is not None:  # the count and e.g. the file position: one commit
            self.store.write_meta(
                {"rejected_orders": self.stats.rejected_orders, **self._counters_meta(),
                 **(meta or {})}
            )  # fmt: skip
        try:
            await self.bus.publish(
                OrderRejected(reason=bad.reason, request=bad.echo, request_id=bad.request_id)
            )
        except BusError as exc:  # counted and stored: the answer is best effort
            log.warning("could not publish the rejection of an order: %s", exc)

    # -- the orders file ----------------------------------------------------------------

    async def watch_orders_file(self, path: str | Path, *, poll_s: float = 0.2) -> None:
        """Tail a JSON lines file of orders, resuming at the position kept in the store.

        Each complete line is one order (see :meth:`submit`); a line without a
        ``request_id`` gets ``file:<byte offset>`` so a line is never taken twice. A line
        that is not a valid order (or longer than the payload limit) is rejected and
        skipped for good: the position moves past it in the rejection's commit. A file
        that shrank was replaced: it is read from the start. ``poll_s`` is wall seconds.
        """
        path = Path(path)
        while True:
            try:
                await self.read_orders_file(path)
            except OSError as exc:  # unreadable now (permissions, removed): try again later
                self._drop("orders_file", f"{path}: {exc}")
            await self.clock.sleep_until(self.clock.now() + poll_s * self.clock.speedup)

    def _file_meta(self) -> dict[str, Any]:
        return {"orders_file_pos": self.orders_file_pos, "orders_file_skip": self.orders_file_skip}

    async def read_orders_file(self, path: Path) -> None:
        """Submit every complete line of ``path`` after the saved position (see above)."""
        if not path.exists():
            return
        if path.stat().st_size < self.orders_file_pos:  # truncated or replaced: start over
            self.orders_file_pos, self.orders_file_skip = 0, False
        limit = MAX_PAYLOAD_BYTES
        with path.open("rb") as f:
            f.seek(self.orders_file_pos)
            while True:
                start = self.orders_file_pos
                line = f.readline(limit + 1)
                if not line:
                    return
                complete = line.endswith(b"\n")
                if self.orders_file_skip:  # the rest of a line that was already rejected
                    self.orders_file_pos += len(line)
                    self.orders_file_skip = not complete
                    if self.store is not None:
                        self.store.write_meta(self._file_meta())
                    continue
                if not complete and len(line) <= limit:
                    return  # a partial line: wait for the rest
                self.orders_file_pos += len(line)
                if not complete:  # over-long: reject once, skip the rest of it
                    self.orders_file_skip = True
                    bad = InvalidMessage(
                        code="too_large",
                        reason=f"orders file line at byte {start} is longer than {limit} bytes",
                        type=OrderRequest.TYPE,
                        echo=echo_of(line),
                    )
                    await self.submit(bad, meta=self._file_meta())
                    continue
                if not line.strip():
                    continue
                data: Any
                try:
                    data = loads_json(line.rstrip(b"\r\n"))
                except BadInput as exc:
                    data = InvalidMessage(
                        code=exc.code, reason=str(exc), type=OrderRequest.TYPE, echo=echo_of(line)
                    )
                if isinstance(data, dict) and "request_id" not in data:
                    data["request_id"] = f"file:{start}"
                await self.submit(data, meta=self._file_meta())

    # -- UAVs --------------------------------------------------------------------------

    def _timeout_sim_s(self) -> float:
        return self.uav_timeout_s * self.clock.speedup

    def available(self) -> list[int]:
        """UAVs at the FC, ready, and heard from recently (``uav_timeout_s`` wall seconds)."""
        now = self.clock.now()
        timeout = self._timeout_sim_s()
        out = []
        for uid, (st, seen) in self.status.items():
            if now - seen > timeout:
                if st.available:
                    self._withdraw(uid, "silent", st)
                continue
            if st.available and uid not in self._busy and uid not in self.missing:
                out.append(uid)
        return sorted(out)

    def _withdraw(self, uid: int, reason: str, st: UavStatus) -> None:
        self.status[uid] = (
            UavStatus(
                uav_id=uid,
                state=st.state,
                available=False,
                soc_percent=st.soc_percent,
                time_s=st.time_s,
                reason=reason,
            ),
            self.status[uid][1],
        )
        self.stats.withdrawn.append((self.clock.now(), uid, reason))
        log.warning("UAV %d withdrawn from auctions: %s", uid, reason)

    def _on_status(self, st: UavStatus) -> None:
        uid = st.uav_id
        if not self._known(uid, st):
            return
        if st.state is UavState.MISSING:
            self._drop("invalid", f"{st!r}: only the FC says a UAV is missing")
            return
        prev = self.status.get(uid)
        if prev is not None and prev[0] == st:
            self._drop("duplicate", f"{st!r}")
            return
        self._heard(uid)
        self.status[uid] = (st, self.clock.now())
        if not st.available and st.reason and (prev is None or prev[0].available):
            self.stats.withdrawn.append((self.clock.now(), uid, st.reason))
            log.warning("UAV %d unavailable: %s", uid, st.reason)
        if st.state is not UavState.WAIT:  # its status caught up with the award
            self._busy.pop(uid, None)

    def _check_missing(self, now: float) -> None:
        """Mark UAVs missing that hold an order and are silent past its deadline."""
        timeout = self._timeout_sim_s()
        for h in list(self.holdings.values()):
            if now <= h.deadline_s:
                continue
            heard = self.heard_s.get(h.uav_id, self._started_s)
            if now - heard > timeout:
                self._mark_missing(h.uav_id, now, heard, h.deadline_s)
        holders = {h.uav_id for h in self.holdings.values()}
        for uid, heard in self.heard_s.items():
            if uid in self.missing or uid in holders or now - heard <= self._idle_missing_s:
                continue
            st = self.status.get(uid)
            if st is None or st[0].state is not UavState.LOST:
                self._mark_missing(uid, now, heard, heard + self._idle_missing_s)

    def _mark_missing(self, uid: int, now: float, heard: float, deadline: float) -> None:
        if uid not in self.missing:
            self.missing.add(uid)
            prev = self.status.get(uid)
            reason = f"missing: silent for {now - heard:.0f} s, past its deadline {deadline:.0f} s"
            self.status[uid] = (
                UavStatus(
                    uav_id=uid,
                    state=UavState.MISSING,
                    available=False,
                    soc_percent=math.nan if prev is None else prev[0].soc_percent,
                    time_s=now,
                    reason=reason,
                ),
                heard if prev is None else prev[1],
            )
            self.stats.withdrawn.append((now, uid, "missing"))
            log.warning("UAV %d %s", uid, reason)
        for h in [h for h in self.holdings.values() if h.uav_id == uid]:
            self._reclaim(h.order_id, "missing")

    def _reclaim(self, order_id: int, reason: str) -> None:
        rec = self.fc.records[order_id]
        h = self.holdings.pop(order_id, None)
        if h is not None and self._busy.get(h.uav_id) == order_id:
            del self._busy[h.uav_id]
        if rec.status not in _HELD:
            return
        log.warning("order %d taken back from UAV %s (%s); re-queued", order_id, rec.uav_id, reason)
        self.stats.reclaimed += 1
        self.fc.requeue(order_id, self.clock.now(), reason=reason)
        self._persist(order_id)

    # -- reports ---------------------------------------------------------------------

    def _judge(self, rec: OrderRecord, r: DeliveryReport) -> str | None:
        """Why report ``r`` must not count for ``rec`` (a drop reason), or None if it counts."""
        if rec.status is OrderStatus.DELIVERED:
            return "already_delivered"
        hist = rec.history
        last = next((i for i in range(len(hist) - 1, -1, -1) if hist[i][1] == "allocated"), None)
        if last is None or hist[last][2] != r.uav_id:
            return "not_holder"  # never awarded to it, or awarded to another UAV since
        since = hist[last + 1 :]
        holds = rec.status in _HELD and rec.uav_id == r.uav_id
        aborted = any(e == "aborted" and u == r.uav_id for _, e, u in since)
        if r.outcome is Outcome.ABORTED:
            # also when its "returned" overtook it; once per attempt
            return "duplicate" if aborted else None
        if r.outcome is Outcome.DELIVERED:
            if aborted:
                return "wrong_state"  # an aborted attempt does not deliver
            if holds:
                return None
            # late: counts only if the FC took the order back and nobody holds it since
            taken_back = any(e in _TAKEN_BACK for _, e, _ in since)
            closed = any(e in _UAV_TERMINAL and u == r.uav_id for _, e, u in since)
            return None if taken_back and not closed else "not_holder"
        return None if holds else "not_holder"  # returned, released: only while it holds it

    def _on_report(self, r: DeliveryReport) -> None:
        uid = r.uav_id
        if not self._known(uid, r):
            return
        self._heard(uid)
        if r.time_s >= self.horizon_s:  # after the run (the agent counts it so too)
            self._drop("after_horizon", f"{r!r}")
            return
        if r.outcome is Outcome.LOST:
            self._on_lost(r)
            return
        rec = self.fc.records.get(r.order_id)
        if rec is None:
            self._drop("unknown_order", f"{r!r}")
            return
        if (r.time_s, r.outcome.value, uid) in rec.history:
            self._drop("duplicate", f"{r!r}")
            return
        why = self._judge(rec, r)
        if why is not None:
            self._drop(why, f"{r!r}: order {r.order_id} is {rec.status.value} (UAV {rec.uav_id})")
            return
        oid = r.order_id
        if r.reason:
            self.stats.mission_failures[r.reason] += 1
            log.warning("UAV %d: mission for order %d failed (%s)", uid, oid, r.reason)
        if r.outcome is Outcome.DELIVERED:
            self.fc.delivered(oid, max(r.time_s, rec.order.arrival_s), uid)
            self._let_go(oid)
        elif r.outcome is Outcome.ABORTED:
            self.fc.aborted(oid, r.time_s, uid)
            self.stats.aborted += 1
        else:  # returned (rule (iv): the parcel is back) or released (never flown)
            self.fc.requeue(oid, r.time_s, reason=r.outcome.value, uav_id=uid)
            self._let_go(oid)
        self._persist(oid)

    def _let_go(self, order_id: int) -> None:
        h = self.holdings.pop(order_id, None)
        if h is not None and self._busy.get(h.uav_id) == order_id:
            del self._busy[h.uav_id]

    def _on_lost(self, r: DeliveryReport) -> None:
        key = (r.uav_id, r.order_id, r.time_s)
        if key in self._lost_reports:
            self._drop("duplicate", f"{r!r}")
            return
        self._lost_reports.add(key)
        self.stats.lost += 1
        if r.reason:
            self.stats.mission_failures[r.reason] += 1
        meta = {"lost_reports": sorted(self._lost_reports)}
        rec = self.fc.records.get(r.order_id)
        if rec is not None and rec.status in _HELD and rec.uav_id == r.uav_id:
            # the FC sends a replacement parcel
            self.fc.requeue(r.order_id, r.time_s, reason="lost", uav_id=r.uav_id)
            self._let_go(r.order_id)
            self._persist(r.order_id, meta)
        elif self.store is not None:
            self.store.write_meta(meta)
        self._busy.pop(r.uav_id, None)

    # -- bids ------------------------------------------------------------------------

    def _on_task(self, task: TaskAnnouncement) -> None:
        """One of our own announcements back from the bus, or another FC's."""
        if self.task_id_origin <= task.task_id < self.fc.next_task_id:
            return  # ours (or a predecessor's, from the same store)
        if not self._announced:
            # What the broker kept for our session and hands us as we connect may be a
            # predecessor's (restarted without a store: its ids are not ours to know).
            return
        self._drop(
            "other_fc",
            f"task {task.task_id} (order {task.order_id}, sim {task.time_s:.0f} s) was "
            f"announced by another FC on this bus: ours are {self.task_id_origin}.."
            f"{self.fc.next_task_id - 1}. Two FCs on one MQTT prefix split the fleet's bids "
            "and counts: give each its own prefix (mqtt://HOST/PREFIX, or --fcs N --fc-index "
            "J) and stop the other",
            level=logging.ERROR,
        )

    def _on_bid(self, bid: Bid) -> None:
        uid = bid.uav_id
        if not self._known(uid, bid):
            return
        self._heard(uid)
        for h in [h for h in self.holdings.values() if h.uav_id == uid]:
            if bid.task_id > h.task_id:  # it answers a later task: it never took the award
                log.warning("UAV %d answers task %d: it never took order %d", uid, bid.task_id,
                            h.order_id)  # fmt: skip
                self._reclaim(h.order_id, "reclaimed")
        a = self._auction
        if a is None or bid.task_id != a[0].task_id:
            return  # late or stray: never counted for another task
        _, waiting, bids, event = a
        if uid not in waiting:
            return
        waiting.discard(uid)
        if bid.kind is not BidKind.DECLINE:
            bids.append(bid)
        if not waiting:
            event.set()

    # -- loops -------------------------------------------------------------------------

    async def handle(self, item: object) -> None:
        """Act on one item from the bus (a message or an :class:`InvalidMessage`)."""
        if isinstance(item, Bid):
            self._on_bid(item)
        elif isinstance(item, DeliveryReport):
            self._on_report(item)
        elif isinstance(item, UavStatus):
            self._on_status(item)
        elif isinstance(item, OrderRequest):
            await self.submit(item)
        elif isinstance(item, TaskAnnouncement):
            self._on_task(item)
        elif isinstance(item, InvalidMessage):
            if item.type == OrderRequest.TYPE:
                await self.submit(item)  # answered with an OrderRejected
            else:
                self._drop(item.code, f"{item.reason} (on {item.topic or 'the bus'})")
        else:
            self._drop("unexpected", f"{type(item).__name__} on the FC's subscription")

    async def _listen(self, sub: Any) -> None:
        async for item in sub:
            try:
                await self.handle(item)
            except Exception as exc:  # one message must never stop the FC
                self._drop("internal_error", f"{type(item).__name__}: {exc!r}")
                if self.stats.dropped["internal_error"] == 1:
                    log.exception("FC: handling %r failed", item)

    async def _advertise(self) -> None:
        fc, clock = self.fc, self.clock
        k = fc.first_slot_at_or_after(max(0.0, clock.now()))
        while True:
            t = fc.slot_time(k)
            if t >= self.horizon_s:
                break
            await clock.sleep_until(t)
            await self.step(t)
            k_next = fc.first_slot_at_or_after(clock.now())
            if k_next > k + 1:
                self.stats.late_slots += k_next - k - 1
            k = max(k + 1, k_next)
        self._reveal_arrivals(self.horizon_s)
        self.done.set()

    async def step(self, t: float) -> Award | None:
        """One advertisement slot at sim time ``t``: reveal what arrived, take orders back
        from missing UAVs, and (if some UAV is available) advertise and resolve a task.

        Returns:
            The award, or None (no task, or no bid).
        """
        self._reveal_arrivals(t)
        self._check_missing(self.clock.now())
        avail = self.available()
        task = self.fc.announce(t, len(avail))
        if task is None:
            return None
        return await self._run_auction(task, avail)

    def _reserve_task_ids(self) -> None:
        if self.store is not None and self.fc.next_task_id >= self._task_ids_reserved:
            self._task_ids_reserved = self.fc.next_task_id + TASK_ID_BLOCK
            self.store.write_meta({"task_id_floor": self._task_ids_reserved})

    async def _wait_bids(self, event: asyncio.Event) -> None:
        """Until every UAV asked has answered, or ``bid_window_s`` wall seconds have passed."""
        if event.is_set():
            return
        deadline = self.clock.now() + self.bid_window_s * self.clock.speedup
        answered = asyncio.create_task(event.wait(), name="fleet[fc].bid_window.answered")
        closed = asyncio.create_task(
            self.clock.sleep_until(deadline), name="fleet[fc].bid_window.closed"
        )
        try:
            await asyncio.wait((answered, closed), return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in (answered, closed):
                t.cancel()
            await asyncio.gather(answered, closed, return_exceptions=True)

    async def _run_auction(self, task: TaskAnnouncement, avail: list[int]) -> Award | None:
        self._reserve_task_ids()
        event = asyncio.Event()
        bids: list[Bid] = []
        self._auction = (task, set(avail), bids, event)
        self.stats.announced += 1
        self._announced = True
        try:
            await self.bus.publish(task)
            await self._wait_bids(event)
        finally:
            self._auction = None
        award = self.fc.resolve(task, bids)
        if award is None:
            return None
        self.stats.awards += 1
        winner = next(b for b in bids if b.uav_id == award.uav_id)
        wait_s = 0.0
        if winner.kind is BidKind.RESERVATION:
            wait_s = max(0.0, winner.value) + RESERVATION_GRACE_S
        self.holdings[award.order_id] = Holding(
            order_id=award.order_id,
            uav_id=award.uav_id,
            task_id=task.task_id,
            awarded_s=task.time_s,
            deadline_s=task.time_s + wait_s + self._bound(task.distance_m, winner.soc_percent),
        )
        self._busy[award.uav_id] = award.order_id
        self._persist(award.order_id)
        await self.bus.publish(award)
        return award

    async def run(self) -> None:
        """Run until the end of the horizon (then :attr:`done` is set).

        :attr:`ready` is set once the FC is subscribed to its inputs.
        """
        try:
            async with self.bus.subscribe(*FC_INPUTS) as sub:
                self.ready.set()
                async with asyncio.TaskGroup() as tg:
                    listener = tg.create_task(self._listen(sub), name="fleet[fc].listen_loop")
                    await tg.create_task(self._advertise(), name="fleet[fc].advertise_loop")
                    # what happened before the horizon and is still on its way counts
                    await asyncio.sleep(self.drain_s)
                    listener.cancel()
        finally:
            with contextlib.suppress(Exception):  # best effort: the counts are also saved live
                self.save_counters()

    # -- what the run's metrics need -----------------------------------------------------

    def pending_arrivals(self) -> list[float]:
        """Arrival times of the orders not delivered yet."""
        return [
            r.order.arrival_s
            for r in self.fc.records.values()
            if r.status is not OrderStatus.DELIVERED
        ]

    def delivery_times_s(self) -> list[float]:
        """Arrival-to-delivery time of every delivered order."""
        return [
            r.delivered_s - r.order.arrival_s
            for r in self.fc.records.values()
            if r.status is OrderStatus.DELIVERED and r.delivered_s is not None
        ]

    def uav_counts(self, uav_ids: Collection[int]) -> dict[int, dict[str, int]]:
        """Deliveries and aborts of each UAV, from the order histories."""
        counts = {u: {"delivered": 0, "aborted": 0} for u in uav_ids}
        for rec in self.fc.records.values():
            for _, event, uav in rec.history:
                if event in ("delivered", "aborted") and uav in counts:
                    counts[uav][event] += 1
        return counts
