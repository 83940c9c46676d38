"""The MAVLink mission protocol, vehicle side (I/O-free).

A ground station uploads a mission as ArduPilot and PX4 take it: MISSION_COUNT, then the
vehicle asks for every item in turn (MISSION_REQUEST_INT) and answers the last one with
MISSION_ACK. A repeated item (its request was lost) is asked for again, a repeated COUNT
starts over; an item of another sequence number is refused with INVALID_SEQUENCE only when
it is ahead of the one asked for. Only the plain mission type is stored: fences and rally
points are refused with MAV_MISSION_UNSUPPORTED. Downloads (MISSION_REQUEST_LIST) are
answered from the stored items.

What the vehicle does with the items (NAV_WAYPOINT, NAV_LAND, NAV_TAKEOFF,
NAV_RETURN_TO_LAUNCH, DO_CHANGE_SPEED) is in :mod:`mav_sim._vehicle`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = ["MAX_ITEMS", "NAV_COMMANDS", "MissionItem", "MissionUpload"]

M = mavlink2

#: The navigation commands the emulator flies (anything else is a DO command or skipped).
NAV_COMMANDS = frozenset(
    {
        M.MAV_CMD_NAV_WAYPOINT,
        M.MAV_CMD_NAV_LAND,
        M.MAV_CMD_NAV_TAKEOFF,
        M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    }
)

#: At most this many items (a bound on what a hostile uploader can make the vehicle hold).
MAX_ITEMS = 1000


@dataclass(frozen=True, slots=True)
class MissionItem:
    """One stored mission item (MISSION_ITEM_INT fields; x/y in degrees E7)."""

    seq: int
    frame: int
    command: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int
    y: int
    z: float
    autocontinue: int = 1

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7

    @classmethod
    def from_message(cls, msg: object, *, degrees: bool) -> MissionItem:
        """From MISSION_ITEM_INT, or the legacy float MISSION_ITEM (``degrees``)."""
        g = msg.__getattribute__
        x, y = g("x"), g("y")
        if degrees:  # MISSION_ITEM carries lat/lon as float degrees
            x = round(x * 1e7) if math.isfinite(x) else 0
            y = round(y * 1e7) if math.isfinite(y) else 0
        return cls(
            seq=int(g("seq")),
            frame=int(g("frame")),
            command=int(g("command")),
            param1=float(g("param1")),
            param2=float(g("param2")),
            param3=float(g("param3")),
            param4=float(g("param4")),
            x=int(x),
            y=int(y),
            z=float(g("z")),
            autocontinue=int(g("autocontinue")),
        )


class MissionUpload:
    """One upload in progress: who sends it, how many items, which ones came."""

    def __init__(self, partner: tuple[int, int], count: int) -> None:
        self.partner = partner
        self.count = count
        self.items: list[MissionItem] = []

    @property
    def expected(self) -> int:
        """The sequence number to ask for next."""
        return len(self.items)

    def take(self, item: MissionItem) -> int | None:
        """Store ``item`` if it is the one asked for. Returns the MAV_MISSION_RESULT to
        end the upload with (ACCEPTED after the last item, INVALID_SEQUENCE for an item
        from the future) or None: ask for :attr:`expected` (again)."""
        if item.seq == self.expected:
            self.items.append(item)
            if len(self.items) == self.count:
                return M.MAV_MISSION_ACCEPTED
            return None
        if item.seq > self.expected:
            return M.MAV_MISSION_INVALID_SEQUENCE
        return None  # a repeat: its request (or our answer) was lost
