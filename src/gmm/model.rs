//! The model file (docs/model.md): a JSON document holding a Gaussian mixture of the feature space
//! and, per component, its elliptical transfer function (colour, opacity, visibility).
//!
//! Loading validates every field and names the offending one; saving is atomic.

use serde::{Deserialize, Serialize};

/// Format tag of a model file.
pub const MODEL_FORMAT: &str = "voxmix-model";
/// Current model file version.
pub const MODEL_VERSION: u32 = 1;

/// The feature space a model lives in (docs/features.md).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FeatureSpace {
    /// Axis names, default `["value", "gradient_magnitude"]`.
    pub axes: [String; 2],
    /// (vmin, vmax) of the raw values that map to value' = 0 and 1.
    pub value_range: [f64; 2],
    /// max |∇ value'| (per unit length, docs/formats.md#length-unit) that maps to gradient' = 1.
    pub gradient_max: f64,
    /// Two-variable spaces (docs/features.md#two-variable-spaces): the raw range of the y
    /// axis's quantity mapped to y' = 0 and 1; absent when y is the gradient magnitude of x.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y_range: Option<[f64; 2]>,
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
    /// Peak extinction per unit length (docs/image-model.md#etf).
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
    /// Mean over all valid voxels of log p(x), natural log, normalized coordinates.
    pub log_likelihood_per_voxel: f64,
    /// Wall-clock seconds of the fit.
    pub seconds: f64,
    /// Voxels the fit and the log-likelihood used (absent in older model files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub voxels_used: Option<u64>,
    /// Voxels left out as missing: NaN/Inf or outside the mask (absent in older model files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub voxels_masked: Option<u64>,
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

use std::path::Path;

use super::error::GmmError;
use super::gaussian::{Gaussian2, Mixture};

/// Tolerance on the sum of the weights in a model file; within it the weights are
/// renormalized on load, outside it loading fails.
pub const WEIGHT_SUM_TOL: f64 = 1e-6;

