//! [`Context`]: the single owner of the Vulkan instance, debug messenger, device, queue and
//! allocator; device selection and the queried limits ([`DeviceInfo`]).
//!
//! How it works: [`Context::new`] loads the loader at run time (`ash::Entry::load`), creates
//! an instance (with `VK_LAYER_KHRONOS_validation` and a debug-utils messenger when
//! [`GpuOptions::validation`] is set), scores the physical devices (discrete > integrated >
//! virtual > CPU; [`GpuOptions::device_index`] or `VOXMIX_DEVICE` overrides), and creates a
//! device with one compute queue. The messenger counts warnings and errors in
//! [`ValidationCounter`], which every GPU test asserts to be zero.
//!
//! Ownership: the device, the allocator and the live-object counters live in a shared
//! `Core` behind an `Arc`; every buffer, image and pipeline holds a clone, so it can free
//! itself in `Drop` and the device outlives it. The instance and messenger are owned by the
//! device's owner and destroyed after it. Each construction stage owns what the previous
//! ones created, so a failure anywhere in [`Context::new`] destroys exactly what exists.
//! [`Context::fail_after`] makes a chosen later creation fail, to test the error paths.

use std::ffi::{c_void, CStr, CString};
use std::mem::ManuallyDrop;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use ash::vk;
use gpu_allocator::vulkan::{Allocator, AllocatorCreateDesc};

use super::error::{GpuError, Result, VkCtx};

const VALIDATION_LAYER: &CStr = c"VK_LAYER_KHRONOS_validation";

/// How to open the GPU.
#[derive(Clone, Debug, Default)]
pub struct GpuOptions {
    /// Enable the Khronos validation layer and count its messages.
    pub validation: bool,
    /// Use this physical device (index in [`list_devices`]) instead of the best scored one.
    pub device_index: Option<usize>,
}

impl GpuOptions {
    /// Options for tests: validation on, device from `VOXMIX_DEVICE` if set.
    pub fn for_tests() -> Self {
        Self {
            validation: true,
            device_index: None,
        }
    }
}

/// Kind of physical device, in order of preference.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum DeviceKind {
    Other,
    Cpu,
    Virtual,
    Integrated,
    Discrete,
}

impl DeviceKind {
    fn from_vk(t: vk::PhysicalDeviceType) -> Self {
        match t {
            vk::PhysicalDeviceType::DISCRETE_GPU => Self::Discrete,
            vk::PhysicalDeviceType::INTEGRATED_GPU => Self::Integrated,
            vk::PhysicalDeviceType::VIRTUAL_GPU => Self::Virtual,
            vk::PhysicalDeviceType::CPU => Self::Cpu,
            _ => Self::Other,
        }
    }
    /// Lowercase name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Discrete => "discrete GPU",
            Self::Integrated => "integrated GPU",
            Self::Virtual => "virtual GPU",
            Self::Cpu => "CPU",
            Self::Other => "other",
        }
    }
}

/// What voxmix knows about a physical device: identity and the limits it respects.
#[derive(Clone, Debug)]
pub struct DeviceInfo {
    /// Index among the instance's physical devices.
    pub index: usize,
    /// Device name, e.g. `llvmpipe (LLVM 15.0.6, 256 bits)`.
    pub name: String,
    /// Device type.
    pub kind: DeviceKind,
    /// Driver name and info.
    pub driver: String,
    /// Vulkan API version as "major.minor.patch".
    pub api_version: String,
    /// Subgroup size (8 on lavapipe, 32 on NVIDIA, 64 on some AMD).
    pub subgroup_size: u32,
    /// Whether compute shaders may use subgroup arithmetic (`subgroupAdd`).
    pub subgroup_arithmetic: bool,
    /// Largest range of one storage-buffer binding, bytes.
    pub max_storage_buffer_range: u64,
    /// Alignment of a storage-buffer binding's offset, bytes.
    pub min_storage_buffer_offset_alignment: u64,
    /// Largest single memory allocation, bytes.
    pub max_memory_allocation_size: u64,
    /// Largest 3D image extent per axis.
    pub max_image_dimension_3d: u32,
    /// Largest 2D image extent per axis.
    pub max_image_dimension_2d: u32,
    /// Shared (workgroup) memory per workgroup, bytes.
    pub max_compute_shared_memory: u32,
    /// Invocations per workgroup.
    pub max_compute_workgroup_invocations: u32,
    /// Workgroups per dispatch, per axis.
    pub max_compute_workgroup_count: [u32; 3],
    /// Push-constant bytes.
    pub max_push_constants_size: u32,
    /// Nanoseconds per timestamp tick.
    pub timestamp_period_ns: f64,
    /// Size of the largest device-local heap, bytes.
    pub device_local_heap: u64,
    /// True when some memory type is both device-local and host-visible (staging can be skipped).
    pub unified_memory: bool,
    /// Whether the device supports 64-bit floats in shaders.
    pub shader_float64: bool,
}

