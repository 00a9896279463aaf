//! Zarr and OME-Zarr volumes (docs/formats.md#ome-zarr): reading a level of a multiscale
//! image, or a bare 3D array, in core or in z-bands ([`ZarrSource`]); and writing one
//! ([`write_ome_zarr`], behind `voxmix convert`) with a 2× box-mean pyramid, streamed from any
//! [`SlabSource`].
//!
//! What is read: a Zarr v3 or v2 store on the file system. A folder whose metadata is an
//! OME-NGFF image (`ome.multiscales` in v0.5, `multiscales` in v0.4) opens at its first,
//! finest level; the folder of one level (`IMG.zarr/1`) opens that level. Spacing comes from
//! the level's `scale` transformation (times the multiscale's own, if any); the last three
//! axes are z, y, x (x fastest, voxmix's own order, so no transposition), and any axes in
//! front of them (time, channel) must have size 1. A bare array without OME metadata is
//! read with spacing 1 unless the caller sets one. The metadata JSON is read here, so errors
//! name the metadata file and the field; decoding goes through the `zarrs` crate (codecs:
//! bytes, transpose, gzip, zstd, blosc, crc32c, sharding).
//!
//! What is written: an OME-Zarr 0.5 image (Zarr v3): one group whose attributes hold the
//! multiscale, arrays `0`, `1`, … with dimension names z, y, x, sharded (a shard is one chunk
//! deep and up to four chunks wide in y and x, so each band of the writer fills whole shards
//! and no shard is rewritten) with gzip or zstd inside. Level k + 1 is the 2×2×2 box mean of
//! level k (sizes rounded up; an edge box averages the voxels it has; integers rounded to
//! nearest), read back band by band from the level just written, so memory stays at a few
//! bands whatever the volume's size. The store is built in a hidden sibling folder and renamed
//! into place at the end: an interrupted or failed conversion leaves no partial output.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde_json::{json, Map, Value};
use zarrs::array::data_type::{
    Float32DataType, Float64DataType, Int16DataType, Int32DataType, Int8DataType, UInt16DataType,
    UInt32DataType, UInt8DataType,
};
use zarrs::array::{Array, ArrayBuilder, ArraySubset};
use zarrs::filesystem::FilesystemStore;

use super::header::{DataSource, Encoding, Endian, InvalidPolicy, OpenOptions, VolumeHeader};
use super::slab::SlabSource;
use super::{FileFormat, Result, Volume, VolumeError, VoxelData, VoxelType};

/// True when `path` is a folder holding Zarr metadata (v3 `zarr.json`, v2 `.zarray`,
/// `.zgroup` or `.zattrs`).
pub fn is_zarr(path: &Path) -> bool {
    path.is_dir()
        && ["zarr.json", ".zarray", ".zgroup", ".zattrs"]
            .iter()
            .any(|f| path.join(f).is_file())
}

/// A node's metadata as read from its JSON files.
struct Node {
    /// The metadata file, for messages.
    file: PathBuf,
    /// `zarr.json`'s whole object (v3) or `.zarray`'s (v2; `None` for a v2 group).
    array: Option<Map<String, Value>>,
    /// User attributes (v3 `attributes`, v2 `.zattrs`).
    attributes: Map<String, Value>,
    /// 3 or 2.
    version: u8,
}

fn read_json(file: &Path) -> Result<Map<String, Value>> {
    let name = file.display().to_string();
    let text = std::fs::read_to_string(file).map_err(|e| VolumeError::io(name.clone(), e))?;
    match serde_json::from_str::<Value>(&text) {
        Ok(Value::Object(m)) => Ok(m),
        Ok(_) => Err(VolumeError::format(
            name,
            "is not a JSON object; Zarr metadata is one object",
        )),
        Err(e) => Err(VolumeError::format(
            name,
            format!("is not valid JSON ({e}); repair or rewrite the store's metadata"),
        )),
    }
}

fn read_node(dir: &Path) -> Result<Node> {
    let v3 = dir.join("zarr.json");
    if v3.is_file() {
        let m = read_json(&v3)?;
        let name = v3.display().to_string();
        match m.get("zarr_format") {
            Some(Value::Number(n)) if n.as_u64() == Some(3) => {}
            other => {
                return Err(VolumeError::format(
                    name,
                    format!(
                        "field `zarr_format` is {}, not 3; a zarr.json file is Zarr v3 metadata",
                        other.map_or("missing".into(), Value::to_string)
                    ),
                ))
            }
        }
        let attributes = match m.get("attributes") {
            None => Map::new(),
            Some(Value::Object(a)) => a.clone(),
            Some(_) => {
                return Err(VolumeError::format(
                    name,
                    "field `attributes` is not a JSON object",
                ))
            }
        };
        let array = match m.get("node_type").and_then(Value::as_str) {
            Some("array") => Some(m),
            Some("group") => None,
            other => {
                return Err(VolumeError::format(
                    name,
                    format!(
                        "field `node_type` is {}, not \"array\" or \"group\"",
                        other.map_or("missing".into(), |s| format!("{s:?}"))
                    ),
                ))
            }
        };
        return Ok(Node {
            file: v3,
            array,
            attributes,
            version: 3,
        });
    }
    let zattrs = dir.join(".zattrs");
    let attributes = if zattrs.is_file() {
        read_json(&zattrs)?
    } else {
        Map::new()
    };
    let zarray = dir.join(".zarray");
    if zarray.is_file() {
        return Ok(Node {
            array: Some(read_json(&zarray)?),
            file: zarray,
            attributes,
            version: 2,
        });
    }
    Ok(Node {
        file: if dir.join(".zgroup").is_file() {
            dir.join(".zgroup")
        } else {
            zattrs
        },
        array: None,
        attributes,
        version: 2,
    })
}

