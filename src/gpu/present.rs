//! Presentation for the explorer's window: surface, swapchain (FIFO), a render pass that
//! clears and presents, framebuffers, and one frame in flight. Every type frees what it
//! owns in `Drop`, holding an `Arc<Context>` so the device outlives it.
//!
//! How a frame goes ([`Presenter::frame`]): wait for the previous frame's fence, acquire an
//! image, record the caller's draw commands inside the render pass, optionally copy the image
//! into a host buffer (screenshots), submit on the context's queue, present. An out-of-date or
//! suboptimal swapchain is reported so the window recreates it at the new size; a zero-sized
//! window (minimized) presents nothing.
//!
//! # Limitations
//! One frame in flight: the CPU waits for the GPU at the start of each frame, which costs
//! nothing when frames are rendered on demand.

use std::sync::{Arc, Mutex};

use ash::vk;
use gpu_allocator::vulkan::{Allocation, AllocationCreateDesc, AllocationScheme, Allocator};
use gpu_allocator::MemoryLocation;

use super::context::Context;
use super::error::{GpuError, Result, VkCtx};

/// What a frame did.
#[derive(Debug, Default)]
pub struct FrameOutcome {
    /// The swapchain must be recreated (out of date or suboptimal).
    pub recreate: bool,
    /// RGBA8 pixels of the presented image (row 0 at the top), when a screenshot was asked.
    pub screenshot: Option<(u32, u32, Vec<u8>)>,
}

struct Swapchain {
    raw: vk::SwapchainKHR,
    views: Vec<vk::ImageView>,
    images: Vec<vk::Image>,
    framebuffers: Vec<vk::Framebuffer>,
    render_finished: Vec<vk::Semaphore>,
    extent: vk::Extent2D,
}

/// Surface, swapchain and frame synchronization of one window (module docs).
pub struct Presenter {
    ctx: Arc<Context>,
    surface_loader: ash::khr::surface::Instance,
    surface: vk::SurfaceKHR,
    swapchain_loader: ash::khr::swapchain::Device,
    swapchain: Option<Swapchain>,
    format: vk::SurfaceFormatKHR,
    render_pass: vk::RenderPass,
    pool: vk::CommandPool,
    cmd: vk::CommandBuffer,
    image_available: vk::Semaphore,
    in_flight: vk::Fence,
    allocator: Arc<Mutex<Allocator>>,
}

/// The surface extensions a window on `display` needs (pass them to
/// [`Context::new_presenting`]).
///
/// # Errors
/// A window system Vulkan has no surface for.
pub fn required_extensions(
    display: raw_window_handle::RawDisplayHandle,
) -> Result<Vec<*const std::ffi::c_char>> {
    ash_window::enumerate_required_extensions(display)
        .map(|e| e.to_vec())
        .vk("vkEnumerateInstanceExtensionProperties (surface)")
}

