"""The built wheel installs only inside the ``synxray`` namespace (issue 15 item 13).

``kernels`` and ``sr`` are taken on the package index (``kernels`` is Hugging Face's
compute-kernel loader, installed beside transformers).  The repository keeps the
folders ``kernels/`` and ``sr/`` at the top level, and pyproject.toml maps them to
``synxray.kernels`` and ``synxray.sr``.  These tests build the wheel from the working
tree, install it into a fresh virtual environment together with the index's
``kernels`` package and check that

- the wheel has no top-level ``kernels/`` or ``sr/`` entry and carries the SR configs;
- ``import kernels`` is the index's package, ``synxray.kernels`` / ``synxray.sr`` are ours,
  all imported from the fresh environment (not the editable install of this checkout);
- the two installed file lists are disjoint and every installed file still has the
  hash its own RECORD gives, so neither package overwrote a file of the other.

The fresh environment sees the site-packages of the interpreter running the tests (torch,
warp, ... come from there, so nothing big is downloaded) through a ``.pth`` file listing
``site.getsitepackages()`` and ``site.getusersitepackages()`` of the running interpreter.
``venv --system-site-packages`` would not do: from inside a virtual or conda environment it
exposes the *base* interpreter's site-packages, which lack torch (issue 26).  Plain path lines
in a ``.pth`` add the folders without running their own ``.pth`` files, so the editable install
of this checkout stays invisible.  synxray goes in with ``--no-deps`` and the index's ``kernels``
with its small dependencies (huggingface-hub, tomlkit, ...), which ``import kernels`` needs;
pip installs them into the fresh environment only.  Skipped only when the package index cannot
be reached.
"""

from __future__ import annotations

import base64
import csv
import hashlib
import json
import os
import shutil
import subprocess
import sys
import urllib.request
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
#: The index's package that must coexist with ours (pinned, so the test is repeatable).
OTHER = "kernels==0.19.1"
#: What goes into the build: the files a clone has that setuptools reads.
SOURCES = ("pyproject.toml", "README.md", "synxray", "kernels", "sr")
_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info", "build", "results")


def _pip(*args, python=None, cwd=None, timeout=600):
    cmd = [sys.executable, "-m", "pip", "--disable-pip-version-check"]
    if python is not None:
        cmd += ["--python", str(python)]
    return subprocess.run(cmd + list(args), cwd=cwd, capture_output=True, text=True, timeout=timeout)


def _check(proc, what):
    assert proc.returncode == 0, f"{what} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"


def _index_reachable():
    try:
        with urllib.request.urlopen("https://pypi.org/simple/kernels/", timeout=15) as r:
            return r.status == 200
    except OSError:
        return False


