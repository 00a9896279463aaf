//! Errors of volume I/O: each names the file and what to do about it.

/// What went wrong reading a volume.
///
/// Every variant names the file (`path`, as given by the user or resolved relative to a
/// header) and its message says which field is at fault and how to fix it.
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
    /// The data stream ended before the header's dims × type were delivered.
    #[error(
        "{path}: truncated data: expected {expected} bytes of voxel data, found {actual}; \
         the file is incomplete or the header's dims/type are too large"
    )]
    Truncated {
        path: String,
        expected: u64,
        actual: u64,
    },
    /// The data holds more bytes than the header's dims × type (headerless or detached data).
    #[error(
        "{path}: size mismatch: dims × type need {expected} bytes of voxel data but the file \
         holds {actual}; {hint}"
    )]
    SizeMismatch {
        path: String,
        expected: u64,
        actual: u64,
        hint: String,
    },
    /// Loading would need more memory than [`super::OpenOptions::max_bytes`] allows.
    #[error(
        "{path}: the volume needs {needed} bytes ({}) in memory, above the limit of {limit} bytes ({}); \
         check the header's dims, or raise the limit (OpenOptions::max_bytes, `--max-memory`)",
        human_bytes(*needed),
        human_bytes(*limit)
    )]
    TooLarge {
        path: String,
        needed: u64,
        limit: u64,
    },
    /// NaN or infinite voxels (rejected by policy, see the module docs of [`super`]).
    #[error(
        "{path}: {count} {} NaN or infinite (first at voxel (x, y, z) = ({}, {}, {}){step}); \
         leave them out with `--invalid mask` (InvalidPolicy::Mask) or replace them in the \
         source (e.g. numpy.nan_to_num)",
        if *count == 1 { "voxel is" } else { "voxels are" },
        first[0], first[1], first[2], step = match step { Some(t) => format!(", step {t}"), None => String::new() }
    )]
    NonFinite {
        path: String,
        count: u64,
        first: [usize; 3],
        step: Option<usize>,
    },
}

/// `bytes` in binary units with three significant digits (`1.50 GiB`).
pub fn human_bytes(bytes: u64) -> String {
    const UNITS: [&str; 6] = ["B", "KiB", "MiB", "GiB", "TiB", "PiB"];
    let mut v = bytes as f64;
    let mut u = 0;
    while v >= 1024.0 && u + 1 < UNITS.len() {
        v /= 1024.0;
        u += 1;
    }
    if u == 0 {
        format!("{bytes} B")
    } else {
        format!("{v:.2} {}", UNITS[u])
    }
}

impl VolumeError {
    /// A format error for `path`.
    pub fn format(path: impl Into<String>, what: impl Into<String>) -> Self {
        Self::Format {
            path: path.into(),
            what: what.into(),
        }
    }
    /// An I/O error for `path`.
    pub fn io(path: impl Into<String>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn human_units() {
        assert_eq!(human_bytes(0), "0 B");
        assert_eq!(human_bytes(1023), "1023 B");
        assert_eq!(human_bytes(1536), "1.50 KiB");
        assert_eq!(human_bytes(3 << 30), "3.00 GiB");
        assert_eq!(human_bytes(u64::MAX), "16384.00 PiB");
    }
}
