//! The document's edit history: the model as fitted, the edits applied since, exact undo and
//! redo.
//!
//! Invariant: [`History::model`] is always `edits::apply(base, edits())` bit for bit, because
//! every edit goes through the edit API and undo restores the stored previous state
//! ([`crate::explore::ops::undo`]); a new edit clears the redo stack.

use crate::explore::edits::{self, Edit, EditError, EditList};
use crate::explore::ops::{self, OpError, Undo};
use crate::explore::with_names;
use crate::gmm::model::Model;

/// Edits since the fit with undo and redo (module docs).
#[derive(Clone, Debug)]
pub struct History {
    base: Model,
    model: Model,
    done: Vec<(Edit, Undo)>,
    undone: Vec<Edit>,
    /// Time series: the step (position in the series' models) whose document this is.
    pub step: usize,
    /// Time series: the edited model (step, model) this history's base was propagated from,
    /// while it has no edits of its own (a further step change propagates from there again
    /// instead of chaining propagations).
    pub origin: Option<(usize, Model)>,
}

impl History {
    /// A history starting at `base` (names written out) with no edits.
    pub fn new(base: &Model) -> Self {
        let base = with_names(base);
        Self {
            model: base.clone(),
            base,
            done: Vec::new(),
            undone: Vec::new(),
            step: 0,
            origin: None,
        }
    }

    /// A history of `list` applied to `base` (all undoable).
    ///
    /// # Errors
    /// The first edit that does not apply.
    pub fn from_edits(base: &Model, list: &EditList) -> Result<Self, EditError> {
        let mut h = Self::new(base);
        let (model, undos) = edits::apply(&h.base, list)?;
        h.model = model;
        h.done = list.edits.iter().cloned().zip(undos).collect();
        Ok(h)
    }

    /// The model as fitted (names written out).
    pub fn base(&self) -> &Model {
        &self.base
    }

    /// The current model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// The edits applied since the fit, in order.
    pub fn edits(&self) -> EditList {
        EditList::new(self.done.iter().map(|(e, _)| e.clone()).collect())
    }

    /// Number of edits applied.
    pub fn len(&self) -> usize {
        self.done.len()
    }

    /// Whether no edit has been applied.
    pub fn is_empty(&self) -> bool {
        self.done.is_empty()
    }

    /// Whether there is an edit to undo.
    pub fn can_undo(&self) -> bool {
        !self.done.is_empty()
    }

    /// Whether there is an edit to redo.
    pub fn can_redo(&self) -> bool {
        !self.undone.is_empty()
    }

    /// Applies `edit`; on success the redo stack is cleared.
    ///
    /// # Errors
    /// The operation's error; the history is unchanged.
    pub fn apply(&mut self, edit: Edit) -> Result<(), OpError> {
        let (model, undo) = edit.apply(&self.model)?;
        self.model = model;
        self.done.push((edit, undo));
        self.undone.clear();
        Ok(())
    }

    /// Undoes the last edit; false when there is none.
    ///
    /// # Errors
    /// An undo record that does not fit (not expected: records come from this history).
    pub fn undo(&mut self) -> Result<bool, OpError> {
        let Some((edit, undo)) = self.done.pop() else {
            return Ok(false);
        };
        match ops::undo(&self.model, &undo) {
            Ok(m) => {
                self.model = m;
                self.undone.push(edit);
                Ok(true)
            }
            Err(e) => {
                self.done.push((edit, undo));
                Err(e)
            }
        }
    }

    /// Redoes the last undone edit; false when there is none.
    ///
    /// # Errors
    /// The operation's error (not expected: it applied before).
    pub fn redo(&mut self) -> Result<bool, OpError> {
        let Some(edit) = self.undone.pop() else {
            return Ok(false);
        };
        match edit.apply(&self.model) {
            Ok((model, undo)) => {
                self.model = model;
                self.done.push((edit, undo));
                Ok(true)
            }
            Err(e) => {
                self.undone.push(edit);
                Err(e)
            }
        }
    }
}

