"""``fleet inspect``: a MAVLink traffic inspector for a live link, a serial port or a .tlog.

Like QGroundControl's MAVLink inspector: per system id and message type, the count, the
rate and the latest field values, with enum fields by name from pymavlink's dialect
metadata (``command`` as ``MAV_CMD_...``, ``result`` as ``MAV_RESULT_...``, bitmasks as
``FLAG|FLAG``) and HEARTBEAT's custom mode decoded for its autopilot (pymavlink's mode
maps). SOURCE is a pymavlink URL (``udpin:127.0.0.1:14550``, ``tcp:127.0.0.1:5760``, ...),
``serial:/dev/ttyUSB0:57600`` (needs pyserial, the ``serial`` extra) or a ``.tlog`` path.

Rates: arrivals less than :data:`BURST_S` apart count as one (a burst of retransmitted
ACKs is not a kilohertz stream). ``rate_hz`` covers a type's whole span and is only given
once that span is at least :data:`MIN_RATE_SPAN_S`; ``peak_rate_hz`` is the highest rate
over any :data:`RATE_WINDOW_S` window of log time (a tlog) and the live view shows the rate
over the last window.

Input that is not MAVLink (no valid frame, or more bad bytes than good ones) is an error
(:class:`NotMavlinkError`), found early in a large file.
"""

from __future__ import annotations

import math
import os
import re
import stat
import sys
import time
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from fleet_controller.transports.mavlink.duplicates import DuplicateWatch

MAV_COMP_ID_AUTOPILOT1 = 1  # (the dialect loads lazily here: mavutil_v2)

__all__ = [
    "BURST_S",
    "MIN_RATE_SPAN_S",
    "RATE_WINDOW_S",
    "NotMavlinkError",
    "TrafficStats",
    "is_tlog",
    "iter_messages",
    "mavutil_v2",
    "named_fields",
    "parse_serial",
    "summarise",
]


def mavutil_v2() -> Any:
    """pymavlink's ``mavutil``, reading MAVLink 2 from the first byte.

    ``mavutil`` picks its protocol version from ``MAVLINK20`` in the environment when it is
    first imported; this sets it (if unset) at that moment, not when this module is
    imported, so importing the package changes nothing.
    """
    if "pymavlink.mavutil" not in sys.modules:
        os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    return mavutil


RATE_WINDOW_S = 5.0
BURST_S = 1e-3
MIN_RATE_SPAN_S = 1.0
#: bad frames seen with no valid message before a source is declared not MAVLink
EARLY_BAD_FRAMES = 64
#: bytes of a file read with no valid message before it is declared not MAVLink
EARLY_BAD_BYTES = 1 << 20
TLOG_STAMP_BYTES = 8


class NotMavlinkError(ValueError):
    """The input holds no MAVLink, or mostly bytes that are not MAVLink."""


@dataclass(slots=True)
class _TypeStats:
    count: int = 0
    first_s: float = math.nan
    last_s: float = math.nan
    events: int = 0  # arrivals, with bursts (< BURST_S apart) counted once
    window: deque[float] = field(default_factory=deque)
    peak_hz: float | None = None
    last_msg: Any = None

    @property
    def latest(self) -> dict[str, Any]:
        """The newest message's fields."""
        if self.last_msg is None:
            return {}
        return {k: v for k, v in self.last_msg.to_dict().items() if k != "mavpackettype"}

    @property
    def named(self) -> dict[str, str]:
        """The newest message's enum fields by name (:func:`named_fields`)."""
        return {} if self.last_msg is None else named_fields(self.last_msg)


def _jsonable(value: Any) -> Any:
    if isinstance(value, bytes | bytearray):
        return value.hex()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def _enum_name(enum: dict[int, Any], value: int) -> str | None:
    entry = enum.get(value)
    return None if entry is None else str(entry.name)


