//! The f64 CPU reference ray caster (docs/image-model.md): the renderer every GPU image is checked
//! against, plus a continuum reference that approximates the model's integral itself.
//!
//! # How it works
//! Each pixel's ray ([`Camera::ray`]) is clipped to the volume box ([`intersect_box`]) and
//! parametrized by s, the distance from the entry point in units of the smallest
//! spacing). Features at a point are the trilinear interpolation of the per-voxel features
//! ([`FeatureVolume::sample`]), clamped to the edge outside the box of voxel centres.
//! Samples sit at s_k = k·step from the entry point, k = 0, 1, …, plus the exit point.
//!
//! * [`Integration::Analytic`]: consecutive samples bound a segment whose features are
//!   taken as linear between the samples; each segment contributes the closed-form optical
//!   depth and the pre-integrated colour of [`crate::tf::etf::segment`]. Second order in the
//!   step (features linearized, colour mix frozen per segment).
//! * [`Integration::Numeric`]: what VTK's ray caster does — one sample per step at the
//!   start of the step, s_k = k·step; the step's opacity a = 1 − exp(−τ(s_k)·d_k) with
//!   τ = Σⱼ τⱼ and d_k = min(step, L − s_k) (the last step is shortened to the exit, unlike
//!   VTK); its colour the extinction-weighted mix c = Σⱼ τⱼ cⱼ / τ; front-to-back
//!   compositing E += T·a·c, T ← T·(1 − a). First order in the step (a left Riemann sum).
//!
//! Both stop once T < `termination` (default 1e-3, docs/image-model.md#step-and-early-termination). The pixel is
//! rgb = E + T·α_bg·rgb_bg, a = 1 − T + T·α_bg (premultiplied; background non-premultiplied,
//! default opaque black).
//!
//! The **continuum reference** ([`render_reference`]) splits each ray at every plane of
//! voxel centres (where the trilinear interpolant has kinks), so the features are smooth
//! (cubic) on each piece, and integrates the ODE Θ' = τ(s), E' = e^{−Θ} Σⱼ τⱼ(s) cⱼ there
//! with classical RK4 on sub-steps ≤ `max_substep` — fourth order, no termination, no
//! linearization: an image of the docs/image-model.md model independent of the segment formula.

use super::camera::{intersect_box, Camera, Ray};
use super::image::FloatImage;
use crate::features::Histogram2D;
use crate::tf::etf::{one_minus_exp_neg_over, segment, segment_optical_depth, Etf};

/// Errors of the CPU renderer, naming the offending input.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The feature volume is inconsistent.
    #[error("feature volume: {0}")]
    Volume(String),
    /// A render parameter is out of range.
    #[error("render parameter `{field}`: {message}")]
    Param {
        /// The parameter.
        field: &'static str,
        /// What is wrong.
        message: String,
    },
}

/// Per-voxel features (docs/features.md) on the grid of docs/formats.md#volumes, borrowed.
#[derive(Clone, Copy, Debug)]
pub struct FeatureVolume<'a> {
    dims: [usize; 3],
    spacing: [f64; 3],
    features: &'a [[f32; 2]],
    valid: Option<&'a [bool]>,
}

