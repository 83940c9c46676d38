"""Fault injection between vehicles and agents: the seeded UDP proxy itself, and
``fleet run``'s runtime flying emulated vehicles through 20 % datagram loss each way at
300x without losing a vehicle."""

from __future__ import annotations

import asyncio
import contextlib
import socket
from pathlib import Path

import pytest

import mav_sim
from fleet_controller.core.config import SimConfig
from fleet_controller.runtime.fleet import reserve_udp_block
from fleet_controller.runtime.live import LiveConfig, run_live
from fleet_controller.sim import fleet_soh
from fleet_controller.testing import Impairment, UdpProxy

pytestmark = pytest.mark.network


class _Sink(asyncio.DatagramProtocol):
    def __init__(self, *, echo: bool = True) -> None:
        self.echo = echo
        self.got: list[bytes] = []
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.got.append(data)
        if self.echo:
            assert self.transport is not None
            self.transport.sendto(b"echo:" + data, addr)


async def _relay(impairment: Impairment, n: int, seed: int = 1) -> tuple[list[bytes], UdpProxy]:
    loop = asyncio.get_running_loop()
    sink = _Sink()
    server, _ = await loop.create_datagram_endpoint(lambda: sink, local_addr=("127.0.0.1", 0))
    client = _Sink(echo=False)
    ct, _ = await loop.create_datagram_endpoint(lambda: client, local_addr=("127.0.0.1", 0))
    try:
        async with UdpProxy(server.get_extra_info("sockname"), impairment, seed=seed) as proxy:
            for i in range(n):
                ct.sendto(f"{i:04d}".encode(), ("127.0.0.1", proxy.port))
                await asyncio.sleep(0.001)
            await asyncio.sleep(0.3)
            assert len(client.got) == proxy.down.stats.sent
            return sink.got, proxy
    finally:
        server.close()
        ct.close()


@pytest.mark.asyncio
async def test_proxy_drops_duplicates_and_reorders_as_told() -> None:
    got, proxy = await _relay(Impairment(), 50)
    assert got == [f"{i:04d}".encode() for i in range(50)]  # a clean relay keeps order
    assert proxy.down.stats.sent == 50  # the echoes came back through it

    got, proxy = await _relay(Impairment(loss=0.3), 400)
    assert 0.2 < proxy.up.stats.dropped / 400 < 0.4
    assert len(got) == 400 - proxy.up.stats.dropped

    got, proxy = await _relay(Impairment(duplicate=1.0), 20)
    assert len(got) == 40 and len(set(got)) == 20

    got, proxy = await _relay(Impairment(reorder=0.3, reorder_delay_s=0.02), 100)
    assert sorted(got) == [f"{i:04d}".encode() for i in range(100)]
    assert got != sorted(got) and proxy.up.stats.reordered > 0


@pytest.mark.asyncio
async def test_proxy_fates_repeat_with_the_seed() -> None:
    a, pa = await _relay(Impairment(loss=0.5), 100, seed=7)
    b, pb = await _relay(Impairment(loss=0.5), 100, seed=7)
    assert a == b and pa.up.stats.dropped == pb.up.stats.dropped


def test_impairment_validates() -> None:
    with pytest.raises(ValueError, match="loss"):
        Impairment(loss=1.5)
    with pytest.raises(ValueError, match="delay_s"):
        Impairment(delay_s=float("nan"))


