//! The EM driver (E-step through [`EmData`], M-step here), k-means++ initialization with
//! restarts, and the exact per-voxel log-likelihood.
//!
//! Every iteration evaluates the mean log-likelihood per unit weight (for grouped data the
//! lower bound) at the current mixture, then updates it. EM never decreases it; a decrease
//! beyond rounding (see [`DECREASE_TOL`]) is counted in [`FitResult::decrease_warnings`]
//! (and trips a `debug_assert` when it exceeds [`DECREASE_ASSERT`]). The mixture returned
//! is the one the last trace entry was evaluated at.

use std::ops::ControlFlow;

use rand::{Rng, SeedableRng};

use super::data::{EmData, FeaturePoint, SuffStats};
use super::error::{GmmError, Result};
use super::gaussian::{sym_eigen, Gaussian2, Mixture};
use super::params::{EmValidParams, EmptyPolicy, DEAD_FRACTION};

/// A decrease of the mean log-likelihood larger than `DECREASE_TOL · (1 + |ℓ|)` counts as a
/// warning (rounding in f64 sums of millions of terms stays below 1e-12).
pub const DECREASE_TOL: f64 = 1e-10;
/// A decrease larger than `DECREASE_ASSERT · (1 + |ℓ|)` fails a `debug_assert`. It is looser
/// than [`DECREASE_TOL`]: a warning reports a decrease that rounding can still explain (the
/// floored M-step is the exact constrained maximizer, so EM itself never decreases), the
/// assertion one that only a defect can.
pub const DECREASE_ASSERT: f64 = 1e-6;

/// Where a fit is, for progress reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage {
    /// k-means++ seeding and Lloyd iterations.
    Init,
    /// Full EM.
    Em,
    /// Greedy EM: partial EM of insertion candidates.
    Partial,
}

/// A progress report.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Progress {
    /// What is running.
    pub stage: Stage,
    /// Number of components.
    pub k: usize,
    /// Iteration within the stage.
    pub iteration: usize,
    /// Current mean log-likelihood per unit weight (NaN when not known yet).
    pub mean_loglik: f64,
}

/// The progress callback: return `ControlFlow::Break(())` to cancel
/// (the fit then fails with [`GmmError::Cancelled`]).
pub type ProgressFn<'a> = dyn FnMut(&Progress) -> ControlFlow<()> + 'a;

/// A progress callback that does nothing.
pub fn no_progress(_: &Progress) -> ControlFlow<()> {
    ControlFlow::Continue(())
}

/// Something that happened to a component during a fit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ComponentEvent {
    /// Component `component` lost its weight at `iteration` and was re-seeded at `at`.
    Reseeded {
        /// EM iteration.
        iteration: usize,
        /// Index at the time.
        component: usize,
        /// New mean.
        at: [f64; 2],
    },
    /// Component `component` lost its weight at `iteration` and was removed (later indices
    /// shift down by one).
    Dropped {
        /// EM iteration.
        iteration: usize,
        /// Index at the time.
        component: usize,
    },
    /// k-means++ found only `found` distinct seeds for `requested` components (the data has
    /// fewer distinct values); the fit has `found` components.
    TooFewDistinct {
        /// Components asked for.
        requested: usize,
        /// Components fitted.
        found: usize,
    },
}

/// The outcome of an EM run.
#[derive(Clone, Debug, PartialEq)]
pub struct FitResult {
    /// The fitted mixture.
    pub mixture: Mixture,
    /// Whether |Δ mean log-likelihood| fell below `tol` before `max_iter`.
    pub converged: bool,
    /// M-steps performed (of the best run, for restarts).
    pub iterations: usize,
    /// M-steps performed in total (all restarts, all greedy rounds).
    pub total_iterations: usize,
    /// Mean log-likelihood per unit weight (grouped: the lower bound) before each M-step and
    /// at the returned mixture (last entry).
    pub loglik_trace: Vec<f64>,
    /// The last entry of `loglik_trace`.
    pub mean_loglik: f64,
    /// Decreases of the trace beyond rounding (should be 0).
    pub decrease_warnings: usize,
    /// Re-seeded, dropped or missing components.
    pub events: Vec<ComponentEvent>,
    /// Components whose smallest variance sits at the `reg_covar` floor (< 2·reg_covar):
    /// they collapsed onto a line or point of the data (e.g. a background value). They stay
    /// in the mixture; their density, and so the log-likelihood, is large.
    pub collapsed: Vec<usize>,
    /// The absolute `reg_covar` that was used.
    pub reg_covar: f64,
}

