//! The GPU-free exploration core (the paper's §3.4 ETF operations and §4 propagation; docs/edits.md, docs/series.md).
//!
//! Everything here is a pure function of models: the interactive widgets and the time-series
//! CLI call it, the renderers only ever see the resulting `Model`.
//!
//! ```text
//! Model ──ops (translate, scale, rotate, recolor, opacity, visibility, remove, insert,
//!   │          subdivide; each returns an exact Undo)──► Model'
//!   │  edits: the same operations as a JSON session file (EditList) applied atomically
//!   ▼
//! propagate: adjusted model of step t ──(A = L_{t+1} L_t⁻¹, eqs. 15–17)──► steps t±1, t±2, …
//! classify: dominant ETF per voxel, balanced accuracy with optimal class matching
//! ```
//!
//! * [`ellipse`]: Σ ↔ (radii, angle of the major axis), the decomposition all geometric
//!   operations work in; it clamps the condition number to [`ellipse::MAX_CONDITION`], which is
//!   how every operation keeps Σ symmetric positive definite.
//! * [`ops`]: the ETF operations on a model, components addressed by name.
//! * [`edits`]: the edit list (`"format": "voxmix-edits"`), the session file of ETF operations
//!   that `voxmix edit` and `voxmix series render --edits` apply (docs/edits.md).
//! * [`propagate`]: coherent and direct transfer of an adjusted model through a time series.
//! * [`classify`]: per-voxel labels and balanced accuracy.
//!
//! # Component names
//! Operations address components by [`Component::name`](crate::gmm::model::Component::name);
//! an empty name is read as `"c{index}"` (the model loader's default), see [`component_name`].
//! Names also carry lineage, which propagation uses to decide which suggestive component a
//! user-made component follows: subdivision children of `P` are `Pa` and `Pb`, an inserted
//! component near `P` is `Pu0`, `Pu1`, … (see [`ops`] and [`propagate`]).

pub mod classify;
pub mod edits;
pub mod ellipse;
pub mod ops;
pub mod propagate;

use crate::gmm::model::{Component, Model};

/// The name operations use for component `index` of `model`: its `name`, or `"c{index}"`
/// when that is empty (what the model loader fills in).
pub fn component_name(model: &Model, index: usize) -> String {
    match model.components.get(index) {
        Some(c) if !c.name.is_empty() => c.name.clone(),
        _ => format!("c{index}"),
    }
}

/// All component names of `model`, in order (see [`component_name`]).
pub fn component_names(model: &Model) -> Vec<String> {
    (0..model.components.len())
        .map(|i| component_name(model, i))
        .collect()
}

/// Index of the component named `name` (empty names read as `"c{index}"`).
pub fn find_component(model: &Model, name: &str) -> Option<usize> {
    (0..model.components.len()).find(|&i| component_name(model, i) == name)
}

/// A copy of `model` in which every component has its (possibly defaulted) name written out,
/// so that names survive reordering by insertions and removals.
pub fn with_names(model: &Model) -> Model {
    let mut m = model.clone();
    for (i, c) in m.components.iter_mut().enumerate() {
        if c.name.is_empty() {
            c.name = format!("c{i}");
        }
    }
    m
}

/// Lower Cholesky factor `[l00, l10, l11]` of a 2×2 SPD matrix `[[a, b], [b, c]]`, or `None`
/// when it is not (numerically) positive definite. The Schur complement c − b²/a is formed as
/// det/a with the accurate determinant, so stiff matrices (condition 1e12) keep full relative
/// accuracy in l11.
pub(crate) fn chol2(m: [[f64; 2]; 2]) -> Option<[f64; 3]> {
    let (a, b, c) = (m[0][0], m[0][1], m[1][1]);
    if !(a.is_finite() && b.is_finite() && c.is_finite()) || a <= 0.0 || c <= 0.0 {
        return None;
    }
    let det = crate::tf::etf::det_sym2(a, b, c);
    if det.is_nan() || det <= 0.0 || !det.is_finite() {
        return None;
    }
    let l00 = a.sqrt();
    let l10 = b / l00;
    let l11 = (det / a).sqrt();
    (l00 > 0.0 && l11 > 0.0 && l10.is_finite()).then_some([l00, l10, l11])
}

/// Whether `c`'s covariance is symmetric (to 1e-12 relative) and positive definite.
pub(crate) fn covariance_is_spd(c: &Component) -> bool {
    let m = c.covariance;
    let scale = m[0][1].abs().max(m[1][0].abs()).max(f64::MIN_POSITIVE);
    (m[0][1] - m[1][0]).abs() <= 1e-12 * scale && chol2(m).is_some()
}
