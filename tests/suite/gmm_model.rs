//! Model files: round trip, atomic save, and one test per invalid field.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use std::path::Path;

use voxmix::gmm::model::{default_color, FeatureSpace, Model};
use voxmix::gmm::{Gaussian2, GmmError, Mixture};

fn model() -> Model {
    let mix = Mixture::new(
        vec![0.7, 0.3],
        vec![
            Gaussian2::new([0.42, 0.1], [0.004, 0.0007, 0.002]).unwrap(),
            Gaussian2::new([0.8, 0.3], [0.001, 0.0, 0.003]).unwrap(),
        ],
    )
    .unwrap();
    Model::from_mixture(&mix, FeatureSpace::value_gradient([0.0, 255.0], 0.37), None)
}

fn json(m: &Model) -> serde_json::Value {
    serde_json::to_value(m).unwrap()
}

/// Writes `v` to a temp file and loads it; returns the error's field.
fn field_error(v: serde_json::Value) -> String {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.json");
    std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
    match Model::load(&p) {
        Err(GmmError::Model { field, path, what }) => {
            assert!(path.ends_with("m.json"));
            assert!(!what.is_empty());
            field
        }
        other => panic!("expected a field error, got {other:?}"),
    }
}

#[test]
fn round_trip() {
    let m = model();
    assert_eq!(m.components[0].name, "c0");
    assert_eq!(m.components[1].opacity, 0.3);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("model.json");
    m.save(&p).unwrap();
    let back = Model::load(&p).unwrap();
    assert_eq!(back, m);
    let mix = back.mixture().unwrap();
    assert_eq!(mix.comps[0].cov, [0.004, 0.0007, 0.002]);
    // Only the model file is in the folder: no temporary left behind.
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

#[test]
fn minimal_spec_example_loads_and_names_are_filled() {
    let text = r#"{"format": "voxmix-model", "version": 1,
      "feature_space": {"axes": ["value", "gradient_magnitude"], "value_range": [0, 255], "gradient_max": 0.5},
      "components": [{"weight": 1.0, "mean": [0.42, 0.10], "covariance": [[0.004, 0.0007], [0.0007, 0.002]],
        "color": [0.9, 0.3, 0.2], "opacity": 0.31}]}"#;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.json");
    std::fs::write(&p, text).unwrap();
    let m = Model::load(&p).unwrap();
    assert_eq!(m.components[0].name, "c0");
    assert!(m.components[0].visible);
}

#[test]
fn missing_file_names_the_path() {
    match Model::load(Path::new("/nonexistent/dir/model.json")) {
        Err(GmmError::Io { path, .. }) => assert!(path.contains("/nonexistent/dir/model.json")),
        other => panic!("{other:?}"),
    }
}

#[test]
fn malformed_json() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.json");
    std::fs::write(&p, b"{\"format\": \"voxmix-model\", ").unwrap();
    assert!(matches!(Model::load(&p), Err(GmmError::Model { .. })));
    let mut v = json(&model());
    v.as_object_mut().unwrap().remove("components");
    assert_eq!(field_error(v), "(document)");
}

#[test]
fn invalid_format() {
    let mut v = json(&model());
    v["format"] = "something-else".into();
    assert_eq!(field_error(v), "format");
}

#[test]
fn invalid_version() {
    let mut v = json(&model());
    v["version"] = 2.into();
    assert_eq!(field_error(v), "version");
}

#[test]
fn invalid_value_range() {
    let mut v = json(&model());
    v["feature_space"]["value_range"] = serde_json::json!([3.0, 3.0]);
    assert_eq!(field_error(v), "feature_space.value_range");
}

#[test]
fn invalid_gradient_max() {
    let mut v = json(&model());
    v["feature_space"]["gradient_max"] = (-1.0).into();
    assert_eq!(field_error(v), "feature_space.gradient_max");
}

#[test]
fn invalid_empty_components() {
    let mut v = json(&model());
    v["components"] = serde_json::json!([]);
    assert_eq!(field_error(v), "components");
}

#[test]
fn invalid_negative_weight() {
    let mut v = json(&model());
    v["components"][1]["weight"] = (-0.3).into();
    assert_eq!(field_error(v), "components[1].weight");
}

