#!/usr/bin/env python3
"""Makes the real-data files of tests/data/ from a copy of the shared data store.

    tools/make-test-data.py SHARED_DATA_DIR [OUT_DIR]     (OUT_DIR defaults to tests/data)

Small originals are copied unchanged. Large ones are cut to a slab of whole z slices so
the files stay small while their headers keep the original writer's layout. For every
file the script prints the reference statistics that tests/suite/volume_readers.rs checks:
min, max, sum = sum(v) and wsum = sum(v * ((i mod 1009) + 1)) over the x-fastest linear
index i, in f64 (integers exactly). Only the Python standard library is used, so the
numbers do not come from voxmix's own readers.
"""

import gzip
import hashlib
import os
import shutil
import struct
import sys


def stats(values):
    """(min, max, sum, wsum); exact for integers, sequential f64 sums for floats."""
    s = 0 if isinstance(values[0], int) else 0.0
    w = s
    for i, v in enumerate(values):
        s += v
        w += v * ((i % 1009) + 1)
    return min(values), max(values), s, w


def decode(raw, fmt):
    n = len(raw) // struct.calcsize(fmt[1])
    return list(struct.unpack(fmt[0] + fmt[1] * n, raw))


def copy(src, dst):
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    shutil.copyfile(src, dst)


def report(path, values):
    lo, hi, s, w = stats(values)
    print(f"{path}: min {lo!r} max {hi!r} sum {s!r} wsum {w!r}")


