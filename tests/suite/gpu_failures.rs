//! Error paths of the GPU code free what they allocated. Each pass runs with the n-th GPU
//! creation failing (`Context::fail_after`), for n = 0, 1, 2, … until the pass succeeds; after
//! every forced failure no buffer, image, allocation, pipeline or command buffer may be left
//! alive, the validation layer must be silent, and objects that survive the failure must
//! still work. The passes run twice: as the device offers memory (mapped on lavapipe) and
//! with staged transfers, the path of discrete GPUs. Dropping the context afterwards must
//! not make the layer report Vulkan objects that were never destroyed.
//! Guards: `gpu` (ownership, recorder, `Context::new`), `features::gpu`, `gmm::gpu`,
//! `render::gpu`.

use crate::support;

use std::sync::{Arc, Mutex, MutexGuard};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use voxmix::features::gpu::{compute_features_gpu, FeatureOptions, GpuFeatures};
use voxmix::gmm::gpu::{GpuEmData, PassComponent, PassStats};
use voxmix::gpu::{
    self, shaders, Bind, BindingKind, BufferDesc, Context, Format, GpuOptions, ImageDesc,
    ImageUsage, PipelineDesc, ValidationCounter,
};
use voxmix::render::camera::Camera;
use voxmix::render::gpu::{GpuRenderer, GpuScene, RenderSettings};
use voxmix::tf::Etf;
use voxmix::volume::{Volume, VoxelData};

/// The tests of this file count process-wide instances and devices: one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

/// Most creations a pass may need before it succeeds (a bound against endless loops).
const MAX_STEPS: u64 = 2000;

fn blob_volume(dims: [usize; 3], seed: u64) -> Volume {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let c: [f64; 3] = [rng.random(), rng.random(), rng.random()];
    let mut data = Vec::new();
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let p = [
                    (i as f64 + 0.5) / dims[0] as f64,
                    (j as f64 + 0.5) / dims[1] as f64,
                    (k as f64 + 0.5) / dims[2] as f64,
                ];
                let r2: f64 = (0..3).map(|a| (p[a] - c[a]).powi(2)).sum();
                data.push((-8.0 * r2).exp() as f32 + 0.05 * rng.random::<f32>());
            }
        }
    }
    Volume {
        dims,
        spacing: [1.0, 1.0, 1.0],
        data: VoxelData::F32(data),
        source: format!("blob {seed}"),
    }
}

/// What a context holds alive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Alive {
    buffers: u64,
    images: u64,
    allocations: usize,
    pipelines: u64,
    command_buffers: u64,
    validation: u64,
}

fn alive(ctx: &Context) -> Alive {
    Alive {
        buffers: ctx.live_buffers(),
        images: ctx.live_images(),
        allocations: ctx.live_allocations(),
        pipelines: ctx.live_pipelines(),
        command_buffers: ctx.live_command_buffers(),
        validation: ctx.validation().total(),
    }
}

/// Asserts that the failure of `what` left exactly `before` alive (and no validation message).
fn assert_unchanged(ctx: &Context, before: Alive, what: &str) {
    let now = alive(ctx);
    assert_eq!(
        now,
        before,
        "{what}: objects left behind; validation: {:#?}",
        ctx.validation().messages()
    );
}

/// Runs `pass` with the n-th creation failing for n = 0, 1, … until it succeeds; after each
/// failure, what is alive must be what was alive before. `check` receives the result of the
/// successful run. Returns the number of forced failures.
fn drive<T>(
    ctx: &Context,
    name: &str,
    mut pass: impl FnMut() -> Result<T, String>,
    mut check: impl FnMut(T),
) -> u64 {
    let before = alive(ctx);
    for n in 0..MAX_STEPS {
        ctx.fail_after(n);
        let r = pass();
        let pending = ctx.clear_failure();
        match r {
            Err(e) => {
                assert!(!pending, "{name}: failed with no injected failure: {e}");
                assert!(
                    e.contains("injected failure"),
                    "{name}, creation {n}: unexpected error {e}"
                );
                assert_unchanged(ctx, before, &format!("{name} failing at creation {n}"));
            }
            Ok(v) => {
                assert!(
                    pending,
                    "{name}: creation {n} failed on purpose but the pass reported success"
                );
                check(v);
                assert_unchanged(ctx, before, &format!("{name} after success"));
                eprintln!("{name}: {n} forced failures, then success");
                return n;
            }
        }
    }
    panic!("{name}: still failing after {MAX_STEPS} creations");
}

