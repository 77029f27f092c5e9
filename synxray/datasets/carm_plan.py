"""The ``carm`` dataset recipe: C-arm views of CTs with their pose, label masks, landmarks and needle.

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
``image.png`` (``image_format="png16"``, default), ``image.npy`` or ``image.tiff``
    The image value ``t``: the transmission ``exp(-p)`` of the line integral ``p`` for
    ``model="attenuation"`` (default), ``I / I0`` for ``physics`` (look ``transmission``; with
    ``noise`` the Poisson draw of the view's ``noise_seed``), and for ``lut`` the thesis
    brightness ``image / 255`` (body bright, air dark: the other way round).  ``png16``: a
    16-bit grayscale PNG of ``rint(clip(t, 0, 1) * 65535)``; ``npy`` and ``tiff``: ``t`` as
    float32 (H, W), unclipped.
``pose.json``
    The view's :class:`synxray.carm.Geometry` (:meth:`~synxray.carm.Geometry.save`; the
    isocentre is stated in CT-frame mm, so the file alone fixes the view).
``mask_<name>.png`` and ``length_<name>.npy``
    The line length in mm through a label, float32 (H, W), and the binary mask ``length > 0``
    as uint8 0/255.  With a label volume (``labels``): one pair per non-zero label value
    ``<name>`` (the union over the CTs; a value a CT lacks gives zeros), the length being the
    attenuation line integral (1/mm, ``method="ray"``: trilinear samples every half voxel) of
    the label's 0/1 indicator: the chord through the label's voxels (their outer faces), to the
    interpolation, which rounds the label's edges and corners off within half a voxel.  Without one: per material of
    :meth:`synxray.physics.materials.MaterialModel.default` (air, lung, soft_tissue, bone), the
    integral of the material's HU fraction (its linear ramp between neighbouring materials)
    inside the CT box: an approximate segmentation from HU.  Air outside the CT box is not
    counted.
``landmarks.json``
    ``{"points": [[row, col, visible], ...]}`` per given landmark (CT-frame mm): the continuous
    pixel coordinate ``Geometry.matrix`` gives (pixel centres at integers), ``visible`` 1 when the
    point lies in front of the source and within the detector (``-0.5 <= row < H - 0.5``, likewise
    columns), else 0.
``needle_chord.npy``
    With a ``needle``: the exact chord (mm) of each pixel's ray through it
    (:func:`synxray.carm.needle.needle_chord`), float32 (H, W).  The needle is in the image too.

The manifest record of a view holds its ``noise_seed``: ``default_rng([seed, i, 1])``'s first
``integers(0, 2**31 - 1)`` (:func:`view_noise_seed`), passed to the physics render, so a rerun
gives the same bytes and ``synxray carm --geometry pose.json --seed <noise_seed>`` the same image.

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

__all__ = [
    "plan_carm",
    "run_carm_task",
    "CARM_MODELS",
    "IMAGE_FORMATS",
    "MATERIALS",
    "MAX_LABELS",
    "MAX_VIEWS",
    "load_labels",
    "view_pose",
    "view_noise_seed",
    "project_landmarks",
]

#: Render models the recipe accepts.
CARM_MODELS = ("attenuation", "lut", "physics")
#: Materials of the masks (the default physics material model, in HU order).
MATERIALS = ("air", "lung", "soft_tissue", "bone")
#: Most views one plan may hold.
MAX_VIEWS = 1_000_000
#: Image file formats: 16-bit PNG, float32 NumPy, float32 TIFF.
IMAGE_FORMATS = {"png16": "image.png", "npy": "image.npy", "tiff": "image.tiff"}
#: Most distinct non-zero values a label volume may hold (one mask and length file each per view).
MAX_LABELS = 64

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


def _read_label_file(spec):
    """``(labels, spacing or None)`` of a label source, its axes (slice, row, column) as the CT loader reads them."""
    from pathlib import Path

    path = Path(str(spec))
    name = path.name.lower()
    if not path.exists():
        raise ValueError(f"labels {str(spec)!r}: no such file or folder; give a NIfTI, .npy or DICOM series label map")
    if name.endswith(".npy"):
        try:
            return np.load(path, allow_pickle=False), None
        except (OSError, ValueError) as exc:
            raise ValueError(f"labels {str(spec)!r}: cannot read the .npy array ({exc})") from None
    if name.endswith((".nii", ".nii.gz")):
        import nibabel as nib

        try:
            img = nib.load(str(path))
            data = np.asanyarray(img.dataobj)
        except Exception as exc:  # nibabel raises many types for a damaged file
            msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise ValueError(f"labels {str(spec)!r}: cannot read the NIfTI file ({msg})") from None
        if data.ndim == 4 and data.shape[3] == 1:
            data = data[..., 0]
        if data.ndim != 3:
            raise ValueError(f"labels {str(spec)!r}: the NIfTI image has shape {data.shape}; a 3-D label map is needed")
        zooms = np.linalg.norm(np.asarray(img.affine, np.float64)[:3, :3], axis=0)
        # the CT loader's order for NIfTI: voxel axes (k, j, i) as (slice, row, column)
        return np.transpose(data, (2, 1, 0)), (float(zooms[2]), float(zooms[1]), float(zooms[0]))
    if path.is_dir():
        from synxray.ct.load import load_ct

        vol = load_ct(str(path), resample="none")  # an integer map is never interpolated
        if vol.hu is None:
            raise ValueError(f"labels {str(spec)!r}: the DICOM series holds no stored values (gray images only)")
        return vol.hu, tuple(float(x) for x in vol.spacing)
    raise ValueError(f"labels {str(spec)!r}: unknown type; give a .nii/.nii.gz, .npy or a DICOM series folder")


def _to_isotropic_slices(data, lab_spacing, shape, spacing):
    """A label map on a CT's native, evenly spaced slices taken to the CT's isotropic slices, nearest slice.

    The CT loader resamples such slices (gap ``g``) to the in-plane spacing ``s``: slice ``k`` of
    the CT lies at ``k * s / g`` native slices.  When the label map's header says it is on those
    native slices (same rows, columns and in-plane spacing, ``g > s``, and the CT's slice count is
    ``floor((n - 1) g / s) + 1``), slice ``k`` of the result is native slice ``floor(k s / g + 0.5)``;
    otherwise the map is returned as it is.
    """
    if lab_spacing is None or data.ndim != 3 or tuple(data.shape) == tuple(int(n) for n in shape):
        return data, lab_spacing
    g, s = float(lab_spacing[0]), float(spacing[0])
    same_plane = tuple(data.shape[1:]) == tuple(int(n) for n in shape[1:]) and np.allclose(
        lab_spacing[1:], spacing[1:], rtol=1e-3, atol=1e-6
    )
    n = data.shape[0]
    if not (same_plane and g > s * (1 + 1e-6) and n >= 2 and int(math.floor((n - 1) * g / s + 1e-6)) + 1 == shape[0]):
        return data, lab_spacing
    k = np.floor(np.arange(int(shape[0])) * s / g + 0.5).astype(np.int64)
    return data[np.minimum(k, n - 1)], (s, *lab_spacing[1:])


def load_labels(spec, shape, spacing, what="labels") -> np.ndarray:
    """An integer label volume checked against its CT: int32 (n, h, w), 0 = no label.

    Parameters
    ----------
    spec : str
        NIfTI (``.nii``, ``.nii.gz``; voxel axes (k, j, i) read as (slice, row, column), as the CT
        loader reads a NIfTI CT), ``.npy`` of integers (taken at the CT's spacing), or a DICOM
        series folder of integer values (a DICOM-SEG-like map, slices as stored).  A NIfTI or
        DICOM map on the CT's native, evenly spaced slices, which the CT loader resampled to
        isotropic voxels, is taken to the CT's slices by the nearest slice
        (:func:`_to_isotropic_slices`).
    shape, spacing : sequence of 3
        The CT as the recipe loads it (voxels; mm per voxel).
    what : str
        The name the error messages give the source.

    Raises
    ------
    ValueError
        One line: unreadable, not 3-D integers, a shape or spacing other than the CT's, values
        outside 0 .. 2**31 - 1, more than :data:`MAX_LABELS` values.
    """
    data, lab_spacing = _read_label_file(spec)
    data = np.asarray(data)
    if data.ndim != 3:
        raise ValueError(f"{what} {str(spec)!r}: shape {data.shape} is not 3-D; a (slice, row, column) map is needed")
    if data.dtype.kind not in "biuf":
        raise ValueError(f"{what} {str(spec)!r}: dtype {data.dtype} is not numeric; store integer labels")
    if data.dtype.kind == "f" and not (np.isfinite(data).all() and np.array_equal(data, np.rint(data))):
        raise ValueError(f"{what} {str(spec)!r}: the values are not all integers; store an integer label map")
    data, lab_spacing = _to_isotropic_slices(data, lab_spacing, shape, spacing)
    if tuple(data.shape) != tuple(int(n) for n in shape):
        raise ValueError(
            f"{what} {str(spec)!r}: shape {tuple(data.shape)} differs from the CT's {tuple(int(n) for n in shape)} "
            "(slice, row, column, as loaded: DICOM/NIfTI resampled to isotropic voxels); give the label map on the "
            "CT's voxel grid"
        )
    if lab_spacing is not None and not np.allclose(lab_spacing, spacing, rtol=1e-3, atol=1e-6):
        raise ValueError(
            f"{what} {str(spec)!r}: spacing {tuple(round(v, 6) for v in lab_spacing)} mm differs from the CT's "
            f"{tuple(round(float(v), 6) for v in spacing)} mm; resample the label map to the CT's voxel grid"
        )
    lo, hi = (float(data.min()), float(data.max())) if data.size else (0.0, 0.0)
    if lo < 0 or hi > 2**31 - 1:
        raise ValueError(f"{what} {str(spec)!r}: values {lo:g} .. {hi:g} leave 0 .. 2**31 - 1 (0 = no label)")
    labels = np.ascontiguousarray(data, dtype=np.int32)
    n = np.unique(labels).size
    if n - 1 > MAX_LABELS:
        raise ValueError(f"{what} {str(spec)!r}: {n - 1} label values, more than {MAX_LABELS}; merge labels first")
    return labels


def _labels_of(spec, shape, spacing, what="labels"):
    """:func:`load_labels` cached per process (a worker renders many views of one CT)."""
    key = ("labels", str(spec), tuple(shape), tuple(spacing))
    with _CACHE_LOCK:
        got = _CACHE.get(key)
    if got is None:
        got = load_labels(spec, shape, spacing, what)
        with _CACHE_LOCK:
            while len([k for k in _CACHE if k[0] == "labels"]) >= 1:
                _CACHE.pop(next(k for k in _CACHE if k[0] == "labels"))
            _CACHE[key] = got
    return got


def view_noise_seed(seed: int, index: int) -> int:
    """The noise seed of view ``index``: ``default_rng([seed, index, 1]).integers(0, 2**31 - 1)``."""
    return int(np.random.default_rng([int(seed), int(index), 1]).integers(0, 2**31 - 1))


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


_PHYSICS_KEYS = ("kvp", "energy_kev", "mas", "noise")


def _check_physics(model, physics):
    """The physics options as stored in the plan (``None`` for other models), checked; one line each."""
    if physics is None or physics == {}:
        physics = {}
    if not isinstance(physics, dict):
        raise ValueError(f"physics must be a dict of {', '.join(_PHYSICS_KEYS)}, got {type(physics).__name__}")
    if model != "physics":
        if physics:
            raise ValueError(f"physics options {', '.join(sorted(physics))} need model='physics'")
        return None
    bad = sorted(set(physics) - set(_PHYSICS_KEYS))
    if bad:
        raise ValueError(f"unknown physics option {bad[0]!r}; choose from {', '.join(_PHYSICS_KEYS)}")
    out = {"kvp": None, "energy_kev": None, "mas": 1.0, "noise": bool(physics.get("noise", False))}
    for k in ("kvp", "energy_kev", "mas"):
        if physics.get(k) is not None:
            out[k] = float(check_number(physics[k], f"physics {k} must be a positive number", positive=True))
    if out["kvp"] is not None and out["energy_kev"] is not None:
        raise ValueError("physics: give kvp (a SpekPy tube spectrum) or energy_kev (monochromatic), not both")
    _spectrum(out)  # no SpekPy: fails here, before any file is written
    return out


def _spectrum(physics):
    from synxray.carm.physics import DEFAULT_KVP, MONO_FLUENCE, default_spectrum
    from synxray.physics import Spectrum

    if physics["energy_kev"] is not None:
        return Spectrum.monochromatic(physics["energy_kev"], fluence=MONO_FLUENCE)
    kvp = DEFAULT_KVP if physics["kvp"] is None else physics["kvp"]
    try:
        return default_spectrum(kvp)
    except ImportError as exc:
        raise ValueError(f"{exc}; or give a monochromatic beam (physics energy_kev, CLI --energy KEV)") from None


def _check_needle(needle):
    """The needle as a plan dict (hub, tip, radius, mu, tip_length), or None."""
    if needle is None:
        return None
    from synxray.carm.needle import Needle

    if isinstance(needle, dict):
        needle = Needle(**needle)
    if not isinstance(needle, Needle):
        raise ValueError(f"needle must be a synxray.carm.Needle or its dict, got {type(needle).__name__}")
    return {
        "hub": list(needle.hub),
        "tip": list(needle.tip),
        "radius": needle.radius,
        "mu": needle.mu,
        "tip_length": needle.tip_length,
    }


def _check_labels(labels, n_cts):
    """One label source (or None) per CT."""
    if labels is None:
        return [None] * n_cts
    if isinstance(labels, (str, bytes)) or hasattr(labels, "__fspath__"):
        labels = [labels]
    labels = [None if x is None else str(x) for x in labels]
    if len(labels) != n_cts:
        raise ValueError(f"labels gives {len(labels)} label maps for {n_cts} CTs; give one per CT (in the CT order)")
    return labels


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
            seeds = [view_noise_seed(seed, i) for i in idx]
            for i, ns in zip(idx, seeds):
                names = _view_files(i, pts is not None, config)
                files += [{"path": p} for p in names.values()]
                sizes = {k: [H, W] for k, p in names.items() if p.endswith(".png")}
                rec = {"split": "train", "index": i, "series": s, "files": names, "sizes": sizes, "noise_seed": ns}
                records.append(rec)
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
                    "physics": config["physics"],
                    "needle": config["needle"],
                    "image_format": config["image_format"],
                    "masks": config["materials"],
                    "noise_seeds": seeds,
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
    labels=None,
    image_format="png16",
    physics=None,
    needle=None,
    masks=True,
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
    labels : str or list of (str or None), optional
        One integer label volume per CT (:func:`load_labels`: NIfTI, ``.npy`` or DICOM series, on the
        CT's voxel grid); its non-zero values give the masks.  Default: the approximate material masks.
        Every CT needs one when any has one.
    image_format : {"png16", "npy", "tiff"}
        16-bit PNG of the clipped image, or the float32 image (module docstring).
    physics : dict, optional
        ``model="physics"`` only: ``kvp`` (SpekPy tube spectrum, default 120) or ``energy_kev``
        (monochromatic at the default spectrum's fluence), ``mas`` (default 1), ``noise`` (Poisson,
        seeded per view; default False).
    needle : synxray.carm.Needle or dict, optional
        A needle (CT-frame mm) in every view; its chord is written per view.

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
    if not isinstance(image_format, str) or image_format not in IMAGE_FORMATS:
        raise ValueError(f"unknown image_format {image_format!r}; choose one of {', '.join(IMAGE_FORMATS)}")
    physics = _check_physics(model, physics)
    needle = _check_needle(needle)
    if not isinstance(masks, bool):
        raise ValueError(f"masks must be True or False, got {masks!r}")
    label_specs = _check_labels(labels, len(cts))
    if not masks and any(x is not None for x in label_specs):
        raise ValueError("labels are written as masks: give labels or masks=False (--no-masks), not both")
    if any(x is not None for x in label_specs) and any(x is None for x in label_specs):
        raise ValueError("labels: give a label map for every CT, or for none (the masks would differ per CT)")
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
        "mask_source": "materials (approximate, from HU)",
        "image_format": image_format,
        "image": {
            "png16": "uint16 PNG of rint(clip(t, 0, 1) * 65535)",
            "npy": "float32 .npy of t",
            "tiff": "float32 TIFF of t",
        }[image_format],
        "physics": physics,
        "needle": needle,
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
        if label_specs[s] is not None:
            lab = _labels_of(label_specs[s], info["shape"], info["spacing"], f"labels of CT {s}")
            from synxray.datasets.manifest import sha256_bytes

            values = [int(v) for v in np.unique(lab) if v != 0]
            info["labels"] = {"path": label_specs[s], "sha256": sha256_bytes(lab.tobytes()), "values": values}
        sources.append(info)
    if not masks:  # images, poses, landmarks and needle only: one render a view
        config["materials"] = []
        config["mask_source"] = "none (masks=False)"
    if label_specs[0] is not None:
        config["materials"] = [str(v) for v in sorted({v for x in sources for v in x["labels"]["values"]})]
        config["mask_source"] = "label volume"
        config["labels"] = label_specs
    tasks = _plan_tasks(sources, config, pts)
    return Plan("carm", config, sources, tasks)


def _view_files(i: int, landmarks: bool, config=None) -> dict:
    """File names of view ``i``: key (``image``, ``pose``, ``mask_<name>``, ...) -> path in the dataset."""
    config = config or {}
    d = f"views/{i:06d}"
    names = {"image": f"{d}/{IMAGE_FORMATS[config.get('image_format', 'png16')]}", "pose": f"{d}/pose.json"}
    for m in config.get("materials", MATERIALS):
        names[f"mask_{m}"] = f"{d}/mask_{m}.png"
        names[f"length_{m}"] = f"{d}/length_{m}.npy"
    if landmarks:
        names["landmarks"] = f"{d}/landmarks.json"
    if config.get("needle") is not None:
        names["needle_chord"] = f"{d}/needle_chord.npy"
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


class _LabelProjector:
    """The attenuation projector of one label's 0/1 indicator, cropped to the label's box.

    The crop keeps two zero voxels around the label (the indicator is 0 there in the full volume
    too), and :meth:`length` moves the isocentre by the crop's corner, so the rays meet the same
    voxels as in the full volume.  Rays sample the trilinear indicator every half voxel
    (``method="ray"``): the line length in mm.
    """

    def __init__(self, indicator, spacing):
        from synxray.carm import CarmProjector

        self.spacing = tuple(float(v) for v in spacing)
        idx = np.nonzero(indicator)
        self.empty = idx[0].size == 0
        if self.empty:
            return
        lo = np.array([int(a.min()) for a in idx]) - 2
        hi = np.array([int(a.max()) for a in idx]) + 3
        pad_lo = np.maximum(-lo, 0)
        pad_hi = np.maximum(hi - np.asarray(indicator.shape), 0)
        sl = tuple(slice(max(int(a), 0), int(b)) for a, b in zip(lo, hi))
        crop = np.pad(indicator[sl].astype(np.float32), list(zip(pad_lo.tolist(), pad_hi.tolist())))
        self.shift_mm = lo.astype(np.float64) * np.asarray(self.spacing)
        # mu = mu_water * (1 + HU / 1000) with mu_water = 1/mm and HU = 1000 (f - 1): mu = f, the integral is mm
        self.proj = CarmProjector(
            1000.0 * (crop - 1.0), model="attenuation", spacing=spacing, mu_water=1.0, device="cpu", method="ray"
        )

    def length(self, geometry) -> np.ndarray:
        """Line length (mm) through the label per pixel, float32 (H, W)."""
        from synxray.carm.geometry import Geometry

        if self.empty:
            return np.zeros(geometry.detector_shape, np.float32)
        iso = np.asarray(geometry.isocenter, np.float64) - self.shift_mm
        g = Geometry.from_dict({**geometry.to_dict(), "isocenter": [float(v) for v in iso]})
        return self.proj.render(g).integral.cpu().numpy().astype(np.float32)


class _MaterialProjector:
    """The attenuation projector of one material's HU fraction (over the whole CT box)."""

    def __init__(self, fraction, spacing):
        from synxray.carm import CarmProjector

        # mu = mu_water * (1 + HU / 1000) with mu_water = 1/mm and HU = 1000 (f - 1): mu = f, the integral is mm
        self.proj = CarmProjector(
            1000.0 * (fraction - 1.0), model="attenuation", spacing=spacing, mu_water=1.0, device="cpu"
        )

    def length(self, geometry) -> np.ndarray:
        """Line length (mm) through the material per pixel, float32 (H, W)."""
        return self.proj.render(geometry).integral.cpu().numpy().astype(np.float32)

    def render(self, geometry):
        """The projector's :class:`~synxray.carm.CarmImage` (``integral``: the length in mm, as a tensor)."""
        return self.proj.render(geometry)


def _image_projector(prepared, model, physics):
    from synxray.carm import CarmProjector

    if model != "physics":
        return CarmProjector(prepared, model=model, device="cpu")
    physics = physics or {"kvp": None, "energy_kev": None, "mas": 1.0, "noise": False}
    return CarmProjector(
        prepared,
        model="physics",
        device="cpu",
        spectrum=_spectrum(physics),
        mas=physics["mas"],
        noise=bool(physics["noise"]),
        look="transmission",
    )


def _projectors(spec, model, physics=None, labels=None, masks=True):
    """Resident projectors of one CT (cached): ``(hu, spacing, image projector, {mask name: projector})``.

    ``physics``: the plan's physics options (``model="physics"``); ``labels``: the source's
    ``labels`` entry of the plan (path and values), else the material projectors.  Each mask
    projector's ``length(geometry)`` is the line length in mm, float32 (H, W).
    """
    key = ("proj", str(spec), model, json.dumps(physics, sort_keys=True), json.dumps(labels, sort_keys=True), masks)
    with _CACHE_LOCK:
        got = _CACHE.get(key)
    if got is not None:
        return got
    from synxray.carm import PreparedVolume

    hu, spacing = _load_hu(spec)
    prepared = PreparedVolume(hu, spacing=spacing)
    image = _image_projector(prepared, model, physics)
    if not masks:  # masks=False: no mask projector (each holds a float32 copy of the CT)
        masks = {}
    elif labels is None:
        masks = {m: _MaterialProjector(f, spacing) for m, f in material_volumes(hu).items()}
    else:
        from synxray.datasets.manifest import sha256_bytes

        lab = _labels_of(labels["path"], hu.shape, spacing)
        if sha256_bytes(lab.tobytes()) != labels["sha256"]:
            raise ValueError(f"label map {labels['path']} changed since the dataset was planned (its digest differs)")
        masks = {str(v): _LabelProjector(lab == v, spacing) for v in labels["values"]}
    got = (hu, spacing, image, masks)
    with _CACHE_LOCK:
        while len([k for k in _CACHE if k[0] == "proj"]) >= 1:  # one CT's projectors resident per process
            _CACHE.pop(next(k for k in _CACHE if k[0] == "proj"))
        _CACHE[key] = got
    return got


def _check_digest(hu, src) -> None:
    """The loaded CT is the planned one (its HU digest); hashed once per loaded volume and process, not per task
    (half a second for the chest CT's 493 MB, which cost more than a task's renders)."""
    from synxray.datasets.manifest import sha256_bytes

    key = ("digest", id(hu), src["hu_sha256"])
    with _CACHE_LOCK:
        if _CACHE.get(key) is hu:
            return
    if sha256_bytes(hu.tobytes()) != src["hu_sha256"]:
        raise ValueError(f"CT {src['ct']} changed since the dataset was planned (its HU digest differs)")
    with _CACHE_LOCK:
        for k in [k for k in _CACHE if k[0] == "digest"]:
            _CACHE.pop(k)
        _CACHE[key] = hu  # held with the key: the id stays this volume's


def render_transmission(proj, geometry, needle=None, seed=None) -> np.ndarray:
    """The image value ``t`` of one view (module docstring), float64 (H, W) on the host.

    ``needle`` (a :class:`synxray.carm.Needle`) is drawn in; ``seed`` is the physics noise seed
    of the view (:func:`view_noise_seed`), unused by the other models.
    """
    out = (
        proj.render(geometry, needle=needle, seed=seed)
        if proj.model == "physics"
        else proj.render(geometry, needle=needle)
    )
    img = out.image.cpu().numpy().astype(np.float64)
    if proj.model == "lut":
        return img / 255.0
    return img


def _npy_bytes(a) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def image_bytes(t, image_format: str) -> bytes:
    """The stored bytes of image value ``t`` (H, W) in ``image_format`` (module docstring)."""
    if image_format == "png16":
        return _png16_bytes(transmission_u16(t))
    a = np.ascontiguousarray(t, dtype=np.float32)
    if image_format == "npy":
        return _npy_bytes(a)
    import tifffile

    buf = io.BytesIO()
    tifffile.imwrite(buf, a)
    return buf.getvalue()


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
    fmt = task.get("image_format", "png16")
    names_cfg = {"image_format": fmt, "materials": task.get("masks", list(MATERIALS)), "needle": task.get("needle")}
    needle = None
    if task.get("needle") is not None:
        from synxray.carm.needle import Needle

        needle = Needle(**task["needle"])
    seeds = task.get("noise_seeds") or [None] * len(task["views"])
    with lock:
        hu, spacing, proj, masks = _projectors(
            src["ct"], task["model"], task.get("physics"), src.get("labels"), bool(names_cfg["materials"])
        )
        _check_digest(hu, src)
        pts = None if task["landmarks"] is None else np.asarray(task["landmarks"], np.float64)
        sums = {}
        written = []
        for i, pose, ns in zip(task["views"], task["poses"], seeds):
            g = Geometry.from_dict(pose)
            names = _view_files(i, pts is not None, names_cfg)
            blobs = {"image": image_bytes(render_transmission(proj, g, needle=needle, seed=ns), fmt)}
            for m in names_cfg["materials"]:
                mp = masks.get(m)
                length = mp.length(g) if mp is not None else np.zeros(g.detector_shape, np.float32)
                blobs[f"length_{m}"] = _npy_bytes(length)
                blobs[f"mask_{m}"] = png_bytes(np.where(length > 0, 255, 0).astype(np.uint8))
            if pts is not None:
                lm = project_landmarks(g, pts, hu.shape, spacing)
                rows = [[None if not np.isfinite(v) else float(v) for v in p[:2]] + [int(p[2])] for p in lm]
                blobs["landmarks"] = (json.dumps({"points": rows}, sort_keys=True) + "\n").encode()
            if needle is not None:
                from synxray.carm.geometry import pixel_rays
                from synxray.carm.needle import needle_chord

                blobs["needle_chord"] = _npy_bytes(
                    needle_chord(needle, *pixel_rays(g, hu.shape, spacing)).astype(np.float32)
                )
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