impl Presenter {
    /// A presenter for the window with these handles; the swapchain is created at `size`.
    /// `allocator` provides the screenshot buffer.
    ///
    /// # Errors
    /// Surface creation, a queue family that cannot present, no usable surface format.
    pub fn new(
        ctx: Arc<Context>,
        display: raw_window_handle::RawDisplayHandle,
        window: raw_window_handle::RawWindowHandle,
        size: [u32; 2],
        allocator: Arc<Mutex<Allocator>>,
    ) -> Result<Self> {
        // SAFETY: the handles come from a live winit window that outlives the presenter (the
        // window loop drops the presenter before the window).
        let surface = unsafe {
            ash_window::create_surface(ctx.entry(), ctx.instance(), display, window, None)
        }
        .vk("vkCreate*SurfaceKHR")?;
        let surface_loader = ash::khr::surface::Instance::new(ctx.entry(), ctx.instance());
        let destroy_surface = |e: GpuError| {
            // SAFETY: nothing uses the surface yet.
            unsafe { surface_loader.destroy_surface(surface, None) };
            e
        };
        // SAFETY: valid physical device, family and surface.
        let supported = unsafe {
            surface_loader.get_physical_device_surface_support(
                ctx.physical(),
                ctx.queue_family(),
                surface,
            )
        }
        .vk("vkGetPhysicalDeviceSurfaceSupportKHR")
        .map_err(destroy_surface)?;
        if !supported {
            return Err(destroy_surface(GpuError::Usage(
                "the device's queue cannot present to this window; choose another device with --device".into(),
            )));
        }
        // SAFETY: as above.
        let formats =
            unsafe { surface_loader.get_physical_device_surface_formats(ctx.physical(), surface) }
                .vk("vkGetPhysicalDeviceSurfaceFormatsKHR")
                .map_err(destroy_surface)?;
        // UNORM (not sRGB): egui's shader encodes its output itself.
        let format = formats
            .iter()
            .copied()
            .find(|f| {
                matches!(
                    f.format,
                    vk::Format::B8G8R8A8_UNORM | vk::Format::R8G8B8A8_UNORM
                )
            })
            .ok_or_else(|| {
                destroy_surface(GpuError::Usage(format!(
                    "the window offers no 8-bit UNORM surface format (only {:?})",
                    formats.iter().map(|f| f.format).collect::<Vec<_>>()
                )))
            })?;
        let swapchain_loader = ash::khr::swapchain::Device::new(ctx.instance(), ctx.device());
        let mut p = Self {
            surface_loader,
            surface,
            swapchain_loader,
            swapchain: None,
            format,
            render_pass: vk::RenderPass::null(),
            pool: vk::CommandPool::null(),
            cmd: vk::CommandBuffer::null(),
            image_available: vk::Semaphore::null(),
            in_flight: vk::Fence::null(),
            allocator,
            ctx,
        };
        // From here on Drop cleans up whatever was created.
        p.create_objects()?;
        p.recreate(size)?;
        Ok(p)
    }

    fn create_objects(&mut self) -> Result<()> {
        let d = self.ctx.device();
        let attachment = vk::AttachmentDescription::default()
            .format(self.format.format)
            .samples(vk::SampleCountFlags::TYPE_1)
            .load_op(vk::AttachmentLoadOp::CLEAR)
            .store_op(vk::AttachmentStoreOp::STORE)
            .stencil_load_op(vk::AttachmentLoadOp::DONT_CARE)
            .stencil_store_op(vk::AttachmentStoreOp::DONT_CARE)
            .initial_layout(vk::ImageLayout::UNDEFINED)
            .final_layout(vk::ImageLayout::PRESENT_SRC_KHR);
        let color_ref = [vk::AttachmentReference::default()
            .attachment(0)
            .layout(vk::ImageLayout::COLOR_ATTACHMENT_OPTIMAL)];
        let subpass = vk::SubpassDescription::default()
            .pipeline_bind_point(vk::PipelineBindPoint::GRAPHICS)
            .color_attachments(&color_ref);
        let dependency = vk::SubpassDependency::default()
            .src_subpass(vk::SUBPASS_EXTERNAL)
            .dst_subpass(0)
            .src_stage_mask(vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT)
            .src_access_mask(vk::AccessFlags::empty())
            .dst_stage_mask(vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT)
            .dst_access_mask(vk::AccessFlags::COLOR_ATTACHMENT_WRITE);
        let attachments = [attachment];
        let subpasses = [subpass];
        let dependencies = [dependency];
        let info = vk::RenderPassCreateInfo::default()
            .attachments(&attachments)
            .subpasses(&subpasses)
            .dependencies(&dependencies);
        // SAFETY: valid device; create-info outlives the call.
        self.render_pass = unsafe { d.create_render_pass(&info, None) }.vk("vkCreateRenderPass")?;
        let pool_info = vk::CommandPoolCreateInfo::default()
            .queue_family_index(self.ctx.queue_family())
            .flags(vk::CommandPoolCreateFlags::RESET_COMMAND_BUFFER);
        // SAFETY: as above.
        self.pool = unsafe { d.create_command_pool(&pool_info, None) }.vk("vkCreateCommandPool")?;
        let alloc = vk::CommandBufferAllocateInfo::default()
            .command_pool(self.pool)
            .level(vk::CommandBufferLevel::PRIMARY)
            .command_buffer_count(1);
        // SAFETY: as above.
        self.cmd = unsafe { d.allocate_command_buffers(&alloc) }.vk("vkAllocateCommandBuffers")?[0];
        // SAFETY: as above.
        self.image_available =
            unsafe { d.create_semaphore(&vk::SemaphoreCreateInfo::default(), None) }
                .vk("vkCreateSemaphore")?;
        // SAFETY: as above.
        self.in_flight = unsafe {
            d.create_fence(
                &vk::FenceCreateInfo::default().flags(vk::FenceCreateFlags::SIGNALED),
                None,
            )
        }
        .vk("vkCreateFence")?;
        Ok(())
    }

