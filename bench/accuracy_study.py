"""Run time against error of every render mode on the analytic Shepp-Logan head (issue 4, SPEC 5).

Run::

    nice -n 10 python bench/accuracy_study.py [--size 256] [--repeats 3] [--backends numba warp] [--device cpu]

``--device cuda:0`` runs the Warp rows on that Warp device (timed with device synchronisation);
Numba rows always run on the CPU.  ``--size 128 --detector 184`` is the quick form.

For each mode and backend: the median wall time of one view (``Projector.render``
after a warm-up render at the same angles, so compilation and uploads are
excluded) and the error of ``clip(I, 0, 255)`` against ``clip(I*, 0, 255)``,
the exact continuous reference of :func:`synxray.parallel.analytic.reference_image`,
in gray levels: RMSE over the bins whose ray meets the volume box, and the
largest absolute error over the same bins.  Writes ``bench/accuracy.md`` (the
tables), ``bench/accuracy.json`` (raw numbers) and ``bench/pareto.png``.

Modes
-----
Counts are recomputed per view (``cache_counts=False``) except in the rows
marked "cached D", where the warm-up fills the count cache and the timed
renders run only the S pass over the bounding box of non-zero weights (what a
dataset generator gets when many volumes share one shape and angle grid).
"air<64" zeroes the weight of gray levels below 64 (lossy).  "half-res"
renders the 2x2x2 block mean of the volume on a detector of half the bins,
then upsamples to the full detector with bicubic interpolation
(``torch.nn.functional.interpolate``, ``align_corners=False``: half-detector
bin r sits at full bin ``2r + 0.5``, exactly the SPEC 2 bin centres); the
time covers the render and the upsampling, not the one-off downsampling.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

import synxray
from synxray.parallel import analytic as an

HERE = Path(__file__).resolve().parent
LAM = 3.6
ANGLES = ((0.0, 0.0), (20.0, 0.0), (45.0, 0.0), (90.0, 0.0), (30.0, 15.0))

#: (label, Projector keywords, half resolution?)
MODES = (
    ("nearest (thesis)", dict(), False),
    ("nearest float64", dict(accumulate="float64"), False),
    ("nearest fixed", dict(accumulate="fixed"), False),
    ("bilinear", dict(splat="bilinear"), False),
    ("supersample 2", dict(supersample=2), False),
    ("supersample 3", dict(supersample=3), False),
    ("nearest air<64", dict(air_threshold=64), False),
    ("nearest, cached D", dict(cache_counts=True), False),
    ("nearest air<64, cached D", dict(air_threshold=64, cache_counts=True), False),
    ("bilinear, cached D", dict(splat="bilinear", cache_counts=True), False),
    ("half-res nearest + bicubic", dict(), True),
    ("half-res bilinear + bicubic", dict(splat="bilinear"), True),
)


def block_mean(vol: np.ndarray) -> np.ndarray:
    """2x2x2 block mean of a uint8 volume with even axes, rounded half to even."""
    n, h, w = vol.shape
    v = vol.reshape(n // 2, 2, h // 2, 2, w // 2, 2).astype(np.float32).mean(axis=(1, 3, 5))
    return np.rint(v).astype(np.uint8)


def upsample_bicubic(img: torch.Tensor, shape) -> np.ndarray:
    """Bicubic upsampling of an (h, w) image to ``shape``, pixel centres aligned (align_corners=False)."""
    x = img.reshape(1, 1, *img.shape).to(torch.float32)
    y = torch.nn.functional.interpolate(x, size=tuple(shape), mode="bicubic", align_corners=False)
    return y[0, 0].numpy()


def errors(img: np.ndarray, ref: np.ndarray, chord: np.ndarray) -> tuple[float, float]:
    """RMSE and max abs of clip(img) - clip(ref), gray levels, over bins whose ray meets the box."""
    e = np.clip(img.astype(np.float64), 0, 255) - np.clip(ref, 0, 255)
    e = e[chord > 0]
    return float(np.sqrt(np.mean(e * e))), float(np.abs(e).max())


def machine() -> str:
    cpu = platform.processor() or "cpu"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, Python {platform.python_version()}"
    )


def run(size: int, repeats: int, backends, det: int | None = None, log=print, device: str = "cpu"):
    shape = (size, size, size)
    det = det or int(np.ceil(size * 1.4375 / 16) * 16)  # 368 for 256: 45-degree views of the box stay uncropped
    if (det - size) % 2:
        det += 1  # same parity as the volume: bin centres on voxel centres at multiples of 90 degrees
    full = (det, det)
    half_det = (det // 2, det // 2)
    ph = an.shepp_logan_head()
    t0 = time.perf_counter()
    vol = an.voxelize(ph, shape)
    vol_half = block_mean(vol)
    log(f"voxelized {shape} in {time.perf_counter() - t0:.2f} s")
    refs = {}
    for a in ANGLES:
        t0 = time.perf_counter()
        refs[a] = an.reference_image(ph, shape, a, full, lam=LAM, return_chords=True)
        log(f"reference {a} {full}: {time.perf_counter() - t0:.2f} s")
    rows = []
    for label, kw, half in MODES:
        for backend in backends:
            kw = dict(kw)
            kw.setdefault("cache_counts", False)
            v, d = (vol_half, half_det) if half else (vol, full)
            dev = device if backend == "warp" else "cpu"
            proj = synxray.Projector(v, backend=backend, device=dev, detector_shape=d, lam=LAM, **kw)

            def view(a):
                img = proj.render(a)
                if dev != "cpu":
                    import warp as wp

                    wp.synchronize_device(dev)
                img = img.cpu()
                return upsample_bicubic(img, full) if half else img.numpy()

            outs, times = {}, []
            for a in ANGLES:
                outs[a] = np.array(view(a), dtype=np.float32)  # warm-up; fills the count cache when enabled
            slow = times_est = None
            for a in ANGLES:
                t = time.perf_counter()
                view(a)
                times_est = time.perf_counter() - t
                times.append(times_est)
                slow = times_est > 3.0
                for _ in range(1 if slow else repeats - 1):
                    t = time.perf_counter()
                    view(a)
                    times.append(time.perf_counter() - t)
            errs = {f"{a[0]:g},{a[1]:g}": errors(outs[a], *refs[a]) for a in ANGLES}
            row = dict(
                mode=label,
                backend=backend,
                device=dev,
                median_s=statistics.median(times),
                n_times=len(times),
                rmse={k: e[0] for k, e in errs.items()},
                maxabs={k: e[1] for k, e in errs.items()},
                mean_rmse=float(np.mean([e[0] for e in errs.values()])),
                max_abs=float(np.max([e[1] for e in errs.values()])),
                outputs=outs,
            )
            rows.append(row)
            log(
                f"{label:28s} {backend:5s} {row['median_s']:8.3f} s  mean RMSE {row['mean_rmse']:.3f}  "
                f"max {row['max_abs']:.1f}"
            )
    return dict(shape=shape, detector=full, angles=ANGLES, device=device, rows=rows)


def backend_agreement(rows):
    """max |warp - numba| over views, per mode (gray levels, unclipped)."""
    by = {}
    for r in rows:
        by.setdefault(r["mode"], {})[r["backend"]] = r["outputs"]
    out = {}
    for mode, d in by.items():
        if len(d) == 2:
            a, b = d.values()
            out[mode] = float(max(np.abs(a[k] - b[k]).max() for k in a))
    return out


def write_markdown(res, path: Path, command: str, machine_line: str, load: tuple, repeats: int = 3):
    """The Markdown table of ``res`` (one row per mode, one time column per backend) written to ``path``."""
    rows = res["rows"]
    agree = backend_agreement(rows)
    backends = sorted({r["backend"] for r in rows})
    keys = [f"{a[0]:g},{a[1]:g}" for a in res["angles"]]
    by = {}
    for r in rows:
        by.setdefault(r["mode"], {})[r["backend"]] = r
    lines = [
        f"Shepp-Logan head (synxray.parallel.analytic.shepp_logan_head), volume {res['shape']}, detector "
        f"{res['detector']}, lam {LAM}, thesis LUT; views {', '.join('(' + k + ')' for k in keys)}.",
        f"Machine: {machine_line}; Warp device {res.get('device', 'cpu')}; load average {load[0]:.2f} at start, {load[1]:.2f} at end.",
        f"Command: `{command}`",
        "",
        "| mode | "
        + " | ".join(f"median s/view ({b})" for b in backends)
        + " | mean RMSE | max abs | "
        + " | ".join(f"RMSE ({k})" for k in keys)
        + " | max abs warp-numba |",
        "|---|" + "---:|" * (len(backends) + 3 + len(keys)),
    ]
    for mode, d in by.items():
        ref = d.get("numba") or next(iter(d.values()))
        lines.append(
            f"| {mode} | "
            + " | ".join(f"{d[b]['median_s']:.3f}" if b in d else "-" for b in backends)
            + f" | {ref['mean_rmse']:.3f} | {ref['max_abs']:.1f} | "
            + " | ".join(f"{ref['rmse'][k]:.3f}" for k in keys)
            + f" | {agree.get(mode, float('nan')):.2g} |"
        )
    lines += [
        "",
        "Errors in gray levels of `clip(I, 0, 255)` against the exact `clip(I*, 0, 255)`, over bins whose ray "
        "meets the volume box (errors from the numba output; the last column shows how far Warp is from it). "
        f"Times are medians over the views ({repeats} renders per view, 2 for modes slower than 3 s), after a "
        "warm-up render per view.",
    ]
    path.write_text("\n".join(lines) + "\n")
    return "\n".join(lines)


def pareto_plot(res, path: Path):
    """Time (x, log) against mean RMSE (y): one marker per mode, filled for warp, hollow for numba."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = res["rows"]
    modes = list(dict.fromkeys(r["mode"] for r in rows))
    markers = "osD^v<>phX*P8"
    cmap = plt.get_cmap("tab10")
    fig, ax = plt.subplots(figsize=(9, 6), dpi=110)
    for i, mode in enumerate(modes):
        for r in rows:
            if r["mode"] != mode:
                continue
            filled = r["backend"] == "warp"
            ax.scatter(
                r["median_s"],
                r["mean_rmse"],
                marker=markers[i % len(markers)],
                s=70,
                facecolors=cmap(i) if filled else "none",
                edgecolors=cmap(i),
                linewidths=1.5,
                label=mode if filled else None,
            )
    ax.set_xscale("log")
    ax.set_xlabel(f"median time per view (s, log scale): filled = warp {res.get('device', 'cpu')}, hollow = numba")
    ax.set_ylabel("mean RMSE vs analytic reference (gray levels)")
    ax.set_title(f"Run time against error, Shepp-Logan head {res['shape'][0]}^3, detector {res['detector'][0]}^2")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, loc="upper right", ncol=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--detector", type=int, default=None, help="square detector side; default 1.4375 x size")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--backends", nargs="+", default=["numba", "warp"], choices=synxray.BACKENDS)
    ap.add_argument("--device", default="cpu", help="Warp device of the warp rows (default cpu; e.g. cuda:0)")
    ap.add_argument("--out", default=str(HERE), help="folder for accuracy.md, accuracy.json, pareto.png")
    ap.add_argument("--replot", action="store_true", help="only redraw pareto.png from accuracy.json in --out")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.replot:
        pareto_plot(json.loads((out / "accuracy.json").read_text()), out / "pareto.png")
        return
    load0 = os.getloadavg()[0]
    res = run(args.size, args.repeats, args.backends, args.detector, device=args.device)
    load1 = os.getloadavg()[0]
    command = "nice -n 10 python bench/accuracy_study.py " + " ".join(sys.argv[1:] if argv is None else argv)
    table = write_markdown(res, out / "accuracy.md", command.strip(), machine(), (load0, load1), args.repeats)
    pareto_plot(res, out / "pareto.png")
    raw = dict(
        res,
        rows=[{k: v for k, v in r.items() if k != "outputs"} for r in res["rows"]],
        agreement=backend_agreement(res["rows"]),
        machine=machine(),
        load=(load0, load1),
    )
    (out / "accuracy.json").write_text(json.dumps(raw, indent=1))
    print(table)


if __name__ == "__main__":
    main()
