"""What a C-arm render returns: :class:`CarmImage`, one view or a stack of them."""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["CarmImage", "Stack"]


class CarmImage(NamedTuple):
    """One rendered view (or a stack of them).

    Attributes
    ----------
    image : torch.Tensor, float32, (H, W) or (V, H, W)
        ``lut``: the thesis bin values ``I`` (display ``clip(I, 0, 255)``).
        ``attenuation``: the transmission ``exp(-integral)`` in 0..1.
        ``physics``: the chosen ``look`` (default the transmission ``I / I0``).
    integral : torch.Tensor or None
        ``attenuation``: the line integral ``int mu ds`` (dimensionless);
        ``physics``: the polychromatic ``-log(I / I0)``; None for ``lut``.
    path_lengths : torch.Tensor or None
        ``physics``: float32 (M, H, W) or (V, M, H, W), g/cm^2 of each
        material along each pixel's ray (a needle's metal as a channel);
        None for the other models.
    materials : tuple of str or None
        ``physics``: the names of the ``path_lengths`` channels.
    """

    image: torch.Tensor
    integral: torch.Tensor | None
    path_lengths: torch.Tensor | None = None
    materials: tuple | None = None


class Stack(CarmImage):
    """A :class:`CarmImage` of (V, ...) tensors: a sweep."""

    def first(self) -> CarmImage:
        """View 0 as a :class:`CarmImage` of its own."""
        return CarmImage(
            self.image[0],
            None if self.integral is None else self.integral[0],
            None if self.path_lengths is None else self.path_lengths[0],
            self.materials,
        )

    @staticmethod
    def concat(parts) -> Stack:
        """Views of several sweeps, in order (they share the detector shape and the channels)."""
        return Stack(
            *(None if parts[0][i] is None else torch.cat([q[i] for q in parts]) for i in range(3)), parts[0].materials
        )
