//! `voxmix bench em`: every EM method's exact log-likelihood against its run time, per
//! volume and component count, with scikit-learn as the peer.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context as _, Result};
use clap::Args;

use super::inputs::{open, parse_list, shared_data};
use super::peers::sklearn;
use super::report::{write_em_outputs, EmRow};
use crate::app::common::{gpu_context, Global};
use voxmix::fitting::{self, PrepareOptions, Prepared};
use voxmix::gmm::coarse::{coarse_levels, coarse_to_fine_greedy};
use voxmix::gmm::gpu::{GpuEm, GpuEmData};
use voxmix::gmm::{self, EmParams, EmValidParams, GreedyTarget, GroupedData, Mixture, PointData};
use voxmix::gpu::Context;
use voxmix::volume::{resample, Volume};

/// `voxmix bench em`.
#[derive(Args, Debug)]
pub struct BenchEmArgs {
    /// Volumes (default: engine, tooth, heptane from the shared data folder beside the
    /// repository).
    pub volumes: Vec<PathBuf>,
    /// Component counts.
    #[arg(long, default_value = "2,4,8")]
    pub ks: String,
    /// Histogram bins for grouped EM.
    #[arg(long, default_value = "64,128,256,512")]
    pub bins: String,
    /// Also a copy of the first volume resampled to N³ (0: none).
    #[arg(long, default_value_t = 512)]
    pub big: usize,
    /// Skip CPU voxel EM above this many voxels (it is the slow f64 reference).
    #[arg(long, default_value_t = 40_000_000)]
    pub cpu_voxels_max: usize,
    /// Run scikit-learn (tools/peers/sklearn_gmm.py) on volumes up to this many voxels (0: never).
    #[arg(long, default_value_t = 20_000_000)]
    pub sklearn_max: usize,
    /// Iteration cap of the scikit-learn peer (its per-iteration time is the comparison; a
    /// capped run is reported as not converged).
    #[arg(long, default_value_t = 20)]
    pub sklearn_max_iter: usize,
    /// EM tolerance (nats per voxel) for every method, the peer included.
    #[arg(long, default_value_t = 1e-5)]
    pub tol: f64,
    /// Only the CPU grouped rows (grouped greedy, coarse-to-fine, k-means++ best of 10) and
    /// CPU voxel EM from the greedy result (under `--cpu-voxels-max`): no GPU EM rows.
    #[arg(long)]
    pub grouped_only: bool,
    /// Output folder (em.json, em.md, em_*.svg).
    #[arg(short, long, default_value = "bench-out")]
    pub output: PathBuf,
}

/// Fewest timestamped passes behind the per-pass GPU time of a voxel EM row.
pub const TIMING_PASSES: usize = 10;

fn default_em_volumes() -> Vec<PathBuf> {
    let d = shared_data();
    vec![
        d.join("engine_volvis/engine_256x256x128_uint8.raw.gz"),
        d.join("tooth_seg3d/tooth.nhdr"),
        d.join("vrd_opensciviz_processed/heptane.nii.gz"),
    ]
}

/// One (volume, k) cell of the table: what every row of it shares.
struct Case<'a> {
    name: &'a str,
    n: usize,
    k: usize,
    prep: &'a Prepared<'a>,
    params: EmValidParams,
    ctx: &'a Context,
    device: &'a str,
    args: &'a BenchEmArgs,
}

/// How one method's run went.
struct Run {
    wall: f64,
    gpu_ms: Option<f64>,
    iterations: usize,
    loglik: f64,
    note: String,
}

impl Case<'_> {
    fn row(&self, method: &str, device: &str, bins: Option<usize>, r: Run) -> EmRow {
        EmRow {
            volume: self.name.to_string(),
            voxels: self.n,
            k: self.k,
            method: method.into(),
            device: device.into(),
            bins,
            wall_s: r.wall,
            gpu_ms: r.gpu_ms,
            iterations: r.iterations,
            s_per_iteration: if r.iterations > 0 {
                r.wall / r.iterations as f64
            } else {
                0.0
            },
            exact_loglik: r.loglik,
            gap_to_best: 0.0,
            throughput: None,
            note: r.note,
        }
    }

    fn loglik(&self, mix: &Mixture) -> Result<f64> {
        Ok(fitting::exact_loglik(self.prep, mix)?.0)
    }
}

