//! Camera gestures on a SPEC camera ([`Camera`]): orbit about the focal point, pan, zoom,
//! views along the axes. Pure functions; the window maps mouse drags and the wheel to them.
//!
//! * **orbit** by (dx, dy) pixels: yaw about `view_up` by −dx·[`ORBIT_RAD_PER_PX`], then pitch
//!   about the right vector by −dy·[`ORBIT_RAD_PER_PX`]; `view_up` becomes the camera's true up
//!   so it never turns parallel to the view direction. The distance is kept.
//! * **pan** by (dx, dy) pixels: position and focal point move together so that the focal
//!   plane follows the pointer (one pixel of motion per pixel at the focal distance).
//! * **zoom** by `steps` wheel notches: the distance to the focal point × e^(−[`ZOOM_PER_STEP`]·steps),
//!   clamped to [[`MIN_DISTANCE_FRACTION`], 1/[`MIN_DISTANCE_FRACTION`]] of the box diagonal.

use crate::render::camera::{Camera, Projection};

/// Orbit angle per pixel of drag.
pub const ORBIT_RAD_PER_PX: f64 = 0.01;
/// Logarithmic zoom per wheel notch.
pub const ZOOM_PER_STEP: f64 = 0.1;
/// Closest and farthest zoom relative to the box diagonal (and its inverse).
pub const MIN_DISTANCE_FRACTION: f64 = 0.02;

type V3 = [f64; 3];

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}
fn unit(a: V3) -> V3 {
    let n = norm(a);
    if n > 0.0 {
        scale(a, 1.0 / n)
    } else {
        a
    }
}

/// Rotates `v` about unit axis `k` by `a` radians (Rodrigues).
fn rotate(v: V3, k: V3, a: f64) -> V3 {
    let (s, c) = a.sin_cos();
    add(
        add(scale(v, c), scale(cross(k, v), s)),
        scale(k, dot(k, v) * (1.0 - c)),
    )
}

/// (forward, right, up) unit vectors of `cam` (SPEC §5 conventions).
fn basis(cam: &Camera) -> (V3, V3, V3) {
    let f = unit(sub(cam.focal_point, cam.position));
    let r = unit(cross(f, cam.view_up));
    let u = cross(r, f);
    (f, r, u)
}

/// `cam` orbited by (dx, dy) pixels (module docs).
pub fn orbit(cam: &Camera, dx: f64, dy: f64) -> Camera {
    let (_, _, u) = basis(cam);
    let rel = sub(cam.position, cam.focal_point);
    let rel = rotate(rel, u, -dx * ORBIT_RAD_PER_PX);
    let f = unit(scale(rel, -1.0));
    let r = unit(cross(f, u));
    let rel2 = rotate(rel, r, -dy * ORBIT_RAD_PER_PX);
    let f2 = unit(scale(rel2, -1.0));
    let up2 = cross(r, f2);
    Camera {
        position: add(cam.focal_point, rel2),
        view_up: up2,
        ..cam.clone()
    }
}

/// World units per pixel at the focal point.
fn units_per_pixel(cam: &Camera) -> f64 {
    let h = f64::from(cam.height.max(1));
    match cam.projection {
        Projection::Orthographic => 2.0 * cam.parallel_scale.unwrap_or(1.0) / h,
        Projection::Perspective => {
            let d = norm(sub(cam.focal_point, cam.position));
            2.0 * d * (0.5 * cam.view_angle_deg.to_radians()).tan() / h
        }
    }
}

/// `cam` panned by (dx, dy) pixels (module docs; dy down).
pub fn pan(cam: &Camera, dx: f64, dy: f64) -> Camera {
    let (_, r, u) = basis(cam);
    let k = units_per_pixel(cam);
    let shift = add(scale(r, -dx * k), scale(u, dy * k));
    Camera {
        position: add(cam.position, shift),
        focal_point: add(cam.focal_point, shift),
        ..cam.clone()
    }
}

