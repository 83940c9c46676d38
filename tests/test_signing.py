"""MAVLink 2 signing end to end (controller and mav_sim), keys from files, persisted
outgoing timestamps, the controller's tlog, and the telemetry sanity checks."""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import socket
import struct
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

import mav_sim
from fleet_controller.core.config import SimConfig
from fleet_controller.core.errors import ConfigError
from fleet_controller.runtime.live import LiveConfig, run_live
from fleet_controller.transports.mavlink import LinkConfig, MavlinkLink, MavlinkVehicle
from fleet_controller.transports.mavlink.signing import (
    SigningTimestamps,
    load_signing_key,
    signing_state_path,
    wall_ticks,
)

KEY = hashlib.sha256(b"ready-bid-go signing").digest()
OTHER = hashlib.sha256(b"not the key").digest()
SPEEDUP = 50.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _frame(msg: Any, *, sysid: int, compid: int, key: bytes | None, ts: int | None = None,
           link_id: int = 0) -> bytes:  # fmt: skip
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.link_id = link_id
        mav.signing.timestamp = wall_ticks() if ts is None else ts
    return bytes(msg.pack(mav))


def _send(port: int, data: bytes) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(data, ("127.0.0.1", port))


async def _until(pred: Any, timeout_s: float = 20.0) -> None:
    async with asyncio.timeout(timeout_s):
        while not pred():
            await asyncio.sleep(0.01)


def _fleet(port: int, **kw: Any) -> mav_sim.EmulatedFleet:
    return mav_sim.EmulatedFleet(
        mav_sim.EmulatorConfig(speedup=SPEEDUP, port=port, signing_key=KEY, **kw)
    )


# ---------------------------------------------------------------------------- key files


def test_key_file_raw_hex_and_passphrase(tmp_path: Path) -> None:
    raw = tmp_path / "raw"
    raw.write_bytes(KEY)
    hexed = tmp_path / "hex"
    hexed.write_text(KEY.hex().upper() + "\n")
    phrase = tmp_path / "phrase"
    phrase.write_text("  correct horse battery staple\n")
    for p in (raw, hexed, phrase):
        p.chmod(0o600)
    assert load_signing_key(raw) == KEY
    assert load_signing_key(hexed) == KEY
    assert load_signing_key(phrase) == hashlib.sha256(b"correct horse battery staple").digest()
    empty = tmp_path / "empty"
    empty.write_text("\n")
    with pytest.raises(ConfigError, match="empty"):
        load_signing_key(empty)
    with pytest.raises(ConfigError, match="nope"):
        load_signing_key(tmp_path / "nope")
    assert signing_state_path(raw) == f"{raw}.ts"
    assert signing_state_path(raw, str(tmp_path)) == str(tmp_path / "mavlink-signing.ts")


def test_fleet_run_refuses_a_key_in_argv_and_never_echoes_it(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "fleet_controller.cli", "run", "--signing-key", KEY.hex()],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2
    assert "--signing-key-file" in out.stderr and KEY.hex() not in out.stderr + out.stdout


def test_outgoing_timestamps_increase_beat_the_wall_clock_and_survive_a_restart(
    tmp_path: Path,
) -> None:
    path = str(tmp_path / "k.ts")
    a = SigningTimestamps(path)
    first = a.current()
    assert first >= wall_ticks() - 1
    a.used(first)
    assert a.current() > first
    assert int(Path(path).read_text()) > first  # a high-water mark ahead of what was used
    # a frame went out far ahead of the wall clock (e.g. the clock was stepped back later)
    future = wall_ticks() + 10**9
    a.used(future)
    b = SigningTimestamps(path)  # "after a restart"
    assert b.current() > future
    Path(path).write_text("garbage\n")
    with pytest.raises(ConfigError, match="decimal"):
        SigningTimestamps(path)


# ---------------------------------------------------------------------------- end to end