/// One level of an OME multiscale.
struct Dataset {
    path: String,
    scale: Vec<f64>,
}

/// What the OME metadata of a group says.
struct Multiscale {
    version: String,
    axes: Vec<(String, Option<String>)>,
    datasets: Vec<Dataset>,
}

/// The OME multiscale of a group's attributes, if it has one.
fn multiscale(node: &Node) -> Result<Option<Multiscale>> {
    let name = node.file.display().to_string();
    let bad = |field: &str, what: &str| {
        VolumeError::format(
            name.clone(),
            format!("field `{field}` {what}; see the OME-NGFF multiscales specification"),
        )
    };
    let (list, version, prefix) = match node.attributes.get("ome") {
        Some(Value::Object(ome)) => (
            ome.get("multiscales"),
            ome.get("version")
                .and_then(Value::as_str)
                .map(str::to_owned),
            "attributes.ome.multiscales",
        ),
        _ => (
            node.attributes.get("multiscales"),
            None,
            if node.version == 3 {
                "attributes.multiscales"
            } else {
                "multiscales"
            },
        ),
    };
    let Some(list) = list else { return Ok(None) };
    let Some(first) = list.as_array().and_then(|l| l.first()) else {
        return Err(bad(prefix, "is not a non-empty list"));
    };
    let version = version
        .or_else(|| {
            first
                .get("version")
                .and_then(Value::as_str)
                .map(str::to_owned)
        })
        .unwrap_or_else(|| "unknown".into());
    let field = format!("{prefix}[0].axes");
    let axes: Vec<(String, Option<String>)> = match first.get("axes") {
        None => vec![("z".into(), None), ("y".into(), None), ("x".into(), None)],
        Some(Value::Array(a)) => a
            .iter()
            .map(|ax| match ax {
                Value::String(s) => Ok((s.clone(), None)),
                Value::Object(o) => Ok((
                    o.get("name")
                        .and_then(Value::as_str)
                        .ok_or_else(|| bad(&field, "has an axis without a name"))?
                        .to_owned(),
                    o.get("unit").and_then(Value::as_str).map(str::to_owned),
                )),
                _ => Err(bad(
                    &field,
                    "has an entry that is neither a name nor an object",
                )),
            })
            .collect::<Result<_>>()?,
        Some(_) => return Err(bad(&field, "is not a list")),
    };
    let global = match first.get("coordinateTransformations") {
        Some(t) => {
            scale_of(t).map_err(|w| bad(&format!("{prefix}[0].coordinateTransformations"), w))?
        }
        None => None,
    };
    let field = format!("{prefix}[0].datasets");
    let Some(ds) = first.get("datasets").and_then(Value::as_array) else {
        return Err(bad(&field, "is missing or not a list"));
    };
    if ds.is_empty() {
        return Err(bad(&field, "is empty"));
    }
    let mut datasets = Vec::new();
    for (i, d) in ds.iter().enumerate() {
        let f = format!("{field}[{i}]");
        let path = d
            .get("path")
            .and_then(Value::as_str)
            .ok_or_else(|| bad(&format!("{f}.path"), "is missing or not a string"))?
            .to_owned();
        let mut scale = match d.get("coordinateTransformations") {
            Some(t) => {
                scale_of(t).map_err(|w| bad(&format!("{f}.coordinateTransformations"), w))?
            }
            None => None,
        }
        .unwrap_or_else(|| vec![1.0; axes.len()]);
        if scale.len() != axes.len() {
            return Err(bad(
                &format!("{f}.coordinateTransformations"),
                &format!(
                    "has a scale of {} numbers for {} axes",
                    scale.len(),
                    axes.len()
                ),
            ));
        }
        if let Some(g) = &global {
            if g.len() == scale.len() {
                for (s, g) in scale.iter_mut().zip(g) {
                    *s *= g;
                }
            }
        }
        datasets.push(Dataset { path, scale });
    }
    Ok(Some(Multiscale {
        version,
        axes,
        datasets,
    }))
}

/// The `scale` of a list of coordinate transformations (`None`: no scale given).
fn scale_of(t: &Value) -> std::result::Result<Option<Vec<f64>>, &'static str> {
    let list = t.as_array().ok_or("is not a list")?;
    for tr in list {
        if tr.get("type").and_then(Value::as_str) == Some("scale") {
            let s = tr
                .get("scale")
                .and_then(Value::as_array)
                .ok_or("has a scale transformation without a `scale` list")?;
            let s: Option<Vec<f64>> = s.iter().map(Value::as_f64).collect();
            return s
                .map(Some)
                .ok_or("has a scale that is not a list of numbers");
        }
    }
    Ok(None)
}

/// An array folder, resolved: where it is, its spacing, and what the metadata told.
struct Resolved {
    dir: PathBuf,
    array: Map<String, Value>,
    file: PathBuf,
    spacing: Option<[f64; 3]>,
    detail: String,
}

