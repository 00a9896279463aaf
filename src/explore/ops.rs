//! The ETF operations of the paper's §3.4 on a whole model: translate, scale, rotate,
//! recolor, set opacity, set visibility, remove, insert and subdivide.
//!
//! Every operation is a pure function `(&Model, …) → (Model, Undo)`: the input is untouched,
//! the output is a valid model (weights sum to 1 when they did before, every covariance
//! symmetric positive definite), and [`undo`] with the returned record restores the input
//! bit for bit (records hold the previous state rather than an inverse operation, because
//! e.g. scaling can swap the major and minor axes, so "scale by 1/s" is not its inverse).
//! Components are addressed by name ([`component_name`]); the output model always has every
//! name written out, so `undo(op(m)) == with_names(m)`.
//!
//! # Rules
//! * **translate** μ ← μ + δ.
//! * **scale** r₁ ← s₁·r₁, r₂ ← s₂·r₂ along the current major and minor axes (of the
//!   [`Ellipse`] decomposition; a circle's major axis is x), the angle kept. Factors must be
//!   finite and > 0. The new radii are clamped ([`clamp_radii`]); if the minor one becomes
//!   the larger, the axes swap roles (the next decomposition reports it as the major axis).
//! * **rotate** θ ← θ + δθ (radians, counter-clockwise from value towards gradient).
//! * **recolor** / **set_opacity** / **set_visibility** set the field (colour finite ≥ 0,
//!   opacity finite ≥ 0).
//! * **remove** deletes the component and renormalizes the remaining weights to sum 1
//!   (divided by their sum; equal weights if that sum is 0). The last component cannot be
//!   removed.
//! * **insert** appends a user ETF with weight w (default 1/(K+1) for K components, given
//!   values must lie in (0, 1)) and multiplies the other weights by 1 − w, so the mixture
//!   stays a mixture; a weight-0 component would never win a posterior and breaks
//!   log-likelihoods. Opacity defaults to the weight (a fit's initial opacity, docs/model.md#components). The default
//!   name is `{N}u{n}`: N the component nearest to the new mean in Mahalanobis distance
//!   (under N's covariance, trailing `u<digits>` of N's name dropped, so next to `c1u0` comes
//!   `c1u1`), n the smallest number not taken, so that the name records which component the
//!   new one is closest to; propagation uses this lineage (see
//!   [`propagate`](super::propagate)).
//! * **subdivide** with spread a ∈ (0, 1) (default [`DEFAULT_SPREAD`] = 0.5) replaces
//!   component P (weight w, mean μ, covariance Σ = λ₁v₁v₁ᵀ + λ₂v₂v₂ᵀ) by two children at P's
//!   place, named `{P}a` and `{P}b` (then `{P}a2`, … if taken), each with weight w/2,
//!   P's colour, opacity and visibility, and
//!
//!   ```text
//!   μ± = μ ± a√λ₁ v₁,    Σ± = Σ − a²λ₁ v₁v₁ᵀ = (1 − a²)λ₁ v₁v₁ᵀ + λ₂ v₂v₂ᵀ.
//!   ```
//!
//!   The equal-weight mixture of the children has exactly P's mean and covariance
//!   (Σ± + a²λ₁v₁v₁ᵀ = Σ), so the weighted mixture is unchanged to second order; a = 0.5
//!   keeps the two children overlapping (their summed extinction has no hole at μ), so
//!   together they cover P. Children keep P's opacity, so each child is as strong as P was at
//!   its own centre (their sum at μ is 2·e^{−a²/(2(1−a²))} ≈ 1.69 times P's peak for a = 0.5).
//!   A circle splits along x.

use super::ellipse::{clamp_radii, compose, Ellipse};
use super::{component_name, component_names, find_component, with_names};
use crate::gmm::model::{Component, Model};
use serde::{Deserialize, Serialize};

/// Default subdivision spread a (see the module docs).
pub const DEFAULT_SPREAD: f64 = 0.5;

