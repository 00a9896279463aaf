//! Scripted input (`voxmix view --script EVENTS.json`): timed mouse and keyboard events that
//! the window replays as if they came from the user, for tests and demos.
//!
//! ```json
//! {"format": "voxmix-script", "version": 1, "events": [
//!   {"kind": "move", "at_ms": 0, "target": "etf:c0:centre"},
//!   {"kind": "press", "at_ms": 100, "button": "left"},
//!   {"kind": "move", "at_ms": 200, "target": "etf:c0:centre", "offset": [40, -10]},
//!   {"kind": "release", "at_ms": 300, "button": "left"},
//!   {"kind": "modifiers", "at_ms": 350, "ctrl": true},
//!   {"kind": "key", "at_ms": 400, "key": "S", "ctrl": true},
//!   {"kind": "wheel", "at_ms": 500, "delta": [0, 1]},
//!   {"kind": "move", "at_ms": 600, "pos": [640, 400]},
//!   {"kind": "text", "at_ms": 700, "text": "session.json"}
//! ]}
//! ```
//!
//! Times are milliseconds from the first frame that shows a refined image. Positions are window
//! pixels (`pos`) or a named target plus an optional pixel `offset`, resolved when the event
//! fires: `etf:N:P` with N a component index or name and P one of `centre`, `major`, `minor`,
//! `rotate` (the handles of [`geometry`](super::geometry)); `view` (the 3D view's centre);
//! `histogram` (the histogram's centre). A target is resolved against the model as it is when
//! the event fires, so a release at `etf:c0:centre` after a move lands where the ETF went.
//! `modifiers` sets the held modifier keys for the following pointer events (Ctrl+drag);
//! `key` presses and releases one key (egui's key names: `S`, `Z`, `Delete`, `ArrowLeft`, …).

use std::path::Path;

use serde::Deserialize;

use super::geometry::{handles, HistFrame};
use crate::explore::find_component;
use crate::gmm::model::Model;

/// Format tag of a script.
pub const SCRIPT_FORMAT: &str = "voxmix-script";

/// A mouse button.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Button {
    /// Left.
    Left,
    /// Middle.
    Middle,
    /// Right.
    Right,
}

/// Where a pointer event happens.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Position {
    /// Window pixels.
    #[serde(default)]
    pub pos: Option<[f64; 2]>,
    /// A named target (module docs).
    #[serde(default)]
    pub target: Option<String>,
    /// Pixels added to the target.
    #[serde(default)]
    pub offset: Option<[f64; 2]>,
}

/// One scripted event.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Event {
    /// Pointer moves to a position.
    Move {
        /// Time in ms.
        at_ms: u64,
        /// Window pixels.
        #[serde(default)]
        pos: Option<[f64; 2]>,
        /// A named target.
        #[serde(default)]
        target: Option<String>,
        /// Pixels added to the target.
        #[serde(default)]
        offset: Option<[f64; 2]>,
    },
    /// A button goes down at the pointer.
    Press {
        /// Time in ms.
        at_ms: u64,
        /// Which button.
        button: Button,
    },
    /// A button goes up at the pointer.
    Release {
        /// Time in ms.
        at_ms: u64,
        /// Which button.
        button: Button,
    },
    /// Wheel notches (x, y; positive y zooms in).
    Wheel {
        /// Time in ms.
        at_ms: u64,
        /// Notches.
        delta: [f64; 2],
    },
    /// Held modifiers from now on.
    Modifiers {
        /// Time in ms.
        at_ms: u64,
        /// Ctrl held.
        #[serde(default)]
        ctrl: bool,
        /// Shift held.
        #[serde(default)]
        shift: bool,
        /// Alt held.
        #[serde(default)]
        alt: bool,
    },
    /// One key pressed and released.
    Key {
        /// Time in ms.
        at_ms: u64,
        /// egui key name.
        key: String,
        /// With Ctrl.
        #[serde(default)]
        ctrl: bool,
        /// With Shift.
        #[serde(default)]
        shift: bool,
        /// With Alt.
        #[serde(default)]
        alt: bool,
    },
    /// Text typed into the focused field (e.g. a path into the open dialog).
    Text {
        /// Time in ms.
        at_ms: u64,
        /// The text.
        text: String,
    },
}

impl Event {
    /// When the event fires (ms after the start).
    pub fn at_ms(&self) -> u64 {
        match self {
            Event::Move { at_ms, .. }
            | Event::Press { at_ms, .. }
            | Event::Release { at_ms, .. }
            | Event::Wheel { at_ms, .. }
            | Event::Modifiers { at_ms, .. }
            | Event::Key { at_ms, .. }
            | Event::Text { at_ms, .. } => *at_ms,
        }
    }
}

