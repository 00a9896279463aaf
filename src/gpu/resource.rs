//! Named buffers and images that free themselves.
//!
//! A [`Buffer`] or [`Image`] holds its handle, its allocation, its name and a share of the
//! device ([`Core`]); dropping it destroys the handle and returns the memory, so the device
//! outlives every resource and no caller writes cleanup code. The device counts live
//! buffers and images so tests can assert that nothing leaked.

use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::Arc;

use ash::vk;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};
use gpu_allocator::MemoryLocation;

use super::context::{Context, Core, Live};
use super::error::{GpuError, Result, VkCtx};

/// Where a buffer lives, named for its intent.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum MemLoc {
    /// Device-local; written by shaders or by staged uploads.
    GpuOnly,
    /// Host-visible, written by the CPU each use (staging, small parameters).
    Upload,
    /// Host-visible and cached, read back by the CPU.
    Readback,
}

/// Description of a buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct BufferDesc {
    /// Size in bytes (> 0).
    pub size: u64,
    /// Memory location.
    pub loc: MemLoc,
}

impl BufferDesc {
    /// A device-local storage buffer.
    pub fn gpu_only(size: u64) -> Self {
        Self {
            size,
            loc: MemLoc::GpuOnly,
        }
    }
    /// A host-visible upload buffer.
    pub fn upload(size: u64) -> Self {
        Self {
            size,
            loc: MemLoc::Upload,
        }
    }
    /// A host-visible readback buffer.
    pub fn readback(size: u64) -> Self {
        Self {
            size,
            loc: MemLoc::Readback,
        }
    }
}

/// A storage buffer. Freed (memory and handle) when dropped; the caller guarantees the GPU
/// no longer uses it then, which holds in voxmix because every submission is waited for
/// inside [`crate::gpu::Recorder::submit`].
pub struct Buffer {
    core: Arc<Core>,
    pub(crate) raw: vk::Buffer,
    pub(crate) allocation: Option<Allocation>,
    pub(crate) desc: BufferDesc,
    pub(crate) name: String,
}

impl Buffer {
    /// Size in bytes.
    pub fn size(&self) -> u64 {
        self.desc.size
    }
    /// Debug name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// Mapped bytes when the memory is host-visible (always for Upload/Readback; for GpuOnly
    /// on unified-memory devices such as lavapipe, unless [`Context::stage_transfers`]).
    pub fn mapped(&self) -> Option<&[u8]> {
        if self.staged_only() {
            return None;
        }
        self.allocation
            .as_ref()
            .and_then(|a| a.mapped_slice())
            .map(|s| &s[..self.desc.size as usize])
    }
    /// Mutable mapped bytes, as [`Buffer::mapped`].
    ///
    /// The caller must not write while the GPU may be reading the buffer; voxmix only writes
    /// mapped memory between submissions (every submission waits on its fence).
    pub fn mapped_mut(&mut self) -> Option<&mut [u8]> {
        if self.staged_only() {
            return None;
        }
        let n = self.desc.size as usize;
        self.allocation
            .as_mut()
            .and_then(|a| a.mapped_slice_mut())
            .map(|s| &mut s[..n])
    }
}

impl Buffer {
    fn staged_only(&self) -> bool {
        self.desc.loc == MemLoc::GpuOnly && self.core.staged_only.load(Ordering::SeqCst)
    }
}

impl Drop for Buffer {
    fn drop(&mut self) {
        // SAFETY: the buffer is idle (see the type docs) and destroyed once, before its memory
        // returns to the allocator.
        unsafe { self.core.device().destroy_buffer(self.raw, None) };
        if let Some(a) = self.allocation.take() {
            free_allocation(&self.core, a, &self.name);
        }
        Live::sub(&self.core.live.buffers);
    }
}

/// Pixel format of an image.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Format {
    /// Two 16-bit unsigned normalized channels (features for sampling).
    Rg16Unorm,
    /// Two 32-bit float channels.
    Rg32Float,
    /// Four 16-bit unsigned normalized channels (features with a validity channel).
    Rgba16Unorm,
    /// Four 32-bit float channels (render targets).
    Rgba32Float,
    /// One 32-bit float channel.
    R32Float,
}

