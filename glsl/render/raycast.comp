// SPDX-License-Identifier: MIT OR Apache-2.0
// ETF ray caster (SPEC §4–5): one ray per invocation, front-to-back compositing of the
// extinction τ(x) = Σ_j τ_j(x) and emission Σ_j τ_j(x) c_j along the ray.
// Phases: setup (camera ray, SPEC §5) → entry/exit (ray–box) → march {sample, classify,
// composite, terminate} → finalize (background). Analytic mode integrates each segment
// between consecutive samples exactly for linearly varying features (etf.glsl, Wang et al.
// eqs. 10–11); numeric mode evaluates τ at the segment start and absorbs exp(−τ·d).
// Spaces: world (SPEC §1, box [0, extent]); texture = world / extent (voxel centres at
// (i+0.5)/n, so clamp-to-edge sampling is SPEC §4's "clamped outside the centres");
// lengths d in units of the smallest spacing.
#version 460
#include "version.glsl"
#include "etf.glsl"
#include "camera.glsl"

layout(local_size_x = 8, local_size_y = 8) in;
layout(constant_id = 0) const uint NUM_ETF = 1;      // visible ETFs only: a scene pays for what it shows
layout(constant_id = 1) const uint MODE = 0;         // 0 analytic, 1 numeric
layout(constant_id = 2) const bool SHADING = false;  // gradient-based headlight shading
layout(constant_id = 3) const bool SKIP = false;     // empty-space skipping through brick flags
layout(constant_id = 4) const bool JITTER = false;   // per-pixel start offset in [0, step)
layout(constant_id = 5) const bool CULL = false;     // per-brick ETF masks: skip ETFs a brick cannot see

layout(binding = 0) uniform sampler3D features;
layout(std430, binding = 1) readonly buffer Etfs { Etf etfs[]; };
layout(binding = 2, rgba32f) uniform writeonly image2D target;
// Per brick: bit j set when ETF j may reach its share of the skip bound inside the brick;
// 0 marks a brick every ETF leaves below it (skipped whole when SKIP).
layout(std430, binding = 3) readonly buffer Bricks { uint brick_active[]; };
layout(std430, binding = 4) readonly buffer FrameBlock {
    Camera camera;     // SPEC §5, packed by render::camera::CameraGpu
    vec4 box;          // xyz extent; w: unit length (smallest spacing)
    vec4 background;   // rgba
    vec4 march;        // x: step (units), y: T threshold, z: jitter seed, w: shading ambient
    uvec4 grid;        // bricks along x, y, z; brick edge in voxels
    vec4 dims;         // volume dims (float), w unused
} frame;

vec2 sample_features(vec3 p) {
    return texture(features, p / frame.box.xyz).xy;
}

float hash(uvec2 p, float seed) {
    uint h = p.x * 1664525u + p.y * 1013904223u + floatBitsToUint(seed) * 2654435761u;
    h ^= h >> 16; h *= 0x7feb352du; h ^= h >> 15; h *= 0x846ca68bu; h ^= h >> 16;
    return float(h >> 8) * (1.0 / 16777216.0);
}

uint brick_index(vec3 p) {
    vec3 v = clamp(floor(p / frame.box.xyz * frame.dims.xyz), vec3(0.0), frame.dims.xyz - 1.0);
    uvec3 b = uvec3(v) / frame.grid.w;
    return b.x + frame.grid.x * (b.y + frame.grid.y * b.z);
}

// Far end (ray parameter) of the brick containing p.
float brick_exit(vec3 o, vec3 d, vec3 p) {
    vec3 vox = frame.box.xyz / frame.dims.xyz;
    vec3 v = clamp(floor(p / vox), vec3(0.0), frame.dims.xyz - 1.0);
    vec3 b = floor(v / float(frame.grid.w));
    vec3 lo = b * float(frame.grid.w) * vox;
    vec3 hi = min((b + 1.0) * float(frame.grid.w) * vox, frame.box.xyz);
    vec3 inv = 1.0 / d;
    vec3 t0 = (lo - o) * inv, t1 = (hi - o) * inv;
    vec3 tf = max(t0, t1);
    return min(min(tf.x, tf.y), tf.z);
}

