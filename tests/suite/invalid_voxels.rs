//! Missing voxels (NaN/Inf, or outside a `--mask` volume) under the `mask` policy: the
//! normalization, gradients, histogram, fit and log-likelihood leave them out on the GPU and
//! in the f64 twins alike, a mask file equals NaN at the same voxels, and the ray caster gives
//! them zero extinction with the rule of docs/image-model.md#missing-voxels on GPU and CPU.
//! Guards: `features` (`voxel_valid`, `deriv`), `glsl/features/features.comp`, `fitting`,
//! `volume::apply_mask`, `glsl/render/raycast.comp` (MASKED), `render::cpu::FeatureVolume`.

use crate::support;

use std::ops::ControlFlow;
use std::path::Path;
use std::process::Command;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use support::volumes::{blob_volume, random_volume};
use voxmix::features::gpu::{compute_features_gpu, FeatureOptions};
use voxmix::features::{compute_features_f64, Features64, Histogram2D};
use voxmix::fitting::{self, FitSpec, Method, PrepareOptions};
use voxmix::gmm::{EmParams, GreedyTarget};
use voxmix::gpu::{Context, Format};
use voxmix::render::camera::Camera;
use voxmix::render::cpu::{self, CpuParams, FeatureVolume, Integration};
use voxmix::render::gpu::{GpuRenderer, GpuScene, RenderSettings};
use voxmix::tf::Etf;
use voxmix::volume::{self, Endian, InvalidPolicy, OpenOptions, Volume, VoxelData, VoxelType};

const RESAMPLED: &str = "nibabel/resampled_anat_moved.nii";

fn voxmix() -> Command {
    Command::new(env!("CARGO_BIN_EXE_voxmix"))
}

/// `vol` as float32 with NaN at a seeded 3 % of the voxels, a NaN box, and ±Inf at a few.
fn with_missing(vol: &Volume, seed: u64) -> Volume {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let [nx, ny, nz] = vol.dims;
    let mut v: Vec<f32> = (0..vol.len()).map(|i| vol.value_f64(i) as f32).collect();
    for (i, x) in v.iter_mut().enumerate() {
        let (a, b, c) = (i % nx, (i / nx) % ny, i / (nx * ny));
        let in_box = a >= nx / 4 && a < nx / 2 && b >= ny / 3 && b < ny / 2 && c < nz / 2;
        let r: f64 = rng.random();
        if in_box || r < 0.03 {
            *x = f32::NAN;
        } else if r < 0.032 {
            *x = if r < 0.031 {
                f32::INFINITY
            } else {
                f32::NEG_INFINITY
            };
        }
    }
    Volume {
        dims: vol.dims,
        spacing: vol.spacing,
        data: VoxelData::F32(v),
        source: format!("{} with missing voxels", vol.source),
    }
}

fn valid_count(vol: &Volume) -> usize {
    vol.len() - vol.invalid_count()
}

/// The value range and gradient maximum come from the finite voxels only, and a finite voxel
/// next to a missing one takes the one-sided difference away from it (f64 twin and GPU).
#[test]
fn normalization_ignores_nan_and_gradients_go_one_sided() {
    let line = [0.0f32, 2.0, f32::NAN, 3.0, 7.0, f32::INFINITY];
    let vol = Volume {
        dims: [6, 1, 1],
        spacing: [1.0; 3],
        data: VoxelData::F32(line.to_vec()),
        source: "line".into(),
    };
    let f = compute_features_f64(&vol, None, None).expect("f64 features");
    assert_eq!((f.norm.vmin, f.norm.vmax), (0.0, 7.0));
    // |∇value'| per voxel: forward 2/7, backward 2/7 (right neighbour missing), forward 4/7
    // (left neighbour missing), backward 4/7 (right neighbour infinite).
    assert!(
        (f.norm.gmax - 4.0 / 7.0).abs() < 1e-15,
        "gmax {}",
        f.norm.gmax
    );
    let want = [
        [0.0, 0.5],
        [2.0 / 7.0, 0.5],
        [0.0, 0.0],
        [3.0 / 7.0, 1.0],
        [1.0, 1.0],
        [0.0, 0.0],
    ];
    for (i, (g, w)) in f.data.iter().zip(want).enumerate() {
        assert!(
            (g[0] - w[0]).abs() < 1e-15 && (g[1] - w[1]).abs() < 1e-15,
            "voxel {i}: {g:?} vs {w:?}"
        );
    }
    assert_eq!(f.invalid_count(), 2);
    assert_eq!(f.histogram([8, 8]).total(), 4.0);

    let ctx = support::gpu();
    let g = compute_features_gpu(
        &ctx,
        &vol,
        &FeatureOptions {
            bins: Some([8, 8]),
            keep_features: true,
            ..Default::default()
        },
    )
    .expect("gpu features");
    assert_eq!((g.norm.vmin, g.norm.vmax), (0.0, 7.0));
    assert!(
        (g.norm.gmax - 4.0 / 7.0).abs() < 1e-6,
        "gpu gmax {}",
        g.norm.gmax
    );
    let feats = g.read_features(&ctx).expect("read");
    for (i, (g, w)) in feats.iter().zip(want).enumerate() {
        assert!(
            (f64::from(g[0]) - w[0]).abs() < 1e-6 && (f64::from(g[1]) - w[1]).abs() < 1e-6,
            "gpu voxel {i}: {g:?} vs {w:?}"
        );
    }
    assert_eq!(g.histogram.as_ref().expect("hist").total(), 4.0);
    drop(g);
    support::assert_clean(&ctx);
}

