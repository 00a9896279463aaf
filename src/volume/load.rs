//! The one voxel loader behind every format: reads the [`DataSource`]s of a
//! [`VolumeHeader`] into typed memory, fixes byte order, applies NIfTI scaling and enforces
//! the NaN/Inf policy ([`InvalidPolicy`]). DICOM headers are handed to [`super::dicom`].
//!
//! How it bounds memory (readers must not trust headers, docs/formats.md#values-voxmix-refuses):
//! - before anything is allocated, the peak footprint is compared with
//!   [`OpenOptions::max_bytes`];
//! - uncompressed data is compared with the file's size first, so a header cannot make the
//!   reader allocate more than the file holds;
//! - compressed streams are read in growing chunks (at most twice what was delivered plus
//!   16 MiB), so a tiny gzip claiming terabytes ends in [`VolumeError::Truncated`], not an
//!   allocation failure.

use std::fs::File;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use flate2::read::{MultiGzDecoder, ZlibDecoder};

use super::header::{DataSource, Encoding, Endian, InvalidPolicy, OpenOptions, VolumeHeader};
use super::{Result, Volume, VolumeError, VoxelData, VoxelType};

/// Element types the loader handles.
pub(crate) trait Elem: bytemuck::Pod + std::str::FromStr {
    /// The voxel type it stores.
    const TYPE: VoxelType;
    /// Reverses the byte order.
    fn swap(self) -> Self;
    /// False for NaN and ±Inf.
    fn finite(self) -> bool;
    /// Wraps into the matching [`VoxelData`] variant.
    fn wrap(v: Vec<Self>) -> VoxelData;
    /// Exact conversion to f64.
    fn to_f64(self) -> f64;
}

macro_rules! int_elem {
    ($t:ty, $var:ident) => {
        impl Elem for $t {
            const TYPE: VoxelType = VoxelType::$var;
            #[inline]
            fn swap(self) -> Self {
                self.swap_bytes()
            }
            #[inline]
            fn finite(self) -> bool {
                true
            }
            fn wrap(v: Vec<Self>) -> VoxelData {
                VoxelData::$var(v)
            }
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
        }
    };
}
int_elem!(u8, U8);
int_elem!(i8, I8);
int_elem!(u16, U16);
int_elem!(i16, I16);
int_elem!(u32, U32);
int_elem!(i32, I32);

macro_rules! float_elem {
    ($t:ty, $var:ident) => {
        impl Elem for $t {
            const TYPE: VoxelType = VoxelType::$var;
            #[inline]
            fn swap(self) -> Self {
                <$t>::from_bits(self.to_bits().swap_bytes())
            }
            #[inline]
            fn finite(self) -> bool {
                self.is_finite()
            }
            fn wrap(v: Vec<Self>) -> VoxelData {
                VoxelData::$var(v)
            }
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
        }
    };
}
float_elem!(f32, F32);
float_elem!(f64, F64);

/// Growth step of bounded reads, in bytes.
const CHUNK: usize = 16 << 20;

/// Loads all steps described by `h`.
///
/// # Errors
/// [`VolumeError::TooLarge`] before any allocation when the volume exceeds
/// `opts.max_bytes`; [`VolumeError::Truncated`] / [`VolumeError::SizeMismatch`] when the
/// data disagree with the header; [`VolumeError::NonFinite`] for NaN/Inf voxels;
/// I/O and decoding errors naming the data file.
pub(crate) fn load(h: &VolumeHeader, opts: &OpenOptions) -> Result<Vec<Volume>> {
    let name = h.path.display().to_string();
    let peak = h.peak_bytes();
    if peak > opts.max_bytes {
        return Err(VolumeError::TooLarge {
            path: name,
            needed: peak,
            limit: opts.max_bytes,
        });
    }
    let data = match h.stored_type {
        _ if h.format == super::FileFormat::Dicom => super::dicom::load(h, opts)?,
        _ if h.format == super::FileFormat::Zarr => super::zarr::load(h)?,
        VoxelType::U8 => load_typed::<u8>(h, opts)?,
        VoxelType::I8 => load_typed::<i8>(h, opts)?,
        VoxelType::U16 => load_typed::<u16>(h, opts)?,
        VoxelType::I16 => load_typed::<i16>(h, opts)?,
        VoxelType::U32 => load_typed::<u32>(h, opts)?,
        VoxelType::I32 => load_typed::<i32>(h, opts)?,
        VoxelType::F32 => load_typed::<f32>(h, opts)?,
        VoxelType::F64 => load_typed::<f64>(h, opts)?,
    };
    let data = match h.scaling {
        Some((slope, inter)) => scale(data, slope, inter, h.voxel_type),
        None => data,
    };
    if opts.invalid == InvalidPolicy::Error {
        check_finite(&name, &data, h.dims)?;
    }
    Ok(split_steps(data, h))
}

