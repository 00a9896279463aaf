//! GPU EM passes (`glsl/gmm/estep.comp`): the E-step and the M-step's sufficient statistics
//! over all voxels (or over weighted histogram groups), reduced on the GPU to one partial per
//! workgroup and summed on the host in f64.
//!
//! How it works: per iteration the host writes K component records (log₂-normalizer, shift =
//! current mean, scaled precision matrix; see estep.comp) into a small buffer, dispatches the
//! pass over every feature chunk (one storage binding each, so volumes larger than
//! `maxStorageBufferRange` work), and reads back `groups × (6K + 1)` floats. K is a
//! specialization constant, so a fit with K components runs a pipeline compiled for exactly
//! K; pipelines are cached per K. The subgroup count per workgroup is derived from the
//! queried subgroup size, never assumed. The number of workgroups per dispatch follows the
//! dispatch's size (about 128 voxel pairs per invocation), up to the caller's setting.
//! The f64 twin is the CPU EM in this module's siblings.
//!
//! The pass keeps the component parameters in registers for the whole voxel loop and
//! reads two voxels per 16-byte load: on CPU devices, which fetch storage-buffer words one
//! lane at a time, loads inside the loop would dominate. `examples/em_variants.rs` compares
//! variants of the shader; their timings live in `benches/results/`.
//!
//! # Limitations
//! Per-invocation partial sums are f32 (each invocation adds about 256 voxels, or 128
//! groups; more when the caller caps the workgroups); the host sums the per-workgroup
//! partials in f64. Statistics are about the component means, so no large offsets cancel.

use std::collections::HashMap;

use crate::features::gpu::GpuFeatures;
use crate::features::Histogram2D;
use crate::gpu::{
    shaders, Bind, BindingKind, Buffer, BufferDesc, ComputePipeline, Context, GpuError,
    PipelineDesc, SpecValue, Timings,
};

use crate::gpu::shader_ids as ids;

/// Threads per workgroup of the EM pass.
const LOCAL: u32 = ids::ESTEP_LOCAL;

/// Items (voxel pairs or groups) each invocation should visit per pass: enough to amortize
/// the per-invocation parameter loads and the subgroup/shared-memory reduction (on a CPU
/// device each reduction step is a serial loop over the lanes), few enough that the f32
/// register sums stay short.
const ITEMS_PER_INVOCATION: u64 = 128;

/// Fewest workgroups of a dispatch (when the caller allows as many): small dispatches (a
/// few thousand histogram groups) still spread over a CPU device's worker threads or a GPU's
/// compute units; the extra partial sums cost nothing there.
const MIN_GROUPS: u64 = 16;

/// Workgroups for one dispatch over `items` items: as many as the items fill at
/// [`ITEMS_PER_INVOCATION`] each, at least [`MIN_GROUPS`], at most `cap` (the caller's
/// setting, itself clamped to the device limit).
fn dispatch_groups(items: u64, cap: u32) -> u32 {
    let want = items
        .div_ceil(LOCAL as u64 * ITEMS_PER_INVOCATION)
        .max(MIN_GROUPS);
    want.min(cap as u64).max(1) as u32
}

/// The push constants of `glsl/gmm/estep.comp` (`Push`, std430).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct EstepPush {
    /// Points or groups in this dispatch.
    pub count: u32,
    /// First workgroup slot of this dispatch in the partials buffer.
    pub out_base: u32,
}

/// One component as `glsl/gmm/estep.comp` reads it from `Params` (two `vec4`, std430), in
/// log₂ units: log₂ π_j N(x) = c − |z|² with d = x − shift and the whitened offset
/// z = (r11 d_x, r22 (d_y − m d_x)) (the shader's comment derives it).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct ComponentGpu {
    /// c = log₂ e · (log π_j − log 2π − ½ log|Σ_j|).
    pub c: f32,
    /// The shift (the component mean).
    pub shift: [f32; 2],
    /// r11 = σ / √Σ_xx with σ = √(½ log₂ e).
    pub r11: f32,
    /// (m, r22, 0): m = Σ_xy / Σ_xx, r22 = σ · √(Σ_xx / |Σ|).
    pub white: [f32; 3],
    /// Padding (0).
    pub pad1: f32,
}