#[test]
fn invalid_weight_sum() {
    let mut v = json(&model());
    v["components"][1]["weight"] = 0.2.into();
    assert_eq!(field_error(v), "components[].weight");
}

#[test]
fn weight_sum_within_tolerance_is_renormalized() {
    let mut v = json(&model());
    v["components"][1]["weight"] = (0.3 + 5e-7).into();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.json");
    std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
    let m = Model::load(&p).unwrap();
    let s: f64 = m.components.iter().map(|c| c.weight).sum();
    assert!((s - 1.0).abs() < 1e-15);
}

#[test]
fn invalid_mean() {
    let mut m = model();
    m.components[0].mean[1] = f64::NAN;
    assert!(
        matches!(m.validate("x"), Err(GmmError::Model { field, .. }) if field == "components[0].mean")
    );
}

#[test]
fn invalid_covariance_asymmetric() {
    let mut v = json(&model());
    v["components"][0]["covariance"] = serde_json::json!([[0.004, 0.0007], [0.0001, 0.002]]);
    assert_eq!(field_error(v), "components[0].covariance");
}

#[test]
fn invalid_covariance_not_positive_definite() {
    let mut v = json(&model());
    v["components"][1]["covariance"] = serde_json::json!([[0.001, 0.002], [0.002, 0.001]]);
    assert_eq!(field_error(v), "components[1].covariance");
}

#[test]
fn invalid_color() {
    let mut v = json(&model());
    v["components"][0]["color"] = serde_json::json!([1.2, 0.0, 0.0]);
    assert_eq!(field_error(v), "components[0].color");
}

#[test]
fn invalid_opacity() {
    let mut v = json(&model());
    v["components"][1]["opacity"] = (-0.5).into();
    assert_eq!(field_error(v), "components[1].opacity");
}

#[test]
fn invalid_duplicate_names() {
    let mut v = json(&model());
    v["components"][1]["name"] = "c0".into();
    assert_eq!(field_error(v), "components[1].name");
}

#[test]
fn save_failure_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("missing-subdir").join("m.json");
    assert!(matches!(model().save(&p), Err(GmmError::Io { .. })));
    assert!(!p.exists());
    // Overwriting keeps a complete file.
    let q = dir.path().join("m.json");
    model().save(&q).unwrap();
    let mut m2 = model();
    m2.components[0].color = [0.0, 0.0, 1.0];
    m2.save(&q).unwrap();
    assert_eq!(Model::load(&q).unwrap(), m2);
}

#[test]
fn default_colors_are_distinct_and_valid() {
    let cs: Vec<[f64; 3]> = (0..40).map(default_color).collect();
    for (i, a) in cs.iter().enumerate() {
        assert!(a.iter().all(|v| (0.0..=1.0).contains(v)), "{a:?}");
        for b in &cs[..i] {
            let d = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
            assert!(d > 0.03, "colours {i} too close: {a:?} {b:?}");
        }
    }
}

#[test]
fn fit_info_round_trips_through_a_model_file() {
    use voxmix::gmm::synth::sample_mixture;
    use voxmix::gmm::{exact_loglik_per_voxel, fit, no_progress, EmData, EmParams, PointData};
    let m = model();
    let truth = m.mixture().unwrap();
    let (pts, _) = sample_mixture(&truth, 2000, 1);
    let mut d = PointData::new(&pts, None).unwrap();
    let r = fit(&mut d, &EmParams::new(2).check().unwrap(), &mut no_progress).unwrap();
    let ll = exact_loglik_per_voxel(&pts, &r.mixture).unwrap();
    let info = voxmix::gmm::model::FitInfo::from_fit("em", d.kind(), &r, ll, 0.01);
    let out = Model::from_mixture(&r.mixture, m.feature_space.clone(), Some(info));
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("fit.json");
    out.save(&p).unwrap();
    let back = Model::load(&p).unwrap();
    let f = back.fit.unwrap();
    assert_eq!(f.data, "voxels");
    assert_eq!(f.log_likelihood_per_voxel, ll);
    assert_eq!(f.extra["reg_covar"].as_f64().unwrap(), r.reg_covar);
}
