//! GPU feature space: gradients, normalization, the sampled feature image and the 2D
//! histogram with per-bin moments (`glsl/features/features.comp`), processed in z-slabs.
//!
//! How it works: the volume is cut into slabs of whole z-layers such that one slab's
//! features fit a single storage-buffer binding (`maxStorageBufferRange`). Pass 1 streams the slabs (value' plus a halo layer on each side, normalized on
//! the host in f64) and reduces max |∇value'| per workgroup; pass 2 streams them again,
//! writes (value', gradient') per voxel into one buffer per slab (kept for voxel EM when
//! asked), packs them into the 3D feature image for rendering and accumulates the
//! histogram with 32-bit atomics in exact 64-bit fixed point (`glsl/common/fixed64.glsl`).
//! The f64 twin is [`super::compute_features_f64`].
//!
//! # Limitations
//! A single z-layer must fit one storage binding (nx·ny·8 bytes). The kept per-voxel features
//! must fit device memory; otherwise ask for the histogram only (`keep_features = false`),
//! which streams and needs O(slab) memory. Per-bin moment sums are exact up to 2^33 voxels
//! in one bin.

use super::{
    normalized_layers, unit_spacing_of, value_range, FeatureError, Histogram2D, Normalization,
};
use crate::gpu::{
    self, shaders, Bind, BindingKind, Buffer, BufferDesc, ComputePipeline, Context, Format, Image,
    ImageDesc, ImageUsage, PipelineDesc, SpecValue, Timings,
};
use crate::volume::{MemorySource, SlabSource, Volume};

use crate::gpu::shader_ids as ids;

/// What to compute on the GPU.
#[derive(Clone, Debug)]
pub struct FeatureOptions {
    /// Histogram bins (value', gradient'); `None` skips the histogram.
    pub bins: Option<[usize; 2]>,
    /// Format of the sampled 3D feature image; `None` skips it.
    pub image: Option<Format>,
    /// Keep per-voxel features on the GPU (for voxel EM).
    pub keep_features: bool,
    /// Value range to normalize with (default: the volume's).
    pub value_range: Option<(f64, f64)>,
    /// Gradient normalization (default: this volume's max).
    pub gradient_max: Option<f64>,
    /// Workgroups per dispatch (grid-stride loops cover the rest).
    pub workgroups: u32,
    /// Upper bound on one slab's feature bytes (default: the device's storage range); tests
    /// lower it to force many slabs on small volumes.
    pub max_slab_bytes: Option<u64>,
}

impl Default for FeatureOptions {
    fn default() -> Self {
        Self {
            bins: Some([256, 256]),
            image: Some(Format::Rg16Unorm),
            keep_features: false,
            value_range: None,
            gradient_max: None,
            workgroups: 512,
            max_slab_bytes: None,
        }
    }
}

/// Per-voxel features of one slab on the GPU: voxels `[first_voxel, first_voxel + voxels)`
/// as tightly packed `vec2` (value', gradient').
pub struct FeatureChunk {
    /// The buffer (8 bytes per voxel).
    pub buffer: Buffer,
    /// Linear index of the first voxel.
    pub first_voxel: u64,
    /// Number of voxels.
    pub voxels: u64,
}

/// Results of [`compute_features_gpu`]; its GPU buffers and image free themselves.
pub struct GpuFeatures {
    /// Volume dims.
    pub dims: [usize; 3],
    /// Volume spacing.
    pub spacing: [f64; 3],
    /// The normalization used.
    pub norm: Normalization,
    /// Per-voxel features (empty unless `keep_features`).
    pub chunks: Vec<FeatureChunk>,
    /// Sampled 3D feature image (if asked).
    pub image: Option<Image>,
    /// The histogram (if asked).
    pub histogram: Option<Histogram2D>,
    /// The histogram's raw words (12 u32 per bin: six 64-bit fixed-point sums; if asked).
    /// Exact integers, so partial histograms of disjoint layer ranges add to the whole
    /// volume's bit for bit ([`decode_histogram`] after summing).
    pub histogram_words: Option<Vec<u32>>,
    /// Number of z-slabs processed.
    pub slabs: usize,
    /// GPU time per pass, summed over slabs.
    pub timings: Timings,
}

