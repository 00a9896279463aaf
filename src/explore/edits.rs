//! The edit list: a JSON session file of ETF operations, applied in order to a model.
//!
//! ```json
//! {"format": "voxmix-edits", "version": 1, "step": 0, "edits": [
//!   {"op": "translate", "component": "c1", "delta": [0.01, 0.0]},
//!   {"op": "scale", "component": "c1", "factors": [2.0, 0.5]},
//!   {"op": "rotate", "component": "c1", "angle_rad": 0.3},
//!   {"op": "recolor", "component": "c2", "color": [1.0, 0.2, 0.1]},
//!   {"op": "set_opacity", "component": "c2", "opacity": 0.8},
//!   {"op": "set_visibility", "component": "c0", "visible": false},
//!   {"op": "subdivide", "component": "c2", "spread": 0.5},
//!   {"op": "remove", "component": "c2b"},
//!   {"op": "insert", "mean": [0.4, 0.1], "covariance": [[0.001, 0.0], [0.0, 0.002]],
//!    "color": [0.0, 1.0, 0.0], "opacity": 0.5, "weight": 0.1, "name": "vessel", "visible": true}
//! ]}
//! ```
//!
//! Each `op` means the function of the same name in [`ops`] (the rules are there).
//! Optional fields: `subdivide.spread` (default 0.5); `insert.opacity` (default: the weight),
//! `insert.weight` (default 1/(K+1)), `insert.name` (default `{nearest}u{n}`),
//! `insert.visible` (default true). `step` (optional) is the time step the edits were made
//! on. Unknown fields are errors (a typo must not silently do nothing).
//!
//! [`apply`] is all or nothing: on the first failing edit it returns an error naming the edit's
//! index, its op, the field and what to do, and no model. [`EditList::save`] writes through
//! [`write_atomic`]; [`EditList::load`] validates `format` and `version`.

use super::ops::{self, NewComponent, OpError, Undo, DEFAULT_SPREAD};
use crate::gmm::model::Model;
use crate::io::write_atomic;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Format tag of an edit list.
pub const EDITS_FORMAT: &str = "voxmix-edits";
/// Current edit list version.
pub const EDITS_VERSION: u32 = 1;

fn default_spread() -> f64 {
    DEFAULT_SPREAD
}

/// One ETF operation, as stored in an edit list (`"op"` is the tag).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "op", rename_all = "snake_case", deny_unknown_fields)]
pub enum Edit {
    /// [`ops::translate`].
    Translate {
        /// Component name.
        component: String,
        /// Shift of the mean.
        delta: [f64; 2],
    },
    /// [`ops::scale`].
    Scale {
        /// Component name.
        component: String,
        /// Factors for the major and minor radii.
        factors: [f64; 2],
    },
    /// [`ops::rotate`].
    Rotate {
        /// Component name.
        component: String,
        /// Counter-clockwise angle in radians.
        angle_rad: f64,
    },
    /// [`ops::recolor`].
    Recolor {
        /// Component name.
        component: String,
        /// Linear RGB.
        color: [f64; 3],
    },
    /// [`ops::set_opacity`].
    SetOpacity {
        /// Component name.
        component: String,
        /// Peak extinction per unit length.
        opacity: f64,
    },
    /// [`ops::set_visibility`].
    SetVisibility {
        /// Component name.
        component: String,
        /// Whether it is rendered.
        visible: bool,
    },
    /// [`ops::remove`].
    Remove {
        /// Component name.
        component: String,
    },
    /// [`ops::insert`].
    Insert(NewComponent),
    /// [`ops::subdivide`].
    Subdivide {
        /// Component name.
        component: String,
        /// Spread a ∈ (0, 1), default 0.5.
        #[serde(default = "default_spread")]
        spread: f64,
    },
}

impl Edit {
    /// The `op` tag as written in JSON.
    pub fn op(&self) -> &'static str {
        match self {
            Edit::Translate { .. } => "translate",
            Edit::Scale { .. } => "scale",
            Edit::Rotate { .. } => "rotate",
            Edit::Recolor { .. } => "recolor",
            Edit::SetOpacity { .. } => "set_opacity",
            Edit::SetVisibility { .. } => "set_visibility",
            Edit::Remove { .. } => "remove",
            Edit::Insert(_) => "insert",
            Edit::Subdivide { .. } => "subdivide",
        }
    }

    /// Applies this edit (see [`ops`]).
    ///
    /// # Errors
    /// The operation's [`OpError`].
    pub fn apply(&self, model: &Model) -> Result<(Model, Undo), OpError> {
        match self {
            Edit::Translate { component, delta } => ops::translate(model, component, *delta),
            Edit::Scale { component, factors } => ops::scale(model, component, *factors),
            Edit::Rotate {
                component,
                angle_rad,
            } => ops::rotate(model, component, *angle_rad),
            Edit::Recolor { component, color } => ops::recolor(model, component, *color),
            Edit::SetOpacity { component, opacity } => ops::set_opacity(model, component, *opacity),
            Edit::SetVisibility { component, visible } => {
                ops::set_visibility(model, component, *visible)
            }
            Edit::Remove { component } => ops::remove(model, component),
            Edit::Insert(new) => ops::insert(model, new),
            Edit::Subdivide { component, spread } => ops::subdivide(model, component, *spread),
        }
    }
}

