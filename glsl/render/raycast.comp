// SPDX-License-Identifier: MIT OR Apache-2.0
// ETF ray caster (docs/image-model.md, docs/camera.md): one ray per invocation, front-to-back compositing of the
// extinction τ(x) = Σ_j τ_j(x) and emission Σ_j τ_j(x) c_j along the ray.
// Phases: setup (camera ray, docs/camera.md) → entry/exit (ray–box) → march over the sample
// points {brick lookup, sample, classify, composite, terminate, skip} → finalize
// (background). Empty-space skipping and culling (SKIP, CULL) drop only what stays below the
// skip bound derived in render::gpu. Analytic mode integrates each segment
// between consecutive samples exactly for linearly varying features (etf.glsl, Wang et al.
// eqs. 10–11); numeric mode evaluates τ at the segment start and absorbs exp(−τ·d).
// Spaces: world (docs/formats.md, box [0, extent]); texture = world / extent (voxel centres at
// (i+0.5)/n, so clamp-to-edge sampling clamps features outside the centres, docs/image-model.md);
// lengths d in units of the smallest spacing.
#version 460
#include "version.glsl"
#include "etf.glsl"
#include "camera.glsl"
#include "shader_ids.glsl"
#include "fixed64.glsl"

// VX_RAYCAST_WORKGROUP_X × VX_RAYCAST_WORKGROUP_Y pixels per workgroup.
layout(local_size_x_id = VX_RAYCAST_SPEC_WORKGROUP_X, local_size_y_id = VX_RAYCAST_SPEC_WORKGROUP_Y) in;
// Visible ETFs only: a scene pays for what it shows.
layout(constant_id = VX_RAYCAST_SPEC_NUM_ETF) const uint NUM_ETF = 1;
layout(constant_id = VX_RAYCAST_SPEC_MODE) const uint MODE = 0;        // VX_RAYCAST_MODE_*
layout(constant_id = VX_RAYCAST_SPEC_SHADING) const bool SHADING = false; // gradient-based headlight shading
layout(constant_id = VX_RAYCAST_SPEC_SKIP) const bool SKIP = false;    // empty-space skipping through brick flags
layout(constant_id = VX_RAYCAST_SPEC_JITTER) const bool JITTER = false; // per-pixel start offset in [0, step)
layout(constant_id = VX_RAYCAST_SPEC_CULL) const bool CULL = false;    // per-brick ETF masks: skip ETFs a brick cannot see
// Diagnostics: write per-ray counters instead of the colour, vec4(segments integrated, steps
// skipped, ETF segment evaluations, terminated early ? 1 : 0); w = −1 for rays missing the box.
layout(constant_id = VX_RAYCAST_SPEC_COUNTERS) const bool COUNTERS = false;
// Missing voxels (docs/image-model.md#missing-voxels): the image holds (value', gradient',
// valid, 0) with 0 everywhere for a missing voxel. A sample's features are the trilinear mix
// of its valid corners only (xy / z) and its extinction is scaled by z, the trilinear weight
// of those corners; a segment takes the mean of its two samples' weights.
layout(constant_id = VX_RAYCAST_SPEC_MASKED) const bool MASKED = false;
// Visibility (Correa & Ma's visibility histogram, per ETF): each pixel also writes, per
// visible ETF j, the share of the ray's opacity the ETF gives, Σ_segments T·(1 − e^{−R})·R_j/R
// (the shares of a pixel sum to its opacity 1 − T_end).
layout(constant_id = VX_RAYCAST_SPEC_VISIBILITY) const bool VISIBILITY = false;
// Visibility per feature bin (the overlay on the histogram): each segment's opacity
// T·(1 − e^{−R}) goes to the histogram bin of its mid features (the mean of its two samples;
// numeric: its front sample), the bins' grid being frame.vis_grid. A ray adds runs of
// segments in one bin at once, in 64-bit fixed point (VX_RAYCAST_BIN_SCALE per unit of
// opacity, each run rounded to a unit, fixed64.glsl): the integer sums of the runs are exact
// and independent of the order.
layout(constant_id = VX_RAYCAST_SPEC_BIN_VISIBILITY) const bool BIN_VISIBILITY = false;
// Constant-extinction bricks (with SKIP): a brick whose mask has VX_RAYCAST_FLAT_BIT keeps every ETF's
// extinction within its per-brick budget of the constant Σ τ̂_j (w) with colour weight
// Σ τ̂_j c_j (rgb), so the ray's chord through it is one exactly integrated constant segment
// (render::gpu::brick_records; the bound is in render::gpu's docs).
layout(constant_id = VX_RAYCAST_SPEC_FLAT) const bool FLAT = false;

