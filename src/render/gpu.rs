//! The GPU ray caster (`glsl/render/raycast.comp`) and its empty-space skipping
//! (`glsl/render/bricks.comp`).
//!
//! How it works: a [`GpuScene`] holds the sampled two-channel feature image of a volume
//! (from `features::gpu`) and, per 8³ brick, the min/max of the features over the texels a
//! trilinear sample inside the brick can touch. [`GpuRenderer::render`] uploads the visible
//! ETFs and the camera, marks bricks whose feature box gives every ETF a small extinction as
//! inactive, and dispatches one ray per invocation. The pipeline is specialized per scene:
//! ETF count, integration mode, shading, skipping and jitter are specialization constants,
//! so a scene pays for nothing it does not use; pipelines are cached per configuration.
//!
//! Cost on a CPU device such as lavapipe (8 rays per SIMD vector; a vector pays for every
//! branch one of its lanes takes): per sample one trilinear fetch and, per visible ETF, one
//! segment integral dominate. The march therefore visits sample points with at
//! most one fetch each, keeps the ETFs in registers, looks the brick mask up only when the
//! ray enters a new brick, and fetches nothing for segments that are culled.
//! [`RenderSettings::counters`] turns a frame into per-ray counters ([`RayCounters`]) to see
//! where the time goes (`voxmix bench render --counters`).
//!
//! Empty-space skipping and per-ETF culling error. With n visible ETFs and a per-unit-length
//! budget ε, ETF j may be dropped wherever its extinction is below ε/n, at three levels:
//! * per brick: the upper bound α_j exp(−½ q_j,min) over the brick's feature box (the exact
//!   minimum of the quadratic form over the box, [`quad_form_min_over_box`]) is below ε/n.
//!   The bounds are taken over the brick dilated by [`DILATION`] voxels, so a segment that
//!   starts in the brick stays inside them for steps ≤ 2 (per-brick culling is off for longer
//!   steps); a brick where all are culled is skipped whole (whole-brick skips only ever drop
//!   segments lying inside the brick, or starting in it while culling is on);
//! * per segment (analytic mode): the exact minimum of q_j along the segment's linear
//!   feature path exceeds q_cut,j = 2 ln(α_j n/ε), i.e. τ_j < ε/n on the whole segment
//!   (`EtfGpu::cull_q`, the shader's existing far-segment test with a lower threshold).
//!
//! Each (ETF, segment) pair is dropped at most once and only where τ_j < ε/n, so the optical
//! depth left out along a ray is Δ ≤ ε·L (L: ray length in the box, in length units, `docs/formats.md#length-unit`). Front-to-back
//! compositing is the colour of a ray's first interaction, with competing exponential clocks
//! per ETF (a pre-integrated segment interacts with probability 1 − e^{−R} and takes colour
//! c_j with probability R_j/R), so dropping clocks of total depth Δ changes the first
//! interaction with probability ≤ 1 − e^{−Δ}: with colours and background in [0, 1] every
//! channel (alpha included) changes by at most 1 − e^{−Δ} ≤ ε·L. voxmix sets ε = tolerance /
//! L_diag with the box diagonal L_diag ≥ L, so the pixel error is at most `skip_tolerance`,
//! by default [`DEFAULT_SKIP_TOLERANCE`] = half an 8-bit level (an 8-bit pixel moves by at
//! most one level). `tests/suite/gpu_render.rs` checks skipped against unskipped images.
//!
//! Constant-extinction bricks. A broad ETF gives the air or a homogeneous material a small
//! but not negligible extinction (the fog of an as-fitted model), so nothing there is
//! skippable and every step costs a fetch and an integral. Where a brick's feature box keeps
//! each ETF's extinction inside [τ_j,min, τ_j,max] (the exact bounds over the box: the
//! quadratic form's minimum, [`quad_form_min_over_box`], and its maximum at a corner,
//! [`quad_form_max_over_box`]) with Σ_j (τ_j,max − τ_j,min) ≤ ε_c, the ray caster integrates
//! the step-grid segments inside the brick as one segment of constant extinction τ̂_j (the
//! midpoints), with no fetch ([`brick_records`]). The same coupling of exponential clocks
//! bounds the change: along the chord both the exact and the stepped extinction of ETF j lie
//! in [τ_j,min, τ_j,max] (the trilinear features, and the linear path between two samples,
//! stay in the box), so the clocks differ by at most Σ_j (τ_j,max − τ_j,min) per unit length
//! and a pixel moves by at most ε_c·L. With constant bricks on, ε is split: ε/2 for dropping
//! ETFs and ε_c = ε/2, so the pixel bound stays `skip_tolerance`. Off for feature images
//! with missing voxels (their extinction is scaled per sample) and visibility frames (their
//! shares are per ETF); with shading only bricks whose value' is constant count, where the
//! shading's gradient is exactly 0.
//!
//! # Limitations
//! Hardware trilinear filtering: lavapipe filters in float, but some GPUs (NVIDIA) quantize
//! the filter weights to 8 bits, which perturbs features by up to 1/512 of a texel-to-texel
//! difference. Feature images are unorm16 (quantization 1.5e-5 in feature units).

use std::collections::HashMap;

use crate::features::gpu::GpuFeatures;
use crate::gpu::shader_ids as ids;
use crate::gpu::{
    shaders, Bind, BindingKind, Buffer, BufferDesc, ComputePipeline, Context, Format, GpuError,
    Image, ImageDesc, ImageUsage, PipelineDesc, SpecValue, Timings,
};
use crate::render::camera::{Camera, CameraGpu};
use crate::render::cpu::Integration;
use crate::tf::{Etf, EtfGpu};

/// Default largest pixel error of empty-space skipping and culling: half an 8-bit level.
pub const DEFAULT_SKIP_TOLERANCE: f64 = 0.5 / 255.0;

