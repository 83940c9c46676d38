"""The asyncio runtime: the FC and one bidding agent per UAV, in the loop with vehicles.

Both services drive the sans-I/O core that the fast simulator drives
(:class:`~fleet_controller.fc.FulfilmentCentre`, :class:`~fleet_controller.agent.UavAgent`);
what is here is only I/O: the bus, the clock and the Vehicle seam.

- :class:`FcService` reveals orders as they arrive, advertises one task per 2-s slot of sim
  time while some UAV is available (rule (i)), collects bids until every available UAV has
  answered (or the bid window closes), resolves the auction with the core and publishes the
  award. Only the FC awards, so a lost bid can never make two UAVs take the same order.
- :class:`AgentService` answers every task with a bid or a decline, flies the missions it
  is awarded (load, arm, take off, go to the customer, release, RTL), aborts at
  ``SoC <= xi * SoC_takeoff`` and learns after each attempt. Between telemetry samples it
  predicts when the SoC will cross the threshold and when the vehicle will reach the
  customer, so both happen at the right moment however high the speedup.

Each service runs its loops as named tasks in a TaskGroup owned by :meth:`run`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import energy
from fleet_controller._exceptions import LinkError
from fleet_controller.agent import LinearTrend, UavAgent, UavState
from fleet_controller.bus import Bus
from fleet_controller.clock import Clock
from fleet_controller.fc import FulfilmentCentre
from fleet_controller.messages import (
    Award,
    Bid,
    BidKind,
    DeliveryReport,
    OrderRejected,
    OrderRequest,
    TaskAnnouncement,
    UavStatus,
)
from fleet_controller.orders import Order
from fleet_controller.policy import LinearSvmPolicy
from fleet_controller.vehicles import LandedState, Vehicle

__all__ = ["AgentService", "FcService", "FcStats", "destination"]

log = logging.getLogger("fleet_controller.runtime")

_EARTH_R = 6378137.0


def destination(
    home: tuple[float, float, float], bearing_deg: float, distance_m: float
) -> tuple[float, float]:
    """``(lat, lon)`` of the point ``distance_m`` from ``home`` on ``bearing_deg``.

    Uses the local tangent plane at home, exactly invertible over a few km (the emulator
    flies in the same frame, so a target ``d`` metres away is flown as ``d`` metres).
    """
    lat0, lon0 = home[0], home[1]
    north = distance_m * math.cos(math.radians(bearing_deg))
    east = distance_m * math.sin(math.radians(bearing_deg))
    m_lat = math.radians(1.0) * _EARTH_R
    return lat0 + north / m_lat, lon0 + east / (m_lat * math.cos(math.radians(lat0)))


def ground_distance_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Distance (m) in the local tangent plane at the first point."""
    m_lat = math.radians(1.0) * _EARTH_R
    dn = (lat2 - lat1) * m_lat
    de = (lon2 - lon1) * m_lat * math.cos(math.radians(lat1))
    return math.hypot(dn, de)


# =============================================================================== the FC


@dataclass(slots=True)
class FcStats:
    """What the FC counted (its part of the run's metrics)."""

    aborted: int = 0
    lost: int = 0
    announced: int = 0
    awards: int = 0
    rejected_orders: int = 0
    withdrawn: list[tuple[float, int, str]] = field(default_factory=list)
    late_slots: int = 0


