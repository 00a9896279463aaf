//! The session file (`"format": "voxmix-session"`): everything the explorer needs to reopen a
//! piece of work, and what `voxmix render --session` renders headless.
//!
//! ```json
//! {"format": "voxmix-session", "version": 1,
//!  "volume": "tests/data/headsq.nrrd",
//!  "fitted": { …model file as fitted… },
//!  "edits": {"format": "voxmix-edits", "version": 1, "edits": [ … ]},
//!  "model": { …the fitted model with the edits applied… },
//!  "camera": { …camera file (SPEC §5); width and height are the 3D view's… },
//!  "render": {"step": 0.5, "integration": "analytic", "shading": false,
//!             "background": [0, 0, 0, 1], "skip_tolerance": 0.00196},
//!  "step": 0}
//! ```
//!
//! A time-series session (`voxmix view --series GLOB --models DIR`) has the series pattern as
//! `volume`, the shown step's document in `fitted`/`edits`/`model`, that step's number in
//! `step`, and `"series": {"models": DIR, "transfer": "coherent" | "direct", "steps": [ … ]}`
//! (docs/series.md#the-explorer).
//!
//! `model` must equal `edits` applied to `fitted` (checked on load to 1e-12 relative, so a
//! hand-edited or truncated file is reported instead of silently diverging); both models are
//! validated as model files. `volume` is stored as given on the command line (relative paths
//! resolve against the working directory). [`Session::check_feature_space`] compares the
//! model's feature space with a volume's normalization (a session of another volume opens
//! with a message). Saving is atomic.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::explore::edits::{self, EditList};
use crate::features::Normalization;
use crate::gmm::model::Model;
use crate::io::write_atomic;
use crate::render::camera::Camera;
use crate::render::cpu::Integration;
use crate::render::gpu::{RenderSettings, DEFAULT_SKIP_TOLERANCE};

/// Format tag of a session file.
pub const SESSION_FORMAT: &str = "voxmix-session";
/// Current session version.
pub const SESSION_VERSION: u32 = 1;

/// Integration mode as written in sessions.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum IntegrationMode {
    /// Analytic segment integral (erf).
    Analytic,
    /// Numeric quadrature.
    Numeric,
}

impl From<IntegrationMode> for Integration {
    fn from(m: IntegrationMode) -> Self {
        match m {
            IntegrationMode::Analytic => Integration::Analytic,
            IntegrationMode::Numeric => Integration::Numeric,
        }
    }
}

/// The render settings a session keeps (the camera is stored beside them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewRender {
    /// Step between samples in units of the smallest spacing.
    pub step: f64,
    /// Integration mode.
    pub integration: IntegrationMode,
    /// Gradient headlight shading.
    pub shading: bool,
    /// Background RGBA (linear).
    pub background: [f64; 4],
    /// Empty-space skipping tolerance; absent turns skipping off.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub skip_tolerance: Option<f64>,
}

impl Default for ViewRender {
    fn default() -> Self {
        Self {
            step: 0.5,
            integration: IntegrationMode::Analytic,
            shading: false,
            background: [0.0, 0.0, 0.0, 1.0],
            skip_tolerance: Some(DEFAULT_SKIP_TOLERANCE),
        }
    }
}

impl ViewRender {
    /// The renderer's settings for `camera`.
    pub fn settings(&self, camera: Camera) -> RenderSettings {
        let mut s = RenderSettings::new(camera);
        s.step = self.step;
        s.integration = self.integration.into();
        s.shading = self.shading;
        s.background = self.background;
        s.skip_tolerance = self.skip_tolerance;
        s
    }

    fn check(&self) -> Result<(), String> {
        if !(self.step.is_finite() && self.step > 0.0) {
            return Err(format!(
                "`render.step` is {}; give a positive number of voxels",
                self.step
            ));
        }
        if !self.background.iter().all(|v| (0.0..=1.0).contains(v)) {
            return Err(format!(
                "`render.background` {:?} must be four numbers in [0, 1]",
                self.background
            ));
        }
        if let Some(t) = self.skip_tolerance {
            if !(t.is_finite() && t > 0.0) {
                return Err(format!(
                    "`render.skip_tolerance` is {t}; give a positive pixel error or leave it out"
                ));
            }
        }
        Ok(())
    }
}

/// A session file (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Session {
    /// Always [`SESSION_FORMAT`].
    pub format: String,
    /// Always [`SESSION_VERSION`] when written by this build.
    pub version: u32,
    /// The volume file.
    pub volume: PathBuf,
    /// The model as fitted (or loaded), before the edits.
    pub fitted: Model,
    /// The edits since then.
    pub edits: EditList,
    /// `fitted` with `edits` applied.
    pub model: Model,
    /// The 3D view's camera.
    pub camera: Camera,
    /// Render settings.
    pub render: ViewRender,
    /// Current time step (time series): the series step number whose document `fitted`,
    /// `edits` and `model` are.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<usize>,
    /// A time-series session (`voxmix view --series`): `volume` is the series' pattern.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub series: Option<SessionSeries>,
}