@pytest.mark.asyncio
@pytest.mark.network
async def test_spoofed_unsigned_and_badly_signed_frames_change_nothing() -> None:
    port = free_udp_port()
    async with (
        _fleet(port) as fleet,
        MavlinkLink(f"udpin:127.0.0.1:{port}", LinkConfig(signing_key=KEY, speedup=SPEEDUP))
        as link,
        await link.vehicle(1) as v,
    ):  # fmt: skip
        await v.wait_ready(30)
        before = v.battery
        assert before is not None and before.soc_percent == pytest.approx(100.0, abs=0.5)
        await v.arm()
        await v.takeoff(10.0)
        await _until(lambda: v.position is not None and v.position.relative_alt_m > 5.0)
        # unsigned spoofs: BATT_SOC from the far future, a full BATTERY_STATUS
        spoofs = [
            mavlink2.MAVLink_named_value_float_message(2**31 - 1, b"BATT_SOC", 3.0),
            mavlink2.MAVLink_battery_status_message(
                0, 0, 0, 2500, [12600] + [65535] * 9, -1, -1, -1, 3
            ),
        ]
        for msg in spoofs:
            _send(port, _frame(msg, sysid=1, compid=1, key=None))
        # a badly signed frame with a far-future timestamp on the vehicle's own stream
        far = wall_ticks() + 100 * 365 * 86400 * 100_000
        bad = mavlink2.MAVLink_named_value_float_message(2**31 - 1, b"BATT_SOC", 3.0)
        _send(port, _frame(bad, sysid=1, compid=1, key=OTHER, ts=far, link_id=0))
        await _until(lambda: link.signing_rejects.get("unsigned", 0) >= 2)
        await _until(lambda: link.signing_rejects.get("bad_signature", 0) >= 1)
        t_spoofed = v.position.time_s  # type: ignore[union-attr]
        # the real vehicle is not locked out: fresh samples keep coming
        await _until(lambda: v.position.time_s > t_spoofed + 5.0)  # type: ignore[union-attr]
        soc = v.battery.soc_percent  # type: ignore[union-attr]
        assert soc > 90.0  # not the spoofed 3 %
        assert v.rejected_samples == {}  # nothing spoofed even reached the sanity checks
        # and the emulator is not locked out by a far-future badly signed command either
        cmd = mavlink2.MAVLink_command_long_message(1, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0)
        for k in (None, OTHER):
            _send(fleet.links[0].local_port, _frame(cmd, sysid=255, compid=190, key=k, ts=far))
        await asyncio.sleep(0.2)
        assert fleet.state(0).mode != "AUTO.LAND"  # neither was obeyed
        await v.land()  # the real, signed one is
        assert fleet.rejected_unsigned >= 2


@pytest.mark.asyncio
@pytest.mark.network
async def test_a_signed_command_replayed_after_the_vehicle_restarts_is_refused(
    tmp_path: Path,
) -> None:
    port = free_udp_port()
    tlog = tmp_path / "gcs.tlog"
    state = str(tmp_path / "ts")
    url = f"udpin:127.0.0.1:{port}"
    lc = LinkConfig(signing_key=KEY, signing_state_path=state, tlog_path=str(tlog))
    async with _fleet(port, autopilot="ardupilot") as fleet:
        async with MavlinkVehicle.from_url(url, link_config=lc) as v:
            await v.wait_ready(30)
            await v.arm()  # GUIDED, then ARM: both signed, both recorded
        assert fleet.state(0).armed
    # find the signed ARM the controller sent, in its own tlog
    data = tlog.read_bytes()
    frames = []
    parser = mavlink2.MAVLink(None)
    parser.signing.secret_key = KEY
    i = 0
    while i < len(data):
        (stamp,) = struct.unpack(">Q", data[i : i + 8])
        assert abs(stamp / 1e6 - time.time()) < 600
        size = 12 + data[i + 9] + (13 if data[i + 10] & 1 else 0)
        raw = data[i + 8 : i + 8 + size]
        msg = parser.decode(bytearray(raw))
        frames.append((msg, raw))
        i += 8 + size
    arm = [r for m, r in frames if m.get_type() == "COMMAND_LONG" and m.command == 400]
    assert arm and all(r[2] & 1 for r in arm)  # signed
    assert KEY not in data
    # a new emulator (the vehicle restarted): the captured ARM must not arm it
    async with (
        _fleet(port, autopilot="ardupilot") as fleet2,
        MavlinkVehicle.from_url(url, link_config=replace(lc, tlog_path=None)) as v2,
    ):  # fmt: skip
        await v2.wait_ready(30)
        await v2.set_mode("GUIDED")
        for raw in arm:
            _send(fleet2.links[0].local_port, raw)
        await asyncio.sleep(0.3)
        assert not fleet2.state(0).armed
        assert fleet2.rejected_unsigned >= len(arm)
        await v2.arm()  # the live controller's fresh signed command is accepted
        assert fleet2.state(0).armed
        await v2.disarm()


