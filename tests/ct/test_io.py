"""CT input: hand-built DICOM series, NIfTI, .npy and slice folders with known values."""

import time

import nibabel as nib
import numpy as np
import pydicom
import pytest
from PIL import Image

import synxray
from synxray._shared.images import save_image
from synxray.ct.load import load_ct, phantom_volume
from tests.ct.ct_factory import ct_slice, write, write_series

RNG = np.random.default_rng(7)


def window_ref(hu, lo=-1000.0, hi=1000.0):
    """SPEC 1 closed form, written out here: g = clip(round((HU - lo) * 255 / (hi - lo)), 0, 255)."""
    return np.clip(np.rint((np.asarray(hu, np.float64) - lo) * 255.0 / (hi - lo)), 0, 255).astype(np.uint8)


def hu_volume(n=5, h=6, w=8):
    """Integer HU, each slice offset by its index so a wrong order shows."""
    base = RNG.integers(-1000, 1500, size=(n, h, w)).astype(np.float64)
    return base + 1000.0 * np.arange(n)[:, None, None] / n


# ---------------------------------------------------------------------------
# DICOM
# ---------------------------------------------------------------------------
def test_dicom_sorted_by_position_not_name_or_instance(tmp_path):
    hu = np.rint(hu_volume())
    write_series(tmp_path, hu, order=[3, 0, 4, 1, 2], z0=10.0, dz=3.0)
    vol = load_ct(tmp_path, resample=None)
    np.testing.assert_array_equal(vol.hu, hu.astype(np.float32))
    np.testing.assert_array_equal(vol.gray, window_ref(hu))
    assert vol.spacing == (3.0, 0.5, 0.75)  # (slice gap, PixelSpacing row, PixelSpacing column)
    assert vol.meta["sorted_by"] == "ImagePositionPatient"
    assert vol.meta["slice_positions_mm"] == [10.0, 13.0, 16.0, 19.0, 22.0]
    assert vol.axes == ("S", "P", "L")
    assert vol.gray.dtype == np.uint8 and vol.hu.dtype == np.float32


def test_dicom_rescale_slope_and_intercept_per_slice(tmp_path):
    hu = np.rint(hu_volume(3, 4, 4)) * 2.0  # even, so slope 2 represents it
    for i, (slope, icpt) in enumerate([(1.0, -1024.0), (2.0, -2048.0), (0.5, 0.0)]):
        write(ct_slice(hu[i], position=(0, 0, 2.0 * i), slope=slope, intercept=icpt), tmp_path / f"s{i}.dcm")
    vol = load_ct(tmp_path, resample=None)
    np.testing.assert_array_equal(vol.hu, hu.astype(np.float32))
    # the stored numbers really differ from HU: the rescale was applied
    raw = pydicom.dcmread(tmp_path / "s1.dcm").pixel_array
    np.testing.assert_array_equal(raw * 2.0 - 2048.0, hu[1])
    assert not np.array_equal(raw, hu[1])


def test_dicom_instance_number_fallback(tmp_path):
    hu = np.rint(hu_volume(4, 3, 5))
    for f, i in enumerate([2, 0, 3, 1]):
        ds = ct_slice(hu[i], position=None, geometry=False, instance=i + 1, thickness=1.25)
        write(ds, tmp_path / f"f{f}.dcm")
    vol = load_ct(tmp_path, resample=None)
    np.testing.assert_array_equal(vol.hu, hu.astype(np.float32))
    assert vol.meta["sorted_by"] == "InstanceNumber"
    assert vol.spacing == (1.25, 0.5, 0.75)
    assert vol.axes is None
    with pytest.raises(ValueError, match="patient orientation"):
        load_ct(tmp_path, view="ap")


