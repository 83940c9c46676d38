"""Benchmark ``fleet sweep`` on a representative subset and extrapolate to the paper's grid.

The paper's grid is 6 taus x 10 strategies x 20 runs = 1200 trials of 8 weeks, 25 UAVs.
By default this runs every one of the 60 conditions once (the full 8 weeks, 25 UAVs) on the
local process pool and reports:

- the sweep's wall time and trials/s on this machine;
- each trial's CPU time (``time.thread_time`` inside the worker, so a busy second core or
  another user's load does not inflate it), per strategy;
- the full grid extrapolated: CPU = 20 x the sum over conditions of the CPU of one run,
  and wall ~= CPU / workers (perfect packing) and ~= measured wall x 1200 / trials.

Run on demand (not part of the tests)::

    python benchmarks/bench_sweep.py                 # 60 trials, 2 workers, several minutes
    python benchmarks/bench_sweep.py --runs 2 --workers 2 --strategies least-confident,random
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from fleet_controller.core.config import SimConfig
from fleet_controller.experiments.sweep import (
    PAPER_STRATEGIES,
    PAPER_TAUS,
    SweepSpec,
    load_records,
    run_sweep,
)

TAUS = PAPER_TAUS
STRATEGIES = PAPER_STRATEGIES
FULL_RUNS = 20
BUDGET_S = 5 * 60  # issue 11: the paper grid in 5 minutes on 2 cores


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=1, help="runs per condition (default 1)")
    p.add_argument("--workers", type=int, default=2, help="local processes (default 2)")
    p.add_argument("--taus", default=",".join(f"{t:g}" for t in TAUS))
    p.add_argument("--strategies", default=",".join(STRATEGIES))
    p.add_argument("--weeks", type=float, default=8.0)
    p.add_argument("--uavs", type=int, default=25)
    p.add_argument("--out", help="sweep directory (default: a temporary one, removed after)")
    args = p.parse_args()
    taus = tuple(float(t) for t in args.taus.split(","))
    strategies = tuple(args.strategies.split(","))
    spec = SweepSpec(
        base=SimConfig(weeks=args.weeks, uavs=args.uavs),
        grid={"tau_min": taus, "strategy": strategies},
        runs=args.runs,
        phase="bench",
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        cpu0 = time.process_time()
        t0 = time.perf_counter()
        result = run_sweep(spec, out, workers=args.workers, progress=sys.stderr.isatty())
        wall = time.perf_counter() - t0
        parent_cpu = time.process_time() - cpu0
        rows = load_records(out, phases=["bench"]).to_pylist()
    if result.failed:
        print(f"{len(result.failed)} trials failed: {result.failed[0]}")
        return 1
    n = result.ran
    cpu = [r["cpu_s"] for r in rows]
    by_strategy: dict[str, list[float]] = defaultdict(list)
    by_condition: dict[tuple[str, float], list[float]] = defaultdict(list)
    for r in rows:
        by_strategy[r["strategy"]].append(r["cpu_s"])
        by_condition[(r["strategy"], r["tau_min"])].append(r["cpu_s"])
    print(
        f"subset: {len(taus)} taus x {len(strategies)} strategies x {args.runs} runs = "
        f"{n} trials of {args.weeks:g} weeks, {args.uavs} UAVs, {args.workers} workers"
    )
    print(f"sweep wall {wall:.1f} s -> {n / wall:.3f} trials/s; parent CPU {parent_cpu:.1f} s")
    print(
        f"trial CPU (thread_time): total {sum(cpu):.1f} s, mean {statistics.mean(cpu):.2f} s,"
        f" max {max(cpu):.2f} s"
    )
    print("mean CPU per trial by strategy (s):")
    for s in strategies:
        v = by_strategy.get(s, [])
        if v:
            print(f"  {s:<16} {statistics.mean(v):8.2f}   (max {max(v):.2f})")
    full_trials = len(TAUS) * len(STRATEGIES) * FULL_RUNS
    covered = len(by_condition) == len(TAUS) * len(STRATEGIES) and args.weeks == 8.0
    if covered and args.uavs == 25:
        full_cpu = FULL_RUNS * sum(statistics.mean(v) for v in by_condition.values())
        ideal = full_cpu / args.workers
        scaled = wall * full_trials / n
        print(
            f"full grid ({full_trials} trials): CPU {full_cpu:.0f} s; wall on {args.workers} "
            f"workers ~ {ideal / 60:.1f} min (CPU / workers) ~ {scaled / 60:.1f} min "
            f"(measured wall x {full_trials}/{n}); budget {BUDGET_S / 60:.0f} min: "
            f"{'fits' if max(ideal, scaled) <= BUDGET_S else 'DOES NOT FIT'}"
        )
        slow = sorted(by_strategy, key=lambda s: -statistics.mean(by_strategy[s]))[0]
        rest = FULL_RUNS * sum(
            statistics.mean(v) for (s, _), v in by_condition.items() if s != slow
        )
        print(f"  without {slow}: CPU {rest:.0f} s, ~ {rest / args.workers / 60:.1f} min")
    else:
        print(
            "(extrapolation needs every condition at 8 weeks, 25 UAVs: run without --taus/"
            "--strategies/--weeks/--uavs)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
