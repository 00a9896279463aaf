//! Named buffers and images with explicit lifetimes.
//!
//! A [`Buffer`] or [`Image`] holds its handle, its allocation and its name but not the
//! device: it is freed with [`Context::destroy_buffer`] / [`Context::destroy_image`]. A debug
//! build logs an error if one is dropped without being destroyed, and the context counts
//! live resources so tests can assert that nothing leaked.

use ash::vk;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme};
use gpu_allocator::MemoryLocation;

use super::context::Context;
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

/// A storage buffer. Destroy with [`Context::destroy_buffer`].
pub struct Buffer {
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
    /// on unified-memory devices such as lavapipe).
    pub fn mapped(&self) -> Option<&[u8]> {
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
        let n = self.desc.size as usize;
        self.allocation
            .as_mut()
            .and_then(|a| a.mapped_slice_mut())
            .map(|s| &mut s[..n])
    }
}

impl Drop for Buffer {
    fn drop(&mut self) {
        if self.allocation.is_some() && cfg!(debug_assertions) {
            log::error!(
                "gpu: buffer `{}` dropped without Context::destroy_buffer (leak)",
                self.name
            );
        }
    }
}

/// Pixel format of an image.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Format {
    /// Two 16-bit unsigned normalized channels (features for sampling).
    Rg16Unorm,
    /// Two 32-bit float channels.
    Rg32Float,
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
            Self::Rgba32Float => vk::Format::R32G32B32A32_SFLOAT,
            Self::R32Float => vk::Format::R32_SFLOAT,
        }
    }
    /// Bytes per texel.
    pub fn texel_size(self) -> u64 {
        match self {
            Self::Rg16Unorm | Self::R32Float => 4,
            Self::Rg32Float => 8,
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

/// A 2D/3D image with its view. Destroy with [`Context::destroy_image`].
pub struct Image {
    pub(crate) raw: vk::Image,
    pub(crate) view: vk::ImageView,
    pub(crate) allocation: Option<Allocation>,
    pub(crate) desc: ImageDesc,
    pub(crate) name: String,
    /// Layout at the end of everything recorded so far (recorders submit in order).
    pub(crate) layout: std::cell::Cell<vk::ImageLayout>,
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
        if self.allocation.is_some() && cfg!(debug_assertions) {
            log::error!(
                "gpu: image `{}` dropped without Context::destroy_image (leak)",
                self.name
            );
        }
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
        let usage = vk::BufferUsageFlags::STORAGE_BUFFER
            | vk::BufferUsageFlags::TRANSFER_SRC
            | vk::BufferUsageFlags::TRANSFER_DST;
        let info = vk::BufferCreateInfo::default()
            .size(desc.size)
            .usage(usage)
            .sharing_mode(vk::SharingMode::EXCLUSIVE);
        // SAFETY: valid device and create-info.
        let raw = unsafe { self.device.create_buffer(&info, None) }.vk("vkCreateBuffer")?;
        // SAFETY: `raw` was just created on this device.
        let requirements = unsafe { self.device.get_buffer_memory_requirements(raw) };
        let location = match desc.loc {
            MemLoc::GpuOnly => MemoryLocation::GpuOnly,
            MemLoc::Upload => MemoryLocation::CpuToGpu,
            MemLoc::Readback => MemoryLocation::GpuToCpu,
        };
        let alloc = match self.allocate(name, requirements, location, true) {
            Ok(a) => a,
            Err(e) => {
                // SAFETY: the buffer has no memory bound and is not in use.
                unsafe { self.device.destroy_buffer(raw, None) };
                return Err(e);
            }
        };
        // SAFETY: memory and offset come from an allocation satisfying `requirements`.
        let bound = unsafe {
            self.device
                .bind_buffer_memory(raw, alloc.memory(), alloc.offset())
        };
        if let Err(e) = bound.vk("vkBindBufferMemory") {
            self.free_allocation(alloc, name);
            // SAFETY: unbound, unused buffer.
            unsafe { self.device.destroy_buffer(raw, None) };
            return Err(e);
        }
        self.set_name(raw, name);
        self.live_resources
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Ok(Buffer {
            raw,
            allocation: Some(alloc),
            desc,
            name: name.to_string(),
        })
    }

    /// Destroys a buffer. The caller guarantees the GPU no longer uses it (every submission
    /// in voxmix is waited for before its results are read).
    pub fn destroy_buffer(&self, mut buf: Buffer) {
        if let Some(a) = buf.allocation.take() {
            self.free_allocation(a, &buf.name);
            // SAFETY: the buffer is idle (see above) and destroyed once.
            unsafe { self.device.destroy_buffer(buf.raw, None) };
            self.live_resources
                .fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
        }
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
            self.instance
                .get_physical_device_format_properties(self.physical, fmt)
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
        // SAFETY: valid device and create-info.
        let raw = unsafe { self.device.create_image(&info, None) }.vk("vkCreateImage")?;
        // SAFETY: `raw` was just created.
        let requirements = unsafe { self.device.get_image_memory_requirements(raw) };
        let alloc = match self.allocate(name, requirements, MemoryLocation::GpuOnly, false) {
            Ok(a) => a,
            Err(e) => {
                // SAFETY: unbound, unused image.
                unsafe { self.device.destroy_image(raw, None) };
                return Err(e);
            }
        };
        // SAFETY: allocation satisfies the requirements.
        let bound = unsafe {
            self.device
                .bind_image_memory(raw, alloc.memory(), alloc.offset())
        };
        if let Err(e) = bound.vk("vkBindImageMemory") {
            self.free_allocation(alloc, name);
            // SAFETY: unused image.
            unsafe { self.device.destroy_image(raw, None) };
            return Err(e);
        }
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
        // SAFETY: valid image with bound memory.
        let view =
            match unsafe { self.device.create_image_view(&vinfo, None) }.vk("vkCreateImageView") {
                Ok(v) => v,
                Err(e) => {
                    self.free_allocation(alloc, name);
                    // SAFETY: unused image.
                    unsafe { self.device.destroy_image(raw, None) };
                    return Err(e);
                }
            };
        self.set_name(raw, name);
        self.set_name(view, &format!("{name} (view)"));
        self.live_resources
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        Ok(Image {
            raw,
            view,
            allocation: Some(alloc),
            desc,
            name: name.to_string(),
            layout: std::cell::Cell::new(vk::ImageLayout::UNDEFINED),
        })
    }

    /// Destroys an image that the GPU no longer uses.
    pub fn destroy_image(&self, mut img: Image) {
        if let Some(a) = img.allocation.take() {
            // SAFETY: idle image and view, destroyed once.
            unsafe {
                self.device.destroy_image_view(img.view, None);
                self.device.destroy_image(img.raw, None);
            }
            self.free_allocation(a, &img.name);
            self.live_resources
                .fetch_sub(1, std::sync::atomic::Ordering::SeqCst);
        }
    }
}

impl Context {
    /// Allocates memory for a resource, naming it for leak reports.
    fn allocate(
        &self,
        name: &str,
        requirements: vk::MemoryRequirements,
        location: MemoryLocation,
        linear: bool,
    ) -> Result<Allocation> {
        self.allocator
            .lock()
            .map_err(|_| GpuError::Usage("allocator mutex poisoned".into()))?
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
            })
    }

    /// Returns an allocation to the allocator (logs, never fails: used on teardown paths).
    fn free_allocation(&self, a: Allocation, name: &str) {
        if let Ok(mut al) = self.allocator.lock() {
            if let Err(e) = al.free(a) {
                log::error!("gpu: freeing `{name}` failed: {e}");
            }
        }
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
