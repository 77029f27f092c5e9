"""2D/3D registration, synxray against DiffDRR 0.6.1, on the targets and start poses of ``bench/bench_register.py``.

Cases: the first ``--n`` (true, start) pairs of :func:`bench.bench_register.cases` (seed 0), the
same chest CT, the same target rendering (synxray's trilinear ray kernel on the 256^3 volume with
2 x 2 rays per pixel) and the same registration volume (the CT at 128^3, ``mu = 0.02 (1 + HU /
1000)``) for both tools.  The detector keeps the field of view of the benchmark (128 x 3.2 mm
at SID 750, SDD 1200 mm) at ``--det`` pixels a side (default 32: DiffDRR's Siddon took 0.4-1.7 s
per iteration on this 2-core CPU at 32^2, about 4x that at 64^2).  Success for both: rotation error < 1 degree and
isocentre error < 2 mm (:func:`synxray.carm.registration.pose_error`'s definitions).

synxray: :func:`synxray.register` with its defaults (NCC, pyramid 4, 2, 1, L-BFGS).

DiffDRR: its tutorial's approach -- ``diffdrr.registration.Registration`` (Euler angles, ``ZXY``)
on a ``diffdrr.drr.DRR`` (Siddon) of the 128^3 volume, ``NormalizedCrossCorrelation2d``
maximised by the optimiser of its optimizers tutorial with that tutorial's learning rates
(``--optimizer``: Adam 1e-1 rad and 5 mm, the default; plain SGD 5.3e-2 and 7.5e1), stopped as
the tutorial does when the NCC exceeds 0.999, or after ``--iters`` iterations; the pose after the
last step is the result.  synxray's geometry is mapped to DiffDRR's pose exactly (source, detector axes and pixel order; the DRR's volume affine is
synxray's CT frame), checked per case by rendering the start pose with both Siddon kernels.

DiffDRR 0.6.1 imports ``timm`` (``registration.py``, for ``PoseRegressor``), ``torchvision`` and
``kornia`` (``metrics.py``, for ``Sobel`` and the mutual information) at module level; none is
installed in its venv and none of those classes is used here, so placeholders that raise when
touched stand in for them.  Run in DiffDRR's venv (see ``bench/peers/ray_vs_diffdrr.py``;
synxray comes from the system site packages); the recorded run (bench/RESULTS.md) was::

    nice -n 5 /tmp/ddrr/bin/python bench/peers/register_vs_diffdrr.py --n 10 --det 32 --iters 200 \
        --out bench/register_vs_diffdrr.json
    nice -n 5 /tmp/ddrr/bin/python bench/peers/register_vs_diffdrr.py --first 10 --n 10 --det 32 \
        --iters 200 --append --out bench/register_vs_diffdrr.json
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import math
import os
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

#: CT-frame axes (c0, c1, c2) of synxray's camera axes (x', y', z'): see synxray.carm.rays.rays_from_pose.
PERM = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
#: DiffDRR camera (x: detector column, y: detector row upward, z: source to detector) -> synxray camera
#: (x': row downward, y': column, z'); a rotation (det +1), valid with ``reverse_x_axis=False``.
CAM = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


class _Placeholder(types.ModuleType):
    pass


#: DiffDRR's optimizers tutorial: (rotation lr, translation lr, momentum) per optimiser.
TUTORIAL = {"adam": (1e-1, 5e0, 0.0), "sgd": (5.3e-2, 7.5e1, 0.0)}


def _placeholder(name):
    mod = _Placeholder(name)

    def missing(*_a, **_k):
        raise RuntimeError(f"{name} is not installed in this venv; this benchmark does not use it")

    def attr(name_):
        if name_.startswith("__"):
            raise AttributeError(name_)
        return missing

    mod.__getattr__ = attr
    return mod


#: Modules DiffDRR 0.6.1 imports at module level for classes this benchmark does not use (PoseRegressor,
#: Sobel, MutualInformation), absent from its venv.
_UNUSED = (
    "timm",
    "torchvision",
    "torchvision.transforms",
    "torchvision.transforms.functional",
    "kornia",
    "kornia.enhance",
    "kornia.enhance.histogram",
)


def _import_diffdrr():
    """DiffDRR's DRR, Registration and NCC, with placeholders for its unused module-level imports."""
    for name in _UNUSED:
        top = name.split(".")[0]
        if top in sys.modules and isinstance(sys.modules[top], _Placeholder) or importlib.util.find_spec(top) is None:
            sys.modules[name] = _placeholder(name)
    from diffdrr.drr import DRR
    from diffdrr.metrics import NormalizedCrossCorrelation2d
    from diffdrr.pose import RigidTransform, make_matrix
    from diffdrr.registration import Registration

    return DRR, Registration, NormalizedCrossCorrelation2d, RigidTransform, make_matrix


