//! Streamed fits against the in-core path (docs/formats.md#streaming): normalization,
//! histogram (counts exact, moments ≤ 1e-9 relative), atoms and the exact log-likelihood
//! (≤ 1e-9 relative), with slabs forced small so that several slabs and their ghost layers
//! are exercised, on the CPU and on the GPU; streamed voxel EM against in-core voxel EM; the
//! slab sources (memory map, gzip stream) against a full load.
//! Guards: `features::stream`, `volume::slab`, `fitting::stream_loglik`,
//! `gmm::gpu::GpuEmData::{from_host_points, external}`.

use crate::support;

use support::formats::{gzip, nrrd_header, to_bytes, write};
use support::models::{assert_same_mixture, truth4};
use support::volumes::random_volume;

use voxmix::features::gpu::{compute_features_gpu, FeatureOptions};
use voxmix::features::stream::{stream_histogram, StreamOptions, ATOM_MIN_SHARE};
use voxmix::features::{compute_features_f64, find_atoms, Histogram2D};
use voxmix::fitting::stream_loglik;
use voxmix::gmm::gpu::{GpuEmData, PassComponent};
use voxmix::gmm::{exact_loglik_per_voxel, Mixture};
use voxmix::volume::{self, open_slabs, Endian, MemorySource, OpenOptions, SlabSource, VoxelData};

fn rel(a: f64, b: f64) -> f64 {
    if a == b {
        0.0
    } else {
        (a - b).abs() / a.abs().max(b.abs())
    }
}

/// Counts equal, moments within `tol` relative (of the bin's scale).
fn assert_hist_eq(a: &Histogram2D, b: &Histogram2D, tol: f64) {
    assert_eq!(a.bins, b.bins);
    for i in 0..a.len() {
        assert_eq!(a.count[i], b.count[i], "bin {i} count");
        for d in 0..2 {
            assert!(
                rel(a.sum[i][d], b.sum[i][d]) <= tol,
                "bin {i} sum {d}: {} vs {}",
                a.sum[i][d],
                b.sum[i][d]
            );
        }
        let scale = a.m2[i].iter().map(|x| x.abs()).fold(1e-300, f64::max);
        for d in 0..3 {
            assert!(
                (a.m2[i][d] - b.m2[i][d]).abs() <= tol * scale,
                "bin {i} m2 {d}: {} vs {}",
                a.m2[i][d],
                b.m2[i][d]
            );
        }
    }
}

fn mixture() -> Mixture {
    truth4()
}

/// CPU: normalization, histogram, atoms and log-likelihood of the streamed passes equal the
/// in-core path (the histogram bit for bit, and within 1e-6 of the f64 moments), with 1-,
/// 2- and 5-layer slabs.
#[test]
fn cpu_streamed_equals_in_core() {
    for (vol, layers) in [
        (support::volumes::atom_volume([40, 33, 29], 1), 2usize),
        (support::volumes::atom_volume([25, 20, 17], 2), 1),
        (random_volume([31, 26, 23], [0.8, 1.0, 1.7], 3), 5),
    ] {
        let bins = [32, 24];
        let f = compute_features_f64(&vol, None, None).expect("features");
        let hist = f.histogram(bins);
        let host: Vec<[f32; 2]> = f.data.iter().map(|x| [x[0] as f32, x[1] as f32]).collect();
        let atoms = find_atoms(&host, bins, ATOM_MIN_SHARE * host.len() as f64);
        let o = StreamOptions {
            bins,
            slab_layers: Some(layers),
            ..Default::default()
        };
        let s = stream_histogram(None, &mut MemorySource(&vol), &o).expect("stream");
        assert!(s.slabs > 2, "several slabs: {}", s.slabs);
        assert_eq!(s.norm, f.norm, "normalization (bit for bit)");
        assert_eq!(s.voxels, vol.len() as u64);
        // The fit's histogram is the exact fixed-point one, in core and streamed alike;
        // against the f64 moments it is within the fixed point's 2^-31 bin widths.
        assert_eq!(
            s.hist,
            f.fixed_histogram(bins),
            "fixed-point histogram (bit for bit)"
        );
        assert_hist_eq(&s.hist, &hist, 1e-6);
        assert_eq!(s.atoms, atoms, "atoms");
        let mix = mixture();
        let ll = exact_loglik_per_voxel(&host, &mix).expect("in-core loglik");
        let (sl, _, _) = stream_loglik(None, &mut MemorySource(&vol), &s.norm, &mix, &o)
            .expect("streamed loglik");
        eprintln!(
            "{}: {} slabs, {} atoms, loglik {ll} vs {sl} (rel {:.1e})",
            vol.source,
            s.slabs,
            atoms.len(),
            rel(ll, sl)
        );
        assert!(rel(ll, sl) <= 1e-9, "loglik {ll} vs {sl}");
    }
    // The atom volume must actually have atoms, or the comparison above proves little.
    let vol = support::volumes::atom_volume([25, 20, 17], 2);
    let s = stream_histogram(
        None,
        &mut MemorySource(&vol),
        &StreamOptions {
            bins: [32, 24],
            slab_layers: Some(1),
            ..Default::default()
        },
    )
    .expect("stream");
    assert!(!s.atoms.is_empty(), "test volume has atoms");
}

