//! Synthetic time series for tests and the `voxmix-make-shells` tool: the paper's Fig. 6
//! data (concentric spherical shells whose centre moves and whose values drift), and a
//! minimal NRRD writer (gzip or raw encoding, uint8 and float32 volumes).
//!
//! The shells ([`ShellsSpec`], [`shells_step`]): a ball of radius R₁ (label 1, value s₁)
//! inside a shell up to R₂ (label 2, value s₂) inside a shell up to R₃ (label 3, value s₃) in
//! a background of value 0 (label 0). Boundaries are smooth: with H(x) = ½(1 + tanh(x/w)),
//! v(r) = s₃ H(R₃ − r) + (s₂ − s₃) H(R₂ − r) + (s₁ − s₂) H(R₁ − r), plus Gaussian noise of
//! standard deviation `noise` (seeded per step; optionally growing linearly to `noise_end`). Over the steps (τ = t/(steps−1) ∈ [0, 1])
//! the centre moves along a straight line through the box centre, and s₂ and s₃ converge
//! (s₂: 0.65 → 0.53, s₃: 0.35 → 0.47, s₁ = 0.9), so the histogram arc between shells 2 and
//! 3 shrinks from 0.3 to 0.06 in value. Labels are by the voxel centre's radius (docs/formats.md#volumes
//! centres), so a label and the smooth value disagree only within the boundary width.

use std::io::Write;
use std::path::Path;

use rand::SeedableRng;

use crate::gmm::synth::normal_pair;
use crate::volume::{Volume, VoxelData};

/// Parameters of the shells series.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct ShellsSpec {
    /// Edge length in voxels (cubic volume).
    pub size: usize,
    /// Number of steps.
    pub steps: usize,
    /// Noise seed.
    pub seed: u64,
    /// Noise standard deviation (value units) at the first step.
    pub noise: f64,
    /// Noise standard deviation at the last step (linear in τ between): a series whose class
    /// shapes change over time, the case that coherent propagation is for. `None`: `noise`
    /// throughout.
    #[serde(default)]
    pub noise_end: Option<f64>,
    /// Boundary half-width w of the tanh profile, in voxels.
    pub width: f64,
}

impl ShellsSpec {
    /// The defaults of the tool: 128³ × 40 steps, seed 0, noise 0.01, width 1.5 voxels.
    pub fn new(size: usize, steps: usize, seed: u64) -> Self {
        Self {
            size,
            steps,
            seed,
            noise: 0.01,
            noise_end: None,
            width: 1.5,
        }
    }
}

/// The truth of one step.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ShellsTruth {
    /// Step index.
    pub step: usize,
    /// Centre in voxel units (world coordinates with spacing 1).
    pub centre: [f64; 3],
    /// R₁, R₂, R₃ in voxels.
    pub radii: [f64; 3],
    /// Values of labels 0 (background), 1, 2, 3.
    pub values: [f64; 4],
}

/// The truth of step `t` (module docs).
pub fn shells_truth(spec: &ShellsSpec, t: usize) -> ShellsTruth {
    let n = spec.size as f64;
    let tau = if spec.steps > 1 {
        t as f64 / (spec.steps - 1) as f64
    } else {
        0.0
    };
    let off = 0.1 * n * (tau - 0.5);
    ShellsTruth {
        step: t,
        centre: [0.5 * n + off, 0.5 * n + 0.5 * off, 0.5 * n - 0.5 * off],
        radii: [0.12 * n, 0.22 * n, 0.32 * n],
        values: [0.0, 0.9, 0.65 - 0.12 * tau, 0.35 + 0.12 * tau],
    }
}

/// Step `t`: the float32 volume, the uint8 labels (as a volume) and the truth.
pub fn shells_step(spec: &ShellsSpec, t: usize) -> (Volume, Volume, ShellsTruth) {
    let truth = shells_truth(spec, t);
    let n = spec.size;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(spec.seed);
    rng.set_stream(t as u64);
    let h = |x: f64| 0.5 * (1.0 + (x / spec.width).tanh());
    let [_, s1, s2, s3] = truth.values;
    let [r1, r2, r3] = truth.radii;
    let tau = if spec.steps > 1 {
        t as f64 / (spec.steps - 1) as f64
    } else {
        0.0
    };
    let noise = spec.noise + (spec.noise_end.unwrap_or(spec.noise) - spec.noise) * tau;
    let mut vals = Vec::with_capacity(n * n * n);
    let mut labels = Vec::with_capacity(n * n * n);
    let mut spare: Option<f64> = None;
    for k in 0..n {
        for j in 0..n {
            for i in 0..n {
                let d = [
                    i as f64 + 0.5 - truth.centre[0],
                    j as f64 + 0.5 - truth.centre[1],
                    k as f64 + 0.5 - truth.centre[2],
                ];
                let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                let v = s3 * h(r3 - r) + (s2 - s3) * h(r2 - r) + (s1 - s2) * h(r1 - r);
                let z = match spare.take() {
                    Some(z) => z,
                    None => {
                        let (a, b) = normal_pair(&mut rng);
                        spare = Some(b);
                        a
                    }
                };
                vals.push((v + noise * z) as f32);
                labels.push(if r < r1 {
                    1u8
                } else if r < r2 {
                    2
                } else if r < r3 {
                    3
                } else {
                    0
                });
            }
        }
    }
    let mk = |data, what: &str| Volume {
        dims: [n, n, n],
        spacing: [1.0; 3],
        data,
        source: format!("shells {what} t{t:03}"),
    };
    (
        mk(VoxelData::F32(vals), "values"),
        mk(VoxelData::U8(labels), "labels"),
        truth,
    )
}

