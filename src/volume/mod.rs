//! Volumes: a 3D grid of scalars with spacing, and the readers that load them
//! (docs/formats.md).
//!
//! GPU-free. Data is kept in its file type ([`VoxelData`]) so nothing is lost before
//! normalization; [`Volume::value_f64`] and [`Volume::value_range`] read any type uniformly.
//! Layout is x fastest, then y, then z; voxel (i, j, k) sits at index i + nx·(j + ny·k).
//!
//! # Reading
//! [`open`] loads one 3D volume, [`open_4d`] a 4D file as a series, [`probe`] reads only
//! the header ([`VolumeHeader`]: dims, types, spacing, encoding, bytes needed). The format
//! comes from [`OpenOptions::raw`], the file name, or the first bytes ([`detect`]):
//! raw ([`raw`]: layout from options > sidecar JSON > `name_XxYxZ_type[le|be].raw`),
//! NRRD ([`nrrd`]), NIfTI-1 and NIfTI-2 ([`nifti`]), MetaImage ([`metaimage`]), legacy VTK
//! ([`vtk`]), DICOM folders and multi-frame objects ([`dicom`]). One loader serves the
//! first five: headers become [`DataSource`]s that it reads; DICOM decodes through dicom-rs.
//! [`describe`] says what a file holds and which commands take it.
//!
//! # Policies
//! - **Spacing** must be finite and > 0 on every axis, else the file is refused;
//!   [`OpenOptions::spacing`] overrides it (and so fixes such files). NIfTI uses
//!   |pixdim|; NRRD `space directions` give spacing as vector norms. Files without any
//!   spacing get 1.
//! - **NaN / Inf voxels** follow [`OpenOptions::invalid`]: [`InvalidPolicy::Error`] (the
//!   default) rejects them ([`VolumeError::NonFinite`]) with their count and the (x, y, z)
//!   of the first; [`InvalidPolicy::Mask`] keeps them as missing voxels:
//!   [`Volume::value_range`] skips them, [`Volume::invalid_count`] counts them and
//!   [`Volume::validity`] is the mask the features and fits use to leave them out.
//! - **Mask volumes** ([`OpenOptions::mask`], non-zero = inside) turn the voxels outside into
//!   missing voxels: [`apply_mask`] stores the volume as floats (F32 for types up to 16 bits,
//!   F64 for 32-bit integers, both exact) with NaN outside, so a mask and NaN voxels take one
//!   code path everywhere after the load.
//! - **NIfTI scaling** (`scl_slope` ≠ 0, (slope, inter) ≠ (1, 0)) is applied on load; the
//!   volume is then F32 (8/16-bit and float32 sources) or F64 (32-bit integer and float64
//!   sources). See [`nifti`].
//! - **Memory**: a load never needs more than [`OpenOptions::max_bytes`] (default 3/4 of
//!   RAM) and never allocates beyond what the file or stream actually delivers:
//!   uncompressed sizes are checked against the file size before allocating, compressed
//!   streams are read in bounded chunks.
//! - **Size checks**: headerless and detached data files must hold exactly dims × type
//!   bytes (after declared skips); attached data may be followed by other content.
//! - Readers never panic on malformed input (property-tested with random and mutated
//!   headers); every error names the file, the field and what to do.

/// `$body` for the vector inside any [`VoxelData`] (defined before the submodules so that
/// they can use it too).
macro_rules! each_data {
    ($d:expr, $v:ident => $body:expr) => {
        match $d {
            VoxelData::U8($v) => $body,
            VoxelData::I8($v) => $body,
            VoxelData::U16($v) => $body,
            VoxelData::I16($v) => $body,
            VoxelData::U32($v) => $body,
            VoxelData::I32($v) => $body,
            VoxelData::F32($v) => $body,
            VoxelData::F64($v) => $body,
        }
    };
}

/// `$body` for the vector inside any [`VoxelData`], wrapped back in the same variant (a
/// type-preserving map).
macro_rules! map_data {
    ($d:expr, $v:ident => $body:expr) => {
        match $d {
            VoxelData::U8($v) => VoxelData::U8($body),
            VoxelData::I8($v) => VoxelData::I8($body),
            VoxelData::U16($v) => VoxelData::U16($body),
            VoxelData::I16($v) => VoxelData::I16($body),
            VoxelData::U32($v) => VoxelData::U32($body),
            VoxelData::I32($v) => VoxelData::I32($body),
            VoxelData::F32($v) => VoxelData::F32($body),
            VoxelData::F64($v) => VoxelData::F64($body),
        }
    };
}

mod describe;
pub mod dicom;
pub mod error;
mod header;
mod load;
mod mask;
pub mod metaimage;
pub mod nifti;
pub mod nrrd;
mod open;
pub mod raw;
mod resample;
pub mod slab;
mod text;
pub mod vtk;
pub mod zarr;

pub use describe::{describe, Description, Values, SERIES_COMMANDS, VOLUME_COMMANDS};
pub use error::{human_bytes, VolumeError};
pub use header::{
    default_max_bytes, DataSource, Encoding, Endian, FileFormat, InvalidPolicy, OpenOptions,
    RawSpec, TimeSpacing, VolumeHeader,
};
pub use mask::{apply_mask, open_mask};
pub use open::{detect, load, open, open_4d, open_component, open_vectors, probe, VectorData};
pub use raw::{parse_dims_arg, parse_endian, parse_spacing_arg, parse_voxel_type};
pub use resample::resample;
pub use slab::{open_slabs, MemorySource, OwnedSource, SlabSource};

