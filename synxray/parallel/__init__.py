"""The thesis's parallel projector (SPEC 2-4): rotation and exact fixed-point binning, the LUT, the projector.

=====================  ===========================================================
module                 holds
=====================  ===========================================================
:mod:`.rotation`       ``M = Rx(tx) @ Ry(ty)``, its fixed-point form and the bin rule
:mod:`.lut`            the dynamic multi-segment lookup table, ``p = lam / d``
:mod:`.projector`      :class:`Projector`, :func:`render`, :func:`project` (Warp / Numba)
:mod:`.analytic`       analytic ellipsoid phantoms and their exact reference images
=====================  ===========================================================
"""

from synxray.parallel.lut import DEFAULT_LAM, LUT
from synxray.parallel.projector import Projector, project, render
from synxray.parallel.rotation import rotation_matrix

__all__ = ["Projector", "render", "project", "LUT", "DEFAULT_LAM", "rotation_matrix"]