impl GpuFeatures {
    /// Uploads host feature vectors (e.g. the valid voxels only, compacted) as per-voxel
    /// chunks, each within one storage binding; no image, no histogram. `vol` gives dims and
    /// spacing for messages and bookkeeping.
    ///
    /// # Errors
    /// GPU failures; an empty point set.
    pub fn from_points(
        ctx: &Context,
        vol: &Volume,
        norm: Normalization,
        points: &[[f32; 2]],
    ) -> Result<Self, FeatureError> {
        Self::from_points_on(ctx, (vol.dims, vol.spacing, &vol.source), norm, points)
    }

    /// [`GpuFeatures::from_points`] on a grid given by (dims, spacing, source name).
    ///
    /// # Errors
    /// GPU failures; an empty point set.
    pub fn from_points_on(
        ctx: &Context,
        grid: ([usize; 3], [f64; 3], &str),
        norm: Normalization,
        points: &[[f32; 2]],
    ) -> Result<Self, FeatureError> {
        let (dims, spacing, source) = grid;
        if points.is_empty() {
            return Err(FeatureError::TooLarge(format!(
                "{source}: every voxel is missing (NaN/Inf or outside the mask); nothing to fit"
            )));
        }
        let info = ctx.info();
        let range = info
            .max_storage_buffer_range
            .min(info.max_memory_allocation_size);
        let per = ((range / 8) as usize).max(1);
        let mut chunks = Vec::new();
        for (c, part) in points.chunks(per).enumerate() {
            let mut buffer = ctx.create_buffer(
                BufferDesc::gpu_only(8 * part.len() as u64),
                &format!("features: valid voxels {c}"),
            )?;
            ctx.write_buffer(&mut buffer, 0, bytemuck::cast_slice(part))?;
            chunks.push(FeatureChunk {
                buffer,
                first_voxel: (c * per) as u64,
                voxels: part.len() as u64,
            });
        }
        Ok(Self {
            dims,
            spacing,
            norm,
            slabs: chunks.len(),
            chunks,
            image: None,
            histogram: None,
            histogram_words: None,
            timings: Timings::default(),
        })
    }

    /// Reads the kept per-voxel features back (tests and CPU fallbacks).
    ///
    /// # Errors
    /// Readback failures.
    pub fn read_features(&self, ctx: &Context) -> Result<Vec<[f32; 2]>, FeatureError> {
        let mut out = Vec::with_capacity(self.chunks.iter().map(|c| c.voxels as usize).sum());
        for c in &self.chunks {
            let bytes = ctx.read_buffer(&c.buffer, 0, c.voxels * 8)?;
            out.extend(
                bytemuck::cast_slice::<u8, f32>(&bytes)
                    .chunks_exact(2)
                    .map(|p| [p[0], p[1]]),
            );
        }
        Ok(out)
    }
}

/// The push constants of `glsl/features/features.comp` (`Push`, std430).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct FeaturesPush {
    /// Whole-volume dims.
    pub nx: u32,
    /// See `nx`.
    pub ny: u32,
    /// See `nx`.
    pub nz: u32,
    /// First layer (global) this dispatch outputs.
    pub z_begin: u32,
    /// Layers output.
    pub z_count: u32,
    /// Global layer stored at the start of the value slab.
    pub buf_z0: u32,
    /// 1 / (spacing / smallest spacing) along x.
    pub inv_hx: f32,
    /// Along y.
    pub inv_hy: f32,
    /// Along z.
    pub inv_hz: f32,
    /// 1 / max |∇value'| (classify mode).
    pub g_scale: f32,
    /// Histogram bins along value'.
    pub bins_x: u32,
    /// Histogram bins along gradient'.
    pub bins_y: u32,
}