/// Weight, mean and covariance of the whole data set.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Moments {
    /// Σ w.
    pub weight: f64,
    /// Weighted mean.
    pub mean: [f64; 2],
    /// Weighted covariance [xx, xy, yy] (1/W normalization; grouped data include C_g).
    pub cov: [f64; 3],
}

/// Moments of the data through two passes of [`EmData::accumulate`] with a one-component
/// mixture (responsibilities are exactly 1): first about (½, ½) for the mean, then about the
/// mean (shifts always equal the component means, as in every call this crate makes).
///
/// # Errors
/// As [`EmData::accumulate`].
pub fn data_moments(data: &mut dyn EmData) -> Result<Moments> {
    let c = [0.5, 0.5];
    let st = data.accumulate(&Mixture::single(Gaussian2::isotropic(c, 1.0)?), &[c])?;
    let n = st.n[0];
    let mean = [c[0] + st.s[0][0] / n, c[1] + st.s[0][1] / n];
    let st = data.accumulate(&Mixture::single(Gaussian2::isotropic(mean, 1.0)?), &[mean])?;
    let n = st.n[0];
    let d = [st.s[0][0] / n, st.s[0][1] / n];
    let cov = [
        (st.m[0][0] / n - d[0] * d[0]).max(0.0),
        st.m[0][1] / n - d[0] * d[1],
        (st.m[0][2] / n - d[1] * d[1]).max(0.0),
    ];
    Ok(Moments {
        weight: n,
        mean: [mean[0] + d[0], mean[1] + d[1]],
        cov,
    })
}

/// Symmetric 2×2 [xx, xy, yy] with its eigenvalues raised to at least `floor`, eigenvectors
/// kept: the maximizer of the Gaussian M-step objective over {Σ ⪰ floor·I}. Unlike adding
/// floor·I (scikit-learn's reg_covar), this is a generalized M-step — the previous Σ lies in
/// the same set — so EM stays monotone also while a component sits at the floor (adding
/// floor·I lowers Q when S ≪ floor: ln(1+u) + u/(1+u) > u for u = S/floor small).
pub fn floor_eigenvalues(xx: f64, xy: f64, yy: f64, floor: f64) -> [f64; 3] {
    let mid = 0.5 * (xx + yy);
    let half = (0.25 * (xx - yy) * (xx - yy) + xy * xy).sqrt();
    let (l1, l2) = (mid + half, mid - half);
    if l2 >= floor {
        return [xx, xy, yy];
    }
    let (f1, f2) = (l1.max(floor), l2.max(floor));
    if half <= 0.0 {
        return [f1, 0.0, f1];
    }
    // Σ' = f2·I + (f1 − f2)·v vᵀ with v the major eigenvector: v vᵀ = (S − l2 I)/(l1 − l2).
    let g = (f1 - f2) / (l1 - l2);
    [f2 + g * (xx - l2), g * xy, f2 + g * (yy - l2)]
}

/// The M-step for component j: mean = shift + s/n, cov = m/n − d dᵀ (d = s/n) with its
/// eigenvalues floored at `reg` ([`floor_eigenvalues`]). Rounding is kept from making the
/// covariance indefinite (diagonal clamped at 0, |xy| ≤ √(xx·yy)) before the floor.
///
/// # Errors
/// [`GmmError::Covariance`] if the result is not positive definite (only possible with
/// reg = 0).
pub fn m_step_component(
    n: f64,
    s: [f64; 2],
    m: [f64; 3],
    shift: [f64; 2],
    reg: f64,
    j: usize,
) -> Result<Gaussian2> {
    let d = [s[0] / n, s[1] / n];
    let xx = (m[0] / n - d[0] * d[0]).max(0.0);
    let yy = (m[2] / n - d[1] * d[1]).max(0.0);
    let lim = (xx * yy).sqrt();
    let xy = (m[1] / n - d[0] * d[1]).clamp(-lim, lim);
    Gaussian2::with_index(
        [shift[0] + d[0], shift[1] + d[1]],
        floor_eigenvalues(xx, xy, yy, reg),
        j,
    )
}

