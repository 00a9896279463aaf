//! Dominant-ETF classification and balanced accuracy with optimal class matching.
#![allow(clippy::unwrap_used)] // tests may unwrap

use crate::support;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use support::models::{component, model};
use voxmix::explore::classify::{
    balanced_accuracy, classify, classify_etfs, ClassifyError, ClassifyParams, Dominance, NONE,
};
use voxmix::gmm::model::Component;
use voxmix::tf::etf::Etf;

/// An unnamed white component with isotropic variance `var`.
fn comp(w: f64, opacity: f64, mean: [f64; 2], var: f64) -> Component {
    Component {
        color: [1.0, 1.0, 1.0],
        opacity,
        ..component("", w, mean, [[var, 0.0], [0.0, var]])
    }
}

const EXT: ClassifyParams = ClassifyParams {
    rule: Dominance::Extinction,
    min_extinction: 0.0,
};
const POST: ClassifyParams = ClassifyParams {
    rule: Dominance::Posterior,
    min_extinction: 0.0,
};

#[test]
fn nearest_centre_wins_and_hidden_etfs_are_skipped() {
    let mut m = model(vec![
        comp(0.5, 1.0, [0.2, 0.2], 0.001),
        comp(0.5, 1.0, [0.8, 0.8], 0.001),
    ]);
    let x = [[0.21f32, 0.19], [0.79, 0.82], [0.49, 0.49], [0.51, 0.51]];
    assert_eq!(classify(&x, &m, &EXT).unwrap(), [0, 1, 0, 1]);
    assert_eq!(classify(&x, &m, &POST).unwrap(), [0, 1, 0, 1]);
    m.components[1].visible = false;
    assert_eq!(classify(&x, &m, &EXT).unwrap(), [0, 0, 0, 0]);
    // Threshold: τ_0 at (0.79, 0.82) is exp(−½·0.6²·2/0.001) ≈ 0: none.
    let p = ClassifyParams {
        min_extinction: 1e-3,
        ..EXT
    };
    assert_eq!(classify(&x, &m, &p).unwrap(), [0, NONE, NONE, NONE]);
    m.components[0].visible = false;
    assert_eq!(classify(&x, &m, &EXT).unwrap(), [NONE; 4]);
    // Non-finite features are none.
    m.components[0].visible = true;
    assert_eq!(classify(&[[f32::NAN, 0.0]], &m, &EXT).unwrap(), [NONE]);
}

/// Far from every centre τ underflows to 0 for all ETFs, yet the log-domain argmax still
/// names the nearer one (d² ≈ 3e5 and 6e5 here; exp(−½d²) = 0 in f64).
#[test]
fn far_voxels_still_get_the_nearer_etf() {
    let m = model(vec![
        comp(0.5, 1.0, [0.0, 0.0], 1e-6),
        comp(0.5, 1.0, [2.0, 0.0], 1e-6),
    ]);
    assert_eq!(
        classify(&[[0.8f32, 0.0], [1.2, 0.0]], &m, &EXT).unwrap(),
        [0, 1]
    );
    assert_eq!(
        classify(&[[0.8f32, 0.0], [1.2, 0.0]], &m, &POST).unwrap(),
        [0, 1]
    );
}

/// The two rules differ where they should: at the midpoint of two equal Gaussians, the one
/// with the higher opacity dominates the extinction, the one with the larger weight the
/// posterior; a wider ETF wins the posterior less easily (its density is lower, ln det term).
#[test]
fn extinction_and_posterior_rules_differ() {
    let m = model(vec![
        comp(0.2, 3.0, [0.4, 0.5], 0.01),
        comp(0.8, 1.0, [0.6, 0.5], 0.01),
    ]);
    let x = [[0.5f32, 0.5]];
    assert_eq!(classify(&x, &m, &EXT).unwrap(), [0]);
    assert_eq!(classify(&x, &m, &POST).unwrap(), [1]);
    // Equal weights, x at distance 0.1 from both centres, variances 0.01 vs 0.04: the
    // posterior ratio N₀/N₁ = 4·exp(−½(1 − 0.25)) ≈ 2.75 picks 0, while the opacities 0.5 vs 1
    // give τ₀ = 0.5·e^{−0.5} ≈ 0.30 < τ₁ = e^{−0.125} ≈ 0.88: extinction picks 1.
    let m = model(vec![
        comp(0.5, 0.5, [0.4, 0.5], 0.01),
        comp(0.5, 1.0, [0.6, 0.5], 0.04),
    ]);
    assert_eq!(classify(&x, &m, &POST).unwrap(), [0]);
    assert_eq!(classify(&x, &m, &EXT).unwrap(), [1]);
}

/// `classify_etfs` agrees with `classify` under the extinction rule on random data.
#[test]
fn classify_etfs_matches_model_classification() {
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let m = model(
        (0..5)
            .map(|_| {
                let mut c = comp(
                    0.2,
                    rng.random_range(0.1..2.0),
                    [rng.random(), rng.random()],
                    0.003,
                );
                c.visible = rng.random_bool(0.8);
                c.covariance[0][1] = 0.001;
                c.covariance[1][0] = 0.001;
                c
            })
            .collect(),
    );
    let etfs: Vec<Etf> = m
        .components
        .iter()
        .map(|c| Etf::from_component(c).unwrap())
        .collect();
    let x: Vec<[f32; 2]> = (0..20_000).map(|_| [rng.random(), rng.random()]).collect();
    for th in [0.0, 0.05] {
        let p = ClassifyParams {
            min_extinction: th,
            ..EXT
        };
        assert_eq!(classify(&x, &m, &p).unwrap(), classify_etfs(&x, &etfs, th));
    }
}

