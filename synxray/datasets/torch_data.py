"""torch ``Dataset`` classes over built dataset folders, with LR made on the fly.

Every item is a dict of float32 tensors of shape ``(1, H, W)`` in ``[0, 1]``
(gray), the contract the TTSR code reads:

=========  ==================================================================
key        content
=========  ==================================================================
``HR``     the high-resolution image (a training patch or a test view)
``LR``     ``HR`` reduced x``scale`` by the sample's kernel (``H/scale``)
``LR_sr``  ``LR`` enlarged back to the HR size with PIL bicubic
``Ref``    the reference image
``Ref_sr`` ``Ref`` reduced x``scale`` and enlarged back, both with PIL bicubic,
           whatever the sample's kernel (thesis 6.3.1: the reference never
           sees the LR kernel, so an unseen test kernel is not leaked)
=========  ==================================================================

Splits: ``"train"`` and ``"test"`` as the manifest records them, and
``"val"``: training records held out for model selection (never the test
split).  ``val_fraction`` of the distinct input angles are held out
(a permutation seeded by the dataset's seed); where the training records come
from several patients (or CT series), one of them is held out as well, and the
validation split is that patient's records at the held-out angles.  ``"train"``
then excludes every held-out angle and the held-out patient, so the three
splits are disjoint by angle and, where several CTs exist, by CT.
``val_fraction=0`` (the default) keeps the manifest's training split whole.
``augment=True`` (training): a random horizontal flip and transpose per item,
the same for HR and Ref, drawn from ``generator`` before the LR is made.

The degradation kernel is ``kernel=None`` (the one the manifest records,
PIL bicubic by default), a name from :data:`synxray.degrade.KERNELS`, or
``"random"``: a kernel drawn per item among
:data:`synxray.degrade.TRAINING_KERNELS` (the DMK training of thesis 6.4),
from ``generator`` (default torch's global RNG, which a ``DataLoader`` seeds
per worker).  ``return_meta=True`` adds ``"meta"``: the kernel name and the
manifest record.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from synxray.datasets.manifest import read_header, read_manifest

__all__ = ["SynXrayRefSR", "ChestXrayRef", "SynXraySISR", "degrade_pair", "load_gray"]


def load_gray(path) -> np.ndarray:
    """A PNG as a 2-D ``uint8`` array."""
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("L"))


def degrade_pair(img8: np.ndarray, kernel: str, scale: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """``(down, down_up)``: ``img8`` reduced by ``kernel``, and that enlarged back with PIL bicubic."""
    from synxray.degrade import downscale, resize

    h, w = img8.shape
    if h % scale or w % scale:
        raise ValueError(f"image {img8.shape} is not a multiple of the scale {scale}")
    down = downscale(img8, kernel, scale)
    return down, resize(down, (h, w), "pil_bicubic")


def _tensor(img8: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img8, dtype=np.float32) / np.float32(255.0))[None]


def _angle_key(r) -> str:
    for k in ("input_angles", "angles", "images", "image"):
        if r.get(k) is not None:
            return repr(r[k])
    return repr(r.get("pair", r.get("index")))


def _patient_key(r) -> str:
    src = r.get("source")
    if isinstance(src, dict):
        return str(src.get("patient", src.get("series", src.get("ct"))))
    return ""


def _split_train(train: list, split: str, frac: float, seed: int) -> list:
    """Training records of ``split`` ("train" or "val"); see the module notes."""
    if frac == 0:
        return train
    angles = sorted({_angle_key(r) for r in train})
    n_val = max(1, int(round(frac * len(angles))))
    perm = np.random.default_rng([seed, 7071]).permutation(len(angles))
    val_angles = {angles[i] for i in perm[:n_val]}
    patients = sorted({_patient_key(r) for r in train})
    val_patient = (
        patients[int(np.random.default_rng([seed, 7072]).integers(len(patients)))] if len(patients) > 1 else None
    )

    def is_val_angle(r):
        return _angle_key(r) in val_angles

    def is_val_patient(r):
        return val_patient is None or _patient_key(r) == val_patient

    if split == "val":
        return [r for r in train if is_val_angle(r) and is_val_patient(r)]
    return [r for r in train if not is_val_angle(r) and (val_patient is None or not is_val_patient(r))]


class _Base(Dataset):
    recipes: tuple = ()

    def __init__(
        self,
        root,
        split="train",
        *,
        kernel=None,
        scale=4,
        generator=None,
        return_meta=False,
        val_fraction=0.0,
        augment=False,
    ):
        from synxray.degrade import KERNELS

        self.root = Path(root)
        header = read_header(self.root)
        if header["recipe"] not in self.recipes:
            raise ValueError(
                f"{str(self.root)!r} is a {header['recipe']!r} dataset; {type(self).__name__} reads "
                f"{' or '.join(self.recipes)}"
            )
        if split not in ("train", "val", "test"):
            raise ValueError(f"split must be 'train', 'val' or 'test', got {split!r}")
        if not (isinstance(val_fraction, (int, float)) and 0.0 <= val_fraction < 1.0):
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction!r}")
        if split == "val" and val_fraction == 0:
            raise ValueError("split='val' needs val_fraction > 0 (the share of training angles held out)")
        if kernel is not None and kernel != "random" and kernel not in KERNELS:
            raise ValueError(f"unknown kernel {kernel!r}; choose None, 'random' or one of {', '.join(KERNELS)}")
        if isinstance(scale, bool) or not isinstance(scale, int) or scale < 1:
            raise ValueError(f"scale must be a positive integer, got {scale!r}")
        self.header, self.split, self.kernel, self.scale = header, split, kernel, scale
        self.generator, self.return_meta = generator, return_meta
        self.augment = bool(augment)
        records = read_manifest(self.root)
        if split == "test":
            self.records = [r for r in records if r["split"] == "test"]
        else:
            train = [r for r in records if r["split"] == "train"]
            self.records = _split_train(
                train, split, float(val_fraction), int(header.get("config", {}).get("seed", 0) or 0)
            )
            if not self.records:
                raise ValueError(
                    f"{str(self.root)!r}: the {split!r} split is empty with val_fraction={val_fraction}; "
                    "the dataset has too few training angles or patients"
                )

    def _kernel(self, record) -> str:
        from synxray.degrade import TRAINING_KERNELS

        if self.kernel == "random":
            i = int(torch.randint(len(TRAINING_KERNELS), (1,), generator=self.generator))
            return TRAINING_KERNELS[i]
        return self.kernel or record.get("kernel", "pil_bicubic")

    def _augment(self, hr8, ref8):
        if not self.augment:
            return hr8, ref8
        flip, trans = (int(v) for v in torch.randint(2, (2,), generator=self.generator))
        ims = [hr8, ref8]
        if flip:
            ims = [None if im is None else im[:, ::-1] for im in ims]
        if trans and hr8.shape[0] == hr8.shape[1] and (ref8 is None or ref8.shape[0] == ref8.shape[1]):
            ims = [None if im is None else im.T for im in ims]
        return tuple(None if im is None else np.ascontiguousarray(im) for im in ims)

    def _item(self, hr8, ref8, kernel, record, lr8=None):
        if lr8 is None:
            hr8, ref8 = self._augment(hr8, ref8)
            lr8, lr_sr8 = degrade_pair(hr8, kernel, self.scale)
        else:
            from synxray.degrade import resize

            lr_sr8 = resize(lr8, hr8.shape, "pil_bicubic")
        if ref8 is None:  # SISR: no reference beyond the LR input itself
            ref8 = ref_sr8 = lr_sr8
        else:
            ref_sr8 = degrade_pair(ref8, "pil_bicubic", self.scale)[1]  # never the sample's kernel
        out = {
            "LR": _tensor(lr8),
            "LR_sr": _tensor(lr_sr8),
            "HR": _tensor(hr8),
            "Ref": _tensor(ref8),
            "Ref_sr": _tensor(ref_sr8),
        }
        if self.return_meta:
            out["meta"] = {"kernel": kernel, "record": record}
        return out


class SynXrayRefSR(_Base):
    """Items of a ``synxray dataset refsr`` folder.

    Parameters
    ----------
    root : path
        The dataset folder.
    split : {"train", "val", "test"}
        ``train`` / ``val``: one item per patch pair (input patch as HR, reference
        patch as Ref); ``val`` needs ``val_fraction > 0`` (module notes).  ``test``: one item per (group, reference level), the
        whole HR view with one reference.
    level : int, optional
        Test split only: keep only references of this level (1..4).
    kernel, scale, generator, return_meta, val_fraction, augment
        See the module notes.
    """

    recipes = ("refsr",)

    def __init__(
        self,
        root,
        split="train",
        *,
        level=None,
        kernel=None,
        scale=4,
        generator=None,
        return_meta=False,
        val_fraction=0.0,
        augment=False,
    ):
        super().__init__(
            root,
            split,
            kernel=kernel,
            scale=scale,
            generator=generator,
            return_meta=return_meta,
            val_fraction=val_fraction,
            augment=augment,
        )
        self.items = []
        for r in self.records:
            if split != "test":
                self.items.append((r, "input", "ref"))
                continue
            refs = sorted(k for k in r["files"] if k != "HR")
            if level is not None:
                if self.recipes == ("refsr",) and f"ref_L{level}" not in refs:
                    raise ValueError(f"level must be one of 1..{len(refs)}, got {level!r}")
                refs = [k for k in refs if k in (f"ref_L{level}", f"ref_{level}")]
            self.items += [(r, "HR", k) for k in refs]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        r, hk, rk = self.items[i]
        hr8 = load_gray(self.root / r["files"][hk])
        ref8 = load_gray(self.root / r["files"][rk])
        return self._item(hr8, ref8, self._kernel(r), r)


class ChestXrayRef(SynXrayRefSR):
    """Items of a ``synxray dataset xray`` folder; as :class:`SynXrayRefSR` (test levels carry no order)."""

    recipes = ("xray",)


class SynXraySISR(_Base):
    """Items of a ``synxray dataset sisr`` folder: whole HR views and their LR.

    With ``kernel=None`` the LR written in the folder is used (its kernel is
    the manifest's); any other kernel remakes LR from HR on the fly.  There is
    no reference: ``Ref`` and ``Ref_sr`` are ``LR_sr`` (no information beyond
    the input), so a RefSR network fed these items reduces to SISR.
    """

    recipes = ("sisr",)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, i: int) -> dict:
        r = self.records[i]
        hr8 = load_gray(self.root / r["files"]["HR"])
        kernel = self._kernel(r)
        lr8 = load_gray(self.root / r["files"]["LR"]) if kernel == r.get("kernel") and self.scale == 4 else None
        return self._item(hr8, None, kernel, r, lr8=lr8)
