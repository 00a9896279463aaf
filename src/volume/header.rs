//! What a reader learns from a header before touching the voxels: [`VolumeHeader`], and the
//! options that steer reading ([`OpenOptions`], [`RawSpec`]).
//!
//! A header is format-neutral: every format's parser turns its text or binary header into a
//! [`VolumeHeader`] whose [`DataSource`]s say where the voxel bytes are and how they are
//! encoded; one loader (`load.rs`) then reads any of them the same way.

use std::path::{Path, PathBuf};

use super::{Result, VolumeError, VoxelType};

/// Byte order of multi-byte voxels in a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Endian {
    Little,
    Big,
}

impl Endian {
    /// `"little"` or `"big"`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Little => "little",
            Self::Big => "big",
        }
    }
}

/// How the voxel bytes are stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// Plain binary.
    Raw,
    /// A gzip stream (concatenated members allowed).
    Gzip,
    /// A zlib stream (MetaImage `CompressedData = True`).
    Zlib,
    /// Whitespace-separated decimal text.
    Ascii,
    /// A bzip2 stream (concatenated streams allowed; NRRD `encoding: bzip2`).
    Bzip2,
    /// DICOM pixel data, decoded per the file's transfer syntax (see [`super::dicom`]).
    Dicom,
    /// Zarr chunks, decoded per the array's codecs (see [`super::zarr`]).
    Zarr,
}

impl Encoding {
    /// Lowercase name (`raw`, `gzip`, `zlib`, `ascii`, `bzip2`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Raw => "raw",
            Self::Gzip => "gzip",
            Self::Zlib => "zlib",
            Self::Ascii => "ascii",
            Self::Bzip2 => "bzip2",
            Self::Dicom => "dicom",
            Self::Zarr => "zarr chunks",
        }
    }
    /// True for streams whose size on disk says nothing about the decoded size.
    pub fn is_compressed(self) -> bool {
        matches!(self, Self::Gzip | Self::Zlib | Self::Bzip2)
    }
}

/// The file formats voxmix reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FileFormat {
    /// Headerless raw (`.raw`, `.raw.gz`, anything else given a [`RawSpec`]).
    Raw,
    /// NRRD, attached (`.nrrd`) or detached (`.nhdr`) header.
    Nrrd,
    /// NIfTI-1 (`.nii`, `.nii.gz`, `.hdr`/`.img` pair).
    Nifti,
    /// NIfTI-2 (the same file names; 64-bit dims, detected from the header).
    Nifti2,
    /// MetaImage (`.mhd` with a data file, `.mha` with LOCAL data).
    MetaImage,
    /// Legacy VTK structured points (`.vtk`).
    Vtk,
    /// DICOM: a folder of single-frame slices, or one multi-frame object.
    Dicom,
    /// Zarr v3/v2 store, OME-Zarr multiscale image or one of its levels (a folder).
    Zarr,
}

impl FileFormat {
    /// Human name for messages and `voxmix info`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Raw => "raw",
            Self::Nrrd => "NRRD",
            Self::Nifti => "NIfTI-1",
            Self::Nifti2 => "NIfTI-2",
            Self::MetaImage => "MetaImage",
            Self::Vtk => "legacy VTK",
            Self::Dicom => "DICOM",
            Self::Zarr => "Zarr",
        }
    }
}

/// One stretch of voxel bytes in one file. Several sources (NRRD/MetaImage multi-file
/// data) are read one after the other; each must deliver an equal share of the data.
#[derive(Clone, Debug, PartialEq)]
pub struct DataSource {
    /// The file holding the bytes.
    pub path: PathBuf,
    /// Bytes of the file before the stream starts (attached header length, NIfTI vox_offset
    /// of an uncompressed file, raw `header_bytes`).
    pub offset: u64,
    /// Lines to skip after `offset` before the stream starts (NRRD `line skip`).
    pub line_skip: u64,
    /// Bytes to skip at the start of the stream; for compressed streams they are skipped
    /// after decompression (NRRD `byte skip`, the vox_offset inside a `.nii.gz`).
    pub skip: u64,
    /// The data are the last bytes of the file (NRRD `byte skip: -1`, MetaImage
    /// `HeaderSize = -1`); only for raw encoding.
    pub from_end: bool,
    /// Bytes left over after the data are an error (headerless and detached data files,
    /// where they mean wrong dims), not ignored (attached data followed by other content).
    pub exact: bool,
}

