"""synxray: synthetic X-ray images from CT, and their super-resolution.

Public API::

    img = synxray.render(vol, angles=(20.0, -10.0))     # torch.float32 (h, w)
    S, D = synxray.project(vol, angles=(20.0, -10.0))   # raw accumulation arrays
    views = synxray.Projector(vol).sweep([(0, 0), (5, 0)])
"""

from synxray.devices import BACKENDS, warp_devices
from synxray.geometry import rotation_matrix
from synxray.lut import DEFAULT_LAM, LUT
from synxray.fetch import fetch_example
from synxray.io import Volume, load_ct
from synxray.phantom import head_phantom
from synxray.projector import Projector, project, render
from synxray.carm import Geometry, Needle
from synxray.carm_render import CarmProjector, render_carm
from synxray.raycast import RayProjector
from synxray.diff import Pose
from synxray.registration import Registration, register

__all__ = [
    "render",
    "project",
    "Projector",
    "render_carm",
    "CarmProjector",
    "RayProjector",
    "Pose",
    "register",
    "Registration",
    "Geometry",
    "Needle",
    "LUT",
    "DEFAULT_LAM",
    "rotation_matrix",
    "head_phantom",
    "load_ct",
    "Volume",
    "fetch_example",
    "BACKENDS",
    "warp_devices",
]

__version__ = "0.1.0"
