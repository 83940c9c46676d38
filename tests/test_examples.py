"""``examples/quickstart.py`` and ``examples/sitl_ardupilot.py`` run (the SITL one skips
without an ``arducopter`` binary; with ``$ARDUCOPTER`` it flies two real copters). The
launcher it uses is tested in tests/test_sitl_launcher.py."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from sitl_tools import binary_or_skip, free_instances

from fleet_controller.sitl import port_free

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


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


@pytest.mark.sitl
@pytest.mark.network
@pytest.mark.slow
def test_sitl_ardupilot_example() -> None:
    """With $ARDUCOPTER: two copters through the launcher, 3 sim min, nothing lost, and
    every instance stopped again (their ports are free after the run)."""
    binary_or_skip("ardupilot")
    first = free_instances("ardupilot", 2)
    cmd = [sys.executable, str(EXAMPLES / "sitl_ardupilot.py")]
    cmd += ["--vehicles", "2", "--hours", "0.05", "--speedup", "10", "--first-instance", str(first)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "sitl_ardupilot: 2 copters" in proc.stdout and "lost 0" in proc.stdout
    assert re.search(r"copter 1 \(sysid \d+, SoH 0\.\d\d\)", proc.stdout), proc.stdout
    assert all(port_free("tcp", 5760 + 10 * (first + k)) for k in range(2))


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