/// On seeded volumes with NaN/Inf sprinkled in and a NaN box, cut into several slabs, the GPU
/// features, gradient maximum and histogram equal the f64 twin within the tolerances of
/// tests/gpu_features.rs: value' ≤ 1e-6, gradient' ≤ 1e-5, gmax relative ≤ 1e-5; missing
/// voxels are (0, 0) exactly and no histogram bin counts them.
#[test]
fn gpu_features_with_missing_voxels_match_f64() {
    let ctx = support::gpu();
    for (seed, dims, spacing, slab_bytes) in [
        (
            11u64,
            [31usize, 27, 22],
            [1.0, 1.0, 1.0],
            Some(8 * 31 * 27 * 4),
        ),
        (12, [24, 19, 17], [0.8, 1.1, 2.0], None),
    ] {
        let vol = with_missing(&random_volume(dims, spacing, seed), seed);
        let n_valid = valid_count(&vol);
        assert!(
            vol.invalid_count() > vol.len() / 50,
            "test needs missing voxels"
        );
        let cpu = compute_features_f64(&vol, None, None).expect("cpu");
        let g = compute_features_gpu(
            &ctx,
            &vol,
            &FeatureOptions {
                bins: Some([64, 48]),
                image: Some(Format::Rg16Unorm),
                keep_features: true,
                max_slab_bytes: slab_bytes,
                workgroups: 7,
                ..Default::default()
            },
        )
        .expect("gpu");
        if slab_bytes.is_some() {
            assert!(g.slabs > 1, "test meant to exercise several slabs");
        }
        assert_eq!(
            g.image.as_ref().expect("image").desc().format,
            Format::Rgba16Unorm,
            "missing voxels need the validity channel"
        );
        assert_eq!((g.norm.vmin, g.norm.vmax), (cpu.norm.vmin, cpu.norm.vmax));
        let rel_gmax = (g.norm.gmax - cpu.norm.gmax).abs() / cpu.norm.gmax;
        let feats = g.read_features(&ctx).expect("read");
        let (mut ev, mut eg) = (0.0f64, 0.0f64);
        for (i, (a, b)) in feats.iter().zip(&cpu.data).enumerate() {
            if cpu.is_valid(i) {
                ev = ev.max((f64::from(a[0]) - b[0]).abs());
                eg = eg.max((f64::from(a[1]) - b[1]).abs());
            } else {
                assert_eq!(*a, [0.0, 0.0], "missing voxel {i}");
            }
        }
        eprintln!("seed {seed}: {} missing of {}, slabs {}, max|Δvalue'| {ev:.2e} max|Δgradient'| {eg:.2e} rel Δgmax {rel_gmax:.2e}", vol.invalid_count(), vol.len(), g.slabs);
        assert!(ev <= 1e-6, "value' differs by {ev}");
        assert!(eg <= 1e-5, "gradient' differs by {eg}");
        assert!(
            rel_gmax <= 1e-5,
            "gmax {} vs {}",
            g.norm.gmax,
            cpu.norm.gmax
        );

        let h = g.histogram.as_ref().expect("histogram");
        assert_eq!(h.total(), n_valid as f64);
        let mut own = Histogram2D::new([64, 48]);
        for (i, f) in feats.iter().enumerate() {
            if cpu.is_valid(i) {
                own.add([f64::from(f[0]), f64::from(f[1])], 1.0);
            }
        }
        for b in 0..h.len() {
            assert_eq!(h.count[b], own.count[b], "bin {b}");
        }
        let h64 = cpu.histogram([64, 48]);
        assert_eq!(h64.total(), n_valid as f64);
        let moved: f64 = (0..h.len())
            .map(|b| (h.count[b] - h64.count[b]).abs())
            .sum::<f64>()
            / 2.0;
        assert!(
            moved <= 0.001 * n_valid as f64 + 2.0,
            "{moved} voxels changed bins"
        );
    }
    support::assert_clean(&ctx);
}

