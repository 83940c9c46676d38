"""A TCP proxy that cuts its connections on demand: :class:`TcpCutter` (fault tests).

Put it between a client and a server (an MQTT client and its broker)::

    async with TcpCutter("127.0.0.1", broker_port) as cutter:
        bus = MqttBus(f"mqtt://127.0.0.1:{cutter.port}/fleet")
        ...
        await cutter.cut()          # every live connection is aborted (both sides)
        cutter.refuse = True        # new connections are accepted and closed at once
        cutter.refuse = False
        await cutter.wait_connections(1)   # the client is back

It forwards bytes unchanged (TLS goes through end to end) and listens on 127.0.0.1 only.
"""

from __future__ import annotations

import asyncio
from types import TracebackType

__all__ = ["TcpCutter"]

_CHUNK = 64 * 1024


class _Pipe:
    """One proxied connection: client <-> target, two pumps."""

    __slots__ = ("client", "target", "tasks")

    def __init__(self, client: asyncio.StreamWriter, target: asyncio.StreamWriter) -> None:
        self.client = client
        self.target = target
        self.tasks: list[asyncio.Task[None]] = []

    def abort(self) -> None:
        for w in (self.client, self.target):
            w.transport.abort()

    def close(self) -> None:
        for w in (self.client, self.target):
            w.close()  # what is buffered is still sent


class TcpCutter:
    """A TCP proxy from ``127.0.0.1:port`` to ``target_host:target_port``.

    Args:
        target_host: Where connections are forwarded.
        target_port: Its port.
        port: The port to listen on (0: a free one; see :attr:`port` once entered).

    Attributes:
        refuse: While True, a new connection is accepted and closed at once (the server
            looks down). Live connections are not touched; :meth:`cut` them.
        accepted: Connections forwarded so far.
        refused: Connections closed because of :attr:`refuse`.
        cuts: Connections aborted by :meth:`cut`.
    """

    def __init__(self, target_host: str, target_port: int, *, port: int = 0) -> None:
        self.target_host = target_host
        self.target_port = target_port
        self.host = "127.0.0.1"
        self._port = port
        self.refuse = False
        self.accepted = 0
        self.refused = 0
        self.cuts = 0
        self._pipes: set[_Pipe] = set()
        self._server: asyncio.Server | None = None
        self._changed = asyncio.Event()

    def __repr__(self) -> str:
        return (
            f"TcpCutter({self.host}:{self._port} -> {self.target_host}:{self.target_port}, "
            f"{len(self._pipes)} live)"
        )

    @property
    def port(self) -> int:
        """The port clients connect to."""
        return self._port

    @property
    def connections(self) -> int:
        """Live proxied connections."""
        return len(self._pipes)

    async def __aenter__(self) -> TcpCutter:
        self._server = await asyncio.start_server(self._handle, self.host, self._port)
        self._port = int(self._server.sockets[0].getsockname()[1])
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.close()
        await self._abort_all()
        if server is not None:
            await server.wait_closed()

    async def cut(self) -> int:
        """Abort every live connection (the client sees a reset); returns how many."""
        n = await self._abort_all()
        self.cuts += n
        return n

    async def wait_connections(self, n: int = 1, timeout_s: float = 60.0) -> None:
        """Wait until at least ``n`` connections are live.

        Raises:
            TimeoutError: not within ``timeout_s`` (only against hangs).
        """
        async with asyncio.timeout(timeout_s):
            while len(self._pipes) < n:
                changed = self._changed
                await changed.wait()

    def _notify(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()

    async def _abort_all(self) -> int:
        pipes = list(self._pipes)
        self._pipes.clear()
        tasks = [t for p in pipes for t in p.tasks]
        for p in pipes:
            p.abort()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        self._notify()
        return len(pipes)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.refuse or self._server is None:
            self.refused += 1
            writer.transport.abort()
            return
        try:
            t_reader, t_writer = await asyncio.open_connection(self.target_host, self.target_port)
        except OSError:
            writer.transport.abort()
            return
        pipe = _Pipe(writer, t_writer)
        self._pipes.add(pipe)
        self.accepted += 1
        pipe.tasks = [
            asyncio.create_task(self._pump(reader, t_writer, pipe), name="tcp_cutter.up"),
            asyncio.create_task(self._pump(t_reader, writer, pipe), name="tcp_cutter.down"),
        ]
        self._notify()

    async def _pump(
        self, src: asyncio.StreamReader, dst: asyncio.StreamWriter, pipe: _Pipe
    ) -> None:
        failed = False
        try:
            while data := await src.read(_CHUNK):
                dst.write(data)
                await dst.drain()
        except (ConnectionError, OSError):
            failed = True
        finally:
            # one side closed (or failed): close both, as a TCP proxy does
            if pipe in self._pipes:  # else cut() or __aexit__ is aborting it
                self._pipes.discard(pipe)
                (pipe.abort if failed else pipe.close)()
                for t in pipe.tasks:
                    if t is not asyncio.current_task():
                        t.cancel()
                self._notify()
