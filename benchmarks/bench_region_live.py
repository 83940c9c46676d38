"""Benchmark: a region of emulated fleets in the loop (issue 11's 500-vehicle target).

Runs ``fleet run --fcs N --vehicles U --processes P`` (N FCs of U emulated vehicles each,
real UDP MAVLink, FC j in process j mod P) and the same seeds in ``fleet sim``, and applies
the twin-agreement rule of ``tests/test_live.py`` (see ``bench_twin.agree``) to the pooled
records. Prints wall time, the CPU of the whole process tree and each child's peak RSS.

    python3 benchmarks/bench_region_live.py --fcs 2 --vehicles 250 --processes 2 \\
        --speedup 100 --hours 1 --seeds 1 [--routing auction] [--max-clock-jump 0.5]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_twin import agree

from fleet_controller.core.config import SimConfig
from fleet_controller.sim import run_trial


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fcs", type=int, default=2)
    ap.add_argument("--vehicles", type=int, default=250, help="per FC")
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--speedup", type=float, default=100.0)
    ap.add_argument("--hours", type=float, default=1.0)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--tau", type=float, help="per FC (default: 15 min x 25 / vehicles)")
    ap.add_argument("--routing", default="nearest", help="which FC takes an order")
    ap.add_argument("--max-clock-jump", type=float, default=2.0, help="fleet run's, sim s")
    args = ap.parse_args()
    tau = args.tau if args.tau is not None else 15.0 * 25 / args.vehicles
    sims, runs = [], []
    for seed in range(1, args.seeds + 1):
        cfg = SimConfig.from_mapping(
            {
                "fcs": args.fcs,
                "uavs": args.vehicles,
                "tau_min": tau,
                "seed": seed,
                "xi": 0.55,
                "weeks": args.hours / 168,
                "routing": args.routing,
            }
        )
        sims.append(run_trial(cfg))
        argv = [
            sys.executable,
            "-m",
            "fleet_controller.cli",
            "run",
            *("--fcs", str(args.fcs), "--vehicles", str(args.vehicles)),
            *("--processes", str(args.processes), "--tau", str(tau)),
            *("--hours", str(args.hours), "--speedup", str(args.speedup)),
            *("--seed", str(seed), "--routing", args.routing, "--json"),
            *("--max-clock-jump", str(args.max_clock_jump)),
        ]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        w0 = time.perf_counter()
        out = subprocess.run(argv, capture_output=True, text=True, check=True)
        wall = time.perf_counter() - w0
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        m = json.loads(out.stdout.strip().splitlines()[-1])
        runs.append(m)
        nominal = args.hours * 3600 / args.speedup
        sim = sims[-1]
        print(
            f"seed {seed}: {args.fcs} x {args.vehicles} vehicles at {args.speedup:g}x, routing "
            f"{args.routing}: wall "
            f"{wall:.1f} s for {args.hours:g} h (nominal {nominal:.0f} s), CPU {cpu:.1f} s "
            f"({100 * cpu / wall:.0f} %), peak RSS of a process {after.ru_maxrss / 1024:.0f} MB",
            flush=True,
        )
        print(
            f"  run {m['delivered']}/{m['orders']} delivered, {m['aborted']} aborted, "
            f"{m['lost']} lost, {m['late_slots']} late slots; sim {sim['delivered']}/"
            f"{sim['orders']}, {sim['aborted']} aborted, {sim['lost']} lost",
            flush=True,
        )
    ok, notes = agree(sims, runs)
    print(("AGREE: " if ok else "DISAGREE: ") + notes)


if __name__ == "__main__":
    main()
