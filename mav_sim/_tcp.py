"""TCP serial ports, ArduPilot SITL style: one client at a time per port.

``arducopter -I i`` serves MAVLink on TCP ``5760 + 10 i`` (SERIAL0) and ``5762 + 10 i``
(SERIAL1). Each port talks to one client: a second client connects (the kernel accepts it)
but gets no data and is not heard until the first one leaves; then the oldest waiting
client takes over. :class:`TcpSerial` does the same. Frames are cut from the byte stream
and handed to a :class:`~mav_sim._link.Link` for decoding (signing checks included), so the
fleet treats a serial port like any other link.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable, Iterable
from typing import Any

from mav_sim._link import Link, Tlog

__all__ = ["FanOut", "TcpSerial", "take_frames"]

_MAX_BUFFER = 1 << 16


def take_frames(buf: bytearray) -> bytes:
    """Remove the complete MAVLink frames at the front of ``buf`` and return them.

    Garbage before a frame start is dropped; an incomplete frame stays in ``buf``.
    """
    out = bytearray()
    i, n = 0, len(buf)
    while i < n:
        b = buf[i]
        if b not in (0xFD, 0xFE):
            j = min((k for k in (buf.find(b"\xfd", i), buf.find(b"\xfe", i)) if k >= 0), default=n)
            i = j
            continue
        if b == 0xFD:
            if i + 3 > n:
                break
            size = 12 + buf[i + 1] + (13 if buf[i + 2] & 1 else 0)
        else:
            if i + 2 > n:
                break
            size = 8 + buf[i + 1]
        if i + size > n:
            break
        out += buf[i : i + size]
        i += size
    del buf[:i]
    return bytes(out)


class _Client(asyncio.Protocol):
    def __init__(self, serial: TcpSerial) -> None:
        self.serial = serial
        self.transport: asyncio.Transport | None = None
        self.buf = bytearray()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.serial._joined(self)

    def data_received(self, data: bytes) -> None:
        self.serial._received(self, data)

    def connection_lost(self, exc: Exception | None) -> None:
        self.serial._left(self)


class TcpSerial:
    """One TCP serial port of some vehicles (a :class:`Link` look-alike for the fleet).

    Parameters
    ----------
    host, port : str, int
        Where it listens.
    on_message : callable
        ``(link, msg, addr)`` for every decoded frame (``link`` is the decoding Link, whose
        ``vehicles`` dict is this port's).
    signing_key : bytes or None
        As for :class:`Link`.
    tlog : Tlog or None
        Tap for every frame sent and received.
    """

    def __init__(
        self,
        *,
        host: str,
        port: int,
        on_message: Callable[[Link, Any, tuple[str, int]], None],
        signing_key: bytes | None = None,
        tlog: Tlog | None = None,
    ) -> None:
        self.host = host
        self.port = port
        self.decoder = Link(
            remote=(host, port), on_message=on_message, signing_key=signing_key, tlog=tlog
        )
        self.vehicles = self.decoder.vehicles
        self._tlog = tlog
        self._server: asyncio.AbstractServer | None = None
        self._clients: list[_Client] = []  # [0] is the one served
        self.tx_frames = 0
        self.clients_seen = 0

    # the parts of Link the fleet uses -------------------------------------------------

    @property
    def remote(self) -> tuple[str, int]:
        """``(host, port)`` of the listening socket."""
        return (self.host, self.port)

    @property
    def last_gcs_heartbeat_wall_s(self) -> float | None:
        """Wall time of the last GCS HEARTBEAT heard on this port."""
        return self.decoder.last_gcs_heartbeat_wall_s

    @property
    def rejected_unsigned(self) -> int:
        """Frames dropped by the signing checks."""
        return self.decoder.rejected_unsigned

    @property
    def rx_bad(self) -> int:
        """Frames that failed to decode or broke a handler."""
        return self.decoder.rx_bad

    @property
    def waiting_clients(self) -> int:
        """Clients connected but not served (a second client while the first is there)."""
        return max(0, len(self._clients) - 1)

    async def start(self) -> None:
        """Listen (raises OSError if the port is taken)."""
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(
            lambda: _Client(self), self.host, self.port, reuse_address=True
        )

    def close(self) -> None:
        """Stop listening and drop every client."""
        if self._server is not None:
            self._server.close()
            self._server = None
        for c in self._clients:
            if c.transport is not None:
                c.transport.close()
        self._clients.clear()

    def send(self, buf: bytes) -> None:
        """Send one frame to the served client (nothing if none is connected)."""
        if not self._clients:
            return
        t = self._clients[0].transport
        if t is None or t.is_closing():
            return
        t.write(buf)
        self.tx_frames += 1
        if self._tlog is not None:
            self._tlog.write(buf)

    # client bookkeeping --------------------------------------------------------------

    def _joined(self, client: _Client) -> None:
        self._clients.append(client)
        self.clients_seen += 1

    def _left(self, client: _Client) -> None:
        if client in self._clients:
            self._clients.remove(client)

    def _received(self, client: _Client, data: bytes) -> None:
        if not self._clients or self._clients[0] is not client:
            return  # a waiting client is not heard
        client.buf += data
        frames = take_frames(client.buf)
        if len(client.buf) > _MAX_BUFFER:  # a stream of garbage: keep the tail only
            del client.buf[:-1024]
        if frames:
            peer = client.transport.get_extra_info("peername") if client.transport else None
            addr = (str(peer[0]), int(peer[1])) if peer else (self.host, 0)
            self.decoder.datagram_received(frames, addr)


class FanOut:
    """The ``file`` of a vehicle's encoder when it has several serial ports: every write
    goes to each of them (streams and ACKs are shared, unlike real per-port streams)."""

    __slots__ = ("_ports",)

    def __init__(self, ports: Iterable[TcpSerial]) -> None:
        self._ports = tuple(ports)

    def write(self, buf: bytes) -> None:
        for port in self._ports:
            with contextlib.suppress(OSError):
                port.send(buf)
