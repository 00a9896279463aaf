//! GPU EM pass (`glsl/gmm/estep.comp`) against an f64 evaluation of the same statistics.
//! Guards: `gmm::gpu::GpuEmData::pass` for voxel chunks and histogram groups.

mod common;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use voxmix::features::gpu::{compute_features_gpu, FeatureOptions};
use voxmix::gmm::gpu::{GpuEmData, PassComponent, PassStats};
use voxmix::volume::{Volume, VoxelData};

/// f64 twin of one pass over weighted points with optional within-group covariance.
fn pass_f64(pts: &[([f64; 2], f64, [f64; 3])], comps: &[PassComponent]) -> PassStats {
    let k = comps.len();
    let mut out = PassStats {
        n: vec![0.0; k],
        s: vec![[0.0; 2]; k],
        m: vec![[0.0; 3]; k],
        loglik: 0.0,
    };
    for (x, w, c) in pts {
        let mut l = vec![0.0; k];
        for (j, cp) in comps.iter().enumerate() {
            let [a, b, d] = cp.cov;
            let det = a * d - b * b;
            let p = [d / det, -b / det, a / det];
            let dx = [x[0] - cp.mean[0], x[1] - cp.mean[1]];
            let q = p[0] * dx[0] * dx[0]
                + 2.0 * p[1] * dx[0] * dx[1]
                + p[2] * dx[1] * dx[1]
                + p[0] * c[0]
                + 2.0 * p[1] * c[1]
                + p[2] * c[2];
            l[j] = cp.weight.ln() - (2.0 * std::f64::consts::PI).ln() - 0.5 * det.ln() - 0.5 * q;
        }
        let m = l.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let s: f64 = l.iter().map(|v| (v - m).exp()).sum();
        out.loglik += w * (m + s.ln());
        for j in 0..k {
            let r = w * (l[j] - m).exp() / s;
            let d = [x[0] - comps[j].mean[0], x[1] - comps[j].mean[1]];
            out.n[j] += r;
            out.s[j][0] += r * d[0];
            out.s[j][1] += r * d[1];
            out.m[j][0] += r * (d[0] * d[0] + c[0]);
            out.m[j][1] += r * (d[0] * d[1] + c[1]);
            out.m[j][2] += r * (d[1] * d[1] + c[2]);
        }
    }
    out
}

fn compare(g: &PassStats, c: &PassStats, total: f64, what: &str) {
    // Stated tolerances, relative to the total weight (f32 accumulation, f64 partial sums):
    // counts and first moments 2e-5, second moments 2e-5 of the data scale, loglik 2e-5 nats/voxel.
    let k = g.n.len();
    let mut worst = 0.0f64;
    for j in 0..k {
        worst = worst.max((g.n[j] - c.n[j]).abs() / total);
        for a in 0..2 {
            worst = worst.max((g.s[j][a] - c.s[j][a]).abs() / total);
        }
        for a in 0..3 {
            worst = worst.max((g.m[j][a] - c.m[j][a]).abs() / total);
        }
    }
    let ll = (g.loglik - c.loglik).abs() / total;
    eprintln!("{what}: worst statistic error {worst:.2e} (per unit weight), loglik error {ll:.2e} nats/voxel");
    assert!(worst < 2e-5, "{what}: statistics differ by {worst}");
    assert!(ll < 2e-5, "{what}: loglik differs by {ll}");
}

fn comps(rng: &mut ChaCha8Rng, k: usize) -> Vec<PassComponent> {
    let mut w: Vec<f64> = (0..k).map(|_| rng.random_range(0.1..1.0)).collect();
    let s: f64 = w.iter().sum();
    w.iter_mut().for_each(|x| *x /= s);
    (0..k)
        .map(|j| {
            let sx: f64 = rng.random_range(0.01..0.2);
            let sy: f64 = rng.random_range(0.01..0.2);
            let rho: f64 = rng.random_range(-0.8..0.8);
            PassComponent {
                weight: w[j],
                mean: [rng.random_range(0.1..0.9), rng.random_range(0.0..0.5)],
                cov: [sx * sx, rho * sx * sy, sy * sy],
            }
        })
        .collect()
}

/// Voxel EM statistics over several feature chunks, K = 1, 3, 8, 16.
#[test]
fn gpu_em_pass_matches_f64_on_voxels() {
    let ctx = common::gpu();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let dims = [48usize, 40, 36];
    let data: Vec<f32> = (0..dims.iter().product::<usize>())
        .map(|i| ((i % 97) as f32 * 0.37).sin() * 100.0 + rng.random::<f32>() * 20.0)
        .collect();
    let vol = Volume {
        dims,
        spacing: [1.0, 1.0, 1.5],
        data: VoxelData::F32(data),
        source: "random".into(),
    };
    let f = compute_features_gpu(
        &ctx,
        &vol,
        &FeatureOptions {
            keep_features: true,
            image: None,
            bins: None,
            max_slab_bytes: Some(8 * 48 * 40 * 8),
            ..Default::default()
        },
    )
    .expect("features");
    assert!(f.chunks.len() > 1);
    let feats = f.read_features(&ctx).expect("read");
    let pts: Vec<([f64; 2], f64, [f64; 3])> = feats
        .iter()
        .map(|p| ([p[0] as f64, p[1] as f64], 1.0, [0.0; 3]))
        .collect();
    let mut em = GpuEmData::from_features(&ctx, &f, 97).expect("em data");
    for k in [1usize, 3, 8, 16] {
        let c = comps(&mut rng, k);
        let g = em.pass(&c).expect("pass");
        compare(
            &g,
            &pass_f64(&pts, &c),
            vol.len() as f64,
            &format!("voxels K={k}"),
        );
    }
    assert!(em.pass(&[]).is_err());
    em.destroy();
    f.destroy(&ctx);
    common::assert_clean(&ctx);
}

/// Grouped pass over histogram bins (within-bin covariance correction included).
#[test]
fn gpu_em_pass_matches_f64_on_groups() {
    let ctx = common::gpu();
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let mut h = voxmix::features::Histogram2D::new([32, 32]);
    for _ in 0..20000 {
        let x = [rng.random::<f64>(), rng.random::<f64>().powi(3)];
        h.add(x, rng.random_range(0.5..3.0));
    }
    let mut pts = Vec::new();
    for b in h.occupied() {
        pts.push((
            h.bin_mean(b).expect("occupied"),
            h.count[b],
            h.bin_cov(b).expect("occupied"),
        ));
    }
    let mut em = GpuEmData::from_histogram(&ctx, &h, 16).expect("groups");
    for k in [1usize, 4, 8] {
        let c = comps(&mut rng, k);
        let g = em.pass(&c).expect("pass");
        compare(&g, &pass_f64(&pts, &c), h.total(), &format!("groups K={k}"));
    }
    em.destroy();
    common::assert_clean(&ctx);
}
