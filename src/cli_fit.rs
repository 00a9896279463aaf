//! `voxmix fit` and `voxmix render`: the two commands that run the paper's pipeline.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::{Args, ValueEnum};

use crate::cli::{finish_gpu, gpu_context, parse_bins, Cli, DeviceChoice, VolumeArgs};
use crate::gmm::model::Model;
use crate::gmm::{Criterion, EmParams, GreedyTarget, Progress, RegCovar, Stage};
use crate::gpu::{Context, Format};
use crate::pipeline::{self, FitOutcome, FitSpec, Method, PrepareOptions, Prepared};
use crate::render::camera::Camera;
use crate::render::cpu::Integration;
use crate::render::gpu::{GpuRenderer, GpuScene, RenderSettings};
use crate::render::image::FloatImage;
use crate::volume::Volume;

/// EM data choice on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// Every voxel.
    Voxels,
    /// Histogram bins with exact within-bin moments (fast on any volume size).
    Histogram,
}

/// `voxmix fit`.
#[derive(Args, Debug, Clone)]
pub struct FitArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    /// Exactly K components (default: automatic, see --max-components).
    #[arg(
        short = 'k',
        long = "components",
        value_name = "K",
        conflicts_with = "max_components"
    )]
    pub k: Option<usize>,
    /// Choose the number of components automatically, up to K (default 8).
    #[arg(long, value_name = "K")]
    pub max_components: Option<usize>,
    /// Stopping rule of the automatic choice: `bic`, or `gain:X` (stop when a component adds
    /// less than X nats per voxel).
    #[arg(long, default_value = "bic")]
    pub criterion: String,
    /// Data EM runs on.
    #[arg(long, value_enum, default_value = "histogram")]
    pub method: MethodArg,
    /// Histogram bins: B or BXxBY.
    #[arg(long, default_value = "256")]
    pub bins: String,
    /// Random seed (k-means++ fallback and re-seeding).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Absolute covariance regularization in normalized feature units² (as scikit-learn's
    /// reg_covar); default 1e-6 × trace of the data covariance.
    #[arg(long, value_name = "R")]
    pub reg_covar: Option<f64>,
    /// Convergence tolerance on the mean log-likelihood per voxel (nats).
    #[arg(long, default_value_t = 1e-5)]
    pub tol: f64,
    /// Maximum EM iterations per EM run.
    #[arg(long, default_value_t = 500)]
    pub max_iter: usize,
    /// Multi-round greedy EM: add N components to --model.
    #[arg(long, value_name = "N", requires = "model", conflicts_with_all = ["k", "max_components"])]
    pub add: Option<usize>,
    /// Model to add components to (with --add).
    #[arg(long, value_name = "IN.json")]
    pub model: Option<PathBuf>,
    /// Most workgroups of one GPU EM dispatch: each dispatch takes as many as its data fill
    /// (64 invocations × 128 items each, at least 16), up to this cap and the device limit.
    #[arg(long, default_value_t = 256)]
    pub workgroups: u32,
    /// Histogram fits: insert components greedily on the histogram merged down to 64 bins a
    /// side, then run EM at each finer level up to full resolution (k = 8 at B = 256: 27–50 ms
    /// against 58–124 ms, in benches/results/em.md; it can settle in a worse optimum, e.g.
    /// heptane at B = 512 0.055 nats below plain greedy).
    #[arg(long)]
    pub coarse_to_fine: bool,
    /// Hide the components that cover the background: the one that explains the
    /// histogram's fullest bin best, those between it and the nearer end of the value axis,
    /// and those on its side of the value' Otsu threshold whose 3σ ellipse contains the
    /// bin (explore::ops::hide_background): what a user hides first. The mixture itself and
    /// its log-likelihood are unchanged.
    #[arg(long)]
    pub hide_background: bool,
    /// Output model file.
    #[arg(short, long, value_name = "MODEL.json")]
    pub output: PathBuf,
    /// Also write the histogram with the fitted ellipses as a PNG.
    #[arg(long, value_name = "PNG")]
    pub picture: Option<PathBuf>,
}

