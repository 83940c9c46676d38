"""UDP links, SITL style, and the .tlog tap.

A link is one UDP socket bound to ``host:0``. It sends every frame of its vehicles to its
default remote (``host:base_port+i``, or the shared ``host:port``) and to every address
that has talked to it in the last 10 s, the way PX4 SITL and pymavlink ``udpin`` do. Each
datagram is split into frames and decoded on its own (a truncated frame never eats into
the next datagram), then routed by ``target_system``.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import struct
import time
from collections.abc import Callable, Iterator
from typing import IO, Any, cast

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = ["Link", "Tlog", "mavlink2", "setup_signing", "split_frames"]

REMOTE_TTL_S = 10.0
SIGNING_EPOCH_S = 1420070400  # 2015-01-01, MAVLink 2 signing timestamps count 10 us from it
_ALWAYS_ALLOWED_UNSIGNED = frozenset({0, 109})  # HEARTBEAT, RADIO_STATUS


def signing_timestamp() -> int:
    """The current MAVLink 2 signing timestamp (10 us units since 2015-01-01)."""
    return int((time.time() - SIGNING_EPOCH_S) * 100_000)


class _WallClockSigning(mavlink2.MAVLinkSigning):  # type: ignore[misc]
    """Outgoing signing state whose timestamp never falls behind the wall clock.

    pymavlink starts from a fixed value and adds 1 per frame, so after a long run a
    vehicle's frames carry timestamps far in the past, and a GCS that restarts refuses
    them as a stale new stream (MAVLink's one-minute rule). Reading gives
    ``max(last + 1, now)``; pymavlink's ``+= 1`` after each frame stores the use.
    """

    def __init__(self) -> None:
        self._last = 0
        super().__init__()

    @property  # type: ignore[override]
    def timestamp(self) -> int:
        now = signing_timestamp()
        return now if now > self._last else self._last + 1

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._last = max(self._last, value - 1)


def setup_signing(mav: Any, key: bytes, link_id: int) -> None:
    """Sign everything ``mav`` (a vehicle's encoder) sends, with wall-clock timestamps."""
    mav.signing = _WallClockSigning()
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id


class _SignedParser(mavlink2.MAVLink):  # type: ignore[misc]
    """pymavlink's parser with a signature check that verifies the signature first.

    Work-round: pymavlink's ``check_signature`` records a frame's timestamp as its
    stream's latest *before* comparing the signature, so one badly signed frame with a
    far-future timestamp would lock the real controller out for good. Here only a proven
    signature moves a stream. Replays across a restart of the emulator: the accepted
    timestamps are not persisted; instead a stream the link has not seen yet must carry a
    timestamp no older than the link's own start (wall clock). A controller signs with
    timestamps that never fall behind its wall clock (fleet_controller does), so its
    frames sent after the restart pass, while any frame captured before the restart is
    older than the restart and refused. (Clock skew between machines only delays a new
    stream by the skew.)
    """

    def __init__(self) -> None:
        super().__init__(None)
        self.started_ticks = signing_timestamp()
        self._failed = False

    def check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        key = self.signing.secret_key
        assert key is not None
        expected = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            self._failed = True
            return False
        stamp = int.from_bytes(msgbuf[-12:-6], "little")
        stream = (msgbuf[-13], src_system, src_component)
        latest = self.signing.stream_timestamps.get(stream)
        if stamp <= (self.started_ticks - 1 if latest is None else latest):
            self._failed = True
            return False
        self.signing.stream_timestamps[stream] = stamp
        return True

    def allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        """pymavlink's ``allow_unsigned_callback``, also called after a failed check: a
        badly signed or replayed frame is never let through; an unsigned HEARTBEAT or
        RADIO_STATUS is."""
        if self._failed:
            self._failed = False
            return False
        return msg_id in _ALWAYS_ALLOWED_UNSIGNED


def split_frames(data: bytes) -> Iterator[bytes]:
    """The complete MAVLink v1/v2 frames in one datagram; garbage is skipped."""
    i, n = 0, len(data)
    while i < n:
        b = data[i]
        if b == 0xFD:
            if i + 10 > n:
                return
            size = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        elif b == 0xFE:
            if i + 6 > n:
                return
            size = 8 + data[i + 1]
        else:
            nxt = [j for j in (data.find(b"\xfd", i), data.find(b"\xfe", i)) if j >= 0]
            if not nxt:
                return
            i = min(nxt)
            continue
        if i + size > n:
            return
        yield data[i : i + size]
        i += size


class Tlog:
    """MAVProxy .tlog writer: each record is a big-endian uint64 Unix time (us) + a frame."""

    __slots__ = ("_file", "frames")

    def __init__(self, path: str) -> None:
        self._file: IO[bytes] | None = open(path, "wb")  # noqa: SIM115 - closed by close()
        self.frames = 0

    def write(self, frame: bytes) -> None:
        """Append one frame stamped with the current wall-clock time."""
        if self._file is not None:
            self._file.write(struct.pack(">Q", int(time.time() * 1e6)) + frame)
            self.frames += 1

    def close(self) -> None:
        """Flush and close the file."""
        if self._file is not None:
            self._file.close()
            self._file = None


class _Tx:
    """The ``file`` of a vehicle's pymavlink encoder: writes go out on the link."""

    __slots__ = ("_link",)

    def __init__(self, link: Link) -> None:
        self._link = link

    def write(self, buf: bytes) -> None:
        self._link.send(buf)


class Link(asyncio.DatagramProtocol):
    """One UDP endpoint serving one or more vehicles (told apart by system id).

    Parameters
    ----------
    remote : (str, int)
        Where the link sends by default.
    on_message : callable
        ``(link, msg, addr)`` for every decoded frame.
    signing_key : bytes or None
        When set, frames that are unsigned or badly signed are dropped (except HEARTBEAT
        and RADIO_STATUS) and counted in :attr:`rejected_unsigned`.
    tlog : Tlog or None
        Tap for every frame sent and received.
    wall_time_s : callable, default ``time.monotonic``
        Wall seconds, for forgetting remotes not heard for a while (the fleet gives its
        event loop's time).
    """

    def __init__(
        self,
        *,
        remote: tuple[str, int],
        on_message: Callable[[Link, Any, tuple[str, int]], None],
        signing_key: bytes | None = None,
        tlog: Tlog | None = None,
        wall_time_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self.remote = remote
        self._wall = wall_time_s
        self._on_message = on_message
        self._tlog = tlog
        self.transport: asyncio.DatagramTransport | None = None
        self._remotes: dict[tuple[str, int], float] = {}
        self.parser = _SignedParser()
        if signing_key is not None:
            self.parser.signing.secret_key = signing_key
            self.parser.signing.allow_unsigned_callback = self.parser.allow_unsigned
        self.vehicles: dict[int, Any] = {}
        self.last_gcs_heartbeat_wall_s: float | None = None
        self.rx_frames = 0
        self.rx_bad = 0
        self.tx_frames = 0

    # asyncio.DatagramProtocol -------------------------------------------------------

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        now = self._wall()
        self._remotes[addr] = now
        for frame in split_frames(data):
            try:
                msg = self.parser.decode(bytearray(frame))
            except Exception:  # any malformed or rejected frame: count it, keep serving
                self.rx_bad += 1
                continue
            self.rx_frames += 1
            if self._tlog is not None:
                self._tlog.write(frame)
            try:
                self._on_message(self, msg, addr)
            except Exception:  # a message that breaks a handler must not stop the link
                self.rx_bad += 1

    def error_received(self, exc: Exception) -> None:
        pass  # ICMP port unreachable while nobody listens yet: keep sending, like SITL

    # sending -------------------------------------------------------------------------

    @property
    def local_port(self) -> int:
        """The UDP port this link's socket is bound to."""
        assert self.transport is not None
        return int(self.transport.get_extra_info("sockname")[1])

    @property
    def rejected_unsigned(self) -> int:
        """Frames dropped because they were unsigned, badly signed or replayed."""
        return int(self.parser.signing.reject_count)

    def tx(self) -> _Tx:
        """A file-like sink for a vehicle's pymavlink encoder."""
        return _Tx(self)

    def send(self, buf: bytes) -> None:
        """Send one frame to the default remote and every recently seen remote."""
        t = self.transport
        if t is None or t.is_closing():
            return
        t.sendto(buf, self.remote)
        if self._remotes:
            now = self._wall()
            for addr, seen in list(self._remotes.items()):
                if now - seen > REMOTE_TTL_S:
                    del self._remotes[addr]
                elif addr != self.remote:
                    t.sendto(buf, addr)
        self.tx_frames += 1
        if self._tlog is not None:
            self._tlog.write(buf)
