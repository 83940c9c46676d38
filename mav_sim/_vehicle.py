"""One emulated multicopter: state, exact piecewise physics, MAVLink command handling.

Motion model. The vehicle flies in a local north/east/up frame around the FC. Horizontal
motion is a straight line at the cruise speed (``energy.speed_m_s``, Table 1, or the
personality's speed parameter); vertical motion at the climb or descent rate; both run at
the same time, so the path is piecewise linear and every event (takeoff altitude reached,
target reached, touchdown, empty battery) has an exact time. :meth:`EmulatedVehicle.advance_to`
integrates segment by segment, so the result does not depend on how often it is called.

Energy model. Whenever the vehicle is airborne (and not falling) it draws the hover power
``energy.power_w(payload_kg)`` whatever its motion, climb and descent included (the
paper's model has no speed term). On the ground, disarmed, at home, it charges with the
closed-form charging curve. If the SoC reaches 0 in the air the vehicle is lost: it
reports MAV_STATE_EMERGENCY, falls, and stops answering.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from energy import Battery, discharge_rate_pct_s, power_w
from mav_sim._geo import LocalFrame
from mav_sim._pack import pack_voltage_v
from mav_sim._profiles import AutopilotProfile, Behaviour

if TYPE_CHECKING:
    from mav_sim._config import EmulatorConfig

__all__ = ["EmulatedVehicle", "LandedState", "VehicleState"]

# MAVLink constants used here (common.xml), kept local so this module needs no dialect.
MAV_RESULT_ACCEPTED = 0
MAV_RESULT_DENIED = 2
MAV_RESULT_UNSUPPORTED = 3
MAV_RESULT_FAILED = 4

MAV_STATE_STANDBY = 3
MAV_STATE_ACTIVE = 4
MAV_STATE_EMERGENCY = 6

MSG_HEARTBEAT = 0
MSG_SYS_STATUS = 1
MSG_SYSTEM_TIME = 2
MSG_GLOBAL_POSITION_INT = 33
MSG_BATTERY_STATUS = 147
MSG_AUTOPILOT_VERSION = 148
MSG_HOME_POSITION = 242
MSG_EXTENDED_SYS_STATE = 245

#: Messages a vehicle can stream (SET_MESSAGE_INTERVAL) or send once (REQUEST_MESSAGE).
STREAMABLE: frozenset[int] = frozenset(
    {
        MSG_HEARTBEAT,
        MSG_SYS_STATUS,
        MSG_SYSTEM_TIME,
        MSG_GLOBAL_POSITION_INT,
        MSG_BATTERY_STATUS,
        MSG_HOME_POSITION,
        MSG_EXTENDED_SYS_STATE,
    }
)

FALL_SPEED_M_S = 15.0  # a lost vehicle drops at roughly terminal speed
HOME_RADIUS_M = 5.0  # "at home" for charging
FORCE_DISARM_MAGIC = 21196.0
_EPS_M = 1e-6
_EPS_S = 1e-9

# SYS_STATUS sensor bits: gyro, accel, mag, baro, GPS, motor outputs, AHRS, battery, prearm.
_SENSORS = 1 | 2 | 4 | 8 | 32 | 0x8000 | 0x200000 | 0x2000000 | 0x10000000
_CAPABILITIES = (
    2 | 8 | 256 | 8192
)  # PARAM_FLOAT, COMMAND_INT, SET_POSITION_TARGET_GLOBAL_INT, MAVLINK2


class LandedState:
    """MAV_LANDED_STATE values."""

    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleState:
    """A snapshot of one vehicle's ground truth (for tests and the simulation, not agents)."""

    index: int
    sysid: int
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float
    north_m: float
    east_m: float
    armed: bool
    mode: str
    landed_state: int
    soc_percent: float
    soh: float
    payload_kg: float
    consumed_wh: float
    lost: bool
    sim_time_s: float


