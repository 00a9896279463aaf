//! Two-variable feature spaces (docs/features.md#two-variable-spaces): a voxel's features are
//! the normalized values of two scalar volumes on one grid, x' from the first and y' from the
//! second, instead of value' and the gradient magnitude of value'. The volumes come from two
//! co-registered files, two fields of one file, or quantities derived from a vector field
//! ([`super::flow`]); this module sees only the two scalar volumes.
//!
//! A voxel is valid when it is valid in both volumes; each axis is normalized over the valid
//! voxels, min–max, or [0, max] for magnitudes (quantities that are never negative and whose
//! zero means "nothing": gradient and vector magnitudes, vorticity). The features are formed
//! in f64 and, like value', rounded once to float32 where the GPU takes them.

use super::{check_range, FeatureError, Features64, Normalization};
use crate::volume::Volume;

/// How an axis maps its raw quantity to [0, 1].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AxisScale {
    /// (q − min) / (max − min).
    MinMax,
    /// q / max: the quantity's zero stays at 0 (magnitudes).
    Magnitude,
}

/// Relative difference up to which two spacings are the same (files store them in float32).
const SPACING_TOL: f64 = 1e-5;

/// Checks that `y` lies on the grid of `x`: same dims, same spacing.
///
/// # Errors
/// [`FeatureError::GridMismatch`] naming both sources and what differs.
pub fn check_same_grid(x: &Volume, y: &Volume) -> Result<(), FeatureError> {
    let what = if x.dims != y.dims {
        Some(format!("dims {:?} and {:?}", x.dims, y.dims))
    } else if x
        .spacing
        .iter()
        .zip(&y.spacing)
        .any(|(a, b)| (a - b).abs() > SPACING_TOL * a.abs().max(b.abs()))
    {
        Some(format!("spacing {:?} and {:?}", x.spacing, y.spacing))
    } else {
        None
    };
    match what {
        Some(what) => Err(FeatureError::GridMismatch {
            x: x.source.clone(),
            y: y.source.clone(),
            what,
        }),
        None => Ok(()),
    }
}

/// Which voxels are valid in both volumes (`None`: all of them).
pub fn joint_validity(x: &Volume, y: &Volume) -> Option<Vec<bool>> {
    match (x.validity(), y.validity()) {
        (None, None) => None,
        (Some(a), None) | (None, Some(a)) => Some(a),
        (Some(a), Some(b)) => Some(a.iter().zip(&b).map(|(&p, &q)| p && q).collect()),
    }
}

/// The normalization range of `vol` over the voxels valid in `valid` (`None`: all).
///
/// # Errors
/// No valid voxel; a constant axis (min–max) or an axis that is zero everywhere (magnitude).
pub fn axis_range(
    vol: &Volume,
    valid: Option<&[bool]>,
    scale: AxisScale,
) -> Result<(f64, f64), FeatureError> {
    let (lo, hi) = valid_min_max(vol, valid);
    finish_range(&vol.source, lo, hi, scale)
}

