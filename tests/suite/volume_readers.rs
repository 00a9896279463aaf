//! Volume readers (docs/formats.md): real files written by other tools (`tests/data/`, see its
//! README for origin and license) load with the dims, type and spacing of their headers and
//! value statistics computed independently of voxmix; round trips of all 8 voxel types
//! through every format; and one test per kind of malformed input.
//!
//! Reference statistics: `sum` = Σ v, `wsum` = Σ v·((i mod 1009) + 1) over the x-fastest
//! linear index i (position-sensitive, so a wrong axis order or byte order fails), all in
//! f64. For raw/NRRD/MetaImage/VTK data they come from `tools/make-test-data.py` (Python's
//! standard library only); for NIfTI from `nibabel.load(...).dataobj` (nibabel 5.5).

use crate::support;

use std::path::Path;

use support::data;
use support::formats::*;
use voxmix::volume::{
    self, Encoding, Endian, FileFormat, OpenOptions, RawSpec, Volume, VolumeError, VoxelData,
    VoxelType,
};

/// (min, max, sum, wsum) as documented at the top.
fn stats(v: &Volume) -> (f64, f64, f64, f64) {
    let (lo, hi) = v.value_range();
    let mut s = 0.0;
    let mut w = 0.0;
    for i in 0..v.len() {
        let x = v.value_f64(i);
        s += x;
        w += x * ((i % 1009) + 1) as f64;
    }
    (lo, hi, s, w)
}

struct Expect {
    rel: &'static str,
    dims: [usize; 3],
    ty: VoxelType,
    spacing: [f64; 3],
    min: f64,
    max: f64,
    sum: f64,
    wsum: f64,
}

fn check(e: &Expect, opts: &OpenOptions) {
    let p = data(e.rel);
    let v = volume::open(&p, opts).unwrap_or_else(|err| panic!("{}: {err}", e.rel));
    assert_eq!(v.dims, e.dims, "{}", e.rel);
    assert_eq!(v.data.voxel_type(), e.ty, "{}", e.rel);
    for a in 0..3 {
        assert!(
            (v.spacing[a] - e.spacing[a]).abs() <= 1e-6 * e.spacing[a],
            "{}: spacing {:?}",
            e.rel,
            v.spacing
        );
    }
    let (lo, hi, s, w) = stats(&v);
    assert_eq!((lo, hi), (e.min, e.max), "{}: min/max", e.rel);
    // Integer data: sums are exact in f64 (< 2^53). Float data: the reference may sum in
    // another order; 1e-9 relative is far below any layout or byte-order error.
    let tol = if matches!(e.ty, VoxelType::F32 | VoxelType::F64) {
        1e-9
    } else {
        0.0
    };
    assert!(
        (s - e.sum).abs() <= tol * e.sum.abs(),
        "{}: sum {s} vs {}",
        e.rel,
        e.sum
    );
    assert!(
        (w - e.wsum).abs() <= tol * e.wsum.abs(),
        "{}: wsum {w} vs {}",
        e.rel,
        e.wsum
    );
    let h = volume::probe(&p, opts).unwrap_or_else(|err| panic!("{}: {err}", e.rel));
    assert_eq!(h.dims, e.dims);
    assert_eq!(h.memory_bytes(), (v.len() * e.ty.size()) as u64);
}

const U8: VoxelType = VoxelType::U8;

#[test]
fn real_raw_nrrd_metaimage_vtk_volumes() {
    let o = OpenOptions::default();
    let cases = [
        // A detached-header NRRD, big-endian uint16 (a slab of the tooth CT).
        Expect {
            rel: "tooth/tooth.nhdr",
            dims: [103, 94, 16],
            ty: VoxelType::U16,
            spacing: [1.0; 3],
            min: 45.0,
            max: 892.0,
            sum: 79369121.0,
            wsum: 40025672085.0,
        },
        // The original header: 93 slice files through `data file: quarter.%d 1 93 1`.
        Expect {
            rel: "headsq/quarter.nhdr",
            dims: [64, 64, 93],
            ty: VoxelType::I16,
            spacing: [3.2, 3.2, 1.5],
            min: 0.0,
            max: 3926.0,
            sum: 193392317.0,
            wsum: 97587502200.0,
        },
        Expect {
            rel: "headmr/HeadMRVolume.mhd",
            dims: [48, 62, 42],
            ty: U8,
            spacing: [4.0; 3],
            min: 0.0,
            max: 255.0,
            sum: 3058332.0,
            wsum: 1543898290.0,
        },
        // Legacy VTK 1.0 with ASPECT_RATIO instead of SPACING.
        Expect {
            rel: "ironProt.vtk",
            dims: [68, 68, 68],
            ty: U8,
            spacing: [1.0; 3],
            min: 0.0,
            max: 255.0,
            sum: 4131089.0,
            wsum: 2085601972.0,
        },
        // Big-endian float32 scalars followed by a VECTORS array.
        Expect {
            rel: "carotid_z20-24.vtk",
            dims: [76, 49, 5],
            ty: VoxelType::F32,
            spacing: [1.0; 3],
            min: 0.0,
            max: 580.0,
            sum: 2080028.0,
            wsum: 1039389405.0,
        },
        // A raw file whose name carries its layout.
        Expect {
            rel: "theta_t0_83x83x10_float32le.raw",
            dims: [83, 83, 10],
            ty: VoxelType::F32,
            spacing: [1.0; 3],
            min: 277.66033935546875,
            max: 289.4573974609375,
            sum: 19605169.247070312,
            wsum: 9871846112.269989,
        },
    ];
    for e in &cases {
        check(e, &o);
    }
    // A raw file that follows no naming convention: layout given explicitly.
    let spec = RawSpec::new([64, 64, 8], VoxelType::F32, Endian::Little);
    check(
        &Expect {
            rel: "gs_u_t000_first8.raw",
            dims: [64, 64, 8],
            ty: VoxelType::F32,
            spacing: [1.0; 3],
            min: 0.4662300944328308,
            max: 1.0451244115829468,
            sum: 32679.45273193717,
            wsum: 16363630.546078563,
        },
        &OpenOptions::with_raw(spec),
    );
}

