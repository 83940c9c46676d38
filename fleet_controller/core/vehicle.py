"""The Vehicle seam: what a bidding agent needs from the aircraft it commands.

Implementations:

- :class:`fleet_controller.transports.mavlink.MavlinkVehicle`: MAVLink over pymavlink's codec, for
  ``mav_sim``, PX4/ArduPilot SITL and real autopilots (autopilot profile picked from
  HEARTBEAT.autopilot);
- :class:`fleet_controller.testing.FakeVehicle`: in-memory physics from :mod:`energy`, for
  unit tests of the runtime.

Every command returns once the vehicle accepted it (COMMAND_ACK) and raises
:class:`~fleet_controller.LinkTimeout` or :class:`~fleet_controller.CommandRejected`
otherwise. Telemetry samples carry the vehicle's own time (``time_s``, sim seconds for an
emulator), so an agent can predict when a threshold will be crossed between samples.
"""

from __future__ import annotations

import math
from collections.abc import AsyncIterator, Mapping, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Protocol

#: What a flying vehicle is asked to send (battery; position and status; Hz wall clock):
#: at 200x a battery sample every 4 sim s, and the agents predict the abort and the
#: arrival between samples. Back at the FC the agents ask for less.
FLIGHT_RATES_HZ: tuple[float, float] = (50.0, 20.0)

__all__ = [
    "BatterySample",
    "LandedState",
    "MissionVehicle",
    "PositionSample",
    "Vehicle",
    "VehicleStatus",
    "Waypoint",
]


class LandedState(StrEnum):
    """EXTENDED_SYS_STATE.landed_state, by name."""

    UNKNOWN = "unknown"
    ON_GROUND = "on_ground"
    IN_AIR = "in_air"
    TAKEOFF = "takeoff"
    LANDING = "landing"


@dataclass(frozen=True, slots=True, kw_only=True)
class BatterySample:
    """One battery reading: what the UAV can measure (never its SoH)."""

    soc_percent: float
    time_s: float
    voltage_v: float = float("nan")
    current_a: float = float("nan")


