"""torch ``Dataset`` over a built ``carm`` dataset folder (:mod:`synxray.datasets.carm_plan`).

Each item is a dict of tensors:

=============  ==================================================================================
key            content
=============  ==================================================================================
``image``      float32 (1, H, W) in [0, 1]: the stored 16-bit transmission divided by 65535
``pose``       float32 (6,): ``primary, secondary, inplane`` (degrees) and the isocentre (mm, CT
               frame axes 0, 1, 2)
``matrix``     float64 (4, 4): :meth:`synxray.carm.Geometry.matrix` of the view (voxel indices to
               homogeneous pixel coordinates) with the row ``(0, 0, 0, 1)`` appended
``masks``      uint8 (M, H, W), 0/1, in the order of ``materials``
``lengths``    float32 (M, H, W): line length in mm through each material
``landmarks``  float32 (K, 3): ``row, col, visible`` (row and col NaN behind the source); (0, 3)
               when the dataset has no landmarks
``index``      int64 (): the view's index in the plan
=============  ==================================================================================

No augmentation is applied: the pose, masks and landmarks stay those the files state.
Files are read with no pickle (PNG, JSON, ``np.load(allow_pickle=False)``), so the dataset is
safe with ``DataLoader(num_workers > 0)`` (items are read on demand; nothing is opened in
``__init__`` but the manifest).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from synxray.datasets.manifest import contained_path, read_header, read_manifest

__all__ = ["CarmViews"]


class CarmViews(Dataset):
    """The views of a ``carm`` dataset folder, in manifest order.

    Parameters
    ----------
    root : path
        A finished ``synxray dataset carm`` output folder.

    Raises
    ------
    ValueError
        If the folder is not a finished ``carm`` dataset.
    """

    def __init__(self, root):
        self.root = Path(root)
        header = read_header(self.root)
        if header.get("recipe") != "carm":
            raise ValueError(f"{self.root} holds a {header.get('recipe')!r} dataset, not a carm one")
        self.config = header["config"]
        self.sources = header["sources"]
        self.materials = tuple(self.config["materials"])
        self.records = read_manifest(self.root)

    def __len__(self) -> int:
        return len(self.records)

    def _path(self, rel) -> Path:
        return contained_path(self.root, rel)

    def __getitem__(self, i: int) -> dict:
        from PIL import Image

        from synxray.carm.geometry import Geometry

        r = self.records[i]
        f = r["files"]
        with Image.open(self._path(f["image"])) as im:
            img = np.asarray(im, dtype=np.uint16)
        g = Geometry.load(self._path(f["pose"]))
        src = self.sources[r["series"]]
        m = np.eye(4)
        m[:3] = g.matrix(src["shape"], src["spacing"])
        pose = [g.primary, g.secondary, g.inplane, *g.isocenter]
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
        return {
            "image": torch.from_numpy(img.astype(np.float32) / 65535.0)[None],
            "pose": torch.tensor(pose, dtype=torch.float32),
            "matrix": torch.from_numpy(m),
            "masks": torch.from_numpy(np.stack(masks).astype(np.uint8)),
            "lengths": torch.from_numpy(np.stack(lengths).astype(np.float32)),
            "landmarks": torch.from_numpy(lm),
            "index": torch.tensor(int(r["index"]), dtype=torch.int64),
        }
