"""Training and evaluation data for super-resolution, independent of the dataset generator.

Sample contract (shared with ``synxray``'s dataset classes): a dict of
float32 tensors (1, H, W) in [0, 1]::

    "LR"      HR degraded x4 with a named kernel (synxray.degrade)   (1, H/4, W/4)
    "LR_sr"   LR PIL-bicubic upsampled to the HR size                 (1, H, W)
    "HR"      the input view                                          (1, H, W)
    "Ref"     the reference view, same crop box as HR                 (1, Hr, Wr)
    "Ref_sr"  Ref PIL-bicubic down x4 then up                         (1, Hr, Wr)

plus ``"kernel"`` (str), the degradation used.  :class:`PairDataset` builds these
from in-memory uint8 views; :func:`synxray_s` renders a small SynXray-S-style
set (SPEC 6) from the head phantom or, when ``synxray.load_ct`` and
``synxray.fetch_example`` exist, the real chest CT; :class:`FolderDataset`
reads a folder of 8-bit PNGs with a ``manifest.jsonl``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from synxray.degrade import KERNELS, downscale, resize

__all__ = [
    "PairDataset",
    "FolderDataset",
    "open_folder",
    "test_levels",
    "synxray_s",
    "rendered_views",
    "render_views",
    "view_distance",
    "view_axis",
    "MIN_TEST_ANGLE",
    "load_volume",
    "build_datasets",
    "to_tensor",
    "OnlinePairs",
    "online_datasets",
]

log = logging.getLogger("sr")


def to_tensor(img8: np.ndarray) -> torch.Tensor:
    """uint8 (H, W) -> float32 (1, H, W) in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(img8, dtype=np.float32) / 255.0).unsqueeze(0)


def make_sample(hr8: np.ndarray, ref8: np.ndarray, kernel: str = "pil_bicubic", scale: int = 4, lr8=None) -> dict:
    """One sample dict (see module docstring) from uint8 HR and Ref images."""
    for name, im in (("HR", hr8), ("Ref", ref8)):
        if im.shape[0] % scale or im.shape[1] % scale:
            raise ValueError(f"{name} size {im.shape} is not a multiple of the scale {scale}")
    if lr8 is None:
        lr8 = downscale(hr8, kernel, scale)
    ref_sr8 = resize(downscale(ref8, "pil_bicubic", scale), ref8.shape, "pil_bicubic")
    return {
        "LR": to_tensor(lr8),
        "LR_sr": to_tensor(resize(lr8, hr8.shape, "pil_bicubic")),
        "HR": to_tensor(hr8),
        "Ref": to_tensor(ref8),
        "Ref_sr": to_tensor(ref_sr8),
        "kernel": kernel,
    }


def _flip_transpose(hr, ref, rng):
    """The same random horizontal flip and transpose (square images only) on HR and Ref."""
    flip, rot = rng.integers(2, size=2)
    if flip:
        hr, ref = hr[:, ::-1], ref[:, ::-1]
    if rot and hr.shape[0] == hr.shape[1] and ref.shape[0] == ref.shape[1]:
        hr, ref = hr.T, ref.T
    return np.ascontiguousarray(hr), np.ascontiguousarray(ref)