/// Grouped greedy EM at `b` bins on the CPU and the GPU, and coarse-to-fine greedy EM.
/// Returns the rows and the CPU greedy mixture (the start of voxel EM at b = 256).
fn grouped_rows(c: &Case<'_>, b: usize) -> Result<(Vec<EmRow>, Mixture)> {
    let mut rows = Vec::new();
    let mut h = voxmix::features::Histogram2D::new([b, b]);
    for p in &c.prep.host {
        h.add([p[0] as f64, p[1] as f64], 1.0);
    }
    // Atoms belong to building the histogram (a pass over the voxels), so they are timed
    // apart from the fit.
    let ta = Instant::now();
    let atoms =
        voxmix::features::find_atoms(&c.prep.host, [b, b], fitting::ATOM_MIN_SHARE * c.n as f64);
    let atoms_ms = ta.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let mut gd = GroupedData::from_histogram_atoms(&h, &atoms)?;
    let r = gmm::greedy_em(
        &mut gd,
        GreedyTarget::K(c.k),
        &c.params,
        &mut gmm::no_progress,
    )?;
    let wall = t.elapsed().as_secs_f64();
    rows.push(c.row(
        "grouped greedy EM",
        "cpu (f64)",
        Some(b),
        Run {
            wall,
            gpu_ms: None,
            iterations: r.fit.total_iterations,
            loglik: c.loglik(&r.fit.mixture)?,
            note: format!(
                "bound {:.5}; {} atoms ({atoms_ms:.0} ms, not in wall)",
                r.fit.mean_loglik,
                atoms.len()
            ),
        },
    ));
    let greedy = r.fit.mixture;
    // Coarse-to-fine: greedy EM on the histogram merged 2×2 (exact moments) down to 64 bins
    // a side, then EM at each finer level up to B.
    let levels = coarse_levels(&h);
    if let Some(hc) = levels.last() {
        let t = Instant::now();
        let mut gf = GroupedData::from_histogram_atoms(&h, &atoms)?;
        let rc = coarse_to_fine_greedy(
            &mut gf,
            &levels,
            &atoms,
            GreedyTarget::K(c.k),
            &c.params,
            &mut gmm::no_progress,
        )?;
        let wall = t.elapsed().as_secs_f64();
        rows.push(c.row(
            "coarse-to-fine greedy EM",
            "cpu (f64)",
            Some(b),
            Run {
                wall,
                gpu_ms: None,
                iterations: rc.fit.total_iterations,
                loglik: c.loglik(&rc.fit.mixture)?,
                note: format!(
                    "greedy at B={} then EM up to B={b}; bound {:.5}",
                    hc.bins[0], rc.fit.mean_loglik
                ),
            },
        ));
    }
    if !c.args.grouped_only {
        let t = Instant::now();
        // The same groups as the CPU row (atoms split out), as `voxmix fit` uses.
        let twin = GroupedData::from_histogram_atoms(&h, &atoms)?;
        let g = GpuEmData::from_groups(c.ctx, twin.groups(), 256)?;
        let mut d = GpuEm::new(g, twin);
        let r = gmm::greedy_em(
            &mut d,
            GreedyTarget::K(c.k),
            &c.params,
            &mut gmm::no_progress,
        );
        let wall = t.elapsed().as_secs_f64();
        let gms = d.gpu.timings.total_ms();
        let r = r?;
        rows.push(c.row(
            "grouped greedy EM",
            c.device,
            Some(b),
            Run {
                wall,
                gpu_ms: Some(gms),
                iterations: r.fit.total_iterations,
                loglik: c.loglik(&r.fit.mixture)?,
                note: format!("bound {:.5}", r.fit.mean_loglik),
            },
        ));
    }
    Ok((rows, greedy))
}

/// k-means++ EM, best of 10, on the 256² groups (the greedy-vs-restarts comparison).
fn kmeans_row(c: &Case<'_>) -> Result<EmRow> {
    let t = Instant::now();
    let atoms = fitting::atoms(c.prep);
    let mut gd = GroupedData::from_histogram_atoms(&c.prep.hist, &atoms)?;
    let p10 = EmParams::new(c.k)
        .tol(c.args.tol)
        .max_iter(1000)
        .n_init(10)
        .seed(1)
        .check()?;
    let r = gmm::fit(&mut gd, &p10, &mut gmm::no_progress)?;
    Ok(c.row(
        "k-means++ EM, best of 10",
        "cpu (f64)",
        Some(256),
        Run {
            wall: t.elapsed().as_secs_f64(),
            gpu_ms: None,
            iterations: r.total_iterations,
            loglik: c.loglik(&r.mixture)?,
            note: "grouped".into(),
        },
    ))
}

