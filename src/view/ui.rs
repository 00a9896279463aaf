//! The explorer's panels in egui: toolbar, 3D view, feature histogram with ETF widgets, ETF
//! list, status line and help overlay. Everything the user does becomes an [`Edit`] applied
//! through [`History`], a camera change, or a request in [`UiOutput`] for the window loop
//! (save, quit, fit). The 3D view shows an `egui::TextureId` the loop provides; this module never
//! sees the GPU.
//!
//! Keys (also in the F1 overlay): Ctrl+S save, Ctrl+O open a session, Ctrl+Z undo, Ctrl+Shift+Z / Ctrl+Y redo,
//! Delete remove, arrows nudge (Shift ×5, Alt ×0.2), Tab next ETF, Esc deselect, V toggle
//! visibility, D duplicate, B subdivide, H hide the background, F fit K anew, A add N
//! components, R reset camera, X/Y/Z views along the axes, `,` `.` Space previous / next step
//! and play (time series), F1 help, Ctrl+Q quit.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use egui::emath::GuiRounding as _;
use egui::{Color32, Pos2, Rect, Sense, Stroke, Vec2};

use super::camera::{along_axis, orbit, pan, zoom};
use super::drag::{drag_edit, duplicate_edit, insert_edit, nudge_edit};
use super::geometry::{handles, hit_test, screen_ellipse, HistFrame, Part};
use super::history::{History, Refits};
use super::script::Layout;
use super::session::{
    IntegrationMode, Session, SessionSeries, ViewRender, SESSION_FORMAT, SESSION_VERSION,
};
use crate::explore::component_name;
use crate::explore::edits::Edit;
use crate::features::{Histogram2D, Normalization};
use crate::gmm::model::{default_color, Model};
use crate::render::camera::Camera;

mod series;
pub use series::{SeriesView, StepRequest, DEFAULT_RATE};

/// How long after a wheel notch the view still counts as interacting.
const WHEEL_HOLD: Duration = Duration::from_millis(250);
/// Opacity slider range (log scale).
const OPACITY_RANGE: std::ops::RangeInclusive<f64> = 1e-4..=100.0;

/// The ray-cast image the window loop shows in the 3D view.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ViewImage {
    /// The egui texture to paint, or `None` when the window copies the image into the
    /// framebuffer under egui's frame itself (the UI then leaves the view unpainted).
    pub texture: Option<egui::TextureId>,
    /// Its size in pixels.
    pub size: [u32; 2],
    /// Its divisor of the view's resolution (1 = full resolution).
    pub downscale: u32,
    /// While a refinement is under way: the share of its rows refined so far (the texture
    /// shows them over the preview).
    pub refining: Option<f32>,
}

/// What the window loop should do after a UI pass.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct UiOutput {
    /// The 3D view's size in physical pixels.
    pub view_size: [u32; 2],
    /// The 3D view's top-left corner in physical pixels.
    pub view_origin: [i32; 2],
    /// Write the session to its path.
    pub save: bool,
    /// Close the window.
    pub quit: bool,
    /// Fit anew or add components (the loop runs the fit and calls [`Explorer::replace_fit`]).
    pub fit: Option<FitRequest>,
}

/// A fit asked for from the window.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FitRequest {
    /// Greedy EM with exactly this many components, anew.
    Components(usize),
    /// Add this many components to the current model (multi-round greedy EM).
    Add(usize),
}

/// Status shown in the bottom line.
#[derive(Clone, Debug, Default)]
pub struct Status {
    /// The device in use.
    pub device: String,
    /// Wall time of the last ray-cast frame in ms.
    pub frame_ms: f64,
    /// What is being refined (empty when idle).
    pub work: String,
}

#[derive(Clone, Debug)]
enum Gesture {
    Widget {
        part: Part,
        name: String,
        start: Model,
        p0: [f64; 2],
    },
    Insert {
        start: Model,
        p0: [f64; 2],
    },
}

/// The explorer's document and UI state.
pub struct Explorer {
    /// The model and its edits.
    pub history: History,
    /// The histories fits from the window replaced (undo crosses a refit).
    pub refits: Refits,
    /// Components of a fit anew (toolbar "Fit", key F).
    pub fit_k: usize,
    /// Components to add (toolbar "Add", key A).
    pub add_n: usize,
    /// A fit is running (the toolbar's fit buttons are off meanwhile).
    pub fitting: bool,
    /// The "open session" dialog's path while it is open (Ctrl+O).
    pub open_dialog: Option<String>,
    /// Selected component.
    pub selected: Option<usize>,
    /// The full-resolution camera of the 3D view.
    pub camera: Camera,
    /// Render settings.
    pub render: ViewRender,
    /// The volume's histogram.
    pub hist: Histogram2D,
    /// Its normalization (axes in raw units).
    pub norm: Normalization,
    /// The volume file (stored in sessions).
    pub volume: PathBuf,
    /// Where Ctrl+S writes.
    pub session_path: Option<PathBuf>,
    /// Box extent of the volume (camera reset and zoom limits).
    pub extent: [f64; 3],
    /// A message shown over the view until dismissed (errors, saves).
    pub message: Option<String>,
    /// Bottom line.
    pub status: Status,
    /// F1 overlay.
    pub show_help: bool,
    /// The last pass's panel layout (script targets).
    pub layout: Option<Layout>,
    /// The hovered component in the histogram or list.
    pub hover: Option<usize>,
    /// Whether hovering an ETF (for [`HOVER_DWELL`]) shows it alone in the 3D view, the
    /// others dimmed ([`highlight_model`]); toggled by L and the toolbar.
    pub highlight: bool,
    /// Whether the renderer measures each ETF's visibility (its share of the image's
    /// opacity, Correa & Ma's visibility histogram per ETF) for the list's bars; toggled by
    /// O and the toolbar.
    pub measure_visibility: bool,
    /// The last measured visibility: the model it was rendered from and one share per
    /// component (image-mean opacity contributed by that ETF).
    pub visibility: Option<(Model, Vec<f64>)>,
    /// The last measured visibility per histogram bin (the overlay): the model it was
    /// rendered from and one value per bin of [`Explorer::hist`] (image-mean opacity of the
    /// segments whose mid features fall in the bin). Set through
    /// [`Explorer::set_bin_visibility`].
    pub bin_visibility: Option<(Model, Vec<f64>)>,
    /// A time series (`voxmix view --series`): its steps, models and player.
    pub series: Option<SeriesView>,
    hover_since: Option<(usize, Instant)>,
    highlighted: Option<Model>,
    gesture: Option<Gesture>,
    preview: Option<Model>,
    camera_drag: bool,
    last_wheel: Option<Instant>,
    hist_texture: Option<egui::TextureHandle>,
    hist_grey_texture: Option<egui::TextureHandle>,
    bin_vis_texture: Option<egui::TextureHandle>,
}

fn log_norm(count: f64, max: f64) -> f64 {
    if count <= 0.0 || max <= 0.0 {
        0.0
    } else {
        (1.0 + count).ln() / (1.0 + max).ln()
    }
}

/// The histogram as an image: log(1 + count) through viridis (`grey`: as grey levels, under
/// the visibility overlay), empty bins dark; row 0 is the highest gradient bin (y up on
/// screen).
pub fn histogram_image(h: &Histogram2D, grey: bool) -> egui::ColorImage {
    let [bx, by] = h.bins;
    let max = h.count.iter().copied().fold(0.0, f64::max);
    let mut px = Vec::with_capacity(bx * by);
    for row in 0..by {
        let y = by - 1 - row;
        for x in 0..bx {
            let c = h.count[x + bx * y];
            px.push(if c <= 0.0 {
                Color32::from_rgb(12, 12, 16)
            } else if grey {
                Color32::from_gray((40.0 + 150.0 * log_norm(c, max)).round() as u8)
            } else {
                let [r, g, b] = crate::plot::viridis(log_norm(c, max));
                Color32::from_rgb(r, g, b)
            });
        }
    }
    egui::ColorImage::new([bx, by], px)
}

