//! Streamed feature passes: the normalization, the histogram with its per-bin moments and
//! atoms, and the exact log-likelihood of a mixture, computed from a [`SlabSource`] one
//! z-slab at a time (with the ghost layers the gradient needs), on the GPU or on the CPU,
//! with memory independent of the volume size.
//!
//! How it works: pass 0 reads every slab for the value range and the number of valid voxels;
//! pass 1 finds max |∇value'| (slabs with one ghost layer on each side); pass 2 computes the
//! features, accumulates the histogram and summarizes the atom candidates
//! ([`AtomStream`]); pass 3 counts the candidates exactly. After EM, [`stream_loglik`] streams
//! once more (`fitting::stream_loglik`). On the GPU the slabs go through `glsl/features/features.comp` exactly as the
//! in-core path cuts them (`features::gpu`), and the log-likelihood runs the EM kernel on each
//! slab's features; on the CPU every voxel gets the arithmetic of
//! [`super::compute_features_f64`] and the histogram is accumulated in the GPU kernel's
//! exact fixed point ([`FixedHistogram`]). So counts are identical to the in-core path,
//! moments agree to the fixed point's 2^-31 bin widths per voxel, and the log-likelihood
//! to summation order. Every pass can run over a part of the layers and be combined across
//! processes ([`Reduce`], [`stream_histogram_reduced`]): a distributed fit.
//!
//! Validity: a slab's voxels are valid by [`Volume::validity`] (finite values); invalid
//! voxels are left out of the range, the histogram, the atoms and the log-likelihood, and the
//! CPU gradient takes the one-sided difference away from them, as in core.
//!
//! Memory (host): one slab of raw values plus about 60 bytes per slab voxel of features,
//! the histogram (48 bytes per bin) and two atom summaries (96 bytes per bin); device: one
//! value slab, one feature slab (8 bytes per voxel, at most one storage binding), the
//! histogram and the EM partials. Slabs hold [`SLAB_VOXELS`] voxels on the CPU and one
//! storage binding of features on the GPU, whatever the volume size.

use std::time::Instant;

use super::gpu::{stream_features_gpu_layers, FeatureOptions};
use super::histogram::{AtomStream, FixedHistogram};
use super::{
    check_range, raw_layers_f64, scale_features, Atom, FeatureError, Histogram2D, Normalization,
};
use crate::gpu::{Buffer, Context};
use crate::volume::{SlabSource, Volume, VoxelType};

/// Layers on whose multiples a distributed run cuts the volume into its processes' slabs
/// (when every slab gets at least this many), and the most layers per GPU slab of an exact
/// log-likelihood pass, so that partial sums agree however the volume is split.
pub const SPLIT_LAYERS: usize = 8;

/// Voxels per CPU slab (whole layers; at least one layer).
pub const SLAB_VOXELS: usize = 1 << 22;

/// Share of the voxels an exact feature vector must hold to become an atom (the same rule as
/// the in-core fit).
pub const ATOM_MIN_SHARE: f64 = 1e-3;

/// What to stream for.
#[derive(Clone, Debug)]
pub struct StreamOptions {
    /// Histogram bins.
    pub bins: [usize; 2],
    /// Shared value range (default: the volume's).
    pub value_range: Option<(f64, f64)>,
    /// Shared gradient normalization (default: the volume's max).
    pub gradient_max: Option<f64>,
    /// Find the atoms of grouped EM (two more passes).
    pub atoms: bool,
    /// Layers per CPU slab (default: [`SLAB_VOXELS`] voxels' worth); tests force it small.
    pub slab_layers: Option<usize>,
    /// Upper bound on one GPU slab's feature bytes (as `FeatureOptions::max_slab_bytes`).
    pub max_slab_bytes: Option<u64>,
    /// Workgroups of the GPU feature passes.
    pub workgroups: u32,
    /// Run the streamed passes (normalization, histogram, atoms, exact log-likelihood) on
    /// the host's threads even when a device is given, which then does only the EM: for a
    /// CPU device, whose compute runs on the same cores with slower code and slow atomics.
    pub host_passes: bool,
}

impl Default for StreamOptions {
    fn default() -> Self {
        Self {
            bins: [256, 256],
            value_range: None,
            gradient_max: None,
            atoms: true,
            slab_layers: None,
            max_slab_bytes: None,
            workgroups: FeatureOptions::default().workgroups,
            host_passes: false,
        }
    }
}

