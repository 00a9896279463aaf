//! Fitting parameters: [`EmParams`] (builder, unchecked) and [`EmValidParams`] (after
//! [`EmParams::check`]), plus the greedy EM target.
//!
//! Defaults and their meaning:
//! - `tol = 1e-5`: EM stops when the mean log-likelihood per unit weight (per voxel; for
//!   grouped data the mean lower bound) changes by less than `tol` nats between iterations.
//!   scikit-learn uses 1e-3 on the same quantity; voxmix is tighter because the fits are cheap
//!   and a looser tolerance stops slowly converging fits visibly short of their optimum.
//! - `max_iter = 500` EM iterations (M-steps) per EM run.
//! - `reg_covar = Relative(1e-6)`: λ = 1e-6 · max(tr Cov(data), 1e-6) is the floor of every
//!   covariance eigenvalue after each M-step (so the smallest possible variance is λ, well
//!   above f32 feature rounding). `Absolute(λ)` uses λ itself (the CLI flag `--reg-covar`, in
//!   normalized feature units²). Flooring, not adding λ·I as scikit-learn does, keeps EM
//!   monotone ([`crate::gmm::em::floor_eigenvalues`]): the floored covariance is the exact
//!   M-step under the constraint Σ ⪰ λ·I, while adding λ·I moves every M-step off the
//!   maximizer and can lower the log-likelihood from one iteration to the next.
//! - `seed = 0`, `n_init = 1` (k-means++ restarts of [`crate::gmm::fit`], best kept).
//! - greedy EM: `greedy_worst = 4` candidates at the worst-explained data besides the two
//!   split candidates per component, `partial_iter = 4` partial-EM updates per candidate,
//!   `greedy_tol = 1e-4`: EM after an intermediate insertion stops at this (looser)
//!   tolerance; the mixture greedy EM returns is refined with `tol`; `greedy_overrelax = true`:
//!   those EM runs are adaptively over-relaxed (same fixed points, fewer iterations).

use super::error::{GmmError, Result};

/// The floor λ of every covariance eigenvalue after each M-step (eigenvalues below it are
/// raised to it, eigenvectors kept; see [`crate::gmm::em::floor_eigenvalues`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RegCovar {
    /// λ itself, in normalized feature units².
    Absolute(f64),
    /// λ = f · max(trace of the data covariance, 1e-6).
    Relative(f64),
}

impl RegCovar {
    /// λ for data whose covariance has trace `data_trace`.
    pub fn resolve(self, data_trace: f64) -> f64 {
        match self {
            Self::Absolute(l) => l,
            Self::Relative(f) => f * data_trace.max(1e-6),
        }
    }
}

/// What to do with a component whose weight vanishes (n_j < [`DEAD_FRACTION`] · total weight).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EmptyPolicy {
    /// Re-seed it at the worst-explained data item (a component dying a third time is dropped).
    Reseed,
    /// Remove it; the mixture has one component fewer.
    Drop,
}

/// A component is "dead" when its responsibility mass falls below this fraction of the total
/// weight.
pub const DEAD_FRACTION: f64 = 1e-12;

/// EM parameters (builder; validate with [`EmParams::check`]).
#[derive(Clone, Debug, PartialEq)]
pub struct EmParams {
    k: usize,
    tol: f64,
    max_iter: usize,
    reg_covar: RegCovar,
    seed: u64,
    n_init: usize,
    empty: EmptyPolicy,
    greedy_worst: usize,
    partial_iter: usize,
    greedy_tol: f64,
    greedy_overrelax: bool,
}

/// Checked EM parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct EmValidParams(EmParams);

impl EmParams {
    /// Defaults (module docs) for `k` components.
    pub fn new(k: usize) -> Self {
        Self {
            k,
            tol: 1e-5,
            max_iter: 500,
            reg_covar: RegCovar::Relative(1e-6),
            seed: 0,
            n_init: 1,
            empty: EmptyPolicy::Reseed,
            greedy_worst: 4,
            partial_iter: 4,
            greedy_tol: 1e-4,
            greedy_overrelax: true,
        }
    }
    /// Number of components for [`crate::gmm::fit`] (greedy EM takes its own target).
    pub fn k(mut self, k: usize) -> Self {
        self.k = k;
        self
    }
    /// Convergence tolerance on the mean log-likelihood per unit weight (nats).
    pub fn tol(mut self, tol: f64) -> Self {
        self.tol = tol;
        self
    }
    /// Maximum EM iterations per EM run.
    pub fn max_iter(mut self, n: usize) -> Self {
        self.max_iter = n;
        self
    }
    /// Covariance regularization.
    pub fn reg_covar(mut self, r: RegCovar) -> Self {
        self.reg_covar = r;
        self
    }
    /// Seed of the k-means++ initialization.
    pub fn seed(mut self, s: u64) -> Self {
        self.seed = s;
        self
    }
    /// Number of k-means++ restarts (best final log-likelihood kept).
    pub fn n_init(mut self, n: usize) -> Self {
        self.n_init = n;
        self
    }
    /// Policy for components that lose all weight.
    pub fn empty_policy(mut self, p: EmptyPolicy) -> Self {
        self.empty = p;
        self
    }
    /// Greedy EM: number of insertion candidates at the worst-explained data.
    pub fn greedy_worst(mut self, n: usize) -> Self {
        self.greedy_worst = n;
        self
    }
    /// Greedy EM: partial-EM updates per insertion candidate.
    pub fn partial_iter(mut self, n: usize) -> Self {
        self.partial_iter = n;
        self
    }
    /// Greedy EM: tolerance of the full EM after intermediate insertions (the selected mixture
    /// is then refined with `tol`); the effective value is max(tol, greedy_tol).
    pub fn greedy_tol(mut self, t: f64) -> Self {
        self.greedy_tol = t;
        self
    }
    /// Greedy EM: run its EM steps adaptively over-relaxed ([`crate::gmm::em_overrelaxed`];
    /// default on). Off gives plain EM throughout.
    pub fn greedy_overrelax(mut self, on: bool) -> Self {
        self.greedy_overrelax = on;
        self
    }
    /// Validates.
    ///
    /// # Errors
    /// [`GmmError::InvalidParam`] naming the first bad parameter.
    pub fn check(self) -> Result<EmValidParams> {
        let bad = |param, what: String| Err(GmmError::InvalidParam { param, what });
        if self.k == 0 || self.k > MAX_K {
            return bad("k", format!("{} components; use 1 to {MAX_K}", self.k));
        }
        if !(self.tol.is_finite() && self.tol >= 0.0) {
            return bad(
                "tol",
                format!("{}; use a finite value ≥ 0 (nats per voxel)", self.tol),
            );
        }
        if self.max_iter == 0 {
            return bad("max_iter", "0; use at least 1".into());
        }
        let r = match self.reg_covar {
            RegCovar::Absolute(r) | RegCovar::Relative(r) => r,
        };
        if !(r.is_finite() && r >= 0.0) {
            return bad("reg_covar", format!("{r}; use a finite value ≥ 0"));
        }
        if self.n_init == 0 {
            return bad("n_init", "0; use at least 1".into());
        }
        if self.partial_iter == 0 {
            return bad("partial_iter", "0; use at least 1".into());
        }
        if !(self.greedy_tol.is_finite() && self.greedy_tol >= 0.0) {
            return bad(
                "greedy_tol",
                format!(
                    "{}; use a finite value ≥ 0 (nats per voxel)",
                    self.greedy_tol
                ),
            );
        }
        if self.greedy_worst > 64 {
            return bad(
                "greedy_worst",
                format!("{}; use 0 to 64", self.greedy_worst),
            );
        }
        Ok(EmValidParams(self))
    }
}

