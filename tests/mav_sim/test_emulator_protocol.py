"""Protocol details: signing, fuzzing, tlog, PX4 takeoff convention, idempotent and
targeted commands, battery loss, GCS failsafe."""

from __future__ import annotations

import asyncio
import hashlib
import math
import random
import socket
from typing import Any

import pytest

import mav_sim

pytestmark = [pytest.mark.asyncio, pytest.mark.network]

KEY = hashlib.sha256(b"ready-bid-go").digest()
ACCEPTED, DENIED, UNSUPPORTED = 0, 2, 3


async def _in_thread(fn, *args):
    return await asyncio.wait_for(asyncio.to_thread(fn, *args), 60)


async def test_signing_unsigned_commands_get_no_ack(udp_ports, gcs_class) -> None:
    cfg = mav_sim.EmulatorConfig(
        autopilot="ardupilot", port=udp_ports(1), signing_key=KEY, boot_s=0.0
    )
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        url = fleet.endpoints[0].pymavlink_url

        def unsigned():
            gcs = gcs_class(url)
            try:
                assert gcs.wait("HEARTBEAT", sysid=1) is not None
                return [gcs.command(1, 400, 1, timeout=0.5) for _ in range(3)]
            finally:
                gcs.close()

        def signed():
            gcs = gcs_class(url, signing_key=KEY)
            try:
                hb = gcs.wait("HEARTBEAT", sysid=1)
                assert hb is not None and hb.get_signed()
                return gcs.command(1, 400, 1), gcs.command(1, 400, 0)
            finally:
                gcs.close()

        assert await _in_thread(unsigned) == [None, None, None]
        assert fleet.rejected_unsigned == 3
        assert not fleet.state(0).armed
        assert await _in_thread(signed) == (ACCEPTED, ACCEPTED)
        assert fleet.rejected_unsigned == 3


def _garbage(rng: random.Random, valid: list[bytes]) -> bytes:
    kind = rng.randrange(4)
    if kind == 0:
        return rng.randbytes(rng.randrange(0, 300))
    frame = rng.choice(valid)
    if kind == 1:  # truncated
        return frame[: rng.randrange(0, len(frame))]
    if kind == 2:  # corrupted
        b = bytearray(frame)
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return bytes(b)
    return bytes([0xFD, rng.randrange(256), rng.randrange(256)]) + rng.randbytes(rng.randrange(40))


async def test_random_and_truncated_datagrams_do_not_stop_it(udp_ports, gcs_class) -> None:
    from mav_sim._link import mavlink2

    encoder = mavlink2.MAVLink(None, srcSystem=250, srcComponent=190)
    valid = [
        encoder.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(encoder),
        encoder.param_set_encode(1, 1, b"SIM_PAYLOAD_KG", -3.0, 9).pack(encoder),
        encoder.heartbeat_encode(6, 8, 0, 0, 4, 3).pack(encoder),
        encoder.command_int_encode(1, 1, 6, 192, 0, 0, -1, 1, 0, 0, 1, 2, 3.0).pack(encoder),
    ]
    cfg = mav_sim.EmulatorConfig(autopilot="px4", base_port=udp_ports(1), speedup=10)
    rng = random.Random(7)
    async with mav_sim.EmulatedFleet(cfg) as fleet:
        link = fleet.links[0]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for k in range(10_000):
                s.sendto(_garbage(rng, valid), ("127.0.0.1", link.local_port))
                if k % 50 == 49:  # let the loop drain the socket: no kernel drops under load
                    await asyncio.sleep(0.01)
        await asyncio.sleep(0.1)
        assert link.rx_bad > 1000
        assert all(not t.done() for t in fleet._tasks)

        def still_answers():
            gcs = gcs_class(fleet.endpoints[0].pymavlink_url)
            try:
                assert gcs.wait("HEARTBEAT", sysid=1) is not None
                return gcs.command(1, 400, 1)
            finally:
                gcs.close()

        assert await _in_thread(still_answers) == ACCEPTED
        assert fleet.state(0).payload_kg == 0.0  # the negative payload was refused


