"""The Vehicle seam: the conformance suite against FakeVehicle and against MavlinkVehicle
flying mav_sim (PX4 and ArduPilot, port per vehicle and one shared port), plus the link's
fault handling against tiny raw MAVLink peers (no ACKs, duplicate ACKs, out-of-order
telemetry, heartbeat loss and return, TCP, udpout) and MAVLink 2 signing."""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import itertools
import math
import socket
from collections.abc import AsyncIterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

import mav_sim
from fleet_controller.core.errors import CommandRejected, LinkTimeout
from fleet_controller.runtime.clock import ScaledClock
from fleet_controller.testing import FakeVehicle, check_vehicle
from fleet_controller.transports.mavlink import (
    LinkConfig,
    MavlinkLink,
    MavlinkVehicle,
    VehicleConfig,
    parse_url,
)

pytestmark = pytest.mark.asyncio

KEY = hashlib.sha256(b"ready-bid-go").digest()
SPEEDUP = 100.0
#: quick failure detection for tests: 1 s heartbeat timeout, 3 x 0.2 s command tries
FAST = VehicleConfig(heartbeat_timeout_s=1.0, command_timeout_s=0.2, command_tries=3)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Rig:
    """An emulated fleet that a test can stop in the middle (to silence its vehicles)."""

    def __init__(self, **config: Any) -> None:
        self.fleet = mav_sim.EmulatedFleet(mav_sim.EmulatorConfig(speedup=SPEEDUP, **config))
        self._open = False

    async def __aenter__(self) -> Rig:
        await self.fleet.__aenter__()
        self._open = True
        return self

    async def stop(self, *_: object) -> None:
        if self._open:
            self._open = False
            await self.fleet.__aexit__(None, None, None)

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()


# ---------------------------------------------------------------------------- conformance


async def test_fake_vehicle_conforms() -> None:
    clock = ScaledClock(200.0)
    report = await check_vehicle(
        lambda: FakeVehicle(uav_id=3, clock=clock, soh=0.7),
        silence=lambda v: v.stop_heartbeats(),
    )
    assert report.soc_before_flight == 100.0
    assert report.soc_charged > report.soc_landed


@pytest.mark.network
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_mavlink_vehicle_conforms_port_per_vehicle(autopilot: str) -> None:
    async with Rig(autopilot=autopilot, base_port=free_udp_port()) as rig:
        url = rig.fleet.endpoints[0].pymavlink_url
        report = await check_vehicle(
            lambda: MavlinkVehicle.from_url(url, uav_id=0, config=FAST), silence=rig.stop
        )
    assert report.soc_before_flight == pytest.approx(100.0)
    assert report.soc_at_target > report.soc_landed


@pytest.mark.network
@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_mavlink_vehicles_conform_on_one_shared_port(autopilot: str) -> None:
    async with (
        Rig(n_vehicles=2, autopilot=autopilot, port=free_udp_port()) as rig,
        MavlinkLink(rig.fleet.endpoints[0].pymavlink_url) as link,
    ):
        assert await link.discover(2) == [1, 2]
        async with asyncio.TaskGroup() as tg:
            for sysid in (1, 2):
                tg.create_task(check_vehicle(lambda sysid=sysid: MavlinkVehicle(link, sysid=sysid)))
        truths = [rig.fleet.state(i) for i in range(2)]
    for truth in truths:
        assert not truth.armed and not truth.lost and truth.payload_kg == 0.0
        assert math.hypot(truth.north_m, truth.east_m) < 1.0


# ---------------------------------------------------------------------------- mav_sim details


@pytest.mark.network
async def test_profile_from_heartbeat_and_first_free_vehicle() -> None:
    async with (
        Rig(n_vehicles=2, autopilot="ardupilot", port=free_udp_port()) as rig,
        MavlinkLink(rig.fleet.endpoints[0].pymavlink_url) as link,
    ):
        await link.discover(2)
        async with await link.vehicle() as a, await link.vehicle() as b:
            assert {a.sysid, b.sysid} == {1, 2}
            assert a.autopilot == b.autopilot == "ardupilot"
            await a.wait_ready(30)
            assert a.status.mode == "STABILIZE"
            await a.arm()  # GUIDED first, then arm
            truth = rig.fleet.state(a.sysid - 1)
            assert truth.armed and truth.mode == "GUIDED"
            assert not rig.fleet.state(b.sysid - 1).armed
            with pytest.raises(LinkTimeout):
                await link.vehicle(timeout_s=0.2)  # both are claimed


