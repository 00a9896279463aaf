//! `voxmix convert`: any volume voxmix reads to an OME-Zarr 0.5 image with a multiscale
//! pyramid (docs/formats.md#ome-zarr), streamed slab by slab so that the volume's size does
//! not bound what can be converted.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::{Args, ValueEnum};

use super::args::VolumeArgs;
use voxmix::volume::zarr::{write_ome_zarr, ZarrCodec, ZarrWriteOptions};
use voxmix::volume::{self, human_bytes};

/// Compression inside the shards.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum CodecArg {
    Gzip,
    Zstd,
    None,
}

/// `voxmix convert`.
#[derive(Args, Debug)]
pub struct ConvertArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    /// The OME-Zarr store to write (a folder, conventionally `NAME.ome.zarr`); an existing
    /// Zarr store there is replaced once the new one is complete.
    #[arg(short, long, value_name = "OUT.zarr")]
    pub output: PathBuf,
    /// Chunk edge in voxels (the unit of reading; shards hold up to 1×4×4 chunks).
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u32).range(4..=1024))]
    pub chunk: u32,
    /// Pyramid levels including full resolution (default: halve until one chunk holds the
    /// largest side).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..=16))]
    pub levels: Option<u32>,
    /// Compression of the chunks.
    #[arg(long, value_enum, default_value = "gzip")]
    pub codec: CodecArg,
    /// Compression level (gzip 0–9, default 5; zstd −7–22, default 3).
    #[arg(long, allow_hyphen_values = true)]
    pub codec_level: Option<i32>,
    /// Unit of the spacing, written into the OME axes (e.g. `millimeter`, `micrometer`).
    #[arg(long)]
    pub unit: Option<String>,
}

/// Runs `voxmix convert`.
pub fn run(a: &ConvertArgs) -> Result<()> {
    if a.vol.invalid.mask.is_some() {
        bail!("--mask: convert copies the voxels as they are; apply the mask when fitting or rendering the converted store");
    }
    let codec = match (a.codec, a.codec_level) {
        (CodecArg::None, _) => ZarrCodec::None,
        (CodecArg::Gzip, l) => {
            let l = l.unwrap_or(5);
            if !(0..=9).contains(&l) {
                bail!("--codec-level: gzip levels run from 0 to 9, got {l}");
            }
            ZarrCodec::Gzip(l as u32)
        }
        (CodecArg::Zstd, l) => {
            let l = l.unwrap_or(3);
            if !(-7..=22).contains(&l) {
                bail!("--codec-level: zstd levels run from -7 to 22, got {l}");
            }
            ZarrCodec::Zstd(l)
        }
    };
    let opts = a.vol.options()?;
    let mut src = volume::open_slabs(&a.vol.volume, &opts)?;
    let name = a
        .vol
        .volume
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("image")
        .to_string();
    let w = ZarrWriteOptions {
        chunk: a.chunk as usize,
        levels: a.levels.map(|l| l as usize),
        codec,
        name,
        unit: a.unit.clone(),
    };
    let pb = indicatif::ProgressBar::new(0);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "converting [{elapsed}] {bar:30} {pos}/{len} layers (all levels) {msg}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let t0 = Instant::now();
    let r = write_ome_zarr(src.as_mut(), &a.output, &w, &mut |done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    });
    pb.finish_and_clear();
    let s = r?;
    let sizes: Vec<String> = s
        .levels
        .iter()
        .map(|d| format!("{}×{}×{}", d[0], d[1], d[2]))
        .collect();
    println!(
        "wrote {}: OME-Zarr 0.5, {} level{} ({}), {} {}, {} in {:.2} s (read {})",
        a.output.display(),
        s.levels.len(),
        if s.levels.len() == 1 { "" } else { "s" },
        sizes.join(", "),
        src.voxel_type().name(),
        match codec {
            ZarrCodec::None => "uncompressed".to_string(),
            ZarrCodec::Gzip(l) => format!("gzip {l}"),
            ZarrCodec::Zstd(l) => format!("zstd {l}"),
        },
        human_bytes(s.bytes),
        t0.elapsed().as_secs_f64(),
        src.kind(),
    );
    Ok(())
}
