//! EM on points and histogram groups: parameters, exactness of the statistics, monotonicity,
//! weights, grouped ≈ point EM, recovery of known mixtures, greedy EM.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use crate::support;

use std::ops::ControlFlow;
use support::models::{gaussian, histogram, truth4};

use voxmix::features::Histogram2D;
use voxmix::gmm::synth::sample_mixture;
use voxmix::gmm::*;

fn truth3() -> Mixture {
    Mixture::new(
        vec![0.5, 0.3, 0.2],
        vec![
            gaussian([0.25, 0.2], [0.004, 0.001, 0.002]),
            gaussian([0.7, 0.3], [0.003, -0.0015, 0.004]),
            gaussian([0.45, 0.75], [0.002, 0.0, 0.001]),
        ],
    )
    .unwrap()
}

/// Best permutation match: max over components of the mean distance, and the matching.
fn matching(a: &Mixture, b: &Mixture) -> Vec<usize> {
    assert_eq!(a.k(), b.k());
    let k = a.k();
    let mut perm: Vec<usize> = (0..k).collect();
    let mut best = (f64::INFINITY, perm.clone());
    permute(&mut perm, 0, &mut |p| {
        let cost: f64 = (0..k)
            .map(|j| {
                let (x, y) = (a.comps[j].mean, b.comps[p[j]].mean);
                (x[0] - y[0]).powi(2) + (x[1] - y[1]).powi(2)
            })
            .sum();
        if cost < best.0 {
            best = (cost, p.to_vec());
        }
    });
    best.1
}

fn permute(p: &mut Vec<usize>, i: usize, f: &mut dyn FnMut(&[usize])) {
    if i == p.len() {
        f(p);
        return;
    }
    for j in i..p.len() {
        p.swap(i, j);
        permute(p, i + 1, f);
        p.swap(i, j);
    }
}

/// Asserts `fit` matches `truth` up to permutation: means within `mtol`, covariance entries
/// within `ctol` relative to the largest variance, weights within `wtol`.
fn assert_close(truth: &Mixture, fit: &Mixture, mtol: f64, ctol: f64, wtol: f64) {
    let p = matching(truth, fit);
    for j in 0..truth.k() {
        let (t, f) = (&truth.comps[j], &fit.comps[p[j]]);
        for d in 0..2 {
            assert!(
                (t.mean[d] - f.mean[d]).abs() < mtol,
                "component {j} mean {:?} vs {:?}",
                f.mean,
                t.mean
            );
        }
        let s = t.cov[0].max(t.cov[2]);
        for d in 0..3 {
            assert!(
                (t.cov[d] - f.cov[d]).abs() < ctol * s,
                "component {j} cov {:?} vs {:?}",
                f.cov,
                t.cov
            );
        }
        assert!(
            (truth.weights[j] - fit.weights[p[j]]).abs() < wtol,
            "weights {:?} vs {:?}",
            fit.weights,
            truth.weights
        );
    }
}

fn params(k: usize) -> EmValidParams {
    EmParams::new(k).check().unwrap()
}

fn run_em(data: &mut dyn EmData, init: Mixture, p: &EmValidParams) -> FitResult {
    em(data, init, p, &mut no_progress).unwrap()
}

// ---------------------------------------------------------------- parameters

fn bad_param(p: EmParams, name: &str) {
    match p.check() {
        Err(GmmError::InvalidParam { param, .. }) => assert_eq!(param, name),
        other => panic!("expected invalid {name}, got {other:?}"),
    }
}

