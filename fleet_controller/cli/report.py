"""``fleet report``: the paper's figures from sweep records."""

from __future__ import annotations

import argparse

from fleet_controller.cli.formatting import DefaultsFormatter
from fleet_controller.experiments.report import build_report

# -- command line ------------------------------------------------------------------------


def run(args: argparse.Namespace) -> int:
    """Run ``fleet report``."""
    formats = [f.strip() for f in args.format.split(",") if f.strip()]
    from fleet_controller.experiments.run_report import build_run_report, is_run_record

    if is_run_record(args.dir):  # one run's record: its SoC and SoH plots
        files, skipped = build_run_report(args.dir, args.out, formats=formats)
        print(f"report: {len(files)} figure files in {files[0].parent if files else args.out}")
        for s in skipped:
            print(f"  skipped {s}")
        return 0
    rep = build_report(
        args.dir,
        args.out,
        formats=formats,
        main_phase=args.main_phase,
        forecast_phase=args.forecast_phase,
        accuracy_tau=args.accuracy_tau,
        heatmap_tau=args.heatmap_tau,
    )
    print(f"report: {len(rep.figures)} figure files and {rep.summary} in {rep.out}")
    for s in rep.skipped:
        print(f"  skipped {s}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``fleet report``."""
    p = sub.add_parser(
        "report",
        formatter_class=DefaultsFormatter,
        help="the paper's figures (PNG, SVG) and summary.md from sweep records",
        description="Draw Fig. 3-5 of the paper from the records of fleet sweep and write "
        "summary.md (medians per condition next to the numbers the paper quotes).",
    )
    p.add_argument(
        "dir",
        metavar="DIR",
        help="directory written by fleet sweep --out, or one run's record (fleet run "
        "--record / fleet sim --events FILE.jsonl, or a --json record)",
    )
    p.add_argument("--out", metavar="FIGDIR", help="where to write (default DIR/report)")
    p.add_argument("--format", default="png,svg", help="figure formats (default png,svg)")
    p.add_argument("--main-phase", default="main", help="phase of Fig. 3-5c (default main)")
    p.add_argument(
        "--forecast-phase", default="forecast", help="phase of Fig. 5d (default forecast)"
    )
    p.add_argument(
        "--accuracy-tau", type=float, default=15.0, metavar="MIN", help="τ of Fig. 4a (15)"
    )
    p.add_argument(
        "--heatmap-tau",
        type=float,
        metavar="MIN",
        help="τ of Fig. 4b (default: --accuracy-tau, else the smallest with saved policies)",
    )
    p.set_defaults(func=run)
