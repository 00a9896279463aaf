//! `voxmix bench em` and `voxmix bench render`: error against run time, measured in one run on
//! one machine, with the peers (scikit-learn, VTK) called as subprocesses in the same run.
//!
//! Every row records the device that produced it. GPU times come from Vulkan timestamp
//! queries; wall times from `Instant`. On lavapipe, GPU time is CPU time: compare ratios
//! measured in the same run, never absolute numbers across machines.

use std::path::{Path, PathBuf};
use std::process::Command as Proc;
use std::time::Instant;

use anyhow::{bail, Context as _, Result};
use clap::{Args, Subcommand};
use plotters::prelude::*;
use serde::Serialize;

use crate::cli::{gpu_context, Cli};
use crate::gmm::gpu::{GpuEm, GpuEmData};
use crate::gmm::model::{FeatureSpace, Model};
use crate::gmm::{self, EmParams, GreedyTarget, GroupedData, Mixture, PointData};
use crate::gpu::{Context, Format};
use crate::pipeline::{self, PrepareOptions};
use crate::render::camera::Camera;
use crate::render::cpu::Integration;
use crate::render::gpu::{GpuRenderer, GpuScene, RenderSettings};
use crate::volume::{self, OpenOptions, Volume, VoxelData};

/// `voxmix bench …`.
#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// EM methods: error (exact log-likelihood gap) against run time, scikit-learn as peer.
    Em(BenchEmArgs),
    /// Ray casting: error against run time, frame time vs ETF count and volume size, VTK as peer.
    Render(BenchRenderArgs),
}

/// `voxmix bench em`.
#[derive(Args, Debug)]
pub struct BenchEmArgs {
    /// Volumes (default: engine, tooth, heptane from ../shared/data).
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

/// `voxmix bench render`.
#[derive(Args, Debug)]
pub struct BenchRenderArgs {
    /// Volumes (default: engine, tooth, bonsai from ../shared/data).
    pub volumes: Vec<PathBuf>,
    /// Image size of the frame-time tables.
    #[arg(long, default_value = "1024x768")]
    pub size: String,
    /// Image size of the error-vs-time study (the reference is rendered at step 1/32).
    #[arg(long, default_value = "256x192")]
    pub error_size: String,
    /// Run VTK (tools/peers/vtk_raycast.py) for the side-by-side frame rate.
    #[arg(long)]
    pub vtk: bool,
    /// Largest cube edge of the volume-size table.
    #[arg(long, default_value_t = 512)]
    pub max_size: usize,
    /// Run only these tables (comma list of error, peer, etfs, size; default all).
    #[arg(long, default_value = "error,peer,etfs,size")]
    pub only: String,
    /// Print where the peer frame's work goes (samples, skipped steps, ETF evaluations per ray).
    #[arg(long)]
    pub counters: bool,
    /// Output folder (render.json, render.md, render_*.svg).
    #[arg(short, long, default_value = "bench-out")]
    pub output: PathBuf,
}

fn shared_data() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data"))
}

fn parse_list<T: std::str::FromStr>(s: &str, what: &str) -> Result<Vec<T>> {
    s.split(',')
        .map(|x| {
            x.trim()
                .parse::<T>()
                .map_err(|_| anyhow::anyhow!("{what}: `{x}` is not a number"))
        })
        .collect()
}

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

fn open(p: &Path) -> Result<Volume> {
    Ok(volume::open(p, &OpenOptions::default())?)
}

