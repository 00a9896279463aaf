#!/usr/bin/env python3
"""Writes tests/data/made/nifti2_pair.hdr + .img: a NIfTI-2 header/image pair made with nibabel.

The nibabel corpus has NIfTI-2 headers without image files; this pair fills that gap and also
exercises big-endian data and scaling: int16 voxels, 7 x 6 x 5, scl_slope 0.5, scl_inter 10,
pixdim 1.5 2 2.5, big-endian. The values are a fixed function of the voxel index, so the files
are the same on every run.

Usage (from the repository root; needs `pip install nibabel numpy`):

    python3 tools/make-nifti2-pair.py
"""

import os

import nibabel as nib
import numpy as np

OUT = os.path.join(os.path.dirname(__file__), "..", "tests", "data", "made")


def main():
    os.makedirs(OUT, exist_ok=True)
    nx, ny, nz = 7, 6, 5
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    data = ((i * 37 + j * 11 - k * 53) % 211 - 100).astype(">i2")
    img = nib.Nifti2Pair(data, np.diag([1.5, 2.0, 2.5, 1.0]))
    img.header.set_data_dtype(np.int16)
    img.header.set_zooms((1.5, 2.0, 2.5))
    img.header.set_slope_inter(0.5, 10.0)
    img.header["vox_offset"] = 0
    # nibabel writes its native byte order; swap the header and data by hand for big-endian.
    hdr = img.header.as_byteswapped(">")
    path = os.path.join(OUT, "nifti2_pair.hdr")
    with open(path, "wb") as f:
        f.write(hdr.binaryblock + b"\0\0\0\0")
    with open(path[:-4] + ".img", "wb") as f:
        f.write(data.astype(">i2").tobytes(order="F"))
    back = nib.load(path)
    assert back.header.endianness == ">", back.header.endianness
    print(f"wrote {path} and .img: {back.shape} {back.get_data_dtype()}, slope/inter {back.dataobj.slope}/{back.dataobj.inter}")


if __name__ == "__main__":
    main()
