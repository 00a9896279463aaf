//! `voxmix view`: the interactive explorer's window and frame loop (winit 0.30
//! `ApplicationHandler`), and `voxmix render --session` (a saved session rendered headless).
//!
//! Each redraw: (1) if the document (model or camera or settings) changed since the shown
//! image, or the shown image is a preview and the user stopped, ray-cast it at the resolution
//! the progressive scheduler picks ([`voxmix::view::schedule`]) and upload it as the view
//! texture; (2) run the egui pass ([`Explorer::ui`]), with scripted events injected;
//! (3) apply egui's texture delta, draw, present (FIFO). Between redraws the loop sleeps
//! (`ControlFlow::Wait`, or `WaitUntil` for the next scripted event or the end of a wheel
//! hold): an idle explorer uses no CPU. `--screenshot` writes the window once the script is
//! done and the view is refined, then exits.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};
use clap::Args;
use winit::application::ApplicationHandler;
use winit::event::WindowEvent;
use winit::event_loop::{ActiveEventLoop, ControlFlow, EventLoop};
use winit::raw_window_handle::{HasDisplayHandle, HasWindowHandle};
use winit::window::{Window, WindowId};

use crate::app::args::{parse_bins, AxisArgs, VolumeArgs, YAxis};
use crate::app::common::{finish_gpu, gpu_context, DeviceChoice, Global};
use crate::app::fit::{fit_default, fit_default_prepared};
use voxmix::fitting::{self, PrepareOptions};
use voxmix::gmm::model::Model;
use voxmix::gpu::egui::{window_allocator, EguiPainter};
use voxmix::gpu::present::{required_extensions, Presenter};
use voxmix::gpu::{Context, Format, GpuError};
use voxmix::render::gpu::{spread_order, RenderSettings, BLOCK_ROWS};
use voxmix::render::image::FloatImage;
use voxmix::render::job::RenderJob;
use voxmix::view::schedule::{
    band_blocks, needs_refine, next_downscale, scaled_size, LastFrame, BAND_BUDGET_MS,
    DEFAULT_BUDGET_MS,
};
use voxmix::view::script::{Button, Event as ScriptEvent, Script, Target};
use voxmix::view::session::Session;
use voxmix::view::ui::{Explorer, FitRequest, ViewImage};

/// `voxmix view`.
#[derive(Args, Debug)]
pub struct ViewArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    #[command(flatten)]
    pub axes: AxisArgs,
    /// The model whose ETFs the explorer starts from.
    #[arg(long, value_name = "MODEL.json", conflicts_with = "k")]
    pub model: Option<PathBuf>,
    /// Without --model: fit this many components first (histogram greedy EM; default: up to
    /// 8, chosen by BIC).
    #[arg(short = 'k', long = "components", value_name = "K")]
    pub k: Option<usize>,
    /// The session file: opened if it exists (else the explorer starts from the volume and
    /// model), and where Ctrl+S saves.
    #[arg(long, value_name = "S.json")]
    pub session: Option<PathBuf>,
    /// Write the window's content to this PNG once the view has refined (after --script),
    /// then exit.
    #[arg(long, value_name = "OUT.png")]
    pub screenshot: Option<PathBuf>,
    /// Replay timed input events from this file (format "voxmix-script").
    #[arg(long, value_name = "EVENTS.json")]
    pub script: Option<PathBuf>,
    /// Write one JSON line per frame (times, resolution, input-to-screen latency).
    #[arg(long, value_name = "FILE")]
    pub trace: Option<PathBuf>,
    /// Window size in pixels: W,H (or WxH).
    #[arg(long, default_value = "1280x800", value_name = "WxH")]
    pub window: String,
    /// Draw the 3D view as an egui texture instead of copying it into the framebuffer under
    /// egui's frame (what devices without transfers to the swapchain get).
    #[arg(long)]
    pub view_in_egui: bool,
    /// Histogram bins: B or BXxBY.
    #[arg(long, default_value = "256")]
    pub bins: String,
    /// Explore a time series: the steps' files (a pattern with `*`, as `voxmix series fit`
    /// takes), with the step models of --models.
    #[arg(long, value_name = "GLOB", requires = "models_dir", conflicts_with_all = ["model", "k"])]
    pub series: Option<PathBuf>,
    /// With --series: the folder `voxmix series fit` wrote (index.json + step_NNN.json).
    #[arg(long = "models", value_name = "DIR", requires = "series")]
    pub models_dir: Option<PathBuf>,
    /// With --series: how edits made on one step travel to the others.
    #[arg(long, value_enum, default_value = "coherent")]
    pub propagate: crate::app::series::render::PropagateArg,
}

/// The framebuffer's clear colour: the panels' fill of egui's current theme (gamma-encoded,
/// as the UNORM framebuffer stores egui's colours). The panels themselves are transparent
/// ([`transparent_panels`]), so a software rasterizer does not shade and blend their area
/// every frame.
fn panel_clear(ctx: &egui::Context) -> [f32; 4] {
    let fill = match ctx.theme() {
        egui::Theme::Dark => egui::Visuals::dark().panel_fill,
        egui::Theme::Light => egui::Visuals::light().panel_fill,
    };
    fill.to_normalized_gamma_f32()
}

/// Makes egui's panels transparent in both themes (their fill is the clear colour).
fn transparent_panels(ctx: &egui::Context) {
    ctx.all_styles_mut(|s| s.visuals.panel_fill = egui::Color32::TRANSPARENT);
}

/// A time series in the window: its files, the shared normalization, and the loaded steps.
struct SeriesData<'c> {
    series: voxmix::series::Series,
    /// (vmin, vmax, gmax) of the series' models.
    norm: (f64, f64, f64),
    bins: [usize; 2],
    /// Series step number per position.
    steps: Vec<usize>,
    /// Loaded steps other than the shown one (position, job, histogram), least recently
    /// shown first; their feature images stay within `budget` bytes.
    cache: Vec<(usize, RenderJob<'c>, voxmix::features::Histogram2D)>,
    budget: u64,
}

impl<'c> SeriesData<'c> {
    /// The feature image and histogram of the step at `pos`, from the cache or computed.
    fn take(
        &mut self,
        ctx: &'c Context,
        pos: usize,
    ) -> Result<(RenderJob<'c>, voxmix::features::Histogram2D)> {
        if let Some(i) = self.cache.iter().position(|c| c.0 == pos) {
            let (_, job, hist) = self.cache.remove(i);
            return Ok((job, hist));
        }
        series_step_scene(ctx, &self.series, self.steps[pos], self.norm, self.bins)
    }

    /// Keeps a step's data for later, dropping the least recently shown beyond the budget.
    fn keep(&mut self, pos: usize, job: RenderJob<'c>, hist: voxmix::features::Histogram2D) {
        self.cache.push((pos, job, hist));
        let bytes = |c: &[(usize, RenderJob<'c>, voxmix::features::Histogram2D)]| {
            c.iter().map(|e| e.1.scene.image_bytes()).sum::<u64>()
        };
        while !self.cache.is_empty() && bytes(&self.cache) > self.budget {
            self.cache.remove(0);
        }
    }
}

/// One step of a value × gradient series as the explorer shows it: the histogram of `bins`
/// in the series' shared normalization and the render job.
fn series_step_scene<'c>(
    ctx: &'c Context,
    series: &voxmix::series::Series,
    step: usize,
    norm: (f64, f64, f64),
    bins: [usize; 2],
) -> Result<(RenderJob<'c>, voxmix::features::Histogram2D)> {
    let vol = series.load(step)?;
    let (job, hist, _) = value_gradient_scene(ctx, &vol, norm, bins)?;
    Ok((job, hist))
}

/// A value × gradient volume as the explorer shows it, in the normalization `norm` (vmin,
/// vmax, gmax): the render job, the histogram of `bins` and the normalization it is drawn in.
/// The per-voxel features are not kept (the window does not need them).
fn value_gradient_scene<'c>(
    ctx: &'c Context,
    vol: &voxmix::volume::Volume,
    norm: (f64, f64, f64),
    bins: [usize; 2],
) -> Result<(
    RenderJob<'c>,
    voxmix::features::Histogram2D,
    voxmix::features::Normalization,
)> {
    let mut prep = fitting::prepare(
        Some(ctx),
        vol,
        &PrepareOptions {
            bins,
            image: None,
            value_range: Some((norm.0, norm.1)),
            gradient_max: Some(norm.2),
        },
    )?;
    let hist = std::mem::replace(&mut prep.hist, voxmix::features::Histogram2D::new([1, 1]));
    let n = prep.norm;
    drop(prep);
    let job = RenderJob::new(ctx, vol, Format::Rg16Unorm, Some(norm))?;
    Ok((job, hist, n))
}

