// SPDX-License-Identifier: MIT OR Apache-2.0
// One EM pass over weighted 2D feature vectors: the E-step (responsibilities in the log
// domain) fused with the M-step's sufficient statistics, about a shift per component
// (the component's current mean), reduced to one partial per workgroup.
//   per component j: n_j = Σ w r_j, s_j = Σ w r_j d, m_j = Σ w r_j d dᵀ with d = x − shift_j
//   and the total Σ w log p(x)  (or, for groups, the Verbeek et al. 2006 lower bound).
// Reduction: grid-stride loop with accumulators in registers, subgroupAdd, one shared-
// memory step and a single barrier (LAVAPIPE.md: barriers are what costs on llvmpipe).
// Spaces: normalized feature coordinates (SPEC §2).
#version 460
#include "version.glsl"

layout(local_size_x_id = 0) in;
layout(constant_id = 1) const uint K = 1;          // components: a fit pays for exactly K
layout(constant_id = 2) const uint NSUB = 8;       // max subgroups per workgroup (queried)
layout(constant_id = 3) const uint INPUT = 0;      // 0: vec2 points, 1: weighted groups

const uint STATS = 6u * K + 1u;

// INPUT 0: tightly packed vec2 per voxel (the feature chunks of features::gpu).
layout(std430, binding = 0) readonly buffer Points { vec2 points[]; };
// INPUT 1: per group {mean.xy, weight, pad, cov.xx, cov.xy, cov.yy, pad} (8 floats).
layout(std430, binding = 1) readonly buffer Groups { vec4 groups[]; };

// Per component: {log_norm, shift.x, shift.y, pad, p.xx, p.xy, p.yy, pad} where
// log_norm = log π_j − log 2π − ½ log|Σ_j| and p = Σ_j⁻¹ (symmetric).
layout(std430, binding = 2) readonly buffer Params { vec4 params[]; };
layout(std430, binding = 3) writeonly buffer Partials { float partials[]; };

layout(push_constant) uniform Push {
    uint count;        // points or groups in this dispatch
    uint out_base;     // first workgroup slot of this dispatch in `partials`
} pc;

shared float s_red[NSUB * STATS];

void main() {
    float acc[STATS];
    for (uint s = 0u; s < STATS; ++s) acc[s] = 0.0;
    // The log-likelihood drives convergence and the monotonicity check, so each invocation
    // sums it with Kahan compensation; `precise` keeps the compiler from folding it away.
    precise float ll_sum = 0.0;
    precise float ll_comp = 0.0;

    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint t = gl_GlobalInvocationID.x; t < pc.count; t += stride) {
        vec2 x;
        float w = 1.0;
        vec3 c = vec3(0.0);
        if (INPUT == 0u) {
            x = points[t];
        } else {
            vec4 g0 = groups[2u * t];
            x = g0.xy;
            w = g0.z;
            c = groups[2u * t + 1u].xyz;
        }
        // Log-domain E-step: l_j = log π_j N(x | μ_j, Σ_j) (− ½ tr(P_j C) for groups).
        float l[K];
        float lmax = -3.0e38;
        for (uint j = 0u; j < K; ++j) {
            vec4 a = params[2u * j];
            vec3 p = params[2u * j + 1u].xyz;
            vec2 d = x - a.yz;
            float q = p.x * d.x * d.x + 2.0 * p.y * d.x * d.y + p.z * d.y * d.y;
            if (INPUT == 1u) q += p.x * c.x + 2.0 * p.y * c.y + p.z * c.z;
            l[j] = a.x - 0.5 * q;
            lmax = max(lmax, l[j]);
        }
        float sum = 0.0;
        for (uint j = 0u; j < K; ++j) {
            l[j] = exp(l[j] - lmax);
            sum += l[j];
        }
        float inv = w / sum;
        precise float term = w * (lmax + log(sum)) - ll_comp;
        precise float next = ll_sum + term;
        ll_comp = (next - ll_sum) - term;
        ll_sum = next;
        for (uint j = 0u; j < K; ++j) {
            float r = l[j] * inv;
            vec2 d = x - params[2u * j].yz;
            acc[6u * j + 0u] += r;
            acc[6u * j + 1u] += r * d.x;
            acc[6u * j + 2u] += r * d.y;
            acc[6u * j + 3u] += r * (d.x * d.x + c.x);
            acc[6u * j + 4u] += r * (d.x * d.y + c.y);
            acc[6u * j + 5u] += r * (d.y * d.y + c.z);
        }
    }

    acc[6u * K] = ll_sum;
    for (uint s = 0u; s < STATS; ++s) {
        float v = subgroupAdd(acc[s]);
        if (subgroupElect()) s_red[gl_SubgroupID * STATS + s] = v;
    }
    barrier();
    // Invocations split the STATS values of the final per-workgroup sum among themselves.
    for (uint s = gl_LocalInvocationIndex; s < STATS; s += gl_WorkGroupSize.x) {
        float v = 0.0;
        for (uint g = 0u; g < gl_NumSubgroups; ++g) v += s_red[g * STATS + s];
        partials[(pc.out_base + gl_WorkGroupID.x) * STATS + s] = v;
    }
}
