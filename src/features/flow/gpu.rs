//! GPU flow quantities (`glsl/features/flow.comp`): the velocity-gradient tensor per grid point
//! and the quantity from it, streamed through the device in z-slabs.
//!
//! How it works: the grid is cut into slabs of whole z-layers such that one slab's vectors
//! (12 bytes per point, f32) plus a halo layer on each side fit one storage binding; each slab
//! is uploaded, the kernel writes one f32 per output point, and the result is read back. Device
//! memory is two slab buffers, whatever the grid's size. The f64 twin is
//! [`super::VectorField::quantity`]; the two agree to f32 rounding of the differences (see the
//! tolerances of the suite's `gpu_flow` tests).

use super::{FlowQuantity, VectorField};
use crate::features::FeatureError;
use crate::gpu::shader_ids as ids;
use crate::gpu::{
    shaders, Bind, BindingKind, BufferDesc, Context, PipelineDesc, SpecValue, Timings,
};

/// The push constants of `glsl/features/flow.comp` (`Push`, std430).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FlowPush {
    /// Whole-grid dims.
    pub nx: u32,
    /// See `nx`.
    pub ny: u32,
    /// See `nx`.
    pub nz: u32,
    /// First layer (global) this dispatch outputs.
    pub z_begin: u32,
    /// Layers output.
    pub z_count: u32,
    /// Global layer stored at the start of the vector slab.
    pub buf_z0: u32,
    /// 1 / spacing along x, world units.
    pub inv_hx: f32,
    /// Along y.
    pub inv_hy: f32,
    /// Along z.
    pub inv_hz: f32,
}

/// The kernel's `QUANTITY` value for a quantity.
pub fn quantity_id(q: FlowQuantity) -> u32 {
    match q {
        FlowQuantity::Magnitude => ids::FLOW_QUANTITY_MAGNITUDE,
        FlowQuantity::Vorticity => ids::FLOW_QUANTITY_VORTICITY,
        FlowQuantity::QCriterion => ids::FLOW_QUANTITY_Q,
        FlowQuantity::Lambda2 => ids::FLOW_QUANTITY_LAMBDA2,
    }
}

/// The quantity at every grid point (f32, x fastest) and the GPU time of the passes.
///
/// `max_slab_bytes` caps one slab's vector bytes below the device's storage range (tests use
/// it to force several slabs on small grids).
///
/// # Errors
/// A layer too large for one storage binding, GPU failures.
pub fn flow_quantity_gpu(
    ctx: &Context,
    field: &VectorField,
    q: FlowQuantity,
    max_slab_bytes: Option<u64>,
) -> Result<(Vec<f32>, Timings), FeatureError> {
    let [nx, ny, nz] = field.dims;
    let layer = (nx * ny) as u64;
    let info = ctx.info();
    let mut range = info
        .max_storage_buffer_range
        .min(info.max_memory_allocation_size);
    if let Some(m) = max_slab_bytes {
        range = range.min(m);
    }
    // The input slab holds the output layers plus up to two halo layers, 12 bytes per point.
    if 12 * 3 * layer > range {
        return Err(FeatureError::TooLarge(format!(
            "{}: one z-layer of {nx}×{ny} vectors with its halo needs {} bytes, more than one storage binding ({range} bytes) on `{}`",
            field.source,
            12 * 3 * layer,
            info.name
        )));
    }
    let lps = ((range / (12 * layer)) as usize - 2).clamp(1, nz);
    let slabs = nz.div_ceil(lps);
    let groups = 512u32.min(info.max_compute_workgroup_count[0]);

    let pipeline = ctx.create_pipeline(&PipelineDesc {
        name: "features: flow quantity",
        spirv: shaders::FEATURES_FLOW_COMP,
        bindings: &[BindingKind::StorageBuffer; 2],
        push_constant_bytes: std::mem::size_of::<FlowPush>() as u32,
        spec: &[
            (ids::FLOW_SPEC_LOCAL, SpecValue::U32(ids::FLOW_LOCAL)),
            (ids::FLOW_SPEC_QUANTITY, SpecValue::U32(quantity_id(q))),
        ],
    })?;
    let mut vectors = ctx.create_buffer(
        BufferDesc::gpu_only(12 * (lps as u64 + 2) * layer),
        "flow: vector slab",
    )?;
    let out = ctx.create_buffer(
        BufferDesc::gpu_only(4 * lps as u64 * layer),
        "flow: output slab",
    )?;

    let mut result = Vec::with_capacity(field.data.len());
    let mut timings = Timings::default();
    let mut staged: Vec<f32> = Vec::with_capacity(3 * (lps + 2) * layer as usize);
    for s in 0..slabs {
        let z0 = s * lps;
        let z1 = (z0 + lps).min(nz);
        let bz0 = z0.saturating_sub(1);
        let bz1 = (z1 + 1).min(nz);
        staged.clear();
        let lay = layer as usize;
        staged.extend(
            field.data[bz0 * lay..bz1 * lay]
                .iter()
                .flat_map(|v| [v[0] as f32, v[1] as f32, v[2] as f32]),
        );
        ctx.write_buffer(&mut vectors, 0, bytemuck::cast_slice(&staged))?;
        let push = FlowPush {
            nx: nx as u32,
            ny: ny as u32,
            nz: nz as u32,
            z_begin: z0 as u32,
            z_count: (z1 - z0) as u32,
            buf_z0: bz0 as u32,
            inv_hx: (1.0 / field.spacing[0]) as f32,
            inv_hy: (1.0 / field.spacing[1]) as f32,
            inv_hz: (1.0 / field.spacing[2]) as f32,
        };
        let nout = (z1 - z0) as u64 * layer;
        let mut rec = ctx.begin()?;
        rec.begin_pass("flow: quantity");
        rec.dispatch(
            &pipeline,
            &[Bind::Buffer(&vectors), Bind::Range(&out, 0, 4 * nout)],
            bytemuck::bytes_of(&push),
            [groups, 1, 1],
        )?;
        rec.end_pass();
        timings.passes.extend(rec.submit()?.passes);
        let bytes = ctx.read_buffer(&out, 0, 4 * nout)?;
        result.extend_from_slice(bytemuck::cast_slice::<u8, f32>(&bytes));
    }
    Ok((result, timings))
}