    /// The render pass egui draws in.
    pub fn render_pass(&self) -> vk::RenderPass {
        self.render_pass
    }

    /// The swapchain's extent, `None` while minimized.
    pub fn extent(&self) -> Option<[u32; 2]> {
        self.swapchain
            .as_ref()
            .map(|s| [s.extent.width, s.extent.height])
    }

    /// Number of swapchain images (egui's frames in flight may not exceed it).
    pub fn image_count(&self) -> usize {
        self.swapchain.as_ref().map_or(0, |s| s.images.len())
    }

    fn destroy_swapchain(&mut self, keep_raw: bool) -> vk::SwapchainKHR {
        let Some(s) = self.swapchain.take() else {
            return vk::SwapchainKHR::null();
        };
        let d = self.ctx.device();
        // SAFETY: the device is idle (callers wait); every handle belongs to this swapchain.
        unsafe {
            for f in s.framebuffers {
                d.destroy_framebuffer(f, None);
            }
            for v in s.views {
                d.destroy_image_view(v, None);
            }
            for sem in s.render_finished {
                d.destroy_semaphore(sem, None);
            }
            if keep_raw {
                return s.raw;
            }
            self.swapchain_loader.destroy_swapchain(s.raw, None);
        }
        vk::SwapchainKHR::null()
    }

    /// (Re)creates the swapchain for a window of `size` pixels; a zero size (minimized) drops
    /// it until the next call with a real size.
    ///
    /// # Errors
    /// Surface loss and other Vulkan failures.
    pub fn recreate(&mut self, size: [u32; 2]) -> Result<()> {
        self.ctx.wait_idle()?;
        let old = self.destroy_swapchain(true);
        let result = self.create_swapchain(size, old);
        if old != vk::SwapchainKHR::null() {
            // SAFETY: retired by the create call (or unused after a failure); device idle.
            unsafe { self.swapchain_loader.destroy_swapchain(old, None) };
        }
        result
    }

    fn create_swapchain(&mut self, size: [u32; 2], old: vk::SwapchainKHR) -> Result<()> {
        let d = self.ctx.device().clone();
        // SAFETY: valid physical device and surface.
        let caps = unsafe {
            self.surface_loader
                .get_physical_device_surface_capabilities(self.ctx.physical(), self.surface)
        }
        .vk("vkGetPhysicalDeviceSurfaceCapabilitiesKHR")?;
        let extent = if caps.current_extent.width != u32::MAX {
            caps.current_extent
        } else {
            vk::Extent2D {
                width: size[0].clamp(caps.min_image_extent.width, caps.max_image_extent.width),
                height: size[1].clamp(caps.min_image_extent.height, caps.max_image_extent.height),
            }
        };
        if extent.width == 0 || extent.height == 0 || size[0] == 0 || size[1] == 0 {
            return Ok(());
        }
        let mut count = caps.min_image_count.max(2);
        if caps.max_image_count > 0 {
            count = count.min(caps.max_image_count);
        }
        let usage = vk::ImageUsageFlags::COLOR_ATTACHMENT
            | (caps.supported_usage_flags & vk::ImageUsageFlags::TRANSFER_SRC);
        let info = vk::SwapchainCreateInfoKHR::default()
            .surface(self.surface)
            .min_image_count(count)
            .image_format(self.format.format)
            .image_color_space(self.format.color_space)
            .image_extent(extent)
            .image_array_layers(1)
            .image_usage(usage)
            .image_sharing_mode(vk::SharingMode::EXCLUSIVE)
            .pre_transform(caps.current_transform)
            .composite_alpha(vk::CompositeAlphaFlagsKHR::OPAQUE)
            .present_mode(vk::PresentModeKHR::FIFO)
            .clipped(true)
            .old_swapchain(old);
        // SAFETY: valid device and surface; create-info outlives the call.
        let raw = unsafe { self.swapchain_loader.create_swapchain(&info, None) }
            .vk("vkCreateSwapchainKHR")?;
        let mut s = Swapchain {
            raw,
            views: Vec::new(),
            images: Vec::new(),
            framebuffers: Vec::new(),
            render_finished: Vec::new(),
            extent,
        };
        // SAFETY: valid swapchain.
        s.images = match unsafe { self.swapchain_loader.get_swapchain_images(raw) } {
            Ok(i) => i,
            Err(e) => {
                self.swapchain = Some(s);
                return Err(e).vk("vkGetSwapchainImagesKHR");
            }
        };
        // Store it now so Drop frees what follows on any error.
        self.swapchain = Some(s);
        let s = self.swapchain.as_mut().expect("just stored");
        for &img in &s.images.clone() {
            let view_info = vk::ImageViewCreateInfo::default()
                .image(img)
                .view_type(vk::ImageViewType::TYPE_2D)
                .format(self.format.format)
                .subresource_range(super::resource::color_range());
            // SAFETY: valid device and image.
            let view = unsafe { d.create_image_view(&view_info, None) }.vk("vkCreateImageView")?;
            s.views.push(view);
            let views = [view];
            let fb_info = vk::FramebufferCreateInfo::default()
                .render_pass(self.render_pass)
                .attachments(&views)
                .width(extent.width)
                .height(extent.height)
                .layers(1);
            // SAFETY: as above.
            s.framebuffers
                .push(unsafe { d.create_framebuffer(&fb_info, None) }.vk("vkCreateFramebuffer")?);
            // SAFETY: as above.
            s.render_finished.push(
                unsafe { d.create_semaphore(&vk::SemaphoreCreateInfo::default(), None) }
                    .vk("vkCreateSemaphore")?,
            );
        }
        Ok(())
    }

