//! The data EM runs on, behind one trait: [`EmData`] does the E-step and the reductions
//! (sufficient statistics about per-component shifts), so the EM driver, k-means++ and greedy
//! EM never touch individual data items. CPU implementations: [`PointData`] (feature vectors,
//! optionally weighted) and [`GroupedData`] (the non-empty bins of a [`Histogram2D`], each a
//! group with count, mean and covariance; Verbeek, Nunnink & Vlassis 2006). The GPU
//! implementation (`gmm::gpu`) implements the same trait.
//!
//! Kernels work on structure-of-arrays blocks with [`super::fastmath`], so the loops over
//! items vectorize. [`GroupedData`]'s E-step and candidate passes run their blocks on up to
//! `VOXMIX_THREADS` (default: all cores) threads and reduce the per-block partial sums in block
//! order, so results are bit-identical for any thread count.

use super::error::{GmmError, Result};
use super::fastmath::{self, madd};
use super::gaussian::{Gaussian2, Mixture, LN_2PI};
use crate::features::{Atom, Histogram2D};

/// Sufficient statistics of one E-step, accumulated about a shift per component
/// (the component's current mean), so that covariances never come from E[x²] − E[x]².
#[derive(Clone, Debug, PartialEq)]
pub struct SuffStats {
    /// n_j = Σ_i w_i r_ij.
    pub n: Vec<f64>,
    /// s_j = Σ_i w_i r_ij (x_i − shift_j).
    pub s: Vec<[f64; 2]>,
    /// m_j = Σ_i w_i r_ij (x_i − shift_j)(x_i − shift_j)ᵀ as [xx, xy, yy] (for groups plus the
    /// within-group scatter n_g C_g).
    pub m: Vec<[f64; 3]>,
    /// Σ_i w_i ln p(x_i) (points) or the lower bound Σ_g n_g ln Σ_j exp(…) (groups), at the
    /// mixture the statistics were computed with.
    pub loglik: f64,
    /// Σ_i w_i.
    pub weight: f64,
}

impl SuffStats {
    /// Zeroed statistics for `k` components.
    pub fn zeros(k: usize) -> Self {
        Self {
            n: vec![0.0; k],
            s: vec![[0.0; 2]; k],
            m: vec![[0.0; 3]; k],
            loglik: 0.0,
            weight: 0.0,
        }
    }
    /// Number of components.
    pub fn k(&self) -> usize {
        self.n.len()
    }
    /// Adds another set (e.g. a partial sum of a block).
    pub fn add(&mut self, o: &Self) {
        for j in 0..self.k() {
            self.n[j] += o.n[j];
            for d in 0..2 {
                self.s[j][d] += o.s[j][d];
            }
            for d in 0..3 {
                self.m[j][d] += o.m[j][d];
            }
        }
        self.loglik += o.loglik;
        self.weight += o.weight;
    }
}

/// An insertion candidate of greedy EM: the mixture (1 − alpha)·p_old + alpha·comp, with p_old
/// fixed by [`EmData::set_fixed`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Candidate {
    /// Weight of the new component, in (0, 1).
    pub alpha: f64,
    /// The new component.
    pub comp: Gaussian2,
}

/// Data that EM can fit: E-step plus reductions, and what k-means++ and greedy EM need.
///
/// Which driver uses what: [`crate::gmm::em`] only `accumulate` (plus `set_fixed` and
/// `worst_explained` when a component dies under [`crate::gmm::EmptyPolicy::Reseed`]);
/// [`crate::gmm::fit`] adds `d2_sample`; [`crate::gmm::greedy_em`] and
/// [`crate::gmm::add_components`] use everything. An implementation that cannot offer a
/// method (yet) may return [`GmmError::Device`] saying so.
///
/// All per-item quantities are per unit weight; items of zero weight count as absent.
/// For grouped data "ln p(x_i)" reads as the group's bound term
/// ln Σ_j π_j exp(ln N(x̄_g | μ_j, Σ_j) − ½ tr(Σ_j⁻¹ C_g)).
pub trait EmData {
    /// "voxels" or "histogram" (for the model file's `fit.data`).
    fn kind(&self) -> &'static str;
    /// Σ_i w_i.
    fn total_weight(&self) -> f64;
    /// Relative rounding noise of the mean log-likelihood this implementation computes: a
    /// decrease between EM iterations larger than this · (1 + |ℓ|) is reported as a warning.
    /// f64 sums stay far below the default; f32 device reductions need more.
    fn loglik_rounding(&self) -> f64 {
        super::em::DECREASE_TOL
    }
    /// E-step at `mix` and reductions about `shifts` (one per component). Every caller in
    /// this crate passes `shifts == mix.means()`, so an implementation (e.g. the GPU pass,
    /// whose shift is the mean) may reject other shifts with an error.
    ///
    /// # Errors
    /// Device failures (GPU implementations) or non-finite results.
    fn accumulate(&mut self, mix: &Mixture, shifts: &[[f64; 2]]) -> Result<SuffStats>;
    /// k-means++ (D²) sampling: the position of item i chosen with probability
    /// ∝ w_i · min_c |x_i − c|² (∝ w_i if `centres` is empty) at cumulative fraction `u` ∈ [0, 1).
    /// `None` if every item of positive weight sits on a centre.
    ///
    /// # Errors
    /// Device failures.
    fn d2_sample(&mut self, centres: &[[f64; 2]], u: f64) -> Result<Option<[f64; 2]>>;
    /// Stores ln p_old(x_i) of `mix` per item (for [`EmData::worst_explained`] and
    /// [`EmData::accumulate_candidates`]); returns the mean per unit weight.
    ///
    /// # Errors
    /// Device failures.
    fn set_fixed(&mut self, mix: &Mixture) -> Result<f64>;
    /// Positions of up to `count` items of positive weight with the lowest stored ln p_old, each
    /// at least `min_sep` (Euclidean) from those chosen before it.
    ///
    /// # Errors
    /// [`GmmError::InvalidData`] if [`EmData::set_fixed`] was not called.
    fn worst_explained(&mut self, count: usize, min_sep: f64) -> Result<Vec<[f64; 2]>>;
    /// Partial EM statistics for each candidate against the fixed mixture: per candidate a
    /// one-component [`SuffStats`] with r_i = α φ(x_i) / ((1−α) p_old(x_i) + α φ(x_i)), shift =
    /// the candidate's mean, and `loglik` = Σ_i w_i ln((1−α) p_old(x_i) + α φ(x_i)).
    ///
    /// # Errors
    /// As [`EmData::worst_explained`].
    fn accumulate_candidates(&mut self, cands: &[Candidate]) -> Result<Vec<SuffStats>>;
}

/// A feature vector type [`PointData`] can read.
pub trait FeaturePoint: Copy + Send + Sync {
    /// The vector in f64.
    fn xy(&self) -> [f64; 2];
}
impl FeaturePoint for [f32; 2] {
    #[inline(always)]
    fn xy(&self) -> [f64; 2] {
        [f64::from(self[0]), f64::from(self[1])]
    }
}
impl FeaturePoint for [f64; 2] {
    #[inline(always)]
    fn xy(&self) -> [f64; 2] {
        *self
    }
}

/// Per-component constants of the E-step kernel.
#[derive(Clone, Copy, Debug)]
struct Terms {
    mx: f64,
    my: f64,
    a: f64,
    b: f64,
    c: f64,
    /// ln π − ln 2π − ½ ln det Σ.
    c0: f64,
    /// ½ Σ⁻¹ as xx, 2xy, yy (for ½ tr(Σ⁻¹ C)).
    hxx: f64,
    hxy2: f64,
    hyy: f64,
    /// Smallest eigenvalue of Σ⁻¹ (1 / largest of Σ), for distance bounds.
    pmin: f64,
}

impl Terms {
    fn new(g: &Gaussian2, ln_w: f64) -> Self {
        let [a, b, c] = g.prec_chol();
        let p = g.precision();
        Self {
            mx: g.mean[0],
            my: g.mean[1],
            a,
            b,
            c,
            c0: ln_w - LN_2PI - 0.5 * g.log_det(),
            hxx: 0.5 * p[0],
            hxy2: p[1],
            hyy: 0.5 * p[2],
            pmin: 1.0 / g.eigen().0,
        }
    }
    fn of(mix: &Mixture) -> Vec<Self> {
        mix.weights
            .iter()
            .zip(&mix.comps)
            .map(|(w, g)| Terms::new(g, w.ln()))
            .collect()
    }
}

