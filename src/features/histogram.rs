//! 2D histograms of feature vectors that keep, per bin, the count, the sum of the vectors and
//! their second moments about the bin centre, so grouped EM loses nothing to binning.
//!
//! [`find_atoms`] finds the exact feature vectors that many voxels share (uint8 data: a level
//! with gradient exactly 0, background zeros). Grouped EM keeps them as zero-variance groups of
//! their own beside their bin's remainder (`GroupedData::from_histogram_atoms` in `gmm`):
//! voxel EM can collapse a component onto such a spike, and grouped EM only sees it when the
//! bin's within-bin scatter does not hide it.

use serde::{Deserialize, Serialize};

/// A B_x × B_y histogram over [0, 1]² with per-bin first and second moments.
///
/// Bin (bx, by) has linear index `bx + bins[0] * by`; x (value') is the fast axis. A feature
/// x falls into bin `min(floor(x·B), B−1)` per axis. Second moments are accumulated about the
/// bin centre c (a shift, so nothing cancels): `m2 = Σ (x−c)(x−c)ᵀ` stored as [xx, xy, yy].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Histogram2D {
    /// Bins along value' and gradient'.
    pub bins: [usize; 2],
    /// Per-bin count (weight sum).
    pub count: Vec<f64>,
    /// Per-bin Σ x (absolute feature coordinates).
    pub sum: Vec<[f64; 2]>,
    /// Per-bin Σ (x−c)(x−c)ᵀ about the bin centre c, as [xx, xy, yy].
    pub m2: Vec<[f64; 3]>,
}

