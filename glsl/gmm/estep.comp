// SPDX-License-Identifier: MIT OR Apache-2.0
// One EM pass over weighted 2D feature vectors: the E-step (responsibilities in the log
// domain) fused with the M-step's sufficient statistics, about a shift per component
// (the component's current mean), reduced to one partial per workgroup.
//   per component j: n_j = Σ w r_j, s_j = Σ w r_j d, m_j = Σ w r_j d dᵀ with d = x − shift_j
//   and the total Σ w log₂ p(x)  (or, for groups, the Verbeek et al. 2006 lower bound), in
//   log₂ units: the host multiplies it by ln 2 (in f64).
// Reduction: grid-stride loop with accumulators in registers, subgroupAdd, one shared-
// memory step and a single barrier (barriers are expensive on CPU devices).
// Throughput: the component parameters live in registers for the whole loop (a CPU device
// fetches storage-buffer words lane by lane, so loads inside the voxel loop would dominate),
// work is in log₂ units (exp2/log2 without the extra multiplies), two voxels are fetched
// per 16-byte load, and four share one log2.
// Spaces: normalized feature coordinates (docs/features.md).
#version 460
#include "version.glsl"
#include "shader_ids.glsl"

layout(local_size_x_id = VX_ESTEP_SPEC_LOCAL) in;             // VX_ESTEP_LOCAL
layout(constant_id = VX_ESTEP_SPEC_K) const uint K = 1;       // components: a fit pays for exactly K
layout(constant_id = VX_ESTEP_SPEC_NSUB) const uint NSUB = 8; // max subgroups per workgroup (queried)
layout(constant_id = VX_ESTEP_SPEC_INPUT) const uint INPUT = 0; // VX_ESTEP_INPUT_POINTS or _GROUPS

const uint STATS = 6u * K + 1u;

// INPUT 0: tightly packed vec2 per voxel (the feature chunks of features::gpu), read as
// pairs of voxels; an odd last voxel is read by its two scalars (in bounds).
layout(std430, binding = 0) readonly buffer Points { vec4 pairs[]; };
// INPUT 1: per group {mean.xy, weight, pad, cov.xx, cov.xy, cov.yy, pad} (8 floats).
layout(std430, binding = 1) readonly buffer Groups { vec4 groups[]; };

// Per component, prepared on the host in log₂ units:
//   {c, shift.x, shift.y, r11, m, r22, pad, pad} with
//   c = log₂ e · (log π_j − log 2π − ½ log|Σ_j|) and the whitening of the Cholesky factor
//   L of Σ_j = L Lᵀ scaled by σ = √(½ log₂ e): r11 = σ / L_xx, m = L_yx / L_xx = Σ_xy / Σ_xx,
//   r22 = σ / L_yy, so that with z = (r11 dx, r22 (dy − m dx)) log₂ π_j N(x) = c − |z|².
//   The whitened form keeps f32 accuracy for nearly singular (strongly correlated)
//   covariances, where the expanded quadratic form cancels terms of size |P| d² (its error
//   grows with Σ's condition number; that of the whitened form with its square root).
//   Groups add −tr(σ² P C) = −(r11² C_xx + r22² (m² C_xx − 2m C_xy + C_yy)).
layout(std430, binding = 2) readonly buffer Params { vec4 params[]; };
layout(std430, binding = 3) writeonly buffer Partials { float partials[]; };

layout(push_constant) uniform Push {
    uint count;        // points or groups in this dispatch
    uint out_base;     // first workgroup slot of this dispatch in `partials`
} pc;

shared float s_red[NSUB * STATS];

// Per-invocation state (registers): parameters and accumulators.
float g_c[K];
vec2 g_mu[K];
vec3 g_a[K];
float g_n[K];
vec2 g_s[K];
vec3 g_m[K];

// The log-likelihood drives convergence and the monotonicity check, so each invocation
// sums it with Kahan compensation; `precise` keeps the compiler from folding it away.
void add_ll(inout float ll, inout float llc, float v) {
    precise float term = v - llc;
    precise float next = ll + term;
    precise float comp = (next - ll) - term;
    llc = comp;
    ll = next;
}