def camera_axes(g, shape, spacing):
    """``M`` (columns: synxray's camera axes in the CT frame) and the isocentre (mm) of a Geometry."""
    return PERM @ g.rotation().T, g._iso(shape, spacing)


def to_diffdrr(g, shape, spacing):
    """4x4 camera-to-world matrix of DiffDRR's detector for synxray Geometry ``g`` (world = synxray's CT frame)."""
    M, iso = camera_axes(g, shape, spacing)
    T = np.eye(4)
    T[:3, :3] = M @ CAM
    T[:3, 3] = iso - g.sid * M[:, 2]  # the source
    return T


def from_diffdrr(T, sid):
    """(M, isocentre) of a DiffDRR pose matrix, the inverse of :func:`to_diffdrr`."""
    M = T[:3, :3] @ CAM.T
    return M, T[:3, 3] + sid * M[:, 2]


def error(M_true, iso_true, M, iso):
    """Rotation error (degrees) and isocentre distance (mm), as synxray.carm.registration.pose_error."""
    r = M_true.T @ M
    return math.degrees(math.acos(float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)))), float(
        np.linalg.norm(iso - iso_true)
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--first", type=int, default=0, help="index of the first case (of bench_register's list)")
    ap.add_argument("--append", action="store_true", help="add the cases to those already in --out")
    ap.add_argument("--det", type=int, default=32, help="detector pixels a side (field of view kept)")
    ap.add_argument("--iters", type=int, default=200, help="DiffDRR iteration limit")
    ap.add_argument(
        "--optimizer",
        choices=sorted(TUTORIAL),
        default="adam",
        help="DiffDRR optimiser, with the tutorial's learning rates",
    )
    ap.add_argument("--skip-synxray", action="store_true")
    ap.add_argument("--skip-diffdrr", action="store_true")
    ap.add_argument("--out", default="bench/register_vs_diffdrr.json")
    a = ap.parse_args(argv)

    from torchio import ScalarImage, Subject

    from bench import bench_register as br
    from synxray.carm.rays import RayProjector
    from synxray.carm.registration import pose_error, register

    DRR, Registration, NCC, RigidTransform, make_matrix = _import_diffdrr()
    torch.set_num_threads(2)
    (hu, sp), (small, sp_small) = br.volumes()
    base = dataclasses.replace(br.BASE, detector_shape=(a.det, a.det), pixel_pitch=(3.2 * 128 / a.det,) * 2)
    pairs = [
        (
            dataclasses.replace(t, detector_shape=base.detector_shape, pixel_pitch=base.pixel_pitch),
            dataclasses.replace(s, detector_shape=base.detector_shape, pixel_pitch=base.pixel_pitch),
        )
        for t, s in br.cases(a.first + a.n, a.seed, hu.shape, sp)[a.first :]
    ]
    render = RayProjector(hu, spacing=sp, pixel_samples=2)
    reg_proj = RayProjector(small, spacing=sp_small)
    sid_proj = RayProjector(small, spacing=sp_small, method="siddon")
    targets = [render.integral(t) for t, _ in pairs]

    # DiffDRR on the same mu; voxel (i, j, k) at world (i, j, k) * spacing: synxray's CT frame
    affine = np.diag([*sp_small, 1.0])
    mu = torch.from_numpy(reg_proj.mu_host.astype(np.float32))[None]
    subject = Subject(
        volume=ScalarImage(tensor=mu, affine=affine),
        density=ScalarImage(tensor=mu, affine=affine),
        reorient=torch.eye(4),
        mask=None,
        orientation=None,
    )
    drr = DRR(
        subject,
        sdd=base.sdd,
        height=a.det,
        delx=base.pixel_pitch[1],
        dely=base.pixel_pitch[0],
        reverse_x_axis=False,
        renderer="siddon",
    )
    ncc = NCC()

    def ddr_pose(g):
        T = torch.from_numpy(to_diffdrr(g, small.shape, sp_small)).float()[None]
        return RigidTransform(make_matrix(T[:, :3, :3], T[:, :3, 3]))

    rec = dict(
        n=a.n,
        seed=a.seed,
        detector=[a.det, a.det],
        pixel_pitch_mm=base.pixel_pitch[0],
        sid=base.sid,
        sdd=base.sdd,
        target="synxray trilinear ray kernel, chest CT at 256^3, 2 x 2 rays per pixel",
        registration_volume="chest CT at 128^3",
        diffdrr_iters=a.iters,
        diffdrr_optimizer=a.optimizer,
        diffdrr_lr=TUTORIAL[a.optimizer],
        torch_threads=torch.get_num_threads(),
        machine=subprocess.run(["uname", "-a"], capture_output=True, text=True).stdout.strip(),
        load_before=os.getloadavg(),
        cases=[],
    )
    # warm-up (torch imports, Warp modules, DiffDRR's first graph), not counted
    register(None, targets[0], pairs[0][1], projector=reg_proj, max_iters=3)
    with torch.no_grad():
        drr(ddr_pose(pairs[0][1]))
    for idx, ((true, start), tgt) in enumerate(zip(pairs, targets)):
        M_t, iso_t = camera_axes(true, small.shape, sp_small)
        row = dict(case=a.first + idx, load=os.getloadavg(), start_error=pose_error(true, start))
        # the pose mapping, checked: both Siddon kernels on the start pose, and the round trip
        with torch.no_grad():
            ddr_img = drr(ddr_pose(start)).double().squeeze().numpy()
        my_img = sid_proj.integral(start).double().numpy()
        row["start_siddon_rel_l2_diffdrr_vs_synxray"] = float(np.linalg.norm(ddr_img - my_img) / np.linalg.norm(my_img))
        with torch.no_grad():
            row["ncc_true_pose_diffdrr"] = float(ncc(tgt.float()[None, None], drr(ddr_pose(true))))
        if not a.skip_synxray:
            res = register(None, tgt, start, projector=reg_proj)
            rot, mm = pose_error(true, res.geometry)
            row["synxray"] = dict(
                rot_deg=rot, mm=mm, seconds=res.seconds, iterations=res.iterations, success=bool(rot < 1.0 and mm < 2.0)
            )
        if not a.skip_diffdrr:
            rot0, trans0 = ddr_pose(start).convert("euler_angles", "ZXY")
            reg = Registration(drr, rot0.clone(), trans0.clone(), parameterization="euler_angles", convention="ZXY")
            groups = [
                {"params": [reg.rotation], "lr": TUTORIAL[a.optimizer][0]},
                {"params": [reg.translation], "lr": TUTORIAL[a.optimizer][1]},
            ]
            opt = (
                torch.optim.Adam(groups, maximize=True)
                if a.optimizer == "adam"
                else torch.optim.SGD(groups, momentum=TUTORIAL[a.optimizer][2], maximize=True)
            )
            gt = tgt.float()[None, None]
            t0 = time.perf_counter()
            it = 0
            score = float("nan")
            for it in range(1, a.iters + 1):
                opt.zero_grad()
                loss = ncc(gt, reg())
                loss.backward()
                opt.step()
                score = float(loss.detach())
                if score > 0.999:
                    break
            secs = time.perf_counter() - t0
            M, iso = from_diffdrr(reg.pose.matrix[0].detach().double().numpy(), true.sid)
            rot, mm = error(M_t, iso_t, M, iso)
            row["diffdrr"] = dict(
                rot_deg=rot, mm=mm, seconds=secs, iterations=it, last_ncc=score, success=bool(rot < 1.0 and mm < 2.0)
            )
        print(json.dumps(row), flush=True)
        rec["cases"].append(row)
    if a.append and Path(a.out).exists():
        old = json.loads(Path(a.out).read_text())
        rec["cases"] = old["cases"] + rec["cases"]
        rec["runs"] = old.get("runs", [dict(load_before=old["load_before"], load_after=old["load_after"])])
        rec["n"] = len(rec["cases"])
    rec.setdefault("runs", []).append(
        dict(first=a.first, n=a.n, load_before=rec["load_before"], load_after=os.getloadavg())
    )
    for tool in ("synxray", "diffdrr"):
        rows = [c[tool] for c in rec["cases"] if tool in c]
        if rows:
            secs = np.array([r["seconds"] for r in rows])
            its = np.array([r["iterations"] for r in rows])
            rec[tool] = dict(
                success=int(sum(r["success"] for r in rows)),
                cases=len(rows),
                median_seconds=float(np.median(secs)),
                median_seconds_per_iteration=float(np.median(secs / its)),
                median_iterations=float(np.median(its)),
                median_rot_deg=float(np.median([r["rot_deg"] for r in rows])),
                median_mm=float(np.median([r["mm"] for r in rows])),
                worst_rot_deg=float(max(r["rot_deg"] for r in rows)),
                worst_mm=float(max(r["mm"] for r in rows)),
            )
    rec["load_after"] = os.getloadavg()
    print(json.dumps({k: v for k, v in rec.items() if k != "cases"}, indent=1))
    Path(a.out).write_text(json.dumps(rec, indent=1) + "\n")


if __name__ == "__main__":
    main()