/// Drops the context and asserts that destroying the device made the layer report nothing
/// (it lists every Vulkan object still alive then: pools, layouts, modules, …).
fn close(ctx: Context) {
    let v: Arc<ValidationCounter> = ctx.validation_handle();
    drop(ctx);
    assert_eq!(
        v.total(),
        0,
        "validation messages at teardown: {:#?}",
        v.messages()
    );
}

fn feature_options(keep: bool, dims: [usize; 3]) -> FeatureOptions {
    FeatureOptions {
        bins: Some([32, 24]),
        image: Some(if keep {
            Format::Rg32Float
        } else {
            Format::Rg16Unorm
        }),
        keep_features: keep,
        workgroups: 8,
        // Three layers per slab: several slabs, so that the scratch slab is reused.
        max_slab_bytes: Some(8 * 3 * (dims[0] * dims[1]) as u64 + 8 * (dims[0] * dims[1]) as u64),
        ..Default::default()
    }
}

fn features(ctx: &Context, vol: &Volume, keep: bool) -> Result<GpuFeatures, String> {
    compute_features_gpu(ctx, vol, &feature_options(keep, vol.dims)).map_err(|e| e.to_string())
}

/// The feature pass, streamed (scratch slab, packed image) and with kept features.
#[test]
fn feature_pass_frees_everything_on_every_failure() {
    let _serial = serial();
    let ctx = support::gpu();
    let vol = blob_volume([12, 10, 11], 1);
    for staged in [false, true] {
        ctx.stage_transfers(staged);
        for keep in [false, true] {
            let want = features(&ctx, &vol, keep).expect("features");
            assert!(want.slabs > 2, "meant to exercise several slabs");
            let n = drive(
                &ctx,
                &format!("features (keep {keep}, staged {staged})"),
                || features(&ctx, &vol, keep),
                |got| {
                    assert_eq!(got.norm, want.norm);
                    assert_eq!(got.histogram, want.histogram);
                    assert_eq!(got.chunks.len(), want.chunks.len());
                },
            );
            assert!(n > 10, "the pass creates many objects, {n} seen");
        }
    }
    ctx.stage_transfers(false);
    support::assert_clean(&ctx);
    close(ctx);
}

fn comps(k: usize) -> Vec<PassComponent> {
    (0..k)
        .map(|j| PassComponent {
            weight: 1.0 / k as f64,
            mean: [0.2 + 0.6 * j as f64 / k as f64, 0.3],
            cov: [0.02, 0.004, 0.03],
        })
        .collect()
}

fn em_passes(em: &mut GpuEmData<'_>) -> Result<Vec<PassStats>, String> {
    // Two component counts: two pipelines.
    [2usize, 3]
        .iter()
        .map(|&k| em.pass(&comps(k)).map_err(|e| e.to_string()))
        .collect()
}

