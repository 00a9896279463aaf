//! GPU feature space and histogram against their f64 CPU twins (docs/features.md).
//! Guards: `glsl/features/features.comp`, `features::gpu`.

use crate::support;

use support::volumes::random_volume;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use voxmix::features::gpu::{compute_features_gpu, FeatureOptions};
use voxmix::features::{compute_features_f64, Histogram2D};
use voxmix::gpu::Format;
use voxmix::volume::{Volume, VoxelData};

fn max_abs_diff(gpu: &[[f32; 2]], cpu: &[[f64; 2]], axis: usize) -> f64 {
    gpu.iter()
        .zip(cpu)
        .map(|(g, c)| (g[axis] as f64 - c[axis]).abs())
        .fold(0.0, f64::max)
}

/// Features (value', gradient') agree with the f64 reference within f32 rounding, also when
/// the volume is cut into many slabs, with anisotropic spacing.
#[test]
fn gpu_features_match_f64_reference_across_slabs() {
    let ctx = support::gpu();
    for (seed, dims, spacing, slab_bytes) in [
        (1u64, [37usize, 29, 23], [1.0, 1.0, 1.0], None),
        (2, [33, 40, 27], [0.7, 1.3, 2.1], Some(8 * 33 * 40 * 5)),
        (3, [16, 9, 31], [1.0, 0.5, 1.0], Some(12 * 16 * 9)), // one layer (+2 halo layers) per slab
        (4, [20, 21, 1], [1.0, 1.0, 1.0], None),              // a single slice: ∂z = 0
    ] {
        let vol = random_volume(dims, spacing, seed);
        let cpu = compute_features_f64(&vol, None, None).expect("cpu features");
        let opts = FeatureOptions {
            bins: Some([64, 48]),
            image: Some(Format::Rg16Unorm),
            keep_features: true,
            max_slab_bytes: slab_bytes,
            workgroups: 7,
            ..Default::default()
        };
        let g = compute_features_gpu(&ctx, &vol, &opts).expect("gpu features");
        let feats = g.read_features(&ctx).expect("readback");
        assert_eq!(feats.len(), vol.len());
        let ev = max_abs_diff(&feats, &cpu.data, 0);
        let eg = max_abs_diff(&feats, &cpu.data, 1);
        let rel_gmax = (g.norm.gmax - cpu.norm.gmax).abs() / cpu.norm.gmax;
        eprintln!("seed {seed}: slabs {} max|Δvalue'| {ev:.2e} max|Δgradient'| {eg:.2e} rel Δgmax {rel_gmax:.2e}", g.slabs);
        if slab_bytes.is_some() {
            assert!(g.slabs > 1, "test meant to exercise several slabs");
        }
        // Stated tolerances: value' is rounded once to f32 (≤ 6e-8); gradient' is computed in f32
        // from f32 differences, ≤ 1e-5 absolute on [0, 1] (the acceptance bound is 1e-4).
        assert!(ev <= 1e-6, "value' differs by {ev}");
        assert!(eg <= 1e-5, "gradient' differs by {eg}");
        assert!(
            rel_gmax <= 1e-5,
            "gmax differs: gpu {} cpu {}",
            g.norm.gmax,
            cpu.norm.gmax
        );

        // The histogram of the GPU's own features, binned in f64, must match the GPU histogram:
        // counts exactly, moments to fixed-point resolution.
        let h = g.histogram.as_ref().expect("histogram");
        let mut href = Histogram2D::new([64, 48]);
        for f in &feats {
            href.add([f[0] as f64, f[1] as f64], 1.0);
        }
        assert_eq!(h.total(), vol.len() as f64);
        let mut worst = 0.0f64;
        for b in 0..h.len() {
            assert_eq!(h.count[b], href.count[b], "bin {b} count");
            if h.count[b] > 0.0 {
                let n = h.count[b];
                // Errors per voxel in units of the bin width (squared for second moments).
                let w = [64.0, 48.0];
                for a in 0..2 {
                    worst = worst.max((h.sum[b][a] - href.sum[b][a]).abs() / n * w[a]);
                }
                let w2 = [w[0] * w[0], w[0] * w[1], w[1] * w[1]];
                for a in 0..3 {
                    worst = worst.max((h.m2[b][a] - href.m2[b][a]).abs() / n * w2[a]);
                }
            }
        }
        eprintln!("seed {seed}: worst per-voxel histogram moment error {worst:.2e}");
        // Stated tolerance: 64·2^-23 ≈ 7.6e-6 bin widths per voxel. The shader forms x·B in f32
        // (one rounding of at most 2^-24·B bin widths where the device does not fuse the fma),
        // i.e. ≤ 2^-25 in feature units, the same size as the f32 rounding of the features
        // themselves; the fixed-point sums add only 2^-31.
        let tol = 64.0 * 2f64.powi(-23);
        assert!(
            worst < tol,
            "histogram moments differ by {worst} bin widths per voxel"
        );
        // Against the f64 features' histogram: same total, bins differ only by voxels that sit
        // within f32 rounding of a bin edge.
        let h64 = cpu.histogram([64, 48]);
        let moved: f64 = (0..h.len())
            .map(|b| (h.count[b] - h64.count[b]).abs())
            .sum::<f64>()
            / 2.0;
        assert!(
            moved <= 0.001 * vol.len() as f64 + 2.0,
            "{moved} voxels changed bins"
        );
    }
    support::assert_clean(&ctx);
}

