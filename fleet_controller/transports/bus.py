"""The Bus seam between the FC and the UAV agents: publish/subscribe of frozen messages.

Implementations: :class:`InProcessBus` (the default, one process) and
:class:`fleet_controller.transports.mqtt.MqttBus` (aiomqtt, for a fleet whose agents run on
companion computers). Both route by the same topic layout (``prefix`` defaults to ``fleet``):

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

Payloads are the messages' ``to_dict()`` as UTF-8 JSON. Every payload that arrives from
outside is read by :func:`decode`, the same function for both buses: a message that is
not valid (see :func:`fleet_controller.core.messages.parse_message`), or whose topic does
not match it (a bid from UAV 3 on ``{prefix}/uav/2/bid``), becomes an
:class:`~fleet_controller.core.messages.InvalidMessage`, counted by reason and handed only
to subscriptions that ask for ``InvalidMessage`` (the FC answers bad order submissions
with an ``OrderRejected``). A subscription is registered
when it is entered (for MQTT: once the broker has confirmed it), so nothing published
after ``async with bus.subscribe(...)`` has been entered is missed::

    async with bus.subscribe(TaskAnnouncement, Award) as sub:
        async for msg in sub:
            ...
"""

from __future__ import annotations

import asyncio
import logging
from collections import Counter
from collections.abc import AsyncIterator, Mapping
from dataclasses import replace
from types import TracebackType
from typing import Any, Protocol, Self

from fleet_controller.core.messages import (
    MESSAGE_TYPES,
    Award,
    Bid,
    DeliveryReport,
    InvalidMessage,
    Message,
    OrderRejected,
    OrderRequest,
    TaskAnnouncement,
    UavStatus,
    parse_message,
)
from fleet_controller.core.validation import log_worthy, short_repr

__all__ = [
    "Bus",
    "InProcessBus",
    "Subscription",
    "decode",
    "kind_for_topic",
    "note_invalid",
    "topic_filter",
    "topic_for",
]

_log = logging.getLogger(__name__)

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


_BY_SUFFIX = {v: k for k, v in _PER_UAV.items()}
_BY_FIXED = {v: k for k, v in _FIXED.items()}


def kind_for_topic(topic: str, prefix: str = "fleet") -> type[Message] | None:
    """The message type that travels on ``topic``, or ``None`` if it is not one of ours."""
    if not topic.startswith(prefix + "/"):
        return None
    rest = topic[len(prefix) + 1 :]
    if rest in _BY_FIXED:
        return _BY_FIXED[rest]
    parts = rest.split("/")
    if len(parts) == 3 and parts[0] == "uav" and parts[2] in _BY_SUFFIX:
        return _BY_SUFFIX[parts[2]]
    return None


def decode(
    payload: bytes | bytearray | memoryview | str | Mapping[str, Any],
    *,
    topic: str | None = None,
    prefix: str = "fleet",
) -> Message | InvalidMessage:
    """Read a payload from outside: the message, or an :class:`InvalidMessage` saying why not.

    With a ``topic`` the message must be of the type that topic carries and belong on
    exactly that topic (per-UAV topics name the sender's id). Never raises.
    """
    expect = None
    if topic is not None:
        expect = kind_for_topic(topic, prefix)
        if expect is None:
            reason = f"no message travels on {short_repr(topic)}"
            return InvalidMessage(code="unknown_topic", reason=reason, topic=topic)
    msg = parse_message(payload, expect=expect)
    if isinstance(msg, InvalidMessage):
        return msg if topic is None else replace(msg, topic=topic)
    if topic is not None and topic_for(msg, prefix) != topic:
        return InvalidMessage(
            code="wrong_topic",
            reason=f"a {type(msg).__name__} from {topic_for(msg, prefix)!r} arrived on "
            f"{short_repr(topic)}",
            type=msg.TYPE,
            topic=topic,
        )
    return msg


def note_invalid(counts: Counter[str], bad: InvalidMessage, where: object) -> None:
    """Count ``bad`` by reason and log it (the 1st, 10th, 100th, ... of each reason)."""
    counts[bad.code] += 1
    n = counts[bad.code]
    if log_worthy(n):
        _log.warning(
            "%r: dropped invalid input (%s, %d so far)%s: %s",
            where,
            bad.code,
            n,
            f" on {bad.topic!r}" if bad.topic else "",
            bad.reason,
        )


