//! `voxmix series score`: balanced accuracy, per step, of one or more folders of step models
//! against a ground-truth label series — the measurement behind the series comparisons
//! (individual vs incremental classification, coherent vs direct propagation), available to
//! anyone with a labelled series instead of living in a test.
//!
//! Per step t: the features of the step's volume are computed (f64) with each model's own
//! feature space (`docs/features.md`: its value range and gradient maximum), every voxel gets its
//! dominant component ([`voxmix::explore::classify`]: posterior or extinction rule, visible
//! components only unless `--include-hidden`), and the balanced accuracy under the best
//! one-to-one matching of components to true classes is reported (voxels no component claims,
//! or whose component is unmatched, count as wrong), or with `--matching many-to-one` under
//! the best map that lets several components serve one class. Model folders are what `series fit`
//! writes, or the `models/` folder of `series render --write-models`: files
//! `step_NNN.json`, NNN the step's index in the series.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _, Result};
use clap::{Args, ValueEnum};

use crate::app::args::VolumeArgs;
use crate::app::common::Global;
use voxmix::explore::classify::{
    balanced_accuracy, balanced_accuracy_many_to_one, classify, ClassifyParams, Dominance, NONE,
};
use voxmix::features::compute_features_f64;
use voxmix::gmm::model::Model;
use voxmix::series::Series;
use voxmix::volume::Volume;

/// Which score picks a voxel's component.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum RuleArg {
    /// argmax of the posterior w_j N(x; μ_j, Σ_j): the mixture's classification.
    Posterior,
    /// argmax of the extinction τ_j(x): what the renderer shows most (edited ETFs).
    Extinction,
}

/// How components are matched to true classes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MatchingArg {
    /// Best one-to-one matching (Hungarian); extra components count as wrong.
    OneToOne,
    /// Best many-to-one map: several components may serve one class (a model with more
    /// components than classes, e.g. one for the boundaries).
    ManyToOne,
}

/// `voxmix series score`.
#[derive(Args, Debug)]
pub struct SeriesScoreArgs {
    /// The value series (as for `series fit`).
    #[command(flatten)]
    pub vol: VolumeArgs,
    /// The ground-truth label series (integer voxels 0..=254, one class per value), in the
    /// same order and layout as the value series.
    #[arg(long, value_name = "LABELS")]
    pub labels: PathBuf,
    /// Model folders to score (step_NNN.json each); give several to compare them.
    #[arg(long = "models", value_name = "MODELS_DIR", required = true, num_args = 1..)]
    pub models: Vec<PathBuf>,
    /// Dominance rule.
    #[arg(long, value_enum, default_value_t = RuleArg::Posterior)]
    pub rule: RuleArg,
    /// Matching of components to true classes.
    #[arg(long, value_enum, default_value_t = MatchingArg::OneToOne)]
    pub matching: MatchingArg,
    /// A voxel whose largest visible extinction is below this is claimed by no component.
    #[arg(long, default_value_t = 0.0)]
    pub min_extinction: f64,
    /// Treat voxels no visible component claims as one more predicted class ("shown as
    /// empty"), which the matching may credit to a true class such as the background.
    #[arg(long)]
    pub unclaimed_as_class: bool,
    /// Classify with every component, hidden ones too (the suggestive models of `series fit`
    /// hide their heaviest component, usually the background class).
    #[arg(long)]
    pub include_hidden: bool,
    /// Score only from this step on (e.g. the later steps of a comparison).
    #[arg(long, default_value_t = 0)]
    pub from: usize,
    /// Also write the table as JSON here (atomically).
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
}

/// step index → model file of a folder.
fn step_files(dir: &Path) -> Result<BTreeMap<usize, PathBuf>> {
    let mut out = BTreeMap::new();
    let rd = std::fs::read_dir(dir)
        .with_context(|| format!("{}: cannot read the models folder", dir.display()))?;
    for e in rd {
        let e = e.with_context(|| format!("{}: cannot list", dir.display()))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(num) = name
            .strip_prefix("step_")
            .and_then(|r| r.strip_suffix(".json"))
        {
            if let Ok(t) = num.parse::<usize>() {
                out.insert(t, e.path());
            }
        }
    }
    if out.is_empty() {
        bail!(
            "{}: no step_NNN.json model files; give a folder written by `voxmix series fit` \
             or the models/ folder of `voxmix series render --write-models`",
            dir.display()
        );
    }
    Ok(out)
}

fn labels_u8(v: &Volume, what: &str) -> Result<Vec<u8>> {
    let mut out = Vec::with_capacity(v.len());
    for i in 0..v.len() {
        let x = v.data.get_f64(i);
        if !((0.0..=254.0).contains(&x) && x.fract() == 0.0) {
            bail!(
                "{what}: voxel {i} has label {x}; labels must be integers 0..=254 \
                 (one class per value)"
            );
        }
        out.push(x as u8);
    }
    Ok(out)
}

