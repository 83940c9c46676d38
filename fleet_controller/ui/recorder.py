"""Records a running ``fleet run`` as JSON lines for ``fleet report`` and ``fleet replay``.

The record's format and readers are in :mod:`fleet_controller.experiments.run_report`;
this module only observes a live run (as the dashboard does) and writes it.

With several FCs (``fleet run --fcs N``) each FC's run is attached as it opens
(:meth:`RunRecorder.attach_fc`) and every line of an FC carries its ``fc``. UAV ids in the
record are the region's, as in its ``--json`` record (FC ``j``'s UAV ``i`` is
``j * uavs + i``), with ``fc_uav_id`` the UAV's own number at its FC; order ids are each
FC's own (``fc`` and ``order_id`` name an order). The ``meta`` line lists every FC
(``fcs``: position, fleet, first UAV id, ``wall_epoch_s`` of its own operation period)
and comes first: the lines of FCs that open before the last one wait until it is known.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from fleet_controller.core.scenario import fleet_soh
from fleet_controller.experiments.run_report import FORMAT, Simplifier
from fleet_controller.ui.fcs import fc_home, uav_base

if TYPE_CHECKING:
    from fleet_controller.runtime.live import LiveConfig, LiveRun

__all__ = ["RunRecorder"]

log = logging.getLogger(__name__)


def _num(v: float, nd: int = 3) -> float | None:
    return round(float(v), nd) if v is not None and math.isfinite(v) else None


class RunRecorder:
    """Writes a running ``fleet run``'s events and SoC samples as JSON lines.

    ``attach(run)`` (from ``run_live(on_start=...)``, inside the event loop) subscribes to
    the run's bus at once, so no message from slot 0 on is missed, and starts one task
    that reads the bus (awards, reports, statuses), every vehicle's battery samples and
    the FC's new orders. It only reads. ``close(metrics)`` stops it and writes the
    summary line.
    """

    def __init__(
        self, path: str | Path, *, soc_tol_percent: float = 0.2, order_poll_s: float = 0.25
    ) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f: IO[str] | None = self.path.open("w")
        except OSError as exc:
            raise ValueError(f"--record {str(path)!r}: cannot write: {exc.strerror}") from None
        self.soc_tol_percent = soc_tol_percent
        self.order_poll_s = order_poll_s
        self.lines = 0
        self._task: asyncio.Task[None] | None = None
        self._run: LiveRun | None = None
        self._soc: dict[int, Simplifier] = {}
        self._state: dict[int, str] = {}
        #: several FCs: a recorder per FC (writing here), the lines waiting for the meta
        self._parts: dict[int, _FcPart] = {}
        self._waiting: list[dict[str, Any]] | None = None
        self._region: LiveConfig | None = None

    def write(self, obj: dict[str, Any]) -> None:
        """Write one line (no-op once closed)."""
        if self._f is None:
            return
        if self._waiting is not None and obj.get("type") != "meta":
            self._waiting.append(obj)
            return
        self._f.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self.lines += 1

    def attach_fc(self, j: int, run: LiveRun, region: LiveConfig) -> None:
        """Start recording FC ``j`` of the region ``region`` (inside the event loop, as
        soon as it runs). The meta line is written once every FC is attached."""
        if self._run is not None:
            raise ValueError("attach_fc: this recorder already records one FC's run")
        if j in self._parts:
            raise ValueError(f"attach_fc: FC {j} is already recorded")
        if self._region is None:
            self._region = region
            self._waiting = []
        part = _FcPart(self, j, uav_base(j, region.sim.uavs))
        self._parts[j] = part
        part.follow(run)
        if len(self._parts) == region.sim.n_fcs:
            self._region_meta()

    def _region_meta(self) -> None:
        """The region's meta line (the FCs attached so far), then the lines that waited."""
        region = self._region
        if region is None or self._waiting is None:
            return
        fcs, homes, sysids, soh = [], [], [], []
        epoch = None
        for j, part in sorted(self._parts.items()):
            run = part._run
            assert run is not None and run.clock is not None
            home = fc_home(run)
            wall_epoch = time.time() - run.clock.now() / run.clock.speedup
            epoch = wall_epoch if epoch is None else epoch
            fcs.append(
                {
                    "fc": j,
                    "home": None if home is None else list(home),
                    "uavs": len(run.agents),
                    "first_uav_id": part.uav_base,
                    "wall_epoch_s": wall_epoch,
                }
            )
            homes += [list(s.vehicle.home) for s in run.agents]
            sysids += [getattr(s.vehicle, "sysid", None) for s in run.agents]
            soh += [float(v) for v in fleet_soh(run.config.sim)]
        waiting, self._waiting = self._waiting, None
        self.write(
            {
                "type": "meta",
                "format": FORMAT,
                "source": "fleet run",
                "uavs": len(homes),
                "horizon_s": region.horizon_s,
                "speedup": region.speedup,
                "wall_epoch_s": epoch,
                "home": fcs[0]["home"] if fcs else None,
                "homes": homes,
                "sysids": sysids,
                "soh": soh,
                "xi": region.sim.xi,
                "strategy": region.sim.strategy,
                "fcs": fcs,
            }
        )
        for obj in waiting:
            self.write(obj)

    def attach(self, run: LiveRun) -> None:
        """Start recording ``run`` (call inside the running event loop)."""
        assert run.bus is not None and run.clock is not None
        cfg = run.config
        homes = [list(s.vehicle.home) for s in run.agents]
        speedup = run.clock.speedup
        self.write(
            {
                "type": "meta",
                "format": FORMAT,
                "source": "fleet run",
                "uavs": len(run.agents),
                "horizon_s": cfg.horizon_s,
                "speedup": speedup,
                "wall_epoch_s": time.time() - run.clock.now() / speedup,
                "home": homes[0] if homes else None,
                "homes": homes,
                "sysids": [getattr(s.vehicle, "sysid", None) for s in run.agents],
                "soh": [float(v) for v in fleet_soh(cfg.sim)],
                "xi": cfg.sim.xi,
                "strategy": cfg.sim.strategy,
            }
        )
        self.follow(run)

    def follow(self, run: LiveRun) -> None:
        """Record ``run``'s bus, batteries and orders (no meta line; inside the loop)."""
        from fleet_controller.core.messages import Award, DeliveryReport, UavStatus

        assert run.bus is not None and run.clock is not None
        self._run = run
        sub = run.bus.subscribe(Award, DeliveryReport, UavStatus)
        for s in run.agents:
            self._soc[s.uav_id] = Simplifier(self.soc_tol_percent)
            self._state[s.uav_id] = s.agent.state.value
        self._task = asyncio.create_task(self._main(sub), name="fleet[run].recorder")

    def _soc_now(self, uav_id: int) -> float:
        run = self._run
        if run is None or not 0 <= uav_id < len(run.agents):
            return math.nan
        return run.agents[uav_id].soc()

    def _sample(self, uav_id: int, t: float, soc: float, *, flush: bool = False) -> None:
        simp = self._soc.get(uav_id)
        if simp is None or not math.isfinite(soc):
            return
        out = simp.add((t, soc))
        if flush:
            out += simp.flush()
        for pt, v in out:
            self.write({"type": "soc", "t_s": _num(pt), "uav_id": uav_id, "soc_percent": _num(v)})

    def _event(self, t: float, uav_id: int, event: str, order_id: int | None, soc: float) -> None:
        self._sample(uav_id, t, soc, flush=True)
        self.write(
            {
                "type": "event",
                "t_s": _num(t),
                "uav_id": uav_id,
                "event": event,
                "order_id": order_id,
                "soc_percent": _num(soc),
            }
        )

    async def _main(self, sub: Any) -> None:
        run = self._run
        assert run is not None
        async with contextlib.AsyncExitStack() as stack:
            await stack.enter_async_context(sub)
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._bus(sub), name="fleet[run].recorder.bus")
                tg.create_task(self._orders(), name="fleet[run].recorder.orders")
                for s in run.agents:
                    tg.create_task(
                        self._battery(s), name=f"fleet[uav-{s.uav_id:02d}].recorder.battery"
                    )

    async def _bus(self, sub: Any) -> None:
        from fleet_controller.core.messages import Award, DeliveryReport, UavStatus

        run = self._run
        assert run is not None and run.clock is not None
        async for msg in sub:
            try:
                if isinstance(msg, Award):
                    soc = self._soc_now(msg.uav_id)
                    self._event(run.clock.now(), msg.uav_id, "award", msg.order_id, soc)
                elif isinstance(msg, DeliveryReport):
                    oid = msg.order_id if msg.order_id >= 0 else None
                    self._event(msg.time_s, msg.uav_id, msg.outcome, oid, self._soc_now(msg.uav_id))
                elif isinstance(msg, UavStatus):
                    self._on_status(msg)
            except Exception:  # a recorder never stops a run
                log.exception("recorder: cannot record %r", msg)

    def _on_status(self, st: Any) -> None:
        run = self._run
        assert run is not None
        before = self._state.get(st.uav_id)
        self._state[st.uav_id] = st.state
        if before == st.state:
            return
        if st.state == "deliver" and before in ("wait", "prepare"):
            agent = run.agents[st.uav_id].agent if st.uav_id < len(run.agents) else None
            a = None if agent is None else agent.attempt
            t, soc = st.time_s, st.soc_percent
            if a is not None and math.isfinite(a.takeoff_s):
                t, soc = a.takeoff_s, a.soc_takeoff_percent
            self._event(t, st.uav_id, "takeoff", None if a is None else a.order_id, soc)
        elif st.state == "wait" and before == "return":
            self._event(st.time_s, st.uav_id, "landed", None, st.soc_percent)

    async def _battery(self, s: Any) -> None:
        run = self._run
        assert run is not None and run.clock is not None
        async for b in s.vehicle.battery_samples():
            self._sample(s.uav_id, run.clock.now(), b.soc_percent)

    async def _orders(self) -> None:
        run = self._run
        assert run is not None
        seen: set[int] = set()
        while True:
            fc = run.fc
            if fc is not None and len(fc.fc.records) > len(seen):
                for oid, rec in list(fc.fc.records.items()):
                    if oid in seen:
                        continue
                    seen.add(oid)
                    o = rec.order
                    self.write(
                        {
                            "type": "order",
                            "t_s": _num(o.arrival_s),
                            "order_id": oid,
                            "distance_m": _num(o.distance_m, 1),
                            "mass_kg": _num(o.mass_kg, 4),
                            "bearing_deg": _num(o.bearing_deg, 3),
                        }
                    )
            await asyncio.sleep(self.order_poll_s)

    async def stop(self) -> None:
        """Stop recording; write the last SoC points."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        for uid, simp in self._soc.items():
            for pt, v in simp.flush():
                self.write({"type": "soc", "t_s": _num(pt), "uav_id": uid, "soc_percent": _num(v)})

    async def close(self, metrics: dict[str, Any] | None = None) -> None:
        """Stop recording; write the last SoC points and the summary line; close the file."""
        await self.stop()
        for part in self._parts.values():
            await part.stop()
        self._region_meta()  # a region that stopped before every FC opened
        if metrics is not None:
            self.write({"type": "summary", **metrics})
        if self._f is not None:
            self._f.close()
            self._f = None


class _FcPart(RunRecorder):
    """FC ``fc``'s share of a region's :class:`RunRecorder`: its lines, with their
    ``fc`` and the region's UAV ids, go to ``parent``."""

    def __init__(self, parent: RunRecorder, fc: int, base: int) -> None:
        self.path = parent.path
        self._f = None
        self.soc_tol_percent = parent.soc_tol_percent
        self.order_poll_s = parent.order_poll_s
        self.lines = 0
        self._task = None
        self._run = None
        self._soc = {}
        self._state = {}
        self._parts = {}
        self._waiting = None
        self._region = None
        self.parent = parent
        self.fc = fc
        self.uav_base = base

    def write(self, obj: dict[str, Any]) -> None:
        out = {"type": obj["type"], "fc": self.fc}
        for k, v in obj.items():
            if k == "uav_id":
                out["uav_id"] = self.uav_base + int(v)
                out["fc_uav_id"] = int(v)
            elif k != "type":
                out[k] = v
        self.lines += 1
        self.parent.write(out)