fn write_nrrd(dir: &Path, name: &str, vol: &Volume) -> std::path::PathBuf {
    let t = vol.data.voxel_type();
    let mut bytes =
        support::formats::nrrd_header(vol.dims, t, Endian::Little, "raw", vol.spacing).into_bytes();
    bytes.push(b'\n');
    bytes.extend(support::formats::to_bytes(&vol.data, Endian::Little));
    support::formats::write(dir, name, &bytes)
}

fn masked_opts(mask: &Path) -> OpenOptions {
    OpenOptions {
        invalid: InvalidPolicy::Mask,
        mask: Some(mask.to_path_buf()),
        ..OpenOptions::default()
    }
}

/// A mask file gives exactly what NaN at the same voxels gives: the same voxels, features,
/// normalization, histogram and fit (f64 twin), and the same GPU features and histogram.
/// A mask on another grid is refused in one line naming both files.
#[test]
fn mask_file_equals_nan_voxels() {
    let d = tempfile::tempdir().expect("tempdir");
    let base = random_volume([26, 21, 15], [1.0, 1.5, 2.0], 21);
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let inside: Vec<bool> = (0..base.len())
        .map(|i| i % 26 > 3 && rng.random::<f64>() > 0.1)
        .collect();
    let mask = Volume {
        dims: base.dims,
        spacing: base.spacing,
        data: VoxelData::U8(inside.iter().map(|&b| u8::from(b) * 7).collect()),
        source: "mask".into(),
    };
    let vp = write_nrrd(d.path(), "vol.nrrd", &base);
    let mp = write_nrrd(d.path(), "mask.nrrd", &mask);
    let masked = volume::open(&vp, &masked_opts(&mp)).expect("masked open");
    let nan = Volume {
        dims: base.dims,
        spacing: base.spacing,
        data: VoxelData::F32(
            (0..base.len())
                .map(|i| {
                    if inside[i] {
                        base.value_f64(i) as f32
                    } else {
                        f32::NAN
                    }
                })
                .collect(),
        ),
        source: "nan".into(),
    };
    let outside = inside.iter().filter(|&&b| !b).count();
    assert!(outside > base.len() / 20);
    assert_eq!(masked.invalid_count(), outside);
    assert_eq!(masked.data.voxel_type(), VoxelType::F32);
    let fm = compute_features_f64(&masked, None, None).expect("masked features");
    let fnan = compute_features_f64(&nan, None, None).expect("nan features");
    assert_eq!(fm.norm, fnan.norm);
    assert_eq!(fm.data, fnan.data);
    assert_eq!(fm.valid, fnan.valid);
    assert_eq!(fm.histogram([32, 32]), fnan.histogram([32, 32]));
    let fit_of = |vol: &Volume| {
        let prep = fitting::prepare(None, vol, &PrepareOptions::default()).expect("prepare");
        assert_eq!(
            (prep.used(), prep.masked()),
            (base.len() - outside, outside)
        );
        let spec = FitSpec {
            method: Method::Histogram,
            target: GreedyTarget::K(3),
            params: EmParams::new(3).seed(1).check().expect("params"),
            add_to: None,
            workgroups: 64,
            coarse_to_fine: false,
        };
        fitting::fit(&prep, &spec, ["value", "gradient_magnitude"], &mut |_| {
            ControlFlow::Continue(())
        })
        .expect("fit")
    };
    let (a, b) = (fit_of(&masked), fit_of(&nan));
    assert_eq!(a.exact_loglik, b.exact_loglik);
    let info = a.model.fit.as_ref().expect("fit info");
    assert_eq!(info.voxels_masked, Some(outside as u64));
    assert_eq!(info.voxels_used, Some((base.len() - outside) as u64));

    let ctx = support::gpu();
    let opts = FeatureOptions {
        bins: Some([32, 32]),
        keep_features: true,
        ..Default::default()
    };
    let gm = compute_features_gpu(&ctx, &masked, &opts).expect("gpu masked");
    let gn = compute_features_gpu(&ctx, &nan, &opts).expect("gpu nan");
    assert_eq!(gm.norm, gn.norm);
    assert_eq!(gm.histogram, gn.histogram);
    assert_eq!(
        gm.read_features(&ctx).expect("r"),
        gn.read_features(&ctx).expect("r")
    );
    drop((gm, gn));
    support::assert_clean(&ctx);

    // Another grid: one line naming both files.
    let small = Volume {
        dims: [26, 21, 14],
        spacing: base.spacing,
        data: VoxelData::U8(vec![1; 26 * 21 * 14]),
        source: "small".into(),
    };
    let sp = write_nrrd(d.path(), "small_mask.nrrd", &small);
    let e = volume::open(&vp, &masked_opts(&sp)).expect_err("grid mismatch");
    let msg = e.to_string();
    assert!(!msg.contains('\n'), "{msg}");
    assert!(
        msg.contains("small_mask.nrrd") && msg.contains("vol.nrrd"),
        "{msg}"
    );
    assert!(
        msg.contains("26×21×14") && msg.contains("26×21×15"),
        "{msg}"
    );
}

