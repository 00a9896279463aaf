//! Fitting a volume end to end, shared by the commands, the benchmarks and the time-series
//! code: compute a volume's features and histogram on the chosen device, fit a model by
//! greedy EM on the voxels or on the histogram, and report the exact per-voxel
//! log-likelihood.
//!
//! How it works: [`prepare`] runs the feature kernels (GPU) or their f64 twin (CPU) and keeps
//! the per-voxel features on the host (and on the GPU for voxel EM). [`fit`] wraps the data in
//! the matching [`EmData`] — `PointData`/`GroupedData` on the CPU, [`GpuEm`] on the GPU, where
//! every EM iteration's E-step and reductions run in `glsl/gmm/estep.comp` — runs greedy EM (or
//! adds components to a given model), then evaluates the exact mean log p(x) over all voxels
//! (on the GPU when there is one), which is what the model file records (`docs/model.md`).

use std::borrow::Cow;
use std::ops::ControlFlow;
use std::time::Instant;

use crate::features::gpu::{compute_features_gpu, slab_layers, FeatureOptions, GpuFeatures};
use crate::features::gpu::{stream_features_gpu, stream_features_gpu_layers};
use crate::features::stream::{
    cpu_slab_layers, cpu_slabs, gpu_opts, keep_valid, read_slab, stream_histogram,
    stream_histogram_reduced, to_f32, CpuSlab, Local, Reduce, StreamOptions, Streamed, Timed,
    SPLIT_LAYERS,
};
use crate::features::{
    compute_features_f64, find_atoms, Atom, FeatureError, Features64, Histogram2D, Normalization,
};
use crate::gmm::gpu::{GpuEm, GpuEmData, PassComponent, MAX_GPU_COMPONENTS};
use crate::gmm::model::{FeatureSpace, FitInfo, Model};
use crate::gmm::{
    add_components, greedy_em, EmData, EmValidParams, GmmError, GreedyResult, GreedyTarget,
    GroupedData, Mixture, PointData, Progress,
};
use crate::gpu::Buffer;
use crate::gpu::{Context, Format, GpuError};
use crate::volume::{MemorySource, SlabSource, Volume};

/// Errors of fitting a volume.
#[derive(Debug, thiserror::Error)]
pub enum FittingError {
    /// Feature computation failed.
    #[error(transparent)]
    Features(#[from] FeatureError),
    /// Fitting failed.
    #[error(transparent)]
    Gmm(#[from] GmmError),
    /// GPU failure.
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
}

/// Result alias.
pub type Result<T, E = FittingError> = std::result::Result<T, E>;

/// Which data EM runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Every voxel's feature vector.
    Voxels,
    /// Histogram bins as groups with exact within-bin moments (grouped EM).
    Histogram,
}

impl Method {
    /// Name in model files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Voxels => "voxels",
            Self::Histogram => "histogram",
        }
    }
}

/// Features of one volume, ready for fitting and rendering.
pub struct Prepared<'c> {
    /// The normalization.
    pub norm: Normalization,
    /// The histogram.
    pub hist: Histogram2D,
    /// Per-voxel features on the host (value', gradient').
    pub host: Vec<[f32; 2]>,
    /// GPU-resident features (GPU path only).
    pub gpu: Option<GpuFeatures>,
    /// The context the GPU features live on.
    pub ctx: Option<&'c Context>,
    /// Seconds spent.
    pub seconds: f64,
    /// GPU milliseconds of the feature passes.
    pub gpu_ms: f64,
    /// Voxels per feature slab on the GPU (the chunks voxel EM streams when the features
    /// stay on the host); 0 on the CPU.
    pub chunk_voxels: usize,
    /// Which voxels are valid (x fastest); `None` when all are. Missing voxels hold (0, 0) in
    /// `host` and take no part in the histogram, the atoms, the fit or the log-likelihood.
    pub valid: Option<Vec<bool>>,
    /// The valid voxels' features, compacted, on the GPU (GPU path with missing voxels only):
    /// voxel EM and the GPU log-likelihood run on these.
    pub gpu_valid: Option<GpuFeatures>,
}

impl Prepared<'_> {
    /// Takes the GPU features out (e.g. to build a render scene); `None` on the CPU path.
    pub fn take_gpu(&mut self) -> Option<GpuFeatures> {
        self.gpu.take()
    }
    /// Number of missing voxels (NaN/Inf or outside the mask).
    pub fn masked(&self) -> usize {
        self.valid
            .as_ref()
            .map_or(0, |m| m.iter().filter(|&&ok| !ok).count())
    }
    /// Number of voxels the fit uses.
    pub fn used(&self) -> usize {
        self.host.len() - self.masked()
    }
    /// The features of the valid voxels, in voxel order: what fits and log-likelihoods use.
    pub fn points(&self) -> Cow<'_, [[f32; 2]]> {
        match &self.valid {
            None => Cow::Borrowed(&self.host),
            Some(m) => Cow::Owned(
                self.host
                    .iter()
                    .zip(m)
                    .filter(|(_, &ok)| ok)
                    .map(|(x, _)| *x)
                    .collect(),
            ),
        }
    }
    /// The GPU features voxel EM runs on: the compacted valid ones when voxels are missing.
    pub fn em_features(&self) -> Option<&GpuFeatures> {
        if self.valid.is_some() {
            self.gpu_valid.as_ref()
        } else {
            self.gpu.as_ref()
        }
    }
}

