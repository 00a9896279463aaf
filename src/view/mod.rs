//! The explorer's interaction logic, free of the GPU: what the window's widgets do, as pure
//! functions of the document, so that the same code drives the mouse, scripts and tests.
//!
//! ```text
//! pointer (window pixels) ──geometry (HistFrame, hit_test)──► Hit { component, part }
//!         │                                                       │
//!         └──────────── drag (p₀, p₁ in feature coordinates) ◄────┘
//!                          │ one `Edit` per gesture, applied to the model at the gesture's start
//!                          ▼
//!                 history (edit list since the fit, exact undo/redo) ──► session (JSON)
//! schedule: resolution of the next frame from the last frame's time and the interaction state
//! camera: orbit, pan, zoom of a SPEC camera
//! script: timed input events, positions in pixels or relative to named targets
//! ui: the egui panels (histogram, ETF list, toolbar, status), drawing into `egui` only
//! ```
//!
//! Only `ui` knows egui; nothing here knows Vulkan (the window loop hands `ui` a
//! `egui::TextureId` for the ray-cast image).

pub mod camera;
pub mod drag;
pub mod geometry;
pub mod history;
pub mod schedule;
pub mod script;
pub mod session;
pub mod ui;