impl<'a> FeatureVolume<'a> {
    /// Wraps `features` (x fastest, then y, then z) of a `dims` grid with `spacing`.
    ///
    /// # Errors
    /// [`RenderError::Volume`] when a dimension is 0, the length is not nx·ny·nz, a spacing
    /// is not positive and finite, or a feature is not finite.
    pub fn new(
        dims: [usize; 3],
        spacing: [f64; 3],
        features: &'a [[f32; 2]],
    ) -> Result<Self, RenderError> {
        if dims.contains(&0) {
            return Err(RenderError::Volume(format!(
                "dims {dims:?} must all be ≥ 1"
            )));
        }
        let n = dims[0]
            .checked_mul(dims[1])
            .and_then(|v| v.checked_mul(dims[2]));
        if n != Some(features.len()) {
            return Err(RenderError::Volume(format!(
                "{} feature vectors for dims {dims:?}",
                features.len()
            )));
        }
        if !spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(RenderError::Volume(format!(
                "spacing {spacing:?} must be positive and finite"
            )));
        }
        if let Some(i) = features
            .iter()
            .position(|f| !(f[0].is_finite() && f[1].is_finite()))
        {
            return Err(RenderError::Volume(format!(
                "feature {i} is not finite: {:?}",
                features[i]
            )));
        }
        Ok(Self {
            dims,
            spacing,
            features,
            valid: None,
        })
    }

    /// Marks missing voxels (`false`, x fastest): [`FeatureVolume::sample_valid`] leaves them
    /// out (docs/image-model.md#missing-voxels); `None` keeps every voxel.
    ///
    /// # Errors
    /// [`RenderError::Volume`] when the mask length is not nx·ny·nz.
    pub fn with_validity(mut self, valid: Option<&'a [bool]>) -> Result<Self, RenderError> {
        if let Some(v) = valid {
            if v.len() != self.features.len() {
                return Err(RenderError::Volume(format!(
                    "{} validity flags for {} voxels",
                    v.len(),
                    self.features.len()
                )));
            }
        }
        self.valid = valid;
        Ok(self)
    }

    /// Grid dimensions.
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Voxel spacing (world units).
    pub fn spacing(&self) -> [f64; 3] {
        self.spacing
    }

    /// The box extent (nx·sx, ny·sy, nz·sz).
    pub fn extent(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.dims[i] as f64 * self.spacing[i])
    }

    /// The length unit (docs/formats.md#length-unit): the smallest spacing.
    pub fn unit(&self) -> f64 {
        self.spacing.iter().copied().fold(f64::INFINITY, f64::min)
    }

    /// Trilinear interpolation of the features at world point `p`, clamped to the edge
    /// outside the box of voxel centres (docs/image-model.md#emission-absorption). Missing
    /// voxels count as features (0, 0) here; [`FeatureVolume::sample_valid`] leaves them out.
    pub fn sample(&self, p: [f64; 3]) -> [f64; 2] {
        let mut out = [0.0f64; 2];
        self.corners(p, |w, idx| {
            let f = self.features[idx];
            out[0] += w * f64::from(f[0]);
            out[1] += w * f64::from(f[1]);
        });
        out
    }

    /// The missing-voxel rule (docs/image-model.md#missing-voxels): (features, weight) at `p`,
    /// where weight = Σ wᵢ over the valid corners of the trilinear cell (wᵢ the trilinear
    /// weights) and features = Σ wᵢ fᵢ / weight over those corners; ((0, 0), 0) when no corner
    /// is valid. Extinction at `p` is scaled by the weight, so a cell whose corners are all
    /// valid is ordinary trilinear interpolation, a missing voxel's centre has zero extinction,
    /// and the change between them is continuous. Without validity flags: (sample, 1).
    pub fn sample_valid(&self, p: [f64; 3]) -> ([f64; 2], f64) {
        let Some(valid) = self.valid else {
            return (self.sample(p), 1.0);
        };
        let mut out = [0.0f64; 2];
        let mut wsum = 0.0;
        self.corners(p, |w, idx| {
            if valid[idx] {
                let f = self.features[idx];
                out[0] += w * f64::from(f[0]);
                out[1] += w * f64::from(f[1]);
                wsum += w;
            }
        });
        if wsum > 0.0 {
            ([out[0] / wsum, out[1] / wsum], wsum)
        } else {
            ([0.0, 0.0], 0.0)
        }
    }

    /// Calls `f(weight, index)` for the corners of the trilinear cell at `p` with non-zero
    /// weight.
    fn corners(&self, p: [f64; 3], mut f: impl FnMut(f64, usize)) {
        let mut i0 = [0usize; 3];
        let mut fr = [0.0f64; 3];
        for a in 0..3 {
            let n = self.dims[a];
            let g = (p[a] / self.spacing[a] - 0.5).clamp(0.0, (n - 1) as f64);
            let i = (g.floor() as usize).min(n.saturating_sub(2));
            i0[a] = i;
            fr[a] = if n >= 2 { g - i as f64 } else { 0.0 };
        }
        let [nx, ny, _] = self.dims;
        let step = [
            usize::from(self.dims[0] > 1),
            nx * usize::from(self.dims[1] > 1),
            nx * ny * usize::from(self.dims[2] > 1),
        ];
        let base = i0[0] + nx * (i0[1] + ny * i0[2]);
        for corner in 0..8 {
            let mut w = 1.0;
            let mut idx = base;
            for a in 0..3 {
                if corner >> a & 1 == 1 {
                    w *= fr[a];
                    idx += step[a];
                } else {
                    w *= 1.0 - fr[a];
                }
            }
            if w != 0.0 {
                f(w, idx);
            }
        }
    }
}

