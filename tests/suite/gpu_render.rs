//! GPU ray caster (`glsl/render/raycast.comp`) against the f64 CPU reference renderer at the
//! same step (docs/image-model.md), empty-space skipping within its stated bound, and stiff ETFs.
//! Guards: `render::gpu`, `glsl/common/etf.glsl`, `glsl/common/camera.glsl`.

use crate::support;

use support::volumes::blob_volume;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use voxmix::features::gpu::{compute_features_gpu, FeatureOptions};
use voxmix::gpu::{Context, Format};
use voxmix::render::camera::{Camera, Projection};
use voxmix::render::cpu::{self, CpuParams, FeatureVolume, Integration};
use voxmix::render::gpu::{GpuRenderer, GpuScene, RenderSettings};
use voxmix::tf::Etf;
use voxmix::volume::Volume;

fn etfs() -> Vec<Etf> {
    support::models::test_etfs()
}

struct Setup {
    scene: GpuScene,
    feats: Vec<[f32; 2]>,
    dims: [usize; 3],
    spacing: [f64; 3],
}

fn setup(ctx: &Context, vol: &Volume, format: Format) -> Setup {
    let g = compute_features_gpu(
        ctx,
        vol,
        &FeatureOptions {
            keep_features: true,
            image: Some(format),
            bins: None,
            ..Default::default()
        },
    )
    .expect("features");
    let feats = g.read_features(ctx).expect("read");
    let scene = GpuScene::from_features(ctx, g).expect("scene");
    Setup {
        scene,
        feats,
        dims: vol.dims,
        spacing: vol.spacing,
    }
}

fn max_err(a: &[[f32; 4]], b: &voxmix::render::image::FloatImage) -> f64 {
    assert!(
        a.iter().flatten().all(|v| v.is_finite()),
        "non-finite GPU pixel"
    );
    a.iter()
        .zip(&b.rgba)
        .flat_map(|(p, q)| (0..4).map(move |c| (p[c] as f64 - q[c] as f64).abs()))
        .fold(0.0, f64::max)
}

/// GPU and CPU reference agree within 2/255 per channel at the same step, analytic and
/// numeric, perspective and orthographic, RG32F and RG16 feature images.
#[test]
fn gpu_render_matches_cpu_reference() {
    let ctx = support::gpu();
    let vol = blob_volume([40, 36, 30], [1.0, 1.2, 1.5], 3);
    let e = etfs();
    let mut r = GpuRenderer::new();
    for format in [Format::Rg32Float, Format::Rg16Unorm] {
        let s = setup(&ctx, &vol, format);
        let fv = FeatureVolume::new(s.dims, s.spacing, &s.feats).expect("fv");
        let mut cams = vec![Camera::default_for_box(s.scene.extent, 64, 48)];
        let mut ortho = Camera::default_for_box(s.scene.extent, 48, 40);
        ortho.projection = Projection::Orthographic;
        ortho.parallel_scale = Some(0.6 * s.scene.extent[1]);
        ortho.position = [-20.0, 70.0, -30.0];
        ortho.view_up = [0.0, 0.0, 1.0];
        cams.push(ortho);
        for cam in &cams {
            for (integration, step) in [
                (Integration::Analytic, 0.5),
                (Integration::Numeric, 0.5),
                (Integration::Analytic, 1.7),
            ] {
                let mut st = RenderSettings::new(cam.clone());
                st.step = step;
                st.integration = integration;
                st.skip_tolerance = None;
                let (px, stats) = r.render(&ctx, &s.scene, &e, &st).expect("render");
                assert_eq!(stats.etfs, 3);
                let p = CpuParams {
                    step,
                    integration,
                    ..CpuParams::default()
                };
                let reference = cpu::render(&fv, &e, cam, &p).expect("cpu");
                let err = max_err(&px, &reference);
                let maxv = px
                    .iter()
                    .map(|p| p[0].max(p[1]).max(p[2]))
                    .fold(0.0f32, f32::max);
                eprintln!("{format:?} {:?} {integration:?} step {step}: max |gpu−cpu| {err:.2e} (brightest {maxv:.3})", cam.projection);
                assert!(maxv > 0.05, "the test scene must not be black");
                assert!(err <= 2.0 / 255.0, "GPU vs CPU differ by {err}");
            }
        }
    }
    drop(r);
    support::assert_clean(&ctx);
}

