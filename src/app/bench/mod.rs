//! `voxmix bench em` and `voxmix bench render`: error against run time, measured in one run on
//! one machine, with the peers (scikit-learn, VTK) called as subprocesses in the same run.
//!
//! Every row records the device that produced it. GPU times come from Vulkan timestamp
//! queries; wall times from `Instant`. On lavapipe, GPU time is CPU time: compare ratios
//! measured in the same run, never absolute numbers across machines.
//!
//! [`em`] and [`render`] run the measurements, [`peers`] runs scikit-learn and VTK,
//! [`inputs`] finds and opens the volumes, [`report`] writes the tables (JSON, Markdown) and plots (SVG).

mod em;
mod inputs;
mod peers;
mod render;
mod report;

use anyhow::Result;
use clap::Subcommand;

use crate::app::common::Global;

/// `voxmix bench …`.
#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// EM methods: error (exact log-likelihood gap) against run time, scikit-learn as peer.
    Em(em::BenchEmArgs),
    /// Ray casting: error against run time, frame time vs ETF count and volume size, VTK as peer.
    Render(render::BenchRenderArgs),
}

/// `voxmix bench …`.
///
/// # Errors
/// Any failure, naming the file or peer.
pub(crate) fn run(cli: &Global, b: &BenchCommand) -> Result<()> {
    match b {
        BenchCommand::Em(a) => em::run(cli, a),
        BenchCommand::Render(a) => render::run(cli, a),
    }
}