/// Trilinear resampling to `dims` (a benchmark helper; SPEC §1 voxel centres, clamped).
pub fn resample(v: &Volume, dims: [usize; 3]) -> Volume {
    let [nx, ny, nz] = v.dims;
    let mut out = Vec::with_capacity(dims.iter().product());
    let at = |i: usize, j: usize, k: usize| v.value_f64(i + nx * (j + ny * k));
    let coord = |o: usize, n_out: usize, n_in: usize| {
        let c = ((o as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5).clamp(0.0, (n_in - 1) as f64);
        let i0 = c.floor() as usize;
        let i1 = (i0 + 1).min(n_in - 1);
        (i0, i1, c - i0 as f64)
    };
    for k in 0..dims[2] {
        let (k0, k1, fz) = coord(k, dims[2], nz);
        for j in 0..dims[1] {
            let (j0, j1, fy) = coord(j, dims[1], ny);
            for i in 0..dims[0] {
                let (i0, i1, fx) = coord(i, dims[0], nx);
                let l = |a: f64, b: f64, t: f64| a + (b - a) * t;
                let c00 = l(at(i0, j0, k0), at(i1, j0, k0), fx);
                let c10 = l(at(i0, j1, k0), at(i1, j1, k0), fx);
                let c01 = l(at(i0, j0, k1), at(i1, j0, k1), fx);
                let c11 = l(at(i0, j1, k1), at(i1, j1, k1), fx);
                out.push(l(l(c00, c10, fy), l(c01, c11, fy), fz) as f32);
            }
        }
    }
    let ext = v.extent();
    Volume {
        dims,
        spacing: [
            ext[0] / dims[0] as f64,
            ext[1] / dims[1] as f64,
            ext[2] / dims[2] as f64,
        ],
        data: VoxelData::F32(out),
        source: format!(
            "{} resampled to {}x{}x{}",
            v.source, dims[0], dims[1], dims[2]
        ),
    }
}

/// One row of the EM table.
#[derive(Clone, Debug, Serialize)]
pub struct EmRow {
    pub volume: String,
    pub voxels: usize,
    pub k: usize,
    pub method: String,
    pub device: String,
    pub bins: Option<usize>,
    pub wall_s: f64,
    pub gpu_ms: Option<f64>,
    pub iterations: usize,
    pub s_per_iteration: f64,
    pub exact_loglik: f64,
    pub gap_to_best: f64,
    pub throughput: Option<f64>,
    pub note: String,
}

fn sklearn(
    features: &[[f32; 2]],
    k: usize,
    tol: f64,
    max_iter: usize,
    dir: &Path,
) -> Result<serde_json::Value> {
    let npy = dir.join("features.npy");
    write_npy_f32_n2(&npy, features)?;
    let args = [
        "--features".to_string(),
        npy.display().to_string(),
        "--k".into(),
        k.to_string(),
        "--tol".into(),
        tol.to_string(),
        "--max-iter".into(),
        max_iter.to_string(),
    ];
    run_peer("sklearn_gmm.py", &args)
}

/// Runs a peer script of `tools/peers/` with `args` and parses the last JSON object it prints.
fn run_peer(script: &str, args: &[String]) -> Result<serde_json::Value> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tools/peers")
        .join(script);
    let out = Proc::new("python3")
        .arg(&path)
        .args(args)
        .output()
        .with_context(|| {
            format!("running python3 tools/peers/{script} (run tools/peers/setup.sh first)")
        })?;
    if !out.status.success() {
        bail!(
            "peer {script} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .unwrap_or("{}");
    serde_json::from_str(line).with_context(|| format!("parsing the JSON of peer {script}"))
}

fn write_npy_f32_n2(path: &Path, data: &[[f32; 2]]) -> Result<()> {
    let mut header = format!(
        "{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, 2), }}",
        data.len()
    );
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = Vec::with_capacity(10 + header.len() + data.len() * 8);
    bytes.extend_from_slice(b"\x93NUMPY\x01\x00");
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for p in data {
        bytes.extend_from_slice(&p[0].to_le_bytes());
        bytes.extend_from_slice(&p[1].to_le_bytes());
    }
    crate::util::write_atomic(path, &bytes)?;
    Ok(())
}

fn default_em_volumes() -> Vec<PathBuf> {
    let d = shared_data();
    vec![
        d.join("engine_volvis/engine_256x256x128_uint8.raw.gz"),
        d.join("tooth_seg3d/tooth.nhdr"),
        d.join("vrd_opensciviz_processed/heptane.nii.gz"),
    ]
}

/// Runs `voxmix bench em`.
///
/// # Errors
/// Any failure.
pub fn bench_em(cli: &Cli, a: &BenchEmArgs) -> Result<()> {
    let ks: Vec<usize> = parse_list(&a.ks, "--ks")?;
    let bins: Vec<usize> = parse_list(&a.bins, "--bins")?;
    std::fs::create_dir_all(&a.output)?;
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
        let prep = pipeline::prepare(
            Some(&ctx),
            vol,
            &PrepareOptions {
                bins: [256, 256],
                ..Default::default()
            },
        )?;
        let n = vol.len();
        let res = (|| -> Result<()> {
            for &k in &ks {
                pb.set_message(format!("{name} k={k}"));
                let params = EmParams::new(k).tol(a.tol).max_iter(1000).check()?;
                let mut vrows: Vec<EmRow> = Vec::new();
                let row = |method: &str,
                           dev: &str,
                           b: Option<usize>,
                           wall: f64,
                           gpu: Option<f64>,
                           it: usize,
                           ll: f64,
                           note: String| EmRow {
                    volume: name.clone(),
                    voxels: n,
                    k,
                    method: method.into(),
                    device: dev.into(),
                    bins: b,
                    wall_s: wall,
                    gpu_ms: gpu,
                    iterations: it,
                    s_per_iteration: if it > 0 { wall / it as f64 } else { 0.0 },
                    exact_loglik: ll,
                    gap_to_best: 0.0,
                    throughput: None,
                    note,
                };
                // Grouped greedy EM at each bin count, CPU and GPU.
                let mut start: Option<Mixture> = None;
                for &b in &bins {
                    let mut h = crate::features::Histogram2D::new([b, b]);
                    for p in &prep.host {
                        h.add([p[0] as f64, p[1] as f64], 1.0);
                    }
                    // Atoms belong to building the histogram (a pass over the voxels), so
                    // they are timed apart from the fit.
                    let ta = Instant::now();
                    let atoms = crate::features::find_atoms(
                        &prep.host,
                        [b, b],
                        pipeline::ATOM_MIN_SHARE * n as f64,
                    );
                    let atoms_ms = ta.elapsed().as_secs_f64() * 1e3;
                    let t = Instant::now();
                    let mut gd = GroupedData::from_histogram_atoms(&h, &atoms)?;
                    let r = gmm::greedy_em(
                        &mut gd,
                        GreedyTarget::K(k),
                        &params,
                        &mut gmm::no_progress,
                    )?;
                    let wall = t.elapsed().as_secs_f64();
                    let ll = pipeline::exact_loglik(&prep, &r.fit.mixture)?.0;
                    vrows.push(row(
                        "grouped greedy EM",
                        "cpu (f64)",
                        Some(b),
                        wall,
                        None,
                        r.fit.total_iterations,
                        ll,
                        format!(
                            "bound {:.5}; {} atoms ({atoms_ms:.0} ms, not in wall)",
                            r.fit.mean_loglik,
                            atoms.len()
                        ),
                    ));
                    if b == 256 {
                        start = Some(r.fit.mixture.clone());
                    }
                    // Coarse-to-fine: greedy EM on the histogram merged 2×2 (exact moments)
                    // down to 64 bins a side, then EM at each finer level up to B.
                    let levels = pipeline::coarse_levels(&h);
                    if let Some(hc) = levels.last() {
                        let t = Instant::now();
                        let mut gf = GroupedData::from_histogram_atoms(&h, &atoms)?;
                        let rc = pipeline::coarse_to_fine_greedy(
                            &mut gf,
                            &levels,
                            &atoms,
                            GreedyTarget::K(k),
                            &params,
                            &mut gmm::no_progress,
                        )?;
                        let wall = t.elapsed().as_secs_f64();
                        let ll = pipeline::exact_loglik(&prep, &rc.fit.mixture)?.0;
                        vrows.push(row(
                            "coarse-to-fine greedy EM",
                            "cpu (f64)",
                            Some(b),
                            wall,
                            None,
                            rc.fit.total_iterations,
                            ll,
                            format!(
                                "greedy at B={} then EM up to B={b}; bound {:.5}",
                                hc.bins[0], rc.fit.mean_loglik
                            ),
                        ));
                    }
                    if a.grouped_only {
                        continue;
                    }
                    let t = Instant::now();
                    // The same groups as the CPU row (atoms split out), as `voxmix fit` uses.
                    let twin = GroupedData::from_histogram_atoms(&h, &atoms)?;
                    let g = GpuEmData::from_groups(&ctx, twin.groups(), 256)?;
                    let mut d = GpuEm::new(g, twin);
                    let r =
                        gmm::greedy_em(&mut d, GreedyTarget::K(k), &params, &mut gmm::no_progress);
                    let wall = t.elapsed().as_secs_f64();
                    let gms = d.gpu.timings.total_ms();
                    d.destroy();
                    let r = r?;
                    let ll = pipeline::exact_loglik(&prep, &r.fit.mixture)?.0;
                    vrows.push(row(
                        "grouped greedy EM",
                        &device,
                        Some(b),
                        wall,
                        Some(gms),
                        r.fit.total_iterations,
                        ll,
                        format!("bound {:.5}", r.fit.mean_loglik),
                    ));
                }
                let start =
                    start.context("bins must include 256 (the common start of voxel EM)")?;
                // k-means++, best of 10, on the 256² groups (the greedy-vs-restarts target).
                {
                    let t = Instant::now();
                    let atoms = pipeline::atoms(&prep);
                    let mut gd = GroupedData::from_histogram_atoms(&prep.hist, &atoms)?;
                    let p10 = EmParams::new(k)
                        .tol(a.tol)
                        .max_iter(1000)
                        .n_init(10)
                        .seed(1)
                        .check()?;
                    let r = gmm::fit(&mut gd, &p10, &mut gmm::no_progress)?;
                    let ll = pipeline::exact_loglik(&prep, &r.mixture)?.0;
                    vrows.push(row(
                        "k-means++ EM, best of 10",
                        "cpu (f64)",
                        Some(256),
                        t.elapsed().as_secs_f64(),
                        None,
                        r.total_iterations,
                        ll,
                        "grouped".into(),
                    ));
                }
                // Voxel EM from the greedy B=256 result: GPU, then CPU.
                if !a.grouped_only {
                    let t = Instant::now();
                    let g = GpuEmData::from_features(
                        &ctx,
                        prep.gpu.as_ref().context("gpu features")?,
                        256,
                    )?;
                    let mut d = GpuEm::new(g, PointData::new(&prep.host, None)?);
                    let r = gmm::em(&mut d, start.clone(), &params, &mut gmm::no_progress);
                    let wall = t.elapsed().as_secs_f64();
                    let (gms, passes) = (d.gpu.timings.total_ms(), d.gpu.passes);
                    // The per-pass figure compared with scikit-learn: the median over at least
                    // TIMING_PASSES timestamped passes (extra ones at the final mixture), since
                    // a fit of a few passes on a small volume is swayed by one slow pass.
                    let timing = r.as_ref().ok().map(|r| {
                        let comps = crate::gmm::gpu::PassComponent::from_mixture(&r.mixture);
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
                    d.destroy();
                    let r = r?;
                    let (median, timed, extra) = timing.unwrap_or((f64::NAN, 0, 0));
                    let ll = pipeline::exact_loglik(&prep, &r.mixture)?.0;
                    let mut rw = row(
                        "voxel EM from greedy B=256",
                        &device,
                        None,
                        wall,
                        Some(gms),
                        r.iterations,
                        ll,
                        format!(
                            "{passes} GPU passes, {:.2} ms GPU/pass; median {median:.2} ms over {timed} passes ({extra} extra)",
                            gms / passes.max(1) as f64
                        ),
                    );
                    rw.throughput =
                        Some(n as f64 * k as f64 * passes as f64 / (gms * 1e-3).max(1e-12));
                    vrows.push(rw);
                }
                // CPU voxel EM from the greedy start on (weighted) points, timed from `t`:
                // the row, its iterations and wall seconds.
                let cpu_voxel_em = |pts: &[[f32; 2]], ws: Option<&[f64]>, t: Instant, note| {
                    let mut d = PointData::new(pts, ws)?;
                    let r = gmm::em(&mut d, start.clone(), &params, &mut gmm::no_progress)?;
                    let wall = t.elapsed().as_secs_f64();
                    let ll = crate::gmm::exact_loglik_per_voxel(&prep.host, &r.mixture)?;
                    let rw = row(
                        "voxel EM from greedy B=256",
                        "cpu (f64)",
                        None,
                        wall,
                        None,
                        r.iterations,
                        ll,
                        note,
                    );
                    anyhow::Ok((rw, r.iterations, wall))
                };
                if a.grouped_only {
                    // Voxel EM on the distinct feature vectors weighted by their multiplicity:
                    // the same objective and iterates as EM over every voxel, far cheaper on
                    // quantized data.
                    let t = Instant::now();
                    let mut m: std::collections::HashMap<(u32, u32), f64> = Default::default();
                    for p in &prep.host {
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
                    vrows.push(cpu_voxel_em(&pts, Some(&ws), t, note)?.0);
                }
                if n <= a.cpu_voxels_max {
                    let t = Instant::now();
                    let (mut rw, iterations, wall) =
                        cpu_voxel_em(&prep.host, None, t, String::new())?;
                    rw.throughput = Some(n as f64 * k as f64 * (iterations + 1) as f64 / wall);
                    vrows.push(rw);
                }
                if a.sklearn_max > 0 && n <= a.sklearn_max {
                    match sklearn(&prep.host, k, a.tol, a.sklearn_max_iter, &a.output) {
                        Ok(j) => {
                            let it = j["iterations"].as_u64().unwrap_or(0) as usize;
                            let mut rw = row(
                                "scikit-learn GaussianMixture (k-means init)",
                                "cpu (scikit-learn)",
                                None,
                                j["seconds"].as_f64().unwrap_or(f64::NAN),
                                None,
                                it,
                                j["mean_loglik"].as_f64().unwrap_or(f64::NAN),
                                format!(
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
                            );
                            if let Some(ps) = j["pass_seconds"].as_f64() {
                                rw.throughput = Some(n as f64 * k as f64 / ps);
                            }
                            vrows.push(rw);
                        }
                        Err(e) => log::warn!("{e:#}"),
                    }
                }
                let best = vrows
                    .iter()
                    .map(|r| r.exact_loglik)
                    .filter(|x| x.is_finite())
                    .fold(f64::NEG_INFINITY, f64::max);
                for r in &mut vrows {
                    r.gap_to_best = best - r.exact_loglik;
                }
                rows.extend(vrows);
                pb.inc(1);
                write_em_outputs(&rows, &a.output, &device)?;
            }
            Ok(())
        })();
        prep.destroy();
        res?;
    }
    pb.finish_and_clear();
    write_em_outputs(&rows, &a.output, &device)?;
    println!("bench em: {} rows -> {}", rows.len(), a.output.display());
    Ok(())
}

fn write_em_outputs(rows: &[EmRow], dir: &Path, device: &str) -> Result<()> {
    crate::util::write_atomic(
        &dir.join("em.json"),
        serde_json::to_string_pretty(rows)?.as_bytes(),
    )?;
    let mut md = format!(
        "# voxmix bench em\n\nGPU: {device}. Exact log-likelihood per voxel of the final model, gap to the best method of the same volume and k.\n\n| volume | voxels | k | method | device | bins | wall s | GPU ms | iterations | s/iteration | exact ll | gap | voxel·comp·it/s | note |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    for r in rows {
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {:.3} | {} | {} | {:.4} | {:.5} | {:.2e} | {} | {} |\n",
            r.volume,
            r.voxels,
            r.k,
            r.method,
            r.device,
            r.bins.map(|b| b.to_string()).unwrap_or_default(),
            r.wall_s,
            r.gpu_ms.map(|g| format!("{g:.1}")).unwrap_or_default(),
            r.iterations,
            r.s_per_iteration,
            r.exact_loglik,
            r.gap_to_best,
            r.throughput.map(|t| format!("{t:.3e}")).unwrap_or_default(),
            r.note
        ));
    }
    crate::util::write_atomic(&dir.join("em.md"), md.as_bytes())?;
    // One plot per volume: gap to best (log) against wall time (log), a series per method.
    let vols: Vec<String> = {
        let mut v: Vec<String> = rows.iter().map(|r| r.volume.clone()).collect();
        v.dedup();
        v
    };
    for (vi, vname) in vols.iter().enumerate() {
        let pts: Vec<&EmRow> = rows.iter().filter(|r| &r.volume == vname).collect();
        let series = |r: &EmRow| {
            format!(
                "{} · {}{}",
                r.method,
                if r.device.starts_with("cpu") {
                    "CPU"
                } else {
                    "GPU"
                },
                r.bins.map(|b| format!(" B={b}")).unwrap_or_default()
            )
        };
        let names: Vec<String> = {
            let mut v: Vec<String> = pts.iter().map(|r| series(r)).collect();
            v.sort();
            v.dedup();
            v
        };
        let path = dir.join(format!("em_error_vs_time_{vi}.svg"));
        plot_xy(
            &path,
            &format!(
                "{vname}: exact log-likelihood gap vs wall time (k = {:?})",
                {
                    let mut ks: Vec<usize> = pts.iter().map(|r| r.k).collect();
                    ks.dedup();
                    ks
                }
            ),
            "wall time [s]",
            "gap to best [nats/voxel] (floored at 1e-6)",
            &names
                .iter()
                .map(|nm| {
                    (
                        nm.clone(),
                        pts.iter()
                            .filter(|r| &series(r) == nm)
                            .map(|r| (r.wall_s.max(1e-4), r.gap_to_best.max(1e-6)))
                            .collect(),
                    )
                })
                .collect::<Vec<_>>(),
        )?;
    }
    Ok(())
}

/// A log-log scatter/line plot as SVG.
pub fn plot_xy(
    path: &Path,
    title: &str,
    xl: &str,
    yl: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Result<()> {
    let all: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|s| s.1.iter().cloned())
        .filter(|p| p.0 > 0.0 && p.1 > 0.0)
        .collect();
    if all.is_empty() {
        return Ok(());
    }
    let (x0, x1) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.0), a.1.max(p.0)));
    let (y0, y1) = all
        .iter()
        .fold((f64::MAX, f64::MIN), |a, p| (a.0.min(p.1), a.1.max(p.1)));
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (900, 600)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let mut c = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(70)
            .build_cartesian_2d(
                (x0 / 1.5..x1 * 1.5).log_scale(),
                (y0 / 2.0..y1 * 2.0).log_scale(),
            )
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        c.configure_mesh()
            .x_desc(xl)
            .y_desc(yl)
            .draw()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        for (i, (name, pts)) in series.iter().enumerate() {
            let col = Palette99::pick(i).to_rgba();
            let mut p = pts.clone();
            p.sort_by(|a, b| a.0.total_cmp(&b.0));
            c.draw_series(LineSeries::new(p.clone(), col.stroke_width(2)))
                .map_err(|e| anyhow::anyhow!("{e:?}"))?
                .label(name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], col.stroke_width(2))
                });
            c.draw_series(p.iter().map(|&q| Circle::new(q, 4, col.filled())))
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        }
        c.configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        root.present().map_err(|e| anyhow::anyhow!("{e:?}"))?;
    }
    crate::util::write_atomic(path, svg.as_bytes())?;
    Ok(())
}