/// Reads every source into one typed vector and fixes the byte order.
fn load_typed<T: Elem>(h: &VolumeHeader, opts: &OpenOptions) -> Result<VoxelData> {
    let total = h.data_bytes();
    let n_src = h.sources.len() as u64;
    if n_src == 0 || !total.is_multiple_of(n_src) {
        return Err(VolumeError::format(
            h.path.display().to_string(),
            format!(
                "the data ({total} bytes) cannot be split evenly over {n_src} data files; \
                 list one file per slice or per volume"
            ),
        ));
    }
    let share = total / n_src;
    let mut out: Vec<T> = Vec::new();
    for src in &h.sources {
        read_source(src, h.encoding, share, &mut out, opts)?;
    }
    let native = if cfg!(target_endian = "little") {
        Endian::Little
    } else {
        Endian::Big
    };
    if h.encoding != Encoding::Ascii && std::mem::size_of::<T>() > 1 && h.endian != native {
        for x in out.iter_mut() {
            *x = x.swap();
        }
    }
    Ok(T::wrap(out))
}

fn io_err(path: &Path, e: std::io::Error) -> VolumeError {
    VolumeError::io(path.display().to_string(), e)
}

/// Opens `src.path`, positions it at the start of the (possibly compressed) stream.
fn position(src: &DataSource) -> Result<(BufReader<File>, u64)> {
    let p = &src.path;
    let file = File::open(p).map_err(|e| io_err(p, e))?;
    let len = file.metadata().map_err(|e| io_err(p, e))?.len();
    let mut r = BufReader::new(file);
    if src.offset > len {
        return Err(VolumeError::Truncated {
            path: p.display().to_string(),
            expected: src.offset,
            actual: len,
        });
    }
    r.seek(SeekFrom::Start(src.offset))
        .map_err(|e| io_err(p, e))?;
    for i in 0..src.line_skip {
        let mut sink = Vec::new();
        let n = (&mut r)
            .take(super::text::MAX_HEADER_BYTES)
            .read_until(b'\n', &mut sink)
            .map_err(|e| io_err(p, e))?;
        if n == 0 || sink.last() != Some(&b'\n') {
            return Err(VolumeError::format(
                p.display().to_string(),
                format!(
                    "field `line skip`: the file has only {i} lines before its end, {} to skip",
                    src.line_skip
                ),
            ));
        }
    }
    let pos = r.stream_position().map_err(|e| io_err(p, e))?;
    Ok((r, len.saturating_sub(pos)))
}

/// Byte position in `src.path` where its stream starts (after `offset` and `line skip`).
///
/// # Errors
/// Missing files, an offset past the end, too few lines to skip.
pub(crate) fn stream_start(src: &DataSource) -> Result<u64> {
    let (mut r, _) = position(src)?;
    r.stream_position().map_err(|e| io_err(&src.path, e))
}

/// A forward decoder of the compressed stream of `src`, positioned at its start (`skip`
/// not yet applied).
///
/// # Errors
/// As [`stream_start`].
pub(crate) fn decoder(src: &DataSource, enc: Encoding) -> Result<Box<dyn Read>> {
    let (r, _) = position(src)?;
    Ok(match enc {
        Encoding::Gzip => Box::new(MultiGzDecoder::new(r)),
        Encoding::Bzip2 => Box::new(bzip2::read::MultiBzDecoder::new(r)),
        _ => Box::new(ZlibDecoder::new(r)),
    })
}