/// One weighted group as `glsl/gmm/estep.comp` reads it from `Groups` (two `vec4`, std430).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct GroupGpu {
    /// Group mean.
    pub mean: [f32; 2],
    /// Weight.
    pub weight: f32,
    /// Padding (0).
    pub pad0: f32,
    /// Within-group covariance [xx, xy, yy].
    pub cov: [f32; 3],
    /// Padding (0).
    pub pad1: f32,
}

/// Largest K a GPU pass supports (registers: 6K accumulators per invocation).
pub const MAX_GPU_COMPONENTS: usize = 32;

/// Raw per-component sums of one pass (see the module docs), in f64.
#[derive(Clone, Debug, PartialEq)]
pub struct PassStats {
    /// Σ w r_j.
    pub n: Vec<f64>,
    /// Σ w r_j (x − shift_j).
    pub s: Vec<[f64; 2]>,
    /// Σ w r_j (x − shift_j)(x − shift_j)ᵀ (+ within-group covariance) as [xx, xy, yy].
    pub m: Vec<[f64; 3]>,
    /// Σ w log p(x) (or the grouped lower bound).
    pub loglik: f64,
}

/// One component as the GPU pass needs it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PassComponent {
    /// Mixture weight π_j (> 0).
    pub weight: f64,
    /// Mean μ_j (also the shift of the statistics).
    pub mean: [f64; 2],
    /// Covariance [xx, xy, yy], positive definite.
    pub cov: [f64; 3],
}

impl PassComponent {
    /// The components of a mixture, in order.
    pub fn from_mixture(mix: &super::Mixture) -> Vec<Self> {
        mix.weights
            .iter()
            .zip(&mix.comps)
            .map(|(&w, g)| Self {
                weight: w,
                mean: g.mean,
                cov: g.cov,
            })
            .collect()
    }
}

enum Source<'a> {
    /// Borrowed feature chunks: (buffer index into `chunks`, count).
    Points,
    /// Owned group buffer and group count.
    Groups { buffer: Buffer, count: u64 },
    /// Per-voxel features on the host in chunks of `chunk` voxels: the first
    /// `resident.len()` chunks uploaded once, the others streamed through `scratch` every pass.
    Host {
        points: &'a [[f32; 2]],
        chunk: usize,
        resident: Vec<Buffer>,
        scratch: Option<Buffer>,
    },
    /// Feature chunks handed in per call ([`GpuEmData::accumulate_chunk`]).
    External,
}

/// EM data resident on the GPU: either the per-voxel features of [`GpuFeatures`] or the
/// occupied bins of a histogram as weighted groups. Its GPU buffers and pipelines free
/// themselves when it is dropped.
///
/// `workgroups` (constructors) is the most workgroups one dispatch uses; a dispatch with
/// few items uses fewer, so that each invocation has about `ITEMS_PER_INVOCATION` voxel
/// pairs or groups to visit.
pub struct GpuEmData<'a> {
    ctx: &'a Context,
    chunks: Vec<(&'a Buffer, u64, u64)>,
    source: Source<'a>,
    total_weight: f64,
    params: Buffer,
    partials: Buffer,
    workgroups: u32,
    pipelines: HashMap<usize, ComputePipeline>,
    /// GPU time of all passes so far.
    pub timings: Timings,
    /// Number of passes run.
    pub passes: u64,
}