/// Minimum and maximum of `vol` over the voxels valid in `valid` (`None`: all);
/// (+∞, −∞) when none is.
pub fn valid_min_max(vol: &Volume, valid: Option<&[bool]>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..vol.len() {
        if valid.is_none_or(|m| m[i]) {
            let v = vol.value_f64(i);
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    (lo, hi)
}

/// The normalization range of an axis whose valid values span [lo, hi] (of the source
/// `file`, or of every step of a series): [`axis_range`]'s checks and the magnitude rule.
///
/// # Errors
/// No valid voxel; a constant axis; a negative magnitude.
pub fn finish_range(
    file: &str,
    mut lo: f64,
    hi: f64,
    scale: AxisScale,
) -> Result<(f64, f64), FeatureError> {
    if lo > hi {
        return Err(FeatureError::AllMissing {
            file: file.to_string(),
        });
    }
    if scale == AxisScale::Magnitude {
        if lo < 0.0 {
            return Err(FeatureError::BadRange {
                file: format!("{file} (a magnitude axis, but it holds {lo})"),
                lo,
                hi,
            });
        }
        lo = 0.0;
    }
    check_range(file, lo, hi)
}

/// The features of the two-variable space (x from `x`, y from `y`) in f64: x' and y' clamped
/// to [0, 1], (0, 0) for voxels missing in either volume. `xr` and `yr` override the ranges
/// (a model's feature space); otherwise they are those of [`axis_range`], with `y_scale`.
/// The normalization has `gmax = 0` and `y_range` set.
///
/// # Errors
/// Different grids; a constant axis; no valid voxel; a bad given range.
pub fn compute_pair_f64(
    x: &Volume,
    y: &Volume,
    xr: Option<(f64, f64)>,
    yr: Option<(f64, f64)>,
    y_scale: AxisScale,
) -> Result<Features64, FeatureError> {
    check_same_grid(x, y)?;
    let valid = joint_validity(x, y);
    let (xlo, xhi) = match xr {
        Some((a, b)) => check_range(&x.source, a, b)?,
        None => axis_range(x, valid.as_deref(), AxisScale::MinMax)?,
    };
    let (ylo, yhi) = match yr {
        Some((a, b)) => check_range(&y.source, a, b)?,
        None => axis_range(y, valid.as_deref(), y_scale)?,
    };
    let (ix, iy) = (1.0 / (xhi - xlo), 1.0 / (yhi - ylo));
    let data = (0..x.len())
        .map(|i| {
            if valid.as_ref().is_none_or(|m| m[i]) {
                [
                    ((x.value_f64(i) - xlo) * ix).clamp(0.0, 1.0),
                    ((y.value_f64(i) - ylo) * iy).clamp(0.0, 1.0),
                ]
            } else {
                [0.0, 0.0]
            }
        })
        .collect();
    Ok(Features64 {
        dims: x.dims,
        norm: Normalization {
            vmin: xlo,
            vmax: xhi,
            gmax: 0.0,
            y_range: Some((ylo, yhi)),
        },
        data,
        valid,
    })
}

/// The texels of a feature image of pair features (`render::lod::pack_texels` input):
/// (x', y', 1) for a valid voxel and (0, 0, 0) for a missing one, premultiplied by validity
/// as the ray caster's masked mode expects.
pub fn texels(f: &Features64) -> Vec<[f32; 3]> {
    f.data
        .iter()
        .enumerate()
        .map(|(i, p)| {
            if f.is_valid(i) {
                [p[0] as f32, p[1] as f32, 1.0]
            } else {
                [0.0; 3]
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::VoxelData;

    fn vol(dims: [usize; 3], spacing: [f64; 3], data: Vec<f32>, name: &str) -> Volume {
        Volume {
            dims,
            spacing,
            data: VoxelData::F32(data),
            source: name.into(),
        }
    }

    #[test]
    fn features_are_the_two_normalized_values() {
        let a = vol([4, 1, 1], [1.0; 3], vec![2.0, 4.0, 6.0, 10.0], "a");
        let b = vol([4, 1, 1], [1.0; 3], vec![-1.0, 0.0, 1.0, 3.0], "b");
        let f = compute_pair_f64(&a, &b, None, None, AxisScale::MinMax).expect("pair");
        assert_eq!(f.norm.vmin, 2.0);
        assert_eq!(f.norm.vmax, 10.0);
        assert_eq!(f.norm.y_range, Some((-1.0, 3.0)));
        assert_eq!(f.norm.gmax, 0.0);
        let want = [[0.0, 0.0], [0.25, 0.25], [0.5, 0.5], [1.0, 1.0]];
        assert_eq!(f.data, want);
        // Given ranges override and clamp.
        let g = compute_pair_f64(
            &a,
            &b,
            Some((4.0, 6.0)),
            Some((0.0, 2.0)),
            AxisScale::MinMax,
        )
        .expect("pair");
        assert_eq!(g.data, [[0.0, 0.0], [0.0, 0.0], [1.0, 0.5], [1.0, 1.0]]);
    }

    #[test]
    fn magnitude_axes_keep_zero() {
        let a = vol([3, 1, 1], [1.0; 3], vec![0.0, 1.0, 2.0], "a");
        let b = vol([3, 1, 1], [1.0; 3], vec![1.0, 2.0, 4.0], "b");
        let f = compute_pair_f64(&a, &b, None, None, AxisScale::Magnitude).expect("pair");
        assert_eq!(f.norm.y_range, Some((0.0, 4.0)));
        assert_eq!(f.data[0], [0.0, 0.25]);
        let neg = vol([3, 1, 1], [1.0; 3], vec![-1.0, 2.0, 4.0], "neg");
        let e = compute_pair_f64(&a, &neg, None, None, AxisScale::Magnitude)
            .expect_err("negative magnitude")
            .to_string();
        assert!(e.contains("neg") && e.contains("magnitude"), "{e}");
    }

    #[test]
    fn missing_voxels_of_either_volume_are_left_out() {
        let a = vol([4, 1, 1], [1.0; 3], vec![0.0, f32::NAN, 2.0, 100.0], "a");
        let b = vol([4, 1, 1], [1.0; 3], vec![0.0, 5.0, 1.0, f32::INFINITY], "b");
        let f = compute_pair_f64(&a, &b, None, None, AxisScale::MinMax).expect("pair");
        assert_eq!(f.valid, Some(vec![true, false, true, false]));
        // Ranges over the jointly valid voxels only: 100 and 5 take no part.
        assert_eq!((f.norm.vmin, f.norm.vmax), (0.0, 2.0));
        assert_eq!(f.norm.y_range, Some((0.0, 1.0)));
        assert_eq!(f.data, [[0.0, 0.0], [0.0, 0.0], [1.0, 1.0], [0.0, 0.0]]);
        assert_eq!(texels(&f)[1], [0.0; 3]);
        assert_eq!(texels(&f)[2], [1.0, 1.0, 1.0]);
    }

    #[test]
    fn grids_must_match_and_axes_must_vary() {
        let a = vol([2, 2, 1], [1.0; 3], vec![0.0, 1.0, 2.0, 3.0], "A.nii");
        let b = vol([4, 1, 1], [1.0; 3], vec![0.0, 1.0, 2.0, 3.0], "B.nii");
        let e = compute_pair_f64(&a, &b, None, None, AxisScale::MinMax)
            .expect_err("dims")
            .to_string();
        assert!(
            e.contains("A.nii") && e.contains("B.nii") && e.contains("dims"),
            "{e}"
        );
        let c = vol(
            [2, 2, 1],
            [1.0, 1.0, 2.0],
            vec![0.0, 1.0, 2.0, 3.0],
            "C.nii",
        );
        let e = compute_pair_f64(&a, &c, None, None, AxisScale::MinMax)
            .expect_err("spacing")
            .to_string();
        assert!(
            e.contains("A.nii") && e.contains("C.nii") && e.contains("spacing"),
            "{e}"
        );
        let k = vol([2, 2, 1], [1.0; 3], vec![7.0; 4], "K.nii");
        let e = compute_pair_f64(&a, &k, None, None, AxisScale::MinMax)
            .expect_err("constant")
            .to_string();
        assert!(e.contains("K.nii") && e.contains("constant"), "{e}");
    }
}
