//! `voxmix bench em` and `voxmix bench render`: error against run time, measured in one run on
//! one machine, with the peers (scikit-learn, VTK) called as subprocesses in the same run.
//!
//! Every row records the device that produced it. GPU times come from Vulkan timestamp
//! queries; wall times from `Instant`. On lavapipe, GPU time is CPU time: compare ratios
//! measured in the same run, never absolute numbers across machines.
//!
//! [`em`] and [`render`] run the measurements, [`peers`] runs scikit-learn and VTK,
//! [`report`] writes the tables (JSON, Markdown) and plots (SVG).

mod em;
mod peers;
mod render;
mod report;

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::Subcommand;

use crate::app::Cli;
use voxmix::volume::{self, OpenOptions, Volume};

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
pub(crate) fn run(cli: &Cli, b: &BenchCommand) -> Result<()> {
    match b {
        BenchCommand::Em(a) => em::run(cli, a),
        BenchCommand::Render(a) => render::run(cli, a),
    }
}

/// The shared data folder beside the repository, where the default benchmark volumes live
/// (benchmarks only; tests never read it).
fn shared_data() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data"))
}

/// A comma-separated list of numbers.
fn parse_list<T: std::str::FromStr>(s: &str, what: &str) -> Result<Vec<T>> {
    s.split(',')
        .map(|x| {
            x.trim()
                .parse::<T>()
                .map_err(|_| anyhow::anyhow!("{what}: `{x}` is not a number"))
        })
        .collect()
}

/// `WxH`.
fn parse_size(s: &str) -> Result<(u32, u32)> {
    let v: Vec<u32> = s
        .split(['x', 'X'])
        .map(|x| x.trim().parse::<u32>())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow::anyhow!("size `{s}`: expected WxH"))?;
    match v.as_slice() {
        [w, h] if *w > 0 && *h > 0 => Ok((*w, *h)),
        _ => bail!("size `{s}`: expected WxH"),
    }
}

/// Opens a benchmark volume with default options.
fn open(p: &Path) -> Result<Volume> {
    Ok(volume::open(p, &OpenOptions::default())?)
}