/// Converts the GPU histogram words (12 u32 per bin: six 64-bit fixed-point sums) to f64.
pub fn decode_histogram(words: &[u32], bins: [usize; 2]) -> Histogram2D {
    let mut h = Histogram2D::new(bins);
    let s = 2f64.powi(-31);
    let (wx, wy) = (1.0 / bins[0] as f64, 1.0 / bins[1] as f64);
    for b in 0..h.len() {
        let w = &words[b * 12..b * 12 + 12];
        let q = |i: usize| ((w[2 * i] as u64) | ((w[2 * i + 1] as u64) << 32)) as i64 as f64;
        let n = q(0);
        if n == 0.0 {
            continue;
        }
        let c = h.centre(b);
        let (dx, dy) = (q(1) * s * wx, q(2) * s * wy);
        h.count[b] = n;
        h.sum[b] = [n * c[0] + dx, n * c[1] + dy];
        h.m2[b] = [q(3) * s * wx * wx, q(4) * s * wx * wy, q(5) * s * wy * wy];
    }
    h
}

struct Plan {
    layers_per_slab: usize,
    /// The layers to process (`None`: all).
    layers: Option<(usize, usize)>,
}

fn plan(
    ctx: &Context,
    dims: [usize; 3],
    source: &str,
    opts: &FeatureOptions,
) -> Result<Plan, FeatureError> {
    let info = ctx.info();
    let layer = (dims[0] * dims[1]) as u64;
    let mut range = info
        .max_storage_buffer_range
        .min(info.max_memory_allocation_size);
    if let Some(m) = opts.max_slab_bytes {
        range = range.min(m);
    }
    // Feature bytes per layer: 8 (vec2). The value slab (4 bytes, + 2 halo layers) is smaller.
    let per_layer = 8 * layer;
    if per_layer > range || 4 * 3 * layer > range {
        return Err(FeatureError::TooLarge(format!(
            "{}: one z-layer of {}×{} voxels needs {} bytes of features, more than one storage binding ({} bytes) on `{}`",
            source, dims[0], dims[1], per_layer, range, info.name
        )));
    }
    let mut lps = (range / per_layer) as usize;
    // The value slab holds lps + 2 layers of f32 and must fit the range too.
    while lps > 1 && 4 * (lps as u64 + 2) * layer > range {
        lps -= 1;
    }
    let lps = lps.min(dims[2]).max(1);
    // Memory: kept features (8 B/voxel) + image + one value slab + one feature slab + histogram.
    let n = (dims[0] * dims[1] * dims[2]) as u64;
    let image_bytes = opts.image.map(|f| f.texel_size() * n).unwrap_or(0);
    let kept = if opts.keep_features {
        8 * n
    } else {
        8 * lps as u64 * layer
    };
    let need = kept + image_bytes + 4 * (lps as u64 + 2) * layer;
    let budget = info.device_local_heap / 10 * 8;
    if need > budget {
        return Err(FeatureError::TooLarge(format!(
            "{}: {} voxels need {} MiB on `{}` whose device heap is {} MiB; {}",
            source,
            n,
            need >> 20,
            info.name,
            info.device_local_heap >> 20,
            if opts.keep_features {
                "voxel EM streams the features from the host instead (fitting::fit does so by itself); a histogram fit streams the volume in slabs"
            } else {
                "render a downsampled copy of the volume"
            }
        )));
    }
    Ok(Plan {
        layers_per_slab: lps,
        layers: None,
    })
}

/// Whether every voxel's features of a `dims` volume fit `ctx` together with the histogram
/// and one value slab (the plan of [`compute_features_gpu`] with `keep_features`).
pub fn features_fit(ctx: &Context, dims: [usize; 3]) -> bool {
    let o = FeatureOptions {
        bins: Some([256, 256]),
        image: None,
        keep_features: true,
        ..Default::default()
    };
    plan(ctx, dims, "volume", &o).is_ok()
}

