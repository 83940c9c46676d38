"""Autopilot personalities: what differs between PX4 and ArduPilot Copter on the wire.

A profile is the HEARTBEAT ``autopilot`` value, the ``custom_mode`` encoding, the takeoff
altitude convention (PX4: NAV_TAKEOFF param7 is AMSL, NaN means ``MIS_TAKEOFF_ALT`` above
home; ArduPilot: param7 is metres above home and the vehicle must be in GUIDED), and the
parameter names of the few settings the emulator honours.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

__all__ = ["PROFILES", "AutopilotProfile", "Behaviour"]


class Behaviour(enum.Enum):
    """What a flight mode makes the emulated vehicle do (personality independent)."""

    HOLD = "hold"  # keep position (manual-ish modes too: there is no pilot)
    GUIDED = "guided"  # follow DO_REPOSITION / SET_POSITION_TARGET_GLOBAL_INT
    TAKEOFF = "takeoff"
    RTL = "rtl"
    LAND = "land"


@dataclass(frozen=True, slots=True, kw_only=True)
class AutopilotProfile:
    """One autopilot personality.

    ``modes`` maps a mode name to (custom_mode, behaviour); ``param_names`` maps the
    emulator's settings (``takeoff_alt_m``, ``rtl_alt``, ``gcs_timeout_s``) to
    personality parameter names and their scale (value in the unit of the setting =
    parameter value * scale).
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
    takeoff_alt_is_amsl: bool
    takeoff_needs_guided: bool
    no_arm_modes: frozenset[str]
    params: dict[str, float]
    param_names: dict[str, tuple[str, float]]
    offboard_mode: str | None = None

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
        if not int(base_mode) & 1:  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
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


_PX4 = AutopilotProfile(
    name="px4",
    mav_autopilot=12,  # MAV_AUTOPILOT_PX4
    modes={
        "MANUAL": (_px4(1), Behaviour.HOLD),
        "ALTCTL": (_px4(2), Behaviour.HOLD),
        "POSCTL": (_px4(3), Behaviour.HOLD),
        "AUTO.READY": (_px4(4, 1), Behaviour.HOLD),
        "AUTO.TAKEOFF": (_px4(4, 2), Behaviour.TAKEOFF),
        "AUTO.LOITER": (_px4(4, 3), Behaviour.GUIDED),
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
    offboard_mode="OFFBOARD",
    takeoff_alt_is_amsl=True,
    takeoff_needs_guided=False,
    no_arm_modes=frozenset(),
    params={
        "MIS_TAKEOFF_ALT": 2.5,
        "RTL_RETURN_ALT": 60.0,
        "RTL_DESCEND_ALT": 30.0,
        "COM_DL_LOSS_T": 5.0,
        "MPC_XY_CRUISE": 10.0,
        "MPC_Z_VEL_MAX_UP": 2.5,
        "MPC_Z_VEL_MAX_DN": 1.5,
    },
    param_names={
        "takeoff_alt_m": ("MIS_TAKEOFF_ALT", 1.0),
        "rtl_alt_m": ("RTL_RETURN_ALT", 1.0),
        "gcs_timeout_s": ("COM_DL_LOSS_T", 1.0),
        "speed_m_s": ("MPC_XY_CRUISE", 1.0),
        "climb_m_s": ("MPC_Z_VEL_MAX_UP", 1.0),
        "descent_m_s": ("MPC_Z_VEL_MAX_DN", 1.0),
    },
)

_ARDUPILOT = AutopilotProfile(
    name="ardupilot",
    mav_autopilot=3,  # MAV_AUTOPILOT_ARDUPILOTMEGA
    modes={
        "STABILIZE": (0, Behaviour.HOLD),
        "ACRO": (1, Behaviour.HOLD),
        "ALT_HOLD": (2, Behaviour.HOLD),
        "AUTO": (3, Behaviour.HOLD),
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
    takeoff_alt_is_amsl=False,
    takeoff_needs_guided=True,
    no_arm_modes=frozenset({"RTL", "LAND", "AUTO", "SMART_RTL", "CIRCLE"}),
    params={
        "RTL_ALT": 1500.0,
        "FS_GCS_ENABLE": 1.0,
        "FS_GCS_TIMEOUT": 5.0,
        "WPNAV_SPEED": 1000.0,
        "WPNAV_SPEED_UP": 250.0,
        "WPNAV_SPEED_DN": 150.0,
    },
    param_names={
        "rtl_alt_m": ("RTL_ALT", 0.01),
        "gcs_timeout_s": ("FS_GCS_TIMEOUT", 1.0),
        "speed_m_s": ("WPNAV_SPEED", 0.01),
        "climb_m_s": ("WPNAV_SPEED_UP", 0.01),
        "descent_m_s": ("WPNAV_SPEED_DN", 0.01),
    },
)

#: The personalities by name.
PROFILES: dict[str, AutopilotProfile] = {"px4": _PX4, "ardupilot": _ARDUPILOT}
