"""CPU milliseconds per view, both CPU backends: warm sweep views and cold bilinear dataset views.

Run: ``python bench/probe_cpu_per_view.py``.  Process CPU seconds (all threads)
are steadier than wall time on a shared machine; both are printed.

- warm: 256^3 phantom -> 256^2, 17 views (tx -120..120 step 15, ty -10) swept
  twice by one projector; the second sweep is timed (counts cached, extents found).
- bilinear: phantom 280 x 300 x 300 -> 512^2 (a SynXray-L view), 3 new angles, counts off.
"""

import time

import synxray


def _cpu_wall(fn, views):
    c, t = time.process_time(), time.perf_counter()
    fn()
    return 1e3 * (time.process_time() - c) / views, 1e3 * (time.perf_counter() - t) / views


def main():
    vol = synxray.head_phantom(256)
    angs = [(float(x), -10.0) for x in range(-120, 121, 15)]
    for backend in ("numba", "warp"):
        p = synxray.Projector(vol, backend=backend, device="cpu")
        p.sweep(angs)
        cpu, wall = _cpu_wall(lambda: p.sweep(angs), len(angs))
        print(f"| warm sweep 256^3 -> 256^2 | {backend} | {cpu:.1f} | {wall:.1f} |")
    big = synxray.head_phantom((280, 300, 300))
    views = [(33.0, -61.0), (120.0, 10.0), (-45.0, 170.0)]
    for backend in ("numba", "warp"):
        p = synxray.Projector(big, backend=backend, device="cpu", detector_shape=(512, 512), splat="bilinear",
                              cache_counts=False)
        p.render((10.0, 10.0))
        cpu, wall = _cpu_wall(lambda: [p.render(a) for a in views], len(views))
        print(f"| bilinear 280x300x300 -> 512^2, cold | {backend} | {cpu:.0f} | {wall:.0f} |")


if __name__ == "__main__":
    main()