impl<'a> GpuEmData<'a> {
    /// EM over every voxel of `features` (which must have been computed with
    /// `keep_features`).
    ///
    /// # Errors
    /// Missing per-voxel features, GPU failures.
    pub fn from_features(
        ctx: &'a Context,
        features: &'a GpuFeatures,
        workgroups: u32,
    ) -> Result<Self, GpuError> {
        if features.chunks.is_empty() {
            return Err(GpuError::Usage(
                "voxel EM needs per-voxel features on the GPU (compute them with keep_features)"
                    .into(),
            ));
        }
        // Dispatched in pieces of SPLIT_LAYERS layers when the binding offsets allow: a
        // distributed run cuts the volume on multiples of that many layers, so its E-step
        // partial sums are the ones of this pass (`dist::fit::fit_voxels`).
        let layer = (features.dims[0] * features.dims[1]) as u64;
        let piece = crate::features::stream::SPLIT_LAYERS as u64 * layer;
        let align = ctx.info().min_storage_buffer_offset_alignment.max(1);
        let split = !features.chunks.is_empty() && (8 * piece).is_multiple_of(align);
        let mut chunks: Vec<(&Buffer, u64, u64)> = Vec::new();
        for c in &features.chunks {
            if split {
                let mut at = 0;
                while at < c.voxels {
                    let n = piece.min(c.voxels - at);
                    chunks.push((&c.buffer, at, n));
                    at += n;
                }
            } else {
                chunks.push((&c.buffer, 0, c.voxels));
            }
        }
        let total = chunks.iter().map(|c| c.2).sum::<u64>() as f64;
        Self::new(ctx, chunks, Source::Points, total, workgroups)
    }

    /// EM over the occupied bins of a histogram: group mean, count and within-bin covariance.
    ///
    /// # Errors
    /// An empty histogram, GPU failures.
    pub fn from_histogram(
        ctx: &'a Context,
        h: &Histogram2D,
        workgroups: u32,
    ) -> Result<Self, GpuError> {
        let groups = h.occupied().filter_map(|b| {
            let (m, c) = (h.bin_mean(b)?, h.bin_cov(b)?);
            Some((h.count[b], m, c))
        });
        Self::from_groups(ctx, groups, workgroups)
    }

    /// EM over arbitrary weighted groups (weight, mean, within-group covariance [xx, xy, yy]),
    /// e.g. `GroupedData::groups()` of a histogram with its atoms split out, so the GPU pass
    /// sees exactly the groups its CPU twin sees.
    ///
    /// # Errors
    /// No group with positive weight, GPU failures.
    pub fn from_groups(
        ctx: &'a Context,
        groups: impl Iterator<Item = (f64, [f64; 2], [f64; 3])>,
        workgroups: u32,
    ) -> Result<Self, GpuError> {
        let mut data: Vec<GroupGpu> = Vec::new();
        let mut total = 0.0;
        for (w, m, c) in groups {
            if !(w > 0.0) {
                continue;
            }
            data.push(GroupGpu {
                mean: [m[0] as f32, m[1] as f32],
                weight: w as f32,
                pad0: 0.0,
                cov: [c[0] as f32, c[1] as f32, c[2] as f32],
                pad1: 0.0,
            });
            total += w;
        }
        if data.is_empty() {
            return Err(GpuError::Usage("no group has positive weight".into()));
        }
        let count = data.len() as u64;
        let mut buffer = ctx.create_buffer(
            BufferDesc::gpu_only(std::mem::size_of_val(&data[..]) as u64),
            "gmm: histogram groups",
        )?;
        ctx.write_buffer(&mut buffer, 0, bytemuck::cast_slice(&data))?;
        Self::new(
            ctx,
            Vec::new(),
            Source::Groups { buffer, count },
            total,
            workgroups,
        )
    }

