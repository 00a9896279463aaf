//! Feature spaces with a derived x axis (docs/features.md#axis-specifications): legacy VTK
//! `VECTORS` read as written (ASCII and big-endian binary), flow-quantity volumes of a
//! closed-form field, and `fit --x q-criterion:FIELD` → model → `render`/`histogram` that
//! re-derive the same feature space from the model, with the flag errors.
//! Guards: `volume::open_vectors`, `features::flow::VectorField::{from_data, quantity_volume}`,
//! `app::args::{AxisArgs, XAxis}`.

use crate::support;

use std::path::Path;
use std::process::Command;

use voxmix::features::flow::{FlowQuantity, VectorField};
use voxmix::volume::{self, OpenOptions};

fn voxmix() -> Command {
    Command::new(env!("CARGO_BIN_EXE_voxmix"))
}

const CAROTID: &str = "tests/data/carotid_z20-24.vtk";

/// Solid-body rotation about z at rate `w`: u = ω × r = (−w·y, w·x, 0) at grid point (i, j, k)
/// with spacing `s`.
fn rotation(dims: [usize; 3], s: [f64; 3], w: f64) -> Vec<[f64; 3]> {
    let mut v = Vec::new();
    for _k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                v.push([-w * j as f64 * s[1], w * i as f64 * s[0], 0.0]);
            }
        }
    }
    v
}

fn vtk_header(dims: [usize; 3], s: [f64; 3], binary: bool) -> String {
    format!(
        "# vtk DataFile Version 3.0\ntest field\n{}\nDATASET STRUCTURED_POINTS\nDIMENSIONS {} {} {}\nSPACING {} {} {}\nORIGIN 0 0 0\nPOINT_DATA {}\n",
        if binary { "BINARY" } else { "ASCII" },
        dims[0],
        dims[1],
        dims[2],
        s[0],
        s[1],
        s[2],
        dims[0] * dims[1] * dims[2]
    )
}

/// An ASCII file with a scalar field before the vectors, and a big-endian binary one.
fn write_fields(
    dir: &Path,
    dims: [usize; 3],
    s: [f64; 3],
    u: &[[f64; 3]],
) -> [std::path::PathBuf; 2] {
    let n = dims[0] * dims[1] * dims[2];
    let mut a = vtk_header(dims, s, false);
    a.push_str("SCALARS p float\nLOOKUP_TABLE default\n");
    for i in 0..n {
        a.push_str(&format!("{}\n", i as f32 * 0.5));
    }
    a.push_str("VECTORS velocity double\n");
    for p in u {
        a.push_str(&format!("{:e} {:e} {:e}\n", p[0], p[1], p[2]));
    }
    let ascii = dir.join("field_ascii.vtk");
    std::fs::write(&ascii, a).expect("write");
    let mut b = vtk_header(dims, s, true).into_bytes();
    b.extend_from_slice(b"VECTORS velocity float\n");
    for p in u {
        for c in p {
            b.extend_from_slice(&(*c as f32).to_be_bytes());
        }
    }
    b.push(b'\n');
    let binary = dir.join("field_binary.vtk");
    std::fs::write(&binary, b).expect("write");
    [ascii, binary]
}

/// `open_vectors` returns the components as written, in both encodings, by name or as the
/// first VECTORS; a scalar name or a non-VTK file is a one-line error.
#[test]
fn vtk_vectors_read_as_written() {
    let d = tempfile::tempdir().expect("tempdir");
    let (dims, s) = ([5, 4, 3], [0.5, 0.25, 2.0]);
    let u = rotation(dims, s, 1.5);
    let [ascii, binary] = write_fields(d.path(), dims, s, &u);
    for (path, exact) in [(&ascii, true), (&binary, false)] {
        for field in [None, Some("velocity".to_string())] {
            let o = OpenOptions {
                field: field.clone(),
                ..Default::default()
            };
            let v = volume::open_vectors(path, &o).expect("vectors");
            assert_eq!(v.dims, dims);
            assert_eq!(v.spacing, s);
            assert_eq!(v.field, "velocity");
            assert_eq!(v.values.len(), 3 * u.len());
            for (got, want) in v.values.chunks_exact(3).zip(&u) {
                for c in 0..3 {
                    let w = if exact {
                        want[c]
                    } else {
                        want[c] as f32 as f64
                    };
                    assert_eq!(got[c], w, "{}", path.display());
                }
            }
        }
    }
    let o = OpenOptions {
        field: Some("p".into()),
        ..Default::default()
    };
    let e = volume::open_vectors(&ascii, &o)
        .expect_err("p is a scalar field")
        .to_string();
    assert!(
        e.contains("no POINT_DATA VECTORS named `p`") && e.contains("velocity (vectors)"),
        "{e}"
    );
    assert!(!e.contains('\n'), "one line: {e}");
    // The scalar reader still finds the scalars of the same file.
    let p = volume::open(&ascii, &OpenOptions::default()).expect("scalars");
    assert_eq!(p.dims, dims);
    let e = volume::open_vectors(Path::new(support::HEADSQ), &OpenOptions::default())
        .expect_err("a scalar NRRD holds no vector field")
        .to_string();
    assert!(
        e.contains("3-vector field") && e.contains("sizes 3 X Y Z"),
        "{e}"
    );
}

