"""CPU seconds per cold view (S and D): per-voxel kernels before issue 10, line kernels before and after the fix.

Run: ``python bench/compare_kernels.py 256`` (from the repository root; it needs git).

The old kernels are taken with ``git show`` into a temporary folder and imported
beside the current ones, so all run in one process under the same load:
commit 4b2a5cc (per-voxel bins, before issue 10) and commit 2c8c6ac (the first
line kernels, signed indices: before the unsigned-index / no-spill fix).  Process CPU seconds (all threads) are less sensitive to other
jobs on a shared machine than wall time; both are printed (median, ms) as
Markdown rows: | volume | kernel | CPU ms | wall ms |.
"""

import subprocess
import sys
import tempfile
import time

import numpy as np

OLD = "4b2a5cc"
PREFIX = "2c8c6ac"
_tmp = tempfile.mkdtemp(prefix="synxray-old-")
for name, commit, path in (
    ("old_pw", OLD, "kernels/project_warp.py"),
    ("old_pn", OLD, "kernels/project_numba.py"),
    ("pre_pw", PREFIX, "kernels/project_warp.py"),
    ("pre_pn", PREFIX, "kernels/project_numba.py"),
):
    with open(f"{_tmp}/{name}.py", "w") as f:
        f.write(subprocess.run(["git", "show", f"{commit}:{path}"], capture_output=True, text=True, check=True).stdout)
sys.path.insert(0, _tmp)
import old_pn  # noqa: E402
import old_pw  # noqa: E402
import pre_pn  # noqa: E402
import pre_pw  # noqa: E402
import warp as wp  # noqa: E402

import synxray  # noqa: E402
from synxray.kernels import project_numba as pn
from synxray.kernels import project_warp as pw
from synxray.kernels.fixed_point import fixed_matrix
from synxray.parallel.lut import LUT
from synxray.parallel.rotation import rotation_matrix, walk_axis

n = int(sys.argv[1]) if len(sys.argv) > 1 else 256
m = rotation_matrix(20, -10)
q = fixed_matrix(m)
w32 = LUT().weights().astype(np.float32)
w64 = w32.astype(np.float64)
for kind in ("random", "phantom"):
    vol = (
        np.random.default_rng(0).integers(0, 256, (n, n, n), dtype=np.uint8)
        if kind == "random"
        else synxray.head_phantom(n)
    )
    wv = wp.array(vol.reshape(-1), dtype=wp.uint8, device="cpu", copy=False)
    wt32 = wp.array(w32, device="cpu")
    wt64 = wp.array(w64, device="cpu")
    S = wp.zeros(n * n, dtype=wp.float32, device="cpu")
    D = wp.zeros(n * n, dtype=wp.int32, device="cpu")
    scratch = (wp.empty_like(S), wp.empty_like(D))

    def old_warp():
        S.zero_()
        D.zero_()
        old_pw.accumulate_blocked(
            wv, wt32, q, vol.shape, (n, n), 2, S, D, "direct", ray_axis=walk_axis(m), scratch=scratch
        )

    Sn = np.zeros(n * n, np.float32)
    Dn = np.zeros(n * n, np.int32)
    cases = {
        "old numba (2 threads, per voxel)": lambda: old_pn.accumulate(vol, w32, q, (n, n)),
        "line numba before fix, 2 threads": lambda: pre_pn.accumulate(vol, w32, q, (n, n), 2),
        "line numba before fix, 1 thread": lambda: pre_pn.accumulate(vol, w32, q, (n, n), 1),
        "new numba 2 threads (line-wise)": lambda: pn.accumulate(vol, w32, q, (n, n), 2),
        "new numba 1 thread": lambda: pn.accumulate(vol, w32, q, (n, n), 1),
        "old warp (1 core, per voxel, blocked)": old_warp,
        "line warp before fix, 1 thread": lambda: pre_pw.accumulate_cpu(
            wv, wt64, q, vol.shape, (n, n), Sn, Dn, "rows", threads=1
        ),
        "line warp before fix, 2 threads": lambda: pre_pw.accumulate_cpu(
            wv, wt64, q, vol.shape, (n, n), Sn, Dn, "rows", threads=2
        ),
        "new warp 1 thread (line-wise)": lambda: pw.accumulate_cpu(
            wv, wt64, q, vol.shape, (n, n), Sn, Dn, "rows", threads=1
        ),
        "new warp 2 threads": lambda: pw.accumulate_cpu(wv, wt64, q, vol.shape, (n, n), Sn, Dn, "rows", threads=2),
    }
    import os

    print(f"load (1 min) before {kind}: {os.getloadavg()[0]:.2f}")
    for name, f in cases.items():
        f()
        f()
        cpu = []
        wall = []
        for _ in range(5 if n >= 512 else 9):
            c = time.process_time()
            t = time.perf_counter()
            f()
            cpu.append(time.process_time() - c)
            wall.append(time.perf_counter() - t)
        print(f"| {kind} {n}^3 | {name} | {1e3 * np.median(cpu):.1f} | {1e3 * np.median(wall):.1f} |")
