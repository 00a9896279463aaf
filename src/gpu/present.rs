//! Presentation for the explorer's window: surface, swapchain (FIFO), a render pass that
//! clears and presents, framebuffers, and one frame in flight. Every type frees what it
//! owns in `Drop`, holding an `Arc<Context>` so the device outlives it.
//!
//! How a frame goes ([`Presenter::frame`]): wait for the previous frame's fence, acquire an
//! image, clear it and copy the 3D view into it ([`ViewCopy`]), record the caller's draw
//! commands inside the render pass (which loads what the copy left), optionally copy the image
//! into a host buffer (screenshots), submit on the context's queue, present.
//!
//! **The view under egui.** The ray-cast image reaches the framebuffer by a transfer (a copy
//! at full resolution, a nearest-filter blit for previews) before egui draws, instead of as a
//! textured quad that a software rasterizer shades and blends per pixel; egui then draws only
//! the panels and overlays. The view texture has the swapchain's UNORM format, so the copy
//! (and the nearest blit) moves the 8-bit levels `voxmix render` writes unchanged. Where the
//! surface or format cannot take transfers, the render pass clears instead and egui draws the
//! view ([`Presenter::copies_under`] says which). An out-of-date or
//! suboptimal swapchain is reported so the window recreates it at the new size; a zero-sized
//! window (minimized) presents nothing.
//!
//! # Limitations
//! One frame in flight: the CPU waits for the GPU at the start of each frame, which costs
//! nothing when frames are rendered on demand.

use std::sync::{Arc, Mutex};
use std::time::Instant;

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
    /// Where the frame's host time went.
    pub phases: FramePhases,
}

/// The 3D view texture placed in the framebuffer under egui's frame ([`Presenter::frame`]).
#[derive(Clone, Copy, Debug)]
pub struct ViewCopy {
    /// The view texture (the swapchain's format, in `TRANSFER_SRC_OPTIMAL`).
    pub image: vk::Image,
    /// Its size in texels.
    pub texels: [u32; 2],
    /// The view's top-left corner in the framebuffer, in pixels.
    pub origin: [i32; 2],
    /// The view's size in pixels (it shows `size / downscale` texels).
    pub size: [u32; 2],
    /// Pixels per texel along each axis (1: a copy; more: a nearest blit).
    pub downscale: u32,
}

