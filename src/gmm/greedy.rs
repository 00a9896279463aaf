//! Greedy EM (Verbeek, Vlassis & Kröse 2003): grow the mixture one component at a time.
//!
//! Start with one Gaussian (the data's mean and covariance). To insert a component, build
//! candidates — (a) each component split along its major axis: mean μ ± ½√λ₁ v₁, the major
//! variance shrunk to λ₁/4, weight π/2; (b) Gaussians at the worst-explained data items
//! (lowest ln p), isotropic with variance mean-data-variance/(k+1), weight 1/(k+1) — run
//! partial EM on each (mixture (1−α)·p_old + α·φ with p_old fixed, only α and φ updated,
//! all candidates batched in one pass per iteration through
//! [`EmData::accumulate_candidates`]; every candidate runs the full partial EM, because a
//! candidate that starts weak can still end as the best insertion),
//! insert the one with the largest log-likelihood, then run full EM (at the looser
//! `greedy_tol`; the final mixture is refined at `tol`). Every EM run here is adaptively
//! over-relaxed (see [`crate::gmm::em_overrelaxed`]). Everything goes through [`EmData`], so
//! points, histogram groups and the GPU all work.

use super::data::{Candidate, EmData};
use super::em::{em_run, Ctx, FitResult, Progress, ProgressFn, Stage};
use super::error::{GmmError, Result};
use super::gaussian::{Gaussian2, Mixture};
use super::params::{Criterion, EmValidParams, GreedyTarget, DEAD_FRACTION};

/// Where an inserted component came from.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CandidateKind {
    /// The starting single Gaussian.
    Initial,
    /// Half of a split of component `of` (index in the mixture before insertion).
    Split {
        /// The split component.
        of: usize,
    },
    /// Seeded at a worst-explained data item.
    Worst {
        /// The item's position.
        at: [f64; 2],
    },
}

/// One step of a greedy fit.
#[derive(Clone, Debug, PartialEq)]
pub struct GreedyStep {
    /// Components after this step.
    pub k: usize,
    /// Mean log-likelihood per unit weight after full EM (grouped: lower bound).
    pub mean_loglik: f64,
    /// −2 L + (6k−1) ln W.
    pub bic: f64,
    /// The inserted component's origin.
    pub inserted: CandidateKind,
    /// Full EM iterations of this step.
    pub iterations: usize,
    /// Whether this step's EM converged.
    pub converged: bool,
}

/// The outcome of greedy EM.
#[derive(Clone, Debug, PartialEq)]
pub struct GreedyResult {
    /// The selected fit (its `total_iterations` counts all steps).
    pub fit: FitResult,
    /// Every step taken, including ones rejected by the criterion.
    pub path: Vec<GreedyStep>,
    /// Set when insertion stopped before the target because no candidate improved the
    /// likelihood (e.g. fewer distinct data values than components).
    pub stopped_early: Option<String>,
}

fn bic(fit: &FitResult, w: f64) -> f64 {
    -2.0 * fit.mean_loglik * w + fit.mixture.n_params() as f64 * w.ln()
}

/// Greedy EM from one component up to `target`.
///
/// # Errors
/// [`GmmError::InvalidParam`] for a bad target; otherwise as [`crate::gmm::em`].
pub fn greedy_em(
    data: &mut dyn EmData,
    target: GreedyTarget,
    params: &EmValidParams,
    progress: &mut ProgressFn,
) -> Result<GreedyResult> {
    let target = target.check()?;
    let ctx = Ctx {
        accel: params.greedy_overrelax(),
        ..Ctx::new(data, params)?
    };
    let m = ctx.moments;
    let one = Gaussian2::with_index(
        m.mean,
        [m.cov[0] + ctx.reg, m.cov[1], m.cov[2] + ctx.reg],
        0,
    )?;
    let fit = em_run(data, Mixture::single(one), &ctx, progress)?;
    let step = GreedyStep {
        k: 1,
        mean_loglik: fit.mean_loglik,
        bic: bic(&fit, m.weight),
        inserted: CandidateKind::Initial,
        iterations: fit.iterations,
        converged: fit.converged,
    };
    grow(data, fit, vec![step], target, params, &ctx, progress)
}