@pytest.mark.network
async def test_px4_takeoff_is_sent_as_amsl_and_reaches_relative_altitude() -> None:
    async with Rig(autopilot="px4", base_port=free_udp_port()) as rig:
        url = rig.fleet.endpoints[0].pymavlink_url
        async with MavlinkVehicle.from_url(url) as v:
            await v.wait_ready(30)
            await v.arm()
            await v.takeoff(7.0)
            async with contextlib.aclosing(v.position_samples()) as positions:
                async for p in positions:
                    if p.relative_alt_m >= 6.99:
                        break
            assert p.alt_amsl_m == pytest.approx(v.home[2] + 7.0, abs=0.01)
            assert rig.fleet.state(0).relative_alt_m == pytest.approx(7.0)
            await v.set_telemetry_rate("position", 20.0)
            with pytest.raises(ValueError):
                await v.set_telemetry_rate("attitude", 1.0)
            await v.land()


@pytest.mark.network
async def test_signing_against_a_signing_emulator() -> None:
    async with Rig(autopilot="ardupilot", port=free_udp_port(), signing_key=KEY) as rig:
        url = rig.fleet.endpoints[0].pymavlink_url
        signed = LinkConfig(signing_key=KEY, source_system=250)
        async with MavlinkVehicle.from_url(url, link_config=signed) as v:
            await v.wait_ready(30)
            await v.arm()
            await v.load_payload(1.5)
        assert rig.fleet.state(0).armed and rig.fleet.state(0).payload_kg == 1.5
        assert rig.fleet.rejected_unsigned == 0
        async with MavlinkVehicle.from_url(url, config=FAST) as unsigned:
            with pytest.raises(LinkTimeout):
                await unsigned.land()
        assert rig.fleet.rejected_unsigned >= FAST.command_tries


# ---------------------------------------------------------------------------- raw peers


class RawPeer(asyncio.DatagramProtocol):
    """A minimal MAVLink 'vehicle': heartbeats on demand, scripted answers, a record."""

    def __init__(self, *, sysid: int = 7, autopilot: int = 12, beating: bool = True) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser = mavlink2.MAVLink(None)
        self.sysid = sysid
        self.autopilot = autopilot
        self.transport: Any = None
        self.remote: tuple[str, int] | None = None
        self.received: list[Any] = []
        self.answer: Any = None  # callable(peer, msg) or None: never answer
        self.beating = beating

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.remote = addr
        for msg in self.parser.parse_buffer(data) or []:
            if msg.get_type() != "HEARTBEAT":
                self.received.append(msg)
                if self.answer is not None:
                    self.answer(self, msg)

    def send(self, msg: Any) -> None:
        if self.transport is not None and self.remote is not None:
            self.transport.sendto(msg.pack(self.mav), self.remote)
            self.mav.seq = (self.mav.seq + 1) % 256

    def heartbeat(self) -> None:
        self.send(self.mav.heartbeat_encode(2, self.autopilot, 1, 0, 3, 3))

    def ack(self, command: int, result: int = 0, target: int = 255) -> None:
        self.send(self.mav.command_ack_encode(command, result, 0, 0, target, 190))

    def position(self, time_boot_ms: int, lat: int = 0) -> None:
        self.send(self.mav.global_position_int_encode(time_boot_ms, lat, 0, 0, 0, 0, 0, 0, 0))

    async def beat(self) -> None:
        while True:
            if self.beating:
                self.heartbeat()
            await asyncio.sleep(0.05)


