//! The E-step, log-density and candidate kernels over structure-of-arrays blocks of items,
//! written with [`super::super::fastmath`] so the loops vectorize, and dispatched to an
//! AVX2+FMA build where the CPU has it.

use super::super::fastmath::{self, madd};
use super::super::gaussian::{Gaussian2, Mixture, LN_2PI};
use super::*;

/// Per-component constants of the E-step kernel.
#[derive(Clone, Copy, Debug)]
pub(super) struct Terms {
    pub(super) mx: f64,
    pub(super) my: f64,
    pub(super) a: f64,
    pub(super) b: f64,
    pub(super) c: f64,
    /// ln π − ln 2π − ½ ln det Σ.
    pub(super) c0: f64,
    /// ½ Σ⁻¹ as xx, 2xy, yy (for ½ tr(Σ⁻¹ C)).
    pub(super) hxx: f64,
    pub(super) hxy2: f64,
    pub(super) hyy: f64,
    /// Smallest eigenvalue of Σ⁻¹ (1 / largest of Σ), for distance bounds.
    pub(super) pmin: f64,
}

impl Terms {
    pub(super) fn new(g: &Gaussian2, ln_w: f64) -> Self {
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
    pub(super) fn of(mix: &Mixture) -> Vec<Self> {
        mix.weights
            .iter()
            .zip(&mix.comps)
            .map(|(w, g)| Terms::new(g, w.ln()))
            .collect()
    }
}

/// A structure-of-arrays block of items.
pub(super) struct Block<'a> {
    pub(super) x: &'a [f64],
    pub(super) y: &'a [f64],
    pub(super) w: &'a [f64],
    /// Within-group covariances (grouped data only).
    pub(super) c: Option<[&'a [f64]; 3]>,
}

impl Block<'_> {
    /// Items `[lo, hi)`.
    pub(super) fn sub(&self, lo: usize, hi: usize) -> Block<'_> {
        Block {
            x: &self.x[lo..hi],
            y: &self.y[lo..hi],
            w: &self.w[lo..hi],
            c: self.c.map(|[a, b, c]| [&a[lo..hi], &b[lo..hi], &c[lo..hi]]),
        }
    }
}

/// Items per sub-block of grouped data: the unit of the bounding-box skip.
pub(super) const SUB: usize = 32;
/// Groups per block of [`GroupedData`]'s kernels: 64 sub-blocks.
pub(super) const GBLOCK: usize = 64 * SUB;

/// Runs of consecutive set bits of `mask` as item ranges `[lo, hi)` clipped to `n`
/// (bit b = items `[b·SUB, (b+1)·SUB)`, so a mask covers at most 64·SUB items);
/// `None` = the single range `[0, n)`.
pub(super) fn runs(mask: Option<u64>, n: usize) -> impl Iterator<Item = (usize, usize)> {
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
pub(super) fn log_comp<const F: bool>(t: &Terms, bl: &Block, out: &mut [f64]) {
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
pub(super) const L: usize = 4;

/// Σ_i a_i b_i in 8 independent lanes (vectorizes; pairwise-ish, so also more accurate).
#[inline(always)]
pub(super) fn dot(a: &[f64], b: &[f64]) -> f64 {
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
pub(super) fn reduce<const F: bool>(
    e: &[f64],
    scale: &[f64],
    bl: &Block,
    shift: [f64; 2],
) -> [f64; 6] {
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

pub(super) fn add_reduced(acc: &mut SuffStats, j: usize, v: [f64; 6]) {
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
pub(super) fn exp_rows<const F: bool>(f: &mut [f64], s: &mut [f64], m: &[f64]) {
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
pub(super) struct Scratch {
    pub(super) f: Vec<f64>,
    pub(super) mx: Vec<f64>,
    pub(super) sum: Vec<f64>,
}

/// Runs `$body` compiled for AVX2+FMA when the CPU has them (detected once by std), else
/// for the baseline target: the kernels are `#[inline(always)]`, so they are compiled into
/// each variant.
macro_rules! dispatch {
    ($name:ident, $generic:ident, ($($arg:ident: $ty:ty),*) $(-> $ret:ty)?) => {
        pub(super) fn $name($($arg: $ty),*) $(-> $ret)? {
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
pub(super) fn estep_block_g<const F: bool>(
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
pub(super) fn logp_block_g<const F: bool>(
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
pub(super) fn candidate_block_g<const F: bool>(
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
pub(super) fn candidate_range<const F: bool>(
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
