//! `mpirun -np N voxmix fit|render` (cargo feature `mpi`; `tools/test` installs Open MPI):
//! the same model as one process, images within one 8-bit level of one process for cameras
//! along, across, oblique to and inside the slabs, and a rank's bad input ending the job with
//! its message. Guards: `app::dist`, `dist::mpi`, `dist::fit`, `dist::render`.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use crate::support;

use voxmix::gmm::model::Model;

fn voxmix() -> Command {
    Command::new(env!("CARGO_BIN_EXE_voxmix"))
}

/// `mpirun -np n voxmix ARGS` (as root it needs Open MPI's two confirmations; more ranks
/// than cores need --oversubscribe).
fn mpirun(n: usize, args: &[&str]) -> Output {
    let out = Command::new("mpirun")
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .args(["--oversubscribe", "-np", &n.to_string()])
        .arg(env!("CARGO_BIN_EXE_voxmix"))
        .args(args)
        .output()
        .expect("mpirun runs (apt-get install openmpi-bin libopenmpi-dev)");
    out
}

fn ok(o: &Output, what: &str) {
    assert!(
        o.status.success(),
        "{what} failed: {}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

fn run(args: &[&str]) {
    let o = voxmix().args(args).output().expect("voxmix runs");
    ok(&o, &format!("voxmix {args:?}"));
}

fn p(x: &Path) -> &str {
    x.to_str().expect("utf-8 path")
}

fn params(m: &Model) -> Vec<f64> {
    m.components
        .iter()
        .flat_map(|c| {
            [
                c.weight,
                c.mean[0],
                c.mean[1],
                c.covariance[0][0],
                c.covariance[0][1],
                c.covariance[1][1],
            ]
        })
        .collect()
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(1e-300)
}

#[test]
fn mpirun_fits_write_the_one_process_model() {
    let dir = tempfile::tempdir().expect("succeeds");
    let head = support::HEADSQ;
    for device in ["gpu", "cpu"] {
        let one = dir.path().join(format!("one_{device}.json"));
        run(&[
            "--device",
            device,
            "fit",
            head,
            "-k",
            "4",
            "--read",
            "streamed",
            "-o",
            p(&one),
        ]);
        let a = Model::load(&one).expect("succeeds");
        for n in [1usize, 2, 3] {
            let out = dir.path().join(format!("np{n}_{device}.json"));
            let o = mpirun(
                n,
                // One rank is the ordinary command; several stream their slabs anyway.
                &[
                    "--device",
                    device,
                    "fit",
                    head,
                    "-k",
                    "4",
                    "--read",
                    "streamed",
                    "-o",
                    p(&out),
                ],
            );
            ok(&o, &format!("mpirun -np {n} fit ({device})"));
            let stdout = String::from_utf8_lossy(&o.stdout);
            // Rank 0 alone prints the summary.
            assert_eq!(
                stdout.lines().filter(|l| l.contains(" k = 4")).count(),
                1,
                "{stdout}"
            );
            let b = Model::load(&out).expect("succeeds");
            let (pa, pb) = (params(&a), params(&b));
            assert_eq!(pa.len(), pb.len());
            let worst = pa
                .iter()
                .zip(&pb)
                .map(|(x, y)| rel(*x, *y))
                .fold(0.0, f64::max);
            assert!(
                worst <= 1e-12,
                "np {n} ({device}): parameters differ by {worst:e}"
            );
            let (la, lb) = (
                a.fit.as_ref().expect("succeeds").log_likelihood_per_voxel,
                b.fit.as_ref().expect("succeeds").log_likelihood_per_voxel,
            );
            assert!(
                rel(la, lb) <= 1e-12,
                "np {n} ({device}): log-likelihood {lb} vs {la}"
            );
            if n > 1 {
                let procs = b
                    .fit
                    .as_ref()
                    .expect("succeeds")
                    .extra
                    .get("processes")
                    .cloned();
                assert_eq!(procs, Some(serde_json::json!(n)));
            }
        }
    }
}

#[test]
fn mpirun_voxel_em_matches_one_process() {
    let dir = tempfile::tempdir().expect("tempdir");
    let head = support::HEADSQ;
    // The CPU path sums in f64; the GPU E-step's f32 partials come from the same 8-layer
    // pieces on one process and on several: the same model to f64 rounding either way.
    for (device, tol) in [("cpu", 1e-12), ("gpu", 1e-12)] {
        let one = dir.path().join(format!("one_{device}.json"));
        run(&[
            "--device",
            device,
            "fit",
            head,
            "-k",
            "3",
            "--method",
            "voxels",
            "-o",
            p(&one),
        ]);
        let a = Model::load(&one).expect("model");
        for n in [2usize, 3] {
            let out = dir.path().join(format!("np{n}_{device}.json"));
            let o = mpirun(
                n,
                &[
                    "--device",
                    device,
                    "fit",
                    head,
                    "-k",
                    "3",
                    "--method",
                    "voxels",
                    "-o",
                    p(&out),
                ],
            );
            ok(&o, &format!("mpirun -np {n} voxel EM ({device})"));
            let b = Model::load(&out).expect("model");
            let worst = params(&a)
                .iter()
                .zip(&params(&b))
                .map(|(x, y)| rel(*x, *y))
                .fold(0.0, f64::max);
            assert!(
                worst <= tol,
                "np {n} ({device}): parameters differ by {worst:e}"
            );
            let (la, lb) = (
                a.fit.as_ref().expect("fit").log_likelihood_per_voxel,
                b.fit.as_ref().expect("fit").log_likelihood_per_voxel,
            );
            assert!(
                rel(la, lb) <= tol.max(1e-7),
                "np {n} ({device}): {lb} vs {la}"
            );
        }
    }
}

fn write_camera(dir: &Path, name: &str, json: &str) -> PathBuf {
    let f = dir.join(format!("{name}.json"));
    std::fs::write(&f, json).expect("succeeds");
    f
}

fn npy_pixels(f: &Path) -> Vec<f32> {
    let b = std::fs::read(f).expect("succeeds");
    let hlen = u16::from_le_bytes([b[8], b[9]]) as usize;
    bytemuck::pod_collect_to_vec::<u8, f32>(&b[10 + hlen..])
}

#[test]
fn mpirun_renders_match_one_process_for_every_camera() {
    let dir = tempfile::tempdir().expect("succeeds");
    let head = support::HEADSQ;
    let model = dir.path().join("m.json");
    run(&["fit", head, "-k", "4", "-o", p(&model)]);
    // The head's box is 204.8 × 204.8 × 139.5 (spacing 3.2, 3.2, 1.5).
    let cams = [
        (
            "along_z",
            r#"{"projection": "perspective", "position": [102.4, 102.4, -400], "focal_point": [102.4, 102.4, 69.75], "view_up": [0, 1, 0], "view_angle_deg": 30, "width": 96, "height": 80}"#,
        ),
        (
            "oblique",
            r#"{"projection": "perspective", "position": [420, -260, 330], "focal_point": [102.4, 102.4, 69.75], "view_up": [0, 0, 1], "view_angle_deg": 30, "width": 96, "height": 80}"#,
        ),
        (
            "inside",
            r#"{"projection": "perspective", "position": [100, 90, 70], "focal_point": [150, 130, 20], "view_up": [0, 0, 1], "view_angle_deg": 70, "width": 96, "height": 80}"#,
        ),
    ];
    for (name, json) in cams {
        let cam = write_camera(dir.path(), name, json);
        for integration in ["analytic", "numeric"] {
            let base =
                |tag: &str, ext: &str| dir.path().join(format!("{name}_{integration}_{tag}.{ext}"));
            let args = |png: &Path, npy: &Path| -> Vec<String> {
                [
                    "render",
                    head,
                    "--model",
                    p(&model),
                    "--camera",
                    p(&cam),
                    "--integration",
                    integration,
                    "--shading",
                    "--float",
                    p(npy),
                    "-o",
                    p(png),
                ]
                .iter()
                .map(|s| s.to_string())
                .collect()
            };
            let a = args(&base("one", "png"), &base("one", "npy"));
            run(&a.iter().map(String::as_str).collect::<Vec<_>>());
            let want = npy_pixels(&base("one", "npy"));
            for n in [2usize, 3] {
                let tag = format!("np{n}");
                let b = args(&base(&tag, "png"), &base(&tag, "npy"));
                let o = mpirun(n, &b.iter().map(String::as_str).collect::<Vec<_>>());
                ok(&o, &format!("mpirun -np {n} render {name} {integration}"));
                let got = npy_pixels(&base(&tag, "npy"));
                assert_eq!(got.len(), want.len());
                let e = got
                    .iter()
                    .zip(&want)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0f32, f32::max);
                assert!(
                    e <= 1.0 / 255.0,
                    "np {n}, {name}, {integration}: max error {e}"
                );
                assert!(
                    want.iter().any(|&v| v > 0.05),
                    "{name}: the view shows something"
                );
            }
        }
    }
}

#[test]
fn a_rank_with_bad_input_ends_the_job_with_its_message() {
    let dir = tempfile::tempdir().expect("succeeds");
    // The head with its gzip data cut after 80 of 93 layers: only the last rank reads past it.
    let raw = std::fs::read(support::HEADSQ).expect("succeeds");
    let at = raw.windows(2).position(|w| w == b"\n\n").expect("succeeds") + 2;
    let mut data = Vec::new();
    use std::io::Read;
    flate2::read::GzDecoder::new(&raw[at..])
        .read_to_end(&mut data)
        .expect("succeeds");
    let mut cut = raw[..at].to_vec();
    cut.extend(support::formats::gzip(&data[..80 * 64 * 64 * 2]));
    let bad = dir.path().join("cut.nrrd");
    std::fs::write(&bad, cut).expect("succeeds");
    let out = dir.path().join("never.json");
    let t = Instant::now();
    let o = mpirun(3, &["fit", p(&bad), "-k", "3", "-o", p(&out)]);
    let took = t.elapsed();
    assert!(!o.status.success(), "a truncated file must fail the job");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("rank 2 of 3") && err.contains("cut.nrrd") && err.contains("truncated"),
        "{err}"
    );
    assert!(!out.exists(), "no model file from a failed job");
    assert!(
        took < Duration::from_secs(60),
        "the job ended after {took:?}"
    );
    // A device error (no such device) on every rank: each says so on a line of its own.
    let o = mpirun(
        2,
        &[
            "--device",
            "9",
            "fit",
            support::HEADSQ,
            "-k",
            "3",
            "-o",
            p(&out),
        ],
    );
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.lines()
            .any(|l| l.starts_with("voxmix: error (rank ") && l.contains("device index 9")),
        "{err}"
    );
    assert!(!out.exists());
    // A command that does not run distributed says so on every rank.
    let o = mpirun(
        2,
        &[
            "histogram",
            support::HEADSQ,
            "-o",
            p(&dir.path().join("h.png")),
        ],
    );
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr)
        .contains("run distributed; run this command without mpirun"));
}

