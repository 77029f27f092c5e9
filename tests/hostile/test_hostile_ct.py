"""Hostile CT input and CLI options: derived sizes checked before allocating, damaged geometry named.

Every refusal runs ``synxray`` in a child process (:func:`_run`) and checks what a user sees
and what the machine pays: exit code 2, one ``error:`` line naming the problem, no traceback,
nothing written to the output folder, a peak RSS under 1 GB and a wall time under 10 s.  The peak
RSS is the child's own (its ``VmHWM`` as it exits), not the largest of every child this session ran.
"""

from __future__ import annotations

import gzip
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from tests.ct.ct_factory import ct_slice, write

WALL_LIMIT_S = 10.0
RSS_LIMIT = 1 << 30
#: The memory limit the children run under (SYNXRAY_MEMORY_LIMIT): 1 GiB.
CHILD_MEMORY_LIMIT = 1 << 30


def _run(tmp_path: Path, argv, env_extra=None, address_space=None):
    """``synxray ARGV`` in a child; returns (exit code, stderr text, wall s, peak RSS bytes).

    ``address_space`` caps the child's RLIMIT_AS (bytes), to make an allocation fail for real.
    """
    log = tmp_path / "_log"
    log.mkdir(exist_ok=True)
    hwm = log / "vmhwm"
    hwm.unlink(missing_ok=True)
    # the child's own peak RSS (VmHWM starts afresh at exec), written as it exits
    code = (
        "import atexit, sys\n"
        "def _hwm():\n"
        "    line = [ln for ln in open('/proc/self/status') if ln.startswith('VmHWM:')][0]\n"
        f"    open({str(hwm)!r}, 'w').write(line.split()[1])\n"
        "atexit.register(_hwm)\n"
    )
    if address_space:
        code += f"import resource\nresource.setrlimit(resource.RLIMIT_AS, ({address_space}, {address_space}))\n"
    code += f"from synxray.cli import main\nsys.exit(main({list(argv)!r}))\n"
    env = {**os.environ, "SYNXRAY_MEMORY_LIMIT": str(CHILD_MEMORY_LIMIT), "OPENBLAS_NUM_THREADS": "1"}
    env.update(env_extra or {})
    with open(log / "stderr", "w+b") as err:
        t0 = time.monotonic()
        p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=err, env=env, cwd=tmp_path)
        while True:
            pid, status, usage = os.wait4(p.pid, os.WNOHANG)
            if pid:
                break
            if time.monotonic() - t0 > 6 * WALL_LIMIT_S:  # far past the limit: stop it, then fail below
                p.kill()
                pid, status, usage = os.wait4(p.pid, 0)
                break
            time.sleep(0.01)
        wall = time.monotonic() - t0
        p.returncode = os.waitstatus_to_exitcode(status)  # reaped here, so Popen must not wait again
        err.seek(0)
        text = err.read().decode("utf-8", "replace")
    # without the file (the child was killed), the kernel's figure: an over-estimate, as it counts the parent
    # process the child was forked from
    rss = int(hwm.read_text()) if hwm.exists() else usage.ru_maxrss
    return p.returncode, text, wall, rss * 1024  # Linux reports KiB


def _refused(tmp_path: Path, argv, *needles, env_extra=None, address_space=None) -> str:
    """Run ``argv`` and check the refusal contract; returns the error line."""
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    rc, err, wall, rss = _run(tmp_path, argv, env_extra, address_space)
    assert "Traceback" not in err, err[-2000:]
    errors = [ln for ln in err.splitlines() if " error: " in ln]
    assert rc == 2, f"exit {rc}: {err[-1000:]}"
    assert len(errors) == 1, err[-1000:]
    line = errors[0]
    for needle in needles:
        assert needle in line, line
    assert not re.search(r"\d{16}", line), f"a number with more than 6 significant digits: {line}"
    assert sorted(os.listdir(out)) == [], "the refused command wrote something"
    assert rss < RSS_LIMIT, f"peak RSS {rss / 2**20:.0f} MiB"
    assert wall < WALL_LIMIT_S, f"took {wall:.1f} s"
    print(f"[{wall:.2f} s, peak RSS {rss / 2**20:.0f} MiB] {line}")  # shown with pytest -s
    return line