fn parse_size(s: &str) -> Result<[u32; 2]> {
    let v: Vec<u32> = s
        .split(['x', 'X', ','])
        .map(|p| p.trim().parse::<u32>())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow::anyhow!("--window: expected WxH like 1280x800, got `{s}`"))?;
    match v.as_slice() {
        [w, h] if *w >= 64 && *h >= 64 && *w <= 16384 && *h <= 16384 => Ok([*w, *h]),
        _ => bail!("--window: expected WxH with both in 64..=16384, got `{s}`"),
    }
}

/// A frame's visibility per histogram bin in the `--trace` log: the bins' total (the image's
/// mean opacity), how many bins show anything, and the ten most visible bins as
/// [bin x, bin y, value], most visible first.
fn bin_summary(v: &[f64], bins: [usize; 2]) -> serde_json::Value {
    let mut order: Vec<usize> = (0..v.len()).filter(|&i| v[i] > 0.0).collect();
    order.sort_by(|&a, &b| v[b].total_cmp(&v[a]).then(a.cmp(&b)));
    let bx = bins[0].max(1);
    let top: Vec<serde_json::Value> = order
        .iter()
        .take(10)
        .map(|&i| serde_json::json!([i % bx, i / bx, v[i]]))
        .collect();
    serde_json::json!({
        "total": v.iter().sum::<f64>(), "bins": bins, "lit": order.len(), "top": top,
    })
}

/// One clear line for the failures a window can meet.
fn gpu_line(e: GpuError) -> anyhow::Error {
    match e {
        GpuError::Vk {
            result: ash::vk::Result::ERROR_DEVICE_LOST,
            call,
        } => anyhow::anyhow!("the Vulkan device was lost during `{call}`; the driver crashed or reset: restart voxmix view"),
        GpuError::Vk {
            result: ash::vk::Result::ERROR_SURFACE_LOST_KHR,
            call,
        } => anyhow::anyhow!("the window's Vulkan surface was lost during `{call}` (display server gone?)"),
        other => other.into(),
    }
}

/// `voxmix render --session S.json -o OUT.png`: the session's model, camera and settings,
/// rendered exactly as the explorer's refined view.
///
/// # Errors
/// A damaged session, a volume that does not match it, GPU failures.
pub(crate) fn render_session(cli: &Global, session: &Path, output: &Path) -> Result<()> {
    let s = Session::load(session)?;
    let ctx = gpu_context(cli)?;
    let etfs = voxmix::tf::etfs_from_model(&s.model)?;
    let vargs = VolumeArgs {
        volume: s.volume.clone(),
        ..Default::default()
    };
    let mut job = match (&s.series, s.step) {
        // A time-series session: its step of the series, in the models' normalization.
        (Some(_), Some(step)) => {
            let series = voxmix::series::Series::open(&s.volume, &vargs.options()?)
                .with_context(|| format!("opening the session's series {}", s.volume.display()))?;
            let fs = &s.model.feature_space;
            let norm = (fs.value_range[0], fs.value_range[1], fs.gradient_max);
            series_step_scene(&ctx, &series, step, norm, [1, 1])?.0
        }
        (Some(_), None) => bail!(
            "{}: a time-series session without `step`; save it again from the explorer",
            session.display()
        ),
        // The explorer's own scene of the session's volume and model (its feature space
        // from the model's axes); NaN/Inf voxels are left out, as under the `--invalid
        // mask` default.
        (None, _) => {
            explore_scene(
                &ctx,
                &vargs,
                &AxisArgs::default(),
                Some(s.model.clone()),
                None,
                [1, 1],
            )
            .with_context(|| format!("opening the session's volume {}", s.volume.display()))?
            .3
        }
    };
    let st = s.render.settings(s.camera.clone());
    let res = job.renderer.render(&ctx, &job.scene, &etfs, &st);
    let (px, stats) = res?;
    let mut img = FloatImage::new(st.camera.width, st.camera.height, [0.0; 4]);
    img.rgba = px;
    img.write_png(output, false)
        .with_context(|| format!("writing {}", output.display()))?;
    println!(
        "{}: session {} ({} ETFs, {} edits) {}x{}, {:.1} ms GPU -> {}",
        s.volume.display(),
        session.display(),
        stats.etfs,
        s.edits.edits.len(),
        st.camera.width,
        st.camera.height,
        stats.timings.total_ms(),
        output.display()
    );
    finish_gpu(&ctx)
}

/// A refinement under way: the full-resolution frame of `model` and `settings`, cast in
/// bands of rows over window frames (`view::schedule`).
struct Refine {
    model: Model,
    settings: RenderSettings,
    /// The frame so far: the refined rows, the preview's pixels between them.
    pixels: Vec<[f32; 4]>,
    /// The frame's blocks of rows in the order they are cast.
    order: Vec<u32>,
    /// Blocks of `order` cast so far.
    next: usize,
    /// Blocks the next band casts.
    per_band: u32,
    started: Instant,
    render_ms: f64,
    gpu_ms: f64,
    bands: u32,
    /// The bands' visibility shares, weighted by their rows.
    visibility: Option<Vec<f64>>,
    /// The bands' visibility per histogram bin, weighted by their rows.
    bin_visibility: Option<Vec<f64>>,
}

/// A preview's pixels, size and divisor.
struct Preview {
    pixels: Vec<[f32; 4]>,
    size: [u32; 2],
    downscale: u32,
}

/// The full-resolution start of a refinement: the preview's pixels (each covering d × d),
/// or transparent black without a preview of this view.
fn upscaled_preview(preview: Option<&Preview>, size: [u32; 2]) -> Vec<[f32; 4]> {
    let [w, h] = size;
    match preview {
        Some(Preview {
            pixels: px,
            size: ps,
            downscale: d,
        }) if *ps == scaled_size(size, *d) => {
            let mut out = Vec::with_capacity((w * h) as usize);
            for y in 0..h {
                let row = (y / d) * ps[0];
                out.extend((0..w).map(|x| px[(row + x / d) as usize]));
            }
            out
        }
        _ => vec![[0.0; 4]; (w * h) as usize],
    }
}

/// What the shown image was rendered from.
#[derive(Clone, Debug, PartialEq)]
struct Shown {
    model: Model,
    settings: RenderSettings,
    downscale: u32,
}

/// Scripted events being replayed.
struct Player {
    events: Vec<ScriptEvent>,
    next: usize,
    start: Option<Instant>,
    pointer: egui::Pos2,
    modifiers: egui::Modifiers,
    key_up: Option<(egui::Key, egui::Modifiers)>,
}

impl Player {
    fn done(&self) -> bool {
        self.next >= self.events.len() && self.key_up.is_none()
    }
}

struct App<'c> {
    ctx: &'c Arc<Context>,
    job: Option<RenderJob<'c>>,
    explorer: Explorer,
    size: [u32; 2],
    title: String,
    window: Option<Arc<Window>>,
    egui_ctx: egui::Context,
    egui_state: Option<egui_winit::State>,
    allocator: Arc<Mutex<gpu_allocator::vulkan::Allocator>>,
    presenter: Option<Presenter>,
    painter: Option<EguiPainter>,
    view: Option<ViewImage>,
    shown: Option<Shown>,
    /// The refinement under way.
    refine: Option<Refine>,
    /// The last preview (the start of its refinement).
    preview: Option<Preview>,
    view_size: [u32; 2],
    last: Option<LastFrame>,
    player: Option<Player>,
    screenshot: Option<PathBuf>,
    view_in_egui: bool,
    /// The 3D view's corner in the window (physical pixels), from the last UI pass.
    view_origin: [i32; 2],
    frames_since_event: u32,
    recreate: bool,
    error: Option<anyhow::Error>,
    trace: Option<std::io::BufWriter<std::fs::File>>,
    started: Instant,
    /// The earliest input not yet handled by a frame.
    input_at: Option<Instant>,
    /// The earliest input whose document change is not on screen yet.
    pending_input: Option<Instant>,
    wake_at: Option<Instant>,
    last_layout: Option<voxmix::view::script::Layout>,
    stable_layout: u32,
    /// What fits from the window run on (`None`: two-variable spaces, which the window does
    /// not refit).
    fit_source: Option<FitSource>,
    /// A fit asked for, run at the start of the next frame (after this one shows "fitting").
    pending_fit: Option<FitRequest>,
    /// A time series (`--series`).
    series: Option<SeriesData<'c>>,
}

