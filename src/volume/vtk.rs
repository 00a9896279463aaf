//! Legacy VTK reader (`.vtk`, `DATASET STRUCTURED_POINTS`, ASCII or BINARY), after
//! "VTK File Formats" (<https://docs.vtk.org/en/latest/design_documents/VTKFileFormats.html>).
//!
//! Reads `DIMENSIONS`, `SPACING` (or the version-1 `ASPECT_RATIO`; default 1) and the
//! first single-component `SCALARS` array of `POINT_DATA` — or the one named by
//! [`OpenOptions::field`]. Other attribute sections (`VECTORS`, `NORMALS`, `TENSORS`,
//! `TEXTURE_COORDINATES`, `COLOR_SCALARS`, `FIELD` arrays, `LOOKUP_TABLE` tables, and all
//! of `CELL_DATA`) are skipped. Binary legacy VTK is big-endian by definition.
//! `ORIGIN` is ignored: the volume box starts at the world origin (docs/formats.md#volumes).

use std::path::Path;

use super::header::{
    check_spacing, checked_bytes, DataSource, Encoding, Endian, FileFormat, OpenOptions,
    VolumeHeader,
};
use super::text::HeaderLines;
use super::{Result, VolumeError, VoxelType};

/// Byte size of a VTK data type name, and the voxel type when it is one we read.
fn vtk_type(t: &str) -> Option<(u64, Option<VoxelType>)> {
    Some(match t.to_ascii_lowercase().as_str() {
        "unsigned_char" => (1, Some(VoxelType::U8)),
        "char" | "signed_char" => (1, Some(VoxelType::I8)),
        "unsigned_short" => (2, Some(VoxelType::U16)),
        "short" => (2, Some(VoxelType::I16)),
        "unsigned_int" => (4, Some(VoxelType::U32)),
        "int" => (4, Some(VoxelType::I32)),
        "float" => (4, Some(VoxelType::F32)),
        "double" => (8, Some(VoxelType::F64)),
        "unsigned_long" | "long" | "vtktypeint64" | "vtktypeuint64" | "vtkidtype" => (8, None),
        _ => return None,
    })
}

/// Reader state: the lines plus ASCII/BINARY mode.
struct Vtk {
    lines: HeaderLines,
    binary: bool,
    name: String,
}

impl Vtk {
    fn err(&self, what: String) -> VolumeError {
        VolumeError::format(self.name.clone(), what)
    }

    /// Next non-blank line, trimmed.
    fn next(&mut self) -> Result<Option<String>> {
        while let Some(l) = self.lines.next_line()? {
            let t = l.trim();
            if !t.is_empty() {
                return Ok(Some(t.to_string()));
            }
        }
        Ok(None)
    }

    /// Skips `count` values of `type_name` (bytes when binary, tokens when ASCII).
    fn skip_values(&mut self, count: u64, type_name: &str, what: &str) -> Result<()> {
        if self.binary {
            let size = if type_name == "bit" {
                // Bits are packed 8 per byte.
                return self.lines.skip(count.div_ceil(8), what);
            } else {
                vtk_type(type_name)
                    .ok_or_else(|| self.err(format!("{what}: unknown data type `{type_name}`")))?
                    .0
            };
            let bytes = count
                .checked_mul(size)
                .ok_or_else(|| self.err(format!("{what}: {count} values overflow")))?;
            self.lines.skip(bytes, what)
        } else {
            self.lines.skip_tokens(count, what)
        }
    }
}

/// Parses `n` integers after a keyword.
fn ints(v: &Vtk, toks: &[&str], n: usize, what: &str) -> Result<Vec<u64>> {
    if toks.len() < n + 1 {
        return Err(v.err(format!(
            "`{}`: expected {n} integers after {what}",
            toks.join(" ")
        )));
    }
    toks[1..=n]
        .iter()
        .map(|t| {
            t.parse::<u64>().map_err(|_| {
                v.err(format!(
                    "`{}`: `{t}` is not a non-negative integer",
                    toks.join(" ")
                ))
            })
        })
        .collect()
}