/// Appends `share` bytes of voxels from `src` to `out`.
fn read_source<T: Elem>(
    src: &DataSource,
    enc: Encoding,
    share: u64,
    out: &mut Vec<T>,
    opts: &OpenOptions,
) -> Result<()> {
    let p = &src.path;
    let name = p.display().to_string();
    let size = std::mem::size_of::<T>() as u64;
    let count = usize::try_from(share / size).map_err(|_| VolumeError::TooLarge {
        path: name.clone(),
        needed: share,
        limit: opts.max_bytes,
    })?;
    match enc {
        Encoding::Raw => {
            let (mut r, mut avail) = position(src)?;
            if src.from_end {
                let len = File::open(p)
                    .and_then(|f| f.metadata())
                    .map_err(|e| io_err(p, e))?
                    .len();
                if len < share {
                    return Err(VolumeError::Truncated {
                        path: name,
                        expected: share,
                        actual: len,
                    });
                }
                r.seek(SeekFrom::Start(len - share))
                    .map_err(|e| io_err(p, e))?;
                avail = share;
            } else {
                if src.skip > avail {
                    return Err(VolumeError::Truncated {
                        path: name,
                        expected: src.skip.saturating_add(share),
                        actual: avail,
                    });
                }
                r.seek_relative(i64::try_from(src.skip).unwrap_or(i64::MAX))
                    .map_err(|e| io_err(p, e))?;
                avail -= src.skip;
            }
            if avail < share {
                return Err(VolumeError::Truncated {
                    path: name,
                    expected: share,
                    actual: avail,
                });
            }
            if src.exact && avail > share {
                return Err(VolumeError::SizeMismatch {
                    path: name,
                    expected: share,
                    actual: avail,
                    hint: "check dims and voxel type, or declare the extra bytes as a header \
                           (raw `header_bytes`, NRRD `byte skip`, MetaImage `HeaderSize`)"
                        .into(),
                });
            }
            // Sized by the file, so this allocation is backed by real bytes.
            let start = out.len();
            out.resize(start + count, T::zeroed());
            r.read_exact(bytemuck::cast_slice_mut(&mut out[start..]))
                .map_err(|e| io_err(p, e))?;
        }
        Encoding::Gzip | Encoding::Zlib | Encoding::Bzip2 => {
            let (r, _) = position(src)?;
            let mut dec: Box<dyn Read> = match enc {
                Encoding::Gzip => Box::new(MultiGzDecoder::new(r)),
                Encoding::Bzip2 => Box::new(bzip2::read::MultiBzDecoder::new(r)),
                _ => Box::new(ZlibDecoder::new(r)),
            };
            let what = enc.name();
            if src.from_end {
                return read_tail(&mut dec, share, count, out, opts, p, what);
            }
            let skipped = std::io::copy(&mut (&mut dec).take(src.skip), &mut std::io::sink())
                .map_err(|e| corrupt(p, what, e))?;
            if skipped < src.skip {
                return Err(VolumeError::Truncated {
                    path: name,
                    expected: src.skip.saturating_add(share),
                    actual: skipped,
                });
            }
            let got = read_bounded(&mut dec, count, out).map_err(|e| corrupt(p, what, e))?;
            if (got as u64) < share {
                return Err(VolumeError::Truncated {
                    path: name,
                    expected: share,
                    actual: got as u64,
                });
            }
            if src.exact {
                let extra =
                    std::io::copy(&mut (&mut dec).take(opts.max_bytes), &mut std::io::sink())
                        .map_err(|e| corrupt(p, what, e))?;
                if extra > 0 {
                    return Err(VolumeError::SizeMismatch {
                        path: name,
                        expected: share,
                        actual: share.saturating_add(extra),
                        hint: "the decompressed stream is longer than dims × type; check dims and voxel type".into(),
                    });
                }
            }
        }
        Encoding::Dicom | Encoding::Zarr => {
            // DICOM and Zarr headers are loaded by their readers, never through data sources.
            return Err(VolumeError::format(
                name,
                "DICOM pixel data and Zarr chunks are read by their own readers, not as a data stream",
            ));
        }
        Encoding::Ascii => {
            let (r, avail) = position(src)?;
            if avail > opts.max_bytes {
                return Err(VolumeError::TooLarge {
                    path: name,
                    needed: avail,
                    limit: opts.max_bytes,
                });
            }
            let mut text = Vec::new();
            r.take(avail)
                .read_to_end(&mut text)
                .map_err(|e| io_err(p, e))?;
            let text = String::from_utf8(text).map_err(|_| {
                VolumeError::format(
                    name.clone(),
                    "ASCII voxel data is not UTF-8 text; the file is damaged",
                )
            })?;
            // Each value takes at least two bytes but the last, so this reserve is backed by the file.
            out.reserve(count.min(text.len() / 2 + 1));
            let mut n = 0usize;
            for tok in text.split_ascii_whitespace().take(count) {
                let v = tok.parse::<T>().map_err(|_| {
                    VolumeError::format(
                        name.clone(),
                        format!(
                            "ASCII voxel data: value #{n} `{}` is not a valid {}",
                            tok.chars().take(40).collect::<String>(),
                            T::TYPE.name()
                        ),
                    )
                })?;
                out.push(v);
                n += 1;
            }
            if n < count {
                return Err(VolumeError::Truncated {
                    path: name,
                    expected: share,
                    actual: n as u64 * size,
                });
            }
        }
    }
    Ok(())
}

