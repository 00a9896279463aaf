// SPDX-License-Identifier: MIT OR Apache-2.0
// Camera rays (docs/camera.md) and slab ray–box intersection, in world space (docs/formats.md). Pure
// functions; the including shader supplies a `Camera` (e.g. in a uniform block or push
// constants). Mirrors `voxmix::render::camera::{Camera::ray, intersect_box}`; the frame
// (forward, right, up) is computed on the CPU by `Camera::frame` and packed by
// `CameraGpu::from_camera`.
#ifndef VX_CAMERA_GLSL
#define VX_CAMERA_GLSL

const uint VX_PROJECTION_PERSPECTIVE = 0u;
const uint VX_PROJECTION_ORTHOGRAPHIC = 1u;

// std140/std430 layout, 80 bytes; mirror: voxmix::render::camera::CameraGpu.
//   0 position | 12 projection | 16 forward | 28 tan_half_angle | 32 right |
//   44 parallel_scale | 48 up | 60 aspect | 64 image_size | 72 pad
struct Camera {
    vec3 position;
    uint projection;       // VX_PROJECTION_*
    vec3 forward;          // unit, normalize(focal_point − position)
    float tan_half_angle;  // tan(view_angle/2), perspective
    vec3 right;            // unit, normalize(forward × view_up)
    float parallel_scale;  // half-height, orthographic
    vec3 up;               // right × forward
    float aspect;          // width / height
    vec2 image_size;       // (width, height) in pixels
    vec2 pad;
};

// The ray through image position `pixel` (pixel centres at (u + 0.5, v + 0.5), v downwards
// from the top row). Direction is unit length.
void camera_ray(Camera cam, vec2 pixel, out vec3 origin, out vec3 direction) {
    vec2 ndc = vec2(2.0 * pixel.x / cam.image_size.x - 1.0, 1.0 - 2.0 * pixel.y / cam.image_size.y);
    if (cam.projection == VX_PROJECTION_ORTHOGRAPHIC) {
        origin = cam.position + ndc.x * cam.parallel_scale * cam.aspect * cam.right
               + ndc.y * cam.parallel_scale * cam.up;
        direction = cam.forward;
    } else {
        origin = cam.position;
        direction = normalize(cam.forward + ndc.x * cam.tan_half_angle * cam.aspect * cam.right
                              + ndc.y * cam.tan_half_angle * cam.up);
    }
}

// Slab intersection of origin + t·direction with [box_min, box_max], clipped to t ≥ 0.
// False when the ray misses or only touches. A zero direction component constrains nothing
// when the origin lies in that slab and rejects the ray otherwise (no 0·inf NaN).
bool intersect_box(vec3 origin, vec3 direction, vec3 box_min, vec3 box_max,
                   out float t_enter, out float t_exit) {
    float t0 = 0.0;
    float t1 = 3.40282347e38;
    for (int i = 0; i < 3; ++i) {
        if (direction[i] == 0.0) {
            if (origin[i] < box_min[i] || origin[i] > box_max[i]) {
                t_enter = 0.0;
                t_exit = 0.0;
                return false;
            }
            continue;
        }
        float inv = 1.0 / direction[i];
        float a = (box_min[i] - origin[i]) * inv;
        float b = (box_max[i] - origin[i]) * inv;
        t0 = max(t0, min(a, b));
        t1 = min(t1, max(a, b));
    }
    t_enter = t0;
    t_exit = t1;
    return t1 > t0;
}

#endif // VX_CAMERA_GLSL