/// Host milliseconds of one [`Presenter::frame`] by phase (the explorer's frame log).
#[derive(Clone, Copy, Debug, Default)]
pub struct FramePhases {
    /// Waiting for the previous frame's commands (its draw) to finish.
    pub wait_ms: f64,
    /// `vkAcquireNextImageKHR`.
    pub acquire_ms: f64,
    /// Recording the draw commands.
    pub record_ms: f64,
    /// `vkQueueSubmit`.
    pub submit_ms: f64,
    /// `vkQueuePresentKHR`.
    pub present_ms: f64,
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
    copy_under: bool,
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
        allow_copy_under: bool,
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
        // SAFETY: valid physical device and surface.
        let caps = unsafe {
            surface_loader.get_physical_device_surface_capabilities(ctx.physical(), surface)
        }
        .vk("vkGetPhysicalDeviceSurfaceCapabilitiesKHR")
        .map_err(destroy_surface)?;
        // SAFETY: valid physical device.
        let features = unsafe {
            ctx.instance()
                .get_physical_device_format_properties(ctx.physical(), format.format)
        }
        .optimal_tiling_features;
        let copy_under = allow_copy_under
            && caps
                .supported_usage_flags
                .contains(vk::ImageUsageFlags::TRANSFER_DST)
            && features.contains(
                vk::FormatFeatureFlags::TRANSFER_SRC
                    | vk::FormatFeatureFlags::TRANSFER_DST
                    | vk::FormatFeatureFlags::BLIT_SRC
                    | vk::FormatFeatureFlags::BLIT_DST,
            );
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
            copy_under,
        };
        // From here on Drop cleans up whatever was created.
        p.create_objects()?;
        p.recreate(size)?;
        Ok(p)
    }

    fn create_objects(&mut self) -> Result<()> {
        let d = self.ctx.device();
        // With the view copied under egui the pass loads what the transfers wrote.
        let (load, initial, src_stage, src_access) = if self.copy_under {
            (
                vk::AttachmentLoadOp::LOAD,
                vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                vk::PipelineStageFlags::TRANSFER,
                vk::AccessFlags::TRANSFER_WRITE,
            )
        } else {
            (
                vk::AttachmentLoadOp::CLEAR,
                vk::ImageLayout::UNDEFINED,
                vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT,
                vk::AccessFlags::empty(),
            )
        };
        let attachment = vk::AttachmentDescription::default()
            .format(self.format.format)
            .samples(vk::SampleCountFlags::TYPE_1)
            .load_op(load)
            .store_op(vk::AttachmentStoreOp::STORE)
            .stencil_load_op(vk::AttachmentLoadOp::DONT_CARE)
            .stencil_store_op(vk::AttachmentStoreOp::DONT_CARE)
            .initial_layout(initial)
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
            .src_stage_mask(src_stage)
            .src_access_mask(src_access)
            .dst_stage_mask(vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT)
            .dst_access_mask(
                vk::AccessFlags::COLOR_ATTACHMENT_READ | vk::AccessFlags::COLOR_ATTACHMENT_WRITE,
            );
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

    /// The swapchain's format (the view texture's, for [`ViewCopy`]).
    pub fn format(&self) -> vk::Format {
        self.format.format
    }

    /// Whether frames take the 3D view as a [`ViewCopy`] under egui (module docs); if not,
    /// egui draws it.
    pub fn copies_under(&self) -> bool {
        self.copy_under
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
        let mut usage = vk::ImageUsageFlags::COLOR_ATTACHMENT
            | (caps.supported_usage_flags & vk::ImageUsageFlags::TRANSFER_SRC);
        if self.copy_under {
            usage |= vk::ImageUsageFlags::TRANSFER_DST;
        }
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

    /// Renders and presents one frame (module docs): `view` is copied into the cleared image
    /// (when [`Presenter::copies_under`]), then `record` records draw commands inside the
    /// render pass for the given extent. Returns at once with nothing done while minimized.
    ///
    /// # Errors
    /// Device loss, surface loss and other Vulkan failures.
    pub fn frame(
        &mut self,
        clear: [f32; 4],
        screenshot: bool,
        view: Option<&ViewCopy>,
        record: impl FnOnce(vk::CommandBuffer, vk::Extent2D) -> Result<()>,
    ) -> Result<FrameOutcome> {
        let Some(sc) = self.swapchain.as_ref() else {
            return Ok(FrameOutcome::default());
        };
        let d = self.ctx.device();
        let mut phases = FramePhases::default();
        let mut t = Instant::now();
        let mut lap = |slot: &mut f64| {
            let now = Instant::now();
            *slot = (now - t).as_secs_f64() * 1e3;
            t = now;
        };
        // SAFETY: the fence belongs to this device.
        unsafe { d.wait_for_fences(&[self.in_flight], true, u64::MAX) }.vk("vkWaitForFences")?;
        lap(&mut phases.wait_ms);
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
                    phases,
                })
            }
            Err(e) => return Err(e).vk("vkAcquireNextImageKHR"),
        };
        lap(&mut phases.acquire_ms);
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
            if self.copy_under {
                self.record_under(self.cmd, image, extent, clear, view);
            }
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
        lap(&mut phases.record_ms);
        let waits = [self.image_available];
        let stages = [if self.copy_under {
            vk::PipelineStageFlags::TRANSFER
        } else {
            vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT
        }];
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
        lap(&mut phases.submit_ms);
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
        lap(&mut phases.present_ms);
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
            phases,
        })
    }
}

