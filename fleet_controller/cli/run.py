"""``fleet run``: the controller in the loop with MAVLink vehicles (emulated by default)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import signal
import sys
import time
from collections.abc import Callable
from typing import IO, Any

from fleet_controller.cli.formatting import DefaultsFormatter
from fleet_controller.cli.linkopts import (
    add_flight_rates_argument,
    add_signing_arguments,
    check_backend_tlog,
    home_arg,
    signing_from_args,
)
from fleet_controller.cli.sim import add_config_arguments, config_from_args, format_summary
from fleet_controller.cli.webopts import add_web_arguments, check_web_arguments, web_view
from fleet_controller.core.errors import ConfigError
from fleet_controller.runtime.live import LIVE_DEFAULT_XI, LiveConfig, LiveRun, run_live

__all__ = ["EXIT_AIRBORNE", "EXIT_STOPPED", "Progress", "print_result", "register"]

#: Exit status when a vehicle was still in the air at the end (it could not be brought home)
EXIT_AIRBORNE = 3
#: Exit status after Ctrl-C (or SIGTERM): the run stopped early, its summary is printed
EXIT_STOPPED = 130

_EPILOG = f"""\
exit status:
  0    the run reached its horizon and every vehicle is on the ground
  2    bad configuration (the message names the value)
  {EXIT_AIRBORNE}    a vehicle was still in the air at the end (named in the summary)
  {EXIT_STOPPED}  stopped early by Ctrl-C / SIGTERM (vehicles brought home first)

