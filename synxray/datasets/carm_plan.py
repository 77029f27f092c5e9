"""The ``carm`` dataset recipe: C-arm views of CTs with their pose, material masks and landmarks.

Plan
----
:func:`plan_carm` draws every view's pose up front.  View ``i`` (0-based, over the whole
dataset) belongs to CT ``i % len(cts)`` and draws from ``numpy.random.default_rng([seed, i])``,
in this order: ``primary ~ U(primary)``, ``secondary ~ U(secondary)``, ``sid ~ U(sid)``,
``sdd ~ U(sdd)``, an isocentre offset ``~ U(-j, j)`` per CT axis (``j = iso_jitter_mm``) added
to the volume centre.  ``inplane`` is 0 and the principal point is the detector centre.  So a
view's pose depends on the seed and its index only: a longer dataset of the same seed starts
with the same views.  Tasks are blocks of ``block`` views of one CT.

Outputs of view ``i`` (folder ``views/<i:06d>/``)
-------------------------------------------------
``image.png``
    16-bit grayscale PNG, ``rint(clip(t, 0, 1) * 65535)`` of ``t``: the transmission
    ``exp(-p)`` of the line integral ``p`` for ``model="attenuation"`` (default), ``I / I0``
    for ``physics`` (no noise), and for ``lut`` the thesis brightness ``image / 255`` (body
    bright, air dark: the other way round).
``pose.json``
    The view's :class:`synxray.carm.Geometry` (:meth:`~synxray.carm.Geometry.save`; the
    isocentre is stated in CT-frame mm, so the file alone fixes the view).
``mask_<material>.png`` and ``length_<material>.npy``
    For each material of :meth:`synxray.physics.materials.MaterialModel.default` (air, lung,
    soft_tissue, bone): the line length in mm through it, float32 (H, W), and the binary
    mask ``length > 0`` as uint8 0/255.  The lengths are the attenuation line integral of the
    material's HU fraction (its linear ramp between neighbouring materials) inside the CT box:
    an approximate segmentation from HU, not a label volume.  Air outside the CT box is not
    counted.
``landmarks.json``
    ``{"points": [[row, col, visible], ...]}`` per given landmark (CT-frame mm): the continuous
    pixel coordinate ``Geometry.matrix`` gives (pixel centres at integers), ``visible`` 1 when the
    point lies in front of the source and within the detector (``-0.5 <= row < H - 0.5``, likewise
    columns), else 0.

Every file is written atomically and recorded with its sha256 in the manifest, so
:func:`synxray.datasets.verify_dataset` and a resumed :func:`synxray.datasets.build` treat the
recipe as the others.
"""

from __future__ import annotations

import io
import json
import math
import threading

import numpy as np

from synxray._shared.checks import check_number
from synxray.datasets.recipes import Plan

__all__ = ["plan_carm", "run_carm_task", "CARM_MODELS", "MATERIALS", "MAX_VIEWS", "view_pose", "project_landmarks"]

#: Render models the recipe accepts.
CARM_MODELS = ("attenuation", "lut", "physics")
#: Materials of the masks (the default physics material model, in HU order).
MATERIALS = ("air", "lung", "soft_tissue", "bone")
#: Most views one plan may hold.
MAX_VIEWS = 1_000_000

_CACHE: dict = {}
_CACHE_LOCK = threading.Lock()