#[test]
fn mpirun_series_fits_write_the_one_process_folder() {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let gen = Command::new(env!("CARGO_BIN_EXE_voxmix-make-shells"))
        .args(["--size", "16", "--steps", "5", "--seed", "3", "-o"])
        .arg(d.join("shells"))
        .output()
        .expect("make shells");
    ok(&gen, "voxmix-make-shells");
    let glob = d.join("shells/shells_t*.nrrd");
    // Incremental: each step's fit distributed; --individual: the steps spread over ranks.
    for mode in ["incremental", "individual"] {
        for device in ["cpu", "gpu"] {
            let one = d.join(format!("one_{mode}_{device}"));
            let args = |out: &Path| -> Vec<String> {
                let mut v: Vec<String> = [
                    "--device",
                    device,
                    "series",
                    "fit",
                    p(&glob),
                    "-k",
                    "3",
                    "--bins",
                    "64",
                    "-o",
                    p(out),
                ]
                .iter()
                .map(|s| s.to_string())
                .collect();
                if mode == "individual" {
                    v.push("--individual".into());
                }
                v
            };
            run(&args(&one).iter().map(String::as_str).collect::<Vec<_>>());
            for n in [2usize, 3] {
                let out = d.join(format!("np{n}_{mode}_{device}"));
                let o = mpirun(
                    n,
                    &args(&out).iter().map(String::as_str).collect::<Vec<_>>(),
                );
                ok(&o, &format!("mpirun -np {n} series fit ({mode}, {device})"));
                for t in 0..5 {
                    let name = format!("step_{t:03}.json");
                    let a = Model::load(&one.join(&name)).expect("one-process step");
                    let b = Model::load(&out.join(&name)).expect("distributed step");
                    let worst = params(&a)
                        .iter()
                        .zip(&params(&b))
                        .map(|(x, y)| rel(*x, *y))
                        .fold(0.0, f64::max);
                    assert!(worst <= 1e-12, "np {n} {mode} {device} step {t}: {worst:e}");
                    let (la, lb) = (
                        a.fit.as_ref().expect("fit").log_likelihood_per_voxel,
                        b.fit.as_ref().expect("fit").log_likelihood_per_voxel,
                    );
                    assert!(
                        rel(la, lb) <= 1e-12,
                        "np {n} {mode} {device} step {t}: {lb} vs {la}"
                    );
                    assert_eq!(
                        a.fit.as_ref().expect("fit").method,
                        b.fit.as_ref().expect("fit").method
                    );
                }
                let index: serde_json::Value =
                    serde_json::from_slice(&std::fs::read(out.join("index.json")).expect("index"))
                        .expect("json");
                assert_eq!(index["steps"].as_array().map(Vec::len), Some(5));
                assert_eq!(index["method"], serde_json::json!(mode));
            }
        }
    }
}
