//! Mask volumes (`--mask FILE`): a volume on the same grid whose zero voxels mark what to
//! leave out. Masked-out voxels become NaN, so everything downstream treats them exactly like
//! the NaN voxels of [`super::InvalidPolicy::Mask`].

use std::path::Path;

use super::header::{InvalidPolicy, OpenOptions};
use super::{Result, Volume, VolumeError, VoxelData};

/// Opens the mask file `path` with the raw layout and memory cap of `opts` (no field, series
/// or nested mask). NaN mask voxels count as outside.
///
/// # Errors
/// Reader errors naming the mask file.
pub fn open_mask(path: &Path, opts: &OpenOptions) -> Result<Volume> {
    let o = OpenOptions {
        raw: opts.raw.clone(),
        spacing: opts.spacing,
        max_bytes: opts.max_bytes,
        field: None,
        series_uid: None,
        invalid: InvalidPolicy::Mask,
        mask: None,
    };
    super::open(path, &o)
}

/// Opens the mask `path` and applies it to `vol` ([`apply_mask`]).
///
/// # Errors
/// Reader errors, or a mask on another grid.
pub fn apply_mask_file(vol: &mut Volume, path: &Path, opts: &OpenOptions) -> Result<usize> {
    let mask = open_mask(path, opts)?;
    apply_mask(vol, &mask)
}

/// True when mask voxel `i` is inside (non-zero and not NaN).
#[inline]
pub fn mask_inside(mask: &Volume, i: usize) -> bool {
    let m = mask.value_f64(i);
    m != 0.0 && !m.is_nan()
}

/// Makes every voxel of `vol` that lies outside `mask` missing (NaN), converting `vol` to a
/// float type that holds its values exactly (F32 for types up to 16 bits, F64 for 32-bit
/// integers); returns how many voxels the mask newly made missing.
///
/// # Errors
/// [`VolumeError::Format`] naming both files when the dims or spacing differ (relative
/// 1e-6).
pub fn apply_mask(vol: &mut Volume, mask: &Volume) -> Result<usize> {
    let same_spacing = vol
        .spacing
        .iter()
        .zip(mask.spacing)
        .all(|(a, b)| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()));
    if vol.dims != mask.dims || !same_spacing {
        return Err(VolumeError::format(
            mask.source.clone(),
            format!(
                "the mask is {}×{}×{} with spacing {:?}, but {} is {}×{}×{} with spacing {:?}; \
                 a mask needs the volume's grid (resample it, or fix the spacing with --spacing)",
                mask.dims[0],
                mask.dims[1],
                mask.dims[2],
                mask.spacing,
                vol.source,
                vol.dims[0],
                vol.dims[1],
                vol.dims[2],
                vol.spacing
            ),
        ));
    }
    let n = vol.len();
    let before = vol.invalid_count();
    let data = std::mem::replace(&mut vol.data, VoxelData::U8(Vec::new()));
    vol.data = match data {
        VoxelData::F64(mut v) => {
            blank(&mut v, mask, f64::NAN);
            VoxelData::F64(v)
        }
        VoxelData::U32(_) | VoxelData::I32(_) => {
            let mut v: Vec<f64> = (0..n).map(|i| data.get_f64(i)).collect();
            blank(&mut v, mask, f64::NAN);
            VoxelData::F64(v)
        }
        VoxelData::F32(mut v) => {
            blank(&mut v, mask, f32::NAN);
            VoxelData::F32(v)
        }
        other => {
            let mut v: Vec<f32> = (0..n).map(|i| other.get_f64(i) as f32).collect();
            blank(&mut v, mask, f32::NAN);
            VoxelData::F32(v)
        }
    };
    Ok(vol.invalid_count() - before)
}

fn blank<T: Copy>(v: &mut [T], mask: &Volume, nan: T) {
    for (i, x) in v.iter_mut().enumerate() {
        if !mask_inside(mask, i) {
            *x = nan;
        }
    }
}