/// What [`prepare`] should produce.
#[derive(Clone, Debug)]
pub struct PrepareOptions {
    /// Histogram bins.
    pub bins: [usize; 2],
    /// Also build the sampled feature image (rendering).
    pub image: Option<Format>,
    /// Shared normalization (time series): value range and gradient max.
    pub value_range: Option<(f64, f64)>,
    /// Shared gradient normalization.
    pub gradient_max: Option<f64>,
}

impl Default for PrepareOptions {
    fn default() -> Self {
        Self {
            bins: [256, 256],
            image: None,
            value_range: None,
            gradient_max: None,
        }
    }
}

/// Computes features and histogram on the GPU (`ctx`) or with the f64 reference (`None`).
///
/// # Errors
/// Feature and GPU errors.
pub fn prepare<'c>(
    ctx: Option<&'c Context>,
    vol: &Volume,
    o: &PrepareOptions,
) -> Result<Prepared<'c>> {
    let t = Instant::now();
    match ctx {
        Some(c) => {
            let fo = FeatureOptions {
                bins: Some(o.bins),
                image: o.image,
                keep_features: true,
                value_range: o.value_range,
                gradient_max: o.gradient_max,
                ..Default::default()
            };
            let chunk_voxels = slab_layers(c, vol.dims, &fo)? * vol.dims[0] * vol.dims[1];
            let g = match compute_features_gpu(c, vol, &fo) {
                Ok(g) => g,
                // Features beyond the device: computed slab by slab and kept on the host only;
                // voxel EM then streams them through the device every iteration.
                Err(FeatureError::TooLarge(_)) if o.image.is_none() => {
                    let (lo, hi) = crate::features::value_range(vol, o.value_range)?;
                    let mut host: Vec<[f32; 2]> = Vec::with_capacity(vol.len());
                    // Every voxel, missing ones as (0, 0), like the in-core host copy.
                    let mut keep =
                        |ctx: &Context, b: &Buffer, _first: u64, n: u64, _v: Option<&[bool]>| {
                            host.extend(read_slab(ctx, b, n)?);
                            Ok(())
                        };
                    let g = stream_features_gpu(
                        c,
                        &mut MemorySource(vol),
                        &FeatureOptions {
                            keep_features: false,
                            ..fo
                        },
                        lo,
                        hi,
                        Some(&mut keep),
                    )?;
                    let gpu_ms = g.timings.total_ms();
                    return Ok(Prepared {
                        norm: g.norm,
                        hist: g.histogram.unwrap_or_else(|| Histogram2D::new(o.bins)),
                        host,
                        gpu: None,
                        ctx: Some(c),
                        seconds: t.elapsed().as_secs_f64(),
                        gpu_ms,
                        chunk_voxels,
                        // Voxel EM streams the compacted valid points (`points`).
                        valid: vol.validity(),
                        gpu_valid: None,
                    });
                }
                Err(e) => return Err(e.into()),
            };
            let host = g.read_features(c)?;
            let hist = g
                .histogram
                .clone()
                .unwrap_or_else(|| Histogram2D::new(o.bins));
            let gpu_ms = g.timings.total_ms();
            let valid = vol.validity();
            let mut p = Prepared {
                norm: g.norm,
                hist,
                host,
                gpu: Some(g),
                ctx: Some(c),
                seconds: t.elapsed().as_secs_f64(),
                gpu_ms,
                chunk_voxels,
                valid,
                gpu_valid: None,
            };
            if p.valid.is_some() {
                let pts = p.points();
                let g = GpuFeatures::from_points(c, vol, p.norm, &pts)?;
                drop(pts);
                p.gpu_valid = Some(g);
            }
            p.seconds = t.elapsed().as_secs_f64();
            Ok(p)
        }
        None => {
            let f = compute_features_f64(vol, o.value_range, o.gradient_max)?;
            let hist = f.fixed_histogram(o.bins);
            let host: Vec<[f32; 2]> = f.data.iter().map(|x| [x[0] as f32, x[1] as f32]).collect();
            Ok(Prepared {
                norm: f.norm,
                hist,
                host,
                gpu: None,
                ctx: None,
                seconds: t.elapsed().as_secs_f64(),
                gpu_ms: 0.0,
                chunk_voxels: 0,
                valid: f.valid,
                gpu_valid: None,
            })
        }
    }
}