impl FitArgs {
    /// The fit specification from the flags.
    ///
    /// # Errors
    /// Bad values.
    pub fn spec(&self) -> Result<FitSpec> {
        let target = match (self.k, self.max_components) {
            (Some(k), _) => GreedyTarget::K(k),
            (None, m) => GreedyTarget::Auto {
                max_k: m.unwrap_or(8),
                criterion: parse_criterion(&self.criterion)?,
            },
        };
        let k0 = match target {
            GreedyTarget::K(k) => k,
            GreedyTarget::Auto { max_k, .. } => max_k,
        };
        let mut p = EmParams::new(k0.max(1))
            .tol(self.tol)
            .max_iter(self.max_iter)
            .seed(self.seed);
        if let Some(r) = self.reg_covar {
            p = p.reg_covar(RegCovar::Absolute(r));
        }
        let params = p.check()?;
        let add_to = match (self.add, &self.model) {
            (Some(n), Some(m)) => Some((Model::load(m)?, n)),
            (None, Some(_)) => bail!("--model needs --add N (the number of components to add)"),
            _ => None,
        };
        Ok(FitSpec {
            method: match self.method {
                MethodArg::Voxels => Method::Voxels,
                MethodArg::Histogram => Method::Histogram,
            },
            target,
            params,
            add_to,
            workgroups: self.workgroups,
            coarse_to_fine: self.coarse_to_fine,
        })
    }
}

fn parse_criterion(s: &str) -> Result<Criterion> {
    if s == "bic" {
        return Ok(Criterion::Bic);
    }
    if let Some(x) = s.strip_prefix("gain:") {
        let g: f64 = x
            .parse()
            .map_err(|_| anyhow::anyhow!("--criterion gain:X: `{x}` is not a number"))?;
        if !(g > 0.0 && g.is_finite()) {
            bail!("--criterion gain:X needs X > 0, got {g}");
        }
        return Ok(Criterion::MinGain(g));
    }
    bail!("--criterion: expected `bic` or `gain:X` (nats per voxel), got `{s}`")
}

/// A progress bar fed by EM's progress callback.
pub(crate) fn progress_bar(what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new_spinner();
    pb.set_style(
        indicatif::ProgressStyle::with_template("{spinner} {prefix} [{elapsed}] {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
    );
    pb.set_prefix(what.to_string());
    pb.enable_steady_tick(std::time::Duration::from_millis(120));
    pb
}

pub(crate) fn report(pb: &indicatif::ProgressBar) -> impl FnMut(&Progress) -> ControlFlow<()> + '_ {
    move |p: &Progress| {
        let stage = match p.stage {
            Stage::Init => "init",
            Stage::Em => "EM",
            Stage::Partial => "candidates",
        };
        pb.set_message(format!(
            "k = {} · {stage} iteration {} · mean log-likelihood {:.5}",
            p.k, p.iteration, p.mean_loglik
        ));
        ControlFlow::Continue(())
    }
}

/// Opens the device the flags ask for (None for the CPU).
pub(crate) fn maybe_gpu(cli: &Cli) -> Result<Option<Context>> {
    Ok(match cli.device_choice()? {
        DeviceChoice::Cpu => None,
        DeviceChoice::Gpu(_) => Some(gpu_context(cli)?),
    })
}

/// Prepares features and fits; shared by `fit` and `render -k`.
pub(crate) fn fit_prepared(prep: &Prepared<'_>, spec: &FitSpec) -> Result<FitOutcome> {
    let pb = progress_bar("fit");
    let mut cb = report(&pb);
    let out = pipeline::fit(prep, spec, ["value", "gradient_magnitude"], &mut cb);
    pb.finish_and_clear();
    Ok(out?)
}

