"""The FC's books stay right whatever arrives: forged, repeated, late and reordered input,
restarts from the store, and UAVs that stop talking.

The unit tests drive a real :class:`FcService` (real in-process bus, real SQLite store)
slot by slot on a hand-driven clock; the runs at the end fly fake vehicles in the loop.
"""

from __future__ import annotations

import asyncio
import json
import logging
from collections.abc import AsyncIterator
from contextlib import AsyncExitStack
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import pytest_asyncio

from fleet_controller.core.auction import WinnerRule
from fleet_controller.core.config import SimConfig
from fleet_controller.core.errors import ConfigError
from fleet_controller.core.fc import FulfilmentCentre, OrderStatus, mission_bound_s
from fleet_controller.core.messages import (
    MAX_ID,
    Award,
    Bid,
    BidKind,
    DeliveryReport,
    InvalidMessage,
    Message,
    OrderRejected,
    OrderRequest,
    TaskAnnouncement,
    UavState,
    UavStatus,
)
from fleet_controller.runtime import FcService
from fleet_controller.runtime.clock import ScaledClock, VirtualClock
from fleet_controller.runtime.fleet import LiveConfig, fleet_metrics, open_fleet
from fleet_controller.sim import fleet_soh
from fleet_controller.testing import FakeVehicle, FaultyBus
from fleet_controller.transports.bus import InProcessBus, decode
from fleet_controller.transports.store import OrderStore

UAVS = 3
_EMPTY = (np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0))


class StepClock:
    """Sim time that moves only when the test says so (speedup 1: wall = sim seconds)."""

    speedup = 1.0

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    async def sleep_until(self, t_s: float) -> None:
        while self.t < t_s:
            await asyncio.sleep(0)


class Harness:
    """An FC on a hand-driven clock, with what it publishes recorded."""

    def __init__(self, bus: InProcessBus, clock: StepClock, fc: FcService) -> None:
        self.bus, self.clock, self.fc = bus, clock, fc
        self.out: list[Any] = []
        self._tap = bus.subscribe(Award, OrderRejected)

    async def drain(self) -> None:
        while not self._tap._queue.empty():
            self.out.append(self._tap._queue.get_nowait())

    async def status(self, uid: int, state: UavState = UavState.WAIT, **kw: Any) -> None:
        available = kw.pop("available", state is UavState.WAIT)
        await self.fc.handle(
            UavStatus(uav_id=uid, state=state, available=available, time_s=self.clock.t, **kw)
        )

    async def report(self, oid: int, uid: int, outcome: str, t: float | None = None) -> None:
        await self.fc.handle(
            DeliveryReport(
                order_id=oid, uav_id=uid, outcome=outcome, time_s=self.clock.t if t is None else t
            )
        )

    async def auction(self, bids: dict[int, float], soc: float = 90.0) -> Award | None:
        """One slot: every waiting UAV answers (a bid if in ``bids``, else a decline)."""
        waiting = self.fc.available()
        tid = self.fc.fc.next_task_id
        step = asyncio.create_task(self.fc.step(self.clock.t))
        await asyncio.sleep(0)
        for uid in waiting:
            if uid in bids:
                bid = Bid(task_id=tid, uav_id=uid, value=bids[uid], soc_percent=soc)
            else:
                bid = Bid(task_id=tid, uav_id=uid, value=0.0, kind=BidKind.DECLINE)
            await self.fc.handle(bid)
        award = await asyncio.wait_for(step, 10)  # a wait that never ends is a failure
        await self.drain()
        return award

    def rec(self, oid: int) -> Any:
        return self.fc.fc.records[oid]


def make_fc(
    bus: InProcessBus, clock: StepClock, store: OrderStore | None = None, **kw: Any
) -> FcService:
    return FcService(
        FulfilmentCentre(WinnerRule.HIGHEST),
        bus,
        clock,
        store=store,
        roster=range(UAVS),
        **{
            "schedule": _EMPTY,
            "horizon_s": 1e7,
            "bid_window_s": 5.0,
            "uav_timeout_s": 60.0,
            "distance_range_m": (1000.0, 6000.0),
            "mass_range_kg": (0.0, 5.0),
            **kw,
        },
    )


