//! voxmix against peer libraries on real files: the test corpora of nibabel and pynrrd, a
//! NIfTI-2 pair made with nibabel, a DICOM CT series made with pydicom and pydicom's
//! Enhanced-MR example (`tests/data/README.md` gives origins and licenses).
//!
//! `tests/data/corpus_expected.json` holds what the peers read (written by
//! `tools/peers/corpus_expect.py`): dims, stored type, spacing, NaN count, min/max and three
//! checksums of the values in x-fastest order. voxmix must read every file alike, and refuse
//! with a one-line message naming the file every file that the peer refuses.

use std::path::{Path, PathBuf};

use serde_json::Value;
use voxmix::volume::{self, InvalidPolicy, OpenOptions, Volume, VolumeError};

fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(rel)
}

fn expected() -> serde_json::Map<String, Value> {
    let text = std::fs::read_to_string(data("corpus_expected.json"))
        .unwrap_or_else(|e| panic!("tests/data/corpus_expected.json: {e}"));
    match serde_json::from_str(&text) {
        Ok(Value::Object(m)) => m,
        other => panic!("corpus_expected.json is not an object: {other:?}"),
    }
}

fn masked() -> OpenOptions {
    OpenOptions {
        invalid: InvalidPolicy::Mask,
        ..OpenOptions::default()
    }
}

/// Files a peer reads that voxmix refuses by design, and what its message must say.
const VOXMIX_REFUSES: [(&str, &str); 4] = [
    ("pynrrd/test1d_ascii.nrrd", "field `dimension`: 1"),
    ("pynrrd/test2d_ascii.nrrd", "field `dimension`: 2"),
    ("pynrrd/test_customFields.nrrd", "field `dimension`: 1"),
    ("nibabel/row_major.dconn.nii", "components per voxel"),
];

fn f64_of(e: &Value, k: &str) -> f64 {
    e[k].as_f64()
        .unwrap_or_else(|| panic!("expected value `{k}` missing in {e}"))
}

/// The peer's statistics recomputed from voxmix's volumes (x fastest, steps in order).
struct Stats {
    invalid: u64,
    min: f64,
    max: f64,
    sum: f64,
    sum_sq: f64,
    wsum: f64,
}

fn stats(vols: &[Volume]) -> Stats {
    let mut s = Stats {
        invalid: 0,
        min: f64::INFINITY,
        max: f64::NEG_INFINITY,
        sum: 0.0,
        sum_sq: 0.0,
        wsum: 0.0,
    };
    let mut i = 0u64;
    for v in vols {
        for idx in 0..v.len() {
            let x = v.value_f64(idx);
            if x.is_finite() {
                s.min = s.min.min(x);
                s.max = s.max.max(x);
                s.sum += x;
                s.sum_sq += x * x;
                s.wsum += (i % 1009 + 1) as f64 * x;
            } else {
                s.invalid += 1;
            }
            i += 1;
        }
    }
    s
}

fn close(a: f64, b: f64, rel: f64, scale: f64) -> bool {
    (a - b).abs() <= rel * scale.max(1.0)
}

