//! Compute pipelines from embedded SPIR-V, with specialization constants.
//!
//! A pipeline declares its descriptor bindings (set 0, binding i = `bindings[i]`) and the
//! size of its push-constant block next to the shader that uses them; the shader's
//! `layout(binding = i)` must match. Specialization constants are how a scene leaves out
//! what it does not need (component counts, integration modes, shading on/off): the driver
//! compiles a pipeline for exactly that configuration.

use std::sync::Arc;

use ash::vk;

use super::context::{Context, Core, Live};
use super::error::{GpuError, Result, VkCtx};

/// Kind of one descriptor binding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum BindingKind {
    /// `buffer` block (std430).
    StorageBuffer,
    /// `image2D`/`image3D` with a format qualifier.
    StorageImage,
    /// `sampler3D`/`sampler2D` combined with the context's linear clamp-to-edge sampler.
    SampledImage,
}

impl BindingKind {
    fn vk(self) -> vk::DescriptorType {
        match self {
            Self::StorageBuffer => vk::DescriptorType::STORAGE_BUFFER,
            Self::StorageImage => vk::DescriptorType::STORAGE_IMAGE,
            Self::SampledImage => vk::DescriptorType::COMBINED_IMAGE_SAMPLER,
        }
    }
}

/// Value of one specialization constant (`layout(constant_id = N) const ...`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SpecValue {
    U32(u32),
    I32(i32),
    F32(f32),
    /// GLSL `bool` specialization constants are 32-bit.
    Bool(bool),
}

impl SpecValue {
    fn bytes(self) -> [u8; 4] {
        match self {
            Self::U32(v) => v.to_ne_bytes(),
            Self::I32(v) => v.to_ne_bytes(),
            Self::F32(v) => v.to_ne_bytes(),
            Self::Bool(b) => u32::from(b).to_ne_bytes(),
        }
    }
}

/// Everything needed to build a compute pipeline.
#[derive(Clone, Debug)]
pub struct PipelineDesc<'a> {
    /// Debug name.
    pub name: &'a str,
    /// SPIR-V bytes (from `gpu::shaders`).
    pub spirv: &'a [u8],
    /// Descriptor bindings of set 0, in binding order.
    pub bindings: &'a [BindingKind],
    /// Push-constant block size in bytes (0 for none).
    pub push_constant_bytes: u32,
    /// Specialization constants as (constant_id, value).
    pub spec: &'a [(u32, SpecValue)],
}

/// A compute pipeline with its layouts. Destroyed when dropped (the GPU must no longer use
/// it, which holds between voxmix's synchronous submissions).
pub struct ComputePipeline {
    core: Arc<Core>,
    pub(crate) pipeline: vk::Pipeline,
    pub(crate) layout: vk::PipelineLayout,
    pub(crate) set_layout: vk::DescriptorSetLayout,
    pub(crate) bindings: Vec<BindingKind>,
    pub(crate) push_constant_bytes: u32,
    pub(crate) name: String,
}

impl ComputePipeline {
    /// Debug name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

impl Drop for ComputePipeline {
    fn drop(&mut self) {
        // SAFETY: idle objects destroyed once; the null handles of a half-built pipeline are
        // no-ops.
        unsafe {
            let d = self.core.device();
            d.destroy_pipeline(self.pipeline, None);
            d.destroy_pipeline_layout(self.layout, None);
            d.destroy_descriptor_set_layout(self.set_layout, None);
        }
        Live::sub(&self.core.live.pipelines);
    }
}

/// A shader module that lives only while its pipeline is created.
struct Module<'a>(&'a Core, vk::ShaderModule);

impl Drop for Module<'_> {
    fn drop(&mut self) {
        // SAFETY: a module is only needed during pipeline creation.
        unsafe { self.0.device().destroy_shader_module(self.1, None) };
    }
}

