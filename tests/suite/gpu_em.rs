//! GPU EM pass (`glsl/gmm/estep.comp`) against an f64 evaluation of the same statistics.
//! Guards: `gmm::gpu::GpuEmData::pass` for voxel chunks and histogram groups.

use crate::support;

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
    let ctx = support::gpu();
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
    // A component whose weight died (incremental EM) takes no responsibility and the others
    // see exactly the mixture without it; all weights 0 is refused.
    let mut c = comps(&mut rng, 3);
    c[1].weight = 0.0;
    let g = em.pass(&c).expect("pass with a dead component");
    assert_eq!(g.n[1], 0.0, "a weight-0 component took responsibility");
    compare(
        &g,
        &pass_f64(&pts, &c),
        vol.len() as f64,
        "voxels K=3, one dead",
    );
    let alive = [c[0], c[2]];
    let g2 = em.pass(&alive).expect("pass without it");
    assert!((g.loglik - g2.loglik).abs() / (vol.len() as f64) < 2e-6);
    assert!((g.n[0] - g2.n[0]).abs() / vol.len() as f64 <= 1e-6);
    for x in c.iter_mut() {
        x.weight = 0.0;
    }
    assert!(em.pass(&c).is_err());
    assert!(em.pass(&[]).is_err());
    drop(em);
    drop(f);
    support::assert_clean(&ctx);
}

/// Odd voxel counts per chunk: the shader reads voxels in pairs, so the last voxel of every
/// odd-sized chunk takes a separate path that must be counted exactly once.
#[test]
fn gpu_em_pass_handles_odd_chunks() {
    let ctx = support::gpu();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // 37 × 29 voxels per slice (odd), 3 slices per slab, 23 slices: chunks of 3219 voxels and
    // a last one of 2 slices (2146, even).
    let dims = [37usize, 29, 23];
    let data: Vec<f32> = (0..dims.iter().product::<usize>())
        .map(|i| ((i % 89) as f32 * 0.53).cos() * 50.0 + rng.random::<f32>() * 10.0)
        .collect();
    let vol = Volume {
        dims,
        spacing: [1.0; 3],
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
            max_slab_bytes: Some(8 * 37 * 29 * 3),
            ..Default::default()
        },
    )
    .expect("features");
    assert!(f.chunks.iter().any(|c| c.voxels % 2 == 1), "no odd chunk");
    let feats = f.read_features(&ctx).expect("read");
    let pts: Vec<([f64; 2], f64, [f64; 3])> = feats
        .iter()
        .map(|p| ([p[0] as f64, p[1] as f64], 1.0, [0.0; 3]))
        .collect();
    // Few and many workgroups: the odd voxel must not depend on who reads it.
    for wg in [1u32, 7, 300] {
        let mut em = GpuEmData::from_features(&ctx, &f, wg).expect("em data");
        for k in [1usize, 2, 5] {
            let c = comps(&mut rng, k);
            let g = em.pass(&c).expect("pass");
            let want = pass_f64(&pts, &c);
            // An odd voxel counted twice or never shifts n by 1/total ≈ 4e-5, above the bound.
            compare(
                &g,
                &want,
                vol.len() as f64,
                &format!("odd chunks wg={wg} K={k}"),
            );
            let n: f64 = g.n.iter().sum();
            assert!(
                (n - vol.len() as f64).abs() < 0.05,
                "Σ n = {n}, voxels {}",
                vol.len()
            );
        }
    }
    drop(f);
    support::assert_clean(&ctx);
}

/// Grouped pass over histogram bins (within-bin covariance correction included).
#[test]
fn gpu_em_pass_matches_f64_on_groups() {
    let ctx = support::gpu();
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
    drop(em);
    // Arbitrary groups (what grouped EM with atoms hands the GPU): zero-variance atoms beside
    // ordinary groups, and a zero-weight group that must be left out.
    let mut groups: Vec<(f64, [f64; 2], [f64; 3])> = pts.iter().map(|p| (p.1, p.0, p.2)).collect();
    groups.push((500.0, [0.0, 0.0], [0.0; 3]));
    groups.push((50.0, [0.5, 0.25], [0.0; 3]));
    groups.push((0.0, [0.7, 0.7], [1e-3, 0.0, 1e-3]));
    let with: Vec<([f64; 2], f64, [f64; 3])> = groups
        .iter()
        .filter(|g| g.0 > 0.0)
        .map(|g| (g.1, g.0, g.2))
        .collect();
    let total: f64 = with.iter().map(|g| g.1).sum();
    let mut em = GpuEmData::from_groups(&ctx, groups.iter().copied(), 16).expect("groups");
    assert!((em.total_weight() - total).abs() < 1e-9 * total);
    for k in [2usize, 5] {
        let c = comps(&mut rng, k);
        let g = em.pass(&c).expect("pass");
        compare(
            &g,
            &pass_f64(&with, &c),
            total,
            &format!("arbitrary groups K={k}"),
        );
    }
    drop(em);
    assert!(
        GpuEmData::from_groups(&ctx, std::iter::once((0.0, [0.5, 0.5], [0.0; 3])), 16).is_err()
    );
    support::assert_clean(&ctx);
}

