//! Gaussian mixture models of the 2D feature space (SPEC §3), fitted by EM.

pub mod gpu;
pub mod model;