/// A structure-of-arrays block of items.
struct Block<'a> {
    x: &'a [f64],
    y: &'a [f64],
    w: &'a [f64],
    /// Within-group covariances (grouped data only).
    c: Option<[&'a [f64]; 3]>,
}

impl Block<'_> {
    /// Items `[lo, hi)`.
    fn sub(&self, lo: usize, hi: usize) -> Block<'_> {
        Block {
            x: &self.x[lo..hi],
            y: &self.y[lo..hi],
            w: &self.w[lo..hi],
            c: self.c.map(|[a, b, c]| [&a[lo..hi], &b[lo..hi], &c[lo..hi]]),
        }
    }
}

/// Items per sub-block of grouped data: the unit of the bounding-box skip.
const SUB: usize = 32;
/// Groups per block of [`GroupedData`]'s kernels: 64 sub-blocks.
const GBLOCK: usize = 64 * SUB;

/// Runs of consecutive set bits of `mask` as item ranges `[lo, hi)` clipped to `n`
/// (bit b = items `[b·SUB, (b+1)·SUB)`, so a mask covers at most 64·SUB items);
/// `None` = the single range `[0, n)`.
fn runs(mask: Option<u64>, n: usize) -> impl Iterator<Item = (usize, usize)> {
    let (mut m, mut whole) = match mask {
        Some(m) => {
            debug_assert!(n <= 64 * SUB, "a mask covers at most 64 sub-blocks");
            let nsb = n.div_ceil(SUB).min(64);
            (if nsb < 64 { m & ((1u64 << nsb) - 1) } else { m }, false)
        }
        None => (0, n > 0),
    };
    std::iter::from_fn(move || {
        if whole {
            whole = false;
            return Some((0, n));
        }
        if m == 0 {
            return None;
        }
        let lo = m.trailing_zeros() as usize;
        let len = (m >> lo).trailing_ones() as usize;
        m &= !(((1u128 << (lo + len)) - 1) as u64);
        Some((lo * SUB, ((lo + len) * SUB).min(n)))
    })
}

/// out_i = ln π + ln N(x_i) [− ½ tr(Σ⁻¹ C_i)].
#[inline(always)]
fn log_comp<const F: bool>(t: &Terms, bl: &Block, out: &mut [f64]) {
    let n = out.len();
    let (x, y) = (&bl.x[..n], &bl.y[..n]);
    match bl.c {
        None => {
            for ((o, &xi), &yi) in out.iter_mut().zip(x).zip(y) {
                let dx = xi - t.mx;
                let dy = yi - t.my;
                let z1 = t.a * dx;
                let z2 = madd::<F>(t.b, dx, t.c * dy);
                *o = madd::<F>(-0.5, madd::<F>(z1, z1, z2 * z2), t.c0);
            }
        }
        Some([cxx, cxy, cyy]) => {
            let (cxx, cxy, cyy) = (&cxx[..n], &cxy[..n], &cyy[..n]);
            for i in 0..n {
                let dx = x[i] - t.mx;
                let dy = y[i] - t.my;
                let z1 = t.a * dx;
                let z2 = madd::<F>(t.b, dx, t.c * dy);
                let tr = madd::<F>(t.hxx, cxx[i], madd::<F>(t.hxy2, cxy[i], t.hyy * cyy[i]));
                out[i] = madd::<F>(-0.5, madd::<F>(z1, z1, z2 * z2), t.c0) - tr;
            }
        }
    }
}

/// Lanes of the chunked reductions (one AVX2 register of f64).
const L: usize = 4;

/// Σ_i a_i b_i in 8 independent lanes (vectorizes; pairwise-ish, so also more accurate).
#[inline(always)]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let ca = a.chunks_exact(8);
    let cb = b.chunks_exact(8);
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    let mut acc = [0.0f64; 8];
    for (x, y) in ca.zip(cb) {
        for t in 0..8 {
            acc[t] += x[t] * y[t];
        }
    }
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7])) + tail
}

/// Accumulates Σ rw, Σ rw·d, Σ rw·d dᵀ (+ Σ rw·C for groups) with rw_i = e_i·scale_i and
/// d = x − shift, in `L` lanes; returns [n, sx, sy, mxx, mxy, myy]. Chunks with all e_i = 0
/// are skipped.
#[inline(always)]
fn reduce<const F: bool>(e: &[f64], scale: &[f64], bl: &Block, shift: [f64; 2]) -> [f64; 6] {
    let n = e.len();
    let ch = n / L * L;
    let mut a = [[0.0f64; L]; 6];
    let scale = &scale[..n];
    let (x, y) = (&bl.x[..n], &bl.y[..n]);
    let lane = |v: &[f64]| -> [f64; L] { v.try_into().expect("chunks_exact yields L items") };
    match bl.c {
        None => {
            for (((e, sc), x), y) in e[..ch]
                .chunks_exact(L)
                .zip(scale[..ch].chunks_exact(L))
                .zip(x[..ch].chunks_exact(L))
                .zip(y[..ch].chunks_exact(L))
            {
                let (e, sc, x, y) = (lane(e), lane(sc), lane(x), lane(y));
                if e == [0.0; L] {
                    continue;
                }
                let mut r = [0.0f64; L];
                for t in 0..L {
                    r[t] = e[t] * sc[t];
                }
                for t in 0..L {
                    let dx = x[t] - shift[0];
                    let dy = y[t] - shift[1];
                    let rx = r[t] * dx;
                    let ry = r[t] * dy;
                    a[0][t] += r[t];
                    a[1][t] += rx;
                    a[2][t] += ry;
                    a[3][t] = madd::<F>(rx, dx, a[3][t]);
                    a[4][t] = madd::<F>(rx, dy, a[4][t]);
                    a[5][t] = madd::<F>(ry, dy, a[5][t]);
                }
            }
        }
        Some([cxx, cxy, cyy]) => {
            let (cxx, cxy, cyy) = (&cxx[..ch], &cxy[..ch], &cyy[..ch]);
            for ((((((e, sc), x), y), c0), c1), c2) in e[..ch]
                .chunks_exact(L)
                .zip(scale[..ch].chunks_exact(L))
                .zip(x[..ch].chunks_exact(L))
                .zip(y[..ch].chunks_exact(L))
                .zip(cxx.chunks_exact(L))
                .zip(cxy.chunks_exact(L))
                .zip(cyy.chunks_exact(L))
            {
                let (e, sc, x, y) = (lane(e), lane(sc), lane(x), lane(y));
                let (c0, c1, c2) = (lane(c0), lane(c1), lane(c2));
                if e == [0.0; L] {
                    continue;
                }
                let mut r = [0.0f64; L];
                for t in 0..L {
                    r[t] = e[t] * sc[t];
                }
                for t in 0..L {
                    let dx = x[t] - shift[0];
                    let dy = y[t] - shift[1];
                    let rx = r[t] * dx;
                    let ry = r[t] * dy;
                    a[0][t] += r[t];
                    a[1][t] += rx;
                    a[2][t] += ry;
                    a[3][t] = madd::<F>(rx, dx, madd::<F>(r[t], c0[t], a[3][t]));
                    a[4][t] = madd::<F>(rx, dy, madd::<F>(r[t], c1[t], a[4][t]));
                    a[5][t] = madd::<F>(ry, dy, madd::<F>(r[t], c2[t], a[5][t]));
                }
            }
        }
    }
    let mut out = [0.0; 6];
    for (o, v) in out.iter_mut().zip(&a) {
        *o = (v[0] + v[1]) + (v[2] + v[3]);
    }
    for i in ch..n {
        let r = e[i] * scale[i];
        let dx = x[i] - shift[0];
        let dy = y[i] - shift[1];
        out[0] += r;
        out[1] += r * dx;
        out[2] += r * dy;
        out[3] += r * dx * dx;
        out[4] += r * dx * dy;
        out[5] += r * dy * dy;
        if let Some([cxx, cxy, cyy]) = bl.c {
            out[3] += r * cxx[i];
            out[4] += r * cxy[i];
            out[5] += r * cyy[i];
        }
    }
    out
}

fn add_reduced(acc: &mut SuffStats, j: usize, v: [f64; 6]) {
    acc.n[j] += v[0];
    acc.s[j][0] += v[1];
    acc.s[j][1] += v[2];
    acc.m[j][0] += v[3];
    acc.m[j][1] += v[4];
    acc.m[j][2] += v[5];
}

