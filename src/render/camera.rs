//! The camera (docs/camera.md): the camera file, ray generation, the default and orbit cameras, and
//! ray–box intersection. World coordinates are those of docs/formats.md#volumes (the volume box is
//! [0, nx·sx] × [0, ny·sy] × [0, nz·sz]). `glsl/common/camera.glsl` mirrors [`Camera::ray`]
//! and [`intersect_box`] for the GPU.
//!
//! # Conventions (docs/camera.md, restated)
//! forward = normalize(focal_point − position); right = normalize(forward × view_up);
//! up = right × forward. Pixel (u, v), u rightwards, v downwards (row 0 at the top), has
//! ndc = (2(u + ½)/W − 1, 1 − 2(v + ½)/H), aspect = W/H.
//! * perspective: origin = position, direction = normalize(forward + ndc.x·t·aspect·right +
//!   ndc.y·t·up), t = tan(view_angle/2), `view_angle_deg` the full vertical angle;
//! * orthographic: origin = position + ndc.x·parallel_scale·aspect·right +
//!   ndc.y·parallel_scale·up, direction = forward; `parallel_scale` is the half-height.
//!
//! With view_up = +y and forward = +z, right = +z × +y = −x: looking along +z, world x grows
//! to the left of the image (a right-handed world seen from its −z side, as in VTK).

use serde::{Deserialize, Serialize};
use std::path::Path;

/// Projection type.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Projection {
    /// Pinhole camera at `position`.
    Perspective,
    /// Parallel rays along the view direction.
    Orthographic,
}

/// A camera file (docs/camera.md). Build through [`Camera::from_json`] / [`Camera::load`] /
/// [`Camera::validated`], which check every field.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    /// Perspective or orthographic.
    pub projection: Projection,
    /// Eye position (world coordinates).
    pub position: [f64; 3],
    /// The point looked at.
    pub focal_point: [f64; 3],
    /// Up hint; must not be parallel to the viewing direction.
    pub view_up: [f64; 3],
    /// Full vertical view angle in degrees, in (0, 180); used by perspective cameras.
    #[serde(default = "default_angle")]
    pub view_angle_deg: f64,
    /// Half-height of the view in world units; required by orthographic cameras.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub parallel_scale: Option<f64>,
    /// Image width in pixels, ≥ 1.
    pub width: u32,
    /// Image height in pixels, ≥ 1.
    pub height: u32,
}

fn default_angle() -> f64 {
    DEFAULT_VIEW_ANGLE_DEG
}

/// Default vertical view angle (docs/camera.md#default-camera).
pub const DEFAULT_VIEW_ANGLE_DEG: f64 = 30.0;
/// Fraction of the image height (or width) the default camera fills with the box.
pub const DEFAULT_FILL: f64 = 0.8;

/// Errors of camera files; each names the file and, for bad values, the field.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// The file could not be read.
    #[error("cannot read camera file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The JSON is malformed or has unknown/missing fields.
    #[error("camera file {path}: {message} (fields: projection, position, focal_point, view_up, view_angle_deg, parallel_scale, width, height)")]
    Parse {
        /// The file.
        path: String,
        /// serde's message (it names the field).
        message: String,
    },
    /// A field has an unusable value.
    #[error("camera file {path}: `{field}` {message}")]
    Invalid {
        /// The file.
        path: String,
        /// The field.
        field: &'static str,
        /// What is wrong and what to do.
        message: String,
    },
}

/// A ray: `origin + t·direction`, direction of unit length (world units).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ray {
    /// Start point.
    pub origin: [f64; 3],
    /// Unit direction.
    pub direction: [f64; 3],
}

/// The orthonormal camera frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    /// Unit viewing direction.
    pub forward: [f64; 3],
    /// Unit image-right direction.
    pub right: [f64; 3],
    /// Unit image-up direction.
    pub up: [f64; 3],
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}
/// x > 0 and finite (false for NaN).
fn positive_finite(x: f64) -> bool {
    x.is_finite() && x > 0.0
}
fn normalize(a: [f64; 3]) -> [f64; 3] {
    scale(a, 1.0 / norm(a))
}

