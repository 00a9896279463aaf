// SPDX-License-Identifier: MIT OR Apache-2.0
// The feature space (docs/features.md) over one z-slab of a volume.
// Input: value' (already min-max normalized on the host in f64) for the slab's layers plus
// one halo layer on each side where they exist; NaN marks a missing voxel. Gradient:
// numpy.gradient semantics in units of the smallest spacing (central differences inside,
// one-sided on border faces and next to missing voxels).
// MODE VX_FEATURES_MODE_GRADIENT_MAX: per-workgroup max |∇value'| (a partial for the global
// max).
// MODE VX_FEATURES_MODE_CLASSIFY: features (value', |∇value'|·g_scale clamped to [0,1]) written as vec2 per voxel,
//         optionally packed to unorm16x2 (unorm16x4 with a validity channel when WRITE_VALID) for the sampled 3D image, and a 2D histogram with
//         per-bin count and moments about the bin centre in 64-bit fixed point.
// Spaces: voxel index (i, j, k), k global; buffers hold slab-local voxel indices.
#version 460
#include "version.glsl"
#include "shader_ids.glsl"
#include "fixed64.glsl"

layout(local_size_x_id = VX_FEATURES_SPEC_LOCAL) in;               // VX_FEATURES_LOCAL
layout(constant_id = VX_FEATURES_SPEC_MODE) const uint MODE = 0;   // VX_FEATURES_MODE_*
layout(constant_id = VX_FEATURES_SPEC_WRITE_PACKED) const bool WRITE_PACKED = false;
layout(constant_id = VX_FEATURES_SPEC_WRITE_HISTOGRAM) const bool WRITE_HISTOGRAM = true;
// Packed texels are unorm16x4 (value', gradient', valid, 0), two words per voxel.
layout(constant_id = VX_FEATURES_SPEC_WRITE_VALID) const bool WRITE_VALID = false;

layout(std430, binding = 0) readonly buffer Values { float values[]; };
layout(std430, binding = 1) writeonly buffer Features { vec2 features[]; };
layout(std430, binding = 2) writeonly buffer Packed { uint packed_uv[]; };
layout(std430, binding = 3) buffer Hist { uint hist[]; };
layout(std430, binding = 4) writeonly buffer Partials { float partial_max[]; };

layout(push_constant) uniform Push {
    uint nx, ny, nz;       // whole-volume dims
    uint z_begin;          // first layer (global) this dispatch outputs
    uint z_count;          // layers output
    uint buf_z0;           // global layer stored at values[0]
    float inv_hx, inv_hy, inv_hz; // 1 / (spacing / min spacing)
    float g_scale;         // 1 / max |∇value'| (MODE VX_FEATURES_MODE_CLASSIFY)
    uint bins_x, bins_y;
} pc;

shared float s_max[VX_FEATURES_LOCAL];

float val(uint i, uint j, uint k) {
    return values[i + pc.nx * (j + pc.ny * (k - pc.buf_z0))];
}

// Missing voxels (NaN/Inf in the input, features::voxel_valid) carry exponent bits all
// ones; the bit test survives any floating-point optimization.
bool present(float x) {
    return (floatBitsToUint(x) & 0x7f800000u) != 0x7f800000u;
}

// One axis of numpy.gradient (features::deriv): central with both neighbours present,
// one-sided with one (a border face or a missing neighbour), 0 with neither.
float deriv(float fm, bool hm, float f0, float fp, bool hp, float inv_h) {
    if (hm && hp) return (fp - fm) * (0.5 * inv_h);
    if (hp) return (fp - f0) * inv_h;
    if (hm) return (f0 - fm) * inv_h;
    return 0.0;
}