class PairDataset(Dataset):
    """(HR, Ref) uint8 view pairs -> sample dicts, with crops, kernels and flips.

    Parameters
    ----------
    hr, ref : sequence of uint8 arrays (H, W)
        Input views and their references (same size per pair).
    crop : int, optional
        Side of the square crop (multiple of 4); the same box on HR and Ref.  ``None``: whole views.
    crops_per_pair : int
        Crop boxes per pair, drawn once from ``seed`` (5 in SynXray).
    kernels : sequence of str
        Degradation kernel names; more than one draws one per sample and epoch (DMK's multi-kernel).
    augment : bool
        Random flips / 90-degree rotation per sample and epoch (applied to HR and Ref alike).
    seed : int
        All randomness derives from ``(seed, epoch, index)``, so resumed runs see the same samples.
    """

    def __init__(
        self,
        hr,
        ref,
        crop: int | None = None,
        crops_per_pair: int = 1,
        kernels=("pil_bicubic",),
        scale: int = 4,
        augment: bool = False,
        seed: int = 0,
    ):
        if len(hr) != len(ref) or len(hr) == 0:
            raise ValueError(f"need equally many HR and Ref views (>0), got {len(hr)} and {len(ref)}")
        for k in kernels:
            if k not in KERNELS:
                raise ValueError(f"unknown degradation kernel {k!r}; choose from {', '.join(KERNELS)}")
        if crop is not None and (crop % scale or crop <= 0):
            raise ValueError(f"crop must be a positive multiple of {scale}, got {crop}")
        self.hr, self.ref = list(hr), list(ref)
        self.crop, self.kernels, self.scale, self.augment, self.seed = crop, tuple(kernels), scale, augment, seed
        self.epoch = 0
        rng = np.random.default_rng(seed)
        self.boxes = []
        for i, im in enumerate(self.hr):
            H, W = im.shape
            if crop is None:
                self.boxes.append((i, 0, 0, H, W))
                continue
            if crop > min(H, W):
                raise ValueError(f"crop {crop} larger than view {im.shape}")
            for _ in range(crops_per_pair):
                y, x = int(rng.integers(0, H - crop + 1)), int(rng.integers(0, W - crop + 1))
                self.boxes.append((i, y, x, crop, crop))

    def set_epoch(self, epoch: int) -> None:
        """Select the per-epoch kernel and augmentation draws."""
        self.epoch = int(epoch)

    def __len__(self):
        return len(self.boxes)

    def __getitem__(self, idx):
        i, y, x, h, w = self.boxes[idx]
        hr, ref = self.hr[i][y : y + h, x : x + w], self.ref[i][y : y + h, x : x + w]
        rng = np.random.default_rng((self.seed, self.epoch, idx))
        kernel = self.kernels[int(rng.integers(len(self.kernels)))] if len(self.kernels) > 1 else self.kernels[0]
        if self.augment:
            hr, ref = _flip_transpose(hr, ref, rng)
        return make_sample(np.ascontiguousarray(hr), np.ascontiguousarray(ref), kernel, self.scale)


class FolderDataset(Dataset):
    """A folder of 8-bit PNGs with ``manifest.jsonl``, one sample per line.

    Each line names its images relative to the folder: the HR under one of
    ``HR``/``hr``/``input``, the reference under ``Ref``/``ref``/``reference``
    (optional ``LR``/``lr``; otherwise made with ``kernel`` or the line's own
    ``kernel``).  A line that names neither HR nor Ref raises ``ValueError``.
    ``augment``: a flip / transpose per item and epoch drawn from ``(seed, epoch, index)``
    (lines with their own LR are not augmented).
    """

    _HR, _REF, _LR = (
        ("HR", "hr", "input", "hr_path", "input_path"),
        ("Ref", "ref", "reference", "ref_path"),
        ("LR", "lr", "lr_path"),
    )

    def __init__(self, root, kernel: str | None = None, scale: int = 4, augment: bool = False, seed: int = 0):
        from PIL import Image

        self._Image = Image
        self.root, self.kernel, self.scale = Path(root), kernel, scale
        self.augment, self.seed, self.epoch = bool(augment), int(seed), 0
        man = self.root / "manifest.jsonl"
        if not man.is_file():
            if (self.root / ".work").is_dir():  # a 'synxray dataset' build that has not finished
                raise OSError(
                    f"{root}: the dataset build has not finished (no manifest.jsonl yet); rerun the same "
                    f"'synxray dataset' command to resume it, 'synxray dataset verify {root}' says what is missing"
                )
            raise OSError(f"{root}: no manifest.jsonl (expected a dataset folder)")
        self.rows = []
        for n, line in enumerate(man.read_text().splitlines(), 1):
            if not line.strip():
                continue
            row = json.loads(line)
            hr, ref = self._pick(row, self._HR), self._pick(row, self._REF)
            if hr is None or ref is None:
                raise ValueError(
                    f"{man}:{n}: a line needs an HR ({'/'.join(self._HR)}) and a Ref ({'/'.join(self._REF)}) image"
                )
            self.rows.append((hr, ref, self._pick(row, self._LR), row.get("kernel")))
        if not self.rows:
            raise ValueError(f"{man} lists no samples")

    @staticmethod
    def _pick(row, keys):
        for k in keys:
            if isinstance(row.get(k), str):
                return row[k]
        return None

    def _read(self, rel):
        from synxray._shared.images import read_image
        from synxray.datasets.manifest import contained_path

        # the manifest may not name files outside the folder; the size is checked before decoding
        im = read_image(contained_path(self.root, rel), "dataset image", gray=True)
        return im

    def __len__(self):
        return len(self.rows)

    def __getitem__(self, idx):
        hr, ref, lr, kern = self.rows[idx]
        kernel = self.kernel or kern or "pil_bicubic"
        lr8 = self._read(lr) if (lr is not None and self.kernel is None) else None
        hr8, ref8 = self._read(hr), self._read(ref)
        if self.augment and lr8 is None:
            hr8, ref8 = _flip_transpose(hr8, ref8, np.random.default_rng((self.seed, self.epoch, idx)))
        return make_sample(hr8, ref8, kernel, self.scale, lr8)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)