def _nifti(path: Path, shape=(64, 64, 4), affine=None, dtype=np.int16, value=0) -> Path:
    """A NIfTI file of ``shape`` (voxel axes i, j, k) filled with ``value`` (a tiny file once gzipped)."""
    img = nib.Nifti1Image(
        np.full(shape, value, dtype=dtype), np.diag([1.0, 1.0, 1.0, 1.0]) if affine is None else affine
    )
    nib.save(img, str(path))
    return path


def _series(folder: Path, zs, size=(8, 8), **kw) -> Path:
    """An axial DICOM series with slices at ``zs`` mm; ``kw`` goes to every :func:`ct_slice`."""
    for i, z in enumerate(zs):
        write(ct_slice(np.zeros(size), position=(0.0, 0.0, z), instance=i + 1, **kw), folder / f"s{i}.dcm")
    return folder


def _render(src, *extra):
    return ["render", str(src), "-o", "out/a.png", *extra]


# ---------------------------------------------------------------------------------------------------------------
# 1. derived sizes: the output of interpolation is sized before it is allocated
# ---------------------------------------------------------------------------------------------------------------
def test_spacing_option_below_the_range_is_refused(tmp_path):
    src = _nifti(tmp_path / "ok.nii.gz")
    line = _refused(tmp_path, _render(src, "--spacing", "1", "1e-9", "1"), "spacing must be", "[1e-06, 1000] mm")
    assert "1e-09" in line


def test_tiny_in_plane_spacing_is_sized_before_resampling(tmp_path):
    # 3 mm of slices at 1e-5 mm: 300001 slices of 64 x 64, about 10 GiB
    src = _nifti(tmp_path / "ok.nii.gz")
    line = _refused(
        tmp_path,
        _render(src, "--spacing", "1", "1e-5", "1"),
        "ok.nii.gz: the 300001 slices of 64 rows x 64 columns that isotropic resampling",
        "needs about 10.3 GiB, more than the limit of 1.0 GiB (SYNXRAY_MEMORY_LIMIT)",
    )
    assert "--resample none" in line


def test_insert_is_sized_before_interpolating(tmp_path):
    src = _nifti(tmp_path / "ok.nii.gz")
    # (4 - 1) * 100000001 + 1 slices of 64 x 64 voxels
    _refused(
        tmp_path,
        _render(src, "--insert", "100000000"),
        "the 3e+08 slices of 64 rows x 64 columns that insert=100000000 (CLI --insert 100000000) makes",
        "more than the limit of 1.0 GiB",
        "a smaller --insert",
    )


def test_insert_past_the_kernels_index_range_is_refused(tmp_path):
    src = _nifti(tmp_path / "ok.nii.gz")
    _refused(
        tmp_path, _render(src, "--insert", "9" * 400), "insert must be an int in 0..2147483647", "got about 1e+400"
    )


def test_nifti_affine_of_1e_6_mm_is_sized_before_resampling(tmp_path):
    src = _nifti(tmp_path / "thin.nii.gz", affine=np.diag([1e-6, 1.0, 1.0, 1.0]))
    assert src.stat().st_size < 1024  # a few hundred bytes, as the report's 126-byte file: 3 mm of slices to 1e-6 mm
    _refused(tmp_path, _render(src), "thin.nii.gz: the 3e+06 slices of 64 rows x 64 columns", "needs about", "GiB")


def test_nifti_affine_below_the_spacing_range_is_refused(tmp_path):
    src = _nifti(tmp_path / "thin.nii.gz", affine=np.diag([1e-7, 1.0, 1.0, 1.0]))
    _refused(tmp_path, _render(src), "thin.nii.gz: the NIfTI voxel size 1e-07 mm along axis i", "[1e-06, 1000] mm")


def test_dicom_slice_positions_far_apart_are_sized_before_resampling(tmp_path):
    src = _series(tmp_path / "far", [0.0, 1.0, 1e7])
    _refused(
        tmp_path,
        _render(src),
        "the 2e+07 slices of 8 rows x 8 columns that isotropic resampling of 1e+07 mm of slices to 0.5 mm",
        "needs about",
    )


