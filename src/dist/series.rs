//! Distributed incremental series fits: every step's fit is distributed as `voxmix fit` is
//! ([`super::fit`]): each rank streams its own layers of the step, the histogram and atoms
//! are reduced exactly, rank 0 runs the step's EM (incremental from the previous step's
//! prior, or the start fit) on the reduced histogram, and each exact log-likelihood it needs
//! is summed over every rank's layers. Steps follow the one-process schedule, so the models
//! are those of `voxmix series fit` on one process (histogram EM).

use std::ops::ControlFlow;

use super::fit::{decode_mixture, encode_mixture};
use super::{broadcast, check_split, Comm, CommReduce};
use crate::features::stream::{StreamOptions, Streamed};
use crate::features::{FeatureError, Normalization};
use crate::fitting::{
    fit_streamed_reduced, prepare_streamed_reduced, stream_loglik_reduced, FitOutcome, FitSpec,
    FittingError, Method,
};
use crate::gmm::gpu::{GpuEm, GpuEmData};
use crate::gmm::{EmData, GmmError, GroupedData, Mixture, Progress};
use crate::gpu::Context;
use crate::series::{
    collect_fit, fit_step, schedule, Series, SeriesError, SeriesFit, SeriesFitOptions, StepData,
    StepFit,
};
use crate::volume::SlabSource;

type Result<T> = std::result::Result<T, SeriesError>;

/// Rank 0's view of a step: the reduced histogram, and this rank's slab for the exact
/// log-likelihood passes (announced to the other ranks).
struct Reduced<'a, 'c> {
    comm: &'a dyn Comm,
    ctx: Option<&'c Context>,
    st: &'a Streamed,
    src: &'a mut dyn SlabSource,
    o: &'a StreamOptions,
}

impl Reduced<'_, '_> {
    fn announce(comm: &dyn Comm, m: &Mixture) -> std::result::Result<(), FeatureError> {
        broadcast(comm, 0, encode_mixture(Some(m)))?;
        Ok(())
    }
}

impl StepData for Reduced<'_, '_> {
    fn with_em<T>(
        &mut self,
        method: Method,
        workgroups: u32,
        f: impl FnOnce(&mut dyn EmData) -> std::result::Result<T, GmmError>,
    ) -> Result<T> {
        if method != Method::Histogram {
            return Err(SeriesError::Invalid(
                "a distributed series fit runs histogram EM (--method histogram, the default)"
                    .into(),
            ));
        }
        let twin = GroupedData::from_histogram_atoms(&self.st.hist, &self.st.atoms)?;
        Ok(match self.ctx {
            Some(c) => {
                let gd = GpuEmData::from_groups(c, twin.groups(), workgroups)
                    .map_err(FittingError::from)?;
                f(&mut GpuEm::new(gd, twin))?
            }
            None => f(&mut { twin })?,
        })
    }
    fn fit(
        &mut self,
        spec: &FitSpec,
        progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
    ) -> Result<FitOutcome> {
        let comm = self.comm;
        let mut announce = |m: &Mixture| Self::announce(comm, m);
        Ok(fit_streamed_reduced(
            self.ctx,
            self.st,
            self.src,
            self.o,
            spec,
            ["value", "gradient_magnitude"],
            progress,
            &CommReduce { comm },
            &mut announce,
        )?)
    }
    fn exact_loglik(&mut self, mix: &Mixture) -> Result<f64> {
        Self::announce(self.comm, mix).map_err(FittingError::from)?;
        let r = CommReduce { comm: self.comm };
        Ok(
            stream_loglik_reduced(self.ctx, self.src, &self.st.norm, mix, self.o, &r)
                .map_err(FittingError::from)?
                .0,
        )
    }
    fn voxels(&self) -> (u64, u64) {
        (
            self.st.voxels,
            (self.src.len() as u64).saturating_sub(self.st.voxels),
        )
    }
}

/// The incremental (or individual) fit of a series on every rank of `comm`, each rank
/// reading its own layers of each step; `norm` is the shared normalization. Rank 0 returns
/// the series fit, the others `None`.
///
/// # Errors
/// Voxel EM; a volume thinner than the process count; read, fitting and exchange errors.
pub fn fit_series(
    comm: &dyn Comm,
    series: &Series,
    ctx: Option<&Context>,
    o: &SeriesFitOptions,
    norm: Normalization,
    on_step: &mut dyn FnMut(&StepFit),
    progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<Option<SeriesFit>> {
    if o.method != Method::Histogram {
        return Err(SeriesError::Invalid(
            "a distributed series fit runs histogram EM (--method histogram, the default); voxel EM per step runs on one process".into(),
        ));
    }
    let (iparams, order) = schedule(series, o)?;
    let so = StreamOptions {
        bins: o.bins,
        value_range: Some((norm.vmin, norm.vmax)),
        gradient_max: Some(norm.gmax),
        ..Default::default()
    };
    let r = CommReduce { comm };
    let mut priors = vec![None; series.len()];
    let mut steps = Vec::new();
    for (t, pred) in order {
        let t0 = std::time::Instant::now();
        let mut src = series.slabs(t)?;
        check_split(comm, src.name(), src.dims()[2])
            .map_err(FeatureError::from)
            .map_err(FittingError::from)?;
        let st = prepare_streamed_reduced(ctx, src.as_mut(), &so, &r)?;
        if comm.rank() == 0 {
            let mut data = Reduced {
                comm,
                ctx,
                st: &st,
                src: src.as_mut(),
                o: &so,
            };
            let (mut sf, prior) =
                fit_step(&mut data, o, &iparams, &norm, t, pred, &priors, progress)?;
            broadcast(comm, 0, encode_mixture(None))
                .map_err(FeatureError::from)
                .map_err(FittingError::from)?;
            sf.source = series.step_name(t);
            sf.seconds = t0.elapsed().as_secs_f64();
            priors[t] = prior;
            on_step(&sf);
            steps.push(sf);
        } else {
            // Serve rank 0's log-likelihood passes of this step until it is done.
            loop {
                let msg = broadcast(comm, 0, Vec::new())
                    .map_err(FeatureError::from)
                    .map_err(FittingError::from)?;
                match decode_mixture(&msg)
                    .map_err(FeatureError::from)
                    .map_err(FittingError::from)?
                {
                    Some(m) => {
                        stream_loglik_reduced(ctx, src.as_mut(), &st.norm, &m, &so, &r)
                            .map_err(FittingError::from)?;
                    }
                    None => break,
                }
            }
        }
    }
    Ok((comm.rank() == 0).then(|| collect_fit(norm, steps, o.gap_threshold)))
}