impl DataSource {
    /// A source starting at `offset` of `path`, nothing skipped, trailing bytes ignored.
    pub fn at(path: impl Into<PathBuf>, offset: u64) -> Self {
        Self {
            path: path.into(),
            offset,
            line_skip: 0,
            skip: 0,
            from_end: false,
            exact: false,
        }
    }
}

/// Spacing between the steps of a 4D file.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TimeSpacing {
    /// As written in the file (NIfTI `pixdim[4]`, NRRD `spacings`, MetaImage `ElementSpacing`).
    pub value: f64,
    /// The same in seconds, where the file names its time unit (NIfTI `xyzt_units`).
    pub seconds: Option<f64>,
}

/// Everything known about a volume file without reading its voxels (for `voxmix info`).
#[derive(Clone, Debug, PartialEq)]
pub struct VolumeHeader {
    /// The file that was opened (the header for detached formats).
    pub path: PathBuf,
    /// Which format it is.
    pub format: FileFormat,
    /// Voxels along x, y, z (each ≥ 1).
    pub dims: [usize; 3],
    /// Number of 3D volumes (time steps): 1 for a 3D file, the 4th size of a 4D file.
    pub steps: usize,
    /// Spacing along x, y, z (finite, > 0; after [`OpenOptions::spacing`] overrides).
    pub spacing: [f64; 3],
    /// Voxel type as stored in the file.
    pub stored_type: VoxelType,
    /// Voxel type in memory after loading: `stored_type`, or F32/F64 when NIfTI scaling
    /// applies (see [`VolumeHeader::scaling`]).
    pub voxel_type: VoxelType,
    /// Byte order of the stored voxels.
    pub endian: Endian,
    /// How the voxel bytes are encoded.
    pub encoding: Encoding,
    /// Where the voxel bytes are, in order.
    pub sources: Vec<DataSource>,
    /// NIfTI `(scl_slope, scl_inter)` when applied: value = slope · stored + inter.
    pub scaling: Option<(f64, f64)>,
    /// Name of the field read (VTK `SCALARS` name), if the format names fields.
    pub field: Option<String>,
    /// Spacing of the steps of a 4D file, where the file gives one.
    pub time_spacing: Option<TimeSpacing>,
    /// What else the format tells, in one line (DICOM: modality, series, slices, transfer
    /// syntax).
    pub detail: Option<String>,
}

impl VolumeHeader {
    /// Voxels per 3D volume (sizes saturate, so hand-made headers cannot overflow).
    pub fn voxels_per_step(&self) -> u64 {
        self.dims
            .iter()
            .fold(1u64, |a, &d| a.saturating_mul(d as u64))
    }
    /// Decoded bytes of stored voxel data, all steps (checked against the stream).
    pub fn data_bytes(&self) -> u64 {
        self.voxels_per_step()
            .saturating_mul(self.steps as u64)
            .saturating_mul(self.stored_type.size() as u64)
    }
    /// Bytes the loaded voxels occupy in memory, all steps.
    pub fn memory_bytes(&self) -> u64 {
        self.voxels_per_step()
            .saturating_mul(self.steps as u64)
            .saturating_mul(self.voxel_type.size() as u64)
    }
    /// Peak bytes while loading (stored data plus, when scaling or converting, the converted
    /// copy).
    pub fn peak_bytes(&self) -> u64 {
        if self.scaling.is_some() || self.voxel_type != self.stored_type {
            self.data_bytes().saturating_add(self.memory_bytes())
        } else {
            self.data_bytes()
        }
    }
}

