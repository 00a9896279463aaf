//! The 2D feature space (docs/features.md): normalized value × normalized gradient magnitude, and
//! 2D histograms of it that keep per-bin moments.
//!
//! How it works: value' = (v − vmin)/(vmax − vmin) is computed on the host in f64 (exact for
//! every voxel type, including 32-bit integers and f64 data that f32 would round badly) and
//! handed to the GPU as f32. The gradient is numpy.gradient of value' with respect to world
//! coordinates in units of the smallest spacing: second-order central differences inside,
//! first-order one-sided differences on the border faces, and 0 along an axis with a single
//! sample (numpy refuses such an axis; a 2D slice stack is still a valid volume here).
//! gradient' = |∇value'| / max|∇value'|, 0 everywhere when the max is 0.
//!
//! Missing voxels (NaN/Inf, kept by [`crate::volume::InvalidPolicy::Mask`]) are left out:
//! the value range is that of the finite voxels, a finite voxel next to a missing one takes
//! the one-sided difference away from it (as on a border face; 0 when both neighbours on an
//! axis are missing), missing voxels get the features (0, 0), no part in gmax, and
//! [`Features64::valid`] marks them so histograms and fits skip them.
//!
//! [`compute_features_f64`] is the f64 reference, the CPU twin of `features::gpu`.
//! [`Histogram2D`] is the binned form used by grouped EM.

pub mod flow;
pub mod gpu;
pub mod histogram;
pub mod pair;
pub mod stream;

pub use histogram::{find_atoms, Atom, Histogram2D};

use crate::volume::Volume;

/// Errors of feature computation.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// The volume has one value only, so value' is undefined.
    #[error("{file}: every voxel has the value {value}; a constant volume has no feature space (docs/features.md) — pick another volume or field")]
    Constant { file: String, value: f64 },
    /// Every voxel is missing (NaN/Inf or outside the mask).
    #[error("{file}: every voxel is missing (NaN/Inf or outside the mask); there is nothing to normalize or fit — check the file or the mask")]
    AllMissing { file: String },
    /// A given value range is unusable.
    #[error("{file}: value range [{lo}, {hi}] is empty or not finite; pass vmin < vmax")]
    BadRange { file: String, lo: f64, hi: f64 },
    /// The two volumes of a two-variable space are on different grids.
    #[error("{x} and {y}: a two-variable feature space needs both on one grid, but they have {what}; resample one onto the other's grid")]
    GridMismatch { x: String, y: String, what: String },
    /// GPU failure.
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    /// The data does not fit the device.
    #[error("{0}")]
    TooLarge(String),
    /// Reading a slab of the volume failed.
    #[error(transparent)]
    Volume(#[from] crate::volume::VolumeError),
    /// Exchanging partial results with the other processes of a distributed run failed.
    #[error("distributed run: {0}")]
    Comm(String),
}

/// The normalization that maps raw values and gradients to [0, 1] (docs/features.md#normalization).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalization {
    /// Raw value mapped to value' = 0.
    pub vmin: f64,
    /// Raw value mapped to value' = 1.
    pub vmax: f64,
    /// max |∇value'| (per unit length, docs/formats.md#length-unit) mapped to gradient' = 1; 0 for flat data.
    pub gmax: f64,
    /// Two-variable spaces ([`pair`]): the raw range of the y axis's quantity mapped to
    /// y' = 0 and 1 (`gmax` is then 0); `None` when y is the gradient magnitude of x.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y_range: Option<(f64, f64)>,
}

impl Normalization {
    /// The raw x quantity at x' = `t`.
    pub fn raw_x(&self, t: f64) -> f64 {
        self.vmin + t * (self.vmax - self.vmin)
    }
    /// The raw y quantity at y' = `t`: the gradient magnitude per unit length, or the second
    /// quantity of a two-variable space.
    pub fn raw_y(&self, t: f64) -> f64 {
        match self.y_range {
            Some((lo, hi)) => lo + t * (hi - lo),
            None => t * self.gmax,
        }
    }
    /// Factor turning |∇value'| into gradient' (0 when the volume has no gradient at all).
    pub fn gradient_scale(&self) -> f64 {
        if self.gmax > 0.0 {
            1.0 / self.gmax
        } else {
            0.0
        }
    }
}

