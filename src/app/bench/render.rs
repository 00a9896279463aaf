//! `voxmix bench render`: image error against frame time (analytic and numeric integration,
//! step sweeps), frame time against ETF count and volume size, and VTK side by side.

use std::path::PathBuf;

use anyhow::{bail, Result};
use clap::Args;

use super::inputs::{open, parse_size, shared_data};
use super::peers::vtk_peer;
use super::report::{write_render_outputs, RenderRow};
use crate::app::common::{gpu_context, Global};
use voxmix::fitting::{self, PrepareOptions};
use voxmix::gmm::model::{FeatureSpace, Model};
use voxmix::gmm::{self, EmParams, GreedyTarget};
use voxmix::gpu::{Context, Format};
use voxmix::render::camera::Camera;
use voxmix::render::cpu::Integration;
use voxmix::render::gpu::RenderSettings;
use voxmix::render::job::RenderJob;
use voxmix::volume::{resample, Volume};

/// `voxmix bench render`.
#[derive(Args, Debug)]
pub struct BenchRenderArgs {
    /// Volumes (default: engine, tooth, bonsai from the shared data folder beside the
    /// repository).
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
    /// Run only these tables (comma list of error, equal, peer, etfs, size; default all).
    #[arg(long, default_value = "error,equal,peer,etfs,size")]
    pub only: String,
    /// Image size of the equal-error table (voxmix's settings and VTK's step 1 against a
    /// step-1/32 reference, all rounded to 8 bits as a viewer sees them).
    #[arg(long, default_value = "512x384")]
    pub equal_size: String,
    /// Print where the peer frame's work goes (samples, skipped steps, ETF evaluations per ray).
    #[arg(long)]
    pub counters: bool,
    /// Output folder (render.json, render.md, render_*.svg).
    #[arg(short, long, default_value = "bench-out")]
    pub output: PathBuf,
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
    Ok(quick_models(ctx, vol, k)?.0)
}

/// [`quick_model`] (opacity = weight) and the same model with the default initial-opacity
/// rule (`voxmix fit`'s `--opacity auto`).
fn quick_models(ctx: &Context, vol: &Volume, k: usize) -> Result<(Model, Model)> {
    let prep = fitting::prepare(
        Some(ctx),
        vol,
        &PrepareOptions {
            ..Default::default()
        },
    )?;
    let spec = fitting::FitSpec {
        method: fitting::Method::Histogram,
        target: GreedyTarget::K(k),
        params: EmParams::new(k).check()?,
        add_to: None,
        workgroups: 256,
        coarse_to_fine: false,
    };
    let out = fitting::fit(
        &prep,
        &spec,
        ["value", "gradient_magnitude"],
        &mut gmm::no_progress,
    );
    let hist = prep.hist.clone();
    let mut m = out?.model;
    // The paper's opacity = weight makes the dominant (background) component opaque; a
    // benchmark scene hides the background as `voxmix fit --hide-background` does (the
    // exact-zero spike and the air noise of CT included), so rays see the structures.
    voxmix::explore::ops::hide_background(&mut m, &hist);
    let mut auto = m.clone();
    voxmix::tf::opacity::apply_opacity_rule(
        &mut auto,
        &hist,
        voxmix::tf::opacity::mean_chord(vol.dims, vol.spacing),
        voxmix::tf::opacity::OpacityRule::default(),
    );
    Ok((m, auto))
}

/// The render job of a benchmark scene: `vol`'s feature image normalized as `fs`.
fn scene_job<'c>(ctx: &'c Context, vol: &Volume, fs: &FeatureSpace) -> Result<RenderJob<'c>> {
    Ok(RenderJob::new(
        ctx,
        vol,
        Format::Rg16Unorm,
        Some((fs.value_range[0], fs.value_range[1], fs.gradient_max)),
    )?)
}

/// Median GPU ms of the ray-cast pass over `n` frames (after one warm-up) and the last image.
fn time_frames(
    job: &mut RenderJob<'_>,
    etfs: &[voxmix::tf::Etf],
    st: &RenderSettings,
    n: usize,
) -> Result<(f64, Vec<[f32; 4]>)> {
    let (mut px, _) = job.render(etfs, st)?;
    let mut ms = Vec::new();
    for _ in 0..n {
        let (p, s) = job.render(etfs, st)?;
        ms.push(s.timings.ms("render: ray cast"));
        px = p;
    }
    ms.sort_by(f64::total_cmp);
    Ok((ms[ms.len() / 2], px))
}

/// Steps of the equal-error table.
const EQUAL_STEPS: [f64; 6] = [8.0, 4.0, 2.0, 1.0, 0.5, 0.25];