/// The bytes of a NRRD file (header and data, gzip-compressed when `gzip`) of a uint8 or
/// float32 volume (little endian).
///
/// # Errors
/// Other voxel types (the writer is minimal), compression failures.
pub fn nrrd_bytes(vol: &Volume, gzip: bool) -> std::io::Result<Vec<u8>> {
    let (ty, raw): (&str, Vec<u8>) = match &vol.data {
        VoxelData::U8(v) => ("uchar", v.clone()),
        VoxelData::F32(v) => ("float", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        other => {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!(
                    "the NRRD writer supports uint8 and float32 volumes, not {}",
                    other.voxel_type().name()
                ),
            ))
        }
    };
    let mut out = format!(
        "NRRD0004\ntype: {ty}\ndimension: 3\nsizes: {} {} {}\nspacings: {} {} {}\nendian: little\nencoding: {}\n\n",
        vol.dims[0],
        vol.dims[1],
        vol.dims[2],
        vol.spacing[0],
        vol.spacing[1],
        vol.spacing[2],
        if gzip { "gzip" } else { "raw" }
    )
    .into_bytes();
    if gzip {
        let mut e = flate2::write::GzEncoder::new(out, flate2::Compression::fast());
        e.write_all(&raw)?;
        out = e.finish()?;
    } else {
        out.extend_from_slice(&raw);
    }
    Ok(out)
}

/// Writes a NRRD file atomically ([`crate::io::write_atomic`]).
///
/// # Errors
/// As [`nrrd_bytes`] and I/O errors naming the file.
pub fn write_nrrd(path: &Path, vol: &Volume, gzip: bool) -> std::io::Result<()> {
    let b = nrrd_bytes(vol, gzip)
        .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", path.display())))?;
    crate::io::write_atomic(path, &b)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use crate::volume::{open, OpenOptions};

    #[test]
    fn noise_grows_from_noise_to_noise_end() {
        let mut spec = ShellsSpec::new(32, 3, 7);
        spec.width = 0.5;
        spec.noise = 0.01;
        spec.noise_end = Some(0.05);
        // Background voxels far from the shells: the sample std is the noise of the step.
        let std_at = |t: usize| {
            let (v, l, truth) = shells_step(&spec, t);
            let (VoxelData::F32(val), VoxelData::U8(lab)) = (&v.data, &l.data) else {
                panic!()
            };
            let far = truth.radii[2] + 3.0;
            let mut xs = Vec::new();
            for k in 0..32 {
                for j in 0..32 {
                    for i in 0..32 {
                        let d = [
                            i as f64 + 0.5 - truth.centre[0],
                            j as f64 + 0.5 - truth.centre[1],
                            k as f64 + 0.5 - truth.centre[2],
                        ];
                        let idx = v.index(i, j, k);
                        if lab[idx] == 0 && (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() > far {
                            xs.push(val[idx] as f64);
                        }
                    }
                }
            }
            let n = xs.len() as f64;
            let m = xs.iter().sum::<f64>() / n;
            (xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n).sqrt()
        };
        let (s0, s1, s2) = (std_at(0), std_at(1), std_at(2));
        assert!((s0 / 0.01 - 1.0).abs() < 0.1, "step 0 std {s0}");
        assert!((s1 / 0.03 - 1.0).abs() < 0.1, "step 1 std {s1}");
        assert!((s2 / 0.05 - 1.0).abs() < 0.1, "step 2 std {s2}");
    }

    #[test]
    fn shells_roundtrip_through_nrrd() {
        let mut spec = ShellsSpec::new(24, 3, 4);
        spec.width = 0.5;
        let (v, l, truth) = shells_step(&spec, 2);
        assert_eq!(truth.values[2], 0.53);
        let dir = tempfile::tempdir().unwrap();
        for (vol, gz) in [(&v, true), (&l, false), (&l, true)] {
            let p = dir.path().join("x.nrrd");
            write_nrrd(&p, vol, gz).unwrap();
            let back = open(&p, &OpenOptions::default()).unwrap();
            assert_eq!(back.dims, vol.dims);
            assert_eq!(back.data, vol.data);
        }
        // Labels follow the radius of the voxel centre; values agree away from boundaries.
        let VoxelData::U8(lab) = &l.data else {
            panic!()
        };
        let VoxelData::F32(val) = &v.data else {
            panic!()
        };
        // Step 2's centre is (13.2, 12.6, 11.4).
        let c = v.index(13, 12, 11);
        assert_eq!(lab[c], 1);
        assert!((val[c] as f64 - 0.9).abs() < 0.06);
        assert_eq!(lab[0], 0);
        assert!((val[0] as f64).abs() < 0.06);
        assert!(lab.contains(&2) && lab.contains(&3));
        // Seeded: the same step twice is identical, another step differs.
        assert_eq!(shells_step(&spec, 2).0, v);
        assert_ne!(shells_step(&spec, 1).0.data, v.data);
        let bad = Volume {
            data: VoxelData::I16(vec![0; 24 * 24 * 24]),
            ..v.clone()
        };
        assert!(nrrd_bytes(&bad, true).is_err());
    }
}