/// A short multi-line summary for `voxmix info`.
impl std::fmt::Display for VolumeHeader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [x, y, z] = self.dims;
        writeln!(f, "file:     {}", self.path.display())?;
        writeln!(
            f,
            "format:   {} ({} encoding)",
            self.format.name(),
            self.encoding.name()
        )?;
        write!(
            f,
            "dims:     {x} x {y} x {z} ({} voxels)",
            self.voxels_per_step()
        )?;
        if self.steps > 1 {
            write!(f, ", {} steps", self.steps)?;
        }
        writeln!(f)?;
        if self.steps > 1 {
            match self.time_spacing {
                Some(TimeSpacing {
                    seconds: Some(s), ..
                }) => writeln!(f, "time:     {} steps, {s} s apart", self.steps)?,
                Some(TimeSpacing { value, .. }) => {
                    writeln!(f, "time:     {} steps, {value} (no unit) apart", self.steps)?
                }
                None => writeln!(f, "time:     {} steps, spacing not given", self.steps)?,
            }
        }
        let order = if self.stored_type.size() > 1 {
            format!(", {}-endian", self.endian.name())
        } else {
            String::new()
        };
        write!(f, "type:     {}{order}", self.stored_type.name())?;
        if let Some((slope, inter)) = self.scaling {
            write!(
                f,
                ", scaled by {slope} and offset {inter} to {}",
                self.voxel_type.name()
            )?;
        } else if self.voxel_type != self.stored_type {
            write!(f, ", rescaled to {}", self.voxel_type.name())?;
        }
        writeln!(f)?;
        if let Some(field) = &self.field {
            writeln!(f, "field:    {field}")?;
        }
        if let Some(detail) = &self.detail {
            writeln!(f, "detail:   {detail}")?;
        }
        let [sx, sy, sz] = self.spacing;
        writeln!(f, "spacing:  {sx} {sy} {sz}")?;
        write!(
            f,
            "memory:   {} of voxels ({} peak while loading)",
            super::error::human_bytes(self.memory_bytes()),
            super::error::human_bytes(self.peak_bytes())
        )
    }
}

/// How the voxels of a headerless raw file are laid out.
#[derive(Clone, Debug, PartialEq)]
pub struct RawSpec {
    /// Voxels along x, y, z (x fastest).
    pub dims: [usize; 3],
    /// Stored voxel type.
    pub voxel_type: VoxelType,
    /// Byte order (irrelevant for 8-bit types).
    pub endian: Endian,
    /// Spacing along x, y, z (finite, > 0).
    pub spacing: [f64; 3],
    /// Bytes to skip at the start of the file (of the decompressed stream for `.raw.gz`).
    pub header_bytes: u64,
}

impl RawSpec {
    /// A spec with unit spacing and no header.
    pub fn new(dims: [usize; 3], voxel_type: VoxelType, endian: Endian) -> Self {
        Self {
            dims,
            voxel_type,
            endian,
            spacing: [1.0; 3],
            header_bytes: 0,
        }
    }
}

/// Options for [`super::open`] and [`super::probe`].
#[derive(Clone, Debug, PartialEq)]
pub struct OpenOptions {
    /// Read the file as headerless raw with this layout, whatever its name (highest
    /// precedence for raw files; see the module docs of [`super`]).
    pub raw: Option<RawSpec>,
    /// Replace the file's spacing (also the fix for headers with zero or NaN spacing).
    pub spacing: Option<[f64; 3]>,
    /// Most bytes a load may hold in memory (stored data plus any converted copy).
    /// Default: 3/4 of physical RAM from `/proc/meminfo`, else 16 GiB.
    pub max_bytes: u64,
    /// Field to read from files with several (VTK `SCALARS` name); `None`: the first.
    pub field: Option<String>,
    /// DICOM folder holding several series: the SeriesInstanceUID to read.
    pub series_uid: Option<String>,
    /// What to do with NaN / infinite voxels.
    pub invalid: InvalidPolicy,
    /// A mask volume on the same grid (non-zero = inside): voxels outside become missing
    /// voxels, exactly like NaN voxels under [`InvalidPolicy::Mask`] ([`super::apply_mask`]).
    pub mask: Option<std::path::PathBuf>,
}

/// What a load does with NaN or infinite voxels.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum InvalidPolicy {
    /// Refuse the file ([`super::VolumeError::NonFinite`], with the count and the first).
    #[default]
    Error,
    /// Keep the voxels as they are; they count as missing: [`super::Volume::invalid_count`],
    /// [`super::Volume::validity`], and the features and fits leave them out.
    Mask,
}

impl InvalidPolicy {
    /// `"error"` or `"mask"`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Error => "error",
            Self::Mask => "mask",
        }
    }
    /// Parses `error` / `mask` (command-line values).
    ///
    /// # Errors
    /// A message naming the accepted values.
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "error" => Ok(Self::Error),
            "mask" => Ok(Self::Mask),
            o => Err(format!("invalid-voxel policy `{o}`: use `mask` or `error`")),
        }
    }
}

impl Default for OpenOptions {
    fn default() -> Self {
        Self {
            raw: None,
            spacing: None,
            max_bytes: default_max_bytes(),
            field: None,
            series_uid: None,
            invalid: InvalidPolicy::default(),
            mask: None,
        }
    }
}