/// Checks and returns the value range to normalize with: the given one, or the volume's.
///
/// # Errors
/// A constant volume or an empty/non-finite range.
pub fn value_range(vol: &Volume, given: Option<(f64, f64)>) -> Result<(f64, f64), FeatureError> {
    let (lo, hi) = match given {
        Some(r) => r,
        None => vol.value_range(),
    };
    if given.is_none() && lo > hi {
        return Err(FeatureError::AllMissing {
            file: vol.source.clone(),
        });
    }
    check_range(&vol.source, lo, hi)
}

/// Checks a value range found or given for the volume `file`.
///
/// # Errors
/// A constant volume or an empty/non-finite range.
pub fn check_range(file: &str, lo: f64, hi: f64) -> Result<(f64, f64), FeatureError> {
    if !(lo.is_finite() && hi.is_finite()) || hi < lo {
        return Err(FeatureError::BadRange {
            file: file.to_string(),
            lo,
            hi,
        });
    }
    if hi == lo {
        return Err(FeatureError::Constant {
            file: file.to_string(),
            value: lo,
        });
    }
    Ok((lo, hi))
}

/// Grid spacing along each axis in units of the smallest spacing (docs/formats.md#length-unit).
pub fn unit_spacing(vol: &Volume) -> [f64; 3] {
    unit_spacing_of(vol.spacing)
}

/// [`unit_spacing`] of a grid spacing.
pub fn unit_spacing_of(s: [f64; 3]) -> [f64; 3] {
    let m = s[0].min(s[1]).min(s[2]);
    [s[0] / m, s[1] / m, s[2] / m]
}

/// value' of voxels in the half-open z-range, as f32 (computed in f64, then rounded once);
/// NaN for missing voxels ([`voxel_valid`]), the marker `glsl/features/features.comp` tests.
pub fn normalized_layers(vol: &Volume, lo: f64, hi: f64, z0: usize, z1: usize) -> Vec<f32> {
    let layer = vol.dims[0] * vol.dims[1];
    let inv = 1.0 / (hi - lo);
    (z0 * layer..z1 * layer)
        .map(|i| {
            if voxel_valid(vol, i) {
                ((vol.value_f64(i) - lo) * inv) as f32
            } else {
                f32::NAN
            }
        })
        .collect()
}

/// The validity predicate of the feature space: voxel `idx` takes part in the normalization,
/// the gradients of its neighbours, the histogram and the fits when its value is finite.
/// A mask volume makes the voxels outside it NaN on load ([`crate::volume::apply_mask`]), so
/// this one predicate covers both.
#[inline]
pub fn voxel_valid(vol: &Volume, idx: usize) -> bool {
    vol.is_valid(idx)
}

/// The f32 marker test of the GPU twin: a value' is missing when its exponent bits are all
/// ones (NaN or ±Inf), a test no floating-point optimization can remove.
#[inline]
pub fn marker_missing(x: f32) -> bool {
    x.to_bits() & 0x7f80_0000 == 0x7f80_0000
}

/// One axis of numpy.gradient at a sample whose lower / upper neighbour may be absent
/// (border, or a missing voxel): central difference with both, one-sided with one, 0 with
/// neither. `glsl/features/features.comp` has the same rule (`deriv`).
#[inline]
pub fn deriv(fm: Option<f64>, f0: f64, fp: Option<f64>, h: f64) -> f64 {
    match (fm, fp) {
        (Some(m), Some(p)) => (p - m) / (2.0 * h),
        (None, Some(p)) => (p - f0) / h,
        (Some(m), None) => (f0 - m) / h,
        (None, None) => 0.0,
    }
}

