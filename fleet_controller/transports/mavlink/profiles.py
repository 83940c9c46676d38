"""Autopilot profiles: what differs between PX4 and ArduPilot Copter for a controller.

Like Skybrush server's ``autopilots/`` registry, a profile is chosen from
HEARTBEAT.autopilot and captures exactly what is not portable (see
``mavlink-notes.md`` section 3): the ``custom_mode`` encoding, the NAV_TAKEOFF param7
convention (PX4: AMSL; ArduPilot: metres above home), the COMMAND_INT frame of
DO_REPOSITION (PX4 refuses every frame but MAV_FRAME_GLOBAL_INT with result 9 and reads z
as AMSL; ArduPilot honours the frame), the GUIDED pre-step ArduPilot needs before arming
and taking off, the value for "unset" command params, and which extra streams must be
requested to check readiness.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = ["ARDUPILOT", "PROFILES", "PX4", "AutopilotProfile", "profile_for"]

_M = mavlink2  # ids and enums from pymavlink's dialect
MAV_AUTOPILOT_ARDUPILOTMEGA = _M.MAV_AUTOPILOT_ARDUPILOTMEGA
MAV_AUTOPILOT_PX4 = _M.MAV_AUTOPILOT_PX4
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = _M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
MAV_MODE_FLAG_SAFETY_ARMED = _M.MAV_MODE_FLAG_SAFETY_ARMED
MAV_FRAME_GLOBAL = _M.MAV_FRAME_GLOBAL  # AMSL altitude
MAV_FRAME_GLOBAL_INT = _M.MAV_FRAME_GLOBAL_INT  # AMSL (the frame PX4 accepts for COMMAND_INT)
MAV_FRAME_GLOBAL_RELATIVE_ALT_INT = _M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT  # above home

MAV_CMD_NAV_RETURN_TO_LAUNCH = _M.MAV_CMD_NAV_RETURN_TO_LAUNCH
MAV_CMD_NAV_LAND = _M.MAV_CMD_NAV_LAND
MAV_CMD_NAV_WAYPOINT = _M.MAV_CMD_NAV_WAYPOINT
MAV_CMD_NAV_TAKEOFF = _M.MAV_CMD_NAV_TAKEOFF
MAV_CMD_DO_REPOSITION = _M.MAV_CMD_DO_REPOSITION

MSG_GPS_RAW_INT = _M.MAVLINK_MSG_ID_GPS_RAW_INT
MSG_EKF_STATUS_REPORT = _M.MAVLINK_MSG_ID_EKF_STATUS_REPORT


def _px4_mode(main: int, sub: int = 0) -> int:
    return main << 16 | sub << 24


@dataclass(frozen=True, slots=True, kw_only=True)
class AutopilotProfile:
    """The non-portable part of flying one autopilot family.

    Parameters
    ----------
    name : str
        ``"px4"`` or ``"ardupilot"`` (what :attr:`Vehicle.autopilot` reports).
    mav_autopilot : int
        HEARTBEAT.autopilot value (MAV_AUTOPILOT).
    modes : mapping of str to int
        Mode name -> ``custom_mode``.
    guided_mode : str or None
        Mode to enter (DO_SET_MODE) before arming and taking off; None if not needed.
    takeoff_alt_is_amsl : bool
        NAV_TAKEOFF param7 is AMSL (PX4) rather than relative to home (ArduPilot).
    unset_param : float
        Value sent for command params the controller does not set (PX4 NaN, ArduPilot 0).
    readiness_streams : tuple of int
        Extra messages requested at 1 Hz whose content gates :meth:`wait_ready` when the
        vehicle agrees to stream them (ArduPilot: GPS_RAW_INT and EKF_STATUS_REPORT).
    reposition_frame : int
        COMMAND_INT frame of DO_REPOSITION (its z follows the frame: AMSL for 0 and 5,
        above home for 6).
    mission_mode : str
        The mode that flies an uploaded mission (PX4 AUTO.MISSION, ArduPilot AUTO).
    mission_home_item : bool
        Item 0 of a mission is home and is never flown (ArduPilot); the legs start at 1.
    mode_after : mapping of int to str
        The mode an ACCEPTED command (MAV_CMD) leaves the vehicle in. The status shows it
        at once: HEARTBEAT comes at 1 Hz wall clock, many sim seconds at a speedup, and a
        failsafe that switches the mode before the next one must not look like ours.
    """

    name: str
    mav_autopilot: int
    modes: Mapping[str, int]
    guided_mode: str | None
    takeoff_alt_is_amsl: bool
    unset_param: float
    readiness_streams: tuple[int, ...] = field(default=())
    reposition_frame: int = MAV_FRAME_GLOBAL_INT
    mission_mode: str = "AUTO.MISSION"
    mission_home_item: bool = False
    mode_after: Mapping[int, str] = field(default_factory=dict)

    @property
    def mission_offset(self) -> int:
        """The sequence number of a mission's first leg."""
        return 1 if self.mission_home_item else 0

    def mode_name(self, custom_mode: int) -> str:
        """Name of ``custom_mode`` (``"custom:<n>"`` when unknown)."""
        for name, value in self.modes.items():
            if value == custom_mode:
                return name
        return f"custom:{custom_mode}"

    def set_mode_params(self, name: str, *, armed: bool = False) -> tuple[float, float, float]:
        """DO_SET_MODE params 1-3 for mode ``name``."""
        value = self.modes[name]
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        if self.mav_autopilot == MAV_AUTOPILOT_PX4:
            return float(base), float(value >> 16 & 0xFF), float(value >> 24 & 0xFF)
        return float(MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(value), 0.0

    def takeoff_param7(self, home_alt_amsl_m: float, relative_alt_m: float) -> float:
        """NAV_TAKEOFF param7 for a takeoff to ``relative_alt_m`` above home."""
        return home_alt_amsl_m + relative_alt_m if self.takeoff_alt_is_amsl else relative_alt_m

    def reposition_z(self, home_alt_amsl_m: float, relative_alt_m: float) -> float:
        """DO_REPOSITION z in :attr:`reposition_frame` for ``relative_alt_m`` above home."""
        if self.reposition_frame == MAV_FRAME_GLOBAL_RELATIVE_ALT_INT:
            return relative_alt_m
        return home_alt_amsl_m + relative_alt_m


PX4 = AutopilotProfile(
    name="px4",
    mav_autopilot=MAV_AUTOPILOT_PX4,
    modes={
        "MANUAL": _px4_mode(1),
        "ALTCTL": _px4_mode(2),
        "POSCTL": _px4_mode(3),
        "AUTO.READY": _px4_mode(4, 1),
        "AUTO.TAKEOFF": _px4_mode(4, 2),
        "AUTO.LOITER": _px4_mode(4, 3),
        "AUTO.MISSION": _px4_mode(4, 4),
        "AUTO.RTL": _px4_mode(4, 5),
        "AUTO.LAND": _px4_mode(4, 6),
        "AUTO.RTGS": _px4_mode(4, 7),
        "AUTO.FOLLOW_TARGET": _px4_mode(4, 8),
        "ACRO": _px4_mode(5),
        "OFFBOARD": _px4_mode(6),
        "STABILIZED": _px4_mode(7),
        "RATTITUDE": _px4_mode(8),
    },
    guided_mode=None,
    takeoff_alt_is_amsl=True,
    unset_param=math.nan,
    mode_after={
        MAV_CMD_NAV_TAKEOFF: "AUTO.TAKEOFF",
        MAV_CMD_DO_REPOSITION: "AUTO.LOITER",  # with the CHANGE_MODE bit
        MAV_CMD_NAV_LAND: "AUTO.LAND",
        MAV_CMD_NAV_RETURN_TO_LAUNCH: "AUTO.RTL",
    },
)

ARDUPILOT = AutopilotProfile(
    name="ardupilot",
    mav_autopilot=MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes={
        "STABILIZE": 0,
        "ACRO": 1,
        "ALT_HOLD": 2,
        "AUTO": 3,
        "GUIDED": 4,
        "LOITER": 5,
        "RTL": 6,
        "CIRCLE": 7,
        "LAND": 9,
        "DRIFT": 11,
        "SPORT": 13,
        "FLIP": 14,
        "AUTOTUNE": 15,
        "POSHOLD": 16,
        "BRAKE": 17,
        "THROW": 18,
        "AVOID_ADSB": 19,
        "GUIDED_NOGPS": 20,
        "SMART_RTL": 21,
        "FLOWHOLD": 22,
        "FOLLOW": 23,
        "ZIGZAG": 24,
        "SYSTEMID": 25,
        "AUTOROTATE": 26,
        "AUTO_RTL": 27,
    },
    guided_mode="GUIDED",
    takeoff_alt_is_amsl=False,
    unset_param=0.0,
    readiness_streams=(MSG_GPS_RAW_INT, MSG_EKF_STATUS_REPORT),
    mission_mode="AUTO",
    mission_home_item=True,
    mode_after={MAV_CMD_NAV_LAND: "LAND", MAV_CMD_NAV_RETURN_TO_LAUNCH: "RTL"},
)

#: Profiles by HEARTBEAT.autopilot.
PROFILES: dict[int, AutopilotProfile] = {
    MAV_AUTOPILOT_PX4: PX4,
    MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUPILOT,
}


def profile_for(mav_autopilot: int) -> AutopilotProfile | None:
    """The profile for a HEARTBEAT.autopilot value, None if unsupported."""
    return PROFILES.get(mav_autopilot)