impl Histogram2D {
    /// The histogram of unit-weight points (tests, small inputs; volumes go through
    /// `features`' passes).
    pub fn from_points(points: &[[f64; 2]], bins: [usize; 2]) -> Self {
        let mut h = Self::new(bins);
        for p in points {
            h.add(*p, 1.0);
        }
        h
    }
    /// An empty histogram.
    pub fn new(bins: [usize; 2]) -> Self {
        let n = bins[0] * bins[1];
        Self {
            bins,
            count: vec![0.0; n],
            sum: vec![[0.0; 2]; n],
            m2: vec![[0.0; 3]; n],
        }
    }
    /// Number of bins.
    pub fn len(&self) -> usize {
        self.bins[0] * self.bins[1]
    }
    /// True if the histogram has no bins.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Bin index along one axis for a coordinate in [0, 1] (clamped): ⌊x·b⌋ clamped to
    /// [0, b − 1], NaN to 0. Computed by truncation — equal to the floor for x·b ≥ 0, and
    /// Rust's saturating cast sends negatives and NaN to 0 — because on x86-64 without
    /// SSE4.1 `floor` is a libm call, the most expensive operation of this per-voxel path.
    #[inline]
    pub fn axis_bin(x: f64, b: usize) -> usize {
        ((x * b as f64) as usize).min(b - 1)
    }
    /// Linear bin index of a feature vector.
    #[inline]
    pub fn bin_of(&self, x: [f64; 2]) -> usize {
        Self::axis_bin(x[0], self.bins[0]) + self.bins[0] * Self::axis_bin(x[1], self.bins[1])
    }
    /// Centre of bin `b` in feature coordinates.
    pub fn centre(&self, b: usize) -> [f64; 2] {
        let bx = b % self.bins[0];
        let by = b / self.bins[0];
        [
            (bx as f64 + 0.5) / self.bins[0] as f64,
            (by as f64 + 0.5) / self.bins[1] as f64,
        ]
    }
    /// Adds one weighted feature vector (the f64 reference of the GPU histogram kernel).
    pub fn add(&mut self, x: [f64; 2], w: f64) {
        let b = self.bin_of(x);
        let c = self.centre(b);
        let d = [x[0] - c[0], x[1] - c[1]];
        self.count[b] += w;
        self.sum[b][0] += w * x[0];
        self.sum[b][1] += w * x[1];
        self.m2[b][0] += w * d[0] * d[0];
        self.m2[b][1] += w * d[0] * d[1];
        self.m2[b][2] += w * d[1] * d[1];
    }
    /// Total weight.
    pub fn total(&self) -> f64 {
        self.count.iter().sum()
    }
    /// Mean of the vectors in bin `b` (None for an empty bin).
    pub fn bin_mean(&self, b: usize) -> Option<[f64; 2]> {
        let n = self.count[b];
        (n > 0.0).then(|| [self.sum[b][0] / n, self.sum[b][1] / n])
    }
    /// Covariance (1/n normalization) of the vectors in bin `b` as [xx, xy, yy]
    /// (None for an empty bin). Computed from moments about the bin centre, whose deviations
    /// are at most a bin width, so the subtraction below loses no significant digits.
    pub fn bin_cov(&self, b: usize) -> Option<[f64; 3]> {
        let n = self.count[b];
        if n <= 0.0 {
            return None;
        }
        let c = self.centre(b);
        let m = [self.sum[b][0] / n - c[0], self.sum[b][1] / n - c[1]];
        let xx = (self.m2[b][0] / n - m[0] * m[0]).max(0.0);
        let yy = (self.m2[b][2] / n - m[1] * m[1]).max(0.0);
        let xy = self.m2[b][1] / n - m[0] * m[1];
        Some([xx, xy, yy])
    }
    /// Indices of non-empty bins.
    pub fn occupied(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.len()).filter(|&b| self.count[b] > 0.0)
    }

    /// The histogram with 2×2 bins merged (both bin counts must be even). Exact: counts and
    /// sums add, and second moments are moved to the coarse centre C by
    /// Σ(x−C)(x−C)ᵀ = Σ(x−c)(x−c)ᵀ + d·Σ(x−c)ᵀ + Σ(x−c)·dᵀ + n·d·dᵀ with d = c − C.
    /// `None` unless both bin counts are even.
    pub fn coarsen(&self) -> Option<Histogram2D> {
        let [bx, by] = self.bins;
        if bx % 2 != 0 || by % 2 != 0 || bx < 2 || by < 2 {
            return None;
        }
        let mut out = Histogram2D::new([bx / 2, by / 2]);
        for b in 0..self.len() {
            let n = self.count[b];
            if n == 0.0 {
                continue;
            }
            let (ix, iy) = (b % bx, b / bx);
            let cb = ix / 2 + (bx / 2) * (iy / 2);
            let c = self.centre(b);
            let cc = out.centre(cb);
            let d = [c[0] - cc[0], c[1] - cc[1]];
            let s = [self.sum[b][0] - n * c[0], self.sum[b][1] - n * c[1]];
            out.count[cb] += n;
            out.sum[cb][0] += self.sum[b][0];
            out.sum[cb][1] += self.sum[b][1];
            out.m2[cb][0] += self.m2[b][0] + 2.0 * d[0] * s[0] + n * d[0] * d[0];
            out.m2[cb][1] += self.m2[b][1] + d[0] * s[1] + s[0] * d[1] + n * d[0] * d[1];
            out.m2[cb][2] += self.m2[b][2] + 2.0 * d[1] * s[1] + n * d[1] * d[1];
        }
        Some(out)
    }
}

/// A [`Histogram2D`] accumulated in the 64-bit fixed point of the GPU histogram kernel
/// (`glsl/features/features.comp`): per bin the count and, in units of 2^-31 bin widths,
/// the rounded deviations from the bin centre and their products. Integer sums are exact,
/// so histograms of disjoint parts of a volume add up to the whole volume's bit for bit,
/// in any order (the CPU path of a distributed fit); [`FixedHistogram::words`] has the GPU
/// kernel's layout for `features::gpu::decode_histogram`.
#[derive(Clone, Debug)]
pub struct FixedHistogram {
    bins: [usize; 2],
    q: Vec<u64>,
}

impl FixedHistogram {
    /// An empty histogram.
    pub fn new(bins: [usize; 2]) -> Self {
        Self {
            bins,
            q: vec![0; 6 * bins[0] * bins[1]],
        }
    }
    /// Adds one feature vector.
    pub fn add(&mut self, x: [f64; 2]) {
        const S: f64 = 2147483648.0;
        let bx = Histogram2D::axis_bin(x[0], self.bins[0]);
        let by = Histogram2D::axis_bin(x[1], self.bins[1]);
        let dx = x[0].clamp(0.0, 1.0) * self.bins[0] as f64 - (bx as f64 + 0.5);
        let dy = x[1].clamp(0.0, 1.0) * self.bins[1] as f64 - (by as f64 + 0.5);
        let q = &mut self.q[6 * (bx + self.bins[0] * by)..][..6];
        let v = [1.0, dx * S, dy * S, dx * dx * S, dx * dy * S, dy * dy * S];
        for (acc, x) in q.iter_mut().zip(v) {
            *acc = acc.wrapping_add(x.round() as i64 as u64);
        }
    }
    /// The bins.
    pub fn bins(&self) -> [usize; 2] {
        self.bins
    }
    /// Adds another histogram's sums (exact: wrapping 64-bit integer sums).
    pub fn merge(&mut self, other: &Self) {
        for (a, b) in self.q.iter_mut().zip(&other.q) {
            *a = a.wrapping_add(*b);
        }
    }
    /// The GPU kernel's words: 12 u32 per bin, low word first.
    pub fn words(&self) -> Vec<u32> {
        self.q
            .iter()
            .flat_map(|&x| [x as u32, (x >> 32) as u32])
            .collect()
    }
}

