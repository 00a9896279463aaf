//! Distributed runs without MPI: the collectives and binary swap on threads (`ThreadComm`),
//! the layer split, the reduced streamed passes and the distributed fit against one process,
//! and sort-last slab rendering against the whole frame (GPU and the f64 CPU twin).
//! Guards: `dist`, `features::stream::Reduce`, `render::gpu::SlabDomain`,
//! `render::cpu::CpuSlab`, `glsl/render/raycast.comp`'s slab range.

use std::ops::ControlFlow;

use crate::support;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use voxmix::dist::composite::{binary_swap, composite_in_order, over, Pixel};
use voxmix::dist::render::{image_layers, slab_domain, slab_job};
use voxmix::dist::{self, all_gather, all_reduce_f64, all_reduce_u64, broadcast, own_layers};
use voxmix::dist::{Comm, CommError, CommReduce, ThreadComm};
use voxmix::features::compute_features_f64;
use voxmix::features::stream::{stream_histogram, stream_histogram_reduced, StreamOptions};
use voxmix::fitting::{self, FitSpec, Method};
use voxmix::gmm::{EmParams, GreedyTarget};
use voxmix::gpu::Format;
use voxmix::render::camera::{Camera, Projection};
use voxmix::render::cpu::{self, CpuParams, CpuSlab, FeatureVolume, Integration};
use voxmix::render::gpu::RenderSettings;
use voxmix::render::job::RenderJob;
use voxmix::volume::MemorySource;

#[test]
fn collectives_on_threads_match_their_definition_for_1_to_7_processes() {
    for n in 1..=7usize {
        let out = ThreadComm::run(n, |c| {
            let r = c.rank();
            let b =
                broadcast(c, 0, if r == 0 { b"hello".to_vec() } else { vec![] }).expect("succeeds");
            let b2 = broadcast(c, n - 1, if r == n - 1 { vec![7u8; 3] } else { vec![] })
                .expect("succeeds");
            let mut u = [r as u64, u64::MAX];
            all_reduce_u64(c, &mut u).expect("succeeds");
            let mut f = [r as f64, -(r as f64)];
            all_reduce_f64(c, &mut f, f64::max).expect("succeeds");
            let mut s = [0.1 * r as f64];
            all_reduce_f64(c, &mut s, |a, b| a + b).expect("succeeds");
            let g = all_gather(c, vec![r as u8; r]).expect("succeeds");
            (b, b2, u, f, s[0], g)
        });
        let want_sum: u64 = (0..n as u64).sum();
        for (r, (b, b2, u, f, s, g)) in out.iter().enumerate() {
            assert_eq!(b, b"hello", "broadcast from 0, n {n} rank {r}");
            assert_eq!(b2, &vec![7u8; 3], "broadcast from {} (n {n})", n - 1);
            assert_eq!(u[0], want_sum);
            assert_eq!(u[1], (n as u64).wrapping_mul(u64::MAX), "wrapping sums");
            assert_eq!(f[0], (n - 1) as f64);
            assert_eq!(f[1], 0.0);
            // Every process gets the same bits (one reduction, then a broadcast).
            assert_eq!(s.to_bits(), out[0].4.to_bits());
            assert!((s - 0.1 * want_sum as f64).abs() < 1e-12);
            assert_eq!(g.len(), n);
            for (q, block) in g.iter().enumerate() {
                assert_eq!(block, &vec![q as u8; q], "gather order");
            }
        }
    }
}

