//! Distributed voxel EM: [`DistData`] wraps one process's voxels (the EM data of its own
//! slab) so that every `EmData` operation returns the whole volume's result; every process
//! runs the same greedy-EM driver in lockstep on the combined results.
//!
//! Per operation, what crosses processes:
//! * E-step statistics (`accumulate`, the per-iteration step): one reduction of 6k + 1
//!   doubles, summed in a fixed order;
//! * candidate statistics: one reduction of 7 doubles per candidate;
//! * the exact log-likelihood (`set_fixed`): one reduction of one double;
//! * k-means++ (`d2_sample`): the processes' D² totals gathered, and the chosen position
//!   broadcast from the process whose items the global cumulative fraction falls into, so
//!   the item is the one process would pick over the concatenated voxels (slab order is
//!   voxel order);
//! * worst-explained seeds: one gather per seed of each process's best remaining item, the
//!   lowest (the lowest rank on ties, i.e. the first in voxel order) chosen, exactly the
//!   one-process greedy choice.
//!
//! The results equal one process's up to the order of f64 additions (the CPU twin's f64
//! sums; the GPU E-step's f32 partial sums follow each process's chunks).

use super::{all_gather, all_reduce_f64, broadcast, Comm};
use crate::gmm::{Candidate, EmData, GmmError, Mixture, SuffStats};

/// One process's EM data seen as the whole volume's.
pub struct DistData<'c, D: EmData> {
    inner: D,
    comm: &'c dyn Comm,
    total: f64,
}

fn comm_err(e: super::CommError) -> GmmError {
    GmmError::Device(format!("distributed run: {e}"))
}

impl<'c, D: EmData> DistData<'c, D> {
    /// Wraps this process's data.
    ///
    /// # Errors
    /// Failed exchanges.
    pub fn new(inner: D, comm: &'c dyn Comm) -> Result<Self, GmmError> {
        let mut t = [inner.total_weight()];
        all_reduce_f64(comm, &mut t, |a, b| a + b).map_err(comm_err)?;
        Ok(Self {
            inner,
            comm,
            total: t[0],
        })
    }

    fn sum(&self, v: &mut [f64]) -> Result<(), GmmError> {
        all_reduce_f64(self.comm, v, |a, b| a + b).map_err(comm_err)
    }

    fn reduce_stats(&self, st: &[SuffStats]) -> Result<Vec<SuffStats>, GmmError> {
        let mut v: Vec<f64> = Vec::new();
        for s in st {
            v.extend_from_slice(&s.n);
            v.extend(s.s.iter().flatten());
            v.extend(s.m.iter().flatten());
            v.push(s.loglik);
        }
        self.sum(&mut v)?;
        let mut at = 0;
        let mut out = Vec::with_capacity(st.len());
        for s in st {
            let k = s.k();
            let mut r = SuffStats::zeros(k);
            r.n.copy_from_slice(&v[at..at + k]);
            at += k;
            for j in 0..k {
                r.s[j] = [v[at], v[at + 1]];
                at += 2;
            }
            for j in 0..k {
                r.m[j] = [v[at], v[at + 1], v[at + 2]];
                at += 3;
            }
            r.loglik = v[at];
            at += 1;
            r.weight = self.total;
            out.push(r);
        }
        Ok(out)
    }

    /// `pos` of process `root` on every process.
    fn share(&self, root: usize, pos: Option<[f64; 2]>) -> Result<Option<[f64; 2]>, GmmError> {
        let mine = match pos {
            Some(p) if self.comm.rank() == root => p.iter().flat_map(|x| x.to_le_bytes()).collect(),
            _ => Vec::new(),
        };
        let b = broadcast(self.comm, root, mine).map_err(comm_err)?;
        Ok(decode_pos(&b))
    }
}

fn decode_pos(b: &[u8]) -> Option<[f64; 2]> {
    (b.len() == 16).then(|| {
        let f = |i: usize| f64::from_le_bytes(b[8 * i..8 * i + 8].try_into().expect("8 bytes"));
        [f(0), f(1)]
    })
}

impl<D: EmData> EmData for DistData<'_, D> {
    fn kind(&self) -> &'static str {
        self.inner.kind()
    }
    fn total_weight(&self) -> f64 {
        self.total
    }
    fn loglik_rounding(&self) -> f64 {
        self.inner.loglik_rounding()
    }
    fn accumulate(&mut self, mix: &Mixture, shifts: &[[f64; 2]]) -> Result<SuffStats, GmmError> {
        let st = self.inner.accumulate(mix, shifts)?;
        Ok(self
            .reduce_stats(std::slice::from_ref(&st))?
            .pop()
            .expect("one"))
    }
    fn d2_sample(&mut self, centres: &[[f64; 2]], u: f64) -> Result<Option<[f64; 2]>, GmmError> {
        let mine = self.inner.d2_total(centres)?;
        let all = all_gather(self.comm, mine.to_le_bytes().to_vec()).map_err(comm_err)?;
        let totals: Vec<f64> = all
            .iter()
            .map(|b| f64::from_le_bytes(b[..8].try_into().unwrap_or([0; 8])))
            .collect();
        let total: f64 = totals.iter().sum();
        if total.is_nan() || total <= 0.0 {
            return Ok(None);
        }
        let target = u.clamp(0.0, 1.0) * total;
        // The process whose items the target falls into (the last one with weight if
        // rounding carries it past the end).
        let mut before = 0.0;
        let mut owner = None;
        for (r, &t) in totals.iter().enumerate() {
            if t > 0.0 {
                owner = Some((r, before));
                if before + t > target {
                    break;
                }
            }
            before += t;
        }
        let (root, offset) = owner.expect("a process with positive total");
        let pos = if self.comm.rank() == root {
            self.inner.d2_pick(centres, target - offset)?
        } else {
            None
        };
        self.share(root, pos)
    }
    fn set_fixed(&mut self, mix: &Mixture) -> Result<f64, GmmError> {
        let mean = self.inner.set_fixed(mix)?;
        let mut v = [mean * self.inner.total_weight()];
        self.sum(&mut v)?;
        Ok(v[0] / self.total)
    }
    fn worst_explained(&mut self, count: usize, min_sep: f64) -> Result<Vec<[f64; 2]>, GmmError> {
        let mut chosen: Vec<[f64; 2]> = Vec::new();
        while chosen.len() < count {
            let mine = self.inner.worst_next(&chosen, min_sep)?;
            let b = match mine {
                Some((l, p)) => [l, p[0], p[1]]
                    .iter()
                    .flat_map(|x| x.to_le_bytes())
                    .collect(),
                None => Vec::new(),
            };
            let all = all_gather(self.comm, b).map_err(comm_err)?;
            let mut best: Option<(f64, [f64; 2])> = None;
            for part in &all {
                if part.len() != 24 {
                    continue;
                }
                let f = |i: usize| {
                    f64::from_le_bytes(part[8 * i..8 * i + 8].try_into().expect("8 bytes"))
                };
                let (l, p) = (f(0), [f(1), f(2)]);
                if best.is_none_or(|(b, _)| l < b) {
                    best = Some((l, p));
                }
            }
            match best {
                Some((_, p)) => chosen.push(p),
                None => break,
            }
        }
        Ok(chosen)
    }
    fn accumulate_candidates(&mut self, cands: &[Candidate]) -> Result<Vec<SuffStats>, GmmError> {
        let st = self.inner.accumulate_candidates(cands)?;
        self.reduce_stats(&st)
    }
}