#[test]
fn every_file_the_peers_read_reads_alike() {
    let exp = expected();
    let mut checked = Vec::new();
    for (rel, e) in &exp {
        if e.get("peer_error").is_some() || VOXMIX_REFUSES.iter().any(|(r, _)| r == rel) {
            continue;
        }
        let p = data(rel);
        let h = volume::probe(&p, &masked()).unwrap_or_else(|err| panic!("{rel}: probe: {err}"));
        let vols = volume::open_4d(&p, &masked()).unwrap_or_else(|err| panic!("{rel}: {err}"));
        let shape: Vec<usize> = e["shape"]
            .as_array()
            .map(|a| {
                a.iter()
                    .filter_map(|x| x.as_u64())
                    .map(|x| x as usize)
                    .collect()
            })
            .unwrap_or_default();
        let mut s4 = shape.clone();
        s4.resize(4, 1);
        assert_eq!(h.dims, [s4[0], s4[1], s4[2]], "{rel}: dims");
        assert_eq!(h.steps, s4[3], "{rel}: steps");
        assert_eq!(vols.len(), s4[3], "{rel}: volumes");
        assert_eq!(
            h.stored_type.name(),
            e["stored_type"].as_str().unwrap_or(""),
            "{rel}: stored type"
        );
        if let Some(sp) = e.get("spacing").and_then(|s| s.as_array()) {
            for (a, want) in sp.iter().filter_map(|x| x.as_f64()).enumerate() {
                assert!(
                    close(h.spacing[a], want, 1e-6, want),
                    "{rel}: spacing[{a}] {} vs peer {want}",
                    h.spacing[a]
                );
            }
        }
        if let Some(t) = e.get("time_spacing").and_then(|t| t.as_f64()) {
            let ts = h.time_spacing.map(|t| t.value);
            assert_eq!(ts, Some(t), "{rel}: time spacing");
        }
        let scaled = e["scaled"].as_bool().unwrap_or(false);
        // Scaled 8/16-bit data is F32 in voxmix, f64 in the peers.
        let rel_tol = if scaled { 1e-6 } else { 1e-12 };
        let s = stats(&vols);
        assert_eq!(
            s.invalid,
            e["invalid"].as_u64().unwrap_or(u64::MAX),
            "{rel}: NaN/Inf count"
        );
        let n = s4.iter().product::<usize>() as f64;
        let peak = f64_of(e, "max").abs().max(f64_of(e, "min").abs());
        assert!(
            close(s.min, f64_of(e, "min"), rel_tol, peak),
            "{rel}: min {} vs {}",
            s.min,
            e["min"]
        );
        assert!(
            close(s.max, f64_of(e, "max"), rel_tol, peak),
            "{rel}: max {} vs {}",
            s.max,
            e["max"]
        );
        assert!(
            close(s.sum, f64_of(e, "sum"), rel_tol, peak * n),
            "{rel}: sum {} vs {}",
            s.sum,
            e["sum"]
        );
        assert!(
            close(
                s.sum_sq,
                f64_of(e, "sum_sq"),
                2.0 * rel_tol,
                peak * peak * n
            ),
            "{rel}: sum of squares {} vs {}",
            s.sum_sq,
            e["sum_sq"]
        );
        assert!(
            close(s.wsum, f64_of(e, "wsum"), rel_tol, 1009.0 * peak * n),
            "{rel}: order-weighted sum {} vs {}",
            s.wsum,
            e["wsum"]
        );
        if s.invalid > 0 {
            // The default policy still refuses them, with the peer's count.
            match volume::open_4d(&p, &OpenOptions::default()) {
                Err(VolumeError::NonFinite { count, .. }) => assert_eq!(count, s.invalid, "{rel}"),
                other => {
                    panic!("{rel}: expected NonFinite under InvalidPolicy::Error, got {other:?}")
                }
            }
        }
        checked.push(rel.clone());
    }
    for named in [
        "nibabel/resampled_anat_moved.nii",
        "nibabel/example_nifti2.nii.gz",
        "made/nifti2_pair.hdr",
        "pynrrd/BallBinary30x30x30_bz2.nrrd",
        "nibabel/example4d.nii.gz",
        "nibabel/functional.nii",
        "dicom/ct_series",
        "dicom/emri_small.dcm",
    ] {
        assert!(
            checked.iter().any(|c| c == named),
            "{named} not checked: {checked:?}"
        );
    }
    assert!(checked.len() >= 19, "only {} files checked", checked.len());
}

