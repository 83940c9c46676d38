"""The ``fleet`` command: bad input exits 2 naming the value; the README's commands."""

from __future__ import annotations

import builtins
import json
import subprocess
import sys
from pathlib import Path

import pytest

from fleet_controller.cli import main

ROOT = Path(__file__).resolve().parents[1]
FLEET = [sys.executable, "-m", "fleet_controller.cli"]


@pytest.mark.parametrize(
    ("argv", "word"),
    [
        (["sim", "--tau", "-1"], "tau_min"),
        (["sim", "--strategy", "best-guess"], "best-guess"),
        (["sim", "--mass-range", "5,1"], "mass range reversed"),
        (["sim", "--distance-range", "6000,1000"], "distance range reversed"),
        (["sim", "--strategy", "threshold-120"], "threshold-120"),
        (["sim", "--xi", "1.5"], "xi"),
        (["sim", "--config", "/nonexistent.toml"], "/nonexistent.toml"),
        (["run", "--speedup", "0"], "speedup"),
    ],
)
def test_bad_input_exits_2_naming_the_value(argv, word, capsys) -> None:
    assert main(argv) == 2
    assert word in capsys.readouterr().err


def test_bad_toml_key_is_named(tmp_path, capsys) -> None:
    f = tmp_path / "c.toml"
    f.write_text("uavs = 3\nnot_a_field = 1\n")
    assert main(["sim", "--config", str(f)]) == 2
    assert "not_a_field" in capsys.readouterr().err


def test_sim_json_has_the_documented_keys() -> None:
    out = subprocess.run(
        [*FLEET, "sim", "--weeks", "0.02", "--json"], capture_output=True, text=True, check=True
    )
    d = json.loads(out.stdout)
    for key in ("orders", "delivered", "aborted", "lost", "backlog_age_h_by_week", "config"):
        assert key in d
    assert len(d["config"]["soh"]) == 25


def test_a_command_whose_optional_dependency_is_missing_says_so(monkeypatch, capsys) -> None:
    real = builtins.__import__

    def fake(name, *args, **kwargs):
        if name.startswith("pyarrow"):
            raise ModuleNotFoundError("No module named 'pyarrow'", name="pyarrow")
        return real(name, *args, **kwargs)

    names = (
        "cli.sweep",
        "cli.report",
        "experiments.sweep",
        "experiments.records",
        "experiments.executor",
        "experiments.report",
        "experiments.figures",
    )
    for name in names:  # forget them (module and package attribute) so they import anew
        monkeypatch.delitem(sys.modules, f"fleet_controller.{name}", raising=False)
        package, _, attr = f"fleet_controller.{name}".rpartition(".")
        if package in sys.modules:
            monkeypatch.delattr(sys.modules[package], attr, raising=False)
    monkeypatch.setattr(builtins, "__import__", fake)
    assert main(["sweep"]) == 2
    assert "ready-bid-go[sweep]" in capsys.readouterr().err


def test_readme_opens_with_the_two_commands_and_ci_runs_the_test_one() -> None:
    lines = [ln for ln in (ROOT / "README.md").read_text().splitlines() if ln.startswith("python3")]
    main_job, tests = (ln.split("#")[0].strip() for ln in lines[:2])
    assert "fleet run" in main_job and "pytest" in tests
    assert tests in (ROOT / ".ci" / "run").read_text()


def _closed_tcp_port() -> int:
    import socket

    with socket.socket() as s:  # bound, never listening: a connect is refused
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_runtime_io_errors_are_one_line_with_their_own_exit_status(tmp_path: Path) -> None:
    port = _closed_tcp_port()
    argv = [
        *FLEET,
        "run",
        "--vehicles",
        "1",
        "--hours",
        "0.01",
        "--connect",
        f"tcp:127.0.0.1:{port}",
    ]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert out.returncode == 4, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and f"127.0.0.1:{port}" in lines[0] and "--debug" in lines[0], lines
    debug = subprocess.run([*argv, "--debug"], capture_output=True, text=True, timeout=120)
    assert debug.returncode != 0 and "Traceback" in debug.stderr
    tlog = tmp_path / "no" / "such" / "dir" / "x.tlog"
    out = subprocess.run(
        [*FLEET, "run", "--vehicles", "1", "--hours", "0.01", "--tlog", str(tlog)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 4 and str(tlog) in out.stderr and "Traceback" not in out.stderr


def test_a_missing_orders_file_is_a_configuration_error(tmp_path: Path, capsys) -> None:
    missing = tmp_path / "orders.jsonl"
    assert main(["run", "--hours", "0.01", "--orders-file", str(missing)]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "no such file" in err


@pytest.mark.parametrize(
    ("command", "option"),
    [
        ("run", "--hours"),
        ("emulate", "--vehicles"),
        ("fc", "--bid-window"),
        ("agent", "--cruise-alt"),
        ("sweep", "--runs"),
        ("report", "--out"),
        ("sitl", "--vehicles"),
        ("broker-config", "--port"),
    ],
)
def test_every_command_shows_its_defaults_in_help(command: str, option: str, capsys) -> None:
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0
    lines = capsys.readouterr().out.splitlines()
    start = next(i for i, line in enumerate(lines) if line.strip().startswith(option + " "))
    entry = [lines[start]]
    for line in lines[start + 1 :]:  # its wrapped help, up to the next option or section
        if not line.startswith("    ") or line.strip().startswith("-"):
            break
        entry.append(line)
    assert "default" in " ".join(entry), entry
