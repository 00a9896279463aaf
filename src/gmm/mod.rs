//! Gaussian mixture models of the 2D feature space (docs/model.md), fitted by EM in f64.
//!
//! - [`gaussian`]: [`Gaussian2`] (Cholesky precomputed) and [`Mixture`].
//! - [`data`]: the [`EmData`] trait (E-step + reductions) with [`PointData`] (voxels) and
//!   [`GroupedData`] (histogram bins, Verbeek–Nunnink–Vlassis grouped EM). A GPU
//!   implementation plugs in through the same trait.
//! - [`em`]: the EM driver [`em`](em::em), k-means++ restarts [`fit`], the exact per-voxel
//!   log-likelihood.
//! - [`greedy`]: greedy EM ([`greedy_em`], [`add_components`]).
//! - [`params`]: [`EmParams`] → [`EmValidParams`], [`GreedyTarget`].
//! - [`model`]: the model file (load with validation, atomic save, default colours).
//! - [`synth`]: seeded synthetic mixtures for tests and benches.
//!
//! Degenerate data: a component may collapse onto a point or line of the data (a background
//! value shared by most voxels, a quantization level). It then sits at the `reg_covar` floor,
//! stays a legitimate component, its (large) density enters the log-likelihood as is, and
//! [`FitResult::collapsed`] lists it so the CLI can warn. Grouped EM sees such a spike only
//! when it is a group of its own: [`GroupedData::from_histogram_atoms`] splits exact feature
//! vectors shared by many voxels ([`crate::features::find_atoms`]) out of their bins, so that
//! on quantized (uint8) volumes grouped EM finds the same collapsed components as voxel EM.

// `!(x > 0.0)` is deliberate throughout: NaN must fail every validity check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// Index loops over parallel per-component arrays (n, s, m, shifts) read better than zips.
#![allow(clippy::needless_range_loop)]

pub mod coarse;
pub mod data;
pub mod em;
pub mod error;
mod fastmath;
pub mod gaussian;
pub mod gpu;
pub mod greedy;
pub mod incremental;
pub mod model;
pub mod params;
pub mod synth;

pub use data::{Candidate, EmData, FeaturePoint, GroupedData, PointData, SuffStats};
pub use em::{
    data_moments, em, em_overrelaxed, exact_loglik_per_voxel, fit, no_progress, ComponentEvent,
    FitResult, Moments, Progress, ProgressFn, Stage,
};
pub use error::GmmError;
pub use gaussian::{Gaussian2, Mixture};
pub use greedy::{add_components, greedy_em, CandidateKind, GreedyResult, GreedyStep};
pub use params::{Criterion, EmParams, EmValidParams, EmptyPolicy, GreedyTarget, RegCovar};