def test_dicom_uneven_gaps_without_resampling_name_the_gaps(tmp_path):
    src = _series(tmp_path / "far", [0.0, 1.0, 1e7])
    _refused(tmp_path, _render(src, "--resample", "none"), "slice gaps vary (1 to 1e+07 mm)")


def test_dicom_pixel_spacing_below_the_range_is_refused(tmp_path):
    src = _series(tmp_path / "tiny", [0.0, 2.0], pixel_spacing=(1e-9, 1e-9))
    _refused(tmp_path, _render(src), "s0.dcm: PixelSpacing [1e-09, 1e-09] mm is out of range", "[1e-06, 1000] mm")


def test_dicom_small_pixel_spacing_is_sized_before_resampling(tmp_path):
    src = _series(tmp_path / "small", [0.0, 2.0], size=(64, 64), pixel_spacing=(1e-5, 1e-5))
    _refused(tmp_path, _render(src), "the 200001 slices of 64 rows x 64 columns", "more than the limit of 1.0 GiB")


def test_huge_spacing_option_is_refused_not_an_overflow(tmp_path):
    src = _nifti(tmp_path / "ok.nii.gz")
    line = _refused(tmp_path, _render(src, "--spacing", "1e308", "1", "1"), "spacing must be", "[1e+308, 1, 1]")
    assert "Overflow" not in line


def test_a_large_gzip_is_sized_first_not_called_corrupt(tmp_path):
    # 512^3 uint8 zeros: a 128 MiB volume in a gzip of a few hundred KB; the pipeline's copies need 1.1 GiB
    src = _nifti(tmp_path / "big.nii.gz", shape=(512, 512, 512), dtype=np.uint8)
    assert src.stat().st_size < 2 * 2**20
    line = _refused(tmp_path, _render(src), "big.nii.gz: the NIfTI volume of 512x512x512 voxels needs about 1.1 GiB")
    assert "corrupt" not in line
    with gzip.open(src) as f:  # and the file is whole: header and every voxel decompress
        assert sum(len(b) for b in iter(lambda: f.read(1 << 22), b"")) == 352 + 512**3


def test_memory_error_past_the_checks_is_one_line_not_corrupt(tmp_path):
    # the checks allow it (a limit of 1 TB), the address space does not: the reader's MemoryError reaches the
    # CLI, which names the failed allocation and the limit to change
    src = _nifti(tmp_path / "big.nii.gz", shape=(512, 512, 512), dtype=np.uint8)
    line = _refused(
        tmp_path,
        _render(src),
        "out of memory (",
        "SYNXRAY_MEMORY_LIMIT",
        env_extra={"SYNXRAY_MEMORY_LIMIT": "1e12"},
        address_space=800 * 2**20,
    )
    assert "corrupt" not in line and "MiB" in line


# ---------------------------------------------------------------------------------------------------------------
# 6. messages that say what is wrong: the file, the tag or option, the valid range, short numbers
# ---------------------------------------------------------------------------------------------------------------
def test_dicom_zero_orientation_vector_names_the_tag(tmp_path):
    src = _series(tmp_path / "o", [0.0, 2.0], orientation=(0.0,) * 6)
    _refused(tmp_path, _render(src), "s0.dcm: ImageOrientationPatient [0, 0, 0, 0, 0, 0] is not two perpendicular")


