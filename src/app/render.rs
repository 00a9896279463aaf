//! `voxmix render`: ray-cast a volume with the ETFs of a model (or of a fit made on the spot).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::{Args, ValueEnum};

use super::args::{AxisArgs, VolumeArgs, XAxis, YAxis};
use super::fit::{
    apply_opacity, apply_opacity_grid, fit_default, fit_default_streamed, OpacityArg,
};
use crate::app::common::{finish_gpu, gpu_context, DeviceChoice, Global};
use voxmix::gmm::model::Model;
use voxmix::gpu::Format;
use voxmix::render::camera::Camera;
use voxmix::render::cpu::Integration;
use voxmix::render::gpu::RenderSettings;
use voxmix::render::image::FloatImage;
use voxmix::render::job::RenderJob;

/// Integration mode on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum IntegrationArg {
    /// Pre-integrated segments (erf), the default.
    Analytic,
    /// Per-sample extinction with exp(−τ·d) absorption.
    Numeric,
}

/// `voxmix render`.
#[derive(Args, Debug, Clone)]
pub struct RenderArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    #[command(flatten)]
    pub axes: AxisArgs,
    /// The model whose ETFs classify the volume.
    #[arg(long, value_name = "MODEL.json")]
    pub model: Option<PathBuf>,
    /// Without --model: fit this many components first (histogram greedy EM).
    #[arg(short = 'k', long = "components", value_name = "K")]
    pub k: Option<usize>,
    /// Initial ETF opacities: `auto` (docs/image-model.md#initial-opacity) or `weight`.
    /// Default: the model file's opacities with --model, `auto` for a fit made on the spot.
    #[arg(long, value_enum)]
    pub opacity: Option<OpacityArg>,
    /// Camera file (`docs/camera.md`); default: looking along +z at the box centre.
    #[arg(long, value_name = "CAMERA.json")]
    pub camera: Option<PathBuf>,
    /// Integration of the ray integral.
    #[arg(long, value_enum, default_value = "analytic")]
    pub integration: IntegrationArg,
    /// Sample step in units of the smallest spacing.
    #[arg(long, default_value_t = 0.5)]
    pub step: f64,
    /// Image width (default: the camera file's, else 512).
    #[arg(long)]
    pub width: Option<u32>,
    /// Image height (default: the camera file's, else 512).
    #[arg(long)]
    pub height: Option<u32>,
    /// Gradient headlight shading (off by default; verification runs keep it off).
    #[arg(long)]
    pub shading: bool,
    /// Jitter the first sample per pixel with this seed.
    #[arg(long, value_name = "SEED")]
    pub jitter: Option<u32>,
    /// Early termination threshold on the transmittance.
    #[arg(long, default_value_t = 1e-3)]
    pub min_transmittance: f64,
    /// Empty-space skipping and culling: largest pixel error they may cause (default half an
    /// 8-bit level, 0.5/255; 0 turns skipping off).
    #[arg(long, default_value_t = voxmix::render::gpu::DEFAULT_SKIP_TOLERANCE)]
    pub skip_tolerance: f64,
    /// Background as r,g,b or r,g,b,a (linear, default opaque black).
    #[arg(long, value_name = "R,G,B[,A]")]
    pub background: Option<String>,
    /// Feature image format: unorm16 (4 bytes/voxel) or float32 (8 bytes/voxel).
    #[arg(long, default_value = "unorm16")]
    pub features: String,
    /// Also write the float image (.pfm or .npy).
    #[arg(long, value_name = "OUT.pfm|OUT.npy")]
    pub float: Option<PathBuf>,
    /// Write N frames orbiting the volume into the directory given by -o.
    #[arg(long, value_name = "N")]
    pub orbit: Option<usize>,
    /// Output PNG (a directory with --orbit).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Render a session saved by `voxmix view` (its volume, model, camera and settings).
    #[arg(long, value_name = "S.json")]
    pub session: Option<PathBuf>,
    /// Level of detail: `auto` renders the full-resolution feature image when it fits the
    /// device and otherwise the level the screen needs that fits; N streams the volume and
    /// box-filters its features by N (docs/image-model.md#level-of-detail).
    #[arg(long, value_name = "auto|N")]
    pub lod: Option<String>,
}

