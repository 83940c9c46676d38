"""``examples/reproduce_paper.py --quick`` runs end to end: both phases, then the report."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "reproduce_paper.py"


def test_reproduce_paper_quick(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    cmd = [sys.executable, str(SCRIPT), "--quick", "--out", str(out), "--workers", "2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert "main: sweep: 40 trials: 0 already done, 40 run, 0 failed" in proc.stdout
    assert "forecast: sweep: 8 trials: 0 already done, 8 run, 0 failed" in proc.stdout
    rep = out / "report"
    assert (rep / "summary.md").exists()
    assert len(list(rep.glob("fig*.png"))) == len(list(rep.glob("fig*.svg"))) == 10
    assert "skipped" not in proc.stdout
    # rerunning continues (here: nothing left to run)
    again = subprocess.run([*cmd, "--no-progress"], capture_output=True, text=True, timeout=180)
    assert again.returncode == 0, again.stderr
    assert "40 already done, 0 run" in again.stdout and "8 already done, 0 run" in again.stdout