#[test]
fn layer_split_covers_the_volume_in_balanced_brick_aligned_slabs() {
    for nz in [1usize, 5, 8, 31, 93, 256, 1000] {
        for n in 1..=9usize {
            if nz < n {
                let e = own_layers(nz, n, 0).expect_err("an error").to_string();
                assert!(e.contains("cannot be split"), "{e}");
                continue;
            }
            let parts: Vec<_> = (0..n)
                .map(|r| own_layers(nz, n, r).expect("succeeds"))
                .collect();
            assert_eq!(parts[0].0, 0);
            assert_eq!(parts[n - 1].1, nz);
            for w in parts.windows(2) {
                assert_eq!(w[0].1, w[1].0, "contiguous");
            }
            let sizes: Vec<usize> = parts.iter().map(|p| p.1 - p.0).collect();
            assert!(sizes.iter().all(|&s| s >= 1), "{nz} over {n}: {sizes:?}");
            let q = voxmix::features::stream::SPLIT_LAYERS;
            if nz >= q * n {
                assert!(parts.iter().all(|p| p.0 % q == 0), "{parts:?}");
                let (lo, hi) = (
                    sizes.iter().min().expect("succeeds"),
                    sizes.iter().max().expect("succeeds"),
                );
                assert!(hi - lo <= q, "balanced within one brick: {sizes:?}");
            }
        }
    }
    assert_eq!(
        voxmix::features::stream::SPLIT_LAYERS,
        voxmix::render::gpu::BRICK as usize
    );
}

fn random_image(n: usize, seed: u64) -> Vec<Pixel> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let a: f32 = rng.random::<f32>() * 0.9;
            [
                a * rng.random::<f32>(),
                a * rng.random::<f32>(),
                a * rng.random::<f32>(),
                a,
            ]
        })
        .collect()
}

#[test]
fn binary_swap_equals_compositing_in_visibility_order_for_1_to_7_processes() {
    let npx = 37 * 11; // odd, so halves are uneven
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let order: Vec<bool> = (0..npx).map(|_| rng.random::<bool>()).collect();
    for n in 1..=7usize {
        let parts: Vec<Vec<Pixel>> = (0..n).map(|r| random_image(npx, 100 + r as u64)).collect();
        let want = composite_in_order(&parts, &order);
        let got = ThreadComm::run(n, |c| {
            binary_swap(c, parts[c.rank()].clone(), &order).expect("succeeds")
        });
        assert!(
            got.iter().skip(1).all(Option::is_none),
            "only rank 0 gets the image"
        );
        let img = got[0].as_ref().expect("rank 0");
        let err = img
            .iter()
            .zip(&want)
            .flat_map(|(a, b)| (0..4).map(move |k| (a[k] - b[k]).abs()))
            .fold(0.0f32, f32::max);
        assert!(err < 1e-6, "{n} processes: max error {err}");
        // The order matters: reversing it changes the image.
        if n > 1 {
            let flipped: Vec<bool> = order.iter().map(|b| !b).collect();
            let other = composite_in_order(&parts, &flipped);
            assert!(other
                .iter()
                .zip(&want)
                .any(|(a, b)| (a[0] - b[0]).abs() > 1e-3));
        }
    }
    // "over" is associative: a check of the operator itself.
    let [a, b, c] = [
        [0.1, 0.2, 0.0, 0.3],
        [0.3, 0.0, 0.1, 0.5],
        [0.2, 0.2, 0.2, 0.9],
    ];
    let (l, r) = (over(over(a, b), c), over(a, over(b, c)));
    assert!((0..4).all(|k| (l[k] - r[k]).abs() < 1e-7));
}

#[test]
fn reduced_streamed_histogram_and_atoms_equal_one_process_bit_for_bit_on_the_cpu() {
    let vol = support::volumes::atom_volume([25, 20, 17], 2);
    let o = StreamOptions {
        bins: [32, 24],
        slab_layers: Some(2),
        ..Default::default()
    };
    let one = stream_histogram(None, &mut MemorySource(&vol), &o).expect("succeeds");
    assert!(!one.atoms.is_empty(), "the test volume has atoms");
    for n in [2usize, 3, 5] {
        let parts = ThreadComm::run(n, |c| {
            stream_histogram_reduced(None, &mut MemorySource(&vol), &o, &CommReduce { comm: c })
                .expect("succeeds")
        });
        for (r, p) in parts.iter().enumerate() {
            assert_eq!(p.norm, one.norm, "{n} processes, rank {r}");
            assert_eq!(p.voxels, one.voxels);
            assert_eq!(p.hist, one.hist, "histogram, {n} processes, rank {r}");
            // The atom summary runs over the whole volume's vectors in order, its state
            // handed from process to process: the same atoms, bit for bit.
            assert_eq!(p.atoms.len(), one.atoms.len(), "atoms, {n} processes");
            for (a, b) in p.atoms.iter().zip(&one.atoms) {
                assert_eq!((a.at, a.count), (b.at, b.count), "{n} processes");
            }
            assert_eq!(p.atoms, parts[0].atoms, "every rank the same atoms");
        }
    }
}

