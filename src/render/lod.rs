//! Level-of-detail feature images: ray casting volumes whose full-resolution feature image
//! does not fit the device (docs/image-model.md#level-of-detail).
//!
//! How it works: the full-resolution features are computed slab by slab by the same kernels
//! and with the same normalization as the in-core image ([`stream_features_gpu`] over a
//! [`SlabSource`], ghost layers included, so gradients are those of the full grid), or on a
//! CPU device by the host's f64 features on every thread ([`FeatureSite::Host`]). Each
//! slab is read back and box-filtered by an integer factor `f` on the host ([`BoxFilter`]),
//! one coarse z-layer at a time; finished coarse layers are uploaded into the sampled 3D
//! image that [`GpuScene`] ray-casts. Host memory is one feature slab plus one coarse layer;
//! device memory is the coarse image, one slab and one upload batch, whatever the volume's
//! size.
//!
//! A coarse texel holds the mean value' and mean gradient' of the valid fine voxels of its
//! f×f×f block (blocks at the far faces hold fewer voxels and average those). With missing
//! voxels the image also carries the share of valid voxels of the block, premultiplied like
//! the fine image's (value'·share, gradient'·share, share), so the ray caster's masked mode
//! (valid-corner interpolation, extinction scaled by the valid weight) applies unchanged.
//! Averaging the full-resolution gradient magnitude, rather than differentiating a
//! downsampled volume, keeps the coarse features inside the model's feature space: a fine
//! edge keeps its gradient' in the blocks it crosses.
//!
//! [`lod_factor`] picks the level: the coarsest factor the screen cannot resolve (about one
//! coarse voxel per pixel along the longest axis), raised until the image fits the budget
//! and the device's 3D image limit.

use crate::features::gpu::{stream_features_gpu, FeatureOptions, OnSlab};
use crate::features::stream::{cpu_slab_layers, cpu_slabs, read_slab, to_f32, CpuSlab, Timed};
use crate::features::{FeatureError, Normalization};
use crate::gpu::{Buffer, BufferDesc, Context, Format, ImageDesc, ImageUsage, Timings};
use crate::render::gpu::GpuScene;
use crate::volume::{SlabSource, VoxelType};

/// Coarse dims of `dims` at factor `f` (partial blocks at the far faces count).
pub fn coarse_dims(dims: [usize; 3], f: usize) -> [usize; 3] {
    let f = f.max(1);
    [
        dims[0].div_ceil(f),
        dims[1].div_ceil(f),
        dims[2].div_ceil(f),
    ]
}

/// The level of detail for `dims` on a `screen` (width, height) of pixels: the smallest
/// factor `f ≥ max(1, ⌊longest axis / longest screen side⌋)` whose image of `texel` bytes
/// per voxel fits `budget` bytes with every coarse axis ≤ `max_dim`.
pub fn lod_factor(
    dims: [usize; 3],
    screen: [u32; 2],
    texel: u64,
    budget: u64,
    max_dim: u32,
) -> usize {
    let longest = *dims.iter().max().unwrap_or(&1);
    let side = screen[0].max(screen[1]).max(1) as usize;
    let mut f = (longest / side).max(1);
    loop {
        let c = coarse_dims(dims, f);
        let bytes = c.iter().map(|&d| d as u64).product::<u64>() * texel;
        if (bytes <= budget && c.iter().all(|&d| d as u64 <= max_dim as u64)) || f >= longest {
            return f;
        }
        f += 1;
    }
}

/// What [`BoxFilter::push`] hands each finished coarse layer to: its index and its texels.
pub type EmitLayer<'a> = dyn FnMut(usize, &[[f32; 3]]) -> Result<(), FeatureError> + 'a;

