"""synxray: synthetic X-ray images from CT, and their super-resolution.

Public API::

    img = synxray.render(vol, angles=(20.0, -10.0))     # torch.float32 (h, w)
    S, D = synxray.project(vol, angles=(20.0, -10.0))   # raw accumulation arrays
    views = synxray.Projector(vol).sweep([(0, 0), (5, 0)])
"""

import importlib

# first: sets the Warp and Numba compile caches (one folder, outside the source tree) before
# either library is imported; light (no Warp or Numba import itself)
import synxray.kernels as _kernels  # noqa: F401

# Public names and the module that owns each.  They load on first use (PEP 562), so that
# ``synxray --help`` and ``import synxray.cli`` pay for no torch, Warp or Numba import.
_OWNERS = {
    "BACKENDS": "synxray._shared.devices",
    "warp_devices": "synxray._shared.devices",
    "rotation_matrix": "synxray.parallel.rotation",
    "DEFAULT_LAM": "synxray.parallel.lut",
    "LUT": "synxray.parallel.lut",
    "fetch_example": "synxray.ct.examples",
    "Volume": "synxray.ct.volume",
    "load_ct": "synxray.ct.load",
    "head_phantom": "synxray.ct.phantom",
    "Projector": "synxray.parallel.projector",
    "project": "synxray.parallel.projector",
    "render": "synxray.parallel.projector",
    "Geometry": "synxray.carm.geometry",
    "Needle": "synxray.carm.needle",
    "CarmProjector": "synxray.carm.projector",
    "render_carm": "synxray.carm.projector",
    "RayProjector": "synxray.carm.rays",
    "Pose": "synxray.carm.pose",
    "Registration": "synxray.carm.registration",
    "register": "synxray.carm.registration",
}


def __getattr__(name):
    owner = _OWNERS.get(name)
    if owner is None:
        raise AttributeError(f"module 'synxray' has no attribute {name!r}")
    value = getattr(importlib.import_module(owner), name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(_OWNERS))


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