#[test]
fn classify_rejects_bad_input() {
    let mut m = model(vec![comp(1.0, 1.0, [0.0, 0.0], 0.01)]);
    let p = ClassifyParams {
        min_extinction: -1.0,
        ..EXT
    };
    assert!(matches!(
        classify(&[], &m, &p),
        Err(ClassifyError::Invalid {
            field: "min_extinction",
            ..
        })
    ));
    m.components[0].covariance = [[1.0, 2.0], [2.0, 1.0]];
    let e = classify(&[], &m, &EXT).unwrap_err();
    assert!(e.to_string().starts_with("component 0 (\"c0\")"), "{e}");
    // Hidden broken components do not matter.
    m.components[0].visible = false;
    assert_eq!(classify(&[[0.0, 0.0]], &m, &EXT).unwrap(), [NONE]);
}

/// Known answers for balanced accuracy.
#[test]
fn balanced_accuracy_known_answers() {
    // A permutation of the true labels scores 1 and the matching undoes it.
    let t = [0u8, 0, 1, 1, 1, 2];
    let p = [2u32, 2, 0, 0, 0, 1];
    let b = balanced_accuracy(&t, &p, 3, 3).unwrap();
    assert_eq!(b.value, 1.0);
    assert_eq!(b.true_to_pred, [Some(2), Some(0), Some(1)]);
    // Imbalanced: class 0 has 90 voxels, class 1 has 10. Predicted class 0 holds 60 of class 0
    // and all 10 of class 1; predicted class 1 holds the other 30 of class 0.
    // Matching counts (0→0: 60, 1→1: 0) gives (60/90 + 0)/2 = 1/3; matching recalls
    // (0→1: 30/90, 1→0: 10/10) gives (1/3 + 1)/2 = 2/3, the optimum.
    let mut t = vec![0u8; 90];
    t.extend([1u8; 10]);
    let mut p = vec![0u32; 60];
    p.extend([1u32; 30]);
    p.extend([0u32; 10]);
    let b = balanced_accuracy(&t, &p, 2, 2).unwrap();
    assert!((b.value - 2.0 / 3.0).abs() <= 1e-15, "{}", b.value);
    assert_eq!(b.true_to_pred, [Some(1), Some(0)]);
    // NONE counts as wrong; an absent true class is left out of the mean; extra predicted
    // classes stay unmatched; fewer predicted than true classes leave a class at recall 0.
    let b = balanced_accuracy(&[0, 0, 2, 2], &[0, NONE, 1, 1], 3, 4).unwrap();
    assert_eq!(b.recall, [Some(0.5), None, Some(1.0)]);
    assert_eq!(b.value, 0.75);
    let b = balanced_accuracy(&[0, 1, 2, 2], &[0, 0, 0, 0], 3, 1).unwrap();
    assert!((b.value - 1.0 / 3.0).abs() <= 1e-15, "{b:?}");
    assert_eq!(b.true_to_pred.iter().filter(|m| m.is_some()).count(), 1);
}

/// Random labels: the score equals brute force over all one-to-one matchings (≤ 6 classes).
#[test]
fn balanced_accuracy_matches_brute_force() {
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    for _ in 0..300 {
        let nt = rng.random_range(1..=5usize);
        let np = rng.random_range(1..=6usize);
        let n = rng.random_range(1..200);
        let t: Vec<u8> = (0..n).map(|_| rng.random_range(0..nt as u8)).collect();
        let p: Vec<u32> = (0..n)
            .map(|i| {
                if rng.random_bool(0.1) {
                    NONE
                } else if rng.random_bool(0.6) {
                    u32::from(t[i]) % np as u32
                } else {
                    rng.random_range(0..np as u32)
                }
            })
            .collect();
        let b = balanced_accuracy(&t, &p, nt, np).unwrap();
        // Brute force over injective maps true → pred ∪ {unmatched}.
        let support: Vec<usize> = (0..nt)
            .map(|i| t.iter().filter(|&&x| usize::from(x) == i).count())
            .collect();
        let present: Vec<usize> = (0..nt).filter(|&i| support[i] > 0).collect();
        let recall = |i: usize, j: usize| {
            t.iter()
                .zip(&p)
                .filter(|(&a, &b)| usize::from(a) == i && b as usize == j)
                .count() as f64
                / support[i] as f64
        };
        fn go(
            k: usize,
            present: &[usize],
            np: usize,
            used: &mut Vec<bool>,
            r: &dyn Fn(usize, usize) -> f64,
        ) -> f64 {
            if k == present.len() {
                return 0.0;
            }
            let mut best = go(k + 1, present, np, used, r);
            for j in 0..np {
                if !used[j] {
                    used[j] = true;
                    best = best.max(r(present[k], j) + go(k + 1, present, np, used, r));
                    used[j] = false;
                }
            }
            best
        }
        let best = go(0, &present, np, &mut vec![false; np], &recall) / present.len() as f64;
        assert!((b.value - best).abs() <= 1e-12, "{} vs {best}", b.value);
    }
}

#[test]
fn balanced_accuracy_rejects_bad_input() {
    let field = |r: Result<_, ClassifyError>| match r {
        Err(ClassifyError::Invalid { field, .. }) => field,
        other => panic!("{other:?}"),
    };
    assert_eq!(field(balanced_accuracy(&[0, 1], &[0], 2, 2)), "labels_pred");
    assert_eq!(field(balanced_accuracy(&[], &[], 2, 2)), "labels_true");
    assert_eq!(
        field(balanced_accuracy(&[0, 2], &[0, 1], 2, 2)),
        "labels_true"
    );
    assert_eq!(
        field(balanced_accuracy(&[0, 1], &[0, 2], 2, 2)),
        "labels_pred"
    );
}