    /// EM over per-voxel features held on the host (voxel EM beyond device memory): chunks
    /// of `chunk_voxels` voxels (even, ≥ 2); as many leading chunks as `resident_bytes`
    /// allows stay on the device, the rest are uploaded through one scratch buffer in every
    /// pass. With chunks equal to [`GpuFeatures`]' slabs, every pass gives the same sums as
    /// [`GpuEmData::from_features`] on device-resident features. Device memory:
    /// `resident_bytes` plus one chunk (8 bytes per voxel) plus the partial sums.
    ///
    /// # Errors
    /// An empty point set, a chunk larger than one storage binding, GPU failures.
    pub fn from_host_points(
        ctx: &'a Context,
        points: &'a [[f32; 2]],
        chunk_voxels: usize,
        resident_bytes: u64,
        workgroups: u32,
    ) -> Result<Self, GpuError> {
        if points.is_empty() {
            return Err(GpuError::Usage("voxel EM over no voxels".into()));
        }
        let chunk = chunk_voxels.max(2).min(points.len());
        let bytes = 8 * chunk as u64;
        let info = ctx.info();
        if bytes
            > info
                .max_storage_buffer_range
                .min(info.max_memory_allocation_size)
        {
            return Err(GpuError::Usage(format!(
                "a feature chunk of {chunk} voxels ({bytes} bytes) exceeds one storage binding"
            )));
        }
        let n_chunks = points.len().div_ceil(chunk);
        let n_resident = ((resident_bytes / bytes) as usize).min(n_chunks);
        let mut resident = Vec::with_capacity(n_resident);
        for c in 0..n_resident {
            let part = &points[c * chunk..((c + 1) * chunk).min(points.len())];
            let mut b = ctx.create_buffer(
                BufferDesc::gpu_only(8 * part.len() as u64),
                &format!("gmm: resident features {c}"),
            )?;
            ctx.write_buffer(&mut b, 0, bytemuck::cast_slice(part))?;
            resident.push(b);
        }
        let scratch = if n_resident < n_chunks {
            Some(ctx.create_buffer(BufferDesc::gpu_only(bytes), "gmm: streamed features")?)
        } else {
            None
        };
        let total = points.len() as f64;
        let mut d = Self::new(
            ctx,
            Vec::new(),
            Source::Host {
                points,
                chunk,
                resident,
                scratch,
            },
            total,
            workgroups,
        )?;
        d.ensure_partials(n_resident.max(1))?;
        Ok(d)
    }

    /// EM statistics over feature chunks that the caller hands in one at a time
    /// ([`GpuEmData::accumulate_chunk`]), e.g. the slabs of a streamed feature pass.
    ///
    /// # Errors
    /// GPU failures.
    pub fn external(ctx: &'a Context, workgroups: u32) -> Result<Self, GpuError> {
        Self::new(ctx, Vec::new(), Source::External, 0.0, workgroups)
    }

    fn ensure_partials(&mut self, dispatches: usize) -> Result<(), GpuError> {
        let stats = (6 * MAX_GPU_COMPONENTS + 1) as u64;
        let need = 4 * stats * self.workgroups as u64 * dispatches as u64;
        if self.partials.size() < need {
            self.partials = self
                .ctx
                .create_buffer(BufferDesc::gpu_only(need), "gmm: partials")?;
        }
        Ok(())
    }

