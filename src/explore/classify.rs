//! Per-voxel classification by the dominant ETF, and balanced accuracy against a ground-truth
//! segmentation with the best one-to-one matching of predicted to true classes.
//!
//! # Dominant ETF
//! Over the *visible* components j of a model, in log domain (nothing underflows far from
//! every centre, where τ itself would be 0 for all j):
//! * [`Dominance::Extinction`]: argmax of ln τ_j(x) = ln α_j − ½ d_j²(x), d_j the Mahalanobis
//!   distance and α_j the opacity: what the renderer shows most strongly there (docs/image-model.md#etf).
//!   ETFs with opacity 0 never win.
//! * [`Dominance::Posterior`]: argmax of the posterior ∝ w_j N(x; μ_j, Σ_j), i.e. of
//!   ln w_j − ½ ln det Σ_j − ½ d_j²: the mixture's soft classification restricted to the
//!   visible components. Components with weight 0 never win.
//!
//! With either rule a voxel gets [`NONE`] when max_j τ_j(x) < `min_extinction` (nothing
//! visible there; `min_extinction = 0` never says none unless no visible ETF has opacity > 0),
//! when no visible component can win, or when its features are not finite. Ties go to the
//! lower index. Labels are component indices in the model.
//!
//! # Balanced accuracy
//! Mean over the true classes present (at least one voxel) of their recall C\[i\]\[m(i)\]/n_i,
//! with m the one-to-one map from true to predicted classes that maximizes exactly that
//! mean: a maximum-weight assignment on the recall matrix, solved by the Hungarian algorithm
//! ([`assign_max`], O(n³)). Voxels predicted [`NONE`] or whose class is unmatched count as
//! wrong. Matching on recalls, not counts, matters: matching counts favours large classes.

use super::ops::mahalanobis2;
use crate::gmm::model::Model;
use crate::tf::etf::{det_sym2, Etf};
use serde::{Deserialize, Serialize};

/// Label of a voxel that no visible ETF claims.
pub const NONE: u32 = u32::MAX;

/// Which score picks the dominant ETF (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Dominance {
    /// argmax of the extinction τ_j(x).
    Extinction,
    /// argmax of the posterior w_j N(x; μ_j, Σ_j).
    Posterior,
}

/// Classification settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClassifyParams {
    /// The rule.
    pub rule: Dominance,
    /// A voxel whose largest visible τ_j is below this (per unit length) is [`NONE`].
    pub min_extinction: f64,
}

impl Default for ClassifyParams {
    fn default() -> Self {
        Self {
            rule: Dominance::Extinction,
            min_extinction: 0.0,
        }
    }
}

/// Why a classification or score cannot be computed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ClassifyError {
    /// A model component is unusable.
    #[error("component {index} ({name:?}): {why}")]
    Component {
        /// Index in the model.
        index: usize,
        /// Its name.
        name: String,
        /// What is wrong and what to do.
        why: String,
    },
    /// An argument is unusable.
    #[error("`{field}`: {why}")]
    Invalid {
        /// The offending argument.
        field: &'static str,
        /// What is wrong and what to do.
        why: String,
    },
}

/// One candidate: (component index, ln α, score offset for the rule).
struct Scorer {
    index: usize,
    log_opacity: f64,
    log_prior: f64,
    component: crate::gmm::model::Component,
}

/// The dominant visible ETF of every voxel (module docs).
///
/// # Errors
/// [`ClassifyError`] for a negative or NaN `min_extinction`, or a visible component whose
/// covariance is not symmetric positive definite.
pub fn classify(
    features: &[[f32; 2]],
    model: &Model,
    params: &ClassifyParams,
) -> Result<Vec<u32>, ClassifyError> {
    if params.min_extinction.is_nan() || params.min_extinction < 0.0 {
        return Err(ClassifyError::Invalid {
            field: "min_extinction",
            why: format!("{} must be ≥ 0", params.min_extinction),
        });
    }
    let log_min = params.min_extinction.ln();
    let mut scorers = Vec::new();
    for (index, c) in model.components.iter().enumerate() {
        if !c.visible {
            continue;
        }
        if !super::covariance_is_spd(c) || !c.mean.iter().all(|v| v.is_finite()) {
            return Err(ClassifyError::Component {
                index,
                name: super::component_name(model, index),
                why: "mean/covariance not finite, symmetric and positive definite; fix the model"
                    .to_string(),
            });
        }
        let [[a, b], [_, d]] = c.covariance;
        let log_prior = c.weight.ln() - 0.5 * det_sym2(a, b, d).ln();
        scorers.push(Scorer {
            index,
            log_opacity: c.opacity.ln(),
            log_prior,
            component: c.clone(),
        });
    }
    let mut labels = Vec::with_capacity(features.len());
    for f in features {
        let x = [f64::from(f[0]), f64::from(f[1])];
        let mut best_tau = f64::NEG_INFINITY;
        let mut best: Option<(f64, usize)> = None;
        for s in &scorers {
            let Some(d2) = mahalanobis2(&s.component, x) else {
                continue;
            };
            let log_tau = s.log_opacity - 0.5 * d2;
            best_tau = best_tau.max(log_tau);
            let score = match params.rule {
                Dominance::Extinction => log_tau,
                Dominance::Posterior => s.log_prior - 0.5 * d2,
            };
            if score > f64::NEG_INFINITY && best.is_none_or(|(b, _)| score > b) {
                best = Some((score, s.index));
            }
        }
        let visible = best_tau > f64::NEG_INFINITY && best_tau >= log_min;
        labels.push(match best {
            Some((_, i)) if visible && x.iter().all(|v| v.is_finite()) => {
                u32::try_from(i).expect("component counts fit in u32")
            }
            _ => NONE,
        });
    }
    Ok(labels)
}