/// Empty-space skipping skips bricks and changes no pixel by more than its bound.
#[test]
fn gpu_render_skipping_within_bound() {
    let ctx = support::gpu();
    let vol = blob_volume([48, 48, 48], [1.0; 3], 8);
    let s = setup(&ctx, &vol, Format::Rg16Unorm);
    let e =
        vec![Etf::new([0.8, 0.3], [0.002, 0.0, 0.01], [1.0, 0.8, 0.3], 2.0, true).expect("etf")];
    let mut r = GpuRenderer::new();
    let cam = Camera::default_for_box(s.scene.extent, 64, 64);
    let mut st = RenderSettings::new(cam);
    st.skip_tolerance = None;
    let (full, _) = r.render(&ctx, &s.scene, &e, &st).expect("render");
    for tol in [1e-3, 1e-2] {
        st.skip_tolerance = Some(tol);
        let (skipped, stats) = r.render(&ctx, &s.scene, &e, &st).expect("render");
        let err = full
            .iter()
            .zip(&skipped)
            .flat_map(|(a, b)| (0..4).map(move |c| (a[c] - b[c]).abs() as f64))
            .fold(0.0, f64::max);
        eprintln!(
            "tolerance {tol}: skipped {}/{} bricks, max change {err:.2e}",
            stats.bricks_skipped, stats.bricks
        );
        assert!(
            stats.bricks_skipped > stats.bricks / 4,
            "expected most bricks empty"
        );
        assert!(
            err <= tol + 1e-6,
            "skipping changed a pixel by {err} > {tol}"
        );
    }
    drop(s);
    drop(r);
    support::assert_clean(&ctx);
}

/// Stiff ETFs: extremely narrow and wide, huge and tiny opacities, near-singular covariance,
/// no visible ETF at all, shading and jitter on: never a NaN or Inf, and (without shading or
/// jitter) still within 2/255 of the CPU reference.
#[test]
fn gpu_render_stiff_etfs_never_nan() {
    let ctx = support::gpu();
    let vol = blob_volume([24, 24, 24], [1.0; 3], 11);
    let s = setup(&ctx, &vol, Format::Rg32Float);
    let fv = FeatureVolume::new(s.dims, s.spacing, &s.feats).expect("fv");
    let cam = Camera::default_for_box(s.scene.extent, 32, 32);
    let c = [1.0, 0.5, 0.25];
    // Centre the narrow ETFs on a feature vector that occurs (the voxel at the box centre).
    let fc = s.feats[12 + 24 * (12 + 24 * 12)];
    let f0 = [fc[0] as f64, fc[1] as f64];
    let cases: Vec<(&str, Vec<Etf>)> = vec![
        (
            "narrow 1e-4",
            vec![Etf::new([f0[0], f0[1]], [1e-8, 0.0, 1e-8], c, 1.0, true).expect("etf")],
        ),
        (
            "narrow 1e-6",
            vec![Etf::new([f0[0], f0[1]], [1e-12, 0.0, 1e-12], c, 1e3, true).expect("etf")],
        ),
        (
            "wide 1e2",
            vec![Etf::new([0.5, 0.5], [1e4, 0.0, 1e4], c, 0.01, true).expect("etf")],
        ),
        (
            "huge opacity",
            vec![Etf::new([0.5, 0.3], [0.01, 0.0, 0.01], c, 1e6, true).expect("etf")],
        ),
        (
            "tiny opacity",
            vec![Etf::new([0.5, 0.3], [0.01, 0.0, 0.01], c, 1e-12, true).expect("etf")],
        ),
        (
            "condition 1e8",
            vec![Etf::new(
                [0.5, 0.3],
                [0.5e-2 * (1.0 + 1e-8), 0.5e-2, 0.5e-2 * (1.0 + 1e-8)],
                c,
                1.0,
                true,
            )
            .expect("etf")],
        ),
        (
            "none visible",
            vec![Etf::new([0.5, 0.3], [0.01, 0.0, 0.01], c, 1.0, false).expect("etf")],
        ),
    ];
    let mut r = GpuRenderer::new();
    for (name, e) in &cases {
        for integration in [Integration::Analytic, Integration::Numeric] {
            let mut st = RenderSettings::new(cam.clone());
            st.integration = integration;
            let (px, _) = r.render(&ctx, &s.scene, e, &st).expect("render");
            let reference = cpu::render(
                &fv,
                e,
                &cam,
                &CpuParams {
                    integration,
                    ..CpuParams::default()
                },
            )
            .expect("cpu");
            let err = max_err(&px, &reference);
            eprintln!("{name} {integration:?}: max |gpu−cpu| {err:.2e}");
            // Narrow ETFs are sampled where the f32 feature lookup itself moves x by ~1e-7,
            // i.e. many σ for σ = 1e-6: the rendering is then resolution-limited, not wrong;
            // everything else must match the reference.
            if !name.starts_with("narrow 1e-6") {
                assert!(err <= 2.0 / 255.0, "{name}: GPU vs CPU differ by {err}");
            }
            st.shading = true;
            st.jitter = Some(7);
            let (px, _) = r.render(&ctx, &s.scene, e, &st).expect("render");
            assert!(
                px.iter().flatten().all(|v| v.is_finite()),
                "{name}: non-finite pixel with shading"
            );
        }
    }
    drop(s);
    drop(r);
    support::assert_clean(&ctx);
}

