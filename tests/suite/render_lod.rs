//! Level-of-detail rendering (docs/image-model.md#level-of-detail): the streaming box filter
//! against a direct block mean, the level choice, the streamed image at factor 1 against the
//! in-core image, factor 2 against the f64 CPU renderer on the block means, and `voxmix
//! render --lod` end to end.
//! Guards: `render::lod`, `render::gpu::GpuScene::from_image`, `app::render`.

use crate::support;

use std::process::Command;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use support::volumes::blob_volume;
use voxmix::features::compute_features_f64;
use voxmix::gpu::Format;
use voxmix::render::camera::Camera;
use voxmix::render::cpu::{self, CpuParams, FeatureVolume, Integration};
use voxmix::render::gpu::{GpuRenderer, RenderSettings};
use voxmix::render::job::RenderJob;
use voxmix::render::lod::{
    build_lod_scene, coarse_dims, lod_factor, pack_texels, BoxFilter, FeatureSite,
};
use voxmix::tf::Etf;
use voxmix::volume::{MemorySource, Volume, VoxelData};

fn etfs() -> Vec<Etf> {
    support::models::test_etfs()
}

/// The blob volume quantized to uint16 (integer types have no missing voxels, so the LOD
/// image is RG16 like the in-core one).
fn u16_blobs(dims: [usize; 3], spacing: [f64; 3]) -> Volume {
    let v = blob_volume(dims, spacing, 3);
    let (lo, hi) = v.value_range();
    let data = (0..v.len())
        .map(|i| ((v.value_f64(i) - lo) / (hi - lo) * 60000.0).round() as u16)
        .collect();
    Volume {
        dims,
        spacing,
        data: VoxelData::U16(data),
        source: "blobs u16".into(),
    }
}

/// Block means by brute force: for each coarse texel, the mean over its block's valid voxels
/// times the valid share, and the share.
fn direct_block_means(
    feats: &[[f32; 2]],
    valid: Option<&[bool]>,
    dims: [usize; 3],
    f: usize,
) -> Vec<[f64; 3]> {
    let c = coarse_dims(dims, f);
    let mut out = Vec::new();
    for cz in 0..c[2] {
        for cy in 0..c[1] {
            for cx in 0..c[0] {
                let (mut s0, mut s1, mut nv, mut n) = (0.0, 0.0, 0.0, 0.0);
                for k in cz * f..((cz + 1) * f).min(dims[2]) {
                    for j in cy * f..((cy + 1) * f).min(dims[1]) {
                        for i in cx * f..((cx + 1) * f).min(dims[0]) {
                            let idx = i + dims[0] * (j + dims[1] * k);
                            n += 1.0;
                            if valid.is_none_or(|v| v[idx]) {
                                s0 += feats[idx][0] as f64;
                                s1 += feats[idx][1] as f64;
                                nv += 1.0;
                            }
                        }
                    }
                }
                out.push([s0 / n, s1 / n, nv / n]);
            }
        }
    }
    out
}

/// Fine layers fed in chunks of 1–4 whole layers give the direct block means (within f32
/// rounding), with and without missing voxels, for factors that do and do not divide the dims.
#[test]
fn box_filter_streams_like_a_direct_block_mean() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for (dims, f) in [
        ([13, 10, 11], 3),
        ([8, 8, 8], 2),
        ([5, 7, 6], 1),
        ([9, 4, 5], 4),
    ] {
        let n = dims[0] * dims[1] * dims[2];
        let feats: Vec<[f32; 2]> = (0..n).map(|_| [rng.random(), rng.random()]).collect();
        let mask: Vec<bool> = (0..n).map(|_| rng.random::<f64>() > 0.3).collect();
        for valid in [None, Some(&mask[..])] {
            let mut bf = BoxFilter::new(dims, f);
            let cd = bf.coarse_dims();
            assert_eq!(cd, coarse_dims(dims, f));
            let mut got: Vec<[f32; 3]> = Vec::new();
            let mut next = 0;
            let layer = dims[0] * dims[1];
            let mut z = 0;
            while z < dims[2] {
                let l = rng.random_range(1..=4).min(dims[2] - z);
                let r = z * layer..(z + l) * layer;
                let mut emit =
                    |cz: usize, t: &[[f32; 3]]| -> Result<(), voxmix::features::FeatureError> {
                        assert_eq!(cz, next, "coarse layers arrive in order");
                        assert_eq!(t.len(), cd[0] * cd[1]);
                        next += 1;
                        got.extend_from_slice(t);
                        Ok(())
                    };
                bf.push(&feats[r.clone()], valid.map(|v| &v[r]), &mut emit)
                    .expect("push");
                z += l;
            }
            assert_eq!(bf.layers_done(), dims[2]);
            assert_eq!(next, cd[2], "every coarse layer emitted once");
            let want = direct_block_means(&feats, valid, dims, f);
            let err = got
                .iter()
                .zip(&want)
                .flat_map(|(g, w)| (0..3).map(move |c| (g[c] as f64 - w[c]).abs()))
                .fold(0.0, f64::max);
            assert!(err < 1e-6, "{dims:?} f {f}: box filter off by {err}");
        }
    }
    // A chunk that is not whole layers is refused, not mis-binned.
    let mut bf = BoxFilter::new([4, 4, 4], 2);
    let mut emit =
        |_: usize, _: &[[f32; 3]]| -> Result<(), voxmix::features::FeatureError> { Ok(()) };
    assert!(bf.push(&[[0.0, 0.0]; 5], None, &mut emit).is_err());
}

