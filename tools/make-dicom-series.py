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
- `dynamic/`: a 4D MR series, 3 time steps of 4 single-frame slices of 8 columns x 6 rows,
  uint16 stored values with RescaleSlope 0.5 and RescaleIntercept -100, PixelSpacing 1.25
  (rows) x 1.0 (columns), slices 3 apart. Every slice carries TemporalPositionIdentifier
  (1..3), NumberOfTemporalPositions 3 and TriggerTime (0, 400, 800 ms); file names are
  shuffled across steps and positions.
- `dynamic_acqtime/`: 2 steps of 3 slices like `dynamic/` but with only AcquisitionTime to
  tell the steps apart: each slice has its own time (0.2 s between the slices of a step, the
  steps 2.5 s apart), as a dynamic scan acquires them.
- `dynamic_enhanced.dcm`: the volumes of `dynamic/` as one Enhanced MR object of 12 frames in
  shuffled order; per-frame FrameContentSequence > TemporalPositionIndex and
  FrameAcquisitionDateTime, per-frame PlanePositionSequence, shared orientation, pixel
  measures and rescale.
- `dynamic_enhanced_stacks.dcm`: the same without TemporalPositionIndex: the 4 stack positions
  repeat, and FrameAcquisitionDateTime (0.05 s between the frames of a step, the steps 0.4 s
  apart) orders the frames at each position.
- `broken/dynamic_missing_slice/`: 2 steps of 3 slices with the middle slice of step 2 missing.
- `broken/dynamic_wrong_count/`: 2 steps of 3 slices that say NumberOfTemporalPositions 3.

For the 4D files the script prints, per step, the reference statistics that
tests/suite/dicom_series.rs checks: min, max, sum = sum(v) and wsum = sum(v * ((i mod 1009) + 1))
of the rescaled values over the x-fastest linear index i, slices in position order.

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
from pydicom.sequence import Sequence
from pydicom.uid import (
    CTImageStorage,
    EnhancedMRImageStorage,
    ExplicitVRLittleEndian,
    JPEG2000Lossless,
    MRImageStorage,
)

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


DYN_ROWS, DYN_COLS = 6, 8
DYN_SLOPE, DYN_INTERCEPT = 0.5, -100.0


def dyn_pixels(k, t):
    """Stored uint16 values of slice k at step t: a brighter block in a background, both
    rising with t, plus a small pattern."""
    y, x = np.mgrid[0:DYN_ROWS, 0:DYN_COLS]
    inside = (x >= 2) & (x < 6) & (y >= 1) & (y < 5) & (k >= 1) & (k < 3)
    base = np.where(inside, 1200 + 60 * t, 300 + 20 * t)
    return (base + (x * 7 + y * 5 + k * 3 + t * 11) % 13).astype(np.uint16)


def dyn_slice(series, index, k, t, z, acq_time=None, temporal=True):
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = MRImageStorage
    meta.MediaStorageSOPInstanceUID = f"{BASE}.{series}.{index + 1}"
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = MRImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "MR"
    ds.PatientName = "Synthetic^Phantom"
    ds.PatientID = "voxmix-test"
    ds.StudyInstanceUID = f"{BASE}.1"
    ds.SeriesInstanceUID = f"{BASE}.{series}"
    ds.SeriesNumber = series
    ds.InstanceNumber = index + 1
    ds.ImagePositionPatient = ["-4.000000", "-3.750000", f"{z:.6f}"]
    ds.ImageOrientationPatient = ["1", "0", "0", "0", "1", "0"]
    ds.PixelSpacing = ["1.25", "1.0"]
    ds.SliceThickness = "3"
    if temporal:
        ds.TemporalPositionIdentifier = t + 1
        ds.NumberOfTemporalPositions = 3
        ds.TriggerTime = f"{400 * t}"
    if acq_time is not None:
        ds.AcquisitionTime = acq_time
    ds.Rows, ds.Columns = DYN_ROWS, DYN_COLS
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 16
    ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    ds.RescaleIntercept = f"{DYN_INTERCEPT:g}"
    ds.RescaleSlope = f"{DYN_SLOPE:g}"
    ds.PixelData = dyn_pixels(k, t).astype("<u2").tobytes()
    return ds


def tm(seconds):
    """DICOM TM for `seconds` after 12:00:00."""
    s = 12 * 3600 + seconds
    return f"{int(s // 3600):02d}{int(s % 3600 // 60):02d}{s % 60:09.6f}"


def report_steps(name, steps, slices):
    """Prints the reference statistics of each step (rescaled, x fastest, z in position order)."""
    for t in range(steps):
        v = np.stack([dyn_pixels(k, t) for k in range(slices)]).astype(np.float64)
        v = (v * DYN_SLOPE + DYN_INTERCEPT).ravel()
        w = (np.arange(v.size) % 1009 + 1).astype(np.float64)
        print(f"{name} step {t}: min {float(v.min())!r} max {float(v.max())!r} sum {float(v.sum())!r} wsum {float((v * w).sum())!r}")


