//! Entry points: [`probe`], [`open`], [`open_4d`], and format detection.
//!
//! Detection: an explicit [`OpenOptions::raw`] means raw; a folder with Zarr metadata is a
//! Zarr / OME-Zarr store, another folder a DICOM series; else
//! the file name decides (`.nrrd`/`.nhdr`, `.nii`/`.nii.gz`/`.hdr`, `.mhd`/`.mha`, `.vtk`,
//! `.dcm`, `.raw`/`.raw.gz`); else the first bytes (DICOM preamble, NRRD magic, VTK banner,
//! NIfTI-1/-2 `sizeof_hdr`, gzip holding a NIfTI header, MetaImage `NDims`/`ObjectType`
//! keys); else raw (sidecar or name convention).

use std::io::Read;
use std::path::Path;

use super::header::{FileFormat, OpenOptions, VolumeHeader};
use super::load as loader;
use super::{dicom, metaimage, nifti, nrrd, raw, vtk, zarr, Result, Volume, VolumeError};

/// Decides the format of `path`.
///
/// # Errors
/// I/O errors while sniffing a file whose name says nothing.
pub fn detect(path: &Path, opts: &OpenOptions) -> Result<FileFormat> {
    if opts.raw.is_some() {
        return Ok(FileFormat::Raw);
    }
    if path.is_dir() {
        if zarr::is_zarr(path) {
            return Ok(FileFormat::Zarr);
        }
        if dicom::folder_has_dicom(path) {
            return Ok(FileFormat::Dicom);
        }
        return Err(VolumeError::format(
            path.display().to_string(),
            "is a folder without DICOM files (none has `DICM` at byte 128) and without Zarr \
                metadata (zarr.json, .zarray); give a volume file, a folder holding one DICOM \
                series, or a Zarr / OME-Zarr store",
        ));
    }
    let lower = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let by_name = [
        (".nrrd", FileFormat::Nrrd),
        (".nhdr", FileFormat::Nrrd),
        (".nii", FileFormat::Nifti),
        (".nii.gz", FileFormat::Nifti),
        (".hdr", FileFormat::Nifti),
        (".mhd", FileFormat::MetaImage),
        (".mha", FileFormat::MetaImage),
        (".vtk", FileFormat::Vtk),
        (".dcm", FileFormat::Dicom),
        (".raw", FileFormat::Raw),
        (".raw.gz", FileFormat::Raw),
    ];
    if let Some((_, f)) = by_name.iter().find(|(ext, _)| lower.ends_with(ext)) {
        return Ok(*f);
    }
    let name = path.display().to_string();
    let mut head = Vec::new();
    std::fs::File::open(path)
        .and_then(|f| f.take(4096).read_to_end(&mut head))
        .map_err(|e| VolumeError::io(name.clone(), e))?;
    if let Some(what) = unsupported(&head) {
        return Err(VolumeError::format(name, what));
    }
    Ok(sniff(&head))
}

/// Formats recognized only to refuse them with a useful message.
fn unsupported(head: &[u8]) -> Option<&'static str> {
    let text = String::from_utf8_lossy(&head[..head.len().min(512)]);
    if text.trim_start().starts_with("<?xml") || text.contains("<VTKFile") {
        return Some(
            "is an XML file (VTK XML such as .vti?), which voxmix does not read; \
             convert it to .nrrd, .mha or legacy .vtk (e.g. ParaView: Save Data)",
        );
    }
    None
}

/// Format from the first bytes of a file (raw when nothing matches).
fn sniff(head: &[u8]) -> FileFormat {
    if dicom::has_preamble(head) {
        return FileFormat::Dicom;
    }
    if head.starts_with(b"NRRD000") {
        return FileFormat::Nrrd;
    }
    if head.starts_with(b"# vtk DataFile") {
        return FileFormat::Vtk;
    }
    if nifti::looks_like_nifti(head) {
        return FileFormat::Nifti;
    }
    if head.starts_with(&[0x1f, 0x8b]) {
        let mut dec = flate2::read::MultiGzDecoder::new(head);
        let mut four = [0u8; 4];
        if dec.read_exact(&mut four).is_ok() && nifti::looks_like_nifti(&four) {
            return FileFormat::Nifti;
        }
        return FileFormat::Raw;
    }
    if let Ok(text) = std::str::from_utf8(&head[..head.len().min(1024)]) {
        let meta = text.lines().any(|l| {
            let k = l.split('=').next().unwrap_or("").trim();
            k.eq_ignore_ascii_case("NDims") || k.eq_ignore_ascii_case("ObjectType")
        });
        if meta {
            return FileFormat::MetaImage;
        }
    }
    FileFormat::Raw
}