/// How a ray's integral is approximated (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Integration {
    /// Closed-form segment integrals between consecutive samples (the paper's method).
    Analytic,
    /// Per-sample extinction with exp(−τ·d) opacity, VTK style.
    Numeric,
}

/// Parameters of [`render`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CpuParams {
    /// Sample spacing along the ray in length units (> 0). Default 0.5.
    pub step: f64,
    /// Analytic (default) or numeric.
    pub integration: Integration,
    /// Stop a ray once its transmittance is below this (in [0, 1); 0 disables). Default 1e-3.
    pub termination: f64,
    /// Background RGBA, not premultiplied. Default opaque black.
    pub background: [f64; 4],
}

impl Default for CpuParams {
    fn default() -> Self {
        Self {
            step: 0.5,
            integration: Integration::Analytic,
            termination: 1e-3,
            background: [0.0, 0.0, 0.0, 1.0],
        }
    }
}

fn check_background(bg: [f64; 4]) -> Result<(), RenderError> {
    if !bg.iter().all(|c| c.is_finite() && (0.0..=1.0).contains(c)) {
        return Err(RenderError::Param {
            field: "background",
            message: format!("{bg:?} must be RGBA in [0, 1]"),
        });
    }
    Ok(())
}

impl CpuParams {
    fn check(&self) -> Result<(), RenderError> {
        if !(self.step.is_finite() && self.step > 0.0) {
            return Err(RenderError::Param {
                field: "step",
                message: format!("{} must be a positive length in voxels", self.step),
            });
        }
        if !(self.termination >= 0.0 && self.termination < 1.0) {
            return Err(RenderError::Param {
                field: "termination",
                message: format!("{} must lie in [0, 1)", self.termination),
            });
        }
        check_background(self.background)
    }
}

/// Parameters of [`render_reference`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReferenceParams {
    /// Largest RK4 sub-step in length units (> 0). Default 1/16.
    pub max_substep: f64,
    /// Background RGBA, not premultiplied. Default opaque black.
    pub background: [f64; 4],
}

impl Default for ReferenceParams {
    fn default() -> Self {
        Self {
            max_substep: 1.0 / 16.0,
            background: [0.0, 0.0, 0.0, 1.0],
        }
    }
}

/// Ray state shared by both integrators.
fn finish(e: [f64; 3], t: f64, bg: [f64; 4]) -> [f64; 4] {
    [
        e[0] + t * bg[3] * bg[0],
        e[1] + t * bg[3] * bg[1],
        e[2] + t * bg[3] * bg[2],
        1.0 - t + t * bg[3],
    ]
}

fn point(ray: &Ray, t: f64) -> [f64; 3] {
    [0, 1, 2].map(|i| ray.origin[i] + t * ray.direction[i])
}

/// Integrates one ray with [`render`]'s method; returns premultiplied RGBA.
pub fn render_ray(vol: &FeatureVolume<'_>, etfs: &[Etf], ray: &Ray, p: &CpuParams) -> [f64; 4] {
    march(vol, etfs, ray, p, None, Sink::default())
}

/// A slab of a distributed frame (the twin of `render::gpu::SlabDomain`): `vol` holds the
/// features of layers starting at world z `image_z0`, rays and their step grid are those of
/// the whole box `box_extent`, and only the segments whose start lies in z ∈ `own` =
/// [lo, hi) are integrated. The background is `p.background` (transparent for a slab that
/// is composited later).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CpuSlab {
    /// The whole volume's box extent (world).
    pub box_extent: [f64; 3],
    /// World z of `vol`'s first layer's lower face.
    pub image_z0: f64,
    /// The own z range (world).
    pub own: [f64; 2],
}

/// [`render_ray`] for a slab of a distributed frame.
pub fn render_ray_slab(
    vol: &FeatureVolume<'_>,
    etfs: &[Etf],
    ray: &Ray,
    p: &CpuParams,
    slab: &CpuSlab,
) -> [f64; 4] {
    march(vol, etfs, ray, p, Some(slab), Sink::default())
}

/// Where a march adds the ray's visibility: per ETF (one entry per ETF of the list) and
/// per feature bin (the sums and the grid).
#[derive(Default)]
struct Sink<'a> {
    etfs: Option<&'a mut [f64]>,
    bins: Option<(&'a mut [f64], [usize; 2])>,
}