/// [`Prepared`] features of a space computed elsewhere in f64 (a two-variable space,
/// [`crate::features::pair`]) on a grid of `spacing` named `source`: the histogram in the
/// exact fixed point of the GPU kernel, the host copy rounded once to float32 and, on the
/// GPU, the valid voxels' features uploaded for voxel EM and the log-likelihood.
///
/// # Errors
/// GPU failures; no valid voxel.
pub fn prepare_from_features<'c>(
    ctx: Option<&'c Context>,
    f: Features64,
    spacing: [f64; 3],
    source: &str,
    bins: [usize; 2],
) -> Result<Prepared<'c>> {
    let t = Instant::now();
    let hist = f.fixed_histogram(bins);
    let host: Vec<[f32; 2]> = f.data.iter().map(|x| [x[0] as f32, x[1] as f32]).collect();
    let mut p = Prepared {
        norm: f.norm,
        hist,
        host,
        gpu: None,
        ctx,
        seconds: 0.0,
        gpu_ms: 0.0,
        chunk_voxels: 0,
        valid: f.valid,
        gpu_valid: None,
    };
    if let Some(c) = ctx {
        p.chunk_voxels = SPLIT_LAYERS * f.dims[0] * f.dims[1];
        match GpuFeatures::from_points_on(c, (f.dims, spacing, source), p.norm, &p.points()) {
            Ok(g) if p.valid.is_some() => p.gpu_valid = Some(g),
            Ok(g) => p.gpu = Some(g),
            // Beyond the device: voxel EM and the log-likelihood stream the host copy through
            // it in chunks of `chunk_voxels` (as `prepare` does for features too large).
            Err(FeatureError::Gpu(GpuError::Alloc { .. } | GpuError::Limit { .. })) => {}
            Err(e) => return Err(e.into()),
        }
    }
    p.seconds = t.elapsed().as_secs_f64();
    Ok(p)
}

/// Share of the voxels an exact feature vector must hold to become an [`Atom`] of grouped EM.
/// Background spikes of 8-bit volumes hold far more; a smaller spike matters less, since a
/// component collapsing onto a share f gains about f·½ ln(bin variance / reg_covar) nats per
/// voxel.
pub const ATOM_MIN_SHARE: f64 = 1e-3;

/// The atoms of grouped EM on `prep`'s histogram: [`find_atoms`] over the valid voxels'
/// features at the histogram's bins, each holding at least [`ATOM_MIN_SHARE`] of the valid
/// voxels (two passes over the voxels).
pub fn atoms(prep: &Prepared<'_>) -> Vec<Atom> {
    let pts = prep.points();
    find_atoms(&pts, prep.hist.bins, ATOM_MIN_SHARE * pts.len() as f64)
}

/// How to fit.
#[derive(Clone, Debug)]
pub struct FitSpec {
    /// Data EM runs on.
    pub method: Method,
    /// How many components.
    pub target: GreedyTarget,
    /// EM parameters.
    pub params: EmValidParams,
    /// Start from this model and add this many components (multi-round greedy EM).
    pub add_to: Option<(Model, usize)>,
    /// Workgroups of the GPU EM pass.
    pub workgroups: u32,
    /// Histogram fits only: greedy EM on the histogram merged 2×2 down to
    /// [`crate::gmm::coarse::COARSE_MIN_BINS`] bins a side, then EM at each finer level up to full resolution
    /// ([`crate::gmm::coarse::coarse_to_fine_greedy`]).
    pub coarse_to_fine: bool,
}

/// A fitted model and how it went.
pub struct FitOutcome {
    /// The model file contents.
    pub model: Model,
    /// The greedy run.
    pub greedy: GreedyResult,
    /// Exact mean log p(x) over all voxels.
    pub exact_loglik: f64,
    /// Wall seconds of the fit (features excluded).
    pub seconds: f64,
    /// GPU milliseconds of the EM passes (0 on the CPU).
    pub gpu_ms: f64,
    /// EM passes on the GPU.
    pub gpu_passes: u64,
    /// Where the time went (the caller adds `read` and the features of an in-core prepare).
    pub times: FitTimes,
}

/// Wall seconds of a fit's parts; `fit.seconds` of the model file is their sum, the
/// command's end-to-end time, with the parts in `fit.seconds_parts` (docs/model.md).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct FitTimes {
    /// Reading the volume (a load, or the reads of every streamed pass).
    pub read: f64,
    /// Normalization and features (value range, gradient maximum).
    pub features: f64,
    /// Histogram with per-bin moments.
    pub histogram: f64,
    /// Atoms of grouped EM.
    pub atoms: f64,
    /// Greedy EM.
    pub em: f64,
    /// Exact log-likelihood.
    pub loglik: f64,
}