/// An exact feature vector shared by `count` voxels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Atom {
    /// The feature vector.
    pub at: [f64; 2],
    /// How many voxels have exactly this vector.
    pub count: f64,
}

/// Feature vectors that at least `min_count` of `points` share exactly (bit for bit), and that
/// are not alone in their bin of a `bins` histogram (a bin holding one distinct vector already
/// has zero within-bin scatter), sorted by bin.
///
/// Two passes over runs of identical consecutive vectors, each split over the cores: weighted
/// Misra–Gries summaries with [`ATOM_SLOTS`] slots per bin (merged across threads as mergeable
/// summaries; they keep every vector holding more than a quarter of its bin, of a sample of
/// every [`ATOM_SAMPLE_STRIDE`]-th vector from [`ATOM_SAMPLE_MIN`] vectors on), then exact
/// counts of the kept vectors. A vector with a smaller share of its bin may be missed, which
/// only costs grouped EM tightness, never correctness. The voxels are cut into at most 8 chunks
/// by their number alone (one thread each), so the result is the same on every machine.
pub fn find_atoms(points: &[[f32; 2]], bins: [usize; 2], min_count: f64) -> Vec<Atom> {
    let nb = bins[0] * bins[1];
    if nb == 0 || points.is_empty() {
        return Vec::new();
    }
    let bin = |p: &[f32; 2]| {
        Histogram2D::axis_bin(f64::from(p[0]), bins[0])
            + bins[0] * Histogram2D::axis_bin(f64::from(p[1]), bins[1])
    };
    // The chunking depends on the data size only, never on the machine's cores, so that every
    // machine finds the same atoms (one thread per chunk; at most 8).
    let nt = points.len().div_ceil(1 << 20).clamp(1, 8);
    let chunks: Vec<&[[f32; 2]]> = points.chunks(points.len().div_ceil(nt)).collect();
    // Pass 1: a summary per chunk, merged. On large inputs it reads every
    // ATOM_SAMPLE_STRIDE-th vector only: it just nominates candidates (pass 2 counts them
    // exactly), and a vector holding a quarter of a bin of a large volume holds about a
    // quarter of its sample too.
    let stride = if points.len() >= ATOM_SAMPLE_MIN {
        ATOM_SAMPLE_STRIDE
    } else {
        1
    };
    let summaries: Vec<Summary> = std::thread::scope(|s| {
        let hs: Vec<_> = chunks
            .iter()
            .map(|c| s.spawn(move || summarize(c, nb, &bin, stride)))
            .collect();
        hs.into_iter()
            .map(|h| h.join().expect("atom summary thread panicked"))
            .collect()
    });
    let mut sum = Summary::new(nb);
    for t in &summaries {
        sum.merge(t);
    }
    // Pass 2: exact counts of the kept vectors and their bins' totals, per chunk, added.
    // Only bins with a kept vector matter (a few thousand at most), so the counts live in a
    // compact list indexed through one shared bin → slot table; dense per-chunk arrays of
    // ATOM_SLOTS·B² entries would cost O(B²) to clear per chunk.
    let (first, kept) = kept_slots(&sum, nb);
    let counts: Vec<(Vec<u64>, Vec<u64>)> = std::thread::scope(|s| {
        let (first, kept) = (&first, &kept);
        let hs: Vec<_> = chunks
            .iter()
            .map(|c| {
                s.spawn(move || {
                    let mut exact = vec![0u64; kept.len()];
                    let mut total = vec![0u64; kept.len()];
                    count_kept(c, &bin, first, kept, &mut exact, &mut total);
                    (exact, total)
                })
            })
            .collect();
        hs.into_iter()
            .map(|h| h.join().expect("atom count thread panicked"))
            .collect()
    });
    let mut exact = vec![0u64; kept.len()];
    let mut total = vec![0u64; kept.len()];
    for (e, t) in &counts {
        exact.iter_mut().zip(e).for_each(|(a, b)| *a += b);
        total.iter_mut().zip(t).for_each(|(a, b)| *a += b);
    }
    atoms_from(&kept, &first, &exact, &total, min_count)
}