/// Marches one ray; with the sink's per-ETF sums it also adds each visible ETF's share of
/// the ray's opacity, Σ_segments T·(1 − e^{−R})·R_j/R (the GPU's `VISIBILITY`), and with its
/// bins each segment's opacity to the bin of its mid features (`BIN_VISIBILITY`).
fn march(
    vol: &FeatureVolume<'_>,
    etfs: &[Etf],
    ray: &Ray,
    p: &CpuParams,
    slab: Option<&CpuSlab>,
    sink: Sink<'_>,
) -> [f64; 4] {
    let Sink {
        etfs: mut vis,
        mut bins,
    } = sink;
    // The per-bin visibility: a segment's opacity goes to the bin of its mid features.
    let mut add_bin = |x: [f64; 2], opacity: f64| {
        if let Some((b, [nx, ny])) = bins.as_mut() {
            let i = Histogram2D::axis_bin(x[0], *nx) + *nx * Histogram2D::axis_bin(x[1], *ny);
            b[i] += opacity;
        }
    };
    let extent = slab.map(|s| s.box_extent).unwrap_or_else(|| vol.extent());
    let Some((t0, t1)) = intersect_box(ray.origin, ray.direction, [0.0; 3], extent) else {
        return finish([0.0; 3], 1.0, p.background);
    };
    let z0 = slab.map(|s| s.image_z0).unwrap_or(0.0);
    let unit = vol.unit();
    let len = (t1 - t0) / unit; // length units (the smallest spacing)
                                // Features and valid-corner weight (1 without missing voxels) at s.
    let at = |s: f64| {
        let mut x = point(ray, t0 + s * unit);
        x[2] -= z0;
        vol.sample_valid(x)
    };
    // Whether the segment starting at s is this frame's.
    let own = |s: f64| match slab {
        None => true,
        Some(sl) => {
            let z = point(ray, t0 + s * unit)[2];
            z >= sl.own[0] && z < sl.own[1]
        }
    };
    let mut e = [0.0f64; 3];
    let mut trans = 1.0f64;
    let n = (len / p.step).ceil().max(1.0) as usize;
    match p.integration {
        Integration::Analytic => {
            let mut front: Option<([f64; 2], f64)> = None;
            let mut s = 0.0;
            for k in 0..n {
                let s_next = if k + 1 == n {
                    len
                } else {
                    (k + 1) as f64 * p.step
                };
                if !own(s) {
                    front = None;
                    s = s_next;
                    continue;
                }
                let (xf, vf) = front.unwrap_or_else(|| at(s));
                let (xb, vb) = at(s_next);
                // Extinction scaled by the segment's mean valid weight (missing voxels).
                let d = (s_next - s) * (0.5 * (vf + vb));
                let seg = segment(etfs, xf, xb, d); // skips invisible ETFs
                for (acc, em) in e.iter_mut().zip(seg.emission) {
                    *acc += trans * em;
                }
                let a = trans * one_minus_exp_neg_over(seg.optical_depth);
                if let Some(v) = vis.as_deref_mut() {
                    for (vj, etf) in v.iter_mut().zip(etfs) {
                        if etf.visible {
                            *vj += a * segment_optical_depth(etf, xf, xb, d);
                        }
                    }
                }
                if seg.optical_depth > 0.0 {
                    add_bin(
                        [0.5 * (xf[0] + xb[0]), 0.5 * (xf[1] + xb[1])],
                        a * seg.optical_depth,
                    );
                }
                trans *= (-seg.optical_depth).exp();
                if trans < p.termination {
                    break;
                }
                front = Some((xb, vb));
                s = s_next;
            }
        }
        Integration::Numeric => {
            for k in 0..n {
                let s = k as f64 * p.step;
                let d = p.step.min(len - s);
                if d.is_nan() || d <= 0.0 {
                    break;
                }
                if !own(s) {
                    continue;
                }
                let (x, v) = at(s);
                let mut tau = 0.0;
                let mut tc = [0.0; 3];
                for etf in etfs.iter().filter(|e| e.visible) {
                    let tj = v * etf.extinction(x);
                    tau += tj;
                    for (acc, col) in tc.iter_mut().zip(etf.color) {
                        *acc += tj * col;
                    }
                }
                if tau > 0.0 {
                    let a = -(-tau * d).exp_m1();
                    for (acc, w) in e.iter_mut().zip(tc) {
                        *acc += trans * a * w / tau;
                    }
                    if let Some(vs) = vis.as_deref_mut() {
                        for (vj, etf) in vs.iter_mut().zip(etfs) {
                            if etf.visible {
                                *vj += trans * a * v * etf.extinction(x) / tau;
                            }
                        }
                    }
                    add_bin(x, trans * a);
                    trans *= 1.0 - a;
                }
                if trans < p.termination {
                    break;
                }
            }
        }
    }
    finish(e, trans, p.background)
}

