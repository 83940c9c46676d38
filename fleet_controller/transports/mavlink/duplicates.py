"""Two senders speaking as one system id: the one rule the link and the inspector share.

Two cases give it away: HEARTBEATs of one sysid's autopilot from two addresses within a
heartbeat timeout (two emulators or SITLs sending to one port), and its sequence numbers
interleaved (one sender's gaps are small, they are packet loss; two senders' are random).
A tlog has no addresses, so there only the sequence numbers tell.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

__all__ = ["DuplicateWatch"]

_SEQ_WINDOW = 40  # frames looked at for interleaved sequence numbers
_SEQ_JUMP = 16  # a gap this big (mod 256) is not loss on one link
_HEARTBEAT_TIMEOUT_S = 3.0


@dataclass(slots=True)
class _Sender:
    addrs: dict[tuple[str, int], float] = field(default_factory=dict)
    last_seq: int | None = None
    jumps: deque[bool] = field(default_factory=lambda: deque(maxlen=_SEQ_WINDOW))


class DuplicateWatch:
    """Feed it what one sysid's autopilot sends; it says why that sysid has two senders."""

    def __init__(self) -> None:
        self._senders: dict[int, _Sender] = {}

    def _sender(self, sysid: int) -> _Sender:
        s = self._senders.get(sysid)
        if s is None:  # not setdefault: that would build a _Sender per frame
            s = self._senders[sysid] = _Sender()
        return s

    def heartbeat(self, sysid: int, addr: tuple[str, int], now_s: float) -> str | None:
        """A HEARTBEAT of ``sysid``'s autopilot from ``addr`` at ``now_s`` (monotonic)."""
        s = self._sender(sysid)
        horizon = now_s - _HEARTBEAT_TIMEOUT_S
        for other, t in list(s.addrs.items()):
            if t < horizon:
                del s.addrs[other]
        s.addrs[addr] = now_s
        if len(s.addrs) > 1:
            return "HEARTBEATs from " + ", ".join(f"{h}:{p}" for h, p in sorted(s.addrs))
        return None

    def sequence(self, sysid: int, seq: int) -> str | None:
        """The sequence number of a frame of ``sysid``'s autopilot (every frame: cheap)."""
        s = self._sender(sysid)
        why = None
        if s.last_seq is not None:
            gap = (seq - s.last_seq) % 256
            s.jumps.append(_SEQ_JUMP <= gap <= 256 - _SEQ_JUMP)
            if len(s.jumps) == s.jumps.maxlen and sum(s.jumps) > s.jumps.maxlen // 2:
                why = "interleaved sequence numbers"
        s.last_seq = seq
        return why