/// Finds the array to read for `path` (see the module docs).
fn resolve(path: &Path) -> Result<Resolved> {
    let node = read_node(path)?;
    let name = node.file.display().to_string();
    if let Some(array) = node.array {
        // A bare array, or one level of an OME image: spacing from the parent's multiscale.
        let mut spacing = None;
        let mut detail = format!("Zarr v{} array", node.version);
        if let Some(parent) = path.parent().filter(|p| is_zarr(p)) {
            let level = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
            if let Ok(pn) = read_node(parent) {
                if let Ok(Some(ms)) = multiscale(&pn) {
                    if let Some(i) = ms.datasets.iter().position(|d| d.path == level) {
                        spacing = Some(spatial(&ms.datasets[i].scale));
                        detail = format!(
                            "OME-Zarr {} level {i} of {} ({} levels)",
                            ms.version,
                            parent.display(),
                            ms.datasets.len()
                        );
                    }
                }
            }
        }
        return Ok(Resolved {
            dir: path.to_path_buf(),
            array,
            file: node.file,
            spacing,
            detail,
        });
    }
    let Some(ms) = multiscale(&node)? else {
        return Err(VolumeError::format(
            name,
            "is a Zarr group without OME multiscales metadata; give the folder of one of its \
             arrays (e.g. IMG.zarr/0)",
        ));
    };
    let n_space = ms.axes.len();
    if n_space < 3 {
        return Err(VolumeError::format(
            name,
            format!(
                "describes a {n_space}D image (axes {}); voxmix reads 3D volumes",
                axis_names(&ms.axes)
            ),
        ));
    }
    let first = &ms.datasets[0];
    let dir = path.join(&first.path);
    let sub = read_node(&dir)?;
    let Some(array) = sub.array else {
        return Err(VolumeError::format(
            sub.file.display().to_string(),
            "is a group, but the multiscale's first dataset must be an array",
        ));
    };
    let units: Vec<&str> = ms.axes[n_space - 3..]
        .iter()
        .filter_map(|(_, u)| u.as_deref())
        .collect();
    let unit = if units.is_empty() {
        String::new()
    } else {
        format!(", unit {}", units[0])
    };
    let sizes: Vec<String> = levels(path)?
        .unwrap_or_default()
        .iter()
        .map(|l| format!("{}×{}×{}", l.dims[0], l.dims[1], l.dims[2]))
        .collect();
    Ok(Resolved {
        detail: format!(
            "OME-Zarr {} image, level 0 of {} (`{}`; levels {}), axes {}{unit}",
            ms.version,
            ms.datasets.len(),
            first.path,
            sizes.join(", "),
            axis_names(&ms.axes)
        ),
        spacing: Some(spatial(&first.scale)),
        dir,
        array,
        file: sub.file,
    })
}

fn axis_names(axes: &[(String, Option<String>)]) -> String {
    axes.iter()
        .map(|(n, _)| n.as_str())
        .collect::<Vec<_>>()
        .join(",")
}

/// One level of an OME multiscale image.
#[derive(Clone, Debug, PartialEq)]
pub struct Level {
    /// The level's array folder (opens that level alone).
    pub path: PathBuf,
    /// Voxels along x, y, z.
    pub dims: [usize; 3],
    /// Spacing along x, y, z.
    pub spacing: [f64; 3],
}

/// The levels of the OME multiscale image at `path`, finest first; `None` when `path` is not
/// a multiscale image (a bare array, one level's folder, or not Zarr at all).
///
/// # Errors
/// Malformed metadata of the image or of one of its levels.
pub fn levels(path: &Path) -> Result<Option<Vec<Level>>> {
    if !is_zarr(path) {
        return Ok(None);
    }
    let node = read_node(path)?;
    if node.array.is_some() {
        return Ok(None);
    }
    let Some(ms) = multiscale(&node)? else {
        return Ok(None);
    };
    let mut out = Vec::new();
    for d in &ms.datasets {
        let p = path.join(&d.path);
        let sub = read_node(&p)?;
        let Some(array) = sub.array else {
            return Err(VolumeError::format(
                sub.file.display().to_string(),
                "is a group, but every dataset of a multiscale must be an array",
            ));
        };
        let (shape, _, _) = array_layout(&array, &sub.file)?;
        let n = shape.len();
        out.push(Level {
            path: p,
            dims: [
                shape[n - 1] as usize,
                shape[n - 2] as usize,
                shape[n - 3] as usize,
            ],
            spacing: spatial(&d.scale),
        });
    }
    Ok(Some(out))
}

/// The x, y, z spacing of a scale listed t, c, z, y, x.
fn spatial(scale: &[f64]) -> [f64; 3] {
    let n = scale.len();
    if n < 3 {
        return [1.0; 3];
    }
    [scale[n - 1], scale[n - 2], scale[n - 3]]
}

