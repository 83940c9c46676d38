"""The SITL launcher and ``fleet sitl`` against stand-in binaries (no ArduPilot/PX4 needed):
command lines, working directories, homes, SoH-scaled parameters, port checks that name
the taken port, an instance that dies, and stopping exactly what was started."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import sitl_tools
from sitl_fakes import write_fake

from energy import endurance_s
from energy.geo import ground_distance_m
from fleet_controller.core.config import SimConfig
from fleet_controller.core.errors import ConfigError
from fleet_controller.core.scenario import fleet_soh
from fleet_controller.sitl import (
    SitlConfig,
    SitlError,
    SitlFleet,
    find_copter_parm,
    port_free,
    ports_of,
)

pytestmark = pytest.mark.network


def free_instances(autopilot: str, n: int, start: int = 20) -> int:
    """First instance number >= ``start`` whose ``n`` instances' ports are all free (PX4:
    in this xdist worker's block, as the tests against real SITL)."""
    if autopilot == "px4":
        return sitl_tools.free_instances("px4", n)
    for first in range(start, 500 + 1):
        if all(
            port_free(proto, port)
            for k in range(n)
            for proto, port, _ in ports_of(autopilot, first + k)
        ):
            return first
    pytest.skip(f"no {n} free {autopilot} instances")


def parm_file(tmp_path: Path) -> Path:
    p = tmp_path / "copter.parm"
    p.write_text("FRAME_CLASS 1\n")
    return p


@pytest.mark.asyncio
async def test_ardupilot_instances_start_with_their_own_dirs_homes_and_parameters(
    tmp_path: Path,
) -> None:
    fake = write_fake(tmp_path, "ardupilot")
    first = free_instances("ardupilot", 2)
    cfg = SitlConfig(
        autopilot="ardupilot", vehicles=2, speedup=10, binary=str(fake),
        defaults=str(parm_file(tmp_path)), first_instance=first, seed=3,
        workdir=str(tmp_path / "work"), spacing_m=5.0,
    )  # fmt: skip
    async with SitlFleet(cfg) as sitl:
        assert sitl.urls == tuple(f"tcp:127.0.0.1:{5760 + 10 * (first + k)}" for k in range(2))
        seen = [json.loads((Path(i.workdir) / "args.json").read_text()) for i in sitl.instances]
        charger = sitl.charger
        assert charger is not None and all(s.armed is False for s in charger.status)
        pids = [i.pid for i in sitl.instances]
    expected_soh = fleet_soh(SimConfig(uavs=2, seed=3))
    for k, (inst, args) in enumerate(zip(sitl.instances, seen, strict=True)):
        argv = args["argv"]
        assert args["cwd"] == inst.workdir and inst.workdir.endswith(f"ardupilot{first + k}")
        assert f"-I{first + k}" in argv and argv[argv.index("--sysid") + 1] == str(first + k + 1)
        assert argv[argv.index("--serial0") : argv.index("--serial0") + 2] == ["--serial0", "tcp:0"]
        assert "-w" in argv and argv[argv.index("--speedup") + 1] == "10"
        assert inst.soh == pytest.approx(expected_soh[k])
        cap = 28.15 * float(endurance_s(0.0, inst.soh)) / 3.6
        extra = Path(argv[argv.index("--defaults") + 1].split(",")[1]).read_text()
        assert f"BATT_CAPACITY {round(cap)}" in extra and "FS_GCS_ENABLE 0" in extra
        assert f"BATT_CRT_MAH {round(cap * 0.02)}" in extra and "BATT_FS_CRT_ACT 1" in extra
        lat, lon, alt = inst.home
        assert argv[argv.index("--home") + 1].startswith(f"{lat:.7f},{lon:.7f},{alt:g}")
    a, b = (i.home for i in sitl.instances)
    assert ground_distance_m(a[0], a[1], b[0], b[1]) == pytest.approx(5.0, abs=0.01)
    for pid in pids:  # stopped: every process group is gone
        with pytest.raises(ProcessLookupError):
            os.killpg(pid, 0)
    assert all(port_free("tcp", 5760 + 10 * (first + k)) for k in range(2))


@pytest.mark.asyncio
async def test_px4_instances_get_their_environment(tmp_path: Path) -> None:
    fake = write_fake(tmp_path, "px4")
    first = free_instances("px4", 1)
    cfg = SitlConfig(
        autopilot="px4", vehicles=1, speedup=5, binary=str(fake), first_instance=first,
        soh=(0.6,), home=(47.3977, 8.5456, 488.0), workdir=str(tmp_path / "w"),
        params={"COM_DISARM_PRFLT": 15},
    )  # fmt: skip
    async with SitlFleet(cfg) as sitl:
        assert sitl.urls == (f"udpin:127.0.0.1:{14540 + first}",)
        inst = sitl.instances[0]
        seen = json.loads((Path(inst.workdir) / "args.json").read_text())
        await asyncio.sleep(0.3)
        assert sitl.charger is not None and sitl.charger.status[0].resets_sent > 0
    assert seen["argv"] == ["-d", "-i", str(first)]
    env = seen["env"]
    assert env["PX4_SIM_MODEL"] == "sihsim_quadx" and env["PX4_SIMULATOR"] == "sihsim"
    assert env["PX4_SIM_SPEED_FACTOR"] == "5"
    assert env["PX4_HOME_LAT"] == "47.3977000" and env["PX4_HOME_ALT"] == "488"
    assert env["PX4_PARAM_SIM_BAT_ENABLE"] == "0"  # the charger is the battery
    assert env["PX4_PARAM_COM_DISARM_PRFLT"] == "15"


