//! `voxmix series fit`: individual or incremental classification of a time series
//! (`docs/series.md`), one model file per step plus an `index.json`.
//!
//! Output folder: `step_NNN.json` (model files, `docs/model.md`, NNN = index in the whole series,
//! zero-padded to 3 digits or more) and `index.json`:
//! `{"format": "voxmix-series-fit", "version": 1, "method": "incremental"|"individual",
//! "memory", "interval": [a, b], "start", "normalization": {vmin, vmax, gmax},
//! "sources": [every step's file], "steps": [{"step", "source", "model", "log_likelihood_per_voxel",
//! "iterations", "converged", "from_step", "dying_components", "seconds", "peak_rss_bytes" (the
//! process's peak RSS after that step),
//! "individual": {"loglik", "iterations", "converged"} (with --compare), "gap"}],
//! "gap_threshold", "suggested_boundaries"}`. All files are written atomically after every
//! step has been fitted, so a failed run leaves no index.

use std::path::PathBuf;

use anyhow::{bail, Context as _, Result};
use clap::Args;

use crate::app::args::{AxisArgs, EmArgs, InvalidArgs, RawArgs, XAxis, YAxis};
use crate::app::common::{finish_gpu, maybe_gpu, peak_rss_bytes, Global};
use voxmix::features::pair::AxisScale;
use voxmix::gmm::model::Model;
use voxmix::series::{self, Init, Series, SeriesFitOptions, DEFAULT_GAP_THRESHOLD};

/// `voxmix series fit`.
#[derive(Args, Debug)]
pub struct SeriesFitArgs {
    /// The series: a folder of volumes (natural file-name order), a glob pattern such as
    /// 'data/gs_v_t*.raw' (quote it), or a 4D NIfTI/NRRD/MetaImage file.
    pub series: PathBuf,
    /// Layout of raw steps and a spacing override.
    #[command(flatten)]
    pub raw: RawArgs,
    /// NaN/Inf voxels and the mask (one for every step).
    #[command(flatten)]
    pub invalid: InvalidArgs,
    /// The feature space: `--y value:SERIES` pairs every step with the same step of a
    /// second series (a folder, a quoted glob or a 4D file) in a two-variable space
    /// (docs/features.md#two-variable-spaces); the x axis is the series' values.
    #[command(flatten)]
    pub axes: AxisArgs,
    /// Steps to fit: A..B (half-open), A..=B, A.. or ..B (default: all).
    #[arg(long, value_name = "A..B")]
    pub interval: Option<String>,
    /// Start step of incremental classification (default: the interval's first).
    #[arg(long)]
    pub start: Option<usize>,
    /// Components (greedy EM on the start step, or on every step with --individual).
    #[arg(
        short = 'k',
        long = "components",
        value_name = "K",
        conflicts_with = "init"
    )]
    pub k: Option<usize>,
    /// Start from this model (refined by EM on the start step).
    #[arg(long, value_name = "MODEL.json")]
    pub init: Option<PathBuf>,
    /// Independent greedy fit per step instead of incremental classification.
    #[arg(long)]
    pub individual: bool,
    /// Incremental runs: also fit each step individually, record the log-likelihood gap
    /// and suggest interval boundaries.
    #[arg(long, conflicts_with = "individual")]
    pub compare: bool,
    /// Memory λ ∈ [0, 1] of incremental EM (1: the paper; 0: EM warm-started from t−1).
    #[arg(long, default_value_t = 1.0)]
    pub memory: f64,
    #[command(flatten)]
    pub em: EmArgs,
    /// Gap (individual − incremental log-likelihood, nats/voxel) above which a step is a
    /// suggested interval boundary.
    #[arg(long, default_value_t = DEFAULT_GAP_THRESHOLD)]
    pub gap_threshold: f64,
    /// Output folder (created): step_NNN.json and index.json.
    #[arg(short, long, value_name = "MODELS_DIR")]
    pub output: PathBuf,
}