/// What a time-series session records besides the shown step's document.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionSeries {
    /// The models folder `voxmix series fit` wrote.
    pub models: PathBuf,
    /// How edits travel between steps.
    pub transfer: crate::explore::propagate::Transfer,
    /// The series steps that have models.
    pub steps: Vec<usize>,
}

/// Why a session cannot be read or written; one line naming the file, field and remedy.
#[derive(Debug, thiserror::Error)]
#[error("session {path}: {why}")]
pub struct SessionError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong and what to do.
    pub why: String,
}

fn rel_close(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= 1e-12 * a.abs().max(b.abs())
}

/// Whether two models agree to 1e-12 relative in every number and exactly otherwise.
pub fn models_agree(a: &Model, b: &Model) -> bool {
    a.components.len() == b.components.len()
        && a.feature_space == b.feature_space
        && a.components.iter().zip(&b.components).all(|(x, y)| {
            x.name == y.name
                && x.visible == y.visible
                && rel_close(x.weight, y.weight)
                && rel_close(x.opacity, y.opacity)
                && x.mean.iter().zip(&y.mean).all(|(p, q)| rel_close(*p, *q))
                && x.color.iter().zip(&y.color).all(|(p, q)| rel_close(*p, *q))
                && x.covariance
                    .iter()
                    .flatten()
                    .zip(y.covariance.iter().flatten())
                    .all(|(p, q)| rel_close(*p, *q))
        })
}

impl Session {
    /// Parses and checks a session; `path` names it in errors.
    ///
    /// # Errors
    /// [`SessionError`] for bad JSON, a wrong format or version, invalid models, camera or
    /// settings, edits that do not apply, or a `model` that is not `fitted` + `edits`.
    pub fn from_json(text: &str, path: &Path) -> Result<Self, SessionError> {
        let err = |why: String| SessionError {
            path: path.to_path_buf(),
            why,
        };
        let value: serde_json::Value = serde_json::from_str(text).map_err(|e| {
            err(format!(
                "not JSON ({e}); the file is damaged: save the session again"
            ))
        })?;
        match value.get("format").and_then(|f| f.as_str()) {
            Some(SESSION_FORMAT) => {}
            other => {
                return Err(err(format!(
                    "`format` is {other:?}, expected \"{SESSION_FORMAT}\"; is this a session file?"
                )))
            }
        }
        match value.get("version").and_then(|v| v.as_u64()) {
            Some(v) if v == u64::from(SESSION_VERSION) => {}
            other => {
                return Err(err(format!(
                    "`version` is {other:?}; this build reads version {SESSION_VERSION}"
                )))
            }
        }
        let mut s: Session = serde_json::from_value(value).map_err(|e| err(e.to_string()))?;
        let label = path.display().to_string();
        s.fitted
            .validate(&format!("{label} (fitted)"))
            .map_err(|e| err(format!("`fitted`: {e}")))?;
        s.model
            .validate(&format!("{label} (model)"))
            .map_err(|e| err(format!("`model`: {e}")))?;
        s.camera = s
            .camera
            .validated(&label)
            .map_err(|e| err(format!("`camera`: {e}")))?;
        s.render.check().map_err(err)?;
        let (replayed, _) = edits::apply(&s.fitted, &s.edits)
            .map_err(|e| err(format!("`edits`: {e}; remove that edit or save again")))?;
        if !models_agree(&replayed, &s.model) {
            return Err(err(
                "`model` differs from `fitted` with `edits` applied; the file was edited by hand \
                 or damaged: save the session again"
                    .into(),
            ));
        }
        Ok(s)
    }

    /// Reads a session file.
    ///
    /// # Errors
    /// As [`Session::from_json`], or the file cannot be read.
    pub fn load(path: &Path) -> Result<Self, SessionError> {
        let text = std::fs::read_to_string(path).map_err(|e| SessionError {
            path: path.to_path_buf(),
            why: format!("cannot read: {e}"),
        })?;
        Self::from_json(&text, path)
    }

