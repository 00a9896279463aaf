//! What every command shares: the global flags ([`Global`]), the device they choose, the
//! end-of-command validation check, progress bars and small writers.

use std::ops::ControlFlow;
use std::path::Path;

use anyhow::{bail, Context as _, Result};
use clap::Args;

use voxmix::gmm::{Progress, Stage};
use voxmix::gpu::{Context, GpuOptions};

/// The flags every command takes.
#[derive(Args, Debug, Clone, Default)]
pub struct Global {
    /// Where to compute: `gpu` (the best scored Vulkan device, default), `cpu` (the f64
    /// reference code, no Vulkan), or a device index N from `voxmix devices`.
    #[arg(long, global = true, value_name = "gpu|cpu|N")]
    pub device: Option<String>,
    /// Enable the Khronos validation layer and report its messages.
    #[arg(long, global = true)]
    pub validation: bool,
    /// More log output (-v info, -vv debug).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
}

/// Where to compute.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceChoice {
    /// The GPU, optionally a given physical device.
    Gpu(Option<usize>),
    /// The f64 CPU reference.
    Cpu,
}

impl Global {
    /// The `--device` choice.
    ///
    /// # Errors
    /// An unknown value.
    pub fn device_choice(&self) -> Result<DeviceChoice> {
        match self.device.as_deref().map(str::trim) {
            None | Some("gpu") => Ok(DeviceChoice::Gpu(None)),
            Some("cpu") => Ok(DeviceChoice::Cpu),
            Some(n) => n
                .parse::<usize>()
                .map(|i| DeviceChoice::Gpu(Some(i)))
                .map_err(|_| anyhow::anyhow!("--device: expected gpu, cpu or a device index (see `voxmix devices`), got `{n}`")),
        }
    }
}

/// Opens the Vulkan device the flags ask for.
pub(crate) fn gpu_context(cli: &Global) -> Result<Context> {
    let ctx = Context::new(&GpuOptions {
        validation: cli.validation,
        device_index: match cli.device_choice()? {
            DeviceChoice::Gpu(i) => i,
            DeviceChoice::Cpu => None,
        },
    })?;
    log::info!("GPU: {}", ctx.info().summary());
    Ok(ctx)
}

/// Reports validation messages at the end of a GPU command.
pub(crate) fn finish_gpu(ctx: &Context) -> Result<()> {
    if ctx.validation_enabled() && ctx.validation().total() > 0 {
        bail!(
            "{} Vulkan validation message(s) (run with -v to see them): {}",
            ctx.validation().total(),
            ctx.validation()
                .messages()
                .first()
                .cloned()
                .unwrap_or_default()
        );
    }
    Ok(())
}

/// Opens the device the flags ask for (None for the CPU).
pub(crate) fn maybe_gpu(cli: &Global) -> Result<Option<Context>> {
    Ok(match cli.device_choice()? {
        DeviceChoice::Cpu => None,
        DeviceChoice::Gpu(_) => Some(gpu_context(cli)?),
    })
}

/// A progress bar fed by EM's progress callback.
pub(crate) fn progress_bar(what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new_spinner();
    pb.set_style(
        indicatif::ProgressStyle::with_template("{spinner} {prefix} [{elapsed}] {msg}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
    );
    pb.set_prefix(what.to_string());
    pb.enable_steady_tick(std::time::Duration::from_millis(120));
    pb
}

pub(crate) fn report(pb: &indicatif::ProgressBar) -> impl FnMut(&Progress) -> ControlFlow<()> + '_ {
    move |p: &Progress| {
        let stage = match p.stage {
            Stage::Init => "init",
            Stage::Em => "EM",
            Stage::Partial => "candidates",
        };
        pb.set_message(format!(
            "k = {} · {stage} iteration {} · mean log-likelihood {:.5}",
            p.k, p.iteration, p.mean_loglik
        ));
        ControlFlow::Continue(())
    }
}

pub(crate) fn write_png(c: &voxmix::plot::Canvas, path: &Path) -> Result<()> {
    c.save_png(path)
        .with_context(|| format!("writing {}", path.display()))
}

/// The kB value of the line `key:` of a `/proc` status file, in bytes.
fn proc_kb(file: &str, key: &str) -> Option<u64> {
    let s = std::fs::read_to_string(file).ok()?;
    let line = s.lines().find(|l| l.starts_with(key))?;
    let kb: u64 = line
        .trim_start_matches(key)
        .trim_start_matches(':')
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some(kb * 1024)
}

/// The peak resident set size of this process so far (`VmHWM` of `/proc/self/status`), in
/// bytes; `None` where the kernel does not report it (not Linux). The series commands record it
/// after every step so that a run shows its memory stays O(one step) as the series grows.
pub(crate) fn peak_rss_bytes() -> Option<u64> {
    proc_kb("/proc/self/status", "VmHWM")
}

/// Bytes of memory the kernel reports available (`MemAvailable`), if it does.
pub(crate) fn available_memory() -> Option<u64> {
    proc_kb("/proc/meminfo", "MemAvailable")
}

#[cfg(test)]
mod tests {
    #[test]
    fn peak_rss_grows_with_a_touched_allocation() {
        let before = super::peak_rss_bytes().expect("Linux reports VmHWM");
        // Touch 64 MiB so it is resident; the high-water mark must cover it.
        let v = vec![1u8; 64 << 20];
        let after = super::peak_rss_bytes().expect("VmHWM");
        assert!(v.iter().map(|&b| b as u64).sum::<u64>() == 64 << 20);
        assert!(after >= before && after >= 64 << 20, "{before} → {after}");
    }
}
