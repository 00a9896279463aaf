//! The distributed histogram fit: every process streams its own slab, the histogram and
//! its atoms are reduced (`features::stream::stream_histogram_reduced`), rank 0 runs greedy
//! EM on the whole volume's histogram, and the exact log-likelihood of each mixture it
//! needs is summed over every process's slab.
//!
//! Traffic: the normalization (three reductions of one or two values), the histogram
//! (48 bytes per bin, once), the atom candidates and their counts, and per exact
//! log-likelihood one broadcast mixture (48 bytes per component) and one reduction of two
//! values. EM itself exchanges nothing: it runs on the histogram, whose size does not depend
//! on the volume's.

use std::ops::ControlFlow;

use super::{broadcast, check_split, Comm, CommError, CommReduce};
use crate::features::stream::{StreamOptions, Streamed};
use crate::features::FeatureError;
use crate::fitting::{
    fit_streamed_reduced, prepare_streamed_reduced, stream_loglik_reduced, FitOutcome, FitSpec,
    Result,
};
use crate::gmm::{Gaussian2, Mixture, Progress};
use crate::gpu::Context;
use crate::volume::SlabSource;

/// A mixture as bytes (weights, means and covariances as f64, exactly).
pub fn encode_mixture(m: Option<&Mixture>) -> Vec<u8> {
    let mut v: Vec<f64> = Vec::new();
    if let Some(m) = m {
        v.push(m.k() as f64);
        for (w, c) in m.weights.iter().zip(&m.comps) {
            v.extend_from_slice(&[*w, c.mean[0], c.mean[1], c.cov[0], c.cov[1], c.cov[2]]);
        }
    }
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The mixture of [`encode_mixture`] (`None` for the end-of-fit message).
///
/// # Errors
/// A malformed message.
pub fn decode_mixture(b: &[u8]) -> std::result::Result<Option<Mixture>, CommError> {
    if b.is_empty() {
        return Ok(None);
    }
    let v: Vec<f64> = b
        .chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect();
    let k = v[0] as usize;
    if v.len() != 1 + 6 * k || k == 0 {
        return Err(CommError(format!("a mixture message of {} bytes", b.len())));
    }
    let mut weights = Vec::with_capacity(k);
    let mut comps = Vec::with_capacity(k);
    for j in 0..k {
        let c = &v[1 + 6 * j..7 + 6 * j];
        weights.push(c[0]);
        comps.push(
            Gaussian2::new([c[1], c[2]], [c[3], c[4], c[5]])
                .map_err(|e| CommError(format!("component {j} of a mixture message: {e}")))?,
        );
    }
    Ok(Some(Mixture { weights, comps }))
}

/// The distributed histogram fit of `src` (each process passes its own open source of the
/// same file). Rank 0 returns the outcome and the reduced histogram, the others `None`.
///
/// # Errors
/// Read, feature, fitting and exchange errors; a volume with fewer layers than processes.
pub fn fit(
    comm: &dyn Comm,
    ctx: Option<&Context>,
    src: &mut dyn SlabSource,
    o: &StreamOptions,
    spec: &FitSpec,
    axes: [&str; 2],
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<Option<(FitOutcome, Streamed)>> {
    check_split(comm, src.name(), src.dims()[2]).map_err(FeatureError::from)?;
    let r = CommReduce { comm };
    let st = prepare_streamed_reduced(ctx, src, o, &r)?;
    if comm.rank() == 0 {
        let mut announce = |m: &Mixture| -> std::result::Result<(), FeatureError> {
            broadcast(comm, 0, encode_mixture(Some(m)))?;
            Ok(())
        };
        let out = fit_streamed_reduced(ctx, &st, src, o, spec, axes, progress, &r, &mut announce)?;
        broadcast(comm, 0, encode_mixture(None)).map_err(FeatureError::from)?;
        Ok(Some((out, st)))
    } else {
        // Serve rank 0's log-likelihood passes until it says the fit is done.
        loop {
            let msg = broadcast(comm, 0, Vec::new()).map_err(FeatureError::from)?;
            match decode_mixture(&msg).map_err(FeatureError::from)? {
                Some(m) => {
                    stream_loglik_reduced(ctx, src, &st.norm, &m, o, &r)?;
                }
                None => return Ok(None),
            }
        }
    }
}

/// This process's voxels of its own layers: the features of the whole-volume passes (the
/// GPU kernel, or the CPU path's f64 arithmetic rounded to f32, as in core), valid voxels
/// only, in voxel order.
fn own_points(
    ctx: Option<&Context>,
    src: &mut dyn SlabSource,
    norm: &crate::features::Normalization,
    own: (usize, usize),
    o: &StreamOptions,
) -> std::result::Result<Vec<[f32; 2]>, FeatureError> {
    use crate::features::stream::{cpu_slab_layers, cpu_slabs, gpu_opts, keep_valid, read_slab};
    use crate::features::stream::{to_f32, CpuSlab, Timed};
    let mut pts: Vec<[f32; 2]> = Vec::new();
    match ctx {
        Some(c) => {
            let mut keep =
                |ctx: &Context, b: &crate::gpu::Buffer, _first: u64, n: u64, v: Option<&[bool]>| {
                    pts.extend(keep_valid(read_slab(ctx, b, n)?, v));
                    Ok(())
                };
            crate::features::gpu::stream_features_gpu_layers(
                c,
                src,
                &gpu_opts(o, None, Some(norm.gmax)),
                norm.vmin,
                norm.vmax,
                Some(own),
                Some(&mut keep),
            )?;
        }
        None => {
            let dims = src.dims();
            let layers = cpu_slab_layers(dims, o.slab_layers);
            let mut t = Timed {
                inner: src,
                seconds: 0.0,
            };
            cpu_slabs(&mut t, layers, own, |s, v, bz0, z0, z1| {
                let slab = CpuSlab {
                    s,
                    valid: v,
                    bz0,
                    nz: dims[2],
                };
                pts.extend(to_f32(&slab.features(z0, z1, norm)));
                Ok(())
            })?;
        }
    }
    Ok(pts)
}

/// The distributed voxel-EM fit of `src`: the normalization and histogram by the reduced
/// streamed passes, then every process holds its own layers' features and runs greedy EM
/// in lockstep with the others on [`super::em::DistData`] (one reduction per E-step); the
/// exact log-likelihood is the f64 mean over every voxel. Rank 0 returns the outcome.
///
/// # Errors
/// Read, feature, fitting and exchange errors; a process without valid voxels.
pub fn fit_voxels(
    comm: &dyn Comm,
    ctx: Option<&Context>,
    src: &mut dyn SlabSource,
    o: &StreamOptions,
    spec: &FitSpec,
    axes: [&str; 2],
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<Option<(FitOutcome, Streamed)>> {
    use crate::gmm::gpu::{GpuEm, GpuEmData};
    use crate::gmm::{EmData, PointData};
    check_split(comm, src.name(), src.dims()[2]).map_err(FeatureError::from)?;
    let r = CommReduce { comm };
    let so = StreamOptions {
        atoms: false,
        ..o.clone()
    };
    let st = prepare_streamed_reduced(ctx, src, &so, &r)?;
    let dims = src.dims();
    let own = super::own_layers(dims[2], comm.size(), comm.rank()).map_err(FeatureError::from)?;
    let pts = own_points(ctx, src, &st.norm, own, o)?;
    if pts.is_empty() {
        return Err(FeatureError::Comm(format!(
            "{}: rank {} owns layers {}..{} and none of their voxels is valid; run with fewer processes",
            src.name(),
            comm.rank(),
            own.0,
            own.1
        ))
        .into());
    }
    let masked = (src.len() as u64).saturating_sub(st.voxels);
    // The exact log-likelihood as one process computes it (`fitting::exact_loglik`): on the
    // GPU one E-step pass over SPLIT_LAYERS-layer pieces with 256 workgroups, on the CPU the
    // f64 mean.
    let piece = crate::features::stream::SPLIT_LAYERS * dims[0] * dims[1];
    let mut exact: Box<dyn EmData + '_> = match ctx {
        Some(c) if pts.len() >= 2 => {
            let gd = GpuEmData::from_host_points(
                c,
                &pts,
                piece,
                crate::fitting::resident_budget(c),
                256,
            )?;
            Box::new(super::em::DistData::new(
                GpuEm::new(gd, PointData::new(&pts, None)?),
                comm,
            )?)
        }
        _ => Box::new(super::em::DistData::new(PointData::new(&pts, None)?, comm)?),
    };
    let on_gpu = ctx.is_some() && pts.len() >= 2;
    let mut ll = |m: &Mixture| -> Result<(f64, f64)> {
        if on_gpu && m.k() <= crate::gmm::gpu::MAX_GPU_COMPONENTS {
            let st = exact.accumulate(m, &m.means())?;
            Ok((st.loglik / st.weight, 0.0))
        } else {
            Ok((exact.set_fixed(m)?, 0.0))
        }
    };
    let mut fit_on = |data: &mut dyn EmData| {
        crate::fitting::fit_on_data(
            data,
            &st.hist,
            st.norm,
            ctx,
            (st.voxels, masked),
            spec,
            axes,
            progress,
            &mut ll,
        )
    };
    let out = match ctx {
        Some(c) => {
            // Pieces of SPLIT_LAYERS layers: the E-step dispatches of the one-process pass
            // (`GpuEmData::from_features`), so the f32 partial sums are the same.
            let budget = crate::fitting::resident_budget(c);
            let gd = GpuEmData::from_host_points(c, &pts, piece, budget, spec.workgroups)?;
            let twin = PointData::new(&pts, None)?;
            fit_on(&mut super::em::DistData::new(GpuEm::new(gd, twin), comm)?)?
        }
        None => fit_on(&mut super::em::DistData::new(
            PointData::new(&pts, None)?,
            comm,
        )?)?,
    };
    Ok((comm.rank() == 0).then_some((out, st)))
}