    /// Pretty JSON of this session.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a session always serializes") + "\n"
    }

    /// Writes the session atomically (complete or absent, never partial).
    ///
    /// # Errors
    /// [`SessionError`] with the I/O error.
    pub fn save(&self, path: &Path) -> Result<(), SessionError> {
        write_atomic(path, self.to_json().as_bytes()).map_err(|e| SessionError {
            path: path.to_path_buf(),
            why: format!("cannot write: {e}"),
        })
    }

    /// Checks that the session's model lives in the feature space of a volume normalized by
    /// `norm` (1e-6 relative).
    ///
    /// # Errors
    /// [`SessionError`] naming both normalizations.
    pub fn check_feature_space(
        &self,
        norm: &Normalization,
        path: &Path,
    ) -> Result<(), SessionError> {
        let fs = &self.model.feature_space;
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1e-12);
        let y_same = match (fs.y_range, norm.y_range) {
            (None, None) => true,
            (Some(a), Some(b)) => close(a[0], b.0) && close(a[1], b.1),
            _ => false,
        };
        if close(fs.value_range[0], norm.vmin)
            && close(fs.value_range[1], norm.vmax)
            && close(fs.gradient_max, norm.gmax)
            && y_same
        {
            return Ok(());
        }
        Err(SessionError {
            path: path.to_path_buf(),
            why: format!(
                "its model's feature space (value range {:?}, gradient max {}) is not this \
                 volume's ([{}, {}], {}); open it with the volume it was made on",
                fs.value_range, fs.gradient_max, norm.vmin, norm.vmax, norm.gmax
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::explore::edits::Edit;
    use crate::view::geometry::tests::{comp, model};
    use crate::view::history::History;

    fn session() -> Session {
        let base = model(vec![
            comp("c0", [0.3, 0.4], [0.05, 0.02], 0.3),
            comp("c1", [0.7, 0.2], [0.03, 0.01], -0.2),
        ]);
        let mut h = History::new(&base);
        h.apply(Edit::Translate {
            component: "c0".into(),
            delta: [0.0123456789, -0.01],
        })
        .expect("valid");
        h.apply(Edit::Rotate {
            component: "c1".into(),
            angle_rad: 0.3,
        })
        .expect("valid");
        Session {
            format: SESSION_FORMAT.into(),
            version: SESSION_VERSION,
            volume: "vol.nrrd".into(),
            fitted: h.base().clone(),
            edits: h.edits(),
            model: h.model().clone(),
            camera: Camera::default_for_box([10.0, 10.0, 10.0], 64, 48),
            render: ViewRender::default(),
            step: None,
            series: None,
        }
    }

    #[test]
    fn save_and_load_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let p = dir.path().join("s.json");
        let s = session();
        s.save(&p).expect("saves");
        let back = Session::load(&p).expect("loads");
        assert_eq!(back, s, "serde_json round-trips every f64 exactly");
        let hist = History::from_edits(&back.fitted, &back.edits).expect("replays");
        assert_eq!(hist.model(), &back.model);
    }

    #[test]
    fn damaged_and_mismatched_sessions_are_clear_errors() {
        let p = Path::new("s.json");
        let text = session().to_json();
        let msg = |t: &str| Session::from_json(t, p).expect_err("rejected").to_string();
        let truncated = msg(&text[..text.len() / 2]);
        assert!(
            truncated.contains("s.json") && truncated.contains("damaged"),
            "{truncated}"
        );
        let other = msg(&text.replace("voxmix-session", "voxmix-model"));
        assert!(other.contains("`format`"), "{other}");
        let newer = msg(&text.replacen("\"version\": 1", "\"version\": 9", 1));
        assert!(newer.contains("`version`"), "{newer}");
        // A model that does not follow from its edits.
        let mut s = session();
        s.model.components[0].mean[0] += 0.1;
        let diverged = msg(&s.to_json());
        assert!(diverged.contains("differs"), "{diverged}");
        let mut s = session();
        s.render.step = -1.0;
        assert!(msg(&s.to_json()).contains("render.step"));
        let mut s = session();
        s.edits.edits.push(Edit::Remove {
            component: "zz".into(),
        });
        assert!(msg(&s.to_json()).contains("`edits`"));
    }

    #[test]
    fn feature_space_mismatch_is_named() {
        let s = session();
        let fs = &s.model.feature_space;
        let same = fs.normalization();
        assert!(s.check_feature_space(&same, Path::new("s.json")).is_ok());
        let other = Normalization {
            vmax: 4095.0,
            ..same
        };
        let e = s
            .check_feature_space(&other, Path::new("s.json"))
            .expect_err("other volume");
        assert!(e.to_string().contains("4095"), "{e}");
    }

    #[test]
    fn settings_follow_the_session() {
        let s = session();
        let r = ViewRender {
            step: 0.25,
            integration: IntegrationMode::Numeric,
            shading: true,
            background: [0.1, 0.2, 0.3, 1.0],
            skip_tolerance: None,
        };
        let st = r.settings(s.camera.clone());
        assert_eq!(st.step, 0.25);
        assert_eq!(st.integration, Integration::Numeric);
        assert!(st.shading && st.skip_tolerance.is_none());
        assert_eq!(st.camera, s.camera);
    }
}
