"""Benchmark: up to which speedup does ``fleet run`` still agree with ``fleet sim``?

For each speedup, runs the same configuration and seeds in the fast simulator and in the
loop (25 emulated vehicles over real UDP MAVLink, one process, so one core for emulator,
links, FC and agents), and applies the twin-agreement rule of ``tests/test_live.py``:
``|run - sim| <= 3 sqrt(run + sim) + 2`` for delivered and aborted (pooled over seeds) and
median delivery times within 35 %. Also reports late advertisement slots (the FC falling
behind the clock), CPU use and lost vehicles.

    python3 benchmarks/bench_twin.py --speedups 100,200,400,800 --hours 4 --seeds 2
"""

from __future__ import annotations

import argparse
import asyncio
import math
import resource
import statistics
import time

from fleet_controller.core.config import SimConfig
from fleet_controller.runtime.live import LiveConfig, run_live
from fleet_controller.sim import run_trial


def agree(sim: list[dict], live: list[dict]) -> tuple[bool, str]:
    notes = []
    ok = True
    for key in ("delivered", "aborted"):
        a, b = sum(r[key] for r in sim), sum(r[key] for r in live)
        good = abs(a - b) <= 3 * math.sqrt(a + b) + 2
        ok &= good
        notes.append(f"{key} sim {a} run {b}{'' if good else ' (!)'}")
    ms = statistics.median(r["delivery_time_median_min"] or 0 for r in sim)
    ml = statistics.median(r["delivery_time_median_min"] or 0 for r in live)
    good = abs(ms - ml) <= 0.35 * max(ms, ml) + 1.0
    ok &= good
    notes.append(f"median {ms:.1f} vs {ml:.1f} min{'' if good else ' (!)'}")
    lost = sum(r["lost"] for r in live)  # the tests' twin rule: no vehicle lost in the loop
    ok &= lost == 0
    notes.append(f"lost in the loop {lost}{'' if lost == 0 else ' (!)'}")
    return ok, ", ".join(notes)


async def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speedups", default="100,200,400,800")
    ap.add_argument("--hours", type=float, default=4.0)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--vehicles", type=int, default=25)
    ap.add_argument("--tau", type=float, default=4.0)
    args = ap.parse_args()
    cfgs = [
        SimConfig(uavs=args.vehicles, tau_min=args.tau, seed=s, xi=0.55, weeks=args.hours / 168)
        for s in range(args.seeds)
    ]
    sim = [run_trial(c) for c in cfgs]
    for speedup in (float(x) for x in args.speedups.split(",")):
        live = []
        w0, c0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_SELF)
        for c in cfgs:
            live.append(await run_live(LiveConfig(sim=c, hours=args.hours, speedup=speedup)))
        wall = time.perf_counter() - w0
        c1 = resource.getrusage(resource.RUSAGE_SELF)
        cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
        ok, notes = agree(sim, live)
        late = sum(r["late_slots"] for r in live)
        lost = sum(r["lost"] for r in live)
        print(
            f"speedup {speedup:>6g}: {'AGREE' if ok else 'DIFFER'}  {notes}; late slots {late}, "
            f"lost {lost}, wall {wall:.0f} s, CPU {100 * cpu / wall:.0f} % of one core",
            flush=True,
        )


if __name__ == "__main__":
    asyncio.run(main())
