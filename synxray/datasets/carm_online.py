"""C-arm views rendered while a network trains: :class:`OnlineCarm`, a torch ``IterableDataset``.

The poses are those of the ``carm`` recipe (:mod:`synxray.datasets.carm_plan`): the same ranges,
checks and defaults (:func:`~synxray.datasets.carm_plan.plan_carm`'s keywords), and view ``i``
draws from ``default_rng([seed, i])`` (:func:`~synxray.datasets.carm_plan.view_pose`) and belongs
to CT ``i % len(cts)``.  So view ``i`` of an ``OnlineCarm`` is view ``i`` of
``synxray dataset carm`` with the same seed and options, pixel for pixel.

Which views an iteration yields
-------------------------------
An epoch holds ``length`` views, the global indices ``epoch * length + j`` for ``j`` in
``0 .. length - 1`` (:meth:`OnlineCarm.set_epoch`).  They are cut into chunks of ``batch`` views
(1 with ``batch=None``); worker ``w`` of ``W`` (``torch.utils.data.get_worker_info``) renders the
chunks ``w, w + W, w + 2W, ...``.  A ``DataLoader`` takes the workers' outputs in turn, so with
``batch=B`` and ``DataLoader(batch_size=None)`` the batches arrive in the order of the indices,
whatever the number of workers, and a run replays exactly.

Items
-----
A dict; with ``batch=B`` every tensor has a leading axis of B (the views of one sweep):

=============  ==================================================================================
key            content
=============  ==================================================================================
``image``      float32 (1, H, W) on the projector's device: the recipe's image value ``t``
               (``exp(-p)`` for ``attenuation``, ``I / I0`` for ``physics``, ``I / 255`` for
               ``lut``; a needle drawn in); with ``quantize=True`` the value the recipe stores:
               ``rint(clip(t, 0, 1) * 65535) / 65535`` for ``image_format="png16"`` (what
               :class:`CarmViews` reads), float32 ``t`` for ``npy`` and ``tiff``
``integral``   float32 (1, H, W) on the device, ``attenuation`` and ``physics`` only: the line
               integral ``p`` (``-log(I / I0)`` for ``physics``)
``pose``       float32 (6,): ``primary, secondary, inplane`` (degrees), isocentre (mm, CT frame)
``distances``  float32 (2,): ``sid, sdd`` (mm)
``matrix``     float64 (4, 4): :meth:`synxray.carm.Geometry.matrix` with ``(0, 0, 0, 1)`` appended
``landmarks``  float32 (K, 3): ``row, col, visible`` of the given landmarks (K = 0 without)
``index``      int64 (): the view's global index
=============  ==================================================================================

The labels (all but ``image`` and ``integral``) are on the CPU.  Masks, line lengths and the needle
chord are not rendered online (each mask would cost one more render per view; ``labels`` is refused);
build the recipe for them.  ``physics`` with ``noise`` renders view ``i`` alone with the recipe's
noise seed (:func:`~synxray.datasets.carm_plan.view_noise_seed`) and stacks the views (a copy).

No copy
-------
The renderer's output goes to torch as it is: on Warp the kernel's output array by
``wp.to_torch`` (the ``integral`` tensor is that array's memory), on Numba the kernel's NumPy
output by ``torch.from_numpy``; ``image`` is the render's own tensor, and a batch is the sweep's
(V, H, W) tensor viewed as (V, 1, H, W).  Copies happen only where stated: ``lut``'s division by
255 (a new tensor), ``quantize=True`` (through the host), and a ``DataLoader`` with workers,
which sends every tensor through shared memory.  For CUDA rendering iterate in the main process
(``num_workers=0``).

Memory
------
Each worker holds its own resident projector per CT, built on first iteration inside the worker
(never pickled).  :class:`OnlineCarm` checks the estimate of all ``workers`` of them at once with
:func:`synxray._shared.memory.check_memory` when it is made, before any worker starts, and a
worker refuses to run when the ``DataLoader`` started more workers than that.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from synxray._shared.memory import check_memory
from synxray.datasets.carm_plan import plan_carm, project_landmarks, view_pose

__all__ = ["OnlineCarm", "BYTES_PER_VOXEL"]

#: Resident bytes per CT voxel per worker in the estimate: the HU copy, the prepared field and the
#: renderer's float32 volume (12.3-13.0 bytes of RSS measured on the native chest CT), with a margin.
BYTES_PER_VOXEL = 16


def _count(name, v, lo):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


class OnlineCarm(IterableDataset):
    """Fresh C-arm views of ``cts`` per item, rendered by a resident projector (module docstring).

    Parameters
    ----------
    cts : list of str
        CT sources as :func:`~synxray.datasets.carm_plan.plan_carm` takes them (``phantom:N``, a DICOM
        folder, NIfTI, ``.npy``).
    seed : int
        Seed of the poses (>= 0): view ``i`` is the recipe's view ``i`` of this seed.
    length : int
        Views per epoch (>= 1).
    batch : int, optional
        Views per item, rendered in one sweep (one kernel launch for the ray methods); None: one view per
        item, no leading axis.
    workers : int
        Processes that will hold a projector (the ``DataLoader``'s ``num_workers``, or 1 for the main
        process); their memory is checked together here.
    device, backend : str
        Where and with which kernels the projector renders (``"cpu"``, ``"cuda:0"``; ``"warp"`` or
        ``"numba"``).  The recipe renders with Warp on the CPU.
    quantize : bool
        Yield the recipe's stored 16-bit value instead of the float image (a copy through the host).
    epoch : int
        First epoch (:meth:`set_epoch`).
    **plan_options
        The recipe's pose ranges, detector, model and landmarks (:func:`plan_carm` keywords: ``primary``,
        ``secondary``, ``sid``, ``sdd``, ``iso_jitter_mm``, ``detector_shape``, ``pitch_mm``, ``model``,
        ``physics``, ``needle``, ``landmarks``, ``image_format``), checked as the recipe checks them.

    Raises
    ------
    ValueError
        One line: a bad option (as the recipe's), or the projectors of ``workers`` processes would exceed the
        memory limit.
    """

    def __init__(
        self, cts, seed=0, length=1000, *, batch=None, workers=1, device="cpu", backend="warp", quantize=False,
        epoch=0, **plan_options,
    ):  # fmt: skip
        self.length = _count("length", length, 1)
        self.batch = None if batch is None else _count("batch", batch, 1)
        self.workers = _count("workers", workers, 1)
        if not isinstance(quantize, bool):
            raise ValueError(f"quantize must be True or False, got {quantize!r}")
        self.quantize = quantize
        self.device, self.backend = str(device), backend
        cts = [cts] if isinstance(cts, str) else list(cts)
        if "n_views" in plan_options or "block" in plan_options:
            raise TypeError("OnlineCarm takes length and batch, not n_views or block")
        if plan_options.get("labels") is not None:
            raise ValueError("OnlineCarm renders images, not label masks: leave labels out (build the recipe for them)")
        # one view per CT: the plan's checks, its config (ranges, pitch per CT) and each CT's shape and spacing
        plan = plan_carm(cts, len(cts), seed, **plan_options)
        self.seed, self.config, self.sources = int(plan.config["seed"]), plan.config, plan.sources
        self.model = self.config["model"]
        lm = self.config["landmarks"]
        self.landmarks = None if lm is None else np.asarray(lm, np.float64)
        self._needle = None
        if self.config.get("needle") is not None:
            from synxray.carm.needle import Needle

            self._needle = Needle(**self.config["needle"])
        self.set_epoch(epoch)
        H, W = self.config["detector_shape"]
        voxels = sum(math.prod(s["shape"]) for s in self.sources)
        per_worker = BYTES_PER_VOXEL * voxels + 64 * (self.batch or 1) * H * W
        check_memory(
            self.workers * per_worker,
            f"OnlineCarm's resident projectors in {self.workers} worker(s)",
            "use fewer workers, a smaller CT or a smaller detector",
        )
        self._projectors = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_projectors"] = None  # each worker builds its own
        return state

    def set_epoch(self, epoch: int) -> None:
        """Yield the views ``epoch * length ..`` from the next iteration on (an integer >= 0).

        A ``DataLoader`` copies the dataset into its workers when an iteration starts, so call this before
        iterating (with ``persistent_workers=True`` the workers keep the epoch they started with).
        """
        self.epoch = _count("epoch", epoch, 0)

    def __len__(self) -> int:
        """Items per epoch: views, or batches of ``batch`` views (the last may be shorter)."""
        return self.length if self.batch is None else -(-self.length // self.batch)

    def projector(self, series: int):
        """The resident :class:`synxray.carm.CarmProjector` of CT ``series`` in this process (built once).

        Made as the recipe makes its image projector (the same prepared volume and, for ``physics``, the
        plan's spectrum, mAs, noise and the ``transmission`` look), on this dataset's device and backend.
        """
        if self._projectors is None:
            self._projectors = {}
        if series not in self._projectors:
            from synxray.carm import CarmProjector, PreparedVolume
            from synxray.datasets.carm_plan import _load_hu, _spectrum

            hu, spacing = _load_hu(self.sources[series]["ct"])
            kw = {"model": self.model, "device": self.device, "backend": self.backend}
            if self.model == "physics":
                ph = self.config.get("physics") or {"kvp": None, "energy_kev": None, "mas": 1.0, "noise": False}
                kw |= {"spectrum": _spectrum(ph), "mas": ph["mas"], "noise": bool(ph["noise"]), "look": "transmission"}
            self._projectors[series] = CarmProjector(PreparedVolume(hu, spacing=spacing), **kw)
        return self._projectors[series]

    def _sweep(self, series, geoms, indices, seed):
        """One CT's views: one sweep, or with physics noise one render per view at the recipe's noise seed."""
        proj = self.projector(series)
        if not (self.config.get("physics") or {}).get("noise"):
            return proj.sweep(geoms, needle=self._needle)
        from synxray.carm.image import Stack
        from synxray.datasets.carm_plan import view_noise_seed

        outs = [proj.render(g, needle=self._needle, seed=view_noise_seed(seed, i)) for g, i in zip(geoms, indices)]
        return Stack(torch.stack([o.image for o in outs]), torch.stack([o.integral for o in outs]))

    def geometry(self, index: int):
        """The :class:`synxray.carm.Geometry` of global view ``index``."""
        return view_pose(self.seed, index, self.sources[index % len(self.sources)], self.config)

    def render(self, indices, seed=None) -> dict:
        """The views of global ``indices`` as one batch dict (module docstring), rendered one sweep per CT.

        ``seed`` draws the poses from another seed (default the dataset's): a stream disjoint from training,
        with the same projectors (validation).
        """
        seed = self.seed if seed is None else _count("seed", seed, 0)
        indices = [int(i) for i in indices]
        n = len(self.sources)
        geoms = [view_pose(seed, i, self.sources[i % n], self.config) for i in indices]
        parts = {}
        for s in sorted({i % n for i in indices}):
            pos = [k for k, i in enumerate(indices) if i % n == s]
            parts[s] = (pos, self._sweep(s, [geoms[k] for k in pos], [indices[k] for k in pos], seed))
        if len(parts) == 1:
            ((_, out),) = parts.values()
            img, integ = out.image, out.integral
        else:  # views of several CTs: stacked back into index order (a copy)
            order = np.argsort(np.concatenate([p for p, _ in parts.values()]))
            img = torch.cat([o.image for _, o in parts.values()])[order]
            integ = None if self.model == "lut" else torch.cat([o.integral for _, o in parts.values()])[order]
        if self.quantize:
            from synxray.datasets.carm_plan import transmission_u16

            t = img.cpu().numpy().astype(np.float64)
            t = t / 255.0 if self.model == "lut" else t
            q = transmission_u16(t).astype(np.float32) / 65535.0 if self.config["image_format"] == "png16" else t
            img = torch.from_numpy(q.astype(np.float32)).to(img.device)
        elif self.model == "lut":
            img = img / 255.0
        V = len(indices)
        mats, lms = np.zeros((V, 4, 4)), []
        for k, (i, g) in enumerate(zip(indices, geoms)):
            src = self.sources[i % n]
            mats[k] = np.eye(4)
            mats[k, :3] = g.matrix(src["shape"], src["spacing"])
            lm = (
                np.zeros((0, 3))
                if self.landmarks is None
                else project_landmarks(g, self.landmarks, src["shape"], src["spacing"])
            )
            lms.append(lm)
        out = {"image": img.unsqueeze(1)}
        if integ is not None:
            out["integral"] = integ.unsqueeze(1)
        out |= {
            "pose": torch.tensor(
                [[g.primary, g.secondary, g.inplane, *g.isocenter] for g in geoms], dtype=torch.float32
            ),
            "distances": torch.tensor([[g.sid, g.sdd] for g in geoms], dtype=torch.float32),
            "matrix": torch.from_numpy(mats),
            "landmarks": torch.from_numpy(np.stack(lms).astype(np.float32)),
            "index": torch.tensor(indices, dtype=torch.int64),
        }
        return out

    def __iter__(self):
        info = get_worker_info()
        wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
        if nw > self.workers:
            raise ValueError(
                f"OnlineCarm checked the memory of {self.workers} worker(s) but the DataLoader started {nw}: "
                f"make it with workers={nw}"
            )
        chunk = self.batch or 1
        base = self.epoch * self.length
        for c in range(wid, -(-self.length // chunk), nw):
            idx = range(base + c * chunk, base + min(self.length, (c + 1) * chunk))
            out = self.render(idx)
            yield out if self.batch is not None else {k: v[0] for k, v in out.items()}