/// `voxmix fit`.
///
/// # Errors
/// Any failure, with the file named.
pub fn cmd_fit(cli: &Cli, a: &FitArgs) -> Result<()> {
    let spec = a.spec()?;
    let bins = parse_bins(&a.bins)?;
    let vol = a.vol.open()?;
    let ctx = maybe_gpu(cli)?;
    let prep = pipeline::prepare(
        ctx.as_ref(),
        &vol,
        &PrepareOptions {
            bins,
            ..Default::default()
        },
    )?;
    let out = fit_prepared(&prep, &spec);
    let picture_data = (prep.hist.clone(), prep.norm);
    prep.destroy();
    let mut out = out?;
    if let Some(c) = &ctx {
        finish_gpu(c)?;
    }
    if a.hide_background {
        if let Some((mode, hide)) =
            crate::explore::ops::hide_background(&mut out.model, &picture_data.0)
        {
            eprintln!(
                "voxmix: hidden as background (they cover the fullest histogram bin, value' {:.4}, gradient' {:.4}): {hide:?}",
                mode[0], mode[1]
            );
        }
    }
    out.model.save(&a.output)?;
    let f = out.model.fit.as_ref().context("fit info")?;
    for e in &out.greedy.fit.events {
        eprintln!("voxmix: note: {e:?}");
    }
    if !out.greedy.fit.collapsed.is_empty() {
        eprintln!(
            "voxmix: note: component(s) {:?} collapsed to the reg_covar floor ({:.1e}): many voxels share one feature vector (e.g. background); they stay in the model and dominate the log-likelihood",
            out.greedy.fit.collapsed, out.greedy.fit.reg_covar
        );
    }
    if let Some(s) = &out.greedy.stopped_early {
        eprintln!("voxmix: note: {s}");
    }
    if let Some(p) = &a.picture {
        let name = a
            .vol
            .volume
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let pic = crate::plot::histogram_picture(
            &picture_data.0,
            &picture_data.1,
            &name,
            &crate::cli::model_ellipses(&out.model, &picture_data.1),
        );
        crate::cli::write_png(&pic, p)?;
    }
    println!(
        "{}: k = {}, {} on {} ({}), {} EM iterations, {}, log-likelihood {:.6} nats/voxel, {:.3} s{} -> {}",
        a.vol.volume.display(),
        out.model.components.len(),
        f.method,
        f.data,
        ctx.as_ref().map(|c| c.info().name.clone()).unwrap_or_else(|| "cpu".into()),
        f.iterations,
        if f.converged { "converged" } else { "NOT converged (raise --max-iter or --tol)" },
        f.log_likelihood_per_voxel,
        f.seconds,
        {
            let atoms = f.extra.get("atoms_seconds").and_then(|v| v.as_f64());
            match (out.gpu_ms > 0.0, atoms) {
                (true, Some(t)) => format!(" (atoms {:.0} ms, {:.1} ms GPU)", t * 1e3, out.gpu_ms),
                (true, None) => format!(" ({:.1} ms GPU)", out.gpu_ms),
                (false, Some(t)) => format!(" (atoms {:.0} ms)", t * 1e3),
                (false, None) => String::new(),
            }
        },
        a.output.display()
    );
    Ok(())
}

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
    /// The model whose ETFs classify the volume.
    #[arg(long, value_name = "MODEL.json")]
    pub model: Option<PathBuf>,
    /// Without --model: fit this many components first (histogram greedy EM).
    #[arg(short = 'k', long = "components", value_name = "K")]
    pub k: Option<usize>,
    /// Camera file (SPEC §5); default: looking along +z at the box centre.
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
    #[arg(long, default_value_t = crate::render::gpu::DEFAULT_SKIP_TOLERANCE)]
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
}

fn parse_background(s: &str) -> Result<[f64; 4]> {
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

/// Renders one volume with a model: the shared path of `render` and the benchmarks.
pub(crate) struct RenderJob<'c> {
    pub ctx: &'c Context,
    pub scene: GpuScene,
    pub renderer: GpuRenderer,
}