/// Why an operation cannot be applied; the message says what to change.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum OpError {
    /// No component has this name.
    #[error("`component`: no component is named {name:?}; use one of {available}")]
    UnknownComponent {
        /// The name asked for.
        name: String,
        /// The names there are, comma separated.
        available: String,
    },
    /// A parameter (or the addressed component) is unusable.
    #[error("`{field}`: {why}")]
    Invalid {
        /// The offending field (`delta`, `factors`, `covariance`, …).
        field: &'static str,
        /// What is wrong and what to do.
        why: String,
    },
}

/// How to restore the model an operation was applied to; see [`undo`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Undo {
    /// Put `previous` back at `index` (translate, scale, rotate, recolor, opacity, visibility).
    Replace {
        /// Position of the changed component.
        index: usize,
        /// The component before the change.
        previous: Component,
    },
    /// Insert `component` again at `index` and restore all weights (undoes remove).
    Reinsert {
        /// Where the removed component was.
        index: usize,
        /// The removed component.
        component: Component,
        /// Every component's weight before the removal (removed one included).
        weights: Vec<f64>,
    },
    /// Remove the inserted component `name` at `index` and restore the weights (undoes insert).
    Uninsert {
        /// Position of the inserted component.
        index: usize,
        /// Its name.
        name: String,
        /// The weights before the insertion.
        weights: Vec<f64>,
    },
    /// Replace the two children at `index`, `index + 1` by `parent` (undoes subdivide).
    Merge {
        /// Position of the parent and of the first child.
        index: usize,
        /// The subdivided component.
        parent: Component,
        /// Names of the two children.
        children: [String; 2],
    },
}

/// A user ETF to insert (see [`insert`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NewComponent {
    /// Name; default `{nearest}u{n}` (module docs). Must not be taken.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// Mean in normalized feature coordinates.
    pub mean: [f64; 2],
    /// Covariance, symmetric positive definite.
    pub covariance: [[f64; 2]; 2],
    /// Linear RGB colour, finite and ≥ 0.
    pub color: [f64; 3],
    /// Peak extinction per unit length; default: the weight.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub opacity: Option<f64>,
    /// Mixture weight in (0, 1); default 1/(K+1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weight: Option<f64>,
    /// Whether it is rendered; default true.
    #[serde(default = "yes")]
    pub visible: bool,
}

fn yes() -> bool {
    true
}

fn invalid(field: &'static str, why: impl Into<String>) -> OpError {
    OpError::Invalid {
        field,
        why: why.into(),
    }
}

/// Index of `name` in `m` (names written out), or the error listing what exists.
fn locate(m: &Model, name: &str) -> Result<usize, OpError> {
    find_component(m, name).ok_or_else(|| OpError::UnknownComponent {
        name: name.to_string(),
        available: if m.components.is_empty() {
            "no components".to_string()
        } else {
            component_names(m).join(", ")
        },
    })
}

fn ellipse_of(c: &Component) -> Result<Ellipse, OpError> {
    Ellipse::from_covariance(c.covariance).map_err(|e| {
        invalid(
            "covariance",
            format!("component {:?} has an unusable covariance: {e}", c.name),
        )
    })
}