/// f_i ← exp_rel(f_i − m_i), s_i += f_i; chunks of `L` items that are all below the cutoff
/// (far from the component: most chunks, as items are ordered spatially) skip the exp.
#[inline(always)]
fn exp_rows<const F: bool>(f: &mut [f64], s: &mut [f64], m: &[f64]) {
    let n = f.len();
    let ch = n / L * L;
    for ((f, s), m) in f[..ch]
        .chunks_exact_mut(L)
        .zip(s[..ch].chunks_exact_mut(L))
        .zip(m[..ch].chunks_exact(L))
    {
        let mut far = true;
        for t in 0..L {
            far &= f[t] - m[t] < fastmath::EXP_REL_CUTOFF;
        }
        if far {
            f.fill(0.0);
            continue;
        }
        for t in 0..L {
            let e = fastmath::exp_rel::<F>(f[t] - m[t]);
            f[t] = e;
            s[t] += e;
        }
    }
    for i in ch..n {
        let e = fastmath::exp_rel::<F>(f[i] - m[i]);
        f[i] = e;
        s[i] += e;
    }
}

/// Reusable scratch buffers.
#[derive(Default, Debug, Clone)]
struct Scratch {
    f: Vec<f64>,
    mx: Vec<f64>,
    sum: Vec<f64>,
}

/// Runs `$body` compiled for AVX2+FMA when the CPU has them (detected once by std), else
/// for the baseline target: the kernels are `#[inline(always)]`, so they are compiled into
/// each variant.
macro_rules! dispatch {
    ($name:ident, $generic:ident, ($($arg:ident: $ty:ty),*) $(-> $ret:ty)?) => {
        fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) $(-> $ret)? {
                    $generic::<true>($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports the features `avx2` was compiled for (checked
                    // just above); the function itself is safe code.
                    return unsafe { avx2($($arg),*) };
                }
            }
            $generic::<false>($($arg),*)
        }
    };
}

dispatch!(estep_block, estep_block_g, (terms: &[Terms], shifts: &[[f64; 2]], bl: &Block, masks: Option<&[u64]>, sc: &mut Scratch, acc: &mut SuffStats));
dispatch!(logp_block, logp_block_g, (terms: &[Terms], bl: &Block, masks: Option<&[u64]>, sc: &mut Scratch, out: &mut [f64]));
dispatch!(candidate_block, candidate_block_g, (cand: &Candidate, bl: &Block, lold: &[f64], mask: Option<u64>, sc: &mut Scratch, acc: &mut SuffStats));

/// Full E-step over one block, adding into `acc`. `masks[j]` (if given) marks the
/// sub-blocks where component j can matter; elsewhere its responsibilities are exactly 0
/// under the [`fastmath::EXP_REL_CUTOFF`] (see [`GroupedData`]), so it is skipped.
#[inline(always)]
fn estep_block_g<const F: bool>(
    terms: &[Terms],
    shifts: &[[f64; 2]],
    bl: &Block,
    masks: Option<&[u64]>,
    sc: &mut Scratch,
    acc: &mut SuffStats,
) {
    let n = bl.x.len();
    let k = terms.len();
    let mask = |j: usize| masks.map(|m| m[j]);
    sc.f.resize(k * n, 0.0);
    sc.mx.resize(n, 0.0);
    sc.sum.resize(n, 0.0);
    let mx = &mut sc.mx[..n];
    mx.fill(f64::NEG_INFINITY);
    for (j, t) in terms.iter().enumerate() {
        let row = &mut sc.f[j * n..(j + 1) * n];
        for (lo, hi) in runs(mask(j), n) {
            log_comp::<F>(t, &bl.sub(lo, hi), &mut row[lo..hi]);
            for (m, &f) in mx[lo..hi].iter_mut().zip(&row[lo..hi]) {
                *m = if f > *m { f } else { *m };
            }
        }
    }
    let sum = &mut sc.sum[..n];
    sum.fill(0.0);
    for j in 0..k {
        let row = &mut sc.f[j * n..(j + 1) * n];
        for (lo, hi) in runs(mask(j), n) {
            exp_rows::<F>(&mut row[lo..hi], &mut sum[lo..hi], &mx[lo..hi]);
        }
    }
    // ln p_i (into `mx`) and the per-item scale w_i / Σ_j e_ij (into `sum`).
    for ((s, m), &w) in sum.iter_mut().zip(mx.iter_mut()).zip(&bl.w[..n]) {
        *m += fastmath::ln::<F>(*s);
        *s = w / *s;
    }
    acc.loglik += dot(mx, bl.w);
    for j in 0..k {
        let row = &sc.f[j * n..(j + 1) * n];
        for (lo, hi) in runs(mask(j), n) {
            let v = reduce::<F>(&row[lo..hi], &sum[lo..hi], &bl.sub(lo, hi), shifts[j]);
            add_reduced(acc, j, v);
        }
    }
}

/// ln p_i per item of a block into `out` (`masks` as in [`estep_block_g`]).
#[inline(always)]
fn logp_block_g<const F: bool>(
    terms: &[Terms],
    bl: &Block,
    masks: Option<&[u64]>,
    sc: &mut Scratch,
    out: &mut [f64],
) {
    let n = bl.x.len();
    let k = terms.len();
    let mask = |j: usize| masks.map(|m| m[j]);
    sc.f.resize(k * n, 0.0);
    let mx = &mut out[..n];
    mx.fill(f64::NEG_INFINITY);
    for (j, t) in terms.iter().enumerate() {
        let row = &mut sc.f[j * n..(j + 1) * n];
        for (lo, hi) in runs(mask(j), n) {
            log_comp::<F>(t, &bl.sub(lo, hi), &mut row[lo..hi]);
            for (m, &f) in mx[lo..hi].iter_mut().zip(&row[lo..hi]) {
                *m = if f > *m { f } else { *m };
            }
        }
    }
    sc.sum.resize(n, 0.0);
    let sum = &mut sc.sum[..n];
    sum.fill(0.0);
    for j in 0..k {
        let row = &mut sc.f[j * n..(j + 1) * n];
        for (lo, hi) in runs(mask(j), n) {
            exp_rows::<F>(&mut row[lo..hi], &mut sum[lo..hi], &mx[lo..hi]);
        }
    }
    for (m, s) in mx.iter_mut().zip(sum.iter()) {
        *m += fastmath::ln::<F>(*s);
    }
}

/// Partial-EM statistics of one candidate over one block; `lold` holds ln p_old per item.
/// Only the sub-blocks in `mask` are visited: the caller adds the others' exact
/// contribution (r = 0, l = ln(1−α) + ln p_old) from per-sub-block sums.
#[inline(always)]
fn candidate_block_g<const F: bool>(
    cand: &Candidate,
    bl: &Block,
    lold: &[f64],
    mask: Option<u64>,
    sc: &mut Scratch,
    acc: &mut SuffStats,
) {
    let n = bl.x.len();
    let t = Terms::new(&cand.comp, cand.alpha.ln());
    let l1a = (-cand.alpha).ln_1p();
    sc.f.resize(n, 0.0);
    sc.mx.resize(n, 0.0);
    for (lo, hi) in runs(mask, n) {
        let sub = bl.sub(lo, hi);
        let f = &mut sc.f[lo..hi];
        let lnew = &mut sc.mx[lo..hi];
        candidate_range::<F>(&t, l1a, &sub, &lold[lo..hi], f, lnew);
        acc.loglik += dot(lnew, sub.w);
        add_reduced(acc, 0, reduce::<F>(f, sub.w, &sub, cand.comp.mean));
    }
}