/// Fewest timestamped passes behind the per-pass GPU time of a voxel EM row.
pub const TIMING_PASSES: usize = 10;

/// One row of the render tables.
#[derive(Clone, Debug, Serialize)]
pub struct RenderRow {
    pub table: String,
    /// `fitted` (the model as fitted, background hidden) or `narrow` (its visible
    /// ETFs' radii scaled by [`NARROW`], as a user narrows an ETF onto a boundary).
    pub scene: String,
    pub volume: String,
    pub dims: [usize; 3],
    pub width: u32,
    pub height: u32,
    pub integration: String,
    pub step: f64,
    pub etfs: usize,
    pub renderer: String,
    pub device: String,
    pub ms_per_frame: f64,
    pub fps: f64,
    pub rmse: Option<f64>,
    pub max_err: Option<f64>,
}

fn default_render_volumes() -> Vec<PathBuf> {
    let d = shared_data();
    vec![
        d.join("engine_volvis/engine_256x256x128_uint8.raw.gz"),
        d.join("tooth_seg3d/tooth.nhdr"),
        d.join("vrd_opensciviz_processed/bonsai.nii.gz"),
    ]
}

/// Radius factor of the `narrow` bench scene.
pub const NARROW: f64 = 0.25;

/// Components centred below this normalized value are air (hidden in the `narrow` scene).
pub const AIR_VALUE: f64 = 0.02;

