"""The C-arm: cone-beam or parallel views of a CT in mm, with a needle, three models and registration.

=======================  =========================================================
module                   holds
=======================  =========================================================
:mod:`.geometry`         :class:`Geometry` (pose, source, detector, pixels; JSON)
:mod:`.needle`           :class:`Needle` and its exact chord along rays
:mod:`._volume`          HU, mu and gray of the CT as every model reads it; body mask
:mod:`.splat`            voxel-driven splat tables, footprints, supersampling rule
:mod:`.rays`             :class:`RayProjector`: ray-driven line integrals (SPEC 5)
:mod:`.physics`          :class:`PhysicsProjector`: materials, spectrum, detector
:mod:`.projector`        :class:`CarmProjector`, :func:`render_carm`: the front door
:mod:`.pose`             :class:`Pose` and the differentiable line integral
:mod:`.registration`     :func:`register`: 2D/3D pose estimation
=======================  =========================================================

Imports go downward only: ``geometry`` and ``needle`` at the bottom, then
``_volume`` and ``splat``, ``rays``, ``physics``, ``projector``; ``pose`` and
``registration`` on top of ``rays``.
"""

from synxray.carm.geometry import PROJECTIONS, Geometry
from synxray.carm.needle import Needle
from synxray.carm.physics import PhysicsProjector
from synxray.carm.pose import Pose
from synxray.carm.projector import MODELS, CarmImage, CarmProjector, render_carm
from synxray.carm.rays import RayProjector, raycast
from synxray.carm.registration import Registration, register
from synxray.carm.splat import SPLATS

__all__ = [
    "Geometry",
    "Needle",
    "PROJECTIONS",
    "CarmProjector",
    "CarmImage",
    "render_carm",
    "RayProjector",
    "raycast",
    "PhysicsProjector",
    "Pose",
    "register",
    "Registration",
    "MODELS",
    "SPLATS",
]