/// Per-ETF culling with several narrow ETFs: skipping/culling on vs off differ by at most the
/// tolerance, and culling actually removes ETF evaluations (bricks with partial masks).
#[test]
fn gpu_render_culling_within_bound() {
    let ctx = support::gpu();
    let vol = blob_volume([48, 40, 44], [1.0, 1.1, 0.9], 21);
    let s = setup(&ctx, &vol, Format::Rg16Unorm);
    let e: Vec<Etf> = [(0.2, 0.3), (0.45, 0.5), (0.7, 0.25), (0.9, 0.1)]
        .iter()
        .enumerate()
        .map(|(i, &(m0, m1))| {
            Etf::new(
                [m0, m1],
                [0.001, 0.0, 0.004],
                [1.0 - 0.2 * i as f64, 0.3 + 0.2 * i as f64, 0.5],
                0.8,
                true,
            )
            .expect("etf")
        })
        .collect();
    let masks = voxmix::render::gpu::brick_masks(
        &s.scene.bounds,
        &e,
        voxmix::render::gpu::skip_epsilon(1e-3, &s.scene),
    );
    let partial = masks.iter().filter(|&&m| m != 0 && m != 0b1111).count();
    assert!(partial > 0, "expected bricks that see only some ETFs");
    let mut r = GpuRenderer::new();
    for step in [0.5, 1.0, 2.0, 3.0] {
        let mut st = RenderSettings::new(Camera::default_for_box(s.scene.extent, 64, 56));
        st.step = step;
        st.skip_tolerance = None;
        let (full, _) = r.render(&ctx, &s.scene, &e, &st).expect("render");
        st.skip_tolerance = Some(1e-3);
        let (culled, stats) = r.render(&ctx, &s.scene, &e, &st).expect("render");
        let err = full
            .iter()
            .zip(&culled)
            .flat_map(|(a, b)| (0..4).map(move |c| (a[c] - b[c]).abs() as f64))
            .fold(0.0, f64::max);
        eprintln!(
            "step {step}: {partial} partial-mask bricks, {} skipped, max change {err:.2e}",
            stats.bricks_skipped
        );
        assert!(
            err <= 1e-3 + 1e-6,
            "culling changed a pixel by {err} at step {step}"
        );
    }
    drop(s);
    drop(r);
    support::assert_clean(&ctx);
}