#[test]
fn real_nifti_volumes() {
    let o = OpenOptions::default();
    check(
        &Expect {
            rel: "fuel.nii.gz",
            dims: [64, 33, 32],
            ty: U8,
            spacing: [1.0; 3],
            min: 0.0,
            max: 255.0,
            sum: 509815.0,
            wsum: 265124407.0,
        },
        &o,
    );
}

#[test]
fn real_4d_nifti_needs_open_4d() {
    let o = OpenOptions::default();
    let p = data("nibabel/example4d.nii.gz");
    let e = volume::open(&p, &o)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains("4D series of 2 volumes"), "{e}");
    let h = volume::probe(&p, &o).expect("probe");
    assert_eq!(
        (h.dims, h.steps, h.stored_type),
        ([128, 96, 24], 2, VoxelType::I16)
    );
    let s = volume::open_4d(&p, &o).expect("example4d");
    assert_eq!(s.len(), 2);
    assert_eq!(s[0].dims, [128, 96, 24]);
    assert_eq!(s[0].data.voxel_type(), VoxelType::I16);
    assert!((s[0].spacing[2] - 2.199999).abs() < 1e-6);
    assert_eq!(stats(&s[0]), (0.0, 1162.0, 50994397.0, 25726733235.0));
    assert_eq!(stats(&s[1]), (0.0, 1140.0, 50990959.0, 25727153621.0));
}

/// Guards `tests/data/headsq.nrrd`, the shipped default dataset: identical to the original
/// slice files it was made from.
#[test]
fn shipped_default_dataset_matches_original() {
    let o = OpenOptions::default();
    let shipped = data("headsq.nrrd");
    let h = volume::probe(&shipped, &o).expect("probe tests/data/headsq.nrrd");
    assert_eq!((h.format, h.encoding), (FileFormat::Nrrd, Encoding::Gzip));
    let v = volume::open(&shipped, &o).expect("open tests/data/headsq.nrrd");
    assert_eq!(v.dims, [64, 64, 93]);
    assert_eq!(v.spacing, [3.2, 3.2, 1.5]);
    let mut raw = Vec::new();
    for k in 1..=93 {
        let slice = std::fs::read(data(&format!("headsq/quarter.{k}"))).expect("slice");
        raw.extend_from_slice(&slice);
    }
    let want: Vec<i16> = raw
        .chunks_exact(2)
        .map(|c| i16::from_le_bytes([c[0], c[1]]))
        .collect();
    assert_eq!(v.data, VoxelData::I16(want));
}

// ---------------------------------------------------------------- round trips

const DIMS: [usize; 3] = [5, 4, 3];

fn assert_same(v: &Volume, data: &VoxelData, spacing: [f64; 3], what: &str) {
    assert_eq!(v.dims, DIMS, "{what}");
    assert_eq!(&v.data, data, "{what}");
    assert_eq!(v.spacing, spacing, "{what}");
}

#[test]
fn round_trip_raw_all_types() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    for (k, &t) in ALL_TYPES.iter().enumerate() {
        let d = random_data(t, 60, k as u64);
        for e in [Endian::Little, Endian::Big] {
            let suffix = if e == Endian::Little { "le" } else { "be" };
            // By name.
            let p = write(
                dir.path(),
                &format!("v_5x4x3_{}{suffix}.raw", t.name()),
                &to_bytes(&d, e),
            );
            assert_same(
                &volume::open(&p, &o).expect("by name"),
                &d,
                [1.0; 3],
                "raw by name",
            );
            // Gzip by name.
            let p = write(
                dir.path(),
                &format!("v_5x4x3_{}{suffix}.raw.gz", t.name()),
                &gzip(&to_bytes(&d, e)),
            );
            assert_same(
                &volume::open(&p, &o).expect("gz by name"),
                &d,
                [1.0; 3],
                "raw.gz by name",
            );
            // By sidecar, with a header to skip and spacing.
            let mut bytes = vec![0xAAu8; 7];
            bytes.extend(to_bytes(&d, e));
            let p = write(dir.path(), &format!("side_{k}_{suffix}.dat"), &bytes);
            let json = format!(
                r#"{{"dims":[5,4,3],"type":"{}","endian":"{}","spacing":[0.5,2,3],"header_bytes":7}}"#,
                t.name(),
                e.name()
            );
            write(
                dir.path(),
                &format!("side_{k}_{suffix}.dat.json"),
                json.as_bytes(),
            );
            assert_same(
                &volume::open(&p, &o).expect("sidecar"),
                &d,
                [0.5, 2.0, 3.0],
                "raw by sidecar",
            );
            // By options (highest precedence: the misleading name is ignored).
            let p = write(
                dir.path(),
                &format!("opt_9x9x9_uint8_{k}{suffix}.bin"),
                &to_bytes(&d, e),
            );
            let spec = RawSpec::new(DIMS, t, e);
            assert_same(
                &volume::open(&p, &OpenOptions::with_raw(spec)).expect("options"),
                &d,
                [1.0; 3],
                "raw by options",
            );
        }
    }
}

