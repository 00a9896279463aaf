//! NRRD reader (`.nrrd` attached and `.nhdr` detached headers), after the teem NRRD0005
//! format definition (<https://teem.sourceforge.net/nrrd/format.html>).
//!
//! Supported: `dimension` 3 (and 4 for series: the 4th axis is time unless `kinds` marks
//! axis 0 as a component axis), `type` (all C and stdint spellings of the 8 types),
//! `sizes`, `endian`, `encoding` raw / gzip (`gz`) / bzip2 (`bz2`) / ascii (`text`, `txt`), `spacings` or
//! `space directions` (the vector norms are the spacings; these win when both are given),
//! `data file` / `datafile` (one file relative to the header, a printf pattern
//! `name%03d 1 93 1`, or `LIST`), `byte skip` (−1 = data at the end of the file, or of the
//! decoded stream for gzip and bzip2; otherwise for gzip and bzip2 it is skipped after decompression) and `line skip`. For 4D files the
//! time axis's `spacings` entry is the time spacing.
//! Without `spacings` and `space directions` the spacing is 1. Negative, zero or NaN
//! spacings of the three space axes are errors (override with [`OpenOptions::spacing`]).
//!
//! # Limitations
//! `hex` and `zrl` encodings, `block` and 64-bit types, and multi-component axes are
//! refused with an error that says how to convert the file.

use std::collections::HashMap;
use std::path::Path;

use super::header::{
    check_spacing, checked_bytes, DataSource, Encoding, Endian, FileFormat, OpenOptions,
    TimeSpacing, VolumeHeader,
};
use super::text::{expand_pattern, parse_dims, resolve_relative, HeaderLines};
use super::{Result, VolumeError, VoxelType};

/// NRRD type spellings → voxel type; `Err` with a message for known-unsupported ones.
fn parse_type(s: &str) -> std::result::Result<VoxelType, String> {
    let t = s.trim().to_ascii_lowercase();
    Ok(match t.as_str() {
        "signed char" | "int8" | "int8_t" => VoxelType::I8,
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => VoxelType::U8,
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => VoxelType::I16,
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => VoxelType::U16,
        "int" | "signed int" | "int32" | "int32_t" => VoxelType::I32,
        "uint" | "unsigned int" | "uint32" | "uint32_t" => VoxelType::U32,
        "float" => VoxelType::F32,
        "double" => VoxelType::F64,
        "longlong" | "long long" | "long long int" | "signed long long" | "signed long long int" | "int64"
        | "int64_t" | "ulonglong" | "unsigned long long" | "unsigned long long int" | "uint64" | "uint64_t" => {
            return Err(format!(
                "64-bit integer voxels (`{t}`) are not supported; convert to int32 or double \
                 (e.g. `unu convert -t double`)"
            ))
        }
        "block" => return Err("`block` voxels are not scalars; voxmix reads scalar volumes".into()),
        _ => {
            return Err(format!(
                "unknown type `{t}`; use one of uchar, signed char, ushort, short, uint, int, float, double"
            ))
        }
    })
}

/// Kinds of axes that are components, not space or time.
fn is_component_kind(k: &str) -> bool {
    let k = k.to_ascii_lowercase();
    !matches!(
        k.as_str(),
        "domain" | "space" | "time" | "???" | "none" | "list"
    )
}

/// Parses `space directions`: one `(a,b,c)` or `none` per axis; returns norms (`None` for
/// `none`).
fn parse_directions(path: &Path, value: &str, dim: usize) -> Result<Vec<Option<f64>>> {
    let bad = |why: &str| {
        VolumeError::format(
            path.display().to_string(),
            format!("field `space directions`: {why} in `{}`; expected {dim} entries like (1,0,0) or none", value.trim()),
        )
    };
    let mut out = Vec::new();
    let mut rest = value.trim();
    while !rest.is_empty() {
        if let Some(r) = rest.strip_prefix("none") {
            out.push(None);
            rest = r.trim_start();
        } else if let Some(r) = rest.strip_prefix('(') {
            let end = r.find(')').ok_or_else(|| bad("unclosed parenthesis"))?;
            let comps: std::result::Result<Vec<f64>, _> = r[..end]
                .split(',')
                .map(|c| c.trim().parse::<f64>())
                .collect();
            let comps = comps.map_err(|_| bad("a non-numeric component"))?;
            if comps.is_empty() || comps.len() > 3 {
                return Err(bad("a vector with other than 1 to 3 components"));
            }
            out.push(Some(comps.iter().map(|c| c * c).sum::<f64>().sqrt()));
            rest = r[end + 1..].trim_start();
        } else {
            return Err(bad("an entry that is neither (…) nor none"));
        }
    }
    if out.len() != dim {
        return Err(bad(&format!("{} entries for {dim} axes", out.len())));
    }
    Ok(out)
}

