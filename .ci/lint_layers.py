"""Check the import-linter contracts of pyproject.toml on the installed package layout.

``kernels/`` and ``sr/`` live at the top of the repository but install as ``synxray.kernels`` and
``synxray.sr`` (package-dir mapping); import-linter finds a package's modules by walking its folder,
so it would not see them.  This stages the installed layout (synxray/ with kernels/ and sr/ inside)
in a temporary folder and runs ``lint-imports`` there.  Usage: ``python .ci/lint_layers.py [REPO]``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path


def stage(repo: Path, dest: Path) -> Path:
    """Copy the package in its installed layout under ``dest``; returns ``dest``."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "static", "configs")
    shutil.copytree(repo / "synxray", dest / "synxray", ignore=ignore)
    shutil.copytree(repo / "kernels", dest / "synxray" / "kernels", ignore=ignore)
    shutil.copytree(
        repo / "sr",
        dest / "synxray" / "sr",
        ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "results", "configs", "*.md"),
    )
    shutil.copy(repo / "pyproject.toml", dest / "pyproject.toml")
    return dest


def run(staged: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(staged))
    # -S would drop the editable finder too, but also site-packages: instead run from the staged folder,
    # whose synxray/ comes first on sys.path (PYTHONPATH precedes site-packages and its finders).
    code = (
        "import sys; sys.path.insert(0, %r); import synxray; assert synxray.__file__.startswith(%r), synxray.__file__; "
        "from importlinter.cli import lint_imports_command; sys.argv = ['lint-imports', 'pyproject.toml', '--no-cache']; lint_imports_command()"
    ) % (str(staged), str(staged))
    return subprocess.run([sys.executable, "-c", code], cwd=staged, env=env, capture_output=True, text=True)


def main(argv=None) -> int:
    repo = Path(argv[0] if argv else Path(__file__).resolve().parent.parent)
    with tempfile.TemporaryDirectory(prefix="synxray-layers-") as tmp:
        res = run(stage(repo, Path(tmp)))
    sys.stdout.write(res.stdout)
    sys.stderr.write(res.stderr)
    return res.returncode


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