/// The streaming box filter: fine feature layers in, coarse layers out.
///
/// Fine layers arrive in z order, as whole layers (x fastest), in chunks of any size; every
/// finished coarse layer is handed to the `emit` callback as premultiplied texels
/// `[value'·share, gradient'·share, share]` (share = valid voxels / block voxels; 1 without
/// missing voxels), x fastest.
pub struct BoxFilter {
    dims: [usize; 3],
    f: usize,
    cdims: [usize; 3],
    /// Per coarse texel of the current coarse layer: Σ value', Σ gradient', valid count,
    /// block voxel count.
    sums: Vec<[f64; 2]>,
    valid: Vec<u32>,
    total: Vec<u32>,
    /// Next fine layer expected.
    z: usize,
    /// Coarse layer being filled.
    cz: usize,
}

impl BoxFilter {
    /// A filter for a fine grid of `dims` at factor `f` (≥ 1).
    pub fn new(dims: [usize; 3], f: usize) -> Self {
        let f = f.max(1);
        let cdims = coarse_dims(dims, f);
        let n = cdims[0] * cdims[1];
        Self {
            dims,
            f,
            cdims,
            sums: vec![[0.0; 2]; n],
            valid: vec![0; n],
            total: vec![0; n],
            z: 0,
            cz: 0,
        }
    }

    /// Coarse grid dims.
    pub fn coarse_dims(&self) -> [usize; 3] {
        self.cdims
    }

    /// Adds whole fine layers (`features.len()` a multiple of one layer; `valid` per voxel,
    /// `None` = all valid), calling `emit(cz, texels)` for each coarse layer they finish.
    ///
    /// # Errors
    /// A chunk that is not whole layers or runs past the last layer, or an `emit` error.
    pub fn push(
        &mut self,
        features: &[[f32; 2]],
        valid: Option<&[bool]>,
        emit: &mut EmitLayer<'_>,
    ) -> Result<(), FeatureError> {
        let [nx, ny, nz] = self.dims;
        let layer = nx * ny;
        if layer == 0
            || !features.len().is_multiple_of(layer)
            || self.z + features.len() / layer > nz
        {
            return Err(FeatureError::TooLarge(format!(
                "box filter: {} feature vectors are not whole layers of {nx}×{ny} within {nz} layers",
                features.len()
            )));
        }
        let cx = self.cdims[0];
        for (l, fl) in features.chunks_exact(layer).enumerate() {
            let vl = valid.map(|v| &v[l * layer..(l + 1) * layer]);
            for j in 0..ny {
                let row = (j / self.f) * cx;
                for i in 0..nx {
                    let t = row + i / self.f;
                    let idx = j * nx + i;
                    self.total[t] += 1;
                    if vl.is_none_or(|v| v[idx]) {
                        let p = fl[idx];
                        self.sums[t][0] += p[0] as f64;
                        self.sums[t][1] += p[1] as f64;
                        self.valid[t] += 1;
                    }
                }
            }
            self.z += 1;
            if self.z.is_multiple_of(self.f) || self.z == nz {
                let texels = self.flush();
                emit(self.cz, &texels)?;
                self.cz += 1;
            }
        }
        Ok(())
    }

    /// Fine layers added so far.
    pub fn layers_done(&self) -> usize {
        self.z
    }

    fn flush(&mut self) -> Vec<[f32; 3]> {
        let out = (0..self.sums.len())
            .map(|t| {
                let n = self.total[t].max(1) as f64;
                let s = self.sums[t];
                [
                    (s[0] / n) as f32,
                    (s[1] / n) as f32,
                    (self.valid[t] as f64 / n) as f32,
                ]
            })
            .collect();
        self.sums.iter_mut().for_each(|s| *s = [0.0; 2]);
        self.valid.iter_mut().for_each(|v| *v = 0);
        self.total.iter_mut().for_each(|v| *v = 0);
        out
    }
}

