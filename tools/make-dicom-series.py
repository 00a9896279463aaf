#!/usr/bin/env python3
"""Writes the small DICOM test files under tests/data/dicom with pydicom.

- `ct_series/`: a CT series of 6 single-frame slices, 24 x 20 pixels, int16 stored values
  with RescaleSlope 1 and RescaleIntercept -1024, PixelSpacing 0.7 (rows) x 0.8 (columns),
  slices 2.5 apart along an oblique slice normal (the column direction is tilted 20 degrees
  about x). File names are shuffled so that reading in name order would be wrong; one extra
  non-DICOM file (`README.txt`) must be ignored.
- `broken/gap/`: 4 slices with the third missing (positions 0, 2, 6, 8).
- `broken/mixed_orientation/`: 3 slices, the last with another ImageOrientationPatient.
- `broken/two_series/`: 2 + 2 slices from two SeriesInstanceUIDs (choose with --series-uid).
- `broken/jpeg2000.dcm`: one slice whose transfer syntax is JPEG 2000 with a fragment that
  is not a JPEG 2000 code stream, to check the message that names the syntax.

Voxel values are a fixed function of the voxel index and all UIDs are fixed, so every run
writes the same bytes.

Usage (from the repository root; needs `pip install pydicom numpy`):

    python3 tools/make-dicom-series.py
"""

import math
import os
import shutil

import numpy as np
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.encaps import encapsulate
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, JPEG2000Lossless

ROOT = os.path.join(os.path.dirname(__file__), "..", "tests", "data", "dicom")
BASE = "1.2.826.0.1.3680043.8.498.7311"  # fixed UID root for these synthetic files


def slice_ds(series, index, position, orientation, pixels, spacing=(0.7, 0.8)):
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = f"{BASE}.{series}.{index + 1}"
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = CTImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "CT"
    ds.PatientName = "Synthetic^Phantom"
    ds.PatientID = "voxmix-test"
    ds.StudyInstanceUID = f"{BASE}.1"
    ds.SeriesInstanceUID = f"{BASE}.{series}"
    ds.SeriesNumber = series
    ds.InstanceNumber = index + 1
    ds.ImagePositionPatient = [f"{x:.6f}" for x in position]
    ds.ImageOrientationPatient = [f"{x:.6f}" for x in orientation]
    ds.PixelSpacing = [f"{spacing[0]}", f"{spacing[1]}"]
    ds.SliceThickness = "2.5"
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 16
    ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 1
    ds.RescaleIntercept = "-1024"
    ds.RescaleSlope = "1"
    ds.RescaleType = "HU"
    ds.PixelData = pixels.astype("<i2").tobytes()
    return ds


def save(ds, path):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    ds.save_as(path, enforce_file_format=True)


def phantom(rows, cols, k):
    """A ball of 'soft tissue' in 'air' with a bright rim, stored values (before rescale)."""
    y, x = np.mgrid[0:rows, 0:cols]
    r = np.hypot((x - cols / 2 + 0.5) / (cols / 2), (y - rows / 2 + 0.5) / (rows / 2))
    v = np.where(r < 0.8, 1024 + 40 + 7 * k, 24)
    v = np.where((r > 0.6) & (r < 0.8), 1024 + 700, v)
    return (v + (x * 3 + y * 5 + k * 11) % 17).astype(np.int16)


def oblique(theta_deg):
    t = math.radians(theta_deg)
    row = (1.0, 0.0, 0.0)
    col = (0.0, math.cos(t), -math.sin(t))
    normal = (0.0, math.sin(t), math.cos(t))  # row x col
    return row + col, normal


def main():
    for sub in ("ct_series", "broken"):
        if os.path.isdir(os.path.join(ROOT, sub)):
            shutil.rmtree(os.path.join(ROOT, sub))
    # The CT series.
    orient, n = oblique(20.0)
    origin = np.array([-10.0, -8.0, 30.0])
    order = [3, 0, 5, 1, 4, 2]  # file names do not follow slice order
    for name_index, k in enumerate(order):
        pos = origin + 2.5 * k * np.array(n)
        ds = slice_ds(2, k, pos, orient, phantom(20, 24, k))
        save(ds, os.path.join(ROOT, "ct_series", f"IM{name_index:04d}.dcm"))
    with open(os.path.join(ROOT, "ct_series", "README.txt"), "w") as f:
        f.write("Not DICOM: readers must skip this file.\n")
    axial = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    # A gap: the slice at z = 4 is missing.
    for i, z in enumerate([0.0, 2.0, 6.0, 8.0]):
        save(slice_ds(3, i, (0, 0, z), axial, phantom(8, 8, i)), os.path.join(ROOT, "broken", "gap", f"s{i}.dcm"))
    # Mixed orientations.
    for i in range(3):
        o = axial if i < 2 else oblique(30.0)[0]
        save(slice_ds(4, i, (0, 0, 2.0 * i), o, phantom(8, 8, i)), os.path.join(ROOT, "broken", "mixed_orientation", f"s{i}.dcm"))
    # Two series in one folder.
    for s in (5, 6):
        for i in range(2):
            save(slice_ds(s, i, (0, 0, 2.0 * i), axial, phantom(8, 8, i)), os.path.join(ROOT, "broken", "two_series", f"s{s}_{i}.dcm"))
    # A transfer syntax voxmix cannot decode (the fragment is not a JPEG 2000 stream).
    ds = slice_ds(7, 0, (0, 0, 0), axial, phantom(8, 8, 0))
    ds.file_meta.TransferSyntaxUID = JPEG2000Lossless
    ds.PixelData = encapsulate([b"\xff\x4f\xff\x51" + bytes(60)])
    ds["PixelData"].VR = "OB"
    save(ds, os.path.join(ROOT, "broken", "jpeg2000.dcm"))
    print(f"wrote {os.path.normpath(ROOT)}")


if __name__ == "__main__":
    main()
