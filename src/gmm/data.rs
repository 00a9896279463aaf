//! The data EM runs on, behind one trait: [`EmData`] does the E-step and the reductions
//! (sufficient statistics about per-component shifts), so the EM driver, k-means++ and greedy
//! EM never touch individual data items. CPU implementations: [`PointData`] (feature vectors,
//! optionally weighted) and [`GroupedData`] (the non-empty bins of a [`Histogram2D`], each a
//! group with count, mean and covariance; Verbeek, Nunnink & Vlassis 2006). The GPU
//! implementation (`gmm::gpu`) implements the same trait.
//!
//! Kernels work on structure-of-arrays blocks with [`super::fastmath`], so the loops over
//! items vectorize.

use super::error::{GmmError, Result};
use super::fastmath::{self, madd};
use super::gaussian::{Gaussian2, Mixture, LN_2PI};
use crate::features::Histogram2D;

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

dispatch!(estep_block, estep_block_g, (terms: &[Terms], shifts: &[[f64; 2]], bl: &Block, sc: &mut Scratch, acc: &mut SuffStats));
dispatch!(logp_block, logp_block_g, (terms: &[Terms], bl: &Block, sc: &mut Scratch, out: &mut [f64]));
dispatch!(candidate_block, candidate_block_g, (cand: &Candidate, bl: &Block, lold: &[f64], sc: &mut Scratch, acc: &mut SuffStats));

/// Full E-step over one block, adding into `acc`.
#[inline(always)]
fn estep_block_g<const F: bool>(
    terms: &[Terms],
    shifts: &[[f64; 2]],
    bl: &Block,
    sc: &mut Scratch,
    acc: &mut SuffStats,
) {
    let n = bl.x.len();
    let k = terms.len();
    sc.f.resize(k * n, 0.0);
    sc.mx.resize(n, 0.0);
    sc.sum.resize(n, 0.0);
    for (j, t) in terms.iter().enumerate() {
        log_comp::<F>(t, bl, &mut sc.f[j * n..(j + 1) * n]);
    }
    let mx = &mut sc.mx[..n];
    mx.copy_from_slice(&sc.f[..n]);
    for j in 1..k {
        for (m, &f) in mx.iter_mut().zip(&sc.f[j * n..(j + 1) * n]) {
            *m = if f > *m { f } else { *m };
        }
    }
    let sum = &mut sc.sum[..n];
    sum.fill(0.0);
    for j in 0..k {
        exp_rows::<F>(&mut sc.f[j * n..(j + 1) * n], sum, mx);
    }
    // ln p_i (into `mx`) and the per-item scale w_i / Σ_j e_ij (into `sum`).
    for ((s, m), &w) in sum.iter_mut().zip(mx.iter_mut()).zip(&bl.w[..n]) {
        *m += fastmath::ln::<F>(*s);
        *s = w / *s;
    }
    acc.loglik += dot(mx, bl.w);
    for j in 0..k {
        add_reduced(
            acc,
            j,
            reduce::<F>(&sc.f[j * n..(j + 1) * n], sum, bl, shifts[j]),
        );
    }
}

/// ln p_i per item of a block into `out`.
#[inline(always)]
fn logp_block_g<const F: bool>(terms: &[Terms], bl: &Block, sc: &mut Scratch, out: &mut [f64]) {
    let n = bl.x.len();
    let k = terms.len();
    sc.f.resize(k * n, 0.0);
    for (j, t) in terms.iter().enumerate() {
        log_comp::<F>(t, bl, &mut sc.f[j * n..(j + 1) * n]);
    }
    let mx = &mut out[..n];
    mx.copy_from_slice(&sc.f[..n]);
    for j in 1..k {
        for (m, &f) in mx.iter_mut().zip(&sc.f[j * n..(j + 1) * n]) {
            *m = if f > *m { f } else { *m };
        }
    }
    sc.sum.resize(n, 0.0);
    let sum = &mut sc.sum[..n];
    sum.fill(0.0);
    for j in 0..k {
        for ((f, s), &m) in sc.f[j * n..(j + 1) * n]
            .iter()
            .zip(sum.iter_mut())
            .zip(mx.iter())
        {
            *s += fastmath::exp_rel::<F>(*f - m);
        }
    }
    for (m, s) in mx.iter_mut().zip(sum.iter()) {
        *m += fastmath::ln::<F>(*s);
    }
}

