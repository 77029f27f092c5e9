"""2D/3D registration: fit the rigid C-arm pose of an X-ray to a CT by gradient descent on the ray-driven projector.

The six rigid degrees of freedom are those of :class:`synxray.carm.Geometry`:
``primary``, ``secondary``, ``inplane`` (degrees) and ``isocenter`` (mm in the
CT frame); the detector, ``sid`` and ``sdd`` stay those of ``geometry0``.
Each level of a coarse-to-fine pyramid renders the CT through a detector of
``f``-times larger pixels (``f`` = 4, 2, 1 by default) and compares it with
the target averaged over ``f x f`` blocks; the similarity is normalised
cross-correlation (NCC), gradient NCC (the NCC of the row and column
differences, after Penney et al. 1998) or their mean.  The optimiser is
L-BFGS with a strong-Wolfe line search (default) or Adam, on the angles in
degrees and the isocentre in units of 2 mm.  Stopping rule per level: at most
``max_iters`` evaluations; L-BFGS also stops when the loss or the
directional derivative changes by less than ``tol``; Adam when the loss has
not improved by ``tol`` for ``patience`` iterations (its learning rate is
halved at half that).  Each level starts from the best pose of the previous.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import NamedTuple

import numpy as np
import torch

from synxray._shared.checks import check_number
from synxray.carm import levels as _lv
from synxray.carm.geometry import Geometry
from synxray.carm.pose import Pose, render
from synxray.carm.rays import DEFAULT_STEP, RayProjector

__all__ = ["register", "Registration", "SIMILARITIES", "ncc", "gradient_ncc", "pose_error"]

#: Accepted values of ``similarity``.
SIMILARITIES = ("ncc", "gncc", "ncc+gncc")
#: Accepted values of ``kind``.
KINDS = ("integral", "image")
_FIT = ("primary", "secondary", "inplane", "isocenter")
_UNIT = {"primary": 1.0, "secondary": 1.0, "inplane": 1.0, "isocenter": 2.0}  # degrees, mm
#: Accepted values of ``optimizer``.
OPTIMIZERS = ("lbfgs", "adam")
#: ``lod="auto"``: each pyramid level renders the coarsest volume level whose cell is at most this fraction of
#: its pixel footprint at the isocentre (:func:`synxray.carm.levels.auto_level`).
LOD_FRACTION = 1.0


class Registration(NamedTuple):
    """Result of :func:`register`.

    Attributes
    ----------
    geometry : Geometry
        ``geometry0`` with the fitted ``primary``, ``secondary``, ``inplane``
        and ``isocenter`` (explicit, mm in the CT frame).
    losses : list of float
        ``1 - similarity`` at every iteration, all levels in order.
    seconds : float
        Wall time of the whole registration.
    iterations : int
        Forward + backward evaluations.
    levels : list of (int, int)
        ``(factor, iterations)`` per pyramid level.
    """

    geometry: Geometry
    losses: list
    seconds: float
    iterations: int
    levels: list


def ncc(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Normalised cross-correlation of two images of one shape, in [-1, 1] (0 for a constant image)."""
    a = a - a.mean()
    b = b - b.mean()
    den = torch.sqrt((a * a).sum() * (b * b).sum())
    return (a * b).sum() / den.clamp_min(1e-30)