@pytest_asyncio.fixture
async def h(tmp_path: Path) -> AsyncIterator[Harness]:
    bus = InProcessBus()
    clock = StepClock()
    with OrderStore(tmp_path / "fc.sqlite") as store:
        yield Harness(bus, clock, make_fc(bus, clock, store))


async def _one_order(h: Harness, rid: str = "", distance_m: float = 2000.0) -> int:
    oid = await h.fc.submit(OrderRequest(distance_m=distance_m, mass_kg=1.0, request_id=rid))
    assert oid is not None
    return oid


async def _won_by(h: Harness, uid: int) -> int:
    """A new order, won by ``uid`` (every UAV waiting)."""
    oid = await _one_order(h)
    for u in range(UAVS):
        await h.status(u)
    award = await h.auction({uid: 1.0})
    assert award is not None and award.order_id == oid and award.uav_id == uid
    await h.status(uid, UavState.DELIVER)
    return oid


# -- who may say what -------------------------------------------------------------------


@pytest.mark.asyncio
async def test_a_forged_delivered_for_a_queued_order_does_not_count(h: Harness) -> None:
    oid = await _one_order(h)
    await h.report(oid, 0, "delivered")  # nobody holds it
    assert h.rec(oid).status is OrderStatus.QUEUED
    assert oid in h.fc.fc.queue
    assert h.fc.stats.dropped["not_holder"] == 1


@pytest.mark.asyncio
async def test_only_the_holder_reports_and_only_for_the_state_of_the_order(h: Harness) -> None:
    oid = await _won_by(h, 1)
    await h.report(oid, 2, "delivered")  # another UAV: not counted
    await h.report(oid, 2, "returned")
    assert h.rec(oid).status is OrderStatus.ALLOCATED and h.rec(oid).uav_id == 1
    h.clock.t = 100.0
    await h.report(oid, 1, "aborted")
    await h.report(oid, 1, "delivered")  # an aborted attempt does not deliver
    assert h.rec(oid).status is OrderStatus.ALLOCATED
    assert h.fc.stats.aborted == 1
    assert h.fc.stats.dropped["wrong_state"] == 1
    assert h.fc.stats.dropped["not_holder"] == 2


@pytest.mark.asyncio
async def test_statuses_bids_and_reports_from_outside_the_roster_are_dropped(h: Harness) -> None:
    oid = await _one_order(h)
    await h.status(7)  # UAV 7 is not in the fleet
    assert h.fc.available() == []
    await h.fc.handle(Bid(task_id=1, uav_id=7, value=1.0))
    await h.report(oid, 7, "delivered")
    assert h.fc.stats.dropped["unknown_uav"] == 3
    assert h.rec(oid).status is OrderStatus.QUEUED
    assert 7 not in h.fc.status and 7 not in h.fc.heard_s


@pytest.mark.asyncio
async def test_a_uav_cannot_claim_to_be_missing(h: Harness) -> None:
    await h.status(0, UavState.MISSING, available=False)
    assert 0 not in h.fc.status
    assert h.fc.stats.dropped["invalid"] == 1


# -- the end of the run ---------------------------------------------------------------


@pytest.mark.asyncio
async def test_reports_on_their_way_at_the_horizon_count_and_later_ones_do_not() -> None:
    """An agent's report stamped before the horizon may reach the FC after it (over MQTT,
    a few ms): the FC still takes it while it drains; one stamped at or after the horizon
    is not the run's (the split agent leaves it out of its own counts too)."""
    bus, clock = InProcessBus(), StepClock()
    h = Harness(bus, clock, make_fc(bus, clock, horizon_s=1000.0, drain_s=0.5))
    early, late = await _won_by(h, 0), await _won_by(h, 1)
    clock.t = 1000.0
    run = asyncio.create_task(h.fc.run())
    await asyncio.wait_for(h.fc.done.wait(), 10)  # at the horizon, still listening
    await bus.publish(DeliveryReport(order_id=early, uav_id=0, outcome="delivered", time_s=990.0))
    await bus.publish(DeliveryReport(order_id=late, uav_id=1, outcome="aborted", time_s=1000.0))
    await asyncio.wait_for(run, 10)
    assert h.rec(early).status is OrderStatus.DELIVERED
    assert h.rec(late).status is OrderStatus.ALLOCATED and h.fc.stats.aborted == 0
    assert h.fc.stats.dropped["after_horizon"] == 1