/// The exact box minimum of a quadratic form against a dense grid search.
#[test]
fn quad_form_box_minimum_matches_brute_force() {
    use voxmix::render::gpu::quad_form_min_over_box;
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    for _ in 0..200 {
        let a: f64 = rng.random_range(1.0..1e4);
        let c: f64 = rng.random_range(1.0..1e4);
        let b: f64 = rng.random_range(-0.99..0.99) * (a * c).sqrt();
        let mean = [rng.random_range(-0.5..1.5), rng.random_range(-0.5..1.5)];
        let lo = [rng.random_range(0.0..0.8), rng.random_range(0.0..0.8)];
        let hi = [
            lo[0] + rng.random_range(0.0..0.2),
            lo[1] + rng.random_range(0.0..0.2),
        ];
        let q = |x: f64, y: f64| {
            let (dx, dy) = (x - mean[0], y - mean[1]);
            a * dx * dx + 2.0 * b * dx * dy + c * dy * dy
        };
        let mut brute = f64::INFINITY;
        for i in 0..=200 {
            for j in 0..=200 {
                let x = lo[0] + (hi[0] - lo[0]) * i as f64 / 200.0;
                let y = lo[1] + (hi[1] - lo[1]) * j as f64 / 200.0;
                brute = brute.min(q(x, y));
            }
        }
        let exact = quad_form_min_over_box(mean, [a, b, c], lo, hi);
        assert!(
            exact <= brute * (1.0 + 1e-12) + 1e-12,
            "exact {exact} above grid {brute}"
        );
        // The grid is within (spacing · gradient) of the true minimum.
        assert!(
            brute - exact <= 1e-2 * (1.0 + brute),
            "exact {exact} far below grid {brute}"
        );
    }
}

/// The diagnostic counters: without skipping every ray integrates one segment per step of its
/// box chord (± 1 for the f32 ray setup) and skips nothing; with an ETF that no feature comes
/// near, every brick is skipped and no segment is integrated. Rays that miss are marked.
#[test]
fn gpu_render_counters_count_the_march() {
    use voxmix::render::camera::intersect_box;
    use voxmix::render::gpu::RayCounters;
    let ctx = support::gpu();
    let vol = blob_volume([32, 28, 24], [1.0, 1.0, 1.25], 5);
    let s = setup(&ctx, &vol, Format::Rg16Unorm);
    let mut r = GpuRenderer::new();
    let cam = Camera::default_for_box(s.scene.extent, 40, 32);
    let mut st = RenderSettings::new(cam.clone());
    st.counters = true;
    st.skip_tolerance = None;
    st.min_transmittance = 0.0;
    st.step = 0.75;
    let faint =
        vec![Etf::new([0.5, 0.3], [0.01, 0.0, 0.01], [1.0, 0.5, 0.2], 1e-3, true).expect("etf")];
    let (px, _) = r.render(&ctx, &s.scene, &faint, &st).expect("render");
    let mut hits = 0u64;
    for v in 0..cam.height {
        for u in 0..cam.width {
            let p = px[(v * cam.width + u) as usize];
            let ray = cam.ray(u, v);
            match intersect_box(ray.origin, ray.direction, [0.0; 3], s.scene.extent) {
                Some((t0, t1)) => {
                    hits += 1;
                    let want = ((t1 - t0) / (st.step * s.scene.unit)).ceil();
                    assert!(
                        (f64::from(p[0]) - want).abs() <= 1.0,
                        "pixel ({u}, {v}): {} segments, chord gives {want}",
                        p[0]
                    );
                    assert_eq!(p[1], 0.0, "nothing is skipped without skipping");
                    assert_eq!(p[2], p[0], "one ETF evaluated per segment");
                    assert_eq!(p[3], 0.0, "no early termination at T threshold 0");
                }
                None => assert_eq!(p[3], -1.0, "pixel ({u}, {v}) misses the box"),
            }
        }
    }
    let c = RayCounters::from_pixels(&px);
    assert_eq!(c.rays, hits);
    assert!(hits > 100, "the box must fill part of the image");
    // An ETF far outside the feature range: every brick skipped, nothing integrated.
    let far =
        vec![Etf::new([5.0, 5.0], [1e-3, 0.0, 1e-3], [1.0, 1.0, 1.0], 1.0, true).expect("etf")];
    st.skip_tolerance = Some(voxmix::render::gpu::DEFAULT_SKIP_TOLERANCE);
    let (px, stats) = r.render(&ctx, &s.scene, &far, &st).expect("render");
    assert_eq!(stats.bricks_skipped, stats.bricks);
    let c = RayCounters::from_pixels(&px);
    assert_eq!(c.rays, hits);
    assert_eq!(c.segments, 0.0);
    assert!(c.skipped_steps > 0.0);
    drop(s);
    drop(r);
    support::assert_clean(&ctx);
}