/// `cam` zoomed by `steps` wheel notches for a box of diagonal `diagonal` (module docs).
pub fn zoom(cam: &Camera, steps: f64, diagonal: f64) -> Camera {
    let rel = sub(cam.position, cam.focal_point);
    let d = norm(rel);
    if !(d > 0.0 && steps.is_finite()) {
        return cam.clone();
    }
    let lo = MIN_DISTANCE_FRACTION * diagonal;
    let hi = diagonal / MIN_DISTANCE_FRACTION;
    let nd = (d * (-ZOOM_PER_STEP * steps).exp()).clamp(lo.min(d), hi.max(d));
    let mut out = Camera {
        position: add(cam.focal_point, scale(rel, nd / d)),
        ..cam.clone()
    };
    if let Some(ps) = cam.parallel_scale {
        out.parallel_scale = Some(ps * nd / d);
    }
    out
}

/// `cam` looking at its focal point along world axis `axis` (0 x, 1 y, 2 z) in direction
/// `sign`, at the same distance; up is +y (+z when looking along y).
pub fn along_axis(cam: &Camera, axis: usize, sign: f64) -> Camera {
    let d = norm(sub(cam.position, cam.focal_point));
    let mut dir = [0.0; 3];
    dir[axis.min(2)] = if sign < 0.0 { -1.0 } else { 1.0 };
    let up = if axis == 1 {
        [0.0, 0.0, 1.0]
    } else {
        [0.0, 1.0, 0.0]
    };
    Camera {
        position: sub(cam.focal_point, scale(dir, d)),
        view_up: up,
        ..cam.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam() -> Camera {
        Camera::default_for_box([64.0, 64.0, 32.0], 400, 300)
    }

    fn close(a: V3, b: V3, tol: f64) -> bool {
        norm(sub(a, b)) <= tol
    }

    #[test]
    fn orbit_keeps_distance_and_focal_point_and_a_valid_up() {
        let c = cam();
        let d0 = norm(sub(c.position, c.focal_point));
        let mut o = c.clone();
        for k in 0..50 {
            o = orbit(&o, 13.0 * k as f64, -40.0);
            let d = norm(sub(o.position, o.focal_point));
            assert!((d - d0).abs() < 1e-9 * d0);
            assert_eq!(o.focal_point, c.focal_point);
            let f = unit(sub(o.focal_point, o.position));
            assert!(dot(f, o.view_up).abs() < 1e-9, "up stays orthogonal");
            assert!(o.clone().validated("test").is_ok());
        }
        // Zero motion is the identity (up re-orthogonalized, already orthogonal here).
        let z = orbit(&c, 0.0, 0.0);
        assert!(close(z.position, c.position, 1e-9));
    }

    #[test]
    fn pan_moves_eye_and_focus_together_one_pixel_per_pixel() {
        let c = cam();
        let p = pan(&c, 10.0, 0.0);
        let shift = sub(p.focal_point, c.focal_point);
        assert!(close(sub(p.position, c.position), shift, 1e-12));
        let k = units_per_pixel(&c);
        assert!((norm(shift) - 10.0 * k).abs() < 1e-9);
        // The point that was at the centre moved 10 px to the right... the camera moved left.
        let (_, r, _) = basis(&c);
        assert!(dot(shift, r) < 0.0);
    }

    #[test]
    fn zoom_scales_distance_and_clamps() {
        let c = cam();
        let diag = norm([64.0, 64.0, 32.0]);
        let d0 = norm(sub(c.position, c.focal_point));
        let z = zoom(&c, 1.0, diag);
        let d1 = norm(sub(z.position, z.focal_point));
        assert!((d1 - d0 * (-0.1f64).exp()).abs() < 1e-9);
        let far_in = zoom(&c, 1e4, diag);
        assert!(norm(sub(far_in.position, far_in.focal_point)) >= 0.02 * diag - 1e-9);
        let back = zoom(&z, -1.0, diag);
        assert!(close(back.position, c.position, 1e-9));
    }

    #[test]
    fn axis_views_are_valid_cameras() {
        let c = cam();
        for axis in 0..3 {
            for sign in [-1.0, 1.0] {
                let a = along_axis(&c, axis, sign);
                assert!(a.clone().validated("test").is_ok(), "{axis} {sign}");
            }
        }
    }
}