@pytest.mark.parametrize(
    "tag, kw, needle",
    [
        ("position", {}, "s1.dcm: ImagePositionPatient [nan, 0, 2] is out of range"),
        ("spacing", {"pixel_spacing": (float("nan"), 0.75)}, "s0.dcm: PixelSpacing [nan, 0.75] is out of range"),
        ("spacing_inf", {"pixel_spacing": (float("inf"), 1.0)}, "s0.dcm: PixelSpacing [inf, 1] is out of range"),
        ("slope_nan", {"slope": float("nan")}, "RescaleSlope [nan] is out of range"),
        ("slope_inf", {"slope": float("inf")}, "RescaleSlope [inf] is out of range"),
    ],
)
def test_dicom_non_finite_tags_are_named(tmp_path, tag, kw, needle):
    folder = tmp_path / tag
    slope = kw.pop("slope", None)
    for i in range(2):
        ds = ct_slice(np.zeros((8, 8)), position=(0.0, 0.0, 2.0 * i), instance=i + 1, **kw)
        if tag == "position" and i == 1:
            ds.ImagePositionPatient = [float("nan"), 0.0, 2.0]
        if slope is not None:
            ds.RescaleSlope = slope
        write(ds, folder / f"s{i}.dcm")
    line = _refused(tmp_path, _render(folder), needle)
    assert "must be finite" in line


def test_dicom_position_1e300_names_the_tag_and_range(tmp_path):
    src = _series(tmp_path / "p", [0.0, 1e300])
    _refused(tmp_path, _render(src), "s1.dcm: ImagePositionPatient [0, 0, 1e+300] is out of range", "at most 1e+09")


def test_dicom_rescale_past_float32_names_the_file(tmp_path):
    src = _series(tmp_path / "r", [0.0, 2.0], slope=1e36, intercept=0.0)
    # stored values are (0 - 0) / 1e36 = 0: write a non-zero pixel so the rescale overflows
    for p in sorted(src.iterdir()):
        import pydicom

        ds = pydicom.dcmread(p)
        ds.PixelData = np.full((8, 8), 1000, "<i2").tobytes()
        ds.save_as(p)
    _refused(tmp_path, _render(src), "s0.dcm: RescaleSlope 1e+36 and RescaleIntercept 0 take pixels past float32")


@pytest.mark.parametrize("command", ["render", "carm"])
def test_affine_of_3e38_mm_gives_the_range_the_right_way_up(tmp_path, command):
    src = _nifti(tmp_path / "huge.nii.gz", affine=np.diag([3e38, 3e38, 3e38, 1.0]))
    line = _refused(
        tmp_path,
        [command, str(src), "-o", "out/a.png"],
        "huge.nii.gz: the NIfTI voxel size 3e+38 mm along axis i",
        "must be in [1e-06, 1000] mm",
    )
    assert "[3e+35" not in line


def test_sweep_step_of_1e_300_prints_a_short_number(tmp_path):
    line = _refused(
        tmp_path,
        ["sweep", "phantom:8", "-o", "out/s", "--x", "0", "10", "1e-300", "--y", "0", "0", "1"],
        "--x 0 10 1e-300 gives 1e+301 angles, more than 100000",
    )
    assert len(line) < 200


def test_sweep_grid_of_too_many_views_is_refused(tmp_path):
    # 100000 x 100000 angles would be 1e10 file names before the first view
    _refused(
        tmp_path,
        ["sweep", "phantom:8", "-o", "out/s", "--x", "0", "99999", "1", "--y", "0", "99999", "1"],
        "give 100000 x 100000 = 10000000000 views, more than 1000000",
    )


def test_sweep_block_is_sized_before_rendering(tmp_path):
    # 10000 views per block of 256 x 256 float32 images, on the device and on the host: about 4.9 GiB
    line = _refused(
        tmp_path,
        ["sweep", "phantom:8", "-o", "out/s", "--x", "0", "9999", "1", "--y", "0", "0", "1"]
        + ["--detector", "256", "256", "--block", "10000"],
        "--block 10000 views of 256 rows x 256 columns needs about 4.9 GiB, more than the limit of 1.0 GiB",
    )
    assert "a smaller --block" in line


def test_render_angles_past_the_bound_are_refused(tmp_path):
    _refused(
        tmp_path,
        ["render", "phantom:8", "-o", "out/a.png", "--angles", "1e308", "0"],
        "--angles 1e+308 0: angles must be finite and at most 1e+06 degrees",
    )