def build_wheel(src_root: Path, work: Path) -> Path:
    """Copy the build inputs of ``src_root`` to ``work/src`` and build the wheel there.

    Building from a copy leaves no ``build/`` folder in the shared working tree.
    ``--no-build-isolation`` uses the installed setuptools instead of fetching one.
    """
    src = work / "src"
    src.mkdir(parents=True)
    for name in SOURCES:
        p = src_root / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=_IGNORE)
        else:
            shutil.copy2(p, src / name)
    dist = work / "dist"
    _check(_pip("wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist), str(src)), "pip wheel")
    (wheel,) = dist.glob("synxray-*.whl")
    return wheel


def parent_site_dirs() -> list[str]:
    """The running interpreter's site-packages folders (venv, conda env or base), user site last."""
    import site

    dirs = list(site.getsitepackages())
    if site.ENABLE_USER_SITE:
        dirs.append(site.getusersitepackages())
    return [d for d in dict.fromkeys(dirs) if Path(d).is_dir()]


def make_env(wheel: Path, other: Path, work: Path) -> Path:
    """A fresh venv that sees the running interpreter's packages, with our wheel installed
    first, then the index's ``kernels`` over it."""
    venv = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    (site_packages(venv) / "_synxray_test_parent.pth").write_text("\n".join(parent_site_dirs()) + "\n")
    python = venv / "bin" / "python"
    _check(_pip("install", "--no-deps", "-q", str(wheel), python=python), "installing synxray")
    # with its dependencies: `import kernels` needs huggingface_hub
    _check(_pip("install", "-q", str(other), python=python), "installing kernels")
    return venv


def site_packages(venv: Path) -> Path:
    (sp,) = (venv / "lib").glob("python*/site-packages")
    return sp


def record(sp: Path, dist: str) -> dict[str, str]:
    """``{installed path relative to site-packages: 'sha256=...' or ''}`` from a RECORD."""
    (info,) = sp.glob(f"{dist}-*.dist-info")
    with open(info / "RECORD", newline="") as f:
        return {row[0]: row[1] for row in csv.reader(f) if row}


def _sha256_record(path: Path) -> str:
    digest = hashlib.sha256(path.read_bytes()).digest()
    return "sha256=" + base64.urlsafe_b64encode(digest).rstrip(b"=").decode()


_PROBE = """
import json, importlib.metadata, kernels, synxray, synxray.kernels, synxray.sr
from synxray.kernels import project_numba
from synxray.sr import config
print(json.dumps({
    "kernels": kernels.__file__,
    "kernels_dist": importlib.metadata.distribution("kernels").metadata["Summary"],
    "kernels_has_hub_api": callable(getattr(kernels, "get_kernel", None)),
    "kernels_has_ours": hasattr(kernels, "project_warp") or hasattr(kernels, "project_numba"),
    "synxray": synxray.__file__,
    "synxray.kernels": synxray.kernels.__file__,
    "synxray.sr": synxray.sr.__file__,
    "project_numba": project_numba.__file__,
    "config": config.__file__,
}))
"""


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    if not _index_reachable():
        pytest.skip("the package index (https://pypi.org) is unreachable: cannot fetch the index's 'kernels'")
    work = tmp_path_factory.mktemp("wheel")
    dl = work / "download"
    _check(_pip("download", "--no-deps", "-q", "-d", str(dl), OTHER), f"pip download {OTHER}")
    (other,) = dl.glob("kernels-*.whl")
    wheel = build_wheel(ROOT, work)
    venv = make_env(wheel, other, work)
    return wheel, venv


def test_wheel_has_only_the_synxray_namespace(installed):
    wheel, _ = installed
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert top == {"synxray", "synxray-0.1.0.dist-info"}, sorted(top)
    assert not [n for n in names if n.startswith(("kernels/", "sr/"))]
    assert "synxray/kernels/project_warp.py" in names
    assert "synxray/sr/train.py" in names
    # the SR configs are package data, byte for byte the repository's
    z = zipfile.ZipFile(wheel)
    ours = {p.name: p.read_bytes() for p in (ROOT / "sr" / "configs").glob("*.yaml")}
    packed = {
        n.rsplit("/", 1)[1]: z.read(n) for n in names if n.startswith("synxray/sr/configs/") and n.endswith(".yaml")
    }
    assert ours and packed == ours
    # the console script points into our namespace
    (ep,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
    assert "synxray = synxray.cli:main" in z.read(ep).decode()


#: Where each installed package's source lives in the repository.
_SOURCE_DIRS = {"synxray": ROOT / "synxray", "synxray/kernels": ROOT / "kernels", "synxray/sr": ROOT / "sr"}


def test_wheel_carries_every_module_and_package_data(installed):
    """The explicit package list of pyproject.toml misses nothing: every module of every package
    folder, and every package-data file, is in the wheel byte for byte."""
    import tomllib

    wheel, _ = installed
    z = zipfile.ZipFile(wheel)
    names = set(z.namelist())
    expected = {}
    for prefix, src in _SOURCE_DIRS.items():
        for py in src.rglob("*.py"):
            rel = py.relative_to(src)
            if "__pycache__" in rel.parts or not all(
                (src / Path(*rel.parts[:i]) / "__init__.py").is_file() for i in range(len(rel.parts))
            ):
                continue
            inner = "/".join(rel.parts)
            if prefix == "synxray" and rel.parts[0] in ("kernels", "sr"):
                continue
            expected[f"{prefix}/{inner}"] = py
    missing = sorted(set(expected) - names)
    assert not missing, f"modules missing from the wheel (add their package to pyproject.toml): {missing}"
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"].get("package-data", {})
    assert "synxray.sr" in data
    for pkg, patterns in data.items():
        prefix = pkg.replace(".", "/")
        src = _SOURCE_DIRS.get(prefix, ROOT / prefix)
        for pat in patterns:
            files = sorted(src.glob(pat))
            assert files, f"package-data {pkg}: {pat} matches nothing in {src}"
            for f in files:
                arc = f"{prefix}/{f.relative_to(src).as_posix()}"
                assert arc in names and z.read(arc) == f.read_bytes(), f"{arc} missing or different in the wheel"


def test_both_packages_import_from_the_fresh_env(installed, tmp_path):
    _, venv = installed
    sp = site_packages(venv).resolve()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    # run outside the checkout, so the repository's kernels/ folder is not on sys.path
    out = subprocess.run(
        [str(venv / "bin" / "python"), "-c", _PROBE], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    for key in ("kernels", "synxray", "synxray.kernels", "synxray.sr", "project_numba", "config"):
        path = Path(got[key]).resolve()
        assert path.is_relative_to(sp), f"{key} imported from {path}, not from the fresh env {sp}"
    assert Path(got["kernels"]).resolve() == sp / "kernels" / "__init__.py"
    assert Path(got["synxray.kernels"]).resolve() == sp / "synxray" / "kernels" / "__init__.py"
    assert Path(got["synxray.sr"]).resolve() == sp / "synxray" / "sr" / "__init__.py"
    assert got["kernels_dist"] == "Download compute kernels"
    assert got["kernels_has_hub_api"] and not got["kernels_has_ours"]


def test_no_file_of_one_overwrote_the_other(installed):
    _, venv = installed
    sp = site_packages(venv)
    ours, theirs = record(sp, "synxray"), record(sp, "kernels")
    clash = sorted(set(ours) & set(theirs))
    assert not clash, f"both packages install {clash[:10]}"
    assert any(p.startswith("synxray/kernels/") for p in ours)
    assert not [p for p in ours if p.split("/")[0] in ("kernels", "sr")]
    # every hashed file is still the one its own package installed
    for name, rec in (("synxray", ours), ("kernels", theirs)):
        for rel, h in rec.items():
            if h:
                assert _sha256_record(sp / rel) == h, f"{rel} of {name} was overwritten"
