//! The `voxmix` command line, on top of the library: one file per command, shared flags in
//! [`args`]. Everything that parses arguments, prints, times or runs a peer lives here; the
//! library never sees `clap` or `anyhow`.
//!
//! Every command returns `anyhow::Result`; [`main`] prints the error chain on one line
//! (`voxmix: error: …`) and exits with status 1, so scripts see a cause and never a panic.

mod args;
mod bench;
mod common;
mod convert;
mod devices;
mod dist;
mod edit;
mod fit;
mod histogram;
mod info;
mod render;
mod series;
mod view;

use clap::{Parser, Subcommand};

use common::Global;

/// voxmix: explore volumes with Gaussian mixtures and elliptical transfer functions.
#[derive(Parser, Debug)]
#[command(name = "voxmix", version, about, long_about = None)]
struct Cli {
    #[command(flatten)]
    global: Global,
    #[command(subcommand)]
    command: Command,
}

/// Subcommands.
#[derive(Subcommand, Debug)]
pub enum Command {
    /// List Vulkan devices with the limits voxmix respects.
    Devices,
    /// Dims, type, spacing, value range and memory needs of a volume.
    Info(info::InfoArgs),
    /// Write a volume as an OME-Zarr image with a multiscale pyramid (streamed).
    Convert(convert::ConvertArgs),
    /// The 2D feature histogram (value × gradient magnitude) as a PNG.
    Histogram(histogram::HistogramArgs),
    /// Fit a Gaussian mixture (greedy EM) and write a model file.
    Fit(fit::FitArgs),
    /// Ray-cast a volume with the ETFs of a model to a PNG.
    Render(render::RenderArgs),
    /// Apply an edit list (ETF operations) to a model file.
    Edit(edit::EditArgs),
    /// Benchmarks: error against run time, with peers measured in the same run.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Time series: fit every step (individually or incrementally), render, score.
    Series(series::SeriesArgs),
    /// The interactive explorer: a window with the 3D view, the histogram and its ETF widgets.
    View(view::ViewArgs),
}

/// Runs the command line; returns the process exit code.
pub(crate) fn main() -> i32 {
    // `voxmix render --session S.json` takes the volume from the session, `voxmix view
    // --series GLOB` its steps from the pattern.
    let cmd = <Cli as clap::CommandFactory>::command()
        .mut_subcommand("render", |c| {
            c.mut_arg("volume", |a| {
                a.required(false)
                    .required_unless_present("session")
                    .default_value("-")
            })
        })
        .mut_subcommand("view", |c| {
            c.mut_arg("volume", |a| {
                a.required(false)
                    .required_unless_present("series")
                    .default_value("-")
            })
        });
    let cli = match <Cli as clap::FromArgMatches>::from_arg_matches(&cmd.get_matches()) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    let level = match cli.global.verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let _ = env_logger::Builder::from_env(env_logger::Env::default().default_filter_or(level))
        .format_timestamp(None)
        .try_init();
    // Reject a malformed --device before any work, whatever the subcommand.
    if let Err(e) = cli.global.device_choice() {
        eprintln!("voxmix: error: {}", one_line(&e));
        return 1;
    }
    let world = match dist::World::start() {
        Ok(w) => w,
        Err(e) => {
            eprintln!("voxmix: error: {}", one_line(&e));
            return 1;
        }
    };
    let comm = world.comm();
    if comm.size() > 1 {
        let r = match &cli.command {
            Command::Fit(a) => dist::fit(&cli.global, a, comm),
            Command::Render(a) => dist::render(&cli.global, a, comm),
            Command::Series(a) => series::run_distributed(&cli.global, a, comm),
            _ => Err(anyhow::anyhow!(
                "only `fit`, `render` and `series fit` run distributed; run this command without mpirun"
            )),
        };
        return match r {
            Ok(()) => 0,
            Err(e) => {
                // One write per line, so that the ranks' lines do not interleave.
                let line = format!(
                    "voxmix: error (rank {} of {}): {}\n",
                    comm.rank(),
                    comm.size(),
                    one_line(&e)
                );
                let _ = std::io::Write::write_all(&mut std::io::stderr(), line.as_bytes());
                world.abort(1);
                1
            }
        };
    }
    let r = match &cli.command {
        Command::Devices => devices::run(),
        Command::Info(a) => info::run(a),
        Command::Convert(a) => convert::run(a),
        Command::Histogram(a) => histogram::run(&cli.global, a),
        Command::Fit(a) => fit::run(&cli.global, a),
        Command::Render(a) => render::run(&cli.global, a),
        Command::Edit(a) => edit::run(a),
        Command::Bench(b) => bench::run(&cli.global, b),
        Command::Series(a) => series::run(&cli.global, a),
        Command::View(a) => view::run(&cli.global, a),
    };
    match r {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("voxmix: error: {}", one_line(&e));
            1
        }
    }
}

/// The error chain on one line, without repeating causes that a message already quotes.
fn one_line(e: &anyhow::Error) -> String {
    let mut msg = String::new();
    for part in e.chain() {
        let p = part.to_string();
        if msg.contains(&p) {
            continue;
        }
        if !msg.is_empty() {
            msg.push_str(": ");
        }
        msg.push_str(&p);
    }
    msg.replace('\n', " ")
}