/// How the partial results of passes over disjoint layer ranges become the whole volume's:
/// the seam between the streamed passes and a distributed run (`dist`), where each process
/// streams only the layers it owns and the partial sums, minima and maxima are combined
/// across processes. [`Local`] is one process that owns every layer.
///
/// Exact integer sums (the histograms' fixed-point words, voxel and atom counts) make the
/// combined results independent of how the layers are split; f64 sums (log-likelihoods)
/// are combined in a fixed order, deterministic for a given number of processes.
pub trait Reduce {
    /// The layers `[z0, z1)` of an `nz`-layer volume that this process owns (`None`: all).
    fn layers(&self, nz: usize) -> Option<(usize, usize)>;
    /// Number of processes taking part.
    fn processes(&self) -> usize;
    /// Element-wise wrapping sums across processes (exact for integers and for 64-bit
    /// two's-complement fixed point).
    fn sum_u64(&self, v: &mut [u64]) -> Result<(), FeatureError>;
    /// Element-wise f64 sums across processes, in a fixed order.
    fn sum_f64(&self, v: &mut [f64]) -> Result<(), FeatureError>;
    /// Element-wise minima across processes.
    fn min_f64(&self, v: &mut [f64]) -> Result<(), FeatureError>;
    /// Element-wise maxima across processes.
    fn max_f64(&self, v: &mut [f64]) -> Result<(), FeatureError>;
    /// Every process's bytes, in process order.
    fn all_gather(&self, mine: Vec<u8>) -> Result<Vec<Vec<u8>>, FeatureError>;
    /// This process's number (0 ..= processes − 1; slabs are in this order).
    fn rank(&self) -> usize;
    /// Receives the bytes the previous process handed on ([`Reduce::hand_on`]).
    fn take_over(&self) -> Result<Vec<u8>, FeatureError>;
    /// Hands bytes on to the next process.
    fn hand_on(&self, state: Vec<u8>) -> Result<(), FeatureError>;
    /// The last process's bytes on every process.
    fn last_to_all(&self, state: Vec<u8>) -> Result<Vec<u8>, FeatureError>;
}

/// One process owning the whole volume: every reduction is the identity.
#[derive(Clone, Copy, Debug, Default)]
pub struct Local;

impl Reduce for Local {
    fn layers(&self, _nz: usize) -> Option<(usize, usize)> {
        None
    }
    fn processes(&self) -> usize {
        1
    }
    fn sum_u64(&self, _v: &mut [u64]) -> Result<(), FeatureError> {
        Ok(())
    }
    fn sum_f64(&self, _v: &mut [f64]) -> Result<(), FeatureError> {
        Ok(())
    }
    fn min_f64(&self, _v: &mut [f64]) -> Result<(), FeatureError> {
        Ok(())
    }
    fn max_f64(&self, _v: &mut [f64]) -> Result<(), FeatureError> {
        Ok(())
    }
    fn all_gather(&self, mine: Vec<u8>) -> Result<Vec<Vec<u8>>, FeatureError> {
        Ok(vec![mine])
    }
    fn rank(&self) -> usize {
        0
    }
    fn take_over(&self) -> Result<Vec<u8>, FeatureError> {
        Err(FeatureError::Comm("one process has no previous one".into()))
    }
    fn hand_on(&self, _state: Vec<u8>) -> Result<(), FeatureError> {
        Err(FeatureError::Comm("one process has no next one".into()))
    }
    fn last_to_all(&self, state: Vec<u8>) -> Result<Vec<u8>, FeatureError> {
        Ok(state)
    }
}

/// The whole volume's histogram from this process's fixed-point words (12 u32 per bin, the
/// GPU kernel's layout, which the CPU path's `FixedHistogram` shares): summed exactly
/// across processes, then decoded.
fn reduce_histogram(
    r: &dyn Reduce,
    mut words: Vec<u32>,
    bins: [usize; 2],
) -> Result<Histogram2D, FeatureError> {
    if r.processes() > 1 {
        let mut q: Vec<u64> = words
            .chunks_exact(2)
            .map(|p| u64::from(p[0]) | (u64::from(p[1]) << 32))
            .collect();
        r.sum_u64(&mut q)?;
        words = q
            .iter()
            .flat_map(|&x| [x as u32, (x >> 32) as u32])
            .collect();
    }
    Ok(super::gpu::decode_histogram(&words, bins))
}

