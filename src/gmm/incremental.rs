//! Incremental classification of a time series (docs/series.md; Wang et al. 2011, eqs. 13–14):
//! step t+1 is fitted from step t's model Θ_t and its cumulative posteriors E_t.
//!
//! # The reading implemented here
//! - **Cumulative posteriors.** E_{t,j} = Σ_i p(j | x_i^t, Θ_t): the posterior mass of
//!   component j over the voxels (or histogram weight) of step t at the converged Θ_t. It is
//!   `SuffStats::n` of one E-step at Θ_t ([`cumulative_posteriors`]); Σ_j E_{t,j} = N_t.
//! - **Step t → t+1** ([`step`]): EM on step t+1's data starting at Θ_t. The E-step is the
//!   ordinary one on the new data; the M-step blends the new statistics with the previous
//!   step's, treated as a_j = λ·E_{t,j} pseudo-observations of component j with mean μ_{t,j}
//!   and covariance Σ̂_{t,j}:
//!   - n'_j = a_j + n_j,  π'_j = n'_j / Σ_l n'_l,
//!   - μ'_j = (a_j μ_{t,j} + Σ_i r_ij x_i) / n'_j,
//!   - Σ'_j = floor_reg((a_j [Σ_{t,j} + (μ_{t,j} − μ'_j)(μ_{t,j} − μ'_j)ᵀ] + Σ_i r_ij (x_i − μ'_j)(x_i − μ'_j)ᵀ) / n'_j),
//!     with floor_reg raising the eigenvalues to at least reg (the regularization of every
//!     EM M-step of this crate, [`super::em::floor_eigenvalues`]).
//!
//!   Computed without E[x²] − E[x]²: the statistics arrive about the current mean c_j
//!   (s = Σ r (x − c), m = Σ r (x − c)(x − c)ᵀ); the new data's scatter about its own mean
//!   x̄_j = c_j + s/n is W = m − s sᵀ/n (the shifted form every M-step of this crate uses,
//!   small because c_j is close to x̄_j), and the two groups are merged by the pairwise
//!   (Chan et al.) rule n'Σ' = a Σ̂_t + W + (a n / n') (μ_t − x̄)(μ_t − x̄)ᵀ, which is the
//!   formula above with every term positive semi-definite.
//! - **The previous covariance is carried over as it is.** The floor keeps eigenvectors and
//!   only raises eigenvalues below reg, so a converged model is an exact fixed point on
//!   stationary data (see below); adding reg·I instead would grow Σ by reg/2 per step unless
//!   the previous step's reg were subtracted first.
//! - **λ ∈ [0, 1]** ([`IncrementalParams::memory`]): 1 is the paper's scheme (the previous
//!   step weighs as much as the new one), 0 is plain EM warm-started from Θ_t (identical to
//!   [`crate::gmm::em`] from Θ_t).
//! - **Identity.** The component count is fixed and component j at t is component j at
//!   t+1: nothing is re-seeded or dropped. A component whose new responsibility mass falls
//!   below [`crate::gmm::params::DEAD_FRACTION`] of the weight ("dying") keeps its previous
//!   parameters (with λ > 0 that is what the blend gives; with λ = 0 its weight becomes 0);
//!   it is listed in [`StepFit::dying`].
//!
//! # What is monotone
//! The blended M-step is the exact maximizer of the *penalized* (MAP) objective
//! F(Θ) = Σ_i ln p(x_i | Θ) + Σ_j a_j [ln π_j + ln N(μ_{t,j} | μ_j, Σ_j) − ½ tr(Σ_j⁻¹ Σ_{t,j})]
//! given the responsibilities: the penalty is the log of a conjugate (Dirichlet ×
//! normal-inverse-Wishart-like) prior, or equivalently k pseudo-groups hard-assigned to their
//! component. With the covariances constrained to {Σ ⪰ reg·I}, the floored blend is the
//! constrained maximizer (the argument of [`super::em::floor_eigenvalues`] with the
//! pseudo-observations' scatter added), so EM for this MAP estimate never decreases F and
//! F/N_{t+1} (the [`StepFit::objective_trace`]) is monotone; the plain log-likelihood of the
//! new data alone is *not* monotone
//! (the prior pulls against it). The driver converges on |ΔF/N_{t+1}| < tol.
//!
//! Stationary data: if Θ* is a converged EM fixed point on X and step t+1 is X again, then
//! E = n, x̄_j = μ*_j and floor_reg(W/n) = Σ*_j; the blend (Σ*_j + W/n)/2 has Σ*_j's
//! eigenvectors and, along a floored direction, an eigenvalue between W/n's and reg, so
//! floor_reg returns Σ*_j: Θ* is reproduced exactly.
//!
//! Behaviour: with λ = 1 a component whose data move by v per step lags behind by about v
//! (the lag L obeys L' ≈ (L + v)/2, tested), and after an abrupt change of the feature space
//! the model needs several steps to catch up; λ < 1 shortens the memory. `voxmix series fit
//! --compare` measures the resulting log-likelihood gap per step.
//!
//! Everything goes through `&mut dyn EmData` ([`EmData::accumulate`] only), so the GPU
//! implementation (`gmm::gpu::GpuEm`) works unchanged.