/// Gradient variance of the `value` scene's ETFs: τ changes by < 5e-5 over gradient' ∈ [0, 1].
pub const VALUE_ONLY_GRADIENT_VAR: f64 = 1e4;

/// The `value` bench scene, a diagnostic of the error study: the [`narrowed`] scene with
/// every visible ETF made independent of gradient' (value' variance scaled by `radius²`,
/// no correlation, gradient' variance [`VALUE_ONLY_GRADIENT_VAR`]): a 1D transfer function,
/// whose feature path along a ray bends far less than the (value', gradient') path, which
/// arches up through high gradient' at every boundary while the chord between two samples
/// stays low. It separates the two sources of the analytic mode's error: the linear feature
/// path (the same here) and the 2D arch (absent here).
pub fn value_only(m: &Model, radius: f64) -> Model {
    let mut m = narrowed(m, 1.0);
    for c in m.components.iter_mut().filter(|c| c.visible) {
        c.covariance = [
            [c.covariance[0][0] * radius * radius, 0.0],
            [0.0, VALUE_ONLY_GRADIENT_VAR],
        ];
    }
    m
}

/// The `narrow` bench scene, a user's exploration of the fitted model: components centred in
/// the air (mean value' < [`AIR_VALUE`]; e.g. the engine's exact-zero voxels, which greedy EM
/// on 8-bit data fits with a σ of 2e-4) hidden, and every other visible component's
/// covariance scaled by `radius²` (the ETF radii by `radius`), narrowing each selected class
/// onto its centre. The scene where pre-integration and empty-space skipping matter.
pub fn narrowed(m: &Model, radius: f64) -> Model {
    let mut m = m.clone();
    for c in &mut m.components {
        if c.mean[0] < AIR_VALUE {
            c.visible = false;
        }
    }
    for c in m.components.iter_mut().filter(|c| c.visible) {
        for row in &mut c.covariance {
            for v in row.iter_mut() {
                *v *= radius * radius;
            }
        }
    }
    m
}