def test_px4_without_charger_runs_its_own_battery_at_the_paper_endurance() -> None:
    cfg = SitlConfig(autopilot="px4", soh=(0.5,), charger=False)
    sitl = SitlFleet(cfg)
    params = sitl._params(0.5)
    assert params["SIM_BAT_ENABLE"] == 1 and params["SIM_BAT_MIN_PCT"] == 0
    assert params["SIM_BAT_DRAIN"] == round(float(endurance_s(0.0, 0.5)))


@pytest.mark.asyncio
async def test_a_taken_port_is_named_and_nothing_starts(tmp_path: Path) -> None:
    fake = write_fake(tmp_path, "ardupilot")
    first = free_instances("ardupilot", 1)
    port = 5762 + 10 * first
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
        s.listen()
        cfg = SitlConfig(
            binary=str(fake), defaults=str(parm_file(tmp_path)), first_instance=first,
            workdir=str(tmp_path / "w"),
        )  # fmt: skip
        with pytest.raises(SitlError, match=f"TCP {port} \\(SERIAL1 \\(charger link\\)"):
            async with SitlFleet(cfg):
                pass  # pragma: no cover
    assert not (tmp_path / "w" / f"ardupilot{first}" / "args.json").exists()


@pytest.mark.asyncio
async def test_an_instance_that_dies_is_reported_with_its_log(tmp_path: Path) -> None:
    fake = tmp_path / "arducopter"
    fake.write_text(f"#!{sys.executable}\nprint('bad parameter file')\nraise SystemExit(3)\n")
    fake.chmod(0o755)
    cfg = SitlConfig(
        binary=str(fake), defaults=str(parm_file(tmp_path)),
        first_instance=free_instances("ardupilot", 1), workdir=str(tmp_path / "w"),
    )  # fmt: skip
    with pytest.raises(SitlError, match="exited with 3") as info:
        async with SitlFleet(cfg):
            pass  # pragma: no cover
    assert any("bad parameter file" in note for note in info.value.__notes__)


def test_config_errors_name_the_bad_value(tmp_path: Path) -> None:
    for kwargs, needle in [
        ({"autopilot": "inav"}, "'inav'"),
        ({"autopilot": "px4", "first_instance": 8, "vehicles": 3}, "8..10"),
        ({"vehicles": 0}, "0"),
        ({"speedup": -1}, "-1"),
        ({"soh_min": 0.9, "soh_max": 0.2}, "(0.9, 0.2)"),
        ({"soh": (0.5,), "vehicles": 2}, "(0.5,)"),
        ({"params": {"bad name": 1}}, "'bad name'"),
        ({"home": (95.0, 0.0, 0.0)}, "95.0"),
    ]:
        with pytest.raises(ConfigError) as info:
            SitlConfig(**kwargs)
        assert needle in str(info.value), (kwargs, str(info.value))


def test_missing_binary_and_copter_parm_are_explained(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("ARDUCOPTER", str(tmp_path / "nope"))
    with pytest.raises(SitlError, match="no ardupilot SITL binary"):
        asyncio.run(SitlFleet(SitlConfig()).__aenter__())
    tree = tmp_path / "ardupilot"
    (tree / "build/sitl/bin").mkdir(parents=True)
    parm = tree / "Tools/autotest/default_params/copter.parm"
    parm.parent.mkdir(parents=True)
    parm.write_text("")
    monkeypatch.delenv("ARDUCOPTER_DEFAULTS", raising=False)
    assert find_copter_parm(str(tree / "build/sitl/bin/arducopter")) == parm
    assert find_copter_parm("/x/arducopter", str(tmp_path / "missing.parm")) is None
    assert math.isfinite(SitlConfig().capacity_mah(1.0))


def test_fleet_sitl_prints_the_urls_and_stops_on_sigint(tmp_path: Path) -> None:
    fake = write_fake(tmp_path, "ardupilot")
    first = free_instances("ardupilot", 2)
    env = {**os.environ, "ARDUCOPTER": str(fake), "ARDUCOPTER_DEFAULTS": str(parm_file(tmp_path))}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    cmd = [sys.executable, "-m", "fleet_controller.cli", "sitl", "--vehicles", "2",
           "--speedup", "10", "--first-instance", str(first), "--seed", "3"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    lines = []
    assert proc.stdout is not None
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("  fleet run"):
            break
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    text = "".join(lines) + out
    assert proc.returncode == 0, err
    urls = " ".join(f"tcp:127.0.0.1:{5760 + 10 * (first + k)}" for k in range(2))
    assert f"fleet run --vehicles 2 --speedup 10 --connect {urls}" in text
    assert f"copter 1: sysid {first + 2}" in text and "stopped every instance" in text
    assert all(port_free("tcp", 5760 + 10 * (first + k)) for k in range(2))


def test_fleet_sitl_without_a_binary_says_where_it_looked(tmp_path: Path) -> None:
    env = {**os.environ, "ARDUCOPTER": str(tmp_path / "missing")}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1])
    out = subprocess.run(
        [sys.executable, "-m", "fleet_controller.cli", "sitl"],
        capture_output=True, text=True, env=env, timeout=60,
    )  # fmt: skip
    assert out.returncode == 1
    assert "no ardupilot SITL binary" in out.stderr and "Traceback" not in out.stderr
