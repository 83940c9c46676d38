"""Start N ArduCopter or PX4 (SIH) SITL instances for a fleet, and stop exactly those.

``async with SitlFleet(SitlConfig(autopilot="ardupilot", vehicles=3, speedup=10)) as sitl``
checks that every port the instances need is free (and says which one is taken), starts
each instance in its own working directory with its own home a few metres from the
others (``-I i --sysid i+1`` for ArduPilot, ``-i N`` for PX4), applies the fleet's
parameters at boot (a defaults file for ArduPilot, ``PX4_PARAM_*`` for PX4), waits for each
one's first HEARTBEAT, starts the ground charger (:mod:`fleet_controller.sitl.charger`) and
yields; ``sitl.urls`` are what ``fleet run --connect`` takes. On exit it stops the charger
and then each instance's process group (SIGTERM, SIGKILL after ``stop_timeout_s``).

SITL exits by itself about a second after its parent dies, so the launching process must
stay alive as the parent: this module holds the ``Popen`` objects and never daemonizes.

Batteries. Each copter gets a hidden SoH drawn as in the paper (``U(soh_min, soh_max)``
from the seed, the same draw as ``fleet sim``/``fleet run`` with that seed). ArduPilot's
``BATT_CAPACITY`` is set so that hover endurance at the copter's own current draw
(``hover_current_a``, measured 28.15 A for SITL's quad) equals the paper's endurance
``3600 C_theoretical SoH / P_hover``; PX4 gets ``SIM_BAT_ENABLE 0`` and the charger acts as
its battery. The agents read none of this: they see only the SoC the autopilot reports.

Failsafes. ArduPilot: ``FS_GCS_ENABLE 0`` (its default; a 1 Hz wall-clock GCS heartbeat is
10 sim s apart at 10x, longer than ``FS_GCS_TIMEOUT``) and a critical battery LAND at
``critical_soc_percent`` (SITL otherwise hovers on at 0 %). PX4: its SITL defaults
(``COM_LOW_BAT_ACT 3``: RTL at 7 %, LAND at 5 %; ``NAV_DLL_ACT 0``).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import shutil
import signal
import socket
import subprocess
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from energy import DEFAULT_PARAMS, EnergyParams, endurance_s
from energy.geo import offset_latlon
from fleet_controller.core.config import SimConfig
from fleet_controller.core.errors import ConfigError, FleetError
from fleet_controller.core.scenario import fleet_soh
from fleet_controller.sitl.charger import ChargedVehicle, Charger

__all__ = [
    "ARDUPILOT_HOVER_CURRENT_A",
    "AUTOPILOTS",
    "SitlConfig",
    "SitlError",
    "SitlFleet",
    "SitlInstance",
    "find_binary",
    "find_copter_parm",
    "port_free",
    "ports_of",
]

AUTOPILOTS = ("ardupilot", "px4")
#: ArduCopter SITL quad in hover (BATTERY_STATUS.current_battery 2814 cA, 12.60 V).
ARDUPILOT_HOVER_CURRENT_A = 28.15
#: ArduPilot SITL's default home (CMAC, Canberra).
DEFAULT_HOME = (-35.363261, 149.165230, 584.0)
_COPTER_PARM = Path("Tools/autotest/default_params/copter.parm")
_ENV = {"ardupilot": "ARDUCOPTER", "px4": "PX4_SITL"}
_EXE = {"ardupilot": "arducopter", "px4": "px4"}


class SitlError(FleetError):
    """Starting or running a SITL instance failed (port taken, instance died, no heartbeat)."""


def find_binary(autopilot: str, given: str | None = None) -> str | None:
    """The SITL binary: ``given``, else ``$ARDUCOPTER`` / ``$PX4_SITL``, else on PATH.

    None when it is not found or not executable.
    """
    if autopilot not in AUTOPILOTS:
        raise ConfigError(f"autopilot must be one of {AUTOPILOTS}, got {autopilot!r}")
    cand = given or os.environ.get(_ENV[autopilot])
    if cand:
        p = Path(cand).expanduser()
        return str(p) if p.is_file() and os.access(p, os.X_OK) else None
    return shutil.which(_EXE[autopilot])


def find_copter_parm(binary: str, given: str | None = None) -> Path | None:
    """ArduPilot's ``copter.parm``: ``given``, ``$ARDUCOPTER_DEFAULTS``, or the source tree
    the binary was built in (``<ardupilot>/build/sitl/bin/arducopter``)."""
    for cand in (given, os.environ.get("ARDUCOPTER_DEFAULTS")):
        if cand:
            p = Path(cand).expanduser()
            return p if p.is_file() else None
    for parent in Path(binary).resolve().parents:
        if (parent / _COPTER_PARM).is_file():
            return parent / _COPTER_PARM
    return None


def ports_of(autopilot: str, instance: int) -> list[tuple[str, int, str]]:
    """``(proto, port, what)`` an instance binds or its agent listens on."""
    if autopilot == "ardupilot":
        b = 10 * instance
        return [
            ("tcp", 5760 + b, "SERIAL0 (agent link)"),
            ("tcp", 5762 + b, "SERIAL1 (charger link)"),
            ("tcp", 5763 + b, "SERIAL2"),
            ("udp", 5501 + b, "RC input"),
        ]
    return [
        ("udp", 14540 + instance, "offboard link (the agent listens here)"),
        ("udp", 14580 + instance, "offboard link (PX4 side)"),
        ("udp", 18570 + instance, "GCS link (charger)"),
        ("udp", 14280 + instance, "payload link"),
        ("udp", 13030 + instance, "gimbal link"),
        ("udp", 19450 + instance, "SIH display link"),
    ]


def port_free(proto: str, port: int) -> bool:
    """True if nothing is bound to ``proto`` (``"tcp"``/``"udp"``) port ``port`` here."""
    kind = socket.SOCK_STREAM if proto == "tcp" else socket.SOCK_DGRAM
    with socket.socket(socket.AF_INET, kind) as s:
        if proto == "tcp":
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("0.0.0.0" if proto == "tcp" else "127.0.0.1", port))
        except OSError:
            return False
    return True


@dataclass(frozen=True, slots=True, kw_only=True)
class SitlConfig:
    """What :class:`SitlFleet` starts; validated when built.

    Parameters
    ----------
    autopilot : {"ardupilot", "px4"}
        ArduCopter SITL (``--model quad``) or PX4 SITL with its SIH simulator.
    vehicles : int, default 1
        Number of instances.
    speedup : float, default 1
        ArduPilot ``--speedup``, PX4 ``PX4_SIM_SPEED_FACTOR``; pass the same to
        ``fleet run --speedup``.
    binary : str or None
        The SITL binary (``arducopter``, or PX4's ``build/px4_sitl_default/bin/px4``);
        default :func:`find_binary`.
    defaults : str or None
        ArduPilot's ``copter.parm`` (default :func:`find_copter_parm`).
    first_instance : int, default 0
        Instance number of copter 0 (its ports are offset by it: ArduPilot ``10 I``,
        PX4 ``N``); copter ``k`` is instance ``first_instance + k``, sysid ``instance + 1``.
    home : (lat_deg, lon_deg, alt_amsl_m)
        The FC; copter ``k`` starts ``k * spacing_m`` east of it.
    spacing_m : float, default 5
        Distance between neighbouring homes (within the charger's radius for small fleets
        is not required: each copter charges at its own home).
    soh_min, soh_max : float, default 0.5 and 1
        Hidden SoH ~ U(soh_min, soh_max) from ``seed`` (as ``fleet sim``).
    soh : tuple of float or None
        Explicit SoH per copter.
    seed : int, default 0
        Seeds the SoH draw.
    charger : bool, default True
        Run the ground charger (and, for PX4, the battery it emulates).
    charger_radius_m : float, default 25
        A landed, disarmed copter this close to its home charges.
    initial_soc_percent : float, default 100
        Charge at launch.
    hover_current_a : float
        ArduPilot: the copter's hover current, for ``BATT_CAPACITY``.
    critical_soc_percent : float, default 2
        ArduPilot: ``BATT_CRT_MAH`` at this SoC with ``BATT_FS_CRT_ACT 1`` (LAND); 0: off.
    params : mapping of str to float
        More parameters for every instance (applied at boot).
    workdir : str or None
        Where the instances' directories go (default: a temporary directory, removed).
    energy : EnergyParams
        The paper's constants.
    boot_timeout_s : float, default 120
        Wall seconds for each instance's first heartbeat.
    stop_timeout_s : float, default 10
        Wall seconds between SIGTERM and SIGKILL.
    """

    autopilot: str = "ardupilot"
    vehicles: int = 1
    speedup: float = 1.0
    binary: str | None = None
    defaults: str | None = None
    first_instance: int = 0
    home: tuple[float, float, float] = DEFAULT_HOME
    home_yaw_deg: float = 0.0
    spacing_m: float = 5.0
    soh_min: float = 0.5
    soh_max: float = 1.0
    soh: tuple[float, ...] | None = None
    seed: int = 0
    charger: bool = True
    charger_radius_m: float = 25.0
    initial_soc_percent: float = 100.0
    hover_current_a: float = ARDUPILOT_HOVER_CURRENT_A
    critical_soc_percent: float = 2.0
    params: Mapping[str, float] = field(default_factory=dict)
    workdir: str | None = None
    energy: EnergyParams = DEFAULT_PARAMS
    boot_timeout_s: float = 120.0
    stop_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if self.autopilot not in AUTOPILOTS:
            raise ConfigError(f"autopilot must be one of {AUTOPILOTS}, got {self.autopilot!r}")
        if isinstance(self.vehicles, bool) or not isinstance(self.vehicles, int):
            raise ConfigError(f"vehicles must be an int, got {self.vehicles!r}")
        if not 1 <= self.vehicles <= 200:
            raise ConfigError(f"vehicles must be in [1, 200], got {self.vehicles!r}")
        if isinstance(self.first_instance, bool) or not isinstance(self.first_instance, int):
            raise ConfigError(f"first_instance must be an int, got {self.first_instance!r}")
        last = self.first_instance + self.vehicles - 1
        if self.first_instance < 0 or (self.autopilot == "px4" and last > 9):
            raise ConfigError(
                f"instances {self.first_instance}..{last} out of range (PX4 SITL gives each of "
                "instances 0-9 its own offboard port 14540 + N)"
            )
        if self.autopilot == "ardupilot" and 5760 + 10 * last + 3 > 65535:
            raise ConfigError(f"instance {last} has no TCP ports (5760 + 10 I > 65535)")
        for name in ("speedup", "spacing_m", "charger_radius_m", "hover_current_a",
                     "boot_timeout_s", "stop_timeout_s"):  # fmt: skip
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"{name} must be a number, got {value!r}")
            if not (math.isfinite(value) and (value > 0 or (name == "spacing_m" and value == 0))):
                raise ConfigError(f"{name} must be finite and > 0, got {value!r}")
        if not 0.0 < self.soh_min <= self.soh_max <= 1.0:
            got = (self.soh_min, self.soh_max)
            raise ConfigError(f"SoH range must satisfy 0 < min <= max <= 1, got {got!r}")
        if self.soh is not None and (
            len(self.soh) != self.vehicles or not all(0.0 < s <= 1.0 for s in self.soh)
        ):
            raise ConfigError(f"soh must list {self.vehicles} values in (0, 1], got {self.soh!r}")
        if not 0.0 <= self.initial_soc_percent <= 100.0:
            raise ConfigError(
                f"initial_soc_percent must be in [0, 100], got {self.initial_soc_percent!r}"
            )
        if not 0.0 <= self.critical_soc_percent < 100.0:
            raise ConfigError(
                f"critical_soc_percent must be in [0, 100), got {self.critical_soc_percent!r}"
            )
        lat, lon, alt = self.home
        if not (-90 <= lat <= 90 and -180 <= lon <= 180 and math.isfinite(alt)):
            raise ConfigError(f"home must be (lat, lon, alt_amsl_m), got {self.home!r}")
        for name, value in self.params.items():
            if not (isinstance(name, str) and name.isidentifier() and name.upper() == name):
                raise ConfigError(f"parameter names are upper-case identifiers, got {name!r}")
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise ConfigError(f"parameter {name} must be a finite number, got {value!r}")

    def sohs(self) -> tuple[float, ...]:
        """Each copter's hidden SoH (the draw of ``fleet sim`` with the same seed)."""
        if self.soh is not None:
            return tuple(float(s) for s in self.soh)
        sim = SimConfig(
            uavs=self.vehicles, seed=self.seed, soh_min=self.soh_min, soh_max=self.soh_max
        )
        return tuple(float(s) for s in fleet_soh(sim))

    def capacity_mah(self, soh: float) -> float:
        """ArduPilot ``BATT_CAPACITY``: hover endurance at ``hover_current_a`` equals the
        paper's, ``energy.endurance_s(0, soh)`` (2410.9 s x SoH with Table 1)."""
        return self.hover_current_a * float(endurance_s(0.0, soh, params=self.energy)) / 3.6


@dataclass(frozen=True, slots=True, kw_only=True)
class SitlInstance:
    """One started copter."""

    index: int
    instance: int
    sysid: int
    soh: float
    home: tuple[float, float, float]
    url: str  #: the agent's link (``fleet run --connect``)
    charger_url: str  #: the charger's own link
    workdir: str
    params: Mapping[str, float]
    pid: int


class SitlFleet:
    """N SITL instances as one async context manager (see the module docstring).

    Attributes
    ----------
    instances : list of SitlInstance
        What was started, in copter order.
    urls : tuple of str
        The agents' links, in copter order.
    charger : Charger or None
        The running ground charger.
    """

    def __init__(self, config: SitlConfig) -> None:
        if not isinstance(config, SitlConfig):
            raise TypeError(f"config must be a SitlConfig, got {config!r}")
        self.config = config
        self.instances: list[SitlInstance] = []
        self.charger: Charger | None = None
        self._procs: list[subprocess.Popen[bytes]] = []
        self._logs: list[Path] = []
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self._stack: contextlib.AsyncExitStack | None = None
        #: the end of each instance's log when starting failed
        self.failure_logs: list[str] = []

    @property
    def urls(self) -> tuple[str, ...]:
        """What ``fleet run --connect`` takes, in copter order."""
        return tuple(i.url for i in self.instances)

    def __repr__(self) -> str:
        c = self.config
        return f"SitlFleet({c.autopilot}, {len(self.instances)}/{c.vehicles} running)"

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> SitlFleet:
        c = self.config
        binary = find_binary(c.autopilot, c.binary)
        if binary is None:
            where = c.binary or f"${_ENV[c.autopilot]} or {_EXE[c.autopilot]} on PATH"
            raise SitlError(f"no {c.autopilot} SITL binary ({where}): see examples/sitl_*.md")
        defaults = None
        if c.autopilot == "ardupilot":
            defaults = find_copter_parm(binary, c.defaults)
            if defaults is None:
                raise SitlError(
                    f"found {binary} but not copter.parm: give defaults= or set "
                    f"ARDUCOPTER_DEFAULTS to ArduPilot's {_COPTER_PARM}"
                )
        self._check_ports()
        if c.workdir is None:
            self._tmp = tempfile.TemporaryDirectory(prefix=f"sitl-{c.autopilot}-")
            root = Path(self._tmp.name)
        else:
            root = Path(c.workdir)
            root.mkdir(parents=True, exist_ok=True)
        try:
            for k, soh in enumerate(c.sohs()):
                self.instances.append(self._start(k, soh, binary, defaults, root))
            for k in range(c.vehicles):
                await self._wait_listening(k)
            self._stack = contextlib.AsyncExitStack()
            await self._stack.__aenter__()
            if c.charger:
                self.charger = await self._stack.enter_async_context(
                    Charger(
                        [self._charged(inst) for inst in self.instances],
                        energy=c.energy,
                        radius_m=c.charger_radius_m,
                        speedup=c.speedup,
                    )
                )
                for k in range(c.vehicles):
                    await self._wait_heartbeat(k)
                if c.autopilot == "ardupilot" and c.initial_soc_percent < 100.0:
                    await self._set_initial_soc()
        except BaseException as exc:
            await self._shutdown(show_logs=True)
            if isinstance(exc, Exception):
                for text in self.failure_logs:
                    exc.add_note(text)
            raise
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self._shutdown(show_logs=False)

    async def _shutdown(self, *, show_logs: bool) -> None:
        if self._stack is not None:
            with contextlib.suppress(Exception):
                await self._stack.__aexit__(None, None, None)
            self._stack = None
            self.charger = None
        await asyncio.to_thread(self._stop_all)
        if show_logs:
            for k, path in enumerate(self._logs):
                self.failure_logs.append(f"--- copter {k}: {path}\n{_tail(path)}")
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    # ------------------------------------------------------------------ pieces

    def _check_ports(self) -> None:
        c = self.config
        taken = []
        for k in range(c.vehicles):
            inst = c.first_instance + k
            for proto, port, what in ports_of(c.autopilot, inst):
                if not port_free(proto, port):
                    taken.append(f"{proto.upper()} {port} ({what} of instance {inst})")
        if taken:
            raise SitlError(
                "ports already in use: " + ", ".join(taken) + "; another SITL or GCS is running "
                "there: stop it or choose other instances (first_instance / --first-instance)"
            )

    def _homes(self, k: int) -> tuple[float, float, float]:
        c = self.config
        lat, lon = offset_latlon(c.home[0], c.home[1], 0.0, k * c.spacing_m)
        return (lat, lon, c.home[2])

    def _params(self, soh: float) -> dict[str, float]:
        c = self.config
        if c.autopilot == "ardupilot":
            cap = c.capacity_mah(soh)
            params: dict[str, float] = {"BATT_CAPACITY": round(cap), "FS_GCS_ENABLE": 0}
            if c.critical_soc_percent > 0:
                params["BATT_CRT_MAH"] = round(cap * c.critical_soc_percent / 100.0)
                params["BATT_FS_CRT_ACT"] = 1  # LAND
        else:
            params = {"SIM_BAT_ENABLE": 0 if c.charger else 1}
            if not c.charger:  # PX4's own simulated battery, at the paper's endurance
                params["SIM_BAT_DRAIN"] = round(float(endurance_s(0.0, soh, params=c.energy)))
                params["SIM_BAT_MIN_PCT"] = 0
        params.update(c.params)
        return params

    def _start(
        self, k: int, soh: float, binary: str, defaults: Path | None, root: Path
    ) -> SitlInstance:
        c = self.config
        inst = c.first_instance + k
        home = self._homes(k)
        params = self._params(soh)
        cwd = root / f"{c.autopilot}{inst}"
        cwd.mkdir(parents=True, exist_ok=True)
        log_path = cwd / f"{c.autopilot}.log"
        env = dict(os.environ)
        if c.autopilot == "ardupilot":
            extra = cwd / "fleet.parm"
            extra.write_text("".join(f"{n} {v:g}\n" for n, v in params.items()))
            cmd = [
                binary, "--model", "quad", "--speedup", f"{c.speedup:g}",
                "--defaults", f"{defaults},{extra}", f"-I{inst}", "--sysid", str(inst + 1),
                "-w", "--serial0", "tcp:0",
                "--home", f"{home[0]:.7f},{home[1]:.7f},{home[2]:g},{c.home_yaw_deg:g}",
            ]  # fmt: skip
            url = f"tcp:127.0.0.1:{5760 + 10 * inst}"
            charger_url = f"tcp:127.0.0.1:{5762 + 10 * inst}"
        else:
            env.update(
                PX4_SIM_MODEL="sihsim_quadx",
                PX4_SIMULATOR="sihsim",
                PX4_SIM_SPEED_FACTOR=f"{c.speedup:g}",
                PX4_HOME_LAT=f"{home[0]:.7f}",
                PX4_HOME_LON=f"{home[1]:.7f}",
                PX4_HOME_ALT=f"{home[2]:g}",
            )
            env.update({f"PX4_PARAM_{n}": f"{v:g}" for n, v in params.items()})
            cmd = [binary, "-d", "-i", str(inst)]
            url = f"udpin:127.0.0.1:{14540 + inst}"
            charger_url = f"udpout:127.0.0.1:{18570 + inst}"
        with log_path.open("wb") as log_file:
            proc = subprocess.Popen(
                cmd,
                cwd=cwd,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=log_file,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own process group, we stay its parent
            )
        self._procs.append(proc)
        self._logs.append(log_path)
        return SitlInstance(
            index=k,
            instance=inst,
            sysid=inst + 1,
            soh=soh,
            home=home,
            url=url,
            charger_url=charger_url,
            workdir=str(cwd),
            params=params,
            pid=proc.pid,
        )

    def _charged(self, inst: SitlInstance) -> ChargedVehicle:
        c = self.config
        host, _, port = inst.charger_url.split(":", 1)[1].rpartition(":")
        return ChargedVehicle(
            index=inst.index,
            sysid=inst.sysid,
            autopilot=c.autopilot,
            host=host,
            port=int(port),
            fc_lat_deg=inst.home[0],
            fc_lon_deg=inst.home[1],
            soh=inst.soh,
            capacity_mah=float(inst.params.get("BATT_CAPACITY", 0.0)),
            initial_soc_percent=c.initial_soc_percent,
        )

    def _check_alive(self) -> None:
        for k, p in enumerate(self._procs):
            if p.poll() is not None:
                raise SitlError(
                    f"copter {k} ({self.config.autopilot} pid {p.pid}) exited with {p.returncode}"
                    f"; its log: {self._logs[k]}"
                )

    async def _wait_listening(self, k: int) -> None:
        """Until instance ``k`` binds its ports (TCP SERIAL0 accepts / PX4's GCS port)."""
        c = self.config
        inst = self.instances[k]
        loop = asyncio.get_running_loop()
        deadline = loop.time() + c.boot_timeout_s
        port = int(inst.url.rsplit(":", 1)[1])
        while True:
            self._check_alive()
            if c.autopilot == "ardupilot":
                try:  # SITL serves one client per port: probe and leave at once
                    _, writer = await asyncio.open_connection("127.0.0.1", port)
                except OSError:
                    pass
                else:
                    writer.close()
                    with contextlib.suppress(OSError):
                        await writer.wait_closed()
                    return
            elif not port_free("udp", 18570 + inst.instance):
                return
            if loop.time() > deadline:
                raise SitlError(f"copter {k}: nothing listens after {c.boot_timeout_s:g} s")
            await asyncio.sleep(0.2)

    async def _wait_heartbeat(self, k: int) -> None:
        assert self.charger is not None
        c = self.config
        loop = asyncio.get_running_loop()
        deadline = loop.time() + c.boot_timeout_s
        while self.charger.status[k].armed is None:
            self._check_alive()
            if loop.time() > deadline:
                raise SitlError(f"copter {k}: no HEARTBEAT after {c.boot_timeout_s:g} s")
            await asyncio.sleep(0.1)

    async def _set_initial_soc(self) -> None:
        """ArduPilot starts at 100 %: MAV_CMD_BATTERY_RESET to ``initial_soc_percent``."""
        assert self.charger is not None
        for k in range(len(self.instances)):
            await self.charger.reset_soc(k, self.config.initial_soc_percent)

    def _stop_all(self) -> None:
        for p in self._procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        for p in self._procs:
            try:
                p.wait(self.config.stop_timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        self._procs.clear()

    def returncodes(self) -> list[int | None]:
        """Exit status of each instance still tracked (None: running)."""
        return [p.poll() for p in self._procs]


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"
