//! NIfTI-1 reader (`.nii`, `.nii.gz`, `.hdr`/`.img` pairs), after the NIfTI-1 header
//! definition (`nifti1.h`, <https://nifti.nimh.nih.gov/nifti-1>).
//!
//! - Byte order: found from `sizeof_hdr` (348 in little or big endian).
//! - Compression: a file starting with the gzip magic is decompressed, whatever its name.
//! - `datatype` codes 2 (uint8), 256 (int8), 512 (uint16), 4 (int16), 768 (uint32),
//!   8 (int32), 16 (float32), 64 (float64); others are refused with their name.
//! - Spacing: |pixdim[1..3]| (an axis of size 1 with pixdim 0 gets spacing 1).
//! - `vox_offset`: where the voxels start; below 352 in a single file it is taken as 352
//!   (what nifti_clib does for headers written with 0).
//! - `dim[0]` ≥ 4: `dim[4]` is the number of time steps; `dim[5..7]` must be 1.
//! - Scaling: when `scl_slope` is finite, non-zero and (slope, inter) ≠ (1, 0), voxels are
//!   converted to value = slope · stored + inter (non-finite `scl_inter` counts as 0, as in
//!   nibabel). The result is **F32 for 8/16-bit and float32 data, F64 for 32-bit integer
//!   and float64 data**; [`super::VolumeHeader::voxel_type`] tells which before loading.
//!
//! Orientation (qform/sform) is not applied: voxels stay in file order, x fastest.

use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use flate2::read::MultiGzDecoder;

use super::header::{
    check_spacing, checked_bytes, DataSource, Encoding, Endian, FileFormat, OpenOptions,
    VolumeHeader,
};
use super::{Result, VolumeError, VoxelType};

/// Size of the NIfTI-1 header.
const HDR: usize = 348;

/// Reads the first `HDR` bytes (decompressing when gzip). Returns them and whether gzip.
fn read_header_bytes(path: &Path) -> Result<(Vec<u8>, bool)> {
    let name = path.display().to_string();
    let mut f = File::open(path).map_err(|e| VolumeError::io(name.clone(), e))?;
    let mut magic = [0u8; 2];
    let n = read_up_to(&mut f, &mut magic).map_err(|e| VolumeError::io(name.clone(), e))?;
    let gz = n == 2 && magic == [0x1f, 0x8b];
    let f = File::open(path).map_err(|e| VolumeError::io(name.clone(), e))?;
    let mut r: Box<dyn Read> = if gz {
        Box::new(MultiGzDecoder::new(f))
    } else {
        Box::new(f)
    };
    let mut buf = vec![0u8; HDR];
    let got = read_up_to(&mut r, &mut buf).map_err(|e| {
        VolumeError::format(
            name.clone(),
            format!("cannot decompress the header ({e}); the gzip stream is damaged"),
        )
    })?;
    if got < HDR {
        return Err(VolumeError::format(
            name,
            format!("the file has {got} header bytes, a NIfTI-1 header needs {HDR}; the file is truncated or not NIfTI"),
        ));
    }
    Ok((buf, gz))
}

fn read_up_to(r: &mut dyn Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match r.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(filled)
}

/// True when `bytes` begin like a NIfTI-1 header (for format sniffing).
pub(crate) fn looks_like_nifti(bytes: &[u8]) -> bool {
    bytes.len() >= 4 && (bytes[..4] == 348i32.to_le_bytes() || bytes[..4] == 348i32.to_be_bytes())
}

/// Datatype code → voxel type, or the name of an unsupported type.
fn datatype(code: i16) -> std::result::Result<VoxelType, &'static str> {
    Ok(match code {
        2 => VoxelType::U8,
        256 => VoxelType::I8,
        512 => VoxelType::U16,
        4 => VoxelType::I16,
        768 => VoxelType::U32,
        8 => VoxelType::I32,
        16 => VoxelType::F32,
        64 => VoxelType::F64,
        1 => return Err("binary (1 bit)"),
        32 => return Err("complex64"),
        128 => return Err("RGB24"),
        1024 => return Err("int64"),
        1280 => return Err("uint64"),
        1536 => return Err("float128"),
        1792 => return Err("complex128"),
        2048 => return Err("complex256"),
        2304 => return Err("RGBA32"),
        _ => return Err("unknown"),
    })
}