impl OpenOptions {
    /// Default options (same as [`Default::default`]).
    pub fn new() -> Self {
        Self::default()
    }
    /// Options that read `path` as raw with `spec`.
    pub fn with_raw(spec: RawSpec) -> Self {
        Self {
            raw: Some(spec),
            ..Self::default()
        }
    }
}

/// 3/4 of `MemTotal` in `/proc/meminfo`; 16 GiB where that cannot be read.
pub fn default_max_bytes() -> u64 {
    const FALLBACK: u64 = 16 << 30;
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| parse_meminfo_total(&s))
        .map_or(FALLBACK, |total| total / 4 * 3)
}

/// `MemTotal` in bytes from the text of `/proc/meminfo`.
fn parse_meminfo_total(text: &str) -> Option<u64> {
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let mut it = line["MemTotal:".len()..].split_whitespace();
    let value: u64 = it.next()?.parse().ok()?;
    let unit = it.next().unwrap_or("B");
    let scale = match unit {
        "kB" | "KB" | "kb" => 1024,
        "B" => 1,
        _ => return None,
    };
    value.checked_mul(scale).filter(|&b| b > 0)
}

/// Checks spacing: each component finite and > 0. `field` names the header field.
pub(crate) fn check_spacing(path: &Path, field: &str, s: [f64; 3]) -> Result<[f64; 3]> {
    for (axis, &v) in ["x", "y", "z"].iter().zip(s.iter()) {
        if !(v.is_finite() && v > 0.0) {
            return Err(VolumeError::format(
                path.display().to_string(),
                format!(
                    "field `{field}`: spacing along {axis} is {v}, but spacing must be finite and > 0; \
                     fix the header or override the spacing (OpenOptions::spacing, `--spacing sx,sy,sz`)"
                ),
            ));
        }
    }
    Ok(s)
}

/// Total voxels × bytes, refusing overflow and zero dims. `field` names the header field.
pub(crate) fn checked_bytes(path: &Path, field: &str, dims: &[usize], size: usize) -> Result<u64> {
    let err = |what: String| {
        VolumeError::format(
            path.display().to_string(),
            format!("field `{field}`: {what}"),
        )
    };
    if let Some(i) = dims.iter().position(|&d| d == 0) {
        return Err(err(format!(
            "size of axis {i} is 0 in {dims:?}; every axis needs at least 1 voxel"
        )));
    }
    let mut total: u64 = size as u64;
    for &d in dims {
        total = total.checked_mul(d as u64).ok_or_else(|| {
            err(format!(
                "sizes {dims:?} × {size} bytes overflow 64 bits; the sizes are corrupt"
            ))
        })?;
    }
    if usize::try_from(total).is_err() {
        return Err(err(format!(
            "sizes {dims:?} need {total} bytes, more than this machine can address"
        )));
    }
    Ok(total)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn meminfo_parses_kb() {
        let t = "MemTotal:       24000000 kB\nMemFree: 1 kB\n";
        assert_eq!(parse_meminfo_total(t), Some(24_000_000 * 1024));
        assert_eq!(parse_meminfo_total("nothing"), None);
        assert_eq!(parse_meminfo_total("MemTotal: x kB"), None);
        assert_eq!(parse_meminfo_total("MemTotal: 0 kB"), None);
    }

    #[test]
    fn default_limit_is_positive_and_below_ram() {
        let m = default_max_bytes();
        assert!(m > 0);
        if let Some(total) = std::fs::read_to_string("/proc/meminfo")
            .ok()
            .and_then(|s| parse_meminfo_total(&s))
        {
            assert!(m < total);
        }
    }

    #[test]
    fn checked_bytes_refuses_zero_and_overflow() {
        let p = Path::new("x.nrrd");
        assert_eq!(checked_bytes(p, "sizes", &[2, 3, 4], 2).ok(), Some(48));
        assert!(checked_bytes(p, "sizes", &[2, 0, 4], 2).is_err());
        let e = checked_bytes(p, "sizes", &[usize::MAX, 2, 2], 2)
            .err()
            .map(|e| e.to_string());
        assert!(e.is_some_and(|m| m.contains("overflow")));
    }

    #[test]
    fn spacing_must_be_positive_finite() {
        let p = Path::new("x");
        assert!(check_spacing(p, "s", [1.0, 2.0, 0.5]).is_ok());
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(check_spacing(p, "s", [1.0, bad, 1.0]).is_err());
        }
    }
}
