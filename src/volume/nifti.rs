//! NIfTI-1 and NIfTI-2 reader (`.nii`, `.nii.gz`, `.hdr`/`.img` pairs), after the header
//! definitions `nifti1.h` (<https://nifti.nimh.nih.gov/nifti-1>) and `nifti2.h`
//! (<https://nifti.nimh.nih.gov/nifti-2>). Both versions are decoded into one
//! [`RawHeader`] and handled alike from there.
//!
//! - Version and byte order: found from `sizeof_hdr` (348 = NIfTI-1, 540 = NIfTI-2, in
//!   little or big endian); the magic must match (`n+1`/`ni1`, `n+2`/`ni2` + `\r\n\x1a\n`).
//! - Compression: a file starting with the gzip magic is decompressed, whatever its name.
//! - `datatype` codes 2 (uint8), 256 (int8), 512 (uint16), 4 (int16), 768 (uint32),
//!   8 (int32), 16 (float32), 64 (float64); others are refused with their name.
//! - Spacing: |pixdim[1..3]| (an axis of size 1 with pixdim 0 gets spacing 1).
//! - `vox_offset`: where the voxels start; below 352 (NIfTI-2: 544) in a single file it is
//!   taken as that minimum (what nifti_clib does for headers written with 0).
//! - `dim[0]` ≥ 4: `dim[4]` is the number of time steps, `pixdim[4]` their spacing (in
//!   the time unit of `xyzt_units`); `dim[5..7]` must be 1.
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
    TimeSpacing, VolumeHeader,
};
use super::{Result, VolumeError, VoxelType};

/// Size of the NIfTI-1 header.
const HDR1: usize = 348;
/// Size of the NIfTI-2 header.
const HDR2: usize = 540;

/// Reads the first bytes of the header (up to the NIfTI-2 size, decompressing when gzip).
/// Returns them and whether the file is gzip.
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
    let mut buf = vec![0u8; HDR2];
    let got = read_up_to(&mut r, &mut buf).map_err(|e| {
        VolumeError::format(
            name.clone(),
            format!("cannot decompress the header ({e}); the gzip stream is damaged"),
        )
    })?;
    buf.truncate(got);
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

/// True when `bytes` begin like a NIfTI-1 or NIfTI-2 header (for format sniffing).
pub(crate) fn looks_like_nifti(bytes: &[u8]) -> bool {
    bytes.len() >= 4
        && [348i32, 540]
            .iter()
            .any(|s| bytes[..4] == s.to_le_bytes() || bytes[..4] == s.to_be_bytes())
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

/// The fields voxmix uses, in the same form for both header versions.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct RawHeader {
    /// 1 or 2.
    pub version: u8,
    pub endian: Endian,
    /// Voxels in a separate `.img` file (magic `ni1` / `ni2`).
    pub pair: bool,
    pub dim: [i64; 8],
    pub datatype: i16,
    pub pixdim: [f64; 8],
    pub vox_offset: f64,
    pub scl_slope: f64,
    pub scl_inter: f64,
    pub xyzt_units: u8,
}

/// Decodes the binary header `h` (348 or more bytes for NIfTI-1, 540 for NIfTI-2).
/// `Err` carries the message (field and what to do) without the file name.
pub(crate) fn parse_header(h: &[u8]) -> std::result::Result<RawHeader, String> {
    if h.len() < 4 {
        return Err(format!(
            "the file has {} header bytes, a NIfTI header needs {HDR1} (NIfTI-1) or {HDR2} (NIfTI-2); \
             the file is truncated or not NIfTI",
            h.len()
        ));
    }
    let size_le = i32::from_le_bytes([h[0], h[1], h[2], h[3]]);
    let size_be = i32::from_be_bytes([h[0], h[1], h[2], h[3]]);
    let (version, endian, need) = match (size_le, size_be) {
        (348, _) => (1, Endian::Little, HDR1),
        (_, 348) => (1, Endian::Big, HDR1),
        (540, _) => (2, Endian::Little, HDR2),
        (_, 540) => (2, Endian::Big, HDR2),
        _ => {
            return Err(format!(
                "field `sizeof_hdr`: {:?} is neither 348 (NIfTI-1) nor 540 (NIfTI-2), little- or \
                 big-endian; this is not a NIfTI file",
                &h[..4]
            ))
        }
    };
    if h.len() < need {
        return Err(format!(
            "the file has {} header bytes, a NIfTI-{version} header needs {need}; the file is truncated",
            h.len()
        ));
    }
    let le = endian == Endian::Little;
    let arr = |o: usize, n: usize| -> Vec<u8> {
        let mut b = h[o..o + n].to_vec();
        if !le {
            b.reverse();
        }
        b
    };
    let i16_at = |o: usize| {
        let b = arr(o, 2);
        i16::from_le_bytes([b[0], b[1]])
    };
    let i64_at = |o: usize| {
        let b = arr(o, 8);
        i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])
    };
    let f32_at = |o: usize| {
        let b = arr(o, 4);
        f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64
    };
    let f64_at = |o: usize| {
        let b = arr(o, 8);
        f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]])
    };
    let magic_err = |m: &[u8], want: &str| {
        format!(
            "field `magic`: {:?} is not a NIfTI-{version} magic ({want}); Analyze 7.5 and damaged headers are not supported",
            String::from_utf8_lossy(m)
        )
    };
    let mut dim = [0i64; 8];
    let mut pixdim = [0f64; 8];
    if version == 1 {
        let pair = match &h[344..348] {
            b"n+1\0" => false,
            b"ni1\0" => true,
            m => return Err(magic_err(m, "\"n+1\" or \"ni1\"")),
        };
        for i in 0..8 {
            dim[i] = i16_at(40 + 2 * i) as i64;
            pixdim[i] = f32_at(76 + 4 * i);
        }
        Ok(RawHeader {
            version,
            endian,
            pair,
            dim,
            datatype: i16_at(70),
            pixdim,
            vox_offset: f32_at(108),
            scl_slope: f32_at(112),
            scl_inter: f32_at(116),
            xyzt_units: h[123],
        })
    } else {
        let pair = match &h[4..12] {
            b"n+2\0\r\n\x1a\n" => false,
            b"ni2\0\r\n\x1a\n" => true,
            m => {
                return Err(magic_err(
                    m,
                    "\"n+2\" or \"ni2\" followed by \\0\\r\\n\\x1a\\n",
                ))
            }
        };
        for i in 0..8 {
            dim[i] = i64_at(16 + 8 * i);
            pixdim[i] = f64_at(104 + 8 * i);
        }
        Ok(RawHeader {
            version,
            endian,
            pair,
            dim,
            datatype: i16_at(12),
            pixdim,
            vox_offset: i64_at(168) as f64,
            scl_slope: f64_at(176),
            scl_inter: f64_at(184),
            // A 32-bit field in NIfTI-2; its low byte holds the codes.
            xyzt_units: arr(500, 4)[0],
        })
    }
}