/// Ray-cast workgroup shape (pixels along x, y; see [`ids::RAYCAST_WORKGROUP_X`]).
pub const WORKGROUP: [u32; 2] = [ids::RAYCAST_WORKGROUP_X, ids::RAYCAST_WORKGROUP_Y];

/// Brick edge in voxels for empty-space skipping.
pub const BRICK: u32 = 8;

/// The push constants of `glsl/render/bricks.comp` (`Push`, std430: two `uvec4`).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct BricksPush {
    /// Bricks along x, y, z; brick edge in voxels.
    pub grid: [u32; 4],
    /// Volume dims; w: dilation in voxels.
    pub dims: [u32; 4],
}

/// The frame block of `glsl/render/raycast.comp` (`FrameBlock`, a std430 storage buffer).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FrameGpu {
    /// The camera (`Camera` of `glsl/common/camera.glsl`).
    pub camera: CameraGpu,
    /// xyz: box extent in world units; w: unit length (smallest spacing).
    pub box_extent: [f32; 4],
    /// Background RGBA.
    pub background: [f32; 4],
    /// x: step (units), y: transmittance threshold, z: jitter seed, w: shading ambient.
    pub march: [f32; 4],
    /// Bricks along x, y, z; brick edge in voxels.
    pub grid: [u32; 4],
    /// Volume dims (float); w: 0.
    pub dims: [f32; 4],
    /// xyz: world position of the feature image's corner (0 unless a slab of a distributed
    /// frame); w: start of the z range whose segments this frame integrates (world).
    pub image_origin: [f32; 4],
    /// xyz: world extent of the feature image; w: end of that z range.
    pub image_extent: [f32; 4],
    /// x, y: the bins of the per-bin visibility along value' and gradient' (0 without it).
    pub vis_grid: [u32; 4],
}

/// The order in which a whole frame's `n` blocks of rows are cast on `ctx`. A CPU device
/// (lavapipe) splits a dispatch's workgroups into one contiguous run per thread, so rows in
/// image order give one thread the top of the image and another the bottom, and the frame
/// takes as long as the costlier part: there the blocks go in [`spread_order`], where every
/// contiguous share (a half, a quarter, …) is spread over the whole image and the threads get
/// alike work. GPUs schedule workgroups dynamically and keep image order (neighbouring
/// workgroups share texture cache lines).
pub fn frame_order(ctx: &Context, n: u32) -> Vec<u32> {
    if ctx.info().kind == crate::gpu::DeviceKind::Cpu {
        spread_order(n)
    } else {
        (0..n).collect()
    }
}

/// The `n` blocks of rows of an image in an order whose every prefix is spread evenly over
/// the image (bit-reversed indices, the van der Corput sequence); its halves, quarters, …
/// are the blocks of each residue modulo 2, 4, … (for n a power of two).
pub fn spread_order(n: u32) -> Vec<u32> {
    let bits = u32::BITS - n.saturating_sub(1).leading_zeros();
    (0..1u64 << bits)
        .map(|i| {
            if bits == 0 {
                0
            } else {
                (i as u32).reverse_bits() >> (32 - bits)
            }
        })
        .filter(|&b| b < n)
        .collect()
}

/// Rows per block of a frame's rows (the ray cast's workgroup height): a frame can be cast a
/// few blocks at a time ([`GpuRenderer::render_blocks`]), for a refinement spread over window
/// frames.
pub const BLOCK_ROWS: u32 = WORKGROUP[1];

/// The part of a frame one process of a distributed render draws (sort-last, `dist`): its
/// feature image covers a z-slab of the volume with ghost layers, and it integrates only
/// the segments of the whole volume's step grid whose start lies in its own z range, so
/// that the slabs' images composite to the whole frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SlabDomain {
    /// The whole volume's box extent (world): rays, the step grid and the skip budget.
    pub box_extent: [f64; 3],
    /// World z of the feature image's first layer's lower face.
    pub image_z0: f64,
    /// The own z range `[lo, hi)` (world).
    pub own: [f64; 2],
}

/// An own range that covers everything.
const UNBOUNDED: f32 = 3.0e38;

/// Everything that changes the picture besides volume and ETFs.
#[derive(Clone, Debug, PartialEq)]
pub struct RenderSettings {
    /// The camera (its width and height are the image size).
    pub camera: Camera,
    /// Step between samples in units of the smallest spacing.
    pub step: f64,
    /// Integration mode.
    pub integration: Integration,
    /// Gradient headlight shading (off for verification).
    pub shading: bool,
    /// Ambient share of the shading.
    pub ambient: f64,
    /// Per-pixel jitter of the first sample with this seed.
    pub jitter: Option<u32>,
    /// Early termination when transmittance drops below this (`docs/image-model.md#step-and-early-termination`: ≤ 1e-3).
    pub min_transmittance: f64,
    /// Background RGBA (default opaque black).
    pub background: [f64; 4],
    /// Empty-space skipping with this maximum pixel error; `None` disables it.
    pub skip_tolerance: Option<f64>,
    /// Diagnostics: instead of the colour, each pixel gets the ray's counters
    /// `[segments integrated, steps skipped (whole bricks, constant-brick chords), ETF
    /// segment evaluations, terminated early]`
    /// (the last is −1 for a ray that misses the box). See [`RayCounters`].
    pub counters: bool,
    /// Render only a slab of a distributed frame (`None`: the whole scene).
    pub domain: Option<SlabDomain>,
    /// Also measure each ETF's visibility: its share of the image's opacity
    /// ([`FrameStats::visibility`], docs/image-model.md#visibility).
    pub visibility: bool,
    /// Also measure the visibility per feature bin on this grid of bins along value' and
    /// gradient' (the explorer's histogram): [`FrameStats::bin_visibility`].
    pub bin_visibility: Option<[u32; 2]>,
    /// With skipping: integrate constant-extinction bricks as single chords where the scene
    /// has enough of them (module docs; the pixel bound stays `skip_tolerance`).
    pub constant_bricks: bool,
}