use std::ops::Range;

use super::data::{EmData, FeaturePoint, PointData, SuffStats};
use super::em::{
    data_moments, em, floor_eigenvalues, m_step_component, Progress, ProgressFn, Stage,
};
use super::error::{GmmError, Result};
use super::gaussian::{Gaussian2, Mixture};
use super::params::{EmValidParams, DEAD_FRACTION};

/// Parameters of an incremental step.
#[derive(Clone, Debug)]
pub struct IncrementalParams {
    /// λ ∈ [0, 1]: weight of the previous step's posteriors (1: the paper; 0: warm-started EM).
    pub memory: f64,
    /// Tolerance, iteration limit and regularization (k and seeding are not used).
    pub em: EmValidParams,
}

impl IncrementalParams {
    /// λ = 1 (the paper's scheme) with the given EM parameters.
    pub fn new(em: EmValidParams) -> Self {
        Self { memory: 1.0, em }
    }
    /// Checks λ.
    ///
    /// # Errors
    /// [`GmmError::InvalidParam`] for λ outside [0, 1] or NaN.
    pub fn check(&self) -> Result<()> {
        if !(0.0..=1.0).contains(&self.memory) {
            return Err(GmmError::InvalidParam {
            param: "memory",
            what: format!(
                "memory λ = {} must lie in [0, 1] (1: the paper's incremental scheme, 0: warm-started EM)",
                self.memory
            ),
        });
        }
        Ok(())
    }
}

/// The model of one step and what the next step needs from it.
#[derive(Clone, Debug, PartialEq)]
pub struct Prior {
    /// Θ_t.
    pub mixture: Mixture,
    /// E_{t,j}: posterior mass of each component over step t's data at Θ_t.
    pub mass: Vec<f64>,
}

/// The outcome of one incremental step.
#[derive(Clone, Debug, PartialEq)]
pub struct StepFit {
    /// Θ_{t+1}.
    pub mixture: Mixture,
    /// E_{t+1}: posterior masses at Θ_{t+1} (from the E-step the last trace entry came from).
    pub mass: Vec<f64>,
    /// M-steps performed.
    pub iterations: usize,
    /// Whether |Δ objective| fell below tol before max_iter.
    pub converged: bool,
    /// Penalized objective F/N (module docs) before each M-step and at the returned mixture.
    pub objective_trace: Vec<f64>,
    /// Mean log-likelihood per unit weight of the new data at the returned mixture (the
    /// grouped lower bound for histogram data).
    pub mean_loglik: f64,
    /// Components that lost (almost) all responsibility and kept their previous parameters.
    pub dying: Vec<usize>,
    /// Decreases of the objective beyond rounding (should be 0).
    pub decrease_warnings: usize,
    /// The absolute regularization used.
    pub reg_covar: f64,
}

impl StepFit {
    /// The prior for the following step.
    pub fn prior(&self) -> Prior {
        Prior {
            mixture: self.mixture.clone(),
            mass: self.mass.clone(),
        }
    }
}

/// E_j = Σ_i p(j | x_i, mix): one E-step at `mix`.
///
/// # Errors
/// As [`EmData::accumulate`].
pub fn cumulative_posteriors(data: &mut dyn EmData, mix: &Mixture) -> Result<Vec<f64>> {
    Ok(data.accumulate(mix, &mix.means())?.n)
}

/// The penalty Σ_j a_j [ln π_j + ln N(μ_t | μ_j, Σ_j) − ½ tr(Σ_j⁻¹ Σ_t)] at `mix`.
fn penalty(mix: &Mixture, prior: &Mixture, a: &[f64]) -> f64 {
    let mut p = 0.0;
    for j in 0..mix.k() {
        if a[j] > 0.0 {
            let g = &mix.comps[j];
            let sh = prior.comps[j].cov;
            p += a[j]
                * (mix.weights[j].ln() + g.log_pdf(prior.comps[j].mean) - 0.5 * g.trace_prec(sh));
        }
    }
    p
}

