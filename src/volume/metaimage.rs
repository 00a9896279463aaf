//! MetaImage reader (`.mhd` + data file, `.mha` with `ElementDataFile = LOCAL`), after
//! ITK's MetaIO (<https://itk.org/Wiki/ITK/MetaIO/Documentation>).
//!
//! Fields: `NDims` (3, or 4 for a series), `DimSize`, `ElementType` (`MET_UCHAR`,
//! `MET_CHAR`, `MET_USHORT`, `MET_SHORT`, `MET_UINT`, `MET_INT`, `MET_FLOAT`,
//! `MET_DOUBLE`), `ElementSpacing` (else `ElementSize`, else 1),
//! `BinaryDataByteOrderMSB` / `ElementByteOrderMSB`, `CompressedData` (zlib),
//! `BinaryData = False` (ASCII), `HeaderSize` (−1 = data at the end of the file),
//! `ElementNumberOfChannels` (must be 1), and `ElementDataFile` (must be the last field:
//! `LOCAL`, a file relative to the header, a printf pattern `slice%03d.raw 1 93 1`, or
//! `LIST` followed by one file per line). Keys are matched case-insensitively.

use std::collections::HashMap;
use std::path::Path;

use super::header::{
    check_spacing, checked_bytes, DataSource, Encoding, Endian, FileFormat, OpenOptions,
    VolumeHeader,
};
use super::text::{expand_pattern, parse_dims, parse_floats, resolve_relative, HeaderLines};
use super::{Result, VolumeError, VoxelType};

fn parse_type(s: &str) -> std::result::Result<VoxelType, String> {
    Ok(match s.trim().to_ascii_uppercase().as_str() {
        "MET_UCHAR" => VoxelType::U8,
        "MET_CHAR" => VoxelType::I8,
        "MET_USHORT" => VoxelType::U16,
        "MET_SHORT" => VoxelType::I16,
        "MET_UINT" => VoxelType::U32,
        "MET_INT" => VoxelType::I32,
        "MET_FLOAT" => VoxelType::F32,
        "MET_DOUBLE" => VoxelType::F64,
        t => {
            return Err(format!(
                "`{t}` is not supported; use MET_UCHAR, MET_CHAR, MET_USHORT, MET_SHORT, MET_UINT, \
                 MET_INT, MET_FLOAT or MET_DOUBLE"
            ))
        }
    })
}

fn parse_bool(path: &Path, key: &str, v: &str) -> Result<bool> {
    match v.trim().to_ascii_lowercase().as_str() {
        "true" | "1" => Ok(true),
        "false" | "0" => Ok(false),
        _ => Err(VolumeError::format(
            path.display().to_string(),
            format!("field `{key}`: `{}` is neither True nor False", v.trim()),
        )),
    }
}