impl RenderSettings {
    /// Verification defaults (`docs/image-model.md`): analytic, step 0.5, no shading, no jitter, T < 1e-3,
    /// black background, skipping with error ≤ [`DEFAULT_SKIP_TOLERANCE`].
    pub fn new(camera: Camera) -> Self {
        Self {
            camera,
            step: 0.5,
            integration: Integration::Analytic,
            shading: false,
            ambient: 0.3,
            jitter: None,
            min_transmittance: 1e-3,
            background: [0.0, 0.0, 0.0, 1.0],
            skip_tolerance: Some(DEFAULT_SKIP_TOLERANCE),
            counters: false,
            domain: None,
            visibility: false,
            bin_visibility: None,
            constant_bricks: true,
        }
    }
}

/// A volume ready to be ray cast: its feature image and brick bounds.
pub struct GpuScene {
    /// The sampled feature image (RG16 unorm or RG32 float).
    pub image: Image,
    /// vec4(min.xy, max.xy) per brick.
    pub bounds: Vec<[f32; 4]>,
    bounds_buffer: Buffer,
    /// Bricks per axis.
    pub grid: [u32; 3],
    /// Volume dims.
    pub dims: [usize; 3],
    /// Box extent in world units.
    pub extent: [f64; 3],
    /// Smallest spacing.
    pub unit: f64,
    /// GPU time of the brick pass.
    pub timings: Timings,
}

impl GpuScene {
    /// Takes the feature image out of `features` (which must have been computed with an
    /// image) and computes the brick bounds.
    ///
    /// # Errors
    /// Missing image, GPU failures.
    pub fn from_features(ctx: &Context, mut features: GpuFeatures) -> Result<Self, GpuError> {
        let image = features.image.take().ok_or_else(|| {
            GpuError::Usage("ray casting needs the feature image (FeatureOptions::image)".into())
        })?;
        let dims = features.dims;
        let spacing = features.spacing;
        drop(features);
        Self::from_image(ctx, image, dims, spacing)
    }

    /// A scene on a sampled feature image of `dims` texels with `spacing` (the formats of
    /// [`GpuScene::from_features`]), with its brick bounds computed.
    ///
    /// # Errors
    /// An image whose extent is not `dims`, GPU failures.
    pub fn from_image(
        ctx: &Context,
        image: Image,
        dims: [usize; 3],
        spacing: [f64; 3],
    ) -> Result<Self, GpuError> {
        let e = image.desc().extent;
        if [e[0] as usize, e[1] as usize, e[2] as usize] != dims {
            return Err(GpuError::Usage(format!(
                "feature image extent {e:?} is not the scene dims {dims:?}"
            )));
        }
        let grid = [
            (dims[0] as u32).div_ceil(BRICK),
            (dims[1] as u32).div_ceil(BRICK),
            (dims[2] as u32).div_ceil(BRICK),
        ];
        let nb = grid.iter().map(|&g| g as u64).product::<u64>();
        let bounds_buffer =
            ctx.create_buffer(BufferDesc::gpu_only(16 * nb), "render: brick bounds")?;
        let mut scene = Self {
            image,
            bounds: Vec::new(),
            bounds_buffer,
            grid,
            dims,
            extent: [
                dims[0] as f64 * spacing[0],
                dims[1] as f64 * spacing[1],
                dims[2] as f64 * spacing[2],
            ],
            unit: spacing[0].min(spacing[1]).min(spacing[2]),
            timings: Timings::default(),
        };
        scene.compute_bounds(ctx, nb)?;
        Ok(scene)
    }

    fn compute_bounds(&mut self, ctx: &Context, nb: u64) -> Result<(), GpuError> {
        let p = ctx.create_pipeline(&PipelineDesc {
            name: "render: brick bounds",
            spirv: shaders::RENDER_BRICKS_COMP,
            bindings: &[BindingKind::SampledImage, BindingKind::StorageBuffer],
            push_constant_bytes: std::mem::size_of::<BricksPush>() as u32,
            spec: &[],
        })?;
        let push = BricksPush {
            grid: [self.grid[0], self.grid[1], self.grid[2], BRICK],
            dims: [
                self.dims[0] as u32,
                self.dims[1] as u32,
                self.dims[2] as u32,
                DILATION,
            ],
        };
        let mut rec = ctx.begin()?;
        rec.begin_pass("render: brick bounds");
        rec.dispatch(
            &p,
            &[
                Bind::Sampled(&self.image),
                Bind::Buffer(&self.bounds_buffer),
            ],
            bytemuck::bytes_of(&push),
            [crate::gpu::groups_for(nb, ids::BRICKS_LOCAL), 1, 1],
        )?;
        rec.end_pass();
        self.timings = rec.submit()?;
        let bytes = ctx.read_buffer(&self.bounds_buffer, 0, 16 * nb)?;
        self.bounds = bytemuck::cast_slice::<u8, [f32; 4]>(&bytes).to_vec();
        Ok(())
    }

    /// Bytes of the feature image.
    pub fn image_bytes(&self) -> u64 {
        let d = self.image.desc();
        d.format.texel_size() * d.extent.iter().map(|&x| x as u64).product::<u64>()
    }

    /// True when the feature image carries a validity channel (the volume has missing
    /// voxels; `features::gpu::feature_image_format`).
    pub fn masked(&self) -> bool {
        self.image.desc().format == crate::gpu::Format::Rgba16Unorm
    }

    /// Box diagonal in length units (`docs/formats.md#length-unit`).
    pub fn diagonal_units(&self) -> f64 {
        (self.extent.iter().map(|e| e * e).sum::<f64>()).sqrt() / self.unit
    }
}