/// A script file.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Script {
    /// Always [`SCRIPT_FORMAT`].
    pub format: String,
    /// Always 1.
    pub version: u32,
    /// Events in time order.
    pub events: Vec<Event>,
}

impl Script {
    /// Parses and checks a script: format, version, times non-decreasing, each move with
    /// either `pos` or `target`, targets well formed, key names known.
    ///
    /// # Errors
    /// One line naming the file, the event and what to do.
    pub fn from_json(text: &str, path: &Path) -> Result<Self, String> {
        let p = path.display();
        let s: Script =
            serde_json::from_str(text).map_err(|e| format!("script {p}: {e}; fix that field"))?;
        if s.format != SCRIPT_FORMAT || s.version != 1 {
            return Err(format!(
                "script {p}: `format`/`version` are {:?}/{}, expected \"{SCRIPT_FORMAT}\"/1",
                s.format, s.version
            ));
        }
        let mut last = 0;
        for (i, e) in s.events.iter().enumerate() {
            if e.at_ms() < last {
                return Err(format!(
                    "script {p}: events[{i}].at_ms {} is before the previous event's {last}; \
                     sort the events by time",
                    e.at_ms()
                ));
            }
            last = e.at_ms();
            match e {
                Event::Move {
                    pos: None,
                    target: None,
                    ..
                } => {
                    return Err(format!(
                        "script {p}: events[{i}] (move) needs `pos` or `target`"
                    ))
                }
                Event::Move {
                    pos: Some(_),
                    target: Some(_),
                    ..
                } => {
                    return Err(format!(
                        "script {p}: events[{i}] (move) has both `pos` and `target`; keep one"
                    ))
                }
                Event::Move {
                    target: Some(t), ..
                } => {
                    Target::parse(t).map_err(|why| format!("script {p}: events[{i}]: {why}"))?;
                }
                Event::Key { key, .. } if egui::Key::from_name(key).is_none() => {
                    return Err(format!(
                        "script {p}: events[{i}]: unknown key {key:?}; use egui key names \
                         such as S, Z, Delete, ArrowLeft, F1"
                    ))
                }
                _ => {}
            }
        }
        Ok(s)
    }

    /// Reads a script file.
    ///
    /// # Errors
    /// As [`Script::from_json`].
    pub fn load(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("script {}: cannot read: {e}", path.display()))?;
        Self::from_json(&text, path)
    }
}

/// Which handle of an ETF a target names.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EtfPoint {
    /// The mean.
    Centre,
    /// The first major-axis handle.
    Major,
    /// The first minor-axis handle.
    Minor,
    /// The rotation handle.
    Rotate,
}

/// A named place in the window.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Target {
    /// A point of an ETF: component index or name, and which point.
    Etf(String, EtfPoint),
    /// The 3D view's centre.
    View,
    /// The histogram's centre.
    Histogram,
}

impl Target {
    /// Parses `etf:N:P`, `view` or `histogram`.
    ///
    /// # Errors
    /// What is malformed.
    pub fn parse(s: &str) -> Result<Self, String> {
        match s.split(':').collect::<Vec<_>>().as_slice() {
            ["view"] => Ok(Target::View),
            ["histogram"] => Ok(Target::Histogram),
            ["etf", n, p] if !n.is_empty() => {
                let point = match *p {
                    "centre" | "center" => EtfPoint::Centre,
                    "major" => EtfPoint::Major,
                    "minor" => EtfPoint::Minor,
                    "rotate" => EtfPoint::Rotate,
                    other => {
                        return Err(format!(
                            "target {s:?}: unknown point {other:?}; use centre, major, minor or rotate"
                        ))
                    }
                };
                Ok(Target::Etf(n.to_string(), point))
            }
            _ => Err(format!(
                "target {s:?}: expected etf:INDEX_OR_NAME:centre|major|minor|rotate, view or histogram"
            )),
        }
    }
}

/// Rectangles of the window's panels at the time an event fires.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Layout {
    /// The histogram's unit square.
    pub histogram: HistFrame,
    /// The 3D view: min corner and size in pixels.
    pub view: ([f64; 2], [f64; 2]),
}

