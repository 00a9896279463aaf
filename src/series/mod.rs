//! Time series of volumes (docs/series.md): opening a series, its one shared
//! normalization, and individual or incremental classification of its steps.
//!
//! - [`Series`]: an ordered list of steps of equal dims and voxel type — a folder (every
//!   volume file in it, in natural order of the file names: `t2` before `t10`), a glob pattern
//!   (`*` and `?` in the last path component, [`glob_match`]), one 4D NIfTI/NRRD/MetaImage
//!   file or DICOM object, or a folder holding one 4D DICOM series (slices that repeat their
//!   positions over time, docs/formats.md#dicom) and no other volume files. Files are probed when the series is opened (dims and type are checked there, and
//!   an error names the offending step's file) and loaded one step at a time by
//!   [`Series::load`]. A 4D file is decoded once and held in memory as a whole (its format
//!   does not allow reading one step alone cheaply); [`Series::load`] then copies one step.
//! - [`shared_normalization`]: one normalization for all steps (docs/series.md#shared-normalization): vmin/vmax over all
//!   steps, then gmax = max over steps of max|∇value'| computed with that shared range. Two
//!   streaming passes; one step's voxels (plus, on the GPU, its transient feature buffers)
//!   are resident at a time.
//! - [`fit_series`]: per step either an individual greedy fit ([`crate::fitting::fit`]) or
//!   incremental classification ([`crate::gmm::incremental`]) from a start step forward and
//!   backward through an interval, optionally with the individual fits alongside for
//!   comparison. Steps are streamed: a step is loaded, its features prepared with the shared
//!   normalization, fitted, and dropped before the next one is loaded, so at most one step's
//!   voxels and features are resident (the 4D case adds the held file).
//!
//! # Suggested interval boundaries (beyond the paper)
//! With the individual fits at hand, the gap of a step is
//! `individual log-likelihood − incremental log-likelihood` (exact mean ln p(x) per voxel,
//! docs/model.md#log-likelihood). The incremental model is constrained (same components, memory of the previous
//! step), so the gap is ≥ 0 up to fitting noise; a large gap says that the feature space has
//! changed beyond what the tracked components can follow (a feature appeared, split or
//! vanished). Steps whose gap exceeds [`SeriesFitOptions::gap_threshold`] (default
//! [`DEFAULT_GAP_THRESHOLD`] = 0.1 nats/voxel) are listed in [`SeriesFit::boundaries`]:
//! candidates for starting a new time interval (with a fresh fit and component count).

pub mod synth;

use std::borrow::Cow;
use std::cmp::Ordering;
use std::ops::{ControlFlow, Range};
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::features::flow::{FlowQuantity, VectorField};
use crate::features::gpu::{compute_features_gpu, FeatureOptions};
use crate::features::pair::{self, AxisScale};
use crate::features::{compute_features_f64, FeatureError, Normalization};
use crate::fitting::{self, FitSpec, FittingError, Method, PrepareOptions, Prepared};
use crate::gmm::gpu::{GpuEm, GpuEmData};
use crate::gmm::incremental::{self, IncrementalParams, Prior};
use crate::gmm::model::{FeatureSpace, FitInfo, Model};
use crate::gmm::{
    em, EmData, EmValidParams, GmmError, GreedyTarget, GroupedData, Mixture, PointData, Progress,
};
use crate::gpu::Context;
use crate::volume::{self, OpenOptions, Volume, VolumeError, VoxelType};

/// Default threshold of the suggested interval boundaries, nats per voxel.
pub const DEFAULT_GAP_THRESHOLD: f64 = 0.1;