/// Minimum over the box [lo, hi] of the quadratic form (x − μ)ᵀP(x − μ) (P positive
/// definite, [xx, xy, yy]). Exact: 0 inside; otherwise the convex form attains its minimum on
/// the boundary, where each edge is a 1D quadratic minimized in closed form and clamped.
pub fn quad_form_min_over_box(mean: [f64; 2], p: [f64; 3], lo: [f64; 2], hi: [f64; 2]) -> f64 {
    if mean[0] >= lo[0] && mean[0] <= hi[0] && mean[1] >= lo[1] && mean[1] <= hi[1] {
        return 0.0;
    }
    let q = |dx: f64, dy: f64| p[0] * dx * dx + 2.0 * p[1] * dx * dy + p[2] * dy * dy;
    let mut best = f64::INFINITY;
    for x in [lo[0], hi[0]] {
        let dx = x - mean[0];
        let dy = if p[2] > 0.0 {
            (-p[1] * dx / p[2]).clamp(lo[1] - mean[1], hi[1] - mean[1])
        } else {
            0.0
        };
        best = best.min(q(dx, dy));
    }
    for y in [lo[1], hi[1]] {
        let dy = y - mean[1];
        let dx = if p[0] > 0.0 {
            (-p[1] * dy / p[0]).clamp(lo[0] - mean[0], hi[0] - mean[0])
        } else {
            0.0
        };
        best = best.min(q(dx, dy));
    }
    best.max(0.0)
}

/// Per-brick ETF masks: bit j is set where visible ETF j (in the order of
/// [`EtfGpu::visible`]) may reach `eps / n` inside the brick's feature bounds, n being the
/// number of visible ETFs, so that all culled ETFs together stay below `eps`. A mask of 0 marks
/// a brick that may be skipped whole. With more than 32 visible ETFs, masks are all-ones or 0.
pub fn brick_masks(bounds: &[[f32; 4]], etfs: &[Etf], eps: f64) -> Vec<u32> {
    brick_records(bounds, etfs, eps, None).0
}

/// What a constant-extinction brick ([`brick_records`]) may deviate from the true one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlatBudget {
    /// Per-unit-length budget: a brick is constant when Σ_j (τ_j,max − τ_j,min) over its
    /// feature box stays below it.
    pub eps: f64,
    /// The per-unit-length budget of dropping ETFs that goes with it (the rest of the skip
    /// budget).
    pub drop_eps: f64,
    /// Only bricks whose value' range is empty (shading: the gradient the shading takes from
    /// value' is then exactly 0 in the brick, so the unshaded constant colour is exact).
    pub exact_value: bool,
}

/// Constant-extinction bricks are used when at least this share of a scene's bricks is
/// constant (`voxmix bench render` on lavapipe: below it the march's extra branch costs more
/// than the chords save).
pub const FLAT_MIN_SHARE: f64 = 0.1;

/// Marks a brick record that is not constant.
pub const NOT_FLAT: [f32; 4] = [0.0, 0.0, 0.0, -1.0];

/// Largest of the quadratic form (x − μ)ᵀP(x − μ) over the box [lo, hi]: a convex function
/// takes its maximum over a box at a corner.
pub fn quad_form_max_over_box(mean: [f64; 2], p: [f64; 3], lo: [f64; 2], hi: [f64; 2]) -> f64 {
    let mut best = 0.0f64;
    for x in [lo[0], hi[0]] {
        for y in [lo[1], hi[1]] {
            let (dx, dy) = (x - mean[0], y - mean[1]);
            best = best.max(p[0] * dx * dx + 2.0 * p[1] * dx * dy + p[2] * dy * dy);
        }
    }
    best
}

/// A scene's constant-extinction bricks ([`brick_records`]).
#[derive(Clone, Debug, PartialEq)]
pub struct ConstantBricks {
    /// ETF masks for the dropping budget [`FlatBudget::drop_eps`], with
    /// [`ids::RAYCAST_FLAT_BIT`] set on the constant bricks.
    pub masks: Vec<u32>,
    /// Per brick `[Σ_j τ̂_j c_j, Σ_j τ̂_j]`, or [`NOT_FLAT`].
    pub records: Vec<[f32; 4]>,
    /// How many bricks are constant.
    pub count: usize,
}