/// The texel bytes of premultiplied coarse texels in `format`: RG32F and RG16 unorm take
/// (value', gradient') (the share is 1 when nothing is missing), RGBA16 unorm adds the share.
///
/// # Errors
/// A format that is not a feature image format.
pub fn pack_texels(texels: &[[f32; 3]], format: Format) -> Result<Vec<u8>, FeatureError> {
    let u16_of = |x: f32| (x.clamp(0.0, 1.0) * 65535.0).round() as u16;
    let mut out = Vec::with_capacity(texels.len() * format.texel_size() as usize);
    match format {
        Format::Rg32Float => {
            for t in texels {
                out.extend_from_slice(&t[0].to_le_bytes());
                out.extend_from_slice(&t[1].to_le_bytes());
            }
        }
        Format::Rg16Unorm => {
            for t in texels {
                out.extend_from_slice(&u16_of(t[0]).to_le_bytes());
                out.extend_from_slice(&u16_of(t[1]).to_le_bytes());
            }
        }
        Format::Rgba16Unorm => {
            for t in texels {
                for c in [t[0], t[1], t[2], 0.0] {
                    out.extend_from_slice(&u16_of(c).to_le_bytes());
                }
            }
        }
        other => {
            return Err(FeatureError::TooLarge(format!(
                "{other:?} is not a feature image format (RG32F, RG16 or RGBA16 unorm)"
            )))
        }
    }
    Ok(out)
}

/// Whether a source's voxels can be missing: floating-point types can hold NaN/Inf.
pub fn may_have_missing(t: VoxelType) -> bool {
    matches!(t, VoxelType::F32 | VoxelType::F64)
}

/// A level-of-detail scene and what building it took.
pub struct LodScene {
    /// The coarse scene: coarse dims, spacing × factor; its box is the fine box grown to
    /// whole blocks (at most factor − 1 voxels more at the far faces), so that every coarse
    /// texel sits at the centre of its block.
    pub scene: GpuScene,
    /// The factor.
    pub factor: usize,
    /// The full-resolution dims.
    pub fine_dims: [usize; 3],
    /// GPU time of the feature passes.
    pub timings: Timings,
}

/// Where the fine features of a level-of-detail image are computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FeatureSite {
    /// On the device, by `glsl/features/features.comp` (the kernels of the in-core image).
    Device,
    /// On the host, by the f64 CPU features on every thread (`features::stream`), rounded
    /// to f32, in slabs of this many layers (`None`: `features::stream::SLAB_VOXELS`
    /// voxels' worth): for a CPU device (lavapipe), whose compute runs on the same cores
    /// with slower code.
    Host(Option<usize>),
}

impl FeatureSite {
    /// The host for a CPU device, the device otherwise.
    pub fn for_device(ctx: &Context) -> Self {
        if ctx.info().kind == crate::gpu::DeviceKind::Cpu {
            Self::Host(None)
        } else {
            Self::Device
        }
    }
}

