//! Propagation of a user-adjusted model through a time series (docs/series.md#propagation, the paper's
//! eqs. 15–17).
//!
//! # How it works
//! Steps t and t+1 have suggestive (fitted) models M_t, M_{t+1} whose components correspond
//! by name (an empty name is `"c{index}"`, so by default by index). For an adjusted
//! component (μ̃_t, Σ̃_t) that follows suggestive component j, with Σ_{t,j} = L_t L_tᵀ and
//! Σ_{t+1,j} = L_{t+1} L_{t+1}ᵀ (lower Cholesky factors):
//!
//! ```text
//! A = L_{t+1} L_t⁻¹,   Σ̃_{t+1} = A Σ̃_t Aᵀ,   μ̃_{t+1} = μ_{t+1,j} + A (μ̃_t − μ_{t,j}).
//! ```
//!
//! A maps Σ_{t,j} to Σ_{t+1,j} exactly, so an unedited component reproduces the suggestive
//! one, and an edit is carried along "in the component's own frame". [`Transfer::Direct`] is
//! the same map with A = I (the offset and the covariance are copied). Colour, opacity,
//! visibility and name travel unchanged. Backwards (t → t−1) is the same map with the roles
//! of the two steps swapped, so forward then backward returns the edit (A⁻¹ = L_t L_{t+1}⁻¹).
//!
//! Numerics: A is never formed. Σ̃_{t+1} = B Bᵀ with B = L_{t+1} (L_t⁻¹ L̃_t), L̃_t the Cholesky
//! factor of Σ̃_t and L_t⁻¹ applied by forward substitution; B is lower triangular with a
//! positive diagonal, so B Bᵀ is symmetric positive definite by construction (its
//! determinant is (b₀₀ b₁₁)²), also for stiff covariances; only if its condition exceeds
//! [`MAX_CONDITION`] is it rebuilt with the radius floor.
//!
//! # Which suggestive component a user-made component follows
//! Every adjusted component is *anchored* to one suggestive component j of step t, chosen
//! among those present (by name) in both steps:
//! 1. **Lineage by name**: j is the suggestive component with the longest name s such that
//!    the adjusted name equals s, or starts with s followed by a character that is not an
//!    ASCII digit. So `c1` follows `c1`; subdivision children `c1a`, `c1b`, `c1ab` and
//!    inserted `c1u0` (the default insert name records the nearest component) follow `c1`;
//!    `c12` does not follow `c1`.
//! 2. Otherwise (a name without lineage, such as a user's `"vessel"`, or a lineage component
//!    missing at one of the two steps): the suggestive component of step t nearest to μ̃_t in
//!    Mahalanobis distance under its own covariance, ties to the lower index.
//! 3. If the two steps share no component, the adjusted component is copied unchanged.
//!
//! Weights: w̃_{t+1} ∝ w̃_t · w_{t+1,j} / w_{t,j} (ratio 1 where w_{t,j} = 0), renormalized to
//! sum 1, so unedited models reproduce the suggestive weights. Propagated models have no
//! `fit` block (they are not fits); format, version and feature space come from M_{t+1}.
//!
//! # Limitations
//! Rule 2 is re-evaluated at every step, so a component without lineage may switch anchors
//! along the series, and forward-then-backward returns it exactly only when it keeps its
//! anchor. Use lineage names for exact round trips.

use super::ellipse::{Ellipse, MAX_CONDITION};
use super::ops::mahalanobis2;
use super::{chol2, component_names, with_names};
use crate::gmm::model::{Component, Model};
use serde::{Deserialize, Serialize};

/// How adjustments travel between steps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Transfer {
    /// A = L_{t+1} L_t⁻¹ (eqs. 15–17): the edit follows the component's change of shape.
    Coherent,
    /// A = I: the covariance is copied and the mean keeps its offset from the suggestive mean.
    Direct,
}

/// Why a model cannot be propagated.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PropagateError {
    /// A component (suggestive or adjusted) has an unusable covariance.
    #[error("{model}, component {name:?}: {why}")]
    Component {
        /// Which model: "step 3" or "adjusted model of step 3".
        model: String,
        /// Component name.
        name: String,
        /// What is wrong and what to do.
        why: String,
    },
    /// `adjusted_at` is not a step of the series.
    #[error("adjusted step {adjusted_at} is outside the series of {steps} steps (0..{steps})")]
    StepOutOfRange {
        /// The step asked for.
        adjusted_at: usize,
        /// Number of suggestive models.
        steps: usize,
    },
}