/// The array's shape, its z chunk (the read granularity: the inner chunk of a sharded
/// array), and its data type, from its metadata.
fn array_layout(m: &Map<String, Value>, file: &Path) -> Result<(Vec<u64>, usize, VoxelType)> {
    let name = file.display().to_string();
    let bad = |field: &str, what: String| {
        VolumeError::format(name.clone(), format!("field `{field}` {what}"))
    };
    let shape: Vec<u64> = m
        .get("shape")
        .and_then(Value::as_array)
        .and_then(|s| s.iter().map(Value::as_u64).collect())
        .ok_or_else(|| bad("shape", "is missing or not a list of sizes".into()))?;
    if shape.len() < 3 {
        return Err(bad(
            "shape",
            format!(
                "is {shape:?}: a {}D array; voxmix reads 3D volumes",
                shape.len()
            ),
        ));
    }
    let lead = shape.len() - 3;
    if let Some(i) = shape[..lead].iter().position(|&s| s != 1) {
        return Err(bad(
            "shape",
            format!(
                "is {shape:?}: axis {i} in front of z, y, x has {} entries (time points or \
                 channels); voxmix reads one 3D scalar volume: extract one",
                shape[i]
            ),
        ));
    }
    if shape[lead..].contains(&0) {
        return Err(bad("shape", format!("is {shape:?}: the array is empty")));
    }
    let chunks = |v: &Value| -> Option<Vec<u64>> {
        v.as_array()
            .and_then(|s| s.iter().map(Value::as_u64).collect())
    };
    let (dtype, mut chunk) = if m.get("zarr_format").and_then(Value::as_u64) == Some(2) {
        (
            m.get("dtype")
                .and_then(Value::as_str)
                .unwrap_or("")
                .to_owned(),
            m.get("chunks").and_then(chunks),
        )
    } else {
        (
            m.get("data_type")
                .and_then(Value::as_str)
                .unwrap_or("")
                .to_owned(),
            m.get("chunk_grid")
                .and_then(|g| g.get("configuration"))
                .and_then(|c| c.get("chunk_shape"))
                .and_then(chunks),
        )
    };
    if let Some(codecs) = m.get("codecs").and_then(Value::as_array) {
        for c in codecs {
            if c.get("name").and_then(Value::as_str) == Some("sharding_indexed") {
                if let Some(inner) = c
                    .get("configuration")
                    .and_then(|c| c.get("chunk_shape"))
                    .and_then(chunks)
                {
                    chunk = Some(inner);
                }
            }
        }
    }
    let cz = chunk
        .filter(|c| c.len() == shape.len())
        .map_or(1, |c| c[lead].max(1) as usize);
    let t = match dtype.trim_start_matches(['<', '>', '|', '=']) {
        "uint8" | "u1" => VoxelType::U8,
        "int8" | "i1" => VoxelType::I8,
        "uint16" | "u2" => VoxelType::U16,
        "int16" | "i2" => VoxelType::I16,
        "uint32" | "u4" => VoxelType::U32,
        "int32" | "i4" => VoxelType::I32,
        "float32" | "f4" => VoxelType::F32,
        "float64" | "f8" => VoxelType::F64,
        other => {
            return Err(bad(
                if m.contains_key("dtype") {
                    "dtype"
                } else {
                    "data_type"
                },
                format!(
                    "is {other:?}, which voxmix does not read; store the volume as uint8, \
                     int8, uint16, int16, uint32, int32, float32 or float64"
                ),
            ))
        }
    };
    Ok((shape, cz, t))
}

/// Reads the header of a Zarr / OME-Zarr volume (see the module docs).
///
/// # Errors
/// Malformed or unsupported metadata, naming the metadata file and the field.
pub fn probe(path: &Path, opts: &OpenOptions) -> Result<VolumeHeader> {
    let r = resolve(path)?;
    let (shape, cz, t) = array_layout(&r.array, &r.file)?;
    let n = shape.len();
    let dims = [
        shape[n - 1] as usize,
        shape[n - 2] as usize,
        shape[n - 3] as usize,
    ];
    let spacing = match (opts.spacing, r.spacing) {
        (Some(s), _) => s,
        (None, Some(s)) => s,
        (None, None) => [1.0; 3],
    };
    if spacing.iter().any(|s| !s.is_finite() || *s <= 0.0) {
        return Err(VolumeError::format(
            r.file.display().to_string(),
            format!(
                "gives spacing {spacing:?} (from the multiscale's scale); spacings must be \
                 finite and positive: pass --spacing"
            ),
        ));
    }
    Ok(VolumeHeader {
        path: path.to_path_buf(),
        format: FileFormat::Zarr,
        dims,
        steps: 1,
        spacing,
        stored_type: t,
        voxel_type: t,
        endian: Endian::Little,
        encoding: Encoding::Zarr,
        sources: vec![DataSource::at(r.dir, 0)],
        scaling: None,
        field: None,
        time_spacing: None,
        detail: Some(format!("{}; z chunks of {cz} layers", r.detail)),
    })
}

/// An opened array with its leading size-1 axes.
struct Opened {
    array: Array<FilesystemStore>,
    lead: usize,
    name: String,
}

fn open_array(h: &VolumeHeader) -> Result<Opened> {
    let dir = &h.sources[0].path;
    let name = dir.display().to_string();
    let store = FilesystemStore::new(dir).map_err(|e| {
        VolumeError::format(
            name.clone(),
            format!("cannot be opened as a Zarr store: {e}"),
        )
    })?;
    let array = Array::open(Arc::new(store), "/").map_err(|e| {
        VolumeError::format(
            name.clone(),
            format!(
                "cannot be opened as a Zarr array: {e}; voxmix decodes the bytes, transpose, \
                 gzip, zstd, blosc, crc32c and sharding codecs (re-encode others with one of these)"
            ),
        )
    })?;
    let lead = array.dimensionality().saturating_sub(3);
    Ok(Opened { array, lead, name })
}