/// The histories that fits from the window replaced, so that undo and redo cross a refit:
/// a refit is one more step of the document's history, undone by restoring the history it
/// replaced (its model and its edits exactly as they were).
#[derive(Clone, Debug, Default)]
pub struct Refits {
    before: Vec<History>,
    undone: Vec<History>,
}

impl Refits {
    /// Replaces `current` by a new history starting at `fitted`, keeping the old one for undo;
    /// the old one's undone edits and every undone refit are forgotten (a new step clears redo).
    pub fn replace(&mut self, current: &mut History, fitted: &Model) {
        let mut old = std::mem::replace(current, History::new(fitted));
        old.undone.clear();
        self.before.push(old);
        self.undone.clear();
    }

    /// Whether an undo would restore a history a refit replaced (`current` has no edit left).
    pub fn can_undo(&self, current: &History) -> bool {
        !current.can_undo() && !self.before.is_empty()
    }

    /// Whether a redo would bring back an undone refit (`current` has no edit to redo).
    pub fn can_redo(&self, current: &History) -> bool {
        !current.can_redo() && !self.undone.is_empty()
    }

    /// Undoes the last refit when `current` has no edit left; false otherwise.
    pub fn undo(&mut self, current: &mut History) -> bool {
        if !self.can_undo(current) {
            return false;
        }
        let Some(prev) = self.before.pop() else {
            return false;
        };
        self.undone.push(std::mem::replace(current, prev));
        true
    }

    /// Redoes the last undone refit when `current` has no edit to redo; false otherwise.
    pub fn redo(&mut self, current: &mut History) -> bool {
        if !self.can_redo(current) {
            return false;
        }
        let Some(next) = self.undone.pop() else {
            return false;
        };
        self.before.push(std::mem::replace(current, next));
        true
    }

    /// Replaces `current` by a new history starting at `base` without keeping the old one
    /// (a time-series step change from a history without edits: the old one is a function of
    /// what it was propagated from).
    pub fn replace_unrecorded(&mut self, current: &mut History, base: &Model) {
        *current = History::new(base);
        self.undone.clear();
    }

