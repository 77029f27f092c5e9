"""Hand-built CT files for the input tests: DICOM slices with pydicom, known values and geometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

AXIAL = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)  # rows run toward patient left, columns toward posterior


def ct_slice(
    hu,
    *,
    position,
    orientation=AXIAL,
    pixel_spacing=(0.5, 0.75),
    series_uid="1.2.826.0.1.3680043.10.1",
    instance=1,
    slope=1.0,
    intercept=-1024.0,
    thickness=None,
    geometry=True,
) -> Dataset:
    """One CT Image Storage slice whose stored values are ``(hu - intercept) / slope``."""
    hu = np.asarray(hu, dtype=np.float64)
    stored = np.rint((hu - intercept) / slope)
    assert np.allclose(stored * slope + intercept, hu), "HU not representable with this rescale"
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = CTImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "CT"
    ds.StudyInstanceUID = "1.2.826.0.1.3680043.10.0"
    ds.SeriesInstanceUID = series_uid
    ds.SeriesDescription = "synthetic"
    ds.InstanceNumber = instance
    ds.Rows, ds.Columns = hu.shape
    ds.BitsAllocated, ds.BitsStored, ds.HighBit = 16, 16, 15
    ds.PixelRepresentation = 1
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.PixelSpacing = [float(v) for v in pixel_spacing]
    if geometry:
        ds.ImagePositionPatient = [float(v) for v in position]
        ds.ImageOrientationPatient = [float(v) for v in orientation]
    if thickness is not None:
        ds.SliceThickness = float(thickness)
    ds.RescaleSlope = slope
    ds.RescaleIntercept = intercept
    ds.PixelData = stored.astype("<i2").tobytes()
    return ds


def write(ds: Dataset, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ds.save_as(path, enforce_file_format=True)
    return path


def write_series(folder, hu, *, z0=10.0, dz=3.0, order=None, names=None, **kw) -> list:
    """Write ``hu[n, h, w]`` as an axial series, slice i at z = z0 + i * dz.

    ``order`` permutes the files written (and their InstanceNumber is the
    reverse of the true order), so neither file names nor InstanceNumber
    give the slice order; only ImagePositionPatient does.
    """
    folder = Path(folder)
    n = len(hu)
    order = list(range(n)) if order is None else list(order)
    paths = []
    for f, i in enumerate(order):
        name = names[f] if names else f"img{f:03d}.dcm"
        ds = ct_slice(hu[i], position=(-20.0, -30.0, z0 + i * dz), instance=n - i, **kw)
        paths.append(write(ds, folder / name))
    return paths
