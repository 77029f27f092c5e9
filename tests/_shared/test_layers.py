"""The import-linter contracts of pyproject.toml hold, and they fail on an upward import or a circle.

Runs ``.ci/lint_layers.py`` (the same check as ``.ci/run``) on a staged copy of the package, then
plants a violation in the copy and checks that the contract that should catch it breaks.
"""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import pytest

pytest.importorskip("importlinter")
ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("lint_layers", ROOT / ".ci" / "lint_layers.py")
lint_layers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(lint_layers)


@pytest.fixture(scope="module")
def staged(tmp_path_factory):
    return lint_layers.stage(ROOT, tmp_path_factory.mktemp("layers"))


def _copy(staged, tmp_path) -> Path:
    dest = tmp_path / "copy"
    shutil.copytree(staged, dest)
    return dest


def _plant(root: Path, module: str, line: str) -> None:
    path = root / (module.replace(".", "/") + ".py")
    path.write_text(path.read_text() + f"\n{line}\n")


def test_contracts_hold_on_the_tree(staged):
    res = lint_layers.run(staged)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "0 broken" in res.stdout
    # the C-arm, CT and physics contracts and the circle check are all there
    for name in ("synxray layers", "C-arm modules", "CT readers", "X-ray physics", "No import circle", "synxray root"):
        assert f"{name}" in res.stdout


def test_kernels_importing_a_projector_breaks_the_layers(staged, tmp_path):
    root = _copy(staged, tmp_path)
    _plant(root, "synxray.kernels.threads", "import synxray.parallel.projector  # noqa")
    res = lint_layers.run(root)
    assert res.returncode != 0
    assert "synxray layers BROKEN" in res.stdout
    assert "synxray.kernels.threads -> synxray.parallel.projector" in res.stdout


def test_a_circle_inside_a_package_breaks(staged, tmp_path):
    root = _copy(staged, tmp_path)
    # datasets.manifest <- datasets.generate already; the reverse import closes a circle
    _plant(root, "synxray.datasets.manifest", "import synxray.datasets.generate  # noqa")
    res = lint_layers.run(root)
    assert res.returncode != 0
    assert "No import circle among the siblings of any package BROKEN" in res.stdout


def test_ct_reader_importing_the_pipeline_breaks(staged, tmp_path):
    root = _copy(staged, tmp_path)
    _plant(root, "synxray.ct.dicom", "import synxray.ct.load  # noqa")
    res = lint_layers.run(root)
    assert res.returncode != 0
    assert "CT readers sit below the load pipeline BROKEN" in res.stdout


def test_a_library_module_importing_the_root_breaks(staged, tmp_path):
    root = _copy(staged, tmp_path)
    _plant(root, "synxray.datasets.sources", "def f():\n    import synxray  # noqa\n    return synxray.Projector")
    res = lint_layers.run(root)
    assert res.returncode != 0
    assert "The library never imports the synxray root's re-exports BROKEN" in res.stdout
    assert "synxray.datasets.sources -> synxray (l." in res.stdout


def test_importing_a_subpackage_by_from_synxray_is_allowed(staged, tmp_path):
    root = _copy(staged, tmp_path)
    # names a module, not a re-export of the root: the root contract keeps
    _plant(root, "synxray.datasets.sources", "from synxray import physics  # noqa")
    res = lint_layers.run(root)
    assert "The library never imports the synxray root's re-exports KEPT" in res.stdout, res.stdout
