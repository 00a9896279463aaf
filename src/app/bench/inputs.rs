//! The inputs of the benchmarks: default volumes, list and size flags.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};

use voxmix::volume::{self, OpenOptions, Volume};

/// The shared data folder beside the repository, where the default benchmark volumes live
/// (benchmarks only; tests never read it).
pub(super) fn shared_data() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../shared/data"))
}

/// A comma-separated list of numbers.
pub(super) fn parse_list<T: std::str::FromStr>(s: &str, what: &str) -> Result<Vec<T>> {
    s.split(',')
        .map(|x| {
            x.trim()
                .parse::<T>()
                .map_err(|_| anyhow::anyhow!("{what}: `{x}` is not a number"))
        })
        .collect()
}

/// `WxH`.
pub(super) fn parse_size(s: &str) -> Result<(u32, u32)> {
    let v: Vec<u32> = s
        .split(['x', 'X'])
        .map(|x| x.trim().parse::<u32>())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow::anyhow!("size `{s}`: expected WxH"))?;
    match v.as_slice() {
        [w, h] if *w > 0 && *h > 0 => Ok((*w, *h)),
        _ => bail!("size `{s}`: expected WxH"),
    }
}

/// Opens a benchmark volume with default options, NaN/Inf voxels left out (`--invalid mask`).
pub(super) fn open(p: &Path) -> Result<Volume> {
    let o = OpenOptions {
        invalid: volume::InvalidPolicy::Mask,
        ..OpenOptions::default()
    };
    Ok(volume::open(p, &o)?)
}
