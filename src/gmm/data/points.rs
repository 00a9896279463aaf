//! [`PointData`]: EM over feature vectors (voxels), optionally weighted.

use super::super::error::{GmmError, Result};
use super::super::gaussian::Mixture;
use super::kernels::*;
use super::*;

/// Feature vectors with optional per-point weights.
#[derive(Debug)]
pub struct PointData<'a, P: FeaturePoint = [f32; 2]> {
    pub(super) points: &'a [P],
    pub(super) weights: Option<&'a [f64]>,
    pub(super) total: f64,
    pub(super) xs: Vec<f64>,
    pub(super) ys: Vec<f64>,
    pub(super) ws: Vec<f64>,
    pub(super) sc: Scratch,
    pub(super) lold: Option<Vec<f64>>,
}

/// Items per block of [`PointData`]'s kernels.
pub(super) const BLOCK: usize = 2048;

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

    pub(super) fn weight(&self, i: usize) -> f64 {
        self.weights.map_or(1.0, |w| w[i])
    }

    /// Fills the SoA buffers with block `[lo, hi)`.
    pub(super) fn load(&mut self, lo: usize, hi: usize) {
        let (points, weights) = (self.points, self.weights);
        fill_block(
            points,
            weights,
            lo,
            hi,
            [&mut self.xs, &mut self.ys, &mut self.ws],
        );
    }

    /// The mean log-likelihood of the points under `mix` (each point's term kept for
    /// `worst_explained`), on `workers` threads: the blocks are dealt out round-robin, each
    /// worker with buffers of its own, and each block's weighted sum is then added in block
    /// order, as one thread adds them, so the result is bit-identical for any number of
    /// workers.
    pub(super) fn loglik_with(&mut self, mix: &Mixture, workers: usize) -> f64 {
        let terms = Terms::of(mix);
        let mut lold = self.lold.take().unwrap_or_default();
        lold.resize(self.len(), 0.0);
        let mut sums = vec![0.0f64; self.len().div_ceil(BLOCK)];
        let nt = workers.min(sums.len()).max(1);
        let mut deal: Vec<Vec<(usize, &mut [f64], &mut f64)>> =
            (0..nt).map(|_| Vec::new()).collect();
        for (b, (out, sum)) in lold.chunks_mut(BLOCK).zip(sums.iter_mut()).enumerate() {
            deal[b % nt].push((b * BLOCK, out, sum));
        }
        let (points, weights, terms) = (self.points, self.weights, &terms);
        let work = move |job: Vec<(usize, &mut [f64], &mut f64)>| {
            let (mut xs, mut ys, mut ws) = (Vec::new(), Vec::new(), Vec::new());
            let mut sc = Scratch::default();
            for (lo, out, sum) in job {
                fill_block(
                    points,
                    weights,
                    lo,
                    lo + out.len(),
                    [&mut xs, &mut ys, &mut ws],
                );
                let bl = Block {
                    x: &xs,
                    y: &ys,
                    w: &ws,
                    c: None,
                };
                logp_block(terms, &bl, None, &mut sc, out);
                *sum = out.iter().zip(&ws).map(|(l, w)| l * w).sum::<f64>();
            }
        };
        std::thread::scope(|s| {
            let mut jobs = deal.into_iter();
            let first = jobs.next();
            for job in jobs {
                s.spawn(move || work(job));
            }
            if let Some(job) = first {
                work(job);
            }
        });
        let mut sum = 0.0;
        for b in sums {
            sum += b;
        }
        self.lold = Some(lold);
        sum / self.total
    }

    pub(super) fn blocks(&self) -> impl Iterator<Item = (usize, usize)> {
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
        let total = self.d2_total(centres)?;
        if !(total > 0.0) {
            return Ok(None);
        }
        self.d2_pick(centres, u.clamp(0.0, 1.0) * total)
    }
    fn d2_total(&mut self, centres: &[[f64; 2]]) -> Result<f64> {
        Ok((0..self.len())
            .map(|i| self.weight(i) * d2(centres, self.points[i].xy()))
            .sum())
    }
    fn d2_pick(&mut self, centres: &[[f64; 2]], target: f64) -> Result<Option<[f64; 2]>> {
        let mut cum = 0.0;
        let mut last = None;
        for i in 0..self.len() {
            let v = self.weight(i) * d2(centres, self.points[i].xy());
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
    fn worst_next(&mut self, chosen: &[[f64; 2]], min_sep: f64) -> Result<Option<(f64, [f64; 2])>> {
        let lold = self
            .lold
            .as_ref()
            .ok_or_else(|| GmmError::InvalidData("worst_explained before set_fixed".into()))?;
        Ok(next_worst(
            chosen,
            min_sep,
            lold,
            |i| self.weight(i),
            |i| self.points[i].xy(),
        ))
    }
    fn set_fixed(&mut self, mix: &Mixture) -> Result<f64> {
        Ok(self.loglik_with(mix, pool::workers()))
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

/// min_c |p − c|² (1 when there is no centre): the k-means++ weight of a point.
fn d2(centres: &[[f64; 2]], p: [f64; 2]) -> f64 {
    if centres.is_empty() {
        1.0
    } else {
        centres
            .iter()
            .map(|c| (p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2))
            .fold(f64::INFINITY, f64::min)
    }
}

/// Fills the SoA buffers (x, y, weight) with points `[lo, hi)`.
fn fill_block<P: FeaturePoint>(
    points: &[P],
    weights: Option<&[f64]>,
    lo: usize,
    hi: usize,
    [xs, ys, ws]: [&mut Vec<f64>; 3],
) {
    xs.clear();
    ys.clear();
    ws.clear();
    for p in &points[lo..hi] {
        let [x, y] = p.xy();
        xs.push(x);
        ys.push(y);
    }
    match weights {
        Some(w) => ws.extend_from_slice(&w[lo..hi]),
        None => ws.resize(hi - lo, 1.0),
    }
}