/// Whether the in-core feature image of a `dims` volume in `format` fits `ctx` (the plan
/// of [`compute_features_gpu`] for a render: image, one value slab and one feature slab).
pub fn image_fits(ctx: &Context, dims: [usize; 3], format: Format) -> bool {
    let o = FeatureOptions {
        bins: None,
        image: Some(format),
        keep_features: false,
        ..Default::default()
    };
    plan(ctx, dims, "volume", &o).is_ok()
}

/// The format of the sampled feature image: the asked one, or [`Format::Rgba16Unorm`] with a
/// validity channel (value', gradient', valid, 0) when `vol` has missing voxels, so that the
/// ray caster can leave them out (docs/image-model.md#missing-voxels).
pub fn feature_image_format(vol: &Volume, asked: Option<Format>) -> Option<Format> {
    match asked {
        Some(_) if vol.invalid_count() > 0 => Some(Format::Rgba16Unorm),
        a => a,
    }
}

fn make_pipeline(
    ctx: &Context,
    mode: u32,
    packed: bool,
    hist: bool,
    valid: bool,
) -> gpu::Result<ComputePipeline> {
    ctx.create_pipeline(&PipelineDesc {
        name: if mode == ids::FEATURES_MODE_GRADIENT_MAX {
            "features: gradient max"
        } else {
            "features: classify + histogram"
        },
        spirv: shaders::FEATURES_FEATURES_COMP,
        bindings: &[BindingKind::StorageBuffer; 5],
        push_constant_bytes: std::mem::size_of::<FeaturesPush>() as u32,
        spec: &[
            (
                ids::FEATURES_SPEC_LOCAL,
                SpecValue::U32(ids::FEATURES_LOCAL),
            ),
            (ids::FEATURES_SPEC_MODE, SpecValue::U32(mode)),
            (ids::FEATURES_SPEC_WRITE_PACKED, SpecValue::Bool(packed)),
            (ids::FEATURES_SPEC_WRITE_HISTOGRAM, SpecValue::Bool(hist)),
            (ids::FEATURES_SPEC_WRITE_VALID, SpecValue::Bool(valid)),
        ],
    })
}

/// Computes the features of `vol` (`docs/features.md`) on the GPU (see the module docs).
///
/// # Errors
/// Constant volumes, data too large for the device, GPU failures.
pub fn compute_features_gpu(
    ctx: &Context,
    vol: &Volume,
    opts: &FeatureOptions,
) -> Result<GpuFeatures, FeatureError> {
    let (lo, hi) = value_range(vol, opts.value_range)?;
    let opts = &FeatureOptions {
        image: feature_image_format(vol, opts.image),
        ..opts.clone()
    };
    let p = plan(ctx, vol.dims, &vol.source, opts)?;
    run(ctx, &mut MemorySource(vol), opts, lo, hi, &p, None)
}

/// What a streamed pass hands its caller per slab: the slab's features on the device (`vec2`
/// per voxel, valid until the callback returns), its first voxel, its voxel count, and which
/// of its voxels are valid (`None` when all are; missing voxels hold (0, 0) in the buffer and
/// take no part in histograms, atoms or likelihoods).
pub type OnSlab<'f> =
    dyn FnMut(&Context, &Buffer, u64, u64, Option<&[bool]>) -> Result<(), FeatureError> + 'f;

