"""The voxel-driven splat renderer of the ``lut`` and ``attenuation`` models, at any level of detail.

Each (sub-)voxel of a level's crop box goes to the pixels its centre projects
to, by the splat weights of :mod:`synxray.carm.splat`; the finishing pass
makes ``I = lam * S / D`` (``lut``) or ``exp(-integral)`` (``attenuation``).
Level 0 is this code at ``L = 0``: the native gray volume through the LUT's
weight table (``S`` and ``D`` scaled by ``sid**2`` in the cone beam), where a
coarser level splats its precomputed weight sums and counts (both without
``sid**2``, which cancels in ``S / D``).  The derivation of the voxel-driven
line integral is in :mod:`synxray.carm.projector`.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from synxray._shared import cache as _cache
from synxray.carm import levels as _lv
from synxray.carm.backend import splat_backend
from synxray.carm.counts import band_plan, box_chords, box_counts
from synxray.carm.geometry import Geometry, pixel_rays
from synxray.carm.needle import Needle, needle_chord
from synxray.carm.splat import SPLATS, _check_supersample, axis_tables, max_magnification

__all__ = ["SplatRenderer", "BOX_MAX_FOOTPRINT", "footprint"]

#: ``counts="box"`` takes the closed form only where a (sub-)voxel's footprint at the isocentre is at most this
#: many pixels: larger footprints of the area splat do not tile the detector in an oblique view, the exact sums
#: beat with the lattice as the weights do (and cancel in ``S / D``), the closed form does not (bench/RESULTS.md).
BOX_MAX_FOOTPRINT = 1.25


def footprint(geometry: Geometry, shape, spacing, sub) -> tuple[float, float]:
    """Area splat: a sub-voxel's projected extent in pixels times its depth, along detector rows and columns.

    The extent along a detector axis is the root sum of squares of the
    sub-voxel edges projected on it (the width of the box of equal second
    moment); for a view along a volume axis it is exactly the edge.
    """
    cam = geometry.camera_matrix(shape, spacing)[:3, :3]
    edge = np.asarray(spacing, dtype=np.float64) / np.asarray(sub, dtype=np.float64)
    ext = np.sqrt(((cam[:2] * edge[None, :]) ** 2).sum(axis=1))
    f = geometry.sdd if geometry.projection == "cone" else 1.0
    return float(ext[0] * f / geometry.pixel_pitch[0]), float(ext[1] * f / geometry.pixel_pitch[1])


def _shifted(P, off):
    """The projective map ``P`` of a box whose voxel ``(0, 0, 0)`` is voxel ``off`` of ``P``'s."""
    Pt = P.copy()
    Pt[:, 3] += P[:, :3] @ np.asarray(off, dtype=np.float64)
    return Pt


class _View:
    """What one view at one level needs: its geometry in the level's frame, split, tables, footprint."""

    def __init__(self, r, geometry, L):
        self.geometry, self.level = geometry, L
        self.st = r.level_state(L)
        shape, sp = self.st.shape, self.st.spacing
        self.g = _lv.level_geometry(geometry, r.shape, r.spacing, L)
        self.sub = _check_supersample(r.supersample if L == 0 else r.level_supersample, self.g, sp, shape, r.splat)
        self.P = self.g.matrix(shape, sp)
        self.fp = footprint(self.g, shape, sp, self.sub)
        self.det = geometry.detector_shape
        # level 0 scales both lut sums by the footprint weight sid**2; a level's precomputed sums do not
        self.wscale = geometry.sid**2 if (L == 0 and geometry.projection == "cone") else 1.0


