//! The GPU of the tests: open the device with validation on (failing, never skipping, when
//! none exists) and check that a test left no validation message or leak.

use voxmix::gpu::{Context, GpuOptions};

/// Opens the GPU with the Khronos validation layer. Panics with a clear message when no
/// Vulkan device or no validation layer exists: CI must fail, not skip.
pub fn gpu() -> Context {
    let _ = env_logger::builder().is_test(true).try_init();
    match Context::new(&GpuOptions::for_tests()) {
        Ok(c) => {
            eprintln!("GPU tests run on: {}", c.info().summary());
            c
        }
        Err(e) => panic!(
            "GPU tests need a Vulkan device with the validation layer (CI uses Mesa lavapipe: \
             apt-get install mesa-vulkan-drivers vulkan-validationlayers): {e}"
        ),
    }
}

/// Asserts zero validation messages and no live GPU resources.
pub fn assert_clean(ctx: &Context) {
    let v = ctx.validation();
    assert!(
        ctx.validation_enabled(),
        "validation must be on in GPU tests"
    );
    assert_eq!(v.total(), 0, "validation messages: {:#?}", v.messages());
    assert_eq!(ctx.live_resources(), 0, "GPU buffers/images leaked");
    assert_eq!(ctx.live_pipelines(), 0, "GPU pipelines leaked");
    assert_eq!(ctx.live_command_buffers(), 0, "command buffers leaked");
    assert_eq!(
        ctx.live_allocations(),
        0,
        "allocator still holds allocations"
    );
}
