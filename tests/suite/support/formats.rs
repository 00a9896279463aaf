//! Test-only writers for every format voxmix reads, so round trips need no external tools.
//! Each writer follows the format's definition independently of the readers' code.

use std::io::Write;
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use voxmix::volume::{Endian, VoxelData, VoxelType};

pub const ALL_TYPES: [VoxelType; 8] = [
    VoxelType::U8,
    VoxelType::I8,
    VoxelType::U16,
    VoxelType::I16,
    VoxelType::U32,
    VoxelType::I32,
    VoxelType::F32,
    VoxelType::F64,
];

/// Seeded random voxels of type `t` including the type's extremes (finite only).
pub fn random_data(t: VoxelType, n: usize, seed: u64) -> VoxelData {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    macro_rules! ints {
        ($ty:ty, $var:ident) => {{
            let mut v: Vec<$ty> = (0..n).map(|_| r.random::<$ty>()).collect();
            if n >= 2 {
                v[0] = <$ty>::MIN;
                v[n - 1] = <$ty>::MAX;
            }
            VoxelData::$var(v)
        }};
    }
    match t {
        VoxelType::U8 => ints!(u8, U8),
        VoxelType::I8 => ints!(i8, I8),
        VoxelType::U16 => ints!(u16, U16),
        VoxelType::I16 => ints!(i16, I16),
        VoxelType::U32 => ints!(u32, U32),
        VoxelType::I32 => ints!(i32, I32),
        VoxelType::F32 => {
            let mut v: Vec<f32> = (0..n).map(|_| (r.random::<f32>() - 0.5) * 1e6).collect();
            if n >= 3 {
                v[0] = f32::MIN;
                v[1] = f32::MIN_POSITIVE / 4.0; // subnormal
                v[n - 1] = f32::MAX;
            }
            VoxelData::F32(v)
        }
        VoxelType::F64 => {
            let mut v: Vec<f64> = (0..n).map(|_| (r.random::<f64>() - 0.5) * 1e300).collect();
            if n >= 3 {
                v[0] = f64::MIN;
                v[1] = 5e-324;
                v[n - 1] = f64::MAX;
            }
            VoxelData::F64(v)
        }
    }
}

/// The voxels as bytes in the given byte order.
pub fn to_bytes(d: &VoxelData, e: Endian) -> Vec<u8> {
    macro_rules! enc {
        ($v:expr) => {
            $v.iter()
                .flat_map(|x| match e {
                    Endian::Little => x.to_le_bytes().to_vec(),
                    Endian::Big => x.to_be_bytes().to_vec(),
                })
                .collect()
        };
    }
    match d {
        VoxelData::U8(v) => v.clone(),
        VoxelData::I8(v) => v.iter().map(|&x| x as u8).collect(),
        VoxelData::U16(v) => enc!(v),
        VoxelData::I16(v) => enc!(v),
        VoxelData::U32(v) => enc!(v),
        VoxelData::I32(v) => enc!(v),
        VoxelData::F32(v) => enc!(v),
        VoxelData::F64(v) => enc!(v),
    }
}

/// The voxels as whitespace-separated text (shortest round-trip representation).
pub fn to_ascii(d: &VoxelData) -> String {
    macro_rules! txt {
        ($v:expr) => {
            $v.iter()
                .map(|x| format!("{x:?}"))
                .collect::<Vec<_>>()
                .join(" ")
        };
    }
    let s = match d {
        VoxelData::U8(v) => txt!(v),
        VoxelData::I8(v) => txt!(v),
        VoxelData::U16(v) => txt!(v),
        VoxelData::I16(v) => txt!(v),
        VoxelData::U32(v) => txt!(v),
        VoxelData::I32(v) => txt!(v),
        VoxelData::F32(v) => txt!(v),
        VoxelData::F64(v) => txt!(v),
    };
    // Break lines now and then, as real writers do.
    s.split(' ')
        .collect::<Vec<_>>()
        .chunks(9)
        .map(|c| c.join(" "))
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
}

pub fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).expect("in-memory gzip");
    e.finish().expect("in-memory gzip")
}

pub fn zlib(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).expect("in-memory zlib");
    e.finish().expect("in-memory zlib")
}

pub fn nrrd_type(t: VoxelType) -> &'static str {
    match t {
        VoxelType::U8 => "uchar",
        VoxelType::I8 => "signed char",
        VoxelType::U16 => "unsigned short",
        VoxelType::I16 => "short",
        VoxelType::U32 => "uint",
        VoxelType::I32 => "int32_t",
        VoxelType::F32 => "float",
        VoxelType::F64 => "double",
    }
}