/// A constant volume is an input error, not NaN features.
#[test]
fn gpu_features_reject_constant_volume() {
    let ctx = support::gpu();
    let vol = Volume {
        dims: [4, 4, 4],
        spacing: [1.0; 3],
        data: VoxelData::U8(vec![7; 64]),
        source: "flat.raw".into(),
    };
    let err = compute_features_gpu(&ctx, &vol, &FeatureOptions::default())
        .err()
        .expect("must fail");
    let msg = err.to_string();
    assert!(
        msg.contains("flat.raw") && msg.contains("constant"),
        "{msg}"
    );
    support::assert_clean(&ctx);
}

/// Many voxels at the same extreme positions (bin edges 0 and 1) are counted exactly.
#[test]
fn gpu_histogram_edges_and_heavy_bins() {
    let ctx = support::gpu();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let dims = [64usize, 64, 32];
    let data: Vec<u8> = (0..dims.iter().product::<usize>())
        .map(|_| if rng.random::<f64>() < 0.77 { 0 } else { 255 })
        .collect();
    let vol = Volume {
        dims,
        spacing: [1.0; 3],
        data: VoxelData::U8(data),
        source: "binary".into(),
    };
    let g = compute_features_gpu(
        &ctx,
        &vol,
        &FeatureOptions {
            bins: Some([256, 256]),
            image: None,
            ..Default::default()
        },
    )
    .expect("gpu");
    let cpu = compute_features_f64(&vol, None, None)
        .expect("cpu")
        .histogram([256, 256]);
    let h = g.histogram.as_ref().expect("hist");
    for b in 0..h.len() {
        assert_eq!(h.count[b], cpu.count[b], "bin {b}");
        if let (Some(m1), Some(m2)) = (h.bin_mean(b), cpu.bin_mean(b)) {
            assert!(
                (m1[0] - m2[0]).abs() < 1e-6 && (m1[1] - m2[1]).abs() < 1e-5,
                "bin {b}: {m1:?} vs {m2:?}"
            );
        }
    }
    drop(g);
    support::assert_clean(&ctx);
}

/// GPU features of a real volume (the shipped CT head, anisotropic spacing 3.2×3.2×1.5)
/// against the f64 reference: stated bounds 1e-5 on value' and 1e-4 on gradient'.
#[test]
fn gpu_features_match_f64_on_real_volume() {
    let ctx = support::gpu();
    let p = &support::headsq();
    let vol =
        voxmix::volume::open(p, &voxmix::volume::OpenOptions::default()).expect("shipped volume");
    let cpu = compute_features_f64(&vol, None, None).expect("cpu");
    let g = compute_features_gpu(
        &ctx,
        &vol,
        &FeatureOptions {
            keep_features: true,
            image: None,
            bins: Some([256, 256]),
            ..Default::default()
        },
    )
    .expect("gpu");
    let f = g.read_features(&ctx).expect("read");
    let ev = max_abs_diff(&f, &cpu.data, 0);
    let eg = max_abs_diff(&f, &cpu.data, 1);
    eprintln!(
        "headsq: max|Δvalue'| {ev:.2e}, max|Δgradient'| {eg:.2e}, gmax gpu {} cpu {}",
        g.norm.gmax, cpu.norm.gmax
    );
    assert!(ev <= 1e-5 && eg <= 1e-4, "value' {ev}, gradient' {eg}");
    let h = g.histogram.as_ref().expect("hist");
    let h64 = cpu.histogram([256, 256]);
    let moved: f64 = (0..h.len())
        .map(|b| (h.count[b] - h64.count[b]).abs())
        .sum::<f64>()
        / 2.0;
    eprintln!(
        "headsq: {moved} of {} voxels in a different bin than the f64 histogram",
        vol.len()
    );
    assert!(moved <= 1e-3 * vol.len() as f64);
    drop(g);
    support::assert_clean(&ctx);
}

/// Merging 2×2 bins of a histogram equals binning the same points at half the resolution.
#[test]
fn histogram_coarsen_is_exact() {
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let mut fine = Histogram2D::new([64, 32]);
    let mut coarse = Histogram2D::new([32, 16]);
    for _ in 0..50_000 {
        let x = [rng.random::<f64>(), rng.random::<f64>().powi(2)];
        let w = rng.random_range(0.5..2.0);
        fine.add(x, w);
        coarse.add(x, w);
    }
    let merged = fine.coarsen().expect("even bins");
    assert!(Histogram2D::new([3, 4]).coarsen().is_none());
    for b in 0..coarse.len() {
        let n = coarse.count[b];
        assert!((merged.count[b] - n).abs() <= 1e-9 * n.max(1.0));
        for a in 0..2 {
            assert!((merged.sum[b][a] - coarse.sum[b][a]).abs() <= 1e-9 * n.max(1.0));
        }
        for a in 0..3 {
            // Second moments in units of (coarse bin width)² per unit weight.
            assert!(
                (merged.m2[b][a] - coarse.m2[b][a]).abs() <= 1e-9 * n.max(1.0),
                "bin {b} m2[{a}]"
            );
        }
    }
}
