"""The process-wide cache of lut counts ``D``, shared by the parallel and the C-arm projectors.

Counts depend on the geometry (and, for the C-arm's closed form, on where a
view has weight), not on the LUT or the brightness, so one entry serves many
renders.  One byte budget, one rule: least recently used out first.
"""

from __future__ import annotations

from synxray._shared.memory import count_cache_limit

__all__ = ["CountCache", "COUNT_CACHE", "array_nbytes"]


def array_nbytes(a) -> int:
    """Bytes held by a numpy or Warp array (Warp's ``capacity``)."""
    n = getattr(a, "nbytes", None)
    return int(n if n is not None else getattr(a, "capacity", 0))


class CountCache:
    """Counts keyed by what they depend on, bounded in bytes, least recently used out first.

    ``max_bytes`` defaults to ``$SYNXRAY_COUNT_CACHE_MB`` MiB, else 256 MiB
    (read at every use, so a bad value fails a render with one line and a
    new value holds from the next render); 0 caches nothing.  The default
    holds the thesis's 637-view parallel grid at 256^2 (167 MB of int32
    counts); a 512^2 grid needs 668 MB.  The parallel projector's keys start with its shape
    tuple; the C-arm's with the string ``"carm"``.

    Attributes
    ----------
    hits, misses : int
        Lookups that found / did not find their key since the last :meth:`clear`.
    """

    def __init__(self, max_bytes=None):
        self._max_bytes = max_bytes
        self._items: dict = {}
        self._bytes = 0
        self.hits = 0
        self.misses = 0

    @property
    def max_bytes(self) -> int:
        """The byte budget."""
        return count_cache_limit() if self._max_bytes is None else self._max_bytes

    @max_bytes.setter
    def max_bytes(self, value):
        self._max_bytes = None if value is None else int(value)
        self._evict()

    @property
    def nbytes(self) -> int:
        """Bytes held now."""
        return self._bytes

    def __len__(self):
        return len(self._items)

    def keys(self) -> list:
        """The keys held, least recently used first."""
        return list(self._items)

    def get(self, key):
        """The entry of ``key`` (now the most recent), or None."""
        item = self._items.pop(key, None)
        if item is None:
            self.misses += 1
            return None
        self._items[key] = item
        self.hits += 1
        return item[0]

    def put(self, key, arr, nbytes=None) -> bool:
        """Keep ``arr`` under ``key``; False when it is larger than the whole budget (nothing kept)."""
        nbytes = array_nbytes(arr) if nbytes is None else int(nbytes)
        if nbytes > self.max_bytes:
            return False
        old = self._items.pop(key, None)
        if old is not None:
            self._bytes -= old[1]
        self._items[key] = (arr, nbytes)
        self._bytes += nbytes
        self._evict()
        return True

    def get_or_make(self, key, make):
        """The entry of ``key``, made by ``make()`` and kept when missing."""
        arr = self.get(key)
        if arr is None:
            arr = make()
            self.put(key, arr)
        return arr

    def _evict(self):
        while self._items and self._bytes > self.max_bytes:
            _, nb = self._items.pop(next(iter(self._items)))
            self._bytes -= nb

    def clear(self, where=None) -> None:
        """Forget every entry, or those whose key satisfies ``where(key)`` (the counters are reset either way)."""
        if where is None:
            self._items.clear()
            self._bytes = 0
        else:
            for k in [k for k in self._items if where(k)]:
                self._bytes -= self._items.pop(k)[1]
        self.hits = self.misses = 0


#: The one count cache of the process.
COUNT_CACHE = CountCache()
