//! Reading a volume in z-slabs without a full copy in memory: the [`SlabSource`] trait and
//! its sources (docs/formats.md#streaming).
//!
//! A slab is a run of whole z-layers `[z0, z1)`, returned as a small [`Volume`] of dims
//! `[nx, ny, z1 − z0]` in the file's type, byte order fixed, NIfTI scaling applied and the
//! NaN/Inf policy checked, exactly as a full load would give those layers. Streamed passes
//! (`features::stream`) ask for slabs in increasing z with one ghost layer of overlap, and
//! start again from z = 0 for each pass.
//!
//! Sources, chosen by [`open_slabs`]:
//! - [`MmapSource`]: uncompressed single-file data (raw, detached or attached NRRD,
//!   MetaImage, NIfTI, VTK binary) through a read-only memory map; the pages of layers a pass
//!   has left behind are handed back to the kernel, so resident memory stays at a few slabs.
//! - [`StreamSource`]: gzip, zlib or bzip2 single-file data decoded forward; a pass that
//!   starts again reopens the file.
//! - [`super::zarr::ZarrSource`]: Zarr / OME-Zarr arrays, decoded in bands of whole chunks.
//! - [`MemorySource`] / [`OwnedSource`]: a volume already in memory (in-core callers, and the
//!   files that cannot stream: ASCII data, several data files, 4D files, DICOM, compressed
//!   data read from its end), loaded in core as before.

use std::fs::File;
use std::io::Read;
use std::path::Path;

use super::header::{DataSource, Encoding, Endian, InvalidPolicy, OpenOptions, VolumeHeader};
use super::load::{self, Elem};
use super::{FileFormat, Result, Volume, VolumeError, VoxelData, VoxelType};

/// A volume that hands out its voxels one z-slab at a time (see the module docs).
pub trait SlabSource {
    /// Voxels along x, y, z.
    fn dims(&self) -> [usize; 3];
    /// Spacing along x, y, z.
    fn spacing(&self) -> [f64; 3];
    /// The file (or volume) name, for messages.
    fn name(&self) -> &str;
    /// Voxel type of the slabs.
    fn voxel_type(&self) -> VoxelType;
    /// How this source reads (`memory-mapped`, `gzip stream`, `in memory`, …).
    fn kind(&self) -> &'static str;
    /// True when the whole volume sits in memory (its voxels count towards resident memory).
    fn in_core(&self) -> bool;
    /// Layers `[z0, z1)` as a volume of dims `[nx, ny, z1 − z0]` (`z0 < z1 ≤ nz`).
    ///
    /// # Errors
    /// I/O and decoding errors, truncated data, NaN/Inf voxels under
    /// [`InvalidPolicy::Error`].
    fn read_layers(&mut self, z0: usize, z1: usize) -> Result<Volume>;
    /// Total voxel count.
    fn len(&self) -> usize {
        let d = self.dims();
        d[0] * d[1] * d[2]
    }
    /// True for a source without voxels.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Layers `[z0, z1)` of an in-memory volume, copied.
pub fn slice_layers(vol: &Volume, z0: usize, z1: usize) -> Volume {
    let layer = vol.dims[0] * vol.dims[1];
    let r = z0 * layer..z1 * layer;
    let data = match &vol.data {
        VoxelData::U8(v) => VoxelData::U8(v[r].to_vec()),
        VoxelData::I8(v) => VoxelData::I8(v[r].to_vec()),
        VoxelData::U16(v) => VoxelData::U16(v[r].to_vec()),
        VoxelData::I16(v) => VoxelData::I16(v[r].to_vec()),
        VoxelData::U32(v) => VoxelData::U32(v[r].to_vec()),
        VoxelData::I32(v) => VoxelData::I32(v[r].to_vec()),
        VoxelData::F32(v) => VoxelData::F32(v[r].to_vec()),
        VoxelData::F64(v) => VoxelData::F64(v[r].to_vec()),
    };
    Volume {
        dims: [vol.dims[0], vol.dims[1], z1 - z0],
        spacing: vol.spacing,
        data,
        source: vol.source.clone(),
    }
}

/// A borrowed in-memory volume as a slab source.
pub struct MemorySource<'a>(pub &'a Volume);

impl SlabSource for MemorySource<'_> {
    fn dims(&self) -> [usize; 3] {
        self.0.dims
    }
    fn spacing(&self) -> [f64; 3] {
        self.0.spacing
    }
    fn name(&self) -> &str {
        &self.0.source
    }
    fn voxel_type(&self) -> VoxelType {
        self.0.data.voxel_type()
    }
    fn kind(&self) -> &'static str {
        "in memory"
    }
    fn in_core(&self) -> bool {
        true
    }
    fn read_layers(&mut self, z0: usize, z1: usize) -> Result<Volume> {
        Ok(slice_layers(self.0, z0, z1))
    }
}

