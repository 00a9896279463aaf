#!/usr/bin/env python3
"""Writes tests/data/corpus_expected.json: what the peer libraries read from the test corpora.

For every file under tests/data/nibabel and tests/data/made (read with nibabel),
tests/data/pynrrd (read with pynrrd), and the DICOM files under tests/data/dicom (read with pydicom), records either what
the peer read or that it refused the file:

- dims (x, y, z), steps (4th axis, 1 for 3D), the stored type (numpy name), spacing, the
  time spacing of 4D files, whether scaling applies (NIfTI scl_slope / scl_inter, DICOM
  RescaleSlope / RescaleIntercept);
- over the values as float64 (after scaling), x fastest, then y, z, t: the count of NaN or
  infinite values, min / max of the finite ones, and three checksums of the finite ones:
  sum, sum of squares, and sum of (i mod 1009 + 1) * value with i the linear index (order
  sensitive);
- or, when the peer raises, `"peer_error"` with the exception's type and message.

The Rust test tests/suite/volume_corpus.rs compares voxmix with these numbers.

Usage (from the repository root; needs `pip install nibabel pynrrd numpy pydicom`):

    python3 tools/peers/corpus_expect.py            # rewrites tests/data/corpus_expected.json
    python3 tools/peers/corpus_expect.py --check    # exits 1 when the file would change
"""

import argparse
import json
import os
import sys

import numpy as np

ROOT = os.path.normpath(os.path.join(os.path.dirname(__file__), "..", ".."))
DATA = os.path.join(ROOT, "tests", "data")
OUT = os.path.join(DATA, "corpus_expected.json")

NIFTI_EXT = (".nii", ".nii.gz", ".hdr")
NRRD_EXT = (".nrrd", ".nhdr")


def summary(values_xyzt):
    """Statistics of a float64 array indexed [x, y, z(, t)] (Fortran order = x fastest)."""
    flat = np.asarray(values_xyzt, dtype=np.float64).ravel(order="F")
    finite = np.isfinite(flat)
    idx = np.arange(flat.size, dtype=np.int64)
    w = (idx % 1009 + 1).astype(np.float64)
    v = np.where(finite, flat, 0.0)
    out = {
        "invalid": int(flat.size - finite.sum()),
        "sum": float(v.sum()),
        "sum_sq": float((v * v).sum()),
        "wsum": float((w * v).sum()),
    }
    if finite.any():
        out["min"] = float(flat[finite].min())
        out["max"] = float(flat[finite].max())
    return out


def shape4(shape):
    s = list(shape) + [1] * (4 - len(shape))
    return s


def nibabel_entry(path):
    import nibabel as nib

    img = nib.load(path)
    # CIFTI-2 images keep their NIfTI-2 header beside the CIFTI one.
    hdr = getattr(img, "nifti_header", img.header)
    kind = type(img).__name__
    shape = img.shape
    e = {"peer": "nibabel " + nib.__version__, "peer_class": kind, "shape": list(shape)}
    dt = img.get_data_dtype()
    e["stored_type"] = dt.newbyteorder("=").name
    e["endian"] = "big" if dt.byteorder == ">" else "little"
    zooms = [float(z) for z in hdr.get_zooms()]
    e["spacing"] = [abs(z) for z in (zooms + [1.0, 1.0, 1.0])[:3]]
    slope, inter = img.dataobj.slope, img.dataobj.inter
    e["scaled"] = not (
        slope is None or (float(slope) == 1.0 and float(inter or 0.0) == 0.0)
    )
    if len(shape) >= 4 and len(zooms) >= 4:
        e["time_spacing"] = zooms[3]
        if hasattr(hdr, "get_xyzt_units"):
            e["time_unit"] = hdr.get_xyzt_units()[1]
    try:
        data = np.asanyarray(img.dataobj, dtype=np.float64)
    except Exception as ex:  # the header reads, the voxels do not (e.g. a .hdr without .img)
        e["peer_error"] = message(ex)
        return e
    e.update(summary(data))
    return e


def pynrrd_entry(path):
    import nrrd

    data, header = nrrd.read(path)
    e = {"peer": "pynrrd " + nrrd.__version__, "shape": list(data.shape)}
    e["stored_type"] = data.dtype.newbyteorder("=").name
    if "space directions" in header:
        dirs = header["space directions"]
        e["spacing"] = [float(np.linalg.norm(d)) for d in dirs if not np.isnan(d).any()][:3]
    elif "spacings" in header:
        e["spacing"] = [float(s) for s in header["spacings"]][:3]
    if data.ndim >= 4 and "spacings" in header:
        e["time_spacing"] = float(header["spacings"][3])
    e["scaled"] = False
    e["encoding"] = header.get("encoding")
    e.update(summary(data))
    return e


