"""Super-resolution of synthetic X-rays: TTSR, TTSR-FD, TTSR-DMK and SISR baselines (SPEC 7).

Modules: :mod:`sr.archs` (networks, registry), :mod:`sr.losses`, :mod:`sr.data`,
:mod:`sr.config` (validated YAML experiments), :mod:`sr.train` (training,
checkpoints, resume, DDP), :mod:`sr.metrics`, :mod:`sr.evaluate` (kernel tables,
panels, inference), :mod:`sr.plot` (PIL plots).  Configs in ``sr/configs/``.
"""