    /// Renders and presents one frame (module docs). `record` records draw commands inside
    /// the render pass for the given extent. Returns at once with nothing done while
    /// minimized.
    ///
    /// # Errors
    /// Device loss, surface loss and other Vulkan failures.
    pub fn frame(
        &mut self,
        clear: [f32; 4],
        screenshot: bool,
        record: impl FnOnce(vk::CommandBuffer, vk::Extent2D) -> Result<()>,
    ) -> Result<FrameOutcome> {
        let Some(sc) = self.swapchain.as_ref() else {
            return Ok(FrameOutcome::default());
        };
        let d = self.ctx.device();
        // SAFETY: the fence belongs to this device.
        unsafe { d.wait_for_fences(&[self.in_flight], true, u64::MAX) }.vk("vkWaitForFences")?;
        // SAFETY: valid swapchain and semaphore (unsignaled: the last frame waited on it).
        let acquired = unsafe {
            self.swapchain_loader.acquire_next_image(
                sc.raw,
                u64::MAX,
                self.image_available,
                vk::Fence::null(),
            )
        };
        let (index, suboptimal) = match acquired {
            Ok(r) => r,
            Err(vk::Result::ERROR_OUT_OF_DATE_KHR) => {
                return Ok(FrameOutcome {
                    recreate: true,
                    screenshot: None,
                })
            }
            Err(e) => return Err(e).vk("vkAcquireNextImageKHR"),
        };
        let i = index as usize;
        let (image, framebuffer, done, extent) = (
            sc.images[i],
            sc.framebuffers[i],
            sc.render_finished[i],
            sc.extent,
        );
        let can_copy = screenshot;
        let shot = if can_copy {
            Some(ReadbackBuffer::new(
                &self.ctx,
                &self.allocator,
                u64::from(extent.width) * u64::from(extent.height) * 4,
            )?)
        } else {
            None
        };
        // SAFETY: the fence is signaled and nothing else waits on it.
        unsafe { d.reset_fences(&[self.in_flight]) }.vk("vkResetFences")?;
        // SAFETY: the command buffer is not in use (its fence was waited on).
        unsafe {
            d.reset_command_buffer(self.cmd, vk::CommandBufferResetFlags::empty())
                .vk("vkResetCommandBuffer")?;
            d.begin_command_buffer(
                self.cmd,
                &vk::CommandBufferBeginInfo::default()
                    .flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT),
            )
            .vk("vkBeginCommandBuffer")?;
            let clear_values = [vk::ClearValue {
                color: vk::ClearColorValue { float32: clear },
            }];
            let rp = vk::RenderPassBeginInfo::default()
                .render_pass(self.render_pass)
                .framebuffer(framebuffer)
                .render_area(vk::Rect2D {
                    offset: vk::Offset2D { x: 0, y: 0 },
                    extent,
                })
                .clear_values(&clear_values);
            d.cmd_begin_render_pass(self.cmd, &rp, vk::SubpassContents::INLINE);
        }
        let recorded = record(self.cmd, extent);
        // SAFETY: recording state, inside the render pass begun above.
        unsafe { d.cmd_end_render_pass(self.cmd) };
        if let Some(b) = &shot {
            b.record_copy(&self.ctx, self.cmd, image, extent);
        }
        // SAFETY: recording state.
        unsafe { d.end_command_buffer(self.cmd) }.vk("vkEndCommandBuffer")?;
        recorded?;
        let waits = [self.image_available];
        let stages = [vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT];
        let cmds = [self.cmd];
        let signals = [done];
        let submit = vk::SubmitInfo::default()
            .wait_semaphores(&waits)
            .wait_dst_stage_mask(&stages)
            .command_buffers(&cmds)
            .signal_semaphores(&signals);
        // SAFETY: everything referenced is alive until the fence signals; the queue is used
        // from this thread only.
        unsafe { d.queue_submit(self.ctx.queue(), &[submit], self.in_flight) }
            .vk("vkQueueSubmit (frame)")?;
        let swapchains = [sc.raw];
        let indices = [index];
        let present = vk::PresentInfoKHR::default()
            .wait_semaphores(&signals)
            .swapchains(&swapchains)
            .image_indices(&indices);
        // SAFETY: as above.
        let presented = unsafe {
            self.swapchain_loader
                .queue_present(self.ctx.queue(), &present)
        };
        let recreate = match presented {
            Ok(sub) => sub || suboptimal,
            Err(vk::Result::ERROR_OUT_OF_DATE_KHR) => true,
            Err(e) => return Err(e).vk("vkQueuePresentKHR"),
        };
        let screenshot = match shot {
            Some(b) => {
                // SAFETY: the fence belongs to this device.
                unsafe { d.wait_for_fences(&[self.in_flight], true, u64::MAX) }
                    .vk("vkWaitForFences")?;
                let bgra = matches!(self.format.format, vk::Format::B8G8R8A8_UNORM);
                Some((extent.width, extent.height, b.rgba(bgra)))
            }
            None => None,
        };
        Ok(FrameOutcome {
            recreate,
            screenshot,
        })
    }
}

