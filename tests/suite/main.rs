//! The integration tests, one binary: each module below was once its own test target. One
//! binary links the library and its dependencies once instead of once per file, which is most
//! of a clean build's test time. `cargo test NAME` filters as before, with the module as the
//! first path segment (`cargo test gpu_render::`).
//!
//! GPU tests open their own device context with validation on and check it themselves, so
//! modules run in parallel without sharing counters.

mod support;

mod cli_main;
mod dicom_series;
mod dist;
mod explore_classify;
mod explore_ops;
mod explore_propagate;
mod feature_axes;
mod gmm_atoms;
mod gmm_em;
mod gmm_model;
mod gmm_stiff;
mod gpu_em;
mod gpu_failures;
mod gpu_features;
mod gpu_flow;
mod gpu_render;
mod invalid_voxels;
#[cfg(feature = "mpi")]
mod mpi_runs;
mod pair_spaces;
mod real_inputs;
mod render_cpu;
mod render_cpu_camera;
mod render_cpu_image;
mod render_lod;
mod series_fit;
mod shader_layout;
mod stream_fits;
mod tf_erf;
mod tf_opacity;
mod tf_segment;
mod view_window;
mod volume_corpus;
mod volume_fuzz;
mod volume_readers;
mod zarr_stores;
