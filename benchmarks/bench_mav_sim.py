"""How many emulated vehicles one core serves at real time with the default rates.

Run on demand (not a test)::

    python benchmarks/bench_mav_sim.py [--vehicles 500 1000 2000] [--seconds 5] [--flying]

For each fleet size it starts an :class:`mav_sim.EmulatedFleet` at speedup 1 in the SITL
layout (one UDP socket per vehicle, each sending to its own port, where a separate sink
process reads and discards), lets it settle, then measures the emulator process's CPU time
(``time.process_time``: user + system, all threads) per wall second. With ``--flying``
every vehicle is armed and flying a long leg, so the physics runs too. Vehicles per core
at real time = N / (CPU seconds per wall second).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import subprocess
import sys
import time

import mav_sim

_SINK = r"""
import selectors, socket, sys
base, n = int(sys.argv[1]), int(sys.argv[2])
sel = selectors.DefaultSelector()
for i in range(n):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 16)
    s.bind(("127.0.0.1", base + i)); s.setblocking(False)
    sel.register(s, selectors.EVENT_READ)
print("ready", flush=True)
while True:
    for key, _ in sel.select():
        try:
            while True:
                key.fileobj.recv(2048)
        except BlockingIOError:
            pass
"""


async def measure(n: int, seconds: float, base_port: int, flying: bool) -> dict[str, float]:
    """CPU seconds per wall second of a fleet of ``n`` vehicles."""
    sink = subprocess.Popen(
        [sys.executable, "-c", _SINK, str(base_port), str(n)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert sink.stdout is not None and sink.stdout.readline().strip() == "ready"
        cfg = mav_sim.EmulatorConfig(n_vehicles=n, base_port=base_port, speedup=1.0)
        async with mav_sim.EmulatedFleet(cfg) as fleet:
            if flying:
                for k, v in enumerate(fleet.vehicles):
                    v.handle_command(400, (1.0,) + (0.0,) * 6, None, None)
                    v.handle_command(22, (math.nan,) * 6 + (cfg.home_alt_m + 30.0,), None, None)
                    v.target = (5000.0 * math.cos(k), 5000.0 * math.sin(k), 30.0)
            await asyncio.sleep(1.5)  # settle: first phases, sockets warm
            sent0, cpu0, wall0 = fleet.messages_sent, time.process_time(), time.perf_counter()
            await asyncio.sleep(seconds)
            cpu = time.process_time() - cpu0
            wall = time.perf_counter() - wall0
            sent = fleet.messages_sent - sent0
            airborne = sum(v.airborne for v in fleet.vehicles)
    finally:
        sink.kill()
        sink.wait()
    load = cpu / wall
    return {
        "vehicles": n,
        "flying": airborne,
        "cpu_s_per_wall_s": round(load, 4),
        "msgs_per_s": round(sent / wall, 1),
        "us_per_vehicle_s": round(1e6 * load / n, 1),
        "vehicles_per_core": round(n / load),
    }


def main() -> None:
    """Run the benchmark and print one JSON line per fleet size."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, nargs="+", default=[250, 1000, 2000])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--base-port", type=int, default=30000)
    ap.add_argument("--flying", action="store_true", help="all vehicles airborne")
    args = ap.parse_args()
    for n in args.vehicles:
        result = asyncio.run(measure(n, args.seconds, args.base_port, args.flying))
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
