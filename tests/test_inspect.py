"""``fleet inspect`` on a .tlog written by the emulator, on hand-made tlogs, on a live link
and on a serial port (a pseudo-terminal), and on input that is not MAVLink."""

from __future__ import annotations

import asyncio
import json
import os
import re
import socket
import struct
import sys
import threading
import time
from pathlib import Path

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
            await asyncio.sleep(2.5)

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
    assert hb["named"]["autopilot"] == "MAV_AUTOPILOT_PX4"
    assert hb["named"]["type"] == "MAV_TYPE_QUADROTOR" and hb["named"]["mode"]
    gpi = summary["systems"]["1"]["GLOBAL_POSITION_INT"]
    assert gpi["rate_hz"] == pytest.approx(5.0, rel=0.3)
    assert gpi["peak_rate_hz"] is None  # under one 5-s window of log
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


@pytest.mark.asyncio
@pytest.mark.network
async def test_two_emulators_on_one_port_are_two_vehicles_on_sysid_1(capsys) -> None:
    """Two ``fleet emulate`` on the same ports: both send as sysid 1; the inspector says so
    (``duplicate_sysids`` in --json, a warning on stderr), and one emulator alone is clean."""
    port = _free_port()
    one = mav_sim.EmulatorConfig(n_vehicles=1, port=port, speedup=10)
    argv = ["inspect", f"udpin:127.0.0.1:{port}", "--json", "--duration", "2.5"]
    async with mav_sim.EmulatedFleet(one):
        assert await asyncio.to_thread(main, argv) == 0
        alone = capsys.readouterr()
        async with mav_sim.EmulatedFleet(one):
            assert await asyncio.to_thread(main, argv) == 0
    both = capsys.readouterr()
    assert json.loads(alone.out)["duplicate_sysids"] == {} and "warning" not in alone.err
    dup = json.loads(both.out)["duplicate_sysids"]
    assert list(dup) == ["1"] and dup["1"].startswith("HEARTBEATs from 127.0.0.1:"), dup
    assert "two vehicles use sysid 1" in both.err


def test_interleaved_sequence_numbers_are_two_senders_and_loss_is_not() -> None:
    from fleet_controller.transports.mavlink.duplicates import DuplicateWatch

    lossy = DuplicateWatch()
    assert not any(lossy.sequence(1, seq % 256) for seq in range(0, 400, 3))  # gaps of 3
    mixed = DuplicateWatch()
    seqs = [x for k in range(60) for x in (k % 256, (k + 128) % 256)]  # two counters
    assert any(mixed.sequence(1, s) for s in seqs)


# -- hand-made tlogs: names, bursts, short spans ----------------------------------------------


def _mav(sysid: int = 1):  # -> (the dialect module, a MAVLink encoder)
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    return mavlink, mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)


def _write_tlog(path: Path, frames: list[tuple[float, bytes]]) -> Path:
    with path.open("wb") as f:
        for t, data in frames:
            f.write(struct.pack(">Q", round(t * 1e6)) + data)
    return path


def _command_tlog(path: Path) -> Path:
    """A PX4 vehicle (sysid 1) and an ArduPilot copter in GUIDED (sysid 2) for 4 s; the GCS
    arms 1 once a second and 1 answers with bursts of 3 ACKs 0.3 ms apart; 2 sends two
    ACKs 0.5 ms apart only."""
    _, px4 = _mav(1)
    _, apm = _mav(2)
    _, gcs = _mav(255)
    t0 = 1_700_000_000.0
    frames: list[tuple[float, bytes]] = []
    for k in range(5):
        t = t0 + k
        frames.append((t, px4.heartbeat_encode(2, 12, 129, 0x04040000, 4).pack(px4)))
        frames.append((t + 0.01, apm.heartbeat_encode(2, 3, 217, 4, 4).pack(apm)))
        frames.append(
            (t + 0.1, gcs.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs))
        )
        for b in range(3):
            frames.append((t + 0.2 + 0.0003 * b, px4.command_ack_encode(400, 0).pack(px4)))
    frames.append((t0 + 0.5, apm.command_ack_encode(22, 4).pack(apm)))
    frames.append((t0 + 0.5005, apm.command_ack_encode(22, 4).pack(apm)))
    frames.sort()
    return _write_tlog(path, frames)