@contextlib.asynccontextmanager
async def raw_peer(*, listen: bool = False, **kw: Any) -> AsyncIterator[tuple[RawPeer, str]]:
    """A RawPeer and the URL our link uses: it sends to our ``udpin`` port, or (``listen``)
    it listens and our link is ``udpout`` to it."""
    loop = asyncio.get_running_loop()
    peer = RawPeer(**kw)
    if listen:
        port = free_udp_port()
        await loop.create_datagram_endpoint(lambda: peer, local_addr=("127.0.0.1", port))
        url = f"udpout:127.0.0.1:{port}"
    else:
        port = free_udp_port()
        await loop.create_datagram_endpoint(lambda: peer, local_addr=("127.0.0.1", 0))
        peer.remote = ("127.0.0.1", port)
        url = f"udpin:127.0.0.1:{port}"
    task = asyncio.create_task(peer.beat(), name="raw_peer.beat")
    try:
        yield peer, url
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        peer.transport.close()
        await asyncio.sleep(0)


def _commands(peer: RawPeer, command: int) -> list[Any]:
    return [m for m in peer.received if m.get_type() == "COMMAND_LONG" and m.command == command]


NO_STREAMS = VehicleConfig(
    heartbeat_timeout_s=0.5, command_timeout_s=0.1, command_tries=4, request_streams=False
)


@pytest.mark.network
async def test_command_never_acked_times_out_after_the_retries_and_leaks_nothing() -> None:
    async with raw_peer() as (peer, url), MavlinkLink(url) as link:
        before = set(asyncio.all_tasks())
        async with await link.vehicle(timeout_s=10, config=NO_STREAMS) as v:
            assert v.sysid == 7 and v.autopilot == "px4"
            with pytest.raises(LinkTimeout, match="COMPONENT_ARM_DISARM"):
                await v.arm()
            arms = _commands(peer, 400)
            assert len(arms) == NO_STREAMS.command_tries
            assert [m.confirmation for m in arms] == list(range(NO_STREAMS.command_tries))
            assert 400 not in v._pending
        assert not v._loops.running and v._pending == {}
        leftovers = {t.get_name() for t in asyncio.all_tasks() - before if not t.done()}
        assert not leftovers


@pytest.mark.network
async def test_duplicate_foreign_and_progress_acks_are_harmless() -> None:
    def answer(peer: RawPeer, msg: Any) -> None:
        if msg.get_type() != "COMMAND_LONG":
            return
        if msg.command == 400:
            peer.ack(400, 0, target=99)  # for another GCS: ignored
            peer.ack(21, 0)  # for a command nobody waits for: ignored
            peer.ack(400, 5)  # IN_PROGRESS: stop resending, wait for the final result
            loop = asyncio.get_running_loop()
            # the final ACK comes after several per-try waits (0.1 s each)
            loop.call_later(0.5, peer.ack, 400, 0)
            loop.call_later(0.5, peer.ack, 400, 0)  # a duplicate
        elif msg.command == 21:
            peer.ack(21, 2)  # DENIED

    async with raw_peer() as (peer, url), MavlinkLink(url) as link:
        peer.answer = answer
        async with await link.vehicle(config=NO_STREAMS) as v:
            await v.arm()
            assert len(_commands(peer, 400)) == 1  # IN_PROGRESS: no resend, no timeout
            await asyncio.sleep(0.05)
            await v.arm()  # the leftover duplicate does not confuse the next one
            with pytest.raises(CommandRejected) as info:
                await v.land()
            assert info.value.command == 21 and info.value.result == 2  # type: ignore[attr-defined]


