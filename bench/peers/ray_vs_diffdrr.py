"""synxray's ray-driven projector beside DiffDRR 0.6.1's Siddon renderer: one 256^2 cone view, same CT, same rays.

The CT is the one ``diffdrr==0.6.1`` ships (512 x 512 x 133, 0.703 x 0.703 x 2.5 mm), read and
read by DiffDRR in its AP orientation (:func:`load`); ``mu = 0.02 (1 + HU / 1000)``; the rays
are synxray's (source and pixel centres mapped to DiffDRR's world frame by its affine).  Timed:
forward (no gradient) and forward + backward with respect to the ray end points (DiffDRR) or the
pose (synxray), one or more rounds after a warm-up.  DiffDRR's own venv (torch pinned)::

    python -m venv --system-site-packages /tmp/ddrr
    /tmp/ddrr/bin/pip install diffdrr==0.6.1 --no-deps torch==2.13.0
    /tmp/ddrr/bin/pip install torch==2.13.0 fastcore einops torchio pandas
    /tmp/ddrr/bin/python bench/peers/ray_vs_diffdrr.py [--size 256] [--row-batch 32]
"""

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def _timed(fn, rounds):
    fn()
    ts = []
    for _ in range(rounds):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return out, float(np.median(ts))


def load():
    """DiffDRR's chest CT: its path, HU (float32, DiffDRR's (i, j, k) voxel order), voxel-to-world affine, renderer.

    DiffDRR reads ``cxr.nii.gz`` in RAS+ and centres it (``orientation="AP"``); its ``DRR`` is
    built only for that affine and for :meth:`DRR.render`: the rays come from synxray's geometry,
    so the detector given here is never used.
    """
    import diffdrr
    from diffdrr.data import read
    from diffdrr.drr import DRR

    path = Path(diffdrr.__file__).parent / "data" / "cxr.nii.gz"
    subject = read(str(path), orientation="AP")
    drr = DRR(subject, sdd=1020.0, height=8, delx=1.0)
    hu = subject.volume.data.squeeze().numpy().astype(np.float32)
    return path, hu, drr.affine.matrix[0].double().numpy(), drr


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--row-batch", type=int, default=32, help="DiffDRR detector rows per call (memory)")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--out", default="bench/ray_vs_diffdrr.json")
    a = ap.parse_args(argv)

    from synxray.carm.geometry import Geometry, pixel_rays
    from synxray.carm.pose import Pose, render
    from synxray.carm.rays import RayProjector

    torch.set_num_threads(2)
    path, hu_ddr, affine, drr = load()
    nk = hu_ddr.shape[2]
    hu = np.ascontiguousarray(hu_ddr.transpose(1, 2, 0)[:, ::-1, :])
    sp_ijk = np.linalg.norm(affine[:3, :3], axis=0)
    spacing = (float(sp_ijk[1]), float(sp_ijk[2]), float(sp_ijk[0]))
    mu = np.maximum(0.02 * (1.0 + hu / 1000.0), 0.0).astype(np.float32)
    mu_ddr = torch.from_numpy(np.ascontiguousarray(mu[:, ::-1, :].transpose(2, 0, 1)))
    g = Geometry(detector_shape=(a.size, a.size), pixel_pitch=(512.0 / a.size,) * 2, sid=700.0, sdd=1020.0)

    def to_world(c):
        c = np.asarray(c, np.float64)
        ijk = np.stack([c[..., 2] / spacing[2], c[..., 0] / spacing[0], (nk - 1) - c[..., 1] / spacing[1]], axis=-1)
        return ijk @ affine[:3, :3].T + affine[:3, 3]

    rec = dict(load=os.getloadavg(), size=a.size, ct=str(path), shape=list(hu.shape), spacing=spacing)
    for method in ("siddon", "trilinear"):
        proj = RayProjector(mu=mu, spacing=spacing, method=method)
        img, sec = _timed(lambda: proj.integral(g).numpy(), a.rounds)
        rec[f"synxray_{method}_forward_s"] = sec
        rec[f"synxray_{method}_image"] = img

        def fb():
            pose = Pose.from_geometry(g, proj.shape, proj.spacing, requires_grad=True)
            render(proj, pose).sum().backward()

        _, rec[f"synxray_{method}_forward_backward_s"] = _timed(fb, a.rounds)
        print(method, rec[f"synxray_{method}_forward_s"], rec[f"synxray_{method}_forward_backward_s"], flush=True)

    o, _ = pixel_rays(g, hu.shape, spacing)
    src = torch.tensor(to_world(o[0, 0]), dtype=torch.float32).view(1, 1, 3)
    tgt = torch.tensor(to_world(g.pixel_points(hu.shape, spacing)), dtype=torch.float32).view(1, -1, 3)
    W = a.size

    def ddr_forward():
        with torch.no_grad():
            return torch.cat(
                [drr.render(mu_ddr, src, tgt[:, r * W : (r + a.row_batch) * W]) for r in range(0, a.size, a.row_batch)],
                dim=-1,
            )

    ddr, rec["diffdrr_siddon_forward_s"] = _timed(ddr_forward, a.rounds)
    ddr = ddr.view(a.size, a.size).double().numpy()
    print("diffdrr forward", rec["diffdrr_siddon_forward_s"], flush=True)

    def ddr_fb():
        s = src.clone().requires_grad_(True)
        t_ = tgt.clone().requires_grad_(True)
        for r in range(0, a.size, a.row_batch):  # backward per batch: the memory of one batch at a time
            drr.render(mu_ddr, s, t_[:, r * W : (r + a.row_batch) * W]).sum().backward()

    _, rec["diffdrr_siddon_forward_backward_s"] = _timed(ddr_fb, a.rounds)
    print("diffdrr forward+backward", rec["diffdrr_siddon_forward_backward_s"], flush=True)
    mine = rec.pop("synxray_siddon_image").astype(np.float64)
    tri = rec.pop("synxray_trilinear_image").astype(np.float64)
    rec["siddon_vs_diffdrr_rel_l2"] = float(np.linalg.norm(mine - ddr) / np.linalg.norm(ddr))
    rec["trilinear_vs_diffdrr_rel_l2"] = float(np.linalg.norm(tri - ddr) / np.linalg.norm(ddr))
    rec["load_after"] = os.getloadavg()
    print(json.dumps(rec, indent=1))
    Path(a.out).write_text(json.dumps(rec, indent=1) + "\n")


if __name__ == "__main__":
    main()