/// The same rotation field as a NRRD of sizes 3 X Y Z (components fastest, spacing of the
/// space axes) and as NIfTI with three component volumes (dim[5] = 3, and dim[4] = 3): read
/// as written; a field name other than `vectors` and a NIfTI without three components fail
/// in one line; `fit --x magnitude` on the NRRD spans [0, ω·r_max], its components are
/// scalar axes (`value:N`), and a uniform vorticity is refused as a constant axis.
#[test]
fn nrrd_and_nifti_vectors_read_as_written() {
    use support::formats::{nifti_bytes, nrrd_header, to_bytes, write, NiftiOpts};
    use voxmix::volume::{Endian, VoxelData, VoxelType};
    let d = tempfile::tempdir().expect("tempdir");
    let (dims, s) = ([5, 4, 3], [0.5, 0.25, 2.0]);
    let w = 1.5;
    let u = rotation(dims, s, w);
    let inter: Vec<f32> = u.iter().flat_map(|p| p.map(|c| c as f32)).collect();
    let mut nrrd = nrrd_header(
        [3, dims[0], dims[1]],
        VoxelType::F32,
        Endian::Little,
        "raw",
        s,
    )
    .replace(
        &format!("dimension: 3\nsizes: 3 {} {}\n", dims[0], dims[1]),
        &format!(
            "dimension: 4\nsizes: 3 {} {} {}\nkinds: 3-vector domain domain domain\n",
            dims[0], dims[1], dims[2]
        ),
    )
    .replace(
        &format!("spacings: {} {} {}\n", s[0], s[1], s[2]),
        &format!("spacings: nan {} {} {}\n", s[0], s[1], s[2]),
    );
    nrrd.push('\n');
    let mut bytes = nrrd.into_bytes();
    bytes.extend(to_bytes(&VoxelData::F32(inter), Endian::Little));
    let pn = write(d.path(), "u.nrrd", &bytes);
    let n = u.len();
    let planar: Vec<f32> = (0..3)
        .flat_map(|c| u.iter().map(move |p| p[c] as f32))
        .collect();
    let o = NiftiOpts {
        pixdim: [s[0] as f32, s[1] as f32, s[2] as f32],
        ..Default::default()
    };
    let data = VoxelData::F32(planar);
    let p5 = write(
        d.path(),
        "u5.nii",
        &nifti_bytes(&[dims[0], dims[1], dims[2], 1, 3], &data, o),
    );
    let p4 = write(
        d.path(),
        "u4.nii",
        &nifti_bytes(&[dims[0], dims[1], dims[2], 3], &data, o),
    );
    for path in [&pn, &p5, &p4] {
        let v = volume::open_vectors(path, &OpenOptions::default()).expect("vectors");
        assert_eq!(v.dims, dims, "{}", path.display());
        assert_eq!(v.spacing, s, "{}", path.display());
        assert_eq!(v.field, "vectors");
        assert_eq!(v.values.len(), 3 * n);
        for (got, want) in v.values.chunks_exact(3).zip(&u) {
            for c in 0..3 {
                assert_eq!(got[c], want[c] as f32 as f64, "{}", path.display());
            }
        }
        let named = OpenOptions {
            field: Some("velocity".into()),
            ..Default::default()
        };
        let e = volume::open_vectors(path, &named)
            .expect_err("unnamed field")
            .to_string();
        assert!(
            e.contains("one unnamed vector field") && !e.contains('\n'),
            "{e}"
        );
    }
    let two = write(
        d.path(),
        "two.nii",
        &nifti_bytes(
            &[dims[0], dims[1], dims[2], 2],
            &VoxelData::F32(vec![0.0; 2 * n]),
            o,
        ),
    );
    let e = volume::open_vectors(&two, &OpenOptions::default())
        .expect_err("two components")
        .to_string();
    assert!(
        e.contains("not a 3-vector field") && !e.contains('\n'),
        "{e}"
    );
    let model = d.path().join("w.json");
    let out = voxmix()
        .args(["--validation", "fit"])
        .arg(&pn)
        .args(["--x", "magnitude", "-k", "2", "-o"])
        .arg(&model)
        .output()
        .expect("run");
    ok(&out);
    let m = voxmix::gmm::model::Model::load(&model).expect("model");
    assert_eq!(m.feature_space.axes[0], "magnitude:vectors");
    let [lo, hi] = m.feature_space.value_range;
    // |u| = ω·r: 0 on the axis, largest at the far corner of the grid.
    let r = ((4.0 * s[0]).powi(2) + (3.0 * s[1]).powi(2)).sqrt();
    assert!(
        lo == 0.0 && (hi - w * r).abs() < 1e-5 * w * r,
        "[{lo}, {hi}]"
    );
    // The NRRD's components as scalar axes (`value:N`, a multi-component NRRD): u_x = −ω y
    // and u_y = ω x, so x' spans [−ω·3·s_y, 0] and y' [0, ω·4·s_x]; u_z = 0 is a constant axis.
    let out = voxmix()
        .args(["--validation", "fit"])
        .arg(&pn)
        .args(["--x", "value:0", "--y", "value:1", "-k", "2", "-o"])
        .arg(&model)
        .output()
        .expect("run");
    ok(&out);
    let m = voxmix::gmm::model::Model::load(&model).expect("model");
    assert_eq!(m.feature_space.axes, ["value:0", "value:1"]);
    assert_eq!(m.feature_space.value_range, [-w * 3.0 * s[1], 0.0]);
    assert_eq!(m.feature_space.y_range, Some([0.0, w * 4.0 * s[0]]));
    for (spec, needle) in [
        ("value:2", "constant volume"),
        ("value:3", "component 3 does not exist"),
    ] {
        let out = voxmix()
            .arg("fit")
            .arg(&pn)
            .args(["--x", "value:0", "--y", spec, "-o"])
            .arg(d.path().join("bad.json"))
            .output()
            .expect("run");
        fails_with(&out, needle);
    }
    // A uniform vorticity (2ω everywhere) is a constant axis: one line naming the file.
    let out = voxmix()
        .arg("fit")
        .arg(&pn)
        .args(["--x", "vorticity", "-o"])
        .arg(d.path().join("bad.json"))
        .output()
        .expect("run");
    fails_with(&out, "constant volume");
}