/// Balanced accuracy of `model` on one step.
fn score(v: &Volume, labels: &[u8], model: &Model, a: &SeriesScoreArgs, what: &str) -> Result<f64> {
    let fs = &model.feature_space;
    if fs.y_range.is_some() || fs.axes[0] != "value" {
        bail!(
            "{what}: the model's feature space is {} × {}; series score classifies value × gradient models (fit the series without --x/--y to score it)",
            fs.axes[0],
            fs.axes[1]
        );
    }
    let feats: Vec<[f32; 2]> = compute_features_f64(
        v,
        Some((fs.value_range[0], fs.value_range[1])),
        Some(fs.gradient_max),
    )
    .with_context(|| format!("{what}: features"))?
    .data
    .iter()
    .map(|x| [x[0] as f32, x[1] as f32])
    .collect();
    let mut m = model.clone();
    if a.include_hidden {
        m.components.iter_mut().for_each(|c| c.visible = true);
    }
    let params = ClassifyParams {
        rule: match a.rule {
            RuleArg::Posterior => Dominance::Posterior,
            RuleArg::Extinction => Dominance::Extinction,
        },
        min_extinction: a.min_extinction,
    };
    let k = m.components.len();
    let pred = classify(&feats, &m, &params).with_context(|| format!("{what}: classify"))?;
    let n_true = labels.iter().copied().max().map_or(1, |x| x as usize + 1);
    let (pred, n_pred) = if a.unclaimed_as_class {
        let p = pred
            .into_iter()
            .map(|x| if x == NONE { k as u32 } else { x })
            .collect();
        (p, k + 1)
    } else {
        (pred, k.max(1))
    };
    let ba = match a.matching {
        MatchingArg::OneToOne => balanced_accuracy(labels, &pred, n_true, n_pred),
        MatchingArg::ManyToOne => balanced_accuracy_many_to_one(labels, &pred, n_true, n_pred),
    };
    Ok(ba
        .with_context(|| format!("{what}: balanced accuracy"))?
        .value)
}

/// `voxmix series score`.
///
/// # Errors
/// Unreadable series, label or model files (named), mismatched lengths, non-integer labels.
pub(crate) fn run(_cli: &Global, a: &SeriesScoreArgs) -> Result<()> {
    let opts = a.vol.options()?;
    let series = Series::open(&a.vol.volume, &opts)?;
    let labels = Series::open(&a.labels, &opts)?;
    if labels.len() != series.len() {
        bail!(
            "--labels {}: {} steps, but the series {} has {}; give one label volume per step",
            a.labels.display(),
            labels.len(),
            a.vol.volume.display(),
            series.len()
        );
    }
    let folders: Vec<BTreeMap<usize, PathBuf>> = a
        .models
        .iter()
        .map(|d| step_files(d))
        .collect::<Result<_>>()?;
    let pb = indicatif::ProgressBar::new((series.len() - a.from.min(series.len())) as u64);
    let mut rows: Vec<(usize, Vec<Option<f64>>)> = Vec::new();
    for t in a.from..series.len() {
        pb.inc(1);
        let v = series.load(t)?;
        let lv = labels.load(t)?;
        if lv.dims != v.dims {
            bail!(
                "{}: dims {:?} differ from the step's volume {:?}",
                labels.step_name(t),
                lv.dims,
                v.dims
            );
        }
        let lab = labels_u8(&lv, &labels.step_name(t))?;
        let mut row = Vec::new();
        for f in &folders {
            row.push(match f.get(&t) {
                Some(p) => {
                    let m = Model::load(p)?;
                    Some(score(&v, &lab, &m, a, &p.display().to_string())?)
                }
                None => None,
            });
        }
        rows.push((t, row));
    }
    pb.finish_and_clear();
    let names: Vec<String> = a.models.iter().map(|d| d.display().to_string()).collect();
    println!("| step | {} |", names.join(" | "));
    println!("|---|{}", "---|".repeat(names.len()));
    let mut sums = vec![(0.0, 0usize); names.len()];
    for (t, row) in &rows {
        let cells: Vec<String> = row
            .iter()
            .enumerate()
            .map(|(q, x)| match x {
                Some(v) => {
                    sums[q].0 += v;
                    sums[q].1 += 1;
                    format!("{v:.4}")
                }
                None => "–".into(),
            })
            .collect();
        println!("| {t} | {} |", cells.join(" | "));
    }
    let means: Vec<Option<f64>> = sums
        .iter()
        .map(|&(s, n)| (n > 0).then(|| s / n as f64))
        .collect();
    println!(
        "| mean | {} |",
        means
            .iter()
            .map(|m| m.map_or("–".into(), |v| format!("{v:.4}")))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    if let Some(out) = &a.json {
        let j = serde_json::json!({
            "format": "voxmix-series-score", "version": 1,
            "rule": format!("{:?}", a.rule).to_lowercase(), "min_extinction": a.min_extinction,
            "include_hidden": a.include_hidden, "models": names,
            "matching": format!("{:?}", a.matching), "unclaimed_as_class": a.unclaimed_as_class,
            "steps": rows.iter().map(|(t, r)| serde_json::json!({"step": t, "balanced_accuracy": r})).collect::<Vec<_>>(),
            "mean": means,
        });
        voxmix::io::write_atomic(out, &serde_json::to_vec_pretty(&j)?)
            .with_context(|| format!("{}: cannot write", out.display()))?;
    }
    Ok(())
}
