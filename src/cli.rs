//! Command-line interface (clap derive): `voxmix devices | info | histogram | …`.
//!
//! Every subcommand returns `anyhow::Result`; [`main`] prints the error chain on one line
//! (`voxmix: error: …`) and exits with status 1, so scripts see a cause and never a panic.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::{Args, Parser, Subcommand};

use crate::cli_fit::{FitArgs, RenderArgs};
use crate::features::{self, Histogram2D, Normalization};
use crate::gpu::{self, Context, GpuOptions};
use crate::volume::{self, Endian, OpenOptions, RawSpec, Volume};

/// voxmix: explore volumes with Gaussian mixtures and elliptical transfer functions.
#[derive(Parser, Debug)]
#[command(name = "voxmix", version, about, long_about = None)]
pub struct Cli {
    /// Where to compute: `gpu` (the best scored Vulkan device, default), `cpu` (the f64
    /// reference code, no Vulkan), or a device index N from `voxmix devices`.
    #[arg(long, global = true, value_name = "gpu|cpu|N")]
    pub device: Option<String>,
    /// Enable the Khronos validation layer and report its messages.
    #[arg(long, global = true)]
    pub validation: bool,
    /// More log output (-v info, -vv debug).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Subcommand, Debug)]
pub enum Command {
    /// List Vulkan devices with the limits voxmix respects.
    Devices,
    /// Dims, type, spacing, value range and memory needs of a volume.
    Info(InfoArgs),
    /// The 2D feature histogram (value × gradient magnitude) as a PNG.
    Histogram(HistogramArgs),
    /// Fit a Gaussian mixture (greedy EM) and write a model file (SPEC §3).
    Fit(FitArgs),
    /// Ray-cast a volume with the ETFs of a model (SPEC §4) to a PNG.
    Render(RenderArgs),
    /// Apply an edit list (ETF operations) to a model file.
    Edit(EditArgs),
    /// Benchmarks: error against run time, with peers measured in the same run.
    #[command(subcommand)]
    Bench(crate::bench::BenchCommand),
    /// Fit every step of a time series, individually or incrementally (SPEC §6).
    Series(crate::cli_series::SeriesArgs),
    /// The interactive explorer: a window with the 3D view, the histogram and its ETF widgets.
    View(crate::cli_view::ViewArgs),
}

/// `voxmix edit`.
#[derive(Args, Debug)]
pub struct EditArgs {
    /// The model to edit.
    pub model: PathBuf,
    /// The edit list (format "voxmix-edits").
    pub edits: PathBuf,
    /// Output model.
    #[arg(short, long)]
    pub output: PathBuf,
}

fn cmd_edit(a: &EditArgs) -> Result<()> {
    let m = crate::gmm::model::Model::load(&a.model)?;
    let list = crate::explore::edits::EditList::load(&a.edits)?;
    let (out, _undo) = crate::explore::edits::apply(&m, &list)
        .with_context(|| format!("applying {} to {}", a.edits.display(), a.model.display()))?;
    out.save(&a.output)?;
    println!(
        "{}: {} edit(s) applied, {} -> {} components -> {}",
        a.model.display(),
        list.edits.len(),
        m.components.len(),
        out.components.len(),
        a.output.display()
    );
    Ok(())
}

/// Where to compute.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceChoice {
    /// The GPU, optionally a given physical device.
    Gpu(Option<usize>),
    /// The f64 CPU reference.
    Cpu,
}

impl Cli {
    /// The `--device` choice.
    ///
    /// # Errors
    /// An unknown value.
    pub fn device_choice(&self) -> Result<DeviceChoice> {
        match self.device.as_deref().map(str::trim) {
            None | Some("gpu") => Ok(DeviceChoice::Gpu(None)),
            Some("cpu") => Ok(DeviceChoice::Cpu),
            Some(n) => n
                .parse::<usize>()
                .map(|i| DeviceChoice::Gpu(Some(i)))
                .map_err(|_| anyhow::anyhow!("--device: expected gpu, cpu or a device index (see `voxmix devices`), got `{n}`")),
        }
    }
}