/// Reads only the header of `path`: dims, type, spacing, byte order, encoding and where
/// the data are — enough for `voxmix info` to report memory needs without loading.
///
/// # Errors
/// [`VolumeError`] naming the file and the field for every malformed header; missing files.
pub fn probe(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    match detect(path, opts)? {
        FileFormat::Raw => raw::probe(path, opts),
        FileFormat::Nrrd => nrrd::probe(path, opts),
        FileFormat::Nifti | FileFormat::Nifti2 => nifti::probe(path, opts),
        FileFormat::MetaImage => metaimage::probe(path, opts),
        FileFormat::Vtk => vtk::probe(path, opts),
        FileFormat::Dicom => dicom::probe(path, opts),
        FileFormat::Zarr => zarr::probe(path, opts),
    }
}

/// Loads the voxels of a probed header: one [`Volume`] per step.
///
/// # Errors
/// See [`open`].
pub fn load(header: &VolumeHeader, opts: &OpenOptions) -> Result<Vec<Volume>> {
    loader::load(header, opts)
}

/// Opens a single 3D volume (docs/formats.md).
///
/// # Errors
/// Everything [`probe`] reports, a 4D file with more than one step (use [`open_4d`]),
/// [`VolumeError::TooLarge`] above `opts.max_bytes`, [`VolumeError::Truncated`] /
/// [`VolumeError::SizeMismatch`] when data and header disagree, [`VolumeError::NonFinite`]
/// for NaN/Inf voxels, and I/O or decompression errors naming the file.
pub fn open(path: &Path, opts: &OpenOptions) -> Result<Volume> {
    let h = probe(path, opts)?;
    if h.steps > 1 {
        return Err(VolumeError::format(
            path.display().to_string(),
            format!(
                "is a 4D series of {} volumes of {}×{}×{}; open it as a time series \
                 (volume::open_4d), or extract one volume",
                h.steps, h.dims[0], h.dims[1], h.dims[2]
            ),
        ));
    }
    let mut v = loader::load(&h, opts)?;
    let mut v = v
        .pop()
        .ok_or_else(|| VolumeError::format(path.display().to_string(), "holds no volume"))?;
    if let Some(m) = &opts.mask {
        super::mask::apply_mask_file(&mut v, m, opts)?;
    }
    Ok(v)
}

/// A 3-vector field read from a file: `values` holds the three components of each grid
/// point, x fastest (`3·nx·ny·nz` numbers, as f64).
#[derive(Clone, Debug)]
pub struct VectorData {
    /// Grid points along x, y, z.
    pub dims: [usize; 3],
    /// Grid spacing (world units).
    pub spacing: [f64; 3],
    /// The components, point by point.
    pub values: Vec<f64>,
    /// The field's name in the file.
    pub field: String,
    /// The file, for messages.
    pub source: String,
}

/// Opens a 3-vector field, the input of the flow quantities (docs/features.md#flow-quantities,
/// docs/formats.md#vector-fields): a legacy VTK file's `POINT_DATA VECTORS` (the one named by
/// `opts.field`, else the first), a NRRD file of sizes 3 X Y Z, or a NIfTI file with three
/// component volumes (`dim[5]` = 3 or `dim[4]` = 3). NRRD and NIfTI hold one unnamed field,
/// called `vectors`.
///
/// # Errors
/// Files of another format, files without a 3-vector field, a field name other than
/// `vectors` for NRRD/NIfTI, and everything [`open`] reports.
pub fn open_vectors(path: &Path, opts: &OpenOptions) -> Result<VectorData> {
    let name = path.display().to_string();
    let format = detect(path, opts)?;
    let unnamed = || -> Result<String> {
        match opts.field.as_deref() {
            None | Some("vectors") => Ok("vectors".into()),
            Some(f) => Err(VolumeError::format(
                name.clone(),
                format!(
                    "holds one unnamed vector field (called `vectors`), not `{f}`; leave the field name out"
                ),
            )),
        }
    };
    let (dims, spacing, values, field) = match format {
        FileFormat::Vtk | FileFormat::Nrrd => {
            let (h, field) = if format == FileFormat::Vtk {
                let h = vtk::probe_vectors(path, opts)?;
                let f = h.field.clone().unwrap_or_default();
                (h, f)
            } else {
                (super::nrrd::probe_vectors(path, opts)?, unnamed()?)
            };
            let mut v = loader::load(&h, opts)?;
            let v = v
                .pop()
                .ok_or_else(|| VolumeError::format(name.clone(), "holds no vectors"))?;
            let values = (0..v.len()).map(|i| v.value_f64(i)).collect();
            ([h.dims[0] / 3, h.dims[1], h.dims[2]], h.spacing, values, field)
        }
        FileFormat::Nifti => {
            let h = super::nifti::probe_vectors(path, opts)?;
            let field = unnamed()?;
            let comps = loader::load(&h, opts)?;
            if comps.len() != 3 {
                return Err(VolumeError::format(name, "holds no three component volumes"));
            }
            let n = comps[0].len();
            let mut values = Vec::with_capacity(3 * n);
            for i in 0..n {
                for c in &comps {
                    values.push(c.value_f64(i));
                }
            }
            (h.dims, h.spacing, values, field)
        }
        _ => {
            return Err(VolumeError::format(
                name,
                "vector fields are read from legacy VTK (`POINT_DATA` `VECTORS`), NRRD (sizes 3 X Y Z) \
                 and NIfTI (three component volumes); convert the velocity field to one of these",
            ))
        }
    };
    Ok(VectorData {
        dims,
        spacing,
        values,
        field,
        source: name,
    })
}

