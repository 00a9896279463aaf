//! Volumes: a 3D grid of scalars with spacing, and the readers that load them (SPEC §1).
//!
//! GPU-free. Data is kept in its file type ([`VoxelData`]) so nothing is lost before
//! normalization; [`Volume::value_f64`] and [`Volume::value_range`] read any type uniformly.
//! Layout is x fastest, then y, then z; voxel (i, j, k) sits at index i + nx·(j + ny·k).

pub mod error;

pub use error::VolumeError;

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
    pub fn get_f64(&self, i: usize) -> f64 {
        each_data!(self, v => v[i] as f64)
    }
}

/// A 3D scalar volume (SPEC §1).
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
    /// (min, max) over all voxels. Readers reject NaN/Inf, so this is well defined.
    pub fn value_range(&self) -> (f64, f64) {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        each_data!(&self.data, v => {
            for &x in v.iter() {
                let x = x as f64;
                lo = lo.min(x);
                hi = hi.max(x);
            }
        });
        (lo, hi)
    }
    /// Smallest spacing: the unit of length along rays and of gradients (SPEC §1–2).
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