async def test_tlog_is_read_back_by_mavutil(tmp_path, udp_ports, gcs_class) -> None:
    from pymavlink import mavutil

    path = tmp_path / "fleet.tlog"
    cfg = mav_sim.EmulatorConfig(n_vehicles=2, port=udp_ports(1), tlog_path=str(path))
    async with mav_sim.EmulatedFleet(cfg) as fleet:

        def talk():
            gcs = gcs_class(fleet.endpoints[0].pymavlink_url)
            try:
                assert gcs.wait("HEARTBEAT", sysid=1) is not None
                assert gcs.wait("HEARTBEAT", sysid=2) is not None
                return gcs.command(2, 512, 242)
            finally:
                gcs.close()

        assert await _in_thread(talk) == ACCEPTED
    log = mavutil.mavlink_connection(str(path))
    seen: dict[tuple[int, str], int] = {}
    stamps = []
    while (msg := log.recv_match()) is not None:
        key = (msg.get_srcSystem(), msg.get_type())
        seen[key] = seen.get(key, 0) + 1
        stamps.append(msg._timestamp)
    log.close()
    assert (1, "HEARTBEAT") in seen and (2, "HEARTBEAT") in seen
    assert (250, "COMMAND_LONG") in seen  # received frames are logged too
    assert (2, "COMMAND_ACK") in seen and (2, "HOME_POSITION") in seen
    assert stamps == sorted(stamps)


async def test_px4_takeoff_is_amsl_and_commands_are_idempotent(udp_ports, gcs_class) -> None:
    cfg = mav_sim.EmulatorConfig(n_vehicles=2, autopilot="px4", port=udp_ports(1), speedup=50)
    home = cfg.home_alt_m
    async with mav_sim.EmulatedFleet(cfg) as fleet:

        def script():
            gcs = gcs_class(fleet.endpoints[0].pymavlink_url)
            try:
                assert gcs.wait("HEARTBEAT", sysid=2) is not None
                acks = [gcs.command(2, 400, 1) for _ in range(3)]  # retried arm
                acks += [gcs.command(2, 22, *[math.nan] * 6, home + 10.0) for _ in range(2)]
                acks.append(gcs.command(2, 31_000))  # not a command we know
                hb = gcs.wait("HEARTBEAT", lambda h: h.custom_mode == 0x03040000, sysid=2)
                return acks, hb is not None
            finally:
                gcs.close()

        acks, hold = await _in_thread(script)
        assert acks == [ACCEPTED] * 5 + [UNSUPPORTED]
        assert hold  # AUTO.TAKEOFF, then Hold (AUTO.LOITER) at altitude
        truth = fleet.state(1)
        assert truth.armed and truth.relative_alt_m == pytest.approx(10.0)
        assert not fleet.state(0).armed  # target_system honoured


async def test_empty_battery_in_air_loses_the_vehicle(udp_ports, gcs_class) -> None:
    cfg = mav_sim.EmulatorConfig(
        autopilot="ardupilot", port=udp_ports(1), speedup=100, soh=(1.0,), initial_soc_percent=2.0
    )
    async with mav_sim.EmulatedFleet(cfg) as fleet:

        def script():
            gcs = gcs_class(fleet.endpoints[0].pymavlink_url)
            try:
                assert gcs.wait("HEARTBEAT", sysid=1) is not None
                assert gcs.command(1, 176, 1, 4) == ACCEPTED
                assert gcs.command(1, 400, 1) == ACCEPTED
                assert gcs.command(1, 22, 0, 0, 0, 0, 0, 0, 50.0) == ACCEPTED
                # one wait for both (a message read while waiting for the other is gone)
                seen: dict[str, bool] = {"text": False, "emergency": False}

                def both(m: Any) -> bool:
                    if m.get_type() == "STATUSTEXT" and "lost" in m.text:
                        seen["text"] = True
                    if m.get_type() == "HEARTBEAT" and m.system_status == 6:
                        seen["emergency"] = True
                    return seen["text"] and seen["emergency"]

                gcs.wait(["STATUSTEXT", "HEARTBEAT"], both, sysid=1)
                text = True if seen["text"] else None
                emergency = True if seen["emergency"] else None
                gcs.wait("HEARTBEAT", lambda h: False, timeout=2.5)  # let it crash
                after = gcs.command(1, 400, 1, timeout=0.5)
                silent = gcs.wait(["HEARTBEAT", "GLOBAL_POSITION_INT"], sysid=1, timeout=1.0)
                return emergency is not None, text is not None, after, silent
            finally:
                gcs.close()

        emergency, text, after, silent = await _in_thread(script)
        assert emergency and text
        assert after is None and silent is None
        truth = fleet.state(0)
        assert truth.lost and truth.relative_alt_m == 0.0 and truth.soc_percent == 0.0