fn finite_all(v: &[f64]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// Applies `change` to the named component, returning the model and a [`Undo::Replace`].
fn replace_with(
    model: &Model,
    name: &str,
    change: impl FnOnce(&Component) -> Result<Component, OpError>,
) -> Result<(Model, Undo), OpError> {
    let mut m = with_names(model);
    let index = locate(&m, name)?;
    let previous = m.components[index].clone();
    m.components[index] = change(&previous)?;
    Ok((m, Undo::Replace { index, previous }))
}

/// Shifts the mean of component `name` by `delta`.
///
/// # Errors
/// [`OpError`] for an unknown name or a non-finite delta or result.
pub fn translate(model: &Model, name: &str, delta: [f64; 2]) -> Result<(Model, Undo), OpError> {
    if !finite_all(&delta) {
        return Err(invalid("delta", format!("{delta:?} must be finite")));
    }
    replace_with(model, name, |c| {
        let mean = [c.mean[0] + delta[0], c.mean[1] + delta[1]];
        if !finite_all(&mean) {
            return Err(invalid(
                "delta",
                format!(
                    "moving {:?} by {delta:?} overflows; use a smaller delta",
                    c.mean
                ),
            ));
        }
        Ok(Component { mean, ..c.clone() })
    })
}

/// Multiplies the major and minor radii (standard deviations) of component `name` by
/// `factors = [major, minor]`; see the module docs.
///
/// # Errors
/// [`OpError`] for an unknown name, factors that are not finite and > 0, or a component whose
/// covariance is not SPD.
pub fn scale(model: &Model, name: &str, factors: [f64; 2]) -> Result<(Model, Undo), OpError> {
    if !(finite_all(&factors) && factors.iter().all(|&f| f > 0.0)) {
        return Err(invalid(
            "factors",
            format!("{factors:?} must be finite and > 0 ([major, minor]; 1 keeps an axis)"),
        ));
    }
    replace_with(model, name, |c| {
        let e = ellipse_of(c)?;
        let radii = clamp_radii([e.radii[0] * factors[0], e.radii[1] * factors[1]]);
        Ok(Component {
            covariance: compose(radii, e.angle),
            ..c.clone()
        })
    })
}

/// Rotates component `name` about its mean by `angle` radians (counter-clockwise from the
/// value axis towards the gradient axis).
///
/// # Errors
/// [`OpError`] for an unknown name, a non-finite angle or a covariance that is not SPD.
pub fn rotate(model: &Model, name: &str, angle: f64) -> Result<(Model, Undo), OpError> {
    if !angle.is_finite() {
        return Err(invalid(
            "angle_rad",
            format!("{angle} must be finite (radians)"),
        ));
    }
    replace_with(model, name, |c| {
        let e = ellipse_of(c)?;
        Ok(Component {
            covariance: compose(e.radii, e.angle + angle),
            ..c.clone()
        })
    })
}

/// Sets the colour of component `name`.
///
/// # Errors
/// [`OpError`] for an unknown name or a colour that is not finite and ≥ 0.
pub fn recolor(model: &Model, name: &str, color: [f64; 3]) -> Result<(Model, Undo), OpError> {
    if !(finite_all(&color) && color.iter().all(|&v| v >= 0.0)) {
        return Err(invalid(
            "color",
            format!("{color:?} must be finite linear RGB values ≥ 0"),
        ));
    }
    replace_with(model, name, |c| Ok(Component { color, ..c.clone() }))
}

/// Sets the opacity (peak extinction per unit length) of component `name`.
///
/// # Errors
/// [`OpError`] for an unknown name or an opacity that is not finite and ≥ 0.
pub fn set_opacity(model: &Model, name: &str, opacity: f64) -> Result<(Model, Undo), OpError> {
    if !(opacity.is_finite() && opacity >= 0.0) {
        return Err(invalid(
            "opacity",
            format!("{opacity} must be a finite extinction ≥ 0 per unit length"),
        ));
    }
    replace_with(model, name, |c| {
        Ok(Component {
            opacity,
            ..c.clone()
        })
    })
}

/// Shows or hides component `name`.
///
/// # Errors
/// [`OpError::UnknownComponent`].
pub fn set_visibility(model: &Model, name: &str, visible: bool) -> Result<(Model, Undo), OpError> {
    replace_with(model, name, |c| {
        Ok(Component {
            visible,
            ..c.clone()
        })
    })
}

fn weights(m: &Model) -> Vec<f64> {
    m.components.iter().map(|c| c.weight).collect()
}

/// Removes component `name` and renormalizes the other weights.
///
/// # Errors
/// [`OpError`] for an unknown name or when it is the last component.
pub fn remove(model: &Model, name: &str) -> Result<(Model, Undo), OpError> {
    let mut m = with_names(model);
    let index = locate(&m, name)?;
    if m.components.len() == 1 {
        return Err(invalid(
            "component",
            format!("{name:?} is the last component; a model needs one (hide it instead)"),
        ));
    }
    let before = weights(&m);
    let component = m.components.remove(index);
    let sum: f64 = m.components.iter().map(|c| c.weight.max(0.0)).sum();
    let k = m.components.len() as f64;
    for c in &mut m.components {
        c.weight = if sum > 0.0 && sum.is_finite() {
            c.weight.max(0.0) / sum
        } else {
            1.0 / k
        };
    }
    Ok((
        m,
        Undo::Reinsert {
            index,
            component,
            weights: before,
        },
    ))
}

/// The names of the components that explain the background. `mode` is the mean feature
/// vector of the histogram's fullest bin (air in CT, the void of a simulation, the zeros
/// outside a brain mask: whatever most voxels are). The component with the largest posterior
/// there is the background's core; its value' standard deviation σ sets the margin. Hidden:
/// every component whose mean value' lies on the mode's side of the value axis (the nearer
/// end of [0, 1]) up to 3σ past the mode — the core, exact-zero spikes below it, the noise
/// around it — while the materials across the axis stay. What `voxmix fit
/// --hide-background` does (with the threshold rule of [`background_components_split`]);
/// nothing is hidden when every component qualifies.
pub fn background_components(model: &Model, mode: [f64; 2], sigmas: f64) -> Vec<String> {
    background_components_split(model, mode, sigmas, None)
}

/// [`background_components`] plus, given a value' threshold between background and
/// materials (e.g. [`otsu_value_threshold`]), every component whose mean lies on the mode's
/// side of the threshold and whose `sigmas` ellipse contains the mode. This catches the
/// noise around an exact-zero background: on 8-bit CT the core at the mode is the zero
/// spike itself (σ ≈ 2e-4), whose margin misses the air-noise component next to it, which
/// then fogs every rendering. A broad material component that reaches the mode stays
/// visible as long as its mean is across the threshold.
pub fn background_components_split(
    model: &Model,
    mode: [f64; 2],
    sigmas: f64,
    threshold: Option<f64>,
) -> Vec<String> {
    let names = component_names(model);
    // ln w_j N(mode; μ_j, Σ_j) up to the common −ln 2π, with |Σ|^½ = l00·l11.
    let core = model
        .components
        .iter()
        .enumerate()
        .filter_map(|(j, c)| {
            let [l00, _, l11] = super::chol2(c.covariance)?;
            let d2 = mahalanobis2(c, mode)?;
            (c.weight > 0.0).then(|| (j, c.weight.ln() - (l00 * l11).ln() - 0.5 * d2))
        })
        .max_by(|a, b| a.1.total_cmp(&b.1));
    let Some((core, _)) = core else {
        return Vec::new();
    };
    let sd = model.components[core].covariance[0][0].max(0.0).sqrt();
    let low_side = mode[0] <= 0.5;
    let hits: Vec<String> = model
        .components
        .iter()
        .zip(&names)
        .filter(|(c, _)| {
            let margin = if low_side {
                c.mean[0] <= mode[0] + sigmas * sd
            } else {
                c.mean[0] >= mode[0] - sigmas * sd
            };
            let split = threshold.is_some_and(|t| {
                let modes_side = if low_side {
                    c.mean[0] < t
                } else {
                    c.mean[0] > t
                };
                modes_side && mahalanobis2(c, mode).is_some_and(|d2| d2 <= sigmas * sigmas)
            });
            margin || split
        })
        .map(|(_, n)| n.clone())
        .collect();
    if hits.len() == model.components.len() {
        Vec::new()
    } else {
        hits
    }
}

/// Otsu's threshold on the value' marginal of a histogram (the bin means weighted by their
/// counts): the value' that best splits the voxels into two classes, here background and
/// materials. `None` for a histogram with fewer than two distinct bin means.
pub fn otsu_value_threshold(hist: &crate::features::histogram::Histogram2D) -> Option<f64> {
    let mut bins: Vec<(f64, f64)> = (0..hist.len())
        .filter(|&i| hist.count[i] > 0.0)
        .map(|i| (hist.sum[i][0] / hist.count[i], hist.count[i]))
        .collect();
    bins.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = bins.iter().map(|b| b.1).sum();
    let first: f64 = bins.iter().map(|b| b.0 * b.1).sum();
    let mut w = 0.0;
    let mut m = 0.0;
    let mut best: Option<(f64, f64)> = None;
    for pair in bins.windows(2) {
        w += pair[0].1;
        m += pair[0].0 * pair[0].1;
        if pair[1].0 <= pair[0].0 {
            continue; // no split between equal values
        }
        let (p, q) = (w / total, 1.0 - w / total);
        // Between-class variance p·q·(μ₀ − μ₁)², from the running sums.
        let d = m / w - (first - m) / (total - w);
        let sb = p * q * d * d;
        if best.is_none_or(|b| sb > b.0) {
            best = Some((sb, 0.5 * (pair[0].0 + pair[1].0)));
        }
    }
    best.map(|b| b.1)
}

/// Hides the background components of `model` ([`background_components_split`], 3σ, with
/// the mode from the fullest bin of `hist` and [`otsu_value_threshold`]); returns the mode
/// and the names hidden (none for an empty histogram). What `voxmix fit --hide-background`
/// and the benchmark scenes do.
pub fn hide_background(
    model: &mut Model,
    hist: &crate::features::histogram::Histogram2D,
) -> Option<([f64; 2], Vec<String>)> {
    let fullest = (0..hist.len())
        .max_by(|&i, &j| hist.count[i].total_cmp(&hist.count[j]))
        .filter(|&i| hist.count[i] > 0.0)?;
    let n = hist.count[fullest];
    let mode = [hist.sum[fullest][0] / n, hist.sum[fullest][1] / n];
    let hide = background_components_split(model, mode, 3.0, otsu_value_threshold(hist));
    let names = component_names(model);
    for (c, name) in model.components.iter_mut().zip(&names) {
        if hide.contains(name) {
            c.visible = false;
        }
    }
    Some((mode, hide))
}

/// Squared Mahalanobis distance of `x` from component `c`, or `None` if Σ is not SPD.
pub(crate) fn mahalanobis2(c: &Component, x: [f64; 2]) -> Option<f64> {
    let [l00, l10, l11] = super::chol2(c.covariance)?;
    let dx = x[0] - c.mean[0];
    let dy = x[1] - c.mean[1];
    let z0 = dx / l00;
    let z1 = (dy - l10 * z0) / l11;
    let d = z0 * z0 + z1 * z1;
    d.is_finite().then_some(d)
}

/// The first of `base`, `base2`, `base3`, … (or, with `numbered`, `base0`, `base1`, …) that
/// no component of `m` is called.
fn fresh_name(m: &Model, base: &str, numbered: bool) -> String {
    let names = component_names(m);
    let taken = |s: &str| names.iter().any(|n| n == s);
    if !numbered && !taken(base) {
        return base.to_string();
    }
    let start = if numbered { 0 } else { 2 };
    (start..)
        .map(|n| format!("{base}{n}"))
        .find(|s| !taken(s))
        .expect("finitely many names are taken")
}

/// `name` without trailing `u<digits>` suffixes (the mark of an inserted component), so that a
/// component inserted next to `c1u0` is `c1u1`, not `c1u0u0`.
fn strip_inserted(mut name: &str) -> &str {
    loop {
        let digits = name.trim_end_matches(|ch: char| ch.is_ascii_digit());
        match digits.strip_suffix('u') {
            Some(base) if digits.len() < name.len() && !base.is_empty() => name = base,
            _ => return name,
        }
    }
}

/// Appends a user ETF; see the module docs for the weight, opacity and name rules.
///
/// # Errors
/// [`OpError`] naming the field: non-finite mean, colour or opacity, a covariance that is not
/// SPD, a weight outside (0, 1), or a name that is taken or empty.
pub fn insert(model: &Model, new: &NewComponent) -> Result<(Model, Undo), OpError> {
    let mut m = with_names(model);
    if !finite_all(&new.mean) {
        return Err(invalid("mean", format!("{:?} must be finite", new.mean)));
    }
    if !(finite_all(&new.color) && new.color.iter().all(|&v| v >= 0.0)) {
        return Err(invalid(
            "color",
            format!("{:?} must be finite linear RGB values ≥ 0", new.color),
        ));
    }
    Ellipse::from_covariance(new.covariance).map_err(|e| invalid("covariance", e.to_string()))?;
    let k = m.components.len();
    let weight = new.weight.unwrap_or(1.0 / (k as f64 + 1.0));
    // An empty model may take the whole weight (the default 1/(0+1)).
    let usable = (weight.is_finite() && weight > 0.0 && weight < 1.0) || (k == 0 && weight == 1.0);
    if !usable {
        return Err(invalid(
            "weight",
            format!("{weight} must lie in (0, 1); leave it out for 1/(K+1)"),
        ));
    }
    let opacity = new.opacity.unwrap_or(weight);
    if !(opacity.is_finite() && opacity >= 0.0) {
        return Err(invalid(
            "opacity",
            format!("{opacity} must be a finite extinction ≥ 0 per unit length"),
        ));
    }
    let name = match &new.name {
        Some(n) if n.is_empty() => {
            return Err(invalid(
                "name",
                "is empty; give a name or leave the field out",
            ))
        }
        Some(n) => {
            if find_component(&m, n).is_some() {
                return Err(invalid(
                    "name",
                    format!("{n:?} is taken; choose another or leave the field out"),
                ));
            }
            n.clone()
        }
        None => {
            let nearest = (0..k)
                .filter_map(|i| mahalanobis2(&m.components[i], new.mean).map(|d| (d, i)))
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .map(|(_, i)| strip_inserted(&component_name(&m, i)).to_string())
                .unwrap_or_default();
            fresh_name(&m, &format!("{nearest}u"), true)
        }
    };
    let before = weights(&m);
    for c in &mut m.components {
        c.weight *= 1.0 - weight;
    }
    m.components.push(Component {
        name: name.clone(),
        weight,
        mean: new.mean,
        covariance: new.covariance,
        color: new.color,
        opacity,
        visible: new.visible,
    });
    Ok((
        m,
        Undo::Uninsert {
            index: k,
            name,
            weights: before,
        },
    ))
}

/// The geometry of a subdivision's children (module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Split {
    /// μ₊ = μ + a√λ₁ v₁ (child `a`).
    pub plus: [f64; 2],
    /// μ₋ = μ − a√λ₁ v₁ (child `b`).
    pub minus: [f64; 2],
    /// Σ± = Σ − a²λ₁ v₁v₁ᵀ, shared by both children.
    pub covariance: [[f64; 2]; 2],
}

