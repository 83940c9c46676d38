"""UDP links, SITL style, and the .tlog tap.

A link is one UDP socket bound to ``host:0``. It sends every frame of its vehicles to its
default remote (``host:base_port+i``, or the shared ``host:port``) and to every address
that has talked to it in the last 10 s, the way PX4 SITL and pymavlink ``udpin`` do. Each
datagram is split into frames and decoded on its own (a truncated frame never eats into
the next datagram), then routed by ``target_system``.
"""

from __future__ import annotations

import asyncio
import os
import struct
import time
from collections.abc import Callable, Iterator
from typing import IO, Any, cast

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

__all__ = ["Link", "Tlog", "mavlink2", "split_frames"]

REMOTE_TTL_S = 10.0
SIGNING_EPOCH_S = 1420070400  # 2015-01-01, MAVLink 2 signing timestamps count 10 us from it
_ALWAYS_ALLOWED_UNSIGNED = frozenset({0, 109})  # HEARTBEAT, RADIO_STATUS


def signing_timestamp() -> int:
    """The current MAVLink 2 signing timestamp (10 us units since 2015-01-01)."""
    return int((time.time() - SIGNING_EPOCH_S) * 100_000)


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
    """

    def __init__(
        self,
        *,
        remote: tuple[str, int],
        on_message: Callable[[Link, Any, tuple[str, int]], None],
        signing_key: bytes | None = None,
        tlog: Tlog | None = None,
    ) -> None:
        self.remote = remote
        self._on_message = on_message
        self._tlog = tlog
        self.transport: asyncio.DatagramTransport | None = None
        self._remotes: dict[tuple[str, int], float] = {}
        self.parser = mavlink2.MAVLink(None)
        if signing_key is not None:
            self.parser.signing.secret_key = signing_key
            self.parser.signing.timestamp = signing_timestamp()
            self.parser.signing.allow_unsigned_callback = _allow_unsigned
        self.vehicles: dict[int, Any] = {}
        self.last_gcs_heartbeat_wall_s: float | None = None
        self.rx_frames = 0
        self.rx_bad = 0
        self.tx_frames = 0

    # asyncio.DatagramProtocol -------------------------------------------------------

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        now = time.monotonic()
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
        """Frames dropped because they were unsigned or badly signed."""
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
            now = time.monotonic()
            for addr, seen in list(self._remotes.items()):
                if now - seen > REMOTE_TTL_S:
                    del self._remotes[addr]
                elif addr != self.remote:
                    t.sendto(buf, addr)
        self.tx_frames += 1
        if self._tlog is not None:
            self._tlog.write(buf)


def _allow_unsigned(mav: Any, msg_id: int) -> bool:
    return msg_id in _ALWAYS_ALLOWED_UNSIGNED