/// Full EM on the GPU against the f64 CPU EM from the same start on a real volume (the
/// shipped CT head): parameters after one iteration within 1e-5, and the converged exact
/// log-likelihood per voxel within 1e-5 nats.
#[test]
fn gpu_em_matches_cpu_em_on_real_volume() {
    use voxmix::gmm::{self, EmData, EmParams, GreedyTarget, GroupedData, PointData};
    let ctx = support::gpu();
    let path = &support::headsq();
    let vol = voxmix::volume::open(path, &voxmix::volume::OpenOptions::default())
        .expect("shipped volume");
    let f = compute_features_gpu(
        &ctx,
        &vol,
        &FeatureOptions {
            keep_features: true,
            image: None,
            bins: Some([128, 128]),
            ..Default::default()
        },
    )
    .expect("features");
    let feats = f.read_features(&ctx).expect("read");
    let params = EmParams::new(4)
        .tol(1e-7)
        .max_iter(300)
        .check()
        .expect("params");
    // A common start: greedy grouped EM on the histogram.
    let mut groups =
        GroupedData::from_histogram(f.histogram.as_ref().expect("hist")).expect("groups");
    let start = gmm::greedy_em(
        &mut groups,
        GreedyTarget::K(4),
        &params,
        &mut gmm::no_progress,
    )
    .expect("greedy");
    let init = start.fit.mixture.clone();

    let mut cpu = PointData::new(&feats, None).expect("cpu data");
    let mut gpu = gmm::gpu::GpuEm::new(
        GpuEmData::from_features(&ctx, &f, 256).expect("gpu data"),
        PointData::new(&feats, None).expect("twin"),
    );
    // One E-step: statistics agree.
    let means = init.means();
    let a = cpu.accumulate(&init, &means).expect("cpu pass");
    let b = gpu.accumulate(&init, &means).expect("gpu pass");
    let w = a.weight;
    for j in 0..4 {
        let mc = [
            means[j][0] + a.s[j][0] / a.n[j],
            means[j][1] + a.s[j][1] / a.n[j],
        ];
        let mg = [
            means[j][0] + b.s[j][0] / b.n[j],
            means[j][1] + b.s[j][1] / b.n[j],
        ];
        assert!((a.n[j] - b.n[j]).abs() / w < 1e-5, "n_{j}");
        assert!(
            (mc[0] - mg[0]).abs() < 1e-5 && (mc[1] - mg[1]).abs() < 1e-5,
            "mean {j}: {mc:?} vs {mg:?}"
        );
        for c in 0..3 {
            let (vc, vg) = (a.m[j][c] / a.n[j], b.m[j][c] / b.n[j]);
            assert!(
                (vc - vg).abs() < 1e-5 * vc.abs().max(1e-3),
                "second moment {j}/{c}: {vc} vs {vg}"
            );
        }
    }
    let rc = gmm::em(&mut cpu, init.clone(), &params, &mut gmm::no_progress).expect("cpu em");
    let rg = gmm::em(&mut gpu, init, &params, &mut gmm::no_progress).expect("gpu em");
    let lc = gmm::exact_loglik_per_voxel(&feats, &rc.mixture).expect("ll");
    let lg = gmm::exact_loglik_per_voxel(&feats, &rg.mixture).expect("ll");
    eprintln!(
        "headsq k=4: CPU {} iterations ll {lc:.7}, GPU {} iterations ll {lg:.7}, |Δ| {:.2e} nats/voxel, GPU passes {} ({:.1} ms GPU)",
        rc.iterations,
        rg.iterations,
        (lc - lg).abs(),
        gpu.gpu.passes,
        gpu.gpu.timings.total_ms()
    );
    assert_eq!(rg.decrease_warnings, 0, "GPU EM log-likelihood decreased");
    assert!(
        (lc - lg).abs() < 1e-5,
        "converged log-likelihoods differ by {}",
        (lc - lg).abs()
    );
    drop(gpu);
    drop(f);
    support::assert_clean(&ctx);
}

/// A stiff case: nearly singular covariances (ρ up to 0.99995, condition number ~10⁵) on
/// points spread along the diagonal with a heavy atom at the origin far out in the tail,
/// as two co-registered scans with a zero background give. The whitened quadratic form
/// keeps the pass within the stated tolerances of its f64 twin; the expanded form
/// (Σ⁻¹ entries ~10⁴ times offsets ~0.3, cancelling) misses the log-likelihood tolerance
/// from ρ = 0.9999 on.
#[test]
fn gpu_em_pass_is_accurate_for_nearly_singular_covariances() {
    let ctx = support::gpu();
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let n = 60_000usize;
    let pts: Vec<[f32; 2]> = (0..n)
        .map(|i| {
            if i % 5 < 3 {
                [0.0, 0.0]
            } else {
                let t: f32 = rng.random_range(0.05..0.8);
                [t, t + 0.004 * (rng.random::<f32>() - 0.5) + 0.01]
            }
        })
        .collect();
    let norm = voxmix::features::Normalization {
        vmin: 0.0,
        vmax: 1.0,
        gmax: 0.0,
        y_range: Some((0.0, 1.0)),
    };
    let g = voxmix::features::gpu::GpuFeatures::from_points_on(
        &ctx,
        ([n, 1, 1], [1.0; 3], "stiff"),
        norm,
        &pts,
    )
    .expect("upload");
    let host: Vec<([f64; 2], f64, [f64; 3])> = pts
        .iter()
        .map(|p| ([p[0] as f64, p[1] as f64], 1.0, [0.0; 3]))
        .collect();
    let mut em = GpuEmData::from_features(&ctx, &g, 64).expect("em data");
    for rho in [0.999, 0.9999, 0.99995] {
        let (sx, sy) = (0.2f64, 0.2f64);
        let c = vec![
            PassComponent {
                weight: 0.4,
                mean: [0.42, 0.43],
                cov: [sx * sx, rho * sx * sy, sy * sy],
            },
            PassComponent {
                weight: 0.6,
                mean: [1e-6, 1e-6],
                cov: [1e-7, 0.0, 1e-7],
            },
        ];
        let p = em.pass(&c).expect("pass");
        compare(
            &p,
            &pass_f64(&host, &c),
            n as f64,
            &format!("stiff ρ = {rho}"),
        );
    }
    drop(em);
    drop(g);
    support::assert_clean(&ctx);
}
