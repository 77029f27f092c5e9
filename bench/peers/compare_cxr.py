"""synxray's attenuation line integral against DiffDRR (Siddon) and ITK (RayCastInterpolateImageFunction).

The chest CT that ``diffdrr==0.6.1`` ships (``diffdrr/data/cxr.nii.gz``,
512 x 512 x 133, 0.703 x 0.703 x 2.5 mm) is read once through DiffDRR
(``diffdrr.data.read``, which puts it in RAS+ and centres it), and all three
renderers get the same volume ``mu = 0.02 * (1 + HU / 1000)`` (1/mm, clipped
at 0) and the same cone-beam rays:

* synxray: :class:`synxray.carm.projector.CarmProjector`, ``model="attenuation"``
  (voxel-driven bilinear splatting, ``supersample="auto"``);
* DiffDRR: its ``DRR.render`` (Siddon: exact voxel intersection lengths) on
  the source and pixel-centre points of synxray's geometry, mapped to
  DiffDRR's world frame by its own affine -- the geometry is matched ray for
  ray, not through a second pose convention;
* ITK: ``ResampleImageFilter`` with ``RayCastInterpolateImageFunction``
  (bilinear samples on the voxel planes crossed, times the point spacing),
  the output grid placed on synxray's detector pixels, focal point = source.

Install the optional peers (torch pinned, no torchvision)::

    pip install diffdrr==0.6.1 --no-deps torch==2.13.0
    pip install torch==2.13.0 fastcore einops torchio pandas itk

Run (writes PNGs and ``results.json`` under ``--out``)::

    nice -n 10 python bench/peers/compare_cxr.py --size 256 --out bench/out/peers

Metrics per view: relative L2 ``||a - b|| / ||b||`` (b the peer) and
Pearson correlation, over all detector pixels and over the central rows
(see :func:`_metrics`).  Images are written head up.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from pathlib import Path

import numpy as np

POSES = {"AP": (0.0, 0.0, 0.0), "LAO30-CRA15": (30.0, 15.0, 0.0)}


def _peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def _metrics(a, b) -> dict:
    """Relative L2 and correlation over all pixels, and over the central rows (``central_*``).

    The central rows leave out the top and bottom eighth of the detector, where rays cross the
    CT's first and last (2.5 mm) slices: ITK's ray caster needs both neighbours of a sample
    in the volume and trims the ray there (``AdjustRayLength``), DiffDRR and synxray do not.
    """
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    e = a.shape[0] // 8
    out = {}
    for key, (x, y) in (("", (a, b)), ("central_", (a[e:-e], b[e:-e]))):
        x, y = x.ravel(), y.ravel()
        out[f"{key}rel_l2"] = float(np.linalg.norm(x - y) / np.linalg.norm(y))
        out[f"{key}corr"] = float(np.corrcoef(x, y)[0, 1])
    return out


def _png(path, img, vmax):
    from PIL import Image

    g = np.clip(np.asarray(img, np.float64) / vmax * 255.0, 0, 255).astype(np.uint8)
    Image.fromarray(g).save(path)


def load():
    """HU in DiffDRR's voxel order, its voxel-to-world affine, and the DiffDRR renderer."""
    import diffdrr
    from diffdrr.data import read
    from diffdrr.drr import DRR

    path = Path(diffdrr.__file__).parent / "data" / "cxr.nii.gz"
    subject = read(str(path), orientation="AP")
    drr = DRR(subject, sdd=1020.0, height=8, delx=1.0)  # detector unused: rays come from synxray's geometry
    hu = subject.volume.data.squeeze().numpy().astype(np.float32)  # (i, j, k) in DiffDRR's frame
    affine = drr.affine.matrix[0].double().numpy()
    return path, hu, affine, drr


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256, help="detector pixels per side (default 256)")
    ap.add_argument("--pitch", type=float, default=None, help="pixel pitch mm (default 512 mm / size)")
    ap.add_argument("--sid", type=float, default=700.0)
    ap.add_argument("--sdd", type=float, default=1020.0)
    ap.add_argument("--row-batch", type=int, default=0, help="DiffDRR rows per call (0 = all at once)")
    ap.add_argument("--out", default="bench/out/peers")
    ap.add_argument("--skip-itk", action="store_true")
    ap.add_argument(
        "--itk-shift",
        type=float,
        nargs="+",
        default=[0.0],
        help="ITK image origin offsets in voxels to try (the first one is the headline)",
    )
    args = ap.parse_args(argv)

    import torch

    import synxray  # noqa: F401
    from synxray.carm.geometry import Geometry, pixel_rays
    from synxray.carm.projector import CarmProjector
    from synxray.carm.splat import auto_supersample

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(2)
    t0 = time.perf_counter()
    path, hu_ddr, affine, drr = load()
    t_load = time.perf_counter() - t0
    # synxray axes: (DiffDRR j, reversed k, i): rays at pose 0 run along j (anterior-posterior in RAS),
    # rows run down from the head (k is superior in RAS), columns along i
    nk = hu_ddr.shape[2]
    hu = np.ascontiguousarray(hu_ddr.transpose(1, 2, 0)[:, ::-1, :])
    sp_ijk = np.linalg.norm(affine[:3, :3], axis=0)
    spacing = (float(sp_ijk[1]), float(sp_ijk[2]), float(sp_ijk[0]))
    mu_my = np.maximum(0.02 * (1.0 + hu / 1000.0), 0.0).astype(np.float32)
    mu_ddr = torch.from_numpy(np.ascontiguousarray(mu_my[:, ::-1, :].transpose(2, 0, 1)))  # back to (i, j, k)
    pitch = args.pitch or 512.0 / args.size
    base = Geometry(detector_shape=(args.size, args.size), pixel_pitch=(pitch, pitch), sid=args.sid, sdd=args.sdd)
    sub = auto_supersample(base, spacing)

    def to_world(c):
        """synxray CT frame (mm along its axes 0, 1, 2) -> DiffDRR world (mm)."""
        c = np.asarray(c, np.float64)
        ijk = np.stack([c[..., 2] / spacing[2], c[..., 0] / spacing[0], (nk - 1) - c[..., 1] / spacing[1]], axis=-1)
        return ijk @ affine[:3, :3].T + affine[:3, 3]

    rec = {
        "ct": str(path),
        "ct_shape_synxray": list(hu.shape),
        "spacing_mm": spacing,
        "geometry": base.to_dict(),
        "supersample": list(sub),
        "machine": f"{platform.node()} {platform.processor()}",
        "cpus": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "views": {},
        "load_s": t_load,
    }
    for backend in ("numba", "warp"):
        proj = CarmProjector(hu, model="attenuation", spacing=spacing, supersample=sub, backend=backend, device="cpu")
        proj.render(base)  # compile / warm up
        rec[f"synxray_{backend}_proj"] = proj

    itk = None
    if not args.skip_itk:
        import itk as _itk

        itk = _itk
        itk.MultiThreaderBase.SetGlobalDefaultNumberOfThreads(2)
        img3 = itk.image_from_array(mu_my)  # index (x, y, z) = synxray axes (2, 1, 0)
        img3.SetSpacing([spacing[2], spacing[1], spacing[0]])

    for name, (prim, sec, inp) in POSES.items():
        g = base.with_pose(prim, sec, inp)
        v = {}
        for backend in ("numba", "warp"):
            proj = rec[f"synxray_{backend}_proj"]
            t = time.perf_counter()
            li = proj.render(g).integral.cpu().numpy().astype(np.float64)
            v[f"synxray_{backend}_s"] = time.perf_counter() - t
            v[f"li_{backend}"] = li
        mine = v["li_numba"]
        # DiffDRR Siddon on the same rays
        o, d = pixel_rays(g, hu.shape, spacing)
        src = torch.tensor(to_world(o[0, 0]), dtype=torch.float32).view(1, 1, 3)
        tgt = torch.tensor(to_world(g.pixel_points(hu.shape, spacing)), dtype=torch.float32).view(1, -1, 3)
        t = time.perf_counter()
        with torch.no_grad():
            if args.row_batch:
                W = args.size
                parts = [
                    drr.render(mu_ddr, src, tgt[:, r * W : (r + args.row_batch) * W])
                    for r in range(0, args.size, args.row_batch)
                ]
                ddr = torch.cat(parts, dim=-1)
            else:
                ddr = drr.render(mu_ddr, src, tgt)
        v["diffdrr_siddon_s"] = time.perf_counter() - t
        v["peak_rss_after_diffdrr_gb"] = _peak_gb()
        ddr = ddr.view(args.size, args.size).double().numpy()
        v["vs_diffdrr"] = _metrics(mine, ddr)
        v["warp_vs_diffdrr"] = _metrics(v["li_warp"], ddr)
        vmax = float(np.percentile(ddr, 99.9))
        _png(out / f"{name}_synxray.png", mine, vmax)
        _png(out / f"{name}_diffdrr.png", ddr, vmax)
        np.save(out / f"{name}_synxray.npy", mine.astype(np.float32))
        np.save(out / f"{name}_diffdrr.npy", ddr.astype(np.float32))
        for shift in [] if itk is None else args.itk_shift:
            img3.SetOrigin([shift * spacing[2], shift * spacing[1], shift * spacing[0]])
            key = "" if shift == args.itk_shift[0] else f"_shift{shift:+g}"
            H = W = args.size
            P = g.pixel_points(hu.shape, spacing)
            rev = lambda p: [float(p[2]), float(p[1]), float(p[0])]  # noqa: E731
            e_c = (P[0, 1] - P[0, 0]) / pitch
            e_r = (P[1, 0] - P[0, 0]) / pitch
            nrm = np.cross(e_c[::-1], e_r[::-1])
            dirm = np.column_stack([e_c[::-1], e_r[::-1], nrm])
            tr = itk.Euler3DTransform[itk.D].New()
            interp = itk.RayCastInterpolateImageFunction[type(img3), itk.D].New()
            interp.SetTransform(tr)
            interp.SetThreshold(0.0)
            interp.SetFocalPoint(rev(o[0, 0]))
            res = itk.ResampleImageFilter[type(img3), type(img3)].New()
            res.SetInput(img3)
            res.SetTransform(tr)
            res.SetInterpolator(interp)
            res.SetDefaultPixelValue(0)
            res.SetSize([W, H, 1])
            res.SetOutputSpacing([pitch, pitch, 1.0])
            res.SetOutputOrigin(rev(P[0, 0]))
            res.SetOutputDirection(itk.matrix_from_array(dirm))
            t = time.perf_counter()
            res.Update()
            v[f"itk_raycast{key}_s"] = time.perf_counter() - t
            ik = itk.array_from_image(res.GetOutput())[0].astype(np.float64)  # (rows, cols)
            v[f"vs_itk{key}"] = _metrics(mine, ik)
            v[f"diffdrr_vs_itk{key}"] = _metrics(ik, ddr)
            _png(out / f"{name}_itk{key}.png", ik, vmax)
            np.save(out / f"{name}_itk{key}.npy", ik.astype(np.float32))
        v.pop("li_numba")
        v.pop("li_warp")
        rec["views"][name] = v
        print(name, json.dumps(v, indent=1), flush=True)
    for backend in ("numba", "warp"):
        rec.pop(f"synxray_{backend}_proj")
    rec["peak_rss_gb"] = _peak_gb()
    (out / "results.json").write_text(json.dumps(rec, indent=2))
    print(f"wrote {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
