"""SynXray datasets (thesis 6.2, SPEC 6): recipes, generator, manifest, torch datasets.

- :mod:`~synxray.datasets.recipes` plans the RefSR, SISR and ChestXrayRef
  recipes from one seed (every angle, crop and group fixed up front);
- :mod:`~synxray.datasets.sources` reads CTs (fitted to the detector) and radiographs;
- :mod:`~synxray.datasets.generate` runs a plan on worker processes or a Dask
  cluster, resumably;
- :mod:`~synxray.datasets.manifest` holds atomic writes, checksums and ``verify``;
- :mod:`~synxray.datasets.carm_plan` plans and renders the ``carm`` recipe (C-arm views with
  pose, material masks and landmarks), :mod:`~synxray.datasets.carm_views` reads it in torch and
  :mod:`~synxray.datasets.carm_online` renders its views while a network trains;
- :mod:`~synxray.datasets.torch_data` reads built folders as torch datasets
  with LR made on the fly.

Example::

    from synxray.datasets import plan_refsr, prepare_volumes, build, verify_dataset
"""

from synxray.datasets.carm_plan import plan_carm
from synxray.datasets.generate import build, check_output, fluoroscopy, prepare_volumes, run_task
from synxray.datasets.manifest import read_header, read_manifest, verify_dataset
from synxray.datasets.recipes import (
    LEVELS,
    SIZES,
    Plan,
    input_grid,
    plan_refsr,
    plan_sisr,
    plan_xray,
    resolve_patients,
    rotation_between,
    test_grid,
)

__all__ = [
    "plan_refsr",
    "plan_sisr",
    "plan_xray",
    "plan_carm",
    "Plan",
    "input_grid",
    "test_grid",
    "rotation_between",
    "resolve_patients",
    "SIZES",
    "LEVELS",
    "build",
    "check_output",
    "prepare_volumes",
    "run_task",
    "fluoroscopy",
    "verify_dataset",
    "read_manifest",
    "read_header",
    "SynXrayRefSR",
    "ChestXrayRef",
    "SynXraySISR",
    "CarmViews",
    "OnlineCarm",
]


def __getattr__(name):
    # the torch dataset classes import torch.utils.data lazily
    if name in ("SynXrayRefSR", "ChestXrayRef", "SynXraySISR"):
        from synxray.datasets import torch_data

        return getattr(torch_data, name)
    if name == "CarmViews":
        from synxray.datasets.carm_views import CarmViews

        return CarmViews
    if name == "OnlineCarm":
        from synxray.datasets.carm_online import OnlineCarm

        return OnlineCarm
    raise AttributeError(f"module 'synxray.datasets' has no attribute {name!r}")
