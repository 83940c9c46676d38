"""A UDP endpoint for asyncio that reads a socket's backlog, not one datagram per iteration.

:meth:`asyncio.loop.create_datagram_endpoint` reads one datagram each time the event loop
finds the socket readable, so a socket can be read at most once per loop iteration. A
vehicle streaming 16 messages a second outruns that as soon as an iteration takes more
than about 60 ms (a loaded process with hundreds of vehicles): its queue in the kernel
grows, every message (a COMMAND_ACK too) arrives seconds late, and once the receive buffer
is full the kernel drops datagrams. An autopilot or a GCS reads its socket dry instead;
:func:`open_udp` does the same when the socket has a backlog. It reads one datagram per
wake-up, as asyncio does, so a loop that keeps up is served as before: the two or three
datagrams a vehicle sends at once wait for the next iteration, behind the timers (the
clock's pacer among them). But every :data:`PROBE_EVERY` wake-ups, and after more than
:data:`LAG_S` without one, it reads up to :data:`DRAIN_MAX`; when that finds a backlog
(:data:`BACKLOG` or more), it goes on reading that much at each wake-up until the backlog
is gone.

It is the datagram endpoint of the controller's MAVLink link (udpin and udpout), on the
loops that have ``add_reader`` (the selector loops and uvloop).
"""

from __future__ import annotations

import asyncio
import socket
from typing import Any

__all__ = ["BACKLOG", "DRAIN_MAX", "LAG_S", "PROBE_EVERY", "UdpTransport", "open_udp"]

#: The most datagrams one wake-up reads from one socket (so one busy socket cannot
#: starve the loop).
DRAIN_MAX = 64
#: Wall seconds between two wake-ups of a socket after which a backlog is read.
LAG_S = 0.1
#: Every how many wake-ups a socket is tried for a backlog.
PROBE_EVERY = 8
#: How many datagrams in one wake-up make a backlog (fewer: a vehicle's burst).
BACKLOG = 4
_MAX_DATAGRAM = 65535


class UdpTransport(asyncio.DatagramTransport):
    """The transport :func:`open_udp` hands its protocol: ``sendto``, ``close``,
    ``is_closing``, ``abort`` and ``get_extra_info("sockname"/"peername"/"socket")``.

    A send that the socket cannot take at once (its buffer full) is dropped, as UDP may,
    and reported to ``error_received``: nothing is queued behind a congested socket.
    """

    def __init__(
        self,
        loop: asyncio.AbstractEventLoop,
        sock: socket.socket,
        protocol: asyncio.DatagramProtocol,
        connected: bool,
    ) -> None:
        super().__init__()
        self._loop = loop
        self._sock = sock
        self._protocol = protocol
        self._connected = connected
        self._closing = False
        self._extra: dict[str, Any] = {"socket": sock, "sockname": sock.getsockname()}
        if connected:
            self._extra["peername"] = sock.getpeername()
        self._last_wake = -float("inf")
        self._wakes = 0
        self._draining = False  # the last wake-up found a backlog
        loop.add_reader(sock.fileno(), self._read_ready)

    def _read_ready(self) -> None:
        sock, protocol = self._sock, self._protocol
        now = self._loop.time()
        late, self._last_wake = now - self._last_wake > LAG_S, now
        probe = self._wakes % PROBE_EVERY == 0
        self._wakes += 1
        limit = DRAIN_MAX if self._draining or late or probe else 1
        n = 0
        while n < limit and not self._closing:
            try:
                data, addr = sock.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ICMP port unreachable, reported on the next read
                protocol.error_received(exc)
            else:
                protocol.datagram_received(data, addr)
            n += 1
        self._draining = n >= BACKLOG

    def sendto(self, data: Any, addr: Any = None) -> None:
        if self._closing:
            return
        try:
            if self._connected:
                self._sock.send(data)
            else:
                self._sock.sendto(data, addr)
        except OSError as exc:  # (BlockingIOError too: the datagram is dropped)
            self._protocol.error_received(exc)

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return self._extra.get(name, default)

    def is_closing(self) -> bool:
        return self._closing

    def close(self) -> None:
        if self._closing:
            return
        self._closing = True
        self._loop.remove_reader(self._sock.fileno())
        self._sock.close()
        self._loop.call_soon(self._protocol.connection_lost, None)

    def abort(self) -> None:
        self.close()

    def get_write_buffer_size(self) -> int:
        return 0


async def open_udp(
    protocol: asyncio.DatagramProtocol,
    *,
    local_addr: tuple[str, int] | None = None,
    remote_addr: tuple[str, int] | None = None,
    sock: socket.socket | None = None,
) -> UdpTransport:
    """Bind (``local_addr``, or a bound ``sock`` taken over) and/or connect
    (``remote_addr``) a UDP socket and serve ``protocol`` from it; its transport.

    Raises:
        OSError: the address cannot be bound or resolved.
    """
    loop = asyncio.get_running_loop()
    if sock is None:
        host = (local_addr or remote_addr or ("0.0.0.0", 0))[0]
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        if local_addr is not None:
            sock.bind(local_addr)
        if remote_addr is not None:
            sock.connect(remote_addr)
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    transport = UdpTransport(loop, sock, protocol, connected=remote_addr is not None)
    protocol.connection_made(transport)
    return transport
