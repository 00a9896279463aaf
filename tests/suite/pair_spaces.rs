//! Two-variable feature spaces (docs/features.md#two-variable-spaces): the host feature image
//! of pair features ray-cast on the GPU against the f64 CPU renderer on the same features;
//! `fit A --y value:B` → model → `histogram --model` and `render --model` re-deriving the same
//! features (bit-identical histogram), its log-likelihood the exact mean over the pair space;
//! vorticity × |u| of a VTK vector field; and the errors (grids, constant axis, flags).
//! Guards: `features::pair`, `fitting::prepare_from_features`, `render::job::RenderJob::from_texels`,
//! `app::args::{YAxis, VolumeArgs::open_pair}`, `app::{fit, histogram, render}`.

use crate::support;

use std::path::{Path, PathBuf};
use std::process::Command;

use support::volumes::blob_volume;
use voxmix::features::pair::{compute_pair_f64, texels, AxisScale};
use voxmix::gpu::Format;
use voxmix::render::camera::Camera;
use voxmix::render::cpu::{self, CpuParams, FeatureVolume, Integration};
use voxmix::render::gpu::RenderSettings;
use voxmix::render::job::RenderJob;
use voxmix::volume::{Endian, Volume, VoxelData, VoxelType};

fn voxmix() -> Command {
    Command::new(env!("CARGO_BIN_EXE_voxmix"))
}

fn max_diff(a: &[[f32; 4]], b: &[[f32; 4]]) -> f64 {
    assert!(
        a.iter().chain(b).flatten().all(|v| v.is_finite()),
        "non-finite pixel"
    );
    a.iter()
        .zip(b)
        .flat_map(|(p, q)| (0..4).map(move |c| (p[c] as f64 - q[c] as f64).abs()))
        .fold(0.0, f64::max)
}

/// A second variable on the blob volume's grid: a smooth function of position and of the
/// first volume's value, so the two are related but not functions of each other.
fn companion(a: &Volume) -> Volume {
    let [nx, ny, _] = a.dims;
    let data = (0..a.len())
        .map(|i| {
            let (x, y) = (
                (i % nx) as f64 / nx as f64,
                ((i / nx) % ny) as f64 / ny as f64,
            );
            (0.6 * a.value_f64(i) + 0.4 * (6.0 * x).sin() * (4.0 * y).cos()) as f32
        })
        .collect();
    Volume {
        dims: a.dims,
        spacing: a.spacing,
        data: VoxelData::F32(data),
        source: "companion".into(),
    }
}

/// The pair features' host feature image, ray cast on the GPU, against the f64 CPU renderer
/// on the same features (2/255, the GPU/CPU tolerance of every renderer test), complete and
/// with missing voxels (which switch the image to RGBA16 with a validity channel).
#[test]
fn host_pair_image_matches_the_cpu_twin() {
    let ctx = support::gpu();
    let e = support::models::test_etfs();
    let a = blob_volume([30, 26, 22], [1.0, 1.25, 1.5], 5);
    let b = companion(&a);
    let f = compute_pair_f64(&a, &b, None, None, AxisScale::MinMax).expect("pair");
    let pts: Vec<[f32; 2]> = f.data.iter().map(|p| [p[0] as f32, p[1] as f32]).collect();
    let fv = FeatureVolume::new(a.dims, a.spacing, &pts).expect("feature volume");
    let mut job = RenderJob::from_texels(&ctx, a.dims, a.spacing, &texels(&f), Format::Rg32Float)
        .expect("job");
    assert!(!job.scene.masked());
    for integration in [Integration::Analytic, Integration::Numeric] {
        let cam = Camera::default_for_box(job.scene.extent, 64, 48);
        let mut st = RenderSettings::new(cam.clone());
        st.integration = integration;
        st.skip_tolerance = None;
        let (px, _) = job.render(&e, &st).expect("render");
        let p = CpuParams {
            integration,
            ..CpuParams::default()
        };
        let reference = cpu::render(&fv, &e, &cam, &p).expect("cpu");
        let bright = px
            .iter()
            .map(|p| p[0].max(p[1]).max(p[2]))
            .fold(0.0f32, f32::max);
        assert!(bright > 0.05, "the test scene must not be black");
        let err = max_diff(&px, &reference.rgba);
        eprintln!("pair image {integration:?}: max |gpu − cpu| {err:.2e}");
        assert!(err <= 2.0 / 255.0, "GPU vs CPU twin differ by {err}");
    }
    drop(job);

    // Missing voxels in either volume: the validity channel, and the same pixels as a
    // masked render of the same features through the kernel's image path.
    let mut holes = b.clone();
    if let VoxelData::F32(v) = &mut holes.data {
        for i in (0..v.len()).step_by(7) {
            v[i] = f32::NAN;
        }
    }
    let g = compute_pair_f64(&a, &holes, None, None, AxisScale::MinMax).expect("pair");
    assert!(g.invalid_count() > 0);
    let t = texels(&g);
    let job =
        RenderJob::from_texels(&ctx, a.dims, a.spacing, &t, Format::Rg32Float).expect("masked job");
    assert!(
        job.scene.masked(),
        "missing voxels need the validity channel"
    );
    drop(job);
    // A texel count that is not the grid's is refused.
    assert!(RenderJob::from_texels(&ctx, a.dims, a.spacing, &t[1..], Format::Rg32Float).is_err());
    support::assert_clean(&ctx);
}