vec3 shade(vec3 p, vec3 dir, vec3 c) {
    vec3 h = frame.box.xyz / frame.dims.xyz;
    vec3 g = vec3(
        texture(features, (p + vec3(h.x, 0, 0)) / frame.box.xyz).x - texture(features, (p - vec3(h.x, 0, 0)) / frame.box.xyz).x,
        texture(features, (p + vec3(0, h.y, 0)) / frame.box.xyz).x - texture(features, (p - vec3(0, h.y, 0)) / frame.box.xyz).x,
        texture(features, (p + vec3(0, 0, h.z)) / frame.box.xyz).x - texture(features, (p - vec3(0, 0, h.z)) / frame.box.xyz).x);
    float len = length(g);
    if (len < 1e-8) return c;
    float diffuse = abs(dot(g / len, dir)); // headlight, two-sided
    float ka = frame.march.w;
    return c * (ka + (1.0 - ka) * diffuse);
}

void main() {
    // ---- setup
    uvec2 pix = gl_GlobalInvocationID.xy;
    if (pix.x >= uint(frame.camera.image_size.x) || pix.y >= uint(frame.camera.image_size.y)) return;
    vec3 o, dir;
    camera_ray(frame.camera, vec2(pix) + 0.5, o, dir);
    // ---- entry/exit
    float t_in, t_out;
    bool hit = intersect_box(o, dir, vec3(0.0), frame.box.xyz, t_in, t_out);
    vec2 span = hit ? vec2(t_in, t_out) : vec2(0.0);
    vec3 color = vec3(0.0);
    float T = 1.0;
    if (span.x < span.y) {
        float unit = frame.box.w;
        float dt = frame.march.x * unit;          // world length of one step
        float t_end = span.y;
        float t = span.x;
        float t_next = span.x + (JITTER ? hash(pix, frame.march.z) * dt : dt);
        vec3 p = o + t * dir;
        vec2 xf = sample_features(p);
        // Whitened features per ETF at the current sample: each sample is whitened once and
        // serves as the back of one segment and the front of the next.
        vec2 zf[NUM_ETF > 0u ? NUM_ETF : 1u];
        for (uint j = 0u; j < NUM_ETF; ++j) zf[j] = etf_whiten(etfs[j], xf);
        // ---- march
        while (t < t_end) {
            float tb = min(t_next, t_end);
            if (SKIP && brick_active[brick_index(o + t * dir)] == 0u) {
                // The brick holding the segment start gives every ETF an extinction below the
                // skip bound: jump to the last step-grid sample inside it, so every skipped
                // segment lies in the brick and the segment leaving it is integrated normally
                // (the error bound is derived in render::gpu's docs).
                float te = brick_exit(o, dir, o + t * dir);
                if (t_next <= te) {
                    float k = floor((te - t_next) / dt);
                    t = min(t_next + k * dt, t_end);
                    t_next = t + dt;
                    xf = sample_features(o + t * dir);
                    for (uint j = 0u; j < NUM_ETF; ++j) zf[j] = etf_whiten(etfs[j], xf);
                    continue;
                }
            }
            float d = (tb - t) / unit;                // segment length in SPEC units
            vec3 pb = o + tb * dir;
            // sample
            vec2 xb = sample_features(pb);
            // classify (ETFs culled for this brick add nothing: their bound is part of the
            // skip tolerance; see render::gpu)
            uint mask = CULL ? brick_active[brick_index(o + t * dir)] : 0xFFFFFFFFu;
            float depth = 0.0;
            vec3 wc = vec3(0.0);
            for (uint j = 0u; j < NUM_ETF; ++j) {
                float r = 0.0;
                if (MODE == 0u) {
                    vec2 zb = etf_whiten(etfs[j], xb);
                    if ((mask & (1u << j)) != 0u) {
                        r = etf_segment_optical_depth_whitened(etfs[j], zf[j], zb, d);
                    }
                    zf[j] = zb;
                } else if ((mask & (1u << j)) != 0u) {
                    r = etf_extinction(etfs[j], xf) * d;
                }
                depth += r;
                wc += r * etfs[j].color;
            }
            // composite
            if (depth > 0.0) {
                vec3 e = etf_segment_emission(depth, wc);
                if (SHADING) e = shade(o + (0.5 * (t + tb)) * dir, dir, e);
                color += T * e;
                T *= exp(-depth);
            }
            // terminate
            if (T < frame.march.y) break;
            t = tb;
            t_next = t + dt;
            xf = xb;
        }
    }
    // ---- finalize
    vec3 rgb = color + T * frame.background.a * frame.background.rgb;
    float alpha = 1.0 - T * (1.0 - frame.background.a);
    imageStore(target, ivec2(pix), vec4(rgb, alpha));
}
