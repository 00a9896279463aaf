//! The explorer over a time series (`voxmix view --series GLOB --models DIR`): a time
//! slider and a player over the steps, each step with its own suggestive model, and the
//! user's edits carried to every step by the propagation of docs/series.md#propagation
//! (coherent by default, direct as an option, forward and backward).
//!
//! How it works: the document ([`History`]) is always the shown step's. Changing the step
//! from s to t propagates the document's model from s to t and starts a new history there
//! ([`History::step`] = t). If the document at s has edits, the change is one more undo step
//! ([`Refits`]: undo goes back to s with its edits, and the slider follows); if it has none,
//! it is replaced without an undo entry and remembers the edited model it came from
//! ([`History::origin`]), so that any further step change propagates from that model again
//! instead of chaining propagations. An unedited suggestive model goes to the next step's
//! suggestive model exactly. The window loop loads the new step's feature image and
//! histogram when [`SeriesView::requested`] is set and then calls [`Explorer::enter_step`]
//! (or [`Explorer::show_step`] after an undo that crossed steps).

#[cfg(test)]
use std::path::Path;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use super::Explorer;
use crate::explore::propagate::{propagate_edits, Transfer};
use crate::explore::with_names;
use crate::features::Histogram2D;
use crate::gmm::model::Model;
use crate::view::history::History;

/// A step change the window loop is to carry out (load the step's data first).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StepRequest {
    /// Position in [`SeriesView::steps`].
    pub position: usize,
    /// Propagate the document to the step ([`Explorer::enter_step`]); false: the document
    /// already is that step's (undo or redo crossed steps, a session opened there).
    pub propagate: bool,
}

/// A time series in the explorer (module docs).
#[derive(Clone, Debug)]
pub struct SeriesView {
    /// The series' step numbers, one per model.
    pub steps: Vec<usize>,
    /// The suggestive (fitted) model of each step.
    pub suggestive: Vec<Model>,
    /// The models folder (`voxmix series fit` output), stored in sessions.
    pub models_dir: PathBuf,
    /// The position shown: its volume, histogram and document.
    pub current: usize,
    /// How edits travel between steps.
    pub transfer: Transfer,
    /// The player runs: the step advances every 1/[`SeriesView::rate`] s once the last one
    /// is shown.
    pub playing: bool,
    /// Steps per second while playing.
    pub rate: f64,
    /// When the player last advanced.
    pub last_advance: Option<Instant>,
    /// A step change for the window loop.
    pub requested: Option<StepRequest>,
}

/// Default player rate, steps per second.
pub const DEFAULT_RATE: f64 = 4.0;

impl SeriesView {
    /// A series view at position 0, coherent propagation, not playing.
    pub fn new(steps: Vec<usize>, suggestive: Vec<Model>, models_dir: PathBuf) -> Self {
        Self {
            steps,
            suggestive,
            models_dir,
            current: 0,
            transfer: Transfer::Coherent,
            playing: false,
            rate: DEFAULT_RATE,
            last_advance: None,
            requested: None,
        }
    }

    /// Number of steps.
    pub fn len(&self) -> usize {
        self.steps.len()
    }

    /// True without steps.
    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// The position of series step `step`, if it has a model.
    pub fn position_of(&self, step: usize) -> Option<usize> {
        self.steps.iter().position(|&s| s == step)
    }
}

impl Explorer {
    /// Asks the window loop for the step at `position` (clamped), propagating the document.
    pub fn request_step(&mut self, position: usize) {
        let Some(sv) = self.series.as_mut() else {
            return;
        };
        if sv.is_empty() {
            return;
        }
        let position = position.min(sv.len() - 1);
        if position != sv.current || sv.requested.is_some() {
            sv.requested = Some(StepRequest {
                position,
                propagate: true,
            });
        }
    }

    /// The document's model propagated to `to`, and the origin the new history records:
    /// from the history's origin while it has no edits, else from the document itself; an
    /// unedited suggestive model gives the suggestive model of `to` exactly.
    fn propagated_to(
        &self,
        sv: &SeriesView,
        to: usize,
    ) -> Result<(Model, Option<(usize, Model)>), String> {
        let (from, src) = match (&self.history.origin, self.history.is_empty()) {
            (Some(o), true) => o.clone(),
            _ => (self.history.step, self.history.model().clone()),
        };
        if from >= sv.len() {
            return Err(format!("step position {from} is not in the series"));
        }
        if src == with_names(&sv.suggestive[from]) {
            return Ok((sv.suggestive[to].clone(), None));
        }
        if to == from {
            return Ok((src, None));
        }
        let all = propagate_edits(&sv.suggestive, from, &src, sv.transfer)
            .map_err(|e| format!("propagating the edits to step {}: {e}", sv.steps[to]))?;
        Ok((all[to].clone(), Some((from, src))))
    }