class SplatRenderer:
    """Splat views of a :class:`synxray.carm.volume.Field` (``lut`` or ``attenuation``) on one backend.

    Parameters
    ----------
    field : synxray.carm.volume.Field
    backend, device, threads
        Resolved backend ("warp" or "numba"), Warp device, CPU threads per view.
    splat : {"area", "nearest", "bilinear"}
    supersample, level_supersample
        The split rule at level 0 and at coarser levels (:func:`synxray.carm.splat.auto_supersample`).
    counts : {"exact", "box"}
        ``lut``: how ``D`` is made (:class:`synxray.carm.CarmProjector`).
    lam : float
        ``lut`` brightness.
    """

    def __init__(self, field, backend, device, threads, splat, supersample, level_supersample, counts, lam):
        self.field, self.model = field, field.model
        self.shape, self.spacing = field.shape, field.spacing
        self.backend = splat_backend(backend, device, threads)
        self.k = self.backend.kernels
        self.splat, self.mode = splat, SPLATS.index(splat)
        self.supersample, self.level_supersample = supersample, level_supersample
        self.counts, self.lam = counts, lam
        self.name = backend
        self.device = device
        self._scratch = None
        self._scale = None
        #: (tiles, voxels) the last new ``lut`` count of a view splatted exactly (``counts="box"``: its silhouette band)
        self.last_count_tiles = None
        if self.model == "lut":
            self._wtab = field.on_device(
                ("wtab", backend, str(device)), lambda: self.backend.array(field.weights.astype(np.float32))
            )

    # -- state -----------------------------------------------------------------
    def level_state(self, L):
        """The level's host data and its device arrays (uploaded once per field, backend and device)."""
        st = self.field.level(L)

        def upload():
            b = self.backend
            dev = {"vol": b.array(st.crop.reshape(-1), alias=(L == 0)), "extents": b.array(st.extents)}
            if st.counts is not None:
                full = np.zeros((st.shape[0] * st.shape[1], 2), dtype=np.int32)
                full[:, 1] = st.shape[2]
                dev["cvol"], dev["cext"] = b.array(st.counts.reshape(-1)), b.array(full)
            return dev

        st.dev = self.field.on_device(("splat", L, self.name, str(self.device)), upload)
        return st

    def prepare(self, L: int) -> None:
        """Build level ``L`` and upload it (once), so that a timed render does not pay for it."""
        self.level_state(L)

    def view(self, geometry: Geometry, L: int) -> _View:
        """What a view of ``geometry`` at level ``L`` needs (its split, tables' map, footprint)."""
        return _View(self, geometry, L)

    def scratch(self, det):
        """Accumulators (the sum, then one private part per further CPU thread) and a zero image, per detector."""
        if self._scratch is None or self._scratch[0] != det:
            acc = self.k.accumulator_size(det)
            parts = [self.backend.zeros(acc) for _ in range(self.backend.scratch_count())]
            self._scratch = (det, parts, self.backend.zeros(det[0] * det[1]))
        return self._scratch[1], self._scratch[2]

    def tables(self, P, shape, sub):
        return self.k.upload_tables(axis_tables(P, shape, sub), self.device)

    def supersample_for(self, geometry: Geometry, L: int = 0):
        st = self.field.level(L) if L else None
        shape, sp = (st.shape, st.spacing) if st is not None else (self.shape, self.spacing)
        g = _lv.level_geometry(geometry, self.shape, self.spacing, L)
        return _check_supersample(self.supersample if L == 0 else self.level_supersample, g, sp, shape, self.splat)

    # -- a view ----------------------------------------------------------------
    def render(self, geometry: Geometry, L: int, needle, image, integral) -> None:
        """Fill ``image`` (and ``integral``, attenuation), flat (H * W,) backend arrays, with one view at level ``L``."""
        v = self.view(geometry, L)
        st, det = v.st, v.det
        scratch, zero = self.scratch(det)
        extra = self._needle_extra(geometry, needle) if needle is not None else zero
        tables = self.tables(_shifted(v.P, st.offset), st.crop_shape, v.sub)
        acc, parts = scratch[0], self.backend.parts(scratch)
        if self.model == "lut" and L == 0:
            self.k.accumulate_weights(
                st.dev["vol"],
                st.dev["extents"],
                self._wtab,
                tables,
                v.sub,
                st.crop_shape,
                det,
                self.mode,
                v.fp,
                v.wscale,
                acc,
                *parts,
                fast=self.counts != "exact",
            )
        else:
            self.k.accumulate_attenuation(
                st.dev["vol"], st.dev["extents"], tables, v.sub, st.crop_shape, det, self.mode, v.fp, acc, *parts
            )
        if self.model == "lut":
            D = self.lut_counts(v, acc, scratch)
            self.k.finish_lut(acc, D, self.lam, det, extra, image)
        else:
            self.k.finish_attenuation(acc, self._pixel_scale(v), det, extra, image, integral)

    def _pixel_scale(self, v):
        """Attenuation: ``V_sub / pixel_factor`` per pixel, uploaded once per detector, level and split."""
        g = v.geometry
        key = (
            v.level,
            v.det,
            g.pixel_pitch,
            g.sdd if g.projection == "cone" else 0,
            g.principal_point,
            g.projection,
            v.sub,
        )
        if self._scale is None or self._scale[0] != key:
            vsub = float(np.prod(v.st.spacing)) / float(np.prod(v.sub))
            self._scale = (key, self.backend.array((vsub / g.pixel_factor()).astype(np.float32).reshape(-1)))
        return self._scale[1]

    def _needle_extra(self, geometry, needle):
        if not isinstance(needle, Needle):
            raise TypeError(f"needle must be a synxray.carm.Needle or None, got {type(needle).__name__}")
        o, d = pixel_rays(geometry, self.shape, self.spacing)
        return self.backend.array((needle.mu * needle_chord(needle, o, d)).astype(np.float32).reshape(-1))

    # -- lut counts --------------------------------------------------------------
    def count_key(self, v) -> tuple:
        """The count cache key of a view: exact counts depend on the box and the view; the closed form's band
        also on where this field has weight."""
        which = "exact" if self.counts == "exact" else ("box", self.field.token)
        return (
            "carm",
            self.name,
            str(self.device),
            self.shape,
            self.spacing,
            v.geometry,
            v.sub,
            self.mode,
            v.level,
            which,
        )

    def lut_counts(self, v, S, scratch, cache=True):
        """``D`` of a view (geometry only), from the process's count cache or made and kept there."""

        def splat_exact(off, size):
            return self._count_splat(v, off, size, scratch)

        def make():
            if self.counts == "exact":
                return splat_exact((0, 0, 0), v.st.shape)
            return self._hybrid(v, S, splat_exact)

        return _cache.COUNT_CACHE.get_or_make(self.count_key(v), make) if cache else make()

    def _count_splat(self, v, off, size, scratch):
        """The exact counts of the sub-box ``off``, ``size`` of the level (the whole box at ``0``, its shape)."""
        D = self.backend.zeros(self.k.accumulator_size(v.det))
        parts = self.backend.parts(scratch)
        tab = self.tables(_shifted(v.P, off), size, v.sub)
        if v.level == 0:
            # counts="box": the silhouette band by the weights pass's four-tap splat, as S is made
            fast = self.counts != "exact"
            self.k.accumulate_counts(tab, v.sub, size, v.det, self.mode, v.fp, v.wscale, D, *parts, fast=fast)
            return D
        st = v.st
        if tuple(off) == (0, 0, 0) and tuple(size) == tuple(st.shape):
            vol, ex = st.dev["cvol"], st.dev["cext"]
        else:
            C = st.counts[tuple(slice(o, o + n) for o, n in zip(off, size))]
            vol = self.backend.array(np.ascontiguousarray(C).reshape(-1))
            full = np.zeros((size[0] * size[1], 2), dtype=np.int32)
            full[:, 1] = size[2]
            ex = self.backend.array(full)
        self.k.accumulate_attenuation(vol, ex, tab, v.sub, size, v.det, self.mode, v.fp, D, *parts)
        return D

    def _hybrid(self, v, S, splat_exact):
        """``counts="box"``: the closed form of the native box with the exact splat on the silhouette band
        (:mod:`synxray.carm.counts`); the whole box counted exactly where the footprint is too large for the
        closed form or the shell would be the whole box.  The band's tiles are summed and merged on the device."""
        det, g, b = v.det, v.geometry, self.backend
        shape, sp = v.st.shape, v.st.spacing
        iso = max(v.fp) / (v.g.sid if v.g.projection == "cone" else 1.0)
        self.last_count_tiles = None
        if iso > BOX_MAX_FOOTPRINT:
            return splat_exact((0, 0, 0), shape)
        chord = box_chords(g, self.shape, self.spacing)
        box = box_counts(g, self.shape, self.spacing, v.sub, v.wscale, chord=chord)
        # the widest footprint: the kernels' width ar / d at the depth nearest the source, capped as they cap it
        m = max_magnification(v.g, shape, sp)
        f = (m / v.g.sdd) if v.g.projection == "cone" else 1.0
        cap = float(self.k.MAX_FOOTPRINT)
        fpx = min(max(v.fp) * f, cap) if math.isfinite(m) else cap
        # where S is zero, I = 0 whatever D: on the CPU the band is cut to S > 0 (a zero-copy read); on a GPU it
        # is not read back (more tiles, the same D)
        weighted = b.host_image(S, det) > 0 if b.is_cpu else np.ones(det, dtype=bool)
        band, tiles = band_plan(chord, weighted, v.g, shape, sp, fpx)
        if tiles is None:
            return splat_exact((0, 0, 0), shape)
        self.last_count_tiles = (len(tiles), sum(int(np.prod(sz)) for _, sz in tiles))
        D = b.from_host(box, det)
        if not tiles:
            return D
        parts = [splat_exact(off, size) for off, size in tiles]
        mask = b.from_host(band, det)
        b.synchronize()  # the splats done before torch reads them
        shell = b.torch(parts[0])
        for p in parts[1:]:
            shell += b.torch(p)
        out = b.torch(D)
        torch.where(b.torch(mask) > 0, shell, out, out=out)
        if not b.is_cpu:
            torch.cuda.synchronize(torch.device(str(self.device)))  # written before a Warp kernel reads D
        return D
