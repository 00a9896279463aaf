//! The 2D feature space (SPEC §2): normalized value × normalized gradient magnitude, and
//! 2D histograms of it that keep per-bin moments.
//!
//! GPU-free: [`compute_features_f64`] is the f64 reference (the CPU twin of the GPU kernel
//! in `features::gpu`), [`Histogram2D`] the binned form used by grouped EM.

pub mod histogram;

pub use histogram::Histogram2D;