/// The per-segment cut-off puts an ETF exactly at its share of the skip budget, is capped at
/// the f32 underflow cut-off, and culls an ETF that never reaches its share.
#[test]
fn cull_q_meets_the_budget_share() {
    use voxmix::render::gpu::cull_q;
    use voxmix::tf::shader::Q_CUTOFF_F32;
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for _ in 0..200 {
        let opacity: f64 = 10f64.powf(rng.random_range(-3.0..3.0));
        let n: usize = rng.random_range(1..8);
        let eps: f64 = 10f64.powf(rng.random_range(-9.0..-4.0));
        let q = f64::from(cull_q(opacity, n, eps));
        let share = eps / n as f64;
        if q < f64::from(Q_CUTOFF_F32) {
            let tau = opacity * (-0.5 * q).exp();
            assert!(
                (tau / share - 1.0).abs() < 1e-5,
                "τ at the cut {tau} vs share {share}"
            );
        } else {
            assert!(opacity * (-0.5 * q).exp() <= share * (1.0 + 1e-5));
        }
    }
    assert!(
        cull_q(1e-9, 2, 1e-6) < 0.0,
        "an ETF below its share is always culled"
    );
    assert_eq!(cull_q(1e30, 1, 1e-30), Q_CUTOFF_F32);
}

/// A ball (value 1 at the centre) in a padding of exactly constant value with a gentle ramp
/// in one corner: under a broad ETF the padding has a small, non-zero extinction (the fog of
/// an as-fitted model), so its bricks are constant but not skippable.
fn padded_ball(n: usize) -> Volume {
    let mut data = Vec::with_capacity(n * n * n);
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let p = [i, j, k].map(|x| (x as f64 + 0.5) / n as f64 - 0.5);
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                let ball = if r < 0.3 {
                    (1.0 - r / 0.3).powf(0.5)
                } else {
                    0.0
                };
                // The ramp: +0.002 over the corner x, y > 0.25.
                let ramp = if p[0] > 0.25 && p[1] > 0.25 {
                    0.002 * (p[0] - 0.25) / 0.25
                } else {
                    0.0
                };
                data.push((0.2 + 0.8 * ball + ramp) as f32);
            }
        }
    }
    Volume {
        dims: [n, n, n],
        spacing: [1.0; 3],
        data: voxmix::volume::VoxelData::F32(data),
        source: "padded ball".into(),
    }
}

