"""The splat kernel table: one object per backend with the kernels and the array moves they need.

``kernels`` is :mod:`synxray.kernels.cone_warp` or its Numba reference
:mod:`synxray.kernels.cone_numba` (the same signatures, less the Warp
scratch parts); the rest moves arrays between the host, the backend and torch.
Accumulators are flat float32; Warp's carry ``PAD`` pixels on each side.
"""

from __future__ import annotations

import numpy as np
import torch

from synxray._shared import devices

__all__ = ["splat_backend", "SPLAT_BACKENDS"]


class _Numba:
    """Numba on the CPU: numpy arrays, viewed by torch."""

    is_cpu = True

    def __init__(self, device, threads):
        from synxray.kernels import cone_numba

        self.kernels, self.device, self.threads = cone_numba, device, threads

    def array(self, a, alias=False):
        return np.ascontiguousarray(a)

    def zeros(self, n):
        return np.zeros(n, dtype=np.float32)

    def torch(self, a):
        return torch.from_numpy(a)

    def host_image(self, acc, det):
        return acc.reshape(det)

    def from_host(self, D, det):
        return self.array(np.asarray(D, dtype=np.float32).reshape(-1))

    def parts(self, scratch):
        return ()

    def scratch_count(self) -> int:
        return 1

    def synchronize(self) -> None:
        pass


class _Warp(_Numba):
    """Warp on ``device``: the CPU runs one launch per thread into private parts (:mod:`synxray.kernels.threads`)."""

    def __init__(self, device, threads):
        from synxray.kernels import cone_warp

        self.kernels, self.device, self.threads = cone_warp, device, threads
        self.wp = devices._wp()
        self.is_cpu = devices.is_cpu(device)

    def array(self, a, alias=False):
        # on the CPU a Warp array may alias host memory (the volume: no copy)
        return self.wp.array(np.ascontiguousarray(a), device=self.device, copy=not (alias and self.is_cpu))

    def zeros(self, n):
        return self.wp.zeros(n, dtype=self.wp.float32, device=self.device)

    def torch(self, a):
        return self.wp.to_torch(a)

    def host_image(self, acc, det):
        H, W = det
        P = int(self.kernels.PAD)
        return acc.numpy().reshape(H + 2 * P, W + 2 * P)[P : P + H, P : P + W]

    def from_host(self, D, det):
        D = np.pad(np.asarray(D, dtype=np.float32).reshape(det), int(self.kernels.PAD))
        return self.array(D.reshape(-1))

    def parts(self, scratch):
        return (scratch[1:],)

    def scratch_count(self) -> int:
        return self.threads if self.is_cpu else 1

    def synchronize(self) -> None:
        if not self.is_cpu:
            self.wp.synchronize_device(self.device)


#: backend name -> its table
SPLAT_BACKENDS = {"warp": _Warp, "numba": _Numba}


def splat_backend(backend: str, device, threads: int):
    """The kernel table of ``backend`` ("warp" or "numba", already resolved) on ``device``."""
    return SPLAT_BACKENDS[backend](device, threads)