impl Drop for Presenter {
    fn drop(&mut self) {
        let _ = self.ctx.wait_idle();
        self.destroy_swapchain(false);
        let d = self.ctx.device();
        // SAFETY: the device is idle; each handle was created here (null handles are ignored
        // by the destroy calls).
        unsafe {
            d.destroy_fence(self.in_flight, None);
            d.destroy_semaphore(self.image_available, None);
            d.destroy_command_pool(self.pool, None);
            d.destroy_render_pass(self.render_pass, None);
            self.surface_loader.destroy_surface(self.surface, None);
        }
    }
}

/// A host-visible buffer a swapchain image is copied into.
struct ReadbackBuffer {
    ctx: Arc<Context>,
    allocator: Arc<Mutex<Allocator>>,
    raw: vk::Buffer,
    allocation: Option<Allocation>,
}

impl ReadbackBuffer {
    fn new(ctx: &Arc<Context>, allocator: &Arc<Mutex<Allocator>>, size: u64) -> Result<Self> {
        let info = vk::BufferCreateInfo::default()
            .size(size.max(4))
            .usage(vk::BufferUsageFlags::TRANSFER_DST)
            .sharing_mode(vk::SharingMode::EXCLUSIVE);
        // SAFETY: valid device.
        let raw = unsafe { ctx.device().create_buffer(&info, None) }.vk("vkCreateBuffer")?;
        let mut b = Self {
            ctx: ctx.clone(),
            allocator: allocator.clone(),
            raw,
            allocation: None,
        };
        // SAFETY: valid buffer.
        let req = unsafe { ctx.device().get_buffer_memory_requirements(raw) };
        let alloc = allocator
            .lock()
            .map_err(|_| GpuError::Usage("allocator lock poisoned".into()))?
            .allocate(&AllocationCreateDesc {
                name: "screenshot",
                requirements: req,
                location: MemoryLocation::GpuToCpu,
                linear: true,
                allocation_scheme: AllocationScheme::GpuAllocatorManaged,
            })
            .map_err(|source| GpuError::Alloc {
                name: "screenshot".into(),
                bytes: size,
                source,
            })?;
        // SAFETY: memory from this device, unbound buffer.
        unsafe {
            ctx.device()
                .bind_buffer_memory(raw, alloc.memory(), alloc.offset())
        }
        .vk("vkBindBufferMemory")?;
        b.allocation = Some(alloc);
        Ok(b)
    }

