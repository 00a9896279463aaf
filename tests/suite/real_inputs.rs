//! Clinical inputs end to end through the binary (lavapipe, validation on): the DICOM CT
//! series and the Enhanced multi-frame MR object fit and render, and a 4D DICOM series fitted
//! with a mask file leaves the same voxels out of every step.
//! Guards: `volume::dicom`, `volume::mask`, `series`, `app::{fit, render, series::fit}`.

use crate::support;

use std::process::Command;

use support::formats::{nrrd_header, write};
use voxmix::volume::{Endian, VoxelType};

fn voxmix() -> Command {
    Command::new(env!("CARGO_BIN_EXE_voxmix"))
}

fn ok(out: &std::process::Output) {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A DICOM CT series (a folder of slices) and a multi-frame MR object: `fit` writes a model
/// whose log-likelihood is the f64 one of the same voxels, and `render` writes a non-blank
/// image from it.
#[test]
fn dicom_ct_series_and_multiframe_mr_fit_and_render() {
    let d = tempfile::tempdir().expect("tempdir");
    for (rel, k) in [("dicom/ct_series", "2"), ("dicom/emri_small.dcm", "3")] {
        let input = support::data(rel);
        let model = d.path().join("m.json");
        let out = voxmix()
            .args(["--validation", "fit"])
            .arg(&input)
            .args(["-k", k, "-o"])
            .arg(&model)
            .output()
            .expect("run");
        ok(&out);
        let m = voxmix::gmm::model::Model::load(&model).expect("model");
        assert_eq!(m.components.len(), k.parse::<usize>().expect("k"));
        let vol = voxmix::volume::open(&input, &Default::default()).expect("volume");
        let f = voxmix::features::compute_features_f64(&vol, None, None).expect("features");
        let ll = voxmix::gmm::exact_loglik_per_voxel(&f.data, &m.mixture().expect("mixture"))
            .expect("ll");
        let reported = m.fit.as_ref().expect("fit").log_likelihood_per_voxel;
        assert!(
            (ll - reported).abs() < 1e-4,
            "{rel}: file says {reported}, recomputed {ll}"
        );
        let png = d.path().join("r.png");
        let out = voxmix()
            .args(["--validation", "render"])
            .arg(&input)
            .arg("--model")
            .arg(&model)
            .args(["--width", "64", "--height", "64", "-o"])
            .arg(&png)
            .output()
            .expect("run");
        ok(&out);
        let img = image::open(&png).expect("png").to_rgba8();
        assert!(
            img.pixels().any(|p| p[0] > 2 || p[1] > 2 || p[2] > 2),
            "{rel}: blank rendering"
        );
    }
}

/// `series fit --mask` on the 4D DICOM fixture (3 steps of 8×6×4): every step's model reports
/// the mask's outside voxels as masked and the rest as used.
#[test]
fn series_fit_with_a_mask_leaves_the_same_voxels_out_of_every_step() {
    let d = tempfile::tempdir().expect("tempdir");
    let dims = [8usize, 6, 4];
    // Outside: the first two x columns of every row (2·6·4 = 48 voxels).
    let mask: Vec<u8> = (0..dims[0] * dims[1] * dims[2])
        .map(|i| u8::from(i % dims[0] >= 2))
        .collect();
    let outside = mask.iter().filter(|&&m| m == 0).count() as u64;
    // The mask must be on the series' grid: dims and spacing of step 0.
    let steps =
        voxmix::volume::open_4d(&support::data("dicom/dynamic"), &Default::default()).expect("4d");
    assert_eq!(steps.len(), 3);
    assert_eq!(steps[0].dims, dims, "fixture grid");
    let mut bytes =
        nrrd_header(dims, VoxelType::U8, Endian::Little, "raw", steps[0].spacing).into_bytes();
    bytes.push(b'\n');
    bytes.extend_from_slice(&mask);
    let mask_path = write(d.path(), "mask.nrrd", &bytes);
    let models = d.path().join("models");
    let out = voxmix()
        .args(["--device", "cpu", "series", "fit"])
        .arg(support::data("dicom/dynamic"))
        .arg("--mask")
        .arg(&mask_path)
        .args(["-k", "2", "--bins", "16", "-o"])
        .arg(&models)
        .output()
        .expect("run");
    ok(&out);
    for s in 0..3 {
        let m = voxmix::gmm::model::Model::load(&models.join(format!("step_{s:03}.json")))
            .expect("step model");
        let f = m.fit.as_ref().expect("fit");
        assert_eq!(f.voxels_masked, Some(outside), "step {s}");
        assert_eq!(f.voxels_used, Some(mask.len() as u64 - outside), "step {s}");
    }
}