/// Errors of series handling.
#[derive(Debug, thiserror::Error)]
pub enum SeriesError {
    /// A reader failed.
    #[error(transparent)]
    Volume(#[from] VolumeError),
    /// Feature computation failed.
    #[error(transparent)]
    Features(#[from] FeatureError),
    /// Fitting failed.
    #[error(transparent)]
    Gmm(#[from] GmmError),
    /// Preparing or fitting a step failed.
    #[error(transparent)]
    Pipeline(#[from] FittingError),
    /// The series itself is unusable (message names the file or flag and what to do).
    #[error("{0}")]
    Invalid(String),
}

/// Result alias.
pub type Result<T, E = SeriesError> = std::result::Result<T, E>;

enum Source {
    Files(Vec<PathBuf>),
    FourD {
        path: PathBuf,
        volumes: Vec<Volume>,
    },
    /// A flow quantity of each file's 3-vector field (the one the series' options name, else
    /// the file's first), computed in f64 when the step is loaded.
    Flow {
        files: Vec<PathBuf>,
        quantity: FlowQuantity,
    },
}

/// An ordered series of volumes of equal dims and type (module docs).
pub struct Series {
    source: Source,
    dims: [usize; 3],
    voxel_type: VoxelType,
    opts: OpenOptions,
}

/// File name endings of the volumes a folder series picks up.
const VOLUME_ENDINGS: [&str; 10] = [
    ".nrrd", ".nhdr", ".nii", ".nii.gz", ".hdr", ".mhd", ".mha", ".vtk", ".raw", ".raw.gz",
];

/// Compares names in natural order: runs of digits compare as numbers (`t2` < `t10`),
/// everything else character by character; ties fall back to plain string order.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (ab, bb) = (a.as_bytes(), b.as_bytes());
    let (mut i, mut j) = (0, 0);
    while i < ab.len() && j < bb.len() {
        if ab[i].is_ascii_digit() && bb[j].is_ascii_digit() {
            let si = i;
            while i < ab.len() && ab[i].is_ascii_digit() {
                i += 1;
            }
            let sj = j;
            while j < bb.len() && bb[j].is_ascii_digit() {
                j += 1;
            }
            let x = a[si..i].trim_start_matches('0');
            let y = b[sj..j].trim_start_matches('0');
            let o = x.len().cmp(&y.len()).then_with(|| x.cmp(y));
            if o != Ordering::Equal {
                return o;
            }
        } else {
            let o = ab[i].cmp(&bb[j]);
            if o != Ordering::Equal {
                return o;
            }
            i += 1;
            j += 1;
        }
    }
    (ab.len() - i).cmp(&(bb.len() - j)).then_with(|| a.cmp(b))
}

/// Shell-style matching of a whole name: `*` any run of characters (also empty), `?` one
/// character, everything else itself.
pub fn glob_match(pattern: &str, name: &str) -> bool {
    let p: Vec<char> = pattern.chars().collect();
    let n: Vec<char> = name.chars().collect();
    // Greedy with backtracking to the last `*` (linear in practice, no recursion).
    let (mut pi, mut ni) = (0, 0);
    let mut star: Option<(usize, usize)> = None;
    while ni < n.len() {
        if pi < p.len() && (p[pi] == '?' || (p[pi] != '*' && p[pi] == n[ni])) {
            pi += 1;
            ni += 1;
        } else if pi < p.len() && p[pi] == '*' {
            star = Some((pi, ni));
            pi += 1;
        } else if let Some((sp, sn)) = star {
            pi = sp + 1;
            ni = sn + 1;
            star = Some((sp, sn + 1));
        } else {
            return false;
        }
    }
    while pi < p.len() && p[pi] == '*' {
        pi += 1;
    }
    pi == p.len()
}

fn list_dir(dir: &Path) -> Result<Vec<(String, PathBuf)>> {
    let rd = std::fs::read_dir(dir).map_err(|e| {
        SeriesError::Invalid(format!("{}: cannot list the folder: {e}", dir.display()))
    })?;
    let mut v = Vec::new();
    for e in rd {
        let e = e.map_err(|e| {
            SeriesError::Invalid(format!("{}: cannot list the folder: {e}", dir.display()))
        })?;
        let path = e.path();
        if !path.is_file() {
            continue;
        }
        if let Some(name) = path.file_name().and_then(|n| n.to_str()) {
            v.push((name.to_string(), path.clone()));
        }
    }
    v.sort_by(|a, b| natural_cmp(&a.0, &b.0));
    Ok(v)
}

impl Series {
    /// Opens `spec`: a folder, a glob pattern, or a (4D) volume file (module docs). `opts`
    /// applies to every step (raw layout, spacing, memory limit).
    ///
    /// # Errors
    /// No matching files, unreadable headers, steps of other dims or type than the first
    /// (naming the step's file), a 4D file among the files of a folder or pattern.
    pub fn open(spec: &Path, opts: &OpenOptions) -> Result<Self> {
        match Self::list(spec, opts)? {
            Some(files) => Self::from_files(files, opts),
            None => Self::open_file(spec, opts),
        }
    }

    /// A series of a flow quantity (docs/features.md#flow-quantities): `spec` lists files as
    /// for [`Series::open`] (a folder, a glob or one file), each holding a 3-vector field
    /// (`volume::open_vectors`, the field `field` or the first); step t is `quantity` of file
    /// t's field, computed in f64 when the step is loaded. Returns the series and the
    /// field's name in the first file.
    ///
    /// # Errors
    /// No matching files; a first file without the vector field.
    pub fn open_flow(
        spec: &Path,
        opts: &OpenOptions,
        quantity: FlowQuantity,
        field: Option<String>,
    ) -> Result<(Self, String)> {
        let files = Self::list(spec, opts)?.unwrap_or_else(|| vec![spec.to_path_buf()]);
        let mut o = opts.clone();
        o.field.clone_from(&field);
        let first = volume::open_vectors(&files[0], &o)?;
        let name = first.field.clone();
        let dims = first.dims;
        Ok((
            Self {
                source: Source::Flow { files, quantity },
                dims,
                voxel_type: VoxelType::F64,
                opts: o,
            },
            name,
        ))
    }

    /// The files of a folder or glob `spec` (`None`: `spec` is one file, or a DICOM folder).
    fn list(spec: &Path, opts: &OpenOptions) -> Result<Option<Vec<PathBuf>>> {
        if spec.is_dir() {
            let files: Vec<PathBuf> = list_dir(spec)?
                .into_iter()
                .filter(|(n, _)| {
                    let l = n.to_ascii_lowercase();
                    VOLUME_ENDINGS.iter().any(|e| l.ends_with(e))
                })
                .map(|(_, p)| p)
                .collect();
            // A folder of DICOM files (and no other volumes) is one DICOM series: a time
            // series when its slices repeat positions (volume::dicom), else a series of one.
            if files.is_empty()
                && volume::detect(spec, opts).ok() == Some(volume::FileFormat::Dicom)
            {
                return Ok(None);
            }
            if files.is_empty() {
                return Err(SeriesError::Invalid(format!(
                    "{}: the folder holds no volume files ({}); give a glob pattern such as '{}/*.raw' instead",
                    spec.display(),
                    VOLUME_ENDINGS.join(" "),
                    spec.display()
                )));
            }
            return Ok(Some(files));
        }
        let last = spec
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default()
            .to_string();
        if last.contains(['*', '?']) {
            let dir = match spec.parent() {
                Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
                _ => PathBuf::from("."),
            };
            let files: Vec<PathBuf> = list_dir(&dir)?
                .into_iter()
                .filter(|(n, _)| glob_match(&last, n))
                .map(|(_, p)| p)
                .collect();
            if files.is_empty() {
                return Err(SeriesError::Invalid(format!(
                    "{}: no file in {} matches the pattern `{last}`",
                    spec.display(),
                    dir.display()
                )));
            }
            return Ok(Some(files));
        }
        Ok(None)
    }

    /// A series from one source: a 4D file or DICOM folder, else a 3D volume as a series of one.
    fn open_file(spec: &Path, opts: &OpenOptions) -> Result<Self> {
        let h = volume::probe(spec, opts)?;
        if h.steps > 1 {
            let volumes = volume::open_4d(spec, opts)?;
            let first = volumes.first().ok_or_else(|| {
                SeriesError::Invalid(format!("{}: the 4D file holds no volume", spec.display()))
            })?;
            let (dims, voxel_type) = (first.dims, first.data.voxel_type());
            return Ok(Self {
                source: Source::FourD {
                    path: spec.to_path_buf(),
                    volumes,
                },
                dims,
                voxel_type,
                opts: opts.clone(),
            });
        }
        Self::from_files(vec![spec.to_path_buf()], opts)
    }

    /// A series of the given files, in the given order (each a 3D volume).
    ///
    /// # Errors
    /// As [`Series::open`].
    pub fn from_files(files: Vec<PathBuf>, opts: &OpenOptions) -> Result<Self> {
        let mut first: Option<([usize; 3], VoxelType, PathBuf)> = None;
        for (t, f) in files.iter().enumerate() {
            let h = volume::probe(f, opts)?;
            if h.steps > 1 {
                return Err(SeriesError::Invalid(format!(
                    "{}: step {t} is itself a 4D series of {} volumes; a folder or pattern series needs 3D files (open the 4D file on its own)",
                    f.display(),
                    h.steps
                )));
            }
            match &first {
                None => first = Some((h.dims, h.voxel_type, f.clone())),
                Some((d, ty, f0)) => {
                    if h.dims != *d || h.voxel_type != *ty {
                        return Err(SeriesError::Invalid(format!(
                            "{}: step {t} is {}×{}×{} {}, but the series started with {}×{}×{} {} ({}); all steps need equal dims and type",
                            f.display(),
                            h.dims[0], h.dims[1], h.dims[2], h.voxel_type.name(),
                            d[0], d[1], d[2], ty.name(),
                            f0.display()
                        )));
                    }
                }
            }
        }
        let (dims, voxel_type, _) =
            first.ok_or_else(|| SeriesError::Invalid("a series needs at least one file".into()))?;
        Ok(Self {
            source: Source::Files(files),
            dims,
            voxel_type,
            opts: opts.clone(),
        })
    }

    /// A series of in-memory volumes (tests, generated data); held like a 4D file.
    ///
    /// # Errors
    /// No volumes, or volumes of different dims or type.
    pub fn from_volumes(volumes: Vec<Volume>) -> Result<Self> {
        let first = volumes
            .first()
            .ok_or_else(|| SeriesError::Invalid("a series needs at least one volume".into()))?;
        let (dims, voxel_type) = (first.dims, first.data.voxel_type());
        for (t, v) in volumes.iter().enumerate() {
            if v.dims != dims || v.data.voxel_type() != voxel_type {
                return Err(SeriesError::Invalid(format!(
                    "{}: step {t} differs in dims or type from step 0",
                    v.source
                )));
            }
        }
        Ok(Self {
            source: Source::FourD {
                path: PathBuf::from("(memory)"),
                volumes,
            },
            dims,
            voxel_type,
            opts: OpenOptions::default(),
        })
    }

    /// Number of steps.
    pub fn len(&self) -> usize {
        match &self.source {
            Source::Files(f) | Source::Flow { files: f, .. } => f.len(),
            Source::FourD { volumes, .. } => volumes.len(),
        }
    }

    /// True for a series without steps (never produced by the constructors).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Dims shared by all steps.
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Voxel type shared by all steps.
    pub fn voxel_type(&self) -> VoxelType {
        self.voxel_type
    }

    /// Where step `t` comes from: its file, or `file[t]` for a 4D file.
    pub fn step_name(&self, t: usize) -> String {
        match &self.source {
            Source::Files(f) | Source::Flow { files: f, .. } => f
                .get(t)
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
            Source::FourD { path, .. } => format!("{}[{t}]", path.display()),
        }
    }

    /// Step `t` as a slab source (a distributed run reads only its own layers): the file
    /// of a file series, the loaded step of a 4D file.
    ///
    /// # Errors
    /// A step outside the series; a mask (applied in core only); reader errors.
    pub fn slabs(&self, t: usize) -> Result<Box<dyn volume::SlabSource + '_>> {
        if self.opts.mask.is_some() {
            return Err(SeriesError::Invalid(
                "--mask is applied to whole steps in core; a distributed series fit reads slabs — apply the mask to the files first".into(),
            ));
        }
        match &self.source {
            Source::Files(f) => {
                let p = f.get(t).ok_or_else(|| {
                    SeriesError::Invalid(format!("step {t} is outside the series of {}", f.len()))
                })?;
                let src = volume::open_slabs(p, &self.opts)?;
                if src.dims() != self.dims || src.voxel_type() != self.voxel_type {
                    return Err(SeriesError::Invalid(format!(
                        "{}: step {t} changed dims or type since the series was opened",
                        p.display()
                    )));
                }
                Ok(src)
            }
            Source::FourD { .. } | Source::Flow { .. } => {
                Ok(Box::new(volume::OwnedSource(self.load(t)?.into_owned())))
            }
        }
    }

    /// Loads step `t` (borrowed for a held 4D file).
    ///
    /// # Errors
    /// Reader errors; a step whose dims or type changed since the series was opened.
    pub fn load(&self, t: usize) -> Result<Cow<'_, Volume>> {
        match &self.source {
            Source::Files(f) => {
                let p = f.get(t).ok_or_else(|| {
                    SeriesError::Invalid(format!("step {t} is outside the series of {}", f.len()))
                })?;
                let v = volume::open(p, &self.opts)?;
                // A mask stores the steps as floats (volume::apply_mask).
                let retyped = self.opts.mask.is_some();
                if v.dims != self.dims || (!retyped && v.data.voxel_type() != self.voxel_type) {
                    return Err(SeriesError::Invalid(format!(
                        "{}: step {t} changed dims or type since the series was opened",
                        p.display()
                    )));
                }
                Ok(Cow::Owned(v))
            }
            Source::Flow { files, quantity } => {
                let p = files.get(t).ok_or_else(|| {
                    SeriesError::Invalid(format!(
                        "step {t} is outside the series of {}",
                        files.len()
                    ))
                })?;
                let field = VectorField::from_data(volume::open_vectors(p, &self.opts)?)?;
                if field.dims != self.dims {
                    return Err(SeriesError::Invalid(format!(
                        "{}: step {t}'s vector field is {}×{}×{}, but the series started with {}×{}×{}; all steps need equal dims",
                        p.display(),
                        field.dims[0], field.dims[1], field.dims[2],
                        self.dims[0], self.dims[1], self.dims[2]
                    )));
                }
                let mut v = field.quantity_volume(*quantity);
                if let Some(m) = &self.opts.mask {
                    volume::apply_mask(&mut v, &volume::open_mask(m, &self.opts)?)?;
                }
                Ok(Cow::Owned(v))
            }
            Source::FourD { volumes, path } => volumes.get(t).map(Cow::Borrowed).ok_or_else(|| {
                SeriesError::Invalid(format!(
                    "{}: step {t} is outside the series of {}",
                    path.display(),
                    volumes.len()
                ))
            }),
        }
    }
}

/// The shared normalization of a series (module docs); `on_step(pass, t)` after each step of
/// pass 0 (value range) and pass 1 (gradient maximum).
///
/// # Errors
/// Reader errors, a series whose every voxel has one value, GPU failures.
pub fn shared_normalization(
    series: &Series,
    ctx: Option<&Context>,
    on_step: &mut dyn FnMut(usize, usize),
) -> Result<Normalization> {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for t in 0..series.len() {
        let v = series.load(t)?;
        let (a, b) = v.value_range();
        lo = lo.min(a);
        hi = hi.max(b);
        on_step(0, t);
    }
    if hi.partial_cmp(&lo) != Some(Ordering::Greater) {
        return Err(SeriesError::Invalid(format!(
            "{}: every voxel of every step has the value {lo}; a constant series has no feature space (docs/features.md)",
            series.step_name(0)
        )));
    }
    let mut gmax = 0.0f64;
    for t in 0..series.len() {
        let v = series.load(t)?;
        let g = match ctx {
            Some(c) => {
                let f = compute_features_gpu(
                    c,
                    &v,
                    &FeatureOptions {
                        bins: None,
                        image: None,
                        keep_features: false,
                        value_range: Some((lo, hi)),
                        gradient_max: None,
                        ..Default::default()
                    },
                )?;
                f.norm.gmax
            }
            None => compute_features_f64(&v, Some((lo, hi)), None)?.norm.gmax,
        };
        gmax = gmax.max(g);
        on_step(1, t);
    }
    Ok(Normalization {
        vmin: lo,
        vmax: hi,
        gmax,
        y_range: None,
    })
}

/// How the first model of a series is obtained.
#[derive(Clone, Debug)]
pub enum Init {
    /// Greedy EM with exactly this many components.
    K(usize),
    /// This model (refined by EM on the start step for incremental runs; its component
    /// count for individual fits). Names, colours, opacities and visibility are kept.
    Model(Box<Model>),
}

impl Init {
    fn k(&self) -> usize {
        match self {
            Self::K(k) => *k,
            Self::Model(m) => m.components.len(),
        }
    }
}

/// What [`fit_series`] does.
#[derive(Clone, Debug)]
pub struct SeriesFitOptions {
    /// Steps to fit (half-open, indices into the whole series).
    pub interval: Range<usize>,
    /// Start step of incremental classification (inside `interval`).
    pub start: usize,
    /// First model.
    pub init: Init,
    /// Individual fits only (no incremental classification).
    pub individual: bool,
    /// Incremental runs: also fit every step individually and record the gap.
    pub compare: bool,
    /// λ of [`crate::gmm::incremental`].
    pub memory: f64,
    /// Data EM runs on.
    pub method: Method,
    /// Histogram bins.
    pub bins: [usize; 2],
    /// EM parameters (tolerance, iterations, regularization, seed).
    pub params: EmValidParams,
    /// Workgroups of the GPU EM pass.
    pub workgroups: u32,
    /// Gap (nats/voxel) above which a step is a suggested boundary.
    pub gap_threshold: f64,
    /// The model files' axis names (`["value", "gradient_magnitude"]`, or those of a
    /// two-variable space, [`fit_pair_series`]).
    pub axes: [String; 2],
}

/// An individual fit of a step, for comparison.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct IndividualFit {
    /// Exact mean log p(x) per voxel.
    pub loglik: f64,
    /// EM iterations of the greedy fit (all rounds).
    pub iterations: usize,
    /// Whether the final EM converged.
    pub converged: bool,
}

