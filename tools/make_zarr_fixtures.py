#!/usr/bin/env python3
"""Writes the Zarr test stores of tests/data/zarr with zarr-python (an implementation other
than the one voxmix reads with), so the reader is checked against files another tool wrote.

    python3 -m pip install "zarr>=3" numcodecs
    tools/make_zarr_fixtures.py tests/data/zarr

- blosc_v2.ome.zarr: OME-Zarr 0.4 (Zarr v2), axes c, z, y, x with one channel, int16,
  chunks 1x3x4x5, Blosc lz4 with byte shuffle; the chunk at index (0, 1, 1, 0) is never
  written, so it reads as the fill value -7.
- blosc_v3.ome.zarr: OME-Zarr 0.5 (Zarr v3), axes z, y, x, uint16, shards 2x6x8 of 2x3x4
  chunks, Blosc zstd with bit shuffle inside each chunk, two levels (the second is 2x2x2
  subsampling, not a mean: only level 0 is checked voxel by voxel).

The voxel at (x, y, z) holds 3x - 17y + 101z + 50 (+ 100 for the uint16 store), the same
formula tests/suite/zarr_stores.rs evaluates.
"""

import os
import shutil
import sys

import numpy as np
import zarr
from numcodecs import Blosc


def field(nx, ny, nz, offset):
    z, y, x = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    return 3 * x - 17 * y + 101 * z + offset


def main(out):
    nx, ny, nz = 7, 5, 4
    p = os.path.join(out, "blosc_v2.ome.zarr")
    shutil.rmtree(p, ignore_errors=True)
    g = zarr.open_group(p, mode="w", zarr_format=2)
    a = g.create_array("0", shape=(1, nz, ny, nx), chunks=(1, 3, 4, 5), dtype="<i2",
                       compressors=Blosc(cname="lz4", clevel=5, shuffle=Blosc.SHUFFLE),
                       fill_value=-7)
    data = field(nx, ny, nz, -50).astype("<i2")[None]
    # Every chunk but (0, 1, 1, 0), which covers z 3.., y 4.., x 0..5.
    for cz in range(2):
        for cy in range(2):
            for cx in range(2):
                if (cz, cy, cx) == (1, 1, 0):
                    continue
                sl = (slice(0, 1), slice(3 * cz, 3 * cz + 3), slice(4 * cy, 4 * cy + 4),
                      slice(5 * cx, 5 * cx + 5))
                a[sl] = data[sl]
    g.attrs["multiscales"] = [{
        "version": "0.4",
        "axes": [{"name": "c", "type": "channel"},
                 {"name": "z", "type": "space", "unit": "micrometer"},
                 {"name": "y", "type": "space", "unit": "micrometer"},
                 {"name": "x", "type": "space", "unit": "micrometer"}],
        "datasets": [{"path": "0", "coordinateTransformations": [
            {"type": "scale", "scale": [1.0, 2.0, 0.5, 0.25]}]}],
    }]
    p = os.path.join(out, "blosc_v3.ome.zarr")
    shutil.rmtree(p, ignore_errors=True)
    g = zarr.open_group(p, mode="w", zarr_format=3)
    data = field(nx, ny, nz, 150).astype("<u2")
    codec = zarr.codecs.BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")
    for level, d in enumerate([data, data[::2, ::2, ::2]]):
        a = g.create_array(str(level), shape=d.shape, chunks=(2, 3, 4), shards=(2, 6, 8),
                           dtype="<u2", compressors=codec, fill_value=0,
                           dimension_names=("z", "y", "x"))
        a[:] = d
    g.attrs["ome"] = {"version": "0.5", "multiscales": [{
        "axes": [{"name": n, "type": "space"} for n in "zyx"],
        "datasets": [{"path": str(k), "coordinateTransformations": [
            {"type": "scale", "scale": [1.5 * 2 ** k, 0.5 * 2 ** k, 0.75 * 2 ** k]}]}
            for k in range(2)],
    }]}
    print("wrote", out, "with zarr", zarr.__version__)


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "tests/data/zarr")
