"""The MAVLink implementation of the Vehicle seam, on pymavlink's codec and asyncio sockets.

Two layers:

- :class:`MavlinkLink` is one transport (``udpin:HOST:PORT``, ``udpout:HOST:PORT`` or
  ``tcp:HOST:PORT``) carrying any number of vehicles, told apart by system id. It parses
  every frame once, sends our GCS HEARTBEAT at 1 Hz (wall) and signs outgoing frames when
  given a MAVLink 2 key. It is an async context manager owning one TaskGroup.
- :class:`MavlinkVehicle` is one vehicle on a link, implementing
  :class:`fleet_controller.core.vehicle.Vehicle`: an autopilot profile picked from
  HEARTBEAT.autopilot (``_mavlink_profiles``), commands with retries until COMMAND_ACK,
  readiness checks, stream requests and telemetry iterators.

Usage::

    async with MavlinkLink("udpin:127.0.0.1:14540") as link:
        async with await link.vehicle(sysid=1) as vehicle:
            await vehicle.wait_ready()
            await vehicle.arm()
            await vehicle.takeoff(20.0)

    # or one vehicle with its own link (e.g. ArduPilot SITL SERIAL0):
    async with MavlinkVehicle.from_url("tcp:127.0.0.1:5760") as vehicle:
        ...

Only pymavlink's ``MAVLink`` encoder/parser objects are used (never ``mavutil.mavfile``),
so nothing blocks the event loop. Errors are :class:`~fleet_controller.LinkError`,
:class:`~fleet_controller.LinkTimeout` and :class:`~fleet_controller.CommandRejected`;
OSErrors are translated at the edge.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import hmac
import logging
import math
import os
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import IO, Any, ClassVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from fleet_controller.core.errors import (
    CommandRejected,
    ConfigError,
    LinkError,
    LinkTimeout,
)
from fleet_controller.core.vehicle import (
    BatterySample,
    LandedState,
    PositionSample,
    VehicleStatus,
    Waypoint,
)
from fleet_controller.transports.mavlink.duplicates import DuplicateWatch
from fleet_controller.transports.mavlink.profiles import (
    PROFILES,
    AutopilotProfile,
    profile_for,
)
from fleet_controller.transports.mavlink.signing import (
    TICKS_PER_S,
    SigningTimestamps,
    wall_ticks,
)
from fleet_controller.transports.mission_plan import (
    MissionLegs,
    MissionPlan,
    current_after_reached,
    leg_seq,
    plan_mission,
)
from fleet_controller.transports.udp import open_udp
from fleet_controller.transports.vehicle_base import (
    BackgroundTasks,
    TelemetryState,
    VehicleTime,
    command_rejected,
)

__all__ = [
    "PROFILES",
    "AutopilotProfile",
    "LinkConfig",
    "MavlinkLink",
    "MavlinkVehicle",
    "TlogWriter",
    "VehicleConfig",
    "parse_url",
]

log = logging.getLogger("fleet_controller.transports.mavlink")

# MAVLink constants, from pymavlink's dialect (common.xml via ardupilotmega.xml)
M = mavlink2
MAV_TYPE_GCS = M.MAV_TYPE_GCS
MAV_AUTOPILOT_INVALID = M.MAV_AUTOPILOT_INVALID
MAV_STATE_ACTIVE = M.MAV_STATE_ACTIVE
MAV_STATE_CRITICAL = M.MAV_STATE_CRITICAL
MAV_STATE_EMERGENCY = M.MAV_STATE_EMERGENCY
MAV_RESULT_ACCEPTED = M.MAV_RESULT_ACCEPTED
MAV_RESULT_TEMPORARILY_REJECTED = M.MAV_RESULT_TEMPORARILY_REJECTED
MAV_RESULT_IN_PROGRESS = M.MAV_RESULT_IN_PROGRESS
MAV_PARAM_TYPE_REAL32 = M.MAV_PARAM_TYPE_REAL32
MAV_SYS_STATUS_PREARM_CHECK = M.MAV_SYS_STATUS_PREARM_CHECK
EKF_POS_HORIZ_ABS = M.EKF_POS_HORIZ_ABS
EKF_CONST_POS_MODE = M.EKF_CONST_POS_MODE
EKF_PRED_POS_HORIZ_ABS = M.EKF_PRED_POS_HORIZ_ABS

CMD_NAV_RETURN_TO_LAUNCH = M.MAV_CMD_NAV_RETURN_TO_LAUNCH
CMD_NAV_LAND = M.MAV_CMD_NAV_LAND
CMD_NAV_TAKEOFF = M.MAV_CMD_NAV_TAKEOFF
CMD_DO_SET_MODE = M.MAV_CMD_DO_SET_MODE
CMD_DO_REPOSITION = M.MAV_CMD_DO_REPOSITION
CMD_DO_GRIPPER = M.MAV_CMD_DO_GRIPPER
CMD_COMPONENT_ARM_DISARM = M.MAV_CMD_COMPONENT_ARM_DISARM
CMD_SET_MESSAGE_INTERVAL = M.MAV_CMD_SET_MESSAGE_INTERVAL
#: wall seconds between rounds of stream requests that went unanswered
STREAM_RETRY_S = 1.0
CMD_REQUEST_MESSAGE = M.MAV_CMD_REQUEST_MESSAGE
CMD_DO_SET_MISSION_CURRENT = M.MAV_CMD_DO_SET_MISSION_CURRENT
MSG_MISSION_CURRENT = M.MAVLINK_MSG_ID_MISSION_CURRENT
MAV_MISSION_ACCEPTED = M.MAV_MISSION_ACCEPTED
#: command id -> name without ``MAV_CMD_`` (in errors and logs)
COMMAND_NAMES = {
    c: M.enums["MAV_CMD"][c].name.removeprefix("MAV_CMD_")
    for c in (
        CMD_NAV_RETURN_TO_LAUNCH,
        CMD_NAV_LAND,
        CMD_NAV_TAKEOFF,
        CMD_DO_SET_MODE,
        CMD_DO_REPOSITION,
        CMD_DO_GRIPPER,
        CMD_COMPONENT_ARM_DISARM,
        CMD_SET_MESSAGE_INTERVAL,
        CMD_REQUEST_MESSAGE,
        CMD_DO_SET_MISSION_CURRENT,
    )
}

MSG_HEARTBEAT = M.MAVLINK_MSG_ID_HEARTBEAT
MSG_SYS_STATUS = M.MAVLINK_MSG_ID_SYS_STATUS
MSG_SYSTEM_TIME = M.MAVLINK_MSG_ID_SYSTEM_TIME
MSG_GLOBAL_POSITION_INT = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_BATTERY_STATUS = M.MAVLINK_MSG_ID_BATTERY_STATUS
MSG_HOME_POSITION = M.MAVLINK_MSG_ID_HOME_POSITION
MSG_EXTENDED_SYS_STATE = M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
MSG_NAMED_VALUE_FLOAT = M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT

#: ``set_telemetry_rate`` kinds -> message ids.
TELEMETRY_KINDS: dict[str, tuple[int, ...]] = {
    "battery": (MSG_BATTERY_STATUS, MSG_NAMED_VALUE_FLOAT),
    "position": (MSG_GLOBAL_POSITION_INT,),
    "status": (MSG_EXTENDED_SYS_STATE, MSG_SYS_STATUS),
    "system_time": (MSG_SYSTEM_TIME,),
}

_LANDED = {
    M.MAV_LANDED_STATE_ON_GROUND: LandedState.ON_GROUND,
    M.MAV_LANDED_STATE_IN_AIR: LandedState.IN_AIR,
    M.MAV_LANDED_STATE_TAKEOFF: LandedState.TAKEOFF,
    M.MAV_LANDED_STATE_LANDING: LandedState.LANDING,
}
_PAYLOAD_PARAM = "SIM_PAYLOAD_KG"
_CLOSED = -1  # queued to a waiting command when the vehicle closes
_STILL_IN_PROGRESS = -2


async def _get_until(
    queue: asyncio.Queue[int], until: float, loop: asyncio.AbstractEventLoop
) -> int | None:
    """The next item of ``queue`` before loop time ``until``, None if none came."""
    remaining = until - loop.time()
    if not queue.empty():
        return queue.get_nowait()
    if remaining <= 0:
        return None
    try:
        async with asyncio.timeout(remaining):
            return await queue.get()
    except TimeoutError:
        return None


def _drain(queue: asyncio.Queue[int]) -> None:
    while not queue.empty():
        if queue.get_nowait() == _CLOSED:
            queue.put_nowait(_CLOSED)
            return


_AIRBORNE = frozenset({LandedState.IN_AIR, LandedState.TAKEOFF, LandedState.LANDING})


def _check(name: str, ok: bool, value: object) -> None:
    if not ok:
        raise ConfigError(f"{name} is invalid: {value!r}")


# ---------------------------------------------------------------------------- configuration


@dataclass(frozen=True, slots=True, kw_only=True)
class LinkConfig:
    """How a :class:`MavlinkLink` presents itself.

    Parameters
    ----------
    source_system, source_component : int, default 255 and 190
        Our ids (QGroundControl's; 190 = MAV_COMP_ID_MISSIONPLANNER).
    heartbeat_period_s : float, default 1
        Wall seconds between our GCS HEARTBEATs (vehicles' GCS failsafes watch them).
    signing_key : bytes or None
        32-byte MAVLink 2 key: outgoing frames are signed and incoming signatures checked
        (unsigned, badly signed and replayed frames are dropped and counted in
        :attr:`MavlinkLink.signing_rejects`).
    signing_link_id : int, default 0
        Link id put in our signatures.
    signing_state_path : str or None
        File keeping the outgoing signing timestamp across restarts
        (:class:`~fleet_controller.transports.mavlink.signing.SigningTimestamps`).
    allow_unsigned : bool, default False
        With a key, still accept unsigned incoming frames (badly signed ones never are).
    tcp_reconnect_s : float, default 1
        Wall seconds between reconnection attempts after a TCP link drops.
    tlog_path : str or None
        Record every frame this link sends and accepts to this .tlog (MAVProxy format);
        links of one process given the same path share one file.
    speedup : float, default 1
        Sim seconds per wall second of the vehicles behind the link (1 for real
        autopilots): command retries in flight and the telemetry sanity checks scale
        with it.
    """

    source_system: int = 255
    source_component: int = 190
    heartbeat_period_s: float = 1.0
    signing_key: bytes | None = field(default=None, repr=False)
    signing_link_id: int = 0
    signing_state_path: str | None = None
    allow_unsigned: bool = False
    tcp_reconnect_s: float = 1.0
    tlog_path: str | None = None
    speedup: float = 1.0

    def __post_init__(self) -> None:
        _check("source_system", 1 <= self.source_system <= 255, self.source_system)
        _check("source_component", 0 <= self.source_component <= 255, self.source_component)
        _check("heartbeat_period_s", 0 < self.heartbeat_period_s <= 5, self.heartbeat_period_s)
        _check(
            "signing_key",
            self.signing_key is None
            or (isinstance(self.signing_key, bytes) and len(self.signing_key) == 32),
            self.signing_key,
        )
        _check("signing_link_id", 0 <= self.signing_link_id <= 255, self.signing_link_id)
        _check("tcp_reconnect_s", self.tcp_reconnect_s > 0, self.tcp_reconnect_s)
        _check(
            "speedup",
            isinstance(self.speedup, int | float) and math.isfinite(self.speedup)
            and self.speedup > 0,
            self.speedup,
        )  # fmt: skip


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleConfig:
    """How a :class:`MavlinkVehicle` talks to its vehicle (wall seconds unless ``_sim_``).

    Parameters
    ----------
    command_timeout_s : float, default 0.5
        Wait for a COMMAND_ACK (or PARAM_VALUE) before sending again (on the ground).
    command_tries : int, default 5
        Sends per command on the ground before :class:`~fleet_controller.LinkTimeout`.
    airborne_command_timeout_sim_s : float, default 0.5
        In the air, the wait per try in *sim* seconds (divided by the link's speedup, so a
        lost ACK at 300x costs as little hovering as at 1x), but at least
        ``min_command_timeout_s`` and at most ``command_timeout_s`` wall seconds.
    min_command_timeout_s : float, default 0.02
        Wall-clock floor of a try (a round trip must fit; a late ACK only costs a
        duplicate, which autopilots take idempotently).
    airborne_command_tries : int, default 20
        Sends per command in the air, and at least as many as fill
        ``airborne_deadline_s`` (a NAV_LAND that never gets through empties the battery:
        keep trying, at the faster pace).
    airborne_deadline_s : float, default 2
        Wall-clock floor of the time a command is retried in the air.
    in_progress_timeout_s : float, default 30
        After a COMMAND_ACK IN_PROGRESS, how long to wait for the final result (no resend).
    heartbeat_timeout_s : float, default 3
        ``status.connected`` turns False after this long without a HEARTBEAT (MAVSDK's 3 s).
    connect_timeout_s : float, default 10
        How long ``__aenter__`` waits for the first HEARTBEAT.
    home_request_period_s : float, default 2
        REQUEST_MESSAGE(HOME_POSITION) is repeated this often until home is known.
    position_rate_hz, battery_rate_hz, status_rate_hz : float, default 5, 2 and 1
        Stream rates requested with SET_MESSAGE_INTERVAL (0 leaves the vehicle's default).
        Position and battery rates are raised with the link's speedup towards one sample
        per 30 sim s (up to ``fast_rate_hz``), so an agent at 300x does not learn of an
        arrival or a threshold minutes of sim time late.
    fast_rate_hz : float, default 10
        Cap of that raise (wall Hz).
    request_streams : bool, default True
        Send the stream requests at start and after every reconnection.
    max_time_jump_sim_s : float, default 60
        A telemetry sample whose vehicle time is further ahead of the expected vehicle time
        (latest + elapsed wall time x 2 x speedup), or further behind the latest one, is
        rejected (``rejected_samples["time_jump"]`` / ``["time_backwards"]``).
    timeline_switch_samples : int, default 5
        That many consecutive, mutually consistent rejected samples with no good sample in
        between are a new timeline (a reboot): it is adopted, vehicle time stays monotonic.
    soc_rise_tolerance_percent : float, default 2
        In the air, a battery sample more than this above the latest one is rejected
        (``rejected_samples["soc_rise_in_air"]``).
    """

    command_timeout_s: float = 0.5
    command_tries: int = 5
    airborne_command_timeout_sim_s: float = 0.5
    min_command_timeout_s: float = 0.02
    airborne_command_tries: int = 20
    airborne_deadline_s: float = 2.0
    in_progress_timeout_s: float = 30.0
    heartbeat_timeout_s: float = 3.0
    connect_timeout_s: float = 10.0
    home_request_period_s: float = 2.0
    position_rate_hz: float = 5.0
    battery_rate_hz: float = 2.0
    status_rate_hz: float = 1.0
    fast_rate_hz: float = 10.0
    request_streams: bool = True
    max_time_jump_sim_s: float = 60.0
    timeline_switch_samples: int = 5
    soc_rise_tolerance_percent: float = 2.0

    def __post_init__(self) -> None:
        _check("command_timeout_s", self.command_timeout_s > 0, self.command_timeout_s)
        _check("command_tries", self.command_tries >= 1, self.command_tries)
        for name in (
            "airborne_command_timeout_sim_s",
            "min_command_timeout_s",
            "airborne_deadline_s",
            "in_progress_timeout_s",
            "max_time_jump_sim_s",
            "soc_rise_tolerance_percent",
        ):
            value = getattr(self, name)
            _check(name, math.isfinite(value) and value > 0, value)
        _check("airborne_command_tries", self.airborne_command_tries >= 1,
               self.airborne_command_tries)  # fmt: skip
        _check("timeline_switch_samples", self.timeline_switch_samples >= 2,
               self.timeline_switch_samples)  # fmt: skip
        _check("heartbeat_timeout_s", self.heartbeat_timeout_s > 0, self.heartbeat_timeout_s)
        _check("connect_timeout_s", self.connect_timeout_s > 0, self.connect_timeout_s)
        _check("home_request_period_s", self.home_request_period_s > 0, self.home_request_period_s)
        for name in ("position_rate_hz", "battery_rate_hz", "status_rate_hz"):
            value = getattr(self, name)
            _check(name, math.isfinite(value) and value >= 0, value)


# ---------------------------------------------------------------------------- URLs


def parse_url(url: str) -> tuple[str, str, int]:
    """``(scheme, host, port)`` of a link URL; raises ConfigError.

    Accepted: ``udpin:HOST:PORT`` (listen; ``udp:`` is an alias, as in pymavlink),
    ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` (client; ``tcpout:`` is an alias). The
    MAVSDK spelling with ``://`` is accepted too.
    """
    scheme, sep, rest = url.partition(":")
    rest = rest.removeprefix("//")
    host, sep2, port_s = rest.rpartition(":")
    aliases = {"udp": "udpin", "udpin": "udpin", "udpout": "udpout", "tcp": "tcp", "tcpout": "tcp"}
    if not sep or not sep2 or scheme not in aliases or not port_s.isdigit():
        raise ConfigError(f"link URL must look like udpin:HOST:PORT, got {url!r}")
    port = int(port_s)
    if not 0 <= port <= 65535 or (port == 0 and aliases[scheme] != "udpin"):
        raise ConfigError(f"link URL port out of range: {url!r}")
    return aliases[scheme], host or "0.0.0.0", port


# ---------------------------------------------------------------------------- the link


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, link: MavlinkLink) -> None:
        self._link = link

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._link._feed(data, addr, datagram=True)

    def error_received(self, exc: Exception) -> None:
        pass  # ICMP port unreachable while the far end is not up yet: keep going


class _Stream(asyncio.Protocol):
    def __init__(self, link: MavlinkLink) -> None:
        self._link = link

    def data_received(self, data: bytes) -> None:
        self._link._feed(data, None, datagram=False)

    def connection_lost(self, exc: Exception | None) -> None:
        self._link._stream_lost(self)


@dataclass(slots=True)
class _Seen:
    """What the link knows about one system id."""

    compid: int
    autopilot: int
    mav_type: int
    addr: tuple[str, int] | None
    heartbeat: Any = None  # the latest HEARTBEAT of its autopilot component
    heartbeat_s: float = -math.inf  # when it came (monotonic)


_PROMPT_PERIOD_S = 0.2  # REQUEST_MESSAGE(HEARTBEAT) at most this often per unknown sysid
MAV_COMP_AUTOPILOT1 = M.MAV_COMP_ID_AUTOPILOT1
_NEW_STREAM_WINDOW_TICKS = 60 * TICKS_PER_S  # MAVLink's rule: a new stream <= 1 min old


class _ClockedSigning(mavlink2.MAVLinkSigning):  # type: ignore[misc]
    """pymavlink signing state whose ``timestamp`` comes from a :class:`SigningTimestamps`.

    pymavlink reads ``signing.timestamp`` into each frame and then adds 1; here the read
    gives ``max(last used + 1, wall clock)`` and the write records the use (and persists
    a high-water mark), so outgoing timestamps never fall behind the wall clock.
    """

    def __init__(self, stamps: SigningTimestamps) -> None:
        self._stamps = stamps
        super().__init__()

    @property  # type: ignore[override]
    def timestamp(self) -> int:
        return self._stamps.current()

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        if value > 0:
            self._stamps.used(value - 1)  # pymavlink writes "used + 1" back


class _SignedParser(mavlink2.MAVLink):  # type: ignore[misc]
    """pymavlink's parser with a signature check that verifies the signature *first*.

    Work-round: pymavlink's ``check_signature`` stores a frame's timestamp as the stream's
    latest before it compares the signature, so one badly signed frame with a far-future
    timestamp makes every later genuine frame of that (link, sysid, compid) stream look
    like a replay, locking the real sender out. Here a frame moves its stream's timestamp
    only once its signature is proven. A new stream must not be older than a minute before
    this parser started (MAVLink's rule), so frames captured before a restart are refused.
    """

    def __init__(self) -> None:
        super().__init__(None)
        self.oldest_new_stream_ticks = wall_ticks() - _NEW_STREAM_WINDOW_TICKS
        self.rejects: Counter[str] = Counter()
        self._signature_failed = False

    def check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        key = self.signing.secret_key
        assert key is not None
        expected = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            self.rejects["bad_signature"] += 1
            self._signature_failed = True
            return False
        stamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream = (msgbuf[-13], src_system, src_component)
        latest = self.signing.stream_timestamps.get(stream)
        if stamp <= (self.oldest_new_stream_ticks - 1 if latest is None else latest):
            self.rejects["replayed"] += 1
            self._signature_failed = True
            return False
        self.signing.stream_timestamps[stream] = stamp
        return True

    def unsigned_allowed(self, allow: bool) -> Callable[[Any, int], bool]:
        """The ``allow_unsigned_callback``: counts unsigned frames, never lets a bad one by."""

        def callback(mav: Any, msg_id: int) -> bool:
            if self._signature_failed:  # called after a failed check too: refuse those
                self._signature_failed = False
                return False
            if not allow:
                self.rejects["unsigned"] += 1
            return allow

        return callback


class TlogWriter:
    """A MAVProxy-format .tlog: each record is a big-endian uint64 Unix time (us) + a frame.

    Shared by every link of a process that records to the same path (reference
    counted: :meth:`open` / :meth:`release`); flushed about once a second by the links'
    heartbeat loops and when the last user releases it.
    """

    _open: ClassVar[dict[str, TlogWriter]] = {}

    def __init__(self, path: str) -> None:
        self.path = path
        try:
            self._file: IO[bytes] | None = open(path, "wb")  # noqa: SIM115 - closed in release()
        except OSError as exc:
            raise LinkError(f"cannot write tlog {path!r}: {exc.strerror}") from None
        self._users = 0
        self.frames = 0

    @classmethod
    def open(cls, path: str) -> TlogWriter:
        """The shared writer for ``path`` (created, truncating the file, on first use)."""
        key = os.path.abspath(path)
        writer = cls._open.get(key)
        if writer is None:
            writer = cls._open[key] = cls(path)
        writer._users += 1
        return writer

    def write(self, frame: bytes | bytearray) -> None:
        """Append one frame stamped with the current wall-clock time."""
        if self._file is not None:
            self._file.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(frame))
            self.frames += 1

    def flush(self) -> None:
        """Push buffered records to the file."""
        if self._file is not None:
            self._file.flush()

    def release(self) -> None:
        """One user is done; the last one closes the file."""
        self._users -= 1
        if self._users <= 0 and self._file is not None:
            self._file.close()
            self._file = None
            self._open.pop(os.path.abspath(self.path), None)


class MavlinkLink:
    """One MAVLink transport carrying one or more vehicles (an async context manager).

    Parameters
    ----------
    url : str
        ``udpin:HOST:PORT`` (listen; replies go to the address each sysid speaks from),
        ``udpout:HOST:PORT`` or ``tcp:HOST:PORT`` (client, e.g. ArduPilot SITL SERIAL0).
    config : LinkConfig
        Our ids, heartbeat period, signing, tlog, speedup.
    sock : socket.socket or None
        For ``udpin``: an already bound UDP socket to use (e.g. one of a reserved port
        block, so nothing can take the port in between); the link closes it.
    """

    def __init__(
        self, url: str, config: LinkConfig | None = None, *, sock: socket.socket | None = None
    ) -> None:
        self.url = url
        self._sock = sock
        self._scheme, self._host, self._port = parse_url(url)
        self.config = config if config is not None else LinkConfig()
        c = self.config
        self.mav = mavlink2.MAVLink(
            None, srcSystem=c.source_system, srcComponent=c.source_component
        )
        self._parser = _SignedParser()
        self._parser.robust_parsing = True
        if c.signing_key is not None:
            self.mav.signing = _ClockedSigning(SigningTimestamps.shared(c.signing_state_path))
            self.mav.signing.secret_key = c.signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = c.signing_link_id
            self._parser.signing.secret_key = c.signing_key
            self._parser.signing.allow_unsigned_callback = self._parser.unsigned_allowed(
                c.allow_unsigned
            )
        self._tlog: TlogWriter | None = None
        self._warned_duplicate: set[int] = set()
        self.duplicate_sysids: set[int] = set()
        self._transport: asyncio.BaseTransport | None = None
        self._stream: _Stream | None = None
        self._stream_down = asyncio.Event()
        self._seen: dict[int, _Seen] = {}
        self._new_vehicle = asyncio.Event()
        self._claimed: set[int] = set()
        self._duplicates = DuplicateWatch()
        self._waiting = 0  # wait_sysid() calls in progress
        self._prompted: dict[int, float] = {}  # sysid -> when its HEARTBEAT was asked for
        self._handlers: dict[int, Callable[[Any], None]] = {}
        self._loops = BackgroundTasks()
        self._closed = False
        self.rx_frames = 0
        self.rx_bad = 0
        self.tx_frames = 0

    def __repr__(self) -> str:
        return f"MavlinkLink({self.url!r}, vehicles={sorted(self._seen)})"

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> MavlinkLink:
        if self.config.tlog_path is not None:
            self._tlog = TlogWriter.open(self.config.tlog_path)
        try:
            await self._open()
        except BaseException:
            self._release_tlog()
            raise
        name = f"mavlink[{self.url}]"
        loops = {f"{name}.heartbeat": self._heartbeat_loop()}
        if self._scheme == "tcp":
            loops[f"{name}.tcp_reconnect"] = self._reconnect_loop()
        await self._loops.start(loops)
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self._closed = True
        try:
            await self._loops.stop(*exc_info)
        finally:
            if self._transport is not None:
                self._transport.close()
                self._transport = None
            self._release_tlog()
            # let the transport's close callbacks run, so no socket outlives the block
            await asyncio.sleep(0)

    def _release_tlog(self) -> None:
        if self._tlog is not None:
            self._tlog.release()
            self._tlog = None

    @property
    def signing_rejects(self) -> dict[str, int]:
        """Incoming frames dropped by signing, by reason (``unsigned``, ``bad_signature``,
        ``replayed``); empty without a key."""
        return dict(self._parser.rejects)

    @property
    def tlog_frames(self) -> int:
        """Frames written to the tlog so far (by every link sharing it)."""
        return 0 if self._tlog is None else self._tlog.frames

    async def _open(self) -> None:
        try:
            # (transports.udp: a backlog is read at once, not one datagram per loop
            # iteration, so a busy loop never lets a vehicle's stream queue up in the kernel)
            if self._scheme == "udpin" and self._sock is not None:
                sock, self._sock = self._sock, None
                self._transport = await open_udp(_Datagrams(self), sock=sock)
            elif self._scheme == "udpin":
                self._transport = await open_udp(
                    _Datagrams(self), local_addr=(self._host, self._port)
                )
            elif self._scheme == "udpout":
                self._transport = await open_udp(
                    _Datagrams(self), remote_addr=(self._host, self._port)
                )
            else:
                await self._connect_tcp()
        except OSError as exc:
            raise LinkError(f"cannot open {self.url}: {exc}") from exc

    async def _connect_tcp(self) -> None:
        loop = asyncio.get_running_loop()
        proto = _Stream(self)
        transport, _ = await loop.create_connection(lambda: proto, self._host, self._port)
        self._parser.buf = bytearray()  # a fresh stream: drop half a frame of the old one
        self._parser.buf_index = 0
        self._stream = proto
        self._transport = transport
        self._stream_down.clear()

    def _stream_lost(self, proto: _Stream) -> None:
        if proto is self._stream:
            self._stream = None
            self._transport = None
            self._stream_down.set()

    async def _reconnect_loop(self) -> None:
        while True:
            await self._stream_down.wait()
            log.warning("%s: TCP connection lost, reconnecting", self.url)
            while not self._closed:
                await asyncio.sleep(self.config.tcp_reconnect_s)
                try:
                    await self._connect_tcp()
                    break
                except OSError as exc:
                    log.debug("%s: reconnect failed: %s", self.url, exc)

    async def _heartbeat_loop(self) -> None:
        period = self.config.heartbeat_period_s
        due = time.monotonic()
        while True:
            self.send(self.mav.heartbeat_encode(MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))
            if self._tlog is not None:
                self._tlog.flush()
            due += period
            await asyncio.sleep(max(0.0, due - time.monotonic()))

    # ------------------------------------------------------------------ discovery

    @property
    def sysids(self) -> list[int]:
        """System ids of the vehicles heard so far."""
        return sorted(self._seen)

    def seen(self, sysid: int) -> _Seen | None:
        """What the link knows of vehicle ``sysid`` (None if unheard)."""
        return self._seen.get(sysid)

    async def discover(self, n: int, *, timeout_s: float = 10.0) -> list[int]:
        """Wait until ``n`` vehicles have sent a HEARTBEAT; their sorted system ids."""
        try:
            async with asyncio.timeout(timeout_s):
                while len(self._seen) < n:
                    self._new_vehicle.clear()
                    await self._new_vehicle.wait()
        except TimeoutError as exc:
            raise LinkTimeout(
                f"found {len(self._seen)} of {n} vehicles (sysids {self.sysids}) on {self.url} "
                f"in {timeout_s:g} s"
            ) from exc
        return self.sysids

    async def wait_sysid(self, sysid: int | None = None, *, timeout_s: float = 10.0) -> int:
        """Wait for a HEARTBEAT from ``sysid`` (None: any vehicle not yet claimed)."""

        def pick() -> int | None:
            if sysid is not None:
                return sysid if sysid in self._seen else None
            free = [s for s in sorted(self._seen) if s not in self._claimed]
            return free[0] if free else None

        self._waiting += 1
        try:
            async with asyncio.timeout(timeout_s):
                while pick() is None:
                    self._new_vehicle.clear()
                    await self._new_vehicle.wait()
        except TimeoutError as exc:
            if sysid is not None:
                raise LinkTimeout(
                    f"{self.url}: no HEARTBEAT from sysid {sysid} in {timeout_s:g} s "
                    f"(heard sysids {self.sysids})"
                ) from exc
            if self._seen:
                raise LinkTimeout(
                    f"{self.url}: no unclaimed vehicle in {timeout_s:g} s (heard sysids "
                    f"{self.sysids}, all claimed)"
                ) from exc
            raise LinkTimeout(
                f"{self.url}: no HEARTBEAT from any vehicle in {timeout_s:g} s"
            ) from exc
        finally:
            self._waiting -= 1
        found = pick()
        assert found is not None
        return found

    async def vehicle(
        self,
        sysid: int | None = None,
        *,
        timeout_s: float = 10.0,
        uav_id: int | None = None,
        config: VehicleConfig | None = None,
        profile: AutopilotProfile | None = None,
    ) -> MavlinkVehicle:
        """A :class:`MavlinkVehicle` for ``sysid`` (None: the first unclaimed one heard).

        Waits up to ``timeout_s`` for its HEARTBEAT. Enter it (``async with``) to use it.
        """
        found = await self.wait_sysid(sysid, timeout_s=timeout_s)
        return MavlinkVehicle(self, sysid=found, uav_id=uav_id, config=config, profile=profile)

    def _attach(self, sysid: int, handler: Callable[[Any], None]) -> None:
        if sysid in self._handlers:
            raise LinkError(f"{self.url}: sysid {sysid} already has a MavlinkVehicle")
        self._handlers[sysid] = handler
        self._claimed.add(sysid)

    def _detach(self, sysid: int) -> None:
        self._handlers.pop(sysid, None)
        self._claimed.discard(sysid)

    # ------------------------------------------------------------------ receive

    def _feed(self, data: bytes, addr: tuple[str, int] | None, *, datagram: bool) -> None:
        parser = self._parser
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed input even when robust
            msgs = []
            self.rx_bad += 1
        if datagram and parser.buf_len():  # a datagram holds whole frames: drop a torn one
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
        for msg in msgs:
            msg_id = msg.get_msgId()
            if msg_id < 0:
                self.rx_bad += 1
                continue
            self.rx_frames += 1
            if self._tlog is not None:
                self._tlog.write(msg.get_msgbuf())
            try:
                self._route(msg, msg_id, addr)
            except Exception:  # a message that breaks a handler must not stop the link
                log.exception("%s: error handling %s", self.url, msg.get_type())

    def _route(self, msg: Any, msg_id: int, addr: tuple[str, int] | None) -> None:
        sysid = msg.get_srcSystem()
        if sysid == self.config.source_system or sysid == 0:
            return
        seen = self._seen.get(sysid)
        if seen is not None and addr is not None:
            seen.addr = addr
        if msg_id == MSG_HEARTBEAT:
            if seen is None and msg.type != MAV_TYPE_GCS and msg.autopilot != MAV_AUTOPILOT_INVALID:
                seen = self._seen[sysid] = _Seen(
                    msg.get_srcComponent(), msg.autopilot, msg.type, addr
                )
                self._new_vehicle.set()
            if seen is not None and msg.get_srcComponent() == seen.compid:
                seen.heartbeat, seen.heartbeat_s = msg, time.monotonic()
                if addr is not None:
                    why = self._duplicates.heartbeat(sysid, addr, seen.heartbeat_s)
                    if why is not None:
                        self._flag_duplicate(sysid, why)
        elif seen is None and self._waiting and msg.get_srcComponent() == MAV_COMP_AUTOPILOT1:
            self._prompt_heartbeat(sysid, addr)
        if seen is not None and msg.get_srcComponent() == seen.compid:
            why = self._duplicates.sequence(sysid, msg.get_seq())
            if why is not None:
                self._flag_duplicate(sysid, why)
        handler = self._handlers.get(sysid)
        if handler is not None:
            handler(msg)

    def _prompt_heartbeat(self, sysid: int, addr: tuple[str, int] | None) -> None:
        """Ask an autopilot heard before its HEARTBEAT for one (REQUEST_MESSAGE): a link
        opened next to a flying vehicle (an agent restarted in mid-mission) knows it in
        milliseconds instead of waiting up to a heartbeat period (1 s wall clock)."""
        now = time.monotonic()
        if now - self._prompted.get(sysid, -math.inf) < _PROMPT_PERIOD_S:
            return
        self._prompted[sysid] = now
        msg = self.mav.command_long_encode(
            sysid, MAV_COMP_AUTOPILOT1, CMD_REQUEST_MESSAGE, 0, MSG_HEARTBEAT, 0, 0, 0, 0, 0, 0
        )
        self.send(msg, addr=addr)

    # ------------------------------------------------------------------ duplicate sysids

    def is_duplicate(self, sysid: int) -> bool:
        """True once two sources were seen speaking as ``sysid`` (see :meth:`_route`)."""
        return sysid in self.duplicate_sysids

    def _flag_duplicate(self, sysid: int, why: str) -> None:
        self.duplicate_sysids.add(sysid)
        if sysid not in self._warned_duplicate:
            self._warned_duplicate.add(sysid)
            log.warning(
                "%s: two vehicles use sysid %d (%s): commands reach both and their "
                "telemetry is mixed; give each vehicle its own system id",
                self.url,
                sysid,
                why,
            )

    # ------------------------------------------------------------------ send

    def send(
        self, msg: Any, sysid: int | None = None, *, addr: tuple[str, int] | None = None
    ) -> None:
        """Encode and send ``msg`` (a pymavlink message built with ``self.mav``).

        With ``udpin``, a message for ``sysid`` goes to the address that sysid speaks
        from (or ``addr``); a broadcast (``sysid=None``) goes to every address heard.
        """
        t = self._transport
        if t is None or t.is_closing():
            return
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.tx_frames += 1
        if self._tlog is not None:
            self._tlog.write(buf)
        if self._scheme == "tcp":
            t.write(buf)  # type: ignore[attr-defined]
        elif self._scheme == "udpout":
            t.sendto(buf)  # type: ignore[attr-defined]
        else:
            if addr is not None:
                addrs = {addr}
            elif sysid is not None:
                seen = self._seen.get(sysid)
                addrs = {seen.addr} if seen is not None and seen.addr is not None else set()
            else:
                addrs = {s.addr for s in self._seen.values() if s.addr is not None}
            for addr in addrs:
                t.sendto(buf, addr)  # type: ignore[attr-defined]


# ---------------------------------------------------------------------------- the vehicle


def _name(raw: Any) -> str:
    if isinstance(raw, bytes | bytearray):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0]


class MavlinkVehicle(MissionLegs, TelemetryState):
    """One vehicle on a :class:`MavlinkLink`, a :class:`~fleet_controller.core.vehicle.Vehicle`.

    Parameters
    ----------
    link : MavlinkLink
        An open link that has heard (or will hear) the vehicle.
    sysid : int or None
        Its system id; None takes the first vehicle on the link nobody claimed yet.
    uav_id : int or None
        The fleet's id for it (default: the system id).
    config : VehicleConfig
        Retries, timeouts, stream rates.
    profile : AutopilotProfile or None
        Force a profile instead of choosing it from HEARTBEAT.autopilot.
    """

    def __init__(
        self,
        link: MavlinkLink,
        *,
        sysid: int | None = None,
        uav_id: int | None = None,
        config: VehicleConfig | None = None,
        profile: AutopilotProfile | None = None,
    ) -> None:
        super().__init__()
        self.link = link
        self.sysid = sysid
        self.compid = 1
        self._uav_id = uav_id
        self.config = config if config is not None else VehicleConfig()
        self._profile = profile
        self._owns_link = False
        self._clock = VehicleTime(
            speedup=link.config.speedup,
            max_jump_s=self.config.max_time_jump_sim_s,
            switch_after=self.config.timeline_switch_samples,
        )
        self._rejected: Counter[str] = Counter()
        self._armed = False
        self._custom_mode: int | None = None
        self._system_status = 0
        self._landed = LandedState.UNKNOWN
        self._connected = False
        self._last_heartbeat_s = -math.inf
        self._battery_status: Any = None
        self._sys_status: Any = None
        self._has_soc_value = False
        self._gps_fix: int | None = None
        self._ekf_flags: int | None = None
        self._streamed: set[int] = set()  # readiness streams the vehicle agreed to send
        self._param_ok: bool | None = None  # does it have SIM_PAYLOAD_KG?
        self._had_heartbeat = False
        self._streams_done = asyncio.Event()
        self._reconnected = asyncio.Event()
        self._updated = asyncio.Event()
        self._pending: dict[int, asyncio.Queue[int]] = {}
        self._cmd_locks: dict[int, asyncio.Lock] = {}
        self._param_waiters: dict[str, list[asyncio.Future[float]]] = {}
        self._mission_seq: int | None = None  # MISSION_CURRENT.seq
        self._mission_seen = 0  # MISSION_CURRENT messages heard
        self._plan: MissionPlan | None = None  # the mission we uploaded (or expect)
        self._mission_replies: asyncio.Queue[tuple[str, int]] | None = None
        self._mission_lock = asyncio.Lock()
        self._loops = BackgroundTasks()
        self._entered = False
        self._closed = False

    @classmethod
    def from_url(
        cls,
        url: str,
        *,
        sysid: int | None = None,
        uav_id: int | None = None,
        config: VehicleConfig | None = None,
        link_config: LinkConfig | None = None,
        profile: AutopilotProfile | None = None,
    ) -> MavlinkVehicle:
        """A vehicle that owns its own link to ``url`` (opened on enter, closed on exit)."""
        vehicle = cls(
            MavlinkLink(url, link_config),
            sysid=sysid,
            uav_id=uav_id,
            config=config,
            profile=profile,
        )
        vehicle._owns_link = True
        return vehicle

    def __repr__(self) -> str:
        return f"MavlinkVehicle(sysid={self.sysid}, autopilot={self.autopilot!r}, {self.link.url})"

    # ------------------------------------------------------------------ identity

    @property
    def uav_id(self) -> int:
        """The fleet's id for this vehicle (default: its system id)."""
        if self._uav_id is not None:
            return self._uav_id
        return self.sysid if self.sysid is not None else -1

    @property
    def autopilot(self) -> str:
        """``"px4"`` or ``"ardupilot"`` (``"unknown"`` before the first HEARTBEAT)."""
        return self._profile.name if self._profile is not None else "unknown"

    @property
    def profile(self) -> AutopilotProfile:
        """The autopilot profile in use."""
        if self._profile is None:
            raise LinkError("no HEARTBEAT yet: enter the vehicle first")
        return self._profile

    # ------------------------------------------------------------------ lifecycle

    async def __aenter__(self) -> MavlinkVehicle:
        if self._entered:
            raise RuntimeError("a MavlinkVehicle can be entered only once")
        self._entered = True
        if self._owns_link:
            await self.link.__aenter__()
        try:
            await self._start()
        except BaseException:
            if self._owns_link:
                await self.link.__aexit__(None, None, None)
            raise
        return self

    async def _start(self) -> None:
        c = self.config
        self.sysid = await self.link.wait_sysid(self.sysid, timeout_s=c.connect_timeout_s)
        seen = self.link.seen(self.sysid)
        assert seen is not None
        self.compid, mav_autopilot = seen.compid, seen.autopilot
        if self._profile is None:
            self._profile = profile_for(mav_autopilot)
            if self._profile is None:
                raise LinkError(
                    f"sysid {self.sysid}: autopilot {mav_autopilot} is not supported "
                    f"(known: {sorted(PROFILES)}); pass profile= to force one"
                )
        self.link._attach(self.sysid, self._on_message)
        if time.monotonic() - seen.heartbeat_s < c.heartbeat_timeout_s:
            self._on_heartbeat(seen.heartbeat, seen.heartbeat_s)
        name = f"mavlink[{self.sysid}]"
        loops = {f"{name}.watchdog": self._watchdog(), f"{name}.home": self._home_loop()}
        if c.request_streams:
            loops[f"{name}.streams"] = self._stream_loop()
        await self._loops.start(loops)

    async def __aexit__(self, *exc_info: object) -> None:
        self._closed = True
        if self.sysid is not None:
            self.link._detach(self.sysid)
        self._close_telemetry()
        closed = LinkError(f"sysid {self.sysid}: vehicle closed")
        for queue in self._pending.values():
            queue.put_nowait(_CLOSED)
        for futs in self._param_waiters.values():
            for pfut in futs:
                if not pfut.done():
                    pfut.set_exception(closed)
        try:
            await self._loops.stop(*exc_info)
        finally:
            if self._owns_link:
                await self.link.__aexit__(*exc_info)

    # ------------------------------------------------------------------ telemetry (public)

    @property
    def rejected_samples(self) -> dict[str, int]:
        """Telemetry samples ignored by the sanity checks, by reason: ``time_jump``,
        ``time_backwards``, ``soc_rise_in_air``, ``bad_value``."""
        return dict(self._rejected)

    def _reject_sample(self, reason: str, what: str) -> None:
        self._rejected[reason] += 1
        n = self._rejected[reason]
        if n & (n - 1) == 0:  # 1, 2, 4, 8, ...: rate-limited
            log.warning("sysid %s: ignored %s (%s, %d so far)", self.sysid, what, reason, n)

    def _vehicle_time(self, raw_ms: int, what: str) -> float | None:
        t = self._clock.seconds(int(raw_ms))
        if t is None:
            self._reject_sample(self._clock.rejected or "time_jump", f"{what} at {raw_ms} ms")
        return t

    @property
    def status(self) -> VehicleStatus:
        """Armed, mode, landed state, link health (from HEARTBEAT and EXTENDED_SYS_STATE)."""
        p = self._profile
        known = p is not None and self._custom_mode is not None
        mode = p.mode_name(self._custom_mode) if known else "unknown"  # type: ignore[union-attr,arg-type]
        return VehicleStatus(
            armed=self._armed,
            mode=mode,
            landed=self._landed,
            connected=self._connected,
            emergency=self._system_status == MAV_STATE_EMERGENCY,
            failsafe=self._system_status == MAV_STATE_CRITICAL,
        )

    # ------------------------------------------------------------------ receive

    def _on_message(self, msg: Any) -> None:
        msg_id = msg.get_msgId()
        comp = msg.get_srcComponent()
        if msg_id == MSG_HEARTBEAT:
            if comp == self.compid:
                self._on_heartbeat(msg)
            return
        if comp != self.compid:
            return
        if self._connected:  # any frame of the autopilot shows the link alive (a lossy
            self._last_heartbeat_s = time.monotonic()  # link drops 3 heartbeats in a row)
        handler = _HANDLERS.get(msg_id)
        if handler is not None:
            handler(self, msg)
            self._updated.set()

    def _on_heartbeat(self, msg: Any, received_s: float | None = None) -> None:
        self._last_heartbeat_s = time.monotonic() if received_s is None else received_s
        self._armed = bool(msg.base_mode & 128)
        self._custom_mode = int(msg.custom_mode)
        self._system_status = int(msg.system_status)
        if not self._connected:
            if self._had_heartbeat:  # not the first one
                log.info("sysid %s: heartbeats resumed", self.sysid)
                self._reconnected.set()
                self._clock.expect_new_timeline()  # it may have rebooted
            self._connected = True
            self._had_heartbeat = True
        self._status_changed()
        self._updated.set()

    def _on_ack(self, msg: Any) -> None:
        me = self.link.config
        if getattr(msg, "target_system", 0) not in (0, me.source_system):
            return
        if getattr(msg, "target_component", 0) not in (0, me.source_component):
            return
        queue = self._pending.get(msg.command)
        if queue is not None:  # else a duplicate or late ACK: harmless
            queue.put_nowait(int(msg.result))

    def _for_us(self, msg: Any) -> bool:
        me = self.link.config
        return getattr(msg, "target_system", 0) in (0, me.source_system) and getattr(
            msg, "target_component", 0
        ) in (0, me.source_component)

    def _on_mission_request(self, msg: Any) -> None:
        q = self._mission_replies
        if q is not None and self._for_us(msg) and getattr(msg, "mission_type", 0) == 0:
            q.put_nowait(("request", int(msg.seq)))

    def _on_mission_ack(self, msg: Any) -> None:
        q = self._mission_replies
        if q is not None and self._for_us(msg) and getattr(msg, "mission_type", 0) == 0:
            q.put_nowait(("ack", int(msg.type)))

    def _on_mission_current(self, msg: Any) -> None:
        self._mission_seq = int(msg.seq)
        self._mission_seen += 1

    def _on_mission_reached(self, msg: Any) -> None:
        # ArduPilot sends MISSION_CURRENT only in its streams, but says every item reached:
        # the vehicle is on the next one
        nxt = current_after_reached(self._plan, int(msg.seq), self._mission_seq)
        if nxt is not None:
            self._mission_seq = nxt

    def _on_position(self, msg: Any) -> None:
        if not (abs(msg.lat) <= 900_000_000 and abs(msg.lon) <= 1_800_000_000):
            self._reject_sample("bad_value", f"position {msg.lat}, {msg.lon}")
            return
        t = self._vehicle_time(msg.time_boot_ms, "GLOBAL_POSITION_INT")
        if t is None:
            return
        self._publish_position(  # an older (out-of-order) one is dropped
            PositionSample(
                lat_deg=msg.lat * 1e-7,
                lon_deg=msg.lon * 1e-7,
                alt_amsl_m=msg.alt / 1000.0,
                relative_alt_m=msg.relative_alt / 1000.0,
                time_s=t,
                ground_speed_m_s=math.hypot(msg.vx, msg.vy) / 100.0,
            )
        )

    def _electrical(self) -> tuple[float, float]:
        bs, ss = self._battery_status, self._sys_status
        if bs is not None:
            cells = [v for v in bs.voltages if v != 65535]
            volts = sum(cells) / 1000.0 if cells else math.nan
            amps = bs.current_battery / 100.0 if bs.current_battery >= 0 else math.nan
            return volts, amps
        if ss is not None:
            volts = ss.voltage_battery / 1000.0 if ss.voltage_battery != 65535 else math.nan
            amps = ss.current_battery / 100.0 if ss.current_battery >= 0 else math.nan
            return volts, amps
        return math.nan, math.nan

    def _publish_battery(self, soc_percent: float, t: float) -> None:
        if not (math.isfinite(soc_percent) and 0.0 <= soc_percent <= 100.0):
            self._reject_sample("bad_value", f"SoC {soc_percent}")
            return
        last = self._battery
        if (
            last is not None
            and self._landed in _AIRBORNE
            and soc_percent > last.soc_percent + self.config.soc_rise_tolerance_percent
        ):
            self._reject_sample(
                "soc_rise_in_air", f"SoC {soc_percent:g} % after {last.soc_percent:g} %"
            )
            return
        volts, amps = self._electrical()
        self._publish_battery_sample(
            BatterySample(soc_percent=soc_percent, time_s=t, voltage_v=volts, current_a=amps)
        )

    def _estimated_time_s(self) -> float | None:
        latest = self._clock.latest_s
        if latest is None:
            return None
        if self._battery is not None and latest <= self._battery.time_s:
            return None  # no newer vehicle time yet: wait for one
        return latest

    def _on_battery_status(self, msg: Any) -> None:
        self._battery_status = msg
        if not self._has_soc_value and msg.battery_remaining >= 0:
            t = self._estimated_time_s()
            if t is not None:
                self._publish_battery(float(msg.battery_remaining), t)

    def _on_sys_status(self, msg: Any) -> None:
        self._sys_status = msg
        if (
            self._battery_status is None
            and not self._has_soc_value
            and msg.battery_remaining >= 0
            and (t := self._estimated_time_s()) is not None
        ):
            self._publish_battery(float(msg.battery_remaining), t)

    def _on_named_value(self, msg: Any) -> None:
        if _name(msg.name) != "BATT_SOC":
            return
        t = self._vehicle_time(msg.time_boot_ms, "BATT_SOC")
        if t is not None:
            self._has_soc_value = True
            self._publish_battery(float(msg.value), t)

    def _on_system_time(self, msg: Any) -> None:
        self._vehicle_time(msg.time_boot_ms, "SYSTEM_TIME")

    def _on_extended_sys_state(self, msg: Any) -> None:
        landed = _LANDED.get(msg.landed_state)
        if landed is not None:
            self._landed = landed
            self._status_changed()

    def _on_home(self, msg: Any) -> None:
        self._home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude / 1000.0)

    def _on_gps(self, msg: Any) -> None:
        self._gps_fix = int(msg.fix_type)

    def _on_ekf(self, msg: Any) -> None:
        self._ekf_flags = int(msg.flags)

    def _on_param(self, msg: Any) -> None:
        name = _name(msg.param_id)
        for fut in self._param_waiters.pop(name, []):
            if not fut.done():
                fut.set_result(float(msg.param_value))

    def _on_statustext(self, msg: Any) -> None:
        log.info("sysid %s: %s", self.sysid, _name(msg.text))

    # ------------------------------------------------------------------ background tasks

    async def _watchdog(self) -> None:
        timeout = self.config.heartbeat_timeout_s
        while True:
            await asyncio.sleep(min(0.1, timeout / 4))
            if self._connected and time.monotonic() - self._last_heartbeat_s > timeout:
                log.warning("sysid %s: nothing heard for %.1f s", self.sysid, timeout)
                self._connected = False
                self._status_changed()
                self._updated.set()

    async def _home_loop(self) -> None:
        while self._home is None:
            with contextlib.suppress(LinkError):
                await self._command(CMD_REQUEST_MESSAGE, MSG_HOME_POSITION, tries=1)
            try:
                async with asyncio.timeout(self.config.home_request_period_s):
                    while self._home is None:
                        self._updated.clear()
                        await self._updated.wait()
            except TimeoutError:
                pass

    def _scaled_rate(self, rate_hz: float) -> float:
        """``rate_hz`` raised towards one sample per 30 sim s, capped at ``fast_rate_hz``."""
        if rate_hz <= 0:
            return rate_hz
        wanted = self.link.config.speedup / 30.0
        return max(rate_hz, min(self.config.fast_rate_hz, wanted))

    def _stream_requests(self) -> Iterator[tuple[int, float]]:
        c = self.config
        for kind, rate in (
            ("position", self._scaled_rate(c.position_rate_hz)),
            ("battery", self._scaled_rate(c.battery_rate_hz)),
            ("status", c.status_rate_hz),
            ("system_time", c.status_rate_hz),
        ):
            if rate > 0:
                for msg_id in TELEMETRY_KINDS[kind]:
                    yield msg_id, rate
        for msg_id in self.profile.readiness_streams:
            yield msg_id, 1.0

    async def _stream_loop(self) -> None:
        while True:
            self._reconnected.clear()
            pending = list(self._stream_requests())
            first = True
            while pending and not self._reconnected.is_set():
                pending, unsupported = await self._request_streams(pending)
                if first and unsupported and self._position is None:
                    # SET_MESSAGE_INTERVAL unknown (old firmware): the legacy stream request
                    rate = max(1, round(self.config.position_rate_hz))
                    self.link.send(
                        self.link.mav.request_data_stream_encode(
                            self.sysid, self.compid, 0, rate, 1
                        ),
                        self.sysid,
                    )
                if first:
                    self._streams_done.set()
                    self._updated.set()
                    first = False
                if pending:
                    # every try of these timed out (a lossy link): a stream never asked
                    # for is telemetry the agent never gets, so ask again until it is
                    # answered (or the vehicle reboots, and every request is sent anew)
                    log.warning(
                        "sysid %s: %d stream request(s) unanswered, retrying in %.1f s",
                        *(self.sysid, len(pending), STREAM_RETRY_S),
                    )
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(STREAM_RETRY_S):
                            await self._reconnected.wait()
            await self._reconnected.wait()  # a rebooted vehicle forgets its stream rates

    async def _request_streams(
        self, requests: list[tuple[int, float]]
    ) -> tuple[list[tuple[int, float]], int]:
        """Send ``requests``; return the ones no try of which was answered, and how many
        were refused as UNSUPPORTED."""
        timed_out: list[tuple[int, float]] = []
        unsupported = 0
        for msg_id, rate in requests:
            try:
                await self._set_interval(msg_id, rate)
                if msg_id in self.profile.readiness_streams:
                    self._streamed.add(msg_id)
            except CommandRejected as exc:
                log.debug("sysid %s: no stream of message %d: %s", self.sysid, msg_id, exc)
                unsupported += exc.result == 3  # type: ignore[attr-defined]
            except LinkTimeout as exc:
                log.debug("sysid %s: stream request timed out: %s", self.sysid, exc)
                timed_out.append((msg_id, rate))
        return timed_out, unsupported

    async def _set_interval(self, msg_id: int, rate_hz: float) -> None:
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        await self._command(CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

    # ------------------------------------------------------------------ readiness

    def _not_ready(self) -> list[str]:
        missing = []
        if self.config.request_streams and not self._streams_done.is_set():
            missing.append("stream requests")
        if not self._connected:
            missing.append("heartbeat")
        if self._home is None:
            missing.append("home position")
        if self._position is None:
            missing.append("position")
        if self._battery is None:
            missing.append("battery")
        ss = self._sys_status
        prearm = MAV_SYS_STATUS_PREARM_CHECK
        if (
            ss is not None
            and ss.onboard_control_sensors_present & prearm
            and not ss.onboard_control_sensors_health & prearm
        ):
            missing.append("pre-arm checks")
        if 24 in self._streamed and (self._gps_fix is None or self._gps_fix < 3):
            missing.append("GPS 3D fix")
        if 193 in self._streamed:
            flags = self._ekf_flags or 0
            good = EKF_POS_HORIZ_ABS | EKF_PRED_POS_HORIZ_ABS
            if flags & good != good or flags & EKF_CONST_POS_MODE:
                missing.append("EKF position estimate")
        return missing

    async def wait_ready(self, timeout_s: float = 60.0) -> None:
        """Heartbeat, home position, position and battery samples, pre-arm checks passed.

        For ArduPilot also a GPS 3D fix and a good EKF horizontal position when the
        vehicle streams GPS_RAW_INT / EKF_STATUS_REPORT. Raises LinkTimeout naming what
        is still missing.
        """
        self._ensure_open()
        try:
            async with asyncio.timeout(timeout_s):
                while self._not_ready():
                    self._updated.clear()
                    await self._updated.wait()
        except TimeoutError as exc:
            raise LinkTimeout(
                f"sysid {self.sysid} not ready after {timeout_s} s: missing "
                + ", ".join(self._not_ready())
            ) from exc

    # ------------------------------------------------------------------ the command protocol

    def _ensure_open(self) -> None:
        if not self._loops.running or self._closed:
            raise LinkError(f"vehicle {self.sysid} is not open (use 'async with')")

    def _airborne(self) -> bool:
        """In the air, or armed: either way the battery (or the auto-disarm timer) runs."""
        return self._landed in _AIRBORNE or self._armed

    def _pacing(self, airborne: bool) -> tuple[float, int]:
        """(wall seconds to wait for an ACK before sending again, sends).

        The wait follows the link's speedup (``airborne_command_timeout_sim_s`` sim
        seconds), floored at ``min_command_timeout_s`` and capped at ``command_timeout_s``
        wall seconds, on the ground too (an armed vehicle auto-disarms in sim time). On
        the ground the sends fill the same wall budget as ``command_tries`` x
        ``command_timeout_s``; in the air there are ``airborne_command_tries``.
        """
        c = self.config
        sim_paced = c.airborne_command_timeout_sim_s / self.link.config.speedup
        per_try = min(c.command_timeout_s, max(c.min_command_timeout_s, sim_paced))
        if airborne:
            floor = math.ceil(c.airborne_deadline_s / per_try - 1e-9)
            return per_try, max(c.airborne_command_tries, floor)
        budget = c.command_tries * c.command_timeout_s
        return per_try, max(c.command_tries, math.ceil(budget / per_try - 1e-9))

    async def _command(
        self,
        command: int,
        *params: float,
        frame: int | None = None,
        xyz: tuple[int, int, float] | None = None,
        tries: int | None = None,
    ) -> None:
        """Send COMMAND_LONG (or COMMAND_INT with ``frame``/``xyz``) until a final ACK.

        ACCEPTED returns; IN_PROGRESS stops the resends and waits (up to
        ``in_progress_timeout_s``) for the final result; TEMPORARILY_REJECTED is retried
        with doubling back-off while the command's deadline (tries x per-try wait) lasts;
        any other result raises CommandRejected (with ``.command`` and ``.result``); no
        ACK after the tries raises LinkTimeout. In the air the per-try wait follows the
        link's speedup (see :class:`VehicleConfig`).
        """
        self._ensure_open()
        p = [float(x) for x in params] + [self.profile.unset_param] * (7 - len(params))
        per_try, paced_tries = self._pacing(self._airborne())
        tries = paced_tries if tries is None else tries
        name = COMMAND_NAMES.get(command, str(command))
        lock = self._cmd_locks.setdefault(command, asyncio.Lock())
        await lock.acquire()
        queue: asyncio.Queue[int] = asyncio.Queue()
        self._pending[command] = queue
        sends = [0]
        result: int | None = None
        try:
            result = await self._exchange(command, p, frame, xyz, queue, tries, per_try, sends)
        finally:
            if sends[0] > 1 and result is not None and not self._closed:
                # Answers to the earlier sends may still be on their way, and a COMMAND_ACK
                # does not say which send it answers: the next command of this id (e.g. a
                # SET_MESSAGE_INTERVAL for another message) would take a stale ACCEPTED
                # for its own. The queue stays to swallow them for one more try's wait.
                def settle(queue: asyncio.Queue[int] = queue) -> None:
                    if self._pending.get(command) is queue:
                        del self._pending[command]
                    lock.release()

                asyncio.get_running_loop().call_later(per_try, settle)
            else:
                if self._pending.get(command) is queue:
                    del self._pending[command]
                lock.release()
        if result is None:
            raise LinkTimeout(
                f"sysid {self.sysid}: no COMMAND_ACK for {name} ({command}) after {tries} tries"
            )
        if result == _CLOSED:
            raise LinkError(f"sysid {self.sysid}: vehicle closed")
        if result == _STILL_IN_PROGRESS:
            raise LinkTimeout(
                f"sysid {self.sysid}: {name} ({command}) still IN_PROGRESS after "
                f"{self.config.in_progress_timeout_s:g} s"
            )
        if result != MAV_RESULT_ACCEPTED:
            raise command_rejected(f"sysid {self.sysid}: {name} ({command})", command, result)

    async def _exchange(
        self,
        command: int,
        p: list[float],
        frame: int | None,
        xyz: tuple[int, int, float] | None,
        queue: asyncio.Queue[int],
        tries: int,
        per_try: float,
        sends: list[int],
    ) -> int | None:
        """The send/ACK loop of :meth:`_command`: the final result, or None (no ACK);
        ``sends[0]`` counts the frames sent."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + tries * per_try
        backoff = per_try
        sent = 0
        in_progress_until: float | None = None
        while True:
            if in_progress_until is None:
                if sent >= tries:
                    return None
                self.link.send(self._encode(command, p, frame, xyz, sent), self.sysid)
                sent += 1
                sends[0] += 1
                wait_until = loop.time() + per_try
            else:
                wait_until = in_progress_until
            result = await _get_until(queue, wait_until, loop)
            if result is None:
                if in_progress_until is not None:
                    return _STILL_IN_PROGRESS
                continue
            if result == MAV_RESULT_IN_PROGRESS:
                if in_progress_until is None:
                    in_progress_until = loop.time() + self.config.in_progress_timeout_s
                continue
            if result == MAV_RESULT_TEMPORARILY_REJECTED:
                if loop.time() + backoff >= deadline:
                    return result
                await asyncio.sleep(backoff)
                _drain(queue)  # answers to the refused sends are stale now
                backoff *= 2.0
                in_progress_until = None
                sent = min(sent, tries - 1)  # a refusal is an answer: keep a try for later
                continue
            return result

    def _encode(
        self,
        command: int,
        p: list[float],
        frame: int | None,
        xyz: tuple[int, int, float] | None,
        attempt: int,
    ) -> Any:
        mav = self.link.mav
        assert self.sysid is not None
        if frame is None or xyz is None:
            return mav.command_long_encode(self.sysid, self.compid, command, min(attempt, 255), *p)
        x, y, z = xyz
        return mav.command_int_encode(
            self.sysid, self.compid, frame, command, 0, 0, p[0], p[1], p[2], p[3], x, y, z
        )

    async def _param_set(self, name: str, value: float) -> float | None:
        """PARAM_SET until the PARAM_VALUE echo; its value, None if none came."""
        self._ensure_open()
        assert self.sysid is not None
        loop = asyncio.get_running_loop()
        for _ in range(self.config.command_tries):
            fut: asyncio.Future[float] = loop.create_future()
            self._param_waiters.setdefault(name, []).append(fut)
            msg = self.link.mav.param_set_encode(
                self.sysid, self.compid, name.encode(), value, MAV_PARAM_TYPE_REAL32
            )
            self.link.send(msg, self.sysid)
            try:
                done, _ = await asyncio.wait({fut}, timeout=self.config.command_timeout_s)
            finally:
                if fut.done() and not fut.cancelled():
                    fut.exception()  # retrieved even if this task is being cancelled
            if done:
                return fut.result()
            fut.cancel()
            waiters = self._param_waiters.get(name, [])
            if fut in waiters:
                waiters.remove(fut)
            if not waiters:
                self._param_waiters.pop(name, None)
        return None

    # ------------------------------------------------------------------ Vehicle commands

    async def set_mode(self, name: str) -> None:
        """DO_SET_MODE to mode ``name`` of the profile (e.g. ``"GUIDED"``, ``"AUTO.LOITER"``)."""
        if name not in self.profile.modes:
            raise ValueError(f"{self.autopilot} has no mode {name!r}")
        await self._command(CMD_DO_SET_MODE, *self.profile.set_mode_params(name, armed=self._armed))
        self._assume(mode=name)

    async def _guided_first(self) -> None:
        guided = self.profile.guided_mode
        if guided is not None and self.status.mode != guided:
            await self.set_mode(guided)

    def _assume(
        self,
        *,
        armed: bool | None = None,
        landed: LandedState | None = None,
        mode: str | None = None,
        after: int | None = None,
    ) -> None:
        """Reflect an ACCEPTED command at once (``after``: the MAV_CMD, whose resulting
        mode the profile knows); the next HEARTBEAT / EXTENDED_SYS_STATE (sent after the
        ACK) confirms or corrects it."""
        if after is not None:
            mode = self.profile.mode_after.get(after)
        if mode is not None:
            self._custom_mode = self.profile.modes[mode]
        if armed is not None:
            self._armed = armed
        if landed is not None:
            self._landed = landed
        self._status_changed()

    async def arm(self) -> None:
        """Arm (ArduPilot: DO_SET_MODE GUIDED first)."""
        await self._guided_first()
        await self._command(CMD_COMPONENT_ARM_DISARM, 1.0)
        self._assume(armed=True)

    async def disarm(self) -> None:
        """Disarm (on the ground)."""
        await self._command(CMD_COMPONENT_ARM_DISARM, 0.0)

    async def takeoff(self, relative_alt_m: float) -> None:
        """NAV_TAKEOFF to ``relative_alt_m`` above home, per the profile's convention."""
        if not (math.isfinite(relative_alt_m) and relative_alt_m > 0):
            raise ValueError(f"relative_alt_m must be finite and > 0, got {relative_alt_m!r}")
        await self._guided_first()
        p7 = self.profile.takeoff_param7(self.home[2], relative_alt_m)
        u = self.profile.unset_param
        await self._command(CMD_NAV_TAKEOFF, u, u, u, u, u, u, p7)
        if self._landed in (LandedState.ON_GROUND, LandedState.UNKNOWN):
            self._assume(landed=LandedState.TAKEOFF, after=CMD_NAV_TAKEOFF)
        else:
            self._assume(after=CMD_NAV_TAKEOFF)

    async def goto(self, lat_deg: float, lon_deg: float, relative_alt_m: float) -> None:
        """COMMAND_INT DO_REPOSITION in the profile's frame (PX4: GLOBAL_INT, AMSL), with
        the CHANGE_MODE bit."""
        if not (-90 <= lat_deg <= 90 and -180 <= lon_deg <= 180 and math.isfinite(relative_alt_m)):
            raise ValueError(f"bad target {(lat_deg, lon_deg, relative_alt_m)!r}")
        prof = self.profile
        z = prof.reposition_z(self.home[2], relative_alt_m)
        xyz = (round(lat_deg * 1e7), round(lon_deg * 1e7), z)
        await self._command(
            CMD_DO_REPOSITION, -1.0, 1.0, 0.0, math.nan, frame=prof.reposition_frame, xyz=xyz
        )
        if self._armed:
            self._assume(after=CMD_DO_REPOSITION)

    async def return_to_launch(self) -> None:
        """NAV_RETURN_TO_LAUNCH: fly home, land, disarm."""
        await self._command(CMD_NAV_RETURN_TO_LAUNCH)
        self._assume(after=CMD_NAV_RETURN_TO_LAUNCH)

    async def land(self) -> None:
        """NAV_LAND where it is."""
        await self._command(CMD_NAV_LAND)
        self._assume(after=CMD_NAV_LAND)

    async def release_payload(self) -> None:
        """MAV_CMD_DO_GRIPPER, gripper 1, GRIPPER_ACTION_RELEASE."""
        await self._command(CMD_DO_GRIPPER, 1.0, 0.0)

    async def load_payload(self, mass_kg: float) -> None:
        """Set ``SIM_PAYLOAD_KG`` (PARAM_SET, waits for the PARAM_VALUE echo).

        A vehicle without that parameter (real hardware) is skipped with a warning; a
        vehicle that echoes another value raises CommandRejected; no echo while the
        vehicle's heartbeats have stopped raises LinkTimeout.
        """
        if not (math.isfinite(mass_kg) and mass_kg >= 0):
            raise ValueError(f"mass_kg must be finite and >= 0, got {mass_kg!r}")
        if self._param_ok is False:
            return
        echoed = await self._param_set(_PAYLOAD_PARAM, float(mass_kg))
        if echoed is None:
            if not self._connected:
                raise LinkTimeout(f"sysid {self.sysid}: no PARAM_VALUE for {_PAYLOAD_PARAM}")
            log.warning(
                "sysid %s has no %s parameter: payload not simulated", self.sysid, _PAYLOAD_PARAM
            )
            self._param_ok = False
            return
        self._param_ok = True
        if not math.isclose(echoed, mass_kg, rel_tol=1e-6, abs_tol=1e-6):
            raise command_rejected(
                f"sysid {self.sysid}: {_PAYLOAD_PARAM} stayed {echoed} (asked {mass_kg})", None, 4
            )

    # ------------------------------------------------------------------ missions

    def _mission_items(self, plan: MissionPlan) -> list[Any]:
        """MISSION_ITEM_INT messages for ``plan``."""
        mav = self.link.mav
        items = []
        for seq, it in enumerate(plan.items):
            p1, p2, p3, p4 = it.params
            head = (self.sysid, self.compid, seq, it.frame, it.command, 0, 1)
            items.append(mav.mission_item_int_encode(*head, p1, p2, p3, p4, it.x, it.y, it.z))
        return items

    async def upload_mission(self, waypoints: Sequence[Waypoint]) -> None:
        """Upload ``waypoints`` as the vehicle's mission (MISSION_COUNT, an item per
        MISSION_REQUEST_INT, MISSION_ACK), resending what went unanswered, and make its
        first leg the current item: PX4 SITL keeps the item it ended its last mission on
        across an upload (it took off and landed at once). A refusal raises
        CommandRejected naming the MAV_MISSION_RESULT; silence raises LinkTimeout."""
        await self._upload(waypoints)
        await self.set_mission_index(0)

    async def _upload(self, waypoints: Sequence[Waypoint]) -> None:
        self._ensure_open()
        if not waypoints:
            raise ValueError("a mission needs at least one waypoint")
        plan = plan_mission(self.profile, self.home, waypoints)
        items = self._mission_items(plan)
        assert self.sysid is not None
        per_try, tries = self._pacing(self._airborne())
        loop = asyncio.get_running_loop()
        async with self._mission_lock:
            self._mission_replies = queue = asyncio.Queue()
            try:
                last = self.link.mav.mission_count_encode(self.sysid, self.compid, len(items))
                self.link.send(last, self.sysid)
                misses = 0
                while True:
                    got = await _get_until(queue, loop.time() + per_try, loop)  # type: ignore[arg-type]
                    if got is None:
                        misses += 1
                        if misses >= tries or self._closed:
                            raise LinkTimeout(
                                f"sysid {self.sysid}: mission upload unanswered after {tries} tries"
                            )
                        self.link.send(last, self.sysid)
                        continue
                    kind, value = got  # type: ignore[misc]
                    if kind == "ack":
                        if value == MAV_MISSION_ACCEPTED:
                            self._mission_seq = None  # the next MISSION_CURRENT says
                            self._plan = plan
                            return
                        name = M.enums["MAV_MISSION_RESULT"].get(value)
                        raise command_rejected(
                            f"sysid {self.sysid}: mission upload refused "
                            f"({name.name if name else value})",
                            None,
                            value,
                        )
                    if not 0 <= value < len(items):
                        raise command_rejected(
                            f"sysid {self.sysid}: mission upload asked for item {value} of "
                            f"{len(items)}",
                            None,
                            M.MAV_RESULT_FAILED,
                        )
                    last = items[value]
                    self.link.send(last, self.sysid)
                    misses = 0
            finally:
                self._mission_replies = None

    async def start_mission(self) -> None:
        """Fly the mission from its current leg: DO_SET_MODE to the mission mode."""
        await self.set_mode(self.profile.mission_mode)

    async def set_mission_index(self, index: int) -> None:
        """Go on with leg ``index`` at once: DO_SET_MISSION_CURRENT (ArduPilot), or, where
        that command is UNSUPPORTED (PX4 SITL), the MISSION_SET_CURRENT message until a
        MISSION_CURRENT shows it."""
        if index < 0:
            raise ValueError(f"index must be >= 0, got {index!r}")
        seq = leg_seq(self._plan, index, self.profile.mission_offset)
        try:
            await self._command(CMD_DO_SET_MISSION_CURRENT, float(seq))
        except CommandRejected as exc:
            if exc.result != M.MAV_RESULT_UNSUPPORTED:  # type: ignore[attr-defined]
                raise
            await self._set_current_message(seq)
        self._mission_seq = seq

    async def _set_current_message(self, seq: int) -> None:
        assert self.sysid is not None
        per_try, tries = self._pacing(self._airborne())
        loop = asyncio.get_running_loop()
        for _ in range(tries):
            seen = self._mission_seen
            msg = self.link.mav.mission_set_current_encode(self.sysid, self.compid, seq)
            self.link.send(msg, self.sysid)
            until = loop.time() + per_try
            while loop.time() < until and not self._closed:
                if self._mission_seen != seen and self._mission_seq == seq:
                    return
                self._updated.clear()
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(max(until - loop.time(), 0.0)):
                        await self._updated.wait()
        raise LinkTimeout(f"sysid {self.sysid}: MISSION_SET_CURRENT {seq} not confirmed")

    async def refresh_mission_index(self) -> int | None:
        """REQUEST_MESSAGE MISSION_CURRENT and wait for it (a command's deadline)."""
        seen = self._mission_seen
        with contextlib.suppress(CommandRejected, LinkTimeout):
            await self._command(CMD_REQUEST_MESSAGE, float(MSG_MISSION_CURRENT))
        per_try, tries = self._pacing(self._airborne())
        loop = asyncio.get_running_loop()
        deadline = loop.time() + per_try * tries
        while self._mission_seen == seen and loop.time() < deadline and not self._closed:
            self._updated.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(max(deadline - loop.time(), 0.0)):
                    await self._updated.wait()
        return self.mission_index if self._mission_seen != seen else None

    async def set_telemetry_rate(self, kind: str, rate_hz: float) -> None:
        """SET_MESSAGE_INTERVAL for ``kind`` (``battery``, ``position``, ``status``,
        ``system_time``) at ``rate_hz`` wall clock (0 stops the stream)."""
        if kind not in TELEMETRY_KINDS:
            raise ValueError(f"kind must be one of {sorted(TELEMETRY_KINDS)}, got {kind!r}")
        if not (math.isfinite(rate_hz) and rate_hz >= 0):
            raise ValueError(f"rate_hz must be finite and >= 0, got {rate_hz!r}")
        first, *rest = TELEMETRY_KINDS[kind]
        await self._set_interval(first, rate_hz)
        for msg_id in rest:  # companions (BATT_SOC) are best effort
            with contextlib.suppress(CommandRejected):
                await self._set_interval(msg_id, rate_hz)


_HANDLERS: dict[int, Callable[[MavlinkVehicle, Any], None]] = {
    77: MavlinkVehicle._on_ack,
    MSG_GLOBAL_POSITION_INT: MavlinkVehicle._on_position,
    MSG_BATTERY_STATUS: MavlinkVehicle._on_battery_status,
    MSG_SYS_STATUS: MavlinkVehicle._on_sys_status,
    MSG_NAMED_VALUE_FLOAT: MavlinkVehicle._on_named_value,
    MSG_SYSTEM_TIME: MavlinkVehicle._on_system_time,
    MSG_EXTENDED_SYS_STATE: MavlinkVehicle._on_extended_sys_state,
    MSG_HOME_POSITION: MavlinkVehicle._on_home,
    M.MAVLINK_MSG_ID_MISSION_REQUEST_INT: MavlinkVehicle._on_mission_request,
    M.MAVLINK_MSG_ID_MISSION_REQUEST: MavlinkVehicle._on_mission_request,
    M.MAVLINK_MSG_ID_MISSION_ACK: MavlinkVehicle._on_mission_ack,
    MSG_MISSION_CURRENT: MavlinkVehicle._on_mission_current,
    M.MAVLINK_MSG_ID_MISSION_ITEM_REACHED: MavlinkVehicle._on_mission_reached,
    24: MavlinkVehicle._on_gps,
    193: MavlinkVehicle._on_ekf,
    22: MavlinkVehicle._on_param,
    253: MavlinkVehicle._on_statustext,
}