/// The kept (bin, key) slots of a merged summary and, per bin, the index of its first kept
/// slot (`u32::MAX`: none). Only bins with a kept vector matter (a few thousand at most), so
/// the exact counts live in a compact list indexed through one shared bin → slot table;
/// dense per-chunk arrays of ATOM_SLOTS·B² entries would cost O(B²) to clear per chunk.
fn kept_slots(sum: &Summary, nb: usize) -> (Vec<u32>, Vec<(usize, u64)>) {
    let mut kept: Vec<(usize, u64)> = Vec::new();
    for b in 0..nb {
        let at = kept.len();
        for i in ATOM_SLOTS * b..ATOM_SLOTS * (b + 1) {
            if sum.cnt[i] > 0 {
                kept.push((b, sum.keys[i]));
            }
        }
        // Within a bin by key, so that the atoms' order does not depend on the slots'.
        kept[at..].sort_unstable();
    }
    let first = first_of(&kept, nb);
    (first, kept)
}

/// Index of each bin's first entry in `kept` (sorted by bin; `u32::MAX` for none).
fn first_of(kept: &[(usize, u64)], nb: usize) -> Vec<u32> {
    let mut first = vec![u32::MAX; nb];
    for (i, &(b, _)) in kept.iter().enumerate().rev() {
        first[b] = i as u32;
    }
    first
}

/// Adds the exact counts of the kept vectors, and their bins' totals, over `points`.
fn count_kept(
    points: &[[f32; 2]],
    bin: &(impl Fn(&[f32; 2]) -> usize + Sync),
    first: &[u32],
    kept: &[(usize, u64)],
    exact: &mut [u64],
    total: &mut [u64],
) {
    for (k, b, r) in runs(points, bin) {
        let f = first[b];
        if f == u32::MAX {
            continue;
        }
        let f = f as usize;
        total[f] += r;
        for i in f..kept.len() {
            if kept[i].0 != b {
                break;
            }
            if kept[i].1 == k {
                exact[i] += r;
            }
        }
    }
}

/// The atoms among the kept vectors: at least `min_count` (and 2) voxels, not alone in
/// their bin.
fn atoms_from(
    kept: &[(usize, u64)],
    first: &[u32],
    exact: &[u64],
    total: &[u64],
    min_count: f64,
) -> Vec<Atom> {
    let mut out = Vec::new();
    for (i, &(b, k)) in kept.iter().enumerate() {
        let c = exact[i];
        let bin_total = total[first[b] as usize];
        if c as f64 >= min_count.max(2.0) && c < bin_total {
            out.push(Atom {
                at: [
                    f64::from(f32::from_bits((k >> 32) as u32)),
                    f64::from(f32::from_bits(k as u32)),
                ],
                count: c as f64,
            });
        }
    }
    out
}

/// [`find_atoms`] over vectors that arrive in order, a slab at a time, with memory
/// independent of their number: the same chunks, sampling and summaries (so the same atoms,
/// bit for bit), fed sequentially. Two passes over the vectors: [`AtomStream::summarize`]
/// every slab, [`AtomStream::end_summary`], [`AtomStream::count`] every slab again,
/// [`AtomStream::finish`]. Memory: two summaries, 32·[`ATOM_SLOTS`] bytes per bin.
pub struct AtomStream {
    bins: [usize; 2],
    n: u64,
    chunk: u64,
    stride: u64,
    at: u64,
    cur: Summary,
    merged: Summary,
    run: Option<(u64, usize, u64)>,
    first: Vec<u32>,
    kept: Vec<(usize, u64)>,
    exact: Vec<u64>,
    total: Vec<u64>,
}