def named_fields(msg: Any) -> dict[str, str]:
    """Enum fields of ``msg`` by name (bitmasks as ``A|B``); HEARTBEAT gets ``mode``."""
    mavutil = mavutil_v2()

    enums = mavutil.mavlink.enums
    out: dict[str, str] = {}
    by_name = getattr(msg, "fieldenums_by_name", None) or {}
    displays = getattr(msg, "fielddisplays_by_name", None) or {}
    for fname, ename in by_name.items():
        enum = enums.get(ename)
        value = getattr(msg, fname, None)
        if enum is None or not isinstance(value, int):
            continue
        if displays.get(fname) == "bitmask":
            flags = [str(e.name) for bit, e in sorted(enum.items()) if bit and value & bit == bit]
            flags = [f for f in flags if not f.endswith("_ENUM_END")]
            if flags or value == 0:
                out[fname] = "|".join(flags) or "0"
        else:
            name = _enum_name(enum, value)
            if name is not None:
                out[fname] = name
    if msg.get_type() == "HEARTBEAT":
        try:
            out["mode"] = str(mavutil.mode_string_v10(msg))
        except Exception:  # an autopilot pymavlink has no map for
            out["mode"] = f"Mode({msg.custom_mode})"
    return out


def describe(msg: Any) -> str:
    """``TYPE {field=value, ...}`` with enum values by name (``NAME (number)``)."""
    named = named_fields(msg)
    parts = []
    for k, v in msg.to_dict().items():
        if k == "mavpackettype":
            continue
        parts.append(f"{k}={named[k]} ({v})" if k in named else f"{k}={v}")
    if "mode" in named and "mode" not in msg.to_dict():
        parts.append(f"mode={named['mode']}")
    return f"{msg.get_type()} {{{', '.join(parts)}}}"