    fn new(
        ctx: &'a Context,
        chunks: Vec<(&'a Buffer, u64, u64)>,
        source: Source<'a>,
        total_weight: f64,
        workgroups: u32,
    ) -> Result<Self, GpuError> {
        let workgroups = workgroups.clamp(1, ctx.info().max_compute_workgroup_count[0]);
        let n_dispatch = chunks.len().max(1) as u64;
        let stats = (6 * MAX_GPU_COMPONENTS + 1) as u64;
        let params = ctx.create_buffer(
            BufferDesc::gpu_only((std::mem::size_of::<ComponentGpu>() * MAX_GPU_COMPONENTS) as u64),
            "gmm: component params",
        )?;
        let partials = ctx.create_buffer(
            BufferDesc::gpu_only(4 * stats * workgroups as u64 * n_dispatch),
            "gmm: partials",
        )?;
        Ok(Self {
            ctx,
            chunks,
            source,
            total_weight,
            params,
            partials,
            workgroups,
            pipelines: HashMap::new(),
            timings: Timings::default(),
            passes: 0,
        })
    }

    /// Σ of the data weights (voxel count for voxel data).
    pub fn total_weight(&self) -> f64 {
        self.total_weight
    }

    /// Number of points (voxels or groups) a pass visits.
    pub fn len(&self) -> u64 {
        match &self.source {
            Source::Points => self.chunks.iter().map(|c| c.2).sum(),
            Source::Groups { count, .. } => *count,
            Source::Host { points, .. } => points.len() as u64,
            Source::External => 0,
        }
    }

    /// True when there is nothing to fit.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn pipeline(&mut self, k: usize) -> Result<&ComputePipeline, GpuError> {
        if !self.pipelines.contains_key(&k) {
            let sg = self.ctx.info().subgroup_size.max(1);
            // Room for the subgroups of one workgroup: from the reported size, but at least as
            // many as 8-wide subgroups would need, since some drivers run compute narrower
            // than the size they report.
            let nsub = LOCAL.div_ceil(sg).max(LOCAL / 8);
            let input = if matches!(self.source, Source::Groups { .. }) {
                ids::ESTEP_INPUT_GROUPS
            } else {
                ids::ESTEP_INPUT_POINTS
            };
            let p = self.ctx.create_pipeline(&PipelineDesc {
                name: if input == ids::ESTEP_INPUT_GROUPS {
                    "gmm: grouped E-step + statistics"
                } else {
                    "gmm: E-step + statistics"
                },
                spirv: shaders::GMM_ESTEP_COMP,
                bindings: &[BindingKind::StorageBuffer; 4],
                push_constant_bytes: std::mem::size_of::<EstepPush>() as u32,
                spec: &[
                    (ids::ESTEP_SPEC_LOCAL, SpecValue::U32(LOCAL)),
                    (ids::ESTEP_SPEC_K, SpecValue::U32(k as u32)),
                    (ids::ESTEP_SPEC_NSUB, SpecValue::U32(nsub)),
                    (ids::ESTEP_SPEC_INPUT, SpecValue::U32(input)),
                ],
            })?;
            self.pipelines.insert(k, p);
        }
        Ok(&self.pipelines[&k])
    }

    /// Validates the components and writes their records; returns K.
    fn load_params(&mut self, comps: &[PassComponent]) -> Result<usize, GpuError> {
        let k = comps.len();
        if k == 0 || k > MAX_GPU_COMPONENTS {
            return Err(GpuError::Usage(format!(
                "GPU EM supports 1..={MAX_GPU_COMPONENTS} components, {k} requested"
            )));
        }
        if !comps.iter().any(|c| c.weight > 0.0) {
            return Err(GpuError::Usage(
                "every component has weight 0: nothing can take responsibility".into(),
            ));
        }
        let mut rec_params: Vec<ComponentGpu> = Vec::with_capacity(k);
        for (j, c) in comps.iter().enumerate() {
            let [a, b, d] = c.cov;
            let det = a * d - b * b;
            if !(det > 0.0 && a > 0.0 && c.weight >= 0.0 && det.is_finite()) {
                return Err(GpuError::Usage(format!(
                    "component {j}: covariance {:?} is not positive definite or weight {} < 0",
                    c.cov, c.weight
                )));
            }
            // The shader works in log₂ units (exp2/log2 without extra multiplies); the
            // constants are folded here in f64, once per pass. A component whose weight died
            // (incremental EM can drive π_j to exactly 0) takes no responsibility: ln 0 = −∞
            // becomes a finite −1e30 so that f32 arithmetic in the shader never meets an
            // infinity (exp2(l − lmax) underflows to exactly 0).
            let log2e = std::f64::consts::LOG2_E;
            let log_norm = if c.weight > 0.0 {
                c.weight.ln() - (2.0 * std::f64::consts::PI).ln() - 0.5 * det.ln()
            } else {
                -1e30
            };
            let sigma = (0.5 * log2e).sqrt();
            rec_params.push(ComponentGpu {
                c: (log2e * log_norm) as f32,
                shift: [c.mean[0] as f32, c.mean[1] as f32],
                r11: (sigma / a.sqrt()) as f32,
                white: [(b / a) as f32, (sigma * (a / det).sqrt()) as f32, 0.0],
                pad1: 0.0,
            });
        }
        self.ctx
            .write_buffer(&mut self.params, 0, bytemuck::cast_slice(&rec_params))?;
        self.pipeline(k)?;
        Ok(k)
    }

