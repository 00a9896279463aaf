//! `voxmix series fit | render | score`: time-varying volumes (`docs/series.md`).

mod fit;
pub(crate) mod render;
mod score;

use anyhow::Result;
use clap::{Args, Subcommand};

use crate::app::common::Global;

/// `voxmix series …`.
#[derive(Args, Debug)]
pub struct SeriesArgs {
    #[command(subcommand)]
    pub command: SeriesCommand,
}

/// Series subcommands.
#[derive(Subcommand, Debug)]
pub enum SeriesCommand {
    /// Fit every step of a series (incremental by default, or --individual).
    Fit(fit::SeriesFitArgs),
    /// Render every step with its model, optionally with an edit propagated from one step.
    Render(render::SeriesRenderArgs),
    /// Balanced accuracy per step of model folders against a ground-truth label series.
    Score(score::SeriesScoreArgs),
}

/// `voxmix series …`.
///
/// # Errors
/// Any failure, naming the file or flag.
/// `mpirun -np N voxmix series …`: only `series fit` runs distributed.
///
/// # Errors
/// Other series commands, and any failure.
pub(crate) fn run_distributed(
    cli: &Global,
    a: &SeriesArgs,
    comm: &dyn voxmix::dist::Comm,
) -> Result<()> {
    match &a.command {
        SeriesCommand::Fit(f) => fit::run_distributed(cli, f, comm),
        _ => anyhow::bail!(
            "of the series commands only `series fit` runs distributed; run this one without mpirun"
        ),
    }
}

pub(crate) fn run(cli: &Global, a: &SeriesArgs) -> Result<()> {
    match &a.command {
        SeriesCommand::Fit(f) => fit::run(cli, f),
        SeriesCommand::Render(r) => render::run(cli, r),
        SeriesCommand::Score(r) => score::run(cli, r),
    }
}