class Subscription(Protocol):
    """An async-iterable stream of messages of the subscribed types."""

    async def __aenter__(self) -> Self: ...  # pragma: no cover - protocol

    async def __aexit__(self, *exc: object) -> None: ...  # pragma: no cover - protocol

    def __aiter__(self) -> AsyncIterator[Message]: ...  # pragma: no cover - protocol


class Bus(Protocol):
    """Publish/subscribe of :mod:`fleet_controller.core.messages` (an async context manager)."""

    async def __aenter__(self) -> Self: ...  # pragma: no cover - protocol

    async def __aexit__(self, *exc: object) -> None: ...  # pragma: no cover - protocol

    async def publish(self, msg: Message) -> None:
        """Send ``msg`` to every current subscriber of its type (at least once)."""
        ...  # pragma: no cover - protocol

    def subscribe(self, *kinds: type[Message] | type[InvalidMessage]) -> Subscription:
        """A subscription to messages of ``kinds`` (all message types if none given).

        ``InvalidMessage`` among ``kinds`` also brings what arrived but did not decode.
        """
        ...  # pragma: no cover - protocol


class _Sub:
    __slots__ = ("_bus", "_kinds", "_queue")

    def __init__(
        self, bus: InProcessBus, kinds: tuple[type[Message] | type[InvalidMessage], ...]
    ) -> None:
        self._bus = bus
        self._kinds = kinds
        self._queue: asyncio.Queue[Message | InvalidMessage | None] = asyncio.Queue()
        bus._subs.append(self)
        bus._by_type.clear()

    def wants_type(self, kind: type) -> bool:
        return issubclass(kind, self._kinds or MESSAGE_TYPES)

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
            self._bus._by_type.clear()

    def __aiter__(self) -> AsyncIterator[Message]:
        return self._iter()

    async def _iter(self) -> AsyncIterator[Message]:
        while True:
            msg = await self._queue.get()
            if msg is None:
                return
            yield msg


class InProcessBus:
    """All subscribers in one event loop; delivery is immediate, ordered and lossless.

    A message object is valid by construction; raw input (bytes, text or a dict, given to
    :meth:`publish` or :meth:`publish_raw`) is read by :func:`decode` as MQTT payloads are.
    ``invalid`` counts what did not decode, by reason.
    """

    def __init__(self, prefix: str = "fleet") -> None:
        self._subs: list[_Sub] = []
        # the subscribers of each message type, in subscription order (cleared when the
        # subscriptions change): a fleet's hundreds of bids per task are not each matched
        # against every agent's subscription
        self._by_type: dict[type, list[_Sub]] = {}
        self.prefix = prefix
        self.published = 0
        self.invalid: Counter[str] = Counter()

    def __repr__(self) -> str:
        return f"InProcessBus(prefix={self.prefix!r})"

    async def __aenter__(self) -> InProcessBus:
        return self

    async def __aexit__(self, *exc: object) -> None:
        for sub in list(self._subs):
            sub._queue.put_nowait(None)
        self._subs.clear()
        self._by_type.clear()

    async def publish(self, msg: Message | bytes | str | Mapping[str, Any]) -> None:
        """Deliver to every matching subscriber; raw input is decoded first.

        Raises:
            TypeError: ``msg`` is neither a message nor raw input.
        """
        if not isinstance(msg, Message):
            if not isinstance(msg, bytes | bytearray | memoryview | str | Mapping):
                raise TypeError(f"cannot publish {short_repr(msg)}: not a bus message")
            await self.publish_raw(None, msg)
            return
        self._deliver(msg)

    async def publish_raw(
        self, topic: str | None, payload: bytes | bytearray | memoryview | str | Mapping[str, Any]
    ) -> None:
        """Deliver what ``payload`` decodes to, as if it had arrived on ``topic`` over MQTT."""
        msg = decode(payload, topic=topic, prefix=self.prefix)
        if isinstance(msg, InvalidMessage):
            note_invalid(self.invalid, msg, self)
        self._deliver(msg)

    def _deliver(self, msg: Message | InvalidMessage) -> None:
        self.published += 1
        kind = type(msg)
        subs = self._by_type.get(kind)
        if subs is None:
            subs = self._by_type[kind] = [s for s in self._subs if s.wants_type(kind)]
        for sub in subs:
            sub._queue.put_nowait(msg)

    def subscribe(self, *kinds: type[Message] | type[InvalidMessage]) -> _Sub:
        """A new subscription (registered immediately); ``InvalidMessage`` only if asked."""
        return _Sub(self, kinds)