/// Per-brick ETF masks for the dropping budget `eps` (as [`brick_masks`]) and, with a
/// [`FlatBudget`], in the same pass over the bricks, the scene's constant-extinction bricks: a
/// brick whose feature box keeps every visible ETF's extinction τ_j within
/// [τ_j,min, τ_j,max] with Σ_j (τ_j,max − τ_j,min) ≤ `flat.eps` gets
/// `[Σ_j τ̂_j c_j, Σ_j τ̂_j]` with τ̂_j the midpoint of each range; the ray caster then
/// integrates the ray's chord through the brick as one segment of constant extinction and
/// colour, with no feature fetch (module docs: the error bound). Only with fewer than 32
/// visible ETFs (so [`ids::RAYCAST_FLAT_BIT`] is no ETF's bit).
pub fn brick_records(
    bounds: &[[f32; 4]],
    etfs: &[Etf],
    eps: f64,
    flat: Option<FlatBudget>,
) -> (Vec<u32>, Option<ConstantBricks>) {
    let prepared: Vec<(&Etf, [f64; 3])> = etfs
        .iter()
        .filter(|e| e.visible)
        .map(|e| (e, e.precision()))
        .collect();
    let n = prepared.len().max(1) as f64;
    let share = eps / n;
    let flat = flat.filter(|_| prepared.len() < 32);
    let flat_share = flat.map_or(0.0, |f| f.drop_eps / n);
    let mut masks = Vec::with_capacity(bounds.len());
    let mut constant = flat.map(|_| ConstantBricks {
        masks: Vec::with_capacity(bounds.len()),
        records: Vec::with_capacity(bounds.len()),
        count: 0,
    });
    for b in bounds {
        let lo = [b[0] as f64, b[1] as f64];
        let hi = [b[2] as f64, b[3] as f64];
        let (mut mask, mut flat_mask) = (0u32, 0u32);
        let mut spread = 0.0f64;
        let mut rec = [0.0f64; 4];
        for (j, (e, p)) in prepared.iter().enumerate() {
            let (m, p, a, c) = (e.mean, *p, e.opacity, &e.color);
            if a.is_nan() || a <= 0.0 {
                continue;
            }
            let bit = if j < 32 { 1 << j } else { u32::MAX };
            let top = a * (-0.5 * quad_form_min_over_box(m, p, lo, hi)).exp();
            if top >= share {
                mask |= bit;
            }
            if flat.is_some() {
                if top >= flat_share {
                    flat_mask |= bit;
                }
                let bottom = a * (-0.5 * quad_form_max_over_box(m, p, lo, hi)).exp();
                spread += top - bottom;
                let mid = 0.5 * (top + bottom);
                for (r, ci) in rec.iter_mut().zip(c) {
                    *r += mid * ci;
                }
                rec[3] += mid;
            }
        }
        if prepared.len() > 32 && mask != 0 {
            mask = u32::MAX;
        }
        masks.push(mask);
        if let (Some(f), Some(cb)) = (flat, constant.as_mut()) {
            if flat_mask != 0 && spread <= f.eps && (!f.exact_value || b[0] == b[2]) {
                cb.masks.push(flat_mask | ids::RAYCAST_FLAT_BIT);
                cb.records.push(rec.map(|x| x as f32));
                cb.count += 1;
            } else {
                cb.masks.push(flat_mask);
                cb.records.push(NOT_FLAT);
            }
        }
    }
    (masks, constant)
}

fn visible_len(etfs: &[Etf]) -> usize {
    etfs.iter().filter(|e| e.visible).count()
}

/// Per-unit-length extinction budget ε of a skip tolerance (see the module docs): the pixel
/// error is at most ε times the longest ray, the box diagonal.
pub fn skip_epsilon(tolerance: f64, scene: &GpuScene) -> f64 {
    tolerance / scene.diagonal_units()
}

/// [`skip_epsilon`] of a frame: a slab of a distributed frame takes the whole box's
/// diagonal, so that every slab culls as the whole scene does.
fn frame_epsilon(tolerance: f64, scene: &GpuScene, domain: Option<&SlabDomain>) -> f64 {
    match domain {
        Some(d) => {
            let diag = d.box_extent.iter().map(|e| e * e).sum::<f64>().sqrt() / scene.unit;
            tolerance / diag
        }
        None => skip_epsilon(tolerance, scene),
    }
}

/// Squared whitened distance beyond which an ETF of peak extinction `opacity`, one of `n`
/// sharing the budget `eps`, stays below eps/n: 2 ln(opacity·n/eps), capped at the f32
/// underflow cut-off (negative when the ETF never reaches eps/n: always culled).
pub fn cull_q(opacity: f64, n: usize, eps: f64) -> f32 {
    let q = 2.0 * (opacity * n.max(1) as f64 / eps).ln();
    if q.is_nan() {
        crate::tf::shader::Q_CUTOFF_F32
    } else {
        (q as f32).min(crate::tf::shader::Q_CUTOFF_F32)
    }
}

/// Brick edge dilation (voxels) of the feature bounds: per-ETF culling is exact for steps up to
/// `DILATION − 1` voxels (see [`brick_masks`] and `glsl/render/bricks.comp`).
pub const DILATION: u32 = 3;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
struct Key {
    etfs: u32,
    mode: u32,
    shading: bool,
    skip: bool,
    jitter: bool,
    cull: bool,
    counters: bool,
    workgroup: [u32; 2],
    masked: bool,
    visibility: bool,
    flat: bool,
    bin_visibility: bool,
}

/// Statistics of one rendered frame.
#[derive(Clone, Debug, Default)]
pub struct FrameStats {
    /// GPU timings (pass "render: ray cast").
    pub timings: Timings,
    /// Bricks marked inactive (skipped) out of all bricks.
    pub bricks_skipped: usize,
    /// Bricks integrated as one constant-extinction chord ([`brick_records`]).
    pub bricks_flat: usize,
    /// All bricks.
    pub bricks: usize,
    /// ETFs rendered (visible, positive opacity).
    pub etfs: usize,
    /// With [`RenderSettings::visibility`]: per ETF of the list given to the renderer (0 for
    /// hidden ones), the sum over the image's pixels of its share of the pixel's opacity,
    /// divided by the pixel count: the ETFs' values add up to the image's mean opacity.
    pub visibility: Option<Vec<f64>>,
    /// With [`RenderSettings::bin_visibility`]: per feature bin (index x + bins_x·y), the
    /// opacity of the segments whose mid features fall in it (docs/image-model.md#visibility),
    /// summed over the pixels and divided by the pixel count: the bins add up to the image's
    /// mean opacity.
    pub bin_visibility: Option<Vec<f64>>,
}

/// Where a frame's work goes, summed from a [`RenderSettings::counters`] image.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RayCounters {
    /// Pixels whose ray crosses the box.
    pub rays: u64,
    /// Segments integrated (samples taken) over all rays.
    pub segments: f64,
    /// Steps jumped over by whole-brick skipping.
    pub skipped_steps: f64,
    /// (ETF, segment) evaluations after per-brick culling.
    pub etf_evaluations: f64,
    /// Rays stopped by early termination.
    pub terminated: u64,
}