#[test]
fn invalid_k_zero() {
    bad_param(EmParams::new(0), "k");
}
#[test]
fn invalid_k_too_large() {
    bad_param(EmParams::new(10_000), "k");
}
#[test]
fn invalid_tol_nan() {
    bad_param(EmParams::new(2).tol(f64::NAN), "tol");
}
#[test]
fn invalid_tol_negative() {
    bad_param(EmParams::new(2).tol(-1e-3), "tol");
}
#[test]
fn invalid_max_iter_zero() {
    bad_param(EmParams::new(2).max_iter(0), "max_iter");
}
#[test]
fn invalid_reg_covar_negative() {
    bad_param(
        EmParams::new(2).reg_covar(RegCovar::Absolute(-1e-6)),
        "reg_covar",
    );
}
#[test]
fn invalid_reg_covar_infinite() {
    bad_param(
        EmParams::new(2).reg_covar(RegCovar::Relative(f64::INFINITY)),
        "reg_covar",
    );
}
#[test]
fn invalid_n_init_zero() {
    bad_param(EmParams::new(2).n_init(0), "n_init");
}
#[test]
fn invalid_partial_iter_zero() {
    bad_param(EmParams::new(2).partial_iter(0), "partial_iter");
}
#[test]
fn invalid_greedy_worst_too_many() {
    bad_param(EmParams::new(2).greedy_worst(1000), "greedy_worst");
}
#[test]
fn invalid_greedy_target_k_zero() {
    assert!(matches!(
        GreedyTarget::K(0).check(),
        Err(GmmError::InvalidParam { param: "k", .. })
    ));
}
#[test]
fn invalid_greedy_min_gain_negative() {
    let t = GreedyTarget::Auto {
        max_k: 4,
        criterion: Criterion::MinGain(-0.1),
    };
    assert!(matches!(
        t.check(),
        Err(GmmError::InvalidParam {
            param: "min_gain",
            ..
        })
    ));
}
#[test]
fn invalid_data_nan_point() {
    let pts = [[0.1f32, 0.2], [f32::NAN, 0.0]];
    assert!(matches!(
        PointData::new(&pts, None),
        Err(GmmError::InvalidData(_))
    ));
}
#[test]
fn invalid_data_negative_weight() {
    let pts = [[0.1f32, 0.2], [0.3, 0.0]];
    let w = [1.0, -1.0];
    assert!(matches!(
        PointData::new(&pts, Some(&w)),
        Err(GmmError::InvalidData(_))
    ));
}
#[test]
fn invalid_data_zero_total_weight() {
    let pts = [[0.1f32, 0.2]];
    assert!(PointData::new(&pts, Some(&[0.0])).is_err());
    assert!(GroupedData::from_histogram(&Histogram2D::new([4, 4])).is_err());
}

// ---------------------------------------------------------------- E-step exactness

#[test]
fn point_stats_match_brute_force() {
    let mix = truth3();
    let (pts, _) = sample_mixture(&mix, 5000, 1);
    let w: Vec<f64> = (0..pts.len()).map(|i| 0.5 + (i % 7) as f64).collect();
    let mut d = PointData::new(&pts, Some(&w)).unwrap();
    let shifts = [[0.2, 0.1], [0.6, 0.4], [0.5, 0.5]];
    let st = d.accumulate(&mix, &shifts).unwrap();
    let mut want = SuffStats::zeros(3);
    for (p, &wi) in pts.iter().zip(&w) {
        let r = mix.responsibilities(*p);
        want.loglik += wi * mix.log_pdf(*p);
        for j in 0..3 {
            let dx = [p[0] - shifts[j][0], p[1] - shifts[j][1]];
            want.n[j] += wi * r[j];
            want.s[j][0] += wi * r[j] * dx[0];
            want.s[j][1] += wi * r[j] * dx[1];
            want.m[j][0] += wi * r[j] * dx[0] * dx[0];
            want.m[j][1] += wi * r[j] * dx[0] * dx[1];
            want.m[j][2] += wi * r[j] * dx[1] * dx[1];
        }
    }
    let rel = |a: f64, b: f64| (a - b).abs() / b.abs().max(1.0);
    assert!(
        rel(st.loglik, want.loglik) < 1e-12,
        "{} vs {}",
        st.loglik,
        want.loglik
    );
    assert!(rel(st.weight, w.iter().sum()) < 1e-14);
    for j in 0..3 {
        assert!(rel(st.n[j], want.n[j]) < 1e-12);
        for e in 0..2 {
            assert!(rel(st.s[j][e], want.s[j][e]) < 1e-11);
        }
        for e in 0..3 {
            assert!(rel(st.m[j][e], want.m[j][e]) < 1e-11);
        }
    }
}

