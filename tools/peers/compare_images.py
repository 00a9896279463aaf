#!/usr/bin/env python3
"""Compare two 8-bit RGB(A) PNGs of equal size (e.g. VTK's frame and voxmix's) and print one
JSON line: mean and max absolute difference and RMSE over RGB in 8-bit units, the fraction of
pixels differing by more than --threshold, and PSNR. Reads PNGs with VTK (no other dependency).

    python3 tools/peers/compare_images.py A.png B.png [--threshold 8]
"""

import argparse
import json
import math
import sys

import numpy as np


def read_png(path):
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOImage import vtkPNGReader

    r = vtkPNGReader()
    if not r.CanReadFile(path):
        print(f"compare_images.py: error: cannot read PNG {path}", file=sys.stderr)
        sys.exit(2)
    r.SetFileName(path)
    r.Update()
    img = r.GetOutput()
    w, h, _ = img.GetDimensions()
    a = vtk_to_numpy(img.GetPointData().GetScalars())
    a = a.reshape(h, w, -1)[::-1]  # VTK's row 0 is the bottom
    return a[..., :3].astype(np.float64)


def main():
    p = argparse.ArgumentParser(description="compare two PNGs")
    p.add_argument("a")
    p.add_argument("b")
    p.add_argument("--threshold", type=float, default=8.0)
    args = p.parse_args()
    a, b = read_png(args.a), read_png(args.b)
    if a.shape != b.shape:
        print(f"compare_images.py: error: sizes differ: {args.a} {a.shape[1]}x{a.shape[0]}, "
              f"{args.b} {b.shape[1]}x{b.shape[0]}", file=sys.stderr)
        sys.exit(2)
    d = np.abs(a - b)
    rmse = float(np.sqrt(np.mean(d * d)))
    print(json.dumps({
        "mean_abs": float(d.mean()),
        "max_abs": float(d.max()),
        "rmse": rmse,
        "psnr_db": 20 * math.log10(255.0 / rmse) if rmse > 0 else None,
        "frac_over_threshold": float(np.mean(d.max(axis=-1) > args.threshold)),
        "threshold": args.threshold,
        "mean_a": float(a.mean()),
        "mean_b": float(b.mean()),
    }))


if __name__ == "__main__":
    main()