/// The fit of one step.
#[derive(Clone, Debug)]
pub struct StepFit {
    /// Index in the whole series.
    pub step: usize,
    /// Where the step came from.
    pub source: String,
    /// The model (docs/model.md), in the shared feature space.
    pub model: Model,
    /// E_t: posterior mass per component at the model (incremental runs; empty otherwise).
    pub mass: Vec<f64>,
    /// EM iterations of this step's fit.
    pub iterations: usize,
    /// Whether it converged.
    pub converged: bool,
    /// Exact mean log p(x) per voxel of the model on this step.
    pub loglik: f64,
    /// The step it was fitted from (incremental; `None` for the start and individual fits).
    pub from: Option<usize>,
    /// Components that lost their responsibility at this step (kept their parameters).
    pub dying: Vec<usize>,
    /// The individual fit of the same step (`--compare`).
    pub individual: Option<IndividualFit>,
    /// Wall seconds of this step (load, features, fits).
    pub seconds: f64,
}

impl StepFit {
    /// individual − incremental log-likelihood (nats/voxel), when both exist.
    pub fn gap(&self) -> Option<f64> {
        self.individual.as_ref().map(|i| i.loglik - self.loglik)
    }
}

/// The fits of a series interval.
#[derive(Clone, Debug)]
pub struct SeriesFit {
    /// The shared normalization.
    pub norm: Normalization,
    /// One fit per step of the interval, in series order.
    pub steps: Vec<StepFit>,
    /// Suggested interval boundaries (module docs): steps whose gap exceeds the threshold.
    pub boundaries: Vec<usize>,
}