/// Reads the header of a NIfTI-1 file.
pub(crate) fn probe(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    let name = path.display().to_string();
    let err = |what: String| VolumeError::format(name.clone(), what);
    let (h, gz) = read_header_bytes(path)?;
    let endian = if h[..4] == 348i32.to_le_bytes() {
        Endian::Little
    } else if h[..4] == 348i32.to_be_bytes() {
        Endian::Big
    } else if h[..4] == 540i32.to_le_bytes() || h[..4] == 540i32.to_be_bytes() {
        return Err(err(
            "field `sizeof_hdr`: 540 means NIfTI-2, which is not supported; save as NIfTI-1".into(),
        ));
    } else {
        return Err(err(format!(
            "field `sizeof_hdr`: {:?} is neither 348 little- nor big-endian; this is not a NIfTI-1 file",
            &h[..4]
        )));
    };
    let i16_at = |o: usize| {
        let b = [h[o], h[o + 1]];
        if endian == Endian::Little {
            i16::from_le_bytes(b)
        } else {
            i16::from_be_bytes(b)
        }
    };
    let f32_at = |o: usize| {
        let b = [h[o], h[o + 1], h[o + 2], h[o + 3]];
        if endian == Endian::Little {
            f32::from_le_bytes(b)
        } else {
            f32::from_be_bytes(b)
        }
    };
    let magic = &h[344..348];
    let pair = match magic {
        b"n+1\0" => false,
        b"ni1\0" => true,
        _ => {
            return Err(err(format!(
                "field `magic`: {:?} is neither \"n+1\" nor \"ni1\"; Analyze 7.5 and damaged headers are not supported",
                String::from_utf8_lossy(magic)
            )))
        }
    };
    let dim: Vec<i16> = (0..8).map(|i| i16_at(40 + 2 * i)).collect();
    let nd = dim[0];
    if !(1..=7).contains(&nd) {
        return Err(err(format!(
            "field `dim[0]`: {nd} is not a dimension count in 1..7; the header is damaged"
        )));
    }
    let nd = nd as usize;
    let mut sizes = [1usize; 7];
    for i in 1..=nd {
        if dim[i] < 1 {
            return Err(err(format!(
                "field `dim[{i}]`: {}; every used axis needs at least 1 voxel (dim = {:?})",
                dim[i],
                &dim[..=nd]
            )));
        }
        sizes[i - 1] = dim[i] as usize;
    }
    if let Some(i) = (4..7).find(|&i| sizes[i] > 1) {
        return Err(err(format!(
            "field `dim[{}]`: {} components per voxel; voxmix reads scalar volumes and series (dim[5..7] = 1)",
            i + 1,
            sizes[i]
        )));
    }
    let code = i16_at(70);
    let stored_type = datatype(code).map_err(|n| {
        err(format!(
            "field `datatype`: code {code} ({n}) is not supported; use uint8, int8, uint16, int16, uint32, int32, float32 or float64"
        ))
    })?;
    checked_bytes(path, "dim", &sizes[..4], stored_type.size())?;

    let pix = [f32_at(80) as f64, f32_at(84) as f64, f32_at(88) as f64];
    let mut sp = [pix[0].abs(), pix[1].abs(), pix[2].abs()];
    for a in 0..3 {
        // A flat axis (a 2D image) often leaves pixdim 0: its spacing cannot matter much.
        if sizes[a] == 1 && !(sp[a].is_finite() && sp[a] > 0.0) {
            sp[a] = 1.0;
        }
    }
    let spacing = match opts.spacing {
        Some(s) => check_spacing(path, "spacing (options)", s)?,
        None => check_spacing(path, "pixdim[1..3]", sp)?,
    };

    let vox_offset = f32_at(108) as f64;
    if !(vox_offset.is_finite()
        && vox_offset >= 0.0
        && vox_offset.fract() == 0.0
        && vox_offset < 1e15)
    {
        return Err(err(format!(
            "field `vox_offset`: {vox_offset} is not a non-negative whole byte offset; the header is damaged"
        )));
    }
    let mut vox_offset = vox_offset as u64;
    if !pair && vox_offset < 352 {
        vox_offset = 352;
    }
    let slope = f32_at(112) as f64;
    let inter = f32_at(116) as f64;
    let inter = if inter.is_finite() { inter } else { 0.0 };
    let scaling = if slope.is_finite() && slope != 0.0 && !(slope == 1.0 && inter == 0.0) {
        Some((slope, inter))
    } else {
        None
    };
    let voxel_type = match (scaling, stored_type) {
        (None, t) => t,
        (
            Some(_),
            VoxelType::U8 | VoxelType::I8 | VoxelType::U16 | VoxelType::I16 | VoxelType::F32,
        ) => VoxelType::F32,
        (Some(_), _) => VoxelType::F64,
    };

    let (encoding, source) = if pair {
        let img = image_of(path).ok_or_else(|| {
            err(
                "header says the voxels are in a separate .img file, but none was found next to it"
                    .into(),
            )
        })?;
        let img_gz = img
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("gz"));
        let mut s = DataSource::at(&img, if img_gz { 0 } else { vox_offset });
        if img_gz {
            s.skip = vox_offset;
        }
        s.exact = true;
        (
            if img_gz {
                Encoding::Gzip
            } else {
                Encoding::Raw
            },
            s,
        )
    } else if gz {
        let mut s = DataSource::at(path, 0);
        s.skip = vox_offset;
        (Encoding::Gzip, s)
    } else {
        (Encoding::Raw, DataSource::at(path, vox_offset))
    };
    Ok(VolumeHeader {
        path: path.to_path_buf(),
        format: FileFormat::Nifti,
        dims: [sizes[0], sizes[1], sizes[2]],
        steps: sizes[3],
        spacing,
        stored_type,
        voxel_type,
        endian,
        encoding,
        sources: vec![source],
        scaling,
        field: None,
    })
}

/// The `.img` (or `.img.gz`) beside a `.hdr`.
fn image_of(hdr: &Path) -> Option<PathBuf> {
    let name = hdr.file_name()?.to_str()?;
    let lower = name.to_ascii_lowercase();
    let stem = if lower.ends_with(".hdr.gz") {
        &name[..name.len() - 7]
    } else if lower.ends_with(".hdr") {
        &name[..name.len() - 4]
    } else {
        name.rsplit_once('.').map_or(name, |(s, _)| s)
    };
    ["img", "IMG", "img.gz"]
        .iter()
        .map(|e| hdr.with_file_name(format!("{stem}.{e}")))
        .find(|p| p.is_file())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn datatype_codes() {
        assert_eq!(datatype(2), Ok(VoxelType::U8));
        assert_eq!(datatype(512), Ok(VoxelType::U16));
        assert_eq!(datatype(64), Ok(VoxelType::F64));
        assert_eq!(datatype(1024), Err("int64"));
        assert_eq!(datatype(7), Err("unknown"));
    }

    #[test]
    fn sniff() {
        assert!(looks_like_nifti(&348i32.to_le_bytes()));
        assert!(looks_like_nifti(&348i32.to_be_bytes()));
        assert!(!looks_like_nifti(b"NRRD0004"));
        assert!(!looks_like_nifti(b"ab"));
    }
}