/// Per-voxel features in f64 (the reference), together with the normalization used.
#[derive(Clone, Debug)]
pub struct Features64 {
    /// Dims of the volume.
    pub dims: [usize; 3],
    /// The normalization.
    pub norm: Normalization,
    /// (value', gradient') per voxel, x fastest; (0, 0) for missing voxels.
    pub data: Vec<[f64; 2]>,
    /// Which voxels are valid (finite), x fastest; `None` when all are.
    pub valid: Option<Vec<bool>>,
}

/// Computes the features of docs/features.md in f64. `range` and `gmax` override the volume's own
/// normalization (a time series shares one over all steps).
///
/// # Errors
/// A constant volume or a bad range.
pub fn compute_features_f64(
    vol: &Volume,
    range: Option<(f64, f64)>,
    gmax: Option<f64>,
) -> Result<Features64, FeatureError> {
    let (lo, hi) = value_range(vol, range)?;
    let valid = vol.validity();
    let nz = vol.dims[2];
    let (vals, grad, m) = raw_layers_f64(vol, valid.as_deref(), 0, 0, nz, nz, lo, hi);
    let gmax = gmax.unwrap_or(m);
    let norm = Normalization {
        vmin: lo,
        vmax: hi,
        gmax,
        y_range: None,
    };
    let data = scale_features(&vals, &grad, &norm);
    Ok(Features64 {
        dims: vol.dims,
        norm,
        data,
        valid,
    })
}

/// (value', gradient') from value' and |∇value'|: both clamped to [0, 1] (only a user-given
/// range can put value' outside it).
pub fn scale_features(vals: &[f64], grad: &[f64], norm: &Normalization) -> Vec<[f64; 2]> {
    let s = norm.gradient_scale();
    vals.iter()
        .zip(grad)
        .map(|(&a, &g)| [a.clamp(0.0, 1.0), (g * s).min(1.0)])
        .collect()
}

/// value' and |∇value'| (f64, unclamped, unscaled) of the global layers `[z0, z1)` of a
/// volume with `nz` layers, from `slab`, which holds the global layers from `bz0` on and must
/// include layer z0 − 1 and z1 where they exist (the ghost layers of the gradient);
/// `valid` is the slab's validity mask. Also returns max |∇value'| over the valid voxels.
/// The whole volume is the slab with `bz0 = 0`; every voxel gets the same arithmetic either
/// way, so streamed and in-core features are bit-identical.
#[allow(clippy::too_many_arguments)]
pub fn raw_layers_f64(
    slab: &Volume,
    valid: Option<&[bool]>,
    bz0: usize,
    z0: usize,
    z1: usize,
    nz: usize,
    lo: f64,
    hi: f64,
) -> (Vec<f64>, Vec<f64>, f64) {
    let [nx, ny, _] = slab.dims;
    let h = unit_spacing(slab);
    let inv = 1.0 / (hi - lo);
    if valid.is_none() {
        return raw_layers_all_valid(slab, bz0, z0, z1, nz, lo, inv, h);
    }
    let ok = |idx: usize| valid.is_none_or(|m| m[idx]);
    // value' of voxel (i, j, k) (k global) when it exists and is valid.
    let v = |i: usize, j: usize, k: usize| {
        let idx = slab.index(i, j, k - bz0);
        ok(idx).then(|| (slab.value_f64(idx) - lo) * inv)
    };
    let n = (z1 - z0) * nx * ny;
    let mut grad = Vec::with_capacity(n);
    let mut vals = Vec::with_capacity(n);
    let mut m = 0.0f64;
    for k in z0..z1 {
        for j in 0..ny {
            for i in 0..nx {
                let Some(f0) = v(i, j, k) else {
                    grad.push(0.0);
                    vals.push(0.0);
                    continue;
                };
                let fx = deriv(
                    if i > 0 { v(i - 1, j, k) } else { None },
                    f0,
                    if i + 1 < nx { v(i + 1, j, k) } else { None },
                    h[0],
                );
                let fy = deriv(
                    if j > 0 { v(i, j - 1, k) } else { None },
                    f0,
                    if j + 1 < ny { v(i, j + 1, k) } else { None },
                    h[1],
                );
                let fz = deriv(
                    if k > 0 { v(i, j, k - 1) } else { None },
                    f0,
                    if k + 1 < nz { v(i, j, k + 1) } else { None },
                    h[2],
                );
                let g = (fx * fx + fy * fy + fz * fz).sqrt();
                m = m.max(g);
                grad.push(g);
                vals.push(f0);
            }
        }
    }
    (vals, grad, m)
}

