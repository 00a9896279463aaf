// SPDX-License-Identifier: MIT OR Apache-2.0
// Per-brick feature bounds for empty-space skipping and per-ETF culling: the min and max of
// (value', gradient') over the texels that a trilinear sample within `dilation − 1` voxels of
// the brick can touch (the brick's voxels dilated by `dilation` on every side), read from the
// sampled feature image with texelFetch so the bounds hold exactly for what the ray caster
// samples. With dilation ≥ step + 1, both ends of a segment that starts in the brick, and so
// the whole linearly interpolated segment, lie inside the bounds. Output: vec4(min, max).
// Spaces: texel (voxel) indices; brick b covers voxels [b·BRICK, (b+1)·BRICK).
#version 460
#include "version.glsl"
#include "shader_ids.glsl"

layout(local_size_x = VX_BRICKS_LOCAL) in;
layout(binding = 0) uniform sampler3D features;
layout(std430, binding = 1) writeonly buffer Bounds { vec4 bounds[]; };

layout(push_constant) uniform Push {
    uvec4 grid;   // bricks along x, y, z; brick edge in voxels
    uvec4 dims;   // volume dims; w: dilation in voxels
} pc;

void main() {
    uint b = gl_GlobalInvocationID.x;
    uint nb = pc.grid.x * pc.grid.y * pc.grid.z;
    if (b >= nb) return;
    uvec3 bi = uvec3(b % pc.grid.x, (b / pc.grid.x) % pc.grid.y, b / (pc.grid.x * pc.grid.y));
    int dil = int(pc.dims.w);
    ivec3 lo = ivec3(bi * pc.grid.w) - dil;
    ivec3 hi = ivec3(min((bi + 1u) * pc.grid.w, pc.dims.xyz)) - 1 + dil; // inclusive
    ivec3 maxi = ivec3(pc.dims.xyz) - 1;
    vec2 mn = vec2(1e30), mx = vec2(-1e30);
    for (int z = lo.z; z <= hi.z; ++z)
        for (int y = lo.y; y <= hi.y; ++y)
            for (int x = lo.x; x <= hi.x; ++x) {
                vec2 f = texelFetch(features, clamp(ivec3(x, y, z), ivec3(0), maxi), 0).xy;
                mn = min(mn, f);
                mx = max(mx, f);
            }
    bounds[b] = vec4(mn, mx);
}