/// [`compute_features_gpu`] over a [`SlabSource`] with the value range `[lo, hi]` given (a
/// streamed caller finds it in a pass of its own): the same slabs, kernels and results as on
/// the in-memory volume. `on_slab` sees each slab's features after the classify pass.
/// Per-voxel features are never kept here (`keep_features` must be false).
///
/// # Errors
/// Read errors of the source, data too large for the device, GPU failures.
pub fn stream_features_gpu(
    ctx: &Context,
    src: &mut dyn SlabSource,
    opts: &FeatureOptions,
    lo: f64,
    hi: f64,
    on_slab: Option<&mut OnSlab<'_>>,
) -> Result<GpuFeatures, FeatureError> {
    stream_features_gpu_layers(ctx, src, opts, lo, hi, None, on_slab)
}

/// [`stream_features_gpu`] over the layers `[z0, z1)` of `src` only (a rank's own domain in
/// a distributed run): the features of those voxels, with their real neighbours as ghost
/// layers, so that passes over disjoint layer ranges together see every voxel exactly once
/// with the features of the whole-volume pass. `None` = every layer. With neither
/// histogram, image nor callback asked, only the gradient-maximum pass runs.
///
/// # Errors
/// As [`stream_features_gpu`]; an empty or out-of-range layer range.
pub fn stream_features_gpu_layers(
    ctx: &Context,
    src: &mut dyn SlabSource,
    opts: &FeatureOptions,
    lo: f64,
    hi: f64,
    layers: Option<(usize, usize)>,
    on_slab: Option<&mut OnSlab<'_>>,
) -> Result<GpuFeatures, FeatureError> {
    if opts.keep_features {
        return Err(FeatureError::TooLarge(
            "stream_features_gpu keeps no per-voxel features; hand them on through on_slab".into(),
        ));
    }
    let nz = src.dims()[2];
    if let Some((z0, z1)) = layers {
        if z0 >= z1 || z1 > nz {
            return Err(FeatureError::TooLarge(format!(
                "{}: layer range [{z0}, {z1}) is empty or outside the volume's {nz} layers",
                src.name()
            )));
        }
    }
    let p = Plan {
        layers,
        ..plan(ctx, src.dims(), src.name(), opts)?
    };
    run(ctx, src, opts, lo, hi, &p, on_slab)
}

/// Layers per slab of the GPU passes over a volume of `dims` (the same for in-core and
/// streamed passes, so their per-slab partial sums agree).
///
/// # Errors
/// A layer too large for one storage binding.
pub fn slab_layers(
    ctx: &Context,
    dims: [usize; 3],
    opts: &FeatureOptions,
) -> Result<usize, FeatureError> {
    let o = FeatureOptions {
        keep_features: false,
        image: None,
        ..opts.clone()
    };
    Ok(plan(ctx, dims, "volume", &o)?.layers_per_slab)
}