#[test]
fn grouped_stats_match_formula() {
    let mix = truth3();
    let groups = vec![
        (3.0, [0.3, 0.2], [1e-4, 2e-5, 5e-5]),
        (1.0, [0.7, 0.35], [0.0, 0.0, 0.0]),
        (10.5, [0.45, 0.7], [2e-4, -1e-4, 3e-4]),
    ];
    let mut d = GroupedData::from_groups(&groups).unwrap();
    let shifts = mix.means();
    let st = d.accumulate(&mix, &shifts).unwrap();
    let mut want = SuffStats::zeros(3);
    for &(n, x, c) in &groups {
        let f: Vec<f64> = (0..3)
            .map(|j| {
                mix.weights[j].ln() + mix.comps[j].log_pdf(x) - 0.5 * mix.comps[j].trace_prec(c)
            })
            .collect();
        let mx = f.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let l = mx + f.iter().map(|v| (v - mx).exp()).sum::<f64>().ln();
        want.loglik += n * l;
        for j in 0..3 {
            let r = (f[j] - l).exp();
            let dx = [x[0] - shifts[j][0], x[1] - shifts[j][1]];
            want.n[j] += n * r;
            want.s[j][0] += n * r * dx[0];
            want.s[j][1] += n * r * dx[1];
            want.m[j][0] += n * r * (dx[0] * dx[0] + c[0]);
            want.m[j][1] += n * r * (dx[0] * dx[1] + c[1]);
            want.m[j][2] += n * r * (dx[1] * dx[1] + c[2]);
        }
    }
    assert!((st.loglik - want.loglik).abs() < 1e-12 * want.loglik.abs().max(1.0));
    for j in 0..3 {
        assert!((st.n[j] - want.n[j]).abs() < 1e-12 * want.n[j].max(1.0));
        for e in 0..3 {
            assert!((st.m[j][e] - want.m[j][e]).abs() < 1e-12 * want.m[j][e].abs().max(1e-6));
        }
    }
}

#[test]
fn exact_loglik_matches_mixture_log_pdf() {
    let mix = truth3();
    let (pts, _) = sample_mixture(&mix, 3000, 2);
    let want = pts.iter().map(|p| mix.log_pdf(*p)).sum::<f64>() / pts.len() as f64;
    let got = exact_loglik_per_voxel(&pts, &mix).unwrap();
    assert!((got - want).abs() < 1e-12, "{got} vs {want}");
    let p32: Vec<[f32; 2]> = pts.iter().map(|p| [p[0] as f32, p[1] as f32]).collect();
    let got32 = exact_loglik_per_voxel(&p32, &mix).unwrap();
    assert!((got32 - want).abs() < 1e-4);
    assert!(exact_loglik_per_voxel::<[f64; 2]>(&[], &mix).is_err());
}

#[test]
fn grouped_bound_is_below_exact_and_tight_for_point_bins() {
    let mix = truth3();
    let (pts, _) = sample_mixture(&mix, 20_000, 3);
    let exact = exact_loglik_per_voxel(&pts, &mix).unwrap();
    let mut gd = GroupedData::from_histogram(&histogram(&pts, 32)).unwrap();
    let st = gd.accumulate(&mix, &mix.means()).unwrap();
    let bound = st.loglik / st.weight;
    assert!(bound <= exact + 1e-12, "bound {bound} > exact {exact}");
    assert!(exact - bound < 0.05, "bound {bound} too loose vs {exact}");
    // Quantized data, one distinct vector per bin: the bound is the exact log-likelihood.
    let q = voxmix::gmm::synth::quantize(&pts, [32, 32]);
    let exact_q = exact_loglik_per_voxel(&q, &mix).unwrap();
    let mut h = Histogram2D::new([32, 32]);
    for p in &q {
        // Shift each level to its bin's interior so one level = one bin.
        h.add(
            [(p[0] * 31.0 + 0.5) / 32.0, (p[1] * 31.0 + 0.5) / 32.0],
            1.0,
        );
    }
    let groups: Vec<_> = h
        .occupied()
        .map(|b| {
            let m = h.bin_mean(b).unwrap();
            (
                h.count[b],
                [(m[0] * 32.0 - 0.5) / 31.0, (m[1] * 32.0 - 0.5) / 31.0],
                h.bin_cov(b).unwrap(),
            )
        })
        .collect();
    for gr in &groups {
        assert!(gr.2.iter().all(|v| v.abs() < 1e-12));
    }
    let mut gq = GroupedData::from_groups(&groups).unwrap();
    let st = gq.accumulate(&mix, &mix.means()).unwrap();
    assert!(
        (st.loglik / st.weight - exact_q).abs() < 1e-10,
        "{} vs {exact_q}",
        st.loglik / st.weight
    );
}

// ---------------------------------------------------------------- EM properties