impl Format {
    pub(crate) fn vk(self) -> vk::Format {
        match self {
            Self::Rg16Unorm => vk::Format::R16G16_UNORM,
            Self::Rg32Float => vk::Format::R32G32_SFLOAT,
            Self::Rgba16Unorm => vk::Format::R16G16B16A16_UNORM,
            Self::Rgba32Float => vk::Format::R32G32B32A32_SFLOAT,
            Self::R32Float => vk::Format::R32_SFLOAT,
        }
    }
    /// Bytes per texel.
    pub fn texel_size(self) -> u64 {
        match self {
            Self::Rg16Unorm | Self::R32Float => 4,
            Self::Rg32Float | Self::Rgba16Unorm => 8,
            Self::Rgba32Float => 16,
        }
    }
}

/// How an image is used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum ImageUsage {
    /// Sampled with the linear clamp-to-edge sampler (3D feature volumes).
    Sampled,
    /// Written as a storage image (render targets).
    Storage,
}

/// Description of a 2D or 3D image.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ImageDesc {
    /// Extent; depth 1 makes a 2D image.
    pub extent: [u32; 3],
    /// Texel format.
    pub format: Format,
    /// Usage.
    pub usage: ImageUsage,
}

/// A 2D/3D image with its view. Freed when dropped, as a [`Buffer`].
pub struct Image {
    core: Arc<Core>,
    pub(crate) raw: vk::Image,
    pub(crate) view: vk::ImageView,
    pub(crate) allocation: Option<Allocation>,
    pub(crate) desc: ImageDesc,
    pub(crate) name: String,
    /// Layout at the end of everything recorded so far (recorders submit in order); shared
    /// with the recorders that transition it, which put it back when they are dropped
    /// unsubmitted.
    pub(crate) layout: Arc<TrackedLayout>,
}

/// The tracked layout of an image (a `vk::ImageLayout` value).
#[derive(Debug)]
pub(crate) struct TrackedLayout(AtomicI32);

impl TrackedLayout {
    pub(crate) fn get(&self) -> vk::ImageLayout {
        vk::ImageLayout::from_raw(self.0.load(Ordering::SeqCst))
    }
    pub(crate) fn set(&self, l: vk::ImageLayout) {
        self.0.store(l.as_raw(), Ordering::SeqCst);
    }
}

impl Image {
    /// Extent.
    pub fn extent(&self) -> [u32; 3] {
        self.desc.extent
    }
    /// Description.
    pub fn desc(&self) -> ImageDesc {
        self.desc
    }
    /// Debug name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

impl Drop for Image {
    fn drop(&mut self) {
        // SAFETY: idle image and view (see [`Buffer`]), destroyed once; null handles of a
        // half-built image are no-ops.
        unsafe {
            self.core.device().destroy_image_view(self.view, None);
            self.core.device().destroy_image(self.raw, None);
        }
        if let Some(a) = self.allocation.take() {
            free_allocation(&self.core, a, &self.name);
        }
        Live::sub(&self.core.live.images);
    }
}

impl Context {
    /// Creates a named storage buffer.
    ///
    /// # Errors
    /// Zero size, size above the device's allocation limit, or out of memory.
    pub fn create_buffer(&self, desc: BufferDesc, name: &str) -> Result<Buffer> {
        if desc.size == 0 {
            return Err(GpuError::Usage(format!("buffer `{name}` of size 0")));
        }
        if desc.size > self.info().max_memory_allocation_size {
            return Err(GpuError::Limit {
                name: name.into(),
                what: "maxMemoryAllocationSize",
                needed: desc.size,
                limit: self.info().max_memory_allocation_size,
            });
        }
        let core = &self.core;
        let usage = vk::BufferUsageFlags::STORAGE_BUFFER
            | vk::BufferUsageFlags::TRANSFER_SRC
            | vk::BufferUsageFlags::TRANSFER_DST;
        let info = vk::BufferCreateInfo::default()
            .size(desc.size)
            .usage(usage)
            .sharing_mode(vk::SharingMode::EXCLUSIVE);
        core.checkpoint("buffer")?;
        // SAFETY: valid device and create-info.
        let raw = unsafe { core.device().create_buffer(&info, None) }.vk("vkCreateBuffer")?;
        // From here on, dropping `buf` on an error path frees what exists.
        Live::add(&core.live.buffers);
        let mut buf = Buffer {
            core: Arc::clone(core),
            raw,
            allocation: None,
            desc,
            name: name.to_string(),
        };
        // SAFETY: `raw` was just created on this device.
        let requirements = unsafe { core.device().get_buffer_memory_requirements(raw) };
        let location = match desc.loc {
            MemLoc::GpuOnly => MemoryLocation::GpuOnly,
            MemLoc::Upload => MemoryLocation::CpuToGpu,
            MemLoc::Readback => MemoryLocation::GpuToCpu,
        };
        core.checkpoint("buffer memory")?;
        let alloc = buf
            .allocation
            .insert(allocate(core, name, requirements, location, true)?);
        // SAFETY: memory and offset come from an allocation satisfying `requirements`.
        unsafe {
            core.device()
                .bind_buffer_memory(raw, alloc.memory(), alloc.offset())
        }
        .vk("vkBindBufferMemory")?;
        core.set_name(raw, name);
        Ok(buf)
    }