/// The colour of the visibility overlay on the histogram, drawn over the counts in grey.
pub const VISIBILITY_OVERLAY: [u8; 3] = [255, 0, 255];

/// The visibility per bin as an overlay for the histogram: [`VISIBILITY_OVERLAY`] over every
/// bin the view shows anything of, alpha from 0.25 (the faintest) to 0.9 (the peak) on a log
/// scale spanning three decades below the peak (as the counts are shown on a log scale),
/// transparent where nothing is visible; row 0 is the highest gradient bin, as in
/// [`histogram_image`].
pub fn bin_visibility_image(v: &[f64], bins: [usize; 2]) -> egui::ColorImage {
    let [bx, by] = bins;
    let max = v.iter().copied().fold(0.0, f64::max);
    let floor = 1e-3 * max;
    let [r, g, b] = VISIBILITY_OVERLAY;
    let mut px = Vec::with_capacity(bx * by);
    for row in 0..by {
        let y = by - 1 - row;
        for x in 0..bx {
            let t = v.get(x + bx * y).copied().unwrap_or(0.0);
            let a = if t > 0.0 && max > 0.0 {
                let l = (1.0 + t / floor).ln() / (1.0 + max / floor).ln();
                ((0.25 + 0.65 * l) * 255.0).round() as u8
            } else {
                0
            };
            px.push(Color32::from_rgba_unmultiplied(r, g, b, a));
        }
    }
    egui::ColorImage::new([bx, by], px)
}

fn color32(c: [f64; 3], alpha: u8) -> Color32 {
    let q = |v: f64| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    Color32::from_rgba_unmultiplied(q(c[0]), q(c[1]), q(c[2]), alpha)
}

fn pos(p: [f64; 2]) -> Pos2 {
    Pos2::new(p[0] as f32, p[1] as f32)
}

fn arr(p: Pos2) -> [f64; 2] {
    [f64::from(p.x), f64::from(p.y)]
}

impl Explorer {
    /// A fresh explorer on `model` (no edits) with the default camera for `extent`.
    pub fn new(
        model: &Model,
        hist: Histogram2D,
        norm: Normalization,
        volume: PathBuf,
        extent: [f64; 3],
    ) -> Self {
        Self {
            history: History::new(model),
            refits: Refits::default(),
            fit_k: model.components.len().max(1),
            add_n: 1,
            fitting: false,
            open_dialog: None,
            selected: None,
            camera: Camera::default_for_box(extent, 800, 600),
            render: ViewRender::default(),
            hist,
            norm,
            volume,
            session_path: None,
            extent,
            message: None,
            status: Status::default(),
            show_help: false,
            layout: None,
            hover: None,
            highlight: false,
            measure_visibility: false,
            visibility: None,
            bin_visibility: None,
            series: None,
            hover_since: None,
            highlighted: None,
            gesture: None,
            preview: None,
            camera_drag: false,
            last_wheel: None,
            hist_texture: None,
            hist_grey_texture: None,
            bin_vis_texture: None,
        }
    }

    /// Restores a saved session's edits, camera and settings.
    ///
    /// # Errors
    /// Edits that do not replay (the session loader has checked them already).
    pub fn restore(&mut self, s: &Session) -> Result<(), String> {
        self.history = History::from_edits(&s.fitted, &s.edits).map_err(|e| e.to_string())?;
        self.camera = s.camera.clone();
        self.render = s.render.clone();
        self.restore_series(s);
        Ok(())
    }

    /// A series session's step (as a position of this window's series) and transfer rule;
    /// the window loop loads that step's data.
    fn restore_series(&mut self, s: &Session) {
        let Some(sv) = self.series.as_mut() else {
            return;
        };
        if let Some(ss) = &s.series {
            sv.transfer = ss.transfer;
        }
        let pos = s.step.and_then(|t| sv.position_of(t)).unwrap_or(sv.current);
        self.history.step = pos;
        self.follow_history_step();
    }

    /// Opens the session at `path` in this window (Ctrl+O): it must be of this window's
    /// volume and feature space; its model, edits, camera and settings replace the current
    /// ones, and Ctrl+S saves to `path` from then on. On error nothing changes.
    ///
    /// # Errors
    /// A session that does not load (damaged, other format), of another volume, or of
    /// another feature space: one line naming the file.
    pub fn open_session(&mut self, path: &Path) -> Result<(), String> {
        let s = Session::load(path).map_err(|e| e.to_string())?;
        let same = |a: &Path, b: &Path| match (a.canonicalize(), b.canonicalize()) {
            (Ok(x), Ok(y)) => x == y,
            _ => a == b,
        };
        if !same(&s.volume, &self.volume) {
            return Err(format!(
                "{}: a session of {}, and this window shows {}; open it with `voxmix view --session {}`",
                path.display(),
                s.volume.display(),
                self.volume.display(),
                path.display()
            ));
        }
        s.check_feature_space(&self.norm, path)
            .map_err(|e| e.to_string())?;
        let history = History::from_edits(&s.fitted, &s.edits)
            .map_err(|e| format!("{}: its edits do not replay: {e}", path.display()))?;
        self.history = history;
        self.refits = Refits::default();
        self.camera = s.camera.clone();
        self.render = s.render.clone();
        self.restore_series(&s);
        self.session_path = Some(path.to_path_buf());
        self.after_refit_step();
        self.status.work = format!("opened {}", path.display());
        Ok(())
    }

    /// The session of the current state.
    pub fn session(&self) -> Session {
        Session {
            format: SESSION_FORMAT.into(),
            version: SESSION_VERSION,
            volume: self.volume.clone(),
            fitted: self.history.base().clone(),
            edits: self.history.edits(),
            model: self.history.model().clone(),
            camera: self.camera.clone(),
            render: self.render.clone(),
            step: self.series.as_ref().map(|_| self.history.step),
            series: self.series.as_ref().map(|sv| SessionSeries {
                models: sv.models_dir.clone(),
                transfer: sv.transfer,
                steps: sv.steps.clone(),
            }),
        }
    }

    /// The model the 3D view should show: the drag preview while a gesture is live, else the
    /// hovered ETF highlighted (with [`Explorer::highlight`] on, after [`HOVER_DWELL`]), else
    /// the document's model.
    pub fn display_model(&self) -> &Model {
        self.preview
            .as_ref()
            .or(self.highlighted.as_ref())
            .unwrap_or(self.history.model())
    }

    /// Follows the hovered ETF: after it has been hovered for [`HOVER_DWELL`] (and nothing is
    /// being dragged) the 3D view shows it highlighted; leaving it restores the model.
    pub fn update_highlight(&mut self, now: Instant) {
        let hovered = self
            .hover
            .filter(|_| self.highlight && self.gesture.is_none());
        if hovered != self.hover_since.map(|h| h.0) {
            self.hover_since = hovered.map(|i| (i, now));
        }
        self.highlighted = match self.hover_since {
            Some((i, t0)) if now.duration_since(t0) >= HOVER_DWELL => {
                Some(highlight_model(self.history.model(), i))
            }
            _ => None,
        };
    }

    /// Time until a hovered ETF gets highlighted (the loop wakes then).
    pub fn hover_dwell_left(&self) -> Option<Duration> {
        match (self.hover_since, &self.highlighted) {
            (Some((_, t0)), None) => Some(HOVER_DWELL.saturating_sub(t0.elapsed())),
            _ => None,
        }
    }