/// [`render`] of a slab of a distributed frame ([`CpuSlab`]).
///
/// # Errors
/// [`RenderError::Param`] for an out-of-range parameter.
pub fn render_slab(
    vol: &FeatureVolume<'_>,
    etfs: &[Etf],
    camera: &Camera,
    p: &CpuParams,
    slab: &CpuSlab,
) -> Result<FloatImage, RenderError> {
    p.check()?;
    Ok(par_image(camera.width, camera.height, |u, v| {
        render_ray_slab(vol, etfs, &camera.ray(u, v), p, slab)
    }))
}

/// The f64 twin of the GPU's visibility ([`crate::render::gpu::FrameStats::visibility`]):
/// per ETF of `etfs` (0 for hidden ones), its share of each pixel's opacity summed over the
/// image and divided by the pixel count.
///
/// # Errors
/// [`RenderError::Param`] for an out-of-range parameter.
pub fn visibility(
    vol: &FeatureVolume<'_>,
    etfs: &[Etf],
    camera: &Camera,
    p: &CpuParams,
) -> Result<Vec<f64>, RenderError> {
    p.check()?;
    let mut sums = vec![0.0; etfs.len()];
    for v in 0..camera.height {
        for u in 0..camera.width {
            let sink = Sink {
                etfs: Some(&mut sums),
                bins: None,
            };
            march(vol, etfs, &camera.ray(u, v), p, None, sink);
        }
    }
    let n = f64::from(camera.width) * f64::from(camera.height);
    Ok(sums.into_iter().map(|x| x / n).collect())
}

/// The f64 twin of the GPU's visibility per feature bin
/// ([`crate::render::gpu::FrameStats::bin_visibility`]): per bin of the `bins` grid over
/// [0, 1]² (index x + bins_x·y, as [`Histogram2D::bin_of`]), the opacity of the segments
/// whose mid features fall in it (analytic: the mean of the segment's two samples; numeric:
/// the step's sample), summed over the image and divided by the pixel count.
///
/// # Errors
/// [`RenderError::Param`] for an out-of-range parameter or an empty grid.
pub fn bin_visibility(
    vol: &FeatureVolume<'_>,
    etfs: &[Etf],
    camera: &Camera,
    p: &CpuParams,
    bins: [usize; 2],
) -> Result<Vec<f64>, RenderError> {
    p.check()?;
    if bins[0] == 0 || bins[1] == 0 {
        return Err(RenderError::Param {
            field: "bins",
            message: format!("must be positive, got {}×{}", bins[0], bins[1]),
        });
    }
    let mut sums = vec![0.0; bins[0] * bins[1]];
    for v in 0..camera.height {
        for u in 0..camera.width {
            let sink = Sink {
                etfs: None,
                bins: Some((&mut sums, bins)),
            };
            march(vol, etfs, &camera.ray(u, v), p, None, sink);
        }
    }
    let n = f64::from(camera.width) * f64::from(camera.height);
    Ok(sums.into_iter().map(|x| x / n).collect())
}

/// Renders an image with the camera's size.
///
/// # Errors
/// [`RenderError::Param`] for an out-of-range parameter.
pub fn render(
    vol: &FeatureVolume<'_>,
    etfs: &[Etf],
    camera: &Camera,
    p: &CpuParams,
) -> Result<FloatImage, RenderError> {
    p.check()?;
    Ok(par_image(camera.width, camera.height, |u, v| {
        render_ray(vol, etfs, &camera.ray(u, v), p)
    }))
}

/// The t values (world, along `ray`) in (t0, t1) where the ray crosses a plane of voxel
/// centres, sorted, with t0 and t1 at the ends.
fn kink_points(vol: &FeatureVolume<'_>, ray: &Ray, t0: f64, t1: f64) -> Vec<f64> {
    let mut ts = vec![t0, t1];
    for a in 0..3 {
        let d = ray.direction[a];
        if d == 0.0 || vol.dims[a] < 2 {
            continue;
        }
        for i in 0..vol.dims[a] {
            let t = ((i as f64 + 0.5) * vol.spacing[a] - ray.origin[a]) / d;
            if t > t0 && t < t1 {
                ts.push(t);
            }
        }
    }
    ts.sort_by(f64::total_cmp);
    ts.dedup();
    ts
}

