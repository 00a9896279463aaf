#!/usr/bin/env python3
"""SPEC §1–§2 in numpy, for the peer scripts: read a raw volume and compute voxmix's features.

As a module: read_raw(path, dims, dtype) -> (nz, ny, nx) array; features(vol, spacing) ->
(value', gradient', info). As a script it writes the (N, 2) float32 feature file that
sklearn_gmm.py reads (N = nx·ny·nz, x fastest, as in the raw file):

    python3 tools/peers/features.py --raw VOL.raw --dims X,Y,Z --type int16 \
        [--spacing sx,sy,sz] [--endian little|big] --out F.npy

and prints one JSON line (vmin, vmax, gradient_max, n) on stdout. With `--y-raw B.raw` (same
dims and type) it writes the two-variable space of docs/features.md#two-variable-spaces
instead: x' = value' of VOL, y' = (b − bmin)/(bmax − bmin) of B (`--y-scale magnitude`:
b / bmax), and prints (vmin, vmax, ymin, ymax, n).

value' = (v − vmin)/(vmax − vmin); gradient = numpy.gradient of value' with respect to world
coordinates in units of the smallest spacing (second-order central differences inside,
first-order one-sided on the border faces: numpy's default edge_order=1);
gradient' = |gradient| / max |gradient| (0 where the max is 0).
"""

import argparse
import json
import os
import sys

import numpy as np

TYPES = {"uint8": "u1", "int8": "i1", "uint16": "u2", "int16": "i2", "uint32": "u4",
         "int32": "i4", "float32": "f4", "float64": "f8"}


def parse_triple(text, what, cast):
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError(f"{what} must be three comma-separated numbers, got {text!r}")
    vals = [cast(p) for p in parts]
    if any(v <= 0 for v in vals):
        raise ValueError(f"{what} must be positive, got {text!r}")
    return vals


def read_raw(path, dims, type_name, endian="little"):
    """Read a headerless raw volume (x fastest) as a (nz, ny, nx) array; clear errors."""
    if type_name not in TYPES:
        raise ValueError(f"unknown voxel type {type_name!r}; use one of {', '.join(TYPES)}")
    dt = np.dtype(("<" if endian == "little" else ">") + TYPES[type_name])
    nx, ny, nz = dims
    want = nx * ny * nz * dt.itemsize
    size = os.path.getsize(path)
    if size != want:
        raise ValueError(f"raw file {path}: {size} bytes, but dims {nx}x{ny}x{nz} of "
                         f"{type_name} need {want}; check --dims and --type")
    return np.fromfile(path, dtype=dt).reshape(nz, ny, nx)


def features(vol, spacing):
    """value', gradient' (both (nz, ny, nx) float64) and the normalization constants."""
    v = vol.astype(np.float64)
    vmin, vmax = float(v.min()), float(v.max())
    if not vmax > vmin:
        raise ValueError("the volume is constant (vmax = vmin): no feature space")
    val = (v - vmin) / (vmax - vmin)
    m = min(spacing)
    sx, sy, sz = (s / m for s in spacing)
    # Axis order of the array is (z, y, x).
    gz, gy, gx = np.gradient(val, sz, sy, sx)
    gmag = np.sqrt(gx * gx + gy * gy + gz * gz)
    gmax = float(gmag.max())
    grad = gmag / gmax if gmax > 0 else np.zeros_like(gmag)
    return val, grad, {"vmin": vmin, "vmax": vmax, "gradient_max": gmax}


def main():
    p = argparse.ArgumentParser(description="write voxmix's (N, 2) feature vectors as .npy")
    p.add_argument("--raw", required=True)
    p.add_argument("--dims", required=True)
    p.add_argument("--type", required=True, choices=sorted(TYPES))
    p.add_argument("--spacing", default="1,1,1")
    p.add_argument("--endian", default="little", choices=["little", "big"])
    p.add_argument("--out", required=True)
    p.add_argument("--y-raw", help="second volume (same dims/type): a two-variable space")
    p.add_argument("--y-scale", default="minmax", choices=["minmax", "magnitude"])
    a = p.parse_args()
    if a.y_raw:
        try:
            dims = parse_triple(a.dims, "--dims", int)
            x = read_raw(a.raw, dims, a.type, a.endian).astype(np.float64)
            y = read_raw(a.y_raw, dims, a.type, a.endian).astype(np.float64)
        except (ValueError, OSError) as e:
            print(f"features.py: error: {e}", file=sys.stderr)
            sys.exit(2)
        vmin, vmax = float(x.min()), float(x.max())
        ymin = 0.0 if a.y_scale == "magnitude" else float(y.min())
        ymax = float(y.max())
        xs = np.clip((x - vmin) / (vmax - vmin), 0.0, 1.0)
        ys = np.clip((y - ymin) / (ymax - ymin), 0.0, 1.0)
        f = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)
        tmp = a.out + ".tmp.npy"
        np.save(tmp, f)
        os.replace(tmp, a.out)
        print(json.dumps({"vmin": vmin, "vmax": vmax, "ymin": ymin, "ymax": ymax,
                          "n": int(f.shape[0])}))
        return
    try:
        dims = parse_triple(a.dims, "--dims", int)
        spacing = parse_triple(a.spacing, "--spacing", float)
        vol = read_raw(a.raw, dims, a.type, a.endian)
        val, grad, info = features(vol, spacing)
    except (ValueError, OSError) as e:
        print(f"features.py: error: {e}", file=sys.stderr)
        sys.exit(2)
    f = np.stack([val.ravel(), grad.ravel()], axis=1).astype(np.float32)
    tmp = a.out + ".tmp.npy"
    np.save(tmp, f)
    os.replace(tmp, a.out)  # never a partial output file
    info["n"] = int(f.shape[0])
    print(json.dumps(info))


if __name__ == "__main__":
    main()
