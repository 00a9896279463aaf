//! The Vulkan core: the only module that touches ash and gpu-allocator.
