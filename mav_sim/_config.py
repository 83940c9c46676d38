"""Configuration of the emulator: small frozen keyword-only objects validated when built."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

from energy import EnergyParams

__all__ = [
    "ARDUPILOT_DEFAULT_RATES",
    "AUTOPILOTS",
    "PX4_DEFAULT_RATES",
    "EmulatorConfig",
    "TelemetryRates",
]

AUTOPILOTS: tuple[str, ...] = ("px4", "ardupilot")

#: ArduPilot SITL's default home (CMAC, Canberra): a location every MAVLink tool knows.
DEFAULT_HOME: tuple[float, float, float] = (-35.363261, 149.165230, 584.0)


def _check_positive(name: str, value: float, *, allow_zero: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise TypeError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be finite and {bound}, got {value!r}")


@dataclass(frozen=True, slots=True, kw_only=True)
class TelemetryRates:
    """Wall-clock rates (Hz) of the messages every vehicle streams unprompted.

    Without explicit rates a vehicle streams what its real autopilot streams: the PX4
    personality everything below (and HOME_POSITION at 0.5 Hz), the ArduPilot personality
    only HEARTBEAT (ArduPilot SITL sends nothing else on SERIAL0 until a stream is
    requested, see :data:`ARDUPILOT_DEFAULT_RATES`).

    Rates are wall clock whatever the speedup (real SITL counts them in sim time): at
    ``speedup=100`` a 5 Hz position stream still arrives 5 times per wall second, and each
    message carries state advanced by 20 sim seconds. A rate of 0 disables the stream
    (except HEARTBEAT, which must be at least 1 Hz because MAVSDK's 3 s link timeout is
    wall clock). SET_MESSAGE_INTERVAL
    changes a vehicle's rates at run time, up to ``max_rate_hz``.
    """

    heartbeat_hz: float = 1.0
    global_position_int_hz: float = 5.0
    sys_status_hz: float = 1.0
    battery_status_hz: float = 1.0
    extended_sys_state_hz: float = 1.0
    system_time_hz: float = 1.0
    home_position_hz: float = 0.0
    max_rate_hz: float = 50.0

    def __post_init__(self) -> None:
        for f in fields(self):
            _check_positive(f.name, getattr(self, f.name), allow_zero=True)
        if self.heartbeat_hz < 1.0:
            raise ValueError(f"heartbeat_hz must be >= 1 (wall clock), got {self.heartbeat_hz!r}")
        if self.max_rate_hz < self.heartbeat_hz:
            raise ValueError(f"max_rate_hz must be >= heartbeat_hz, got {self.max_rate_hz!r}")
        for f in fields(self):
            if f.name != "max_rate_hz" and getattr(self, f.name) > self.max_rate_hz:
                raise ValueError(
                    f"{f.name} must be <= max_rate_hz={self.max_rate_hz}, "
                    f"got {getattr(self, f.name)!r}"
                )


#: What ArduPilot SITL streams on a serial port before anything is requested.
ARDUPILOT_DEFAULT_RATES = TelemetryRates(
    global_position_int_hz=0.0,
    sys_status_hz=0.0,
    battery_status_hz=0.0,
    extended_sys_state_hz=0.0,
    system_time_hz=0.0,
)
#: What PX4 SITL streams unprompted (the messages the emulator knows).
PX4_DEFAULT_RATES = TelemetryRates(home_position_hz=0.5)


@dataclass(frozen=True, slots=True, kw_only=True)
class EmulatorConfig:
    """Everything an :class:`~mav_sim.EmulatedFleet` needs; validated when built.

    Parameters
    ----------
    n_vehicles : int, default 1
        Number of vehicles; system ids are ``sysid_base .. sysid_base + n - 1``.
    autopilot : {"px4", "ardupilot"}, default "px4"
        Personality: HEARTBEAT.autopilot, custom_mode encoding, takeoff convention, params.
    base_port : int, default 14540
        SITL layout: vehicle ``i`` sends to ``host:(base_port + i)`` from its own socket.
    tcp_port : int or None, default None
        ArduPilot SITL layout instead of UDP: vehicle ``i`` serves MAVLink on TCP
        ``host:(tcp_port + 10 i)`` (SERIAL0) and ``tcp_port + 10 i + 2`` (SERIAL1), one
        client per port at a time, like ``arducopter -I i``. Overrides ``port``.
    port : int or None, default None
        Shared-link layout: every vehicle sends to ``host:port`` (told apart by sysid).
        Overrides ``base_port``.
    host : str, default "127.0.0.1"
        Where the vehicles send (and the address their sockets bind).
    speedup : float, default 1
        Sim time and physics run ``speedup`` times faster than the wall clock.
    seed : int, default 0
        Seeds the fleet's RNG (SoH draws, telemetry phases, AUTOPILOT_VERSION uids).
    soh_range : (float, float), default (0.5, 1.0)
        Each vehicle's hidden SoH is drawn from U(low, high) (Table 1).
    soh : tuple of float or None
        Explicit SoH per vehicle (overrides ``soh_range``).
    initial_soc_percent : float, default 100
        SoC of every battery at start.
    home_lat_deg, home_lon_deg, home_alt_m : float
        The FC (home of every vehicle); ``home_alt_m`` is AMSL.
    rates : TelemetryRates or None
        Default wall-clock telemetry rates; None: what the personality's real autopilot
        streams unprompted.
    climb_rate_m_s, descent_rate_m_s : float, default 2.5 and 1.5
        Vertical speeds (ArduPilot's WPNAV_SPEED_UP / _DN defaults). Cruise speed is
        ``energy.EnergyParams.speed_m_s`` (Table 1). Power is hover power whatever the motion.
    gcs_failsafe_timeout_s : float or None, default None
        None: the personality's GCS-loss failsafe with its real defaults (disabled:
        ``FS_GCS_ENABLE 0`` / ``NAV_DLL_ACT 0``; a PARAM_SET enables it). A number enables
        it (RTL) with that timeout in sim seconds.
    auto_disarm_s : float or None, default None
        Sim seconds an armed vehicle waits on the ground for a take-off before it disarms
        (``DISARM_DELAY`` / ``COM_DISARM_PRFLT``); None: the real default, 10 s.
    boot_s : float or None, default None
        Sim seconds after start before a vehicle can arm (GPS fix, EKF, heading); None:
        what its real autopilot needs (ArduPilot 41.5 s, PX4 4.5 s).
    signing_key : bytes or None
        32-byte MAVLink 2 signing key; when set, unsigned commands are ignored and counted.
    tlog_path : str or None
        Write every frame sent and received to this MAVProxy-format .tlog.
    energy : EnergyParams
        Physical constants (Table 1 by default).
    sysid_base : int, default 1
        System id of vehicle 0.
    params : tuple of (str, float), default ()
        Parameter values every vehicle starts with, as a SITL ``--defaults`` file sets
        them (e.g. ``(("COM_LOW_BAT_ACT", 0.0),)``); a name the personality does not have
        is a ValueError when the fleet is made.
    """

    n_vehicles: int = 1
    autopilot: str = "px4"
    base_port: int = 14540
    port: int | None = None
    tcp_port: int | None = None
    host: str = "127.0.0.1"
    speedup: float = 1.0
    seed: int = 0
    soh_range: tuple[float, float] = (0.5, 1.0)
    soh: tuple[float, ...] | None = None
    initial_soc_percent: float = 100.0
    home_lat_deg: float = DEFAULT_HOME[0]
    home_lon_deg: float = DEFAULT_HOME[1]
    home_alt_m: float = DEFAULT_HOME[2]
    rates: TelemetryRates | None = None
    climb_rate_m_s: float = 2.5
    descent_rate_m_s: float = 1.5
    gcs_failsafe_timeout_s: float | None = None
    auto_disarm_s: float | None = None
    boot_s: float | None = None
    signing_key: bytes | None = None
    tlog_path: str | None = None
    energy: EnergyParams = field(default_factory=EnergyParams)
    sysid_base: int = 1
    params: tuple[tuple[str, float], ...] = ()

    def __post_init__(self) -> None:
        if isinstance(self.n_vehicles, bool) or not isinstance(self.n_vehicles, int):
            raise TypeError(f"n_vehicles must be an int, got {self.n_vehicles!r}")
        if self.n_vehicles < 1:
            raise ValueError(f"n_vehicles must be >= 1, got {self.n_vehicles!r}")
        if self.autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot must be one of {AUTOPILOTS}, got {self.autopilot!r}")
        if isinstance(self.params, dict):
            object.__setattr__(self, "params", tuple(self.params.items()))
        for item in self.params:
            ok = isinstance(item, tuple) and len(item) == 2 and isinstance(item[0], str)
            value = item[1] if ok else None
            if not (
                ok
                and isinstance(value, int | float)
                and not isinstance(value, bool)
                and math.isfinite(value)
            ):
                raise ValueError(f"params must be (name, finite number) pairs, got {item!r}")
        if not 1 <= self.sysid_base <= 250:
            raise ValueError(f"sysid_base must be in [1, 250], got {self.sysid_base!r}")
        if self.tcp_port is not None:
            _check_port("tcp_port", self.tcp_port)
            last = self.tcp_port + 10 * (self.n_vehicles - 1) + 2
            _check_port("tcp_port + 10 (n_vehicles - 1) + 2", last)
        elif self.port is not None:
            _check_port("port", self.port)
            if self.sysid_base + self.n_vehicles - 1 > 250:
                raise ValueError(
                    f"n_vehicles={self.n_vehicles} does not fit the system ids of one shared "
                    f"link (sysid_base={self.sysid_base}, ids must stay <= 250)"
                )
        else:
            _check_port("base_port", self.base_port)
            _check_port("base_port + n_vehicles - 1", self.base_port + self.n_vehicles - 1)
        if not isinstance(self.host, str) or not self.host:
            raise ValueError(f"host must be a non-empty string, got {self.host!r}")
        _check_positive("speedup", self.speedup)
        low, high = self.soh_range
        if not 0.0 < low <= high <= 1.0:
            raise ValueError(f"soh_range must satisfy 0 < low <= high <= 1, got {self.soh_range!r}")
        if self.soh is not None:
            if len(self.soh) != self.n_vehicles:
                raise ValueError(
                    f"soh must list one value per vehicle ({self.n_vehicles}), got {self.soh!r}"
                )
            for s in self.soh:
                if not 0.0 < s <= 1.0:
                    raise ValueError(f"soh values must be in (0, 1], got {s!r}")
        if not 0.0 <= self.initial_soc_percent <= 100.0:
            raise ValueError(
                f"initial_soc_percent must be in [0, 100], got {self.initial_soc_percent!r}"
            )
        if not -90.0 <= self.home_lat_deg <= 90.0:
            raise ValueError(f"home_lat_deg must be in [-90, 90], got {self.home_lat_deg!r}")
        if not -180.0 <= self.home_lon_deg <= 180.0:
            raise ValueError(f"home_lon_deg must be in [-180, 180], got {self.home_lon_deg!r}")
        if not math.isfinite(self.home_alt_m):
            raise ValueError(f"home_alt_m must be finite, got {self.home_alt_m!r}")
        _check_positive("climb_rate_m_s", self.climb_rate_m_s)
        _check_positive("descent_rate_m_s", self.descent_rate_m_s)
        if self.auto_disarm_s is not None:
            _check_positive("auto_disarm_s", self.auto_disarm_s)
        if self.boot_s is not None:
            _check_positive("boot_s", self.boot_s, allow_zero=True)
        if self.gcs_failsafe_timeout_s is not None:
            _check_positive("gcs_failsafe_timeout_s", self.gcs_failsafe_timeout_s)
        if self.signing_key is not None and (
            not isinstance(self.signing_key, bytes) or len(self.signing_key) != 32
        ):
            raise ValueError(f"signing_key must be 32 bytes, got {self.signing_key!r}")
        if self.rates is not None and not isinstance(self.rates, TelemetryRates):
            raise TypeError(f"rates must be a TelemetryRates, got {self.rates!r}")
        if not isinstance(self.energy, EnergyParams):
            raise TypeError(f"energy must be an EnergyParams, got {self.energy!r}")

    @property
    def shared_port(self) -> bool:
        """True when all vehicles share one UDP link (``port`` given, no ``tcp_port``)."""
        return self.port is not None and self.tcp_port is None

    @property
    def telemetry_rates(self) -> TelemetryRates:
        """``rates``, or what the personality's real autopilot streams unprompted."""
        if self.rates is not None:
            return self.rates
        return ARDUPILOT_DEFAULT_RATES if self.autopilot == "ardupilot" else PX4_DEFAULT_RATES

    def sysid(self, index: int) -> int:
        """System id of vehicle ``index``."""
        return (
            self.sysid_base + index if self.shared_port else 1 + (self.sysid_base - 1 + index) % 250
        )


def _check_port(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 65535:
        raise ValueError(f"{name} must be a port in [1, 65535], got {value!r}")
