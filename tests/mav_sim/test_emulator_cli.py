"""``fleet emulate`` runs until SIGINT, printing endpoints, and stops cleanly."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from fleet_controller.cli import main


@pytest.mark.network
def test_emulate_stops_cleanly_on_sigint(udp_ports, tmp_path) -> None:
    port = udp_ports(1)
    tlog = tmp_path / "cli.tlog"
    cmd = [
        sys.executable, "-m", "fleet_controller.cli", "emulate", "--vehicles", "3",
        "--autopilot", "ardupilot", "--port", str(port), "--speedup", "10", "--seed", "4",
        "--soh", "0.6,0.9", "--signing-key", "ab" * 32, "--tlog", str(tlog),
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines = [proc.stdout.readline() for _ in range(2)]
        assert "3 ardupilot vehicle(s)" in lines[0]
        assert f"udpin:127.0.0.1:{port}" in lines[1] and "sysid 1,2,3" in lines[1]
        time.sleep(1.5)  # let it stream a little, so the tlog has content
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert "stopped after" in out and "Traceback" not in err
    assert tlog.stat().st_size > 0


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["emulate", "--soh", "0.9,0.1"], "(0.9, 0.1)"),
        (["emulate", "--vehicles", "0"], "n_vehicles"),
        (["emulate", "--speedup", "0"], "speedup"),
        (["emulate", "--port", "70000"], "70000"),
    ],
)
def test_emulate_bad_values_exit_2(argv, needle, capsys) -> None:
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def test_emulate_bad_key_exits_2(capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main(["emulate", "--signing-key", "zz"])
    assert info.value.code == 2
    assert "'zz'" in capsys.readouterr().err
