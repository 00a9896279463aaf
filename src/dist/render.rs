//! The distributed frame (sort-last): each process reads its own slab of layers with ghost
//! layers, computes its feature image with the model's normalization, ray-casts the
//! segments of the whole box's step grid that start in its slab
//! (`render::gpu::SlabDomain`), and the partial images are composited by binary swap
//! ([`super::composite`]); rank 0 puts the background behind and returns the image.
//!
//! Ghost layers: a segment starting in the slab ends at most one step beyond it, its
//! trilinear sample reads one more layer, shading one more, the per-brick bounds
//! `render::gpu::DILATION` voxels more, and the gradient of each of those layers one more:
//! [`GHOST`] covers them for steps up to 2 voxels, and the image starts on a brick boundary
//! so that per-brick empty-space skipping decides as in the whole volume.

use super::composite::{apply_background, binary_swap, lower_first, Pixel};
use super::{own_layers, Comm, CommError};
use crate::features::{FeatureError, Normalization};
use crate::gpu::{Context, Format};
use crate::render::gpu::{FrameStats, RenderSettings, SlabDomain, BRICK};
use crate::render::job::RenderJob;
use crate::tf::Etf;
use crate::volume::SlabSource;

/// Ghost layers read around a slab (see the module docs).
pub const GHOST: usize = 12;

/// Largest step (voxels) the ghost layers cover.
pub const MAX_STEP: f64 = 2.0;

/// The layers `[g0, g1)` a process reads for its own layers `[z0, z1)` of `nz`: [`GHOST`]
/// more on each side, the start rounded down to a brick boundary.
pub fn image_layers(z0: usize, z1: usize, nz: usize) -> (usize, usize) {
    let b = BRICK as usize;
    let g0 = (z0.saturating_sub(GHOST) / b) * b;
    (g0, (z1 + GHOST).min(nz))
}

/// The slab `[z0, z1)` of an `nz`-layer box of `spacing` as a frame domain whose image
/// starts at layer `g0`. The first and last slabs own everything below and above them, so
/// rays entering or leaving through the box's z faces lose nothing to rounding.
pub fn slab_domain(
    dims: [usize; 3],
    spacing: [f64; 3],
    (z0, z1): (usize, usize),
    g0: usize,
) -> SlabDomain {
    let hz = spacing[2];
    let lo = if z0 == 0 { -1e30 } else { z0 as f64 * hz };
    let hi = if z1 == dims[2] { 1e30 } else { z1 as f64 * hz };
    SlabDomain {
        box_extent: [
            dims[0] as f64 * spacing[0],
            dims[1] as f64 * spacing[1],
            dims[2] as f64 * spacing[2],
        ],
        image_z0: g0 as f64 * hz,
        own: [lo, hi],
    }
}

/// This process's slab, ready to render.
pub struct SlabJob<'c> {
    /// The slab's feature image and renderer.
    pub job: RenderJob<'c>,
    /// Its part of the frame.
    pub domain: SlabDomain,
    /// Own layers.
    pub layers: (usize, usize),
    /// Layers read (with ghosts).
    pub image_layers: (usize, usize),
}

/// Reads this process's layers of `src` with their ghosts and computes the slab's feature
/// image in `format` with `norm` (the model's feature space).
///
/// # Errors
/// Read, feature and device errors; a volume with fewer layers than processes.
pub fn slab_job<'c>(
    comm: &dyn Comm,
    ctx: &'c Context,
    src: &mut dyn SlabSource,
    format: Format,
    norm: Normalization,
) -> Result<SlabJob<'c>, FeatureError> {
    let dims = src.dims();
    let own = own_layers(dims[2], comm.size(), comm.rank())
        .map_err(|e| CommError(format!("{}: {e}", src.name())))?;
    let (g0, g1) = image_layers(own.0, own.1, dims[2]);
    let sub = src.read_layers(g0, g1)?;
    let job = RenderJob::new(ctx, &sub, format, Some((norm.vmin, norm.vmax, norm.gmax)))?;
    Ok(SlabJob {
        job,
        domain: slab_domain(dims, src.spacing(), own, g0),
        layers: own,
        image_layers: (g0, g1),
    })
}

/// Renders this process's part of the frame `s` and composites every process's part;
/// rank 0 gets the frame (linear premultiplied RGBA, row 0 at the top, with `s`'s
/// background), the others `None`. Also returns this process's frame statistics.
///
/// # Errors
/// A step beyond [`MAX_STEP`], device and exchange errors.
pub fn render_frame(
    comm: &dyn Comm,
    slab: &mut SlabJob<'_>,
    etfs: &[Etf],
    s: &RenderSettings,
) -> Result<(Option<Vec<Pixel>>, FrameStats), FeatureError> {
    if s.step > MAX_STEP {
        return Err(FeatureError::Comm(format!(
            "a distributed render takes steps up to {MAX_STEP} voxels (the ghost layers' reach); got --step {}",
            s.step
        )));
    }
    let mut part = s.clone();
    part.domain = Some(slab.domain);
    part.background = [0.0; 4];
    let (px, stats) = slab.job.render(etfs, &part)?;
    let cam = &s.camera;
    let order = lower_first(
        (0..cam.height).flat_map(|v| (0..cam.width).map(move |u| cam.ray(u, v).direction[2])),
    );
    let img = binary_swap(comm, px, &order)?;
    Ok((
        img.map(|mut i| {
            apply_background(&mut i, s.background);
            i
        }),
        stats,
    ))
}