/// An owned in-memory volume (a file loaded in core) as a slab source.
pub struct OwnedSource(pub Volume);

impl SlabSource for OwnedSource {
    fn dims(&self) -> [usize; 3] {
        self.0.dims
    }
    fn spacing(&self) -> [f64; 3] {
        self.0.spacing
    }
    fn name(&self) -> &str {
        &self.0.source
    }
    fn voxel_type(&self) -> VoxelType {
        self.0.data.voxel_type()
    }
    fn kind(&self) -> &'static str {
        "loaded in core"
    }
    fn in_core(&self) -> bool {
        true
    }
    fn read_layers(&mut self, z0: usize, z1: usize) -> Result<Volume> {
        Ok(slice_layers(&self.0, z0, z1))
    }
}

/// How the bytes of one layer range become a slab (shared by the file sources).
#[derive(Clone, Debug)]
struct Decode {
    name: String,
    dims: [usize; 3],
    spacing: [f64; 3],
    stored: VoxelType,
    voxel_type: VoxelType,
    endian: Endian,
    scaling: Option<(f64, f64)>,
    invalid: InvalidPolicy,
}

impl Decode {
    fn of(h: &VolumeHeader, opts: &OpenOptions) -> Self {
        Self {
            name: h.path.display().to_string(),
            dims: h.dims,
            spacing: h.spacing,
            stored: h.stored_type,
            voxel_type: h.voxel_type,
            endian: h.endian,
            scaling: h.scaling,
            invalid: opts.invalid,
        }
    }
    fn layer_bytes(&self) -> usize {
        self.dims[0] * self.dims[1] * self.stored.size()
    }
    /// The slab of layers `[z0, z0 + n)` from their stored bytes.
    fn slab(&self, bytes: &[u8], z0: usize, n: usize) -> Result<Volume> {
        fn typed<T: Elem>(bytes: &[u8], swap: bool) -> VoxelData {
            let mut v: Vec<T> = bytemuck::pod_collect_to_vec(bytes);
            if swap && std::mem::size_of::<T>() > 1 {
                v.iter_mut().for_each(|x| *x = x.swap());
            }
            T::wrap(v)
        }
        let native = if cfg!(target_endian = "little") {
            Endian::Little
        } else {
            Endian::Big
        };
        let swap = self.endian != native;
        let data = match self.stored {
            VoxelType::U8 => typed::<u8>(bytes, swap),
            VoxelType::I8 => typed::<i8>(bytes, swap),
            VoxelType::U16 => typed::<u16>(bytes, swap),
            VoxelType::I16 => typed::<i16>(bytes, swap),
            VoxelType::U32 => typed::<u32>(bytes, swap),
            VoxelType::I32 => typed::<i32>(bytes, swap),
            VoxelType::F32 => typed::<f32>(bytes, swap),
            VoxelType::F64 => typed::<f64>(bytes, swap),
        };
        let data = match self.scaling {
            Some((slope, inter)) => load::scale(data, slope, inter, self.voxel_type),
            None => data,
        };
        let dims = [self.dims[0], self.dims[1], n];
        if self.invalid == InvalidPolicy::Error {
            if let Err(VolumeError::NonFinite {
                path,
                count,
                first,
                step,
            }) = load::check_finite(&self.name, &data, dims)
            {
                return Err(VolumeError::NonFinite {
                    path,
                    count,
                    first: [first[0], first[1], first[2] + z0],
                    step,
                });
            }
        }
        Ok(Volume {
            dims,
            spacing: self.spacing,
            data,
            source: self.name.clone(),
        })
    }
}

/// Uncompressed single-file data through a read-only memory map (see the module docs).
pub struct MmapSource {
    map: memmap2::Mmap,
    /// Byte offset of voxel 0 in the map.
    start: usize,
    dec: Decode,
    /// Bytes before this offset were handed back to the kernel in the current pass.
    released: usize,
}