/// Pass 1 of the atom finder in a distributed run, exactly as one process runs it over all
/// vectors: each process has kept the vectors it owns that the summary samples
/// (`sampled`, its vectors being the indices `[first, first + count)`), and the summary's
/// state travels from process to process in slab order; the last one ends the summary and
/// every process takes its candidates. Memory: the sampled vectors of one slab (8 bytes per
/// [`crate::features::histogram::ATOM_SAMPLE_STRIDE`]-th voxel on large volumes) and one
/// summary state; the hand-over is sequential, one summary state (at most 48 bytes per bin)
/// per process.
fn pipelined_summary(
    r: &dyn Reduce,
    a: &mut AtomStream,
    first: u64,
    count: u64,
    sampled: &[[f32; 2]],
) -> Result<(), FeatureError> {
    let (me, n) = (r.rank(), r.processes());
    if me > 0 {
        let st = r.take_over()?;
        a.load_state(&st).map_err(FeatureError::Comm)?;
    }
    a.summarize_sampled(first, count, sampled);
    let last = if me + 1 < n {
        r.hand_on(a.state())?;
        Vec::new()
    } else {
        a.end_summary();
        a.candidates()
            .iter()
            .flat_map(|&(b, k)| {
                let mut e = (b as u64).to_le_bytes().to_vec();
                e.extend_from_slice(&k.to_le_bytes());
                e
            })
            .collect()
    };
    let all = r.last_to_all(last)?;
    if me + 1 < n {
        let kept = all
            .chunks_exact(16)
            .map(|e| {
                let b = u64::from_le_bytes(e[..8].try_into().expect("8 bytes")) as usize;
                (b, u64::from_le_bytes(e[8..].try_into().expect("8 bytes")))
            })
            .collect();
        a.end_summary();
        a.set_candidates(kept);
    }
    Ok(())
}

/// Where the time of the streamed passes went (wall seconds).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct StreamTimes {
    /// Reading and decoding slabs (all passes).
    pub read: f64,
    /// Value range and gradient maximum (passes 0 and 1, reads excluded).
    pub features: f64,
    /// Features and histogram (pass 2, reads and atom summaries excluded).
    pub histogram: f64,
    /// Atom summary and exact counts (pass 2's summaries and pass 3, reads excluded).
    pub atoms: f64,
    /// GPU milliseconds of the feature passes (timestamp queries; 0 on the CPU).
    pub gpu_ms: f64,
    /// Passes over the volume.
    pub passes: u32,
}

/// Results of [`stream_histogram`].
#[derive(Clone, Debug)]
pub struct Streamed {
    /// The normalization.
    pub norm: Normalization,
    /// The histogram with per-bin moments.
    pub hist: Histogram2D,
    /// The atoms (empty unless asked).
    pub atoms: Vec<Atom>,
    /// Valid voxels.
    pub voxels: u64,
    /// Slabs per pass.
    pub slabs: usize,
    /// Where the time went.
    pub times: StreamTimes,
}

/// A source that times its reads.
pub(crate) struct Timed<'s> {
    pub(crate) inner: &'s mut dyn SlabSource,
    pub(crate) seconds: f64,
}

impl SlabSource for Timed<'_> {
    fn dims(&self) -> [usize; 3] {
        self.inner.dims()
    }
    fn spacing(&self) -> [f64; 3] {
        self.inner.spacing()
    }
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn voxel_type(&self) -> VoxelType {
        self.inner.voxel_type()
    }
    fn kind(&self) -> &'static str {
        self.inner.kind()
    }
    fn in_core(&self) -> bool {
        self.inner.in_core()
    }
    fn read_layers(&mut self, z0: usize, z1: usize) -> crate::volume::Result<Volume> {
        let t = Instant::now();
        let r = self.inner.read_layers(z0, z1);
        self.seconds += t.elapsed().as_secs_f64();
        r
    }
}