    /// Shows the step at `position` with its histogram `hist`, the document propagated there
    /// (module docs: an undo step if the document had edits).
    pub fn enter_step(&mut self, position: usize, hist: Histogram2D) {
        let Some(sv) = self.series.take() else {
            return;
        };
        let result = if position >= sv.len() {
            Err(format!("step position {position} is not in the series"))
        } else if position == self.history.step {
            Ok(None)
        } else {
            self.propagated_to(&sv, position).map(Some)
        };
        self.series = Some(sv);
        match result {
            Ok(Some((model, origin))) => {
                if self.history.is_empty() {
                    self.refits.replace_unrecorded(&mut self.history, &model);
                } else {
                    self.refits.replace(&mut self.history, &model);
                }
                self.history.step = position;
                self.history.origin = origin;
                self.show_step(position, hist);
            }
            Ok(None) => self.show_step(position, hist),
            Err(e) => {
                self.message = Some(e);
                if let Some(sv) = self.series.as_mut() {
                    sv.playing = false;
                }
            }
        }
    }

    /// Shows the step at `position` with its histogram, the document unchanged (it is that
    /// step's already).
    pub fn show_step(&mut self, position: usize, hist: Histogram2D) {
        let Some(sv) = self.series.as_mut() else {
            return;
        };
        sv.current = position.min(sv.len().saturating_sub(1));
        let label = format!("step t = {}", sv.steps[sv.current]);
        self.hist = hist;
        self.hist_texture = None;
        self.hist_grey_texture = None;
        self.clear_visibility();
        self.highlighted = None;
        self.hover_since = None;
        self.clamp_selection();
        self.status.work = label;
    }

    /// Sets how edits travel; a shown step whose document was propagated and not edited is
    /// propagated again with the new rule.
    pub fn set_transfer(&mut self, transfer: Transfer) {
        let Some(sv) = self.series.as_mut() else {
            return;
        };
        if sv.transfer == transfer {
            return;
        }
        sv.transfer = transfer;
        if !(self.history.is_empty() && self.history.origin.is_some()) {
            return;
        }
        let Some(sv) = self.series.take() else {
            return;
        };
        let step = self.history.step;
        let result = self.propagated_to(&sv, step);
        self.series = Some(sv);
        match result {
            Ok((model, origin)) => {
                self.history = History::new(&model);
                self.history.step = step;
                self.history.origin = origin;
            }
            Err(e) => self.message = Some(e),
        }
    }

    /// After undo or redo restored a history of another step: ask for that step's data.
    pub(super) fn follow_history_step(&mut self) {
        let step = self.history.step;
        if let Some(sv) = self.series.as_mut() {
            if step != sv.current {
                sv.requested = Some(StepRequest {
                    position: step,
                    propagate: false,
                });
            }
        }
    }

    /// Time until the player's next step (`None` when not playing).
    pub fn player_wait(&self, now: Instant) -> Option<Duration> {
        let sv = self.series.as_ref()?;
        if !sv.playing || sv.len() < 2 {
            return None;
        }
        let period = Duration::from_secs_f64(1.0 / sv.rate.max(0.1));
        Some(match sv.last_advance {
            Some(t) => (t + period).saturating_duration_since(now),
            None => Duration::ZERO,
        })
    }

    /// Advances the player when it is due, the last step has been loaded and no gesture is
    /// live (a drag keeps its step); wraps around at the end.
    pub fn advance_player(&mut self, now: Instant) {
        if self.player_wait(now) != Some(Duration::ZERO) || self.gesture.is_some() {
            return;
        }
        let Some(sv) = self.series.as_mut() else {
            return;
        };
        if sv.requested.is_some() {
            return;
        }
        let next = (sv.current + 1) % sv.len();
        sv.last_advance = Some(now);
        self.request_step(next);
    }