def test_dicom_sagittal_normal_and_lateral_view(tmp_path):
    # rows toward posterior, columns toward inferior: normal = (0,1,0) x (0,0,-1) = (-1, 0, 0), toward the right
    iop = (0.0, 1.0, 0.0, 0.0, 0.0, -1.0)
    hu = np.rint(hu_volume(3, 4, 5))
    xs = [5.0, 7.0, 9.0]  # patient x (toward the left) of slice i
    for f, i in enumerate([1, 2, 0]):
        write(ct_slice(hu[i], position=(xs[i], -10.0, 50.0), orientation=iop), tmp_path / f"x{f}.dcm")
    vol = load_ct(tmp_path, resample=None)
    # ascending along the normal means descending x: slices 2, 1, 0
    np.testing.assert_array_equal(vol.hu, hu[::-1].astype(np.float32))
    assert vol.axes == ("R", "I", "P")
    lat = load_ct(tmp_path, resample=None, view="lateral")  # (L, I, P): x ascending again
    np.testing.assert_array_equal(lat.hu, hu.astype(np.float32))
    assert lat.spacing == (2.0, 0.5, 0.75)


# marker at slice 1 of 4 (z up), row 1 of 5 (toward posterior), column 5 of 7 (toward left)
MARKER_EXPECTED = {
    # view: (shape, marker index, spacing) worked out by hand from the view table in synxray.ct
    "slice": ((4, 5, 7), (1, 1, 5), (3.0, 0.5, 0.75)),
    "ap": ((5, 4, 7), (3, 2, 5), (0.5, 3.0, 0.75)),  # (A, I, L): 4-1, 3-1, 5
    "pa": ((5, 4, 7), (1, 2, 1), (0.5, 3.0, 0.75)),  # (P, I, R): 1, 3-1, 6-5
    "lateral": ((7, 4, 5), (5, 2, 1), (0.75, 3.0, 0.5)),  # (L, I, P)
    "axial": ((4, 5, 7), (2, 1, 5), (3.0, 0.5, 0.75)),  # (I, P, L)
}


@pytest.mark.parametrize("view", list(MARKER_EXPECTED))
def test_dicom_views_put_a_marker_where_the_patient_has_it(tmp_path, view):
    hu = np.full((4, 5, 7), -1000.0)
    hu[1, 1, 5] = 1000.0
    write_series(tmp_path, hu, order=[2, 3, 0, 1], dz=3.0)
    vol = load_ct(tmp_path, resample=None, view=view)
    shape, idx, spacing = MARKER_EXPECTED[view]
    assert vol.shape == shape and vol.spacing == spacing
    assert np.argwhere(vol.hu == 1000.0).tolist() == [list(idx)]
    assert vol.gray[idx] == 255 and int(vol.gray.sum()) == 255


def test_views_are_proper_rotations_so_renders_match_at_opposite_angles(tmp_path):
    # ap and pa see the same mean along the rays, mirrored left-right
    hu = np.rint(hu_volume(4, 6, 6))
    write_series(tmp_path, hu)
    ap = load_ct(tmp_path, resample=None, view="ap")
    pa = load_ct(tmp_path, resample=None, view="pa")
    np.testing.assert_array_equal(pa.gray, ap.gray[::-1, :, ::-1])
    ia = synxray.render(ap, backend="numba").numpy()
    ip = synxray.render(pa, backend="numba").numpy()
    np.testing.assert_allclose(ip, ia[:, ::-1], rtol=1e-6)


def test_dicom_rle_compressed_series_decodes(tmp_path):
    from pydicom.uid import RLELossless

    hu = np.rint(hu_volume(3, 8, 8))
    for i in range(3):
        ds = ct_slice(hu[i], position=(0, 0, float(i)))
        ds.compress(RLELossless)
        write(ds, tmp_path / f"r{i}.dcm")
    assert pydicom.dcmread(tmp_path / "r0.dcm").file_meta.TransferSyntaxUID == RLELossless
    np.testing.assert_array_equal(load_ct(tmp_path, resample=None).hu, hu.astype(np.float32))