/// The per-item partial-EM math of [`candidate_block_g`] on one range: `f` holds the
/// candidate's log-density in, its responsibility out; `lnew` the new ln p.
#[inline(always)]
fn candidate_range<const F: bool>(
    t: &Terms,
    l1a: f64,
    bl: &Block,
    lold: &[f64],
    f: &mut [f64],
    lnew: &mut [f64],
) {
    let n = f.len();
    log_comp::<F>(t, bl, f);
    // l = ln(e^u + e^v) = max + ln(1 + e^−|u−v|); r = e^(v−l), one exp and one ln per item;
    // chunks where the candidate is negligible everywhere take the shortcut l = u, r = 0.
    // The per-chunk math runs on local arrays so that it vectorizes.
    let ch = n / L * L;
    for ((f, li), lo) in f[..ch]
        .chunks_exact_mut(L)
        .zip(lnew[..ch].chunks_exact_mut(L))
        .zip(lold[..ch].chunks_exact(L))
    {
        let mut u = [0.0f64; L];
        let mut d = [0.0f64; L];
        let mut far = true;
        for t in 0..L {
            u[t] = l1a + lo[t];
            d[t] = f[t] - u[t];
            far &= d[t] < fastmath::EXP_REL_CUTOFF;
        }
        if far {
            li.copy_from_slice(&u);
            f.fill(0.0);
            continue;
        }
        let mut lo_out = [0.0f64; L];
        let mut r_out = [0.0f64; L];
        for t in 0..L {
            let e = fastmath::exp_rel::<F>(-d[t].abs());
            let inv = 1.0 / (1.0 + e);
            let pos = d[t] > 0.0;
            lo_out[t] = (if pos { u[t] + d[t] } else { u[t] }) + fastmath::ln::<F>(1.0 + e);
            r_out[t] = if pos { inv } else { e * inv };
        }
        li.copy_from_slice(&lo_out);
        f.copy_from_slice(&r_out);
    }
    for i in ch..n {
        let u = l1a + lold[i];
        let d = f[i] - u;
        let e = fastmath::exp_rel::<F>(-d.abs());
        let inv = 1.0 / (1.0 + e);
        lnew[i] = (if d > 0.0 { f[i] } else { u }) + fastmath::ln::<F>(1.0 + e);
        f[i] = if d > 0.0 { inv } else { e * inv };
    }
}

fn check_mix(mix: &Mixture, shifts: &[[f64; 2]]) -> Result<()> {
    if shifts.len() != mix.k() {
        return Err(GmmError::InvalidData(format!(
            "{} shifts for {} components",
            shifts.len(),
            mix.k()
        )));
    }
    Ok(())
}

fn check_stats(st: &SuffStats) -> Result<()> {
    let finite = st.loglik.is_finite()
        && st.n.iter().all(|v| v.is_finite())
        && st.s.iter().flatten().all(|v| v.is_finite())
        && st.m.iter().flatten().all(|v| v.is_finite());
    if finite {
        Ok(())
    } else {
        Err(GmmError::InvalidData(
            "the E-step produced non-finite statistics".into(),
        ))
    }
}

/// Picks up to `count` items of positive weight with the lowest `lold`, separated by `min_sep`.
fn pick_worst(
    count: usize,
    min_sep: f64,
    lold: &[f64],
    w: impl Fn(usize) -> f64,
    pos: impl Fn(usize) -> [f64; 2],
) -> Vec<[f64; 2]> {
    let mut chosen: Vec<[f64; 2]> = Vec::new();
    let sep2 = min_sep * min_sep;
    while chosen.len() < count {
        let mut best: Option<(usize, f64)> = None;
        for (i, &l) in lold.iter().enumerate() {
            if best.is_some_and(|(_, b)| l >= b) || w(i) <= 0.0 {
                continue;
            }
            let p = pos(i);
            if chosen.iter().any(|c| {
                (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) < sep2.max(f64::MIN_POSITIVE)
            }) {
                continue;
            }
            best = Some((i, l));
        }
        match best {
            Some((i, _)) => chosen.push(pos(i)),
            None => break,
        }
    }
    chosen
}

/// Feature vectors with optional per-point weights.
#[derive(Debug)]
pub struct PointData<'a, P: FeaturePoint = [f32; 2]> {
    points: &'a [P],
    weights: Option<&'a [f64]>,
    total: f64,
    xs: Vec<f64>,
    ys: Vec<f64>,
    ws: Vec<f64>,
    sc: Scratch,
    lold: Option<Vec<f64>>,
}

/// Items per block of [`PointData`]'s kernels.
const BLOCK: usize = 2048;

impl<'a, P: FeaturePoint> PointData<'a, P> {
    /// Points with optional weights (one per point).
    ///
    /// # Errors
    /// [`GmmError::InvalidData`] for a non-finite coordinate, a negative or non-finite weight,
    /// a length mismatch, or zero total weight.
    pub fn new(points: &'a [P], weights: Option<&'a [f64]>) -> Result<Self> {
        if let Some((i, p)) = points
            .iter()
            .enumerate()
            .find(|(_, p)| !(p.xy()[0].is_finite() && p.xy()[1].is_finite()))
        {
            return Err(GmmError::InvalidData(format!(
                "feature vector {i} is {:?}; features must be finite",
                p.xy()
            )));
        }
        let total = match weights {
            Some(w) => {
                if w.len() != points.len() {
                    return Err(GmmError::InvalidData(format!(
                        "{} weights for {} points",
                        w.len(),
                        points.len()
                    )));
                }
                if let Some((i, v)) = w
                    .iter()
                    .enumerate()
                    .find(|(_, v)| !(v.is_finite() && **v >= 0.0))
                {
                    return Err(GmmError::InvalidData(format!(
                        "weight {i} is {v}; weights must be finite and ≥ 0"
                    )));
                }
                w.iter().sum()
            }
            None => points.len() as f64,
        };
        if !(total > 0.0 && total.is_finite()) {
            return Err(GmmError::InvalidData(format!(
                "total weight is {total}; need at least one point of positive weight"
            )));
        }
        Ok(Self {
            points,
            weights,
            total,
            xs: Vec::new(),
            ys: Vec::new(),
            ws: Vec::new(),
            sc: Scratch::default(),
            lold: None,
        })
    }

    /// Number of points.
    pub fn len(&self) -> usize {
        self.points.len()
    }
    /// True if there are no points.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    fn weight(&self, i: usize) -> f64 {
        self.weights.map_or(1.0, |w| w[i])
    }

    /// Fills the SoA buffers with block `[lo, hi)`.
    fn load(&mut self, lo: usize, hi: usize) {
        self.xs.clear();
        self.ys.clear();
        self.ws.clear();
        for p in &self.points[lo..hi] {
            let [x, y] = p.xy();
            self.xs.push(x);
            self.ys.push(y);
        }
        match self.weights {
            Some(w) => self.ws.extend_from_slice(&w[lo..hi]),
            None => self.ws.resize(hi - lo, 1.0),
        }
    }

    fn blocks(&self) -> impl Iterator<Item = (usize, usize)> {
        let n = self.points.len();
        (0..n.div_ceil(BLOCK)).map(move |b| (b * BLOCK, ((b + 1) * BLOCK).min(n)))
    }
}

impl<P: FeaturePoint> EmData for PointData<'_, P> {
    fn kind(&self) -> &'static str {
        "voxels"
    }
    fn total_weight(&self) -> f64 {
        self.total
    }
    fn accumulate(&mut self, mix: &Mixture, shifts: &[[f64; 2]]) -> Result<SuffStats> {
        check_mix(mix, shifts)?;
        let terms = Terms::of(mix);
        let mut acc = SuffStats::zeros(mix.k());
        let mut part = SuffStats::zeros(mix.k());
        let blocks: Vec<_> = self.blocks().collect();
        for (lo, hi) in blocks {
            self.load(lo, hi);
            part.n.fill(0.0);
            part.s.fill([0.0; 2]);
            part.m.fill([0.0; 3]);
            part.loglik = 0.0;
            let bl = Block {
                x: &self.xs,
                y: &self.ys,
                w: &self.ws,
                c: None,
            };
            estep_block(&terms, shifts, &bl, None, &mut self.sc, &mut part);
            acc.add(&part);
        }
        acc.weight = self.total;
        check_stats(&acc)?;
        Ok(acc)
    }
    fn d2_sample(&mut self, centres: &[[f64; 2]], u: f64) -> Result<Option<[f64; 2]>> {
        let d = |p: [f64; 2]| {
            if centres.is_empty() {
                1.0
            } else {
                centres
                    .iter()
                    .map(|c| (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2))
                    .fold(f64::INFINITY, f64::min)
            }
        };
        let total: f64 = (0..self.len())
            .map(|i| self.weight(i) * d(self.points[i].xy()))
            .sum();
        if !(total > 0.0) {
            return Ok(None);
        }
        let target = u.clamp(0.0, 1.0) * total;
        let mut cum = 0.0;
        let mut last = None;
        for i in 0..self.len() {
            let v = self.weight(i) * d(self.points[i].xy());
            if v > 0.0 {
                cum += v;
                last = Some(self.points[i].xy());
                if cum > target {
                    break;
                }
            }
        }
        Ok(last)
    }
    fn set_fixed(&mut self, mix: &Mixture) -> Result<f64> {
        let terms = Terms::of(mix);
        let mut lold = self.lold.take().unwrap_or_default();
        lold.resize(self.len(), 0.0);
        let blocks: Vec<_> = self.blocks().collect();
        let mut sum = 0.0;
        for (lo, hi) in blocks {
            self.load(lo, hi);
            let bl = Block {
                x: &self.xs,
                y: &self.ys,
                w: &self.ws,
                c: None,
            };
            logp_block(&terms, &bl, None, &mut self.sc, &mut lold[lo..hi]);
            sum += lold[lo..hi]
                .iter()
                .zip(&self.ws)
                .map(|(l, w)| l * w)
                .sum::<f64>();
        }
        self.lold = Some(lold);
        Ok(sum / self.total)
    }
    fn worst_explained(&mut self, count: usize, min_sep: f64) -> Result<Vec<[f64; 2]>> {
        let lold = self
            .lold
            .as_ref()
            .ok_or_else(|| GmmError::InvalidData("worst_explained before set_fixed".into()))?;
        Ok(pick_worst(
            count,
            min_sep,
            lold,
            |i| self.weight(i),
            |i| self.points[i].xy(),
        ))
    }
    fn accumulate_candidates(&mut self, cands: &[Candidate]) -> Result<Vec<SuffStats>> {
        let lold = self.lold.take().ok_or_else(|| {
            GmmError::InvalidData("accumulate_candidates before set_fixed".into())
        })?;
        let mut out = vec![SuffStats::zeros(1); cands.len()];
        let blocks: Vec<_> = self.blocks().collect();
        for (lo, hi) in blocks {
            self.load(lo, hi);
            let bl = Block {
                x: &self.xs,
                y: &self.ys,
                w: &self.ws,
                c: None,
            };
            for (c, acc) in cands.iter().zip(out.iter_mut()) {
                candidate_block(c, &bl, &lold[lo..hi], None, &mut self.sc, acc);
            }
        }
        self.lold = Some(lold);
        for o in &mut out {
            o.weight = self.total;
            check_stats(o)?;
        }
        Ok(out)
    }
}