/// Layers per CPU slab for `dims`: [`SLAB_VOXELS`] voxels' worth, and at least one layer per
/// CPU thread (the passes split a slab's layers among the threads).
pub fn cpu_slab_layers(dims: [usize; 3], forced: Option<usize>) -> usize {
    let layer = (dims[0] * dims[1]).max(1);
    let threads = std::thread::available_parallelism().map_or(1, usize::from);
    forced
        .unwrap_or((SLAB_VOXELS / layer).max(threads))
        .clamp(1, dims[2].max(1))
}

/// Pass 0: value range over the valid voxels of layers `[za, zb)` and their number.
fn range_pass(
    src: &mut Timed<'_>,
    layers: usize,
    (za, zb): (usize, usize),
) -> Result<(f64, f64, u64), FeatureError> {
    let (mut lo, mut hi, mut valid) = (f64::INFINITY, f64::NEG_INFINITY, 0u64);
    let mut z0 = za;
    while z0 < zb {
        let z1 = (z0 + layers).min(zb);
        let s = src.read_layers(z0, z1)?;
        let (a, b) = s.value_range();
        lo = lo.min(a);
        hi = hi.max(b);
        valid += (s.len() - s.invalid_count()) as u64;
        z0 = z1;
    }
    Ok((lo, hi, valid))
}

/// Each CPU slab of a pass over layers `[za, zb)`: (slab volume with ghosts, its validity,
/// bz0, z0, z1).
pub(crate) fn cpu_slabs(
    src: &mut Timed<'_>,
    layers: usize,
    (za, zb): (usize, usize),
    mut f: impl FnMut(&Volume, Option<&[bool]>, usize, usize, usize) -> Result<(), FeatureError>,
) -> Result<usize, FeatureError> {
    let nz = src.dims()[2];
    let mut z0 = za;
    let mut n = 0;
    while z0 < zb {
        let z1 = (z0 + layers).min(zb);
        let (bz0, bz1) = (z0.saturating_sub(1), (z1 + 1).min(nz));
        let s = src.read_layers(bz0, bz1)?;
        let valid = s.validity();
        f(&s, valid.as_deref(), bz0, z0, z1)?;
        z0 = z1;
        n += 1;
    }
    Ok(n)
}

/// `f` over the layers `[z0, z1)` cut into contiguous runs, one per CPU thread (one run when
/// there is one thread or one layer), results in layer order. Every voxel's arithmetic is
/// independent of the cut, so the streamed CPU passes give the same bits on any machine.
pub(crate) fn par_layers<T: Send>(
    z0: usize,
    z1: usize,
    f: impl Fn(usize, usize) -> T + Sync,
) -> Vec<T> {
    let threads = std::thread::available_parallelism()
        .map_or(1, usize::from)
        .min(z1.saturating_sub(z0))
        .max(1);
    if threads == 1 {
        return vec![f(z0, z1)];
    }
    let n = z1 - z0;
    let cut = |t: usize| z0 + n * t / threads;
    std::thread::scope(|sc| {
        let f = &f;
        let runs: Vec<_> = (0..threads)
            .map(|t| sc.spawn(move || f(cut(t), cut(t + 1))))
            .collect();
        runs.into_iter()
            .map(|h| h.join().expect("a feature thread panicked"))
            .collect()
    })
}

/// One slab as the CPU passes see it: its voxels (layers `bz0 ..` of an `nz`-layer volume,
/// ghost layers included) and which are valid.
#[derive(Clone, Copy)]
pub(crate) struct CpuSlab<'a> {
    pub(crate) s: &'a Volume,
    pub(crate) valid: Option<&'a [bool]>,
    pub(crate) bz0: usize,
    pub(crate) nz: usize,
}