/// The default colour of component `j`: a fixed palette of 12 well-separated hues (linear
/// RGB), then golden-angle hues for more components.
pub fn default_color(j: usize) -> [f64; 3] {
    const PALETTE: [[f64; 3]; 12] = [
        [0.90, 0.30, 0.20],
        [0.20, 0.50, 0.90],
        [0.30, 0.80, 0.30],
        [0.95, 0.75, 0.15],
        [0.65, 0.35, 0.85],
        [0.15, 0.80, 0.80],
        [0.95, 0.50, 0.70],
        [0.55, 0.40, 0.25],
        [0.70, 0.90, 0.40],
        [0.95, 0.55, 0.10],
        [0.40, 0.40, 0.95],
        [0.85, 0.85, 0.85],
    ];
    if let Some(c) = PALETTE.get(j) {
        return *c;
    }
    // Golden-angle hue, fixed saturation/value, HSV → RGB.
    let h = ((j as f64) * 0.618_033_988_749_895).fract() * 6.0;
    let (s, v) = (0.65, 0.9);
    let c = v * s;
    let x = c * (1.0 - (h % 2.0 - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r + m, g + m, b + m]
}

impl FitInfo {
    /// The fit summary of an EM or greedy-EM result. `method`: "em", "greedy-em", …;
    /// `data`: [`crate::gmm::EmData::kind`]; `log_likelihood_per_voxel`: the exact mean over
    /// all voxels ([`crate::gmm::exact_loglik_per_voxel`]), also for histogram fits. Extra
    /// fields record `reg_covar`, the fit's own mean log-likelihood (the lower bound for
    /// histograms), decrease warnings, collapsed components and component events.
    pub fn from_fit(
        method: &str,
        data: &str,
        fit: &crate::gmm::FitResult,
        log_likelihood_per_voxel: f64,
        seconds: f64,
    ) -> Self {
        let mut extra = serde_json::Map::new();
        extra.insert("reg_covar".into(), fit.reg_covar.into());
        extra.insert("fit_mean_log_likelihood".into(), fit.mean_loglik.into());
        extra.insert("decrease_warnings".into(), fit.decrease_warnings.into());
        extra.insert("collapsed_components".into(), fit.collapsed.clone().into());
        if !fit.events.is_empty() {
            let ev: Vec<serde_json::Value> =
                fit.events.iter().map(|e| format!("{e:?}").into()).collect();
            extra.insert("component_events".into(), ev.into());
        }
        Self {
            method: method.into(),
            data: data.into(),
            iterations: fit.total_iterations as u64,
            converged: fit.converged,
            log_likelihood_per_voxel,
            seconds,
            voxels_used: None,
            voxels_masked: None,
            extra,
        }
    }
}

impl FeatureSpace {
    /// The default axes (value, gradient magnitude) with the given normalization.
    pub fn value_gradient(value_range: [f64; 2], gradient_max: f64) -> Self {
        Self {
            axes: ["value".into(), "gradient_magnitude".into()],
            value_range,
            gradient_max,
            y_range: None,
        }
    }

    /// The feature space of `norm` with axes named `axes`.
    pub fn of(axes: [&str; 2], norm: &crate::features::Normalization) -> Self {
        Self {
            axes: [axes[0].to_string(), axes[1].to_string()],
            value_range: [norm.vmin, norm.vmax],
            gradient_max: norm.gmax,
            y_range: norm.y_range.map(|(a, b)| [a, b]),
        }
    }

    /// The normalization this feature space was built with.
    pub fn normalization(&self) -> crate::features::Normalization {
        crate::features::Normalization {
            vmin: self.value_range[0],
            vmax: self.value_range[1],
            gmax: self.gradient_max,
            y_range: self.y_range.map(|r| (r[0], r[1])),
        }
    }
}

impl Model {
    /// A model of `mix` with default colours, opacity = weight (the paper's choice), all
    /// visible, names `c0`, `c1`, ….
    pub fn from_mixture(mix: &Mixture, feature_space: FeatureSpace, fit: Option<FitInfo>) -> Self {
        let components = mix
            .comps
            .iter()
            .zip(&mix.weights)
            .enumerate()
            .map(|(j, (g, &w))| Component {
                name: format!("c{j}"),
                weight: w,
                mean: g.mean,
                covariance: [[g.cov[0], g.cov[1]], [g.cov[1], g.cov[2]]],
                color: default_color(j),
                opacity: w,
                visible: true,
            })
            .collect();
        Self {
            format: MODEL_FORMAT.into(),
            version: MODEL_VERSION,
            feature_space,
            components,
            fit,
        }
    }

    /// The mixture of all components (visible or not).
    ///
    /// # Errors
    /// [`GmmError::Covariance`] or [`GmmError::Weights`] for an invalid (unvalidated) model.
    pub fn mixture(&self) -> Result<Mixture, GmmError> {
        let comps = self
            .components
            .iter()
            .enumerate()
            .map(|(j, c)| {
                Gaussian2::with_index(
                    c.mean,
                    [c.covariance[0][0], c.covariance[0][1], c.covariance[1][1]],
                    j,
                )
            })
            .collect::<Result<Vec<_>, _>>()?;
        Mixture::new(self.components.iter().map(|c| c.weight).collect(), comps)
    }

    /// Reads and validates a model file ([`Model::validate`]).
    ///
    /// # Errors
    /// [`GmmError::Io`] if the file cannot be read, [`GmmError::Model`] naming the field for
    /// malformed JSON or an invalid value.
    pub fn load(path: &Path) -> Result<Model, GmmError> {
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| GmmError::Io {
            path: p.clone(),
            source,
        })?;
        let mut m: Model = serde_json::from_slice(&bytes).map_err(|e| GmmError::Model {
            path: p.clone(),
            field: "(document)".into(),
            what: format!("not a valid voxmix model: {e}"),
        })?;
        m.validate(&p)?;
        Ok(m)
    }

    /// Checks every field; fills empty names with `c{index}`; renormalizes weights whose sum is
    /// within [`WEIGHT_SUM_TOL`] of 1. `path` only labels errors.
    ///
    /// # Errors
    /// [`GmmError::Model`] naming the first invalid field.
    pub fn validate(&mut self, path: &str) -> Result<(), GmmError> {
        let err = |field: String, what: String| {
            Err(GmmError::Model {
                path: path.into(),
                field,
                what,
            })
        };
        if self.format != MODEL_FORMAT {
            return err(
                "format".into(),
                format!(
                    "is {:?}; a model file has format {MODEL_FORMAT:?}",
                    self.format
                ),
            );
        }
        if self.version != MODEL_VERSION {
            return err(
                "version".into(),
                format!(
                    "is {}; this build reads version {MODEL_VERSION} (upgrade voxmix)",
                    self.version
                ),
            );
        }
        let fs = &self.feature_space;
        if !(fs.value_range.iter().all(|v| v.is_finite()) && fs.value_range[0] < fs.value_range[1])
        {
            return err(
                "feature_space.value_range".into(),
                format!(
                    "is {:?}; need finite [vmin, vmax] with vmin < vmax",
                    fs.value_range
                ),
            );
        }
        if !(fs.gradient_max.is_finite() && fs.gradient_max >= 0.0) {
            return err(
                "feature_space.gradient_max".into(),
                format!("is {}; need a finite value ≥ 0", fs.gradient_max),
            );
        }
        if let Some(r) = fs.y_range {
            if !(r.iter().all(|v| v.is_finite()) && r[0] < r[1]) {
                return err(
                    "feature_space.y_range".into(),
                    format!("is {r:?}; need finite [ymin, ymax] with ymin < ymax"),
                );
            }
        }
        // A two-variable space has both a y quantity and its range; value × gradient neither.
        if fs.y_range.is_some() == (fs.axes[1] == "gradient_magnitude") {
            return err(
                "feature_space.y_range".into(),
                format!(
                    "is {} but the y axis is `{}`; a y axis other than gradient_magnitude needs y_range, and gradient_magnitude none",
                    if fs.y_range.is_some() { "given" } else { "absent" },
                    fs.axes[1]
                ),
            );
        }
        if self.components.is_empty() {
            return err(
                "components".into(),
                "is empty; a model needs at least one component".into(),
            );
        }
        let mut sum = 0.0;
        for (j, c) in self.components.iter_mut().enumerate() {
            let f = |name: &str| format!("components[{j}].{name}");
            if !(c.weight.is_finite() && c.weight >= 0.0) {
                return err(
                    f("weight"),
                    format!("is {}; need a finite value ≥ 0", c.weight),
                );
            }
            sum += c.weight;
            if !c.mean.iter().all(|v| v.is_finite()) {
                return err(
                    f("mean"),
                    format!("is {:?}; need finite coordinates", c.mean),
                );
            }
            let cv = c.covariance;
            if !cv.iter().flatten().all(|v| v.is_finite()) {
                return err(f("covariance"), format!("is {cv:?}; need finite entries"));
            }
            let scale = cv[0][0].abs().max(cv[1][1].abs()).max(f64::MIN_POSITIVE);
            if (cv[0][1] - cv[1][0]).abs() > 1e-9 * scale {
                return err(f("covariance"), format!("is {cv:?}; it must be symmetric"));
            }
            let sym = 0.5 * (cv[0][1] + cv[1][0]);
            if Gaussian2::new(c.mean, [cv[0][0], sym, cv[1][1]]).is_err() {
                return err(
                    f("covariance"),
                    format!("is {cv:?}; it must be positive definite"),
                );
            }
            c.covariance[0][1] = sym;
            c.covariance[1][0] = sym;
            if !c
                .color
                .iter()
                .all(|v| v.is_finite() && (0.0..=1.0).contains(v))
            {
                return err(
                    f("color"),
                    format!("is {:?}; need linear RGB in [0, 1]", c.color),
                );
            }
            if !(c.opacity.is_finite() && c.opacity >= 0.0) {
                return err(
                    f("opacity"),
                    format!("is {}; need a finite extinction ≥ 0", c.opacity),
                );
            }
            if c.name.is_empty() {
                c.name = format!("c{j}");
            }
        }
        if (sum - 1.0).abs() > WEIGHT_SUM_TOL {
            return err(
                "components[].weight".into(),
                format!("weights sum to {sum}; they must sum to 1 (±{WEIGHT_SUM_TOL})"),
            );
        }
        for c in &mut self.components {
            c.weight /= sum;
        }
        for (j, c) in self.components.iter().enumerate() {
            if self.components[..j].iter().any(|o| o.name == c.name) {
                return err(
                    format!("components[{j}].name"),
                    format!("{:?} is used twice; names must be unique", c.name),
                );
            }
        }
        Ok(())
    }

    /// Writes the model as pretty JSON, atomically ([`crate::io::write_atomic`]).
    ///
    /// # Errors
    /// [`GmmError::Io`] naming the file.
    pub fn save(&self, path: &Path) -> Result<(), GmmError> {
        let p = path.display().to_string();
        let bytes = serde_json::to_vec_pretty(self).map_err(|e| GmmError::Model {
            path: p.clone(),
            field: "(document)".into(),
            what: format!("cannot serialize: {e} (a non-finite number?)"),
        })?;
        crate::io::write_atomic(path, &bytes).map_err(|source| GmmError::Io { path: p, source })
    }
}