/// Grouped data: the non-empty bins of a histogram, each with its count n_g, mean x̄_g and
/// covariance C_g. The E-step evaluates components at x̄_g with the correction
/// −½ tr(Σ_j⁻¹ C_g) (Verbeek, Nunnink & Vlassis 2006), which makes the log-likelihood
/// a lower bound of the exact one, tight when every group holds a single distinct vector.
#[derive(Clone, Debug)]
pub struct GroupedData {
    x: Vec<f64>,
    y: Vec<f64>,
    w: Vec<f64>,
    cxx: Vec<f64>,
    cxy: Vec<f64>,
    cyy: Vec<f64>,
    total: f64,
    sc: Scratch,
    lold: Option<Vec<f64>>,
    /// Bounds per sub-block of [`SUB`] groups (groups are stored in Z-order, so sub-blocks
    /// are compact in feature space).
    boxes: Vec<SubBox>,
    /// Per sub-block (min ln p_old, Σ w ln p_old), set by [`EmData::set_fixed`].
    fixed_sb: Vec<(f64, f64)>,
    masks: Vec<u64>,
    /// Per-worker scratch of the threaded kernels.
    pool: Pool,
}

/// Bounds of one sub-block of groups: bounding box of the means, largest within-group
/// (co)variances, total weight.
#[derive(Clone, Copy, Debug)]
struct SubBox {
    lo: [f64; 2],
    hi: [f64; 2],
    /// max cxx, max |cxy|, max cyy.
    cmax: [f64; 3],
    w: f64,
}

impl SubBox {
    /// Upper bound over the sub-block of ln π + ln N(x̄_g) − ½ tr(Σ⁻¹ C_g) (the trace is ≥ 0
    /// and dropped; q ≥ λ_min(Σ⁻¹)·dist²(μ, box)).
    #[inline]
    fn upper(&self, t: &Terms) -> f64 {
        let dx = (self.lo[0] - t.mx).max(t.mx - self.hi[0]).max(0.0);
        let dy = (self.lo[1] - t.my).max(t.my - self.hi[1]).max(0.0);
        t.c0 - 0.5 * t.pmin * (dx * dx + dy * dy)
    }
    /// Lower bound over the sub-block of the same quantity.
    #[inline]
    fn lower(&self, t: &Terms) -> f64 {
        // A convex quadratic's maximum over a box is at a corner.
        let mut qmax = 0.0f64;
        for cx in [self.lo[0], self.hi[0]] {
            for cy in [self.lo[1], self.hi[1]] {
                let (ex, ey) = (cx - t.mx, cy - t.my);
                let z1 = t.a * ex;
                let z2 = t.b * ex + t.c * ey;
                qmax = qmax.max(z1 * z1 + z2 * z2);
            }
        }
        let tr = t.hxx * self.cmax[0] + t.hxy2.abs() * self.cmax[1] + t.hyy * self.cmax[2];
        t.c0 - 0.5 * qmax - tr
    }
}

/// Margin (nats) between the skip test and [`fastmath::EXP_REL_CUTOFF`], covering rounding
/// differences between the bounds and the kernels, so skipping is exact.
const SKIP_MARGIN: f64 = 1.0;

impl GroupedData {
    /// The non-empty bins of `h` as groups.
    ///
    /// # Errors
    /// [`GmmError::InvalidData`] for non-finite or negative counts or moments, or an empty
    /// histogram.
    pub fn from_histogram(h: &Histogram2D) -> Result<Self> {
        let mut groups = Vec::new();
        for (b, &n) in h.count.iter().enumerate() {
            if !(n.is_finite() && n >= 0.0) {
                return Err(GmmError::InvalidData(format!(
                    "histogram bin {b} has count {n}"
                )));
            }
            if n > 0.0 {
                let mean = h.bin_mean(b).unwrap_or([f64::NAN; 2]);
                let cov = h.bin_cov(b).unwrap_or([f64::NAN; 3]);
                groups.push((n, mean, cov));
            }
        }
        Self::from_groups(&groups)
    }

    /// The non-empty bins of `h` as groups, with each [`Atom`] (an exact feature vector many
    /// voxels share, from [`crate::features::find_atoms`] on the voxels `h` was built from) as a
    /// zero-covariance group of its own and its bin's remainder as another group. Splitting a
    /// group only tightens the bound (Jensen per group), and a component collapsing onto an atom
    /// — what voxel EM does on uint8 data — is then visible to grouped EM.
    ///
    /// The remainder's moments are taken about the bin's first atom, about which that atom
    /// contributes exactly nothing. An atom that does not fit its bin (more voxels than the bin
    /// holds: built from other data) is ignored with a warning.
    ///
    /// # Errors
    /// As [`GroupedData::from_histogram`].
    pub fn from_histogram_atoms(h: &Histogram2D, atoms: &[Atom]) -> Result<Self> {
        if atoms.is_empty() {
            return Self::from_histogram(h);
        }
        let mut by_bin: std::collections::HashMap<usize, Vec<Atom>> = Default::default();
        for a in atoms {
            if a.count > 0.0 && a.at.iter().all(|v| v.is_finite()) {
                by_bin.entry(h.bin_of(a.at)).or_default().push(*a);
            }
        }
        let mut groups = Vec::new();
        for (b, &n) in h.count.iter().enumerate() {
            if !(n.is_finite() && n >= 0.0) {
                return Err(GmmError::InvalidData(format!(
                    "histogram bin {b} has count {n}"
                )));
            }
            if !(n > 0.0) {
                continue;
            }
            let mean = h.bin_mean(b).unwrap_or([f64::NAN; 2]);
            let cov = h.bin_cov(b).unwrap_or([f64::NAN; 3]);
            let Some(at) = by_bin.get(&b) else {
                groups.push((n, mean, cov));
                continue;
            };
            let na: f64 = at.iter().map(|a| a.count).sum();
            let nr = n - na;
            if nr < -1e-9 * n {
                log::warn!(
                    "histogram bin {b}: its atoms hold {na} voxels, the bin {n}; atoms ignored"
                );
                groups.push((n, mean, cov));
                continue;
            }
            for a in at {
                groups.push((a.count, a.at, [0.0; 3]));
            }
            if nr <= 1e-12 * n {
                continue;
            }
            // Σ (x − a) and Σ (x − a)(x − a)ᵀ of the whole bin about a = the first atom, from
            // the moments about the centre c (d = c − a), then the other atoms taken out.
            let a0 = at[0].at;
            let c = h.centre(b);
            let d = [c[0] - a0[0], c[1] - a0[1]];
            let sc = [h.sum[b][0] - n * c[0], h.sum[b][1] - n * c[1]];
            let m2 = h.m2[b];
            let mut s = [sc[0] + n * d[0], sc[1] + n * d[1]];
            let mut m = [
                m2[0] + 2.0 * d[0] * sc[0] + n * d[0] * d[0],
                m2[1] + d[0] * sc[1] + sc[0] * d[1] + n * d[0] * d[1],
                m2[2] + 2.0 * d[1] * sc[1] + n * d[1] * d[1],
            ];
            for a in &at[1..] {
                let e = [a.at[0] - a0[0], a.at[1] - a0[1]];
                s[0] -= a.count * e[0];
                s[1] -= a.count * e[1];
                m[0] -= a.count * e[0] * e[0];
                m[1] -= a.count * e[0] * e[1];
                m[2] -= a.count * e[1] * e[1];
            }
            let dm = [s[0] / nr, s[1] / nr];
            let xx = (m[0] / nr - dm[0] * dm[0]).max(0.0);
            let yy = (m[2] / nr - dm[1] * dm[1]).max(0.0);
            let lim = (xx * yy).sqrt();
            let xy = (m[1] / nr - dm[0] * dm[1]).clamp(-lim, lim);
            groups.push((nr, [a0[0] + dm[0], a0[1] + dm[1]], [xx, xy, yy]));
        }
        Self::from_groups(&groups)
    }