# -- at least once --------------------------------------------------------------------


@pytest.mark.asyncio
async def test_a_redelivered_abort_is_counted_once(h: Harness) -> None:
    oid = await _won_by(h, 0)
    h.clock.t = 300.0
    for _ in range(3):
        await h.report(oid, 0, "aborted", t=300.0)
    h.clock.t = 600.0
    for _ in range(3):
        await h.report(oid, 0, "returned", t=600.0)
    assert h.fc.stats.aborted == 1
    assert h.rec(oid).attempts == 1
    assert h.rec(oid).status is OrderStatus.QUEUED
    assert [e for _, e, _ in h.rec(oid).history] == ["allocated", "aborted", "returned"]
    # won again by the same UAV: a late copy of the first attempt's abort changes nothing
    for u in range(UAVS):
        await h.status(u)
    assert (await h.auction({0: 1.0})) is not None
    await h.report(oid, 0, "aborted", t=300.0)
    assert h.fc.stats.aborted == 1


@pytest.mark.asyncio
async def test_an_abort_overtaken_by_its_return_still_counts_once(h: Harness) -> None:
    oid = await _won_by(h, 2)
    await h.report(oid, 2, "returned", t=700.0)  # reordered: the return first
    await h.report(oid, 2, "aborted", t=500.0)
    await h.report(oid, 2, "aborted", t=500.0)
    assert h.fc.stats.aborted == 1
    assert h.rec(oid).status is OrderStatus.QUEUED


@pytest.mark.asyncio
async def test_a_delivery_is_counted_once_and_never_twice(h: Harness) -> None:
    oid = await _won_by(h, 1)
    for _ in range(3):
        await h.report(oid, 1, "delivered", t=900.0)
    await h.report(oid, 1, "returned", t=950.0)
    assert h.rec(oid).status is OrderStatus.DELIVERED
    assert h.fc.delivery_times_s() == [900.0 - h.rec(oid).order.arrival_s]
    assert h.fc.stats.dropped["duplicate"] + h.fc.stats.dropped["already_delivered"] == 3


@pytest.mark.asyncio
async def test_a_lost_vehicle_counts_once_and_its_order_is_flown_again(h: Harness) -> None:
    oid = await _won_by(h, 0)
    for _ in range(2):
        await h.report(oid, 0, "lost", t=400.0)
    await h.report(-1, 0, "lost", t=400.0)  # another loss report (no order): a new event
    await h.report(-1, 0, "lost", t=400.0)
    assert h.fc.stats.lost == 2
    assert h.rec(oid).status is OrderStatus.QUEUED


@pytest.mark.asyncio
async def test_request_ids_are_taken_once_and_must_be_text(h: Harness) -> None:
    a = await h.fc.submit({"distance_m": 2000, "mass_kg": 1, "request_id": "r-1"})
    b = await h.fc.submit(OrderRequest(distance_m=2000, mass_kg=1, request_id="r-1"))
    assert a is not None and a == b
    assert await h.fc.submit({"distance_m": 2000, "mass_kg": 1, "request_id": 7}) is None
    assert await h.fc.submit({"distance_m": 2000, "mass_kg": 1, "request_id": "\ud800"}) is None
    await h.drain()
    rejected = [m for m in h.out if isinstance(m, OrderRejected)]
    assert [r.request_id for r in rejected] == ["", ""]
    assert "request_id must be a string, got 7" in rejected[0].reason
    assert "lone surrogates" in rejected[1].reason
    assert len(h.fc.fc.records) == 1
    assert h.fc.stats.rejected_orders == 2


@pytest.mark.asyncio
async def test_a_5_mb_order_gets_a_bounded_rejection(h: Harness) -> None:
    huge = json.dumps({"distance_m": 2000, "mass_kg": 1, "note": "x" * 5_000_000}).encode()
    item = decode(huge, topic="fleet/orders/submit")
    assert isinstance(item, InvalidMessage) and item.code == "too_large"
    await h.fc.handle(item)
    await h.drain()
    (rejected,) = [m for m in h.out if isinstance(m, OrderRejected)]
    assert "too large" in rejected.reason
    assert len(json.dumps(rejected.to_dict())) < 1024
    assert h.fc.stats.rejected_orders == 1 and not h.fc.fc.records