/// [`raw_layers_f64`] of a slab whose voxels are all valid: value' of the layers once, then
/// row by row with the interior's central differences in a loop of their own (no per-voxel
/// validity or border tests there). The arithmetic of every voxel is [`deriv`]'s, in the same
/// order, so the features are bit-identical to the general path's.
#[allow(clippy::too_many_arguments)]
fn raw_layers_all_valid(
    slab: &Volume,
    bz0: usize,
    z0: usize,
    z1: usize,
    nz: usize,
    lo: f64,
    inv: f64,
    h: [f64; 3],
) -> (Vec<f64>, Vec<f64>, f64) {
    let [nx, ny, sz] = slab.dims;
    let layer = nx * ny;
    // value' of the layers [first, last) of the volume: [z0, z1) and their neighbours.
    let first = z0.saturating_sub(1).max(bz0);
    let last = (z1 + 1).min(bz0 + sz);
    let vp: Vec<f64> = ((first - bz0) * layer..(last - bz0) * layer)
        .map(|idx| (slab.value_f64(idx) - lo) * inv)
        .collect();
    let n = (z1 - z0) * layer;
    let mut grad = vec![0.0; n];
    let mut vals = vec![0.0; n];
    let mut m = 0.0f64;
    let h2 = [2.0 * h[0], 2.0 * h[1], 2.0 * h[2]];
    for k in z0..z1 {
        let base = (k - first) * layer;
        let (km, kp) = (k > 0, k + 1 < nz);
        for j in 0..ny {
            let row = base + j * nx;
            let (jm, jp) = (j > 0, j + 1 < ny);
            let out = (k - z0) * layer + j * nx;
            let dy = |idx: usize, f0: f64| match (jm, jp) {
                (true, true) => (vp[idx + nx] - vp[idx - nx]) / h2[1],
                (false, true) => (vp[idx + nx] - f0) / h[1],
                (true, false) => (f0 - vp[idx - nx]) / h[1],
                (false, false) => 0.0,
            };
            let dz = |idx: usize, f0: f64| match (km, kp) {
                (true, true) => (vp[idx + layer] - vp[idx - layer]) / h2[2],
                (false, true) => (vp[idx + layer] - f0) / h[2],
                (true, false) => (f0 - vp[idx - layer]) / h[2],
                (false, false) => 0.0,
            };
            let dx = |i: usize, idx: usize, f0: f64| {
                deriv(
                    (i > 0).then(|| vp[idx - 1]),
                    f0,
                    (i + 1 < nx).then(|| vp[idx + 1]),
                    h[0],
                )
            };
            let mut put = |i: usize, fx: f64, m: &mut f64| {
                let idx = row + i;
                let f0 = vp[idx];
                let (fy, fz) = (dy(idx, f0), dz(idx, f0));
                let g = (fx * fx + fy * fy + fz * fz).sqrt();
                *m = m.max(g);
                grad[out + i] = g;
                vals[out + i] = f0;
            };
            if nx < 3 {
                for i in 0..nx {
                    let fx = dx(i, row + i, vp[row + i]);
                    put(i, fx, &mut m);
                }
                continue;
            }
            put(0, dx(0, row, vp[row]), &mut m);
            for i in 1..nx - 1 {
                let idx = row + i;
                put(i, (vp[idx + 1] - vp[idx - 1]) / h2[0], &mut m);
            }
            put(nx - 1, dx(nx - 1, row + nx - 1, vp[row + nx - 1]), &mut m);
        }
    }
    (vals, grad, m)
}

