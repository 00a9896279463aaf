//! What a file holds, for `voxmix info`: the header, the values of every step, missing
//! voxels, and which commands take the file ([`describe`]).

use std::path::Path;

use super::header::{InvalidPolicy, OpenOptions, VolumeHeader};
use super::{human_bytes, Result};

/// The commands that take a 3D volume.
pub const VOLUME_COMMANDS: [&str; 4] = ["info", "histogram", "fit", "render"];
/// The commands that take a 4D file (a time series).
pub const SERIES_COMMANDS: [&str; 4] = ["info", "series fit", "series render", "series score"];

/// What [`describe`] found.
#[derive(Clone, Debug, PartialEq)]
pub struct Description {
    /// The header ([`super::probe`]): format, dims per step, steps, types, spacing.
    pub header: VolumeHeader,
    /// Values of the loaded voxels, all steps; `Err` with the one-line message when the
    /// header reads but the voxels do not (e.g. a `.hdr` without its `.img`).
    pub values: std::result::Result<Values, String>,
    /// The commands that take this file (`voxmix <command>`).
    pub commands: Vec<&'static str>,
}

/// Value statistics over all steps.
#[derive(Clone, Debug, PartialEq)]
pub struct Values {
    /// (min, max) of the finite voxels; `None` when none is finite.
    pub range: Option<(f64, f64)>,
    /// NaN or infinite voxels, all steps.
    pub invalid: u64,
    /// Invalid voxels per step (one entry for a 3D file).
    pub invalid_per_step: Vec<u64>,
    /// Voxels, all steps.
    pub voxels: u64,
}

/// Reads `path` (header, then every step with NaN/Inf counted, not refused) and says what it
/// holds and which commands take it.
///
/// # Errors
/// What [`super::probe`] reports; load failures after a good header land in
/// [`Description::values`] instead.
pub fn describe(path: &Path, opts: &OpenOptions) -> Result<Description> {
    let header = super::probe(path, opts)?;
    let counting = OpenOptions {
        invalid: InvalidPolicy::Mask,
        ..opts.clone()
    };
    if header.steps == 1 && super::slab::why_not_streamed(&header).is_none() {
        let values = streamed_values(path, &counting).map_err(|e| e.to_string());
        return Ok(Description {
            header,
            values,
            commands: VOLUME_COMMANDS.to_vec(),
        });
    }
    let values = match super::load(&header, &counting) {
        Ok(vols) => {
            let mut lo = f64::INFINITY;
            let mut hi = f64::NEG_INFINITY;
            let mut per = Vec::with_capacity(vols.len());
            let mut voxels = 0u64;
            for v in &vols {
                let (a, b) = v.value_range();
                lo = lo.min(a);
                hi = hi.max(b);
                per.push(v.invalid_count() as u64);
                voxels += v.len() as u64;
            }
            Ok(Values {
                range: (lo <= hi).then_some((lo, hi)),
                invalid: per.iter().sum(),
                invalid_per_step: per,
                voxels,
            })
        }
        Err(e) => Err(e.to_string()),
    };
    let commands = if header.steps > 1 {
        SERIES_COMMANDS.to_vec()
    } else {
        VOLUME_COMMANDS.to_vec()
    };
    Ok(Description {
        header,
        values,
        commands,
    })
}

/// Value range and invalid voxels of a streamable file, a slab at a time.
fn streamed_values(path: &Path, opts: &OpenOptions) -> Result<Values> {
    let mut src = super::open_slabs(path, opts)?;
    let [nx, ny, nz] = src.dims();
    let layers = ((1usize << 22) / (nx * ny).max(1)).clamp(1, nz.max(1));
    let (mut lo, mut hi, mut invalid) = (f64::INFINITY, f64::NEG_INFINITY, 0u64);
    let mut z0 = 0;
    while z0 < nz {
        let z1 = (z0 + layers).min(nz);
        let s = src.read_layers(z0, z1)?;
        let (a, b) = s.value_range();
        lo = lo.min(a);
        hi = hi.max(b);
        invalid += s.invalid_count() as u64;
        z0 = z1;
    }
    Ok(Values {
        range: (lo <= hi).then_some((lo, hi)),
        invalid,
        invalid_per_step: vec![invalid],
        voxels: (nx * ny * nz) as u64,
    })
}

impl Description {
    /// A JSON object for `voxmix info --json`.
    pub fn to_json(&self) -> serde_json::Value {
        let h = &self.header;
        let mut j = serde_json::json!({
            "file": h.path.display().to_string(),
            "format": h.format.name(),
            "dims": h.dims,
            "steps": h.steps,
            "spacing": h.spacing,
            "voxel_type": h.voxel_type.name(),
            "stored_type": h.stored_type.name(),
            "endian": h.endian.name(),
            "encoding": h.encoding.name(),
            "commands": self.commands,
            "memory": {"voxels": h.memory_bytes(), "peak": h.peak_bytes()},
        });
        if let Some(t) = h.time_spacing {
            j["time_spacing"] = serde_json::json!({"value": t.value, "seconds": t.seconds});
        }
        if let Some(d) = &h.detail {
            j["detail"] = serde_json::json!(d);
        }
        match &self.values {
            Ok(v) => {
                j["value_range"] = serde_json::json!(v.range.map(|(a, b)| [a, b]));
                j["invalid_voxels"] = serde_json::json!(v.invalid);
                if h.steps > 1 {
                    j["invalid_per_step"] = serde_json::json!(v.invalid_per_step);
                }
                j["voxels"] = serde_json::json!(v.voxels);
            }
            Err(e) => j["load_error"] = serde_json::json!(e),
        }
        j
    }
}

/// The text of `voxmix info`: the header summary, then values and commands.
impl std::fmt::Display for Description {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "{}", self.header)?;
        match &self.values {
            Ok(v) => {
                match v.range {
                    Some((lo, hi)) => writeln!(f, "range:    [{lo}, {hi}]")?,
                    None => writeln!(f, "range:    none (no finite voxel)")?,
                }
                if v.invalid > 0 {
                    let pct = 100.0 * v.invalid as f64 / v.voxels.max(1) as f64;
                    write!(
                        f,
                        "invalid:  {} NaN/Inf voxels ({pct:.2} %), masked with `--invalid mask`",
                        v.invalid
                    )?;
                    if self.header.steps > 1 {
                        let steps = v.invalid_per_step.iter().filter(|&&c| c > 0).count();
                        write!(f, " (in {steps} of {} steps)", self.header.steps)?;
                    }
                    writeln!(f)?;
                }
            }
            Err(e) => writeln!(f, "voxels:   cannot be loaded: {e}")?,
        }
        let what = if self.header.steps > 1 {
            format!(
                "a time series of {} volumes of {} ({} each)",
                self.header.steps,
                self.header
                    .dims
                    .iter()
                    .map(|d| d.to_string())
                    .collect::<Vec<_>>()
                    .join(" x "),
                human_bytes(self.header.memory_bytes() / self.header.steps.max(1) as u64)
            )
        } else {
            "one volume".to_string()
        };
        write!(
            f,
            "commands: {what}: voxmix {}",
            self.commands.join(", voxmix ")
        )
    }
}
