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
    let d = volume::describe(&a.vol.volume, &o)?;
    // What voxmix will hold per volume: the voxels, per-voxel features (2 × f32) for voxel
    // EM, the unorm16×2 feature image for rendering.
    let n = d.header.voxels_per_step();
    let (features_bytes, image_bytes) = (8 * n, 4 * n);
    if a.json {
        let mut j = d.to_json();
        j["memory"]["features"] = features_bytes.into();
        j["memory"]["feature_image"] = image_bytes.into();
        println!("{}", serde_json::to_string_pretty(&j)?);
        return Ok(());
    }
    println!("{d}");
    println!(
        "needs:    voxels {} + per-voxel features {} (voxel EM) + feature image {} (rendering)",
        volume::human_bytes(d.header.memory_bytes() / d.header.steps.max(1) as u64),
        volume::human_bytes(features_bytes),
        volume::human_bytes(image_bytes)
    );
    Ok(())
}