/// RMSE over the colour channels of an 8-bit image (RGB or RGBA bytes, `channels` per
/// pixel) against a float reference.
fn rmse_8bit(img: &[u8], channels: usize, reference: &[[f32; 4]]) -> f64 {
    let mut se = 0.0;
    for (p, q) in img.chunks_exact(channels).zip(reference) {
        for c in 0..3 {
            let d = f64::from(p[c]) / 255.0 - f64::from(q[c].clamp(0.0, 1.0));
            se += d * d;
        }
    }
    (se / (3.0 * reference.len() as f64)).sqrt()
}

/// The equal-error rows of one scene: the step-1/32 reference, voxmix analytic and numeric
/// at [`EQUAL_STEPS`] with the default skipping and termination, and (with `--vtk`) VTK at
/// step 1 in its like-for-like mode, each with its GPU (VTK: wall) time and the RMSE of its
/// 8-bit image against the reference.
#[allow(clippy::too_many_arguments)]
fn equal_error_rows(
    sc: &mut RenderJob<'_>,
    model: &Model,
    etfs: &[voxmix::tf::Etf],
    vol: &Volume,
    name: &str,
    scene: &str,
    a: &BenchRenderArgs,
    device: &str,
    rows: &mut Vec<RenderRow>,
) -> Result<()> {
    let (w, h) = parse_size(&a.equal_size)?;
    let cam = Camera::default_for_box(sc.scene.extent, w, h);
    let mut st = RenderSettings::new(cam.clone());
    st.step = 1.0 / 32.0;
    st.skip_tolerance = None;
    st.min_transmittance = 0.0;
    let (_, reference) = time_frames(sc, etfs, &st, 1)?;
    let ne = etfs.iter().filter(|e| e.visible).count();
    let row =
        |integration: String, step: f64, renderer: String, dev: String, ms: f64, rmse| RenderRow {
            table: "equal_error".into(),
            scene: scene.into(),
            volume: name.into(),
            dims: vol.dims,
            width: w,
            height: h,
            integration,
            step,
            etfs: ne,
            renderer,
            device: dev,
            ms_per_frame: ms,
            fps: 1e3 / ms,
            rmse: Some(rmse),
            max_err: None,
        };
    for integ in [Integration::Analytic, Integration::Numeric] {
        for &s in &EQUAL_STEPS {
            let mut st = RenderSettings::new(cam.clone());
            st.step = s;
            st.integration = integ;
            let (ms, px) = time_frames(sc, etfs, &st, 3)?;
            // Rounded to 8 bits as the PNG writer rounds it.
            let px8: Vec<u8> = px
                .iter()
                .flat_map(|p| p.map(voxmix::render::image::to_u8))
                .collect();
            let rmse = rmse_8bit(&px8, 4, &reference);
            rows.push(row(
                format!("{integ:?}").to_lowercase(),
                s,
                "voxmix".into(),
                device.into(),
                ms,
                rmse,
            ));
        }
    }
    if a.vtk {
        let tag = format!("{name}.{scene}.equal");
        match vtk_peer(vol, model, &a.output, &tag, w, h, 1.0, &cam, "feature") {
            Ok(j) => {
                let png = a.output.join(format!("{tag}.vtk-feature.png"));
                let img = image::open(&png)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", png.display()))?
                    .to_rgb8();
                if img.dimensions() != (w, h) {
                    bail!(
                        "{}: {:?}, expected {w}x{h}",
                        png.display(),
                        img.dimensions()
                    );
                }
                let rmse = rmse_8bit(img.as_raw(), 3, &reference);
                rows.push(row(
                    "vtk 2D TF (feature)".into(),
                    1.0,
                    format!("VTK {}", j["version"].as_str().unwrap_or("?")),
                    j["renderer"].as_str().unwrap_or("?").to_string(),
                    j["seconds_per_frame"].as_f64().unwrap_or(f64::NAN) * 1e3,
                    rmse,
                ));
            }
            Err(e) => log::warn!("{e:#}"),
        }
    }
    Ok(())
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

/// `voxmix bench render`.
///
/// # Errors
/// Any failure.
pub(crate) fn run(cli: &Global, a: &BenchRenderArgs) -> Result<()> {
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
        if !["error", "equal", "peer", "etfs", "size"].contains(&o.as_str()) {
            bail!(
                "--only: unknown table {o:?} (use a comma list of error, equal, peer, etfs, size)"
            );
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
        let (model, auto) = quick_models(&ctx, &vol, 4)?;
        let mut sc = scene_job(&ctx, &vol, &model.feature_space)?;
        // `fitted`: opacity = weight (the paper's); `auto`: the same ETFs with the default
        // initial-opacity rule, the first view `voxmix fit` gives.
        let scenes = [
            ("fitted", model.clone()),
            ("auto", auto),
            ("narrow", narrowed(&model, NARROW)),
            ("value", value_only(&model, NARROW)),
        ];
        {
            for (scene, model) in &scenes {
                let scene = scene.to_string();
                let etfs = voxmix::tf::etfs_from_model(model)?;
                let tag = format!("{name}.{scene}");
                // (a) error against run time.
                if want("error") {
                    let cam = Camera::default_for_box(sc.scene.extent, ew, eh);
                    let mut st = RenderSettings::new(cam.clone());
                    st.step = 1.0 / 32.0;
                    st.skip_tolerance = None;
                    st.min_transmittance = 0.0;
                    let (_, reference) = time_frames(&mut sc, &etfs, &st, 1)?;
                    for integ in [Integration::Analytic, Integration::Numeric] {
                        for &s in &steps {
                            // Discretization error only: early termination and skipping (each bounded
                            // by 1e-3 on its own) are off here as in the reference.
                            let mut st = RenderSettings::new(cam.clone());
                            st.step = s;
                            st.integration = integ;
                            st.skip_tolerance = None;
                            st.min_transmittance = 0.0;
                            let (ms, px) = time_frames(&mut sc, &etfs, &st, 3)?;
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
                if scene == "value" {
                    continue;
                }
                // (a') at equal error: voxmix's settings with their defaults (skipping, early
                // termination) and VTK at step 1, against the same reference, in 8 bits.
                if want("equal") {
                    equal_error_rows(
                        &mut sc, model, &etfs, &vol, &name, &scene, a, &device, &mut rows,
                    )?;
                }
                if !want("peer") {
                    continue;
                }
                // Full-size frame, step 1, this scene; VTK beside it.
                let cam = Camera::default_for_box(sc.scene.extent, w, h);
                let mut st = RenderSettings::new(cam.clone());
                st.step = 1.0;
                // Without constant-extinction bricks first, in the same run (the lever's A/B).
                st.constant_bricks = false;
                let (ms_plain, _) = time_frames(&mut sc, &etfs, &st, 3)?;
                st.constant_bricks = true;
                let (ms, px) = time_frames(&mut sc, &etfs, &st, 3)?;
                if a.counters {
                    let mut sc_st = st.clone();
                    sc_st.counters = true;
                    let (cpx, _) = sc.render(&etfs, &sc_st)?;
                    print_counters(
                        &name,
                        &voxmix::render::gpu::RayCounters::from_pixels(&cpx),
                        ms,
                    );
                }
                let mut img = voxmix::render::image::FloatImage::new(w, h, [0.0; 4]);
                img.rgba = px;
                img.write_png(&a.output.join(format!("{tag}.voxmix.png")), false)?;
                let ne = etfs.iter().filter(|e| e.visible).count();
                for (integration, ms) in
                    [("analytic, no constant bricks", ms_plain), ("analytic", ms)]
                {
                    rows.push(RenderRow {
                        scene: scene.clone(),
                        integration: integration.into(),
                        ..frame_row("peer", name.clone(), vol.dims, w, h, ne, &device, ms)
                    });
                }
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
        }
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
        let max = voxmix::gmm::gpu::MAX_GPU_COMPONENTS;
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
        let etfs = voxmix::tf::etfs_from_model(&model)?;
        let mut sc = scene_job(&ctx, &vol, &model.feature_space)?;
        let cam = Camera::default_for_box(sc.scene.extent, w, h);
        let mut st = RenderSettings::new(cam);
        st.step = 1.0;
        let r = time_frames(&mut sc, &etfs, &st, 3);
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
    let etfs = voxmix::tf::etfs_from_model(&model)?;
    let mut edge = 128;
    while want("size") && edge <= a.max_size {
        let v = resample(&vol, [edge; 3]);
        let mut sc = RenderJob::new(&ctx, &v, Format::Rg16Unorm, None)?;
        let cam = Camera::default_for_box(sc.scene.extent, w, h);
        let mut st = RenderSettings::new(cam);
        st.step = 1.0;
        let r = time_frames(&mut sc, &etfs, &st, 3);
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

fn print_counters(name: &str, c: &voxmix::render::gpu::RayCounters, ms: f64) {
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

#[cfg(test)]
mod tests {
    use super::{narrowed, value_only, AIR_VALUE, NARROW, VALUE_ONLY_GRADIENT_VAR};
    use voxmix::gmm::model::Model;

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