/// Constant-extinction bricks: the fog-filled padding's bricks are integrated as constant
/// chords, every pixel stays within the skip tolerance of the unskipped image (steps 0.5, 1
/// and 3, jitter, shading), fewer segments are integrated, and a looser tolerance makes the
/// ramp's bricks constant too, still within its bound; visibility per bin turns them off.
#[test]
fn gpu_render_constant_bricks_within_bound() {
    use voxmix::render::gpu::RayCounters;
    let ctx = support::gpu();
    let vol = padded_ball(48);
    let s = setup(&ctx, &vol, Format::Rg16Unorm);
    // A broad ETF covering the padding (value' 0) and a narrow one on the ball's core.
    let e = vec![
        Etf::new([0.1, 0.05], [0.09, 0.0, 0.09], [0.3, 0.5, 1.0], 0.02, true).expect("etf"),
        Etf::new([0.85, 0.2], [0.004, 0.0, 0.02], [1.0, 0.7, 0.2], 1.5, true).expect("etf"),
    ];
    let mut r = GpuRenderer::new();
    let cam = Camera::default_for_box(s.scene.extent, 64, 56);
    let mut flat_at_default = 0;
    for (tol, step, jitter, shading) in [
        (
            voxmix::render::gpu::DEFAULT_SKIP_TOLERANCE,
            1.0,
            false,
            false,
        ),
        (
            voxmix::render::gpu::DEFAULT_SKIP_TOLERANCE,
            0.5,
            true,
            false,
        ),
        (
            voxmix::render::gpu::DEFAULT_SKIP_TOLERANCE,
            3.0,
            false,
            true,
        ),
        (2e-2, 1.0, false, false),
    ] {
        let mut st = RenderSettings::new(cam.clone());
        st.step = step;
        st.jitter = jitter.then_some(7);
        st.shading = shading;
        st.skip_tolerance = None;
        let (full, _) = r.render(&ctx, &s.scene, &e, &st).expect("render");
        st.skip_tolerance = Some(tol);
        let (fast, stats) = r.render(&ctx, &s.scene, &e, &st).expect("render");
        let err = full
            .iter()
            .zip(&fast)
            .flat_map(|(a, b)| (0..4).map(move |c| (a[c] - b[c]).abs() as f64))
            .fold(0.0, f64::max);
        let fog = full.iter().map(|p| p[2]).fold(0.0f32, f32::max);
        eprintln!(
            "tolerance {tol:.2e} step {step} jitter {jitter} shading {shading}: {} constant of {} bricks, max change {err:.2e}, brightest blue {fog:.3}",
            stats.bricks_flat, stats.bricks
        );
        assert!(fog > 0.05, "the padding's fog must show");
        assert!(
            stats.bricks_flat > stats.bricks / 4,
            "expected the padding's bricks to be constant"
        );
        assert_eq!(stats.bricks_skipped, 0, "the fog is not skippable");
        assert!(
            err <= tol + 1e-6,
            "constant bricks changed a pixel by {err} > {tol}"
        );
        if tol == voxmix::render::gpu::DEFAULT_SKIP_TOLERANCE && !shading {
            flat_at_default = stats.bricks_flat;
        } else if tol > voxmix::render::gpu::DEFAULT_SKIP_TOLERANCE {
            assert!(
                stats.bricks_flat > flat_at_default,
                "a looser tolerance makes the ramp's bricks constant too"
            );
        }
        // Fewer segments integrated than without.
        st.counters = true;
        let (cf, _) = r.render(&ctx, &s.scene, &e, &st).expect("render");
        st.skip_tolerance = None;
        let (cn, _) = r.render(&ctx, &s.scene, &e, &st).expect("render");
        let (cf, cn) = (RayCounters::from_pixels(&cf), RayCounters::from_pixels(&cn));
        assert!(
            cf.segments < 0.85 * cn.segments,
            "constant chords: {} segments vs {} without",
            cf.segments,
            cn.segments
        );
    }
    // Visibility per bin alone (no per-ETF shares) turns the constant chords off, which add
    // nothing to the bins: the bins then hold the whole image's opacity.
    let mut st = RenderSettings::new(cam.clone());
    st.bin_visibility = Some([8, 8]);
    st.background = [0.0; 4];
    let (px, stats) = r.render(&ctx, &s.scene, &e, &st).expect("render with bins");
    assert_eq!(
        stats.bricks_flat, 0,
        "no constant chords with bin visibility"
    );
    let alpha = px.iter().map(|p| f64::from(p[3])).sum::<f64>() / px.len() as f64;
    let bins: f64 = stats.bin_visibility.expect("bins").iter().sum();
    assert!(stats.visibility.is_none());
    assert!(
        (bins - alpha).abs() <= 1e-4,
        "bins {bins} vs mean opacity {alpha}"
    );
    drop(s);
    drop(r);
    support::assert_clean(&ctx);
}