@dataclass(frozen=True, slots=True, kw_only=True)
class PositionSample:
    """One position reading (GLOBAL_POSITION_INT)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float
    time_s: float
    ground_speed_m_s: float = 0.0


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleStatus:
    """HEARTBEAT and EXTENDED_SYS_STATE: armed, mode, landed state, link health."""

    armed: bool
    mode: str
    landed: LandedState
    connected: bool
    #: MAV_STATE_EMERGENCY: the vehicle lost control and is going down
    emergency: bool = False
    #: MAV_STATE_CRITICAL: a failsafe is active (ArduPilot: a battery failsafe, until the
    #: battery is reset); the vehicle still navigates
    failsafe: bool = False

    @property
    def off_the_ground(self) -> bool:
        """Not on the ground, by the landed state; an unknown one (never reported, e.g. its
        stream request lost) counts as off the ground only when armed."""
        if self.landed is LandedState.UNKNOWN:
            return self.armed
        return self.landed is not LandedState.ON_GROUND


@dataclass(frozen=True, slots=True)
class Waypoint:
    """One leg of a mission the autopilot flies on its own: to ``(lat, lon)`` at
    ``relative_alt_m`` above home, then on to the next (``land``: and land there;
    ``release``: open the gripper there first)."""

    lat_deg: float
    lon_deg: float
    relative_alt_m: float
    land: bool = False
    release: bool = False

    def __post_init__(self) -> None:
        if not (
            math.isfinite(self.lat_deg)
            and -90.0 <= self.lat_deg <= 90.0
            and math.isfinite(self.lon_deg)
            and -180.0 <= self.lon_deg <= 180.0
        ):
            raise ValueError(f"bad waypoint position {(self.lat_deg, self.lon_deg)!r}")
        if not (math.isfinite(self.relative_alt_m) and self.relative_alt_m >= 0):
            raise ValueError(f"relative_alt_m must be finite and >= 0, got {self.relative_alt_m!r}")


class Vehicle(Protocol):
    """An aircraft the agent commands (an async context manager)."""

    uav_id: int
    #: "px4" or "ardupilot"
    autopilot: str

    async def __aenter__(self) -> Vehicle: ...  # pragma: no cover - protocol

    async def __aexit__(self, *exc: object) -> None: ...  # pragma: no cover - protocol

    async def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Heartbeat, home position, position estimate and armable; else LinkTimeout."""
        ...  # pragma: no cover - protocol

    @property
    def home(self) -> tuple[float, float, float]:
        """``(lat_deg, lon_deg, alt_amsl_m)`` of home (the FC)."""
        ...  # pragma: no cover - protocol

    @property
    def battery(self) -> BatterySample | None:
        """The latest battery sample."""
        ...  # pragma: no cover - protocol

    @property
    def position(self) -> PositionSample | None:
        """The latest position sample."""
        ...  # pragma: no cover - protocol

    @property
    def status(self) -> VehicleStatus:
        """The latest status."""
        ...  # pragma: no cover - protocol

    @property
    def rejected_samples(self) -> Mapping[str, int]:
        """Telemetry samples ignored as implausible, by reason (e.g. ``time_jump``,
        ``time_backwards``, ``soc_rise_in_air``, ``bad_value``); empty if none."""
        ...  # pragma: no cover - protocol

    def battery_samples(self) -> AsyncIterator[BatterySample]:
        """Every new battery sample, as it arrives (ends when the link closes)."""
        ...  # pragma: no cover - protocol

    def position_samples(self) -> AsyncIterator[PositionSample]:
        """Every new position sample."""
        ...  # pragma: no cover - protocol

    async def load_payload(self, mass_kg: float) -> None:
        """The parcel is loaded (a simulation act: ``SIM_PAYLOAD_KG`` on emulators/SITL)."""
        ...  # pragma: no cover - protocol

    async def arm(self) -> None:
        """Arm the motors (switching to the guided/offboard-like mode first if needed)."""
        ...  # pragma: no cover - protocol

    async def takeoff(self, relative_alt_m: float) -> None:
        """Take off to ``relative_alt_m`` above home."""
        ...  # pragma: no cover - protocol

    async def goto(self, lat_deg: float, lon_deg: float, relative_alt_m: float) -> None:
        """Fly straight to the point and hold there."""
        ...  # pragma: no cover - protocol

    async def release_payload(self) -> None:
        """Open the gripper (MAV_CMD_DO_GRIPPER)."""
        ...  # pragma: no cover - protocol

    async def return_to_launch(self) -> None:
        """Fly home and land (RTL)."""
        ...  # pragma: no cover - protocol

    async def land(self) -> None:
        """Land where it is."""
        ...  # pragma: no cover - protocol

    async def set_telemetry_rate(self, kind: str, rate_hz: float) -> None:
        """Ask for ``kind`` ("battery" or "position") at ``rate_hz`` (wall clock)."""
        ...  # pragma: no cover - protocol


class MissionVehicle(Vehicle, Protocol):
    """A vehicle that flies a mission by itself (MAVLink mission protocol): the agent
    uploads the legs of a delivery, starts it, and may send it on to a later leg (an
    abort); a vehicle left alone (its agent restarting) flies on and lands at the end."""

    @property
    def mission_index(self) -> int | None:
        """The leg being flown (0-based, as uploaded; MISSION_CURRENT), None if unknown."""
        ...  # pragma: no cover - protocol

    async def upload_mission(self, waypoints: Sequence[Waypoint]) -> None:
        """Replace the vehicle's mission (it starts at leg 0)."""
        ...  # pragma: no cover - protocol

    async def start_mission(self) -> None:
        """Fly the uploaded mission from its current leg (ArduPilot AUTO, PX4 AUTO.MISSION)."""
        ...  # pragma: no cover - protocol

    async def set_mission_index(self, index: int) -> None:
        """Go on with leg ``index`` now."""
        ...  # pragma: no cover - protocol

    async def refresh_mission_index(self) -> int | None:
        """Ask the vehicle which leg it flies (MISSION_CURRENT); None if it does not say."""
        ...  # pragma: no cover - protocol

    def expect_mission(self, waypoints: Sequence[Waypoint]) -> None:
        """The vehicle holds this mission already (uploaded by an earlier run of the
        agent): read its MISSION_CURRENT as legs of it."""
        ...  # pragma: no cover - protocol