/// Everything an EM run needs besides the data.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Ctx {
    pub tol: f64,
    pub max_iter: usize,
    pub reg: f64,
    pub policy: EmptyPolicy,
    pub moments: Moments,
    /// Adaptive over-relaxation (see [`em_run`]); plain EM when false.
    pub accel: bool,
}

impl Ctx {
    pub(crate) fn new(data: &mut dyn EmData, params: &EmValidParams) -> Result<Self> {
        let moments = data_moments(data)?;
        let reg = params.reg_covar().resolve(moments.cov[0] + moments.cov[2]);
        Ok(Self {
            tol: params.tol(),
            max_iter: params.max_iter(),
            reg,
            policy: params.empty_policy(),
            moments,
            accel: false,
        })
    }
    /// Mean variance of the data (≥ a tiny floor).
    pub(crate) fn data_var(&self) -> f64 {
        (0.5 * (self.moments.cov[0] + self.moments.cov[2]))
            .max(1e-12)
            .max(self.reg)
    }
}

fn collapsed(mix: &Mixture, reg: f64) -> Vec<usize> {
    mix.comps
        .iter()
        .enumerate()
        .filter(|(_, g)| sym_eigen(g.cov).1 < 2.0 * reg)
        .map(|(j, _)| j)
        .collect()
}

/// EM from `init` until |Δ mean log-likelihood| < tol or max_iter M-steps.
///
/// # Errors
/// [`GmmError::Cancelled`] from the callback, [`GmmError::Covariance`] when a covariance
/// becomes singular (only with `reg_covar` 0), errors of the data.
pub fn em(
    data: &mut dyn EmData,
    init: Mixture,
    params: &EmValidParams,
    progress: &mut ProgressFn,
) -> Result<FitResult> {
    let ctx = Ctx::new(data, params)?;
    em_run(data, init, &ctx, progress)
}

/// Growth of the over-relaxation factor η per accepted step, and its cap.
const ETA_GROWTH: f64 = 1.5;
const ETA_MAX: f64 = 16.0;

/// θ + η (θ_em − θ) per component (Salakhutdinov & Roweis 2003, adaptive over-relaxed EM):
/// weights and means linearly, covariances linearly but only where the result keeps its
/// smallest eigenvalue ≥ reg (else that component takes the plain EM value), weights
/// renormalized. `None` when nothing valid comes out.
fn overrelax(old: &Mixture, em: &Mixture, eta: f64, reg: f64) -> Option<Mixture> {
    if old.k() != em.k() {
        return None;
    }
    let lin = |a: f64, b: f64| a + eta * (b - a);
    let mut w = Vec::with_capacity(em.k());
    let mut comps = Vec::with_capacity(em.k());
    for j in 0..em.k() {
        let (go, ge) = (&old.comps[j], &em.comps[j]);
        let wj = lin(old.weights[j], em.weights[j]);
        w.push(if wj > 0.5 * em.weights[j] {
            wj
        } else {
            em.weights[j]
        });
        let mean = [lin(go.mean[0], ge.mean[0]), lin(go.mean[1], ge.mean[1])];
        let cov = [
            lin(go.cov[0], ge.cov[0]),
            lin(go.cov[1], ge.cov[1]),
            lin(go.cov[2], ge.cov[2]),
        ];
        let c = if sym_eigen(cov).1 >= reg { cov } else { ge.cov };
        comps.push(Gaussian2::with_index(mean, c, j).ok()?);
    }
    let t: f64 = w.iter().sum();
    if !(t > 0.0 && t.is_finite()) {
        return None;
    }
    w.iter_mut().for_each(|v| *v /= t);
    Mixture::new(w, comps).ok()
}

