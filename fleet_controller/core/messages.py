"""Frozen messages exchanged between the fulfilment centre (FC) and the UAV agents.

The same types travel over the in-process bus, over MQTT (as JSON) and through the fast
simulator, so a run in any mode speaks one vocabulary.

Every message is checked when it is built, so an invalid message cannot exist: a field of
the wrong type, a number out of its range, an unknown enum value or an over-long string is
a ``ValueError`` naming the field and the value. The schema of each type (the ranges are
the module constants below):

==================  ==========================================================================
message             fields
==================  ==========================================================================
TaskAnnouncement    task_id, order_id: id; distance_m: [0, MAX_DISTANCE_M]; mass_kg:
                    [0, MAX_MASS_KG]; bearing_deg: [-360, 360]; time_s: time
Bid                 task_id, uav_id: id; value: [-MAX_BID_VALUE, MAX_BID_VALUE];
                    kind: BidKind; soc_percent: a reading clamped to [0, 100], NaN
                    (null) when not measured or not finite
Award               task_id, order_id, uav_id: id; kind: AwardKind; distance_m, mass_kg,
                    bearing_deg as in TaskAnnouncement
DeliveryReport      order_id: id (-1 only for a vehicle lost without an order); uav_id: id;
                    outcome: Outcome; time_s: time; reason: why a mission failed
                    (``phase:reason``, empty when it did not), cut to MAX_REASON_CHARS
UavStatus           uav_id: id; state: UavState; available: bool; soc_percent: as in Bid;
                    time_s: time; reason: free text, cut to MAX_REASON_CHARS
OrderRequest        distance_m: (0, MAX_DISTANCE_M]; mass_kg: [0, MAX_MASS_KG]; bearing_deg:
                    [-360, 360]; request_id: text of at most MAX_REQUEST_ID_CHARS
OrderRejected       reason: free text; request: a flat JSON object of at most
                    MAX_ECHO_BYTES (see :func:`echo_of`); request_id as in OrderRequest
OfferRequest        order_id: id; distance_m, mass_kg as in TaskAnnouncement; time_s: time
Offer               order_id, fc: id; time_s: time; value_s: a time, NaN (null) when the FC
                    cannot offer; queued: [0, MAX_ID]
==================  ==========================================================================

``OfferRequest`` and ``Offer`` are the auction between FCs (``--routing auction``): a
router asks each FC within reach when it could deliver a new order, and each answers
(:meth:`fleet_controller.runtime.fc_service.FcService.offer`). They are
:data:`ROUTING_TYPES`, not bus messages yet (:data:`MESSAGE_TYPES`): in one process the
router asks the FCs directly; :func:`parse_message` reads them all the same.

An id is an ``int`` (never a ``bool``) in ``[0, MAX_ID]``; a time is a finite number of
sim seconds with ``|t| <= MAX_TIME_S``; floats accept ints (converted); enums accept their
members or their string values, and travel as those strings (the wire format).

:func:`parse_message` is the one way in from outside (bus payloads, order files): it turns
bytes, text or a dict into a message, or into an :class:`InvalidMessage` that says why not,
and never raises for bad input. JSON is read with bounded size and depth
(:func:`fleet_controller.core.validation.loads_json`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields
from enum import StrEnum
from typing import Any, ClassVar, Final, Self

from fleet_controller.core.geo import bearing_distance
from fleet_controller.core.validation import (
    MAX_INT_DIGITS,
    MAX_JSON_DEPTH,
    BadInput,
    check_bool,
    check_enum,
    check_int,
    check_number,
    check_text,
    clean_text,
    loads_json,
    short_repr,
    value_depth,
)

__all__ = [
    "MAX_BID_VALUE",
    "MAX_DISTANCE_M",
    "MAX_ECHO_BYTES",
    "MAX_ID",
    "MAX_MASS_KG",
    "MAX_REASON_CHARS",
    "MAX_REQUEST_ID_CHARS",
    "MAX_TIME_S",
    "MESSAGE_TYPES",
    "ROUTING_TYPES",
    "Award",
    "AwardKind",
    "Bid",
    "BidKind",
    "DeliveryReport",
    "InvalidMessage",
    "Message",
    "Offer",
    "OfferRequest",
    "OrderRejected",
    "OrderRequest",
    "Outcome",
    "TaskAnnouncement",
    "UavState",
    "UavStatus",
    "echo_of",
    "message_from_dict",
    "parse_message",
    "parse_order_request",
]

MAX_ID: Final = 2**31 - 1  #: largest task, order or UAV id
MAX_DISTANCE_M: Final = 1_000_000.0  #: longest delivery distance (m)
MAX_MASS_KG: Final = 1_000.0  #: heaviest parcel (kg)
MAX_TIME_S: Final = 1e10  #: largest |time_s| (sim s; about 317 years)
MAX_BID_VALUE: Final = 1e9  #: largest |Bid.value| (a confidence, or a wait in s)
MAX_REQUEST_ID_CHARS: Final = 128
MAX_REASON_CHARS: Final = 512
MAX_ECHO_BYTES: Final = 256  #: an OrderRejected quotes at most this much of the request


class UavState(StrEnum):
    """States of the UAV controller, as its status says on the wire.

    ``MISSING`` is never sent by an agent: it is the FC's view of a UAV that went silent
    for longer than its mission could last.
    """

    WAIT = "wait"  #: at the FC, charging, listening for tasks
    PREPARE = "prepare"  #: at the FC, charging for a reserved task (Sec. 5.4)
    DELIVER = "deliver"  #: flying to the customer with the parcel
    RETURN = "return"  #: flying back to the FC
    LOST = "lost"  #: SoC reached 0 in the air
    MISSING = "missing"  #: (FC only) silent past its mission deadline


class Outcome(StrEnum):
    """What a :class:`DeliveryReport` says became of an attempt or an order."""

    DELIVERED = "delivered"  #: the parcel reached the customer
    ABORTED = "aborted"  #: the abort threshold was crossed; the parcel is coming back
    RETURNED = "returned"  #: back at the FC with the parcel (it goes back in the queue)
    LOST = "lost"  #: the vehicle was lost (with the parcel, if it carried one)
    RELEASED = "released"  #: the UAV gives back an order it never flew


class BidKind(StrEnum):
    """An immediate bid, a reservation bid (Sec. 5.4), or an explicit "no bid".

    ``DECLINE`` lets the FC close an auction as soon as every UAV at the FC has answered
    instead of waiting for the bid window to time out; it never wins.
    """

    NOW = "now"
    RESERVATION = "reservation"
    DECLINE = "decline"


class AwardKind(StrEnum):
    """What the winner of an auction was awarded: fly now, or a reservation (Sec. 5.4)."""

    NOW = "now"
    RESERVATION = "reservation"


def _put(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


def _id(obj: object, name: str, *, lo: int = 0) -> None:
    _put(obj, name, check_int(name, getattr(obj, name), lo=lo, hi=MAX_ID))


def _num(obj: object, name: str, lo: float, hi: float, **kw: Any) -> None:
    _put(obj, name, check_number(name, getattr(obj, name), lo=lo, hi=hi, **kw))


def _time(obj: object, name: str = "time_s") -> None:
    _num(obj, name, -MAX_TIME_S, MAX_TIME_S)


def _soc(obj: object) -> None:
    # A measurement: what is not a finite reading is "not measured" (NaN), and a reading is
    # clamped to [0, 100] (a battery just below empty, a spoofed frame), so a vehicle's odd
    # telemetry can never make its agent's status or bid unbuildable.
    v = obj.soc_percent  # type: ignore[attr-defined]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise ValueError(f"soc_percent must be a number or null, got {short_repr(v)}")
    if isinstance(v, float) and not math.isfinite(v):
        _put(obj, "soc_percent", math.nan)
    else:
        _put(obj, "soc_percent", float(min(max(v, 0), 100)))


class Message:
    """Base of every bus message: ``to_dict``/``from_dict`` with a ``type`` tag."""

    __slots__ = ()
    TYPE: ClassVar[str]
    #: float fields where ``null``/NaN means "not measured"
    NAN_FIELDS: ClassVar[frozenset[str]] = frozenset()

    def to_dict(self) -> dict[str, Any]:
        """A JSON-able dict with a ``type`` key (non-finite floats become ``None``)."""
        d = asdict(self)  # type: ignore[call-overload]
        for k, v in d.items():
            if isinstance(v, float) and not math.isfinite(v):
                d[k] = None
            elif isinstance(v, StrEnum):
                d[k] = v.value
        d["type"] = self.TYPE
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        """Build the message from :meth:`to_dict` output (``type`` may be left out).

        Raises:
            ValueError: an unknown or missing field, another ``type``, or a bad value;
                the message names it.
        """
        if not isinstance(data, Mapping):
            raise ValueError(f"a {cls.TYPE} message must be an object, got {short_repr(data)}")
        tag = data.get("type", cls.TYPE)
        if tag != cls.TYPE:
            raise ValueError(f"type must be {cls.TYPE!r}, got {short_repr(tag)}")
        spec = fields(cls)  # type: ignore[arg-type]
        names = {f.name for f in spec}
        extra = [str(k)[:40] for k in data if k != "type" and k not in names]
        if extra:
            raise ValueError(f"{cls.__name__}: unknown fields {sorted(extra)[:5]}")
        body = {k: v for k, v in data.items() if k != "type"}
        for f in spec:
            if f.name not in body:
                if f.default is MISSING and f.default_factory is MISSING:
                    raise ValueError(f"missing field {f.name!r}")
            elif body[f.name] is None and f.name in cls.NAN_FIELDS:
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
        t, o, d, m, b, s = (
            self.task_id,
            self.order_id,
            self.distance_m,
            self.mass_kg,
            self.bearing_deg,
            self.time_s,
        )
        if (  # the common case, checked at once (the simulator announces many tasks)
            type(t) is int
            and type(o) is int
            and 0 <= t <= MAX_ID
            and 0 <= o <= MAX_ID
            and type(d) is float
            and 0.0 <= d <= MAX_DISTANCE_M
            and type(m) is float
            and 0.0 <= m <= MAX_MASS_KG
            and type(b) is float
            and -360.0 <= b <= 360.0
            and type(s) is float
            and -MAX_TIME_S <= s <= MAX_TIME_S
        ):
            return
        _id(self, "task_id")
        _id(self, "order_id")
        _num(self, "distance_m", 0.0, MAX_DISTANCE_M)
        _num(self, "mass_kg", 0.0, MAX_MASS_KG)
        _num(self, "bearing_deg", -360.0, 360.0)
        _time(self)


@dataclass(frozen=True, slots=True, kw_only=True)
class Bid(Message):
    """A UAV's bid for a task. For reservations ``value`` is the forecast wait (s)."""

    TYPE: ClassVar[str] = "bid"
    NAN_FIELDS: ClassVar[frozenset[str]] = frozenset({"soc_percent"})
    task_id: int
    uav_id: int
    value: float
    kind: BidKind = BidKind.NOW
    soc_percent: float = math.nan

    def __post_init__(self) -> None:
        t, u, v, s = self.task_id, self.uav_id, self.value, self.soc_percent
        if (  # the common case, checked at once (the simulator builds many bids)
            type(t) is int
            and type(u) is int
            and 0 <= t <= MAX_ID
            and 0 <= u <= MAX_ID
            and type(v) is float
            and -MAX_BID_VALUE <= v <= MAX_BID_VALUE
            and type(self.kind) is BidKind
            and type(s) is float
            and (0.0 <= s <= 100.0 or s != s)
        ):
            return
        _id(self, "task_id")
        _id(self, "uav_id")
        _num(self, "value", -MAX_BID_VALUE, MAX_BID_VALUE)
        _put(self, "kind", check_enum("kind", self.kind, BidKind))
        _soc(self)


