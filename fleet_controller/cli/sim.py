"""``fleet sim``: one trial of the paper's experiment in the fast simulator."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from fleet_controller.cli.formatting import DefaultsFormatter
from fleet_controller.cli.linkopts import pair_arg
from fleet_controller.core.config import PRESETS, ROUTINGS, SimConfig
from fleet_controller.core.strategy import STRATEGY_NAMES
from fleet_controller.sim import Simulation

__all__ = ["config_from_args", "register", "run"]


def add_config_arguments(p: argparse.ArgumentParser, *, horizon: bool = True) -> None:
    """The experiment options shared by ``fleet sim`` and ``fleet run``."""
    g = p.add_argument_group("experiment (defaults: Table 1 of the paper)")
    g.add_argument("--tau", type=float, metavar="MIN", help="mean inter-arrival time (min)")
    if horizon:
        g.add_argument("--weeks", type=float, metavar="W", help="operation period (weeks)")
    if horizon:
        g.add_argument("--uavs", type=int, metavar="N", help="fleet size")
    g.add_argument(
        "--strategy",
        metavar="S",
        help=f"one of {', '.join(STRATEGY_NAMES)} (N = SoC threshold in %%)",
    )
    g.add_argument("--seed", type=int, metavar="K", help="seed of every random draw")
    g.add_argument("--xi", type=float, metavar="X", help="abort when SoC <= X * SoC_takeoff")
    g.add_argument(
        "--preset",
        choices=sorted(PRESETS),
        help="'paper' follows the paper's text; 'authors' the authors' simulator",
    )
    g.add_argument("--config", metavar="FILE.toml", help="configuration file (see examples/)")
    d = p.add_argument_group("departures from the paper's text (see README)")
    d.add_argument("--distance-distribution", choices=["uniform", "area-uniform"])
    d.add_argument("--fc-radius", type=float, metavar="M", help="return ends this far from the FC")
    d.add_argument("--delivery-radius", type=float, metavar="M", help="delivered this far out")
    d.add_argument("--soc-resolution", type=float, metavar="PCT", help="SoC rounding (0 = off)")
    d.add_argument("--initial-fit", choices=["paper", "authors"])
    d.add_argument(
        "--distance-range",
        type=pair_arg("--distance-range"),
        metavar="LO,HI",
        help="order distances (m)",
    )
    d.add_argument(
        "--mass-range", type=pair_arg("--mass-range"), metavar="LO,HI", help="parcel masses (kg)"
    )
    d.add_argument("--soh", type=pair_arg("--soh"), metavar="LO,HI", help="SoH ~ U(LO, HI)")
    g.add_argument(
        "--policies",
        metavar="FILE.json",
        help="start from a fleet-policy file (its SoH and learned policies)",
    )
    r = p.add_argument_group("several fulfilment centres (beyond the paper)")
    r.add_argument(
        "--fcs",
        type=int,
        metavar="N",
        help="N FCs on a square grid, each with --uavs UAVs and its own orders every --tau "
        "(default: one FC, the paper; a TOML file may list positions: fcs = [[E, N], ...])",
    )
    r.add_argument(
        "--fc-spacing", type=float, metavar="M", help="grid spacing (default: the longest order)"
    )
    r.add_argument(
        "--routing",
        choices=list(ROUTINGS),
        help="which FC takes an order (default: nearest): the nearest FC, or an auction "
        "between the FCs within reach when it arrives (fleet sim; fleet run in one process; "
        "fleet fc takes the nearest FC's orders only)",
    )


_FLAG_FIELDS = {
    "tau": "tau_min",
    "weeks": "weeks",
    "uavs": "uavs",
    "strategy": "strategy",
    "seed": "seed",
    "xi": "xi",
    "distance_distribution": "distance_distribution",
    "fc_radius": "fc_radius_m",
    "delivery_radius": "delivery_radius_m",
    "soc_resolution": "soc_resolution_percent",
    "initial_fit": "initial_fit",
    "policies": "policies",
    "fcs": "fcs",
    "fc_spacing": "fc_spacing_m",
    "routing": "routing",
}


def config_from_args(args: argparse.Namespace, **extra: Any) -> SimConfig:
    """Preset < config file < command-line flags."""
    over: dict[str, Any] = {}
    for flag, name in _FLAG_FIELDS.items():
        v = getattr(args, flag, None)
        if v is not None:
            over[name] = v
    for flag, (lo, hi) in (
        ("distance_range", ("distance_min_m", "distance_max_m")),
        ("mass_range", ("mass_min_kg", "mass_max_kg")),
        ("soh", ("soh_min", "soh_max")),
    ):
        v = getattr(args, flag, None)
        if v is not None:
            over[lo], over[hi] = v
    over.update(extra)
    if args.config:
        return SimConfig.from_toml(args.config, preset=args.preset, overrides=over)
    return SimConfig.from_mapping(over, preset=args.preset)


def _span(hours: float) -> str:
    return f"{hours / 24:.4g} days" if hours >= 48 else f"{hours:.3g} h"


def _fleet(c: dict[str, Any]) -> str:
    fcs = c.get("fcs")
    return f"{len(fcs)} FCs x {c['uavs']} UAVs" if fcs else f"{c['uavs']} UAVs"


def format_summary(m: dict[str, Any]) -> str:
    """A readable table of one run's metrics."""
    c = m["config"]

    def num(v: float | None, fmt: str = ".1f") -> str:
        return "-" if v is None else format(v, fmt)

    lines = [
        f"strategy {c['strategy']}  tau {c['tau_min']:g} min  {_fleet(c)}  "
        f"{_span(m['sim_hours'])}  seed {c['seed']}  preset {c['preset']}",
        "",
        f"  {'orders':<28}{m['orders']:>10}",
        f"  {'delivered':<28}{m['delivered']:>10}",
        f"  {'aborted attempts':<28}{m['aborted']:>10}",
        f"  {'lost UAVs':<28}{m['lost']:>10}",
        f"  {'pending at the end':<28}{m['pending']:>10}",
        f"  {'delivery time median (min)':<28}{num(m['delivery_time_median_min']):>10}",
        f"  {'delivery time mean (min)':<28}{num(m['delivery_time_mean_min']):>10}",
        "",
        "  week                    "
        + "".join(f"{k + 1:>8}" for k in range(len(m["backlog_age_h_by_week"]))),
        "  backlog age (h)         " + "".join(f"{v:>8.0f}" for v in m["backlog_age_h_by_week"]),
    ]
    acc = m.get("decision_accuracy_by_week")
    if acc:
        lines.append("  decision accuracy       " + "".join(f"{v:>8.3f}" for v in acc))
    if m.get("fcs"):
        lines += [
            "",
            f"  {len(m['fcs'])} FCs, routing {c['routing']}",
            f"  {'FC':>4} {'east m':>8} {'north m':>8} {'UAVs':>5} {'orders':>7} "
            f"{'delivered':>9} {'aborted':>8} {'pending':>8} {'median min':>10}",
        ]
        lines += [
            f"  {f['fc']:>4} {f['east_m']:>8.0f} {f['north_m']:>8.0f} {f['uavs']:>5} "
            f"{f['orders']:>7} {f['delivered']:>9} {f['aborted']:>8} {f['pending']:>8} "
            f"{num(f['delivery_time_median_min']):>10}"
            for f in m["fcs"]
        ]
    lines += ["", f"  wall time {m['wall_s']:.2f} s"]
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run ``fleet sim``."""
    cfg = config_from_args(args)
    if cfg.fcs is not None:
        from fleet_controller.core.errors import ConfigError
        from fleet_controller.sim.region import run_region

        if cfg.n_fcs > 1 and (args.events or args.export_policies):
            raise ConfigError("--events and --export-policies take one FC, not --fcs > 1")
        result = run_region(cfg, skip_idle=not args.reference, record_events=bool(args.events))
    else:
        result = Simulation(
            cfg, skip_idle=not args.reference, record_events=bool(args.events)
        ).run()
    if args.events:
        from fleet_controller.experiments.run_report import write_sim_record

        write_sim_record(args.events, result, cfg)
    if args.export_policies:
        result.fleet_policies().save(args.export_policies)
    if args.json:
        json.dump(result.metrics, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(format_summary(result.metrics))
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``fleet sim``."""
    p = sub.add_parser(
        "sim",
        formatter_class=DefaultsFormatter,
        help="run one trial in the fast event-driven simulator",
        description="Run one trial of the paper's experiment (default: Table 1, tau = 20 min, "
        "8 weeks, least confident) in the fast event-driven simulator.",
    )
    add_config_arguments(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--export-policies",
        metavar="FILE.json",
        help="write the fleet's SoH and learned policies at the end (start a run from them "
        "with --policies)",
    )
    p.add_argument(
        "--events",
        metavar="FILE.jsonl",
        help="write every UAV's events and SoC over time (fleet report FILE.jsonl plots them)",
    )
    p.add_argument(
        "--reference",
        action="store_true",
        help="visit every 2-s advertisement slot (slow; for checking the fast path)",
    )
    p.set_defaults(func=run)