    /// Groups given as (weight, mean, covariance `[xx, xy, yy]`); zero-weight groups are skipped.
    ///
    /// # Errors
    /// [`GmmError::InvalidData`] for non-finite values, negative weights or variances, or zero
    /// total weight.
    pub fn from_groups(groups: &[(f64, [f64; 2], [f64; 3])]) -> Result<Self> {
        let mut d = Self {
            x: Vec::new(),
            y: Vec::new(),
            w: Vec::new(),
            cxx: Vec::new(),
            cxy: Vec::new(),
            cyy: Vec::new(),
            total: 0.0,
            sc: Scratch::default(),
            lold: None,
            boxes: Vec::new(),
            fixed_sb: Vec::new(),
            masks: Vec::new(),
            pool: Vec::new(),
        };
        // Store groups in Z-order (Morton order of the means quantized to 16 bits) so that
        // consecutive groups, hence sub-blocks, are compact in feature space at every density
        // and far components can be skipped wholesale.
        let q = |v: f64| -> u64 {
            if v.is_finite() {
                (v.clamp(0.0, 1.0) * 65535.0) as u64
            } else {
                0
            }
        };
        let spread = |mut v: u64| {
            v &= 0xffff;
            v = (v | (v << 8)) & 0x00ff_00ff;
            v = (v | (v << 4)) & 0x0f0f_0f0f;
            v = (v | (v << 2)) & 0x3333_3333;
            (v | (v << 1)) & 0x5555_5555
        };
        let mut order: Vec<usize> = (0..groups.len()).collect();
        order.sort_by_key(|&g| {
            let m = groups[g].1;
            spread(q(m[0])) | (spread(q(m[1])) << 1)
        });
        for g in order {
            let (n, m, c) = groups[g];
            let ok = n.is_finite()
                && n >= 0.0
                && m.iter().chain(&c).all(|v| v.is_finite())
                && c[0] >= 0.0
                && c[2] >= 0.0;
            if !ok {
                return Err(GmmError::InvalidData(format!(
                    "group {g}: weight {n}, mean {m:?}, covariance {c:?}"
                )));
            }
            if n > 0.0 {
                d.x.push(m[0]);
                d.y.push(m[1]);
                d.w.push(n);
                d.cxx.push(c[0]);
                d.cxy.push(c[1]);
                d.cyy.push(c[2]);
                d.total += n;
            }
        }
        if !(d.total > 0.0 && d.total.is_finite()) {
            return Err(GmmError::InvalidData(format!(
                "total weight is {}; the histogram is empty",
                d.total
            )));
        }
        let n = d.len();
        d.boxes = (0..n.div_ceil(SUB))
            .map(|b| {
                let r = b * SUB..((b + 1) * SUB).min(n);
                let mut bx = SubBox {
                    lo: [f64::INFINITY; 2],
                    hi: [f64::NEG_INFINITY; 2],
                    cmax: [0.0; 3],
                    w: 0.0,
                };
                for i in r {
                    bx.lo = [bx.lo[0].min(d.x[i]), bx.lo[1].min(d.y[i])];
                    bx.hi = [bx.hi[0].max(d.x[i]), bx.hi[1].max(d.y[i])];
                    bx.cmax[0] = bx.cmax[0].max(d.cxx[i]);
                    bx.cmax[1] = bx.cmax[1].max(d.cxy[i].abs());
                    bx.cmax[2] = bx.cmax[2].max(d.cyy[i]);
                    bx.w += d.w[i];
                }
                bx
            })
            .collect();
        Ok(d)
    }

    /// Per component, the sub-blocks of block `b` where it can have a responsibility above
    /// the cutoff (bit s = sub-block s of the block), into `masks`.
    fn component_masks(&self, terms: &[Terms], b: usize, masks: &mut Vec<u64>) {
        masks.clear();
        masks.resize(terms.len(), 0);
        let per = GBLOCK / SUB;
        for (s, bx) in self.boxes.iter().skip(b * per).take(per).enumerate() {
            // Every item's largest log-term is at least `lower`; component j's terms are at
            // most its upper bound, so if that is ≥ 40 nats below, all its e_ij are 0.
            let lower = terms
                .iter()
                .map(|t| bx.lower(t))
                .fold(f64::NEG_INFINITY, f64::max);
            for (j, t) in terms.iter().enumerate() {
                if bx.upper(t) - lower >= fastmath::EXP_REL_CUTOFF - SKIP_MARGIN {
                    masks[j] |= 1 << s;
                }
            }
        }
    }

    /// The groups as (weight, mean, covariance `[xx, xy, yy]`), in storage (Z-) order: what a
    /// device implementation needs to run the same grouped E-step (atoms included).
    pub fn groups(&self) -> impl Iterator<Item = (f64, [f64; 2], [f64; 3])> + '_ {
        (0..self.len()).map(|i| {
            (
                self.w[i],
                [self.x[i], self.y[i]],
                [self.cxx[i], self.cxy[i], self.cyy[i]],
            )
        })
    }
    /// Number of groups (non-empty bins).
    pub fn len(&self) -> usize {
        self.w.len()
    }
    /// True if there are no groups (never, after construction).
    pub fn is_empty(&self) -> bool {
        self.w.is_empty()
    }
    /// Groups `[lo, hi)` as a kernel block.
    fn block(&self, lo: usize, hi: usize) -> Block<'_> {
        Block {
            x: &self.x[lo..hi],
            y: &self.y[lo..hi],
            w: &self.w[lo..hi],
            c: Some([&self.cxx[lo..hi], &self.cxy[lo..hi], &self.cyy[lo..hi]]),
        }
    }
    /// Block ranges of [`GBLOCK`] groups (64 sub-blocks: one `u64` mask per component).
    fn blocks(&self) -> impl Iterator<Item = (usize, usize)> {
        let n = self.len();
        (0..n.div_ceil(GBLOCK)).map(move |b| (b * GBLOCK, ((b + 1) * GBLOCK).min(n)))
    }
}