#[test]
fn fixed_point_histogram_agrees_with_the_f64_moments() {
    let vol = support::volumes::atom_volume([24, 20, 41], 1);
    let f = compute_features_f64(&vol, None, None).expect("succeeds");
    let o = StreamOptions {
        bins: [32, 32],
        atoms: false,
        ..Default::default()
    };
    let h = stream_histogram(None, &mut MemorySource(&vol), &o)
        .expect("succeeds")
        .hist;
    let r = support::models::histogram(&f.data, 32);
    assert_eq!(h.count, r.count);
    for b in h.occupied() {
        for a in 0..2 {
            let tol = 1e-9 * r.count[b] / 32.0;
            assert!((h.sum[b][a] - r.sum[b][a]).abs() <= tol, "bin {b} sum");
        }
        for a in 0..3 {
            let tol = 1e-9 * r.count[b] / (32.0 * 32.0);
            assert!((h.m2[b][a] - r.m2[b][a]).abs() <= tol, "bin {b} m2");
        }
    }
}

fn spec(k: usize) -> FitSpec {
    FitSpec {
        method: Method::Histogram,
        target: GreedyTarget::K(k),
        params: EmParams::new(k).seed(3).check().expect("params"),
        add_to: None,
        workgroups: 64,
        coarse_to_fine: false,
    }
}

#[test]
fn distributed_fit_on_threads_writes_the_one_process_model() {
    let vol = support::volumes::random_volume([20, 18, 40], [1.0, 1.2, 0.8], 4);
    let o = StreamOptions {
        bins: [64, 64],
        slab_layers: Some(4),
        ..Default::default()
    };
    let axes = ["value", "gradient_magnitude"];
    let mut src = MemorySource(&vol);
    let st = fitting::prepare_streamed(None, &mut src, &o).expect("succeeds");
    let one = fitting::fit_streamed(None, &st, &mut src, &o, &spec(3), axes, &mut |_| {
        ControlFlow::Continue(())
    })
    .expect("succeeds");
    for n in [2usize, 3] {
        let outs = ThreadComm::run(n, |c| {
            dist::fit::fit(
                c,
                None,
                &mut MemorySource(&vol),
                &o,
                &spec(3),
                axes,
                &mut |_| ControlFlow::Continue(()),
            )
            .expect("succeeds")
            .map(|(out, _)| out)
        });
        assert!(outs.iter().skip(1).all(Option::is_none));
        let got = outs[0].as_ref().expect("rank 0 fits");
        let (a, b) = (&one.model, &got.model);
        assert_eq!(a.components.len(), b.components.len());
        for (x, y) in a.components.iter().zip(&b.components) {
            assert_eq!(x.weight, y.weight, "{n} processes: weights");
            assert_eq!(x.mean, y.mean, "{n} processes: means");
            assert_eq!(x.covariance, y.covariance, "{n} processes: covariances");
        }
        let rel = (one.exact_loglik - got.exact_loglik).abs() / one.exact_loglik.abs();
        assert!(
            rel <= 1e-12,
            "{n} processes: log-likelihood {} vs {}",
            got.exact_loglik,
            one.exact_loglik
        );
    }
}

#[test]
fn mixture_messages_round_trip_exactly() {
    let m = support::models::truth4();
    let back = dist::fit::decode_mixture(&dist::fit::encode_mixture(Some(&m)))
        .expect("succeeds")
        .expect("succeeds");
    assert_eq!(back.weights, m.weights);
    for (a, b) in back.comps.iter().zip(&m.comps) {
        assert_eq!((a.mean, a.cov), (b.mean, b.cov));
    }
    assert!(dist::fit::decode_mixture(&[]).expect("succeeds").is_none());
    assert!(dist::fit::decode_mixture(&[0u8; 24]).is_err());
}

