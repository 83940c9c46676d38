"""The Vehicle seam over MAVLink (pymavlink's codec), and the traffic inspector."""

from fleet_controller.transports.mavlink.link import (
    PROFILES,
    AutopilotProfile,
    LinkConfig,
    MavlinkLink,
    MavlinkVehicle,
    VehicleConfig,
    parse_url,
)

__all__ = [
    "PROFILES",
    "AutopilotProfile",
    "LinkConfig",
    "MavlinkLink",
    "MavlinkVehicle",
    "VehicleConfig",
    "parse_url",
]
