//! `voxmix devices`: the Vulkan devices and the limits voxmix respects.

use anyhow::{bail, Result};

use voxmix::gpu;

/// `voxmix devices`.
pub(crate) fn run() -> Result<()> {
    let devs = gpu::list_devices()?;
    if devs.is_empty() {
        bail!("the Vulkan loader reports no device; install Mesa's lavapipe: apt-get install mesa-vulkan-drivers");
    }
    let chosen = devs
        .iter()
        .max_by_key(|d| (d.kind, std::cmp::Reverse(d.index)))
        .map(|d| d.index);
    for d in &devs {
        let mark = if Some(d.index) == chosen { "*" } else { " " };
        println!("{mark} {}", d.summary());
    }
    println!("(* = chosen by default; override with --device N or VOXMIX_DEVICE=N)");
    Ok(())
}