#[test]
fn round_trip_nrrd_all_types() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    let sp = [0.5, 1.25, 3.0];
    for (k, &t) in ALL_TYPES.iter().enumerate() {
        let d = random_data(t, 60, 100 + k as u64);
        for e in [Endian::Little, Endian::Big] {
            let b = to_bytes(&d, e);
            // Attached raw and gzip.
            let mut f = nrrd_header(DIMS, t, e, "raw", sp).into_bytes();
            f.push(b'\n');
            f.extend_from_slice(&b);
            let p = write(dir.path(), &format!("a{k}{}.nrrd", e.name()), &f);
            assert_same(
                &volume::open(&p, &o).expect("attached raw"),
                &d,
                sp,
                "nrrd attached raw",
            );
            let mut f = nrrd_header(DIMS, t, e, "gzip", sp).into_bytes();
            f.push(b'\n');
            f.extend_from_slice(&gzip(&b));
            let p = write(dir.path(), &format!("g{k}{}.nrrd", e.name()), &f);
            assert_same(
                &volume::open(&p, &o).expect("attached gzip"),
                &d,
                sp,
                "nrrd attached gzip",
            );
            // Detached with byte skip and line skip, in a subfolder.
            std::fs::create_dir_all(dir.path().join("sub")).expect("mkdir");
            let mut data = b"line one\nline two\n".to_vec();
            data.extend_from_slice(&[1, 2, 3]);
            data.extend_from_slice(&b);
            write(
                &dir.path().join("sub"),
                &format!("d{k}{}.raw", e.name()),
                &data,
            );
            let hdr = format!(
                "{}line skip: 2\nbyte skip: 3\ndatafile: sub/d{k}{}.raw\n",
                nrrd_header(DIMS, t, e, "raw", sp),
                e.name()
            );
            let p = write(
                dir.path(),
                &format!("d{k}{}.nhdr", e.name()),
                hdr.as_bytes(),
            );
            assert_same(
                &volume::open(&p, &o).expect("detached"),
                &d,
                sp,
                "nrrd detached",
            );
            // Detached gzip, byte skip -1 (data at the end) with raw.
            write(dir.path(), &format!("z{k}{}.raw.gz", e.name()), &gzip(&b));
            let hdr = format!(
                "{}data file: z{k}{}.raw.gz\n",
                nrrd_header(DIMS, t, e, "gz", sp),
                e.name()
            );
            let p = write(
                dir.path(),
                &format!("z{k}{}.nhdr", e.name()),
                hdr.as_bytes(),
            );
            assert_same(
                &volume::open(&p, &o).expect("detached gz"),
                &d,
                sp,
                "nrrd detached gz",
            );
            let mut tail = vec![9u8; 11];
            tail.extend_from_slice(&b);
            write(dir.path(), &format!("t{k}{}.bin", e.name()), &tail);
            let hdr = format!(
                "{}byte skip: -1\ndata file: t{k}{}.bin\n",
                nrrd_header(DIMS, t, e, "raw", sp),
                e.name()
            );
            let p = write(
                dir.path(),
                &format!("t{k}{}.nhdr", e.name()),
                hdr.as_bytes(),
            );
            assert_same(
                &volume::open(&p, &o).expect("byte skip -1"),
                &d,
                sp,
                "nrrd byte skip -1",
            );
        }
        // ASCII, and space directions as spacing.
        let hdr = nrrd_header(DIMS, t, Endian::Little, "ascii", sp).replace(
            "spacings: 0.5 1.25 3\n",
            "space dimension: 3\nspace directions: (0.3,0.4,0) (0,1.25,0) (0,0,-3)\n",
        );
        let f = format!("{hdr}\n{}", to_ascii(&d));
        let p = write(dir.path(), &format!("asc{k}.nrrd"), f.as_bytes());
        assert_same(
            &volume::open(&p, &o).expect("ascii"),
            &d,
            sp,
            "nrrd ascii + space directions",
        );
    }
}

#[test]
fn round_trip_nifti_all_types() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    for (k, &t) in ALL_TYPES.iter().enumerate() {
        let d = random_data(t, 60, 200 + k as u64);
        for e in [Endian::Little, Endian::Big] {
            let no = NiftiOpts {
                endian: e,
                pixdim: [-0.5, 2.0, 3.0],
                vox_offset: 400.0,
                ..Default::default()
            };
            let b = nifti_bytes(&DIMS, &d, no);
            let p = write(dir.path(), &format!("n{k}{}.nii", e.name()), &b);
            assert_same(
                &volume::open(&p, &o).expect("nii"),
                &d,
                [0.5, 2.0, 3.0],
                "nii",
            );
            let p = write(dir.path(), &format!("n{k}{}.nii.gz", e.name()), &gzip(&b));
            assert_same(
                &volume::open(&p, &o).expect("nii.gz"),
                &d,
                [0.5, 2.0, 3.0],
                "nii.gz",
            );
        }
    }
}

#[test]
fn round_trip_metaimage_all_types() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    let sp = [0.25, 1.0, 2.5];
    for (k, &t) in ALL_TYPES.iter().enumerate() {
        let d = random_data(t, 60, 300 + k as u64);
        for msb in [false, true] {
            let e = if msb { Endian::Big } else { Endian::Little };
            let b = to_bytes(&d, e);
            for compressed in [false, true] {
                let payload = if compressed { zlib(&b) } else { b.clone() };
                let mut f = mhd_header(DIMS, t, msb, compressed, sp, "LOCAL").into_bytes();
                f.extend_from_slice(&payload);
                let p = write(dir.path(), &format!("m{k}{msb}{compressed}.mha"), &f);
                assert_same(&volume::open(&p, &o).expect("mha"), &d, sp, "mha");
                let data_name = format!("m{k}{msb}{compressed}.zraw");
                write(dir.path(), &data_name, &payload);
                let h = mhd_header(DIMS, t, msb, compressed, sp, &data_name);
                let p = write(
                    dir.path(),
                    &format!("m{k}{msb}{compressed}.mhd"),
                    h.as_bytes(),
                );
                assert_same(&volume::open(&p, &o).expect("mhd"), &d, sp, "mhd");
            }
        }
    }
}

#[test]
fn round_trip_vtk_all_types() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    let sp = [1.5, 1.0, 0.75];
    for (k, &t) in ALL_TYPES.iter().enumerate() {
        let d = random_data(t, 60, 400 + k as u64);
        for binary in [true, false] {
            let p = write(
                dir.path(),
                &format!("v{k}{binary}.vtk"),
                &vtk_bytes(DIMS, &d, binary, sp, "density"),
            );
            let v = volume::open(&p, &o).expect("vtk");
            assert_same(&v, &d, sp, "vtk");
            let h = volume::probe(&p, &o).expect("probe");
            assert_eq!(h.field.as_deref(), Some("density"));
            let named = OpenOptions {
                field: Some("density".into()),
                ..OpenOptions::default()
            };
            assert_same(
                &volume::open(&p, &named).expect("vtk named"),
                &d,
                sp,
                "vtk named field",
            );
        }
    }
    let p = write(
        dir.path(),
        "f.vtk",
        &vtk_bytes(DIMS, &random_data(VoxelType::U8, 60, 1), true, sp, "a"),
    );
    let missing = OpenOptions {
        field: Some("nope".into()),
        ..OpenOptions::default()
    };
    let e = volume::open(&p, &missing)
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(
        e.contains("no POINT_DATA SCALARS named `nope`") && e.contains("available: a"),
        "{e}"
    );
}

