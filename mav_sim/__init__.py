"""mav_sim: a lightweight MAVLink 2 multicopter emulator, many vehicles in one process.

MAVSDK and pymavlink fly it as they fly PX4 or ArduPilot SITL, and each personality is as
strict as its real autopilot (``docs/autopilots.md`` lists what is reproduced)::

    async with EmulatedFleet(EmulatorConfig(n_vehicles=3, speedup=10)) as fleet:
        print(fleet.endpoints[0].pymavlink_url)   # udpin:127.0.0.1:14540
        ...
        fleet.state(0).soc_percent                # ground truth, for tests only
        fleet.inject(0, "mode", "AUTO.RTL")       # what a real autopilot does on its own

Vehicle ``i`` sends to ``host:(base_port + i)`` (PX4 SITL layout), or with ``port=P`` all
vehicles share ``host:P``, or with ``tcp_port=P`` vehicle ``i`` serves TCP ``P + 10 i``
(ArduPilot SITL layout). See :class:`EmulatorConfig` for every option. Landed states are
the dialect's ``MAV_LANDED_STATE_*`` values (``VehicleState.landed_state``). Every
vehicle's home is ``DEFAULT_HOME`` (CMAC, ArduPilot SITL's) unless the config says otherwise.
"""

from energy.geo import LocalFrame, offset_latlon
from mav_sim._config import AUTOPILOTS, DEFAULT_HOME, EmulatorConfig, TelemetryRates
from mav_sim._fleet import EmulatedFleet, Endpoint, SimClock
from mav_sim._vehicle import INJECTIONS, EmulatedVehicle, VehicleState

__all__ = [
    "AUTOPILOTS",
    "DEFAULT_HOME",
    "INJECTIONS",
    "EmulatedFleet",
    "EmulatedVehicle",
    "EmulatorConfig",
    "Endpoint",
    "LocalFrame",
    "SimClock",
    "TelemetryRates",
    "VehicleState",
    "offset_latlon",
]
