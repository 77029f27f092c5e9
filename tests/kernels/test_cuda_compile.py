"""Every Warp kernel the project launches, compiled for CUDA (sm_80 and sm_90) without a GPU.

Warp ships NVRTC, so the CUDA build of each kernel can be checked on a
CPU-only machine: a CUDA-only compile error (a construct that Clang accepts
for the CPU and NVRTC rejects) then fails here, not on a user's first GPU run.

How the set of kernels is found: tiny CPU renders of every model and variant
(parallel accumulate x splat x supersample, C-arm lut/attenuation x splat x
method, physics HU and label models, rays float32/float64 x siddon/trilinear
and their adjoints, material kernels for the default 4 channels, fast and
exact, HU and labels) load every Warp module the project builds, the
``module="unique"`` ones of the kernel factories included.  The loaded Warp
modules whose kernels come from the project's source are then compiled to PTX
for each architecture into ``tmp_path``.  A second test parses the source for
``@wp.kernel`` definitions and checks that each one was compiled (in each
dtype / channel variant of the factories), so that a new kernel that no
exercise reaches cannot be forgotten.  The material kernels for 1 and for
``MAX_MATERIALS`` channels (the extremes of the vector length) are a third test.

The deliberately broken kernel: a ``wp.func_native`` snippet calling the
GCC/Clang builtin ``__builtin_frame_address``, which Warp's CPU compiler
(Clang) accepts on every host architecture and NVRTC rejects
(``identifier "__builtin_frame_address" is undefined``).

Skipped only where Warp's NVRTC is missing or cannot target sm_80/sm_90
(``warp.get_cuda_supported_archs()``).
"""

from __future__ import annotations

import ast
import contextlib
import importlib.util
import os
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import warp as wp

ARCHS = (80, 90)


def _missing_archs() -> list[int]:
    try:
        wp.init()
        have = set(wp.get_cuda_supported_archs())
    except Exception:  # noqa: BLE001 - a Warp build without CUDA support: NVRTC is missing
        have = set()
    return [a for a in ARCHS if a not in have]


_MISSING = _missing_archs()
pytestmark = pytest.mark.skipif(
    bool(_MISSING),
    reason=f"Warp {wp.__version__}'s NVRTC is missing or cannot target {', '.join(f'sm_{a}' for a in _MISSING)}",
)


# -- the compile helper ----------------------------------------------------------------------------