/// A = L_to L_from⁻¹, the map of eq. 15 taking `from` to `to` (A·from·Aᵀ = to); `None`
/// unless both are symmetric positive definite. For inspection and tests: propagation itself
/// never forms A (module docs).
pub fn transfer_matrix(from: [[f64; 2]; 2], to: [[f64; 2]; 2]) -> Option<[[f64; 2]; 2]> {
    let [f00, f10, f11] = chol2(from)?;
    let [t00, t10, t11] = chol2(to)?;
    // L_from⁻¹ = [[1/f00, 0], [−f10/(f00 f11), 1/f11]].
    let i00 = 1.0 / f00;
    let i10 = -f10 / (f00 * f11);
    let i11 = 1.0 / f11;
    Some([[t00 * i00, 0.0], [t10 * i00 + t11 * i10, t11 * i11]])
}

/// Maps one adjusted ETF (μ̃, Σ̃) from the frame of suggestive component (μ_from, Σ_from) to
/// that of (μ_to, Σ_to) (module docs). `None` when a covariance is not SPD.
pub fn transfer(
    from: ([f64; 2], [[f64; 2]; 2]),
    to: ([f64; 2], [[f64; 2]; 2]),
    adjusted: ([f64; 2], [[f64; 2]; 2]),
    mode: Transfer,
) -> Option<([f64; 2], [[f64; 2]; 2])> {
    let (mf, sf) = from;
    let (mt, st) = to;
    let (ma, sa) = adjusted;
    let d = [ma[0] - mf[0], ma[1] - mf[1]];
    if mode == Transfer::Direct {
        chol2(sa)?;
        return Some(([mt[0] + d[0], mt[1] + d[1]], sa));
    }
    let [f00, f10, f11] = chol2(sf)?;
    let [t00, t10, t11] = chol2(st)?;
    let [g00, g10, g11] = chol2(sa)?;
    // Mean: z = L_from⁻¹ d by forward substitution, then μ_to + L_to z.
    let z0 = d[0] / f00;
    let z1 = (d[1] - f10 * z0) / f11;
    let mean = [mt[0] + t00 * z0, mt[1] + (t10 * z0 + t11 * z1)];
    // Covariance: M = L_from⁻¹ L̃ (lower), B = L_to M, Σ = B Bᵀ.
    let m00 = g00 / f00;
    let m10 = (g10 - f10 * m00) / f11;
    let m11 = g11 / f11;
    let b00 = t00 * m00;
    let b10 = t10 * m00 + t11 * m10;
    let b11 = t11 * m11;
    let xy = b00 * b10;
    let mut cov = [[b00 * b00, xy], [xy, b10 * b10 + b11 * b11]];
    match Ellipse::from_covariance(cov) {
        Ok(e) if e.radii[1] * MAX_CONDITION.sqrt() >= e.radii[0] => {}
        Ok(e) => cov = e.covariance(),
        // Underflow of b00·b11 (radii below ~1e-154): rebuild from the factor's scale.
        Err(_) => {
            let r0 = (b00 * b00 + b10 * b10 + b11 * b11).sqrt();
            cov = Ellipse {
                radii: [r0, 0.0],
                angle: b10.atan2(b00),
            }
            .covariance();
        }
    }
    let finite = mean
        .iter()
        .chain(cov.iter().flatten())
        .all(|v| v.is_finite());
    finite.then_some((mean, cov))
}

