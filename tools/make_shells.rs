//! `voxmix-make-shells`: the paper's Fig. 6 synthetic time series — concentric spherical
//! shells with smooth boundaries and mild seeded noise, whose centre moves and whose inner
//! shell values converge (see `voxmix::series::synth`).
//!
//! Writes into `-o DIR`: `shells_tNNN.nrrd` (float32, gzip NRRD), `labels_tNNN.nrrd` (uint8:
//! 0 background, 1..3 shells by the voxel centre's radius) and `series.json` (the spec and
//! per step the centre, radii and values). Every file is written atomically.

use std::path::PathBuf;

use anyhow::{bail, Context as _, Result};
use clap::Parser;
use voxmix::series::synth::{shells_step, write_nrrd, ShellsSpec};

/// Generate the concentric-shells time series.
#[derive(Parser, Debug)]
#[command(name = "voxmix-make-shells", version, about)]
struct Args {
    /// Edge length in voxels (cubic volume).
    #[arg(long, default_value_t = 128)]
    size: usize,
    /// Number of time steps.
    #[arg(long, default_value_t = 40)]
    steps: usize,
    /// Noise seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Noise standard deviation (value units; shell values lie in [0, 0.9]).
    #[arg(long, default_value_t = 0.01)]
    noise: f64,
    /// Noise standard deviation at the last step (linear in between; default: --noise).
    /// Growing noise widens every class over time: the case for coherent propagation.
    #[arg(long)]
    noise_end: Option<f64>,
    /// Boundary half-width of the tanh profile, in voxels.
    #[arg(long, default_value_t = 1.5)]
    width: f64,
    /// Output folder (created).
    #[arg(short, long)]
    output: PathBuf,
}

fn run(a: &Args) -> Result<()> {
    if a.size < 4 || a.steps == 0 {
        bail!("--size must be at least 4 and --steps at least 1");
    }
    if !(a.noise >= 0.0 && a.noise.is_finite() && a.width > 0.0 && a.width.is_finite()) {
        bail!("--noise must be ≥ 0 and --width > 0");
    }
    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("{}: cannot create the folder", a.output.display()))?;
    let mut spec = ShellsSpec::new(a.size, a.steps, a.seed);
    spec.noise = a.noise;
    if let Some(e) = a.noise_end {
        if !(e >= 0.0 && e.is_finite()) {
            bail!("--noise-end must be ≥ 0");
        }
        spec.noise_end = Some(e);
    }
    spec.width = a.width;
    let mut truths = Vec::new();
    for t in 0..a.steps {
        let (v, l, truth) = shells_step(&spec, t);
        let pv = a.output.join(format!("shells_t{t:03}.nrrd"));
        write_nrrd(&pv, &v, true).with_context(|| format!("{}: cannot write", pv.display()))?;
        let pl = a.output.join(format!("labels_t{t:03}.nrrd"));
        write_nrrd(&pl, &l, true).with_context(|| format!("{}: cannot write", pl.display()))?;
        truths.push(truth);
    }
    let doc = serde_json::json!({
        "format": "voxmix-shells", "version": 1, "spec": spec,
        "labels": {"0": "background", "1": "inner ball (r < R1)", "2": "shell R1 ≤ r < R2", "3": "shell R2 ≤ r < R3"},
        "steps": truths,
    });
    let p = a.output.join("series.json");
    voxmix::io::write_atomic(&p, &serde_json::to_vec_pretty(&doc)?)
        .with_context(|| format!("{}: cannot write", p.display()))?;
    println!("{} steps of {}³ -> {}", a.steps, a.size, a.output.display());
    Ok(())
}

fn main() {
    let a = Args::parse();
    if let Err(e) = run(&a) {
        eprintln!("voxmix-make-shells: error: {e:#}");
        std::process::exit(1);
    }
}
