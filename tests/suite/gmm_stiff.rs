//! Stiff and degenerate inputs, one test each: collapse onto a histogram bin, a component that
//! loses all weight, a dominant background value, fewer distinct values than components, a
//! constant axis, everything in one bin, extreme weight ratios, identical components, no
//! regularization. None may produce NaN or Inf.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use crate::support;

use support::models::{gaussian, histogram};
use voxmix::gmm::synth::{quantize, sample_mixture};
use voxmix::gmm::*;

fn two() -> Mixture {
    Mixture::new(
        vec![0.6, 0.4],
        vec![
            gaussian([0.3, 0.3], [0.004, 0.001, 0.003]),
            gaussian([0.7, 0.6], [0.003, -0.001, 0.004]),
        ],
    )
    .unwrap()
}

fn all_finite(m: &Mixture) -> bool {
    m.weights.iter().all(|w| w.is_finite())
        && m.comps
            .iter()
            .all(|c| c.mean.iter().chain(&c.cov).all(|v| v.is_finite()) && c.log_det().is_finite())
        && (m.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12
}

fn check(r: &FitResult) {
    assert!(all_finite(&r.mixture), "{:?}", r.mixture);
    assert!(
        r.loglik_trace.iter().all(|l| l.is_finite()),
        "{:?}",
        r.loglik_trace
    );
    assert_eq!(r.decrease_warnings, 0, "trace {:?}", r.loglik_trace);
}

fn p(k: usize) -> EmValidParams {
    EmParams::new(k).n_init(2).check().unwrap()
}

#[test]
fn component_collapses_onto_one_histogram_bin_of_quantized_data() {
    // uint8-like data: 30% of the voxels share one value pair exactly (a single bin with zero
    // within-bin scatter); the rest is a quantized Gaussian blob.
    let (blob, _) = sample_mixture(&two(), 14_000, 1);
    let mut pts = quantize(&blob, [256, 256]);
    let spike = [100.0 / 255.0, 0.0];
    pts.extend(std::iter::repeat_n(spike, 6_000));
    let mut d = GroupedData::from_histogram(&histogram(&pts, 256)).unwrap();
    let r = fit(&mut d, &p(3), &mut no_progress).unwrap();
    check(&r);
    let j = r
        .mixture
        .comps
        .iter()
        .position(|c| (c.mean[0] - spike[0]).abs() < 1e-9 && c.mean[1].abs() < 1e-9);
    let j = j.expect("a component sits on the spike");
    assert!(r.collapsed.contains(&j), "collapsed {:?}", r.collapsed);
    let c = r.mixture.comps[j].cov;
    assert!(
        c[0] <= 2.0 * r.reg_covar && c[2] <= 2.0 * r.reg_covar,
        "cov {c:?} reg {}",
        r.reg_covar
    );
    assert!((r.mixture.weights[j] - 0.3).abs() < 0.01);
    let exact = exact_loglik_per_voxel(&pts, &r.mixture).unwrap();
    assert!(
        exact.is_finite() && exact >= r.mean_loglik - 1e-9,
        "exact {exact} bound {}",
        r.mean_loglik
    );
    let gr = greedy_em(&mut d, GreedyTarget::K(3), &p(3), &mut no_progress).unwrap();
    check(&gr.fit);
    assert!(!gr.fit.collapsed.is_empty());
}

#[test]
fn component_losing_all_weight_is_reseeded_or_dropped() {
    let (pts, _) = sample_mixture(&two(), 5000, 2);
    let far = gaussian([5.0, 5.0], [1e-6, 0.0, 1e-6]);
    let init = Mixture::new(
        vec![0.4, 0.3, 0.3],
        vec![two().comps[0], two().comps[1], far],
    )
    .unwrap();
    let reseed = EmParams::new(3).check().unwrap();
    let r = em(
        &mut PointData::new(&pts, None).unwrap(),
        init.clone(),
        &reseed,
        &mut no_progress,
    )
    .unwrap();
    check(&r);
    assert_eq!(r.mixture.k(), 3);
    assert!(
        matches!(
            r.events[0],
            ComponentEvent::Reseeded {
                iteration: 0,
                component: 2,
                ..
            }
        ),
        "{:?}",
        r.events
    );
    assert!(r.mixture.comps.iter().all(|c| c.mean[0] < 1.5));
    let drop = EmParams::new(3)
        .empty_policy(EmptyPolicy::Drop)
        .check()
        .unwrap();
    let r = em(
        &mut PointData::new(&pts, None).unwrap(),
        init,
        &drop,
        &mut no_progress,
    )
    .unwrap();
    check(&r);
    assert_eq!(r.mixture.k(), 2);
    assert_eq!(
        r.events,
        vec![ComponentEvent::Dropped {
            iteration: 0,
            component: 2
        }]
    );
}

/// voxmix's treatment of a dominant background value: the component on it collapses to the
/// `reg_covar` floor, stays in the mixture as a legitimate component, its density enters the
/// log-likelihood as is (so the per-voxel log-likelihood is dominated by it), and the fit
/// lists it in `collapsed` so the CLI can warn.
#[test]
fn background_77_percent_at_origin_collapses_to_reg_floor() {
    let (mut pts, _) = sample_mixture(&two(), 2300, 3);
    pts.extend(std::iter::repeat_n([0.0, 0.0], 7700));
    let r = fit(
        &mut PointData::new(&pts, None).unwrap(),
        &p(3),
        &mut no_progress,
    )
    .unwrap();
    check(&r);
    let j = r
        .mixture
        .comps
        .iter()
        .position(|c| c.mean == [0.0, 0.0])
        .expect("component at the origin");
    let c = &r.mixture.comps[j];
    assert_eq!(c.cov, [r.reg_covar, 0.0, r.reg_covar]);
    assert_eq!(r.collapsed, vec![j]);
    assert!((r.mixture.weights[j] - 0.77).abs() < 1e-6);
    // Its log-density at the origin is −ln(2π·reg) (≈ 14.6 nats here) and dominates.
    let peak = -(2.0 * std::f64::consts::PI * r.reg_covar).ln();
    assert!((c.log_pdf([0.0, 0.0]) - peak).abs() < 1e-9);
    let exact = exact_loglik_per_voxel(&pts, &r.mixture).unwrap();
    assert!((exact - r.mean_loglik).abs() < 1e-9);
    assert!(exact > 0.77 * (peak + r.mixture.weights[j].ln()) - 1.0);
    // Grouped EM agrees on the background component.
    let rg = fit(
        &mut GroupedData::from_histogram(&histogram(&pts, 128)).unwrap(),
        &p(3),
        &mut no_progress,
    )
    .unwrap();
    check(&rg);
    assert!(rg
        .mixture
        .comps
        .iter()
        .any(|c| c.mean == [0.0, 0.0] && c.cov == [rg.reg_covar, 0.0, rg.reg_covar]));
}

#[test]
fn more_components_than_distinct_points() {
    let distinct = [[0.1, 0.1], [0.2, 0.8], [0.5, 0.5], [0.9, 0.2], [0.7, 0.7]];
    let pts: Vec<[f64; 2]> = (0..1000).map(|i| distinct[(i * 7 + i / 3) % 5]).collect();
    let r = fit(
        &mut PointData::new(&pts, None).unwrap(),
        &p(8),
        &mut no_progress,
    )
    .unwrap();
    check(&r);
    assert_eq!(r.mixture.k(), 5);
    assert_eq!(
        r.events[0],
        ComponentEvent::TooFewDistinct {
            requested: 8,
            found: 5
        }
    );
    assert_eq!(r.collapsed.len(), 5);
    for d in &distinct {
        let n = pts.iter().filter(|q| *q == d).count() as f64 / pts.len() as f64;
        let j = r
            .mixture
            .comps
            .iter()
            .position(|c| c.mean == *d)
            .expect("one component per point");
        assert!((r.mixture.weights[j] - n).abs() < 1e-12);
    }
    let gr = greedy_em(
        &mut PointData::new(&pts, None).unwrap(),
        GreedyTarget::K(8),
        &p(8),
        &mut no_progress,
    )
    .unwrap();
    check(&gr.fit);
    assert!(gr.fit.mixture.k() <= 5, "k = {}", gr.fit.mixture.k());
    assert!(gr.stopped_early.is_some());
}

#[test]
fn constant_second_axis() {
    let (raw, _) = sample_mixture(&two(), 8000, 4);
    let pts: Vec<[f64; 2]> = raw.iter().map(|q| [q[0], 0.25]).collect();
    for data in [
        &mut PointData::new(&pts, None).unwrap() as &mut dyn EmData,
        &mut GroupedData::from_histogram(&histogram(&pts, 128)).unwrap(),
    ] {
        let r = fit(data, &p(2), &mut no_progress).unwrap();
        check(&r);
        for c in &r.mixture.comps {
            assert!((c.mean[1] - 0.25).abs() < 1e-12);
            assert!(
                c.cov[2] <= 2.0 * r.reg_covar && c.cov[1].abs() <= (c.cov[0] * c.cov[2]).sqrt()
            );
        }
        assert_eq!(r.collapsed.len(), 2);
        let mut xs: Vec<f64> = r.mixture.comps.iter().map(|c| c.mean[0]).collect();
        xs.sort_by(f64::total_cmp);
        assert!(
            (xs[0] - 0.3).abs() < 0.02 && (xs[1] - 0.7).abs() < 0.02,
            "{xs:?}"
        );
    }
}

#[test]
fn all_features_in_one_bin() {
    let (raw, _) = sample_mixture(
        &Mixture::single(gaussian([0.53, 0.53], [1e-5, 0.0, 1e-5])),
        3000,
        5,
    );
    let pts: Vec<[f64; 2]> = raw
        .iter()
        .map(|q| [q[0].clamp(0.5001, 0.5624), q[1].clamp(0.5001, 0.5624)])
        .collect();
    let h = histogram(&pts, 16);
    assert_eq!(h.occupied().count(), 1);
    let b = h.occupied().next().unwrap();
    let mut d = GroupedData::from_histogram(&h).unwrap();
    let r = fit(&mut d, &p(3), &mut no_progress).unwrap();
    check(&r);
    assert_eq!(r.mixture.k(), 1);
    assert_eq!(
        r.events[0],
        ComponentEvent::TooFewDistinct {
            requested: 3,
            found: 1
        }
    );
    let (m, c) = (h.bin_mean(b).unwrap(), h.bin_cov(b).unwrap());
    let got = &r.mixture.comps[0];
    assert!((got.mean[0] - m[0]).abs() < 1e-14 && (got.mean[1] - m[1]).abs() < 1e-14);
    // The bin's exact covariance with its eigenvalues floored at reg_covar.
    let want = voxmix::gmm::em::floor_eigenvalues(c[0], c[1], c[2], r.reg_covar);
    for q in 0..3 {
        assert!(
            (got.cov[q] - want[q]).abs() < 1e-15,
            "{q}: {:?} vs {want:?}",
            got.cov
        );
    }
    let gr = greedy_em(&mut d, GreedyTarget::K(3), &p(3), &mut no_progress).unwrap();
    check(&gr.fit);
    assert_eq!(gr.fit.mixture.k(), 1);
    assert!(gr.stopped_early.is_some());
}

#[test]
fn weights_1e_minus_9_versus_1() {
    let (a, _) = sample_mixture(&two(), 5000, 6);
    let (b, _) = sample_mixture(
        &Mixture::single(gaussian([0.9, 0.1], [1e-4, 0.0, 1e-4])),
        1000,
        7,
    );
    let mut pts = a.clone();
    pts.extend(&b);
    let w: Vec<f64> = (0..pts.len())
        .map(|i| if i < a.len() { 1.0 } else { 1e-9 })
        .collect();
    let prm = EmParams::new(2).tol(1e-10).check().unwrap();
    let r1 = em(
        &mut PointData::new(&pts, Some(&w)).unwrap(),
        two(),
        &prm,
        &mut no_progress,
    )
    .unwrap();
    let r0 = em(
        &mut PointData::new(&a, None).unwrap(),
        two(),
        &prm,
        &mut no_progress,
    )
    .unwrap();
    check(&r1);
    for j in 0..2 {
        for e in 0..2 {
            assert!((r1.mixture.comps[j].mean[e] - r0.mixture.comps[j].mean[e]).abs() < 1e-6);
        }
    }
    // With a third component the light cluster is still fittable (its mass is 2e-10 of the total).
    let r3 = fit(
        &mut PointData::new(&pts, Some(&w)).unwrap(),
        &p(3),
        &mut no_progress,
    )
    .unwrap();
    check(&r3);
}

#[test]
fn huge_weights_are_scale_invariant() {
    let (pts, _) = sample_mixture(&two(), 3000, 8);
    let big = vec![1e150; pts.len()];
    let prm = EmParams::new(2).tol(1e-10).check().unwrap();
    let a = em(
        &mut PointData::new(&pts, Some(&big)).unwrap(),
        two(),
        &prm,
        &mut no_progress,
    )
    .unwrap();
    let b = em(
        &mut PointData::new(&pts, None).unwrap(),
        two(),
        &prm,
        &mut no_progress,
    )
    .unwrap();
    check(&a);
    assert!((a.mean_loglik - b.mean_loglik).abs() < 1e-10);
    assert!(
        PointData::new(&pts, Some(&vec![f64::MAX; pts.len()])).is_err(),
        "infinite total weight is rejected"
    );
}

#[test]
fn two_identical_components_at_init_stay_identical() {
    let one = Mixture::single(gaussian([0.5, 0.4], [0.01, 0.002, 0.005]));
    let (pts, _) = sample_mixture(&one, 4000, 9);
    let dup = Mixture::new(vec![0.5, 0.5], vec![one.comps[0], one.comps[0]]).unwrap();
    let prm = EmParams::new(2).check().unwrap();
    let r2 = em(
        &mut PointData::new(&pts, None).unwrap(),
        dup,
        &prm,
        &mut no_progress,
    )
    .unwrap();
    let r1 = em(
        &mut PointData::new(&pts, None).unwrap(),
        one,
        &prm,
        &mut no_progress,
    )
    .unwrap();
    check(&r2);
    assert_eq!(r2.mixture.comps[0], r2.mixture.comps[1]);
    assert_eq!(r2.mixture.weights[0], r2.mixture.weights[1]);
    assert!((r2.mean_loglik - r1.mean_loglik).abs() < 1e-12);
}

#[test]
fn zero_reg_covar_collapse_is_an_error_not_nan() {
    let pts: Vec<[f64; 2]> = (0..100)
        .map(|i| if i % 2 == 0 { [0.2, 0.2] } else { [0.8, 0.8] })
        .collect();
    let prm = EmParams::new(2)
        .reg_covar(RegCovar::Absolute(0.0))
        .check()
        .unwrap();
    match fit(
        &mut PointData::new(&pts, None).unwrap(),
        &prm,
        &mut no_progress,
    ) {
        Err(GmmError::Covariance { what, .. }) => {
            assert!(what.contains("positive definite") || what.contains("variance"))
        }
        other => panic!("expected a covariance error, got {other:?}"),
    }
}

#[test]
fn single_point() {
    let pts = [[0.4f32, 0.6]];
    let r = fit(
        &mut PointData::new(&pts, None).unwrap(),
        &p(1),
        &mut no_progress,
    )
    .unwrap();
    check(&r);
    assert_eq!(r.mixture.comps[0].cov, [r.reg_covar, 0.0, r.reg_covar]);
    assert_eq!(
        r.reg_covar, 1e-12,
        "relative reg floor: 1e-6 · max(trace, 1e-6)"
    );
    let gr = greedy_em(
        &mut PointData::new(&pts, None).unwrap(),
        GreedyTarget::K(2),
        &p(2),
        &mut no_progress,
    )
    .unwrap();
    assert_eq!(gr.fit.mixture.k(), 1);
}

#[test]
fn far_outlier_does_not_underflow() {
    let (mut pts, _) = sample_mixture(&two(), 3000, 10);
    pts.push([1e6, -1e6]);
    let r = fit(
        &mut PointData::new(&pts, None).unwrap(),
        &p(2),
        &mut no_progress,
    )
    .unwrap();
    check(&r);
    assert!(r.mean_loglik.is_finite());
}

/// The regularized M-step floors eigenvalues (`gmm::em::floor_eigenvalues`): the result has
/// every eigenvalue ≥ the floor, keeps the eigenvectors, leaves a covariance above the floor
/// untouched, and maximizes the Gaussian M-step objective Q(Σ) = −ln|Σ| − tr(SΣ⁻¹) over
/// {Σ ⪰ floor·I} (checked against random members of that set) — which is what makes EM with
/// regularization monotone.
#[test]
fn eigenvalue_floor_is_the_constrained_m_step() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(21);
    let q = |s: [f64; 3], c: [f64; 3]| {
        let det = c[0] * c[2] - c[1] * c[1];
        -det.ln() - (s[0] * c[2] - 2.0 * s[1] * c[1] + s[2] * c[0]) / det
    };
    let spd = |rng: &mut rand_chacha::ChaCha8Rng, lo: f64, scale: f64| {
        let th: f64 = rng.random_range(0.0..std::f64::consts::PI);
        let (a, b) = (
            lo + scale * rng.random::<f64>(),
            lo + scale * rng.random::<f64>(),
        );
        let (c, s) = (th.cos(), th.sin());
        [
            a * c * c + b * s * s,
            (a - b) * c * s,
            a * s * s + b * c * c,
        ]
    };
    for case in 0..500 {
        let f = 10f64.powf(rng.random_range(-9.0..-2.0));
        // S from rank 0 (all zero) to well above the floor.
        let s = match case % 4 {
            0 => [0.0; 3],
            1 => spd(&mut rng, 0.0, f),
            2 => spd(&mut rng, 0.0, 100.0 * f),
            _ => spd(&mut rng, 2.0 * f, 100.0 * f),
        };
        let r = voxmix::gmm::em::floor_eigenvalues(s[0], s[1], s[2], f);
        let mid = 0.5 * (r[0] + r[2]);
        let half = (0.25 * (r[0] - r[2]).powi(2) + r[1] * r[1]).sqrt();
        assert!(
            mid - half >= f * (1.0 - 1e-9),
            "case {case}: {r:?} below {f}"
        );
        // Same eigenvectors: R and S commute.
        let comm = r[0] * s[1] + r[1] * s[2] - (s[0] * r[1] + s[1] * r[2]);
        assert!(
            comm.abs() <= 1e-9 * (r[0] + r[2]) * (s[0] + s[2] + f),
            "case {case}"
        );
        if case % 4 == 3 {
            assert_eq!(r, s, "case {case}: above the floor must be untouched");
        }
        let best = q(s, r);
        for _ in 0..20 {
            let c = spd(&mut rng, f, 100.0 * f);
            assert!(
                q(s, c) <= best + 1e-9 * best.abs(),
                "case {case}: {c:?} beats {r:?}"
            );
        }
    }
}
