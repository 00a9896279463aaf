//! 4D DICOM read as time series: a folder of single-frame slices that repeat their positions
//! over time (steps told apart by TemporalPositionIdentifier, or by AcquisitionTime alone), the
//! same volumes as one Enhanced MR object (with TemporalPositionIndex, and with repeated stack
//! positions only), and broken folders. The
//! files are `tests/data/dicom/dynamic*` and `broken/dynamic_*`, written by
//! `tools/make-dicom-series.py`; the expected statistics below are what that script prints,
//! and every voxel is checked against the script's formula. Only the CPU device is used.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::support;

use voxmix::series::Series;
use voxmix::volume::{self, OpenOptions, Volume};

/// (min, max, sum, wsum) of the rescaled values of each step of `dynamic/` and
/// `dynamic_enhanced.dcm` (x fastest, slices in position order), as the script prints them.
const DYNAMIC: [(f64, f64, f64, f64); 3] = [
    (50.0, 506.0, 24571.5, 2371538.5),
    (60.0, 536.0, 27128.0, 2617568.0),
    (70.0, 566.0, 29704.0, 2866152.0),
];

/// The same for the 2 steps of 3 slices of `dynamic_acqtime/`.
const ACQTIME: [(f64, f64, f64, f64); 2] = [
    (50.0, 506.0, 22023.0, 1942142.5),
    (60.0, 536.0, 24108.5, 2108808.5),
];

/// The value the script writes at voxel (x, y) of slice k of step t, after rescaling
/// (`dyn_pixels` with RescaleSlope 0.5 and RescaleIntercept -100).
fn expected(x: usize, y: usize, k: usize, t: usize) -> f64 {
    let inside = (2..6).contains(&x) && (1..5).contains(&y) && (1..3).contains(&k);
    let base = if inside { 1200 + 60 * t } else { 300 + 20 * t };
    let stored = base + (x * 7 + y * 5 + k * 3 + t * 11) % 13;
    stored as f64 * 0.5 - 100.0
}

/// (min, max, sum, wsum) with wsum = Σ v · ((i mod 1009) + 1), as the script computes them.
fn stats(v: &Volume) -> (f64, f64, f64, f64) {
    let (mut lo, mut hi, mut s, mut w) = (f64::INFINITY, f64::NEG_INFINITY, 0.0, 0.0);
    for i in 0..v.len() {
        let x = v.value_f64(i);
        lo = lo.min(x);
        hi = hi.max(x);
        s += x;
        w += x * ((i % 1009) + 1) as f64;
    }
    (lo, hi, s, w)
}

/// Every voxel of every step equals the script's value, and the statistics match.
fn check_steps(vols: &[Volume], nz: usize, want: &[(f64, f64, f64, f64)]) {
    assert_eq!(vols.len(), want.len());
    for (t, v) in vols.iter().enumerate() {
        assert_eq!(v.dims, [8, 6, nz], "step {t}");
        assert_eq!(stats(v), want[t], "step {t}");
        for k in 0..nz {
            for y in 0..6 {
                for x in 0..8 {
                    assert_eq!(
                        v.value_f64(v.index(x, y, k)),
                        expected(x, y, k, t),
                        "step {t}, voxel ({x}, {y}, {k})"
                    );
                }
            }
        }
    }
}