    /// One E-step + statistics pass for the given components (shift = each mean).
    ///
    /// # Errors
    /// More than [`MAX_GPU_COMPONENTS`] components, non-PD covariances, GPU failures,
    /// external data (use [`GpuEmData::accumulate_chunk`]).
    pub fn pass(&mut self, comps: &[PassComponent]) -> Result<PassStats, GpuError> {
        if matches!(self.source, Source::External) {
            return Err(GpuError::Usage(
                "external EM data: hand the chunks in with accumulate_chunk".into(),
            ));
        }
        let k = self.load_params(comps)?;
        let mut sums = vec![0.0f64; 6 * k + 1];
        let ctx = self.ctx;
        let b = Batch {
            ctx,
            pipeline: &self.pipelines[&k],
            params: &self.params,
            partials: &self.partials,
            k,
            cap: self.workgroups,
        };
        let timings = &mut self.timings;
        match &mut self.source {
            Source::Points => {
                let items: Vec<Item<'_>> = self
                    .chunks
                    .iter()
                    .map(|&(buf, at, n)| Item::Points(buf, at, n))
                    .collect();
                b.run(&items, timings, &mut sums)?;
            }
            Source::Groups { buffer, count } => {
                b.run(&[Item::Groups(buffer, *count)], timings, &mut sums)?;
            }
            Source::Host {
                points,
                chunk,
                resident,
                scratch,
            } => {
                let items: Vec<Item<'_>> = resident
                    .iter()
                    .map(|buf| Item::Points(buf, 0, buf.size() / 8))
                    .collect();
                b.run(&items, timings, &mut sums)?;
                let n_chunks = points.len().div_ceil(*chunk);
                for c in resident.len()..n_chunks {
                    let part = &points[c * *chunk..((c + 1) * *chunk).min(points.len())];
                    let sc = scratch.as_mut().expect("scratch exists when chunks stream");
                    ctx.write_buffer(sc, 0, bytemuck::cast_slice(part))?;
                    b.run(
                        &[Item::Points(sc, 0, part.len() as u64)],
                        timings,
                        &mut sums,
                    )?;
                }
            }
            Source::External => unreachable!("refused above"),
        }
        self.passes += 1;
        Ok(finish_sums(&sums, k))
    }

    /// Starts a pass over external chunks ([`GpuEmData::external`]): loads the components
    /// and returns the zeroed running sums for [`GpuEmData::accumulate_chunk`].
    ///
    /// # Errors
    /// As [`GpuEmData::pass`].
    pub fn begin_external(&mut self, comps: &[PassComponent]) -> Result<Vec<f64>, GpuError> {
        let k = self.load_params(comps)?;
        Ok(vec![0.0; 6 * k + 1])
    }

    /// Adds the statistics of `voxels` features in `buffer` (`vec2` each) to `sums`.
    ///
    /// # Errors
    /// Sums not from [`GpuEmData::begin_external`], GPU failures.
    pub fn accumulate_chunk(
        &mut self,
        buffer: &Buffer,
        voxels: u64,
        sums: &mut [f64],
    ) -> Result<(), GpuError> {
        let k = (sums.len().saturating_sub(1)) / 6;
        if k == 0 || !self.pipelines.contains_key(&k) {
            return Err(GpuError::Usage(
                "accumulate_chunk needs the sums of begin_external".into(),
            ));
        }
        let b = Batch {
            ctx: self.ctx,
            pipeline: &self.pipelines[&k],
            params: &self.params,
            partials: &self.partials,
            k,
            cap: self.workgroups,
        };
        b.run(&[Item::Points(buffer, 0, voxels)], &mut self.timings, sums)?;
        self.total_weight += voxels as f64;
        Ok(())
    }

    /// Ends a pass over external chunks.
    pub fn end_external(&mut self, sums: &[f64]) -> PassStats {
        self.passes += 1;
        finish_sums(sums, (sums.len().saturating_sub(1)) / 6)
    }
}

