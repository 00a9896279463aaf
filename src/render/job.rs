//! A volume ready to ray-cast: its feature image on the device and a renderer.
//!
//! [`RenderJob`] is the one path from a volume to pixels that `render`, `series render`, the
//! benchmarks and the explorer share: the feature kernels write only the sampled feature
//! image (no per-voxel features are kept), normalized with the model's feature space so the
//! ETFs see the features they were fitted on.

use crate::features::gpu::{compute_features_gpu, FeatureOptions};
use crate::features::FeatureError;
use crate::gpu::{Context, Format, GpuError};
use crate::render::gpu::{FrameStats, GpuRenderer, GpuScene, RenderSettings};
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