def write_dynamic(sub, series, steps, slices, shuffle, skip=(), count=None, acq=False):
    cells = [(t, k) for t in range(steps) for k in range(slices) if (t, k) not in skip]
    rng = np.random.RandomState(series)
    names = rng.permutation(len(cells)) if shuffle else range(len(cells))
    for i, ((t, k), n) in enumerate(zip(cells, names)):
        ds = dyn_slice(series, i, k, t, 3.0 * k + 10.0,
                       acq_time=tm(2.5 * t + 0.2 * k) if acq else None, temporal=not acq)
        if count is not None:
            ds.NumberOfTemporalPositions = count
        save(ds, os.path.join(ROOT, sub, f"MR{n:04d}.dcm"))


def write_enhanced(path, series, steps, slices, index=True):
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = EnhancedMRImageStorage
    meta.MediaStorageSOPInstanceUID = f"{BASE}.{series}.1"
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = EnhancedMRImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "MR"
    ds.PatientName = "Synthetic^Phantom"
    ds.PatientID = "voxmix-test"
    ds.StudyInstanceUID = f"{BASE}.1"
    ds.SeriesInstanceUID = f"{BASE}.{series}"
    ds.SeriesNumber = series
    ds.InstanceNumber = 1
    ds.Rows, ds.Columns = DYN_ROWS, DYN_COLS
    ds.NumberOfFrames = steps * slices
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 16
    ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    measures = Dataset()
    measures.PixelSpacing = ["1.25", "1.0"]
    measures.SliceThickness = "3"
    orient = Dataset()
    orient.ImageOrientationPatient = ["1", "0", "0", "0", "1", "0"]
    rescale = Dataset()
    rescale.RescaleIntercept = f"{DYN_INTERCEPT:g}"
    rescale.RescaleSlope = f"{DYN_SLOPE:g}"
    rescale.RescaleType = "US"
    shared = Dataset()
    shared.PixelMeasuresSequence = Sequence([measures])
    shared.PlaneOrientationSequence = Sequence([orient])
    shared.PixelValueTransformationSequence = Sequence([rescale])
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    cells = [(t, k) for t in range(steps) for k in range(slices)]
    order = np.random.RandomState(series).permutation(len(cells))
    frames, pixels = [], []
    for j in order:
        t, k = cells[j]
        content = Dataset()
        content.StackID = "1"
        content.InStackPositionNumber = k + 1
        if index:
            content.TemporalPositionIndex = t + 1
            content.FrameAcquisitionDateTime = "20000101" + tm(0.4 * t)
        else:
            # Without an index the frames of one step differ in time too.
            content.FrameAcquisitionDateTime = "20000101" + tm(0.4 * t + 0.05 * k)
        pos = Dataset()
        pos.ImagePositionPatient = ["-4.000000", "-3.750000", f"{3.0 * k + 10.0:.6f}"]
        f = Dataset()
        f.FrameContentSequence = Sequence([content])
        f.PlanePositionSequence = Sequence([pos])
        frames.append(f)
        pixels.append(dyn_pixels(k, t).astype("<u2").tobytes())
    ds.PerFrameFunctionalGroupsSequence = Sequence(frames)
    ds.PixelData = b"".join(pixels)
    save(ds, path)


def oblique(theta_deg):
    t = math.radians(theta_deg)
    row = (1.0, 0.0, 0.0)
    col = (0.0, math.cos(t), -math.sin(t))
    normal = (0.0, math.sin(t), math.cos(t))  # row x col
    return row + col, normal


def main():
    for sub in ("ct_series", "broken", "dynamic", "dynamic_acqtime"):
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
    # 4D: 3 steps of 4 slices, the same as one Enhanced object, an AcquisitionTime-only
    # series, and two broken ones.
    write_dynamic("dynamic", 8, 3, 4, shuffle=True)
    report_steps("dynamic", 3, 4)
    write_enhanced(os.path.join(ROOT, "dynamic_enhanced.dcm"), 9, 3, 4)
    report_steps("dynamic_enhanced.dcm", 3, 4)
    write_enhanced(os.path.join(ROOT, "dynamic_enhanced_stacks.dcm"), 13, 3, 4, index=False)
    report_steps("dynamic_enhanced_stacks.dcm", 3, 4)
    write_dynamic("dynamic_acqtime", 10, 2, 3, shuffle=True, acq=True)
    report_steps("dynamic_acqtime", 2, 3)
    write_dynamic(os.path.join("broken", "dynamic_missing_slice"), 11, 2, 3, shuffle=False, skip={(1, 1)})
    write_dynamic(os.path.join("broken", "dynamic_wrong_count"), 12, 2, 3, shuffle=False, count=3)
    print(f"wrote {os.path.normpath(ROOT)}")


if __name__ == "__main__":
    main()