def test_dicom_missing_decoder_names_the_package(tmp_path):
    from pydicom.encaps import encapsulate
    from pydicom.pixels import get_decoder
    from pydicom.uid import JPEGLSLossless

    if get_decoder(JPEGLSLossless).is_available:
        pytest.skip("a JPEG-LS decoder is installed here; the missing-decoder message cannot be provoked")
    for i in range(2):
        ds = ct_slice(np.zeros((4, 4)), position=(0, 0, float(i)))
        ds.file_meta.TransferSyntaxUID = JPEGLSLossless
        ds.PixelData = encapsulate([b"\xff\xd8" + b"\x00" * 30])
        ds["PixelData"].VR = "OB"
        write(ds, tmp_path / f"j{i}.dcm")
    with pytest.raises(ValueError, match=r"JPEG-LS.*no decoder.*(pylibjpeg|pyjpegls)") as e:
        load_ct(tmp_path)
    assert "\n" not in str(e.value)


def test_dicom_two_series_listed_and_picked(tmp_path):
    a, b = np.rint(hu_volume(3, 4, 4)), np.rint(hu_volume(2, 4, 4))
    write_series(tmp_path, a, series_uid="1.2.3.100", names=["a0.dcm", "a1.dcm", "a2.dcm"])
    write_series(tmp_path, b, series_uid="1.2.3.200", names=["b0.dcm", "b1.dcm"])
    with pytest.raises(
        ValueError, match=r"2 DICOM series: 1\.2\.3\.100 \(3 files.*1\.2\.3\.200 \(2 files.*series="
    ) as e:
        load_ct(tmp_path)
    assert "\n" not in str(e.value)
    np.testing.assert_array_equal(load_ct(tmp_path, series="1.2.3.200", resample=None).hu, b.astype(np.float32))
    with pytest.raises(ValueError, match="series 9.9 is not in"):
        load_ct(tmp_path, series="9.9")


def test_dicom_folder_ignores_other_files(tmp_path):
    hu = np.rint(hu_volume(3, 4, 4))
    write_series(tmp_path, hu)
    (tmp_path / "notes.xml").write_text("<xml/>")
    vol = load_ct(tmp_path, resample=None)
    np.testing.assert_array_equal(vol.hu, hu.astype(np.float32))
    assert vol.meta["skipped_files"] == ["notes.xml"]


@pytest.mark.parametrize(
    "case, match",
    [
        ("empty", "empty folder"),
        ("nested", r"holds only folders \(series1\)"),
        ("not_dicom", "no DICOM image files"),
        ("single_slice", "single image"),
        ("single_file", "single DICOM image"),
        ("truncated", r"img001\.dcm.*truncated or corrupt"),
        ("truncated_header", r"img001\.dcm.*(truncated|not a readable)"),
        ("unequal", r"unequal slice sizes.*4 rows x 4 columns.*5 rows x 4 columns"),
        ("duplicate", "same slice position"),
        ("nan_npy", "NaN"),
        ("npy_2d", "3-D"),
        ("one_png", "single slice image"),
        ("uneven_gaps", "slice gaps vary"),
    ],
)
def test_bad_input_raises_one_line_value_error(tmp_path, case, match):
    hu = np.rint(hu_volume(3, 4, 4))
    path = tmp_path / "in"
    if case == "empty":
        path.mkdir()
    elif case == "nested":
        write_series(path / "series1", hu)
    elif case == "not_dicom":
        path.mkdir()
        (path / "a.txt").write_text("hello " * 100)
        (path / "b.bin").write_bytes(bytes(range(256)) * 4)
    elif case == "single_slice":
        write_series(path, hu[:1])
    elif case == "single_file":
        path = write_series(tmp_path / "s", hu[:2])[0]
    elif case in ("truncated", "truncated_header"):
        files = write_series(path, hu)
        data = files[1].read_bytes()
        files[1].write_bytes(data[: len(data) - 10] if case == "truncated" else data[:100])
    elif case == "unequal":
        write_series(path, hu)
        write(ct_slice(np.zeros((5, 4)), position=(0, 0, 99.0)), path / "odd.dcm")
    elif case == "duplicate":
        write_series(path, hu)
        write(ct_slice(hu[0], position=(-20.0, -30.0, 10.0)), path / "again.dcm")
    elif case == "nan_npy":
        a = hu.copy()
        a[1, 2, 3] = np.nan
        path = tmp_path / "v.npy"
        np.save(path, a)
    elif case == "npy_2d":
        path = tmp_path / "v.npy"
        np.save(path, hu[0])
    elif case == "one_png":
        path = tmp_path / "s.png"
        Image.fromarray(np.zeros((4, 4), np.uint8)).save(path)
    elif case == "uneven_gaps":
        for i, z in enumerate([0.0, 1.0, 3.0]):
            write(ct_slice(hu[i], position=(0, 0, z)), path / f"u{i}.dcm")
        with pytest.raises(ValueError, match="insertion count is ambiguous"):
            load_ct(path, insert=1)
    with pytest.raises(ValueError, match=match) as e:
        load_ct(path, resample=None)
    assert "\n" not in str(e.value)