/// EM from `init`. With `ctx.accel`, adaptive over-relaxation: after each accepted step the
/// next mixture is θ + η (θ_em − θ) with η growing by [`ETA_GROWTH`]; a step whose
/// log-likelihood falls below the last accepted one is rejected (it enters neither the trace
/// nor the iteration count, its E-step is wasted), EM falls back to the plain update θ_em and
/// η to 1. The trace is therefore monotone either way.
/// [`em`] with adaptive over-relaxation (Salakhutdinov & Roweis 2003): the same fixed points
/// and a monotone trace in fewer iterations on slowly converging fits; rejected over-relaxed
/// steps cost an E-step each and are not counted as iterations.
///
/// # Errors
/// As [`em`].
pub fn em_overrelaxed(
    data: &mut dyn EmData,
    init: Mixture,
    params: &EmValidParams,
    progress: &mut ProgressFn,
) -> Result<FitResult> {
    let ctx = Ctx {
        accel: true,
        ..Ctx::new(data, params)?
    };
    em_run(data, init, &ctx, progress)
}

pub(crate) fn em_run(
    data: &mut dyn EmData,
    init: Mixture,
    ctx: &Ctx,
    progress: &mut ProgressFn,
) -> Result<FitResult> {
    let mut mix = init;
    let mut eta = 1.0f64;
    // The plain EM update from the last accepted step, while `mix` is an over-relaxed one.
    let mut plain: Option<Mixture> = None;
    let mut rejections = 0usize;
    let mut trace: Vec<f64> = Vec::new();
    let mut warnings = 0;
    let mut events = Vec::new();
    let mut deaths: Vec<u32> = vec![0; mix.k()];
    let mut converged = false;
    let mut iterations = 0;
    // After a re-seed or drop the objective changes, so monotonicity restarts.
    let mut fresh = true;
    loop {
        let shifts = mix.means();
        let st = data.accumulate(&mix, &shifts)?;
        let ll = st.loglik / st.weight;
        if let (Some(p), Some(&prev)) = (plain.take(), trace.last()) {
            if !(ll >= prev) {
                mix = p;
                eta = 1.0;
                rejections += 1;
                continue;
            }
        }
        if let (Some(&prev), false) = (trace.last(), fresh) {
            let drop = prev - ll;
            let scale = 1.0 + ll.abs();
            if drop > data.loglik_rounding().max(DECREASE_TOL) * scale {
                warnings += 1;
                log::warn!(
                    "EM log-likelihood decreased by {drop:e} at iteration {iterations} (k = {})",
                    mix.k()
                );
            }
            debug_assert!(
                drop <= DECREASE_ASSERT * scale,
                "EM log-likelihood decreased by {drop:e} at iteration {iterations}"
            );
            if (ll - prev).abs() < ctx.tol {
                trace.push(ll);
                converged = true;
                break;
            }
        }
        trace.push(ll);
        if progress(&Progress {
            stage: Stage::Em,
            k: mix.k(),
            iteration: iterations,
            mean_loglik: ll,
        })
        .is_break()
        {
            return Err(GmmError::Cancelled);
        }
        if iterations >= ctx.max_iter {
            break;
        }
        let (next, changed) = m_step(
            data,
            &st,
            &shifts,
            &mix,
            ctx,
            iterations,
            &mut deaths,
            &mut events,
        )?;
        if ctx.accel && !changed && !fresh && rejections < ctx.max_iter {
            eta = (eta * ETA_GROWTH).min(ETA_MAX);
            match overrelax(&mix, &next, eta, ctx.reg) {
                Some(over) => {
                    mix = over;
                    plain = Some(next);
                }
                None => {
                    eta = 1.0;
                    mix = next;
                }
            }
        } else {
            mix = next;
        }
        fresh = changed;
        iterations += 1;
    }
    let mean_loglik = *trace.last().expect("the loop evaluates at least once");
    Ok(FitResult {
        collapsed: collapsed(&mix, ctx.reg),
        mixture: mix,
        converged,
        iterations,
        total_iterations: iterations,
        loglik_trace: trace,
        mean_loglik,
        decrease_warnings: warnings,
        events,
        reg_covar: ctx.reg,
    })
}