impl DeviceInfo {
    /// One-line description for logs and `voxmix devices`.
    pub fn summary(&self) -> String {
        format!(
            "[{}] {} ({}, Vulkan {}, {}) subgroup {} · storage range {} MiB · 3D image {} · shared {} KiB · heap {} MiB",
            self.index,
            self.name,
            self.kind.name(),
            self.api_version,
            self.driver,
            self.subgroup_size,
            self.max_storage_buffer_range >> 20,
            self.max_image_dimension_3d,
            self.max_compute_shared_memory >> 10,
            self.device_local_heap >> 20
        )
    }
}

/// Counts validation-layer messages (warnings and errors) and keeps their text.
#[derive(Debug, Default)]
pub struct ValidationCounter {
    errors: AtomicU64,
    warnings: AtomicU64,
    messages: Mutex<Vec<String>>,
}

impl ValidationCounter {
    /// Number of error messages so far.
    pub fn errors(&self) -> u64 {
        self.errors.load(Ordering::SeqCst)
    }
    /// Number of warning messages so far.
    pub fn warnings(&self) -> u64 {
        self.warnings.load(Ordering::SeqCst)
    }
    /// Errors plus warnings.
    pub fn total(&self) -> u64 {
        self.errors() + self.warnings()
    }
    /// The text of every counted message.
    pub fn messages(&self) -> Vec<String> {
        self.messages.lock().map(|m| m.clone()).unwrap_or_default()
    }
}

unsafe extern "system" fn debug_callback(
    severity: vk::DebugUtilsMessageSeverityFlagsEXT,
    types: vk::DebugUtilsMessageTypeFlagsEXT,
    data: *const vk::DebugUtilsMessengerCallbackDataEXT<'_>,
    user: *mut c_void,
) -> vk::Bool32 {
    // SAFETY: the layer passes a valid callback-data pointer for the duration of the call, and
    // `user` is the `ValidationCounter` kept alive by the `Context` that owns the messenger.
    let (msg, id) = unsafe {
        let d = &*data;
        let msg = if d.p_message.is_null() {
            String::new()
        } else {
            CStr::from_ptr(d.p_message).to_string_lossy().into_owned()
        };
        let id = if d.p_message_id_name.is_null() {
            String::new()
        } else {
            CStr::from_ptr(d.p_message_id_name)
                .to_string_lossy()
                .into_owned()
        };
        (msg, id)
    };
    let counter = user as *const ValidationCounter;
    let text = format!("[{types:?}] {id}: {msg}");
    // The loader itself emits GENERAL-type warnings about unrelated layer manifests on some
    // systems; only validation and performance messages are counted against our code.
    let counted = types.intersects(
        vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION
            | vk::DebugUtilsMessageTypeFlagsEXT::PERFORMANCE,
    );
    if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::ERROR) {
        log::error!("vulkan: {text}");
        if counted && !counter.is_null() {
            // SAFETY: see above; the counter outlives the messenger.
            let c = unsafe { &*counter };
            c.errors.fetch_add(1, Ordering::SeqCst);
            if let Ok(mut m) = c.messages.lock() {
                m.push(text);
            }
        }
    } else if severity.contains(vk::DebugUtilsMessageSeverityFlagsEXT::WARNING) {
        log::warn!("vulkan: {text}");
        if counted && !counter.is_null() {
            // SAFETY: see above.
            let c = unsafe { &*counter };
            c.warnings.fetch_add(1, Ordering::SeqCst);
            if let Ok(mut m) = c.messages.lock() {
                m.push(text);
            }
        }
    } else {
        log::debug!("vulkan: {text}");
    }
    vk::FALSE
}

/// Instances and devices alive in this process (see [`live_instances`], [`live_devices`]).
static LIVE_INSTANCES: AtomicU64 = AtomicU64::new(0);
static LIVE_DEVICES: AtomicU64 = AtomicU64::new(0);

/// Vulkan instances created by voxmix and not yet destroyed, process-wide. Tests use it to
/// check that a failed [`Context::new`] destroys what it created.
pub fn live_instances() -> u64 {
    LIVE_INSTANCES.load(Ordering::SeqCst)
}

/// Vulkan devices created by voxmix and not yet destroyed, process-wide.
pub fn live_devices() -> u64 {
    LIVE_DEVICES.load(Ordering::SeqCst)
}

/// Per creating thread: (instances, devices) alive. Tests that run beside other GPU tests in
/// one process check their own thread's count; the process-wide one also counts the others'.
static LIVE_BY_THREAD: std::sync::Mutex<Vec<(std::thread::ThreadId, u64, u64)>> =
    std::sync::Mutex::new(Vec::new());