/// Layers `[z0, z1)` of the array, all of y and x.
fn read_band(
    o: &Opened,
    t: VoxelType,
    dims: [usize; 3],
    z0: usize,
    z1: usize,
) -> Result<VoxelData> {
    let mut ranges: Vec<std::ops::Range<u64>> = vec![0..1; o.lead];
    ranges.push(z0 as u64..z1 as u64);
    ranges.push(0..dims[1] as u64);
    ranges.push(0..dims[0] as u64);
    let subset = ArraySubset::new_with_ranges(&ranges);
    let err = |e: zarrs::array::ArrayError| {
        VolumeError::format(
            o.name.clone(),
            format!("layers {z0}..{z1} cannot be read: {e}"),
        )
    };
    let a = &o.array;
    Ok(match t {
        VoxelType::U8 => VoxelData::U8(a.retrieve_array_subset(&subset).map_err(err)?),
        VoxelType::I8 => VoxelData::I8(a.retrieve_array_subset(&subset).map_err(err)?),
        VoxelType::U16 => VoxelData::U16(a.retrieve_array_subset(&subset).map_err(err)?),
        VoxelType::I16 => VoxelData::I16(a.retrieve_array_subset(&subset).map_err(err)?),
        VoxelType::U32 => VoxelData::U32(a.retrieve_array_subset(&subset).map_err(err)?),
        VoxelType::I32 => VoxelData::I32(a.retrieve_array_subset(&subset).map_err(err)?),
        VoxelType::F32 => VoxelData::F32(a.retrieve_array_subset(&subset).map_err(err)?),
        VoxelType::F64 => VoxelData::F64(a.retrieve_array_subset(&subset).map_err(err)?),
    })
}

/// Checks that the array zarrs opened is the one the metadata described.
fn check_opened(o: &Opened, h: &VolumeHeader) -> Result<()> {
    let dt = o.array.data_type();
    let same = match h.stored_type {
        VoxelType::U8 => dt.is::<UInt8DataType>(),
        VoxelType::I8 => dt.is::<Int8DataType>(),
        VoxelType::U16 => dt.is::<UInt16DataType>(),
        VoxelType::I16 => dt.is::<Int16DataType>(),
        VoxelType::U32 => dt.is::<UInt32DataType>(),
        VoxelType::I32 => dt.is::<Int32DataType>(),
        VoxelType::F32 => dt.is::<Float32DataType>(),
        VoxelType::F64 => dt.is::<Float64DataType>(),
    };
    if !same {
        return Err(VolumeError::format(
            o.name.clone(),
            format!(
                "its data type is not the {} its metadata names; rewrite the store",
                h.stored_type.name()
            ),
        ));
    }
    Ok(())
}

/// Loads the whole array of a probed header.
pub(crate) fn load(h: &VolumeHeader) -> Result<VoxelData> {
    let o = open_array(h)?;
    check_opened(&o, h)?;
    read_band(&o, h.stored_type, h.dims, 0, h.dims[2])
}

/// A Zarr array read in chunk-aligned z-bands: a band of whole chunks is decoded once and
/// the slabs inside it are copied from it.
pub struct ZarrSource {
    opened: Opened,
    dims: [usize; 3],
    spacing: [f64; 3],
    voxel_type: VoxelType,
    chunk_z: usize,
    invalid: InvalidPolicy,
    band: Option<(usize, usize, Volume)>,
}

impl ZarrSource {
    /// Opens the array of a probed Zarr header.
    ///
    /// # Errors
    /// The array cannot be opened or is not what its metadata said.
    pub fn open(h: &VolumeHeader, opts: &OpenOptions) -> Result<Self> {
        let opened = open_array(h)?;
        check_opened(&opened, h)?;
        let node = read_node(&h.sources[0].path)?;
        let chunk_z = match &node.array {
            Some(m) => array_layout(m, &node.file)?.1,
            None => 1,
        };
        Ok(Self {
            opened,
            dims: h.dims,
            spacing: h.spacing,
            voxel_type: h.stored_type,
            chunk_z: chunk_z.clamp(1, h.dims[2]),
            invalid: opts.invalid,
            band: None,
        })
    }
}

impl SlabSource for ZarrSource {
    fn dims(&self) -> [usize; 3] {
        self.dims
    }
    fn spacing(&self) -> [f64; 3] {
        self.spacing
    }
    fn name(&self) -> &str {
        &self.opened.name
    }
    fn voxel_type(&self) -> VoxelType {
        self.voxel_type
    }
    fn kind(&self) -> &'static str {
        "Zarr chunks"
    }
    fn in_core(&self) -> bool {
        false
    }
    fn read_layers(&mut self, z0: usize, z1: usize) -> Result<Volume> {
        if let Some((a, b, band)) = &self.band {
            if *a <= z0 && z1 <= *b {
                return Ok(super::slab::slice_layers(band, z0 - a, z1 - a));
            }
        }
        // Layers of the old band the new one still needs (the ghost layer below a slab) are
        // kept, so that no chunk is decoded twice in a pass.
        let kept = match &self.band {
            Some((a, b, band)) if *a <= z0 && z0 < *b => {
                Some((*b, super::slab::slice_layers(band, z0 - a, b - a)))
            }
            _ => None,
        };
        let cz = self.chunk_z;
        let a = if kept.is_some() { z0 } else { z0 / cz * cz };
        let from = kept.as_ref().map_or(a, |(b, _)| *b);
        let b = z1.div_ceil(cz).saturating_mul(cz).min(self.dims[2]);
        self.band = None; // free the old band before decoding the next
        let fresh = read_band(&self.opened, self.voxel_type, self.dims, from, b)?;
        if self.invalid == InvalidPolicy::Error {
            super::load::check_finite(
                &self.opened.name,
                &fresh,
                [self.dims[0], self.dims[1], b - from],
            )?;
        }
        let data = match kept {
            Some((_, k)) => concat(k.data, fresh),
            None => fresh,
        };
        let vol = Volume {
            dims: [self.dims[0], self.dims[1], b - a],
            spacing: self.spacing,
            data,
            source: self.opened.name.clone(),
        };
        let slab = super::slab::slice_layers(&vol, z0 - a, z1 - a);
        self.band = Some((a, b, vol));
        Ok(slab)
    }
}

