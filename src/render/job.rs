//! A volume ready to ray-cast: its feature image on the device and a renderer.
//!
//! [`RenderJob`] is the one path from a volume to pixels that `render`, `series render`, the
//! benchmarks and the explorer share: the feature kernels write only the sampled feature
//! image (no per-voxel features are kept), normalized with the model's feature space so the
//! ETFs see the features they were fitted on.

use crate::features::gpu::{compute_features_gpu, FeatureOptions};
use crate::features::FeatureError;
use crate::gpu::{BufferDesc, Context, Format, GpuError, ImageDesc, ImageUsage};
use crate::render::gpu::{FrameStats, GpuRenderer, GpuScene, RenderSettings};
use crate::render::lod::pack_texels;
use crate::tf::Etf;
use crate::volume::Volume;

/// A volume's feature image and the ray caster that samples it.
pub struct RenderJob<'c> {
    /// The device everything lives on.
    pub ctx: &'c Context,
    /// The feature image with its brick bounds.
    pub scene: GpuScene,
    /// The ray caster (pipelines are built on first use per variant).
    pub renderer: GpuRenderer,
}

impl<'c> RenderJob<'c> {
    /// Computes the feature image of `vol` in `format`. `norm` = (value min, value max,
    /// gradient max) of the model's feature space; `None` normalizes by this volume.
    ///
    /// # Errors
    /// Feature errors (constant volume, bad range) and device errors.
    pub fn new(
        ctx: &'c Context,
        vol: &Volume,
        format: Format,
        norm: Option<(f64, f64, f64)>,
    ) -> Result<Self, FeatureError> {
        let g = compute_features_gpu(
            ctx,
            vol,
            &FeatureOptions {
                bins: None,
                image: Some(format),
                keep_features: false,
                value_range: norm.map(|n| (n.0, n.1)),
                gradient_max: norm.map(|n| n.2),
                ..Default::default()
            },
        )?;
        let scene = GpuScene::from_features(ctx, g)?;
        Ok(Self {
            ctx,
            scene,
            renderer: GpuRenderer::new(),
        })
    }

    /// A job on a feature image of host texels (value-or-x', y', validity) per voxel, x
    /// fastest: a space whose features are formed on the host (a two-variable space,
    /// [`crate::features::pair::texels`]). `format` is the image format for complete volumes;
    /// with any missing voxel (validity < 1) the image is RGBA16 unorm with the validity
    /// channel, as for the GPU feature kernel's images.
    ///
    /// # Errors
    /// A texel count that is not the grid's, an image beyond the device, device errors.
    pub fn from_texels(
        ctx: &'c Context,
        dims: [usize; 3],
        spacing: [f64; 3],
        texels: &[[f32; 3]],
        format: Format,
    ) -> Result<Self, FeatureError> {
        let layer = dims[0] * dims[1];
        if texels.len() != layer * dims[2] || texels.is_empty() {
            return Err(FeatureError::TooLarge(format!(
                "feature image: {} texels for a {}×{}×{} grid",
                texels.len(),
                dims[0],
                dims[1],
                dims[2]
            )));
        }
        let format = if texels.iter().any(|t| t[2] < 1.0) {
            Format::Rgba16Unorm
        } else {
            format
        };
        if !crate::features::gpu::image_fits(ctx, dims, format) {
            return Err(FeatureError::TooLarge(format!(
                "a {}×{}×{} feature image ({format:?}) does not fit this device",
                dims[0], dims[1], dims[2]
            )));
        }
        let image = ctx.create_image(
            ImageDesc {
                extent: [dims[0] as u32, dims[1] as u32, dims[2] as u32],
                format,
                usage: ImageUsage::Sampled,
            },
            "render: host feature image",
        )?;
        // Layers go up in batches of up to 16 MiB (at least one layer).
        let layer_bytes = layer as u64 * format.texel_size();
        let batch = ((16u64 << 20) / layer_bytes.max(1)).clamp(1, dims[2] as u64) as usize;
        let staging = ctx.create_buffer(
            BufferDesc::gpu_only(layer_bytes * batch as u64),
            "render: host feature image upload",
        )?;
        for z0 in (0..dims[2]).step_by(batch) {
            let z1 = (z0 + batch).min(dims[2]);
            let bytes = pack_texels(&texels[z0 * layer..z1 * layer], format)?;
            let mut rec = ctx.begin()?;
            rec.upload(&staging, 0, &bytes)?;
            rec.copy_buffer_to_image(&staging, 0, &image, z0 as u32, (z1 - z0) as u32);
            rec.submit()?;
        }
        drop(staging);
        let scene = GpuScene::from_image(ctx, image, dims, spacing)?;
        Ok(Self::from_scene(ctx, scene))
    }

    /// A job on a scene built elsewhere (e.g. a level-of-detail image, [`crate::render::lod`]).
    pub fn from_scene(ctx: &'c Context, scene: GpuScene) -> Self {
        Self {
            ctx,
            scene,
            renderer: GpuRenderer::new(),
        }
    }

    /// Renders one frame: linear premultiplied RGBA pixels, row 0 at the top.
    ///
    /// # Errors
    /// Device errors.
    pub fn render(
        &mut self,
        etfs: &[Etf],
        settings: &RenderSettings,
    ) -> Result<(Vec<[f32; 4]>, FrameStats), GpuError> {
        self.renderer.render(self.ctx, &self.scene, etfs, settings)
    }
}