/// M-step with dead-component handling; returns the new mixture and whether a component was
/// re-seeded or dropped.
#[allow(clippy::too_many_arguments)]
fn m_step(
    data: &mut dyn EmData,
    st: &SuffStats,
    shifts: &[[f64; 2]],
    old: &Mixture,
    ctx: &Ctx,
    iteration: usize,
    deaths: &mut Vec<u32>,
    events: &mut Vec<ComponentEvent>,
) -> Result<(Mixture, bool)> {
    let k = st.k();
    let dead_n = DEAD_FRACTION * st.weight;
    let mut weights = Vec::with_capacity(k);
    let mut comps = Vec::with_capacity(k);
    let mut dead = Vec::new();
    for j in 0..k {
        if !(st.n[j] > dead_n) {
            dead.push(j);
            weights.push(0.0);
            comps.push(old.comps[j]);
            continue;
        }
        weights.push(st.n[j] / st.weight);
        comps.push(m_step_component(
            st.n[j], st.s[j], st.m[j], shifts[j], ctx.reg, j,
        )?);
    }
    if dead.is_empty() {
        return Ok((Mixture::new(weights, comps)?, false));
    }
    let alive = k - dead.len();
    let mut keep = vec![true; k];
    let mut reseed = Vec::new();
    for &j in &dead {
        deaths[j] += 1;
        if ctx.policy == EmptyPolicy::Drop || deaths[j] >= 3 || alive == 0 {
            keep[j] = false;
        } else {
            reseed.push(j);
        }
    }
    if !reseed.is_empty() {
        // Worst-explained data under the mixture of the surviving components.
        let live: Vec<usize> = (0..k).filter(|&j| !dead.contains(&j)).collect();
        let sub = Mixture::new(
            live.iter().map(|&j| weights[j]).collect(),
            live.iter().map(|&j| comps[j]).collect(),
        )?;
        data.set_fixed(&sub)?;
        let var = ctx.data_var() / (k as f64 + 1.0);
        let at = data.worst_explained(reseed.len(), 3.0 * var.sqrt())?;
        for (n, &j) in reseed.iter().enumerate() {
            match at.get(n) {
                Some(&p) => {
                    comps[j] = Gaussian2::with_index(p, [var + ctx.reg, 0.0, var + ctx.reg], j)?;
                    weights[j] = 1.0 / k as f64;
                    events.push(ComponentEvent::Reseeded {
                        iteration,
                        component: j,
                        at: p,
                    });
                }
                None => keep[j] = false,
            }
        }
    }
    let mut w2 = Vec::new();
    let mut c2 = Vec::new();
    let mut d2 = Vec::new();
    let mut removed = 0;
    for j in 0..k {
        if keep[j] {
            w2.push(weights[j]);
            c2.push(comps[j]);
            d2.push(deaths[j]);
        } else {
            events.push(ComponentEvent::Dropped {
                iteration,
                component: j - removed,
            });
            removed += 1;
        }
    }
    if c2.is_empty() {
        return Err(GmmError::InvalidData(
            "every component lost its weight".into(),
        ));
    }
    *deaths = d2;
    Ok((Mixture::new(w2, c2)?, true))
}