    /// The time panel: play/pause, previous/next, the slider, the step and the transfer rule.
    pub(super) fn time_panel(&mut self, ui: &mut egui::Ui) {
        let Some(sv) = self.series.as_ref() else {
            return;
        };
        let n = sv.len();
        let shown = sv.requested.map_or(sv.current, |r| r.position);
        let mut pos = shown;
        let mut playing = sv.playing;
        let mut transfer = sv.transfer;
        let label = format!(
            "t = {} ({}/{n}){}",
            sv.steps[pos.min(n - 1)],
            pos + 1,
            if sv.requested.is_some() {
                ", loading"
            } else {
                ""
            }
        );
        ui.horizontal(|ui| {
            if ui
                .button(if playing { "Pause" } else { "Play" })
                .on_hover_text("Space")
                .clicked()
            {
                playing = !playing;
            }
            if ui.button("◀").on_hover_text(", (comma)").clicked() {
                pos = pos.saturating_sub(1);
            }
            if ui.button("▶").on_hover_text(". (period)").clicked() {
                pos = (pos + 1).min(n - 1);
            }
            ui.add(
                egui::Slider::new(&mut pos, 0..=n.saturating_sub(1))
                    .show_value(false)
                    .text("step"),
            );
            ui.label(label);
            ui.separator();
            ui.label("edits travel");
            ui.selectable_value(&mut transfer, Transfer::Coherent, "coherent")
                .on_hover_text("each edit follows its component's change of shape (eqs. 15–17)");
            ui.selectable_value(&mut transfer, Transfer::Direct, "direct")
                .on_hover_text("covariance copied, mean offset kept");
        });
        if let Some(sv) = self.series.as_mut() {
            if playing != sv.playing {
                sv.playing = playing;
                sv.last_advance = None;
            }
        }
        self.set_transfer(transfer);
        if pos != shown {
            self.request_step(pos);
        }
    }

