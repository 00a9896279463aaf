//! The peers a benchmark runs in the same process tree: scikit-learn's GaussianMixture and
//! VTK's GPU ray-cast mapper, as Python scripts under `tools/peers/` that print one JSON line.

use std::path::{Path, PathBuf};
use std::process::Command as Proc;

use anyhow::{bail, Context as _, Result};

use voxmix::gmm::model::Model;
use voxmix::render::camera::Camera;
use voxmix::volume::{Volume, VoxelData};

/// Fits scikit-learn's GaussianMixture to `features` (written to `dir/features.npy`).
pub(super) fn sklearn(
    features: &[[f32; 2]],
    k: usize,
    tol: f64,
    max_iter: usize,
    dir: &Path,
) -> Result<serde_json::Value> {
    let npy = dir.join("features.npy");
    voxmix::io::write_npy_f32(
        &npy,
        &[features.len(), 2],
        features
            .iter()
            .flatten()
            .copied()
            .collect::<Vec<_>>()
            .into_iter(),
    )?;
    let args = [
        "--features".to_string(),
        npy.display().to_string(),
        "--k".into(),
        k.to_string(),
        "--tol".into(),
        tol.to_string(),
        "--max-iter".into(),
        max_iter.to_string(),
    ];
    run_peer("sklearn_gmm.py", &args)
}

/// Runs a peer script of `tools/peers/` with `args` and parses the last JSON object it prints.
fn run_peer(script: &str, args: &[String]) -> Result<serde_json::Value> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tools/peers")
        .join(script);
    let out = Proc::new("python3")
        .arg(&path)
        .args(args)
        .output()
        .with_context(|| {
            format!("running python3 tools/peers/{script} (run tools/peers/setup.sh first)")
        })?;
    if !out.status.success() {
        bail!(
            "peer {script} failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .unwrap_or("{}");
    serde_json::from_str(line).with_context(|| format!("parsing the JSON of peer {script}"))
}

pub(super) fn write_raw_u8_or_f32(
    vol: &Volume,
    dir: &Path,
    name: &str,
) -> Result<(PathBuf, &'static str)> {
    let (bytes, ty): (Vec<u8>, &str) = match &vol.data {
        VoxelData::U8(v) => (v.clone(), "uint8"),
        VoxelData::U16(v) => (v.iter().flat_map(|x| x.to_le_bytes()).collect(), "uint16"),
        VoxelData::I16(v) => (v.iter().flat_map(|x| x.to_le_bytes()).collect(), "int16"),
        _ => (
            (0..vol.len())
                .flat_map(|i| (vol.value_f64(i) as f32).to_le_bytes())
                .collect(),
            "float32",
        ),
    };
    let p = dir.join(format!("{name}.raw"));
    voxmix::io::write_atomic(&p, &bytes)?;
    Ok((p, ty))
}

#[allow(clippy::too_many_arguments)]
pub(super) fn vtk_peer(
    vol: &Volume,
    model: &Model,
    dir: &Path,
    name: &str,
    w: u32,
    h: u32,
    step: f64,
    cam: &Camera,
    y_axis: &str,
) -> Result<serde_json::Value> {
    let (raw, ty) = write_raw_u8_or_f32(vol, dir, name)?;
    let mp = dir.join(format!("{name}.model.json"));
    model.save(&mp)?;
    let cp = dir.join(format!("{name}.camera.json"));
    voxmix::io::write_atomic(&cp, cam.to_json().as_bytes())?;
    let args: Vec<String> = [
        "--raw",
        &raw.display().to_string(),
        "--dims",
        &format!("{},{},{}", vol.dims[0], vol.dims[1], vol.dims[2]),
        "--type",
        ty,
        "--spacing",
        &format!("{},{},{}", vol.spacing[0], vol.spacing[1], vol.spacing[2]),
        "--model",
        &mp.display().to_string(),
        "--camera",
        &cp.display().to_string(),
        "--width",
        &w.to_string(),
        "--height",
        &h.to_string(),
        "--step",
        &step.to_string(),
        "--frames",
        "4",
        "--y-axis",
        y_axis,
        "--out",
        &dir.join(format!("{name}.vtk-{y_axis}.png"))
            .display()
            .to_string(),
    ]
    .iter()
    .map(|x| x.to_string())
    .collect();
    run_peer("vtk_raycast.py", &args)
}