fn quick_model(ctx: &Context, vol: &Volume, k: usize) -> Result<Model> {
    let prep = pipeline::prepare(
        Some(ctx),
        vol,
        &PrepareOptions {
            ..Default::default()
        },
    )?;
    let spec = pipeline::FitSpec {
        method: pipeline::Method::Histogram,
        target: GreedyTarget::K(k),
        params: EmParams::new(k).check()?,
        add_to: None,
        workgroups: 256,
        coarse_to_fine: false,
    };
    let out = pipeline::fit(
        &prep,
        &spec,
        ["value", "gradient_magnitude"],
        &mut gmm::no_progress,
    );
    let hist = prep.hist.clone();
    prep.destroy();
    let mut m = out?.model;
    // The paper's opacity = weight makes the dominant (background) component opaque; a
    // benchmark scene hides the background as `voxmix fit --hide-background` does (the
    // exact-zero spike and the air noise of CT included), so rays see the structures.
    crate::explore::ops::hide_background(&mut m, &hist);
    Ok(m)
}

struct Scene<'c> {
    ctx: &'c Context,
    scene: GpuScene,
    r: GpuRenderer,
}

impl<'c> Scene<'c> {
    fn new(ctx: &'c Context, vol: &Volume, fs: &FeatureSpace) -> Result<Self> {
        let job = crate::cli_fit::RenderJob::new(
            ctx,
            vol,
            Format::Rg16Unorm,
            Some((fs.value_range[0], fs.value_range[1], fs.gradient_max)),
        )?;
        Ok(Self {
            ctx,
            scene: job.scene,
            r: job.renderer,
        })
    }
    /// Median GPU ms of `n` frames (after one warm-up) and the last image.
    fn time(
        &mut self,
        etfs: &[crate::tf::Etf],
        st: &RenderSettings,
        n: usize,
    ) -> Result<(f64, Vec<[f32; 4]>)> {
        let (mut px, _) = self.r.render(self.ctx, &self.scene, etfs, st)?;
        let mut ms = Vec::new();
        for _ in 0..n {
            let (p, s) = self.r.render(self.ctx, &self.scene, etfs, st)?;
            ms.push(s.timings.ms("render: ray cast"));
            px = p;
        }
        ms.sort_by(f64::total_cmp);
        Ok((ms[ms.len() / 2], px))
    }
    fn destroy(self) {
        self.r.destroy(self.ctx);
        self.scene.destroy(self.ctx);
    }
}

fn errors(a: &[[f32; 4]], b: &[[f32; 4]]) -> (f64, f64) {
    let mut se = 0.0;
    let mut mx = 0.0f64;
    for (p, q) in a.iter().zip(b) {
        for c in 0..3 {
            let d = (p[c] - q[c]) as f64;
            se += d * d;
            mx = mx.max(d.abs());
        }
    }
    ((se / (3.0 * a.len() as f64)).sqrt(), mx)
}

fn write_raw_u8_or_f32(vol: &Volume, dir: &Path, name: &str) -> Result<(PathBuf, &'static str)> {
    let (bytes, ty): (Vec<u8>, &str) = match &vol.data {
        VoxelData::U8(v) => (v.clone(), "uint8"),
        VoxelData::U16(v) => (v.iter().flat_map(|x| x.to_le_bytes()).collect(), "uint16"),
        VoxelData::I16(v) => (v.iter().flat_map(|x| x.to_le_bytes()).collect(), "int16"),
        _ => (
            (0..vol.len())
                .flat_map(|i| (vol.value_f64(i) as f32).to_le_bytes())
                .collect(),
            "float32",
        ),
    };
    let p = dir.join(format!("{name}.raw"));
    crate::util::write_atomic(&p, &bytes)?;
    Ok((p, ty))
}

#[allow(clippy::too_many_arguments)]
fn vtk_peer(
    vol: &Volume,
    model: &Model,
    dir: &Path,
    name: &str,
    w: u32,
    h: u32,
    step: f64,
    cam: &Camera,
    y_axis: &str,
) -> Result<serde_json::Value> {
    let (raw, ty) = write_raw_u8_or_f32(vol, dir, name)?;
    let mp = dir.join(format!("{name}.model.json"));
    model.save(&mp)?;
    let cp = dir.join(format!("{name}.camera.json"));
    crate::util::write_atomic(&cp, cam.to_json().as_bytes())?;
    let args: Vec<String> = [
        "--raw",
        &raw.display().to_string(),
        "--dims",
        &format!("{},{},{}", vol.dims[0], vol.dims[1], vol.dims[2]),
        "--type",
        ty,
        "--spacing",
        &format!("{},{},{}", vol.spacing[0], vol.spacing[1], vol.spacing[2]),
        "--model",
        &mp.display().to_string(),
        "--camera",
        &cp.display().to_string(),
        "--width",
        &w.to_string(),
        "--height",
        &h.to_string(),
        "--step",
        &step.to_string(),
        "--frames",
        "4",
        "--y-axis",
        y_axis,
        "--out",
        &dir.join(format!("{name}.vtk-{y_axis}.png"))
            .display()
            .to_string(),
    ]
    .iter()
    .map(|x| x.to_string())
    .collect();
    run_peer("vtk_raycast.py", &args)
}