/// Reads the header of a MetaImage file.
pub(crate) fn probe(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    let name = path.display().to_string();
    let err = |what: String| VolumeError::format(name.clone(), what);
    let mut lines = HeaderLines::open(path)?;
    let mut f: HashMap<String, String> = HashMap::new();
    let mut data_file: Option<String> = None;
    let mut list: Vec<String> = Vec::new();
    while let Some(line) = lines.next_line()? {
        if line.trim().is_empty() {
            continue;
        }
        let Some((k, v)) = line.split_once('=') else {
            return Err(err(format!(
                "header line {} `{}` is not `Key = Value`; this is not a MetaImage header",
                lines.line_no,
                line.chars().take(60).collect::<String>()
            )));
        };
        let key = k.trim().to_ascii_lowercase();
        if key == "elementdatafile" {
            let v = v.trim().to_string();
            if v.starts_with("LIST") {
                while let Some(l) = lines.next_line()? {
                    if !l.trim().is_empty() {
                        list.push(l.trim().to_string());
                    }
                }
            }
            data_file = Some(v);
            break;
        }
        f.insert(key, v.trim().to_string());
    }
    let data_at = lines.pos();
    let data_file = data_file.ok_or_else(|| {
        err("no `ElementDataFile` field: a MetaImage header ends with `ElementDataFile = LOCAL` or a file name".into())
    })?;
    let get = |k: &str| f.get(k).map(|s| s.as_str());
    if let Some(o) = get("objecttype") {
        if !o.eq_ignore_ascii_case("image") {
            return Err(err(format!(
                "field `ObjectType`: `{o}`; only Image objects are volumes"
            )));
        }
    }
    let nd: usize = get("ndims")
        .ok_or_else(|| err("required field `NDims` is missing".into()))?
        .parse()
        .map_err(|_| {
            err(format!(
                "field `NDims`: `{}` is not an integer",
                get("ndims").unwrap_or("")
            ))
        })?;
    if nd != 3 && nd != 4 {
        return Err(err(format!(
            "field `NDims`: {nd}; voxmix reads 3D volumes (NDims = 3) and series (NDims = 4)"
        )));
    }
    let hint = if nd == 3 {
        "a 3D volume needs x y z"
    } else {
        "a 4D series needs x y z t"
    };
    let dims = parse_dims(
        path,
        "DimSize",
        get("dimsize").ok_or_else(|| err("required field `DimSize` is missing".into()))?,
        nd,
        hint,
    )?;
    if let Some(c) = get("elementnumberofchannels") {
        if c.trim() != "1" {
            return Err(err(format!(
                "field `ElementNumberOfChannels`: {c}; voxmix reads scalar volumes (1 channel)"
            )));
        }
    }
    let stored_type = parse_type(
        get("elementtype").ok_or_else(|| err("required field `ElementType` is missing".into()))?,
    )
    .map_err(|m| err(format!("field `ElementType`: {m}")))?;
    checked_bytes(path, "DimSize", &dims, stored_type.size())?;
    let msb = match (get("binarydatabyteordermsb"), get("elementbyteordermsb")) {
        (Some(v), _) => parse_bool(path, "BinaryDataByteOrderMSB", v)?,
        (None, Some(v)) => parse_bool(path, "ElementByteOrderMSB", v)?,
        (None, None) => false,
    };
    let compressed = match get("compresseddata") {
        Some(v) => parse_bool(path, "CompressedData", v)?,
        None => false,
    };
    let binary = match get("binarydata") {
        Some(v) => parse_bool(path, "BinaryData", v)?,
        None => true,
    };
    let encoding = match (binary, compressed) {
        (false, _) => Encoding::Ascii,
        (true, true) => Encoding::Zlib,
        (true, false) => Encoding::Raw,
    };
    let sp = match (get("elementspacing"), get("elementsize")) {
        (Some(v), _) => Some((
            parse_floats(path, "ElementSpacing", v, 3)?,
            "ElementSpacing",
        )),
        (None, Some(v)) => Some((parse_floats(path, "ElementSize", v, 3)?, "ElementSize")),
        (None, None) => None,
    };
    let spacing = match (opts.spacing, sp) {
        (Some(s), _) => check_spacing(path, "spacing (options)", s)?,
        (None, Some((v, k))) => check_spacing(path, k, [v[0], v[1], v[2]])?,
        (None, None) => [1.0; 3],
    };
    let header_size: i64 = match get("headersize") {
        None => 0,
        Some(v) => v
            .parse::<i64>()
            .ok()
            .filter(|&x| x >= -1)
            .ok_or_else(|| err(format!("field `HeaderSize`: `{v}` is not an integer ≥ -1")))?,
    };
    if header_size == -1 && encoding != Encoding::Raw {
        return Err(err(
            "field `HeaderSize`: -1 (data at the end) works only for uncompressed binary data"
                .into(),
        ));
    }
    let mk = |p: &Path, at: u64, exact: bool| {
        let mut s = DataSource::at(p, at + header_size.max(0) as u64);
        s.from_end = header_size == -1;
        s.exact = exact;
        s
    };
    let sources = if data_file.eq_ignore_ascii_case("LOCAL") {
        vec![mk(path, data_at, false)]
    } else if data_file.starts_with("LIST") {
        if list.is_empty() {
            return Err(err("field `ElementDataFile`: LIST names no files".into()));
        }
        list.iter()
            .map(|n| mk(&resolve_relative(path, n), 0, true))
            .collect()
    } else if let Some(names) = expand_pattern(path, "ElementDataFile", &data_file)? {
        names
            .iter()
            .map(|n| mk(&resolve_relative(path, n), 0, true))
            .collect()
    } else {
        vec![mk(&resolve_relative(path, &data_file), 0, true)]
    };
    Ok(VolumeHeader {
        path: path.to_path_buf(),
        format: FileFormat::MetaImage,
        dims: [dims[0], dims[1], dims[2]],
        steps: if nd == 4 { dims[3] } else { 1 },
        spacing,
        stored_type,
        voxel_type: stored_type,
        endian: if msb { Endian::Big } else { Endian::Little },
        encoding,
        sources,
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
    fn met_types() {
        assert_eq!(parse_type("MET_UCHAR"), Ok(VoxelType::U8));
        assert_eq!(parse_type("met_double"), Ok(VoxelType::F64));
        assert!(parse_type("MET_LONG_LONG").is_err());
    }
}