/// What the fit of one step reads: one process's in-core features ([`InCore`]), or the
/// reduced histogram of a distributed run (`dist::series`). [`fit_step`] sees only this.
pub trait StepData {
    /// Runs `f` on the step's EM data for `method`.
    ///
    /// # Errors
    /// Data that does not offer `method`; fitting and GPU errors.
    fn with_em<T>(
        &mut self,
        method: Method,
        workgroups: u32,
        f: impl FnOnce(&mut dyn EmData) -> Result<T, GmmError>,
    ) -> Result<T>;
    /// The greedy fit of `spec` on the step (value × gradient).
    ///
    /// # Errors
    /// Fitting and GPU errors.
    fn fit(
        &mut self,
        spec: &FitSpec,
        progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
    ) -> Result<fitting::FitOutcome>;
    /// The exact mean log p(x) of `mix` over the step's valid voxels.
    ///
    /// # Errors
    /// GPU and exchange errors.
    fn exact_loglik(&mut self, mix: &Mixture) -> Result<f64>;
    /// Valid voxels, and voxels left out as missing.
    fn voxels(&self) -> (u64, u64);
}

/// A step prepared in core on this process.
pub struct InCore<'p, 'c>(pub &'p Prepared<'c>);

impl StepData for InCore<'_, '_> {
    fn with_em<T>(
        &mut self,
        method: Method,
        workgroups: u32,
        f: impl FnOnce(&mut dyn EmData) -> Result<T, GmmError>,
    ) -> Result<T> {
        with_em_data(self.0, method, workgroups, f)
    }
    fn fit(
        &mut self,
        spec: &FitSpec,
        progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
    ) -> Result<fitting::FitOutcome> {
        Ok(fitting::fit(
            self.0,
            spec,
            ["value", "gradient_magnitude"],
            progress,
        )?)
    }
    fn exact_loglik(&mut self, mix: &Mixture) -> Result<f64> {
        Ok(fitting::exact_loglik(self.0, mix)?.0)
    }
    fn voxels(&self) -> (u64, u64) {
        (self.0.used() as u64, self.0.masked() as u64)
    }
}