# ---------------------------------------------------------------------------------------------------------------
# 7. accepted silently before: non-finite geometry, non-numeric dtypes, a geometry's defaults
# ---------------------------------------------------------------------------------------------------------------
def _patched_nifti(path: Path, **fields) -> Path:
    """An uncompressed 8 x 8 x 4 NIfTI whose header fields are then overwritten in the file (nibabel's writer
    would recompute them from the image's affine)."""
    nib.save(nib.Nifti1Image(np.zeros((8, 8, 4), np.int16), np.eye(4)), str(path))
    raw = bytearray(path.read_bytes())
    hdr = np.frombuffer(bytes(raw[:348]), dtype=nib.nifti1.header_dtype).copy()
    for k, v in fields.items():
        hdr[k] = v
    raw[:348] = hdr.tobytes()
    path.write_bytes(bytes(raw))
    return path


def test_nifti_inf_affine_is_refused(tmp_path):
    src = _patched_nifti(tmp_path / "inf.nii", qform_code=0, sform_code=1, srow_x=[np.inf, 0, 0, 0])
    assert not np.isfinite(nib.load(str(src)).affine).all()  # the crafted file does carry the inf
    _refused(tmp_path, _render(src, "--view", "ap"), "inf.nii: the NIfTI affine holds NaN/inf", "[inf, 0, 0, 0,")


def test_nifti_inf_pixdim_is_refused(tmp_path):
    # qform and sform unset: nibabel builds the affine from pixdim
    src = _patched_nifti(tmp_path / "pix.nii", qform_code=0, sform_code=0, pixdim=[1, np.inf, 1, 1, 1, 0, 0, 0])
    _refused(tmp_path, _render(src, "--view", "ap"), "pix.nii: the NIfTI affine holds NaN/inf")


def test_complex_nifti_is_refused(tmp_path):
    src = _nifti(tmp_path / "c.nii.gz", shape=(8, 8, 4), dtype=np.complex64)
    _refused(tmp_path, _render(src), "c.nii.gz: NIfTI data type complex64 is not a CT volume")


def test_timedelta_npy_is_refused(tmp_path):
    np.save(tmp_path / "t.npy", np.zeros((4, 8, 8), dtype="timedelta64[s]"))
    _refused(tmp_path, _render(tmp_path / "t.npy"), "t.npy: dtype timedelta64[s] is not a volume")


def test_geometry_without_sid_prints_the_defaults_it_took(tmp_path, capsys):
    from synxray.carm.geometry import Geometry
    from synxray.cli import main

    g = tmp_path / "g.json"
    g.write_text(json.dumps({"detector_shape": [8, 8], "pixel_pitch": [2.0, 2.0], "sdd": 1000.0}))
    notes = []
    assert Geometry.load(g, report=notes.append).sid == 750.0
    assert len(notes) == 1 and "does not state sid, primary" in notes[0] and "sid 750" in notes[0]
    assert "isocenter the volume centre" in notes[0] and "sdd" not in notes[0].split("took")[0]
    full = tmp_path / "full.json"
    Geometry.load(g).save(full)
    Geometry.load(full, report=notes.append)
    assert len(notes) == 1  # a file stating every field gets no note

    out = tmp_path / "x.png"
    assert main(["render", "phantom:8", "--geometry", str(g), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"synxray: note: {g} does not state sid" in err and "Traceback" not in err
    assert out.exists()


@pytest.mark.parametrize("shape", [(6, 5, 4), (6, 256, 256)], ids=["blocked", "slice-loop"])
def test_interpolation_matches_a_per_slice_reference(shape):
    # both paths (blocks of small slices, one large slice at a time) against the plain formula a + f (b - a),
    # slice by slice in float32, exactly a and b at f = 0 and 1
    from synxray.ct.load import _interp_slices

    rng = np.random.default_rng(3)
    data = (rng.random(shape) * 3000 - 1000).astype(np.float32)
    u = np.concatenate([np.arange(0, 5.01, 0.3), [5.0, 0.0, 4.999]])
    got = _interp_slices(data, u)
    for m, t in enumerate(u):
        i0 = min(int(np.floor(t)), 4)
        f = np.float32(t - i0)
        want = data[i0] if f == 0 else (data[i0 + 1] if f == 1 else (data[i0 + 1] - data[i0]) * f + data[i0])
        np.testing.assert_array_equal(got[m], want)