    /// Whether the user is dragging a widget or the camera, or just turned the wheel.
    pub fn interacting(&self) -> bool {
        self.gesture.is_some()
            || self.camera_drag
            || self.last_wheel.is_some_and(|t| t.elapsed() < WHEEL_HOLD)
    }

    /// Time until the wheel hold ends (the loop wakes then to refine).
    pub fn wheel_hold_left(&self) -> Option<Duration> {
        self.last_wheel
            .and_then(|t| WHEEL_HOLD.checked_sub(t.elapsed()))
    }

    /// Makes `fitted` the document's model: a new history from it, the old one kept so that
    /// undo returns to it exactly ([`Refits`]).
    pub fn replace_fit(&mut self, fitted: &Model) {
        self.refits.replace(&mut self.history, fitted);
        self.selected = None;
        self.hover = None;
        self.hover_since = None;
        self.highlighted = None;
        self.clear_visibility();
        self.fit_k = fitted.components.len().max(1);
    }

    /// Whether Fit and Add are available: no fit running, and not a time series (refitted
    /// with `voxmix series fit`).
    fn can_fit(&self) -> bool {
        !self.fitting && self.series.is_none()
    }

    /// Whether undo has something to undo (an edit, or a refit).
    pub fn can_undo(&self) -> bool {
        self.history.can_undo() || self.refits.can_undo(&self.history)
    }

    /// Whether redo has something to redo (an edit, or an undone refit).
    pub fn can_redo(&self) -> bool {
        self.history.can_redo() || self.refits.can_redo(&self.history)
    }

    fn apply(&mut self, e: Edit) {
        let op = e.op();
        match self.history.apply(e) {
            Ok(()) => self.refits.forget_redo(),
            Err(err) => self.message = Some(format!("{op}: {err}")),
        }
        let k = self.history.model().components.len();
        if self.selected.is_some_and(|s| s >= k) {
            self.selected = k.checked_sub(1);
        }
    }

    fn undo(&mut self) {
        if self.refits.undo(&mut self.history) {
            self.after_refit_step();
            return;
        }
        if let Err(e) = self.history.undo() {
            self.message = Some(format!("undo: {e}"));
        }
        self.clamp_selection();
    }

    fn redo(&mut self) {
        if self.refits.redo(&mut self.history) {
            self.after_refit_step();
            return;
        }
        if let Err(e) = self.history.redo() {
            self.message = Some(format!("redo: {e}"));
        }
        self.clamp_selection();
    }

    /// After undo or redo crossed a refit (or a step change of a series): the other model's
    /// components, and its step's data.
    fn after_refit_step(&mut self) {
        self.follow_history_step();
        self.selected = None;
        self.highlighted = None;
        self.hover_since = None;
        self.clear_visibility();
        self.fit_k = self.history.model().components.len().max(1);
    }

    fn clamp_selection(&mut self) {
        let k = self.history.model().components.len();
        if self.selected.is_some_and(|s| s >= k) {
            self.selected = None;
        }
    }

    fn selected_name(&self) -> Option<String> {
        self.selected
            .filter(|&i| i < self.history.model().components.len())
            .map(|i| component_name(self.history.model(), i))
    }

    /// Hides the background ETFs (what `voxmix fit --hide-background` hides), one visibility
    /// edit each so that undo restores them one by one.
    pub fn hide_background(&mut self) {
        let mut m = self.history.model().clone();
        let hidden = crate::explore::ops::hide_background(&mut m, &self.hist)
            .map(|(_, names)| names)
            .unwrap_or_default();
        let visible: Vec<String> = hidden
            .into_iter()
            .filter(|n| {
                crate::explore::find_component(self.history.model(), n)
                    .is_some_and(|i| self.history.model().components[i].visible)
            })
            .collect();
        if visible.is_empty() {
            self.status.work = "no visible background ETF".into();
        }
        for name in visible {
            self.apply(Edit::SetVisibility {
                component: name,
                visible: false,
            });
        }
    }

    fn reset_camera(&mut self) {
        let (w, h) = (self.camera.width, self.camera.height);
        self.camera = Camera::default_for_box(self.extent, w, h);
    }

    fn diagonal(&self) -> f64 {
        self.extent.iter().map(|x| x * x).sum::<f64>().sqrt()
    }

    /// One UI pass over the whole window.
    pub fn ui(&mut self, ui: &mut egui::Ui, view: Option<ViewImage>) -> UiOutput {
        let mut out = UiOutput::default();
        self.keys(ui, &mut out);
        egui::Panel::top("voxmix-toolbar").show(ui, |ui| self.toolbar(ui, &mut out));
        egui::Panel::bottom("voxmix-status").show(ui, |ui| self.status_line(ui, view));
        if self.series.is_some() {
            egui::Panel::bottom("voxmix-time").show(ui, |ui| self.time_panel(ui));
        }
        let mut hframe = None;
        egui::Panel::right("voxmix-side")
            .default_size(440.0)
            .resizable(true)
            .show(ui, |ui| {
                hframe = Some(self.histogram(ui));
                ui.separator();
                self.etf_list(ui);
            });
        let mut view_rect = Rect::NOTHING;
        egui::CentralPanel::no_frame().show(ui, |ui| {
            view_rect = self.view_panel(ui, view, &mut out);
        });
        if let Some(h) = hframe {
            self.layout = Some(Layout {
                histogram: h,
                view: (
                    [f64::from(view_rect.min.x), f64::from(view_rect.min.y)],
                    [f64::from(view_rect.width()), f64::from(view_rect.height())],
                ),
            });
        }
        self.update_highlight(Instant::now());
        if self.show_help {
            self.help(ui);
        }
        self.open_dialog_ui(ui);
        if let Some(m) = self.message.clone() {
            egui::Window::new("voxmix")
                .collapsible(false)
                .resizable(false)
                .anchor(egui::Align2::CENTER_TOP, Vec2::new(0.0, 60.0))
                .show(ui.ctx(), |ui| {
                    ui.label(m);
                    if ui.button("OK").clicked() {
                        self.message = None;
                    }
                });
        }
        out
    }

    fn start_open_dialog(&mut self) {
        let start = self
            .session_path
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        self.open_dialog = Some(start);
    }

    /// The "open session" dialog: a path field (Enter opens, Esc closes) and its buttons.
    fn open_dialog_ui(&mut self, ui: &egui::Ui) {
        let Some(mut text) = self.open_dialog.take() else {
            return;
        };
        let mut open = false;
        let mut keep = true;
        egui::Window::new("Open session")
            .collapsible(false)
            .resizable(false)
            .anchor(egui::Align2::CENTER_TOP, Vec2::new(0.0, 60.0))
            .show(ui.ctx(), |ui| {
                ui.label("session file (JSON, as Ctrl+S writes it):");
                let field = ui.add(
                    egui::TextEdit::singleline(&mut text)
                        .desired_width(420.0)
                        .id(egui::Id::new("voxmix-open-path")),
                );
                if !field.has_focus() && !field.lost_focus() {
                    field.request_focus();
                }
                if field.lost_focus() && ui.input(|i| i.key_pressed(egui::Key::Enter)) {
                    open = true;
                }
                if ui.input(|i| i.key_pressed(egui::Key::Escape)) {
                    keep = false;
                }
                ui.horizontal(|ui| {
                    open |= ui.button("Open").clicked();
                    if ui.button("Cancel").clicked() {
                        keep = false;
                    }
                });
            });
        if open {
            let path = PathBuf::from(text.trim());
            if let Err(e) = self.open_session(&path) {
                self.message = Some(e);
            }
            return;
        }
        if keep {
            self.open_dialog = Some(text);
        }
    }

