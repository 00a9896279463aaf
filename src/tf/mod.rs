//! Elliptical transfer functions (ETFs) and their analytic segment integrals
//! (docs/image-model.md).
//!
//! * [`erf`]: erf, erfc and the scaled erfcx in f64 (Cody's rational approximations).
//! * [`etf`]: the [`Etf`] type, the closed-form optical depth of a linear feature segment
//!   (the paper's eqs. 10–11) in three stable branches, and the segment colour.
//! * [`shader`]: the same algorithms in f32 arithmetic exactly as `glsl/common/erf.glsl` and
//!   `glsl/common/etf.glsl` run them, plus [`EtfGpu`], the std430 record the shaders read.
//! * [`opacity`]: the initial opacity of fitted ETFs (opacity = weight, or from the optical
//!   depth each ETF adds along a typical ray).
//! * [`quad`]: adaptive Gauss–Kronrod quadrature, the f64 reference integrator.
//! * [`mod@reference`]: double-double arithmetic and references computed with it.
//!
//! Data flow: a model component (`gmm::model::Component`) becomes an [`Etf`] via
//! [`Etf::from_component`]; renderers evaluate [`etf::segment`] per ray segment (CPU) or
//! upload [`EtfGpu`] records (GPU).

pub mod erf;
pub mod etf;
pub mod opacity;
pub mod quad;
pub mod reference;
pub mod shader;

pub use etf::{gauss_segment_mean, segment, segment_exact, segment_optical_depth, Etf, Segment};
pub use shader::EtfGpu;

/// Errors of this module.
#[derive(Debug, thiserror::Error)]
pub enum TfError {
    /// A field of an ETF is unusable.
    #[error("invalid ETF `{field}`: {why}")]
    Invalid {
        /// The offending field (`mean`, `covariance`, `color`, `opacity`).
        field: &'static str,
        /// What is wrong and what to do.
        why: String,
    },
    /// A model component cannot be turned into an ETF.
    #[error("model component {index} (`{name}`): {source}")]
    Component {
        /// Index in `components`.
        index: usize,
        /// The component's name (may be empty).
        name: String,
        /// What is wrong with it.
        source: Box<TfError>,
    },
}

/// The ETFs of all components of a model (docs/model.md), in order (invisible ones included,
/// with `visible = false`).
///
/// # Errors
/// [`TfError::Component`] naming the first unusable component.
pub fn etfs_from_model(model: &crate::gmm::model::Model) -> Result<Vec<Etf>> {
    model
        .components
        .iter()
        .enumerate()
        .map(|(index, c)| {
            Etf::from_component(c).map_err(|e| TfError::Component {
                index,
                name: c.name.clone(),
                source: Box::new(e),
            })
        })
        .collect()
}

/// `Result` with [`TfError`].
pub type Result<T, E = TfError> = std::result::Result<T, E>;