impl AtomStream {
    /// A finder for `n` vectors binned by a `bins` histogram.
    pub fn new(n: u64, bins: [usize; 2]) -> Self {
        let nb = bins[0] * bins[1];
        let nt = n.div_ceil(1 << 20).clamp(1, 8);
        let stride = if n >= ATOM_SAMPLE_MIN as u64 {
            ATOM_SAMPLE_STRIDE as u64
        } else {
            1
        };
        Self {
            bins,
            n,
            chunk: n.div_ceil(nt).max(1),
            stride,
            at: 0,
            cur: Summary::new(nb),
            merged: Summary::new(nb),
            run: None,
            first: Vec::new(),
            kept: Vec::new(),
            exact: Vec::new(),
            total: Vec::new(),
        }
    }
    fn bin(&self, p: &[f32; 2]) -> usize {
        Histogram2D::axis_bin(f64::from(p[0]), self.bins[0])
            + self.bins[0] * Histogram2D::axis_bin(f64::from(p[1]), self.bins[1])
    }
    fn flush_run(&mut self) {
        if let Some((k, b, r)) = self.run.take() {
            self.cur.add(b, k, r);
        }
    }
    fn end_chunk(&mut self) {
        self.flush_run();
        self.merged.merge(&self.cur);
        self.cur.keys.fill(0);
        self.cur.cnt.fill(0);
    }
    /// Pass 1: the next vectors in order.
    pub fn summarize(&mut self, points: &[[f32; 2]]) {
        for p in points {
            let off = self.at % self.chunk;
            if off == 0 && self.at > 0 {
                self.end_chunk();
            }
            self.at += 1;
            if !off.is_multiple_of(self.stride) {
                continue;
            }
            self.visit(p);
        }
    }
    /// Pass 1 at one sampled vector: extends the current run of identical vectors or starts
    /// a new one.
    fn visit(&mut self, p: &[f32; 2]) {
        if !(p[0].is_finite() && p[1].is_finite()) {
            // Unsampled runs (stride 1) end at a non-finite vector, sampled ones skip it.
            if self.stride == 1 {
                self.flush_run();
            }
            return;
        }
        let k = atom_key(p);
        match &mut self.run {
            Some((rk, _, r)) if *rk == k => *r += 1,
            _ => {
                self.flush_run();
                self.run = Some((k, self.bin(p), 1));
            }
        }
    }
    /// Whether pass 1 reads the vector with index `i` (of the `n` announced): the others
    /// only advance the position.
    pub fn is_sampled(&self, i: u64) -> bool {
        (i % self.chunk).is_multiple_of(self.stride)
    }
    /// Pass 1 for the vectors with indices `[first, first + count)` (the next ones in
    /// order: a process of a distributed run continuing the summary of the vectors before
    /// its own), given only the sampled ones ([`AtomStream::is_sampled`]) in order. Equal
    /// to [`AtomStream::summarize`] of all `count` vectors.
    ///
    /// # Panics
    /// When `sampled` holds fewer vectors than the range samples.
    pub fn summarize_sampled(&mut self, first: u64, count: u64, sampled: &[[f32; 2]]) {
        let mut pts = sampled.iter();
        let end = first + count;
        let mut i = first;
        while i < end {
            let off = i % self.chunk;
            // The next sampled index at or after i: a multiple of the stride within the
            // chunk, or the next chunk's start.
            let next = off.div_ceil(self.stride) * self.stride;
            if next >= self.chunk {
                i += self.chunk - off;
                continue;
            }
            i += next - off;
            if i >= end {
                break;
            }
            if i.is_multiple_of(self.chunk) && i > 0 {
                self.end_chunk();
            }
            let p = pts
                .next()
                .expect("a sampled vector for every sampled index");
            self.visit(p);
            i += 1;
        }
        self.at = end;
    }
    /// The state of pass 1 as bytes, to hand on to the process holding the next vectors.
    pub fn state(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let mut put = |x: u64| out.extend_from_slice(&x.to_le_bytes());
        put(self.at);
        match self.run {
            Some((k, b, r)) => [1, k, b as u64, r].into_iter().for_each(&mut put),
            None => [0, 0, 0, 0].into_iter().for_each(&mut put),
        }
        for sm in [&self.cur, &self.merged] {
            let used: Vec<usize> = (0..sm.cnt.len()).filter(|&i| sm.cnt[i] > 0).collect();
            put(used.len() as u64);
            for i in used {
                [i as u64, sm.keys[i], sm.cnt[i]]
                    .into_iter()
                    .for_each(&mut put);
            }
        }
        out
    }
    /// Continues from a [`AtomStream::state`] of a finder for the same `n` and bins.
    ///
    /// # Errors
    /// A malformed state.
    pub fn load_state(&mut self, b: &[u8]) -> Result<(), String> {
        let w: Vec<u64> = b
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect();
        let bad = || "a malformed atom-summary state".to_string();
        let mut it = w.into_iter();
        let mut next = || it.next().ok_or_else(bad);
        self.at = next()?;
        let (f, k, bn, r) = (next()?, next()?, next()?, next()?);
        self.run = (f == 1).then_some((k, bn as usize, r));
        for which in 0..2 {
            let n = next()?;
            let sm = if which == 0 {
                &mut self.cur
            } else {
                &mut self.merged
            };
            sm.keys.fill(0);
            sm.cnt.fill(0);
            for _ in 0..n {
                let (i, key, c) = (next()? as usize, next()?, next()?);
                if i >= sm.cnt.len() {
                    return Err(bad());
                }
                sm.keys[i] = key;
                sm.cnt[i] = c;
            }
        }
        Ok(())
    }
    /// Ends pass 1 (after all `n` vectors).
    pub fn end_summary(&mut self) {
        if self.at > 0 {
            self.end_chunk();
        }
        let nb = self.bins[0] * self.bins[1];
        let (first, kept) = kept_slots(&self.merged, nb);
        self.exact = vec![0; kept.len()];
        self.total = vec![0; kept.len()];
        self.first = first;
        self.kept = kept;
        self.cur = Summary::new(0);
        self.merged = Summary::new(0);
    }
    /// Pass 2: the same vectors again, in any cut into slabs.
    pub fn count(&mut self, points: &[[f32; 2]]) {
        let bins = self.bins;
        let bin = move |p: &[f32; 2]| {
            Histogram2D::axis_bin(f64::from(p[0]), bins[0])
                + bins[0] * Histogram2D::axis_bin(f64::from(p[1]), bins[1])
        };
        // On every CPU thread, a contiguous part of the points each, with counts of its own
        // (integer counts: their sum is the same whatever the cut).
        let threads = std::thread::available_parallelism()
            .map_or(1, usize::from)
            .min(points.len() / (1 << 16))
            .max(1);
        if threads == 1 {
            count_kept(
                points,
                &bin,
                &self.first,
                &self.kept,
                &mut self.exact,
                &mut self.total,
            );
            return;
        }
        let (first, kept) = (&self.first, &self.kept);
        let part = points.len().div_ceil(threads);
        let parts: Vec<(Vec<u64>, Vec<u64>)> = std::thread::scope(|sc| {
            let runs: Vec<_> = points
                .chunks(part)
                .map(|pts| {
                    let bin = &bin;
                    sc.spawn(move || {
                        let mut exact = vec![0u64; kept.len()];
                        let mut total = vec![0u64; kept.len()];
                        count_kept(pts, bin, first, kept, &mut exact, &mut total);
                        (exact, total)
                    })
                })
                .collect();
            runs.into_iter()
                .map(|h| h.join().expect("a counting thread panicked"))
                .collect()
        });
        for (exact, total) in parts {
            for (a, b) in self.exact.iter_mut().zip(exact) {
                *a += b;
            }
            for (a, b) in self.total.iter_mut().zip(total) {
                *a += b;
            }
        }
    }
    /// The candidates nominated by pass 1, as (bin, key) pairs (after
    /// [`AtomStream::end_summary`]).
    pub fn candidates(&self) -> &[(usize, u64)] {
        &self.kept
    }
    /// Replaces the candidates (e.g. by the union of every process's in a distributed run)
    /// before pass 2; duplicates are dropped.
    pub fn set_candidates(&mut self, mut kept: Vec<(usize, u64)>) {
        kept.sort_unstable();
        kept.dedup();
        let nb = self.bins[0] * self.bins[1];
        kept.retain(|&(b, _)| b < nb);
        self.first = first_of(&kept, nb);
        self.exact = vec![0; kept.len()];
        self.total = vec![0; kept.len()];
        self.kept = kept;
    }
    /// The exact counts of pass 2 so far: per candidate, and per candidate's bin (at the
    /// bin's first candidate), for summing across processes before [`AtomStream::finish`].
    pub fn counts_mut(&mut self) -> (&mut [u64], &mut [u64]) {
        (&mut self.exact, &mut self.total)
    }
    /// Number of vectors announced.
    pub fn len(&self) -> u64 {
        self.n
    }
    /// True when no vector was announced.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }
    /// The atoms holding at least `min_count` vectors.
    pub fn finish(self, min_count: f64) -> Vec<Atom> {
        // A process of a distributed run may hold no vectors itself but count the united
        // candidates; with no candidates there is nothing to find.
        if self.kept.is_empty() || self.bins[0] * self.bins[1] == 0 {
            return Vec::new();
        }
        atoms_from(&self.kept, &self.first, &self.exact, &self.total, min_count)
    }
}

