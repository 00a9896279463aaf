//! `voxmix fit`: features, histogram, greedy EM and the exact log-likelihood, to a model file.

use std::path::PathBuf;

use anyhow::{bail, Context as _, Result};
use clap::Args;

use super::args::{EmArgs, VolumeArgs};
use crate::app::common::{finish_gpu, maybe_gpu, progress_bar, report, write_png, Global};
use voxmix::fitting::{self, FitOutcome, FitSpec, PrepareOptions, Prepared};
use voxmix::gmm::model::Model;
use voxmix::gmm::{Criterion, GreedyTarget};
use voxmix::tf::opacity::{self, OpacityRule};

/// The initial-opacity rule on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum OpacityArg {
    /// From the optical depth each ETF adds along a typical ray (the default).
    Auto,
    /// opacity = mixture weight.
    Weight,
}

impl OpacityArg {
    /// The library rule.
    pub fn rule(self) -> OpacityRule {
        match self {
            OpacityArg::Auto => OpacityRule::default(),
            OpacityArg::Weight => OpacityRule::Weight,
        }
    }
}

/// Sets the opacities of `model` (fitted to `hist` of `vol`) by `rule`.
pub(crate) fn apply_opacity(
    model: &mut Model,
    hist: &voxmix::features::histogram::Histogram2D,
    vol: &voxmix::volume::Volume,
    rule: OpacityArg,
) {
    let chord = opacity::mean_chord(vol.dims, vol.spacing);
    opacity::apply_opacity_rule(model, hist, chord, rule.rule());
}

/// `voxmix fit`.
#[derive(Args, Debug, Clone)]
pub struct FitArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    /// Exactly K components (default: automatic, see --max-components).
    #[arg(
        short = 'k',
        long = "components",
        value_name = "K",
        conflicts_with = "max_components"
    )]
    pub k: Option<usize>,
    /// Choose the number of components automatically, up to K (default 8).
    #[arg(long, value_name = "K")]
    pub max_components: Option<usize>,
    /// Stopping rule of the automatic choice: `bic`, or `gain:X` (stop when a component adds
    /// less than X nats per voxel).
    #[arg(long, default_value = "bic")]
    pub criterion: String,
    #[command(flatten)]
    pub em: EmArgs,
    /// Multi-round greedy EM: add N components to --model.
    #[arg(long, value_name = "N", requires = "model", conflicts_with_all = ["k", "max_components"])]
    pub add: Option<usize>,
    /// Model to add components to (with --add).
    #[arg(long, value_name = "IN.json")]
    pub model: Option<PathBuf>,
    /// Histogram fits: insert components greedily on the histogram merged down to 64 bins a
    /// side, then run EM at each finer level up to full resolution (faster; it may settle in
    /// another local optimum than plain greedy EM).
    #[arg(long)]
    pub coarse_to_fine: bool,
    /// Hide the components that cover the background: the one that explains the
    /// histogram's fullest bin best, those between it and the nearer end of the value axis,
    /// and those on its side of the value' Otsu threshold whose 3σ ellipse contains the
    /// bin (explore::ops::hide_background): what a user hides first. The mixture itself and
    /// its log-likelihood are unchanged.
    #[arg(long)]
    pub hide_background: bool,
    /// Initial ETF opacities: `auto` from the optical depth each ETF adds along a typical ray
    /// (docs/image-model.md#initial-opacity), or `weight` (opacity = mixture weight, the
    /// paper's choice).
    #[arg(long, value_enum, default_value = "auto")]
    pub opacity: OpacityArg,
    /// Output model file.
    #[arg(short, long, value_name = "MODEL.json")]
    pub output: PathBuf,
    /// Also write the histogram with the fitted ellipses as a PNG.
    #[arg(long, value_name = "PNG")]
    pub picture: Option<PathBuf>,
}

impl FitArgs {
    /// The fit specification from the flags.
    ///
    /// # Errors
    /// Bad values.
    pub fn spec(&self) -> Result<FitSpec> {
        let target = match (self.k, self.max_components) {
            (Some(k), _) => GreedyTarget::K(k),
            (None, m) => GreedyTarget::Auto {
                max_k: m.unwrap_or(8),
                criterion: parse_criterion(&self.criterion)?,
            },
        };
        let k0 = match target {
            GreedyTarget::K(k) => k,
            GreedyTarget::Auto { max_k, .. } => max_k,
        };
        let params = self.em.params(k0).check()?;
        let add_to = match (self.add, &self.model) {
            (Some(n), Some(m)) => Some((Model::load(m)?, n)),
            (None, Some(_)) => bail!("--model needs --add N (the number of components to add)"),
            _ => None,
        };
        Ok(FitSpec {
            method: self.em.method.into(),
            target,
            params,
            add_to,
            workgroups: self.em.workgroups,
            coarse_to_fine: self.coarse_to_fine,
        })
    }
}

fn parse_criterion(s: &str) -> Result<Criterion> {
    if s == "bic" {
        return Ok(Criterion::Bic);
    }
    if let Some(x) = s.strip_prefix("gain:") {
        let g: f64 = x
            .parse()
            .map_err(|_| anyhow::anyhow!("--criterion gain:X: `{x}` is not a number"))?;
        if !(g > 0.0 && g.is_finite()) {
            bail!("--criterion gain:X needs X > 0, got {g}");
        }
        return Ok(Criterion::MinGain(g));
    }
    bail!("--criterion: expected `bic` or `gain:X` (nats per voxel), got `{s}`")
}

