//! The Vulkan core: the only module that touches ash and gpu-allocator.
//!
//! It knows nothing about volumes or mixtures. It offers a [`Context`] (instance, validation
//! messenger, device, queue, allocator), named [`Buffer`]s and [`Image`]s and
//! [`ComputePipeline`]s that free themselves when dropped (each holds a share of the device,
//! so the device outlives them), the pipelines built from the SPIR-V that `tools/build.rs`
//! compiled from `glsl/` (module [`shaders`]) with specialization constants, and a
//! [`Recorder`] for one-shot submissions with per-pass GPU timestamps. Kernels of other modules
//! (`features::gpu`, `gmm::gpu`, `render::gpu`) are written against this API only.
//!
//! # Limitations
//! One queue, synchronous submissions (each waits on its fence): right for batch work and
//! tests; the interactive viewer adds a frame ring on top.

pub mod commands;
pub mod context;
pub mod egui;
pub mod error;
pub mod pipeline;
pub mod present;
pub mod resource;
/// Specialization-constant IDs, their enumerated values and workgroup sizes, shared with the
/// GLSL through the header `tools/build.rs` generates from this file.
pub mod shader_ids;

pub use commands::{Bind, Recorder, Timings};
pub use context::{
    list_devices, live_devices, live_instances, live_on_this_thread, Context, DeviceInfo,
    DeviceKind, GpuOptions, ValidationCounter,
};
pub use error::{GpuError, Result};
pub use pipeline::{BindingKind, ComputePipeline, PipelineDesc, SpecValue};
pub use resource::{Buffer, BufferDesc, Format, Image, ImageDesc, ImageUsage, MemLoc};

/// SPIR-V of every shader under `glsl/`, compiled at build time (see `tools/build.rs`).
pub mod shaders {
    include!(concat!(env!("OUT_DIR"), "/shaders.rs"));
}

/// Dispatch size helper: number of groups of `local` covering `n` items.
pub fn groups_for(n: u64, local: u32) -> u32 {
    n.div_ceil(local as u64).max(1) as u32
}