/// `host_passes` with a device given: the streamed passes are the CPU path's exactly (the same
/// normalization, fixed-point histogram, atoms and log-likelihood bits as without a device)
/// and the device runs none of them (no GPU time); validation clean, nothing leaked.
#[test]
fn host_passes_with_a_device_are_the_cpu_passes() {
    let ctx = support::gpu();
    let vol = support::volumes::atom_volume([40, 33, 29], 1);
    let o = StreamOptions {
        bins: [32, 24],
        slab_layers: Some(3),
        ..Default::default()
    };
    let host = StreamOptions {
        host_passes: true,
        ..o.clone()
    };
    let cpu = stream_histogram(None, &mut MemorySource(&vol), &o).expect("cpu stream");
    let dev = stream_histogram(Some(&ctx), &mut MemorySource(&vol), &o).expect("gpu stream");
    let hp = stream_histogram(Some(&ctx), &mut MemorySource(&vol), &host).expect("host passes");
    assert_eq!(hp.norm, cpu.norm);
    assert_eq!(hp.hist, cpu.hist, "the CPU path's fixed-point histogram");
    assert_eq!(hp.atoms, cpu.atoms);
    assert_eq!(hp.times.gpu_ms, 0.0, "no device pass");
    assert!(
        dev.times.gpu_ms > 0.0,
        "without the option the device streams"
    );
    let mix = mixture();
    let (lc, _, _) =
        stream_loglik(None, &mut MemorySource(&vol), &cpu.norm, &mix, &o).expect("cpu ll");
    let (lh, _, ms) = stream_loglik(Some(&ctx), &mut MemorySource(&vol), &cpu.norm, &mix, &host)
        .expect("host-pass ll");
    assert_eq!(lh.to_bits(), lc.to_bits(), "loglik {lh} vs {lc}");
    assert_eq!(ms, 0.0);
    support::assert_clean(&ctx);
}

/// GPU: the streamed slabs give the in-core GPU histogram exactly, the same atoms and the same
/// exact log-likelihood; validation clean, nothing leaked.
#[test]
fn gpu_streamed_equals_in_core() {
    let ctx = support::gpu();
    for (vol, slab_bytes) in [
        (
            support::volumes::atom_volume([40, 33, 29], 4),
            8 * 40 * 33 * 3u64,
        ),
        (
            random_volume([31, 26, 23], [0.8, 1.0, 1.7], 5),
            8 * 31 * 26 * 5,
        ),
    ] {
        let bins = [32, 24];
        let g = compute_features_gpu(
            &ctx,
            &vol,
            &FeatureOptions {
                bins: Some(bins),
                image: None,
                keep_features: true,
                max_slab_bytes: Some(slab_bytes),
                ..Default::default()
            },
        )
        .expect("in-core gpu features");
        let host = g.read_features(&ctx).expect("readback");
        let atoms = find_atoms(&host, bins, ATOM_MIN_SHARE * host.len() as f64);
        let mix = mixture();
        let ll = {
            let mut d = GpuEmData::from_features(&ctx, &g, 256).expect("em data");
            let st = d.pass(&PassComponent::from_mixture(&mix)).expect("pass");
            st.loglik / d.total_weight()
        };
        let o = StreamOptions {
            bins,
            max_slab_bytes: Some(slab_bytes),
            ..Default::default()
        };
        let s = stream_histogram(Some(&ctx), &mut MemorySource(&vol), &o).expect("stream");
        assert!(s.slabs > 2, "several slabs: {}", s.slabs);
        assert_eq!(s.slabs, g.slabs);
        assert_eq!(s.norm, g.norm, "normalization");
        assert_hist_eq(&s.hist, g.histogram.as_ref().expect("histogram"), 0.0);
        assert_eq!(s.atoms, atoms, "atoms");
        let (sl, _, _) =
            stream_loglik(Some(&ctx), &mut MemorySource(&vol), &s.norm, &mix, &o).expect("ll");
        eprintln!(
            "{}: {} slabs, {} atoms, gpu loglik {ll} vs {sl} (rel {:.1e})",
            vol.source,
            s.slabs,
            atoms.len(),
            rel(ll, sl)
        );
        assert!(rel(ll, sl) <= 1e-9, "loglik {ll} vs {sl}");
        drop(g);
    }
    support::assert_clean(&ctx);
}