/// Runs `voxmix bench render`.
///
/// # Errors
/// Any failure.
pub fn bench_render(cli: &Cli, a: &BenchRenderArgs) -> Result<()> {
    let (w, h) = parse_size(&a.size)?;
    let (ew, eh) = parse_size(&a.error_size)?;
    std::fs::create_dir_all(&a.output)?;
    let ctx = gpu_context(cli)?;
    let device = ctx.info().name.clone();
    let paths = if a.volumes.is_empty() {
        default_render_volumes()
    } else {
        a.volumes.clone()
    };
    let only: Vec<String> = a.only.split(',').map(|x| x.trim().to_string()).collect();
    for o in &only {
        if !["error", "peer", "etfs", "size"].contains(&o.as_str()) {
            bail!("--only: unknown table {o:?} (use a comma list of error, peer, etfs, size)");
        }
    }
    let want = |t: &str| only.iter().any(|o| o == t);
    let mut rows: Vec<RenderRow> = Vec::new();
    let steps = [2.0, 1.0, 0.5, 0.25, 0.125];
    for p in &paths {
        let vol = open(p)?;
        let name = p
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        let model = quick_model(&ctx, &vol, 4)?;
        let mut sc = Scene::new(&ctx, &vol, &model.feature_space)?;
        let scenes = [
            ("fitted", model.clone()),
            ("narrow", narrowed(&model, NARROW)),
            ("value", value_only(&model, NARROW)),
        ];
        let res = (|| -> Result<()> {
            for (scene, model) in &scenes {
                let scene = scene.to_string();
                let etfs = crate::tf::etfs_from_model(model)?;
                let tag = format!("{name}.{scene}");
                // (a) error against run time.
                if want("error") {
                    let cam = Camera::default_for_box(sc.scene.extent, ew, eh);
                    let mut st = RenderSettings::new(cam.clone());
                    st.step = 1.0 / 32.0;
                    st.skip_tolerance = None;
                    st.min_transmittance = 0.0;
                    let (_, reference) = sc.time(&etfs, &st, 1)?;
                    for integ in [Integration::Analytic, Integration::Numeric] {
                        for &s in &steps {
                            // Discretization error only: early termination and skipping (each bounded
                            // by 1e-3 on its own) are off here as in the reference.
                            let mut st = RenderSettings::new(cam.clone());
                            st.step = s;
                            st.integration = integ;
                            st.skip_tolerance = None;
                            st.min_transmittance = 0.0;
                            let (ms, px) = sc.time(&etfs, &st, 3)?;
                            let (rmse, mx) = errors(&px, &reference);
                            rows.push(RenderRow {
                                table: "error_vs_time".into(),
                                scene: scene.clone(),
                                volume: name.clone(),
                                dims: vol.dims,
                                width: ew,
                                height: eh,
                                integration: format!("{integ:?}").to_lowercase(),
                                step: s,
                                etfs: etfs.iter().filter(|e| e.visible).count(),
                                renderer: "voxmix".into(),
                                device: device.clone(),
                                ms_per_frame: ms,
                                fps: 1e3 / ms,
                                rmse: Some(rmse),
                                max_err: Some(mx),
                            });
                        }
                    }
                }
                // The value-only scene is a diagnostic of the error study only.
                if !want("peer") || scene == "value" {
                    continue;
                }
                // Full-size frame, step 1, this scene; VTK beside it.
                let cam = Camera::default_for_box(sc.scene.extent, w, h);
                let mut st = RenderSettings::new(cam.clone());
                st.step = 1.0;
                let (ms, px) = sc.time(&etfs, &st, 3)?;
                if a.counters {
                    let mut sc_st = st.clone();
                    sc_st.counters = true;
                    let (cpx, _) = sc.r.render(sc.ctx, &sc.scene, &etfs, &sc_st)?;
                    print_counters(
                        &name,
                        &crate::render::gpu::RayCounters::from_pixels(&cpx),
                        ms,
                    );
                }
                let mut img = crate::render::image::FloatImage::new(w, h, [0.0; 4]);
                img.rgba = px;
                img.write_png(&a.output.join(format!("{tag}.voxmix.png")), false)?;
                let ne = etfs.iter().filter(|e| e.visible).count();
                rows.push(RenderRow {
                    table: "peer".into(),
                    scene: scene.clone(),
                    volume: name.clone(),
                    dims: vol.dims,
                    width: w,
                    height: h,
                    integration: "analytic".into(),
                    step: 1.0,
                    etfs: ne,
                    renderer: "voxmix".into(),
                    device: device.clone(),
                    ms_per_frame: ms,
                    fps: 1e3 / ms,
                    rmse: None,
                    max_err: None,
                });
                if a.vtk {
                    // `feature`: VTK samples voxmix's own gradient' (the like-for-like scene);
                    // `vtk-gradient`: VTK computes its gradient as a VTK user would set it up.
                    // The narrow scene only like-for-like (VTK's own gradient is a different
                    // scene, already shown with the fitted one).
                    let modes: &[&str] = if scene == "fitted" {
                        &["feature", "vtk-gradient"]
                    } else {
                        &["feature"]
                    };
                    for &y_axis in modes {
                        match vtk_peer(&vol, model, &a.output, &tag, w, h, 1.0, &cam, y_axis) {
                            Ok(j) => rows.push(RenderRow {
                                table: "peer".into(),
                                scene: scene.clone(),
                                volume: name.clone(),
                                dims: vol.dims,
                                width: w,
                                height: h,
                                integration: format!("vtk 2D TF ({y_axis})"),
                                step: 1.0,
                                etfs: ne,
                                renderer: format!("VTK {}", j["version"].as_str().unwrap_or("?")),
                                device: j["renderer"].as_str().unwrap_or("?").to_string(),
                                ms_per_frame: j["seconds_per_frame"].as_f64().unwrap_or(f64::NAN)
                                    * 1e3,
                                fps: j["fps"].as_f64().unwrap_or(f64::NAN),
                                rmse: None,
                                max_err: None,
                            }),
                            Err(e) => log::warn!("{e:#}"),
                        }
                    }
                }
            }
            Ok(())
        })();
        sc.destroy();
        res?;
        write_render_outputs(&rows, &a.output, &device)?;
    }
    // (b) frame time vs ETF count (first volume) and vs volume size.
    if !(want("etfs") || want("size")) {
        println!(
            "bench render: {} rows -> {}",
            rows.len(),
            a.output.display()
        );
        return Ok(());
    }
    let vol = open(&paths[0])?;
    let name = paths[0]
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let ks: &[usize] = if want("etfs") { &[1, 2, 4, 8, 16] } else { &[] };
    for &k in ks {
        // quick_model hides the background (on 8-bit CT up to half of the components: the
        // zero spike and the air noise split into several); fit more until k stay visible,
        // then keep exactly k (the row counts what is).
        let max = crate::gmm::gpu::MAX_GPU_COMPONENTS;
        let mut fit_k = (k + 4).min(max);
        let mut model = quick_model(&ctx, &vol, fit_k)?;
        while model.components.iter().filter(|c| c.visible).count() < k && fit_k < max {
            fit_k = (2 * fit_k).min(max);
            model = quick_model(&ctx, &vol, fit_k)?;
        }
        let mut visible = 0;
        for c in &mut model.components {
            if c.visible {
                visible += 1;
                c.visible = visible <= k;
            }
        }
        let etfs = crate::tf::etfs_from_model(&model)?;
        let mut sc = Scene::new(&ctx, &vol, &model.feature_space)?;
        let cam = Camera::default_for_box(sc.scene.extent, w, h);
        let mut st = RenderSettings::new(cam);
        st.step = 1.0;
        let r = sc.time(&etfs, &st, 3);
        sc.destroy();
        let (ms, _) = r?;
        let ne = etfs.iter().filter(|e| e.visible).count();
        rows.push(frame_row(
            "vs_etfs",
            name.clone(),
            vol.dims,
            w,
            h,
            ne,
            &device,
            ms,
        ));
        write_render_outputs(&rows, &a.output, &device)?;
    }
    // Volume size: one model (fitted on the original) for every resampled copy; each copy is
    // normalized on its own, so the ETFs select the same materials.
    let model = quick_model(&ctx, &vol, 4)?;
    let etfs = crate::tf::etfs_from_model(&model)?;
    let mut edge = 128;
    while want("size") && edge <= a.max_size {
        let v = resample(&vol, [edge; 3]);
        let job = crate::cli_fit::RenderJob::new(&ctx, &v, Format::Rg16Unorm, None)?;
        let mut sc = Scene {
            ctx: &ctx,
            scene: job.scene,
            r: job.renderer,
        };
        let cam = Camera::default_for_box(sc.scene.extent, w, h);
        let mut st = RenderSettings::new(cam);
        st.step = 1.0;
        let r = sc.time(&etfs, &st, 3);
        sc.destroy();
        let (ms, _) = r?;
        let ne = etfs.iter().filter(|e| e.visible).count();
        rows.push(frame_row(
            "vs_size",
            format!("{name} → {edge}³"),
            [edge; 3],
            w,
            h,
            ne,
            &device,
            ms,
        ));
        write_render_outputs(&rows, &a.output, &device)?;
        edge *= 2;
    }
    write_render_outputs(&rows, &a.output, &device)?;
    println!(
        "bench render: {} rows -> {}",
        rows.len(),
        a.output.display()
    );
    Ok(())
}