    /// Time-series keys: , and . previous and next step, Space play/pause.
    pub(super) fn series_keys(&mut self, ui: &egui::Ui) {
        let Some(sv) = self.series.as_ref() else {
            return;
        };
        let shown = sv.requested.map_or(sv.current, |r| r.position);
        let pressed = |k| ui.input(|i| i.key_pressed(k));
        if pressed(egui::Key::Comma) {
            self.request_step(shown.saturating_sub(1));
        }
        if pressed(egui::Key::Period) {
            self.request_step(shown + 1);
        }
        if pressed(egui::Key::Space) {
            if let Some(sv) = self.series.as_mut() {
                sv.playing = !sv.playing;
                sv.last_advance = None;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::explore::edits::Edit;
    use crate::features::Normalization;
    use crate::view::geometry::tests::{comp, model};

    /// Four steps whose two components drift and widen.
    fn suggestive() -> Vec<Model> {
        (0..4)
            .map(|t| {
                let f = t as f64;
                model(vec![
                    comp(
                        "c0",
                        [0.2 + 0.05 * f, 0.1],
                        [0.05 + 0.01 * f, 0.02],
                        0.1 * f,
                    ),
                    comp(
                        "c1",
                        [0.7 - 0.03 * f, 0.3 + 0.02 * f],
                        [0.08, 0.03 + 0.005 * f],
                        0.3,
                    ),
                ])
            })
            .collect()
    }

    fn hist() -> Histogram2D {
        Histogram2D::new([8, 8])
    }

    fn series_explorer() -> Explorer {
        let s = suggestive();
        let mut e = Explorer::new(
            &s[0],
            hist(),
            Normalization {
                vmin: 0.0,
                vmax: 1.0,
                gmax: 1.0,
                y_range: None,
            },
            PathBuf::from("steps_*.nrrd"),
            [1.0; 3],
        );
        e.series = Some(SeriesView::new(
            vec![0, 1, 2, 3],
            s,
            PathBuf::from("models"),
        ));
        e
    }

    /// Requests `pos` and carries it out as the window loop does.
    fn go(e: &mut Explorer, pos: usize) {
        e.request_step(pos);
        let r = e
            .series
            .as_mut()
            .and_then(|s| s.requested.take())
            .expect("requested");
        assert_eq!(r.position, pos);
        if r.propagate {
            e.enter_step(pos, hist());
        } else {
            e.show_step(pos, hist());
        }
    }

    fn translate(e: &mut Explorer) {
        e.apply(Edit::Translate {
            component: "c1".into(),
            delta: [0.05, -0.02],
        });
    }

    #[test]
    fn unedited_steps_show_their_suggestive_models_without_undo_entries() {
        let mut e = series_explorer();
        let s = suggestive();
        for pos in [2, 3, 1, 0] {
            go(&mut e, pos);
            assert_eq!(*e.history.model(), with_names(&s[pos]));
            assert_eq!(e.history.step, pos);
            assert_eq!(e.series.as_ref().map(|s| s.current), Some(pos));
        }
        assert!(!e.can_undo(), "browsing unedited steps records nothing");
    }

    #[test]
    fn edits_propagate_from_the_edited_step_and_undo_returns_there() {
        let mut e = series_explorer();
        let s = suggestive();
        translate(&mut e);
        let edited = e.history.model().clone();
        let want = propagate_edits(&s, 0, &edited, Transfer::Coherent).expect("propagate");
        go(&mut e, 2);
        assert_eq!(*e.history.model(), want[2]);
        // A further step propagates from step 0's edit again, not from step 2's model.
        go(&mut e, 3);
        assert_eq!(*e.history.model(), want[3]);
        go(&mut e, 0);
        assert_eq!(
            *e.history.model(),
            edited,
            "back at the edited step: the edit itself"
        );
        go(&mut e, 1);
        assert_eq!(*e.history.model(), want[1], "backward propagation");
        // Undo crosses back to step 0's history (one undo entry for the whole browse) and asks
        // for step 0's data; the next undo removes the edit.
        assert!(e.can_undo());
        e.undo();
        let r = e
            .series
            .as_mut()
            .and_then(|s| s.requested.take())
            .expect("follow");
        assert_eq!((r.position, r.propagate), (0, false));
        e.show_step(0, hist());
        assert_eq!(*e.history.model(), edited);
        e.undo();
        assert_eq!(*e.history.model(), with_names(&s[0]));
        assert!(!e.can_undo());
        // Redo brings back the edit, then the step change.
        e.redo();
        assert_eq!(*e.history.model(), edited);
        e.redo();
        let r = e
            .series
            .as_mut()
            .and_then(|s| s.requested.take())
            .expect("follow");
        assert_eq!(r.position, 1);
        assert_eq!(*e.history.model(), want[1]);
    }

    #[test]
    fn an_edit_on_another_step_becomes_the_source_and_direct_transfer_applies() {
        let mut e = series_explorer();
        let s = suggestive();
        translate(&mut e);
        go(&mut e, 2);
        e.apply(Edit::SetOpacity {
            component: "c0".into(),
            opacity: 0.25,
        });
        let at2 = e.history.model().clone();
        go(&mut e, 1);
        let want = propagate_edits(&s, 2, &at2, Transfer::Coherent).expect("propagate");
        assert_eq!(*e.history.model(), want[1]);
        assert_eq!(e.history.model().components[0].opacity, 0.25);
        // Switching the rule re-propagates the unedited shown step.
        e.set_transfer(Transfer::Direct);
        let direct = propagate_edits(&s, 2, &at2, Transfer::Direct).expect("propagate");
        assert_eq!(*e.history.model(), direct[1]);
        assert_ne!(direct[1], want[1], "the two rules differ on this series");
    }

    #[test]
    fn the_player_steps_at_its_rate_and_wraps() {
        let mut e = series_explorer();
        let t0 = Instant::now();
        assert_eq!(e.player_wait(t0), None, "not playing");
        if let Some(sv) = e.series.as_mut() {
            sv.playing = true;
            sv.current = 3;
        }
        e.history.step = 3;
        e.advance_player(t0);
        let r = e
            .series
            .as_ref()
            .and_then(|s| s.requested)
            .expect("advanced");
        assert_eq!(r.position, 0, "wraps at the end");
        e.series.as_mut().expect("series").requested = None;
        let wait = e.player_wait(t0).expect("playing");
        assert!(wait > Duration::from_millis(200), "{wait:?}");
        e.advance_player(t0 + Duration::from_millis(100));
        assert!(
            e.series.as_ref().and_then(|s| s.requested).is_none(),
            "not due yet"
        );
    }

    #[test]
    fn a_series_session_records_and_restores_its_step() {
        let mut e = series_explorer();
        translate(&mut e);
        go(&mut e, 2);
        e.set_transfer(Transfer::Direct);
        let s = e.session();
        assert_eq!(s.step, Some(2));
        let ss = s.series.clone().expect("series block");
        assert_eq!(ss.transfer, Transfer::Direct);
        assert_eq!(ss.steps, vec![0, 1, 2, 3]);
        let back = crate::view::session::Session::from_json(&s.to_json(), Path::new("s.json"))
            .expect("round trip");
        assert_eq!(back, s);
        let mut f = series_explorer();
        f.restore(&back).expect("restore");
        assert_eq!(f.history.step, 2);
        assert_eq!(*f.history.model(), *e.history.model());
        assert_eq!(
            f.series.as_ref().map(|s| s.transfer),
            Some(Transfer::Direct)
        );
        let r = f
            .series
            .as_ref()
            .and_then(|s| s.requested)
            .expect("loads step 2");
        assert_eq!((r.position, r.propagate), (2, false));
    }
}