#[test]
fn files_the_peers_refuse_are_refused_in_one_line() {
    let exp = expected();
    let mut n = 0;
    for (rel, e) in &exp {
        let Some(why) = e.get("peer_error").and_then(|v| v.as_str()) else {
            continue;
        };
        let p = data(rel);
        let err = match volume::open_4d(&p, &masked()) {
            Ok(v) => panic!(
                "{rel}: the peer refuses it ({why}) but voxmix read {} volume(s)",
                v.len()
            ),
            Err(err) => err.to_string(),
        };
        assert!(
            !err.contains('\n'),
            "{rel}: message has several lines: {err}"
        );
        // It names the file at fault: the one given, or the data file its header points to.
        let folder = p
            .parent()
            .map(|d| d.display().to_string())
            .unwrap_or_default();
        assert!(
            err.starts_with(&folder),
            "{rel}: message does not name the file: {err}"
        );
        // Where the peer reads the header (a .hdr without its .img), voxmix's header agrees.
        if let (Ok(h), Some(shape)) = (volume::probe(&p, &masked()), e.get("shape")) {
            let s: Vec<usize> = shape
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|x| x.as_u64())
                        .map(|x| x as usize)
                        .collect()
                })
                .unwrap_or_default();
            assert_eq!(h.dims.to_vec(), s[..3].to_vec(), "{rel}: header dims");
            assert_eq!(
                h.stored_type.name(),
                e["stored_type"].as_str().unwrap_or(""),
                "{rel}"
            );
        }
        n += 1;
    }
    assert!(n >= 5, "only {n} refused files");
    let e = volume::open_4d(&data("nibabel/nifti2.hdr"), &masked())
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
    assert!(e.contains(".img"), "{e}");
}

#[test]
fn files_voxmix_refuses_by_design_say_why() {
    for (rel, what) in VOXMIX_REFUSES {
        let e = volume::open_4d(&data(rel), &masked())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains(what) && !e.contains('\n'), "{rel}: {e}");
    }
}

