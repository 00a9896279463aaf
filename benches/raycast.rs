//! Criterion bench of the GPU ray caster: the shipped CT head, 3 ETFs, 512×512, step 1,
//! analytic and numeric. `voxmix bench render` is the full study (error vs time, ETF count,
//! volume size, VTK peer).

use criterion::{criterion_group, criterion_main, Criterion};
use voxmix::fitting::{self, PrepareOptions};
use voxmix::gpu::{Context, Format, GpuOptions};
use voxmix::render::camera::Camera;
use voxmix::render::cpu::Integration;
use voxmix::render::gpu::{GpuRenderer, GpuScene, RenderSettings};
use voxmix::tf::Etf;

fn benches(c: &mut Criterion) {
    let p = std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/headsq.nrrd"
    ));
    let vol =
        voxmix::volume::open(p, &voxmix::volume::OpenOptions::default()).expect("shipped volume");
    let ctx = Context::new(&GpuOptions::default()).expect("a Vulkan device (lavapipe)");
    let mut prep = fitting::prepare(
        Some(&ctx),
        &vol,
        &PrepareOptions {
            bins: [1, 1],
            image: Some(Format::Rg16Unorm),
            ..Default::default()
        },
    )
    .expect("features");
    let scene = GpuScene::from_features(&ctx, prep.take_gpu().expect("gpu")).expect("scene");
    let etfs = vec![
        Etf::new(
            [0.25, 0.05],
            [0.002, 0.0, 0.001],
            [1.0, 0.5, 0.3],
            0.3,
            true,
        )
        .expect("etf"),
        Etf::new(
            [0.3, 0.15],
            [0.003, 0.0005, 0.004],
            [0.3, 0.9, 0.3],
            0.2,
            true,
        )
        .expect("etf"),
        Etf::new([0.6, 0.1], [0.01, 0.0, 0.005], [0.9, 0.9, 1.0], 0.5, true).expect("etf"),
    ];
    let mut r = GpuRenderer::new();
    for integ in [Integration::Analytic, Integration::Numeric] {
        let mut st = RenderSettings::new(Camera::default_for_box(scene.extent, 512, 512));
        st.step = 1.0;
        st.integration = integ;
        c.bench_function(&format!("ray cast 512² step 1, 3 ETFs, {integ:?}"), |b| {
            b.iter(|| r.render(&ctx, &scene, &etfs, &st).expect("render"))
        });
    }
}

criterion_group! {
    name = raycast_benches;
    config = Criterion::default().sample_size(10);
    targets = benches
}
criterion_main!(raycast_benches);
