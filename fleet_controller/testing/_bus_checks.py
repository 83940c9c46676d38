"""The conformance suite of the Bus seam, modelled on trio's ``check_*_stream`` functions.

``await check_bus(make_bus)`` runs every check against a fresh bus from ``make_bus`` and
raises ``AssertionError`` naming the check that failed. The contract it checks is the one
every :class:`~fleet_controller.transports.bus.Bus` promises:

- every message type round-trips equal (NaN fields compare equal to NaN);
- a subscription gets only the types it asked for (all types if none);
- several subscribers each get every message;
- nothing published after ``async with bus.subscribe(...)`` has been entered is missed;
- per-UAV messages keep their UAV (the topic is ``{prefix}/uav/{uav_id}/...``);
- a subscription that has exited gets nothing more, while the others still do;
- messages from one publisher on one topic arrive in the order they were published.

Delivery is at least once, so the checks tolerate duplicates of a message but never a
loss or a reordering among the first arrivals.
"""

from __future__ import annotations

import asyncio
import inspect
import json
import math
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from contextlib import AbstractAsyncContextManager, asynccontextmanager, suppress
from typing import Any

from fleet_controller.core.messages import (
    Award,
    Bid,
    BidKind,
    DeliveryReport,
    Message,
    OrderRejected,
    OrderRequest,
    TaskAnnouncement,
    UavStatus,
)
from fleet_controller.transports.bus import Bus, topic_for

__all__ = ["check_bus", "sample_messages"]

MakeBus = Callable[[], AbstractAsyncContextManager[Any] | Awaitable[Any] | Bus]


def sample_messages() -> list[Message]:
    """One or more messages of every type, defaults (NaN included) and edge values."""
    return [
        TaskAnnouncement(task_id=1, order_id=7, distance_m=1234.5, mass_kg=2.25),
        TaskAnnouncement(
            task_id=2, order_id=8, distance_m=0.0, mass_kg=0.0, bearing_deg=359.9, time_s=2.0
        ),
        Bid(task_id=1, uav_id=3, value=0.75),
        Bid(task_id=1, uav_id=4, value=-1.5, kind=BidKind.RESERVATION, soc_percent=88.5),
        Bid(task_id=2, uav_id=5, value=0.0, kind=BidKind.DECLINE, soc_percent=12.0),
        Award(task_id=1, order_id=7, uav_id=3, distance_m=1234.5, mass_kg=2.25),
        DeliveryReport(order_id=7, uav_id=3, outcome="delivered", time_s=950.25),
        DeliveryReport(order_id=8, uav_id=4, outcome="aborted"),
        UavStatus(uav_id=3, state="wait", available=True, soc_percent=97.0, time_s=4.0),
        UavStatus(uav_id=12, state="prepare", available=False, reason="low battery: 19 %"),
        OrderRequest(distance_m=2000.0, mass_kg=1.0, bearing_deg=45.0, request_id="r-1"),
        OrderRequest(distance_m=1.5, mass_kg=0.0),
        OrderRejected(
            reason="distance_m must be > 0, got -1",
            request={"distance_m": -1, "mass_kg": 1, "note": ["ünïcødé", None, True]},
            request_id="r-2",
        ),
    ]