fn count_for_thread(t: std::thread::ThreadId, instances: i64, devices: i64) {
    let mut v = LIVE_BY_THREAD
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let i = match v.iter().position(|e| e.0 == t) {
        Some(i) => i,
        None => {
            v.push((t, 0, 0));
            v.len() - 1
        }
    };
    v[i].1 = v[i].1.saturating_add_signed(instances);
    v[i].2 = v[i].2.saturating_add_signed(devices);
    if v[i].1 == 0 && v[i].2 == 0 {
        v.swap_remove(i);
    }
}

/// (instances, devices) created on the calling thread and not yet destroyed (wherever they
/// are dropped): [`live_instances`] and [`live_devices`] for this thread's own contexts.
pub fn live_on_this_thread() -> (u64, u64) {
    let t = std::thread::current().id();
    LIVE_BY_THREAD
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .iter()
        .find(|e| e.0 == t)
        .map_or((0, 0), |e| (e.1, e.2))
}

/// The instance, its loader and its debug messenger. Destroyed after the device: the
/// device's owner [`DeviceCore`] holds it as a field, so it drops after the device.
struct InstanceCore {
    entry: ash::Entry,
    instance: ash::Instance,
    debug: Option<(ash::ext::debug_utils::Instance, vk::DebugUtilsMessengerEXT)>,
    /// The messenger's user data points into this counter; it outlives the messenger.
    validation: Arc<ValidationCounter>,
    /// The thread that created it (per-thread live counts).
    creator: std::thread::ThreadId,
}

impl InstanceCore {
    fn new(validation: bool, extensions: &[*const std::ffi::c_char]) -> Result<Self> {
        let entry = load_entry()?;
        let instance = create_instance(&entry, validation, extensions)?;
        LIVE_INSTANCES.fetch_add(1, Ordering::SeqCst);
        let creator = std::thread::current().id();
        count_for_thread(creator, 1, 0);
        Ok(Self {
            entry,
            instance,
            debug: None,
            validation: Arc::new(ValidationCounter::default()),
            creator,
        })
    }

    /// Installs the messenger that counts validation messages in `self.validation`.
    fn add_messenger(&mut self) -> Result<()> {
        let loader = ash::ext::debug_utils::Instance::new(&self.entry, &self.instance);
        let info = vk::DebugUtilsMessengerCreateInfoEXT::default()
            .message_severity(
                vk::DebugUtilsMessageSeverityFlagsEXT::ERROR
                    | vk::DebugUtilsMessageSeverityFlagsEXT::WARNING
                    | vk::DebugUtilsMessageSeverityFlagsEXT::INFO,
            )
            .message_type(
                vk::DebugUtilsMessageTypeFlagsEXT::GENERAL
                    | vk::DebugUtilsMessageTypeFlagsEXT::VALIDATION
                    | vk::DebugUtilsMessageTypeFlagsEXT::PERFORMANCE,
            )
            .pfn_user_callback(Some(debug_callback))
            .user_data(Arc::as_ptr(&self.validation) as *mut c_void);
        // SAFETY: the counter behind user_data lives in `self.validation`, which is dropped
        // after the messenger is destroyed (`InstanceCore::drop`).
        let m = unsafe { loader.create_debug_utils_messenger(&info, None) }
            .vk("vkCreateDebugUtilsMessengerEXT")?;
        self.debug = Some((loader, m));
        Ok(())
    }
}

impl Drop for InstanceCore {
    fn drop(&mut self) {
        // SAFETY: nothing created from the instance is alive: a device made from it is owned
        // by the `DeviceCore` that owns this value, and is destroyed before its fields drop.
        unsafe {
            if let Some((l, m)) = self.debug.take() {
                l.destroy_debug_utils_messenger(m, None);
            }
            self.instance.destroy_instance(None);
        }
        LIVE_INSTANCES.fetch_sub(1, Ordering::SeqCst);
        count_for_thread(self.creator, -1, 0);
    }
}

/// A logical device and the instance it belongs to (destroyed in that order).
struct DeviceCore {
    device: ash::Device,
    instance: InstanceCore,
    /// The thread that created it (per-thread live counts).
    creator: std::thread::ThreadId,
}

impl Drop for DeviceCore {
    fn drop(&mut self) {
        // SAFETY: every object made from the device is gone: each holds an `Arc<Core>`, and
        // `Core` (the owner of this value) destroys its own objects in its `Drop` first.
        unsafe {
            let _ = self.device.device_wait_idle();
            self.device.destroy_device(None);
        }
        LIVE_DEVICES.fetch_sub(1, Ordering::SeqCst);
        count_for_thread(self.creator, 0, -1);
    }
}

/// Live objects of one device, per kind.
#[derive(Debug, Default)]
pub(crate) struct Live {
    pub(crate) buffers: AtomicU64,
    pub(crate) images: AtomicU64,
    pub(crate) pipelines: AtomicU64,
    pub(crate) command_buffers: AtomicU64,
    /// Bytes of device memory held by live buffers and images.
    pub(crate) bytes: AtomicU64,
    /// Most bytes held at once since creation or the last [`Context::reset_peak_memory`].
    pub(crate) peak_bytes: AtomicU64,
}