/// Misra–Gries slots per bin of [`find_atoms`]: a vector holding more than 1/(SLOTS + 1) of
/// its bin is always nominated.
pub const ATOM_SLOTS: usize = 3;

#[inline]
fn atom_key(p: &[f32; 2]) -> u64 {
    (u64::from(p[0].to_bits()) << 32) | u64::from(p[1].to_bits())
}

/// Runs of bit-identical consecutive finite vectors (flat regions of a volume) as
/// (key, bin, length).
fn runs<'a>(
    points: &'a [[f32; 2]],
    bin: &'a (impl Fn(&[f32; 2]) -> usize + Sync),
) -> impl Iterator<Item = (u64, usize, u64)> + 'a {
    let mut i = 0;
    std::iter::from_fn(move || {
        while i < points.len() && !(points[i][0].is_finite() && points[i][1].is_finite()) {
            i += 1;
        }
        let p = points.get(i)?;
        let k = atom_key(p);
        let start = i;
        i += 1;
        while i < points.len() && atom_key(&points[i]) == k {
            i += 1;
        }
        Some((k, bin(p), (i - start) as u64))
    })
}

/// Weighted Misra–Gries summaries, [`ATOM_SLOTS`] (key, counter) slots per bin (counter 0 =
/// free slot).
struct Summary {
    keys: Vec<u64>,
    cnt: Vec<u64>,
}