    /// Creates a named image (2D when depth is 1) with a view.
    ///
    /// # Errors
    /// Extent beyond device limits, unsupported format, or out of memory.
    pub fn create_image(&self, desc: ImageDesc, name: &str) -> Result<Image> {
        let [w, h, d] = desc.extent;
        if w == 0 || h == 0 || d == 0 {
            return Err(GpuError::Usage(format!(
                "image `{name}` has a zero extent {:?}",
                desc.extent
            )));
        }
        let is3d = d > 1;
        let lim = if is3d {
            self.info().max_image_dimension_3d
        } else {
            self.info().max_image_dimension_2d
        };
        let biggest = w.max(h).max(d);
        if biggest > lim {
            return Err(GpuError::Limit {
                name: name.into(),
                what: if is3d {
                    "maxImageDimension3D"
                } else {
                    "maxImageDimension2D"
                },
                needed: biggest as u64,
                limit: lim as u64,
            });
        }
        let core = &self.core;
        let usage = match desc.usage {
            ImageUsage::Sampled => vk::ImageUsageFlags::SAMPLED | vk::ImageUsageFlags::TRANSFER_DST,
            ImageUsage::Storage => {
                vk::ImageUsageFlags::STORAGE
                    | vk::ImageUsageFlags::TRANSFER_SRC
                    | vk::ImageUsageFlags::TRANSFER_DST
            }
        };
        let fmt = desc.format.vk();
        // SAFETY: plain query.
        let fprops = unsafe {
            core.instance()
                .get_physical_device_format_properties(core.physical, fmt)
        };
        let need = match desc.usage {
            ImageUsage::Sampled => {
                vk::FormatFeatureFlags::SAMPLED_IMAGE
                    | vk::FormatFeatureFlags::SAMPLED_IMAGE_FILTER_LINEAR
            }
            ImageUsage::Storage => vk::FormatFeatureFlags::STORAGE_IMAGE,
        };
        if !fprops.optimal_tiling_features.contains(need) {
            return Err(GpuError::Unsupported {
                device: self.info().name.clone(),
                what: format!("format {fmt:?} lacks {need:?} for image `{name}`"),
            });
        }
        let ty = if is3d {
            vk::ImageType::TYPE_3D
        } else {
            vk::ImageType::TYPE_2D
        };
        let info = vk::ImageCreateInfo::default()
            .image_type(ty)
            .format(fmt)
            .extent(vk::Extent3D {
                width: w,
                height: h,
                depth: d,
            })
            .mip_levels(1)
            .array_layers(1)
            .samples(vk::SampleCountFlags::TYPE_1)
            .tiling(vk::ImageTiling::OPTIMAL)
            .usage(usage)
            .sharing_mode(vk::SharingMode::EXCLUSIVE)
            .initial_layout(vk::ImageLayout::UNDEFINED);
        core.checkpoint("image")?;
        // SAFETY: valid device and create-info.
        let raw = unsafe { core.device().create_image(&info, None) }.vk("vkCreateImage")?;
        // From here on, dropping `img` on an error path frees what exists.
        Live::add(&core.live.images);
        let mut img = Image {
            core: Arc::clone(core),
            raw,
            view: vk::ImageView::null(),
            allocation: None,
            desc,
            name: name.to_string(),
            layout: Arc::new(TrackedLayout(AtomicI32::new(
                vk::ImageLayout::UNDEFINED.as_raw(),
            ))),
        };
        // SAFETY: `raw` was just created.
        let requirements = unsafe { core.device().get_image_memory_requirements(raw) };
        core.checkpoint("image memory")?;
        let alloc = img.allocation.insert(allocate(
            core,
            name,
            requirements,
            MemoryLocation::GpuOnly,
            false,
        )?);
        // SAFETY: allocation satisfies the requirements.
        unsafe {
            core.device()
                .bind_image_memory(raw, alloc.memory(), alloc.offset())
        }
        .vk("vkBindImageMemory")?;
        let vty = if is3d {
            vk::ImageViewType::TYPE_3D
        } else {
            vk::ImageViewType::TYPE_2D
        };
        let vinfo = vk::ImageViewCreateInfo::default()
            .image(raw)
            .view_type(vty)
            .format(fmt)
            .subresource_range(color_range());
        core.checkpoint("image view")?;
        // SAFETY: valid image with bound memory.
        img.view =
            unsafe { core.device().create_image_view(&vinfo, None) }.vk("vkCreateImageView")?;
        core.set_name(raw, name);
        core.set_name(img.view, &format!("{name} (view)"));
        Ok(img)
    }
}

/// Allocates memory for a resource, naming it for leak reports.
fn allocate(
    core: &Core,
    name: &str,
    requirements: vk::MemoryRequirements,
    location: MemoryLocation,
    linear: bool,
) -> Result<Allocation> {
    let a = core
        .allocator()?
        .allocate(&AllocationCreateDesc {
            name,
            requirements,
            location,
            linear,
            allocation_scheme: AllocationScheme::GpuAllocatorManaged,
        })
        .map_err(|source| GpuError::Alloc {
            name: name.into(),
            bytes: requirements.size,
            source,
        })?;
    let now = core.live.bytes.fetch_add(a.size(), Ordering::SeqCst) + a.size();
    core.live.peak_bytes.fetch_max(now, Ordering::SeqCst);
    Ok(a)
}

/// Returns an allocation to the allocator (logs, never fails: used on teardown paths).
fn free_allocation(core: &Core, a: Allocation, name: &str) {
    core.live.bytes.fetch_sub(a.size(), Ordering::SeqCst);
    match core.allocator() {
        Ok(mut al) => {
            if let Err(e) = al.free(a) {
                log::error!("gpu: freeing `{name}` failed: {e}");
            }
        }
        Err(e) => log::error!("gpu: freeing `{name}` failed: {e}"),
    }
}

/// A barrier moving the whole colour image `image` from `old` to `new`, making `src` writes
/// available to `dst` accesses (no queue family transfer).
pub(crate) fn color_barrier(
    image: vk::Image,
    (old, src): (vk::ImageLayout, vk::AccessFlags),
    (new, dst): (vk::ImageLayout, vk::AccessFlags),
) -> vk::ImageMemoryBarrier<'static> {
    vk::ImageMemoryBarrier::default()
        .src_access_mask(src)
        .dst_access_mask(dst)
        .old_layout(old)
        .new_layout(new)
        .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
        .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
        .image(image)
        .subresource_range(color_range())
}

/// Records one image memory barrier from `src` stages to `dst` stages.
///
/// # Safety
/// `cmd` is a command buffer of `d` in the recording state, outside a render pass, and the
/// barrier's image is alive.
pub(crate) unsafe fn image_barrier(
    d: &ash::Device,
    cmd: vk::CommandBuffer,
    src: vk::PipelineStageFlags,
    dst: vk::PipelineStageFlags,
    barrier: vk::ImageMemoryBarrier<'_>,
) {
    // SAFETY: the caller's contract.
    unsafe {
        d.cmd_pipeline_barrier(
            cmd,
            src,
            dst,
            vk::DependencyFlags::empty(),
            &[],
            &[],
            &[barrier],
        );
    }
}

pub(crate) fn color_range() -> vk::ImageSubresourceRange {
    vk::ImageSubresourceRange {
        aspect_mask: vk::ImageAspectFlags::COLOR,
        base_mip_level: 0,
        level_count: 1,
        base_array_layer: 0,
        layer_count: 1,
    }
}