impl CpuSlab<'_> {
    /// value' and |∇value'| of layers `[z0, z1)` ([`raw_layers_f64`]) in `norm`'s features,
    /// every voxel ((0, 0) for missing ones), on one thread.
    fn features_serial(&self, z0: usize, z1: usize, norm: &Normalization) -> Vec<[f64; 2]> {
        let (vals, grad, _) = raw_layers_f64(
            self.s, self.valid, self.bz0, z0, z1, self.nz, norm.vmin, norm.vmax,
        );
        scale_features(&vals, &grad, norm)
    }

    /// The valid voxels of `f`, the features of layers `[z0, ..)`.
    fn keep_valid(&self, z0: usize, f: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
        match self.valid {
            None => f,
            Some(m) => {
                let off = (z0 - self.bz0) * self.s.dims[0] * self.s.dims[1];
                f.into_iter()
                    .enumerate()
                    .filter(|(i, _)| m[off + i])
                    .map(|(_, x)| x)
                    .collect()
            }
        }
    }

    /// max |∇value'| over the valid voxels of layers `[z0, z1)`, on every CPU thread.
    pub(crate) fn gradient_max(&self, z0: usize, z1: usize, lo: f64, hi: f64) -> f64 {
        par_layers(z0, z1, |a, b| {
            raw_layers_f64(self.s, self.valid, self.bz0, a, b, self.nz, lo, hi).2
        })
        .into_iter()
        .fold(0.0, f64::max)
    }

    /// The features of every voxel of layers `[z0, z1)`, (0, 0) for missing ones (the
    /// layout of a device feature slab), on every CPU thread.
    pub(crate) fn features_all(&self, z0: usize, z1: usize, norm: &Normalization) -> Vec<[f64; 2]> {
        par_layers(z0, z1, |a, b| self.features_serial(a, b, norm)).concat()
    }

    /// The valid voxels' features of layers `[z0, z1)`, on every CPU thread.
    pub(crate) fn features(&self, z0: usize, z1: usize, norm: &Normalization) -> Vec<[f64; 2]> {
        let mut parts = par_layers(z0, z1, |a, b| {
            self.keep_valid(a, self.features_serial(a, b, norm))
        });
        if parts.len() == 1 {
            return parts.pop().unwrap_or_default();
        }
        parts.concat()
    }

    /// [`CpuSlab::features`], also added to the fixed-point histogram `h` (each thread fills
    /// a histogram of its own; the exact integer sums are then added).
    pub(crate) fn features_into(
        &self,
        z0: usize,
        z1: usize,
        norm: &Normalization,
        h: &mut FixedHistogram,
    ) -> Vec<[f64; 2]> {
        let bins = h.bins();
        let parts = par_layers(z0, z1, |a, b| {
            let f = self.keep_valid(a, self.features_serial(a, b, norm));
            let mut hh = FixedHistogram::new(bins);
            for x in &f {
                hh.add(*x);
            }
            (f, hh)
        });
        let mut out = Vec::with_capacity(parts.iter().map(|p| p.0.len()).sum());
        for (f, hh) in parts {
            h.merge(&hh);
            out.extend_from_slice(&f);
        }
        out
    }
}

/// The points of a read-back slab whose voxel is valid (`valid`: per voxel, `None` = all).
pub(crate) fn keep_valid(points: Vec<[f32; 2]>, valid: Option<&[bool]>) -> Vec<[f32; 2]> {
    match valid {
        None => points,
        Some(m) => points
            .into_iter()
            .zip(m)
            .filter(|(_, &ok)| ok)
            .map(|(p, _)| p)
            .collect(),
    }
}

pub(crate) fn to_f32(f: &[[f64; 2]]) -> Vec<[f32; 2]> {
    f.iter().map(|x| [x[0] as f32, x[1] as f32]).collect()
}

/// Reads a device feature slab back.
pub(crate) fn read_slab(
    ctx: &Context,
    buf: &Buffer,
    voxels: u64,
) -> Result<Vec<[f32; 2]>, FeatureError> {
    let bytes = ctx.read_buffer(buf, 0, 8 * voxels)?;
    Ok(bytemuck::cast_slice::<u8, f32>(&bytes)
        .chunks_exact(2)
        .map(|p| [p[0], p[1]])
        .collect())
}

pub(crate) fn gpu_opts(
    o: &StreamOptions,
    bins: Option<[usize; 2]>,
    gmax: Option<f64>,
) -> FeatureOptions {
    FeatureOptions {
        bins,
        image: None,
        keep_features: false,
        value_range: None,
        gradient_max: gmax,
        workgroups: o.workgroups,
        max_slab_bytes: o.max_slab_bytes,
    }
}

/// Streams `src` for its normalization, histogram and atoms, on the GPU (`ctx`) or the CPU
/// (see the module docs).
///
/// # Errors
/// Read errors, a constant volume or bad range, GPU failures.
pub fn stream_histogram(
    ctx: Option<&Context>,
    src: &mut dyn SlabSource,
    o: &StreamOptions,
) -> Result<Streamed, FeatureError> {
    stream_histogram_reduced(ctx, src, o, &Local)
}

