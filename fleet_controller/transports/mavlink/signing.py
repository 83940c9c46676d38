"""MAVLink 2 signing: keys from files and outgoing timestamps that never go back.

The key file (``--signing-key-file PATH``) holds one of:

- exactly 32 bytes: the raw key;
- 64 hexadecimal digits (surrounding whitespace ignored): the key in hex;
- anything else: a passphrase (UTF-8, surrounding whitespace stripped), and the key is
  its SHA-256 digest, as MAVProxy's ``signing setup PASSPHRASE`` makes it.

Keys never come from the command line (``ps`` shows argv) and are never logged.

Outgoing signing timestamps (10 us units since 2015-01-01) must increase for as long as
the key is in use, or a receiver takes a frame for a replay; and a frame captured today
must not be accepted after a restart. :class:`SigningTimestamps` hands out timestamps that
are strictly increasing, never behind the wall clock, and persisted: the state file holds a
high-water mark (a minute ahead of the last timestamp used, rewritten atomically about once
a minute), so after a crash and restart every new frame is newer than any frame sent before.
This module needs no pymavlink.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import stat
import string
import tempfile
import time
from pathlib import Path
from typing import ClassVar

from fleet_controller.core.errors import ConfigError

__all__ = [
    "SIGNING_EPOCH_S",
    "TICKS_PER_S",
    "SigningTimestamps",
    "load_signing_key",
    "signing_state_path",
    "wall_ticks",
]

log = logging.getLogger("fleet_controller.transports.mavlink.signing")

SIGNING_EPOCH_S = 1420070400  # 2015-01-01 00:00 UTC
TICKS_PER_S = 100_000  # signing timestamps count 10 us
_RESERVE_TICKS = 60 * TICKS_PER_S
_MAX_KEY_FILE_BYTES = 4096


def wall_ticks() -> int:
    """The wall clock as a MAVLink 2 signing timestamp."""
    return int((time.time() - SIGNING_EPOCH_S) * TICKS_PER_S)


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte key in ``path`` (raw, hex or passphrase: see the module docstring).

    Raises ConfigError naming the file (never its content) when it cannot be read or is
    empty. Warns when the file is readable by group or others.
    """
    p = Path(path)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"signing key file {str(p)!r} is not a regular file")
        if st.st_size > _MAX_KEY_FILE_BYTES:
            raise ConfigError(
                f"signing key file {str(p)!r} is {st.st_size} bytes; expected 32 raw bytes, "
                "64 hex digits or a passphrase"
            )
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"cannot read signing key file {str(p)!r}: {exc.strerror}") from None
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("signing key file %s is readable by others (chmod 600 it)", p)
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64 and all(chr(c) in string.hexdigits for c in text):
        return bytes.fromhex(text.decode("ascii"))
    if not text:
        raise ConfigError(f"signing key file {str(p)!r} is empty")
    return hashlib.sha256(text).digest()


def signing_state_path(key_file: str | os.PathLike[str], state_dir: str | None = None) -> str:
    """Where the outgoing-timestamp state of a key lives.

    ``STATE_DIR/mavlink-signing.ts`` when a state directory is given, else next to the key
    file (``KEY_FILE.ts``).
    """
    if state_dir:
        return str(Path(state_dir) / "mavlink-signing.ts")
    return f"{os.fspath(key_file)}.ts"


class SigningTimestamps:
    """Strictly increasing outgoing signing timestamps, never behind the wall clock.

    Parameters
    ----------
    path : str or None
        State file (a decimal high-water mark). None keeps no state: the wall clock alone
        guarantees the order, unless it is stepped back.

    One instance per state file and process is shared by every link (see :meth:`shared`).
    """

    _shared: ClassVar[dict[str, SigningTimestamps]] = {}

    def __init__(self, path: str | None = None) -> None:
        self.path = path
        self._last = 0
        self._reserved = 0
        self._persist_failed = False
        if path is not None:
            stored = self._read()
            self._last = stored
            self._reserved = stored

    @classmethod
    def shared(cls, path: str | None) -> SigningTimestamps:
        """The process-wide instance for ``path`` (a fresh one for None)."""
        if path is None:
            return cls(None)
        key = os.path.abspath(path)
        inst = cls._shared.get(key)
        if inst is None:
            inst = cls._shared[key] = cls(path)
        return inst

    def _read(self) -> int:
        assert self.path is not None
        try:
            text = Path(self.path).read_text().strip()
        except FileNotFoundError:
            return 0
        except OSError as exc:
            raise ConfigError(f"cannot read signing state {self.path!r}: {exc.strerror}") from None
        if not text.isdigit() or len(text) > 20:
            raise ConfigError(
                f"signing state {self.path!r} must hold one decimal timestamp; delete it to "
                "start from the wall clock"
            )
        return int(text)

    def current(self) -> int:
        """The timestamp the next frame gets (not yet used)."""
        now = wall_ticks()
        return now if now > self._last else self._last + 1

    def used(self, value: int) -> None:
        """Record that ``value`` went out (persisting a new high-water mark if needed)."""
        if value > self._last:
            self._last = value
        if self.path is not None and self._last >= self._reserved:
            self._reserve(self._last + _RESERVE_TICKS)

    def _reserve(self, mark: int) -> None:
        assert self.path is not None
        target = Path(self.path)
        try:
            with contextlib.suppress(ConfigError):
                mark = max(mark, self._read())  # another process may hold a later mark
            fd, tmp = tempfile.mkstemp(dir=target.parent or ".", prefix=target.name + ".")
            try:
                with os.fdopen(fd, "w") as f:
                    f.write(f"{mark}\n")
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, target)
            except BaseException:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
                raise
        except OSError as exc:
            if not self._persist_failed:
                log.warning(
                    "cannot persist the signing timestamp to %s (%s): a restart after the "
                    "wall clock is stepped back could accept replays",
                    self.path,
                    exc.strerror,
                )
                self._persist_failed = True
            self._reserved = mark
            return
        self._reserved = mark
