"""Ray-driven attenuation images: the line integral of mu along each pixel's ray, exactly as documented.

What a pixel is (SPEC 5, :mod:`synxray.carm`): the line integral of
``mu = mu_water * (1 + HU / 1000)`` (clipped at 0) along the ray from the
source through the pixel centre, ``mu`` trilinear between voxel centres (the
edge value held in the outer half voxel, 0 outside the volume box); with
``pixel_samples=s`` the mean of that integral over the ``s x s`` rays
through the centres of the pixel's ``s x s`` sub-squares.

``method="trilinear"`` (default) integrates that definition by the midpoint
rule at ``step`` mm; ``method="siddon"`` gives the exact integral of the
piecewise-constant volume (each voxel's ``mu`` times its chord), the other
renderer DiffDRR offers.  Kernels: :mod:`synxray.kernels.ray_warp` (Warp, CPU
on all cores and CUDA; ``backend="warp"``), :mod:`synxray.kernels.ray_numba`
(Numba, CPU on all cores, another formulation of the same integrals;
``backend="numba"``), reference :mod:`synxray.kernels.ray_numpy`.  Rendering
(:meth:`RayProjector.integral`, :meth:`RayProjector.sweep`) makes the rays in
the kernel from a per-view pose table (:func:`pose_table`; no per-pixel ray
tensors), renders every view of a sweep in one launch, skips empty blocks of
a coarse max-mu grid (``skip_block``, trilinear; the image is unchanged), and
samples a float32 volume at float32 positions (entry, exit and step in
float64; 3e-7 relative on the chest CT); the
differentiable path (:mod:`synxray.carm.pose`) is float64 throughout and runs the
Warp kernels (on the CPU for a ``backend="numba"`` projector).
"""

from __future__ import annotations

import numpy as np
import torch

from synxray._shared import devices
from synxray._shared.checks import check_number
from synxray.carm.geometry import Geometry

__all__ = ["RayProjector", "raycast", "geometry_rays", "rays_from_pose", "pose_table", "METHODS", "DEFAULT_STEP"]

#: Accepted values of ``method``.  ``"joseph"`` (:mod:`synxray.kernels.joseph_numba`): one bilinear sample per
#: slice of the ray's dominant axis, for images of pose tables only (:meth:`RayProjector.sweep`); the rays of
#: :meth:`RayProjector.integrate_rays` and the gradients (:mod:`synxray.carm.pose`) take trilinear or siddon.
METHODS = ("trilinear", "siddon", "joseph")
#: Default trilinear step, in units of the smallest voxel spacing.
DEFAULT_STEP = 0.5


def _rot(deg, axis):
    """3x3 rotation by ``deg`` degrees about x (rows), y (columns) or z, as SPEC 2 (torch, differentiable)."""
    r = torch.deg2rad(deg)
    c, s = torch.cos(r), torch.sin(r)
    one, zero = torch.ones_like(c), torch.zeros_like(c)
    if axis == "x":
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == "y":
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return torch.stack([torch.stack(r_, dim=-1) for r_ in rows], dim=-2)


def rotation(primary, secondary, inplane):
    """``R = Rz(inplane) @ Rx(primary) @ Ry(secondary)`` (degrees), torch (..., 3, 3); see :mod:`synxray.carm`."""
    return _rot(inplane, "z") @ _rot(primary, "x") @ _rot(secondary, "y")


def _detector_grid(geometry: Geometry, pixel_samples: int, dtype):
    """Detector coordinates (mm) of the ray points, (H, s, ) rows and (W, s) columns, sub-squares' centres."""
    H, W = geometry.detector_shape
    pr, pc = geometry.pixel_pitch
    s = pixel_samples
    sub = (torch.arange(s, dtype=dtype) + 0.5) / s - 0.5
    u = ((torch.arange(H, dtype=dtype) - (H - 1) / 2.0)[:, None] + sub[None, :]) * pr - geometry.principal_point[0]
    v = ((torch.arange(W, dtype=dtype) - (W - 1) / 2.0)[:, None] + sub[None, :]) * pc - geometry.principal_point[1]
    return u, v


