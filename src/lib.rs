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
//! Layers only look down: `volume → features → gmm → tf → fitting / plot → render /
//! explore / series / dist`, with [`gpu`] and [`io`] beneath them all. The command line (argument
//! parsing, printing, timing, peers) is the binary's `app` module and is not part of this
//! library. Every module but [`gpu`] is free of Vulkan; GPU kernels live next to their f64
//! CPU twins (`features::gpu`, `gmm::gpu`, `render::gpu`) and reach the device only through
//! [`gpu`].

pub mod dist;
pub mod explore;
pub mod features;
pub mod fitting;
pub mod gmm;
pub mod gpu;
pub mod io;
pub mod plot;
pub mod render;
pub mod series;
pub mod tf;
pub mod view;
pub mod volume;
