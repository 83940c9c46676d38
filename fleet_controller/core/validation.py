"""One validation helper for every value that comes from outside: the network, files, flags.

Each ``check_*`` function returns the value in its canonical type or raises ``ValueError``
with a message that names the field and the bad value (its ``repr`` cut to
:data:`REPR_CHARS` characters, so a 5 MB string never reaches a log line). The rules are
the same everywhere:

- booleans are never numbers, and integers are never booleans;
- an integer is accepted where a float is wanted (and converted), but only after it was
  compared with the bounds: a 400-digit integer is refused, it never overflows a float;
- NaN and infinities are refused unless the field says "not measured" is allowed;
- text must be a ``str`` of bounded length that UTF-8 can encode (no lone surrogates
  such as ``"\\ud800"``, which SQLite and every log file refuse).

:func:`loads_json` parses JSON with a bounded size and nesting depth, checked *before*
the parser sees the text (100,000 nested brackets are refused, they never raise
``RecursionError``), with bounded integer literals and without duplicate keys. Its errors
are :class:`BadInput`, a ``ValueError`` with a short ``code`` for counting.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Mapping
from enum import Enum
from typing import Any, Final, TypeVar

__all__ = [
    "MAX_INT_DIGITS",
    "MAX_JSON_DEPTH",
    "MAX_PAYLOAD_BYTES",
    "REPR_CHARS",
    "BadInput",
    "check_bool",
    "check_enum",
    "check_int",
    "check_number",
    "check_text",
    "clean_text",
    "json_depth",
    "loads_json",
    "log_worthy",
    "short_repr",
    "value_depth",
]

#: Largest JSON payload (bytes) read from the bus or an orders file line.
MAX_PAYLOAD_BYTES: Final = 8192
#: Deepest nesting of JSON arrays/objects read (messages are flat; 8 leaves room).
MAX_JSON_DEPTH: Final = 8
#: Longest integer literal (digits) the JSON reader converts.
MAX_INT_DIGITS: Final = 24
#: Longest ``repr`` of a bad value quoted in an error message.
REPR_CHARS: Final = 80

E = TypeVar("E", bound=Enum)


class BadInput(ValueError):
    """Input that cannot be read at all; ``code`` says why in one word (for counters).

    Codes: ``too_large``, ``not_utf8``, ``too_deep``, ``not_json``.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


def short_repr(value: Any, limit: int = REPR_CHARS) -> str:
    """``repr(value)``, cut to ``limit`` characters (and never an error)."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) > 10**40:
        return f"<an integer of {len(str(abs(value)))} digits>"
    try:
        text = repr(value)
    except Exception:  # a hostile __repr__ must not break the error message
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def check_int(name: str, value: Any, *, lo: int = 0, hi: int = 2**31 - 1) -> int:
    """An integer (not a bool) in ``[lo, hi]``."""
    if type(value) is not int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{name} must be an integer, got {short_repr(value)}")
        value = int(value)  # an int subclass (e.g. IntEnum): its plain value
    if value < lo:
        raise ValueError(f"{name} must be >= {lo}, got {short_repr(value)}")
    if value > hi:
        raise ValueError(f"{name} must be <= {hi}, got {short_repr(value)}")
    return value


def check_number(
    name: str,
    value: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    nan_ok: bool = False,
) -> float:
    """A finite number in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``), as a float.

    With ``nan_ok`` NaN means "not measured" and is returned as is; infinities never pass.
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {short_repr(value)}")
    if isinstance(value, float):
        if value != value:  # NaN
            if nan_ok:
                return math.nan
            raise ValueError(f"{name} must be finite, got {value!r}")
        if value in (math.inf, -math.inf):
            raise ValueError(f"{name} must be finite, got {value!r}")
    # ints are compared before conversion: 10**400 is refused here, never overflows
    if lo is not None:
        if lo_open and not value > lo:
            raise ValueError(f"{name} must be > {lo:g}, got {short_repr(value)}")
        if not lo_open and not value >= lo:
            raise ValueError(f"{name} must be >= {lo:g}, got {short_repr(value)}")
    if hi is not None and not value <= hi:
        raise ValueError(f"{name} must be <= {hi:g}, got {short_repr(value)}")
    if not isinstance(value, float):
        try:
            value = float(value)
        except OverflowError:
            raise ValueError(f"{name} is too large, got {short_repr(value)}") from None
    return value


def check_bool(name: str, value: Any) -> bool:
    """``True`` or ``False`` (not 0, 1 or "true")."""
    if value is not True and value is not False:
        raise ValueError(f"{name} must be true or false, got {short_repr(value)}")
    return value


def check_text(name: str, value: Any, *, max_chars: int) -> str:
    """A ``str`` of at most ``max_chars`` characters that UTF-8 can encode."""
    if not isinstance(value, str):
        raise ValueError(f"{name} must be a string, got {short_repr(value)}")
    if len(value) > max_chars:
        raise ValueError(f"{name} must be at most {max_chars} characters, got {len(value)}")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError(
            f"{name} must be valid Unicode text (no lone surrogates), got {short_repr(value)}"
        ) from None
    return str(value)