/// The children of splitting (mean, cov) with spread a (module docs).
///
/// # Errors
/// [`OpError::Invalid`] for a spread outside (0, 1) or a covariance that is not SPD.
pub fn split_moments(mean: [f64; 2], cov: [[f64; 2]; 2], spread: f64) -> Result<Split, OpError> {
    if !(spread.is_finite() && spread > 0.0 && spread < 1.0) {
        return Err(invalid(
            "spread",
            format!("{spread} must lie in (0, 1); leave it out for {DEFAULT_SPREAD}"),
        ));
    }
    let e = Ellipse::from_covariance(cov).map_err(|e| invalid("covariance", e.to_string()))?;
    let [v, _] = e.axes();
    let off = spread * e.radii[0];
    let plus = [mean[0] + off * v[0], mean[1] + off * v[1]];
    let minus = [mean[0] - off * v[0], mean[1] - off * v[1]];
    // (1 − a²) as (1 − a)(1 + a): no cancellation for a near 1.
    let major = e.radii[0] * ((1.0 - spread) * (1.0 + spread)).sqrt();
    Ok(Split {
        plus,
        minus,
        covariance: compose([major, e.radii[1]], e.angle),
    })
}

/// Subdivides component `name` along its major axis into `{name}a` (the + side, along
/// (cos θ, sin θ)) and `{name}b`; see the module docs.
///
/// # Errors
/// [`OpError`] for an unknown name, a spread outside (0, 1), or a covariance that is not SPD.
pub fn subdivide(model: &Model, name: &str, spread: f64) -> Result<(Model, Undo), OpError> {
    let mut m = with_names(model);
    let index = locate(&m, name)?;
    let parent = m.components[index].clone();
    let split = split_moments(parent.mean, parent.covariance, spread).map_err(|e| match e {
        OpError::Invalid {
            field: "covariance",
            why,
        } => invalid(
            "covariance",
            format!("component {name:?} has an unusable covariance: {why}"),
        ),
        other => other,
    })?;
    let mut rest = m.clone();
    rest.components.remove(index);
    let a = fresh_name(&rest, &format!("{name}a"), false);
    let child_a = Component {
        name: a.clone(),
        weight: 0.5 * parent.weight,
        mean: split.plus,
        covariance: split.covariance,
        ..parent.clone()
    };
    rest.components.push(child_a.clone());
    let b = fresh_name(&rest, &format!("{name}b"), false);
    let child_b = Component {
        name: b.clone(),
        mean: split.minus,
        ..child_a.clone()
    };
    m.components[index] = child_a;
    m.components.insert(index + 1, child_b);
    Ok((
        m,
        Undo::Merge {
            index,
            parent,
            children: [a, b],
        },
    ))
}