/// The level of detail `voxmix render` uses for a volume of `header` on `ctx`: `None` for
/// the in-core full-resolution image, `Some(f)` for a streamed image box-filtered by f.
fn lod_choice(
    ctx: &voxmix::gpu::Context,
    header: &voxmix::volume::VolumeHeader,
    format: Format,
    asked: Option<&str>,
    screen: [u32; 2],
) -> Result<Option<usize>> {
    let dims = header.dims;
    match asked {
        None | Some("auto") => {
            if voxmix::features::gpu::image_fits(ctx, dims, format) {
                return Ok(None);
            }
            let info = ctx.info();
            let texel = if voxmix::render::lod::may_have_missing(header.voxel_type) {
                Format::Rgba16Unorm.texel_size()
            } else {
                format.texel_size()
            };
            Ok(Some(voxmix::render::lod::lod_factor(
                dims,
                screen,
                texel,
                info.device_local_heap / 2,
                info.max_image_dimension_3d,
            )))
        }
        Some(n) => match n.parse::<usize>() {
            Ok(f) if f >= 1 => Ok(Some(f)),
            _ => bail!("--lod: expected `auto` or a factor N ≥ 1, got `{n}`"),
        },
    }
}

pub(crate) fn format_name(f: Format) -> &'static str {
    match f {
        Format::Rg16Unorm => "unorm16",
        Format::Rg32Float => "float32",
        Format::Rgba16Unorm => "unorm16 with validity",
        _ => "other",
    }
}

pub(crate) fn parse_background(s: &str) -> Result<[f64; 4]> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            anyhow::anyhow!("--background: expected r,g,b or r,g,b,a numbers in [0, 1], got `{s}`")
        })?;
    let out = match v.as_slice() {
        [r, g, b] => [*r, *g, *b, 1.0],
        [r, g, b, a] => [*r, *g, *b, *a],
        _ => bail!("--background: expected 3 or 4 numbers, got `{s}`"),
    };
    if out.iter().any(|x| !(0.0..=1.0).contains(x)) {
        bail!("--background: every component must be in [0, 1], got `{s}`");
    }
    Ok(out)
}

pub(crate) fn float_image(px: Vec<[f32; 4]>, w: u32, h: u32) -> FloatImage {
    let mut img = FloatImage::new(w, h, [0.0; 4]);
    img.rgba = px;
    img
}

pub(crate) fn write_outputs(img: &FloatImage, png: &Path, float: Option<&Path>) -> Result<()> {
    img.write_png(png, false)
        .with_context(|| format!("writing {}", png.display()))?;
    if let Some(f) = float {
        match f.extension().and_then(|e| e.to_str()) {
            Some("pfm") => img.write_pfm(f)?,
            Some("npy") => img.write_npy(f)?,
            _ => bail!("--float {}: use a .pfm or .npy file name", f.display()),
        }
    }
    Ok(())
}