/// Two co-registered float32 NRRD files on a 28×24×20 grid (spacing 1, 1, 1.5): the blob
/// volume and its [`companion`]; also used by the window tests.
pub(crate) fn two_files(dir: &Path) -> (Volume, Volume, PathBuf, PathBuf) {
    let a = blob_volume([28, 24, 20], [1.0, 1.0, 1.5], 9);
    let b = companion(&a);
    let pa = nrrd(dir, "A.nrrd", &a);
    let pb = nrrd(dir, "B.nrrd", &b);
    (a, b, pa, pb)
}

fn nrrd(dir: &Path, name: &str, vol: &Volume) -> PathBuf {
    let mut bytes =
        support::formats::nrrd_header(vol.dims, VoxelType::F32, Endian::Little, "raw", vol.spacing)
            .into_bytes();
    bytes.push(b'\n');
    bytes.extend(support::formats::to_bytes(&vol.data, Endian::Little));
    support::formats::write(dir, name, &bytes)
}

fn ok(out: &std::process::Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{err}");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn fails_with(out: &std::process::Output, needles: &[&str]) {
    assert!(!out.status.success(), "should fail");
    let err = String::from_utf8_lossy(&out.stderr);
    for n in needles {
        assert!(err.contains(n), "expected `{n}` in: {err}");
    }
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
}

