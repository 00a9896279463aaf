//! Zarr and OME-Zarr (docs/formats.md#ome-zarr): `voxmix convert` round-trips the shipped
//! volume exactly and builds its pyramid as the 2×2×2 box mean (checked against an
//! independent f64 twin here); stores written by hand, byte by byte, in Zarr v2 (OME 0.4,
//! a leading channel axis, a missing chunk that reads as the fill value) and Zarr v3
//! (big-endian float32) read back exactly; the banded slab source equals a full load; a fit
//! of the converted store equals the fit of the original, in core and streamed; broken
//! stores fail in one line naming the metadata file and the field, and a failed conversion
//! leaves nothing behind.
//! Guards: `volume::zarr`, `app::convert`, the explorer's level choice (`zarr::levels`).

use std::path::Path;

use crate::support;

use support::cli::{succeeded, voxmix};
use support::models::assert_same_mixture;
use voxmix::volume::{self, open_slabs, FileFormat, OpenOptions, VoxelData};

fn convert(input: &Path, out: &Path, extra: &[&str]) {
    let o = voxmix()
        .arg("convert")
        .arg(input)
        .arg("-o")
        .arg(out)
        .args(extra)
        .output()
        .expect("run convert");
    succeeded(&o);
}

fn i16s(d: &VoxelData) -> &[i16] {
    match d {
        VoxelData::I16(v) => v,
        other => panic!("expected int16 voxels, got {:?}", other.voxel_type()),
    }
}

/// The 2×2×2 box mean, written independently of the library's: every input voxel adds
/// itself to its output box, then each box divides by what it received.
fn box_mean_twin(v: &[i16], d: [usize; 3]) -> (Vec<i16>, [usize; 3]) {
    let o = [d[0].div_ceil(2), d[1].div_ceil(2), d[2].div_ceil(2)];
    let mut sum = vec![0f64; o[0] * o[1] * o[2]];
    let mut n = vec![0u32; sum.len()];
    for z in 0..d[2] {
        for y in 0..d[1] {
            for x in 0..d[0] {
                let j = ((z / 2) * o[1] + y / 2) * o[0] + x / 2;
                sum[j] += f64::from(v[(z * d[1] + y) * d[0] + x]);
                n[j] += 1;
            }
        }
    }
    let out = sum
        .iter()
        .zip(&n)
        .map(|(s, &c)| (s / f64::from(c)).round() as i16)
        .collect();
    (out, o)
}

/// `voxmix convert` of the shipped CT head: level 0 equals the NRRD voxel for voxel with
/// its spacing; levels 1 and 2 equal the twin's box means with twice and four times the
/// spacing; the store is OME-Zarr 0.5 with dimension names z, y, x; re-converting over it
/// replaces it.
#[test]
fn convert_round_trips_and_builds_the_box_mean_pyramid() {
    let d = tempfile::tempdir().expect("tempdir");
    let store = d.path().join("headsq.ome.zarr");
    convert(&support::headsq(), &store, &["--chunk", "32"]);
    let o = OpenOptions::default();
    let orig = volume::open(&support::headsq(), &o).expect("nrrd");
    let h = volume::probe(&store, &o).expect("probe");
    assert_eq!(h.format, FileFormat::Zarr);
    let detail = h.detail.clone().unwrap_or_default();
    assert!(
        detail.contains("OME-Zarr 0.5") && detail.contains("level 0 of 3"),
        "{detail}"
    );
    let z = volume::open(&store, &o).expect("zarr");
    assert_eq!(z.dims, orig.dims);
    assert_eq!(z.spacing, orig.spacing);
    assert_eq!(
        i16s(&z.data),
        i16s(&orig.data),
        "level 0 differs from the NRRD"
    );
    // The pyramid.
    let (mut expect, mut dims) = (i16s(&orig.data).to_vec(), orig.dims);
    for level in 1..3 {
        (expect, dims) = box_mean_twin(&expect, dims);
        let lv = volume::open(&store.join(level.to_string()), &o).expect("level");
        assert_eq!(lv.dims, dims, "level {level}");
        let f = f64::from(1u32 << level);
        for a in 0..3 {
            assert!(
                (lv.spacing[a] - orig.spacing[a] * f).abs() < 1e-12,
                "level {level} spacing {:?}",
                lv.spacing
            );
        }
        assert_eq!(
            i16s(&lv.data),
            expect.as_slice(),
            "level {level} is not the box mean"
        );
    }
    assert!(!store.join("3").exists(), "a fourth level for sides ≤ 32");
    // The levels as the explorer sees them (it opens the finest that fits the device).
    let levels = volume::zarr::levels(&store)
        .expect("levels")
        .expect("a multiscale");
    let dims: Vec<[usize; 3]> = levels.iter().map(|l| l.dims).collect();
    assert_eq!(dims, [[64, 64, 93], [32, 32, 47], [16, 16, 24]]);
    assert_eq!(levels[2].spacing, [12.8, 12.8, 6.0]);
    assert_eq!(levels[1].path, store.join("1"));
    assert_eq!(volume::zarr::levels(&store.join("1")).expect("level"), None);
    assert_eq!(
        volume::zarr::levels(&support::headsq()).expect("nrrd"),
        None
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(store.join("zarr.json")).expect("root"))
            .expect("json");
    assert_eq!(meta["attributes"]["ome"]["version"], "0.5");
    assert_eq!(
        meta["attributes"]["ome"]["multiscales"][0]["datasets"]
            .as_array()
            .map(Vec::len),
        Some(3)
    );
    let arr: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(store.join("0/zarr.json")).expect("array"))
            .expect("json");
    assert_eq!(arr["dimension_names"], serde_json::json!(["z", "y", "x"]));
    assert_eq!(arr["shape"], serde_json::json!([93, 64, 64]));
    // Converting again (zstd, two levels) replaces the store.
    convert(
        &support::headsq(),
        &store,
        &["--codec", "zstd", "--levels", "2"],
    );
    assert!(store.join("1").exists() && !store.join("2").exists());
    let again = volume::open(&store, &o).expect("zarr again");
    assert_eq!(i16s(&again.data), i16s(&orig.data));
    let siblings: Vec<_> = std::fs::read_dir(d.path())
        .expect("dir")
        .flatten()
        .map(|e| e.file_name())
        .collect();
    assert_eq!(siblings.len(), 1, "temporary folders left: {siblings:?}");
}

