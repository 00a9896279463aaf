//! `mpirun -np N voxmix fit|render …`: the commands of a distributed run (`voxmix::dist`).
//!
//! [`World`] is this process's place in the job: one process (no launcher, or a build
//! without the `mpi` feature) or a rank of an MPI job. Rank 0 writes the files and prints;
//! the other ranks print nothing but errors. An error on any rank is printed with its rank
//! and ends the whole job (`MPI_Abort`), so no rank is left waiting.

use std::time::Instant;

use anyhow::{bail, Context as _, Result};

use super::args::{XAxis, YAxis};
use super::common::{finish_gpu, gpu_context, progress_bar, report, DeviceChoice, Global};
use super::fit::{apply_opacity_grid, default_spec, write_fit, FitArgs, Fitted, OpacityArg};
use super::render::{float_image, frame_settings, write_outputs, RenderArgs};
use voxmix::dist::{self, Comm};
use voxmix::features::stream::StreamOptions;
use voxmix::gmm::model::Model;
use voxmix::gpu::{Context, Format};

/// This process's place in the job.
pub(crate) enum World {
    /// One process.
    Solo(dist::Solo),
    /// A rank of an MPI job.
    #[cfg(feature = "mpi")]
    Mpi(dist::mpi::MpiComm),
}

impl World {
    /// One process, or, under an MPI launcher, this rank of the job.
    ///
    /// # Errors
    /// Launched by `mpirun` but built without the `mpi` feature (every process would run
    /// the whole command and write the same files); MPI failing to start.
    pub(crate) fn start() -> Result<Self> {
        #[cfg(feature = "mpi")]
        if dist::launched() {
            return Ok(World::Mpi(dist::mpi::MpiComm::init()?));
        }
        if dist::launched() && !cfg!(feature = "mpi") && dist::launcher_size() > 1 {
            bail!("launched by mpirun with {} processes, but this voxmix was built without MPI; rebuild with `cargo build --release --features mpi` (docs/distributed.md)", dist::launcher_size());
        }
        Ok(World::Solo(dist::Solo))
    }

    /// The communicator.
    pub(crate) fn comm(&self) -> &dyn Comm {
        match self {
            World::Solo(s) => s,
            #[cfg(feature = "mpi")]
            World::Mpi(m) => m,
        }
    }

    /// Ends every process of the job after an error on this one.
    pub(crate) fn abort(&self, code: i32) {
        #[cfg(feature = "mpi")]
        if let World::Mpi(m) = self {
            if m.size() > 1 {
                m.abort(code);
            }
        }
        let _ = code;
    }
}

/// The device of this rank: with `--device gpu` (the default) and several GPUs of the best
/// kind on the node, the one at the node-local rank (`OMPI_COMM_WORLD_LOCAL_RANK`,
/// `MPI_LOCALRANKID`, `SLURM_LOCALID`) modulo their number; `--device N` as given.
pub(crate) fn rank_gpu(cli: &Global) -> Result<Option<Context>> {
    match cli.device_choice()? {
        DeviceChoice::Cpu => Ok(None),
        DeviceChoice::Gpu(Some(_)) => Ok(Some(gpu_context(cli)?)),
        DeviceChoice::Gpu(None) => {
            let local = [
                "OMPI_COMM_WORLD_LOCAL_RANK",
                "MPI_LOCALRANKID",
                "SLURM_LOCALID",
            ]
            .iter()
            .find_map(|v| std::env::var(v).ok()?.parse::<usize>().ok())
            .unwrap_or(0);
            let devs = voxmix::gpu::list_devices()?;
            let best = devs.iter().map(|d| d.kind).max();
            let same: Vec<usize> = devs
                .iter()
                .filter(|d| Some(d.kind) == best)
                .map(|d| d.index)
                .collect();
            if same.len() > 1 {
                let mut g = cli.clone();
                g.device = Some(same[local % same.len()].to_string());
                Ok(Some(gpu_context(&g)?))
            } else {
                Ok(Some(gpu_context(cli)?))
            }
        }
    }
}

