"""Compute kernels of synxray.

``project_warp``  NVIDIA Warp kernels (CPU and CUDA, device is a parameter).
``project_numba`` the Numba implementation with the same signature: the
                  independent cross-check of the Warp kernels.
``project_dict``  the thesis's Algorithm 1 and 2, literally, for small volumes.

All three share the integer binning of :mod:`synxray.geometry` (SPEC 2).
"""
