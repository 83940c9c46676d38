"""One emulated multicopter: state, exact piecewise physics, MAVLink command handling.

Motion model (:mod:`energy.flight`). The vehicle flies in a local north/east/up frame
around the FC (:mod:`energy.geo`). Horizontal motion is a straight line at the cruise speed
(``energy.EnergyParams.speed_m_s``, Table 1, or the personality's speed parameter); vertical
motion at the climb or descent rate; both run at the same time, so the path is piecewise
linear and every
event (take-off altitude reached, target reached, touchdown, a battery threshold, an empty
battery) has an exact time. Timers (motor spool-up, auto-disarm, disarm after touchdown,
RTL loiter, PX4's failsafe hold, injected faults) run in sim time and fire at their exact
time too. :meth:`EmulatedVehicle.advance_to` integrates event by event, so the result does
not depend on how often it is called.

Energy model. Whenever the vehicle is airborne (and not falling) it draws the hover power
``energy.power_w(payload_kg)`` whatever its motion (the paper's model has no speed term).
On the ground, disarmed, at the FC, it charges with the closed-form charging curve. If the
SoC reaches 0 in the air the vehicle is lost: it reports MAV_STATE_EMERGENCY, falls, and
stops answering.

The personality (``_profiles``) decides everything its real autopilot was seen to decide:
refusal codes, what a position target on the ground does, spool-up, boot time, RTL
altitudes, failsafes. Landed states are the dialect's ``MAV_LANDED_STATE_*`` integers.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from energy import Battery, FlightRates, LocalFrame, draw, leg_times_s, move
from mav_sim._mission import NAV_COMMANDS, MissionItem, MissionUpload
from mav_sim._pack import CELLS, pack_voltage_v
from mav_sim._profiles import AutopilotProfile, Behaviour

if TYPE_CHECKING:
    from mav_sim._config import EmulatorConfig

__all__ = ["INJECTIONS", "STREAMABLE", "EmulatedVehicle", "VehicleState"]

M = mavlink2
ON_GROUND = M.MAV_LANDED_STATE_ON_GROUND
IN_AIR = M.MAV_LANDED_STATE_IN_AIR
TAKEOFF = M.MAV_LANDED_STATE_TAKEOFF
LANDING = M.MAV_LANDED_STATE_LANDING

ACCEPTED = M.MAV_RESULT_ACCEPTED
DENIED = M.MAV_RESULT_DENIED
UNSUPPORTED = M.MAV_RESULT_UNSUPPORTED
IN_PROGRESS = M.MAV_RESULT_IN_PROGRESS

#: Messages every personality can stream (SET_MESSAGE_INTERVAL) or send once (REQUEST_MESSAGE).
STREAMABLE: frozenset[int] = frozenset(
    {
        M.MAVLINK_MSG_ID_HEARTBEAT,
        M.MAVLINK_MSG_ID_SYS_STATUS,
        M.MAVLINK_MSG_ID_SYSTEM_TIME,
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        M.MAVLINK_MSG_ID_BATTERY_STATUS,
        M.MAVLINK_MSG_ID_HOME_POSITION,
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
        M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
        M.MAVLINK_MSG_ID_MISSION_CURRENT,
    }
)

#: What :meth:`EmulatedVehicle.inject` (and ``EmulatedFleet.inject``) can do.
INJECTIONS: tuple[str, ...] = (
    "mode",
    "battery_failsafe",
    "gcs_loss",
    "disarm",
    "ack",
    "soc",
    "silence",
)

FALL_SPEED_M_S = 15.0  # a lost vehicle drops at roughly terminal speed
HOME_RADIUS_M = 5.0  # "at the FC" for charging
FORCE_DISARM_MAGIC = 21196.0
INT32_MAX = 0x7FFFFFFF
_NOMINAL_CELL_V = 3.7
_EPS_M = 1e-6
_EPS_S = 1e-9
_RELATIVE_FRAMES = frozenset(
    {
        M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        M.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)
_SETPOINT_FRAMES = _RELATIVE_FRAMES | {M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT}

_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
    | M.MAV_SYS_STATUS_PREARM_CHECK
)
_CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)
_EKF_GOOD = (
    M.EKF_ATTITUDE
    | M.EKF_VELOCITY_HORIZ
    | M.EKF_VELOCITY_VERT
    | M.EKF_POS_HORIZ_REL
    | M.EKF_POS_HORIZ_ABS
    | M.EKF_POS_VERT_ABS
    | M.EKF_PRED_POS_HORIZ_REL
    | M.EKF_PRED_POS_HORIZ_ABS
)
# ArduPilot FS_GCS_ENABLE / BATT_FS_*_ACT and PX4 NAV_DLL_ACT / COM_LOW_BAT_ACT actions
_AP_GCS_ACTIONS = {1: "RTL", 2: "RTL", 3: "RTL", 4: "LAND", 5: "LAND", 6: "RTL", 7: "LAND"}
_AP_BATT_ACTIONS = {1: "LAND", 2: "RTL", 3: "RTL", 4: "LAND", 5: "TERMINATE", 6: "RTL", 7: "LAND"}
_PX4_DLL_ACTIONS = {1: "HOLD", 2: "RTL", 3: "LAND", 5: "TERMINATE", 6: "TERMINATE"}


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleState:
    """A snapshot of one vehicle's ground truth (for tests and the simulation, not agents).

    ``landed_state`` is a MAV_LANDED_STATE value (``mavlink2.MAV_LANDED_STATE_ON_GROUND``...).
    """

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
    unix_start_s : float
        Unix time at sim time 0 (SYSTEM_TIME).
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
        self.home_ne: tuple[float, float] = (0.0, 0.0)  # set again at every arming
        self.takeoff_alt_m = 0.0
        self.rtl_stage = 0  # 0 climb, 1 return, 2 loiter, 3 descend
        self.armed = False
        self._t = sim_time_s()
        #: every mode change with its sim time (ground truth for tests)
        self.mode_log: deque[tuple[float, str]] = deque(maxlen=10_000)
        self._mode = profile.boot_mode
        self.landed_state = ON_GROUND
        self.lost = False
        self.falling = False
        self.crashed_wall_s: float | None = None
        self.events: list[str] = []  # STATUSTEXTs waiting to be sent
        #: every STATUSTEXT with the sim time it was said at (ground truth for tests)
        self.history: deque[tuple[float, str]] = deque(maxlen=10_000)
        self.last_setpoint: tuple[float, float, float] | None = None
        self.last_setpoint_wall_s = -math.inf
        self._t0 = self._t  # sim time of power-on
        self._charge_pending_s = 0.0
        # sim-time timers (None: not pending)
        self._armed_t = 0.0
        self._spool_end_t: float | None = None
        self._spool_target: tuple[float, float, float] | None = None
        self._touchdown_t: float | None = None
        self._loiter_end_t: float | None = None
        self._failsafe_t: float | None = None
        self._failsafe_mode: str | None = None
        self._takeoff_armed_mode = False  # PX4: NAV_TAKEOFF while disarmed, fly at arming
        self._injections: list[tuple[float, int, str, tuple[Any, ...], dict[str, Any]]] = []
        self._inj_seq = itertools.count()
        self._fired: set[str] = set()  # battery failsafe levels fired (latched)
        self._held = False  # PX4: the failsafe hold was done in this flight
        self._silent_until = -math.inf
        self.gcs_last_t: float | None = None  # sim time of the last accepted GCS heartbeat
        self.gcs_failsafe = False
        #: injected ACK overrides: [command or None, result, count left]
        self.ack_overrides: list[list[Any]] = []
        #: the uploaded mission, the item flown (MISSION_CURRENT) and, for a NAV_LAND, its
        #: stage (0 fly there, 1 descend)
        self.mission: list[MissionItem] = []
        self.mission_current = 0
        self._land_stage = 0
        #: mission messages to send now: (msg id, seq) for MISSION_CURRENT/ITEM_REACHED
        self.mission_out: list[tuple[int, int]] = []
        self.upload: MissionUpload | None = None  # an upload in progress
        self.params: dict[str, float] = dict(profile.params)
        self.params.update({"SIM_PAYLOAD_KG": 0.0, "SIM_BATT_SOH": float(soh)})
        if "BATT_CAPACITY" in self.params:
            self.params["BATT_CAPACITY"] = float(round(self.capacity_mah))
        if "COM_DL_LOSS_T" in self.params:  # PX4's SITL rcS scales it by the speed factor
            self.params["COM_DL_LOSS_T"] = 10.0 * config.speedup
        self._set_setting("speed_m_s", config.energy.speed_m_s)
        self._set_setting("climb_m_s", config.climb_rate_m_s)
        self._set_setting("descent_m_s", config.descent_rate_m_s)
        if config.auto_disarm_s is not None:
            self._set_setting("auto_disarm_s", config.auto_disarm_s)
        if config.gcs_failsafe_timeout_s is not None:
            self._set_setting("gcs_timeout_s", config.gcs_failsafe_timeout_s)
            self._set_setting("gcs_action", 1.0 if profile.name == "ardupilot" else 2.0)
        for name, value in config.params:
            if name not in self.params:
                raise ValueError(
                    f"params: {name!r} is not a parameter of the {profile.name} personality"
                )
            self.params[name] = float(value)
        self.boot_s = profile.boot_s if config.boot_s is None else config.boot_s
        self.param_order: list[str] = sorted(self.params)
        r = config.telemetry_rates
        self.default_rates_hz: dict[int, float] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: r.heartbeat_hz,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: r.global_position_int_hz,
            M.MAVLINK_MSG_ID_SYS_STATUS: r.sys_status_hz,
            M.MAVLINK_MSG_ID_BATTERY_STATUS: r.battery_status_hz,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: r.extended_sys_state_hz,
            M.MAVLINK_MSG_ID_SYSTEM_TIME: r.system_time_hz,
            M.MAVLINK_MSG_ID_HOME_POSITION: r.home_position_hz,
        }
        self.streamable = STREAMABLE | profile.extra_streams

    @property
    def mode(self) -> str:
        """Current flight mode (the personality's name for it)."""
        return self._mode

    @mode.setter
    def mode(self, name: str) -> None:
        if name != self._mode:
            self._mode = name
            self.mode_log.append((self._t, name))

    def _say(self, text: str) -> None:
        self.events.append(text)
        self.history.append((self._t, text))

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
    def rates(self) -> FlightRates:
        """Cruise speed and vertical rates from the personality's parameters."""
        return FlightRates(
            speed_m_s=self.setting("speed_m_s", self.config.energy.speed_m_s),
            climb_m_s=self.setting("climb_m_s", self.config.climb_rate_m_s),
            descent_m_s=self.setting("descent_m_s", self.config.descent_rate_m_s),
        )

    @property
    def speed_m_s(self) -> float:
        """Cruise speed (m/s)."""
        return self.rates.speed_m_s

    @property
    def capacity_mah(self) -> float:
        """True capacity in mAh of the emulated pack (12S LiPo at 3.7 V a cell)."""
        return 1000.0 * self.battery.capacity_wh / (CELLS * _NOMINAL_CELL_V)

    @property
    def gcs_timeout_s(self) -> float | None:
        """GCS-loss failsafe timeout in sim seconds, None if the failsafe is disabled."""
        if self.setting("gcs_action", 0.0) == 0.0:
            return None
        return self.setting("gcs_timeout_s", 5.0)

    def set_param(self, name: str, value: float) -> bool:
        """Set a parameter; False if unknown or the value is invalid."""
        if name not in self.params or not math.isfinite(value):
            return False
        self.advance_to(self._sim())
        if name == "SIM_PAYLOAD_KG":
            if value < 0:
                return False
            self.payload_kg = float(value)
        elif name == "SIM_BATT_SOH":
            if not 0.0 < value <= 1.0:
                return False
            self.battery.soh = float(value)
        self.params[name] = float(value)
        return True

    # ------------------------------------------------------------------ state queries

    @property
    def airborne(self) -> bool:
        """True unless on the ground."""
        return self.landed_state != ON_GROUND

    @property
    def behaviour(self) -> Behaviour:
        """What the current mode makes the vehicle do."""
        return self.profile.behaviour(self.mode)

    @property
    def alt_amsl_m(self) -> float:
        """Altitude above mean sea level (m)."""
        return self.config.home_alt_m + self.u

    @property
    def booted(self) -> bool:
        """True once the vehicle can arm (``boot_s`` after power-on)."""
        return self._t - self._t0 >= self.boot_s

    @property
    def silent(self) -> bool:
        """True while the vehicle sends nothing (lost and crashed, or an injected silence)."""
        if self.crashed_wall_s is not None and self._wall() - self.crashed_wall_s > 2.0:
            return True
        return self._sim() < self._silent_until

    @property
    def needs_advance(self) -> bool:
        """True if time alone changes the state (flying, armed, a timer or fault pending)."""
        return self.airborne or self.armed or bool(self._injections) or self.falling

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
        for _ in range(10_000):  # each pass ends at an event or at t_s
            if t_s - self._t <= _EPS_S:
                self._fire_due()
                return
            horizon = min(t_s, self._next_timer_s())
            if horizon > self._t:
                self._integrate_until(horizon)
            self._fire_due()
        raise RuntimeError(f"vehicle {self.index}: no progress at t={self._t}")  # pragma: no cover

    def _next_timer_s(self) -> float:
        times = [
            self._spool_end_t,
            self._touchdown_t and self._touchdown_t + self.setting("landed_disarm_s", 2.0),
            self._loiter_end_t,
            self._failsafe_t,
            self._auto_disarm_t(),
            self._gcs_loss_t(),
        ]
        if self._injections:
            times.append(self._injections[0][0])
        return min((t for t in times if t is not None), default=math.inf)

    def _auto_disarm_t(self) -> float | None:
        idle = self._spool_end_t is None and self._touchdown_t is None
        if self.armed and not self.airborne and idle:
            return self._armed_t + self.setting("auto_disarm_s", 10.0)
        return None

    def _fire_due(self) -> None:
        now = self._t + _EPS_S
        if self._spool_end_t is not None and self._spool_end_t <= now:
            self._spool_end_t = None
            self._lift_off()
        landed_disarm_s = self.setting("landed_disarm_s", 2.0)
        if self._touchdown_t is not None and self._touchdown_t + landed_disarm_s <= now:
            self._disarm()
            self._say(
                "Disarming motors" if self.profile.name == "ardupilot" else "Disarmed by landing"
            )
        auto = self._auto_disarm_t()
        if auto is not None and auto <= now:
            self._disarm()
            self._say(
                "Disarming motors"
                if self.profile.name == "ardupilot"
                else "Disarmed by auto preflight disarming"
            )
        if self._loiter_end_t is not None and self._loiter_end_t <= now:
            self._loiter_end_t = None
            if self.behaviour is Behaviour.RTL and self.rtl_stage == 2:
                self._rtl_descend()
        if self._failsafe_t is not None and self._failsafe_t <= now:
            mode, self._failsafe_t, self._failsafe_mode = self._failsafe_mode, None, None
            if mode is not None:
                self._apply_action(mode)
        gcs_loss = self._gcs_loss_t()
        if gcs_loss is not None and gcs_loss <= now:
            self._gcs_failsafe()
        while self._injections and self._injections[0][0] <= now:
            _, _, kind, args, kwargs = heapq.heappop(self._injections)
            self._do_inject(kind, *args, **kwargs)

    def _integrate_until(self, horizon: float) -> None:
        while horizon - self._t > _EPS_S:
            dt = horizon - self._t
            if not self.airborne:
                self.vn = self.ve = self.vu = 0.0
                self.current_a = 0.0
                if not self.armed and not self.lost and math.hypot(self.n, self.e) <= HOME_RADIUS_M:
                    # The charging curve composes exactly (exp(-a) exp(-b) = exp(-(a+b))),
                    # so charging time is pooled and applied when the SoC is read.
                    self._charge_pending_s += dt
                self._t = horizon
                return
            self._apply_charge()
            before = (self.landed_state, self.mode, self.armed, self.rtl_stage, self._timer_key())
            item = (self.mission_current, self._land_stage)
            self._t += self._step(dt)
            if (self.landed_state, self.mode, self.armed, self.rtl_stage, self._timer_key()) != (
                before
            ) or item != (self.mission_current, self._land_stage):
                return  # an event: let advance_to look at the timers again

    def _timer_key(self) -> tuple[Any, ...]:
        return (self._touchdown_t, self._loiter_end_t, self._failsafe_t, self._spool_end_t)

    def _apply_charge(self) -> None:
        if self._charge_pending_s > 0.0:
            if self.battery.soc_percent < 100.0:
                self.battery.charge(self._charge_pending_s)
            self._charge_pending_s = 0.0

    @property
    def soc_percent(self) -> float:
        """True state of charge (%), charging applied up to the last advance; never below
        0 (the model's SoC may end a hair below it where the battery ran out)."""
        self._apply_charge()
        return max(0.0, self.battery.soc_percent)

    def _draw(self) -> tuple[float, float]:
        """(power W, discharge %/s) for the current payload and SoH, from ``energy/``."""
        return draw(self.payload_kg, self.battery.soh, self.config.energy)

    def _step(self, dt: float) -> float:
        """Advance one piecewise-linear segment of at most ``dt``; return its duration."""
        rates = self.rates
        if self.falling:
            rates = FlightRates(speed_m_s=1.0, climb_m_s=1.0, descent_m_s=FALL_SPEED_M_S)
        pos = (self.n, self.e, self.u)
        th, tv = leg_times_s(pos, self.target, rates)
        times = [t for t in (th, tv) if t > 0.0]
        if not times:  # at the target: take the zero-time transition, if any, first
            before = (self.target, self.landed_state, self.mode, self.rtl_stage, self.armed)
            item = (self.mission_current, self._land_stage)
            self._on_arrival(vertical_done=True, all_done=True)
            if (self.target, self.landed_state, self.mode, self.rtl_stage, self.armed) != (
                before
            ) or item != (self.mission_current, self._land_stage):
                return 0.0
            if not self.airborne:
                return 0.0
        seg = min(times) if times else math.inf
        step = min(dt, seg)
        dying = threshold = None
        if not self.falling:
            p_w, rate = self._draw()
            soc = self.battery.soc_percent
            ttz = max(soc, 0.0) / rate
            if ttz <= step:
                step, dying = max(ttz, 0.0), True
            for level, soc_level in self._battery_levels():
                t_level = (soc - soc_level) / rate
                if 0.0 <= t_level <= step:
                    step, threshold, dying = t_level, level, None
        motion = move(pos, self.target, step, rates)
        self.n, self.e, self.u = motion.position
        self.vn, self.ve, self.vu = motion.velocity
        if th > 0.0:
            self.heading_deg = math.degrees(math.atan2(self.ve, self.vn)) % 360.0
        if not self.falling and step > 0.0:
            v = pack_voltage_v(self.battery.soc_percent, p_w)
            self.current_a = p_w / v
            self.battery.discharge(step, self.payload_kg)
            self.consumed_mah += self.current_a * step / 3.6
        if dying:
            self.battery.run_out()
            self._lose("Battery empty")
            return step
        if threshold is not None:
            self._battery_failsafe(threshold)
            return step
        if times and step == seg:
            self._on_arrival(vertical_done=tv > 0.0 and step >= tv, all_done=step >= max(th, tv))
        return step

    def _on_arrival(self, *, vertical_done: bool, all_done: bool) -> None:
        if self.falling:
            if self.u <= _EPS_M:
                self._touchdown(crash=True)
            return
        if self.landed_state == TAKEOFF and (vertical_done or all_done):
            self.landed_state = IN_AIR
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
                self.target = (*self.home_ne, self.u)
            elif self.rtl_stage == 1:
                loiter_s = self.params.get("RTL_LOIT_TIME", 0.0) / 1000.0
                self.rtl_stage = 2
                if loiter_s > 0:
                    self._loiter_end_t = self._t + loiter_s
                else:
                    self._rtl_descend()
            elif self.rtl_stage == 3 and self.u <= _EPS_M:
                self._touchdown()
        elif behaviour is Behaviour.LAND and self.u <= _EPS_M:
            self._touchdown()
        elif behaviour is Behaviour.MISSION:
            self._mission_arrival()

    def _rtl_descend(self) -> None:
        self.rtl_stage = 3
        self.landed_state = LANDING
        self.target = (*self.home_ne, 0.0)

    def _touchdown(self, *, crash: bool = False) -> None:
        self.u = 0.0
        self.vn = self.ve = self.vu = 0.0
        self.current_a = 0.0
        self.landed_state = ON_GROUND
        self._loiter_end_t = None
        if crash:
            self.armed = False
            self.falling = False
            self.crashed_wall_s = self._wall()
            self._say("Vehicle crashed")
            return
        self._say("SIM Hit ground" if self.profile.name == "ardupilot" else "Landing detected")
        self._touchdown_t = self._t  # disarms landed_disarm_s later

    def _disarm(self) -> None:
        self.armed = False
        self._spool_end_t = self._spool_target = None
        self._touchdown_t = None
        self._takeoff_armed_mode = False
        if self.profile.mission_home_item and self.mission:  # ArduPilot resets its mission
            self._set_current(self._first_item())
        after = self.profile.mode_after_landing
        landing_modes = (self.profile.takeoff_mode, self.profile.rtl_mode, self.profile.land_mode)
        if after is not None and self.mode in landing_modes:
            self.mode = after

    def _lose(self, why: str) -> None:
        self.lost = True
        self.falling = True
        self.current_a = 0.0
        self._spool_end_t = self._loiter_end_t = self._failsafe_t = None
        self.target = (self.n, self.e, 0.0)
        self._say(f"EMERGENCY: {why}, vehicle lost")
        if self.u <= _EPS_M:
            self._touchdown(crash=True)

    # ------------------------------------------------------------------ failsafes

    def _battery_levels(self) -> list[tuple[str, float]]:
        """Battery failsafe levels not fired yet, as (level, SoC % at which it fires)."""
        if not self.armed or not self.airborne:
            return []
        soc = self.battery.soc_percent
        return [
            (lv, s) for lv, s in self._levels_config() if lv not in self._fired and s < soc + 1e-12
        ]

    def _battery_failsafe(self, level: str, action: str | None = None) -> None:
        """A battery level crossed: the personality's message and action."""
        self._fired.add(level)
        p = self.params
        if self.profile.name == "ardupilot":
            key = "BATT_FS_LOW_ACT" if level == "low" else "BATT_FS_CRT_ACT"
            v = pack_voltage_v(self.battery.soc_percent, self._draw()[0])
            used = round(self.reported_consumed_mah())
            self._say(f"Battery 1 is {level} {v:.2f}V used {used} mAh")
            act = action or _AP_BATT_ACTIONS.get(int(p[key]))
            if act is not None:
                self._say("Battery Failsafe")
                self._apply_action(act)
            return
        text = {"low": "Low battery", "critical": "Critical battery",
                "emergency": "Emergency battery level"}[level]  # fmt: skip
        self._say(text)
        act = action
        if act is None:
            mode = int(p["COM_LOW_BAT_ACT"])
            if level == "critical" and mode in (1, 3):
                act = "RTL"
            elif (level == "critical" and mode == 2) or (level == "emergency" and mode in (2, 3)):
                act = "LAND"
        if act is not None:
            self._px4_failsafe(act)

    def _px4_failsafe(self, action: str) -> None:
        hold_s = self.params.get(self.profile.failsafe_hold_param or "", 0.0)
        first = not self._held
        if hold_s > 0 and first and self._failsafe_t is None and action != "TERMINATE":
            self._held = True  # PX4 holds before the first failsafe action of a flight
            self._say(f"Failsafe activated: entering Hold for {hold_s:g} seconds")
            self._enter_mode(self.profile.hold_mode)
            self._failsafe_t = self._t + hold_s
            self._failsafe_mode = action
        elif self._failsafe_t is not None:
            self._failsafe_mode = action  # a worse level replaces the pending action
        else:
            self._say("Failsafe activated")
            self._apply_action(action)

    def _apply_action(self, action: str) -> None:
        if not self.airborne or self.falling:
            return
        if action == "TERMINATE":
            self.armed = False
            self._lose("Flight termination")
        elif action == "HOLD":
            self._enter_mode(self.profile.hold_mode)
        elif action == "LAND":
            self._enter_mode(self.profile.land_mode)
        else:
            self._enter_mode(self.profile.rtl_mode)

    def note_gcs_heartbeat(self, src_sysid: int, mav_type: int) -> None:
        """A HEARTBEAT from a ground station: keeps the GCS-loss failsafe quiet."""
        if self.profile.gcs_by_sysid:
            if src_sysid != int(self.params.get("MAV_GCS_SYSID", 255.0)):
                return
        elif mav_type != M.MAV_TYPE_GCS:
            return
        self.gcs_last_t = self._sim()
        if self.gcs_failsafe:
            self.gcs_failsafe = False
            self._say(
                "GCS Failsafe Cleared"
                if self.profile.name == "ardupilot"
                else "GCS connection regained"
            )

    def _gcs_loss_t(self) -> float | None:
        """Sim time at which the GCS-loss failsafe fires (None: not armed for it)."""
        timeout = self.gcs_timeout_s
        if (
            timeout is None
            or self.gcs_failsafe
            or self.gcs_last_t is None
            or self.lost
            or not (self.armed and self.airborne)
        ):
            return None
        return self.gcs_last_t + timeout

    def check_timers(self, wall_s: float) -> None:
        """Advance a vehicle whose GCS-loss deadline has passed (it fires at its exact time)."""
        deadline = self._gcs_loss_t()
        if deadline is not None and self._sim() >= deadline:
            self.advance_to(self._sim())

    def _gcs_failsafe(self, action: str | None = None) -> None:
        self.gcs_failsafe = True
        code = int(self.setting("gcs_action", 0.0))
        if self.profile.name == "ardupilot":
            self._say("GCS Failsafe")
            act = action or _AP_GCS_ACTIONS.get(code, "RTL")
            if self.behaviour not in (Behaviour.RTL, Behaviour.LAND) or action is not None:
                self._apply_action(act)
        else:
            self._px4_failsafe(action or _PX4_DLL_ACTIONS.get(code, "RTL"))

    # ------------------------------------------------------------------ injected faults

    def schedule(self, at_s: float, kind: str, *args: Any, **kwargs: Any) -> None:
        """Inject fault ``kind`` at sim time ``at_s`` (see :meth:`inject`)."""
        if kind not in INJECTIONS:
            raise ValueError(f"unknown injection {kind!r}; known: {', '.join(INJECTIONS)}")
        self._check_injection(kind, *args, **kwargs)
        heapq.heappush(self._injections, (float(at_s), next(self._inj_seq), kind, args, kwargs))

    def inject(self, kind: str, *args: Any, **kwargs: Any) -> None:
        """Make the vehicle do ``kind`` now, as a real autopilot (or its pilot) might.

        Kinds: ``"mode", name`` (someone else switches the mode, e.g. ``"RTL"``),
        ``"battery_failsafe"[, level][, action=...]`` (the personality's battery failsafe,
        by default its RTL), ``"gcs_loss"[, action=...]`` (the GCS-loss failsafe fires),
        ``"disarm"`` (disarmed now; mid-air it falls and is lost), ``"ack", result[,
        command][, count=1]`` (the next ``count`` commands, or only those with id
        ``command``, are answered with ``result`` and not executed; ``IN_PROGRESS`` sends
        IN_PROGRESS first and executes), ``"soc", percent`` (the battery jumps there),
        ``"silence", duration_s`` (nothing sent or answered for that many sim seconds).
        """
        self.schedule(self._sim(), kind, *args, **kwargs)
        self.advance_to(self._sim())

    def _check_injection(self, kind: str, *args: Any, **kwargs: Any) -> None:
        if kind == "mode" and (len(args) != 1 or args[0] not in self.profile.modes):
            raise ValueError(
                f"inject('mode', NAME): NAME must be one of {sorted(self.profile.modes)}, "
                f"got {args!r}"
            )
        if kind == "ack" and (not args or not isinstance(args[0], int)):
            raise ValueError(
                f"inject('ack', RESULT[, COMMAND]): RESULT is a MAV_RESULT, got {args!r}"
            )
        if kind in ("soc", "silence") and (
            len(args) != 1 or not isinstance(args[0], int | float) or not args[0] >= 0
        ):
            raise ValueError(f"inject({kind!r}, VALUE): VALUE must be a number >= 0, got {args!r}")
        if kind == "soc" and args[0] > 100:
            raise ValueError(f"inject('soc', PERCENT): PERCENT must be <= 100, got {args[0]!r}")

    def _do_inject(self, kind: str, *args: Any, **kwargs: Any) -> None:
        if kind == "mode":
            self._enter_mode(args[0])
        elif kind == "battery_failsafe":
            level = args[0] if args else "critical"
            self._battery_failsafe(level, kwargs.get("action", "RTL"))
        elif kind == "gcs_loss":
            if self.armed and self.airborne:
                self._gcs_failsafe(kwargs.get("action", "RTL"))
        elif kind == "disarm":
            if self.airborne and not self.falling:
                self.armed = False
                self._lose("Disarmed in the air")
            elif self.armed:
                self._disarm()
        elif kind == "ack":
            command = args[1] if len(args) > 1 else None
            self.ack_overrides.append([command, int(args[0]), int(kwargs.get("count", 1))])
        elif kind == "soc":
            self._set_soc(float(args[0]))
        elif kind == "silence":
            self._silent_until = self._t + float(args[0])

    def take_ack_override(self, command: int) -> int | None:
        """The injected result for ``command`` (consumed), or None."""
        for entry in self.ack_overrides:
            if entry[0] is None or entry[0] == command:
                entry[2] -= 1
                if entry[2] <= 0:
                    self.ack_overrides.remove(entry)
                return int(entry[1])
        return None

    def _set_soc(self, percent: float) -> None:
        self._apply_charge()
        consumed = self.battery.consumed_wh
        self.battery = Battery(self.battery.soh, min(max(percent, 0.0), 100.0), self.config.energy)
        self.battery.consumed_wh = consumed
        # a level the battery is above again can fire again
        levels = dict(self._levels_config())
        self._fired = {lv for lv in self._fired if levels.get(lv, -1.0) >= percent}

    def _levels_config(self) -> list[tuple[str, float]]:
        """Every configured battery level: (level, SoC % at which it fires)."""
        p = self.params
        if self.profile.name == "ardupilot":
            cap = p["BATT_CAPACITY"]
            if cap <= 0:
                return []
            return [
                (lv, 100.0 * p[key] / cap)
                for lv, key in (("low", "BATT_LOW_MAH"), ("critical", "BATT_CRT_MAH"))
                if p[key] > 0
            ]
        return [
            (lv, 100.0 * p[key])
            for lv, key in (
                ("low", "BAT_LOW_THR"),
                ("critical", "BAT_CRIT_THR"),
                ("emergency", "BAT_EMERGEN_THR"),
            )
            if p[key] > 0
        ]

    # ------------------------------------------------------------------ modes

    def _hold_here(self) -> None:
        self.target = (self.n, self.e, self.u)
        if self.landed_state == TAKEOFF:
            self.landed_state = IN_AIR

    def _enter_mode(self, name: str) -> int:
        """Switch to mode ``name`` with its entry action; return a MAV_RESULT."""
        if name == self.mode:
            return ACCEPTED  # idempotent: retries and repeats change nothing
        behaviour = self.profile.behaviour(name)
        if behaviour is Behaviour.MISSION and not self._mission_flyable():
            self._say(
                "Mission rejected: no mission"
                if self.profile.name == "px4"
                else ("Mode change to AUTO failed: no mission")
            )
            return self.profile.mode_denied_result
        stale = self.last_setpoint is None or self._wall() - self.last_setpoint_wall_s > 1.0
        if name == self.profile.offboard_mode and stale:
            self._say("Offboard denied: no setpoint stream")
            return self.profile.mode_denied_result
        self.mode = name
        self._loiter_end_t = None
        if not self.airborne:
            if behaviour is Behaviour.TAKEOFF and self.armed and self._spool_end_t is None:
                self._start_takeoff(self.setting("takeoff_alt_m", 2.5))
            return ACCEPTED
        if name == self.profile.offboard_mode and self.last_setpoint is not None:
            self._set_target(*self.last_setpoint)
        elif behaviour in (Behaviour.HOLD, Behaviour.GUIDED):
            self._hold_here()
        elif behaviour is Behaviour.RTL:
            self.rtl_stage = 0
            self.target = (self.n, self.e, self._rtl_alt())
            if self.landed_state == TAKEOFF:
                self.landed_state = IN_AIR
        elif behaviour is Behaviour.LAND:
            self.landed_state = LANDING
            self.target = (self.n, self.e, 0.0)
        elif behaviour is Behaviour.MISSION:
            if self.landed_state == TAKEOFF:
                self.landed_state = IN_AIR
            if self._start_item() != self.mission_current:
                self._set_current(self._start_item())
            self._run_mission()
        return ACCEPTED

    # ------------------------------------------------------------------ missions

    def _first_item(self) -> int:
        return 1 if self.profile.mission_home_item and len(self.mission) > 1 else 0

    def _start_item(self) -> int:
        """Where the mission mode starts: the current item, past ArduPilot's home item;
        from the start again once flown to its end."""
        if self.mission_current >= len(self.mission):
            return self._first_item()
        return max(self.mission_current, self._first_item())

    def _mission_flyable(self) -> bool:
        start = 1 if self.profile.mission_home_item else 0
        return any(it.command in NAV_COMMANDS for it in self.mission[start:])

    def set_mission(self, items: list[MissionItem]) -> None:
        """A mission was uploaded: it replaces the last one and is flown from its start."""
        self.advance_to(self._sim())
        self.mission = list(items)
        running = self.behaviour is Behaviour.MISSION and self.airborne
        last = max(0, len(self.mission) - 1)
        if self.profile.mission_home_item and not running:
            self._set_current(0)  # ArduPilot: its home item until the mission mode starts
        else:  # PX4 SITL keeps the item it was on (the end of the last mission); a
            # mission replaced in flight goes on from the same item of the new one
            self._set_current(max(self._first_item(), min(self.mission_current, last)))
        if self.behaviour is Behaviour.MISSION and self.airborne and not self.falling:
            self._run_mission()

    def set_mission_current(self, seq: int) -> bool:
        """MISSION_SET_CURRENT / DO_SET_MISSION_CURRENT: fly item ``seq`` next (in the
        mission mode at once). False if there is no such item."""
        self.advance_to(self._sim())
        if not 0 <= seq < len(self.mission):
            return False
        if self.profile.mission_home_item and seq == 0:
            seq = self._first_item()
        self._set_current(seq)
        if self.behaviour is Behaviour.MISSION and self.airborne and not self.falling:
            self._run_mission()
        return True

    def _set_current(self, seq: int) -> None:
        self._land_stage = 0
        self.mission_current = seq
        if self.profile.mission_current_on_change:
            self.mission_out.append((M.MAVLINK_MSG_ID_MISSION_CURRENT, seq))

    def _item_target(self, it: MissionItem) -> tuple[float, float, float]:
        """Where an item points, in the local frame (lat/lon 0: here; altitude 0 in a
        relative frame: the altitude it is at, as ArduPilot reads it)."""
        if it.x == 0 and it.y == 0:
            n, e = self.n, self.e
        else:
            n, e = self.frame.to_local(it.lat_deg, it.lon_deg)
        if it.frame in _RELATIVE_FRAMES:
            u = it.z if it.z > 0 else self.u
        else:
            u = it.z - self.config.home_alt_m
        return n, e, u

    def _run_mission(self) -> None:
        """Fly the current item: set its target, or do it and go on (DO commands)."""
        while self.mission_current < len(self.mission):
            it = self.mission[self.mission_current]
            cmd = it.command
            if cmd == M.MAV_CMD_NAV_WAYPOINT:
                self._set_target(*self._item_target(it))
                return
            if cmd == M.MAV_CMD_NAV_TAKEOFF:
                self.target = (self.n, self.e, max(self.u, self._item_target(it)[2]))
                return
            if cmd in (M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_RETURN_TO_LAUNCH):
                self._land_stage = 0
                if cmd == M.MAV_CMD_NAV_LAND:
                    n, e, _ = self._item_target(it)
                else:  # the emulator's RTL item: home at the altitude it is at, then down
                    n, e = self.home_ne
                self.target = (n, e, self.u)
                return
            if cmd == M.MAV_CMD_DO_CHANGE_SPEED and math.isfinite(it.param2) and it.param2 > 0:
                self._set_setting("speed_m_s", it.param2)
            if cmd == M.MAV_CMD_DO_GRIPPER and int(it.param2) == M.GRIPPER_ACTION_RELEASE:
                # not set_param: it advances the clock, and this runs inside a step (at the
                # customer it reached the waypoint again and went past the next leg)
                self.payload_kg = self.params["SIM_PAYLOAD_KG"] = 0.0
                if self.profile.name == "ardupilot":
                    self._say("Gripper Released")
            self._set_current(self.mission_current + 1)  # a DO command is done at once
        self._hold_here()  # the mission is over: hold where it ended

    def _mission_arrival(self) -> None:
        if self.mission_current >= len(self.mission):
            return
        seq = self.mission_current
        it = self.mission[seq]
        if it.command in (M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_RETURN_TO_LAUNCH):
            if self._land_stage == 0:
                self._land_stage = 1
                self.landed_state = LANDING
                self.target = (self.n, self.e, 0.0)
            elif self.u <= _EPS_M:
                self._land_stage = 0
                self.mission_out.append((M.MAVLINK_MSG_ID_MISSION_ITEM_REACHED, seq))
                self._touchdown()
            return
        self.mission_out.append((M.MAVLINK_MSG_ID_MISSION_ITEM_REACHED, seq))
        self._set_current(seq + 1)
        self._run_mission()

    def _rtl_alt(self) -> float:
        rtl = self.setting("rtl_alt_m", 15.0)
        slope = self.profile.rtl_cone_slope
        if slope > 0:  # ArduPilot: no climb above home, full RTL_ALT further out
            d = math.hypot(self.n - self.home_ne[0], self.e - self.home_ne[1])
            rtl = min(rtl, slope * d)
        return max(self.u, rtl)

    def _start_takeoff(self, alt_rel_m: float) -> None:
        """Spool up, then climb to ``alt_rel_m`` (the spool-up is the personality's)."""
        self.takeoff_alt_m = alt_rel_m
        self._spool_target = None
        self._spool_end_t = self._t + self.profile.spool_up_s
        if self.profile.spool_up_s <= 0:
            self._spool_end_t = None
            self._lift_off()

    def _lift_off(self) -> None:
        if not self.armed or self.airborne:
            return
        if self._spool_target is not None:  # PX4: a reposition from the ground
            self.landed_state = IN_AIR
            self._set_target(*self._spool_target)
            self._spool_target = None
            self._say("Takeoff detected")
            return
        self.landed_state = TAKEOFF
        self.target = (self.n, self.e, self.takeoff_alt_m)
        if self.profile.name == "px4":
            self._say("Takeoff detected")

    def _set_target(self, n: float, e: float, u: float) -> None:
        self.target = (n, e, max(u, 1.0))

    # ------------------------------------------------------------------ commands

    def handle_command(
        self, command: int, p: tuple[float, ...], frame: int | None, xy: tuple[int, int] | None
    ) -> tuple[int, list[int]]:
        """Execute one COMMAND_LONG/COMMAND_INT; return (MAV_RESULT, messages to send now).

        ``p`` is params 1-7 (for COMMAND_INT, params 5/6 are replaced by ``xy``, the
        degE7 integers, and param 7 is ``z``; ``frame`` is None for COMMAND_LONG).
        """
        self.advance_to(self._sim())
        handler = _COMMANDS.get(command)
        if handler is None or (
            command in (M.MAV_CMD_BATTERY_RESET, M.MAV_CMD_DO_SET_MISSION_CURRENT)
            and self.profile.name != "ardupilot"
        ):  # PX4 SITL answers both UNSUPPORTED
            return UNSUPPORTED, []
        result, replies = handler(self, p, frame, xy)
        self.advance_to(self._sim())
        return result, replies

    def _cmd_arm(self, p, frame, xy):  # type: ignore[no-untyped-def]
        prof = self.profile
        if p[0] >= 0.5:
            if self.armed:
                return ACCEPTED, []
            if not self.booted:
                self._say(
                    "PreArm: Need Position Estimate"
                    if prof.name == "ardupilot"
                    else "Arming denied: Resolve system health failures first"
                )
                return prof.arm_denied_result, []
            if self.mode in prof.no_arm_modes:
                self._say(f"Arm: Mode {self.mode} not armable")
                return prof.arm_denied_result, []
            if self.soc_percent <= 0.0 or self.lost:
                self._say("Arm: battery empty")
                return prof.arm_denied_result, []
            low = self.params.get("BATT_LOW_MAH", 0.0)
            if low > 0 and self.soc_percent / 100.0 * self.params["BATT_CAPACITY"] < low:
                self._say("Arm: Battery 1 low capacity failsafe")
                return prof.arm_denied_result, []
            self.armed = True
            self._armed_t = self._t
            self._fired.clear()
            self._held = False
            self.home_ne = (self.n, self.e)  # home is set where the vehicle arms
            self._say("Arming motors" if prof.name == "ardupilot" else "Armed by external command")
            if self._takeoff_armed_mode and self.mode == prof.takeoff_mode:
                self._takeoff_armed_mode = False
                self._start_takeoff(self.takeoff_alt_m)
            return ACCEPTED, []
        if not self.armed:
            return ACCEPTED, []
        if self.airborne:
            if p[1] != FORCE_DISARM_MAGIC:
                self._say("Disarm denied: in air")
                return prof.disarm_in_air_result, []
            self.armed = False
            self._lose("Force disarm in air")
            return ACCEPTED, []
        self._disarm()
        self._say("Disarming motors" if prof.name == "ardupilot" else "Disarmed")
        return ACCEPTED, []

    def _cmd_takeoff(self, p, frame, xy):  # type: ignore[no-untyped-def]
        prof = self.profile
        if self.airborne:
            if prof.takeoff_airborne_result is None:
                return ACCEPTED, []
            self._say("Takeoff denied: already flying")
            return prof.takeoff_airborne_result, []
        if self.lost:
            return prof.takeoff_denied_result, []
        z = p[6]
        if prof.takeoff_alt_is_amsl:
            alt = (
                self.setting("takeoff_alt_m", 2.5) if math.isnan(z) else z - self.config.home_alt_m
            )
        else:
            alt = 2.5 if math.isnan(z) else z
        if not math.isfinite(alt) or alt < 0.5:
            self._say(f"Takeoff denied: altitude {z!r}")
            return DENIED, []
        if not self.armed:
            if not prof.takeoff_while_disarmed_arms_mode:
                self._say("Takeoff denied: not armed")
                return prof.takeoff_denied_result, []
            self.mode = prof.takeoff_mode  # PX4: it takes off when armed next
            self.takeoff_alt_m = alt
            self._takeoff_armed_mode = True
            return ACCEPTED, []
        if prof.takeoff_needs_guided and self.mode != prof.guided_mode:
            self._say("Takeoff denied: not in GUIDED")
            return prof.takeoff_denied_result, []
        if prof.takeoff_mode != prof.guided_mode:
            self.mode = prof.takeoff_mode
        self._start_takeoff(alt)
        return ACCEPTED, []

    def _global_target(
        self, lat_deg: float, lon_deg: float, alt: float, relative: bool
    ) -> tuple[float, float, float]:
        if math.isnan(lat_deg) or math.isnan(lon_deg):
            n, e = self.target[:2] if self.airborne else (self.n, self.e)
        else:
            n, e = self.frame.to_local(lat_deg, lon_deg)
        if math.isnan(alt):
            return n, e, self.target[2] if self.airborne else self.u
        return n, e, alt if relative else alt - self.config.home_alt_m

    def _cmd_reposition(self, p, frame, xy):  # type: ignore[no-untyped-def]
        prof = self.profile
        if xy is None:  # COMMAND_LONG
            if prof.reposition_long_result is not None:
                return prof.reposition_long_result, []
            lat, lon, relative = p[4], p[5], False
        else:
            if frame not in prof.reposition_frames:
                if prof.name == "ardupilot":
                    self._say(f"Unknown mavlink coordinate frame {frame}")
                return prof.bad_frame_result, []
            x, y = xy
            lat = math.nan if x == INT32_MAX else x * 1e-7
            lon = math.nan if y == INT32_MAX else y * 1e-7
            relative = frame in _RELATIVE_FRAMES
        change_mode = int(p[1]) & 1 if math.isfinite(p[1]) else 0
        target = self._global_target(lat, lon, p[6], relative)
        if prof.name == "ardupilot":
            if self.mode != prof.guided_mode:
                if not change_mode:
                    self._say("Reposition denied: not in GUIDED")
                    return DENIED, []
                self._enter_mode(prof.guided_mode)
            self._position_target(target)
            return ACCEPTED, []
        # PX4: only an armed vehicle repositions; it goes to Hold (AUTO.LOITER) there
        if not self.armed:
            return ACCEPTED, []
        self._enter_mode(prof.hold_mode)
        self._position_target(target)
        return ACCEPTED, []

    def _position_target(self, target: tuple[float, float, float]) -> None:
        """A position target (DO_REPOSITION, SET_POSITION_TARGET_GLOBAL_INT) in guided flight."""
        prof = self.profile
        if self.falling or self.lost:
            return
        if self.airborne:
            self._set_target(*target)
            if self.landed_state == TAKEOFF:
                self.landed_state = IN_AIR
            return
        if not self.armed:
            return  # accepted and forgotten: a disarmed vehicle does not move
        if self._spool_end_t is not None:  # the take-off has not left the ground yet
            if prof.early_reposition_cancels_takeoff:
                self._spool_end_t = None  # ArduPilot: it stays on the ground, then disarms
            return  # PX4: dropped, the take-off goes on
        if prof.reposition_on_ground_takes_off:
            self._spool_target = target
            self._spool_end_t = self._t + prof.spool_up_s
        # ArduPilot: a position target does not take off

    def _cmd_set_mode(self, p, frame, xy):  # type: ignore[no-untyped-def]
        name = self.profile.decode_set_mode(p[0], p[1], p[2])
        if name is None:
            self._say(f"No such mode {p[1]:g}")
            return self.profile.mode_denied_result, []
        return self._enter_mode(name), []

    def set_mode_custom(self, base_mode: int, custom_mode: int) -> int:
        """Handle the SET_MODE message."""
        self.advance_to(self._sim())
        name = self.profile.mode_name(custom_mode)
        if name is None or not base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self.profile.mode_denied_result
        return self._enter_mode(name)

    def _cmd_rtl(self, p, frame, xy):  # type: ignore[no-untyped-def]
        return self._enter_mode(self.profile.rtl_mode), []

    def _cmd_land(self, p, frame, xy):  # type: ignore[no-untyped-def]
        if not self.airborne:
            return ACCEPTED, []
        return self._enter_mode(self.profile.land_mode), []

    def _cmd_mission_start(self, p, frame, xy):  # type: ignore[no-untyped-def]
        if not self._mission_flyable():
            self._say("Mission rejected: no mission")
            return DENIED, []
        first = int(p[0]) if math.isfinite(p[0]) and p[0] > 0 else None
        if first is not None and not self.set_mission_current(first):
            return DENIED, []
        return self._enter_mode(self.profile.mission_mode), []

    def _cmd_set_mission_current(self, p, frame, xy):  # type: ignore[no-untyped-def]
        seq = int(p[0]) if math.isfinite(p[0]) else -1
        return (ACCEPTED if self.set_mission_current(seq) else DENIED), []

    def _cmd_gripper(self, p, frame, xy):  # type: ignore[no-untyped-def]
        if int(p[1]) == M.GRIPPER_ACTION_RELEASE:
            self.set_param("SIM_PAYLOAD_KG", 0.0)
        return ACCEPTED, []

    def _cmd_change_speed(self, p, frame, xy):  # type: ignore[no-untyped-def]
        if math.isfinite(p[1]) and p[1] > 0:
            self._set_setting("speed_m_s", p[1])
        return ACCEPTED, []

    def _cmd_battery_reset(self, p, frame, xy):  # type: ignore[no-untyped-def]
        """ArduPilot: param1 battery mask, param2 remaining percent, applied at once."""
        mask = int(p[0]) if math.isfinite(p[0]) else 0
        if mask & 1 and math.isfinite(p[1]):
            pct = min(max(float(p[1]), 0.0), 100.0)
            self._set_soc(pct)
            self._fired.clear()
        return ACCEPTED, []

    def _cmd_request_message(self, p, frame, xy):  # type: ignore[no-untyped-def]
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        if msg_id in self.streamable or msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return ACCEPTED, [msg_id]
        return self.profile.request_unknown_result, []

    def _cmd_capabilities(self, p, frame, xy):  # type: ignore[no-untyped-def]
        return ACCEPTED, [M.MAVLINK_MSG_ID_AUTOPILOT_VERSION]

    def _cmd_message_interval(self, p, frame, xy):  # type: ignore[no-untyped-def]
        msg_id = int(p[0]) if math.isfinite(p[0]) else -1
        heartbeat = msg_id == M.MAVLINK_MSG_ID_HEARTBEAT
        if (
            msg_id not in self.streamable
            or not math.isfinite(p[1])
            or (heartbeat and self.profile.name == "px4")
        ):
            if self.profile.name == "ardupilot":
                self._say(f"No ap_message for mavlink id ({msg_id})")
            return self.profile.interval_unknown_result, []
        interval_us = p[1]
        if interval_us == 0:
            rate = self.default_rates_hz.get(msg_id, 0.0)
            period = 1.0 / rate if rate > 0 else None
        elif interval_us < 0:
            period = None
        else:
            period = max(interval_us * 1e-6, 1.0 / self.config.telemetry_rates.max_rate_hz)
        if heartbeat and (period is None or period > 1.0):
            return DENIED, []  # heartbeat stays >= 1 Hz wall clock
        self._on_rate_change(self, msg_id, period)
        return ACCEPTED, []

    def handle_setpoint(
        self, frame: int, type_mask: int, lat_int: int, lon_int: int, alt: float
    ) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT: fly there in GUIDED (ArduPilot) / OFFBOARD (PX4)."""
        if type_mask & 0x7 == 0x7 or frame not in _SETPOINT_FRAMES:
            return  # velocity/acceleration-only setpoints are not emulated
        self.advance_to(self._sim())
        n, e = self.frame.to_local(lat_int * 1e-7, lon_int * 1e-7)
        u = alt if frame in _RELATIVE_FRAMES else alt - self.config.home_alt_m
        self.last_setpoint = (n, e, u)
        self.last_setpoint_wall_s = self._wall()
        if self.profile.offboard_mode is not None:
            if self.airborne and not self.falling and self.mode == self.profile.offboard_mode:
                self._set_target(n, e, u)
        elif self.mode == self.profile.guided_mode:
            self._position_target((n, e, u))

    # ------------------------------------------------------------------ telemetry

    def time_boot_ms(self) -> int:
        """Sim milliseconds since power-on (wraps like the uint32 field)."""
        return int((self._t - self._t0) * 1000.0) & 0xFFFFFFFF

    def system_status(self) -> int:
        """MAV_STATE for the HEARTBEAT."""
        if self.lost:
            return M.MAV_STATE_EMERGENCY
        if not self.booted:
            return M.MAV_STATE_BOOT
        if self.profile.name == "ardupilot" and self._fired:
            # ArduCopter SITL (90700977): from "Battery Failsafe" on, in the air and on the
            # ground, until the battery is reset: a failsafe, the vehicle still navigates
            return M.MAV_STATE_CRITICAL
        return M.MAV_STATE_ACTIVE if self.airborne else M.MAV_STATE_STANDBY

    def remaining_percent(self) -> int:
        """battery_remaining as autopilots report it: whole percent, rounded up (like PX4),
        so ``remaining <= k`` holds exactly when ``SoC <= k`` for a whole ``k``."""
        return max(0, min(100, math.ceil(self.soc_percent - 1e-9)))

    def build(self, msg_id: int) -> Any:
        """Encode message ``msg_id`` from the current state (pymavlink message object)."""
        m = self.mav
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
            )
            return m.heartbeat_encode(
                M.MAV_TYPE_QUADROTOR,
                self.profile.mav_autopilot,
                base,
                self.profile.custom_mode(self.mode),
                self.system_status(),
                3,
            )
        if msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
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
        if msg_id == M.MAVLINK_MSG_ID_BATTERY_STATUS:
            return self._battery_status()
        if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            p = self._power_w()
            v = pack_voltage_v(self.soc_percent, p)
            health = _SENSORS if self.booted else _SENSORS & ~M.MAV_SYS_STATUS_PREARM_CHECK
            return m.sys_status_encode(
                _SENSORS,
                _SENSORS,
                health,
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
        if msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return m.extended_sys_state_encode(0, self.landed_state)
        if msg_id == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            return m.system_time_encode(
                int((self._unix_start_s + self._t) * 1e6), self.time_boot_ms()
            )
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            c = self.config
            lat, lon = self.frame.to_global(*self.home_ne)
            return m.home_position_encode(
                round(lat * 1e7),
                round(lon * 1e7),
                round(c.home_alt_m * 1000.0),
                self.home_ne[0],
                self.home_ne[1],
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                int(self._t * 1e6),
            )
        if msg_id == M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
            return self.soc_message()
        if msg_id == M.MAVLINK_MSG_ID_MISSION_CURRENT:
            return m.mission_current_encode(self.mission_current, len(self.mission))
        if msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon = self.latlon()
            fixed = self._t - self._t0 >= self.profile.gps_fix_s or self.boot_s == 0
            return m.gps_raw_int_encode(
                int((self._t - self._t0) * 1e6),
                M.GPS_FIX_TYPE_3D_FIX if fixed else M.GPS_FIX_TYPE_NO_FIX,
                round(lat * 1e7),
                round(lon * 1e7),
                round(self.alt_amsl_m * 1000.0),
                70,
                120,
                round(math.hypot(self.vn, self.ve) * 100.0),
                round(self.heading_deg * 100.0) % 36000,
                10 if fixed else 0,
            )
        if msg_id == M.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            flags = _EKF_GOOD if self.booted else M.EKF_ATTITUDE | M.EKF_CONST_POS_MODE
            return m.ekf_status_report_encode(flags, 0.1, 0.1, 0.1, 0.1, 0.0)
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return m.autopilot_version_encode(
                _CAPABILITIES,
                self.profile.software_version,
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

    def reported_consumed_mah(self) -> float:
        """BATTERY_STATUS.current_consumed: ArduPilot counts it against BATT_CAPACITY (its
        remaining % is ``100 (1 - consumed / capacity)``), PX4 integrates the current."""
        if "BATT_CAPACITY" in self.params:
            return max(0.0, (1.0 - self.soc_percent / 100.0) * self.params["BATT_CAPACITY"])
        return self.consumed_mah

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
            charge_state = M.MAV_BATTERY_CHARGE_STATE_EMERGENCY
        elif soc < 10:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_CRITICAL
        elif soc < 20:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_LOW
        elif self.current_a == 0 and not self.armed and soc < 100:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_CHARGING  # on the FC's charger
        else:
            charge_state = M.MAV_BATTERY_CHARGE_STATE_OK
        return self.mav.battery_status_encode(
            0,
            M.MAV_BATTERY_FUNCTION_ALL,
            M.MAV_BATTERY_TYPE_LIPO,
            32767,
            [mv] + [65535] * 9,
            round(self.current_a * 100.0),
            round(self.reported_consumed_mah()),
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
    M.MAV_CMD_COMPONENT_ARM_DISARM: EmulatedVehicle._cmd_arm,
    M.MAV_CMD_NAV_TAKEOFF: EmulatedVehicle._cmd_takeoff,
    M.MAV_CMD_DO_REPOSITION: EmulatedVehicle._cmd_reposition,
    M.MAV_CMD_DO_SET_MODE: EmulatedVehicle._cmd_set_mode,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH: EmulatedVehicle._cmd_rtl,
    M.MAV_CMD_NAV_LAND: EmulatedVehicle._cmd_land,
    M.MAV_CMD_DO_GRIPPER: EmulatedVehicle._cmd_gripper,
    M.MAV_CMD_DO_CHANGE_SPEED: EmulatedVehicle._cmd_change_speed,
    M.MAV_CMD_BATTERY_RESET: EmulatedVehicle._cmd_battery_reset,
    M.MAV_CMD_REQUEST_MESSAGE: EmulatedVehicle._cmd_request_message,
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: EmulatedVehicle._cmd_capabilities,
    M.MAV_CMD_SET_MESSAGE_INTERVAL: EmulatedVehicle._cmd_message_interval,
    M.MAV_CMD_MISSION_START: EmulatedVehicle._cmd_mission_start,
    M.MAV_CMD_DO_SET_MISSION_CURRENT: EmulatedVehicle._cmd_set_mission_current,
}