fn cameras(extent: [f64; 3]) -> Vec<(&'static str, Camera)> {
    let c = extent.map(|e| e / 2.0);
    let mk = |p: [f64; 3], f: [f64; 3], up: [f64; 3], angle: f64| Camera {
        projection: Projection::Perspective,
        position: p,
        focal_point: f,
        view_up: up,
        view_angle_deg: angle,
        parallel_scale: None,
        width: 48,
        height: 40,
    };
    let mut ortho = mk([c[0], -3.0 * extent[1], c[2]], c, [0.0, 0.0, 1.0], 30.0);
    ortho.projection = Projection::Orthographic;
    ortho.parallel_scale = Some(0.7 * extent[2].max(extent[0]));
    vec![
        (
            "along z",
            mk([c[0], c[1], -3.0 * extent[2]], c, [0.0, 1.0, 0.0], 30.0),
        ),
        (
            "against z",
            mk(
                [c[0] + 1.0, c[1], 4.0 * extent[2]],
                c,
                [0.0, 1.0, 0.0],
                30.0,
            ),
        ),
        (
            "oblique",
            mk(
                [2.5 * extent[0], -1.5 * extent[1], 2.0 * extent[2]],
                c,
                [0.0, 0.0, 1.0],
                35.0,
            ),
        ),
        (
            "inside",
            mk(
                [0.45 * extent[0], 0.4 * extent[1], 0.5 * extent[2]],
                [extent[0], extent[1], 0.1],
                [0.0, 0.0, 1.0],
                80.0,
            ),
        ),
        ("orthographic across z", ortho),
    ]
}

/// Only rank and size: what `slab_job` reads of a communicator.
struct Place(usize, usize);

impl Comm for Place {
    fn rank(&self) -> usize {
        self.0
    }
    fn size(&self) -> usize {
        self.1
    }
    fn send(&self, _: usize, _: u16, _: &[u8]) -> Result<(), CommError> {
        Err(CommError("no messages".into()))
    }
    fn recv(&self, _: usize, _: u16) -> Result<Vec<u8>, CommError> {
        Err(CommError("no messages".into()))
    }
    fn exchange(&self, _: usize, _: u16, _: &[u8]) -> Result<Vec<u8>, CommError> {
        Err(CommError("no messages".into()))
    }
    fn bytes_sent(&self) -> u64 {
        0
    }
}

fn max_diff(a: &[[f32; 4]], b: &[[f32; 4]]) -> f32 {
    assert!(
        a.iter().flatten().all(|v| v.is_finite()),
        "non-finite pixel"
    );
    a.iter()
        .zip(b)
        .flat_map(|(p, q)| (0..4).map(move |k| (p[k] - q[k]).abs()))
        .fold(0.0, f32::max)
}

#[test]
fn gpu_slab_images_composite_to_the_whole_frame_within_one_level() {
    let ctx = support::gpu();
    let vol = support::volumes::blob_volume([30, 26, 53], [1.0, 1.1, 0.9], 2);
    let extent = [30.0, 28.6, 47.7];
    let f = compute_features_f64(&vol, None, None).expect("succeeds");
    let norm = f.norm;
    let etfs = support::models::test_etfs();
    let mut whole = RenderJob::new(
        &ctx,
        &vol,
        Format::Rg16Unorm,
        Some((norm.vmin, norm.vmax, norm.gmax)),
    )
    .expect("succeeds");
    let mut checked = 0;
    for n in [2usize, 3, 4] {
        let mut slabs: Vec<_> = (0..n)
            .map(|r| {
                slab_job(
                    &Place(r, n),
                    &ctx,
                    &mut MemorySource(&vol),
                    Format::Rg16Unorm,
                    norm,
                )
                .expect("succeeds")
            })
            .collect();
        for (name, cam) in cameras(extent) {
            for (integration, shading) in
                [(Integration::Analytic, false), (Integration::Numeric, true)]
            {
                let mut s = RenderSettings::new(cam.clone());
                s.integration = integration;
                s.shading = shading;
                s.background = [0.1, 0.2, 0.3, 1.0];
                let (want, _) = whole.render(&etfs, &s).expect("succeeds");
                let mut part = s.clone();
                part.background = [0.0; 4];
                let parts: Vec<Vec<Pixel>> = slabs
                    .iter_mut()
                    .map(|sl| {
                        part.domain = Some(sl.domain);
                        sl.job.render(&etfs, &part).expect("succeeds").0
                    })
                    .collect();
                let order: Vec<bool> = (0..cam.height)
                    .flat_map(|v| (0..cam.width).map(move |u| (u, v)))
                    .map(|(u, v)| cam.ray(u, v).direction[2] >= 0.0)
                    .collect();
                let mut got = composite_in_order(&parts, &order);
                dist::composite::apply_background(&mut got, s.background);
                let e = max_diff(&got, &want);
                assert!(
                    e <= 1.0 / 255.0,
                    "{n} slabs, {name}, {integration:?}: max error {e}"
                );
                // Each slab draws something of the oblique view: the split is exercised.
                if name == "oblique" {
                    assert!(
                        parts.iter().all(|p| p.iter().any(|q| q[3] > 1e-3)),
                        "{n} slabs: an empty slab image"
                    );
                }
                checked += 1;
            }
        }
        drop(slabs);
    }
    assert_eq!(checked, 3 * 5 * 2);
    drop(whole);
    support::assert_clean(&ctx);
}