impl Summary {
    fn new(nb: usize) -> Self {
        Self {
            keys: vec![0; ATOM_SLOTS * nb],
            cnt: vec![0; ATOM_SLOTS * nb],
        }
    }
    /// Adds `r` occurrences of `k` to bin `b`.
    #[inline]
    fn add(&mut self, b: usize, k: u64, mut r: u64) {
        let ks = &mut self.keys[ATOM_SLOTS * b..ATOM_SLOTS * (b + 1)];
        let cs = &mut self.cnt[ATOM_SLOTS * b..ATOM_SLOTS * (b + 1)];
        if let Some(s) = (0..ATOM_SLOTS).find(|&s| cs[s] > 0 && ks[s] == k) {
            cs[s] += r;
            return;
        }
        if !cs.contains(&0) {
            let d = r.min(cs.iter().copied().min().unwrap_or(0));
            cs.iter_mut().for_each(|c| *c -= d);
            r -= d;
        }
        if r > 0 {
            if let Some(s) = (0..ATOM_SLOTS).find(|&s| cs[s] == 0) {
                ks[s] = k;
                cs[s] = r;
            }
        }
    }
    /// Merges another summary (Agarwal et al. 2012): counters of equal keys add, then all are
    /// lowered by the (SLOTS+1)-th largest and the top SLOTS kept.
    fn merge(&mut self, o: &Summary) {
        for b in 0..self.cnt.len() / ATOM_SLOTS {
            let r = ATOM_SLOTS * b..ATOM_SLOTS * (b + 1);
            // Most bins are empty in the other summary: nothing to merge there (the result
            // of the rule below is then this summary unchanged). The buffer lives on the
            // stack: a per-bin allocation would make the merge cost grow with B².
            if o.cnt[r.clone()].iter().all(|&c| c == 0) {
                continue;
            }
            let mut buf = [(0u64, 0u64); 2 * ATOM_SLOTS];
            let mut n = 0;
            for (&k, &c) in self.keys[r.clone()]
                .iter()
                .zip(&self.cnt[r.clone()])
                .chain(o.keys[r.clone()].iter().zip(&o.cnt[r.clone()]))
            {
                if c == 0 {
                    continue;
                }
                match buf[..n].iter_mut().find(|e| e.0 == k) {
                    Some(e) => e.1 += c,
                    None => {
                        buf[n] = (k, c);
                        n += 1;
                    }
                }
            }
            let all = &mut buf[..n];
            all.sort_unstable_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
            let cut = all.get(ATOM_SLOTS).map_or(0, |e| e.1);
            for (s, i) in r.enumerate() {
                match all.get(s) {
                    Some(&(k, c)) if c > cut => {
                        self.keys[i] = k;
                        self.cnt[i] = c - cut;
                    }
                    _ => {
                        self.keys[i] = 0;
                        self.cnt[i] = 0;
                    }
                }
            }
        }
    }
}