/// The banded slab source hands out exactly the layers of a full load, for slabs that
/// overlap by a ghost layer, start over, and straddle chunk bands; `fit` of the converted
/// store equals `fit` of the NRRD (log-likelihood within 1e-9, same components) both in core
/// and streamed, and the streamed fit says it read Zarr chunks.
#[test]
fn streamed_store_equals_in_core_and_fits_the_same() {
    let d = tempfile::tempdir().expect("tempdir");
    let store = d.path().join("h.zarr");
    convert(&support::headsq(), &store, &["--chunk", "16"]);
    let o = OpenOptions::default();
    let full = volume::open(&store, &o).expect("open");
    let mut src = open_slabs(&store, &o).expect("slabs");
    assert_eq!(src.kind(), "Zarr chunks");
    assert!(!src.in_core());
    for pass in 0..2 {
        let mut z0 = 0;
        while z0 < 93 {
            let z1 = (z0 + 7 + pass).min(93);
            let slab = src.read_layers(z0, z1).expect("slab");
            let want = volume::slab::slice_layers(&full, z0, z1);
            assert_eq!(slab.dims, want.dims);
            assert_eq!(i16s(&slab.data), i16s(&want.data), "layers {z0}..{z1}");
            z0 = if z1 == 93 { 93 } else { z1 - 1 };
        }
    }
    let fit = |input: &Path, read: &str, name: &str| {
        let m = d.path().join(name);
        let out = voxmix()
            .arg("fit")
            .arg(input)
            .args(["-k", "3", "--read", read, "-o"])
            .arg(&m)
            .output()
            .expect("run fit");
        succeeded(&out);
        voxmix::gmm::model::Model::load(&m).expect("model")
    };
    let reference = fit(&support::headsq(), "in-core", "nrrd.json");
    for read in ["in-core", "streamed"] {
        let m = fit(&store, read, &format!("zarr-{read}.json"));
        let info = m.fit.as_ref().expect("fit");
        let (a, b) = (
            info.log_likelihood_per_voxel,
            reference
                .fit
                .as_ref()
                .expect("fit")
                .log_likelihood_per_voxel,
        );
        assert!(
            (a - b).abs() <= 1e-9 * b.abs().max(1.0),
            "{read}: {a} vs {b}"
        );
        assert_same_mixture(&m, &reference, 1e-9, read);
        if read == "streamed" {
            let input = info.extra["input"].as_str().unwrap_or_default();
            assert!(input.contains("Zarr"), "streamed input: {input}");
        }
    }
}

/// The value a hand-made store holds at (x, y, z).
fn value(x: usize, y: usize, z: usize) -> f64 {
    (x as f64) * 3.0 - (y as f64) * 17.0 + (z as f64) * 101.0 - 50.0
}