/// Runs `f` on the [`EmData`] of a prepared step (GPU or CPU, voxels or histogram).
fn with_em_data<T>(
    prep: &Prepared<'_>,
    method: Method,
    workgroups: u32,
    f: impl FnOnce(&mut dyn EmData) -> Result<T, GmmError>,
) -> Result<T> {
    Ok(match (method, prep.ctx, prep.em_features()) {
        (Method::Voxels, Some(ctx), Some(g)) => {
            let gd = GpuEmData::from_features(ctx, g, workgroups).map_err(FittingError::from)?;
            f(&mut GpuEm::new(gd, PointData::new(&prep.points(), None)?))?
        }
        // Histogram EM with the atoms split out (exact feature vectors many voxels share, e.g.
        // a constant background), as `voxmix fit` does; the GPU pass reads the twin's groups.
        (Method::Histogram, Some(ctx), _) => {
            let twin = GroupedData::from_histogram_atoms(&prep.hist, &fitting::atoms(prep))?;
            let gd = GpuEmData::from_groups(ctx, twin.groups(), workgroups)
                .map_err(FittingError::from)?;
            f(&mut GpuEm::new(gd, twin))?
        }
        (Method::Voxels, _, _) => f(&mut PointData::new(&prep.points(), None)?)?,
        (Method::Histogram, _, _) => f(&mut GroupedData::from_histogram_atoms(
            &prep.hist,
            &fitting::atoms(prep),
        )?)?,
    })
}