@pytest.mark.network
async def test_an_autopilot_heard_before_its_heartbeat_is_asked_for_one() -> None:
    """A link opened next to a running vehicle (an agent restarted in mid-flight) asks for
    the HEARTBEAT with REQUEST_MESSAGE as soon as the autopilot's telemetry arrives, instead
    of waiting up to a heartbeat period; a ground station's messages are not asked."""

    def answer(peer: RawPeer, msg: Any) -> None:
        if msg.get_type() == "COMMAND_LONG" and msg.command == 512 and msg.param1 == 0:
            peer.ack(512, 0)
            peer.heartbeat()

    async with raw_peer(beating=False) as (peer, url), MavlinkLink(url) as link:
        peer.answer = answer  # it beats only when asked
        gcs = mavlink2.MAVLink(None, srcSystem=9, srcComponent=190)
        peer.transport.sendto(gcs.attitude_encode(1, 0, 0, 0, 0, 0, 0).pack(gcs), peer.remote)
        found = asyncio.create_task(link.vehicle(timeout_s=10, config=NO_STREAMS))
        while not found.done():
            peer.position(1000)  # the autopilot's telemetry, no HEARTBEAT
            await asyncio.sleep(0.02)
        async with await found as v:
            assert v.sysid == 7 and v.autopilot == "px4"
        asks = _commands(peer, 512)
        assert asks and all(m.target_system == 7 and m.target_component == 1 for m in asks)
        assert len(asks) <= 1 + len(peer.received) // 5  # rate-limited, not one per message


@pytest.mark.network
async def test_out_of_order_telemetry_never_goes_back_in_time() -> None:
    async with raw_peer() as (peer, url), MavlinkVehicle.from_url(url, config=NO_STREAMS) as v:
        seen: list[float] = []

        async def collect() -> None:
            async with contextlib.aclosing(v.position_samples()) as it:
                async for p in it:
                    seen.append(p.time_s)
                    if p.lat_deg > 0:
                        return

        task = asyncio.create_task(collect())
        await asyncio.sleep(0)
        # time_boot_ms close to the uint32 wrap: older stamps and duplicates are dropped
        for ms in (4_294_960_000, 4_294_959_000, 4_294_960_000, 4_294_966_000, 500):
            peer.position(ms)
        peer.position(4_294_966_500)  # a straggler from before the wrap
        peer.position(1500, lat=10)
        async with asyncio.timeout(10):
            await task
    wrap_s = 2**32 / 1000
    assert seen == pytest.approx([4_294_960.0, 4_294_966.0, wrap_s + 0.5, wrap_s + 1.5])


@pytest.mark.network
async def test_connected_goes_false_when_heartbeats_stop_and_true_when_they_resume() -> None:
    async with raw_peer() as (peer, url), MavlinkVehicle.from_url(url, config=NO_STREAMS) as v:
        updates = v.status_updates()
        assert v.status.connected
        peer.beating = False
        async with asyncio.timeout(10):
            while (await anext(updates)).connected:
                pass
        assert not v.status.connected
        with pytest.raises(LinkTimeout):
            await v.load_payload(1.0)  # silent vehicle: not "no such parameter"
        peer.beating = True
        async with asyncio.timeout(10):
            while not (await anext(updates)).connected:
                pass
        await updates.aclose()  # type: ignore[attr-defined]


@pytest.mark.network
async def test_load_payload_skips_a_vehicle_without_the_sim_parameter(caplog) -> None:
    async with raw_peer() as (peer, url), MavlinkVehicle.from_url(url, config=NO_STREAMS) as v:
        await v.load_payload(2.0)
        await v.load_payload(3.0)  # remembered: not asked again
    sets = [m for m in peer.received if m.get_type() == "PARAM_SET"]
    assert len(sets) == NO_STREAMS.command_tries
    assert "no SIM_PAYLOAD_KG parameter" in caplog.text


@pytest.mark.network
async def test_udpout_link() -> None:
    def answer(peer: RawPeer, msg: Any) -> None:
        if msg.get_type() == "COMMAND_LONG":
            peer.ack(msg.command, 0)

    async with raw_peer(listen=True, sysid=3, autopilot=3) as (peer, url):
        peer.answer = answer
        async with MavlinkVehicle.from_url(url, config=NO_STREAMS) as v:
            assert v.autopilot == "ardupilot"
            await v.arm()  # DO_SET_MODE GUIDED, then ARM
    sent = [m.command for m in peer.received if m.get_type() == "COMMAND_LONG"]
    assert [c for c in sent if c != 512] == [176, 400]  # 512: REQUEST_MESSAGE(HOME_POSITION)


