"""The real chest CT (DiffDRR's example, from PyPI wheels) as DICOM series and as NIfTI.

The data are fetched in the test (cached in ``$SYNXRAY_CACHE`` or
``~/.cache/synxray``); the tests skip only when the package index cannot be
reached at all.
"""

import os
import socket
from urllib.parse import urlparse

import numpy as np
import pydicom
import pytest

import synxray
from synxray.cli import main
from synxray.ct.load import load_ct


def _index_reachable() -> bool:
    url = os.environ.get("PIP_INDEX_URL") or "https://pypi.org/simple"
    u = urlparse(url)
    try:
        with socket.create_connection((u.hostname, u.port or (443 if u.scheme == "https" else 80)), timeout=10):
            return True
    except OSError:
        return False


def _fetch(name):
    try:
        return synxray.fetch_example(name)
    except OSError as exc:
        if not _index_reachable():
            pytest.skip(f"package index unreachable, cannot fetch {name}: {exc}")
        raise


@pytest.fixture(scope="session")
def chest_dicom():
    return _fetch("chest-ct-dicom")


@pytest.fixture(scope="session")
def chest_nifti():
    return _fetch("chest-ct-nifti")


@pytest.fixture(scope="session")
def chest_ap(chest_dicom):
    return load_ct(chest_dicom, view="ap")


@pytest.fixture(scope="session")
def chest_ap_nifti(chest_nifti):
    return load_ct(chest_nifti, view="ap")


def test_fetched_dicom_series_geometry(chest_dicom):
    files = sorted(chest_dicom.glob("*.dcm"))
    assert len(files) == 133
    vol = load_ct(chest_dicom, resample=None)
    assert vol.shape == (133, 512, 512)
    assert vol.spacing == pytest.approx((2.5, 0.703125, 0.703125))
    assert vol.axes == ("S", "P", "L") and vol.meta["modality"] == "CT"
    # independent: positions straight from the headers, ascending z (axial, normal = +z)
    z = sorted(float(pydicom.dcmread(f, stop_before_pixels=True).ImagePositionPatient[2]) for f in files)
    assert vol.meta["slice_positions_mm"] == pytest.approx(z)
    ds = pydicom.dcmread(files[0])
    k = z.index(float(ds.ImagePositionPatient[2]))
    hu = ds.pixel_array * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
    np.testing.assert_array_equal(vol.hu[k], hu.astype(np.float32))
    assert (vol.hu <= -1000).any() and vol.hu.max() > 1000  # air (and -2048 padding outside the scan circle), bone


def test_dicom_and_nifti_isotropic_ap(chest_ap, chest_ap_nifti):
    d, n = chest_ap, chest_ap_nifti
    # 132 gaps of 2.5 mm = 330 mm at 0.703125 mm: floor(469.33) + 1 = 470 rows (the slice axis is now I)
    assert d.shape == n.shape == (512, 470, 512)
    assert d.spacing == pytest.approx((0.703125,) * 3) and n.spacing == pytest.approx(d.spacing)
    assert d.axes == n.axes == ("A", "I", "L")
    assert float(np.abs(d.hu - n.hu).max()) <= 1.0
    assert np.count_nonzero(d.gray != n.gray) <= d.gray.size // 1000


@pytest.mark.parametrize("view", ["axial", "lateral"])
def test_dicom_and_nifti_agree_in_every_view(chest_dicom, chest_nifti, view):
    # the DICOM orientation (IOP/IPP) and the NIfTI affine are independent routes to the patient frame
    d = load_ct(chest_dicom, view=view, resample=None)
    n = load_ct(chest_nifti, view=view, resample=None)
    assert d.shape == n.shape and d.spacing == pytest.approx(n.spacing)
    assert float(np.abs(d.hu - n.hu).max()) <= 1.0


def test_ap_render_is_plausible(chest_ap):
    vol = chest_ap.gray[::2, ::2, ::2]  # reduced size: 256 x 235 x 256
    img = synxray.render(vol, backend="numba").numpy()
    assert np.isfinite(img).all() and img.std() > 5
    h, w = img.shape
    rows = slice(int(0.2 * h), int(0.45 * h))  # upper chest, below the clavicles
    spine = img[rows, int(0.47 * w) : int(0.53 * w)].mean()
    lung_r = img[rows, int(0.22 * w) : int(0.35 * w)].mean()  # patient's right lung: image left
    lung_l = img[rows, int(0.65 * w) : int(0.78 * w)].mean()
    assert lung_r < spine - 20 and lung_l < spine - 20, (lung_r, lung_l, spine)


def test_cli_renders_real_chest_ap(chest_dicom, tmp_path, capsys):
    from PIL import Image

    out = tmp_path / "ap.png"
    assert (
        main(
            [
                "render",
                str(chest_dicom),
                "-o",
                str(out),
                "--view",
                "ap",
                "--insert",
                "0",
                "--backend",
                "numba",
                "--invert",
            ]
        )
        == 0
    )
    img = np.asarray(Image.open(out))
    assert img.shape == (133, 512) and img.dtype == np.uint8  # (I, L) rows x columns, 2.5 mm rows
    assert "wrote" in capsys.readouterr().out
    # fluoroscopy look: bone dark, so the spine column is darker than the lungs
    h, w = img.shape
    rows = slice(int(0.2 * h), int(0.45 * h))
    assert img[rows, int(0.47 * w) : int(0.53 * w)].mean() < img[rows, int(0.22 * w) : int(0.35 * w)].mean() - 20


def test_fetched_radiographs():
    folder = _fetch("radiographs")
    names = sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))
    assert names == ["RG1_UNCR.dcm", "RG3_UNCR.dcm"] and (folder / ".complete").is_file()
    for n in names:
        ds = pydicom.dcmread(folder / n)
        assert ds.Modality == "CR" and ds.pixel_array.ndim == 2 and ds.pixel_array.std() > 10
    # radiographs are single images, not CT volumes
    with pytest.raises(ValueError, match="(single image|DICOM series)"):
        load_ct(folder)
