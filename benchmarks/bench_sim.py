"""Benchmark: one 8-week, 25-UAV trial of the fast simulator at tau = 15 and 20 min.

Each (tau, seed) runs in a fresh process, which first plays a short warm-up trial (imports,
first calls) and then the 8-week trial ``--repeats`` times. Reports the CPU time of the
trial itself (``time.process_time``: user + system of this process, so another job on the
machine inflates it less than wall time), min and median over the repeats, and the
process's peak RSS. Issue 11's target is 0.5 s of CPU per trial.

    python3 benchmarks/bench_sim.py                 # least confident, seeds 0-2, 3 repeats
    python3 benchmarks/bench_sim.py --strategy threshold-80 --seeds 1 --repeats 5
    python3 benchmarks/bench_sim.py --table         # also the paper-comparison table (5 seeds)
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

TARGET_CPU_S = 0.5

CHILD = r"""
import json, resource, sys, time
from fleet_controller.core.config import SimConfig
from fleet_controller.sim import Simulation
cfg = SimConfig.from_mapping(json.loads(sys.argv[1]))
repeats = int(sys.argv[2])
Simulation(cfg.replace(weeks=0.05)).run()  # warm-up
cpu, wall = [], []
for _ in range(repeats):
    w, c = time.perf_counter(), time.process_time()
    m = Simulation(cfg).run().metrics
    cpu.append(time.process_time() - c)
    wall.append(time.perf_counter() - w)
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"wall_s": wall, "cpu_s": cpu, "rss_mb": rss, "delivered": m["delivered"],
                  "median_min": m["delivery_time_median_min"], "lost": m["lost"],
                  "acc8": m["decision_accuracy_by_week"][-1]}))
"""


def trial(repeats: int = 1, **cfg: object) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(cfg), str(repeats)],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default 3)")
    ap.add_argument("--repeats", type=int, default=3, help="trials per seed (default 3)")
    ap.add_argument("--strategy", default="least-confident")
    ap.add_argument("--taus", default="15,20")
    ap.add_argument("--table", action="store_true")
    args = ap.parse_args()
    med = statistics.median
    print(
        f"{'tau':>4} {'strategy':<16} {'seed':>4} {'cpu min':>8} {'cpu med':>8} "
        f"{'wall med':>8} {'RSS MB':>7}"
    )
    for tau in (float(t) for t in args.taus.split(",")):
        best = []
        for seed in range(args.seeds):
            r = trial(args.repeats, tau_min=tau, seed=seed, strategy=args.strategy)
            best.append(min(r["cpu_s"]))
            print(
                f"{tau:>4g} {args.strategy:<16} {seed:>4} {min(r['cpu_s']):>8.3f} "
                f"{med(r['cpu_s']):>8.3f} {med(r['wall_s']):>8.3f} {r['rss_mb']:>7.0f}"
            )
        print(
            f"     tau {tau:g}: per-trial CPU {min(best):.3f} s (best seed) to "
            f"{max(best):.3f} s (worst seed), min over {args.repeats} repeats; "
            f"target {TARGET_CPU_S} s"
        )
    if args.table:
        print("\npaper comparison, 5 seeds, 8 weeks:")
        for preset in ("paper", "authors"):
            for tau, strat in (
                (20.0, "least-confident"),
                (20.0, "most-confident"),
                (20.0, "threshold-80"),
                (15.0, "least-confident"),
                (15.0, "most-confident"),
            ):
                rs = [trial(tau_min=tau, seed=s, strategy=strat, preset=preset) for s in range(5)]
                delivered = med(r["delivered"] for r in rs)
                print(
                    f"{preset:<8} tau={tau:g} {strat:<16} delivered={delivered:.0f} "
                    f"median_delivery={med(r['median_min'] for r in rs):.1f} min "
                    f"acc8={med(r['acc8'] for r in rs):.3f} lost={sum(r['lost'] for r in rs)}"
                )


if __name__ == "__main__":
    main()