def dicom_series_entry(folder):
    """A folder of single-frame slices: sorted along the slice normal, rescaled."""
    import pydicom

    ds = [pydicom.dcmread(os.path.join(folder, f)) for f in sorted(os.listdir(folder)) if f.endswith(".dcm")]
    o = np.array(ds[0].ImageOrientationPatient, dtype=np.float64)
    n = np.cross(o[:3], o[3:])
    ds.sort(key=lambda d: float(np.dot(n, np.array(d.ImagePositionPatient, dtype=np.float64))))
    pos = [float(np.dot(n, np.array(d.ImagePositionPatient, dtype=np.float64))) for d in ds]
    slices = []
    for d in ds:
        a = d.pixel_array.astype(np.float64)
        slices.append(a * float(getattr(d, "RescaleSlope", 1)) + float(getattr(d, "RescaleIntercept", 0)))
    vol = np.stack(slices, axis=0)  # z, y, x
    xyz = np.transpose(vol, (2, 1, 0))
    e = {"peer": "pydicom " + pydicom.__version__, "shape": list(xyz.shape)}
    e["stored_type"] = str(ds[0].pixel_array.dtype)
    ps = [float(x) for x in ds[0].PixelSpacing]
    e["spacing"] = [ps[1], ps[0], float(pos[1] - pos[0]) if len(pos) > 1 else 1.0]
    e["scaled"] = True
    e.update(summary(xyz))
    return e


def dicom_multiframe_entry(path):
    import pydicom

    d = pydicom.dcmread(path)
    a = d.pixel_array.astype(np.float64)  # frames, rows, cols
    slope, inter = 1.0, 0.0
    fg = getattr(d, "SharedFunctionalGroupsSequence", None)
    pm = getattr(fg[0], "PixelValueTransformationSequence", None) if fg else None
    if pm:
        slope, inter = float(pm[0].RescaleSlope), float(pm[0].RescaleIntercept)
    elif "RescaleSlope" in d:
        slope, inter = float(d.RescaleSlope), float(d.RescaleIntercept)
    a = a * slope + inter
    xyz = np.transpose(a, (2, 1, 0))
    e = {"peer": "pydicom " + pydicom.__version__, "shape": list(xyz.shape)}
    e["stored_type"] = str(d.pixel_array.dtype)
    e["scaled"] = (slope, inter) != (1.0, 0.0)
    e.update(summary(xyz))
    return e


def message(ex):
    """One line naming the exception, with paths relative to the repository."""
    text = f"{type(ex).__name__}: {ex}".replace(ROOT + os.sep, "")
    return text.splitlines()[0][:300]


def entries():
    out = {}
    for sub, exts, fn in (
        ("nibabel", NIFTI_EXT, nibabel_entry),
        ("made", NIFTI_EXT, nibabel_entry),
        ("pynrrd", NRRD_EXT, pynrrd_entry),
    ):
        folder = os.path.join(DATA, sub)
        for name in sorted(os.listdir(folder)):
            if not name.lower().endswith(exts):
                continue
            rel = f"{sub}/{name}"
            try:
                out[rel] = fn(os.path.join(folder, name))
            except Exception as ex:  # the peer refuses the file: record how
                out[rel] = {"peer_error": message(ex)}
    dcm = os.path.join(DATA, "dicom")
    if os.path.isdir(dcm):
        for name in sorted(os.listdir(dcm)):
            if name == "broken":  # the broken series are checked by name in the Rust tests
                continue
            p = os.path.join(dcm, name)
            rel = f"dicom/{name}"
            try:
                if os.path.isdir(p) and any(f.endswith(".dcm") for f in os.listdir(p)):
                    out[rel] = dicom_series_entry(p)
                elif name.endswith(".dcm"):
                    out[rel] = dicom_multiframe_entry(p)
            except Exception as ex:
                out[rel] = {"peer_error": message(ex)}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when the file would change")
    a = ap.parse_args()
    text = json.dumps(entries(), indent=1, sort_keys=True) + "\n"
    if a.check:
        old = open(OUT).read() if os.path.exists(OUT) else ""
        if old != text:
            print(f"{OUT} is out of date; run {sys.argv[0]}", file=sys.stderr)
            return 1
        return 0
    tmp = OUT + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, OUT)
    print(f"wrote {OUT}: {text.count(chr(10))} lines", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