/// k-means++ seeding (D² sampling, weighted) followed by Lloyd iterations, all through
/// [`EmData`]; returns the initial mixture (hard-assignment moments + reg) and an event if
/// fewer than `k` distinct seeds exist.
///
/// # Errors
/// As [`EmData`]'s methods.
pub(crate) fn kmeanspp(
    data: &mut dyn EmData,
    k: usize,
    rng: &mut impl Rng,
    ctx: &Ctx,
    progress: &mut ProgressFn,
) -> Result<(Mixture, Option<ComponentEvent>)> {
    let mut centres: Vec<[f64; 2]> = Vec::with_capacity(k);
    while centres.len() < k {
        match data.d2_sample(&centres, rng.random::<f64>())? {
            Some(c) => centres.push(c),
            None => break,
        }
    }
    let event = (centres.len() < k).then_some(ComponentEvent::TooFewDistinct {
        requested: k,
        found: centres.len(),
    });
    // Isotropic, equal-weight components with a tiny common variance: responsibilities are
    // the hard nearest-centre assignment (ties split evenly), computed in the log domain.
    let var = ctx.data_var() * 1e-8;
    // Lloyd until the largest centre move is below 1e-4 data standard deviations (k-means is
    // only the starting point of EM) or 10 iterations.
    let settle = 1e-4 * ctx.data_var().sqrt();
    let mut st = SuffStats::zeros(0);
    for it in 0..10 {
        let kk = centres.len();
        let comps = centres
            .iter()
            .map(|&c| Gaussian2::isotropic(c, var))
            .collect::<Result<Vec<_>>>()?;
        let mix = Mixture::new(vec![1.0; kk], comps)?;
        st = data.accumulate(&mix, &centres)?;
        if progress(&Progress {
            stage: Stage::Init,
            k: kk,
            iteration: it,
            mean_loglik: f64::NAN,
        })
        .is_break()
        {
            return Err(GmmError::Cancelled);
        }
        let mut moved = 0.0f64;
        for j in 0..kk {
            if st.n[j] > DEAD_FRACTION * st.weight {
                let d = [st.s[j][0] / st.n[j], st.s[j][1] / st.n[j]];
                moved = moved.max(d[0].abs().max(d[1].abs()));
            }
        }
        if moved < settle {
            break;
        }
        for j in 0..kk {
            if st.n[j] > DEAD_FRACTION * st.weight {
                centres[j] = [
                    centres[j][0] + st.s[j][0] / st.n[j],
                    centres[j][1] + st.s[j][1] / st.n[j],
                ];
            }
        }
        // Statistics must be about the centres they were computed with: recompute next loop.
        st = SuffStats::zeros(0);
    }
    if st.k() != centres.len() {
        let kk = centres.len();
        let comps = centres
            .iter()
            .map(|&c| Gaussian2::isotropic(c, var))
            .collect::<Result<Vec<_>>>()?;
        st = data.accumulate(&Mixture::new(vec![1.0; kk], comps)?, &centres)?;
    }
    let mut weights = Vec::new();
    let mut comps = Vec::new();
    for j in 0..centres.len() {
        if st.n[j] > DEAD_FRACTION * st.weight {
            weights.push(st.n[j] / st.weight);
            comps.push(m_step_component(
                st.n[j],
                st.s[j],
                st.m[j],
                centres[j],
                ctx.reg,
                comps.len(),
            )?);
        }
    }
    let event = match event {
        None if comps.len() < k => Some(ComponentEvent::TooFewDistinct {
            requested: k,
            found: comps.len(),
        }),
        Some(ComponentEvent::TooFewDistinct { requested, .. }) => {
            Some(ComponentEvent::TooFewDistinct {
                requested,
                found: comps.len(),
            })
        }
        e => e,
    };
    Ok((Mixture::new(weights, comps)?, event))
}

/// EM with `params.k()` components from k-means++ initializations, `params.n_init()`
/// restarts (seeds derived from `params.seed()`), keeping the best final mean
/// log-likelihood.
///
/// # Errors
/// As [`em`].
pub fn fit(
    data: &mut dyn EmData,
    params: &EmValidParams,
    progress: &mut ProgressFn,
) -> Result<FitResult> {
    let ctx = Ctx::new(data, params)?;
    let mut best: Option<FitResult> = None;
    let mut total = 0;
    for r in 0..params.n_init() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(params.seed());
        rng.set_stream(r as u64);
        let (init, event) = kmeanspp(data, params.k(), &mut rng, &ctx, progress)?;
        let mut res = em_run(data, init, &ctx, progress)?;
        if let Some(e) = event {
            res.events.insert(0, e);
        }
        total += res.iterations;
        if best
            .as_ref()
            .is_none_or(|b| res.mean_loglik > b.mean_loglik)
        {
            best = Some(res);
        }
    }
    let mut best = best.expect("n_init ≥ 1 is checked");
    best.total_iterations = total;
    Ok(best)
}

/// Mean of ln p(x) over all points (weight 1 each), natural log: the number written into
/// model files (`log_likelihood_per_voxel`), also when the fit ran on a histogram.
///
/// # Errors
/// [`GmmError::InvalidData`] for no points or non-finite features.
pub fn exact_loglik_per_voxel<P: FeaturePoint>(points: &[P], mix: &Mixture) -> Result<f64> {
    let mut d = super::data::PointData::new(points, None)?;
    d.set_fixed(mix)
}