@pytest.mark.network
async def test_tcp_link_like_ardupilot_sitl_serial0() -> None:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    got: list[int] = []

    async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        parser = mavlink2.MAVLink(None)
        try:
            writer.write(mav.heartbeat_encode(2, 3, 1, 0, 3, 3).pack(mav))
            while data := await reader.read(1024):
                for msg in parser.parse_buffer(data) or []:
                    if msg.get_type() == "COMMAND_LONG":
                        got.append(msg.command)
                        writer.write(mav.heartbeat_encode(2, 3, 1, 4, 3, 3).pack(mav))
                        ack = mav.command_ack_encode(msg.command, 0, 0, 0, 255, 190)
                        writer.write(ack.pack(mav))
                    elif msg.get_type() == "HEARTBEAT":
                        writer.write(mav.heartbeat_encode(2, 3, 1, 4, 3, 3).pack(mav))
        finally:
            writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    try:
        async with MavlinkVehicle.from_url(f"tcp:127.0.0.1:{port}", config=NO_STREAMS) as v:
            await v.arm()
            assert v.status.mode == "GUIDED"
            await v.return_to_launch()
    finally:
        server.close()
        await server.wait_closed()
    assert got[-2:] == [400, 20]


async def test_parse_url() -> None:
    assert parse_url("udpin:127.0.0.1:14540") == ("udpin", "127.0.0.1", 14540)
    assert parse_url("udp://:14550") == ("udpin", "0.0.0.0", 14550)
    assert parse_url("tcp:127.0.0.1:5760") == ("tcp", "127.0.0.1", 5760)
    assert parse_url("udpout:10.0.0.2:14555") == ("udpout", "10.0.0.2", 14555)
    for bad in ("serial:/dev/ttyUSB0:57600", "tcp:host", "udpin:h:99999", "tcp:h:0"):
        with pytest.raises(ValueError):
            parse_url(bad)


# ---------------------------------------------------------------------------- fake faults


async def test_fake_vehicle_faults() -> None:
    async with FakeVehicle(clock=ScaledClock(100.0)) as v:
        v.never_ack("arm")
        with pytest.raises(LinkTimeout):
            await v.arm()
        v.heal()
        v.reject("arm", 4)
        with pytest.raises(CommandRejected) as info:
            await v.arm()
        assert info.value.command == 400 and info.value.result == 4  # type: ignore[attr-defined]
        v.heal()
        await v.arm()
        v.never_ack()
        with pytest.raises(LinkTimeout):
            await v.land()
        v.heal()
        v.stop_heartbeats()
        assert not v.status.connected
        with pytest.raises(LinkTimeout):
            await v.wait_ready(timeout_s=0.05)
        v.resume_heartbeats()
        await v.wait_ready()
        assert [name for _, name, _ in v.commands] == ["arm", "arm", "arm", "land"]
        assert v.status.armed


# ---------------------------------------------------------------------------- sanity checks


async def _positions(v: MavlinkVehicle, n: int) -> list[float]:
    out: list[float] = []
    async with asyncio.timeout(10), contextlib.aclosing(v.position_samples()) as it:
        async for p in it:
            out.append(p.time_s)
            if len(out) == n:
                return out
    return out


@pytest.mark.network
async def test_one_far_future_stamp_does_not_freeze_telemetry() -> None:
    async with raw_peer() as (peer, url), MavlinkVehicle.from_url(url, config=NO_STREAMS) as v:
        task = asyncio.create_task(_positions(v, 4))
        await asyncio.sleep(0)
        peer.position(1000)
        peer.position(2000)
        peer.position(2**31 - 1, lat=5)  # spoofed: 24 days ahead
        for ms in (3000, 4000):
            peer.position(ms)
        seen = await task
    assert seen == [1.0, 2.0, 3.0, 4.0]
    assert v.rejected_samples == {"time_jump": 1}