@pytest.mark.asyncio
@pytest.mark.network
@pytest.mark.slow
async def test_a_signed_fleet_run_flies(tmp_path: Path) -> None:
    sim = SimConfig(uavs=2, tau_min=5.0, seed=2, xi=0.55, weeks=0.5 / 168)
    cfg = LiveConfig(
        sim=sim, hours=0.5, speedup=150.0, signing_key=KEY,
        signing_state_path=str(tmp_path / "ts"),
    )  # fmt: skip
    runs: list[Any] = []
    metrics = await asyncio.wait_for(run_live(cfg, on_start=runs.append), 180)
    assert metrics["delivered"] > 0 and metrics["lost"] == 0, metrics
    assert runs[0].emulator.rejected_unsigned == 0  # every command was signed
    assert int((tmp_path / "ts").read_text()) > wall_ticks()


# ---------------------------------------------------------------------------- tlog


@pytest.mark.asyncio
@pytest.mark.network
async def test_controller_tlog_reads_in_fleet_inspect_and_mavlogdump(tmp_path: Path) -> None:
    port = free_udp_port()
    tlog = tmp_path / "agent.tlog"
    lc = LinkConfig(tlog_path=str(tlog), speedup=SPEEDUP)
    async with (
        mav_sim.EmulatedFleet(mav_sim.EmulatorConfig(speedup=SPEEDUP, port=port)),
        MavlinkVehicle.from_url(f"udpin:127.0.0.1:{port}", link_config=lc) as v,
    ):
        await v.wait_ready(30)
        await v.arm()
        await v.disarm()
    out = subprocess.run(
        [sys.executable, "-m", "fleet_controller.cli", "inspect", str(tlog), "--json"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "GLOBAL_POSITION_INT" in out.stdout and "COMMAND_LONG" in out.stdout
    dump = subprocess.run(
        ["mavlogdump.py", "--types", "COMMAND_LONG,COMMAND_ACK,HEARTBEAT", str(tlog)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert dump.returncode == 0, dump.stderr
    assert "COMMAND_LONG" in dump.stdout and "COMMAND_ACK" in dump.stdout
    assert "srcSystem=255" in dump.stdout or "GCS" in dump.stdout or "type : 6" in dump.stdout


@pytest.mark.network
def test_fleet_run_connect_writes_the_controllers_tlog(tmp_path: Path) -> None:
    """``--tlog`` with ``--connect`` is no longer ignored."""
    port = free_udp_port()
    tlog = tmp_path / "connect.tlog"

    async def main() -> dict[str, Any]:
        async with mav_sim.EmulatedFleet(mav_sim.EmulatorConfig(speedup=100.0, port=port)):
            cfg = LiveConfig(
                sim=SimConfig(uavs=1, tau_min=5.0, seed=1, weeks=0.1 / 168), hours=0.1,
                speedup=100.0, connect=(f"udpin:127.0.0.1:{port}",), tlog=str(tlog),
            )  # fmt: skip
            return await asyncio.wait_for(run_live(cfg), 120)

    asyncio.run(main())
    assert tlog.stat().st_size > 1000
    with contextlib.closing(
        __import__("pymavlink.mavutil").mavutil.mavlink_connection(str(tlog))
    ) as m:
        types = set()
        while (msg := m.recv_match()) is not None:
            types.add((msg.get_srcSystem(), msg.get_type()))
    assert (255, "HEARTBEAT") in types and (1, "GLOBAL_POSITION_INT") in types


def test_fleet_agent_and_run_take_the_key_file_and_mavsdk_refuses_it(
    tmp_path: Path, capsys
) -> None:
    from fleet_controller.cli import main

    key = tmp_path / "key"
    key.write_text("a passphrase\n")
    key.chmod(0o600)
    agent = ["agent", "--mqtt", "mqtt://127.0.0.1:9/fleet", "--uav-id", "0", "--uavs", "1",
             "--mavlink", "udpin:127.0.0.1:9"]  # fmt: skip
    assert main([*agent, "--signing-key", KEY.hex()]) == 2
    assert "--signing-key-file" in capsys.readouterr().err
    for argv in (
        [*agent, "--signing-key-file", str(key), "--vehicle-backend", "mavsdk"],
        ["run", "--signing-key-file", str(key), "--vehicle-backend", "mavsdk"],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "MAVSDK has no MAVLink 2 signing" in err and "passphrase" not in err