def test_missing_path_raises_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist; pass a DICOM") as e:
        load_ct(tmp_path / "nope")
    assert "\n" not in str(e.value) and "[Errno" not in str(e.value)
    with pytest.raises(FileNotFoundError):
        load_ct("/nonexistent")


def test_load_ct_phantom_spec_and_resample_none():
    # the CLI's INPUT forms work in the library too
    v = load_ct("phantom:24", view="ap")
    ref = phantom_volume(24, view="ap")
    np.testing.assert_array_equal(v.gray, ref.gray)
    assert v.spacing == ref.spacing == (1.0, 1.0, 1.0)
    assert load_ct("phantom").shape == (256, 256, 256)
    for bad, match in (
        ("phantom:abc", "phantom size must be an integer"),
        ("phantom:1", "out of range"),
        ("phantom:", "must be an integer"),
    ):
        with pytest.raises(ValueError, match=match) as e:
            load_ct(bad)
        assert "does not exist" not in str(e.value)
    with pytest.raises(ValueError, match="drop the insert/series/spacing"):
        load_ct("phantom:8", spacing=(2, 1, 1))


def test_resample_none_string_equals_none(tmp_path):
    for i, z in enumerate([0.0, 2.0, 4.0]):
        write(
            ct_slice(np.full((3, 3), 100.0 * i), position=(0, 0, z), pixel_spacing=(1.0, 1.0)), tmp_path / f"u{i}.dcm"
        )
    a, b = load_ct(tmp_path, resample="none"), load_ct(tmp_path, resample=None)
    assert a.shape == b.shape == (3, 3, 3) and a.spacing == (2.0, 1.0, 1.0)
    np.testing.assert_array_equal(a.gray, b.gray)
    assert load_ct(tmp_path).shape == (5, 3, 3)  # the default still interpolates


def test_phantom_spec_and_head_phantom_give_the_same_carm_image():
    from synxray.carm.geometry import Geometry

    g = Geometry(detector_shape=(20, 20), pixel_pitch=(2.0, 2.0), sid=300.0, sdd=500.0).with_pose(25.0, 10.0)
    a = synxray.render_carm(synxray.head_phantom(16), g, model="lut").image
    b = synxray.render_carm(phantom_volume(16), g, model="lut").image
    assert np.asarray(a).std() > 0
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_gray_range_message_names_a_function_that_exists():
    import importlib
    import re

    with pytest.raises(ValueError) as e:
        synxray.Projector(np.full((2, 2, 2), 300.0))
    name = re.search(r"\((?:e\.g\. from )?(synxray[\w.]*hu_to_gray)\)", str(e.value)).group(1)
    mod, _, attr = name.rpartition(".")
    assert callable(getattr(importlib.import_module(mod), attr))
    with pytest.raises(TypeError) as e:
        synxray.Projector(np.zeros((2, 2, 2), dtype=bool))
    name = re.search(r"(synxray[\w.]*hu_to_gray)", str(e.value)).group(1)
    mod, _, attr = name.rpartition(".")
    assert callable(getattr(importlib.import_module(mod), attr))