#[test]
fn nifti_scaling_converts_to_float() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    let d = VoxelData::U8((0..60).map(|i| i as u8).collect());
    let no = NiftiOpts {
        slope: 0.5,
        inter: -3.0,
        ..Default::default()
    };
    let p = write(dir.path(), "s.nii", &nifti_bytes(&DIMS, &d, no));
    let h = volume::probe(&p, &o).expect("probe");
    assert_eq!(
        (h.stored_type, h.voxel_type, h.scaling),
        (VoxelType::U8, VoxelType::F32, Some((0.5, -3.0)))
    );
    let v = volume::open(&p, &o).expect("open");
    assert_eq!(
        v.data,
        VoxelData::F32((0..60).map(|i| i as f32 * 0.5 - 3.0).collect())
    );
    // 32-bit integers go to f64 so that no precision is lost.
    let d = VoxelData::I32(vec![i32::MAX; 60]);
    let no = NiftiOpts {
        slope: 2.0,
        inter: 1.0,
        ..Default::default()
    };
    let p = write(dir.path(), "s32.nii", &nifti_bytes(&DIMS, &d, no));
    let v = volume::open(&p, &o).expect("open");
    assert_eq!(
        v.data,
        VoxelData::F64(vec![2.0 * i32::MAX as f64 + 1.0; 60])
    );
    // slope 0 and (1, 0) mean no scaling.
    for (slope, inter) in [(0.0, 5.0), (1.0, 0.0)] {
        let d = VoxelData::U16(vec![7; 60]);
        let p = write(
            dir.path(),
            "n.nii",
            &nifti_bytes(
                &DIMS,
                &d,
                NiftiOpts {
                    slope,
                    inter,
                    ..Default::default()
                },
            ),
        );
        assert_eq!(volume::open(&p, &o).expect("open").data, d);
    }
}

// ---------------------------------------------------------------- errors

fn err_of(p: &Path, o: &OpenOptions) -> VolumeError {
    match volume::open(p, o) {
        Ok(v) => panic!("{} opened (dims {:?}) but should fail", p.display(), v.dims),
        Err(e) => e,
    }
}

fn msg(p: &Path, o: &OpenOptions) -> String {
    let e = err_of(p, o).to_string();
    assert!(
        e.contains(&p.display().to_string()),
        "error must name the file: {e}"
    );
    e
}

#[test]
fn truncated_and_size_mismatch() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    let p = write(dir.path(), "t_4x4x4_uint16le.raw", &[0u8; 100]);
    match err_of(&p, &o) {
        VolumeError::Truncated {
            expected, actual, ..
        } => assert_eq!((expected, actual), (128, 100)),
        e => panic!("wrong error {e}"),
    }
    assert!(msg(&p, &o).contains("expected 128 bytes of voxel data, found 100"));
    let p = write(dir.path(), "m_4x4x4_uint16le.raw", &[0u8; 130]);
    assert!(matches!(
        err_of(&p, &o),
        VolumeError::SizeMismatch {
            expected: 128,
            actual: 130,
            ..
        }
    ));
    let p = write(dir.path(), "g_4x4x4_uint16le.raw.gz", &gzip(&[0u8; 100]));
    assert!(matches!(
        err_of(&p, &o),
        VolumeError::Truncated {
            expected: 128,
            actual: 100,
            ..
        }
    ));
    let p = write(dir.path(), "h_4x4x4_uint16le.raw.gz", &gzip(&[0u8; 140]));
    assert!(matches!(
        err_of(&p, &o),
        VolumeError::SizeMismatch { expected: 128, .. }
    ));
    // Attached NRRD, NIfTI and MetaImage with short data.
    let mut f =
        nrrd_header([4, 4, 4], VoxelType::U16, Endian::Little, "raw", [1.0; 3]).into_bytes();
    f.extend_from_slice(b"\n");
    f.extend_from_slice(&[0u8; 20]);
    let p = write(dir.path(), "t.nrrd", &f);
    assert!(matches!(
        err_of(&p, &o),
        VolumeError::Truncated {
            expected: 128,
            actual: 20,
            ..
        }
    ));
    let mut b = nifti_bytes(
        &[4, 4, 4],
        &VoxelData::U16(vec![1; 64]),
        NiftiOpts::default(),
    );
    b.truncate(b.len() - 1);
    let p = write(dir.path(), "t.nii", &b);
    assert!(matches!(
        err_of(&p, &o),
        VolumeError::Truncated {
            expected: 128,
            actual: 127,
            ..
        }
    ));
    let p = write(dir.path(), "t.nii.gz", &gzip(&b));
    assert!(matches!(err_of(&p, &o), VolumeError::Truncated { .. }));
    let p = write(dir.path(), "t.nii.gz", &gzip(&b[..300]));
    assert!(msg(&p, &o).contains("needs 348"));
    let mut f = mhd_header([4, 4, 4], VoxelType::U8, false, true, [1.0; 3], "LOCAL").into_bytes();
    f.extend_from_slice(&zlib(&[3u8; 10]));
    let p = write(dir.path(), "t.mha", &f);
    assert!(matches!(
        err_of(&p, &o),
        VolumeError::Truncated {
            expected: 64,
            actual: 10,
            ..
        }
    ));
    // A detached NRRD data file with extra bytes means wrong sizes.
    write(dir.path(), "x.raw", &[0u8; 65]);
    let hdr = format!(
        "{}data file: x.raw\n",
        nrrd_header([4, 4, 4], VoxelType::U8, Endian::Little, "raw", [1.0; 3])
    );
    let p = write(dir.path(), "x.nhdr", hdr.as_bytes());
    assert!(matches!(
        err_of(&p, &o),
        VolumeError::SizeMismatch {
            expected: 64,
            actual: 65,
            ..
        }
    ));
    // Missing detached data file.
    let hdr = format!(
        "{}data file: nowhere.raw\n",
        nrrd_header([4, 4, 4], VoxelType::U8, Endian::Little, "raw", [1.0; 3])
    );
    let p = write(dir.path(), "y.nhdr", hdr.as_bytes());
    assert!(err_of(&p, &o).to_string().contains("nowhere.raw"));
}