/// The volume (or derived quantity) a value × gradient explorer fits on, and its axis names.
pub(crate) struct FitSource {
    vol: voxmix::volume::Volume,
    axes: [String; 2],
}

/// Runs a fit asked for from the window on `src` (README.md, "Fitting from the window"):
/// histogram greedy EM in the current model's normalization, so the histogram and every
/// other model of the session stay valid. `Components(k)`: k components anew, opacities by the
/// automatic rule; `Add(n)`: n components added to the current model (its edits included),
/// whose components keep their names, colours, opacities and visibility, the new ones get
/// the automatic rule's opacity.
pub(crate) fn fit_in_window(
    ctx: &Context,
    src: &FitSource,
    current: &Model,
    req: FitRequest,
) -> Result<Model> {
    let fs = &current.feature_space;
    let prep = fitting::prepare(
        Some(ctx),
        &src.vol,
        &PrepareOptions {
            value_range: Some((fs.value_range[0], fs.value_range[1])),
            gradient_max: Some(fs.gradient_max),
            ..Default::default()
        },
    )?;
    let axes = [src.axes[0].as_str(), src.axes[1].as_str()];
    let grid = (src.vol.dims, src.vol.spacing);
    Ok(match req {
        FitRequest::Components(k) => fit_default_prepared(
            &prep,
            grid,
            Some(k),
            crate::app::fit::OpacityArg::Auto,
            axes,
        )?,
        FitRequest::Add(n) => {
            let mut spec = crate::app::fit::default_spec(None)?;
            spec.add_to = Some((current.clone(), n));
            let mut m = crate::app::fit::fit_prepared(&prep, &spec, axes)?.model;
            let mut auto = m.clone();
            crate::app::fit::apply_opacity_grid(
                &mut auto,
                &prep.hist,
                grid.0,
                grid.1,
                crate::app::fit::OpacityArg::Auto,
            );
            let kept = current.components.len();
            for (c, a) in m.components.iter_mut().zip(&auto.components).skip(kept) {
                c.opacity = a.opacity;
            }
            m
        }
    })
}