/// The header of a point-data field of `dims` values of type `ty` at byte `data_at`.
#[allow(clippy::too_many_arguments)]
fn field_header(
    v: &Vtk,
    path: &Path,
    opts: &OpenOptions,
    dims: [usize; 3],
    spacing: ([f64; 3], &str),
    ty: VoxelType,
    data_at: u64,
    field: &str,
) -> Result<VolumeHeader> {
    let spacing = match opts.spacing {
        Some(s) => check_spacing(path, "spacing (options)", s)?,
        None => check_spacing(path, spacing.1, spacing.0)?,
    };
    Ok(VolumeHeader {
        path: path.to_path_buf(),
        format: FileFormat::Vtk,
        dims,
        steps: 1,
        spacing,
        stored_type: ty,
        voxel_type: ty,
        endian: Endian::Big,
        encoding: if v.binary {
            Encoding::Raw
        } else {
            Encoding::Ascii
        },
        sources: vec![DataSource::at(path, data_at)],
        scaling: None,
        field: Some(field.to_string()),
        time_spacing: None,
        detail: None,
    })
}

/// Reads the header of a legacy VTK file up to the wanted scalars.
pub(crate) fn probe(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    probe_kind(path, opts, false)
}

/// Reads the header of a legacy VTK file up to the wanted `VECTORS` (`opts.field`, else the
/// first) of `POINT_DATA`. The header describes the interleaved components as a grid of
/// 3·nx × ny × nz values (x fastest, the three components of a point adjacent), which the
/// ordinary loader decodes; [`super::open_vectors`] splits them.
pub(crate) fn probe_vectors(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    probe_kind(path, opts, true)
}