impl EmData for GroupedData {
    fn kind(&self) -> &'static str {
        "histogram"
    }
    fn total_weight(&self) -> f64 {
        self.total
    }
    fn accumulate(&mut self, mix: &Mixture, shifts: &[[f64; 2]]) -> Result<SuffStats> {
        check_mix(mix, shifts)?;
        let terms = Terms::of(mix);
        let k = mix.k();
        let mut parts = vec![SuffStats::zeros(k); self.len().div_ceil(GBLOCK)];
        let mut pool = std::mem::take(&mut self.pool);
        {
            let this = &*self;
            par_blocks(&mut parts, &mut pool, |b, sc, masks, part| {
                let (lo, hi) = (b * GBLOCK, ((b + 1) * GBLOCK).min(this.len()));
                this.component_masks(&terms, b, masks);
                estep_block(&terms, shifts, &this.block(lo, hi), Some(masks), sc, part);
            });
        }
        self.pool = pool;
        let mut acc = SuffStats::zeros(k);
        for p in &parts {
            acc.add(p);
        }
        acc.weight = self.total;
        check_stats(&acc)?;
        Ok(acc)
    }
    fn d2_sample(&mut self, centres: &[[f64; 2]], u: f64) -> Result<Option<[f64; 2]>> {
        // Group means only: the members of one group are indistinguishable to grouped EM.
        let d = |i: usize| {
            let p = [self.x[i], self.y[i]];
            let d2 = if centres.is_empty() {
                1.0
            } else {
                centres
                    .iter()
                    .map(|c| (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2))
                    .fold(f64::INFINITY, f64::min)
            };
            self.w[i] * d2
        };
        let total: f64 = (0..self.len()).map(d).sum();
        if !(total > 0.0) {
            return Ok(None);
        }
        let target = u.clamp(0.0, 1.0) * total;
        let mut cum = 0.0;
        let mut last = None;
        for i in 0..self.len() {
            let v = d(i);
            if v > 0.0 {
                cum += v;
                last = Some([self.x[i], self.y[i]]);
                if cum > target {
                    break;
                }
            }
        }
        Ok(last)
    }
    fn set_fixed(&mut self, mix: &Mixture) -> Result<f64> {
        let terms = Terms::of(mix);
        let mut lold = self.lold.take().unwrap_or_default();
        lold.resize(self.len(), 0.0);
        let mut sc = std::mem::take(&mut self.sc);
        let mut masks = std::mem::take(&mut self.masks);
        for (b, (lo, hi)) in self.blocks().enumerate() {
            self.component_masks(&terms, b, &mut masks);
            let bl = self.block(lo, hi);
            logp_block(&terms, &bl, Some(&masks), &mut sc, &mut lold[lo..hi]);
        }
        self.sc = sc;
        self.masks = masks;
        let n = self.len();
        self.fixed_sb = (0..self.boxes.len())
            .map(|b| {
                let r = b * SUB..((b + 1) * SUB).min(n);
                let min = lold[r.clone()]
                    .iter()
                    .copied()
                    .fold(f64::INFINITY, f64::min);
                (min, dot(&lold[r.clone()], &self.w[r]))
            })
            .collect();
        let mean = self.fixed_sb.iter().map(|f| f.1).sum::<f64>() / self.total;
        if !mean.is_finite() {
            return Err(GmmError::InvalidData("ln p is not finite".into()));
        }
        self.lold = Some(lold);
        Ok(mean)
    }
    fn worst_explained(&mut self, count: usize, min_sep: f64) -> Result<Vec<[f64; 2]>> {
        let lold = self
            .lold
            .as_ref()
            .ok_or_else(|| GmmError::InvalidData("worst_explained before set_fixed".into()))?;
        Ok(pick_worst(
            count,
            min_sep,
            lold,
            |i| self.w[i],
            |i| [self.x[i], self.y[i]],
        ))
    }
    fn accumulate_candidates(&mut self, cands: &[Candidate]) -> Result<Vec<SuffStats>> {
        let lold = self.lold.take().ok_or_else(|| {
            GmmError::InvalidData("accumulate_candidates before set_fixed".into())
        })?;
        let per = GBLOCK / SUB;
        let terms: Vec<(Terms, f64)> = cands
            .iter()
            .map(|c| (Terms::new(&c.comp, c.alpha.ln()), (-c.alpha).ln_1p()))
            .collect();
        let nblk = self.len().div_ceil(GBLOCK);
        let mut parts = vec![vec![SuffStats::zeros(1); cands.len()]; nblk];
        let mut pool = std::mem::take(&mut self.pool);
        {
            let (this, lold) = (&*self, &lold);
            par_blocks(&mut parts, &mut pool, |b, sc, _, out| {
                let (lo, hi) = (b * GBLOCK, ((b + 1) * GBLOCK).min(this.len()));
                let bl = this.block(lo, hi);
                for ((c, acc), (t, l1a)) in cands.iter().zip(out.iter_mut()).zip(&terms) {
                    // Sub-blocks where the candidate is ≥ 40 nats below the fixed mixture
                    // everywhere contribute r = 0 and ln p = ln(1−α) + ln p_old exactly.
                    let mut mask = 0u64;
                    let subs = this
                        .boxes
                        .iter()
                        .zip(&this.fixed_sb)
                        .skip(b * per)
                        .take(per);
                    for (s, (bx, &(lmin, wl))) in subs.enumerate() {
                        if bx.upper(t) - (l1a + lmin) >= fastmath::EXP_REL_CUTOFF - SKIP_MARGIN {
                            mask |= 1 << s;
                        } else {
                            acc.loglik += l1a * bx.w + wl;
                        }
                    }
                    candidate_block(c, &bl, &lold[lo..hi], Some(mask), sc, acc);
                }
            });
        }
        self.pool = pool;
        let mut out = vec![SuffStats::zeros(1); cands.len()];
        for p in &parts {
            for (o, q) in out.iter_mut().zip(p) {
                o.add(q);
            }
        }
        for acc in &mut out {
            acc.weight = self.total;
        }
        self.lold = Some(lold);
        for o in &out {
            check_stats(o)?;
        }
        Ok(out)
    }
}

/// Worker threads of the grouped kernels: `VOXMIX_THREADS` if set to a positive integer,
/// else the machine's parallelism; at most 8. Results do not depend on it (see
/// [`par_blocks`]).
fn workers() -> usize {
    static N: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *N.get_or_init(|| {
        std::env::var("VOXMIX_THREADS")
            .ok()
            .and_then(|s| s.parse::<usize>().ok())
            .filter(|&n| n > 0)
            .unwrap_or_else(|| {
                std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
            })
            .min(8)
    })
}

/// Per-worker scratch of the threaded grouped kernels.
type Pool = Vec<(Scratch, Vec<u64>)>;

/// Calls `f(b, scratch, masks, &mut outs[b])` for every block `b`, the blocks dealt out
/// round-robin to the workers (dense and sparse blocks of the Z-order mix, so the load
/// balances; the caller's thread is worker 0), each with its own scratch. Each block writes
/// only its own output, so a reduction over `outs` in block order gives bit-identical results
/// for any number of workers.
fn par_blocks<T: Send>(
    outs: &mut [T],
    pool: &mut Pool,
    f: impl Fn(usize, &mut Scratch, &mut Vec<u64>, &mut T) + Sync,
) {
    par_blocks_with(workers(), outs, pool, f);
}