def test_uneven_gaps_interpolate_on_the_positions(tmp_path):
    # z = 0, 1, 3 mm with HU linear in z (10 HU/mm): isotropic 1 mm gives z = 0, 1, 2, 3
    for i, z in enumerate([0.0, 1.0, 3.0]):
        write(ct_slice(np.full((3, 3), 10.0 * z), position=(0, 0, z), pixel_spacing=(1.0, 1.0)), tmp_path / f"u{i}.dcm")
    vol = load_ct(tmp_path)
    assert vol.shape == (4, 3, 3) and vol.spacing == (1.0, 1.0, 1.0)
    np.testing.assert_array_equal(vol.hu[:, 0, 0], [0.0, 10.0, 20.0, 30.0])


def test_option_errors():
    with pytest.raises(ValueError, match="unknown view"):
        load_ct("x", view="top")
    with pytest.raises(ValueError, match="resample"):
        load_ct("x", resample="cubic")
    with pytest.raises(ValueError, match="insert"):
        load_ct("x", insert=-1)
    with pytest.raises(ValueError, match="window"):
        load_ct("x", window=(100, -100))
    with pytest.raises(ValueError, match="spacing"):
        load_ct("x", spacing=(1, 0, 1))


# ---------------------------------------------------------------------------
# slice interpolation (SPEC 3), closed forms
# ---------------------------------------------------------------------------
def test_isotropic_interpolation_closed_form(tmp_path):
    # slices 0, 100, 200 HU at 2.5 mm, 1 mm in-plane: z = 0..5 mm gives 40 HU per mm
    a = np.stack([np.full((2, 3), v, np.float32) for v in (0.0, 100.0, 200.0)])
    np.save(tmp_path / "v.npy", a)
    vol = load_ct(tmp_path / "v.npy", spacing=(2.5, 1.0, 1.0))
    assert vol.shape == (6, 2, 3) and vol.spacing == (1.0, 1.0, 1.0)
    np.testing.assert_allclose(vol.hu[:, 0, 0], [0, 40, 80, 120, 160, 200], rtol=0, atol=1e-4)
    np.testing.assert_array_equal(vol.gray, window_ref(vol.hu))


def test_isotropic_drops_the_last_partial_step(tmp_path):
    # 3 slices 2.5 mm apart (5 mm) at 0.7 mm in-plane: floor(5 / 0.7) + 1 = 8 slices at 0.7 mm
    a = np.stack([np.full((2, 2), v, np.float32) for v in (0.0, 250.0, 500.0)])
    np.save(tmp_path / "v.npy", a)
    vol = load_ct(tmp_path / "v.npy", spacing=(2.5, 0.7, 0.8))
    assert vol.shape == (8, 2, 2) and vol.spacing == (0.7, 0.7, 0.8)
    np.testing.assert_allclose(vol.hu[:, 0, 0], 100.0 * 0.7 * np.arange(8), atol=1e-3)


@pytest.mark.parametrize("k", [0, 1, 3])
def test_insertion_count(tmp_path, k):
    a = np.stack([np.full((2, 2), v, np.float32) for v in (0.0, 120.0, -120.0)])
    np.save(tmp_path / "v.npy", a)
    vol = load_ct(tmp_path / "v.npy", insert=k, spacing=(2.0, 1.0, 1.0))
    n = (3 - 1) * (k + 1) + 1
    assert vol.shape == (n, 2, 2)
    assert vol.spacing == (2.0 / (k + 1), 1.0, 1.0)
    expected = np.interp(np.arange(n) / (k + 1), [0, 1, 2], [0.0, 120.0, -120.0])
    np.testing.assert_allclose(vol.hu[:, 1, 1], expected, atol=1e-4)
    np.testing.assert_array_equal(vol.hu[:: k + 1], a)  # originals kept exactly


def test_png_slices_natural_order_and_gray_interpolation(tmp_path):
    for name, v in [("s10.png", 250), ("s2.png", 0), ("s9.png", 100)]:  # natural order: s2, s9, s10
        Image.fromarray(np.full((3, 4), v, np.uint8)).save(tmp_path / name)
    vol = load_ct(tmp_path, resample=None)
    assert vol.hu is None and vol.meta["files"] == ["s2.png", "s9.png", "s10.png"]
    np.testing.assert_array_equal(vol.gray[:, 0, 0], [0, 100, 250])
    ins = load_ct(tmp_path, insert=1)
    # 0, 50, 100, 175, 250: gray interpolated and rounded half to even
    np.testing.assert_array_equal(ins.gray[:, 2, 3], [0, 50, 100, 175, 250])
    with pytest.raises(ValueError, match="patient orientation"):
        load_ct(tmp_path, view="ap")


