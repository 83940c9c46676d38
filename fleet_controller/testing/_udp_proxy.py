"""A fault-injecting UDP proxy: datagram loss, duplication, reordering and delay, seeded.

Put it between vehicles and the controller to see what a bad radio link does::

    proxy = UdpProxy(target=("127.0.0.1", agent_port), impairment=Impairment(loss=0.2))
    async with proxy:
        ...  # vehicles send to proxy.port; their replies come back from it

The proxy listens on ``port`` (the vehicle side, bound on entry or handed in as a bound
socket) and forwards each datagram to ``target`` from a second socket; what comes back
from ``target`` goes to the last address that spoke on the vehicle side. Each direction
draws its own fate per datagram from one seeded :class:`random.Random`, so a run is
repeatable up to the event loop's timing. Everything stays on loopback unless told
otherwise; nothing is sent anywhere but ``target`` and the vehicle side's peer.
"""

from __future__ import annotations

import asyncio
import math
import random
import socket
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = ["Impairment", "ProxyStats", "UdpProxy"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Impairment:
    """What happens to datagrams in one direction (probabilities per datagram).

    Parameters
    ----------
    loss : float, default 0
        Dropped.
    duplicate : float, default 0
        Sent twice (the copy after ``delay_s`` more).
    reorder : float, default 0
        Held back by ``reorder_delay_s`` so that later datagrams overtake it.
    delay_s : float, default 0
        Fixed one-way delay (wall seconds).
    jitter_s : float, default 0
        Extra uniform random delay in ``[0, jitter_s]``.
    reorder_delay_s : float, default 0.05
        How long a reordered datagram is held.
    """

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    reorder_delay_s: float = 0.05

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder"):
            p = getattr(self, name)
            if not (isinstance(p, int | float) and 0.0 <= p <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")
        for name in ("delay_s", "jitter_s", "reorder_delay_s"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")


@dataclass(slots=True)
class ProxyStats:
    """Datagrams seen, dropped, duplicated and reordered in one direction."""

    received: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    sent: int = 0


class _Side(asyncio.DatagramProtocol):
    def __init__(self, proxy: UdpProxy, *, vehicle_side: bool) -> None:
        self._proxy = proxy
        self._vehicle_side = vehicle_side
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._proxy._received(data, addr, vehicle_side=self._vehicle_side)

    def error_received(self, exc: Exception) -> None:
        pass  # ICMP port unreachable while the far end is not up: keep relaying


@dataclass(slots=True)
class _Direction:
    impairment: Impairment
    stats: ProxyStats = field(default_factory=ProxyStats)


class UdpProxy:
    """A lossy/duplicating/reordering/delaying UDP relay (an async context manager).

    Parameters
    ----------
    target : (str, int)
        Where datagrams from the vehicle side go (e.g. the controller's ``udpin`` port).
    impairment : Impairment
        Applied vehicle -> target, and target -> vehicle unless ``back`` is given.
    back : Impairment or None
        Applied target -> vehicle.
    seed : int, default 0
        Seeds the fates.
    host : str, default "127.0.0.1"
        Address the vehicle-side socket binds (with ``port``; 0 picks a free port).
    port : int, default 0
        Vehicle-side port.
    sock : socket.socket or None
        An already bound UDP socket for the vehicle side (overrides host/port).
    drop : callable or None
        ``drop(datagram, from_vehicle) -> bool``: True drops that datagram (counted in
        ``dropped``) before the impairment's fates are drawn: a targeted fault, such as
        every try of one command.
    """

    def __init__(
        self,
        target: tuple[str, int],
        impairment: Impairment | None = None,
        *,
        back: Impairment | None = None,
        seed: int = 0,
        host: str = "127.0.0.1",
        port: int = 0,
        sock: socket.socket | None = None,
        drop: Callable[[bytes, bool], bool] | None = None,
    ) -> None:
        imp = impairment if impairment is not None else Impairment()
        self.target = target
        self.up = _Direction(imp)  # vehicle -> target
        self.down = _Direction(back if back is not None else imp)  # target -> vehicle
        self._rng = random.Random(seed)
        self._drop = drop
        self._host, self._port, self._sock = host, port, sock
        self._front: _Side | None = None
        self._back: _Side | None = None
        self._peer: tuple[str, int] | None = None
        self._timers: set[asyncio.TimerHandle] = set()
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def port(self) -> int:
        """The vehicle-side port (after entering)."""
        assert self._front is not None and self._front.transport is not None
        return int(self._front.transport.get_extra_info("sockname")[1])

    async def __aenter__(self) -> UdpProxy:
        loop = self._loop = asyncio.get_running_loop()
        front = _Side(self, vehicle_side=True)
        if self._sock is not None:
            await loop.create_datagram_endpoint(lambda: front, sock=self._sock)
        else:
            await loop.create_datagram_endpoint(lambda: front, local_addr=(self._host, self._port))
        self._front = front
        back = _Side(self, vehicle_side=False)
        try:
            await loop.create_datagram_endpoint(lambda: back, local_addr=(self.target[0], 0))
        except BaseException:
            self._close()
            raise
        self._back = back
        return self

    async def __aexit__(self, *exc: object) -> None:
        self._close()
        await asyncio.sleep(0)

    def _close(self) -> None:
        for timer in self._timers:
            timer.cancel()
        self._timers.clear()
        for side in (self._front, self._back):
            if side is not None and side.transport is not None:
                side.transport.close()

    def _received(self, data: bytes, addr: tuple[str, int], *, vehicle_side: bool) -> None:
        if vehicle_side:
            self._peer = addr
            direction, side, dest = self.up, self._back, self.target
        else:
            if addr != self.target or self._peer is None:
                return  # only the target talks back through us
            direction, side, dest = self.down, self._front, self._peer
        stats, imp = direction.stats, direction.impairment
        stats.received += 1
        if self._drop is not None and self._drop(data, vehicle_side):
            stats.dropped += 1
            return
        rng = self._rng
        if rng.random() < imp.loss:
            stats.dropped += 1
            return
        delay = imp.delay_s + (rng.uniform(0.0, imp.jitter_s) if imp.jitter_s else 0.0)
        if rng.random() < imp.reorder:
            stats.reordered += 1
            delay += imp.reorder_delay_s
        copies = 2 if rng.random() < imp.duplicate else 1
        stats.duplicated += copies - 1
        for k in range(copies):
            self._send_later(side, data, dest, delay + k * max(imp.delay_s, 0.001), stats)

    def _send_later(
        self,
        side: _Side | None,
        data: bytes,
        dest: tuple[str, int],
        delay: float,
        stats: ProxyStats,
    ) -> None:
        if side is None or side.transport is None:
            return
        transport = side.transport
        if delay <= 0:
            self._send(transport, data, dest, stats)
            return
        assert self._loop is not None
        timer: asyncio.TimerHandle | None = None

        def fire() -> None:
            self._timers.discard(timer)  # type: ignore[arg-type]
            self._send(transport, data, dest, stats)

        timer = self._loop.call_later(delay, fire)
        self._timers.add(timer)

    @staticmethod
    def _send(
        transport: asyncio.DatagramTransport, data: bytes, dest: tuple[str, int], stats: ProxyStats
    ) -> None:
        if not transport.is_closing():
            transport.sendto(data, dest)
            stats.sent += 1
