//! Errors of volume I/O: each names the file and what to do about it.

/// What went wrong reading a volume.
#[derive(Debug, thiserror::Error)]
pub enum VolumeError {
    /// I/O failure on a named file.
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// The file's header or content is malformed; `what` says which field and how to fix it.
    #[error("{path}: {what}")]
    Format { path: String, what: String },
}

impl VolumeError {
    /// A format error for `path`.
    pub fn format(path: impl Into<String>, what: impl Into<String>) -> Self {
        Self::Format { path: path.into(), what: what.into() }
    }
}