/// Seconds per unit of the NIfTI `xyzt_units` time code (bits 3–5); `None` when unknown.
fn time_unit_seconds(units: u8) -> Option<f64> {
    match units & 0x38 {
        8 => Some(1.0),
        16 => Some(1e-3),
        24 => Some(1e-6),
        _ => None,
    }
}

/// Reads the header of a NIfTI-1 or NIfTI-2 file.
pub(crate) fn probe(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    probe_as(path, opts, false)
}

/// The header of a NIfTI 3-vector field (docs/formats.md#vector-fields): `dim[5]` = 3 with
/// `dim[4]` = 1 (the standard vector layout, intent code 1007) or `dim[4]` = 3 with `dim[5]`
/// = 1; either way the components are three consecutive volumes, read as three steps.
pub(crate) fn probe_vectors(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    probe_as(path, opts, true)
}

fn probe_as(path: &Path, opts: &OpenOptions, vectors: bool) -> Result<VolumeHeader> {
    let name = path.display().to_string();
    let err = |what: String| VolumeError::format(name.clone(), what);
    let (bytes, gz) = read_header_bytes(path)?;
    let rh = parse_header(&bytes).map_err(&err)?;
    let (endian, pair) = (rh.endian, rh.pair);
    let dim = rh.dim;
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
        sizes[i - 1] = usize::try_from(dim[i]).map_err(|_| {
            err(format!(
                "field `dim[{i}]`: {} voxels are more than this machine can address",
                dim[i]
            ))
        })?;
    }
    if vectors {
        let planar = matches!(
            (sizes[3], sizes[4], sizes[5..].iter().all(|&n| n == 1)),
            (1, 3, true) | (3, 1, true)
        );
        if !planar {
            return Err(err(format!(
                "field `dim`: {:?} is not a 3-vector field; a vector field in NIfTI has dim[5] = 3 (intent vector) or dim[4] = 3, the rest 1",
                &dim[..=nd]
            )));
        }
        sizes[3] = 3;
        sizes[4] = 1;
    }
    if let Some(i) = (4..7).find(|&i| sizes[i] > 1) {
        return Err(err(format!(
            "field `dim[{}]`: {} components per voxel; voxmix reads scalar volumes and series (dim[5..7] = 1), and 3-vector fields through the flow quantities (--x magnitude, vorticity, q-criterion, lambda2)",
            i + 1,
            sizes[i]
        )));
    }
    let code = rh.datatype;
    let stored_type = datatype(code).map_err(|n| {
        err(format!(
            "field `datatype`: code {code} ({n}) is not supported; use uint8, int8, uint16, int16, uint32, int32, float32 or float64"
        ))
    })?;
    checked_bytes(path, "dim", &sizes[..4], stored_type.size())?;

    let pix = [rh.pixdim[1], rh.pixdim[2], rh.pixdim[3]];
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
    let time_spacing = if sizes[3] > 1 && !vectors {
        let dt = rh.pixdim[4].abs();
        (dt.is_finite() && dt > 0.0).then(|| TimeSpacing {
            value: dt,
            seconds: time_unit_seconds(rh.xyzt_units).map(|u| u * dt),
        })
    } else {
        None
    };

    let min_offset = if rh.version == 1 { 352 } else { 544 };
    let vox_offset = rh.vox_offset;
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
    if !pair && vox_offset < min_offset {
        vox_offset = min_offset;
    }
    let slope = rh.scl_slope;
    let inter = if rh.scl_inter.is_finite() {
        rh.scl_inter
    } else {
        0.0
    };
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
                "header says the voxels are in a separate .img file, but none was found next to it; \
                 put the .img (or .img.gz) beside the .hdr with the same name"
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
        format: if rh.version == 1 {
            FileFormat::Nifti
        } else {
            FileFormat::Nifti2
        },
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
        time_spacing,
        detail: None,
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