/// Integrates one ray with the continuum reference (module docs); premultiplied RGBA.
pub fn reference_ray(
    vol: &FeatureVolume<'_>,
    etfs: &[Etf],
    ray: &Ray,
    p: &ReferenceParams,
) -> [f64; 4] {
    let Some((t0, t1)) = intersect_box(ray.origin, ray.direction, [0.0; 3], vol.extent()) else {
        return finish([0.0; 3], 1.0, p.background);
    };
    let unit = vol.unit();
    let visible: Vec<&Etf> = etfs.iter().filter(|e| e.visible).collect();
    // f(t_world, Θ) = (τ, e^{−Θ} Σ τⱼ cⱼ), derivatives with respect to s = t/unit.
    let f = |t: f64, theta: f64| -> [f64; 4] {
        let (x, v) = vol.sample_valid(point(ray, t));
        let mut tau = 0.0;
        let mut tc = [0.0; 3];
        for etf in &visible {
            let tj = v * etf.extinction(x);
            tau += tj;
            for (acc, col) in tc.iter_mut().zip(etf.color) {
                *acc += tj * col;
            }
        }
        let k = (-theta).exp();
        [tau, k * tc[0], k * tc[1], k * tc[2]]
    };
    let mut y = [0.0f64; 4]; // Θ, E_r, E_g, E_b
    let ts = kink_points(vol, ray, t0, t1);
    for w in ts.windows(2) {
        let piece = (w[1] - w[0]) / unit;
        let m = (piece / p.max_substep).ceil().max(1.0) as usize;
        let h = piece / m as f64;
        for j in 0..m {
            let ta = w[0] + (w[1] - w[0]) * j as f64 / m as f64;
            let tm = ta + 0.5 * h * unit;
            let tb = if j + 1 == m {
                w[1]
            } else {
                w[0] + (w[1] - w[0]) * (j + 1) as f64 / m as f64
            };
            let k1 = f(ta, y[0]);
            let k2 = f(tm, y[0] + 0.5 * h * k1[0]);
            let k3 = f(tm, y[0] + 0.5 * h * k2[0]);
            let k4 = f(tb, y[0] + h * k3[0]);
            for i in 0..4 {
                y[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
        }
    }
    finish([y[1], y[2], y[3]], (-y[0]).exp(), p.background)
}

/// Renders the continuum reference image (slow; for verification).
///
/// # Errors
/// [`RenderError::Param`] for an out-of-range parameter.
pub fn render_reference(
    vol: &FeatureVolume<'_>,
    etfs: &[Etf],
    camera: &Camera,
    p: &ReferenceParams,
) -> Result<FloatImage, RenderError> {
    if !p.max_substep.is_finite() || p.max_substep <= 0.0 {
        return Err(RenderError::Param {
            field: "max_substep",
            message: format!("{} must be a positive length in voxels", p.max_substep),
        });
    }
    check_background(p.background)?;
    Ok(par_image(camera.width, camera.height, |u, v| {
        reference_ray(vol, etfs, &camera.ray(u, v), p)
    }))
}

/// Evaluates `f(u, v)` for every pixel on scoped threads (rows interleaved).
fn par_image<F: Fn(u32, u32) -> [f64; 4] + Sync>(width: u32, height: u32, f: F) -> FloatImage {
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(height.max(1) as usize);
    let w = width as usize;
    let mut rgba = vec![[0.0f32; 4]; w * height as usize];
    let mut rows: Vec<(usize, &mut [[f32; 4]])> = rgba.chunks_mut(w.max(1)).enumerate().collect();
    let per = rows.len().div_ceil(threads.max(1)).max(1);
    std::thread::scope(|scope| {
        for chunk in rows.chunks_mut(per) {
            let f = &f;
            scope.spawn(move || {
                for (v, row) in chunk.iter_mut() {
                    for (u, px) in row.iter_mut().enumerate() {
                        *px = f(u as u32, *v as u32).map(|c| c as f32);
                    }
                }
            });
        }
    });
    FloatImage {
        width,
        height,
        rgba,
    }
}