fn print_counters(name: &str, c: &crate::render::gpu::RayCounters, ms: f64) {
    let rays = c.rays.max(1) as f64;
    let steps = c.segments + c.skipped_steps;
    println!(
        "{name}: {:.1} ms, {} rays; per ray: {:.1} segments integrated, {:.1} steps skipped ({:.1}% of steps), {:.2} ETF evaluations per segment; {:.1}% of rays terminated early",
        ms,
        c.rays,
        c.segments / rays,
        c.skipped_steps / rays,
        100.0 * c.skipped_steps / steps.max(1.0),
        c.etf_evaluations / c.segments.max(1.0),
        100.0 * c.terminated as f64 / rays
    );
}

/// A voxmix frame-time row (analytic, step 1) of the ETF-count and volume-size tables.
#[allow(clippy::too_many_arguments)]
fn frame_row(
    table: &str,
    volume: String,
    dims: [usize; 3],
    w: u32,
    h: u32,
    etfs: usize,
    device: &str,
    ms: f64,
) -> RenderRow {
    RenderRow {
        table: table.into(),
        scene: "fitted".into(),
        volume,
        dims,
        width: w,
        height: h,
        integration: "analytic".into(),
        step: 1.0,
        etfs,
        renderer: "voxmix".into(),
        device: device.into(),
        ms_per_frame: ms,
        fps: 1e3 / ms,
        rmse: None,
        max_err: None,
    }
}

/// The issue's accuracy target from the error table: analytic at step d against numeric at
/// d/4 (RMSE), and analytic's cost at d against numeric's at d.
fn t2_summary(rows: &[RenderRow]) -> String {
    let find = |v: &str, sc: &str, m: &str, step: f64| {
        rows.iter().find(|r| {
            r.table == "error_vs_time"
                && r.volume == v
                && r.scene == sc
                && r.integration == m
                && (r.step - step).abs() < 1e-9
        })
    };
    let mut keys: Vec<(String, String)> = rows
        .iter()
        .filter(|r| r.table == "error_vs_time")
        .map(|r| (r.volume.clone(), r.scene.clone()))
        .collect();
    keys.dedup();
    let mut out = String::from("## accuracy target: analytic at d vs numeric at d/4\n\nMet when RMSE(analytic, d) < RMSE(numeric, d/4) (accuracy) and ms(analytic, d) ≤ 1.5 × ms(numeric, d) (cost). Also: RMSE of numeric at the same step d.\n\n| volume | scene | d | RMSE analytic d | RMSE numeric d | RMSE numeric d/4 | ms analytic d / ms numeric d | accuracy | cost | met |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for (v, sc) in &keys {
        for d in [2.0, 1.0, 0.5] {
            let (Some(a), Some(n4), Some(n)) = (
                find(v, sc, "analytic", d),
                find(v, sc, "numeric", d / 4.0),
                find(v, sc, "numeric", d),
            ) else {
                continue;
            };
            let (ra, rn) = (a.rmse.unwrap_or(f64::NAN), n4.rmse.unwrap_or(f64::NAN));
            let rd = n.rmse.unwrap_or(f64::NAN);
            let cost = a.ms_per_frame / n.ms_per_frame;
            let yes = |b: bool| if b { "yes" } else { "no" };
            out.push_str(&format!(
                "| {v} | {sc} | {d} | {ra:.2e} | {rd:.2e} | {rn:.2e} | {cost:.2} | {} | {} | {} |\n",
                yes(ra < rn),
                yes(cost <= 1.5),
                yes(ra < rn && cost <= 1.5)
            ));
        }
    }
    out.push('\n');
    out
}