/// Writes every chunk of an array of `shape` (C order) with chunks `chunk`, each chunk full
/// size (edge chunks padded with `pad`), skipping the chunk `skip`; `key` names a chunk's
/// file, `enc` encodes one element.
fn write_chunks(
    dir: &Path,
    shape: &[usize],
    chunk: &[usize],
    skip: &[usize],
    pad: f64,
    key: impl Fn(&[usize]) -> String,
    enc: impl Fn(f64) -> Vec<u8>,
) {
    let grid: Vec<usize> = shape
        .iter()
        .zip(chunk)
        .map(|(s, c)| s.div_ceil(*c))
        .collect();
    let n = shape.len();
    let count: usize = grid.iter().product();
    for ci in 0..count {
        let mut idx = vec![0; n];
        let mut r = ci;
        for a in (0..n).rev() {
            idx[a] = r % grid[a];
            r /= grid[a];
        }
        if idx == skip {
            continue;
        }
        let mut bytes = Vec::new();
        let inner: usize = chunk.iter().product();
        for e in 0..inner {
            let mut pos = vec![0; n];
            let mut r = e;
            for a in (0..n).rev() {
                pos[a] = idx[a] * chunk[a] + r % chunk[a];
                r /= chunk[a];
            }
            let inside = pos.iter().zip(shape).all(|(p, s)| p < s);
            let v = if inside {
                value(pos[n - 1], pos[n - 2], pos[n - 3])
            } else {
                pad
            };
            bytes.extend(enc(v));
        }
        let p = dir.join(key(&idx));
        std::fs::create_dir_all(p.parent().expect("parent")).expect("mkdir");
        std::fs::write(p, bytes).expect("chunk");
    }
}

/// The v2 stores' volume: 7 × 5 × 4 int16 of [`value`], spacing (0.25, 0.5, 2), and the
/// fill value −7 where the chunk (0, 1, 1, 0) was never written (z 3.., y 4.., x 0..5).
fn assert_v2_store(vol: &voxmix::volume::Volume, what: &str) {
    let (nx, ny, nz) = (7usize, 5usize, 4usize);
    assert_eq!(vol.dims, [nx, ny, nz], "{what}");
    assert_eq!(vol.spacing, [0.25, 0.5, 2.0], "{what}");
    let got = i16s(&vol.data);
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let want = if z >= 3 && y >= 4 && x < 5 {
                    -7
                } else {
                    value(x, y, z) as i16
                };
                assert_eq!(
                    got[(z * ny + y) * nx + x],
                    want,
                    "{what}: voxel {x},{y},{z}"
                );
            }
        }
    }
}