def gradient_ncc(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Mean NCC of the row differences and of the column differences (edges, insensitive to smooth background)."""
    return 0.5 * (ncc(a[1:] - a[:-1], b[1:] - b[:-1]) + ncc(a[:, 1:] - a[:, :-1], b[:, 1:] - b[:, :-1]))


def _similarity(name):
    if name == "ncc":
        return ncc
    if name == "gncc":
        return gradient_ncc
    return lambda a, b: 0.5 * (ncc(a, b) + gradient_ncc(a, b))


def pose_error(a: Geometry, b: Geometry, shape=None, spacing=None) -> tuple[float, float]:
    """Rotation error (degrees, the angle of ``R_a^T R_b``) and isocentre distance (mm) between two poses."""
    r = a.rotation().T @ b.rotation()
    ang = math.degrees(math.acos(float(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))
    if a.isocenter is None or b.isocenter is None:
        if shape is None or spacing is None:
            raise ValueError("pose_error needs shape and spacing when a geometry has the default isocentre")
    dist = float(np.linalg.norm(a._iso(shape, spacing) - b._iso(shape, spacing)))
    return ang, dist


def _coarse(geometry: Geometry, f: int) -> Geometry:
    """The detector of ``f x f`` blocks of pixels: block centres, same field of view."""
    H, W = geometry.detector_shape
    Hc, Wc = H // f, W // f
    pr, pc = geometry.pixel_pitch
    pp = (geometry.principal_point[0] + pr * (H - f * Hc) / 2.0, geometry.principal_point[1] + pc * (W - f * Wc) / 2.0)
    return dataclasses.replace(geometry, detector_shape=(Hc, Wc), pixel_pitch=(pr * f, pc * f), principal_point=pp)


def _pool(img: torch.Tensor, f: int) -> torch.Tensor:
    H, W = img.shape
    Hc, Wc = H // f, W // f
    return img[: Hc * f, : Wc * f].reshape(Hc, f, Wc, f).mean(dim=(1, 3))


def _check_target(target, kind, shape):
    if not isinstance(kind, str) or kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r}; choose one of {', '.join(KINDS)}")
    t = (
        target.detach().cpu().double()
        if isinstance(target, torch.Tensor)
        else torch.from_numpy(np.asarray(target, dtype=np.float64))
    )
    if t.ndim != 2:
        raise ValueError(f"target must be a 2-D image (H, W), got shape {tuple(t.shape)}")
    if tuple(t.shape) != tuple(shape):
        raise ValueError(
            f"target shape {tuple(t.shape)} does not match geometry0.detector_shape {tuple(shape)}; "
            f"render or crop the X-ray to the detector"
        )
    if not torch.isfinite(t).all():
        raise ValueError("target holds NaN/inf values")
    if kind == "image":
        if (t <= 0).any() or (t > 1).any():
            raise ValueError(
                "kind='image' needs a transmission image in (0, 1]; pass the line integral with kind='integral' instead"
            )
        t = -torch.log(t)
    if float(t.std()) == 0.0:
        raise ValueError("target is a constant image; nothing to register")
    return t


def _check_options(scales, geometry0, optimizer, similarity) -> list:
    """The optimiser and similarity names; the pyramid factors kept: integers >= 1 whose level keeps 16 pixels a
    side (1 always)."""
    if not isinstance(optimizer, str) or optimizer not in OPTIMIZERS:
        raise ValueError(f"unknown optimizer {optimizer!r}; choose one of {', '.join(OPTIMIZERS)}")
    if not isinstance(similarity, str) or similarity not in SIMILARITIES:
        raise ValueError(f"unknown similarity {similarity!r}; choose one of {', '.join(SIMILARITIES)}")
    if any(isinstance(f, bool) or not isinstance(f, (int, np.integer)) or f < 1 for f in scales):
        raise ValueError(f"scales must be integers >= 1 (pixel block sizes, coarse to fine), got {tuple(scales)}")
    levels_f = [int(f) for f in scales if min(geometry0.detector_shape) // int(f) >= 16 or int(f) == 1]
    if not levels_f:
        raise ValueError(f"scales {tuple(scales)} leave no level with at least 16x16 pixels; include 1")
    return levels_f


def register(
    volume, target, geometry0: Geometry, *, kind="integral", similarity="ncc", scales=(4, 2, 1), method="trilinear",
    step=None, optimizer="lbfgs", lr=(1.0, 0.5, 0.25), max_iters=(40, 30, 20), tol=1e-7, patience=6, spacing=None,
    mu_water=None, device=None, threads=None, projector=None, callback=None, lod="auto",
) -> Registration:  # fmt: skip
    """Fit the rigid pose (primary, secondary, inplane, isocentre) of an X-ray to a CT volume.

    Parameters
    ----------
    volume : synxray.Volume or array_like (n, h, w)
        Anything :func:`synxray.render_carm` takes (HU float, gray uint8,
        a Volume); ignored when ``projector`` is given.
    target : array_like or torch.Tensor (H, W)
        The X-ray on ``geometry0``'s detector: the line integral ``int mu
        ds`` (``kind="integral"``), or the transmission ``exp(-integral)``
        in (0, 1] (``kind="image"``).
    geometry0 : Geometry
        The starting pose and the detector (shape, pitch, principal point,
        SID, SDD, projection), which stay fixed.
    similarity : {"ncc", "gncc", "ncc+gncc"}
    scales : sequence of int
        Pyramid factors, coarse to fine; levels whose detector would have
        under 16 pixels a side are dropped (too coarse to steer: on a
        48 x 48 phantom view a 12 x 12 level led the fit astray).
    method, step
        Ray integration, as :class:`synxray.carm.rays.RayProjector`; ``step``
        (mm) grows with the level factor by default.
    optimizer : {"lbfgs", "adam"}
    lr, max_iters : float or sequence, int or sequence
        Adam learning rate (degrees, 2 mm per step) and the cap on loss
        evaluations (forward + backward), per level.
    tol, patience
        Stopping rule (module docstring).
    projector : synxray.carm.rays.RayProjector, optional
        A resident volume to reuse across registrations.
    callback : callable, optional
        ``callback(level_factor, iteration, loss, pose)`` after every step.
    lod : "auto" or int
        Volume level of detail (:mod:`synxray.carm.levels`, the 2 x 2 x 2 mean of ``mu``) per pyramid level.
        ``"auto"`` (default): the coarsest level whose cell is at most :data:`LOD_FRACTION` of that pyramid
        level's pixel footprint at the isocentre (level 1 for 128^2 pixels of 3.2 mm on a 0.7 mm CT); an int:
        that level at every pyramid level (0: the native volume throughout).  The levels are made once per
        ``projector`` and kept on it.

    Returns
    -------
    Registration
    """
    if not isinstance(geometry0, Geometry):
        raise TypeError(f"geometry0 must be a synxray.carm.Geometry, got {type(geometry0).__name__}")
    t_start = time.perf_counter()
    levels_f = _check_options(scales, geometry0, optimizer, similarity)
    tgt = _check_target(target, kind, geometry0.detector_shape)
    if projector is None:
        projector = RayProjector(
            volume, spacing=spacing, mu_water=mu_water, method=method, device=device, threads=threads
        )
    if step is not None:  # the kernels take any step: 0 or a negative one gave one sample per ray, silently
        lo = 1e-3 * min(projector.spacing)
        check_number(step, f"step must be a number of mm in [{lo:g}, 1000]", lo=lo, hi=1e3)
    per = lambda v, i: v[min(i, len(v) - 1)] if isinstance(v, (list, tuple)) else v  # noqa: E731
    sim = _similarity(similarity)
    base_step = projector.step
    pose = Pose.from_geometry(geometry0, projector.shape, projector.spacing)
    params = {k: pose.tensors()[k].detach().clone() for k in _FIT}
    fixed = {k: v.detach() for k, v in pose.tensors().items() if k not in _FIT}
    losses, levels = [], []
    scale = {k: _UNIT[k] for k in _FIT}
    # optimise in units of about one degree / two mm, so that L-BFGS's first step is sensible
    x = {k: (params[k].detach() / scale[k]).clone().requires_grad_(True) for k in _FIT}
    lod = _lv.check_lod(lod, projector.shape)
    steps = {}
    try:
        for li, f in enumerate(levels_f):
            n0 = len(losses)
            g = _coarse(geometry0, f)
            L = _lv.auto_level(g, projector.shape, projector.spacing, LOD_FRACTION) if lod == "auto" else lod
            proj = _level_projector(projector, L)
            steps.setdefault(id(proj), (proj, proj.step))
            want = base_step * f if step is None else float(step)
            proj.step = max(want, DEFAULT_STEP * min(proj.spacing)) if step is None else want
            off = torch.as_tensor(_lv.level_offset(projector.spacing, L), dtype=torch.float64)
            opts = (optimizer, int(per(max_iters, li)), float(per(lr, li)), tol, patience)
            _fit_level(proj, g, _pool(tgt, f), f, x, scale, fixed, sim, opts, losses, callback, off)
            levels.append((f, len(losses) - n0))
    finally:  # a caller's resident projector gets its own step back, also after an error or Ctrl-C
        projector.step = base_step
        for proj, s in steps.values():
            proj.step = s
    params = {k: v.detach() * scale[k] for k, v in x.items()}
    out = Pose(geometry0, **params, **fixed).to_geometry()
    return Registration(
        geometry=out, losses=losses, seconds=time.perf_counter() - t_start, iterations=len(losses), levels=levels
    )


def _level_projector(projector: RayProjector, L: int) -> RayProjector:
    """The projector of volume level ``L`` (``projector`` itself at 0), made from level ``L - 1`` once and kept on
    ``projector``; its frame is the level's (isocentre minus :func:`synxray.carm.levels.level_offset`)."""
    if L == 0:
        return projector
    kept = projector.__dict__.setdefault("_register_levels", {0: projector})
    for k in range(1, L + 1):
        if k not in kept:
            fine = kept[k - 1].mu_host
            # odd axes are padded by their edge voxel: the rays see the native box, [0, n / 2**k] in level voxels
            clip = (np.zeros(3), np.asarray(projector.shape, dtype=np.float64) / 2.0**k)
            kept[k] = RayProjector(
                mu=_lv.reduce_mean(np.asarray(fine, dtype=np.float32)),
                spacing=_lv.level_spacing(projector.spacing, k),
                method=projector.method,
                device=projector.device,
                threads=projector.threads,
                backend=projector.backend,
                clip=clip,
            )
    return kept[L]


def _fit_level(projector, g, target, f, x, scale, fixed, sim, opts, losses, callback, offset=None):
    """Fit ``x`` (the fitted pose parameters in optimiser units) at one pyramid level; ``x`` ends at the best
    loss seen, every loss is appended to ``losses``.  ``offset`` (mm, CT frame): the level frame's origin, taken
    off the isocentre before rendering (the callback and ``x`` stay in the CT frame)."""
    best = [math.inf, None]
    n0 = len(losses)

    def evaluate():
        cur = Pose(g, **{k: v * scale[k] for k, v in x.items()}, **fixed)
        seen = cur
        if offset is not None and bool((offset != 0).any()):
            t = cur.tensors()
            t["isocenter"] = t["isocenter"] - offset
            seen = Pose(g, **t)
        loss = 1.0 - sim(render(projector, seen), target)
        val = float(loss.detach())
        losses.append(val)
        if val < best[0]:
            best[0], best[1] = val, {k: v.detach().clone() for k, v in x.items()}
        if callback is not None:
            callback(f, len(losses) - n0 - 1, val, cur)
        return loss

    _optimise(list(x.values()), evaluate, best, *opts)
    if best[1] is not None:
        with torch.no_grad():
            for k, v in x.items():
                v.copy_(best[1][k])


def _optimise(params, evaluate, best, optimizer, cap, lr, tol, patience):
    """One level's fit: L-BFGS (strong Wolfe) or Adam with patience, ``cap`` evaluations at most; ``best`` is the
    ``[loss, state]`` that ``evaluate`` keeps up to date."""
    if optimizer == "lbfgs":
        opt = torch.optim.LBFGS(
            params, lr=1.0, max_iter=cap, max_eval=cap, history_size=10, line_search_fn="strong_wolfe",
            tolerance_change=tol, tolerance_grad=1e-12,
        )  # fmt: skip

        def closure():
            opt.zero_grad()
            loss = evaluate()
            loss.backward()
            return loss

        opt.step(closure)
        return
    opt = torch.optim.Adam(params, lr=lr)
    since, last_best = 0, math.inf
    for _ in range(cap):
        opt.zero_grad()
        loss = evaluate()
        loss.backward()
        if best[0] < last_best - tol:
            last_best, since = best[0], 0
        else:
            since += 1
            if since == max(1, patience // 2):
                for grp in opt.param_groups:
                    grp["lr"] *= 0.5
        if since >= patience:
            break
        opt.step()