/// Voxel EM passes over kept features, and grouped EM over the histogram.
#[test]
fn em_pass_frees_everything_on_every_failure() {
    let _serial = serial();
    let ctx = support::gpu();
    let vol = blob_volume([12, 10, 11], 2);
    let f = features(&ctx, &vol, true).expect("features");
    let h = f.histogram.clone().expect("histogram");
    for staged in [false, true] {
        ctx.stage_transfers(staged);
        let want = {
            let mut em = GpuEmData::from_features(&ctx, &f, 16).expect("voxel data");
            em_passes(&mut em).expect("passes")
        };
        drive(
            &ctx,
            &format!("voxel EM (staged {staged})"),
            || {
                let mut em = GpuEmData::from_features(&ctx, &f, 16).map_err(|e| e.to_string())?;
                em_passes(&mut em)
            },
            |got| assert_eq!(got, want),
        );
        let want = {
            let mut em = GpuEmData::from_histogram(&ctx, &h, 16).expect("grouped data");
            em_passes(&mut em).expect("passes")
        };
        drive(
            &ctx,
            &format!("grouped EM (staged {staged})"),
            || {
                let mut em = GpuEmData::from_histogram(&ctx, &h, 16).map_err(|e| e.to_string())?;
                em_passes(&mut em)
            },
            |got| assert_eq!(got, want),
        );
    }
    ctx.stage_transfers(false);
    drop(f);
    support::assert_clean(&ctx);
    close(ctx);
}

fn etfs() -> Vec<Etf> {
    vec![
        Etf::new([0.3, 0.2], [0.01, 0.0, 0.02], [1.0, 0.5, 0.2], 0.3, true).expect("etf"),
        Etf::new([0.7, 0.4], [0.02, 0.005, 0.01], [0.2, 0.6, 1.0], 0.8, true).expect("etf"),
    ]
}

fn scene(ctx: &Context, vol: &Volume) -> Result<GpuScene, String> {
    let g = compute_features_gpu(
        ctx,
        vol,
        &FeatureOptions {
            bins: None,
            image: Some(Format::Rg16Unorm),
            ..Default::default()
        },
    )
    .map_err(|e| e.to_string())?;
    GpuScene::from_features(ctx, g).map_err(|e| e.to_string())
}

/// Scene setup (features, brick bounds) and a frame. A renderer whose frame failed renders the
/// same image on the next try, with a silent validation layer: its target's tracked layout is
/// still the image's.
#[test]
fn render_pass_frees_everything_on_every_failure() {
    let _serial = serial();
    let ctx = support::gpu();
    let vol = blob_volume([12, 10, 11], 3);
    let etfs = etfs();
    let settings = RenderSettings::new(Camera::default_for_box([12.0, 10.0, 11.0], 24, 20));
    for staged in [false, true] {
        ctx.stage_transfers(staged);
        let want = {
            let s = scene(&ctx, &vol).expect("scene");
            let mut r = GpuRenderer::new();
            r.render(&ctx, &s, &etfs, &settings).expect("frame").0
        };
        let name = format!("render (staged {staged})");
        let before = alive(&ctx);
        let mut frame_failures = 0;
        for n in 0..MAX_STEPS {
            ctx.fail_after(n);
            let s = match scene(&ctx, &vol) {
                Ok(s) => s,
                Err(e) => {
                    assert!(!ctx.clear_failure(), "{name}: {e}");
                    assert!(e.contains("injected failure"), "{name}: {e}");
                    assert_unchanged(&ctx, before, &format!("{name}: scene, creation {n}"));
                    continue;
                }
            };
            let mut r = GpuRenderer::new();
            let first = r.render(&ctx, &s, &etfs, &settings);
            let pending = ctx.clear_failure();
            match first {
                Err(e) => {
                    assert!(!pending, "{name}: {e}");
                    assert!(e.to_string().contains("injected failure"), "{name}: {e}");
                    frame_failures += 1;
                    let again = r.render(&ctx, &s, &etfs, &settings).expect("retry");
                    assert_eq!(again.0, want, "{name}: retry after creation {n} failed");
                    drop((r, s));
                    assert_unchanged(&ctx, before, &format!("{name}: frame, creation {n}"));
                }
                Ok((px, _)) => {
                    assert!(
                        pending,
                        "{name}: creation {n} failed but the frame succeeded"
                    );
                    assert_eq!(px, want);
                    drop((r, s));
                    assert_unchanged(&ctx, before, &format!("{name} after success"));
                    eprintln!("{name}: {n} forced failures ({frame_failures} in the frame)");
                    break;
                }
            }
        }
        assert!(frame_failures > 3, "{name}: the frame itself must fail too");
    }
    ctx.stage_transfers(false);
    support::assert_clean(&ctx);
    close(ctx);
}

