//! Headerless raw volumes (`.raw`, `.raw.gz`): the layout comes from outside the file.
//!
//! Precedence, first match wins:
//! 1. [`OpenOptions::raw`] (the command line's `--dims/--type/--endian`);
//! 2. a sidecar JSON `<file>.json` (e.g. `a.raw.json`), then `<stem>.json` (`a.json`):
//!    `{"dims":[x,y,z],"type":"uint16","endian":"little","spacing":[sx,sy,sz],"header_bytes":0}`
//!    (`endian` required for multi-byte types; `spacing` default 1; `header_bytes` default 0);
//! 3. the naming convention `name_XxYxZ_type[le|be].raw[.gz]`, e.g.
//!    `headsq_64x64x93_int16le.raw`, `neghip_66x66x66_uint8.raw` (spacing 1; `le`/`be`
//!    required for multi-byte types).
//!
//! The file (after `header_bytes`) must hold exactly dims × type bytes; `.gz` files are
//! decompressed in bounded chunks and must decompress to exactly that size.

use std::path::{Path, PathBuf};

use super::header::{
    check_spacing, checked_bytes, DataSource, Encoding, Endian, FileFormat, OpenOptions, RawSpec,
    VolumeHeader,
};
use super::{Result, VolumeError, VoxelType};

/// Parses a voxel type name as used on the command line, in sidecars and in raw file names:
/// `uint8 int8 uint16 int16 uint32 int32 float32 float64`, also `u8 … f64`, `float`,
/// `double`, `uchar`, `char`, `ushort`, `short`, `uint`, `int`.
pub fn parse_voxel_type(s: &str) -> Option<VoxelType> {
    Some(match s.trim().to_ascii_lowercase().as_str() {
        "uint8" | "u8" | "uchar" => VoxelType::U8,
        "int8" | "i8" | "char" => VoxelType::I8,
        "uint16" | "u16" | "ushort" => VoxelType::U16,
        "int16" | "i16" | "short" => VoxelType::I16,
        "uint32" | "u32" | "uint" => VoxelType::U32,
        "int32" | "i32" | "int" => VoxelType::I32,
        "float32" | "f32" | "float" => VoxelType::F32,
        "float64" | "f64" | "double" => VoxelType::F64,
        _ => return None,
    })
}

/// Parses `little`/`le`/`big`/`be`.
pub fn parse_endian(s: &str) -> Option<Endian> {
    match s.trim().to_ascii_lowercase().as_str() {
        "little" | "le" => Some(Endian::Little),
        "big" | "be" => Some(Endian::Big),
        _ => None,
    }
}

/// Parses a command-line triple of positive integers: `64,64,93`, `64x64x93` or `64 64 93`.
pub fn parse_dims_arg(s: &str) -> Option<[usize; 3]> {
    let v: Vec<usize> = s
        .split([',', 'x', 'X', ' '])
        .filter(|t| !t.is_empty())
        .map(|t| t.trim().parse::<usize>().ok().filter(|&d| d > 0))
        .collect::<Option<Vec<_>>>()?;
    <[usize; 3]>::try_from(v).ok()
}

/// Parses a command-line spacing: `3.2,3.2,1.5` (or space-separated); each finite and > 0.
/// A single number means isotropic spacing.
pub fn parse_spacing_arg(s: &str) -> Option<[f64; 3]> {
    let v: Vec<f64> = s
        .split([',', ' '])
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.trim()
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && *x > 0.0)
        })
        .collect::<Option<Vec<_>>>()?;
    match v.len() {
        1 => Some([v[0]; 3]),
        3 => Some([v[0], v[1], v[2]]),
        _ => None,
    }
}

/// The file name without `.gz` and without its last extension (`a.raw.gz` → `a`).
fn stem_of(path: &Path) -> Option<String> {
    let name = path.file_name()?.to_str()?;
    let name = name
        .strip_suffix(".gz")
        .or_else(|| name.strip_suffix(".GZ"))
        .unwrap_or(name);
    Some(match name.rfind('.') {
        Some(i) if i > 0 => name[..i].to_string(),
        _ => name.to_string(),
    })
}