class EmulatedVehicle:
    """One multicopter. I/O-free: it encodes messages with ``mav`` (a pymavlink ``MAVLink``
    whose ``file`` is its link) and reads time from the fleet's clock callables.

    Parameters
    ----------
    index : int
        Position in the fleet (0-based).
    sysid : int
        MAVLink system id (component id is 1).
    config : EmulatorConfig
        Fleet configuration.
    profile : AutopilotProfile
        PX4 or ArduPilot personality.
    soh : float
        Hidden state of health.
    mav : Any
        pymavlink ``MAVLink`` encoder for this vehicle (sequence numbers, signing).
    sim_time_s, wall_time_s : callable
        The fleet's clocks.
    uid : int
        Unique AUTOPILOT_VERSION uid.
    on_rate_change : callable
        ``(vehicle, msg_id, period_s or None)`` called when a stream rate changes.
    """

    def __init__(
        self,
        *,
        index: int,
        sysid: int,
        config: EmulatorConfig,
        profile: AutopilotProfile,
        soh: float,
        mav: Any,
        sim_time_s: Callable[[], float],
        wall_time_s: Callable[[], float],
        unix_start_s: float,
        uid: int,
        on_rate_change: Callable[[EmulatedVehicle, int, float | None], None],
    ) -> None:
        self.index = index
        self.sysid = sysid
        self.config = config
        self.profile = profile
        self.mav = mav
        self._sim = sim_time_s
        self._wall = wall_time_s
        self._unix_start_s = unix_start_s
        self.uid = uid
        self._on_rate_change = on_rate_change
        self.frame = LocalFrame(config.home_lat_deg, config.home_lon_deg)
        self.battery = Battery(soh, config.initial_soc_percent, config.energy)
        self.payload_kg = 0.0
        self.consumed_mah = 0.0
        self.current_a = 0.0
        # kinematic state, local frame (m), up positive
        self.n = self.e = self.u = 0.0
        self.vn = self.ve = self.vu = 0.0
        self.heading_deg = 0.0
        self.target: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.takeoff_alt_m = 0.0
        self.rtl_stage = 0  # 0 climb, 1 return, 2 descend
        self.armed = False
        self.armed_wall_s = 0.0
        self.mode = profile.boot_mode
        self.landed_state = LandedState.ON_GROUND
        self.lost = False
        self.falling = False
        self.crashed_wall_s: float | None = None
        self.silent = False
        self.last_setpoint: tuple[float, float, float] | None = None
        self.last_setpoint_wall_s = -math.inf
        self.events: list[str] = []  # STATUSTEXTs waiting to be sent
        self._t = 0.0
        self._charge_pending_s = 0.0
        self._draw_key: tuple[float, float] | None = None
        self._draw_value = (0.0, 1.0)
        self.params: dict[str, float] = dict(profile.params)
        self.params.update({"SIM_PAYLOAD_KG": 0.0, "SIM_BATT_SOH": float(soh)})
        self._set_setting("speed_m_s", config.energy.speed_m_s)
        self._set_setting("climb_m_s", config.climb_rate_m_s)
        self._set_setting("descent_m_s", config.descent_rate_m_s)
        if config.gcs_failsafe_timeout_s is not None:
            self._set_setting("gcs_timeout_s", config.gcs_failsafe_timeout_s)
        self.param_order: list[str] = sorted(self.params)
        r = config.rates
        self.default_rates_hz: dict[int, float] = {
            MSG_HEARTBEAT: r.heartbeat_hz,
            MSG_GLOBAL_POSITION_INT: r.global_position_int_hz,
            MSG_SYS_STATUS: r.sys_status_hz,
            MSG_BATTERY_STATUS: r.battery_status_hz,
            MSG_EXTENDED_SYS_STATE: r.extended_sys_state_hz,
            MSG_SYSTEM_TIME: r.system_time_hz,
            MSG_HOME_POSITION: r.home_position_hz,
        }

    # ------------------------------------------------------------------ settings / params

    def setting(self, key: str, default: float = math.nan) -> float:
        """A behaviour setting (SI units) read from the personality's parameter."""
        entry = self.profile.param_names.get(key)
        if entry is None:
            return default
        name, scale = entry
        return self.params[name] * scale

    def _set_setting(self, key: str, value: float) -> None:
        entry = self.profile.param_names.get(key)
        if entry is not None:
            name, scale = entry
            self.params[name] = value / scale

    @property
    def speed_m_s(self) -> float:
        """Cruise speed (m/s)."""
        return self.setting("speed_m_s", self.config.energy.speed_m_s)

    @property
    def gcs_timeout_s(self) -> float | None:
        """GCS-heartbeat failsafe timeout in wall seconds, None if disabled."""
        if self.config.gcs_failsafe_timeout_s is None:
            return None
        if self.params.get("FS_GCS_ENABLE", 1.0) == 0.0:
            return None
        return self.setting("gcs_timeout_s", self.config.gcs_failsafe_timeout_s)

    def set_param(self, name: str, value: float) -> bool:
        """Set a parameter; False if unknown or the value is invalid."""
        if name not in self.params or not math.isfinite(value):
            return False
        if name == "SIM_PAYLOAD_KG":
            if value < 0:
                return False
            self.advance_to(self._sim())
            self.payload_kg = float(value)
        elif name == "SIM_BATT_SOH":
            if not 0.0 < value <= 1.0:
                return False
            self.advance_to(self._sim())
            self.battery.soh = float(value)
        self.params[name] = float(value)
        return True

    # ------------------------------------------------------------------ state queries

    @property
    def airborne(self) -> bool:
        """True unless on the ground."""
        return self.landed_state != LandedState.ON_GROUND

    @property
    def behaviour(self) -> Behaviour:
        """What the current mode makes the vehicle do."""
        return self.profile.behaviour(self.mode)

    @property
    def alt_amsl_m(self) -> float:
        """Altitude above mean sea level (m)."""
        return self.config.home_alt_m + self.u

    def latlon(self) -> tuple[float, float]:
        """Current latitude and longitude (degrees)."""
        return self.frame.to_global(self.n, self.e)

    def state(self) -> VehicleState:
        """Snapshot of the ground truth, advanced to the current sim time."""
        self.advance_to(self._sim())
        lat, lon = self.latlon()
        return VehicleState(
            index=self.index,
            sysid=self.sysid,
            lat_deg=lat,
            lon_deg=lon,
            alt_amsl_m=self.alt_amsl_m,
            relative_alt_m=self.u,
            north_m=self.n,
            east_m=self.e,
            armed=self.armed,
            mode=self.mode,
            landed_state=self.landed_state,
            soc_percent=self.soc_percent,
            soh=self.battery.soh,
            payload_kg=self.payload_kg,
            consumed_wh=self.battery.consumed_wh,
            lost=self.lost,
            sim_time_s=self._t,
        )

    # ------------------------------------------------------------------ physics

    def advance_to(self, t_s: float) -> None:
        """Integrate the state exactly up to sim time ``t_s`` (no-op if already there)."""
        dt = t_s - self._t
        if dt <= 0.0:
            return
        self._t = t_s
        while dt > _EPS_S:
            if not self.airborne:
                self.vn = self.ve = self.vu = 0.0
                self.current_a = 0.0
                if not self.armed and not self.lost and math.hypot(self.n, self.e) <= HOME_RADIUS_M:
                    # The charging curve composes exactly (exp(-a) exp(-b) = exp(-(a+b))),
                    # so charging time is pooled and applied when the SoC is read.
                    self._charge_pending_s += dt
                return
            self._apply_charge()
            dt -= self._step(dt)

    def _apply_charge(self) -> None:
        if self._charge_pending_s > 0.0:
            if self.battery.soc_percent < 100.0:
                self.battery.charge(self._charge_pending_s)
            self._charge_pending_s = 0.0

    @property
    def soc_percent(self) -> float:
        """True state of charge (%), charging applied up to the last advance."""
        self._apply_charge()
        return self.battery.soc_percent

    def _draw(self) -> tuple[float, float]:
        """(power W, discharge %/s) for the current payload and SoH, from ``energy/``."""
        key = (self.payload_kg, self.battery.soh)
        if self._draw_key != key:
            self._draw_key = key
            self._draw_value = (
                float(power_w(self.payload_kg, self.config.energy)),
                float(discharge_rate_pct_s(self.payload_kg, self.battery.soh, self.config.energy)),
            )
        return self._draw_value

    def _vertical_rate(self, du: float) -> float:
        if self.falling:
            return FALL_SPEED_M_S
        if du > 0:
            return self.setting("climb_m_s", self.config.climb_rate_m_s)
        return self.setting("descent_m_s", self.config.descent_rate_m_s)

    def _step(self, dt: float) -> float:
        """Advance one piecewise-linear segment of at most ``dt``; return its duration."""
        tn, te, tu = self.target
        dn, de, du = tn - self.n, te - self.e, tu - self.u
        dh = math.hypot(dn, de)
        speed = self.speed_m_s
        th = dh / speed if dh > _EPS_M else 0.0
        vrate = self._vertical_rate(du)
        tv = abs(du) / vrate if abs(du) > _EPS_M else 0.0
        times = [t for t in (th, tv) if t > 0.0]
        if not times:  # at the target: take the zero-time transition, if any, first
            before = (self.target, self.landed_state, self.mode, self.rtl_stage)
            self._on_arrival(vertical_done=True, all_done=True)
            if (self.target, self.landed_state, self.mode, self.rtl_stage) != before:
                return 0.0
        seg = min(times) if times else math.inf
        step = min(dt, seg)
        dying = False
        if not self.falling:
            p_w, rate = self._draw()
            ttz = max(self.battery.soc_percent, 0.0) / rate
            if ttz <= step:
                step, dying = max(ttz, 0.0), True
        # motion
        if th > 0.0:
            self.vn, self.ve = dn / dh * speed, de / dh * speed
            self.heading_deg = math.degrees(math.atan2(de, dn)) % 360.0
            if step >= th:
                self.n, self.e = tn, te
            else:
                self.n += self.vn * step
                self.e += self.ve * step
        else:
            self.vn = self.ve = 0.0
        if tv > 0.0:
            self.vu = math.copysign(vrate, du)
            self.u = tu if step >= tv else self.u + self.vu * step
        else:
            self.vu = 0.0
        # energy
        if not self.falling and step > 0.0:
            v = pack_voltage_v(self.battery.soc_percent, p_w)
            self.current_a = p_w / v
            self.battery.discharge(step, self.payload_kg)
            self.consumed_mah += self.current_a * step / 3.6
        if dying:
            self._lose("Battery empty")
            return step
        if times and step == seg:
            self._on_arrival(vertical_done=tv > 0.0 and step >= tv, all_done=step >= max(th, tv))
        return step

    def _on_arrival(self, *, vertical_done: bool, all_done: bool) -> None:
        if self.falling:
            if self.u <= _EPS_M:
                self._touchdown(crash=True)
            return
        if self.landed_state == LandedState.TAKEOFF and (vertical_done or all_done):
            self.landed_state = LandedState.IN_AIR
            if self.mode == self.profile.takeoff_mode and self.profile.takeoff_mode != (
                self.profile.guided_mode
            ):
                self.mode = self.profile.hold_mode
        if not all_done:
            return
        behaviour = self.behaviour
        if behaviour is Behaviour.RTL:
            if self.rtl_stage == 0:
                self.rtl_stage = 1
                self.target = (0.0, 0.0, self.u)
            elif self.rtl_stage == 1:
                self.rtl_stage = 2
                self.landed_state = LandedState.LANDING
                self.target = (0.0, 0.0, 0.0)
            else:
                self._touchdown()
        elif behaviour is Behaviour.LAND and self.u <= _EPS_M:
            self._touchdown()

    def _touchdown(self, *, crash: bool = False) -> None:
        self.u = 0.0
        self.vn = self.ve = self.vu = 0.0
        self.current_a = 0.0
        self.landed_state = LandedState.ON_GROUND
        self.armed = False
        if crash:
            self.falling = False
            self.crashed_wall_s = self._wall()
            self.events.append("Vehicle crashed")
        else:
            self.events.append("Landed, disarming")

    def _lose(self, why: str) -> None:
        self.lost = True
        self.falling = True
        self.current_a = 0.0
        self.target = (self.n, self.e, 0.0)
        self.events.append(f"EMERGENCY: {why}, vehicle lost")
        if self.u <= _EPS_M:
            self._touchdown(crash=True)

    # ------------------------------------------------------------------ timers (wall clock)

    def check_timers(self, wall_s: float, gcs_last_heartbeat_wall_s: float | None) -> None:
        """Auto-disarm on the ground, GCS failsafe in the air, silence after a crash."""
        if self.lost:
            if self.crashed_wall_s is not None and wall_s - self.crashed_wall_s > 2.0:
                self.silent = True
            return
        if self.armed and not self.airborne:
            if wall_s - self.armed_wall_s > self.config.auto_disarm_s:
                self.armed = False
                self.events.append("Auto disarm: no takeoff")
            return
        timeout = self.gcs_timeout_s
        if (
            timeout is not None
            and self.airborne
            and gcs_last_heartbeat_wall_s is not None
            and wall_s - gcs_last_heartbeat_wall_s > timeout
            and self.behaviour not in (Behaviour.RTL, Behaviour.LAND)
        ):
            self.events.append("GCS failsafe: returning to launch")
            self._enter_mode(self.profile.rtl_mode)

    # ------------------------------------------------------------------ modes

    def _hold_here(self) -> None:
        self.target = (self.n, self.e, self.u)
        if self.landed_state == LandedState.TAKEOFF:
            self.landed_state = LandedState.IN_AIR

    def _enter_mode(self, name: str) -> int:
        """Switch to mode ``name`` with its entry action; return a MAV_RESULT."""
        if name == self.mode:
            return MAV_RESULT_ACCEPTED  # idempotent: retries and repeats change nothing
        behaviour = self.profile.behaviour(name)
        stale = self.last_setpoint is None or self._wall() - self.last_setpoint_wall_s > 1.0
        if name == self.profile.offboard_mode and stale:
            self.events.append("Offboard denied: no setpoint stream")
            return MAV_RESULT_DENIED
        self.mode = name
        if not self.airborne:
            if behaviour is Behaviour.TAKEOFF and self.armed:
                self._start_takeoff(self.setting("takeoff_alt_m", 2.5))
            return MAV_RESULT_ACCEPTED
        if name == self.profile.offboard_mode and self.last_setpoint is not None:
            self._set_target(*self.last_setpoint)
        elif behaviour in (Behaviour.HOLD, Behaviour.GUIDED):
            self._hold_here()
        elif behaviour is Behaviour.RTL:
            self.rtl_stage = 0
            self.target = (self.n, self.e, max(self.u, self.setting("rtl_alt_m", 15.0)))
            if self.landed_state == LandedState.TAKEOFF:
                self.landed_state = LandedState.IN_AIR
        elif behaviour is Behaviour.LAND:
            self.landed_state = LandedState.LANDING
            self.target = (self.n, self.e, 0.0)
        return MAV_RESULT_ACCEPTED

    def _start_takeoff(self, alt_rel_m: float) -> None:
        self.takeoff_alt_m = alt_rel_m
        self.landed_state = LandedState.TAKEOFF
        self.target = (self.n, self.e, alt_rel_m)

    def _set_target(self, n: float, e: float, u: float) -> None:
        self.target = (n, e, max(u, 1.0))

    # ------------------------------------------------------------------ commands

    def handle_command(
        self, command: int, p: tuple[float, ...], frame: int | None, xy: tuple[int, int] | None
    ) -> tuple[int, list[int]]:
        """Execute one COMMAND_LONG/COMMAND_INT; return (MAV_RESULT, messages to send now).

        ``p`` is params 1-7 (for COMMAND_INT, params 5/6 are replaced by ``xy``, the
        degE7 integers, and param 7 is ``z``).
        """
        self.advance_to(self._sim())
        handler = _COMMANDS.get(command)
        if handler is None:
            return MAV_RESULT_UNSUPPORTED, []
        return handler(self, p, frame, xy)

    def _cmd_arm(self, p, frame, xy):  # type: ignore[no-untyped-def]
        if p[0] >= 0.5:
            if self.armed:
                return MAV_RESULT_ACCEPTED, []
            if self.mode in self.profile.no_arm_modes:
                self.events.append(f"Arm: mode {self.mode} not armable")
                return MAV_RESULT_DENIED, []
            if self.soc_percent <= 0.0:
                self.events.append("Arm: battery empty")
                return MAV_RESULT_DENIED, []
            self.armed = True
            self.armed_wall_s = self._wall()
            return MAV_RESULT_ACCEPTED, []
        if not self.armed:
            return MAV_RESULT_ACCEPTED, []
        if self.airborne:
            if p[1] != FORCE_DISARM_MAGIC:
                self.events.append("Disarm denied: in air")
                return MAV_RESULT_DENIED, []
            self.armed = False
            self._lose("Force disarm in air")
            return MAV_RESULT_ACCEPTED, []
        self.armed = False
        return MAV_RESULT_ACCEPTED, []

    def _cmd_takeoff(self, p, frame, xy):  # type: ignore[no-untyped-def]
        if self.airborne:
            return MAV_RESULT_ACCEPTED, []  # already taking off or flying: a retry
        if not self.armed:
            self.events.append("Takeoff denied: not armed")
            return MAV_RESULT_DENIED, []
        if self.profile.takeoff_needs_guided and self.mode != self.profile.guided_mode:
            self.events.append("Takeoff denied: not in GUIDED")
            return MAV_RESULT_DENIED, []
        z = p[6]
        if self.profile.takeoff_alt_is_amsl:
            alt = (
                self.setting("takeoff_alt_m", 2.5) if math.isnan(z) else z - self.config.home_alt_m
            )
        else:
            alt = 2.5 if math.isnan(z) else z
        if not math.isfinite(alt) or alt < 0.5:
            self.events.append(f"Takeoff denied: altitude {z!r}")
            return MAV_RESULT_DENIED, []
        if self.profile.takeoff_mode != self.profile.guided_mode:
            self.mode = self.profile.takeoff_mode
        self._start_takeoff(alt)
        return MAV_RESULT_ACCEPTED, []

    def _global_target(
        self, lat_deg: float, lon_deg: float, alt: float, relative: bool
    ) -> tuple[float, float, float]:
        n, e = (self.n, self.e) if math.isnan(lat_deg) else self.frame.to_local(lat_deg, lon_deg)
        if math.isnan(alt):
            return n, e, self.target[2]
        return n, e, alt if relative else alt - self.config.home_alt_m

    def _cmd_reposition(self, p, frame, xy):  # type: ignore[no-untyped-def]
        if not self.airborne or self.falling:
            self.events.append("Reposition denied: not flying")
            return MAV_RESULT_DENIED, []
        if xy is not None:
            x, y = xy
            lat = math.nan if x == 0x7FFFFFFF else x * 1e-7
            lon = math.nan if y == 0x7FFFFFFF else y * 1e-7
            relative = frame in (3, 6, 10, 11)
        else:
            lat, lon, relative = p[4], p[5], False
        change_mode = int(p[1]) & 1 if math.isfinite(p[1]) else 0
        if self.profile.takeoff_needs_guided:  # ArduPilot: GUIDED, or switch to it
            if self.mode != self.profile.guided_mode:
                if not change_mode:
                    self.events.append("Reposition denied: not in GUIDED")
                    return MAV_RESULT_DENIED, []
                self.mode = self.profile.guided_mode
        else:  # PX4 goes to Hold at the new point
            self.mode = self.profile.hold_mode
        self._set_target(*self._global_target(lat, lon, p[6], relative))
        return MAV_RESULT_ACCEPTED, []

    def _cmd_set_mode(self, p, frame, xy):  # type: ignore[no-untyped-def]
        name = self.profile.decode_set_mode(p[0], p[1], p[2])
        if name is None:
            self.events.append(f"Mode change denied: {p[:3]!r}")
            return MAV_RESULT_DENIED, []
        return self._enter_mode(name), []

    def set_mode_custom(self, base_mode: int, custom_mode: int) -> int:
        """Handle the SET_MODE message."""
        self.advance_to(self._sim())
        name = self.profile.mode_name(custom_mode)
        if name is None or not base_mode & 1:
            return MAV_RESULT_DENIED
        return self._enter_mode(name)

    def _cmd_rtl(self, p, frame, xy):  # type: ignore[no-untyped-def]
        return self._enter_mode(self.profile.rtl_mode), []

    def _cmd_land(self, p, frame, xy):  # type: ignore[no-untyped-def]
        if not self.airborne:
            return MAV_RESULT_ACCEPTED, []
        return self._enter_mode(self.profile.land_mode), []

    def _cmd_gripper(self, p, frame, xy):  # type: ignore[no-untyped-def]
        if int(p[1]) == 0:  # GRIPPER_ACTION_RELEASE
            self.set_param("SIM_PAYLOAD_KG", 0.0)
        return MAV_RESULT_ACCEPTED, []

    def _cmd_change_speed(self, p, frame, xy):  # type: ignore[no-untyped-def]
        if math.isfinite(p[1]) and p[1] > 0:
            self._set_setting("speed_m_s", p[1])
        return MAV_RESULT_ACCEPTED, []

    def _cmd_request_message(self, p, frame, xy):  # type: ignore[no-untyped-def]
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        if msg_id in STREAMABLE or msg_id == MSG_AUTOPILOT_VERSION:
            return MAV_RESULT_ACCEPTED, [msg_id]
        return MAV_RESULT_DENIED, []

    def _cmd_capabilities(self, p, frame, xy):  # type: ignore[no-untyped-def]
        return MAV_RESULT_ACCEPTED, [MSG_AUTOPILOT_VERSION]

    def _cmd_message_interval(self, p, frame, xy):  # type: ignore[no-untyped-def]
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        if msg_id not in STREAMABLE or not math.isfinite(p[1]):
            return MAV_RESULT_DENIED, []
        interval_us = p[1]
        if interval_us == 0:
            rate = self.default_rates_hz[msg_id]
            period = 1.0 / rate if rate > 0 else None
        elif interval_us < 0:
            period = None
        else:
            period = max(interval_us * 1e-6, 1.0 / self.config.rates.max_rate_hz)
        if msg_id == MSG_HEARTBEAT and (period is None or period > 1.0):
            return MAV_RESULT_DENIED, []  # heartbeat stays >= 1 Hz wall clock
        self._on_rate_change(self, msg_id, period)
        return MAV_RESULT_ACCEPTED, []

    def handle_setpoint(
        self, frame: int, type_mask: int, lat_int: int, lon_int: int, alt: float
    ) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT: fly there in GUIDED (ArduPilot) / OFFBOARD (PX4)."""
        if type_mask & 0x7 == 0x7 or frame not in (0, 3, 5, 6, 10, 11):
            return  # velocity/acceleration-only setpoints are not emulated
        self.advance_to(self._sim())
        n, e = self.frame.to_local(lat_int * 1e-7, lon_int * 1e-7)
        u = alt if frame in (3, 6, 10, 11) else alt - self.config.home_alt_m
        self.last_setpoint = (n, e, u)
        self.last_setpoint_wall_s = self._wall()
        active = self.profile.offboard_mode or self.profile.guided_mode
        if self.airborne and not self.falling and self.mode == active:
            self._set_target(n, e, u)
            if self.landed_state == LandedState.TAKEOFF and not self.profile.offboard_mode:
                pass  # ArduPilot keeps climbing towards the setpoint altitude

    # ------------------------------------------------------------------ telemetry

    def time_boot_ms(self) -> int:
        """Sim milliseconds since start (wraps like the uint32 field)."""
        return int(self._t * 1000.0) & 0xFFFFFFFF

    def system_status(self) -> int:
        """MAV_STATE for the HEARTBEAT."""
        if self.lost:
            return MAV_STATE_EMERGENCY
        return MAV_STATE_ACTIVE if self.airborne else MAV_STATE_STANDBY

    def remaining_percent(self) -> int:
        """battery_remaining as autopilots report it: whole percent, rounded up (like PX4),
        so ``remaining <= k`` holds exactly when ``SoC <= k`` for a whole ``k``."""
        return max(0, min(100, math.ceil(self.soc_percent - 1e-9)))

    def build(self, msg_id: int) -> Any:
        """Encode message ``msg_id`` from the current state (pymavlink message object)."""
        m = self.mav
        if msg_id == MSG_HEARTBEAT:
            base = 1 | (128 if self.armed else 0)
            return m.heartbeat_encode(
                2,
                self.profile.mav_autopilot,
                base,
                self.profile.custom_mode(self.mode),
                self.system_status(),
                3,
            )
        if msg_id == MSG_GLOBAL_POSITION_INT:
            lat, lon = self.latlon()
            return m.global_position_int_encode(
                self.time_boot_ms(),
                round(lat * 1e7),
                round(lon * 1e7),
                round(self.alt_amsl_m * 1000.0),
                round(self.u * 1000.0),
                round(self.vn * 100.0),
                round(self.ve * 100.0),
                round(-self.vu * 100.0),
                round(self.heading_deg * 100.0) % 36000,
            )
        if msg_id == MSG_BATTERY_STATUS:
            return self._battery_status()
        if msg_id == MSG_SYS_STATUS:
            p = self._power_w()
            v = pack_voltage_v(self.soc_percent, p)
            return m.sys_status_encode(
                _SENSORS,
                _SENSORS,
                _SENSORS,
                0,
                round(v * 1000.0),
                round(self.current_a * 100.0),
                self.remaining_percent(),
                0,
                0,
                0,
                0,
                0,
                0,
            )
        if msg_id == MSG_EXTENDED_SYS_STATE:
            return m.extended_sys_state_encode(0, self.landed_state)
        if msg_id == MSG_SYSTEM_TIME:
            return m.system_time_encode(
                int((self._unix_start_s + self._t) * 1e6), self.time_boot_ms()
            )
        if msg_id == MSG_HOME_POSITION:
            c = self.config
            return m.home_position_encode(
                round(c.home_lat_deg * 1e7),
                round(c.home_lon_deg * 1e7),
                round(c.home_alt_m * 1000.0),
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                int(self._t * 1e6),
            )
        if msg_id == MSG_AUTOPILOT_VERSION:
            sw = 0x010F00FF if self.profile.name == "px4" else 0x040600FF
            return m.autopilot_version_encode(
                _CAPABILITIES,
                sw,
                0,
                0,
                0,
                [0] * 8,
                [0] * 8,
                [0] * 8,
                0,
                0,
                self.uid,
            )
        raise ValueError(f"message id {msg_id!r} is not emulated")

    def _power_w(self) -> float:
        return self._draw()[0] if self.current_a else 0.0

    def _battery_status(self) -> Any:
        soc = self.soc_percent
        p = self._power_w()
        v = pack_voltage_v(soc, p)
        mv = min(round(v * 1000.0), 65534)
        if self.current_a > 0:
            time_remaining = int(min(max(soc, 0.0) / self._draw()[1], 2**31 - 1))
        else:
            time_remaining = 0
        remaining = self.remaining_percent()
        if self.lost or soc <= 0:
            charge_state = 4  # EMERGENCY
        elif soc < 10:
            charge_state = 3  # CRITICAL
        elif soc < 20:
            charge_state = 2  # LOW
        elif self.current_a == 0 and not self.armed and soc < 100:
            charge_state = 7  # CHARGING (on the FC's charger)
        else:
            charge_state = 1  # OK
        return self.mav.battery_status_encode(
            0,
            1,
            1,
            32767,
            [mv] + [65535] * 9,
            round(self.current_a * 100.0),
            round(self.consumed_mah),
            round(self.battery.consumed_wh * 36.0),
            remaining,
            time_remaining,
            charge_state,
        )

    def soc_message(self) -> Any:
        """NAMED_VALUE_FLOAT ``BATT_SOC``: the SoC with float resolution (percent)."""
        return self.mav.named_value_float_encode(
            self.time_boot_ms(), b"BATT_SOC", float(self.soc_percent)
        )


_COMMANDS = {
    400: EmulatedVehicle._cmd_arm,
    22: EmulatedVehicle._cmd_takeoff,
    192: EmulatedVehicle._cmd_reposition,
    176: EmulatedVehicle._cmd_set_mode,
    20: EmulatedVehicle._cmd_rtl,
    21: EmulatedVehicle._cmd_land,
    211: EmulatedVehicle._cmd_gripper,
    178: EmulatedVehicle._cmd_change_speed,
    512: EmulatedVehicle._cmd_request_message,
    520: EmulatedVehicle._cmd_capabilities,
    511: EmulatedVehicle._cmd_message_interval,
}