def _range(name, v, lo_ok=None, positive=False):
    try:
        lo, hi = (float(x) for x in v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (min, max) pair of numbers, got {v!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} must be finite, got ({lo:g}, {hi:g})")
    if lo > hi:
        raise ValueError(f"{name} has min {lo:g} > max {hi:g}; give (min, max)")
    if positive and lo <= 0:
        raise ValueError(f"{name} must be positive, got min {lo:g}")
    if lo_ok is not None and (lo < lo_ok[0] or hi > lo_ok[1]):
        raise ValueError(f"{name} ({lo:g}, {hi:g}) leaves [{lo_ok[0]:g}, {lo_ok[1]:g}]")
    return [lo, hi]


def _int(name, v, lo=1, hi=None):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo or (hi is not None and v > hi):
        bound = f" and at most {hi}" if hi is not None else ""
        raise ValueError(f"{name} must be an integer of at least {lo}{bound}, got {v!r}")
    return int(v)


def _ct_info(spec) -> dict:
    """Shape, spacing and HU digest of a CT source (loads it; cached per process)."""
    hu, spacing = _load_hu(spec)
    from synxray.datasets.manifest import sha256_bytes

    return {"ct": str(spec), "shape": list(hu.shape), "spacing": list(spacing), "hu_sha256": sha256_bytes(hu.tobytes())}


def _load_hu(spec):
    key = ("hu", str(spec))
    with _CACHE_LOCK:
        got = _CACHE.get(key)
    if got is None:
        from synxray.datasets.sources import load_ct_source

        _, spacing, _, hu = load_ct_source(str(spec), hu=True)
        got = (np.ascontiguousarray(hu, dtype=np.float32), tuple(float(s) for s in spacing))
        with _CACHE_LOCK:
            while len([k for k in _CACHE if k[0] == "hu"]) >= 2:
                _CACHE.pop(next(k for k in _CACHE if k[0] == "hu"))
            _CACHE[key] = got
    return got


def view_pose(seed: int, index: int, info: dict, config: dict):
    """The :class:`synxray.carm.Geometry` of view ``index`` (module docstring: the draw order)."""
    from synxray.carm.geometry import Geometry

    r = config["ranges"]
    rng = np.random.default_rng([int(seed), int(index)])
    primary = float(rng.uniform(*r["primary"]))
    secondary = float(rng.uniform(*r["secondary"]))
    sid = float(rng.uniform(*r["sid"]))
    sdd = float(rng.uniform(*r["sdd"]))
    j = float(config["iso_jitter_mm"])
    offset = rng.uniform(-j, j, size=3) if j > 0 else np.zeros(3)
    centre = (np.asarray(info["shape"], np.float64) - 1.0) * 0.5 * np.asarray(info["spacing"], np.float64)
    pitch = float(info["pitch_mm"])
    return Geometry(
        detector_shape=tuple(config["detector_shape"]),
        pixel_pitch=(pitch, pitch),
        sid=sid,
        sdd=sdd,
        primary=primary,
        secondary=secondary,
        isocenter=tuple(float(c) for c in centre + offset),
    )


def _default_pitch(info, config) -> float:
    """Pitch (mm) whose detector spans the CT box diagonal at the largest magnification of the ranges."""
    ext = (np.asarray(info["shape"], np.float64) - 1.0) * np.asarray(info["spacing"], np.float64)
    diag = float(np.linalg.norm(ext)) + 2.0 * math.sqrt(3.0) * float(config["iso_jitter_mm"])
    mag = config["ranges"]["sdd"][1] / config["ranges"]["sid"][0]
    return round(max(diag, 1.0) * mag / min(config["detector_shape"]), 4)


def _check_plan(cts, n_views, seed, block, model, primary, secondary, sid, sdd, iso_jitter_mm, shape, pitch, landmarks):
    """:func:`plan_carm`'s arguments checked, one line each: ``(n_views, seed, block, ranges, (H, W), points)``."""
    n_views = _int("n_views", n_views, 1, MAX_VIEWS)
    seed = _int("seed", seed, 0)
    block = _int("block", block, 1)
    if not isinstance(model, str) or model not in CARM_MODELS:
        raise ValueError(f"unknown model {model!r}; choose one of {', '.join(CARM_MODELS)}")
    ranges = {
        "primary": _range("primary", primary, (-180.0, 180.0)),
        "secondary": _range("secondary", secondary, (-90.0, 90.0)),
        "sid": _range("sid", sid, positive=True),
        "sdd": _range("sdd", sdd, positive=True),
    }
    if ranges["sdd"][0] < ranges["sid"][1]:
        raise ValueError(
            f"sdd min {ranges['sdd'][0]:g} mm is less than sid max {ranges['sid'][1]:g} mm; the detector must lie "
            "beyond the isocentre for every pose"
        )
    check_number(iso_jitter_mm, "iso_jitter_mm must be a finite number >= 0", lo=0.0)
    try:
        H, W = (int(d) for d in shape)
        ok = all(isinstance(d, (int, np.integer)) and not isinstance(d, bool) for d in shape)
    except (TypeError, ValueError):
        ok = False
    if not ok or not (8 <= H <= 4096 and 8 <= W <= 4096):
        raise ValueError(f"detector_shape must be two integers from 8 to 4096, got {shape!r}")
    if pitch is not None:
        check_number(pitch, "pitch_mm must be a positive number", positive=True)
    if isinstance(cts, (str, bytes)) or not cts:
        raise ValueError("cts must be a non-empty list of CT sources")
    pts = None
    if landmarks is not None:
        try:
            pts = np.asarray(landmarks, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("landmarks must be a (K, 3) list of numbers (CT-frame mm)") from None
        if pts.ndim != 2 or pts.shape[1] != 3 or not np.isfinite(pts).all():
            raise ValueError(f"landmarks must be a finite (K, 3) list (CT-frame mm), got shape {pts.shape}")
    return n_views, seed, block, ranges, (H, W), pts


def _plan_tasks(sources, config, pts):
    """The tasks of a plan: each CT's views (every ``len(sources)``-th view) in blocks, a pose drawn per view."""
    n_views, seed, block, model = config["n_views"], config["seed"], config["block"], config["model"]
    H, W = config["detector_shape"]
    tasks = []
    for s, info in enumerate(sources):
        mine = list(range(s, n_views, len(sources)))
        for b in range(0, len(mine), block):
            idx = mine[b : b + block]
            poses = [view_pose(seed, i, info, config).to_dict() for i in idx]
            records, files = [], []
            for i in idx:
                names = _view_files(i, pts is not None)
                files += [{"path": p} for p in names.values()]
                sizes = {k: [H, W] for k in names if k == "image" or k.startswith("mask_")}
                records.append({"split": "train", "index": i, "series": s, "files": names, "sizes": sizes})
            tasks.append(
                {
                    "id": f"carm-ct{s}-{b // block:05d}",
                    "recipe": "carm",
                    "series": s,
                    "views": idx,
                    "angles": [[p["primary"], p["secondary"]] for p in poses],  # one per view (progress counts)
                    "poses": poses,
                    "source": info,
                    "model": model,
                    "landmarks": config["landmarks"],
                    "files": files,
                    "records": records,
                }
            )
    return tasks


def plan_carm(
    cts,
    n_views,
    seed,
    *,
    primary=(-40, 40),
    secondary=(-20, 20),
    sid=(700, 800),
    sdd=(1100, 1300),
    iso_jitter_mm=10.0,
    detector_shape=(128, 128),
    pitch_mm=None,
    model="attenuation",
    landmarks=None,
    block=8,
) -> Plan:
    """Plan ``n_views`` C-arm views of ``cts`` from one seed (module docstring: poses and outputs).

    Parameters
    ----------
    cts : list of str
        CT sources as ``synxray dataset --ct`` takes them (DICOM folder, NIfTI, ``.npy`` HU or
        gray volume, ``phantom:N``); each is read once here for its shape and spacing.
    n_views : int
        Views in all, 1 to :data:`MAX_VIEWS`, assigned to the CTs in turn.
    seed : int
        Non-negative; view ``i`` draws from ``default_rng([seed, i])``.
    primary, secondary : (float, float)
        Angle ranges in degrees, within [-180, 180] and [-90, 90].
    sid, sdd : (float, float)
        Source-isocentre and source-detector distance ranges in mm; ``sdd`` min must be at least
        ``sid`` max (the detector beyond the isocentre for every draw).
    iso_jitter_mm : float
        Isocentre offset from the volume centre, uniform in ``[-j, j]`` per axis (mm, >= 0).
    detector_shape : (int, int)
        Detector rows and columns, each 8 to 4096.
    pitch_mm : float, optional
        Pixel pitch; default per CT, the detector spans its box diagonal (plus the jitter) at the
        largest magnification ``max(sdd) / min(sid)``.
    model : {"attenuation", "lut", "physics"}
    landmarks : array_like (K, 3), optional
        Points in CT-frame mm, each inside every CT's box.
    block : int
        Views per task.

    Raises
    ------
    ValueError
        One line naming the bad argument.
    """
    n_views, seed, block, ranges, (H, W), pts = _check_plan(
        cts,
        n_views,
        seed,
        block,
        model,
        primary,
        secondary,
        sid,
        sdd,
        iso_jitter_mm,
        detector_shape,
        pitch_mm,
        landmarks,
    )
    config = {
        "recipe": "carm",
        "cts": [str(c) for c in cts],
        "n_views": n_views,
        "seed": seed,
        "block": block,
        "model": model,
        "ranges": ranges,
        "iso_jitter_mm": float(iso_jitter_mm),
        "detector_shape": [H, W],
        "image_size": H,  # read by the generator's task context
        "pitch_mm": None if pitch_mm is None else float(pitch_mm),
        "landmarks": None if pts is None else pts.tolist(),
        "materials": list(MATERIALS),
        "image": "uint16 PNG of rint(clip(transmission, 0, 1) * 65535)",
    }
    sources = []
    for s, spec in enumerate(cts):
        info = _ct_info(spec)
        info["pitch_mm"] = config["pitch_mm"] if pitch_mm is not None else _default_pitch(info, config)
        if pts is not None:
            hi = (np.asarray(info["shape"], np.float64) - 1.0) * np.asarray(info["spacing"], np.float64)
            out = np.nonzero(((pts < 0) | (pts > hi)).any(axis=1))[0]
            if out.size:
                raise ValueError(
                    f"landmark {int(out[0])} {pts[out[0]].tolist()} mm lies outside CT {s} ({spec}), whose box is "
                    f"[0, {hi.tolist()}] mm"
                )
        sources.append(info)
    tasks = _plan_tasks(sources, config, pts)
    return Plan("carm", config, sources, tasks)


def _view_files(i: int, landmarks: bool) -> dict:
    d = f"views/{i:06d}"
    names = {"image": f"{d}/image.png", "pose": f"{d}/pose.json"}
    for m in MATERIALS:
        names[f"mask_{m}"] = f"{d}/mask_{m}.png"
        names[f"length_{m}"] = f"{d}/length_{m}.npy"
    if landmarks:
        names["landmarks"] = f"{d}/landmarks.json"
    return names


def project_landmarks(geometry, points_mm, shape, spacing) -> np.ndarray:
    """Pixel ``(row, col, visible)`` of CT-frame mm points through ``geometry``, float64 (K, 3).

    ``row, col`` from :meth:`synxray.carm.Geometry.matrix` (pixel centres at integers);
    ``visible`` 1.0 when the depth is positive (in front of the source; always for parallel) and
    the point falls on the detector (``-0.5 <= row < H - 0.5``, likewise columns), else 0.0.
    """
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    P = geometry.matrix(shape, spacing)
    vox = np.concatenate([pts / np.asarray(spacing, np.float64), np.ones((len(pts), 1))], axis=1)
    h = vox @ P.T
    d = h[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        row, col = h[:, 0] / d, h[:, 1] / d
    H, W = geometry.detector_shape
    vis = (d > 0) & (row >= -0.5) & (row < H - 0.5) & (col >= -0.5) & (col < W - 0.5)
    row = np.where(d > 0, row, np.nan)
    col = np.where(d > 0, col, np.nan)
    return np.stack([row, col, vis.astype(np.float64)], axis=1)


def transmission_u16(t) -> np.ndarray:
    """``rint(clip(t, 0, 1) * 65535)`` as uint16."""
    return np.rint(np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0) * 65535.0).astype(np.uint16)


def _png16_bytes(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img, dtype=np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def material_volumes(hu) -> dict:
    """Per material of :data:`MATERIALS`: the HU fraction volume, float32, from the default material model."""
    from synxray.physics.materials import MaterialModel

    frac = MaterialModel.default().fractions(hu)
    return {m: np.ascontiguousarray(frac[k], dtype=np.float32) for k, m in enumerate(MATERIALS)}


def _projectors(spec, model):
    """Resident projectors of one CT: the image model and one attenuation projector per material (cached)."""
    key = ("proj", str(spec), model)
    with _CACHE_LOCK:
        got = _CACHE.get(key)
    if got is not None:
        return got
    from synxray.carm import CarmProjector, PreparedVolume

    hu, spacing = _load_hu(spec)
    prepared = PreparedVolume(hu, spacing=spacing)
    image = CarmProjector(prepared, model=model, device="cpu")
    # mu = mu_water * (1 + HU / 1000) with mu_water = 1/mm and HU = 1000 (f - 1): mu = f, the integral is mm
    masks = {
        m: CarmProjector(1000.0 * (f - 1.0), model="attenuation", spacing=spacing, mu_water=1.0, device="cpu")
        for m, f in material_volumes(hu).items()
    }
    got = (hu, spacing, image, masks)
    with _CACHE_LOCK:
        while len([k for k in _CACHE if k[0] == "proj"]) >= 1:  # one CT's projectors resident per process
            _CACHE.pop(next(k for k in _CACHE if k[0] == "proj"))
        _CACHE[key] = got
    return got


def render_transmission(proj, geometry) -> np.ndarray:
    """The image value ``t`` in 0..1 of one view (module docstring), float64 (H, W) on the host."""
    out = proj.render(geometry)
    img = out.image.cpu().numpy().astype(np.float64)
    if proj.model == "lut":
        return img / 255.0
    return img


def run_carm_task(task: dict, ctx: dict, lock) -> list[dict]:
    """Render and write one ``carm`` task; returns its records with ``sha256`` filled in.

    Called by :func:`synxray.datasets.generate.run_task` for tasks of the ``carm`` recipe, with the worker's
    lock around its resident projectors (``lock``, a ``threading.Lock``).
    """
    from pathlib import Path

    from synxray._shared.atomic import sync_files, write_bytes
    from synxray.carm.geometry import Geometry
    from synxray.datasets.lock import orphaned
    from synxray.datasets.manifest import png_bytes, sha256_bytes, sha256_file

    root = Path(ctx["root"])
    src = task["source"]
    with lock:
        hu, spacing, proj, masks = _projectors(src["ct"], task["model"])
        if sha256_bytes(hu.tobytes()) != src["hu_sha256"]:
            raise ValueError(f"CT {src['ct']} changed since the dataset was planned (its HU digest differs)")
        pts = None if task["landmarks"] is None else np.asarray(task["landmarks"], np.float64)
        sums = {}
        written = []
        for i, pose in zip(task["views"], task["poses"]):
            g = Geometry.from_dict(pose)
            names = _view_files(i, pts is not None)
            blobs = {"image": _png16_bytes(transmission_u16(render_transmission(proj, g)))}
            for m, mp in masks.items():
                length = mp.render(g).integral.cpu().numpy().astype(np.float32)
                buf = io.BytesIO()
                np.save(buf, length, allow_pickle=False)
                blobs[f"length_{m}"] = buf.getvalue()
                blobs[f"mask_{m}"] = png_bytes(np.where(length > 0, 255, 0).astype(np.uint8))
            if pts is not None:
                lm = project_landmarks(g, pts, hu.shape, spacing)
                rows = [[None if not np.isfinite(v) else float(v) for v in p[:2]] + [int(p[2])] for p in lm]
                blobs["landmarks"] = (json.dumps({"points": rows}, sort_keys=True) + "\n").encode()
            if orphaned():
                raise SystemExit("synxray dataset worker: the build that started me is gone; stopping")
            for k, data in blobs.items():
                write_bytes(root / names[k], data, durable=False)
                sums[names[k]] = sha256_bytes(data)
            g.save(root / names["pose"])
            sums[names["pose"]] = sha256_file(root / names["pose"])
            written += [root / p for p in names.values()]
        sync_files(written)
    out = []
    for r in task["records"]:
        r = dict(r)
        r["sha256"] = {k: sums[p] for k, p in r["files"].items()}
        out.append(r)
    return out