impl Live {
    pub(crate) fn add(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::SeqCst);
    }
    pub(crate) fn sub(counter: &AtomicU64) {
        counter.fetch_sub(1, Ordering::SeqCst);
    }
}

/// The injectable failure point ([`Context::fail_after`]): a countdown of creations, −1 when
/// disarmed.
#[derive(Debug)]
struct FailPoint(AtomicI64);

impl FailPoint {
    fn disarmed() -> Self {
        Self(AtomicI64::new(-1))
    }
    fn arm(&self, n: u64) {
        self.0
            .store(i64::try_from(n).unwrap_or(i64::MAX), Ordering::SeqCst);
    }
    fn disarm(&self) -> bool {
        self.0.swap(-1, Ordering::SeqCst) >= 0
    }
    fn check(&self, what: &'static str) -> Result<()> {
        let prev = self
            .0
            .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |v| {
                (v >= 0).then(|| v - 1)
            });
        match prev {
            Ok(0) => Err(GpuError::Injected { what }),
            _ => Ok(()),
        }
    }
}

/// What every GPU object shares: the device, the allocator and the live-object counters.
///
/// Each buffer, image and pipeline holds an `Arc<Core>`, so the device outlives all of
/// them, and the instance (the last field) outlives the device. `Drop` frees the
/// context-level objects and the allocator; the fields then destroy the device and the
/// instance.
pub(crate) struct Core {
    allocator: ManuallyDrop<Mutex<Allocator>>,
    pub(crate) debug_device: Option<ash::ext::debug_utils::Device>,
    pub(crate) physical: vk::PhysicalDevice,
    pub(crate) queue: vk::Queue,
    pub(crate) queue_family: u32,
    pub(crate) command_pool: Mutex<vk::CommandPool>,
    pub(crate) sampler_linear: vk::Sampler,
    pub(crate) timestamps_supported: bool,
    pub(crate) info: DeviceInfo,
    pub(crate) live: Live,
    fail: FailPoint,
    /// Device-local buffers are treated as not host-visible ([`Context::stage_transfers`]).
    pub(crate) staged_only: AtomicBool,
    dev: DeviceCore,
}

impl Core {
    /// The logical device.
    pub(crate) fn device(&self) -> &ash::Device {
        &self.dev.device
    }

    /// The instance.
    pub(crate) fn instance(&self) -> &ash::Instance {
        &self.dev.instance.instance
    }

    /// The allocator.
    pub(crate) fn allocator(&self) -> Result<std::sync::MutexGuard<'_, Allocator>> {
        self.allocator
            .lock()
            .map_err(|_| GpuError::Usage("allocator mutex poisoned".into()))
    }

    /// Passes the failure point before creating `what`: fails there when
    /// [`Context::fail_after`] counted down to this creation.
    pub(crate) fn checkpoint(&self, what: &'static str) -> Result<()> {
        self.fail.check(what)
    }

    /// Gives a Vulkan object a debug name (no-op without validation).
    pub(crate) fn set_name<H: vk::Handle>(&self, handle: H, name: &str) {
        if let Some(d) = &self.debug_device {
            if let Ok(cname) = CString::new(name) {
                let info = vk::DebugUtilsObjectNameInfoEXT::default()
                    .object_handle(handle)
                    .object_name(&cname);
                // SAFETY: the handle belongs to this device; the name outlives the call.
                let _ = unsafe { d.set_debug_utils_object_name(&info) };
            }
        }
    }
}

impl Drop for Core {
    fn drop(&mut self) {
        // SAFETY: no other object of this device is alive (each holds an `Arc<Core>`); the
        // device is idle after the wait. Null handles (a failed `Context::new`) are no-ops.
        unsafe {
            let d = &self.dev.device;
            let _ = d.device_wait_idle();
            d.destroy_sampler(self.sampler_linear, None);
            if let Ok(pool) = self.command_pool.lock() {
                d.destroy_command_pool(*pool, None);
            }
            // The allocator frees its memory blocks in Drop and logs leaked allocations.
            ManuallyDrop::drop(&mut self.allocator);
        }
    }
}

/// The Vulkan device and everything that lives as long as it. Buffers, images and pipelines
/// made from it share its device (see the module docs) and free themselves when dropped.
pub struct Context {
    pub(crate) core: Arc<Core>,
}

fn version_string(v: u32) -> String {
    format!(
        "{}.{}.{}",
        vk::api_version_major(v),
        vk::api_version_minor(v),
        vk::api_version_patch(v)
    )
}

fn load_entry() -> Result<ash::Entry> {
    // SAFETY: loading the system Vulkan loader runs its initialisers; nothing else in voxmix
    // loads or unloads it concurrently.
    unsafe { ash::Entry::load() }.map_err(|e| GpuError::Loading(e.to_string()))
}