/// Streamed voxel EM: every pass over host features in chunks (one resident, the rest
/// streamed through one scratch buffer) gives the statistics of device-resident features
/// cut into the same chunks, and a greedy fit on either reaches the same log-likelihood.
#[test]
fn gpu_streamed_voxel_em_equals_in_core() {
    let ctx = support::gpu();
    let vol = random_volume([30, 28, 24], [1.0; 3], 7);
    let layer = 30 * 28;
    let slab_bytes = 8 * layer as u64 * 4;
    let g = compute_features_gpu(
        &ctx,
        &vol,
        &FeatureOptions {
            bins: None,
            image: None,
            keep_features: true,
            max_slab_bytes: Some(slab_bytes),
            ..Default::default()
        },
    )
    .expect("features");
    assert!(g.chunks.len() > 3);
    let host = g.read_features(&ctx).expect("readback");
    let chunk = g.chunks[0].voxels as usize;
    let comps = PassComponent::from_mixture(&mixture());
    let a = GpuEmData::from_features(&ctx, &g, 64)
        .expect("in-core")
        .pass(&comps)
        .expect("pass");
    let mut sd =
        GpuEmData::from_host_points(&ctx, &host, chunk, 8 * chunk as u64, 64).expect("streamed");
    let b = sd.pass(&comps).expect("streamed pass");
    assert_eq!(a, b, "streamed statistics equal in-core ones bit for bit");
    drop(sd);

    let params = voxmix::gmm::EmParams::new(3).check().expect("params");
    let fit = |d: &mut dyn voxmix::gmm::EmData| {
        voxmix::gmm::greedy_em(d, voxmix::gmm::GreedyTarget::K(3), &params, &mut |_| {
            std::ops::ControlFlow::Continue(())
        })
        .expect("greedy")
    };
    let in_core = {
        let gd = GpuEmData::from_features(&ctx, &g, 64).expect("in-core");
        let mut d = voxmix::gmm::gpu::GpuEm::new(
            gd,
            voxmix::gmm::PointData::new(&host, None).expect("twin"),
        );
        fit(&mut d)
    };
    let streamed = {
        let gd = GpuEmData::from_host_points(&ctx, &host, chunk, 0, 64).expect("streamed");
        let mut d = voxmix::gmm::gpu::GpuEm::new(
            gd,
            voxmix::gmm::PointData::new(&host, None).expect("twin"),
        );
        fit(&mut d)
    };
    let (la, lb) = (in_core.fit.mean_loglik, streamed.fit.mean_loglik);
    eprintln!("voxel EM: in-core {la} streamed {lb}");
    assert!(rel(la, lb) <= 1e-12, "{la} vs {lb}");
    assert_eq!(in_core.fit.total_iterations, streamed.fit.total_iterations);
    drop(g);
    support::assert_clean(&ctx);
}

/// Reads every layer in overlapping slabs, twice (a second pass restarts the source).
fn read_all(src: &mut dyn SlabSource, layers: usize) -> Vec<f64> {
    let nz = src.dims()[2];
    let mut out = Vec::new();
    for _pass in 0..2 {
        out.clear();
        let mut z0 = 0;
        while z0 < nz {
            let z1 = (z0 + layers).min(nz);
            let (b0, b1) = (z0.saturating_sub(1), (z1 + 1).min(nz));
            let s = src.read_layers(b0, b1).expect("slab");
            assert_eq!(s.dims[2], b1 - b0);
            let layer = s.dims[0] * s.dims[1];
            for i in (z0 - b0) * layer..(z1 - b0) * layer {
                out.push(s.value_f64(i));
            }
            z0 = z1;
        }
    }
    out
}

