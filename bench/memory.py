"""Memory one render allocates above the resident volume, per backend, thread count and count-cache state.

Run: ``python bench/memory.py [size]`` (default 512).

Accounting that cannot hide reuse (issue 10 item 7):

- NumPy allocations (the Numba backend's private sums, reductions, outputs)
  are traced with ``tracemalloc``: peak traced bytes during the render, above
  the bytes traced before it.  NumPy reports its data buffers to tracemalloc.
- Warp arrays are not allocated through Python's allocator, so every
  ``wp.zeros`` / ``wp.empty`` / ``wp.clone`` made during the render is counted
  by its own byte size (``capacity``), whether or not the allocator reuses memory.

The private partial sums grow linearly with the thread count: one float64 S and
one int32 D per thread for the default nearest mode (12 bytes per detector bin
per thread), 16 bytes per bin per thread for bilinear / supersampled / fixed.
The volume is not copied on the CPU (both backends read the caller's array).
"""

import sys
import tracemalloc

import synxray
from synxray.kernels import project_warp
from synxray.parallel.projector import COUNT_CACHE

MiB = 2**20


class _WarpBytes:
    """Counts the bytes of every Warp array created while active."""

    def __init__(self):
        self.total = 0
        self._saved = {}

    def __enter__(self):
        wp = project_warp.wp
        for name in ("zeros", "empty", "clone", "empty_like", "zeros_like"):
            real = getattr(wp, name)
            self._saved[name] = real

            def counted(*a, _real=real, **k):
                arr = _real(*a, **k)
                self.total += arr.capacity
                return arr

            setattr(wp, name, counted)
        return self

    def __exit__(self, *exc):
        for name, real in self._saved.items():
            setattr(project_warp.wp, name, real)


def measure(vol, backend, threads, counts, splat="nearest"):
    COUNT_CACHE.clear()
    proj = synxray.Projector(
        vol, backend=backend, device="cpu", threads=threads, cache_counts=counts == "cached", splat=splat
    )
    proj.render((20.0, -10.0))  # compiles, fills the count cache
    if counts == "cached":
        proj.render((20.0, -10.0))  # finds the per-line extents (kept with the projector)
    tracemalloc.start()
    tracemalloc.reset_peak()
    base, _ = tracemalloc.get_traced_memory()
    with _WarpBytes() as wb:
        img = proj.render((20.0, -10.0))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    H, W = proj.detector_shape
    per_bin = 12 if splat == "nearest" else 16
    return {
        "numpy_peak": peak - base,
        "warp_arrays": wb.total,
        "private_formula": threads * H * W * per_bin,
        "output": img.numel() * 4,
    }


def main(size=512):
    vol = synxray.head_phantom(size)
    print(f"volume {size}^3: {vol.nbytes / MiB:.0f} MiB, read in place (no copy); detector {size}x{size}")
    print(
        "| backend | splat | threads | counts | NumPy peak (MiB, tracemalloc) | Warp arrays made (MiB) | "
        "private sums, formula (MiB) |"
    )
    print("|---|---|---:|---|---:|---:|---:|")
    for backend in ("numba", "warp"):
        for splat in ("nearest", "bilinear"):
            for threads in (1, 2, 4, 8):
                for counts in ("new angle", "cached"):
                    r = measure(vol, backend, threads, counts, splat)
                    print(
                        f"| {backend} | {splat} | {threads} | {counts} | {r['numpy_peak'] / MiB:.1f} | "
                        f"{r['warp_arrays'] / MiB:.1f} | {r['private_formula'] / MiB:.1f} |"
                    )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 512)
