"""Reproduce the results of "Ready, Bid, Go!" (Sec. 5) in one go: sweeps, then the figures.

1. ``main``: 6 inter-arrival times x (3 winner rules + 6 SoC thresholds + reservation) x 20
   runs of 8 weeks with 25 UAVs (Fig. 3, 4, 5a-c), keeping the learned policies.
2. ``forecast`` (Sec. 5.4): the fleets trained in step 1 with least confident run 8 more
   weeks with and without reservations (Fig. 5d); other orders (seed base 10000).
3. ``fleet report``: PNG + SVG figures and ``summary.md`` in ``OUT/report``.

Usage::

    python examples/reproduce_paper.py --out runs/paper            # the full grid
    python examples/reproduce_paper.py --out /tmp/quick --quick    # a small smoke version
    python examples/reproduce_paper.py --out runs/paper --scheduler tcp://head:8786

Interrupt it at any time: rerunning the same command continues where it stopped.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

from fleet_controller.core.config import SimConfig
from fleet_controller.experiments.report import build_report
from fleet_controller.experiments.sweep import PAPER_STRATEGIES, PAPER_TAUS, SweepSpec, run_sweep

TAUS = PAPER_TAUS
STRATEGIES = PAPER_STRATEGIES
FORECAST_SEED = 10_000


def specs(quick: bool, runs: int | None) -> tuple[SweepSpec, SweepSpec]:
    """The two sweeps: the paper's grid and the Sec. 5.4 continuation."""
    if quick:  # every figure, from minutes of simulated time instead of weeks
        base = SimConfig(weeks=0.2, uavs=8)
        taus: Sequence[float] = (15.0, 30.0)
        runs = runs or 2
    else:
        base = SimConfig()  # Table 1: 25 UAVs, 8 weeks
        taus = TAUS
        runs = runs or 20
    main = SweepSpec(
        base=base,
        grid={"tau_min": tuple(taus), "strategy": STRATEGIES},
        runs=runs,
        phase="main",
        save_policies=True,
    )
    forecast = SweepSpec(
        base=base.replace(seed=FORECAST_SEED),
        grid={"tau_min": tuple(taus), "strategy": ("least-confident", "reservation")},
        runs=runs,
        phase="forecast",
        policies_from=(("phase", "main"), ("strategy", "least-confident")),
        match=("tau_min", "uavs"),
    )
    return main, forecast


def main(argv: Sequence[str] | None = None) -> int:
    """Run the reproduction; returns the exit status."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="runs/paper", help="sweep directory (default runs/paper)")
    p.add_argument("--quick", action="store_true", help="tiny grid, short horizon (~20 s)")
    p.add_argument("--runs", type=int, help="runs per condition (default 20; quick 2)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, help="local processes (default: all CPUs)")
    g.add_argument("--scheduler", help="Dask scheduler address instead of local processes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)

    started = time.monotonic()
    failed = 0
    for spec in specs(args.quick, args.runs):
        result = run_sweep(
            spec,
            args.out,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=not args.no_progress,
        )
        print(f"{spec.phase}: {result.line()}")
        failed += len(result.failed)
        if result.failed:
            for key, err in result.failed:
                print(f"  trial {key}: {err}")
            break  # the forecast phase needs every training trial
    if failed:
        return 1
    report = build_report(args.out)
    print(f"report: {len(report.figures)} figure files, {report.summary}")
    for s in report.skipped:
        print(f"  skipped {s}")
    print(f"done in {time.monotonic() - started:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