impl RayCounters {
    /// Sums a counters image.
    pub fn from_pixels(px: &[[f32; 4]]) -> Self {
        let mut c = Self::default();
        for p in px.iter().filter(|p| p[3] >= 0.0) {
            c.rays += 1;
            c.segments += f64::from(p[0]);
            c.skipped_steps += f64::from(p[1]);
            c.etf_evaluations += f64::from(p[2]);
            c.terminated += u64::from(p[3] > 0.5);
        }
        c
    }
}

/// Renders [`GpuScene`]s; owns the target image and the cached pipelines.
pub struct GpuRenderer {
    pipelines: HashMap<Key, ComputePipeline>,
    target: Option<Image>,
    buffers: Vec<Buffer>,
}

impl Default for GpuRenderer {
    fn default() -> Self {
        Self::new()
    }
}

impl GpuRenderer {
    /// An empty renderer (pipelines are built on first use).
    pub fn new() -> Self {
        Self {
            pipelines: HashMap::new(),
            target: None,
            buffers: Vec::new(),
        }
    }

    fn pipeline(&mut self, ctx: &Context, key: Key) -> Result<&ComputePipeline, GpuError> {
        if let std::collections::hash_map::Entry::Vacant(slot) = self.pipelines.entry(key) {
            let p = ctx.create_pipeline(&PipelineDesc {
                name: "render: ray cast",
                spirv: shaders::RENDER_RAYCAST_COMP,
                bindings: &[
                    BindingKind::SampledImage,
                    BindingKind::StorageBuffer,
                    BindingKind::StorageImage,
                    BindingKind::StorageBuffer,
                    BindingKind::StorageBuffer,
                    BindingKind::StorageBuffer,
                    BindingKind::StorageBuffer,
                    BindingKind::StorageBuffer,
                    BindingKind::StorageBuffer,
                ],
                push_constant_bytes: 0,
                spec: &[
                    (ids::RAYCAST_SPEC_NUM_ETF, SpecValue::U32(key.etfs)),
                    (
                        ids::RAYCAST_SPEC_VISIBILITY,
                        SpecValue::Bool(key.visibility),
                    ),
                    (ids::RAYCAST_SPEC_MODE, SpecValue::U32(key.mode)),
                    (ids::RAYCAST_SPEC_SHADING, SpecValue::Bool(key.shading)),
                    (ids::RAYCAST_SPEC_SKIP, SpecValue::Bool(key.skip)),
                    (ids::RAYCAST_SPEC_JITTER, SpecValue::Bool(key.jitter)),
                    (ids::RAYCAST_SPEC_CULL, SpecValue::Bool(key.cull)),
                    (ids::RAYCAST_SPEC_COUNTERS, SpecValue::Bool(key.counters)),
                    (
                        ids::RAYCAST_SPEC_WORKGROUP_X,
                        SpecValue::U32(key.workgroup[0]),
                    ),
                    (
                        ids::RAYCAST_SPEC_WORKGROUP_Y,
                        SpecValue::U32(key.workgroup[1]),
                    ),
                    (ids::RAYCAST_SPEC_MASKED, SpecValue::Bool(key.masked)),
                    (ids::RAYCAST_SPEC_FLAT, SpecValue::Bool(key.flat)),
                    (
                        ids::RAYCAST_SPEC_BIN_VISIBILITY,
                        SpecValue::Bool(key.bin_visibility),
                    ),
                ],
            })?;
            slot.insert(p);
        }
        Ok(&self.pipelines[&key])
    }

    /// Renders one frame and returns linear RGBA floats (row 0 at the top).
    ///
    /// # Errors
    /// Bad settings, GPU failures.
    pub fn render(
        &mut self,
        ctx: &Context,
        scene: &GpuScene,
        etfs: &[Etf],
        s: &RenderSettings,
    ) -> Result<(Vec<[f32; 4]>, FrameStats), GpuError> {
        let (width, height) = (s.camera.width, s.camera.height);
        let order = frame_order(ctx, height.div_ceil(BLOCK_ROWS));
        let (px, stats) = self.render_blocks(ctx, scene, etfs, s, &order)?;
        if order.windows(2).all(|w| w[0] < w[1]) {
            return Ok((px, stats));
        }
        // Back into image order.
        let (w, b) = (width as usize, BLOCK_ROWS as usize);
        let mut image = vec![[0.0f32; 4]; w * height as usize];
        let mut at = 0;
        for &blk in &order {
            let first = blk as usize * b;
            let n = w * (height as usize - first).min(b);
            image[w * first..w * first + n].copy_from_slice(&px[at..at + n]);
            at += n;
        }
        Ok((image, stats))
    }