@contextlib.contextmanager
def _fd_output(path):
    """Send the process's stdout and stderr (file descriptors 1, 2) into ``path``: NVRTC's log is
    written by native code, below Python's ``sys.stderr``."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = (os.dup(1), os.dup(2))
    with open(path, "wb") as f:
        os.dup2(f.fileno(), 1)
        os.dup2(f.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for s in saved:
                os.close(s)


def _kernel_label(kernel) -> str:
    f = kernel.func
    return f"{f.__module__}.{f.__name__}"


def compile_for_cuda(modules, out_dir, archs=ARCHS) -> tuple[list[str], dict]:
    """Compile each Warp module to PTX for each architecture with Warp's NVRTC.

    Parameters
    ----------
    modules : iterable of warp Module
    out_dir : path
        Where the ``.cu`` sources and ``.ptx`` files go.
    archs : iterable of int
        Compute capabilities (80 = sm_80).

    Returns
    -------
    failures : list of str
        One line per failure naming the module, its kernels and the
        architecture, with NVRTC's first error line; a generic kernel without
        overloads (which Warp would silently leave out) is a failure too.
    ptx : dict
        ``(module name, arch) -> PTX text`` of the modules that compiled.
    """
    out_dir = Path(out_dir)
    failures, ptx = [], {}
    for module in modules:
        kernels = ", ".join(sorted(_kernel_label(k) for k in module.kernels.values()))
        bare = [_kernel_label(k) for k in module.kernels.values() if k.is_generic and not k.overloads]
        if bare:
            failures.append(
                f"module {module.name} ({kernels}): generic kernel(s) without overloads, "
                f"not compiled: {', '.join(bare)}; declare them with wp.overload"
            )
        for arch in archs:
            log = out_dir / f"{module.name}.sm{arch}.log"
            try:
                with _fd_output(log):
                    paths = wp.compile_aot_module(module, arch=arch, use_ptx=True, module_dir=out_dir)
            except Exception as exc:  # noqa: BLE001 - every build error is reported, with its log
                lines = log.read_text(errors="replace").splitlines()
                # NVRTC diagnostics read "file.cu(line): error: ..."; else any line that names an error
                diag = [ln.strip() for ln in lines if ": error" in ln] or [
                    ln.strip() for ln in lines if "error" in ln.lower()
                ]
                err = " | ".join(diag[:3])
                failures.append(
                    f"module {module.name} ({kernels}) failed for sm_{arch}: "
                    f"{type(exc).__name__}: {exc}" + (f" | {err}" if err else "")
                )
                continue
            ptx[(module.name, arch)] = Path(paths[-1]).read_text()
    return failures, ptx


# -- the project's kernels -------------------------------------------------------------------------


def _exercise():
    """Tiny CPU runs of every model and variant: every Warp module the project uses gets built."""
    import synxray
    from synxray.kernels import ray_warp
    from synxray.physics import MaterialModel, Spectrum

    vol = synxray.head_phantom(8)
    for acc in ("float32", "float64", "fixed"):
        for splat, s in (("nearest", 1), ("bilinear", 1), ("nearest", 2)):
            p = synxray.Projector(
                vol, backend="warp", device="cpu", accumulate=acc, splat=splat, supersample=s, cache_counts=False
            )
            p.sweep([(0.0, 0.0), (20.0, -10.0)])
    hu = vol.astype(np.float32) * np.float32(8.0) - np.float32(1000.0)
    g = synxray.Geometry(detector_shape=(6, 7), pixel_pitch=(2.0, 2.0), sid=100.0, sdd=150.0, primary=10.0)
    for model in ("lut", "attenuation"):
        for splat in ("area", "nearest", "bilinear"):
            synxray.CarmProjector(hu, model=model, splat=splat, backend="warp", device="cpu", method="splat").render(g)
    synxray.CarmProjector(hu, model="attenuation", backend="warp", device="cpu", method="ray").render(g)
    # the lut default on a detector that sees the whole box: the silhouette band's counts (the four-tap pass)
    wide = synxray.Geometry(detector_shape=(6, 7), pixel_pitch=(4.0, 4.0), sid=100.0, sdd=150.0, primary=10.0)
    synxray.CarmProjector(hu, model="lut", backend="warp", device="cpu").render(wide)
    spec = Spectrum.monochromatic(60.0)
    synxray.CarmProjector(hu, model="physics", spectrum=spec, device="cpu").render(g)
    labels = (vol > 100).astype(np.int64)
    synxray.CarmProjector(
        hu,
        model="physics",
        spectrum=spec,
        device="cpu",
        labels=labels,
        materials=MaterialModel.from_labels(("soft_tissue", "bone")),
    ).render(g)
    for dt in (np.float32, np.float64):
        for method in ("siddon", "trilinear"):
            rp = synxray.RayProjector(mu=(vol / 2550.0).astype(dt), method=method, device="cpu")
            rp.integral(g)
            rp.sweep([g, g.with_pose(25.0, -5.0)])  # batched views (in-kernel rays where the projector has them)
    # the Joseph kernels (float32 volume; one module holds the per-pixel and the CPU tile kernel)
    synxray.RayProjector(mu=(vol / 2550.0).astype(np.float32), method="joseph", device="cpu").sweep([g])
    # the adjoints (synxray.Pose gradients), both dtypes and methods, through the kernel entry point
    rng = np.random.default_rng(0)
    o = np.tile([[-20.0, 4.0, 4.0]], (3, 1)) + rng.random((3, 3))
    d = np.tile([[1.0, 0.0, 0.0]], (3, 1))
    for dt in (wp.float32, wp.float64):
        mu = wp.array(rng.random((8, 8, 8)), dtype=dt, device="cpu")
        full = (np.zeros(3), np.full(3, 8.0))
        for method in ("siddon", "trilinear"):
            args = [wp.array(x, dtype=wp.vec3d, device="cpu") for x in (o, d)]
            grads = [wp.zeros(3, dtype=wp.vec3d, device="cpu") for _ in range(2)]
            ray_warp.integrate_backward(
                mu,
                (1.0, 1.0, 1.0),
                *args,
                method,
                0.5,
                full,
                wp.ones(3, dtype=wp.float64, device="cpu"),
                *grads,
                wp.zeros_like(mu),
                threads=1,
            )
    _exercise_materials(hu, o, d, (4,))


def _exercise_materials(hu, o, d, channels):
    """Material kernels, fast (float32) and exact (float64), HU and label maps, for each number of channels."""
    from synxray.kernels import material_warp

    rng = np.random.default_rng(2)
    for m in channels:
        table = rng.random((m, 5)).astype(np.float32)
        for labelled in (False, True):
            lab = rng.integers(0, m, hu.shape) if labelled else None
            res = material_warp.MaterialVolume(hu, table, -1000.0, 500.0, labels=lab, device="cpu")
            for fast in (True, False):
                material_warp.path_lengths(res, (1.0, 1.0, 1.0), o, d, 0.5, threads=1, fast=fast)


def _project_modules():
    """The loaded Warp modules whose kernels are defined in the project's own source."""
    from warp._src import context  # the registry of loaded modules (no public accessor in Warp 1.20)

    return [
        m
        for m in list(context.user_modules.values())
        if any(k.func.__module__.startswith("synxray.") for k in m.kernels.values())
    ]