/// How to read a volume; raw layouts for headerless files.
#[derive(Args, Debug, Clone, Default)]
pub struct VolumeArgs {
    /// The volume: .nrrd/.nhdr, .nii/.nii.gz, .mhd/.mha, .vtk, or raw (.raw, .raw.gz).
    pub volume: PathBuf,
    /// Raw layout: dims as X,Y,Z (or XxYxZ).
    #[arg(long, value_name = "X,Y,Z")]
    pub dims: Option<String>,
    /// Raw voxel type: uint8 int8 uint16 int16 uint32 int32 float32 float64.
    #[arg(long = "type", value_name = "TYPE")]
    pub voxel_type: Option<String>,
    /// Raw byte order: little or big.
    #[arg(long, value_name = "little|big")]
    pub endian: Option<String>,
    /// Raw header bytes to skip.
    #[arg(long, default_value_t = 0)]
    pub header_bytes: u64,
    /// Override the spacing: X,Y,Z (or one number for isotropic).
    #[arg(long, value_name = "X,Y,Z")]
    pub spacing: Option<String>,
    /// Field to read from multi-field files (VTK SCALARS name).
    #[arg(long)]
    pub field: Option<String>,
    /// Most memory a load may use, in MiB (default: 3/4 of RAM).
    #[arg(long, value_name = "MiB")]
    pub max_memory: Option<u64>,
}

#[derive(Args, Debug)]
pub struct InfoArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// `voxmix histogram`.
#[derive(Args, Debug)]
pub struct HistogramArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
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

pub fn parse_bins(s: &str) -> Result<[usize; 2]> {
    let parts: Vec<&str> = s.split(['x', 'X', ',']).collect();
    let v: Vec<usize> = parts
        .iter()
        .map(|p| p.trim().parse::<usize>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            anyhow::anyhow!("--bins: expected B or BXxBY (e.g. 256 or 128x64), got `{s}`")
        })?;
    let b = match v.as_slice() {
        [b] => [*b, *b],
        [x, y] => [*x, *y],
        _ => bail!("--bins: expected B or BXxBY, got `{s}`"),
    };
    if b.iter().any(|&x| x == 0 || x > 4096) {
        bail!("--bins: each count must be in 1..=4096, got `{s}`");
    }
    Ok(b)
}

impl VolumeArgs {
    /// Reader options from the flags.
    ///
    /// # Errors
    /// Malformed flag values.
    pub fn options(&self) -> Result<OpenOptions> {
        let mut o = OpenOptions::default();
        if let Some(s) = &self.spacing {
            o.spacing = Some(volume::parse_spacing_arg(s).with_context(|| {
                format!("--spacing: expected three positive numbers like 0.8,0.8,1.5 (or one), got `{s}`")
            })?);
        }
        if let Some(m) = self.max_memory {
            o.max_bytes = m.saturating_mul(1 << 20);
        }
        o.field.clone_from(&self.field);
        match (&self.dims, &self.voxel_type) {
            (Some(d), Some(t)) => {
                let dims = volume::parse_dims_arg(d).with_context(|| {
                    format!("--dims: expected three positive integers like 64,64,93, got `{d}`")
                })?;
                let ty = volume::parse_voxel_type(t).with_context(|| {
                    format!("--type: unknown voxel type `{t}`; use uint8, int8, uint16, int16, uint32, int32, float32 or float64")
                })?;
                let endian = match &self.endian {
                    Some(e) => volume::parse_endian(e)
                        .with_context(|| format!("--endian: expected little or big, got `{e}`"))?,
                    None if ty.size() == 1 => Endian::Little,
                    None => bail!(
                        "--endian: a {}-byte voxel type needs --endian little or big",
                        ty.size()
                    ),
                };
                let mut spec = RawSpec::new(dims, ty, endian);
                spec.header_bytes = self.header_bytes;
                if let Some(s) = o.spacing {
                    spec.spacing = s;
                }
                o.raw = Some(spec);
            }
            (None, None) => {}
            _ => {
                bail!("raw volumes need both --dims and --type (and --endian for multi-byte types)")
            }
        }
        Ok(o)
    }

    /// Opens the volume.
    ///
    /// # Errors
    /// Reader errors (which name the file and field).
    pub fn open(&self) -> Result<Volume> {
        let o = self.options()?;
        Ok(volume::open(&self.volume, &o)?)
    }
}

