//! `voxmix info`: what a volume file holds and what voxmix needs to work on it.

use anyhow::Result;
use clap::Args;

use super::args::VolumeArgs;
use voxmix::volume;

/// `voxmix info`.
#[derive(Args, Debug)]
pub struct InfoArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// `voxmix info`.
pub(crate) fn run(a: &InfoArgs) -> Result<()> {
    let o = a.vol.options()?;
    let h = volume::probe(&a.vol.volume, &o)?;
    let vol = volume::open(&a.vol.volume, &o)?;
    let (lo, hi) = vol.value_range();
    let n = vol.len() as u64;
    // What voxmix will hold: the voxels, per-voxel features (2 × f32) for voxel EM, the
    // unorm16×2 feature image for rendering.
    let features_bytes = 8 * n;
    let image_bytes = 4 * n;
    if a.json {
        let j = serde_json::json!({
            "file": a.vol.volume.display().to_string(),
            "format": h.format.name(),
            "dims": vol.dims,
            "spacing": vol.spacing,
            "voxel_type": vol.data.voxel_type().name(),
            "stored_type": h.stored_type.name(),
            "endian": h.endian.name(),
            "encoding": h.encoding.name(),
            "value_range": [lo, hi],
            "voxels": n,
            "memory": {"voxels": h.memory_bytes(), "features": features_bytes, "feature_image": image_bytes},
        });
        println!("{}", serde_json::to_string_pretty(&j)?);
        return Ok(());
    }
    let text = h.to_string();
    print!("{text}");
    if !text.ends_with('\n') {
        println!();
    }
    println!("range:    [{lo}, {hi}]");
    println!(
        "needs:    voxels {} + per-voxel features {} (voxel EM) + feature image {} (rendering)",
        volume::human_bytes(h.memory_bytes()),
        volume::human_bytes(features_bytes),
        volume::human_bytes(image_bytes)
    );
    Ok(())
}
