"""Real autopilots as fleet vehicles: a SITL launcher and a ground charger.

- :class:`SitlFleet` / :class:`SitlConfig` (``launcher``): start N ArduCopter or PX4 SIH
  SITL instances with distinct homes, SoH-scaled batteries and fleet failsafe parameters,
  and stop exactly those; ``fleet sitl`` is its command line.
- :class:`Charger` (``charger``): the paper's charging curve for landed, disarmed copters
  at their FC, on a MAVLink link of its own (ArduPilot: MAV_CMD_BATTERY_RESET on SERIAL1;
  PX4: an emulated smart battery on the GCS port).

Neither is imported by ``fleet_controller`` itself: only ``fleet sitl``, the examples and
the SITL tests use them.
"""

from fleet_controller.sitl.charger import ChargedVehicle, Charger, ChargerStatus
from fleet_controller.sitl.launcher import (
    ARDUPILOT_HOVER_CURRENT_A,
    AUTOPILOTS,
    SitlConfig,
    SitlError,
    SitlFleet,
    SitlInstance,
    find_binary,
    find_copter_parm,
    port_free,
    ports_of,
)

__all__ = [
    "ARDUPILOT_HOVER_CURRENT_A",
    "AUTOPILOTS",
    "ChargedVehicle",
    "Charger",
    "ChargerStatus",
    "SitlConfig",
    "SitlError",
    "SitlFleet",
    "SitlInstance",
    "find_binary",
    "find_copter_parm",
    "port_free",
    "ports_of",
]
