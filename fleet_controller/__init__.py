"""Ready, Bid, Go! — a fleet controller for delivery drones with unknown battery health.

The public API, by layer (see the README's architecture section)::

    core (sans-I/O)     SimConfig, UavAgent, LinearSvmPolicy, ThresholdPolicy,
                        FulfilmentCentre, Order, the messages (TaskAnnouncement, Bid, Award,
                        DeliveryReport, UavStatus, OrderRequest, OrderRejected), the errors
    fast simulator      Simulation, SimResult, run_trial
    runtime (asyncio)   FcService, AgentService, LiveConfig, run_live, ScaledClock,
                        ClockView, VirtualClock, Clock
    transports          InProcessBus, MqttBus, MavlinkLink, MavlinkVehicle, OrderStore
    testing             fleet_controller.testing (fakes and conformance suites)

Names are imported on first use, so ``import fleet_controller`` stays cheap and a name
whose optional dependency is missing fails only when it is used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    # errors
    "FleetError": "fleet_controller.core.errors",
    "ConfigError": "fleet_controller.core.errors",
    "NotFittedError": "fleet_controller.core.errors",
    "InvalidTransition": "fleet_controller.core.errors",
    "LinkError": "fleet_controller.core.errors",
    "LinkTimeout": "fleet_controller.core.errors",
    "CommandRejected": "fleet_controller.core.errors",
    "BusError": "fleet_controller.core.errors",
    # core
    "SimConfig": "fleet_controller.core.config",
    "UavAgent": "fleet_controller.core.agent",
    "UavState": "fleet_controller.core.agent",
    "LinearSvmPolicy": "fleet_controller.core.policy",
    "ThresholdPolicy": "fleet_controller.core.policy",
    "FulfilmentCentre": "fleet_controller.core.fc",
    "Order": "fleet_controller.core.orders",
    "TaskAnnouncement": "fleet_controller.core.messages",
    "Bid": "fleet_controller.core.messages",
    "BidKind": "fleet_controller.core.messages",
    "Award": "fleet_controller.core.messages",
    "DeliveryReport": "fleet_controller.core.messages",
    "UavStatus": "fleet_controller.core.messages",
    "OrderRequest": "fleet_controller.core.messages",
    "OrderRejected": "fleet_controller.core.messages",
    "LandedState": "fleet_controller.core.vehicle",
    "Vehicle": "fleet_controller.core.vehicle",
    # the fast simulator
    "Simulation": "fleet_controller.sim",
    "SimResult": "fleet_controller.sim",
    "run_trial": "fleet_controller.sim",
    # the asyncio runtime
    "FcService": "fleet_controller.runtime",
    "AgentService": "fleet_controller.runtime",
    "LiveConfig": "fleet_controller.runtime.live",
    "run_live": "fleet_controller.runtime.live",
    "Clock": "fleet_controller.runtime.clock",
    "ClockView": "fleet_controller.runtime.clock",
    "ScaledClock": "fleet_controller.runtime.clock",
    "VirtualClock": "fleet_controller.runtime.clock",
    # transports
    "InProcessBus": "fleet_controller.transports.bus",
    "MqttBus": "fleet_controller.transports.mqtt",
    "MavlinkLink": "fleet_controller.transports.mavlink",
    "MavlinkVehicle": "fleet_controller.transports.mavlink",
    "OrderStore": "fleet_controller.transports.store",
}

__all__ = [
    "AgentService",
    "Award",
    "Bid",
    "BidKind",
    "BusError",
    "Clock",
    "ClockView",
    "CommandRejected",
    "ConfigError",
    "DeliveryReport",
    "FcService",
    "FleetError",
    "FulfilmentCentre",
    "InProcessBus",
    "InvalidTransition",
    "LandedState",
    "LinearSvmPolicy",
    "LinkError",
    "LinkTimeout",
    "LiveConfig",
    "MavlinkLink",
    "MavlinkVehicle",
    "MqttBus",
    "NotFittedError",
    "Order",
    "OrderRejected",
    "OrderRequest",
    "OrderStore",
    "ScaledClock",
    "SimConfig",
    "SimResult",
    "Simulation",
    "TaskAnnouncement",
    "ThresholdPolicy",
    "UavAgent",
    "UavState",
    "UavStatus",
    "Vehicle",
    "VirtualClock",
    "run_live",
    "run_trial",
]

if TYPE_CHECKING:  # for type checkers and IDEs; at run time names load on first use
    from fleet_controller.core.agent import UavAgent, UavState
    from fleet_controller.core.config import SimConfig
    from fleet_controller.core.errors import (
        BusError,
        CommandRejected,
        ConfigError,
        FleetError,
        InvalidTransition,
        LinkError,
        LinkTimeout,
        NotFittedError,
    )
    from fleet_controller.core.fc import FulfilmentCentre
    from fleet_controller.core.messages import (
        Award,
        Bid,
        BidKind,
        DeliveryReport,
        OrderRejected,
        OrderRequest,
        TaskAnnouncement,
        UavStatus,
    )
    from fleet_controller.core.orders import Order
    from fleet_controller.core.policy import LinearSvmPolicy, ThresholdPolicy
    from fleet_controller.core.vehicle import LandedState, Vehicle
    from fleet_controller.runtime import AgentService, FcService
    from fleet_controller.runtime.clock import Clock, ClockView, ScaledClock, VirtualClock
    from fleet_controller.runtime.live import LiveConfig, run_live
    from fleet_controller.sim import SimResult, Simulation, run_trial
    from fleet_controller.transports.bus import InProcessBus
    from fleet_controller.transports.mavlink import MavlinkLink, MavlinkVehicle
    from fleet_controller.transports.mqtt import MqttBus
    from fleet_controller.transports.store import OrderStore


def __getattr__(name: str) -> Any:
    where = _EXPORTS.get(name)
    if where is None:
        raise AttributeError(f"module 'fleet_controller' has no attribute {name!r}")
    value = getattr(importlib.import_module(where), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