ISSUE_9 = [  # (topic, payload): each crashed the FC of 3986b57
    ("fleet/orders/submit", b"[" * 500 + b"]" * 500),
    ("fleet/orders/submit", b'{"distance_m": 1' + b"0" * 400 + b', "mass_kg": 1}'),
    (
        "fleet/orders/submit",
        b'{"type":"order","distance_m":2000,"mass_kg":1,"request_id":"\\ud800"}',
    ),
    ("fleet/uav/0/report", b'{"type":"report","order_id":[1],"uav_id":0,"outcome":"delivered"}'),
    ("fleet/uav/x/status", b'{"type":"status","uav_id":"x","state":"wait","available":true}'),
    (
        "fleet/uav/0/report",
        b'{"type":"report","order_id":0,"uav_id":0,"outcome":"delivered","time_s":1e30}',
    ),
    (
        "fleet/uav/0/report",
        b'{"type":"report","order_id":0,"uav_id":0,"outcome":"delivered","time_s":"abc"}',
    ),
    ("fleet/uav/5/status", b'{"type":"status","uav_id":5,"state":"wait","available":true}'),
    ("fleet/uav/5/bid", b'{"type":"bid","task_id":1,"uav_id":5,"value":0.5}'),
    ("fleet/fc/award", b'{"type":"award","task_id":1,"order_id":0,"uav_id":1,"distance_m":NaN}'),
]


@pytest.mark.asyncio
async def test_every_payload_of_issue_9_is_refused_and_the_books_are_unchanged(
    h: Harness, tmp_path: Path
) -> None:
    oid = await _one_order(h)
    for topic, payload in ISSUE_9:
        await h.fc.handle(decode(payload, topic=topic))
    await h.drain()
    assert h.rec(oid).status is OrderStatus.QUEUED and h.rec(oid).history == []
    assert h.fc.status == {} and h.fc.stats.awards == 0
    assert h.fc.stats.rejected_orders == 3
    assert sum(h.fc.stats.dropped.values()) == len(ISSUE_9)
    assert len([m for m in h.out if isinstance(m, OrderRejected)]) == 3
    # and the store restarts clean
    assert h.fc.store is not None
    path = Path(h.fc.store.path)
    with OrderStore(path) as store:
        again = make_fc(InProcessBus(), StepClock(), store)
    assert again.fc.records == h.fc.fc.records


# -- restarts -------------------------------------------------------------------------


@pytest.mark.asyncio
async def test_counters_task_ids_and_request_ids_survive_a_restart(tmp_path: Path) -> None:
    path = tmp_path / "fc.sqlite"
    bus, clock = InProcessBus(), StepClock()
    with OrderStore(path) as store:
        h = Harness(bus, clock, make_fc(bus, clock, store))
        a = await _won_by(h, 0)
        await h.report(a, 0, "aborted", t=10.0)
        b = await _won_by(h, 1)
        await h.report(a, 0, "returned", t=20.0)
        await h.report(b, 1, "lost", t=30.0)
        await h.fc.submit({"distance_m": -1, "mass_kg": 1})
        await h.fc.submit({"distance_m": 2000, "mass_kg": 1, "request_id": "keep"})
        await h.status(9)
        before = h.fc.stats
        next_task = h.fc.fc.next_task_id
        h.fc.save_counters()
    with OrderStore(path) as store:
        again = make_fc(InProcessBus(), StepClock(), store)
    s = again.stats
    assert (s.aborted, s.lost, s.awards, s.rejected_orders) == (1, 1, 2, 1)
    assert (s.aborted, s.lost, s.awards, s.rejected_orders) == (
        before.aborted,
        before.lost,
        before.awards,
        before.rejected_orders,
    )
    assert s.dropped["unknown_uav"] == 1
    assert again.fc.next_task_id > next_task  # above the whole reserved block
    assert again.request_ids["keep"] in again.fc.records
    assert again.fc.records == h.fc.fc.records
    assert (
        await again.submit({"distance_m": 2000, "mass_kg": 1, "request_id": "keep"})
        == (again.request_ids["keep"])
    )