/// Voxel EM on the GPU from `start`. The per-pass figure compared with scikit-learn is the
/// median over at least [`TIMING_PASSES`] timestamped passes (extra ones at the final
/// mixture), since a fit of a few passes on a small volume is swayed by one slow pass.
fn gpu_voxel_row(c: &Case<'_>, start: &Mixture) -> Result<EmRow> {
    let t = Instant::now();
    let g = GpuEmData::from_features(c.ctx, c.prep.gpu.as_ref().context("gpu features")?, 256)?;
    let mut d = GpuEm::new(g, PointData::new(&c.prep.host, None)?);
    let r = gmm::em(&mut d, start.clone(), &c.params, &mut gmm::no_progress);
    let wall = t.elapsed().as_secs_f64();
    let (gms, passes) = (d.gpu.timings.total_ms(), d.gpu.passes);
    let timing = r.as_ref().ok().map(|r| {
        let comps = voxmix::gmm::gpu::PassComponent::from_mixture(&r.mixture);
        let mut extra = 0;
        while d.gpu.timings.passes.len() < TIMING_PASSES {
            if d.gpu.pass(&comps).is_err() {
                break;
            }
            extra += 1;
        }
        let mut ms: Vec<f64> = d.gpu.timings.passes.iter().map(|p| p.1).collect();
        ms.sort_by(f64::total_cmp);
        (
            ms.get(ms.len() / 2).copied().unwrap_or(f64::NAN),
            ms.len(),
            extra,
        )
    });
    let r = r?;
    let (median, timed, extra) = timing.unwrap_or((f64::NAN, 0, 0));
    let mut rw = c.row(
        "voxel EM from greedy B=256",
        c.device,
        None,
        Run {
            wall,
            gpu_ms: Some(gms),
            iterations: r.iterations,
            loglik: c.loglik(&r.mixture)?,
            note: format!(
                "{passes} GPU passes, {:.2} ms GPU/pass; median {median:.2} ms over {timed} passes ({extra} extra)",
                gms / passes.max(1) as f64
            ),
        },
    );
    rw.throughput = Some(c.n as f64 * c.k as f64 * passes as f64 / (gms * 1e-3).max(1e-12));
    Ok(rw)
}

/// CPU voxel EM from `start` on (weighted) points, timed from `t`: the row and its wall
/// seconds.
fn cpu_voxel_row(
    c: &Case<'_>,
    start: &Mixture,
    pts: &[[f32; 2]],
    ws: Option<&[f64]>,
    t: Instant,
    note: String,
) -> Result<EmRow> {
    let mut d = PointData::new(pts, ws)?;
    let r = gmm::em(&mut d, start.clone(), &c.params, &mut gmm::no_progress)?;
    let wall = t.elapsed().as_secs_f64();
    let loglik = voxmix::gmm::exact_loglik_per_voxel(&c.prep.host, &r.mixture)?;
    let mut rw = c.row(
        "voxel EM from greedy B=256",
        "cpu (f64)",
        None,
        Run {
            wall,
            gpu_ms: None,
            iterations: r.iterations,
            loglik,
            note,
        },
    );
    if ws.is_none() {
        rw.throughput = Some(c.n as f64 * c.k as f64 * (r.iterations + 1) as f64 / wall);
    }
    Ok(rw)
}

/// Voxel EM on the distinct feature vectors weighted by their multiplicity: the same
/// objective and iterates as EM over every voxel, far cheaper on quantized data.
fn distinct_voxel_row(c: &Case<'_>, start: &Mixture) -> Result<EmRow> {
    let t = Instant::now();
    let mut m: std::collections::HashMap<(u32, u32), f64> = Default::default();
    for p in &c.prep.host {
        *m.entry((p[0].to_bits(), p[1].to_bits())).or_default() += 1.0;
    }
    let mut u: Vec<((u32, u32), f64)> = m.into_iter().collect();
    u.sort_unstable_by_key(|e| e.0);
    let pts: Vec<[f32; 2]> = u
        .iter()
        .map(|e| [f32::from_bits(e.0 .0), f32::from_bits(e.0 .1)])
        .collect();
    let ws: Vec<f64> = u.iter().map(|e| e.1).collect();
    let note = format!("on {} distinct vectors with multiplicities", pts.len());
    cpu_voxel_row(c, start, &pts, Some(&ws), t, note)
}

