//! Ray casting of ETF-classified volumes (docs/image-model.md, docs/camera.md).
//!
//! * [`camera`]: the camera file, ray generation (perspective/orthographic), the default
//!   and orbit cameras, ray–box intersection.
//! * [`cpu`]: the f64 CPU reference ray caster (analytic segment integrals or VTK-style
//!   numeric compositing) and the continuum reference (RK4 between interpolation kinks).
//! * [`image`]: float RGBA images and their PNG / PFM / `.npy` writers.
//!
//! This module's files are GPU-free; the GPU ray caster lives in its own submodule and
//! shares the segment integral through `glsl/common/etf.glsl` (mirrored by
//! [`crate::tf::shader`]) and the ray setup through `glsl/common/camera.glsl`.

pub mod camera;
pub mod cpu;
pub mod gpu;
pub mod image;