#[test]
fn moments_through_the_trait() {
    let (pts, _) = sample_mixture(&truth3(), 10_000, 4);
    let n = pts.len() as f64;
    let mean = [
        pts.iter().map(|p| p[0]).sum::<f64>() / n,
        pts.iter().map(|p| p[1]).sum::<f64>() / n,
    ];
    let cxy = pts
        .iter()
        .map(|p| (p[0] - mean[0]) * (p[1] - mean[1]))
        .sum::<f64>()
        / n;
    let m = data_moments(&mut PointData::new(&pts, None).unwrap()).unwrap();
    assert!((m.mean[0] - mean[0]).abs() < 1e-14 && (m.mean[1] - mean[1]).abs() < 1e-14);
    assert!((m.cov[1] - cxy).abs() < 1e-14);
    // Grouped moments include within-bin scatter, so they equal the point moments.
    let mg = data_moments(&mut GroupedData::from_histogram(&histogram(&pts, 16)).unwrap()).unwrap();
    for e in 0..3 {
        assert!(
            (mg.cov[e] - m.cov[e]).abs() < 1e-12,
            "{:?} vs {:?}",
            mg.cov,
            m.cov
        );
    }
}

fn rough_init() -> Mixture {
    Mixture::new(
        vec![1.0, 1.0, 1.0],
        vec![
            gaussian([0.3, 0.3], [0.01, 0.0, 0.01]),
            gaussian([0.6, 0.3], [0.01, 0.0, 0.01]),
            gaussian([0.5, 0.6], [0.01, 0.0, 0.01]),
        ],
    )
    .unwrap()
}

#[test]
fn loglik_is_monotone_points_and_groups() {
    let (pts, _) = sample_mixture(&truth3(), 20_000, 5);
    let p = EmParams::new(3).tol(0.0).max_iter(200).check().unwrap();
    let r = run_em(&mut PointData::new(&pts, None).unwrap(), rough_init(), &p);
    assert_eq!(r.decrease_warnings, 0);
    for w in r.loglik_trace.windows(2) {
        assert!(
            w[1] >= w[0] - 1e-12 * (1.0 + w[0].abs()),
            "{} -> {}",
            w[0],
            w[1]
        );
    }
    assert!(r.loglik_trace.last().unwrap() > &(r.loglik_trace[0] + 0.1));
    let rg = run_em(
        &mut GroupedData::from_histogram(&histogram(&pts, 64)).unwrap(),
        rough_init(),
        &p,
    );
    assert_eq!(rg.decrease_warnings, 0);
    for w in rg.loglik_trace.windows(2) {
        assert!(
            w[1] >= w[0] - 1e-12 * (1.0 + w[0].abs()),
            "{} -> {}",
            w[0],
            w[1]
        );
    }
}

#[test]
fn convergence_is_reported_honestly() {
    let (pts, _) = sample_mixture(&truth3(), 5000, 6);
    let p = EmParams::new(3).max_iter(2).check().unwrap();
    let r = run_em(&mut PointData::new(&pts, None).unwrap(), rough_init(), &p);
    assert!(!r.converged);
    assert_eq!(r.iterations, 2);
    assert_eq!(r.loglik_trace.len(), 3);
    assert_eq!(r.mean_loglik, *r.loglik_trace.last().unwrap());
    // The returned mixture is the one the last trace entry was evaluated at.
    let exact = exact_loglik_per_voxel(&pts, &r.mixture).unwrap();
    assert!((exact - r.mean_loglik).abs() < 1e-12);
    let p = EmParams::new(3).tol(1e-8).check().unwrap();
    let r = run_em(&mut PointData::new(&pts, None).unwrap(), rough_init(), &p);
    assert!(r.converged);
    let n = r.loglik_trace.len();
    assert!((r.loglik_trace[n - 1] - r.loglik_trace[n - 2]).abs() < 1e-8);
    assert!(r.iterations < 500);
}