/// Restores the model an operation returned `undo` with. Undo records must be applied in
/// reverse order of the operations.
///
/// # Errors
/// [`OpError::Invalid`] (field `undo`) when the model does not have the shape the record
/// expects (another edit came in between).
pub fn undo(model: &Model, undo: &Undo) -> Result<Model, OpError> {
    let mut m = with_names(model);
    let n = m.components.len();
    let mismatch = |what: String| {
        invalid(
            "undo",
            format!("{what}; undo records must be applied in reverse order of their edits"),
        )
    };
    let name_at = |m: &Model, i: usize| (i < m.components.len()).then(|| component_name(m, i));
    match undo {
        Undo::Replace { index, previous } => {
            if name_at(&m, *index).as_deref() != Some(previous.name.as_str()) {
                return Err(mismatch(format!(
                    "component {index} is not {:?}",
                    previous.name
                )));
            }
            m.components[*index] = previous.clone();
        }
        Undo::Reinsert {
            index,
            component,
            weights,
        } => {
            if *index > n || weights.len() != n + 1 {
                return Err(mismatch(format!(
                    "cannot reinsert {:?} at {index} into {n} components",
                    component.name
                )));
            }
            m.components.insert(*index, component.clone());
            for (c, w) in m.components.iter_mut().zip(weights) {
                c.weight = *w;
            }
        }
        Undo::Uninsert {
            index,
            name,
            weights,
        } => {
            if name_at(&m, *index).as_deref() != Some(name.as_str()) || weights.len() + 1 != n {
                return Err(mismatch(format!("component {index} is not {name:?}")));
            }
            m.components.remove(*index);
            for (c, w) in m.components.iter_mut().zip(weights) {
                c.weight = *w;
            }
        }
        Undo::Merge {
            index,
            parent,
            children,
        } => {
            if name_at(&m, *index).as_deref() != Some(children[0].as_str())
                || name_at(&m, index + 1).as_deref() != Some(children[1].as_str())
            {
                return Err(mismatch(format!(
                    "components {index}, {} are not {children:?}",
                    index + 1
                )));
            }
            m.components[*index] = parent.clone();
            m.components.remove(index + 1);
        }
    }
    Ok(m)
}
