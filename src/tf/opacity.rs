//! Initial ETF opacities chosen from what each ETF does to the image (docs/image-model.md#initial-opacity).
//!
//! The paper starts every ETF with opacity = mixture weight. On a typical scan that makes the
//! dominant broad components fog: their Gaussian tails give the air a small extinction that
//! adds up over a whole ray, so the first image is haze and empty-space skipping finds nothing
//! to skip. [`OpacityRule::Auto`] instead sets each ETF's peak extinction α_j from the optical
//! depth it adds along a typical ray, read off the feature histogram:
//!
//! * a bin (feature x_b, n_b voxels) is *classified* by the component with the largest
//!   w_k 𝒩(x_b; μ_k, Σ_k) over all components, hidden ones included (a hidden air component
//!   classifies the air);
//! * a typical ray crosses L̄ = 4V/S length units of the box (Cauchy's mean chord of a convex
//!   body, V volume, S surface, in units of the smallest spacing), and the fraction n_b/N of it
//!   in voxels of bin b;
//! * per unit of α_j, ETF j adds the optical depth
//!   own_j = L̄ Σ_{b classified by j} (n_b/N) g_j(x_b) over the voxels it classifies and
//!   leak_j = L̄ Σ_{b not classified by j} (n_b/N) g_j(x_b) over all other voxels
//!   (g_j = exp(−½ q_j), the ETF's shape);
//! * α_j = min(D_own / own_j, D_haze / (n_vis · leak_j), α_max): each ETF shows its own voxels
//!   with optical depth D_own along a typical ray, and the visible ETFs together add at most
//!   D_haze of depth (a haze of at most 1 − e^{−D_haze}) to voxels they do not classify.
//!
//! A term that is 0 does not limit α_j; an ETF with neither gets α_max. The rule only needs
//! the histogram and the box, so it costs microseconds and keeps its answer when the volume
//! is not in memory.

use crate::features::histogram::Histogram2D;
use crate::gmm::model::Model;

/// Target optical depth of an ETF over the voxels it classifies, along a typical ray.
pub const DEFAULT_OWN_DEPTH: f64 = 1.0;
/// Largest optical depth the visible ETFs together add to voxels they do not classify.
pub const DEFAULT_HAZE_DEPTH: f64 = 0.2;
/// Largest peak extinction per unit length the rule assigns (one voxel then absorbs 98%).
pub const DEFAULT_MAX_OPACITY: f64 = 4.0;

/// How a fit's ETFs get their initial opacity.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum OpacityRule {
    /// opacity = mixture weight (Wang et al. 2011).
    Weight,
    /// From the optical depth along a typical ray (module docs).
    Auto {
        /// D_own: depth of an ETF over its own voxels.
        own_depth: f64,
        /// D_haze: total depth of the visible ETFs over voxels they do not classify.
        haze_depth: f64,
        /// α_max.
        max_opacity: f64,
    },
}

impl Default for OpacityRule {
    fn default() -> Self {
        Self::Auto {
            own_depth: DEFAULT_OWN_DEPTH,
            haze_depth: DEFAULT_HAZE_DEPTH,
            max_opacity: DEFAULT_MAX_OPACITY,
        }
    }
}

/// Cauchy's mean chord length 4V/S of a box with these dims and spacings, in units of the
/// smallest spacing (docs/formats.md#length-unit).
pub fn mean_chord(dims: [usize; 3], spacing: [f64; 3]) -> f64 {
    let unit = spacing[0].min(spacing[1]).min(spacing[2]);
    let e: Vec<f64> = (0..3).map(|i| dims[i] as f64 * spacing[i] / unit).collect();
    let v = e[0] * e[1] * e[2];
    let s = 2.0 * (e[0] * e[1] + e[1] * e[2] + e[2] * e[0]);
    if s > 0.0 {
        4.0 * v / s
    } else {
        0.0
    }
}

/// Per component: (own_j, leak_j), the optical depths per unit of α_j defined in the module
/// docs, for a box of mean chord `chord`. Components with an unusable covariance get (0, 0).
pub fn depth_per_opacity(model: &Model, hist: &Histogram2D, chord: f64) -> Vec<(f64, f64)> {
    let k = model.components.len();
    let mut out = vec![(0.0, 0.0); k];
    let total = hist.total();
    if k == 0 || !(total > 0.0 && chord > 0.0) {
        return out;
    }
    // Per component: precision (p00, p01, p11) and log(w / √det Σ), or None.
    let params: Vec<Option<([f64; 3], f64)>> = model
        .components
        .iter()
        .map(|c| {
            let (a, b, d) = (c.covariance[0][0], c.covariance[0][1], c.covariance[1][1]);
            let det = a * d - b * b;
            (det > 0.0 && a > 0.0 && det.is_finite())
                .then(|| ([d / det, -b / det, a / det], c.weight.ln() - 0.5 * det.ln()))
        })
        .collect();
    let mut q = vec![f64::INFINITY; k];
    for b in hist.occupied() {
        let n = hist.count[b];
        let x = hist.bin_mean(b).unwrap_or_else(|| hist.centre(b));
        let mut best = None;
        let mut best_score = f64::NEG_INFINITY;
        for (j, p) in params.iter().enumerate() {
            q[j] = f64::INFINITY;
            if let Some((pr, lw)) = p {
                let c = &model.components[j];
                let (dx, dy) = (x[0] - c.mean[0], x[1] - c.mean[1]);
                let qj = pr[0] * dx * dx + 2.0 * pr[1] * dx * dy + pr[2] * dy * dy;
                q[j] = qj;
                let score = lw - 0.5 * qj;
                if score > best_score {
                    best_score = score;
                    best = Some(j);
                }
            }
        }
        let share = chord * n / total;
        for (j, (o, &qj)) in out.iter_mut().zip(&q).enumerate() {
            let g = (-0.5 * qj).exp();
            if best == Some(j) {
                o.0 += share * g;
            } else {
                o.1 += share * g;
            }
        }
    }
    out
}

/// Sets every component's opacity by `rule` (module docs). `chord` is the box's
/// [`mean_chord`]; the histogram is the one the model was fitted to (feature coordinates of
/// the model). Opacities stay finite and ≥ 0.
pub fn apply_opacity_rule(model: &mut Model, hist: &Histogram2D, chord: f64, rule: OpacityRule) {
    match rule {
        OpacityRule::Weight => {
            for c in &mut model.components {
                c.opacity = c.weight;
            }
        }
        OpacityRule::Auto {
            own_depth,
            haze_depth,
            max_opacity,
        } => {
            let depths = depth_per_opacity(model, hist, chord);
            let n_vis = model.components.iter().filter(|c| c.visible).count().max(1) as f64;
            for (c, &(own, leak)) in model.components.iter_mut().zip(&depths) {
                let mut a = max_opacity;
                if own > 0.0 {
                    a = a.min(own_depth / own);
                }
                if leak > 0.0 {
                    a = a.min(haze_depth / (n_vis * leak));
                }
                c.opacity = if a.is_finite() && a > 0.0 { a } else { 0.0 };
            }
        }
    }
}