/// The last `share` bytes of a decoded stream (NRRD `byte skip: -1` on gzip or bzip2 data),
/// reading at most `opts.max_bytes` of it.
fn read_tail<T: Elem>(
    dec: &mut dyn Read,
    share: u64,
    count: usize,
    out: &mut Vec<T>,
    opts: &OpenOptions,
    p: &Path,
    what: &str,
) -> Result<()> {
    let name = p.display().to_string();
    let mut all = Vec::new();
    let got = dec
        .take(opts.max_bytes.saturating_add(1))
        .read_to_end(&mut all)
        .map_err(|e| corrupt(p, what, e))? as u64;
    if got > opts.max_bytes {
        return Err(VolumeError::TooLarge {
            path: name,
            needed: got,
            limit: opts.max_bytes,
        });
    }
    if got < share {
        return Err(VolumeError::Truncated {
            path: name,
            expected: share,
            actual: got,
        });
    }
    let tail = &all[(got - share) as usize..];
    let start = out.len();
    out.resize(start + count, T::zeroed());
    bytemuck::cast_slice_mut::<T, u8>(&mut out[start..]).copy_from_slice(tail);
    Ok(())
}

pub(crate) fn corrupt(p: &Path, what: &str, e: std::io::Error) -> VolumeError {
    if e.kind() == std::io::ErrorKind::InvalidInput || e.kind() == std::io::ErrorKind::InvalidData {
        VolumeError::format(
            p.display().to_string(),
            format!(
                "the {what} stream is corrupt ({e}); the file is damaged or not {what}-encoded"
            ),
        )
    } else {
        io_err(p, e)
    }
}

/// Reads up to `count` elements, growing `out` in chunks as bytes arrive. Returns the
/// number of bytes read; `out` keeps only whole elements read.
fn read_bounded<T: Elem>(
    r: &mut dyn Read,
    count: usize,
    out: &mut Vec<T>,
) -> std::io::Result<usize> {
    let size = std::mem::size_of::<T>();
    let total = count * size;
    let start = out.len();
    let mut filled = 0usize;
    while filled < total {
        // Grow geometrically but never past twice the delivered bytes plus one chunk.
        let target = total.min(filled + CHUNK.max(filled));
        let elems = target.div_ceil(size);
        out.resize(start + elems, T::zeroed());
        let buf: &mut [u8] = bytemuck::cast_slice_mut(&mut out[start..]);
        let mut eof = false;
        while filled < target {
            match r.read(&mut buf[filled..target]) {
                Ok(0) => {
                    eof = true;
                    break;
                }
                Ok(n) => filled += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(e),
            }
        }
        if eof {
            break;
        }
    }
    out.truncate(start + filled / size);
    Ok(filled)
}