fn open_4d(p: &Path) -> Vec<Volume> {
    volume::open_4d(p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"))
}

/// The one-line error of `volume::open_4d` on a broken series.
fn err_4d(p: &Path) -> String {
    match volume::open_4d(p, &OpenOptions::default()) {
        Ok(v) => panic!("{}: read {} steps, expected an error", p.display(), v.len()),
        Err(e) => e.to_string(),
    }
}

fn one_line(m: &str, names: &Path) {
    assert!(!m.contains('\n') && !m.contains("  "), "{m}");
    assert!(m.contains(&names.display().to_string()), "{m}");
}

#[test]
fn folder_with_temporal_positions_is_a_time_series() {
    let p = support::data("dicom/dynamic");
    let h = volume::probe(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(h.format.name(), "DICOM");
    assert_eq!((h.dims, h.steps), ([8, 6, 4], 3));
    assert_eq!(h.voxel_type.name(), "float32");
    assert_eq!(h.spacing, [1.0, 1.25, 3.0]);
    // TriggerTime 0, 400, 800 ms.
    let ts = h.time_spacing.unwrap();
    assert!((ts.value - 0.4).abs() < 1e-9, "{ts:?}");
    assert_eq!(ts.seconds, Some(ts.value));
    let detail = h.detail.clone().unwrap_or_default();
    assert!(
        detail.contains("MR series")
            && detail.contains("4 slices × 3 time steps")
            && detail.contains("TemporalPositionIdentifier"),
        "{detail}"
    );
    check_steps(&open_4d(&p), 4, &DYNAMIC);
    // Not a single volume: the message says how many steps.
    let e = volume::open(&p, &OpenOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("is a 4D series of 3 volumes of 8×6×4"), "{e}");
    one_line(&e, &p);
}

#[test]
fn folder_told_apart_by_acquisition_time() {
    // Each slice has its own AcquisitionTime: the k-th earliest at each position is step k.
    let p = support::data("dicom/dynamic_acqtime");
    let h = volume::probe(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((h.dims, h.steps), ([8, 6, 3], 2));
    let ts = h.time_spacing.unwrap();
    assert!((ts.value - 2.5).abs() < 1e-6, "{ts:?}");
    assert!(h.detail.unwrap_or_default().contains("AcquisitionTime"));
    check_steps(&open_4d(&p), 3, &ACQTIME);
}

#[test]
fn enhanced_object_with_temporal_position_index() {
    let p = support::data("dicom/dynamic_enhanced.dcm");
    let h = volume::probe(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((h.dims, h.steps), ([8, 6, 4], 3));
    assert_eq!(h.voxel_type.name(), "float32");
    assert_eq!(h.spacing, [1.0, 1.25, 3.0]);
    // FrameAcquisitionDateTime 0.4 s apart.
    let ts = h.time_spacing.unwrap();
    assert_eq!(ts.value, 0.4);
    let detail = h.detail.clone().unwrap_or_default();
    assert!(
        detail.contains("12 frame(s) = 4 × 3 time steps")
            && detail.contains("TemporalPositionIndex"),
        "{detail}"
    );
    // The frames are stored shuffled: steps and positions come out in order.
    check_steps(&open_4d(&p), 4, &DYNAMIC);
    let e = volume::open(&p, &OpenOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("is a 4D series of 3 volumes of 8×6×4"), "{e}");
    // The folder and the object are the same series.
    let s = Series::open(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((s.len(), s.dims()), (3, [8, 6, 4]));
}

#[test]
fn enhanced_object_with_repeated_stack_positions() {
    // No TemporalPositionIndex: the 4 positions repeat, FrameAcquisitionDateTime orders the
    // frames at each position (they differ within a step too).
    let p = support::data("dicom/dynamic_enhanced_stacks.dcm");
    let h = volume::probe(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((h.dims, h.steps), ([8, 6, 4], 3));
    assert_eq!(h.time_spacing.unwrap().value, 0.4);
    assert!(h
        .detail
        .unwrap_or_default()
        .contains("by FrameAcquisitionDateTime (0018,9074)"));
    check_steps(&open_4d(&p), 4, &DYNAMIC);
}

#[test]
fn broken_4d_folders_give_one_clear_line() {
    let missing = support::data("dicom/broken/dynamic_missing_slice");
    let e = err_4d(&missing);
    assert!(
        e.contains("time step 1 (TemporalPositionIdentifier 2) has 2 slices, the others 3")
            && e.contains("none at 13.0000 along the slice normal (step 0 has MR0001.dcm there)"),
        "{e}"
    );
    one_line(&e, &missing);
    let count = support::data("dicom/broken/dynamic_wrong_count");
    let e = err_4d(&count);
    assert!(
        e.contains("NumberOfTemporalPositions (0020,0105) is 3") && e.contains("2 time steps"),
        "{e}"
    );
    one_line(&e, &count);
    // The same through probe (info) and the series commands.
    for p in [&missing, &count] {
        let a = volume::probe(p, &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        let b = Series::open(p, &OpenOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert_eq!(a, b);
        one_line(&b, p);
    }
}

#[test]
fn repeated_positions_without_time_steps_are_duplicates() {
    // A slice twice under another name: with AcquisitionTime, and without any time field.
    for (src, file, want) in [
        (
            "dicom/dynamic_acqtime",
            "MR0003.dcm",
            "with the same AcquisitionTime (0008,0032); the folder holds duplicates",
        ),
        (
            "dicom/ct_series",
            "IM0004.dcm",
            "no field tells time steps apart",
        ),
    ] {
        let from = support::data(src);
        let names: Vec<String> = std::fs::read_dir(&from)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        let refs: Vec<&str> = names.iter().map(String::as_str).collect();
        let (_keep, p) = copy_into(&from, &refs);
        std::fs::copy(from.join(file), p.join(format!("copy_of_{file}"))).unwrap();
        let e = err_4d(&p);
        assert!(
            e.contains(want) && e.contains(&format!("copy_of_{file}")),
            "{e}"
        );
        one_line(&e, &p);
    }
}

/// Copies `files` of `from` into a fresh temporary folder.
fn copy_into(from: &Path, files: &[&str]) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    for f in files {
        std::fs::copy(from.join(f), dir.path().join(f)).unwrap();
    }
    let p = dir.path().to_path_buf();
    (dir, p)
}

#[test]
fn single_step_folder_is_one_volume_as_before() {
    // The first three files of the (unshuffled) broken folders are step 0, complete: one
    // volume, although they carry time fields (and NumberOfTemporalPositions 3).
    for src in [
        "dicom/broken/dynamic_missing_slice",
        "dicom/broken/dynamic_wrong_count",
    ] {
        let (_keep, p) = copy_into(
            &support::data(src),
            &["MR0000.dcm", "MR0001.dcm", "MR0002.dcm"],
        );
        let h = volume::probe(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((h.dims, h.steps, h.time_spacing), ([8, 6, 3], 1, None));
        let detail = h.detail.unwrap_or_default();
        assert!(
            detail.contains("3 slices") && !detail.contains("time steps"),
            "{detail}"
        );
        let v = volume::open(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        check_steps(&[v], 3, &[stats_of_step0(3)]);
    }
    // The 3D CT series is unchanged.
    let ct = volume::open(&support::data("dicom/ct_series"), &OpenOptions::default())
        .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(ct.dims, [24, 20, 6]);
}

/// Statistics of step 0 with `nz` slices, from the script's formula.
fn stats_of_step0(nz: usize) -> (f64, f64, f64, f64) {
    let mut v = Vec::new();
    for k in 0..nz {
        for y in 0..6 {
            for x in 0..8 {
                v.push(expected(x, y, k, 0));
            }
        }
    }
    let vol = Volume {
        dims: [8, 6, nz],
        spacing: [1.0; 3],
        data: volume::VoxelData::F64(v),
        source: String::new(),
    };
    stats(&vol)
}

#[test]
fn series_open_info_and_fit_on_the_cpu() {
    let p = support::data("dicom/dynamic");
    let s = Series::open(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((s.len(), s.dims()), (3, [8, 6, 4]));
    assert!(s.step_name(2).ends_with("dynamic[2]"), "{}", s.step_name(2));
    let vols = open_4d(&p);
    for t in 0..3 {
        assert_eq!(*s.load(t).unwrap(), vols[t], "step {t}");
    }
    // `voxmix info` describes the steps and their spacing.
    let info = Command::new(env!("CARGO_BIN_EXE_voxmix"))
        .arg("info")
        .arg(&p)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(
        info.status.success(),
        "{}",
        String::from_utf8_lossy(&info.stderr)
    );
    assert!(text.contains("8 x 6 x 4 (192 voxels), 3 steps"), "{text}");
    assert!(text.contains("time:     3 steps, 0.4 s apart"), "{text}");
    assert!(text.contains("a time series of 3 volumes"), "{text}");
    // `voxmix series fit` end to end on the CPU device.
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_voxmix"))
        .args(["--device", "cpu", "series", "fit"])
        .arg(&p)
        .args(["-k", "2", "--bins", "16", "-o"])
        .arg(dir.path().join("models"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let idx: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("models/index.json")).unwrap())
            .unwrap();
    assert_eq!(idx["steps"].as_array().unwrap().len(), 3);
    assert!(
        idx["sources"][1].as_str().unwrap().ends_with("dynamic[1]"),
        "{}",
        idx["sources"]
    );
    assert!(dir.path().join("models/step_002.json").is_file());
}