/// `voxmix render`.
///
/// # Errors
/// Any failure, with the file named.
pub(crate) fn run(cli: &Global, a: &RenderArgs) -> Result<()> {
    if let Some(s) = &a.session {
        return super::view::render_session(cli, s, &a.output);
    }
    if cli.device_choice()? == DeviceChoice::Cpu {
        bail!("voxmix render runs on the GPU (lavapipe when there is none); the CPU reference renderer is for tests");
    }
    if !(a.step.is_finite() && a.step > 0.0) {
        bail!("--step must be a positive number of voxels, got {}", a.step);
    }
    let format = match a.features.as_str() {
        "unorm16" => Format::Rg16Unorm,
        "float32" => Format::Rg32Float,
        other => bail!("--features: expected unorm16 or float32, got `{other}`"),
    };
    let ctx = gpu_context(cli)?;
    let opts = a.vol.options()?;
    let screen = [a.width.unwrap_or(512), a.height.unwrap_or(512)];
    let given = a.model.as_deref().map(Model::load).transpose()?;
    let model_axes = given.as_ref().map(|m| &m.feature_space.axes);
    let x = a.axes.resolve(model_axes)?;
    let y = a.axes.resolve_y(model_axes)?;
    if let YAxis::Of(yq) = &y {
        if a.lod.as_deref().is_some_and(|l| l != "auto") {
            bail!("--lod: a two-variable space is formed in core; render it without --lod");
        }
        let (model, job) = pair_job(&ctx, a, given, &x, yq, format)?;
        return render_frames(&ctx, a, &model, job);
    }
    let factor = if x == XAxis::Value {
        let header = voxmix::volume::probe(&a.vol.volume, &opts)?;
        lod_choice(&ctx, &header, format, a.lod.as_deref(), screen)?
    } else if a.lod.as_deref().is_some_and(|l| l != "auto") {
        bail!("--lod: a derived x axis is computed in core; render it without --lod");
    } else {
        None
    };
    let mut given = given;
    let (model, job) = match factor {
        None => {
            let (vol, axes) = match &x {
                XAxis::Value => (a.vol.open()?, ["value".into(), "gradient_magnitude".into()]),
                _ => a.vol.open_axis(&x, Some(&ctx))?,
            };
            // The model: given, or fitted now with the fit command's defaults.
            let model = match (&a.model, a.k) {
                (Some(_), _) => {
                    let mut model = given.take().context("the model was loaded above")?;
                    if let Some(rule) = a.opacity {
                        // The rule reads the histogram in the model's own feature normalization.
                        let fs = &model.feature_space;
                        let prep = voxmix::fitting::prepare(
                            Some(&ctx),
                            &vol,
                            &voxmix::fitting::PrepareOptions {
                                value_range: Some((fs.value_range[0], fs.value_range[1])),
                                gradient_max: Some(fs.gradient_max),
                                ..Default::default()
                            },
                        )?;
                        apply_opacity(&mut model, &prep.hist, &vol, rule);
                    }
                    model
                }
                (None, k) => fit_default(
                    &ctx,
                    &vol,
                    k,
                    a.opacity.unwrap_or(OpacityArg::Auto),
                    [&axes[0], &axes[1]],
                )?,
            };
            let fs = &model.feature_space;
            let job = RenderJob::new(
                &ctx,
                &vol,
                format,
                Some((fs.value_range[0], fs.value_range[1], fs.gradient_max)),
            )?;
            (model, job)
        }
        Some(f) => {
            if opts.mask.is_some() {
                bail!(
                    "{}: --mask needs the whole volume in memory, and this render streams it at a level of detail; render without --mask, or apply the mask to the file first",
                    a.vol.volume.display()
                );
            }
            let mut src = voxmix::volume::open_slabs(&a.vol.volume, &opts)?;
            let (dims, spacing) = (src.dims(), src.spacing());
            let model = match (&a.model, a.k) {
                (Some(_), _) => {
                    let mut model = given.take().context("the model was loaded above")?;
                    if let Some(rule) = a.opacity {
                        let fs = &model.feature_space;
                        let o = voxmix::features::stream::StreamOptions {
                            value_range: Some((fs.value_range[0], fs.value_range[1])),
                            gradient_max: Some(fs.gradient_max),
                            atoms: false,
                            host_passes: ctx.info().kind == voxmix::gpu::DeviceKind::Cpu,
                            ..Default::default()
                        };
                        let st = voxmix::fitting::prepare_streamed(Some(&ctx), src.as_mut(), &o)?;
                        apply_opacity_grid(&mut model, &st.hist, dims, spacing, rule);
                    }
                    model
                }
                (None, k) => fit_default_streamed(
                    &ctx,
                    src.as_mut(),
                    k,
                    a.opacity.unwrap_or(OpacityArg::Auto),
                )?,
            };
            let fs = &model.feature_space;
            let norm = fs.normalization();
            let pb = indicatif::ProgressBar::new(dims[2] as u64);
            pb.set_style(
                indicatif::ProgressStyle::with_template(
                    "{prefix} [{elapsed}] {bar:40} {pos}/{len} layers",
                )
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
            pb.set_prefix("level of detail");
            let tl = Instant::now();
            let site = voxmix::render::lod::FeatureSite::for_device(&ctx);
            let lod = voxmix::render::lod::build_lod_scene(
                &ctx,
                src.as_mut(),
                format,
                norm,
                f,
                site,
                &mut |done, _| pb.set_position(done as u64),
            );
            pb.finish_and_clear();
            let lod = lod?;
            let c = lod.scene.dims;
            eprintln!(
                "voxmix: {}: {}×{}×{} voxels rendered at level of detail {f}: a {}×{}×{} feature image ({}, {}), built in {:.2} s ({})",
                a.vol.volume.display(),
                dims[0],
                dims[1],
                dims[2],
                c[0],
                c[1],
                c[2],
                format_name(lod.scene.image.desc().format),
                voxmix::volume::human_bytes(lod.scene.image_bytes()),
                tl.elapsed().as_secs_f64(),
                match site {
                    voxmix::render::lod::FeatureSite::Device =>
                        format!("{:.1} ms GPU", lod.timings.total_ms()),
                    voxmix::render::lod::FeatureSite::Host(_) =>
                        "fine features on the host: the device is a CPU".to_string(),
                }
            );
            (model, RenderJob::from_scene(&ctx, lod.scene))
        }
    };
    render_frames(&ctx, a, &model, job)
}

/// The model (given, or fitted now) and the render job of a two-variable space: the pair
/// features in the model's normalization, formed on the host and uploaded as the feature
/// image.
fn pair_job<'c>(
    ctx: &'c voxmix::gpu::Context,
    a: &RenderArgs,
    given: Option<Model>,
    x: &XAxis,
    y: &XAxis,
    format: Format,
) -> Result<(Model, RenderJob<'c>)> {
    let pair = a.vol.open_pair(x, y, Some(ctx))?;
    let grid = (pair.x.dims, pair.x.spacing);
    let mut model = match given {
        Some(m) => m,
        None => {
            let f = pair.features(None)?;
            let prep = voxmix::fitting::prepare_from_features(
                Some(ctx),
                f,
                grid.1,
                &pair.x.source,
                [256, 256],
            )?;
            let names = [pair.names[0].as_str(), pair.names[1].as_str()];
            super::fit::fit_default_prepared(
                &prep,
                grid,
                a.k,
                a.opacity.unwrap_or(OpacityArg::Auto),
                names,
            )?
        }
    };
    let norm = model.feature_space.normalization();
    let f = pair.features(Some(&norm))?;
    if let (Some(rule), true) = (a.opacity, a.model.is_some()) {
        apply_opacity_grid(
            &mut model,
            &f.fixed_histogram([256, 256]),
            grid.0,
            grid.1,
            rule,
        );
    }
    let texels = voxmix::features::pair::texels(&f);
    drop(f);
    let job = RenderJob::from_texels(ctx, grid.0, grid.1, &texels, format)?;
    Ok((model, job))
}

