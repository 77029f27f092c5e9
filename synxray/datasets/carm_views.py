"""torch ``Dataset`` over a built ``carm`` dataset folder (:mod:`synxray.datasets.carm_plan`).

Each item is a dict of tensors:

=============  ==================================================================================
key            content
=============  ==================================================================================
``image``      float32 (1, H, W): the stored image value, ``image.png`` (16-bit) divided by 65535
               (in [0, 1]), or ``image.npy`` / ``image.tiff`` as stored (float32)
``pose``       float32 (6,): ``primary, secondary, inplane`` (degrees) and the isocentre (mm, CT
               frame axes 0, 1, 2)
``distances``  float32 (2,): ``sid, sdd`` (mm)
``matrix``     float64 (4, 4): :meth:`synxray.carm.Geometry.matrix` of the view (voxel indices to
               homogeneous pixel coordinates ``(row * d, col * d, d)``) with the row
               ``(0, 0, 0, 1)`` appended; a flip (below) is composed into it
``masks``      uint8 (M, H, W), 0/1, in the order of ``materials``
``lengths``    float32 (M, H, W): line length in mm through each material
``landmarks``  float32 (K, 3): ``row, col, visible`` (row and col NaN behind the source); (0, 3)
               when the dataset has no landmarks
``needle``     float32 (1, H, W): the needle's chord in mm per pixel (only when the dataset has a
               needle)
``flip``       int64 (2,): 1 where the item was mirrored along rows (axis 0), columns (axis 1)
``index``      int64 (): the view's index in the plan
=============  ==================================================================================

Augmentation (all off by default; then every value is the files' own)
---------------------------------------------------------------------
Item ``i`` draws from ``numpy.random.default_rng([seed, epoch, i])`` (:meth:`CarmViews.set_epoch`),
always in this order, whichever options are on: two fair coins (mirror rows, mirror columns), a
gain ``a ~ U(1 - intensity, 1 + intensity)``, an offset ``b ~ U(-intensity, intensity)``, then
an (H, W) standard normal field ``z``.  So an item is the same in any process and worker.

- ``flip=True``: where its coin says so, ``image``, ``masks``, ``lengths`` and ``needle`` are mirrored along
  that axis, the landmarks move with them (``row -> H - 1 - row``, ``col -> W - 1 - col``; pixel
  centres at integers; ``visible`` kept) and ``matrix`` is left-multiplied by the same pixel
  map, so ``matrix`` applied to a landmark's voxel point still gives its stored pixel.  ``pose``
  and ``distances`` stay the file's: a mirrored image is no C-arm pose (leave ``flip`` off to
  regress poses).
- ``intensity=s`` (0 <= s < 1): ``image -> a * image + b``.
- ``noise=sigma`` (>= 0): ``image -> image + sigma * z``.
- After gain, offset or noise the image is clipped to [0, 1].  Masks, lengths and landmarks do not
  change with them.

Files are read with no pickle (PNG, JSON, ``np.load(allow_pickle=False)``), so the dataset is
safe with ``DataLoader(num_workers > 0)`` (items are read on demand; nothing is opened in
``__init__`` but the manifest).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from synxray.datasets.manifest import contained_path, read_header, read_manifest

__all__ = ["CarmViews", "flip_matrix"]


def flip_matrix(shape, rows: bool, cols: bool) -> np.ndarray:
    """The 4x4 map of homogeneous pixel coordinates ``(row d, col d, d, 1)`` that mirrors a (H, W) image.

    ``row -> H - 1 - row`` when ``rows``, ``col -> W - 1 - col`` when ``cols`` (pixel centres at integers).
    """
    H, W = shape
    F = np.eye(4)
    if rows:
        F[0, 0], F[0, 2] = -1.0, H - 1.0
    if cols:
        F[1, 1], F[1, 2] = -1.0, W - 1.0
    return F


def _check_amount(name, v, hi=None):
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0
    if not ok or (hi is not None and v >= hi):
        bound = f" and below {hi:g}" if hi is not None else ""
        raise ValueError(f"{name} must be a number >= 0{bound}, got {v!r}")
    return float(v)


class CarmViews(Dataset):
    """The views of a ``carm`` dataset folder, in manifest order (module docstring: keys, augmentation).

    Parameters
    ----------
    root : path
        A finished ``synxray dataset carm`` output folder.
    flip : bool
        Random mirroring along rows and columns (each with probability 1/2), landmarks, masks and
        ``matrix`` transformed alike.
    intensity : float
        Gain and offset amplitude ``s`` (0 <= s < 1).
    noise : float
        Standard deviation of additive Gaussian noise, in image units (>= 0).
    seed : int
        Seed of the augmentation draws.

    Raises
    ------
    ValueError
        If the folder is not a finished ``carm`` dataset, or an augmentation amount is out of range.
    """

    def __init__(self, root, *, flip: bool = False, intensity: float = 0.0, noise: float = 0.0, seed: int = 0):
        self.root = Path(root)
        header = read_header(self.root)
        if header.get("recipe") != "carm":
            raise ValueError(f"{self.root} holds a {header.get('recipe')!r} dataset, not a carm one")
        if not isinstance(flip, bool):
            raise ValueError(f"flip must be True or False, got {flip!r}")
        self.flip = flip
        self.intensity = _check_amount("intensity", intensity, 1.0)
        self.noise = _check_amount("noise", noise)
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
        self.seed, self.epoch = int(seed), 0
        self.config = header["config"]
        self.sources = header["sources"]
        self.materials = tuple(self.config["materials"])
        self.records = read_manifest(self.root)

    def set_epoch(self, epoch: int) -> None:
        """Use the augmentation draws of ``epoch`` (an integer >= 0) from now on."""
        if isinstance(epoch, bool) or not isinstance(epoch, (int, np.integer)) or epoch < 0:
            raise ValueError(f"epoch must be an integer >= 0, got {epoch!r}")
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.records)

    def _path(self, rel) -> Path:
        return contained_path(self.root, rel)

    def _read(self, r):
        from PIL import Image

        from synxray.carm.geometry import Geometry

        f = r["files"]
        path = self._path(f["image"])
        if path.suffix == ".npy":
            img = np.load(path, allow_pickle=False).astype(np.float32)
        elif path.suffix in (".tif", ".tiff"):
            import tifffile

            img = np.asarray(tifffile.imread(path), dtype=np.float32)
        else:
            with Image.open(path) as im:
                img = np.asarray(im, dtype=np.uint16).astype(np.float32) / 65535.0
        g = Geometry.load(self._path(f["pose"]))
        src = self.sources[r["series"]]
        m = np.eye(4)
        m[:3] = g.matrix(src["shape"], src["spacing"])
        masks, lengths = [], []
        for name in self.materials:
            with Image.open(self._path(f[f"mask_{name}"])) as im:
                masks.append(np.asarray(im, dtype=np.uint8) > 0)
            lengths.append(np.load(self._path(f[f"length_{name}"]), allow_pickle=False))
        if "landmarks" in f:
            pts = json.loads(self._path(f["landmarks"]).read_text())["points"]
            lm = np.array([[np.nan if v is None else v for v in p] for p in pts], dtype=np.float32).reshape(-1, 3)
        else:
            lm = np.zeros((0, 3), np.float32)
        extra = (
            [np.load(self._path(f["needle_chord"]), allow_pickle=False).astype(np.float32)]
            if "needle_chord" in f
            else []
        )
        hw = img.shape[-2:]
        masks = np.stack(masks).astype(np.uint8) if masks else np.zeros((0, *hw), np.uint8)  # masks=False: M = 0
        lengths = np.stack(lengths).astype(np.float32) if lengths else np.zeros((0, *hw), np.float32)
        return g, img, m, masks, lengths, lm, extra

    def __getitem__(self, i: int) -> dict:
        r = self.records[i]
        g, img, m, masks, lengths, lm, needle = self._read(r)
        H, W = img.shape
        rng = np.random.default_rng([self.seed, self.epoch, int(i)])
        coins = rng.integers(2, size=2).astype(bool)
        gain = rng.uniform(1.0 - self.intensity, 1.0 + self.intensity)
        offset = rng.uniform(-self.intensity, self.intensity)
        z = rng.standard_normal((H, W))
        flips = coins if self.flip else np.zeros(2, bool)
        for axis, on in enumerate(flips):
            if on:
                img, masks, lengths = np.flip(img, axis), np.flip(masks, axis + 1), np.flip(lengths, axis + 1)
                needle = [np.flip(x, axis) for x in needle]
                lm[:, axis] = (img.shape[axis] - 1) - lm[:, axis]
        m = flip_matrix((H, W), *flips) @ m
        if self.intensity > 0 or self.noise > 0:
            img = np.clip(gain * img.astype(np.float64) + offset + self.noise * z, 0.0, 1.0).astype(np.float32)
        item = {
            "image": torch.from_numpy(np.ascontiguousarray(img))[None],
            "pose": torch.tensor([g.primary, g.secondary, g.inplane, *g.isocenter], dtype=torch.float32),
            "distances": torch.tensor([g.sid, g.sdd], dtype=torch.float32),
            "matrix": torch.from_numpy(m),
            "masks": torch.from_numpy(np.ascontiguousarray(masks)),
            "lengths": torch.from_numpy(np.ascontiguousarray(lengths)),
            "landmarks": torch.from_numpy(lm),
            "flip": torch.from_numpy(flips.astype(np.int64)),
            "index": torch.tensor(int(r["index"]), dtype=torch.int64),
        }
        if needle:
            item["needle"] = torch.from_numpy(np.ascontiguousarray(needle[0]))[None]
        return item