/// Parses `A..B`, `A..=B`, `A..`, `..B` against a series of `n` steps (half-open result).
///
/// # Errors
/// Malformed text.
pub fn parse_interval(s: &str, n: usize) -> Result<std::ops::Range<usize>> {
    let bad = || {
        anyhow::anyhow!(
            "--interval: expected A..B (half-open), A..=B, A.. or ..B with step indices, got `{s}`"
        )
    };
    let (a, b, incl) = if let Some((a, b)) = s.split_once("..=") {
        (a, b, true)
    } else if let Some((a, b)) = s.split_once("..") {
        (a, b, false)
    } else {
        return Err(bad());
    };
    let num = |x: &str| -> Result<Option<usize>> {
        let x = x.trim();
        if x.is_empty() {
            Ok(None)
        } else {
            x.parse().map(Some).map_err(|_| bad())
        }
    };
    let a = num(a)?.unwrap_or(0);
    let b = match (num(b)?, incl) {
        (Some(b), true) => b + 1,
        (Some(b), false) => b,
        (None, true) => return Err(bad()),
        (None, false) => n,
    };
    Ok(a..b)
}

fn bar(len: usize, prefix: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(len as u64);
    pb.set_style(
        indicatif::ProgressStyle::with_template("{prefix} [{elapsed}] {bar:30} {pos}/{len} {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    pb.set_prefix(prefix.to_string());
    pb
}

/// The y series of a two-variable series fit and its scale (`None`: value × gradient).
type YSeries = Option<(Series, AxisScale)>;

/// The series of the flags' feature space: the x series (the input's values, or a flow
/// quantity of each step's vector field), the y series of a two-variable space with its
/// scale (`None`: y is the gradient magnitude of x), and the model files' axis names.
///
/// # Errors
/// Axes that series fits do not take; reader errors; series of different lengths.
fn open_series(
    a: &SeriesFitArgs,
    opts: &voxmix::volume::OpenOptions,
) -> Result<(Series, YSeries, [String; 2])> {
    let x = a.axes.resolve(None)?;
    let y = a.axes.resolve_y(None)?;
    let open = |q: &XAxis| -> Result<(Series, String)> {
        Ok(match q {
            XAxis::Value => (Series::open(&a.series, opts)?, "value".to_string()),
            XAxis::Flow(fq, field) => {
                let (s, name) = Series::open_flow(&a.series, opts, *fq, field.clone())?;
                (s, format!("{}:{name}", fq.name()))
            }
            XAxis::Other(spec) => {
                let s = Series::open(std::path::Path::new(spec), opts)
                    .with_context(|| format!("value:{spec}: the series"))?;
                (s, format!("value:{spec}"))
            }
        })
    };
    if matches!(x, XAxis::Other(_)) {
        bail!("--x value:SERIES: the x axis of a series fit is the series' values or a flow quantity of its steps; give the other series as --y value:SERIES");
    }
    let (xs, xn) = open(&x)?;
    let (ys, yn) = match &y {
        YAxis::Gradient => return Ok((xs, None, [xn, "gradient_magnitude".into()])),
        YAxis::Of(q) => {
            let (ys, yn) = open(q)?;
            (Some((ys, q.scale())), yn)
        }
    };
    if let Some((s, _)) = &ys {
        if s.len() != xs.len() {
            bail!(
                "{} has {} steps and the y series {yn} has {}; a two-variable series needs one y step per x step",
                a.series.display(),
                xs.len(),
                s.len()
            );
        }
    }
    Ok((xs, ys, [xn, yn]))
}

/// The series of the flags' feature space ([`open_series`]) and the fit options.
type Opened = (Series, YSeries, SeriesFitOptions);

/// The series and the fit options of the flags.
fn options(a: &SeriesFitArgs) -> Result<Opened> {
    let mut opts = a.raw.options()?;
    a.invalid.apply(&mut opts);
    let (s, ys, axes) = open_series(a, &opts)?;
    let n = s.len();
    let interval = match &a.interval {
        Some(t) => parse_interval(t, n)?,
        None => 0..n,
    };
    let start = a.start.unwrap_or(interval.start);
    let init = match (&a.k, &a.init) {
        (Some(k), None) => Init::K(*k),
        (None, Some(p)) => Init::Model(Box::new(Model::load(p)?)),
        (None, None) => bail!("give the component count -k K or a start model --init MODEL.json"),
        (Some(_), Some(_)) => bail!("-k and --init exclude each other"),
    };
    let p = a.em.params(init_k(&init));
    let o = SeriesFitOptions {
        interval: interval.clone(),
        start,
        init,
        individual: a.individual,
        compare: a.compare,
        memory: a.memory,
        method: a.em.method.into(),
        bins: a.em.bins()?,
        params: p.check()?,
        workgroups: a.em.workgroups,
        gap_threshold: a.gap_threshold,
        axes,
    };
    Ok((s, ys, o))
}

/// `voxmix series fit`.
pub(crate) fn run(cli: &Global, a: &SeriesFitArgs) -> Result<()> {
    let (s, ys, o) = options(a)?;
    let n = s.len();
    let ctx = maybe_gpu(cli)?;
    let norm = match &ys {
        None => {
            let pb = bar(2 * n, "normalization");
            let norm = series::shared_normalization(&s, ctx.as_ref(), &mut |_, _| pb.inc(1))?;
            pb.finish_and_clear();
            norm
        }
        Some((y, scale)) => {
            let pb = bar(n, "normalization");
            let norm = series::pair_normalization(&s, y, *scale, &mut |_| pb.inc(1))?;
            pb.finish_and_clear();
            norm
        }
    };
    // After the normalization pass, which checks every step: a bad series writes nothing.
    std::fs::create_dir_all(&a.output)
        .with_context(|| format!("{}: cannot create the output folder", a.output.display()))?;
    let pb = bar(o.interval.len(), "fit");
    // Peak RSS after each step: flat after the first steps when memory is O(one step).
    let mut rss: Vec<(usize, Option<u64>)> = Vec::new();
    let mut on_step = |sf: &series::StepFit| {
        rss.push((sf.step, peak_rss_bytes()));
        pb.inc(1);
        pb.set_message(format!(
            "step {}: {:.4} nats/voxel, {} iterations",
            sf.step, sf.loglik, sf.iterations
        ));
    };
    let mut progress = |_: &voxmix::gmm::Progress| std::ops::ControlFlow::Continue(());
    let fit = match &ys {
        None => series::fit_series(
            &s,
            ctx.as_ref(),
            &o,
            Some(norm),
            &mut on_step,
            &mut progress,
        ),
        Some((y, scale)) => series::fit_pair_series(
            &s,
            y,
            ctx.as_ref(),
            &o,
            norm,
            *scale,
            &mut on_step,
            &mut progress,
        ),
    };
    pb.finish_and_clear();
    let fit = fit?;
    if let Some(c) = &ctx {
        finish_gpu(c)?;
    }
    let device = ctx
        .as_ref()
        .map(|c| c.info().name.clone())
        .unwrap_or_else(|| "cpu (f64)".into());
    write_series(a, &s, &o, &fit, &rss, &device)
}

/// Writes the step models and `index.json` of a finished series fit and prints the steps.
fn write_series(
    a: &SeriesFitArgs,
    s: &Series,
    o: &SeriesFitOptions,
    fit: &series::SeriesFit,
    rss: &[(usize, Option<u64>)],
    device: &str,
) -> Result<()> {
    let n = s.len();
    let (interval, start) = (o.interval.clone(), o.start);
    let width = format!("{}", n.saturating_sub(1)).len().max(3);
    let mut steps = Vec::new();
    for sf in &fit.steps {
        let name = format!("step_{:0width$}.json", sf.step);
        sf.model.save(&a.output.join(&name))?;
        let mut e = serde_json::json!({
            "step": sf.step, "source": sf.source, "model": name,
            "log_likelihood_per_voxel": sf.loglik, "iterations": sf.iterations,
            "converged": sf.converged, "from_step": sf.from, "seconds": sf.seconds,
        });
        if let Some((_, Some(r))) = rss.iter().find(|(t, _)| *t == sf.step) {
            e["peak_rss_bytes"] = serde_json::json!(r);
        }
        if !sf.dying.is_empty() {
            e["dying_components"] = serde_json::json!(sf.dying);
        }
        if let Some(i) = &sf.individual {
            e["individual"] = serde_json::json!(i);
            e["gap"] = serde_json::json!(sf.gap());
        }
        steps.push(e);
    }
    let index = serde_json::json!({
        "format": "voxmix-series-fit", "version": 1,
        "method": if a.individual { "individual" } else { "incremental" },
        "memory": if a.individual { serde_json::Value::Null } else { a.memory.into() },
        "data": o.method.name(),
        "interval": [interval.start, interval.end], "start": start,
        "normalization": fit.norm,
        "axes": o.axes,
        "sources": (0..n).map(|t| s.step_name(t)).collect::<Vec<_>>(),
        "device": device,
        "steps": steps,
        "gap_threshold": a.gap_threshold,
        "suggested_boundaries": fit.boundaries,
    });
    let idx = a.output.join("index.json");
    voxmix::io::write_atomic(&idx, &serde_json::to_vec_pretty(&index)?)
        .with_context(|| format!("{}: cannot write", idx.display()))?;
    for sf in &fit.steps {
        let extra = match sf.individual.as_ref() {
            Some(i) => format!(
                "  individual {:.5} ({} it.)  gap {:+.5}",
                i.loglik,
                i.iterations,
                i.loglik - sf.loglik
            ),
            None => String::new(),
        };
        println!(
            "step {:>3}: {:.5} nats/voxel, {:>4} iterations{}{}",
            sf.step,
            sf.loglik,
            sf.iterations,
            if sf.converged { "" } else { " (NOT converged)" },
            extra
        );
    }
    if !fit.boundaries.is_empty() {
        println!(
            "suggested interval boundaries (gap > {} nats/voxel): {:?}",
            a.gap_threshold, fit.boundaries
        );
    }
    if let Some(r) = peak_rss_bytes() {
        println!(
            "peak resident memory: {:.1} MiB",
            r as f64 / (1024.0 * 1024.0)
        );
    }
    println!("-> {}", a.output.display());
    Ok(())
}

fn init_k(i: &Init) -> usize {
    match i {
        Init::K(k) => *k,
        Init::Model(m) => m.components.len(),
    }
}

/// `mpirun -np N voxmix series fit …`: incremental fits go step after step with each step's
/// fit distributed over the ranks (`voxmix::dist::series`); `--individual` fits spread the
/// steps over the ranks (step t on rank (t − first) mod N), each fitted as one process fits
/// it. Rank 0 writes the same folder as one process. Every rank computes the shared
/// normalization itself (identical on all).
///
/// # Errors
/// Any failure of a step.
pub(crate) fn run_distributed(
    cli: &Global,
    a: &SeriesFitArgs,
    comm: &dyn voxmix::dist::Comm,
) -> Result<()> {
    let (s, ys, o) = options(a)?;
    if ys.is_some() || a.axes.resolve(None)? != XAxis::Value {
        bail!("a distributed series fit takes value × gradient features; derived axes and two-variable series are fitted in one process");
    }
    let ctx = crate::app::dist::rank_gpu(cli)?;
    if comm.rank() == 0 {
        std::fs::create_dir_all(&a.output)
            .with_context(|| format!("{}: cannot create the output folder", a.output.display()))?;
    }
    let norm = series::shared_normalization(&s, ctx.as_ref(), &mut |_, _| {})?;
    let n = comm.size();
    let device = ctx
        .as_ref()
        .map(|c| format!("{} on each of {n} processes", c.info().name))
        .unwrap_or_else(|| format!("cpu (f64) on each of {n} processes"));
    if !a.individual {
        // Incremental: step after step in time, each step's fit distributed over the ranks.
        let pb = if comm.rank() == 0 {
            bar(o.interval.len(), "fit")
        } else {
            indicatif::ProgressBar::hidden()
        };
        let mut rss: Vec<(usize, Option<u64>)> = Vec::new();
        let mut on_step = |sf: &series::StepFit| {
            rss.push((sf.step, peak_rss_bytes()));
            pb.inc(1);
        };
        let mut progress = |_: &voxmix::gmm::Progress| std::ops::ControlFlow::Continue(());
        let fit = voxmix::dist::series::fit_series(
            comm,
            &s,
            ctx.as_ref(),
            &o,
            norm,
            &mut on_step,
            &mut progress,
        );
        pb.finish_and_clear();
        let fit = fit?;
        if let Some(c) = &ctx {
            finish_gpu(c)?;
        }
        return match fit {
            Some(f) => write_series(a, &s, &o, &f, &rss, &device),
            None => Ok(()),
        };
    }
    let first = o.interval.start;
    let mine: Vec<usize> = o
        .interval
        .clone()
        .filter(|t| (t - first) % n == comm.rank())
        .collect();
    let pb = if comm.rank() == 0 {
        bar(mine.len(), "fit (rank 0)")
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut done = Vec::new();
    for t in mine {
        let ot = SeriesFitOptions {
            interval: t..t + 1,
            start: t,
            ..o.clone()
        };
        let mut progress = |_: &voxmix::gmm::Progress| std::ops::ControlFlow::Continue(());
        let f = series::fit_series(
            &s,
            ctx.as_ref(),
            &ot,
            Some(norm),
            &mut |_| {},
            &mut progress,
        )?;
        for sf in f.steps {
            done.push(serde_json::json!({
                "step": sf.step, "source": sf.source, "model": sf.model,
                "loglik": sf.loglik, "iterations": sf.iterations, "converged": sf.converged,
                "seconds": sf.seconds, "peak_rss": peak_rss_bytes(),
            }));
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    if let Some(c) = &ctx {
        finish_gpu(c)?;
    }
    let all = voxmix::dist::all_gather(comm, serde_json::to_vec(&done)?)?;
    if comm.rank() != 0 {
        return Ok(());
    }
    let mut steps = Vec::new();
    let mut rss = Vec::new();
    for part in all {
        let v: Vec<serde_json::Value> = serde_json::from_slice(&part).context("a rank's steps")?;
        for e in v {
            let step = e["step"].as_u64().context("step")? as usize;
            rss.push((step, e["peak_rss"].as_u64()));
            steps.push(series::StepFit {
                step,
                source: e["source"].as_str().unwrap_or_default().to_string(),
                model: serde_json::from_value(e["model"].clone()).context("a step's model")?,
                mass: Vec::new(),
                iterations: e["iterations"].as_u64().unwrap_or(0) as usize,
                converged: e["converged"].as_bool().unwrap_or(false),
                loglik: e["loglik"].as_f64().unwrap_or(f64::NAN),
                from: None,
                dying: Vec::new(),
                individual: None,
                seconds: e["seconds"].as_f64().unwrap_or(0.0),
            });
        }
    }
    steps.sort_by_key(|s| s.step);
    let fit = series::SeriesFit {
        norm,
        steps,
        boundaries: Vec::new(),
    };
    write_series(a, &s, &o, &fit, &rss, &device)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn intervals() {
        assert_eq!(parse_interval("2..5", 9).unwrap(), 2..5);
        assert_eq!(parse_interval("2..=5", 9).unwrap(), 2..6);
        assert_eq!(parse_interval("3..", 9).unwrap(), 3..9);
        assert_eq!(parse_interval("..4", 9).unwrap(), 0..4);
        assert!(parse_interval("3", 9).is_err());
        assert!(parse_interval("a..4", 9).is_err());
        assert!(parse_interval("1..=", 9).is_err());
    }
}