/// The blended M-step (module docs); returns the mixture and the dying components.
fn blended_m_step(
    st: &SuffStats,
    shifts: &[[f64; 2]],
    prior: &Mixture,
    a: &[f64],
    reg: f64,
) -> Result<(Mixture, Vec<usize>)> {
    let k = st.k();
    let dead_n = DEAD_FRACTION * st.weight;
    let mut weights = Vec::with_capacity(k);
    let mut comps = Vec::with_capacity(k);
    let mut dying = Vec::new();
    for j in 0..k {
        let n = st.n[j];
        let alive = n > dead_n;
        if !alive {
            dying.push(j);
        }
        if a[j] == 0.0 {
            if alive {
                // λ = 0 (or no prior mass): exactly the plain EM M-step.
                weights.push(n);
                comps.push(m_step_component(n, st.s[j], st.m[j], shifts[j], reg, j)?);
            } else {
                weights.push(0.0);
                comps.push(prior.comps[j]);
            }
            continue;
        }
        let pm = prior.comps[j].mean;
        let sh = prior.comps[j].cov;
        if !alive {
            // Only the pseudo-observations: the previous parameters.
            weights.push(a[j]);
            comps.push(prior.comps[j]);
            continue;
        }
        let np = a[j] + n;
        let c = shifts[j];
        let d = [st.s[j][0] / n, st.s[j][1] / n];
        // Scatter of the new data about its own mean x̄ = c + d.
        let wxx = (st.m[j][0] - st.s[j][0] * d[0]).max(0.0);
        let wyy = (st.m[j][2] - st.s[j][1] * d[1]).max(0.0);
        let lim = (wxx * wyy).sqrt();
        let wxy = (st.m[j][1] - st.s[j][0] * d[1]).clamp(-lim, lim);
        // μ_t − x̄, and the merge of the two groups.
        let e = [pm[0] - c[0] - d[0], pm[1] - c[1] - d[1]];
        let f = a[j] * n / np;
        let mean = [
            c[0] + d[0] + a[j] / np * e[0],
            c[1] + d[1] + a[j] / np * e[1],
        ];
        let xx = (a[j] * sh[0] + wxx + f * e[0] * e[0]) / np;
        let xy = (a[j] * sh[1] + wxy + f * e[0] * e[1]) / np;
        let yy = (a[j] * sh[2] + wyy + f * e[1] * e[1]) / np;
        weights.push(np);
        comps.push(Gaussian2::with_index(
            mean,
            floor_eigenvalues(xx, xy, yy, reg),
            j,
        )?);
    }
    Ok((Mixture::new(weights, comps)?, dying))
}