impl MmapSource {
    /// Maps `src` (raw encoding) of header `h`, checking its size as a full load does.
    ///
    /// # Errors
    /// Missing or short files, trailing bytes where the format forbids them.
    pub fn open(h: &VolumeHeader, src: &DataSource, opts: &OpenOptions) -> Result<Self> {
        let p = &src.path;
        let name = p.display().to_string();
        let share = h.data_bytes();
        let len = std::fs::metadata(p)
            .map_err(|e| VolumeError::io(name.clone(), e))?
            .len();
        let start = if src.from_end {
            if len < share {
                return Err(VolumeError::Truncated {
                    path: name,
                    expected: share,
                    actual: len,
                });
            }
            len - share
        } else {
            let pos = load::stream_start(src)?;
            let avail = len.saturating_sub(pos);
            if src.skip > avail || avail - src.skip < share {
                return Err(VolumeError::Truncated {
                    path: name,
                    expected: src.skip.saturating_add(share),
                    actual: avail,
                });
            }
            if src.exact && avail - src.skip > share {
                return Err(VolumeError::SizeMismatch {
                    path: name,
                    expected: share,
                    actual: avail - src.skip,
                    hint: "check dims and voxel type, or declare the extra bytes as a header \
                           (raw `header_bytes`, NRRD `byte skip`, MetaImage `HeaderSize`)"
                        .into(),
                });
            }
            pos + src.skip
        };
        let file = File::open(p).map_err(|e| VolumeError::io(name.clone(), e))?;
        // SAFETY: the map is read-only; a file truncated by another process while mapped would
        // fault the reader, as with any memory-mapped reader — voxmix never writes to inputs.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| VolumeError::io(name, e))?;
        let _ = map.advise(memmap2::Advice::Sequential);
        Ok(Self {
            map,
            start: start as usize,
            dec: Decode::of(h, opts),
            released: 0,
        })
    }
}

impl SlabSource for MmapSource {
    fn dims(&self) -> [usize; 3] {
        self.dec.dims
    }
    fn spacing(&self) -> [f64; 3] {
        self.dec.spacing
    }
    fn name(&self) -> &str {
        &self.dec.name
    }
    fn voxel_type(&self) -> VoxelType {
        self.dec.voxel_type
    }
    fn kind(&self) -> &'static str {
        "memory-mapped"
    }
    fn in_core(&self) -> bool {
        false
    }
    fn read_layers(&mut self, z0: usize, z1: usize) -> Result<Volume> {
        let lb = self.dec.layer_bytes();
        let (a, b) = (self.start + z0 * lb, self.start + z1 * lb);
        let slab = self.dec.slab(&self.map[a..b], z0, z1 - z0)?;
        // Hand back the pages of the layers the next slab no longer needs (it starts with one
        // ghost layer below its first): they stay in the page cache, not in this process.
        if a < self.released {
            self.released = 0; // a new pass
        }
        let keep_from = b.saturating_sub(2 * lb);
        let page = 4096usize;
        let lo = self.released.max(self.start) / page * page;
        let hi = keep_from / page * page;
        if hi > lo {
            // SAFETY: a read-only shared file mapping: dropped pages are re-read from the file
            // on the next access, so no data is lost; no reference into them outlives this call
            // (the slab above is a copy).
            unsafe {
                let _ = self.map.unchecked_advise_range(
                    memmap2::UncheckedAdvice::DontNeed,
                    lo,
                    hi - lo,
                );
            }
            self.released = hi;
        }
        Ok(slab)
    }
}

/// Compressed single-file data decoded forward (see the module docs).
pub struct StreamSource {
    src: DataSource,
    encoding: Encoding,
    dec: Decode,
    reader: Option<Box<dyn Read>>,
    /// First layer held in `window`.
    win_z0: usize,
    /// Bytes of layers `[win_z0, win_z0 + window.len() / layer)`.
    window: Vec<u8>,
}

impl StreamSource {
    /// A forward decoder over `src` (gzip, zlib or bzip2) of header `h`.
    pub fn new(h: &VolumeHeader, src: &DataSource, opts: &OpenOptions) -> Self {
        Self {
            src: src.clone(),
            encoding: h.encoding,
            dec: Decode::of(h, opts),
            reader: None,
            win_z0: 0,
            window: Vec::new(),
        }
    }
    fn restart(&mut self) -> Result<()> {
        let mut r = load::decoder(&self.src, self.encoding)?;
        let p = &self.src.path;
        let skipped = std::io::copy(&mut (&mut r).take(self.src.skip), &mut std::io::sink())
            .map_err(|e| load::corrupt(p, self.encoding.name(), e))?;
        if skipped < self.src.skip {
            return Err(VolumeError::Truncated {
                path: p.display().to_string(),
                expected: self.src.skip,
                actual: skipped,
            });
        }
        self.reader = Some(r);
        self.win_z0 = 0;
        self.window.clear();
        Ok(())
    }
}