#[test]
fn unknown_type_encoding_and_fields() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    let base = nrrd_header([2, 2, 2], VoxelType::U8, Endian::Little, "raw", [1.0; 3]);
    let cases = [
        (
            base.replace("type: uchar", "type: quaternion"),
            "field `type`: unknown type `quaternion`",
        ),
        (base.replace("type: uchar", "type: int64"), "64-bit"),
        (
            base.replace("encoding: raw", "encoding: hex"),
            "`hex` is not supported",
        ),
        (
            base.replace("encoding: raw", "encoding: rot13"),
            "unknown encoding `rot13`",
        ),
        (
            base.replace("sizes: 2 2 2", "sizes: 2 2"),
            "field `sizes`: expected 3 positive integers, got `2 2`; a 3D volume needs x y z",
        ),
        (
            base.replace("sizes: 2 2 2", "sizes: 2 0 2"),
            "field `sizes`",
        ),
        (
            base.replace("dimension: 3", "dimension: 2"),
            "field `dimension`: 2",
        ),
        (
            base.replace("type: uchar\n", ""),
            "required field `type` is missing",
        ),
        (
            base.replace("type: uchar", "type: short")
                .replace("endian: little\n", ""),
            "field `endian` is missing",
        ),
        (base.replace("NRRD0004", "NRRX0004"), "NRRD magic"),
        (
            base.replace("dimension: 3", "dimension 3"),
            "neither `field: value`",
        ),
    ];
    for (i, (h, want)) in cases.iter().enumerate() {
        let f = format!("{h}\n\0\0\0\0\0\0\0\0");
        let p = write(dir.path(), &format!("c{i}.nrrd"), f.as_bytes());
        let m = msg(&p, &o);
        assert!(m.contains(want), "case {i}: `{m}` lacks `{want}`");
    }
    let p = write(dir.path(), "noblank.nrrd", base.as_bytes());
    assert!(msg(&p, &o).contains("no `data file`"));
    // NIfTI: unsupported datatype and a NIfTI-2 size with a NIfTI-1 header.
    let mut b = nifti_bytes(&[2, 2, 2], &VoxelData::U8(vec![0; 8]), NiftiOpts::default());
    b[70..72].copy_from_slice(&1024i16.to_le_bytes());
    let p = write(dir.path(), "i64.nii", &b);
    assert!(msg(&p, &o).contains("code 1024 (int64)"));
    b[0..4].copy_from_slice(&540i32.to_le_bytes());
    let p = write(dir.path(), "n2.nii", &b);
    assert!(msg(&p, &o).contains("NIfTI-2"));
    // MetaImage unknown element type, VTK unsupported dataset.
    let h = mhd_header([2, 2, 2], VoxelType::U8, false, false, [1.0; 3], "LOCAL")
        .replace("MET_UCHAR", "MET_LONG_LONG");
    let p = write(
        dir.path(),
        "u.mha",
        format!("{h}\0\0\0\0\0\0\0\0").as_bytes(),
    );
    assert!(msg(&p, &o).contains("field `ElementType`: `MET_LONG_LONG` is not supported"));
    let p = write(
        dir.path(),
        "g.vtk",
        b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET POLYDATA\nPOINTS 0 float\n",
    );
    assert!(msg(&p, &o).contains("`DATASET POLYDATA` is not supported"));
    // Raw without any layout.
    let p = write(dir.path(), "mystery.raw", &[0u8; 8]);
    assert!(msg(&p, &o).contains("no raw layout is known"));
    // Raw name without byte order for a multi-byte type.
    let p = write(dir.path(), "a_2x2x2_int16.raw", &[0u8; 16]);
    assert!(msg(&p, &o).contains("has no byte order"));
    // Sidecar with a typo.
    let p = write(dir.path(), "s.bin", &[0u8; 8]);
    write(dir.path(), "s.json", br#"{"dims":[2,2,2],"typ":"uint8"}"#);
    let m = err_of(&p, &o).to_string();
    assert!(m.contains("s.json") && m.contains("raw sidecar"), "{m}");
}

#[test]
fn zero_and_absurd_dims_refused_before_allocation() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    let unlimited = OpenOptions {
        max_bytes: u64::MAX,
        ..OpenOptions::default()
    };
    // Zero dims in each format.
    let p = write(dir.path(), "z_0x2x2_uint8.raw", &[]);
    assert!(msg(&p, &o).contains("contain 0"));
    let p = write(dir.path(), "z.json.bin", &[]);
    write(
        dir.path(),
        "z.json.bin.json",
        br#"{"dims":[2,0,2],"type":"uint8"}"#,
    );
    assert!(msg(&p, &o).contains("axis 1 is 0"));
    let mut b = nifti_bytes(&[2, 2, 2], &VoxelData::U8(vec![0; 8]), NiftiOpts::default());
    b[44..46].copy_from_slice(&0i16.to_le_bytes());
    let p = write(dir.path(), "z.nii", &b);
    assert!(msg(&p, &o).contains("field `dim[2]`: 0"));
    let h = mhd_header([2, 2, 2], VoxelType::U8, false, false, [1.0; 3], "LOCAL")
        .replace("DimSize = 2 2 2", "DimSize = 2 2 0");
    let p = write(dir.path(), "z.mha", h.as_bytes());
    assert!(msg(&p, &o).contains("field `DimSize`"));
    let p = write(dir.path(), "z.vtk", b"# vtk DataFile Version 3.0\nx\nBINARY\nDATASET STRUCTURED_POINTS\nDIMENSIONS 0 2 2\nPOINT_DATA 0\nSCALARS s float\nLOOKUP_TABLE default\n");
    assert!(msg(&p, &o).contains("axis 0 is 0"));
    // Overflow of 64 bits.
    let h = nrrd_header(
        [4294967296, 4294967296, 4294967296],
        VoxelType::F64,
        Endian::Little,
        "gzip",
        [1.0; 3],
    );
    let p = write(dir.path(), "o.nrrd", format!("{h}\n").as_bytes());
    assert!(msg(&p, &unlimited).contains("overflow"));
    // Uncompressed: a terabyte claimed by 16 bytes fails on the file size, not an allocation.
    let p = write(dir.path(), "big_100000x100000x100_uint8.raw", &[0u8; 16]);
    assert!(matches!(
        err_of(&p, &unlimited),
        VolumeError::Truncated {
            expected: 1_000_000_000_000,
            actual: 16,
            ..
        }
    ));
    // Compressed: the same claim in a gzip stream is read in bounded chunks.
    let mut f = nrrd_header(
        [100000, 100000, 100],
        VoxelType::U8,
        Endian::Little,
        "gzip",
        [1.0; 3],
    )
    .into_bytes();
    f.push(b'\n');
    f.extend_from_slice(&gzip(&[7u8; 1000]));
    let p = write(dir.path(), "bomb.nrrd", &f);
    assert!(matches!(
        err_of(&p, &unlimited),
        VolumeError::Truncated { actual: 1000, .. }
    ));
    // Above the memory limit: refused before reading.
    let small = OpenOptions {
        max_bytes: 1 << 20,
        ..OpenOptions::default()
    };
    let mut f = nrrd_header(
        [128, 128, 128],
        VoxelType::U8,
        Endian::Little,
        "gzip",
        [1.0; 3],
    )
    .into_bytes();
    f.push(b'\n');
    f.extend_from_slice(&gzip(&vec![0u8; 128 * 128 * 128]));
    let p = write(dir.path(), "limit.nrrd", &f);
    assert!(matches!(
        err_of(&p, &small),
        VolumeError::TooLarge {
            needed: 2_097_152,
            limit: 1_048_576,
            ..
        }
    ));
    assert!(volume::open(&p, &o).is_ok());
    // NIfTI scaling counts the converted copy too.
    let d = VoxelData::U8(vec![1; 64 * 64 * 64]);
    let p = write(
        dir.path(),
        "sc.nii",
        &nifti_bytes(
            &[64, 64, 64],
            &d,
            NiftiOpts {
                slope: 2.0,
                ..Default::default()
            },
        ),
    );
    let limit = OpenOptions {
        max_bytes: 64 * 64 * 64 * 4,
        ..OpenOptions::default()
    };
    assert!(matches!(
        err_of(&p, &limit),
        VolumeError::TooLarge {
            needed: 1_310_720,
            ..
        }
    ));
}