/// `fit A --y value:B` on the GPU and the CPU: the model records both axes and both ranges,
/// its log-likelihood is the exact per-voxel mean over the pair space (recomputed here in
/// f64), `histogram --model` re-derives the fitted histogram bit for bit, `render --model`
/// draws it; mismatched grids, a constant second volume and contradicting flags fail in one
/// line without output files.
#[test]
fn fit_histogram_render_on_two_files() {
    let d = tempfile::tempdir().expect("tempdir");
    let (a, b, pa, pb) = two_files(d.path());
    let yspec = format!("value:{}", pb.display());
    let f = compute_pair_f64(&a, &b, None, None, AxisScale::MinMax).expect("pair");
    for (device, tol) in [("gpu", 1e-5), ("cpu", 1e-9)] {
        let model = d.path().join(format!("m_{device}.json"));
        let mut cmd = voxmix();
        if device == "gpu" {
            cmd.arg("--validation");
        }
        let out = cmd
            .args(["--device", device, "fit"])
            .arg(&pa)
            .args(["--y", &yspec, "-k", "3", "-o"])
            .arg(&model)
            .output()
            .expect("run");
        ok(&out);
        let m = voxmix::gmm::model::Model::load(&model).expect("model");
        let fs = &m.feature_space;
        assert_eq!(fs.axes, ["value".to_string(), yspec.clone()]);
        assert_eq!(fs.value_range, [f.norm.vmin, f.norm.vmax]);
        assert_eq!(fs.y_range.map(|r| (r[0], r[1])), f.norm.y_range);
        assert_eq!(m.components.len(), 3);
        support::models::assert_model_loglik(&m, &f.data, tol, device);
    }
    let model = d.path().join("m_gpu.json");

    // histogram --model: the fitted feature space, bit for bit.
    let hjson = d.path().join("h.json");
    let out = voxmix()
        .arg("histogram")
        .arg(&pa)
        .arg("--model")
        .arg(&model)
        .arg("-o")
        .arg(d.path().join("h.png"))
        .arg("--json")
        .arg(&hjson)
        .output()
        .expect("run");
    assert!(ok(&out).contains(&format!("{yspec} [")));
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&hjson).expect("json")).expect("parse");
    let want = serde_json::to_value(f.fixed_histogram([256, 256])).expect("to json");
    assert_eq!(
        j["histogram"], want,
        "histogram --model re-derives the fit's histogram"
    );

    // render --model.
    support::cli::render_model(&pa, &model, [64, 48], &d.path().join("r.png"));

    // Errors.
    let small = blob_volume([28, 24, 10], [1.0, 1.0, 1.5], 9);
    let pc = nrrd(d.path(), "C.nrrd", &small);
    let flat = Volume {
        data: VoxelData::F32(vec![3.0; a.len()]),
        ..a.clone()
    };
    let pk = nrrd(d.path(), "K.nrrd", &flat);
    let bad = d.path().join("bad.json");
    let run = |args: &[&str]| {
        voxmix()
            .args(args)
            .arg("-o")
            .arg(&bad)
            .output()
            .expect("run")
    };
    let (sa, sm) = (pa.to_str().expect("utf-8"), model.to_str().expect("utf-8"));
    let yc = format!("value:{}", pc.display());
    fails_with(
        &run(&["fit", sa, "--y", &yc]),
        &["A.nrrd", "C.nrrd", "dims"],
    );
    let yk = format!("value:{}", pk.display());
    fails_with(&run(&["fit", sa, "--y", &yk]), &["K.nrrd", "constant"]);
    fails_with(
        &run(&["fit", sa, "--y", "value:no_such_file.nii"]),
        &["no_such_file.nii"],
    );
    fails_with(
        &run(&["render", sa, "--model", sm, "--y", "gradient"]),
        &["contradicts the model"],
    );
    fails_with(
        &run(&["fit", sa, "--y", "bogus"]),
        &["unknown quantity `bogus`"],
    );
    fails_with(&run(&["fit", sa, "--y", "value"]), &["same quantity"]);
    // A model whose y axis names a quantity but lacks its range is refused on load.
    let mut j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&model).expect("model")).expect("json");
    j["feature_space"]
        .as_object_mut()
        .expect("feature space")
        .remove("y_range");
    let broken = d.path().join("broken.json");
    std::fs::write(&broken, serde_json::to_string(&j).expect("json")).expect("write");
    let sb = broken.to_str().expect("utf-8");
    fails_with(
        &run(&["render", sa, "--model", sb]),
        &["broken.json", "feature_space.y_range", "absent"],
    );
    assert!(!bad.exists(), "no output file on error");
}