/// Parses the `name_XxYxZ_type[le|be]` convention from a file name.
///
/// `Ok(None)`: the name does not follow it. `Err`: it follows it halfway (names a
/// multi-byte type without byte order).
pub fn parse_name_convention(path: &Path) -> Result<Option<RawSpec>> {
    let Some(stem) = stem_of(path) else {
        return Ok(None);
    };
    let parts: Vec<&str> = stem.split('_').collect();
    if parts.len() < 2 {
        return Ok(None);
    }
    let (dims_s, type_s) = (
        parts[parts.len() - 2],
        parts[parts.len() - 1].to_ascii_lowercase(),
    );
    let dims: Vec<usize> = match dims_s
        .split(['x', 'X'])
        .map(|t| t.parse::<usize>())
        .collect()
    {
        Ok(d) => d,
        Err(_) => return Ok(None),
    };
    if dims.len() != 3 {
        return Ok(None);
    }
    let (ty, endian) = if let Some(t) = parse_voxel_type(&type_s) {
        (t, None)
    } else if let Some(t) = type_s.strip_suffix("le").and_then(parse_voxel_type) {
        (t, Some(Endian::Little))
    } else if let Some(t) = type_s.strip_suffix("be").and_then(parse_voxel_type) {
        (t, Some(Endian::Big))
    } else {
        return Ok(None);
    };
    let name = path.display().to_string();
    if dims.contains(&0) {
        return Err(VolumeError::format(
            name,
            format!("file name: dims {dims_s} contain 0; every axis needs at least 1 voxel"),
        ));
    }
    let endian = match endian {
        Some(e) => e,
        None if ty.size() == 1 => Endian::Little,
        None => {
            return Err(VolumeError::format(
                name,
                format!(
                    "file name: type `{type_s}` has no byte order; rename to `…_{type_s}le` or \
                     `…_{type_s}be`, or give the layout in a sidecar JSON or on the command line"
                ),
            ))
        }
    };
    Ok(Some(RawSpec::new([dims[0], dims[1], dims[2]], ty, endian)))
}

/// The sidecar JSON of a raw file.
#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct Sidecar {
    dims: [u64; 3],
    #[serde(rename = "type")]
    ty: String,
    endian: Option<String>,
    spacing: Option<[f64; 3]>,
    header_bytes: Option<u64>,
}

/// Sidecar candidates in precedence order.
fn sidecars(path: &Path) -> Vec<PathBuf> {
    let mut v = Vec::new();
    if let Some(name) = path.file_name().and_then(|n| n.to_str()) {
        v.push(path.with_file_name(format!("{name}.json")));
    }
    if let Some(stem) = stem_of(path) {
        let p = path.with_file_name(format!("{stem}.json"));
        if !v.contains(&p) {
            v.push(p);
        }
    }
    v
}

/// Reads a sidecar JSON into a [`RawSpec`].
pub fn read_sidecar(json: &Path) -> Result<RawSpec> {
    let name = json.display().to_string();
    let text = std::fs::read(json).map_err(|e| VolumeError::io(name.clone(), e))?;
    let help = r#"expected {"dims":[x,y,z],"type":"uint16","endian":"little","spacing":[1,1,1],"header_bytes":0}"#;
    let sc: Sidecar = serde_json::from_slice(&text)
        .map_err(|e| VolumeError::format(name.clone(), format!("raw sidecar: {e}; {help}")))?;
    let ty = parse_voxel_type(&sc.ty).ok_or_else(|| {
        VolumeError::format(
            name.clone(),
            format!(
                "field `type`: unknown voxel type `{}`; use one of uint8 int8 uint16 int16 uint32 int32 float32 float64",
                sc.ty
            ),
        )
    })?;
    let endian = match sc.endian.as_deref() {
        Some(e) => parse_endian(e).ok_or_else(|| {
            VolumeError::format(
                name.clone(),
                format!("field `endian`: `{e}` is neither `little` nor `big`"),
            )
        })?,
        None if ty.size() == 1 => Endian::Little,
        None => {
            return Err(VolumeError::format(
                name,
                format!(
                    "field `endian` is missing; {} voxels need \"endian\": \"little\" or \"big\"",
                    ty.name()
                ),
            ))
        }
    };
    let mut dims = [0usize; 3];
    for (d, &s) in dims.iter_mut().zip(sc.dims.iter()) {
        *d = usize::try_from(s)
            .map_err(|_| VolumeError::format(name.clone(), "field `dims`: too large"))?;
    }
    Ok(RawSpec {
        dims,
        voxel_type: ty,
        endian,
        spacing: sc.spacing.unwrap_or([1.0; 3]),
        header_bytes: sc.header_bytes.unwrap_or(0),
    })
}