/// One dispatch's data: feature chunk (`vec2` per voxel, count) or weighted groups.
enum Item<'b> {
    /// Voxels `[offset, offset + count)` of a buffer of vec2.
    Points(&'b Buffer, u64, u64),
    Groups(&'b Buffer, u64),
}

/// What the dispatches of one submit share.
struct Batch<'b> {
    ctx: &'b Context,
    pipeline: &'b ComputePipeline,
    params: &'b Buffer,
    partials: &'b Buffer,
    k: usize,
    cap: u32,
}

impl Batch<'_> {
    /// Dispatches `items` in one submit and adds their per-workgroup partials to `sums`, in
    /// order (so a pass cut into several submits sums exactly as one).
    fn run(
        &self,
        items: &[Item<'_>],
        timings: &mut Timings,
        sums: &mut [f64],
    ) -> Result<(), GpuError> {
        if items.is_empty() {
            return Ok(());
        }
        let k = self.k;
        let stats = 6 * k + 1;
        let mut rec = self.ctx.begin()?;
        rec.begin_pass("gmm: E-step + statistics");
        let mut slots = 0u32;
        for it in items {
            let (pts, grp, count, per, at) = match it {
                // Voxels are visited in pairs (estep.comp).
                Item::Points(b, at, n) => (*b, self.params, *n, *n / 2, *at),
                Item::Groups(b, n) => (self.params, *b, *n, *n, 0),
            };
            let groups = dispatch_groups(per, self.cap);
            let push = EstepPush {
                count: count as u32,
                out_base: slots,
            };
            let points = match it {
                Item::Points(..) => Bind::Range(pts, 8 * at, pts.size() - 8 * at),
                Item::Groups(..) => Bind::Buffer(pts),
            };
            rec.dispatch(
                self.pipeline,
                &[
                    points,
                    Bind::Buffer(grp),
                    Bind::Range(
                        self.params,
                        0,
                        (std::mem::size_of::<ComponentGpu>() * k) as u64,
                    ),
                    Bind::Buffer(self.partials),
                ],
                bytemuck::bytes_of(&push),
                [groups, 1, 1],
            )?;
            slots += groups;
        }
        rec.end_pass();
        let t = rec.submit()?;
        timings.passes.extend(t.passes);
        let bytes = self
            .ctx
            .read_buffer(self.partials, 0, 4 * stats as u64 * slots as u64)?;
        let vals: &[f32] = bytemuck::cast_slice(&bytes);
        for slot in vals.chunks_exact(stats) {
            for (acc, v) in sums.iter_mut().zip(slot) {
                *acc += *v as f64;
            }
        }
        Ok(())
    }
}

/// Raw sums of `6K + 1` values to [`PassStats`].
fn finish_sums(sums: &[f64], k: usize) -> PassStats {
    let mut out = PassStats {
        n: vec![0.0; k],
        s: vec![[0.0; 2]; k],
        m: vec![[0.0; 3]; k],
        // The shader sums log₂ p(x).
        loglik: sums[6 * k] * std::f64::consts::LN_2,
    };
    for j in 0..k {
        let o = 6 * j;
        out.n[j] = sums[o];
        out.s[j] = [sums[o + 1], sums[o + 2]];
        out.m[j] = [sums[o + 3], sums[o + 4], sums[o + 5]];
    }
    out
}

/// [`crate::gmm::EmData`] whose E-step and sufficient statistics (every EM iteration) run on
/// the GPU, while the rarely called, selection-type operations of k-means++ and greedy EM
/// (D² sampling, worst-explained items, candidate partial EM) use the f64 CPU twin over the
/// same data. The two agree to the tolerances stated in `tests/suite/gpu_em.rs`.
pub struct GpuEm<'a, C: super::EmData> {
    /// The GPU data.
    pub gpu: GpuEmData<'a>,
    /// The CPU twin over the same points or groups.
    pub cpu: C,
}

impl<'a, C: super::EmData> GpuEm<'a, C> {
    /// Pairs GPU data with its CPU twin.
    pub fn new(gpu: GpuEmData<'a>, cpu: C) -> Self {
        Self { gpu, cpu }
    }
}