/// One incremental step: EM on `data` (step t+1) from the prior's mixture with the blended
/// M-step (module docs).
///
/// # Errors
/// [`GmmError::InvalidParam`] for a bad λ or a prior whose masses do not match its mixture,
/// errors of the data, [`GmmError::Cancelled`] from the callback.
pub fn step(
    data: &mut dyn EmData,
    prior: &Prior,
    params: &IncrementalParams,
    progress: &mut ProgressFn,
) -> Result<StepFit> {
    params.check()?;
    let k = prior.mixture.k();
    if prior.mass.len() != k {
        return Err(GmmError::InvalidParam {
            param: "prior",
            what: format!(
                "prior has {} posterior masses for {k} components",
                prior.mass.len()
            ),
        });
    }
    if let Some((j, m)) = prior
        .mass
        .iter()
        .enumerate()
        .find(|(_, m)| !(m.is_finite() && **m >= 0.0))
    {
        return Err(GmmError::InvalidParam {
            param: "prior",
            what: format!("prior mass E[{j}] = {m} must be finite and ≥ 0"),
        });
    }
    let moments = data_moments(data)?;
    let reg = params
        .em
        .reg_covar()
        .resolve(moments.cov[0] + moments.cov[2]);
    let a: Vec<f64> = prior.mass.iter().map(|&e| params.memory * e).collect();
    let tol = params.em.tol();
    let max_iter = params.em.max_iter();
    let mut mix = prior.mixture.clone();
    let mut trace: Vec<f64> = Vec::new();
    let mut dying_all: Vec<usize> = Vec::new();
    let mut warnings = 0;
    let mut iterations = 0;
    let mut converged = false;
    let last_st;
    loop {
        let shifts = mix.means();
        let st = data.accumulate(&mix, &shifts)?;
        let obj = (st.loglik + penalty(&mix, &prior.mixture, &a)) / st.weight;
        if !obj.is_finite() {
            return Err(GmmError::InvalidData(format!(
                "incremental EM objective is {obj} at iteration {iterations}"
            )));
        }
        if let Some(&prev) = trace.last() {
            let drop = prev - obj;
            if drop > data.loglik_rounding().max(super::em::DECREASE_TOL) * (1.0 + obj.abs()) {
                warnings += 1;
                log::warn!(
                    "incremental EM objective decreased by {drop:e} at iteration {iterations}"
                );
            }
            if (obj - prev).abs() < tol {
                trace.push(obj);
                converged = true;
                last_st = st;
                break;
            }
        }
        trace.push(obj);
        if progress(&Progress {
            stage: Stage::Em,
            k,
            iteration: iterations,
            mean_loglik: obj,
        })
        .is_break()
        {
            return Err(GmmError::Cancelled);
        }
        if iterations >= max_iter {
            last_st = st;
            break;
        }
        let (next, dying) = blended_m_step(&st, &shifts, &prior.mixture, &a, reg)?;
        for j in dying {
            if !dying_all.contains(&j) {
                dying_all.push(j);
            }
        }
        mix = next;
        iterations += 1;
    }
    let objective = *trace.last().expect("the loop evaluates at least once");
    debug_assert!(objective.is_finite());
    Ok(StepFit {
        mass: last_st.n.clone(),
        mean_loglik: last_st.loglik / last_st.weight,
        mixture: mix,
        iterations,
        converged,
        objective_trace: trace,
        dying: dying_all,
        decrease_warnings: warnings,
        reg_covar: reg,
    })
}

/// The order in which a series interval is visited from `start`: `start` itself (no
/// predecessor), then forward start+1, …, end−1 (each from the one before), then backward
/// start−1, …, interval.start (each from the one after). Entries are (step, predecessor).
///
/// # Errors
/// [`GmmError::InvalidParam`] for an empty interval or a start outside it.
pub fn schedule(interval: Range<usize>, start: usize) -> Result<Vec<(usize, Option<usize>)>> {
    if interval.is_empty() || !interval.contains(&start) {
        return Err(GmmError::InvalidParam {
            param: "interval",
            what: format!(
                "start step {start} must lie in the interval {}..{} (half-open, non-empty)",
                interval.start, interval.end
            ),
        });
    }
    let mut v = vec![(start, None)];
    for t in start + 1..interval.end {
        v.push((t, Some(t - 1)));
    }
    for t in (interval.start..start).rev() {
        v.push((t, Some(t + 1)));
    }
    Ok(v)
}