def main():
    if len(sys.argv) not in (2, 3):
        sys.exit(__doc__)
    shared = sys.argv[1]
    out = sys.argv[2] if len(sys.argv) == 3 else os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "..", "tests", "data")

    # Unchanged originals.
    for rel, dst in [
        ("vtk_headmr/HeadMRVolume.mhd", "headmr/HeadMRVolume.mhd"),
        ("vtk_headmr/HeadMRVolume.raw", "headmr/HeadMRVolume.raw"),
        ("vtk_ironprot/ironProt.vtk", "ironProt.vtk"),
        ("vrd_opensciviz_processed/fuel.nii.gz", "fuel.nii.gz"),
        ("nibabel_example4d/example4d.nii.gz", "nibabel/example4d.nii.gz"),
        ("pydicom_emri_small/emri_small.dcm", "dicom/emri_small.dcm"),
        ("um_colpex_timevarying/theta_t0_83x83x10_float32le.raw",
         "theta_t0_83x83x10_float32le.raw"),
        ("vtk_headsq/headsq/quarter.nhdr", "headsq/quarter.nhdr"),
    ] + [(f"vtk_headsq/headsq/quarter.{k}", f"headsq/quarter.{k}") for k in range(1, 94)]:
        copy(os.path.join(shared, rel), os.path.join(out, dst))

    # tooth: a slab of 16 z slices of the detached-header NRRD; only `sizes` changes.
    z0, nz = 72, 16
    nx, ny = 103, 94
    with open(os.path.join(shared, "tooth_seg3d/tooth.nhdr"), "rb") as f:
        hdr = f.read().decode("ascii")
    assert "sizes: 103 94 161\n" in hdr
    hdr = hdr.replace("sizes: 103 94 161\n", f"sizes: {nx} {ny} {nz}\n")
    hdr = hdr.replace("NRRD0001\n", f"NRRD0001\n# voxmix tests: z slices {z0}..{z0 + nz - 1} of the original\n")
    with open(os.path.join(shared, "tooth_seg3d/tooth.raw"), "rb") as f:
        f.seek(z0 * nx * ny * 2)
        raw = f.read(nz * nx * ny * 2)
    os.makedirs(os.path.join(out, "tooth"), exist_ok=True)
    with open(os.path.join(out, "tooth/tooth.nhdr"), "w", newline="\n") as f:
        f.write(hdr)
    with open(os.path.join(out, "tooth/tooth.raw"), "wb") as f:
        f.write(raw)
    report("tooth/tooth.nhdr", decode(raw, (">", "H")))

    # carotid: 5 z slices of both arrays (scalars and vectors), same header layout.
    z0, nz = 20, 5
    nx, ny, nzall = 76, 49, 45
    with open(os.path.join(shared, "vtk_carotid/carotid.vtk"), "rb") as f:
        b = f.read()
    npts = nx * ny * nzall
    s_at = 182
    v_tag = b"VECTORS vectors float\n"
    v_at = b.index(v_tag, s_at + 4 * npts) + len(v_tag)
    assert v_at == 670525
    slab = nx * ny
    scal = b[s_at + 4 * z0 * slab: s_at + 4 * (z0 + nz) * slab]
    vec = b[v_at + 12 * z0 * slab: v_at + 12 * (z0 + nz) * slab]
    head = b[:s_at].decode("ascii")
    head = head.replace("DIMENSIONS 76 49 45\n", f"DIMENSIONS {nx} {ny} {nz}\n")
    head = head.replace("ORIGIN 100 80 1\n", f"ORIGIN 100 80 {1 + z0}\n")
    head = head.replace(f"POINT_DATA {npts}\n", f"POINT_DATA {slab * nz}\n")
    between = b[s_at + 4 * npts: v_at - len(v_tag)]
    tail = b[v_at + 12 * npts:]
    with open(os.path.join(out, "carotid_z20-24.vtk"), "wb") as f:
        f.write(head.encode("ascii") + scal + between + v_tag + vec + tail)
    report("carotid_z20-24.vtk", decode(scal, (">", "f")))

    # Gray-Scott u at t = 0: the first 8 slabs (the file's slowest axis), no naming convention.
    with open(os.path.join(shared, "sim_grayscott3d_pypde/gs_u_t000.raw"), "rb") as f:
        raw = f.read(64 * 64 * 8 * 4)
    with open(os.path.join(out, "gs_u_t000_first8.raw"), "wb") as f:
        f.write(raw)
    report("gs_u_t000_first8.raw", decode(raw, ("<", "f")))

    # Statistics of the unchanged raw-layout originals.
    with open(os.path.join(out, "headmr/HeadMRVolume.raw"), "rb") as f:
        report("headmr/HeadMRVolume.mhd", list(f.read()))
    with open(os.path.join(out, "ironProt.vtk"), "rb") as f:
        report("ironProt.vtk", list(f.read()[209:209 + 68 ** 3]))
    with open(os.path.join(out, "theta_t0_83x83x10_float32le.raw"), "rb") as f:
        report("theta_t0_83x83x10_float32le.raw", decode(f.read(), ("<", "f")))
    q = b"".join(open(os.path.join(out, f"headsq/quarter.{k}"), "rb").read() for k in range(1, 94))
    report("headsq/quarter.nhdr", decode(q, ("<", "h")))
    with open(os.path.join(out, "headsq.nrrd"), "rb") as f:
        b = f.read()
    body = gzip.decompress(b[b.index(b"\n\n") + 2:])
    assert body == q, "headsq.nrrd does not hold the quarter slices"

    # Checksums: the 93 slice files go to headsq/SHA256SUMS, every other file to a table row.
    with open(os.path.join(out, "headsq/SHA256SUMS"), "w", newline="\n") as f:
        for k in range(1, 94):
            p = os.path.join(out, f"headsq/quarter.{k}")
            f.write(f"{hashlib.sha256(open(p, 'rb').read()).hexdigest()}  quarter.{k}\n")
    for root, _, files in sorted(os.walk(out)):
        for name in sorted(files):
            if name == "README.md" or name.startswith("quarter.") and name[8:].isdigit():
                continue
            p = os.path.join(root, name)
            h = hashlib.sha256(open(p, "rb").read()).hexdigest()
            print(f"| `{os.path.relpath(p, out)}` | {os.path.getsize(p)} | `{h}` |")

if __name__ == "__main__":
    main()
