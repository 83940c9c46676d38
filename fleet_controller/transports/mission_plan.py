"""The MAVLink items of a delivery mission, for both vehicle backends (pure).

A mission is a list of :class:`~fleet_controller.core.vehicle.Waypoint` legs. Each leg is a
NAV_WAYPOINT (or NAV_LAND) item in ``GLOBAL_RELATIVE_ALT_INT``; a leg with ``release``
is followed by a DO_GRIPPER release, so the autopilot opens the gripper at the customer
by itself (ArduPilot SITL says "Gripper Released"; PX4 SIH flies it); ArduPilot's item 0
is home. :class:`MissionPlan` maps MISSION_CURRENT sequence numbers to legs and back.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from fleet_controller.core.vehicle import Waypoint
from fleet_controller.transports.mavlink.profiles import AutopilotProfile

__all__ = [
    "MissionLegs",
    "MissionPlan",
    "PlannedItem",
    "current_after_reached",
    "leg_index",
    "leg_seq",
    "plan_mission",
]

M = mavlink2


@dataclass(frozen=True, slots=True)
class PlannedItem:
    """One MISSION_ITEM_INT, less its target and sequence fields."""

    frame: int
    command: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float


@dataclass(frozen=True, slots=True)
class MissionPlan:
    """The items of a mission and where each leg is among them."""

    items: tuple[PlannedItem, ...]
    #: the sequence number of each leg's navigation item
    leg_seqs: tuple[int, ...]

    def leg_of(self, seq: int) -> int | None:
        """The leg being flown when the vehicle's current item is ``seq`` (a DO item
        belongs to the leg before it); None before the first leg (ArduPilot's home)."""
        leg = None
        for i, s in enumerate(self.leg_seqs):
            if s <= seq:
                leg = i
        return leg

    def seq_of(self, leg: int) -> int:
        """The sequence number of leg ``leg``."""
        return self.leg_seqs[leg]

    def next_leg_seq(self, seq: int) -> int | None:
        """After item ``seq`` was reached, the next leg's item (None: it was the last)."""
        later = [s for s in self.leg_seqs if s > seq]
        return later[0] if later else None


def plan_mission(
    profile: AutopilotProfile, home: tuple[float, float, float], waypoints: Sequence[Waypoint]
) -> MissionPlan:
    """The items for ``waypoints`` on ``profile``'s autopilot, home at ``home``."""
    if not waypoints:
        raise ValueError("a mission needs at least one waypoint")
    yaw = profile.unset_param  # PX4: NaN keeps its heading; ArduPilot: 0
    items: list[PlannedItem] = []
    legs: list[int] = []
    if profile.mission_home_item:
        xyz = (round(home[0] * 1e7), round(home[1] * 1e7), home[2])
        items.append(PlannedItem(M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, (0, 0, 0, 0), *xyz))
    rel = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    for w in waypoints:
        cmd = M.MAV_CMD_NAV_LAND if w.land else M.MAV_CMD_NAV_WAYPOINT
        z = 0.0 if w.land else w.relative_alt_m
        legs.append(len(items))
        items.append(
            PlannedItem(
                rel, cmd, (0.0, 0.0, 0.0, yaw), round(w.lat_deg * 1e7), round(w.lon_deg * 1e7), z
            )
        )
        if w.release:  # gripper 1, GRIPPER_ACTION_RELEASE, as release_payload() sends it
            items.append(
                PlannedItem(
                    M.MAV_FRAME_MISSION,
                    M.MAV_CMD_DO_GRIPPER,
                    (1.0, float(M.GRIPPER_ACTION_RELEASE), 0.0, 0.0),
                    0,
                    0,
                    0.0,
                )
            )
    return MissionPlan(tuple(items), tuple(legs))


def leg_index(plan: MissionPlan | None, seq: int | None, offset: int) -> int | None:
    """The leg for MISSION_CURRENT ``seq`` (without a plan: legs from ``offset`` on)."""
    if seq is None:
        return None
    if plan is None:
        index = seq - offset
        return index if index >= 0 else None
    return plan.leg_of(seq)


def leg_seq(plan: MissionPlan | None, index: int, offset: int) -> int:
    """The sequence number of leg ``index``."""
    if plan is not None and index < len(plan.leg_seqs):
        return plan.seq_of(index)
    return index + offset


def current_after_reached(
    plan: MissionPlan | None, reached: int, current: int | None
) -> int | None:
    """MISSION_ITEM_REACHED ``reached``: the item now current (the next leg's), or None to
    keep ``current`` (the landing was the last, or no plan to tell)."""
    nxt = None if plan is None else plan.next_leg_seq(reached)
    if nxt is None or (current is not None and nxt <= current):
        return None
    return nxt


class MissionLegs:
    """What both vehicle backends say of their mission's legs (a mixin: the backend keeps
    ``_plan``, ``_mission_seq`` from MISSION_CURRENT, ``_profile`` and ``home``)."""

    _plan: MissionPlan | None
    _mission_seq: int | None
    _profile: AutopilotProfile | None
    home: tuple[float, float, float]

    @property
    def mission_index(self) -> int | None:
        """The leg being flown (0-based, as uploaded), from MISSION_CURRENT; None if none
        was heard since the last upload (or the vehicle flies its home item)."""
        if self._profile is None:
            return None
        return leg_index(self._plan, self._mission_seq, self._profile.mission_offset)

    def expect_mission(self, waypoints: Sequence[Waypoint]) -> None:
        """The vehicle holds this mission already (an earlier run uploaded it): read
        MISSION_CURRENT against it."""
        if self._profile is None:
            raise RuntimeError("no HEARTBEAT yet: enter the vehicle first")
        self._plan = plan_mission(self._profile, self.home, waypoints)