def rays_from_pose(
    geometry: Geometry, shape, spacing, *, primary, secondary, inplane, isocenter, sid, sdd, pixel_samples: int = 1
):
    """Ray origins and unit directions in the CT frame (mm) for a pose given as torch tensors.

    The detector (shape, pitch, principal point, projection) comes from
    ``geometry``; the pose arguments override its pose and may carry
    gradients.  Shapes: angles and ``sid``/``sdd`` scalars (degrees, mm),
    ``isocenter`` (3,) mm in the CT frame.

    Returns
    -------
    origins, directions : torch.Tensor, float64, (H * W * s * s, 3)
        Ordered (row, column, sub-row, sub-column).
    """
    dt = torch.float64
    u, v = _detector_grid(geometry, pixel_samples, dt)
    H, W = geometry.detector_shape
    s = pixel_samples
    uu = u[:, None, :, None].expand(H, W, s, s)
    vv = v[None, :, None, :].expand(H, W, s, s)
    R = rotation(primary, secondary, inplane)
    perm = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=dt)  # (x, y, z) -> (c0, c1, c2)
    M = perm @ R.transpose(-1, -2)  # camera (x', y', z') -> CT-frame offsets from the isocentre
    if geometry.projection == "cone":
        sdd_ = sdd * torch.ones_like(uu)
        dcam = torch.stack([uu, vv, sdd_], dim=-1)
        dcam = dcam / torch.linalg.norm(dcam, dim=-1, keepdim=True)
        src = M @ torch.stack([torch.zeros_like(sid), torch.zeros_like(sid), -sid]) + isocenter
        d = dcam.reshape(-1, 3) @ M.T
        o = src.expand_as(d)
    else:
        ext = float(np.linalg.norm(np.asarray(shape) * np.asarray(spacing))) + 1e3
        ocam = torch.stack([uu, vv, torch.full_like(uu, -ext)], dim=-1).reshape(-1, 3)
        o = ocam @ M.T + isocenter
        d = (M @ torch.tensor([0.0, 0.0, 1.0], dtype=dt)).expand_as(o)
    return o.contiguous(), d.contiguous()


#: CT frame offsets from camera axes: (x', y', z') -> (c0, c1, c2) is ``_PERM @ R.T``.
_PERM = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def pose_table(geometry: Geometry, shape, spacing) -> np.ndarray:
    """The pose of ``geometry`` as the in-kernel ray generator reads it, float64 (6, 3), CT frame mm.

    Rows ``(o0, ob, oc, d0, db, dc)``: the ray through the continuous pixel
    ``(r, c)`` (pixel centres at integers, as :func:`rays_from_pose`) starts at
    ``o0 + r ob + c oc`` with direction ``d0 + r db + c dc`` (not unit; the
    kernels normalise it).  Cone: ``ob = oc = 0`` (the source); parallel:
    ``db = dc = 0`` and the origins lie ``|volume| + 1000`` mm behind the
    isocentre's plane, as :func:`rays_from_pose`.
    """
    H, W = geometry.detector_shape
    pr, pc = geometry.pixel_pitch
    M = _PERM @ geometry.rotation().T  # camera (x', y', z') -> CT-frame offsets from the isocentre
    iso = geometry._iso(shape, spacing)
    u0 = -(H - 1) / 2.0 * pr - geometry.principal_point[0]  # detector mm of pixel (0, 0), rows and columns
    v0 = -(W - 1) / 2.0 * pc - geometry.principal_point[1]
    t = np.zeros((6, 3))
    if geometry.projection == "cone":
        t[0] = M @ np.array([0.0, 0.0, -geometry.sid]) + iso
        t[3] = M @ np.array([u0, v0, geometry.sdd])
        t[4] = M[:, 0] * pr
        t[5] = M[:, 1] * pc
    else:
        ext = float(np.linalg.norm(np.asarray(shape) * np.asarray(spacing))) + 1e3
        t[0] = M @ np.array([u0, v0, -ext]) + iso
        t[1] = M[:, 0] * pr
        t[2] = M[:, 1] * pc
        t[3] = M[:, 2]
    return t