impl App<'_> {
    fn fail(&mut self, event_loop: &ActiveEventLoop, e: anyhow::Error) {
        if self.error.is_none() {
            self.error = Some(e);
        }
        event_loop.exit();
    }

    fn trace(&mut self, line: serde_json::Value) {
        if let Some(t) = self.trace.as_mut() {
            use std::io::Write as _;
            let _ = writeln!(t, "{line}");
        }
    }

    /// Renders the document if the shown image is stale (a preview within the interaction
    /// budget, or the whole frame where it fits that budget) or a preview to refine (one band
    /// of rows per call, `view::schedule`).
    fn render_if_needed(&mut self) -> Result<bool> {
        let interacting = self.explorer.interacting();
        let mut cam = self.explorer.camera.clone();
        cam.width = self.view_size[0].max(1);
        cam.height = self.view_size[1].max(1);
        self.explorer.camera = cam.clone();
        let settings = self.view_settings(cam.clone());
        let model = self.explorer.display_model().clone();
        let stale = self
            .shown
            .as_ref()
            .is_none_or(|s| s.model != model || s.settings != settings);
        if stale {
            // An edit cancels the refinement of what it replaces.
            self.refine = None;
            return self.render_preview(model, settings, interacting);
        }
        let refine = self
            .shown
            .as_ref()
            .is_some_and(|s| needs_refine(s.downscale, interacting));
        // While the panel layout is still changing (the first frames, a resize) a refinement
        // would be thrown away at the next frame: refine once the layout holds.
        if !refine || self.stable_layout == 0 {
            return Ok(false);
        }
        self.refine_band(model, settings)
    }

    /// Keeps a frame's measured visibility (per ETF, per bin) for `model`; returns the bins'
    /// `--trace` summary.
    fn keep_visibility(
        &mut self,
        model: &Model,
        shares: Option<Vec<f64>>,
        bins: Option<Vec<f64>>,
    ) -> Option<serde_json::Value> {
        if let Some(v) = shares {
            self.explorer.visibility = Some((model.clone(), v));
        }
        bins.map(|v| {
            let summary = bin_summary(&v, self.explorer.hist.bins);
            self.explorer.set_bin_visibility(model, v);
            summary
        })
    }

    /// Casts the document at the divisor the interaction budget allows (the whole frame when
    /// it fits) and shows it.
    fn render_preview(
        &mut self,
        model: Model,
        settings: RenderSettings,
        interacting: bool,
    ) -> Result<bool> {
        let downscale = next_downscale(self.last, true, DEFAULT_BUDGET_MS);
        let [w, h] = scaled_size(self.view_size, downscale);
        let mut st = settings.clone();
        st.camera.width = w;
        st.camera.height = h;
        let etfs = voxmix::tf::etfs_from_model(&model)?;
        let Some(job) = self.job.as_mut() else {
            return Ok(false);
        };
        let t = Instant::now();
        let (px, stats) = job
            .renderer
            .render(self.ctx, &job.scene, &etfs, &st)
            .map_err(gpu_line)?;
        let render_ms = t.elapsed().as_secs_f64() * 1e3;
        let bins = self.keep_visibility(&model, stats.visibility, stats.bin_visibility);
        let painter = self.painter.as_mut().context("no painter")?;
        let texture = painter.upload_view(&px, [w, h]).map_err(gpu_line)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        self.view = Some(ViewImage {
            texture,
            size: [w, h],
            downscale,
            refining: None,
        });
        self.last = Some(LastFrame { downscale, ms });
        self.explorer.status.frame_ms = ms;
        self.shown = Some(Shown {
            model,
            settings,
            downscale,
        });
        self.preview = (downscale > 1).then_some(Preview {
            pixels: px,
            size: [w, h],
            downscale,
        });
        let t_ms = self.started.elapsed().as_secs_f64() * 1e3;
        self.trace(serde_json::json!({
            "t_ms": t_ms, "kind": "render", "downscale": downscale, "width": w, "height": h,
            "render_ms": render_ms, "upload_ms": ms - render_ms, "gpu_ms": stats.timings.total_ms(),
            "interacting": interacting, "visibility": self.explorer.visibility.as_ref().filter(|_| st.visibility).map(|v| &v.1),
            "bin_visibility": bins,
        }));
        Ok(true)
    }

    /// Casts the next band of the full-resolution frame (blocks of rows in
    /// `render::gpu::spread_order`, as many as the band budget allows), shows the refined
    /// rows over the preview, and completes the refinement with the last band.
    fn refine_band(&mut self, model: Model, settings: RenderSettings) -> Result<bool> {
        let [w, h] = [settings.camera.width, settings.camera.height];
        if self
            .refine
            .as_ref()
            .is_none_or(|r| r.model != model || r.settings != settings)
        {
            // The first band's cost per block as the preview predicts it.
            let block_ms = self.last.map_or(f64::NAN, |l| {
                voxmix::view::schedule::row_ms(l, h) * f64::from(BLOCK_ROWS)
            });
            let order = spread_order(h.div_ceil(BLOCK_ROWS));
            self.refine = Some(Refine {
                pixels: upscaled_preview(self.preview.as_ref(), [w, h]),
                next: 0,
                per_band: band_blocks(block_ms, BAND_BUDGET_MS, order.len() as u32),
                order,
                started: Instant::now(),
                render_ms: 0.0,
                gpu_ms: 0.0,
                bands: 0,
                visibility: None,
                bin_visibility: None,
                model: model.clone(),
                settings: settings.clone(),
            });
        }
        let etfs = voxmix::tf::etfs_from_model(&model)?;
        let Some(job) = self.job.as_mut() else {
            return Ok(false);
        };
        let r = self.refine.as_mut().expect("set above");
        let end = (r.next + r.per_band as usize).min(r.order.len());
        let mut blocks = r.order[r.next..end].to_vec();
        blocks.sort_unstable();
        let t = Instant::now();
        let (px, stats) = job
            .renderer
            .render_blocks(self.ctx, &job.scene, &etfs, &settings, &blocks)
            .map_err(gpu_line)?;
        let band_ms = t.elapsed().as_secs_f64() * 1e3;
        let rows: Vec<u32> = blocks
            .iter()
            .flat_map(|&b| b * BLOCK_ROWS..((b + 1) * BLOCK_ROWS).min(h))
            .collect();
        let wu = w as usize;
        for (i, &y) in rows.iter().enumerate() {
            let dst = y as usize * wu;
            r.pixels[dst..dst + wu].copy_from_slice(&px[i * wu..(i + 1) * wu]);
        }
        r.render_ms += band_ms;
        r.gpu_ms += stats.timings.total_ms();
        r.bands += 1;
        for (sum, band) in [
            (&mut r.visibility, stats.visibility),
            (&mut r.bin_visibility, stats.bin_visibility),
        ] {
            if let Some(v) = band {
                let acc = sum.get_or_insert_with(|| vec![0.0; v.len()]);
                for (a, x) in acc.iter_mut().zip(v) {
                    *a += x * rows.len() as f64 / f64::from(h);
                }
            }
        }
        let cast = (end - r.next) as u32;
        r.next = end;
        // The next band: as many blocks as the budget allows at the cost per block so far
        // (at most twice as many as this band's, should its blocks have missed costly rows).
        let block_ms = r.render_ms / r.next as f64;
        r.per_band = band_blocks(block_ms, BAND_BUDGET_MS, 2 * cast);
        let done = r.next >= r.order.len();
        let progress = r.next as f32 / r.order.len() as f32;
        // The first band uploads the whole frame (the preview under it), later ones their rows.
        let changed: &[u32] = if r.bands == 1 { &[] } else { &rows };
        let painter = self.painter.as_mut().context("no painter")?;
        let t_up = Instant::now();
        let texture = painter
            .upload_view_rows(&r.pixels, [w, h], changed)
            .map_err(gpu_line)?;
        let upload_ms = t_up.elapsed().as_secs_f64() * 1e3;
        self.view = Some(ViewImage {
            texture,
            size: [w, h],
            downscale: 1,
            refining: (!done).then_some(progress),
        });
        let t_ms = self.started.elapsed().as_secs_f64() * 1e3;
        let mut line = serde_json::json!({
            "t_ms": t_ms, "kind": "render", "downscale": 1, "width": w, "height": h,
            "band_blocks": cast, "render_ms": band_ms, "upload_ms": upload_ms,
            "gpu_ms": stats.timings.total_ms(), "interacting": false,
        });
        if done {
            let r = self.refine.take().expect("refining");
            let wall_ms = r.started.elapsed().as_secs_f64() * 1e3;
            let bins = self.keep_visibility(&model, r.visibility, r.bin_visibility);
            self.last = Some(LastFrame {
                downscale: 1,
                ms: r.render_ms,
            });
            self.explorer.status.frame_ms = r.render_ms;
            self.shown = Some(Shown {
                model,
                settings,
                downscale: 1,
            });
            self.preview = None;
            line["refined"] = serde_json::json!({
                "bands": r.bands, "wall_ms": wall_ms, "render_ms": r.render_ms,
                "gpu_ms": r.gpu_ms,
                "visibility": self.explorer.visibility.as_ref().filter(|_| r.settings.visibility).map(|v| &v.1),
                "bin_visibility": bins,
            });
        }
        self.trace(line);
        Ok(true)
    }

    /// Scripted events due now, as egui events (at most one button or key event per frame,
    /// so egui sees presses and releases in separate passes). Returns the due time of the
    /// earliest event injected.
    fn scripted_events(&mut self, raw: &mut egui::RawInput) -> Result<Option<Instant>> {
        // Scripts start once a refined image of the laid-out window is shown.
        let refined = self
            .view
            .is_some_and(|v| v.downscale == 1 && v.refining.is_none())
            && self.stable_layout >= 3
            && self.shown.as_ref().is_some_and(|s| {
                s.settings.camera.width == self.view_size[0]
                    && s.settings.camera.height == self.view_size[1]
            });
        let Some(p) = self.player.as_mut() else {
            return Ok(None);
        };
        if let Some((key, modifiers)) = p.key_up.take() {
            raw.events.push(egui::Event::Key {
                key,
                physical_key: None,
                pressed: false,
                repeat: false,
                modifiers,
            });
            raw.events.push(egui::Event::ModifiersChanged(p.modifiers));
            return Ok(None);
        }
        if p.start.is_none() {
            if !refined {
                return Ok(None);
            }
            p.start = Some(Instant::now());
        }
        let start = p.start.expect("set above");
        let mut first = None;
        let elapsed = start.elapsed().as_millis() as u64;
        while let Some(e) = p.events.get(p.next) {
            if e.at_ms() > elapsed {
                self.wake_at = Some(start + Duration::from_millis(e.at_ms()));
                break;
            }
            let discrete = !matches!(e, ScriptEvent::Move { .. } | ScriptEvent::Modifiers { .. });
            if discrete && !raw.events.is_empty() {
                // Buttons, wheel and keys open a frame of their own.
                self.wake_at = Some(Instant::now());
                break;
            }
            let e = e.clone();
            let due = start + Duration::from_millis(e.at_ms());
            first = Some(first.map_or(due, |f: Instant| f.min(due)));
            let pressed = matches!(e, ScriptEvent::Press { .. });
            p.next += 1;
            self.frames_since_event = 0;
            match e {
                ScriptEvent::Move {
                    pos,
                    target,
                    offset,
                    ..
                } => {
                    let px = match (pos, target) {
                        (Some(px), _) => px,
                        (None, Some(t)) => {
                            let layout = self
                                .explorer
                                .layout
                                .context("script: no layout yet (window not drawn)")?;
                            let t = Target::parse(&t).map_err(anyhow::Error::msg)?;
                            voxmix::view::script::resolve(
                                &t,
                                offset,
                                &layout,
                                self.explorer.history.model(),
                            )
                            .map_err(anyhow::Error::msg)?
                        }
                        (None, None) => bail!("script: a move needs pos or target"),
                    };
                    let ppp = self.egui_ctx.pixels_per_point();
                    p.pointer = egui::Pos2::new(px[0] as f32 / ppp, px[1] as f32 / ppp);
                    raw.events.push(egui::Event::PointerMoved(p.pointer));
                    continue;
                }
                ScriptEvent::Press { button, .. } | ScriptEvent::Release { button, .. } => {
                    raw.events.push(egui::Event::PointerButton {
                        pos: p.pointer,
                        button: match button {
                            Button::Left => egui::PointerButton::Primary,
                            Button::Middle => egui::PointerButton::Middle,
                            Button::Right => egui::PointerButton::Secondary,
                        },
                        pressed,
                        modifiers: p.modifiers,
                    });
                }
                ScriptEvent::Wheel { delta, .. } => {
                    raw.events.push(egui::Event::MouseWheel {
                        unit: egui::MouseWheelUnit::Line,
                        delta: egui::Vec2::new(delta[0] as f32, delta[1] as f32),
                        phase: egui::TouchPhase::Move,
                        modifiers: p.modifiers,
                    });
                }
                ScriptEvent::Modifiers {
                    ctrl, shift, alt, ..
                } => {
                    p.modifiers = egui::Modifiers {
                        alt,
                        ctrl,
                        shift,
                        mac_cmd: false,
                        command: ctrl,
                    };
                    raw.events.push(egui::Event::ModifiersChanged(p.modifiers));
                    continue;
                }
                ScriptEvent::Key {
                    key,
                    ctrl,
                    shift,
                    alt,
                    ..
                } => {
                    let key = egui::Key::from_name(&key)
                        .with_context(|| format!("script: unknown key {key:?}"))?;
                    let modifiers = egui::Modifiers {
                        alt,
                        ctrl,
                        shift,
                        mac_cmd: false,
                        command: ctrl,
                    };
                    raw.events.push(egui::Event::ModifiersChanged(modifiers));
                    raw.events.push(egui::Event::Key {
                        key,
                        physical_key: None,
                        pressed: true,
                        repeat: false,
                        modifiers,
                    });
                    p.key_up = Some((key, modifiers));
                }
                ScriptEvent::Text { text, .. } => raw.events.push(egui::Event::Text(text)),
            }
            // A button, wheel or key event ends this frame's batch.
            self.wake_at = Some(Instant::now());
            break;
        }
        Ok(first)
    }

    /// One egui pass over the explorer with `raw` input and the current view image.
    fn ui_pass(&mut self, raw: egui::RawInput) -> (egui::FullOutput, voxmix::view::ui::UiOutput) {
        let view = self.view;
        let explorer = &mut self.explorer;
        let mut out = Default::default();
        let full = self.egui_ctx.run_ui(raw, |ui| {
            out = explorer.ui(ui, view);
        });
        self.view_size = out.view_size;
        self.view_origin = out.view_origin;
        (full, out)
    }

    fn redraw(&mut self, event_loop: &ActiveEventLoop) -> Result<()> {
        let Some(window) = self.window.clone() else {
            return Ok(());
        };
        if self.recreate {
            let s = window.inner_size();
            if let Some(p) = self.presenter.as_mut() {
                p.recreate([s.width, s.height]).map_err(gpu_line)?;
            }
            self.recreate = false;
        }
        let Some(extent) = self.presenter.as_ref().and_then(Presenter::extent) else {
            return Ok(()); // minimized
        };
        if let Some(req) = self.pending_fit.take() {
            self.run_fit(req);
        }
        self.step_if_requested();
        let frame_start = Instant::now();
        self.wake_at = None;
        let Some(state) = self.egui_state.as_mut() else {
            return Ok(());
        };
        let mut raw = state.take_egui_input(&window);
        let scripted_at = self.scripted_events(&mut raw)?;
        let input_at = match (self.input_at.take(), scripted_at) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        };
        // The input state a second pass repeats (no events).
        let again = egui::RawInput {
            viewport_id: raw.viewport_id,
            viewports: raw.viewports.clone(),
            screen_rect: raw.screen_rect,
            max_texture_side: raw.max_texture_side,
            time: raw.time,
            focused: raw.focused,
            system_theme: raw.system_theme,
            ..Default::default()
        };
        // The UI pass first, so that the document it produces is rendered and shown in this
        // same frame.
        let (mut full, mut out) = self.ui_pass(raw);
        let ui_ms = frame_start.elapsed().as_secs_f64() * 1e3;
        if self.explorer.layout.is_some() && self.explorer.layout == self.last_layout {
            self.stable_layout = self.stable_layout.saturating_add(1);
        } else {
            self.stable_layout = 0;
            self.last_layout = self.explorer.layout;
        }
        let changed_by_input = self.document_changed();
        let t_render = Instant::now();
        let rendered = self.render_if_needed()?;
        let render_ms = t_render.elapsed().as_secs_f64() * 1e3;
        let mut ui2_ms = 0.0;
        if rendered {
            // The view image changed: lay out again (no new input) so the frame shows it.
            let t = Instant::now();
            let (mut second, out2) = self.ui_pass(again);
            let mut delta = std::mem::take(&mut full.textures_delta);
            delta.append(std::mem::take(&mut second.textures_delta));
            let mut platform = std::mem::take(&mut full.platform_output);
            platform.append(std::mem::take(&mut second.platform_output));
            let save = out.save;
            let quit = out.quit;
            let fit = out.fit;
            full = second;
            full.textures_delta = delta;
            full.platform_output = platform;
            out = out2;
            out.save |= save;
            out.quit |= quit;
            out.fit = out.fit.or(fit);
            ui2_ms = t.elapsed().as_secs_f64() * 1e3;
        }
        if let Some(state) = self.egui_state.as_mut() {
            state.handle_platform_output(&window, std::mem::take(&mut full.platform_output));
        }
        if out.save {
            self.save();
        }
        if let Some(req) = out.fit {
            // Shown as "fitting …" in this frame; run at the start of the next.
            self.pending_fit = Some(req);
            self.explorer.fitting = true;
            self.explorer.status.work = match req {
                FitRequest::Components(k) => format!("fitting k = {k} …"),
                FitRequest::Add(n) => format!("adding {n} component(s) …"),
            };
            window.request_redraw();
        }
        let t_tess = Instant::now();
        let mut delta = std::mem::take(&mut full.textures_delta);
        let primitives = self
            .egui_ctx
            .tessellate(std::mem::take(&mut full.shapes), full.pixels_per_point);
        let tess_ms = t_tess.elapsed().as_secs_f64() * 1e3;
        let ready_for_shot = self.screenshot.is_some()
            && self.player.as_ref().is_none_or(Player::done)
            && self.frames_since_event >= 3
            && self
                .view
                .is_some_and(|v| v.downscale == 1 && v.refining.is_none())
            && !self.explorer.interacting()
            && !rendered
            && !self.document_changed()
            && self
                .explorer
                .series
                .as_ref()
                .is_none_or(|s| s.requested.is_none());
        let ppp = full.pixels_per_point;
        let t_draw = Instant::now();
        let painter = self.painter.as_mut().context("no painter")?;
        let set = painter.set_textures(&mut delta);
        let under = self
            .view
            .and_then(|v| painter.view_copy(self.view_origin, self.view_size, v.downscale));
        let outcome = match set {
            Ok(()) => {
                let presenter = self.presenter.as_mut().context("no presenter")?;
                presenter.frame(
                    panel_clear(&self.egui_ctx),
                    ready_for_shot,
                    under.as_ref(),
                    |cmd, ext| painter.draw(cmd, ext, ppp, &primitives),
                )
            }
            Err(e) => Err(e),
        };
        let freed = painter.free_textures(&mut delta);
        delta.clear();
        let outcome = outcome.map_err(gpu_line)?;
        freed.map_err(gpu_line)?;
        let draw_ms = t_draw.elapsed().as_secs_f64() * 1e3;
        self.recreate |= outcome.recreate;
        self.frames_since_event = self.frames_since_event.saturating_add(1);
        let now = Instant::now();
        let frame_ms = (now - frame_start).as_secs_f64() * 1e3;
        // Input to screen: from the input that changed the document (its arrival, or a
        // scripted event's due time) to the present of the frame that shows its rendering.
        if changed_by_input && input_at.is_some() {
            self.pending_input = self.pending_input.or(input_at);
        }
        let latency = if rendered {
            self.pending_input
                .take()
                .map(|t| (now - t).as_secs_f64() * 1e3)
        } else {
            None
        };
        let t_ms = self.started.elapsed().as_secs_f64() * 1e3;
        self.trace(serde_json::json!({
            "t_ms": t_ms, "kind": "frame", "frame_ms": frame_ms, "rendered": rendered,
            "ui_ms": ui_ms + ui2_ms, "render_ms": render_ms, "tessellate_ms": tess_ms,
            "draw_ms": draw_ms, "extent": [extent[0], extent[1]],
            "wait_ms": outcome.phases.wait_ms, "acquire_ms": outcome.phases.acquire_ms,
            "record_ms": outcome.phases.record_ms, "submit_ms": outcome.phases.submit_ms,
            "present_ms": outcome.phases.present_ms,
            "input_to_screen_ms": latency,
            "downscale": self.view.map(|v| v.downscale),
            "interacting": self.explorer.interacting(),
        }));
        if let Some((w, h, px)) = outcome.screenshot {
            self.write_screenshot(w, h, px)?;
            event_loop.exit();
            return Ok(());
        }
        if out.quit {
            event_loop.exit();
            return Ok(());
        }
        // What wakes the loop next.
        let repaint = full
            .viewport_output
            .get(&egui::ViewportId::ROOT)
            .map(|v| v.repaint_delay)
            .unwrap_or(Duration::MAX);
        let refine_pending = self.shown.as_ref().is_some_and(|s| s.downscale != 1);
        let shot_pending = self.screenshot.is_some();
        if repaint.is_zero()
            || self.document_changed()
            || (refine_pending && !self.explorer.interacting())
            || (shot_pending && self.player.as_ref().is_none_or(Player::done))
            || self.player.as_ref().is_some_and(|p| p.key_up.is_some())
        {
            window.request_redraw();
        }
        let mut wake = self.wake_at;
        if repaint < Duration::from_secs(3600) {
            let w = Instant::now() + repaint;
            wake = Some(wake.map_or(w, |x| x.min(w)));
        }
        if self
            .explorer
            .series
            .as_ref()
            .is_some_and(|s| s.requested.is_some())
        {
            window.request_redraw();
        }
        for left in [
            self.explorer.wheel_hold_left(),
            self.explorer.hover_dwell_left(),
            self.explorer.player_wait(Instant::now()),
        ]
        .into_iter()
        .flatten()
        {
            let w = Instant::now() + left;
            wake = Some(wake.map_or(w, |x| x.min(w)));
        }
        if self.player.as_ref().is_some_and(|p| p.start.is_none()) || self.stable_layout < 3 {
            window.request_redraw();
        }
        event_loop.set_control_flow(match wake {
            Some(t) => ControlFlow::WaitUntil(t),
            None => ControlFlow::Wait,
        });
        Ok(())
    }

    /// Carries out a time-series step change the explorer asked for (slider, keys, player,
    /// an undo across steps): the step's feature image and histogram (cached or computed),
    /// then the explorer's document for it. A failure is a message in the window.
    fn step_if_requested(&mut self) {
        self.explorer.advance_player(Instant::now());
        let Some(req) = self
            .explorer
            .series
            .as_mut()
            .and_then(|s| s.requested.take())
        else {
            return;
        };
        let Some(data) = self.series.as_mut() else {
            return;
        };
        let current = self.explorer.series.as_ref().map_or(0, |s| s.current);
        if req.position == current && self.job.is_some() {
            if req.propagate {
                return;
            }
            let hist = self.explorer.hist.clone();
            self.explorer.show_step(req.position, hist);
            return;
        }
        let t = Instant::now();
        match data.take(self.ctx, req.position) {
            Ok((job, hist)) => {
                if let Some(old) = self.job.take() {
                    data.keep(current, old, self.explorer.hist.clone());
                }
                self.job = Some(job);
                if req.propagate {
                    self.explorer.enter_step(req.position, hist);
                } else {
                    self.explorer.show_step(req.position, hist);
                }
                self.shown = None;
                let ms = t.elapsed().as_secs_f64() * 1e3;
                self.trace(serde_json::json!({
                    "kind": "step", "position": req.position, "load_ms": ms,
                }));
            }
            Err(e) => {
                if let Some(s) = self.explorer.series.as_mut() {
                    s.playing = false;
                }
                self.explorer.message = Some(format!(
                    "step {}: {e:#}",
                    data.steps
                        .get(req.position)
                        .copied()
                        .unwrap_or(req.position)
                ));
            }
        }
    }

    /// Whether the document differs from what the shown image was rendered from.
    fn document_changed(&self) -> bool {
        let Some(s) = &self.shown else {
            return true;
        };
        let mut cam = self.explorer.camera.clone();
        cam.width = self.view_size[0].max(1);
        cam.height = self.view_size[1].max(1);
        s.model != *self.explorer.display_model() || s.settings != self.view_settings(cam)
    }

    /// The renderer's settings for the 3D view (the session's, plus the explorer's
    /// visibility measurement).
    fn view_settings(&self, camera: voxmix::render::camera::Camera) -> RenderSettings {
        let mut s = self.explorer.render.settings(camera);
        s.visibility = self.explorer.measure_visibility;
        let [bx, by] = self.explorer.hist.bins;
        s.bin_visibility = self
            .explorer
            .measure_visibility
            .then(|| [bx, by].map(|b| u32::try_from(b).unwrap_or(u32::MAX)));
        s
    }

    /// Runs a fit asked for from the window and makes it the document's model; a failure is
    /// a message in the window.
    fn run_fit(&mut self, req: FitRequest) {
        self.explorer.fitting = false;
        let Some(src) = &self.fit_source else {
            self.explorer.status.work.clear();
            self.explorer.message = Some(
                "fitting from the window works in value (or derived quantity) × gradient spaces; \
                 fit a two-variable space with `voxmix fit` and open its model"
                    .into(),
            );
            return;
        };
        let t = Instant::now();
        match fit_in_window(self.ctx, src, self.explorer.history.model(), req) {
            Ok(m) => {
                let secs = t.elapsed().as_secs_f64();
                let k = m.components.len();
                let ll = m.fit.as_ref().map(|f| f.log_likelihood_per_voxel);
                self.explorer.replace_fit(&m);
                self.explorer.status.work = format!("fitted k = {k} in {secs:.2} s");
                self.trace(serde_json::json!({
                    "kind": "fit",
                    "request": format!("{req:?}"),
                    "k": k,
                    "log_likelihood_per_voxel": ll,
                    "seconds": secs,
                }));
            }
            Err(e) => {
                self.explorer.status.work.clear();
                self.explorer.message = Some(format!("fit: {e:#}"));
            }
        }
    }

    fn save(&mut self) {
        let Some(path) = self.explorer.session_path.clone() else {
            self.explorer.message =
                Some("no session file: start voxmix view with --session FILE to save".into());
            return;
        };
        match self.explorer.session().save(&path) {
            Ok(()) => {
                self.explorer.status.work = format!("saved {}", path.display());
                log::info!("saved session {}", path.display());
            }
            Err(e) => self.explorer.message = Some(e.to_string()),
        }
    }

    fn write_screenshot(&self, w: u32, h: u32, px: Vec<u8>) -> Result<()> {
        let Some(path) = &self.screenshot else {
            return Ok(());
        };
        let img = image::RgbaImage::from_raw(w, h, px).context("screenshot size")?;
        let rgb = image::DynamicImage::ImageRgba8(img).to_rgb8();
        let mut bytes = Vec::new();
        rgb.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .context("encoding the screenshot")?;
        voxmix::io::write_atomic(path, &bytes)
            .with_context(|| format!("writing {}", path.display()))?;
        let v = self
            .explorer
            .layout
            .map(|l| l.view)
            .unwrap_or(([0.0, 0.0], [0.0, 0.0]));
        let hist = self.explorer.layout.map(|l| l.histogram);
        println!(
            "screenshot {}x{} -> {} (view at {:?} size {:?}, histogram at {:?} histogram size {:?})",
            w,
            h,
            path.display(),
            v.0,
            self.view_size,
            hist.map(|f| f.min).unwrap_or_default(),
            hist.map(|f| f.size).unwrap_or_default()
        );
        Ok(())
    }

    fn create_window(&mut self, event_loop: &ActiveEventLoop) -> Result<()> {
        let attrs = Window::default_attributes()
            .with_title(self.title.clone())
            .with_inner_size(winit::dpi::PhysicalSize::new(self.size[0], self.size[1]));
        let window = Arc::new(
            event_loop
                .create_window(attrs)
                .context("cannot create the window")?,
        );
        let display = window
            .display_handle()
            .map_err(|e| anyhow::anyhow!("display handle: {e}"))?
            .as_raw();
        let handle = window
            .window_handle()
            .map_err(|e| anyhow::anyhow!("window handle: {e}"))?
            .as_raw();
        let s = window.inner_size();
        let presenter = Presenter::new(
            self.ctx.clone(),
            display,
            handle,
            [s.width, s.height],
            self.allocator.clone(),
            !self.view_in_egui,
        )
        .map_err(gpu_line)?;
        println!(
            "view: the 3D view is {}",
            if presenter.copies_under() {
                "copied into the framebuffer under egui's frame"
            } else {
                "drawn by egui"
            }
        );
        let painter = EguiPainter::new(
            self.ctx.clone(),
            self.allocator.clone(),
            presenter.render_pass(),
            presenter.format(),
            presenter.copies_under(),
        )
        .map_err(gpu_line)?;
        let state = egui_winit::State::new(
            self.egui_ctx.clone(),
            egui::ViewportId::ROOT,
            &window,
            Some(window.scale_factor() as f32),
            None,
            Some(self.ctx.info().max_image_dimension_2d as usize),
        );
        self.presenter = Some(presenter);
        self.painter = Some(painter);
        self.egui_state = Some(state);
        window.request_redraw();
        self.window = Some(window);
        Ok(())
    }
}