fn write_render_outputs(rows: &[RenderRow], dir: &Path, device: &str) -> Result<()> {
    crate::util::write_atomic(
        &dir.join("render.json"),
        serde_json::to_string_pretty(rows)?.as_bytes(),
    )?;
    let mut md = format!("# voxmix bench render\n\nvoxmix device: {device}. GPU ms per frame from timestamp queries (median of 3 after a warm-up); VTK: wall seconds per frame.\n\n");
    for table in ["error_vs_time", "peer", "vs_etfs", "vs_size"] {
        let t: Vec<&RenderRow> = rows.iter().filter(|r| r.table == table).collect();
        if t.is_empty() {
            continue;
        }
        md.push_str(&format!("## {table}\n\n| volume | scene | dims | image | integration | step | ETFs | renderer | device | ms/frame | fps | RMSE | max err |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"));
        for r in t {
            md.push_str(&format!(
                "| {} | {} | {}x{}x{} | {}x{} | {} | {} | {} | {} | {} | {:.1} | {:.2} | {} | {} |\n",
                r.volume,
                r.scene,
                r.dims[0],
                r.dims[1],
                r.dims[2],
                r.width,
                r.height,
                r.integration,
                r.step,
                r.etfs,
                r.renderer,
                r.device,
                r.ms_per_frame,
                r.fps,
                r.rmse.map(|x| format!("{x:.2e}")).unwrap_or_default(),
                r.max_err.map(|x| format!("{x:.2e}")).unwrap_or_default()
            ));
        }
        md.push('\n');
    }
    md.push_str(&t2_summary(rows));
    crate::util::write_atomic(&dir.join("render.md"), md.as_bytes())?;
    let mut vols: Vec<String> = rows
        .iter()
        .filter(|r| r.table == "error_vs_time")
        .map(|r| r.volume.clone())
        .collect();
    vols.dedup();
    for (i, v) in vols.iter().enumerate() {
        let mut series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
        for scene in ["fitted", "narrow", "value"] {
            for m in ["analytic", "numeric"] {
                let pts: Vec<(f64, f64)> = rows
                    .iter()
                    .filter(|r| {
                        r.table == "error_vs_time"
                            && &r.volume == v
                            && r.scene == scene
                            && r.integration == m
                    })
                    .map(|r| (r.ms_per_frame, r.rmse.unwrap_or(0.0).max(1e-7)))
                    .collect();
                if !pts.is_empty() {
                    series.push((format!("{m} ({scene})"), pts));
                }
            }
        }
        plot_xy(
            &dir.join(format!("render_error_vs_time_{i}.svg")),
            &format!("{v}: RMSE vs GPU ms per frame (steps 2 … 1/8)"),
            "GPU ms per frame",
            "RMSE vs step-1/32 reference",
            &series,
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::{narrowed, value_only, AIR_VALUE, NARROW, VALUE_ONLY_GRADIENT_VAR};
    use crate::gmm::model::Model;

    fn model() -> Model {
        let json = r#"{"format": "voxmix-model", "version": 1,
            "feature_space": {"axes": ["value", "gradient_magnitude"],
                "value_range": [0, 255], "gradient_max": 40.0},
            "components": [
              {"name": "air", "weight": 0.5, "mean": [0.01, 0.01],
               "covariance": [[1e-4, 0.0], [0.0, 1e-4]], "color": [0.5, 0.5, 0.5],
               "opacity": 0.5, "visible": true},
              {"name": "bone", "weight": 0.3, "mean": [0.6, 0.2],
               "covariance": [[0.01, 0.004], [0.004, 0.005]], "color": [0.9, 0.8, 0.7],
               "opacity": 0.3, "visible": true},
              {"name": "hidden", "weight": 0.2, "mean": [0.3, 0.1],
               "covariance": [[0.02, 0.0], [0.0, 0.01]], "color": [0.2, 0.8, 0.3],
               "opacity": 0.2, "visible": false}]}"#;
        serde_json::from_str(json).expect("model")
    }

    /// The bench scenes: `narrow` hides air components and scales visible covariances by
    /// radius²; `value` keeps only the value' variance (scaled) and makes the ETF
    /// independent of gradient'. Hidden components stay as they are in both.
    #[test]
    fn narrow_and_value_scenes() {
        let m = model();
        let n = narrowed(&m, NARROW);
        assert!(m.components[0].mean[0] < AIR_VALUE && !n.components[0].visible);
        assert!(n.components[1].visible);
        let r2 = NARROW * NARROW;
        for (a, b) in n.components[1]
            .covariance
            .iter()
            .flatten()
            .zip(m.components[1].covariance.iter().flatten())
        {
            assert!((a - b * r2).abs() <= 1e-15);
        }
        assert_eq!(n.components[2], m.components[2]);
        let v = value_only(&m, NARROW);
        assert!(!v.components[0].visible);
        assert_eq!(
            v.components[1].covariance,
            [[0.01 * r2, 0.0], [0.0, VALUE_ONLY_GRADIENT_VAR]]
        );
        assert_eq!(v.components[2], m.components[2]);
        // τ of the value scene changes by < 5e-5 (relative) over gradient' ∈ [0, 1].
        let g = v.components[1].mean[1];
        let worst = (g.max(1.0 - g)).powi(2) / VALUE_ONLY_GRADIENT_VAR;
        assert!(1.0 - (-0.5 * worst).exp() < 5e-5);
    }
}