/// The GPU fit path on a volume with missing voxels: the compacted GPU features give the
/// same exact log-likelihood as the f64 sum over the valid voxels (relative 1e-5, f32
/// features and sums), and a voxel-EM fit on the GPU records the masked count.
#[test]
fn gpu_fit_and_loglik_leave_missing_voxels_out() {
    let ctx = support::gpu();
    let vol = with_missing(&random_volume([28, 22, 16], [1.0; 3], 31), 32);
    let gp = fitting::prepare(Some(&ctx), &vol, &PrepareOptions::default()).expect("gpu prep");
    let cp = fitting::prepare(None, &vol, &PrepareOptions::default()).expect("cpu prep");
    assert_eq!(gp.masked(), vol.invalid_count());
    assert_eq!(cp.masked(), vol.invalid_count());
    assert_eq!(gp.hist.total(), valid_count(&vol) as f64);
    let spec = FitSpec {
        method: Method::Voxels,
        target: GreedyTarget::K(2),
        params: EmParams::new(2)
            .seed(3)
            .max_iter(60)
            .check()
            .expect("params"),
        add_to: None,
        workgroups: 32,
        coarse_to_fine: false,
    };
    let out = fitting::fit(&gp, &spec, ["value", "gradient_magnitude"], &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("gpu voxel fit");
    let mix = &out.greedy.fit.mixture;
    let (ll_gpu, _) = fitting::exact_loglik(&gp, mix).expect("gpu ll");
    let (ll_cpu, _) = fitting::exact_loglik(&cp, mix).expect("cpu ll");
    let f: Features64 = compute_features_f64(&vol, None, None).expect("f64");
    let ll_ref = voxmix::gmm::exact_loglik_per_voxel(&f.valid_points(), mix).expect("ref");
    eprintln!("exact loglik: gpu {ll_gpu} cpu {ll_cpu} f64 {ll_ref}");
    assert!(ll_gpu.is_finite() && ll_cpu.is_finite());
    assert!(
        (ll_gpu - ll_ref).abs() <= 1e-5 * ll_ref.abs().max(1.0),
        "{ll_gpu} vs {ll_ref}"
    );
    assert!(
        (ll_cpu - ll_ref).abs() <= 1e-5 * ll_ref.abs().max(1.0),
        "{ll_cpu} vs {ll_ref}"
    );
    let info = out.model.fit.as_ref().expect("info");
    assert_eq!(info.voxels_masked, Some(vol.invalid_count() as u64));
    drop((out, gp, cp));
    support::assert_clean(&ctx);
}

/// The interpolation rule: inside a cell whose corners are all valid it is plain trilinear
/// interpolation; at a missing voxel's centre the weight is 0; next to it, the features are
/// the weighted mean of the valid corners and the weight their trilinear weight.
#[test]
fn cpu_missing_voxel_interpolation_rule() {
    let feats: Vec<[f32; 2]> = (0..8).map(|i| [i as f32 / 8.0, 0.5]).collect();
    let mut valid = vec![true; 8];
    let fv = FeatureVolume::new([2, 2, 2], [1.0; 3], &feats).expect("fv");
    let all = fv.with_validity(Some(&valid)).expect("validity");
    let p = [0.8, 1.1, 1.3];
    let (x, w) = all.sample_valid(p);
    let plain = fv.sample(p);
    assert!((w - 1.0).abs() < 1e-12, "weight {w}");
    assert!((x[0] - plain[0]).abs() < 1e-12 && (x[1] - plain[1]).abs() < 1e-12);
    valid[7] = false; // corner (1, 1, 1) at world (1.5, 1.5, 1.5)
    let one = fv.with_validity(Some(&valid)).expect("validity");
    assert_eq!(one.sample_valid([1.5, 1.5, 1.5]), ([0.0, 0.0], 0.0));
    let (x, w) = one.sample_valid([1.0, 1.0, 1.0]); // cell centre: every corner weighs 1/8
    assert!((w - 7.0 / 8.0).abs() < 1e-15, "weight {w}");
    let mean = (0..7).map(|i| i as f64 / 8.0).sum::<f64>() / 7.0;
    assert!(
        (x[0] - mean).abs() < 1e-7 && (x[1] - 0.5).abs() < 1e-7,
        "{x:?}"
    );
    assert!(FeatureVolume::new([2, 2, 2], [1.0; 3], &feats)
        .expect("fv")
        .with_validity(Some(&valid[..7]))
        .is_err());
}

fn etfs() -> Vec<Etf> {
    vec![
        Etf::new([0.3, 0.3], [0.004, 0.001, 0.01], [1.0, 0.4, 0.2], 0.1, true).expect("etf"),
        Etf::new(
            [0.6, 0.4],
            [0.003, -0.001, 0.02],
            [0.2, 0.9, 0.3],
            0.2,
            true,
        )
        .expect("etf"),
        // Covers the (0, 0) features missing voxels hold: it must not light them up.
        Etf::new(
            [0.0, 0.0],
            [0.0002, 0.0, 0.0002],
            [0.3, 0.4, 1.0],
            0.3,
            true,
        )
        .expect("etf"),
    ]
}

fn setup(ctx: &Context, vol: &Volume) -> (GpuScene, Vec<[f32; 2]>) {
    let g = compute_features_gpu(
        ctx,
        vol,
        &FeatureOptions {
            keep_features: true,
            image: Some(Format::Rg16Unorm),
            bins: None,
            ..Default::default()
        },
    )
    .expect("features");
    let feats = g.read_features(ctx).expect("read");
    (GpuScene::from_features(ctx, g).expect("scene"), feats)
}

/// A volume with a NaN ball renders on the GPU as its CPU twin does (2/255 per channel, the
/// bound of tests/gpu_render.rs), analytic and numeric; the rule matters: without it the CPU
/// image differs by far more.
#[test]
fn render_with_nan_region_matches_cpu_twin() {
    let ctx = support::gpu();
    let mut vol = blob_volume([36, 30, 26], [1.0, 1.2, 1.4], 5);
    let VoxelData::F32(v) = &mut vol.data else {
        panic!("blob volumes are float32")
    };
    for k in 0..26usize {
        for j in 0..30usize {
            for i in 0..36usize {
                let r2 = (i as f64 - 14.0).powi(2)
                    + (j as f64 - 15.0).powi(2)
                    + (k as f64 - 12.0).powi(2);
                if r2 < 49.0 {
                    v[i + 36 * (j + 30 * k)] = f32::NAN;
                }
            }
        }
    }
    let valid = vol.validity().expect("missing voxels");
    let (scene, feats) = setup(&ctx, &vol);
    assert!(scene.masked());
    let fv = FeatureVolume::new(vol.dims, vol.spacing, &feats).expect("fv");
    let fvm = fv.with_validity(Some(&valid)).expect("validity");
    let cam = Camera::default_for_box(scene.extent, 56, 44);
    let mut r = GpuRenderer::new();
    for (integration, step) in [
        (Integration::Analytic, 0.5),
        (Integration::Numeric, 0.5),
        (Integration::Analytic, 1.7),
    ] {
        let mut st = RenderSettings::new(cam.clone());
        st.step = step;
        st.integration = integration;
        st.skip_tolerance = None;
        let (px, _) = r.render(&ctx, &scene, &etfs(), &st).expect("render");
        let p = CpuParams {
            step,
            integration,
            ..CpuParams::default()
        };
        let twin = cpu::render(&fvm, &etfs(), &cam, &p).expect("cpu");
        let plain = cpu::render(&fv, &etfs(), &cam, &p).expect("cpu");
        let diff = |a: &[[f32; 4]], b: &voxmix::render::image::FloatImage| {
            assert!(a.iter().flatten().all(|x| x.is_finite()));
            a.iter()
                .zip(&b.rgba)
                .flat_map(|(p, q)| (0..4).map(move |c| (f64::from(p[c]) - f64::from(q[c])).abs()))
                .fold(0.0, f64::max)
        };
        let err = diff(&px, &twin);
        let without = diff(&px, &plain);
        eprintln!("{integration:?} step {step}: max |gpu−cpu| {err:.2e}, against the rule-less image {without:.2e}");
        assert!(err <= 2.0 / 255.0, "GPU vs CPU differ by {err}");
        assert!(
            without > 10.0 / 255.0,
            "the NaN ball must change the image ({without})"
        );
    }
    drop(r);
    drop(scene);
    support::assert_clean(&ctx);
}

/// `resampled_anat_moved.nii` (nibabel corpus, 153 NaN voxels) fits on the GPU and the CPU and
/// renders under the default `--invalid mask`, the model recording 153 masked voxels;
/// `--invalid error` refuses it in one line naming the file and the count.
#[test]
fn resampled_anat_fits_and_renders_masked() {
    let file = support::data(RESAMPLED);
    let d = tempfile::tempdir().expect("tempdir");
    for device in ["gpu", "cpu"] {
        let model = d.path().join(format!("m_{device}.json"));
        let out = voxmix()
            .args(["--validation", "--device", device, "fit"])
            .arg(&file)
            .args(["-k", "2", "-o"])
            .arg(&model)
            .output()
            .expect("run");
        assert!(
            out.status.success(),
            "{device}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let m = voxmix::gmm::model::Model::load(&model).expect("model");
        let info = m.fit.as_ref().expect("fit");
        assert_eq!(info.voxels_masked, Some(153), "{device}");
        assert_eq!(info.voxels_used, Some(17 * 21 * 3 - 153), "{device}");
        assert!(info.log_likelihood_per_voxel.is_finite());
        if device == "gpu" {
            let png = d.path().join("r.png");
            let out = voxmix()
                .args(["--validation", "render"])
                .arg(&file)
                .arg("--model")
                .arg(&model)
                .args(["--width", "32", "--height", "32", "-o"])
                .arg(&png)
                .output()
                .expect("run");
            assert!(
                out.status.success(),
                "{}",
                String::from_utf8_lossy(&out.stderr)
            );
            assert!(png.exists());
        }
    }
    let model = d.path().join("refused.json");
    let out = voxmix()
        .arg("fit")
        .arg(&file)
        .args(["--invalid", "error", "-o"])
        .arg(&model)
        .output()
        .expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line: {err}");
    assert!(
        lines[0].contains("resampled_anat_moved.nii") && lines[0].contains("153"),
        "{err}"
    );
    assert!(!model.exists(), "no partial output");
}

/// Model files without the new fields still load.
#[test]
fn older_model_files_load_without_voxel_counts() {
    let j = r#"{"format":"voxmix-model","version":1,
        "feature_space":{"axes":["value","gradient_magnitude"],"value_range":[0,1],"gradient_max":1},
        "components":[{"name":"c0","weight":1,"mean":[0.5,0.5],"covariance":[[0.01,0],[0,0.01]],
            "color":[1,1,1],"opacity":1,"visible":true}],
        "fit":{"method":"greedy-em","data":"histogram","iterations":3,"converged":true,
            "log_likelihood_per_voxel":1.5,"seconds":0.1}}"#;
    let d = tempfile::tempdir().expect("tempdir");
    let p = d.path().join("old.json");
    std::fs::write(&p, j).expect("write");
    let m = voxmix::gmm::model::Model::load(&p).expect("older model loads");
    let info = m.fit.as_ref().expect("fit");
    assert_eq!((info.voxels_used, info.voxels_masked), (None, None));
}