fn create_instance(
    entry: &ash::Entry,
    validation: bool,
    extra_extensions: &[*const std::ffi::c_char],
) -> Result<ash::Instance> {
    let app_name = c"voxmix";
    let app = vk::ApplicationInfo::default()
        .application_name(app_name)
        .application_version(1)
        .engine_name(app_name)
        .api_version(vk::API_VERSION_1_2);
    let mut layers: Vec<*const std::ffi::c_char> = Vec::new();
    let mut exts: Vec<*const std::ffi::c_char> = extra_extensions.to_vec();
    if validation {
        // SAFETY: plain query of the loader.
        let available = unsafe { entry.enumerate_instance_layer_properties() }
            .vk("vkEnumerateInstanceLayerProperties")?;
        let found = available.iter().any(|l| {
            l.layer_name_as_c_str()
                .map(|n| n == VALIDATION_LAYER)
                .unwrap_or(false)
        });
        if !found {
            return Err(GpuError::NoValidationLayer);
        }
        layers.push(VALIDATION_LAYER.as_ptr());
        exts.push(ash::ext::debug_utils::NAME.as_ptr());
    }
    let info = vk::InstanceCreateInfo::default()
        .application_info(&app)
        .enabled_layer_names(&layers)
        .enabled_extension_names(&exts);
    // SAFETY: the create-info and the strings it points to outlive the call.
    unsafe { entry.create_instance(&info, None) }.vk("vkCreateInstance")
}

fn query_info(instance: &ash::Instance, pd: vk::PhysicalDevice, index: usize) -> DeviceInfo {
    let mut subgroup = vk::PhysicalDeviceSubgroupProperties::default();
    let mut driver = vk::PhysicalDeviceDriverProperties::default();
    let mut props2 = vk::PhysicalDeviceProperties2::default()
        .push_next(&mut subgroup)
        .push_next(&mut driver);
    // SAFETY: `pd` came from this instance; the chained structs outlive the call.
    unsafe { instance.get_physical_device_properties2(pd, &mut props2) };
    let props = props2.properties;
    let mut f2 = vk::PhysicalDeviceFeatures2::default();
    // SAFETY: as above.
    unsafe { instance.get_physical_device_features2(pd, &mut f2) };
    // SAFETY: as above.
    let mem = unsafe { instance.get_physical_device_memory_properties(pd) };
    let mut device_local_heap = 0u64;
    for h in &mem.memory_heaps[..mem.memory_heap_count as usize] {
        if h.flags.contains(vk::MemoryHeapFlags::DEVICE_LOCAL) {
            device_local_heap = device_local_heap.max(h.size);
        }
    }
    let unified = mem.memory_types[..mem.memory_type_count as usize]
        .iter()
        .any(|t| {
            t.property_flags.contains(
                vk::MemoryPropertyFlags::DEVICE_LOCAL | vk::MemoryPropertyFlags::HOST_VISIBLE,
            )
        });
    let name = props
        .device_name_as_c_str()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let drv = format!(
        "{} {}",
        driver
            .driver_name_as_c_str()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        driver
            .driver_info_as_c_str()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    );
    let mut max_alloc = vk::PhysicalDeviceMaintenance3Properties::default();
    let mut p2b = vk::PhysicalDeviceProperties2::default().push_next(&mut max_alloc);
    // SAFETY: as above.
    unsafe { instance.get_physical_device_properties2(pd, &mut p2b) };
    let l = &props.limits;
    DeviceInfo {
        index,
        name,
        kind: DeviceKind::from_vk(props.device_type),
        driver: drv.trim().to_string(),
        api_version: version_string(props.api_version),
        subgroup_size: subgroup.subgroup_size.max(1),
        subgroup_arithmetic: subgroup
            .supported_stages
            .contains(vk::ShaderStageFlags::COMPUTE)
            && subgroup
                .supported_operations
                .contains(vk::SubgroupFeatureFlags::ARITHMETIC),
        max_storage_buffer_range: l.max_storage_buffer_range as u64,
        min_storage_buffer_offset_alignment: l.min_storage_buffer_offset_alignment,
        max_memory_allocation_size: max_alloc.max_memory_allocation_size,
        max_image_dimension_3d: l.max_image_dimension3_d,
        max_image_dimension_2d: l.max_image_dimension2_d,
        max_compute_shared_memory: l.max_compute_shared_memory_size,
        max_compute_workgroup_invocations: l.max_compute_work_group_invocations,
        max_compute_workgroup_count: l.max_compute_work_group_count,
        max_push_constants_size: l.max_push_constants_size,
        timestamp_period_ns: l.timestamp_period as f64,
        device_local_heap,
        unified_memory: unified,
        shader_float64: f2.features.shader_float64 == vk::TRUE,
    }
}