/// The window pixel of `target` plus `offset`.
///
/// # Errors
/// An unknown component or one without an ellipse.
pub fn resolve(
    target: &Target,
    offset: Option<[f64; 2]>,
    layout: &Layout,
    model: &Model,
) -> Result<[f64; 2], String> {
    let p = match target {
        Target::View => {
            let (m, s) = layout.view;
            [m[0] + 0.5 * s[0], m[1] + 0.5 * s[1]]
        }
        Target::Histogram => layout.histogram.to_screen([0.5, 0.5]),
        Target::Etf(n, point) => {
            let index = n
                .parse::<usize>()
                .ok()
                .filter(|&i| i < model.components.len())
                .or_else(|| find_component(model, n))
                .ok_or_else(|| format!("target etf:{n}: no such component"))?;
            let h = handles(&layout.histogram, &model.components[index])
                .ok_or_else(|| format!("target etf:{n}: the component has no ellipse"))?;
            match point {
                EtfPoint::Centre => h.centre,
                EtfPoint::Major => h.major[0],
                EtfPoint::Minor => h.minor[0],
                EtfPoint::Rotate => h.rotate,
            }
        }
    };
    let o = offset.unwrap_or([0.0, 0.0]);
    Ok([p[0] + o[0], p[1] + o[1]])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::view::geometry::tests::{comp, model};

    const DRAG: &str = r#"{"format": "voxmix-script", "version": 1, "events": [
      {"kind": "move", "at_ms": 0, "target": "etf:c1:centre"},
      {"kind": "press", "at_ms": 10, "button": "left"},
      {"kind": "move", "at_ms": 20, "target": "etf:1:centre", "offset": [30, -5]},
      {"kind": "release", "at_ms": 30, "button": "left"},
      {"kind": "key", "at_ms": 40, "key": "S", "ctrl": true},
      {"kind": "modifiers", "at_ms": 40, "ctrl": true},
      {"kind": "wheel", "at_ms": 50, "delta": [0, -2]},
      {"kind": "move", "at_ms": 60, "pos": [1, 2]}
    ]}"#;

    #[test]
    fn parses_and_resolves_targets() {
        let s = Script::from_json(DRAG, Path::new("d.json")).expect("valid");
        assert_eq!(s.events.len(), 8);
        let layout = Layout {
            histogram: HistFrame {
                min: [10.0, 20.0],
                size: [100.0, 50.0],
            },
            view: ([200.0, 0.0], [300.0, 100.0]),
        };
        let m = model(vec![
            comp("c0", [0.2, 0.2], [0.05, 0.02], 0.0),
            comp("c1", [0.5, 0.6], [0.05, 0.02], 0.0),
        ]);
        let by_name = resolve(
            &Target::parse("etf:c1:centre").expect("ok"),
            None,
            &layout,
            &m,
        )
        .expect("found");
        assert_eq!(by_name, [60.0, 40.0]);
        let by_index = resolve(
            &Target::parse("etf:1:centre").expect("ok"),
            Some([30.0, -5.0]),
            &layout,
            &m,
        )
        .expect("found");
        assert_eq!(by_index, [90.0, 35.0]);
        let major = resolve(
            &Target::parse("etf:c1:major").expect("ok"),
            None,
            &layout,
            &m,
        )
        .expect("found");
        assert!((major[0] - 70.0).abs() < 1e-9 && (major[1] - 40.0).abs() < 1e-9);
        assert_eq!(
            resolve(&Target::View, None, &layout, &m).expect("view"),
            [350.0, 50.0]
        );
        assert!(resolve(
            &Target::parse("etf:zz:centre").expect("ok"),
            None,
            &layout,
            &m
        )
        .is_err());
    }

    #[test]
    fn bad_scripts_are_named() {
        let p = Path::new("d.json");
        let e = Script::from_json(&DRAG.replace("\"at_ms\": 60", "\"at_ms\": 5"), p)
            .expect_err("unsorted");
        assert!(e.contains("events[7]") && e.contains("sort"), "{e}");
        let e = Script::from_json(&DRAG.replace("etf:1:centre", "etf:1:middle"), p)
            .expect_err("bad target");
        assert!(e.contains("middle"), "{e}");
        let e = Script::from_json(&DRAG.replace("\"S\"", "\"Sx\""), p).expect_err("bad key");
        assert!(e.contains("Sx"), "{e}");
        let e = Script::from_json(&DRAG.replace("\"pos\": [1, 2]", "\"posx\": [1, 2]"), p)
            .expect_err("unknown field");
        assert!(e.contains("d.json"), "{e}");
        assert!(Script::from_json(&DRAG.replace("voxmix-script", "x"), p).is_err());
    }
}
