//! voxmix: volume exploration with Gaussian mixtures and elliptical transfer functions.
//!
//! Implements and extends Wang et al., "Efficient Volume Exploration Using the Gaussian
//! Mixture Model" (IEEE TVCG 17(11), 2011). Data flow:
//!
//! ```text
//! volume (readers) ──► features (value', |∇|') ──► histogram (counts + per-bin moments)
//!                                │                         │
//!                                ▼                         ▼
//!                     gmm (EM over voxels)        gmm (grouped EM over bins), greedy EM
//!                                └────────────┬────────────┘
//!                                             ▼
//!                       tf (ETFs, analytic segment integral) ──► render (ray casting)
//! ```
//!
//! Every module but [`gpu`] is free of Vulkan; GPU kernels live next to their f64 CPU twins
//! (`features::gpu`, `gmm::gpu`, `render::gpu`) and reach the device only through [`gpu`].

pub mod bench;
pub mod cli;
pub mod cli_fit;
pub mod cli_series;
pub mod cli_series_render;
pub mod cli_series_score;
pub mod cli_view;
pub mod explore;
pub mod features;
pub mod gmm;
pub mod gpu;
pub mod pipeline;
pub mod plot;
pub mod render;
pub mod series;
pub mod tf;
pub mod util;
pub mod view;
pub mod volume;