def test_slices_reject_16_bit_and_colour(tmp_path):
    Image.fromarray(np.zeros((3, 3), np.uint8)).save(tmp_path / "a.png")
    Image.fromarray(np.full((3, 3), 1000, np.uint16)).save(tmp_path / "b.png")
    with pytest.raises(ValueError, match="8-bit gray"):
        load_ct(tmp_path)
    (tmp_path / "b.png").unlink()
    rgb = np.zeros((3, 3, 3), np.uint8)
    rgb[..., 0] = 200
    Image.fromarray(rgb).save(tmp_path / "b.png")
    with pytest.raises(ValueError, match="colour"):
        load_ct(tmp_path)


def test_npy_gray_and_hu(tmp_path):
    g = RNG.integers(0, 256, size=(3, 4, 5)).astype(np.uint8)
    np.save(tmp_path / "g.npy", g)
    vol = load_ct(tmp_path / "g.npy")
    np.testing.assert_array_equal(vol.gray, g)
    assert vol.hu is None and vol.spacing == (1.0, 1.0, 1.0)
    h = RNG.integers(-1200, 3000, size=(3, 4, 5)).astype(np.int16)
    np.save(tmp_path / "h.npy", h)
    vol = load_ct(tmp_path / "h.npy", window=(-200, 300))
    np.testing.assert_array_equal(vol.gray, window_ref(h, -200, 300))
    np.testing.assert_array_equal(vol.hu, h.astype(np.float32))


# ---------------------------------------------------------------------------
# NIfTI
# ---------------------------------------------------------------------------
# canonical RAS array axis and flip for each view letter
_RAS = {"R": (0, False), "L": (0, True), "A": (1, False), "P": (1, True), "S": (2, False), "I": (2, True)}
_VIEW_LETTERS = {"ap": "AIL", "pa": "PIR", "lateral": "LIP", "axial": "IPL"}


def _reference_view(img, view):
    """The view from nibabel's own canonical (RAS+) reorientation."""
    canon = nib.as_closest_canonical(img)
    c = np.asanyarray(canon.dataobj).astype(np.float32)
    axes = [_RAS[t][0] for t in _VIEW_LETTERS[view]]
    out = np.transpose(c, axes)
    for ax, t in enumerate(_VIEW_LETTERS[view]):
        if _RAS[t][1]:
            out = np.flip(out, ax)
    zooms = canon.header.get_zooms()
    return out, tuple(float(zooms[a]) for a in axes)


AFFINES = {
    # i -> toward posterior 0.8 mm, j -> inferior 1.5 mm, k -> right 0.6 mm
    "permuted_flipped": np.array([[0, 0, 0.6, 10], [-0.8, 0, 0, 20], [0, -1.5, 0, 30], [0, 0, 0, 1.0]]),
    # LAS storage with 2 mm slices (the usual converter output)
    "las": np.diag([-0.7, 0.7, 2.0, 1.0]),
    # 3 degrees oblique about z
    "oblique": np.array(
        [[np.cos(0.05), -np.sin(0.05), 0, 0], [np.sin(0.05), np.cos(0.05), 0, 0], [0, 0, 1.2, 0], [0, 0, 0, 1.0]]
    ),
}


@pytest.mark.parametrize("name", list(AFFINES))
@pytest.mark.parametrize("view", list(_VIEW_LETTERS))
def test_nifti_views_match_nibabel_canonical(tmp_path, name, view):
    data = np.rint(RNG.uniform(-1000, 2000, size=(5, 6, 7))).astype(np.int16)
    img = nib.Nifti1Image(data, AFFINES[name])
    nib.save(img, tmp_path / "v.nii.gz")
    vol = load_ct(tmp_path / "v.nii.gz", resample=None, view=view)
    ref, zooms = _reference_view(nib.load(tmp_path / "v.nii.gz"), view)
    np.testing.assert_array_equal(vol.hu, ref)
    np.testing.assert_allclose(vol.spacing, zooms, rtol=1e-6)
    assert vol.axes == tuple(_VIEW_LETTERS[view])


