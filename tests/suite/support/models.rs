//! Builders of models, components, Gaussians and histograms, and the matrix measures the
//! exploration tests state their tolerances in.

use std::ops::Range;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use voxmix::explore::ellipse::compose;
use voxmix::features::histogram::Histogram2D;
use voxmix::gmm::model::{Component, FeatureSpace, Model};
use voxmix::gmm::{Gaussian2, Mixture};

/// A version-1 model of `components` in the feature space value' × gradient' with the
/// normalization [0, 1] × 1, without fit information.
pub fn model(components: Vec<Component>) -> Model {
    Model {
        format: "voxmix-model".into(),
        version: 1,
        feature_space: FeatureSpace {
            axes: ["value".into(), "gradient_magnitude".into()],
            value_range: [0.0, 1.0],
            gradient_max: 1.0,
            y_range: None,
        },
        components,
        fit: None,
    }
}

/// A visible component with opacity = weight (a fit's default) and colour (0.5, 0.4, 0.3).
pub fn component(name: &str, weight: f64, mean: [f64; 2], cov: [[f64; 2]; 2]) -> Component {
    Component {
        name: name.into(),
        weight,
        mean,
        covariance: cov,
        color: [0.5, 0.4, 0.3],
        opacity: weight,
        visible: true,
    }
}

/// A Gaussian with `mean` and covariance `[xx, xy, yy]`; panics if it is not SPD.
pub fn gaussian(mean: [f64; 2], cov: [f64; 3]) -> Gaussian2 {
    Gaussian2::new(mean, cov).expect("valid test Gaussian")
}

/// A fixed mixture of four well-separated components (weights 0.4, 0.25, 0.2, 0.15).
pub fn truth4() -> Mixture {
    Mixture::new(
        vec![0.4, 0.25, 0.2, 0.15],
        vec![
            gaussian([0.2, 0.15], [0.002, 0.0005, 0.001]),
            gaussian([0.75, 0.2], [0.003, -0.001, 0.002]),
            gaussian([0.5, 0.8], [0.002, 0.0, 0.001]),
            gaussian([0.3, 0.6], [0.0008, 0.0003, 0.0015]),
        ],
    )
    .expect("valid test mixture")
}

/// The `bins` × `bins` histogram of unit-weight points.
pub fn histogram(points: &[[f64; 2]], bins: usize) -> Histogram2D {
    Histogram2D::from_points(points, [bins, bins])
}

/// A random covariance: major radius 10^u with u uniform in `log10_radius`, radius ratio
/// 10^(−c/2) with c uniform in [0, `max_log_cond`) (condition number up to 10^max_log_cond),
/// uniform angle.
pub fn random_cov(
    rng: &mut ChaCha8Rng,
    log10_radius: Range<f64>,
    max_log_cond: f64,
) -> [[f64; 2]; 2] {
    let r0 = 10f64.powf(rng.random_range(log10_radius));
    let ratio = 10f64.powf(-0.5 * rng.random_range(0.0..max_log_cond));
    compose(
        [r0, r0 * ratio],
        rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
    )
}

/// The largest absolute entry of a 2 × 2 matrix.
pub fn mat_norm(m: [[f64; 2]; 2]) -> f64 {
    m.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs()))
}

/// ‖a − b‖ / ‖b‖ in [`mat_norm`].
pub fn mat_rel_diff(a: [[f64; 2]; 2], b: [[f64; 2]; 2]) -> f64 {
    let d = [
        [a[0][0] - b[0][0], a[0][1] - b[0][1]],
        [a[1][0] - b[1][0], a[1][1] - b[1][1]],
    ];
    mat_norm(d) / mat_norm(b)
}

/// Three visible ETFs of different widths and one invisible, the ray-casting tests' scene.
pub fn test_etfs() -> Vec<voxmix::tf::Etf> {
    use voxmix::tf::Etf;
    vec![
        Etf::new(
            [0.25, 0.3],
            [0.004, 0.001, 0.01],
            [1.0, 0.4, 0.2],
            0.08,
            true,
        )
        .expect("etf"),
        Etf::new(
            [0.55, 0.5],
            [0.003, -0.0015, 0.02],
            [0.2, 0.9, 0.3],
            0.15,
            true,
        )
        .expect("etf"),
        Etf::new([0.85, 0.2], [0.002, 0.0, 0.004], [0.3, 0.4, 1.0], 0.6, true).expect("etf"),
        Etf::new([0.5, 0.5], [0.01, 0.0, 0.01], [1.0, 1.0, 1.0], 5.0, false).expect("etf"), // invisible
    ]
}

/// Asserts that a model file's `log_likelihood_per_voxel` is the exact mean log-likelihood of
/// its mixture over `features` rounded once to float32 (what the fit ran on), within `tol`.
pub fn assert_model_loglik(m: &Model, features: &[[f64; 2]], tol: f64, what: &str) {
    let pts: Vec<[f64; 2]> = features
        .iter()
        .map(|p| [p[0] as f32 as f64, p[1] as f32 as f64])
        .collect();
    let ll = voxmix::gmm::exact_loglik_per_voxel(&pts, &m.mixture().expect("mixture"))
        .expect("log-likelihood");
    let reported = m.fit.as_ref().expect("fit info").log_likelihood_per_voxel;
    eprintln!("{what}: file {reported}, recomputed {ll}");
    assert!(
        (ll - reported).abs() < tol,
        "{what}: file {reported}, recomputed {ll}"
    );
}

/// Asserts that two models hold the same mixture: as many components, weights, means and
/// covariances within `tol`.
pub fn assert_same_mixture(a: &Model, b: &Model, tol: f64, what: &str) {
    assert_eq!(a.components.len(), b.components.len(), "{what}: components");
    for (i, (x, y)) in a.components.iter().zip(&b.components).enumerate() {
        assert!(
            (x.weight - y.weight).abs() < tol,
            "{what}: component {i} weight {} vs {}",
            x.weight,
            y.weight
        );
        for r in 0..2 {
            assert!(
                (x.mean[r] - y.mean[r]).abs() < tol,
                "{what}: component {i} mean {:?} vs {:?}",
                x.mean,
                y.mean
            );
            for c in 0..2 {
                assert!(
                    (x.covariance[r][c] - y.covariance[r][c]).abs() < tol,
                    "{what}: component {i} covariance {:?} vs {:?}",
                    x.covariance,
                    y.covariance
                );
            }
        }
    }
}