@pytest.mark.asyncio
@pytest.mark.slow
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_twenty_percent_loss_each_way_at_300x_loses_no_vehicle(autopilot: str) -> None:
    """Every command is retried in sim time (a lost try costs ~6 sim s at 300x, not 150),
    liveness counts every frame, telemetry comes at 10 Hz, a stale ACK of a retried command
    is not taken for the next one's: no vehicle runs empty.

    The agents bid with ``threshold-60`` (take off at >= 60 % SoC) and fleet run's xi 0.55:
    the abort rule keeps (xi - 0.5) x SoC_takeoff for everything the wall-clock floors cost
    in sim time at 300x (a 20 ms try is 6 sim s, a 10 Hz sample 30 sim s). The learning
    agents also take off with 6 % SoC, where that margin is 0.3 % (a few sim seconds):
    those runs lose vehicles at 300x even on a clean link now and then, a limit of the
    rule at that speed, not of the link.
    """
    n, speedup, hours = 4, 300.0, 1.5
    sim = SimConfig(
        uavs=n, tau_min=5.0, seed=11, xi=0.55, strategy="threshold-60", weeks=hours / 168
    )
    lossy = Impairment(loss=0.2, reorder=0.02, duplicate=0.02)
    front, front_socks = reserve_udp_block(n)  # where the vehicles send (the proxies)
    agent, agent_socks = reserve_udp_block(n)  # where the agents listen
    for s in agent_socks:
        s.close()  # the links bind these ports themselves
    emu = mav_sim.EmulatorConfig(
        n_vehicles=n,
        autopilot=autopilot,
        base_port=front,
        speedup=speedup,
        seed=sim.seed,
        soh=tuple(float(s) for s in fleet_soh(sim)),
        energy=sim.energy,
    )
    async with contextlib.AsyncExitStack() as stack:
        proxies = [
            await stack.enter_async_context(
                UdpProxy(("127.0.0.1", agent + i), lossy, seed=100 + i, sock=front_socks[i])
            )
            for i in range(n)
        ]
        fleet = await stack.enter_async_context(mav_sim.EmulatedFleet(emu))
        cfg = LiveConfig(
            sim=sim,
            hours=hours,
            speedup=speedup,
            autopilot=autopilot,
            connect=tuple(f"udpin:127.0.0.1:{agent + i}" for i in range(n)),
        )
        metrics = await asyncio.wait_for(run_live(cfg), 300)
        truths = [fleet.state(i) for i in range(n)]
    dropped = sum(p.up.stats.dropped + p.down.stats.dropped for p in proxies)
    seen = sum(p.up.stats.received + p.down.stats.received for p in proxies)
    assert dropped / seen > 0.15  # the link really was that bad
    assert metrics["lost"] == 0, metrics
    assert metrics["airborne_at_end"] == [], metrics
    assert not any(t.lost for t in truths), truths
    assert metrics["delivered"] > 0


@pytest.mark.asyncio
async def test_a_stream_request_whose_every_try_is_lost_is_sent_again() -> None:
    """ArduPilot streams nothing until asked: a SET_MESSAGE_INTERVAL lost on every try
    (here the first round's, all of them) would leave the landed state unknown for good,
    and the agent would never find its vehicle landed and disarmed, nor bid."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from fleet_controller.core.vehicle import LandedState
    from fleet_controller.transports.mavlink import MavlinkLink, MavlinkVehicle

    tries = 0
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True

    def first_round_lost(data: bytes, from_vehicle: bool) -> bool:
        nonlocal tries
        if from_vehicle:
            return False
        for msg in parser.parse_buffer(data) or []:
            if (
                msg.get_type() == "COMMAND_LONG"
                and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
                and int(msg.param1) == mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
            ):
                tries += 1
                return tries <= 5  # the link's command_tries: the whole first round
        return False

    front, front_socks = reserve_udp_block(1)
    target, target_socks = reserve_udp_block(1)
    target_socks[0].close()
    emu = mav_sim.EmulatorConfig(n_vehicles=1, autopilot="ardupilot", base_port=front)
    async with (
        UdpProxy(("127.0.0.1", target), sock=front_socks[0], drop=first_round_lost) as proxy,
        mav_sim.EmulatedFleet(emu),
        MavlinkLink(f"udpin:127.0.0.1:{target}") as link,
        MavlinkVehicle(link, sysid=1) as vehicle,
    ):
        async with asyncio.timeout(60):  # only against a hang
            while vehicle.status.landed is LandedState.UNKNOWN:
                await asyncio.sleep(0.05)
    assert vehicle.status.landed is LandedState.ON_GROUND
    assert tries > 5 and proxy.down.stats.dropped == 5


def test_port_blocks_avoid_the_ephemeral_range_and_stay_held() -> None:
    text = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text()
    lo, hi = (int(x) for x in text.split())
    for _ in range(20):
        base, socks = reserve_udp_block(100)
        try:
            assert not (base <= hi and base + 99 >= lo), (base, lo, hi)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s, pytest.raises(OSError):
                s.bind(("127.0.0.1", base + 50))  # still ours until handed on
        finally:
            for s in socks:
                s.close()


@pytest.mark.asyncio
@pytest.mark.slow
async def test_a_hundred_emulated_vehicles_start_ten_times_in_a_row() -> None:
    """``fleet run --vehicles 100`` used to fail ~3 times in 10 with EADDRINUSE: the
    emulator's own sockets (port 0, ephemeral) took ports of the controller's block."""
    sim = SimConfig(uavs=100, seed=3, weeks=0.002 / 168)
    cfg = LiveConfig(sim=sim, hours=0.002, speedup=50.0)
    for _ in range(10):
        metrics = await asyncio.wait_for(run_live(cfg), 300)
        assert len(metrics["uavs"]) == 100 and metrics["airborne_at_end"] == []