/// Adds `n` components greedily to `existing` (each insertion followed by full EM).
///
/// # Errors
/// As [`greedy_em`].
pub fn add_components(
    data: &mut dyn EmData,
    existing: Mixture,
    n: usize,
    params: &EmValidParams,
    progress: &mut ProgressFn,
) -> Result<GreedyResult> {
    let target = GreedyTarget::K(existing.k() + n).check()?;
    let ctx = Ctx {
        accel: params.greedy_overrelax(),
        ..Ctx::new(data, params)?
    };
    let fit = em_run(data, existing, &ctx, progress)?;
    let step = GreedyStep {
        k: fit.mixture.k(),
        mean_loglik: fit.mean_loglik,
        bic: bic(&fit, ctx.moments.weight),
        inserted: CandidateKind::Initial,
        iterations: fit.iterations,
        converged: fit.converged,
    };
    grow(data, fit, vec![step], target, params, &ctx, progress)
}

fn grow(
    data: &mut dyn EmData,
    mut fit: FitResult,
    mut path: Vec<GreedyStep>,
    target: GreedyTarget,
    params: &EmValidParams,
    ctx: &Ctx,
    progress: &mut ProgressFn,
) -> Result<GreedyResult> {
    let w = ctx.moments.weight;
    let mid = Ctx {
        tol: params.greedy_tol(),
        ..*ctx
    };
    let mut total = fit.iterations;
    let mut warnings = fit.decrease_warnings;
    let mut events = std::mem::take(&mut fit.events);
    let mut stopped_early = None;
    while fit.mixture.k() < target.max_k() {
        let Some((mix, kind)) = insert_one(data, &fit.mixture, params, ctx, progress)? else {
            stopped_early = Some(format!(
                "no insertion candidate improves the likelihood at k = {}; the data support no more components",
                fit.mixture.k()
            ));
            break;
        };
        let next = em_run(data, mix, &mid, progress)?;
        let ll = fit.mean_loglik;
        if !(next.mean_loglik > ll + 1e-10 * (1.0 + ll.abs())) {
            // Only happens when the data have no structure left to model (e.g. fewer distinct
            // values than components): keep the smaller mixture.
            total += next.iterations;
            stopped_early = Some(format!(
                "adding a component to k = {} does not improve the likelihood; the data support no more components",
                fit.mixture.k()
            ));
            break;
        }
        total += next.iterations;
        warnings += next.decrease_warnings;
        events.extend(next.events.iter().copied());
        let step = GreedyStep {
            k: next.mixture.k(),
            mean_loglik: next.mean_loglik,
            bic: bic(&next, w),
            inserted: kind,
            iterations: next.iterations,
            converged: next.converged,
        };
        let prev = path.last().expect("path starts with one step").clone();
        path.push(step.clone());
        let accept = match target {
            GreedyTarget::K(_) => true,
            GreedyTarget::Auto {
                criterion: Criterion::Bic,
                ..
            } => step.bic < prev.bic,
            GreedyTarget::Auto {
                criterion: Criterion::MinGain(g),
                ..
            } => step.mean_loglik - prev.mean_loglik >= g,
        };
        if !accept {
            break;
        }
        if next.mixture.k() <= fit.mixture.k() {
            // A component died during EM and was dropped: growing further would loop.
            fit = next;
            stopped_early = Some("a component lost all weight after insertion".into());
            break;
        }
        fit = next;
    }
    if mid.tol > ctx.tol {
        // Refine the selected mixture at the full tolerance.
        let fin = em_run(data, fit.mixture.clone(), ctx, progress)?;
        total += fin.iterations;
        warnings += fin.decrease_warnings;
        events.extend(fin.events.iter().copied());
        if let Some(last) = path.iter_mut().rev().find(|s| s.k == fin.mixture.k()) {
            last.mean_loglik = fin.mean_loglik;
            last.bic = bic(&fin, w);
            last.iterations += fin.iterations;
            last.converged = fin.converged;
        }
        fit = fin;
    }
    fit.total_iterations = total;
    fit.decrease_warnings = warnings;
    fit.events = events;
    Ok(GreedyResult {
        fit,
        path,
        stopped_early,
    })
}