/// [`stream_histogram`] over the layers `r` owns, with every partial result combined across
/// processes by `r` (a distributed run): each pass ends in one reduction, so every process
/// returns the whole volume's normalization, histogram and atoms. With exact integer sums
/// (the GPU histogram, counts) the results do not depend on the split; atom candidates are
/// the union of every process's nominations, counted exactly over the whole volume.
///
/// # Errors
/// As [`stream_histogram`]; failed exchanges.
pub fn stream_histogram_reduced(
    ctx: Option<&Context>,
    src: &mut dyn SlabSource,
    o: &StreamOptions,
    r: &dyn Reduce,
) -> Result<Streamed, FeatureError> {
    let ctx = ctx.filter(|_| !o.host_passes);
    let mut src = Timed {
        inner: src,
        seconds: 0.0,
    };
    let dims = src.dims();
    let nz = dims[2];
    let own = r.layers(nz);
    let span = own.unwrap_or((0, nz));
    let layers = cpu_slab_layers(dims, o.slab_layers);
    let mut times = StreamTimes::default();
    let t0 = Instant::now();
    let (lo, hi, local_voxels) = range_pass(&mut src, layers, span)?;
    let mut ext = [lo, -hi];
    r.min_f64(&mut ext)?;
    let (lo, hi) = (ext[0], -ext[1]);
    let mut count = [local_voxels];
    r.sum_u64(&mut count)?;
    let voxels = count[0];
    let (lo, hi) = match o.value_range {
        Some((a, b)) => check_range(src.name(), a, b)?,
        None if voxels == 0 => {
            return Err(FeatureError::AllMissing {
                file: src.name().to_string(),
            })
        }
        None => check_range(src.name(), lo, hi)?,
    };
    times.passes = 1;
    // The atom finder sees the whole volume's vectors in order: several processes keep the
    // sampled vectors of their own layers and run the summary in turn
    // ([`pipelined_summary`]), starting at their first vector's index.
    let dist = r.processes() > 1;
    let first: u64 = if dist && o.atoms {
        let all = r.all_gather(local_voxels.to_le_bytes().to_vec())?;
        all[..r.rank()]
            .iter()
            .map(|b| u64::from_le_bytes(b[..8].try_into().unwrap_or([0; 8])))
            .sum()
    } else {
        0
    };
    let mut sampled: Vec<[f32; 2]> = Vec::new();
    let mut seen = 0u64;
    let mut atoms = o.atoms.then(|| AtomStream::new(voxels, o.bins));
    let mut summarize = |a: &mut AtomStream, pts: &[[f32; 2]]| {
        if dist {
            for p in pts {
                if a.is_sampled(first + seen) {
                    sampled.push(*p);
                }
                seen += 1;
            }
        } else {
            a.summarize(pts);
        }
    };
    let (norm, hist, slabs);
    match ctx {
        Some(c) => {
            let gmax = match o.gradient_max {
                Some(g) => g,
                None => {
                    let g = stream_features_gpu_layers(
                        c,
                        &mut src,
                        &gpu_opts(o, None, None),
                        lo,
                        hi,
                        own,
                        None,
                    )?;
                    times.passes += 1;
                    times.gpu_ms += g.timings.total_ms();
                    let mut m = [g.norm.gmax];
                    r.max_f64(&mut m)?;
                    m[0]
                }
            };
            // The atom summary reads each slab's features back.
            let tp = Instant::now();
            let mut atom_s = 0.0;
            let mut sum = |ctx: &Context, b: &Buffer, _first: u64, n: u64, v: Option<&[bool]>| {
                if let Some(a) = atoms.as_mut() {
                    let t = Instant::now();
                    summarize(a, &keep_valid(read_slab(ctx, b, n)?, v));
                    atom_s += t.elapsed().as_secs_f64();
                }
                Ok(())
            };
            let g = stream_features_gpu_layers(
                c,
                &mut src,
                &gpu_opts(o, Some(o.bins), Some(gmax)),
                lo,
                hi,
                own,
                Some(&mut sum),
            )?;
            times.passes += 1;
            times.gpu_ms += g.timings.total_ms();
            times.histogram = tp.elapsed().as_secs_f64() - atom_s;
            times.atoms = atom_s;
            norm = g.norm;
            let words = g
                .histogram_words
                .unwrap_or_else(|| vec![0; 12 * o.bins[0] * o.bins[1]]);
            hist = reduce_histogram(r, words, o.bins)?;
            slabs = g.slabs;
            if let Some(a) = atoms.as_mut() {
                if dist {
                    pipelined_summary(r, a, first, local_voxels, &sampled)?;
                } else {
                    a.end_summary();
                }
                let t = Instant::now();
                let mut count =
                    |ctx: &Context, b: &Buffer, _first: u64, n: u64, v: Option<&[bool]>| {
                        a.count(&keep_valid(read_slab(ctx, b, n)?, v));
                        Ok(())
                    };
                let g2 = stream_features_gpu_layers(
                    c,
                    &mut src,
                    &gpu_opts(o, None, Some(norm.gmax)),
                    lo,
                    hi,
                    own,
                    Some(&mut count),
                )?;
                times.passes += 1;
                times.gpu_ms += g2.timings.total_ms();
                times.atoms += t.elapsed().as_secs_f64();
            }
        }
        None => {
            let gmax = match o.gradient_max {
                Some(g) => g,
                None => {
                    let mut m = 0.0f64;
                    cpu_slabs(&mut src, layers, span, |s, v, bz0, z0, z1| {
                        let slab = CpuSlab {
                            s,
                            valid: v,
                            bz0,
                            nz,
                        };
                        m = m.max(slab.gradient_max(z0, z1, lo, hi));
                        Ok(())
                    })?;
                    times.passes += 1;
                    let mut g = [m];
                    r.max_f64(&mut g)?;
                    g[0]
                }
            };
            times.features = t0.elapsed().as_secs_f64();
            norm = Normalization {
                vmin: lo,
                vmax: hi,
                gmax,
                y_range: None,
            };
            let tp = Instant::now();
            let mut h = FixedHistogram::new(o.bins);
            let mut atom_s = 0.0;
            slabs = cpu_slabs(&mut src, layers, span, |s, v, bz0, z0, z1| {
                let slab = CpuSlab {
                    s,
                    valid: v,
                    bz0,
                    nz,
                };
                let f = slab.features_into(z0, z1, &norm, &mut h);
                if let Some(a) = atoms.as_mut() {
                    let t = Instant::now();
                    summarize(a, &to_f32(&f));
                    atom_s += t.elapsed().as_secs_f64();
                }
                Ok(())
            })?;
            times.passes += 1;
            times.histogram = tp.elapsed().as_secs_f64() - atom_s;
            times.atoms = atom_s;
            hist = reduce_histogram(r, h.words(), o.bins)?;
            if let Some(a) = atoms.as_mut() {
                if dist {
                    pipelined_summary(r, a, first, local_voxels, &sampled)?;
                } else {
                    a.end_summary();
                }
                let t = Instant::now();
                cpu_slabs(&mut src, layers, span, |s, v, bz0, z0, z1| {
                    let slab = CpuSlab {
                        s,
                        valid: v,
                        bz0,
                        nz,
                    };
                    a.count(&to_f32(&slab.features(z0, z1, &norm)));
                    Ok(())
                })?;
                times.passes += 1;
                times.atoms += t.elapsed().as_secs_f64();
            }
        }
    }
    if ctx.is_some() {
        times.features = (t0.elapsed().as_secs_f64() - times.histogram - times.atoms).max(0.0);
    }
    if let Some(a) = atoms.as_mut() {
        let (exact, total) = a.counts_mut();
        if r.processes() > 1 {
            r.sum_u64(exact)?;
            r.sum_u64(total)?;
        }
    }
    let atoms = atoms
        .map(|a| a.finish(ATOM_MIN_SHARE * voxels as f64))
        .unwrap_or_default();
    // Reads are part of every pass: report them apart.
    let read = src.seconds;
    let total = t0.elapsed().as_secs_f64();
    let busy = times.features + times.histogram + times.atoms;
    if busy > 0.0 {
        let f = ((total - read) / busy).max(0.0);
        times.features *= f;
        times.histogram *= f;
        times.atoms *= f;
    }
    times.read = read;
    Ok(Streamed {
        norm,
        hist,
        atoms,
        voxels,
        slabs,
        times,
    })
}