fn spinner(comm: &dyn Comm, what: &str) -> indicatif::ProgressBar {
    if comm.rank() == 0 {
        progress_bar(what)
    } else {
        indicatif::ProgressBar::hidden()
    }
}

/// The distributed value × gradient fit of `spec` (histogram or voxel EM) with rank 0's
/// spinner; rank 0 gets the outcome and the reduced histogram.
fn run_fit(
    comm: &dyn Comm,
    ctx: Option<&Context>,
    src: &mut dyn voxmix::volume::SlabSource,
    o: &StreamOptions,
    spec: &voxmix::fitting::FitSpec,
) -> Result<
    Option<(
        voxmix::fitting::FitOutcome,
        voxmix::features::stream::Streamed,
    )>,
> {
    let pb = spinner(comm, "fit");
    let mut cb = report(&pb);
    let fit = if spec.method == voxmix::fitting::Method::Voxels {
        dist::fit::fit_voxels
    } else {
        dist::fit::fit
    };
    let r = fit(
        comm,
        ctx,
        src,
        o,
        spec,
        ["value", "gradient_magnitude"],
        &mut cb,
    );
    pb.finish_and_clear();
    Ok(r?)
}

/// `mpirun -np N voxmix fit …`: the distributed histogram fit, or voxel EM with one
/// reduction per E-step (`--method voxels`).
///
/// # Errors
/// Flags that need the whole volume on one process, and any failure of the fit.
pub(crate) fn fit(cli: &Global, a: &FitArgs, comm: &dyn Comm) -> Result<()> {
    let t_start = Instant::now();
    let spec = a.spec()?;
    let opts = a.vol.options()?;
    if opts.mask.is_some() {
        bail!("--mask is not supported in a distributed fit; apply the mask to the file first");
    }
    if a.axes.resolve(None)? != XAxis::Value || a.axes.resolve_y(None)? != YAxis::Gradient {
        bail!("a distributed fit takes value × gradient features (--x value --y gradient); derived axes and two-variable spaces are computed in core");
    }
    let ctx = rank_gpu(cli)?;
    let t_device = t_start.elapsed().as_secs_f64();
    let tr = Instant::now();
    let mut src = voxmix::volume::open_slabs(&a.vol.volume, &opts)?;
    let open_s = tr.elapsed().as_secs_f64();
    let o = StreamOptions {
        bins: a.em.bins()?,
        ..Default::default()
    };
    let r = run_fit(comm, ctx.as_ref(), src.as_mut(), &o, &spec)?;
    if let Some(c) = &ctx {
        finish_gpu(c)?;
    }
    let grid = (src.dims(), src.spacing());
    if let Some((mut out, st)) = r {
        out.times.read += open_s;
        if let Some(f) = out.model.fit.as_mut() {
            f.extra.insert(
                "bytes_sent_by_rank0".into(),
                serde_json::json!(comm.bytes_sent()),
            );
        }
        write_fit(
            a,
            ctx.as_ref(),
            Fitted {
                out,
                hist: st.hist,
                norm: st.norm,
                source_kind: src.kind(),
                grid,
                axes: ["value".into(), "gradient_magnitude".into()],
                t_start,
                t_device,
                processes: comm.size(),
            },
        )?;
    }
    Ok(())
}