#[test]
fn nan_voxels_are_masked_and_counted() {
    let p = data("nibabel/resampled_anat_moved.nii");
    let v = volume::open(&p, &masked()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(v.invalid_count(), 153);
    let mask = v.validity().unwrap_or_default();
    assert_eq!(mask.iter().filter(|&&ok| !ok).count(), 153);
    let (lo, hi) = v.value_range();
    assert!(lo.is_finite() && hi.is_finite() && lo < hi);
    let d = volume::describe(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    let text = d.to_string();
    assert!(text.contains("153 NaN/Inf voxels"), "{text}");
}

#[test]
fn describe_names_steps_time_and_commands() {
    let d = volume::describe(&data("nibabel/example4d.nii.gz"), &OpenOptions::default())
        .unwrap_or_else(|e| panic!("{e}"));
    let text = d.to_string();
    assert_eq!(d.header.steps, 2);
    assert!(text.contains("time:     2 steps, 2000 s apart"), "{text}");
    assert!(text.contains("voxmix series fit"), "{text}");
    let j = d.to_json();
    assert_eq!(j["steps"], 2);
    assert_eq!(j["dims"], serde_json::json!([128, 96, 24]));
    let d = volume::describe(
        &data("nibabel/example_nifti2.nii.gz"),
        &OpenOptions::default(),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(d.header.format.name(), "NIfTI-2");
    let d = volume::describe(
        &data("pynrrd/BallBinary30x30x30_bz2.nrrd"),
        &OpenOptions::default(),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let text = d.to_string();
    assert!(
        text.contains("bzip2 encoding") && text.contains("voxmix fit"),
        "{text}"
    );
    // Header only: the voxels are missing, the header is still described.
    let d = volume::describe(&data("nibabel/nifti2.hdr"), &OpenOptions::default());
    assert!(d.is_err(), "a .hdr without .img has no data source");
}

#[test]
fn cli_info_describes_a_4d_file() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_voxmix"))
        .args(["info"])
        .arg(data("nibabel/functional.nii"))
        .output()
        .unwrap_or_else(|e| panic!("voxmix: {e}"));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("17 x 21 x 3") && text.contains("20 steps"),
        "{text}"
    );
    assert!(text.contains("time:     20 steps, 2 s apart"), "{text}");
    assert!(
        text.contains("commands: a time series of 20 volumes"),
        "{text}"
    );
}

fn dicom_err(rel: &str, opts: &OpenOptions) -> String {
    match volume::open(&data(rel), opts) {
        Ok(v) => panic!("{rel}: read {:?}, expected an error", v.dims),
        Err(e) => e.to_string(),
    }
}

#[test]
fn dicom_series_geometry_and_values() {
    let p = data("dicom/ct_series");
    let h = volume::probe(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(h.format.name(), "DICOM");
    assert_eq!(h.dims, [24, 20, 6]);
    // Rescaled 16-bit CT values are float32 in memory.
    assert_eq!(h.voxel_type.name(), "float32");
    assert!((h.spacing[0] - 0.8).abs() < 1e-9 && (h.spacing[1] - 0.7).abs() < 1e-9);
    assert!((h.spacing[2] - 2.5).abs() < 1e-5, "{:?}", h.spacing);
    let detail = h.detail.clone().unwrap_or_default();
    assert!(
        detail.contains("CT series") && detail.contains("6 slices"),
        "{detail}"
    );
    let v = volume::open(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    // Slice k of the phantom has soft tissue 40 + 7k HU (+ a pattern below 17) at its centre:
    // the slices come out in position order although the file names are shuffled.
    for k in 0..6 {
        let c = v.value_f64(v.index(12, 10, k));
        let base = 40.0 + 7.0 * k as f64;
        assert!(c >= base && c < base + 17.0, "slice {k}: centre {c}");
    }
}

#[test]
fn dicom_broken_series_give_one_clear_line() {
    let o = OpenOptions::default();
    let gap = dicom_err("dicom/broken/gap", &o);
    assert!(
        gap.contains("a gap") && gap.contains("1 slice(s) missing"),
        "{gap}"
    );
    let mixed = dicom_err("dicom/broken/mixed_orientation", &o);
    assert!(
        mixed.contains("mixed orientations") && mixed.contains("s2.dcm"),
        "{mixed}"
    );
    let two = dicom_err("dicom/broken/two_series", &o);
    assert!(
        two.contains("2 series") && two.contains("--series-uid"),
        "{two}"
    );
    let j2k = dicom_err("dicom/broken/jpeg2000.dcm", &o);
    assert!(
        j2k.contains("JPEG 2000") && j2k.contains("1.2.840.10008.1.2.4.90"),
        "{j2k}"
    );
    for m in [&gap, &mixed, &two, &j2k] {
        assert!(!m.contains('\n'), "{m}");
    }
    // --series-uid picks one of the two.
    let pick = OpenOptions {
        series_uid: Some("1.2.826.0.1.3680043.8.498.7311.6".into()),
        ..OpenOptions::default()
    };
    let v = volume::open(&data("dicom/broken/two_series"), &pick).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(v.dims, [8, 8, 2]);
    let wrong = OpenOptions {
        series_uid: Some("1.2.3".into()),
        ..OpenOptions::default()
    };
    let e = dicom_err("dicom/broken/two_series", &wrong);
    assert!(e.contains("no series with SeriesInstanceUID 1.2.3"), "{e}");
}

#[test]
fn dicom_multiframe_mr() {
    let p = data("dicom/emri_small.dcm");
    let h = volume::probe(&p, &OpenOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((h.dims, h.steps), ([64, 64, 10], 1));
    assert_eq!(h.voxel_type.name(), "uint16");
    // No pixel measures in this object: in-plane spacing 1, SpacingBetweenSlices 1.2.
    assert_eq!(h.spacing, [1.0, 1.0, 1.2]);
}

#[test]
fn cpu_features_leave_masked_voxels_out() {
    let v = volume::open(&data("nibabel/resampled_anat_moved.nii"), &masked())
        .unwrap_or_else(|e| panic!("{e}"));
    let f =
        voxmix::features::compute_features_f64(&v, None, None).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(f.invalid_count(), 153);
    assert!(f.data.iter().all(|x| x[0].is_finite() && x[1].is_finite()));
    assert!(f.norm.gmax.is_finite() && f.norm.gmax > 0.0);
    let (lo, hi) = v.value_range();
    assert_eq!((f.norm.vmin, f.norm.vmax), (lo, hi));
    let h = f.histogram([16, 16]);
    assert_eq!(h.total(), (v.len() - 153) as f64);
    assert_eq!(f.valid_points().len(), v.len() - 153);
    // Without missing voxels nothing is masked.
    let w =
        volume::open(&data("nibabel/anatomical.nii"), &masked()).unwrap_or_else(|e| panic!("{e}"));
    let g =
        voxmix::features::compute_features_f64(&w, None, None).unwrap_or_else(|e| panic!("{e}"));
    assert!(g.valid.is_none());
    assert_eq!(g.histogram([8, 8]).total(), w.len() as f64);
}