    fn record_copy(
        &self,
        ctx: &Context,
        cmd: vk::CommandBuffer,
        image: vk::Image,
        e: vk::Extent2D,
    ) {
        let range = super::resource::color_range();
        let to_src = vk::ImageMemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::COLOR_ATTACHMENT_WRITE)
            .dst_access_mask(vk::AccessFlags::TRANSFER_READ)
            .old_layout(vk::ImageLayout::PRESENT_SRC_KHR)
            .new_layout(vk::ImageLayout::TRANSFER_SRC_OPTIMAL)
            .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .image(image)
            .subresource_range(range);
        let back = vk::ImageMemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::TRANSFER_READ)
            .dst_access_mask(vk::AccessFlags::empty())
            .old_layout(vk::ImageLayout::TRANSFER_SRC_OPTIMAL)
            .new_layout(vk::ImageLayout::PRESENT_SRC_KHR)
            .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .image(image)
            .subresource_range(range);
        let host = vk::BufferMemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::TRANSFER_WRITE)
            .dst_access_mask(vk::AccessFlags::HOST_READ)
            .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .buffer(self.raw)
            .offset(0)
            .size(vk::WHOLE_SIZE);
        let region = vk::BufferImageCopy {
            buffer_offset: 0,
            buffer_row_length: 0,
            buffer_image_height: 0,
            image_subresource: vk::ImageSubresourceLayers {
                aspect_mask: vk::ImageAspectFlags::COLOR,
                mip_level: 0,
                base_array_layer: 0,
                layer_count: 1,
            },
            image_offset: vk::Offset3D::default(),
            image_extent: vk::Extent3D {
                width: e.width,
                height: e.height,
                depth: 1,
            },
        };
        let d = ctx.device();
        // SAFETY: recording state outside a render pass; the image was left in PRESENT_SRC by
        // the render pass and goes back to it.
        unsafe {
            d.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT,
                vk::PipelineStageFlags::TRANSFER,
                vk::DependencyFlags::empty(),
                &[],
                &[],
                &[to_src],
            );
            d.cmd_copy_image_to_buffer(
                cmd,
                image,
                vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
                self.raw,
                &[region],
            );
            d.cmd_pipeline_barrier(
                cmd,
                vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::HOST | vk::PipelineStageFlags::BOTTOM_OF_PIPE,
                vk::DependencyFlags::empty(),
                &[],
                &[host],
                &[back],
            );
        }
    }

    fn rgba(&self, bgra: bool) -> Vec<u8> {
        let mut px = self
            .allocation
            .as_ref()
            .and_then(|a| a.mapped_slice())
            .map(<[u8]>::to_vec)
            .unwrap_or_default();
        if bgra {
            for p in px.chunks_exact_mut(4) {
                p.swap(0, 2);
            }
        }
        for p in px.chunks_exact_mut(4) {
            p[3] = 255;
        }
        px
    }
}

impl Drop for ReadbackBuffer {
    fn drop(&mut self) {
        // An error between submit and the fence wait may leave the copy running.
        let _ = self.ctx.wait_idle();
        // SAFETY: the device is idle, so no submission uses the buffer.
        unsafe { self.ctx.device().destroy_buffer(self.raw, None) };
        if let (Some(a), Ok(mut al)) = (self.allocation.take(), self.allocator.lock()) {
            let _ = al.free(a);
        }
    }
}