def _canon(value: Any) -> Any:
    if isinstance(value, float) and math.isnan(value):
        return "<nan>"
    if isinstance(value, dict):
        return {k: _canon(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_canon(v) for v in value]
    return value


def _key(msg: Message) -> str:
    return json.dumps(_canon(msg.to_dict()), sort_keys=True)


def same_message(a: Message, b: Message) -> bool:
    """Equal type and fields, with NaN equal to NaN."""
    return type(a) is type(b) and _key(a) == _key(b)


@asynccontextmanager
async def _open(make_bus: MakeBus) -> AsyncIterator[Any]:
    made: Any = make_bus()
    if inspect.isawaitable(made):
        made = await made
    async with made as bus:
        yield made if bus is None else bus


async def _collect(sub: Any, want: Sequence[Message]) -> list[Message]:
    """Messages of ``sub`` until each of ``want`` has arrived (repeats and extras kept)."""
    got: list[Message] = []
    missing = {_key(m) for m in want}
    if not missing:
        return got
    async for msg in sub:
        got.append(msg)
        missing.discard(_key(msg))
        if not missing:
            break
    return got


async def _collect_until(sub: Any, last: Message) -> list[Message]:
    """Messages of ``sub`` up to and including one equal to ``last``."""
    got: list[Message] = []
    want = _key(last)
    async for msg in sub:
        got.append(msg)
        if _key(msg) == want:
            break
    return got


def _assert_same_list(got: Sequence[Message], want: Sequence[Message], what: str) -> None:
    """``got`` is ``want`` in order, apart from repeats (delivery is at least once)."""
    firsts = list(dict.fromkeys(_key(g) for g in got))
    wanted = [_key(m) for m in want]
    missing = [m for m, k in zip(want, wanted, strict=True) if k not in firsts]
    extra = sorted(set(firsts) - set(wanted))
    assert not missing and not extra, f"{what}: missing {missing}, unexpected {extra}"
    assert firsts == wanted, f"{what}: out of order: got {firsts}, want {wanted}"


# -- the checks -------------------------------------------------------------------------


async def _round_trip(make_bus: MakeBus) -> None:
    msgs = sample_messages()
    async with _open(make_bus) as bus, bus.subscribe() as sub:
        for msg in msgs:
            await bus.publish(msg)
        got = await _collect(sub, msgs)
    for kind in {type(m) for m in msgs}:
        _assert_same_list(
            [g for g in got if type(g) is kind],
            [m for m in msgs if type(m) is kind],
            f"round trip of {kind.__name__}",
        )


async def _type_filter(make_bus: MakeBus) -> None:
    msgs = sample_messages()
    marker = Award(task_id=99, order_id=99, uav_id=99)
    async with (
        _open(make_bus) as bus,
        bus.subscribe(TaskAnnouncement, Award) as fc_side,
        bus.subscribe(Bid) as bids,
    ):
        for msg in [*msgs, marker, Bid(task_id=99, uav_id=99, value=1.0)]:
            await bus.publish(msg)
        got = await _collect_until(fc_side, marker)
        got_bids = await _collect_until(bids, Bid(task_id=99, uav_id=99, value=1.0))
    want = [m for m in msgs if isinstance(m, TaskAnnouncement | Award)]
    _assert_same_list([g for g in got if not same_message(g, marker)], want, "type filter")
    want_bids = [m for m in msgs if isinstance(m, Bid)]
    _assert_same_list(got_bids[:-1], want_bids, "type filter (Bid)")


async def _fan_out(make_bus: MakeBus) -> None:
    msgs = [
        TaskAnnouncement(task_id=i, order_id=i, distance_m=100.0 * i, mass_kg=1) for i in range(20)
    ]
    async with (
        _open(make_bus) as bus,
        bus.subscribe(TaskAnnouncement) as a,
        bus.subscribe(TaskAnnouncement) as b,
        bus.subscribe() as c,
    ):
        for msg in msgs:
            await bus.publish(msg)
        for name, sub in (("first", a), ("second", b), ("catch-all", c)):
            _assert_same_list(await _collect(sub, msgs), msgs, f"fan-out ({name})")


async def _nothing_missed_after_subscribe(make_bus: MakeBus) -> None:
    msgs = [
        OrderRequest(distance_m=1000.0 + i, mass_kg=0.5, request_id=f"burst-{i}")
        for i in range(200)
    ]
    async with _open(make_bus) as bus:
        async with bus.subscribe(OrderRequest) as sub:
            for msg in msgs:  # at once: no sleep between entering and publishing
                await bus.publish(msg)
            got = await _collect_until(sub, msgs[-1])
        _assert_same_list(got, msgs, "burst right after subscribe")


async def _per_uav_topics(make_bus: MakeBus) -> None:
    uavs = (0, 1, 7, 42)
    msgs: list[Message] = []
    for u in uavs:
        msgs += [
            Bid(task_id=10, uav_id=u, value=u / 100),
            DeliveryReport(order_id=100 + u, uav_id=u, outcome="returned"),
            UavStatus(uav_id=u, state="wait", available=u % 2 == 0),
        ]
    topics = {topic_for(m) for m in msgs}
    assert topics == {f"fleet/uav/{u}/{k}" for u in uavs for k in ("bid", "report", "status")}, (
        f"per-UAV topics: {sorted(topics)}"
    )
    async with _open(make_bus) as bus, bus.subscribe(Bid, DeliveryReport, UavStatus) as sub:
        for msg in msgs:
            await bus.publish(msg)
        got = await _collect(sub, msgs)
    for u in uavs:
        for kind in (Bid, DeliveryReport, UavStatus):
            _assert_same_list(
                [g for g in got if type(g) is kind and g.uav_id == u],  # type: ignore[attr-defined]
                [m for m in msgs if type(m) is kind and m.uav_id == u],  # type: ignore[attr-defined]
                f"per-UAV routing of {kind.__name__} from UAV {u}",
            )


async def _exit_stops_delivery(make_bus: MakeBus) -> None:
    before = TaskAnnouncement(task_id=1, order_id=1, distance_m=1.0, mass_kg=1.0)
    after = TaskAnnouncement(task_id=2, order_id=2, distance_m=2.0, mass_kg=1.0)
    marker = TaskAnnouncement(task_id=3, order_id=3, distance_m=3.0, mass_kg=1.0)
    async with _open(make_bus) as bus, bus.subscribe(TaskAnnouncement) as stays:
        leaver = bus.subscribe(TaskAnnouncement)
        late: list[Message] = []

        async def drain() -> None:
            async for msg in leaver:
                late.append(msg)

        async with leaver:
            await bus.publish(before)
            assert same_message((await _collect(leaver, [before]))[0], before), "before exit"
            drainer = asyncio.create_task(drain(), name="check_bus.exit_stops_delivery.drain")
            await asyncio.sleep(0)
        try:
            await bus.publish(after)
            await bus.publish(marker)
            got = await _collect_until(stays, marker)
            for _ in range(5):  # let any (wrong) late delivery reach the drainer
                await asyncio.sleep(0)
            assert not late, f"an exited subscription still got {late}"
            _assert_same_list(got, [before, after, marker], "the subscription that stayed")
        finally:
            drainer.cancel()
            with suppress(asyncio.CancelledError):
                await drainer


async def _order_per_publisher(make_bus: MakeBus) -> None:
    tasks = [
        TaskAnnouncement(task_id=i, order_id=i, distance_m=10.0, mass_kg=1) for i in range(100)
    ]
    bids = [Bid(task_id=i, uav_id=9, value=i / 10) for i in range(100)]
    mixed = [m for pair in zip(tasks, bids, strict=True) for m in pair]
    async with _open(make_bus) as bus, bus.subscribe(TaskAnnouncement, Bid) as sub:
        for msg in mixed:
            await bus.publish(msg)
        got = await _collect(sub, mixed)
    _assert_same_list([g for g in got if isinstance(g, TaskAnnouncement)], tasks, "task order")
    _assert_same_list([g for g in got if isinstance(g, Bid)], bids, "bid order")


CHECKS: tuple[Callable[[MakeBus], Awaitable[None]], ...] = (
    _round_trip,
    _type_filter,
    _fan_out,
    _nothing_missed_after_subscribe,
    _per_uav_topics,
    _exit_stops_delivery,
    _order_per_publisher,
)


async def check_bus(make_bus: MakeBus, *, timeout_s: float = 20.0) -> None:
    """Run the Bus conformance suite.

    Args:
        make_bus: Called once per check; returns a fresh bus to enter with ``async with``:
            a bus object (e.g. ``InProcessBus``), an async context manager that yields
            one, or an awaitable of either.
        timeout_s: A check that waits longer than this for a message fails (a lost
            message otherwise shows up as a wait that never ends).

    Raises:
        AssertionError: a check failed; the message starts with the check's name.
    """
    for check in CHECKS:
        name = check.__name__.lstrip("_")
        try:
            async with asyncio.timeout(timeout_s):
                await check(make_bus)
        except TimeoutError:
            raise AssertionError(f"check_bus {name}: no message within {timeout_s:g} s") from None
        except AssertionError as exc:
            raise AssertionError(f"check_bus {name}: {exc}") from exc