impl SlabSource for StreamSource {
    fn dims(&self) -> [usize; 3] {
        self.dec.dims
    }
    fn spacing(&self) -> [f64; 3] {
        self.dec.spacing
    }
    fn name(&self) -> &str {
        &self.dec.name
    }
    fn voxel_type(&self) -> VoxelType {
        self.dec.voxel_type
    }
    fn kind(&self) -> &'static str {
        match self.encoding {
            Encoding::Gzip => "gzip stream",
            Encoding::Zlib => "zlib stream",
            _ => "bzip2 stream",
        }
    }
    fn in_core(&self) -> bool {
        false
    }
    fn read_layers(&mut self, z0: usize, z1: usize) -> Result<Volume> {
        let lb = self.dec.layer_bytes();
        if self.reader.is_none() || z0 < self.win_z0 {
            self.restart()?;
        }
        // Drop the layers before z0.
        let have_end = self.win_z0 + self.window.len() / lb;
        let drop = z0.min(have_end) - self.win_z0;
        self.window.drain(..drop * lb);
        self.win_z0 += drop;
        // Skip layers between the window and z0 (a caller that jumps forward).
        let p = self.src.path.clone();
        let what = self.encoding.name();
        let r = self.reader.as_mut().expect("reader opened above");
        if self.win_z0 < z0 {
            let gap = ((z0 - self.win_z0) * lb) as u64;
            let n = std::io::copy(&mut r.take(gap), &mut std::io::sink())
                .map_err(|e| load::corrupt(&p, what, e))?;
            if n < gap {
                return Err(truncated(&self.dec, self.win_z0 * lb + n as usize));
            }
            self.win_z0 = z0;
        }
        let want = (z1 - self.win_z0) * lb;
        let have = self.window.len();
        if want > have {
            self.window.resize(want, 0);
            let mut filled = have;
            while filled < want {
                match r.read(&mut self.window[filled..want]) {
                    Ok(0) => {
                        return Err(truncated(&self.dec, self.win_z0 * lb + filled));
                    }
                    Ok(n) => filled += n,
                    Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                    Err(e) => return Err(load::corrupt(&p, what, e)),
                }
            }
            if z1 == self.dec.dims[2] && self.src.exact {
                let mut one = [0u8; 1];
                if matches!(r.read(&mut one), Ok(n) if n > 0) {
                    return Err(VolumeError::SizeMismatch {
                        path: self.dec.name.clone(),
                        expected: (self.dec.dims[2] * lb) as u64,
                        actual: (self.dec.dims[2] * lb + 1) as u64,
                        hint: "the decompressed stream is longer than dims × type; check dims and voxel type".into(),
                    });
                }
            }
        }
        let off = (z0 - self.win_z0) * lb;
        self.dec
            .slab(&self.window[off..off + (z1 - z0) * lb], z0, z1 - z0)
    }
}

fn truncated(d: &Decode, got: usize) -> VolumeError {
    VolumeError::Truncated {
        path: d.name.clone(),
        expected: (d.dims[2] * d.layer_bytes()) as u64,
        actual: got as u64,
    }
}

/// Why a header's data cannot be streamed (`None`: it can).
pub fn why_not_streamed(h: &VolumeHeader) -> Option<&'static str> {
    if h.format == FileFormat::Dicom {
        return Some("DICOM pixel data is decoded per file");
    }
    if h.steps != 1 {
        return Some("4D files are read as a series");
    }
    if h.sources.len() != 1 {
        return Some("data in several files");
    }
    match h.encoding {
        Encoding::Raw => None,
        Encoding::Gzip | Encoding::Zlib | Encoding::Bzip2 if !h.sources[0].from_end => None,
        Encoding::Gzip | Encoding::Zlib | Encoding::Bzip2 => {
            Some("compressed data located from the end of the stream")
        }
        Encoding::Ascii => Some("ASCII voxel data"),
        Encoding::Dicom => Some("DICOM pixel data is decoded per file"),
        Encoding::Zarr => None,
    }
}

/// Opens `path` as a slab source: streamed where the format allows (see the module docs), else
/// loaded in core.
///
/// # Errors
/// As [`super::open`] for files loaded in core; header and size errors for streamed ones.
pub fn open_slabs(path: &Path, opts: &OpenOptions) -> Result<Box<dyn SlabSource>> {
    let h = super::probe(path, opts)?;
    if why_not_streamed(&h).is_none() {
        let src = &h.sources[0];
        return Ok(match h.encoding {
            Encoding::Raw => Box::new(MmapSource::open(&h, src, opts)?),
            Encoding::Zarr => Box::new(super::zarr::ZarrSource::open(&h, opts)?),
            _ => Box::new(StreamSource::new(&h, src, opts)),
        });
    }
    Ok(Box::new(OwnedSource(super::open(path, opts)?)))
}