pub(crate) fn gpu_context(cli: &Cli) -> Result<Context> {
    let ctx = Context::new(&GpuOptions {
        validation: cli.validation,
        device_index: match cli.device_choice()? {
            DeviceChoice::Gpu(i) => i,
            DeviceChoice::Cpu => None,
        },
    })?;
    log::info!("GPU: {}", ctx.info().summary());
    Ok(ctx)
}

/// Reports validation messages at the end of a GPU command.
pub(crate) fn finish_gpu(ctx: &Context) -> Result<()> {
    if ctx.validation_enabled() && ctx.validation().total() > 0 {
        bail!(
            "{} Vulkan validation message(s) (run with -v to see them): {}",
            ctx.validation().total(),
            ctx.validation()
                .messages()
                .first()
                .cloned()
                .unwrap_or_default()
        );
    }
    Ok(())
}

fn cmd_devices() -> Result<()> {
    let devs = gpu::list_devices()?;
    if devs.is_empty() {
        bail!("the Vulkan loader reports no device; install Mesa's lavapipe: apt-get install mesa-vulkan-drivers");
    }
    let chosen = devs
        .iter()
        .max_by_key(|d| (d.kind, std::cmp::Reverse(d.index)))
        .map(|d| d.index);
    for d in &devs {
        let mark = if Some(d.index) == chosen { "*" } else { " " };
        println!("{mark} {}", d.summary());
    }
    println!("(* = chosen by default; override with --device N or VOXMIX_DEVICE=N)");
    Ok(())
}