@pytest.mark.asyncio
async def test_another_fc_announcing_on_the_same_bus_is_noticed_and_the_fc_goes_on(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Two FCs on one prefix: each starts its task ids at a random block and hears its own
    announcements; one with an id it never issued is another FC's, counted and logged as
    an error. What the broker hands the session before the FC announced anything (a
    predecessor's, restarted without a store) is not taken for another FC's."""
    from fleet_controller.runtime.fc_service import TASK_ID_BLOCK, random_first_task_id

    first = random_first_task_id()
    assert first % TASK_ID_BLOCK == 0 and 1 <= first <= MAX_ID // 2
    bus, clock = InProcessBus(), StepClock()
    with OrderStore(tmp_path / "fc.sqlite") as store:
        fc = make_fc(bus, clock, store, first_task_id=first)
        h = Harness(bus, clock, fc)
        assert fc.fc.next_task_id == first
        other = first + 7 * TASK_ID_BLOCK if first < MAX_ID // 4 else first - 7 * TASK_ID_BLOCK

        def task(tid: int) -> TaskAnnouncement:
            return TaskAnnouncement(task_id=tid, order_id=0, distance_m=2000.0, mass_kg=1.0)

        await fc.handle(task(first - 3))  # left for the session before we announced
        assert fc.stats.dropped["other_fc"] == 0
        oid = await _won_by(h, 0)
        await fc.handle(task(first))  # our own, back from the bus
        assert fc.stats.dropped["other_fc"] == 0
        with caplog.at_level(logging.ERROR, logger="fleet_controller.runtime"):
            await fc.handle(task(other))
            await fc.handle(task(other + 1))
        assert fc.stats.dropped["other_fc"] == 2
        errors = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
        assert len(errors) == 1 and f"task {other} " in errors[0], errors
        assert "another FC" in errors[0] and "own prefix" in errors[0]
        # it goes on: its order is delivered and counted
        await h.report(oid, 0, "delivered")
        assert h.rec(oid).status is OrderStatus.DELIVERED
        await fc.handle(task(first + 1_000))  # not issued yet, but in our block: foreign too
        assert fc.stats.dropped["other_fc"] == 3
        next_task = fc.fc.next_task_id
        fc.save_counters()
    with OrderStore(tmp_path / "fc.sqlite") as store:
        again = make_fc(InProcessBus(), StepClock(), store, first_task_id=random_first_task_id())
        # a restart goes on from its store, and its predecessor's ids are its own
        assert again.fc.next_task_id > next_task and again.task_id_origin == first
        await again.handle(task(first))
        assert again.stats.dropped["other_fc"] == 3


def test_first_task_id_is_checked() -> None:
    for bad in (0, -5, MAX_ID, 1.5, True, "7"):
        with pytest.raises(ConfigError, match="first_task_id"):
            make_fc(InProcessBus(), StepClock(), first_task_id=bad)


@pytest.mark.asyncio
async def test_an_award_that_was_never_taken_is_reclaimed(h: Harness) -> None:
    oid = await _one_order(h)
    for u in range(UAVS):
        await h.status(u)
    award = await h.auction({1: 1.0})
    assert award is not None and award.uav_id == 1
    assert 1 not in h.fc.available()  # busy until its status catches up
    await h.fc.handle(Bid(task_id=award.task_id + 1, uav_id=1, value=0.0, kind=BidKind.DECLINE))
    assert h.rec(oid).status is OrderStatus.QUEUED
    assert h.rec(oid).history[-1][1] == "reclaimed"
    assert h.fc.stats.reclaimed == 1
    assert 1 in h.fc.available()


# -- UAVs that are gone -----------------------------------------------------------------


@pytest.mark.asyncio
async def test_a_silent_uav_is_missing_after_its_mission_deadline(h: Harness) -> None:
    oid = await _won_by(h, 0)
    deadline = h.fc.holdings[oid].deadline_s
    assert deadline == pytest.approx(mission_bound_s(2000.0, 90.0))
    h.clock.t = deadline - 1.0  # silent, but the mission could still be flying
    await h.fc.step(h.clock.t)
    assert h.rec(oid).status is OrderStatus.ALLOCATED and 0 not in h.fc.missing
    h.clock.t = deadline + 1.0
    for u in (1, 2):  # the others keep talking
        await h.status(u)
    await h.auction({})  # nobody bids for it now
    assert 0 in h.fc.missing
    assert h.rec(oid).status is OrderStatus.QUEUED
    assert h.rec(oid).history[-1][1] == "missing"
    assert h.fc.status[0][0].state is UavState.MISSING
    # it comes back: taken in again; its late "returned" changes nothing
    await h.report(oid, 0, "returned", t=deadline + 2)
    assert 0 not in h.fc.missing
    assert oid in h.fc.fc.queue and h.rec(oid).status is OrderStatus.QUEUED
    # its late "delivered" counts while nobody else holds the order ...
    await h.report(oid, 0, "delivered", t=deadline - 5)
    assert h.rec(oid).status is OrderStatus.DELIVERED and oid not in h.fc.fc.queue


@pytest.mark.asyncio
async def test_a_late_report_for_a_reclaimed_order_flown_by_another_uav_is_dropped(
    h: Harness,
) -> None:
    oid = await _won_by(h, 0)
    h.clock.t = h.fc.holdings[oid].deadline_s + 1.0
    for u in (1, 2):
        await h.status(u)
    award = await h.auction({2: 1.0})  # 0 is missing: its order is back, and won by 2
    assert award is not None and award.order_id == oid and award.uav_id == 2
    await h.report(oid, 0, "delivered")  # UAV 0 is back, too late
    await h.report(oid, 0, "aborted")
    assert h.rec(oid).status is OrderStatus.ALLOCATED and h.rec(oid).uav_id == 2
    assert h.fc.stats.aborted == 0
    await h.report(oid, 2, "delivered")
    assert h.rec(oid).status is OrderStatus.DELIVERED
    assert [u for _, e, u in h.rec(oid).history if e == "delivered"] == [2]


# -- the orders file ----------------------------------------------------------------------


@pytest.mark.asyncio
async def test_poison_lines_in_the_orders_file_are_skipped_for_good(tmp_path: Path) -> None:
    orders = tmp_path / "orders.jsonl"
    lines = [
        b'{"distance_m": 2000, "mass_kg": 1}',
        b"[" * 100_000 + b"]" * 100_000,
        b"[" * 500 + b"]" * 500,
        b'{"distance_m": 1' + b"0" * 400 + b', "mass_kg": 1}',
        b'{"type":"order","distance_m":2000,"mass_kg":1,"request_id":"\\ud800"}',
        b'{"distance_m": 2000, "mass_kg": 1, "request_id": 12}',
        b'{"distance_m": 1e30, "mass_kg": 1}',
        b"\xff\xfe not utf-8",
        b'{"distance_m": 3000, "mass_kg": 2, "request_id": "last"}',
    ]
    orders.write_bytes(b"\n".join(lines) + b"\n")
    path = tmp_path / "fc.sqlite"
    with OrderStore(path) as store:
        fc = make_fc(InProcessBus(), StepClock(), store)
        await fc.read_orders_file(orders)
        assert fc.stats.rejected_orders == 7
        assert sorted(fc.request_ids) == ["file:0", "last"]
        assert store.get_meta("orders_file_pos") == orders.stat().st_size
    with OrderStore(path) as store:  # a restart reads nothing twice and rejects nothing again
        fc = make_fc(InProcessBus(), StepClock(), store)
        await fc.read_orders_file(orders)
        assert fc.stats.rejected_orders == 7
        assert len(fc.fc.records) == 2


@pytest.mark.asyncio
async def test_an_over_long_line_is_skipped_even_before_it_is_complete(tmp_path: Path) -> None:
    orders = tmp_path / "orders.jsonl"
    orders.write_bytes(b"[" * 20_000)  # no newline yet
    fc = make_fc(InProcessBus(), StepClock())
    await fc.read_orders_file(orders)
    assert fc.stats.rejected_orders == 1 and fc.orders_file_skip
    with orders.open("ab") as f:
        f.write(b"]" * 20_000 + b"\n" + b'{"distance_m": 2000, "mass_kg": 1}\n')
    await fc.read_orders_file(orders)
    assert fc.stats.rejected_orders == 1
    assert len(fc.fc.records) == 1


# -- in the loop: a bus that duplicates, delays and reorders ----------------------------------


async def _fake_fleet(
    stack: AsyncExitStack, sim: SimConfig, clock: ScaledClock
) -> list[FakeVehicle]:
    soh = fleet_soh(sim)
    return [
        await stack.enter_async_context(
            FakeVehicle(
                uav_id=i,
                clock=clock,
                soh=float(soh[i]),
                energy=sim.energy,
                telemetry_period_s=0.004,
            )
        )
        for i in range(sim.uavs)
    ]


def check_books(fc: FcService, log: list[Message]) -> None:
    """Every order counted once: FC books consistent with what the agents reported."""
    reported = {
        (m.order_id, m.uav_id)
        for m in log
        if isinstance(m, DeliveryReport) and m.outcome == "delivered"
    }
    aborts = {
        (m.order_id, m.uav_id, m.time_s)
        for m in log
        if isinstance(m, DeliveryReport) and m.outcome == "aborted"
    }
    for oid, rec in fc.fc.records.items():
        delivered = [u for _, e, u in rec.history if e == "delivered"]
        assert len(delivered) <= 1, rec
        assert (rec.status is OrderStatus.DELIVERED) == (len(delivered) == 1), rec
        if delivered:
            assert (oid, delivered[0]) in reported  # only what a UAV said, for itself
        holder = None
        for _, event, uav in rec.history:
            if event == "allocated":
                assert holder is None, f"order {oid} awarded twice: {rec.history}"
                holder = uav
            elif event in ("returned", "released", "lost", "reclaimed", "missing", "delivered"):
                holder = None
        assert (holder is not None) == (rec.status in (OrderStatus.ALLOCATED, OrderStatus.RESERVED))
        assert (oid in fc.fc.queue) == (rec.status is OrderStatus.QUEUED)
    counted = sum(1 for r in fc.fc.records.values() for _, e, _ in r.history if e == "aborted")
    assert fc.stats.aborted == counted <= len(aborts)


@pytest.mark.parametrize("seed", [1, 2])
def test_duplicating_delaying_reordering_bus_counts_every_order_once(
    tmp_path: Path, seed: int
) -> None:
    # On the virtual clock: the outcome does not depend on how loaded the machine is.
    sim = SimConfig(uavs=4, tau_min=4.0, seed=seed, xi=0.55)
    clock = VirtualClock(1500.0)
    cfg = LiveConfig(sim=sim, hours=2.0, speedup=1500.0, store_path=str(tmp_path / "fc.sqlite"))

    async def main() -> tuple[Any, Any, dict[str, Any]]:
        async with AsyncExitStack() as stack:
            vehicles = await _fake_fleet(stack, sim, clock)
            bus = await stack.enter_async_context(
                FaultyBus(InProcessBus(), duplicate=0.3, delay=0.3, seed=seed)
            )
            async with open_fleet(cfg, bus=bus, vehicles=vehicles, clock=clock) as run:
                await asyncio.wait_for(run.wait(), 120)
            return run, bus, fleet_metrics(run)

    run, bus, m = clock.run(main())
    assert bus.duplicated > 20 and bus.delayed > 20
    assert run.fc is not None
    check_books(run.fc, bus.log)
    assert m["orders"] == m["delivered"] + m["pending"]
    assert m["delivered"] > 0 and m["lost"] == 0
    assert m["stopped_early"] is False
    assert m["dropped"].get("duplicate", 0) > 0  # it did see repeats, and ignored them
    assert m["aborted"] <= sum(u["aborted"] for u in m["uavs"])
    with OrderStore(cfg.store_path) as store:  # a restart from the store is clean
        again = make_fc(InProcessBus(), StepClock(), store)
        assert again.fc.records == run.fc.fc.records
        assert again.stats.aborted == run.fc.stats.aborted
        assert again.stats.awards == run.fc.stats.awards


# -- in the loop: an agent that stops talking in mid-mission ------------------------------------


def test_an_agent_that_stops_talking_mid_mission_loses_its_order_to_another_uav() -> None:
    sim = SimConfig(uavs=4, tau_min=15.0, seed=4, xi=0.55)
    speedup, timeout_s = 400.0, 2.0
    clock = VirtualClock(speedup)
    cfg = LiveConfig(sim=sim, hours=2.0, speedup=speedup)
    killed: dict[str, Any] = {}

    async def main() -> tuple[Any, Any, dict[str, Any]]:
        bus = InProcessBus()
        async with AsyncExitStack() as stack:
            vehicles = await _fake_fleet(stack, sim, clock)
            async with open_fleet(
                cfg, bus=bus, vehicles=vehicles, clock=clock, uav_timeout_s=timeout_s
            ) as run:
                fc = run.fc
                assert fc is not None
                easy = await fc.submit(OrderRequest(distance_m=1200.0, mass_kg=0.5))

                async def kill_its_flyer() -> None:
                    async with bus.subscribe(UavStatus) as sub:
                        async for st in sub:
                            held = fc.holdings.get(easy)  # type: ignore[arg-type]
                            if st.state is UavState.DELIVER and held and held.uav_id == st.uav_id:
                                killed.update(uid=st.uav_id, held=held, t=clock.now())
                                i = [s.uav_id for s in run.agents].index(st.uav_id)
                                run._agent_tasks[i].cancel()  # gone: not brought home, no word
                                return

                killer = asyncio.create_task(kill_its_flyer(), name="test.killer")
                await asyncio.wait_for(run.wait(), 120)
                killer.cancel()
            return run, fc, fleet_metrics(run)

    _, fc, m = clock.run(main())
    assert killed, "nobody flew the easy order"
    uid, held = killed["uid"], killed["held"]
    rec = fc.fc.records[held.order_id]
    taken = [t for t, e, _ in rec.history if e == "missing"]
    assert taken, rec.history
    # back in the queue at the first slot after the deadline once it has been silent
    due = max(held.deadline_s, killed["t"] + timeout_s * speedup)
    assert held.deadline_s < taken[0] <= due + 2 * cfg.bid_window_s * speedup + 10.0
    i = [e for _, e, _ in rec.history].index("missing")
    later = [u for _, e, u in rec.history[i:] if e == "allocated"]
    assert later and uid not in later  # flown by another UAV
    assert rec.status is OrderStatus.DELIVERED and rec.uav_id != uid, rec.history
    assert uid in m["missing"]
    assert m["orders"] == m["delivered"] + m["pending"]


@pytest.mark.asyncio
async def test_an_order_may_give_its_customer_by_latitude_and_longitude(h: Harness) -> None:
    """Issue 12.6: ``lat_deg``/``lon_deg`` instead of ``distance_m``/``bearing_deg``, placed
    from the FC's home; refused with a reason naming the value when it cannot be placed."""
    from fleet_controller.core.geo import destination

    home = (-35.363261, 149.165230)
    lat, lon = destination(home, 120.0, 2500.0)
    assert await h.fc.submit({"lat_deg": lat, "lon_deg": lon, "mass_kg": 1.0}) is None
    h.fc.home = home  # as FcService(home=...) sets it
    oid = await h.fc.submit({"lat_deg": lat, "lon_deg": lon, "mass_kg": 1.0, "request_id": "c"})
    assert oid is not None
    o = h.rec(oid).order
    assert o.distance_m == pytest.approx(2500.0, abs=1e-6)
    assert o.bearing_deg == pytest.approx(120.0, abs=1e-9)
    far = destination(home, 0.0, 9000.0)
    bad = [
        {"lat_deg": lat, "mass_kg": 1.0},  # no lon_deg
        {"lat_deg": 91.0, "lon_deg": lon, "mass_kg": 1.0},
        {"lat_deg": lat, "lon_deg": lon, "distance_m": 2000, "mass_kg": 1.0},
        {"lat_deg": True, "lon_deg": lon, "mass_kg": 1.0},
        {"lat_deg": far[0], "lon_deg": far[1], "mass_kg": 1.0},
        {"lat_deg": lat, "lon_deg": lon, "mass_kg": 99.0},  # placed, then the mass range
    ]
    for order in bad:
        assert await h.fc.submit(order) is None, order
    await h.drain()
    reasons = [m.reason for m in h.out if isinstance(m, OrderRejected)]
    assert len(reasons) == 1 + len(bad)
    assert "--home" in reasons[0]
    assert "lon_deg must be a finite number, got None" in reasons[1]
    assert "lat_deg=91 is outside [-90, 90]" in reasons[2]
    assert "not both (distance_m)" in reasons[3]
    assert "lat_deg must be a finite number, got True" in reasons[4]
    assert "9000 m from the FC" in reasons[5]
    assert "mass_kg=99" in reasons[6]
    assert len(h.fc.fc.records) == 1
