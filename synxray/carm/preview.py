"""The live-view policy: which level and detector size render a view within a time budget, and the timing
model it learns.

Options are pairs ``(level, detector divisor f)``: levels from ``lod="auto"``'s level for the view
(:mod:`synxray.carm.levels`) to the coarsest, divisors 1, 2, 4, 8 while the smaller detector side keeps at
least :data:`PREVIEW_MIN_SIZE` pixels, the pitch scaled by ``f`` (the same field of view).  Rule: the finest
level whose time fits the budget, at the largest size that fits at that level; so a finer level at 128^2 is
preferred to a coarser one at 256^2 when both fit (a level's error, a few % on a chest CT, outweighs the
halved pixel count; bench/RESULTS.md).

Times are learned online (:class:`PreviewPolicy`): a running mean per option and detector shape.  An option
not yet timed is tried when the best option that fits predicts it fits too (its time scaled by pixels and by
``level_factor`` per level: 2 for rays, whose samples per pixel halve per level, 8 for a splat, whose voxels
do).  Only the part of the time above the coarsest level's (same detector size, once timed) is scaled by
levels: that part is the per-pixel cost that no level removes (the lut model's new-pose counts at 256^2 take
about as long as a whole level-6 view), and scaling it too kept the lut previews on the coarsest level.  With
nothing known to fit, the fastest option timed, or the coarsest untried
option after it (at first: the coarsest level at the smallest size).  Options over budget are tried again as
their estimates decay: 3 % a call, times ``budget / estimate`` for one over budget (a retry of a level-1
lut preview at four times the budget costs four frames, so it comes four times less often).

:meth:`synxray.carm.CarmProjector.preview` and ``synxray serve`` use this module; so can any caller with its
own renderer.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

from synxray._shared.checks import check_number
from synxray.carm.geometry import Geometry
from synxray.carm.image import CarmImage

__all__ = ["Preview", "PreviewPolicy", "scaled_detector", "preview_options", "check_budget"]
__all__ += ["PREVIEW_BUDGET_S", "PREVIEW_MIN_SIZE"]

#: Default frame budget, seconds (a live view at about 25 frames/s).
PREVIEW_BUDGET_S = 0.035
#: The detector is halved only while its smaller side keeps this many pixels.
PREVIEW_MIN_SIZE = 128
#: Per call, an over-budget estimate of a better option shrinks by this factor (so it is tried again).
DECAY = 0.97


class Preview(NamedTuple):
    """A frame of :meth:`synxray.carm.CarmProjector.preview`.

    Attributes
    ----------
    image : CarmImage
        The view, (H', W') at the preview's detector size.
    level : int
        The volume level it was rendered at (0 = native).
    geometry : synxray.carm.Geometry
        The geometry rendered: the request's, with its detector divided by an
        integer (pitch scaled to keep the field of view) where the budget asked.
    seconds : float
        Render time of this frame.
    final : bool
        True when the frame is the full-quality one (``render(geometry)``).
    """

    image: CarmImage
    level: int
    geometry: Geometry
    seconds: float
    final: bool


def check_budget(budget_s) -> float:
    """A frame budget: a positive finite number of seconds."""
    return check_number(budget_s, "budget_s must be a positive number of seconds", positive=True)


def scaled_detector(g: Geometry, f: int) -> Geometry:
    """``g`` with ``detector_shape // f`` pixels whose pitch covers the same field (f = 1: ``g`` itself)."""
    if f == 1:
        return g
    H, W = g.detector_shape
    h, w = max(1, H // f), max(1, W // f)
    return dataclasses.replace(
        g, detector_shape=(h, w), pixel_pitch=(g.pixel_pitch[0] * H / h, g.pixel_pitch[1] * W / w)
    )


def preview_options(base_level: int, max_level: int, detector_shape) -> list:
    """Options ``(level, divisor)`` best first: by level from ``base_level``, then by divisor."""
    top = max(base_level, max_level)
    H, W = detector_shape
    fs = [1] + [f for f in (2, 4, 8) if min(H, W) // f >= PREVIEW_MIN_SIZE]
    return [(L, f) for L in range(base_level, top + 1) for f in fs]


class PreviewPolicy:
    """The chooser and its timing model.

    Parameters
    ----------
    level_factor : float
        How much slower a render is one level finer, for the predictions (module docstring).

    Attributes
    ----------
    timing : dict
        ``{(detector_shape, (level, divisor)): seconds}``, the running mean of
        each option's measured render time.  May be set or cleared.
    """

    def __init__(self, level_factor: float = 2.0):
        self.level_factor = check_number(level_factor, "level_factor must be a number >= 1", lo=1.0)
        self.timing = {}

    def estimate(self, det, option):
        """The learned time of ``option`` at ``det``, or None if it was never timed."""
        return self.timing.get((tuple(det), tuple(option)))

    def choose(self, options, det, budget_s: float):
        """The option to render next (module docstring); decays the estimates of better over-budget options."""
        det = tuple(det)
        est = lambda o: self.estimate(det, o)  # noqa: E731
        ok = [i for i, o in enumerate(options) if est(o) is not None and est(o) <= budget_s]
        if ok:
            i = ok[0]
            for j in range(i):  # better options once over budget: retried as their estimates decay
                if est(options[j]) is not None:
                    e = est(options[j])  # far over budget decays slower: a retry costs its whole time
                    self.timing[(det, options[j])] = DECAY ** min(1.0, budget_s / e) * e
            (Li, fi), ti = options[i], est(options[i])
            coarsest = max(L for L, _ in options)
            fixed = min(est((coarsest, fi)) or 0.0, ti)  # the time no level removes, at option i's size
            for j in range(i):  # the best untried option that the fitting one predicts to fit
                Lj, fj = options[j]
                pred = (fi / fj) ** 2 * (fixed + (ti - fixed) * self.level_factor ** (Li - Lj))
                if est(options[j]) is None and pred <= budget_s:
                    return options[j]
            return options[i]
        # nothing known to fit: the fastest option timed, or an untried one after it (coarser or smaller)
        known = [j for j, o in enumerate(options) if est(o) is not None]
        b = min(known, key=lambda j: est(options[j])) if known else -1
        later = [j for j in range(b + 1, len(options)) if est(options[j]) is None]
        return options[later[-1] if later else b]

    def record(self, det, option, seconds: float) -> None:
        """Learn one measured render time of ``option`` at ``det``."""
        key = (tuple(det), tuple(option))
        old = self.timing.get(key)
        self.timing[key] = seconds if old is None else 0.5 * (old + seconds)