/// The slab sources give what a full load gives: memory-mapped raw and detached NRRD (both
/// byte orders), an attached NRRD, streamed gzip; files that cannot stream are loaded in core.
#[test]
fn slab_sources_equal_full_load() {
    let dir = tempfile::tempdir().expect("tmp");
    let vol = random_volume([13, 11, 17], [1.0, 0.5, 2.0], 9);
    let VoxelData::U16(_) = &vol.data else {
        panic!("uint16 test volume")
    };
    let mut cases: Vec<(std::path::PathBuf, &str)> = Vec::new();
    for e in [Endian::Little, Endian::Big] {
        let raw = to_bytes(&vol.data, e);
        let tag = if e == Endian::Little { "le" } else { "be" };
        cases.push((
            write(dir.path(), &format!("v_13x11x17_uint16{tag}.raw"), &raw),
            "memory-mapped",
        ));
        let data_name = format!("d{tag}.raw");
        write(dir.path(), &data_name, &raw);
        let h = nrrd_header(vol.dims, volume::VoxelType::U16, e, "raw", vol.spacing)
            + &format!("data file: {data_name}\n");
        cases.push((
            write(dir.path(), &format!("v{tag}.nhdr"), h.as_bytes()),
            "memory-mapped",
        ));
        let mut attached = (nrrd_header(vol.dims, volume::VoxelType::U16, e, "raw", vol.spacing)
            + "\n")
            .into_bytes();
        attached.extend_from_slice(&raw);
        cases.push((
            write(dir.path(), &format!("a{tag}.nrrd"), &attached),
            "memory-mapped",
        ));
        let mut gz = (nrrd_header(vol.dims, volume::VoxelType::U16, e, "gzip", vol.spacing) + "\n")
            .into_bytes();
        gz.extend_from_slice(&gzip(&raw));
        cases.push((
            write(dir.path(), &format!("g{tag}.nrrd"), &gz),
            "gzip stream",
        ));
    }
    let ascii = nrrd_header(
        vol.dims,
        volume::VoxelType::U16,
        Endian::Little,
        "ascii",
        vol.spacing,
    ) + "\n"
        + &support::formats::to_ascii(&vol.data);
    cases.push((
        write(dir.path(), "t.nrrd", ascii.as_bytes()),
        "loaded in core",
    ));
    let want: Vec<f64> = (0..vol.len()).map(|i| vol.value_f64(i)).collect();
    for (path, kind) in cases {
        let full = volume::open(&path, &OpenOptions::default()).expect("full load");
        let mut src = open_slabs(&path, &OpenOptions::default()).expect("slabs");
        assert_eq!(src.kind(), kind, "{}", path.display());
        assert_eq!(src.dims(), full.dims);
        assert_eq!(src.spacing(), full.spacing);
        for layers in [1, 3, 17] {
            assert_eq!(read_all(src.as_mut(), layers), want, "{}", path.display());
        }
    }
    // A truncated memory-mapped file is refused with the file named.
    let short = write(dir.path(), "s_13x11x17_uint8.raw", &[0u8; 100]);
    let e = open_slabs(&short, &OpenOptions::default())
        .err()
        .expect("truncated file refused")
        .to_string();
    assert!(e.contains("s_13x11x17_uint8.raw"), "{e}");
}

/// `voxmix fit --read streamed` and `--read in-core` on the shipped volume write the same model
/// (weights, means, covariances and log-likelihood within 1e-9), and record which path read it;
/// `--read auto` takes the in-core path for a volume this small.
#[test]
fn fit_read_paths_give_the_same_model() {
    let d = tempfile::tempdir().expect("tempdir");
    let fit = |read: &str| {
        let m = d.path().join(format!("{read}.json"));
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_voxmix"))
            .args(["fit", support::HEADSQ, "-k", "3", "--read", read, "-o"])
            .arg(&m)
            .output()
            .expect("run");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        voxmix::gmm::model::Model::load(&m).expect("model")
    };
    let (s, c, auto) = (fit("streamed"), fit("in-core"), fit("auto"));
    let input = |m: &voxmix::gmm::model::Model| {
        m.fit.as_ref().expect("fit").extra["input"]
            .as_str()
            .unwrap_or_default()
            .to_string()
    };
    assert_eq!(input(&c), "loaded in core");
    assert_eq!(input(&auto), "loaded in core");
    assert_ne!(input(&s), "loaded in core", "streamed path: {}", input(&s));
    let ls = s.fit.as_ref().expect("fit").log_likelihood_per_voxel;
    let lc = c.fit.as_ref().expect("fit").log_likelihood_per_voxel;
    // Both GPU log-likelihoods sum the E-step kernel's f32 partials over 8-layer slabs
    // (fitting::loglik_opts, fitting::exact_loglik), so they agree to f64 summation order.
    assert!((ls - lc).abs() <= 1e-9 * lc.abs().max(1.0), "{ls} vs {lc}");
    assert_same_mixture(&s, &c, 1e-9, "streamed vs in core");
}