/// [`par_blocks`] with `workers` workers.
fn par_blocks_with<T: Send>(
    workers: usize,
    outs: &mut [T],
    pool: &mut Pool,
    f: impl Fn(usize, &mut Scratch, &mut Vec<u64>, &mut T) + Sync,
) {
    let nt = workers.min(outs.len()).max(1);
    if pool.len() < nt {
        pool.resize_with(nt, Default::default);
    }
    if nt == 1 {
        let (sc, m) = &mut pool[0];
        for (b, o) in outs.iter_mut().enumerate() {
            f(b, sc, m, o);
        }
        return;
    }
    let mut deal: Vec<Vec<(usize, &mut T)>> = (0..nt).map(|_| Vec::new()).collect();
    for (b, o) in outs.iter_mut().enumerate() {
        deal[b % nt].push((b, o));
    }
    let f = &f;
    std::thread::scope(|s| {
        let mut jobs = deal.into_iter().zip(pool.iter_mut());
        let first = jobs.next();
        for (job, (sc, m)) in jobs {
            s.spawn(move || {
                for (b, o) in job {
                    f(b, sc, m, o);
                }
            });
        }
        if let Some((job, (sc, m))) = first {
            for (b, o) in job {
                f(b, sc, m, o);
            }
        }
    });
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::gmm::synth::sample_mixture;

    /// The dispatched kernels (AVX2+FMA where available) agree with the baseline build of
    /// the same code to 1e-13 relative, so CI machines without AVX2 compute the same fits.
    #[test]
    fn dispatched_kernels_match_baseline() {
        let mix = Mixture::new(
            vec![0.6, 0.4],
            vec![
                Gaussian2::new([0.3, 0.3], [0.004, 0.001, 0.003]).unwrap(),
                Gaussian2::new([0.7, 0.6], [0.003, -0.001, 0.004]).unwrap(),
            ],
        )
        .unwrap();
        let (pts, _) = sample_mixture(&mix, 3001, 3);
        let x: Vec<f64> = pts.iter().map(|p| p[0]).collect();
        let y: Vec<f64> = pts.iter().map(|p| p[1]).collect();
        let w: Vec<f64> = (0..pts.len()).map(|i| 1.0 + (i % 3) as f64).collect();
        let c: Vec<f64> = (0..pts.len()).map(|i| 1e-5 * (i % 5) as f64).collect();
        let z = vec![0.0; pts.len()];
        let terms = Terms::of(&mix);
        let shifts = mix.means();
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-13 * a.abs().max(b.abs()).max(1e-300);
        for grouped in [false, true] {
            let bl = Block {
                x: &x,
                y: &y,
                w: &w,
                c: grouped.then_some([&c[..], &z[..], &c[..]]),
            };
            let (mut a, mut b) = (SuffStats::zeros(2), SuffStats::zeros(2));
            estep_block(&terms, &shifts, &bl, None, &mut Scratch::default(), &mut a);
            estep_block_g::<false>(&terms, &shifts, &bl, None, &mut Scratch::default(), &mut b);
            assert!(close(a.loglik, b.loglik), "{} vs {}", a.loglik, b.loglik);
            for j in 0..2 {
                assert!(
                    close(a.n[j], b.n[j])
                        && close(a.m[j][0], b.m[j][0])
                        && close(a.m[j][2], b.m[j][2])
                );
                assert!((a.s[j][0] - b.s[j][0]).abs() < 1e-12 * a.n[j]);
            }
            let (mut la, mut lb) = (vec![0.0; x.len()], vec![0.0; x.len()]);
            logp_block(&terms, &bl, None, &mut Scratch::default(), &mut la);
            logp_block_g::<false>(&terms, &bl, None, &mut Scratch::default(), &mut lb);
            assert!(la
                .iter()
                .zip(&lb)
                .all(|(p, q)| (p - q).abs() < 1e-13 * p.abs().max(1.0)));
            let cand = Candidate {
                alpha: 0.2,
                comp: Gaussian2::isotropic([0.5, 0.5], 0.002).unwrap(),
            };
            let (mut ca, mut cb) = (SuffStats::zeros(1), SuffStats::zeros(1));
            candidate_block(&cand, &bl, &la, None, &mut Scratch::default(), &mut ca);
            candidate_block_g::<false>(&cand, &bl, &la, None, &mut Scratch::default(), &mut cb);
            assert!(
                close(ca.loglik, cb.loglik)
                    && close(ca.n[0], cb.n[0])
                    && close(ca.m[0][1], cb.m[0][1])
            );
        }
    }

    /// The threaded kernels give bit-identical statistics for 1, 2 and 3 workers, equal to
    /// the serial block loop.
    #[test]
    fn threaded_blocks_are_deterministic() {
        let mix = Mixture::new(
            vec![0.5, 0.3, 0.2],
            vec![
                Gaussian2::new([0.3, 0.3], [0.02, 0.004, 0.02]).unwrap(),
                Gaussian2::new([0.7, 0.6], [0.01, -0.002, 0.02]).unwrap(),
                Gaussian2::new([0.5, 0.8], [0.001, 0.0, 0.001]).unwrap(),
            ],
        )
        .unwrap();
        let (pts, _) = sample_mixture(&mix, 200_000, 9);
        let mut h = Histogram2D::new([256, 256]);
        for p in &pts {
            h.add(*p, 1.0);
        }
        let gd = GroupedData::from_histogram(&h).unwrap();
        let nblk = gd.len().div_ceil(GBLOCK);
        assert!(nblk >= 4, "the test needs several blocks, has {nblk}");
        let terms = Terms::of(&mix);
        let shifts = mix.means();
        // Serial reference: the block loop in order.
        let mut want = SuffStats::zeros(3);
        let (mut sc, mut masks) = (Scratch::default(), Vec::new());
        for (b, (lo, hi)) in gd.blocks().enumerate() {
            let mut part = SuffStats::zeros(3);
            gd.component_masks(&terms, b, &mut masks);
            estep_block(
                &terms,
                &shifts,
                &gd.block(lo, hi),
                Some(&masks),
                &mut sc,
                &mut part,
            );
            want.add(&part);
        }
        for nt in 1..=3 {
            let mut parts = vec![SuffStats::zeros(3); nblk];
            let mut pool = Pool::new();
            par_blocks_with(nt, &mut parts, &mut pool, |b, sc, masks, part| {
                let (lo, hi) = (b * GBLOCK, ((b + 1) * GBLOCK).min(gd.len()));
                gd.component_masks(&terms, b, masks);
                estep_block(&terms, &shifts, &gd.block(lo, hi), Some(masks), sc, part);
            });
            let mut got = SuffStats::zeros(3);
            for p in &parts {
                got.add(p);
            }
            assert_eq!(got, want, "{nt} workers");
        }
        let mut g2 = gd.clone();
        let mut got = g2.accumulate(&mix, &shifts).unwrap();
        got.weight = 0.0;
        assert_eq!(got, want);
    }

    /// Skipping sub-blocks by bounds gives the same statistics as evaluating everything.
    #[test]
    fn grouped_skipping_is_exact() {
        let narrow = |m: [f64; 2]| Gaussian2::new(m, [1e-4, 2e-5, 5e-5]).unwrap();
        let mix = Mixture::new(
            vec![0.5, 0.3, 0.2],
            vec![narrow([0.2, 0.2]), narrow([0.8, 0.3]), narrow([0.5, 0.8])],
        )
        .unwrap();
        let (pts, _) = sample_mixture(&mix, 60_000, 4);
        let mut h = Histogram2D::new([256, 256]);
        for p in &pts {
            h.add(*p, 1.0);
        }
        let mut gd = GroupedData::from_histogram(&h).unwrap();
        let terms = Terms::of(&mix);
        let shifts = mix.means();
        let mut masks = Vec::new();
        let mut skipped = 0;
        for b in 0..gd.len().div_ceil(GBLOCK) {
            gd.component_masks(&terms, b, &mut masks);
            skipped += masks.iter().map(|m| m.count_zeros()).sum::<u32>();
        }
        assert!(skipped > 64, "the test must exercise skipping");
        let got = gd.accumulate(&mix, &shifts).unwrap();
        let g2 = gd.clone();
        let all = Block {
            x: &g2.x,
            y: &g2.y,
            w: &g2.w,
            c: Some([&g2.cxx[..], &g2.cxy[..], &g2.cyy[..]]),
        };
        let mut want = SuffStats::zeros(3);
        estep_block_g::<false>(
            &terms,
            &shifts,
            &all,
            None,
            &mut Scratch::default(),
            &mut want,
        );
        let close = |a: f64, b: f64, s: f64| (a - b).abs() <= 1e-12 * s;
        assert!(close(got.loglik, want.loglik, want.loglik.abs()));
        for j in 0..3 {
            assert!(close(got.n[j], want.n[j], want.n[j]));
            for e in 0..2 {
                assert!(close(got.s[j][e], want.s[j][e], want.n[j]));
            }
            for e in 0..3 {
                assert!(close(
                    got.m[j][e],
                    want.m[j][e],
                    want.m[j][0] + want.m[j][2]
                ));
            }
        }
        let mean = gd.set_fixed(&mix).unwrap();
        let mut lold = vec![0.0; gd.len()];
        logp_block_g::<false>(&terms, &all, None, &mut Scratch::default(), &mut lold);
        let lold_got = gd.lold.clone().unwrap();
        assert!(lold
            .iter()
            .zip(&lold_got)
            .all(|(a, b)| (a - b).abs() < 1e-12 * a.abs().max(1.0)));
        assert!(close(mean, dot(&lold, &g2.w) / g2.total, mean.abs()));
        let cands = [
            Candidate {
                alpha: 0.1,
                comp: narrow([0.21, 0.2]),
            },
            Candidate {
                alpha: 0.01,
                comp: Gaussian2::isotropic([0.9, 0.9], 1e-4).unwrap(),
            },
        ];
        let got = gd.accumulate_candidates(&cands).unwrap();
        for (c, g) in cands.iter().zip(&got) {
            let mut want = SuffStats::zeros(1);
            candidate_block_g::<false>(c, &all, &lold, None, &mut Scratch::default(), &mut want);
            assert!(
                close(g.loglik, want.loglik, want.loglik.abs()),
                "{} vs {}",
                g.loglik,
                want.loglik
            );
            assert!(close(g.n[0], want.n[0], want.n[0].max(1e-300)));
            assert!(close(g.m[0][0], want.m[0][0], want.m[0][0].max(1e-300)));
        }
    }
}
