"""The Clock seam: every clock passes the conformance suite; the virtual clock autojumps."""

from __future__ import annotations

import asyncio
import logging
import time
from contextlib import AsyncExitStack

import pytest

from fleet_controller.core.config import SimConfig
from fleet_controller.runtime.clock import ClockView, PacedClock, ScaledClock, VirtualClock
from fleet_controller.runtime.live import LiveConfig, run_live
from fleet_controller.sim import fleet_soh
from fleet_controller.testing import FakeVehicle, check_clock


@pytest.mark.parametrize(
    "make",
    [
        lambda: ScaledClock(1.0),
        lambda: ScaledClock(1000.0),
        lambda: ScaledClock(5, time_fn=time.time, offset_s=-3600.0),
        lambda: VirtualClock(),
        lambda: VirtualClock(300.0),
        lambda: VirtualClock(10.0, autojump_threshold_s=0.001),
        lambda: ScaledClock(200.0).since(-50.0),
        lambda: ScaledClock(3.0, offset_s=7.0).since(1e6).since(-2.5),
        lambda: PacedClock(500.0),
        lambda: PacedClock(20.0, max_jump_s=0.5).since(30.0),
    ],
    ids=[
        "scaled-1",
        "scaled-1000",
        "scaled-unix-offset",
        "virtual-1",
        "virtual-300",
        "virtual-io",
        "view",
        "view-of-view",
        "paced",
        "paced-view",
    ],
)
def test_every_clock_passes_the_conformance_suite(make) -> None:
    check_clock(make)


def test_a_view_of_a_virtual_clock_passes_the_suite_on_its_loop() -> None:
    clocks: dict[int, VirtualClock] = {}

    def make() -> ClockView:
        base = VirtualClock(300.0)
        view = base.since(120.0)
        clocks[id(view)] = base
        return view

    check_clock(make, run=lambda view: clocks[id(view)].run)


def test_a_view_is_the_same_clock_read_from_another_epoch() -> None:
    t = [100.0]
    base = ScaledClock(10.0, origin=100.0, time_fn=lambda: t[0])
    view = base.since(40.0)
    assert (base.now(), view.now()) == (0.0, -40.0)
    t[0] = 110.0  # ten wall seconds
    assert (base.now(), view.now()) == (100.0, 60.0)
    assert view.speedup == base.speedup and view.time_fn is base.time_fn
    assert view.wall_delay(70.0) == pytest.approx(1.0)
    view.shift(5.0)  # moves the base: one clock, not a copy
    assert (base.now(), view.now()) == (105.0, 65.0)
    view.offset_s += 5.0  # as the split agent's clock sync does
    assert (base.now(), view.now()) == (110.0, 70.0)
    assert view.since(70.0).now() == 0.0
    for bad in (float("nan"), float("inf"), True, "1"):
        with pytest.raises(ValueError, match="epoch_s"):
            base.since(bad)  # type: ignore[arg-type]


class _EarlyClock(ScaledClock):
    """A broken clock: wakes half way."""

    async def sleep_until(self, t_s: float) -> None:
        await super().sleep_until(self.now() + (t_s - self.now()) / 2)


def test_the_suite_catches_a_clock_that_wakes_early() -> None:
    with pytest.raises(AssertionError, match="sleep_until_reaches_its_time"):
        check_clock(lambda: _EarlyClock(100.0))


def test_bad_speedups_are_refused_naming_the_value() -> None:
    for bad in (0, -1.0, float("nan"), float("inf"), True, "2"):
        with pytest.raises(ValueError, match="speedup"):
            ScaledClock(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="autojump_threshold_s"):
        VirtualClock(autojump_threshold_s=-1)


def test_virtual_time_jumps_straight_to_the_next_timer() -> None:
    clock = VirtualClock(60.0)
    woke: list[float] = []

    async def main() -> None:
        async def later(wall_s: float) -> None:
            await asyncio.sleep(wall_s)
            woke.append(clock.now())

        await asyncio.gather(later(3600.0), later(60.0), clock.sleep_until(7200.0))
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(asyncio.Event().wait(), 10.0)

    clock.run(main())
    # the timers fired at exactly their virtual times (sim = 60 x wall), in order
    assert woke == [3600.0, 216000.0]
    assert clock.now() == 216000.0 + 600.0


async def _fleet_hours(clock: VirtualClock, hours: float) -> dict:
    sim = SimConfig(uavs=4, tau_min=6.0, seed=11, xi=0.55)
    soh = fleet_soh(sim)
    async with AsyncExitStack() as stack:
        vs = [
            await stack.enter_async_context(
                FakeVehicle(uav_id=i, clock=clock, soh=float(soh[i]), energy=sim.energy)
            )
            for i in range(sim.uavs)
        ]
        cfg = LiveConfig(sim=sim, hours=hours, speedup=clock.speedup)
        return await run_live(cfg, vehicles=vs, clock=clock)


def test_a_fleet_flies_hours_on_the_virtual_clock_and_repeats_exactly() -> None:
    runs = []
    for _ in range(2):
        clock = VirtualClock(200.0)
        m = clock.run(_fleet_hours(clock, 2.0))
        runs.append({k: m[k] for k in ("orders", "delivered", "aborted", "lost", "pending")})
        assert m["lost"] == 0 and m["delivered"] > 0
        assert m["sim_hours"] == pytest.approx(2.0, abs=0.01)
    assert runs[0] == runs[1]