layout(binding = 0) uniform sampler3D features;
layout(std430, binding = 1) readonly buffer Etfs { Etf etfs[]; };
layout(binding = 2, rgba32f) uniform writeonly image2D target;
// Per brick: bit j set when ETF j may reach its share of the skip bound inside the brick;
// 0 marks a brick every ETF leaves below it (skipped whole when SKIP).
layout(std430, binding = 3) readonly buffer Bricks { uint brick_active[]; };
// VISIBILITY: NUM_ETF floats per pixel, in the target's row order (a 1-float dummy otherwise).
layout(std430, binding = 5) writeonly buffer Visibility { float vis[]; };
// FLAT: per brick vec4(Σ τ̂_j c_j, Σ τ̂_j) where its mask has VX_RAYCAST_FLAT_BIT (which
// then is no ETF's bit: FLAT needs fewer than 32 visible ETFs).
layout(std430, binding = 6) readonly buffer Flat { vec4 brick_flat[]; };
layout(std430, binding = 4) readonly buffer FrameBlock {
    Camera camera;     // docs/camera.md, packed by render::camera::CameraGpu
    vec4 box;          // xyz extent; w: unit length (smallest spacing)
    vec4 background;   // rgba
    vec4 march;        // x: step (units), y: T threshold, z: jitter seed, w: shading ambient
    uvec4 grid;        // bricks along x, y, z; brick edge in voxels
    vec4 dims;         // volume dims (float), w unused
    // The feature image's world corner and extent (a slab of a distributed frame, or the
    // box); w of each: the z range [lo, hi) whose segments this frame integrates
    // (±3e38: all). The step grid is the whole box's, so slabs' images composite exactly.
    vec4 image_origin;
    vec4 image_extent;
    uvec4 vis_grid;    // BIN_VISIBILITY: bins along value' and gradient'; zw unused
} frame;
// The blocks of rows this dispatch renders (render::gpu::render_blocks): invocation row gy
// is image row blocks[gy / H]·H + gy mod H, H the workgroup's height; the target's first
// rows hold these blocks' rows, block after block.
layout(std430, binding = 7) readonly buffer Blocks { uint blocks[]; };
// BIN_VISIBILITY: per bin (x + bins_x·y), a (lo, hi) pair of 64-bit fixed-point sums (a
// 2-word dummy otherwise).
layout(std430, binding = 8) buffer BinVisibility { uint vis_bins[]; };

// The run of segments in one bin that a ray has not added yet (BIN_VISIBILITY).
uint g_run_bin = 0xFFFFFFFFu;
float g_run = 0.0;
void flush_bin_run() {
    if (g_run_bin != 0xFFFFFFFFu) {
        int q = int(g_run * float(VX_RAYCAST_BIN_SCALE) + 0.5);
        if (q > 0) ACC64_ADD(vis_bins, 2u * g_run_bin, q);
    }
    g_run_bin = 0xFFFFFFFFu;
    g_run = 0.0;
}
// The grid of bins as floats, in registers (set at the ray's start: llvmpipe would otherwise
// load it from the frame buffer at every segment). Bin indices are computed in float, exact
// below 2^24 bins.
vec2 g_bins;
void add_bin_visibility(vec2 x, float opacity) {
    vec2 b = min(floor(max(x * g_bins, vec2(0.0))), g_bins - 1.0);
    uint bin = uint(int(b.x + g_bins.x * b.y));
    if (bin != g_run_bin) {
        flush_bin_run();
        g_run_bin = bin;
    }
    g_run += opacity;
}

// Texture coordinates of a world point (the image's extent maps onto [0, 1]³).
vec3 g_inv_img;
// The ray in texture coordinates, tex_o + t·tex_d, and the frame values the march reads at
// every step, in registers: llvmpipe would otherwise load them from the frame buffer at
// every use.
vec3 g_tex_o, g_tex_d;
vec3 g_dims;
vec3 g_grid;
float g_edge;
float g_valid;  // MASKED: the valid-corner weight of the last sample
vec2 sample_features(float t) {
    vec4 s = textureLod(features, g_tex_o + t * g_tex_d, 0.0);
    if (!MASKED) return s.xy;
    g_valid = s.z;
    return s.z > 0.0 ? s.xy / s.z : vec2(0.0);
}