/// A Zarr v2 store as OME 0.4 tools write it (axes c, z, y, x with one channel, int16,
/// uncompressed, `.`-separated chunk keys) and a Zarr v3 one (big-endian float32, `/`
/// keys, OME 0.5 group), both written here byte by byte, read back exactly, with the
/// spacing of their scale transformations and the fill value where a chunk is missing.
#[test]
fn reads_stores_written_by_hand_in_v2_and_v3() {
    let d = tempfile::tempdir().expect("tempdir");
    let (nx, ny, nz) = (7usize, 5usize, 4usize);
    // v2 / OME 0.4.
    let v2 = d.path().join("v2.zarr");
    std::fs::create_dir_all(v2.join("0")).expect("mkdir");
    std::fs::write(v2.join(".zgroup"), r#"{"zarr_format": 2}"#).expect("zgroup");
    std::fs::write(
        v2.join(".zattrs"),
        r#"{"multiscales": [{"version": "0.4", "axes": [
            {"name": "c", "type": "channel"},
            {"name": "z", "type": "space", "unit": "micrometer"},
            {"name": "y", "type": "space", "unit": "micrometer"},
            {"name": "x", "type": "space", "unit": "micrometer"}],
          "datasets": [{"path": "0", "coordinateTransformations": [{"type": "scale", "scale": [1, 2.0, 0.5, 0.25]}]}]}]}"#,
    )
    .expect("zattrs");
    std::fs::write(
        v2.join("0/.zarray"),
        r#"{"zarr_format": 2, "shape": [1, 4, 5, 7], "chunks": [1, 3, 4, 5], "dtype": "<i2",
            "compressor": null, "fill_value": -7, "order": "C", "filters": null}"#,
    )
    .expect("zarray");
    write_chunks(
        &v2.join("0"),
        &[1, nz, ny, nx],
        &[1, 3, 4, 5],
        &[0, 1, 1, 0],
        0.0,
        |i| {
            i.iter()
                .map(ToString::to_string)
                .collect::<Vec<_>>()
                .join(".")
        },
        |v| (v as i16).to_le_bytes().to_vec(),
    );
    let vol = volume::open(&v2, &OpenOptions::default()).expect("v2 store");
    assert_v2_store(&vol, "hand-written v2");
    let h = volume::probe(&v2, &OpenOptions::default()).expect("probe");
    assert!(
        h.detail.as_deref().unwrap_or("").contains("OME-Zarr 0.4"),
        "{:?}",
        h.detail
    );
    // v3, big-endian float32, OME 0.5 group around it; the level folder opens alone too.
    let v3 = d.path().join("v3.zarr");
    std::fs::create_dir_all(v3.join("s0")).expect("mkdir");
    std::fs::write(
        v3.join("zarr.json"),
        r#"{"zarr_format": 3, "node_type": "group", "attributes": {"ome": {"version": "0.5",
            "multiscales": [{"axes": [{"name": "z", "type": "space"}, {"name": "y", "type": "space"},
            {"name": "x", "type": "space"}], "datasets": [{"path": "s0",
            "coordinateTransformations": [{"type": "scale", "scale": [1.5, 0.5, 0.75]}]}]}]}}}"#,
    )
    .expect("group");
    std::fs::write(
        v3.join("s0/zarr.json"),
        r#"{"zarr_format": 3, "node_type": "array", "shape": [4, 5, 7], "data_type": "float32",
            "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [2, 3, 4]}},
            "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
            "fill_value": 0.5, "codecs": [{"name": "bytes", "configuration": {"endian": "big"}}],
            "dimension_names": ["z", "y", "x"], "attributes": {}}"#,
    )
    .expect("array");
    write_chunks(
        &v3.join("s0"),
        &[nz, ny, nx],
        &[2, 3, 4],
        &[1, 0, 1],
        0.0,
        |i| {
            format!(
                "c/{}",
                i.iter()
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
                    .join("/")
            )
        },
        |v| (v as f32).to_be_bytes().to_vec(),
    );
    for (path, spacing) in [
        (v3.clone(), [0.75, 0.5, 1.5]),
        (v3.join("s0"), [0.75, 0.5, 1.5]),
    ] {
        let vol = volume::open(&path, &OpenOptions::default()).expect("v3 store");
        assert_eq!(vol.dims, [nx, ny, nz]);
        assert_eq!(vol.spacing, spacing, "{}", path.display());
        let VoxelData::F32(got) = &vol.data else {
            panic!("float32 voxels expected")
        };
        for z in 0..nz {
            for y in 0..ny {
                for x in 0..nx {
                    // The skipped chunk [1, 0, 1] covers z 2..4, y 0..3, x 4..7.
                    let want = if z >= 2 && y < 3 && x >= 4 {
                        0.5
                    } else {
                        value(x, y, z) as f32
                    };
                    assert_eq!(got[(z * ny + y) * nx + x], want, "v3 voxel {x},{y},{z}");
                }
            }
        }
    }
}