fn probe_kind(path: &Path, opts: &OpenOptions, vectors: bool) -> Result<VolumeHeader> {
    let name = path.display().to_string();
    let lines = HeaderLines::open(path)?;
    let mut v = Vtk {
        lines,
        binary: false,
        name,
    };
    let first = v.lines.next_line()?.unwrap_or_default();
    if !first.starts_with("# vtk DataFile Version") {
        return Err(v.err(format!(
            "line 1 `{}` is not `# vtk DataFile Version x.x`; this is not a legacy VTK file",
            first.chars().take(40).collect::<String>()
        )));
    }
    let _title = v.lines.next_line()?;
    let mode = v.next()?.unwrap_or_default();
    v.binary = match mode.to_ascii_uppercase().as_str() {
        "BINARY" => true,
        "ASCII" => false,
        m => return Err(v.err(format!("line 3: `{m}` is neither ASCII nor BINARY"))),
    };
    let ds = v.next()?.unwrap_or_default();
    let dtoks: Vec<&str> = ds.split_whitespace().collect();
    if dtoks.first().map(|t| t.to_ascii_uppercase()) != Some("DATASET".into()) {
        return Err(v.err(format!(
            "expected `DATASET STRUCTURED_POINTS`, found `{ds}`"
        )));
    }
    let kind = dtoks
        .get(1)
        .map(|t| t.to_ascii_uppercase())
        .unwrap_or_default();
    if kind != "STRUCTURED_POINTS" {
        return Err(v.err(format!(
            "`DATASET {kind}` is not supported; voxmix reads STRUCTURED_POINTS (image data); \
             resample or save as image data (.vtk structured points, .mha, .nrrd)"
        )));
    }
    let mut dims: Option<[usize; 3]> = None;
    let mut spacing = [1.0f64; 3];
    let mut spacing_field = "SPACING";
    // Values per attribute section: points while in POINT_DATA, cells in CELL_DATA.
    let mut section: Option<(bool, u64)> = None; // (is point data, count)
    let mut seen: Vec<String> = Vec::new();
    let want = opts.field.as_deref();
    loop {
        let Some(line) = v.next()? else {
            let avail = if seen.is_empty() {
                "none".to_string()
            } else {
                seen.join(", ")
            };
            return Err(v.err(match (vectors, want) {
                (true, Some(w)) => format!("no POINT_DATA VECTORS named `{w}`; available: {avail}"),
                (true, None) => format!(
                    "no POINT_DATA VECTORS found (a flow quantity needs a 3-vector field); fields: {avail}"
                ),
                (false, Some(w)) => {
                    format!("no POINT_DATA SCALARS named `{w}`; available: {avail}")
                }
                (false, None) => {
                    "no single-component POINT_DATA SCALARS found; voxmix reads scalar fields"
                        .into()
                }
            }));
        };
        let toks: Vec<&str> = line.split_whitespace().collect();
        let key = toks[0].to_ascii_uppercase();
        match key.as_str() {
            "DIMENSIONS" => {
                let d = ints(&v, &toks, 3, "DIMENSIONS")?;
                let mut dd = [0usize; 3];
                for (o, x) in dd.iter_mut().zip(d) {
                    *o = usize::try_from(x).map_err(|_| v.err("`DIMENSIONS`: too large".into()))?;
                }
                dims = Some(dd);
            }
            "SPACING" | "ASPECT_RATIO" => {
                let s = super::text::parse_floats(path, toks[0], &toks[1..].join(" "), 3)?;
                spacing = [s[0], s[1], s[2]];
                spacing_field = if key == "SPACING" {
                    "SPACING"
                } else {
                    "ASPECT_RATIO"
                };
            }
            "ORIGIN" => {}
            "POINT_DATA" | "CELL_DATA" => {
                let n = ints(&v, &toks, 1, &key)?[0];
                if let (Some(d), true) = (dims, key == "POINT_DATA") {
                    let points = d.iter().map(|&x| x as u128).product::<u128>();
                    if u128::from(n) != points {
                        return Err(v.err(format!(
                            "`POINT_DATA {n}` disagrees with `DIMENSIONS {} {} {}` ({points} points)",
                            d[0], d[1], d[2]
                        )));
                    }
                }
                section = Some((key == "POINT_DATA", n));
            }
            "FIELD" => {
                let n_arrays: u64 = toks
                    .get(2)
                    .and_then(|t| t.parse().ok())
                    .ok_or_else(|| v.err(format!("`{line}`: expected `FIELD name numArrays`")))?;
                for _ in 0..n_arrays {
                    let l = v
                        .next()?
                        .ok_or_else(|| v.err("FIELD: the file ends inside the arrays".into()))?;
                    let t: Vec<&str> = l.split_whitespace().collect();
                    if t.len() < 4 {
                        return Err(v.err(format!(
                            "FIELD array `{l}`: expected `name components tuples type`"
                        )));
                    }
                    let c: u64 = t[1]
                        .parse()
                        .map_err(|_| v.err(format!("FIELD array `{l}`: bad component count")))?;
                    let n: u64 = t[2]
                        .parse()
                        .map_err(|_| v.err(format!("FIELD array `{l}`: bad tuple count")))?;
                    let total = c
                        .checked_mul(n)
                        .ok_or_else(|| v.err(format!("FIELD array `{l}`: size overflows")))?;
                    v.skip_values(total, t[3], &format!("FIELD array `{}`", t[0]))?;
                }
            }
            "SCALARS"
            | "VECTORS"
            | "NORMALS"
            | "TENSORS"
            | "TEXTURE_COORDINATES"
            | "COLOR_SCALARS"
            | "LOOKUP_TABLE" => {
                let Some((is_point, n)) = section else {
                    return Err(v.err(format!("`{key}` appears before POINT_DATA or CELL_DATA")));
                };
                if key == "SCALARS" {
                    if toks.len() < 3 {
                        return Err(v.err(format!(
                            "`{line}`: expected `SCALARS name type [components]`"
                        )));
                    }
                    let (fname, tname) = (toks[1], toks[2]);
                    let comps: u64 = match toks.get(3) {
                        Some(c) => c
                            .parse()
                            .map_err(|_| v.err(format!("`{line}`: bad component count `{c}`")))?,
                        None => 1,
                    };
                    // The LOOKUP_TABLE line is mandatory by the format, but tolerate its absence.
                    let before = v.lines.pos();
                    let lt = v.lines.next_line()?;
                    let data_at = if lt
                        .as_deref()
                        .is_some_and(|l| l.trim_start().starts_with("LOOKUP_TABLE"))
                    {
                        v.lines.pos()
                    } else {
                        before
                    };
                    if !vectors && is_point && comps == 1 && want.is_none_or(|w| w == fname) {
                        let (_, ty) = vtk_type(tname).ok_or_else(|| {
                            v.err(format!("SCALARS `{fname}`: unknown data type `{tname}`"))
                        })?;
                        let ty = ty.ok_or_else(|| {
                            v.err(format!(
                                "SCALARS `{fname}`: type `{tname}` (64-bit) is not supported; save as int or double"
                            ))
                        })?;
                        let d =
                            dims.ok_or_else(|| v.err("SCALARS appear before DIMENSIONS".into()))?;
                        let total = checked_bytes(path, "DIMENSIONS", &d, ty.size())?;
                        if total / ty.size() as u64 != n {
                            return Err(v.err(format!(
                                "`POINT_DATA {n}` disagrees with `DIMENSIONS {} {} {}` ({} points)",
                                d[0],
                                d[1],
                                d[2],
                                total / ty.size() as u64
                            )));
                        }
                        return field_header(
                            &v,
                            path,
                            opts,
                            d,
                            (spacing, spacing_field),
                            ty,
                            data_at,
                            fname,
                        );
                    }
                    if is_point {
                        seen.push(if comps == 1 {
                            fname.to_string()
                        } else {
                            format!("{fname} ({comps} components)")
                        });
                    }
                    if data_at == before {
                        // Unread line was data: rewind is not possible, so re-open at the data.
                        return Err(v.err(format!("SCALARS `{fname}` has no LOOKUP_TABLE line")));
                    }
                    let total = n
                        .checked_mul(comps)
                        .ok_or_else(|| v.err("SCALARS: size overflows".into()))?;
                    v.skip_values(total, tname, &format!("SCALARS `{fname}`"))?;
                } else {
                    if key == "VECTORS" && is_point {
                        let fname = toks.get(1).copied().unwrap_or("");
                        if vectors && want.is_none_or(|w| w == fname) {
                            let tname = toks.get(2).copied().ok_or_else(|| {
                                v.err(format!("`{line}`: expected `VECTORS name type`"))
                            })?;
                            let (_, ty) = vtk_type(tname).ok_or_else(|| {
                                v.err(format!("VECTORS `{fname}`: unknown data type `{tname}`"))
                            })?;
                            let ty = ty.ok_or_else(|| {
                                v.err(format!(
                                    "VECTORS `{fname}`: type `{tname}` (64-bit) is not supported; save as int or double"
                                ))
                            })?;
                            let d = dims
                                .ok_or_else(|| v.err("VECTORS appear before DIMENSIONS".into()))?;
                            let wide = [
                                d[0].checked_mul(3)
                                    .ok_or_else(|| v.err("`DIMENSIONS`: too large".into()))?,
                                d[1],
                                d[2],
                            ];
                            checked_bytes(path, "DIMENSIONS", &wide, ty.size())?;
                            let at = v.lines.pos();
                            return field_header(
                                &v,
                                path,
                                opts,
                                wide,
                                (spacing, spacing_field),
                                ty,
                                at,
                                fname,
                            );
                        }
                        if vectors {
                            seen.push(format!("{fname} (vectors)"));
                        }
                    }
                    let (count, tname) = match key.as_str() {
                        "VECTORS" | "NORMALS" => (n.checked_mul(3), toks.get(2).copied()),
                        "TENSORS" => (n.checked_mul(9), toks.get(2).copied()),
                        "TEXTURE_COORDINATES" => {
                            let d: u64 = toks.get(2).and_then(|t| t.parse().ok()).unwrap_or(0);
                            (n.checked_mul(d), toks.get(3).copied())
                        }
                        "COLOR_SCALARS" => {
                            let d: u64 = toks.get(2).and_then(|t| t.parse().ok()).unwrap_or(0);
                            (
                                n.checked_mul(d),
                                Some(if v.binary { "unsigned_char" } else { "float" }),
                            )
                        }
                        _ => {
                            // LOOKUP_TABLE name size: size RGBA entries.
                            let s: u64 = toks.get(2).and_then(|t| t.parse().ok()).unwrap_or(0);
                            (
                                s.checked_mul(4),
                                Some(if v.binary { "unsigned_char" } else { "float" }),
                            )
                        }
                    };
                    let count = count.ok_or_else(|| v.err(format!("`{line}`: size overflows")))?;
                    let tname =
                        tname.ok_or_else(|| v.err(format!("`{line}`: missing data type")))?;
                    v.skip_values(count, tname, &format!("`{key}`"))?;
                }
            }
            _ => {
                return Err(v.err(format!(
                    "line {}: unexpected keyword `{}` in a STRUCTURED_POINTS file",
                    v.lines.line_no, toks[0]
                )))
            }
        }
    }
}