class TrafficStats:
    """Counts, rates and latest values per (system id, message type).

    ``add(msg, t_s)`` with ``t_s`` the receive time (wall clock for a live link, the
    record time for a tlog). Bad frames and their bytes are counted for :meth:`verdict`.
    """

    def __init__(
        self, *, sysids: Iterable[int] = (), types: Iterable[str] = (), framing_bytes: int = 0
    ) -> None:
        self.sysids = frozenset(sysids)
        self.types = frozenset(t.upper() for t in types)
        self.framing_bytes = framing_bytes
        self.by_key: dict[tuple[int, str], _TypeStats] = {}
        self.total = 0  # messages that passed the filters
        self.valid = 0  # every valid message, filtered or not
        self.bad = 0
        self.good_bytes = 0
        self.bad_bytes = 0
        self.first_s = math.nan
        self.last_s = math.nan
        #: sysid -> why two senders seem to use it (see DuplicateWatch)
        self.duplicate_sysids: dict[int, str] = {}
        self._duplicates = DuplicateWatch()

    def accepts(self, msg: Any) -> bool:
        """True if ``msg`` passes the ``--sysid``/``--type`` filters."""
        if self.sysids and msg.get_srcSystem() not in self.sysids:
            return False
        return not self.types or msg.get_type() in self.types

    def add(self, msg: Any, t_s: float) -> bool:
        """Account for one message; False if it was filtered out or bad."""
        mtype = msg.get_type()
        if mtype == "BAD_DATA" or mtype.startswith("UNKNOWN_"):
            self.bad += 1
            data = getattr(msg, "data", None)
            if data is None:
                data = msg.get_msgbuf() or b""
            self.bad_bytes += len(data)
            if self.valid == 0 and self.bad >= EARLY_BAD_FRAMES:
                raise NotMavlinkError(self.verdict() or "not MAVLink")
            return False
        self.valid += 1
        self.good_bytes += len(msg.get_msgbuf() or b"") + self.framing_bytes
        self._watch(msg, t_s)
        if not self.accepts(msg):
            return False
        key = (msg.get_srcSystem(), mtype)
        st = self.by_key.get(key)
        if st is None:
            st = self.by_key[key] = _TypeStats(first_s=t_s)
        st.count += 1
        if st.events == 0 or t_s - st.last_s >= BURST_S:
            st.events += 1
            w = st.window
            w.append(t_s)
            while w and w[0] <= t_s - RATE_WINDOW_S:
                w.popleft()
            if t_s - st.first_s >= RATE_WINDOW_S:
                hz = len(w) / RATE_WINDOW_S
                if st.peak_hz is None or hz > st.peak_hz:
                    st.peak_hz = hz
        st.last_s = t_s
        st.last_msg = msg
        self.total += 1
        if math.isnan(self.first_s):
            self.first_s = t_s
        self.last_s = t_s
        return True

    def _watch(self, msg: Any, t_s: float) -> None:
        """Two senders as one sysid (its autopilot's frames only)."""
        if msg.get_srcComponent() != MAV_COMP_ID_AUTOPILOT1:
            return
        sysid = msg.get_srcSystem()
        why = self._duplicates.sequence(sysid, msg.get_seq())
        addr = getattr(msg, "_fleet_addr", None)  # a live UDP link's sender
        if why is None and addr is not None and msg.get_type() == "HEARTBEAT":
            why = self._duplicates.heartbeat(sysid, addr, t_s)
        if why is not None and sysid not in self.duplicate_sysids:
            self.duplicate_sysids[sysid] = why

    def warnings(self) -> list[str]:
        """What a user must know about the traffic (two vehicles on one sysid)."""
        return [
            f"two vehicles use sysid {sysid} ({why}): their messages are mixed in this "
            "view; give each vehicle its own system id"
            for sysid, why in sorted(self.duplicate_sysids.items())
        ]

    def verdict(self, total_bytes: int | None = None) -> str | None:
        """Why this input is not MAVLink, or None if it is.

        ``total_bytes``: the size of a file read whole (what is not in a valid frame is
        then bad, however the parser skipped it).
        """
        bad = self.bad_bytes
        if total_bytes is not None:
            bad = max(total_bytes - self.good_bytes, 0)
        if self.valid == 0:
            if total_bytes == 0 or (total_bytes is None and self.bad == 0):
                return "no MAVLink messages"
            return f"not MAVLink: no valid frame in {bad} bytes ({self.bad} bad frames)"
        if bad > self.good_bytes:
            return (
                f"not MAVLink: {bad} of {bad + self.good_bytes} bytes are not in valid frames "
                f"({self.valid} messages, {self.bad} bad frames)"
            )
        return None

    @staticmethod
    def rate(count: int, first_s: float, last_s: float) -> float | None:
        """(count - 1) / span, or None if the span is shorter than MIN_RATE_SPAN_S."""
        span = last_s - first_s
        if count < 2 or not span >= MIN_RATE_SPAN_S:
            return None
        return (count - 1) / span

    def rate_hz(self, key: tuple[int, str]) -> float | None:
        """Whole-span rate of ``key`` (bursts counted once; None under MIN_RATE_SPAN_S)."""
        st = self.by_key[key]
        return self.rate(st.events, st.first_s, st.last_s)

    def recent_rate_hz(self, key: tuple[int, str], now_s: float) -> float:
        """Rate of ``key`` over the last RATE_WINDOW_S seconds before ``now_s``."""
        st = self.by_key[key]
        n = sum(1 for t in st.window if t > now_s - RATE_WINDOW_S)
        span = min(RATE_WINDOW_S, max(now_s - st.first_s, 0.0))
        if n < 2 or span < MIN_RATE_SPAN_S:
            return 0.0
        return n / span if span < RATE_WINDOW_S else n / RATE_WINDOW_S

    def summary(self, source: str) -> dict[str, Any]:
        """The machine-readable summary printed by ``--json``."""
        systems: dict[str, dict[str, Any]] = {}
        for (sysid, mtype), st in sorted(self.by_key.items()):
            rate = self.rate_hz((sysid, mtype))
            systems.setdefault(str(sysid), {})[mtype] = {
                "count": st.count,
                "rate_hz": None if rate is None else round(rate, 3),
                "peak_rate_hz": None if st.peak_hz is None else round(st.peak_hz, 3),
                "latest": {k: _jsonable(v) for k, v in st.latest.items()},
                "named": dict(st.named),
            }
        span = self.last_s - self.first_s if self.total else 0.0
        return {
            "source": source,
            "messages": self.total,
            "bad_frames": self.bad,
            "duration_s": round(span, 3),
            "systems": systems,
            "duplicate_sysids": {str(k): v for k, v in sorted(self.duplicate_sysids.items())},
        }