pub fn met_type(t: VoxelType) -> &'static str {
    match t {
        VoxelType::U8 => "MET_UCHAR",
        VoxelType::I8 => "MET_CHAR",
        VoxelType::U16 => "MET_USHORT",
        VoxelType::I16 => "MET_SHORT",
        VoxelType::U32 => "MET_UINT",
        VoxelType::I32 => "MET_INT",
        VoxelType::F32 => "MET_FLOAT",
        VoxelType::F64 => "MET_DOUBLE",
    }
}

pub fn vtk_type(t: VoxelType) -> &'static str {
    match t {
        VoxelType::U8 => "unsigned_char",
        VoxelType::I8 => "char",
        VoxelType::U16 => "unsigned_short",
        VoxelType::I16 => "short",
        VoxelType::U32 => "unsigned_int",
        VoxelType::I32 => "int",
        VoxelType::F32 => "float",
        VoxelType::F64 => "double",
    }
}

pub fn nifti_code(t: VoxelType) -> i16 {
    match t {
        VoxelType::U8 => 2,
        VoxelType::I8 => 256,
        VoxelType::U16 => 512,
        VoxelType::I16 => 4,
        VoxelType::U32 => 768,
        VoxelType::I32 => 8,
        VoxelType::F32 => 16,
        VoxelType::F64 => 64,
    }
}

/// A NRRD header (text up to, not including, the blank line).
pub fn nrrd_header(
    dims: [usize; 3],
    t: VoxelType,
    e: Endian,
    enc: &str,
    spacing: [f64; 3],
) -> String {
    format!(
        "NRRD0004\n# written by the voxmix tests\ntype: {}\ndimension: 3\nsizes: {} {} {}\nspacings: {} {} {}\nendian: {}\nencoding: {}\n",
        nrrd_type(t),
        dims[0],
        dims[1],
        dims[2],
        spacing[0],
        spacing[1],
        spacing[2],
        e.name(),
        enc
    )
}

/// Options of the NIfTI writer.
#[derive(Clone, Copy)]
pub struct NiftiOpts {
    pub endian: Endian,
    pub slope: f32,
    pub inter: f32,
    pub vox_offset: f32,
    pub pixdim: [f32; 3],
}

impl Default for NiftiOpts {
    fn default() -> Self {
        Self {
            endian: Endian::Little,
            slope: 1.0,
            inter: 0.0,
            vox_offset: 352.0,
            pixdim: [1.0, 1.0, 1.0],
        }
    }
}

/// A single-file NIfTI-1 (`n+1`) with `dims` (3 or 4 entries) and data in `o.endian`.
pub fn nifti_bytes(dims: &[usize], data: &VoxelData, o: NiftiOpts) -> Vec<u8> {
    let mut h = vec![0u8; 348];
    let le = o.endian == Endian::Little;
    let put_i32 = |h: &mut Vec<u8>, at: usize, v: i32| {
        h[at..at + 4].copy_from_slice(&if le { v.to_le_bytes() } else { v.to_be_bytes() })
    };
    let put_i16 = |h: &mut Vec<u8>, at: usize, v: i16| {
        h[at..at + 2].copy_from_slice(&if le { v.to_le_bytes() } else { v.to_be_bytes() })
    };
    let put_f32 = |h: &mut Vec<u8>, at: usize, v: f32| {
        h[at..at + 4].copy_from_slice(&if le { v.to_le_bytes() } else { v.to_be_bytes() })
    };
    put_i32(&mut h, 0, 348);
    put_i16(&mut h, 40, dims.len() as i16);
    for (i, &d) in dims.iter().enumerate() {
        put_i16(&mut h, 42 + 2 * i, d as i16);
    }
    for i in dims.len()..7 {
        put_i16(&mut h, 42 + 2 * i, 1);
    }
    let t = data.voxel_type();
    put_i16(&mut h, 70, nifti_code(t));
    put_i16(&mut h, 72, (t.size() * 8) as i16);
    put_f32(&mut h, 76, 1.0);
    for i in 0..3 {
        put_f32(&mut h, 80 + 4 * i, o.pixdim[i]);
    }
    put_f32(&mut h, 108, o.vox_offset);
    put_f32(&mut h, 112, o.slope);
    put_f32(&mut h, 116, o.inter);
    h[344..348].copy_from_slice(b"n+1\0");
    let off = o.vox_offset.max(352.0) as usize;
    h.resize(off, 0);
    h.extend_from_slice(&to_bytes(data, o.endian));
    h
}