    /// Renders the rows of the listed blocks ([`BLOCK_ROWS`] rows each; block b holds rows
    /// `b·BLOCK_ROWS ..`, the last one as many as the image has) of the frame `s` describes,
    /// in any order, and returns their pixels block after block. Every pixel is computed as in
    /// the whole frame, so a frame's blocks put together are the frame; the visibility shares
    /// are the means over these rows.
    ///
    /// # Errors
    /// Bad settings, no blocks, a block outside the image or listed twice, GPU failures.
    pub fn render_blocks(
        &mut self,
        ctx: &Context,
        scene: &GpuScene,
        etfs: &[Etf],
        s: &RenderSettings,
        blocks: &[u32],
    ) -> Result<(Vec<[f32; 4]>, FrameStats), GpuError> {
        let (width, full_height) = (s.camera.width, s.camera.height);
        if width == 0 || full_height == 0 {
            return Err(GpuError::Usage("image size must be positive".into()));
        }
        let n_blocks = full_height.div_ceil(BLOCK_ROWS);
        let mut seen = vec![false; n_blocks as usize];
        for &b in blocks {
            match seen.get_mut(b as usize) {
                Some(s) if !*s => *s = true,
                Some(_) => {
                    return Err(GpuError::Usage(format!("block {b} listed twice")));
                }
                None => {
                    return Err(GpuError::Usage(format!(
                        "block {b} outside a {full_height}-row image ({n_blocks} blocks)"
                    )));
                }
            }
        }
        if blocks.is_empty() {
            return Err(GpuError::Usage("no blocks of rows to render".into()));
        }
        // The target holds whole blocks; rows past the image's last one stay unwritten and
        // are left out of what is returned.
        let height = BLOCK_ROWS * blocks.len() as u32;
        let rows_of = |b: u32| (full_height - b * BLOCK_ROWS).min(BLOCK_ROWS);
        let real_rows: u32 = blocks.iter().map(|&b| rows_of(b)).sum();
        if !(s.step.is_finite() && s.step > 0.0) {
            return Err(GpuError::Usage(format!(
                "step must be a positive number of voxels, got {}",
                s.step
            )));
        }
        let mut visible: Vec<EtfGpu> = EtfGpu::visible(etfs);
        let nb = scene.bounds.len();
        // Constant-extinction bricks: not where the extinction is scaled per sample (missing
        // voxels) or split per ETF (visibility); with shading only where value' is constant.
        let flat_on = s.skip_tolerance.is_some()
            && !scene.masked()
            && !s.visibility
            && s.bin_visibility.is_none()
            && s.constant_bricks;
        let (active, flats, skip, flat_bricks) = match s.skip_tolerance {
            Some(tol) if !visible.is_empty() => {
                let eps = frame_epsilon(tol, scene, s.domain.as_ref());
                // Half the budget for dropping ETFs, half for constant bricks; a scene with
                // few constant bricks leaves them out (the march's extra branch costs more
                // than they save) and gives dropping the whole budget. One pass over the
                // bricks gives the masks for both.
                let flat = flat_on.then_some(FlatBudget {
                    eps: 0.5 * eps,
                    drop_eps: 0.5 * eps,
                    exact_value: s.shading,
                });
                let (plain, constant) = brick_records(&scene.bounds, etfs, eps, flat);
                let (m, f, drop_eps, count) =
                    match constant.filter(|c| c.count as f64 >= FLAT_MIN_SHARE * nb as f64) {
                        Some(c) => (c.masks, c.records, 0.5 * eps, c.count),
                        None => (plain, Vec::new(), eps, 0),
                    };
                for (g, e) in visible.iter_mut().zip(etfs.iter().filter(|e| e.visible)) {
                    g.cull_q = cull_q(e.opacity, visible_len(etfs), drop_eps);
                }
                (m, f, true, count)
            }
            _ => (vec![u32::MAX; nb.max(1)], Vec::new(), false, 0),
        };
        let flat = flat_bricks > 0;
        let flats = if flats.is_empty() {
            vec![NOT_FLAT]
        } else {
            flats
        };
        // Culling per ETF is exact while a segment's end stays inside the dilated bounds.
        let cull = skip && visible.len() <= 32 && s.step <= f64::from(DILATION - 1);
        let skipped = if skip {
            active.iter().filter(|&&a| a == 0).count()
        } else {
            0
        };
        // Target image (reused while the width stays and it has the rows: a refinement's
        // bands differ in their number of blocks).
        let need_new = self
            .target
            .as_ref()
            .map(|t| t.extent()[0] != width || t.extent()[1] < height)
            .unwrap_or(true);
        if need_new {
            self.target = None;
            self.target = Some(ctx.create_image(
                ImageDesc {
                    extent: [width, height, 1],
                    format: Format::Rgba32Float,
                    usage: ImageUsage::Storage,
                },
                "render: target",
            )?);
        }
        self.buffers.clear();
        // With no visible ETF the image is the background: keep one dummy ETF record so the
        // pipeline has a valid binding, and render with NUM_ETF = 0.
        let etf_bytes: Vec<u8> = if visible.is_empty() {
            vec![0u8; std::mem::size_of::<EtfGpu>()]
        } else {
            bytemuck::cast_slice(&visible).to_vec()
        };
        let [ix, iy, iz] = scene.extent.map(|x| x as f32);
        let (box_extent, image_origin, image_extent) = match &s.domain {
            None => (
                [ix, iy, iz],
                [0.0, 0.0, 0.0, -UNBOUNDED],
                [ix, iy, iz, UNBOUNDED],
            ),
            Some(d) => (
                d.box_extent.map(|x| x as f32),
                [0.0, 0.0, d.image_z0 as f32, d.own[0] as f32],
                [ix, iy, iz, d.own[1] as f32],
            ),
        };
        let [ex, ey, ez] = box_extent;
        let frame = FrameGpu {
            camera: CameraGpu::from_camera(&s.camera),
            box_extent: [ex, ey, ez, scene.unit as f32],
            background: s.background.map(|x| x as f32),
            march: [
                s.step as f32,
                s.min_transmittance as f32,
                s.jitter.unwrap_or(0) as f32,
                s.ambient as f32,
            ],
            grid: [scene.grid[0], scene.grid[1], scene.grid[2], BRICK],
            dims: [
                scene.dims[0] as f32,
                scene.dims[1] as f32,
                scene.dims[2] as f32,
                0.0,
            ],
            image_origin,
            image_extent,
            vis_grid: {
                let [bx, by] = s.bin_visibility.unwrap_or([0, 0]);
                [bx, by, 0, 0]
            },
        };
        let mk = |ctx: &Context, bytes: &[u8], name: &str| -> Result<Buffer, GpuError> {
            let mut b = ctx.create_buffer(BufferDesc::gpu_only(bytes.len() as u64), name)?;
            ctx.write_buffer(&mut b, 0, bytes)?;
            Ok(b)
        };
        self.buffers.push(mk(ctx, &etf_bytes, "render: etfs")?);
        self.buffers.push(mk(
            ctx,
            bytemuck::cast_slice(&active),
            "render: brick activity",
        )?);
        self.buffers
            .push(mk(ctx, bytemuck::bytes_of(&frame), "render: frame")?);
        self.buffers.push(mk(
            ctx,
            bytemuck::cast_slice(&flats),
            "render: constant bricks",
        )?);
        self.buffers
            .push(mk(ctx, bytemuck::cast_slice(blocks), "render: row blocks")?);
        let key = Key {
            etfs: visible.len() as u32,
            mode: match s.integration {
                Integration::Analytic => ids::RAYCAST_MODE_ANALYTIC,
                Integration::Numeric => ids::RAYCAST_MODE_NUMERIC,
            },
            shading: s.shading,
            skip,
            jitter: s.jitter.is_some(),
            cull,
            counters: s.counters,
            workgroup: WORKGROUP,
            masked: scene.masked(),
            visibility: s.visibility && !visible.is_empty() && !s.counters,
            flat,
            bin_visibility: s.bin_visibility.is_some() && !visible.is_empty() && !s.counters,
        };
        self.pipeline(ctx, key)?;
        let p = &self.pipelines[&key];
        let target = self.target.as_ref().expect("created above");
        let out = ctx.create_buffer(
            BufferDesc::readback(16 * width as u64 * u64::from(height)),
            "render: readback",
        )?;
        let vis_bytes = if key.visibility {
            4 * u64::from(key.etfs) * u64::from(width) * u64::from(height)
        } else {
            4
        };
        if vis_bytes > ctx.info().max_storage_buffer_range {
            return Err(GpuError::Usage(format!(
                "visibility of {} ETFs over {width}×{height} pixels needs {vis_bytes} bytes, more than one storage binding",
                key.etfs
            )));
        }
        let vis = ctx.create_buffer(BufferDesc::readback(vis_bytes), "render: visibility")?;
        let n_bins = match s.bin_visibility {
            Some([bx, by]) if bx == 0 || by == 0 => {
                return Err(GpuError::Usage(format!(
                    "visibility bins must be positive, got {bx}×{by}"
                )));
            }
            Some([bx, by]) if key.bin_visibility => u64::from(bx) * u64::from(by),
            _ => 1,
        };
        if 8 * n_bins > ctx.info().max_storage_buffer_range {
            return Err(GpuError::Usage(format!(
                "visibility over {n_bins} bins needs {} bytes, more than one storage binding",
                8 * n_bins
            )));
        }
        let bins = ctx.create_buffer(BufferDesc::readback(8 * n_bins), "render: bin visibility")?;
        let mut rec = ctx.begin()?;
        rec.fill_buffer(&bins, 0, None, 0);
        rec.begin_pass("render: ray cast");
        rec.dispatch(
            p,
            &[
                Bind::Sampled(&scene.image),
                Bind::Buffer(&self.buffers[0]),
                Bind::StorageImage(target),
                Bind::Buffer(&self.buffers[1]),
                Bind::Buffer(&self.buffers[2]),
                Bind::Buffer(&vis),
                Bind::Buffer(&self.buffers[3]),
                Bind::Buffer(&self.buffers[4]),
                Bind::Buffer(&bins),
            ],
            &[],
            [
                width.div_ceil(key.workgroup[0]),
                height.div_ceil(key.workgroup[1]),
                1,
            ],
        )?;
        rec.end_pass();
        rec.copy_image_rows_to_buffer(target, &out, height);
        let t = rec.submit()?;
        let px = out
            .mapped()
            .map(|m| {
                let all = bytemuck::cast_slice::<u8, [f32; 4]>(m);
                let row = width as usize * BLOCK_ROWS as usize;
                let mut px = Vec::with_capacity(width as usize * real_rows as usize);
                for (i, &b) in blocks.iter().enumerate() {
                    px.extend_from_slice(&all[i * row..i * row + (rows_of(b) * width) as usize]);
                }
                px
            })
            .ok_or_else(|| GpuError::Usage("readback buffer is not mapped".into()))?;
        let visibility = if key.visibility {
            let m = vis
                .mapped()
                .ok_or_else(|| GpuError::Usage("visibility buffer is not mapped".into()))?;
            let v: &[f32] = bytemuck::cast_slice(m);
            let k = key.etfs as usize;
            // Summed in f64 per visible ETF, then spread back onto the given list.
            // (the rows of the image only: past its last row nothing was written).
            let mut sums = vec![0.0f64; k];
            let row = k * width as usize * BLOCK_ROWS as usize;
            for (i, &b) in blocks.iter().enumerate() {
                let real = &v[i * row..i * row + k * (rows_of(b) * width) as usize];
                for px in real.chunks_exact(k) {
                    for (s, &x) in sums.iter_mut().zip(px) {
                        *s += f64::from(x);
                    }
                }
            }
            let n = f64::from(width) * f64::from(real_rows);
            let mut it = sums.into_iter();
            Some(
                etfs.iter()
                    .map(|e| {
                        if e.visible {
                            it.next().unwrap_or(0.0) / n
                        } else {
                            0.0
                        }
                    })
                    .collect(),
            )
        } else {
            None
        };
        let bin_visibility = if key.bin_visibility {
            let m = bins
                .mapped()
                .ok_or_else(|| GpuError::Usage("bin visibility buffer is not mapped".into()))?;
            let words: &[u32] = bytemuck::cast_slice(m);
            let n = f64::from(width) * f64::from(real_rows) * f64::from(ids::RAYCAST_BIN_SCALE);
            Some(
                words
                    .chunks_exact(2)
                    .map(|w| (u64::from(w[0]) | (u64::from(w[1]) << 32)) as f64 / n)
                    .collect(),
            )
        } else {
            None
        };
        Ok((
            px,
            FrameStats {
                timings: t,
                bricks_skipped: skipped,
                bricks_flat: flat_bricks,
                bricks: nb,
                etfs: visible.len(),
                visibility,
                bin_visibility,
            },
        ))
    }
}