@pytest.fixture(scope="module")
def compiled(tmp_path_factory):
    _exercise()
    modules = _project_modules()
    failures, ptx = compile_for_cuda(modules, tmp_path_factory.mktemp("ptx"))
    return modules, failures, ptx


def _source_kernels() -> set[tuple[str, str]]:
    """``(python module, function name)`` of every ``@wp.kernel`` in the project's source."""
    found = set()
    for pkg in ("synxray", "synxray.kernels", "synxray.sr"):
        for root in importlib.util.find_spec(pkg).submodule_search_locations:
            for path in Path(root).rglob("*.py"):
                rel = path.relative_to(root).with_suffix("")
                modname = ".".join((pkg, *rel.parts)).removesuffix(".__init__")
                for node in ast.walk(ast.parse(path.read_text(), str(path))):
                    if isinstance(node, ast.FunctionDef) and any(_is_kernel_decorator(d) for d in node.decorator_list):
                        found.add((modname, node.name))
    return found


def _is_kernel_decorator(dec) -> bool:
    target = dec.func if isinstance(dec, ast.Call) else dec
    return (
        isinstance(target, ast.Attribute)
        and target.attr == "kernel"
        and isinstance(target.value, ast.Name)
        and target.value.id in ("wp", "warp")
    )


@pytest.mark.slow
def test_every_project_kernel_compiles_for_cuda(compiled):
    modules, failures, ptx = compiled
    assert not failures, "CUDA build failures:\n" + "\n".join(failures)
    assert len(modules) >= 15  # project_warp, cone_warp, ray kernels in 2 dtypes, material variants
    for m in modules:
        for arch in ARCHS:
            text = ptx[(m.name, arch)]
            assert f".target sm_{arch}" in text
            entries = re.findall(r"\.entry\s+(\w+)", text)
            for k in m.kernels.values():
                # one entry per overload of a generic kernel, one for a plain kernel
                want = max(1, len(k.overloads)) if k.is_generic else 1
                pat = re.compile(rf"{re.escape(k.key)}_[0-9a-f]{{8}}_cuda_kernel_forward")
                got = sum(1 for e in entries if pat.fullmatch(e))
                assert got == want, f"{_kernel_label(k)} in {m.name}: {got} PTX entries for sm_{arch}, want {want}"