/// A single-file NIfTI-2 (`n+2`) with `dims` (3 or 4 entries), data in `o.endian`, the
/// voxels at byte 544 (`o.vox_offset` is ignored).
pub fn nifti2_bytes(dims: &[usize], data: &VoxelData, o: NiftiOpts) -> Vec<u8> {
    let mut h = vec![0u8; 544];
    let le = o.endian == Endian::Little;
    let put = |h: &mut Vec<u8>, at: usize, b: &[u8]| {
        let mut b = b.to_vec();
        if !le {
            b.reverse();
        }
        h[at..at + b.len()].copy_from_slice(&b);
    };
    put(&mut h, 0, &540i32.to_le_bytes());
    h[4..12].copy_from_slice(b"n+2\0\r\n\x1a\n");
    let t = data.voxel_type();
    put(&mut h, 12, &nifti_code(t).to_le_bytes());
    put(&mut h, 14, &((t.size() * 8) as i16).to_le_bytes());
    put(&mut h, 16, &(dims.len() as i64).to_le_bytes());
    for i in 0..7 {
        let d = dims.get(i).copied().unwrap_or(1) as i64;
        put(&mut h, 24 + 8 * i, &d.to_le_bytes());
    }
    put(&mut h, 104, &1f64.to_le_bytes());
    for i in 0..3 {
        put(&mut h, 112 + 8 * i, &(o.pixdim[i] as f64).to_le_bytes());
    }
    put(&mut h, 168, &544i64.to_le_bytes());
    put(&mut h, 176, &(o.slope as f64).to_le_bytes());
    put(&mut h, 184, &(o.inter as f64).to_le_bytes());
    h.extend_from_slice(&to_bytes(data, o.endian));
    h
}

/// `bytes` as one bzip2 stream.
pub fn bzip2(bytes: &[u8]) -> Vec<u8> {
    let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::best());
    e.write_all(bytes).expect("bzip2 in memory");
    e.finish().expect("bzip2 in memory")
}

/// A MetaImage header for `dims`; `data_file` is `LOCAL` or a file name.
pub fn mhd_header(
    dims: [usize; 3],
    t: VoxelType,
    msb: bool,
    compressed: bool,
    spacing: [f64; 3],
    data_file: &str,
) -> String {
    format!(
        "ObjectType = Image\nNDims = 3\nDimSize = {} {} {}\nElementSpacing = {} {} {}\nElementType = {}\n\
         BinaryDataByteOrderMSB = {}\nCompressedData = {}\nElementDataFile = {}\n",
        dims[0],
        dims[1],
        dims[2],
        spacing[0],
        spacing[1],
        spacing[2],
        met_type(t),
        if msb { "True" } else { "False" },
        if compressed { "True" } else { "False" },
        data_file
    )
}

/// A legacy VTK structured-points file with a decoy VECTORS section before the scalars.
pub fn vtk_bytes(
    dims: [usize; 3],
    data: &VoxelData,
    binary: bool,
    spacing: [f64; 3],
    name: &str,
) -> Vec<u8> {
    let n = dims[0] * dims[1] * dims[2];
    let mut out = format!(
        "# vtk DataFile Version 3.0\ntest volume\n{}\nDATASET STRUCTURED_POINTS\nDIMENSIONS {} {} {}\nSPACING {} {} {}\nORIGIN 0 0 0\nPOINT_DATA {n}\n",
        if binary { "BINARY" } else { "ASCII" },
        dims[0],
        dims[1],
        dims[2],
        spacing[0],
        spacing[1],
        spacing[2]
    )
    .into_bytes();
    // A decoy vector field first: the reader must skip it.
    out.extend_from_slice(b"VECTORS decoy float\n");
    let decoy = VoxelData::F32((0..3 * n).map(|i| i as f32 * 0.5).collect());
    if binary {
        out.extend_from_slice(&to_bytes(&decoy, Endian::Big));
        out.push(b'\n');
    } else {
        out.extend_from_slice(to_ascii(&decoy).as_bytes());
    }
    out.extend_from_slice(
        format!(
            "SCALARS {name} {} 1\nLOOKUP_TABLE default\n",
            vtk_type(data.voxel_type())
        )
        .as_bytes(),
    );
    if binary {
        out.extend_from_slice(&to_bytes(data, Endian::Big));
        out.push(b'\n');
    } else {
        out.extend_from_slice(to_ascii(data).as_bytes());
    }
    out
}

pub fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).expect("write test file");
    p
}
