//! `voxmix histogram`: the 2D feature histogram as a picture (and JSON).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context as _, Result};
use clap::Args;

use super::args::{parse_bins, AxisArgs, VolumeArgs, YAxis};
use crate::app::common::{finish_gpu, gpu_context, write_png, DeviceChoice, Global};
use voxmix::features::{self, Histogram2D, Normalization};
use voxmix::volume::Volume;

/// `voxmix histogram`.
#[derive(Args, Debug)]
pub struct HistogramArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    #[command(flatten)]
    pub axes: AxisArgs,
    /// Output PNG.
    #[arg(short, long)]
    pub output: PathBuf,
    /// Bins: B or BXxBY.
    #[arg(long, default_value = "256")]
    pub bins: String,
    /// Compute on the CPU (the f64 reference) instead of the GPU (same as --device cpu).
    #[arg(long)]
    pub cpu: bool,
    /// Draw the 1σ and 2σ ellipses of this model's components over the histogram.
    #[arg(long, value_name = "MODEL.json")]
    pub model: Option<PathBuf>,
    /// Also write the histogram (counts and moments) as JSON.
    #[arg(long, value_name = "FILE")]
    pub json: Option<PathBuf>,
}

/// The histogram of `vol` on the GPU, or with the f64 reference when `cpu`: histogram,
/// normalization, seconds.
///
/// # Errors
/// Feature and device errors.
pub(crate) fn volume_histogram(
    ctx: Option<&voxmix::gpu::Context>,
    vol: &Volume,
    bins: [usize; 2],
) -> Result<(Histogram2D, Normalization, f64)> {
    let t = Instant::now();
    let Some(ctx) = ctx else {
        let f = features::compute_features_f64(vol, None, None)?;
        let h = f.fixed_histogram(bins);
        return Ok((h, f.norm, t.elapsed().as_secs_f64()));
    };
    let opts = features::gpu::FeatureOptions {
        bins: Some(bins),
        image: None,
        ..Default::default()
    };
    let g = features::gpu::compute_features_gpu(ctx, vol, &opts)?;
    let norm = g.norm;
    let hist = g.histogram.clone();
    log::info!(
        "GPU feature passes: {:.2} ms over {} slab(s)",
        g.timings.total_ms(),
        g.slabs
    );
    let h = hist.context("GPU histogram missing")?;
    Ok((h, norm, t.elapsed().as_secs_f64()))
}

/// `voxmix histogram`.
pub(crate) fn run(cli: &Global, a: &HistogramArgs) -> Result<()> {
    let bins = parse_bins(&a.bins)?;
    let model = a
        .model
        .as_deref()
        .map(voxmix::gmm::model::Model::load)
        .transpose()?;
    let model_axes = model.as_ref().map(|m| &m.feature_space.axes);
    let x = a.axes.resolve(model_axes)?;
    let y = a.axes.resolve_y(model_axes)?;
    let cpu = a.cpu || cli.device_choice()? == DeviceChoice::Cpu;
    let ctx = if cpu { None } else { Some(gpu_context(cli)?) };
    let (voxels, axes, (h, norm, secs)) = match &y {
        YAxis::Gradient => {
            let (vol, axes) = a.vol.open_axis(&x, ctx.as_ref())?;
            (vol.len(), axes, volume_histogram(ctx.as_ref(), &vol, bins)?)
        }
        YAxis::Of(yq) => {
            // The pair features are formed on the host in f64 (docs/features.md); with a
            // model, in its normalization, so the histogram is the one it was fitted on.
            let pair = a.vol.open_pair(&x, yq, ctx.as_ref())?;
            let t = Instant::now();
            let model_norm = model.as_ref().map(|m| m.feature_space.normalization());
            let f = pair.features(model_norm.as_ref())?;
            let h = f.fixed_histogram(bins);
            (
                pair.x.len(),
                pair.names.clone(),
                (h, f.norm, t.elapsed().as_secs_f64()),
            )
        }
    };
    let name = a
        .vol
        .volume
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let ellipses = match &model {
        Some(m) => voxmix::plot::model_ellipses(m, &norm),
        None => Vec::new(),
    };
    let pic = voxmix::plot::histogram_picture_of(&h, &norm, &name, &ellipses, [&axes[0], &axes[1]]);
    if let Some(c) = &ctx {
        finish_gpu(c)?;
    }
    write_png(&pic, &a.output)?;
    if let Some(j) = &a.json {
        let doc = serde_json::json!({"normalization": norm, "histogram": h});
        voxmix::io::write_atomic(j, serde_json::to_string(&doc)?.as_bytes())
            .with_context(|| format!("writing {}", j.display()))?;
    }
    let y_text = match norm.y_range {
        Some((lo, hi)) => format!("{} [{lo}, {hi}]", axes[1]),
        None => format!("max |grad| {:.4} per unit length", norm.gmax),
    };
    println!(
        "{}: {} voxels, {} [{}, {}], {}, {}x{} bins, {:.3} s -> {}",
        name,
        voxels,
        axes[0],
        norm.vmin,
        norm.vmax,
        y_text,
        bins[0],
        bins[1],
        secs,
        a.output.display()
    );
    Ok(())
}