/// Result alias for volume I/O.
pub type Result<T, E = VolumeError> = std::result::Result<T, E>;

/// Scalar type of the voxels as stored in a file.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum VoxelType {
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    F32,
    F64,
}

impl VoxelType {
    /// Bytes per voxel.
    pub fn size(self) -> usize {
        match self {
            Self::U8 | Self::I8 => 1,
            Self::U16 | Self::I16 => 2,
            Self::U32 | Self::I32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }
    /// Lowercase name as used on the command line (`uint8`, `float32`, …).
    pub fn name(self) -> &'static str {
        match self {
            Self::U8 => "uint8",
            Self::I8 => "int8",
            Self::U16 => "uint16",
            Self::I16 => "int16",
            Self::U32 => "uint32",
            Self::I32 => "int32",
            Self::F32 => "float32",
            Self::F64 => "float64",
        }
    }
}

/// Voxel values in their file type.
#[derive(Clone, Debug, PartialEq)]
pub enum VoxelData {
    U8(Vec<u8>),
    I8(Vec<i8>),
    U16(Vec<u16>),
    I16(Vec<i16>),
    U32(Vec<u32>),
    I32(Vec<i32>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl VoxelData {
    /// Number of voxels.
    pub fn len(&self) -> usize {
        each_data!(self, v => v.len())
    }
    /// True when there are no voxels.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The stored type.
    pub fn voxel_type(&self) -> VoxelType {
        match self {
            Self::U8(_) => VoxelType::U8,
            Self::I8(_) => VoxelType::I8,
            Self::U16(_) => VoxelType::U16,
            Self::I16(_) => VoxelType::I16,
            Self::U32(_) => VoxelType::U32,
            Self::I32(_) => VoxelType::I32,
            Self::F32(_) => VoxelType::F32,
            Self::F64(_) => VoxelType::F64,
        }
    }
    /// Value at linear index `i` as f64 (exact for every stored type).
    #[inline]
    #[allow(clippy::unnecessary_cast)] // the macro also expands for f64
    pub fn get_f64(&self, i: usize) -> f64 {
        each_data!(self, v => v[i] as f64)
    }
}

/// A 3D scalar volume (docs/formats.md#volumes).
#[derive(Clone, Debug, PartialEq)]
pub struct Volume {
    /// Number of voxels along x, y, z.
    pub dims: [usize; 3],
    /// Voxel spacing along x, y, z in world units (all > 0).
    pub spacing: [f64; 3],
    /// The voxels, x fastest.
    pub data: VoxelData,
    /// Where the volume came from, for messages.
    pub source: String,
}

impl Volume {
    /// Total voxel count.
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }
    /// True for a volume without voxels (never produced by the readers).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Linear index of voxel (i, j, k).
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }
    /// Value of voxel at linear index as f64.
    #[inline]
    pub fn value_f64(&self, idx: usize) -> f64 {
        self.data.get_f64(idx)
    }
    /// (min, max) over the finite voxels; (+∞, −∞) when there are none.
    #[allow(clippy::unnecessary_cast)] // the macro also expands for f64
    pub fn value_range(&self) -> (f64, f64) {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        each_data!(&self.data, v => {
            for &x in v.iter() {
                let x = x as f64;
                if x.is_finite() {
                    lo = lo.min(x);
                    hi = hi.max(x);
                }
            }
        });
        (lo, hi)
    }
    /// True when voxel `idx` holds a finite value (integer types always do).
    #[inline]
    pub fn is_valid(&self, idx: usize) -> bool {
        match &self.data {
            VoxelData::F32(v) => v[idx].is_finite(),
            VoxelData::F64(v) => v[idx].is_finite(),
            _ => true,
        }
    }
    /// Number of NaN or infinite voxels (0 for integer types; only
    /// [`InvalidPolicy::Mask`] loads produce them).
    pub fn invalid_count(&self) -> usize {
        match &self.data {
            VoxelData::F32(v) => v.iter().filter(|x| !x.is_finite()).count(),
            VoxelData::F64(v) => v.iter().filter(|x| !x.is_finite()).count(),
            _ => 0,
        }
    }
    /// The validity mask (true = finite), x fastest; `None` when every voxel is valid.
    pub fn validity(&self) -> Option<Vec<bool>> {
        if self.invalid_count() == 0 {
            return None;
        }
        Some((0..self.len()).map(|i| self.is_valid(i)).collect())
    }
    /// Smallest spacing: the unit of length along rays and of gradients
    /// (docs/formats.md#length-unit).
    pub fn unit_length(&self) -> f64 {
        self.spacing[0].min(self.spacing[1]).min(self.spacing[2])
    }
    /// World-space extent of the box [0, n·s] per axis.
    pub fn extent(&self) -> [f64; 3] {
        [
            self.dims[0] as f64 * self.spacing[0],
            self.dims[1] as f64 * self.spacing[1],
            self.dims[2] as f64 * self.spacing[2],
        ]
    }
}
