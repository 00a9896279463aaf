//! [`GroupedData`]: EM over the non-empty bins of a histogram, each a group with count, mean
//! and covariance (Verbeek, Nunnink & Vlassis 2006), with atoms split out of their bins.

use super::super::error::{GmmError, Result};
use super::super::fastmath::{self};
use super::super::gaussian::Mixture;
use super::kernels::*;
use super::pool::*;
use super::*;
use crate::features::{Atom, Histogram2D};

/// Grouped data: the non-empty bins of a histogram, each with its count n_g, mean x̄_g and
/// covariance C_g. The E-step evaluates components at x̄_g with the correction
/// −½ tr(Σ_j⁻¹ C_g) (Verbeek, Nunnink & Vlassis 2006), which makes the log-likelihood
/// a lower bound of the exact one, tight when every group holds a single distinct vector.
#[derive(Clone, Debug)]
pub struct GroupedData {
    pub(super) x: Vec<f64>,
    pub(super) y: Vec<f64>,
    pub(super) w: Vec<f64>,
    pub(super) cxx: Vec<f64>,
    pub(super) cxy: Vec<f64>,
    pub(super) cyy: Vec<f64>,
    pub(super) total: f64,
    pub(super) sc: Scratch,
    pub(super) lold: Option<Vec<f64>>,
    /// Bounds per sub-block of [`SUB`] groups (groups are stored in Z-order, so sub-blocks
    /// are compact in feature space).
    pub(super) boxes: Vec<SubBox>,
    /// Per sub-block (min ln p_old, Σ w ln p_old), set by [`EmData::set_fixed`].
    pub(super) fixed_sb: Vec<(f64, f64)>,
    pub(super) masks: Vec<u64>,
    /// Per-worker scratch of the threaded kernels.
    pub(super) pool: Pool,
}

/// Bounds of one sub-block of groups: bounding box of the means, largest within-group
/// (co)variances, total weight.
#[derive(Clone, Copy, Debug)]
pub(super) struct SubBox {
    pub(super) lo: [f64; 2],
    pub(super) hi: [f64; 2],
    /// max cxx, max |cxy|, max cyy.
    pub(super) cmax: [f64; 3],
    pub(super) w: f64,
}

impl SubBox {
    /// Upper bound over the sub-block of ln π + ln N(x̄_g) − ½ tr(Σ⁻¹ C_g) (the trace is ≥ 0
    /// and dropped; q ≥ λ_min(Σ⁻¹)·dist²(μ, box)).
    #[inline]
    pub(super) fn upper(&self, t: &Terms) -> f64 {
        let dx = (self.lo[0] - t.mx).max(t.mx - self.hi[0]).max(0.0);
        let dy = (self.lo[1] - t.my).max(t.my - self.hi[1]).max(0.0);
        t.c0 - 0.5 * t.pmin * (dx * dx + dy * dy)
    }
    /// Lower bound over the sub-block of the same quantity.
    #[inline]
    pub(super) fn lower(&self, t: &Terms) -> f64 {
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
pub(super) const SKIP_MARGIN: f64 = 1.0;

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
    pub(super) fn component_masks(&self, terms: &[Terms], b: usize, masks: &mut Vec<u64>) {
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
    pub(super) fn block(&self, lo: usize, hi: usize) -> Block<'_> {
        Block {
            x: &self.x[lo..hi],
            y: &self.y[lo..hi],
            w: &self.w[lo..hi],
            c: Some([&self.cxx[lo..hi], &self.cxy[lo..hi], &self.cyy[lo..hi]]),
        }
    }
    /// Block ranges of [`GBLOCK`] groups (64 sub-blocks: one `u64` mask per component).
    pub(super) fn blocks(&self) -> impl Iterator<Item = (usize, usize)> {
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