impl Features64 {
    /// The histogram of these features (f64 reference of the GPU histogram).
    pub fn histogram(&self, bins: [usize; 2]) -> Histogram2D {
        let mut h = Histogram2D::new(bins);
        for (i, x) in self.data.iter().enumerate() {
            if self.is_valid(i) {
                h.add(*x, 1.0);
            }
        }
        h
    }
    /// The histogram of these features accumulated in the GPU kernel's exact fixed point
    /// ([`histogram::FixedHistogram`]): what the CPU path fits on, in core and streamed
    /// alike, so that both (and a distributed fit) see the same histogram bit for bit.
    pub fn fixed_histogram(&self, bins: [usize; 2]) -> Histogram2D {
        let mut h = histogram::FixedHistogram::new(bins);
        for (i, x) in self.data.iter().enumerate() {
            if self.is_valid(i) {
                h.add(*x);
            }
        }
        gpu::decode_histogram(&h.words(), bins)
    }
    /// True when voxel `i` is valid (finite in the volume).
    #[inline]
    pub fn is_valid(&self, i: usize) -> bool {
        self.valid.as_ref().is_none_or(|m| m[i])
    }
    /// Number of missing (masked) voxels.
    pub fn invalid_count(&self) -> usize {
        self.valid
            .as_ref()
            .map_or(0, |m| m.iter().filter(|&&ok| !ok).count())
    }
    /// The features of the valid voxels only, in voxel order: the points a fit and its
    /// log-likelihood use.
    pub fn valid_points(&self) -> Vec<[f64; 2]> {
        self.data
            .iter()
            .enumerate()
            .filter(|&(i, _)| self.is_valid(i))
            .map(|(_, x)| *x)
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::VoxelData;

    /// The all-valid fast path gives exactly the general path's features and maximum (the
    /// general path runs when a validity mask is given, here one with every voxel valid) for
    /// whole volumes and for slabs with and without ghost layers, thin volumes (1 and 2
    /// voxels along an axis: the borders' one-sided and zero differences) included.
    #[test]
    fn the_all_valid_path_is_bit_identical_to_the_general_one() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        for dims in [[7usize, 5, 6], [1, 4, 3], [2, 1, 5], [9, 2, 1]] {
            let n = dims[0] * dims[1] * dims[2];
            let data: Vec<f32> = (0..n)
                .map(|_| (next() % 10_000) as f32 * 0.37 - 900.0)
                .collect();
            let vol = Volume {
                dims,
                spacing: [1.0, 1.25, 0.8],
                data: VoxelData::F32(data),
                source: "test".into(),
            };
            let (lo, hi) = vol.value_range();
            let nz = dims[2];
            let all = vec![true; n];
            // (bz0, z0, z1): the whole volume, and an inner slab held with its ghosts.
            let mut cuts = vec![(0, 0, nz)];
            if nz >= 4 {
                cuts.push((1, 2, nz - 1));
            }
            for (bz0, z0, z1) in cuts {
                let bz1 = (z1 + 1).min(nz);
                let layer = dims[0] * dims[1];
                let slab = Volume {
                    dims: [dims[0], dims[1], bz1 - bz0],
                    spacing: vol.spacing,
                    data: match &vol.data {
                        VoxelData::F32(v) => VoxelData::F32(v[bz0 * layer..bz1 * layer].to_vec()),
                        _ => unreachable!(),
                    },
                    source: "test slab".into(),
                };
                let mask = &all[..slab.len()];
                let fast = raw_layers_f64(&slab, None, bz0, z0, z1, nz, lo, hi);
                let general = raw_layers_f64(&slab, Some(mask), bz0, z0, z1, nz, lo, hi);
                assert_eq!(fast.0, general.0, "values, {dims:?} {z0}..{z1}");
                assert_eq!(fast.1, general.1, "gradients, {dims:?} {z0}..{z1}");
                assert_eq!(fast.2.to_bits(), general.2.to_bits(), "maximum");
                assert!(fast.1.iter().any(|&g| g > 0.0) || n < 3);
            }
        }
    }
}
