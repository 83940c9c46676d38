"""Fakes and conformance suites for the controller's seams (like ``trio.testing``).

- ``FakeVehicle``: in-memory vehicle with physics from :mod:`energy` (unit tests of agents).
- ``FaultyBus(inner, ...)``: a Bus wrapper that duplicates, delays and reorders messages
  (at least once, never lost), for services whose books must not depend on exactly-once.
- ``check_bus(make_bus)``: the conformance suite every :class:`~fleet_controller.transports.bus.Bus`
  implementation passes (in-process and MQTT); ``sample_messages()`` the messages it sends
  (one or more of every type, edge values included).
- ``check_clock(make_clock)``: the conformance suite of the Clock seam (scaled wall clock
  and virtual clock).
- ``check_vehicle(make_vehicle)``: the conformance suite of the Vehicle seam (fake,
  MAVLink and MAVSDK against ``mav_sim``).
- ``TcpCutter(host, port)``: a TCP proxy that cuts its connections on demand (an MQTT
  client's link to its broker, in fault tests).
- ``UdpProxy`` / ``Impairment``: a seeded lossy, duplicating, reordering, delaying UDP relay
  to put between vehicles and the controller.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "FakeVehicle",
    "FaultyBus",
    "Impairment",
    "ProxyStats",
    "TcpCutter",
    "UdpProxy",
    "check_bus",
    "check_clock",
    "check_vehicle",
    "distance_m",
    "offset_m",
    "sample_messages",
]

_WHERE = {
    "FakeVehicle": "fleet_controller.testing._fake_vehicle",
    "FaultyBus": "fleet_controller.testing._faulty_bus",
    "check_bus": "fleet_controller.testing._bus_checks",
    "check_clock": "fleet_controller.testing._clock_checks",
    "sample_messages": "fleet_controller.testing._bus_checks",
    "check_vehicle": "fleet_controller.testing._vehicle_checks",
    "TcpCutter": "fleet_controller.testing._tcp_cutter",
    "distance_m": "fleet_controller.testing._vehicle_checks",
    "offset_m": "fleet_controller.testing._vehicle_checks",
    "Impairment": "fleet_controller.testing._udp_proxy",
    "ProxyStats": "fleet_controller.testing._udp_proxy",
    "UdpProxy": "fleet_controller.testing._udp_proxy",
}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'fleet_controller.testing' has no attribute {name!r}")