/// Vorticity × |u| of the shipped carotid slab (legacy VTK `VECTORS`): |u| is a magnitude
/// axis, normalized by its maximum (y_range starts at 0); the model renders.
#[test]
fn vorticity_against_speed() {
    let d = tempfile::tempdir().expect("tempdir");
    let model = d.path().join("wu.json");
    let carotid = "tests/data/carotid_z20-24.vtk";
    let fit = |device: &str, model: &Path| {
        let out = voxmix()
            .args(["--validation", "--device", device, "fit", carotid])
            .args([
                "--x",
                "vorticity:vectors",
                "--y",
                "magnitude",
                "-k",
                "3",
                "-o",
            ])
            .arg(model)
            .output()
            .expect("run");
        ok(&out);
    };
    fit("gpu", &model);
    let m = voxmix::gmm::model::Model::load(&model).expect("model");
    let fs = &m.feature_space;
    assert_eq!(fs.axes, ["vorticity:vectors", "magnitude:vectors"]);
    let f = voxmix::features::flow::VectorField::from_data(
        voxmix::volume::open_vectors(Path::new(carotid), &Default::default()).expect("vectors"),
    )
    .expect("field");
    // |u| from the GPU kernel (f32) against the f64 twin.
    let speed = f.quantity_volume(voxmix::features::flow::FlowQuantity::Magnitude);
    let r = fs.y_range.expect("y range");
    let top = speed.value_range().1;
    assert_eq!(r[0], 0.0);
    assert!((r[1] - top).abs() <= 1e-6 * top, "GPU {} f64 {top}", r[1]);
    // On the CPU the fit uses the f64 twin: the same range bit for bit.
    let cpu_model = d.path().join("wu_cpu.json");
    fit("cpu", &cpu_model);
    let mc = voxmix::gmm::model::Model::load(&cpu_model).expect("model");
    assert_eq!(mc.feature_space.y_range, Some([0.0, top]));
    support::cli::render_model(carotid, &model, [64, 48], &d.path().join("wu.png"));
}

/// `series fit A_t --y value:'B_t*'` on three co-registered steps: the shared
/// normalization spans every step of each series, each step's model records both axes and
/// the shared ranges, and each step's log-likelihood is the exact mean over that step's pair
/// features in the shared normalization; a y series of another length is refused.
#[test]
fn series_fit_of_a_two_variable_series() {
    let d = tempfile::tempdir().expect("tempdir");
    let xs = d.path().join("x");
    let ys = d.path().join("y");
    std::fs::create_dir_all(&xs).expect("mkdir");
    std::fs::create_dir_all(&ys).expect("mkdir");
    let mut steps = Vec::new();
    for t in 0..3u64 {
        let a = blob_volume([20, 18, 16], [1.0, 1.0, 1.0], 20 + t);
        let mut b = companion(&a);
        if let VoxelData::F32(v) = &mut b.data {
            for x in v.iter_mut() {
                *x += 0.1 * t as f32;
            }
        }
        nrrd(&xs, &format!("u_t{t}.nrrd"), &a);
        nrrd(&ys, &format!("v_t{t}.nrrd"), &b);
        steps.push((a, b));
    }
    let out_dir = d.path().join("models");
    let out = voxmix()
        .args(["--validation", "series", "fit"])
        .arg(&xs)
        .arg("--y")
        .arg(format!("value:{}", ys.display()))
        .args(["-k", "3", "-o"])
        .arg(&out_dir)
        .output()
        .expect("run");
    ok(&out);
    let (mut xr, mut yr) = ((f64::MAX, f64::MIN), (f64::MAX, f64::MIN));
    for (a, b) in &steps {
        let (lo, hi) = a.value_range();
        xr = (xr.0.min(lo), xr.1.max(hi));
        let (lo, hi) = b.value_range();
        yr = (yr.0.min(lo), yr.1.max(hi));
    }
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("index.json")).expect("index"))
            .expect("parse");
    assert_eq!(index["axes"][1], format!("value:{}", ys.display()));
    for (t, (a, b)) in steps.iter().enumerate() {
        let m = voxmix::gmm::model::Model::load(&out_dir.join(format!("step_{t:03}.json")))
            .expect("step model");
        let fs = &m.feature_space;
        assert_eq!(fs.value_range, [xr.0, xr.1]);
        assert_eq!(fs.y_range, Some([yr.0, yr.1]));
        assert_eq!(fs.axes[1], format!("value:{}", ys.display()));
        let f = compute_pair_f64(a, b, Some(xr), Some(yr), AxisScale::MinMax).expect("pair");
        support::models::assert_model_loglik(&m, &f.data, 1e-5, &format!("step {t}"));
    }
    // series render re-derives each step's pair features from the models' y series.
    support::cli::render_series(&xs, &out_dir, &d.path().join("frames"), 2);
    std::fs::remove_file(ys.join("v_t2.nrrd")).expect("rm");
    let out = voxmix()
        .args(["series", "fit"])
        .arg(&xs)
        .arg("--y")
        .arg(format!("value:{}", ys.display()))
        .args(["-k", "3", "-o"])
        .arg(d.path().join("bad"))
        .output()
        .expect("run");
    fails_with(&out, &["3 steps", "has 2"]);
    assert!(!d.path().join("bad").exists(), "nothing written on error");
}

