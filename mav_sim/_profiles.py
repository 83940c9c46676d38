"""Autopilot personalities: what differs between PX4 and ArduPilot Copter on the wire.

Each personality is held to what its real autopilot was measured to do (ArduCopter
V4.7.0-dev SITL, PX4 main SIH SITL; see ``docs/autopilots.md``): HEARTBEAT.autopilot and
the ``custom_mode`` encoding, the take-off convention (PX4: NAV_TAKEOFF param7 is AMSL;
ArduPilot: metres above home, GUIDED only), which COMMAND_INT frames DO_REPOSITION accepts,
the MAV_RESULT of each refusal, what a position target on the ground does, the default
streams, boot time, failsafe parameters with their real defaults, and the parameter names
of every setting the emulator honours.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = ["MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME", "PROFILES", "AutopilotProfile", "Behaviour"]

#: MAV_RESULT 9 of newer common.xml (PX4 refuses DO_REPOSITION frames other than
#: GLOBAL_INT with it); pymavlink 2.4.50's dialect still ends its MAV_RESULT enum at 8.
MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME = 9

_R = mavlink2  # MAV_RESULT_* and MAV_FRAME_* come from the dialect


class Behaviour(enum.Enum):
    """What a flight mode makes the emulated vehicle do (personality independent)."""

    HOLD = "hold"  # keep position (manual-ish modes too: there is no pilot)
    GUIDED = "guided"  # follow DO_REPOSITION / SET_POSITION_TARGET_GLOBAL_INT
    TAKEOFF = "takeoff"
    RTL = "rtl"
    LAND = "land"
    MISSION = "mission"  # fly the uploaded mission (ArduPilot AUTO, PX4 AUTO.MISSION)


@dataclass(frozen=True, slots=True, kw_only=True)
class AutopilotProfile:
    """One autopilot personality.

    ``modes`` maps a mode name to (custom_mode, behaviour); ``params`` are the parameters
    the vehicle answers with their real defaults; ``param_names`` maps the emulator's
    settings (``takeoff_alt_m``, ``rtl_alt_m``, ``speed_m_s``, ...) to a parameter name and
    its scale (value in the setting's unit = parameter value * scale). The ``*_result``
    fields are the MAV_RESULT the real autopilot answers in each situation.
    """

    name: str
    mav_autopilot: int
    modes: dict[str, tuple[int, Behaviour]]
    boot_mode: str
    takeoff_mode: str
    guided_mode: str
    hold_mode: str
    rtl_mode: str
    land_mode: str
    mission_mode: str
    takeoff_alt_is_amsl: bool
    takeoff_needs_guided: bool
    no_arm_modes: frozenset[str]
    params: dict[str, float]
    param_names: dict[str, tuple[str, float]]
    offboard_mode: str | None = None
    #: COMMAND_INT frames DO_REPOSITION accepts, and the result for any other frame
    reposition_frames: frozenset[int] = frozenset()
    bad_frame_result: int = _R.MAV_RESULT_DENIED
    #: result of DO_REPOSITION sent as COMMAND_LONG (None: handled like COMMAND_INT)
    reposition_long_result: int | None = None
    arm_denied_result: int = _R.MAV_RESULT_FAILED
    disarm_in_air_result: int = _R.MAV_RESULT_FAILED
    takeoff_denied_result: int = _R.MAV_RESULT_FAILED
    #: NAV_TAKEOFF while flying (None: ACCEPTED, nothing happens)
    takeoff_airborne_result: int | None = _R.MAV_RESULT_FAILED
    #: NAV_TAKEOFF while disarmed: refused (False) or armed-later take-off mode (True)
    takeoff_while_disarmed_arms_mode: bool = False
    mode_denied_result: int = _R.MAV_RESULT_FAILED
    interval_unknown_result: int = _R.MAV_RESULT_DENIED
    request_unknown_result: int = _R.MAV_RESULT_FAILED
    #: DO_REPOSITION while armed on the ground: take off and fly there (PX4) or ignore
    reposition_on_ground_takes_off: bool = False
    #: sim seconds between the NAV_TAKEOFF ACK and leaving the ground (motor spool-up);
    #: a position target in that window cancels the take-off (ArduPilot) or is dropped (PX4)
    spool_up_s: float = 0.0
    early_reposition_cancels_takeoff: bool = False
    #: sim seconds from start until the vehicle can arm (GPS fix, EKF, heading)
    boot_s: float = 0.0
    #: sim seconds from start until GPS_RAW_INT reports a 3D fix
    gps_fix_s: float = 0.0
    #: sim seconds armed on the ground after touchdown before it disarms
    landed_disarm_s: float = 2.0
    #: RTL climb is limited by a cone over home (ArduPilot RTL_CONE_SLOPE), 0: none
    rtl_cone_slope: float = 0.0
    #: mode entered after touchdown in RTL/LAND (None: stays)
    mode_after_landing: str | None = None
    #: messages it can stream / send on request (beyond the common ones)
    extra_streams: frozenset[int] = frozenset()
    #: default unprompted streams: only HEARTBEAT (ArduPilot SITL) or the full set (PX4)
    streams_by_default: bool = True
    #: HEARTBEATs that keep its GCS failsafe quiet: from MAV_GCS_SYSID only (ArduPilot) or
    #: any MAV_TYPE_GCS sender (PX4)
    gcs_by_sysid: bool = False
    #: PX4 holds for COM_FAIL_ACT_T before a failsafe action
    failsafe_hold_param: str | None = None
    software_version: int = 0
    #: item 0 of a mission is home (ArduPilot: it is overwritten and never flown); the
    #: mission goes back to its first item at disarming (ArduPilot SITL, seen)
    mission_home_item: bool = False
    #: (PX4 keeps its current item across an upload instead, seen on SITL)
    #: MISSION_CURRENT is sent whenever the item changes (PX4); ArduPilot sends it only in
    #: its streams or on request, and says MISSION_ITEM_REACHED (seen on SITL)
    mission_current_on_change: bool = True

    def mode_name(self, custom_mode: int) -> str | None:
        """The mode name for a ``custom_mode`` value, or None if unknown."""
        for name, (value, _) in self.modes.items():
            if value == custom_mode:
                return name
        return None

    def custom_mode(self, name: str) -> int:
        """The ``custom_mode`` value of mode ``name``."""
        return self.modes[name][0]

    def behaviour(self, name: str) -> Behaviour:
        """What mode ``name`` makes the vehicle do."""
        return self.modes[name][1]

    def decode_set_mode(self, base_mode: float, main: float, sub: float) -> str | None:
        """Mode name requested by DO_SET_MODE params 1-3 (or SET_MODE), None if unknown."""
        if not int(base_mode) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return None
        if self.name == "px4":
            value = (int(main) & 0xFF) << 16 | (int(sub) & 0xFF) << 24
            name = self.mode_name(value)
            if name is None and int(main) == 4:  # AUTO with an unknown sub-mode
                return None
            return name if name is not None else self.mode_name((int(main) & 0xFF) << 16)
        return self.mode_name(int(main))


def _px4(main: int, sub: int = 0) -> int:
    return main << 16 | sub << 24


_GLOBAL_FRAMES = frozenset(
    {
        mavlink2.MAV_FRAME_GLOBAL,
        mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mavlink2.MAV_FRAME_GLOBAL_INT,
        mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)

_PX4 = AutopilotProfile(
    name="px4",
    mav_autopilot=mavlink2.MAV_AUTOPILOT_PX4,
    modes={
        "MANUAL": (_px4(1), Behaviour.HOLD),
        "ALTCTL": (_px4(2), Behaviour.HOLD),
        "POSCTL": (_px4(3), Behaviour.HOLD),
        "AUTO.READY": (_px4(4, 1), Behaviour.HOLD),
        "AUTO.TAKEOFF": (_px4(4, 2), Behaviour.TAKEOFF),
        "AUTO.LOITER": (_px4(4, 3), Behaviour.GUIDED),
        "AUTO.MISSION": (_px4(4, 4), Behaviour.MISSION),
        "AUTO.RTL": (_px4(4, 5), Behaviour.RTL),
        "AUTO.LAND": (_px4(4, 6), Behaviour.LAND),
        "ACRO": (_px4(5), Behaviour.HOLD),
        "OFFBOARD": (_px4(6), Behaviour.GUIDED),
        "STABILIZED": (_px4(7), Behaviour.HOLD),
    },
    boot_mode="AUTO.LOITER",
    takeoff_mode="AUTO.TAKEOFF",
    guided_mode="AUTO.LOITER",
    hold_mode="AUTO.LOITER",
    rtl_mode="AUTO.RTL",
    land_mode="AUTO.LAND",
    mission_mode="AUTO.MISSION",
    offboard_mode="OFFBOARD",
    takeoff_alt_is_amsl=True,
    takeoff_needs_guided=False,
    no_arm_modes=frozenset(),
    params={
        "MIS_TAKEOFF_ALT": 2.5,
        "RTL_RETURN_ALT": 30.0,
        "RTL_DESCEND_ALT": 10.0,
        "NAV_DLL_ACT": 0.0,  # GCS-loss failsafe disabled (PX4 default)
        "COM_DL_LOSS_T": 10.0,  # x speedup, as PX4's SITL rcS does
        "COM_DISARM_PRFLT": 10.0,
        "COM_DISARM_LAND": 2.0,
        "COM_FAIL_ACT_T": 5.0,
        "COM_LOW_BAT_ACT": 3.0,  # SITL rcS default: RTL at critical, land at emergency
        "BAT_LOW_THR": 0.15,
        "BAT_CRIT_THR": 0.07,
        "BAT_EMERGEN_THR": 0.05,
        "MPC_XY_CRUISE": 10.0,
        "MPC_Z_V_AUTO_UP": 2.5,
        "MPC_Z_V_AUTO_DN": 1.5,
    },
    param_names={
        "takeoff_alt_m": ("MIS_TAKEOFF_ALT", 1.0),
        "rtl_alt_m": ("RTL_RETURN_ALT", 1.0),
        "gcs_timeout_s": ("COM_DL_LOSS_T", 1.0),
        "gcs_action": ("NAV_DLL_ACT", 1.0),
        "auto_disarm_s": ("COM_DISARM_PRFLT", 1.0),
        "landed_disarm_s": ("COM_DISARM_LAND", 1.0),
        "speed_m_s": ("MPC_XY_CRUISE", 1.0),
        "climb_m_s": ("MPC_Z_V_AUTO_UP", 1.0),
        "descent_m_s": ("MPC_Z_V_AUTO_DN", 1.0),
    },
    reposition_frames=frozenset({mavlink2.MAV_FRAME_GLOBAL_INT}),
    bad_frame_result=MAV_RESULT_COMMAND_UNSUPPORTED_MAV_FRAME,
    reposition_long_result=None,
    arm_denied_result=mavlink2.MAV_RESULT_TEMPORARILY_REJECTED,
    disarm_in_air_result=mavlink2.MAV_RESULT_TEMPORARILY_REJECTED,
    takeoff_denied_result=mavlink2.MAV_RESULT_TEMPORARILY_REJECTED,
    takeoff_airborne_result=None,
    takeoff_while_disarmed_arms_mode=True,
    mode_denied_result=mavlink2.MAV_RESULT_TEMPORARILY_REJECTED,
    interval_unknown_result=mavlink2.MAV_RESULT_FAILED,
    request_unknown_result=mavlink2.MAV_RESULT_DENIED,
    reposition_on_ground_takes_off=True,
    spool_up_s=1.0,
    early_reposition_cancels_takeoff=False,
    boot_s=4.5,
    gps_fix_s=2.0,
    landed_disarm_s=2.0,
    mode_after_landing="AUTO.LOITER",
    extra_streams=frozenset({mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT}),
    streams_by_default=True,
    gcs_by_sysid=False,
    failsafe_hold_param="COM_FAIL_ACT_T",
    software_version=0x010F00FF,
)

_ARDUPILOT = AutopilotProfile(
    name="ardupilot",
    mav_autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes={
        "STABILIZE": (0, Behaviour.HOLD),
        "ACRO": (1, Behaviour.HOLD),
        "ALT_HOLD": (2, Behaviour.HOLD),
        "AUTO": (3, Behaviour.MISSION),
        "GUIDED": (4, Behaviour.GUIDED),
        "LOITER": (5, Behaviour.HOLD),
        "RTL": (6, Behaviour.RTL),
        "CIRCLE": (7, Behaviour.HOLD),
        "LAND": (9, Behaviour.LAND),
        "POSHOLD": (16, Behaviour.HOLD),
        "BRAKE": (17, Behaviour.HOLD),
        "SMART_RTL": (21, Behaviour.RTL),
    },
    boot_mode="STABILIZE",
    takeoff_mode="GUIDED",
    guided_mode="GUIDED",
    hold_mode="LOITER",
    rtl_mode="RTL",
    land_mode="LAND",
    mission_mode="AUTO",
    takeoff_alt_is_amsl=False,
    takeoff_needs_guided=True,
    no_arm_modes=frozenset({"RTL", "LAND", "AUTO", "SMART_RTL", "CIRCLE"}),
    params={
        "RTL_ALT": 1500.0,
        "RTL_LOIT_TIME": 5000.0,
        "RTL_CONE_SLOPE": 3.0,
        "FS_GCS_ENABLE": 0.0,  # GCS failsafe disabled (ArduPilot default)
        "FS_GCS_TIMEOUT": 5.0,
        "MAV_GCS_SYSID": 255.0,
        "DISARM_DELAY": 10.0,
        "BATT_CAPACITY": 3300.0,  # replaced per vehicle by its true capacity
        "BATT_LOW_MAH": 0.0,  # capacity failsafes disabled (ArduPilot default)
        "BATT_FS_LOW_ACT": 0.0,
        "BATT_CRT_MAH": 0.0,
        "BATT_FS_CRT_ACT": 0.0,
        "WPNAV_SPEED": 1000.0,
        "WPNAV_SPEED_UP": 250.0,
        "WPNAV_SPEED_DN": 150.0,
    },
    param_names={
        "rtl_alt_m": ("RTL_ALT", 0.01),
        "gcs_timeout_s": ("FS_GCS_TIMEOUT", 1.0),
        "gcs_action": ("FS_GCS_ENABLE", 1.0),
        "auto_disarm_s": ("DISARM_DELAY", 1.0),
        "speed_m_s": ("WPNAV_SPEED", 0.01),
        "climb_m_s": ("WPNAV_SPEED_UP", 0.01),
        "descent_m_s": ("WPNAV_SPEED_DN", 0.01),
    },
    reposition_frames=_GLOBAL_FRAMES,
    bad_frame_result=mavlink2.MAV_RESULT_DENIED,
    reposition_long_result=mavlink2.MAV_RESULT_UNSUPPORTED,
    arm_denied_result=mavlink2.MAV_RESULT_FAILED,
    disarm_in_air_result=mavlink2.MAV_RESULT_FAILED,
    takeoff_denied_result=mavlink2.MAV_RESULT_FAILED,
    takeoff_airborne_result=mavlink2.MAV_RESULT_FAILED,
    takeoff_while_disarmed_arms_mode=False,
    mode_denied_result=mavlink2.MAV_RESULT_FAILED,
    interval_unknown_result=mavlink2.MAV_RESULT_DENIED,
    request_unknown_result=mavlink2.MAV_RESULT_FAILED,
    reposition_on_ground_takes_off=False,
    spool_up_s=2.5,
    early_reposition_cancels_takeoff=True,
    boot_s=41.5,
    gps_fix_s=10.0,
    landed_disarm_s=2.0,
    rtl_cone_slope=3.0,
    mode_after_landing=None,
    extra_streams=frozenset(
        {mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT}
    ),
    streams_by_default=False,
    gcs_by_sysid=True,
    failsafe_hold_param=None,
    software_version=0x040700FF,
    mission_home_item=True,
    mission_current_on_change=False,
)

#: The personalities by name.
PROFILES: dict[str, AutopilotProfile] = {"px4": _PX4, "ardupilot": _ARDUPILOT}
