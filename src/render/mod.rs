//! Ray casting of ETF-classified volumes (see `docs/image-model.md` and `docs/camera.md`).
//!
//! * [`camera`]: the camera file, ray generation (perspective/orthographic), the default
//!   and orbit cameras, ray–box intersection.
//! * [`cpu`]: the f64 CPU reference ray caster (analytic segment integrals or VTK-style
//!   numeric compositing) and the continuum reference (RK4 between interpolation kinks).
//! * [`image`]: float RGBA images and their PNG / PFM / `.npy` writers.
//! * [`gpu`]: the GPU ray caster; it shares the segment integral through
//!   `glsl/common/etf.glsl` (mirrored by [`crate::tf::shader`]) and the ray setup through
//!   `glsl/common/camera.glsl`.
//! * [`job`]: a volume's feature image plus a ray caster, the path every command renders by.

pub mod camera;
pub mod cpu;
pub mod gpu;
pub mod image;
pub mod job;
pub mod lod;
