//! `voxmix fit`: features, histogram, greedy EM and the exact log-likelihood, to a model file.

use std::path::PathBuf;

use anyhow::{bail, Context as _, Result};
use clap::Args;

use super::args::{AxisArgs, EmArgs, VolumeArgs, XAxis, YAxis};
use std::time::Instant;

use crate::app::common::{
    available_memory, finish_gpu, maybe_gpu, peak_rss_bytes, progress_bar, report, write_png,
    DeviceChoice, Global,
};
use voxmix::features::stream::StreamOptions;
use voxmix::fitting::{self, FitOutcome, FitSpec, PrepareOptions, Prepared};
use voxmix::gmm::model::Model;
use voxmix::gmm::{Criterion, GreedyTarget};
use voxmix::tf::opacity::{self, OpacityRule};
use voxmix::volume;

/// `fit --read`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ReadArg {
    /// In core when it fits, else streamed.
    Auto,
    /// Load the volume, keep the features.
    InCore,
    /// Stream the volume in slabs.
    Streamed,
}

/// The initial-opacity rule on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum OpacityArg {
    /// From the optical depth each ETF adds along a typical ray (the default).
    Auto,
    /// opacity = mixture weight.
    Weight,
}

impl OpacityArg {
    /// The library rule.
    pub fn rule(self) -> OpacityRule {
        match self {
            OpacityArg::Auto => OpacityRule::default(),
            OpacityArg::Weight => OpacityRule::Weight,
        }
    }
}

/// Sets the opacities of `model` (fitted to `hist` of `vol`) by `rule`.
pub(crate) fn apply_opacity(
    model: &mut Model,
    hist: &voxmix::features::histogram::Histogram2D,
    vol: &voxmix::volume::Volume,
    rule: OpacityArg,
) {
    apply_opacity_grid(model, hist, vol.dims, vol.spacing, rule);
}

/// [`apply_opacity`] for a grid of `dims` voxels of `spacing` (a streamed volume).
pub(crate) fn apply_opacity_grid(
    model: &mut Model,
    hist: &voxmix::features::histogram::Histogram2D,
    dims: [usize; 3],
    spacing: [f64; 3],
    rule: OpacityArg,
) {
    let chord = opacity::mean_chord(dims, spacing);
    opacity::apply_opacity_rule(model, hist, chord, rule.rule());
}

