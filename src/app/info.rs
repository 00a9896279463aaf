//! `voxmix info`: what a volume file holds and what each command needs in host and device
//! memory to work on it.

use anyhow::Result;
use clap::Args;

use super::args::VolumeArgs;
use super::common::available_memory;
use super::fit::voxel_em_host_bytes;
use voxmix::features::stream::SLAB_VOXELS;
use voxmix::volume::{self, human_bytes, VolumeHeader};

/// `voxmix info`.
#[derive(Args, Debug)]
pub struct InfoArgs {
    #[command(flatten)]
    pub vol: VolumeArgs,
    /// Print JSON instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Storage binding the estimates assume for one GPU slab of features (Mesa lavapipe's
/// `maxStorageBufferRange`; larger on most GPUs, which only makes slabs larger).
const BINDING: u64 = 128 << 20;

/// One command's memory needs.
struct Need {
    command: &'static str,
    host: u64,
    device: u64,
    note: String,
}

/// The memory each command needs for the volume of `h` (see docs/formats.md#streaming).
fn needs(h: &VolumeHeader) -> Vec<Need> {
    let n = h.voxels_per_step();
    let layer = (h.dims[0] * h.dims[1]) as u64;
    let vb = h.voxel_type.size() as u64;
    let streamed = volume::slab::why_not_streamed(h).is_none();
    let in_core = if streamed { 0 } else { h.memory_bytes() };
    let read_note = match volume::slab::why_not_streamed(h) {
        None => "streamed from the file".to_string(),
        Some(why) => format!("loaded in core first ({why})"),
    };
    // GPU slab: as many layers as one binding of features holds.
    let lps = (BINDING / (8 * layer).max(1)).clamp(1, h.dims[2] as u64);
    let gpu_slab = lps * layer;
    // Host per GPU slab: raw values (+ ghosts), value' as f32, the features read back for
    // the atoms; histogram and atom summaries of 256² bins.
    let bins = 256u64 * 256;
    let hist_host = bins * (48 + 96);
    let gpu_host = (gpu_slab + 2 * layer) * (vb + 4) + gpu_slab * 8 + hist_host;
    let gpu_device = (gpu_slab + 2 * layer) * 4 + gpu_slab * 8 + bins * 48 + (1 << 20);
    // CPU slab: raw values, value' and |∇| in f64, features in f64 and f32.
    let threads = std::thread::available_parallelism().map_or(1, usize::from) as u64;
    let cpu_slab = (SLAB_VOXELS as u64).max(threads * layer);
    let cpu_host = (cpu_slab + 2 * layer) * vb + cpu_slab * (8 + 8 + 16 + 8) + hist_host;
    let device_voxels = 8 * n;
    vec![
        Need {
            command: "fit (histogram, the default)",
            host: in_core + gpu_host,
            device: gpu_device,
            note: format!("{read_note}; independent of the volume size"),
        },
        Need {
            command: "--device cpu fit (histogram)",
            host: in_core + cpu_host,
            device: 0,
            note: format!("{read_note}; independent of the volume size"),
        },
        Need {
            command: "fit --method voxels",
            host: voxel_em_host_bytes(n, vb, true),
            device: device_voxels,
            note: "the volume and every voxel's features on the host; on the device the \
                   features (8 B/voxel), streamed in chunks every EM iteration where they \
                   exceed the device heap"
                .into(),
        },
        Need {
            command: "--device cpu fit --method voxels",
            host: voxel_em_host_bytes(n, vb, false),
            device: 0,
            note: "the volume and f64 + f32 features of every voxel".into(),
        },
        Need {
            command: "render / view",
            host: h.memory_bytes(),
            device: 4 * n + (gpu_slab + 2 * layer) * 4 + gpu_slab * 8,
            note: "the volume on the host, the unorm16x2 feature image (4 B/voxel) and one \
                   feature slab on the device; beyond the device heap, `render` streams the \
                   volume into a level-of-detail image that fits (docs/image-model.md#level-of-detail)"
                .into(),
        },
    ]
}

/// `voxmix info`.
pub(crate) fn run(a: &InfoArgs) -> Result<()> {
    let o = a.vol.options()?;
    let d = volume::describe(&a.vol.volume, &o)?;
    let n = d.header.voxels_per_step();
    let (features_bytes, image_bytes) = (8 * n, 4 * n);
    let needs = needs(&d.header);
    let avail = available_memory();
    if a.json {
        let mut j = d.to_json();
        j["memory"]["features"] = features_bytes.into();
        j["memory"]["feature_image"] = image_bytes.into();
        j["memory"]["available_host"] = avail.into();
        j["memory"]["commands"] = needs
            .iter()
            .map(|x| {
                serde_json::json!({"command": x.command, "host_bytes": x.host,
                    "device_bytes": x.device, "note": x.note})
            })
            .collect::<Vec<_>>()
            .into();
        println!("{}", serde_json::to_string_pretty(&j)?);
        return Ok(());
    }
    println!("{d}");
    println!(
        "memory:   voxels {} + per-voxel features {} (voxel EM) + feature image {} (rendering){}",
        human_bytes(d.header.memory_bytes() / d.header.steps.max(1) as u64),
        human_bytes(features_bytes),
        human_bytes(image_bytes),
        avail
            .map(|b| format!("; {} of host memory available", human_bytes(b)))
            .unwrap_or_default()
    );
    println!(
        "needs (host / device; GPU slabs of one {} storage binding):",
        human_bytes(BINDING)
    );
    for x in &needs {
        let over = match avail {
            Some(b) if x.host > b => " — more host memory than available",
            _ => "",
        };
        println!(
            "  {:<34} host {:>10}  device {:>10}  {}{over}",
            x.command,
            human_bytes(x.host),
            if x.device == 0 {
                "-".to_string()
            } else {
                human_bytes(x.device)
            },
            x.note
        );
    }
    Ok(())
}
