//! The main commands end to end through the binary (lavapipe, validation on): `fit` writes a
//! model whose log-likelihood is recomputed independently, `histogram --model` draws it,
//! `render` writes the image, and bad input fails with one line and no output file.

use crate::support;

use std::process::Command;

use support::HEADSQ;

fn voxmix() -> Command {
    Command::new(env!("CARGO_BIN_EXE_voxmix"))
}

#[test]
fn fit_histogram_render_end_to_end() {
    let d = tempfile::tempdir().expect("tempdir");
    let model = d.path().join("m.json");
    let out = voxmix()
        .args(["--validation", "fit", HEADSQ, "-k", "3", "-o"])
        .arg(&model)
        .output()
        .expect("run");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m = voxmix::gmm::model::Model::load(&model).expect("valid model");
    assert_eq!(m.components.len(), 3);
    // The file's log-likelihood per voxel against an independent f64 evaluation.
    let vol =
        voxmix::volume::open(std::path::Path::new(HEADSQ), &Default::default()).expect("volume");
    let f = voxmix::features::compute_features_f64(&vol, None, None).expect("features");
    let pts: Vec<[f64; 2]> = f.data.clone();
    let ll = voxmix::gmm::exact_loglik_per_voxel(&pts, &m.mixture().expect("mixture")).expect("ll");
    let reported = m.fit.as_ref().expect("fit").log_likelihood_per_voxel;
    assert!(
        (ll - reported).abs() < 1e-4,
        "file says {reported}, recomputed {ll}"
    );

    let png = d.path().join("h.png");
    let out = voxmix()
        .args(["histogram", HEADSQ, "--model"])
        .arg(&model)
        .arg("-o")
        .arg(&png)
        .output()
        .expect("run");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let plain = d.path().join("h0.png");
    let out = voxmix()
        .args(["histogram", HEADSQ, "-o"])
        .arg(&plain)
        .output()
        .expect("run");
    assert!(out.status.success());
    // The ellipses change the picture.
    assert_ne!(
        std::fs::read(&png).expect("png"),
        std::fs::read(&plain).expect("png")
    );

    let img = d.path().join("r.png");
    let out = voxmix()
        .args(["--validation", "render", HEADSQ, "--model"])
        .arg(&model)
        .args(["--width", "48", "--height", "40", "-o"])
        .arg(&img)
        .output()
        .expect("run");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let decoded = image::open(&img).expect("png").to_rgb8();
    assert_eq!(decoded.dimensions(), (48, 40));
}

#[test]
fn bad_input_fails_cleanly_without_output() {
    let d = tempfile::tempdir().expect("tempdir");
    let garbage = d.path().join("bad.nii");
    std::fs::write(&garbage, vec![7u8; 500]).expect("write");
    for args in [
        vec!["histogram".to_string(), garbage.display().to_string()],
        vec!["fit".into(), HEADSQ.into(), "-k".into(), "0".into()],
        vec![
            "render".into(),
            HEADSQ.into(),
            "--model".into(),
            garbage.display().to_string(),
        ],
    ] {
        let target = d.path().join("out.png");
        let out = voxmix()
            .args(&args)
            .arg("-o")
            .arg(&target)
            .output()
            .expect("run");
        assert_eq!(out.status.code(), Some(1), "{args:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.starts_with("voxmix: error: ") && err.trim_end().lines().count() == 1,
            "{args:?}: {err}"
        );
        assert!(!err.contains("panicked"), "{err}");
        assert!(!target.exists(), "{args:?} left an output file");
    }
}