def test_a_paced_clock_does_not_count_the_wall_time_its_process_was_behind() -> None:
    t = [0.0]
    clock = PacedClock(100.0, max_jump_s=2.0, origin=0.0, time_fn=lambda: t[0])
    assert clock.beat_wall_s == pytest.approx(0.01)  # half of 2 sim s at 100x
    clock._pacing = True  # as pacing() does, beaten by hand here
    readings = []
    for gap in (0.01, 0.015, 0.5, 0.01, 3.0, 0.019):  # wall seconds between beats
        seen = []
        for part in (0.25, 0.5, 1.0):  # reads on the way to the beat: monotonic, capped
            t[0] = clock._beat_w + gap * part
            seen.append(clock.now())
        assert seen == sorted(seen)
        readings.append(seen[-1])
        clock.beat()
        assert clock.now() == pytest.approx(readings[-1], abs=1e-9)  # a beat moves nothing
    # on-time beats count in full; the two late ones count 2 sim s each, no more
    assert readings == pytest.approx([1.0, 2.5, 4.5, 5.5, 7.5, 9.4])
    assert clock.held_s == pytest.approx(0.5 - 0.02 + 3.0 - 0.02)
    assert clock.late_beats == 2
    clock._pacing = False  # not pacing: a plain ScaledClock from here
    t[0] += 1.0
    assert clock.now() == pytest.approx(9.4 + 100.0)
    assert clock.achieved_speedup == pytest.approx(100.0 * (t[0] - clock.held_s) / t[0])
    for bad in (0, -1.0, float("nan"), True, "2"):
        with pytest.raises(ValueError, match="max_jump_s"):
            PacedClock(10.0, max_jump_s=bad)  # type: ignore[arg-type]


def test_a_stalled_event_loop_moves_a_paced_clock_by_at_most_its_jump() -> None:
    async def main() -> tuple[float, PacedClock]:
        clock = PacedClock(1000.0, max_jump_s=2.0)
        async with clock.pacing():
            await asyncio.sleep(0.05)
            before = clock.now()
            time.sleep(0.3)  # the loop is blocked: 300 sim s at 1000x
            during = clock.now() - before
            await asyncio.sleep(0.05)
            with pytest.raises(RuntimeError, match="already pacing"):
                async with clock.pacing():
                    pass
        return during, clock

    during, clock = asyncio.run(main())
    assert 0.0 <= during <= 2.0 + 1e-9
    assert clock.held_s >= 0.3 - 2 * clock.beat_wall_s
    later = clock.now()
    time.sleep(0.01)
    assert clock.now() - later >= 10.0  # no longer pacing: the wall clock at 1000x


def test_a_paced_run_that_fell_behind_says_by_how_much_and_what_helps(caplog) -> None:
    async def main() -> PacedClock:
        clock = PacedClock(1000.0, max_jump_s=2.0)
        clock.remedy = "try the other core"
        async with clock.pacing():
            await asyncio.sleep(0.01)
            time.sleep(0.2)  # the loop is blocked: most of the run is held back
        return clock

    with caplog.at_level(logging.WARNING, logger="fleet_controller.runtime"):
        clock = asyncio.run(main())
    (warning,) = [r.getMessage() for r in caplog.records if "fell behind" in r.getMessage()]
    assert "not the 1000x asked for" in warning and warning.endswith("; try the other core")
    assert clock.held_s > 0.1
    assert PacedClock(10.0).remedy == "a lower --speedup keeps up"


def test_paced_clocks_sharing_what_they_hold_back_hold_back_together() -> None:
    """Two processes' clocks on one origin and one shared ``held``: what one of them holds
    back, the other does too (it stands still until then: readings never go back)."""
    import multiprocessing

    held = multiprocessing.get_context("spawn").Value("d", 0.0)
    t = [0.0]
    a, b = (PacedClock(10.0, origin=0.0, time_fn=lambda: t[0], shared_held=held) for _ in range(2))
    a._pacing = b._pacing = True

    def beats(until: float, *clocks: PacedClock) -> None:  # every 0.1 s: on time
        while t[0] < until - 1e-9:
            t[0] = round(t[0] + 0.1, 9)
            for c in clocks:
                c.beat()

    beats(0.1, a, b)
    assert a.now() == pytest.approx(1.0) and b.now() == pytest.approx(1.0)
    beats(1.1, b)  # a's process is away for 1 s; b's beats on
    seen_b = b.now()
    assert seen_b == pytest.approx(11.0)
    a.beat()  # a was late by 1 s less its cap (0.2 s at 10x): both hold that back
    assert held.value == pytest.approx(0.8) and a.late_beats == 1 and b.late_beats == 0
    assert a.now() == pytest.approx(3.0)
    assert b.now() == seen_b  # b stands still rather than go back
    beats(1.9, a, b)  # until the shared time has caught up with what b read
    assert a.now() == pytest.approx(11.0) and b.now() == pytest.approx(11.0)
    beats(2.0, a, b)
    assert a.now() == pytest.approx(12.0) and b.now() == pytest.approx(12.0)
    with pytest.raises(ValueError, match="shared_held"):
        PacedClock(10.0, shared_held=0.5)


@pytest.mark.asyncio
async def test_fleet_run_paces_the_embedded_emulator_by_its_max_clock_jump() -> None:
    from fleet_controller.core.errors import ConfigError
    from fleet_controller.runtime.fleet import open_fleet

    sim = SimConfig(uavs=2, tau_min=30.0, seed=1)
    cfg = LiveConfig(sim=sim, hours=0.01, speedup=100.0, max_clock_jump_s=0.5)
    async with open_fleet(cfg) as run:
        base = run.clock.base  # type: ignore[union-attr]
        assert isinstance(base, PacedClock) and base.max_jump_s == 0.5
        assert base._pacing
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ConfigError, match="max_clock_jump_s"):
            LiveConfig(sim=sim, max_clock_jump_s=bad)