def test_nifti_marker_voxel_and_slice_view(tmp_path):
    # voxel axes: i toward posterior, j toward inferior, k toward the right
    data = np.full((5, 6, 7), -1000, np.int16)
    data[1, 2, 3] = 1000
    nib.save(nib.Nifti1Image(data, AFFINES["permuted_flipped"]), tmp_path / "m.nii")
    sl = load_ct(tmp_path / "m.nii", resample=None)
    assert sl.shape == (7, 6, 5) and np.argwhere(sl.hu == 1000).tolist() == [[3, 2, 1]]  # (k, j, i)
    assert sl.axes == ("R", "I", "P") and sl.spacing == pytest.approx((0.6, 1.5, 0.8))
    ap = load_ct(tmp_path / "m.nii", resample=None, view="ap")  # (A, I, L)
    assert ap.shape == (5, 6, 7) and np.argwhere(ap.hu == 1000).tolist() == [[5 - 1 - 1, 2, 7 - 1 - 3]]


def test_nifti_scaling_and_4d(tmp_path):
    data = np.arange(2 * 3 * 4, dtype=np.int16).reshape(2, 3, 4)
    img = nib.Nifti1Image(data, np.eye(4))
    img.header.set_slope_inter(2.0, -1000.0)
    nib.save(img, tmp_path / "s.nii")
    vol = load_ct(tmp_path / "s.nii", resample=None)
    np.testing.assert_array_equal(vol.hu, (data.transpose(2, 1, 0) * 2.0 - 1000.0).astype(np.float32))
    nib.save(nib.Nifti1Image(np.zeros((2, 3, 4, 2), np.int16), np.eye(4)), tmp_path / "t.nii")
    with pytest.raises(ValueError, match="3-D CT volume"):
        load_ct(tmp_path / "t.nii")


