"""The default super-resolution model that ships with synxray: its recipe, its weights, its loader.

The model is a small RCAN (x4, gray, the bicubic-upsampled LR added as a global residual),
trained by :func:`train_default` on fluoroscopy-look views rendered on the fly from the
example chest CT (``synxray fetch-example chest-ct-nifti``), each view also used with its
grey levels inverted (bone bright, as radiographs are displayed), LR made per sample by
PIL bicubic or OpenCV cubic x4.  Training is single-threaded and deterministic
(``torch.manual_seed``, ``torch.use_deterministic_algorithms``, views rendered fresh, no
cache), so the recipe gives the same weights bit for bit on the same machine and software.

The shipped weights are ``weights/rcan_default.pt`` next to this module: a plain
``state_dict`` of float32 tensors written by ``torch.save`` and read with
``torch.load(weights_only=True)``, its sha256 recorded in :data:`WEIGHTS_SHA256` and
checked on every load.

Reproduce them (one thread, a few thousand steps; sr/RESULTS.md gives the cost)::

    OMP_NUM_THREADS=1 nice -n 19 python -m synxray.sr.pretrained --train -o out/sr_default

which writes ``out/sr_default/rcan_default.pt`` and prints its sha256 and that of its
tensors (:func:`state_sha256`).

A reference-based (TTSR-family) model needs a reference view; :func:`pick_reference`
chooses one of the bundled ``weights/refs/*.png`` views of the same chest CT
(:data:`REFERENCE_VIEWS`) by the rule stated there.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import logging
import sys
from pathlib import Path

import numpy as np
import torch

__all__ = [
    "NETWORK",
    "RECIPE",
    "TINY",
    "WEIGHTS",
    "WEIGHTS_SHA256",
    "STATE_SHA256",
    "REFERENCE_VIEWS",
    "recipe_config",
    "train_default",
    "state_sha256",
    "file_sha256",
    "load_default",
    "reference_views",
    "pick_reference",
]

log = logging.getLogger("sr")

_HERE = Path(__file__).resolve().parent
#: The shipped weights (a ``state_dict`` file, :func:`torch.save`).
WEIGHTS = _HERE / "weights" / "rcan_default.pt"
#: sha256 of the file :data:`WEIGHTS` (checked by :func:`load_default`).
WEIGHTS_SHA256 = "d7dd67b2d1008ab7ed6f9359eae9835b4949018c10dec7b8cf03448d649af2c1"
#: sha256 of its tensors as :func:`state_sha256` computes it (what the recipe prints).
STATE_SHA256 = "2c9f7f3f3da0b6388fd657664d6b20b2bfebdaa1179ca93444888b0bfc2b6d63"
#: Folder of the bundled reference views for reference-based models.
REFS = _HERE / "weights" / "refs"

#: The default network (0.57 M parameters, 2.3 MB in float32).
NETWORK = {
    "type": "RCAN",
    "n_feats": 48,
    "n_resgroups": 2,
    "n_resblocks": 4,
    "reduction": 16,
    "in_channels": 3,
    "global_residual": True,
}

#: The full recipe: data (rendered from the example chest CT), kernels, budget.
RECIPE = {
    "network": NETWORK,
    "source": "chest_ct",
    "volume_size": 256,  # voxels on the CT's longest axis after block-mean downsampling
    "image_size": 256,  # rendered view side (HR pixels)
    "n_train": 200,  # training views (each also inverted: 400 images)
    "n_val": 4,
    "crop": 64,  # HR crop side
    "crops_per_pair": 8,
    "kernels": ["pil_bicubic", "cv_cubic"],  # one drawn per sample and epoch
    "batch_size": 8,
    "lr": 2.0e-4,
    "max_steps": 5000,
    "val_every": 3,  # epochs
    "seed": 0,
}

#: A tiny version of the recipe (seconds): the same code path on the phantom, for the reproduction test.
TINY = dict(
    RECIPE,
    network=dict(NETWORK, n_feats=8, n_resgroups=1, n_resblocks=1, reduction=4),
    source="phantom",
    volume_size=32,
    image_size=32,
    n_train=4,
    n_val=1,
    crop=16,
    crops_per_pair=2,
    batch_size=2,
    max_steps=6,
    val_every=1,
)


def recipe_config(recipe: dict, out_dir) -> dict:
    """The validated :mod:`sr.config` config of a recipe (:data:`RECIPE` or :data:`TINY`), output in ``out_dir``."""
    from synxray.sr.config import validate

    r = recipe
    return validate(
        {
            "name": "RCAN-default",
            "seed": r["seed"],
            "device": "cpu",
            "network": copy.deepcopy(r["network"]),
            "losses": [{"type": "L1Loss", "weight": 1.0}],
            "data": {
                "source": r["source"],
                "volume_size": r["volume_size"],
                "image_size": r["image_size"],
                "n_train": r["n_train"],
                "n_val": r["n_val"],
                "n_test": 1,
                "min_test_angle": 0.0,  # no test split is used: the model is scored on real radiographs
                "seed": r["seed"],
                "crop": r["crop"],
                "crops_per_pair": r["crops_per_pair"],
                "kernels": list(r["kernels"]),
                "cache_dir": None,  # rendered fresh, so the recipe depends on the CT and the code only
            },
            "train": {
                "epochs": 100000,
                "max_steps": r["max_steps"],
                "batch_size": r["batch_size"],
                "lr": r["lr"],
                "val_every": r["val_every"],
                "log_every": 50,
                "out_dir": str(out_dir),
                "threads": 1,
                "deterministic": True,
                "progress": False,
                "resume": "auto",
            },
        }
    )


def _datasets(cfg: dict) -> dict:
    """Training views and their grey-level inverses as one :class:`~sr.data.PairDataset`, and the validation views."""
    from synxray.sr.data import PairDataset, rendered_views

    d = cfg["data"]
    views = rendered_views(d)
    hr, ref, _ = views["train"]
    hr = np.concatenate([hr, 255 - hr])
    ref = np.concatenate([ref, 255 - ref])
    train = PairDataset(hr, ref, d["crop"], d["crops_per_pair"], d["kernels"], augment=True, seed=d["seed"])
    vhr, vref, _ = views["val"]
    val = PairDataset(vhr, vref, None, 1, ("pil_bicubic",), seed=d["seed"])
    return {"train": train, "val": val}


def state_sha256(state: dict) -> str:
    """sha256 over a state dict's names, dtypes, shapes and tensor bytes, in key order (independent of the file format)."""
    h = hashlib.sha256()
    for k in sorted(state):
        t = state[k].detach().cpu().contiguous()
        h.update(f"{k}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def file_sha256(path) -> str:
    """sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def train_default(out_dir, recipe: dict | None = None) -> dict:
    """Train the default model by ``recipe`` (default :data:`RECIPE`) in ``out_dir``; returns a summary.

    Writes the training run (``last.pt``, logs) and ``rcan_default.pt``, the final weights as a
    plain state dict.  A killed run resumes from ``last.pt`` when called again with the same
    ``out_dir`` (bit for bit: the trainer restores its RNG state).

    Returns
    -------
    dict
        ``{"weights": path, "file_sha256", "state_sha256", "train_cpu_s", "step", "best_val_psnr"}``.
    """
    from synxray.sr.train import load_checkpoint, train

    recipe = RECIPE if recipe is None else recipe
    out = Path(out_dir)
    torch.set_num_threads(1)
    torch.manual_seed(int(recipe["seed"]))
    torch.use_deterministic_algorithms(True)
    cfg = recipe_config(recipe, out)
    summary = train(cfg, _datasets(cfg))
    state = load_checkpoint(out / "last.pt")["model"]
    state = {k: v.detach().cpu().float().contiguous().clone() for k, v in state.items()}
    target = out / "rcan_default.pt"
    tmp = target.with_suffix(".pt.part")
    torch.save(state, tmp)
    tmp.replace(target)
    (out / "recipe.json").write_text(json.dumps(recipe, indent=1) + "\n")
    return {
        "weights": str(target),
        "file_sha256": file_sha256(target),
        "state_sha256": state_sha256(state),
        "train_cpu_s": summary.get("train_cpu_s"),
        "step": summary.get("step"),
        "best_val_psnr": summary.get("best_val_psnr"),
    }


def _read_state(path) -> dict:
    import pickle

    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise ValueError(f"{path} holds pickled objects other than tensors; refused") from None
    except Exception as exc:
        raise ValueError(f"{path} is not a readable weights file ({type(exc).__name__})") from None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path} is not a state dict of tensors")
    return state


def load_default(device="cpu", path=None, sha256: str | None = WEIGHTS_SHA256):
    """The shipped default model in eval mode on ``device``; returns ``(net, config)`` like ``load_model``.

    ``path`` (default :data:`WEIGHTS`) is checked against ``sha256`` (default
    :data:`WEIGHTS_SHA256`; ``None`` skips the check) before it is read.

    Raises
    ------
    ValueError
        If the file is missing, has another hash, or does not match :data:`NETWORK`.
    """
    from synxray.sr.archs import build_network
    from synxray.sr.train import resolve_device

    path = Path(WEIGHTS if path is None else path)
    if not path.is_file():
        raise ValueError(
            f"the default SR weights {path} are missing (a damaged install); reinstall synxray, or "
            "pass --checkpoint, or rebuild them: python -m synxray.sr.pretrained --train -o out/sr_default"
        )
    if sha256 is not None and (got := file_sha256(path)) != sha256:
        raise ValueError(
            f"the default SR weights {path} have sha256 {got[:12]}..., expected {sha256[:12]}...: "
            "the file is damaged or replaced; reinstall synxray"
        )
    state = _read_state(path)
    net = build_network(dict(NETWORK))
    want = net.state_dict()
    if set(want) != set(state) or any(tuple(want[k].shape) != tuple(state[k].shape) for k in want):
        raise ValueError(f"{path} does not match the default network {NETWORK}; the file is damaged")
    net.load_state_dict(state)
    dev = resolve_device(device) if isinstance(device, str) else device
    return net.to(dev).eval(), {"name": "RCAN-default", "network": dict(NETWORK)}


# ---------------------------------------------------------------- bundled reference views

#: The bundled reference views: ``(file stem, (tx, ty) degrees)`` of the example chest CT
#: (volume 256, view side 256), each in the fluoroscopy look (``_fl``) and inverted (``_rg``,
#: bone bright as a displayed radiograph).
REFERENCE_VIEWS = (
    ("ap", (0.0, 0.0)),
    ("oblique_a", (45.0, 0.0)),
    ("lateral", (90.0, 0.0)),
    ("oblique_b", (-45.0, 0.0)),
)


def make_references(out_dir) -> list[Path]:
    """Render the bundled reference views (:data:`REFERENCE_VIEWS`) into ``out_dir`` as 8-bit PNGs."""
    from PIL import Image

    from synxray.sr.data import load_volume, render_views

    vol, _ = load_volume("chest_ct", 256)
    views = render_views(vol, [a for _, a in REFERENCE_VIEWS], 256)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for (stem, _), v in zip(REFERENCE_VIEWS, views):
        for tag, im in (("fl", v), ("rg", 255 - v)):
            p = out / f"{stem}_{tag}.png"
            Image.fromarray(np.ascontiguousarray(im)).save(p, optimize=True)
            paths.append(p)
    return paths


def reference_views(folder=None) -> dict:
    """``{file stem: uint8 (H, W)}`` of the PNG reference views in ``folder`` (default the bundled set), by name."""
    from PIL import Image

    folder = Path(REFS if folder is None else folder)
    files = sorted(folder.glob("*.png"))
    if not files:
        raise ValueError(f"no reference views (*.png) in {folder}; pass --ref IMG")
    return {p.stem: np.asarray(Image.open(p).convert("L")) for p in files}


def _thumb(img8: np.ndarray, side: int = 32) -> np.ndarray:
    """Zero-mean, unit-norm ``side x side`` thumbnail (PIL bicubic) of a uint8 image, float64."""
    from synxray.degrade import resize

    t = resize(np.ascontiguousarray(img8), (side, side), "pil_bicubic").astype(np.float64)
    t -= t.mean()
    n = np.linalg.norm(t)
    return t / n if n > 0 else t


def pick_reference(lr8: np.ndarray, refs: dict | None = None) -> tuple[str, np.ndarray]:
    """The reference view nearest ``lr8``: ``(name, uint8 image)``.

    Rule: every image (the LR and each reference) is resized to 32 x 32 (PIL bicubic,
    aspect ignored), its mean removed and scaled to unit norm; the reference with the
    largest dot product with the LR's thumbnail (normalised cross-correlation) wins, ties
    to the first name in sorted order.  Both grey-level polarities are in the set, so the
    rule also picks the polarity.
    """
    refs = reference_views() if refs is None else refs
    q = _thumb(lr8)
    scores = {name: float((_thumb(im) * q).sum()) for name, im in sorted(refs.items())}
    best = max(scores, key=lambda n: (scores[n], -sorted(scores).index(n)))
    return best, refs[best]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m synxray.sr.pretrained", description=__doc__.split("\n")[0])
    p.add_argument("--train", action="store_true", help="train the default model by the full recipe")
    p.add_argument("--tiny", action="store_true", help="the tiny recipe (seconds; for tests)")
    p.add_argument("--references", action="store_true", help="render the bundled reference views into -o")
    p.add_argument("-o", "--out", required=True, help="output folder (e.g. out/sr_default)")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s", stream=sys.stderr)
    if a.references:
        for path in make_references(a.out):
            print(path)
    if a.train or a.tiny:
        print(json.dumps(train_default(a.out, TINY if a.tiny else RECIPE)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