/// Renders the frames of the flags (one image, or the --orbit ring) and reports them.
fn render_frames(
    ctx: &voxmix::gpu::Context,
    a: &RenderArgs,
    model: &Model,
    mut job: RenderJob<'_>,
) -> Result<()> {
    let etfs = voxmix::tf::etfs_from_model(model)?;
    let t = Instant::now();
    {
        let (mut st, cams) = frame_settings(a, job.scene.extent)?;
        let pb = indicatif::ProgressBar::new(cams.len() as u64);
        let mut gpu_ms = 0.0;
        for (i, c) in cams.iter().enumerate() {
            st.camera = c.clone();
            let (px, stats) = job.render(&etfs, &st)?;
            gpu_ms += stats.timings.total_ms();
            let img = float_image(px, c.width, c.height);
            if a.orbit.is_some() {
                let p = a.output.join(format!("orbit_{i:04}.png"));
                write_outputs(&img, &p, None)?;
            } else {
                write_outputs(&img, &a.output, a.float.as_deref())?;
                println!(
                    "{}: {}x{} {:?} step {} with {} ETFs, {}/{} bricks skipped, {} constant, {:.1} ms GPU -> {}",
                    a.vol.volume.display(),
                    c.width,
                    c.height,
                    st.integration,
                    st.step,
                    stats.etfs,
                    stats.bricks_skipped,
                    stats.bricks,
                    stats.bricks_flat,
                    stats.timings.total_ms(),
                    a.output.display()
                );
            }
            pb.inc(1);
        }
        pb.finish_and_clear();
        if let Some(n) = a.orbit {
            println!(
                "{} frames in {:.2} s ({:.1} ms GPU per frame) -> {}",
                n,
                t.elapsed().as_secs_f64(),
                gpu_ms / n as f64,
                a.output.display()
            );
        }
    }
    finish_gpu(ctx)
}

/// The frame settings of the flags and the cameras to render (one, or the --orbit ring;
/// the orbit's output folder is created), for a box of `extent`.
pub(crate) fn frame_settings(
    a: &RenderArgs,
    extent: [f64; 3],
) -> Result<(RenderSettings, Vec<Camera>)> {
    let mut cam = match &a.camera {
        Some(p) => Camera::load(p)?,
        None => Camera::default_for_box(extent, a.width.unwrap_or(512), a.height.unwrap_or(512)),
    };
    if let Some(w) = a.width {
        cam.width = w;
    }
    if let Some(h) = a.height {
        cam.height = h;
    }
    let mut st = RenderSettings::new(cam.clone());
    st.step = a.step;
    st.integration = match a.integration {
        IntegrationArg::Analytic => Integration::Analytic,
        IntegrationArg::Numeric => Integration::Numeric,
    };
    st.shading = a.shading;
    st.jitter = a.jitter;
    st.min_transmittance = a.min_transmittance;
    st.skip_tolerance = (a.skip_tolerance > 0.0).then_some(a.skip_tolerance);
    if let Some(b) = &a.background {
        st.background = parse_background(b)?;
    }
    let cams = match a.orbit {
        Some(n) if n > 0 => {
            std::fs::create_dir_all(&a.output)
                .with_context(|| format!("creating {}", a.output.display()))?;
            cam.orbit(n)
        }
        Some(_) => bail!("--orbit needs N ≥ 1"),
        None => vec![cam],
    };
    Ok((st, cams))
}