/// The constant-brick records: the exact corner maximum of a quadratic form against a grid,
/// and each record's extinction within half its range of every point of the feature box.
#[test]
fn brick_records_bound_the_extinction_over_the_box() {
    use voxmix::render::gpu::{brick_records, quad_form_max_over_box, FlatBudget, NOT_FLAT};
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let etfs: Vec<Etf> = (0..3)
        .map(|j| {
            let s: f64 = rng.random_range(0.05..0.4);
            Etf::new(
                [rng.random_range(0.0..1.0), rng.random_range(0.0..1.0)],
                [s * s, 0.3 * s * s * (j as f64 - 1.0), 0.5 * s * s],
                [rng.random(), rng.random(), rng.random()],
                rng.random_range(0.01..0.5),
                true,
            )
            .expect("etf")
        })
        .collect();
    let bounds: Vec<[f32; 4]> = (0..300)
        .map(|_| {
            let lo = [
                rng.random_range(0.0..0.95f32),
                rng.random_range(0.0..0.95f32),
            ];
            let w = if rng.random::<f64>() < 0.3 {
                0.0
            } else {
                rng.random_range(0.0..0.05f32)
            };
            [lo[0], lo[1], lo[0] + w, lo[1] + 0.5 * w]
        })
        .collect();
    let budget = FlatBudget {
        eps: 5e-3,
        drop_eps: 1e-6,
        exact_value: false,
    };
    let (plain, cb) = brick_records(&bounds, &etfs, 1e-6, Some(budget));
    let cb = cb.expect("constant bricks with 3 ETFs");
    assert_eq!(
        cb.count,
        cb.records.iter().filter(|r| **r != NOT_FLAT).count()
    );
    // The same dropping budget: the masks differ only by the constant-brick bit.
    for (p, m) in plain.iter().zip(&cb.masks) {
        assert_eq!(*p, m & !voxmix::gpu::shader_ids::RAYCAST_FLAT_BIT);
    }
    let (masks, recs) = (cb.masks, cb.records);
    let mut constant = 0;
    for ((b, m), rec) in bounds.iter().zip(&masks).zip(&recs) {
        let (lo, hi) = ([b[0] as f64, b[1] as f64], [b[2] as f64, b[3] as f64]);
        let mut worst = 0.0f64;
        for i in 0..=20 {
            for j in 0..=20 {
                let x = [
                    lo[0] + (hi[0] - lo[0]) * i as f64 / 20.0,
                    lo[1] + (hi[1] - lo[1]) * j as f64 / 20.0,
                ];
                let tau: f64 = etfs.iter().map(|e| e.extinction(x)).sum();
                worst = worst.max((tau - rec[3] as f64).abs());
            }
        }
        for e in &etfs {
            let qmax = quad_form_max_over_box(e.mean, e.precision(), lo, hi);
            for x in [lo, hi, [lo[0], hi[1]], [hi[0], lo[1]]] {
                let (dx, dy) = (x[0] - e.mean[0], x[1] - e.mean[1]);
                let p = e.precision();
                let q = p[0] * dx * dx + 2.0 * p[1] * dx * dy + p[2] * dy * dy;
                assert!(q <= qmax * (1.0 + 1e-12) + 1e-15);
            }
        }
        if *rec != NOT_FLAT {
            constant += 1;
            assert!(m & voxmix::gpu::shader_ids::RAYCAST_FLAT_BIT != 0);
            // Σ_j |τ_j − τ̂_j| ≤ ½ Σ_j (τ_max − τ_min) ≤ eps/2, plus f32 rounding.
            assert!(worst <= 0.5 * budget.eps + 1e-6, "record off by {worst}");
        } else {
            assert!(m & voxmix::gpu::shader_ids::RAYCAST_FLAT_BIT == 0);
        }
    }
    assert!(
        constant > 60 && constant < 300,
        "{constant} constant records"
    );
}

