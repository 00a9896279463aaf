//! One-shot command recording and submission, with GPU timestamps per named pass.
//!
//! How it works: [`Context::begin`] returns a [`Recorder`] over a fresh command buffer.
//! Each recorded command is followed by a global memory barrier (compute/transfer writes →
//! all later reads and writes), so passes declare nothing and cannot race; for voxmix's few
//! large dispatches per submission the cost is negligible. Descriptor sets come from a
//! small pool per dispatch, and staging buffers are owned by the recorder: both are freed
//! only after [`Recorder::submit`] has waited on the submission's fence, which is what
//! makes their early release impossible. Passes opened with [`Recorder::begin_pass`] get a
//! debug label and a pair of timestamps; [`Timings`] reports them in milliseconds.

use std::sync::Arc;

use ash::vk;

use super::context::Context;
use super::context::Live;
use super::error::{GpuError, Result, VkCtx};
use super::pipeline::{BindingKind, ComputePipeline};
use super::resource::{color_range, Buffer, BufferDesc, Image, ImageUsage, TrackedLayout};

/// One descriptor bound to a dispatch, in binding order.
#[derive(Clone, Copy)]
pub enum Bind<'a> {
    /// A whole storage buffer.
    Buffer(&'a Buffer),
    /// A byte range of a storage buffer (offset must respect minStorageBufferOffsetAlignment).
    Range(&'a Buffer, u64, u64),
    /// A storage image (layout GENERAL).
    StorageImage(&'a Image),
    /// A sampled image with the linear clamp-to-edge sampler.
    Sampled(&'a Image),
}

/// GPU time per named pass of one submission.
#[derive(Clone, Debug, Default)]
pub struct Timings {
    /// (pass name, milliseconds), in recording order.
    pub passes: Vec<(String, f64)>,
}

impl Timings {
    /// Sum of all passes, ms.
    pub fn total_ms(&self) -> f64 {
        self.passes.iter().map(|p| p.1).sum()
    }
    /// Sum of passes with this name, ms.
    pub fn ms(&self, name: &str) -> f64 {
        self.passes
            .iter()
            .filter(|p| p.0 == name)
            .map(|p| p.1)
            .sum()
    }
}

const MAX_QUERIES: u32 = 256;

/// Records commands for one submission. Drop without submit discards them, frees what the
/// recorder created and puts the tracked layouts of the images it transitioned back to
/// what they were, since the recorded transitions never run.
pub struct Recorder<'c> {
    ctx: &'c Context,
    cmd: vk::CommandBuffer,
    pools: Vec<vk::DescriptorPool>,
    staging: Vec<Buffer>,
    query_pool: vk::QueryPool,
    queries: u32,
    open: Vec<(String, u32)>,
    closed: Vec<(String, u32, u32)>,
    last_label: String,
    /// The command buffer is between begin and end.
    recording: bool,
    /// The commands were handed to the queue: the recorded layout transitions take effect.
    submitted: bool,
    /// Each image this recorder transitioned, with its tracked layout before the first
    /// transition.
    touched: Vec<(Arc<TrackedLayout>, vk::ImageLayout)>,
}

impl Context {
    /// Starts recording a one-shot submission.
    ///
    /// # Errors
    /// Command buffer or query pool creation failures.
    pub fn begin(&self) -> Result<Recorder<'_>> {
        let core = &self.core;
        let pool = *core
            .command_pool
            .lock()
            .map_err(|_| GpuError::Usage("command pool mutex poisoned".into()))?;
        let info = vk::CommandBufferAllocateInfo::default()
            .command_pool(pool)
            .level(vk::CommandBufferLevel::PRIMARY)
            .command_buffer_count(1);
        core.checkpoint("command buffer")?;
        // SAFETY: the pool belongs to this device; access is serialised by the mutex above
        // only for allocation, and voxmix records from one thread at a time.
        let cmd = unsafe { core.device().allocate_command_buffers(&info) }
            .vk("vkAllocateCommandBuffers")?[0];
        // From here on, dropping `rec` on an error path frees what exists.
        Live::add(&core.live.command_buffers);
        let mut rec = Recorder {
            ctx: self,
            cmd,
            pools: Vec::new(),
            staging: Vec::new(),
            query_pool: vk::QueryPool::null(),
            queries: 0,
            open: Vec::new(),
            closed: Vec::new(),
            last_label: "(none)".into(),
            recording: false,
            submitted: false,
            touched: Vec::new(),
        };
        if core.timestamps_supported {
            let qi = vk::QueryPoolCreateInfo::default()
                .query_type(vk::QueryType::TIMESTAMP)
                .query_count(MAX_QUERIES);
            core.checkpoint("query pool")?;
            // SAFETY: valid device.
            rec.query_pool =
                unsafe { core.device().create_query_pool(&qi, None) }.vk("vkCreateQueryPool")?;
        }
        let bi = vk::CommandBufferBeginInfo::default()
            .flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT);
        // SAFETY: fresh command buffer.
        unsafe { core.device().begin_command_buffer(cmd, &bi) }.vk("vkBeginCommandBuffer")?;
        rec.recording = true;
        if rec.query_pool != vk::QueryPool::null() {
            // SAFETY: recording state; the pool is fresh.
            unsafe {
                core.device()
                    .cmd_reset_query_pool(cmd, rec.query_pool, 0, MAX_QUERIES)
            };
        }
        Ok(rec)
    }

    /// Copies bytes into a buffer at `offset`: directly through the mapping when the buffer
    /// is host-visible (unified-memory devices skip staging), else through a staged copy.
    ///
    /// Must not be called while a submission using `buf` is in flight; voxmix's submissions
    /// always complete inside [`Recorder::submit`], so between calls nothing is in flight.
    ///
    /// # Errors
    /// Out-of-range writes and submission failures.
    pub fn write_buffer(&self, buf: &mut Buffer, offset: u64, bytes: &[u8]) -> Result<()> {
        let end = offset + bytes.len() as u64;
        if end > buf.size() {
            return Err(GpuError::Usage(format!(
                "write of {} bytes at {offset} overflows buffer `{}` of {} bytes",
                bytes.len(),
                buf.name(),
                buf.size()
            )));
        }
        if bytes.is_empty() {
            return Ok(());
        }
        if let Some(m) = buf.mapped_mut() {
            m[offset as usize..end as usize].copy_from_slice(bytes);
            return Ok(());
        }
        let mut rec = self.begin()?;
        rec.upload(buf, offset, bytes)?;
        rec.submit().map(|_| ())
    }

    /// Reads `len` bytes of a buffer from `offset` (through the mapping or a staged copy).
    ///
    /// # Errors
    /// Out-of-range reads and submission failures.
    pub fn read_buffer(&self, buf: &Buffer, offset: u64, len: u64) -> Result<Vec<u8>> {
        if offset + len > buf.size() {
            return Err(GpuError::Usage(format!(
                "read past the end of buffer `{}`",
                buf.name()
            )));
        }
        if len == 0 {
            return Ok(Vec::new());
        }
        if let Some(m) = buf.mapped() {
            return Ok(m[offset as usize..(offset + len) as usize].to_vec());
        }
        let rb = self.create_buffer(
            BufferDesc::readback(len),
            &format!("readback of {}", buf.name()),
        )?;
        let mut rec = self.begin()?;
        rec.copy_buffer(buf, offset, &rb, 0, len);
        rec.submit()?;
        Ok(rb.mapped().map(|m| m.to_vec()).unwrap_or_default())
    }
}