/// Opens component `n` of a multi-component NRRD (sizes C X Y Z, the components fastest;
/// docs/formats.md#vector-fields) as a scalar volume: `value:N` of a feature-space axis.
///
/// # Errors
/// Files of another format or without a component axis, `n` ≥ C, and everything [`open`]
/// reports.
pub fn open_component(path: &Path, opts: &OpenOptions, n: usize) -> Result<Volume> {
    let name = path.display().to_string();
    if detect(path, opts)? != FileFormat::Nrrd {
        return Err(VolumeError::format(
            name,
            "components are read from NRRD files of sizes C X Y Z",
        ));
    }
    let (h, c) = super::nrrd::probe_components(path, opts)?;
    if n >= c {
        return Err(VolumeError::format(
            name,
            format!(
                "has {c} components per point (0..{}); component {n} does not exist",
                c - 1
            ),
        ));
    }
    let mut v = loader::load(&h, opts)?;
    let all = v
        .pop()
        .ok_or_else(|| VolumeError::format(name.clone(), "holds no data"))?;
    let dims = [h.dims[0] / c, h.dims[1], h.dims[2]];
    let values: Vec<f64> = (0..dims[0] * dims[1] * dims[2])
        .map(|i| all.value_f64(i * c + n))
        .collect();
    let mut out = Volume {
        dims,
        spacing: h.spacing,
        data: super::VoxelData::F64(values),
        source: format!("{name}[component {n}]"),
    };
    if let Some(m) = &opts.mask {
        super::mask::apply_mask(&mut out, &super::mask::open_mask(m, opts)?)?;
    }
    Ok(out)
}

/// Opens a 4D file (NIfTI `dim[4]`, NRRD `dimension: 4`, MetaImage `NDims = 4`, a DICOM
/// folder or multi-frame object with temporal positions) as a series of equal 3D volumes, in
/// time order; a 3D file gives a series of one.
///
/// # Errors
/// As [`open`].
pub fn open_4d(path: &Path, opts: &OpenOptions) -> Result<Vec<Volume>> {
    let h = probe(path, opts)?;
    let mut vols = loader::load(&h, opts)?;
    if let Some(m) = &opts.mask {
        let mask = super::mask::open_mask(m, opts)?;
        for v in &mut vols {
            super::mask::apply_mask(v, &mask)?;
        }
    }
    Ok(vols)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sniffing() {
        assert_eq!(sniff(b"NRRD0004\ntype: float\n"), FileFormat::Nrrd);
        assert_eq!(sniff(b"# vtk DataFile Version 3.0\n"), FileFormat::Vtk);
        assert_eq!(sniff(&348i32.to_le_bytes()), FileFormat::Nifti);
        assert_eq!(
            sniff(b"ObjectType = Image\nNDims = 3\n"),
            FileFormat::MetaImage
        );
        assert_eq!(sniff(b"\x00\x01\x02"), FileFormat::Raw);
        assert_eq!(sniff(b""), FileFormat::Raw);
        assert_eq!(sniff(&[0x1f, 0x8b, 0, 0]), FileFormat::Raw);
        assert!(unsupported(b"<?xml version=\"1.0\"?>\n<VTKFile").is_some());
        let mut dcm = vec![0u8; 128];
        dcm.extend_from_slice(b"DICM");
        assert_eq!(sniff(&dcm), FileFormat::Dicom);
        assert!(unsupported(b"NRRD0004").is_none());
    }
}