/// One chunk's summary.
fn summarize(
    points: &[[f32; 2]],
    nb: usize,
    bin: &(impl Fn(&[f32; 2]) -> usize + Sync),
    stride: usize,
) -> Summary {
    let mut s = Summary::new(nb);
    if stride <= 1 {
        for (k, b, r) in runs(points, bin) {
            s.add(b, k, r);
        }
        return s;
    }
    // Runs of identical sampled vectors, as in `runs`.
    let mut run: Option<(u64, usize, u64)> = None;
    for p in points.iter().step_by(stride) {
        if !(p[0].is_finite() && p[1].is_finite()) {
            continue;
        }
        let k = atom_key(p);
        match &mut run {
            Some((rk, _, r)) if *rk == k => *r += 1,
            _ => {
                if let Some((rk, rb, r)) = run.take() {
                    s.add(rb, rk, r);
                }
                run = Some((k, bin(p), 1));
            }
        }
    }
    if let Some((rk, rb, r)) = run {
        s.add(rb, rk, r);
    }
    s
}

/// Inputs from this many vectors on sample every [`ATOM_SAMPLE_STRIDE`]-th one in
/// [`find_atoms`]'s first pass (4 Mi: a 160³ volume).
pub const ATOM_SAMPLE_MIN: usize = 1 << 22;

/// Sampling stride of [`find_atoms`]'s first pass on large inputs. Odd, so that it does not
/// follow power-of-two volume rows.
pub const ATOM_SAMPLE_STRIDE: usize = 7;

#[cfg(test)]
mod tests {
    use super::Histogram2D;

    /// The truncating `axis_bin` is ⌊x·b⌋ clamped to [0, b − 1], with NaN and negatives at 0:
    /// checked against the floor form on bin edges, their neighbours, out-of-range values and
    /// random coordinates.
    #[test]
    fn axis_bin_is_the_clamped_floor() {
        let floor_form = |x: f64, b: usize| {
            let i = (x * b as f64).floor();
            if i <= 0.0 || i.is_nan() {
                0
            } else {
                (i as usize).min(b - 1)
            }
        };
        let mut xs = vec![
            0.0,
            -0.0,
            -1e-300,
            -0.5,
            1.0,
            1.0 + 1e-12,
            2.0,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MIN_POSITIVE,
        ];
        for b in [1usize, 2, 3, 64, 255, 256, 512] {
            for i in 0..=b {
                let e = i as f64 / b as f64;
                xs.extend([e, e.next_down_compat(), e.next_up_compat()]);
            }
        }
        let mut s = 0x9E37_79B9_7F4A_7C15u64;
        for _ in 0..10_000 {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            xs.push((s >> 11) as f64 / (1u64 << 53) as f64 * 1.2 - 0.1);
        }
        for b in [1usize, 2, 3, 64, 255, 256, 512] {
            for &x in &xs {
                assert_eq!(
                    Histogram2D::axis_bin(x, b),
                    floor_form(x, b),
                    "x = {x:e}, b = {b}"
                );
            }
        }
    }

    /// `f64::next_up`/`next_down` are newer than the crate's MSRV.
    trait NextCompat {
        fn next_up_compat(self) -> Self;
        fn next_down_compat(self) -> Self;
    }
    impl NextCompat for f64 {
        fn next_up_compat(self) -> f64 {
            if self == 0.0 {
                f64::from_bits(1)
            } else if self > 0.0 {
                f64::from_bits(self.to_bits() + 1)
            } else {
                f64::from_bits(self.to_bits() - 1)
            }
        }
        fn next_down_compat(self) -> f64 {
            -(-self).next_up_compat()
        }
    }
}