#[test]
fn cancellation_is_an_error() {
    let (pts, _) = sample_mixture(&truth3(), 2000, 7);
    let mut n = 0;
    let mut stop = |_: &Progress| {
        n += 1;
        if n > 3 {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    };
    let r = em(
        &mut PointData::new(&pts, None).unwrap(),
        rough_init(),
        &params(3),
        &mut stop,
    );
    assert!(matches!(r, Err(GmmError::Cancelled)));
}

#[test]
fn integer_weights_equal_duplicated_points() {
    let (pts, _) = sample_mixture(&truth3(), 3000, 8);
    let w: Vec<f64> = (0..pts.len()).map(|i| (i % 4) as f64 + 1.0).collect();
    let mut dup = Vec::new();
    for (p, &wi) in pts.iter().zip(&w) {
        for _ in 0..wi as usize {
            dup.push(*p);
        }
    }
    let p = EmParams::new(3).tol(1e-10).check().unwrap();
    let a = run_em(
        &mut PointData::new(&pts, Some(&w)).unwrap(),
        rough_init(),
        &p,
    );
    let b = run_em(&mut PointData::new(&dup, None).unwrap(), rough_init(), &p);
    assert_eq!(a.iterations, b.iterations);
    assert!((a.mean_loglik - b.mean_loglik).abs() < 1e-10);
    for j in 0..3 {
        assert!((a.mixture.weights[j] - b.mixture.weights[j]).abs() < 1e-9);
        for e in 0..3 {
            assert!((a.mixture.comps[j].cov[e] - b.mixture.comps[j].cov[e]).abs() < 1e-10);
        }
    }
}

#[test]
fn zero_weight_equals_absent() {
    let (pts, _) = sample_mixture(&truth3(), 3000, 9);
    let mut with = pts.clone();
    let mut w = vec![1.0; pts.len()];
    for i in 0..500 {
        with.push([0.9 + 1e-4 * i as f64, 0.95]); // far-away points, weight 0
        w.push(0.0);
    }
    let p = EmParams::new(3).tol(1e-10).check().unwrap();
    let a = run_em(
        &mut PointData::new(&with, Some(&w)).unwrap(),
        rough_init(),
        &p,
    );
    let b = run_em(&mut PointData::new(&pts, None).unwrap(), rough_init(), &p);
    assert!((a.mean_loglik - b.mean_loglik).abs() < 1e-12);
    for j in 0..3 {
        for d in 0..2 {
            assert!((a.mixture.comps[j].mean[d] - b.mixture.comps[j].mean[d]).abs() < 1e-12);
        }
    }
    // Also in seeding: zero-weight items are never chosen.
    let fa = fit(
        &mut PointData::new(&with, Some(&w)).unwrap(),
        &EmParams::new(3).n_init(3).check().unwrap(),
        &mut no_progress,
    )
    .unwrap();
    assert!(fa.mixture.comps.iter().all(|c| c.mean[1] < 0.9));
}

#[test]
fn grouped_em_on_fine_histogram_matches_point_em() {
    // Tolerance: 512² bins of width 0.002 → means within 2e-4, covariances within 1% of the
    // largest variance, mean log-likelihood within 2e-3 nats of the point fit.
    let (pts, _) = sample_mixture(&truth3(), 50_000, 10);
    let p = EmParams::new(3).tol(1e-9).check().unwrap();
    let a = run_em(&mut PointData::new(&pts, None).unwrap(), rough_init(), &p);
    let b = run_em(
        &mut GroupedData::from_histogram(&histogram(&pts, 512)).unwrap(),
        rough_init(),
        &p,
    );
    assert_close(&a.mixture, &b.mixture, 2e-4, 1e-2, 1e-3);
    let exact_b = exact_loglik_per_voxel(&pts, &b.mixture).unwrap();
    assert!(
        (exact_b - a.mean_loglik).abs() < 2e-3,
        "{exact_b} vs {}",
        a.mean_loglik
    );
    assert!(
        exact_b <= a.mean_loglik + 1e-9,
        "point EM optimum should be at least as good"
    );
}

#[test]
fn recovers_known_mixture_points() {
    // 30k samples: means within 0.01, covariance entries within 15% of the largest variance,
    // weights within 0.02 (all several standard errors).
    let t = truth3();
    let (pts, _) = sample_mixture(&t, 30_000, 11);
    let p = EmParams::new(3).n_init(3).seed(5).check().unwrap();
    let r = fit(
        &mut PointData::new(&pts, None).unwrap(),
        &p,
        &mut no_progress,
    )
    .unwrap();
    assert!(r.converged);
    assert_close(&t, &r.mixture, 0.01, 0.15, 0.02);
    assert!(r.events.is_empty() && r.collapsed.is_empty());
}

#[test]
fn recovers_known_mixture_groups() {
    let t = truth3();
    let (pts, _) = sample_mixture(&t, 30_000, 12);
    let p = EmParams::new(3).n_init(3).check().unwrap();
    let r = fit(
        &mut GroupedData::from_histogram(&histogram(&pts, 128)).unwrap(),
        &p,
        &mut no_progress,
    )
    .unwrap();
    assert_close(&t, &r.mixture, 0.01, 0.15, 0.02);
}

#[test]
fn fit_is_deterministic_per_seed() {
    let (pts, _) = sample_mixture(&truth4(), 5000, 13);
    let p = EmParams::new(4).seed(42).check().unwrap();
    let a = fit(
        &mut PointData::new(&pts, None).unwrap(),
        &p,
        &mut no_progress,
    )
    .unwrap();
    let b = fit(
        &mut PointData::new(&pts, None).unwrap(),
        &p,
        &mut no_progress,
    )
    .unwrap();
    assert_eq!(a.mixture, b.mixture);
}

// ---------------------------------------------------------------- greedy EM

#[test]
fn greedy_recovers_four_components_points() {
    let t = truth4();
    let (pts, _) = sample_mixture(&t, 30_000, 14);
    let r = greedy_em(
        &mut PointData::new(&pts, None).unwrap(),
        GreedyTarget::K(4),
        &params(4),
        &mut no_progress,
    )
    .unwrap();
    assert_eq!(r.fit.mixture.k(), 4);
    assert_eq!(r.path.len(), 4);
    for w in r.path.windows(2) {
        assert!(
            w[1].mean_loglik > w[0].mean_loglik,
            "greedy path must improve: {:?}",
            r.path
        );
    }
    assert_close(&t, &r.fit.mixture, 0.01, 0.15, 0.02);
    assert_eq!(r.fit.decrease_warnings, 0);
}

#[test]
fn greedy_recovers_four_components_groups() {
    let t = truth4();
    let (pts, _) = sample_mixture(&t, 30_000, 15);
    let mut d = GroupedData::from_histogram(&histogram(&pts, 128)).unwrap();
    let r = greedy_em(&mut d, GreedyTarget::K(4), &params(4), &mut no_progress).unwrap();
    assert_close(&t, &r.fit.mixture, 0.01, 0.15, 0.02);
}

#[test]
fn greedy_bic_selects_true_k() {
    let t = truth4();
    let (pts, _) = sample_mixture(&t, 20_000, 16);
    let mut d = GroupedData::from_histogram(&histogram(&pts, 128)).unwrap();
    let target = GreedyTarget::Auto {
        max_k: 8,
        criterion: Criterion::Bic,
    };
    let r = greedy_em(&mut d, target, &params(1), &mut no_progress).unwrap();
    assert_eq!(
        r.fit.mixture.k(),
        4,
        "path {:?}",
        r.path.iter().map(|s| (s.k, s.bic)).collect::<Vec<_>>()
    );
}

#[test]
fn greedy_min_gain_stops() {
    let t = truth4();
    let (pts, _) = sample_mixture(&t, 20_000, 17);
    let mut d = PointData::new(&pts, None).unwrap();
    let target = GreedyTarget::Auto {
        max_k: 8,
        criterion: Criterion::MinGain(0.02),
    };
    let r = greedy_em(&mut d, target, &params(1), &mut no_progress).unwrap();
    assert_eq!(
        r.fit.mixture.k(),
        4,
        "path {:?}",
        r.path
            .iter()
            .map(|s| (s.k, s.mean_loglik))
            .collect::<Vec<_>>()
    );
    // Rejected step is recorded: path has one more step than the selected k.
    assert_eq!(r.path.len(), 5, "{:?} {:?}", r.stopped_early, r.path);
}

#[test]
fn add_components_extends_a_fit() {
    let t = truth4();
    let (pts, _) = sample_mixture(&t, 20_000, 18);
    let mut d = PointData::new(&pts, None).unwrap();
    let two = greedy_em(&mut d, GreedyTarget::K(2), &params(2), &mut no_progress).unwrap();
    let four = add_components(
        &mut d,
        two.fit.mixture.clone(),
        2,
        &params(2),
        &mut no_progress,
    )
    .unwrap();
    assert_eq!(four.fit.mixture.k(), 4);
    assert!(four.fit.mean_loglik > two.fit.mean_loglik);
    assert_close(&t, &four.fit.mixture, 0.01, 0.15, 0.02);
}
#[test]
fn invalid_greedy_tol_nan() {
    bad_param(EmParams::new(2).greedy_tol(f64::NAN), "greedy_tol");
}