/// Builds the coarse feature image of `src` at factor `factor`, normalized by `norm` (the
/// model's feature space), in `format` (RGBA16 unorm with a validity channel when the
/// source's type can hold missing voxels), its fine features computed at `site`.
/// `progress(done_layers, layers)` follows the fine layers.
///
/// # Errors
/// Read errors, a layer too large for one storage binding, device errors.
pub fn build_lod_scene(
    ctx: &Context,
    src: &mut dyn SlabSource,
    format: Format,
    norm: Normalization,
    factor: usize,
    site: FeatureSite,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<LodScene, FeatureError> {
    let dims = src.dims();
    let spacing = src.spacing();
    let format = if may_have_missing(src.voxel_type()) {
        Format::Rgba16Unorm
    } else {
        format
    };
    let mut filter = BoxFilter::new(dims, factor);
    let cd = filter.coarse_dims();
    let image = ctx.create_image(
        ImageDesc {
            extent: [cd[0] as u32, cd[1] as u32, cd[2] as u32],
            format,
            usage: ImageUsage::Sampled,
        },
        "render: level-of-detail feature image",
    )?;
    let layer_bytes = cd[0] as u64 * cd[1] as u64 * format.texel_size();
    // Coarse layers go up in batches of up to 16 MiB (at least one layer).
    let batch_layers = ((16u64 << 20) / layer_bytes.max(1)).clamp(1, cd[2] as u64) as usize;
    let mut staging: Option<Buffer> = None;
    let mut pending: Vec<u8> = Vec::new();
    let mut first_pending = 0usize;
    let flush = |ctx: &Context,
                 pending: &mut Vec<u8>,
                 first: usize,
                 staging: &mut Option<Buffer>|
     -> Result<(), FeatureError> {
        if pending.is_empty() {
            return Ok(());
        }
        let depth = pending.len() as u64 / layer_bytes;
        let buf = match staging.take() {
            Some(b) => b,
            None => ctx.create_buffer(
                BufferDesc::gpu_only(layer_bytes * batch_layers as u64),
                "render: level-of-detail upload batch",
            )?,
        };
        let mut rec = ctx.begin()?;
        rec.upload(&buf, 0, pending)?;
        rec.copy_buffer_to_image(&buf, 0, &image, first as u32, depth as u32);
        rec.submit()?;
        *staging = Some(buf);
        pending.clear();
        Ok(())
    };
    let nz = dims[2];
    let mut on_feats =
        |c: &Context, feats: &[[f32; 2]], valid: Option<&[bool]>| -> Result<(), FeatureError> {
            let mut emit = |cz: usize, texels: &[[f32; 3]]| -> Result<(), FeatureError> {
                if pending.is_empty() {
                    first_pending = cz;
                }
                pending.extend(pack_texels(texels, format)?);
                if pending.len() as u64 >= layer_bytes * batch_layers as u64 {
                    flush(c, &mut pending, first_pending, &mut staging)?;
                }
                Ok(())
            };
            filter.push(feats, valid, &mut emit)?;
            progress(filter.layers_done(), nz);
            Ok(())
        };
    let timings = match site {
        FeatureSite::Device => {
            let mut on_slab = |c: &Context,
                               b: &Buffer,
                               _first: u64,
                               n: u64,
                               valid: Option<&[bool]>|
             -> Result<(), FeatureError> {
                on_feats(c, &read_slab(c, b, n)?, valid)
            };
            stream_features_gpu(
                ctx,
                src,
                &FeatureOptions {
                    bins: None,
                    image: None,
                    keep_features: false,
                    value_range: Some((norm.vmin, norm.vmax)),
                    gradient_max: Some(norm.gmax),
                    ..Default::default()
                },
                norm.vmin,
                norm.vmax,
                Some(&mut on_slab as &mut OnSlab<'_>),
            )?
            .timings
        }
        FeatureSite::Host(slab_layers) => {
            let mut timed = Timed {
                inner: src,
                seconds: 0.0,
            };
            let layer = dims[0] * dims[1];
            cpu_slabs(
                &mut timed,
                cpu_slab_layers(dims, slab_layers),
                (0, nz),
                |s, v, bz0, z0, z1| {
                    let f = CpuSlab {
                        s,
                        valid: v,
                        bz0,
                        nz,
                    }
                    .features_all(z0, z1, &norm);
                    let own = v.map(|m| &m[(z0 - bz0) * layer..(z1 - bz0) * layer]);
                    on_feats(ctx, &to_f32(&f), own)
                },
            )?;
            Timings::default()
        }
    };
    flush(ctx, &mut pending, first_pending, &mut staging)?;
    drop(staging);
    let coarse_spacing = [
        spacing[0] * factor as f64,
        spacing[1] * factor as f64,
        spacing[2] * factor as f64,
    ];
    let scene = GpuScene::from_image(ctx, image, cd, coarse_spacing)?;
    Ok(LodScene {
        scene,
        factor,
        fine_dims: dims,
        timings,
    })
}
