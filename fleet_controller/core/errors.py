"""Errors raised by the fleet controller.

The whole tree::

    FleetError
    ├── ConfigError (also ValueError)      a configuration value is invalid
    ├── NotFittedError (also ValueError)   a policy was used before it was fitted
    ├── InvalidTransition                  a UAV state-machine event that its state forbids
    ├── LinkError                          talking to a vehicle failed
    │   ├── LinkTimeout                    no answer (e.g. no COMMAND_ACK after retries)
    │   └── CommandRejected                the vehicle answered with a refusal
    ├── BusError                           the FC <-> UAV message bus failed
    └── StoreError (store.py)              the FC's order store refused a change

Third-party errors (OSError, pymavlink, aiomqtt) are translated at the edge with
``raise ... from exc``.
"""

from __future__ import annotations

__all__ = [
    "BusError",
    "CommandRejected",
    "ConfigError",
    "FleetError",
    "InvalidTransition",
    "LinkError",
    "LinkTimeout",
    "NotFittedError",
]


class FleetError(Exception):
    """Root of every error the fleet controller raises on purpose."""


class ConfigError(FleetError, ValueError):
    """A configuration value is invalid; the message names the value."""


class NotFittedError(FleetError, ValueError):
    """A bidding policy was asked for a decision before it was fitted."""


class InvalidTransition(FleetError):
    """A UAV controller received an event its current state does not allow."""

    def __init__(self, uav_id: int, state: str, event: str) -> None:
        super().__init__(f"UAV {uav_id}: event {event!r} is not allowed in state {state!r}")
        self.uav_id = uav_id
        self.state = state
        self.event = event


class LinkError(FleetError):
    """Talking to a vehicle failed."""


class LinkTimeout(LinkError):
    """A vehicle did not answer in time."""


class CommandRejected(LinkError):
    """A vehicle refused a command."""


class BusError(FleetError):
    """The FC <-> UAV bus failed."""
