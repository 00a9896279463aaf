//! egui on the project's own device: egui-ash-renderer drawing into the [`Presenter`]'s render
//! pass, egui's texture deltas, and the ray-cast image as an egui user texture.
//!
//! The painter owns a gpu-allocator [`Allocator`] of its own (egui-ash-renderer takes an
//! `Arc<Mutex<Allocator>>`), shared with the presenter's screenshot buffer, and reports the
//! allocations still alive in it ([`EguiPainter::live_allocations`]) so the window can check
//! for leaks at exit.
//!
//! **The 3D view texture.** It shows the 8-bit levels `voxmix render` writes (b = round(255·x)).
//! Where the presenter copies the view under egui's frame (`Presenter::copies_under`) it holds
//! b in the swapchain's UNORM format and channel order, in `TRANSFER_SRC_OPTIMAL`, and the copy
//! moves the bytes unchanged. Otherwise it is an egui user texture: the renderer's fragment
//! shader outputs pow(texel, 1/2.2) to the UNORM framebuffer, so the texture is RGBA32F holding
//! (b/255)^2.2 ([`display_texel`]), sampled nearest in `SHADER_READ_ONLY_OPTIMAL`: the shader
//! gives back b/255 and the framebuffer stores b.
//!
//! [`Presenter`]: super::present::Presenter

use std::sync::{Arc, Mutex};

use ash::vk;
use egui_ash_renderer::{Options, RenderMode, Renderer};
use gpu_allocator::vulkan::{
    Allocation, AllocationCreateDesc, AllocationScheme, Allocator, AllocatorCreateDesc,
};
use gpu_allocator::MemoryLocation;

use super::context::Context;
use super::error::{GpuError, Result, VkCtx};
use crate::render::image::to_u8;

fn renderer_error(what: &str, e: egui_ash_renderer::RendererError) -> GpuError {
    GpuError::Usage(format!("egui renderer: {what}: {e}"))
}

/// A gpu-allocator allocator on `ctx`'s device, for the window's own resources.
///
/// # Errors
/// Allocator creation.
pub fn window_allocator(ctx: &Context) -> Result<Arc<Mutex<Allocator>>> {
    let mut debug_settings = gpu_allocator::AllocatorDebugSettings::default();
    debug_settings.log_leaks_on_shutdown = true;
    let a = Allocator::new(&AllocatorCreateDesc {
        instance: ctx.instance().clone(),
        device: ctx.device().clone(),
        physical_device: ctx.physical(),
        debug_settings,
        buffer_device_address: false,
        allocation_sizes: gpu_allocator::AllocationSizes::default(),
    })
    .map_err(|source| GpuError::Alloc {
        name: "window allocator".into(),
        bytes: 0,
        source,
    })?;
    Ok(Arc::new(Mutex::new(a)))
}

/// The texel of a linear colour channel that egui's shader turns into the 8-bit level
/// `voxmix render` writes (module docs).
pub fn display_texel(v: f32) -> f32 {
    (f32::from(to_u8(v)) / 255.0).powf(2.2)
}

struct ViewTexture {
    size: [u32; 2],
    image: vk::Image,
    view: vk::ImageView,
    image_memory: Option<Allocation>,
    staging: vk::Buffer,
    staging_memory: Option<Allocation>,
    set: vk::DescriptorSet,
    id: egui::TextureId,
}

/// egui's painter on the device (module docs).
pub struct EguiPainter {
    ctx: Arc<Context>,
    allocator: Arc<Mutex<Allocator>>,
    renderer: Option<Renderer<egui_ash_renderer::allocator::GpuAllocator>>,
    pool: vk::CommandPool,
    set_layout: vk::DescriptorSetLayout,
    set_pool: vk::DescriptorPool,
    sampler: vk::Sampler,
    view: Option<ViewTexture>,
    view_format: vk::Format,
    copy_under: bool,
}