    fn keys(&mut self, ui: &egui::Ui, out: &mut UiOutput) {
        use egui::{Key, KeyboardShortcut, Modifiers};
        let text_focus = ui.ctx().egui_wants_keyboard_input();
        // Redo first: Ctrl+Z also matches logically while Shift is held.
        let (save, redo, undo, quit, open) = ui.input_mut(|i| {
            let save = i.consume_shortcut(&KeyboardShortcut::new(Modifiers::COMMAND, Key::S));
            let open = i.consume_shortcut(&KeyboardShortcut::new(Modifiers::COMMAND, Key::O));
            let redo = i.consume_shortcut(&KeyboardShortcut::new(
                Modifiers::COMMAND | Modifiers::SHIFT,
                Key::Z,
            )) || i.consume_shortcut(&KeyboardShortcut::new(Modifiers::COMMAND, Key::Y));
            let undo = i.consume_shortcut(&KeyboardShortcut::new(Modifiers::COMMAND, Key::Z));
            let quit = i.consume_shortcut(&KeyboardShortcut::new(Modifiers::COMMAND, Key::Q));
            (save, redo, undo, quit, open)
        });
        if open {
            self.start_open_dialog();
        }
        out.save |= save;
        out.quit |= quit;
        if redo {
            self.redo();
        } else if undo {
            self.undo();
        }
        if text_focus {
            return;
        }
        let pressed = |k: Key| ui.input(|i| i.key_pressed(k));
        // Tab and the arrows are the explorer's keys (next ETF, nudge), not egui's keyboard
        // focus traversal, which would move focus into a text field and take the next keys.
        if [
            Key::Tab,
            Key::ArrowLeft,
            Key::ArrowRight,
            Key::ArrowUp,
            Key::ArrowDown,
        ]
        .into_iter()
        .any(pressed)
        {
            ui.ctx()
                .memory_mut(|m| m.move_focus(egui::FocusDirection::None));
        }
        let mods = ui.input(|i| i.modifiers);
        if pressed(Key::F1) {
            self.show_help = !self.show_help;
        }
        if mods.command {
            return;
        }
        if pressed(Key::Escape) {
            self.selected = None;
            self.show_help = false;
        }
        self.series_keys(ui);
        if pressed(Key::Tab) {
            let k = self.history.model().components.len();
            if k > 0 {
                self.selected = Some(self.selected.map_or(0, |s| (s + 1) % k));
            }
        }
        if pressed(Key::R) {
            self.reset_camera();
        }
        if pressed(Key::H) {
            self.hide_background();
        }
        if pressed(Key::L) {
            self.highlight = !self.highlight;
        }
        if pressed(Key::O) {
            self.measure_visibility = !self.measure_visibility;
        }
        if self.can_fit() {
            if pressed(Key::F) {
                out.fit = Some(FitRequest::Components(self.fit_k));
            }
            if pressed(Key::A) {
                out.fit = Some(FitRequest::Add(self.add_n));
            }
        }
        for (key, axis) in [(Key::X, 0), (Key::Y, 1), (Key::Z, 2)] {
            if pressed(key) {
                let sign = if mods.shift { -1.0 } else { 1.0 };
                self.camera = along_axis(&self.camera, axis, sign);
            }
        }
        let Some(name) = self.selected_name() else {
            return;
        };
        if pressed(Key::Delete) || pressed(Key::Backspace) {
            self.apply(Edit::Remove { component: name });
            return;
        }
        if pressed(Key::V) {
            let visible = !self.history.model().components[self.selected.unwrap_or(0)].visible;
            self.apply(Edit::SetVisibility {
                component: name.clone(),
                visible,
            });
        }
        if pressed(Key::D) {
            if let Some(c) = self
                .selected
                .map(|i| self.history.model().components[i].clone())
            {
                self.apply(duplicate_edit(&c));
            }
        }
        if pressed(Key::B) {
            self.apply(Edit::Subdivide {
                component: name.clone(),
                spread: crate::explore::ops::DEFAULT_SPREAD,
            });
        }
        for (key, dir) in [
            (Key::ArrowLeft, [-1, 0]),
            (Key::ArrowRight, [1, 0]),
            (Key::ArrowUp, [0, 1]),
            (Key::ArrowDown, [0, -1]),
        ] {
            if pressed(key) {
                self.apply(nudge_edit(&name, dir, self.hist.bins, mods.shift, mods.alt));
            }
        }
    }

    fn toolbar(&mut self, ui: &mut egui::Ui, out: &mut UiOutput) {
        ui.horizontal_wrapped(|ui| {
            if ui
                .add_enabled(self.can_undo(), egui::Button::new("Undo"))
                .on_hover_text("Ctrl+Z")
                .clicked()
            {
                self.undo();
            }
            if ui
                .add_enabled(self.can_redo(), egui::Button::new("Redo"))
                .on_hover_text("Ctrl+Shift+Z")
                .clicked()
            {
                self.redo();
            }
            if ui
                .add_enabled(self.session_path.is_some(), egui::Button::new("Save"))
                .on_hover_text("Ctrl+S (to the --session path, or the session last opened)")
                .clicked()
            {
                out.save = true;
            }
            if ui.button("Open…").on_hover_text("Ctrl+O: open a session of this volume").clicked() {
                self.start_open_dialog();
            }
            ui.separator();
            ui.add(egui::DragValue::new(&mut self.fit_k).range(1..=16).prefix("K "))
                .on_hover_text("components of a fit anew");
            if ui
                .add_enabled(self.can_fit(), egui::Button::new("Fit"))
                .on_hover_text("fit K components anew by greedy EM on this volume's histogram (F); undo returns to the model before")
                .clicked()
            {
                out.fit = Some(FitRequest::Components(self.fit_k));
            }
            ui.add(egui::DragValue::new(&mut self.add_n).range(1..=8).prefix("N "))
                .on_hover_text("components to add");
            if ui
                .add_enabled(self.can_fit(), egui::Button::new("Add"))
                .on_hover_text("add N components to the current model by greedy EM, keeping the others' colours and opacities (A)")
                .clicked()
            {
                out.fit = Some(FitRequest::Add(self.add_n));
            }
            ui.separator();
            if ui
                .button("Hide background")
                .on_hover_text("hide the ETFs that explain the fullest histogram bin (H)")
                .clicked()
            {
                self.hide_background();
            }
            ui.checkbox(&mut self.highlight, "highlight hovered")
                .on_hover_text(
                    "hovering an ETF shows it alone in the 3D view, the others dimmed (L)",
                );
            ui.checkbox(&mut self.measure_visibility, "visibility")
                .on_hover_text(
                    "measure each ETF's share of what the 3D view shows (its part of the image's opacity) and show it in the ETF list (O)",
                );
            ui.separator();
            if ui.button("Reset view").on_hover_text("R").clicked() {
                self.reset_camera();
            }
            for (label, axis) in [("X", 0), ("Y", 1), ("Z", 2)] {
                if ui
                    .button(label)
                    .on_hover_text("view along this axis")
                    .clicked()
                {
                    self.camera = along_axis(&self.camera, axis, 1.0);
                }
            }
            ui.separator();
            egui::ComboBox::from_id_salt("integration")
                .selected_text(match self.render.integration {
                    IntegrationMode::Analytic => "analytic",
                    IntegrationMode::Numeric => "numeric",
                })
                .show_ui(ui, |ui| {
                    ui.selectable_value(
                        &mut self.render.integration,
                        IntegrationMode::Analytic,
                        "analytic",
                    );
                    ui.selectable_value(
                        &mut self.render.integration,
                        IntegrationMode::Numeric,
                        "numeric",
                    );
                });
            ui.label("step");
            ui.add(
                egui::DragValue::new(&mut self.render.step)
                    .range(0.05..=4.0)
                    .speed(0.01),
            );
            ui.checkbox(&mut self.render.shading, "shading");
            let mut bg = [
                self.render.background[0] as f32,
                self.render.background[1] as f32,
                self.render.background[2] as f32,
            ];
            if ui.color_edit_button_rgb(&mut bg).changed() {
                self.render.background =
                    [f64::from(bg[0]), f64::from(bg[1]), f64::from(bg[2]), 1.0];
            }
            ui.label("background");
            ui.separator();
            if ui.button("Help (F1)").clicked() {
                self.show_help = !self.show_help;
            }
        });
    }