#[test]
fn garbage_empty_and_non_utf8() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    for ext in [
        "nrrd", "nhdr", "nii", "nii.gz", "mhd", "mha", "vtk", "raw", "hdr", "xyz",
    ] {
        let p = write(dir.path(), &format!("empty.{ext}"), &[]);
        let _ = msg(&p, &o);
        let garbage: Vec<u8> = (0..4000u32)
            .map(|i| (i.wrapping_mul(2654435761) >> 13) as u8)
            .collect();
        let p = write(dir.path(), &format!("garbage.{ext}"), &garbage);
        let _ = msg(&p, &o);
    }
    let mut f = b"NRRD0004\ncontent: caf\xe9\n".to_vec();
    f.extend_from_slice(b"type: uchar\n");
    let p = write(dir.path(), "latin1.nrrd", &f);
    assert!(msg(&p, &o).contains("not UTF-8"));
    let p = write(
        dir.path(),
        "latin1.mhd",
        b"NDims = 3\nDimSize = 1 1 1\nElementType = MET_UCHAR\nComment = \xff\n",
    );
    assert!(msg(&p, &o).contains("not UTF-8"));
    // A gzip-corrupted stream.
    let mut f =
        nrrd_header([4, 4, 4], VoxelType::U8, Endian::Little, "gzip", [1.0; 3]).into_bytes();
    f.push(b'\n');
    let mut gz = gzip(&[5u8; 64]);
    let n = gz.len();
    for b in &mut gz[10..n - 8] {
        *b ^= 0x5a;
    }
    f.extend_from_slice(&gz);
    let p = write(dir.path(), "corrupt.nrrd", &f);
    let _ = msg(&p, &o);
    // Missing file.
    let p = dir.path().join("absent.nrrd");
    assert!(matches!(err_of(&p, &o), VolumeError::Io { .. }));
}

#[test]
fn bad_spacing_refused_and_overridable() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    let fix = OpenOptions {
        spacing: Some([1.0, 2.0, 3.0]),
        ..OpenOptions::default()
    };
    let d = VoxelData::U8(vec![1; 8]);
    let mut files = Vec::new();
    for (i, s) in ["1 -1 1", "0 1 1", "nan 1 1", "1 1 inf"].iter().enumerate() {
        let h = nrrd_header([2, 2, 2], VoxelType::U8, Endian::Little, "raw", [1.0; 3])
            .replace("spacings: 1 1 1", &format!("spacings: {s}"));
        let mut f = format!("{h}\n").into_bytes();
        f.extend_from_slice(&[1u8; 8]);
        files.push((
            write(dir.path(), &format!("s{i}.nrrd"), &f),
            "field `spacings`",
        ));
        let mut f = mhd_header([2, 2, 2], VoxelType::U8, false, false, [1.0; 3], "LOCAL")
            .replace("ElementSpacing = 1 1 1", &format!("ElementSpacing = {s}"))
            .into_bytes();
        f.extend_from_slice(&[1u8; 8]);
        files.push((
            write(dir.path(), &format!("s{i}.mha"), &f),
            "field `ElementSpacing`",
        ));
        let mut f = format!("# vtk DataFile Version 3.0\nx\nBINARY\nDATASET STRUCTURED_POINTS\nDIMENSIONS 2 2 2\nSPACING {s}\nPOINT_DATA 8\nSCALARS s unsigned_char\nLOOKUP_TABLE default\n").into_bytes();
        f.extend_from_slice(&[1u8; 8]);
        files.push((
            write(dir.path(), &format!("s{i}.vtk"), &f),
            "field `SPACING`",
        ));
        let p = write(dir.path(), &format!("s{i}.dat"), &[1u8; 8]);
        let sv: Vec<&str> = s.split(' ').collect();
        // JSON has no nan/inf: use other invalid values there.
        let js = |x: &str| match x {
            "nan" => "-0.0".to_string(),
            "inf" => "0".to_string(),
            v => v.to_string(),
        };
        let json = format!(
            r#"{{"dims":[2,2,2],"type":"uint8","spacing":[{},{},{}]}}"#,
            js(sv[0]),
            js(sv[1]),
            js(sv[2])
        );
        write(dir.path(), &format!("s{i}.json"), json.as_bytes());
        files.push((p, "spacing"));
    }
    let mut b = nifti_bytes(
        &[2, 2, 2],
        &d,
        NiftiOpts {
            pixdim: [1.0, 0.0, 1.0],
            ..Default::default()
        },
    );
    files.push((write(dir.path(), "s.nii", &b), "field `pixdim[1..3]`"));
    b[84..88].copy_from_slice(&f32::NAN.to_le_bytes());
    files.push((write(dir.path(), "sn.nii", &b), "field `pixdim[1..3]`"));
    for (p, want) in &files {
        let m = msg(p, &o);
        assert!(m.contains(want) && m.contains("--spacing"), "{m}");
        let v = volume::open(p, &fix).unwrap_or_else(|e| panic!("override failed: {e}"));
        assert_eq!(v.spacing, [1.0, 2.0, 3.0]);
    }
}