/// The raw layout of `path` by the precedence in the module docs.
fn find_spec(path: &Path, opts: &OpenOptions) -> Result<(RawSpec, String)> {
    if let Some(spec) = &opts.raw {
        return Ok((spec.clone(), "options".into()));
    }
    for sc in sidecars(path) {
        if sc.is_file() {
            let spec = read_sidecar(&sc)?;
            return Ok((spec, sc.display().to_string()));
        }
    }
    if let Some(spec) = parse_name_convention(path)? {
        return Ok((spec, "file name".into()));
    }
    Err(VolumeError::format(
        path.display().to_string(),
        "not NRRD, NIfTI, MetaImage or VTK, and no raw layout is known: give dims, type and \
         byte order on the command line (`--dims X,Y,Z --type int16 --endian little`), \
         or in a sidecar `<file>.json` {\"dims\":[x,y,z],\"type\":\"int16\",\"endian\":\"little\"}, \
         or name the file `name_XxYxZ_int16le.raw`",
    ))
}

/// Header of a raw file (layout from options, sidecar or name).
pub(crate) fn probe(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    let (spec, from) = find_spec(path, opts)?;
    let field = if from == "options" {
        "raw dims".to_string()
    } else {
        format!("dims (from {from})")
    };
    checked_bytes(path, &field, &spec.dims, spec.voxel_type.size())?;
    let spacing = match opts.spacing {
        Some(s) => check_spacing(path, "spacing (options)", s)?,
        None => check_spacing(path, &format!("spacing (from {from})"), spec.spacing)?,
    };
    let gz = path
        .file_name()
        .and_then(|n| n.to_str())
        .is_some_and(|n| n.to_ascii_lowercase().ends_with(".gz"));
    let mut src = DataSource::at(path, if gz { 0 } else { spec.header_bytes });
    if gz {
        src.skip = spec.header_bytes;
    }
    src.exact = true;
    Ok(VolumeHeader {
        path: path.to_path_buf(),
        format: FileFormat::Raw,
        dims: spec.dims,
        steps: 1,
        spacing,
        stored_type: spec.voxel_type,
        voxel_type: spec.voxel_type,
        endian: spec.endian,
        encoding: if gz { Encoding::Gzip } else { Encoding::Raw },
        sources: vec![src],
        scaling: None,
        field: None,
        time_spacing: None,
        detail: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn name_convention() {
        let s = parse_name_convention(Path::new("/d/headsq_64x64x93_int16le.raw"))
            .ok()
            .flatten();
        assert_eq!(
            s,
            Some(RawSpec::new([64, 64, 93], VoxelType::I16, Endian::Little))
        );
        let s = parse_name_convention(Path::new("engine_256x256x128_uint8.raw.gz"))
            .ok()
            .flatten();
        assert_eq!(
            s,
            Some(RawSpec::new([256, 256, 128], VoxelType::U8, Endian::Little))
        );
        let s = parse_name_convention(Path::new("theta_t0_83x83x10_float32be.raw"))
            .ok()
            .flatten();
        assert_eq!(
            s,
            Some(RawSpec::new([83, 83, 10], VoxelType::F32, Endian::Big))
        );
        assert!(parse_name_convention(Path::new("gs_u_t000.raw"))
            .ok()
            .flatten()
            .is_none());
        assert!(
            parse_name_convention(Path::new("orography_187x204_float32le.raw"))
                .ok()
                .flatten()
                .is_none()
        );
        assert!(parse_name_convention(Path::new("a_2x2x2_int16.raw")).is_err());
        assert!(parse_name_convention(Path::new("a_0x2x2_uint8.raw")).is_err());
        assert!(parse_name_convention(Path::new("a_2x2x2_complex.raw"))
            .ok()
            .flatten()
            .is_none());
    }

    #[test]
    fn cli_args() {
        assert_eq!(parse_dims_arg("64,64,93"), Some([64, 64, 93]));
        assert_eq!(parse_dims_arg("64x64x93"), Some([64, 64, 93]));
        assert_eq!(parse_dims_arg("64 64 93"), Some([64, 64, 93]));
        assert_eq!(parse_dims_arg("64,0,93"), None);
        assert_eq!(parse_dims_arg("64,64"), None);
        assert_eq!(parse_dims_arg("a,b,c"), None);
        assert_eq!(parse_spacing_arg("3.2,3.2,1.5"), Some([3.2, 3.2, 1.5]));
        assert_eq!(parse_spacing_arg("2"), Some([2.0; 3]));
        assert_eq!(parse_spacing_arg("1,-1,1"), None);
        assert_eq!(parse_spacing_arg("1,nan,1"), None);
        assert_eq!(parse_spacing_arg("1,1"), None);
    }

    #[test]
    fn type_names_round_trip() {
        for t in [
            VoxelType::U8,
            VoxelType::I8,
            VoxelType::U16,
            VoxelType::I16,
            VoxelType::U32,
            VoxelType::I32,
            VoxelType::F32,
            VoxelType::F64,
        ] {
            assert_eq!(parse_voxel_type(t.name()), Some(t));
        }
        assert_eq!(parse_voxel_type("int64"), None);
    }
}