impl Camera {
    /// Parses and validates a camera from JSON text; `path` is only used in messages.
    ///
    /// # Errors
    /// [`CameraError::Parse`] or [`CameraError::Invalid`].
    pub fn from_json(text: &str, path: &str) -> Result<Self, CameraError> {
        let cam: Self = serde_json::from_str(text).map_err(|e| CameraError::Parse {
            path: path.to_string(),
            message: e.to_string(),
        })?;
        cam.validated(path)
    }

    /// Reads and validates a camera file.
    ///
    /// # Errors
    /// [`CameraError`] naming the file (and the field).
    pub fn load(path: &Path) -> Result<Self, CameraError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| CameraError::Io {
            path: p.clone(),
            source,
        })?;
        Self::from_json(&text, &p)
    }

    /// Checks every field; returns the camera unchanged when it is usable.
    ///
    /// # Errors
    /// [`CameraError::Invalid`] naming the first bad field.
    pub fn validated(self, path: &str) -> Result<Self, CameraError> {
        let bad = |field: &'static str, message: String| CameraError::Invalid {
            path: path.to_string(),
            field,
            message,
        };
        for (field, v) in [
            ("position", self.position),
            ("focal_point", self.focal_point),
            ("view_up", self.view_up),
        ] {
            if !v.iter().all(|c| c.is_finite()) {
                return Err(bad(field, format!("{v:?} must be three finite numbers")));
            }
        }
        let f = sub(self.focal_point, self.position);
        let fl = norm(f);
        if !positive_finite(fl) {
            return Err(bad(
                "focal_point",
                "equals `position`; the camera needs a viewing direction".into(),
            ));
        }
        let ul = norm(self.view_up);
        if !positive_finite(ul) {
            return Err(bad(
                "view_up",
                "is the zero vector; give the image's up direction, e.g. [0, 1, 0]".into(),
            ));
        }
        // sin of the angle between view_up and forward.
        let sin = norm(cross(f, self.view_up)) / (fl * ul);
        if sin.is_nan() || sin <= 1e-6 {
            return Err(bad(
                "view_up",
                format!("{:?} is parallel to the viewing direction (focal_point − position); choose an up vector across it", self.view_up),
            ));
        }
        if self.width == 0 {
            return Err(bad("width", "must be at least 1 pixel".into()));
        }
        if self.height == 0 {
            return Err(bad("height", "must be at least 1 pixel".into()));
        }
        match self.projection {
            Projection::Perspective => {
                let a = self.view_angle_deg;
                if !(a > 0.0 && a < 180.0) {
                    return Err(bad("view_angle_deg", format!("{a} must lie in (0, 180) degrees")));
                }
            }
            Projection::Orthographic => match self.parallel_scale {
                None => {
                    return Err(bad("parallel_scale", "is required for an orthographic camera (the view's half-height in world units)".into()))
                }
                Some(s) if !(s > 0.0 && s.is_finite()) => {
                    return Err(bad("parallel_scale", format!("{s} must be a positive half-height in world units")))
                }
                Some(_) => {}
            },
        }
        Ok(self)
    }

    /// Serializes the camera as pretty JSON (a valid camera file).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a camera always serializes")
    }

    /// The camera frame (forward, right, up) of docs/camera.md#frame. Valid for validated cameras.
    pub fn frame(&self) -> Frame {
        let forward = normalize(sub(self.focal_point, self.position));
        let right = normalize(cross(forward, self.view_up));
        let up = cross(right, forward);
        Frame { forward, right, up }
    }

    /// W/H.
    pub fn aspect(&self) -> f64 {
        f64::from(self.width) / f64::from(self.height)
    }

    /// The ray through the centre of pixel (u, v) (u rightwards, v downwards from the top).
    pub fn ray(&self, u: u32, v: u32) -> Ray {
        self.ray_at(f64::from(u) + 0.5, f64::from(v) + 0.5)
    }

    /// The ray through a continuous image position (px, py) in pixels (the centre of pixel
    /// (u, v) is (u + ½, v + ½)); for jittered or supersampled rendering.
    pub fn ray_at(&self, px: f64, py: f64) -> Ray {
        let fr = self.frame();
        let nx = 2.0 * px / f64::from(self.width) - 1.0;
        let ny = 1.0 - 2.0 * py / f64::from(self.height);
        let aspect = self.aspect();
        match self.projection {
            Projection::Perspective => {
                let t = (0.5 * self.view_angle_deg.to_radians()).tan();
                let d = add(
                    add(fr.forward, scale(fr.right, nx * t * aspect)),
                    scale(fr.up, ny * t),
                );
                Ray {
                    origin: self.position,
                    direction: normalize(d),
                }
            }
            Projection::Orthographic => {
                let ps = self.parallel_scale.unwrap_or(1.0);
                let o = add(
                    add(self.position, scale(fr.right, nx * ps * aspect)),
                    scale(fr.up, ny * ps),
                );
                Ray {
                    origin: o,
                    direction: fr.forward,
                }
            }
        }
    }

    /// The default camera for a volume box [0, extent] (docs/camera.md#default-camera): perspective, 30°,
    /// focal point at the box centre, view_up +y, looking along +z from the −z side, at the
    /// distance where the box's nearest face (z = 0, the largest part of its silhouette)
    /// fills [`DEFAULT_FILL`] = 80% of the image height — or of the width, whichever is
    /// tighter, so a wide box is not cut at the sides. Precisely, with t = tan 15°,
    /// half = max(extent_y/2, extent_x/(2·aspect)): position = (cx, cy, −half/(0.8·t)).
    pub fn default_for_box(extent: [f64; 3], width: u32, height: u32) -> Self {
        let c = scale(extent, 0.5);
        let aspect = f64::from(width.max(1)) / f64::from(height.max(1));
        let t = (0.5 * DEFAULT_VIEW_ANGLE_DEG.to_radians()).tan();
        let half = (0.5 * extent[1])
            .max(0.5 * extent[0] / aspect)
            .max(f64::MIN_POSITIVE);
        let front_distance = half / (DEFAULT_FILL * t);
        Self {
            projection: Projection::Perspective,
            position: [c[0], c[1], -front_distance],
            focal_point: c,
            view_up: [0.0, 1.0, 0.0],
            view_angle_deg: DEFAULT_VIEW_ANGLE_DEG,
            parallel_scale: None,
            width: width.max(1),
            height: height.max(1),
        }
    }

    /// `n` cameras on a circle about the focal point (the box centre for the default
    /// camera): camera k is this one with `position` rotated by 2πk/n about the axis
    /// through `focal_point` along `view_up` (right-hand rule); camera 0 is this camera.
    /// Distance, view_up and the rest are unchanged. `n = 0` gives an empty list.
    pub fn orbit(&self, n: usize) -> Vec<Self> {
        let axis = normalize(self.view_up);
        let r = sub(self.position, self.focal_point);
        (0..n)
            .map(|k| {
                let a = std::f64::consts::TAU * k as f64 / n as f64;
                let (s, c) = a.sin_cos();
                // Rodrigues: r cos a + (k × r) sin a + k (k·r)(1 − cos a)
                let rot = add(
                    add(scale(r, c), scale(cross(axis, r), s)),
                    scale(axis, dot(axis, r) * (1.0 - c)),
                );
                Self {
                    position: add(self.focal_point, rot),
                    ..self.clone()
                }
            })
            .collect()
    }
}