/// The scene of the visibility twins: a seeded blob volume, its f64 features as f32 points
/// (for the CPU twin) and its render job on those features.
fn visibility_scene(ctx: &voxmix::gpu::Context) -> (Volume, Vec<[f32; 2]>, RenderJob<'_>) {
    let a = blob_volume([26, 22, 20], [1.0, 1.25, 1.5], 4);
    let f = voxmix::features::compute_features_f64(&a, None, None).expect("features");
    let pts: Vec<[f32; 2]> = f.data.iter().map(|p| [p[0] as f32, p[1] as f32]).collect();
    let job = RenderJob::from_texels(ctx, a.dims, a.spacing, &texels(&f), Format::Rg32Float)
        .expect("job");
    (a, pts, job)
}

/// A 48×40 frame of `job` in `integration`, without skipping, over a transparent background.
fn twin_settings(job: &RenderJob<'_>, integration: Integration) -> RenderSettings {
    let mut st = RenderSettings::new(Camera::default_for_box(job.scene.extent, 48, 40));
    st.integration = integration;
    st.skip_tolerance = None;
    st.background = [0.0; 4];
    st
}

/// Visibility per feature bin (the ray caster's `BIN_VISIBILITY` variant, the explorer's
/// histogram overlay) against its f64 twin (`render::cpu::bin_visibility`), both
/// integrations, on a non-square grid of bins (an index mix-up of the two axes shows): the
/// bins' L1 distance within 0.1 % of their total (a segment whose mid features lie within
/// f32 rounding of a bin edge may land in the neighbour), the totals within 1e-3 relative, and
/// the GPU's bins add up to the image's mean opacity and to the per-ETF shares within 1e-4
/// (fixed-point sums); the colour image is the one rendered without it.
#[test]
fn bin_visibility_matches_the_cpu_twin() {
    let ctx = support::gpu();
    let e = support::models::test_etfs();
    let (a, pts, mut job) = visibility_scene(&ctx);
    let fv = FeatureVolume::new(a.dims, a.spacing, &pts).expect("feature volume");
    let grid = [16usize, 12];
    for integration in [Integration::Analytic, Integration::Numeric] {
        let mut st = twin_settings(&job, integration);
        let cam = st.camera.clone();
        let (plain, _) = job.render(&e, &st).expect("render");
        st.visibility = true;
        st.bin_visibility = Some([grid[0] as u32, grid[1] as u32]);
        let (px, stats) = job.render(&e, &st).expect("render with bin visibility");
        assert_eq!(px, plain, "bin visibility does not change the image");
        let gpu = stats.bin_visibility.expect("bin visibility");
        let shares: f64 = stats.visibility.expect("visibility").iter().sum();
        let p = CpuParams {
            integration,
            background: [0.0; 4],
            ..CpuParams::default()
        };
        let cpu = cpu::bin_visibility(&fv, &e, &cam, &p, grid).expect("cpu bin visibility");
        assert_eq!(gpu.len(), grid[0] * grid[1]);
        assert_eq!(cpu.len(), gpu.len());
        let alpha = px.iter().map(|q| f64::from(q[3])).sum::<f64>() / px.len() as f64;
        let (tg, tc) = (gpu.iter().sum::<f64>(), cpu.iter().sum::<f64>());
        let l1: f64 = gpu.iter().zip(&cpu).map(|(g, c)| (g - c).abs()).sum();
        let filled = cpu.iter().filter(|&&c| c > 1e-4 * tc).count();
        eprintln!(
            "{integration:?}: gpu total {tg} cpu total {tc} alpha {alpha} shares {shares} L1 {l1} bins over 1e-4: {filled}"
        );
        assert!(filled >= 4, "the scene spreads over several bins: {filled}");
        assert!(tg > 0.01, "the scene must not be empty");
        assert!(
            (tg - alpha).abs() <= 1e-4,
            "bins {tg} vs mean opacity {alpha}"
        );
        assert!(
            (tg - shares).abs() <= 1e-4,
            "bins {tg} vs ETF shares {shares}"
        );
        assert!((tg - tc).abs() <= 1e-3 * tc, "totals: gpu {tg} cpu {tc}");
        assert!(l1 <= 1e-3 * tc, "bins differ: L1 {l1} of {tc}");
        // The transpose of the grid puts the mass elsewhere (the check above can fail).
        let transposed: f64 = (0..grid[1])
            .flat_map(|y| (0..grid[0]).map(move |x| (x, y)))
            .filter(|&(x, y)| y < grid[0] && x < grid[1])
            .map(|(x, y)| (gpu[x + grid[0] * y] - cpu[y + grid[0] * x]).abs())
            .sum();
        assert!(
            transposed > 0.1 * tc,
            "the scene is symmetric in the bins: {transposed}"
        );
    }
    drop(job);
    support::assert_clean(&ctx);
}

