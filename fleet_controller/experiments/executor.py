"""Running sweep trials: in this process, on a local process pool, or on a Dask cluster.

Every back end calls the same picklable function, :func:`execute`, on the same
:class:`Trial` objects and hands the outcomes back to the parent process, which alone
writes files. Workers therefore need the package installed but no access to the sweep
directory (except to read the policy files a chained trial starts from).
"""

from __future__ import annotations

import multiprocessing
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TextIO

from fleet_controller.core.config import SimConfig
from fleet_controller.experiments.records import SCHEMA_VERSION, flatten_config, metric_columns
from fleet_controller.sim import Simulation
from fleet_controller.sim.region import run_region

__all__ = ["Outcome", "Progress", "Trial", "execute", "run_dask", "run_local"]


@dataclass(frozen=True, slots=True)
class Trial:
    """One trial of a sweep: its identity, its configuration and what to keep."""

    key: str
    phase: str
    run: int
    config: SimConfig
    save_policies: bool = False
    #: SHA-256 of the policy file the trial starts from (``config.policies``), if any.
    policies_sha256: str | None = None
    #: How the record names that file (relative to the sweep directory when inside it).
    policies_label: str | None = None


@dataclass(frozen=True, slots=True)
class Outcome:
    """What a worker sends back: the record row, or the error that stopped the trial."""

    key: str
    row: dict[str, Any] | None
    policies: dict[str, Any] | None = None
    error: str | None = None


def execute(trial: Trial) -> Outcome:
    """Run one trial and build its record row (never raises: errors come back as text)."""
    try:
        cpu0 = time.thread_time()
        cfg = trial.config
        result = Simulation(cfg).run() if cfg.fcs is None else run_region(cfg)
        cpu = time.thread_time() - cpu0
        m = result.metrics
        row: dict[str, Any] = {"trial_key": trial.key, "phase": trial.phase, "run": trial.run}
        row.update(flatten_config(m["config"]))
        row["policies"] = trial.policies_label
        row.update(metric_columns(m))
        row.update(
            policies_sha256=trial.policies_sha256,
            policies_file=None,
            schema_version=SCHEMA_VERSION,
            wall_s=float(m["wall_s"]),
            cpu_s=float(cpu),
        )
        pol = result.fleet_policies().to_dict() if trial.save_policies else None
        return Outcome(trial.key, row, pol)
    except Exception as exc:  # reported per trial; the sweep goes on
        tb = traceback.format_exception_only(type(exc), exc)
        return Outcome(trial.key, None, error="".join(tb).strip())


# -- back ends ---------------------------------------------------------------------------


def run_inline(trials: Sequence[Trial]) -> Iterator[Outcome]:
    """Run the trials one after the other in this process."""
    for t in trials:
        yield execute(t)


def _ignore_sigint() -> None:
    # Ctrl-C reaches the whole process group; only the parent reacts (and stops the pool).
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_local(trials: Sequence[Trial], workers: int) -> Iterator[Outcome]:
    """Run the trials on ``workers`` fresh (spawned) processes, yielding as they finish."""
    if workers <= 1:
        yield from run_inline(trials)
        return
    ctx = multiprocessing.get_context("spawn")
    pool = ctx.Pool(processes=min(workers, len(trials)) or 1, initializer=_ignore_sigint)
    try:
        yield from pool.imap_unordered(execute, trials, chunksize=1)
        pool.close()
    finally:
        pool.terminate()  # on an interrupt: do not wait for the running trials
        pool.join()


def run_dask(trials: Sequence[Trial], address: str) -> Iterator[Outcome]:
    """Submit the trials to the Dask scheduler at ``address``, yielding as they finish."""
    from distributed import Client, as_completed

    try:
        client = Client(address, timeout="20s")
    except OSError as exc:
        raise ValueError(f"cannot reach Dask scheduler {address!r}: {exc}") from exc
    futures = []
    try:
        futures = [client.submit(execute, t, key=f"fleet-trial-{t.key}") for t in trials]
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        client.cancel(futures)
        client.close()


# -- progress ----------------------------------------------------------------------------


class Progress:
    """A progress bar with an ETA on a terminal; periodic plain lines otherwise.

    ``done`` counts trials finished in this invocation; ``skipped`` ones found on disk
    count towards the bar but not towards the rate behind the ETA.
    """

    def __init__(
        self,
        total: int,
        skipped: int,
        *,
        enabled: bool = True,
        stream: TextIO | None = None,
        label: str = "sweep",
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total, self.skipped, self.done, self.failed = total, skipped, 0, 0
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.label = label
        self._clock = clock
        self._t0 = clock()
        self._last_line = -1e9
        self._rich: Any = None
        self._task: Any = None
        if enabled and self.stream.isatty():
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )
            from rich.progress import Progress as RichProgress

            self._rich = RichProgress(
                TextColumn("[bold]{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn("elapsed"),
                TimeElapsedColumn(),
                TextColumn("ETA"),
                TimeRemainingColumn(),
                console=Console(file=self.stream),
                transient=False,
            )
            self._rich.start()
            self._task = self._rich.add_task(label, total=total, completed=skipped)

    def eta_s(self) -> float | None:
        """Seconds left at the rate of this invocation so far (``None`` before a trial)."""
        if self.done == 0:
            return None
        rate = self.done / max(self._clock() - self._t0, 1e-9)
        return (self.total - self.skipped - self.done) / rate

    def advance(self, ok: bool = True) -> None:
        """One more trial finished (``ok=False``: it failed)."""
        self.done += 1
        self.failed += not ok
        if not self.enabled:
            return
        if self._rich is not None:
            self._rich.update(self._task, advance=1)
            return
        now = self._clock()
        finished = self.skipped + self.done == self.total
        if finished or now - self._last_line >= 5.0:
            self._last_line = now
            eta = self.eta_s()
            eta_txt = "-" if eta is None else _hms(eta)
            print(
                f"{self.label}: {self.skipped + self.done}/{self.total} trials "
                f"({self.failed} failed), elapsed {_hms(now - self._t0)}, ETA {eta_txt}",
                file=self.stream,
                flush=True,
            )

    def close(self) -> None:
        """Stop the live display."""
        if self._rich is not None:
            self._rich.stop()
            self._rich = None


def _hms(s: float) -> str:
    s = round(s)
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"