impl ApplicationHandler for App<'_> {
    fn resumed(&mut self, event_loop: &ActiveEventLoop) {
        if self.window.is_none() {
            if let Err(e) = self.create_window(event_loop) {
                self.fail(event_loop, e);
            }
        }
    }

    fn window_event(&mut self, event_loop: &ActiveEventLoop, _id: WindowId, event: WindowEvent) {
        let Some(window) = self.window.clone() else {
            return;
        };
        if matches!(
            event,
            WindowEvent::CursorMoved { .. }
                | WindowEvent::MouseInput { .. }
                | WindowEvent::MouseWheel { .. }
                | WindowEvent::KeyboardInput { .. }
        ) {
            self.input_at.get_or_insert_with(Instant::now);
        }
        if let Some(state) = self.egui_state.as_mut() {
            let r = state.on_window_event(&window, &event);
            // egui-winit asks for a repaint on RedrawRequested itself; this frame is that
            // repaint, and `redraw` decides whether another follows. Passing it on would redraw
            // forever and keep an idle explorer at full CPU.
            if r.repaint && !matches!(event, WindowEvent::RedrawRequested) {
                window.request_redraw();
            }
        }
        match event {
            WindowEvent::CloseRequested => event_loop.exit(),
            WindowEvent::Resized(_) | WindowEvent::ScaleFactorChanged { .. } => {
                self.recreate = true;
                window.request_redraw();
            }
            WindowEvent::RedrawRequested => {
                if let Err(e) = self.redraw(event_loop) {
                    self.fail(event_loop, e);
                }
            }
            _ => {}
        }
    }

    fn about_to_wait(&mut self, _event_loop: &ActiveEventLoop) {
        if let (Some(w), Some(t)) = (&self.window, self.wake_at) {
            if Instant::now() >= t {
                w.request_redraw();
            }
        }
    }

    fn new_events(&mut self, _event_loop: &ActiveEventLoop, cause: winit::event::StartCause) {
        if matches!(cause, winit::event::StartCause::ResumeTimeReached { .. }) {
            if let Some(w) = &self.window {
                w.request_redraw();
            }
        }
    }
}