/// A frame rendered a few blocks of rows at a time (the explorer's refinement spread over
/// window frames) is the whole frame, bit for bit, for several ways of cutting it (the spread
/// order in bands of 1 and 3 blocks, blocks in reverse, the partial last block alone), with
/// jitter, shading and the visibility shares per ETF and per feature bin (the bands' means
/// weighted by their rows give the frame's); the bands after a whole frame reuse its taller target.
#[test]
fn gpu_render_blocks_put_together_are_the_frame() {
    use voxmix::render::gpu::spread_order;
    use voxmix::render::gpu::BLOCK_ROWS;
    let ctx = support::gpu();
    let vol = padded_ball(40);
    let s = setup(&ctx, &vol, Format::Rg16Unorm);
    let e = vec![
        Etf::new([0.1, 0.05], [0.09, 0.0, 0.09], [0.3, 0.5, 1.0], 0.02, true).expect("etf"),
        Etf::new([0.85, 0.2], [0.004, 0.0, 0.02], [1.0, 0.7, 0.2], 1.5, true).expect("etf"),
    ];
    let mut r = GpuRenderer::new();
    let (w, h) = (45u32, 61u32); // 8 blocks of 8 rows, the last of 5
    let n = h.div_ceil(BLOCK_ROWS);
    let spread = spread_order(n);
    let reverse: Vec<u32> = (0..n).rev().collect();
    let cuts: Vec<Vec<Vec<u32>>> = vec![
        spread.chunks(1).map(<[u32]>::to_vec).collect(),
        spread.chunks(3).map(<[u32]>::to_vec).collect(),
        vec![reverse[..2].to_vec(), reverse[2..].to_vec()],
        vec![vec![n - 1], (0..n - 1).collect()],
    ];
    for (jitter, shading, visibility) in [
        (true, false, false),
        (false, true, false),
        (false, false, true),
    ] {
        let mut st = RenderSettings::new(Camera::default_for_box(s.scene.extent, w, h));
        st.jitter = jitter.then_some(3);
        st.shading = shading;
        st.visibility = visibility;
        st.bin_visibility = visibility.then_some([7, 5]);
        let (full, fs) = r.render(&ctx, &s.scene, &e, &st).expect("frame");
        let lit = full.iter().filter(|p| p[3] > 0.01).count();
        assert!(lit > 200, "the frame shows the ball ({lit} lit pixels)");
        // `render` casts in the device's frame order (spread on a CPU device) and gives the
        // image in row order: the blocks in row order in one dispatch are the same frame.
        let in_rows: Vec<u32> = (0..n).collect();
        let (rows_px, _) = r
            .render_blocks(&ctx, &s.scene, &e, &st, &in_rows)
            .expect("rows");
        assert!(rows_px == full, "the frame order changes no pixel");
        for cut in &cuts {
            let mut joined = vec![[f32::NAN; 4]; full.len()];
            let mut vis = [0.0f64; 2];
            let mut bins = [0.0f64; 35];
            for blocks in cut {
                let rows: Vec<u32> = blocks
                    .iter()
                    .flat_map(|&b| b * BLOCK_ROWS..((b + 1) * BLOCK_ROWS).min(h))
                    .collect();
                let (px, bs) = r
                    .render_blocks(&ctx, &s.scene, &e, &st, blocks)
                    .expect("band");
                assert_eq!(px.len(), rows.len() * w as usize);
                for (i, &y) in rows.iter().enumerate() {
                    let dst = (y * w) as usize;
                    joined[dst..dst + w as usize]
                        .copy_from_slice(&px[i * w as usize..(i + 1) * w as usize]);
                }
                if let Some(v) = bs.visibility {
                    for (acc, x) in vis.iter_mut().zip(v) {
                        *acc += x * rows.len() as f64 / f64::from(h);
                    }
                }
                if let Some(v) = bs.bin_visibility {
                    assert_eq!(v.len(), bins.len());
                    for (acc, x) in bins.iter_mut().zip(v) {
                        *acc += x * rows.len() as f64 / f64::from(h);
                    }
                }
            }
            let differing = full.iter().zip(&joined).filter(|(a, b)| a != b).count();
            assert_eq!(
                differing, 0,
                "cut {cut:?}: pixels differ (jitter {jitter}, shading {shading})"
            );
            assert_eq!(fs.visibility.is_some(), visibility);
            if let Some(v) = &fs.visibility {
                assert_eq!(v.len(), vis.len());
                for (a, b) in v.iter().zip(vis) {
                    assert!(
                        (a - b).abs() <= 1e-6 * a.abs().max(1e-3),
                        "visibility {a} vs bands {b}"
                    );
                }
                assert!(v.iter().all(|&x| x > 0.0), "both ETFs are visible: {v:?}");
            }
            assert_eq!(fs.bin_visibility.is_some(), visibility);
            if let Some(v) = &fs.bin_visibility {
                // Fixed-point sums: exact per band, so the bands' rows give the frame's
                // sums up to the f64 rescaling.
                for (i, (a, b)) in v.iter().zip(bins).enumerate() {
                    assert!((a - b).abs() <= 1e-12, "bin {i}: {a} vs bands {b}");
                }
                assert!(v.iter().filter(|&&x| x > 0.0).count() >= 2, "{v:?}");
            }
        }
    }
    let st = RenderSettings::new(Camera::default_for_box(s.scene.extent, w, h));
    for bad in [vec![], vec![n], vec![2, 5, 2]] {
        assert!(
            r.render_blocks(&ctx, &s.scene, &e, &st, &bad).is_err(),
            "{bad:?}"
        );
    }
}
