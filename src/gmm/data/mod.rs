//! The data EM runs on, behind one trait: [`EmData`] does the E-step and the reductions
//! (sufficient statistics about per-component shifts), so the EM driver, k-means++ and greedy
//! EM never touch individual data items. CPU implementations: [`PointData`] (feature vectors,
//! optionally weighted) and [`GroupedData`] (the non-empty bins of a [`Histogram2D`], each a
//! group with count, mean and covariance; Verbeek, Nunnink & Vlassis 2006). The GPU
//! implementation (`gmm::gpu`) implements the same trait.
//!
//! Kernels work on structure-of-arrays blocks with [`super::fastmath`], so the loops over
//! items vectorize. [`GroupedData`]'s E-step and candidate passes run their blocks on up to
//! `VOXMIX_THREADS` (default: all cores) threads and reduce the per-block partial sums in block
//! order, so results are bit-identical for any thread count.

mod grouped;
mod kernels;
mod points;
mod pool;
#[cfg(test)]
mod tests;

pub use grouped::GroupedData;
pub use points::PointData;

use super::error::{GmmError, Result};
use super::gaussian::{Gaussian2, Mixture};

/// Sufficient statistics of one E-step, accumulated about a shift per component
/// (the component's current mean), so that covariances never come from E[x²] − E[x]².
#[derive(Clone, Debug, PartialEq)]
pub struct SuffStats {
    /// n_j = Σ_i w_i r_ij.
    pub n: Vec<f64>,
    /// s_j = Σ_i w_i r_ij (x_i − shift_j).
    pub s: Vec<[f64; 2]>,
    /// m_j = Σ_i w_i r_ij (x_i − shift_j)(x_i − shift_j)ᵀ as [xx, xy, yy] (for groups plus the
    /// within-group scatter n_g C_g).
    pub m: Vec<[f64; 3]>,
    /// Σ_i w_i ln p(x_i) (points) or the lower bound Σ_g n_g ln Σ_j exp(…) (groups), at the
    /// mixture the statistics were computed with.
    pub loglik: f64,
    /// Σ_i w_i.
    pub weight: f64,
}

impl SuffStats {
    /// Zeroed statistics for `k` components.
    pub fn zeros(k: usize) -> Self {
        Self {
            n: vec![0.0; k],
            s: vec![[0.0; 2]; k],
            m: vec![[0.0; 3]; k],
            loglik: 0.0,
            weight: 0.0,
        }
    }
    /// Number of components.
    pub fn k(&self) -> usize {
        self.n.len()
    }
    /// Adds another set (e.g. a partial sum of a block).
    pub fn add(&mut self, o: &Self) {
        for j in 0..self.k() {
            self.n[j] += o.n[j];
            for d in 0..2 {
                self.s[j][d] += o.s[j][d];
            }
            for d in 0..3 {
                self.m[j][d] += o.m[j][d];
            }
        }
        self.loglik += o.loglik;
        self.weight += o.weight;
    }
}

/// An insertion candidate of greedy EM: the mixture (1 − alpha)·p_old + alpha·comp, with p_old
/// fixed by [`EmData::set_fixed`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Candidate {
    /// Weight of the new component, in (0, 1).
    pub alpha: f64,
    /// The new component.
    pub comp: Gaussian2,
}

