"""``fleet inspect`` on a .tlog written by the emulator and on a live link."""

from __future__ import annotations

import asyncio
import json
import socket

import pytest

import mav_sim
from fleet_controller.cli import main


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def tlog_path(tmp_path_factory) -> str:
    path = str(tmp_path_factory.mktemp("tlog") / "fleet.tlog")
    cfg = mav_sim.EmulatorConfig(n_vehicles=2, port=_free_port(), tlog_path=path, speedup=5)

    async def record() -> None:
        async with mav_sim.EmulatedFleet(cfg):
            await asyncio.sleep(1.2)

    asyncio.run(record())
    return path


@pytest.mark.network
def test_inspect_tlog_json(tlog_path, capsys) -> None:
    assert main(["inspect", tlog_path, "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["messages"] > 10 and summary["bad_frames"] == 0
    assert set(summary["systems"]) == {"1", "2"}
    hb = summary["systems"]["2"]["HEARTBEAT"]
    assert hb["count"] >= 1 and hb["latest"]["autopilot"] == 12
    gpi = summary["systems"]["1"]["GLOBAL_POSITION_INT"]
    assert gpi["rate_hz"] == pytest.approx(5.0, rel=0.3)
    assert gpi["latest"]["relative_alt"] == 0


@pytest.mark.network
def test_inspect_filters_and_dump(tlog_path, capsys) -> None:
    assert main(["inspect", tlog_path, "--sysid", "2", "--type", "heartbeat", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert list(summary["systems"]) == ["2"] and list(summary["systems"]["2"]) == ["HEARTBEAT"]
    assert main(["inspect", tlog_path, "--type", "SYS_STATUS", "--dump"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines and all("SYS_STATUS" in line for line in lines)


@pytest.mark.network
def test_inspect_table(tlog_path, capsys) -> None:
    assert main(["inspect", tlog_path]) == 0
    out = capsys.readouterr().out
    assert "GLOBAL_POSITION_INT" in out and "BATTERY_STATUS" in out


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["inspect", "no-such.tlog"], "no-such.tlog"),
        (["inspect", "nonsense"], "nonsense"),
        (["inspect", "udpin:127.0.0.1:9", "--json"], "--duration"),
        (["inspect", "udpin:127.0.0.1:9", "--duration", "-1"], "-1"),
    ],
)
def test_inspect_bad_input_exits_2(argv, needle, capsys) -> None:
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


@pytest.mark.asyncio
@pytest.mark.network
async def test_inspect_live_url(capsys) -> None:
    port = _free_port()
    cfg = mav_sim.EmulatorConfig(n_vehicles=3, port=port, speedup=10)
    async with mav_sim.EmulatedFleet(cfg):
        argv = ["inspect", f"udpin:127.0.0.1:{port}", "--json", "--duration", "1.5"]
        assert await asyncio.to_thread(main, argv) == 0
    summary = json.loads(capsys.readouterr().out)
    assert set(summary["systems"]) == {"1", "2", "3"}
    assert summary["systems"]["3"]["GLOBAL_POSITION_INT"]["count"] >= 3