/// An edit list file (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EditList {
    /// Always [`EDITS_FORMAT`].
    pub format: String,
    /// Always [`EDITS_VERSION`] when written by this build.
    pub version: u32,
    /// The time step the edits were made on (absent for a single volume).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step: Option<usize>,
    /// The edits, applied in order.
    pub edits: Vec<Edit>,
}

impl Default for EditList {
    fn default() -> Self {
        Self::new(Vec::new())
    }
}

/// Why an edit list cannot be read, written or applied.
#[derive(Debug, thiserror::Error)]
pub enum EditError {
    /// Edit `index` failed.
    #[error("edit {index} (`{op}`): {source}")]
    Edit {
        /// Position in `edits` (from 0).
        index: usize,
        /// Its op tag.
        op: &'static str,
        /// What went wrong.
        #[source]
        source: OpError,
    },
    /// Undo record `index` (counted in the order given) does not fit the model.
    #[error("undo {index}: {source}")]
    Undo {
        /// Position in the undo list.
        index: usize,
        /// What went wrong.
        #[source]
        source: OpError,
    },
    /// The file is not an edit list this build reads.
    #[error("{path}: {why}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong and what to do.
        why: String,
    },
    /// Reading or writing failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
}

impl EditList {
    /// A version-1 edit list holding `edits`.
    pub fn new(edits: Vec<Edit>) -> Self {
        Self {
            format: EDITS_FORMAT.to_string(),
            version: EDITS_VERSION,
            step: None,
            edits,
        }
    }

    /// Parses and checks an edit list from JSON text; `path` only names it in errors.
    ///
    /// # Errors
    /// [`EditError::Format`] for bad JSON (with line and column), unknown ops or fields, or a
    /// wrong `format`/`version`.
    pub fn from_json(text: &str, path: &Path) -> Result<Self, EditError> {
        let fmt = |why: String| EditError::Format {
            path: path.to_path_buf(),
            why,
        };
        // Check the header first so that a model file or a future version gets a clear
        // message instead of a complaint about its first unknown field.
        let value: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| fmt(format!("not JSON: {e}; fix the syntax at that position")))?;
        match value.get("format").and_then(|f| f.as_str()) {
            Some(EDITS_FORMAT) => {}
            other => {
                return Err(fmt(format!(
                    "`format` is {other:?}, expected \"{EDITS_FORMAT}\"; is this an edit list?"
                )))
            }
        }
        match value.get("version").and_then(|v| v.as_u64()) {
            Some(v) if v == u64::from(EDITS_VERSION) => {}
            other => {
                return Err(fmt(format!(
                    "`version` is {other:?}; this build reads version {EDITS_VERSION}"
                )))
            }
        }
        if let Some(edits) = value.get("edits").and_then(|e| e.as_array()) {
            for (i, e) in edits.iter().enumerate() {
                serde_json::from_value::<Edit>(e.clone())
                    .map_err(|err| fmt(format!("edits[{i}]: {err}")))?;
            }
        }
        serde_json::from_value(value).map_err(|e| fmt(e.to_string()))
    }

    /// Reads an edit list file.
    ///
    /// # Errors
    /// [`EditError::Io`] or as [`EditList::from_json`].
    pub fn load(path: &Path) -> Result<Self, EditError> {
        let text = std::fs::read_to_string(path).map_err(|source| EditError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_json(&text, path)
    }

    /// Pretty JSON of this list.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("an edit list always serializes") + "\n"
    }

    /// Writes the list atomically (complete or absent, never partial).
    ///
    /// # Errors
    /// [`EditError::Io`].
    pub fn save(&self, path: &Path) -> Result<(), EditError> {
        write_atomic(path, self.to_json().as_bytes()).map_err(|source| EditError::Io {
            path: path.to_path_buf(),
            source,
        })
    }
}

/// Applies every edit in order. Returns the final model and one undo record per edit (in the
/// same order; undo them from last to first, e.g. with [`undo`]).
///
/// # Errors
/// [`EditError::Edit`] for the first edit that fails, naming its index, op and field; no
/// partial result.
pub fn apply(model: &Model, list: &EditList) -> Result<(Model, Vec<Undo>), EditError> {
    let mut m = super::with_names(model);
    let mut undos = Vec::with_capacity(list.edits.len());
    for (index, edit) in list.edits.iter().enumerate() {
        let (next, u) = edit.apply(&m).map_err(|source| EditError::Edit {
            index,
            op: edit.op(),
            source,
        })?;
        m = next;
        undos.push(u);
    }
    Ok((m, undos))
}

/// Undoes `undos` (as returned by [`apply`]) from last to first.
///
/// # Errors
/// [`EditError::Undo`] when a record does not fit the model.
pub fn undo(model: &Model, undos: &[Undo]) -> Result<Model, EditError> {
    let mut m = model.clone();
    for (index, u) in undos.iter().enumerate().rev() {
        m = ops::undo(&m, u).map_err(|source| EditError::Undo { index, source })?;
    }
    Ok(m)
}