def open_folder(
    root,
    split: str = "test",
    kernel: str | None = None,
    *,
    val_fraction: float = 0.0,
    augment: bool = False,
    level: int | None = None,
) -> Dataset:
    """A dataset folder: one built by ``synxray dataset`` (``dataset.json`` present; its
    ``SynXrayRefSR`` / ``ChestXrayRef`` / ``SynXraySISR`` class), else a :class:`FolderDataset`.

    Parameters
    ----------
    split : {"train", "val", "test"}
        For a ``synxray dataset`` folder, ``val`` holds out ``val_fraction`` of the training
        angles (and a patient where several exist), disjoint from ``train`` and ``test``
        (:mod:`synxray.datasets.torch_data`).  A plain manifest folder is one split whatever is asked.
    kernel : str, optional
        A kernel name, ``"random"`` (DMK's PIL kernels) or None (the manifest's).
    augment : bool
        Random flip / transpose of HR and Ref (training).
    level : int, optional
        Test split of a RefSR folder: references of this similarity level only (1..4).
    """
    root = Path(root)
    if (root / "dataset.json").is_file():
        from synxray.datasets import ChestXrayRef, SynXrayRefSR, SynXraySISR, read_header

        recipe = read_header(root)["recipe"]
        cls = {"refsr": SynXrayRefSR, "xray": ChestXrayRef, "sisr": SynXraySISR}.get(recipe)
        if cls is None:
            raise ValueError(f"{root}: unknown dataset recipe {recipe!r}")
        kw = {"level": level} if (level is not None and cls is not SynXraySISR) else {}
        return cls(
            root, split, kernel=kernel, val_fraction=val_fraction if split != "test" else 0.0, augment=augment, **kw
        )
    return FolderDataset(root, None if kernel == "random" else kernel, augment=augment)


def test_levels(root) -> list:
    """Reference levels (ints, e.g. ``[1, 2, 3, 4]``) of a RefSR/xray dataset folder's test split; ``[]`` otherwise."""
    import re

    root = Path(root)
    if not (root / "dataset.json").is_file():
        return []
    from synxray.datasets import read_header, read_manifest

    if read_header(root)["recipe"] not in ("refsr", "xray"):
        return []
    names = {k for r in read_manifest(root) if r["split"] == "test" for k in r["files"] if k != "HR"}
    return sorted({int(m.group(1)) for k in names if (m := re.fullmatch(r"ref_L?(\d+)", k))})