/// Slab-method ray–box intersection. Returns the parameter interval (t_enter, t_exit) of
/// `origin + t·direction` inside [box_min, box_max], clipped to t ≥ 0, or `None` when the ray
/// misses (or only touches in a zero-length interval). Robust to zero direction components:
/// such an axis constrains nothing if the origin lies within its slab, and rejects the ray
/// otherwise (no 0·∞ NaN).
pub fn intersect_box(
    origin: [f64; 3],
    direction: [f64; 3],
    box_min: [f64; 3],
    box_max: [f64; 3],
) -> Option<(f64, f64)> {
    let mut t0 = 0.0f64;
    let mut t1 = f64::INFINITY;
    for i in 0..3 {
        let d = direction[i];
        if d == 0.0 {
            if origin[i] < box_min[i] || origin[i] > box_max[i] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d;
        let mut a = (box_min[i] - origin[i]) * inv;
        let mut b = (box_max[i] - origin[i]) * inv;
        if a > b {
            std::mem::swap(&mut a, &mut b);
        }
        t0 = t0.max(a);
        t1 = t1.min(b);
    }
    (t1 > t0).then_some((t0, t1))
}

/// The camera as `glsl/common/camera.glsl` reads it (`Camera`, std140/std430, 80 bytes).
///
/// | offset | GLSL | field |
/// |---|---|---|
/// | 0 | `vec3 position` | eye |
/// | 12 | `uint projection` | 0 perspective, 1 orthographic |
/// | 16 | `vec3 forward` | unit view direction |
/// | 28 | `float tan_half_angle` | tan(view_angle/2) |
/// | 32 | `vec3 right` | unit |
/// | 44 | `float parallel_scale` | half-height (orthographic) |
/// | 48 | `vec3 up` | unit |
/// | 60 | `float aspect` | W/H |
/// | 64 | `vec2 image_size` | (W, H) |
/// | 72 | `vec2 pad` | 0 |
#[repr(C, align(16))]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CameraGpu {
    /// Eye position.
    pub position: [f32; 3],
    /// 0 perspective, 1 orthographic.
    pub projection: u32,
    /// Unit view direction.
    pub forward: [f32; 3],
    /// tan(view_angle/2).
    pub tan_half_angle: f32,
    /// Unit right vector.
    pub right: [f32; 3],
    /// Orthographic half-height (0 for perspective).
    pub parallel_scale: f32,
    /// Unit up vector.
    pub up: [f32; 3],
    /// W/H.
    pub aspect: f32,
    /// (W, H) in pixels.
    pub image_size: [f32; 2],
    /// Padding (0).
    pub pad: [f32; 2],
}