/// `a` followed by `b` (both of one type, as every band of one array is).
fn concat(a: VoxelData, b: VoxelData) -> VoxelData {
    fn cat<T>(mut a: Vec<T>, b: Vec<T>) -> Vec<T> {
        a.extend(b);
        a
    }
    match (a, b) {
        (VoxelData::U8(a), VoxelData::U8(b)) => VoxelData::U8(cat(a, b)),
        (VoxelData::I8(a), VoxelData::I8(b)) => VoxelData::I8(cat(a, b)),
        (VoxelData::U16(a), VoxelData::U16(b)) => VoxelData::U16(cat(a, b)),
        (VoxelData::I16(a), VoxelData::I16(b)) => VoxelData::I16(cat(a, b)),
        (VoxelData::U32(a), VoxelData::U32(b)) => VoxelData::U32(cat(a, b)),
        (VoxelData::I32(a), VoxelData::I32(b)) => VoxelData::I32(cat(a, b)),
        (VoxelData::F32(a), VoxelData::F32(b)) => VoxelData::F32(cat(a, b)),
        (VoxelData::F64(a), VoxelData::F64(b)) => VoxelData::F64(cat(a, b)),
        (_, b) => b,
    }
}

/// Compression inside the shards of a written store.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ZarrCodec {
    /// No compression.
    None,
    /// gzip at this level (0–9).
    Gzip(u32),
    /// Zstandard at this level (−7–22).
    Zstd(i32),
}

/// How [`write_ome_zarr`] lays the store out.
#[derive(Clone, Debug)]
pub struct ZarrWriteOptions {
    /// Edge of the (inner) chunks, in voxels (clamped to the volume's sizes).
    pub chunk: usize,
    /// Pyramid levels, the full-resolution level included; `None`: halve until the largest
    /// side is at most `chunk`.
    pub levels: Option<usize>,
    /// Compression.
    pub codec: ZarrCodec,
    /// The image's name in the OME metadata.
    pub name: String,
    /// Unit of the spacing (an OME space unit such as `millimeter`), if known.
    pub unit: Option<String>,
}

impl Default for ZarrWriteOptions {
    fn default() -> Self {
        Self {
            chunk: 64,
            levels: None,
            codec: ZarrCodec::Gzip(5),
            name: "image".into(),
            unit: None,
        }
    }
}

/// What [`write_ome_zarr`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct ZarrSummary {
    /// x, y, z sizes of each level, finest first.
    pub levels: Vec<[usize; 3]>,
    /// Bytes on disk.
    pub bytes: u64,
}

/// Sizes of a pyramid over `dims`.
pub fn pyramid_dims(dims: [usize; 3], chunk: usize, levels: Option<usize>) -> Vec<[usize; 3]> {
    let mut out = vec![dims];
    loop {
        let last = out[out.len() - 1];
        let done = match levels {
            Some(n) => out.len() >= n.max(1),
            None => last.iter().copied().max().unwrap_or(1) <= chunk.max(1) || out.len() >= 12,
        };
        if done || last.iter().all(|&d| d == 1) {
            return out;
        }
        out.push(last.map(|d| d.div_ceil(2)));
    }
}

/// Voxel types with the arithmetic of the box mean.
trait Sample: zarrs::array::ElementOwned + Copy + Default + 'static {
    fn to_f64(self) -> f64;
    fn from_f64(x: f64) -> Self;
}

macro_rules! int_sample {
    ($($t:ty),*) => {$(
        impl Sample for $t {
            fn to_f64(self) -> f64 { self as f64 }
            fn from_f64(x: f64) -> Self { x.round().clamp(<$t>::MIN as f64, <$t>::MAX as f64) as $t }
        }
    )*};
}
int_sample!(u8, i8, u16, i16, u32, i32);
impl Sample for f32 {
    fn to_f64(self) -> f64 {
        f64::from(self)
    }
    fn from_f64(x: f64) -> Self {
        x as f32
    }
}
impl Sample for f64 {
    fn to_f64(self) -> f64 {
        self
    }
    fn from_f64(x: f64) -> Self {
        x
    }
}

/// The 2×2×2 box mean of `v` (dims `d`, x fastest) onto dims `⌈d/2⌉` (edge boxes average
/// the voxels they hold). The f64 reference of the pyramid levels.
pub fn box_mean<T: Copy>(
    v: &[T],
    d: [usize; 3],
    to: impl Fn(T) -> f64,
    from: impl Fn(f64) -> T,
) -> Vec<T> {
    let o = d.map(|n| n.div_ceil(2));
    let mut out = Vec::with_capacity(o[0] * o[1] * o[2]);
    for z in 0..o[2] {
        for y in 0..o[1] {
            for x in 0..o[0] {
                let mut sum = 0.0;
                let mut n = 0u32;
                for zz in 2 * z..(2 * z + 2).min(d[2]) {
                    for yy in 2 * y..(2 * y + 2).min(d[1]) {
                        for xx in 2 * x..(2 * x + 2).min(d[0]) {
                            sum += to(v[(zz * d[1] + yy) * d[0] + xx]);
                            n += 1;
                        }
                    }
                }
                out.push(from(sum / f64::from(n)));
            }
        }
    }
    out
}

fn zarr_err(name: &Path, what: &str, e: impl std::fmt::Display) -> VolumeError {
    VolumeError::format(name.display().to_string(), format!("{what}: {e}"))
}