#[test]
fn non_finite_voxels_rejected_with_first_index() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    let mut v = vec![1.0f32; 60];
    v[1 + 5 * (2 + 4 * 2)] = f32::NAN; // voxel (1, 2, 2)
    v[59] = f32::INFINITY;
    let p = write(
        dir.path(),
        "n_5x4x3_float32le.raw",
        &to_bytes(&VoxelData::F32(v), Endian::Little),
    );
    match err_of(&p, &o) {
        VolumeError::NonFinite {
            count, first, step, ..
        } => assert_eq!((count, first, step), (2, [1, 2, 2], None)),
        e => panic!("wrong error {e}"),
    }
    let m = msg(&p, &o);
    assert!(
        m.contains("2 voxels are NaN or infinite")
            && m.contains("(1, 2, 2)")
            && m.contains("nan_to_num"),
        "{m}"
    );
    // In a 4D NIfTI the step is named too.
    let mut v = vec![0.5f64; 120];
    v[60 + 4] = f64::NEG_INFINITY;
    let p = write(
        dir.path(),
        "n4.nii",
        &nifti_bytes(&[5, 4, 3, 2], &VoxelData::F64(v), NiftiOpts::default()),
    );
    assert!(matches!(
        volume::open_4d(&p, &o),
        Err(VolumeError::NonFinite {
            count: 1,
            first: [4, 0, 0],
            step: Some(1),
            ..
        })
    ));
    // Scaling that overflows f32 is caught as well.
    let d = VoxelData::U16(vec![60000; 60]);
    let p = write(
        dir.path(),
        "ov.nii",
        &nifti_bytes(
            &DIMS,
            &d,
            NiftiOpts {
                slope: 1e35,
                ..Default::default()
            },
        ),
    );
    assert!(matches!(
        err_of(&p, &o),
        VolumeError::NonFinite { count: 60, .. }
    ));
}

#[test]
fn four_d_nrrd_and_metaimage() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    let d = random_data(VoxelType::I16, 120, 9);
    let h = nrrd_header(DIMS, VoxelType::I16, Endian::Big, "gzip", [1.0; 3])
        .replace("dimension: 3", "dimension: 4")
        .replace("sizes: 5 4 3", "sizes: 5 4 3 2")
        .replace("spacings: 1 1 1", "spacings: 1 1 1 nan");
    let mut f = format!("{h}\n").into_bytes();
    f.extend_from_slice(&gzip(&to_bytes(&d, Endian::Big)));
    let p = write(dir.path(), "four.nrrd", &f);
    assert!(msg(&p, &o).contains("4D series of 2 volumes"));
    let s = volume::open_4d(&p, &o).expect("4d nrrd");
    let VoxelData::I16(all) = &d else {
        unreachable!()
    };
    assert_eq!(s.len(), 2);
    assert_eq!(s[0].data, VoxelData::I16(all[..60].to_vec()));
    assert_eq!(s[1].data, VoxelData::I16(all[60..].to_vec()));
    let h = "NDims = 4\nDimSize = 5 4 3 2\nElementType = MET_SHORT\nElementByteOrderMSB = True\nElementDataFile = LOCAL\n";
    let mut f = h.as_bytes().to_vec();
    f.extend_from_slice(&to_bytes(&d, Endian::Big));
    let p = write(dir.path(), "four.mha", &f);
    let s2 = volume::open_4d(&p, &o).expect("4d mha");
    assert_eq!(
        s2.iter().map(|v| v.data.clone()).collect::<Vec<_>>(),
        s.iter().map(|v| v.data.clone()).collect::<Vec<_>>()
    );
    // A component axis is refused.
    let h = nrrd_header(DIMS, VoxelType::I16, Endian::Big, "raw", [1.0; 3])
        .replace("dimension: 3", "dimension: 4")
        .replace("sizes: 5 4 3", "sizes: 3 5 4 3")
        .replace("spacings: 1 1 1", "kinds: vector domain domain domain");
    let p = write(dir.path(), "vec.nrrd", format!("{h}\n").as_bytes());
    assert!(msg(&p, &o).contains("component axis"));
}

#[test]
fn detection_by_content_and_probe_fields() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    let d = random_data(VoxelType::U16, 60, 5);
    let b = nifti_bytes(&DIMS, &d, NiftiOpts::default());
    let p = write(dir.path(), "noext_nifti", &gzip(&b));
    assert_eq!(volume::detect(&p, &o).ok(), Some(FileFormat::Nifti));
    assert_eq!(volume::open(&p, &o).expect("sniffed nii.gz").data, d);
    let mut f = format!(
        "{}\n",
        nrrd_header(DIMS, VoxelType::U16, Endian::Little, "raw", [1.0; 3])
    )
    .into_bytes();
    f.extend_from_slice(&to_bytes(&d, Endian::Little));
    let p = write(dir.path(), "volume.dat", &f);
    let h = volume::probe(&p, &o).expect("sniffed nrrd");
    assert_eq!(h.format, FileFormat::Nrrd);
    assert_eq!(
        (h.data_bytes(), h.memory_bytes(), h.peak_bytes()),
        (120, 120, 120)
    );
    assert_eq!(h.sources.len(), 1);
    assert_eq!(h.endian, Endian::Little);
    let text = h.to_string();
    assert!(
        text.contains("dims:     5 x 4 x 3 (60 voxels)") && text.contains("uint16, little-endian"),
        "{text}"
    );
    // Formats recognized only to be refused clearly.
    let p = write(
        dir.path(),
        "h.vti",
        b"<?xml version=\"1.0\"?>\n<VTKFile type=\"ImageData\">\n",
    );
    assert!(msg(&p, &o).contains("VTK XML"));
    // DICOM is detected by its preamble whatever the name.
    let dcm = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/dicom/emri_small.dcm"
    ))
    .expect("tests/data/dicom/emri_small.dcm");
    let p = write(dir.path(), "mr.img0", &dcm);
    assert_eq!(volume::detect(&p, &o).ok(), Some(FileFormat::Dicom));
    assert_eq!(
        volume::open(&p, &o).ok().map(|v| v.dims),
        Some([64, 64, 10])
    );
}

