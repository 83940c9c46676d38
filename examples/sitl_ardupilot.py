"""The same bidding agents flying N ArduPilot SITL copters instead of the emulator.

*Covers:*

- starting N ``arducopter`` SITL instances, each in its own working directory, with its
  own ``-I`` (ports), ``--sysid`` and ``--home`` (see ``examples/sitl_ardupilot.md``)
- :func:`fleet_controller.live.run_live` with ``connect=(url, ...)``: one MAVLink TCP link
  per copter (SERIAL0, ``tcp:127.0.0.1:5760 + 10 I``), the ArduPilot profile chosen from
  HEARTBEAT.autopilot, readiness checks (GPS fix, EKF position) before the first auction
- stopping the instances again, also after an error or Ctrl-C

*Scenario:*

A small fulfilment centre: ``VEHICLES`` copters side by side, orders every ``TAU_MIN``
minutes to customers ``DISTANCE_MIN_M``-``DISTANCE_MAX_M`` m away (SITL's battery lasts
only ~7 sim minutes of flight), for ``HOURS`` sim hours at ``SPEEDUP``x. Each copter boots
(~42 s sim before it can arm), then takes part in the auctions like an emulated one.
SITL's battery does not recharge on the ground and does not follow our energy model, so
after a few flights a copter stops bidding; the run is a check that the agent logic flies
real autopilot code, not a study of battery health.

Run it (it prints ``SKIP`` and exits 0 when no ``arducopter`` binary is found)::

    ARDUCOPTER=~/ardupilot/build/sitl/bin/arducopter python examples/sitl_ardupilot.py
    python examples/sitl_ardupilot.py --vehicles 2 --hours 0.05 --speedup 10 \\
        --defaults ~/ardupilot/Tools/autotest/default_params/copter.parm
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import shutil
import signal
import sys
import tempfile
from collections.abc import AsyncIterator, Sequence
from pathlib import Path
from typing import Any

from fleet_controller.config import SimConfig
from fleet_controller.live import LIVE_DEFAULT_XI, LiveConfig, run_live

RANDOM_SEED = 42  # orders and initial policies follow from it
VEHICLES = 3  # SITL copters
HOURS = 0.1  # sim hours of operation after boot (6 min)
SPEEDUP = 10.0  # SITL --speedup and our clock: sim seconds per wall second
TAU_MIN = 1.0  # min, mean time between orders
DISTANCE_MIN_M = 100.0  # m, nearest customer
DISTANCE_MAX_M = 400.0  # m, farthest customer (SITL copters cruise ~10 m/s)
XI = LIVE_DEFAULT_XI  # abort when SoC <= XI x SoC at take-off
CRUISE_ALT_M = 15.0  # m above home (RTL_ALT defaults to 15 m)
HOME = (-35.363261, 149.165230, 584.0, 353.0)  # lat deg, lon deg, alt m AMSL, yaw deg
HOME_SPACING_M = 20.0  # m east between neighbouring copters' homes
BASE_TCP_PORT = 5760  # SERIAL0 of instance 0; instance I uses BASE_TCP_PORT + 10 I
PORT_STEP = 10  # ArduPilot's port offset per instance
BOOT_TIMEOUT_S = 60.0  # wall s for every SERIAL0 to accept connections
STOP_TIMEOUT_S = 10.0  # wall s between SIGTERM and SIGKILL
DEFAULTS_IN_TREE = Path("Tools/autotest/default_params/copter.parm")


def find_arducopter() -> str | None:
    """The SITL binary: ``$ARDUCOPTER`` if set (it must be executable), else on PATH."""
    env = os.environ.get("ARDUCOPTER")
    if env:
        p = Path(env).expanduser()
        return str(p) if p.is_file() and os.access(p, os.X_OK) else None
    return shutil.which("arducopter")


def find_defaults(binary: str, given: str | None = None) -> Path | None:
    """``copter.parm``: ``--defaults``, ``$ARDUCOPTER_DEFAULTS``, or the binary's source tree.

    A binary built in place lives in ``<ardupilot>/build/sitl/bin/``, so the parents of its
    real path are searched for ``Tools/autotest/default_params/copter.parm``.
    """
    for cand in (given, os.environ.get("ARDUCOPTER_DEFAULTS")):
        if cand:
            p = Path(cand).expanduser()
            return p if p.is_file() else None
    for parent in Path(binary).resolve().parents:
        if (parent / DEFAULTS_IN_TREE).is_file():
            return parent / DEFAULTS_IN_TREE
    return None


def serial0_port(instance: int) -> int:
    """TCP port of SERIAL0 of SITL instance ``-I instance``."""
    return BASE_TCP_PORT + PORT_STEP * instance


def home_of(instance: int) -> str:
    """``--home`` of copter ``instance``: HOME moved ``HOME_SPACING_M`` east per instance."""
    lat, lon, alt, yaw = HOME
    dlon = instance * HOME_SPACING_M / (111_320.0 * math.cos(math.radians(lat)))
    return f"{lat:.7f},{lon + dlon:.7f},{alt:g},{yaw:g}"


def instance_command(binary: str, instance: int, defaults: Path, speedup: float) -> list[str]:
    """The command line of SITL instance ``instance`` (sysid ``instance + 1``)."""
    return [
        binary,
        "--model",
        "quad",
        "--speedup",
        f"{speedup:g}",
        "--defaults",
        str(defaults),
        f"-I{instance}",
        "--sysid",
        str(instance + 1),
        "-w",  # wipe eeprom.bin: start from the defaults every time
        "--home",
        home_of(instance),
        "--serial0",
        "tcp:0",  # do not block the boot until a client connects
    ]


async def _wait_listening(port: int, procs: Sequence[asyncio.subprocess.Process]) -> None:
    """Until 127.0.0.1:port accepts a connection (SITL serves one client at a time, so the
    probe disconnects at once and leaves the port to the link)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + BOOT_TIMEOUT_S
    while True:
        for p in procs:
            if p.returncode is not None:
                raise RuntimeError(f"arducopter (pid {p.pid}) exited with {p.returncode}")
        try:
            _, writer = await asyncio.open_connection("127.0.0.1", port)
        except OSError:
            if loop.time() > deadline:
                msg = f"nothing listens on TCP {port} after {BOOT_TIMEOUT_S:g} s"
                raise TimeoutError(msg) from None
            await asyncio.sleep(0.2)
            continue
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()
        return