progress goes to stderr: one line updated in place on a terminal (with an ETA), plain
lines every {10:g} s otherwise (a log, a pipe). --json keeps stdout for the record.
"""


def _live_config(args: argparse.Namespace) -> LiveConfig:
    extra: dict[str, Any] = {}
    if args.xi is None:
        extra["xi"] = LIVE_DEFAULT_XI
    sim = config_from_args(args, **extra)
    key, state_path = signing_from_args(args, state_dir=args.state_dir)
    if args.connect:
        check_backend_tlog(args.vehicle_backend, args.tlog)
    cfg = LiveConfig(
        sim=sim,
        hours=args.hours,
        speedup=args.speedup if args.speedup is not None else (1.0 if args.connect else 200.0),
        autopilot=args.autopilot,
        home=args.home,
        tlog=args.tlog,
        base_port=args.base_port,
        connect=tuple(args.connect or ()),
        cruise_alt_m=args.cruise_alt,
        bid_window_s=args.bid_window,
        state_dir=args.state_dir,
        orders_file=args.orders_file,
        store_path=args.store,
        signing_key=key,
        signing_state_path=state_path,
        vehicle_backend=args.vehicle_backend,
        flight_rates_hz=args.flight_rates,
        max_clock_jump_s=args.max_clock_jump,
    )
    if cfg.sim.fcs is not None and cfg.sim.n_fcs == 1:  # one FC is the paper's run
        from fleet_controller.runtime.region import cell_live_config

        cfg = cell_live_config(cfg, 0)
    return cfg


def _duration(s: float) -> str:
    s = max(0, round(s))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s // 60 % 60:02d} min"


def _has_fc(run: Any) -> bool:
    """A run with an FC here, or a region (its FCs)."""
    return bool(getattr(run, "runs", None)) or getattr(run, "fc", None) is not None


class Progress:
    """The progress of a run on stderr: in place with an ETA on a terminal, else lines.

    On a terminal one line is redrawn every ``tty_period_s`` (carriage return); anywhere
    else (a pipe, a log file) a plain newline-terminated line is printed every
    ``plain_period_s`` wall seconds, so a log never holds one huge line.
    """

    def __init__(
        self,
        stream: IO[str],
        horizon_s: float,
        *,
        tty: bool | None = None,
        tty_period_s: float = 1.0,
        plain_period_s: float = 10.0,
        time_fn: Any = time.monotonic,
    ) -> None:
        self.stream = stream
        self.horizon_s = horizon_s
        self.tty = stream.isatty() if tty is None else tty
        self.period_s = tty_period_s if self.tty else plain_period_s
        self.time_fn = time_fn
        self._first: tuple[float, float] | None = None
        self._drawn = False

    def eta_s(self, sim_s: float, wall_s: float | None = None) -> float | None:
        """Wall seconds to the horizon at the rate measured since the first line."""
        wall = self.time_fn() if wall_s is None else wall_s
        if self._first is None:
            self._first = (wall, sim_s)
            return None
        w0, s0 = self._first
        if wall - w0 < 0.5 or sim_s <= s0:
            return None
        rate = (sim_s - s0) / (wall - w0)
        return max(self.horizon_s - sim_s, 0.0) / rate

    def line(self, run: LiveRun, *, wall_s: float | None = None) -> str:
        """The progress line of ``run`` now."""
        from fleet_controller.ui.dashboard import fleet_counters

        runs = getattr(run, "runs", [run])  # a region: its FCs together
        now = min(min(r.sim_time_s() for r in runs), self.horizon_s)
        counts = [fleet_counters(r) for r in runs]
        c = {k: sum(x[k] for x in counts) for k in counts[0]}
        eta = self.eta_s(now, wall_s)
        pct = 100.0 * now / self.horizon_s if self.horizon_s > 0 else 100.0
        text = (
            f"sim {now / 3600:6.2f} h / {self.horizon_s / 3600:g} h {pct:3.0f} %  "
            f"orders {c['orders']:4d}  delivered {c['delivered']:4d}  queued {c['queued']:3d}  "
            f"in air {c['in_air']:2d}  aborted {c['aborted']:4d}  lost {c['lost']}"
        )
        if eta is not None:
            text += f"  ETA {_duration(eta)}"
        return text

    def show(self, run: LiveRun) -> None:
        """Draw (terminal) or print (elsewhere) the line now."""
        text = self.line(run)
        if self.tty:
            self.stream.write("\r" + text + "\x1b[K")
            self._drawn = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def end(self, run: LiveRun | None) -> None:
        """The last state; on a terminal, end the redrawn line."""
        if _has_fc(run):
            self.show(run)
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()


async def _main(cfg: LiveConfig, args: argparse.Namespace) -> dict[str, Any]:
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    holder: dict[str, LiveRun] = {}
    progress = Progress(sys.stderr, cfg.horizon_s)

    recorder = None
    if args.record:
        from fleet_controller.ui.recorder import RunRecorder

        recorder = RunRecorder(args.record)
    geojson = None
    if args.geojson:
        from fleet_controller.ui.geojson import GeoJsonExport

        geojson = GeoJsonExport(args.geojson)
    title = f"fleet run: {cfg.sim.uavs} UAVs, {cfg.sim.strategy}"
    if cfg.sim.fcs is not None:
        title = f"fleet run: {cfg.sim.n_fcs} FCs x {cfg.sim.uavs} UAVs, {cfg.sim.strategy}"
    async with web_view(args, "run", title) as source:

        def started(run: LiveRun) -> None:
            holder["run"] = run
            if source is not None:
                source.attach(run)
            if recorder is not None:
                recorder.attach(run)
            if geojson is not None:
                geojson.attach(run)

        def started_fc(j: int, run: LiveRun) -> None:  # several FCs: each as it opens
            for view in (source, recorder, geojson):
                if view is not None:
                    view.attach_fc(j, run, cfg)

        async def show() -> None:
            while "run" not in holder:
                await asyncio.sleep(0.1)
            run = holder["run"]
            if args.dashboard:
                from fleet_controller.ui.dashboard import live_dashboard

                await live_dashboard(run)
                return
            while True:
                if _has_fc(run):
                    progress.show(run)
                await asyncio.sleep(progress.period_s)

        task = asyncio.create_task(show(), name="fleet[run].progress")
        metrics: dict[str, Any] | None = None
        try:
            if cfg.sim.fcs is not None:
                metrics = await _run_region(cfg, stop, holder, args.processes, started_fc)
            else:
                metrics = await run_live(cfg, stop=stop, on_start=started)
            return metrics
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            if not args.dashboard:
                progress.end(holder.get("run"))
            if recorder is not None:
                await recorder.close(metrics)
            if geojson is not None:
                await geojson.close()


async def _run_region(
    cfg: LiveConfig,
    stop: asyncio.Event,
    holder: dict[str, Any],
    processes: int,
    on_fc_start: Callable[[int, LiveRun], None] | None = None,
) -> dict[str, Any]:
    """Several FCs (``--fcs``): one fleet each, on one clock; the region's record."""
    from fleet_controller.runtime.region import open_region, region_metrics, run_region_live

    if processes > 1:  # no progress line: the FCs run in the other processes
        print(
            f"fleet run: {cfg.sim.n_fcs} FCs in {min(processes, cfg.sim.n_fcs)} processes",
            file=sys.stderr,
            flush=True,
        )
        return await run_region_live(cfg, stop=stop, processes=processes)
    async with open_region(cfg, on_fc_start=on_fc_start) as region:
        holder["run"] = region
        await region.wait(stop)
    return region_metrics(region)