impl Presenter {
    /// Records the clear of `image` and the view's copy into it (module docs), leaving it in
    /// `TRANSFER_DST_OPTIMAL` for the render pass.
    fn record_under(
        &self,
        cmd: vk::CommandBuffer,
        image: vk::Image,
        extent: vk::Extent2D,
        clear: [f32; 4],
        view: Option<&ViewCopy>,
    ) {
        let d = self.ctx.device();
        let range = super::resource::color_range();
        let to_dst = super::resource::color_barrier(
            image,
            (vk::ImageLayout::UNDEFINED, vk::AccessFlags::empty()),
            (
                vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                vk::AccessFlags::TRANSFER_WRITE,
            ),
        );
        // SAFETY: recording state; the image is this frame's acquired swapchain image.
        unsafe {
            super::resource::image_barrier(
                d,
                cmd,
                vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::TRANSFER,
                to_dst,
            );
            d.cmd_clear_color_image(
                cmd,
                image,
                vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                &vk::ClearColorValue { float32: clear },
                &[range],
            );
        }
        let Some(v) = view else { return };
        let regions = view_regions(v, [extent.width, extent.height]);
        if regions.is_empty() {
            return;
        }
        // The copy writes over part of the clear: order the two.
        let after_clear = super::resource::color_barrier(
            image,
            (
                vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                vk::AccessFlags::TRANSFER_WRITE,
            ),
            (
                vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                vk::AccessFlags::TRANSFER_WRITE,
            ),
        );
        let layers = vk::ImageSubresourceLayers {
            aspect_mask: vk::ImageAspectFlags::COLOR,
            mip_level: 0,
            base_array_layer: 0,
            layer_count: 1,
        };
        // SAFETY: recording state; the view texture is alive and in TRANSFER_SRC_OPTIMAL
        // (the painter keeps it so), the swapchain image in TRANSFER_DST_OPTIMAL.
        unsafe {
            super::resource::image_barrier(
                d,
                cmd,
                vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::TRANSFER,
                after_clear,
            );
            if v.downscale <= 1 {
                let copies: Vec<vk::ImageCopy> = regions
                    .iter()
                    .map(|r| vk::ImageCopy {
                        src_subresource: layers,
                        src_offset: vk::Offset3D {
                            x: r.src[0] as i32,
                            y: r.src[1] as i32,
                            z: 0,
                        },
                        dst_subresource: layers,
                        dst_offset: vk::Offset3D {
                            x: r.dst[0],
                            y: r.dst[1],
                            z: 0,
                        },
                        extent: vk::Extent3D {
                            width: r.src_size[0],
                            height: r.src_size[1],
                            depth: 1,
                        },
                    })
                    .collect();
                d.cmd_copy_image(
                    cmd,
                    v.image,
                    vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
                    image,
                    vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                    &copies,
                );
            } else {
                let blits: Vec<vk::ImageBlit> = regions
                    .iter()
                    .map(|r| {
                        let corner = |x: i64, y: i64| vk::Offset3D {
                            x: x as i32,
                            y: y as i32,
                            z: 0,
                        };
                        let (sx, sy) = (i64::from(r.src[0]), i64::from(r.src[1]));
                        let (dx, dy) = (i64::from(r.dst[0]), i64::from(r.dst[1]));
                        vk::ImageBlit {
                            src_subresource: layers,
                            src_offsets: [
                                corner(sx, sy),
                                corner(
                                    sx + i64::from(r.src_size[0]),
                                    sy + i64::from(r.src_size[1]),
                                )
                                .with_z(1),
                            ],
                            dst_subresource: layers,
                            dst_offsets: [
                                corner(dx, dy),
                                corner(
                                    dx + i64::from(r.dst_size[0]),
                                    dy + i64::from(r.dst_size[1]),
                                )
                                .with_z(1),
                            ],
                        }
                    })
                    .collect();
                d.cmd_blit_image(
                    cmd,
                    v.image,
                    vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
                    image,
                    vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                    &blits,
                    vk::Filter::NEAREST,
                );
            }
        }
    }
}

trait WithZ {
    fn with_z(self, z: i32) -> Self;
}

impl WithZ for vk::Offset3D {
    fn with_z(mut self, z: i32) -> Self {
        self.z = z;
        self
    }
}

/// One rectangle of a [`ViewCopy`]: `src_size` texels at `src` go to `dst_size` pixels at
/// `dst` (equal sizes for a copy, `downscale` times larger, or the partial last texel, for a
/// blit).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct ViewRegion {
    src: [u32; 2],
    src_size: [u32; 2],
    dst: [i32; 2],
    dst_size: [u32; 2],
}