async def _stop(procs: Sequence[asyncio.subprocess.Process]) -> None:
    for p in procs:
        if p.returncode is None:
            p.terminate()
    for p in procs:
        try:
            await asyncio.wait_for(p.wait(), STOP_TIMEOUT_S)
        except TimeoutError:
            p.kill()
            await p.wait()


def _tail(path: Path, lines: int = 15) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


@contextlib.asynccontextmanager
async def sitl_fleet(
    binary: str, defaults: Path, n: int, speedup: float, workdir: Path
) -> AsyncIterator[tuple[str, ...]]:
    """Start ``n`` SITL copters under ``workdir``; yield their MAVLink URLs; stop them."""
    procs: list[asyncio.subprocess.Process] = []
    logs: list[Path] = []
    try:
        for i in range(n):
            cwd = workdir / f"copter{i}"  # eeprom.bin and logs go to the working directory
            cwd.mkdir(parents=True, exist_ok=True)
            logs.append(cwd / "arducopter.log")
            with logs[-1].open("wb") as log_file:
                procs.append(
                    await asyncio.create_subprocess_exec(
                        *instance_command(binary, i, defaults, speedup),
                        cwd=cwd,
                        stdin=asyncio.subprocess.DEVNULL,
                        stdout=log_file,
                        stderr=asyncio.subprocess.STDOUT,
                    )
                )
        for i in range(n):
            await _wait_listening(serial0_port(i), procs)
        yield tuple(f"tcp:127.0.0.1:{serial0_port(i)}" for i in range(n))
    except BaseException:
        for i, path in enumerate(logs):
            print(f"--- copter{i}: {path}\n{_tail(path)}", file=sys.stderr)
        raise
    finally:
        await _stop(procs)


def _summary(m: dict[str, Any]) -> str:
    lines = [
        f"sitl_ardupilot: {len(m['uavs'])} copters, {m['sim_hours'] * 60:.1f} sim min, "
        f"{m['config']['speedup']:g}x: orders {m['orders']}, delivered {m['delivered']}, "
        f"aborted {m['aborted']}, lost {m['lost']}"
    ]
    lines += [
        f"  copter {u['uav_id']} (sysid {u['uav_id'] + 1}): delivered {u['delivered']}, "
        f"aborted {u['aborted']}"
        for u in m["uavs"]
    ]
    if m.get("airborne_at_end"):
        lines.append(f"  STILL IN THE AIR: copters {m['airborne_at_end']}")
    return "\n".join(lines)


def _config(args: argparse.Namespace, urls: tuple[str, ...]) -> LiveConfig:
    return LiveConfig(
        sim=SimConfig(
            uavs=args.vehicles,
            tau_min=TAU_MIN,
            seed=RANDOM_SEED,
            xi=XI,
            distance_min_m=DISTANCE_MIN_M,
            distance_max_m=DISTANCE_MAX_M,
        ),
        hours=args.hours,
        speedup=args.speedup,
        autopilot="ardupilot",  # the emulator's setting; the link reads it from HEARTBEAT
        cruise_alt_m=CRUISE_ALT_M,
        connect=urls,
    )


async def main() -> None:
    """Start the copters, run the FC and the agents against them, stop the copters."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vehicles", type=int, default=VEHICLES, help=f"default {VEHICLES}")
    p.add_argument("--hours", type=float, default=HOURS, help=f"sim hours (default {HOURS:g})")
    p.add_argument("--speedup", type=float, default=SPEEDUP, help=f"default {SPEEDUP:g}")
    p.add_argument("--defaults", metavar="copter.parm", help="ArduPilot's copter.parm")
    p.add_argument("--workdir", metavar="DIR", help="keep the instances' files here")
    args = p.parse_args()

    binary = find_arducopter()
    if binary is None:
        print(
            "SKIP: no ArduPilot SITL binary (set ARDUCOPTER=/path/to/arducopter or put "
            "arducopter on PATH; see examples/sitl_ardupilot.md)"
        )
        return
    defaults = find_defaults(binary, args.defaults)
    if defaults is None:
        print(
            f"error: found {binary} but not copter.parm: pass --defaults or set "
            f"ARDUCOPTER_DEFAULTS to ArduPilot's {DEFAULTS_IN_TREE}",
            file=sys.stderr,
        )
        raise SystemExit(2)

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    print(f"starting {args.vehicles} SITL copters ({binary}, {defaults}) ...", flush=True)
    with contextlib.ExitStack() as files:
        workdir = args.workdir or files.enter_context(tempfile.TemporaryDirectory(prefix="sitl-"))
        fleet = sitl_fleet(binary, defaults, args.vehicles, args.speedup, Path(workdir))
        async with fleet as urls:
            print(f"flying for {args.hours:g} sim h at {args.speedup:g}x ...", flush=True)
            budget_s = args.hours * 3600.0 / args.speedup + 240.0  # + boot, landing, margins
            metrics = await asyncio.wait_for(run_live(_config(args, urls), stop=stop), budget_s)
    print(_summary(metrics))


if __name__ == "__main__":
    asyncio.run(main())