fn device(e: GpuError) -> super::GmmError {
    super::GmmError::Device(e.to_string())
}

impl<C: super::EmData> super::EmData for GpuEm<'_, C> {
    fn kind(&self) -> &'static str {
        self.cpu.kind()
    }
    fn total_weight(&self) -> f64 {
        self.gpu.total_weight()
    }
    fn loglik_rounding(&self) -> f64 {
        // f32 per-workgroup partials (compensated within each invocation, plain across the
        // subgroup and workgroup steps): a bound with a wide margin over their rounding.
        1e-6
    }
    fn accumulate(
        &mut self,
        mix: &super::Mixture,
        shifts: &[[f64; 2]],
    ) -> super::error::Result<super::SuffStats> {
        let means = mix.means();
        if shifts.len() != means.len() || shifts.iter().zip(&means).any(|(a, b)| a != b) {
            return Err(super::GmmError::InvalidData(
                "the GPU E-step accumulates about the component means only".into(),
            ));
        }
        if mix.k() > MAX_GPU_COMPONENTS {
            // Beyond the register budget of the GPU pass: the CPU twin takes over.
            return self.cpu.accumulate(mix, shifts);
        }
        let comps = PassComponent::from_mixture(mix);
        let st = self.gpu.pass(&comps).map_err(device)?;
        if !st.loglik.is_finite() || st.n.iter().any(|x| !x.is_finite()) {
            return Err(super::GmmError::InvalidData(
                "GPU E-step produced non-finite statistics".into(),
            ));
        }
        Ok(super::SuffStats {
            n: st.n,
            s: st.s,
            m: st.m,
            loglik: st.loglik,
            weight: self.gpu.total_weight(),
        })
    }
    fn d2_sample(
        &mut self,
        centres: &[[f64; 2]],
        u: f64,
    ) -> super::error::Result<Option<[f64; 2]>> {
        self.cpu.d2_sample(centres, u)
    }
    fn set_fixed(&mut self, mix: &super::Mixture) -> super::error::Result<f64> {
        self.cpu.set_fixed(mix)
    }
    fn worst_explained(
        &mut self,
        count: usize,
        min_sep: f64,
    ) -> super::error::Result<Vec<[f64; 2]>> {
        self.cpu.worst_explained(count, min_sep)
    }
    fn accumulate_candidates(
        &mut self,
        cands: &[super::Candidate],
    ) -> super::error::Result<Vec<super::SuffStats>> {
        self.cpu.accumulate_candidates(cands)
    }
    fn d2_total(&mut self, centres: &[[f64; 2]]) -> super::error::Result<f64> {
        self.cpu.d2_total(centres)
    }
    fn d2_pick(
        &mut self,
        centres: &[[f64; 2]],
        target: f64,
    ) -> super::error::Result<Option<[f64; 2]>> {
        self.cpu.d2_pick(centres, target)
    }
    fn worst_next(
        &mut self,
        chosen: &[[f64; 2]],
        min_sep: f64,
    ) -> super::error::Result<Option<(f64, [f64; 2])>> {
        self.cpu.worst_next(chosen, min_sep)
    }
}

#[cfg(test)]
mod tests {
    use super::dispatch_groups;

    /// Workgroup choice: the floor, the fill rule and the caller's cap, in that order.
    #[test]
    fn dispatch_groups_follows_size_floor_and_cap() {
        assert_eq!(dispatch_groups(0, 256), 16);
        assert_eq!(dispatch_groups(5000, 256), 16);
        // 1e6 pairs / (64 invocations × 128 pairs) = 122.07 → 123.
        assert_eq!(dispatch_groups(1_000_000, 256), 123);
        assert_eq!(dispatch_groups(100_000_000, 256), 256);
        assert_eq!(dispatch_groups(5000, 7), 7);
        assert_eq!(dispatch_groups(0, 1), 1);
        assert_eq!(dispatch_groups(100_000_000, 0), 1);
    }
}