fn presenting_context(cli: &Global, exts: &[*const std::ffi::c_char]) -> Result<Context> {
    let ctx = Context::new_presenting(
        &voxmix::gpu::GpuOptions {
            validation: cli.validation,
            device_index: match cli.device_choice()? {
                DeviceChoice::Gpu(i) => i,
                DeviceChoice::Cpu => None,
            },
        },
        exts,
    )
    .map_err(gpu_line)?;
    log::info!("GPU: {}", ctx.info().summary());
    Ok(ctx)
}

/// What [`explore_scene`] returns: the model, the histogram, its normalization, the job, and
/// what fits from the window run on (value or derived quantity × gradient spaces).
pub(crate) type Scene<'c> = (
    Model,
    voxmix::features::Histogram2D,
    voxmix::features::Normalization,
    RenderJob<'c>,
    Option<FitSource>,
);

/// The explorer's scene of a volume: the model (`given`, else fitted now with `k`
/// components on the flags' feature space), the histogram of `bins` bins and the
/// normalization it is drawn in, and the render job. A derived x axis or a two-variable
/// space (docs/features.md#axis-specifications) comes from the flags or the model's axes.
///
/// # Errors
/// Reader, feature, fitting and GPU errors.
pub(crate) fn explore_scene<'c>(
    ctx: &'c Context,
    vargs: &VolumeArgs,
    axes: &AxisArgs,
    given: Option<Model>,
    k: Option<usize>,
    bins: [usize; 2],
) -> Result<Scene<'c>> {
    let model_axes = given.as_ref().map(|m| &m.feature_space.axes);
    let x = axes.resolve(model_axes)?;
    let y = axes.resolve_y(model_axes)?;
    Ok(match &y {
        YAxis::Of(yq) => {
            // A two-variable space (docs/features.md#two-variable-spaces): the pair features
            // formed on the host in the model's normalization, uploaded as the feature image.
            let pair = vargs.open_pair(&x, yq, Some(ctx))?;
            let grid = (pair.x.dims, pair.x.spacing);
            let model = match given {
                Some(m) => m,
                None => {
                    let prep = fitting::prepare_from_features(
                        Some(ctx),
                        pair.features(None)?,
                        grid.1,
                        &pair.x.source,
                        [256, 256],
                    )?;
                    let names = [pair.names[0].as_str(), pair.names[1].as_str()];
                    fit_default_prepared(&prep, grid, k, crate::app::fit::OpacityArg::Auto, names)?
                }
            };
            let f = pair.features(Some(&model.feature_space.normalization()))?;
            let hist = f.fixed_histogram(bins);
            let norm = f.norm;
            let texels = voxmix::features::pair::texels(&f);
            drop(f);
            drop(pair);
            let job = RenderJob::from_texels(ctx, grid.0, grid.1, &texels, Format::Rg16Unorm)?;
            (model, hist, norm, job, None)
        }
        YAxis::Gradient => {
            // A derived x axis (docs/features.md#axis-specifications) explores that axis.
            let (vol, names) = vargs.open_axis(&x, Some(ctx))?;
            let model = match given {
                Some(m) => m,
                None => fit_default(
                    ctx,
                    &vol,
                    k,
                    crate::app::fit::OpacityArg::Auto,
                    [&names[0], &names[1]],
                )?,
            };
            let fs = &model.feature_space;
            let (job, hist, norm) = value_gradient_scene(
                ctx,
                &vol,
                (fs.value_range[0], fs.value_range[1], fs.gradient_max),
                bins,
            )?;
            let axes = [names[0].clone(), names[1].clone()];
            (model, hist, norm, job, Some(FitSource { vol, axes }))
        }
    })
}