    /// Forgets the undone refits (after a new edit).
    pub fn forget_redo(&mut self) {
        self.undone.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::view::drag::{drag_edit, duplicate_edit, insert_edit};
    use crate::view::geometry::tests::{comp, model};
    use crate::view::geometry::Part;
    use rand::{Rng, SeedableRng};

    fn random_edit(rng: &mut impl Rng, m: &Model) -> Edit {
        let i = rng.random_range(0..m.components.len());
        let name = crate::explore::component_name(m, i);
        let c = &m.components[i];
        loop {
            let e = match rng.random_range(0..8) {
                0 => insert_edit(
                    m.components.len(),
                    [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0)],
                    [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0)],
                ),
                1 if m.components.len() > 1 => Some(Edit::Remove {
                    component: name.clone(),
                }),
                2 if m.components.len() < 12 => Some(Edit::Subdivide {
                    component: name.clone(),
                    spread: 0.5,
                }),
                3 => Some(duplicate_edit(c)),
                4 => Some(Edit::SetOpacity {
                    component: name.clone(),
                    opacity: rng.random_range(0.0..2.0),
                }),
                _ => {
                    let part = [Part::Inside, Part::Major, Part::Minor, Part::Rotate]
                        [rng.random_range(0..4)];
                    drag_edit(
                        part,
                        &name,
                        c,
                        [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0)],
                        [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0)],
                    )
                }
            };
            if let Some(e) = e {
                return e;
            }
        }
    }

    #[test]
    fn random_sessions_keep_the_invariant_through_undo_and_redo() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let base = model(vec![
            comp("c0", [0.3, 0.4], [0.05, 0.02], 0.3),
            comp("c1", [0.7, 0.2], [0.03, 0.01], -0.2),
        ]);
        let mut h = History::new(&base);
        let mut states = vec![h.model().clone()];
        for step in 0..300 {
            match rng.random_range(0..6) {
                0 if h.can_undo() => {
                    assert!(h.undo().expect("undo fits"));
                    states.pop();
                    assert_eq!(h.model(), states.last().expect("base stays"), "step {step}");
                }
                1 if h.can_redo() => {
                    assert!(h.redo().expect("redo applies"));
                    states.push(h.model().clone());
                }
                _ => {
                    let e = random_edit(&mut rng, h.model());
                    h.apply(e).expect("valid edit");
                    assert!(!h.can_redo());
                    states.push(h.model().clone());
                }
            }
            let replay = edits::apply(&base, &h.edits()).expect("replays").0;
            assert_eq!(&replay, h.model(), "step {step}");
        }
        while h.undo().expect("undo fits") {}
        assert_eq!(h.model(), &with_names(&base));
        assert!(h.is_empty());
    }

    #[test]
    fn a_failed_edit_changes_nothing_and_from_edits_restores_the_stack() {
        let base = model(vec![comp("c0", [0.3, 0.4], [0.05, 0.02], 0.3)]);
        let mut h = History::new(&base);
        h.apply(Edit::Translate {
            component: "c0".into(),
            delta: [0.1, 0.0],
        })
        .expect("valid");
        assert!(h.undo().expect("fits"));
        let before = h.model().clone();
        assert!(h
            .apply(Edit::Remove {
                component: "nope".into()
            })
            .is_err());
        assert_eq!(h.model(), &before);
        assert!(h.can_redo(), "a failed edit keeps the redo stack");
        assert!(h.redo().expect("applies"));
        let again = History::from_edits(&base, &h.edits()).expect("replays");
        assert_eq!(again.model(), h.model());
        let mut again = again;
        assert!(again.undo().expect("fits"));
        assert_eq!(again.model(), &with_names(&base));
        assert!(!again.undo().expect("nothing left"));
        assert!(again.redo().expect("applies"));
    }

    #[test]
    fn undo_and_redo_cross_a_refit_exactly() {
        let m4 = model(vec![
            comp("c0", [0.3, 0.4], [0.05, 0.02], 0.3),
            comp("c1", [0.7, 0.2], [0.03, 0.01], -0.2),
        ]);
        let m5 = model(vec![comp("c0", [0.5, 0.5], [0.1, 0.05], 0.0)]);
        let mut h = History::new(&m4);
        let mut r = Refits::default();
        let moved = Edit::Translate {
            component: "c1".into(),
            delta: [0.05, 0.0],
        };
        h.apply(moved.clone()).expect("valid");
        let removed = Edit::Remove {
            component: "c0".into(),
        };
        h.apply(removed).expect("valid");
        assert!(h.undo().expect("fits")); // an undone edit the refit forgets
        let edited = h.model().clone();
        assert!(!r.can_undo(&h), "edits are undone before refits");
        r.replace(&mut h, &m5);
        assert_eq!(h.model(), &with_names(&m5));
        assert!(h.is_empty() && !r.can_redo(&h));
        // Undo restores the replaced history as it was, minus its redo stack.
        assert!(r.undo(&mut h));
        assert_eq!(h.model(), &edited);
        assert_eq!(h.edits().edits, vec![moved]);
        assert!(!h.can_redo(), "the refit cleared the old redo stack");
        assert!(!r.undo(&mut h), "an edit is left to undo first");
        // Redo brings the refit back; undo and redo again are exact.
        assert!(r.redo(&mut h));
        assert_eq!(h.model(), &with_names(&m5));
        assert!(r.undo(&mut h) && r.redo(&mut h));
        assert_eq!(h.model(), &with_names(&m5));
        // A new edit after an undone refit forgets it.
        assert!(r.undo(&mut h));
        h.apply(Edit::Translate {
            component: "c1".into(),
            delta: [0.0, 0.01],
        })
        .expect("valid");
        r.forget_redo();
        assert!(!r.can_redo(&h) && !r.redo(&mut h));
    }
}