/// Rigid rotation read back from the file: Q = ω², |∇×u| = 2ω, λ2 = −ω², |u| = ω·r at every
/// grid point (a linear field is differentiated exactly, faces included).
#[test]
fn flow_quantity_volumes_of_a_rotation() {
    let d = tempfile::tempdir().expect("tempdir");
    let (dims, s, w) = ([6, 5, 4], [0.5, 0.25, 2.0], 1.5);
    let u = rotation(dims, s, w);
    let [ascii, _] = write_fields(d.path(), dims, s, &u);
    let f =
        VectorField::from_data(volume::open_vectors(&ascii, &OpenOptions::default()).expect("v"))
            .expect("field");
    for (q, want) in [
        (FlowQuantity::QCriterion, w * w),
        (FlowQuantity::Vorticity, 2.0 * w),
        (FlowQuantity::Lambda2, -w * w),
    ] {
        let v = f.quantity_volume(q);
        assert_eq!(v.dims, dims);
        assert!(v.source.starts_with(q.name()), "{}", v.source);
        let err = (0..v.len())
            .map(|i| (v.value_f64(i) - want).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-12 * want.abs().max(1.0), "{q:?}: off by {err}");
    }
    let m = f.quantity_volume(FlowQuantity::Magnitude);
    let i = 3 + dims[0] * (2 + dims[1]);
    let r = ((3.0 * s[0]).powi(2) + (2.0 * s[1]).powi(2)).sqrt();
    assert!((m.value_f64(i) - w * r).abs() < 1e-12);
}