/// NIfTI scaling: value = slope · stored + inter, into F32 or F64 (`to`).
pub(crate) fn scale(data: VoxelData, slope: f64, inter: f64, to: VoxelType) -> VoxelData {
    fn go<T: Elem>(v: Vec<T>, slope: f64, inter: f64, to: VoxelType) -> VoxelData {
        if to == VoxelType::F32 {
            VoxelData::F32(
                v.into_iter()
                    .map(|x| (slope * x.to_f64() + inter) as f32)
                    .collect(),
            )
        } else {
            VoxelData::F64(v.into_iter().map(|x| slope * x.to_f64() + inter).collect())
        }
    }
    match data {
        VoxelData::U8(v) => go(v, slope, inter, to),
        VoxelData::I8(v) => go(v, slope, inter, to),
        VoxelData::U16(v) => go(v, slope, inter, to),
        VoxelData::I16(v) => go(v, slope, inter, to),
        VoxelData::U32(v) => go(v, slope, inter, to),
        VoxelData::I32(v) => go(v, slope, inter, to),
        VoxelData::F32(v) => go(v, slope, inter, to),
        VoxelData::F64(v) => go(v, slope, inter, to),
    }
}

/// Rejects NaN/Inf voxels, naming how many and the first one.
pub(crate) fn check_finite(name: &str, data: &VoxelData, dims: [usize; 3]) -> Result<()> {
    fn scan<T: Elem>(v: &[T]) -> (u64, Option<usize>) {
        let mut count = 0u64;
        let mut first = None;
        for (i, x) in v.iter().enumerate() {
            if !x.finite() {
                count += 1;
                first.get_or_insert(i);
            }
        }
        (count, first)
    }
    let (count, first) = match data {
        VoxelData::F32(v) => scan(v),
        VoxelData::F64(v) => scan(v),
        _ => (0, None),
    };
    if let Some(i) = first {
        let per = dims[0] * dims[1] * dims[2];
        let (t, r) = (i / per, i % per);
        let first = [
            r % dims[0],
            (r / dims[0]) % dims[1],
            r / (dims[0] * dims[1]),
        ];
        let step = if data.len() > per { Some(t) } else { None };
        return Err(VolumeError::NonFinite {
            path: name.to_string(),
            count,
            first,
            step,
        });
    }
    Ok(())
}

/// Cuts the loaded data into one [`Volume`] per step.
fn split_steps(data: VoxelData, h: &VolumeHeader) -> Vec<Volume> {
    fn go<T: Elem>(mut v: Vec<T>, h: &VolumeHeader) -> Vec<VoxelData> {
        let per = h.dims[0] * h.dims[1] * h.dims[2];
        let mut parts = Vec::with_capacity(h.steps);
        for t in (1..h.steps).rev() {
            parts.push(T::wrap(v.split_off(t * per)));
            // Free the tail capacity now: keeps the peak near one copy plus one step.
            v.shrink_to_fit();
        }
        parts.push(T::wrap(v));
        parts.reverse();
        parts
    }
    let parts = match data {
        VoxelData::U8(v) => go(v, h),
        VoxelData::I8(v) => go(v, h),
        VoxelData::U16(v) => go(v, h),
        VoxelData::I16(v) => go(v, h),
        VoxelData::U32(v) => go(v, h),
        VoxelData::I32(v) => go(v, h),
        VoxelData::F32(v) => go(v, h),
        VoxelData::F64(v) => go(v, h),
    };
    let steps = parts.len();
    parts
        .into_iter()
        .enumerate()
        .map(|(t, data)| Volume {
            dims: h.dims,
            spacing: h.spacing,
            data,
            source: if steps > 1 {
                format!("{} (step {t})", h.path.display())
            } else {
                h.path.display().to_string()
            },
        })
        .collect()
}
