"""A Bus wrapper that delivers at least once, as a real broker may: duplicated, late, reordered.

``FaultyBus(inner, duplicate=0.2, delay=0.2)`` passes every message to ``inner`` but, with
the given probabilities (from its own seeded RNG), publishes a second copy of it and holds
a copy back until up to ``max_overtaken`` later messages have overtaken it (or
``max_delay_s`` wall seconds have passed, so nothing is held for ever). Nothing is lost:
every message arrives at least once. Use it to check that a service's books do not depend
on exactly-once, in-order delivery::

    async with FaultyBus(InProcessBus(), duplicate=0.3, delay=0.3, seed=1) as bus:
        ...
"""

from __future__ import annotations

import asyncio
import random
import time
from types import TracebackType

from fleet_controller.core.messages import InvalidMessage, Message
from fleet_controller.transports.bus import Bus, Subscription

__all__ = ["FaultyBus"]


class FaultyBus:
    """Duplicates, delays and reorders what is published on ``inner`` (never loses it).

    Parameters
    ----------
    inner : Bus
        The bus that really carries the messages (entered and left with this one).
    duplicate : float, default 0.2
        Probability that a message is published twice.
    delay : float, default 0.2
        Probability that a copy is held back (and so overtaken by later messages).
    max_overtaken : int, default 4
        A held copy is released after at most this many later messages.
    max_delay_s : float, default 0.05
        ... or after this many wall seconds, whichever comes first.
    kinds : tuple of message types, optional
        Only these types are disturbed (default: all).
    seed : int, default 0
        The RNG seed: the same seed and traffic give the same faults.
    """

    def __init__(
        self,
        inner: Bus,
        *,
        duplicate: float = 0.2,
        delay: float = 0.2,
        max_overtaken: int = 4,
        max_delay_s: float = 0.05,
        kinds: tuple[type[Message], ...] | None = None,
        seed: int = 0,
    ) -> None:
        for name, p in (("duplicate", duplicate), ("delay", delay)):
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {p!r}")
        self.inner = inner
        self.duplicate = duplicate
        self.delay = delay
        self.max_overtaken = max(1, int(max_overtaken))
        self.max_delay_s = max_delay_s
        self.kinds = kinds
        self._rng = random.Random(seed)
        self._held: list[tuple[Message, int, float]] = []  # message, countdown, release at
        self._flusher: asyncio.Task[None] | None = None
        self.duplicated = 0  #: extra copies published
        self.delayed = 0  #: copies held back
        self.log: list[Message] = []  #: every message as it was published (before faults)

    def __repr__(self) -> str:
        return f"FaultyBus({self.inner!r}, duplicate={self.duplicate}, delay={self.delay})"

    async def __aenter__(self) -> FaultyBus:
        await self.inner.__aenter__()
        self._flusher = asyncio.create_task(self._flush_loop(), name="faulty_bus.flush_loop")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._flusher is not None:
            self._flusher.cancel()
            await asyncio.gather(self._flusher, return_exceptions=True)
        await self._release(everything=True)
        await self.inner.__aexit__(exc_type, exc, tb)

    def subscribe(self, *kinds: type[Message] | type[InvalidMessage]) -> Subscription:
        """A subscription on the inner bus."""
        return self.inner.subscribe(*kinds)

    async def publish(self, msg: Message) -> None:
        """Publish ``msg`` at least once, maybe twice, maybe late."""
        self.log.append(msg)
        disturbed = self.kinds is None or isinstance(msg, self.kinds)
        copies = 1
        if disturbed and self._rng.random() < self.duplicate:
            copies = 2
            self.duplicated += 1
        await self._release()
        for _ in range(copies):
            if disturbed and self._rng.random() < self.delay:
                self.delayed += 1
                countdown = self._rng.randint(1, self.max_overtaken)
                self._held.append((msg, countdown, time.monotonic() + self.max_delay_s))
            else:
                await self.inner.publish(msg)

    async def _release(self, *, everything: bool = False) -> None:
        now = time.monotonic()
        due: list[Message] = []
        keep: list[tuple[Message, int, float]] = []
        for msg, countdown, until in self._held:
            if everything or countdown <= 1 or now >= until:
                due.append(msg)
            else:
                keep.append((msg, countdown - 1, until))
        self._held = keep
        for msg in due:
            await self.inner.publish(msg)

    async def _flush_loop(self) -> None:
        while True:
            await asyncio.sleep(self.max_delay_s / 4)
            if self._held:
                now = time.monotonic()
                due = [h for h in self._held if now >= h[2]]
                if due:
                    self._held = [h for h in self._held if now < h[2]]
                    for msg, _, _ in due:
                        await self.inner.publish(msg)
