//! Coarse-to-fine greedy EM on a histogram: the greedy insertions run on the histogram merged
//! 2×2 down to [`COARSE_MIN_BINS`] bins a side, then EM refines the mixture at each finer
//! level up to full resolution. It is faster than greedy EM at full resolution and may settle
//! in a different local optimum (`voxmix bench em` compares both).

use std::ops::ControlFlow;

use crate::features::{Atom, Histogram2D};
use crate::gmm::{
    greedy_em, EmData, EmValidParams, GmmError, GreedyResult, GreedyTarget, GroupedData, Progress,
};

/// Coarse-to-fine greedy EM merges 2×2 bins while both sides stay at least this large.
pub const COARSE_MIN_BINS: usize = 64;

/// The coarser levels of coarse-to-fine greedy EM, finest first: `h` merged 2×2 (exactly,
/// [`Histogram2D::coarsen`]) again and again while both sides stay ≥ [`COARSE_MIN_BINS`].
/// Empty when `h` is already that coarse or has an odd side.
pub fn coarse_levels(h: &Histogram2D) -> Vec<Histogram2D> {
    let mut out: Vec<Histogram2D> = Vec::new();
    loop {
        let last = out.last().unwrap_or(h);
        if last.bins.iter().any(|&b| b < 2 * COARSE_MIN_BINS) {
            break;
        }
        match last.coarsen() {
            Some(c) => out.push(c),
            None => break,
        }
    }
    out
}

/// Coarse-to-fine greedy EM: the greedy insertions (candidates, partial and intermediate EM)
/// on the coarsest of `levels` (see [`coarse_levels`]), then over-relaxed EM at each finer
/// level and finally on `data` itself (plain EM if `params.greedy_overrelax()` is off).
/// `atoms` are split out at every level. The returned
/// path holds the coarse greedy steps (their log-likelihoods are coarse-level bounds); the fit
/// is the one on `data`, its `total_iterations` counting every level.
///
/// # Errors
/// As [`greedy_em`].
pub fn coarse_to_fine_greedy(
    data: &mut dyn EmData,
    levels: &[Histogram2D],
    atoms: &[Atom],
    target: GreedyTarget,
    params: &EmValidParams,
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<GreedyResult, GmmError> {
    let Some(coarsest) = levels.last() else {
        return greedy_em(data, target, params, progress);
    };
    let mut gc = GroupedData::from_histogram_atoms(coarsest, atoms)?;
    let mut g = greedy_em(&mut gc, target, params, progress)?;
    let mut total = g.fit.total_iterations;
    let mut mix = g.fit.mixture.clone();
    let run = if params.greedy_overrelax() {
        crate::gmm::em_overrelaxed
    } else {
        crate::gmm::em
    };
    for h in levels.iter().rev().skip(1) {
        let mut d = GroupedData::from_histogram_atoms(h, atoms)?;
        let f = run(&mut d, mix, params, progress)?;
        total += f.iterations;
        mix = f.mixture;
    }
    let mut fine = run(data, mix, params, progress)?;
    fine.total_iterations = total + fine.iterations;
    fine.events.splice(0..0, g.fit.events.iter().copied());
    g.fit = fine;
    Ok(g)
}