def geometry_rays(geometry: Geometry, shape, spacing, pixel_samples: int = 1):
    """:func:`rays_from_pose` at the pose of ``geometry`` (no gradients), float64 tensors (R, 3)."""
    t = lambda x: torch.tensor(float(x), dtype=torch.float64)  # noqa: E731
    return rays_from_pose(
        geometry,
        shape,
        spacing,
        primary=t(geometry.primary),
        secondary=t(geometry.secondary),
        inplane=t(geometry.inplane),
        isocenter=torch.as_tensor(geometry._iso(shape, spacing), dtype=torch.float64),
        sid=t(geometry.sid),
        sdd=t(geometry.sdd),
        pixel_samples=pixel_samples,
    )


#: Backends accepted by :class:`RayProjector`.
BACKENDS = ("warp", "numba", "auto")
#: Backend that ``backend="auto"`` picks on the CPU.
CPU_BACKEND = "warp"


def _resolve_backend(backend, device):
    """``(backend, device)`` for the ray kernels; ``"auto"``: Warp on CUDA, :data:`CPU_BACKEND` on the CPU."""
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if backend == "auto":
        _, dev = devices.resolve("warp", device)
        return ("warp" if dev.startswith("cuda") else CPU_BACKEND), dev
    return devices.resolve(backend, device)


def _check_method(method):
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    return method


def _check_samples(s):
    if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 1 <= s <= 16:
        raise ValueError(f"pixel_samples must be an int in 1..16 (rays per pixel side), got {s!r}")
    return int(s)


def check_pose_values(**values):
    """Reject a pose that cannot be rendered.

    NaN/inf anywhere, ``sid <= 0``, or ``sdd <= 0`` (the detector at or behind the source) raise ``ValueError``.
    """
    for name, v in values.items():
        a = v.detach().cpu().numpy() if isinstance(v, torch.Tensor) else np.asarray(v, dtype=np.float64)
        if not np.isfinite(a).all():
            raise ValueError(f"pose {name} must be finite, got {a.tolist()}; check the optimiser or the geometry file")
    for name in ("sid", "sdd"):
        if name in values:
            v = values[name]
            v = float(v.detach()) if isinstance(v, torch.Tensor) else float(v)
            if v <= 0:
                what = (
                    "the source sits at or beyond the isocentre"
                    if name == "sid"
                    else "the detector is at or behind the source"
                )
                raise ValueError(f"{name} must be > 0 mm, got {v:g} ({what}); use a positive distance")