def _check_region_arguments(args: argparse.Namespace, cfg: LiveConfig) -> None:
    if args.processes < 1:
        raise ConfigError(f"--processes must be >= 1, got {args.processes}")
    if cfg.sim.fcs is None:
        if args.processes != 1:
            raise ConfigError(
                f"--processes {args.processes} spreads several FCs over processes: it needs "
                "--fcs N with N > 1"
            )
        return
    for flag in ("web", "dashboard", "record", "geojson"):
        given = getattr(args, flag, None) not in (None, False)  # a bare --web is ""
        if given and args.processes > 1:
            raise ConfigError(
                f"--{flag} with --processes {args.processes}: the view follows the FCs in "
                "its own process; use --processes 1 (the default) to see every FC"
            )
    from fleet_controller.runtime.region import cell_live_configs

    cell_live_configs(cfg)  # refuses what one FC's options cannot give several


def run(args: argparse.Namespace) -> int:
    """Run ``fleet run``."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    cfg = _live_config(args)
    check_web_arguments(args)
    _check_region_arguments(args, cfg)
    return print_result(asyncio.run(_main(cfg, args)), as_json=args.json, airborne_exit=True)


def _withdrawn_text(withdrawn: list[Any]) -> str:
    parts = []
    for t_s, uid, reason in withdrawn[:5]:
        parts.append(f"UAV {uid} at {float(t_s) / 3600:.2f} h ({reason})")
    more = f", and {len(withdrawn) - 5} more" if len(withdrawn) > 5 else ""
    return "; ".join(parts) + more


def print_result(metrics: dict[str, Any], *, as_json: bool, airborne_exit: bool = False) -> int:
    """Print a run's metrics (JSON or the summary table); the exit status.

    130 if stopped early; with ``airborne_exit``, :data:`EXIT_AIRBORNE` if a vehicle was
    left in the air (this wins over 130: it needs someone's attention).
    """
    if as_json:
        json.dump(metrics, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(format_summary(metrics))
        extra = []
        if "late_slots" in metrics:
            extra.append(("late advertisement slots", str(metrics["late_slots"])))
        if "rejected_orders" in metrics:
            extra.append(("rejected orders", str(metrics["rejected_orders"])))
        if metrics.get("clock_held_s"):
            extra.append(("clock held back (wall s)", f"{float(metrics['clock_held_s']):.1f}"))
        if "withdrawn" in metrics:
            w = metrics["withdrawn"] or []
            uavs = sorted({int(x[1]) for x in w})
            extra.append(("withdrawn UAVs", str(len(uavs))))
        for name, value in extra:
            print(f"  {name:<28}{value:>10}")
        if metrics.get("withdrawn"):
            print(f"    withdrawn: {_withdrawn_text(metrics['withdrawn'])}")
        if metrics.get("stopped_early"):
            print("  stopped early (interrupted)")
        if metrics.get("airborne_at_end"):
            print(f"  STILL IN THE AIR: UAVs {metrics['airborne_at_end']}")
        if metrics.get("missing"):
            print(f"  MISSING (silent past their mission's deadline): UAVs {metrics['missing']}")
        takeovers = (metrics.get("mqtt") or {}).get("suspected_takeovers", 0)
        if takeovers:
            print(
                "  ANOTHER CLIENT with this MQTT client id took the session over and over "
                f"({takeovers}x): is a second FC running on this prefix?"
            )
        other = (metrics.get("dropped") or {}).get("other_fc", 0)
        if other:
            print(
                f"  ANOTHER FC on this MQTT prefix announced {other} tasks: the bids and counts "
                "were split between the two (give each FC its own prefix)"
            )
    sys.stdout.flush()
    if airborne_exit and metrics.get("airborne_at_end"):
        return EXIT_AIRBORNE
    return EXIT_STOPPED if metrics.get("stopped_early") else 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add ``fleet run``."""
    p = sub.add_parser(
        "run",
        help="run the FC and the bidding agents against MAVLink vehicles (emulated by default)",
        description="Start a fulfilment centre and one bidding agent per UAV; the agents fly "
        "their vehicles over MAVLink: the embedded emulator by default, or existing vehicles "
        "(SITL, hardware) with --connect. Experiment options left out take their values "
        "from the preset (Table 1 of the paper), except --xi (0.55 in fleet run).",
        epilog=_EPILOG,
        formatter_class=DefaultsFormatter,
    )
    add_config_arguments(p, horizon=False)
    p.set_defaults(xi=None)
    r = p.add_argument_group("run")
    r.add_argument("--vehicles", dest="uavs", type=int, metavar="N", help="fleet size")
    r.add_argument("--hours", type=float, default=24.0, help="sim hours to run")
    r.add_argument(
        "--speedup",
        type=float,
        default=None,
        help="sim time / wall time (default: 200, or 1 with --connect: real autopilots and "
        "SITL run at their own rate, which the run checks)",
    )
    r.add_argument("--autopilot", choices=["px4", "ardupilot"], default="px4", help="emulator")
    r.add_argument(
        "--home",
        type=home_arg,
        metavar="LAT,LON[,ALT]",
        help="the FC, home of the emulated vehicles (default CMAC, ArduPilot SITL's); with "
        "--connect the vehicles' own home is the FC",
    )
    r.add_argument(
        "--tlog",
        metavar="FILE",
        help="record MAVLink traffic (.tlog): the emulator's, or with --connect the "
        "controller's own, both directions",
    )
    r.add_argument(
        "--base-port", type=int, help="emulator: vehicle i sends to this + i (default: free)"
    )
    r.add_argument(
        "--connect", nargs="+", metavar="URL", help="fly existing vehicles (one URL each)"
    )
    r.add_argument(
        "--cruise-alt", type=float, default=10.0, metavar="M", help="flight altitude above home (m)"
    )
    r.add_argument(
        "--bid-window", type=float, default=0.5, metavar="S", help="wall seconds per auction"
    )
    r.add_argument(
        "--max-clock-jump",
        type=float,
        default=2.0,
        metavar="S",
        help="embedded emulator: the most sim seconds that pass at once while the process is "
        "behind (smaller: closer to fleet sim on a busy machine, and slower)",
    )
    r.add_argument(
        "--processes",
        type=int,
        default=1,
        metavar="P",
        help="with --fcs: run the FCs in P processes (FC j in process j mod P), each with "
        "its fleets' emulators; for large regions, one per core (with --routing auction "
        "the router runs in the parent and asks each process for its FCs' offers)",
    )
    add_flight_rates_argument(r)
    r.add_argument("--state-dir", metavar="DIR", help="save/resume each agent's policy here")
    r.add_argument("--orders-file", metavar="FILE", help="JSON lines of extra orders (tailed)")
    r.add_argument(
        "--store",
        metavar="FILE.sqlite",
        help="keep the FC's orders in SQLite (with --fcs: FILE-fcJ.sqlite for FC J)",
    )
    add_signing_arguments(r)
    r.add_argument(
        "--vehicle-backend",
        choices=["mavlink", "mavsdk"],
        default="mavlink",
        help="Vehicle implementation: pymavlink codec (default) or MAVSDK 4.x (no signing)",
    )
    r.add_argument("--json", action="store_true", help="print one JSON object (as fleet sim)")
    r.add_argument(
        "--dashboard",
        action="store_true",
        help="live terminal view (with --fcs: a row per FC, the totals, every FC's UAVs)",
    )
    o = p.add_argument_group(
        "seeing it (docs/web.md; with --fcs N every FC is shown, each UAV as FC and number, "
        "in one process: not with --processes > 1)"
    )
    add_web_arguments(o, "the fleet")
    o.add_argument(
        "--record",
        metavar="FILE.jsonl",
        help="write every UAV's events and SoC over time (fleet report FILE.jsonl plots them; "
        "with --fcs each line names its FC)",
    )
    p.add_argument(
        "--geojson",
        metavar="FILE.geojson",
        help="write the flown tracks, the FC and every order's customer as GeoJSON at the end "
        "(with --fcs: of every FC, each feature with its fc)",
    )
    p.set_defaults(func=run)
