//! Benchmark reports: the JSON rows, Markdown tables and SVG plots of `bench em` and
//! `bench render`, each written atomically.

use std::path::Path;

use anyhow::Result;

use serde::Serialize;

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

pub(super) fn write_em_outputs(rows: &[EmRow], dir: &Path, device: &str) -> Result<()> {
    voxmix::io::write_atomic(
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
    voxmix::io::write_atomic(&dir.join("em.md"), md.as_bytes())?;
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
        voxmix::plot::log_log_svg(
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

/// The error study's row of (volume, scene, integration, step).
fn error_row<'r>(
    rows: &'r [RenderRow],
    v: &str,
    sc: &str,
    m: &str,
    step: f64,
) -> Option<&'r RenderRow> {
    rows.iter().find(|r| {
        r.table == "error_vs_time"
            && r.volume == v
            && r.scene == sc
            && r.integration == m
            && (r.step - step).abs() < 1e-9
    })
}

/// The (volume, scene) pairs of the error study, in table order.
fn error_scenes(rows: &[RenderRow]) -> Vec<(String, String)> {
    let mut keys: Vec<(String, String)> = rows
        .iter()
        .filter(|r| r.table == "error_vs_time")
        .map(|r| (r.volume.clone(), r.scene.clone()))
        .collect();
    keys.dedup();
    keys
}

/// The accuracy comparison of the error table: analytic at step d against numeric at
/// d/4 (RMSE), and analytic's cost at d against numeric's at d.
fn t2_summary(rows: &[RenderRow]) -> String {
    let find = |v: &str, sc: &str, m: &str, step: f64| error_row(rows, v, sc, m, step);
    let keys = error_scenes(rows);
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

/// The paper's Fig. 3 claim in the form: analytic at step d against numeric at d/2,
/// lower RMSE at no more cost.
fn half_step_summary(rows: &[RenderRow]) -> String {
    let find = |v: &str, sc: &str, m: &str, step: f64| error_row(rows, v, sc, m, step);
    let keys = error_scenes(rows);
    let mut out = String::from("## Fig. 3 target: analytic at d vs numeric at d/2

Met when RMSE(analytic, d) < RMSE(numeric, d/2) and ms(analytic, d) ≤ ms(numeric, d/2) (same run, skipping and termination off).

| volume | scene | d | RMSE analytic d | RMSE numeric d/2 | ms analytic d | ms numeric d/2 | accuracy | cost | met |
|---|---|---|---|---|---|---|---|---|---|
");
    for (v, sc) in &keys {
        for d in [2.0, 1.0, 0.5, 0.25] {
            let (Some(a), Some(n)) = (find(v, sc, "analytic", d), find(v, sc, "numeric", d / 2.0))
            else {
                continue;
            };
            let (ra, rn) = (a.rmse.unwrap_or(f64::NAN), n.rmse.unwrap_or(f64::NAN));
            let yes = |b: bool| if b { "yes" } else { "no" };
            let (acc, cost) = (ra < rn, a.ms_per_frame <= n.ms_per_frame);
            out.push_str(&format!(
                "| {v} | {sc} | {d} | {ra:.2e} | {rn:.2e} | {:.1} | {:.1} | {} | {} | {} |
",
                a.ms_per_frame,
                n.ms_per_frame,
                yes(acc),
                yes(cost),
                yes(acc && cost)
            ));
        }
    }
    out.push('\n');
    out
}

/// The equal-error target: per scene, the fastest voxmix setting whose 8-bit RMSE against
/// the reference is at most VTK's at step 1, and its frame rate against VTK's.
fn equal_error_summary(rows: &[RenderRow]) -> String {
    let t: Vec<&RenderRow> = rows.iter().filter(|r| r.table == "equal_error").collect();
    let mut keys: Vec<(String, String)> = t
        .iter()
        .map(|r| (r.volume.clone(), r.scene.clone()))
        .collect();
    keys.dedup();
    let mut out = String::from("## equal-error target: fastest voxmix setting at VTK's step-1 error

RMSE of the 8-bit images against the step-1/32 reference. Met when the fastest voxmix setting with RMSE ≤ VTK's runs at ≥ 5× VTK's frame rate.

| volume | scene | VTK RMSE | VTK ms | fastest voxmix at ≤ VTK RMSE | its RMSE | its ms | speed-up | met |
|---|---|---|---|---|---|---|---|---|
");
    for (v, sc) in &keys {
        let mine: Vec<&&RenderRow> = t
            .iter()
            .filter(|r| &r.volume == v && &r.scene == sc && r.renderer == "voxmix")
            .collect();
        let Some(vtk) = t
            .iter()
            .find(|r| &r.volume == v && &r.scene == sc && r.renderer != "voxmix")
        else {
            continue;
        };
        let vr = vtk.rmse.unwrap_or(f64::NAN);
        let best = mine
            .iter()
            .filter(|r| r.rmse.unwrap_or(f64::INFINITY) <= vr)
            .min_by(|a, b| a.ms_per_frame.total_cmp(&b.ms_per_frame));
        match best {
            Some(b) => {
                let up = vtk.ms_per_frame / b.ms_per_frame;
                out.push_str(&format!(
                    "| {v} | {sc} | {vr:.2e} | {:.1} | {} step {} | {:.2e} | {:.1} | {up:.2}× | {} |\n",
                    vtk.ms_per_frame,
                    b.integration,
                    b.step,
                    b.rmse.unwrap_or(f64::NAN),
                    b.ms_per_frame,
                    if up >= 5.0 { "yes" } else { "no" }
                ));
            }
            None => out.push_str(&format!(
                "| {v} | {sc} | {vr:.2e} | {:.1} | none reaches it | | | | no |\n",
                vtk.ms_per_frame
            )),
        }
    }
    out.push('\n');
    out
}

pub(super) fn write_render_outputs(rows: &[RenderRow], dir: &Path, device: &str) -> Result<()> {
    voxmix::io::write_atomic(
        &dir.join("render.json"),
        serde_json::to_string_pretty(rows)?.as_bytes(),
    )?;
    let mut md = format!("# voxmix bench render\n\nvoxmix device: {device}. GPU ms per frame from timestamp queries (median of 3 after a warm-up); VTK: wall seconds per frame.\n\n");
    for table in ["error_vs_time", "equal_error", "peer", "vs_etfs", "vs_size"] {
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
    md.push_str(&half_step_summary(rows));
    md.push_str(&equal_error_summary(rows));
    voxmix::io::write_atomic(&dir.join("render.md"), md.as_bytes())?;
    let mut vols: Vec<String> = rows
        .iter()
        .filter(|r| r.table == "error_vs_time")
        .map(|r| r.volume.clone())
        .collect();
    vols.dedup();
    for (i, v) in vols.iter().enumerate() {
        let mut series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
        for scene in ["fitted", "auto", "narrow", "value"] {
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
        voxmix::plot::log_log_svg(
            &dir.join(format!("render_error_vs_time_{i}.svg")),
            &format!("{v}: RMSE vs GPU ms per frame (steps 2 … 1/8)"),
            "GPU ms per frame",
            "RMSE vs step-1/32 reference",
            &series,
        )?;
    }
    Ok(())
}
