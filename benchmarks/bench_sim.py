"""Benchmark: one 8-week, 25-UAV trial of the fast simulator at tau = 15 and 20 min.

Each trial runs in a fresh process so that its peak memory (max RSS, imports included) is
its own. Reports wall time and CPU time of the trial itself, and the process's peak RSS.

    python3 benchmarks/bench_sim.py                 # least confident, seeds 0-2
    python3 benchmarks/bench_sim.py --table         # also the paper-comparison table (5 seeds)
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys

CHILD = r"""
import json, resource, sys, time
from fleet_controller.core.config import SimConfig
from fleet_controller.sim import Simulation
cfg = SimConfig.from_mapping(json.loads(sys.argv[1]))
w, c = time.perf_counter(), time.process_time()
m = Simulation(cfg).run().metrics
w, c = time.perf_counter() - w, time.process_time() - c
rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"wall_s": w, "cpu_s": c, "rss_mb": rss, "delivered": m["delivered"],
                  "median_min": m["delivery_time_median_min"], "lost": m["lost"],
                  "acc8": m["decision_accuracy_by_week"][-1]}))
"""


def trial(**cfg: object) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps(cfg)], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--table", action="store_true")
    args = ap.parse_args()
    print(f"{'tau':>4} {'strategy':<16} {'seed':>4} {'wall s':>7} {'cpu s':>6} {'RSS MB':>7}")
    for tau in (15.0, 20.0):
        rows = []
        for seed in range(args.seeds):
            r = trial(tau_min=tau, seed=seed, strategy="least-confident")
            rows.append(r)
            print(
                f"{tau:>4g} {'least-confident':<16} {seed:>4} {r['wall_s']:>7.2f} "
                f"{r['cpu_s']:>6.2f} {r['rss_mb']:>7.0f}"
            )
        print(
            f"     median wall {statistics.median(r['wall_s'] for r in rows):.2f} s, "
            f"max RSS {max(r['rss_mb'] for r in rows):.0f} MB"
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
                med = statistics.median
                delivered = med(r["delivered"] for r in rs)
                print(
                    f"{preset:<8} tau={tau:g} {strat:<16} delivered={delivered:.0f} "
                    f"median_delivery={med(r['median_min'] for r in rs):.1f} min "
                    f"acc8={med(r['acc8'] for r in rs):.3f} lost={sum(r['lost'] for r in rs)}"
                )


if __name__ == "__main__":
    main()