// |∇value'| at a present voxel.
float grad_mag(uint i, uint j, uint k, float f0) {
    float fxm = i > 0u ? val(i - 1u, j, k) : f0;
    float fxp = i + 1u < pc.nx ? val(i + 1u, j, k) : f0;
    float fym = j > 0u ? val(i, j - 1u, k) : f0;
    float fyp = j + 1u < pc.ny ? val(i, j + 1u, k) : f0;
    float fzm = k > 0u ? val(i, j, k - 1u) : f0;
    float fzp = k + 1u < pc.nz ? val(i, j, k + 1u) : f0;
    vec3 g = vec3(deriv(fxm, i > 0u && present(fxm), f0, fxp, i + 1u < pc.nx && present(fxp), pc.inv_hx),
                  deriv(fym, j > 0u && present(fym), f0, fyp, j + 1u < pc.ny && present(fyp), pc.inv_hy),
                  deriv(fzm, k > 0u && present(fzm), f0, fzp, k + 1u < pc.nz && present(fzp), pc.inv_hz));
    return length(g);
}

uint axis_bin(float x, uint b) {
    return min(uint(max(floor(x * float(b)), 0.0)), b - 1u);
}

void main() {
    uint layer = pc.nx * pc.ny;
    uint n = layer * pc.z_count;
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    float local_max = 0.0;
    for (uint t = gl_GlobalInvocationID.x; t < n; t += stride) {
        uint i = t % pc.nx;
        uint j = (t / pc.nx) % pc.ny;
        uint k = pc.z_begin + t / layer;
        float f0 = val(i, j, k);
        if (!present(f0)) {
            // A missing voxel: features (0, 0), no part in the max or the histogram.
            if (MODE != VX_FEATURES_MODE_GRADIENT_MAX) {
                features[t] = vec2(0.0);
                if (WRITE_PACKED && WRITE_VALID) {
                    packed_uv[2u * t] = 0u;
                    packed_uv[2u * t + 1u] = 0u;
                } else if (WRITE_PACKED) {
                    packed_uv[t] = 0u;
                }
            }
            continue;
        }
        float g = grad_mag(i, j, k, f0);
        if (MODE == VX_FEATURES_MODE_GRADIENT_MAX) {
            local_max = max(local_max, g);
        } else {
            float v = clamp(f0, 0.0, 1.0);
            float gn = clamp(g * pc.g_scale, 0.0, 1.0);
            features[t] = vec2(v, gn);
            if (WRITE_PACKED && WRITE_VALID) {
                packed_uv[2u * t] = packUnorm2x16(vec2(v, gn));
                packed_uv[2u * t + 1u] = packUnorm2x16(vec2(1.0, 0.0));
            } else if (WRITE_PACKED) {
                packed_uv[t] = packUnorm2x16(vec2(v, gn));
            }
            if (WRITE_HISTOGRAM) {
                uint bx = axis_bin(v, pc.bins_x);
                uint by = axis_bin(gn, pc.bins_y);
                // Deviation from the bin centre in units of the bin width, in [-0.5, 0.5].
                // fma rounds once, so the deviation is exact to 2^-25 bin widths.
                float dx = fma(v, float(pc.bins_x), -(float(bx) + 0.5));
                float dy = fma(gn, float(pc.bins_y), -(float(by) + 0.5));
                const float S = 2147483648.0; // 2^31: |dx|·S ≤ 2^30 fits an int
                uint base = (bx + pc.bins_x * by) * 12u;
                ACC64_ADD(hist, base + 0u, 1);
                ACC64_ADD(hist, base + 2u, int(round(dx * S)));
                ACC64_ADD(hist, base + 4u, int(round(dy * S)));
                ACC64_ADD(hist, base + 6u, int(round(dx * dx * S)));
                ACC64_ADD(hist, base + 8u, int(round(dx * dy * S)));
                ACC64_ADD(hist, base + 10u, int(round(dy * dy * S)));
            }
        }
    }
    if (MODE == VX_FEATURES_MODE_GRADIENT_MAX) {
        // Subgroup reduction first, one shared-memory step, a single barrier: the cheapest reduction on lavapipe's subgroup-8 devices.
        float m = subgroupMax(local_max);
        if (subgroupElect()) s_max[gl_SubgroupID] = m;
        barrier();
        if (gl_LocalInvocationIndex == 0u) {
            float r = 0.0;
            for (uint s = 0u; s < gl_NumSubgroups; ++s) r = max(r, s_max[s]);
            partial_max[gl_WorkGroupID.x] = r;
        }
    }
}
