"""Frozen messages exchanged between the fulfilment centre (FC) and the UAV agents.

The same types travel over the in-process bus, over MQTT (as JSON) and through the fast
simulator, so a run in any mode speaks one vocabulary.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from enum import StrEnum
from typing import Any, ClassVar, Self

__all__ = [
    "MESSAGE_TYPES",
    "Award",
    "Bid",
    "BidKind",
    "DeliveryReport",
    "Message",
    "OrderRejected",
    "OrderRequest",
    "TaskAnnouncement",
    "UavStatus",
    "message_from_dict",
]


def _finite(name: str, value: float) -> None:
    if type(value) is float and value - value == 0.0:  # the common case, fast
        return
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")


class Message:
    """Base of every bus message: ``to_dict``/``from_dict`` with a ``type`` tag."""

    __slots__ = ()
    TYPE: ClassVar[str]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict with a ``type`` key (non-finite floats become ``None``)."""
        d = asdict(self)  # type: ignore[call-overload]
        for k, v in d.items():
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None
        d["type"] = self.TYPE
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Self:
        """Build the message from :meth:`to_dict` output; unknown keys are an error."""
        body = {k: v for k, v in data.items() if k != "type"}
        names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        extra = set(body) - names
        if extra:
            raise ValueError(f"{cls.__name__}: unknown fields {sorted(extra)}")
        if "kind" in body and cls is Bid:
            body["kind"] = BidKind(body["kind"])
        for f in fields(cls):  # type: ignore[arg-type]
            if body.get(f.name, 0) is None and isinstance(f.default, float):
                body[f.name] = math.nan  # a measurement that was not available
        return cls(**body)


@dataclass(frozen=True, slots=True, kw_only=True)
class TaskAnnouncement(Message):
    """The FC advertises one delivery task to the UAVs at the FC."""

    TYPE: ClassVar[str] = "task"
    task_id: int
    order_id: int
    distance_m: float
    mass_kg: float
    bearing_deg: float = 0.0
    time_s: float = 0.0

    def __post_init__(self) -> None:
        _finite("distance_m", self.distance_m)
        _finite("mass_kg", self.mass_kg)
        if self.distance_m < 0:
            raise ValueError(f"distance_m must be >= 0, got {self.distance_m!r}")
        if self.mass_kg < 0:
            raise ValueError(f"mass_kg must be >= 0, got {self.mass_kg!r}")


class BidKind(StrEnum):
    """An immediate bid, a reservation bid (Sec. 5.4), or an explicit "no bid".

    ``DECLINE`` lets the FC close an auction as soon as every UAV at the FC has answered
    instead of waiting for the bid window to time out; it never wins.
    """

    NOW = "now"
    RESERVATION = "reservation"
    DECLINE = "decline"


@dataclass(frozen=True, slots=True, kw_only=True)
class Bid(Message):
    """A UAV's bid for a task. For reservations ``value`` is the forecast wait (s)."""

    TYPE: ClassVar[str] = "bid"
    task_id: int
    uav_id: int
    value: float
    kind: BidKind = BidKind.NOW
    soc_percent: float = math.nan

    def __post_init__(self) -> None:
        _finite("value", self.value)


@dataclass(frozen=True, slots=True, kw_only=True)
class Award(Message):
    """The FC tells the winner (and everyone listening) who got the task."""

    TYPE: ClassVar[str] = "award"
    task_id: int
    order_id: int
    uav_id: int
    kind: str = BidKind.NOW.value
    distance_m: float = 0.0
    mass_kg: float = 0.0
    bearing_deg: float = 0.0


@dataclass(frozen=True, slots=True, kw_only=True)
class DeliveryReport(Message):
    """A UAV reports the outcome of an attempt (and its return to the FC)."""

    TYPE: ClassVar[str] = "report"
    order_id: int
    uav_id: int
    outcome: str  # "delivered" | "aborted" | "returned" | "lost" | "released"
    time_s: float = 0.0

    OUTCOMES: ClassVar[frozenset[str]] = frozenset(
        {"delivered", "aborted", "returned", "lost", "released"}
    )

    def __post_init__(self) -> None:
        if self.outcome not in self.OUTCOMES:
            raise ValueError(
                f"outcome must be one of {sorted(self.OUTCOMES)}, got {self.outcome!r}"
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class UavStatus(Message):
    """An agent's liveness and availability, published on change and periodically.

    ``available`` is true when the UAV waits at the FC and its vehicle link is healthy; the
    FC only advertises while some UAV is available (rule (i)) and withdraws a UAV whose
    status stops or says ``available=False``.
    """

    TYPE: ClassVar[str] = "status"
    uav_id: int
    state: str
    available: bool
    soc_percent: float = math.nan
    time_s: float = 0.0
    reason: str = ""


@dataclass(frozen=True, slots=True, kw_only=True)
class OrderRequest(Message):
    """An order submitted while running (MQTT topic or JSON lines file)."""

    TYPE: ClassVar[str] = "order"
    distance_m: float
    mass_kg: float
    bearing_deg: float = 0.0
    request_id: str = ""

    def __post_init__(self) -> None:
        _finite("distance_m", self.distance_m)
        _finite("mass_kg", self.mass_kg)
        _finite("bearing_deg", self.bearing_deg)
        if self.distance_m <= 0:
            raise ValueError(f"distance_m must be > 0, got {self.distance_m!r}")
        if self.mass_kg < 0:
            raise ValueError(f"mass_kg must be >= 0, got {self.mass_kg!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class OrderRejected(Message):
    """The FC refused a submitted order; ``reason`` says why."""

    TYPE: ClassVar[str] = "rejected"
    reason: str
    request: dict[str, Any] = field(default_factory=dict)
    request_id: str = ""


#: Every message type, in a stable order.
MESSAGE_TYPES: tuple[type[Message], ...] = (
    TaskAnnouncement,
    Bid,
    Award,
    DeliveryReport,
    UavStatus,
    OrderRequest,
    OrderRejected,
)

_TYPES: dict[str, type[Message]] = {c.TYPE: c for c in MESSAGE_TYPES}


def message_from_dict(data: dict[str, Any]) -> Message:
    """Decode any message from its dict form (dispatch on ``type``)."""
    kind = data.get("type")
    if kind not in _TYPES:
        raise ValueError(f"unknown message type {kind!r}")
    return _TYPES[kind].from_dict(data)
