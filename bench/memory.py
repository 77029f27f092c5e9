"""Peak memory of one render above the resident volume, per backend.

Run: ``python bench/memory.py [size]``.  Linux only: resets the peak RSS
(``/proc/self/clear_refs``) after the volume is built and the kernels are
compiled, renders one view, and reports ``VmHWM`` minus the RSS before.
"""

import sys

import synxray


def _status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1]) * 1024
    raise KeyError(key)


def main(size=512):
    vol = synxray.head_phantom(size)
    for backend in ("numba", "warp"):
        proj = synxray.Projector(vol, backend=backend, device="cpu")
        proj.render((20.0, -10.0))  # compiles, fills the count cache and the non-air box
        del proj
        for label, cache in (("new angle", False), ("cached counts", True)):
            proj = synxray.Projector(vol, backend=backend, device="cpu", cache_counts=cache)
            base = _status("VmRSS")
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            img = proj.render((20.0, -10.0))
            peak = _status("VmHWM")
            print(f"{backend:6s} {size}^3 {label:13s}: volume {vol.nbytes / 2**20:.0f} MiB (one copy, shared with "
                  f"the projector on the CPU); peak above the state before render: {(peak - base) / 2**20:.1f} MiB; "
                  f"output {img.numel() * 4 / 2**20:.1f} MiB")
            del proj, img

if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 512)