def is_tlog(source: str) -> bool:
    """A telemetry log file (not a URL, not a serial device)."""
    if source.startswith("serial:"):
        return False
    return source.endswith((".tlog", ".tlog.raw")) or (
        os.path.isfile(source) and ":" not in os.path.basename(source)
    )


def is_serial_device(path: str) -> bool:
    """A character device (``/dev/ttyUSB0``, ``/dev/ttyACM0``, a pty)."""
    try:
        return stat.S_ISCHR(os.stat(path).st_mode)
    except OSError:
        return False


_SERIAL = re.compile(r"^serial:(?P<dev>.+?)(?:[:,@](?P<baud>\d+))?$")


def parse_serial(source: str, default_baud: int = 57600) -> tuple[str, int] | None:
    """``serial:DEVICE[:BAUD]`` (or ``,BAUD``), or a bare character device; else None."""
    m = _SERIAL.match(source)
    if m is not None:
        baud = int(m.group("baud") or default_baud)
        if baud <= 0:
            raise ValueError(f"SOURCE {source!r}: baud rate must be > 0")
        return m.group("dev"), baud
    if is_serial_device(source):
        return source, default_baud
    return None


class _UdpinConnection:
    """A ``udpin:`` source read with our own socket (the subset of pymavlink's connection
    that :func:`iter_messages` uses): every message carries its sender's address
    (``_fleet_addr``), which pymavlink's server mode does not tell per message, so that
    two vehicles sending as one sysid are seen."""

    def __init__(self, source: str, host: str, port: int) -> None:
        import socket

        self._socket_timeout = socket.timeout
        self.mavlink = mavutil_v2().mavlink
        self.parser = self.mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:  # without SO_REUSEADDR (pymavlink sets it): a port another process listens on
            self.sock.bind((host or "0.0.0.0", port))  # is refused, not split between us
        except OSError as exc:
            self.sock.close()
            raise ValueError(
                f"SOURCE {source!r}: UDP port {port} is in use ({exc.strerror}): another "
                "process listens there (a SITL, a ground station, another fleet inspect or "
                "fleet run), and the two would split its traffic"
            ) from None
        self.pending: deque[Any] = deque()

    def recv_match(self, blocking: bool = True, timeout: float | None = None) -> Any:
        deadline = time.monotonic() + (timeout or 0.0)
        while not self.pending:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self.sock.settimeout(remaining)
            try:
                data, addr = self.sock.recvfrom(65535)
            except self._socket_timeout:
                return None
            try:
                msgs = self.parser.parse_buffer(data) or []
            except Exception:  # pymavlink raises on some malformed input even when robust
                msgs = [self.mavlink.MAVLink_bad_data(bytearray(data), "unparsable datagram")]
            if self.parser.buf_len():  # a datagram holds whole frames: drop a torn one
                self.parser.buf = bytearray()
                self.parser.buf_index = 0
                self.parser.expected_length = self.mavlink.HEADER_LEN_V1 + 2
            for m in msgs:
                m._fleet_addr = addr[:2]
                self.pending.append(m)
        return self.pending.popleft()

    def close(self) -> None:
        self.sock.close()


def _udpin_address(source: str) -> tuple[str, int] | None:
    scheme, _, rest = source.partition(":")
    host, _, port_text = rest.rpartition(":")
    if scheme != "udpin" or not port_text.isdigit() or not 0 < int(port_text) < 65536:
        return None
    return host, int(port_text)