/// The volume the explorer opens: the one given, except an OME-Zarr image whose full level
/// does not fit (its volume and features in half the host memory, its features in the
/// device's plan, its view image on the device), which opens at the finest level that fits
/// (the coarsest if none does), with a note for the window saying so. The histogram, an
/// on-the-spot fit and the 3D view are then of that level (docs/formats.md#ome-zarr).
fn explorer_level(ctx: &Context, v: &VolumeArgs) -> Result<(VolumeArgs, Option<String>)> {
    let Some(levels) = voxmix::volume::zarr::levels(&v.volume)? else {
        return Ok((v.clone(), None));
    };
    let opts = v.options()?;
    let vb = voxmix::volume::probe(&v.volume, &opts)?.voxel_type.size() as u64;
    let avail = crate::app::common::available_memory();
    let fits = |dims: [usize; 3]| {
        let n = dims.iter().map(|&d| d as u64).product::<u64>();
        let host = crate::app::fit::voxel_em_host_bytes(n, vb, true);
        avail.is_none_or(|a| host <= a / 2)
            && voxmix::features::gpu::features_fit(ctx, dims)
            && voxmix::features::gpu::image_fits(ctx, dims, Format::Rg16Unorm)
    };
    let Some(first) = levels.first() else {
        return Ok((v.clone(), None));
    };
    if fits(first.dims) {
        return Ok((v.clone(), None));
    }
    let i = levels
        .iter()
        .position(|l| fits(l.dims))
        .unwrap_or(levels.len() - 1);
    let l = &levels[i];
    let size = |d: [usize; 3]| format!("{}×{}×{}", d[0], d[1], d[2]);
    let note = format!(
        "{}: level 0 ({}) does not fit this device for exploring; showing level {i} ({}, spacing {:?}) — its histogram, fit and rendering; `voxmix render` renders level 0",
        v.volume.display(),
        size(first.dims),
        size(l.dims),
        l.spacing
    );
    let mut out = v.clone();
    out.volume = l.path.clone();
    Ok((out, Some(note)))
}