impl Context {
    /// Builds a compute pipeline.
    ///
    /// # Errors
    /// Malformed SPIR-V, push constants beyond the device limit, or driver failures.
    pub fn create_pipeline(&self, desc: &PipelineDesc<'_>) -> Result<ComputePipeline> {
        if desc.push_constant_bytes > self.info().max_push_constants_size {
            return Err(GpuError::Limit {
                name: desc.name.into(),
                what: "maxPushConstantsSize",
                needed: desc.push_constant_bytes as u64,
                limit: self.info().max_push_constants_size as u64,
            });
        }
        let core = &self.core;
        let words = ash::util::read_spv(&mut std::io::Cursor::new(desc.spirv))
            .map_err(|e| GpuError::Usage(format!("SPIR-V of `{}` is malformed: {e}", desc.name)))?;
        let module_info = vk::ShaderModuleCreateInfo::default().code(&words);
        core.checkpoint("shader module")?;
        // SAFETY: valid device; SPIR-V words produced by shaderc at build time.
        let module = Module(
            core,
            unsafe { core.device().create_shader_module(&module_info, None) }
                .vk("vkCreateShaderModule")?,
        );
        // From here on, dropping `p` on an error path destroys what exists.
        Live::add(&core.live.pipelines);
        let mut p = ComputePipeline {
            core: Arc::clone(core),
            pipeline: vk::Pipeline::null(),
            layout: vk::PipelineLayout::null(),
            set_layout: vk::DescriptorSetLayout::null(),
            bindings: desc.bindings.to_vec(),
            push_constant_bytes: desc.push_constant_bytes,
            name: desc.name.to_string(),
        };
        let binding_infos: Vec<vk::DescriptorSetLayoutBinding<'_>> = desc
            .bindings
            .iter()
            .enumerate()
            .map(|(i, b)| {
                vk::DescriptorSetLayoutBinding::default()
                    .binding(i as u32)
                    .descriptor_type(b.vk())
                    .descriptor_count(1)
                    .stage_flags(vk::ShaderStageFlags::COMPUTE)
            })
            .collect();
        let sl_info = vk::DescriptorSetLayoutCreateInfo::default().bindings(&binding_infos);
        core.checkpoint("descriptor set layout")?;
        // SAFETY: valid device and create-info.
        p.set_layout = unsafe { core.device().create_descriptor_set_layout(&sl_info, None) }
            .vk("vkCreateDescriptorSetLayout")?;
        let ranges = [vk::PushConstantRange {
            stage_flags: vk::ShaderStageFlags::COMPUTE,
            offset: 0,
            size: desc.push_constant_bytes,
        }];
        let pl_info = vk::PipelineLayoutCreateInfo::default()
            .set_layouts(std::slice::from_ref(&p.set_layout))
            .push_constant_ranges(if desc.push_constant_bytes > 0 {
                &ranges[..]
            } else {
                &[]
            });
        core.checkpoint("pipeline layout")?;
        // SAFETY: as above.
        p.layout = unsafe { core.device().create_pipeline_layout(&pl_info, None) }
            .vk("vkCreatePipelineLayout")?;
        let mut data = Vec::with_capacity(desc.spec.len() * 4);
        let mut entries = Vec::with_capacity(desc.spec.len());
        for (i, (id, v)) in desc.spec.iter().enumerate() {
            data.extend_from_slice(&v.bytes());
            entries.push(vk::SpecializationMapEntry {
                constant_id: *id,
                offset: (i * 4) as u32,
                size: 4,
            });
        }
        let spec_info = vk::SpecializationInfo::default()
            .map_entries(&entries)
            .data(&data);
        let stage = vk::PipelineShaderStageCreateInfo::default()
            .stage(vk::ShaderStageFlags::COMPUTE)
            .module(module.1)
            .name(c"main")
            .specialization_info(&spec_info);
        let cinfo = vk::ComputePipelineCreateInfo::default()
            .stage(stage)
            .layout(p.layout);
        core.checkpoint("pipeline")?;
        // SAFETY: all referenced objects are alive for the call.
        let res = unsafe {
            core.device()
                .create_compute_pipelines(vk::PipelineCache::null(), &[cinfo], None)
        };
        drop(module);
        p.pipeline = match res {
            Ok(v) => v[0],
            Err((_, e)) => {
                return Err(GpuError::Vk {
                    call: "vkCreateComputePipelines",
                    result: e,
                })
            }
        };
        core.set_name(p.pipeline, desc.name);
        Ok(p)
    }
}