/// Broken stores: each `voxmix info` fails with exit status 1 and one line that names the
/// metadata file and what is wrong; no panic.
#[test]
fn broken_stores_fail_in_one_line() {
    let d = tempfile::tempdir().expect("tempdir");
    let array = |shape: &str, dtype: &str| {
        format!(
            r#"{{"zarr_format": 3, "node_type": "array", "shape": {shape}, "data_type": "{dtype}",
            "chunk_grid": {{"name": "regular", "configuration": {{"chunk_shape": {shape}}}}},
            "chunk_key_encoding": {{"name": "default"}}, "fill_value": 0,
            "codecs": [{{"name": "bytes", "configuration": {{"endian": "little"}}}}]}}"#
        )
    };
    let cases = [
        ("json.zarr", "{\"zarr_format\": 3,".to_string(), "not valid JSON"),
        ("version.zarr", r#"{"zarr_format": 4, "node_type": "array"}"#.into(), "zarr_format"),
        ("channels.zarr", array("[3, 4, 5, 6]", "uint8"), "has 3 entries"),
        ("flat.zarr", array("[5, 6]", "uint8"), "2D array"),
        ("complex.zarr", array("[4, 5, 6]", "complex64"), "data_type"),
        ("group.zarr", r#"{"zarr_format": 3, "node_type": "group", "attributes": {}}"#.into(), "without OME multiscales"),
        (
            "datasets.zarr",
            r#"{"zarr_format": 3, "node_type": "group", "attributes": {"ome": {"version": "0.5", "multiscales": [{"axes": ["z", "y", "x"], "datasets": []}]}}}"#.into(),
            "datasets",
        ),
    ];
    for (name, json, what) in cases {
        let dir = d.path().join(name);
        std::fs::create_dir_all(&dir).expect("mkdir");
        std::fs::write(dir.join("zarr.json"), json).expect("write");
        let out = voxmix().arg("info").arg(&dir).output().expect("run info");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{name}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{name}: {err}");
        assert!(
            err.contains("zarr.json") && err.contains(what),
            "{name}: {err}"
        );
        assert!(!err.contains("panicked"), "{name}: {err}");
    }
}

/// A conversion that fails (a truncated input; an output name taken by a plain file) exits
/// with status 1 and leaves the folder as it was: no store, no temporary folder.
#[test]
fn failed_conversion_leaves_nothing() {
    let d = tempfile::tempdir().expect("tempdir");
    let raw = d.path().join("short_16x16x16_uint8.raw");
    std::fs::write(&raw, vec![7u8; 16 * 16 * 10]).expect("raw");
    let out = d.path().join("out.zarr");
    let r = voxmix()
        .arg("convert")
        .arg(&raw)
        .arg("-o")
        .arg(&out)
        .output()
        .expect("run");
    assert_eq!(
        r.status.code(),
        Some(1),
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );
    let taken = d.path().join("taken.zarr");
    std::fs::write(&taken, b"not a store").expect("file");
    let r = voxmix()
        .arg("convert")
        .arg(support::headsq())
        .arg("-o")
        .arg(&taken)
        .output()
        .expect("run");
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(
        err.contains("taken.zarr") && err.contains("not a Zarr store"),
        "{err}"
    );
    assert_eq!(std::fs::read(&taken).expect("file"), b"not a store");
    let mut left: Vec<String> = std::fs::read_dir(d.path())
        .expect("dir")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, ["short_16x16x16_uint8.raw", "taken.zarr"]);
}

/// Stores written by zarr-python (`tools/make_zarr_fixtures.py`, shipped in tests/data/zarr),
/// the codecs most OME-Zarr files in the wild use: a Zarr v2 / OME 0.4 image with Blosc lz4
/// (byte shuffle), a channel axis and a chunk never written (the fill value), and a Zarr v3 /
/// OME 0.5 image sharded with Blosc zstd (bit shuffle) and two levels. Both read exactly, in
/// core and in bands.
#[test]
fn reads_blosc_stores_written_by_zarr_python() {
    let o = OpenOptions::default();
    let v2 = support::data("zarr/blosc_v2.ome.zarr");
    let vol = volume::open(&v2, &o).expect("blosc v2 store");
    assert_v2_store(&vol, "zarr-python v2");
    let (nx, ny, nz) = (7usize, 5usize, 4usize);
    let v3 = support::data("zarr/blosc_v3.ome.zarr");
    let vol = volume::open(&v3, &o).expect("blosc v3 store");
    assert_eq!(vol.dims, [nx, ny, nz]);
    assert_eq!(vol.spacing, [0.75, 0.5, 1.5]);
    let VoxelData::U16(got) = &vol.data else {
        panic!("uint16 voxels expected")
    };
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let want = (value(x, y, z) + 200.0) as u16;
                assert_eq!(
                    got[(z * ny + y) * nx + x],
                    want,
                    "blosc v3 voxel {x},{y},{z}"
                );
            }
        }
    }
    let mut src = open_slabs(&v3, &o).expect("slabs");
    for (z0, z1) in [(0, 2), (1, 3), (2, 4), (0, 4)] {
        let slab = src.read_layers(z0, z1).expect("slab");
        let want = volume::slab::slice_layers(&vol, z0, z1);
        assert_eq!(slab.data, want.data, "layers {z0}..{z1}");
    }
    let l1 = volume::open(&v3.join("1"), &o).expect("level 1");
    assert_eq!(l1.dims, [4, 3, 2]);
    assert_eq!(l1.spacing, [1.5, 1.0, 3.0]);
    let VoxelData::U16(g1) = &l1.data else {
        panic!("uint16 voxels expected")
    };
    // zarr-python's level 1 is every other voxel of level 0.
    for z in 0..2 {
        for y in 0..3 {
            for x in 0..4 {
                let want = (value(2 * x, 2 * y, 2 * z) + 200.0) as u16;
                assert_eq!(g1[(z * 3 + y) * 4 + x], want, "level 1 voxel {x},{y},{z}");
            }
        }
    }
}
