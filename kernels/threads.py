"""Run a kernel over partitions on several CPU threads, with a reduction in a fixed order.

Warp's CPU launch runs every kernel thread in one loop on one core, but it
releases the GIL, and so do Numba functions compiled with ``nogil=True``.
So the CPU backends split a view's work into ``P`` fixed partitions (ranges
of absolute slice index), run each partition on its own Python thread into
its own private accumulator, and add the accumulators up in partition order.
The partition bounds depend only on the volume shape and ``P``, never on
timing, so repeated runs give bit-identical results; integer (``fixed``)
sums are identical for every ``P``.

API (also used by the cone-beam kernels)::

    n = resolve_threads(threads)                 # None -> SYNXRAY_THREADS or the CPUs available
    parts = partition(length, n)                 # [(lo, hi), ...] fixed bounds
    results = run_parts(fn, parts)               # fn(p, lo, hi) on n threads, results in part order
    total = reduce_in_order(arrays, out=None)    # ((a0 + a1) + a2) + ... into out

``run_parts`` runs part 0 in the calling thread and the others on a shared
pool, so it can be called from many Python threads at once (several
projectors) without deadlock.  The caller gives every part its own output
arrays; nothing here writes to shared memory.
"""

from __future__ import annotations

import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

__all__ = ["ENV", "resolve_threads", "partition", "run_parts", "reduce_in_order", "cpu_count"]

log = logging.getLogger("synxray.threads")

#: Environment variable that sets the default thread count.
ENV = "SYNXRAY_THREADS"
#: Upper bound on a thread count (more partitions only cost memory).
MAX_THREADS = 256

_pool = None
_pool_lock = threading.Lock()


def cpu_count() -> int:
    """CPUs this process may run on (the affinity mask where the OS has one, else ``os.cpu_count()``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def resolve_threads(threads=None) -> int:
    """Validate a thread count; ``None`` takes ``$SYNXRAY_THREADS``, else :func:`cpu_count`.

    Raises
    ------
    ValueError
        For anything but an integer in ``1..MAX_THREADS`` (also from the
        environment variable, naming it).
    """
    source = "threads"
    if threads is None:
        env = os.environ.get(ENV, "").strip()
        if not env:
            return cpu_count()
        source = f"${ENV}"
        try:
            threads = int(env)
        except ValueError:
            raise ValueError(f"{source} must be an integer in 1..{MAX_THREADS}, got {env!r}") from None
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or not 1 <= threads <= MAX_THREADS:
        raise ValueError(f"{source} must be an integer in 1..{MAX_THREADS} (or None for all CPUs), got {threads!r}")
    return int(threads)


def partition(length: int, parts: int) -> list[tuple[int, int]]:
    """Split ``range(length)`` into at most ``parts`` contiguous, non-empty, fixed ranges."""
    parts = max(1, min(int(parts), int(length)))
    if length <= 0:
        return []
    per = -(-int(length) // parts)
    return [(lo, min(length, lo + per)) for lo in range(0, length, per)]


def _executor() -> ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            # threads are created on demand, up to the bound; pool workers never wait on the pool
            _pool = ThreadPoolExecutor(max_workers=MAX_THREADS, thread_name_prefix="synxray")
        return _pool


def run_parts(fn, parts) -> list:
    """Call ``fn(p, lo, hi)`` for every part ``p = (lo, hi)``, concurrently, and return the results in order.

    Part 0 runs in the calling thread.  An exception in any part is raised
    here after every part has finished (no part keeps writing afterwards).
    """
    parts = list(parts)
    if len(parts) <= 1:
        return [fn(p, lo, hi) for p, (lo, hi) in enumerate(parts)]
    futures = [_executor().submit(fn, p, lo, hi) for p, (lo, hi) in enumerate(parts[1:], 1)]
    first_exc = None
    try:
        first = fn(0, *parts[0])
    except BaseException as exc:  # wait for the others before raising
        first, first_exc = None, exc
    results = [first]
    errors = []
    for f in futures:
        try:
            results.append(f.result())
        except BaseException as exc:
            results.append(None)
            errors.append(exc)
    if first_exc is not None:
        raise first_exc
    if errors:
        raise errors[0]
    return results


def reduce_in_order(arrays, out=None, dtype=None):
    """``((a0 + a1) + a2) + ...`` in part order (NumPy arrays of one shape), into ``out`` if given.

    ``dtype`` is the summation type (default the first array's); the result is
    cast to ``out``'s dtype once, at the end.
    """
    arrays = list(arrays)
    acc = np.array(arrays[0], dtype=dtype or arrays[0].dtype, copy=True)
    for a in arrays[1:]:
        np.add(acc, a, out=acc, casting="unsafe")
    if out is None:
        return acc
    np.copyto(out, acc, casting="unsafe")
    return out