def clean_text(value: Any, *, max_chars: int) -> str:
    """Free text made safe: lone surrogates escaped, cut to ``max_chars`` (never an error)."""
    text = value if isinstance(value, str) else short_repr(value)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        text = text.encode("utf-8", "backslashreplace").decode("utf-8")
    return str(text) if len(text) <= max_chars else text[: max_chars - 3] + "..."


def check_enum(name: str, value: Any, kind: type[E]) -> E:
    """A member of the enum ``kind``, given as the member or its value."""
    if isinstance(value, kind):
        return value
    if isinstance(value, str):
        try:
            return kind(value)
        except ValueError:
            pass
    allowed = sorted(str(m.value) for m in kind)  # type: ignore[attr-defined]
    raise ValueError(f"{name} must be one of {allowed}, got {short_repr(value)}")


def log_worthy(count: int) -> bool:
    """True for the 1st, 10th, 100th, ... occurrence: a rate limit for logs without a clock."""
    digits = str(count)
    return count > 0 and digits[0] == "1" and digits.count("0") == len(digits) - 1


# -- JSON -------------------------------------------------------------------------------

_STRUCTURE = re.compile(r'[\[\]{}"\\]')
_CONSTANTS: Final = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


def json_depth(text: str, limit: int = MAX_JSON_DEPTH) -> int:
    """Deepest nesting of arrays/objects in JSON ``text`` (strings skipped), without parsing.

    Raises:
        BadInput: the depth exceeds ``limit`` (``code`` ``too_deep``).
    """
    depth = deepest = 0
    in_string = False
    skip = -1  # index of an escaped character inside a string
    for m in _STRUCTURE.finditer(text):
        i = m.start()
        if i == skip:
            continue
        c = text[i]
        if in_string:
            if c == "\\":
                skip = i + 1
            elif c == '"':
                in_string = False
        elif c == '"':
            in_string = True
        elif c in "[{":
            depth += 1
            if depth > limit:
                raise BadInput("too_deep", f"JSON nested deeper than {limit} levels")
            deepest = max(deepest, depth)
        elif c in "]}":
            depth -= 1
    return deepest


def _bounded_int(literal: str) -> int:
    if len(literal.lstrip("-")) > MAX_INT_DIGITS:
        raise BadInput(
            "not_json", f"not valid JSON: an integer of {len(literal.lstrip('-'))} digits"
        )
    return int(literal)


def _constant(name: str) -> float:
    return _CONSTANTS[name]


def _no_duplicates(pairs: Iterable[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise BadInput("not_json", f"not valid JSON: duplicate key {short_repr(k)}")
        out[k] = v
    return out


def loads_json(
    data: bytes | bytearray | memoryview | str,
    *,
    max_bytes: int = MAX_PAYLOAD_BYTES,
    max_depth: int = MAX_JSON_DEPTH,
) -> Any:
    """Parse JSON from untrusted ``data`` with bounded size, depth and integer length.

    ``NaN`` and ``Infinity`` are read as floats (the field checks refuse them where they
    are not allowed); duplicate keys are an error.

    Raises:
        BadInput: too large, not UTF-8, nested too deep, or not valid JSON.
    """
    if isinstance(data, bytes | bytearray | memoryview):
        if len(data) > max_bytes:
            raise BadInput("too_large", f"payload too large: {len(data)} bytes > {max_bytes}")
        try:
            text = bytes(data).decode("utf-8")
        except UnicodeDecodeError as exc:
            raise BadInput(
                "not_utf8", f"not valid JSON: not UTF-8 text ({exc.reason} at byte {exc.start})"
            ) from None
    elif isinstance(data, str):
        if len(data) > max_bytes or len(data.encode("utf-8", "surrogatepass")) > max_bytes:
            raise BadInput("too_large", f"payload too large: more than {max_bytes} bytes")
        text = data
    else:
        raise BadInput("not_json", f"not valid JSON: a {type(data).__name__}, not text")
    json_depth(text, max_depth)
    try:
        return json.loads(
            text,
            parse_int=_bounded_int,
            parse_constant=_constant,
            object_pairs_hook=_no_duplicates,
        )
    except BadInput:
        raise
    except RecursionError:  # pragma: no cover - json_depth bounds the nesting first
        raise BadInput("too_deep", "JSON nested too deep") from None
    except ValueError as exc:
        msg = exc.msg if isinstance(exc, json.JSONDecodeError) else str(exc)
        raise BadInput("not_json", f"not valid JSON: {short_repr(msg, 120)}") from None


def value_depth(value: Any, limit: int = MAX_JSON_DEPTH, *, max_values: int = 10_000) -> int:
    """Nesting depth of a decoded value such as a dict (iterative: never a RecursionError).

    Raises:
        BadInput: deeper than ``limit`` (``too_deep``) or more than ``max_values`` values in
            all (``too_large``).
    """
    deepest = 0
    stack: list[tuple[Any, int]] = [(value, 0)]
    seen = 0
    while stack:
        v, d = stack.pop()
        if isinstance(v, Mapping | list | tuple):
            seen += len(v)
            if seen > max_values:
                raise BadInput("too_large", f"more than {max_values} values")
            d += 1
            stack.extend((x, d) for x in (v.values() if isinstance(v, Mapping) else v))
        else:
            continue
        if d > limit:
            raise BadInput("too_deep", f"nested deeper than {limit} levels")
        deepest = max(deepest, d)
    return deepest