#[test]
fn nifti_pair_and_file_lists() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    for (k, e) in [Endian::Little, Endian::Big].into_iter().enumerate() {
        let d = random_data(VoxelType::F32, 60, 500 + k as u64);
        let no = NiftiOpts {
            endian: e,
            vox_offset: 0.0,
            pixdim: [2.0, 2.0, 2.0],
            ..Default::default()
        };
        let mut hdr = nifti_bytes(&DIMS, &d, no)[..348].to_vec();
        hdr[344..348].copy_from_slice(b"ni1\0");
        let p = write(dir.path(), &format!("pair{k}.hdr"), &hdr);
        write(dir.path(), &format!("pair{k}.img"), &to_bytes(&d, e));
        assert_same(
            &volume::open(&p, &o).expect("nifti pair"),
            &d,
            [2.0; 3],
            "nifti pair",
        );
    }
    // NRRD `data file: LIST` and MetaImage LIST / pattern: one file per slice.
    let d = random_data(VoxelType::U16, 60, 600);
    let b = to_bytes(&d, Endian::Little);
    for z in 0..3 {
        write(
            dir.path(),
            &format!("slice{z:02}.raw"),
            &b[z * 40..(z + 1) * 40],
        );
    }
    let h = format!(
        "{}data file: LIST\nslice00.raw\nslice01.raw\nslice02.raw\n",
        nrrd_header(DIMS, VoxelType::U16, Endian::Little, "raw", [1.0; 3])
    );
    let p = write(dir.path(), "list.nhdr", h.as_bytes());
    assert_same(
        &volume::open(&p, &o).expect("nrrd LIST"),
        &d,
        [1.0; 3],
        "nrrd LIST",
    );
    let h = mhd_header(
        DIMS,
        VoxelType::U16,
        false,
        false,
        [1.0; 3],
        "LIST\nslice00.raw\nslice01.raw\nslice02.raw",
    );
    let p = write(dir.path(), "list.mhd", h.as_bytes());
    assert_same(
        &volume::open(&p, &o).expect("mhd LIST"),
        &d,
        [1.0; 3],
        "mhd LIST",
    );
    let h = mhd_header(
        DIMS,
        VoxelType::U16,
        false,
        false,
        [1.0; 3],
        "slice%02d.raw 0 2 1",
    );
    let p = write(dir.path(), "pat.mhd", h.as_bytes());
    assert_same(
        &volume::open(&p, &o).expect("mhd pattern"),
        &d,
        [1.0; 3],
        "mhd pattern",
    );
    // A slice file of the wrong size is named in the error.
    write(dir.path(), "slice01.raw", &b[..39]);
    let e = err_of(&p, &o);
    assert!(
        matches!(&e, VolumeError::Truncated { path, expected: 40, actual: 39 } if path.ends_with("slice01.raw")),
        "{e}"
    );
}

#[test]
fn vtk_skips_other_sections() {
    let dir = tempfile::tempdir().expect("tempdir");
    let o = OpenOptions::default();
    // ASCII: FIELD arrays and CELL_DATA scalars before the point scalars; a 3-component
    // SCALARS array that is not a volume; then the wanted one.
    let text = "# vtk DataFile Version 3.0\nmixed\nASCII\nDATASET STRUCTURED_POINTS\nDIMENSIONS 2 2 2\n\
                ASPECT_RATIO 1 2 3\nORIGIN 0 0 0\nCELL_DATA 1\nSCALARS cells float 1\nLOOKUP_TABLE default\n7\n\
                POINT_DATA 8\nFIELD FieldData 2\nA 1 8 int\n1 2 3 4\n5 6 7 8\nB 2 2 double\n1 2 3 4\n\
                SCALARS rgb float 3\nLOOKUP_TABLE default\n0 0 0 1 1 1 2 2 2 3 3 3 4 4 4 5 5 5 6 6 6 7 7 7\n\
                NORMALS n float\n0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1 0 0 1\n\
                SCALARS wanted short\nLOOKUP_TABLE default\n-1 2 -3 4\n-5 6 -7 8\n";
    let p = write(dir.path(), "mixed.vtk", text.as_bytes());
    let v = volume::open(&p, &o).expect("mixed vtk");
    assert_eq!(v.data, VoxelData::I16(vec![-1, 2, -3, 4, -5, 6, -7, 8]));
    assert_eq!(v.spacing, [1.0, 2.0, 3.0]);
    let named = OpenOptions {
        field: Some("cells".into()),
        ..OpenOptions::default()
    };
    let e = msg(&p, &named);
    assert!(
        e.contains("named `cells`") && e.contains("rgb (3 components)") && e.contains("wanted"),
        "{e}"
    );
    // ASCII sections far longer than any header limit are streamed past.
    let big = [50, 50, 50];
    let d = random_data(VoxelType::U8, 125_000, 700);
    let f = vtk_bytes(big, &d, false, [1.0; 3], "s");
    assert!(f.len() > 3 << 20);
    let p = write(dir.path(), "big_ascii.vtk", &f);
    assert_eq!(volume::open(&p, &o).expect("big ascii vtk").data, d);
    // POINT_DATA that disagrees with DIMENSIONS.
    let p = write(
        dir.path(),
        "bad.vtk",
        text.replace("POINT_DATA 8", "POINT_DATA 9").as_bytes(),
    );
    assert!(msg(&p, &o).contains("disagrees with `DIMENSIONS"));
}