impl EguiPainter {
    /// A painter drawing in `render_pass` (one frame in flight) whose view texture is copied
    /// under egui's frame when `copy_under`, then in `view_format` (the swapchain's UNORM
    /// format), else drawn by egui (module docs).
    ///
    /// # Errors
    /// Pipeline or object creation; a view format other than 8-bit UNORM RGBA or BGRA.
    pub fn new(
        ctx: Arc<Context>,
        allocator: Arc<Mutex<Allocator>>,
        render_pass: vk::RenderPass,
        view_format: vk::Format,
        copy_under: bool,
    ) -> Result<Self> {
        if !matches!(
            view_format,
            vk::Format::B8G8R8A8_UNORM | vk::Format::R8G8B8A8_UNORM
        ) {
            return Err(GpuError::Usage(format!(
                "view texture format {view_format:?} is not 8-bit UNORM"
            )));
        }
        let d = ctx.device().clone();
        let mut p = Self {
            ctx,
            allocator,
            renderer: None,
            pool: vk::CommandPool::null(),
            set_layout: vk::DescriptorSetLayout::null(),
            set_pool: vk::DescriptorPool::null(),
            sampler: vk::Sampler::null(),
            view: None,
            view_format: if copy_under {
                view_format
            } else {
                vk::Format::R32G32B32A32_SFLOAT
            },
            copy_under,
        };
        let pool_info = vk::CommandPoolCreateInfo::default()
            .queue_family_index(p.ctx.queue_family())
            .flags(vk::CommandPoolCreateFlags::RESET_COMMAND_BUFFER);
        // SAFETY: valid device.
        p.pool = unsafe { d.create_command_pool(&pool_info, None) }.vk("vkCreateCommandPool")?;
        p.set_layout = egui_ash_renderer::vulkan::create_vulkan_descriptor_set_layout(&d)
            .map_err(|e| renderer_error("descriptor set layout", e))?;
        p.set_pool = egui_ash_renderer::vulkan::create_vulkan_descriptor_pool(&d, 4)
            .map_err(|e| renderer_error("descriptor pool", e))?;
        let sampler_info = vk::SamplerCreateInfo::default()
            .mag_filter(vk::Filter::NEAREST)
            .min_filter(vk::Filter::NEAREST)
            .mipmap_mode(vk::SamplerMipmapMode::NEAREST)
            .address_mode_u(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .address_mode_v(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .address_mode_w(vk::SamplerAddressMode::CLAMP_TO_EDGE)
            .max_lod(0.0);
        // SAFETY: valid device.
        p.sampler = unsafe { d.create_sampler(&sampler_info, None) }.vk("vkCreateSampler")?;
        p.renderer = Some(
            Renderer::with_gpu_allocator(
                p.allocator.clone(),
                d,
                RenderMode::RenderPass(render_pass),
                Options {
                    in_flight_frames: 1,
                    srgb_framebuffer: false,
                    ..Default::default()
                },
            )
            .map_err(|e| renderer_error("creation", e))?,
        );
        Ok(p)
    }

    fn renderer(&mut self) -> &mut Renderer<egui_ash_renderer::allocator::GpuAllocator> {
        self.renderer
            .as_mut()
            .expect("set in new, taken only in drop")
    }

    /// Applies the `set` half of egui's texture delta (before drawing). Textures still in
    /// use by the frame in flight are waited for first.
    ///
    /// # Errors
    /// Upload failures.
    pub fn set_textures(&mut self, delta: &mut egui::TexturesDelta) -> Result<()> {
        if delta.set.is_empty() {
            return Ok(());
        }
        self.ctx.wait_idle()?;
        let (queue, pool) = (self.ctx.queue(), self.pool);
        let mut sets: Vec<_> = delta.set.drain().collect();
        sets.sort_by_key(|(id, _)| format!("{id:?}"));
        for (id, deltas) in sets {
            for d in deltas {
                self.renderer()
                    .set_texture(queue, pool, id, &d)
                    .map_err(|e| renderer_error("texture upload", e))?;
            }
        }
        Ok(())
    }

    /// Applies the `free` half of egui's texture delta (after the frame that used them).
    ///
    /// # Errors
    /// Device loss while waiting.
    pub fn free_textures(&mut self, delta: &mut egui::TexturesDelta) -> Result<()> {
        if delta.free.is_empty() {
            return Ok(());
        }
        self.ctx.wait_idle()?;
        for id in delta.free.drain().collect::<Vec<_>>() {
            self.renderer()
                .free_texture(id)
                .map_err(|e| renderer_error("texture free", e))?;
        }
        Ok(())
    }

    /// Records egui's primitives into `cmd` (inside the presenter's render pass).
    ///
    /// # Errors
    /// Buffer growth failures.
    pub fn draw(
        &mut self,
        cmd: vk::CommandBuffer,
        extent: vk::Extent2D,
        pixels_per_point: f32,
        primitives: &[egui::ClippedPrimitive],
    ) -> Result<()> {
        self.renderer()
            .cmd_draw(cmd, extent, pixels_per_point, primitives)
            .map_err(|e| renderer_error("draw", e))
    }

    /// Allocations alive in the window allocator.
    pub fn live_allocations(&self) -> usize {
        self.allocator
            .lock()
            .map(|a| a.generate_report().allocations.len())
            .unwrap_or(usize::MAX)
    }

    /// Uploads the ray-cast image (`size` pixels of linear RGBA, row 0 at the top) as the 3D
    /// view's texture and returns its egui id (stable while the size stays), or `None` when
    /// the view is copied under egui's frame ([`EguiPainter::view_copy`]).
    ///
    /// # Errors
    /// Allocation and upload failures; a pixel count that does not match `size`.
    pub fn upload_view(
        &mut self,
        pixels: &[[f32; 4]],
        size: [u32; 2],
    ) -> Result<Option<egui::TextureId>> {
        self.upload_view_rows(pixels, size, &[])
    }

    /// As [`EguiPainter::upload_view`], converting only the listed `rows` of `pixels` when
    /// the texture already has this size (the rest of it keeps what the last upload gave);
    /// all rows otherwise, or when `rows` is empty.
    ///
    /// # Errors
    /// As [`EguiPainter::upload_view`]; a row outside the image.
    pub fn upload_view_rows(
        &mut self,
        pixels: &[[f32; 4]],
        size: [u32; 2],
        rows: &[u32],
    ) -> Result<Option<egui::TextureId>> {
        if pixels.len() != size[0] as usize * size[1] as usize {
            return Err(GpuError::Usage(format!(
                "view image of {} pixels for a {}x{} texture",
                pixels.len(),
                size[0],
                size[1]
            )));
        }
        if let Some(y) = rows.iter().find(|&&y| y >= size[1]) {
            return Err(GpuError::Usage(format!(
                "view row {y} outside a {}-row image",
                size[1]
            )));
        }
        // The frame in flight may still sample the texture.
        self.ctx.wait_idle()?;
        let partial = !rows.is_empty() && self.view.as_ref().is_some_and(|v| v.size == size);
        if self.view.as_ref().is_some_and(|v| v.size != size) {
            self.drop_view();
        }
        if self.view.is_none() {
            let v = self.create_view(size)?;
            self.view = Some(v);
        }
        let (bgra, float) = (
            self.view_format == vk::Format::B8G8R8A8_UNORM,
            self.view_format == vk::Format::R32G32B32A32_SFLOAT,
        );
        let v = self.view.as_mut().expect("created above");
        let mapped = v
            .staging_memory
            .as_mut()
            .and_then(|a| a.mapped_slice_mut())
            .ok_or_else(|| GpuError::Usage("view staging buffer is not mapped".into()))?;
        let w = size[0] as usize;
        let texel_bytes = if float { 16 } else { 4 };
        let mut put_row = |y: usize| {
            let row = &mut mapped[texel_bytes * w * y..texel_bytes * w * (y + 1)];
            for (texel, p) in row
                .chunks_exact_mut(texel_bytes)
                .zip(&pixels[w * y..w * (y + 1)])
            {
                if float {
                    let t = [
                        display_texel(p[0]),
                        display_texel(p[1]),
                        display_texel(p[2]),
                        1.0f32,
                    ];
                    texel.copy_from_slice(bytemuck::cast_slice(&t));
                } else {
                    let (r, g, b) = (to_u8(p[0]), to_u8(p[1]), to_u8(p[2]));
                    texel.copy_from_slice(&if bgra { [b, g, r, 255] } else { [r, g, b, 255] });
                }
            }
        };
        if partial {
            rows.iter().for_each(|&y| put_row(y as usize));
        } else {
            (0..size[1] as usize).for_each(&mut put_row);
        }
        let (image, staging, id) = (v.image, v.staging, v.id);
        if let Err(e) = self.copy_to_image(staging, image, size) {
            // Its layout is unknown now: the next upload starts afresh.
            self.drop_view();
            return Err(e);
        }
        Ok((!self.copy_under).then_some(id))
    }

    /// The view texture placed at `origin` (physical pixels) over `size` pixels, showing
    /// `size / downscale` texels, for [`Presenter::frame`]; `None` without a view texture or
    /// when egui draws the view.
    ///
    /// [`Presenter::frame`]: super::present::Presenter::frame
    pub fn view_copy(
        &self,
        origin: [i32; 2],
        size: [u32; 2],
        downscale: u32,
    ) -> Option<super::present::ViewCopy> {
        let v = self.view.as_ref().filter(|_| self.copy_under)?;
        Some(super::present::ViewCopy {
            image: v.image,
            texels: v.size,
            origin,
            size,
            downscale,
        })
    }

    fn copy_to_image(&self, staging: vk::Buffer, image: vk::Image, size: [u32; 2]) -> Result<()> {
        let d = self.ctx.device();
        let alloc = vk::CommandBufferAllocateInfo::default()
            .command_pool(self.pool)
            .level(vk::CommandBufferLevel::PRIMARY)
            .command_buffer_count(1);
        // SAFETY: valid pool; the command buffer is freed below after the queue is idle.
        let cmd = unsafe { d.allocate_command_buffers(&alloc) }.vk("vkAllocateCommandBuffers")?[0];
        let to_dst = super::resource::color_barrier(
            image,
            (vk::ImageLayout::UNDEFINED, vk::AccessFlags::empty()),
            (
                vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                vk::AccessFlags::TRANSFER_WRITE,
            ),
        );
        let (read_access, read_layout, read_stage) = if self.copy_under {
            (
                vk::AccessFlags::TRANSFER_READ,
                vk::ImageLayout::TRANSFER_SRC_OPTIMAL,
                vk::PipelineStageFlags::TRANSFER,
            )
        } else {
            (
                vk::AccessFlags::SHADER_READ,
                vk::ImageLayout::SHADER_READ_ONLY_OPTIMAL,
                vk::PipelineStageFlags::FRAGMENT_SHADER,
            )
        };
        let to_read = super::resource::color_barrier(
            image,
            (
                vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                vk::AccessFlags::TRANSFER_WRITE,
            ),
            (read_layout, read_access),
        );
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
                width: size[0],
                height: size[1],
                depth: 1,
            },
        };
        // SAFETY: fresh command buffer; the image and buffer are alive and not in use (the
        // queue was idle before the host write).
        let res = unsafe {
            (|| {
                d.begin_command_buffer(
                    cmd,
                    &vk::CommandBufferBeginInfo::default()
                        .flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT),
                )?;
                super::resource::image_barrier(
                    d,
                    cmd,
                    vk::PipelineStageFlags::FRAGMENT_SHADER
                        | vk::PipelineStageFlags::TRANSFER
                        | vk::PipelineStageFlags::HOST,
                    vk::PipelineStageFlags::TRANSFER,
                    to_dst,
                );
                d.cmd_copy_buffer_to_image(
                    cmd,
                    staging,
                    image,
                    vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                    &[region],
                );
                super::resource::image_barrier(
                    d,
                    cmd,
                    vk::PipelineStageFlags::TRANSFER,
                    read_stage,
                    to_read,
                );
                d.end_command_buffer(cmd)?;
                let cmds = [cmd];
                let submit = vk::SubmitInfo::default().command_buffers(&cmds);
                d.queue_submit(self.ctx.queue(), &[submit], vk::Fence::null())?;
                d.queue_wait_idle(self.ctx.queue())
            })()
        };
        // SAFETY: the queue is idle (or the submission failed), so the buffer is unused.
        unsafe { d.free_command_buffers(self.pool, &[cmd]) };
        res.vk("view texture upload")
    }

    fn create_view(&mut self, size: [u32; 2]) -> Result<ViewTexture> {
        let d = self.ctx.device().clone();
        let mut v = ViewTexture {
            size,
            image: vk::Image::null(),
            view: vk::ImageView::null(),
            image_memory: None,
            staging: vk::Buffer::null(),
            staging_memory: None,
            set: vk::DescriptorSet::null(),
            id: egui::TextureId::User(u64::MAX),
        };
        let res = (|| -> Result<()> {
            let info = vk::ImageCreateInfo::default()
                .image_type(vk::ImageType::TYPE_2D)
                .format(self.view_format)
                .extent(vk::Extent3D {
                    width: size[0],
                    height: size[1],
                    depth: 1,
                })
                .mip_levels(1)
                .array_layers(1)
                .samples(vk::SampleCountFlags::TYPE_1)
                .tiling(vk::ImageTiling::OPTIMAL)
                .usage(
                    vk::ImageUsageFlags::SAMPLED
                        | vk::ImageUsageFlags::TRANSFER_DST
                        | vk::ImageUsageFlags::TRANSFER_SRC,
                )
                .sharing_mode(vk::SharingMode::EXCLUSIVE)
                .initial_layout(vk::ImageLayout::UNDEFINED);
            // SAFETY: valid device.
            v.image = unsafe { d.create_image(&info, None) }.vk("vkCreateImage (view)")?;
            // SAFETY: valid image.
            let req = unsafe { d.get_image_memory_requirements(v.image) };
            let mem = self.allocate("view texture", req, MemoryLocation::GpuOnly, false)?;
            // SAFETY: unbound image, memory of this device.
            unsafe { d.bind_image_memory(v.image, mem.memory(), mem.offset()) }
                .vk("vkBindImageMemory")?;
            v.image_memory = Some(mem);
            let view_info = vk::ImageViewCreateInfo::default()
                .image(v.image)
                .view_type(vk::ImageViewType::TYPE_2D)
                .format(self.view_format)
                .subresource_range(super::resource::color_range());
            // SAFETY: valid image with bound memory.
            v.view = unsafe { d.create_image_view(&view_info, None) }.vk("vkCreateImageView")?;
            let texel = if self.view_format == vk::Format::R32G32B32A32_SFLOAT {
                16
            } else {
                4
            };
            let bytes = texel * u64::from(size[0]) * u64::from(size[1]);
            let binfo = vk::BufferCreateInfo::default()
                .size(bytes)
                .usage(vk::BufferUsageFlags::TRANSFER_SRC)
                .sharing_mode(vk::SharingMode::EXCLUSIVE);
            // SAFETY: valid device.
            v.staging = unsafe { d.create_buffer(&binfo, None) }.vk("vkCreateBuffer (view)")?;
            // SAFETY: valid buffer.
            let req = unsafe { d.get_buffer_memory_requirements(v.staging) };
            let mem = self.allocate("view staging", req, MemoryLocation::CpuToGpu, true)?;
            // SAFETY: unbound buffer, memory of this device.
            unsafe { d.bind_buffer_memory(v.staging, mem.memory(), mem.offset()) }
                .vk("vkBindBufferMemory")?;
            v.staging_memory = Some(mem);
            v.set = egui_ash_renderer::vulkan::create_vulkan_descriptor_set(
                &d,
                self.set_layout,
                self.set_pool,
                v.view,
                self.sampler,
            )
            .map_err(|e| renderer_error("view descriptor set", e))?;
            v.id = self.renderer().add_user_texture(v.set);
            Ok(())
        })();
        match res {
            Ok(()) => Ok(v),
            Err(e) => {
                self.free_view(v);
                Err(e)
            }
        }
    }

    fn allocate(
        &self,
        name: &str,
        requirements: vk::MemoryRequirements,
        location: MemoryLocation,
        linear: bool,
    ) -> Result<Allocation> {
        self.allocator
            .lock()
            .map_err(|_| GpuError::Usage("window allocator lock poisoned".into()))?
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

    fn drop_view(&mut self) {
        if let Some(v) = self.view.take() {
            self.free_view(v);
        }
    }

    /// Frees a view texture; the device must be idle.
    fn free_view(&mut self, mut v: ViewTexture) {
        if let Some(r) = self.renderer.as_mut() {
            if v.id != egui::TextureId::User(u64::MAX) {
                r.remove_user_texture(v.id);
            }
        }
        let d = self.ctx.device();
        // SAFETY: the device is idle (callers wait); handles are this texture's (null handles
        // are ignored).
        unsafe {
            if v.set != vk::DescriptorSet::null() {
                let _ = d.free_descriptor_sets(self.set_pool, &[v.set]);
            }
            d.destroy_image_view(v.view, None);
            d.destroy_image(v.image, None);
            d.destroy_buffer(v.staging, None);
        }
        if let Ok(mut a) = self.allocator.lock() {
            for m in [v.image_memory.take(), v.staging_memory.take()]
                .into_iter()
                .flatten()
            {
                let _ = a.free(m);
            }
        }
    }
}

impl Drop for EguiPainter {
    fn drop(&mut self) {
        let _ = self.ctx.wait_idle();
        self.drop_view();
        // The renderer frees its pipeline, buffers and textures in its own Drop.
        self.renderer = None;
        let d = self.ctx.device();
        // SAFETY: the device is idle; the handles were created in `new` (null ones ignored).
        unsafe {
            d.destroy_sampler(self.sampler, None);
            d.destroy_descriptor_pool(self.set_pool, None);
            d.destroy_descriptor_set_layout(self.set_layout, None);
            d.destroy_command_pool(self.pool, None);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn display_texel_round_trips_every_8_bit_level_through_the_shader_gamma() {
        for b in 0..=255u8 {
            let x = f32::from(b) / 255.0;
            let out = display_texel(x).powf(1.0 / 2.2);
            assert_eq!((out * 255.0).round() as u8, b, "level {b}");
        }
    }
}