fn feature_space(o: &SeriesFitOptions, norm: &Normalization) -> FeatureSpace {
    FeatureSpace::of([&o.axes[0], &o.axes[1]], norm)
}

/// Keeps names, colours, opacities and visibility of the init model's components.
fn dress(model: &mut Model, init: &Init) {
    if let Init::Model(m0) = init {
        for (c, c0) in model.components.iter_mut().zip(&m0.components) {
            c.name.clone_from(&c0.name);
            c.color = c0.color;
            c.opacity = c0.opacity;
            c.visible = c0.visible;
        }
    }
}

fn individual_fit<S: StepData>(
    prep: &mut S,
    o: &SeriesFitOptions,
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<(Model, IndividualFit)> {
    let spec = FitSpec {
        method: o.method,
        target: GreedyTarget::K(o.init.k()),
        params: o.params.clone(),
        add_to: None,
        workgroups: o.workgroups,
        coarse_to_fine: false,
    };
    let out = prep.fit(&spec, progress)?;
    let ind = IndividualFit {
        loglik: out.exact_loglik,
        iterations: out.greedy.fit.total_iterations,
        converged: out.greedy.fit.converged,
    };
    let mut model = out.model;
    model.feature_space.axes.clone_from(&o.axes);
    dress(&mut model, &o.init);
    Ok((model, ind))
}

/// Fits the steps of `o.interval` (module docs). `norm`: the shared normalization if already
/// known (else computed with [`shared_normalization`]); `on_step` is called after each step
/// in the order they are fitted; `progress` receives EM progress.
///
/// # Errors
/// A bad interval or start, reader, feature, fitting and GPU errors.
/// A step to fit and the step its prior comes from (`None`: the start or an individual fit).
pub type Visit = (usize, Option<usize>);

/// The order in which a series fit visits its steps, `(step, predecessor)`, and the
/// incremental parameters, after checking the interval, start and component count.
///
/// # Errors
/// A bad interval, start or component count; bad incremental parameters.
pub fn schedule(series: &Series, o: &SeriesFitOptions) -> Result<(IncrementalParams, Vec<Visit>)> {
    if o.interval.is_empty() || o.interval.end > series.len() {
        return Err(SeriesError::Invalid(format!(
            "--interval {}..{}: must be a non-empty range inside the series' {} steps (0..{})",
            o.interval.start,
            o.interval.end,
            series.len(),
            series.len()
        )));
    }
    if !o.interval.contains(&o.start) {
        return Err(SeriesError::Invalid(format!(
            "--start {}: must lie in the interval {}..{}",
            o.start, o.interval.start, o.interval.end
        )));
    }
    if o.init.k() == 0 {
        return Err(SeriesError::Invalid(
            "-k: need at least one component".into(),
        ));
    }
    let iparams = IncrementalParams {
        memory: o.memory,
        em: o.params.clone(),
    };
    iparams.check()?;
    let order: Vec<Visit> = if o.individual {
        o.interval.clone().map(|t| (t, None)).collect()
    } else {
        incremental::schedule(o.interval.clone(), o.start)?
    };
    Ok((iparams, order))
}

/// The series fit of `steps` (fitted in any order), sorted, with the suggested boundaries
/// of `gap_threshold`.
pub fn collect_fit(norm: Normalization, mut steps: Vec<StepFit>, gap_threshold: f64) -> SeriesFit {
    steps.sort_by_key(|s| s.step);
    let boundaries = steps
        .iter()
        .filter(|s| s.gap().is_some_and(|g| g > gap_threshold))
        .map(|s| s.step)
        .collect();
    SeriesFit {
        norm,
        steps,
        boundaries,
    }
}

pub fn fit_series(
    series: &Series,
    ctx: Option<&Context>,
    o: &SeriesFitOptions,
    norm: Option<Normalization>,
    on_step: &mut dyn FnMut(&StepFit),
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<SeriesFit> {
    let norm = match norm {
        Some(n) => n,
        None => shared_normalization(series, ctx, &mut |_, _| {})?,
    };
    let popts = PrepareOptions {
        bins: o.bins,
        image: None,
        value_range: Some((norm.vmin, norm.vmax)),
        gradient_max: Some(norm.gmax),
    };
    let mut prepare = |t: usize| -> Result<Prepared<'_>> {
        let vol = series.load(t)?;
        Ok(fitting::prepare(ctx, &vol, &popts)?)
    };
    fit_series_with(series, o, norm, &mut prepare, on_step, progress)
}

/// The shared normalization of a two-variable series (docs/features.md#two-variable-spaces):
/// x over every step of `x`, y over every step of `y` (`y_scale`), each over the voxels valid
/// in both volumes of a step; `on_step(t)` after each step.
///
/// # Errors
/// Series of different lengths, steps on different grids, a constant axis, reader errors.
pub fn pair_normalization(
    x: &Series,
    y: &Series,
    y_scale: AxisScale,
    on_step: &mut dyn FnMut(usize),
) -> Result<Normalization> {
    if x.len() != y.len() {
        return Err(SeriesError::Invalid(format!(
            "{} has {} steps and {} has {}; a two-variable series needs one y step per x step",
            x.step_name(0),
            x.len(),
            y.step_name(0),
            y.len()
        )));
    }
    let (mut xr, mut yr) = (
        (f64::INFINITY, f64::NEG_INFINITY),
        (f64::INFINITY, f64::NEG_INFINITY),
    );
    for t in 0..x.len() {
        let (a, b) = (x.load(t)?, y.load(t)?);
        pair::check_same_grid(&a, &b)?;
        let valid = pair::joint_validity(&a, &b);
        let (lo, hi) = pair::valid_min_max(&a, valid.as_deref());
        xr = (xr.0.min(lo), xr.1.max(hi));
        let (lo, hi) = pair::valid_min_max(&b, valid.as_deref());
        yr = (yr.0.min(lo), yr.1.max(hi));
        on_step(t);
    }
    let (vmin, vmax) = pair::finish_range(&x.step_name(0), xr.0, xr.1, AxisScale::MinMax)?;
    let y_range = pair::finish_range(&y.step_name(0), yr.0, yr.1, y_scale)?;
    Ok(Normalization {
        vmin,
        vmax,
        gmax: 0.0,
        y_range: Some(y_range),
    })
}

/// [`fit_series`] of a two-variable space: step t's features pair step t of `x` with step t
/// of `y` in `norm` ([`pair_normalization`]), formed on the host in f64.
///
/// # Errors
/// As [`fit_series`]; steps on different grids.
#[allow(clippy::too_many_arguments)]
pub fn fit_pair_series(
    x: &Series,
    y: &Series,
    ctx: Option<&Context>,
    o: &SeriesFitOptions,
    norm: Normalization,
    y_scale: AxisScale,
    on_step: &mut dyn FnMut(&StepFit),
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<SeriesFit> {
    let y_range = norm.y_range.ok_or_else(|| {
        SeriesError::Invalid("a two-variable series needs the normalization of its y axis".into())
    })?;
    let mut prepare = |t: usize| -> Result<Prepared<'_>> {
        let (a, b) = (x.load(t)?, y.load(t)?);
        let f =
            pair::compute_pair_f64(&a, &b, Some((norm.vmin, norm.vmax)), Some(y_range), y_scale)?;
        Ok(fitting::prepare_from_features(
            ctx, f, a.spacing, &a.source, o.bins,
        )?)
    };
    fit_series_with(x, o, norm, &mut prepare, on_step, progress)
}

/// The series fit of [`fit_series`] on steps that `prepare(t)` prepares.
///
/// # Errors
/// A bad interval or start; preparation, fitting and GPU errors.
pub fn fit_series_with<'c>(
    series: &Series,
    o: &SeriesFitOptions,
    norm: Normalization,
    prepare: &mut dyn FnMut(usize) -> Result<Prepared<'c>>,
    on_step: &mut dyn FnMut(&StepFit),
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<SeriesFit> {
    let (iparams, order) = schedule(series, o)?;
    let mut priors: Vec<Option<Prior>> = vec![None; series.len()];
    let mut fits: Vec<Option<StepFit>> = vec![None; series.len()];
    for (t, pred) in order {
        let t0 = Instant::now();
        let prep = prepare(t)?;
        let r = fit_step(
            &mut InCore(&prep),
            o,
            &iparams,
            &norm,
            t,
            pred,
            &priors,
            progress,
        );
        // The step's GPU features are freed before the next step loads.
        drop(prep);
        let (mut sf, prior) = r?;
        sf.source = series.step_name(t);
        sf.seconds = t0.elapsed().as_secs_f64();
        priors[t] = prior;
        on_step(&sf);
        fits[t] = Some(sf);
    }
    let steps: Vec<StepFit> = fits.into_iter().flatten().collect();
    Ok(collect_fit(norm, steps, o.gap_threshold))
}

/// The fit of step `t` (from the prior of step `pred`, or the start), on `prep`.
///
/// # Errors
/// Fitting, GPU and exchange errors; a start step with fewer components than asked.
#[allow(clippy::too_many_arguments)]
pub fn fit_step<S: StepData>(
    prep: &mut S,
    o: &SeriesFitOptions,
    ip: &IncrementalParams,
    norm: &Normalization,
    t: usize,
    pred: Option<usize>,
    priors: &[Option<Prior>],
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<(StepFit, Option<Prior>)> {
    let data = o.method.name();
    if o.individual {
        let (model, ind) = individual_fit(prep, o, progress)?;
        return Ok((
            StepFit {
                step: t,
                source: String::new(),
                model,
                mass: Vec::new(),
                iterations: ind.iterations,
                converged: ind.converged,
                loglik: ind.loglik,
                from: None,
                dying: Vec::new(),
                individual: None,
                seconds: 0.0,
            },
            None,
        ));
    }
    let individual = if o.compare {
        Some(individual_fit(prep, o, progress)?)
    } else {
        None
    };
    let ts = Instant::now();
    let (mix, mass, iterations, converged, dying, extra) = match pred {
        None => {
            // The start step: greedy EM (-k, reusing the comparison fit when there is one)
            // or EM from the given model.
            let (mix, iterations, converged, events) = match (&o.init, &individual) {
                (Init::K(_), Some((m, ind))) => {
                    (m.mixture()?, ind.iterations, ind.converged, Vec::new())
                }
                (Init::K(_), None) => {
                    let (m, ind) = individual_fit(prep, o, progress)?;
                    (m.mixture()?, ind.iterations, ind.converged, Vec::new())
                }
                (Init::Model(m0), _) => {
                    let init = m0.mixture()?;
                    let r =
                        prep.with_em(o.method, o.workgroups, |d| em(d, init, &o.params, progress))?;
                    (r.mixture, r.iterations, r.converged, r.events)
                }
            };
            if mix.k() != o.init.k() {
                return Err(SeriesError::Invalid(format!(
                    "the start step {t} got {} components instead of {} (events: {events:?}); the data has fewer distinct features — lower -k",
                    mix.k(),
                    o.init.k()
                )));
            }
            let mass = prep.with_em(o.method, o.workgroups, |d| {
                incremental::cumulative_posteriors(d, &mix)
            })?;
            (
                mix,
                mass,
                iterations,
                converged,
                Vec::new(),
                serde_json::Map::new(),
            )
        }
        Some(p) => {
            let prior = priors[p].as_ref().ok_or_else(|| {
                SeriesError::Invalid(format!("internal: step {p} has no model before step {t}"))
            })?;
            let r = prep.with_em(o.method, o.workgroups, |d| {
                incremental::step(d, prior, ip, progress)
            })?;
            let mut extra = serde_json::Map::new();
            extra.insert("from_step".into(), p.into());
            extra.insert("memory".into(), o.memory.into());
            extra.insert(
                "objective_per_voxel".into(),
                serde_json::json!(r.objective_trace.last()),
            );
            extra.insert("fit_mean_log_likelihood".into(), r.mean_loglik.into());
            extra.insert("reg_covar".into(), r.reg_covar.into());
            extra.insert("decrease_warnings".into(), r.decrease_warnings.into());
            if !r.dying.is_empty() {
                extra.insert("dying_components".into(), serde_json::json!(r.dying));
            }
            (r.mixture, r.mass, r.iterations, r.converged, r.dying, extra)
        }
    };
    let fit_seconds = ts.elapsed().as_secs_f64();
    let loglik = prep.exact_loglik(&mix)?;
    let mut extra = extra;
    extra.insert("posterior_mass".into(), serde_json::json!(mass));
    extra.insert("step".into(), t.into());
    let info = FitInfo {
        method: if pred.is_some() {
            "incremental-em".into()
        } else {
            "incremental-em (start)".into()
        },
        data: data.into(),
        iterations: iterations as u64,
        converged,
        log_likelihood_per_voxel: loglik,
        seconds: fit_seconds,
        voxels_used: Some(prep.voxels().0),
        voxels_masked: Some(prep.voxels().1),
        extra,
    };
    let mut model = Model::from_mixture(&mix, feature_space(o, norm), Some(info));
    dress(&mut model, &o.init);
    let prior = Prior {
        mixture: mix,
        mass: mass.clone(),
    };
    Ok((
        StepFit {
            step: t,
            source: String::new(),
            model,
            mass,
            iterations,
            converged,
            loglik,
            from: pred,
            dying,
            individual: individual.map(|(_, i)| i),
            seconds: 0.0,
        },
        Some(prior),
    ))
}

/// The mixture of a model, for callers holding only step fits.
///
/// # Errors
/// An invalid model.
pub fn step_mixture(s: &StepFit) -> Result<Mixture> {
    Ok(s.model.mixture()?)
}