impl FitTimes {
    /// The end-to-end seconds.
    pub fn total(&self) -> f64 {
        self.read + self.features + self.histogram + self.atoms + self.em + self.loglik
    }
    /// One-line summary, e.g. `read 1.20 s, features 0.31 s, …`.
    pub fn summary(&self) -> String {
        format!(
            "read {:.2} s, features {:.2} s, histogram {:.2} s, atoms {:.2} s, EM {:.2} s, log-likelihood {:.2} s",
            self.read, self.features, self.histogram, self.atoms, self.em, self.loglik
        )
    }
}

/// Exact mean log p(x) over the valid voxels: one GPU pass when there are GPU features, else
/// the f64 CPU sum. The resident features are dispatched in pieces of [`SPLIT_LAYERS`]
/// layers (`GpuEmData::from_features`), the slabs of the streamed pass (`stream_loglik`),
/// so the two agree bit for bit on volumes without missing voxels.
///
/// # Errors
/// GPU and data errors.
pub fn exact_loglik(prep: &Prepared<'_>, mix: &Mixture) -> Result<(f64, f64)> {
    if let (Some(ctx), true) = (prep.ctx, mix.k() <= MAX_GPU_COMPONENTS) {
        // The host copy only when the features stay on the host.
        let pts = if prep.em_features().is_none() {
            prep.points()
        } else {
            Cow::Borrowed(&[][..])
        };
        let data = match prep.em_features() {
            Some(g) => Some(GpuEmData::from_features(ctx, g, 256)?),
            None if prep.chunk_voxels > 0 && prep.used() > 0 => Some(GpuEmData::from_host_points(
                ctx,
                &pts,
                prep.chunk_voxels,
                resident_budget(ctx),
                256,
            )?),
            None => None,
        };
        if let Some(mut d) = data {
            let r = d.pass(&PassComponent::from_mixture(mix));
            let ms = d.timings.total_ms();
            let total = d.total_weight();
            let st = r?;
            return Ok((st.loglik / total, ms));
        }
    }
    Ok((
        crate::gmm::exact_loglik_per_voxel(&prep.points(), mix)?,
        0.0,
    ))
}

/// Device bytes voxel EM keeps resident when it streams host features: half the device
/// heap, the rest left to the streamed chunk, the partials and other users.
pub fn resident_budget(ctx: &Context) -> u64 {
    ctx.info().device_local_heap / 2
}

