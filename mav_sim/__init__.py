"""mav_sim: a lightweight MAVLink 2 multicopter emulator, many vehicles in one process.

MAVSDK and pymavlink fly it as they fly PX4 or ArduPilot SITL::

    async with EmulatedFleet(EmulatorConfig(n_vehicles=3, speedup=10)) as fleet:
        print(fleet.endpoints[0].pymavlink_url)   # udpin:127.0.0.1:14540
        ...
        fleet.state(0).soc_percent                # ground truth, for tests only

Vehicle ``i`` sends to ``host:(base_port + i)`` (PX4 SITL layout) or, with ``port=P``, all
vehicles share ``host:P``. See :class:`EmulatorConfig` for every option.
"""

from mav_sim._config import AUTOPILOTS, EmulatorConfig, TelemetryRates
from mav_sim._fleet import EmulatedFleet, Endpoint
from mav_sim._geo import LocalFrame, offset_latlon
from mav_sim._vehicle import EmulatedVehicle, LandedState, VehicleState

__all__ = [
    "AUTOPILOTS",
    "EmulatedFleet",
    "EmulatedVehicle",
    "EmulatorConfig",
    "Endpoint",
    "LandedState",
    "LocalFrame",
    "TelemetryRates",
    "VehicleState",
    "offset_latlon",
]