/// Incremental tracking over in-memory steps (tests, small data): the start step is fitted
/// by plain EM from `init`, then every other step of the [`schedule`] from its predecessor.
/// Returns one [`StepFit`] per step, in step order (the start's `dying` and `objective_trace`
/// are those of its plain EM run).
///
/// # Errors
/// As [`step`] and [`crate::gmm::em`].
pub fn track_points<P: FeaturePoint>(
    steps: &[Vec<P>],
    start: usize,
    init: Mixture,
    params: &IncrementalParams,
) -> Result<Vec<StepFit>> {
    let order = schedule(0..steps.len(), start)?;
    let mut out: Vec<Option<StepFit>> = vec![None; steps.len()];
    for (t, pred) in order {
        let mut d = PointData::new(&steps[t], None)?;
        let fit = match pred {
            None => {
                let r = em(
                    &mut d,
                    init.clone(),
                    &params.em,
                    &mut super::em::no_progress,
                )?;
                let mass = cumulative_posteriors(&mut d, &r.mixture)?;
                StepFit {
                    mixture: r.mixture,
                    mass,
                    iterations: r.iterations,
                    converged: r.converged,
                    objective_trace: r.loglik_trace,
                    mean_loglik: r.mean_loglik,
                    dying: Vec::new(),
                    decrease_warnings: r.decrease_warnings,
                    reg_covar: r.reg_covar,
                }
            }
            Some(p) => {
                let prior = out[p]
                    .as_ref()
                    .expect("the schedule visits predecessors first")
                    .prior();
                step(&mut d, &prior, params, &mut super::em::no_progress)?
            }
        };
        out[t] = Some(fit);
    }
    Ok(out
        .into_iter()
        .map(|f| f.expect("the schedule visits every step"))
        .collect())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::gmm::synth::sample_mixture;
    use crate::gmm::{em, no_progress, EmParams};

    fn mix_at(means: &[[f64; 2]], var: f64) -> Mixture {
        let comps = means
            .iter()
            .map(|&m| Gaussian2::new(m, [var, 0.2 * var, 1.5 * var]).unwrap())
            .collect();
        Mixture::new(vec![1.0; means.len()], comps).unwrap()
    }

    fn params(tol: f64, memory: f64) -> IncrementalParams {
        IncrementalParams {
            memory,
            em: EmParams::new(3).tol(tol).max_iter(2000).check().unwrap(),
        }
    }

    fn max_diff(a: &Mixture, b: &Mixture) -> f64 {
        let mut d = 0.0f64;
        for j in 0..a.k() {
            d = d.max((a.weights[j] - b.weights[j]).abs());
            for q in 0..2 {
                d = d.max((a.comps[j].mean[q] - b.comps[j].mean[q]).abs());
            }
            for q in 0..3 {
                d = d.max((a.comps[j].cov[q] - b.comps[j].cov[q]).abs());
            }
        }
        d
    }

    #[test]
    fn memory_zero_is_plain_em() {
        let truth = mix_at(&[[0.2, 0.2], [0.5, 0.6], [0.8, 0.3]], 0.004);
        let (x0, _) = sample_mixture(&truth, 4000, 1);
        let shifted = mix_at(&[[0.25, 0.2], [0.5, 0.65], [0.75, 0.3]], 0.005);
        let (x1, _) = sample_mixture(&shifted, 4000, 2);
        let p = params(1e-9, 0.0);
        let start = em(
            &mut PointData::new(&x0, None).unwrap(),
            truth.clone(),
            &p.em,
            &mut no_progress,
        )
        .unwrap();
        let mut d = PointData::new(&x1, None).unwrap();
        let prior = Prior {
            mass: cumulative_posteriors(&mut d, &start.mixture).unwrap(),
            mixture: start.mixture.clone(),
        };
        let inc = step(&mut d, &prior, &p, &mut no_progress).unwrap();
        let plain = em(&mut d, start.mixture.clone(), &p.em, &mut no_progress).unwrap();
        assert_eq!(inc.iterations, plain.iterations);
        assert_eq!(inc.converged, plain.converged);
        assert!(
            max_diff(&inc.mixture, &plain.mixture) < 1e-12,
            "{}",
            max_diff(&inc.mixture, &plain.mixture)
        );
        assert!((inc.mean_loglik - plain.mean_loglik).abs() < 1e-12);
        // With λ = 0 the objective is the plain log-likelihood.
        for (a, b) in inc.objective_trace.iter().zip(&plain.loglik_trace) {
            assert!((a - b).abs() < 1e-12);
        }
    }

    #[test]
    fn converged_model_is_a_fixed_point_on_stationary_data() {
        let truth = mix_at(&[[0.2, 0.2], [0.5, 0.6], [0.8, 0.3]], 0.004);
        let (x, _) = sample_mixture(&truth, 5000, 3);
        let p = params(1e-13, 1.0);
        let mut d = PointData::new(&x, None).unwrap();
        let base = em(&mut d, truth, &p.em, &mut no_progress).unwrap();
        assert!(base.converged);
        let prior = Prior {
            mass: cumulative_posteriors(&mut d, &base.mixture).unwrap(),
            mixture: base.mixture.clone(),
        };
        for memory in [1.0, 0.5, 0.0] {
            let inc = step(&mut d, &prior, &params(1e-13, memory), &mut no_progress).unwrap();
            let diff = max_diff(&inc.mixture, &base.mixture);
            assert!(diff < 1e-7, "λ = {memory}: moved by {diff}");
            assert!(
                inc.iterations <= 3,
                "λ = {memory}: {} iterations",
                inc.iterations
            );
            // Σ E = N.
            let e: f64 = inc.mass.iter().sum();
            assert!((e - x.len() as f64).abs() < 1e-6 * x.len() as f64);
        }
    }

    #[test]
    fn model_with_a_component_at_the_floor_is_a_fixed_point() {
        // Stiff case: 40% of the points at one exact feature vector (background zeros), so
        // one component collapses onto the reg floor. The floored blend must reproduce the
        // converged model exactly (adding reg·I to a blend of floored covariances would not),
        // and the penalized objective must not decrease.
        let truth = mix_at(&[[0.5, 0.6], [0.8, 0.3]], 0.004);
        let (mut x, _) = sample_mixture(&truth, 3000, 11);
        x.extend(std::iter::repeat_n([0.0, 0.0], 2000));
        let p = params(1e-13, 1.0);
        let mut d = PointData::new(&x, None).unwrap();
        let start = mix_at(&[[0.01, 0.01], [0.5, 0.6], [0.8, 0.3]], 0.004);
        let base = em(&mut d, start, &p.em, &mut no_progress).unwrap();
        assert!(base.converged);
        let reg = p.em.reg_covar().resolve({
            let m = data_moments(&mut d).unwrap();
            m.cov[0] + m.cov[2]
        });
        let atom = base
            .mixture
            .comps
            .iter()
            .position(|g| g.mean[0].abs() < 1e-9 && g.mean[1].abs() < 1e-9)
            .expect("a component on the atom");
        let c = base.mixture.comps[atom].cov;
        assert!(
            (c[0] - reg).abs() <= 1e-12 * reg && (c[2] - reg).abs() <= 1e-12 * reg,
            "atom component at the floor: {c:?}, reg {reg}"
        );
        let prior = Prior {
            mass: cumulative_posteriors(&mut d, &base.mixture).unwrap(),
            mixture: base.mixture.clone(),
        };
        for memory in [1.0, 0.5] {
            let inc = step(&mut d, &prior, &params(1e-13, memory), &mut no_progress).unwrap();
            let diff = max_diff(&inc.mixture, &base.mixture);
            assert!(diff < 1e-7, "λ = {memory}: moved by {diff}");
            for w in inc.objective_trace.windows(2) {
                assert!(w[1] >= w[0] - 1e-12, "objective decreased: {w:?}");
            }
        }
    }

    #[test]
    fn blend_matches_pooled_moments() {
        // One component, λ = 1, responsibilities exactly 1: the blended M-step must equal the
        // weighted pooled mean and covariance of (pseudo-group, data), computed directly.
        let (x0, _) = sample_mixture(&mix_at(&[[0.3, 0.4]], 0.01), 3000, 5);
        let (x1, _) = sample_mixture(&mix_at(&[[0.6, 0.5]], 0.02), 2000, 6);
        let p = IncrementalParams {
            memory: 0.7,
            em: EmParams::new(1).tol(1e-14).max_iter(1).check().unwrap(),
        };
        let mut d0 = PointData::new(&x0, None).unwrap();
        let m0 = em(
            &mut d0,
            mix_at(&[[0.3, 0.4]], 0.01),
            &p.em,
            &mut no_progress,
        )
        .unwrap();
        let e0 = cumulative_posteriors(&mut d0, &m0.mixture).unwrap();
        let mut d1 = PointData::new(&x1, None).unwrap();
        let r = step(
            &mut d1,
            &Prior {
                mixture: m0.mixture.clone(),
                mass: e0.clone(),
            },
            &p,
            &mut no_progress,
        )
        .unwrap();
        assert_eq!(r.iterations, 1);
        let reg = r.reg_covar;
        let a = 0.7 * e0[0];
        let n = x1.len() as f64;
        let mu_t = m0.mixture.comps[0].mean;
        let mean1 = [
            x1.iter().map(|p| p[0]).sum::<f64>() / n,
            x1.iter().map(|p| p[1]).sum::<f64>() / n,
        ];
        let mu = [
            (a * mu_t[0] + n * mean1[0]) / (a + n),
            (a * mu_t[1] + n * mean1[1]) / (a + n),
        ];
        let sh = m0.mixture.comps[0].cov;
        let dt = [mu_t[0] - mu[0], mu_t[1] - mu[1]];
        let mut c = [
            a * (sh[0] + dt[0] * dt[0]),
            a * (sh[1] + dt[0] * dt[1]),
            a * (sh[2] + dt[1] * dt[1]),
        ];
        for p in &x1 {
            let e = [p[0] - mu[0], p[1] - mu[1]];
            c[0] += e[0] * e[0];
            c[1] += e[0] * e[1];
            c[2] += e[1] * e[1];
        }
        let g = r.mixture.comps[0];
        for q in 0..2 {
            assert!((g.mean[q] - mu[q]).abs() < 1e-13);
        }
        let want = floor_eigenvalues(c[0] / (a + n), c[1] / (a + n), c[2] / (a + n), reg);
        for q in 0..3 {
            assert!(
                (g.cov[q] - want[q]).abs() < 1e-13,
                "{q}: {} vs {}",
                g.cov[q],
                want[q]
            );
        }
    }

    /// Truth of a drifting 3-component mixture at step t: the components move along
    /// crossing paths so that independent fits (ordered by k-means++) permute them.
    fn drifting(t: usize) -> Mixture {
        let s = t as f64 * 0.05;
        mix_at(
            &[[0.2 + s, 0.25], [0.7 - s, 0.5], [0.45, 0.8 - 0.3 * s]],
            0.003,
        )
    }

    #[test]
    fn identity_is_preserved_while_components_drift() {
        let steps: Vec<Vec<[f64; 2]>> = (0..8)
            .map(|t| sample_mixture(&drifting(t), 3000, 10 + t as u64).0)
            .collect();
        for memory in [1.0, 0.0] {
            let fits = track_points(&steps, 0, drifting(0), &params(1e-8, memory)).unwrap();
            for (t, f) in fits.iter().enumerate() {
                let truth = drifting(t);
                for j in 0..3 {
                    let m = f.mixture.comps[j].mean;
                    let tm = truth.comps[j].mean;
                    let err = ((m[0] - tm[0]).powi(2) + (m[1] - tm[1]).powi(2)).sqrt();
                    // λ = 1 lags behind a truth moving at v per step: the lag L obeys
                    // L' = (L + v)/2, so L → v = 0.05 here; λ = 0 follows the data.
                    let lim = if memory > 0.0 { 0.07 } else { 0.02 };
                    assert!(
                        err < lim,
                        "λ = {memory}, step {t}, component {j}: off by {err}"
                    );
                    // And its own truth is the nearest one (identity, not just closeness).
                    for l in 0..3 {
                        let o = truth.comps[l].mean;
                        let el = ((m[0] - o[0]).powi(2) + (m[1] - o[1]).powi(2)).sqrt();
                        assert!(
                            l == j || el > err,
                            "step {t}: component {j} nearer truth {l}"
                        );
                    }
                }
                assert!(f.mixture.weights.iter().all(|w| w.is_finite() && *w > 0.0));
                assert!(f.objective_trace.iter().all(|v| v.is_finite()));
                assert!(f.dying.is_empty());
            }
        }
        // Independent fits (k-means++ seeding) do not keep the order: at least one step's
        // component 0 is not the truth's component 0.
        let mut permuted = false;
        for (t, x) in steps.iter().enumerate() {
            let p = EmParams::new(3).seed(t as u64 + 1).check().unwrap();
            let r = crate::gmm::fit(&mut PointData::new(x, None).unwrap(), &p, &mut no_progress)
                .unwrap();
            let truth = drifting(t);
            for j in 0..3 {
                let m = r.mixture.comps[j].mean;
                let tm = truth.comps[j].mean;
                if ((m[0] - tm[0]).powi(2) + (m[1] - tm[1]).powi(2)).sqrt() > 0.1 {
                    permuted = true;
                }
            }
        }
        assert!(
            permuted,
            "independent fits happened to keep the order; pick other seeds"
        );
    }

    #[test]
    fn backward_tracking_from_a_middle_start() {
        let steps: Vec<Vec<[f64; 2]>> = (0..7)
            .map(|t| sample_mixture(&drifting(t), 2000, 40 + t as u64).0)
            .collect();
        let fits = track_points(&steps, 3, drifting(3), &params(1e-8, 1.0)).unwrap();
        assert_eq!(fits.len(), 7);
        for (t, f) in fits.iter().enumerate() {
            for j in 0..3 {
                let m = f.mixture.comps[j].mean;
                let tm = drifting(t).comps[j].mean;
                let err = ((m[0] - tm[0]).powi(2) + (m[1] - tm[1]).powi(2)).sqrt();
                assert!(err < 0.07, "step {t}, component {j}: off by {err}");
            }
        }
        assert_eq!(schedule(0..7, 3).unwrap()[3], (6, Some(5)));
        assert_eq!(schedule(0..7, 3).unwrap()[6], (0, Some(1)));
        assert!(schedule(2..5, 5).is_err());
        assert!(schedule(2..2, 2).is_err());
    }

    #[test]
    fn penalized_objective_is_monotone_and_loglik_alone_need_not_be() {
        let (x0, _) = sample_mixture(&drifting(0), 3000, 7);
        let (x1, _) = sample_mixture(&drifting(4), 3000, 8);
        let p = params(1e-12, 1.0);
        let mut d0 = PointData::new(&x0, None).unwrap();
        let m0 = em(&mut d0, drifting(0), &p.em, &mut no_progress).unwrap();
        let prior = Prior {
            mass: cumulative_posteriors(&mut d0, &m0.mixture).unwrap(),
            mixture: m0.mixture.clone(),
        };
        let mut d1 = PointData::new(&x1, None).unwrap();
        let r = step(&mut d1, &prior, &p, &mut no_progress).unwrap();
        assert!(r.iterations > 3);
        for w in r.objective_trace.windows(2) {
            assert!(
                w[1] >= w[0] - 1e-9 * (1.0 + w[0].abs()),
                "{} → {}",
                w[0],
                w[1]
            );
        }
        assert_eq!(r.decrease_warnings, 0);
        // The MAP fit has a lower data log-likelihood than plain EM from the same start.
        let plain = em(&mut d1, m0.mixture.clone(), &p.em, &mut no_progress).unwrap();
        assert!(r.mean_loglik < plain.mean_loglik - 1e-3);
    }

    #[test]
    fn dying_component_keeps_its_parameters() {
        // Component 2 of the prior sits far from all of the new data.
        let prior_mix = mix_at(&[[0.2, 0.2], [0.5, 0.5], [0.95, 0.95]], 0.0005);
        let (x, _) = sample_mixture(&mix_at(&[[0.2, 0.2], [0.5, 0.5]], 0.001), 2000, 9);
        let mut d = PointData::new(&x, None).unwrap();
        let prior = Prior {
            mixture: prior_mix.clone(),
            mass: vec![700.0, 700.0, 600.0],
        };
        for memory in [1.0, 0.0] {
            let r = step(&mut d, &prior, &params(1e-8, memory), &mut no_progress).unwrap();
            assert_eq!(r.mixture.k(), 3);
            assert_eq!(r.dying, vec![2]);
            let g = r.mixture.comps[2];
            assert_eq!(g.mean, prior_mix.comps[2].mean);
            for q in 0..3 {
                assert!((g.cov[q] - prior_mix.comps[2].cov[q]).abs() < 1e-9);
            }
            assert!(r.objective_trace.iter().all(|v| v.is_finite()));
            if memory == 0.0 {
                assert_eq!(r.mixture.weights[2], 0.0);
            } else {
                assert!((r.mixture.weights[2] - 600.0 / 4000.0).abs() < 1e-9);
            }
        }
        assert!(step(&mut d, &prior, &params(1e-8, 1.5), &mut no_progress).is_err());
        let bad = Prior {
            mixture: prior_mix,
            mass: vec![1.0, f64::NAN, 1.0],
        };
        assert!(step(&mut d, &bad, &params(1e-8, 1.0), &mut no_progress).is_err());
    }

    #[test]
    fn grouped_data_tracks_and_stays_monotone() {
        // The same driver on histogram groups (what the GPU and CPU histogram paths use).
        let hist = |t: usize, seed: u64| {
            let (x, _) = sample_mixture(&drifting(t), 20000, seed);
            let mut h = crate::features::Histogram2D::new([64, 64]);
            for p in &x {
                h.add([p[0].clamp(0.0, 1.0), p[1].clamp(0.0, 1.0)], 1.0);
            }
            crate::gmm::GroupedData::from_histogram(&h).unwrap()
        };
        let p = params(1e-10, 1.0);
        let mut g0 = hist(0, 21);
        let m0 = em(&mut g0, drifting(0), &p.em, &mut no_progress).unwrap();
        let mut prior = Prior {
            mass: cumulative_posteriors(&mut g0, &m0.mixture).unwrap(),
            mixture: m0.mixture,
        };
        for t in 1..5 {
            let mut g = hist(t, 21 + t as u64);
            let r = step(&mut g, &prior, &p, &mut no_progress).unwrap();
            for w in r.objective_trace.windows(2) {
                assert!(
                    w[1] >= w[0] - 1e-9 * (1.0 + w[0].abs()),
                    "step {t}: {} → {}",
                    w[0],
                    w[1]
                );
            }
            for j in 0..3 {
                let m = r.mixture.comps[j].mean;
                let tm = drifting(t).comps[j].mean;
                let err = ((m[0] - tm[0]).powi(2) + (m[1] - tm[1]).powi(2)).sqrt();
                assert!(err < 0.07, "step {t}, component {j}: off by {err}");
            }
            let e: f64 = r.mass.iter().sum();
            assert!((e - 20000.0).abs() < 1e-6 * 20000.0);
            prior = r.prior();
        }
    }
}