/// `voxmix fit`.
#[derive(Args, Debug, Clone)]
pub struct FitArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    #[command(flatten)]
    pub axes: AxisArgs,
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
    #[command(flatten)]
    pub em: EmArgs,
    /// Multi-round greedy EM: add N components to --model.
    #[arg(long, value_name = "N", requires = "model", conflicts_with_all = ["k", "max_components"])]
    pub add: Option<usize>,
    /// Model to add components to (with --add).
    #[arg(long, value_name = "IN.json")]
    pub model: Option<PathBuf>,
    /// Histogram fits: insert components greedily on the histogram merged down to 64 bins a
    /// side, then run EM at each finer level up to full resolution (faster; it may settle in
    /// another local optimum than plain greedy EM).
    #[arg(long)]
    pub coarse_to_fine: bool,
    /// Hide the components that cover the background: the one that explains the
    /// histogram's fullest bin best, those between it and the nearer end of the value axis,
    /// and those on its side of the value' Otsu threshold whose 3σ ellipse contains the
    /// bin (explore::ops::hide_background): what a user hides first. The mixture itself and
    /// its log-likelihood are unchanged.
    #[arg(long)]
    pub hide_background: bool,
    /// How a histogram fit reads the volume: `auto` loads it and keeps every voxel's
    /// features when they fit the device (or, with --device cpu, half the available host
    /// memory) and streams it in slabs otherwise; `in-core` and `streamed` force one path.
    #[arg(long, value_enum, default_value = "auto")]
    pub read: ReadArg,
    /// Initial ETF opacities: `auto` from the optical depth each ETF adds along a typical ray
    /// (docs/image-model.md#initial-opacity), or `weight` (opacity = mixture weight, the
    /// paper's choice).
    #[arg(long, value_enum, default_value = "auto")]
    pub opacity: OpacityArg,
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
        let params = self.em.params(k0).check()?;
        let add_to = match (self.add, &self.model) {
            (Some(n), Some(m)) => Some((Model::load(m)?, n)),
            (None, Some(_)) => bail!("--model needs --add N (the number of components to add)"),
            _ => None,
        };
        Ok(FitSpec {
            method: self.em.method.into(),
            target,
            params,
            add_to,
            workgroups: self.em.workgroups,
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

/// Prepares features and fits; shared by `fit` and `render -k`.
pub(crate) fn fit_prepared(
    prep: &Prepared<'_>,
    spec: &FitSpec,
    axes: [&str; 2],
) -> Result<FitOutcome> {
    let pb = progress_bar("fit");
    let mut cb = report(&pb);
    let out = fitting::fit(prep, spec, axes, &mut cb);
    pb.finish_and_clear();
    Ok(out?)
}

/// Host bytes voxel EM holds for `n` voxels of `voxel_bytes` each: the volume, the f32
/// features and the CPU twin's per-voxel log-likelihoods (8 bytes), plus, on the CPU, the
/// f64 features (16 bytes).
pub(crate) fn voxel_em_host_bytes(n: u64, voxel_bytes: u64, gpu: bool) -> u64 {
    n * (voxel_bytes + 8 + 8 + if gpu { 0 } else { 16 })
}

/// Voxels from which a CPU fit of raw data streams by default (`--read auto`).
const STREAM_ON_CPU_VOXELS: u64 = 1 << 24;

/// Whether an in-core histogram fit of the volume fits: every voxel's features on the device
/// (the feature kernels' plan), or on the CPU path the volume and its f64 + f32 features in
/// half the available host memory, and the data is compressed or has fewer than
/// [`STREAM_ON_CPU_VOXELS`] voxels. The in-core path reads the volume once; streaming reads it
/// once per pass.
fn in_core_fits(
    ctx: Option<&voxmix::gpu::Context>,
    vol: &VolumeArgs,
    opts: &volume::OpenOptions,
) -> Result<bool> {
    let h = volume::probe(&vol.volume, opts)?;
    let n = h.voxels_per_step();
    let host = voxel_em_host_bytes(n, h.voxel_type.size() as u64, ctx.is_some());
    if available_memory().is_some_and(|avail| host > avail / 2) {
        return Ok(false);
    }
    Ok(match ctx {
        Some(c) => voxmix::features::gpu::features_fit(c, h.dims),
        // On the CPU the streamed passes run on every thread and, from 256³ voxels of raw
        // data on, take no longer than loading the volume and its features (and need a
        // fraction of the memory); compressed data would be decompressed once per pass.
        None => n < STREAM_ON_CPU_VOXELS || h.encoding != volume::Encoding::Raw,
    })
}

/// `voxmix fit`.
///
/// # Errors
/// Any failure, with the file named.
pub(crate) fn run(cli: &Global, a: &FitArgs) -> Result<()> {
    let t_start = Instant::now();
    let spec = a.spec()?;
    let bins = a.em.bins()?;
    let opts = a.vol.options()?;
    let gpu = cli.device_choice()? != DeviceChoice::Cpu;
    let add_axes = match &a.model {
        Some(m) if a.add.is_some() => Some(Model::load(m)?.feature_space.axes),
        _ => None,
    };
    let x = a.axes.resolve(add_axes.as_ref())?;
    let y = a.axes.resolve_y(add_axes.as_ref())?;
    // The input's own scalar field: a derived axis reads a vector field (or other files)
    // instead, which the volume probe does not describe.
    let plain = x == XAxis::Value && y == YAxis::Gradient;
    if spec.method == fitting::Method::Voxels && plain {
        let h = volume::probe(&a.vol.volume, &opts)?;
        let need = voxel_em_host_bytes(h.voxels_per_step(), h.voxel_type.size() as u64, gpu);
        if let Some(avail) = available_memory() {
            if need > avail {
                bail!(
                    "{}: voxel EM on {} voxels holds every voxel's features on the host: about {} here, {} available; fit on the histogram instead (--method histogram, the default), which streams the volume in slabs with bounded memory",
                    a.vol.volume.display(),
                    h.voxels_per_step(),
                    volume::human_bytes(need),
                    volume::human_bytes(avail)
                );
            }
        }
    }
    let ctx = maybe_gpu(cli)?;
    let t_device = t_start.elapsed().as_secs_f64();
    // Histogram fits of the volume's values stream it in slabs; a mask file, a derived
    // quantity or a two-variable space needs the whole volume in core.
    let can_stream = spec.method == fitting::Method::Histogram && opts.mask.is_none() && plain;
    let streamed = can_stream
        && match a.read {
            ReadArg::Streamed => true,
            ReadArg::InCore => false,
            ReadArg::Auto => !in_core_fits(ctx.as_ref(), &a.vol, &opts)?,
        };
    let mut axes: [String; 2] = ["value".into(), "gradient_magnitude".into()];
    let (out, hist, norm, source_kind, grid) = if streamed {
        let tr = Instant::now();
        let mut src = volume::open_slabs(&a.vol.volume, &opts)?;
        let open_s = tr.elapsed().as_secs_f64();
        let o = StreamOptions {
            bins,
            // `--read streamed` keeps the device's passes, so that the read paths give the
            // same model on any device; streaming chosen because the volume does not fit
            // takes the faster passes.
            host_passes: a.read == ReadArg::Auto && host_passes(ctx.as_ref()),
            ..Default::default()
        };
        let (mut out, st) = fit_on_stream(ctx.as_ref(), src.as_mut(), &o, &spec)?;
        out.times.read += open_s;
        let grid = (src.dims(), src.spacing());
        (out, st.hist, st.norm, src.kind(), grid)
    } else {
        let tr = Instant::now();
        let (prep, grid, read_s) = if let YAxis::Of(yq) = &y {
            let pair = a.vol.open_pair(&x, yq, ctx.as_ref())?;
            let read_s = tr.elapsed().as_secs_f64();
            axes.clone_from(&pair.names);
            let grid = (pair.x.dims, pair.x.spacing);
            let f = pair.features(None)?;
            let source = pair.x.source.clone();
            drop(pair);
            let prep = fitting::prepare_from_features(ctx.as_ref(), f, grid.1, &source, bins)?;
            (prep, grid, read_s)
        } else {
            let vol = if x == XAxis::Value {
                volume::open(&a.vol.volume, &opts)?
            } else {
                let (v, names) = a.vol.open_axis(&x, ctx.as_ref())?;
                axes = names;
                v
            };
            let read_s = tr.elapsed().as_secs_f64();
            let prep = fitting::prepare(
                ctx.as_ref(),
                &vol,
                &PrepareOptions {
                    bins,
                    ..Default::default()
                },
            )?;
            (prep, (vol.dims, vol.spacing), read_s)
        };
        let mut out = fit_prepared(&prep, &spec, [&axes[0], &axes[1]])?;
        out.times.read = read_s;
        (out, prep.hist.clone(), prep.norm, "loaded in core", grid)
    };
    if let Some(c) = &ctx {
        finish_gpu(c)?;
    }
    let done = Fitted {
        out,
        hist,
        norm,
        source_kind,
        grid,
        axes,
        t_start,
        t_device,
        processes: 1,
    };
    write_fit(a, ctx.as_ref(), done)
}

/// A finished fit on its way to the model file.
pub(crate) struct Fitted {
    pub out: FitOutcome,
    pub hist: voxmix::features::histogram::Histogram2D,
    pub norm: voxmix::features::Normalization,
    pub source_kind: &'static str,
    pub grid: ([usize; 3], [f64; 3]),
    pub axes: [String; 2],
    pub t_start: Instant,
    pub t_device: f64,
    /// Processes of a distributed fit (1: one process).
    pub processes: usize,
}

/// Records the times, applies --hide-background and the opacity rule, writes the model
/// (and the picture) and prints the summary line.
pub(crate) fn write_fit(
    a: &FitArgs,
    ctx: Option<&voxmix::gpu::Context>,
    done: Fitted,
) -> Result<()> {
    let Fitted {
        mut out,
        hist,
        norm,
        source_kind,
        grid,
        axes,
        t_start,
        t_device,
        processes,
    } = done;
    let picture_data = (hist, norm);
    // End-to-end: everything from the start of the command to the model file, with its parts.
    let total = t_start.elapsed().as_secs_f64();
    let parts = out.times;
    let other = (total - parts.total()).max(0.0);
    if let Some(f) = out.model.fit.as_mut() {
        f.seconds = total;
        let mut j = serde_json::to_value(parts)?;
        j["device_setup"] = serde_json::json!(t_device);
        j["other"] = serde_json::json!((other - t_device).max(0.0));
        f.extra.insert("seconds_parts".into(), j);
        f.extra
            .insert("input".into(), serde_json::json!(source_kind));
        if processes > 1 {
            f.extra
                .insert("processes".into(), serde_json::json!(processes));
        }
        if let Some(r) = peak_rss_bytes() {
            f.extra
                .insert("peak_rss_bytes".into(), serde_json::json!(r));
        }
        if let Some(c) = ctx {
            f.extra.insert(
                "peak_device_bytes".into(),
                serde_json::json!(c.peak_device_bytes()),
            );
        }
    }
    if a.hide_background {
        if let Some((mode, hide)) =
            voxmix::explore::ops::hide_background(&mut out.model, &picture_data.0)
        {
            eprintln!(
                "voxmix: hidden as background (they cover the fullest histogram bin, value' {:.4}, gradient' {:.4}): {hide:?}",
                mode[0], mode[1]
            );
        }
    }
    apply_opacity_grid(&mut out.model, &picture_data.0, grid.0, grid.1, a.opacity);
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
    if let (Some(masked), Some(used)) = (f.voxels_masked, f.voxels_used) {
        if masked > 0 {
            eprintln!(
                "voxmix: {masked} missing voxels (NaN/Inf or outside --mask) left out; the fit used {used}"
            );
        }
    }
    if let Some(p) = &a.picture {
        let name = a
            .vol
            .volume
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let pic = voxmix::plot::histogram_picture_of(
            &picture_data.0,
            &picture_data.1,
            &name,
            &voxmix::plot::model_ellipses(&out.model, &picture_data.1),
            [&axes[0], &axes[1]],
        );
        write_png(&pic, p)?;
    }
    let device = ctx
        .map(|c| c.info().name.clone())
        .unwrap_or_else(|| "cpu".into());
    println!(
        "{}: k = {}, {} on {} ({}), {} EM iterations, {}, log-likelihood {:.6} nats/voxel, {:.3} s end to end ({}, device setup {:.2} s{}), peak RSS {} -> {}",
        a.vol.volume.display(),
        out.model.components.len(),
        f.method,
        f.data,
        if processes > 1 { format!("{processes} processes, {device} each") } else { device },
        f.iterations,
        if f.converged { "converged" } else { "NOT converged (raise --max-iter or --tol)" },
        f.log_likelihood_per_voxel,
        f.seconds,
        parts.summary(),
        t_device,
        if out.gpu_ms > 0.0 { format!(", {:.1} ms GPU", out.gpu_ms) } else { String::new() },
        peak_rss_bytes().map(volume::human_bytes).unwrap_or_else(|| "unknown".into()),
        a.output.display()
    );
    Ok(())
}

/// Whether a streamed fit on `ctx` runs its passes over the volume on the host's threads: on
/// a CPU device (lavapipe) they run on the same cores with slower code and slow atomics; the
/// EM still runs on the device. Said once on stderr.
fn host_passes(ctx: Option<&voxmix::gpu::Context>) -> bool {
    let cpu = ctx.is_some_and(|c| c.info().kind == voxmix::gpu::DeviceKind::Cpu);
    if cpu {
        eprintln!(
            "voxmix: the device is a CPU: the streamed passes over the volume run on the host's threads, EM on the device"
        );
    }
    cpu
}

/// The streamed histogram of `src` and the value × gradient fit of `spec` on it, with a
/// progress spinner.
fn fit_on_stream(
    ctx: Option<&voxmix::gpu::Context>,
    src: &mut dyn voxmix::volume::SlabSource,
    o: &StreamOptions,
    spec: &FitSpec,
) -> Result<(FitOutcome, voxmix::features::stream::Streamed)> {
    let st = fitting::prepare_streamed(ctx, src, o)?;
    let pb = progress_bar("fit");
    let mut cb = report(&pb);
    let r = fitting::fit_streamed(
        ctx,
        &st,
        src,
        o,
        spec,
        ["value", "gradient_magnitude"],
        &mut cb,
    );
    pb.finish_and_clear();
    Ok((r?, st))
}

/// [`fit_default`] on a streamed volume (a render at a level of detail): the same fit on
/// the streamed histogram.
pub(crate) fn fit_default_streamed(
    ctx: &voxmix::gpu::Context,
    src: &mut dyn voxmix::volume::SlabSource,
    k: Option<usize>,
    opacity: OpacityArg,
) -> Result<Model> {
    let spec = default_spec(k)?;
    let o = StreamOptions {
        host_passes: host_passes(Some(ctx)),
        ..Default::default()
    };
    let (mut out, st) = fit_on_stream(Some(ctx), src, &o, &spec)?;
    apply_opacity_grid(&mut out.model, &st.hist, src.dims(), src.spacing(), opacity);
    eprintln!(
        "voxmix: fitted k = {} on the streamed histogram (log-likelihood {:.5} nats/voxel)",
        out.model.components.len(),
        out.exact_loglik
    );
    Ok(out.model)
}

/// The spec of the default fit: histogram greedy EM with K components, or up to 8 by BIC.
pub(crate) fn default_spec(k: Option<usize>) -> Result<fitting::FitSpec> {
    use voxmix::gmm::EmParams;
    Ok(fitting::FitSpec {
        method: fitting::Method::Histogram,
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
    })
}

/// The default fit of `render` and `view` without `--model`: histogram greedy EM with K
/// components, or up to 8 by BIC, opacities by `opacity`, the feature space's axes named
/// `axes` (e.g. a derived x axis, `q-criterion:velocity`).
pub(crate) fn fit_default(
    ctx: &voxmix::gpu::Context,
    vol: &voxmix::volume::Volume,
    k: Option<usize>,
    opacity: OpacityArg,
    axes: [&str; 2],
) -> Result<Model> {
    let prep = fitting::prepare(Some(ctx), vol, &PrepareOptions::default())?;
    fit_default_prepared(&prep, (vol.dims, vol.spacing), k, opacity, axes)
}

/// [`fit_default`] on prepared features of a (dims, spacing) grid.
pub(crate) fn fit_default_prepared(
    prep: &fitting::Prepared<'_>,
    grid: ([usize; 3], [f64; 3]),
    k: Option<usize>,
    opacity: OpacityArg,
    axes: [&str; 2],
) -> Result<Model> {
    let spec = default_spec(k)?;
    let out = fit_prepared(prep, &spec, axes);
    let mut out = out?;
    apply_opacity_grid(&mut out.model, &prep.hist, grid.0, grid.1, opacity);
    eprintln!(
        "voxmix: fitted k = {} (log-likelihood {:.5} nats/voxel)",
        out.model.components.len(),
        out.exact_loglik
    );
    Ok(out.model)
}
