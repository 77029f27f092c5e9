"""Memory limits: ``$SYNXRAY_MEMORY_LIMIT`` and the estimate-then-refuse rule every allocation from user numbers follows.

The rule (one place for every reader, CLI command and the server): estimate the
bytes a step will allocate from the numbers a user or a file header gives,
compare them with :func:`memory_limit` and refuse with one line
(:func:`check_memory`) before allocating anything.
"""

from __future__ import annotations

import math
import os

__all__ = ["memory_limit", "format_bytes", "check_memory", "check_claimed_size"]


def _env_number(name: str, what: str, *, zero_ok: bool):
    """A finite number from ``$name`` (``None`` when unset or blank); anything else is one clear error."""
    env = os.environ.get(name, "").strip()
    if not env:
        return None
    try:
        value = float(env)
    except ValueError:
        value = float("nan")
    # non-finite values are refused: inf used to overflow int() with a traceback
    if not (math.isfinite(value) and (value >= 0 if zero_ok else value > 0)):
        raise ValueError(f"${name} must be {what}, got {env!r}")
    return value


def memory_limit() -> int:
    """Bytes a projector may allocate: ``$SYNXRAY_MEMORY_LIMIT`` (bytes) or half of physical memory."""
    value = _env_number("SYNXRAY_MEMORY_LIMIT", "a number of bytes > 0 (e.g. 8e9)", zero_ok=False)
    if value is not None:
        return max(1, int(value))
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2
    except (ValueError, OSError, AttributeError):
        return 8 * 2**30


def format_bytes(b) -> str:
    """``b`` bytes for a message: ``"512 bytes"`` below a KiB, then KiB, MiB, GiB, TiB, PiB (one decimal)."""
    b = float(b)
    if not math.isfinite(b):
        return "an unbounded amount"
    if b < 1024:
        return f"{int(b)} bytes"
    for unit in ("KiB", "MiB", "GiB", "TiB", "PiB"):
        b /= 1024.0
        if b < 1024 or unit == "PiB":
            return f"{b:.1f} {unit}"


def check_memory(need, what: str, fix: str = "use a smaller detector or fewer views") -> None:
    """Refuse (``ValueError``, one line) when ``need`` bytes exceed :func:`memory_limit`.

    ``need`` may be a float (an estimate from huge user numbers): it is compared
    before any integer conversion, so 1e300 bytes is refused, not an overflow.
    """
    limit = memory_limit()
    if not (need <= limit):  # also catches a NaN estimate
        src = (
            "SYNXRAY_MEMORY_LIMIT"
            if os.environ.get("SYNXRAY_MEMORY_LIMIT", "").strip()
            else "half of physical memory; set SYNXRAY_MEMORY_LIMIT in bytes to change it"
        )
        raise ValueError(
            f"{what} needs about {format_bytes(need)}, more than the limit of {format_bytes(limit)} ({src}): {fix}"
        )


def check_claimed_size(path, need_bytes, have_bytes, what: str) -> None:
    """Refuse a file whose header claims more data (``need_bytes``) than the file holds (``have_bytes``).

    The check every reader makes before it allocates from a header: a few
    bytes claiming gigabytes are truncated or crafted, never a volume.
    """
    if not (need_bytes <= have_bytes):
        raise ValueError(
            f"{path}: the header claims {what} ({format_bytes(need_bytes)} of data) but the file holds "
            f"{format_bytes(have_bytes)}; the file is truncated or corrupt"
        )


#: Environment variable: MiB the caches of lut counts may hold (parallel and C-arm projectors).
COUNT_CACHE_ENV = "SYNXRAY_COUNT_CACHE_MB"
COUNT_CACHE_DEFAULT_MB = 256


def count_cache_limit() -> int:
    """Bytes a count cache may hold: ``$SYNXRAY_COUNT_CACHE_MB`` MiB (0 caches nothing), default 256 MiB."""
    mb = _env_number(COUNT_CACHE_ENV, "a size in MiB >= 0 (e.g. 1024; 0 caches nothing)", zero_ok=True)
    return int((COUNT_CACHE_DEFAULT_MB if mb is None else mb) * 2**20)