/// Unorm16 packing rounds like GLSL's packUnorm: 0 → 0, 1 → 65535, clamped outside.
#[test]
fn texel_packing_rounds_and_clamps() {
    let b = pack_texels(&[[0.0, 1.0, 1.0], [0.5, 2.0, -1.0]], Format::Rg16Unorm).expect("pack");
    let w: Vec<u16> = b
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    assert_eq!(w, vec![0, 65535, 32768, 65535]);
    let b = pack_texels(&[[0.25, 0.5, 0.5]], Format::Rgba16Unorm).expect("pack");
    assert_eq!(b.len(), 8);
    let b = pack_texels(&[[0.25, 0.5, 1.0]], Format::Rg32Float).expect("pack");
    assert_eq!(f32::from_le_bytes([b[4], b[5], b[6], b[7]]), 0.5);
}

/// The level follows the screen, then the budget and the 3D image limit.
#[test]
fn lod_factor_follows_screen_budget_and_limit() {
    let gib = 1u64 << 30;
    // 2048³ on a 1024-pixel screen: 2 by the screen; 1024³·4 B and 683³·4 B exceed 1 GiB.
    assert_eq!(lod_factor([2048; 3], [1024, 768], 4, gib, 4096), 4);
    // Small volumes stay at full resolution.
    assert_eq!(lod_factor([256; 3], [512, 512], 4, gib, 4096), 1);
    // The budget alone: 256³·8 B = 128 MiB into 10 MiB: /2 gives 16 MiB, /3 gives 86³·8 B ≈ 4.9 MiB.
    assert_eq!(lod_factor([256; 3], [2048, 2048], 8, 10 << 20, 4096), 3);
    // The image limit alone: 10000 texels along x on a 4096 limit.
    assert_eq!(
        lod_factor([10000, 10, 10], [20000, 20000], 4, u64::MAX, 4096),
        3
    );
    // Degenerate budget: the coarsest level, never a loop without end.
    assert_eq!(lod_factor([64, 64, 64], [64, 64], 4, 0, 4096), 64);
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

/// `vol` with every 37th voxel missing (NaN): the validity masks of the slabs matter.
fn with_holes(mut vol: Volume) -> Volume {
    if let VoxelData::F32(v) = &mut vol.data {
        for x in v.iter_mut().step_by(37) {
            *x = f32::NAN;
        }
    }
    vol.source = format!("{} with holes", vol.source);
    vol
}

/// Factor 1 streamed through the box filter gives the in-core image (integer volume, RG16
/// both ways; a float volume goes through the RGBA16 image with validity 1), analytic and
/// numeric, and with slabs forced small so that several slabs and their ghost layers feed it;
/// with the fine features computed on the device and on the host (7-layer slabs), also with
/// missing voxels.
#[test]
fn lod_one_equals_the_in_core_render() {
    let ctx = support::gpu();
    let e = etfs();
    for (vol, site) in [
        (
            u16_blobs([40, 36, 30], [1.0, 1.2, 1.5]),
            FeatureSite::Device,
        ),
        (
            blob_volume([40, 36, 30], [1.0, 1.2, 1.5], 3),
            FeatureSite::Device,
        ),
        (
            u16_blobs([40, 36, 30], [1.0, 1.2, 1.5]),
            FeatureSite::Host(Some(7)),
        ),
        (
            blob_volume([40, 36, 30], [1.0, 1.2, 1.5], 3),
            FeatureSite::Host(Some(7)),
        ),
        (
            with_holes(blob_volume([40, 36, 30], [1.0, 1.2, 1.5], 3)),
            FeatureSite::Device,
        ),
        (
            with_holes(blob_volume([40, 36, 30], [1.0, 1.2, 1.5], 3)),
            FeatureSite::Host(Some(7)),
        ),
    ] {
        let norm = compute_features_f64(&vol, None, None)
            .expect("features")
            .norm;
        let mut job = RenderJob::new(
            &ctx,
            &vol,
            Format::Rg16Unorm,
            Some((norm.vmin, norm.vmax, norm.gmax)),
        )
        .expect("in-core job");
        let lod = build_lod_scene(
            &ctx,
            &mut MemorySource(&vol),
            Format::Rg16Unorm,
            norm,
            1,
            site,
            &mut |_, _| {},
        )
        .expect("lod scene");
        assert_eq!(lod.scene.dims, vol.dims);
        assert_eq!(lod.scene.extent, job.scene.extent);
        let float = matches!(vol.data, VoxelData::F32(_));
        assert_eq!(
            lod.scene.masked(),
            float,
            "float sources carry a validity channel"
        );
        let mut lj = RenderJob::from_scene(&ctx, lod.scene);
        for integration in [Integration::Analytic, Integration::Numeric] {
            let mut st = RenderSettings::new(Camera::default_for_box(job.scene.extent, 64, 48));
            st.integration = integration;
            st.skip_tolerance = None;
            let (a, _) = job.render(&e, &st).expect("in-core render");
            let (b, _) = lj.render(&e, &st).expect("lod render");
            let bright = a
                .iter()
                .map(|p| p[0].max(p[1]).max(p[2]))
                .fold(0.0f32, f32::max);
            assert!(bright > 0.05, "the test scene must not be black");
            let err = max_diff(&a, &b);
            eprintln!(
                "{} {site:?} {integration:?}: max |lod1 − in-core| {err:.2e}",
                vol.source
            );
            assert!(err <= 1.0 / 255.0, "factor 1 differs from in core by {err}");
        }
        drop(job);
        drop(lj);
    }
    support::assert_clean(&ctx);
}

/// Factor 2 (dims not divisible by 2: partial blocks at the far faces) against the f64 CPU
/// renderer on the block means of the f64 features at twice the spacing, within the GPU/CPU
/// tolerance of the full-resolution renderer (2/255), with the fine features computed on the
/// device and on the host.
#[test]
fn lod_two_matches_the_cpu_twin_of_block_means() {
    for site in [FeatureSite::Device, FeatureSite::Host(Some(4))] {
        lod_two_at(site);
    }
}

fn lod_two_at(site: FeatureSite) {
    let ctx = support::gpu();
    let e = etfs();
    let vol = u16_blobs([41, 37, 30], [1.0, 1.2, 1.5]);
    let f64f = compute_features_f64(&vol, None, None).expect("features");
    let norm = f64f.norm;
    let fine: Vec<[f32; 2]> = f64f
        .data
        .iter()
        .map(|x| [x[0] as f32, x[1] as f32])
        .collect();
    let want = direct_block_means(&fine, None, vol.dims, 2);
    let coarse: Vec<[f32; 2]> = want.iter().map(|t| [t[0] as f32, t[1] as f32]).collect();
    let cd = coarse_dims(vol.dims, 2);
    let spacing = [2.0, 2.4, 3.0];
    let fv = FeatureVolume::new(cd, spacing, &coarse).expect("coarse feature volume");
    let lod = build_lod_scene(
        &ctx,
        &mut MemorySource(&vol),
        Format::Rg32Float,
        norm,
        2,
        site,
        &mut |_, _| {},
    )
    .expect("lod scene");
    assert_eq!(lod.scene.dims, cd);
    assert_eq!(lod.scene.extent, [42.0, 19.0 * 2.4, 45.0]);
    let mut r = GpuRenderer::new();
    for (integration, step) in [(Integration::Analytic, 0.5), (Integration::Numeric, 0.5)] {
        let cam = Camera::default_for_box(lod.scene.extent, 64, 48);
        let mut st = RenderSettings::new(cam.clone());
        st.step = step;
        st.integration = integration;
        st.skip_tolerance = None;
        let (px, _) = r.render(&ctx, &lod.scene, &e, &st).expect("render");
        let p = CpuParams {
            step,
            integration,
            ..CpuParams::default()
        };
        let reference = cpu::render(&fv, &e, &cam, &p).expect("cpu");
        let err = max_diff(&px, &reference.rgba);
        eprintln!("lod 2 {site:?} {integration:?}: max |gpu − cpu| {err:.2e}");
        assert!(err <= 2.0 / 255.0, "LOD 2 GPU vs CPU twin differ by {err}");
    }
    drop(r);
    drop(lod);
    support::assert_clean(&ctx);
}

fn voxmix() -> Command {
    Command::new(env!("CARGO_BIN_EXE_voxmix"))
}

/// `voxmix render --lod 2` streams the shipped volume, fits on the streamed histogram, says
/// which level it rendered, and writes the image; a bad `--lod` is one line and no file.
#[test]
fn render_lod_end_to_end() {
    let d = tempfile::tempdir().expect("tempdir");
    let png = d.path().join("lod.png");
    let out = voxmix()
        .args([
            "--validation",
            "render",
            support::HEADSQ,
            "-k",
            "3",
            "--lod",
            "2",
            "-o",
        ])
        .arg(&png)
        .output()
        .expect("run");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("level of detail 2"), "{err}");
    let img = image::open(&png).expect("png").to_rgba8();
    assert!(
        img.pixels().any(|p| p[0] > 10 || p[1] > 10 || p[2] > 10),
        "blank image"
    );
    let bad = d.path().join("bad.png");
    let out = voxmix()
        .args(["render", support::HEADSQ, "-k", "2", "--lod", "0", "-o"])
        .arg(&bad)
        .output()
        .expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--lod"), "{err}");
    assert!(!bad.exists(), "no output file on error");
}
