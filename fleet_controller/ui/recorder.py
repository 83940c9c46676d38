"""Records a running ``fleet run`` as JSON lines for ``fleet report`` and ``fleet replay``.

The record's format and readers are in :mod:`fleet_controller.experiments.run_report`;
this module only observes a live run (as the dashboard does) and writes it.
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

if TYPE_CHECKING:
    from fleet_controller.runtime.live import LiveRun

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

    def write(self, obj: dict[str, Any]) -> None:
        """Write one line (no-op once closed)."""
        if self._f is None:
            return
        self._f.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self.lines += 1

    def attach(self, run: LiveRun) -> None:
        """Start recording ``run`` (call inside the running event loop)."""
        from fleet_controller.core.messages import Award, DeliveryReport, UavStatus

        assert run.bus is not None and run.clock is not None
        self._run = run
        sub = run.bus.subscribe(Award, DeliveryReport, UavStatus)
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

    async def close(self, metrics: dict[str, Any] | None = None) -> None:
        """Stop recording; write the last SoC points and the summary line; close the file."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        for uid, simp in self._soc.items():
            for pt, v in simp.flush():
                self.write({"type": "soc", "t_s": _num(pt), "uav_id": uid, "soc_percent": _num(v)})
        if metrics is not None:
            self.write({"type": "summary", **metrics})
        if self._f is not None:
            self._f.close()
            self._f = None