/// Data that EM can fit: E-step plus reductions, and what k-means++ and greedy EM need.
///
/// Which driver uses what: [`crate::gmm::em`] only `accumulate` (plus `set_fixed` and
/// `worst_explained` when a component dies under [`crate::gmm::EmptyPolicy::Reseed`]);
/// [`crate::gmm::fit`] adds `d2_sample`; [`crate::gmm::greedy_em`] and
/// [`crate::gmm::add_components`] use everything. An implementation that cannot offer a
/// method (yet) may return [`GmmError::Device`] saying so.
///
/// All per-item quantities are per unit weight; items of zero weight count as absent.
/// For grouped data "ln p(x_i)" reads as the group's bound term
/// ln Σ_j π_j exp(ln N(x̄_g | μ_j, Σ_j) − ½ tr(Σ_j⁻¹ C_g)).
pub trait EmData {
    /// "voxels" or "histogram" (for the model file's `fit.data`).
    fn kind(&self) -> &'static str;
    /// Σ_i w_i.
    fn total_weight(&self) -> f64;
    /// Relative rounding noise of the mean log-likelihood this implementation computes: a
    /// decrease between EM iterations larger than this · (1 + |ℓ|) is reported as a warning.
    /// f64 sums stay far below the default; f32 device reductions need more.
    fn loglik_rounding(&self) -> f64 {
        super::em::DECREASE_TOL
    }
    /// E-step at `mix` and reductions about `shifts` (one per component). Every caller in
    /// this crate passes `shifts == mix.means()`, so an implementation (e.g. the GPU pass,
    /// whose shift is the mean) may reject other shifts with an error.
    ///
    /// # Errors
    /// Device failures (GPU implementations) or non-finite results.
    fn accumulate(&mut self, mix: &Mixture, shifts: &[[f64; 2]]) -> Result<SuffStats>;
    /// k-means++ (D²) sampling: the position of item i chosen with probability
    /// ∝ w_i · min_c |x_i − c|² (∝ w_i if `centres` is empty) at cumulative fraction `u` ∈ [0, 1).
    /// `None` if every item of positive weight sits on a centre.
    ///
    /// # Errors
    /// Device failures.
    fn d2_sample(&mut self, centres: &[[f64; 2]], u: f64) -> Result<Option<[f64; 2]>>;
    /// Stores ln p_old(x_i) of `mix` per item (for [`EmData::worst_explained`] and
    /// [`EmData::accumulate_candidates`]); returns the mean per unit weight.
    ///
    /// # Errors
    /// Device failures.
    fn set_fixed(&mut self, mix: &Mixture) -> Result<f64>;
    /// Positions of up to `count` items of positive weight with the lowest stored ln p_old, each
    /// at least `min_sep` (Euclidean) from those chosen before it.
    ///
    /// # Errors
    /// [`GmmError::InvalidData`] if [`EmData::set_fixed`] was not called.
    fn worst_explained(&mut self, count: usize, min_sep: f64) -> Result<Vec<[f64; 2]>>;
    /// Partial EM statistics for each candidate against the fixed mixture: per candidate a
    /// one-component [`SuffStats`] with r_i = α φ(x_i) / ((1−α) p_old(x_i) + α φ(x_i)), shift =
    /// the candidate's mean, and `loglik` = Σ_i w_i ln((1−α) p_old(x_i) + α φ(x_i)).
    ///
    /// # Errors
    /// As [`EmData::worst_explained`].
    fn accumulate_candidates(&mut self, cands: &[Candidate]) -> Result<Vec<SuffStats>>;
    /// Σ_i w_i · min_c |x_i − c|² (Σ_i w_i if `centres` is empty): the total of which
    /// [`EmData::d2_sample`]'s `u` is a fraction. With [`EmData::d2_pick`], what a
    /// distributed run combines across processes (`dist::em`).
    ///
    /// # Errors
    /// Data that cannot offer it.
    fn d2_total(&mut self, _centres: &[[f64; 2]]) -> Result<f64> {
        Err(GmmError::Device(format!(
            "{} data has no D² total",
            self.kind()
        )))
    }
    /// The position of the first item at which the running Σ w_i · min_c |x_i − c|² exceeds
    /// `target` (the last item of positive weight if none does); `None` if every item sits on
    /// a centre.
    ///
    /// # Errors
    /// Data that cannot offer it.
    fn d2_pick(&mut self, _centres: &[[f64; 2]], _target: f64) -> Result<Option<[f64; 2]>> {
        Err(GmmError::Device(format!(
            "{} data has no D² pick",
            self.kind()
        )))
    }
    /// One round of [`EmData::worst_explained`]: the item of positive weight with the lowest
    /// stored ln p_old (the first such item on ties) at least `min_sep` from every position
    /// of `chosen`, with its ln p_old.
    ///
    /// # Errors
    /// [`EmData::set_fixed`] not called; data that cannot offer it.
    fn worst_next(
        &mut self,
        _chosen: &[[f64; 2]],
        _min_sep: f64,
    ) -> Result<Option<(f64, [f64; 2])>> {
        Err(GmmError::Device(format!(
            "{} data has no worst-explained round",
            self.kind()
        )))
    }
}

/// A feature vector type [`PointData`] can read.
pub trait FeaturePoint: Copy + Send + Sync {
    /// The vector in f64.
    fn xy(&self) -> [f64; 2];
}
impl FeaturePoint for [f32; 2] {
    #[inline(always)]
    fn xy(&self) -> [f64; 2] {
        [f64::from(self[0]), f64::from(self[1])]
    }
}
impl FeaturePoint for [f64; 2] {
    #[inline(always)]
    fn xy(&self) -> [f64; 2] {
        *self
    }
}

fn check_mix(mix: &Mixture, shifts: &[[f64; 2]]) -> Result<()> {
    if shifts.len() != mix.k() {
        return Err(GmmError::InvalidData(format!(
            "{} shifts for {} components",
            shifts.len(),
            mix.k()
        )));
    }
    Ok(())
}

fn check_stats(st: &SuffStats) -> Result<()> {
    let finite = st.loglik.is_finite()
        && st.n.iter().all(|v| v.is_finite())
        && st.s.iter().flatten().all(|v| v.is_finite())
        && st.m.iter().flatten().all(|v| v.is_finite());
    if finite {
        Ok(())
    } else {
        Err(GmmError::InvalidData(
            "the E-step produced non-finite statistics".into(),
        ))
    }
}

/// Picks up to `count` items of positive weight with the lowest `lold`, separated by `min_sep`.
fn pick_worst(
    count: usize,
    min_sep: f64,
    lold: &[f64],
    w: impl Fn(usize) -> f64,
    pos: impl Fn(usize) -> [f64; 2],
) -> Vec<[f64; 2]> {
    let mut chosen: Vec<[f64; 2]> = Vec::new();
    while chosen.len() < count {
        match next_worst(&chosen, min_sep, lold, &w, &pos) {
            Some((_, p)) => chosen.push(p),
            None => break,
        }
    }
    chosen
}

/// One round of [`pick_worst`]: the lowest ln p_old of positive weight (the first on ties)
/// at least `min_sep` from every chosen position.
fn next_worst(
    chosen: &[[f64; 2]],
    min_sep: f64,
    lold: &[f64],
    w: impl Fn(usize) -> f64,
    pos: impl Fn(usize) -> [f64; 2],
) -> Option<(f64, [f64; 2])> {
    let sep2 = min_sep * min_sep;
    let mut best: Option<(usize, f64)> = None;
    for (i, &l) in lold.iter().enumerate() {
        if best.is_some_and(|(_, b)| l >= b) || w(i) <= 0.0 {
            continue;
        }
        let p = pos(i);
        if chosen
            .iter()
            .any(|c| (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) < sep2.max(f64::MIN_POSITIVE))
        {
            continue;
        }
        best = Some((i, l));
    }
    best.map(|(i, l)| (l, pos(i)))
}
