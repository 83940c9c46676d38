"""Benchmark: how the fast simulator's cost grows with the fleet (issue 11, item 3).

One FC, N UAVs and the paper's load per UAV (tau = 15 min x 25 / N), one week: the CPU of
the trial (``time.process_time``, min over ``--repeats`` in a fresh process after a
warm-up), per order and per auction, and the peak RSS. A cost per auction that stays flat
as N grows is the target; ``--routing auction --fcs K`` runs a region of K FCs instead
(each with N UAVs, K times the orders), e.g. the issue's 10 FCs x 100 UAVs.

    python3 benchmarks/bench_scale.py                          # N = 25, 100, 250, 400, 1000
    python3 benchmarks/bench_scale.py --uavs 100 --fcs 10 --routing auction
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
from fleet_controller.core.config import SimConfig
from fleet_controller.sim.region import run_region
cfg = SimConfig.from_mapping(json.loads(sys.argv[1]))
run_region(cfg.replace(weeks=0.02))  # warm-up
best = None
for _ in range(int(sys.argv[2])):
    t = time.process_time()
    r = run_region(cfg)
    cpu = time.process_time() - t
    best = cpu if best is None else min(best, cpu)
m = r.metrics
print(json.dumps({"cpu_s": best, "orders": m["orders"], "delivered": m["delivered"],
                  "auctions": r.auctions,
                  "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--uavs", default="25,100,250,400,1000", help="fleet sizes per FC")
    ap.add_argument("--fcs", type=int, default=1, help="FCs on a square grid (default 1)")
    ap.add_argument("--routing", default="nearest", choices=("nearest", "auction"))
    ap.add_argument("--weeks", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    print(
        "| UAVs/FC | FCs | tau (min) | orders | delivered | auctions | CPU s | us/order "
        "| us/auction | peak RSS |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for n in (int(x) for x in args.uavs.split(",")):
        tau = 15.0 * 25 / n
        cfg = {"uavs": n, "tau_min": tau, "weeks": args.weeks, "seed": args.seed}
        if args.fcs > 1:
            side = int(args.fcs**0.5 + 0.999)
            spacing = 6000.0
            cfg["fcs"] = [[(k % side) * spacing, (k // side) * spacing] for k in range(args.fcs)]
            cfg["routing"] = args.routing
        out = subprocess.run(
            [sys.executable, "-c", CHILD, json.dumps(cfg), str(args.repeats)],
            capture_output=True,
            text=True,
            check=True,
        )
        r = json.loads(out.stdout.strip().splitlines()[-1])
        print(
            f"| {n} | {args.fcs} | {tau:.2f} | {r['orders']:,} | {r['delivered']:,} | "
            f"{r['auctions']:,} | {r['cpu_s']:.2f} | {1e6 * r['cpu_s'] / r['orders']:.0f} | "
            f"{1e6 * r['cpu_s'] / max(r['auctions'], 1):.0f} | {r['rss_mb']:.0f} MB |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
