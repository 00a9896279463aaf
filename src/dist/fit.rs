//! The distributed histogram fit: every process streams its own slab, the histogram and
//! its atoms are reduced (`features::stream::stream_histogram_reduced`), rank 0 runs greedy
//! EM on the whole volume's histogram, and the exact log-likelihood of each mixture it
//! needs is summed over every process's slab.
//!
//! Traffic: the normalization (three reductions of one or two values), the histogram
//! (48 bytes per bin, once), the atom candidates and their counts, and per exact
//! log-likelihood one broadcast mixture (48 bytes per component) and one reduction of two
//! values. EM itself exchanges nothing: it runs on the histogram, whose size does not depend
//! on the volume's.

use std::ops::ControlFlow;

use super::{broadcast, check_split, Comm, CommError, CommReduce};
use crate::features::stream::{StreamOptions, Streamed};
use crate::features::FeatureError;
use crate::fitting::{
    fit_streamed_reduced, prepare_streamed_reduced, stream_loglik_reduced, FitOutcome, FitSpec,
    Result,
};
use crate::gmm::{Gaussian2, Mixture, Progress};
use crate::gpu::Context;
use crate::volume::SlabSource;

/// A mixture as bytes (weights, means and covariances as f64, exactly).
pub fn encode_mixture(m: Option<&Mixture>) -> Vec<u8> {
    let mut v: Vec<f64> = Vec::new();
    if let Some(m) = m {
        v.push(m.k() as f64);
        for (w, c) in m.weights.iter().zip(&m.comps) {
            v.extend_from_slice(&[*w, c.mean[0], c.mean[1], c.cov[0], c.cov[1], c.cov[2]]);
        }
    }
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The mixture of [`encode_mixture`] (`None` for the end-of-fit message).
///
/// # Errors
/// A malformed message.
pub fn decode_mixture(b: &[u8]) -> std::result::Result<Option<Mixture>, CommError> {
    if b.is_empty() {
        return Ok(None);
    }
    let v: Vec<f64> = b
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    let k = v[0] as usize;
    if v.len() != 1 + 6 * k || k == 0 {
        return Err(CommError(format!("a mixture message of {} bytes", b.len())));
    }
    let mut weights = Vec::with_capacity(k);
    let mut comps = Vec::with_capacity(k);
    for j in 0..k {
        let c = &v[1 + 6 * j..7 + 6 * j];
        weights.push(c[0]);
        comps.push(
            Gaussian2::new([c[1], c[2]], [c[3], c[4], c[5]])
                .map_err(|e| CommError(format!("component {j} of a mixture message: {e}")))?,
        );
    }
    Ok(Some(Mixture { weights, comps }))
}

/// The distributed histogram fit of `src` (each process passes its own open source of the
/// same file). Rank 0 returns the outcome and the reduced histogram, the others `None`.
///
/// # Errors
/// Read, feature, fitting and exchange errors; a volume with fewer layers than processes.
pub fn fit(
    comm: &dyn Comm,
    ctx: Option<&Context>,
    src: &mut dyn SlabSource,
    o: &StreamOptions,
    spec: &FitSpec,
    axes: [&str; 2],
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<Option<(FitOutcome, Streamed)>> {
    check_split(comm, src.name(), src.dims()[2]).map_err(FeatureError::from)?;
    let r = CommReduce { comm };
    let st = prepare_streamed_reduced(ctx, src, o, &r)?;
    if comm.rank() == 0 {
        let mut announce = |m: &Mixture| -> std::result::Result<(), FeatureError> {
            broadcast(comm, 0, encode_mixture(Some(m)))?;
            Ok(())
        };
        let out = fit_streamed_reduced(ctx, &st, src, o, spec, axes, progress, &r, &mut announce)?;
        broadcast(comm, 0, encode_mixture(None)).map_err(FeatureError::from)?;
        Ok(Some((out, st)))
    } else {
        // Serve rank 0's log-likelihood passes until it says the fit is done.
        loop {
            let msg = broadcast(comm, 0, Vec::new()).map_err(FeatureError::from)?;
            match decode_mixture(&msg).map_err(FeatureError::from)? {
                Some(m) => {
                    stream_loglik_reduced(ctx, src, &st.norm, &m, o, &r)?;
                }
                None => return Ok(None),
            }
        }
    }
}