/// [`classify`] with [`Dominance::Extinction`] over a list of ETFs (visible ones only);
/// labels index `etfs`.
pub fn classify_etfs(features: &[[f32; 2]], etfs: &[Etf], min_extinction: f64) -> Vec<u32> {
    let log_min = min_extinction.max(0.0).ln();
    features
        .iter()
        .map(|f| {
            let x = [f64::from(f[0]), f64::from(f[1])];
            if !x.iter().all(|v| v.is_finite()) {
                return NONE;
            }
            let mut best: Option<(f64, usize)> = None;
            for (i, e) in etfs.iter().enumerate() {
                if !e.visible {
                    continue;
                }
                let s = e.opacity.ln() - 0.5 * e.quad_form(x);
                if s > f64::NEG_INFINITY && best.is_none_or(|(b, _)| s > b) {
                    best = Some((s, i));
                }
            }
            match best {
                Some((s, i)) if s >= log_min => u32::try_from(i).expect("ETF counts fit in u32"),
                _ => NONE,
            }
        })
        .collect()
}

/// Maximum-weight one-to-one assignment of rows to columns of the `rows × cols` matrix
/// `weights` (row-major): returns for each row its column, or `None` when there are more rows
/// than columns and the row is left out. The Hungarian algorithm with potentials (Kuhn–Munkres,
/// O(n³), n = max(rows, cols)) on the cost −w of the zero-padded square matrix. Non-finite
/// weights count as 0.
pub fn assign_max(weights: &[f64], rows: usize, cols: usize) -> Vec<Option<usize>> {
    assert_eq!(weights.len(), rows * cols, "weights must be rows × cols");
    let n = rows.max(cols);
    if n == 0 {
        return Vec::new();
    }
    let cost = |i: usize, j: usize| {
        if i < rows && j < cols {
            let w = weights[i * cols + j];
            if w.is_finite() {
                -w
            } else {
                0.0
            }
        } else {
            0.0
        }
    };
    // 1-based arrays: p[j] = row matched to column j (0 = none), way[j] = previous column on
    // the augmenting path; u, v the dual potentials.
    let inf = f64::INFINITY;
    let mut u = vec![0.0; n + 1];
    let mut v = vec![0.0; n + 1];
    let mut p = vec![0usize; n + 1];
    let mut way = vec![0usize; n + 1];
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0;
        let mut minv = vec![inf; n + 1];
        let mut used = vec![false; n + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let mut delta = inf;
            let mut j1 = 0;
            for j in 1..=n {
                if !used[j] {
                    let cur = cost(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=n {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut out = vec![None; rows];
    for j in 1..=n {
        let i = p[j];
        if i >= 1 && i <= rows && j <= cols {
            out[i - 1] = Some(j - 1);
        }
    }
    out
}

/// Balanced accuracy with its matching (module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct BalancedAccuracy {
    /// Mean recall over the true classes present, in [0, 1].
    pub value: f64,
    /// Per true class: its recall under the matching, `None` if the class has no voxel.
    pub recall: Vec<Option<f64>>,
    /// Per true class: the predicted class matched to it (`None` if absent or unmatched).
    pub true_to_pred: Vec<Option<usize>>,
}

/// Balanced accuracy of `labels_pred` (classes `0..n_pred`, or [`NONE`]) against
/// `labels_true` (classes `0..n_true`), under the best one-to-one matching (module docs).
///
/// # Errors
/// [`ClassifyError::Invalid`] for different lengths, a label out of range, or no voxels.
pub fn balanced_accuracy(
    labels_true: &[u8],
    labels_pred: &[u32],
    n_true: usize,
    n_pred: usize,
) -> Result<BalancedAccuracy, ClassifyError> {
    let bad = |field, why: String| ClassifyError::Invalid { field, why };
    if labels_true.len() != labels_pred.len() {
        return Err(bad(
            "labels_pred",
            format!(
                "has {} labels but labels_true has {}; give one label per voxel in both",
                labels_pred.len(),
                labels_true.len()
            ),
        ));
    }
    if labels_true.is_empty() {
        return Err(bad("labels_true", "is empty; nothing to score".to_string()));
    }
    let mut counts = vec![0u64; n_true * n_pred];
    let mut support = vec![0u64; n_true];
    for (k, (&t, &p)) in labels_true.iter().zip(labels_pred).enumerate() {
        let t = usize::from(t);
        if t >= n_true {
            return Err(bad(
                "labels_true",
                format!("voxel {k} has class {t}, but n_true is {n_true}; raise n_true"),
            ));
        }
        support[t] += 1;
        if p == NONE {
            continue;
        }
        let p = p as usize;
        if p >= n_pred {
            return Err(bad(
                "labels_pred",
                format!("voxel {k} has class {p}, but n_pred is {n_pred}; raise n_pred"),
            ));
        }
        counts[t * n_pred + p] += 1;
    }
    let present: Vec<usize> = (0..n_true).filter(|&i| support[i] > 0).collect();
    let mut w = Vec::with_capacity(present.len() * n_pred);
    for &i in &present {
        for j in 0..n_pred {
            w.push(counts[i * n_pred + j] as f64 / support[i] as f64);
        }
    }
    let assignment = assign_max(&w, present.len(), n_pred);
    let mut recall = vec![None; n_true];
    let mut true_to_pred = vec![None; n_true];
    let mut sum = 0.0;
    for (r, &i) in present.iter().enumerate() {
        let rec = assignment[r].map_or(0.0, |j| w[r * n_pred + j]);
        recall[i] = Some(rec);
        true_to_pred[i] = assignment[r];
        sum += rec;
    }
    Ok(BalancedAccuracy {
        value: sum / present.len() as f64,
        recall,
        true_to_pred,
    })
}

/// Balanced accuracy under the best *many-to-one* map of predicted to true classes: every
/// predicted class is credited to one true class and several may share one — the score for a
/// model with more components than classes (e.g. a component for the boundaries between
/// classes), which the one-to-one score counts entirely as wrong. The mean recall is separable
/// over predicted classes, so the optimum maps each predicted class c to the true class i that
/// maximizes C\[i\]\[c\]/n_i (ties to the lower i). Always ≥ [`balanced_accuracy`].
/// `true_to_pred` gives, per true class, the predicted class contributing most to it.
///
/// # Errors
/// As [`balanced_accuracy`].
pub fn balanced_accuracy_many_to_one(
    labels_true: &[u8],
    labels_pred: &[u32],
    n_true: usize,
    n_pred: usize,
) -> Result<BalancedAccuracy, ClassifyError> {
    // Validation and the confusion counts are shared with the one-to-one score.
    balanced_accuracy(labels_true, labels_pred, n_true, n_pred)?;
    let mut counts = vec![0u64; n_true * n_pred];
    let mut support = vec![0u64; n_true];
    for (&t, &p) in labels_true.iter().zip(labels_pred) {
        support[usize::from(t)] += 1;
        if p != NONE {
            counts[usize::from(t) * n_pred + p as usize] += 1;
        }
    }
    let rec = |i: usize, c: usize| counts[i * n_pred + c] as f64 / support[i] as f64;
    let present: Vec<usize> = (0..n_true).filter(|&i| support[i] > 0).collect();
    let mut recall: Vec<Option<f64>> = (0..n_true)
        .map(|i| (support[i] > 0).then_some(0.0))
        .collect();
    let mut best_part = vec![(0.0f64, None); n_true];
    for c in 0..n_pred {
        let mut best: Option<(usize, f64)> = None;
        for &i in &present {
            let r = rec(i, c);
            if r > 0.0 && best.is_none_or(|(_, b)| r > b) {
                best = Some((i, r));
            }
        }
        if let Some((i, r)) = best {
            if let Some(x) = recall[i].as_mut() {
                *x += r;
            }
            if r > best_part[i].0 {
                best_part[i] = (r, Some(c));
            }
        }
    }
    let value = present
        .iter()
        .map(|&i| recall[i].unwrap_or(0.0))
        .sum::<f64>()
        / present.len() as f64;
    Ok(BalancedAccuracy {
        value,
        recall,
        true_to_pred: best_part.into_iter().map(|b| b.1).collect(),
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn many_to_one_is_the_best_of_all_maps() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for case in 0..200 {
            let n_true = rng.random_range(1..5usize);
            let n_pred = rng.random_range(1..5usize);
            let n = rng.random_range(1..60usize);
            let t: Vec<u8> = (0..n).map(|_| rng.random_range(0..n_true) as u8).collect();
            let p: Vec<u32> = (0..n)
                .map(|_| {
                    if rng.random_bool(0.1) {
                        NONE
                    } else {
                        rng.random_range(0..n_pred) as u32
                    }
                })
                .collect();
            let got = balanced_accuracy_many_to_one(&t, &p, n_true, n_pred).unwrap();
            let one = balanced_accuracy(&t, &p, n_true, n_pred).unwrap();
            // Brute force over every map predicted → true.
            let mut support = vec![0f64; n_true];
            t.iter().for_each(|&x| support[x as usize] += 1.0);
            let present = support.iter().filter(|&&x| x > 0.0).count() as f64;
            let mut best = 0.0f64;
            for code in 0..n_true.pow(n_pred as u32) {
                let map: Vec<usize> = (0..n_pred)
                    .map(|c| code / n_true.pow(c as u32) % n_true)
                    .collect();
                let hit = t
                    .iter()
                    .zip(&p)
                    .filter(|(&x, &y)| y != NONE && map[y as usize] == x as usize)
                    .map(|(&x, _)| 1.0 / support[x as usize])
                    .sum::<f64>();
                best = best.max(hit / present);
            }
            assert!(
                (got.value - best).abs() < 1e-12,
                "case {case}: {} vs {best}",
                got.value
            );
            assert!(got.value >= one.value - 1e-12, "case {case}");
        }
        // Two components splitting one class both count for it.
        let t = [0u8, 0, 1, 1];
        let p = [0u32, 1, 2, 2];
        assert_eq!(
            balanced_accuracy_many_to_one(&t, &p, 2, 3).unwrap().value,
            1.0
        );
        assert_eq!(balanced_accuracy(&t, &p, 2, 3).unwrap().value, 0.75);
        assert!(balanced_accuracy_many_to_one(&t, &p[..3], 2, 3).is_err());
    }
    use rand::{Rng, SeedableRng};

    fn brute(w: &[f64], rows: usize, cols: usize) -> f64 {
        // Best sum over injective maps of rows into cols ∪ {none}.
        fn go(w: &[f64], r: usize, rows: usize, cols: usize, used: &mut Vec<bool>) -> f64 {
            if r == rows {
                return 0.0;
            }
            let mut best = go(w, r + 1, rows, cols, used);
            for j in 0..cols {
                if !used[j] {
                    used[j] = true;
                    best = best.max(w[r * cols + j] + go(w, r + 1, rows, cols, used));
                    used[j] = false;
                }
            }
            best
        }
        go(w, 0, rows, cols, &mut vec![false; cols])
    }

    /// Hungarian = brute force on random rectangular matrices up to 7×7 (tolerance 1e-12).
    #[test]
    fn hungarian_matches_brute_force() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..400 {
            let rows = rng.random_range(1..=7);
            let cols = rng.random_range(1..=7);
            let w: Vec<f64> = (0..rows * cols)
                .map(|_| {
                    if rng.random_bool(0.3) {
                        0.0
                    } else {
                        rng.random::<f64>()
                    }
                })
                .collect();
            let a = assign_max(&w, rows, cols);
            let mut seen = vec![false; cols];
            let mut sum = 0.0;
            for (i, j) in a.iter().enumerate() {
                if let Some(j) = *j {
                    assert!(!seen[j], "column {j} used twice");
                    seen[j] = true;
                    sum += w[i * cols + j];
                }
            }
            assert_eq!(a.iter().filter(|x| x.is_some()).count(), rows.min(cols));
            let best = brute(&w, rows, cols);
            assert!(
                (sum - best).abs() <= 1e-12,
                "{sum} vs {best} on {rows}×{cols}"
            );
        }
    }

    /// A known 3×3 case: the greedy choice (0.9) is not part of the optimum.
    #[test]
    fn hungarian_known_answer() {
        let w = [0.9, 0.8, 0.0, 0.85, 0.0, 0.0, 0.0, 0.0, 0.1];
        assert_eq!(assign_max(&w, 3, 3), vec![Some(1), Some(0), Some(2)]);
    }
}