/// Partial-EM statistics of one candidate over one block; `lold` holds ln p_old per item.
#[inline(always)]
fn candidate_block_g<const F: bool>(
    cand: &Candidate,
    bl: &Block,
    lold: &[f64],
    sc: &mut Scratch,
    acc: &mut SuffStats,
) {
    let n = bl.x.len();
    let t = Terms::new(&cand.comp, cand.alpha.ln());
    let l1a = (-cand.alpha).ln_1p();
    sc.f.resize(n, 0.0);
    sc.mx.resize(n, 0.0);
    let f = &mut sc.f[..n];
    let lnew = &mut sc.mx[..n];
    log_comp::<F>(&t, bl, f);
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
    acc.loglik += dot(lnew, bl.w);
    add_reduced(acc, 0, reduce::<F>(f, bl.w, bl, cand.comp.mean));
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
            estep_block(&terms, shifts, &bl, &mut self.sc, &mut part);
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
            logp_block(&terms, &bl, &mut self.sc, &mut lold[lo..hi]);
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
                candidate_block(c, &bl, &lold[lo..hi], &mut self.sc, acc);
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
}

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
        };
        for (g, &(n, m, c)) in groups.iter().enumerate() {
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
        Ok(d)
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
    /// Block ranges: the kernels' scratch (k × BLOCK values) stays in cache.
    fn blocks(&self) -> impl Iterator<Item = (usize, usize)> {
        let n = self.len();
        (0..n.div_ceil(BLOCK)).map(move |b| (b * BLOCK, ((b + 1) * BLOCK).min(n)))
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
        let mut acc = SuffStats::zeros(mix.k());
        let mut sc = std::mem::take(&mut self.sc);
        let mut part = SuffStats::zeros(mix.k());
        for (lo, hi) in self.blocks() {
            part.n.fill(0.0);
            part.s.fill([0.0; 2]);
            part.m.fill([0.0; 3]);
            part.loglik = 0.0;
            estep_block(&terms, shifts, &self.block(lo, hi), &mut sc, &mut part);
            acc.add(&part);
        }
        self.sc = sc;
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
        for (lo, hi) in self.blocks() {
            logp_block(&terms, &self.block(lo, hi), &mut sc, &mut lold[lo..hi]);
        }
        self.sc = sc;
        let mean = lold.iter().zip(&self.w).map(|(l, w)| l * w).sum::<f64>() / self.total;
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
        let mut sc = std::mem::take(&mut self.sc);
        let mut out = vec![SuffStats::zeros(1); cands.len()];
        for (lo, hi) in self.blocks() {
            for (c, acc) in cands.iter().zip(out.iter_mut()) {
                candidate_block(c, &self.block(lo, hi), &lold[lo..hi], &mut sc, acc);
            }
        }
        for acc in &mut out {
            acc.weight = self.total;
        }
        self.sc = sc;
        self.lold = Some(lold);
        for o in &out {
            check_stats(o)?;
        }
        Ok(out)
    }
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
            estep_block(&terms, &shifts, &bl, &mut Scratch::default(), &mut a);
            estep_block_g::<false>(&terms, &shifts, &bl, &mut Scratch::default(), &mut b);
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
            logp_block(&terms, &bl, &mut Scratch::default(), &mut la);
            logp_block_g::<false>(&terms, &bl, &mut Scratch::default(), &mut lb);
            assert!(la
                .iter()
                .zip(&lb)
                .all(|(p, q)| (p - q).abs() < 1e-13 * p.abs().max(1.0)));
            let cand = Candidate {
                alpha: 0.2,
                comp: Gaussian2::isotropic([0.5, 0.5], 0.002).unwrap(),
            };
            let (mut ca, mut cb) = (SuffStats::zeros(1), SuffStats::zeros(1));
            candidate_block(&cand, &bl, &la, &mut Scratch::default(), &mut ca);
            candidate_block_g::<false>(&cand, &bl, &la, &mut Scratch::default(), &mut cb);
            assert!(
                close(ca.loglik, cb.loglik)
                    && close(ca.n[0], cb.n[0])
                    && close(ca.m[0][1], cb.m[0][1])
            );
        }
    }
}