/// The largest number of components voxmix fits.
pub const MAX_K: usize = 256;

impl EmValidParams {
    /// Components for [`crate::gmm::fit`].
    pub fn k(&self) -> usize {
        self.0.k
    }
    /// Convergence tolerance (nats per unit weight).
    pub fn tol(&self) -> f64 {
        self.0.tol
    }
    /// Maximum iterations per EM run.
    pub fn max_iter(&self) -> usize {
        self.0.max_iter
    }
    /// Covariance regularization.
    pub fn reg_covar(&self) -> RegCovar {
        self.0.reg_covar
    }
    /// k-means++ seed.
    pub fn seed(&self) -> u64 {
        self.0.seed
    }
    /// k-means++ restarts.
    pub fn n_init(&self) -> usize {
        self.0.n_init
    }
    /// Dead-component policy.
    pub fn empty_policy(&self) -> EmptyPolicy {
        self.0.empty
    }
    /// Greedy candidates at the worst-explained data.
    pub fn greedy_worst(&self) -> usize {
        self.0.greedy_worst
    }
    /// Greedy partial-EM updates per candidate.
    pub fn partial_iter(&self) -> usize {
        self.0.partial_iter
    }
    /// Greedy intermediate tolerance (effective: max(tol, greedy_tol)).
    pub fn greedy_tol(&self) -> f64 {
        self.0.greedy_tol.max(self.0.tol)
    }
    /// Whether greedy EM over-relaxes its EM steps.
    pub fn greedy_overrelax(&self) -> bool {
        self.0.greedy_overrelax
    }
    /// Back to a builder (to change a field and re-check).
    pub fn into_params(self) -> EmParams {
        self.0
    }
}

impl Default for EmParams {
    fn default() -> Self {
        Self::new(1)
    }
}

/// Model selection criterion of greedy EM's automatic mode.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Criterion {
    /// Stop at the first k whose BIC = −2 L + (6k−1) ln W is worse than k−1's (W: total weight,
    /// L: total log-likelihood, or the grouped lower bound); keep k−1.
    Bic,
    /// Stop when adding a component raises the mean log-likelihood per voxel by less than this
    /// many nats; keep the model without it.
    MinGain(f64),
}

/// How many components greedy EM builds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GreedyTarget {
    /// Exactly k (fewer only if no candidate improves the likelihood; reported).
    K(usize),
    /// Automatic, between 1 and `max_k`.
    Auto {
        /// Upper bound.
        max_k: usize,
        /// When to stop.
        criterion: Criterion,
    },
}

impl GreedyTarget {
    /// Validates.
    ///
    /// # Errors
    /// [`GmmError::InvalidParam`] for k or max_k outside 1..=[`MAX_K`] or a bad gain.
    pub fn check(self) -> Result<Self> {
        let k = match self {
            Self::K(k) => k,
            Self::Auto { max_k, criterion } => {
                if let Criterion::MinGain(g) = criterion {
                    if !(g.is_finite() && g >= 0.0) {
                        return Err(GmmError::InvalidParam {
                            param: "min_gain",
                            what: format!("{g}; use a finite value ≥ 0 (nats per voxel)"),
                        });
                    }
                }
                max_k
            }
        };
        if k == 0 || k > MAX_K {
            return Err(GmmError::InvalidParam {
                param: "k",
                what: format!("{k} components; use 1 to {MAX_K}"),
            });
        }
        Ok(self)
    }
    /// The largest k this target can reach.
    pub fn max_k(&self) -> usize {
        match *self {
            Self::K(k) => k,
            Self::Auto { max_k, .. } => max_k,
        }
    }
}
