"""Fakes and conformance suites for the controller's seams (like ``trio.testing``).

- ``FakeVehicle``: in-memory vehicle with physics from :mod:`energy` (unit tests of agents).
- ``check_bus(make_bus)``: the conformance suite every :class:`~fleet_controller.bus.Bus`
  implementation passes (in-process and MQTT).
- ``check_vehicle(make_vehicle)``: the conformance suite of the Vehicle seam (fake and
  MAVLink against ``mav_sim``).
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["FakeVehicle", "check_bus", "check_vehicle"]

_WHERE = {
    "FakeVehicle": "fleet_controller.testing._fake_vehicle",
    "check_bus": "fleet_controller.testing._bus_checks",
    "check_vehicle": "fleet_controller.testing._vehicle_checks",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'fleet_controller.testing' has no attribute {name!r}")