/// Prepares features and fits; shared by `fit` and `render -k`.
pub(crate) fn fit_prepared(prep: &Prepared<'_>, spec: &FitSpec) -> Result<FitOutcome> {
    let pb = progress_bar("fit");
    let mut cb = report(&pb);
    let out = fitting::fit(prep, spec, ["value", "gradient_magnitude"], &mut cb);
    pb.finish_and_clear();
    Ok(out?)
}

/// `voxmix fit`.
///
/// # Errors
/// Any failure, with the file named.
pub(crate) fn run(cli: &Global, a: &FitArgs) -> Result<()> {
    let spec = a.spec()?;
    let bins = a.em.bins()?;
    let vol = a.vol.open()?;
    let ctx = maybe_gpu(cli)?;
    let prep = fitting::prepare(
        ctx.as_ref(),
        &vol,
        &PrepareOptions {
            bins,
            ..Default::default()
        },
    )?;
    let out = fit_prepared(&prep, &spec);
    let picture_data = (prep.hist.clone(), prep.norm);
    let mut out = out?;
    if let Some(c) = &ctx {
        finish_gpu(c)?;
    }
    if a.hide_background {
        if let Some((mode, hide)) =
            voxmix::explore::ops::hide_background(&mut out.model, &picture_data.0)
        {
            eprintln!(
                "voxmix: hidden as background (they cover the fullest histogram bin, value' {:.4}, gradient' {:.4}): {hide:?}",
                mode[0], mode[1]
            );
        }
    }
    apply_opacity(&mut out.model, &picture_data.0, &vol, a.opacity);
    out.model.save(&a.output)?;
    let f = out.model.fit.as_ref().context("fit info")?;
    for e in &out.greedy.fit.events {
        eprintln!("voxmix: note: {e:?}");
    }
    if !out.greedy.fit.collapsed.is_empty() {
        eprintln!(
            "voxmix: note: component(s) {:?} collapsed to the reg_covar floor ({:.1e}): many voxels share one feature vector (e.g. background); they stay in the model and dominate the log-likelihood",
            out.greedy.fit.collapsed, out.greedy.fit.reg_covar
        );
    }
    if let Some(s) = &out.greedy.stopped_early {
        eprintln!("voxmix: note: {s}");
    }
    if prep.masked() > 0 {
        eprintln!(
            "voxmix: {} missing voxels (NaN/Inf or outside --mask) left out; the fit used {}",
            prep.masked(),
            prep.used()
        );
    }
    if let Some(p) = &a.picture {
        let name = a
            .vol
            .volume
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let pic = voxmix::plot::histogram_picture(
            &picture_data.0,
            &picture_data.1,
            &name,
            &voxmix::plot::model_ellipses(&out.model, &picture_data.1),
        );
        write_png(&pic, p)?;
    }
    println!(
        "{}: k = {}, {} on {} ({}), {} EM iterations, {}, log-likelihood {:.6} nats/voxel, {:.3} s{} -> {}",
        a.vol.volume.display(),
        out.model.components.len(),
        f.method,
        f.data,
        ctx.as_ref().map(|c| c.info().name.clone()).unwrap_or_else(|| "cpu".into()),
        f.iterations,
        if f.converged { "converged" } else { "NOT converged (raise --max-iter or --tol)" },
        f.log_likelihood_per_voxel,
        f.seconds,
        {
            let atoms = f.extra.get("atoms_seconds").and_then(|v| v.as_f64());
            match (out.gpu_ms > 0.0, atoms) {
                (true, Some(t)) => format!(" (atoms {:.0} ms, {:.1} ms GPU)", t * 1e3, out.gpu_ms),
                (true, None) => format!(" ({:.1} ms GPU)", out.gpu_ms),
                (false, Some(t)) => format!(" (atoms {:.0} ms)", t * 1e3),
                (false, None) => String::new(),
            }
        },
        a.output.display()
    );
    Ok(())
}

/// The default fit of `render` and `view` without `--model`: histogram greedy EM with K
/// components, or up to 8 by BIC, opacities by `opacity`.
pub(crate) fn fit_default(
    ctx: &voxmix::gpu::Context,
    vol: &voxmix::volume::Volume,
    k: Option<usize>,
    opacity: OpacityArg,
) -> Result<Model> {
    use voxmix::gmm::EmParams;
    let prep = fitting::prepare(Some(ctx), vol, &PrepareOptions::default())?;
    let spec = fitting::FitSpec {
        method: fitting::Method::Histogram,
        target: match k {
            Some(k) => GreedyTarget::K(k),
            None => GreedyTarget::Auto {
                max_k: 8,
                criterion: Criterion::Bic,
            },
        },
        params: EmParams::new(k.unwrap_or(8).max(1)).check()?,
        add_to: None,
        workgroups: 256,
        coarse_to_fine: false,
    };
    let out = fit_prepared(&prep, &spec);
    let mut out = out?;
    apply_opacity(&mut out.model, &prep.hist, vol, opacity);
    eprintln!(
        "voxmix: fitted k = {} (log-likelihood {:.5} nats/voxel)",
        out.model.components.len(),
        out.exact_loglik
    );
    Ok(out.model)
}