/// Index of the suggestive component of `suggestive` that `component` follows, among
/// `candidates` (indices into `suggestive`); rules 1 and 2 of the module docs.
fn anchor_among(suggestive: &Model, candidates: &[usize], component: &Component) -> Option<usize> {
    let names = component_names(suggestive);
    let lineage = candidates
        .iter()
        .copied()
        .filter(|&j| {
            let s = names[j].as_str();
            match component.name.strip_prefix(s) {
                Some("") => true,
                Some(rest) => !rest.starts_with(|ch: char| ch.is_ascii_digit()),
                None => false,
            }
        })
        .max_by_key(|&j| (names[j].len(), std::cmp::Reverse(j)));
    lineage.or_else(|| {
        candidates
            .iter()
            .filter_map(|&j| {
                mahalanobis2(&suggestive.components[j], component.mean).map(|d| (d, j))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
            .map(|(_, j)| j)
    })
}

/// The component of `suggestive` that `component` (of an adjusted model of the same step)
/// follows (module docs, rules 1–2 over all components); `None` for an empty model.
pub fn anchor_of(suggestive: &Model, component: &Component) -> Option<usize> {
    let all: Vec<usize> = (0..suggestive.components.len()).collect();
    anchor_among(suggestive, &all, component)
}

fn check_suggestive(m: &Model, label: &str) -> Result<(), PropagateError> {
    let names = component_names(m);
    for (c, name) in m.components.iter().zip(&names) {
        if !super::covariance_is_spd(c) || !c.mean.iter().all(|v| v.is_finite()) {
            return Err(PropagateError::Component {
                model: label.to_string(),
                name: name.clone(),
                why: format!(
                    "mean {:?} / covariance {:?} is not finite, symmetric and positive \
                     definite; refit or regularize this step's model",
                    c.mean, c.covariance
                ),
            });
        }
    }
    Ok(())
}

fn step_impl(
    from: &Model,
    to: &Model,
    adjusted: &Model,
    mode: Transfer,
    labels: (&str, &str, &str),
) -> Result<Model, PropagateError> {
    check_suggestive(from, labels.0)?;
    check_suggestive(to, labels.1)?;
    let adjusted = with_names(adjusted);
    let from_names = component_names(from);
    let to_names = component_names(to);
    // Suggestive components present at both steps: (index at `from`, index at `to`).
    let common: Vec<(usize, usize)> = from_names
        .iter()
        .enumerate()
        .filter_map(|(i, n)| to_names.iter().position(|m| m == n).map(|k| (i, k)))
        .collect();
    let candidates: Vec<usize> = common.iter().map(|p| p.0).collect();
    let mut out = Vec::with_capacity(adjusted.components.len());
    for c in &adjusted.components {
        let Some(j) = anchor_among(from, &candidates, c) else {
            out.push(c.clone());
            continue;
        };
        let k = common
            .iter()
            .find(|p| p.0 == j)
            .map(|p| p.1)
            .expect("anchors are chosen among common components");
        let (sf, st) = (&from.components[j], &to.components[k]);
        let (mean, covariance) = transfer(
            (sf.mean, sf.covariance),
            (st.mean, st.covariance),
            (c.mean, c.covariance),
            mode,
        )
        .ok_or_else(|| PropagateError::Component {
            model: labels.2.to_string(),
            name: c.name.clone(),
            why: format!(
                "mean {:?} / covariance {:?} is not finite, symmetric and positive definite \
                 (or its image overflows); fix the edit",
                c.mean, c.covariance
            ),
        })?;
        let ratio = if sf.weight > 0.0 && st.weight.is_finite() && sf.weight.is_finite() {
            st.weight / sf.weight
        } else {
            1.0
        };
        out.push(Component {
            mean,
            covariance,
            weight: c.weight * ratio,
            ..c.clone()
        });
    }
    let sum: f64 = out.iter().map(|c| c.weight).sum();
    if sum > 0.0 && sum.is_finite() {
        for c in &mut out {
            c.weight /= sum;
        }
    }
    Ok(Model {
        format: to.format.clone(),
        version: to.version,
        feature_space: to.feature_space.clone(),
        components: out,
        fit: None,
    })
}

/// Propagates `adjusted` (an adjusted model of the step whose suggestive model is `from`) to
/// the step whose suggestive model is `to` (either direction in time).
///
/// # Errors
/// [`PropagateError::Component`] when a suggestive or adjusted covariance is not SPD.
pub fn propagate_step(
    from: &Model,
    to: &Model,
    adjusted: &Model,
    mode: Transfer,
) -> Result<Model, PropagateError> {
    step_impl(
        from,
        to,
        adjusted,
        mode,
        (
            "suggestive `from` model",
            "suggestive `to` model",
            "adjusted model",
        ),
    )
}

/// Adjusted models for every step of the series: `adjusted` (names written out) at
/// `adjusted_at`, and step by step forwards (t → t+1) and backwards (t → t−1) from there.
///
/// # Errors
/// [`PropagateError::StepOutOfRange`], or [`PropagateError::Component`] naming the step.
pub fn propagate_edits(
    suggestive: &[Model],
    adjusted_at: usize,
    adjusted: &Model,
    mode: Transfer,
) -> Result<Vec<Model>, PropagateError> {
    let n = suggestive.len();
    if adjusted_at >= n {
        return Err(PropagateError::StepOutOfRange {
            adjusted_at,
            steps: n,
        });
    }
    let mut out: Vec<Option<Model>> = vec![None; n];
    out[adjusted_at] = Some(with_names(adjusted));
    let run = |s: usize, t: usize, adj: &Model| {
        step_impl(
            &suggestive[s],
            &suggestive[t],
            adj,
            mode,
            (
                &format!("suggestive model of step {s}"),
                &format!("suggestive model of step {t}"),
                &format!("adjusted model of step {s}"),
            ),
        )
    };
    let mut cur = with_names(adjusted);
    for s in adjusted_at..n - 1 {
        cur = run(s, s + 1, &cur)?;
        out[s + 1] = Some(cur.clone());
    }
    let mut cur = with_names(adjusted);
    for s in (1..=adjusted_at).rev() {
        cur = run(s, s - 1, &cur)?;
        out[s - 1] = Some(cur.clone());
    }
    Ok(out
        .into_iter()
        .map(|m| m.expect("every step is filled"))
        .collect())
}
