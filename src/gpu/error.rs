//! Errors of the Vulkan core.

use ash::vk;

/// What went wrong talking to Vulkan.
#[derive(Debug, thiserror::Error)]
pub enum GpuError {
    /// The Vulkan loader (libvulkan.so.1) could not be loaded.
    #[error("cannot load the Vulkan loader ({0}); install it: apt-get install libvulkan1 mesa-vulkan-drivers")]
    Loading(String),
    /// No physical device is usable.
    #[error("no usable Vulkan device: {0}; for a software device install Mesa's lavapipe: apt-get install mesa-vulkan-drivers")]
    NoDevice(String),
    /// The validation layer was asked for but is not installed.
    #[error("validation requested but VK_LAYER_KHRONOS_validation is not installed: apt-get install vulkan-validationlayers")]
    NoValidationLayer,
    /// A device lacks something voxmix needs.
    #[error("device `{device}` is not supported: {what}")]
    Unsupported { device: String, what: String },
    /// A Vulkan call failed.
    #[error("Vulkan call `{call}` failed: {result:?}")]
    Vk {
        call: &'static str,
        result: vk::Result,
    },
    /// The device was lost; `pass` is the last pass label recorded before the loss.
    #[error("the Vulkan device was lost (last pass: {pass}); the driver crashed or a shader hung")]
    DeviceLost { pass: String },
    /// Memory allocation failed.
    #[error("GPU memory allocation of {bytes} bytes for `{name}` failed: {source}")]
    Alloc {
        name: String,
        bytes: u64,
        #[source]
        source: gpu_allocator::AllocationError,
    },
    /// A request exceeds a device limit.
    #[error("`{name}` needs {needed} but the device allows {limit} ({what})")]
    Limit {
        name: String,
        what: &'static str,
        needed: u64,
        limit: u64,
    },
    /// The failure point armed by `Context::fail_after` fired (tests of the error paths).
    #[error("injected failure: creating a {what} failed on purpose (Context::fail_after)")]
    Injected { what: &'static str },
    /// Bad usage of the API (a bug in the caller).
    #[error("{0}")]
    Usage(String),
}

/// Result alias of the GPU core.
pub type Result<T, E = GpuError> = std::result::Result<T, E>;

/// Extension to attach the call name to a `vk::Result`.
pub(crate) trait VkCtx<T> {
    fn vk(self, call: &'static str) -> Result<T>;
}

impl<T> VkCtx<T> for std::result::Result<T, vk::Result> {
    fn vk(self, call: &'static str) -> Result<T> {
        self.map_err(|result| GpuError::Vk { call, result })
    }
}