#[test]
fn cpu_twin_slabs_composite_to_the_whole_frame() {
    let vol = support::volumes::blob_volume([20, 18, 37], [1.0, 1.0, 1.3], 6);
    let f = compute_features_f64(&vol, None, None).expect("succeeds");
    let feats: Vec<[f32; 2]> = f.data.iter().map(|x| [x[0] as f32, x[1] as f32]).collect();
    let whole = FeatureVolume::new(vol.dims, vol.spacing, &feats).expect("succeeds");
    let etfs = support::models::test_etfs();
    let layer = vol.dims[0] * vol.dims[1];
    let extent = [20.0, 18.0, 37.0 * 1.3];
    for n in [2usize, 3] {
        for (name, cam) in cameras(extent) {
            for integration in [Integration::Analytic, Integration::Numeric] {
                let p = CpuParams {
                    integration,
                    ..Default::default()
                };
                let want = cpu::render(&whole, &etfs, &cam, &p).expect("succeeds");
                let transparent = CpuParams {
                    background: [0.0; 4],
                    ..p
                };
                let parts: Vec<Vec<Pixel>> = (0..n)
                    .map(|r| {
                        let own = own_layers(vol.dims[2], n, r).expect("succeeds");
                        let (g0, g1) = image_layers(own.0, own.1, vol.dims[2]);
                        let sub = FeatureVolume::new(
                            [vol.dims[0], vol.dims[1], g1 - g0],
                            vol.spacing,
                            &feats[g0 * layer..g1 * layer],
                        )
                        .expect("succeeds");
                        let d = slab_domain(vol.dims, vol.spacing, own, g0);
                        let slab = CpuSlab {
                            box_extent: d.box_extent,
                            image_z0: d.image_z0,
                            own: d.own,
                        };
                        cpu::render_slab(&sub, &etfs, &cam, &transparent, &slab)
                            .expect("succeeds")
                            .rgba
                    })
                    .collect();
                let order: Vec<bool> = (0..cam.height)
                    .flat_map(|v| (0..cam.width).map(move |u| (u, v)))
                    .map(|(u, v)| cam.ray(u, v).direction[2] >= 0.0)
                    .collect();
                let mut got = composite_in_order(&parts, &order);
                dist::composite::apply_background(&mut got, p.background);
                // The same segments in the same order; only early termination (T < 1e-3)
                // and f32 compositing differ.
                let e = max_diff(&got, &want.rgba);
                assert!(
                    e <= 1.1e-3,
                    "{n} slabs, {name}, {integration:?}: max error {e}"
                );
            }
        }
    }
}

#[test]
fn a_volume_thinner_than_the_process_count_is_refused_with_the_file_named() {
    let out = ThreadComm::run(3, |c| {
        dist::check_split(c, "thin.nrrd", 2).map_err(|e| e.to_string())
    });
    for r in out {
        let e = r.expect_err("an error");
        assert!(e.contains("thin.nrrd") && e.contains("at most 2"), "{e}");
    }
}