def test_commands_results_and_modes_by_name_and_rates_without_bursts(tmp_path, capsys) -> None:
    tlog = str(_command_tlog(tmp_path / "cmd.tlog"))
    assert main(["inspect", tlog, "--json"]) == 0
    s = json.loads(capsys.readouterr().out)["systems"]
    ack = s["1"]["COMMAND_ACK"]
    assert ack["count"] == 15 and ack["latest"]["command"] == 400
    assert ack["named"] == {
        "command": "MAV_CMD_COMPONENT_ARM_DISARM",
        "result": "MAV_RESULT_ACCEPTED",
    }
    assert ack["rate_hz"] == pytest.approx(1.0)  # one burst a second, not 3,333 Hz
    assert s["255"]["COMMAND_LONG"]["named"]["command"] == "MAV_CMD_COMPONENT_ARM_DISARM"
    short = s["2"]["COMMAND_ACK"]
    assert short["count"] == 2 and short["rate_hz"] is None  # 0.5 ms of span: no rate
    assert short["named"]["result"] == "MAV_RESULT_FAILED"
    assert s["2"]["HEARTBEAT"]["named"]["mode"] == "GUIDED"  # ArduCopter's mode map
    assert s["2"]["HEARTBEAT"]["named"]["autopilot"] == "MAV_AUTOPILOT_ARDUPILOTMEGA"
    assert "ARMED" in s["1"]["HEARTBEAT"]["named"]["base_mode"]
    assert s["1"]["HEARTBEAT"]["named"]["mode"]  # PX4's map (main/sub mode)
    assert main(["inspect", tlog, "--type", "COMMAND_ACK", "--sysid", "1", "--dump"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 15
    assert "command=MAV_CMD_COMPONENT_ARM_DISARM (400)" in lines[0]
    assert "result=MAV_RESULT_ACCEPTED (0)" in lines[0]
    assert main(["inspect", tlog]) == 0
    table = capsys.readouterr().out
    assert "MAV_RESULT_ACCEPTED" in table and "GUIDED" in table


def test_peak_rate_over_windows_of_log_time(tmp_path, capsys) -> None:
    """10 s of a 2 Hz stream with 2 s at 10 Hz in the middle: the whole-span rate is the
    average, the peak is the fastest 5-s window."""
    _, m = _mav(1)
    t0 = 1_700_000_000.0
    times = [t0 + 0.5 * k for k in range(21)] + [t0 + 4.0 + 0.1 * k for k in range(1, 20)]
    frames = [(t, m.heartbeat_encode(2, 12, 0, 0, 3).pack(m)) for t in sorted(set(times))]
    tlog = str(_write_tlog(tmp_path / "rates.tlog", sorted(frames)))
    assert main(["inspect", tlog, "--json"]) == 0
    hb = json.loads(capsys.readouterr().out)["systems"]["1"]["HEARTBEAT"]
    n = len(frames)
    assert hb["rate_hz"] == pytest.approx((n - 1) / 10.0, rel=1e-3)
    assert hb["peak_rate_hz"] == pytest.approx((19 + 6) / 5.0, abs=0.41)


# -- input that is not MAVLink -----------------------------------------------------------------


def test_input_that_is_not_mavlink_is_a_one_line_error(tmp_path, capsys, tlog_path) -> None:
    garbage = tmp_path / "random.tlog"
    garbage.write_bytes(os.urandom(300_000))
    text = tmp_path / "notes.txt"
    text.write_text("hello, this is not a telemetry log\n" * 500)
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    mostly_bad = tmp_path / "mostly-bad.tlog"  # a real log followed by far more junk
    real = Path(tlog_path).read_bytes()
    mostly_bad.write_bytes(real + os.urandom(3 * len(real)))
    for path, why in [
        (garbage, "not MAVLink"),
        (text, "not MAVLink"),
        (empty, "no MAVLink messages"),
        (mostly_bad, "bytes are not in valid frames"),
    ]:
        for extra in ([], ["--json"], ["--dump"]):
            assert main(["inspect", str(path), *extra]) == 2, (path, extra)
            captured = capsys.readouterr()
            err = captured.err.strip()
            assert len(err.splitlines()) == 1 and why in err and str(path) in err, err
            assert '"systems"' not in captured.out  # no summary of nothing


def test_a_large_non_mavlink_file_is_refused_early(tmp_path, capsys) -> None:
    big = tmp_path / "video.tlog"
    big.write_bytes(os.urandom(20_000_000))
    assert main(["inspect", str(big), "--json"]) == 2
    err = capsys.readouterr().err
    seen = re.search(r"not MAVLink: .*?(?:the first |in )(\d+) bytes", err)
    assert seen, err
    assert int(seen.group(1)) <= 1 << 20  # it stopped early, not after 20 MB of noise


# -- serial ports ---------------------------------------------------------------------------------


class _SerialFeeder:
    """A pseudo-terminal with a vehicle writing MAVLink into it (a USB telemetry link)."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        self.device = os.ttyname(self.slave)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        _, m = _mav(7)
        while not self.stop.is_set():
            try:
                os.write(self.master, m.heartbeat_encode(2, 3, 81, 5, 3).pack(m))
                os.write(self.master, m.command_ack_encode(511, 0).pack(m))
            except OSError:
                return
            time.sleep(0.05)

    def __enter__(self) -> _SerialFeeder:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(2)
        os.close(self.master)
        os.close(self.slave)


@pytest.mark.parametrize("style", ["serial:{dev}:57600", "serial:{dev}", "{dev}"])
def test_serial_ports(style, capsys) -> None:
    pytest.importorskip("serial", reason="pip install pyserial")
    with _SerialFeeder() as port:
        source = style.format(dev=port.device)
        assert main(["inspect", source, "--json", "--duration", "1.5"]) == 0
    s = json.loads(capsys.readouterr().out)["systems"]["7"]
    assert s["HEARTBEAT"]["count"] >= 5 and s["HEARTBEAT"]["named"]["mode"] == "LOITER"
    assert s["COMMAND_ACK"]["named"]["command"] == "MAV_CMD_SET_MESSAGE_INTERVAL"


def test_serial_without_pyserial_says_which_extra(monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "serial", None)  # import serial -> ImportError
    with _SerialFeeder() as port:
        assert main(["inspect", f"serial:{port.device}:57600", "--json", "--duration", "1"]) == 2
    err = capsys.readouterr().err
    assert "pyserial" in err and "ready-bid-go[serial]" in err and len(err.splitlines()) == 1


def test_serial_device_that_does_not_exist(capsys) -> None:
    assert main(["inspect", "serial:/dev/ttyNOPE0:57600", "--json", "--duration", "1"]) == 2
    assert "/dev/ttyNOPE0" in capsys.readouterr().err


def test_inspect_help_shows_defaults_and_serial_urls(capsys) -> None:
    with pytest.raises(SystemExit):
        main(["inspect", "--help"])
    out = capsys.readouterr().out
    assert "serial:/dev/ttyUSB0:57600" in out and "(default: 57600)" in out


def test_a_udp_port_another_process_listens_on_is_an_error(capsys) -> None:
    import socket

    from fleet_controller.cli import main

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as pymavlink binds
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        assert main(["inspect", f"udpin:127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert f"UDP port {port} is in use" in err and "split" in err
