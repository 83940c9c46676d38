"""An in-memory Vehicle for fast, deterministic unit tests of the agent runtime.

Physics is the emulator's (:mod:`energy.flight` and :mod:`energy.geo`, shared with
``mav_sim``): straight lines at the cruise speed (``energy.EnergyParams.speed_m_s``), climb and
descent
at fixed rates (horizontal and vertical motion at the same time), hover power whatever the
motion, charging with the closed-form curve while landed, disarmed and at home. State is
advanced exactly, segment by segment, to ``clock.now()`` whenever it is read, so the result
does not depend on how often that is.

Faults can be injected: :meth:`FakeVehicle.stop_heartbeats` (``status.connected`` goes
False and nothing is answered), :meth:`FakeVehicle.never_ack` (chosen commands time out
with LinkTimeout), :meth:`FakeVehicle.reject` (chosen commands raise CommandRejected).
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

from energy import (
    DEFAULT_PARAMS,
    Battery,
    EnergyParams,
    FlightRates,
    LocalFrame,
    draw,
    leg_times_s,
    move,
)
from fleet_controller.core.errors import LinkError, LinkTimeout
from fleet_controller.core.vehicle import BatterySample, LandedState, PositionSample, VehicleStatus
from fleet_controller.runtime.clock import Clock, ScaledClock
from fleet_controller.transports.vehicle_base import (
    BackgroundTasks,
    TelemetryState,
    command_rejected,
)

__all__ = ["FakeVehicle"]

_HOME_RADIUS_M = 5.0
_EPS = 1e-9
#: Fake command names -> the MAV_CMD they stand for (CommandRejected.command).
COMMANDS: dict[str, int | None] = {
    "arm": 400,
    "takeoff": 22,
    "goto": 192,
    "return_to_launch": 20,
    "land": 21,
    "release_payload": 211,
    "load_payload": None,
    "set_telemetry_rate": 511,
}
_MODES = {
    "px4": {"boot": "AUTO.LOITER", "hold": "AUTO.LOITER", "rtl": "AUTO.RTL", "land": "AUTO.LAND"},
    "ardupilot": {"boot": "STABILIZE", "hold": "GUIDED", "rtl": "RTL", "land": "LAND"},
}
DENIED = 2


class FakeVehicle(TelemetryState):
    """An in-memory aircraft implementing :class:`~fleet_controller.core.vehicle.Vehicle`.

    Parameters
    ----------
    uav_id : int, default 0
        The fleet's id for it.
    clock : Clock, optional
        Where sim time comes from (``now()``, ``speedup``); default a ``ScaledClock(1)``.
    autopilot : {"px4", "ardupilot"}, default "px4"
        Only changes the mode names reported.
    home : (lat_deg, lon_deg, alt_amsl_m)
        The FC; default ArduPilot SITL's CMAC home.
    soh : float, default 1
        Hidden state of health of the battery (never reported).
    soc_percent : float, default 100
        Initial state of charge.
    energy : EnergyParams
        Physical constants (Table 1).
    climb_rate_m_s, descent_rate_m_s : float, default 2.5 and 1.5
        Vertical speeds.
    telemetry_period_s : float, default 0.02
        Wall seconds between telemetry samples from the background task.
    unacked_delay_s : float, default 0
        Wall seconds an unanswered command waits before raising LinkTimeout.
    has_payload_param : bool, default True
        False behaves like real hardware: ``load_payload`` is a no-op.
    """

    def __init__(
        self,
        *,
        uav_id: int = 0,
        clock: Clock | None = None,
        autopilot: str = "px4",
        home: tuple[float, float, float] = (-35.363261, 149.165230, 584.0),
        soh: float = 1.0,
        soc_percent: float = 100.0,
        energy: EnergyParams = DEFAULT_PARAMS,
        climb_rate_m_s: float = 2.5,
        descent_rate_m_s: float = 1.5,
        telemetry_period_s: float = 0.02,
        unacked_delay_s: float = 0.0,
        has_payload_param: bool = True,
    ) -> None:
        if autopilot not in _MODES:
            raise ValueError(f"autopilot must be one of {sorted(_MODES)}, got {autopilot!r}")
        super().__init__()
        for name, value in (
            ("climb_rate_m_s", climb_rate_m_s),
            ("descent_rate_m_s", descent_rate_m_s),
            ("telemetry_period_s", telemetry_period_s),
        ):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        self.uav_id = uav_id
        self.autopilot = autopilot
        self.clock: Clock = clock if clock is not None else ScaledClock(1.0)
        self._home = (float(home[0]), float(home[1]), float(home[2]))
        self._frame = LocalFrame(self._home[0], self._home[1])
        self.battery_model = Battery(soh, soc_percent, energy)
        self.energy = energy
        self.climb_rate_m_s = climb_rate_m_s
        self.descent_rate_m_s = descent_rate_m_s
        self.telemetry_period_s = telemetry_period_s
        self.unacked_delay_s = unacked_delay_s
        self.has_payload_param = has_payload_param
        self._modes = _MODES[autopilot]
        # kinematics, local north/east/up (m) around home
        self.n = self.e = self.u = 0.0
        self._target = (0.0, 0.0, 0.0)
        self._speed = 0.0
        self._phase = "ground"  # ground, takeoff, hold, rtl_return, descend
        self.payload_kg = 0.0
        self.armed = False
        self.mode = self._modes["boot"]
        self.landed = LandedState.ON_GROUND
        self.lost = False
        self._t = self.clock.now()
        # faults and bookkeeping
        self._heartbeats = True
        self._never_ack: set[str] | None = set()
        self._reject: dict[str, int] = {}
        self.commands: list[tuple[float, str, tuple[Any, ...]]] = []
        self.rates_hz: dict[str, float] = {}
        self._loops = BackgroundTasks()
        self._open = False

    def __repr__(self) -> str:
        return (
            f"FakeVehicle(uav_id={self.uav_id}, phase={self._phase!r}, "
            f"soc={self.battery_model.soc_percent:.2f})"
        )

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> FakeVehicle:
        self._open = True
        await self._loops.start({f"fake[{self.uav_id}].telemetry": self._telemetry_loop()})
        self._sample()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self._open = False
        self._close_telemetry()
        await self._loops.stop(*exc_info)

    async def _telemetry_loop(self) -> None:
        while True:
            await asyncio.sleep(self.telemetry_period_s)
            if self._heartbeats:
                self._sample()

    def _sample(self) -> None:
        self.advance()
        t = self._t
        lat, lon = self.latlon()
        position = PositionSample(
            lat_deg=lat,
            lon_deg=lon,
            alt_amsl_m=self._home[2] + self.u,
            relative_alt_m=self.u,
            time_s=t,
            ground_speed_m_s=self._speed,
        )
        if self._publish_position(position):
            soc = max(self.battery_model.soc_percent, 0.0)
            self._publish_battery_sample(BatterySample(soc_percent=soc, time_s=t))
        self._status_changed()

    # ------------------------------------------------------------------ faults

    def stop_heartbeats(self) -> None:
        """The vehicle goes silent: ``connected`` False, no telemetry, no answers."""
        self._heartbeats = False
        self._status_changed()

    def resume_heartbeats(self) -> None:
        """The vehicle talks again."""
        self._heartbeats = True
        self._sample()

    def never_ack(self, *commands: str) -> None:
        """Never answer ``commands`` (names of the Vehicle methods); none given: all."""
        unknown = set(commands) - set(COMMANDS)
        if unknown:
            raise ValueError(f"unknown commands {sorted(unknown)}; known: {sorted(COMMANDS)}")
        self._never_ack = set(commands) if commands else None

    def reject(self, command: str, result: int = DENIED) -> None:
        """Answer ``command`` with MAV_RESULT ``result`` (e.g. 2 DENIED, 4 FAILED)."""
        if command not in COMMANDS:
            raise ValueError(f"unknown command {command!r}; known: {sorted(COMMANDS)}")
        self._reject[command] = result

    def heal(self) -> None:
        """Undo every injected fault."""
        self._never_ack = set()
        self._reject.clear()
        self.resume_heartbeats()

    # ------------------------------------------------------------------ geometry

    def latlon(self) -> tuple[float, float]:
        """Current ``(lat_deg, lon_deg)``."""
        return self._frame.to_global(self.n, self.e)

    def _to_local(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        return self._frame.to_local(lat_deg, lon_deg)

    # ------------------------------------------------------------------ physics

    def advance(self) -> None:
        """Integrate the state exactly up to ``clock.now()``."""
        now = self.clock.now()
        dt = now - self._t
        if dt <= 0:
            return
        self._t = now
        while dt > _EPS:
            if self._phase == "ground":
                self._speed = 0.0
                at_home = math.hypot(self.n, self.e) <= _HOME_RADIUS_M
                charging = not self.armed and not self.lost and at_home
                if charging and self.battery_model.soc_percent < 100.0:
                    self.battery_model.charge(dt)
                return
            dt -= self._step(dt)

    def _step(self, dt: float) -> float:
        rates = FlightRates(
            speed_m_s=self.energy.speed_m_s,
            climb_m_s=self.climb_rate_m_s,
            descent_m_s=self.descent_rate_m_s,
        )
        pos = (self.n, self.e, self.u)
        th, tv = leg_times_s(pos, self._target, rates)
        seg = max(th, tv)
        if seg == 0.0:
            if self._arrive():
                return 0.0
            seg = math.inf  # holding
        step = min(dt, seg)
        _, rate = draw(self.payload_kg, self.battery_model.soh, self.energy)
        to_empty = max(self.battery_model.soc_percent, 0.0) / rate
        dying = to_empty <= step
        step = min(step, to_empty)
        motion = move(pos, self._target, step, rates)
        self.n, self.e, self.u = motion.position
        self._speed = math.hypot(motion.velocity[0], motion.velocity[1])
        self.battery_model.discharge(step, self.payload_kg)
        if dying:
            self._crash()
        return max(step, _EPS) if not dying else dt

    def _arrive(self) -> bool:
        """Take the transition at a target; True if the phase changed."""
        if self._phase == "takeoff":
            self._phase, self.landed = "hold", LandedState.IN_AIR
            return True
        if self._phase == "rtl_return":
            self._phase, self.landed = "descend", LandedState.LANDING
            self._target = (self.n, self.e, 0.0)
            return True
        if self._phase == "descend":
            self._touchdown()
            return True
        return False

    def _touchdown(self) -> None:
        self.u = 0.0
        self._speed = 0.0
        self._phase = "ground"
        self.landed = LandedState.ON_GROUND
        self.armed = False

    def _crash(self) -> None:
        self.lost = True
        self._touchdown()

    # ------------------------------------------------------------------ Vehicle: telemetry

    async def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Ready at once while heartbeats flow; LinkTimeout after ``timeout_s`` otherwise."""
        self._ensure_open()
        try:
            async with asyncio.timeout(timeout_s):
                while not self._heartbeats:
                    await asyncio.sleep(self.telemetry_period_s)
        except TimeoutError as exc:
            raise LinkTimeout(f"fake {self.uav_id}: no heartbeat") from exc

    @property
    def home(self) -> tuple[float, float, float]:
        """``(lat_deg, lon_deg, alt_amsl_m)`` of home."""
        return self._home

    @property
    def rejected_samples(self) -> dict[str, int]:
        """Implausible samples ignored: the fake makes none."""
        return {}

    @property
    def status(self) -> VehicleStatus:
        """Armed, mode, landed state, link health."""
        return VehicleStatus(
            armed=self.armed,
            mode=self.mode,
            landed=self.landed,
            connected=self._heartbeats and self._open,
            emergency=self.lost,
        )

    # ------------------------------------------------------------------ Vehicle: commands

    def _ensure_open(self) -> None:
        if not self._open:
            raise LinkError(f"fake {self.uav_id} is not open (use 'async with')")

    async def _command(self, name: str, *args: Any) -> None:
        """Apply the fault rules for ``name``; return when the command is 'ACCEPTED'."""
        self._ensure_open()
        self.commands.append((self.clock.now(), name, args))
        silent = not self._heartbeats or self._never_ack is None or name in self._never_ack
        if silent:
            await asyncio.sleep(self.unacked_delay_s)
            raise LinkTimeout(f"fake {self.uav_id}: no answer to {name}")
        if name in self._reject:
            raise command_rejected(
                f"fake {self.uav_id}: {name}", COMMANDS[name], self._reject[name]
            )
        self.advance()

    def _deny(self, name: str, why: str) -> None:
        raise command_rejected(f"fake {self.uav_id}: {name} ({why})", COMMANDS[name], DENIED)

    async def load_payload(self, mass_kg: float) -> None:
        """Carry ``mass_kg`` from now on (no-op if ``has_payload_param`` is False)."""
        if not (math.isfinite(mass_kg) and mass_kg >= 0):
            raise ValueError(f"mass_kg must be finite and >= 0, got {mass_kg!r}")
        await self._command("load_payload", mass_kg)
        if self.has_payload_param:
            self.payload_kg = float(mass_kg)

    async def release_payload(self) -> None:
        """Drop the parcel."""
        await self._command("release_payload")
        self.payload_kg = 0.0

    async def arm(self) -> None:
        """Arm (denied when lost or empty)."""
        await self._command("arm")
        if self.lost or self.battery_model.soc_percent <= 0:
            self._deny("arm", "battery empty or vehicle lost")
        if not self.armed and self._modes["hold"] == "GUIDED":
            self.mode = "GUIDED"
        self.armed = True
        self._status_changed()

    async def takeoff(self, relative_alt_m: float) -> None:
        """Climb to ``relative_alt_m`` above home (denied unless armed)."""
        if not (math.isfinite(relative_alt_m) and relative_alt_m > 0):
            raise ValueError(f"relative_alt_m must be finite and > 0, got {relative_alt_m!r}")
        await self._command("takeoff", relative_alt_m)
        if self._phase != "ground":
            return  # already flying: a retry
        if not self.armed:
            self._deny("takeoff", "not armed")
        self._phase, self.landed = "takeoff", LandedState.TAKEOFF
        self._target = (self.n, self.e, float(relative_alt_m))
        self._status_changed()

    async def goto(self, lat_deg: float, lon_deg: float, relative_alt_m: float) -> None:
        """Fly straight to the point and hold (denied on the ground)."""
        await self._command("goto", lat_deg, lon_deg, relative_alt_m)
        if self._phase == "ground":
            self._deny("goto", "not flying")
        n, e = self._to_local(lat_deg, lon_deg)
        self._phase, self.landed = "hold", LandedState.IN_AIR
        self.mode = self._modes["hold"]
        self._target = (n, e, max(float(relative_alt_m), 1.0))
        self._status_changed()

    async def return_to_launch(self) -> None:
        """Fly home at the current altitude, descend, land, disarm."""
        await self._command("return_to_launch")
        self.mode = self._modes["rtl"]
        if self._phase != "ground":
            self._phase, self.landed = "rtl_return", LandedState.IN_AIR
            self._target = (0.0, 0.0, self.u)
        self._status_changed()

    async def land(self) -> None:
        """Descend where it is, land, disarm."""
        await self._command("land")
        self.mode = self._modes["land"]
        if self._phase != "ground":
            self._phase, self.landed = "descend", LandedState.LANDING
            self._target = (self.n, self.e, 0.0)
        self._status_changed()

    async def set_telemetry_rate(self, kind: str, rate_hz: float) -> None:
        """Recorded in :attr:`rates_hz`; the fake samples every ``telemetry_period_s``."""
        if kind not in ("battery", "position", "status", "system_time"):
            raise ValueError(f"unknown telemetry kind {kind!r}")
        await self._command("set_telemetry_rate", kind, rate_hz)
        self.rates_hz[kind] = float(rate_hz)