/// Lists the physical devices with their limits, in instance order.
///
/// # Errors
/// Loader or instance creation failures.
pub fn list_devices() -> Result<Vec<DeviceInfo>> {
    let entry = load_entry()?;
    let instance = create_instance(&entry, false, &[])?;
    // SAFETY: the instance is valid until destroyed below.
    let pds = unsafe { instance.enumerate_physical_devices() }.vk("vkEnumeratePhysicalDevices");
    let out = pds.map(|pds| {
        pds.iter()
            .enumerate()
            .map(|(i, &pd)| query_info(&instance, pd, i))
            .collect()
    });
    // SAFETY: nothing created from this instance is alive any more.
    unsafe { instance.destroy_instance(None) };
    out
}

fn pick_device(infos: &[DeviceInfo], requested: Option<usize>) -> Result<usize> {
    if let Some(i) = requested {
        return if i < infos.len() {
            Ok(i)
        } else {
            Err(GpuError::NoDevice(format!(
                "device index {i} requested but only {} device(s) exist (see `voxmix devices`)",
                infos.len()
            )))
        };
    }
    infos
        .iter()
        .max_by_key(|d| (d.kind, std::cmp::Reverse(d.index)))
        .map(|d| d.index)
        .ok_or_else(|| GpuError::NoDevice("the Vulkan loader reports no physical device".into()))
}

impl Context {
    /// Opens the best (or the requested) device with a compute queue.
    ///
    /// # Errors
    /// Missing loader, layer, device, or a device without Vulkan 1.2 / subgroup arithmetic.
    pub fn new(opts: &GpuOptions) -> Result<Self> {
        Self::open(opts, FailPoint::disarmed(), &[])
    }

    /// Like [`Context::new`], for a window: the instance also enables `instance_extensions`
    /// (the surface extensions the window system needs) and the device `VK_KHR_swapchain`.
    ///
    /// # Errors
    /// As [`Context::new`]; a device without `VK_KHR_swapchain`.
    pub fn new_presenting(
        opts: &GpuOptions,
        instance_extensions: &[*const std::ffi::c_char],
    ) -> Result<Self> {
        Self::open(opts, FailPoint::disarmed(), instance_extensions)
    }

    /// As [`Context::new`], with the failure point armed ([`Context::fail_after`]) from the
    /// start, so that the creations inside `new` (messenger, device, allocator, command pool,
    /// sampler) can fail. For tests of the error paths.
    ///
    /// # Errors
    /// As [`Context::new`], and [`GpuError::Injected`].
    pub fn new_failing_after(opts: &GpuOptions, n: u64) -> Result<Self> {
        let fail = FailPoint::disarmed();
        fail.arm(n);
        Self::open(opts, fail, &[])
    }