    fn status_line(&self, ui: &mut egui::Ui, view: Option<ViewImage>) {
        ui.horizontal(|ui| {
            ui.label(&self.status.device);
            ui.separator();
            ui.label(format!("frame {:.0} ms", self.status.frame_ms));
            ui.separator();
            let state = if !self.status.work.is_empty() {
                self.status.work.clone()
            } else {
                match view {
                    Some(ViewImage {
                        refining: Some(f), ..
                    }) => format!("refining {:.0} %", 100.0 * f),
                    Some(v) if v.downscale > 1 => format!("preview 1/{}", v.downscale),
                    Some(_) => "refined".into(),
                    None => "rendering".into(),
                }
            };
            ui.label(state);
            ui.separator();
            ui.label(format!(
                "{} ETFs, {} edits",
                self.history.model().components.len(),
                self.history.len()
            ));
            if let Some(p) = &self.session_path {
                ui.separator();
                ui.label(format!("session {}", p.display()));
            }
        });
    }

    fn histogram(&mut self, ui: &mut egui::Ui) -> HistFrame {
        let overlay = self.shown_bin_visibility().is_some();
        let slot = if overlay {
            &mut self.hist_grey_texture
        } else {
            &mut self.hist_texture
        };
        let tex = slot
            .get_or_insert_with(|| {
                ui.ctx().load_texture(
                    "voxmix-histogram",
                    histogram_image(&self.hist, overlay),
                    egui::TextureOptions::NEAREST,
                )
            })
            .id();
        ui.label(if overlay {
            "feature histogram (log count, grey); magenta: how much of the view each bin makes"
        } else {
            "feature histogram (log count)"
        });
        let w = ui.available_width().max(64.0);
        let h = (w * 0.7).min(ui.available_height() * 0.6).max(64.0);
        let (outer, _) = ui.allocate_exact_size(Vec2::new(w, h), Sense::hover());
        // Margins for the axes' labels.
        let rect = Rect::from_min_max(
            Pos2::new(outer.min.x + 44.0, outer.min.y + 4.0),
            Pos2::new(outer.max.x - 8.0, outer.max.y - 30.0),
        )
        .round_to_pixels(ui.pixels_per_point());
        let frame = HistFrame {
            min: [f64::from(rect.min.x), f64::from(rect.min.y)],
            size: [
                f64::from(rect.width().max(1.0)),
                f64::from(rect.height().max(1.0)),
            ],
        };
        let resp = ui.interact(rect, ui.id().with("hist"), Sense::click_and_drag());
        let painter = ui.painter_at(outer);
        painter.image(
            tex,
            rect,
            Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)),
            Color32::WHITE,
        );
        if overlay {
            let bins = self.hist.bins;
            let v = self.shown_bin_visibility().unwrap_or_default();
            let img = self
                .bin_vis_texture
                .is_none()
                .then(|| bin_visibility_image(v, bins));
            if let Some(img) = img {
                self.bin_vis_texture = Some(ui.ctx().load_texture(
                    "voxmix-bin-visibility",
                    img,
                    egui::TextureOptions::NEAREST,
                ));
            }
            if let Some(t) = &self.bin_vis_texture {
                painter.image(
                    t.id(),
                    rect,
                    Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)),
                    Color32::WHITE,
                );
            }
            if let Some(p) = resp.hover_pos() {
                self.bin_readout(&painter, outer, &frame, p);
            }
        }
        self.axes(&painter, rect);
        self.hist_interaction(ui, &resp, &frame);
        self.draw_etfs(&painter, &frame);
        frame
    }

    /// The bin under the pointer: its raw feature range, voxel count and share of the view's
    /// opacity, written in the histogram's top-right corner.
    fn bin_readout(&self, painter: &egui::Painter, outer: Rect, frame: &HistFrame, p: Pos2) {
        let f = frame.to_feature(arr(p));
        if !(0.0..=1.0).contains(&f[0]) || !(0.0..=1.0).contains(&f[1]) {
            return;
        }
        let i = self.hist.bin_of(f);
        let Some(v) = self.shown_bin_visibility() else {
            return;
        };
        let total: f64 = v.iter().sum();
        let share = if total > 0.0 { v[i] / total } else { 0.0 };
        let text = format!(
            "{} {}, {} {}: {} voxels, {:.2} % of the view",
            crate::plot::axis_label(&self.history.model().feature_space.axes[0]),
            crate::plot::fmt_num(self.norm.raw_x(f[0])),
            crate::plot::axis_label(&self.history.model().feature_space.axes[1]),
            crate::plot::fmt_num(self.norm.raw_y(f[1])),
            crate::plot::fmt_num(self.hist.count[i]),
            100.0 * share
        );
        let at = Pos2::new(outer.max.x - 10.0, outer.min.y + 6.0);
        let font = egui::FontId::proportional(11.0);
        let galley = painter.layout_no_wrap(text, font, Color32::WHITE);
        let r = egui::Align2::RIGHT_TOP
            .anchor_size(at, galley.size())
            .expand(3.0);
        painter.rect_filled(r, 2.0, Color32::from_black_alpha(190));
        painter.galley(r.min + Vec2::splat(3.0), galley, Color32::WHITE);
    }

    fn axes(&self, painter: &egui::Painter, rect: Rect) {
        let text = Color32::from_gray(200);
        let font = egui::FontId::proportional(11.0);
        let n = &self.norm;
        for k in 0..=4 {
            let t = k as f32 / 4.0;
            let x = rect.min.x + t * rect.width();
            let v = n.raw_x(f64::from(t));
            painter.line_segment(
                [Pos2::new(x, rect.max.y), Pos2::new(x, rect.max.y + 4.0)],
                Stroke::new(1.0, text),
            );
            let align = match k {
                0 => egui::Align2::LEFT_TOP,
                4 => egui::Align2::RIGHT_TOP,
                _ => egui::Align2::CENTER_TOP,
            };
            painter.text(
                Pos2::new(x, rect.max.y + 5.0),
                align,
                crate::plot::fmt_num(v),
                font.clone(),
                text,
            );
            let y = rect.max.y - t * rect.height();
            let g = n.raw_y(f64::from(t));
            painter.line_segment(
                [Pos2::new(rect.min.x - 4.0, y), Pos2::new(rect.min.x, y)],
                Stroke::new(1.0, text),
            );
            painter.text(
                Pos2::new(rect.min.x - 5.0, y),
                egui::Align2::RIGHT_CENTER,
                crate::plot::fmt_num(g),
                font.clone(),
                text,
            );
        }
        let axes = &self.history.model().feature_space.axes;
        painter.text(
            Pos2::new(rect.center().x, rect.max.y + 17.0),
            egui::Align2::CENTER_TOP,
            crate::plot::axis_label(&axes[0]),
            font.clone(),
            text,
        );
        painter.text(
            Pos2::new(rect.min.x + 4.0, rect.min.y + 2.0),
            egui::Align2::LEFT_TOP,
            crate::plot::axis_label(&axes[1]),
            font,
            text,
        );
    }

    fn draw_etfs(&self, painter: &egui::Painter, frame: &HistFrame) {
        let model = self.display_model();
        for (i, c) in model.components.iter().enumerate() {
            let Some(e) = screen_ellipse(frame, c) else {
                continue;
            };
            let selected = self.selected == Some(i);
            let hovered = self.hover == Some(i);
            let width = if selected {
                2.5
            } else if hovered {
                2.0
            } else {
                1.3
            };
            let alpha = if c.visible { 255 } else { 110 };
            let fill = if selected { 40 } else { 0 };
            painter.add(egui::epaint::EllipseShape {
                center: pos(e.centre),
                radius: Vec2::new(e.radii[0] as f32, e.radii[1] as f32),
                fill: color32(c.color, fill),
                stroke: Stroke::new(width, color32(c.color, alpha)),
                angle: e.angle as f32,
            });
            painter.circle_filled(pos(e.centre), 2.5, color32(c.color, alpha));
            if selected {
                if let Some(h) = handles(frame, c) {
                    let white = Stroke::new(1.5, Color32::WHITE);
                    for q in h.major.iter().chain(h.minor.iter()) {
                        painter.rect_filled(
                            Rect::from_center_size(pos(*q), Vec2::splat(8.0)),
                            1.0,
                            Color32::from_black_alpha(180),
                        );
                        painter.rect_stroke(
                            Rect::from_center_size(pos(*q), Vec2::splat(8.0)),
                            1.0,
                            white,
                            egui::StrokeKind::Middle,
                        );
                    }
                    painter.line_segment([pos(h.major[0]), pos(h.rotate)], white);
                    painter.circle(pos(h.rotate), 5.0, Color32::from_black_alpha(180), white);
                }
            }
        }
    }

    fn hist_interaction(&mut self, ui: &egui::Ui, resp: &egui::Response, frame: &HistFrame) {
        let ctrl = ui.input(|i| i.modifiers.command);
        self.hover = resp
            .hover_pos()
            .and_then(|p| hit_test(frame, self.history.model(), arr(p), self.selected))
            .map(|h| h.index);
        if resp.drag_started_by(egui::PointerButton::Primary) {
            let origin = ui
                .input(|i| i.pointer.press_origin())
                .or(resp.interact_pointer_pos());
            if let Some(o) = origin {
                let p0 = frame.to_feature(arr(o));
                let start = self.history.model().clone();
                let hit = hit_test(frame, &start, arr(o), self.selected);
                self.gesture = match (hit, ctrl) {
                    (None, true) | (Some(_), true) => Some(Gesture::Insert { start, p0 }),
                    (Some(h), false) => {
                        self.selected = Some(h.index);
                        Some(Gesture::Widget {
                            part: h.part,
                            name: component_name(&start, h.index),
                            start,
                            p0,
                        })
                    }
                    (None, false) => None,
                };
            }
        }
        if let (Some(g), Some(p)) = (&self.gesture, resp.interact_pointer_pos()) {
            let p1 = frame.to_feature(arr(p));
            let edit = gesture_edit(g, p1);
            let start = match g {
                Gesture::Widget { start, .. } | Gesture::Insert { start, .. } => start,
            };
            self.preview = match edit.as_ref().map(|e| e.apply(start)) {
                Some(Ok((m, _))) => Some(m),
                _ => None,
            };
            if resp.drag_stopped() {
                if let Some(e) = edit {
                    let inserted = matches!(e, Edit::Insert(_));
                    self.apply(e);
                    if inserted {
                        self.selected = self.history.model().components.len().checked_sub(1);
                    }
                }
                self.gesture = None;
                self.preview = None;
            }
        } else if resp.drag_stopped() {
            self.gesture = None;
            self.preview = None;
        }
        if resp.clicked() {
            self.selected = resp
                .interact_pointer_pos()
                .and_then(|p| hit_test(frame, self.history.model(), arr(p), self.selected))
                .map(|h| h.index);
        }
        if resp.secondary_clicked() {
            if let Some(h) = resp
                .interact_pointer_pos()
                .and_then(|p| hit_test(frame, self.history.model(), arr(p), None))
            {
                self.selected = Some(h.index);
            }
        }
        let target = self.selected_name();
        resp.context_menu(|ui| {
            let Some(name) = target.clone() else {
                ui.label("right-click an ETF");
                return;
            };
            ui.label(format!("ETF {name}"));
            if ui.button("Subdivide (B)").clicked() {
                self.apply(Edit::Subdivide {
                    component: name.clone(),
                    spread: crate::explore::ops::DEFAULT_SPREAD,
                });
                ui.close();
            }
            if ui.button("Recolour").clicked() {
                let k = self.history.model().components.len();
                let i = self.selected.unwrap_or(0);
                self.apply(Edit::Recolor {
                    component: name.clone(),
                    color: default_color(k + i + 3),
                });
                ui.close();
            }
            if ui.button("Duplicate (D)").clicked() {
                if let Some(c) = self
                    .selected
                    .map(|i| self.history.model().components[i].clone())
                {
                    self.apply(duplicate_edit(&c));
                }
                ui.close();
            }
            if ui.button("Remove (Delete)").clicked() {
                self.apply(Edit::Remove { component: name });
                ui.close();
            }
        });
    }

    fn etf_list(&mut self, ui: &mut egui::Ui) {
        ui.label("ETFs");
        let model = self.history.model().clone();
        let shares = self.visibility_shares();
        let mut edits = Vec::new();
        egui::ScrollArea::vertical().show(ui, |ui| {
            for (i, c) in model.components.iter().enumerate() {
                let name = component_name(&model, i);
                let row = ui.horizontal(|ui| {
                    let mut rgb = [c.color[0] as f32, c.color[1] as f32, c.color[2] as f32];
                    if ui.color_edit_button_rgb(&mut rgb).changed() {
                        edits.push(Edit::Recolor {
                            component: name.clone(),
                            color: rgb.map(f64::from),
                        });
                    }
                    let mut vis = c.visible;
                    if ui
                        .checkbox(&mut vis, "")
                        .on_hover_text("visible (V)")
                        .changed()
                    {
                        edits.push(Edit::SetVisibility {
                            component: name.clone(),
                            visible: vis,
                        });
                    }
                    let label = ui.selectable_label(self.selected == Some(i), &name);
                    if label.clicked() {
                        self.selected = Some(i);
                    }
                    let mut op = c
                        .opacity
                        .clamp(*OPACITY_RANGE.start(), *OPACITY_RANGE.end());
                    let slider = ui.add(
                        egui::Slider::new(&mut op, OPACITY_RANGE)
                            .logarithmic(true)
                            .text("opacity"),
                    );
                    if slider.drag_stopped() || (slider.changed() && !slider.dragged()) {
                        edits.push(Edit::SetOpacity {
                            component: name.clone(),
                            opacity: op,
                        });
                    }
                    ui.label(format!(
                        "w {:.3}  μ ({}, {})",
                        c.weight,
                        crate::plot::fmt_num(self.norm.raw_x(c.mean[0])),
                        crate::plot::fmt_num(self.norm.raw_y(c.mean[1]))
                    ));
                    if let Some(share) = shares.as_ref().map(|v| v[i]) {
                        ui.add(
                            egui::ProgressBar::new(share as f32)
                                .desired_width(60.0)
                                .text(format!("{:.1}%", 100.0 * share)),
                        )
                        .on_hover_text("share of what the 3D view shows (visibility)");
                    }
                });
                if row.response.hovered() {
                    self.hover = Some(i);
                }
            }
        });
        for e in edits {
            self.apply(e);
        }
    }

    /// Forgets the measured visibility (per ETF and per bin), e.g. for another model or step.
    pub fn clear_visibility(&mut self) {
        self.visibility = None;
        self.bin_visibility = None;
        self.bin_vis_texture = None;
    }

    /// Keeps the visibility per histogram bin measured for `model` (the overlay is redrawn
    /// from it); values of another length than the histogram's bins are dropped.
    pub fn set_bin_visibility(&mut self, model: &Model, bins: Vec<f64>) {
        self.bin_vis_texture = None;
        self.bin_visibility = (bins.len() == self.hist.count.len()).then(|| (model.clone(), bins));
    }

    /// The visibility per histogram bin when it was measured for the model on screen.
    pub fn shown_bin_visibility(&self) -> Option<&[f64]> {
        if !self.measure_visibility {
            return None;
        }
        let (m, v) = self.bin_visibility.as_ref()?;
        (m == self.display_model()).then_some(v.as_slice())
    }

    /// Each component's share of the visible image, from the last measured visibility when
    /// it was rendered from the model on screen: fractions of the summed visibility (0 for
    /// every ETF of an empty image).
    pub fn visibility_shares(&self) -> Option<Vec<f64>> {
        if !self.measure_visibility {
            return None;
        }
        let (m, v) = self.visibility.as_ref()?;
        if m != self.display_model() || v.len() != m.components.len() {
            return None;
        }
        let total: f64 = v.iter().sum();
        Some(
            v.iter()
                .map(|x| if total > 0.0 { x / total } else { 0.0 })
                .collect(),
        )
    }

    fn view_panel(
        &mut self,
        ui: &mut egui::Ui,
        view: Option<ViewImage>,
        out: &mut UiOutput,
    ) -> Rect {
        let ppp = ui.pixels_per_point();
        let rect = ui.max_rect().round_to_pixels(ppp);
        let size_px = [
            ((rect.width() * ppp).floor() as u32).max(1),
            ((rect.height() * ppp).floor() as u32).max(1),
        ];
        out.view_size = size_px;
        out.view_origin = [
            (rect.min.x * ppp).round() as i32,
            (rect.min.y * ppp).round() as i32,
        ];
        let resp = ui.interact(rect, ui.id().with("view3d"), Sense::click_and_drag());
        let painter = ui.painter_at(rect);
        // The view is black where its image does not reach (the window clears to the panels'
        // colour).
        let covered = view.map_or([0.0, 0.0], |v| {
            let d = v.downscale.max(1) as f32;
            [
                (v.size[0] as f32 * d / ppp).min(rect.width()),
                (v.size[1] as f32 * d / ppp).min(rect.height()),
            ]
        });
        if covered[0] < rect.width() {
            let strip =
                Rect::from_min_max(Pos2::new(rect.min.x + covered[0], rect.min.y), rect.max);
            painter.rect_filled(strip, 0.0, Color32::BLACK);
        }
        if covered[1] < rect.height() {
            let strip = Rect::from_min_max(
                Pos2::new(rect.min.x, rect.min.y + covered[1]),
                Pos2::new(rect.min.x + covered[0], rect.max.y),
            );
            painter.rect_filled(strip, 0.0, Color32::BLACK);
        }
        if let Some((v, texture)) = view.and_then(|v| v.texture.map(|t| (v, t))) {
            // Exactly the view's pixels: the image covers size_px / downscale texels.
            let d = v.downscale.max(1) as f32;
            let shown = Vec2::new(size_px[0] as f32 / ppp, size_px[1] as f32 / ppp);
            let uv = Rect::from_min_max(
                Pos2::ZERO,
                Pos2::new(
                    (size_px[0] as f32 / d / v.size[0] as f32).min(1.0),
                    (size_px[1] as f32 / d / v.size[1] as f32).min(1.0),
                ),
            );
            painter.image(
                texture,
                Rect::from_min_size(rect.min, shown),
                uv,
                Color32::WHITE,
            );
        }
        let mods = ui.input(|i| i.modifiers);
        let primary = resp.dragged_by(egui::PointerButton::Primary);
        let middle = resp.dragged_by(egui::PointerButton::Middle);
        self.camera_drag = primary || middle;
        if primary || middle {
            let d = resp.drag_delta() * ppp;
            if middle || mods.shift {
                self.camera = pan(&self.camera, f64::from(d.x), f64::from(d.y));
            } else {
                self.camera = orbit(&self.camera, f64::from(d.x), f64::from(d.y));
            }
        }
        if resp.hovered() {
            let notches: f64 = ui.input(|i| {
                i.events
                    .iter()
                    .map(|e| match e {
                        egui::Event::MouseWheel { unit, delta, .. } => match unit {
                            egui::MouseWheelUnit::Point => f64::from(delta.y) / 50.0,
                            _ => f64::from(delta.y),
                        },
                        _ => 0.0,
                    })
                    .sum()
            });
            if notches != 0.0 {
                self.camera = zoom(&self.camera, notches, self.diagonal());
                self.last_wheel = Some(Instant::now());
            }
        }
        rect
    }

    fn help(&mut self, ui: &egui::Ui) {
        egui::Window::new("voxmix keys")
            .collapsible(false)
            .anchor(egui::Align2::CENTER_CENTER, Vec2::ZERO)
            .show(ui.ctx(), |ui| {
                egui::Grid::new("keys").show(ui, |ui| {
                    for (k, what) in HELP {
                        ui.label(*k);
                        ui.label(*what);
                        ui.end_row();
                    }
                });
                if ui.button("Close (F1)").clicked() {
                    self.show_help = false;
                }
            });
    }
}