fn run_greedy(
    data: &mut dyn EmData,
    spec: &FitSpec,
    coarse: Option<(&[Histogram2D], &[Atom])>,
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<GreedyResult> {
    Ok(match (&spec.add_to, coarse) {
        (Some((m, n)), _) => add_components(data, m.mixture()?, *n, &spec.params, progress)?,
        (None, Some((levels, atoms))) => crate::gmm::coarse::coarse_to_fine_greedy(
            data,
            levels,
            atoms,
            spec.target,
            &spec.params,
            progress,
        )?,
        (None, None) => greedy_em(data, spec.target, &spec.params, progress)?,
    })
}

/// Fits a model to prepared features (see the module docs).
///
/// # Errors
/// Fitting and GPU errors.
pub fn fit(
    prep: &Prepared<'_>,
    spec: &FitSpec,
    axes: [&str; 2],
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<FitOutcome> {
    // Atoms split out of their bins on either device: the GPU grouped pass reads exactly the
    // groups of its CPU twin.
    let ta = Instant::now();
    let split = if spec.method == Method::Histogram {
        atoms(prep)
    } else {
        Vec::new()
    };
    let atoms_seconds = ta.elapsed().as_secs_f64();
    let points = if spec.method == Method::Voxels {
        prep.points()
    } else {
        Cow::Borrowed(&[][..])
    };
    let data = FitData {
        hist: &prep.hist,
        norm: prep.norm,
        ctx: prep.ctx,
        host: &points,
        gpu: prep.em_features(),
        atoms: split,
        chunk_voxels: prep.chunk_voxels,
        used: prep.used() as u64,
        masked: prep.masked() as u64,
    };
    let mut ll = |mix: &Mixture| exact_loglik(prep, mix);
    let mut out = fit_core(&data, spec, axes, progress, &mut ll)?;
    out.times.atoms = atoms_seconds;
    out.times.features = prep.seconds;
    Ok(out)
}

/// A histogram fit on streamed passes ([`prepare_streamed`]): greedy EM on the histogram and
/// its atoms, then one more streamed pass over `src` for the exact log-likelihood. Memory is
/// that of the histogram, whatever the volume size.
///
/// # Errors
/// Voxel EM asked (it needs per-voxel features: use [`prepare`]), fitting, read and GPU
/// errors.
pub fn fit_streamed(
    ctx: Option<&Context>,
    st: &Streamed,
    src: &mut dyn SlabSource,
    o: &StreamOptions,
    spec: &FitSpec,
    axes: [&str; 2],
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<FitOutcome> {
    fit_streamed_reduced(ctx, st, src, o, spec, axes, progress, &Local, &mut |_| {
        Ok(())
    })
}

/// [`fit_streamed`] for the process that fits in a distributed run: EM runs here on the
/// whole volume's histogram (`st`, from [`prepare_streamed_reduced`]); `announce` hands each
/// mixture whose exact log-likelihood is needed to the other processes before this one
/// streams its own layers for it and `r` sums the parts.
///
/// # Errors
/// As [`fit_streamed`]; failed exchanges.
#[allow(clippy::too_many_arguments)]
pub fn fit_streamed_reduced(
    ctx: Option<&Context>,
    st: &Streamed,
    src: &mut dyn SlabSource,
    o: &StreamOptions,
    spec: &FitSpec,
    axes: [&str; 2],
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
    r: &dyn Reduce,
    announce: &mut dyn FnMut(&Mixture) -> std::result::Result<(), FeatureError>,
) -> Result<FitOutcome> {
    if spec.method != Method::Histogram {
        return Err(FittingError::Gmm(GmmError::InvalidData(
            "a streamed fit runs on the histogram; voxel EM needs per-voxel features (fitting::prepare)".into(),
        )));
    }
    let data = FitData {
        hist: &st.hist,
        norm: st.norm,
        ctx,
        host: &[],
        gpu: None,
        atoms: st.atoms.clone(),
        chunk_voxels: 0,
        used: st.voxels,
        masked: (src.len() as u64).saturating_sub(st.voxels),
    };
    let mut read = 0.0;
    let mut ll = |mix: &Mixture| {
        announce(mix)?;
        let (l, secs, ms) = stream_loglik_reduced(ctx, src, &st.norm, mix, o, r)?;
        read += secs;
        Ok((l, ms))
    };
    let mut out = fit_core(&data, spec, axes, progress, &mut ll)?;
    let t = &st.times;
    out.times.read = t.read + read;
    out.times.loglik = (out.times.loglik - read).max(0.0);
    out.times.features = t.features;
    out.times.histogram = t.histogram;
    out.times.atoms = t.atoms;
    out.gpu_ms += t.gpu_ms;
    Ok(out)
}

/// The streamed normalization, histogram and atoms of `src` (`features::stream`), with the
/// bins and shared normalization of `o`.
///
/// # Errors
/// Read, feature and GPU errors.
pub fn prepare_streamed(
    ctx: Option<&Context>,
    src: &mut dyn SlabSource,
    o: &StreamOptions,
) -> Result<Streamed> {
    Ok(stream_histogram(ctx, src, o)?)
}

/// [`prepare_streamed`] over the layers `r` owns, combined across processes
/// (`features::stream::stream_histogram_reduced`).
///
/// # Errors
/// Read, feature, GPU and exchange errors.
pub fn prepare_streamed_reduced(
    ctx: Option<&Context>,
    src: &mut dyn SlabSource,
    o: &StreamOptions,
    r: &dyn Reduce,
) -> Result<Streamed> {
    Ok(stream_histogram_reduced(ctx, src, o, r)?)
}

/// What [`fit_core`] fits on.
struct FitData<'p, 'c> {
    hist: &'p Histogram2D,
    norm: Normalization,
    ctx: Option<&'c Context>,
    /// Per-voxel features on the host (voxel EM; empty for histogram-only data).
    host: &'p [[f32; 2]],
    /// Device-resident features (voxel EM in core on the GPU).
    gpu: Option<&'p GpuFeatures>,
    atoms: Vec<Atom>,
    /// Voxels the fit and the log-likelihood use, and missing voxels left out.
    used: u64,
    masked: u64,
    /// Voxels per streamed chunk of voxel EM from host features.
    chunk_voxels: usize,
}

fn fit_core(
    d: &FitData<'_, '_>,
    spec: &FitSpec,
    axes: [&str; 2],
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
    loglik: &mut dyn FnMut(&Mixture) -> Result<(f64, f64)>,
) -> Result<FitOutcome> {
    let t = Instant::now();
    let (greedy, gpu_ms, gpu_passes) = run_on(d, spec, progress)?;
    finish_core(d, spec, axes, greedy, (gpu_ms, gpu_passes), t, loglik)
}

/// Voxel or histogram EM on data built elsewhere (a distributed run wraps each process's
/// voxels, `dist::em::DistData`): greedy EM on `data`, then `loglik` for the exact
/// log-likelihood, with `hist` and `norm` for the model's feature space and fit record.
///
/// # Errors
/// Fitting errors and those of `loglik`.
#[allow(clippy::too_many_arguments)]
pub fn fit_on_data(
    data: &mut dyn EmData,
    hist: &Histogram2D,
    norm: Normalization,
    ctx: Option<&Context>,
    (used, masked): (u64, u64),
    spec: &FitSpec,
    axes: [&str; 2],
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
    loglik: &mut dyn FnMut(&Mixture) -> Result<(f64, f64)>,
) -> Result<FitOutcome> {
    let d = FitData {
        hist,
        norm,
        ctx,
        host: &[],
        gpu: None,
        atoms: Vec::new(),
        used,
        masked,
        chunk_voxels: 0,
    };
    let t = Instant::now();
    let greedy = run_greedy(data, spec, None, progress)?;
    finish_core(&d, spec, axes, greedy, (0.0, 0), t, loglik)
}

/// Greedy EM on the data `d` describes: returns the result, GPU milliseconds and passes.
fn run_on(
    d: &FitData<'_, '_>,
    spec: &FitSpec,
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<(GreedyResult, f64, u64)> {
    let levels = if spec.coarse_to_fine && spec.method == Method::Histogram {
        crate::gmm::coarse::coarse_levels(d.hist)
    } else {
        Vec::new()
    };
    let split = &d.atoms;
    let atoms = &split[..];
    let coarse = (!levels.is_empty()).then_some((&levels[..], atoms));
    if spec.method == Method::Voxels && d.host.is_empty() {
        return Err(FittingError::Gmm(GmmError::InvalidData(
            "voxel EM needs per-voxel features".into(),
        )));
    }
    let (greedy, gpu_ms, gpu_passes) = match (spec.method, d.ctx, d.gpu) {
        (Method::Voxels, Some(ctx), Some(g)) => {
            let gd = GpuEmData::from_features(ctx, g, spec.workgroups)?;
            let mut em = GpuEm::new(gd, PointData::new(d.host, None)?);
            let r = run_greedy(&mut em, spec, coarse, progress);
            let (ms, n) = (em.gpu.timings.total_ms(), em.gpu.passes);
            (r?, ms, n)
        }
        (Method::Voxels, Some(ctx), None) => {
            let gd = GpuEmData::from_host_points(
                ctx,
                d.host,
                d.chunk_voxels,
                resident_budget(ctx),
                spec.workgroups,
            )?;
            let mut em = GpuEm::new(gd, PointData::new(d.host, None)?);
            let r = run_greedy(&mut em, spec, coarse, progress);
            let (ms, n) = (em.gpu.timings.total_ms(), em.gpu.passes);
            (r?, ms, n)
        }
        (Method::Histogram, Some(ctx), _) => {
            let twin = GroupedData::from_histogram_atoms(d.hist, atoms)?;
            let gd = GpuEmData::from_groups(ctx, twin.groups(), spec.workgroups)?;
            let mut em = GpuEm::new(gd, twin);
            let r = run_greedy(&mut em, spec, coarse, progress);
            let (ms, n) = (em.gpu.timings.total_ms(), em.gpu.passes);
            (r?, ms, n)
        }
        (Method::Voxels, _, _) => (
            run_greedy(&mut PointData::new(d.host, None)?, spec, None, progress)?,
            0.0,
            0,
        ),
        (Method::Histogram, _, _) => (
            run_greedy(
                &mut GroupedData::from_histogram_atoms(d.hist, atoms)?,
                spec,
                coarse,
                progress,
            )?,
            0.0,
            0,
        ),
    };
    Ok((greedy, gpu_ms, gpu_passes))
}

fn finish_core(
    d: &FitData<'_, '_>,
    spec: &FitSpec,
    axes: [&str; 2],
    greedy: GreedyResult,
    (gpu_ms, gpu_passes): (f64, u64),
    t: Instant,
    loglik: &mut dyn FnMut(&Mixture) -> Result<(f64, f64)>,
) -> Result<FitOutcome> {
    let split = &d.atoms;
    let fit_seconds = t.elapsed().as_secs_f64();
    let mix = &greedy.fit.mixture;
    let tl = Instant::now();
    let (exact, ll_ms) = loglik(mix)?;
    let ll_seconds = tl.elapsed().as_secs_f64();
    let prep = d;
    let mut extra = serde_json::Map::new();
    extra.insert("bins".into(), serde_json::json!(prep.hist.bins));
    if spec.method == Method::Histogram {
        extra.insert("atoms".into(), serde_json::json!(split.len()));
    }
    extra.insert("reg_covar".into(), serde_json::json!(greedy.fit.reg_covar));
    extra.insert("tol".into(), serde_json::json!(spec.params.tol()));
    extra.insert("max_iter".into(), serde_json::json!(spec.params.max_iter()));
    extra.insert(
        "device".into(),
        serde_json::json!(prep
            .ctx
            .map(|c| c.info().name.clone())
            .unwrap_or_else(|| "cpu (f64)".into())),
    );
    extra.insert(
        "objective_per_voxel".into(),
        serde_json::json!(greedy.fit.mean_loglik),
    );
    if spec.method == Method::Histogram {
        extra.insert(
            "lower_bound_per_voxel".into(),
            serde_json::json!(greedy.fit.mean_loglik),
        );
    }
    extra.insert(
        "greedy_path".into(),
        serde_json::json!(greedy
            .path
            .iter()
            .map(|s| serde_json::json!({"k": s.k, "mean_loglik": s.mean_loglik, "bic": s.bic, "iterations": s.iterations,
                "converged": s.converged, "inserted": format!("{:?}", s.inserted)}))
            .collect::<Vec<_>>()),
    );
    if !greedy.fit.events.is_empty() {
        extra.insert(
            "events".into(),
            serde_json::json!(greedy
                .fit
                .events
                .iter()
                .map(|e| format!("{e:?}"))
                .collect::<Vec<_>>()),
        );
    }
    if !greedy.fit.collapsed.is_empty() {
        extra.insert(
            "collapsed_components".into(),
            serde_json::json!(greedy.fit.collapsed),
        );
    }
    if let Some(s) = &greedy.stopped_early {
        extra.insert("stopped_early".into(), serde_json::json!(s));
    }
    extra.insert("gpu_ms".into(), serde_json::json!(gpu_ms + ll_ms));
    let info = FitInfo {
        method: if spec.add_to.is_some() {
            "greedy-em (multi-round)".into()
        } else {
            "greedy-em".into()
        },
        data: spec.method.name().into(),
        iterations: greedy.fit.total_iterations as u64,
        converged: greedy.fit.converged,
        log_likelihood_per_voxel: exact,
        // The caller sets the end-to-end time once it knows the read and feature times.
        seconds: fit_seconds + ll_seconds,
        voxels_used: Some(d.used),
        voxels_masked: Some(d.masked),
        extra,
    };
    let fs = FeatureSpace::of(axes, &prep.norm);
    let mut model = Model::from_mixture(mix, fs, Some(info));
    // Keep the user's colours, opacities, names and visibility of the components a
    // multi-round fit started from.
    if let Some((m0, _)) = &spec.add_to {
        for (c, c0) in model.components.iter_mut().zip(&m0.components) {
            c.name.clone_from(&c0.name);
            c.color = c0.color;
            c.opacity = c0.opacity;
            c.visible = c0.visible;
        }
        let mut used: std::collections::HashSet<String> = model
            .components
            .iter()
            .take(m0.components.len())
            .map(|c| c.name.clone())
            .collect();
        let mut next = 0usize;
        for c in model.components.iter_mut().skip(m0.components.len()) {
            while used.contains(&format!("c{next}")) {
                next += 1;
            }
            c.name = format!("c{next}");
            used.insert(c.name.clone());
        }
    }
    Ok(FitOutcome {
        model,
        greedy,
        exact_loglik: exact,
        seconds: fit_seconds,
        gpu_ms: gpu_ms + ll_ms,
        gpu_passes,
        times: FitTimes {
            em: fit_seconds,
            loglik: ll_seconds,
            ..Default::default()
        },
    })
}

/// The exact mean log p(x) of `mix` over the valid voxels of `src`, features normalized by
/// `norm`, in one streamed pass (see `features::stream`). Returns (mean, read seconds, GPU ms).
///
/// # Errors
/// Read errors, a mixture the device cannot evaluate, GPU failures.
pub fn stream_loglik(
    ctx: Option<&Context>,
    src: &mut dyn SlabSource,
    norm: &Normalization,
    mix: &Mixture,
    o: &StreamOptions,
) -> Result<(f64, f64, f64), FeatureError> {
    stream_loglik_reduced(ctx, src, norm, mix, o, &Local)
}

/// [`stream_loglik`] over the layers `r` owns, the sums combined across processes by `r`
/// (`features::stream::Reduce`): every process returns the whole volume's mean.
///
/// # Errors
/// As [`stream_loglik`]; failed exchanges.
pub fn stream_loglik_reduced(
    ctx: Option<&Context>,
    src: &mut dyn SlabSource,
    norm: &Normalization,
    mix: &Mixture,
    o: &StreamOptions,
    r: &dyn Reduce,
) -> Result<(f64, f64, f64), FeatureError> {
    let own = r.layers(src.dims()[2]);
    let ctx = ctx.filter(|_| !o.host_passes);
    let (sum, n, read, ms) = stream_loglik_parts(ctx, src, norm, mix, o, own)?;
    let mut v = [sum, n];
    r.sum_f64(&mut v)?;
    Ok((v[0] / v[1], read, ms))
}

/// The GPU options of a log-likelihood pass: slabs of [`SPLIT_LAYERS`] layers at most, so
/// that the per-slab f32 partial sums of the E-step kernel are the same whether one process
/// streams the whole volume or several stream slabs cut on multiples of that many layers
/// (`dist::own_layers`); the f64 sums of those partials then agree to rounding.
fn loglik_opts(o: &StreamOptions, norm: &Normalization, dims: [usize; 3]) -> FeatureOptions {
    let mut g = gpu_opts(o, None, Some(norm.gmax));
    let cap = 8 * (SPLIT_LAYERS * dims[0] * dims[1]) as u64;
    g.max_slab_bytes = Some(g.max_slab_bytes.map_or(cap, |m| m.min(cap)));
    g
}

/// The sum of log p(x) over the valid voxels of layers `own` (`None`: all) and their number,
/// with the read seconds and GPU milliseconds.
fn stream_loglik_parts(
    ctx: Option<&Context>,
    src: &mut dyn SlabSource,
    norm: &Normalization,
    mix: &Mixture,
    o: &StreamOptions,
    own: Option<(usize, usize)>,
) -> Result<(f64, f64, f64, f64), FeatureError> {
    let mut src = Timed {
        inner: src,
        seconds: 0.0,
    };
    let dims = src.dims();
    let nz = dims[2];
    let gmm = |e: crate::gmm::GmmError| FeatureError::TooLarge(e.to_string());
    match ctx {
        Some(c) if mix.k() <= MAX_GPU_COMPONENTS => {
            let mut em = GpuEmData::external(c, 256)?;
            let mut sums = em.begin_external(&PassComponent::from_mixture(mix))?;
            // A slab with missing voxels goes through a compacted copy of its valid ones.
            let mut compact: Option<Buffer> = None;
            let mut add = |ctx: &Context, b: &Buffer, _first: u64, n: u64, v: Option<&[bool]>| {
                match v {
                    None => em.accumulate_chunk(b, n, &mut sums)?,
                    Some(_) => {
                        let pts = keep_valid(read_slab(ctx, b, n)?, v);
                        if pts.is_empty() {
                            return Ok(());
                        }
                        let bytes = 8 * pts.len() as u64;
                        let mut buf = match compact.take() {
                            Some(c) if c.size() >= bytes => c,
                            _ => ctx.create_buffer(
                                crate::gpu::BufferDesc::gpu_only(8 * n),
                                "log-likelihood: valid voxels of a slab",
                            )?,
                        };
                        ctx.write_buffer(&mut buf, 0, bytemuck::cast_slice(&pts))?;
                        em.accumulate_chunk(&buf, pts.len() as u64, &mut sums)?;
                        compact = Some(buf);
                    }
                }
                Ok(())
            };
            let g = stream_features_gpu_layers(
                c,
                &mut src,
                &loglik_opts(o, norm, dims),
                norm.vmin,
                norm.vmax,
                own,
                Some(&mut add),
            )?;
            let total = em.total_weight();
            let st = em.end_external(&sums);
            let ms = g.timings.total_ms() + em.timings.total_ms();
            Ok((st.loglik, total, src.seconds, ms))
        }
        Some(c) => {
            // Beyond the GPU pass's components: the f64 CPU sum over the GPU's features.
            let (mut sum, mut n) = (0.0, 0u64);
            let mut add = |ctx: &Context, b: &Buffer, _first: u64, k: u64, v: Option<&[bool]>| {
                let pts = keep_valid(read_slab(ctx, b, k)?, v);
                if pts.is_empty() {
                    return Ok(());
                }
                let k = pts.len() as u64;
                sum += PointData::new(&pts, None)
                    .map_err(gmm)?
                    .set_fixed(mix)
                    .map_err(gmm)?
                    * pts.len() as f64;
                n += k;
                Ok(())
            };
            let g = stream_features_gpu_layers(
                c,
                &mut src,
                &loglik_opts(o, norm, dims),
                norm.vmin,
                norm.vmax,
                own,
                Some(&mut add),
            )?;
            Ok((sum, n as f64, src.seconds, g.timings.total_ms()))
        }
        None => {
            let layers = cpu_slab_layers(dims, o.slab_layers);
            let (mut sum, mut n) = (0.0, 0u64);
            cpu_slabs(
                &mut src,
                layers,
                own.unwrap_or((0, nz)),
                |s, v, bz0, z0, z1| {
                    let pts = to_f32(
                        &CpuSlab {
                            s,
                            valid: v,
                            bz0,
                            nz,
                        }
                        .features(z0, z1, norm),
                    );
                    if !pts.is_empty() {
                        sum += PointData::new(&pts, None)
                            .map_err(gmm)?
                            .set_fixed(mix)
                            .map_err(gmm)?
                            * pts.len() as f64;
                        n += pts.len() as u64;
                    }
                    Ok(())
                },
            )?;
            Ok((sum, n as f64, src.seconds, 0.0))
        }
    }
}