float hash(uvec2 p, float seed) {
    uint h = p.x * 1664525u + p.y * 1013904223u + floatBitsToUint(seed) * 2654435761u;
    h ^= h >> 16; h *= 0x7feb352du; h ^= h >> 15; h *= 0x846ca68bu; h ^= h >> 16;
    return float(h >> 8) * (1.0 / 16777216.0);
}

// The brick holding voxel-space point v (voxel i spans [i, i + 1)), and the ray parameter at
// which the ray ov + t·dv leaves it (inv_dv = 1/dv, 0 components mapped to a huge value).
// Float arithmetic only: the brick edge is a power of two, so v / edge is exact.
uint brick_at(vec3 v, vec3 ov, vec3 inv_dv, bvec3 pos, out float t_exit) {
    float edge = g_edge;
    vec3 b = floor(clamp(floor(v), vec3(0.0), g_dims - 1.0) / edge);
    vec3 lo = b * edge;
    vec3 hi = min(lo + edge, g_dims);
    vec3 tf = (mix(lo, hi, pos) - ov) * inv_dv;
    t_exit = min(min(tf.x, tf.y), tf.z);
    uvec3 u = uvec3(b);
    uvec3 g = uvec3(g_grid);
    return u.x + g.x * (u.y + g.y * u.z);
}

// The first point at or after x of the step grid t0, t1, t1 + dt, t1 + 2·dt, …
float grid_at(float x, float t0, float t1, float dt) {
    return x <= t0 ? t0 : (x <= t1 ? t1 : t1 + ceil((x - t1) / dt) * dt);
}

vec3 shade(vec3 p, vec3 dir, vec3 c) {
    vec3 ext = frame.image_extent.xyz;
    vec3 h = ext / frame.dims.xyz;
    p -= frame.image_origin.xyz;
    vec3 g = vec3(
        texture(features, (p + vec3(h.x, 0, 0)) / ext).x - texture(features, (p - vec3(h.x, 0, 0)) / ext).x,
        texture(features, (p + vec3(0, h.y, 0)) / ext).x - texture(features, (p - vec3(0, h.y, 0)) / ext).x,
        texture(features, (p + vec3(0, 0, h.z)) / ext).x - texture(features, (p - vec3(0, 0, h.z)) / ext).x);
    float len = length(g);
    if (len < 1e-8) return c;
    float diffuse = abs(dot(g / len, dir)); // headlight, two-sided
    float ka = frame.march.w;
    return c * (ka + (1.0 - ka) * diffuse);
}

