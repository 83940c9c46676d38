"""transports.udp: the UDP endpoint of the controller's MAVLink link."""

from __future__ import annotations

import asyncio
import socket

import pytest

from fleet_controller.transports import udp
from fleet_controller.transports.udp import DRAIN_MAX, open_udp


class _Collect(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.got: list[tuple[bytes, tuple[str, int]]] = []
        self.errors: list[OSError] = []
        self.lost = asyncio.Event()

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.got.append((data, addr))

    def error_received(self, exc: Exception) -> None:
        assert isinstance(exc, OSError)
        self.errors.append(exc)

    def connection_lost(self, exc: Exception | None) -> None:
        self.lost.set()


@pytest.mark.network
@pytest.mark.asyncio
async def test_a_backlog_is_read_in_a_few_wake_ups_not_one_datagram_each(monkeypatch) -> None:
    """A loop that was busy while 200 datagrams came reads them all within a few wake-ups
    (asyncio's own endpoint reads one per loop iteration: a busy loop falls behind a
    fleet's streams, and the kernel drops what its buffer cannot hold)."""
    monkeypatch.setattr(udp, "LAG_S", 1e9)  # (only a first wake-up is late: no timing here)
    proto = _Collect()
    t = await open_udp(proto, local_addr=("127.0.0.1", 0))
    port = t.get_extra_info("sockname")[1]
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as out:
        for k in range(200):
            out.sendto(b"%d" % k, ("127.0.0.1", port))
        # the loop has not run since: all 200 wait in the kernel
        async with asyncio.timeout(10):
            while not proto.got:
                await asyncio.sleep(0)
        wakes = -(-200 // DRAIN_MAX)  # (one per wake-up would read 4)
        for _ in range(wakes):
            await asyncio.sleep(0)
    assert wakes < 10
    assert [d for d, _ in proto.got] == [b"%d" % k for k in range(200)]
    # a loop that keeps up is served one datagram per wake-up, as asyncio's endpoint does
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as out:
        out.sendto(b"x", ("127.0.0.1", port))  # a wake-up with one waiting: caught up
        async with asyncio.timeout(10):
            while proto.got[-1][0] != b"x":
                await asyncio.sleep(0)
        proto.got.clear()
        out.sendto(b"a", ("127.0.0.1", port))
        out.sendto(b"b", ("127.0.0.1", port))
        async with asyncio.timeout(10):
            while not proto.got:
                await asyncio.sleep(0)
    assert [d for d, _ in proto.got] == [b"a"]  # (b waits for the next iteration)
    async with asyncio.timeout(10):
        while len(proto.got) < 2:
            await asyncio.sleep(0)
    t.close()
    assert t.is_closing()
    await proto.lost.wait()


@pytest.mark.network
@pytest.mark.asyncio
async def test_a_connected_endpoint_talks_to_its_peer_and_a_taken_over_socket_serves() -> None:
    server = _Collect()
    bound = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    bound.bind(("127.0.0.1", 0))
    st = await open_udp(server, sock=bound)  # a socket reserved earlier, handed over
    addr = st.get_extra_info("sockname")
    client = _Collect()
    ct = await open_udp(client, remote_addr=addr)
    assert ct.get_extra_info("peername") == addr
    ct.sendto(b"ping")
    async with asyncio.timeout(10):
        while not server.got:
            await asyncio.sleep(0.01)
    ((data, back),) = server.got
    assert data == b"ping" and back == ct.get_extra_info("sockname")
    st.sendto(b"pong", back)
    async with asyncio.timeout(10):
        while not client.got:
            await asyncio.sleep(0.01)
    assert client.got[0][0] == b"pong"
    st.close()
    ct.close()
    ct.sendto(b"after close")  # nothing happens: never an error on a closed transport
    await asyncio.gather(server.lost.wait(), client.lost.wait())


@pytest.mark.network
@pytest.mark.asyncio
async def test_a_peer_that_is_not_there_is_an_error_received_not_a_crash() -> None:
    """Sending to a port nobody listens on: the ICMP 'port unreachable' comes back as
    ``error_received`` (as with asyncio's endpoint), and the endpoint keeps serving."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gone:
        gone.bind(("127.0.0.1", 0))
        addr = gone.getsockname()
    proto = _Collect()
    t = await open_udp(proto, remote_addr=addr)
    async with asyncio.timeout(10):
        while not proto.errors:
            t.sendto(b"anyone?")
            await asyncio.sleep(0.01)
    assert isinstance(proto.errors[0], ConnectionRefusedError)
    assert not t.is_closing()
    t.close()


@pytest.mark.asyncio
async def test_an_address_that_cannot_be_bound_is_an_os_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        with pytest.raises(OSError):
            await open_udp(_Collect(), local_addr=taken.getsockname())