fn run(
    ctx: &Context,
    src: &mut dyn SlabSource,
    opts: &FeatureOptions,
    lo: f64,
    hi: f64,
    p: &Plan,
    mut on_slab: Option<&mut OnSlab<'_>>,
) -> Result<GpuFeatures, FeatureError> {
    let dims = src.dims();
    let spacing = src.spacing();
    let [nx, ny, nz] = dims;
    let layer = nx * ny;
    let h = unit_spacing_of(spacing);
    // The caller resolved the image format (feature_image_format).
    let image_format = opts.image;
    let groups = opts
        .workgroups
        .clamp(1, ctx.info().max_compute_workgroup_count[0]);
    let bins = opts.bins.unwrap_or([1, 1]);
    let mut timings = Timings::default();

    // Every GPU object below frees itself when it goes out of scope, on error paths too.
    let mut values = ctx.create_buffer(
        BufferDesc::gpu_only(4 * (p.layers_per_slab as u64 + 2) * layer as u64),
        "features: value' slab",
    )?;
    let partials = ctx.create_buffer(
        BufferDesc::gpu_only(4 * groups as u64),
        "features: partial max",
    )?;
    let dummy = ctx.create_buffer(BufferDesc::gpu_only(16), "features: unused binding")?;

    let push_for = |z0: usize, zc: usize, bz0: usize, g_scale: f64| FeaturesPush {
        nx: nx as u32,
        ny: ny as u32,
        nz: nz as u32,
        z_begin: z0 as u32,
        z_count: zc as u32,
        buf_z0: bz0 as u32,
        inv_hx: (1.0 / h[0]) as f32,
        inv_hy: (1.0 / h[1]) as f32,
        inv_hz: (1.0 / h[2]) as f32,
        g_scale: g_scale as f32,
        bins_x: bins[0] as u32,
        bins_y: bins[1] as u32,
    };
    // The slabs cut the layer range as the whole-volume pass cuts the volume.
    let (za, zb) = p.layers.unwrap_or((0, nz));
    let slabs = (zb - za).div_ceil(p.layers_per_slab);
    let slab = |s: usize| {
        let z0 = za + s * p.layers_per_slab;
        let z1 = (z0 + p.layers_per_slab).min(zb);
        let bz0 = z0.saturating_sub(1);
        let bz1 = (z1 + 1).min(nz);
        (z0, z1, bz0, bz1)
    };

    // Pass 1: max |∇value'| unless given.
    let gmax = match opts.gradient_max {
        Some(g) => g,
        None => {
            let pipeline =
                make_pipeline(ctx, ids::FEATURES_MODE_GRADIENT_MAX, false, false, false)?;
            let mut m = 0.0f64;
            for s in 0..slabs {
                let (z0, z1, bz0, bz1) = slab(s);
                let slab_vol = src.read_layers(bz0, bz1)?;
                let vals = normalized_layers(&slab_vol, lo, hi, 0, bz1 - bz0);
                drop(slab_vol);
                ctx.write_buffer(&mut values, 0, bytemuck::cast_slice(&vals))?;
                let push = push_for(z0, z1 - z0, bz0, 0.0);
                let mut rec = ctx.begin()?;
                rec.begin_pass("features: gradient max");
                rec.dispatch(
                    &pipeline,
                    &[
                        Bind::Buffer(&values),
                        Bind::Buffer(&dummy),
                        Bind::Buffer(&dummy),
                        Bind::Buffer(&dummy),
                        Bind::Buffer(&partials),
                    ],
                    bytemuck::bytes_of(&push),
                    [groups, 1, 1],
                )?;
                rec.end_pass();
                timings.passes.extend(rec.submit()?.passes);
                let bytes = ctx.read_buffer(&partials, 0, 4 * groups as u64)?;
                for &x in bytemuck::cast_slice::<u8, f32>(&bytes) {
                    m = m.max(x as f64);
                }
            }
            m
        }
    };
    let norm = Normalization {
        vmin: lo,
        vmax: hi,
        gmax,
        y_range: None,
    };
    let g_scale = norm.gradient_scale();
    if opts.bins.is_none() && image_format.is_none() && on_slab.is_none() && !opts.keep_features {
        // Only the gradient maximum was asked for.
        return Ok(GpuFeatures {
            dims,
            spacing,
            norm,
            chunks: Vec::new(),
            image: None,
            histogram: None,
            histogram_words: None,
            slabs,
            timings,
        });
    }

    // Pass 2: classify, pack, histogram.
    let want_packed = image_format == Some(Format::Rg16Unorm);
    let with_valid = image_format == Some(Format::Rgba16Unorm);
    let pipeline = make_pipeline(
        ctx,
        ids::FEATURES_MODE_CLASSIFY,
        want_packed || with_valid,
        opts.bins.is_some(),
        with_valid,
    )?;
    let hist_words = (bins[0] * bins[1] * 12) as u64;
    let hist = ctx.create_buffer(BufferDesc::gpu_only(4 * hist_words), "features: histogram")?;
    let packed = if want_packed || with_valid {
        let words = if with_valid { 2 } else { 1 };
        Some(ctx.create_buffer(
            BufferDesc::gpu_only(4 * words * (p.layers_per_slab * layer) as u64),
            "features: packed unorm16 slab",
        )?)
    } else {
        None
    };
    let image = match image_format {
        Some(f) => Some(ctx.create_image(
            ImageDesc {
                extent: [nx as u32, ny as u32, nz as u32],
                format: f,
                usage: ImageUsage::Sampled,
            },
            "features: 3D image",
        )?),
        None => None,
    };
    let mut out = GpuFeatures {
        dims,
        spacing,
        norm,
        chunks: Vec::new(),
        image,
        histogram: None,
        histogram_words: None,
        slabs,
        timings,
    };
    {
        let mut rec = ctx.begin()?;
        rec.fill_buffer(&hist, 0, None, 0);
        rec.submit()?;
    }
    // Without kept features, one scratch slab serves every slab in turn.
    let mut scratch: Option<Buffer> = None;
    for s in 0..slabs {
        let (z0, z1, bz0, bz1) = slab(s);
        let nvox = ((z1 - z0) * layer) as u64;
        let slab_vol = src.read_layers(bz0, bz1)?;
        let vals = normalized_layers(&slab_vol, lo, hi, 0, bz1 - bz0);
        // The validity of the slab's own layers, for the per-slab callback.
        let own_valid = match (&on_slab, slab_vol.invalid_count()) {
            (Some(_), n) if n > 0 => {
                let off = (z0 - bz0) * layer;
                Some(
                    (off..off + nvox as usize)
                        .map(|i| crate::features::voxel_valid(&slab_vol, i))
                        .collect::<Vec<bool>>(),
                )
            }
            _ => None,
        };
        drop(slab_vol);
        ctx.write_buffer(&mut values, 0, bytemuck::cast_slice(&vals))?;
        let feat = if opts.keep_features {
            ctx.create_buffer(
                BufferDesc::gpu_only(8 * nvox),
                &format!("features: slab {s}"),
            )?
        } else {
            match scratch.take() {
                Some(b) => b,
                None => ctx.create_buffer(
                    BufferDesc::gpu_only(8 * (p.layers_per_slab * layer) as u64),
                    "features: scratch slab",
                )?,
            }
        };
        let push = push_for(z0, z1 - z0, bz0, g_scale);
        let mut rec = ctx.begin()?;
        rec.begin_pass("features: classify + histogram");
        let packed = packed.as_ref().unwrap_or(&dummy);
        rec.dispatch(
            &pipeline,
            &[
                Bind::Buffer(&values),
                Bind::Range(&feat, 0, 8 * nvox),
                Bind::Buffer(packed),
                Bind::Buffer(&hist),
                Bind::Buffer(&dummy),
            ],
            bytemuck::bytes_of(&push),
            [groups, 1, 1],
        )?;
        rec.end_pass();
        if let Some(img) = &out.image {
            rec.begin_pass("features: copy to 3D image");
            let src = if want_packed || with_valid {
                packed
            } else {
                &feat
            };
            rec.copy_buffer_to_image(src, 0, img, z0 as u32, (z1 - z0) as u32);
            rec.end_pass();
        }
        out.timings.passes.extend(rec.submit()?.passes);
        if let Some(f) = on_slab.as_mut() {
            f(ctx, &feat, (z0 * layer) as u64, nvox, own_valid.as_deref())?;
        }
        if opts.keep_features {
            out.chunks.push(FeatureChunk {
                buffer: feat,
                first_voxel: (z0 * layer) as u64,
                voxels: nvox,
            });
        } else {
            scratch = Some(feat);
        }
    }
    if let Some(b) = opts.bins {
        let bytes = ctx.read_buffer(&hist, 0, 4 * hist_words)?;
        let words: Vec<u32> = bytemuck::cast_slice(&bytes).to_vec();
        out.histogram = Some(decode_histogram(&words, b));
        out.histogram_words = Some(words);
    }
    Ok(out)
}
