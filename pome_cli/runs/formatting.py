"""How numbers are written for people and for CSV files: the one place that formats them."""

from __future__ import annotations

import math
from typing import Any

MISSING = "—"


def _known(x: float | None) -> bool:
    return x is not None and math.isfinite(x)


def number(x: float | None, digits: int = 1, *, missing: str = MISSING) -> str:
    """``1234.56`` → ``"1,234.6"`` (thousands separated, ``digits`` decimals); ``missing`` for
    ``None``, NaN or ±inf."""
    return f"{x:,.{digits}f}" if _known(x) else missing


def integer(n: float) -> str:
    """``1234567`` → ``"1,234,567"``."""
    return f"{int(n):,}"


def duration(seconds: float | None) -> str:
    """A rough duration: ``3725`` → ``"1h 02m"``, ``75`` → ``"1m 15s"``; ``"—"`` if unknown."""
    if not _known(seconds) or seconds < 0:
        return MISSING
    s = round(seconds)
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m {s % 60:02d}s"
    if s < 86400:
        return f"{s // 3600}h {s % 3600 // 60:02d}m"
    return f"{s // 86400}d {s % 86400 // 3600:02d}h"


def clock(seconds: float | None) -> str:
    """A duration as a clock: ``12:09:07``, ``2d 03:00:00`` over a day; ``"—"`` if unknown."""
    if not _known(seconds) or seconds < 0:
        return MISSING
    days, rest = divmod(round(seconds), 86_400)
    hours, rest = divmod(rest, 3_600)
    minutes, secs = divmod(rest, 60)
    text = f"{hours:02d}:{minutes:02d}:{secs:02d}"
    return f"{days}d {text}" if days else text


def eta(steps_left: float, steps_per_second: float | None) -> str:
    """The time ``steps_left`` take at ``steps_per_second``, as a :func:`clock`; ``"—"`` when
    the rate is unknown or not positive (the ETA of ``pome run``'s bar and of its lines)."""
    if not _known(steps_per_second) or steps_per_second <= 0:
        return MISSING
    return clock(max(steps_left, 0) / steps_per_second)


def progress(done: float, total: float) -> str:
    """``done/total`` with thousands separated: ``1024, 10_000`` → ``"1,024/10,000"``."""
    return f"{integer(done)}/{integer(total)}"


def percent(x: float | None) -> str:
    """A signed percentage: ``12.34`` → ``"+12.3%"``; ``"—"`` if unknown."""
    return f"{x:+.1f}%" if _known(x) else MISSING


def exact(value: Any, *, missing: str | None = None) -> str:
    """A CSV cell that reads back to the same value: floats by ``repr`` (NaN as ``nan``).

    With ``missing``, a float that is NaN or ±inf (or ``None``) is written as ``missing``."""
    if missing is not None and (value is None or (isinstance(value, float) and not _known(value))):
        return missing
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return str(value)
