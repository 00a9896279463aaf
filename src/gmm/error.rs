//! Errors of Gaussian-mixture fitting and of model files: each says what was wrong and what
//! to change.

/// What went wrong fitting, loading or saving a mixture.
#[derive(Debug, thiserror::Error)]
pub enum GmmError {
    /// A fitting parameter is out of range.
    #[error("invalid parameter `{param}`: {what}")]
    InvalidParam {
        /// The parameter's builder name (e.g. `reg_covar`).
        param: &'static str,
        /// What is wrong and what is allowed.
        what: String,
    },
    /// The data to fit is unusable (non-finite features, negative weights, no weight at all).
    #[error("invalid data: {0}")]
    InvalidData(String),
    /// A covariance is not symmetric positive definite (or a mean is not finite).
    #[error("component {component}: {what}; raise `reg_covar` or lower the number of components")]
    Covariance {
        /// Index of the component (`usize::MAX` when not part of a mixture).
        component: usize,
        /// What is wrong.
        what: String,
    },
    /// A mixture's weights are invalid.
    #[error("mixture weights: {0}")]
    Weights(String),
    /// A model file field is invalid.
    #[error("{path}: field `{field}`: {what}")]
    Model {
        /// The model file.
        path: String,
        /// The offending field, JSON-path style (`components[2].covariance`).
        field: String,
        /// What is wrong and how to fix it.
        what: String,
    },
    /// I/O on a named file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The progress callback asked to stop.
    #[error("fit cancelled")]
    Cancelled,
    /// A device-side (GPU) implementation of [`crate::gmm::EmData`] failed.
    #[error("device: {0}")]
    Device(String),
}

/// Result with [`GmmError`] as the default error.
pub type Result<T, E = GmmError> = std::result::Result<T, E>;