/// Builds the candidates for inserting into `mix`.
fn candidates(
    data: &mut dyn EmData,
    mix: &Mixture,
    params: &EmValidParams,
    ctx: &Ctx,
) -> Result<Vec<(Candidate, CandidateKind)>> {
    let k = mix.k();
    let mut out = Vec::new();
    for (j, (g, &pi)) in mix.comps.iter().zip(&mix.weights).enumerate() {
        let (l1, _, v) = g.eigen();
        let h = 0.5 * l1.sqrt();
        // Σ − ¾ λ₁ v vᵀ: the major variance becomes λ₁/4, the minor one is unchanged.
        let c = [
            g.cov[0] - 0.75 * l1 * v[0] * v[0],
            g.cov[1] - 0.75 * l1 * v[0] * v[1],
            g.cov[2] - 0.75 * l1 * v[1] * v[1],
        ];
        let alpha = (0.5 * pi).clamp(1e-6, 0.5);
        for sgn in [1.0, -1.0] {
            let mean = [g.mean[0] + sgn * h * v[0], g.mean[1] + sgn * h * v[1]];
            if let Ok(comp) = Gaussian2::new(mean, [c[0] + ctx.reg, c[1], c[2] + ctx.reg]) {
                out.push((Candidate { alpha, comp }, CandidateKind::Split { of: j }));
            }
        }
    }
    let var = ctx.data_var() / (k as f64 + 1.0);
    for at in data.worst_explained(params.greedy_worst(), 2.0 * var.sqrt())? {
        if let Ok(comp) = Gaussian2::isotropic(at, var + ctx.reg) {
            out.push((
                Candidate {
                    alpha: 1.0 / (k as f64 + 1.0),
                    comp,
                },
                CandidateKind::Worst { at },
            ));
        }
    }
    Ok(out)
}

/// One insertion: candidates, partial EM, the candidate with the best score. `None` if every
/// candidate degenerated.
fn insert_one(
    data: &mut dyn EmData,
    mix: &Mixture,
    params: &EmValidParams,
    ctx: &Ctx,
    progress: &mut ProgressFn,
) -> Result<Option<(Mixture, CandidateKind)>> {
    let base = data.set_fixed(mix)?;
    let cs = candidates(data, mix, params, ctx)?;
    let kinds: Vec<CandidateKind> = cs.iter().map(|c| c.1).collect();
    let mut cands: Vec<Candidate> = cs.into_iter().map(|c| c.0).collect();
    let mut alive = vec![true; cands.len()];
    let mut score = vec![f64::NEG_INFINITY; cands.len()];
    for it in 0..=params.partial_iter() {
        let idx: Vec<usize> = (0..cands.len()).filter(|&c| alive[c]).collect();
        if idx.is_empty() {
            break;
        }
        let batch: Vec<Candidate> = idx.iter().map(|&c| cands[c]).collect();
        let stats = data.accumulate_candidates(&batch)?;
        for (&c, st) in idx.iter().zip(&stats) {
            score[c] = st.loglik / st.weight;
            if it == params.partial_iter() {
                continue;
            }
            let n = st.n[0];
            let a = n / st.weight;
            if !(n > DEAD_FRACTION * st.weight) || !(a < 1.0) {
                alive[c] = false;
                score[c] = f64::NEG_INFINITY;
                continue;
            }
            let d = [st.s[0][0] / n, st.s[0][1] / n];
            let mean = [cands[c].comp.mean[0] + d[0], cands[c].comp.mean[1] + d[1]];
            let xx = (st.m[0][0] / n - d[0] * d[0]).max(0.0);
            let yy = (st.m[0][2] / n - d[1] * d[1]).max(0.0);
            let lim = (xx * yy).sqrt();
            let xy = (st.m[0][1] / n - d[0] * d[1]).clamp(-lim, lim);
            match Gaussian2::new(mean, super::em::floor_eigenvalues(xx, xy, yy, ctx.reg)) {
                Ok(g) => cands[c] = Candidate { alpha: a, comp: g },
                Err(_) => {
                    alive[c] = false;
                    score[c] = f64::NEG_INFINITY;
                }
            }
        }
        let best = score.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if progress(&Progress {
            stage: Stage::Partial,
            k: mix.k() + 1,
            iteration: it,
            mean_loglik: best,
        })
        .is_break()
        {
            return Err(GmmError::Cancelled);
        }
    }
    let mut best: Option<usize> = None;
    for c in 0..cands.len() {
        if alive[c] && score[c].is_finite() && best.is_none_or(|b| score[c] > score[b]) {
            best = Some(c);
        }
    }
    // The best candidate is inserted even when its partial-EM gain is not yet positive
    // (partial EM runs only a few iterations); full EM decides, see `grow`.
    let _ = base;
    let Some(b) = best else { return Ok(None) };
    let Candidate { alpha, comp } = cands[b];
    let mut weights: Vec<f64> = mix.weights.iter().map(|w| w * (1.0 - alpha)).collect();
    weights.push(alpha);
    let mut comps = mix.comps.clone();
    comps.push(comp);
    Ok(Some((Mixture::new(weights, comps)?, kinds[b])))
}