/// Creates the (sharded, compressed) array of one level.
fn create_level(
    store: &Arc<FilesystemStore>,
    level: usize,
    dims: [usize; 3],
    t: VoxelType,
    o: &ZarrWriteOptions,
    out: &Path,
) -> Result<(Array<FilesystemStore>, usize)> {
    use zarrs::array::data_type;
    let c = o.chunk.max(1);
    let chunk = [dims[2].min(c), dims[1].min(c), dims[0].min(c)];
    // A shard is one chunk deep and up to 4 chunks wide, so that one band fills whole shards.
    let shard = [
        chunk[0],
        chunk[1] * dims[1].div_ceil(chunk[1]).min(4),
        chunk[2] * dims[0].div_ceil(chunk[2]).min(4),
    ];
    let shape = vec![dims[2] as u64, dims[1] as u64, dims[0] as u64];
    let (dt, fill): (zarrs::array::DataType, zarrs::array::FillValue) = match t {
        VoxelType::U8 => (data_type::uint8(), 0u8.into()),
        VoxelType::I8 => (data_type::int8(), 0i8.into()),
        VoxelType::U16 => (data_type::uint16(), 0u16.into()),
        VoxelType::I16 => (data_type::int16(), 0i16.into()),
        VoxelType::U32 => (data_type::uint32(), 0u32.into()),
        VoxelType::I32 => (data_type::int32(), 0i32.into()),
        VoxelType::F32 => (data_type::float32(), 0f32.into()),
        VoxelType::F64 => (data_type::float64(), 0f64.into()),
    };
    let mut b = ArrayBuilder::new(shape, shard.map(|s| s as u64).to_vec(), dt, fill);
    b.subchunk_shape(chunk.map(|s| s as u64).to_vec());
    let codecs: Vec<Arc<dyn zarrs::array::codec::api::BytesToBytesCodecTraits>> = match o.codec {
        ZarrCodec::None => vec![],
        ZarrCodec::Gzip(l) => vec![Arc::new(
            zarrs::array::codec::GzipCodec::new(l.min(9))
                .map_err(|e| zarr_err(out, "gzip level", e))?,
        )],
        ZarrCodec::Zstd(l) => vec![Arc::new(zarrs::array::codec::ZstdCodec::new(l, false))],
    };
    b.bytes_to_bytes_codecs(codecs);
    b.dimension_names(["z", "y", "x"].into());
    let array = b
        .build(store.clone(), &format!("/{level}"))
        .map_err(|e| zarr_err(out, "cannot create the array", e))?;
    array
        .store_metadata()
        .map_err(|e| zarr_err(out, "cannot write the array metadata", e))?;
    Ok((array, chunk[0]))
}

/// Stores layers `[z0, z0 + nz)` of a level.
fn store_band(
    a: &Array<FilesystemStore>,
    dims: [usize; 3],
    z0: usize,
    data: &VoxelData,
    out: &Path,
) -> Result<()> {
    let nz = data.len() / (dims[0] * dims[1]).max(1);
    let subset = ArraySubset::new_with_ranges(&[
        z0 as u64..(z0 + nz) as u64,
        0..dims[1] as u64,
        0..dims[0] as u64,
    ]);
    let r = each_data!(data, v => a.store_array_subset(&subset, v.as_slice()));
    r.map_err(|e| zarr_err(out, &format!("cannot write layers {z0}..{}", z0 + nz), e))
}

fn halve<T: Sample>(v: &[T], d: [usize; 3]) -> Vec<T> {
    box_mean(v, d, T::to_f64, T::from_f64)
}

/// The box mean of a band of voxel data.
fn halve_data(data: &VoxelData, d: [usize; 3]) -> VoxelData {
    map_data!(data, v => halve(v, d))
}

fn dir_bytes(p: &Path) -> u64 {
    std::fs::read_dir(p).map_or(0, |rd| {
        rd.flatten()
            .map(|e| match e.file_type() {
                Ok(t) if t.is_dir() => dir_bytes(&e.path()),
                _ => e.metadata().map_or(0, |m| m.len()),
            })
            .sum()
    })
}

