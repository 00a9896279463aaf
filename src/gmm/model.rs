//! The model file (SPEC §3): a JSON document holding a Gaussian mixture of the feature space
//! and, per component, its elliptical transfer function (colour, opacity, visibility).
//!
//! Loading validates every field and names the offending one; saving is atomic.

use serde::{Deserialize, Serialize};

/// Format tag of a model file.
pub const MODEL_FORMAT: &str = "voxmix-model";
/// Current model file version.
pub const MODEL_VERSION: u32 = 1;

/// The feature space a model lives in (SPEC §2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureSpace {
    /// Axis names, default `["value", "gradient_magnitude"]`.
    pub axes: [String; 2],
    /// (vmin, vmax) of the raw values that map to value' = 0 and 1.
    pub value_range: [f64; 2],
    /// max |∇ value'| (per unit length, SPEC §1) that maps to gradient' = 1.
    pub gradient_max: f64,
}

/// One mixture component and its ETF.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Component {
    /// Stable name used by edit lists (e.g. "c0"); optional in files, filled on load.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub name: String,
    /// Mixture weight (weights sum to 1).
    pub weight: f64,
    /// Mean in normalized feature coordinates.
    pub mean: [f64; 2],
    /// Covariance, symmetric positive definite.
    pub covariance: [[f64; 2]; 2],
    /// Linear RGB emission colour of the ETF.
    pub color: [f64; 3],
    /// Peak extinction per unit length (SPEC §3).
    pub opacity: f64,
    /// Whether the ETF is rendered.
    #[serde(default = "yes")]
    pub visible: bool,
}

fn yes() -> bool {
    true
}

/// How the model was fitted.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FitInfo {
    /// "greedy-em", "em", "incremental-em", "user", …
    pub method: String,
    /// "voxels" or "histogram".
    pub data: String,
    /// EM iterations in total.
    pub iterations: u64,
    /// Whether the last EM run met its tolerance.
    pub converged: bool,
    /// Mean over ALL voxels of log p(x), natural log, normalized coordinates.
    pub log_likelihood_per_voxel: f64,
    /// Wall-clock seconds of the fit.
    pub seconds: f64,
    /// Everything else a fit wants to record (bins, reg_covar, lower bound, device, …).
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// A whole model file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Model {
    /// Always [`MODEL_FORMAT`].
    pub format: String,
    /// Always [`MODEL_VERSION`] when written by this build.
    pub version: u32,
    /// The normalization the model's coordinates refer to.
    pub feature_space: FeatureSpace,
    /// Components in order; their index is their identity across time steps.
    pub components: Vec<Component>,
    /// Fit summary (absent for hand-written models).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<FitInfo>,
}
