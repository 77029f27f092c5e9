"""Differentiable ray-driven attenuation images: gradients with respect to the pose and the volume.

:class:`Pose` holds the C-arm pose as torch tensors (degrees, mm) so that a
torch optimiser can drive it; :func:`render` maps a pose (and optionally a
``mu`` tensor) to the line-integral image of :mod:`synxray.carm.rays`.  The ray
geometry (pose to ray origins and directions) is plain torch; the integrals
and their gradients with respect to each ray's origin and direction and to
``mu`` are the Warp kernels of :mod:`synxray.kernels.ray_warp`, with a
hand-written adjoint (exact for the discretisation: the derivative of the
midpoint sum or of Siddon's chord sum itself, including the moving entry and
exit planes).  The derivative is that of a piecewise-smooth function: it
jumps where a ray crosses a voxel plane edge-on (Siddon) or where the
number of trilinear steps changes.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from synxray.carm.geometry import Geometry
from synxray.carm.rays import RayProjector, check_pose_values, rays_from_pose

__all__ = ["Pose", "RayIntegral", "render"]

#: Fields of a :class:`Pose`, in the order :meth:`Pose.vector` stacks them.
FIELDS = ("primary", "secondary", "inplane", "isocenter", "sid", "sdd")


class Pose:
    """A C-arm pose as float64 torch tensors: what :func:`register` fits and a torch optimiser drives.

    Attributes
    ----------
    primary, secondary, inplane : torch.Tensor, ()
        Degrees, as :class:`synxray.carm.Geometry`.
    isocenter : torch.Tensor, (3,)
        mm in the CT frame (along axes 0, 1, 2 from voxel ``[0, 0, 0]``).
    sid, sdd : torch.Tensor, ()
        Source-to-isocentre and source-to-detector distances (mm).
    geometry : Geometry
        The detector (shape, pitch, principal point, projection) the pose is
        used with.
    """

    def __init__(self, geometry: Geometry, *, primary, secondary, inplane, isocenter, sid, sdd):
        if not isinstance(geometry, Geometry):
            raise TypeError(f"geometry must be a synxray.carm.Geometry, got {type(geometry).__name__}")
        self.geometry = geometry
        t = lambda v: v if isinstance(v, torch.Tensor) else torch.tensor(v, dtype=torch.float64)  # noqa: E731
        self.primary, self.secondary, self.inplane = t(primary), t(secondary), t(inplane)
        self.isocenter, self.sid, self.sdd = t(isocenter), t(sid), t(sdd)
        if self.isocenter.shape != (3,):
            raise ValueError(
                f"isocenter must have shape (3,) (mm along axes 0, 1, 2), got {tuple(self.isocenter.shape)}"
            )

    @classmethod
    def from_geometry(cls, geometry: Geometry, shape, spacing, *, requires_grad=False) -> Pose:
        """The pose of ``geometry`` for a volume of ``shape`` and ``spacing`` (for the default isocentre)."""
        iso = geometry._iso(shape, spacing)
        vals = dict(
            primary=geometry.primary,
            secondary=geometry.secondary,
            inplane=geometry.inplane,
            isocenter=iso,
            sid=geometry.sid,
            sdd=geometry.sdd,
        )
        kw = {
            k: torch.tensor(np.asarray(v, dtype=np.float64), dtype=torch.float64, requires_grad=requires_grad)
            for k, v in vals.items()
        }
        return cls(geometry, **kw)

    def tensors(self) -> dict:
        return {k: getattr(self, k) for k in FIELDS}

    def parameters(self, names=FIELDS) -> list:
        """The tensors named (default all), for a torch optimiser."""
        return [getattr(self, k) for k in names]

    def to_geometry(self) -> Geometry:
        """A :class:`Geometry` like the one given, at this pose (values detached, isocentre explicit)."""
        f = lambda v: float(v.detach())  # noqa: E731
        return dataclasses.replace(
            self.geometry,
            primary=f(self.primary),
            secondary=f(self.secondary),
            inplane=f(self.inplane),
            sid=f(self.sid),
            sdd=f(self.sdd),
            isocenter=tuple(float(x) for x in self.isocenter.detach()),
        )

    def check(self) -> None:
        """Raise ``ValueError`` for NaN/inf values or ``sid``/``sdd`` <= 0 (see ``check_pose_values``)."""
        check_pose_values(**self.tensors())


class RayIntegral(torch.autograd.Function):
    """``integral[r] = int mu ds`` along ray ``r``; differentiable in the rays and in ``mu``.

    ``apply(mu, origins, directions, projector)``: ``mu`` a tensor (n, h, w)
    float32/float64 or None (the projector's resident volume, no gradient),
    ``origins``/``directions`` float64 (R, 3) in the CT frame (mm), returns
    float64 (R,).
    """

    @staticmethod
    def forward(ctx, mu, origins, directions, projector):
        p = projector
        wp = p._wp
        if mu is None:
            mu_wp, box = p._mu, p.box
        else:
            mu_wp = _warp_view(wp, mu.detach(), p.device)
            box = p.full_box
        o = _warp_view(wp, origins.detach(), p.device, torch.float64, wp.vec3d)
        d = _warp_view(wp, directions.detach(), p.device, torch.float64, wp.vec3d)
        out = wp.empty(len(o), dtype=wp.float64, device=p.device)
        p._k.integrate(mu_wp, p.spacing, o, d, p.method, p.step, box, out, p.threads)
        ctx.saved = (
            mu_wp,
            o,
            d,
            p,
            mu is not None and mu.requires_grad,
            None if mu is None else mu.dtype,
            None if mu is None else mu.device,
            origins.device,
            directions.device,
        )
        # zero copy on the projector's device; a copy only where the caller's rays live elsewhere
        return wp.to_torch(out).to(origins.device)

    @staticmethod
    def backward(ctx, grad):
        mu_wp, o, d, p, want_mu, mu_dtype, mu_dev, o_dev, d_dev = ctx.saved
        wp = p._wp
        n = len(o)
        g = _warp_view(wp, grad.detach(), p.device, torch.float64)
        go = wp.zeros(n, dtype=wp.vec3d, device=p.device)
        gd = wp.zeros(n, dtype=wp.vec3d, device=p.device)
        gmu = wp.zeros(mu_wp.shape, dtype=mu_wp.dtype, device=p.device) if want_mu else None
        box = p.full_box if want_mu else (p.box if mu_dtype is None else p.full_box)
        p._k.integrate_backward(mu_wp, p.spacing, o, d, p.method, p.step, box, g, go, gd, gmu, p.threads)
        gmu_t = wp.to_torch(gmu).to(mu_dev, mu_dtype) if want_mu else None
        return gmu_t, wp.to_torch(go).to(o_dev), wp.to_torch(gd).to(d_dev), None


def _warp_view(wp, t: torch.Tensor, device, dtype=None, wp_dtype=None):
    """``t`` as a Warp array on ``device``: a view (no copy) when it is there already, contiguous and of ``dtype``.

    Else one copy (``Tensor.to``), kept alive by the Warp array.
    """
    t = t.to(device=wp.device_to_torch(device), dtype=t.dtype if dtype is None else dtype).contiguous()
    return wp.from_torch(t, dtype=wp_dtype)


def render(projector: RayProjector, pose: Pose, mu: torch.Tensor | None = None) -> torch.Tensor:
    """Differentiable line-integral image ``int mu ds`` at ``pose``, float64 (H, W).

    Parameters
    ----------
    projector : synxray.carm.rays.RayProjector
        Volume, spacing, method, step and pixel samples.
    pose : Pose
        Pose tensors (any may require grad); its detector is used.
    mu : torch.Tensor (n, h, w), optional
        Attenuation (1/mm) to use instead of the projector's volume, for
        gradients with respect to the volume; same shape.
    """
    if not isinstance(projector, RayProjector):
        raise TypeError(f"projector must be a synxray.carm.rays.RayProjector, got {type(projector).__name__}")
    if not isinstance(pose, Pose):
        raise TypeError(f"pose must be a synxray.carm.pose.Pose, got {type(pose).__name__}")
    pose.check()
    projector._no_joseph("the differentiable render")
    if mu is not None and tuple(mu.shape) != projector.shape:
        raise ValueError(f"mu shape {tuple(mu.shape)} does not match the projector's volume {projector.shape}")
    o, d = rays_from_pose(
        pose.geometry, projector.shape, projector.spacing, pixel_samples=projector.pixel_samples, **pose.tensors()
    )
    vals = RayIntegral.apply(mu, o, d, projector)
    H, W = pose.geometry.detector_shape
    s = projector.pixel_samples
    return vals.view(H, W, s * s).mean(dim=-1)