    fn open(
        opts: &GpuOptions,
        fail: FailPoint,
        instance_extensions: &[*const std::ffi::c_char],
    ) -> Result<Self> {
        let present = !instance_extensions.is_empty();
        // Each stage owns what was created before it, so an error anywhere drops (destroys)
        // exactly what exists, in reverse order.
        let mut inst = InstanceCore::new(opts.validation, instance_extensions)?;
        if opts.validation {
            fail.check("debug messenger")?;
            inst.add_messenger()?;
        }
        let requested = opts.device_index.or_else(|| {
            std::env::var("VOXMIX_DEVICE")
                .ok()
                .and_then(|s| s.trim().parse::<usize>().ok())
        });
        // SAFETY: valid instance.
        let pds = unsafe { inst.instance.enumerate_physical_devices() }
            .vk("vkEnumeratePhysicalDevices")?;
        let infos: Vec<DeviceInfo> = pds
            .iter()
            .enumerate()
            .map(|(i, &pd)| query_info(&inst.instance, pd, i))
            .collect();
        let chosen = pick_device(&infos, requested)?;
        let info = infos[chosen].clone();
        let physical = pds[chosen];
        fail.check("device")?;
        let (device, queue_family, queue) =
            create_device(&inst.instance, physical, &info, present)?;
        LIVE_DEVICES.fetch_add(1, Ordering::SeqCst);
        let creator = std::thread::current().id();
        count_for_thread(creator, 0, 1);
        let debug_device = inst
            .debug
            .is_some()
            .then(|| ash::ext::debug_utils::Device::new(&inst.instance, &device));
        let dev = DeviceCore {
            device,
            instance: inst,
            creator,
        };
        fail.check("allocator")?;
        let mut debug_settings = gpu_allocator::AllocatorDebugSettings::default();
        debug_settings.log_leaks_on_shutdown = true;
        let allocator = Allocator::new(&AllocatorCreateDesc {
            instance: dev.instance.instance.clone(),
            device: dev.device.clone(),
            physical_device: physical,
            debug_settings,
            buffer_device_address: false,
            allocation_sizes: gpu_allocator::AllocationSizes::default(),
        })
        .map_err(|source| GpuError::Alloc {
            name: "allocator".into(),
            bytes: 0,
            source,
        })?;
        // SAFETY: `physical` belongs to the instance.
        let families = unsafe {
            dev.instance
                .instance
                .get_physical_device_queue_family_properties(physical)
        };
        let timestamps_supported = families[queue_family as usize].timestamp_valid_bits > 0
            && info.timestamp_period_ns > 0.0;
        let mut core = Core {
            allocator: ManuallyDrop::new(Mutex::new(allocator)),
            debug_device,
            physical,
            queue,
            queue_family,
            command_pool: Mutex::new(vk::CommandPool::null()),
            sampler_linear: vk::Sampler::null(),
            timestamps_supported,
            info,
            live: Live::default(),
            fail,
            staged_only: AtomicBool::new(false),
            dev,
        };
        core.checkpoint("command pool")?;
        let pool_info = vk::CommandPoolCreateInfo::default()
            .queue_family_index(queue_family)
            .flags(
                vk::CommandPoolCreateFlags::RESET_COMMAND_BUFFER
                    | vk::CommandPoolCreateFlags::TRANSIENT,
            );
        // SAFETY: valid device.
        let pool = unsafe { core.device().create_command_pool(&pool_info, None) }
            .vk("vkCreateCommandPool")?;
        core.command_pool = Mutex::new(pool);
        core.checkpoint("sampler")?;
        let sampler_info = vk::SamplerCreateInfo::default()
            .mag_filter(vk::Filter::LINEAR)
            .min_filter(vk::Filter::LINEAR)
            .mipmap_mode(vk::SamplerMipmapMode::NEAREST)
            .address_mode_u(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .address_mode_v(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .address_mode_w(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .max_lod(0.0);
        // SAFETY: valid device.
        core.sampler_linear =
            unsafe { core.device().create_sampler(&sampler_info, None) }.vk("vkCreateSampler")?;
        core.set_name(core.sampler_linear, "sampler: linear clamp-to-edge");
        log::info!("using Vulkan device {}", core.info.summary());
        Ok(Self {
            core: Arc::new(core),
        })
    }

    /// The Vulkan loader entry (presentation: surface creation).
    pub(crate) fn entry(&self) -> &ash::Entry {
        &self.core.dev.instance.entry
    }
    /// The instance (presentation).
    pub(crate) fn instance(&self) -> &ash::Instance {
        self.core.instance()
    }
    /// The logical device (presentation and the egui painter).
    pub(crate) fn device(&self) -> &ash::Device {
        self.core.device()
    }
    /// The physical device.
    pub(crate) fn physical(&self) -> vk::PhysicalDevice {
        self.core.physical
    }
    /// The one queue.
    pub(crate) fn queue(&self) -> vk::Queue {
        self.core.queue
    }

    /// The device in use and its limits.
    pub fn info(&self) -> &DeviceInfo {
        &self.core.info
    }

    /// The validation-message counter (all zero when validation is off).
    pub fn validation(&self) -> &ValidationCounter {
        &self.core.dev.instance.validation
    }

    /// A handle on the validation-message counter that stays readable after the context is
    /// dropped: the layer reports objects still alive when the device is destroyed.
    pub fn validation_handle(&self) -> Arc<ValidationCounter> {
        Arc::clone(&self.core.dev.instance.validation)
    }

    /// True when validation was enabled at creation.
    pub fn validation_enabled(&self) -> bool {
        self.core.dev.instance.debug.is_some()
    }

    /// Buffers and images alive on this device.
    pub fn live_resources(&self) -> u64 {
        self.live_buffers() + self.live_images()
    }

    /// Buffers alive on this device.
    pub fn live_buffers(&self) -> u64 {
        self.core.live.buffers.load(Ordering::SeqCst)
    }

    /// Images alive on this device.
    pub fn live_images(&self) -> u64 {
        self.core.live.images.load(Ordering::SeqCst)
    }

    /// Compute pipelines alive on this device.
    pub fn live_pipelines(&self) -> u64 {
        self.core.live.pipelines.load(Ordering::SeqCst)
    }

    /// Command buffers allocated and not yet freed.
    pub fn live_command_buffers(&self) -> u64 {
        self.core.live.command_buffers.load(Ordering::SeqCst)
    }

    /// Bytes of device memory the live buffers and images hold now.
    pub fn device_bytes(&self) -> u64 {
        self.core.live.bytes.load(Ordering::SeqCst)
    }

    /// Most bytes of device memory held at once since the context was created or
    /// [`Context::reset_peak_memory`] last ran.
    pub fn peak_device_bytes(&self) -> u64 {
        self.core.live.peak_bytes.load(Ordering::SeqCst)
    }

    /// Starts a new peak of [`Context::peak_device_bytes`] at what is held now.
    pub fn reset_peak_memory(&self) {
        let now = self.device_bytes();
        self.core.live.peak_bytes.store(now, Ordering::SeqCst);
    }

    /// Allocations the allocator still holds (0 once every buffer and image is dropped).
    pub fn live_allocations(&self) -> usize {
        self.core
            .allocator()
            .map(|a| a.generate_report().allocations.len())
            .unwrap_or(usize::MAX)
    }

    /// Queue family of the compute queue (the viewer presents from it).
    pub fn queue_family(&self) -> u32 {
        self.core.queue_family
    }

    /// Whether GPU timestamps are available on the compute queue.
    pub fn timestamps_supported(&self) -> bool {
        self.core.timestamps_supported
    }

    /// Arms the failure point: the `n`-th following creation (0: the next) of a buffer,
    /// image, pipeline, descriptor pool or set, command buffer, query pool or fence — or of
    /// one of their parts: memory, view, shader module, layouts — fails with
    /// [`GpuError::Injected`]. It fires once. For tests of the error paths.
    pub fn fail_after(&self, n: u64) {
        self.core.fail.arm(n);
    }

    /// With `on`, device-local buffers are used as if they were not host-visible, so that
    /// uploads and readbacks take the staged path of discrete GPUs on a unified-memory device
    /// too (tests of that path).
    pub fn stage_transfers(&self, on: bool) {
        self.core.staged_only.store(on, Ordering::SeqCst);
    }

    /// Disarms the failure point; true when it was armed and had not fired yet.
    pub fn clear_failure(&self) -> bool {
        self.core.fail.disarm()
    }

    /// Blocks until the device is idle (teardown and load-time setup only).
    ///
    /// # Errors
    /// Device loss.
    pub fn wait_idle(&self) -> Result<()> {
        // SAFETY: valid device; callers hold no queue submission locks.
        unsafe { self.core.device().device_wait_idle() }.vk("vkDeviceWaitIdle")
    }
}

impl Drop for Context {
    fn drop(&mut self) {
        // Objects still alive keep the device (through their `Arc<Core>`) until they drop;
        // the device and instance are destroyed with the last of them.
        let _ = self.wait_idle();
        let live = self.live_resources() + self.live_pipelines();
        if live != 0 {
            log::debug!("gpu: {live} object(s) outlive their context; the device waits for them");
        }
    }
}

fn create_device(
    instance: &ash::Instance,
    physical: vk::PhysicalDevice,
    info: &DeviceInfo,
    present: bool,
) -> Result<(ash::Device, u32, vk::Queue)> {
    // SAFETY: `physical` belongs to `instance`.
    let api = unsafe { instance.get_physical_device_properties(physical) }.api_version;
    if vk::api_version_major(api) == 1 && vk::api_version_minor(api) < 2 {
        return Err(GpuError::Unsupported {
            device: info.name.clone(),
            what: format!(
                "Vulkan {} < 1.2 (SPIR-V 1.5 shaders need 1.2)",
                info.api_version
            ),
        });
    }
    if !info.subgroup_arithmetic {
        return Err(GpuError::Unsupported {
            device: info.name.clone(),
            what: "no subgroup arithmetic in compute shaders (needed by the EM reductions)".into(),
        });
    }
    // SAFETY: as above.
    let families = unsafe { instance.get_physical_device_queue_family_properties(physical) };
    // Prefer a family with graphics+compute (the viewer presents from it), else any compute.
    let family = families
        .iter()
        .position(|f| {
            f.queue_flags
                .contains(vk::QueueFlags::COMPUTE | vk::QueueFlags::GRAPHICS)
        })
        .or_else(|| {
            families
                .iter()
                .position(|f| f.queue_flags.contains(vk::QueueFlags::COMPUTE))
        })
        .ok_or_else(|| GpuError::Unsupported {
            device: info.name.clone(),
            what: "no compute queue".into(),
        })? as u32;
    let prio = [1.0f32];
    let qinfo = vk::DeviceQueueCreateInfo::default()
        .queue_family_index(family)
        .queue_priorities(&prio);
    // SAFETY: as above.
    let supported = unsafe { instance.get_physical_device_features(physical) };
    let features = vk::PhysicalDeviceFeatures::default()
        .shader_float64(info.shader_float64)
        .shader_int64(supported.shader_int64 == vk::TRUE);
    let device_exts = if present {
        vec![ash::khr::swapchain::NAME.as_ptr()]
    } else {
        Vec::new()
    };
    let dinfo = vk::DeviceCreateInfo::default()
        .queue_create_infos(std::slice::from_ref(&qinfo))
        .enabled_extension_names(&device_exts)
        .enabled_features(&features);
    // SAFETY: create-info chain outlives the call.
    let device = unsafe { instance.create_device(physical, &dinfo, None) }.vk("vkCreateDevice")?;
    // SAFETY: family/index were requested above.
    let queue = unsafe { device.get_device_queue(family, 0) };
    Ok((device, family, queue))
}