/// Writes `src` as an OME-Zarr 0.5 image at `out` (see the module docs); `progress` gets
/// (layers done, layers in all) over every level.
///
/// # Errors
/// `out` exists and is not a Zarr store; read errors of `src`; write errors. Nothing is left
/// at `out` on error (an existing store there stays as it was).
pub fn write_ome_zarr(
    src: &mut dyn SlabSource,
    out: &Path,
    o: &ZarrWriteOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ZarrSummary> {
    let name = out.display().to_string();
    if out.exists()
        && !(is_zarr(out) || std::fs::read_dir(out).is_ok_and(|mut d| d.next().is_none()))
    {
        return Err(VolumeError::format(
            name,
            "exists and is not a Zarr store; give another output name (voxmix replaces only Zarr stores)",
        ));
    }
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let base = out
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("out.zarr");
    let tmp = parent.join(format!(".{base}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(|e| VolumeError::io(tmp.display().to_string(), e))?;
    let r = write_into(src, &tmp, o, progress);
    match r {
        Ok(levels) => {
            let old = parent.join(format!(".{base}.old-{}", std::process::id()));
            if out.exists() {
                std::fs::rename(out, &old).map_err(|e| VolumeError::io(name.clone(), e))?;
            }
            if let Err(e) = std::fs::rename(&tmp, out) {
                let _ = std::fs::rename(&old, out);
                let _ = std::fs::remove_dir_all(&tmp);
                return Err(VolumeError::io(name, e));
            }
            let _ = std::fs::remove_dir_all(&old);
            Ok(ZarrSummary {
                levels,
                bytes: dir_bytes(out),
            })
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            Err(e)
        }
    }
}

fn write_into(
    src: &mut dyn SlabSource,
    tmp: &Path,
    o: &ZarrWriteOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<[usize; 3]>> {
    let store = Arc::new(
        FilesystemStore::new(tmp).map_err(|e| zarr_err(tmp, "cannot create a Zarr store", e))?,
    );
    let dims = src.dims();
    let spacing = src.spacing();
    let t = src.voxel_type();
    let levels = pyramid_dims(dims, o.chunk, o.levels);
    let total: usize = levels.iter().map(|d| d[2]).sum();
    let mut done = 0;
    progress(done, total);
    // Level 0: the source, band by band.
    let (a0, cz) = create_level(&store, 0, dims, t, o, tmp)?;
    let mut z = 0;
    while z < dims[2] {
        let z1 = (z + cz).min(dims[2]);
        let slab = src.read_layers(z, z1)?;
        store_band(&a0, dims, z, &slab.data, tmp)?;
        done += z1 - z;
        progress(done, total);
        z = z1;
    }
    // Each coarser level from the one before, read back from the store.
    let mut prev = a0;
    for k in 1..levels.len() {
        let (pd, d) = (levels[k - 1], levels[k]);
        let (a, cz) = create_level(&store, k, d, t, o, tmp)?;
        let opened = Opened {
            array: prev,
            lead: 0,
            name: tmp.join(format!("{}", k - 1)).display().to_string(),
        };
        let mut z = 0;
        while z < d[2] {
            let z1 = (z + cz).min(d[2]);
            let (p0, p1) = (2 * z, (2 * z1).min(pd[2]));
            let band = read_band(&opened, t, pd, p0, p1)?;
            let half = halve_data(&band, [pd[0], pd[1], p1 - p0]);
            store_band(&a, d, z, &half, tmp)?;
            done += z1 - z;
            progress(done, total);
            z = z1;
        }
        prev = a;
    }
    // The OME multiscale on the root group.
    let unit = o.unit.clone();
    let axis = |n: &str| {
        let mut a = json!({"name": n, "type": "space"});
        if let Some(u) = &unit {
            a["unit"] = json!(u);
        }
        a
    };
    let datasets: Vec<Value> = (0..levels.len())
        .map(|k| {
            let f = f64::from(1u32 << k.min(31));
            let s = [spacing[2] * f, spacing[1] * f, spacing[0] * f];
            let tr = [
                spacing[2] * (f - 1.0) / 2.0,
                spacing[1] * (f - 1.0) / 2.0,
                spacing[0] * (f - 1.0) / 2.0,
            ];
            json!({"path": k.to_string(), "coordinateTransformations": [
                {"type": "scale", "scale": s},
                {"type": "translation", "translation": tr},
            ]})
        })
        .collect();
    let attrs = json!({"ome": {"version": "0.5", "multiscales": [{
        "name": o.name,
        "axes": [axis("z"), axis("y"), axis("x")],
        "datasets": datasets,
        "type": "mean",
        "metadata": {"method": "voxmix convert: 2x2x2 box mean, sizes rounded up"},
    }]}});
    let attrs = attrs.as_object().cloned().unwrap_or_default();
    let mut g = zarrs::group::GroupBuilder::new();
    g.attributes(attrs);
    g.build(store, "/")
        .map_err(|e| zarr_err(tmp, "cannot create the root group", e))?
        .store_metadata()
        .map_err(|e| zarr_err(tmp, "cannot write the root group metadata", e))?;
    Ok(levels)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pyramid_halves_until_one_chunk() {
        assert_eq!(
            pyramid_dims([256, 256, 94], 64, None),
            vec![[256, 256, 94], [128, 128, 47], [64, 64, 24]]
        );
        assert_eq!(
            pyramid_dims([5, 3, 1], 2, None),
            vec![[5, 3, 1], [3, 2, 1], [2, 1, 1]]
        );
        assert_eq!(pyramid_dims([8, 8, 8], 64, Some(3)).len(), 3);
        assert_eq!(pyramid_dims([1, 1, 1], 64, Some(3)), vec![[1, 1, 1]]);
    }

    #[test]
    fn box_mean_averages_what_each_box_holds() {
        // 3×1×1: boxes {0,1} and {2}.
        let v = [1.0, 4.0, 7.0];
        assert_eq!(box_mean(&v, [3, 1, 1], |x| x, |x| x), vec![2.5, 7.0]);
        // 2×2×2 of u8 rounds to nearest: mean of 0..8 is 3.5 → 4.
        let v: Vec<u8> = (0..8).collect();
        assert_eq!(
            box_mean(&v, [2, 2, 2], f64::from, |x| x.round() as u8),
            vec![4]
        );
        assert_eq!(<u8 as Sample>::from_f64(300.0), 255);
        assert_eq!(<i16 as Sample>::from_f64(-2.5), -3);
    }

    #[test]
    fn scale_of_finds_the_scale_among_the_transformations() {
        let t = json!([{"type": "translation", "translation": [1, 2, 3]}, {"type": "scale", "scale": [0.5, 1, 2]}]);
        assert_eq!(scale_of(&t), Ok(Some(vec![0.5, 1.0, 2.0])));
        assert_eq!(scale_of(&json!([])), Ok(None));
        assert!(scale_of(&json!([{"type": "scale", "scale": ["a"]}])).is_err());
        assert_eq!(spatial(&[1.0, 1.0, 3.0, 2.0, 0.5]), [0.5, 2.0, 3.0]);
    }
}
