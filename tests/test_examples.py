"""``examples/quickstart.py`` and ``examples/sitl_ardupilot.py`` run (the SITL one skips
without an ``arducopter`` binary); the SITL launcher starts and stops its instances."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path
from types import ModuleType

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def load_sitl() -> ModuleType:
    spec = importlib.util.spec_from_file_location("sitl_ardupilot", EXAMPLES / "sitl_ardupilot.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.network
@pytest.mark.slow
def test_quickstart_runs_and_prints_the_summary() -> None:
    cmd = [sys.executable, str(EXAMPLES / "quickstart.py")]
    cmd += ["--hours", "1", "--vehicles", "3", "--speedup", "500"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=90)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "quickstart: 3 UAVs, 1.00 sim h, 500x, seed 42" in out
    m = re.search(r"orders (\d+)  delivered (\d+)  pending (\d+)  aborted \d+  lost 0", out)
    assert m, out
    orders, delivered, pending = map(int, m.groups())
    assert orders > 0 and delivered > 0 and orders == delivered + pending
    assert all(f"uav-{i:02d}  delivered" in out for i in range(3))
    assert "STILL IN THE AIR" not in out and "Traceback" not in proc.stderr


@pytest.mark.network
@pytest.mark.slow
def test_sitl_ardupilot_example() -> None:
    if load_sitl().find_arducopter() is None:
        pytest.skip("no arducopter binary (set ARDUCOPTER or put it on PATH)")
    cmd = [sys.executable, str(EXAMPLES / "sitl_ardupilot.py")]
    cmd += ["--vehicles", "2", "--hours", "0.05", "--speedup", "10"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "sitl_ardupilot: 2 copters" in proc.stdout and "lost 0" in proc.stdout


def test_sitl_ardupilot_without_a_binary_skips_with_exit_0(tmp_path: Path) -> None:
    env = {**os.environ, "ARDUCOPTER": str(tmp_path / "missing" / "arducopter")}
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / "sitl_ardupilot.py")],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("SKIP: no ArduPilot SITL binary")


def test_sitl_command_lines_ports_and_homes(tmp_path: Path, monkeypatch) -> None:
    sitl = load_sitl()
    parm = tmp_path / "copter.parm"
    parm.write_text("FRAME_CLASS 1\n")
    cmd = sitl.instance_command("/opt/arducopter", 2, parm, 10.0)
    assert cmd[:5] == ["/opt/arducopter", "--model", "quad", "--speedup", "10"]
    assert ["--defaults", str(parm)] == cmd[5:7]
    assert "-I2" in cmd and cmd[cmd.index("--sysid") + 1] == "3" and "-w" in cmd
    assert cmd[-2:] == ["--serial0", "tcp:0"]
    assert [sitl.serial0_port(i) for i in range(3)] == [5760, 5770, 5780]
    homes = [sitl.home_of(i).split(",") for i in range(3)]
    assert len({h[1] for h in homes}) == 3 and all(h[0] == homes[0][0] for h in homes)
    # copter.parm: --defaults, then $ARDUCOPTER_DEFAULTS, then the binary's source tree
    tree = tmp_path / "ardupilot"
    (tree / "build/sitl/bin").mkdir(parents=True)
    (tree / sitl.DEFAULTS_IN_TREE).parent.mkdir(parents=True)
    (tree / sitl.DEFAULTS_IN_TREE).write_text("")
    binary = str(tree / "build/sitl/bin/arducopter")
    monkeypatch.delenv("ARDUCOPTER_DEFAULTS", raising=False)
    assert sitl.find_defaults(binary) == tree / sitl.DEFAULTS_IN_TREE
    assert sitl.find_defaults(binary, str(parm)) == parm
    assert sitl.find_defaults(binary, str(tmp_path / "nope.parm")) is None
    monkeypatch.setenv("ARDUCOPTER_DEFAULTS", str(parm))
    assert sitl.find_defaults(binary) == parm
    # the binary: $ARDUCOPTER must be an executable file
    monkeypatch.setenv("ARDUCOPTER", str(parm))  # not executable
    assert sitl.find_arducopter() is None
    parm.chmod(0o755)
    assert sitl.find_arducopter() == str(parm)


FAKE_ARDUCOPTER = """\
#!{python}
# Stands in for arducopter: records its command line and cwd, listens on SERIAL0.
import json, os, signal, socket, sys
inst = int(next(a[2:] for a in sys.argv if a.startswith("-I")))
with open("args.json", "w") as f:
    json.dump({{"argv": sys.argv[1:], "cwd": os.getcwd()}}, f)
s = socket.socket()
s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
s.bind(("127.0.0.1", 5760 + 10 * inst))
s.listen()
signal.signal(signal.SIGTERM, lambda *a: sys.exit(0))
while True:
    s.accept()[0].close()
"""


@pytest.mark.asyncio
@pytest.mark.network
async def test_sitl_fleet_starts_and_stops_its_instances(tmp_path: Path) -> None:
    sitl = load_sitl()
    fake = tmp_path / "arducopter"
    fake.write_text(textwrap.dedent(FAKE_ARDUCOPTER.format(python=sys.executable)))
    fake.chmod(0o755)
    parm = tmp_path / "copter.parm"
    parm.write_text("")
    work = tmp_path / "work"
    async with sitl.sitl_fleet(str(fake), parm, 2, 10.0, work) as urls:
        assert urls == ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5770")
        seen = [json.loads((work / f"copter{i}" / "args.json").read_text()) for i in range(2)]
        _, w = await asyncio.open_connection("127.0.0.1", 5770)  # still listening
        w.close()
        await w.wait_closed()
    assert [s["cwd"] for s in seen] == [str(work / "copter0"), str(work / "copter1")]
    assert seen[1]["argv"] == sitl.instance_command(str(fake), 1, parm, 10.0)[1:]
    with pytest.raises(OSError):  # stopped: nothing listens any more
        await asyncio.open_connection("127.0.0.1", 5760)


@pytest.mark.asyncio
async def test_sitl_fleet_reports_an_instance_that_dies(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    sitl = load_sitl()
    fake = tmp_path / "arducopter"
    fake.write_text(f"#!{sys.executable}\nprint('bad parameter file')\nraise SystemExit(3)\n")
    fake.chmod(0o755)
    with pytest.raises(RuntimeError, match="exited with 3"):
        async with sitl.sitl_fleet(str(fake), tmp_path / "x.parm", 1, 10.0, tmp_path / "w"):
            pass  # pragma: no cover - never reached
    assert "bad parameter file" in capsys.readouterr().err  # the instance's log is shown