def _open(source: str, baud: int) -> Any:
    mavutil = mavutil_v2()

    serial = parse_serial(source, baud)
    try:
        if serial is not None:
            try:
                import serial as _pyserial  # noqa: F401 - pymavlink's serial backend
            except ImportError:
                raise ValueError(
                    f"SOURCE {source!r}: serial ports need pyserial "
                    "(pip install 'ready-bid-go[serial]')"
                ) from None
            return mavutil.mavlink_connection(
                serial[0], baud=serial[1], source_system=255, source_component=191
            )
        if is_tlog(source):  # streamed: pymavlink's mmap reader indexes (and trips on)
            return mavutil.mavlogfile(source)  # a whole non-MAVLink file when opened
        udpin = _udpin_address(source)
        if udpin is not None:
            return _UdpinConnection(source, *udpin)
        return mavutil.mavlink_connection(source, source_system=255, source_component=191)
    except (OSError, ValueError) as exc:
        if isinstance(exc, ValueError) and str(exc).startswith("SOURCE"):
            raise
        raise ValueError(f"cannot open SOURCE {source!r}: {exc}") from exc


def iter_messages(
    source: str, *, duration_s: float | None = None, baud: int = 57600
) -> Iterator[tuple[Any, float]]:
    """(message, time) pairs from a tlog (record times) or a live source (wall clock)."""
    conn = _open(source, baud)
    try:
        if is_tlog(source):
            _check_head(source)
            while (msg := conn.recv_match()) is not None:
                yield msg, float(getattr(msg, "_timestamp", 0.0))
            return
        deadline = math.inf if duration_s is None else time.monotonic() + duration_s
        while time.monotonic() < deadline:
            timeout = min(0.2, max(deadline - time.monotonic(), 0.0))
            msg = conn.recv_match(blocking=True, timeout=timeout)
            if msg is not None:
                yield msg, time.time()
            else:
                yield None, time.time()  # a tick, so live views can refresh
    finally:
        conn.close()


def _is_valid(msg: Any) -> bool:
    mtype = msg.get_type()
    return mtype != "BAD_DATA" and not mtype.startswith("UNKNOWN_")


def _check_head(path: str) -> None:
    """Refuse a file whose first :data:`EARLY_BAD_BYTES` hold no valid MAVLink frame.

    pymavlink's log reader skips most noise silently (few BAD_DATA frames), so a large
    file of noise would otherwise be read whole before it is found not to be MAVLink.
    """
    from pymavlink.dialects.v20 import ardupilotmega as common

    with open(path, "rb") as f:
        head = f.read(EARLY_BAD_BYTES)
    if len(head) < EARLY_BAD_BYTES:
        return  # small: the whole read is quick and its verdict exact
    parser = common.MAVLink(None)
    parser.robust_parsing = True
    try:
        msgs = parser.parse_buffer(head) or []
    except common.MAVError:
        msgs = []
    # Noise holds the odd frame whose CRC happens to match: ask for a real share of frames.
    good = sum(len(m.get_msgbuf() or b"") for m in msgs if _is_valid(m))
    if good * 10 < len(head):
        raise NotMavlinkError(
            f"not MAVLink: {len(head) - good} of the first {len(head)} bytes are not in "
            "valid frames"
        )


def check_mavlink(stats: TrafficStats, source: str) -> None:
    """Raise :class:`NotMavlinkError` if what ``stats`` saw of ``source`` is not MAVLink."""
    size = os.path.getsize(source) if is_tlog(source) and os.path.isfile(source) else None
    why = stats.verdict(size)
    if why is not None:
        raise NotMavlinkError(f"SOURCE {source!r}: {why}")


def summarise(
    source: str,
    *,
    sysids: Iterable[int] = (),
    types: Iterable[str] = (),
    duration_s: float | None = None,
) -> dict[str, Any]:
    """The ``--json`` summary of ``source`` (a whole tlog, or a live link for a while)."""
    stats = TrafficStats(
        sysids=sysids, types=types, framing_bytes=TLOG_STAMP_BYTES if is_tlog(source) else 0
    )
    try:
        for msg, t in iter_messages(source, duration_s=duration_s):
            if msg is not None:
                stats.add(msg, t)
    except NotMavlinkError as exc:
        raise NotMavlinkError(f"SOURCE {source!r}: {exc}") from None
    check_mavlink(stats, source)
    return stats.summary(source)