impl<'c> RenderJob<'c> {
    pub(crate) fn new(
        ctx: &'c Context,
        vol: &Volume,
        format: Format,
        norm: Option<(f64, f64, f64)>,
    ) -> Result<Self> {
        // Only the sampled feature image: per-voxel features are not kept (memory).
        let g = crate::features::gpu::compute_features_gpu(
            ctx,
            vol,
            &crate::features::gpu::FeatureOptions {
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
    pub(crate) fn destroy(self) {
        self.renderer.destroy(self.ctx);
        self.scene.destroy(self.ctx);
    }
}

fn float_image(px: Vec<[f32; 4]>, w: u32, h: u32) -> FloatImage {
    let mut img = FloatImage::new(w, h, [0.0; 4]);
    img.rgba = px;
    img
}

fn write_outputs(img: &FloatImage, png: &Path, float: Option<&Path>) -> Result<()> {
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
pub fn cmd_render(cli: &Cli, a: &RenderArgs) -> Result<()> {
    if let Some(s) = &a.session {
        return crate::cli_view::render_session(cli, s, &a.output);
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
    let vol = a.vol.open()?;
    let ctx = gpu_context(cli)?;
    // The model: given, or fitted now with the fit command's defaults.
    let model = match (&a.model, a.k) {
        (Some(m), _) => Model::load(m)?,
        (None, k) => {
            let prep = pipeline::prepare(Some(&ctx), &vol, &PrepareOptions::default())?;
            let spec = FitSpec {
                method: Method::Histogram,
                target: match k {
                    Some(k) => GreedyTarget::K(k),
                    None => GreedyTarget::Auto {
                        max_k: 8,
                        criterion: Criterion::Bic,
                    },
                },
                params: EmParams::new(k.unwrap_or(8).max(1)).check()?,
                add_to: None,
                workgroups: 256,
                coarse_to_fine: false,
            };
            let out = fit_prepared(&prep, &spec);
            prep.destroy();
            let out = out?;
            eprintln!(
                "voxmix: fitted k = {} (log-likelihood {:.5} nats/voxel)",
                out.model.components.len(),
                out.exact_loglik
            );
            out.model
        }
    };
    let etfs = crate::tf::etfs_from_model(&model)?;
    let fs = &model.feature_space;
    let t = Instant::now();
    let mut job = RenderJob::new(
        &ctx,
        &vol,
        format,
        Some((fs.value_range[0], fs.value_range[1], fs.gradient_max)),
    )?;
    let res = (|| -> Result<()> {
        let mut cam = match &a.camera {
            Some(p) => Camera::load(p)?,
            None => Camera::default_for_box(
                job.scene.extent,
                a.width.unwrap_or(512),
                a.height.unwrap_or(512),
            ),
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
        let pb = indicatif::ProgressBar::new(cams.len() as u64);
        let mut gpu_ms = 0.0;
        for (i, c) in cams.iter().enumerate() {
            st.camera = c.clone();
            let (px, stats) = job.renderer.render(&ctx, &job.scene, &etfs, &st)?;
            gpu_ms += stats.timings.total_ms();
            let img = float_image(px, c.width, c.height);
            if a.orbit.is_some() {
                let p = a.output.join(format!("orbit_{i:04}.png"));
                write_outputs(&img, &p, None)?;
            } else {
                write_outputs(&img, &a.output, a.float.as_deref())?;
                println!(
                    "{}: {}x{} {:?} step {} with {} ETFs, {}/{} bricks skipped, {:.1} ms GPU -> {}",
                    a.vol.volume.display(),
                    c.width,
                    c.height,
                    st.integration,
                    st.step,
                    stats.etfs,
                    stats.bricks_skipped,
                    stats.bricks,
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
        Ok(())
    })();
    job.destroy();
    res?;
    finish_gpu(&ctx)
}