/// `mpirun -np N voxmix render …`: the sort-last distributed frame.
///
/// # Errors
/// Flags that need the whole volume on one process, and any failure.
pub(crate) fn render(cli: &Global, a: &RenderArgs, comm: &dyn Comm) -> Result<()> {
    if a.session.is_some() || a.lod.is_some() {
        bail!("--session and --lod are not supported in a distributed render; each process renders its own slab at full resolution");
    }
    if cli.device_choice()? == DeviceChoice::Cpu {
        bail!("voxmix render runs on the GPU (lavapipe when there is none)");
    }
    let format = match a.features.as_str() {
        "unorm16" => Format::Rg16Unorm,
        "float32" => Format::Rg32Float,
        other => bail!("--features: expected unorm16 or float32, got `{other}`"),
    };
    let opts = a.vol.options()?;
    if opts.mask.is_some() {
        bail!("--mask is not supported in a distributed render; apply the mask to the file first");
    }
    let given = a.model.as_deref().map(Model::load).transpose()?;
    let model_axes = given.as_ref().map(|m| &m.feature_space.axes);
    if a.axes.resolve(model_axes)? != XAxis::Value
        || a.axes.resolve_y(model_axes)? != YAxis::Gradient
    {
        bail!("a distributed render takes value × gradient features; derived axes and two-variable spaces are computed in core");
    }
    let ctx = rank_gpu(cli)?.context("the GPU context")?;
    let mut src = voxmix::volume::open_slabs(&a.vol.volume, &opts)?;
    let (dims, spacing) = (src.dims(), src.spacing());
    dist::check_split(comm, src.name(), dims[2])?;
    let mut model = match given {
        Some(m) => m,
        None => {
            // The fit command's default fit, distributed; rank 0 hands the model on.
            let spec = default_spec(a.k)?;
            let o = StreamOptions::default();
            let json = match run_fit(comm, Some(&ctx), src.as_mut(), &o, &spec)? {
                Some((mut out, st)) => {
                    apply_opacity_grid(
                        &mut out.model,
                        &st.hist,
                        dims,
                        spacing,
                        a.opacity.unwrap_or(OpacityArg::Auto),
                    );
                    eprintln!(
                        "voxmix: fitted k = {} on {} processes (log-likelihood {:.5} nats/voxel)",
                        out.model.components.len(),
                        comm.size(),
                        out.exact_loglik
                    );
                    serde_json::to_vec(&out.model)?
                }
                None => Vec::new(),
            };
            let json = dist::broadcast(comm, 0, json)?;
            serde_json::from_slice(&json).context("the model from rank 0")?
        }
    };
    let fs = model.feature_space.clone();
    let norm = fs.normalization();
    if let (Some(rule), true) = (a.opacity, a.model.is_some()) {
        let o = StreamOptions {
            value_range: Some((norm.vmin, norm.vmax)),
            gradient_max: Some(norm.gmax),
            atoms: false,
            ..Default::default()
        };
        let st = voxmix::fitting::prepare_streamed_reduced(
            Some(&ctx),
            src.as_mut(),
            &o,
            &dist::CommReduce { comm },
        )?;
        apply_opacity_grid(&mut model, &st.hist, dims, spacing, rule);
    }
    let t = Instant::now();
    let mut slab = dist::render::slab_job(comm, &ctx, src.as_mut(), format, norm)?;
    let setup_s = t.elapsed().as_secs_f64();
    let etfs = voxmix::tf::etfs_from_model(&model)?;
    let extent = slab.domain.box_extent;
    let (mut st, cams) = frame_settings(a, extent)?;
    for (i, c) in cams.iter().enumerate() {
        st.camera = c.clone();
        let tf = Instant::now();
        let sent0 = comm.bytes_sent();
        let (img, stats) = dist::render::render_frame(comm, &mut slab, &etfs, &st)?;
        let frame_s = tf.elapsed().as_secs_f64();
        if let Some(px) = img {
            let img = float_image(px, c.width, c.height);
            if a.orbit.is_some() {
                write_outputs(&img, &a.output.join(format!("orbit_{i:04}.png")), None)?;
            } else {
                write_outputs(&img, &a.output, a.float.as_deref())?;
                println!(
                    "{}: {}x{} {:?} step {} with {} ETFs on {} processes (rank 0: layers {}..{} of {}, {:.1} ms GPU), slab setup {:.2} s, frame {:.3} s, rank 0 sent {} -> {}",
                    a.vol.volume.display(),
                    c.width,
                    c.height,
                    st.integration,
                    st.step,
                    stats.etfs,
                    comm.size(),
                    slab.layers.0,
                    slab.layers.1,
                    dims[2],
                    stats.timings.total_ms(),
                    setup_s,
                    frame_s,
                    voxmix::volume::human_bytes(comm.bytes_sent() - sent0),
                    a.output.display()
                );
            }
        }
    }
    finish_gpu(&ctx)?;
    Ok(())
}
