"""Every command MavlinkVehicle sends is ACCEPTED by real autopilots (SITL).

Run when ``PX4_SITL`` points at PX4's ``px4`` binary (SIH) or ``ARDUCOPTER`` at
ArduCopter's SITL binary; skipped otherwise (``pytest -m sitl``). Each test starts one
instance with a high instance number, flies arm, take-off, DO_REPOSITION, RTL and land,
and stops only the process group it started.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sitl_tools import (
    check_delivery,
    check_mission,
    check_replan,
    fly_delivery,
    fly_mission,
    free_instances,
    replan_in_flight,
)

from fleet_controller.core.errors import CommandRejected
from fleet_controller.testing import distance_m, offset_m
from fleet_controller.transports.mavlink import LinkConfig, MavlinkVehicle

pytestmark = [pytest.mark.sitl, pytest.mark.network, pytest.mark.slow]


@contextlib.contextmanager
def _started(cmd: list[str], cwd: Path, env: dict[str, str]) -> Iterator[None]:
    with open(cwd / "sitl.log", "wb") as log:
        # the shell stays as SITL's parent (ArduPilot SITL exits when its parent dies)
        proc = subprocess.Popen(
            ["bash", "-c", " ".join(cmd)], cwd=cwd, env=env, stdout=log, stderr=log,
            start_new_session=True,
        )  # fmt: skip
    try:
        yield
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=20)


async def _fly(url: str, speedup: float, *, px4: bool) -> None:
    async with MavlinkVehicle.from_url(url, link_config=LinkConfig(speedup=speedup)) as v:
        await v.wait_ready(120)
        await v.arm()
        await v.takeoff(12.0)
        async with asyncio.timeout(120):
            while v.position is None or v.position.relative_alt_m < 11.0:
                await asyncio.sleep(0.2)
        lat, lon = offset_m(v.home[0], v.home[1], 60.0, 60.0)
        await v.goto(lat, lon, 12.0)  # PX4: COMMAND_INT in GLOBAL_INT, or result 9
        async with asyncio.timeout(120):
            while distance_m(v.position.lat_deg, v.position.lon_deg, lat, lon) > 3.0:
                await asyncio.sleep(0.2)
        if px4:  # the frame matters on PX4: any other is refused
            h = v.home
            xyz = (round(h[0] * 1e7), round(h[1] * 1e7), h[2] + 12.0)
            with pytest.raises(CommandRejected) as info:
                await v._command(192, -1.0, 1.0, 0.0, math.nan, frame=0, xyz=xyz)
            assert info.value.result == 9  # type: ignore[attr-defined]
        await v.return_to_launch()
        await asyncio.sleep(2.0)
        await v.land()
        async with asyncio.timeout(180):
            while v.status.armed:
                await asyncio.sleep(0.5)
        assert v.rejected_samples == {}


@pytest.mark.asyncio
async def test_px4_sih_accepts_every_command(tmp_path: Path) -> None:
    binary = os.environ.get("PX4_SITL")
    if not binary:
        pytest.skip("PX4_SITL is not set")
    n = free_instances("px4", 1)
    env = {**os.environ, "PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim",
           "PX4_SIM_SPEED_FACTOR": "5", "PX4_PARAM_SIM_BAT_ENABLE": "1"}  # fmt: skip
    with _started([binary, "-d", "-i", str(n)], tmp_path, env):
        await _fly(f"udpin:127.0.0.1:{14540 + n}", 5.0, px4=True)


@pytest.mark.asyncio
async def test_arducopter_accepts_every_command(tmp_path: Path) -> None:
    binary = os.environ.get("ARDUCOPTER")
    if not binary:
        pytest.skip("ARDUCOPTER is not set")
    i = free_instances("ardupilot", 1)
    parm = Path(binary).parents[3] / "Tools/autotest/default_params/copter.parm"
    cmd = [binary, "--model", "quad", "--speedup", "10", "--defaults", str(parm), "-I", str(i),
           "--sysid", str(i + 1), "-w", "--serial0", "tcp:0"]  # fmt: skip
    with _started(cmd, tmp_path, dict(os.environ)):
        time.sleep(1.0)
        await _fly(f"tcp:127.0.0.1:{5760 + 10 * i}", 10.0, px4=False)


async def _on_px4(tmp_path: Path, n: int, script: Any) -> Any:
    """``script(url, speedup)`` against a PX4 SIH instance ``n`` started for it."""
    binary = os.environ.get("PX4_SITL")
    if not binary:
        pytest.skip("PX4_SITL is not set")
    env = {**os.environ, "PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim",
           "PX4_SIM_SPEED_FACTOR": "5", "PX4_PARAM_SIM_BAT_ENABLE": "1"}  # fmt: skip
    with _started([binary, "-d", "-i", str(n)], tmp_path, env):
        return await script(f"udpin:127.0.0.1:{14540 + n}", 5.0)


async def _on_arducopter(tmp_path: Path, i: int, script: Any) -> Any:
    """``script(url, speedup)`` against an ArduCopter instance ``i`` started for it."""
    binary = os.environ.get("ARDUCOPTER")
    if not binary:
        pytest.skip("ARDUCOPTER is not set")
    parm = Path(binary).parents[3] / "Tools/autotest/default_params/copter.parm"
    cmd = [binary, "--model", "quad", "--speedup", "10", "--defaults", str(parm), "-I", str(i),
           "--sysid", str(i + 1), "-w", "--serial0", "tcp:0"]  # fmt: skip
    with _started(cmd, tmp_path, dict(os.environ)):
        time.sleep(1.0)
        return await script(f"tcp:127.0.0.1:{5760 + 10 * i}", 10.0)


async def _on_arducopter_udp(tmp_path: Path, i: int, script: Any) -> Any:
    """``script(url, speedup)`` against an ArduCopter instance ``i`` that sends its MAVLink
    to a UDP port the link listens on (``--serial0 udpclient:``; the link's ``udpin``, as
    PX4 SITL and MAVProxy's outputs are flown)."""
    binary = os.environ.get("ARDUCOPTER")
    if not binary:
        pytest.skip("ARDUCOPTER is not set")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:  # a free port, not 14550
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    parm = Path(binary).parents[3] / "Tools/autotest/default_params/copter.parm"
    cmd = [binary, "--model", "quad", "--speedup", "10", "--defaults", str(parm), "-I", str(i),
           "--sysid", str(i + 1), "-w", "--serial0", f"udpclient:127.0.0.1:{port}"]  # fmt: skip
    with _started(cmd, tmp_path, dict(os.environ)):
        return await script(f"udpin:127.0.0.1:{port}", 10.0)


@pytest.mark.asyncio
async def test_px4_sih_flies_a_delivery_mission_and_lands_by_itself(tmp_path: Path) -> None:
    check_mission("px4", await _on_px4(tmp_path, free_instances("px4", 1), fly_mission))


@pytest.mark.asyncio
async def test_arducopter_flies_a_delivery_mission_and_lands_by_itself(tmp_path: Path) -> None:
    check_mission(
        "ardupilot", await _on_arducopter(tmp_path, free_instances("ardupilot", 1), fly_mission)
    )


@pytest.mark.asyncio
async def test_px4_sih_takes_a_new_mission_in_flight(tmp_path: Path) -> None:
    check_replan(await _on_px4(tmp_path, free_instances("px4", 1), replan_in_flight))


@pytest.mark.asyncio
async def test_arducopter_takes_a_new_mission_in_flight(tmp_path: Path) -> None:
    check_replan(await _on_arducopter(tmp_path, free_instances("ardupilot", 1), replan_in_flight))


@pytest.mark.asyncio
async def test_arducopter_flies_every_leg_of_a_delivery(tmp_path: Path) -> None:
    check_delivery(await _on_arducopter(tmp_path, free_instances("ardupilot", 1), fly_delivery))


@pytest.mark.asyncio
async def test_arducopter_flies_every_leg_of_a_delivery_over_udp(tmp_path: Path) -> None:
    """The link's UDP endpoint (transports.udp) against a real autopilot."""
    check_delivery(await _on_arducopter_udp(tmp_path, free_instances("ardupilot", 1), fly_delivery))
