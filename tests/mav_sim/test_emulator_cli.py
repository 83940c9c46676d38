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
    key_file = tmp_path / "key"
    key_file.write_text("ab" * 32 + "\n")
    key_file.chmod(0o600)
    cmd = [
        sys.executable, "-m", "fleet_controller.cli", "emulate", "--vehicles", "3",
        "--autopilot", "ardupilot", "--port", str(port), "--speedup", "10", "--seed", "4",
        "--soh", "0.6,0.9", "--signing-key-file", str(key_file), "--tlog", str(tlog),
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
        (["emulate", "--param", "NOT_A_PARAM=1"], "NOT_A_PARAM"),
    ],
)
def test_emulate_bad_values_exit_2(argv, needle, capsys) -> None:
    assert main(argv) == 2
    assert needle in capsys.readouterr().err


def test_emulate_refuses_a_key_in_argv_and_names_a_bad_key_file(tmp_path, capsys) -> None:
    assert main(["emulate", "--signing-key", "ab" * 32]) == 2
    err = capsys.readouterr().err
    assert "--signing-key-file" in err and "ab" * 32 not in err
    missing = tmp_path / "nope"
    assert main(["emulate", "--signing-key-file", str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err


def test_emulate_param_needs_a_value(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["emulate", "--param", "COM_LOW_BAT_ACT"])
    assert exc.value.code == 2 and "'COM_LOW_BAT_ACT'" in capsys.readouterr().err


def test_emulate_sets_the_embedded_fleets_params_and_more() -> None:
    import argparse

    from fleet_controller.cli.emulate import build_config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["emulate", "--param", "com_dl_loss_t=30"])
    assert build_config(args).params == (("COM_LOW_BAT_ACT", 0.0), ("COM_DL_LOSS_T", 30.0))
    args = parser.parse_args(["emulate", "--autopilot", "ardupilot"])
    assert build_config(args).params == ()


def test_emulate_home() -> None:
    import argparse

    from fleet_controller.cli.emulate import build_config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    cfg = build_config(parser.parse_args(["emulate", "--home", "47.3977,8.5456"]))
    assert (cfg.home_lat_deg, cfg.home_lon_deg) == (47.3977, 8.5456)
    with pytest.raises(SystemExit):
        parser.parse_args(["emulate", "--home", "47.3977"])
