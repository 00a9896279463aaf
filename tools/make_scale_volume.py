#!/usr/bin/env python3
"""Writes a big test volume by resampling a shipped one: NRRD header + raw data file.

    tools/make_scale_volume.py tests/data/headsq.nrrd 1024 uint8 OUT_DIR

Trilinear resampling of the source to N x N x N, written one z-layer at a time (memory: the
source plus one layer), data file `big_N_TYPE.raw` and header `big_N_TYPE.nhdr` (detached),
written under temporary names and renamed when complete. The source is read with pynrrd-free
code: gzip or raw NRRD, the types voxmix ships.
"""

import gzip
import os
import sys

import numpy as np

TYPES = {"short": np.int16, "int16": np.int16, "ushort": np.uint16, "uint16": np.uint16,
         "uchar": np.uint8, "uint8": np.uint8, "float": np.float32}


def read_nrrd(path):
    with open(path, "rb") as f:
        blob = f.read()
    head, data = blob.split(b"\n\n", 1)
    fields = {}
    for line in head.decode().splitlines()[1:]:
        if line.startswith("#") or ":" not in line:
            continue
        k, v = line.split(":", 1)
        fields[k.strip()] = v.strip()
    if fields.get("encoding") == "gzip":
        data = gzip.decompress(data)
    dt = np.dtype(TYPES[fields["type"]])
    if fields.get("endian", "little") == "big":
        dt = dt.newbyteorder(">")
    sizes = [int(s) for s in fields["sizes"].split()]
    return np.frombuffer(data, dtype=dt).reshape(sizes[::-1]).astype(np.float64)


def main():
    src, n, typ, out = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
    vol = read_nrrd(src)  # (z, y, x)
    lo, hi = vol.min(), vol.max()
    top = 255.0 if typ == "uint8" else 65535.0
    vol = (vol - lo) / (hi - lo) * top
    nz, ny, nx = vol.shape
    os.makedirs(out, exist_ok=True)
    base = os.path.join(out, f"big_{n}_{typ}")
    dt = np.uint8 if typ == "uint8" else np.dtype("<u2")
    # Sample positions of the output grid in source index coordinates.
    def axis(m, k):
        p = (np.arange(k) + 0.5) * m / k - 0.5
        p = np.clip(p, 0, m - 1)
        i0 = np.minimum(np.floor(p).astype(int), m - 2 if m > 1 else 0)
        return i0, p - i0
    xi, xf = axis(nx, n)
    yi, yf = axis(ny, n)
    zi, zf = axis(nz, n)
    rng = np.random.default_rng(0)
    with open(base + ".raw.part", "wb") as f:
        for k in range(n):
            a = vol[zi[k]] * (1 - zf[k]) + vol[min(zi[k] + 1, nz - 1)] * zf[k]
            b = a[yi] * (1 - yf)[:, None] + a[np.minimum(yi + 1, ny - 1)] * yf[:, None]
            c = b[:, xi] * (1 - xf)[None, :] + b[:, np.minimum(xi + 1, nx - 1)] * xf[None, :]
            # A little noise so upsampled plateaus are not all exact atoms.
            c = c + rng.normal(0.0, top / 400.0, c.shape)
            f.write(np.clip(np.rint(c), 0, top).astype(dt).tobytes())
    os.replace(base + ".raw.part", base + ".raw")
    t = "uchar" if typ == "uint8" else "ushort"
    hdr = (f"NRRD0004\n# resampled from {os.path.basename(src)} by tools/make_scale_volume.py\n"
           f"type: {t}\ndimension: 3\nsizes: {n} {n} {n}\nspacings: 1 1 1\nendian: little\n"
           f"encoding: raw\ndata file: {os.path.basename(base)}.raw\n")
    with open(base + ".nhdr.part", "w") as f:
        f.write(hdr)
    os.replace(base + ".nhdr.part", base + ".nhdr")
    print(base + ".nhdr")


if __name__ == "__main__":
    main()