class FcService:
    """The fulfilment centre in the loop.

    Parameters
    ----------
    fc : FulfilmentCentre
        The core (queue rules, winner rule).
    bus : Bus
        Where tasks, bids, awards, reports and statuses travel.
    clock : Clock
        Sim time.
    schedule : (arrival_s, distance_m, mass_kg, bearing_deg) arrays
        The generated orders (:func:`fleet_controller.sim.order_schedule`).
    horizon_s : float
        End of the operation period (sim s).
    store : OrderStore, optional
        SQLite persistence of every order change (:mod:`fleet_controller.store`).
    bid_window_s : float, default 0.5
        Wall-clock time to wait for missing answers before resolving an auction.
    uav_timeout_s : float, default 5
        Wall-clock silence after which a UAV is withdrawn from auctions.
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
        bid_window_s: float = 0.5,
        uav_timeout_s: float = 5.0,
        mass_range_kg: tuple[float, float] | None = None,
        distance_range_m: tuple[float, float] | None = None,
    ) -> None:
        self.fc = fc
        self.bus = bus
        self.clock = clock
        self.arrival, self.dist, self.mass, self.bearing = schedule
        self.horizon_s = horizon_s
        self.store = store
        self.bid_window_s = bid_window_s
        self.uav_timeout_s = uav_timeout_s
        self.mass_range_kg = mass_range_kg
        self.distance_range_m = distance_range_m
        self.stats = FcStats()
        self.next_generated = 0
        self.next_submitted_id = 10_000_000
        self.status: dict[int, tuple[UavStatus, float]] = {}
        self._busy: set[int] = set()
        self._auction: tuple[TaskAnnouncement, set[int], list[Bid], asyncio.Event] | None = None
        self.done = asyncio.Event()
        if store is not None:
            self.next_generated = int(store.get_meta("next_generated", 0))
            self.next_submitted_id = int(store.get_meta("next_submitted_id", 10_000_000))

    # -- orders ------------------------------------------------------------------------

    def _persist(self, order_id: int) -> None:
        if self.store is not None:  # status, UAV, attempts, delivery time and history
            self.store.save(self.fc.records[order_id])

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
                self.store.set_meta("next_generated", self.next_generated)

    async def submit(self, request: OrderRequest | dict[str, Any]) -> int | None:
        """Add an order submitted while running; rejects bad ones with a reason (never raises)."""
        raw = request.to_dict() if isinstance(request, OrderRequest) else dict(request)
        reason = self._validate(raw)
        if isinstance(reason, str):
            self.stats.rejected_orders += 1
            log.warning("order rejected: %s (%r)", reason, raw)
            await self.bus.publish(
                OrderRejected(reason=reason, request=raw, request_id=str(raw.get("request_id", "")))
            )
            return None
        req = reason
        oid = self.next_submitted_id
        self.next_submitted_id += 1
        order = Order(
            order_id=oid,
            arrival_s=max(0.0, self.clock.now()),
            distance_m=req.distance_m,
            mass_kg=req.mass_kg,
            bearing_deg=req.bearing_deg,
        )
        if self.store is not None:  # the order and the id counter in one commit
            self.store.add(
                order,
                source="submitted",
                request_id=req.request_id,
                meta={"next_submitted_id": self.next_submitted_id},
            )
        self.fc.add_order(order)
        return oid

    def _validate(self, raw: dict[str, Any]) -> OrderRequest | str:
        body = {k: v for k, v in raw.items() if k != "type"}
        try:
            req = OrderRequest(**body)
        except TypeError as exc:
            return f"bad fields: {exc}"
        except ValueError as exc:
            return str(exc)
        if self.mass_range_kg and not (
            self.mass_range_kg[0] <= req.mass_kg <= self.mass_range_kg[1]
        ):
            return f"mass_kg={req.mass_kg!r} outside {self.mass_range_kg}"
        if self.distance_range_m and not (
            self.distance_range_m[0] <= req.distance_m <= self.distance_range_m[1]
        ):
            return f"distance_m={req.distance_m!r} outside {self.distance_range_m}"
        return req

    # -- UAVs --------------------------------------------------------------------------

    def available(self) -> list[int]:
        """UAVs at the FC, ready, and heard from recently (wall clock)."""
        now = time.monotonic()
        out = []
        for uid, (st, seen) in self.status.items():
            if now - seen > self.uav_timeout_s:
                if st.available:
                    self._withdraw(uid, "silent", st)
                continue
            if st.available and uid not in self._busy:
                out.append(uid)
        return sorted(out)

    def _withdraw(self, uid: int, reason: str, st: UavStatus) -> None:
        self.status[uid] = (
            UavStatus(uav_id=uid, state=st.state, available=False, reason=reason),
            self.status[uid][1],
        )
        self.stats.withdrawn.append((self.clock.now(), uid, reason))
        log.warning("UAV %d withdrawn from auctions: %s", uid, reason)

    def _on_status(self, st: UavStatus) -> None:
        prev = self.status.get(st.uav_id)
        self.status[st.uav_id] = (st, time.monotonic())
        if not st.available and st.reason and (prev is None or prev[0].available):
            self.stats.withdrawn.append((self.clock.now(), st.uav_id, st.reason))
            log.warning("UAV %d unavailable: %s", st.uav_id, st.reason)
        if st.state != UavState.WAIT.value:  # its status caught up with the award
            self._busy.discard(st.uav_id)

    def _on_report(self, r: DeliveryReport) -> None:
        if r.outcome == "lost":
            self.stats.lost += 1
        rec = self.fc.records.get(r.order_id)
        if rec is None:
            log.warning("report for unknown order %d", r.order_id)
            return
        if r.outcome == "delivered":
            if rec.status != "delivered":
                self.fc.delivered(r.order_id, r.time_s, r.uav_id)
        elif r.outcome == "aborted":
            self.fc.aborted(r.order_id, r.time_s, r.uav_id)
            self.stats.aborted += 1
        elif r.outcome == "returned":  # rule (iv): the parcel is back
            self.fc.requeue(r.order_id, r.time_s)
        elif r.outcome == "released":
            self.fc.requeue(r.order_id, r.time_s, reason="released")
        elif r.outcome == "lost":  # the FC sends a replacement parcel
            self.fc.requeue(r.order_id, r.time_s, reason="lost")
        self._persist(r.order_id)

    def _on_bid(self, bid: Bid) -> None:
        a = self._auction
        if a is None or bid.task_id != a[0].task_id:
            return  # late or stray: never counted for another task
        _, waiting, bids, event = a
        if bid.uav_id not in waiting:
            return
        waiting.discard(bid.uav_id)
        if bid.kind is not BidKind.DECLINE:
            bids.append(bid)
        if not waiting:
            event.set()

    # -- loops -------------------------------------------------------------------------

    async def _listen(self) -> None:
        async with self.bus.subscribe(Bid, DeliveryReport, UavStatus, OrderRequest) as sub:
            async for msg in sub:
                if isinstance(msg, Bid):
                    self._on_bid(msg)
                elif isinstance(msg, DeliveryReport):
                    self._on_report(msg)
                elif isinstance(msg, UavStatus):
                    self._on_status(msg)
                elif isinstance(msg, OrderRequest):
                    await self.submit(msg)

    async def _advertise(self) -> None:
        fc, clock = self.fc, self.clock
        k = fc.first_slot_at_or_after(max(0.0, clock.now()))
        while True:
            t = fc.slot_time(k)
            if t >= self.horizon_s:
                break
            await clock.sleep_until(t)
            self._reveal_arrivals(t)
            avail = self.available()
            task = fc.announce(t, len(avail))
            if task is not None:
                await self._run_auction(task, avail)
            k_next = fc.first_slot_at_or_after(clock.now())
            if k_next > k + 1:
                self.stats.late_slots += k_next - k - 1
            k = max(k + 1, k_next)
        self._reveal_arrivals(self.horizon_s)
        self.done.set()

    async def _run_auction(self, task: TaskAnnouncement, avail: list[int]) -> None:
        event = asyncio.Event()
        bids: list[Bid] = []
        self._auction = (task, set(avail), bids, event)
        self.stats.announced += 1
        await self.bus.publish(task)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(event.wait(), self.bid_window_s)
        self._auction = None
        award = self.fc.resolve(task, bids)
        if award is not None:
            self.stats.awards += 1
            self._busy.add(award.uav_id)
            self._persist(award.order_id)
            await self.bus.publish(award)

    async def run(self) -> None:
        """Run until the end of the horizon (then :attr:`done` is set)."""
        async with asyncio.TaskGroup() as tg:
            listener = tg.create_task(self._listen(), name="fleet[fc].listen_loop")
            await tg.create_task(self._advertise(), name="fleet[fc].advertise_loop")
            listener.cancel()

    def pending_arrivals(self) -> list[float]:
        """Arrival times of the orders not delivered yet."""
        return [r.order.arrival_s for r in self.fc.records.values() if r.status != "delivered"]

    def delivery_times_s(self) -> list[float]:
        """Arrival-to-delivery time of every delivered order."""
        return [
            r.delivered_s - r.order.arrival_s
            for r in self.fc.records.values()
            if r.status == "delivered" and r.delivered_s is not None
        ]


# =============================================================================== agents


class AgentService:
    """One UAV's bidding agent in the loop with its vehicle.

    Parameters
    ----------
    agent : UavAgent
        The core state machine and policy.
    vehicle : Vehicle
        The aircraft (MAVLink or fake).
    bus, clock
        As for the FC.
    cruise_alt_m : float, default 10
        Flight altitude above home.
    approach_alt_m : float, default 2
        Height above home at the end of the (descending) flight home, before landing.
    descent_rate_m_s : float, default 1.5
        The vehicle's landing descent rate (used for the landing reserve).
    landing_reserve : bool, default True
        Abort once the SoC reaches ``xi * SoC_takeoff`` plus the energy of landing
        (:meth:`landing_reserve_s` at the observed discharge rate); False: exactly at
        ``xi * SoC_takeoff``, the paper's rule, with nothing left for the landing.
    delivery_radius_m : float, default 0
        The parcel is delivered this far short of the destination.
    fault_cooldown_s : float, default 1800
        After a take-off that failed (a command refused or never acknowledged), the UAV
        stays out of auctions this long (sim s) and says why in its status.
    state_path : path, optional
        The policy is saved here after every update and loaded at start.
    status_period_s : float, default 1
        Wall-clock period of status messages (also on every change).
    """

    def __init__(
        self,
        agent: UavAgent,
        vehicle: Vehicle,
        bus: Bus,
        clock: Clock,
        *,
        cruise_alt_m: float = 10.0,
        approach_alt_m: float = 2.0,
        descent_rate_m_s: float = 1.5,
        landing_reserve: bool = True,
        fault_cooldown_s: float = 1800.0,
        delivery_radius_m: float = 0.0,
        arrive_tolerance_m: float = 2.0,
        state_path: str | Path | None = None,
        status_period_s: float = 1.0,
        flight_rates_hz: tuple[float, float] = (50.0, 20.0),
        on_change: Callable[[AgentService], None] | None = None,
    ) -> None:
        self.agent = agent
        self.vehicle = vehicle
        self.bus = bus
        self.clock = clock
        self.cruise_alt_m = cruise_alt_m
        self.approach_alt_m = approach_alt_m
        self.descent_rate_m_s = descent_rate_m_s
        self.landing_reserve = landing_reserve
        self.fault_cooldown_s = fault_cooldown_s
        #: The SoC at which the current flight aborts (``xi * SoC_takeoff`` + landing reserve)
        self.abort_threshold_percent: float | None = None
        self.delivery_radius_m = delivery_radius_m
        self.arrive_tolerance_m = arrive_tolerance_m
        self.state_path = Path(state_path) if state_path else None
        self.status_period_s = status_period_s
        self.flight_rates_hz = flight_rates_hz
        self.on_change = on_change
        self.uav_id = agent.uav_id
        self.current_bid: Bid | None = None
        self.current_order: int | None = None
        self.last_reason = ""
        self._bids: dict[int, Bid] = {}
        self._mission: asyncio.Task[None] | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._status_changed = asyncio.Event()
        self._offset = math.inf
        self._target = (0.0, 0.0)
        self._anchor: tuple[float, float] | None = None
        self._fault_until = -math.inf
        if self.state_path is not None and self.state_path.exists():
            self._load_policy()

    # -- persistence -----------------------------------------------------------------

    def _load_policy(self) -> None:
        assert self.state_path is not None
        state = json.loads(self.state_path.read_text())
        if isinstance(self.agent.policy, LinearSvmPolicy):
            self.agent.policy = LinearSvmPolicy.from_state(state)
            log.info("UAV %d resumed its policy from %s", self.uav_id, self.state_path)

    def _save_policy(self) -> None:
        if self.state_path is None or not isinstance(self.agent.policy, LinearSvmPolicy):
            return
        self.state_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.state_path.with_name(self.state_path.name + ".tmp")
        tmp.write_text(json.dumps(self.agent.policy.get_state()))
        tmp.replace(self.state_path)

    # -- observations ------------------------------------------------------------------

    def soc(self) -> float:
        """The SoC the UAV measures now (the latest battery sample)."""
        b = self.vehicle.battery
        return math.nan if b is None else b.soc_percent

    def available(self) -> tuple[bool, str]:
        """Waiting at the FC with a healthy link, on the ground and disarmed."""
        st = self.vehicle.status
        if self.agent.state is not UavState.WAIT:
            return False, ""
        if self.clock.now() < self._fault_until:
            return False, self.last_reason
        if not st.connected:
            return False, "vehicle link lost (no heartbeat)"
        if st.emergency:
            return False, "vehicle in emergency"
        if self.vehicle.battery is None:
            return False, "no battery telemetry"
        if st.armed or st.landed is not LandedState.ON_GROUND:
            return False, "not landed and disarmed"
        return True, ""

    def _changed(self) -> None:
        self._status_changed.set()
        if self.on_change is not None:
            self.on_change(self)

    async def publish_status(self) -> None:
        """Send this agent's UavStatus now."""
        ok, reason = self.available()
        self.last_reason = reason
        await self.bus.publish(
            UavStatus(
                uav_id=self.uav_id,
                state=self.agent.state.value,
                available=ok,
                soc_percent=self.soc(),
                time_s=self.clock.now(),
                reason=reason,
            )
        )

    # -- loops -----------------------------------------------------------------------

    async def _status_loop(self) -> None:
        while True:
            await self.publish_status()
            self._status_changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._status_changed.wait(), self.status_period_s)

    async def _auction_loop(self) -> None:
        async with self.bus.subscribe(TaskAnnouncement, Award) as sub:
            async for msg in sub:
                if isinstance(msg, TaskAnnouncement):
                    await self._answer(msg)
                elif isinstance(msg, Award):
                    self._on_award(msg)

    async def _answer(self, task: TaskAnnouncement) -> None:
        if self.agent.state is not UavState.WAIT:
            return  # flying: the FC does not count on an answer
        ok, _ = self.available()
        # A waiting UAV always answers, so the FC never waits out its bid window for it.
        bid = self.agent.consider(task, self.soc()) if ok else None
        if bid is None:
            bid = Bid(task_id=task.task_id, uav_id=self.uav_id, value=0.0, kind=BidKind.DECLINE)
        else:
            self._bids = {task.task_id: bid}
        await self.bus.publish(bid)

    def _on_award(self, award: Award) -> None:
        if award.uav_id != self.uav_id:
            return
        bid = self._bids.pop(award.task_id, None)
        if bid is None or self.agent.state is not UavState.WAIT or self._tg is None:
            log.warning("UAV %d: award for task %d it cannot take", self.uav_id, award.task_id)
            return
        self.agent.won(
            award,
            self.soc(),
            self.clock.now(),
            wait_s=bid.value if bid.kind is BidKind.RESERVATION else 0.0,
        )
        self.current_bid = bid
        self.current_order = award.order_id
        self._changed()
        self._mission = self._tg.create_task(
            self._guarded(award), name=f"fleet[uav-{self.uav_id:02d}].mission"
        )

    async def _guarded(self, award: Award) -> None:
        """A mission that fails unexpectedly is reported, never takes the fleet down."""
        try:
            await self._fly(award)
        except Exception as exc:
            log.exception("UAV %d: mission for order %d failed", self.uav_id, award.order_id)
            self.last_reason = f"mission failed: {exc!r}"
            self._changed()

    async def run(self) -> None:
        """Run the agent until cancelled."""
        async with asyncio.TaskGroup() as tg:
            self._tg = tg
            tg.create_task(self._status_loop(), name=f"fleet[uav-{self.uav_id:02d}].status_loop")
            tg.create_task(self._auction_loop(), name=f"fleet[uav-{self.uav_id:02d}].auction_loop")

    # -- missions --------------------------------------------------------------------

    async def _report(self, order_id: int, outcome: str, t: float) -> None:
        await self.bus.publish(
            DeliveryReport(order_id=order_id, uav_id=self.uav_id, outcome=outcome, time_s=t)
        )

    async def _wait_reservation(self) -> bool:
        """PREPARE: charge until the policy says go (True) or the reservation lapses."""
        agent = self.agent
        while True:
            outcome = agent.check_reservation(self.soc(), self.clock.now())
            if outcome == "go":
                return True
            if outcome == "release":
                return False
            a = agent.attempt
            assert a is not None
            need = getattr(agent.policy, "required_soc", lambda d, m: None)(a.distance_m, a.mass_kg)
            wake = agent.reserved_until_s
            b = self.vehicle.battery
            if need is not None and b is not None:
                wake = min(wake, self.clock.now() + energy.charging_time_s(b.soc_percent, need))
            await self._next_sample_or(wake)

    async def _next_sample_or(self, t_s: float) -> None:
        """Wait for the next battery or position sample, or until sim time ``t_s``."""

        async def sample() -> None:
            async for _ in self.vehicle.battery_samples():
                return

        async def position() -> None:
            async for _ in self.vehicle.position_samples():
                return

        name = f"fleet[uav-{self.uav_id:02d}].wait"
        tasks = [
            asyncio.create_task(sample(), name=f"{name}.battery"),
            asyncio.create_task(position(), name=f"{name}.position"),
            asyncio.create_task(self.clock.sleep_until(t_s), name=f"{name}.clock"),
        ]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    async def _fly(self, award: Award) -> None:
        agent, v = self.agent, self.vehicle
        try:
            if agent.state is UavState.PREPARE and not await self._wait_reservation():
                await self._report(award.order_id, "released", self.clock.now())
                self.current_order = None
                self._changed()
                return
            await self._take_off(award)
        except LinkError as exc:
            log.warning(
                "UAV %d: take-off for order %d failed: %s", self.uav_id, award.order_id, exc
            )
            if agent.state in (UavState.DELIVER, UavState.PREPARE):
                agent.scrub(self.clock.now())
            await self._report(award.order_id, "released", self.clock.now())
            self.current_order = None
            self.last_reason = f"take-off failed: {exc}"
            # Stand down for a while: a vehicle that does not obey would win again at once.
            self._fault_until = self.clock.now() + self.fault_cooldown_s
            with contextlib.suppress(LinkError):
                await v.land()
            self._changed()
            return
        outcome, t = await self._outbound(award)
        if outcome == "lost":
            await self._lost(t)
            return
        if outcome == "delivered":
            with contextlib.suppress(LinkError):
                await v.release_payload()
            agent.delivered(t)
            await self._report(award.order_id, "delivered", t)
        else:
            agent.aborted(t)
            await self._report(award.order_id, "aborted", t)
        self._save_policy()
        self._changed()
        await self._return_home(award)

    async def _take_off(self, award: Award) -> None:
        v = self.vehicle
        with contextlib.suppress(LinkError):
            await v.set_telemetry_rate("battery", self.flight_rates_hz[0])
            await v.set_telemetry_rate("position", self.flight_rates_hz[1])
        await v.load_payload(award.mass_kg)
        await v.arm()
        b = v.battery
        await v.takeoff(self.cruise_alt_m)
        # Charging stops when armed and the vehicle draws hover power from lift-off on:
        # (take-off time, last ground reading) anchors the discharge line, so one sample in
        # the air is enough to predict the abort.
        self._anchor = None if b is None else (self.clock.now(), b.soc_percent)
        lat, lon = destination(
            v.home, award.bearing_deg, max(award.distance_m - self.delivery_radius_m, 0.0)
        )
        self._target = (lat, lon)
        await v.goto(lat, lon, self.cruise_alt_m)

    def landing_reserve_s(self) -> float:
        """Flight time kept in reserve for landing when the abort threshold is set.

        The paper's return budget (``xi * SoC_takeoff``) pays for the flight home, not for
        the last metres down or for the agent's reaction time, which a physical vehicle
        needs on top: descending from ``approach_alt_m``, 2 s, and 10 ms of wall-clock
        latency at the current speedup. 0 with ``landing_reserve=False`` (the exact rule).
        """
        if not self.landing_reserve:
            return 0.0
        return self.approach_alt_m / self.descent_rate_m_s + 2.0 + 0.01 * self.clock.speedup

    def _vehicle_to_clock(self, t_vehicle: float, seen_now: bool) -> float:
        """Map a vehicle timestamp to our clock.

        The offset is the smallest ``now - sample time`` seen at the moment a sample
        arrived (the latency floor): taken later, a sample's age would shift every
        prediction late.
        """
        if seen_now:
            self._offset = min(self._offset, self.clock.now() - t_vehicle)
        off = self._offset if math.isfinite(self._offset) else self.clock.now() - t_vehicle
        return t_vehicle + off

    async def _fly_to(self, lat: float, lon: float, threshold: float | None) -> tuple[str, float]:
        """Watch the flight to ``(lat, lon)``: ``("arrived"|"aborted"|"lost", sim time)``.

        With a ``threshold`` the abort condition ``SoC <= threshold`` is watched too. Both
        events are predicted between samples (the SoC falls linearly; the vehicle flies
        straight at a constant ground speed), so each is acted on at its own moment.
        """
        v = self.vehicle
        base_threshold = threshold
        trend = LinearTrend()
        # Samples from before this leg (e.g. taken on the ground while charging) would bend
        # the fitted discharge line: only what arrives from now on counts.
        seen_b = v.battery.time_s if v.battery is not None else -math.inf
        seen_p = -math.inf
        if threshold is not None and self._anchor is not None and math.isfinite(self._offset):
            t_anchor, soc_anchor = self._anchor
            trend.add(t_anchor - self._offset, soc_anchor)
        while True:
            if v.status.emergency:
                return "lost", self.clock.now()
            now = self.clock.now()
            t_cross: float | None = None
            b = v.battery
            if threshold is not None and b is not None:
                fresh = b.time_s > seen_b
                if fresh:
                    seen_b = b.time_s
                    trend.add(b.time_s, b.soc_percent)
                    slope = trend.slope()
                    if base_threshold is not None and slope is not None and slope < 0:
                        threshold = base_threshold + self.landing_reserve_s() * -slope
                    self.abort_threshold_percent = threshold
                    if b.soc_percent <= threshold:
                        return "aborted", now
                tc = trend.time_at(threshold)
                if tc is not None:
                    t_cross = self._vehicle_to_clock(tc, False)
                self._vehicle_to_clock(b.time_s, fresh)
            t_arrive: float | None = None
            p = v.position
            if p is not None:
                fresh = p.time_s > seen_p
                seen_p = max(seen_p, p.time_s)
                left = ground_distance_m(p.lat_deg, p.lon_deg, lat, lon)
                t_p = self._vehicle_to_clock(p.time_s, fresh)
                if left <= self.arrive_tolerance_m:
                    t_arrive = min(t_p, now)
                elif p.ground_speed_m_s > 0.5:
                    t_arrive = t_p + left / p.ground_speed_m_s
            if (
                t_arrive is not None
                and t_arrive <= now
                and (t_cross is None or t_arrive <= t_cross)
            ):
                return "arrived", t_arrive
            if t_cross is not None and t_cross <= now:
                return "aborted", t_cross
            wake = min(x for x in (t_arrive, t_cross, now + 60.0) if x is not None)
            await self._next_sample_or(wake)

    async def _outbound(self, award: Award) -> tuple[str, float]:
        """Fly to the customer; ``("delivered"|"aborted"|"lost", sim time)``."""
        lat, lon = self._target
        outcome, t = await self._fly_to(lat, lon, self.agent.abort_soc_percent)
        return ("delivered" if outcome == "arrived" else outcome), t

    async def _return_home(self, award: Award) -> None:
        """Fly straight home, descending to ``approach_alt_m``, and land (RTL as a fallback).

        The return has the energy the abort rule left (``xi * SoC_takeoff``), which is what
        the way out cost horizontally. An autopilot's own RTL first climbs to its return
        altitude (PX4: 60 m) and a descent at home takes time the rule did not budget for;
        descending on the way home overlaps it with the horizontal flight instead.
        """
        agent, v = self.agent, self.vehicle
        home = v.home
        try:  # descend on the way (as the climb overlaps the way out), then land from low
            await v.goto(home[0], home[1], min(self.approach_alt_m, self.cruise_alt_m))
            outcome, _ = await self._fly_to(home[0], home[1], None)
            if outcome == "lost":
                await self._lost(self.clock.now())
                return
            await v.land()
        except LinkError as exc:
            log.warning("UAV %d: going home failed (%s); RTL", self.uav_id, exc)
            for _ in range(3):
                with contextlib.suppress(LinkError):
                    await v.return_to_launch()
                    break
        while True:
            st = v.status
            if st.emergency:
                await self._lost(self.clock.now())
                return
            if st.landed is LandedState.ON_GROUND and self._near_home():
                break
            await self._next_sample_or(self.clock.now() + 30.0)
        with contextlib.suppress(LinkError):
            disarm = getattr(v, "disarm", None)
            if disarm is not None and v.status.armed:
                await disarm()
        t = self.clock.now()
        requeue = agent.landed(t)
        if requeue is not None:
            await self._report(requeue, "returned", t)
        self.current_order = None
        self.current_bid = None
        self._changed()

    def _near_home(self) -> bool:
        p = self.vehicle.position
        if p is None:
            return False
        h = self.vehicle.home
        return ground_distance_m(h[0], h[1], p.lat_deg, p.lon_deg) < 25.0

    async def _lost(self, t: float) -> None:
        order = self.agent.lost(t)
        self.last_reason = "vehicle lost"
        await self._report(-1 if order is None else order, "lost", t)
        self.current_order = None
        self._changed()