@pytest.mark.network
async def test_a_vehicle_reboot_is_followed_not_rejected_forever() -> None:
    async with raw_peer() as (peer, url), MavlinkVehicle.from_url(url, config=NO_STREAMS) as v:
        task = asyncio.create_task(_positions(v, 6))
        await asyncio.sleep(0)
        peer.position(500_000)
        peer.position(501_000)
        for ms in range(100, 1100, 100):  # rebooted: its clock starts again near 0
            peer.position(ms)
            await asyncio.sleep(0.01)
        seen = await task
    assert seen[:2] == [500.0, 501.0]
    assert all(b > a for a, b in itertools.pairwise(seen))  # still monotonic
    assert v.rejected_samples["time_backwards"] == FAST_SWITCH - 1


FAST_SWITCH = VehicleConfig().timeline_switch_samples


@pytest.mark.network
async def test_soc_rising_in_the_air_is_ignored_but_charging_on_the_ground_is_not() -> None:
    async with raw_peer() as (peer, url), MavlinkVehicle.from_url(url, config=NO_STREAMS) as v:

        def soc(ms: int, value: float) -> None:
            peer.send(peer.mav.named_value_float_encode(ms, b"BATT_SOC", value))

        def landed(state: int) -> None:
            peer.send(peer.mav.extended_sys_state_encode(0, state))

        landed(2)  # in the air
        await asyncio.sleep(0.05)
        for ms, value in ((1000, 60.0), (2000, 59.0), (3000, 95.0), (4000, 58.5)):
            soc(ms, value)
        await asyncio.sleep(0.1)
        assert v.battery is not None and v.battery.soc_percent == 58.5
        landed(1)  # on the charger
        await asyncio.sleep(0.05)
        soc(5000, 70.0)
        await asyncio.sleep(0.1)
    assert v.battery.soc_percent == 70.0
    assert v.rejected_samples == {"soc_rise_in_air": 1}


# ---------------------------------------------------------------------------- ACKs, pacing


@pytest.mark.network
async def test_temporarily_rejected_is_retried_with_backoff() -> None:
    def answer(peer: RawPeer, msg: Any) -> None:
        if msg.get_type() == "COMMAND_LONG" and msg.command == 400:
            peer.ack(400, 1 if len(_commands(peer, 400)) < 3 else 0)

    async with raw_peer() as (peer, url), MavlinkVehicle.from_url(url, config=NO_STREAMS) as v:
        peer.answer = answer
        await v.arm()
        assert len(_commands(peer, 400)) == 3


async def test_retries_in_the_air_follow_the_speedup_with_a_wall_floor() -> None:
    fast = MavlinkLink("udpin:127.0.0.1:0", LinkConfig(speedup=300.0))
    v = MavlinkVehicle(fast, sysid=1)
    per_try, tries = v._pacing(airborne=True)
    c = VehicleConfig()
    assert per_try == c.min_command_timeout_s
    assert per_try * tries == pytest.approx(c.airborne_deadline_s)  # the wall-clock floor
    per_try, tries = v._pacing(airborne=False)
    assert per_try * tries == pytest.approx(5 * 0.5, rel=0.05)  # the same wall budget
    slow = MavlinkVehicle(MavlinkLink("udpin:127.0.0.1:0"), sysid=1)
    assert slow._pacing(airborne=True) == (0.5, 20)  # 1x: as before, more tries


# ---------------------------------------------------------------------------- discovery


@pytest.mark.network
async def test_duplicate_sysids_are_flagged_and_discovery_says_what_it_found() -> None:
    async with raw_peer() as (a, url), MavlinkLink(url) as link:
        await link.wait_sysid(7)
        assert not link.is_duplicate(7)
        with pytest.raises(LinkTimeout, match=r"found 1 of 3 vehicles \(sysids \[7\]\) on udpin"):
            await link.discover(3, timeout_s=0.3)
        loop = asyncio.get_running_loop()
        b = RawPeer(sysid=7)
        await loop.create_datagram_endpoint(lambda: b, local_addr=("127.0.0.1", 0))
        b.remote = a.remote
        try:
            for _ in range(3):
                b.heartbeat()
                a.heartbeat()
                await asyncio.sleep(0.05)
        finally:
            b.transport.close()
        assert link.is_duplicate(7) and link.duplicate_sysids == {7}
