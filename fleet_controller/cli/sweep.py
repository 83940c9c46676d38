"""``fleet sweep``: grids of trials on a process pool or a Dask cluster."""

from __future__ import annotations

import argparse
import shlex
import sys
from typing import Any

from fleet_controller.cli.formatting import DefaultsFormatter
from fleet_controller.cli.sim import add_config_arguments, config_from_args
from fleet_controller.core.config import PRESETS, ROUTINGS
from fleet_controller.core.errors import ConfigError
from fleet_controller.experiments.sweep import SweepSpec, parse_filter, parse_grid_values, run_sweep

# -- command line ------------------------------------------------------------------------

#: Convenience grid flags: ``--tau 15,20`` is ``--grid tau_min=15,20``.
_GRID_FLAGS = {
    "tau": ("tau_min", "MIN,...", "mean inter-arrival times (min)"),
    "strategy": ("strategy", "S,...", "strategies, e.g. least-confident,threshold-80"),
    "uavs": ("uavs", "N,...", "fleet sizes"),
    "weeks": ("weeks", "W,...", "operation periods (weeks)"),
    "xi": ("xi", "X,...", "abort fractions"),
    "preset": ("preset", "P,...", f"presets ({', '.join(sorted(PRESETS))})"),
    "fcs": (
        "fcs",
        "N,...",
        "numbers of FCs: N on a square grid --fc-spacing apart, each with --uavs UAVs and its "
        "own orders every --tau (1: the paper's one FC)",
    ),
    "routing": ("routing", "R,...", f"which FC takes an order ({', '.join(ROUTINGS)})"),
}


def spec_from_args(args: argparse.Namespace) -> SweepSpec:
    """Build the sweep from parsed ``fleet sweep`` arguments."""
    grid: dict[str, tuple[Any, ...]] = {}

    def add(name: str, text: str) -> None:
        if name in grid:
            raise ConfigError(f"grid field {name!r} given twice")
        grid[name] = parse_grid_values(name, text)

    plain = argparse.Namespace(**vars(args))
    for flag, (name, _, _) in _GRID_FLAGS.items():
        text = getattr(args, flag)
        setattr(plain, flag, None)
        if text is not None:
            add(name, text)
    for item in args.grid or []:
        name, sep, text = item.partition("=")
        if not sep:
            raise ConfigError(f"--grid wants FIELD=V1,V2,..., got {item!r}")
        add(name.strip(), text)
    spacing = None
    if "fcs" in grid:  # the spacing of the grid's FCs; without --fcs it is the base's
        spacing, plain.fc_spacing = args.fc_spacing, None
    base = config_from_args(plain)
    pf = parse_filter(args.policies_from) if args.policies_from else None
    match = tuple(m.strip() for m in args.match.split(",") if m.strip())
    return SweepSpec(
        base=base,
        grid=tuple(grid.items()),
        runs=args.runs,
        phase=args.phase,
        save_policies=args.save_policies,
        policies_from=pf,
        match=match,
        fc_spacing_m=spacing,
    )


def run(args: argparse.Namespace) -> int:
    """Run ``fleet sweep``."""
    spec = spec_from_args(args)
    try:
        result = run_sweep(
            spec,
            args.out,
            workers=args.workers,
            scheduler=args.scheduler,
            progress=not args.no_progress,
            argv=sys.argv[1:],
        )
    except KeyboardInterrupt:
        again = shlex.join(["fleet", *sys.argv[1:]]) if sys.argv[1:] else "the same command"
        print(
            f"fleet sweep: interrupted; the finished trials are kept in {args.out}. "
            f"Resume with: {again}",
            file=sys.stderr,
        )
        return 130
    print(result.line())
    for key, err in result.failed:
        print(f"  trial {key}: {err}", file=sys.stderr)
    return 1 if result.failed else 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``fleet sweep``."""
    p = sub.add_parser(
        "sweep",
        formatter_class=DefaultsFormatter,
        help="run a grid of trials (process pool or Dask), resumable, to Parquet",
        description="Run every combination of the grid values times --runs seeds and write "
        "one Parquet record per trial under --out. Run r uses seed = --seed + r. Rerunning "
        "the same command skips finished trials. See docs/sweeps.md.",
        conflict_handler="resolve",  # the grid flags below take lists
    )
    add_config_arguments(p)
    g = p.add_argument_group("grid (comma-separated values; every combination runs)")
    for flag, (_, metavar, text) in _GRID_FLAGS.items():
        g.add_argument(f"--{flag}", metavar=metavar, help=text)
    g.add_argument(
        "--grid",
        action="append",
        metavar="FIELD=V1,V2",
        help="sweep any scalar config field, e.g. --grid alpha=0.01,0.1 (repeatable)",
    )
    g.add_argument("--runs", type=int, default=1, metavar="N", help="seeds per condition")
    s = p.add_argument_group("sweep")
    s.add_argument("--out", required=True, metavar="DIR", help="directory of the records")
    s.add_argument("--phase", default="main", help="name of this sweep's records (default main)")
    s.add_argument(
        "--save-policies",
        action="store_true",
        help="keep each trial's learned fleet policies (OUT/policies/KEY.json)",
    )
    s.add_argument(
        "--policies-from",
        metavar="FIELD=V,...",
        help="start each trial from the saved policies of the finished trial selected by "
        "these fields (e.g. phase=main,strategy=least-confident), same run and --match fields",
    )
    s.add_argument(
        "--match",
        default="tau_min,uavs",
        metavar="F,...",
        help="fields a --policies-from trial must share (default tau_min,uavs; run always)",
    )
    x = s.add_mutually_exclusive_group()
    x.add_argument("--workers", type=int, metavar="N", help="local processes (default: CPUs)")
    x.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler, e.g. tcp://h:8786")
    s.add_argument("--no-progress", action="store_true", help="no progress bar / lines")
    p.set_defaults(func=run)