fn ok(out: &std::process::Output) -> String {
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{err}");
    err
}

fn fails_with(out: &std::process::Output, needle: &str) {
    assert!(!out.status.success(), "should fail");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains(needle), "expected `{needle}` in: {err}");
    assert_eq!(err.trim().lines().count(), 1, "one line: {err}");
}

/// Q × |∇Q| of the carotid velocity: the model records the axis and Q's range, its
/// log-likelihood is the exact mean over the derived features, and `render`/`histogram` with
/// `--model` re-derive the same normalization; contradicting or malformed axis flags fail
/// with one line.
#[test]
fn fit_render_histogram_on_q_criterion() {
    let d = tempfile::tempdir().expect("tempdir");
    let model = d.path().join("q.json");
    let out = voxmix()
        .args([
            "--validation",
            "fit",
            CAROTID,
            "--x",
            "q-criterion:vectors",
            "-k",
            "3",
            "-o",
        ])
        .arg(&model)
        .output()
        .expect("run");
    ok(&out);
    let m = voxmix::gmm::model::Model::load(&model).expect("model");
    assert_eq!(m.feature_space.axes[0], "q-criterion:vectors");
    // The range is Q's, computed independently here.
    let f = VectorField::from_data(
        volume::open_vectors(Path::new(CAROTID), &OpenOptions::default()).expect("vectors"),
    )
    .expect("field");
    let qv = f.quantity_volume(FlowQuantity::QCriterion);
    let (lo, hi) = qv.value_range();
    assert!(
        lo < 0.0 && hi > 0.0,
        "Q takes both signs in a flow: [{lo}, {hi}]"
    );
    // The command computes Q with the GPU kernel (f32): its range is the f64 twin's within
    // f32 rounding of the velocity differences.
    let [mlo, mhi] = m.feature_space.value_range;
    let tol = 2e-6 * (hi - lo);
    assert!(
        (mlo - lo).abs() <= tol && (mhi - hi).abs() <= tol,
        "GPU range [{mlo}, {mhi}], f64 [{lo}, {hi}]"
    );
    let feats = voxmix::features::compute_features_f64(&qv, None, None).expect("features");
    let ll = voxmix::gmm::exact_loglik_per_voxel(&feats.data, &m.mixture().expect("mixture"))
        .expect("ll");
    let reported = m.fit.as_ref().expect("fit").log_likelihood_per_voxel;
    assert!(
        (ll - reported).abs() < 1e-4,
        "file {reported}, recomputed {ll}"
    );

    // render and histogram take the axis from the model.
    support::cli::render_model(CAROTID, &model, [96, 64], &d.path().join("q.png"));
    let hpng = d.path().join("h.png");
    let hjson = d.path().join("h.json");
    let out = voxmix()
        .args(["histogram", CAROTID, "--model"])
        .arg(&model)
        .arg("-o")
        .arg(&hpng)
        .arg("--json")
        .arg(&hjson)
        .output()
        .expect("run");
    ok(&out);
    assert!(String::from_utf8_lossy(&out.stdout).contains("q-criterion:vectors ["));
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&hjson).expect("json")).expect("parse");
    assert_eq!(j["normalization"]["vmin"].as_f64(), Some(mlo));
    assert_eq!(j["normalization"]["vmax"].as_f64(), Some(mhi));
    assert_eq!(
        j["normalization"]["gmax"].as_f64(),
        Some(m.feature_space.gradient_max),
        "histogram re-derives the model's gradient normalization bit for bit"
    );

    let bad = d.path().join("bad.png");
    let run = |args: &[&str]| {
        voxmix()
            .args(args)
            .arg("-o")
            .arg(&bad)
            .output()
            .expect("run")
    };
    let m_s = model.to_str().expect("utf-8 path");
    fails_with(
        &run(&["render", CAROTID, "--model", m_s, "--x", "value"]),
        "contradicts the model",
    );
    fails_with(
        &run(&["fit", CAROTID, "--x", "bogus"]),
        "unknown quantity `bogus`",
    );
    fails_with(
        &run(&["fit", CAROTID, "--y", "value:other.nii"]),
        "other.nii",
    );
    fails_with(
        &run(&["fit", CAROTID, "--y", "bogus"]),
        "unknown quantity `bogus`",
    );
    fails_with(
        &run(&["fit", CAROTID, "--x", "vorticity:nope"]),
        "no POINT_DATA VECTORS named `nope`",
    );
    fails_with(
        &run(&["fit", support::HEADSQ, "--x", "vorticity"]),
        "sizes 3 X Y Z",
    );
    assert!(!bad.exists(), "no output file on error");
}