impl<'c> Recorder<'c> {
    fn barrier(&self) {
        let mb = vk::MemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::SHADER_WRITE | vk::AccessFlags::TRANSFER_WRITE)
            .dst_access_mask(
                vk::AccessFlags::SHADER_READ
                    | vk::AccessFlags::SHADER_WRITE
                    | vk::AccessFlags::TRANSFER_READ
                    | vk::AccessFlags::TRANSFER_WRITE
                    | vk::AccessFlags::HOST_READ,
            );
        // SAFETY: recording state.
        unsafe {
            self.ctx.core.device().cmd_pipeline_barrier(
                self.cmd,
                vk::PipelineStageFlags::COMPUTE_SHADER | vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::COMPUTE_SHADER
                    | vk::PipelineStageFlags::TRANSFER
                    | vk::PipelineStageFlags::HOST,
                vk::DependencyFlags::empty(),
                &[mb],
                &[],
                &[],
            )
        };
    }

    fn transition(&mut self, img: &Image, to: vk::ImageLayout) {
        let from = img.layout.get();
        if from == to {
            return;
        }
        if !self
            .touched
            .iter()
            .any(|(l, _)| Arc::ptr_eq(l, &img.layout))
        {
            self.touched.push((Arc::clone(&img.layout), from));
        }
        let b = vk::ImageMemoryBarrier::default()
            .old_layout(from)
            .new_layout(to)
            .src_access_mask(vk::AccessFlags::SHADER_WRITE | vk::AccessFlags::TRANSFER_WRITE)
            .dst_access_mask(
                vk::AccessFlags::SHADER_READ
                    | vk::AccessFlags::SHADER_WRITE
                    | vk::AccessFlags::TRANSFER_READ
                    | vk::AccessFlags::TRANSFER_WRITE,
            )
            .src_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .dst_queue_family_index(vk::QUEUE_FAMILY_IGNORED)
            .image(img.raw)
            .subresource_range(color_range());
        // SAFETY: recording state; the layout tracked in `img` is the one the image will be in
        // at this point of the queue, since recorders are submitted in recording order.
        unsafe {
            self.ctx.core.device().cmd_pipeline_barrier(
                self.cmd,
                vk::PipelineStageFlags::TOP_OF_PIPE
                    | vk::PipelineStageFlags::COMPUTE_SHADER
                    | vk::PipelineStageFlags::TRANSFER,
                vk::PipelineStageFlags::COMPUTE_SHADER | vk::PipelineStageFlags::TRANSFER,
                vk::DependencyFlags::empty(),
                &[],
                &[],
                &[b],
            )
        };
        img.layout.set(to);
    }

    /// Opens a named pass: a debug label and a start timestamp.
    pub fn begin_pass(&mut self, name: &str) {
        if let Some(d) = &self.ctx.core.debug_device {
            if let Ok(c) = std::ffi::CString::new(name) {
                let label = vk::DebugUtilsLabelEXT::default().label_name(&c);
                // SAFETY: recording state; the label outlives the call.
                unsafe { d.cmd_begin_debug_utils_label(self.cmd, &label) };
            }
        }
        self.last_label = name.to_string();
        if self.query_pool != vk::QueryPool::null() && self.queries + 2 <= MAX_QUERIES {
            // SAFETY: query index within the pool, reset at begin.
            unsafe {
                self.ctx.core.device().cmd_write_timestamp(
                    self.cmd,
                    vk::PipelineStageFlags::TOP_OF_PIPE,
                    self.query_pool,
                    self.queries,
                )
            };
            self.open.push((name.to_string(), self.queries));
            self.queries += 1;
        } else {
            self.open.push((name.to_string(), u32::MAX));
        }
    }

    /// Closes the innermost open pass.
    pub fn end_pass(&mut self) {
        if let Some((name, q0)) = self.open.pop() {
            if q0 != u32::MAX {
                // SAFETY: as in begin_pass; begin_pass reserved room for this query.
                unsafe {
                    self.ctx.core.device().cmd_write_timestamp(
                        self.cmd,
                        vk::PipelineStageFlags::BOTTOM_OF_PIPE,
                        self.query_pool,
                        self.queries,
                    )
                };
                self.closed.push((name, q0, self.queries));
                self.queries += 1;
            }
            if let Some(d) = &self.ctx.core.debug_device {
                // SAFETY: matches the label opened in begin_pass.
                unsafe { d.cmd_end_debug_utils_label(self.cmd) };
            }
        }
    }

    /// Records a compute dispatch.
    ///
    /// # Errors
    /// Bindings that do not match the pipeline's layout, push constants of the wrong size,
    /// group counts beyond the device limit.
    pub fn dispatch(
        &mut self,
        p: &ComputePipeline,
        binds: &[Bind<'_>],
        push: &[u8],
        groups: [u32; 3],
    ) -> Result<()> {
        if binds.len() != p.bindings.len() {
            return Err(GpuError::Usage(format!(
                "pipeline `{}` has {} bindings, {} given",
                p.name,
                p.bindings.len(),
                binds.len()
            )));
        }
        if push.len() as u32 != p.push_constant_bytes {
            return Err(GpuError::Usage(format!(
                "pipeline `{}` takes {} push-constant bytes, {} given",
                p.name,
                p.push_constant_bytes,
                push.len()
            )));
        }
        let lim = self.ctx.info().max_compute_workgroup_count;
        for a in 0..3 {
            if groups[a] == 0 || groups[a] > lim[a] {
                return Err(GpuError::Limit {
                    name: p.name.clone(),
                    what: "maxComputeWorkGroupCount",
                    needed: groups[a] as u64,
                    limit: lim[a] as u64,
                });
            }
        }
        let range_limit = self.ctx.info().max_storage_buffer_range;
        let mut buf_infos: Vec<vk::DescriptorBufferInfo> = Vec::new();
        let mut img_infos: Vec<vk::DescriptorImageInfo> = Vec::new();
        // First pass: validate and collect infos (indices into the vectors) and the layout
        // transitions, so that a dispatch that fails records nothing.
        let mut slots: Vec<(usize, bool)> = Vec::new();
        let mut transitions: Vec<(&Image, vk::ImageLayout)> = Vec::new();
        for (i, (b, kind)) in binds.iter().zip(&p.bindings).enumerate() {
            match (b, kind) {
                (Bind::Buffer(buf), BindingKind::StorageBuffer)
                | (Bind::Range(buf, _, _), BindingKind::StorageBuffer) => {
                    let (off, size) = match b {
                        Bind::Range(_, o, s) => (*o, *s),
                        _ => (0, buf.size()),
                    };
                    if off + size > buf.size() {
                        return Err(GpuError::Usage(format!(
                            "binding {i} of `{}` overruns `{}`",
                            p.name,
                            buf.name()
                        )));
                    }
                    if size > range_limit {
                        return Err(GpuError::Limit {
                            name: buf.name().to_string(),
                            what: "maxStorageBufferRange (bind a slab instead)",
                            needed: size,
                            limit: range_limit,
                        });
                    }
                    slots.push((buf_infos.len(), true));
                    buf_infos.push(vk::DescriptorBufferInfo {
                        buffer: buf.raw,
                        offset: off,
                        range: size,
                    });
                }
                (Bind::StorageImage(img), BindingKind::StorageImage) => {
                    if img.desc.usage != ImageUsage::Storage {
                        return Err(GpuError::Usage(format!(
                            "image `{}` is not a storage image",
                            img.name
                        )));
                    }
                    transitions.push((img, vk::ImageLayout::GENERAL));
                    slots.push((img_infos.len(), false));
                    img_infos.push(vk::DescriptorImageInfo {
                        sampler: vk::Sampler::null(),
                        image_view: img.view,
                        image_layout: vk::ImageLayout::GENERAL,
                    });
                }
                (Bind::Sampled(img), BindingKind::SampledImage) => {
                    if img.desc.usage != ImageUsage::Sampled {
                        return Err(GpuError::Usage(format!(
                            "image `{}` is not a sampled image",
                            img.name
                        )));
                    }
                    transitions.push((img, vk::ImageLayout::SHADER_READ_ONLY_OPTIMAL));
                    slots.push((img_infos.len(), false));
                    img_infos.push(vk::DescriptorImageInfo {
                        sampler: self.ctx.core.sampler_linear,
                        image_view: img.view,
                        image_layout: vk::ImageLayout::SHADER_READ_ONLY_OPTIMAL,
                    });
                }
                _ => {
                    return Err(GpuError::Usage(format!(
                        "binding {i} of pipeline `{}` expects {kind:?}",
                        p.name
                    )))
                }
            }
        }
        // Pool with exactly the descriptors this dispatch needs.
        let mut sizes: Vec<vk::DescriptorPoolSize> = Vec::new();
        for kind in &p.bindings {
            let ty = match kind {
                BindingKind::StorageBuffer => vk::DescriptorType::STORAGE_BUFFER,
                BindingKind::StorageImage => vk::DescriptorType::STORAGE_IMAGE,
                BindingKind::SampledImage => vk::DescriptorType::COMBINED_IMAGE_SAMPLER,
            };
            match sizes.iter_mut().find(|s| s.ty == ty) {
                Some(s) => s.descriptor_count += 1,
                None => sizes.push(vk::DescriptorPoolSize {
                    ty,
                    descriptor_count: 1,
                }),
            }
        }
        let pool = if sizes.is_empty() {
            vk::DescriptorPool::null()
        } else {
            let pi = vk::DescriptorPoolCreateInfo::default()
                .max_sets(1)
                .pool_sizes(&sizes);
            self.ctx.core.checkpoint("descriptor pool")?;
            // SAFETY: valid device.
            let pool = unsafe { self.ctx.core.device().create_descriptor_pool(&pi, None) }
                .vk("vkCreateDescriptorPool")?;
            self.pools.push(pool);
            pool
        };
        let set = if pool == vk::DescriptorPool::null() {
            vk::DescriptorSet::null()
        } else {
            let ai = vk::DescriptorSetAllocateInfo::default()
                .descriptor_pool(pool)
                .set_layouts(std::slice::from_ref(&p.set_layout));
            self.ctx.core.checkpoint("descriptor set")?;
            // SAFETY: the pool was sized for this layout.
            unsafe { self.ctx.core.device().allocate_descriptor_sets(&ai) }
                .vk("vkAllocateDescriptorSets")?[0]
        };
        for (img, layout) in transitions {
            self.transition(img, layout);
        }
        let writes: Vec<vk::WriteDescriptorSet<'_>> = slots
            .iter()
            .zip(&p.bindings)
            .enumerate()
            .map(|(i, ((idx, is_buf), kind))| {
                let w = vk::WriteDescriptorSet::default()
                    .dst_set(set)
                    .dst_binding(i as u32)
                    .descriptor_type(match kind {
                        BindingKind::StorageBuffer => vk::DescriptorType::STORAGE_BUFFER,
                        BindingKind::StorageImage => vk::DescriptorType::STORAGE_IMAGE,
                        BindingKind::SampledImage => vk::DescriptorType::COMBINED_IMAGE_SAMPLER,
                    });
                if *is_buf {
                    w.buffer_info(std::slice::from_ref(&buf_infos[*idx]))
                } else {
                    w.image_info(std::slice::from_ref(&img_infos[*idx]))
                }
            })
            .collect();
        // SAFETY: the set, buffers and views are alive; the infos outlive the call.
        unsafe {
            if !writes.is_empty() {
                self.ctx.core.device().update_descriptor_sets(&writes, &[]);
            }
            self.ctx.core.device().cmd_bind_pipeline(
                self.cmd,
                vk::PipelineBindPoint::COMPUTE,
                p.pipeline,
            );
            if set != vk::DescriptorSet::null() {
                self.ctx.core.device().cmd_bind_descriptor_sets(
                    self.cmd,
                    vk::PipelineBindPoint::COMPUTE,
                    p.layout,
                    0,
                    &[set],
                    &[],
                );
            }
            if !push.is_empty() {
                self.ctx.core.device().cmd_push_constants(
                    self.cmd,
                    p.layout,
                    vk::ShaderStageFlags::COMPUTE,
                    0,
                    push,
                );
            }
            self.ctx
                .core
                .device()
                .cmd_dispatch(self.cmd, groups[0], groups[1], groups[2]);
        }
        self.barrier();
        Ok(())
    }

    /// Records a buffer-to-buffer copy.
    pub fn copy_buffer(
        &mut self,
        src: &Buffer,
        src_offset: u64,
        dst: &Buffer,
        dst_offset: u64,
        size: u64,
    ) {
        let region = vk::BufferCopy {
            src_offset,
            dst_offset,
            size,
        };
        // SAFETY: recording state; callers pass in-range regions (checked by Vulkan validation).
        unsafe {
            self.ctx
                .core
                .device()
                .cmd_copy_buffer(self.cmd, src.raw, dst.raw, &[region])
        };
        self.barrier();
    }

    /// Records filling a buffer range with a 32-bit pattern (size multiple of 4, or whole).
    pub fn fill_buffer(&mut self, buf: &Buffer, offset: u64, size: Option<u64>, value: u32) {
        // SAFETY: recording state.
        unsafe {
            self.ctx.core.device().cmd_fill_buffer(
                self.cmd,
                buf.raw,
                offset,
                size.unwrap_or(vk::WHOLE_SIZE),
                value,
            )
        };
        self.barrier();
    }

    /// Records an upload of `bytes` into `dst` at `offset` through a staging buffer the
    /// recorder owns until the submission completes.
    ///
    /// # Errors
    /// Staging allocation failures.
    pub fn upload(&mut self, dst: &Buffer, offset: u64, bytes: &[u8]) -> Result<()> {
        if bytes.is_empty() {
            return Ok(());
        }
        let mut st = self.ctx.create_buffer(
            BufferDesc::upload(bytes.len() as u64),
            &format!("staging for {}", dst.name()),
        )?;
        match st.mapped_mut() {
            Some(m) => m.copy_from_slice(bytes),
            None => return Err(GpuError::Usage("upload buffer is not host-visible".into())),
        }
        self.copy_buffer(&st, 0, dst, offset, bytes.len() as u64);
        self.staging.push(st);
        Ok(())
    }

    /// Records a copy of tightly packed texels from `src` (at `src_offset`) into the z-slab
    /// `[z0, z0 + depth)` of a sampled 3D (or 2D, depth 1) image.
    pub fn copy_buffer_to_image(
        &mut self,
        src: &Buffer,
        src_offset: u64,
        img: &Image,
        z0: u32,
        depth: u32,
    ) {
        self.transition(img, vk::ImageLayout::TRANSFER_DST_OPTIMAL);
        let [w, h, _] = img.desc.extent;
        let region = vk::BufferImageCopy {
            buffer_offset: src_offset,
            buffer_row_length: 0,
            buffer_image_height: 0,
            image_subresource: vk::ImageSubresourceLayers {
                aspect_mask: vk::ImageAspectFlags::COLOR,
                mip_level: 0,
                base_array_layer: 0,
                layer_count: 1,
            },
            image_offset: vk::Offset3D {
                x: 0,
                y: 0,
                z: z0 as i32,
            },
            image_extent: vk::Extent3D {
                width: w,
                height: h,
                depth,
            },
        };
        // SAFETY: recording state; image in TRANSFER_DST layout.
        unsafe {
            self.ctx.core.device().cmd_copy_buffer_to_image(
                self.cmd,
                src.raw,
                img.raw,
                vk::ImageLayout::TRANSFER_DST_OPTIMAL,
                &[region],
            )
        };
        self.barrier();
    }

    /// Records a copy of a whole image into `dst` (tightly packed texels).
    pub fn copy_image_to_buffer(&mut self, img: &Image, dst: &Buffer) {
        self.copy_image_rows_to_buffer(img, dst, img.desc.extent[1]);
    }

    /// As [`Recorder::copy_image_to_buffer`], the first `rows` rows (at most the image's) of
    /// every layer only.
    pub fn copy_image_rows_to_buffer(&mut self, img: &Image, dst: &Buffer, rows: u32) {
        self.transition(img, vk::ImageLayout::TRANSFER_SRC_OPTIMAL);
        let layout = vk::ImageLayout::TRANSFER_SRC_OPTIMAL;
        let [w, h, d] = img.desc.extent;
        let h = h.min(rows);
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
            image_offset: vk::Offset3D { x: 0, y: 0, z: 0 },
            image_extent: vk::Extent3D {
                width: w,
                height: h,
                depth: d,
            },
        };
        // SAFETY: recording state; layout matches the transition above.
        unsafe {
            self.ctx.core.device().cmd_copy_image_to_buffer(
                self.cmd,
                img.raw,
                layout,
                dst.raw,
                &[region],
            )
        };
        self.barrier();
    }

    /// Submits, waits for completion, frees transient objects and returns pass timings.
    ///
    /// # Errors
    /// Submission failures; device loss names the last pass label.
    pub fn submit(mut self) -> Result<Timings> {
        while !self.open.is_empty() {
            self.end_pass();
        }
        let core = &self.ctx.core;
        let d = core.device();
        // SAFETY: recording state.
        unsafe { d.end_command_buffer(self.cmd) }.vk("vkEndCommandBuffer")?;
        self.recording = false;
        let fi = vk::FenceCreateInfo::default();
        core.checkpoint("fence")?;
        // SAFETY: valid device.
        let fence = unsafe { d.create_fence(&fi, None) }.vk("vkCreateFence")?;
        let si = vk::SubmitInfo::default().command_buffers(std::slice::from_ref(&self.cmd));
        // SAFETY: the command buffer is complete; the queue is used from one thread at a time.
        let r = unsafe { d.queue_submit(core.queue, &[si], fence) };
        // Once on the queue, the recorded layout transitions happen.
        self.submitted = r.is_ok();
        // SAFETY: the fence belongs to the submission above.
        let r = r.and_then(|_| unsafe { d.wait_for_fences(&[fence], true, u64::MAX) });
        // SAFETY: the fence has signalled (or submission failed); it is not in use.
        unsafe { d.destroy_fence(fence, None) };
        if let Err(e) = r {
            return Err(if e == vk::Result::ERROR_DEVICE_LOST {
                GpuError::DeviceLost {
                    pass: self.last_label.clone(),
                }
            } else {
                GpuError::Vk {
                    call: "vkQueueSubmit/vkWaitForFences",
                    result: e,
                }
            });
        }
        let mut t = Timings::default();
        if self.queries > 0 {
            let mut data = vec![0u64; self.queries as usize];
            // SAFETY: all queries were written by the completed submission.
            unsafe {
                d.get_query_pool_results(
                    self.query_pool,
                    0,
                    &mut data,
                    vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WAIT,
                )
            }
            .vk("vkGetQueryPoolResults")?;
            let period = self.ctx.info().timestamp_period_ns;
            let mut closed = std::mem::take(&mut self.closed);
            closed.sort_by_key(|c| c.1);
            for (name, a, b) in closed {
                let ms = data[b as usize].wrapping_sub(data[a as usize]) as f64 * period * 1e-6;
                t.passes.push((name, ms));
            }
        }
        Ok(t)
    }
}

impl Drop for Recorder<'_> {
    fn drop(&mut self) {
        let core = &self.ctx.core;
        let d = core.device();
        // SAFETY: either the submission completed (submit waited on its fence) or the command
        // buffer was never submitted; nothing below is in use by the GPU.
        unsafe {
            if self.recording {
                let _ = d.end_command_buffer(self.cmd);
            }
            for p in self.pools.drain(..) {
                d.destroy_descriptor_pool(p, None);
            }
            d.destroy_query_pool(self.query_pool, None);
            if let Ok(pool) = core.command_pool.lock() {
                d.free_command_buffers(*pool, &[self.cmd]);
            }
        }
        Live::sub(&core.live.command_buffers);
        if !self.submitted {
            for (layout, before) in self.touched.drain(..) {
                layout.set(before);
            }
        }
        // The staging buffers drop with the recorder's fields, after the command buffer.
    }
}