void main() {
    // ---- setup
    uint gy = gl_GlobalInvocationID.y;
    uint bh = gl_WorkGroupSize.y;
    if (gy / bh >= uint(blocks.length())) return;
    uvec2 pix = uvec2(gl_GlobalInvocationID.x, blocks[gy / bh] * bh + gy % bh);
    if (pix.x >= uint(frame.camera.image_size.x) || pix.y >= uint(frame.camera.image_size.y)) return;
    vec3 o, dir;
    camera_ray(frame.camera, vec2(pix) + 0.5, o, dir);
    // ---- entry/exit
    float t_in, t_out;
    bool hit = intersect_box(o, dir, vec3(0.0), frame.box.xyz, t_in, t_out);
    vec2 span = hit ? vec2(t_in, t_out) : vec2(0.0);
    vec3 color = vec3(0.0);
    float T = 1.0;
    vec4 counters = vec4(0.0, 0.0, 0.0, -1.0);
    float V[NUM_ETF > 0u ? NUM_ETF : 1u];
    for (uint j = 0u; j < NUM_ETF; ++j) V[j] = 0.0;
    if (span.x < span.y) {
        if (COUNTERS) counters.w = 0.0;
        g_inv_img = 1.0 / frame.image_extent.xyz;
        g_tex_o = (o - frame.image_origin.xyz) * g_inv_img;
        g_tex_d = dir * g_inv_img;
        g_dims = frame.dims.xyz;
        g_grid = vec3(frame.grid.xyz);
        g_edge = float(frame.grid.w);
        if (BIN_VISIBILITY) g_bins = vec2(frame.vis_grid.xy);
        float t_min = frame.march.y;              // early termination below this T
        float unit = frame.box.w;
        float dt = frame.march.x * unit;          // world length of one step
        float t_end = span.y;
        float t = span.x;
        float t_next = span.x + (JITTER ? hash(pix, frame.march.z) * dt : dt);
        if (frame.image_origin.w > -1.0e38 || frame.image_extent.w < 1.0e38) {
            // A slab of a distributed frame: the segments of the box's step grid (points
            // span.x, t1 = t_next, t1 + k·dt) whose start lies in z ∈ [lo, hi).
            float ta = -3.0e38, tb = 3.0e38;
            if (dir.z != 0.0) {
                float a = (frame.image_origin.w - o.z) / dir.z;
                float b = (frame.image_extent.w - o.z) / dir.z;
                ta = min(a, b);
                tb = max(a, b);
            } else if (o.z < frame.image_origin.w || o.z >= frame.image_extent.w) {
                ta = 3.0e38;
            }
            float t1 = t_next;
            float a = grid_at(max(ta, span.x), span.x, t1, dt);
            t_end = min(span.y, grid_at(min(tb, span.y), span.x, t1, dt));
            t = a;
            t_next = a == span.x ? t1 : a + dt;
            if (!(a < t_end)) {
                t = t_end;                        // nothing of this ray is ours
                t_next = t_end;
            }
        }
        // The ETFs in registers: llvmpipe would otherwise reload them from the buffer at
        // every sample.
        Etf E[NUM_ETF > 0u ? NUM_ETF : 1u];
        for (uint j = 0u; j < NUM_ETF; ++j) E[j] = etfs[j];
        // The ray in voxel space (for the brick lookup).
        vec3 to_vox = frame.dims.xyz * g_inv_img;
        vec3 ov = (o - frame.image_origin.xyz) * to_vox, dv = dir * to_vox;
        bvec3 pos = greaterThan(dv, vec3(0.0));
        vec3 inv_dv = vec3(dv.x != 0.0 ? 1.0 / dv.x : 3.0e38,
                           dv.y != 0.0 ? 1.0 / dv.y : 3.0e38,
                           dv.z != 0.0 ? 1.0 / dv.z : 3.0e38);
        float t_brick = -3.0e38;                  // exit of the brick of `mask` (none yet)
        uint mask = 0xFFFFFFFFu;                  // ETF mask of the brick holding t
        uint brick = 0u;                          // FLAT: index of that brick
        // The march visits sample points t (one fetch at most per visit): each sample is
        // fetched and whitened once and serves as the back of one segment and the front of the
        // next; a point whose neighbouring segments contribute nothing is not fetched.
        // `open_seg`: the segment [t_prev, t] is to be integrated, with front features xf / zf
        // and the brick mask mask_prev of t_prev.
        bool open_seg = false;
        float t_prev = t;
        uint mask_prev = mask;
        vec2 xf = vec2(0.0);
        float vf = 0.0;                           // MASKED: valid weight of the front sample
        vec2 zf[NUM_ETF > 0u ? NUM_ETF : 1u];
        // ---- march
        while (true) {
            bool last = t >= t_end;
            if ((SKIP || CULL) && !last && t >= t_brick) {
                // Entering a brick: its ETF mask, and where the ray leaves it.
                // Looked up a thousandth of a step ahead: a point on the face the ray
                // leaves a brick through (where a constant chord ends) belongs to the next one.
                uint b = brick_at(ov + (t + 1e-3 * dt) * dv, ov, inv_dv, pos, t_brick);
                mask = brick_active[b];
                if (FLAT) brick = b;
            }
            // The segment starting at t adds nothing: it starts in a brick where every ETF is
            // below the skip bound (within the dilated bounds, step ≤ 2).
            // A constant brick ahead of t: no fetch at t unless a segment ends there.
            bool flat_here = FLAT && !last && (mask & VX_RAYCAST_FLAT_BIT) != 0u && t_brick > t;
            bool culled = last || (CULL && mask == 0u) || flat_here;
            if (open_seg || !culled) {
                // sample
                vec2 xb = sample_features(t);
                vec2 zb[NUM_ETF > 0u ? NUM_ETF : 1u];
                if (MODE == VX_RAYCAST_MODE_ANALYTIC) {
                    for (uint j = 0u; j < NUM_ETF; ++j) zb[j] = etf_whiten(E[j], xb);
                }
                if (open_seg) {
                    float d = (t - t_prev) / unit;    // segment length in length units
                    if (MASKED) d *= (MODE == VX_RAYCAST_MODE_ANALYTIC) ? 0.5 * (vf + g_valid) : vf;
                    // classify (ETFs culled for this brick add nothing: their bound is part
                    // of the skip tolerance; see render::gpu)
                    float depth = 0.0;
                    vec3 wc = vec3(0.0);
                    float R[NUM_ETF > 0u ? NUM_ETF : 1u];
                    if (COUNTERS) {
                        counters.x += 1.0;
                        counters.z += float(bitCount(mask_prev & ((NUM_ETF >= 32u) ? 0xFFFFFFFFu : ((1u << NUM_ETF) - 1u))));
                    }
                    for (uint j = 0u; j < NUM_ETF; ++j) {
                        float r = 0.0;
                        if (!CULL || (mask_prev & (1u << j)) != 0u) {
                            r = (MODE == VX_RAYCAST_MODE_ANALYTIC) ? etf_segment_optical_depth_whitened(E[j], zf[j], zb[j], d)
                                             : etf_extinction(E[j], xf) * d;
                        }
                        depth += r;
                        wc += r * E[j].color;
                        if (VISIBILITY) R[j] = r;
                    }
                    // composite
                    if (depth > 0.0) {
                        if (VISIBILITY || BIN_VISIBILITY) {
                            float a = T * vx_one_minus_exp_neg_over(depth);
                            if (VISIBILITY) {
                                for (uint j = 0u; j < NUM_ETF; ++j) V[j] += a * R[j];
                            }
                            if (BIN_VISIBILITY) {
                                add_bin_visibility(MODE == VX_RAYCAST_MODE_ANALYTIC ? 0.5 * (xf + xb) : xf, a * depth);
                            }
                        }
                        vec3 e = etf_segment_emission(depth, wc);
                        if (SHADING) e = shade(o + (0.5 * (t_prev + t)) * dir, dir, e);
                        color += T * e;
                        T *= exp(-depth);
                    }
                    // terminate
                    if (T < t_min) {
                        if (COUNTERS) counters.w = 1.0;
                        break;
                    }
                }
                xf = xb;
                if (MASKED) vf = g_valid;
                for (uint j = 0u; j < NUM_ETF; ++j) zf[j] = zb[j];
            }
            if (last) break;
            if (SKIP && mask == 0u && t_next <= t_brick) {
                // Every ETF is below the skip bound in this brick: jump over the step-grid
                // points inside it (the error bound is derived in render::gpu's docs). With
                // culling the segment leaving the brick starts in it and is culled too, so the
                // march goes on at the first point beyond; otherwise that segment is
                // integrated from the last point inside.
                float k = floor((t_brick - t_next) / dt) + (CULL ? 1.0 : 0.0);
                if (COUNTERS) counters.y += k + 1.0;
                t = min(t_next + k * dt, t_end);
                t_next = t + dt;
                open_seg = false;
                continue;
            }
            if (flat_here) {
                // A constant brick: the ray's chord from t to the brick's exit (or the end)
                // is one segment of constant extinction, integrated exactly. Runs of constant
                // bricks chain chord to chord without a fetch; the march returns to the step
                // grid (t_next stays a grid point) in the first brick that is not constant.
                float t2 = min(t_brick, t_end);
                float d = (t2 - t) / unit;
                vec4 flat_rec = brick_flat[brick];
                float depth = flat_rec.w * d;
                if (COUNTERS) counters.y += d / frame.march.x;
                if (depth > 0.0) {
                    color += T * etf_segment_emission(depth, flat_rec.rgb * d);
                    T *= exp(-depth);
                }
                if (T < t_min) {
                    if (COUNTERS) counters.w = 1.0;
                    break;
                }
                if (t2 >= t_next) t_next += (floor((t2 - t_next) / dt) + 1.0) * dt;
                t = t2;
                open_seg = false;
                continue;
            }
            if (COUNTERS && culled) counters.y += 1.0;
            open_seg = !culled;
            t_prev = t;
            mask_prev = mask;
            t = min(t_next, t_end);
            t_next = t + dt;
        }
    }
    // ---- finalize
    if (BIN_VISIBILITY) flush_bin_run();
    vec3 rgb = color + T * frame.background.a * frame.background.rgb;
    float alpha = 1.0 - T * (1.0 - frame.background.a);
    imageStore(target, ivec2(gl_GlobalInvocationID.xy), COUNTERS ? counters : vec4(rgb, alpha));
    if (VISIBILITY) {
        uint base = (gl_GlobalInvocationID.y * uint(frame.camera.image_size.x) + pix.x) * NUM_ETF;
        for (uint j = 0u; j < NUM_ETF; ++j) vis[base + j] = V[j];
    }
}