/// A series of vector fields (three rotations at rates 1, 1.5, 2): `series fit DIR --x
/// magnitude:velocity` normalizes |u| over every step and each step's log-likelihood is the
/// exact mean over that step's |u| × |∇|u|| in the shared normalization; vorticity × |u| as a
/// two-variable series spans the three rates on x; `series render` re-derives both.
#[test]
fn series_of_vector_fields() {
    let d = tempfile::tempdir().expect("tempdir");
    let (dims, s) = ([6, 5, 4], [0.5, 0.25, 2.0]);
    let rates = [1.0, 1.5, 2.0];
    let mut fields = Vec::new();
    for (t, &w) in rates.iter().enumerate() {
        let sub = d.path().join(format!("t{t}"));
        std::fs::create_dir_all(&sub).expect("mkdir");
        let u = rotation(dims, s, w);
        let [ascii, _] = write_fields(&sub, dims, s, &u);
        let dst = d.path().join(format!("flow_t{t}.vtk"));
        std::fs::rename(&ascii, &dst).expect("move");
        fields.push(
            VectorField::from_data(
                volume::open_vectors(&dst, &OpenOptions::default()).expect("vectors"),
            )
            .expect("field"),
        );
    }
    let pattern = d.path().join("flow_t*.vtk");
    let models = d.path().join("m");
    let out = voxmix()
        .args(["--validation", "series", "fit"])
        .arg(&pattern)
        .args(["--x", "magnitude:velocity", "-k", "2", "-o"])
        .arg(&models)
        .output()
        .expect("run");
    ok(&out);
    let speeds: Vec<_> = fields
        .iter()
        .map(|f| f.quantity_volume(FlowQuantity::Magnitude))
        .collect();
    let hi = speeds
        .iter()
        .map(|v| v.value_range().1)
        .fold(f64::MIN, f64::max);
    let gmax = speeds
        .iter()
        .map(|v| {
            voxmix::features::compute_features_f64(v, Some((0.0, hi)), None)
                .expect("features")
                .norm
                .gmax
        })
        .fold(0.0, f64::max);
    for (t, v) in speeds.iter().enumerate() {
        let m = voxmix::gmm::model::Model::load(&models.join(format!("step_{t:03}.json")))
            .expect("model");
        let fs = &m.feature_space;
        assert_eq!(fs.axes[0], "magnitude:velocity");
        assert_eq!(fs.value_range, [0.0, hi]);
        // The series' gradient maximum comes from the GPU feature kernel (f32).
        assert!(
            (fs.gradient_max - gmax).abs() <= 1e-6 * gmax,
            "{} vs {gmax}",
            fs.gradient_max
        );
        let f = voxmix::features::compute_features_f64(v, Some((0.0, hi)), Some(fs.gradient_max))
            .expect("features");
        support::models::assert_model_loglik(&m, &f.data, 1e-5, &format!("step {t}"));
    }
    let pair = d.path().join("p");
    let out = voxmix()
        .args(["--validation", "series", "fit"])
        .arg(&pattern)
        .args(["--x", "vorticity", "--y", "magnitude", "-k", "2", "-o"])
        .arg(&pair)
        .output()
        .expect("run");
    ok(&out);
    let m = voxmix::gmm::model::Model::load(&pair.join("step_001.json")).expect("model");
    assert_eq!(
        m.feature_space.axes,
        ["vorticity:velocity", "magnitude:velocity"]
    );
    // Vorticity is 2ω at every point of a step: the series' x range runs from 2 to 4.
    let [lo, xhi] = m.feature_space.value_range;
    assert!(
        (lo - 2.0).abs() < 1e-12 && (xhi - 4.0).abs() < 1e-12,
        "[{lo}, {xhi}]"
    );
    assert_eq!(m.feature_space.y_range, Some([0.0, hi]));
    for (dir, name) in [(&models, "rm"), (&pair, "rp")] {
        support::cli::render_series(&pattern, dir, &d.path().join(name), 2);
    }
}
