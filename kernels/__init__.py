"""Compute kernels of synxray.

``project_warp``  NVIDIA Warp kernels (CPU and CUDA, device is a parameter).
``project_numba`` the Numba implementation with the same signature: the
                  independent cross-check of the Warp kernels.
``project_dict``  the thesis's Algorithm 1 and 2, literally, for small volumes.

Warp and Numba bin in the exact integer fixed point of :mod:`synxray.parallel.rotation`
(SPEC 2), each by its own formulation; the dictionary reference bins in plain
float64 and reports the voxels at a bin edge.  ``threads`` runs CPU kernels over
fixed partitions on several threads.
"""
