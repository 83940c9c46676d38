"""Benchmark: what the web view of ``fleet run --web`` costs, and a screenshot of it.

Runs the same ``fleet run`` (25 emulated UAVs by default) twice as a sub-process: without
the web view, and with it and a headless Chromium page connected for the whole run. Reports
the CPU time of each run (the controller's process, with its embedded emulator), the page's
size, the frames and bytes the page received, and the wall time of each run.

    python3 benchmarks/bench_web.py --vehicles 25 --hours 2 --speedup 200 \
        --screenshot docs/web.png
    python3 benchmarks/bench_web.py --fcs 2 --vehicles 5 --hours 1 --tau 3 \
        --screenshot docs/web-fcs.png      # several FCs (--vehicles per FC)

Needs Debian's chromium (/usr/bin/chromium) and playwright.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path

FLEET = [sys.executable, "-m", "fleet_controller.cli"]
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def run_plain(argv: list[str]) -> tuple[float, float, dict]:
    cpu0, t0 = _children_cpu(), time.monotonic()
    out = subprocess.run(argv, capture_output=True, text=True, check=True)
    return _children_cpu() - cpu0, time.monotonic() - t0, json.loads(out.stdout)


def run_web(argv: list[str], screenshot: Path | None, at_fraction: float) -> dict:
    from playwright.sync_api import sync_playwright

    cpu0, t0 = _children_cpu(), time.monotonic()
    proc = subprocess.Popen(
        [*argv, "--web"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    url: list[str] = []
    seen = threading.Event()

    def read() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            if "web view at " in line and not url:
                url.append(line.split("web view at ", 1)[1].strip())
                seen.set()

    threading.Thread(target=read, daemon=True).start()
    if not seen.wait(120):
        proc.kill()
        raise SystemExit("no web view URL")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 860})
        page.goto(url[0])
        page.wait_for_function("() => window.fleetView && fleetView.last && fleetView.last.t_s")
        shot_taken = screenshot is None
        first = None
        while proc.poll() is None and not page.evaluate("fleetView.ended"):
            f = page.evaluate(
                "({t: fleetView.last.t_s, h: fleetView.last.horizon_s, n: fleetView.frames, "
                "b: fleetView.bytes})"
            )
            if first is None:
                first = (time.monotonic(), f)
            if not shot_taken and f["h"] and f["t"] >= at_fraction * f["h"]:
                assert screenshot is not None
                page.screenshot(path=str(screenshot))
                shot_taken = True
            page.wait_for_timeout(500)
        stats = page.evaluate("({n: fleetView.frames, b: fleetView.bytes})")
        browser.close()
    out, _ = proc.communicate()
    cpu, wall = _children_cpu() - cpu0, time.monotonic() - t0
    assert first is not None
    span = time.monotonic() - first[0]
    return {
        "cpu_s": cpu,
        "wall_s": wall,
        "metrics": json.loads(out),
        "frames": stats["n"] - first[1]["n"],
        "frame_hz": (stats["n"] - first[1]["n"]) / span,
        "bytes_per_frame": (stats["b"] - first[1]["b"]) / max(stats["n"] - first[1]["n"], 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, default=25)
    ap.add_argument("--hours", type=float, default=2.0)
    ap.add_argument("--speedup", type=float, default=200.0)
    ap.add_argument("--tau", type=float, default=4.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fcs", type=int, default=None, help="several FCs (--vehicles per FC)")
    ap.add_argument("--screenshot", type=Path)
    ap.add_argument("--at", type=float, default=0.6, help="screenshot at this part of the run")
    a = ap.parse_args()
    argv = [
        *FLEET, "run", "--vehicles", str(a.vehicles), "--hours", str(a.hours),
        "--speedup", str(a.speedup), "--tau", str(a.tau), "--seed", str(a.seed), "--json",
    ]  # fmt: skip
    if a.fcs is not None:
        argv += ["--fcs", str(a.fcs)]
    from fleet_controller.ui import web

    page = sum(p.stat().st_size for p in web.static_files())
    print(f"page: {page} bytes ({', '.join(p.name for p in web.static_files())})")
    cpu, wall, m = run_plain(argv)
    print(f"without --web: cpu {cpu:.1f} s, wall {wall:.1f} s, delivered {m['delivered']}")
    r = run_web(argv, a.screenshot, a.at)
    kib_s = r["bytes_per_frame"] * r["frame_hz"] / 1024
    print(
        f"with --web and a page: cpu {r['cpu_s']:.1f} s, wall {r['wall_s']:.1f} s, "
        f"delivered {r['metrics']['delivered']}; {r['frames']} frames at {r['frame_hz']:.2f} Hz, "
        f"{r['bytes_per_frame']:.0f} bytes a frame ({kib_s:.1f} KiB/s)"
    )
    extra = r["cpu_s"] - cpu
    print(f"web view: +{extra:.1f} s CPU ({extra / r['wall_s'] * 100:.1f} % of a core)")


if __name__ == "__main__":
    main()