fn cmd_info(a: &InfoArgs) -> Result<()> {
    let o = a.vol.options()?;
    let h = volume::probe(&a.vol.volume, &o)?;
    let vol = volume::open(&a.vol.volume, &o)?;
    let (lo, hi) = vol.value_range();
    let n = vol.len() as u64;
    // What voxmix will hold: the voxels, per-voxel features (2 × f32) for voxel EM, the
    // unorm16×2 feature image for rendering.
    let features_bytes = 8 * n;
    let image_bytes = 4 * n;
    if a.json {
        let j = serde_json::json!({
            "file": a.vol.volume.display().to_string(),
            "format": h.format.name(),
            "dims": vol.dims,
            "spacing": vol.spacing,
            "voxel_type": vol.data.voxel_type().name(),
            "stored_type": h.stored_type.name(),
            "endian": h.endian.name(),
            "encoding": h.encoding.name(),
            "value_range": [lo, hi],
            "voxels": n,
            "memory": {"voxels": h.memory_bytes(), "features": features_bytes, "feature_image": image_bytes},
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
        return Ok(());
    }
    let text = h.to_string();
    print!("{text}");
    if !text.ends_with('\n') {
        println!();
    }
    println!("range:    [{lo}, {hi}]");
    println!(
        "needs:    voxels {} + per-voxel features {} (voxel EM) + feature image {} (rendering)",
        volume::human_bytes(h.memory_bytes()),
        volume::human_bytes(features_bytes),
        volume::human_bytes(image_bytes)
    );
    Ok(())
}

pub fn volume_histogram(
    cli: &Cli,
    vol: &Volume,
    bins: [usize; 2],
    cpu: bool,
) -> Result<(Histogram2D, Normalization, f64)> {
    let t = Instant::now();
    if cpu {
        let f = features::compute_features_f64(vol, None, None)?;
        let h = f.histogram(bins);
        return Ok((h, f.norm, t.elapsed().as_secs_f64()));
    }
    let ctx = gpu_context(cli)?;
    let opts = features::gpu::FeatureOptions {
        bins: Some(bins),
        image: None,
        ..Default::default()
    };
    let g = features::gpu::compute_features_gpu(&ctx, vol, &opts)?;
    let norm = g.norm;
    let hist = g.histogram.clone();
    log::info!(
        "GPU feature passes: {:.2} ms over {} slab(s)",
        g.timings.total_ms(),
        g.slabs
    );
    g.destroy(&ctx);
    finish_gpu(&ctx)?;
    let h = hist.context("GPU histogram missing")?;
    Ok((h, norm, t.elapsed().as_secs_f64()))
}

fn cmd_histogram(cli: &Cli, a: &HistogramArgs) -> Result<()> {
    let bins = parse_bins(&a.bins)?;
    let vol = a.vol.open()?;
    let cpu = a.cpu || cli.device_choice()? == DeviceChoice::Cpu;
    let (h, norm, secs) = volume_histogram(cli, &vol, bins, cpu)?;
    let name = a
        .vol
        .volume
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let ellipses = match &a.model {
        Some(m) => model_ellipses(&crate::gmm::model::Model::load(m)?, &norm),
        None => Vec::new(),
    };
    let pic = crate::plot::histogram_picture(&h, &norm, &name, &ellipses);
    write_png(&pic, &a.output)?;
    if let Some(j) = &a.json {
        let doc = serde_json::json!({"normalization": norm, "histogram": h});
        crate::util::write_atomic(j, serde_json::to_string(&doc)?.as_bytes())
            .with_context(|| format!("writing {}", j.display()))?;
    }
    println!(
        "{}: {} voxels, value [{}, {}], max |grad| {:.4} per unit length, {}x{} bins, {:.3} s -> {}",
        name,
        vol.len(),
        norm.vmin,
        norm.vmax,
        norm.gmax,
        bins[0],
        bins[1],
        secs,
        a.output.display()
    );
    Ok(())
}

/// Ellipses of a model's components, for the histogram picture. Warns when the model's
/// normalization differs from the histogram's (the ellipses would then be misplaced).
pub fn model_ellipses(
    m: &crate::gmm::model::Model,
    norm: &Normalization,
) -> Vec<crate::plot::Ellipse> {
    let fs = &m.feature_space;
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1e-12);
    if !(close(fs.value_range[0], norm.vmin)
        && close(fs.value_range[1], norm.vmax)
        && close(fs.gradient_max, norm.gmax))
    {
        log::warn!(
            "the model's feature space (value range {:?}, gradient max {}) differs from this volume's ([{}, {}], {}): ellipses are drawn in the model's normalized coordinates",
            fs.value_range, fs.gradient_max, norm.vmin, norm.vmax, norm.gmax
        );
    }
    m.components
        .iter()
        .filter(|c| c.visible)
        .map(|c| crate::plot::Ellipse {
            mean: c.mean,
            cov: [c.covariance[0][0], c.covariance[0][1], c.covariance[1][1]],
            color: c.color,
            label: c.name.clone(),
        })
        .collect()
}

pub(crate) fn write_png(c: &crate::plot::Canvas, path: &Path) -> Result<()> {
    c.save_png(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// Runs the command line; returns the process exit code.
pub fn main() -> i32 {
    // `voxmix render --session S.json` takes the volume from the session.
    let cmd = <Cli as clap::CommandFactory>::command().mut_subcommand("render", |c| {
        c.mut_arg("volume", |a| {
            a.required(false)
                .required_unless_present("session")
                .default_value("-")
        })
    });
    let cli = match <Cli as clap::FromArgMatches>::from_arg_matches(&cmd.get_matches()) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    let level = match cli.verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let _ = env_logger::Builder::from_env(env_logger::Env::default().default_filter_or(level))
        .format_timestamp(None)
        .try_init();
    // Reject a malformed --device before any work, whatever the subcommand.
    if let Err(e) = cli.device_choice() {
        eprintln!("voxmix: error: {}", one_line(&e));
        return 1;
    }
    let r = match &cli.command {
        Command::Devices => cmd_devices(),
        Command::Info(a) => cmd_info(a),
        Command::Histogram(a) => cmd_histogram(&cli, a),
        Command::Fit(a) => crate::cli_fit::cmd_fit(&cli, a),
        Command::Render(a) => crate::cli_fit::cmd_render(&cli, a),
        Command::Edit(a) => cmd_edit(a),
        Command::Bench(crate::bench::BenchCommand::Em(a)) => crate::bench::bench_em(&cli, a),
        Command::Bench(crate::bench::BenchCommand::Render(a)) => {
            crate::bench::bench_render(&cli, a)
        }
        Command::Series(a) => crate::cli_series::cmd_series(&cli, a),
        Command::View(a) => crate::cli_view::cmd_view(&cli, a),
    };
    match r {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("voxmix: error: {}", one_line(&e));
            1
        }
    }
}

/// The error chain on one line, without repeating causes that a message already quotes.
fn one_line(e: &anyhow::Error) -> String {
    let mut msg = String::new();
    for part in e.chain() {
        let p = part.to_string();
        if msg.contains(&p) {
            continue;
        }
        if !msg.is_empty() {
            msg.push_str(": ");
        }
        msg.push_str(&p);
    }
    msg.replace('\n', " ")
}