// E-step for one point of weight w (with within-group covariance cv for groups): adds its
// statistics and returns lmax and Σ_j 2^(l_j − lmax) so that log₂ p(x) = lmax + log₂ sum.
void visit(vec2 x, float w, vec3 cv, out float lmax, out float sum) {
    float l[K];
    vec2 d[K];
    lmax = -3.0e38;
    for (uint j = 0u; j < K; ++j) {
        d[j] = x - g_mu[j];
        vec3 a = g_a[j];                    // (r11, m, r22)
        vec2 z = vec2(a.x * d[j].x, a.z * (d[j].y - a.y * d[j].x));
        l[j] = g_c[j] - dot(z, z);
        if (INPUT == VX_ESTEP_INPUT_GROUPS) {
            l[j] -= a.x * a.x * cv.x + a.z * a.z * (a.y * a.y * cv.x - 2.0 * a.y * cv.y + cv.z);
        }
        lmax = max(lmax, l[j]);
    }
    sum = 0.0;
    for (uint j = 0u; j < K; ++j) {
        l[j] = exp2(l[j] - lmax);
        sum += l[j];
    }
    float inv = w / sum;
    for (uint j = 0u; j < K; ++j) {
        float r = l[j] * inv;
        vec2 rd = r * d[j];
        g_n[j] += r;
        g_s[j] += rd;
        g_m[j] += vec3(rd.x * d[j].x, rd.x * d[j].y, rd.y * d[j].y);
        if (INPUT == VX_ESTEP_INPUT_GROUPS) g_m[j] += r * cv;
    }
}

void main() {
    for (uint j = 0u; j < K; ++j) {
        vec4 p0 = params[2u * j];
        g_c[j] = p0.x;
        g_mu[j] = p0.yz;
        g_a[j] = vec3(p0.w, params[2u * j + 1u].xy);
        g_n[j] = 0.0;
        g_s[j] = vec2(0.0);
        g_m[j] = vec3(0.0);
    }
    precise float ll = 0.0;
    precise float llc = 0.0;

    uint gid = gl_GlobalInvocationID.x;
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    if (INPUT == VX_ESTEP_INPUT_POINTS) {
        // Four voxels (two pairs) per iteration share one log2 and one compensated add:
        // each sum lies in [1, K], so the product stays below K⁴ ≤ 2²⁰ (K ≤ 32).
        uint npairs = pc.count / 2u;
        uint nquads = npairs / 2u;
        for (uint t = gid; t < nquads; t += stride) {
            vec4 xa = pairs[2u * t];
            vec4 xb = pairs[2u * t + 1u];
            float m0, s0, m1, s1, m2, s2, m3, s3;
            visit(xa.xy, 1.0, vec3(0.0), m0, s0);
            visit(xa.zw, 1.0, vec3(0.0), m1, s1);
            visit(xb.xy, 1.0, vec3(0.0), m2, s2);
            visit(xb.zw, 1.0, vec3(0.0), m3, s3);
            add_ll(ll, llc, ((m0 + m1) + (m2 + m3)) + log2((s0 * s1) * (s2 * s3)));
        }
        if ((npairs & 1u) == 1u && gid == 0u) {
            vec4 x2 = pairs[npairs - 1u];
            float m0, s0, m1, s1;
            visit(x2.xy, 1.0, vec3(0.0), m0, s0);
            visit(x2.zw, 1.0, vec3(0.0), m1, s1);
            add_ll(ll, llc, (m0 + m1) + log2(s0 * s1));
        }
        if ((pc.count & 1u) == 1u && gid == 0u) {
            float m0, s0;
            visit(vec2(pairs[npairs].x, pairs[npairs].y), 1.0, vec3(0.0), m0, s0);
            add_ll(ll, llc, m0 + log2(s0));
        }
    } else {
        for (uint t = gid; t < pc.count; t += stride) {
            vec4 g0 = groups[2u * t];
            vec3 cv = groups[2u * t + 1u].xyz;
            float m0, s0;
            visit(g0.xy, g0.z, cv, m0, s0);
            add_ll(ll, llc, g0.z * (m0 + log2(s0)));
        }
    }

    for (uint j = 0u; j < K; ++j) {
        float v[6] = float[6](g_n[j], g_s[j].x, g_s[j].y, g_m[j].x, g_m[j].y, g_m[j].z);
        for (uint s = 0u; s < 6u; ++s) {
            float r = subgroupAdd(v[s]);
            if (subgroupElect()) s_red[gl_SubgroupID * STATS + 6u * j + s] = r;
        }
    }
    float r = subgroupAdd(ll);
    if (subgroupElect()) s_red[gl_SubgroupID * STATS + 6u * K] = r;
    barrier();
    // Invocations split the STATS values of the final per-workgroup sum among themselves.
    for (uint s = gl_LocalInvocationIndex; s < STATS; s += gl_WorkGroupSize.x) {
        float v = 0.0;
        for (uint g = 0u; g < gl_NumSubgroups; ++g) v += s_red[g * STATS + s];
        partials[(pc.out_base + gl_WorkGroupID.x) * STATS + s] = v;
    }
}
