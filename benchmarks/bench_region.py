"""Study: how many fulfilment centres does a fleet of 1,000 UAVs need, and what does routing buy?

The fleet is split over 1, 2, 4, 10 and 20 FCs (1x1000, 2x500, 4x250, 10x100, 20x50 UAVs),
the FCs on a square grid one longest order (``distance_max_m``, 6 km) apart, at a fixed
total load: the paper's 25 UAVs at tau = 15 min per 25 UAVs, i.e. per-FC tau = 15 * 25 /
(UAVs per FC) min, so the whole area always gets 1000 / 375 orders a minute (26,880 a week).
Every routing in ``fleet_controller.core.config.ROUTINGS`` runs (with one FC routing means
nothing, so 1x1000 runs once per seed). Reports, per split and routing, the delivered
share, the median delivery time, aborted attempts, and the CPU seconds of one trial.

A control per split (``--no-isolated`` leaves it out): one of its FCs on its own, with its
UAVs and its orders but no neighbours (``fcs = 1``, the same UAVs and tau per FC). The
region beats it when neighbours take the orders nearer to them (shorter flights) or, with
``auction``, the orders they can serve sooner.

The trials go through ``fleet sweep``'s planner and executor (``plan`` + ``run_trials``):
one Parquet record each under ``--out``, resumable, on a local process pool, largest
fleets per FC first so that the slow 1x1000 trials do not finish last. ``fleet report OUT``
draws figR1/figR2 from them. Run on demand (not part of the tests)::

    python benchmarks/bench_region.py                      # 1 week, 3 seeds, 2 workers
    python benchmarks/bench_region.py --seeds 1 --weeks 0.25 --splits 1x1000,20x50
    python benchmarks/bench_region.py --out runs/region && fleet report runs/region
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from fleet_controller.core.config import ROUTINGS, SimConfig
from fleet_controller.experiments.figures import aborted_pct, delivered_share_pct, mean_ci95
from fleet_controller.experiments.sweep import SweepSpec, load_records, plan, run_trials

SPLITS = ((1, 1000), (2, 500), (4, 250), (10, 100), (20, 50))
#: The paper's load: 25 UAVs at tau = 15 min (Sec. 5's heaviest).
PAPER_UAVS, PAPER_TAU_MIN = 25, 15.0


def per_fc_tau(uavs_per_fc: int) -> float:
    """The per-FC inter-arrival time that gives each UAV the paper's load at tau = 15."""
    return PAPER_TAU_MIN * PAPER_UAVS / uavs_per_fc


def _splits(text: str) -> list[tuple[int, int]]:
    out = []
    for part in text.split(","):
        n, sep, u = part.strip().partition("x")
        try:
            out.append((int(n), int(u)))
        except ValueError:
            raise SystemExit(f"--splits wants NxUAVS,..., got {part!r}") from None
        if not sep or out[-1][0] < 1 or out[-1][1] < 1:
            raise SystemExit(f"--splits wants NxUAVS,... (both >= 1), got {part!r}")
    return out


def _ci(values: list[float], nd: int = 1) -> str:
    v = [x for x in values if x is not None and math.isfinite(x)]
    if not v:
        return "-"
    mean, half = mean_ci95(np.array(v, dtype=float)[:, None])
    return f"{mean[0]:.{nd}f} ± {half[0]:.{nd}f}" if len(v) > 1 else f"{mean[0]:.{nd}f}"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=3, help="runs per condition (default 3)")
    p.add_argument("--weeks", type=float, default=1.0, help="operation period (default 1)")
    p.add_argument("--workers", type=int, default=2, help="local processes (default 2)")
    p.add_argument(
        "--splits",
        default=",".join(f"{n}x{u}" for n, u in SPLITS),
        help="FCs x UAVs per FC, comma-separated (default 1x1000,...,20x50)",
    )
    p.add_argument("--routing", default=",".join(ROUTINGS), help="routings (default: all)")
    p.add_argument("--strategy", default="least-confident")
    p.add_argument("--no-isolated", action="store_true", help="leave out the one-FC-alone controls")
    p.add_argument("--out", help="sweep directory (default: a temporary one, removed after)")
    args = p.parse_args()
    splits = sorted(_splits(args.splits), key=lambda s: -s[1])  # slowest trials first
    routings = tuple(r.strip() for r in args.routing.split(",") if r.strip())
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        trials = []
        for n, u in splits:
            grid: dict[str, tuple[object, ...]] = {"fcs": (n,), "uavs": (u,)}
            grid["tau_min"] = (per_fc_tau(u),)
            grid["routing"] = routings
            base = SimConfig(weeks=args.weeks, strategy=args.strategy)
            trials += plan(SweepSpec(base=base, grid=grid, runs=args.seeds), out)
            if n > 1 and not args.no_isolated and (1, u) not in splits:
                grid = {"uavs": (u,), "tau_min": (per_fc_tau(u),)}
                trials += plan(SweepSpec(base=base, grid=grid, runs=args.seeds), out)
        trials.sort(key=lambda t: (-t.config.uavs, t.run))
        t0 = time.perf_counter()
        result = run_trials(trials, out, workers=args.workers, progress=sys.stderr.isatty())
        wall = time.perf_counter() - t0
        rows = load_records(out, phases=["main"]).to_pylist()
    if result.failed:
        print(f"{len(result.failed)} trials failed: {result.failed[0]}")
        return 1
    wanted = {(n, u) for n, u in splits} | {(1, u) for _, u in splits}
    groups: dict[tuple[int, int, str], list[dict]] = defaultdict(list)
    for r in rows:
        if (r["n_fcs"], r["uavs"]) in wanted and r["weeks"] == args.weeks:
            groups[(r["n_fcs"], r["uavs"], r["routing"] or "-")].append(r)
    print(
        f"{len(trials)} trials ({result.ran} run here, {result.skipped} found on disk), "
        f"{args.weeks:g} week(s), {args.seeds} seed(s), {args.workers} workers, "
        f"strategy {args.strategy}; wall {wall:.0f} s"
    )
    print(f"routings: {', '.join(routings)} (ROUTINGS = {', '.join(ROUTINGS)})")
    print()
    print(
        "| FCs x UAVs | τ per FC (min) | routing | runs | orders | delivered % "
        "| median delivery time (min) | aborted % | pending | CPU s / trial |"
    )
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|")

    def order(item: tuple[tuple[int, int, str], list[dict]]) -> tuple[int, bool, str]:
        n, u, routing = item[0]
        return (-u, n == 1 and (1, u) not in splits, routing)  # each split, then its control

    for (n, u, routing), rs in sorted(groups.items(), key=order):
        name = f"{n} x {u}" if n > 1 or (1, u) in splits else f"1 x {u} (one FC alone)"
        print(
            f"| {name} | {per_fc_tau(u):g} | {routing} | {len(rs)} "
            f"| {statistics.mean(r['orders'] for r in rs):,.0f} "
            f"| {_ci([delivered_share_pct(r) for r in rs])} "
            f"| {_ci([r['delivery_time_median_min'] for r in rs])} "
            f"| {_ci([aborted_pct(r) for r in rs])} "
            f"| {statistics.mean(r['pending'] for r in rs):,.0f} "
            f"| {statistics.mean(r['cpu_s'] for r in rs):.1f} |"
        )
    print()
    print("delivered %, median delivery time, aborted %: mean ± 95% t-interval over seeds;")
    print("aborted % of delivered + aborted + lost attempts; CPU: the worker's thread time.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