@dataclass(frozen=True, slots=True, kw_only=True)
class Award(Message):
    """The FC tells the winner (and everyone listening) who got the task."""

    TYPE: ClassVar[str] = "award"
    task_id: int
    order_id: int
    uav_id: int
    kind: AwardKind = AwardKind.NOW
    distance_m: float = 0.0
    mass_kg: float = 0.0
    bearing_deg: float = 0.0

    def __post_init__(self) -> None:
        t, o, u, d, m, b = (
            self.task_id,
            self.order_id,
            self.uav_id,
            self.distance_m,
            self.mass_kg,
            self.bearing_deg,
        )
        if (  # the common case, checked at once
            type(t) is int
            and type(o) is int
            and type(u) is int
            and 0 <= t <= MAX_ID
            and 0 <= o <= MAX_ID
            and 0 <= u <= MAX_ID
            and type(self.kind) is AwardKind
            and type(d) is float
            and 0.0 <= d <= MAX_DISTANCE_M
            and type(m) is float
            and 0.0 <= m <= MAX_MASS_KG
            and type(b) is float
            and -360.0 <= b <= 360.0
        ):
            return
        _id(self, "task_id")
        _id(self, "order_id")
        _id(self, "uav_id")
        _put(self, "kind", check_enum("kind", self.kind, AwardKind))
        _num(self, "distance_m", 0.0, MAX_DISTANCE_M)
        _num(self, "mass_kg", 0.0, MAX_MASS_KG)
        _num(self, "bearing_deg", -360.0, 360.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class DeliveryReport(Message):
    """A UAV reports the outcome of an attempt (and its return to the FC)."""

    TYPE: ClassVar[str] = "report"
    order_id: int
    uav_id: int
    outcome: Outcome
    time_s: float = 0.0
    #: ``phase:reason`` of a failed mission (:class:`fleet_controller.core.mission.MissionEvent`)
    reason: str = ""

    #: every outcome's value (kept for callers that check strings)
    OUTCOMES: ClassVar[frozenset[str]] = frozenset(o.value for o in Outcome)

    def __post_init__(self) -> None:
        _put(self, "outcome", check_enum("outcome", self.outcome, Outcome))
        _id(self, "order_id", lo=-1)
        if self.order_id == -1 and self.outcome is not Outcome.LOST:
            raise ValueError(
                f"order_id must be >= 0 (-1 only when a vehicle is lost), got -1 for "
                f"outcome {self.outcome.value!r}"
            )
        _id(self, "uav_id")
        _time(self)
        _put(self, "reason", clean_text(self.reason, max_chars=MAX_REASON_CHARS))


@dataclass(frozen=True, slots=True, kw_only=True)
class UavStatus(Message):
    """An agent's liveness and availability, published on change and periodically.

    ``available`` is true when the UAV waits at the FC and its vehicle link is healthy; the
    FC only advertises while some UAV is available (rule (i)) and withdraws a UAV whose
    status stops or says ``available=False``.
    """

    TYPE: ClassVar[str] = "status"
    NAN_FIELDS: ClassVar[frozenset[str]] = frozenset({"soc_percent"})
    uav_id: int
    state: UavState
    available: bool
    soc_percent: float = math.nan
    time_s: float = 0.0
    reason: str = ""

    def __post_init__(self) -> None:
        _id(self, "uav_id")
        _put(self, "state", check_enum("state", self.state, UavState))
        check_bool("available", self.available)
        _soc(self)
        _time(self)
        _put(self, "reason", clean_text(self.reason, max_chars=MAX_REASON_CHARS))


@dataclass(frozen=True, slots=True, kw_only=True)
class OrderRequest(Message):
    """An order submitted while running (MQTT topic or JSON lines file)."""

    TYPE: ClassVar[str] = "order"
    distance_m: float
    mass_kg: float
    bearing_deg: float = 0.0
    request_id: str = ""

    def __post_init__(self) -> None:
        _num(self, "distance_m", 0.0, MAX_DISTANCE_M, lo_open=True)
        _num(self, "mass_kg", 0.0, MAX_MASS_KG)
        _num(self, "bearing_deg", -360.0, 360.0)
        _put(
            self,
            "request_id",
            check_text("request_id", self.request_id, max_chars=MAX_REQUEST_ID_CHARS),
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class OrderRejected(Message):
    """The FC refused a submitted order; ``reason`` says why, ``request`` quotes it (bounded)."""

    TYPE: ClassVar[str] = "rejected"
    reason: str
    request: dict[str, Any] = field(default_factory=dict)
    request_id: str = ""

    def __post_init__(self) -> None:
        _put(self, "reason", clean_text(self.reason, max_chars=MAX_REASON_CHARS))
        req = self.request
        if not isinstance(req, dict) or not all(isinstance(k, str) for k in req):
            raise ValueError(f"request must be an object, got {short_repr(req)}")
        try:
            value_depth(req, 3)
            text = json.dumps(req, ensure_ascii=True)
            loads_json(text)  # what we send must read back (e.g. integers of <= 24 digits)
            size = len(text)
        except (BadInput, TypeError, ValueError) as exc:
            raise ValueError(f"request must be a small flat JSON object: {exc}") from None
        if size > 4 * MAX_ECHO_BYTES:
            raise ValueError(f"request must be at most {4 * MAX_ECHO_BYTES} bytes, got {size}")
        _put(
            self,
            "request_id",
            check_text("request_id", self.request_id, max_chars=MAX_REQUEST_ID_CHARS),
        )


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


@dataclass(frozen=True, slots=True, kw_only=True)
class OfferRequest(Message):
    """A router asks an FC when it could deliver a new order (the auction between FCs)."""

    TYPE: ClassVar[str] = "offer_request"
    order_id: int  #: the region's order
    distance_m: float  #: from this FC
    mass_kg: float
    time_s: float  #: the order's arrival

    def __post_init__(self) -> None:
        _id(self, "order_id")
        _num(self, "distance_m", 0.0, MAX_DISTANCE_M)
        _num(self, "mass_kg", 0.0, MAX_MASS_KG)
        _time(self)


@dataclass(frozen=True, slots=True, kw_only=True)
class Offer(Message):
    """An FC's answer to an :class:`OfferRequest`: when it could deliver the order.

    ``value_s`` is the earliest start of a UAV waiting there (inside its own bid window for
    the order, charging from its SoC now), not before the ``queued`` orders were each
    advertised once, plus the flight out; NaN (null) when none of them would ever bid.
    """

    TYPE: ClassVar[str] = "offer"
    NAN_FIELDS: ClassVar[frozenset[str]] = frozenset({"value_s"})
    order_id: int
    fc: int  #: the FC's index in the region
    time_s: float  #: the order's arrival, as asked
    value_s: float = math.nan
    queued: int = 0

    def __post_init__(self) -> None:
        _id(self, "order_id")
        _id(self, "fc")
        _time(self)
        v = self.value_s
        if isinstance(v, float) and math.isnan(v):
            pass
        else:
            _time(self, "value_s")
        _id(self, "queued")

    @property
    def value(self) -> float:
        """``value_s``, or ``inf`` when the FC cannot offer (for comparing offers)."""
        return math.inf if math.isnan(self.value_s) else self.value_s


#: The messages of the auction between FCs (read by :func:`parse_message`, not on the bus).
ROUTING_TYPES: tuple[type[Message], ...] = (OfferRequest, Offer)

_TYPES: dict[str, type[Message]] = {c.TYPE: c for c in (*MESSAGE_TYPES, *ROUTING_TYPES)}


def message_from_dict(data: Mapping[str, Any]) -> Message:
    """Decode any message from its dict form (dispatch on ``type``).

    Raises:
        ValueError: not a valid message (see :func:`parse_message` for a version that
            never raises).
    """
    kind = data.get("type") if isinstance(data, Mapping) else None
    if not isinstance(kind, str) or kind not in _TYPES:
        raise ValueError(f"unknown message type {short_repr(kind)}")
    return _TYPES[kind].from_dict(data)


# -- input from outside -----------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class InvalidMessage:
    """Input that is not a valid message, and why: what a bus hands on instead of it.

    ``code`` names the reason in one word (for counters): ``too_large``, ``not_utf8``,
    ``too_deep``, ``not_json``, ``not_object``, ``unknown_type``, ``wrong_type``,
    ``invalid`` (a field), ``out_of_range`` (an order outside the FC's ranges),
    ``unknown_topic`` or ``wrong_topic``. ``type`` is the message type the input claimed
    or its topic implies (``""`` if neither), ``topic`` where it arrived (``""`` in
    process), ``request_id`` a valid request id found in it, ``echo`` a bounded quote
    (:func:`echo_of`).
    """

    code: str
    reason: str
    type: str = ""
    topic: str = ""
    request_id: str = ""
    echo: dict[str, Any] = field(default_factory=dict)


_SCALARS = (str, int, float, bool, type(None))


def echo_of(data: Any, limit: int = MAX_ECHO_BYTES) -> dict[str, Any]:
    """A quote of untrusted input of at most ``limit`` bytes of JSON text, never an error.

    A small flat object of valid values is quoted as it is; anything else becomes
    ``{"payload": <the first characters, as text>, "truncated": <bool>}``.
    """
    if (
        isinstance(data, Mapping)
        and len(data) <= 16
        and all(isinstance(k, str) and len(k) <= 64 for k in data)
        and all(isinstance(v, _SCALARS) for v in data.values())
    ):
        try:
            text = json.dumps(dict(data), ensure_ascii=True)
            for k, v in data.items():
                k.encode("utf-8")
                if isinstance(v, str):
                    v.encode("utf-8")
                elif isinstance(v, int) and abs(v) >= 10**MAX_INT_DIGITS:
                    raise ValueError("long integer")
            if len(text) <= limit:
                return dict(data)
        except (UnicodeEncodeError, ValueError, TypeError):
            pass
    if isinstance(data, bytes | bytearray | memoryview):
        raw = bytes(data[: 4 * limit])
        text, total = raw.decode("utf-8", "replace"), len(data)
    elif isinstance(data, str):
        text, total = data[: 4 * limit], len(data)
    elif isinstance(data, Mapping):
        try:
            value_depth(data)
            text = json.dumps(dict(data), ensure_ascii=True, default=short_repr)[: 4 * limit]
        except (BadInput, TypeError, ValueError):
            text = short_repr(data, limit)
        total = len(text) + 1
    else:
        text = short_repr(data, limit)
        total = len(text)
    text = clean_text(text, max_chars=limit)
    while len(json.dumps(text, ensure_ascii=True)) > limit - 40 and text:  # JSON escapes grow
        text = text[: max(0, min(len(text) - 1, (len(text) * 3) // 4))]
    return {"payload": text, "truncated": total > len(text)}


def _found_request_id(value: Any) -> str:
    if isinstance(value, Mapping):
        rid = value.get("request_id", "")
        try:
            return check_text("request_id", rid, max_chars=MAX_REQUEST_ID_CHARS)
        except ValueError:
            return ""
    return ""


def parse_message(
    data: bytes | bytearray | memoryview | str | Mapping[str, Any] | Any,
    *,
    expect: type[Message] | None = None,
) -> Message | InvalidMessage:
    """Turn untrusted input into a message, or an :class:`InvalidMessage` saying why not.

    ``data`` is JSON (bytes or text) or an already decoded dict. With ``expect`` (e.g. the
    type a topic carries) the ``type`` key may be left out, and another type is invalid.
    Never raises for bad input.
    """
    type_name = "" if expect is None else expect.TYPE
    value: Any = data
    try:
        if isinstance(data, bytes | bytearray | memoryview | str):
            value = loads_json(data)
        elif isinstance(data, Mapping):
            value_depth(data, MAX_JSON_DEPTH)
        else:
            raise BadInput("not_object", f"a message must be a JSON object, got {short_repr(data)}")
        if not isinstance(value, Mapping):
            raise BadInput(
                "not_object", f"a message must be a JSON object, got {type(value).__name__}"
            )
        tag = value.get("type", type_name or None)
        cls = _TYPES.get(tag) if isinstance(tag, str) else None
        if isinstance(tag, str) and len(tag) <= 16 and not type_name:
            type_name = tag
        if cls is None:
            code = "wrong_type" if expect is not None else "unknown_type"
            what = f"type must be {expect.TYPE!r}" if expect is not None else "unknown type"
            raise BadInput(code, f"{what}, got {short_repr(tag)}")
        if expect is not None and cls is not expect:
            raise BadInput("wrong_type", f"type must be {expect.TYPE!r}, got {short_repr(tag)}")
        return cls.from_dict(value)
    except BadInput as exc:
        code, reason = exc.code, str(exc)
    except (ValueError, TypeError) as exc:
        code, reason = "invalid", str(exc)
    return InvalidMessage(
        code=code,
        reason=clean_text(reason, max_chars=MAX_REASON_CHARS),
        type=type_name,
        request_id=_found_request_id(value),
        echo=echo_of(value if isinstance(value, Mapping) else data),
    )


def _placed(
    value: Mapping[str, Any],
    home: tuple[float, ...] | None,
    distance_range_m: tuple[float, float] | None,
) -> dict[str, Any] | InvalidMessage:
    """An order given by its customer's ``lat_deg``/``lon_deg``, as ``distance_m`` and
    ``bearing_deg`` from ``home`` (the FC); or why it cannot be placed."""

    def bad(code: str, reason: str) -> InvalidMessage:
        return InvalidMessage(
            code=code,
            reason=clean_text(reason, max_chars=MAX_REASON_CHARS),
            type=OrderRequest.TYPE,
            request_id=_found_request_id(value),
            echo=echo_of(value),
        )

    given = [k for k in ("distance_m", "bearing_deg") if k in value]
    if given:
        return bad(
            "invalid", f"give lat_deg/lon_deg or distance_m/bearing_deg, not both ({given[0]})"
        )
    coords = []
    for name, limit in (("lat_deg", 90.0), ("lon_deg", 180.0)):
        v = value.get(name)
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            return bad("invalid", f"{name} must be a finite number, got {short_repr(v)}")
        if not -limit <= v <= limit:
            return bad("out_of_range", f"{name}={v:g} is outside [{-limit:g}, {limit:g}]")
        coords.append(float(v))
    if home is None:
        return bad(
            "no_home", "lat_deg/lon_deg need the FC's position: start it with --home LAT,LON"
        )
    bearing, distance = bearing_distance(home, coords[0], coords[1])
    if distance_range_m is not None and not distance_range_m[0] <= distance <= distance_range_m[1]:
        lo, hi = distance_range_m
        return bad(
            "out_of_range",
            f"lat_deg={coords[0]:g}, lon_deg={coords[1]:g} is {distance:.0f} m from the FC, "
            f"outside the range [{lo:g}, {hi:g}] m",
        )
    out = {k: v for k, v in value.items() if k not in ("lat_deg", "lon_deg")}
    return {**out, "distance_m": distance, "bearing_deg": bearing}


def parse_order_request(
    data: Any,
    *,
    distance_range_m: tuple[float, float] | None = None,
    mass_range_kg: tuple[float, float] | None = None,
    home: tuple[float, ...] | None = None,
) -> OrderRequest | InvalidMessage:
    """:func:`parse_message` for an order, also checked against the FC's ranges (inclusive).

    The customer is ``distance_m``/``bearing_deg`` from the FC, or ``lat_deg``/``lon_deg``
    (placed from ``home``, the FC's ``(lat, lon)``; without it such an order is refused).
    """
    value = data
    if isinstance(data, bytes | bytearray | memoryview | str):
        try:
            value = loads_json(data)
        except BadInput:
            value = data  # parse_message says why
    if isinstance(value, Mapping) and ("lat_deg" in value or "lon_deg" in value):
        placed = _placed(value, home, distance_range_m)
        if isinstance(placed, InvalidMessage):
            return placed
        value = placed
    msg = parse_message(value, expect=OrderRequest)
    if isinstance(msg, InvalidMessage):
        return msg
    assert isinstance(msg, OrderRequest)
    for name, bounds in (("distance_m", distance_range_m), ("mass_kg", mass_range_kg)):
        v = getattr(msg, name)
        if bounds is not None and not bounds[0] <= v <= bounds[1]:
            return InvalidMessage(
                code="out_of_range",
                reason=f"{name}={v:g} is outside the range [{bounds[0]:g}, {bounds[1]:g}]",
                type=OrderRequest.TYPE,
                request_id=msg.request_id,
                echo=echo_of(msg.to_dict()),
            )
    return msg
