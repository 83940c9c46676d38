"""The Bus seam between the FC and the UAV agents: publish/subscribe of frozen messages.

Implementations: :class:`InProcessBus` (the default, one process) and
:class:`fleet_controller.mqtt.MqttBus` (aiomqtt, for a fleet whose agents run on companion
computers). Both route by the same topic layout (``prefix`` defaults to ``fleet``):

==================================  ===================  ===========================
topic                               message              from -> to
==================================  ===================  ===========================
``{prefix}/fc/task``                TaskAnnouncement     FC -> agents
``{prefix}/uav/{uav_id}/bid``       Bid                  agent -> FC
``{prefix}/fc/award``               Award                FC -> agents
``{prefix}/uav/{uav_id}/report``    DeliveryReport       agent -> FC
``{prefix}/uav/{uav_id}/status``    UavStatus            agent -> FC
``{prefix}/orders/submit``          OrderRequest         anyone -> FC
``{prefix}/orders/rejected``        OrderRejected        FC -> anyone
==================================  ===================  ===========================

Payloads are the messages' ``to_dict()`` as UTF-8 JSON. A subscription is registered
when it is entered (for MQTT: once the broker has confirmed it), so nothing published
after ``async with bus.subscribe(...)`` has been entered is missed::

    async with bus.subscribe(TaskAnnouncement, Award) as sub:
        async for msg in sub:
            ...
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from types import TracebackType
from typing import Protocol, Self

from fleet_controller.messages import (
    Award,
    Bid,
    DeliveryReport,
    Message,
    OrderRejected,
    OrderRequest,
    TaskAnnouncement,
    UavStatus,
)

__all__ = ["Bus", "InProcessBus", "Subscription", "topic_filter", "topic_for"]

_PER_UAV = {Bid: "bid", DeliveryReport: "report", UavStatus: "status"}
_FIXED = {
    TaskAnnouncement: "fc/task",
    Award: "fc/award",
    OrderRequest: "orders/submit",
    OrderRejected: "orders/rejected",
}


def topic_for(msg: Message, prefix: str = "fleet") -> str:
    """The topic a message is published on."""
    kind = type(msg)
    if kind in _PER_UAV:
        return f"{prefix}/uav/{msg.uav_id}/{_PER_UAV[kind]}"  # type: ignore[attr-defined]
    return f"{prefix}/{_FIXED[kind]}"


def topic_filter(kind: type[Message], prefix: str = "fleet") -> str:
    """The MQTT subscription filter for every message of ``kind``."""
    if kind in _PER_UAV:
        return f"{prefix}/uav/+/{_PER_UAV[kind]}"
    return f"{prefix}/{_FIXED[kind]}"


class Subscription(Protocol):
    """An async-iterable stream of messages of the subscribed types."""

    async def __aenter__(self) -> Self: ...  # pragma: no cover - protocol

    async def __aexit__(self, *exc: object) -> None: ...  # pragma: no cover - protocol

    def __aiter__(self) -> AsyncIterator[Message]: ...  # pragma: no cover - protocol


class Bus(Protocol):
    """Publish/subscribe of :mod:`fleet_controller.messages` (an async context manager)."""

    async def __aenter__(self) -> Self: ...  # pragma: no cover - protocol

    async def __aexit__(self, *exc: object) -> None: ...  # pragma: no cover - protocol

    async def publish(self, msg: Message) -> None:
        """Send ``msg`` to every current subscriber of its type (at least once)."""
        ...  # pragma: no cover - protocol

    def subscribe(self, *kinds: type[Message]) -> Subscription:
        """A subscription to messages of ``kinds`` (all types if none given)."""
        ...  # pragma: no cover - protocol


class _Sub:
    __slots__ = ("_bus", "_kinds", "_queue")

    def __init__(self, bus: InProcessBus, kinds: tuple[type[Message], ...]) -> None:
        self._bus = bus
        self._kinds = kinds
        self._queue: asyncio.Queue[Message | None] = asyncio.Queue()
        bus._subs.append(self)

    def wants(self, msg: Message) -> bool:
        return not self._kinds or isinstance(msg, self._kinds)

    async def __aenter__(self) -> _Sub:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self in self._bus._subs:
            self._bus._subs.remove(self)

    def __aiter__(self) -> AsyncIterator[Message]:
        return self._iter()

    async def _iter(self) -> AsyncIterator[Message]:
        while True:
            msg = await self._queue.get()
            if msg is None:
                return
            yield msg


class InProcessBus:
    """All subscribers in one event loop; delivery is immediate, ordered and lossless."""

    def __init__(self) -> None:
        self._subs: list[_Sub] = []
        self.published = 0

    async def __aenter__(self) -> InProcessBus:
        return self

    async def __aexit__(self, *exc: object) -> None:
        for sub in list(self._subs):
            sub._queue.put_nowait(None)
        self._subs.clear()

    async def publish(self, msg: Message) -> None:
        """Deliver to every matching subscriber."""
        self.published += 1
        for sub in self._subs:
            if sub.wants(msg):
                sub._queue.put_nowait(msg)

    def subscribe(self, *kinds: type[Message]) -> _Sub:
        """A new subscription (registered immediately)."""
        return _Sub(self, kinds)