async def test_gcs_heartbeat_loss_triggers_rtl(udp_ports, gcs_class) -> None:
    """ArduPilot: FS_GCS_ENABLE, heartbeats from MAV_GCS_SYSID only, timeout in sim s."""
    cfg = mav_sim.EmulatorConfig(
        autopilot="ardupilot", port=udp_ports(1), speedup=20, gcs_failsafe_timeout_s=5.0, boot_s=0
    )
    async with mav_sim.EmulatedFleet(cfg) as fleet:

        def script():
            gcs = gcs_class(fleet.endpoints[0].pymavlink_url)  # sysid 250: not MAV_GCS_SYSID
            try:
                assert gcs.wait("HEARTBEAT", sysid=1) is not None
                assert gcs.set_param(1, "MAV_GCS_SYSID", 250).param_value == 250
                gcs.m.mav.heartbeat_send(6, 8, 0, 0, 4)  # the GCS is there, once
                assert gcs.command(1, 176, 1, 4) == ACCEPTED
                assert gcs.command(1, 400, 1) == ACCEPTED
                assert gcs.command(1, 22, 0, 0, 0, 0, 0, 0, 10.0) == ACCEPTED
                text = gcs.wait("STATUSTEXT", lambda t: t.text == "GCS Failsafe", sysid=1)
                rtl = gcs.wait("HEARTBEAT", lambda h: h.custom_mode == 6, sysid=1)
                gcs.m.mav.heartbeat_send(6, 8, 0, 0, 4)
                cleared = gcs.wait("STATUSTEXT", lambda t: "Cleared" in t.text, sysid=1)
                return text is not None, rtl is not None, cleared is not None
            finally:
                gcs.close()

        assert await _in_thread(script) == (True, True, True)
        assert fleet.state(0).mode == "RTL"


async def test_batt_soc_comes_once_per_battery_status_or_at_its_own_rate(
    udp_ports, gcs_class
) -> None:
    """BATT_SOC rides along with each BATTERY_STATUS; asked for as a stream of its own
    (as the controller's link does), it comes at that rate instead, not on top."""
    cfg = mav_sim.EmulatorConfig(port=udp_ports(1), boot_s=0.0)
    async with mav_sim.EmulatedFleet(cfg) as fleet:

        def count(n_battery: int) -> tuple[int, int]:
            gcs = gcs_class(fleet.endpoints[0].pymavlink_url)
            try:
                seen = {"BATTERY_STATUS": 0, "NAMED_VALUE_FLOAT": 0}
                while seen["BATTERY_STATUS"] < n_battery:
                    msg = gcs.wait(list(seen), sysid=1)
                    assert msg is not None
                    seen[msg.get_type()] += 1
                return seen["BATTERY_STATUS"], seen["NAMED_VALUE_FLOAT"]
            finally:
                gcs.close()

        def ask(msg_id: int, interval_us: int) -> int | None:
            gcs = gcs_class(fleet.endpoints[0].pymavlink_url)
            try:
                assert gcs.wait("HEARTBEAT", sysid=1) is not None
                return gcs.command(1, 511, msg_id, interval_us)
            finally:
                gcs.close()

        assert await _in_thread(ask, 147, 20_000) == ACCEPTED  # BATTERY_STATUS at 50 Hz
        battery, soc = await _in_thread(count, 100)
        assert abs(soc - battery) <= 3  # one BATT_SOC with each
        assert await _in_thread(ask, 251, 200_000) == ACCEPTED  # BATT_SOC alone, at 5 Hz
        battery, soc = await _in_thread(count, 200)
        assert soc <= battery / 5, (battery, soc)  # its own rate (about 1 in 10), not each