/// A recorder dropped unsubmitted, or after a dispatch that failed on a bad binding, leaves
/// the images it transitioned with their tracked layouts as they were: later submissions
/// transition them from their real layout.
#[test]
fn dropped_recorder_keeps_image_layouts_in_step() {
    let _serial = serial();
    let ctx = support::gpu();
    let img = ctx
        .create_image(
            ImageDesc {
                extent: [8, 8, 8],
                format: Format::Rg32Float,
                usage: ImageUsage::Sampled,
            },
            "test: sampled",
        )
        .expect("image");
    let out = ctx
        .create_buffer(BufferDesc::gpu_only(16), "test: bounds")
        .expect("buffer");
    let staging = ctx
        .create_buffer(BufferDesc::upload(8 * 512), "test: texels")
        .expect("buffer");
    let p = ctx
        .create_pipeline(&PipelineDesc {
            name: "test: brick bounds",
            spirv: shaders::RENDER_BRICKS_COMP,
            bindings: &[BindingKind::SampledImage, BindingKind::StorageBuffer],
            push_constant_bytes: 32,
            spec: &[],
        })
        .expect("pipeline");
    let push: [u32; 8] = [1, 1, 1, 8, 8, 8, 8, 1];
    // A copy recorded and dropped: the image never left UNDEFINED.
    {
        let mut rec = ctx.begin().expect("recorder");
        rec.copy_buffer_to_image(&staging, 0, &img, 0, 8);
    }
    // A dispatch whose second binding is wrong, after its first was checked.
    {
        let mut rec = ctx.begin().expect("recorder");
        let bad = rec.dispatch(
            &p,
            &[Bind::Sampled(&img), Bind::Sampled(&img)],
            bytemuck::cast_slice(&push),
            [1, 1, 1],
        );
        assert!(bad.is_err());
    }
    let mut rec = ctx.begin().expect("recorder");
    rec.copy_buffer_to_image(&staging, 0, &img, 0, 8);
    rec.dispatch(
        &p,
        &[Bind::Sampled(&img), Bind::Buffer(&out)],
        bytemuck::cast_slice(&push),
        [1, 1, 1],
    )
    .expect("dispatch");
    rec.submit().expect("submit");
    assert_eq!(
        ctx.validation().total(),
        0,
        "{:#?}",
        ctx.validation().messages()
    );
    drop((img, out, staging, p));
    support::assert_clean(&ctx);
    close(ctx);
}

/// A failure at any step of `Context::new` destroys the device, messenger and instance it
/// had created.
#[test]
fn failed_context_creation_destroys_what_it_created() {
    let _serial = serial();
    let _ = env_logger::builder().is_test(true).try_init();
    let before = (gpu::live_instances(), gpu::live_devices());
    for n in 0..MAX_STEPS {
        match Context::new_failing_after(&GpuOptions::for_tests(), n) {
            Err(e) => {
                assert!(e.to_string().contains("injected failure"), "{e}");
                assert_eq!(
                    (gpu::live_instances(), gpu::live_devices()),
                    before,
                    "Context::new failing at creation {n} left an instance or a device alive"
                );
            }
            Ok(ctx) => {
                assert!(ctx.clear_failure(), "creation {n} failed but new succeeded");
                assert!(n >= 4, "messenger, device, allocator, pool, sampler: {n}");
                close(ctx);
                assert_eq!((gpu::live_instances(), gpu::live_devices()), before);
                return;
            }
        }
    }
    panic!("Context::new still failing after {MAX_STEPS} creations");
}
