"""``sr infer`` time and peak memory: full-size TTSR, 128x128 LR with a 512x512 reference (sr/RESULTS.md section 2).

Run::

    nice -n 10 python bench/sr_infer_memory.py            # both forms, prints a Markdown table

The views are rendered in the parent; each form runs in its own Python process (so peak RSS is that form's alone,
``resource.getrusage(RUSAGE_SELF).ru_maxrss`` at exit; it includes the
interpreter with torch and synxray imported, measured separately as
*baseline*):

- *chunked*: the default (relevance in blocks of 1024 queries, offset-gather transfer);
- *dense*: one ``(16384 x 16384)`` relevance matrix and unfold/fold transfer
  (``search_transfer(dense=True)``), the original form.

The network is full-size TTSR (64 features, (16, 16, 8, 4) blocks) with seeded random
weights (weights change neither time nor memory).  The LR is the head phantom's
view at (20, -10) degrees reduced x4 by PIL bicubic from 512x512; the reference is
its view at (35, 5) degrees.  Both outputs are compared (max |difference|).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

CHILD = textwrap.dedent("""
    import json, resource, sys, time
    import numpy as np, torch
    import synxray.sr.archs as archs
    from synxray.sr.archs import build_network
    from synxray.sr.evaluate import infer
    mode = sys.argv[1]
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if mode == "baseline":
        print(json.dumps({"rss_kib": base})); sys.exit()
    lr, ref = np.load(sys.argv[3]), np.load(sys.argv[4])
    torch.manual_seed(0)
    net = build_network({"type": "TTSR"}).eval()
    if mode == "dense":
        orig = archs.search_transfer
        archs.search_transfer = lambda q, k, v, chunk=None, dense=False: orig(q, k, v, None, True)
    t0 = time.perf_counter()
    sr = infer(net, lr, ref, "cpu")
    dt = time.perf_counter() - t0
    np.save(sys.argv[2], sr)
    print(json.dumps({"forward_s": dt, "rss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
                      "threads": torch.get_num_threads()}))
""")


def run(mode, out, lr_path="", ref_path=""):
    p = subprocess.run(
        [sys.executable, "-c", CHILD, mode, out, lr_path, ref_path], capture_output=True, text=True, check=True
    )
    return json.loads(p.stdout.strip().splitlines()[-1])


def main() -> int:
    import tempfile

    import numpy as np

    import synxray
    from synxray.degrade import downscale
    from synxray.sr.data import render_views

    hr, ref = render_views(
        synxray.head_phantom(512), [(20.0, -10.0), (35.0, 5.0)], 512
    )  # rendered here, not in the children
    with tempfile.TemporaryDirectory() as d:
        lr_p, ref_p = os.path.join(d, "lr.npy"), os.path.join(d, "ref.npy")
        np.save(lr_p, downscale(hr, "pil_bicubic"))
        np.save(ref_p, ref)
        res = {m: run(m, os.path.join(d, f"{m}.npy"), lr_p, ref_p) for m in ("baseline", "chunked", "dense")}
        diff = int(
            np.abs(np.load(os.path.join(d, "chunked.npy")).astype(int) - np.load(os.path.join(d, "dense.npy"))).max()
        )
    print(
        f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}; torch threads {res['chunked']['threads']}; "
        f"baseline process (imports only) {res['baseline']['rss_kib'] / 2**20:.2f} GiB"
    )
    print("")
    print("| form | forward (s) | peak RSS (GiB) |")
    print("|---|---|---|")
    for m in ("chunked", "dense"):
        print(f"| {m} | {res[m]['forward_s']:.1f} | {res[m]['rss_kib'] / 2**20:.2f} |")
    print("")
    print(f"max |chunked - dense| = {diff} (uint8 SR)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