def test_nifti_truncated(tmp_path):
    nib.save(nib.Nifti1Image(np.zeros((8, 8, 8), np.int16), np.eye(4)), tmp_path / "t.nii.gz")
    b = (tmp_path / "t.nii.gz").read_bytes()
    (tmp_path / "t.nii.gz").write_bytes(b[: len(b) // 2])
    with pytest.raises(ValueError, match="truncated or corrupt"):
        load_ct(tmp_path / "t.nii.gz")


# ---------------------------------------------------------------------------
# phantom, Volume in the projector, output
# ---------------------------------------------------------------------------
def test_phantom_deterministic_fast_and_realistic():
    # CPU seconds (process time), best of 3, so a busy machine does not fail it
    cpu = []
    for _ in range(3):
        t = time.process_time()
        a = synxray.head_phantom(256)
        cpu.append(time.process_time() - t)
    assert min(cpu) < 1.0, f"head_phantom(256) took {min(cpu):.2f} CPU s"
    np.testing.assert_array_equal(a, synxray.head_phantom(256))
    hu = synxray.head_phantom(64, hu=True)
    np.testing.assert_array_equal(synxray.head_phantom(64), window_ref(hu))

    def at(rl, si, ap, n=64):  # voxel nearest to normalised coordinates
        return hu[tuple(int((c + 1) / 2 * n) for c in (rl, si, ap))]

    assert at(-0.99, -0.99, -0.99) == -1000.0  # air corner
    assert at(0.1, -0.12, 0.05) == 5.0  # ventricle CSF
    assert at(0.0, -0.12, -0.45) == 35.0  # brain
    assert at(0.0, -0.12 - 0.61, 0.02) == 1000.0  # outer table of the skull vault (cortical bone)
    assert at(0.0, -0.30, -0.66) == -1000.0  # frontal sinus air
    assert set(np.unique(hu)) <= {-1000.0, 40.0, -90.0, 1000.0, 400.0, 35.0, 5.0, 10.0, 1800.0, 700.0}


def test_phantom_volume_views():
    ph = synxray.head_phantom(24)
    sl = phantom_volume(24)
    np.testing.assert_array_equal(sl.gray, ph)
    assert sl.axes == ("L", "I", "P") and sl.spacing == (1.0, 1.0, 1.0)  # as the bare head_phantom array
    assert phantom_volume(24, fov_mm=240.0).spacing == (10.0, 10.0, 10.0)
    # ap (A, I, L) from (L, I, P): axis 0 = reversed axis 2, axis 1 = axis 1, axis 2 = axis 0
    np.testing.assert_array_equal(phantom_volume(24, view="ap").gray, ph.transpose(2, 1, 0)[::-1])


def test_volume_renders_like_its_gray_array(tmp_path):
    hu = np.rint(hu_volume(4, 6, 6))
    write_series(tmp_path, hu)
    vol = load_ct(tmp_path, resample=None)
    a = synxray.render(vol, angles=(10.0, 5.0), backend="numba").numpy()
    b = synxray.render(window_ref(hu), angles=(10.0, 5.0), backend="numba").numpy()
    np.testing.assert_array_equal(a, b)
    assert "shape=(4, 6, 6)" in repr(vol)


@pytest.mark.parametrize("suffix", [".png", ".tif", ".npy"])
def test_save_image_formats(tmp_path, suffix):
    img = np.array([[-5.0, 0.0, 100.25], [254.9, 255.0, 300.5]], np.float32)
    out = save_image(tmp_path / f"a{suffix}", img)
    inv = save_image(tmp_path / f"b{suffix}", img, invert=True)
    read = np.load if suffix == ".npy" else (lambda p: np.asarray(Image.open(p)))
    a, b = read(out), read(inv)
    if suffix == ".png":
        np.testing.assert_array_equal(a, [[0, 0, 100], [254, 255, 255]])
        np.testing.assert_array_equal(b, [[255, 255, 154], [0, 0, 0]])  # 255 - 100.25 = 154.75 -> 154
        assert a.dtype == np.uint8
    else:
        assert a.dtype == np.float32
        np.testing.assert_array_equal(a, img)
        np.testing.assert_array_equal(b, 255.0 - np.clip(img, 0, 255))
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"a{suffix}", f"b{suffix}"]


def test_save_image_unwritable_leaves_nothing(tmp_path, monkeypatch):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        save_image(tmp_path / "file" / "x.png", np.zeros((2, 2)))
    (tmp_path / "d.png").mkdir()
    with pytest.raises(ValueError, match="existing folder"):
        save_image(tmp_path / "d.png", np.zeros((2, 2)))
    with pytest.raises(ValueError, match="unknown image type"):
        save_image(tmp_path / "x.jpg", np.zeros((2, 2)))

    def failing_save(fh, arr, **kw):  # a write that dies half way
        fh.write(b"\x93NUMPY partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "save", failing_save)
    with pytest.raises(ValueError, match="cannot write .*No space left"):
        save_image(tmp_path / "out.npy", np.zeros((2, 2)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.png", "file"]


def test_large_volume_windowing_equals_hu_to_gray():
    # above 2**25 voxels load_ct windows with a compiled loop; it must equal the NumPy closed form
    from synxray.ct.load import _window_chunked

    hu = RNG.uniform(-1500, 2500, size=(129, 512, 512)).astype(np.float32)
    edges = (np.arange(256) - 0.5) * (2000.0 / 255.0) - 1000.0  # gray rounding boundaries in HU
    hu[0, 0, :256] = edges
    hu[0, 1, :256] = np.nextafter(edges.astype(np.float32), np.float32(np.inf))
    hu[0, 2, :256] = np.nextafter(edges.astype(np.float32), -np.float32(np.inf))
    for window in [(-1000.0, 1000.0), (-160.0, 240.0)]:
        np.testing.assert_array_equal(_window_chunked(hu, window), window_ref(hu, *window))
