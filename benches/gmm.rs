//! Criterion benches of the EM kernels: CPU grouped greedy EM to k = 8 (the fast path, after
//! the histogram exists), one CPU voxel E-step, and one GPU voxel E-step (lavapipe in CI).
//! `voxmix bench em` is the full error-against-run-time study; these track regressions.

use criterion::{criterion_group, criterion_main, Criterion};
use voxmix::fitting::{self, PrepareOptions};
use voxmix::gmm::gpu::{GpuEmData, PassComponent};
use voxmix::gmm::{self, EmData, EmParams, GreedyTarget, GroupedData, PointData};
use voxmix::gpu::{Context, GpuOptions};

fn volume() -> voxmix::volume::Volume {
    let p = std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/headsq.nrrd"
    ));
    voxmix::volume::open(p, &voxmix::volume::OpenOptions::default()).expect("shipped volume")
}

fn benches(c: &mut Criterion) {
    let vol = volume();
    let ctx = Context::new(&GpuOptions::default()).expect("a Vulkan device (lavapipe)");
    let prep = fitting::prepare(Some(&ctx), &vol, &PrepareOptions::default()).expect("features");
    let params = EmParams::new(8).check().expect("params");
    c.bench_function("grouped greedy EM k=8 (256² bins, CPU f64)", |b| {
        b.iter(|| {
            let mut g = GroupedData::from_histogram(&prep.hist).expect("groups");
            gmm::greedy_em(&mut g, GreedyTarget::K(8), &params, &mut gmm::no_progress).expect("fit")
        })
    });
    let mut g = GroupedData::from_histogram(&prep.hist).expect("groups");
    let mix = gmm::greedy_em(&mut g, GreedyTarget::K(8), &params, &mut gmm::no_progress)
        .expect("fit")
        .fit
        .mixture;
    let means = mix.means();
    c.bench_function("voxel E-step k=8 (CPU f64, 381k voxels)", |b| {
        let mut d = PointData::new(&prep.host, None).expect("points");
        b.iter(|| d.accumulate(&mix, &means).expect("pass"))
    });
    let comps = PassComponent::from_mixture(&mix);
    let mut gd = GpuEmData::from_features(&ctx, prep.gpu.as_ref().expect("gpu features"), 256)
        .expect("gpu data");
    c.bench_function("voxel E-step k=8 (GPU, 381k voxels)", |b| {
        b.iter(|| gd.pass(&comps).expect("pass"))
    });
    eprintln!("GPU device: {}", ctx.info().summary());
}

criterion_group! {
    name = gmm_benches;
    config = Criterion::default().sample_size(10);
    targets = benches
}
criterion_main!(gmm_benches);