# ---------------------------------------------------------------- rendering a small SynXray-S-style set


def _downsample(gray: np.ndarray, size: int) -> np.ndarray:
    """Block-mean the volume by the integer factor that brings its largest axis nearest ``size``."""
    f = max(1, int(round(max(gray.shape) / float(size))))
    if f == 1:
        return gray
    n, h, w = (s // f * f for s in gray.shape)
    g = gray[:n, :h, :w].reshape(n // f, f, h // f, f, w // f, f).mean(axis=(1, 3, 5))
    return np.rint(g).astype(np.uint8)


def load_volume(source: str = "phantom", size: int = 128):
    """A uint8 volume (n, h, w) with its largest axis near ``size``, and the source actually used.

    ``"phantom"``: :func:`synxray.head_phantom`.  ``"chest_ct"``: the real chest CT
    (``synxray.fetch_example("chest-ct-nifti")``, ``load_ct(view="ap")``, so angles
    (0, 0) give a frontal radiograph), block-mean downsampled; if it cannot be
    fetched the phantom is used and a warning logged.  Any other string is a CT path
    that :func:`synxray.load_ct` reads (DICOM folder, NIfTI, ``.npy``, slice folder),
    block-mean downsampled; the source used is then the resolved path.
    """
    from synxray.ct.examples import fetch_example
    from synxray.ct.load import load_ct
    from synxray.ct.phantom import head_phantom

    if source == "chest_ct":
        try:
            vol = load_ct(fetch_example("chest-ct-nifti"), view="ap")
            return _downsample(np.asarray(vol.gray), size), "chest_ct"
        except Exception as exc:  # no network / no wheel: fall back, loudly
            log.warning(
                "chest CT unavailable (%s); using the head phantom", str(exc).splitlines()[0] if str(exc) else exc
            )
    elif source != "phantom":
        if not isinstance(source, (str, os.PathLike)) or not Path(source).exists():
            raise ValueError(f"data source must be 'phantom', 'chest_ct' or an existing CT path, got {source!r}")
        vol = load_ct(source)
        return _downsample(np.asarray(vol.gray), size), str(Path(source).resolve())
    return head_phantom(size), "phantom"


def render_views(volume, angles, image_size: int | None = None, backend: str = "numba") -> np.ndarray:
    """Fluoroscopy-look uint8 views (N, S, S) of ``volume`` at ``angles`` ((tx, ty) degrees).

    ``255 - rint(clip(I, 0, 255))`` (SPEC 4, 6) on a square ``S x S`` detector,
    ``S = image_size`` (default the volume's largest in-plane side).
    """
    from synxray.parallel.projector import Projector

    side = int(image_size) if image_size is not None else int(max(np.shape(volume)[1:]))
    proj = Projector(volume, backend=backend, detector_shape=(side, side))
    views = proj.sweep(list(angles)).cpu().numpy()
    return (255 - np.rint(np.clip(views, 0, 255))).astype(np.uint8)


def _ref_angles(rng, angles, spread=45.0):
    return [(tx + float(rng.uniform(-spread, spread)), ty + float(rng.uniform(-spread, spread))) for tx, ty in angles]


#: Default least angle (degrees) between a test view's projection axis and every view training saw.
MIN_TEST_ANGLE = 10.0


def view_axis(angles) -> np.ndarray:
    """Unit projection (ray) directions (N, 3) in volume (x, y, z) coordinates of views ``(tx, ty)`` degrees (N, 2).

    The parallel projector rotates by ``M = Rx(tx) @ Ry(ty)`` and integrates along its z'
    axis, so the ray direction is row 2 of ``M``: ``(-cos tx sin ty, sin tx, cos tx cos ty)``.
    """
    a = np.radians(np.asarray(angles, np.float64).reshape(-1, 2))
    cx, sx, cy, sy = np.cos(a[:, 0]), np.sin(a[:, 0]), np.cos(a[:, 1]), np.sin(a[:, 1])
    return np.stack([-cx * sy, sx, cx * cy], axis=1)


def view_distance(a, b) -> np.ndarray:
    """Angles (degrees, 0..90) between the projection axes of views ``a`` (N, 2) and ``b`` (M, 2): (N, M).

    The axes are compared as unoriented lines: a parallel projection along ``-d`` is the
    mirror image of the one along ``d`` (training flips its crops), and a roll about the
    axis only rotates the image, so both count as the same view (distance 0).
    """
    c = np.abs(view_axis(a) @ view_axis(b).T)
    return np.degrees(np.arccos(np.clip(c, 0.0, 1.0)))


def synxray_s(
    source: str = "phantom",
    volume_size: int = 128,
    image_size: int | None = None,
    n_train: int = 40,
    n_val: int = 6,
    n_test: int = 12,
    seed: int = 0,
    cache_dir=None,
    backend: str = "numba",
    *,
    min_test_angle: float = MIN_TEST_ANGLE,
    test_source: str | None = None,
) -> dict:
    """A small SynXray-S-style set: train/val inputs on the 24-degree grid, test on the 20-degree grid.

    Validation inputs and then train inputs are drawn from the 15x15 grid of
    24-degree steps, disjoint (train reuses its angles, with new references,
    beyond 225 - n_val pairs); test inputs from a 20-degree grid, excluding angles on the
    24-degree grid and, in a random order, every angle whose projection axis lies within
    ``min_test_angle`` degrees (:func:`view_distance`) of any train or validation input or
    reference.  Each input's reference is drawn uniformly within +-45 degrees per axis
    (SPEC 6).  The train and validation views do not depend on ``min_test_angle`` or
    ``test_source``; with ``min_test_angle=0`` the test views are those of the legacy
    form.

    Parameters
    ----------
    min_test_angle : float
        Least angle (degrees) between a test input's axis and every training view (10).
        ``ValueError`` when fewer than ``n_test`` grid angles qualify.
    test_source : str, optional
        Render the test inputs and their references from this other CT (``"phantom"``,
        ``"chest_ct"`` or a CT path, see :func:`load_volume`) at the same test angles: a test
        on a CT that training never saw.  ``ValueError`` if it resolves to the training CT.

    Returns
    -------
    dict
        ``{"train"|"val"|"test": (hr uint8 (N, S, S), ref uint8 (N, S, S), angles list)}``,
        ``"source"`` (training CT), ``"test_source"`` (the test views' CT) and ``"ref_angles"``
        (``{split: [(tx, ty), ...]}``, each input's reference angles).
    """
    if not (isinstance(min_test_angle, (int, float)) and 0.0 <= float(min_test_angle) <= 90.0):
        raise ValueError(f"min_test_angle must be a number of degrees in [0, 90], got {min_test_angle!r}")
    key = json.dumps(
        [
            source,
            volume_size,
            image_size,
            n_train,
            n_val,
            n_test,
            seed,
            3,
            float(min_test_angle),
            None if test_source is None else str(test_source),
        ]
    )
    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / f"synxray_s_{hashlib.sha1(key.encode()).hexdigest()[:12]}.npz"
        if cache.is_file():
            return _read_views_cache(cache)
    angles, refs = _draw_angles(seed, n_train, n_val, n_test, min_test_angle)
    vol, used = load_volume(source, volume_size)
    tvol, tused = vol, used
    if test_source is not None:
        tvol, tused = load_volume(test_source, volume_size)
        if tused == used:
            raise ValueError(
                f"data.test_source {test_source!r} resolves to the training CT ({used}): "
                "name a CT that training never saw"
            )
    out = {"source": used, "test_source": tused, "ref_angles": {k: list(v) for k, v in refs.items()}}
    for name in ("train", "val", "test"):
        ang = angles[name]
        views = render_views(tvol if name == "test" else vol, list(ang) + refs[name], image_size, backend)
        out[name] = (views[: len(ang)], views[len(ang) :], list(ang))
    if cache is not None:
        _write_views_cache(cache, out, refs)
    return out


def _draw_angles(seed, n_train, n_val, n_test, min_test_angle):
    """``(angles, refs)``: per split, the input views ``(tx, ty)`` and one reference per view, drawn from ``seed``.

    Train and validation inputs lie on the 24-degree grid, test inputs on the 20-degree grid
    off it, at least ``min_test_angle`` degrees from every train and validation input and reference.
    """
    rng = np.random.default_rng(seed)
    grid24 = [(24.0 * i, 24.0 * j) for i in range(-7, 8) for j in range(-7, 8)]
    perm = rng.permutation(len(grid24))
    pool = perm[n_val:]
    if n_train > len(pool):  # more pairs than grid angles: reuse inputs with new references
        pool = np.concatenate([pool, rng.choice(pool, n_train - len(pool))])
    trval = [grid24[i] for i in np.concatenate([pool[:n_train], perm[:n_val]])]
    on24 = set(grid24)
    grid20 = [(20.0 * i, 20.0 * j) for i in range(-8, 9) for j in range(-8, 9) if (20.0 * i, 20.0 * j) not in on24]
    order = rng.permutation(len(grid20))
    # references in the legacy draw order (train, val, test), so train/val never depend on the test rule
    angles = {"train": trval[:n_train], "val": trval[n_train:]}
    refs = {s: _ref_angles(rng, angles[s]) for s in ("train", "val")}
    seen = np.array(angles["train"] + refs["train"] + angles["val"] + refs["val"], np.float64).reshape(-1, 2)
    cand = [grid20[i] for i in order]
    if min_test_angle > 0 and len(seen):
        far = view_distance(cand, seen).min(axis=1) >= float(min_test_angle)
        cand = [a for a, ok in zip(cand, far) if ok]
    if len(cand) < n_test:
        raise ValueError(
            f"only {len(cand)} test-grid angles lie {min_test_angle:g} degrees or more from every training "
            f"view (n_train={n_train}, n_val={n_val}), {n_test} asked: lower data.n_test, data.n_train or "
            "data.min_test_angle, or test on another CT (data.test_source)"
        )
    angles["test"] = cand[:n_test]
    refs["test"] = _ref_angles(rng, angles["test"])
    return angles, refs


def _read_views_cache(cache):
    """The :func:`synxray_s` dict stored in the ``.npz`` file ``cache``."""
    z = np.load(cache, allow_pickle=False)
    out = {
        s: (z[f"{s}_hr"], z[f"{s}_ref"], [tuple(a) for a in z[f"{s}_ang"].tolist()]) for s in ("train", "val", "test")
    }
    out["source"], out["test_source"] = str(z["source"]), str(z["test_source"])
    out["ref_angles"] = {s: [tuple(a) for a in z[f"{s}_refang"].tolist()] for s in ("train", "val", "test")}
    return out


def _write_views_cache(cache, out, refs):
    """Store :func:`synxray_s`'s ``out`` (and the reference angles ``refs``) in ``cache``, atomically (rename)."""
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_name(f"{cache.stem}.part{os.getpid()}.npz")
    np.savez(
        tmp,
        source=out["source"],
        test_source=out["test_source"],
        **{
            f"{s}_{k}": v
            for s in ("train", "val", "test")
            for k, v in zip(
                ("hr", "ref", "ang", "refang"),
                (out[s][0], out[s][1], np.array(out[s][2]).reshape(-1, 2), np.array(refs[s]).reshape(-1, 2)),
            )
        },
    )
    os.replace(tmp, cache)


def rendered_views(opt: dict, test_source: str | None = None, backend: str = "numba") -> dict:
    """:func:`synxray_s` from a config's ``data`` section; ``test_source`` overrides ``data.test_source``.

    Keys missing from a section (legacy configs) take the legacy
    values: ``min_test_angle`` 0, no ``test_source``.
    """
    ts = test_source if test_source is not None else opt.get("test_source")
    return synxray_s(
        opt["source"],
        opt["volume_size"],
        opt["image_size"],
        opt["n_train"],
        opt["n_val"],
        opt["n_test"],
        opt["seed"],
        opt.get("cache_dir"),
        backend,
        min_test_angle=float(opt.get("min_test_angle", 0.0)),
        test_source=ts,
    )


def _to_u8(t: torch.Tensor) -> np.ndarray:
    """A view's image value in 0..1 (float tensor, any device) as uint8 ``rint(clip(t, 0, 1) * 255)`` (H, W)."""
    return np.rint(np.clip(t.detach().cpu().numpy().astype(np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)


class OnlinePairs(Dataset):
    """Training pairs rendered when they are read: item ``idx`` of epoch ``e`` is the HR view
    ``2 (e n + idx)`` and the Ref view ``2 (e n + idx) + 1`` of an :class:`synxray.datasets.OnlineCarm`
    (``n = len(self)``, one sweep of both poses), each as uint8 ``rint(t * 255)``.

    The crop box (the same on HR and Ref), the kernel of a multi-kernel run and the flips draw from
    ``default_rng((seed, epoch, idx))``, as :class:`PairDataset`; so every epoch sees fresh views and a
    resumed run the same ones.  The views are made in the process that reads the item (the trainer's).
    """

    def __init__(self, online, n: int, crop=None, kernels=("pil_bicubic",), scale=4, augment=False, seed=0):
        for k in kernels:
            if k not in KERNELS:
                raise ValueError(f"unknown degradation kernel {k!r}; choose from {', '.join(KERNELS)}")
        H, W = online.config["detector_shape"]
        if crop is not None and (crop % scale or crop <= 0 or crop > min(H, W)):
            raise ValueError(
                f"data.crop must be a positive multiple of {scale} up to the view side {min(H, W)}, got {crop}"
            )
        self.online, self.n, self.crop, self.kernels = online, int(n), crop, tuple(kernels)
        self.scale, self.augment, self.seed, self.epoch = scale, augment, int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch's views and draws."""
        self.epoch = int(epoch)

    def __len__(self):
        return self.n

    def __getitem__(self, idx):
        i = 2 * (self.epoch * self.n + int(idx))
        img = self.online.render([i, i + 1])["image"]
        hr, ref = _to_u8(img[0, 0]), _to_u8(img[1, 0])
        rng = np.random.default_rng((self.seed, self.epoch, int(idx)))
        if self.crop is not None:
            c = self.crop
            y, x = int(rng.integers(0, hr.shape[0] - c + 1)), int(rng.integers(0, hr.shape[1] - c + 1))
            hr, ref = hr[y : y + c, x : x + c], ref[y : y + c, x : x + c]
        kernel = self.kernels[int(rng.integers(len(self.kernels)))] if len(self.kernels) > 1 else self.kernels[0]
        if self.augment:
            hr, ref = _flip_transpose(hr, ref, rng)
        return make_sample(np.ascontiguousarray(hr), np.ascontiguousarray(ref), kernel, self.scale)


def online_datasets(opt: dict, splits=("train", "val")) -> dict:
    """``data.source=online``: C-arm views of ``data.online.ct`` (null: ``phantom:<data.volume_size>``)
    rendered during training (:class:`OnlinePairs`) on a ``data.image_size`` (null: ``data.volume_size``)
    square detector with the ``carm`` recipe's default pose ranges and ``data.online.model``.

    Poses draw from ``data.seed``; ``train`` has ``data.n_train`` pairs per epoch, new each epoch;
    ``val`` the first ``data.n_val`` pairs of the seed ``data.seed + 1`` (whole views, rendered once
    here).  There is no test split: evaluate on a rendered or folder source.
    """
    from synxray.datasets.carm_online import OnlineCarm

    if "test" in splits:
        raise ValueError("data.source=online has no test split; evaluate on a phantom, chest_ct or folder source")
    on = opt.get("online") or {}
    ct = on.get("ct") or f"phantom:{int(opt['volume_size'])}"
    side = int(opt["image_size"] or opt["volume_size"])
    online = OnlineCarm([ct], int(opt["seed"]), 2 * int(opt["n_train"]), model=on.get("model", "attenuation"),
                        detector_shape=(side, side))  # fmt: skip
    out = {"source": f"online:{ct}", "test_source": None}
    sample_seed = opt.get("sample_seed")
    if "train" in splits:
        out["train"] = OnlinePairs(
            online,
            int(opt["n_train"]),
            opt["crop"],
            opt["kernels"],
            augment=opt["augment"],
            seed=opt["seed"] if sample_seed is None else int(sample_seed),
        )
    if "val" in splits:
        img = online.render(range(2 * int(opt["n_val"])), seed=int(opt["seed"]) + 1)["image"]
        hr = [_to_u8(img[2 * k, 0]) for k in range(int(opt["n_val"]))]
        ref = [_to_u8(img[2 * k + 1, 0]) for k in range(int(opt["n_val"]))]
        out["val"] = PairDataset(hr, ref, None, 1, (opt.get("kernel") or "pil_bicubic",), seed=opt["seed"])
    return out


def build_datasets(opt: dict, splits=("train", "val")) -> dict:
    """Datasets from a config's ``data`` section (see :mod:`sr.config`).

    ``data.source`` is ``phantom`` or ``chest_ct`` (rendered in memory by
    :func:`synxray_s`), ``online`` (C-arm views rendered while training, :func:`online_datasets`) or ``folder`` (``data.train_path`` / ``val_path`` / ``test_path``, see
    :func:`open_folder`; a ``synxray dataset`` folder's ``val`` split, ``data.val_fraction`` of its
    training angles, serves validation: never its test split).
    Training crops and kernels come from the section; val/test use whole views and
    ``pil_bicubic`` (or ``kernel``).  ``data.seed`` draws the split (angles, references);
    ``data.sample_seed`` (null: ``data.seed``) the training crop boxes, flips and per-sample kernels.
    """
    out = {}
    if opt["source"] == "online":
        return online_datasets(opt, splits)
    if opt["source"] == "folder":
        paths = {s: opt.get(f"{s}_path") for s in ("train", "val", "test")}
        for s in splits:
            path = paths[s]
            if path is None:
                raise ValueError(f"data.source=folder needs data.{s}_path")
            if (
                s == "val"
                and paths["test"] is not None
                and Path(path).resolve() == Path(paths["test"]).resolve()
                and not (Path(path) / "dataset.json").is_file()
            ):
                raise ValueError("data.val_path is data.test_path: validation must not select on the test set")
            multi = s == "train" and len(opt["kernels"]) > 1
            kern = "random" if multi else (opt["kernels"][0] if s == "train" else opt["kernel"])
            out[s] = open_folder(
                path, s, kern, val_fraction=float(opt["val_fraction"]), augment=bool(opt["augment"]) and s == "train"
            )
        return out
    sets = rendered_views(opt)
    sample_seed = opt.get("sample_seed")
    for s in splits:
        hr, ref, _ = sets[s]
        if s == "train":  # crop boxes, flips, per-sample kernels: data.sample_seed (null: data.seed, the split's)
            out[s] = PairDataset(
                hr,
                ref,
                opt["crop"],
                opt["crops_per_pair"],
                opt["kernels"],
                augment=opt["augment"],
                seed=opt["seed"] if sample_seed is None else int(sample_seed),
            )
        else:
            out[s] = PairDataset(hr, ref, None, 1, (opt.get("kernel") or "pil_bicubic",), seed=opt["seed"])
    out["source"], out["test_source"] = sets["source"], sets["test_source"]
    return out