/// The series view of `voxmix view --series PATTERN --models DIR`: the step models (value ×
/// gradient only), the step shown first (a series session's, else the first), and that step's
/// model, histogram, normalization and render job.
#[allow(clippy::type_complexity)]
fn open_series_view<'c>(
    ctx: &'c Context,
    a: &ViewArgs,
    pattern: &Path,
    dir: &Path,
    session: Option<&Session>,
    bins: [usize; 2],
) -> Result<(
    voxmix::view::ui::SeriesView,
    SeriesData<'c>,
    Model,
    voxmix::features::Histogram2D,
    voxmix::features::Normalization,
    RenderJob<'c>,
)> {
    let (norm, steps) = crate::app::series::render::read_models(dir)?;
    let fs = &steps[0].1.feature_space;
    if fs.y_range.is_some() || fs.axes[0] != "value" || fs.axes[1] != "gradient_magnitude" {
        bail!(
            "{}: the models are of a {} × {} space; the window explores value × gradient series (render this one with `voxmix series render`)",
            dir.display(),
            fs.axes[0],
            fs.axes[1]
        );
    }
    let series = voxmix::series::Series::open(pattern, &a.vol.options()?)?;
    for (t, _) in &steps {
        if *t >= series.len() {
            bail!(
                "{}: step {t} is beyond the {} files of {}",
                dir.display(),
                series.len(),
                pattern.display()
            );
        }
    }
    let numbers: Vec<usize> = steps.iter().map(|s| s.0).collect();
    let suggestive: Vec<Model> = steps.into_iter().map(|s| s.1).collect();
    let mut sv = voxmix::view::ui::SeriesView::new(numbers.clone(), suggestive, dir.to_path_buf());
    sv.transfer = match a.propagate {
        crate::app::series::render::PropagateArg::Coherent => {
            voxmix::explore::propagate::Transfer::Coherent
        }
        crate::app::series::render::PropagateArg::Direct => {
            voxmix::explore::propagate::Transfer::Direct
        }
    };
    sv.current = session
        .and_then(|s| s.step)
        .and_then(|t| sv.position_of(t))
        .unwrap_or(0);
    let model = match session {
        Some(s) => s.fitted.clone(),
        None => sv.suggestive[sv.current].clone(),
    };
    let (job, hist) = series_step_scene(ctx, &series, numbers[sv.current], norm, bins)?;
    let normalization = voxmix::features::Normalization {
        vmin: norm.0,
        vmax: norm.1,
        gmax: norm.2,
        y_range: None,
    };
    let data = SeriesData {
        series,
        norm,
        bins,
        steps: numbers,
        cache: Vec::new(),
        budget: ctx.info().device_local_heap / 4,
    };
    Ok((sv, data, model, hist, normalization, job))
}

/// `voxmix view`.
///
/// # Errors
/// A volume, model, session or script that cannot be used; no display; GPU failures;
/// validation messages or leaked allocations at exit (with `--validation`).
pub(crate) fn run(cli: &Global, a: &ViewArgs) -> Result<()> {
    let size = parse_size(&a.window)?;
    let bins = parse_bins(&a.bins)?;
    let script = a
        .script
        .as_deref()
        .map(Script::load)
        .transpose()
        .map_err(anyhow::Error::msg)?;
    let mut message = None;
    let session = match &a.session {
        Some(p) if p.exists() => match Session::load(p) {
            Ok(s) => Some(s),
            Err(e) => {
                let m = format!("{e}; starting from the volume and model instead");
                eprintln!("voxmix: {m}");
                message = Some(m);
                None
            }
        },
        _ => None,
    };
    let event_loop = EventLoop::new().map_err(|e| {
        anyhow::anyhow!(
            "cannot open a window ({e}); set DISPLAY to a running X server or run under xvfb-run"
        )
    })?;
    let display = event_loop
        .display_handle()
        .map_err(|e| anyhow::anyhow!("display handle: {e}"))?
        .as_raw();
    let exts = required_extensions(display)?;
    let ctx = Arc::new(presenting_context(cli, &exts)?);
    // The model: the session's, else given, else fitted now (on the feature space of the
    // flags, or of the given model).
    let given = match (&session, &a.model) {
        (Some(s), _) => Some(s.fitted.clone()),
        (None, Some(m)) => Some(Model::load(m)?),
        (None, None) => None,
    };
    let mut series_data = None;
    let mut series_view = None;
    let (fitted_model, hist, norm, job, fit_source, volume_path) = match (&a.series, &a.models_dir)
    {
        (Some(pattern), Some(dir)) => {
            let (sv, data, model, hist, norm, job) =
                open_series_view(&ctx, a, pattern, dir, session.as_ref(), bins)?;
            series_view = Some(sv);
            series_data = Some(data);
            (model, hist, norm, job, None, pattern.clone())
        }
        _ => {
            let (vol_args, level_note) = explorer_level(&ctx, &a.vol)?;
            if let Some(n) = &level_note {
                eprintln!("voxmix: {n}");
                message = Some(match message {
                    Some(m) => format!("{m}; {n}"),
                    None => n.clone(),
                });
            }
            let (m, h, n, j, f) = explore_scene(&ctx, &vol_args, &a.axes, given, a.k, bins)?;
            (m, h, n, j, f, vol_args.volume.clone())
        }
    };
    let extent = job.scene.extent;
    let mut explorer = Explorer::new(&fitted_model, hist, norm, volume_path, extent);
    if let Some(sv) = series_view {
        explorer.history.step = sv.current;
        explorer.series = Some(sv);
    }
    explorer.session_path = a.session.clone();
    explorer.status.device = ctx.info().name.clone();
    explorer.message = message;
    if let Some(s) = &session {
        if let Err(e) = s
            .check_feature_space(&norm, a.session.as_deref().unwrap_or(Path::new("")))
            .map_err(|e| e.to_string())
            .and_then(|()| explorer.restore(s))
        {
            explorer.message = Some(e);
        }
    }
    let name = a
        .series
        .as_ref()
        .unwrap_or(&a.vol.volume)
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let trace = a
        .trace
        .as_ref()
        .map(|p| {
            std::fs::File::create(p)
                .map(std::io::BufWriter::new)
                .with_context(|| format!("creating {}", p.display()))
        })
        .transpose()?;
    let allocator = window_allocator(&ctx).map_err(gpu_line)?;
    let mut app = App {
        ctx: &ctx,
        job: Some(job),
        explorer,
        size,
        title: format!("voxmix — {name}"),
        window: None,
        egui_ctx: {
            let c = egui::Context::default();
            transparent_panels(&c);
            c
        },
        egui_state: None,
        allocator,
        presenter: None,
        painter: None,
        view: None,
        shown: None,
        refine: None,
        preview: None,
        view_size: [size[0] / 2, size[1] / 2],
        last: None,
        player: script.map(|s| Player {
            events: s.events,
            next: 0,
            start: None,
            pointer: egui::Pos2::ZERO,
            modifiers: egui::Modifiers::NONE,
            key_up: None,
        }),
        screenshot: a.screenshot.clone(),
        view_in_egui: a.view_in_egui,
        view_origin: [0, 0],
        frames_since_event: 0,
        recreate: false,
        error: None,
        trace,
        started: Instant::now(),
        input_at: None,
        pending_input: None,
        wake_at: None,
        last_layout: None,
        stable_layout: 0,
        fit_source,
        pending_fit: None,
        series: series_data,
    };
    event_loop.set_control_flow(ControlFlow::Wait);
    let run = event_loop.run_app(&mut app);
    // Teardown in dependency order: window objects, then the volume's GPU objects.
    app.painter = None;
    app.presenter = None;
    app.egui_state = None;
    app.window = None;
    let window_leaks = app
        .allocator
        .lock()
        .map(|a| a.generate_report().allocations.len())
        .unwrap_or(usize::MAX);
    drop(app.job.take());
    drop(app.series.take());
    if let Some(t) = app.trace.as_mut() {
        use std::io::Write as _;
        let _ = t.flush();
    }
    let error = app.error.take();
    drop(app);
    run.context("the window's event loop failed")?;
    if let Some(e) = error {
        return Err(e);
    }
    let leaks = ctx.live_allocations() + window_leaks;
    let messages = ctx.validation().total();
    if cli.validation {
        println!("voxmix view: {messages} validation message(s), {leaks} leaked allocation(s)");
    }
    if leaks > 0 {
        bail!("{leaks} GPU allocation(s) leaked at exit");
    }
    finish_gpu(&ctx)
}