/// Reads the header of a NRRD file.
pub(crate) fn probe(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    probe_as(path, opts, false)
}

/// The header of a NRRD 3-vector field (docs/formats.md#vector-fields): `dimension: 4`,
/// `sizes: 3 X Y Z`, the components fastest (`kinds` of axis 0 a component kind or absent).
/// The header's x size is 3·X: the components interleaved as one scalar row per point.
pub(crate) fn probe_vectors(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    let (h, c) = probe_components(path, opts)?;
    if c != 3 {
        return Err(VolumeError::format(
            path.display().to_string(),
            format!("holds {c} components per point; a 3-vector field in NRRD has sizes 3 X Y Z (components fastest)"),
        ));
    }
    Ok(h)
}

/// The header of a multi-component NRRD (`dimension: 4`, `sizes: C X Y Z`, the components
/// fastest) and C: the header's x size is C·X, the components interleaved.
pub(crate) fn probe_components(path: &Path, opts: &OpenOptions) -> Result<(VolumeHeader, usize)> {
    let h = probe_as(path, opts, true)?;
    let c = h.steps;
    Ok((VolumeHeader { steps: 1, ..h }, c))
}

fn probe_as(path: &Path, opts: &OpenOptions, vectors: bool) -> Result<VolumeHeader> {
    let name = path.display().to_string();
    let err = |what: String| VolumeError::format(name.clone(), what);
    let mut lines = HeaderLines::open(path)?;
    let magic = lines.next_line()?.unwrap_or_default();
    if !magic.starts_with("NRRD000") {
        return Err(err(format!(
            "does not start with the NRRD magic `NRRD000x` (found `{}`); this is not a NRRD file",
            magic.chars().take(20).collect::<String>()
        )));
    }
    let mut fields: HashMap<String, String> = HashMap::new();
    let mut list_files: Option<Vec<String>> = None;
    let mut attached_at: Option<u64> = None;
    while let Some(line) = lines.next_line()? {
        if line.is_empty() {
            attached_at = Some(lines.pos());
            break;
        }
        if line.starts_with('#') || line.contains(":=") {
            continue;
        }
        let Some((k, v)) = line.split_once(": ") else {
            return Err(err(format!(
                "header line {} `{}` is neither `field: value`, `key:=value` nor a # comment",
                lines.line_no,
                line.chars().take(60).collect::<String>()
            )));
        };
        let key = k.trim().to_ascii_lowercase();
        let key = if key == "datafile" {
            "data file".to_string()
        } else {
            key
        };
        if key == "data file" && v.trim_start().starts_with("LIST") {
            // Every remaining line is a file name.
            let mut files = Vec::new();
            while let Some(l) = lines.next_line()? {
                if l.is_empty() {
                    break;
                }
                files.push(l.trim().to_string());
            }
            list_files = Some(files);
            break;
        }
        fields.insert(key, v.to_string());
    }
    let get = |k: &str| fields.get(k).map(|s| s.trim());
    let need = |k: &str| get(k).ok_or_else(|| err(format!("required field `{k}` is missing")));

    let dim: usize = need("dimension")?.parse().map_err(|_| {
        err(format!(
            "field `dimension`: `{}` is not an integer",
            get("dimension").unwrap_or("")
        ))
    })?;
    if dim != 3 && dim != 4 {
        return Err(err(format!(
            "field `dimension`: {dim}; voxmix reads 3D volumes (dimension 3) and series (dimension 4)"
        )));
    }
    let hint = if dim == 3 {
        "a 3D volume needs x y z"
    } else {
        "a 4D series needs x y z t"
    };
    let mut sizes = parse_dims(path, "sizes", need("sizes")?, dim, hint)?;
    // A vector field's component axis comes first; the space axes follow.
    let first_space = usize::from(vectors);
    if vectors && dim != 4 {
        return Err(err(format!(
            "fields `dimension`/`sizes`: {dim} axes of sizes {sizes:?}; a 3-vector field in NRRD has dimension 4 and sizes 3 X Y Z (components fastest)"
        )));
    }
    let components = if vectors { sizes[0] } else { 1 };
    if let Some(kinds) = get("kinds") {
        let ks: Vec<&str> = kinds.split_whitespace().collect();
        if let (true, Some(k)) = (vectors, ks.first()) {
            let k0 = k.to_ascii_lowercase();
            if !(is_component_kind(k) || matches!(k0.as_str(), "none" | "???" | "list")) {
                return Err(err(format!(
                    "field `kinds`: axis 0 is `{k}`, not a component axis; a multi-component NRRD has its components on axis 0 (e.g. `kinds: 3-vector domain domain domain`)"
                )));
            }
        }
        if let Some(k) = ks
            .iter()
            .skip(first_space)
            .take(3)
            .find(|k| is_component_kind(k))
        {
            return Err(err(format!(
                "field `kinds`: axis kind `{k}` marks a component axis; voxmix reads scalar volumes, and 3-vector fields of sizes 3 X Y Z through the flow quantities (--x magnitude, vorticity, q-criterion, lambda2): \
                 extract one component first (e.g. `unu slice -a 0 -p 0`)"
            )));
        }
    }
    let stored_type = parse_type(need("type")?).map_err(|m| err(format!("field `type`: {m}")))?;
    let encoding = match need("encoding")?.to_ascii_lowercase().as_str() {
        "raw" => Encoding::Raw,
        "gzip" | "gz" => Encoding::Gzip,
        "ascii" | "text" | "txt" => Encoding::Ascii,
        "bzip2" | "bz2" => Encoding::Bzip2,
        e @ ("hex" | "zrl") => {
            return Err(err(format!(
                "field `encoding`: `{e}` is not supported; re-save with raw, gzip or bzip2 encoding (`unu save -e gzip`)"
            )))
        }
        e => return Err(err(format!("field `encoding`: unknown encoding `{e}`; use raw, gzip or bzip2"))),
    };
    let endian = match get("endian") {
        Some(e) => match e.to_ascii_lowercase().as_str() {
            "little" => Endian::Little,
            "big" => Endian::Big,
            _ => {
                return Err(err(format!(
                    "field `endian`: `{e}` is neither `little` nor `big`"
                )))
            }
        },
        None if stored_type.size() == 1 || encoding == Encoding::Ascii => Endian::Little,
        None => {
            return Err(err(format!(
            "required field `endian` is missing; {} voxels need `endian: little` or `endian: big`",
            stored_type.name()
        )))
        }
    };
    checked_bytes(path, "sizes", &sizes, stored_type.size())?;

    let spacing_raw = if let Some(d) = get("space directions") {
        let norms = parse_directions(path, d, dim)?;
        let mut s = [0.0; 3];
        for (i, n) in norms.iter().skip(first_space).take(3).enumerate() {
            s[i] = n.ok_or_else(|| {
                err(format!(
                    "field `space directions`: axis {i} is `none`, but x, y, z are space axes"
                ))
            })?;
        }
        Some((s, "space directions"))
    } else if let Some(sp) = get("spacings") {
        let v = super::text::parse_floats(path, "spacings", sp, dim)?;
        let f = first_space;
        Some(([v[f], v[f + 1], v[f + 2]], "spacings"))
    } else {
        None
    };
    // The time axis: its `spacings` entry (NaN there means "not given").
    let time_spacing = if dim == 4 && !vectors {
        get("spacings")
            .and_then(|sp| super::text::parse_floats(path, "spacings", sp, dim).ok())
            .map(|v| v[3].abs())
            .filter(|t| t.is_finite() && *t > 0.0)
            .map(|value| TimeSpacing {
                value,
                seconds: None,
            })
    } else {
        None
    };
    let spacing = match (opts.spacing, spacing_raw) {
        (Some(s), _) => check_spacing(path, "spacing (options)", s)?,
        (None, Some((s, f))) => check_spacing(path, f, s)?,
        (None, None) => [1.0; 3],
    };

    let int_field = |k: &str, min: i64| -> Result<i64> {
        match get(k) {
            None => Ok(0),
            Some(v) => v
                .parse::<i64>()
                .ok()
                .filter(|&x| x >= min)
                .ok_or_else(|| err(format!("field `{k}`: `{v}` is not an integer ≥ {min}"))),
        }
    };
    let byte_skip = int_field("byte skip", -1)?;
    let line_skip = int_field("line skip", 0)? as u64;
    if byte_skip == -1 && encoding == Encoding::Ascii {
        return Err(err(
            "field `byte skip`: -1 (data at the end) works only with raw, gzip or bzip2 encoding"
                .into(),
        ));
    }

    let files: Option<Vec<String>> = match (list_files, get("data file")) {
        (Some(l), _) => Some(l),
        (None, Some(df)) => Some(match expand_pattern(path, "data file", df)? {
            Some(names) => names,
            None => vec![df.to_string()],
        }),
        (None, None) => None,
    };
    let sources = match files {
        Some(names) => {
            if names.is_empty() {
                return Err(err("field `data file`: LIST names no files".into()));
            }
            names
                .iter()
                .map(|n| {
                    let mut s = DataSource::at(resolve_relative(path, n), 0);
                    s.line_skip = line_skip;
                    s.from_end = byte_skip == -1;
                    s.skip = byte_skip.max(0) as u64;
                    s.exact = true;
                    s
                })
                .collect()
        }
        None => {
            let at = attached_at.ok_or_else(|| {
                err("the header ends without a blank line and has no `data file` field, so there is no data; \
                     add `data file: <name>` or append the data after an empty line"
                    .into())
            })?;
            let mut s = DataSource::at(path, at);
            s.line_skip = line_skip;
            s.from_end = byte_skip == -1;
            s.skip = byte_skip.max(0) as u64;
            vec![s]
        }
    };
    if vectors {
        // Components interleaved along x: one scalar row of C·X per (y, z).
        sizes = vec![components * sizes[1], sizes[2], sizes[3]];
    }
    Ok(VolumeHeader {
        path: path.to_path_buf(),
        format: FileFormat::Nrrd,
        dims: [sizes[0], sizes[1], sizes[2]],
        // With components: C, for probe_components (which resets it to 1).
        steps: match (dim, vectors) {
            (4, false) => sizes[3],
            (_, true) => components,
            _ => 1,
        },
        spacing,
        stored_type,
        voxel_type: stored_type,
        endian,
        encoding,
        sources,
        scaling: None,
        field: None,
        time_spacing,
        detail: None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn types() {
        assert_eq!(parse_type("unsigned short"), Ok(VoxelType::U16));
        assert_eq!(parse_type("signed char"), Ok(VoxelType::I8));
        assert_eq!(parse_type("uint8_t"), Ok(VoxelType::U8));
        assert_eq!(parse_type("double"), Ok(VoxelType::F64));
        assert!(parse_type("int64").is_err());
        assert!(parse_type("quaternion").is_err());
    }

    #[test]
    fn directions() {
        let p = Path::new("a.nrrd");
        let v = parse_directions(p, "(3,4,0) (0,1,0) (0, 0, 2.5)", 3).ok();
        assert_eq!(v, Some(vec![Some(5.0), Some(1.0), Some(2.5)]));
        let v = parse_directions(p, "(1,0,0) (0,1,0) (0,0,1) none", 4).ok();
        assert_eq!(v.map(|v| v[3]), Some(None));
        assert!(parse_directions(p, "(1,0,0) (0,1,0)", 3).is_err());
        assert!(parse_directions(p, "(1,0,0 (0,1,0) (0,0,1)", 3).is_err());
        assert!(parse_directions(p, "(a,0,0) (0,1,0) (0,0,1)", 3).is_err());
    }
}