/// scikit-learn's GaussianMixture on the same features (None, with a warning, when the peer
/// cannot run).
fn sklearn_row(c: &Case<'_>) -> Option<EmRow> {
    let a = c.args;
    let j = match sklearn(&c.prep.host, c.k, a.tol, a.sklearn_max_iter, &a.output) {
        Ok(j) => j,
        Err(e) => {
            log::warn!("{e:#}");
            return None;
        }
    };
    let mut rw = c.row(
        "scikit-learn GaussianMixture (k-means init)",
        "cpu (scikit-learn)",
        None,
        Run {
            wall: j["seconds"].as_f64().unwrap_or(f64::NAN),
            gpu_ms: None,
            iterations: j["iterations"].as_u64().unwrap_or(0) as usize,
            loglik: j["mean_loglik"].as_f64().unwrap_or(f64::NAN),
            note: format!(
                "{} s per E+M pass, sklearn {}, {}",
                j["pass_seconds"]
                    .as_f64()
                    .map(|x| format!("{x:.3}"))
                    .unwrap_or_default(),
                j["version"].as_str().unwrap_or("?"),
                if j["converged"].as_bool().unwrap_or(false) {
                    "converged"
                } else {
                    "not converged (iteration cap)"
                }
            ),
        },
    );
    if let Some(ps) = j["pass_seconds"].as_f64() {
        rw.throughput = Some(c.n as f64 * c.k as f64 / ps);
    }
    Some(rw)
}

/// Every row of one (volume, k) cell, with the gap to the cell's best log-likelihood.
fn case_rows(c: &Case<'_>, bins: &[usize]) -> Result<Vec<EmRow>> {
    let mut rows = Vec::new();
    let mut start: Option<Mixture> = None;
    for &b in bins {
        let (r, greedy) = grouped_rows(c, b)?;
        rows.extend(r);
        if b == 256 {
            start = Some(greedy);
        }
    }
    let start = start.context("bins must include 256 (the common start of voxel EM)")?;
    rows.push(kmeans_row(c)?);
    if c.args.grouped_only {
        rows.push(distinct_voxel_row(c, &start)?);
    } else {
        rows.push(gpu_voxel_row(c, &start)?);
    }
    if c.n <= c.args.cpu_voxels_max {
        let t = Instant::now();
        rows.push(cpu_voxel_row(
            c,
            &start,
            &c.prep.host,
            None,
            t,
            String::new(),
        )?);
    }
    if c.args.sklearn_max > 0 && c.n <= c.args.sklearn_max {
        rows.extend(sklearn_row(c));
    }
    let best = rows
        .iter()
        .map(|r| r.exact_loglik)
        .filter(|x| x.is_finite())
        .fold(f64::NEG_INFINITY, f64::max);
    for r in &mut rows {
        r.gap_to_best = best - r.exact_loglik;
    }
    Ok(rows)
}

/// `voxmix bench em`.
///
/// # Errors
/// Any failure.
pub(crate) fn run(cli: &Global, a: &BenchEmArgs) -> Result<()> {
    let ks: Vec<usize> = parse_list(&a.ks, "--ks")?;
    let bins: Vec<usize> = parse_list(&a.bins, "--bins")?;
    let ctx = gpu_context(cli)?;
    let device = ctx.info().name.clone();
    let paths = if a.volumes.is_empty() {
        default_em_volumes()
    } else {
        a.volumes.clone()
    };
    let mut vols: Vec<(String, Volume)> = Vec::new();
    for p in &paths {
        let v = open(p)?;
        vols.push((
            p.file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            v,
        ));
    }
    if a.big > 0 {
        let (name, v) = &vols[0];
        let big = resample(v, [a.big; 3]);
        vols.push((format!("{name} → {}³", a.big), big));
    }
    let mut rows: Vec<EmRow> = Vec::new();
    let pb = indicatif::ProgressBar::new((vols.len() * ks.len()) as u64);
    for (name, vol) in &vols {
        let prep = fitting::prepare(
            Some(&ctx),
            vol,
            &PrepareOptions {
                bins: [256, 256],
                ..Default::default()
            },
        )?;
        {
            for &k in &ks {
                pb.set_message(format!("{name} k={k}"));
                let case = Case {
                    name,
                    n: vol.len(),
                    k,
                    prep: &prep,
                    params: EmParams::new(k).tol(a.tol).max_iter(1000).check()?,
                    ctx: &ctx,
                    device: &device,
                    args: a,
                };
                rows.extend(case_rows(&case, &bins)?);
                pb.inc(1);
                write_em_outputs(&rows, &a.output, &device)?;
            }
        }
    }
    pb.finish_and_clear();
    write_em_outputs(&rows, &a.output, &device)?;
    println!("bench em: {} rows -> {}", rows.len(), a.output.display());
    Ok(())
}
