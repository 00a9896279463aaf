// SPDX-License-Identifier: MIT OR Apache-2.0
// Derived quantities of a 3-vector field (docs/features.md#flow-quantities) over one z-slab.
// Input: the vectors of the slab's layers plus one halo layer on each side where they exist,
// as 3 floats per grid point, x fastest. Output: one float per output grid point.
// The velocity-gradient tensor J[a][b] = du_a/dx_b uses central differences inside and
// one-sided differences on the faces, 0 along an axis with one sample, in world units.
// QUANTITY: VX_FLOW_QUANTITY_MAGNITUDE |u|, _VORTICITY |curl u|, _Q Q = (|W|^2 - |S|^2)/2,
// _LAMBDA2 the middle eigenvalue of S^2 + W^2.
// Spaces: grid index (i, j, k), k global; the output buffer holds slab-local indices.
#version 460
#include "version.glsl"
#include "shader_ids.glsl"

layout(local_size_x_id = VX_FLOW_SPEC_LOCAL) in;                      // VX_FLOW_LOCAL
layout(constant_id = VX_FLOW_SPEC_QUANTITY) const uint QUANTITY = 0;  // VX_FLOW_QUANTITY_*

layout(std430, binding = 0) readonly buffer Vectors { float u[]; };
layout(std430, binding = 1) writeonly buffer Out { float q[]; };

layout(push_constant) uniform Push {
    uint nx, ny, nz;       // whole-grid dims
    uint z_begin;          // first layer (global) this dispatch outputs
    uint z_count;          // layers output
    uint buf_z0;           // global layer stored at u[0]
    float inv_hx, inv_hy, inv_hz; // 1 / spacing, world units
} pc;

vec3 vec_at(uint i, uint j, uint k) {
    uint b = 3u * (i + pc.nx * (j + pc.ny * (k - pc.buf_z0)));
    return vec3(u[b], u[b + 1u], u[b + 2u]);
}

// d u / d x_axis at one point: central inside, one-sided at the faces, 0 for a single sample.
vec3 deriv(uint idx, uint n, float inv_h, vec3 lo_m, vec3 f0, vec3 hi_p) {
    if (n < 2u) return vec3(0.0);
    if (idx == 0u) return (hi_p - f0) * inv_h;
    if (idx == n - 1u) return (f0 - lo_m) * inv_h;
    return (hi_p - lo_m) * (0.5 * inv_h);
}

// Column b of J is du/dx_b.
mat3 gradient_tensor(uint i, uint j, uint k) {
    vec3 f0 = vec_at(i, j, k);
    vec3 dx = deriv(i, pc.nx, pc.inv_hx, i > 0u ? vec_at(i - 1u, j, k) : f0, f0,
                    i + 1u < pc.nx ? vec_at(i + 1u, j, k) : f0);
    vec3 dy = deriv(j, pc.ny, pc.inv_hy, j > 0u ? vec_at(i, j - 1u, k) : f0, f0,
                    j + 1u < pc.ny ? vec_at(i, j + 1u, k) : f0);
    vec3 dz = deriv(k, pc.nz, pc.inv_hz, k > 0u ? vec_at(i, j, k - 1u) : f0, f0,
                    k + 1u < pc.nz ? vec_at(i, j, k + 1u) : f0);
    // GLSL matrices are column-major: m[b] is column b, m[b][a] = J[a][b].
    return mat3(dx, dy, dz);
}

// Middle eigenvalue of a symmetric 3x3 matrix by cyclic Jacobi rotations. Their error stays
// ~eps*|M| also for repeated eigenvalues (solid-body rotation has two), where the closed
// trigonometric form loses half of f32's digits. Six sweeps converge a 3x3 to f32 precision.
float middle_eigenvalue(mat3 a) {
    for (int sweep = 0; sweep < 6; ++sweep) {
        for (int pair = 0; pair < 3; ++pair) {
            int p = pair == 2 ? 1 : 0;
            int q = pair == 0 ? 1 : 2;
            float apq = a[q][p];
            if (apq == 0.0) continue;
            float theta = (a[q][q] - a[p][p]) / (2.0 * apq);
            // tan of the rotation angle, the smaller root; 45 degrees for equal diagonals.
            float t = theta == 0.0 ? 1.0 : sign(theta) / (abs(theta) + sqrt(theta * theta + 1.0));
            float c = inversesqrt(t * t + 1.0);
            float sn = t * c;
            // Column-major: r[col][row]. R_pq = s, R_qp = -s (row, column).
            mat3 r = mat3(1.0);
            r[p][p] = c;
            r[q][q] = c;
            r[q][p] = sn;
            r[p][q] = -sn;
            a = transpose(r) * a * r;
        }
    }
    float x = a[0][0], y = a[1][1], z = a[2][2];
    return max(min(x, y), min(max(x, y), z));
}

float quantity(uint i, uint j, uint k) {
    if (QUANTITY == VX_FLOW_QUANTITY_MAGNITUDE) return length(vec_at(i, j, k));
    mat3 J = gradient_tensor(i, j, k);
    if (QUANTITY == VX_FLOW_QUANTITY_VORTICITY) {
        // curl u = (J21 - J12, J02 - J20, J10 - J01), with J[a][b] = m[b][a].
        return length(vec3(J[1][2] - J[2][1], J[2][0] - J[0][2], J[0][1] - J[1][0]));
    }
    if (QUANTITY == VX_FLOW_QUANTITY_Q) {
        // (|W|^2 - |S|^2)/2 = -(1/2) sum_ab J[a][b] J[b][a]: no cancellation of two norms.
        float s = 0.0;
        for (int a = 0; a < 3; ++a)
            for (int b = 0; b < 3; ++b) s += J[b][a] * J[a][b];
        return -0.5 * s;
    }
    mat3 Jt = transpose(J);
    mat3 S = 0.5 * (J + Jt);
    mat3 W = 0.5 * (J - Jt);
    mat3 M = S * S + W * W;
    M = 0.5 * (M + transpose(M));
    return middle_eigenvalue(M);
}

void main() {
    uint layer = pc.nx * pc.ny;
    uint n = layer * pc.z_count;
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint t = gl_GlobalInvocationID.x; t < n; t += stride) {
        uint i = t % pc.nx;
        uint j = (t / pc.nx) % pc.ny;
        uint k = pc.z_begin + t / layer;
        q[t] = quantity(i, j, k);
    }
}