class RayProjector:
    """A CT volume resident on one Warp device as ``mu`` (1/mm), rendered by ray casting.

    Parameters
    ----------
    volume : synxray.Volume or array_like (n, h, w)
        As :class:`synxray.carm.projector.CarmProjector` (HU float, gray uint8
        or a Volume); axes (slice, row, column).
    spacing : (float, float, float), optional
        mm per voxel along axes 0, 1, 2; default the Volume's, else 1 mm.
    mu_water : float
        1/mm; ``mu = mu_water * (1 + HU / 1000)``, clipped at 0.
    method : {"trilinear", "siddon"}
    step : float, optional
        Trilinear step in mm; default ``DEFAULT_STEP`` times the smallest spacing.
    pixel_samples : int
        Rays per pixel side (the pixel's area response), 1..16.
    device : str, optional
        Warp device (``"cpu"``, ``"cuda:0"``; default the best present);
        ``"cpu"`` only with ``backend="numba"``.
    threads : int, optional
        CPU threads (default all cores this process may use).
    mu : array_like, optional
        Pass ``mu`` (1/mm, float32/float64) directly instead of HU.  A
        C-contiguous float array is read in place on the CPU (no copy, either
        backend): do not modify it while the projector is in use.
    skip_block : int
        Empty-space skipping for trilinear: the edge (voxels, 2..64) of the
        blocks of a coarse max-mu grid (:func:`synxray.kernels.ray_warp.skip_grid`,
        built on first use, 4 bytes per block: 1/512 of the float32 volume at
        the default 8) over which the marcher jumps where a block and its
        one-voxel apron are all ``mu = 0``; the image is unchanged (the skipped
        samples are exact zeros).  0 turns it off (the support box still clips).
    backend : {"warp", "numba", "auto"}
        Forward kernels: Warp (:mod:`synxray.kernels.ray_warp`, default) or
        Numba on the CPU (:mod:`synxray.kernels.ray_numba`); ``"auto"`` is Warp
        on a CUDA device and :data:`CPU_BACKEND` on the CPU.  Gradients
        (:mod:`synxray.carm.pose`) always use the Warp kernels.
    clip : (lo, hi), optional
        A box in voxel-edge space (voxel ``[i, j, k]`` fills ``[i, i+1) x
        [j, j+1) x [k, k+1)``) outside of which ``mu`` counts as 0: the march
        box is cut to it and skipping is off (the skip grid ignores the march
        box).  The samples keep the positions of the full box, so a ray that
        crosses a face of ``clip`` may take one sample (``step`` mm of path)
        beyond it at each crossing.  Used by the levels of detail
        (:mod:`synxray.carm.levels`): a padded level's box is longer than the
        native one.  Default: the full box.
    """

    def __init__(
        self,
        volume=None,
        *,
        spacing=None,
        mu_water=None,
        method="trilinear",
        step=None,
        pixel_samples=1,
        device=None,
        threads=None,
        mu=None,
        backend="warp",
        skip_block=None,
        clip=None,
    ):
        from synxray.carm.volume import MU_WATER, PreparedVolume, check_spacing, mu_of_hu

        self.method = _check_method(method)
        self.pixel_samples = _check_samples(pixel_samples)
        self.backend, self.device = _resolve_backend(backend, device)
        self.spacing = check_spacing(spacing, volume)
        mu_water = MU_WATER if mu_water is None else mu_water
        self.mu_water = check_number(mu_water, "mu_water must be a finite positive number (1/mm)", positive=True)
        if (volume is None) == (mu is None):
            raise ValueError("pass exactly one of volume (HU or gray) and mu (1/mm)")
        if mu is not None:
            host = mu.detach().cpu().numpy() if isinstance(mu, torch.Tensor) else np.asarray(mu)
            if host.ndim != 3 or host.size == 0:
                raise ValueError(f"mu must be a non-empty 3-D array [n, h, w], got shape {host.shape}")
            if host.dtype not in (np.float32, np.float64):
                host = host.astype(np.float32)
            if not np.isfinite(host).all() or (host < 0).any():
                raise ValueError("mu must be finite and >= 0 (1/mm)")
        else:
            host = mu_of_hu(PreparedVolume(volume, spacing=self.spacing).hu, self.mu_water)
        self.mu_host = np.ascontiguousarray(host)
        self.shape = tuple(int(v) for v in host.shape)
        if step is None:
            step = DEFAULT_STEP * min(self.spacing)
        lo = 1e-3 * min(self.spacing)
        self.step = check_number(step, f"step must be a number of mm in [{lo:g}, 1000]", lo=lo, hi=1e3)
        if threads is not None:
            from synxray.kernels.threads import resolve_threads

            threads = resolve_threads(threads)
        self.threads = threads
        from synxray.kernels import ray_warp

        self._k = ray_warp  # the differentiable path (synxray.carm.pose) runs these whatever the backend
        self._wp = devices._wp()
        # on the CPU the Warp array aliases mu_host (no copy of the volume per projector)
        self._mu_wp = None if self.backend == "numba" else self._mu_array()
        # Joseph's slices hold the trilinear field's edge values: its support is the trilinear one
        self.box = ray_warp.support_box(self.mu_host, "trilinear" if self.method == "joseph" else self.method)
        if skip_block is None:
            skip_block = ray_warp.SKIP_BLOCK
        if (
            isinstance(skip_block, bool)
            or not isinstance(skip_block, (int, np.integer))
            or not (skip_block == 0 or 2 <= skip_block <= 64)
        ):
            raise ValueError(
                f"skip_block must be 0 (off) or an int in 2..64 (voxels per block edge), got {skip_block!r}"
            )
        self.skip_block = int(skip_block)
        if clip is not None:
            lo = np.maximum(self.box[0], np.asarray(clip[0], dtype=np.float64))
            hi = np.minimum(self.box[1], np.asarray(clip[1], dtype=np.float64))
            if (hi < self.box[1]).any() or (lo > self.box[0]).any():
                self.skip_block = 0  # the clip cuts non-zero mu: the skip walk would sample past it
            self.box = (lo, np.maximum(hi, lo))
        self._grid = None
        self.full_box = (np.zeros(3), np.asarray(self.shape, dtype=np.float64))

    @property
    def _mu(self):
        """The volume as a Warp array on ``device`` (made on first use for a Numba projector: gradients)."""
        if self._mu_wp is None:
            self._mu_wp = self._mu_array()
        return self._mu_wp

    def _mu_array(self):
        return self._wp.array(self.mu_host, device=self.device, copy=not devices.is_cpu(self.device))

    def integrate_rays(self, origins: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Line integrals along rays (CT frame mm, unit directions), float64 (R,) on the CPU."""
        self._no_joseph("integrate_rays")
        if self.backend == "numba":
            from synxray.kernels import ray_numba

            o = np.ascontiguousarray(origins.detach().cpu().numpy(), dtype=np.float64)
            d = np.ascontiguousarray(directions.detach().cpu().numpy(), dtype=np.float64)
            out = np.empty(len(o), dtype=np.float64)
            ray_numba.integrate(
                self.mu_host, self.spacing, o, d, self.method, self.step, self.box, out, self.threads, fast=True
            )
            return torch.from_numpy(out)
        wp = self._wp
        o = wp.array(origins.detach().cpu().numpy().astype(np.float64), dtype=wp.vec3d, device=self.device)
        d = wp.array(directions.detach().cpu().numpy().astype(np.float64), dtype=wp.vec3d, device=self.device)
        out = wp.empty(len(o), dtype=wp.float64, device=self.device)
        self._k.integrate(self._mu, self.spacing, o, d, self.method, self.step, self.box, out, self.threads, fast=True)
        return torch.from_numpy(out.numpy())

    def _skip(self):
        """The empty-space grid of the resident volume (:func:`synxray.kernels.ray_warp.skip_grid`), built once.

        ``None`` with ``skip_block=0`` or for Siddon (it clips to the support box instead); Joseph clips each ray's
        slabs to its cells above 0 with it.
        """
        if self.skip_block == 0 or self.method not in ("trilinear", "joseph"):
            return None
        if self._grid is None:
            host = self._k.skip_grid(self.mu_host, self.skip_block)
            self._grid = host if self.backend == "numba" else self._wp.array(host, device=self.device)
        return self._grid

    def integral(self, geometry: Geometry) -> torch.Tensor:
        """Line-integral image ``int mu ds`` through ``geometry``, float32 (H, W) on the CPU."""
        if not isinstance(geometry, Geometry):
            raise TypeError(f"geometry must be a synxray.carm.Geometry, got {type(geometry).__name__}")
        return self.sweep([geometry])[0]

    def _no_joseph(self, what):
        if self.method == "joseph":
            raise ValueError(f"{what} takes method 'trilinear' or 'siddon'; 'joseph' renders pose images (sweep)")

    def _sweep_joseph(self, table, H, W, on_device):
        """Joseph images of a pose table (:mod:`synxray.kernels.joseph_numba` / ``joseph_warp``)."""
        V = len(table)
        if self.backend == "numba":
            from synxray.kernels import joseph_numba

            mu = self.mu_host if self.mu_host.dtype == np.float32 else self.mu_host.astype(np.float32)
            out = np.empty(V * H * W, dtype=np.float32)
            grid = self._skip()
            block = self.skip_block if grid is not None else 0
            joseph_numba.integrate_poses(
                mu, self.spacing, table, (H, W), self.box, out, self.threads, grid=grid, block=block
            )
            return torch.from_numpy(out).view(V, H, W)
        from synxray.kernels import joseph_numba, joseph_warp

        wp = self._wp
        poses = wp.array(table, dtype=wp.vec3d, device=self.device)
        out = wp.empty(V * H * W, dtype=wp.float32, device=self.device)
        mu = self._mu
        if self.mu_host.dtype != np.float32:  # Joseph reads float32: one converted copy, kept
            if getattr(self, "_mu32", None) is None:
                self._mu32 = wp.array(self.mu_host.astype(np.float32), device=self.device)
            mu = self._mu32
        grid = self._skip()
        block = self.skip_block if grid is not None else 0
        # the storage-order tile from the host table (the kernel never reads the poses back)
        tile = joseph_numba.tile_shape(table[0], self.shape, self.spacing, (H, W))
        joseph_warp.integrate_poses(
            mu, self.spacing, poses, (H, W), self.box, out, self.threads, self.device, tile=tile, grid=grid,
            block=block,
        )  # fmt: skip
        if on_device or devices.is_cpu(self.device):
            return wp.to_torch(out).view(V, H, W)
        return wp.to_torch(out).view(V, H, W).cpu()

    def sweep(self, geometries, *, on_device: bool = False) -> torch.Tensor:
        """Line-integral images for many geometries in one kernel launch, float32 (V, H, W).

        All geometries share the detector shape.  The rays are made in the
        kernel from a (V, 6, 3) pose table (:func:`pose_table`), one thread per
        pixel of every view, so the cost per view is the kernel's alone.  On
        the CPU the result is a tensor on the CPU; with ``on_device=True`` a
        Warp projector's result stays on its device (``wp.to_torch``, zero
        copy) instead of being copied to the host.
        """
        from synxray.carm.geometry import sweep_geometries

        geoms = sweep_geometries(geometries)
        H, W = geoms[0].detector_shape
        V = len(geoms)
        table = np.stack([pose_table(g, self.shape, self.spacing) for g in geoms])
        if self.method == "joseph":
            if self.pixel_samples != 1:
                raise ValueError("method='joseph' takes one ray per pixel (pixel_samples=1)")
            return self._sweep_joseph(table, H, W, on_device)
        grid = self._skip()
        block = self.skip_block if grid is not None else 0
        march = ((H, W), self.pixel_samples, self.method, self.step, self.box)  # the two kernels' common arguments
        if self.backend == "numba":
            from synxray.kernels import ray_numba

            out = np.empty(V * H * W, dtype=np.float32)
            ray_numba.integrate_poses(
                self.mu_host, self.spacing, table, *march, out, grid, block, self.threads, fast=True
            )
            return torch.from_numpy(out).view(V, H, W)
        wp = self._wp
        poses = wp.array(table, dtype=wp.vec3d, device=self.device)
        out = wp.empty(V * H * W, dtype=wp.float32, device=self.device)
        self._k.integrate_poses(self._mu, self.spacing, poses, *march, out, grid, block, self.threads, fast=True)
        if on_device or devices.is_cpu(self.device):
            return wp.to_torch(out).view(V, H, W)
        return wp.to_torch(out).view(V, H, W).cpu()


def raycast(
    volume, geometry: Geometry, *, spacing=None, mu_water=None, method="trilinear", step=None, pixel_samples=1,
    device=None, threads=None, backend="warp",
) -> torch.Tensor:  # fmt: skip
    """Line-integral image of a CT volume through a C-arm geometry, by ray casting.

    Parameters
    ----------
    volume : synxray.Volume or array_like (n, h, w)
        HU (float), gray (uint8) or a Volume; axes (slice, row, column).
    geometry : synxray.carm.Geometry
        Cone-beam or parallel geometry (mm, degrees).
    spacing, mu_water, method, step, pixel_samples, device, threads, backend
        See :class:`RayProjector`.

    Returns
    -------
    torch.Tensor, float32 (H, W)
        ``int mu ds`` per pixel (dimensionless); the transmission is ``exp(-p)``.

    Examples
    --------
    >>> import numpy as np
    >>> from synxray.carm import Geometry
    >>> hu = np.zeros((8, 8, 8), np.float32)          # water, 1 mm voxels
    >>> g = Geometry(detector_shape=(8, 8), pixel_pitch=(1.0, 1.0), projection="parallel")
    >>> round(float(raycast(hu, g, device="cpu")[4, 4]), 4)   # 8 mm of water
    0.16
    """
    proj = RayProjector(
        volume, spacing=spacing, mu_water=mu_water, method=method, step=step, pixel_samples=pixel_samples,
        device=device, threads=threads, backend=backend,
    )  # fmt: skip
    return proj.integral(geometry)