@pytest.mark.slow
def test_the_compiled_set_covers_every_kernel_in_the_source(compiled):
    from synxray.kernels import material_warp, ray_warp

    modules, _, _ = compiled
    compiled_names = {(k.func.__module__, k.func.__name__) for m in modules for k in m.kernels.values()}
    source = _source_kernels()
    assert {n for _, n in source} >= {"accumulate_lines", "counts_kernel", "siddon_backward", "material_exact"}
    missing = sorted(source - compiled_names)
    assert not missing, (
        f"kernels defined in the source but never built by the exercise: {missing}; "
        "launch them in tests/kernels/test_cuda_compile.py::_exercise"
    )
    # every variant of the kernel factories
    ids = {id(m) for m in modules}
    assert set(ray_warp._KERNELS) == {"float32", "float64"}
    for key, kernels in ray_warp._KERNELS.items():
        for name, pair in kernels.items():
            for k in pair if isinstance(pair, tuple) else ():
                if k is not None:
                    assert id(k.module) in ids, f"ray kernel {name} ({key}) not compiled"
    # the default model (4 materials: fast, exact, as labels) and the 2-label model of the physics render
    want = {(4, f, lab) for f in (True, False) for lab in (True, False)} | {(2, True, True)}
    assert {key for key, k in material_warp._KERNELS.items() if id(k.module) in ids} >= want


@pytest.mark.slow
def test_material_kernels_with_1_and_the_most_channels_compile_for_cuda(tmp_path):
    """The extremes of the channel count: 1-vectors, and MAX_MATERIALS-vectors with fully unrolled loops."""
    from synxray.kernels import material_warp

    hu = np.linspace(-1000.0, 1500.0, 6**3, dtype=np.float32).reshape(6, 6, 6)
    o = np.array([[-10.0, 3.0, 3.0], [3.0, -10.0, 3.2]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    extremes = (1, material_warp.MAX_MATERIALS)
    _exercise_materials(hu, o, d, extremes)
    kernels = {key: k for key, k in material_warp._KERNELS.items() if key[0] in extremes}
    assert set(kernels) == {(m, f, lab) for m in extremes for f in (True, False) for lab in (True, False)}
    failures, ptx = compile_for_cuda([k.module for k in kernels.values()], tmp_path)
    assert not failures, "CUDA build failures:\n" + "\n".join(failures)
    assert len(ptx) == len(ARCHS) * len(kernels)


def _frame_pointer_kernel():
    @wp.func_native("return x + (__builtin_frame_address(0) == nullptr ? 1 : 0);")
    def plus_frame_test(x: int) -> int: ...

    @wp.kernel(module="unique")
    def cuda_broken_kernel(out: wp.array(dtype=int)):
        t = wp.tid()
        out[t] = plus_frame_test(t)

    return cuda_broken_kernel


def test_a_cuda_only_construct_is_reported_with_its_module_and_kernel(tmp_path):
    kernel = _frame_pointer_kernel()
    out = wp.zeros(4, dtype=int, device="cpu")
    wp.launch(kernel, dim=4, inputs=[out], device="cpu")  # fine for the CPU ...
    assert out.numpy().tolist() == [0, 1, 2, 3]
    failures, ptx = compile_for_cuda([kernel.module], tmp_path, archs=(80,))  # ... not for CUDA
    assert len(failures) == 1 and not ptx
    msg = failures[0]
    assert kernel.module.name in msg and "cuda_broken_kernel" in msg and "sm_80" in msg
    assert "__builtin_frame_address" in msg and "undefined" in msg


def test_a_generic_kernel_without_overloads_is_reported(tmp_path):
    @wp.kernel(module="unique")
    def generic_alone(a: wp.array(dtype=Any)):
        a[wp.tid()] = a[wp.tid()]

    @wp.kernel(module=generic_alone.module)
    def plain_neighbour(a: wp.array(dtype=float)):
        a[wp.tid()] = 1.0

    failures, _ = compile_for_cuda([generic_alone.module], tmp_path, archs=())
    assert len(failures) == 1
    assert "generic_alone" in failures[0] and "without overloads" in failures[0]
