"""Dataset sources: CT volumes fitted to the detector, and real radiographs.

CT specs
--------
``--ct`` accepts

- ``phantom`` or ``phantom:N``: the embedded head phantom, ``N`` voxels per
  axis (default 128);
- ``*.npy``: a ``uint8`` gray volume ``[n, h, w]`` (SPEC 1), isotropic;
- anything else (a DICOM folder, a NIfTI file, ...): read by
  :func:`synxray.load_ct` when that function is present (imported lazily).

Render geometry
---------------
Every view of a dataset is ``S x S`` detector bins with one bin per voxel
pitch (SPEC 2), and no view may be cropped, whatever the angle.  The volume is
therefore *resampled before rendering* (not the image after): its physical
box (shape times spacing, in mm) is scaled isotropically so that the box
diagonal spans ``S - 2`` voxel pitches; the diagonal bounds the projected
extent of the box in every direction, so every voxel lands on the detector
(``fit="diagonal"``, the default).  ``fit="axis"`` instead lets the longest
extent span ``S`` pitches, like the thesis's 512 x 512 slices rendered one
bin per pixel: the object fills the frame and oblique views lose corners.
Axes that shrink are area-averaged (``torch`` ``"area"``), axes that grow
interpolated linearly; both are deterministic on the CPU.  Other paths go
through :func:`synxray.load_ct` with its defaults (isotropic slice
interpolation, thesis HU window) and the chosen ``view``.  For the physics
model the HU volume is fitted the same way (:func:`fit_hu_volume`, float32,
no rounding); :func:`fitted_pitch` gives its voxel pitch in mm.  Rendering the
smaller volume is also faster than rendering the full one and resizing.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = [
    "parse_ct_spec",
    "load_ct_source",
    "fit_volume",
    "fit_hu_volume",
    "fitted_pitch",
    "fitted_shape",
    "FITS",
    "read_radiograph",
    "list_radiographs",
    "RADIOGRAPH_SUFFIXES",
]

#: File suffixes taken as radiographs by ``synxray dataset xray`` (besides DICOM files without one).
RADIOGRAPH_SUFFIXES = (".dcm", ".dicom", ".png", ".jpg", ".jpeg", ".tif", ".tiff")


def parse_ct_spec(spec: str) -> dict:
    """Describe a ``--ct`` argument without reading it.

    Returns
    -------
    dict
        ``{"kind": "phantom", "size": N}``, ``{"kind": "npy", "path": p}`` or
        ``{"kind": "ct", "path": p}``.

    Raises
    ------
    ValueError
        For a malformed phantom size or a path that does not exist.
    """
    spec = str(spec)
    if spec == "phantom" or spec.startswith("phantom:"):
        size = spec.partition(":")[2] or "128"
        try:
            n = int(size)
        except ValueError:
            raise ValueError(f"--ct {spec!r}: phantom size must be an integer, e.g. phantom:128") from None
        if not 8 <= n <= 1024:
            raise ValueError(f"--ct {spec!r}: phantom size must be in 8..1024, got {n}")
        return {"kind": "phantom", "size": n}
    path = Path(spec)
    if not path.exists():
        raise ValueError(f"--ct {spec!r}: no such file or folder (use a CT path, a .npy volume or phantom:N)")
    if path.suffix.lower() == ".npy":
        return {"kind": "npy", "path": str(path)}
    return {"kind": "ct", "path": str(path)}


def _gray_hu(gray: np.ndarray) -> np.ndarray:
    """HU of a gray volume by the inverse of the thesis window -1000..1000 (SPEC 1), float32."""
    return gray.astype(np.float32) * np.float32(2000.0 / 255.0) - np.float32(1000.0)


def load_ct_source(spec: str, view: str = "slice", hu: bool = False):
    """Read a ``--ct`` source.

    ``view`` is passed to :func:`synxray.load_ct` (which view angles (0, 0)
    give); the phantom and ``.npy`` volumes are used as stored.

    Parameters
    ----------
    spec : str
        A ``--ct`` spec (module notes).
    view : str
        CT view of angles (0, 0).
    hu : bool
        Also return the volume in Hounsfield units (for ``model="physics"``).

    Returns
    -------
    gray : numpy.ndarray, uint8 [n, h, w]
    spacing : tuple of 3 float
        Millimetres per voxel along (slice, row, column); ``(1, 1, 1)`` for
        the phantom and ``.npy`` volumes.
    patient : str or None
        The patient id the loader reports (DICOM PatientID), if any.
    hu : numpy.ndarray, float32 [n, h, w]
        Only with ``hu=True``: the loader's HU where it has them (DICOM,
        NIfTI), else the gray values through the inverse thesis window
        (``gray * 2000 / 255 - 1000``: phantom, gray ``.npy``).
    """
    gray, spacing, patient, vol_hu = _load_ct_source(spec, view)
    if not hu:
        return gray, spacing, patient
    return gray, spacing, patient, (_gray_hu(gray) if vol_hu is None else np.asarray(vol_hu, dtype=np.float32))


def _load_ct_source(spec: str, view: str):
    from synxray.ct.volume import as_gray

    info = parse_ct_spec(spec)
    if info["kind"] != "ct" and view != "slice":
        raise ValueError(
            f"--ct {spec!r}: --view {view} needs a CT file read by synxray.load_ct; "
            "phantom and .npy volumes are used as stored"
        )
    if info["kind"] == "phantom":
        from synxray.ct.phantom import head_phantom

        return head_phantom(info["size"]), (1.0, 1.0, 1.0), None, None
    if info["kind"] == "npy":
        try:
            arr = np.load(info["path"], allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise ValueError(f"--ct {spec!r}: cannot read the .npy volume ({exc})") from None
        return as_gray(arr), (1.0, 1.0, 1.0), None, None
    try:
        from synxray.ct.load import load_ct
    except ImportError:
        raise ValueError(
            f"--ct {spec!r}: reading CT files needs synxray.load_ct, which this install lacks; "
            "pass a .npy volume or phantom:N"
        ) from None
    vol = load_ct(info["path"], view=view)
    gray = as_gray(vol)
    spacing = getattr(vol, "spacing", None)
    spacing = (1.0, 1.0, 1.0) if spacing is None else tuple(float(s) for s in spacing)
    if len(spacing) != 3 or not all(math.isfinite(s) and s > 0 for s in spacing):
        raise ValueError(f"--ct {spec!r}: the loader reported an unusable voxel spacing {spacing!r}")
    patient = None
    for attr in ("patient_id", "patient"):
        val = getattr(vol, attr, None)
        if val is None and isinstance(getattr(vol, "meta", None), dict):
            val = vol.meta.get(attr)
        if val:
            patient = str(val)
            break
    if patient is None:
        patient = _dicom_patient_id(Path(info["path"]))
    return gray, spacing, patient, getattr(vol, "hu", None)


def _dicom_patient_id(path: Path):
    """PatientID of the first DICOM file of a series folder (or of a DICOM file), else None."""
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file() and (p.suffix.lower() == ".dcm" or _is_dicom(p)))
        if not files:
            return None
        path = files[0]
    elif not (path.suffix.lower() == ".dcm" or _is_dicom(path)):
        return None
    try:
        import pydicom

        pid = pydicom.dcmread(str(path), stop_before_pixels=True).get("PatientID")
    except Exception:  # the loader already read the series; a missing id is not an error
        return None
    pid = str(pid).strip() if pid is not None else ""
    return pid or None


#: Accepted ``fit`` values: how the volume is scaled to the detector.
FITS = ("diagonal", "axis")


def fitted_shape(shape, spacing, image_size: int, fit: str = "diagonal") -> tuple[int, int, int]:
    """Isotropic volume shape for an ``image_size`` square detector.

    ``fit="diagonal"``: the physical extents ``e = shape * spacing`` are
    scaled by one factor so that ``sqrt(sum((e' - 1)^2)) <= image_size - 2``
    (voxel centres span ``e' - 1`` pitches; the extra bin absorbs the half-up
    rounding): every view at every angle fits.  ``fit="axis"``: the longest
    extent spans ``image_size`` pitches, as the thesis's 512 x 512 slices
    rendered one bin per pixel; the object fills the frame and oblique views
    lose their corners.
    """
    if fit not in FITS:
        raise ValueError(f"unknown fit {fit!r}; choose one of {', '.join(FITS)}")
    # below 4 no volume of >= 2 voxels per axis fits the diagonal rule (sqrt(3) > size - 2): the search never ended
    least = 4 if fit == "diagonal" else 1
    if isinstance(image_size, bool) or not isinstance(image_size, (int, np.integer)) or image_size < least:
        raise ValueError(f"image_size must be an integer >= {least} for fit={fit!r}, got {image_size!r}")
    ext = np.asarray(shape, dtype=np.float64) * np.asarray(spacing, dtype=np.float64)
    if fit == "axis":
        pitch = float(ext.max()) / image_size
        return tuple(min(image_size, max(2, int(round(e / pitch)))) for e in ext)
    pitch = float(np.sqrt((ext**2).sum())) / (image_size - 2)
    while True:
        out = tuple(max(2, int(round(e / pitch))) for e in ext)
        if math.sqrt(sum((s - 1) ** 2 for s in out)) <= image_size - 2:
            return out
        pitch *= 1.01


def fit_volume(gray: np.ndarray, spacing, image_size: int, fit: str = "diagonal") -> np.ndarray:
    """Resample ``gray`` to :func:`fitted_shape`; uint8 out.

    Axes that grow are interpolated linearly first (trilinear, other axes
    kept), then axes that shrink are area-averaged, so an anisotropic CT
    (thick slices, fine pixels) is interpolated along the slices and
    averaged in plane.  Values are rounded half to even.
    """
    target = fitted_shape(gray.shape, spacing, image_size, fit)
    if target == tuple(gray.shape):
        return np.ascontiguousarray(gray)
    t = _resample(gray, target)
    return np.ascontiguousarray(np.clip(np.rint(t), 0, 255).astype(np.uint8))


def _resample(vol: np.ndarray, target) -> np.ndarray:
    import torch
    import torch.nn.functional as F

    t = torch.from_numpy(np.ascontiguousarray(vol)).to(torch.float32)[None, None]
    up = tuple(max(a, b) for a, b in zip(target, vol.shape))
    with torch.no_grad():
        if up != tuple(vol.shape):
            t = F.interpolate(t, size=up, mode="trilinear", align_corners=False)
        if up != tuple(target):
            t = F.interpolate(t, size=tuple(target), mode="area")
    return t[0, 0].numpy()


def fit_hu_volume(hu: np.ndarray, spacing, image_size: int, fit: str = "diagonal") -> np.ndarray:
    """Resample a HU volume to :func:`fitted_shape` as :func:`fit_volume` does, float32 out (no rounding).

    Parameters
    ----------
    hu : numpy.ndarray, float [n, h, w]
        Hounsfield units.
    spacing : tuple of 3 float
        mm per voxel of ``hu``.
    image_size : int
    fit : {"diagonal", "axis"}

    Returns
    -------
    numpy.ndarray, float32, shape :func:`fitted_shape`
    """
    hu = np.asarray(hu, dtype=np.float32)
    if hu.ndim != 3 or not np.isfinite(hu).all():
        raise ValueError(f"HU volume must be a finite 3-D array, got shape {hu.shape}")
    target = fitted_shape(hu.shape, spacing, image_size, fit)
    if target == tuple(hu.shape):
        return np.ascontiguousarray(hu)
    return np.ascontiguousarray(_resample(hu, target), dtype=np.float32)


def fitted_pitch(shape, spacing, fitted) -> float:
    """Voxel pitch in mm of a fitted volume: the longest axis's extent over its fitted voxels.

    The fit scales all axes by one factor, so this one pitch (isotropic,
    what the detector bins assume) is off by at most half a voxel on the
    other axes (their rounding).
    """
    ext = np.asarray(shape, dtype=np.float64) * np.asarray(spacing, dtype=np.float64)
    a = int(np.argmax(ext))
    return float(ext[a] / fitted[a])


def _is_dicom(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            head = f.read(132)
    except OSError:
        return False
    return len(head) == 132 and head[128:132] == b"DICM"


def list_radiographs(folder) -> list[Path]:
    """The radiograph files of ``folder`` (not recursive), sorted by name.

    Files with a suffix in :data:`RADIOGRAPH_SUFFIXES` count, and files without
    a suffix that carry the DICOM preamble.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"--images {str(folder)!r} is not a folder of radiographs")
    files = []
    for p in sorted(folder.iterdir()):
        if not p.is_file() or p.name.startswith("."):
            continue
        if p.suffix.lower() in RADIOGRAPH_SUFFIXES or (p.suffix == "" and _is_dicom(p)):
            files.append(p)
    return files


def _to_uint8(arr: np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(arr, dtype=np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{what}: image holds NaN/inf values")
    lo, hi = float(arr.min()), float(arr.max())
    if hi <= lo:
        raise ValueError(f"{what}: image is constant ({lo}); nothing to learn from")
    return np.clip(np.rint((arr - lo) * (255.0 / (hi - lo))), 0, 255).astype(np.uint8)


def read_radiograph(path) -> np.ndarray:
    """A radiograph as a 2-D ``uint8`` image, bone bright.

    DICOM: the modality LUT (rescale slope/intercept) and the VOI window of
    the file are applied when present, then the values are stretched
    linearly to 0..255; ``MONOCHROME1`` images (high values dark) are
    inverted so that every image has the ``MONOCHROME2`` polarity.  PNG/JPEG/
    TIFF: 8-bit gray is used as it is, colour is converted to gray, other bit
    depths are stretched linearly to 0..255.

    Raises
    ------
    ValueError
        For unreadable, non-2-D or constant images.
    """
    path = Path(path)
    what = f"radiograph {str(path)!r}"
    if path.suffix.lower() in (".dcm", ".dicom") or (path.suffix == "" and _is_dicom(path)):
        import pydicom

        try:
            ds = pydicom.dcmread(str(path))
            arr = ds.pixel_array
        except Exception as exc:  # pydicom raises many kinds for bad files
            raise ValueError(f"{what}: cannot read DICOM pixels ({type(exc).__name__}: {exc})") from None
        if arr.ndim == 3 and getattr(ds, "SamplesPerPixel", 1) == 1:
            arr = arr[0]
        if arr.ndim != 2:
            raise ValueError(f"{what}: expected one 2-D gray frame, got pixel array shape {arr.shape}")
        from pydicom.pixels import apply_modality_lut, apply_voi_lut

        arr = apply_modality_lut(arr, ds)
        if "WindowCenter" in ds or "VOILUTSequence" in ds:
            arr = apply_voi_lut(arr, ds)
        img = _to_uint8(arr, what)
        if str(getattr(ds, "PhotometricInterpretation", "MONOCHROME2")).strip().upper() == "MONOCHROME1":
            img = 255 - img
        return img
    from PIL import Image

    from synxray._shared.images import open_image_header

    open_image_header(
        path, "radiograph"
    )  # the claimed size against the memory limit before decoding (decompression bombs)
    try:
        with Image.open(path) as im:
            im.load()
            if im.mode in ("L", "P", "RGB", "RGBA", "LA"):
                return np.asarray(im.convert("L"))
            arr = np.asarray(im)
    except OSError as exc:
        raise ValueError(f"{what}: cannot read the image ({exc})") from None
    if arr.ndim != 2:
        raise ValueError(f"{what}: expected a 2-D gray image, got shape {arr.shape}")
    return _to_uint8(arr, what)