/// The rectangles that put the view's texels where egui's nearest-sampled quad would (pixel
/// `p` of the view shows texel `p / downscale`), clipped to the view, its texture and the
/// framebuffer `extent`. Per axis: the whole texels, then the part of one more texel that the
/// view's last pixels show.
fn view_regions(v: &ViewCopy, extent: [u32; 2]) -> Vec<ViewRegion> {
    let d = v.downscale.max(1);
    // Pixels of the view inside the framebuffer, per axis (from the view's corner).
    let mut spans: [Vec<(u32, u32, u32, u32)>; 2] = [Vec::new(), Vec::new()];
    for a in 0..2 {
        let origin = i64::from(v.origin[a]);
        let first = (-origin).max(0) as u64; // first visible view pixel
        let end = (u64::from(v.size[a]))
            .min((i64::from(extent[a]) - origin).max(0) as u64)
            .min(u64::from(v.texels[a]) * u64::from(d));
        if first >= end {
            return Vec::new();
        }
        // Texel-aligned start: the first texel whose pixels are all visible.
        let mut p = first.div_ceil(u64::from(d)) * u64::from(d);
        if p > first {
            // A partial texel at the start (the view hangs over the framebuffer's edge).
            let t = first / u64::from(d);
            let stop = p.min(end);
            spans[a].push((t as u32, 1, first as u32, (stop - first) as u32));
        }
        let whole = (end.saturating_sub(p)) / u64::from(d);
        if whole > 0 {
            spans[a].push((
                (p / u64::from(d)) as u32,
                whole as u32,
                p as u32,
                (whole * u64::from(d)) as u32,
            ));
            p += whole * u64::from(d);
        }
        if p < end {
            spans[a].push(((p / u64::from(d)) as u32, 1, p as u32, (end - p) as u32));
        }
    }
    let mut out = Vec::new();
    for &(tx, nx, px, wx) in &spans[0] {
        for &(ty, ny, py, wy) in &spans[1] {
            out.push(ViewRegion {
                src: [tx, ty],
                src_size: [nx, ny],
                dst: [v.origin[0] + px as i32, v.origin[1] + py as i32],
                dst_size: [wx, wy],
            });
        }
    }
    out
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
        let to_src = super::resource::color_barrier(
            image,
            (
                vk::ImageLayout::PRESENT_SRC_KHR,
                vk::AccessFlags::COLOR_ATTACHMENT_WRITE,
            ),
            (
                vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
                vk::AccessFlags::TRANSFER_READ,
            ),
        );
        let back = super::resource::color_barrier(
            image,
            (
                vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
                vk::AccessFlags::TRANSFER_READ,
            ),
            (vk::ImageLayout::PRESENT_SRC_KHR, vk::AccessFlags::empty()),
        );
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
            super::resource::image_barrier(
                d,
                cmd,
                vk::PipelineStageFlags::COLOR_ATTACHMENT_OUTPUT,
                vk::PipelineStageFlags::TRANSFER,
                to_src,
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Every framebuffer pixel of the view gets, exactly once, the texel a nearest-sampled
    /// quad shows (`(p − origin) / downscale`), through the blit's own nearest mapping (the
    /// texel under the destination pixel's centre); pixels outside the view, the texture or
    /// the framebuffer get nothing.
    #[test]
    fn view_regions_put_each_texel_where_the_nearest_quad_does() {
        let cases = [
            ([0, 44], [757, 733], [757, 733], 1, [1280, 800]),
            ([0, 44], [757, 733], [95, 92], 8, [1280, 800]),
            ([0, 44], [757, 733], [64, 62], 12, [1280, 800]),
            ([-13, -7], [100, 90], [13, 12], 8, [60, 50]),
            ([5, 3], [100, 90], [9, 9], 8, [1000, 1000]),
            ([5, 3], [40, 30], [100, 100], 1, [30, 20]),
            ([200, 0], [40, 30], [10, 10], 4, [100, 100]),
        ];
        for (origin, size, texels, downscale, extent) in cases {
            let v = ViewCopy {
                image: vk::Image::null(),
                texels,
                origin,
                size,
                downscale,
            };
            let mut got = vec![None; (extent[0] * extent[1]) as usize];
            for r in view_regions(&v, extent) {
                if downscale == 1 {
                    assert_eq!(r.src_size, r.dst_size, "a copy has equal sizes");
                }
                for j in 0..r.dst_size[1] {
                    for i in 0..r.dst_size[0] {
                        let (x, y) = (r.dst[0] + i as i32, r.dst[1] + j as i32);
                        assert!(x >= 0 && y >= 0 && x < extent[0] as i32 && y < extent[1] as i32);
                        let tx = r.src[0]
                            + ((f64::from(i) + 0.5) * f64::from(r.src_size[0])
                                / f64::from(r.dst_size[0])) as u32;
                        let ty = r.src[1]
                            + ((f64::from(j) + 0.5) * f64::from(r.src_size[1])
                                / f64::from(r.dst_size[1])) as u32;
                        let slot = &mut got[(y as u32 * extent[0] + x as u32) as usize];
                        assert!(slot.is_none(), "pixel ({x}, {y}) written twice");
                        *slot = Some([tx, ty]);
                    }
                }
            }
            for y in 0..extent[1] as i32 {
                for x in 0..extent[0] as i32 {
                    let (px, py) = (x - origin[0], y - origin[1]);
                    let d = downscale as i32;
                    let want = (px >= 0
                        && py >= 0
                        && px < size[0] as i32
                        && py < size[1] as i32
                        && px / d < texels[0] as i32
                        && py / d < texels[1] as i32)
                        .then(|| [(px / d) as u32, (py / d) as u32]);
                    assert_eq!(
                        got[(y * extent[0] as i32 + x) as usize],
                        want,
                        "pixel ({x}, {y}) of case {origin:?} {size:?} {texels:?} /{downscale}"
                    );
                }
            }
        }
    }
}
