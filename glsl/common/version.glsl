// SPDX-License-Identifier: MIT OR Apache-2.0
// Shared preamble of all voxmix shaders.
#extension GL_KHR_shader_subgroup_arithmetic : require
#extension GL_KHR_shader_subgroup_basic : require