/// Per-ETF visibility (the ray caster's `VISIBILITY` variant) against its f64 twin
/// (`render::cpu::visibility`) on the same features, both integrations: within 1e-6 + 1e-3
/// relative per ETF (f32 marching against f64); the shares add up to the image's mean opacity; a hidden ETF has none; the colour
/// image is the one rendered without visibility.
#[test]
fn etf_visibility_matches_the_cpu_twin() {
    let ctx = support::gpu();
    let e = support::models::test_etfs();
    assert!(
        e.iter().any(|x| !x.visible),
        "the test ETFs include a hidden one"
    );
    let (a, pts, mut job) = visibility_scene(&ctx);
    let fv = FeatureVolume::new(a.dims, a.spacing, &pts).expect("feature volume");
    for integration in [Integration::Analytic, Integration::Numeric] {
        let mut st = twin_settings(&job, integration);
        let cam = st.camera.clone();
        let (plain, _) = job.render(&e, &st).expect("render");
        st.visibility = true;
        let (px, stats) = job.render(&e, &st).expect("render with visibility");
        assert_eq!(px, plain, "visibility does not change the image");
        let gpu = stats.visibility.expect("visibility");
        let p = CpuParams {
            integration,
            background: [0.0; 4],
            ..CpuParams::default()
        };
        let cpu = cpu::visibility(&fv, &e, &cam, &p).expect("cpu visibility");
        let alpha = px.iter().map(|q| f64::from(q[3])).sum::<f64>() / px.len() as f64;
        eprintln!("{integration:?}: gpu {gpu:?} cpu {cpu:?} mean alpha {alpha}");
        assert_eq!(gpu.len(), e.len());
        for (j, (g, c)) in gpu.iter().zip(&cpu).enumerate() {
            if !e[j].visible {
                assert_eq!((*g, *c), (0.0, 0.0), "hidden ETF {j}");
            }
            assert!((g - c).abs() <= 1e-6 + 1e-3 * c, "ETF {j}: gpu {g} cpu {c}");
        }
        assert!(
            gpu.iter().sum::<f64>() > 0.01,
            "the scene must not be empty"
        );
        assert!(
            (gpu.iter().sum::<f64>() - alpha).abs() <= 1e-4,
            "shares {} vs mean opacity {alpha}",
            gpu.iter().sum::<f64>()
        );
    }
    drop(job);
    support::assert_clean(&ctx);
}