impl CameraGpu {
    /// Packs a validated camera.
    pub fn from_camera(c: &Camera) -> Self {
        let fr = c.frame();
        let v = |a: [f64; 3]| a.map(|x| x as f32);
        Self {
            position: v(c.position),
            projection: match c.projection {
                Projection::Perspective => 0,
                Projection::Orthographic => 1,
            },
            forward: v(fr.forward),
            tan_half_angle: (0.5 * c.view_angle_deg.to_radians()).tan() as f32,
            right: v(fr.right),
            parallel_scale: c.parallel_scale.unwrap_or(0.0) as f32,
            up: v(fr.up),
            aspect: c.aspect() as f32,
            image_size: [c.width as f32, c.height as f32],
            pad: [0.0; 2],
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use std::mem::{offset_of, size_of};

    #[test]
    fn camera_gpu_layout() {
        assert_eq!(size_of::<CameraGpu>(), 80);
        assert_eq!(offset_of!(CameraGpu, projection), 12);
        assert_eq!(offset_of!(CameraGpu, forward), 16);
        assert_eq!(offset_of!(CameraGpu, tan_half_angle), 28);
        assert_eq!(offset_of!(CameraGpu, right), 32);
        assert_eq!(offset_of!(CameraGpu, parallel_scale), 44);
        assert_eq!(offset_of!(CameraGpu, up), 48);
        assert_eq!(offset_of!(CameraGpu, aspect), 60);
        assert_eq!(offset_of!(CameraGpu, image_size), 64);
        assert_eq!(offset_of!(CameraGpu, pad), 72);
    }

    use super::*;

    #[test]
    fn slab_handles_axis_parallel_rays() {
        let r = intersect_box([0.5, 0.5, -1.0], [0.0, 0.0, 1.0], [0.0; 3], [1.0; 3]);
        assert_eq!(r, Some((1.0, 2.0)));
        assert_eq!(
            intersect_box([1.5, 0.5, -1.0], [0.0, 0.0, 1.0], [0.0; 3], [1.0; 3]),
            None
        );
        // Origin inside: enters at 0.
        assert_eq!(
            intersect_box([0.5; 3], [1.0, 0.0, 0.0], [0.0; 3], [1.0; 3]),
            Some((0.0, 0.5))
        );
        // Pointing away.
        assert_eq!(
            intersect_box([0.5, 0.5, 2.0], [0.0, 0.0, 1.0], [0.0; 3], [1.0; 3]),
            None
        );
        // Negative zero behaves like zero.
        assert_eq!(
            intersect_box([0.5, 0.5, -1.0], [-0.0, 0.0, 1.0], [0.0; 3], [1.0; 3]),
            Some((1.0, 2.0))
        );
    }
}