#[test]
fn atom_summary_handed_over_between_parts_equals_one_pass_on_large_sampled_inputs() {
    use voxmix::features::histogram::{AtomStream, ATOM_SAMPLE_MIN};
    // Large enough for sampling (stride 7) and 8 chunks; flat runs and noise.
    let n = ATOM_SAMPLE_MIN + 1_234_567;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let pts: Vec<[f32; 2]> = (0..n)
        .map(|i| match (i / 5000) % 4 {
            0 => [0.0, 0.0],
            1 => [0.5, 0.0],
            _ => [rng.random::<f32>(), rng.random::<f32>() * 0.3],
        })
        .collect();
    let bins = [32, 32];
    let finish = |mut a: AtomStream| {
        let mut c = a.candidates().to_vec();
        c.sort_unstable();
        a.count(&pts);
        (c, a.finish(1000.0))
    };
    let mut one = AtomStream::new(n as u64, bins);
    one.summarize(&pts);
    one.end_summary();
    let (want_c, want) = finish(one);
    assert!(!want.is_empty(), "the input has atoms");
    for cuts in [
        vec![0, n],
        vec![0, 777_777, 3_000_001, n],
        vec![0, 1, n / 2, n - 1, n],
    ] {
        let mut state: Option<Vec<u8>> = None;
        let mut last = None;
        for w in cuts.windows(2) {
            let (a, b) = (w[0], w[1]);
            let mut part = AtomStream::new(n as u64, bins);
            if let Some(s) = &state {
                part.load_state(s).expect("state");
            }
            let sampled: Vec<[f32; 2]> = (a..b)
                .filter(|&i| part.is_sampled(i as u64))
                .map(|i| pts[i])
                .collect();
            part.summarize_sampled(a as u64, (b - a) as u64, &sampled);
            state = Some(part.state());
            last = Some(part);
        }
        let mut part = last.expect("parts");
        part.end_summary();
        let (got_c, got) = finish(part);
        assert_eq!(got_c, want_c, "candidates, cuts {cuts:?}");
        assert_eq!(got, want, "atoms, cuts {cuts:?}");
    }
}

#[test]
fn distributed_voxel_em_on_threads_equals_one_process_to_rounding() {
    let vol = support::volumes::random_volume([22, 20, 36], [1.0, 1.0, 1.2], 8);
    let spec = FitSpec {
        method: Method::Voxels,
        ..spec(3)
    };
    let axes = ["value", "gradient_magnitude"];
    let prep = fitting::prepare(None, &vol, &fitting::PrepareOptions::default()).expect("prepare");
    let one = fitting::fit(&prep, &spec, axes, &mut |_| ControlFlow::Continue(())).expect("fit");
    let o = StreamOptions {
        slab_layers: Some(5),
        ..Default::default()
    };
    for n in [2usize, 3] {
        let outs = ThreadComm::run(n, |c| {
            dist::fit::fit_voxels(
                c,
                None,
                &mut MemorySource(&vol),
                &o,
                &spec,
                axes,
                &mut |_| ControlFlow::Continue(()),
            )
            .expect("distributed voxel EM")
            .map(|(out, _)| out)
        });
        let got = outs[0].as_ref().expect("rank 0");
        assert_eq!(
            got.greedy.fit.total_iterations, one.greedy.fit.total_iterations,
            "{n} processes: the same EM path"
        );
        let (a, b) = (&one.model, &got.model);
        assert_eq!(a.components.len(), b.components.len());
        let rel = |x: f64, y: f64| (x - y).abs() / x.abs().max(1e-300);
        for (x, y) in a.components.iter().zip(&b.components) {
            let mut worst = rel(x.weight, y.weight);
            for d in 0..2 {
                worst = worst.max(rel(x.mean[d], y.mean[d]));
                for e in 0..2 {
                    worst = worst.max(rel(x.covariance[d][e], y.covariance[d][e]));
                }
            }
            assert!(
                worst <= 1e-12,
                "{n} processes: parameters differ by {worst:e}"
            );
        }
        assert!(rel(one.exact_loglik, got.exact_loglik) <= 1e-12);
    }
}