/// How long an ETF is hovered before the 3D view highlights it: passing over ETFs on the way
/// elsewhere does not start a render each.
pub const HOVER_DWELL: Duration = Duration::from_millis(350);

/// Factor on the opacity of the other ETFs while one is highlighted.
pub const HIGHLIGHT_DIM: f64 = 0.1;

/// `model` with component `i` highlighted: shown even when hidden, the other visible
/// components' opacities times [`HIGHLIGHT_DIM`], so the voxels `i` classifies stand out.
pub fn highlight_model(model: &Model, i: usize) -> Model {
    let mut m = model.clone();
    for (j, c) in m.components.iter_mut().enumerate() {
        if j == i {
            c.visible = true;
        } else {
            c.opacity *= HIGHLIGHT_DIM;
        }
    }
    m
}

/// The key and mouse bindings, as listed in the help overlay.
pub const HELP: &[(&str, &str)] = &[
    ("click", "select an ETF in the histogram"),
    ("drag inside", "move the ETF"),
    ("drag square handle", "scale the major / minor radius"),
    ("drag round handle", "rotate"),
    ("Ctrl+drag", "draw a new ETF"),
    ("right-click", "subdivide, recolour, duplicate, remove"),
    ("Delete", "remove the selected ETF"),
    ("arrows", "nudge one bin (Shift ×5, Alt ×0.2)"),
    ("Tab / Esc", "next ETF / deselect"),
    ("V / D / B", "toggle visibility / duplicate / subdivide"),
    ("H", "hide the background ETFs"),
    (
        "F / A",
        "fit K components anew / add N components (toolbar K, N; undo returns)",
    ),
    (
        "O",
        "visibility: each ETF's share of the 3D view (bars in the ETF list) and each bin's (magenta over the histogram)",
    ),
    (
        "L",
        "highlight the hovered ETF in the 3D view (others dimmed)",
    ),
    ("Ctrl+Z / Ctrl+Shift+Z, Ctrl+Y", "undo / redo"),
    ("Ctrl+S", "save the session"),
    ("Ctrl+O", "open a session of this volume"),
    ("drag in view", "orbit (Shift or middle button: pan)"),
    ("wheel", "zoom"),
    (
        "R / X Y Z",
        "reset camera / view along an axis (Shift: opposite)",
    ),
    (
        ", / . / Space",
        "time series: previous / next step, play or pause",
    ),
    ("F1", "this help"),
    ("Ctrl+Q", "quit"),
];

