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

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Names load on first use, as fleet_controller's do: the controller's MAVLink link imports
# mav_sim.udp alone, not the emulator.
_EXPORTS: dict[str, str] = {
    "LocalFrame": "energy.geo",
    "offset_latlon": "energy.geo",
    "AUTOPILOTS": "mav_sim._config",
    "DEFAULT_HOME": "mav_sim._config",
    "EmulatorConfig": "mav_sim._config",
    "TelemetryRates": "mav_sim._config",
    "EmulatedFleet": "mav_sim._fleet",
    "Endpoint": "mav_sim._fleet",
    "SimClock": "mav_sim._fleet",
    "INJECTIONS": "mav_sim._vehicle",
    "EmulatedVehicle": "mav_sim._vehicle",
    "VehicleState": "mav_sim._vehicle",
}

if TYPE_CHECKING:  # for type checkers and IDEs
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


def __getattr__(name: str) -> Any:
    where = _EXPORTS.get(name)
    if where is None:
        raise AttributeError(f"module 'mav_sim' has no attribute {name!r}")
    value = getattr(importlib.import_module(where), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
