"""The C-arm: cone-beam or parallel views of a CT in mm, with a needle, three models and registration.

=======================  =========================================================
module                   holds
=======================  =========================================================
:mod:`.geometry`         :class:`Geometry` (pose, source, detector, pixels; JSON)
:mod:`.needle`           :class:`Needle` and its exact chord along rays
:mod:`.image`            :class:`CarmImage`: what a render returns
:mod:`.splat`            voxel-driven splat tables, footprints, supersampling rule
:mod:`.levels`           the 2 x 2 x 2 level-of-detail pyramid and its rules
:mod:`.counts`           the ``lut`` counts' closed form and its silhouette band
:mod:`.volume`           :class:`PreparedVolume`: the CT prepared once for every model
:mod:`.rays`             :class:`RayProjector`: ray-driven line integrals (SPEC 5)
:mod:`.physics`          :class:`PhysicsProjector`: materials, spectrum, detector
:mod:`.backend`          the splat kernel table (Warp or Numba)
:mod:`.render_splat`     the splat renderer (``lut``, ``attenuation``), any level
:mod:`.render_rays`      the ray renderers (``attenuation``, ``physics``), any level
:mod:`.preview`          the live-view policy: level and size under a time budget
:mod:`.projector`        :class:`CarmProjector`, :func:`render_carm`: the front door
:mod:`.pose`             :class:`Pose` and the differentiable line integral
:mod:`.registration`     :func:`register`: 2D/3D pose estimation
=======================  =========================================================

Imports go downward only (the ``C-arm modules`` contract in pyproject.toml): ``geometry`` and ``needle`` at
the bottom, then ``splat``, ``levels``, ``counts``, ``image``; ``volume``; ``rays``; ``backend`` and
``physics``; the two renderers; ``preview``; ``projector``; ``pose`` and ``registration`` on top.
"""

from synxray.carm.geometry import PROJECTIONS, Geometry
from synxray.carm.needle import Needle
from synxray.carm.physics import PhysicsProjector
from synxray.carm.pose import Pose
from synxray.carm.projector import MODELS, CarmImage, CarmProjector, render_carm
from synxray.carm.rays import RayProjector, raycast
from synxray.carm.registration import Registration, register
from synxray.carm.splat import SPLATS
from synxray.carm.volume import PreparedVolume

__all__ = [
    "Geometry",
    "Needle",
    "PROJECTIONS",
    "CarmProjector",
    "CarmImage",
    "PreparedVolume",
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