fn gesture_edit(g: &Gesture, p1: [f64; 2]) -> Option<Edit> {
    match g {
        Gesture::Widget {
            part,
            name,
            start,
            p0,
        } => {
            let i = crate::explore::find_component(start, name)?;
            drag_edit(*part, name, &start.components[i], *p0, p1)
        }
        Gesture::Insert { start, p0 } => insert_edit(start.components.len(), *p0, p1),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gmm::model::{Component, FeatureSpace};

    fn model() -> Model {
        let c = |name: &str, mean: [f64; 2], visible: bool| Component {
            name: name.into(),
            weight: 1.0 / 3.0,
            mean,
            covariance: [[0.01, 0.0], [0.0, 0.01]],
            color: [0.5, 0.5, 0.5],
            opacity: 0.4,
            visible,
        };
        Model {
            format: crate::gmm::model::MODEL_FORMAT.into(),
            version: crate::gmm::model::MODEL_VERSION,
            feature_space: FeatureSpace::value_gradient([0.0, 1.0], 1.0),
            components: vec![
                c("a", [0.2, 0.2], true),
                c("b", [0.5, 0.5], true),
                c("c", [0.8, 0.2], false),
            ],
            fit: None,
        }
    }

    /// The overlay: transparent where nothing is visible, alpha 0.9 at the peak and 0.25 at
    /// the faintest lit bin (rising with the visibility in between), row 0 the highest
    /// gradient bin; the grey counts have r = g = b.
    #[test]
    fn the_visibility_overlay_marks_every_lit_bin_and_peaks_at_the_most_visible() {
        // 3 × 2 bins, x + 3·y: the top row (y = 1) is image row 0.
        let v = [0.0, 1e-9, 0.5, 1e-3, 0.0, 0.05];
        let img = bin_visibility_image(&v, [3, 2]);
        let a = |x: usize, y: usize| img.pixels[x + 3 * (1 - y)].a();
        assert_eq!(a(0, 0), 0);
        assert_eq!(a(1, 1), 0);
        assert_eq!(a(2, 0), (0.9f64 * 255.0).round() as u8);
        assert!((64..=66).contains(&a(1, 0)), "faintest {}", a(1, 0));
        assert!(a(1, 0) < a(0, 1) && a(0, 1) < a(2, 1) && a(2, 1) < a(2, 0));
        let c = img.pixels[2 + 3];
        assert!(c.r() > c.g() && c.b() > c.g(), "magenta: {c:?}");
        let h = Histogram2D::from_points(&[[0.1, 0.1], [0.1, 0.1], [0.9, 0.9]], [2, 2]);
        for p in histogram_image(&h, true).pixels {
            assert!(p.r() == p.g() && p.g() == p.b() || p == Color32::from_rgb(12, 12, 16));
        }
    }

    #[test]
    fn highlight_shows_one_etf_and_dims_the_others() {
        let m = model();
        let h = highlight_model(&m, 2);
        assert!(
            h.components[2].visible,
            "a hidden ETF is shown while highlighted"
        );
        assert_eq!(h.components[2].opacity, 0.4);
        for j in 0..2 {
            assert_eq!(h.components[j].opacity, 0.4 * HIGHLIGHT_DIM);
            assert_eq!(h.components[j].visible, m.components[j].visible);
            assert_eq!(h.components[j].mean, m.components[j].mean);
        }
    }

    #[test]
    fn highlight_follows_the_hover_after_the_dwell_only_when_enabled() {
        let m = model();
        let mut e = Explorer::new(
            &m,
            Histogram2D::new([8, 8]),
            Normalization {
                vmin: 0.0,
                vmax: 1.0,
                gmax: 1.0,
                y_range: None,
            },
            PathBuf::from("v.nrrd"),
            [10.0; 3],
        );
        let t0 = Instant::now();
        e.hover = Some(1);
        e.update_highlight(t0 + HOVER_DWELL);
        assert_eq!(*e.display_model(), m, "off by default");
        e.highlight = true;
        e.update_highlight(t0);
        assert_eq!(*e.display_model(), m, "not before the dwell");
        assert!(e.hover_dwell_left().is_some());
        e.update_highlight(t0 + HOVER_DWELL);
        assert_eq!(*e.display_model(), highlight_model(&m, 1));
        assert_eq!(e.hover_dwell_left(), None);
        // Another ETF restarts the dwell; leaving restores the model; the session keeps the
        // document's model throughout.
        e.hover = Some(0);
        e.update_highlight(t0 + HOVER_DWELL);
        assert_eq!(*e.display_model(), m);
        e.update_highlight(t0 + HOVER_DWELL * 3);
        assert_eq!(*e.display_model(), highlight_model(&m, 0));
        assert_eq!(e.session().model, m);
        e.hover = None;
        e.update_highlight(t0 + HOVER_DWELL * 4);
        assert_eq!(*e.display_model(), m);
    }

    fn explorer(volume: &Path) -> Explorer {
        let norm = Normalization {
            vmin: 0.0,
            vmax: 1.0,
            gmax: 1.0,
            y_range: None,
        };
        Explorer::new(
            &model(),
            Histogram2D::new([8, 8]),
            norm,
            volume.to_path_buf(),
            [1.0; 3],
        )
    }

    #[test]
    fn open_session_takes_a_matching_session_and_refuses_others_unchanged() {
        let d = tempfile::tempdir().expect("tempdir");
        let vol = d.path().join("v.nrrd");
        std::fs::write(&vol, b"x").expect("volume stand-in");
        // A session with one edit and another camera, as Ctrl+S writes it.
        let mut a = explorer(&vol);
        a.apply(Edit::Remove {
            component: "b".into(),
        });
        a.camera.position[2] += 1.5;
        let good = d.path().join("good.json");
        a.session().save(&good).expect("save");
        let mut b = explorer(&vol);
        b.apply(Edit::Remove {
            component: "a".into(),
        });
        b.open_session(&good).expect("opens");
        assert_eq!(b.history.model(), a.history.model());
        assert_eq!(b.history.edits(), a.history.edits());
        assert_eq!(b.camera, a.camera);
        assert_eq!(b.session_path.as_deref(), Some(good.as_path()));
        // Refused, nothing changed: another volume, another feature space, a damaged file.
        let before = (
            b.history.model().clone(),
            b.history.edits(),
            b.session_path.clone(),
        );
        let mut s = a.session();
        s.volume = d.path().join("other.nrrd");
        let other = d.path().join("other.json");
        s.save(&other).expect("save");
        let e = b.open_session(&other).expect_err("other volume");
        assert!(
            e.contains("a session of") && e.contains("other.json"),
            "{e}"
        );
        let mut s = a.session();
        s.model.feature_space = FeatureSpace::value_gradient([0.0, 2.0], 1.0);
        s.fitted.feature_space = s.model.feature_space.clone();
        let space = d.path().join("space.json");
        s.save(&space).expect("save");
        let e = b.open_session(&space).expect_err("other feature space");
        assert!(
            e.contains("space.json") && e.contains("feature space"),
            "{e}"
        );
        let damaged = d.path().join("damaged.json");
        std::fs::write(&damaged, b"{\"format\": \"voxmix-session\",").expect("write");
        let e = b.open_session(&damaged).expect_err("damaged");
        assert!(e.contains("damaged.json"), "{e}");
        assert_eq!(
            (
                b.history.model().clone(),
                b.history.edits(),
                b.session_path.clone()
            ),
            before
        );
    }
}
